"""``mavquad tune`` (studies/tune.py): the Optuna study of a controller's position gains.

Short seeded studies through the command line (scenarios of a few seconds, the metrics window
from 1 s) so that each runs in seconds: reproducible from its seed, resumable from SQLite, the
diverging candidate infeasible, best.toml a mission that flies what the trial flew, bad input a
one-line error. The procedure itself (objective, constraints) is docs/design1.md's.
"""

from __future__ import annotations

import io
import json
import math
import sys

import pytest

optuna = pytest.importorskip("optuna")

from mavquad.cli import main  # noqa: E402
from mavquad.mission import load_mission, parse_mission  # noqa: E402
from studies import tune  # noqa: E402

SMC = "missions/thesis/smc_wind_case2.toml"
HOSMC = "missions/thesis/hosmc_wind_case2.toml"
SHORT = ["--scenario", "none:4", "--scenario", "case2:3", "--settle-time", "1"]
#: Long enough for the step to settle (D1-0's 2 cm) before the metrics window: a feasible trial.
SETTLED = ["--scenario", "none:9", "--scenario", "case2:10", "--settle-time", "8"]
#: The grid search's SMC gains (the D1 missions before mavquad tune): feasible on SETTLED.
SMC_GRID = {"lambda_pos_xy": 22.63, "k_pos_xy": 4.0, "lambda_pos_z": 22.63, "k_pos_z": 11.31}


def _tune(capsys, *args) -> tuple:
    code = main(["tune", *map(str, args), "--json"])
    out, err = capsys.readouterr()
    return code, (json.loads(out) if code == 0 else None), err


def _params(report: dict) -> list:
    return [t["params"] for t in sorted(report["top"], key=lambda t: t["number"])]


def _stored_params(url: str, name: str) -> list:
    study = optuna.load_study(study_name=name, storage=url)
    return [t.params for t in sorted(study.trials, key=lambda t: t.number)]


# ------------------------------------------------------------------ the search space

def test_pid_gains_from_natural_frequency_and_damping():
    g = tune.gains_from_params("pid", {"w_xy": 2.0, "zeta_xy": 2.0, "w_z": 5.657, "zeta_z": 2.828})
    # kp = w^2, kd = 2 zeta w, ki = w^3 / 8 (spec §10.3's ratio), rounded to 4 digits
    assert g == {"kp_pos": (4.0, 4.0, 32.0), "kd_pos": (8.0, 8.0, 32.0), "ki_pos": (1.0, 1.0, 22.63)}


def test_search_spaces_cover_the_grid_search_and_are_log_scale():
    for name, space in tune.SEARCH_SPACES.items():
        assert [p.name.rsplit("_", 1)[1] for p in space] == ["xy", "xy", "z", "z"]
        for p in space:
            assert 0 < p.low < p.high
    hosmc = {p.name: (p.low, p.high) for p in tune.SEARCH_SPACES["hosmc"]}
    assert hosmc["lambda_pos_xy"] == pytest.approx((0.25 / math.sqrt(2), 2.0 * math.sqrt(2)))
    assert hosmc["k_sgnS_pos_z"] == pytest.approx((0.25 / math.sqrt(2), 32.0 * math.sqrt(2)))


def test_unknown_controller_has_no_search_space():
    with pytest.raises(ValueError, match="no search space"):
        tune.gains_from_params("autotune_pd", {})


ADAPTIVE = "missions/thesis/adaptive_pd_sitl_waypoint.toml"


