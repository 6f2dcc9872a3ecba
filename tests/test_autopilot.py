"""The PX4-like vehicle logic, without sockets: modes, arming, offboard rules, failsafe,
setpoint semantics, auto modes, land detection — on the simulated vehicle (sitl.vehicle).

The vehicles here skip the readiness delay (``ready_delay_s=0``, tested on its own below) but
keep the default local frame, whose origin lies above home (as PX4's): heights are taken
relative to home (:func:`up`), positions through :func:`local`."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as M

from mavquad.frames import quaternion_from_euler, euler_from_quaternion
from sitl.px4 import commander as ap
from sitl.px4.parameters import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32, decode, default_store, encode
from sitl.vehicle import SitlVehicle

NAN = math.nan
NO_PARAMS = (NAN,) * 7


def cmd(v: SitlVehicle, command: int, *p: float) -> int:
    params = tuple(p) + (NAN,) * (7 - len(p))
    return v.autopilot.command(v.t_s, command, params)


def run(v: SitlVehicle, seconds: float, setpoint=None, rate_hz: float = 50.0) -> None:
    """Advance ``seconds``; with ``setpoint`` (a callable of the autopilot and t) stream it."""
    if setpoint is None:
        v.advance_to(v.t_s + seconds)
        return
    end = v.t_s + seconds
    while v.t_s < end - 1e-9:
        setpoint(v.autopilot, v.t_s)
        v.advance_to(min(end, v.t_s + 1.0 / rate_hz))


def level_attitude(a, t, thrust=0.5, roll_deg=0.0, yaw_deg=0.0):
    q = quaternion_from_euler(math.radians(roll_deg), 0.0, math.radians(yaw_deg))
    assert a.set_attitude_target(t, 7, q, (0.0, 0.0, 0.0), thrust) is None


def up(v: SitlVehicle) -> float:
    """Height above home [m] (the local origin is not the ground)."""
    return v.home_local_ned[2] - v.estimate.position_ned[2]


def local(v: SitlVehicle, north: float, east: float, up_m: float) -> tuple:
    """The local NED position ``north``, ``east`` of home and ``up_m`` above it."""
    hx, hy, hz = v.home_local_ned
    return (hx + north, hy + east, hz - up_m)


def ready_vehicle(**kw) -> SitlVehicle:
    return SitlVehicle(ready_delay_s=0.0, **kw)


@pytest.fixture
def vehicle():
    v = ready_vehicle()
    v.advance_to(0.5)
    return v


def airborne(v: SitlVehicle) -> SitlVehicle:
    assert cmd(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.ACCEPTED
    assert cmd(v, M.MAV_CMD_NAV_TAKEOFF) == ap.ACCEPTED
    run(v, 6.0)
    assert v.autopilot.nav_state is ap.NavState.AUTO_LOITER
    return v


def test_boot_state_is_px4_hold_disarmed(vehicle):
    a = vehicle.autopilot
    assert not a.armed and a.landed
    assert a.nav_state is ap.NavState.AUTO_LOITER
    assert a.custom_mode == 0x03040000  # AUTO.LOITER, px4_custom_mode.h
    assert a.base_mode == 29  # CUSTOM | STABILIZE | GUIDED | AUTO, as PX4's HEARTBEAT in auto modes
    assert a.system_status == M.MAV_STATE_STANDBY
    assert a.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert a.sensors_health(vehicle.t_s) & ap.PREARM_CHECK


@pytest.mark.parametrize("state, word", [
    (ap.NavState.POSCTL, 0x00030000), (ap.NavState.OFFBOARD, 0x00060000),
    (ap.NavState.AUTO_TAKEOFF, 0x02040000), (ap.NavState.AUTO_LOITER, 0x03040000),
    (ap.NavState.AUTO_RTL, 0x05040000), (ap.NavState.AUTO_LAND, 0x06040000)])
def test_custom_mode_words_match_px4_table(state, word):
    assert ap.custom_mode_word(*ap.CUSTOM_MODE[state]) == word


def test_takeoff_reaches_mis_takeoff_alt_then_holds(vehicle):
    airborne(vehicle)
    assert abs(up(vehicle) - 2.5) < 0.1
    assert vehicle.autopilot.landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert vehicle.autopilot.base_mode == 29 | 128
    assert vehicle.autopilot.system_status == M.MAV_STATE_ACTIVE


def test_takeoff_altitude_follows_the_parameter(vehicle):
    assert vehicle.params.set("MIS_TAKEOFF_ALT", 4.0) is None
    airborne(vehicle)
    run(vehicle, 2.0)
    assert abs(up(vehicle) - 4.0) < 0.1


def test_takeoff_param7_is_amsl(vehicle):
    cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    cmd(vehicle, M.MAV_CMD_NAV_TAKEOFF, NAN, NAN, NAN, NAN, NAN, NAN, vehicle.home[2] + 3.5)
    run(vehicle, 7.0)
    assert abs(up(vehicle) - 3.5) < 0.1


def test_offboard_without_setpoints_accepted_disarmed_refused_armed(vehicle):
    """PX4 v1.15.2 (measured): any mode change is allowed while disarmed, OFFBOARD without setpoints
    too (the vehicle then stays in OFFBOARD, not armable, no failsafe); armed, it is refused."""
    a = vehicle.autopilot
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == ap.ACCEPTED
    run(vehicle, 2.0)
    assert a.nav_state is ap.NavState.OFFBOARD and not a.failsafe
    assert a.system_status == M.MAV_STATE_UNINIT  # cannot arm here
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.TEMPORARILY_REJECTED
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 4, 3) == ap.ACCEPTED
    assert a.system_status == M.MAV_STATE_STANDBY
    airborne(vehicle)
    a.statustexts.clear()
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0) == ap.TEMPORARILY_REJECTED
    assert (M.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available\t") in a.statustexts
    level_attitude(a, vehicle.t_s)
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0) == ap.ACCEPTED  # one setpoint is proof of life
    assert a.nav_state is ap.NavState.OFFBOARD


def test_arming_refused_until_ready_with_px4s_reasons():
    """Before the readiness delay (vehicle time): TEMPORARILY_REJECTED, PX4's denial every time, its
    failing check once per change; HEARTBEAT system_status UNINIT, SYS_STATUS without PREARM_CHECK."""
    v = SitlVehicle(ready_delay_s=3.0)
    a = v.autopilot
    v.advance_to(0.5)
    assert a.system_status == M.MAV_STATE_UNINIT and not a.sensors_health(v.t_s) & ap.PREARM_CHECK
    assert cmd(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.TEMPORARILY_REJECTED
    assert cmd(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.TEMPORARILY_REJECTED
    denied = (M.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first\t")
    early = (M.MAV_SEVERITY_CRITICAL, "Preflight Fail: vertical velocity unstable")
    assert a.statustexts == [denied, early, denied]
    a.statustexts.clear()
    v.advance_to(a.attitude_valid_at_s() + 0.01)
    assert cmd(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.TEMPORARILY_REJECTED
    assert a.statustexts == [denied, (M.MAV_SEVERITY_CRITICAL, "Preflight Fail: horizontal velocity unstable")]
    assert not a.armed
    v.advance_to(2.999)
    assert cmd(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.TEMPORARILY_REJECTED
    v.advance_to(3.0)
    assert a.system_status == M.MAV_STATE_STANDBY and a.sensors_health(v.t_s) & ap.PREARM_CHECK
    assert cmd(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.ACCEPTED and a.armed


def test_offboard_loss_default_action_descends_in_posctl_as_px4(vehicle):
    """COM_OBL_RC_ACT 0 (Position) without sticks, as a real PX4 v1.15.2 SIH (measured): failsafe
    after COM_OF_LOSS_T, the mode shows POSCTL, the vehicle descends at ~0.7 m/s, lands, disarms."""
    airborne(vehicle)
    a = vehicle.autopilot
    run(vehicle, 0.5, level_attitude)
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0) == ap.ACCEPTED
    run(vehicle, 1.0, level_attitude)
    t_last = vehicle.t_s
    a.statustexts.clear()
    while a.nav_state is ap.NavState.OFFBOARD and vehicle.t_s < t_last + 3:
        vehicle.advance_to(vehicle.t_s + 0.004)
    assert a.nav_state is ap.NavState.POSCTL and a.custom_mode == 0x00030000
    assert 0.95 <= vehicle.t_s - t_last <= 1.05  # COM_OF_LOSS_T = 1.0 s
    assert a.failsafe and (M.MAV_SEVERITY_CRITICAL, "Failsafe activated\t") in a.statustexts
    run(vehicle, 1.0)
    h0 = up(vehicle)
    run(vehicle, 1.0)
    assert abs((h0 - up(vehicle)) - vehicle.params["MPC_LAND_SPEED"]) < 0.15  # descending at MPC_LAND_SPEED
    t0 = vehicle.t_s
    while a.armed and vehicle.t_s < t0 + 10:
        run(vehicle, 0.1)
    assert not a.armed and up(vehicle) < 0.05
    assert "Disarmed by landing\t" in [text for _, text in a.statustexts]


def test_offboard_loss_failsafe_hold_after_com_of_loss_t(vehicle):
    vehicle.params.set("COM_OBL_RC_ACT", 5)  # Hold
    airborne(vehicle)
    a = vehicle.autopilot
    run(vehicle, 0.5, level_attitude)
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0) == ap.ACCEPTED
    run(vehicle, 1.0, level_attitude)
    t_last = vehicle.t_s
    a.statustexts.clear()
    while a.nav_state is ap.NavState.OFFBOARD and vehicle.t_s < t_last + 3:
        vehicle.advance_to(vehicle.t_s + 0.004)
    assert a.nav_state is ap.NavState.AUTO_LOITER
    assert 0.95 <= vehicle.t_s - t_last <= 1.05  # COM_OF_LOSS_T = 1.0 s
    assert a.failsafe and a.system_status == M.MAV_STATE_CRITICAL
    assert (M.MAV_SEVERITY_CRITICAL, "Failsafe activated\t") in a.statustexts  # PX4's words; Hold is in the mode
    # Hold means hold: no fall
    h = up(vehicle)
    run(vehicle, 3.0)
    assert abs(up(vehicle) - h) < 0.3


def test_offboard_loss_action_land_and_loss_time_parameters(vehicle):
    vehicle.params.set("COM_OBL_RC_ACT", 4)
    vehicle.params.set("COM_OF_LOSS_T", 2.0)
    airborne(vehicle)
    run(vehicle, 0.2, level_attitude)
    cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    t_last = vehicle.t_s
    run(vehicle, 1.9)
    assert vehicle.autopilot.nav_state is ap.NavState.OFFBOARD
    run(vehicle, 0.2)
    assert vehicle.autopilot.nav_state is ap.NavState.AUTO_LAND
    assert 2.0 <= vehicle.t_s - t_last <= 2.2


def test_attitude_setpoint_tracked_in_offboard(vehicle):
    airborne(vehicle)
    roll = lambda a, t: level_attitude(a, t, thrust=0.55, roll_deg=10.0)  # noqa: E731
    run(vehicle, 0.1, roll)
    cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    run(vehicle, 1.0, roll)
    phi, _, _ = euler_from_quaternion(*vehicle.estimate.q_ned_frd)
    assert abs(math.degrees(phi) - 10.0) < 1.0
    assert vehicle.autopilot.base_mode & M.MAV_MODE_FLAG_STABILIZE_ENABLED  # attitude: 17 (+128)


def test_body_rate_setpoint_type_mask_128(vehicle):
    airborne(vehicle)

    def yaw_rate(a, t):
        assert a.set_attitude_target(t, 128, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.5), 0.5) is None

    run(vehicle, 0.1, yaw_rate)
    cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    run(vehicle, 1.5, yaw_rate)
    assert abs(vehicle.estimate.rates_frd[2] - 0.5) < 0.05
    assert vehicle.autopilot.base_mode == 1 | 128  # PX4: body-rate offboard leaves STABILIZE off


def test_position_setpoint_local_ned_and_body_ned_velocity(vehicle):
    airborne(vehicle)

    def goto(a, t):
        assert a.set_position_target_local_ned(t, M.MAV_FRAME_LOCAL_NED, 0x9F8, (2.0, 1.0, -3.0),
                                               (0, 0, 0), (0, 0, 0), math.radians(90), 0.0) is None

    run(vehicle, 0.1, goto)
    cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    run(vehicle, 8.0, goto)
    # LOCAL_NED setpoints are in the local frame, whose origin is above home: z = -3 is 4.3 m up
    assert math.dist(vehicle.estimate.position_ned, (2.0, 1.0, -3.0)) < 0.1
    assert abs(up(vehicle) - (vehicle.home_local_ned[2] + 3.0)) < 0.1
    assert abs(math.degrees(euler_from_quaternion(*vehicle.estimate.q_ned_frd)[2]) - 90) < 2

    # Facing east, a BODY_NED forward velocity flies east (rotated by yaw only).
    mask = ap.POS_X | ap.POS_Y | ap.POS_Z | ap.POS_AX | ap.POS_AY | ap.POS_AZ | ap.POS_YAW | ap.POS_YAW_RATE

    def forward(a, t):
        assert a.set_position_target_local_ned(t, M.MAV_FRAME_BODY_NED, mask, (0, 0, 0), (1.0, 0.0, 0.0),
                                               (0, 0, 0), 0.0, 0.0) is None

    run(vehicle, 3.0, forward)
    vn, ve, _ = vehicle.estimate.velocity_ned
    assert abs(ve - 1.0) < 0.1 and abs(vn) < 0.1


@pytest.mark.parametrize("mask, q, rates, thrust, why", [
    (7, (NAN, 0, 0, 0), (0, 0, 0), 0.5, "quaternion"),
    (7, (0, 0, 0, 0), (0, 0, 0), 0.5, "quaternion"),
    (7, (2, 0, 0, 0), (0, 0, 0), 0.5, "quaternion"),
    (7, (1, 0, 0, 0), (0, 0, 0), NAN, "thrust"),
    (7, (1, 0, 0, 0), (0, 0, 0), 7.0, "thrust"),
    (128, (0, 0, 0, 0), (NAN, 0, 0), 0.5, "rates"),
    (128 | 1 | 2, (0, 0, 0, 0), (0, 0, 0), 0.5, "ignores both"),
])
def test_invalid_attitude_targets_rejected_and_give_no_proof_of_life(vehicle, mask, q, rates, thrust, why):
    a = vehicle.autopilot
    reason = a.set_attitude_target(vehicle.t_s, mask, q, rates, thrust)
    assert reason is not None and why in reason
    assert not a.offboard_available(vehicle.t_s)
    assert a.counters["setpoints_rejected"] == 1


def test_slightly_unnormalised_quaternion_is_renormalised(vehicle):
    a = vehicle.autopilot
    assert a.set_attitude_target(vehicle.t_s, 7, (1.0005, 0, 0, 0), (0, 0, 0), 0.5) is None
    assert abs(math.hypot(*a.attitude_sp[0]) - 1.0) < 1e-12


def test_position_target_rules(vehicle):
    a = vehicle.autopilot
    t = vehicle.t_s
    assert "frame" in a.set_position_target_local_ned(t, M.MAV_FRAME_GLOBAL, 0x9F8, (0, 0, 0), (0,) * 3, (0,) * 3, 0, 0)
    assert "force" in a.set_position_target_local_ned(t, 1, 0x9F8 & ~0x1C0 | 512, (0, 0, 0), (0,) * 3, (0,) * 3, 0, 0)
    assert "finite" in a.set_position_target_local_ned(t, 1, 0x9F8, (NAN, 0, 0), (0,) * 3, (0,) * 3, 0, 0)
    assert "every field" in a.set_position_target_local_ned(t, 1, 0xDFF, (0, 0, 0), (0,) * 3, (0,) * 3, 0, 0)
    # NaN in an *ignored* field is fine (MAVSDK fills ignored fields with anything)
    assert a.set_position_target_local_ned(t, 1, 0x9F8, (1, 2, -3), (NAN,) * 3, (NAN,) * 3, 0, NAN) is None
    assert a.ocm["position"] and not a.ocm["velocity"]


def test_arming_rules(vehicle):
    a = vehicle.autopilot
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 0.5 + 0.3) == ap.ACCEPTED  # rounds to 1
    assert a.armed
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.ACCEPTED  # already armed: no-op
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ap.ACCEPTED
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 7) == ap.UNSUPPORTED  # PX4: 'Unsupported ARM_DISARM param'
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, NAN) == ap.UNSUPPORTED
    # arming in OFFBOARD needs the setpoint stream (and is allowed with it, PX4 1.14+)
    level_attitude(a, vehicle.t_s, thrust=0.0)
    cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    run(vehicle, 1.5)
    assert a.nav_state is ap.NavState.OFFBOARD  # lost the stream while disarmed: no failsafe (PX4)
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.TEMPORARILY_REJECTED
    assert any("no offboard signal" in text for _, text in a.statustexts)
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 4, 6) == ap.ACCEPTED  # AUTO.LAND
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.TEMPORARILY_REJECTED
    assert any("not allowed in current mode" in text for _, text in a.statustexts)


def test_disarm_in_air_refused_unless_forced(vehicle):
    airborne(vehicle)
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == ap.TEMPORARILY_REJECTED
    assert vehicle.autopilot.armed
    assert cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, ap.FORCE_MAGIC) == ap.ACCEPTED
    assert not vehicle.autopilot.armed


def test_land_detects_touchdown_and_auto_disarms(vehicle):
    airborne(vehicle)
    a = vehicle.autopilot
    assert cmd(vehicle, M.MAV_CMD_NAV_LAND) == ap.ACCEPTED
    assert a.landed_state == M.MAV_LANDED_STATE_LANDING
    t0 = vehicle.t_s
    while a.armed and vehicle.t_s < t0 + 15:
        run(vehicle, 0.1)
    assert not a.armed, "never auto-disarmed"
    assert up(vehicle) < 0.01
    texts = [text for _, text in a.statustexts]
    assert "Landing detected\t" in texts and "Disarmed by landing\t" in texts  # PX4 v1.15.2's words
    # descent at MPC_LAND_SPEED (0.7 m/s) from 2.5 m, landing detection and COM_DISARM_LAND = 2 s
    assert 2.5 / 0.7 + 2.0 < vehicle.t_s - t0 < 2.5 / 0.7 + 2.0 + 3.0, vehicle.t_s - t0


def test_preflight_auto_disarm_when_never_taking_off(vehicle):
    cmd(vehicle, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    run(vehicle, 9.5)
    assert vehicle.autopilot.armed
    run(vehicle, 1.0)
    assert not vehicle.autopilot.armed  # COM_DISARM_PRFLT = 10 s


def test_return_climbs_flies_home_and_lands(vehicle):
    vehicle.params.set("RTL_RETURN_ALT", 5.0)
    airborne(vehicle)
    a = vehicle.autopilot

    def away(a_, t):
        a_.set_position_target_local_ned(t, 1, 0x9F8, (6.0, -4.0, -2.5), (0,) * 3, (0,) * 3, 0.0, 0.0)

    run(vehicle, 0.1, away)
    cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 6, 0)
    run(vehicle, 6.0, away)
    assert math.dist(vehicle.estimate.position_ned[:2], (6.0, -4.0)) < 0.5
    assert cmd(vehicle, M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ap.ACCEPTED
    peak = 0.0
    t0 = vehicle.t_s
    while a.armed and vehicle.t_s < t0 + 40:
        run(vehicle, 0.1)
        peak = max(peak, up(vehicle))
    assert not a.armed
    assert peak > 4.7  # RTL_RETURN_ALT above home
    assert math.dist(vehicle.estimate.position_ned, local(vehicle, 0.0, 0.0, 0.0)) < 0.3  # home, on the ground


def test_set_mode_decoding(vehicle):
    a = vehicle.autopilot
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 4, 0) == ap.TEMPORARILY_REJECTED  # AUTO sub 0 = mission
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 4, 99) == ap.TEMPORARILY_REJECTED
    assert "Unsupported auto mode\t" in [t for _, t in a.statustexts]
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 3, 0) == ap.ACCEPTED  # disarmed: any mode (PX4)
    assert a.base_mode == 1 | 64 | 16
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 4, 3) == ap.ACCEPTED
    airborne(vehicle)
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 3, 0) == ap.TEMPORARILY_REJECTED  # armed: POSCTL needs sticks
    a.manual_control(vehicle.t_s, 0, 0, 500, 0)
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 129, 3, 0) == ap.ACCEPTED
    assert a.base_mode == 1 | 64 | 16 | 128
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 1, 0) == ap.TEMPORARILY_REJECTED  # MANUAL needs RC
    assert cmd(vehicle, 31999) == ap.UNSUPPORTED


def test_position_mode_flies_from_manual_control(vehicle):
    airborne(vehicle)
    a = vehicle.autopilot

    def sticks(a_, t):
        a_.manual_control(t, 500, 0, 500, 0)  # half forward pitch stick

    run(vehicle, 0.1, sticks)
    assert cmd(vehicle, M.MAV_CMD_DO_SET_MODE, 1, 3, 0) == ap.ACCEPTED
    run(vehicle, 4.0, sticks)
    heading = euler_from_quaternion(*vehicle.estimate.q_ned_frd)[2]  # boots facing east (thesis x_B)
    vn, ve, _ = vehicle.estimate.velocity_ned
    forward = vn * math.cos(heading) + ve * math.sin(heading)
    assert abs(forward - 0.5 * vehicle.params["MPC_VEL_MANUAL"]) < 0.5, forward
    run(vehicle, 1.0)  # sticks lost: failsafe
    assert a.nav_state is ap.NavState.AUTO_LOITER and a.failsafe


def test_params_bytewise_int_encoding_and_validation():
    params = default_store()
    wire = params.wire_value("COM_OBL_RC_ACT")
    assert decode(MAV_PARAM_TYPE_INT32, encode("int", 5)) == 5.0
    assert decode(MAV_PARAM_TYPE_INT32, wire) == params["COM_OBL_RC_ACT"]
    assert encode("int", 1) != 1.0  # byte-wise: int bits reinterpreted, not converted
    assert decode(MAV_PARAM_TYPE_REAL32, 2.5) == 2.5
    assert params.set("COM_OF_LOSS_T", NAN) is not None
    assert params.set("COM_OF_LOSS_T", 99.0) is not None  # outside [0, 60]
    assert params.set("COM_OBL_RC_ACT", 1.5) is not None
    assert params.set("NOPE", 1.0) is not None
    assert params["COM_OF_LOSS_T"] == 1.0
    assert list(params) == sorted(params)
    with pytest.raises(TypeError):
        params["COM_OF_LOSS_T"] = 3.0


def test_wind_is_rejected_by_hold_and_noise_is_seeded():
    from sitl.vehicle import SensorNoise
    from sitl.world.wind import make_wind

    v = ready_vehicle(wind=make_wind("constant", force=(1.0, 0.5, 0.0)))
    v.advance_to(0.5)
    airborne(v)
    hold = local(v, 0.0, 0.0, 2.5)  # where the takeoff ended
    pushed = max(math.dist(v.estimate.position_ned[:2], hold[:2]) for _ in range(20) if run(v, 0.1) is None)
    run(v, 20.0)
    held = math.dist(v.estimate.position_ned, hold)
    assert pushed > 0.02, "a 1.1 N wind must move a 1.08 kg vehicle at first"
    assert held < 0.15, f"Hold's velocity integrator must bring it back (still {held:.2f} m off)"

    noise = SensorNoise(position_m=0.05, attitude_rad=0.01, gyro_rad_s=0.01, seed=7)
    a, b = ready_vehicle(noise=noise), ready_vehicle(noise=noise)
    c = ready_vehicle(noise=SensorNoise(position_m=0.05, attitude_rad=0.01, gyro_rad_s=0.01, seed=8))
    for w in (a, b, c):
        w.advance_to(1.0)
    assert a.estimate == b.estimate != c.estimate
    assert 0.0 < abs(a.estimate.position_ned[0] - a.home_local_ned[0]) < 0.3


def test_latency_delays_what_the_vehicle_sends():
    from sitl.mavlink.main import SitlConfig, SitlServer

    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep", latency_s=0.05, ready_delay_s=0.0))
    loop = srv.open_loopback()
    mav = M.MAVLink(None, 245, 190)
    parser = M.MAVLink(None, 245, 190)
    parser.robust_parsing = True
    loop.recv()
    loop.send(mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav))
    setpoint = mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.0)
    acked_at = None
    for k in range(30):
        loop.send(setpoint.pack(mav))  # each advances 4 ms
        for m in parser.parse_buffer(loop.recv()) or ():
            if m.get_type() == "COMMAND_ACK" and acked_at is None:
                acked_at = srv.vehicle.t_s
    assert acked_at is not None and 0.048 <= acked_at <= 0.056, acked_at


@pytest.mark.parametrize("from_offboard", [True, False])
def test_wind_clock_starts_at_offboard_when_asked(from_offboard):
    """`mavquad fly`'s SITL holds the wind off until OFFBOARD (the scenario's t = 0): a 50 N
    updraft lifts the disarmed vehicle off the ground at once only on the simulation's clock."""
    from sitl.world.wind import StepGust

    v = ready_vehicle(wind=StepGust((0.0, 0.0, 50.0), start_s=0.0, duration_s=1e6), wind_from_offboard=from_offboard)
    run(v, 0.5)
    assert (up(v) > 0.05) is not from_offboard
    if from_offboard:
        assert cmd(v, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ap.ACCEPTED
        run(v, 0.2, setpoint=lambda a, t: level_attitude(a, t, thrust=0.0))
        assert up(v) < 0.01
        level_attitude(v.autopilot, v.t_s, thrust=0.0)
        assert cmd(v, M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == ap.ACCEPTED
        run(v, 0.5, setpoint=lambda a, t: level_attitude(a, t, thrust=0.0))
        assert up(v) > 0.05  # the gust's own t = 0 is now
