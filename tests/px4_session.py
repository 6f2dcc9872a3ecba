"""One scripted pymavlink session against a PX4 (real or the built-in SITL): the differential test's probe.

``session(url, gcs_url)`` connects as MAVSDK does (HEARTBEAT as MAV_TYPE_GCS at 1 Hz), then, on a
vehicle booted moments before: tries to arm once a second until the autopilot accepts (what it
says meanwhile, HEARTBEAT system_status, when each message starts); on the ground: parameters,
SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, DO_SET_MODE OFFBOARD / LAND / HOLD disarmed without
setpoints; then arms, takes off with NAV_TAKEOFF, tries OFFBOARD without and with a setpoint
stream, flies a metre north in LOCAL_NED, stops the stream (offboard loss), and lands with LAND
while streaming. Meanwhile a second client on the GCS port heartbeats as an onboard controller
(type 18) and counts the STATUSTEXTs it gets. Returns a transcript of plain numbers (JSON-able).

Run as a script (``python tests/px4_session.py URL GCS_URL``) it prints the transcript as JSON:
the real PX4 runs in a private network namespace, and the session must run inside it.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":
    mavutil.set_dialect("common")
M = mavutil.mavlink

HOLD, LAND, TAKEOFF, OFFBOARD, POSCTL = (4, 3), (4, 6), (4, 2), (6, 0), (3, 0)
ARM_TIMEOUT_S = 100.0  # a cold PX4 SIH boot takes about 40 s


def _mode(hb) -> tuple:
    return ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF)


class _Quiet:
    """The type-18 listener on the GCS port: heartbeats as an onboard controller, counts STATUSTEXTs."""

    def __init__(self, url: str) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=246, source_component=191)
        self.statustexts = 0
        self.heartbeats = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_hb >= 1.0:
                self.conn.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                last_hb = now
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":
                self.statustexts += 1
            elif m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                self.heartbeats += 1

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()
        return {"statustexts": self.statustexts, "heartbeats": self.heartbeats}


class Session:
    def __init__(self, url: str) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=245, source_component=190)
        self.mav = self.conn.mav
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        self.first_seen: dict = {}
        self.first_seen_boot: dict = {}
        self.counts: dict = {}
        self.count_from: float | None = None  # rates counted from here (after ready)
        self.rate_counts: dict = {}
        self.texts: list = []
        self.heartbeats: list = []  # (t, system_status, main, sub, armed)
        self.last: dict = {}
        self.hb = None
        self._last_hb_sent = -math.inf
        self._stream = None
        self._stream_stop = threading.Event()
        self.last_setpoint_t = None
        self.order_probe = None  # a list: the types received, in order
        self.setpoint = None

    def t(self) -> float:
        return time.monotonic() - self.t0

    def send(self, msg) -> None:
        with self.lock:
            self.mav.send(msg)

    def pump(self, timeout: float = 0.05):
        now = self.t()
        if now - self._last_hb_sent >= 1.0:  # as MAVSDK: a GCS heartbeat at 1 Hz
            self._last_hb_sent = now
            self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is None:
            return None
        ty = m.get_type()
        if ty == "BAD_DATA" or m.get_srcSystem() != 1:
            return None
        t = self.t()
        if ty not in self.first_seen:
            self.first_seen[ty] = round(t, 3)
            boot_ms = getattr(m, "time_boot_ms", None)
            if boot_ms is not None:  # the vehicle's clock: from its boot, whenever we started
                self.first_seen_boot[ty] = round(boot_ms / 1000.0, 3)
        self.counts[ty] = self.counts.get(ty, 0) + 1
        if self.count_from is not None:
            self.rate_counts[ty] = self.rate_counts.get(ty, 0) + 1
        self.last[ty] = m
        if self.order_probe is not None:
            self.order_probe.append(ty)
        if ty == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.hb = m
            self.heartbeats.append((round(t, 3), m.system_status, *_mode(m), bool(m.base_mode & 128)))
        elif ty == "STATUSTEXT":
            self.texts.append((round(t, 3), m.severity, m.text, getattr(m, "id", 0), getattr(m, "chunk_seq", 0)))
        return m

    def wait(self, cond, timeout: float):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.pump(0.05)
            if m is not None and cond(m):
                return m
        return None

    def wait_mode(self, mode: tuple, timeout: float):
        """Seconds until the vehicle's heartbeat shows ``mode``, or None."""
        t = self.t()
        m = self.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and _mode(m) == mode,
                      timeout)
        return None if m is None else round(self.t() - t, 3)

    def command(self, command: int, *p: float, timeout: float = 1.5):
        """COMMAND_LONG; (result, seconds to the ACK) or (None, None)."""
        p = list(p) + [0.0] * (7 - len(p))
        t = self.t()
        self.send(self.mav.command_long_encode(1, 1, command, 0, *p))
        m = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout)
        return (None, None) if m is None else (m.result, round(self.t() - t, 3))

    def set_mode(self, mode: tuple) -> dict:
        armed = bool(self.hb and self.hb.base_mode & 128)
        result, ack_s = self.command(M.MAV_CMD_DO_SET_MODE, 1 | (128 if armed else 0), *mode)
        shown = self.wait_mode(mode, 1.6) if result == 0 else None
        return {"result": result, "ack_s": ack_s, "heartbeat_s": shown}

    def param(self, name: str):
        self.send(self.mav.param_request_read_encode(1, 1, name.encode(), -1))
        m = self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 2.0)
        return None if m is None else round(m.param_value, 4)

    def mean(self, mtype: str, fields, duration: float) -> list:
        sums, n = [0.0] * len(fields), 0
        end = time.monotonic() + duration
        while time.monotonic() < end:
            m = self.pump(0.05)
            if m is not None and m.get_type() == mtype:
                sums = [s + getattr(m, f) for s, f in zip(sums, fields)]
                n += 1
        return [round(s / n, 3) for s in sums] if n else [None] * len(fields)

    # setpoint stream (20 Hz, from a thread; the proof of life PX4 needs for OFFBOARD)
    def stream(self, on: bool) -> None:
        if on and self._stream is None:
            self._stream_stop.clear()
            self._stream = threading.Thread(target=self._stream_run, daemon=True)
            self._stream.start()
        elif not on and self._stream is not None:
            self._stream_stop.set()
            self._stream.join(2.0)
            self._stream = None

    def _stream_run(self) -> None:
        while not self._stream_stop.is_set():
            x, y, z = self.setpoint
            self.send(self.mav.set_position_target_local_ned_encode(
                int(self.t() * 1000), 1, 1, M.MAV_FRAME_LOCAL_NED, 0b100111111000, x, y, z,
                0, 0, 0, 0, 0, 0, 0, 0))
            self.last_setpoint_t = self.t()
            self._stream_stop.wait(0.05)


