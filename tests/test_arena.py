"""`mavquad arena`: a matrix of controllers x tasks flown through the CLI, judged on the truth."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from mavquad.cli import main
from mavquad.mission import load_mission
from studies import arena as arena_mod
from studies.arena import ArenaError, load_arena, to_toml

REPO = Path(__file__).resolve().parents[1]


def _arena(tmp_path, text: str) -> Path:
    p = tmp_path / "a.toml"
    p.write_text(text.replace("@THESIS@", str(REPO / "missions" / "thesis")))
    return p


SMALL = """
[arena]
name = "small"
settle_time_s = 3.0

[[controller]]
name = "pid"
mission = "@THESIS@/pid_sitl_waypoint.toml"

[[controller]]
name = "hosmc"
mission = "@THESIS@/hosmc_sitl_waypoint.toml"

[[task]]
name = "hold"
duration_s = 5.0
waypoints = [{ position_m = [0.0, 0.0, 0.0] }]

[[task]]
name = "wind"
duration_s = 6.0
waypoints = [{ position_m = [0.0, 0.0, 0.0] }]
sitl = { wind = "case2" }
"""


def test_cell_missions_are_the_controllers_mission_with_the_tasks_motion(tmp_path):
    a = load_arena(_arena(tmp_path, SMALL))
    c, t = a.controllers[1], a.tasks[1]
    path = arena_mod.write_cell_mission(c, t, tmp_path / "cell")
    m = load_mission(path)  # a valid mission, through the one validator
    base = load_mission(c.mission)
    assert m.name == "hosmc__wind" and m.duration_s == 6.0 and m.sitl.wind == "case2"
    assert [w.position_m for w in m.waypoints] == [(0.0, 0.0, 0.0)]
    assert m.controller == base.controller and m.vehicle_params() == base.vehicle_params()
    assert m.start == base.start


def test_to_toml_round_trips_every_shipped_mission():
    for p in sorted((REPO / "missions").rglob("*.toml")):  # the arena files too: plain TOML
        data = tomllib.loads(p.read_text())
        assert tomllib.loads(to_toml(data)) == data, p


@pytest.mark.parametrize("edit,message", [
    (lambda s: s.replace('name = "small"', ""), "arena.name"),
    (lambda s: s.replace('name = "hosmc"', 'name = "pid"'), "used twice"),
    (lambda s: s.replace("duration_s = 6.0", "duration_s = -1"), "task[1].duration_s"),
    (lambda s: s.replace("waypoints = [{ position_m = [0.0, 0.0, 0.0] }]\nsitl", "sitl"), "no motion"),
    (lambda s: s.replace("settle_time_s = 3.0", "settle_time_s = 3.0\nspeed = 2"), "unknown key"),
    (lambda s: s.replace("pid_sitl_waypoint.toml", "nope.toml"), "no such file"),
    (lambda s: s.replace('sitl = { wind = "case2" }', 'sitl = { wind = "hurricane" }'), "sitl.wind"),
])
def test_a_bad_arena_is_refused_with_the_file_and_the_key(tmp_path, capsys, edit, message):
    p = _arena(tmp_path, edit(SMALL))
    assert main(["arena", str(p), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err


def test_arena_flies_every_cell_judges_them_on_the_truth_and_resumes(tmp_path, capsys, monkeypatch):
    p = _arena(tmp_path, SMALL)
    out = tmp_path / "out"
    assert main(["arena", str(p), "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    cells = {(c["controller"], c["task"]): c for c in result["cells"]}
    assert set(cells) == {("pid", "hold"), ("hosmc", "hold"), ("pid", "wind"), ("hosmc", "wind")}
    for c in cells.values():
        assert c["outcome"] == "completed" and c["exit"] == 0, c
        assert c["truth"]["rms_error_m"] is not None and c["truth"]["max_error_m"] >= c["truth"]["rms_error_m"]
        assert c["setpoint_rate_hz"] == pytest.approx(250.0, rel=0.01)
        assert (out / "cells" / c["controller"] / c["task"] / "flight.tlog").stat().st_size > 0
    # the wind moves the vehicle; the thesis's claim: the HOSMC holds it better than the PID
    assert cells[("hosmc", "wind")]["truth"]["max_error_m"] < cells[("pid", "wind")]["truth"]["max_error_m"]
    assert cells[("pid", "hold")]["truth"]["max_error_m"] < cells[("pid", "wind")]["truth"]["max_error_m"]
    md = (out / "arena.md").read_text()
    assert "| pid |" in md and "| hold | wind |" in md.replace("controller | ", "")
    assert (out / "overlay_hold.png").stat().st_size > 0 and (out / "overlay_wind.png").stat().st_size > 0
    assert [r["task"] for r in result["ratios"]] == ["hold", "wind"]
    assert all(r["ratio"] is None for r in result["ratios"])  # no autopilot row in this arena

    # resumable: a second run flies nothing and gives the same table
    flown = []
    original = arena_mod.write_cell_mission
    monkeypatch.setattr(arena_mod, "write_cell_mission", lambda *a: flown.append(a) or original(*a))
    assert main(["arena", str(p), "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert flown == [] and again["cells"] == result["cells"]
    # a cell whose outputs are gone is flown again, the others not
    (out / "cells" / "hosmc" / "hold" / "summary.json").unlink()
    assert main(["arena", str(p), "--out", str(out), "--json", "--tasks", "hold"]) == 0
    capsys.readouterr()
    assert [(c.name, t.name) for c, t, _ in flown] == [("hosmc", "hold")]


def test_the_shipped_arenas_load_and_their_cells_are_valid_missions(tmp_path):
    files = sorted((REPO / "missions" / "arena").glob("*.toml"))
    assert any("sitl" in f.name for f in files)
    for f in files:
        a = load_arena(f)
        for t in a.tasks:
            for c in a.controllers:
                arena_mod.write_cell_mission(c, t, tmp_path / f.stem / c.name / t.name)
