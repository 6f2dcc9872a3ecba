"""The offboard API: the PID flying the embedded SITL in lockstep over the loopback MAVLink
link, and control handed back to the autopilot on an exception or a geofence breach."""

from __future__ import annotations

import math
import time

import pytest

from mavquad.control.pid import PIDController
from mavquad.link import px4
from mavquad.offboard import Offboard, Safety, SafetyAbort
from mavquad.vehicle import THESIS_QUADROTOR
from sitl.mavlink.main import SitlConfig, SitlServer
from sitl.vehicle import SitlVehicle


def embedded(**kw) -> Offboard:
    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep"))
    return Offboard(transport=srv.open_loopback(), lockstep=True, **kw)


def pid() -> PIDController:
    return PIDController(THESIS_QUADROTOR, thrust_max_N=THESIS_QUADROTOR.thrust_max_N)


def test_pid_mission_in_lockstep_over_loopback():
    wall0 = time.monotonic()
    with embedded() as ob:
        ob.arm()
        ob.takeoff(2.5)
        ob.start(pid(), interface="attitude")  # returns at PX4's ACK: the 1 Hz heartbeat follows
        ob.run(ob._hold_ref, 1.1)
        assert px4.current_mode(ob.link) == "OFFBOARD"
        t_start = ob.now_s()
        state = ob.fly_to((1.0, 1.0, 1.0), hold_s=10.0, acceptance_radius_m=0.1)  # PID settles in ~9 s
        flown = ob.now_s() - t_start
        assert math.dist(state.position_m, (1.0, 1.0, 1.0)) < 0.05
        ob.land()
        assert not ob.telemetry.armed
    wall = time.monotonic() - wall0
    assert flown > 3.0  # vehicle time, not wall time
    print(f"lockstep mission: {flown:.1f} s of offboard flight, whole run {wall:.1f} s wall")


def test_exception_hands_control_back_to_hold():
    with pytest.raises(ZeroDivisionError):
        with embedded() as ob:
            ob.arm()
            ob.takeoff(2.5)
            ob.start(pid())
            ob.run(ob._hold_ref, 0.2)
            1 / 0
    assert px4.current_mode(ob.link) == "HOLD"


def test_geofence_breach_aborts_to_land():
    with embedded(safety=Safety(geofence_m=2.0, on_abort="land")) as ob:
        ob.arm()
        ob.takeoff(2.5)
        ob.start(pid())
        with pytest.raises(SafetyAbort, match="geofence"):
            ob.fly_to((5.0, 0.0, 0.0), timeout_s=20.0)
        ob.hand_back("geofence")
        assert px4.current_mode(ob.link) == "LAND"


def test_unsupported_interface_is_a_clear_error():
    class DirectOnly:
        name = "direct-only"
        interfaces = ("direct",)

    with embedded() as ob:
        with pytest.raises(ValueError, match="does not support interface 'rates'"):
            ob.start(DirectOnly(), interface="rates")
        with pytest.raises(ValueError, match="in-process only"):
            ob.start(pid(), interface="direct")


def test_arming_denied_names_what_the_autopilot_said():
    from mavquad.link.connection import LinkError

    # the SITL, as PX4, refuses to arm until its estimator is ready (5 s after boot): waited for
    # at most 1 s here, the refusal names PX4's own words
    with embedded(ready_timeout_s=1.0) as ob:
        with pytest.raises(LinkError, match="arming refused: TEMPORARILY_REJECTED.*Arming denied"):
            ob.arm()
    # a disarmed vehicle left in a mode PX4 will not arm in (Land; OFFBOARD after a landing) is
    # switched to Hold first, then armed
    with embedded() as ob:
        ob._run_lockstep(px4.set_mode, "LAND")
        ob.arm()
        assert ob.telemetry.armed and px4.current_mode(ob.link) == "HOLD"


