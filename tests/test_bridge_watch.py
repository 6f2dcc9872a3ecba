"""The bridge watches the vehicle and the link (issues #13, #14), pinned in lockstep against the
embedded SITL and with scripted peers: a mode change the bridge did not make stops it at once
and nothing is sent after it; ODOMETRY is read per its frames; non-finite telemetry is dropped,
counted and named; a closed TCP link is an error at once; no NaN in an unused command parameter."""

from __future__ import annotations

import math
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as M

from mavquad.control.pid import PIDController
from mavquad.control.types import Reference
from mavquad.link import px4
from mavquad.link.connection import Connection, LinkLost
from mavquad.link.telemetry import VehicleTelemetry
from mavquad.offboard import Offboard, SafetyAbort, VehicleTakeover
from mavquad.vehicle import THESIS_QUADROTOR
from sitl.mavlink.main import SitlConfig, SitlServer
from sitl.vehicle import SitlVehicle


def embedded():
    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep"))
    return srv, Offboard(transport=srv.open_loopback(), lockstep=True)


def pid() -> PIDController:
    return PIDController(THESIS_QUADROTOR, thrust_max_N=THESIS_QUADROTOR.thrust_max_N)


def autopilot():
    from mavquad.control.autopilot import AutopilotController

    return AutopilotController(THESIS_QUADROTOR)


#: (controller, interface, its setpoint message): the thesis controllers' and the autopilot's own
INTERFACES = {"attitude": (pid, "SET_ATTITUDE_TARGET"), "position": (autopilot, "SET_POSITION_TARGET_LOCAL_NED")}


@pytest.mark.parametrize("interface", sorted(INTERFACES))
@pytest.mark.parametrize("mode", ["HOLD", "RTL", "LAND"])
def test_a_mode_change_by_someone_else_stops_the_bridge_and_nothing_is_sent_after(mode, interface):
    make, setpoint = INTERFACES[interface]
    srv, ob = embedded()
    sent = []
    with pytest.raises(VehicleTakeover) as e:
        with ob:
            ob.arm()
            ob.takeoff(2.5)
            ob.start(make(), interface)
            ob.run(Reference((1.0, 0.0, 0.0)), 2.0)
            # the pilot (another GCS) switches mode: the autopilot itself, as its command handler would
            main, sub = px4.MODES[mode]
            assert srv.vehicle.autopilot.command(srv.vehicle.t_s, M.MAV_CMD_DO_SET_MODE,
                                                 (1 | 128, main, sub, 0, 0, 0, 0)) == 0
            t_switch = ob.now_s()
            link_send = ob.link.send
            ob.link.send = lambda msg: (sent.append(msg.get_type()), link_send(msg))
            ob.run(Reference((1.0, 0.0, 0.0)), 10.0)
    assert f"vehicle left OFFBOARD: now {mode} (pilot or failsafe)" in str(e.value)
    # seen within one heartbeat period (1 Hz) of the vehicle; after that: nothing but heartbeats
    assert ob.now_s() - t_switch <= 1.0 + 0.02
    assert not [m for m in sent if m not in ("HEARTBEAT", setpoint)]
    assert sent.count(setpoint) <= 260  # the stream stopped at the heartbeat showing the mode
    assert ob.hand_back_result is None  # no hand-back: a pilot's choice is never overridden
    assert ob.taken_over is not None


def test_a_disarm_mid_flight_is_a_takeover_too():
    srv, ob = embedded()
    with pytest.raises(VehicleTakeover, match="vehicle disarmed"):
        with ob:
            ob.arm()
            ob.takeoff(2.5)
            ob.start(pid())
            ob.run(Reference((0.0, 0.0, 0.0)), 0.5)
            srv.vehicle.autopilot.command(srv.vehicle.t_s, M.MAV_CMD_COMPONENT_ARM_DISARM,
                                          (0, 21196, 0, 0, 0, 0, 0))  # forced disarm, as a kill switch
            ob.run(Reference((0.0, 0.0, 0.0)), 5.0)


def test_an_error_after_arming_hands_back_before_offboard_began():
    """A failure between arming and offboard (here the take-off never reaching its height) hands
    control back and confirms it: the vehicle is never left armed waiting for the bridge."""
    srv, ob = embedded()
    with pytest.raises(Exception):
        with ob:
            ob.arm()
            ob.takeoff(2.5, timeout_s=1.0)  # vehicle time: AUTO.TAKEOFF has not reached 2.5 m yet
    assert ob.hand_back_result is not None and ob.hand_back_result["confirmed"]
    assert ob.hand_back_result["mode"] in ("HOLD", "DISARM")
    assert srv.vehicle.autopilot.nav_state.value in ("AUTO.LOITER", "AUTO.LAND") or not srv.vehicle.autopilot.armed


def odometry(child: int, **kw):
    fields = dict(time_usec=1_000_000, frame_id=1, child_frame_id=child, x=1.0, y=2.0, z=-3.0,
                  q=[math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)],  # yaw 90°: body x = east
                  vx=1.0, vy=0.0, vz=0.0, rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0,
                  pose_covariance=[math.nan] * 21, velocity_covariance=[math.nan] * 21,
                  reset_counter=0, estimator_type=0, quality=0)
    fields.update(kw)
    mav = M.MAVLink(None, 1, 1)
    msg = M.MAVLink_odometry_message(**fields)
    return mav.decode(bytearray(msg.pack(mav)))


