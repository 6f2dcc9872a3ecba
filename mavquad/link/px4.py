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
same commands through its own gap-free state machine (``Offboard._command``).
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
