"""The SITL through raw MAVLink, as a pymavlink user flies it (PX4 behaviour: protocol/PX4_OFFBOARD.md).

Most tests run ``python -m sitl`` as a subprocess, exactly as a user starts it; the ones that
need the server's counters run it in-process. PX4 instances (ports 14580+N -> 14540+N, system
id 1+N), never 0 (the MAVSDK tests' ports):

* 3: one SITL shared by the on-the-ground tests (identity, ACKs, streams, parameters, TCP);
* 4: a fresh SITL per flight (the offboard flow, parameters that change the flight);
* 5: the offboard-loss failsafe at speedup 1, and the signing tests;
* 7: the example mission script ``missions/examples/pymavlink_offboard.py``.

As on a real PX4 v1.15.2 (docs/sitl_vs_px4.md), the vehicle accepts arming only after its
readiness delay (5 s by default), sends STATUSTEXT only to a client that heartbeats as a GCS
(:func:`connect` does), and its local NED origin lies above home (the ground reads z = +1.3):
heights are taken relative to HOME_POSITION.z (:func:`height`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

# wallclock (docs/results/test_suite.md): a pymavlink client as a user writes one: its setpoint stream and waits run on the wall clock,
# against the SITL's realtime clock (PX4's failsafe timing, readiness, stream rates are subjects here)
pytestmark = pytest.mark.wallclock

os.environ["MAVLINK20"] = "1"  # before mavutil picks its dialect
from pymavlink import mavutil  # noqa: E402

if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":  # imported earlier without MAVLINK20
    mavutil.set_dialect("common")
M = mavutil.mavlink

REPO_ROOT = Path(__file__).resolve().parents[1]
#: PX4 custom_mode words (px4_custom_mode.h: main << 16 | sub << 24)
PX4_CUSTOM_MODE = {"OFFBOARD": 0x00060000, "TAKEOFF": 0x02040000, "LOITER": 0x03040000, "LAND": 0x06040000}

GROUND, FLIGHT, FAILSAFE, SCRIPT = 3, 4, 5, 7
NAN = math.nan
ALL_NAN = (NAN,) * 7

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# SET_POSITION_TARGET_LOCAL_NED type masks MAVSDK sends (offboard_impl.cpp)
MASK_POSITION = 0x9F8  # set_position_ned: velocity, acceleration, yaw rate ignored
MASK_VELOCITY_BODY = 0x5C7  # set_velocity_body: position, acceleration, yaw ignored
# SET_ATTITUDE_TARGET type masks MAVSDK sends
MASK_ATTITUDE = 7  # body rates ignored
MASK_RATES = 128  # attitude ignored

HOVER_THRUST = 0.5  # MPC_THR_HOVER of the SITL vehicle (thrust-to-weight 2)


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple:
    """ZYX Euler angles [rad] -> (w, x, y, z), as MAVSDK's send_attitude builds q."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def connect(mav_client, sitl, ready: bool = True, heartbeat: bool = True, **kw):
    """A pymavlink client on the SITL's offboard link, once it hears the vehicle; it heartbeats as
    a GCS (as MAVSDK, so it gets STATUSTEXT) and, with ``ready``, waits until the vehicle may arm
    (HEARTBEAT system_status STANDBY, after the readiness delay)."""
    c = mav_client(sitl.url, target_system=sitl.system_id, **kw)
    c.wait(None, lambda m: m.get_srcSystem() == sitl.system_id, timeout=10, what="the vehicle")
    if heartbeat:
        c.send_heartbeat()
    if ready:
        wait_ready(c)
    return c


def wait_ready(client, timeout: float = 15.0):
    """The vehicle's HEARTBEAT once it shows STANDBY (armable): PX4 shows UNINIT before."""
    return client.wait_heartbeat(lambda m: m.system_status == M.MAV_STATE_STANDBY, timeout, "readiness (STANDBY)")


def home_z(client) -> float:
    """HOME_POSITION.z: where home (the ground at the start) lies in the local NED frame."""
    if getattr(client, "home_z", None) is None:
        client.home_z = client.wait("HOME_POSITION", timeout=3).z
    return client.home_z


def height(client, m) -> float:
    """Height above home [m] of a LOCAL_POSITION_NED (the local origin is not the ground)."""
    return home_z(client) - m.z


def rate_hz(client, mtype: str, duration: float = 2.0) -> float:
    """Measured arrival rate of ``mtype`` over ``duration`` seconds of wall time."""
    client.poll(0.3)  # let a change settle and empty the socket of older traffic
    n = 0
    end = time.monotonic() + duration
    while time.monotonic() < end:
        m = client.recv(0.05)
        if m is not None and m.get_type() == mtype:
            n += 1
    return n / duration


def altitude_steady(client, target_m: float, tol_m: float = 0.3, hold_s: float = 0.5, timeout: float = 15.0):
    home_z(client)
    return client.wait_steady("LOCAL_POSITION_NED",
                              lambda m: abs(height(client, m) - target_m) < tol_m and abs(m.vz) < 0.3,
                              hold_s, timeout, f"altitude {target_m} m above home")


