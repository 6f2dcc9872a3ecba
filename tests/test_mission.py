"""Mission files (mavquad/mission.py): the shipped missions, validation errors, ``mavquad sim --mission``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import mavquad.mission as mission_mod
from mavquad.cli import main
from mavquad.control.pid import PIDGains
from mavquad.mission import MissionError, load_mission, parse_mission
from mavquad.vehicle import THESIS_QUADROTOR

REPO = Path(__file__).resolve().parents[1]
PID_WAYPOINT = REPO / "missions/thesis/pid_waypoint.toml"
PID_CASE2 = REPO / "missions/thesis/pid_wind_case2.toml"
HOLD_SQUARE = REPO / "missions/examples/hold_square.toml"
SHIPPED = (PID_WAYPOINT, PID_CASE2, HOLD_SQUARE)
NUMBERS = ("final_error_m", "max_deviation_m", "max_deviation_axis_m", "rms_error_m", "settling_time_s",
           "max_tilt_deg", "control_effort_N2s", "chattering_n_per_s")


def sim_json(capsys, *args) -> dict:
    code = main(["sim", *map(str, args), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1, out
    return json.loads(lines[0])


# ----------------------------------------------------------------------------- shipped missions

@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_missions_load(path):
    m = load_mission(path)
    assert m.source == str(path) and m.name == path.stem
    assert m.controller.name == "pid" and m.controller.interface == "attitude"
    assert m.vehicle_params() == THESIS_QUADROTOR
    assert m.start.mode == "takeoff"
    m.check_autopilot()  # every shipped mission can also fly against an autopilot
    assert m.notices_for_direct() == []


def test_thesis_missions_content():
    a, b = load_mission(PID_WAYPOINT), load_mission(PID_CASE2)
    for m in (a, b):
        assert m.controller.gains == PIDGains()  # spec §10.3
        assert m.controller.rate_hz == 250.0
        assert m.start.altitude_m == 2.5
        assert m.direct_waypoints() == [((1.0, 1.0, 1.0), 0.0, 0.0)]
        assert m.vehicle_params() == THESIS_QUADROTOR and m.sitl.ideal_actuators and not m.sitl.ground
    assert a.duration_s == 15.0 and a.sitl.wind == "none" and a.notices_for_real_autopilot() == []
    assert b.duration_s == 60.0 and b.sitl.wind == "case2" and b.sitl.wind_kwargs() == {"start_s": 0.0}
    notes = b.notices_for_real_autopilot()
    assert len(notes) == 1 and "sitl.wind" in notes[0] and "case2" in notes[0] and str(PID_CASE2) in notes[0]


def test_hold_square_schedule():
    m = load_mission(HOLD_SQUARE)
    assert len(m.waypoints) == 4 and m.start.altitude_m == 3.0
    assert all(w.hold_s == 5.0 for w in m.waypoints)
    assert [w.acceptance_radius_m for w in m.waypoints] == [0.15, 0.15, 0.15, 0.1]
    assert [s for _, s, _ in m.direct_waypoints()] == [0.0, 5.0, 10.0, 15.0]
    assert [p for p, _, _ in m.direct_waypoints()] == [(1.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 1.0, 0.0),
                                                       (0.0, 0.0, 0.0)]


def test_format_is_documented_in_module_and_shipped_files():
    doc = mission_mod.__doc__
    texts = [p.read_text() for p in SHIPPED]
    keys = (mission_mod._TOP_KEYS + mission_mod._MISSION_KEYS + mission_mod._CONTROLLER_KEYS
            + mission_mod._START_KEYS + mission_mod._WAYPOINT_KEYS + mission_mod._SITL_KEYS
            + mission_mod._NOISE_KEYS + mission_mod._VEHICLE_FIELDS + mission_mod.WIND_NAMES
            + mission_mod.INTERFACES + mission_mod.START_MODES)
    for k in keys:
        assert k in doc, k
        for p, text in zip(SHIPPED, texts):
            header = text[:text.index("\n[mission]")]
            assert k in header, (p.name, k)


def test_wind_names_match_sitl():
    from sitl.world.wind import WIND_NAMES

    assert mission_mod.WIND_NAMES == WIND_NAMES


def test_mission_module_does_not_import_sitl():
    code = "import sys, mavquad.mission; print(sorted(m for m in sys.modules if m.split('.')[0] == 'sitl'))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]"


# ----------------------------------------------------------------------------- mavquad sim --mission

def test_sim_mission_reproduces_thesis_waypoint(capsys):
    m = sim_json(capsys, "--mission", PID_WAYPOINT)
    assert m["diverged"] is False and m["mission"] == "pid_waypoint" and m["mission_file"] == str(PID_WAYPOINT)
    assert m["controller"] == "pid" and m["wind"] == "none" and m["waypoint_m"] == [1.0, 1.0, 1.0]
    # The same scenario from the command line, at the mission's 250 Hz control rate: identical.
    cli = sim_json(capsys, "--waypoint", 1, 1, 1, "--duration", 15, "--control-rate", 250)
    for k in NUMBERS:
        assert m[k] == cli[k], k
    # The command line's default (controller every 1 ms physics step): the same numbers to 1 %.
    cli_1khz = sim_json(capsys, "--waypoint", 1, 1, 1, "--duration", 15)
    assert m["final_error_m"] == pytest.approx(cli_1khz["final_error_m"], rel=0.01)
    assert round(m["final_error_m"], 4) == 0.0057
    assert m["max_deviation_m"] == pytest.approx(cli_1khz["max_deviation_m"], rel=0.01)


def test_sim_mission_case2_matches_cli(capsys):
    m = sim_json(capsys, "--mission", PID_CASE2)
    assert m["diverged"] is False and m["wind"] == "case2"
    assert [round(v, 2) for v in m["max_deviation_axis_m"]] == [0.80, 0.82, 0.45]
    cli = sim_json(capsys, "--wind", "case2", "--duration", 60, "--control-rate", 250)
    for k in NUMBERS:
        assert m[k] == cli[k], k
    cli_1khz = sim_json(capsys, "--wind", "case2", "--duration", 60)
    assert [round(v, 2) for v in cli_1khz["max_deviation_axis_m"]] == [0.80, 0.82, 0.45]
    for a, b in zip(m["max_deviation_axis_m"], cli_1khz["max_deviation_axis_m"]):
        assert a == pytest.approx(b, abs=2e-3)


def test_sim_options_override_the_mission(capsys):
    # --wind / --duration given explicitly override pid_waypoint.toml: its Case II twin, 20 s.
    over = sim_json(capsys, "--mission", PID_WAYPOINT, "--wind", "case2", "--duration", 20)
    assert over["wind"] == "case2" and over["mission"] == "pid_waypoint"
    cli = sim_json(capsys, "--wind", "case2", "--duration", 20, "--control-rate", 250)
    for k in NUMBERS:
        assert over[k] == cli[k], k
    wp = sim_json(capsys, "--mission", PID_WAYPOINT, "--waypoint", 0, 0, 1, "--duration", 3)
    assert wp["waypoint_m"] == [0.0, 0.0, 1.0]


def test_sim_controller_option_conflicts_with_mission(capsys):
    code = main(["sim", "--mission", str(PID_WAYPOINT), "--controller", "pid"])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert err.startswith("mavquad: error:") and "--controller" in err and len(err.strip().splitlines()) == 1


def test_sim_hold_square(capsys):
    m = sim_json(capsys, "--mission", HOLD_SQUARE)
    assert m["diverged"] is False and m["waypoint_m"] == [0.0, 0.0, 0.0]
    assert m["final_error_m"] < 0.05


def test_sim_ground_start_gains_and_notices(tmp_path, capsys):
    text = BASE.replace('mode = "takeoff"\naltitude_m = 2.5', 'mode = "ground"').replace(
        'wind = "none"', 'noise = { position_m = 0.01 }\nideal_actuators = false')
    text = text.replace("kp_att = 400.0", "kp_att = 300.0\nkp_pos = 3.0")
    path = tmp_path / "ground.toml"
    path.write_text(text)
    m = load_mission(path)
    assert m.controller.gains == PIDGains(kp_att=300.0, kp_pos=(3.0, 3.0, 3.0))
    assert m.controller.gains_given == ("kp_att", "kp_pos")
    assert m.start.mode == "ground" and m.start.altitude_m is None
    notes = m.notices_for_direct()
    assert len(notes) == 1 and "sitl.noise" in notes[0]
    code = main(["sim", "--mission", str(path), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert err.strip().splitlines() == [f"mavquad: notice: {notes[0]}"]
    res = json.loads(out)
    assert res["diverged"] is False and res["min_motor_force_N"] >= 0.0  # saturated motors
    # The scenario the command builds: at rest on the ground, ground plane, saturated motors.
    from mavquad.cli import _sim_setup, build_parser
    from studies.direct import fly

    scenario, controller, *_ = _sim_setup(build_parser().parse_args(["sim", "--mission", str(path)]))
    capsys.readouterr()
    assert scenario.ground and scenario.saturate and scenario.control_period_steps == 4
    assert controller.gains == m.controller.gains
    rec = fly(controller, scenario).record
    assert rec.position_m[0, 2] == 0.0 and (rec.motor_forces_N[0] == 0.0).all()
    # The second waypoint starts at 3 s (start_s): the reference switches there.
    k = int(round(3.0 / 1e-3))
    assert tuple(rec.reference_position_m[k - 1]) == (1.0, 1.0, 1.0)
    assert tuple(rec.reference_position_m[k]) == (0.0, 0.0, 1.0)


def test_autopilot_checks_and_notices():
    hover = parse_mission(BASE.replace('mode = "takeoff"\naltitude_m = 2.5', 'mode = "hover"'), "h.toml")
    with pytest.raises(MissionError, match=r"^h\.toml: start\.mode: 'hover' is for direct runs only"):
        hover.check_autopilot()
    direct = parse_mission(BASE.replace('interface = "attitude"', 'interface = "direct"'), "d.toml")
    with pytest.raises(MissionError, match=r"^d\.toml: controller\.interface: 'direct'"):
        direct.check_autopilot()
    sitl = parse_mission(BASE.replace('wind = "none"', 'wind = "gust"\nwind_force_N = [1, 0, 0]\n'
                                      'gust_duration_s = 2\nseed = 3\nground = true\nideal_actuators = true'),
                         "s.toml")
    assert sitl.sitl.wind_kwargs() == {"force": (1.0, 0.0, 0.0), "start_s": 0.0, "duration_s": 2.0}
    notes = sitl.notices_for_real_autopilot()
    assert [n.split(":")[1].strip() for n in notes] == ["sitl.wind = \"gust\"", "sitl.wind_force_N = [1, 0, 0]",
                                                       "sitl.gust_duration_s = 2", "sitl.seed = 3",
                                                       "sitl.ground = true"]
    assert all(n.startswith("s.toml: ") and "ignored" in n for n in notes)
    assert sitl.notices_for_sitl() == ["s.toml: sitl.ideal_actuators: ignored: the SITL's motors are always "
                                       "saturated"]
    freeze = parse_mission(BASE.replace("rate_hz = 250.0", "rate_hz = 250.0\nadaptation_freeze_s = 30"))
    assert freeze.controller.adaptation_freeze_s == 30.0
    assert any("adaptation_freeze_s" in n and "'pid'" in n for n in freeze.notices_for_real_autopilot())
    assert any("adaptation_freeze_s" in n for n in freeze.notices_for_direct())


def test_parse_mission_from_dict():
    d = {"mission": {"name": "d", "duration_s": 2}, "vehicle": {"preset": "thesis", "mass_kg": 1.2},
         "controller": {"name": "pid", "interface": "direct", "rate_hz": 1000},
         "start": {"mode": "hover"}, "waypoints": [{"position_m": (0, 0, 1), "yaw_rad": 0.5}]}
    m = parse_mission(d)
    assert m.source == "<string>" and m.duration_s == 2.0 and isinstance(m.duration_s, float)
    assert m.vehicle_params().mass_kg == 1.2 and m.vehicle_params().arm_length_m == THESIS_QUADROTOR.arm_length_m
    assert m.direct_waypoints() == [((0.0, 0.0, 1.0), 0.0, 0.5)]
    assert m.sitl == mission_mod.SitlSpec()
    d["waypoints"][0]["position_m"] = (0, float("nan"), 1)
    with pytest.raises(MissionError) as e:
        parse_mission(d, "dict")
    assert str(e.value) == "dict: waypoints[0].position_m[1]: must be a finite number, got nan"
    assert e.value.source == "dict" and e.value.key == "waypoints[0].position_m[1]"


# ----------------------------------------------------------------------------- broken missions

BASE = """\
[mission]
name = "t"
duration_s = 5.0