def test_arming_waits_for_the_autopilots_prearm_check_and_asks_once(caplog):
    """The SITL, as PX4, clears SYS_STATUS's PREARM_CHECK health bit until it would arm (MAVSDK's
    is_armable; PX4 v1.15.2 sets it in health alone): the bridge waits for it, then asks once,
    with no refusal to warn about."""
    import logging

    with embedded() as ob:
        assert ob.telemetry.prearm_ok is False  # just booted
        with caplog.at_level(logging.INFO, logger="mavquad.offboard"):
            ob.arm()
        assert ob.telemetry.armed and ob.telemetry.prearm_ok
    said = [r.getMessage() for r in caplog.records]
    assert any("waiting up to" in m and "pre-arm checks" in m for m in said), said
    assert not any("refuses to arm" in m for m in said), said


def test_no_heartbeat_is_a_clear_timeout(capsys, tmp_path):
    from mavquad.cli import main

    rc = main(["fly", "missions/thesis/pid_waypoint.toml", "--connect", "udpin:127.0.0.1:14598",
               "--connect-timeout", "1", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1 and "timed out after 1 s waiting for a vehicle HEARTBEAT on udpin:127.0.0.1:14598" in err, err
    assert "Traceback" not in err


@pytest.mark.wallclock  # the watchdog counts wall-clock silence
def test_link_lost_mid_flight_trips_the_watchdog(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    log = open(tmp_path / "sitl.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "--instance", "14", "--no-gcs"], cwd=repo, stdout=log,
                            stderr=subprocess.STDOUT)
    try:
        with Offboard("udpin:127.0.0.1:14554", rate_hz=100) as ob:
            ob.arm()
            ob.takeoff(2.5)
            ob.start(pid())
            ob.run(ob._hold_ref, 0.5)
            proc.kill()  # the link goes silent
            t0 = time.monotonic()
            with pytest.raises(SafetyAbort, match="no telemetry for more than 0.5 s"):
                ob.run(ob._hold_ref, 10.0)
            assert time.monotonic() - t0 < 1.5
            ob.active = False  # nobody to hand control back to
    finally:
        proc.kill()
        proc.wait(10)
        log.close()


def test_servo_output_rate_is_asked_for_and_gives_motor_forces_every_step():
    count = []
    with embedded(servo_output_hz=250.0) as ob:
        ob.arm()
        ob.link.poll(0.0)
        seen_before = ob.telemetry.servo_raw_us
        poll = ob.link.poll

        def counting_poll(timeout_s=0.0):
            msgs = poll(timeout_s)
            count.extend(m for m in msgs if m.get_type() == "SERVO_OUTPUT_RAW")
            return msgs

        ob.link.poll = counting_poll
        for _ in range(50):  # 0.2 s of vehicle time
            ob._step_idle()
    assert seen_before is not None
    assert len(count) >= 45  # 250 Hz, not PX4's default 10 Hz
    # armed on the ground: PX4's idle (TakeoffHandling) is a PWM within the armed range
    assert all(1000 <= pwm <= 2000 for pwm in ob.telemetry.servo_raw_us)
    forces = ob.telemetry.motor_forces_N(THESIS_QUADROTOR)
    assert all(0.0 <= f < THESIS_QUADROTOR.motor_force_max_N for f in forces)
    with pytest.raises(ValueError, match="servo_output_hz"):
        embedded(servo_output_hz=0.0)


def test_loss_of_control_aborts_and_hands_back():
    """A controller that rolls the vehicle over (measured tilt beyond max_attitude_deg) is stopped,
    as PX4's failure detector would: control back to Hold, not a crash flown to the end."""
    from mavquad.control.types import Wrench

    class RollOver(PIDController):
        def attitude_loop(self, t, state, target):
            return Wrench(target.thrust_N, (0.2, 0.0, 0.0))  # a steady roll torque: it rolls over

    with embedded(safety=Safety(max_tilt_deg=35.0, max_attitude_deg=50.0)) as ob:
        ob.arm()
        ob.takeoff(2.5)
        ob.start(RollOver(THESIS_QUADROTOR, thrust_max_N=THESIS_QUADROTOR.thrust_max_N), interface="rates")
        with pytest.raises(SafetyAbort, match="loss of control: the vehicle is tilted"):
            ob.run(ob._hold_ref, 5.0)
        ob.hand_back("loss of control")
        assert px4.current_mode(ob.link) == "HOLD"
    with pytest.raises(ValueError, match="max_attitude_deg"):
        Safety(max_attitude_deg=0.0)


def test_setpoint_tilt_limit_is_the_euler_rule_with_a_shortcut_far_inside():
    # _limit skips the Euler angles when cos(tilt) is clearly above cos(limit); the result must be
    # the Euler rule's (scale roll and pitch by limit / tilt) for any attitude, boundary included
    import random

    from mavquad.control.types import AttitudeTarget
    from mavquad.frames import euler_from_quaternion, quaternion_from_euler

    class _NoLink:
        def send(self, data):
            pass

        def recv(self):
            return b""

    def euler_rule(q, limit_deg):
        phi, theta, psi = euler_from_quaternion(*q)
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta)))))
        if tilt > limit_deg:
            k = limit_deg / tilt
            return quaternion_from_euler(phi * k, theta * k, psi)
        return q

    ob = Offboard(transport=_NoLink(), safety=Safety(max_tilt_deg=35.0, max_thrust_norm=0.9),
                  hover_thrust_norm=0.5)
    thrust_max = 0.9 * THESIS_QUADROTOR.weight_N / 0.5
    small = AttitudeTarget(THESIS_QUADROTOR.weight_N, quaternion_from_euler(0.1, -0.2, 1.0))
    assert ob._limit(small) is small  # far inside, thrust within: the same object
    rng = random.Random(4)
    cases = [(50.0, 0.0), (0.0, -40.0), (30.0, 30.0), (35.0, 0.0), (34.9999999, 0.0), (35.0000001, 0.0)]
    cases += [(rng.uniform(-60, 60), rng.uniform(-60, 60)) for _ in range(300)]
    for roll_deg, pitch_deg in cases:
        q = quaternion_from_euler(math.radians(roll_deg), math.radians(pitch_deg), 0.7)
        out = ob._limit(AttitudeTarget(2 * thrust_max, q))
        assert out.attitude_q == euler_rule(q, 35.0), (roll_deg, pitch_deg)
        assert out.thrust_N == thrust_max
    phi, theta, _ = euler_from_quaternion(*ob._limit(AttitudeTarget(1.0, quaternion_from_euler(0.9, 0.0, 0.0))).attitude_q)
    assert math.degrees(phi) == pytest.approx(35.0) and theta == pytest.approx(0.0)


