"""The SITL's telemetry, as PX4's ``mavlink_messages.cpp`` and ``streams/``: the default stream
rates per link mode, one builder per message the SITL produces, the 1 Hz heartbeat, STATUSTEXT,
and the scheduler that sends what is due. A mixin of :class:`sitl.mavlink.main.SitlServer`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Optional

from pymavlink.dialects.v20 import common as mavlink

from mavquad.frames import (body_rates_flu_to_frd, euler_from_quaternion, geodetic_from_ned, position_enu_to_ned,
                            quaternion_enu_flu_to_ned_frd, velocity_enu_to_ned)
from mavquad.vehicle import PWM_DISARMED_US, pwm_from_motor_force
from sitl.px4 import commander as ap
from sitl.vehicle import Telemetry

if TYPE_CHECKING:
    from sitl.mavlink.main import Link, SitlServer

# PX4 AUTOPILOT_VERSION (mavlink_main.cpp send_autopilot_capabilities)
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "1.15.0 release"

# PX4 default stream rates [Hz] (mavlink_main.cpp, MAVLINK_MODE_ONBOARD / NORMAL), for the
# messages this SITL produces; onboard rates checked against a real v1.15.2 SIH
# (tests/test_differential_px4.py, docs/sitl_vs_px4.md). HEARTBEAT is separate: strictly 1 Hz,
# nothing extra on a mode change (a mode switch shows up to 1 s late, as on PX4).
M = mavlink
ONBOARD_STREAMS = {
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0, M.MAVLINK_MSG_ID_ODOMETRY: 30.0, M.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5, M.MAVLINK_MSG_ID_HOME_POSITION: 0.5, M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 10.0, M.MAVLINK_MSG_ID_GPS_RAW_INT: 8.0,  # measured 7.95 (SIH's GPS rate)
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 0.0, M.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
}
NORMAL_STREAMS = {
    M.MAVLINK_MSG_ID_ATTITUDE: 15.0, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 1.0, M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 2.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1.5, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0, M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5, M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, M.MAVLINK_MSG_ID_VFR_HUD: 4.0, M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 0.0, M.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
}
STREAM_SETS = {"onboard": ONBOARD_STREAMS, "normal": NORMAL_STREAMS}
# Rate 0 above: sent once per link (PX4 sends GPS_GLOBAL_ORIGIN when the origin is set, not as a
# stream: one per boot measured). Until the attitude estimate is valid (a fraction of the
# readiness delay) PX4 sends no ATTITUDE, ATTITUDE_QUATERNION or GLOBAL_POSITION_INT.
NEED_ATTITUDE = frozenset({M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                           M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT})

_ZERO3 = (0.0, 0.0, 0.0)
STATUSTEXT_QUEUE = 8  # texts kept for a link until it heartbeats as a GCS
STATUSTEXT_CHUNK = 50  # STATUSTEXT.text is char[50]: PX4 sends longer texts in chunks (same id, chunk_seq)


class MavlinkStreams:
    """Output: heartbeat, STATUSTEXT, and the streams due at a simulation time."""

    # ------------------------------------------------------------------ output

    def _boot_ms(self) -> int:
        return (self.vehicle.t_us // 1000) & 0xFFFFFFFF

    def _unix_us(self) -> int:
        return int(self._boot_unix_s * 1e6) + self.vehicle.t_us

    def send_statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT to every link on which a GCS heartbeat was seen (as PX4)."""
        for link in self.links:
            if link.gcs_seen:
                self._statustext(link, severity, text)
            else:
                link.pending_texts.append((severity, text))

    @staticmethod
    def _statustext(link: Link, severity: int, text: str) -> None:
        """One text on ``link`` as PX4 sends it: numbered, in 50-character chunks sharing the number."""
        data = text.encode()
        msg_id = link.statustext_id
        link.statustext_id = msg_id % 0xFFFF + 1  # 1..65535
        for seq, start in enumerate(range(0, max(len(data), 1), STATUSTEXT_CHUNK)):
            link.send(link.mav.statustext_encode(severity, data[start:start + STATUSTEXT_CHUNK], msg_id, seq))

    def _send_heartbeat(self, link: Link) -> None:
        link.send(_build_heartbeat(self, link, None))

    def _send_heartbeat_all(self) -> None:
        for link in self.links:
            self._send_heartbeat(link)

    def _emit_due(self, t: float, marker_link: Optional[Link] = None) -> None:
        """Send everything due at simulation time ``t``: autopilot output, heartbeat, streams."""
        a = self.autopilot
        if a.statustexts:
            self._after_autopilot()
        t_eps = t + 1e-9
        if t_eps >= self._next_heartbeat_s:
            self._next_heartbeat_s = t + 1.0
            self._send_heartbeat_all()
        tel = None
        for link in self.links:
            if link.param_queue or link.delayed:
                for _ in range(min(len(link.param_queue), 20)):  # parameter list, paced
                    self._send_param(link, link.param_queue.popleft())
                if link.delayed:
                    link.flush_delayed(t)
            if t_eps < link.next_any_due:
                continue
            due = link.next_due
            earliest = math.inf
            for msg_id, interval in link.intervals.items():
                nd = due.get(msg_id, 0.0)
                if t_eps >= nd:
                    if link is marker_link and msg_id == M.MAVLINK_MSG_ID_ODOMETRY:
                        nd = due[msg_id] = t + interval
                    else:
                        if tel is None:
                            tel = self.vehicle.telemetry_view()  # fields computed as the builders ask
                        link.send(_BUILDERS[msg_id](self, link, tel))
                        # keep the phase; after a long gap restart from now
                        nd += interval
                        if nd <= t:
                            nd = t + interval
                        due[msg_id] = nd
                if nd < earliest:
                    earliest = nd
            link.next_any_due = earliest


