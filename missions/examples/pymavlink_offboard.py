#!/usr/bin/env python3
"""Fly a PX4 (or this project's SITL) to one point in offboard mode with plain pymavlink.

    python -m sitl &                                   # PX4-like SITL: sends to udp 14540
    python missions/examples/pymavlink_offboard.py     # --url udpin:0.0.0.0:14540

Steps: wait for the autopilot's heartbeat, wait until it can arm (SYS_STATUS health with
MAV_SYS_STATUS_PREARM_CHECK, what MAVSDK's ``health.is_armable`` reads: a PX4 just booted
refuses arming until its estimator has settled), arm, NAV_TAKEOFF (to MIS_TAKEOFF_ALT above home),
stream SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, position + yaw) at ``--rate`` Hz, switch to
OFFBOARD (PX4 needs the stream first), fly to ``--target N E D`` and hold it, Hold (leaving
OFFBOARD), NAV_LAND, wait for the auto-disarm.

Altitudes are judged relative to home (GLOBAL_POSITION_INT.relative_alt), never from the local
z: PX4's local NED origin is not home (on a real PX4 it lay 1.1-1.4 m above the ground), so
``-z`` says nothing about the height above the take-off point. ``--target`` is a LOCAL_NED
position, as PX4 takes it. The setpoints are sent from the same loop that reads telemetry, so
a stalled script stops streaming and PX4's offboard-loss failsafe takes over.

Prints one JSON line (a summary) on stdout; progress goes to stderr. Exit code 0 when the
vehicle reached the target and disarmed on the ground, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")  # PX4 speaks MAVLink 2
from pymavlink import mavutil  # noqa: E402

PX4_OFFBOARD = 6  # px4_custom_mode.h main modes
PX4_AUTO, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_LAND = 4, 2, 3, 6
MASK_POSITION_YAW = 0x9F8  # use x, y, z and yaw; ignore velocity, acceleration, yaw rate


def log(*args) -> None:
    print(*args, file=sys.stderr, flush=True)


class Offboard:
    def __init__(self, url: str, rate_hz: float) -> None:
        self.master = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        self.period = 1.0 / rate_hz
        self.setpoint = None  # (north, east, down, yaw) streamed while set
        self.next_send = 0.0
        self.sent_times: list[float] = []
        self.heartbeat = None
        self.position = None  # LOCAL_POSITION_NED
        self.relative_alt_m = None  # GLOBAL_POSITION_INT.relative_alt: height above home
        self.params: dict = {}
        self.landed_state = None
        self.sensors_health = None  # SYS_STATUS onboard_control_sensors_health
        self.statustexts: list[str] = []
        self.acks: list = []

    # -- the loop: send the setpoint when due, read everything else
    def spin(self, seconds: float, until=None) -> bool:
        """Run for up to ``seconds``; True as soon as ``until()`` is true."""
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if until is not None and until():
                return True
            if now >= end:
                return False
            if self.setpoint is not None and now >= self.next_send:
                self.send_setpoint()
                self.next_send = max(self.next_send + self.period, now)
            wait = min(end, self.next_send if self.setpoint is not None else end) - time.monotonic()
            msg = self.master.recv_match(blocking=True, timeout=max(0.001, min(wait, 0.05)))
            if msg is not None:
                self.handle(msg)

    def handle(self, msg) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT" and msg.get_srcSystem() == self.master.target_system and msg.get_srcComponent() == 1:
            self.heartbeat = msg
        elif t == "LOCAL_POSITION_NED":
            self.position = msg
        elif t == "GLOBAL_POSITION_INT":
            self.relative_alt_m = msg.relative_alt / 1000.0
        elif t == "PARAM_VALUE":
            self.params[msg.param_id] = msg.param_value
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif t == "SYS_STATUS" and msg.get_srcSystem() == self.master.target_system:
            self.sensors_health = msg.onboard_control_sensors_health
        elif t == "COMMAND_ACK":
            self.acks.append(msg)
        elif t == "STATUSTEXT":
            self.statustexts.append(msg.text)
            log("vehicle:", msg.text)

    def send_setpoint(self) -> None:
        n, e, d, yaw = self.setpoint
        self.master.mav.set_position_target_local_ned_send(
            int(time.monotonic() * 1000) & 0xFFFFFFFF, self.master.target_system, self.master.target_component,
            mavutil.mavlink.MAV_FRAME_LOCAL_NED, MASK_POSITION_YAW, n, e, d, 0, 0, 0, 0, 0, 0, yaw, 0)
        self.sent_times.append(time.monotonic())

    def command(self, command: int, *params: float, timeout: float = 0.5, retries: int = 3) -> int | None:
        """COMMAND_LONG with MAVSDK's retry policy; returns the ACK result (None: no answer)."""
        p = list(params) + [math.nan] * (7 - len(params))
        for attempt in range(retries + 1):
            n = len(self.acks)
            self.master.mav.command_long_send(self.master.target_system, self.master.target_component, command,
                                              attempt, *p)

            def acked():
                return any(a.command == command for a in self.acks[n:])

            if self.spin(timeout, acked):
                return next(a.result for a in self.acks[n:] if a.command == command)
        return None

    # -- state
    def mode(self) -> tuple:
        hb = self.heartbeat
        return ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF) if hb else (None, None)

    def armable(self) -> bool:
        """PX4's pre-arm checks pass (its commander sets the bit in SYS_STATUS when it can arm)."""
        return self.sensors_health is not None and bool(self.sensors_health
                                                        & mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK)

    def armed(self) -> bool:
        return bool(self.heartbeat and self.heartbeat.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def distance_to(self, n: float, e: float, d: float) -> float:
        p = self.position
        return math.inf if p is None else math.dist((p.x, p.y, p.z), (n, e, d))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="udpin:0.0.0.0:14540", help="pymavlink connection (default udpin:0.0.0.0:14540)")
    ap.add_argument("--target", nargs=3, type=float, default=(2.0, 1.0, -3.0), metavar=("N", "E", "D"),
                    help="offboard target, LOCAL_NED [m] (default 2 1 -3)")
    ap.add_argument("--yaw", type=float, default=0.0, help="yaw at the target [deg] (default 0 = north)")
    ap.add_argument("--rate", type=float, default=25.0, help="setpoint rate [Hz] (default 25; PX4 needs > 2)")
    ap.add_argument("--tolerance", type=float, default=0.25, help="arrival radius [m] (default 0.25)")
    ap.add_argument("--hold", type=float, default=1.0, help="time to hold the target before landing [s]")
    ap.add_argument("--timeout", type=float, default=120.0, help="give up after this long [s] (default 120)")
    args = ap.parse_args(argv)
    if not 2.0 < args.rate <= 100.0:
        ap.error("--rate must be in (2, 100] Hz")

    t0 = time.monotonic()
    summary = dict(ok=False, url=args.url, target_ned=list(args.target), system_id=None, offboard_entered=False,
                   reached=False, disarmed=False, final_error_m=None, setpoint_rate_hz=None, error=None)

    def left() -> float:
        return args.timeout - (time.monotonic() - t0)

    def fail(why: str) -> int:
        summary["error"] = why
        summary["elapsed_s"] = round(time.monotonic() - t0, 2)
        log("FAILED:", why)
        print(json.dumps(summary), flush=True)
        return 1

    v = Offboard(args.url, args.rate)
    log(f"waiting for a heartbeat on {args.url} ...")
    hb = v.master.wait_heartbeat(timeout=min(30.0, left()))
    if hb is None:
        return fail("no heartbeat")
    v.master.target_system, v.master.target_component = hb.get_srcSystem(), hb.get_srcComponent()
    v.heartbeat = hb
    summary["system_id"] = hb.get_srcSystem()
    log(f"system {hb.get_srcSystem()}, autopilot {hb.autopilot}, mode {v.master.flightmode}")
    M = mavutil.mavlink

    # the take-off altitude PX4 will climb to, above home (its default 2.5 m if unanswered)
    v.master.mav.param_request_read_send(v.master.target_system, v.master.target_component, b"MIS_TAKEOFF_ALT", -1)
    v.spin(2.0, lambda: "MIS_TAKEOFF_ALT" in v.params)
    takeoff_alt = v.params.get("MIS_TAKEOFF_ALT", 2.5)
    summary["takeoff_alt_m"] = takeoff_alt

    # wait until it can arm
    if not v.spin(min(60.0, left()), v.armable):
        return fail("the vehicle never became armable (SYS_STATUS without PREARM_CHECK)")
    # arm, take off (MIS_TAKEOFF_ALT above home), wait for Hold there. A check that fails only
    # for a moment after the pre-arm bit ("Yaw estimate error" on a fresh boot) refuses once:
    # tried again for up to 10 s, as a pilot would
    arm_deadline = time.monotonic() + min(10.0, left())
    while (result := v.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0)) != M.MAV_RESULT_ACCEPTED:
        if result not in (M.MAV_RESULT_DENIED, M.MAV_RESULT_TEMPORARILY_REJECTED, M.MAV_RESULT_FAILED) \
                or time.monotonic() >= arm_deadline:
            return fail("arming refused" + (f": {v.statustexts[-1]}" if v.statustexts else ""))
        v.spin(1.0)
    if not v.spin(3.0, v.armed):
        return fail("not armed")
    if v.command(M.MAV_CMD_NAV_TAKEOFF) != M.MAV_RESULT_ACCEPTED:
        return fail("takeoff refused")
    v.spin(3.0, lambda: v.mode() == (PX4_AUTO, PX4_AUTO_TAKEOFF))
    if not v.spin(min(30.0, left()), lambda: v.mode() == (PX4_AUTO, PX4_AUTO_LOITER) and v.position is not None
                  and v.relative_alt_m is not None and v.relative_alt_m >= 0.9 * takeoff_alt
                  and abs(v.position.vz) < 0.2):
        return fail(f"takeoff did not complete (height above home {v.relative_alt_m} m, "
                    f"target {takeoff_alt:g} m)")
    p = v.position
    summary["takeoff_relative_alt_m"] = round(v.relative_alt_m, 2)
    log(f"took off: {v.relative_alt_m:.2f} m above home (local z = {p.z:.2f} m)")

    # stream setpoints (first at the current position), then OFFBOARD
    v.setpoint = (p.x, p.y, p.z, math.radians(args.yaw))
    v.spin(0.5)
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
    result = v.command(M.MAV_CMD_DO_SET_MODE, base, PX4_OFFBOARD, 0)
    if result != M.MAV_RESULT_ACCEPTED:
        return fail(f"OFFBOARD refused (result {result})")
    if not v.spin(3.0, lambda: v.mode() == (PX4_OFFBOARD, 0)):
        return fail("heartbeat never showed OFFBOARD")
    summary["offboard_entered"] = True
    n_before, t_stream0 = len(v.sent_times), time.monotonic()

    n, e, d = args.target
    v.setpoint = (n, e, d, math.radians(args.yaw))
    log(f"offboard: flying to N {n} E {e} D {d}")
    in_radius_since = []

    def arrived() -> bool:
        if v.mode() != (PX4_OFFBOARD, 0):
            raise RuntimeError(f"left OFFBOARD (custom_mode {v.heartbeat.custom_mode:#x})")
        now = time.monotonic()
        if v.distance_to(n, e, d) < args.tolerance:
            if not in_radius_since:
                in_radius_since.append(now)
            return now - in_radius_since[0] >= args.hold
        in_radius_since.clear()
        return False

    try:
        reached = v.spin(min(60.0, left()), arrived)
    except RuntimeError as err:
        return fail(str(err))
    sent = v.sent_times[n_before:]
    if len(sent) > 1:
        summary["setpoint_rate_hz"] = round((len(sent) - 1) / (sent[-1] - sent[0]), 1)
    summary["final_error_m"] = round(v.distance_to(n, e, d), 3)
    summary["offboard_s"] = round(time.monotonic() - t_stream0, 2)
    if not reached:
        return fail(f"target not reached (error {summary['final_error_m']} m)")
    summary["reached"] = True
    log(f"reached the target, error {summary['final_error_m']} m")

    # leave offboard for Hold first (as MAVSDK's offboard.stop() does): PX4 returns to the mode
    # the user chose last once it disarms after a landing, and a vehicle left in OFFBOARD with
    # no setpoints refuses the next arming
    result = v.command(M.MAV_CMD_DO_SET_MODE, base, PX4_AUTO, PX4_AUTO_LOITER)
    if result != M.MAV_RESULT_ACCEPTED or not v.spin(3.0, lambda: v.mode() == (PX4_AUTO, PX4_AUTO_LOITER)):
        return fail(f"Hold refused (result {result}, mode {v.mode()})")
    v.setpoint = None

    # land and wait for the auto-disarm
    if v.command(M.MAV_CMD_NAV_LAND) != M.MAV_RESULT_ACCEPTED:
        return fail("land refused")
    v.spin(2.0, lambda: v.mode() == (PX4_AUTO, PX4_AUTO_LAND))
    if not v.spin(min(60.0, left()), lambda: not v.armed()):
        return fail("did not disarm after landing")
    v.spin(1.5)  # the heartbeat after the disarm: the mode it is left in
    summary["disarmed"] = True
    summary["final_mode"] = list(v.mode())
    summary["landed_position_ned"] = [round(x, 2) for x in (v.position.x, v.position.y, v.position.z)]
    summary["elapsed_s"] = round(time.monotonic() - t0, 2)
    summary["ok"] = True
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
