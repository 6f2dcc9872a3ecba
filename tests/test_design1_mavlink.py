"""Every D1 mission (missions/thesis/{hosmc,smc,pid_tuned}_*) flown through the bridge.

``sitl.embedded.fly_embedded(mission, messages=True)`` is what ``mavquad fly`` does against the
built-in SITL (lockstep, takeoff to 2.5 m, offboard, PX4-like inner loop, 20 ms motors) minus
the MAVLink bytes; one flight goes through ``mavquad fly`` with bytes and must give the same
record. Bounds are what we measured (docs/design1.md, "Through MAVLink"), with margin: the
tuned HOSMC and SMC gains limit-cycle on this inner loop, so their numbers are a sample of an
oscillation and the bounds are loose; the spec §10 gains fly as they do directly.

Missions longer than needed for the claim are shortened (``duration_s``; the metrics window is
t >= 10 s after offboard began): a wind mission to 20 s, a sign() (1 kHz) mission to 15 s.
The missions tuned on the SITL (``*_sitl_*``, docs/design1.md "Tuned on the SITL") fly at their
full durations (15 s and 60 s: the Case II ranking depends on the wind after 20 s).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mavquad.metrics import flight_metrics
from mavquad.mission import load_mission
from sitl.embedded import fly_embedded

MISSIONS = Path(__file__).resolve().parent.parent / "missions" / "thesis"


def mission(name: str, duration_s=None, spec10: bool = False):
    m = load_mission(MISSIONS / f"{name}.toml")
    if duration_s is not None:
        m = dataclasses.replace(m, duration_s=duration_s)
    if spec10:  # the spec §10 gains (the sat layers of the mission kept)
        g = m.controller.gains
        keep = {f: getattr(g, f) for f in ("eta_S_pos", "eta_Sd_pos", "eta_S_att", "eta_Sd_att", "eta_pos", "eta_att")
                if hasattr(g, f)}
        m = dataclasses.replace(m, controller=dataclasses.replace(m.controller, gains=type(g)(**keep)))
    return m


_cache: dict = {}


def fly(name: str, duration_s=None, spec10: bool = False) -> dict:
    key = (name, duration_s, spec10)
    if key not in _cache:
        m = mission(name, duration_s, spec10)
        record, _ = fly_embedded(m, messages=True)
        out = flight_metrics(record, settle_time_s=10.0)
        out["record"] = record
        out["interface"] = m.controller.interface
        _cache[key] = out
        print(name, duration_s, "§10" if spec10 else "", {k: out[k] for k in ("final_error_m", "max_deviation_axis_m",
                                                                           "max_tilt_deg")})
    return _cache[key]


def axes(m):
    return tuple(m["max_deviation_axis_m"])


def test_every_d1_mission_flies_the_attitude_interface():
    # The one rule (docs/design1.md): every D1 mission flies "attitude" through the bridge.
    for f in sorted(MISSIONS.glob("*.toml")):
        if f.name.startswith(("hosmc_", "smc_", "pid_tuned_", "pid_sitl_")):
            assert load_mission(f).controller.interface == "attitude", f.name


# --- PID (tuned): flies as it does directly ------------------------------------------------

def test_pid_tuned_reaches_the_waypoint():
    m = fly("pid_tuned_waypoint")
    # the tuning's D1-0 bound; measured 1.59 cm (direct 1.59 cm: the mavquad tune gains' slower z
    # tail, docs/design1.md; the grid search's gains gave 0.30 cm)
    assert m["final_error_m"] < 0.02
    assert m["max_tilt_deg"] < 25.0


def test_pid_tuned_in_the_winds():
    c2 = fly("pid_tuned_wind_case2", 20.0)
    # its own wind response, as directly (D1-II x / y / z: 40.3 / 37.2 / 6.4 cm over 10-60 s);
    # measured here 35.8 / 22.0 / 5.7 cm over 10-20 s
    assert max(axes(c2)[:2]) < 0.70 and axes(c2)[2] < 0.06
    c1 = fly("pid_tuned_wind_case1", 20.0)
    assert c1["final_error_m"] < 0.02
    assert max(axes(c1)) < 0.15  # measured 4.4 / 4.4 / 0.8 cm (the step's overshoot tail)


# --- HOSMC (tuned): bounded limit cycle, no safety abort -------------------------------------

@pytest.mark.parametrize("name, duration", [("hosmc_waypoint", None), ("hosmc_wind_case2", 20.0),
                                            ("hosmc_wind_case1", 20.0), ("hosmc_wind_case1_lambda_z3", 20.0),
                                            ("hosmc_sign_wind_case2", 15.0)])
def test_hosmc_tuned_holds_near_the_waypoint_without_aborting(name, duration):
    m = fly(name, duration)
    assert m["max_tilt_deg"] < 36.0  # the autopilot's tilt limit holds (no loss-of-control abort)
    assert m["final_error_m"] < 0.30
    # a limit cycle of tens of cm, not the thesis's < 1 cm; its peak depends on the phase at which
    # offboard begins (hosmc_wind_case2: 0.46 m when take-off is stepped at 20 ms, 0.44 at 4 ms)
    assert max(axes(m)) < 0.5


def test_hosmc_spec10_gains_fly_as_directly():
    # The same laws with the spec §10 position gains: over MAVLink as in the direct runs (direct
    # D1-0 final error < 1 mm; D1-II 6.4 / 6.6 / 3.6 cm over 10-30 s). The bridge and the
    # attitude lead are not what limits the tuned gains.
    d0 = fly("hosmc_waypoint", spec10=True)
    assert d0["final_error_m"] < 0.005  # measured 0.09 cm
    assert max(axes(d0)) < 0.005
    c2 = fly("hosmc_wind_case2", 20.0, spec10=True)
    assert max(axes(c2)) < 0.08


# --- SMC (tuned): does not hold; §10 does ---------------------------------------------------

@pytest.mark.parametrize("name, duration", [("smc_waypoint", None), ("smc_wind_case2", 15.0),
                                            ("smc_wind_case1", 15.0), ("smc_sign_wind_case2", 15.0)])
def test_smc_tuned_does_not_hold_the_waypoint(name, duration):
    # Measured, not a bug: lambda = 22.6 1/s surfaces need an inner loop far faster than PX4's
    # attitude loop (P 6.5); the desired tilt bang-bangs at the 35° limit.
    m = fly(name, duration)
    assert all(math.isfinite(v) for v in axes(m))
    assert max(axes(m)) > 0.3


def test_smc_spec10_gains_reach_the_waypoint():
    m = fly("smc_waypoint", spec10=True)
    assert m["final_error_m"] < 0.04  # measured 2.1 cm


# --- one flight with the bytes: mavquad fly ----------------------------------------------------

def test_mavquad_fly_with_bytes_is_the_same_flight(tmp_path, capsys):
    from mavquad.cli import main

    # The tuned HOSMC's D1-0 through the bytes: the same bounds as the message-object flight.
    # The wire's float32 fields differ from the objects' by ~1e-8 m, and the tuned HOSMC's limit
    # cycle amplifies that exponentially (measured: 2e-6 m at 4 s, 3 mm at 8 s, 7 cm at 15 s; a
    # PID flight stays at 0.1 µm, test_fly.py): the same flight at first, the same bounds after.
    import json

    assert main(["fly", str(MISSIONS / "hosmc_waypoint.toml"), "--out", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["interface"] == "attitude"
    assert summary["final_error_m"] < 0.30 and summary["max_deviation_m"] < 0.45
    assert summary["max_tilt_deg"] < 36.0
    flown = np.loadtxt(tmp_path / "record.csv", delimiter=",", skiprows=1)
    ref = fly("hosmc_waypoint")["record"]
    assert flown.shape[0] == len(ref.t_s)
    early = ref.t_s < 5.0
    rms = float(np.sqrt(np.mean(np.sum((flown[early, 1:4] - ref.position_m[early]) ** 2, axis=1))))
    assert rms < 1e-4


# --- gains tuned on the SITL (missions/thesis/*_sitl_*; docs/design1.md, "Tuned on the SITL") --

SITL_TUNED = ("hosmc", "smc", "pid")


def test_sitl_tuned_missions_are_d1_missions_with_other_gains():
    # The same scenario as the D1 missions (attitude interface, takeoff to 2.5 m, the same waypoint
    # and wind), only the principal position gains tuned through the SITL (docs/design1.md).
    _TUNING_BASES = {"pid": "pid_tuned", "smc": "smc", "hosmc": "hosmc"}

    tuned = {"hosmc": {"lambda_pos": (0.48, 0.48, 0.7458), "k_sgnS_pos": (4.682, 4.682, 11.94)},
             "smc": {"lambda_pos": (9.029, 9.029, 8.668), "k_pos": (1.171, 1.171, 3.248)},
             "pid": {"kp_pos": (13.72, 13.72, 12.17), "kd_pos": (11.02, 11.02, 15.25), "ki_pos": (6.352, 6.352, 5.308)}}
    for name in SITL_TUNED:
        for case in ("waypoint", "wind_case2"):
            m, d1 = mission(f"{name}_sitl_{case}"), mission(f"{_TUNING_BASES[name]}_{case}")
            assert m.controller.interface == "attitude" and m.controller.name == name
            assert m.start.mode == "takeoff" and m.start.altitude_m == 2.5
            assert (m.duration_s, m.sitl.wind, m.waypoints) == (d1.duration_s, d1.sitl.wind, d1.waypoints)
            assert dataclasses.replace(m.controller.gains, **{k: getattr(d1.controller.gains, k) for k in tuned[name]}) \
                == d1.controller.gains
            for k, v in tuned[name].items():
                assert tuple(getattr(m.controller.gains, k)) == v, (name, case, k)


@pytest.mark.parametrize("name", SITL_TUNED)
def test_sitl_tuned_reach_the_waypoint(name):
    # The tuning's D1-0 constraint (final error < 2 cm, tilt within the 35° limit) on the full mission.
    # Measured (mavquad fly): HOSMC 0.08, SMC 0.43, PID 0.18 cm; tilt 17.1 / 10.7 / 30.8°.
    m = fly(f"{name}_sitl_waypoint")
    assert m["final_error_m"] < 0.02
    assert m["max_tilt_deg"] <= 35.0


#: Case II through MAVLink, max deviation x / y / z over 10-60 s (measured with mavquad fly):
#: HOSMC 3.04 / 3.48 / 0.77, SMC 70.97 / 37.92 / 3.04, PID 18.85 / 20.84 / 12.87 cm.
SITL_CASE2_BOUNDS = {"hosmc": ((0.0, 0.05), (0.0, 0.05), (0.0, 0.012)),
                     "smc": ((0.55, 0.90), (0.28, 0.50), (0.02, 0.045)),
                     "pid": ((0.14, 0.25), (0.15, 0.27), (0.09, 0.17))}


@pytest.mark.parametrize("name", SITL_TUNED)
def test_sitl_tuned_in_case2(name):
    m = fly(f"{name}_sitl_wind_case2")
    assert m["max_tilt_deg"] <= 36.0  # no loss of control (the autopilot's 35° limit)
    for (lo, hi), v in zip(SITL_CASE2_BOUNDS[name], axes(m)):
        assert lo <= v < hi, (name, axes(m))


def test_sitl_tuned_case2_ranking():
    # The thesis ranking (D1-II: max dev HOSMC < SMC < PID on every axis) through MAVLink with gains
    # fit for the SITL: the HOSMC is best on every axis, by a factor of 6-23 in x and y; the SMC's
    # x and y are worse than the PID's (71.0 / 37.9 against 18.9 / 20.8 cm: bounded at rest, its
    # surfaces are too soft for the late Case II wind), so the ranking holds on z only.
    h, c, p = (axes(fly(f"{n}_sitl_wind_case2")) for n in SITL_TUNED)
    assert all(h[i] < min(c[i], p[i]) / 5 for i in (0, 1))
    assert h[2] < c[2] < p[2]
    assert [a < b < d for a, b, d in zip(h, c, p)] == [False, False, True]