def test_adaptive_pd_gains_are_the_coefficients_of_the_searched_cubic():
    from mavquad.control.stability import surface_stability

    g = tune.gains_from_params("adaptive_pd", {"p_xy": 2.0, "w_xy": 20.0, "lambda_z": 2.0, "K_z": 4.0})
    # (s + 2)(s^2 + 32 s + 400) = s^3 + 34 s^2 + 464 s + 800 on both axes, C4 = 1: C2 = 464 / g, C1 = 800 / g
    assert g == {"Cx": (81.55, 47.3, 34.0, 1.0), "Cy": (-81.55, -47.3, 34.0, 1.0), "Cz": (2.0, 1.0), "Kz": 4.0}
    for axis, c in (("x", g["Cx"]), ("y", g["Cy"])):
        st = surface_stability(c, axis, 1.0)
        assert st.hurwitz
        cubic = sorted(st.poles[1:], key=lambda r: r.imag)  # the K pole first, then the cubic's roots
        assert cubic[1] == pytest.approx(-2.0, abs=1e-3)
        assert abs(cubic[2]) == pytest.approx(20.0, rel=1e-3) and -cubic[2].real / abs(cubic[2]) == pytest.approx(0.8, rel=1e-3)
    # the shipped SITL settings (a tune's best trial) are a point of the space, and fly as it says
    own = load_mission(ADAPTIVE).controller.gains
    back = tune.gains_from_params("adaptive_pd", tune.params_from_gains("adaptive_pd", own))
    assert back == {"Cx": tuple(own.Cx), "Cy": tuple(own.Cy), "Cz": tuple(own.Cz), "Kz": own.Kz}
    # the thesis's Case I (its pair undamped), and a Cy that is not Cx's mirror, are not points of the space
    assert tune.params_from_gains("adaptive_pd", load_mission("missions/thesis/adaptive_pd_case1.toml").controller.gains) is None
    assert tune.params_from_gains("adaptive_pd", dict(g, Cy=(-1.0, -1.0, 1.0, 1.0))) is None


def test_an_adaptive_pd_study_writes_a_best_toml_that_flies_its_trial(capsys, tmp_path):
    code, rep, err = _tune(capsys, ADAPTIVE, "--trials", 2, *SETTLED, "--out", tmp_path / "o")
    assert code == 0, err
    assert rep["trials"] == 2 and rep["best"] is not None, rep
    assert set(rep["best"]["gains"]) == {"Cx", "Cy", "Cz", "Kz"}
    m = load_mission(tmp_path / "o" / "best.toml").controller.gains
    for k, v in rep["best"]["gains"].items():
        assert (tuple(getattr(m, k)) if isinstance(v, list) else getattr(m, k)) == (tuple(v) if isinstance(v, list) else v)
    assert (m.Kx, m.gamma_x) == (1.5, 0.1)  # what the space does not search stays as the mission has it


# ------------------------------------------------------------------ objective and constraints

def _run(wind, status="completed", dev=(0.01, 0.02, 0.005), final=0.001, tilt=20.0, peak=15.0, chat=0.5):
    return {"scenario": f"{wind}:1", "wind": wind, "status": status, "reason": "", "max_deviation_axis_m": list(dev),
            "final_error_m": final, "max_tilt_deg": tilt, "peak_motor_force_N": peak, "chattering_n_per_s": chat}


def test_score_objective_is_the_sum_of_the_wind_runs_per_axis_max_deviations():
    obj, c = tune.score([_run("none", dev=(0.5, 0.5, 0.5)), _run("case2")], "direct")
    assert obj == pytest.approx(0.035)
    assert all(v <= 0 for v in c.values()) and set(c) == {"completed", "final_error_m", "max_tilt_deg",
                                                          "chattering_n_per_s", "peak_motor_force_N"}
    assert c["final_error_m"] == pytest.approx(0.001 / 0.02 - 1)


@pytest.mark.parametrize("bad, key", [
    ({"final": 0.021}, "final_error_m"), ({"tilt": 35.5}, "max_tilt_deg"), ({"peak": 20.5}, "peak_motor_force_N")])
def test_score_each_limit_binds(bad, key):
    _, c = tune.score([_run("none", **bad), _run("case2")], "direct")
    assert c[key] > 0 and all(v <= 0 for k, v in c.items() if k != key)


def test_score_chattering_bound_per_via():
    _, direct = tune.score([_run("none"), _run("case2", chat=20.0)], "direct")
    _, sitl = tune.score([_run("none"), _run("case2", chat=20.0)], "sitl")
    assert direct["chattering_n_per_s"] > 0 and sitl["chattering_n_per_s"] < 0
    assert "peak_motor_force_N" not in sitl  # SERVO_OUTPUT_RAW cannot exceed F_max