def takeoff(client, altitude_m: float, timeout: float = 20.0) -> None:
    """Arm, NAV_TAKEOFF with MAVSDK's all-NaN params, wait for Hold at ``altitude_m``."""
    assert client.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, NAN, NAN, NAN, NAN, NAN, NAN) == ACCEPTED
    client.wait_armed(True)
    assert client.command_result(M.MAV_CMD_NAV_TAKEOFF, *ALL_NAN) == ACCEPTED
    client.wait_mode("TAKEOFF", timeout=3)
    client.wait_mode("LOITER", timeout=timeout)
    altitude_steady(client, altitude_m, timeout=timeout)


def start_offboard(client, factory, rate: float = 50.0):
    """Stream ``factory`` at ``rate`` Hz, then DO_SET_MODE(1|128, 6, 0) as MAVSDK's offboard.start()."""
    stream = client.stream(factory, rate)
    time.sleep(0.1)
    assert client.set_mode(6, 0) == ACCEPTED
    hb = client.wait_heartbeat(lambda m: m.custom_mode == PX4_CUSTOM_MODE["OFFBOARD"], timeout=3,
                               what="OFFBOARD in the heartbeat")
    assert client.flightmode(hb) == "OFFBOARD"
    return stream


# =================================================================================================
# On the ground: one SITL for the module (instance 3, with a TCP port)
# =================================================================================================


@pytest.fixture(scope="module")
def ground_sitl(module_sitl_process):
    tcp_port = free_tcp_port()
    sitl = module_sitl_process(GROUND, "--tcp-port", tcp_port)
    sitl.tcp_port = tcp_port
    return sitl


@pytest.fixture
def ground(ground_sitl, mav_client):
    assert ground_sitl.alive, ground_sitl.stderr()
    return connect(mav_client, ground_sitl)


# =================================================================================================
# Readiness and STATUSTEXT (instance 6: a fresh SITL)
# =================================================================================================

READY = 6


def statustexts(client, since: int = 0) -> list:
    """The texts received since index ``since``, PX4's chunks joined (same id, chunk_seq 0, 1, ...)."""
    out, parts = [], {}
    for m in client.chunks[since:]:
        parts.setdefault(m.id, []).append(m)
        if len(m.text) < 50:
            out.append("".join(p.text for p in sorted(parts.pop(m.id), key=lambda p: p.chunk_seq)))
    return out


