"""The autopilot's own position controller as a baseline (issue 22): controller "autopilot",
interface "position", the reference sent as SET_POSITION_TARGET_LOCAL_NED — its fields, its
mission checks, and a flight through the CLI on the built-in SITL read back from the tlog."""

from __future__ import annotations

import json
import math
import os

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402

from mavquad.cli import main  # noqa: E402
from mavquad.control.types import Reference  # noqa: E402
from mavquad.link.setpoints import (ACCELERATION_IGNORE, POSITION_MASK, VELOCITY_IGNORE, SetpointError,  # noqa: E402
                                    position_setpoint)
from mavquad.mission import MissionError, load_mission, parse_mission  # noqa: E402

MISSION = "missions/thesis/autopilot_sitl_waypoint.toml"


# ------------------------------------------------------------------ SET_POSITION_TARGET_LOCAL_NED fields

def test_position_target_is_the_reference_in_absolute_local_ned():
    # ENU (1, 2, 3) relative to an origin at ENU (10, 20, 5): absolute ENU (11, 22, 8) -> NED (22, 11, -8)
    ref = Reference((1.0, 2.0, 3.0), velocity_m_s=(0.5, -1.0, 0.25), acceleration_m_s2=(0.0, 2.0, -1.0),
                    yaw_rad=0.0)
    f = position_setpoint(ref, (10.0, 20.0, 5.0))
    assert f.coordinate_frame == M.MAV_FRAME_LOCAL_NED == 1
    assert f.position_ned_m == (22.0, 11.0, -8.0)
    assert f.velocity_ned_m_s == (-1.0, 0.5, -0.25)  # free vectors: north = ENU y, east = ENU x, down = -up
    assert f.acceleration_ned_m_s2 == (2.0, 0.0, 1.0)
    assert f.yaw_rad == pytest.approx(math.pi / 2)  # thesis heading 0 = facing east = MAVLink yaw +90°
    assert f.yaw_rate_rad_s == 0.0
    assert f.type_mask == POSITION_MASK == M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE == 2048


def test_position_target_yaw_and_zero_origin():
    f = position_setpoint(Reference((1.0, 2.0, 3.0), yaw_rad=math.pi / 2), (0.0, 0.0, 0.0))
    assert f.position_ned_m == (2.0, 1.0, -3.0)
    assert f.yaw_rad == pytest.approx(0.0, abs=1e-12)  # facing north
    assert position_setpoint(Reference((0.0, 0.0, 0.0), yaw_rad=math.pi), (0, 0, 0)).yaw_rad == pytest.approx(
        -math.pi / 2)  # facing west: yaw -90°, wrapped into (-pi, pi]


@pytest.mark.parametrize("psi", [0.0, 0.3, math.pi / 2, math.pi, -math.pi, -2.5, 2 * math.pi, -2 * math.pi])
def test_yaw_enu_to_ned_is_the_yaw_of_the_attitude_conversion(psi):
    from mavquad.frames import euler_thesis_to_mavlink, yaw_enu_to_ned

    assert yaw_enu_to_ned(psi) == euler_thesis_to_mavlink(0.0, 0.0, psi)[2]
    assert -math.pi < yaw_enu_to_ned(psi) <= math.pi


def test_zero_feedforward_can_be_marked_ignored():
    ref = Reference((1.0, 1.0, 1.0))
    f = position_setpoint(ref, (0.0, 0.0, 0.0), ignore_zero_feedforward=True)
    assert f.type_mask == POSITION_MASK | VELOCITY_IGNORE | ACCELERATION_IGNORE == 2048 | 56 | 448
    f = position_setpoint(ref._replace(velocity_m_s=(0.1, 0.0, 0.0)), (0, 0, 0), ignore_zero_feedforward=True)
    assert f.type_mask == POSITION_MASK | ACCELERATION_IGNORE  # a velocity that is there is sent


@pytest.mark.parametrize("bad", [
    Reference((math.nan, 0.0, 0.0)), Reference((0.0, 0.0, 0.0), velocity_m_s=(0.0, math.inf, 0.0)),
    Reference((0.0, 0.0, 0.0), acceleration_m_s2=(0.0, 0.0, math.nan)), Reference((0.0, 0.0, 0.0), yaw_rad=math.nan),
    Reference((0.0, 0.0)),
])
def test_a_non_finite_reference_is_refused_not_sent(bad):
    with pytest.raises(SetpointError):
        position_setpoint(bad, (0.0, 0.0, 0.0))


def test_a_non_finite_origin_is_refused():
    with pytest.raises(SetpointError, match="origin_enu"):
        position_setpoint(Reference((0.0, 0.0, 0.0)), (0.0, math.nan, 0.0))


# ------------------------------------------------------------------ the mission file

def _autopilot_mission(**replace) -> str:
    text = open(MISSION).read()
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    return text