LISTENING = "px4_session: listening"  # on stderr once both links are bound (the script's readiness)


def session(url: str, gcs_url: str | None = None, on_listening=None) -> dict:
    s = Session(url)
    quiet = _Quiet(gcs_url) if gcs_url else None
    if on_listening is not None:
        on_listening()
    out: dict = {"url": url}
    try:
        return _script(s, out)
    finally:
        s.stream(False)
        if quiet is not None:
            out["type18_link"] = quiet.stop()
        s.conn.close()


def _script(s: Session, out: dict) -> dict:
    if s.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 20.0) is None:
        raise RuntimeError("no HEARTBEAT from the vehicle in 20 s")

    # --- readiness: arm once a second until accepted
    attempts = []
    ready_s = None
    next_try = 0.0
    while s.t() < ARM_TIMEOUT_S:
        if s.t() >= next_try:
            next_try = s.t() + 1.0
            result, _ = s.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.9)
            attempts.append((round(s.t(), 3), result))
            if result == M.MAV_RESULT_ACCEPTED:
                ready_s = s.t()
                break
        s.pump(0.05)
    out["arm_attempts"] = attempts
    out["ready_s"] = None if ready_s is None else round(ready_s, 3)
    lpos = s.last.get("LOCAL_POSITION_NED")
    out["ready_boot_s"] = None if ready_s is None or lpos is None else round(lpos.time_boot_ms / 1000.0, 3)
    if ready_s is None:
        return out
    out["texts_before_ready"] = [tx for tx in s.texts if tx[0] <= ready_s]
    out["disarm"] = s.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)[0]
    s.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and not m.base_mode & 128, 2.0)
    s.count_from = s.t()
    out["texts_on_arm"] = [tx for tx in s.texts if tx[0] > ready_s]

    # --- on the ground, disarmed
    out["params"] = {n: s.param(n) for n in ("COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "COM_OBL_RC_ACT", "MAV_TYPE")}
    acks = out["acks"] = {}
    acks["set_message_interval"] = s.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                                             20000)[0]
    before = s.counts.get("AUTOPILOT_VERSION", 0)
    order = []
    s.order_probe = order
    acks["request_message_autopilot_version"] = s.command(M.MAV_CMD_REQUEST_MESSAGE,
                                                          M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)[0]
    if s.counts.get("AUTOPILOT_VERSION", 0) == before:  # not before the ACK: maybe after it
        s.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", 1.0)
    s.order_probe = None
    out["autopilot_version_received"] = s.counts.get("AUTOPILOT_VERSION", 0) > before
    out["request_message_order"] = [ty for ty in order if ty in ("AUTOPILOT_VERSION", "COMMAND_ACK")][:2]
    acks["request_message_home_position"] = s.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)[0]
    ground = out["ground"] = {}
    ground["local_ned"] = s.mean("LOCAL_POSITION_NED", ("x", "y", "z"), 1.0)
    ground["odometry"] = s.mean("ODOMETRY", ("x", "y", "z", "frame_id", "child_frame_id"), 1.0)
    ground["home_xyz"] = s.mean("HOME_POSITION", ("x", "y", "z"), 2.2)
    ground["relative_alt_m"] = (lambda v: None if v is None else round(v / 1000.0, 3))(
        s.mean("GLOBAL_POSITION_INT", ("relative_alt",), 1.0)[0])
    modes = out["modes"] = {}
    modes["offboard_disarmed_no_setpoints"] = s.set_mode(OFFBOARD)
    modes["land_disarmed"] = s.set_mode(LAND)
    modes["hold_disarmed"] = s.set_mode(HOLD)
    out["heartbeat_mode_on_ground"] = list(_mode(s.hb))

    # --- take off
    acks["arm_ready"] = s.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0]
    t_takeoff = s.t()
    # all NaN: MIS_TAKEOFF_ALT above home, where PX4 puts home when arming (it moved 0.2-0.75 m in z
    # at arming on real boots, so an AMSL altitude from the home seen before arming is not that)
    acks["nav_takeoff"] = s.command(M.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))[0]
    modes["takeoff_shown_s"] = s.wait_mode(TAKEOFF, 1.6)
    done = s.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and _mode(m) == HOLD, 25.0)
    takeoff = out["takeoff"] = {"hold_after_s": None if done is None else round(s.t() - t_takeoff, 3)}
    s.mean("LOCAL_POSITION_NED", ("z",), 1.0)  # settle
    takeoff["local_ned"] = s.mean("LOCAL_POSITION_NED", ("x", "y", "z"), 1.0)
    rel = s.mean("GLOBAL_POSITION_INT", ("relative_alt",), 1.0)[0]
    takeoff["relative_alt_m"] = None if rel is None else round(rel / 1000.0, 3)
    takeoff["home_z"] = s.last["HOME_POSITION"].z if "HOME_POSITION" in s.last else None

    # --- offboard: without, then with a setpoint stream
    modes["offboard_armed_no_setpoints"] = s.set_mode(OFFBOARD)
    if s.hb is not None and _mode(s.hb) != HOLD:
        s.set_mode(HOLD)
    x, y, z = takeoff["local_ned"]
    s.setpoint = (x, y, z)
    s.stream(True)
    s.wait(lambda m: False, 1.0)
    modes["offboard_with_setpoints"] = s.set_mode(OFFBOARD)
    s.setpoint = (x + 1.0, y, z)
    s.wait(lambda m: False, 4.0)
    out["offboard_target"] = [x + 1.0, y, z]
    out["offboard_reached"] = s.mean("LOCAL_POSITION_NED", ("x", "y", "z"), 1.0)

    # --- offboard loss: stop the stream
    s.stream(False)
    t_last = s.last_setpoint_t
    left = s.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and _mode(m) != OFFBOARD,
                  6.0)
    out["offboard_loss"] = {"after_s": None if left is None else round(s.t() - t_last, 3),
                            "mode": None if left is None else list(_mode(left))}
    modes["hold_after_loss"] = s.set_mode(HOLD)

    # --- land with the stream running
    s.setpoint = tuple(s.mean("LOCAL_POSITION_NED", ("x", "y", "z"), 0.5))
    s.stream(True)
    s.wait(lambda m: False, 0.5)
    modes["land_with_setpoints"] = s.set_mode(LAND)
    s.stream(False)
    t_land = s.t()
    disarmed = s.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                      and not m.base_mode & 128, 30.0)
    out["land"] = {"disarmed_after_s": None if disarmed is None else round(s.t() - t_land, 3),
                   "local_ned": s.mean("LOCAL_POSITION_NED", ("x", "y", "z"), 0.5)}

    span = s.t() - s.count_from
    out["rates_hz"] = {k: round(v / span, 2) for k, v in sorted(s.rate_counts.items())}
    out["rate_window_s"] = round(span, 1)
    out["first_seen_s"] = s.first_seen
    out["first_seen_boot_s"] = s.first_seen_boot
    out["counts"] = s.counts
    out["heartbeats"] = s.heartbeats
    out["texts"] = s.texts
    return out


if __name__ == "__main__":
    url = sys.argv[1]
    gcs = sys.argv[2] if len(sys.argv) > 2 else None
    json.dump(session(url, gcs, on_listening=lambda: print(LISTENING, file=sys.stderr, flush=True)), sys.stdout)
    sys.stdout.write("\n")