def test_arming_before_ready_rejected_with_px4s_reason_then_accepted(sitl_process, mav_client):
    """As a real PX4 after boot: arming TEMPORARILY_REJECTED with its reason (STATUSTEXT only to a
    client that heartbeats as a GCS), HEARTBEAT system_status UNINIT, no ATTITUDE until the
    attitude is valid; after --ready-delay seconds STANDBY and arming accepted."""
    sitl = sitl_process(READY, "--ready-delay", 3)
    c = connect(mav_client, sitl, ready=False, source_system=200)
    c.chunks = []
    record = c.recv

    def recv(timeout: float = 0.1):
        m = record(timeout)
        if m is not None and m.get_type() == "STATUSTEXT":
            c.chunks.append(m)
        return m

    c.recv = recv
    hb = c.wait_heartbeat()
    assert hb.system_status == M.MAV_STATE_UNINIT
    assert "ATTITUDE" not in c.last and "LOCAL_POSITION_NED" in c.last and "ODOMETRY" in c.last
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == TEMPORARILY_REJECTED
    c.poll(0.3)
    assert statustexts(c) == ["Arming denied: Resolve system health failures first\t",
                              "Preflight Fail: vertical velocity unstable"]
    assert all(m.severity == M.MAV_SEVERITY_CRITICAL for m in c.chunks)
    assert not c.armed

    n = len(c.chunks)
    results = []
    while True:
        results.append(c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        if results[-1] == ACCEPTED:
            break
        assert len(results) < 40, results
        c.poll(0.25)
    t_armed = c.last["LOCAL_POSITION_NED"].time_boot_ms / 1000.0  # the vehicle's clock at the ACK
    assert 3.0 <= t_armed <= 3.0 + 0.6, t_armed
    assert set(results[:-1]) == {TEMPORARILY_REJECTED}
    assert "ATTITUDE" in c.last  # streaming by now
    c.poll(0.3)
    texts = statustexts(c, n)
    assert "Armed by external command\t" in texts, texts
    assert texts.count("Arming denied: Resolve system health failures first\t") == len(results) - 1
    hb = c.wait_armed(True)
    assert hb.system_status == M.MAV_STATE_ACTIVE
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED


def test_statustext_only_to_a_link_that_heartbeats_as_gcs(sitl_server, mav_client):
    srv = sitl_server(READY, ready_delay_s=0.0)
    c = mav_client(f"udpin:127.0.0.1:{14540 + READY}", target_system=1 + READY)
    c.wait_heartbeat(timeout=5)
    c.send(c.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    c.poll(0.3)
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED  # "Armed by external command"
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED
    c.poll(0.5)
    assert c.statustexts == [] and srv.stats["tx_packets"] > 0
    c.send_heartbeat()  # MAV_TYPE_GCS, as MAVSDK: what was said meanwhile comes now (PX4 queues a few)
    c.poll(0.3)
    assert [text for _, _, text in c.statustexts] == ["Armed by external command\t", "Disarmed by external command\t"]
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    c.poll(0.3)
    assert [text for _, _, text in c.statustexts][2:] == ["Armed by external command\t"]
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED


def test_identity_heartbeat(ground, ground_sitl):
    hb = ground.wait_heartbeat()
    assert hb.get_srcSystem() == 1 + GROUND and hb.get_srcComponent() == 1  # --instance N -> system id 1+N
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.base_mode == 29  # PX4 AUTO.*: CUSTOM | AUTO | GUIDED | STABILIZE
    assert hb.custom_mode == PX4_CUSTOM_MODE["LOITER"]
    assert ground.conn.flightmode == "LOITER"  # pymavlink's own PX4 decoding
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert hb.mavlink_version == 3
    t1 = ground.heartbeat_time
    ground.wait_heartbeat()
    assert 0.8 < ground.heartbeat_time - t1 < 1.2  # 1 Hz


def test_identity_request_message(ground):
    # AUTOPILOT_VERSION on REQUEST_MESSAGE(148), as MAVSDK asks at discovery (other params NaN)
    ground.last.pop("AUTOPILOT_VERSION", None)
    ack = ground.command(M.MAV_CMD_REQUEST_MESSAGE, 148, NAN, NAN, NAN, NAN, NAN, NAN)
    assert ack is not None and ack.result == ACCEPTED
    assert ack.target_system == 255 and ack.target_component == 190
    av = ground.last.get("AUTOPILOT_VERSION") or ground.wait("AUTOPILOT_VERSION", timeout=1)
    for cap in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED, M.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
        assert av.capabilities & cap, cap
    assert av.flight_sw_version >> 24 == 1 and av.flight_sw_version & 0xFF == 255  # 1.x release

    # HOME_POSITION on REQUEST_MESSAGE(242): switch its 0.5 Hz stream off first, so the answer
    # can only come from the request
    assert ground.command_result(M.MAV_CMD_SET_MESSAGE_INTERVAL, 242, -1) == ACCEPTED
    try:
        ground.poll(0.2)
        ground.last.pop("HOME_POSITION", None)
        t0 = time.monotonic()
        assert ground.command_result(M.MAV_CMD_REQUEST_MESSAGE, 242, NAN, NAN, NAN, NAN, NAN, NAN) == ACCEPTED
        home = ground.last.get("HOME_POSITION") or ground.wait("HOME_POSITION", timeout=1)
        assert time.monotonic() - t0 < 0.5
        assert home.latitude == pytest.approx(473977420, abs=20) and home.longitude == pytest.approx(85455940, abs=20)
        assert home.altitude == pytest.approx(488000, abs=100)  # mm AMSL
        with pytest.raises(AssertionError):  # the stream itself stays off
            ground.wait("HOME_POSITION", timeout=2.2)
    finally:
        assert ground.command_result(M.MAV_CMD_SET_MESSAGE_INTERVAL, 242, 0) == ACCEPTED  # 0 = default rate
    ground.wait("HOME_POSITION", timeout=3)
    # a message the vehicle cannot produce: DENIED (PX4 mavlink_receiver)
    assert ground.command_result(M.MAV_CMD_REQUEST_MESSAGE, 9999) == DENIED


def test_offboard_without_setpoints_accepted_while_disarmed_as_px4(ground):
    """PX4 v1.15.2 (measured): DO_SET_MODE OFFBOARD disarmed with no setpoint stream is ACCEPTED, the
    heartbeat shows OFFBOARD (at its next 1 Hz beat: no extra heartbeat on a mode change) with
    system_status UNINIT (not armable there); arming is refused. Must run before any test that
    streams setpoints to this SITL (file order): no proof of life."""
    ground.wait_heartbeat()
    beats = [ground.heartbeat_time]
    assert ground.set_mode(6, 0) == ACCEPTED
    t_ack = time.monotonic()
    hb = ground.wait_mode("OFFBOARD", timeout=1.3)
    beats.append(ground.heartbeat_time)
    assert ground.heartbeat_time - t_ack <= 1.1
    assert hb.system_status == M.MAV_STATE_UNINIT
    assert ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == TEMPORARILY_REJECTED
    assert ground.set_mode(4, 3) == ACCEPTED
    hb = ground.wait_mode("LOITER", timeout=1.3)
    beats.append(ground.heartbeat_time)
    assert hb.system_status == M.MAV_STATE_STANDBY
    ground.wait_heartbeat()
    beats.append(ground.heartbeat_time)
    gaps = [b - a for a, b in zip(beats, beats[1:])]
    assert all(0.75 < g < 1.25 for g in gaps), gaps  # strictly 1 Hz through both mode changes


def test_command_ack_codes(ground):
    # unknown command -> UNSUPPORTED
    assert ground.command_result(31999, 1, 2, 3) == UNSUPPORTED
    # wrong target system / component -> FAILED, and nothing happens
    assert ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=99) == FAILED
    assert ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_component=99) == FAILED
    # target_system 0 is accepted only for the capability requests (PX4 evaluate_target_ok)
    assert ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=0) == FAILED
    assert ground.command_result(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1, target_system=0) == ACCEPTED
    # target_component 0 (broadcast) is fine
    assert ground.command_result(M.MAV_CMD_REQUEST_MESSAGE, 148, target_component=0) == ACCEPTED
    ground.poll(0.3)
    assert not ground.armed
    # AUTO.MISSION without a mission, unsupported auto sub-mode -> TEMPORARILY_REJECTED
    assert ground.set_mode(4, 4) == TEMPORARILY_REJECTED
    assert ground.set_mode(4, 99) == TEMPORARILY_REJECTED
    # disarming a disarmed vehicle is a no-op (TRANSITION_NOT_CHANGED -> ACCEPTED)
    assert ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED
    # every command is answered within MAVSDK's 0.5 s command timeout
    t0 = time.monotonic()
    assert ground.command(M.MAV_CMD_REQUEST_MESSAGE, 148, timeout=0.5) is not None
    assert time.monotonic() - t0 < 0.5


