"""mavquad.link: telemetry -> State, setpoint encoding, PX4 handshakes — and the PID flying
the SITL through MAVLink end to end (attitude interface)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as M

from mavquad.control.pid import PIDController
from mavquad.control.types import AttitudeTarget, Reference
from mavquad.frames import euler_from_quaternion, quaternion_from_euler
from mavquad.link import px4
from mavquad.link.connection import Connection, LinkError
from mavquad.link.setpoints import ATTITUDE_MASK, RATES_MASK, SetpointError, attitude_setpoint
from mavquad.link.telemetry import VehicleTelemetry
from mavquad.vehicle import THESIS_QUADROTOR

REPO = Path(__file__).resolve().parents[1]
INSTANCE = 12
HOVER_N = THESIS_QUADROTOR.weight_N


def test_setpoint_encoding_frames_thrust_and_masks():
    # Level, facing east in the thesis frame (psi = 0) is yaw +90 deg in NED.
    f = attitude_setpoint(AttitudeTarget(HOVER_N, (1.0, 0.0, 0.0, 0.0)), HOVER_N, 0.5)
    assert f.type_mask == ATTITUDE_MASK and abs(f.thrust - 0.5) < 1e-12
    roll, pitch, yaw = euler_from_quaternion(*f.q)
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12 and abs(math.degrees(yaw) - 90.0) < 1e-9
    # Thesis roll phi about x_B (forward) is MAVLink roll; thesis pitch theta is -pitch (FLU y is left).
    f = attitude_setpoint(AttitudeTarget(HOVER_N, quaternion_from_euler(0.1, 0.2, 0.0)), HOVER_N, 0.5)
    roll, pitch, _ = euler_from_quaternion(*f.q)
    assert abs(roll - 0.1) < 1e-9 and abs(pitch + 0.2) < 1e-9
    assert attitude_setpoint(AttitudeTarget(3 * HOVER_N, (1, 0, 0, 0)), HOVER_N, 0.5).thrust == 1.0  # clipped
    assert attitude_setpoint(AttitudeTarget(-1.0, (1, 0, 0, 0)), HOVER_N, 0.5).thrust == 0.0
    r = attitude_setpoint(AttitudeTarget(HOVER_N, (1, 0, 0, 0), (0.1, 0.2, 0.3)), HOVER_N, 0.5, "rates")
    assert r.type_mask == RATES_MASK and r.body_rates_frd == (0.1, -0.2, -0.3) and r.q == (0, 0, 0, 0)
    for bad in (AttitudeTarget(math.nan, (1, 0, 0, 0)), AttitudeTarget(HOVER_N, (0, 0, 0, 0)),
                AttitudeTarget(HOVER_N, (math.nan, 0, 0, 0)), AttitudeTarget(HOVER_N, (1, 0, 0, 0), (math.inf, 0, 0))):
        with pytest.raises(SetpointError):
            attitude_setpoint(bad, HOVER_N, 0.5)


def test_telemetry_decodes_odometry_and_imu_into_thesis_state():
    enc = M.MAVLink(None, 1, 1)

    def packed(msg):  # as received: the header (source system, component) is set by packing
        msg.pack(enc)
        return msg

    t = VehicleTelemetry()
    t.update(packed(enc.heartbeat_encode(2, 12, 29, 0x03040000, 3, 3)))
    q_ned = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))  # yaw 90 deg: facing east
    cov = [math.nan] + [0.0] * 20
    # 2 m north, 1 m east, 3 m up; 1 m/s forward (east) in the body frame.
    t.update(packed(enc.odometry_encode(5_000_000, 1, 12, 2.0, 1.0, -3.0, list(q_ned), 1.0, 0.0, 0.0, 0.1, 0.2, 0.3,
                                        cov, cov, 0, 0, 100)))
    t.update(packed(enc.highres_imu_encode(0, 0.0, 0.0, -9.80665, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)))
    s = t.state(5.0)
    assert all(abs(a - b) < 1e-6 for a, b in zip(s.position_m, (1.0, 2.0, 3.0)))
    assert all(abs(a - b) < 1e-6 for a, b in zip(s.velocity_m_s, (1.0, 0.0, 0.0)))
    assert all(abs(a - b) < 1e-6 for a, b in zip(s.euler_rad, (0.0, 0.0, 0.0)))  # thesis psi = 0 faces east
    assert all(abs(a - b) < 1e-6 for a, b in zip(s.body_rates_rad_s, (0.1, -0.2, -0.3)))
    assert all(abs(a) < 1e-6 for a in s.acceleration_m_s2)  # at rest: specific force cancels gravity
    assert t.system_id == 1 and not t.armed
    # asked again at another time (the stop condition's, after the step's): the same State but the
    # time, as a telemetry that never computed one gives it; a new ODOMETRY is computed afresh
    import copy

    fresh = copy.copy(t)
    fresh._state_cache = None
    later, origin = t.state(5.004, (0.5, 0.0, 0.0)), (0.5, 0.0, 0.0)
    assert t.state(5.008, origin) == fresh.state(5.008, origin) and type(t.state(5.008, origin)) is type(s)
    assert later.t_s == 5.004 and later[1:] == fresh.state(5.004, origin)[1:]
    t.update(packed(enc.odometry_encode(5_004_000, 1, 12, 4.0, 1.0, -3.0, list(q_ned), 1.0, 0.0, 0.0, 0.1, 0.2, 0.3,
                                        cov, cov, 0, 0, 100)))
    assert t.state(5.008, origin).position_m[1] == pytest.approx(4.0)


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    log = open(tmp_path_factory.mktemp("sitl") / "sitl.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "--instance", str(INSTANCE), "--no-gcs"],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env={**os.environ})
    yield proc
    proc.terminate()
    proc.wait(10)
    log.close()


@pytest.mark.wallclock  # a hand-written 50 Hz client on the wall clock, as a user's own loop
def test_pid_flies_the_sitl_over_mavlink(sitl):
    link = Connection(f"udpin:127.0.0.1:{14540 + INSTANCE}")
    try:
        t = link.wait_vehicle(timeout_s=20)
        assert t.autopilot == 12 and t.system_id == 1 + INSTANCE
        link.wait_for(lambda: t.has_state and t.home is not None, 5, "state and home")
        assert link.command(31999) == M.MAV_RESULT_UNSUPPORTED
        # as a real PX4: arming only once ready (HEARTBEAT system_status STANDBY, after the SITL's 5 s)
        link.wait_for(lambda: t.system_status == M.MAV_STATE_STANDBY, 15, "readiness (STANDBY)")
        px4.arm(link)
        px4.takeoff(link, 2.5)
        with pytest.raises(LinkError, match="TEMPORARILY_REJECTED"):
            px4.set_mode(link, "OFFBOARD")  # armed, no setpoints yet (disarmed PX4 would accept it)

        start = t.state(0.0)
        origin = start.position_m
        pid = PIDController(THESIS_QUADROTOR, thrust_max_N=THESIS_QUADROTOR.thrust_max_N)
        goal = Reference((1.0, 1.0, 1.0))
        t0 = time.monotonic()
        pid.reset(t.state(0.0, origin), 0.0)
        switched = False
        worst_gap = 0.0
        last = time.monotonic()
        while time.monotonic() - t0 < 12.0:
            link.poll(0.0)
            now = time.monotonic()
            worst_gap = max(worst_gap, now - last)
            last = now
            state = t.state(now - t0, origin)
            target = pid.position_loop(now - t0, state, goal)
            f = attitude_setpoint(target, THESIS_QUADROTOR.weight_N, 0.5)
            link.send(link.mav.set_attitude_target_encode(int((now - t0) * 1000), t.system_id, 1, f.type_mask,
                                                          list(f.q), *f.body_rates_frd, f.thrust))
            if not switched:
                # the switch is asked for and the stream goes on: PX4's heartbeat shows the mode up to
                # 1 s later, and a client that stops streaming to wait for it trips COM_OF_LOSS_T
                link.send_command(px4.MAV_CMD_DO_SET_MODE, *px4.set_mode_params(link, "OFFBOARD"))
                switched = True
            link.poll(0.02)  # ~50 Hz
        final = t.state(0.0, origin)
        err = math.dist(final.position_m, goal.position_m)
        print(f"PID over MAVLink: {err:.3f} m from the goal after 12 s; longest loop gap {worst_gap * 1e3:.0f} ms")
        assert px4.current_mode(link) == "OFFBOARD"
        assert err < 0.15, f"PID over MAVLink ended {err:.3f} m from (1, 1, 1) relative to the offboard start"
        px4.set_mode(link, "HOLD")
        px4.land(link, timeout_s=30)
        assert not t.armed
    finally:
        link.close()


def test_angular_acceleration_is_estimated_from_successive_body_rates():
    enc = M.MAVLink(None, 1, 1)
    t = VehicleTelemetry()
    hb = enc.heartbeat_encode(2, 12, 29, 0, 3, 3)
    hb.pack(enc)
    t.update(hb)
    cov = [math.nan] + [0.0] * 20
    assert "angular_acceleration" not in t.available()
    for k in range(250):  # 1 s at 250 Hz of p = 2 t (FRD): angular acceleration 2 rad/s^2 about x
        time_us = k * 4000
        m = enc.odometry_encode(time_us, 1, 12, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 2.0 * time_us * 1e-6, 0, -1.0,
                                cov, cov, 0, 0, 100)
        m.pack(enc)
        t.update(m)
    s = t.state(1.0)
    assert abs(s.angular_acceleration_rad_s2[0] - 2.0) < 1e-3  # FLU x = FRD x
    assert abs(s.angular_acceleration_rad_s2[1]) < 1e-9 and abs(s.angular_acceleration_rad_s2[2]) < 1e-9
    assert "angular_acceleration" in t.available() and "acceleration" not in t.available()


def test_packet_transport_decodes_each_item_and_resynchronises_on_anything_else():
    """A transport giving one packet per item (the embedded SITL's loopback) is decoded packet by
    packet; an item that is not exactly one valid packet (garbage, two packets, a bad CRC) goes
    through pymavlink's resynchronising parser: nothing valid is lost, nothing crashes."""
    from pymavlink.dialects.v20 import common as M

    from mavquad.link.connection import Connection

    vehicle = M.MAVLink(None, 1, 1)

    def packet(msg):
        return bytes(msg.pack(vehicle))

    hb = packet(vehicle.heartbeat_encode(2, 12, 0, 0, 3))
    att = packet(vehicle.attitude_quaternion_encode(10, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0, 0, 0, 0]))
    bad_crc = bytearray(att)
    bad_crc[-1] ^= 0xFF

    class Packets:
        def __init__(self, items):
            self.items = items

        def send(self, data):
            pass

        def recv_packets(self):
            out, self.items = self.items, []
            return out

    items = [hb, b"\x00garbage" + att, hb + att, bytes(bad_crc), att]
    link = Connection(transport=Packets(items))
    got = [m.get_type() for m in link.poll(0.0)]
    assert got.count("HEARTBEAT") == 2 and got.count("ATTITUDE_QUATERNION") == 3
    assert link.telemetry.heartbeats == 2 and link.telemetry.q_ned_frd == (1.0, 0.0, 0.0, 0.0)


