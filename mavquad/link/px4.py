"""PX4's side of the handshakes: custom modes and the commands the bridge sends.

Mode numbers from px4_custom_mode.h; every change is confirmed by COMMAND_ACK *or* by the
HEARTBEAT showing it (PX4 heartbeats at 1 Hz and sends no extra one on a mode change, so a
lost ACK is answered by the next heartbeat; ``protocol/PX4_OFFBOARD.md`` §3.1–3.3, §3.5).

What real PX4 v1.15.2 (SIH) does that this relies on (``autopilots/README.md``): arming is
TEMPORARILY_REJECTED for ~40 s after boot, then accepted; the local NED origin is not home
(HOME_POSITION.z ≈ +1.2 m), so take-off is judged by the height above home; NAV_TAKEOFF's
param7 is AMSL and its unused position/yaw parameters are NaN ("unchanged", as MAVSDK sends);
the heartbeat shows OFFBOARD only while setpoints stream.

The functions here are the simple blocking forms for scripts and tests; ``Offboard`` runs the
same commands through its own gap-free state machine (``VehicleActions.command``,
``mavquad/offboard/actions.py``).
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink
from mavquad.link.connection import Connection, LinkError

MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
MAV_CMD_NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
MAV_CMD_NAV_LAND = mavlink.MAV_CMD_NAV_LAND
MAV_CMD_REQUEST_MESSAGE = mavlink.MAV_CMD_REQUEST_MESSAGE
CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED

#: name -> (main_mode, sub_mode): PX4's own enums (px4_custom_mode.h, not MAVLink's); the first names
#: are the ones the bridge commands
MODES = {"POSCTL": (3, 0), "OFFBOARD": (6, 0), "TAKEOFF": (4, 2), "HOLD": (4, 3), "RTL": (4, 5), "LAND": (4, 6),
         "MANUAL": (1, 0), "ALTCTL": (2, 0), "ACRO": (5, 0), "STABILIZED": (7, 0), "RATTITUDE": (8, 0),
         "AUTO.READY": (4, 1), "MISSION": (4, 4), "FOLLOW_TARGET": (4, 8), "PRECLAND": (4, 9),
         "ORBIT": (3, 1), "POSCTL.SLOW": (3, 2)}
#: The mode the bridge flies its setpoints in, and the one it hands control back in.
OFFBOARD_MODE = "OFFBOARD"
HOLD_MODE = "HOLD"
LAND_MODE = "LAND"
TAKEOFF_MODES = ("TAKEOFF", "HOLD")  # AUTO.TAKEOFF, then PX4 switches to Hold by itself
#: message id -> rate [Hz] asked for on a real (wall-clock) link: PX4's onboard stream set gives
#: ODOMETRY at 30 Hz and ATTITUDE_QUATERNION at 50; asked for 250 Hz, v1.15.2 SIH sent ODOMETRY at
#: 124 Hz (its estimator's output rate) and ATTITUDE_QUATERNION at 247 Hz (measured).
TELEMETRY_STREAMS = {mavlink.MAVLINK_MSG_ID_ODOMETRY: 250.0, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 250.0}
EXTRA_STREAMS: dict = {}  # HIGHRES_IMU is in the onboard set (50 Hz)
#: The simulator's ground truth: PX4 SIH streams HIL_STATE_QUATERNION (vehicle_*_groundtruth) at
#: 50 Hz when asked (measured on v1.15.2: ACCEPTED); a vehicle with no groundtruth topics sends none.
TRUTH_STREAMS = {mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION: 50.0}


#: EKF2 parameters (v1.15.2) that take an external position (ODOMETRY, vision) as its only position
#: source; all read by a running EKF2 (measured on SIH with stock parameters: setting them while
#: the poses stream reset the horizontal estimate onto the poses within a second; GPS off is what
#: makes the poses absolute, with GPS on EKF2 fuses them only as relative to its GNSS position).
EKF2_EV_CTRL_HPOS, EKF2_EV_CTRL_VPOS = 1, 2
EKF2_HGT_REF_VISION = 3
EKF2_GPS_CTRL_POS_ALT_VEL = 7  # bits 0-2: lon/lat, altitude, 3D velocity (bit 3, dual-antenna heading, stays)


def external_position_params(source) -> list:
    """What EKF2 needs to fly on ``source`` (an ``external_pose.ExternalPosition``): fuse its
    horizontal and vertical position, take its height as the reference, fuse neither GNSS nor the
    barometer; for the
    sim-truth relay also its noise (EKF2_EVP_NOISE, EKF2's floor 0.01 m) and latency (EKF2_EV_DELAY):
    PX4 stamps each pose with its arrival (no timesync with the bridge), the delay is its own."""
    from mavquad.link.external_pose import need_bits, need_equal

    needs = [need_bits("EKF2_EV_CTRL", EKF2_EV_CTRL_HPOS | EKF2_EV_CTRL_VPOS, 0, "fuse its horizontal and "
                       "vertical position"),
             need_equal("EKF2_HGT_REF", EKF2_HGT_REF_VISION, "height reference: vision"),
             need_bits("EKF2_GPS_CTRL", 0, EKF2_GPS_CTRL_POS_ALT_VEL, "no GNSS position, altitude or velocity: "
                       "the external position is the position"),
             # measured: with the barometer fused beside the vision height (stock EKF2_BARO_CTRL 1) the
             # height estimate drifted 0.30 m off the truth in a 20 s SIH hold; without it, 0.03 m
             need_equal("EKF2_BARO_CTRL", 0, "no barometer height: its drift pulls the estimate off the external "
                        "height")]
    if source.relay is not None:
        needs += [need_equal("EKF2_EVP_NOISE", max(0.01, source.noise_m), "the relay's position noise [m]",
                             tolerance=5e-4),
                  need_equal("EKF2_EV_DELAY", source.latency_ms, "the relay's latency [ms]", tolerance=0.5)]
    return needs


def external_position_engaged(telemetry, source) -> bool:
    """EKF2 fuses the external position: its horizontal estimate sits on the poses (it resets onto
    them when it starts; its height keeps its offset), within 0.25 m and three times the poses'
    own noise."""
    p, pose = telemetry.position_ned, source.last_sent
    if p is None or pose is None:
        return False
    return math.hypot(p[0] - pose.position_ned_m[0], p[1] - pose.position_ned_m[1]) < 0.25 + 3.0 * source.noise_m


def custom_mode(name: str) -> int:
    main, sub = MODES[name]
    return (main << 16) | (sub << 24)


_NAMES = {custom_mode(name): name for name in MODES}


def mode_name(custom: int) -> str:
    name = _NAMES.get(custom)
    if name is not None:
        return name
    return f"main {(custom >> 16) & 0xFF} sub {(custom >> 24) & 0xFF}"


def current_mode(link: Connection) -> str:
    return mode_name(link.telemetry.custom_mode)


def set_mode_params(link: Connection, name: str) -> tuple:
    main, sub = MODES[name]
    return (CUSTOM_MODE_ENABLED | (SAFETY_ARMED if link.telemetry.armed else 0), main, sub)


def takeoff_params(link: Connection, altitude_m: float) -> tuple:
    """NAV_TAKEOFF: param7 AMSL = home + altitude; pitch, yaw and position NaN = "unchanged"."""
    t = link.telemetry
    if t.home is None:
        raise LinkError("no HOME_POSITION from the vehicle: cannot place a take-off above home")
    return (math.nan,) * 6 + (t.home[2] + altitude_m,)


def land_params(link: Connection) -> tuple:
    return (math.nan,) * 7  # land here, heading unchanged (as MAVSDK's action.land())


def set_mode(link: Connection, name: str, timeout_s: float = 3.0) -> None:
    link.require(MAV_CMD_DO_SET_MODE, *set_mode_params(link, name), what=f"mode {name}")
    want = custom_mode(name)
    link.wait_for(lambda: link.telemetry.custom_mode == want, timeout_s, f"the heartbeat to show {name}")


def arm(link: Connection, timeout_s: float = 3.0) -> None:
    link.require(MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming")
    link.wait_for(lambda: link.telemetry.armed, timeout_s, "the heartbeat to show armed")


def takeoff(link: Connection, altitude_m: float, timeout_s: float = 30.0) -> None:
    """NAV_TAKEOFF to ``altitude_m`` above home, then wait for Hold at that height above home."""
    t = link.telemetry
    link.wait_for(lambda: t.home is not None, 5.0, "HOME_POSITION")
    link.require(MAV_CMD_NAV_TAKEOFF, *takeoff_params(link, altitude_m), what="takeoff")
    link.wait_for(lambda: (t.height_above_home_m() or 0.0) > altitude_m - 0.3 and current_mode(link) == "HOLD",
                  timeout_s, f"the takeoff to {altitude_m:g} m above home")


def land(link: Connection, timeout_s: float = 60.0, wait_disarm: bool = True) -> None:
    link.require(MAV_CMD_NAV_LAND, *land_params(link), what="land")
    if wait_disarm:
        link.wait_for(lambda: not link.telemetry.armed, timeout_s, "landing and auto-disarm")


__all__ = ["MODES", "custom_mode", "mode_name", "current_mode", "set_mode", "arm", "takeoff", "land", "LinkError"]