@pytest.mark.parametrize("command,params,px4_result", [
    (M.MAV_CMD_DO_SET_MODE, (0, 0, 0), ACCEPTED),  # no CUSTOM flag, no legacy flag: TRANSITION_NOT_CHANGED
    (M.MAV_CMD_DO_SET_MODE, (1, 9, 0), ACCEPTED),  # unknown main mode: desired_nav_state stays MAX -> ACCEPTED
    (M.MAV_CMD_COMPONENT_ARM_DISARM, (2,), UNSUPPORTED),  # "Unsupported ARM_DISARM param": cmd_result untouched
], ids=["set_mode_no_flags", "set_mode_unknown_main", "arm_param_2"])
def test_command_ack_codes_corner_cases_as_px4(ground, command, params, px4_result):
    assert ground.command_result(command, *params) == px4_result


def test_set_mode_message_as_px4(ground):
    try:
        ground.send(ground.mav.set_mode_encode(0, 1, PX4_CUSTOM_MODE["TAKEOFF"]))
        ack = ground.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_SET_MODE, timeout=1)
        assert ack.result == ACCEPTED
        ground.wait_mode("TAKEOFF", timeout=2)
    finally:
        ground.set_mode(4, 3)


def test_message_interval(ground):
    attitude = M.MAVLINK_MSG_ID_ATTITUDE
    try:
        for hz in (20.0, 200.0):
            assert ground.command_result(M.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 1e6 / hz) == ACCEPTED
            measured = rate_hz(ground, "ATTITUDE", 2.0)
            assert measured == pytest.approx(hz, rel=0.15), (hz, measured)
            ground.last.pop("MESSAGE_INTERVAL", None)
            ground.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, attitude)  # as PX4: MESSAGE_INTERVAL, then the ACK
            mi = ground.last.get("MESSAGE_INTERVAL") or ground.wait("MESSAGE_INTERVAL", timeout=1)
            assert mi.message_id == attitude
            assert mi.interval_us == pytest.approx(1e6 / hz, rel=0.01)
        # -1 disables the stream
        assert ground.command_result(M.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, -1) == ACCEPTED
        assert rate_hz(ground, "ATTITUDE", 1.0) == 0.0
        assert rate_hz(ground, "ATTITUDE_QUATERNION", 0.5) > 0  # the others keep going
        # a message the vehicle has no stream for -> FAILED (PX4)
        assert ground.command_result(M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == FAILED
    finally:
        # 0 restores the default (onboard link: ATTITUDE 100 Hz)
        assert ground.command_result(M.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 0) == ACCEPTED
    assert rate_hz(ground, "ATTITUDE", 1.0) == pytest.approx(100.0, rel=0.15)


def test_param_request_list(ground):
    msgs = ground.param_list()
    assert msgs, "no PARAM_VALUE"
    count = msgs[0].param_count
    assert all(m.param_count == count for m in msgs)
    assert count >= 20
    by_index = {m.param_index: m for m in msgs}
    assert sorted(by_index) == list(range(count)), "indexes must be unique and cover 0..count-1"
    names = [m.param_id for m in by_index.values()]
    assert len(set(names)) == count
    by_name = {m.param_id: m for m in by_index.values()}
    assert all(m.param_type in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_REAL32) for m in msgs)
    # PX4 names, types and defaults; int32 byte-wise
    assert by_name["COM_OF_LOSS_T"].param_type == M.MAV_PARAM_TYPE_REAL32
    assert by_name["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert by_name["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5)
    assert by_name["COM_OBL_RC_ACT"].param_type == M.MAV_PARAM_TYPE_INT32
    assert ground.param_value(by_name["COM_OBL_RC_ACT"]) == 0
    assert ground.param_value(by_name["MAV_SYS_ID"]) == 1 + GROUND
    assert ground.param_value(by_name["SYS_AUTOSTART"]) == 4001
    assert by_name["SYS_AUTOSTART"].param_value != 4001.0  # really byte-wise, not a float 4001
    # read by index and by name agree
    m = ground.param_get("MPC_THR_HOVER")
    assert m is not None and m.param_value == pytest.approx(HOVER_THRUST)
    ground.send(ground.mav.param_request_read_encode(ground.target_system, 1, b"", m.param_index))
    again = ground.wait("PARAM_VALUE", lambda x: x.param_index == m.param_index, timeout=1)
    assert again.param_id == "MPC_THR_HOVER"