def test_score_chattering_is_bounded_at_rest_too():
    # A limit cycle at rest (D1-0) is infeasible even when the wind holds the gains off it.
    _, c = tune.score([_run("none", chat=34.0), _run("case2", chat=0.5)], "direct")
    assert c["chattering_n_per_s"] == pytest.approx(34.0 / 1.0 - 1)


def test_score_a_run_that_did_not_complete_is_infeasible_with_no_objective():
    obj, c = tune.score([_run("none", status="aborted"), _run("case2")], "sitl")
    assert obj is None and c["completed"] == 1.0 and c["final_error_m"] == 1.0


def test_a_diverging_candidate_is_infeasible():
    # A corner of the HOSMC's search space (lambda and K2 at their upper bounds) tips over in
    # half a second: both runs diverge, the candidate has no objective and is infeasible.
    space = tune.SEARCH_SPACES["hosmc"]
    corner = {p.name: p.high for p in space}
    r = tune.evaluate("hosmc", tune.gains_from_params("hosmc", corner), HOSMC, ("none:3", "case2:3"),
                      settle_time_s=1.0)
    assert [x["status"] for x in r["runs"]] == ["diverged", "diverged"]
    assert r["objective_m"] is None and not r["feasible"] and r["constraints"]["completed"] == 2.0


# ------------------------------------------------------------------ the study through the CLI

def test_same_seed_same_study_other_seed_other_study(capsys, tmp_path):
    _, a, _ = _tune(capsys, SMC, "--trials", 4, "--seed", 3, *SHORT, "--out", tmp_path / "a")
    _, b, _ = _tune(capsys, SMC, "--trials", 4, "--seed", 3, *SHORT, "--out", tmp_path / "b")
    _, c, _ = _tune(capsys, SMC, "--trials", 4, "--seed", 4, *SHORT, "--out", tmp_path / "c")
    ta, tb = (json.loads((tmp_path / d / "report.json").read_text()) for d in "ab")
    assert a["trials"] == b["trials"] == c["trials"] == 4
    assert ta == tb  # every trial, its gains, runs and constraints; the best trial
    assert (tmp_path / "a" / "history.png").stat().st_size > 0
    pa, pc = ([t["params"] for t in r["all"]] for r in (a, c))
    # trial 0 is the mission's own gains whatever the seed; the sampler's draws follow it
    assert len(pa) == 4 and pa[0] == pc[0] and all(x != y for x, y in zip(pa[1:], pc[1:]))


def test_the_study_does_not_depend_on_where_the_candidates_ran(capsys, tmp_path):
    # batches of 2 told in order: flown in this process or by two worker processes, the same study
    _, here, _ = _tune(capsys, SMC, "--trials", 4, "--batch", 2, *SHORT, "--out", tmp_path / "a")
    _, pool, _ = _tune(capsys, SMC, "--trials", 4, "--jobs", 2, *SHORT, "--out", tmp_path / "b")
    assert here["all"] == pool["all"] and len(here["all"]) == 4


def test_resume_from_sqlite_continues_the_trial_count(capsys, tmp_path):
    url = f"sqlite:///{tmp_path / 'study.db'}"
    code, r3, _ = _tune(capsys, SMC, "--trials", 3, "--storage", url, *SHORT, "--out", tmp_path / "o")
    assert code == 0 and r3["trials"] == 3
    first = _stored_params(url, "smc_wind_case2-direct")
    code, r5, _ = _tune(capsys, SMC, "--trials", 5, "--storage", url, *SHORT, "--out", tmp_path / "o")
    assert code == 0 and r5["trials"] == 5
    after = _stored_params(url, "smc_wind_case2-direct")
    assert after[:3] == first and len(after) == 5
    assert after[3] not in first and after[4] not in first  # continued, not the first draws again
    code, again, _ = _tune(capsys, SMC, "--trials", 5, "--storage", url, *SHORT, "--out", tmp_path / "o")
    assert code == 0 and again["trials"] == 5 and _stored_params(url, "smc_wind_case2-direct") == after


