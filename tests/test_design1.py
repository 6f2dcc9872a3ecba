"""Design I reproduction (spec §9, rows D1-*): the "Proposed check" of every row, on the runs
of ``mavquad reproduce design1`` (studies/reproduce.py), flown from missions/thesis/.

The D1 missions carry gains tuned by one procedure for all three controllers
(docs/design1.md); the rows marked "-spec10" fly the spec §10 gains. Where a thesis claim
does not hold in our implementation the test asserts what we measured, with a comment, and
docs/design1.md says so. Numbers in the comments: direct runs, RK4 at 1 ms, controllers at
250 Hz (the sign() runs at 1 kHz).
"""

from __future__ import annotations

import json

import pytest

from mavquad.cli import _sim_setup, build_parser, main
from mavquad.mission import load_mission
import studies.reproduce as rep
from studies.direct import scenario_from_mission


@pytest.fixture(scope="module")
def result():
    return rep.reproduce_design1(out_dir=None, jobs=2)


@pytest.fixture(scope="module")
def scen(result):
    return result["scenarios"]


def axes(m, key="max_deviation_axis_m"):
    return m[key]


def test_every_run_completes_and_reports_the_table_metrics(scen):
    for sid, runs in scen.items():
        for label, m in runs.items():
            for k in ("max_deviation_axis_m", "rms_error_axis_m", "chattering_n_per_s", "control_effort_N2s"):
                assert m[k] is not None, (sid, label, k)
            if sid != "D1-0-sat":
                assert m["status"] == "completed" and m["all_finite"], (sid, label)


def test_d1_0_all_reach_the_waypoint(result, scen):
    # Proposed check: final error < 2 cm for all three; no NaN. Holds as proposed.
    assert result["checks"]["D1-0"]["passed"]
    for m in scen["D1-0"].values():
        assert m["final_error_m"] < 0.02


def test_d1_0_with_saturating_motors_anti_windup(result, scen):
    # [ADD] the brief's anti-windup check: with the rotor-speed limits on, the HOSMC (its
    # integrators clamped) does not diverge and reaches the waypoint; the PID (conditional
    # integration) too. Measured: the classical SMC with the tuned gains (lambda = 31,
    # the attitude law bang-banging the saturated torques) does not trip the divergence
    # criterion but does not reach the waypoint either (x error up to 1.0 m at 10-15 s); with the
    # spec §10 gains it does (not a thesis claim; docs/design1.md).
    assert result["checks"]["D1-0-sat"]["passed"]
    s = scen["D1-0-sat"]
    assert s["hosmc"]["status"] == "completed" and s["hosmc"]["final_error_m"] < 0.02
    assert s["pid"]["final_error_m"] < 0.02
    assert s["smc"]["max_deviation_m"] > 0.5


def test_d1_s_sign_function(result, scen):
    # Proposed check: motor-force total variation over 10-30 s HOSMC <= 1/10 of SMC; HOSMC max
    # dev < SMC max dev. Holds (measured, sampled: ratio 0.006, 670 vs 104000 N/s; max |e| 2.6 vs 4.7 cm).
    assert result["checks"]["D1-S"]["passed"]
    h, c = scen["D1-S"]["hosmc"], scen["D1-S"]["smc"]
    # The acceptance: with sign() the HOSMC chattering index is at most a tenth of SMC's.
    assert h["chattering_n_per_s"] <= 0.1 * c["chattering_n_per_s"]
    # Per axis, x and y hold; z does not: the SMC's sign() z channel (switching at 1 kHz) holds
    # z within 0.02 cm, the HOSMC's within 0.08 cm. Measured, not the thesis's claim.
    hx, hy, hz = axes(h)
    cx, cy, cz = axes(c)
    assert hx < cx and hy < cy
    assert cz < hz


def test_d1_i_case_one_wind(result, scen):
    # Proposed check: HOSMC x, y max dev < 1 cm and z < 10 cm; HOSMC z max dev < SMC's and < PID's.
    # Holds with the tuned gains (tuned on D1-0, D1-I and D1-II together): HOSMC 0.97 / 0.97 /
    # 1.08 cm (x, y: the tail of the slow lambda = 0.47 approach), SMC z 1.69, PID z 8.7 cm.
    # (With gains tuned on D1-II alone it did not: the SMC held z better, 0.68 against 1.5 cm.)
    s = scen["D1-I"]
    hx, hy, hz = axes(s["hosmc"])
    assert hx < 0.01 and hy < 0.01 and hz < 0.10
    assert hz < axes(s["smc"])[2] < axes(s["pid"])[2]
    assert result["checks"]["D1-I"]["passed"]
    # With the spec §10 gains the whole proposed check holds (z: HOSMC 6.6 < SMC 21 < PID 39 cm).
    assert result["checks"]["D1-I-spec10"]["passed"]