def test_param_set_float_and_int(ground):
    try:
        echo = ground.param_set("COM_OF_LOSS_T", 2.5, M.MAV_PARAM_TYPE_REAL32)
        assert echo is not None and echo.param_type == M.MAV_PARAM_TYPE_REAL32 and echo.param_value == 2.5
        assert ground.param_get("COM_OF_LOSS_T").param_value == 2.5

        echo = ground.param_set("COM_OBL_RC_ACT", 4, M.MAV_PARAM_TYPE_INT32)  # byte-wise
        assert echo is not None and echo.param_type == M.MAV_PARAM_TYPE_INT32
        assert ground.wire_to_int(echo.param_value) == 4
        assert ground.wire_to_int(ground.param_get("COM_OBL_RC_ACT").param_value) == 4
    finally:
        ground.param_set("COM_OF_LOSS_T", 1.0, M.MAV_PARAM_TYPE_REAL32)
        ground.param_set("COM_OBL_RC_ACT", 0, M.MAV_PARAM_TYPE_INT32)
    assert ground.param_get("COM_OF_LOSS_T").param_value == 1.0
    assert ground.wire_to_int(ground.param_get("COM_OBL_RC_ACT").param_value) == 0
    # an unknown name gets no PARAM_VALUE
    assert ground.param_set("NO_SUCH_PARAM", 1.0, timeout=0.5) is None


def test_param_set_type_mismatch_is_ignored_as_px4(ground):
    try:
        echo = ground.param_set("COM_OBL_RC_ACT", 4.0, M.MAV_PARAM_TYPE_REAL32, timeout=0.5)
        value = ground.wire_to_int(ground.param_get("COM_OBL_RC_ACT").param_value)
        assert echo is None and value == 0, (echo, value)
    finally:
        ground.param_set("COM_OBL_RC_ACT", 0, M.MAV_PARAM_TYPE_INT32)


def test_timesync_and_ping(ground):
    ts1 = time.monotonic_ns()
    ground.send(ground.mav.timesync_encode(0, ts1))
    reply = ground.wait("TIMESYNC", lambda m: m.ts1 == ts1, timeout=1)
    assert reply.tc1 != 0 and reply.get_srcSystem() == 1 + GROUND
    # PING to everybody (0/0) is echoed with the target = us, same seq and time
    t_us = int(time.time() * 1e6)
    ground.send(ground.mav.ping_encode(t_us, 4242, 0, 0))
    pong = ground.wait("PING", lambda m: m.seq == 4242, timeout=1)
    assert pong.time_usec == t_us and pong.target_system == 255 and pong.target_component == 190


def test_arm_then_disarm_on_the_ground(ground):
    """Armed in Hold on the ground the vehicle stays landed (PX4: idle until a takeoff is
    commanded): a plain disarm is accepted, and COM_DISARM_PRFLT disarms it by itself."""
    try:
        assert ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
        ground.wait_armed(True)
        ground.poll(0.5)
        assert ground.wait("EXTENDED_SYS_STATE", timeout=1).landed_state == M.MAV_LANDED_STATE_ON_GROUND
        assert not any("akeoff" in text for _, _, text in ground.statustexts), ground.statustexts
        assert ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED
        ground.wait_armed(False, timeout=2)

        # 1.5 s: longer than a heartbeat period, or the 1 Hz heartbeat may never show it armed
        assert ground.param_set("COM_DISARM_PRFLT", 1.5).param_value == 1.5
        n = len(ground.statustexts)
        assert ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
        t0 = time.monotonic()
        ground.wait_armed(True)
        ground.wait_armed(False, timeout=3)
        said = [t for t, _, text in ground.statustexts[n:] if text == "Disarmed by auto preflight disarming\t"]
        assert said and 1.3 < said[0] - t0 < 1.8, (ground.statustexts[n:], t0)
    finally:
        ground.param_set("COM_DISARM_PRFLT", 10.0)
        if ground.armed:
            ground.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)  # forced