def test_study_marks_an_infeasible_trial_by_its_constraint_and_best_ignores_it(capsys, tmp_path):
    url = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(study_name="smc_wind_case2-direct", storage=url)
    stiff = {p.name: p.high for p in tune.SEARCH_SPACES["smc"]}  # its step's force spike is far beyond 20 N
    study.enqueue_trial(SMC_GRID)
    study.enqueue_trial(stiff)
    code, rep, _ = _tune(capsys, SMC, "--trials", 2, "--storage", url, *SETTLED, "--out", tmp_path / "o")
    assert code == 0
    trials = sorted(optuna.load_study(study_name="smc_wind_case2-direct", storage=url).trials, key=lambda t: t.number)
    assert trials[0].params == pytest.approx(SMC_GRID)
    assert trials[0].user_attrs["feasible"] is True
    assert rep["best"]["number"] == 0 and rep["feasible"] == 1
    # the stiff corner: infeasible by a named Optuna constraint (a positive violation), its measured
    # objective told as it is
    bad = trials[1]
    assert bad.user_attrs["feasible"] is False and bad.value < tune.INFEASIBLE_OBJECTIVE_M
    violations = {k: v for k, v in bad.system_attrs.items() if k.startswith("constraints:")}
    assert violations["constraints:peak_motor_force_N"] > 0 and violations["constraints:completed"] == 0


def test_best_toml_loads_and_flies_the_trial(capsys, tmp_path):
    url = f"sqlite:///{tmp_path / 'study.db'}"
    optuna.create_study(study_name="smc_wind_case2-direct", storage=url).enqueue_trial(SMC_GRID)
    code, rep, _ = _tune(capsys, SMC, "--trials", 2, "--storage", url, *SETTLED, "--out", tmp_path / "o")
    assert code == 0 and rep["best"] is not None
    best = tmp_path / "o" / "best.toml"
    m, base = load_mission(best), load_mission(SMC)
    for k, v in rep["best"]["gains"].items():
        assert tuple(getattr(m.controller.gains, k)) == tuple(v)
    assert (m.name, m.duration_s, m.waypoints, m.sitl, m.controller.interface) == \
        (base.name, base.duration_s, base.waypoints, base.sitl, base.controller.interface)
    # it flies, and it flies what the trial flew: the wind run again from the file
    code = main(["sim", "--mission", str(best), "--duration", "10", "--wind", "case2", "--settle-time", "8", "--json"])
    assert code == 0
    flown = json.loads(capsys.readouterr().out)
    run = next(r for r in rep["best"]["runs"] if r["wind"] == "case2")
    assert flown["max_deviation_axis_m"] == pytest.approx(run["max_deviation_axis_m"], rel=1e-9, abs=1e-12)


def test_via_sitl_flies_each_candidate_through_mavlink(capsys, tmp_path):
    # Through the bridge and the embedded SITL in lockstep (takeoff, offboard, PX4-like inner loop,
    # saturating motors), the grid search's SITL gains enqueued so that both flights complete.
    url = f"sqlite:///{tmp_path / 'study.db'}"
    optuna.create_study(study_name="hosmc_sitl_wind_case2-sitl", storage=url).enqueue_trial(
        {"lambda_pos_xy": 0.5, "k_sgnS_pos_xy": 4.0, "lambda_pos_z": 0.7071, "k_sgnS_pos_z": 11.31})
    code, rep, _ = _tune(capsys, "missions/thesis/hosmc_sitl_wind_case2.toml", "--via", "sitl", "--trials", 1,
                         "--storage", url, "--scenario", "none:3", "--scenario", "case2:4", "--settle-time", "2",
                         "--out", tmp_path / "o")
    assert code == 0
    t = rep["all"][0]
    assert [r["status"] for r in t["runs"]] == ["completed", "completed"], t["runs"]
    assert "peak_motor_force_N" not in t["constraints"] and t["constraints"]["completed"] == 0
    # the motor forces are SERVO_OUTPUT_RAW's, inside the SITL's [0, F_max = 5.3 N]
    assert all(0.0 < r["peak_motor_force_N"] <= 5.31 for r in t["runs"])
    assert all(r["chattering_n_per_s"] is not None for r in t["runs"] if r["wind"] == "case2")


def test_small_study_notes_that_importance_is_not_estimated(capsys, tmp_path):
    code, rep, _ = _tune(capsys, SMC, "--trials", 2, *SHORT, "--out", tmp_path)
    assert code == 0 and rep["importance"] is None
    assert "not estimated" in rep["importance_note"]
    assert not (tmp_path / "importance.png").exists()
    assert "not estimated" in (tmp_path / "report.md").read_text()


