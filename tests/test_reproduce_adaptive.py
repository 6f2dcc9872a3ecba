"""``mavquad reproduce design2|design3`` (studies/reproduce_adaptive.py) on a subset of the rows.

The full runs (every D2/D3 row, direct and over MAVLink) are measured in docs/design2_3.md,
"Reproduction and MAVLink"; here: the JSON shape and the checks on short rows (D2-I and
D2-II-0 diverge within 10 s; D3-1-0 / D3-1 are the 60 s pair whose D3-1 check compares them),
one MAVLink row (D2-II-0: a diverging one, the bridge aborts on loss of control within a few
seconds) plus D3-1 over MAVLink shortened to 5 s (``mavlink_duration_s``) for the coefficients
read back from ``record.meta["internals"]``, and the CLI path (the design's scenario table
narrowed to D2-II-0 with monkeypatch) and bad input.
"""

from __future__ import annotations

import json

import pytest

import studies.reproduce_adaptive as ra
from mavquad.cli import main
from studies.reproduce import _json_safe

SUMMARY_KEYS = {"status", "converged", "diverged", "diverged_at_s", "final_error_m", "final_coefficients",
                "final_hurwitz", "final_margin_1_s", "time_to_converge_s", "check", "metrics", "mission"}


@pytest.fixture(scope="module")
def d3(tmp_path_factory):
    out = tmp_path_factory.mktemp("design3")
    res = ra.reproduce_adaptive("design3", out, scenarios=("D3-1-0", "D3-1"), jobs=2)
    ra.write_report(res, out)
    return res, out


@pytest.fixture(scope="module")
def d2_mavlink():
    return ra.reproduce_adaptive("design2", None, via="mavlink", scenarios=("D2-I", "D2-II-0"), jobs=2)


def test_json_shape(d3):
    res, out = d3
    assert set(res["scenarios"]) == {"D3-1-0", "D3-1"}
    for s in res["scenarios"].values():
        assert SUMMARY_KEYS <= set(s)
        assert set(s["check"]) >= {"check", "passed", "verdict"}
        assert set(s["final_coefficients"]) == {"Cx", "Cy"} and len(s["final_coefficients"]["Cx"]) == 4
    js = json.loads((out / "design3.json").read_text())
    assert set(js["scenarios"]) == {"D3-1-0", "D3-1"}
    assert json.loads(json.dumps(_json_safe(res)))["design"] == "design3"
    md = (out / "design3.md").read_text()
    assert "| D3-1 |" in md and "reproduced" in md


def test_design3_rows_reproduce(d3):
    res, out = d3
    s0, s1 = res["scenarios"]["D3-1-0"], res["scenarios"]["D3-1"]
    assert not s0["diverged"] and not s0["converged"] and s0["final_hurwitz"] is False
    assert s1["converged"] and s1["final_hurwitz"] and s1["final_margin_1_s"] > 0.05
    assert s1["final_error_m"] < 0.02 and 30.0 < s1["time_to_converge_s"] < 55.0
    assert s1["final_coefficients"]["Cx"][0] < 0.2  # the auto-tuner shrinks C1 (docs/design2_3.md)
    assert s0["check"]["passed"] and s1["check"]["passed"]
    for name in ("fig26_autotune_pd_case1_fixed_pose.png", "fig27_autotune_pd_case1_pose.png",
                 "fig28_autotune_pd_case1_coefficients.png"):
        assert (out / "figures" / name).stat().st_size > 10_000


def test_design2_direct_and_mavlink(d2_mavlink):
    d2i, d2ii0 = d2_mavlink["scenarios"]["D2-I"], d2_mavlink["scenarios"]["D2-II-0"]
    # direct: D2-I (§10.4) not reproduced, and the measured behaviour held; D2-II-0 reproduced
    assert d2i["diverged"] and 5.0 < d2i["diverged_at_s"] < 15.0 and d2i["final_hurwitz"] is False
    c = d2i["check"]
    assert not c["passed"] and c["verdict"] == "not reproduced" and c["measured_held"] is True
    assert d2ii0["diverged"] and d2ii0["diverged_at_s"] < 10.0 and d2ii0["check"]["passed"]
    # through the bridge: the bridge aborts on loss of control (no record), the time and the
    # coefficients of the controller at the abort are kept
    for s in (d2i, d2ii0):
        m = s["mavlink"]
        assert m["status"] == "aborted" and "loss of control" in m["reason"]
        assert m["diverged"] and not m["converged"] and m["metrics"]["status"] == "aborted"
    m = d2ii0["mavlink"]
    assert 0.0 < m["diverged_at_s"] < 10.0 and m["check"]["passed"]
    assert m["final_coefficients"] == m["initial_coefficients"]  # fixed PD
    assert "Direct vs through MAVLink" in ra.markdown_table(d2_mavlink)


def test_mavlink_coefficients_from_internals():
    # D3-1 over MAVLink shortened to 5 s: completes; the final coefficients are the last 10 Hz
    # internals sample of record.meta["internals"], and they have adapted (C1 shrinking).
    res = ra.reproduce_adaptive("design3", None, via="mavlink", scenarios=("D3-1",), jobs=2,
                                mavlink_duration_s={"D3-1": 5.0})
    m = res["scenarios"]["D3-1"]["mavlink"]
    assert m["status"] == "completed" and not m["diverged"] and m["duration_s"] == 5.0
    assert m["t_end_s"] == pytest.approx(5.0, abs=0.01)
    cx = m["final_coefficients"]["Cx"]
    assert cx != [1.0, 1.0, 1.0, 1.0] and cx[0] < 1.0
    assert m["final_hurwitz"] is not None


def test_cli_json_and_default_out(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(ra.SCENARIOS, "design2", tuple(s for s in ra.SCENARIOS["design2"] if s.sid == "D2-II-0"))
    monkeypatch.chdir(tmp_path)
    assert main(["reproduce", "design2", "--json", "--jobs", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    s = out["scenarios"]["D2-II-0"]
    assert s["diverged"] and s["converged"] is False and s["check"]["passed"] is True
    assert (tmp_path / "runs" / "design2" / "design2.md").is_file()
    assert (tmp_path / "runs" / "design2" / "design2.json").is_file()


@pytest.mark.parametrize("argv", [["reproduce", "design4"], ["reproduce", "design3", "--via", "telepathy"]])
def test_cli_rejects_bad_choices(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2


def test_cli_bad_jobs_and_bad_scenario(tmp_path, capsys):
    assert main(["reproduce", "design3", "--jobs", "0", "--out", str(tmp_path)]) == 2
    assert "--jobs" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown scenario"):
        ra.reproduce_adaptive("design3", scenarios=("D9-9",))
    with pytest.raises(ValueError, match="design"):
        ra.reproduce_adaptive("design7")