def test_d1_i_m_motor_speeds(result, scen):
    # Proposed check: motor-speed deviation from its local trend, and its rate, larger in 40-43 s
    # and 50-60 s than in 10-30 s. Holds. (As in the spec's scratch run the gust response is a
    # damped overshoot, not a sustained oscillation.)
    assert result["checks"]["D1-I-m"]["passed"]
    w = scen["D1-I-m"]["hosmc"]["motor_speed_windows"]
    for k in ("40-43", "50-60"):
        assert w[k]["dev_rms_rad_s"] > w["10-30"]["dev_rms_rad_s"]
        assert w[k]["rate_rms_rad_s2"] > w["10-30"]["rate_rms_rad_s2"]


def test_d1_i_lambda(result, scen):
    # Proposed check: z max dev grows with lambda_z. Holds, weakly, as in the spec's scratch
    # model: 1.08 cm at lambda_z = 0.58, 1.17 cm at 1.73.
    assert result["checks"]["D1-I-lambda"]["passed"]
    s = scen["D1-I-lambda"]
    assert s["hosmc_lz3"]["gains"]["lambda_pos"][2] == pytest.approx(3 * s["hosmc"]["gains"]["lambda_pos"][2])
    assert axes(s["hosmc_lz3"])[2] > axes(s["hosmc"])[2]


def test_d1_ii_case_two_wind_tuned(result, scen):
    # Proposed check: per-axis ranking HOSMC < SMC < PID; HOSMC max dev < 10 cm; SMC rms in
    # 2-15 cm. The acceptance is the ranking on every axis.
    # Measured with the tuned gains: z ranks as the thesis says (HOSMC 0.30, SMC 0.90, PID 6.4
    # cm); on x and y the tuned SMC is better than the HOSMC (0.86 / 0.83 against 1.37 / 1.48 cm,
    # PID 40.3 / 37.1 cm), and the SMC's RMS error is below 2 cm on every axis (0.25 / 0.25 /
    # 0.41): the "SMC deviates 5-15 cm" of the thesis is a property of its gains, not of the SMC.
    # (Tuned on D1-II alone, the ranking flipped the other way: x, y held, z did not.)
    s = scen["D1-II"]
    h, c, p = (axes(s[k]) for k in ("hosmc", "smc", "pid"))
    for i in (0, 1):
        assert c[i] < h[i] < p[i]
    assert h[2] < c[2] < p[2]
    assert max(h) < 0.10
    assert max(axes(s["smc"], "rms_error_axis_m")) < 0.02
    assert not result["checks"]["D1-II"]["passed"]


def test_d1_ii_case_two_wind_spec10_gains(result, scen):
    # With the spec §10 gains the proposed check holds as proposed, and so does the acceptance
    # (every axis HOSMC < SMC < PID): HOSMC 6.4 / 6.6 / 3.6, SMC 28 / 22 / 8.1, PID 80 / 82 / 45 cm.
    assert result["checks"]["D1-II-spec10"]["passed"]
    s = scen["D1-II-spec10"]
    h, c, p = (axes(s[k]) for k in ("hosmc", "smc", "pid"))
    assert all(a < b < d for a, b, d in zip(h, c, p))


def test_scenario_from_mission_is_the_sim_conversion():
    # reproduce builds its runs exactly as `mavquad sim --mission FILE` does.
    path = rep.MISSIONS_DIR / "hosmc_wind_case1.toml"
    a, ca = scenario_from_mission(load_mission(path))
    b, cb, *_ = _sim_setup(build_parser().parse_args(["sim", "--mission", str(path)]))
    for f in ("waypoints", "duration_s", "params", "dt_s", "control_period_steps", "saturate", "ground",
              "initial_state"):
        assert getattr(a, f) == getattr(b, f), f
    assert type(a.wind) is type(b.wind) and ca.gains == cb.gains and type(ca) is type(cb)


def test_missions_fly_against_an_autopilot_too():
    for path in sorted(rep.MISSIONS_DIR.glob("*.toml")):
        m = load_mission(path)
        m.check_autopilot()
        assert m.start.mode == "takeoff" and m.start.altitude_m == 2.5