def test_the_shipped_autopilot_missions_load():
    for path in (MISSION, "missions/px4/autopilot_waypoint.toml", "missions/ardupilot/autopilot_waypoint.toml"):
        m = load_mission(path)
        assert (m.controller.name, m.controller.interface, m.controller.gains) == ("autopilot", "position", None)
    # the same waypoints and timing as the thesis controllers' missions beside them
    for folder in ("px4", "ardupilot"):
        ours, pid = (load_mission(f"missions/{folder}/{n}_waypoint.toml") for n in ("autopilot", "pid"))
        assert (ours.waypoints, ours.duration_s, ours.start, ours.vehicle) == \
            (pid.waypoints, pid.duration_s, pid.start, pid.vehicle)
    ours, pid = load_mission(MISSION), load_mission("missions/thesis/pid_sitl_waypoint.toml")
    assert (ours.waypoints, ours.duration_s, ours.start, ours.vehicle) == \
        (pid.waypoints, pid.duration_s, pid.start, pid.vehicle)


def test_gains_for_the_autopilot_are_refused_naming_what_is_valid():
    text = _autopilot_mission(**{"[start]": "[controller.gains]\nkp_pos = 4.0\n\n[start]"})
    with pytest.raises(MissionError) as e:
        parse_mission(text, "ap.toml")
    msg = str(e.value)
    assert msg.startswith("ap.toml: controller.gains: controller 'autopilot' has no gains")
    assert "name, interface, rate_hz" in msg and "\n" not in msg


@pytest.mark.parametrize("interface", ["attitude", "rates", "direct"])
def test_the_autopilot_flies_only_the_position_interface(interface):
    with pytest.raises(MissionError, match=r"controller.interface: controller 'autopilot' does not support interface "
                                           f"'{interface}'; it supports: position"):
        parse_mission(_autopilot_mission(**{'interface = "position"': f'interface = "{interface}"'}), "ap.toml")


@pytest.mark.parametrize("name", ["pid", "hosmc", "adaptive_pd"])
def test_a_thesis_controller_is_refused_the_position_interface(name):
    text = open("missions/thesis/pid_sitl_waypoint.toml").read().replace('interface = "attitude"',
                                                                         'interface = "position"')
    if name != "pid":  # the PID's gains do not fit the others: none given
        text = text.replace('name = "pid"', f'name = "{name}"').split("[controller.gains]")[0] + \
            "[start]" + text.split("[start]")[1]
    with pytest.raises(MissionError) as e:
        parse_mission(text, "x.toml")
    assert f"controller.interface: controller {name!r} does not support interface 'position'" in str(e.value)
    assert "controller 'autopilot'" in str(e.value)