def test_tcp_link(ground_sitl, mav_client):
    for _ in range(2):  # a second client after the first disconnected
        c = mav_client(f"tcp:127.0.0.1:{ground_sitl.tcp_port}", target_system=ground_sitl.system_id)
        c.wait_heartbeat(timeout=5)
        assert c.command_result(M.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
        c.wait("ATTITUDE", timeout=1)  # the onboard stream set
        c.close()
        time.sleep(0.2)
    assert ground_sitl.alive


# =================================================================================================
# Flights (instance 4): a fresh SITL each
# =================================================================================================


def test_offboard_flow(sitl_process, mav_client):
    """What a MAVSDK user does, in raw messages: arm, takeoff, offboard attitude / rates /
    position / body velocity, land, auto-disarm."""
    # speedup 3 for time; COM_OF_LOSS_T 3 s (1 s of wall time) so that a stalled test machine cannot
    # trigger the offboard-loss failsafe mid-flight (that failsafe is tested at speedup 1 below)
    sitl = sitl_process(FLIGHT, "--speedup", 3, "--param", "COM_OF_LOSS_T=3")
    c = connect(mav_client, sitl)
    c.note("connected")
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, NAN, NAN, NAN, NAN, NAN, NAN) == ACCEPTED
    hb = c.wait_armed(True)
    assert hb.system_status == M.MAV_STATE_ACTIVE and hb.base_mode == 157
    # arming an armed vehicle: PX4 Commander::arm() -> TRANSITION_NOT_CHANGED -> ACCEPTED
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED

    assert c.command_result(M.MAV_CMD_NAV_TAKEOFF, *ALL_NAN) == ACCEPTED
    hb = c.wait_mode("TAKEOFF", timeout=2)
    assert hb.custom_mode == PX4_CUSTOM_MODE["TAKEOFF"]
    c.wait_mode("LOITER", timeout=10)
    altitude_steady(c, 2.5)  # MIS_TAKEOFF_ALT default
    c.note("took off")
    assert c.wait("EXTENDED_SYS_STATE", timeout=1).landed_state == M.MAV_LANDED_STATE_IN_AIR

    # disarm in the air -> TEMPORARILY_REJECTED, still flying
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == TEMPORARILY_REJECTED
    assert c.wait_heartbeat().base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED

    # --- offboard, attitude setpoints (mask 7) at 50 Hz
    level = euler_to_quaternion(0, 0, 0)
    stream = start_offboard(c, lambda: c.attitude_target(level, HOVER_THRUST, type_mask=MASK_ATTITUDE))
    assert c.heartbeat.base_mode == 1 | 16 | 128  # PX4: attitude control on, no AUTO/GUIDED
    c.note("offboard")
    roll = math.radians(8)
    q = euler_to_quaternion(roll, 0, 0)
    stream.set(lambda: c.attitude_target(q, HOVER_THRUST / math.cos(roll), type_mask=MASK_ATTITUDE))
    c.wait_steady("ATTITUDE", lambda m: abs(m.roll - roll) < math.radians(1.0) and abs(m.pitch) < math.radians(1.0),
                  hold_s=0.25, timeout=5, what="roll 8 deg")
    stream.set(lambda: c.attitude_target(level, HOVER_THRUST, type_mask=MASK_ATTITUDE))
    c.wait_steady("ATTITUDE", lambda m: abs(m.roll) < math.radians(1.5), hold_s=0.3, timeout=5, what="level")
    c.note("attitude done")

    # --- body-rate setpoints (mask 128, q = 0 as MAVSDK): yaw rate followed
    stream.set(lambda: c.attitude_target((0, 0, 0, 0), HOVER_THRUST, (0, 0, 0.5), type_mask=MASK_RATES))
    c.wait_steady("ATTITUDE", lambda m: abs(m.yawspeed - 0.5) < 0.05, hold_s=0.25, timeout=5, what="yaw rate 0.5")
    hb = c.wait_heartbeat()
    assert c.flightmode(hb) == "OFFBOARD" and hb.base_mode == 1 | 128  # PX4: body-rate offboard, no STABILIZE
    c.note("rates done")

    # --- position setpoint, LOCAL_NED, mask 0x9F8, yaw 90 deg (east)
    target = (2.0, 1.0, -3.0)  # LOCAL_NED: the local frame, whose origin is 1.3 m above home
    stream.set(lambda: c.position_target_local_ned(target, yaw=math.pi / 2, type_mask=MASK_POSITION))
    m = c.wait_steady("LOCAL_POSITION_NED", lambda m: math.dist((m.x, m.y, m.z), target) < 0.25, hold_s=0.5,
                      timeout=15, what=f"arrival at {target}")
    assert abs(height(c, m) - (home_z(c) + 3.0)) < 0.3
    assert abs(c.wait("GLOBAL_POSITION_INT", timeout=1).relative_alt / 1000.0 - height(c, m)) < 0.3
    c.note("position reached")
    att = c.wait("ATTITUDE", timeout=1)
    assert abs(math.remainder(att.yaw - math.pi / 2, 2 * math.pi)) < math.radians(5)

    # --- velocity in BODY_NED: 1 m/s forward while heading east -> NED velocity east
    stream.set(lambda: c.position_target_local_ned(vel=(1.0, 0.0, 0.0), yaw_rate=0.0, type_mask=MASK_VELOCITY_BODY,
                                                   frame=M.MAV_FRAME_BODY_NED))
    m = c.wait_steady("LOCAL_POSITION_NED", lambda m: abs(m.vy - 1.0) < 0.15 and abs(m.vx) < 0.15 and abs(m.vz) < 0.2,
                      hold_s=0.5, timeout=8, what="1 m/s east")
    assert m.y > target[1]
    c.note("velocity done")

    # --- land (still streaming, as a client that switches mode directly), auto-disarm
    assert c.command_result(M.MAV_CMD_NAV_LAND, *ALL_NAN) == ACCEPTED
    hb = c.wait_mode("LAND", timeout=2)
    assert hb.custom_mode == PX4_CUSTOM_MODE["LAND"]
    stream.stop()
    c.note("landing")
    c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_LANDING, timeout=2)
    hb = c.wait_armed(False, timeout=20)
    c.note("disarmed")
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert any("Disarmed" in text for _, _, text in c.statustexts), c.statustexts
    assert c.wait("EXTENDED_SYS_STATE", timeout=1).landed_state == M.MAV_LANDED_STATE_ON_GROUND
    m = c.wait("LOCAL_POSITION_NED", timeout=1)
    assert abs(height(c, m)) < 0.1 and m.y > target[1]  # landed where it was, not back home


