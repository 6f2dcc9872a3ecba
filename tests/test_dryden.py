"""Steady wind + Dryden turbulence (sitl/world/wind.py, mavquad/atmosphere.py), the [wind] mission
table, and its mapping onto ArduPilot SITL's SIM_WIND_* (mavquad/link/sim_wind.py)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavquad.atmosphere import TURBULENCE_W20_M_S, dryden_low_altitude
from mavquad.cli import main
from mavquad.link.sim_wind import ardupilot_sim_wind
from mavquad.mission import MissionError, load_mission, parse_mission
from sitl.world.wind import (GUST_STEP_S, SteadyTurbulentWind, dryden_longitudinal, dryden_transverse,
                             make_wind)

REPO = Path(__file__).resolve().parents[1]
HOLD = REPO / "missions/thesis/pid_sitl_hold_dryden.toml"
AP_HOLD = REPO / "missions/ardupilot/pid_hold_dryden.toml"


def test_low_altitude_scales_and_intensities_hand_checked():
    # h = 10 ft: k = 0.177 + 0.00823 = 0.18523; L_u = 10 / k^1.2 ft = 75.64 ft = 23.05 m;
    # sigma_w = 0.1 W20 = 0.7717 m/s (W20 = 15 kt); sigma_u = sigma_w / k^0.4 = 1.5148 m/s
    d = dryden_low_altitude(3.048, TURBULENCE_W20_M_S["light"])
    assert d["L_w_m"] == pytest.approx(3.048)
    assert d["L_u_m"] == pytest.approx(10 / 0.18523 ** 1.2 * 0.3048, rel=1e-9)
    assert d["L_u_m"] == pytest.approx(23.05, abs=0.01)
    assert d["sigma_w_m_s"] == pytest.approx(0.771666)
    assert d["sigma_u_m_s"] == pytest.approx(0.771666 / 0.18523 ** 0.4, rel=1e-9)
    assert dryden_low_altitude(1.0, 7.7) == dryden_low_altitude(3.048, 7.7)  # below 10 ft: 10 ft
    # 300 ft: L_w = 300 ft, k = 0.4239, L_u = 300 / k^1.2 = 848.7 ft
    assert dryden_low_altitude(91.44, 7.7)["L_u_m"] == pytest.approx(300 / 0.4239 ** 1.2 * 0.3048, rel=1e-9)


def _autocov(x, k):
    return float(np.mean(x[:len(x) - k] * x[k:])) if k else float(np.mean(x * x))


@pytest.mark.parametrize("which", ["longitudinal", "transverse"])
def test_gust_variance_and_autocorrelation_match_the_model(which):
    """The forming filters' output against the Dryden correlation functions, with a fixed seed:
    u: sigma^2 exp(-tau/a); v, w: sigma^2 exp(-tau/a) (1 - tau / (2a)), a = L / V. Tolerance:
    4 standard errors of a sample (co)variance of a correlated series, sqrt(2 a_int / T) sigma^2
    with the integral time a_int ~ a (T = 4000 a here: 2.2 % per standard error)."""
    sigma, L, V, dt = 1.5, 5.0, 5.0, 0.01  # a = 1 s
    a = L / V
    n = 400_000  # 4000 s = 4000 a
    rng = np.random.Generator(np.random.PCG64(12345))
    gen = dryden_longitudinal if which == "longitudinal" else dryden_transverse
    x, _ = gen(sigma, L, V, dt, n, rng)
    se = math.sqrt(2 * a / (n * dt)) * sigma ** 2
    for tau in (0.0, 0.5, 1.0, 2.0):
        model = sigma ** 2 * math.exp(-tau / a) * (1.0 if which == "longitudinal" else 1 - tau / (2 * a))
        got = _autocov(x, int(round(tau / dt)))
        assert abs(got - model) < 4 * se, (tau, got, model, se)
    # the PSD at low frequency: the Dryden spectra at omega -> 0 (one-sided, per rad/s):
    # Phi(0) = sigma^2 2a/pi (u) and sigma^2 a/pi (v, w); Welch estimate, 4 standard errors
    from scipy.signal import welch

    f, pxx = welch(x, fs=1 / dt, nperseg=8192)
    band = (f > 0.005) & (f < 0.03)  # omega a << 1
    phi0 = sigma ** 2 * (2 * a if which == "longitudinal" else a) / math.pi
    got = float(np.mean(pxx[band])) / (2 * math.pi)  # per Hz -> per rad/s
    n_seg_bins = band.sum() * (2 * n // 8192 - 1)
    omega = 2 * math.pi * f[band]
    shape = (1 / (1 + (a * omega) ** 2) if which == "longitudinal"
             else (1 + 3 * (a * omega) ** 2) / (1 + (a * omega) ** 2) ** 2)
    assert abs(got - phi0 * float(np.mean(shape))) < 4 * phi0 / math.sqrt(n_seg_bins), (got, phi0)


def test_reproducible_by_seed_and_independent_of_how_it_is_asked():
    kw = dict(speed_m_s=5.0, from_deg=270.0, w20_m_s=TURBULENCE_W20_M_S["moderate"], seed=7)
    a, b, c = SteadyTurbulentWind(**kw), SteadyTurbulentWind(**kw), SteadyTurbulentWind(**{**kw, "seed": 8})
    t = np.linspace(0.0, 90.0, 9001)
    fa = a.external_at(t)
    # asked in another order (late times first, then one at a time): the same numbers
    b.external_at(np.array([80.0]))
    fb = np.column_stack([b.external_at(np.array([x])) for x in t[::500]])
    assert np.array_equal(fa[:, ::500], fb)
    assert not np.allclose(fa, c.external_at(t))
    assert tuple(a.external(12.345, None)) == tuple(SteadyTurbulentWind(**kw).external_at(np.array([12.345]))[:, 0])


def test_steady_part_direction_and_drag_force():
    w = SteadyTurbulentWind(speed_m_s=5.0, from_deg=270.0, drag_area_m2=0.1)  # from the west, no turbulence
    # towards +x (east): F = 1/2 rho CdA V^2 = 0.5 1.225 0.1 25 = 1.53125 N
    assert np.allclose(w.external_at(np.array([0.0, 5.0]))[:3].T, [[1.53125, 0, 0]] * 2)
    n = SteadyTurbulentWind(speed_m_s=2.0, from_deg=0.0, drag_area_m2=0.1)  # from the north: towards -y
    assert np.allclose(n.external_at(np.array([1.0]))[:3, 0], [0.0, -0.245, 0.0])
    late = SteadyTurbulentWind(speed_m_s=5.0, from_deg=270.0, start_s=3.0)
    assert tuple(late.external(2.999, None)) == (0.0,) * 7 and late.external(3.0, None)[0] > 0
    # the gust in the air velocity: u along the wind, v to its left, w up
    t = SteadyTurbulentWind(speed_m_s=5.0, from_deg=270.0, w20_m_s=7.7, seed=1)
    g = t.gust_m_s(np.array([10.0]))[0]
    assert np.allclose(t.air_velocity_m_s(np.array([10.0]))[0], [5.0 + g[0], g[1], g[2]])
    with pytest.raises(ValueError, match="mean wind"):
        SteadyTurbulentWind(speed_m_s=0.0, w20_m_s=7.7)
    assert isinstance(make_wind("dryden", speed_m_s=3.0), SteadyTurbulentWind)
    assert GUST_STEP_S == 0.01


def test_wind_table_is_validated_like_every_key():
    base = HOLD.read_text()
    m = load_mission(HOLD)
    assert m.wind.speed_m_s == 5.0 and m.wind.turbulence == "light" and m.wind.height_m == 2.5
    assert m.wind_model()[0] == "dryden"
    for edit, key, words in (
            (('turbulence = "light"', 'turbulence = "gale"'), "wind.turbulence", "'gale' is not one of: none, light"),
            (("speed_m_s = 5.0", "speed_m_s = 40.0"), "wind.speed_m_s", "must be <= 30"),
            (("from_deg = 270.0", "from_deg = 400.0"), "wind.from_deg", "compass degrees the wind blows from"),
            (("seed = 1", "seed = 1\nturbulence_w20_m_s = 3.0"), "wind.turbulence_w20_m_s", "not both"),
            (("seed = 1", "seed = 1\ngusts = 2"), "wind.gusts", "valid keys: speed_m_s, from_deg, turbulence"),
            (("speed_m_s = 5.0", "speed_m_s = 0.0"), "wind.speed_m_s", "needs a mean wind")):
        with pytest.raises(MissionError) as e:
            parse_mission(base.replace(*edit), "x.toml")
        assert e.value.key == key and words in e.value.problem, str(e.value)
    with pytest.raises(MissionError, match="sitl.wind: 'case2' and a \\[wind\\] table: one wind at a time"):
        parse_mission(base + '\n[sitl]\nwind = "case2"\n', "x.toml")


def test_ardupilot_mapping_of_the_steady_plus_turbulence_case():
    m = load_mission(AP_HOLD)
    v = ardupilot_sim_wind(m.wind)
    assert v == pytest.approx({"SIM_WIND_SPD": 5.0, "SIM_WIND_DIR": 270.0, "SIM_WIND_TURB": 1.5147635,
                               "SIM_WIND_DIR_Z": 0.0, "SIM_WIND_T": 1.0})


def test_sim_and_the_builtin_sitl_fly_the_wind_case(tmp_path, capsys):
    assert main(["sim", "--mission", str(HOLD), "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["wind"] == "dryden" and sim["status"] == "completed"
    # the steady 1.5 N push and the gusts move it: measured max 4.8 cm, rms 2.5 cm (PID, SITL gains)
    assert 0.01 < sim["max_deviation_m"] < 0.2
    calm = HOLD.read_text().split("\n[wind]\n")[0]
    (tmp_path / "calm.toml").write_text(calm)
    assert main(["sim", "--mission", str(tmp_path / "calm.toml"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["max_deviation_m"] < 0.2 * sim["max_deviation_m"]
    assert main(["fly", str(HOLD), "--out", str(tmp_path / "fly"), "--json"]) == 0
    fly = json.loads(capsys.readouterr().out)
    assert fly["outcome"] == "completed" and 0.01 < fly["max_deviation_m"] < 0.2


def test_wind_against_a_px4_flavoured_autopilot_is_refused_before_arming(tmp_path, capsys):
    """[wind] over --connect sets ArduPilot SITL's SIM_WIND_*: a PX4 (here the built-in SITL as its
    own process) has none, and the flight is refused with one line, nothing armed."""
    instance = 14
    log = open(tmp_path / "sitl.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "--instance", str(instance), "--no-gcs", "--lockstep"],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:  # lockstep: refused before arming whatever the machine's load (the wall clock is not the subject)
        rc = main(["fly", str(HOLD), "--connect", f"udpin:127.0.0.1:{14540 + instance}", "--lockstep",
                   "--out", str(tmp_path / "o"), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 1, err
        assert "[wind] against a real autopilot sets ArduPilot SITL's SIM_WIND_* parameters; this vehicle is px4" in err
        assert "Traceback" not in err
        summary = json.loads((tmp_path / "o" / "summary.json").read_text())
        assert summary["outcome"] == "aborted"
    finally:
        proc.terminate()
        proc.wait(10)
        log.close()


def test_standalone_sitl_takes_the_dryden_wind_from_its_command_line():
    import argparse

    import sitl.cli as sitl_cli

    p = argparse.ArgumentParser()
    sitl_cli.add_arguments(p)
    vehicle, _ = sitl_cli.build(p.parse_args(["--wind", "dryden", "--wind-speed", "4", "--wind-from", "90",
                                              "--turbulence", "moderate", "--seed", "3"]))
    w = vehicle.wind
    assert isinstance(w, SteadyTurbulentWind)
    assert (w.speed_m_s, w.from_deg, w.w20_m_s, w.seed) == (4.0, 90.0, TURBULENCE_W20_M_S["moderate"], 3)
    assert w.mean_m_s[0] == pytest.approx(-4.0)  # from the east: blowing west
    with pytest.raises(ValueError, match="needs a mean wind"):
        sitl_cli.build(p.parse_args(["--wind", "dryden", "--wind-speed", "0"]))


def test_real_autopilot_run_announces_the_builtin_only_wind_keys():
    notices = load_mission(AP_HOLD).notices_for_real_autopilot()
    assert any("wind.seed = 1: ignored: the built-in simulator's setting" in n for n in notices), notices
    assert not any("wind.speed_m_s" in n or "wind.from_deg" in n for n in notices)