[vehicle]
preset = "thesis"

[controller]
name = "pid"
interface = "attitude"
rate_hz = 250.0

[controller.gains]
kp_att = 400.0

[start]
mode = "takeoff"
altitude_m = 2.5

[[waypoints]]
position_m = [1.0, 1.0, 1.0]

[[waypoints]]
position_m = [0.0, 0.0, 1.0]
start_s = 3.0

[sitl]
wind = "none"
"""


def _sub(old: str, new: str):
    def f(s: str) -> str:
        assert old in s, old
        return s.replace(old, new, 1)
    return f


def _drop_waypoints(s: str) -> str:
    return "waypoints = []\n" + s[:s.index("[[waypoints]]")] + s[s.index("[sitl]"):]


BROKEN = [
    # (id, edit of BASE, key path, words the problem must contain)
    ("syntax", _sub("duration_s = 5.0", "duration_s = = 5.0"), "line 3, column 14", "TOML syntax error"),
    ("unterminated", _sub('name = "t"', 'name = "t'), "line 2, column", "TOML syntax error"),
    ("unknown-top", lambda s: s + "\n[extra]\na = 1\n", "extra",
     "unknown key; valid top-level keys: mission, vehicle, controller, start, waypoints, trajectory, wind, sitl"),
    ("unknown-gain", _sub("kp_att = 400.0", "kp_z = 1.0"), "controller.gains.kp_z",
     "valid gains of controller 'pid' (PIDGains): kp_pos, ki_pos"),
    ("bad-interface", _sub('"attitude"', '"torque"'), "controller.interface",
     "'torque' is not one of: direct, attitude, rates"),
    ("nan", _sub("duration_s = 5.0", "duration_s = nan"), "mission.duration_s", "must be a finite number"),
    ("inf-position", _sub("[1.0, 1.0, 1.0]", "[1.0, 1.0, inf]"), "waypoints[0].position_m[2]", "finite"),
    ("bool-as-number", _sub("rate_hz = 250.0", "rate_hz = true"), "controller.rate_hz",
     "expected a number, got boolean true"),
    ("string-as-number", _sub("duration_s = 5.0", 'duration_s = "5"'), "mission.duration_s",
     "expected a number, got string '5'"),
    ("negative-duration", _sub("duration_s = 5.0", "duration_s = -5.0"), "mission.duration_s", "must be >= 0.1, got -5"),
    ("empty-waypoints", _drop_waypoints, "waypoints", "at least one waypoint is required"),
    ("two-element-position", _sub("[1.0, 1.0, 1.0]", "[1.0, 1.0]"), "waypoints[0].position_m",
     "expected 3 numbers, got 2"),
    ("bad-wind", _sub('wind = "none"', 'wind = "hurricane"'), "sitl.wind",
     "'hurricane' is not one of: none, case1, case2, constant, gust"),
    ("constant-without-force", _sub('wind = "none"', 'wind = "constant"'), "sitl.wind_force_N",
     "missing: wind 'constant' needs wind_force_N"),
    ("force-for-case2", _sub('wind = "none"', 'wind = "case2"\nwind_force_N = [1, 0, 0]'), "sitl.wind_force_N",
     "only for wind 'constant' or 'gust'"),
    ("missing-key", _sub("rate_hz = 250.0\n", ""), "controller.rate_hz", "missing required key"),
    ("missing-table", _sub('[start]\nmode = "takeoff"\naltitude_m = 2.5\n', ""), "start", "missing required table"),
    ("unknown-waypoint-key", _sub("start_s = 3.0", "start_s = 3.0\nspeed = 1.0"), "waypoints[1].speed",
     "valid keys: position_m, yaw_rad, hold_s, acceptance_radius_m, start_s"),
    ("typo-did-you-mean", _sub('preset = "thesis"', 'preset = "thesis"\nmasss_kg = 1.0'), "vehicle.masss_kg",
     "did you mean 'mass_kg'?"),
    ("bad-preset", _sub('preset = "thesis"', 'preset = "x500"'), "vehicle.preset", "'x500' is not one of: thesis"),
    ("negative-mass", _sub('preset = "thesis"', 'preset = "thesis"\nmass_kg = -1'), "vehicle.mass_kg", "must be >= 0.01, got -1"),
    ("lag-with-ideal-actuators", _sub('preset = "thesis"', 'preset = "thesis"\nmotor_time_constant_s = 0.02'),
     "vehicle.motor_time_constant_s", "set sitl.ideal_actuators = false"),
    ("unknown-controller", _sub('name = "pid"', 'name = "smc9"'), "controller.name", "'smc9' is not one of: pid"),
    ("rate-too-high", _sub("rate_hz = 250.0", "rate_hz = 5000.0"), "controller.rate_hz", "must be <= 1000"),
    ("gain-length", _sub("kp_att = 400.0", "kp_pos = [1.0, 2.0]"), "controller.gains.kp_pos",
     "expected 3 numbers, got 2"),
    ("negative-gain", _sub("kp_att = 400.0", "kp_att = -1.0"), "controller.gains.kp_att", "non-negative"),
    ("tilt-out-of-range", _sub("kp_att = 400.0", "max_tilt_deg = 95.0"), "controller.gains.max_tilt_deg", "(0, 90)"),
    ("gain-as-string", _sub("kp_att = 400.0", 'kp_att = "high"'), "controller.gains.kp_att", "expected a number"),
    ("start-order", _sub("start_s = 3.0", "start_s = 0.0"), "waypoints[1].start_s", "not after waypoints[0]"),
    ("start-after-end", _sub("start_s = 3.0", "start_s = 9.0"), "waypoints[1].start_s",
     "not before the end of the mission"),
    ("untimed-waypoint", _sub("start_s = 3.0\n", ""), "waypoints[1].start_s",
     "needs start_s, or hold_s on waypoints[0]"),
    ("first-start-nonzero", _sub("position_m = [1.0, 1.0, 1.0]", "position_m = [1.0, 1.0, 1.0]\nstart_s = 1.0"),
     "waypoints[0].start_s", "must be 0 or absent"),
    ("yaw-in-degrees", _sub("position_m = [1.0, 1.0, 1.0]", "position_m = [1.0, 1.0, 1.0]\nyaw_rad = 90"),
     "waypoints[0].yaw_rad", "(radians, not degrees"),
    ("zero-acceptance", _sub("position_m = [1.0, 1.0, 1.0]", "position_m = [1.0, 1.0, 1.0]\nacceptance_radius_m = 0"),
     "waypoints[0].acceptance_radius_m", "must be > 0"),
    ("below-ground", _sub("[1.0, 1.0, 1.0]", "[1.0, 1.0, -3.0]"), "waypoints[0].position_m", "below the ground"),
    ("altitude-for-ground", _sub('mode = "takeoff"', 'mode = "ground"'), "start.altitude_m", "only for mode 'takeoff'"),
    ("takeoff-without-altitude", _sub("altitude_m = 2.5\n", ""), "start.altitude_m", "missing required key"),
    ("negative-noise", _sub('wind = "none"', "noise = { position_m = -0.1 }"), "sitl.noise.position_m", "must be >= 0"),
    ("unknown-noise", _sub('wind = "none"', "noise = { baro_m = 0.1 }"), "sitl.noise.baro_m", "valid keys: position_m"),
    ("float-seed", _sub('wind = "none"', "seed = 1.5"), "sitl.seed", "expected an integer, got float 1.5"),
    ("bool-as-string-flag", _sub('wind = "none"', 'ground = "yes"'), "sitl.ground", "expected true or false"),
    ("ground-off-for-ground-start",
     lambda s: _sub('mode = "takeoff"\naltitude_m = 2.5', 'mode = "ground"')(_sub('wind = "none"', "ground = false")(s)),
     "sitl.ground", "needs the ground plane"),
    ("gust-duration-for-constant", _sub('wind = "none"', 'wind = "constant"\nwind_force_N = [1, 0, 0]\n'
                                                        "gust_duration_s = 1"), "sitl.gust_duration_s",
     "only for wind 'gust'"),
    ("table-not-value", _sub('name = "t"', "name = { a = 1 }"), "mission.name", "expected a string, got table"),
    ("empty-name", _sub('name = "t"', 'name = " "'), "mission.name", "must not be empty"),
]


def test_base_mission_is_valid():
    m = parse_mission(BASE)
    assert [s for _, s, _ in m.direct_waypoints()] == [0.0, 3.0]


@pytest.mark.parametrize("edit, key, words", [c[1:] for c in BROKEN], ids=[c[0] for c in BROKEN])
def test_broken_mission_names_file_key_and_problem(tmp_path, edit, key, words):
    path = tmp_path / "broken.toml"
    path.write_text(edit(BASE))
    with pytest.raises(MissionError) as e:
        load_mission(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: {key}"), msg
    assert words in msg, msg
    assert "\n" not in msg
    assert isinstance(e.value, ValueError)


def test_unreadable_and_binary_files(tmp_path):
    with pytest.raises(MissionError, match=r"nope\.toml: cannot read the mission file"):
        load_mission(tmp_path / "nope.toml")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(MissionError, match=r"bin\.toml: not UTF-8 text"):
        load_mission(binary)


def test_broken_mission_through_the_console_is_one_clean_line(tmp_path):
    path = tmp_path / "x.toml"
    path.write_text(BASE.replace("[1.0, 1.0, 1.0]", "[1.0, 1.0]"))
    p = subprocess.run([sys.executable, "-m", "mavquad", "sim", "--mission", str(path), "--json"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert p.returncode == 2 and p.stdout == ""
    assert "Traceback" not in p.stderr
    assert p.stderr.strip() == f"mavquad: error: {path}: waypoints[0].position_m: expected 3 numbers, got 2"


@pytest.mark.parametrize("edit", [BROKEN[0][1], BROKEN[2][1], BROKEN[8][1]], ids=["syntax", "unknown", "bool"])
def test_broken_mission_through_main(tmp_path, capsys, edit):
    path = tmp_path / "b.toml"
    path.write_text(edit(BASE))
    code = main(["sim", "--mission", str(path)])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"mavquad: error: {path}: ")


def test_interface_the_controller_does_not_support_is_an_error():
    import dataclasses

    from mavquad import mission as mm

    entry = dataclasses.replace(mm.CONTROLLERS["pid"], name="pid_direct_only", interfaces=("direct",))
    mm.CONTROLLERS["pid_direct_only"] = entry
    try:
        text = open("missions/thesis/pid_waypoint.toml").read().replace('name = "pid"', 'name = "pid_direct_only"')
        with pytest.raises(mm.MissionError, match="controller 'pid_direct_only' does not support interface "
                                                  "'attitude'; it supports: direct"):
            mm.parse_mission(text, "x.toml")
    finally:
        mm.CONTROLLERS.pop("pid_direct_only")


@pytest.mark.parametrize("line, key, problem", [
    ('C4_projection = 3', "controller.gains.C4_projection", "true or false"),
    ('regularisation = "bogus"', "controller.gains.regularisation", "one of"),
    ('gamma_x = [0.1, 0.2]', "controller.gains.gamma_x", "one value or 4 values"),
    ('Cx = [1, 1, 1]', "controller.gains.Cx", "4 numbers"),
])
def test_adaptive_gains_of_every_kind_are_validated(tmp_path, line, key, problem):
    """Designs II/III gains are booleans, strings, per-coefficient arrays or one-or-four numbers."""
    text = Path("missions/thesis/adaptive_pd_case2.toml").read_text()
    text = text.replace("[controller.gains]\nCx = [1, 0.5, 1, 2]\n", "[controller.gains]\n")
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[controller.gains]\n", f"[controller.gains]\n{line}\n"))
    with pytest.raises(MissionError) as e:
        load_mission(bad)
    assert e.value.key == key and problem in e.value.problem


def test_adaptive_gains_one_or_four():
    text = Path("missions/thesis/autotune_pd_case1.toml").read_text()
    for value, want in (("0.02", 0.02), ("[0.01, 0.02, 0.03, 0.04]", (0.01, 0.02, 0.03, 0.04))):
        m = parse_mission(text.replace("[controller.gains]\n", f"[controller.gains]\ngamma_x = {value}\n"), "m.toml")
        assert m.controller.gains.gamma_x == want
        assert m.controller.entry.adaptive and m.controller.name == "autotune_pd"


# ----------------------------------------------------------------------------- missions that cannot be flown
# Issue 14 part 6: every one is refused before anything is connected, through the user's path
# (`mavquad fly FILE` as a subprocess): exit code 2, one line naming the file, the key and the
# problem, no traceback, and nothing written (no runs/<name>/).

PX4_PID = REPO / "missions/px4/pid_waypoint.toml"


def _in(section: str, line: str):
    """Add ``line`` at the top of ``[section]``."""
    return _sub(f"[{section}]\n", f"[{section}]\n{line}\n")


def _deep_arrays(s: str) -> str:
    return s.replace('name = "t"', 'name = "t"\nextra = ' + "[" * 5000 + "]" * 5000, 1)


def _deep_tables(s: str) -> str:
    return s.replace('name = "t"', 'name = "t"\nextra = ' + "{ a = " * 5000 + "1" + " }" * 5000, 1)


def _deep_table_headers(s: str) -> str:
    return s + "\n[" + ".".join(["a"] * 3000) + "]\nb = 1\n"


def _nested_value(s: str) -> str:
    return s.replace("position_m = [1.0, 1.0, 1.0]", "position_m = " + "[" * 40 + "1.0" + "]" * 40, 1)


UNFLYABLE = [
    # (id, edit of BASE -> str or bytes, key (None: file-level), words of the problem)
    ("name-traversal", _sub('name = "t"', 'name = "../../etc/x"'), "mission.name", "not a safe file name"),
    ("name-absolute", _sub('name = "t"', 'name = "/etc/x"'), "mission.name", "not a safe file name"),
    ("name-dotdot", _sub('name = "t"', 'name = "a..b"'), "mission.name", "without '..'"),
    ("name-backslash", _sub('name = "t"', 'name = "a\\\\b"'), "mission.name", "not a safe file name"),
    ("name-too-long", _sub('name = "t"', f'name = "{"a" * 65}"'), "mission.name", "1 to 64"),
    ("name-hidden", _sub('name = "t"', 'name = ".x"'), "mission.name", "starting with a letter or digit"),
    ("name-space", _sub('name = "t"', 'name = "my mission"'), "mission.name", "not a safe file name"),
    ("deep-arrays", _deep_arrays, None, "nested too deeply"),
    ("deep-inline-tables", _deep_tables, None, "nested too deeply"),
    ("deep-table-headers", _deep_table_headers, "a.a.a.a.a.a.a.a.a.a.a.a.a.a.a.a", "nested more than 16 levels"),
    ("nested-value", _nested_value, "waypoints[0].position_m[0]", "nested more than 16 levels"),
    ("huge-file", lambda s: s + "# " + "x" * (2 << 20) + "\n", None, "more than 1048576"),
    ("nul-byte", _sub('name = "t"', 'name = "t\x00"'), "line 2, column", "Illegal character"),
    ("non-utf8", lambda s: s.encode().replace(b'name = "t"', b'name = "t\xe9"'), None, "not UTF-8 text"),
    ("huge-integer", _sub("rate_hz = 250.0", "rate_hz = " + "9" * 5000), None, "integer of thousands of digits"),
    ("mass-1e-300", _in("vehicle", "mass_kg = 1e-300"), "vehicle.mass_kg", "must be >= 0.01, got 1e-300"),
    ("mass-1e300", _in("vehicle", "mass_kg = 1e300"), "vehicle.mass_kg", "must be <= 100"),
    ("thrust-to-weight-0.5", _in("vehicle", "thrust_to_weight = 0.5"), "vehicle.thrust_to_weight",
     "cannot hover cannot fly"),
    ("thrust-to-weight-1", _in("vehicle", "thrust_to_weight = 1.0"), "vehicle.thrust_to_weight", "must be > 1"),
    ("inertia-tiny", _in("vehicle", "Ixx_kg_m2 = 1e-12"), "vehicle.Ixx_kg_m2", "must be >= 1e-07"),
    ("inertia-not-a-body", _in("vehicle", "Izz_kg_m2 = 1.0"), "vehicle.Izz_kg_m2",
     "exceeds the sum of the other two"),
    ("arm-1km", _in("vehicle", "arm_length_m = 1000.0"), "vehicle.arm_length_m", "must be <= 5"),
    ("kf-zero", _in("vehicle", "kf_N_s2 = 0.0"), "vehicle.kf_N_s2", "must be >= 1e-12"),
    ("yaw-ratio", _in("vehicle", "km_N_m_s2 = 0.1"), "vehicle.km_N_m_s2", "yaw-moment ratio"),
    ("gravity", _in("vehicle", "g_m_s2 = 1e-9"), "vehicle.g_m_s2", "must be >= 1"),
    ("motor-lag-1e6", _in("vehicle", "motor_time_constant_s = 1e6"), "vehicle.motor_time_constant_s",
     "must be <= 1"),
    ("gain-1e308", _sub("kp_att = 400.0", "kp_att = 1e308"), "controller.gains.kp_att", "bounded to +-1e6"),
    ("gain-array-1e308", _sub("kp_att = 400.0", "kp_pos = [1.0, 1e308, 1.0]"), "controller.gains.kp_pos[1]",
     "bounded to +-1e6"),
    ("gain-huge-int", _sub("kp_att = 400.0", "kp_att = 10000000000000000000000"), "controller.gains.kp_att",
     "bounded"),
    ("rate-1e-300", _sub("rate_hz = 250.0", "rate_hz = 1e-300"), "controller.rate_hz", "must be >= 10"),
    ("duration-1e-300", _sub("duration_s = 5.0", "duration_s = 1e-300"), "mission.duration_s", "must be >= 0.1"),
    ("altitude-1e-300", _sub("altitude_m = 2.5", "altitude_m = 1e-300"), "start.altitude_m", "must be >= 0.5"),
    ("wind-1e308", _sub('wind = "none"', 'wind = "constant"\nwind_force_N = [1e308, 0, 0]'),
     "sitl.wind_force_N[0]", "within [-1000, 1000]"),
    ("noise-1e308", _sub('wind = "none"', "noise = { accel_m_s2 = 1e308 }"), "sitl.noise.accel_m_s2",
     "must be <= 100"),
    ("seed-2^64", _sub('wind = "none"', f"seed = {2**64}"), "sitl.seed", "must be <="),
    ("hold-1e308", _sub("position_m = [1.0, 1.0, 1.0]", "position_m = [1.0, 1.0, 1.0]\nhold_s = 1e308"),
     "waypoints[0].hold_s", "must be <= 3600"),
    ("description-1MB", _sub('name = "t"', 'name = "t"\ndescription = "' + "d" * 100_000 + '"'),
     "mission.description", "more than 2000"),
    ("hosmc-accel-signal", lambda s: s.replace('name = "pid"', 'name = "hosmc"').replace(
        "kp_att = 400.0", 'accel_signal = "imu"'), "controller.gains.accel_signal", "must be one of"),
]


def _write(tmp_path: Path, content) -> Path:
    path = tmp_path / "m.toml"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


@pytest.mark.parametrize("edit, key, words", [c[1:] for c in UNFLYABLE], ids=[c[0] for c in UNFLYABLE])
def test_unflyable_mission_is_refused_by_fly_before_connecting(tmp_path, edit, key, words):
    path = _write(tmp_path, edit(BASE))
    p = subprocess.run([sys.executable, "-m", "mavquad", "fly", str(path), "--connect", "udpin:127.0.0.1:9"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, lines[:3]
    prefix = f"mavquad: error: {path}: " + (key or "")
    assert lines[0].startswith(prefix), lines[0][:300]
    assert words in lines[0], lines[0][:300]
    assert len(lines[0]) < 600  # a readable line, whatever the size of the input
    assert not (tmp_path / "runs").exists()  # nothing written, nothing connected


def test_unflyable_cases_through_the_api():
    # The same inputs through load_mission/parse_mission: MissionError (a ValueError) with the key.
    for name, edit, key, words in UNFLYABLE:
        text = edit(BASE)
        if isinstance(text, bytes):
            continue  # bytes only through files (test above)
        with pytest.raises(MissionError) as e:
            parse_mission(text, "api.toml")
        assert e.value.key == "" if key is None else e.value.key.startswith(key), (name, e.value.key)
        assert words in e.value.problem, (name, e.value.problem[:200])


def test_safe_names_and_the_bom_are_accepted():
    for name in ("t", "px4_pid_waypoint", "a.b-c_1", "A" * 64, "0x"):
        assert parse_mission(BASE.replace('name = "t"', f'name = "{name}"')).name == name
    assert parse_mission("\ufeff" + BASE).name == "t"  # some editors write a byte-order mark


#: every mission file shipped (missions/arena/ holds arena files: studies/arena.py, tests/test_arena.py)
SHIPPED_MISSIONS = sorted(p for p in (REPO / "missions").rglob("*.toml") if p.parent.name != "arena")


def test_bounds_admit_every_shipped_mission_and_real_multirotors():
    for path in SHIPPED_MISSIONS:
        m = load_mission(path)
        m.build_controller(m.vehicle_params(), m.vehicle_params().thrust_max_N)
    # A 20 g micro quad (Crazyflie-class: 3 cm arm, Ixx 1.4e-5) and a 30 kg heavy lifter.
    for line in ("mass_kg = 0.02\narm_length_m = 0.03\nIxx_kg_m2 = 1.4e-5\nIyy_kg_m2 = 1.4e-5\nIzz_kg_m2 = 2.2e-5\n"
                 "kf_N_s2 = 3e-8\nkm_N_m_s2 = 2e-10\nthrust_to_weight = 2.5",
                 "mass_kg = 30.0\narm_length_m = 1.0\nIxx_kg_m2 = 2.5\nIyy_kg_m2 = 2.5\nIzz_kg_m2 = 4.8\n"
                 "kf_N_s2 = 3e-4\nkm_N_m_s2 = 6e-6\nthrust_to_weight = 1.8"):
        assert parse_mission(_in("vehicle", line)(BASE)).vehicle_params().mass_kg in (0.02, 30.0)


# ----------------------------------------------------------------------------- fuzz: mutated valid missions

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

SHIPPED_TEXTS = [(p.relative_to(REPO).as_posix(), p.read_text()) for p in SHIPPED_MISSIONS]

_NUMBER_TEXTS = ["0", "-0", "1", "-1", "0.5", "1e308", "-1e308", "1e-300", "1e999", "nan", "inf", "-inf", "1e6",
                 "1000001", str(2**64), "9" * 40, "0x7fffffff", "1_000", "true", '"1"', "[]", "[1, 2]", "{}"]
_TEXT_PIECES = ["[", "]", "{", "}", "=", '"', "'", "\n", ",", ".", "#", "[[", "]]", "\x00", "\ufeff", "..", "/",
                "\\", "é", "a = 1\n", "[mission]\n", "[[waypoints]]\n", "name = \"../x\"\n"]


def _mutate_text(text: str, data) -> str:
    kind = data.draw(st.sampled_from(["insert", "delete", "number", "duplicate"]))
    if kind == "number":
        import re

        spots = [m.span() for m in re.finditer(r"(?<![\w.])-?\d+(\.\d+)?(e-?\d+)?(?![\w.])", text)]
        if spots:
            a, b = data.draw(st.sampled_from(spots))
            return text[:a] + data.draw(st.sampled_from(_NUMBER_TEXTS)) + text[b:]
        kind = "insert"
    i = data.draw(st.integers(0, len(text)))
    if kind == "insert":
        piece = data.draw(st.one_of(st.sampled_from(_TEXT_PIECES), st.text(max_size=8)))
        return text[:i] + piece + text[i:]
    if kind == "delete":
        j = data.draw(st.integers(i, min(len(text), i + 40)))
        return text[:i] + text[j:]
    lines = text.splitlines(keepends=True)
    k = data.draw(st.integers(0, max(0, len(lines) - 1)))
    return "".join(lines[:k + 1] + lines[k:])


_LEAF = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                  st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                  st.sampled_from(["../../x", "/abs", "thesis", "px4_sih_quadx", "pid", "hosmc", "attitude", "model"]))
_VALUE = st.recursive(_LEAF, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                     st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                      max_leaves=12)


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _check_outcome(run, source: str) -> None:
    """A valid mission (that builds its controller), or a one-line MissionError naming the source."""
    try:
        m = run()
    except MissionError as e:
        msg = str(e)
        assert msg.startswith(f"{source}: ") and "\n" not in msg and len(msg) < 1000, msg[:300]
        return
    p = m.vehicle_params()
    assert 0.01 <= p.mass_kg <= 100 and 1.0 < p.thrust_to_weight <= 50
    assert mission_mod.NAME_PATTERN.fullmatch(m.name) and ".." not in m.name
    m.build_controller(p, p.thrust_max_N)
    try:
        m.check_autopilot()
    except MissionError:
        pass


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzz_text_mutations_of_shipped_missions(data):
    source, text = data.draw(st.sampled_from(SHIPPED_TEXTS))
    for _ in range(data.draw(st.integers(1, 3))):
        text = _mutate_text(text, data)
    _check_outcome(lambda: parse_mission(text, source), source)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzz_value_mutations_of_shipped_missions(data):
    import copy
    import tomllib

    source, text = data.draw(st.sampled_from(SHIPPED_TEXTS))
    d = tomllib.loads(text)
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(list(_paths(d))[1:]))
        node = d
        for k in path[:-1]:
            node = node[k]
        if data.draw(st.booleans()) or not isinstance(node, dict):
            node[path[-1]] = data.draw(_VALUE)
        else:
            del node[path[-1]]
    _check_outcome(lambda: parse_mission(copy.deepcopy(d), source), source)


def test_fuzzed_files_through_the_cli(tmp_path):
    # A sample of mutated files through the user's path: exit 2 with one clean line, or a valid
    # mission that the command then tries to fly (refused here by a port nobody listens on, exit 1).
    import random

    rng = random.Random(14)
    for n in range(8):
        source, text = SHIPPED_TEXTS[rng.randrange(len(SHIPPED_TEXTS))]
        i = rng.randrange(len(text))
        text = text[:i] + rng.choice(_TEXT_PIECES + _NUMBER_TEXTS) + text[i + rng.randrange(4):]
        path = tmp_path / f"f{n}.toml"
        path.write_text(text)
        p = subprocess.run([sys.executable, "-m", "mavquad", "fly", str(path), "--connect", "udpin:127.0.0.1:9",
                            "--connect-timeout", "0.5", "--out", str(tmp_path / f"out{n}")],
                           capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert "Traceback" not in p.stderr, p.stderr[-2000:]
        if p.returncode == 2:
            assert p.stderr.strip().startswith(f"mavquad: error: {path}: ") and len(p.stderr.strip().splitlines()) == 1
        else:
            assert p.returncode == 1 and "heartbeat" in p.stderr.lower(), (p.returncode, p.stderr[-500:])


@pytest.mark.parametrize("autopilot, preset", [("px4", "px4_sih_quadx"), ("ardupilot", "ardupilot_sitl_quad_plus")])
def test_real_vehicle_missions(autopilot, preset):
    from mavquad.vehicle import VEHICLE_PRESETS

    for controller in ("pid", "hosmc"):
        m = load_mission(REPO / f"missions/{autopilot}/{controller}_waypoint.toml")
        assert m.name == f"{autopilot}_{controller}_waypoint" and m.controller.name == controller
        assert m.vehicle.preset == preset and m.vehicle_params() == VEHICLE_PRESETS[preset] and not m.vehicle.overrides
        assert (m.controller.interface, m.controller.rate_hz) == ("attitude", 250.0)
        assert (m.start.mode, m.start.altitude_m, m.duration_s) == ("takeoff", 2.5, 20.0)
        assert [w.position_m for w in m.waypoints] == [(1.0, 1.0, 1.0)]
        m.check_autopilot()
        notes = m.notices_for_real_autopilot()  # only the SITL's saturated motors, said once
        assert all("sitl.ideal_actuators" in n for n in notes)
        if controller == "hosmc":
            assert m.controller.gains.accel_signal == "complementary"  # docs/real_vehicles.md
            assert m.controller.gains.accel_cutoff_hz == 0.3
            assert "acceleration" in m.build_controller().telemetry_needs