def test_px4_takeoff_ended_short_of_the_height_stands_with_a_warning(caplog):
    """Soon after a boot real PX4's altitude estimate wanders: the AMSL take-off target it reached
    can read 0.9 m short of the height above home. Once PX4 itself ended the take-off (Hold) and
    the vehicle holds still, the bridge goes on from there and says so (it timed out before)."""
    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep"))
    with Offboard(transport=srv.open_loopback(), lockstep=True) as ob:
        ob.arm()
        tick, moved = ob._tick, []

        def tick_moving_home():
            if not moved and px4.current_mode(ob.link) == "TAKEOFF":
                hx, hy, hz = srv.vehicle.home_local_ned  # home (as the vehicle reports it) 0.9 m higher
                srv.vehicle.home_local_ned = (hx, hy, hz - 0.9)
                ob.telemetry.home_local_ned = srv.vehicle.home_local_ned
                moved.append(ob.now_s())
            tick()

        ob._tick = tick_moving_home
        with caplog.at_level("WARNING", logger="mavquad.offboard"):
            ob.takeoff(2.5, timeout_s=30.0)
        ob._tick = tick
        assert moved
        h = ob.telemetry.height_above_home_m()
        assert 1.4 < h < 2.0, h
        assert px4.current_mode(ob.link) == "HOLD"
        assert "ended its take-off at" in caplog.text
        ob.land()
        assert not ob.telemetry.armed


def test_takeoff_timeout_says_where_the_vehicle_is():
    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep"))
    with Offboard(transport=srv.open_loopback(), lockstep=True) as ob:
        ob.arm()
        with pytest.raises(Exception, match=r"waiting for the takeoff to 2\.5 m above home \(now -?\d+\.\d\d m above home, mode "):
            ob.takeoff(2.5, timeout_s=0.5)