def test_odometry_velocity_is_read_in_its_child_frame():
    t = VehicleTelemetry(system_id=1)
    t.update(odometry(1), 0.0)  # PX4 v1.15: LOCAL_NED velocity
    assert t.velocity_ned == pytest.approx((1.0, 0.0, 0.0))
    t.update(odometry(12, time_usec=2_000_000), 0.0)  # BODY_FRD: rotated by the attitude (yaw 90°)
    assert t.velocity_ned == pytest.approx((0.0, 1.0, 0.0), abs=1e-6)


def test_odometry_in_another_frame_is_ignored_with_one_warning(caplog):
    t = VehicleTelemetry(system_id=1)
    for k in range(3):
        t.update(odometry(8, time_usec=1_000_000 + k), 0.0)
    assert t.position_ned is None
    assert sum("ignoring ODOMETRY" in r.message for r in caplog.records) == 1


@pytest.mark.parametrize("field,value", [("x", math.nan), ("vz", math.inf), ("yawspeed", math.nan), ("y", 1e9)])
def test_bad_odometry_is_dropped_counted_and_keeps_the_clock(field, value):
    t = VehicleTelemetry(system_id=1)
    t.update(odometry(1), 0.0)
    good = t.position_ned, t.velocity_ned
    t.update(odometry(1, time_usec=1_004_000, **{field: value}), 1.0)
    assert (t.position_ned, t.velocity_ned) == good
    assert t.dropped == {"ODOMETRY": 1}
    assert t.odometry_time_us == 1_004_000 and t.state_time_us == 1_000_000


def test_a_step_without_a_valid_state_aborts_with_non_finite_telemetry():
    srv, ob = embedded()
    real = srv.vehicle.estimate.__class__
    with pytest.raises(SafetyAbort, match="non-finite telemetry") as e:
        with ob:
            ob.arm()
            ob.takeoff(2.5)
            ob.start(pid())
            ob.run(Reference((0.0, 0.0, 0.0)), 0.5)
            decode = ob.link.telemetry.update

            def corrupt(msg, wall_s=0.0):  # every ODOMETRY from now on carries a NaN position
                if msg.get_type() == "ODOMETRY":
                    msg.x = math.nan
                decode(msg, wall_s)

            ob.link.telemetry.update = corrupt
            ob.run(Reference((0.0, 0.0, 0.0)), 5.0)
    assert "ODOMETRY" in str(e.value) and real is not None
    assert ob.hand_back_result["mode"] == "HOLD" and ob.hand_back_result["confirmed"]


class Capture:
    """A transport that keeps what the bridge sends and answers nothing."""

    def __init__(self) -> None:
        self.parser = M.MAVLink(None, 1, 1)
        self.sent = []

    def send(self, data: bytes) -> None:
        self.sent.extend(self.parser.parse_buffer(data) or ())

    def recv(self) -> bytes:
        return b""


def test_unused_command_parameters_are_zero_never_nan():
    cap = Capture()
    link = Connection(transport=cap)
    link.send_command(511, 31, 20000)
    link.send_command(400, 1)
    for msg in cap.sent:
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        assert all(math.isfinite(p) for p in params), params
    assert cap.sent[0].param3 == 0.0 and cap.sent[1].param2 == 0.0


def test_heartbeat_is_a_gcs_heartbeat():
    cap = Capture()
    Connection(transport=cap).heartbeat_if_due()
    assert cap.sent[0].type == M.MAV_TYPE_GCS and cap.sent[0].autopilot == M.MAV_AUTOPILOT_INVALID


def test_a_closed_tcp_link_is_an_error_at_once_not_a_spin():
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]

    def vehicle():
        peer, _ = server.accept()
        mav = M.MAVLink(None, 1, 1)
        peer.sendall(mav.heartbeat_encode(2, 12, 1, 0, 3).pack(mav))
        time.sleep(0.3)
        peer.close()  # the autopilot dies

    threading.Thread(target=vehicle, daemon=True).start()
    link = Connection(f"tcp:127.0.0.1:{port}")
    cpu0, wall0 = time.process_time(), time.monotonic()
    try:
        with pytest.raises(LinkLost, match="closed"):
            link.wait_for(lambda: False, 10.0, "nothing")
    finally:
        link.close()
        server.close()
    assert time.monotonic() - wall0 < 1.5
    assert time.process_time() - cpu0 < 0.5


def test_no_heartbeat_for_3_s_is_a_lost_link():
    class Silent(Capture):
        def __init__(self):
            super().__init__()
            self.mav = M.MAVLink(None, 1, 1)
            self.out = self.mav.heartbeat_encode(2, 12, 1, 0, 3).pack(self.mav)

        def recv(self):
            data, self.out = self.out, b""
            return data

    clock = [0.0]
    link = Connection(transport=Silent(), clock=lambda: clock[0])
    link.poll(0.0)
    assert link.telemetry.heartbeats == 1
    clock[0] = 3.5
    with pytest.raises(LinkLost, match="no HEARTBEAT from the vehicle for 3.5 s"):
        link.poll(0.0)
