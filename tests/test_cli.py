"""The ``mavquad`` command (``mavquad sim``) through its real entry points."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mavquad.cli import main
from mavquad.plots import FIGURE_NAMES
from mavquad.record import FlightRecord

METRIC_KEYS = ("final_error_m", "max_deviation_m", "rms_error_m", "settling_time_s", "max_tilt_deg",
               "chattering_n_per_s", "diverged")


def run_json(capsys, *args) -> dict:
    code = main(["sim", *args, "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1, out
    return json.loads(lines[0])


def test_console_entry_json_thesis_row():
    # The real console entry (python -m mavquad), thesis D1-0 PID row.
    p = subprocess.run([sys.executable, "-m", "mavquad", "sim", "--controller", "pid", "--waypoint", "1", "1", "1",
                        "--duration", "15", "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1
    m = json.loads(lines[0])
    for k in METRIC_KEYS:
        assert k in m, k
    assert m["diverged"] is False and m["status"] == "completed"
    assert m["final_error_m"] < 0.02
    assert m["waypoint_m"] == [1.0, 1.0, 1.0] and m["controller"] == "pid" and m["wind"] == "none"


def test_console_entry_bad_input_is_one_clean_line():
    p = subprocess.run([sys.executable, "-m", "mavquad", "sim", "--motor-lag", "0.05"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().splitlines() == [p.stderr.strip()]
    assert p.stderr.startswith("mavquad: error:") and "--limits" in p.stderr
    assert p.stdout == ""


def test_text_summary(capsys):
    assert main(["sim", "--duration", "2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("pid to [1.0, 1.0, 1.0] (wind none): completed")
    assert "final error" in out and "max deviation" in out and "chattering" in out


def test_out_dir_writes_everything(tmp_path, capsys):
    out = tmp_path / "run" / "nested"
    m = run_json(capsys, "--duration", "2", "--out", str(out))
    csv = (out / "record.csv").read_text().splitlines()
    header = csv[0].split(",")
    assert header[:4] == ["t_s", "x", "y", "z"] and "F1" in header and "Wz" in header
    rows = np.loadtxt(out / "record.csv", delimiter=",", skiprows=1)
    assert rows.shape == (2001, len(header)) and np.isfinite(rows).all()
    rec = FlightRecord.load_npz(out / "record.npz")
    assert len(rec) == 2001 and rec.meta["controller"] == "pid"
    np.testing.assert_allclose(rec.position_m, rows[:, 1:4], rtol=1e-8, atol=1e-12)
    saved = json.loads((out / "metrics.json").read_text())
    assert saved == m
    for name in FIGURE_NAMES:
        png = out / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert len(FIGURE_NAMES) == 5


@pytest.mark.parametrize("args, needle", [
    (["--waypoint", "1", "nan", "1"], "finite"),
    (["--waypoint", "1", "inf", "1"], "finite"),
    (["--waypoint", "1", "x", "1"], "not a number"),
    (["--duration", "-5"], "positive"),
    (["--duration", "0"], "positive"),
    (["--duration", "nan"], "finite"),
    (["--dt", "0"], "positive"),
    (["--motor-lag", "0.05"], "--limits"),
    (["--motor-lag", "-0.05", "--limits"], "motor-lag"),
    (["--wind", "bogus"], "bogus"),
    (["--controller", "smc9"], "smc9"),
    (["--control-rate", "0"], "positive"),
    (["--interface", "attitude"], "needs --mission"),
    (["--interface", "rates", "--mission", "missions/thesis/pid_waypoint.toml", "--wind", "case2"], "--wind"),
    (["--interface", "attitude", "--mission", "missions/thesis/pid_waypoint.toml", "--dt", "0.002"], "--dt"),
    (["--interface", "bogus"], "bogus"),
])
def test_bad_input_is_a_clean_error(capsys, args, needle):
    try:
        code = main(["sim", *args])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    out, err = capsys.readouterr()
    assert code not in (0, None)
    assert "Traceback" not in err and out == ""
    last = err.strip().splitlines()[-1]
    assert "error:" in last and needle in last


@pytest.mark.parametrize("args", [["--duration", "1e300", "--dt", "1e-300"], ["--dt", "1e-320"],
                                  ["--duration", "0.0001"]])
def test_absurd_step_counts_are_a_clean_error(capsys, args):
    # No step count (overflow) or zero physics steps: an error, not a traceback or an empty flight.
    code = main(["sim", *args, "--json"])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert err.startswith("mavquad: error:") and len(err.strip().splitlines()) == 1


def test_unwritable_out_dir(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    code = main(["sim", "--duration", "0.2", "--out", str(blocker / "sub")])
    out, err = capsys.readouterr()
    assert code != 0
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mavquad: error:")


def test_case2_wind_60s(capsys):
    m = run_json(capsys, "--wind", "case2", "--duration", "60")
    assert m["diverged"] is False and m["wind"] == "case2"
    assert m["max_deviation_m"] is not None and 0.3 < m["max_deviation_m"] < 1.5


def test_limits_ground_and_control_rate(capsys):
    m = run_json(capsys, "--limits", "--ground", "--motor-lag", "0.02", "--control-rate", "250",
                 "--duration", "5", "--waypoint", "0", "0", "1")
    assert m["diverged"] is False
    assert m["min_motor_force_N"] >= 0.0
    assert m["final_error_m"] < 0.2


def test_diverged_run_reports_not_raises(capsys):
    # A 0.5 s physics step with 1 s of flight is numerically hopeless: reported, exit 0.
    m = run_json(capsys, "--dt", "0.5", "--duration", "20")
    assert m["diverged"] is True and m["status"] == "diverged" and "reason" in m
    assert all(v is None or not isinstance(v, float) or math.isfinite(v) for v in m.values())