def test_params_change_the_flight(sitl_process, mav_client):
    """MIS_TAKEOFF_ALT (float) sets the takeoff altitude; COM_OBL_RC_ACT (int32, byte-wise) the
    offboard-loss action."""
    sitl = sitl_process(FLIGHT, "--speedup", 3)
    c = connect(mav_client, sitl)
    assert c.param_set("MIS_TAKEOFF_ALT", 4.0, M.MAV_PARAM_TYPE_REAL32).param_value == 4.0
    assert c.wire_to_int(c.param_set("COM_OBL_RC_ACT", 4, M.MAV_PARAM_TYPE_INT32).param_value) == 4
    takeoff(c, 4.0)
    stream = start_offboard(c, lambda: c.attitude_target(euler_to_quaternion(0, 0, 0), HOVER_THRUST))
    c.poll(0.3)
    stream.stop()
    hb = c.wait_heartbeat(lambda m: c.flightmode(m) != "OFFBOARD", timeout=3)
    assert c.flightmode(hb) == "LAND"


# =================================================================================================
# Offboard-loss failsafe, wall clock at speedup 1 (instance 5)
# =================================================================================================


@pytest.mark.parametrize("action", ["position", "hold", "land"])
def test_offboard_loss_failsafe(sitl_process, mav_client, action):
    """COM_OBL_RC_ACT 0 (default, Position; no sticks: descends in POSCTL, as a real PX4 v1.15.2),
    5 (Hold), 4 (Land)."""
    rc_act = {"position": [], "hold": ["--param", "COM_OBL_RC_ACT=5"], "land": ["--param", "COM_OBL_RC_ACT=4"]}
    args = ["--param", "MIS_TAKEOFF_ALT=1.5"] + rc_act[action]
    sitl = sitl_process(FAILSAFE, *args)
    c = connect(mav_client, sitl)
    loss_t = c.param_get("COM_OF_LOSS_T").param_value
    assert loss_t == 1.0  # PX4 default
    takeoff(c, 1.5)
    stream = start_offboard(c, lambda: c.attitude_target(euler_to_quaternion(0, 0, 0), HOVER_THRUST))
    c.poll(0.5)
    n = len(c.statustexts)
    last_sent = stream.stop()
    hb = c.wait_heartbeat(lambda m: c.flightmode(m) != "OFFBOARD", timeout=loss_t + 2.5)
    elapsed = time.monotonic() - last_sent
    # the heartbeat is strictly 1 Hz: it shows the failsafe up to 1 s after it happened (PX4 v1.15.2
    # measured 2.06 s with COM_OF_LOSS_T = 1); the failsafe itself is announced at once
    assert loss_t - 0.1 <= elapsed <= loss_t + 1.0 + 0.4, elapsed
    expected = {"position": "POSCTL", "hold": "LOITER", "land": "LAND"}[action]
    assert c.flightmode(hb) == expected
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    c.poll(0.2)
    said = [(t, text) for t, _, text in c.statustexts[n:] if text == "Failsafe activated\t"]  # PX4's words
    assert said, c.statustexts[n:]
    assert loss_t - 0.1 <= said[0][0] - last_sent <= loss_t + 0.4, said[0][0] - last_sent
    if action in ("land", "position"):
        c.wait("LOCAL_POSITION_NED", lambda m: m.vz > 0.3, timeout=3)  # descending
    else:
        altitude_steady(c, 1.5, hold_s=0.5, timeout=5)


# =================================================================================================
# Signing (instance 5)
# =================================================================================================

KEY = bytes(range(32))