# ---------------------------------------------------------------------- message builders
# One function per message the SITL produces: (server, link, telemetry) -> pymavlink message.


def _ms(srv: SitlServer) -> int:
    return srv._boot_ms()


def _us(srv: SitlServer) -> int:
    return srv.vehicle.t_us


def _build_heartbeat(srv, link, tel):
    a = srv.autopilot
    return link.mav.heartbeat_encode(int(a.params["MAV_TYPE"]), M.MAV_AUTOPILOT_PX4, a.base_mode, a.custom_mode,
                                     a.system_status, 3)


def _build_attitude(srv, link, tel: Telemetry):
    roll, pitch, yaw = euler_from_quaternion(*tel.q_ned_frd)
    return link.mav.attitude_encode(_ms(srv), roll, pitch, yaw, *tel.rates_frd)


def _build_attitude_quaternion(srv, link, tel: Telemetry):
    return link.mav.attitude_quaternion_encode(_ms(srv), *tel.q_ned_frd, *tel.rates_frd, [0.0, 0.0, 0.0, 0.0])


def _build_local_position_ned(srv, link, tel: Telemetry):
    return link.mav.local_position_ned_encode(_ms(srv), *tel.position_ned, *tel.velocity_ned)


def _heading_cdeg(tel: Telemetry) -> int:
    yaw = euler_from_quaternion(*tel.q_ned_frd)[2]
    return int(round(math.degrees(yaw) % 360.0 * 100.0)) % 36000


def _build_global_position_int(srv, link, tel: Telemetry):
    vn, ve, vd = tel.velocity_ned
    return link.mav.global_position_int_encode(
        _ms(srv), int(round(tel.lat_deg * 1e7)), int(round(tel.lon_deg * 1e7)), int(round(tel.alt_amsl_m * 1000)),
        int(round(_height_above_home(srv, tel) * 1000)), _clip16(vn * 100), _clip16(ve * 100), _clip16(vd * 100),
        _heading_cdeg(tel))


def _height_above_home(srv, tel) -> float:
    """GLOBAL_POSITION_INT.relative_alt / ALTITUDE.altitude_relative: above home, not above the
    local origin (which lies above the ground, see SitlConfig.home_local_ned_m)."""
    return srv.vehicle.home_local_ned[2] - tel.position_ned[2]


def _clip16(v: float) -> int:
    return int(max(-32767, min(32767, round(v))))


def _build_gps_raw_int(srv, link, tel: Telemetry):
    vn, ve, vd = tel.velocity_ned
    speed = math.hypot(vn, ve)
    cog = int(round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100)) % 36000 if speed > 0.1 else 65535
    return link.mav.gps_raw_int_encode(
        _us(srv), M.GPS_FIX_TYPE_3D_FIX, int(round(tel.lat_deg * 1e7)), int(round(tel.lon_deg * 1e7)),
        int(round(tel.alt_amsl_m * 1000)), 70, 100, min(65534, int(speed * 100)), cog, 12,
        int(round(tel.alt_amsl_m * 1000)), 500, 800, 100, 0, 0)


