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
from sitl.server import SitlConfig, SitlServer
from sitl.sim import SitlVehicle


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
        ob.start(pid(), interface="attitude")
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
    with embedded() as ob:
        with pytest.raises(ValueError, match="does not support interface 'rates'"):
            ob.start(pid(), interface="rates")