def test_signing_in_process(sitl_server, mav_client):
    srv = sitl_server(FAILSAFE, signing_key=KEY)
    url = f"udpin:127.0.0.1:{14540 + FAILSAFE}"

    unsigned = mav_client(url, target_system=1 + FAILSAFE)
    hb = unsigned.wait_heartbeat(timeout=5)
    assert hb.get_msgbuf()[2] & M.MAVLINK_IFLAG_SIGNED  # the vehicle signs everything; an unsigned receiver
    assert len(hb.get_msgbuf()) == 10 + 9 + 2 + 13  # still decodes it (header, payload, CRC, signature)
    before = srv.stats["unsigned_rejected"]
    assert unsigned.command(M.MAV_CMD_REQUEST_MESSAGE, 148, timeout=0.7) is None  # dropped, no ACK
    assert srv.stats["unsigned_rejected"] > before
    unsigned.close()

    wrong = mav_client(url, target_system=1 + FAILSAFE, signing_key=bytes(32 * [7]))
    deadline = time.monotonic() + 3
    while not wrong.conn.clients and time.monotonic() < deadline:  # hear the vehicle (its packets fail
        wrong.poll(0.05)  # this client's own signature check, so no message comes through)
    assert wrong.heartbeat is None
    before = srv.stats["unsigned_rejected"]
    assert wrong.command(M.MAV_CMD_REQUEST_MESSAGE, 148, timeout=0.7) is None
    assert srv.stats["unsigned_rejected"] > before
    wrong.close()

    signed = mav_client(url, target_system=1 + FAILSAFE, signing_key=KEY)
    wait_ready(signed, timeout=10)
    assert signed.command_result(M.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
    assert signed.last.get("AUTOPILOT_VERSION") or signed.wait("AUTOPILOT_VERSION", timeout=1)
    assert signed.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert signed.wait_armed(True).get_signed()
    assert signed.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ACCEPTED
    assert signed.mav.signing.goodsig_count > 0 and signed.mav.signing.badsig_count == 0


def test_signing_cli_passphrase(sitl_process, mav_client):
    sitl = sitl_process(FAILSAFE, "--signing-key", "correct horse battery staple")
    key = hashlib.sha256(b"correct horse battery staple").digest()  # as MAVProxy's "signing setup"
    unsigned = connect(mav_client, sitl, ready=False, heartbeat=False)
    assert unsigned.command(M.MAV_CMD_REQUEST_MESSAGE, 148, timeout=0.7) is None
    unsigned.close()
    signed = connect(mav_client, sitl, signing_key=key)
    assert signed.command_result(M.MAV_CMD_REQUEST_MESSAGE, 148) == ACCEPTED
    signed.close()
    assert sitl.stop() == 0
    assert "1 unsigned rejected" in sitl.stdout_tail, sitl.stdout_tail


# =================================================================================================
# The example script (instance 7)
# =================================================================================================


def test_example_script_pymavlink_offboard(sitl_process):
    # (speedup, COM_OF_LOSS_T: see test_offboard_flow); the script arms once, without waiting for
    # readiness: the SITL starts ready here
    sitl = sitl_process(SCRIPT, "--speedup", 3, "--param", "COM_OF_LOSS_T=2", "--ready-delay", 0)
    script = REPO_ROOT / "missions" / "examples" / "pymavlink_offboard.py"
    p = subprocess.run([sys.executable, str(script), "--url", f"udpin:127.0.0.1:{14540 + SCRIPT}",
                        "--timeout", "60"], capture_output=True, text=True, timeout=90, cwd=REPO_ROOT)
    assert p.returncode == 0, (p.stdout, p.stderr, sitl.stderr())
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["ok"] is True
    assert summary["system_id"] == 1 + SCRIPT
    assert summary["offboard_entered"] and summary["disarmed"]
    assert summary["final_error_m"] < 0.3
    assert 20 <= summary["setpoint_rate_hz"] <= 50
    assert sitl.alive


# =================================================================================================
# The local frame and the boot options (instance 8)
# =================================================================================================

LOCAL = 8


def test_home_in_the_local_frame_is_what_every_message_says(sitl_server, mav_client):
    """SitlConfig.home_local_ned_m (--home-local-ned): LOCAL_POSITION_NED / ODOMETRY read home's
    local position on the ground, HOME_POSITION says it, GLOBAL_POSITION_INT is at home with
    relative_alt 0, GPS_GLOBAL_ORIGIN is the local origin (home moved by minus that)."""
    from mavquad.frames import ned_from_geodetic

    srv = sitl_server(LOCAL, ready_delay_s=0.0, home_local_ned_m=(1.0, -2.0, 0.5))
    c = mav_client(f"udpin:127.0.0.1:{14540 + LOCAL}", target_system=1 + LOCAL)
    c.wait_heartbeat(timeout=5)
    home = c.wait("HOME_POSITION", timeout=3)
    assert (home.x, home.y, home.z) == (1.0, -2.0, 0.5)
    lpos = c.wait("LOCAL_POSITION_NED", timeout=1)
    assert (lpos.x, lpos.y, lpos.z) == pytest.approx((1.0, -2.0, 0.5), abs=1e-6)
    odo = c.wait("ODOMETRY", timeout=1)
    assert (odo.x, odo.y, odo.z, odo.frame_id, odo.child_frame_id) == pytest.approx((1.0, -2.0, 0.5, 1, 1), abs=1e-6)
    g = c.wait("GLOBAL_POSITION_INT", timeout=1)
    assert (g.lat, g.lon, g.alt, g.relative_alt) == (home.latitude, home.longitude, home.altitude, 0)
    assert c.command_result(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN) == ACCEPTED
    origin = c.last.get("GPS_GLOBAL_ORIGIN") or c.wait("GPS_GLOBAL_ORIGIN", timeout=1)
    n, e = ned_from_geodetic(home.latitude * 1e-7, home.longitude * 1e-7, origin.latitude * 1e-7,
                             origin.longitude * 1e-7)
    assert (n, e) == pytest.approx((1.0, -2.0), abs=0.02)  # home lies at (1, -2) from the origin
    assert origin.altitude == home.altitude + 500  # 0.5 m above home (z down)
    # take-off: MIS_TAKEOFF_ALT above home, whatever the frame
    takeoff(c, 2.5)
    m = c.wait("LOCAL_POSITION_NED", timeout=1)
    assert m.z == pytest.approx(0.5 - 2.5, abs=0.3)
    assert c.wait("GLOBAL_POSITION_INT", timeout=1).relative_alt == pytest.approx(2500, abs=300)
    assert srv.stats["unhandled"] == 0


def test_boot_options_are_checked():
    for args, why in ((["--ready-delay", "700"], "readiness delay must be in [0, 600] s"),
                      (["--home-local-ned", "0", "0", "2000"], "home in the local frame"),
                      (["--home-local-ned", "0", "0", "nan"], "must be finite")):
        p = subprocess.run([sys.executable, "-m", "sitl", "--instance", str(LOCAL), *args], capture_output=True,
                           text=True, timeout=60, cwd=REPO_ROOT)
        assert p.returncode == 2 and why in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
