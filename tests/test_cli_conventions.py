"""Command-line conventions (issue 17, part 3), through the real entry points.

``--version``; the global options (``-v``, ``-q``) before or after the command's name; progress
bars on stderr, on a terminal only, never on stdout; ``--quiet``; MAVLink ids from pymavlink.
"""

from __future__ import annotations

import fcntl
import io
import json
import os
import pty
import select
import struct
import subprocess
import sys
import termios
from importlib.metadata import version
from pathlib import Path

import pytest

from mavquad.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
BASIN = ["study", "basin", "--design", "3", "--samples", "4", "--duration", "1", "--settle-window", "0.5", "--json"]


def _mavquad(*args, timeout_s: float = 180.0, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mavquad", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout_s, cwd=REPO, env=None if env is None else {**os.environ, **env})


def _mavquad_stderr_on_a_terminal(*args, timeout_s: float = 180.0) -> tuple[int, str, str]:
    """Run mavquad with stderr on a pseudo-terminal (as in a shell) and stdout on a pipe (as
    ``| jq``): (exit code, stdout, what the terminal showed)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a 100-column terminal
    p = subprocess.Popen([sys.executable, "-m", "mavquad", *map(str, args)], stdout=subprocess.PIPE,
                         stderr=slave, stdin=subprocess.DEVNULL, cwd=REPO)
    os.close(slave)
    shown = bytearray()
    while True:
        r, _, _ = select.select([master], [], [], timeout_s)
        if not r:
            p.kill()
            raise AssertionError(f"mavquad {' '.join(args)} gave nothing for {timeout_s} s")
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        shown += chunk
    out = p.stdout.read().decode()
    p.wait(timeout=timeout_s)
    os.close(master)
    return p.returncode, out, shown.decode(errors="replace")


# ------------------------------------------------------------------ --version

def test_version_is_the_installed_package_version():
    r = _mavquad("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"mavquad {version('mavquad')}"


# ------------------------------------------------------------------ global options anywhere

@pytest.mark.parametrize("argv", [
    ["-v", "plot", "x.tlog"], ["plot", "x.tlog", "-v"], ["plot", "-v", "x.tlog", "--json"],
    ["-v", "study", "basin", "--design", "2", "--samples", "3"],
    ["study", "basin", "--design", "2", "--samples", "3", "--verbose"],
    ["study", "-v", "basin", "--design", "2", "--samples", "3"],
    ["fly", "m.toml", "-v"], ["sim", "--verbose"], ["sitl", "-v"], ["reproduce", "design1", "-v"],
    ["tune", "m.toml", "--trials", "1", "--out", "o", "-v"], ["-v", "tune", "m.toml", "--trials", "1", "--out", "o"],
])
def test_verbose_before_or_after_the_command(argv):
    args = build_parser().parse_args(argv)
    assert args.verbose is True and args.quiet is False


@pytest.mark.parametrize("argv", [["-q", "sim"], ["sim", "-q"], ["sim", "--quiet"], ["study", "basin", "--design",
                                                                                   "2", "--samples", "3", "-q"]])
def test_quiet_before_or_after_the_command(argv):
    args = build_parser().parse_args(argv)
    assert args.quiet is True and args.verbose is False


def test_neither_given_means_off():
    args = build_parser().parse_args(["sim"])
    assert args.verbose is False and args.quiet is False


def test_verbose_after_the_command_logs_as_before_it():
    # the real effect of -v: mavquad's INFO lines on stderr, wherever -v is written
    before = _mavquad("-v", "sim", "--duration", "0.5")
    after = _mavquad("sim", "--duration", "0.5", "-v")
    plain = _mavquad("sim", "--duration", "0.5")
    for r in (before, after, plain):
        assert r.returncode == 0, r.stderr
    assert "INFO mavquad: flying pid" in before.stderr
    assert "INFO mavquad: flying pid" in after.stderr
    assert "INFO" not in plain.stderr
    assert before.stdout == after.stdout == plain.stdout


def test_verbose_and_quiet_together_are_refused(capsys):
    with pytest.raises(SystemExit) as e:
        main(["sim", "-v", "-q"])
    assert e.value.code == 2
    assert "exclude each other" in capsys.readouterr().err


# ------------------------------------------------------------------ progress bars and --quiet

def test_study_progress_bar_on_a_terminal_never_on_stdout():
    code, out, shown = _mavquad_stderr_on_a_terminal(*BASIN)
    assert code == 0, shown
    json.loads(out)  # stdout is the result alone: one JSON object
    assert "basin (4 sets)" in shown and "task" in shown, shown  # tqdm: "basin (4 sets): ... 0/4 [... task/s]"


def test_no_progress_bar_when_stderr_is_not_a_terminal():
    r = _mavquad(*BASIN)
    assert r.returncode == 0, r.stderr
    json.loads(r.stdout)
    assert "basin (4 sets)" not in r.stderr and "\r" not in r.stderr


def test_quiet_turns_the_bar_off_even_on_a_terminal():
    code, out, shown = _mavquad_stderr_on_a_terminal(*BASIN, "--quiet")
    assert code == 0, shown
    json.loads(out)
    assert "basin" not in shown, shown


def test_reproduce_runs_are_counted_by_the_bar(monkeypatch):
    # reproduce's scenarios all go through run_jobs: the bar counts them on a terminal's stderr
    from mavquad import progress
    from studies.reproduce import run_jobs

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    monkeypatch.setattr(progress, "_quiet", False)
    assert run_jobs(_square, [1, 2, 3], jobs=1) == {1: 1, 2: 4, 3: 9}
    assert "runs:" in term.getvalue() and "/3 " in term.getvalue()  # tqdm: "runs:   0%|   | 0/3 [..."
    monkeypatch.setattr(progress, "_quiet", True)
    term.seek(0)
    term.truncate()
    assert run_jobs(_square, [4], jobs=1) == {4: 16}
    assert term.getvalue() == ""


def _square(x):
    return x, x * x


def test_quiet_fly_has_no_progress_line(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    out = tmp_path / "out"
    r = _mavquad("fly", "missions/thesis/pid_waypoint.toml", "--out", out, "--quiet", timeout_s=300,
                 env={"TMPDIR": str(tmp)})
    assert r.returncode == 0, r.stderr
    assert "t = " not in r.stderr and "completed" in r.stdout
    # the command's figures, drawn after its exec into mavquad._figures_process: all there, and
    # the records it drew them from removed
    names = {"position.png", "orientation.png", "motor_forces.png", "motor_speeds.png", "wind.png"}
    assert {p.name for p in (out / "figures").iterdir()} == names and r.stderr == ""
    assert all((out / "figures" / n).stat().st_size > 10_000 for n in names) and list(tmp.iterdir()) == []
    r = _mavquad("fly", "missions/thesis/pid_waypoint.toml", "--out", tmp_path, timeout_s=300)
    assert r.returncode == 0 and "mavquad fly: t = " in r.stderr


def test_the_figures_process_keeps_the_flights_exit_code_and_removes_its_input(tmp_path, capsys):
    import numpy as np

    from mavquad import _figures_process
    from mavquad.record import FlightRecord

    k = 50
    z3, z4 = np.zeros((k, 3)), np.zeros((k, 4))
    rec = FlightRecord(np.linspace(0, 1, k), z3, z3, z3, z3, z3, z4, z4, z3,
                       meta={"controller": "hosmc", "internals": {"s": np.ones(2)}})
    for figures, code, made in ((tmp_path / "figs", 0, True), (tmp_path / "a_file", 3, False)):
        inp = tmp_path / f"in{code}"
        inp.mkdir()
        _figures_process.save_inputs(rec, rec, inp)  # meta that JSON cannot hold is not needed
        if not made:
            figures.write_text("a file where the figures' directory should be")
        assert _figures_process.main([str(inp), str(figures), str(code)]) == code
        assert not inp.exists() and ((figures / "position.png").exists() if made else figures.is_file())
    assert "could not write the figures to" in capsys.readouterr().err


# ------------------------------------------------------------------ MAVLink ids by name

def test_ids_in_the_bridge_are_pymavlink_constants():
    from pymavlink.dialects.v20 import common as mavlink

    from mavquad.link import ardupilot, px4
    from mavquad.link.setpoints import ATTITUDE_MASK, RATES_MASK
    from mavquad.offboard import TRIMMED_STREAMS

    name = {cls.id: cls.msgname for cls in mavlink.mavlink_map.values()}
    assert [name[i] for i in TRIMMED_STREAMS] == [
        "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "ALTITUDE",
        "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "VFR_HUD", "SYSTEM_TIME", "GPS_GLOBAL_ORIGIN",
        "SCALED_PRESSURE"]
    assert sorted(name[i] for i in px4.TELEMETRY_STREAMS) == ["ATTITUDE_QUATERNION", "ODOMETRY"]
    assert set(ardupilot.REQUIRED_STREAMS.values()) == {name[i] for i in ardupilot.REQUIRED_STREAMS}
    assert (ATTITUDE_MASK, RATES_MASK) == (7, 128)  # MAVSDK's set_attitude / set_attitude_rate