def _frames_for_parse_tests():
    vehicle = M.MAVLink(None, 1, 1)
    odo = bytes(vehicle.odometry_encode(1_000_000, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_NED, 1.0, 2.0, -3.0,
                                        [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.01, 0.02, 0.03, [0.0] * 21, [0.0] * 21,
                                        0, 0, 0).pack(vehicle))
    att = bytes(vehicle.attitude_encode(1000, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(vehicle))  # left unread
    return vehicle, odo, att


def test_one_whole_frame_is_decoded_directly_with_the_parsers_counters():
    """A read that is exactly one unsigned MAVLink 2 frame skips parse_buffer's byte-wise search:
    the same message (fields, header, frame) and the counters parse_char keeps, as a fresh parser
    gives them."""
    from mavquad.link.unread import SelectiveMAVLink

    _, odo, att = _frames_for_parse_tests()
    link = Connection(transport=_NoLink())
    ref = SelectiveMAVLink(None)
    ref.robust_parsing = True
    calls = []
    link.mav.parse_buffer = lambda data: calls.append(data) or SelectiveMAVLink.parse_buffer(link.mav, data)
    for frame in (odo, att, odo):
        (got,) = link._parse(frame)
        (want,) = ref.parse_buffer(frame)
        assert type(got) is type(want) and got.get_header().__dict__ == want.get_header().__dict__
        assert bytes(got.get_msgbuf()) == bytes(want.get_msgbuf()) == frame and got.to_dict() == want.to_dict()
    assert calls == []  # never the parser
    for counter in ("total_packets_received", "total_bytes_received", "total_receive_errors"):
        assert getattr(link.mav, counter) == getattr(ref, counter), counter
    assert link.mav.total_packets_received == 3


def test_anything_but_one_whole_unsigned_frame_goes_through_the_parser():
    """Two frames in one read, a bad CRC, a frame in two parts (and the read after a partial one),
    garbage, a MAVLink 1 frame, a signed frame: pymavlink's parser, with what it reports."""
    from mavquad.link.unread import SelectiveMAVLink

    vehicle, odo, att = _frames_for_parse_tests()
    bad_crc = bytearray(odo)
    bad_crc[-1] ^= 0xFF
    v1 = M.MAVLink(None, 1, 1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    hb_v1 = bytes(v1.heartbeat_encode(2, 12, 0, 0, 3).pack(v1, force_mavlink1=True))
    reads = [odo + att, bytes(bad_crc), odo[:20], odo[20:], odo[:5], b"\x00junk" + att, hb_v1]
    link = Connection(transport=_NoLink())
    ref = SelectiveMAVLink(None)
    ref.robust_parsing = True
    parsed = []
    real = link.mav.parse_buffer
    link.mav.parse_buffer = lambda data: parsed.append(bytes(data)) or real(data)
    for data in reads:
        got = [m.get_type() for m in link._parse(data)]
        assert got == [m.get_type() for m in ref.parse_buffer(data) or ()], data
    assert parsed == reads  # every one through the parser
    assert link.mav.total_receive_errors == ref.total_receive_errors > 0

    key = bytes(range(32))
    keyed = Connection(transport=_NoLink(), signing_key=key)
    vehicle.signing.secret_key, vehicle.signing.sign_outgoing = key, True
    vehicle.signing.timestamp = keyed.mav.signing.timestamp  # a stream of now, not of 2015
    signed = bytes(vehicle.attitude_encode(2000, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(vehicle))
    parsed.clear()
    real = keyed.mav.parse_buffer
    keyed.mav.parse_buffer = lambda data: parsed.append(bytes(data)) or real(data)
    (m,) = keyed._parse(signed)
    assert m.get_type() == "ATTITUDE" and m.get_signed() and parsed == [signed]
    assert keyed.mav.signing.goodsig_count == 1 and keyed.mav.signing.badsig_count == 0  # checked once
    (unsigned,) = keyed._parse(att)  # a key on the link: even an unsigned frame goes to the parser
    assert unsigned.get_type() == "BAD_DATA" and parsed[-1] == att


def test_a_udp_link_decodes_each_datagram():
    """The URL path (pymavlink's mavudp) feeds each datagram to the same parse: one frame each."""
    import socket

    from faultproxy import free_udp_port

    _, odo, att = _frames_for_parse_tests()
    port = free_udp_port()
    link = Connection(f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=None)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for frame in (odo, att, odo + att):
                s.sendto(frame, ("127.0.0.1", port))
            got, deadline = [], time.monotonic() + 2.0
            while len(got) < 4 and time.monotonic() < deadline:
                got += [m.get_type() for m in link.poll(0.05)]
        assert got == ["ODOMETRY", "ATTITUDE", "ODOMETRY", "ATTITUDE"]
        assert link.mav.total_packets_received == 4 and link.telemetry.position_ned == (1.0, 2.0, -3.0)
    finally:
        link.close()


class _NoLink:
    """A byte transport with nothing to say (the tests above feed ``Connection._parse`` themselves)."""

    def send(self, data):
        pass

    def recv(self):
        return b""
