"""The basin-of-attraction study (studies/basin.py, ``mavquad study basin``), at small N and short
flights so the file runs in seconds. The 1000-sample numbers are in docs/design2_3.md."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mavquad.cli import main
from mavquad.control.stability import coefficients_stable
from studies.basin import DISTRIBUTION, OUTCOMES, basin_study, draw_coefficients

SHORT = dict(duration_s=3.0, settle_window_s=1.0)

# Poles of the sliding cubic at -2 (triple): C4 s^3 + C3 s^2 + g C2 s + g C1 = (s + 2)^3.
FAST_X = (8.0 / 9.81, 12.0 / 9.81, 6.0, 1.0)
FAST_Y = (-8.0 / 9.81, -12.0 / 9.81, 6.0, 1.0)
# Design III Case 3 (spec §7.3): unstable; without adaptation it diverges at 6.56 s.
CASE3_X, CASE3_Y = (1.0, 0.5, 1.0, 2.0), (-2.0, -1.0, 1.0, 3.0)


@pytest.fixture(scope="module")
def small3():
    return basin_study(3, 40, seed=7, **SHORT)


def test_deterministic_given_the_seed(small3):
    again = basin_study(3, 40, seed=7, **SHORT)
    a, b = dict(small3), dict(again)
    a.pop("runtime_s"), b.pop("runtime_s")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    other = basin_study(3, 40, seed=8, **SHORT)
    assert other["per_sample"]["Cx0"] != small3["per_sample"]["Cx0"]


def test_fractions_sum_to_one_and_tables_add_up(small3):
    r = small3
    assert r["samples"] == 40 and r["seed"] == 7
    for mode in ("fixed", "adaptive"):
        assert sum(r["counts"][mode].values()) == 40
        assert sum(r["fractions"][mode].values()) == pytest.approx(1.0)
        by = r["by_initial_stability"][mode]
        assert {o: by["hurwitz"][o] + by["not_hurwitz"][o] for o in OUTCOMES} == r["counts"][mode]
        assert sum(by["hurwitz"].values()) == r["initial_hurwitz"]["count"]
        assert len(r["per_sample"][mode]["outcome"]) == 40
    tr = r["transitions"]
    assert sum(sum(row.values()) for row in tr.values()) == 40
    assert {o: sum(tr[o].values()) for o in OUTCOMES} == r["counts"]["fixed"]
    assert {o: sum(tr[f][o] for f in OUTCOMES) for o in OUTCOMES} == r["counts"]["adaptive"]
    assert r["distribution"]["magnitude_range"] == [0.25, 4.0]
    json.dumps(r, allow_nan=False)  # JSON-ready: no NaN


def test_distribution_covers_the_thesis_cases():
    Cx, Cy = draw_coefficients(20000, seed=1)
    lo, hi = DISTRIBUTION["magnitude_range"]
    assert np.all((np.abs(Cx) >= lo) & (np.abs(Cx) <= hi)) and np.all((np.abs(Cy) >= lo) & (np.abs(Cy) <= hi))
    # wrong signs where the thesis has them (Cx2 < 0: Design II Case III; Cy1 > 0: same), ~25 %
    assert np.mean(Cx[:, 1] < 0) == pytest.approx(0.25, abs=0.02)
    assert np.mean(Cy[:, 0] > 0) == pytest.approx(0.25, abs=0.02)
    assert np.all(Cx[:, 2:] > 0) and np.all(Cy[:, 2:] > 0)
    ok, _ = coefficients_stable(tuple(Cx.T), tuple(Cy.T))
    assert 0.05 < np.mean(ok) < 0.11  # ~7.9 % stable on both axes


def test_known_stable_converges_and_known_unstable_diverges_without_adaptation():
    Cx = np.array([FAST_X, CASE3_X])
    Cy = np.array([FAST_Y, CASE3_Y])
    r = basin_study(3, None, coefficients=(Cx, Cy), duration_s=10.0, settle_window_s=2.0)
    ps = r["per_sample"]
    assert r["coefficients"] == "given" and r["seed"] is None
    assert ps["initial_hurwitz"] == [True, False]
    assert ps["initial_margin_1_s"][0] == pytest.approx(1.0, rel=1e-6)  # min(K = 1, 2)
    assert ps["fixed"]["outcome"] == ["converged", "diverged"]
    assert ps["fixed"]["final_error_m"][0] < 1e-3
    assert ps["fixed"]["final_error_m"][1] is None
    assert 5.0 < ps["fixed"]["diverged_at_s"][1] < 8.0
    assert r["by_initial_stability"]["fixed"]["hurwitz"]["converged"] == 1
    assert r["by_initial_stability"]["fixed"]["not_hurwitz"]["diverged"] == 1
    # With the adaptation, D3-3 survives the 10 s (it converges by 60 s: docs/design2_3.md).
    assert r["per_sample"]["adaptive"]["outcome"][1] != "diverged"


def test_design2_runs_and_bad_inputs():
    r = basin_study(2, 8, seed=0, duration_s=2.0, settle_window_s=1.0)
    assert r["controller"] == "adaptive_pd" and r["scenario"]["waypoint_m"] == [0.5, 0.5, 0.5]
    assert sum(r["counts"]["adaptive"].values()) == 8
    for bad in (dict(design=1, samples=4), dict(design=4, samples=4), dict(design=3, samples=0),
                dict(design=3, samples=-3), dict(design=3, samples=2.5)):
        with pytest.raises(ValueError):
            basin_study(bad["design"], bad["samples"], **SHORT)
    with pytest.raises(ValueError):
        basin_study(3, 4, duration_s=3.0, settle_window_s=5.0)


def test_cli_json_and_out(tmp_path, capsys):
    out = tmp_path / "basin"
    code = main(["study", "basin", "--design", "3", "--samples", "12", "--seed", "3", "--duration", "2",
                 "--settle-window", "1", "--json", "--out", str(out)])
    stdout, err = capsys.readouterr()
    assert code == 0, err
    lines = stdout.strip().splitlines()
    assert len(lines) == 1
    r = json.loads(lines[0])
    assert r["design"] == 3 and r["samples"] == 12 and r["seed"] == 3
    assert sum(r["fractions"]["adaptive"].values()) == pytest.approx(1.0)
    saved = json.loads((out / "basin.json").read_text())
    assert saved["counts"] == r["counts"]
    png = (out / "basin.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_cli_text_summary(capsys):
    code = main(["study", "basin", "--design", "2", "--samples", "4", "--duration", "1", "--settle-window", "0.5"])
    stdout, err = capsys.readouterr()
    assert code == 0, err
    assert "basin study: design 2" in stdout and "adaptive" in stdout


@pytest.mark.parametrize("argv", [
    ["--design", "3", "--samples", "0"],
    ["--design", "3", "--samples", "-5"],
    ["--design", "1", "--samples", "10"],
    ["--design", "4", "--samples", "10"],
])
def test_cli_bad_input_exit_2(capsys, argv):
    code = main(["study", "basin", *argv, "--duration", "1", "--settle-window", "0.5"])
    _, err = capsys.readouterr()
    assert code == 2
    assert err.startswith("mavquad: error: ")


def test_thesis_distribution_resembles_the_thesis_sets():
    from studies.basin import THESIS_DISTRIBUTION, _draw_thesis, coefficient_class

    Cx, Cy, gamma = _draw_thesis(20000, seed=2, design=2)
    lo, hi = THESIS_DISTRIBUTION["magnitude_range"]
    assert np.all((np.abs(Cx) >= lo) & (np.abs(Cx) <= hi)) and np.all((np.abs(Cy) >= lo) & (np.abs(Cy) <= hi))
    wrong_x = np.any(np.sign(Cx) != np.array([1, 1, 1, 1]), axis=1)
    wrong_y = np.any(np.sign(Cy) != np.array([-1, -1, 1, 1]), axis=1)
    assert np.array_equal(wrong_x, wrong_y)  # a wrong-sign sample has one wrong C1/C2 on each axis
    assert np.mean(wrong_x) == pytest.approx(1 / 6, abs=0.01)
    assert np.all(np.sum(np.sign(Cx) != np.array([1, 1, 1, 1]), axis=1) <= 1)
    assert gamma.min() >= 0.1 / 10 ** 0.5 and gamma.max() <= 0.1 * 10 ** 0.5
    ok, _ = coefficients_stable(tuple(Cx.T), tuple(Cy.T))
    cls = coefficient_class(Cx, Cy, np.asarray(ok))
    assert np.array_equal(cls == 2, wrong_x)


def test_both_integrations_per_class_split():
    r = basin_study(2, 12, seed=4, duration_s=2.0, settle_window_s=1.0, distribution="thesis", integration="both")
    assert r["integration"] == "continuous" and r["sampled"]["integration"] == "sampled"
    assert r["distribution_name"] == "thesis" and len(r["per_sample"]["gamma"]) == 12
    for view in (r, r["sampled"]):
        for mode in ("fixed", "adaptive"):
            total = {o: sum(view["by_class"][mode][c][o] for c in view["by_class"][mode]) for o in OUTCOMES}
            assert total == view["counts"][mode]
    assert sum(r["class_counts"].values()) == 12
    assert len(r["per_sample"]["sampled"]["adaptive"]["outcome"]) == 12
    json.dumps(r, allow_nan=False)
    with pytest.raises(ValueError):
        basin_study(2, 4, distribution="narrow", **SHORT)
    with pytest.raises(ValueError):
        basin_study(2, 4, integration="exact", **SHORT)