def test_cli_reproduce_json_and_files(tmp_path, monkeypatch, capsys):
    # The command on a one-row table (the full one is the module fixture): files and JSON shape.
    monkeypatch.setattr(rep, "SCENARIOS", {"D1-0": rep.SCENARIOS["D1-0"]})
    monkeypatch.setattr(rep, "FIGURES", {"fig_test_pose.png": ("D1-0", "hosmc", "pose"),
                                         "fig_test_forces.png": ("D1-0", "smc", "motor_forces")})
    assert main(["reproduce", "design1", "--out", str(tmp_path), "--json", "--jobs", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["scenarios"]["D1-0"]) == {"hosmc", "smc", "pid"}
    assert out["scenarios"]["D1-0"]["hosmc"]["max_deviation_axis_m"][0] < 0.02
    assert out["checks"]["D1-0"]["passed"]
    # Each run both ways: the continuous one at the top level (the verdict), the sampled one beside.
    h = out["scenarios"]["D1-0"]["hosmc"]
    assert h["integration"] == "continuous" and h["sampled"]["integration"] == "sampled"
    assert h["sampled"]["rate_hz"] == 250.0 and h["sampled"]["max_deviation_axis_m"][0] < 0.02
    assert out["checks"]["D1-0"]["sampled"]["passed"]
    assert (tmp_path / "design1.md").read_text().startswith("# Design I")
    assert json.loads((tmp_path / "design1.json").read_text())["scenarios"].keys() == {"D1-0"}
    assert (tmp_path / "figures" / "fig_test_pose.png").stat().st_size > 1000
    assert (tmp_path / "figures" / "fig_test_forces.png").stat().st_size > 1000


def test_cli_reproduce_rejects_unknown_via(capsys):
    with pytest.raises(SystemExit):
        main(["reproduce", "design1", "--via", "carrier-pigeon"])
    with pytest.raises(ValueError, match="via"):
        rep.run_mission(load_mission(rep.MISSIONS_DIR / "hosmc_waypoint.toml"), via="pigeon")


def test_spec9_rows_with_the_spec10_gains(result, scen):
    # Spec §9 as written: every D1 row with the §10 gains. Measured (continuous; sampled alike):
    # D1-0 final errors HOSMC/SMC 0.0, PID 5.7 mm; D1-S TV 37.8 vs 38,732 N/s, per axis HOSMC
    # 3.00 / 3.51 / 1.42 vs SMC 215 / 3.40 / 0.04 cm (spec §12: 3.0/3.5/1.4, 215/3.5/0) — the check
    # as proposed holds, the per-axis ranking does not (z, and y continuous); D1-I-m holds;
    # D1-I-lambda 6.72 -> 7.09 cm for lambda_z 1 -> 3 (spec §12: 6.7 -> 7.1).
    for row in ("D1-0-spec10", "D1-S-spec10", "D1-I-m-spec10", "D1-I-lambda-spec10"):
        assert result["checks"][row]["passed"], row
        assert result["checks"][row]["sampled"]["passed"], row
    h, c = scen["D1-S-spec10"]["hosmc"], scen["D1-S-spec10"]["smc"]
    assert axes(c)[2] < axes(h)[2] < 0.02 and axes(h)[0] < 0.05 < 2.0 < axes(c)[0]
    lz = scen["D1-I-lambda-spec10"]
    assert tuple(lz["hosmc"]["gains"]["lambda_pos"]) == (1.0, 1.0, 1.0)
    assert tuple(lz["hosmc_lz3"]["gains"]["lambda_pos"]) == (1.0, 1.0, 3.0)
    assert 0.06 < axes(lz["hosmc"])[2] < axes(lz["hosmc_lz3"])[2] < 0.075


def test_continuous_and_sampled_agree_on_every_sat_row(result, scen):
    # Sat rows: continuous and sampled within 1.5 mm per axis (largest: D1-I §10 z, 6.72 vs 6.63 cm),
    # and every D1 check has the same verdict both ways.
    for sid, runs in scen.items():
        for label, m in runs.items():
            assert m["integration"] == "continuous" and m["sampled"]["integration"] == "sampled"
            if sid.startswith("D1-S") or sid == "D1-0-sat":
                continue
            for a, b in zip(axes(m), axes(m["sampled"])):
                assert abs(a - b) < 1.5e-3, (sid, label)
    for row, c in result["checks"].items():
        assert c["passed"] == c["sampled"]["passed"], row