def _pressure_hpa(alt_amsl_m: float) -> float:
    """ISA barometric pressure at an altitude (what the simulated barometer reads)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def _build_scaled_pressure(srv, link, tel: Telemetry):
    return link.mav.scaled_pressure_encode(_ms(srv), _pressure_hpa(tel.alt_amsl_m), 0.0, 2500, 0)


def _build_gps_global_origin(srv, link, tel):
    """The local frame's origin: home moved by minus home's local position (z down: above home)."""
    v = srv.vehicle
    hx, hy, hz = v.home_local_ned
    lat, lon = geodetic_from_ned(-hx, -hy, v.home[0], v.home[1])
    return link.mav.gps_global_origin_encode(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                             int(round((v.home[2] + hz) * 1000)), _us(srv))


def _build_highres_imu(srv, link, tel: Telemetry):
    alt = tel.alt_amsl_m
    pressure_hpa = _pressure_hpa(alt)
    return link.mav.highres_imu_encode(_us(srv), *tel.accel_frd, *tel.rates_frd, 0.21, 0.0, 0.43,
                                       pressure_hpa, 0.0, alt, 25.0, 0x1FFF, 0)


_UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20  # MAVLink: first element NaN = covariance unknown


def _build_odometry(srv, link, tel: Telemetry):
    """ODOMETRY as PX4 v1.15 streams it: pose in LOCAL_NED (frame_id 1), and the twist in LOCAL_NED
    too (child_frame_id 1: velocity in local NED, not body FRD; rates are body FRD as always)."""
    return _odometry(srv, link, tel.position_ned, tel.velocity_ned, tel.q_ned_frd, tel.rates_frd)


def _odometry(srv, link, position_ned, velocity_ned, q, rates_frd):
    """ODOMETRY of a pose, NED velocity and FRD rates (the lockstep marker sends it every step).

    On a bytes link the message object is reused: every caller sends it at once, pymavlink
    packs it then, and nothing keeps it (a link of message objects gets a new one each time)."""
    msg = link.odometry_message
    if msg is None:
        msg = link.mav.odometry_encode(
            srv.vehicle.t_us, _FRAME_LOCAL_NED, _FRAME_LOCAL_NED, *position_ned, list(q),
            *velocity_ned, *rates_frd, _UNKNOWN_COVARIANCE, _UNKNOWN_COVARIANCE, 0, _ESTIMATOR_NAIVE, 100)
        if not link._messages:
            link.odometry_message = msg
        return msg
    msg.time_usec = srv.vehicle.t_us
    msg.x, msg.y, msg.z = position_ned
    msg.q = list(q)
    msg.vx, msg.vy, msg.vz = velocity_ned
    msg.rollspeed, msg.pitchspeed, msg.yawspeed = rates_frd
    return msg


_FRAME_LOCAL_NED, _ESTIMATOR_NAIVE = M.MAV_FRAME_LOCAL_NED, M.MAV_ESTIMATOR_TYPE_NAIVE


def _build_servo_output_raw(srv, link, tel: Telemetry):
    """The motor commands as PWM, servo i = thesis motor i (the SITL's airframe is the thesis's
    '+' frame in its own numbering); PWM_DISARMED_US while disarmed, as PX4's PWM_MAIN_DISn."""
    a = srv.autopilot
    if a.armed:
        pwm = [pwm_from_motor_force(srv.vehicle.vehicle, f) for f in a.last_motor_forces]
    else:
        pwm = [PWM_DISARMED_US] * 4
    return link.mav.servo_output_raw_encode(srv.vehicle.t_us & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0)


def _build_altitude(srv, link, tel: Telemetry):
    rel = _height_above_home(srv, tel)
    return link.mav.altitude_encode(_us(srv), tel.alt_amsl_m, tel.alt_amsl_m, -tel.position_ned[2], rel,
                                    math.nan, rel)


def _build_attitude_target(srv, link, tel):
    a = srv.autopilot
    q = a.last_q_sp
    return link.mav.attitude_target_encode(_ms(srv), 0, list(q), *a.last_rates_sp, a.last_thrust_norm)


def _build_position_target_local_ned(srv, link, tel):
    a = srv.autopilot
    sp = a.trajectory_sp if a.nav_state is ap.NavState.OFFBOARD else None
    if sp is None:
        pos = tuple(a._carrot) if a._carrot is not None else (math.nan,) * 3
        sp = (pos, (math.nan,) * 3, (math.nan,) * 3, a._hold[1] if a._hold else math.nan, math.nan)
    pos, vel, acc, yaw, yr = sp
    return link.mav.position_target_local_ned_encode(_ms(srv), M.MAV_FRAME_LOCAL_NED, 0, *pos, *vel, *acc, yaw, yr)


def _build_extended_sys_state(srv, link, tel):
    return link.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, srv.autopilot.landed_state)


def _battery(srv):
    """A simple battery: 4S, 1 % per minute from 100 % down to a floor of 20 % (no battery failsafe)."""
    remaining = max(20, 100 - int(srv.vehicle.t_s / 60.0))
    cell_v = 3.5 + 0.7 * remaining / 100.0
    return remaining, cell_v * int(srv.autopilot.params["BAT1_N_CELLS"])