def test_mavquad_sim_without_an_autopilot_is_one_clear_line(capsys):
    assert main(["sim", "--mission", MISSION]) == 2
    err = capsys.readouterr().err
    assert "needs an autopilot" in err and "--interface position" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_mavquad_sim_interface_position_flies_the_emulated_px4(capsys):
    assert main(["sim", "--mission", MISSION, "--interface", "position", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["status"] == "completed" and m["controller"] == "autopilot" and m["interface"] == "position"
    assert m["final_error_m"] < 0.01, m


# ------------------------------------------------------------------ a flight through the CLI

def test_fly_the_autopilot_mission_on_the_built_in_sitl(tmp_path, capsys):
    assert main(["fly", MISSION, "--out", str(tmp_path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["outcome"] == "completed" and (s["controller"], s["interface"]) == ("autopilot", "position")
    # Measured at this commit: final 1.6 mm, max deviation 3.9 mm (the PID mission beside it:
    # 1.8 mm, 6.1 mm); bounds with a margin of ~3x.
    assert s["final_error_m"] < 0.005 and s["max_deviation_m"] < 0.012, s
    assert s["link"]["setpoint_rate_hz"] == pytest.approx(250.0, rel=0.02)  # what was sent, in vehicle time

    # The tlog, read back by pymavlink: what went out while the vehicle was in OFFBOARD
    log = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    nav = None  # PX4 main mode of the vehicle's last HEARTBEAT (6 = OFFBOARD)
    modes = []
    offboard = {"SET_POSITION_TARGET_LOCAL_NED": [], "SET_ATTITUDE_TARGET": []}
    refs = set()
    while True:
        m = log.recv_match()
        if m is None:
            break
        t = m.get_type()
        if t == "HEARTBEAT" and m.get_srcSystem() == 1:
            nav = (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF
            if not modes or modes[-1] != nav:
                modes.append(nav)
        elif t in offboard and nav == (6, 0):
            offboard[t].append(m)
        elif t == "NAMED_VALUE_FLOAT" and m.get_srcSystem() == 245 and m.name.startswith("ref_"):
            refs.add((m.name, m.value))
    targets = offboard["SET_POSITION_TARGET_LOCAL_NED"]
    assert not offboard["SET_ATTITUDE_TARGET"]
    span_s = (targets[-1].time_boot_ms - targets[0].time_boot_ms) / 1000.0
    assert span_s > 14.0 and (len(targets) - 1) / span_s == pytest.approx(250.0, rel=0.02)
    last = targets[-1]
    assert (last.coordinate_frame, last.type_mask) == (M.MAV_FRAME_LOCAL_NED, POSITION_MASK)
    assert all(math.isfinite(v) for v in (last.x, last.y, last.z, last.vx, last.afx, last.yaw, last.yaw_rate))
    assert last.yaw == pytest.approx(math.pi / 2)
    assert {("ref_x", 1.0), ("ref_y", 1.0), ("ref_z", 1.0)} <= refs
    # the hand-back: OFFBOARD, then Hold (AUTO.LOITER 4/3), then Land (AUTO.LAND 4/6)
    i = modes.index((6, 0))
    assert modes[i + 1:i + 3] == [(4, 3), (4, 6)], modes


# ------------------------------------------------------------------ the bridge's safety on the position interface

def test_a_non_finite_reference_hands_back_and_nothing_non_finite_is_sent():
    from mavquad.control.autopilot import AutopilotController
    from mavquad.offboard import Offboard, SafetyAbort
    from mavquad.vehicle import THESIS_QUADROTOR
    from sitl.mavlink.main import SitlConfig, SitlServer
    from sitl.vehicle import SitlVehicle

    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep"))
    ob = Offboard(transport=srv.open_loopback(), lockstep=True)
    sent = []
    with pytest.raises(SafetyAbort, match="invalid setpoint.*position_m not three finite numbers"):
        with ob:
            ob.arm()
            ob.takeoff(2.5)
            ob.start(AutopilotController(THESIS_QUADROTOR), "position")
            ob.run(Reference((0.5, 0.0, 0.0)), 1.0)
            link_send = ob.link.send
            ob.link.send = lambda msg: (sent.append(msg), link_send(msg))
            ob.run(Reference((math.nan, 0.0, 0.0)), 1.0)
    targets = [m for m in sent if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert all(math.isfinite(v) for m in targets for v in (m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz,
                                                              m.yaw, m.yaw_rate))
    assert ob.hand_back_result["mode"] == "HOLD" and ob.hand_back_result["confirmed"], ob.hand_back_result
    assert srv.vehicle.autopilot.nav_state.value == "AUTO.LOITER"


@pytest.mark.parametrize("position_only", [True, False])
def test_arducopter_thrust_semantics_are_not_demanded_for_a_position_only_flight(position_only):
    """GUID_OPTIONS bit 3 makes SET_ATTITUDE_TARGET's thrust a thrust; a flight that sends only
    SET_POSITION_TARGET_LOCAL_NED has no thrust, so nothing is demanded or changed."""
    from test_link_ardupilot import FakeArduCopter

    from mavquad.link.connection import LinkError
    from mavquad.offboard import Offboard

    fake = FakeArduCopter(guid_options=0)
    ob = Offboard(transport=fake, position_only=position_only)
    try:
        if position_only:
            ob.connect(2.0)
            assert ob.flavour == "ardupilot" and fake.params["GUID_OPTIONS"][0] == 0.0
            with pytest.raises(ValueError, match="position_only=True.*only the 'position' interface"):
                from mavquad.control.pid import PIDController
                ob.start(PIDController(ob.vehicle), "attitude")
        else:
            with pytest.raises(LinkError, match="GUID_OPTIONS = 0"):
                ob.connect(2.0)
    finally:
        ob.link.close()


def test_fly_a_circle_with_the_autopilot_sends_its_velocity_and_acceleration(tmp_path, capsys):
    """A trajectory's reference carries velocity and acceleration: the position interface sends
    them as SET_POSITION_TARGET_LOCAL_NED feed-forward (NED), and the emulated PX4 flies the circle."""
    import re

    text = open("missions/thesis/pid_sitl_circle.toml").read()
    text = re.sub(r"\[controller\.gains\].*?\n\n", "", text, flags=re.S)
    text = text.replace('name = "pid"', 'name = "autopilot"').replace('interface = "attitude"', 'interface = "position"')
    path = tmp_path / "autopilot_circle.toml"
    path.write_text(text)
    assert main(["fly", str(path), "--out", str(tmp_path / "out"), "--json", "--no-figures"]) == 0
    s = json.loads(capsys.readouterr().out)
    # Measured at this commit: circle rms 9.3 cm, max 10.9 cm, lag 30 ms (the PID's mission beside
    # it: 1.2 / 1.7 cm); bounds with a margin of ~1.5x
    assert s["trajectory"]["rms_error_m"] < 0.14 and s["trajectory"]["max_error_m"] < 0.17, s["trajectory"]
    log = mavutil.mavlink_connection(str(tmp_path / "out" / "flight.tlog"))
    speeds, accels = [], []
    while (m := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        speeds.append(math.hypot(m.vx, m.vy))
        accels.append(math.hypot(m.afx, m.afy))
    # r 1 m, T 6 s: 2 pi r / T = 1.05 m/s and (2 pi / T)^2 r = 1.10 m/s^2 on the circle
    assert max(speeds) == pytest.approx(2 * math.pi / 6.0, rel=1e-4)
    assert max(accels) == pytest.approx((2 * math.pi / 6.0) ** 2, rel=1e-4)