def test_progress_bar_counts_trials_on_a_terminal(capsys, monkeypatch, tmp_path):
    from mavquad import progress

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    monkeypatch.setattr(progress, "_quiet", False)
    assert main(["tune", SMC, "--trials", "2", *SHORT, "--out", str(tmp_path)]) == 0
    assert "tune smc_wind_case2" in term.getvalue() and "/2 " in term.getvalue()
    assert "tune smc_wind_case2" not in capsys.readouterr().out


# ------------------------------------------------------------------ the report pieces

def _study_with(values: list) -> "optuna.Study":
    space = tune.SEARCH_SPACES["smc"]
    dist = {p.name: optuna.distributions.FloatDistribution(p.low, p.high, log=True) for p in space}
    study = optuna.create_study()
    study.set_user_attr("mavquad_tune", {"mission": "m", "controller": "smc", "via": "direct", "scenarios": [],
                                         "settle_time_s": 10.0})
    for i, (k_xy, value) in enumerate(values):
        params = {"lambda_pos_xy": 2.0 + 0.1 * (i % 3), "k_pos_xy": k_xy, "lambda_pos_z": 4.0 + 0.2 * (i % 2),
                  "k_pos_z": 3.0 + 0.01 * i}
        study.add_trial(optuna.trial.create_trial(params=params, distributions=dist, value=value,
                                                  user_attrs={"feasible": True, "gains": {}, "runs": []}))
    return study


def test_importance_finds_the_parameter_that_matters(tmp_path):
    # objective driven by k_pos_xy alone: PED-ANOVA must rank it first
    study = _study_with([(k, 0.01 * k) for k in (1.0, 1.5, 2.2, 3.3, 5.0, 7.5, 11.0, 16.0, 1.2, 2.7, 6.1, 13.0)])
    imp, note = tune.param_importances(study)
    assert imp is not None and max(imp, key=imp.get) == "k_pos_xy", (imp, note)
    assert tune._importance_figure(imp, note, tmp_path / "i.png").stat().st_size > 0


def test_mission_text_with_gains_keeps_the_file_and_adds_what_is_missing():
    text = ('[mission]\nname = "m"\nduration_s = 5.0\n\n[vehicle]\npreset = "thesis"\n\n[controller]\nname = "smc"\n'
            'interface = "direct"\nrate_hz = 250.0\n\n[controller.gains]\nlambda_pos = [1.0, 1.0, 1.0]  # why\n\n'
            '[start]\nmode = "hover"\n\n[[waypoints]]\nposition_m = [1.0, 1.0, 1.0]\n')
    new = tune.mission_text_with_gains(text, {"lambda_pos": (2.5, 2.5, 3.0), "k_pos": (4.0, 4.0, 8.0)}, "# hdr")
    assert new.startswith("# hdr\n") and "lambda_pos = [2.5, 2.5, 3]  # why" in new
    g = parse_mission(new).controller.gains
    assert (g.lambda_pos, g.k_pos) == ((2.5, 2.5, 3.0), (4.0, 4.0, 8.0))
    bare = text.replace("[controller.gains]\nlambda_pos = [1.0, 1.0, 1.0]  # why\n\n", "")
    g = parse_mission(tune.mission_text_with_gains(bare, {"k_pos": (4.0, 4.0, 8.0)})).controller.gains
    assert g.k_pos == (4.0, 4.0, 8.0)


# ------------------------------------------------------------------ bad input: one line, exit 2

