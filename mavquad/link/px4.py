"""PX4's side of the handshakes: custom modes, arming, takeoff, offboard entry, land.

Mode numbers from px4_custom_mode.h; every change is confirmed by COMMAND_ACK *and* by the
HEARTBEAT showing it (``protocol/PX4_OFFBOARD.md`` §3.1–3.3, §3.5).
"""

from __future__ import annotations

import math

from mavquad.link.connection import Connection, LinkError

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
CUSTOM_MODE_ENABLED = 1
SAFETY_ARMED = 128

#: name -> (main_mode, sub_mode)
MODES = {"POSCTL": (3, 0), "OFFBOARD": (6, 0), "TAKEOFF": (4, 2), "HOLD": (4, 3), "RTL": (4, 5), "LAND": (4, 6)}


def custom_mode(name: str) -> int:
    main, sub = MODES[name]
    return (main << 16) | (sub << 24)


def mode_name(custom: int) -> str:
    main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
    for name, ms in MODES.items():
        if ms == (main, sub):
            return name
    return f"main {main} sub {sub}"


def current_mode(link: Connection) -> str:
    return mode_name(link.telemetry.custom_mode)


def set_mode(link: Connection, name: str, timeout_s: float = 3.0) -> None:
    main, sub = MODES[name]
    base = CUSTOM_MODE_ENABLED | (SAFETY_ARMED if link.telemetry.armed else 0)
    link.require(MAV_CMD_DO_SET_MODE, base, main, sub, what=f"mode {name}")
    want = custom_mode(name)
    link.wait_for(lambda: link.telemetry.custom_mode == want, timeout_s, f"the heartbeat to show {name}")


def arm(link: Connection, timeout_s: float = 3.0) -> None:
    link.require(MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming")
    link.wait_for(lambda: link.telemetry.armed, timeout_s, "the heartbeat to show armed")


def takeoff(link: Connection, altitude_m: float, timeout_s: float = 30.0) -> None:
    """NAV_TAKEOFF to ``altitude_m`` above home (param7 is AMSL), then wait for Hold."""
    t = link.telemetry
    link.wait_for(lambda: t.home is not None, 5.0, "HOME_POSITION")
    link.require(MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), t.home[2] + altitude_m, what="takeoff")
    link.wait_for(lambda: t.position_ned is not None and -t.position_ned[2] > altitude_m - 0.3
                  and current_mode(link) == "HOLD", timeout_s, f"the takeoff to {altitude_m:g} m")


def land(link: Connection, timeout_s: float = 60.0, wait_disarm: bool = True) -> None:
    link.require(MAV_CMD_NAV_LAND, what="land")
    if wait_disarm:
        link.wait_for(lambda: not link.telemetry.armed, timeout_s, "landing and auto-disarm")


__all__ = ["MODES", "custom_mode", "mode_name", "current_mode", "set_mode", "arm", "takeoff", "land", "LinkError"]
