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
    from sitl.wind import WIND_NAMES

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
    from sitl.direct import fly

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
     "unknown key; valid top-level keys: mission, vehicle, controller, start, waypoints, sitl"),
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