def _build_sys_status(srv, link, tel):
    a = srv.autopilot
    health = a.sensors_health(srv.vehicle.t_s)
    # PX4 v1.15.2 (SIH, measured): PREARM_CHECK in health alone, never in present or enabled
    # (present 0x0220002d, health 0x3220803f once armable); MAVSDK's is_armable reads health
    present = ap.SENSORS_PRESENT
    remaining, volts = _battery(srv)
    return link.mav.sys_status_encode(present, present, health, 250, int(volts * 1000), 1000 if a.armed else 100,
                                      remaining, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def _build_battery_status(srv, link, tel):
    remaining, volts = _battery(srv)
    n = int(srv.autopilot.params["BAT1_N_CELLS"])
    cells = [int(volts / n * 1000)] * n + [65535] * (10 - n)
    return link.mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, cells,
                                          1000 if srv.autopilot.armed else 100, -1, -1, remaining, 0,
                                          M.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0)


def _build_home_position(srv, link, tel):
    """HOME_POSITION: home geodetic and in the local frame. Until the estimate is valid PX4 sends
    it with x = y = z = 0 (measured): a client must not take the local frame from it then."""
    v = srv.vehicle
    lat, lon, alt = v.home
    x, y, z = v.home_local_ned if v.t_s >= srv.autopilot.attitude_valid_at_s() else _ZERO3
    return link.mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                         x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _us(srv))


def _build_system_time(srv, link, tel):
    return link.mav.system_time_encode(srv._unix_us(), srv._boot_ms())


def _build_vfr_hud(srv, link, tel: Telemetry):
    vn, ve, vd = tel.velocity_ned
    return link.mav.vfr_hud_encode(math.hypot(vn, ve), math.hypot(vn, ve), _heading_cdeg(tel) // 100,
                                   int(round(srv.autopilot.last_thrust_norm * 100)), tel.alt_amsl_m, -vd)


def _build_autopilot_version(srv, link, tel):
    sysid = srv.config.system_id
    return link.mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                             0, 0, 0x4D41565155414400 + sysid, [0] * 18)


def _build_hil_state_quaternion(srv, link, tel):
    """The simulator's ground truth, as PX4 SIH streams it on request (HIL_STATE_QUATERNION from
    vehicle_attitude/angular_velocity/global_position/local_position _groundtruth): the physics'
    own state, whatever the estimate (and its noise) says. Not in any default stream set (PX4
    neither), sent only at the rate SET_MESSAGE_INTERVAL asks for."""
    v = srv.vehicle
    s = v.truth()
    north, east, down = position_enu_to_ned(s[0], s[1], s[2])  # the physics' origin is home, on the ground
    lat, lon = geodetic_from_ned(north, east, v.home[0], v.home[1])
    vn, ve, vd = velocity_enu_to_ned(s[3], s[4], s[5])
    q = quaternion_enu_flu_to_ned_frd(s[6], s[7], s[8], s[9])
    p, q_, r = body_rates_flu_to_frd(s[10], s[11], s[12])
    fx, fy, fz = v._specific_force_frd()
    mg = 1000.0 / 9.80665
    return link.mav.hil_state_quaternion_encode(
        _us(srv), list(q), p, q_, r, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((v.home[2] - down) * 1000)),
        _clip16(vn * 100), _clip16(ve * 100), _clip16(vd * 100), 0, 0,
        _clip16(fx * mg), _clip16(fy * mg), _clip16(fz * mg))


_BUILDERS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: _build_heartbeat,
    M.MAVLINK_MSG_ID_ATTITUDE: _build_attitude,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _build_attitude_quaternion,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _build_local_position_ned,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _build_global_position_int,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: _build_gps_raw_int,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: _build_highres_imu,
    M.MAVLINK_MSG_ID_ODOMETRY: _build_odometry,
    M.MAVLINK_MSG_ID_ALTITUDE: _build_altitude,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: _build_attitude_target,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: _build_position_target_local_ned,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _build_extended_sys_state,
    M.MAVLINK_MSG_ID_SYS_STATUS: _build_sys_status,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: _build_battery_status,
    M.MAVLINK_MSG_ID_HOME_POSITION: _build_home_position,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: _build_system_time,
    M.MAVLINK_MSG_ID_VFR_HUD: _build_vfr_hud,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _build_autopilot_version,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _build_gps_global_origin,
    M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: _build_hil_state_quaternion,
    M.MAVLINK_MSG_ID_SCALED_PRESSURE: _build_scaled_pressure,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: _build_servo_output_raw,
}