@pytest.mark.parametrize("argv, says", [
    (["--trials", "0"], "--trials must be >= 1"),
    (["--storage", "postgresql://host/db"], "expected sqlite:///PATH"),
    (["--storage", "sqlite:///no/such/dir/study.db"], "does not exist"),
    (["--scenario", "case9:10"], "expected WIND:SECONDS"),
    (["--scenario", "case2"], "expected WIND:SECONDS"),
    (["--scenario", "none:15"], "at least one wind scenario"),
    (["--scenario", "case2:5"], "no time after the settle time"),
    (["--scenario", "none:5", "--scenario", "case2:20"], "to measure the chattering"),
    (["--via", "sitl", "--integration", "continuous"], "always sampled"),
    (["--jobs", "0"], "--jobs must be >= 1"),
    (["--scenario", "none:15", "--scenario", "dryden:30"], "has no [wind] table"),
    (["--scenario", "dryden:thirty"], "is not a number"),
    (["--scenario", "dryden"], "expected WIND:SECONDS"),
])
def test_bad_options_are_one_line_errors(capsys, tmp_path, argv, says):
    base = ["--trials", "1"] if "--trials" not in argv else []
    code = main(["tune", SMC, *base, *argv, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and says in err, err
    assert err.count("\n") == 1 and err.startswith("mavquad: error: ")


def test_malformed_mission_and_unknown_controller_are_one_line_errors(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[mission\nname = 1\n")
    for path, says in ((bad, "bad.toml"), ("missions/thesis/autotune_pd_case1.toml", "no search space"),
                       (tmp_path / "missing.toml", "missing.toml")):
        code = main(["tune", str(path), "--trials", "1", "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert code == 2 and says in err and err.count("\n") == 1, err


def test_resuming_with_other_settings_is_refused(capsys, tmp_path):
    url = f"sqlite:///{tmp_path / 'study.db'}"
    assert _tune(capsys, SMC, "--trials", 1, "--storage", url, *SHORT, "--out", tmp_path / "o")[0] == 0
    code, _, err = _tune(capsys, SMC, "--trials", 2, "--storage", url, "--scenario", "none:4", "--scenario",
                         "case2:4", "--settle-time", "1", "--out", tmp_path / "o")
    assert code == 2 and "other settings (scenarios" in err and err.count("\n") == 1, err


def test_without_optuna_says_how_to_install_it(capsys, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "optuna", None)  # import optuna -> ImportError
    code = main(["tune", SMC, "--trials", "1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "pip install -e '.[tune]'" in err and err.count("\n") == 1, err


def test_direct_candidates_fly_both_integrations_and_every_run_is_bounded():
    # The thesis's continuous simulation and the sampled flight computer: one run each per
    # scenario; the objective is the worse of the two, the limits hold on all four runs.
    g = tune.gains_from_params("smc", SMC_GRID)
    both = tune.evaluate("smc", g, SMC, ("none:9", "case2:10"), settle_time_s=8.0, integrations=("sampled", "continuous"))
    assert [(r["wind"], r["integration"]) for r in both["runs"]] == [
        ("none", "sampled"), ("none", "continuous"), ("case2", "sampled"), ("case2", "continuous")]
    sums = [sum(r["max_deviation_axis_m"]) for r in both["runs"] if r["wind"] == "case2"]
    assert both["objective_m"] == pytest.approx(max(sums)) and sums[0] != sums[1]
    one = tune.evaluate("smc", g, SMC, ("none:9", "case2:10"), settle_time_s=8.0)
    assert one["objective_m"] == pytest.approx(sums[0])
    with pytest.raises(ValueError, match="distinct values"):
        tune.evaluate("smc", g, SMC, ("none:9", "case2:10"), integrations=("rk45",))


def test_the_first_trial_flies_the_missions_own_gains(capsys, tmp_path):
    # The study's best is never worse than what the mission had: trial 0 is its gains.
    url = f"sqlite:///{tmp_path / 'study.db'}"
    code, rep, _ = _tune(capsys, HOSMC, "--trials", 2, "--storage", url, *SHORT, "--out", tmp_path / "o")
    assert code == 0
    first = sorted(optuna.load_study(study_name="hosmc_wind_case2-direct", storage=url).trials,
                   key=lambda t: t.number)[0]
    mission = load_mission(HOSMC).controller.gains
    assert first.user_attrs["gains"] == {"lambda_pos": list(mission.lambda_pos), "k_sgnS_pos": list(mission.k_sgnS_pos)}


def test_params_from_gains_inverts_the_search_space():
    for name, space in tune.SEARCH_SPACES.items():
        mid = {p.name: math.sqrt(p.low * p.high) for p in space}
        g = tune.gains_from_params(name, mid)
        back = tune.params_from_gains(name, g)
        again = tune.gains_from_params(name, back)
        assert set(again) == set(g) and all(again[k] == pytest.approx(g[k], rel=1e-3) for k in g)
    # not a point of the space: x and y differ, or a gain far outside the bounds
    assert tune.params_from_gains("smc", {"lambda_pos": (1.0, 2.0, 1.0), "k_pos": (4.0, 4.0, 4.0)}) is None
    assert tune.params_from_gains("hosmc", {"lambda_pos": (9.0, 9.0, 1.0), "k_sgnS_pos": (4.0, 4.0, 4.0)}) is None


# ------------------------------------------------------------------ the mission's own wind: dryden:SECONDS

AC_WIND = "missions/ardupilot/hosmc_waypoint_wind.toml"  # ArduCopter's vehicle, 5 m/s from the west


def _own_gains(path: str, controller: str) -> dict:
    g = load_mission(path).controller.gains
    return {p.name[:-3]: tuple(getattr(g, p.name[:-3])) for p in tune.SEARCH_SPACES[controller][:2]}


def test_dryden_scenario_flies_the_missions_wind_and_the_calm_one_does_not(monkeypatch):
    flown = []
    real = tune._fly_direct
    monkeypatch.setattr(tune, "_fly_direct", lambda m, st: flown.append(m) or real(m, st))
    r = tune.evaluate("hosmc", _own_gains(AC_WIND, "hosmc"), AC_WIND, ("none:4", "dryden:4"), settle_time_s=2.0,
                      integrations=("sampled",))
    calm, windy = flown
    assert calm.wind is None and calm.sitl.wind == "none"
    assert windy.wind == load_mission(AC_WIND).wind and windy.sitl.wind == "none"
    # The wind really blows: 5 m/s from the west (CdA 0.41: 2.1 m/s^2) pushes the HOSMC downwind
    # (+x) by about d / K1 = 2.1 / 10 = 0.2 m; across it (y) and in the calm the step settles alike.
    (cx, cy, _), (wx, wy, _) = (run["max_deviation_axis_m"] for run in r["runs"])
    assert [run["wind"] for run in r["runs"]] == ["none", "dryden"]
    assert wx > 0.15 and wx > 8 * cx, r["runs"]
    assert wy < 0.05 and cy < 0.05
    assert r["objective_m"] == pytest.approx(sum(r["runs"][1]["max_deviation_axis_m"]))


def test_dryden_scenario_is_seeded_by_the_wind_table(tmp_path):
    # The same [wind] seed, the same gusts: a candidate is reproducible; another seed, other gusts.
    gusty = tmp_path / "gusty.toml"
    gusty.write_text(open(AC_WIND).read().replace("turbulence_w20_m_s = 0.27", "turbulence_w20_m_s = 7.7"))
    other = tmp_path / "other.toml"
    other.write_text(gusty.read_text().replace("seed = 1", "seed = 2"))
    g = _own_gains(AC_WIND, "hosmc")

    def run(path):
        return tune.evaluate("hosmc", g, str(path), ("dryden:4",), settle_time_s=2.0,
                             integrations=("sampled",))["runs"][0]["max_deviation_axis_m"]

    assert run(gusty) == run(gusty)
    assert run(other) != run(gusty)


def test_dryden_scenario_through_the_sitl_blows_in_the_candidates_flight(capsys, tmp_path):
    # Through the bridge and the embedded SITL (take-off, offboard, saturating motors): the
    # mission's [wind] on the candidate, not on the calm step.
    code, rep, _ = _tune(capsys, AC_WIND, "--via", "sitl", "--trials", 1, "--scenario", "none:4",
                         "--scenario", "dryden:5", "--settle-time", "3", "--out", tmp_path / "o")
    assert code == 0
    calm, windy = rep["all"][0]["runs"]
    assert (calm["scenario"], windy["scenario"]) == ("none:4", "dryden:5")
    assert [calm["status"], windy["status"]] == ["completed", "completed"]
    assert windy["max_deviation_axis_m"][0] > 0.1 > calm["max_deviation_axis_m"][0], (calm, windy)
    assert rep["settings"]["scenarios"] == ["none:4", "dryden:5"]
