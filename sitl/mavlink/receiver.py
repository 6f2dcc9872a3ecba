"""The SITL's MAVLink receiver, as PX4's ``mavlink_receiver.cpp``: what each incoming message
does, and the commands the MAVLink module answers itself (the rest go to
:meth:`sitl.px4.commander.Autopilot.command`). A mixin of :class:`sitl.mavlink.main.SitlServer`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Optional

from pymavlink.dialects.v20 import common as mavlink

from mavquad.frames import ned_from_geodetic
from sitl.mavlink.parameters import MavlinkParameters
from sitl.mavlink.streams import (_BUILDERS, _ZERO3, NEED_ATTITUDE, STREAM_SETS, _build_autopilot_version, _odometry,
                                  _build_home_position)
from sitl.px4 import commander as ap

if TYPE_CHECKING:
    from sitl.mavlink.main import Link

M = mavlink

# Commands the MAVLink module answers itself (mavlink_receiver.cpp); these also accept
# target_system 0 for the two capability requests.
TARGET_SYSTEM_ZERO_OK = {M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_REQUEST_PROTOCOL_VERSION}
STATUSTEXT_REJECT_INTERVAL_S = 5.0  # at most one "setpoint rejected" STATUSTEXT per link per 5 s


class MavlinkReceiver:
    """Input: the message handlers (``_on_*``) and the command handlers (``_cmd_*``)."""

    # ------------------------------------------------------------------ input

    def _handle(self, link: Link, msg) -> None:
        mtype = msg.get_type()
        handler = _HANDLERS.get(mtype)
        if handler is None:
            if mtype == "BAD_DATA":
                reason = getattr(msg, "reason", "")
                if "signature" in reason:
                    self.stats["unsigned_rejected"] += 1
                elif "CRC" in reason or "crc" in reason:
                    self.stats["bad_crc"] += 1
                elif "unknown" in reason.lower():
                    self.stats["unknown_message"] += 1
                else:
                    self.stats["bad_data"] += 1
                return
            if mtype.startswith("UNKNOWN_"):  # pymavlink's MAVLink_unknown: a valid frame, unknown id
                self.stats["unknown_message"] += 1
                return
        self.stats["rx_packets"] += 1
        cfg = self.config
        if msg.get_srcSystem() == cfg.system_id and msg.get_srcComponent() == cfg.component_id:
            return  # our own packets echoed back
        if handler is None:
            if mtype not in ("SYSTEM_TIME", "REQUEST_DATA_STREAM", "RADIO_STATUS"):
                self.stats["unhandled"] += 1
            return
        handler(self, link, msg)

    def _for_us(self, target_system: int, target_component: int) -> bool:
        cfg = self.config
        return target_system in (0, cfg.system_id) and target_component in (0, cfg.component_id)

    def _on_command_long(self, link: Link, msg) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(link, msg, msg.command, p, None)

    def _on_command_int(self, link: Link, msg) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(link, msg, msg.command, p, msg.frame)

    def _command(self, link: Link, msg, command: int, p: tuple, frame_int: Optional[int]) -> None:
        self.stats["commands"] += 1
        cfg = self.config
        ts, tc = msg.target_system, msg.target_component
        ok = ts == cfg.system_id or (ts == 0 and command in TARGET_SYSTEM_ZERO_OK)
        if not (ok and tc in (0, cfg.component_id)):
            self.stats["wrong_target"] += 1
            self._ack(link, msg, command, ap.FAILED)
            return
        t = self.vehicle.t_s
        if command == M.MAV_CMD_DO_REPOSITION or command == M.MAV_CMD_NAV_TAKEOFF:
            p = self._global_params(command, p, frame_int)
        handler = _MAVLINK_COMMANDS.get(command)
        if handler is not None:
            result = handler(self, link, msg, p)
            if result is not None:
                self._ack(link, msg, command, result)
            return
        if command in ap.AUTOPILOT_COMMANDS:
            result = self.autopilot.command(t, command, p)
        else:
            result = ap.UNSUPPORTED
        self._ack(link, msg, command, result)
        self._after_autopilot()

    def _global_params(self, command: int, p: tuple, frame_int: Optional[int]) -> tuple:
        """Global coordinates of DO_REPOSITION / NAV_TAKEOFF into the autopilot's terms."""
        home = self.vehicle.home
        lat, lon, alt = p[4], p[5], p[6]
        if frame_int is not None:
            lat, lon = lat * 1e-7, lon * 1e-7
            if frame_int in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) and math.isfinite(alt):
                alt = alt + home[2]
        if command == M.MAV_CMD_NAV_TAKEOFF:
            return p[:6] + (alt,)
        hx, hy, hz = self.vehicle.home_local_ned  # into the local frame, where home is not the origin
        north = east = math.nan
        if math.isfinite(lat) and math.isfinite(lon) and (lat != 0.0 or lon != 0.0):
            north, east = ned_from_geodetic(lat, lon, home[0], home[1])
            north, east = north + hx, east + hy
        down = hz - (alt - home[2]) if math.isfinite(alt) else math.nan
        return p[:4] + (north, east, down)

    def _ack(self, link: Link, msg, command: int, result: int) -> None:
        link.send(link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _after_autopilot(self) -> None:
        """Send what the autopilot said. No heartbeat here: PX4 heartbeats strictly at 1 Hz, a
        mode change shows in the next one."""
        a = self.autopilot
        if a.statustexts:
            for sev, text in a.statustexts:
                self.send_statustext(sev, text)
            a.statustexts.clear()

    # commands answered by the MAVLink module (return the result, or None if already acked)

    def _cmd_request_message(self, link: Link, msg, p: tuple):
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        builder = _BUILDERS.get(msg_id)
        if builder is None:
            return ap.DENIED
        # the message, then the ACK: PX4's receiver sends it while handling the command (measured:
        # AUTOPILOT_VERSION arrives before the COMMAND_ACK)
        link.send(builder(self, link, self.vehicle.telemetry()))
        self._ack(link, msg, M.MAV_CMD_REQUEST_MESSAGE, ap.ACCEPTED)
        return None

    def _cmd_autopilot_capabilities(self, link: Link, msg, p: tuple):
        link.send(_build_autopilot_version(self, link, None))
        self._ack(link, msg, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, ap.ACCEPTED)
        return None

    def _cmd_home(self, link: Link, msg, p: tuple):
        link.send(_build_home_position(self, link, None))
        self._ack(link, msg, M.MAV_CMD_GET_HOME_POSITION, ap.ACCEPTED)
        return None

    def _cmd_set_message_interval(self, link: Link, msg, p: tuple):
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return ap.DENIED
        msg_id, interval_us = int(p[0]), p[1]
        if msg_id not in _BUILDERS or msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return ap.FAILED
        if interval_us < 0:
            link.intervals.pop(msg_id, None)
        elif interval_us == 0:
            default = STREAM_SETS[link.config.mode].get(msg_id)
            if default is None:
                link.intervals.pop(msg_id, None)
            else:
                link.intervals[msg_id] = 1.0 / default
        else:
            link.intervals[msg_id] = max(interval_us * 1e-6, 1e-3)
        t = self.vehicle.t_s
        link.next_due[msg_id] = max(t, self.autopilot.attitude_valid_at_s()) if msg_id in NEED_ATTITUDE else t
        link.next_any_due = t
        return ap.ACCEPTED

    def _cmd_get_message_interval(self, link: Link, msg, p: tuple):
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id not in _BUILDERS:
            return ap.DENIED
        interval = link.intervals.get(msg_id)
        us = 1_000_000 if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT else (-1 if interval is None else int(interval * 1e6))
        link.send(link.mav.message_interval_encode(msg_id, us))
        self._ack(link, msg, M.MAV_CMD_GET_MESSAGE_INTERVAL, ap.ACCEPTED)
        return None

    def _cmd_reboot(self, link: Link, msg, p: tuple):
        action = int(p[0]) if math.isfinite(p[0]) else -1
        if action == 0:
            return ap.ACCEPTED
        if action not in (1, 3):  # param1: 1 reboot, 3 reboot to bootloader (no enum in common.xml)
            return ap.UNSUPPORTED
        if self.autopilot.armed:
            return ap.DENIED
        self._ack(link, msg, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, ap.ACCEPTED)
        self.vehicle.autopilot.reset()
        self.autopilot.boot_s = self.vehicle.t_s  # readiness starts over
        self.send_statustext(M.MAV_SEVERITY_INFO, "Rebooting: autopilot state reset")
        self._after_autopilot()
        return None

    def _cmd_protocol_version(self, link: Link, msg, p: tuple):
        return ap.ACCEPTED  # PROTOCOL_VERSION (300) is not in pymavlink's common dialect

    # setpoints and other messages

    def _on_set_attitude_target(self, link: Link, msg) -> None:
        cfg = self.config
        if not (msg.target_system in (0, cfg.system_id) and msg.target_component in (0, cfg.component_id)):
            self.stats["wrong_target"] += 1  # not _for_us: this runs at the control rate
            return
        self.stats["setpoints"] += 1
        if cfg.clock == "lockstep" and self._lockstep_repeat(link, msg.time_boot_ms):
            return
        a = self.autopilot
        if a.params["MAV_FWDEXTSP"]:
            # q and thrust_body as decoded (lists): set_attitude_target only reads them
            why = a.set_attitude_target(
                self.vehicle.t_s, msg.type_mask, msg.q,
                (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust,
                getattr(msg, "thrust_body", _ZERO3))
            if why:
                self._setpoint_rejected(link, why)
        if cfg.clock == "lockstep":
            self._lockstep_advance(link)

    def _on_set_position_target_local_ned(self, link: Link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats["wrong_target"] += 1
            return
        self.stats["setpoints"] += 1
        if self.config.clock == "lockstep" and self._lockstep_repeat(link, msg.time_boot_ms):
            return
        if self.autopilot.params["MAV_FWDEXTSP"]:
            why = self.autopilot.set_position_target_local_ned(
                self.vehicle.t_s, msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate)
            if why:
                self._setpoint_rejected(link, why)
        if self.config.clock == "lockstep":
            self._lockstep_advance(link)

    def _lockstep_repeat(self, link: Link, time_boot_ms: int) -> bool:
        """Lockstep over a network link: a setpoint stamped with the same (non-zero) vehicle time
        as the one that made this link's last step is that step asked again (its ODOMETRY was
        lost, or late, on a lossy link): the step's ODOMETRY is sent again and the vehicle does not
        advance, so a client's resend never makes a step longer. A client stamps each setpoint with
        the time of the last ODOMETRY it read, as the bridge does; one that stamps nothing (0), and
        the in-process loopback (nothing is lost there), step at every setpoint. (Steps of at
        least 1 ms only: the stamp is in milliseconds.)"""
        cfg = self.config
        if (time_boot_ms and link.last_step_ms == time_boot_ms and link._kind != "loopback"
                and cfg.lockstep_step_s >= 0.001 and (cfg.lockstep_idle_step_s or 1.0) >= 0.001):
            self.stats["lockstep_repeats"] += 1
            est = self.vehicle.estimate
            link.send(_odometry(self, link, est.position_ned, est.velocity_ned, est.q_ned_frd, est.rates_frd))
            return True
        link.last_step_ms = time_boot_ms
        return False

    def _setpoint_rejected(self, link: Link, why: str) -> None:
        self.stats["setpoints_rejected"] += 1
        self._warn_limited(link, f"Setpoint rejected: {why}")

    def _warn_limited(self, link: Link, text: str) -> None:
        """A warning STATUSTEXT to ``link``, at most one per STATUSTEXT_REJECT_INTERVAL_S."""
        t = self.vehicle.t_s
        if link.gcs_seen and t - link.last_reject_text_s >= STATUSTEXT_REJECT_INTERVAL_S:
            link.last_reject_text_s = t
            self._statustext(link, M.MAV_SEVERITY_WARNING, text)

    def _on_heartbeat(self, link: Link, msg) -> None:
        if msg.type == M.MAV_TYPE_GCS and not link.gcs_seen:
            link.gcs_seen = True
            while link.pending_texts:
                self._statustext(link, *link.pending_texts.popleft())

    def _on_set_mode(self, link: Link, msg) -> None:
        """SET_MODE (11): PX4 turns it into DO_SET_MODE and answers with COMMAND_ACK(176)."""
        if msg.target_system not in (0, self.config.system_id):
            self.stats["wrong_target"] += 1
            return
        main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
        result = self.autopilot.set_mode(self.vehicle.t_s, msg.base_mode, main, sub)
        self._ack(link, msg, M.MAV_CMD_DO_SET_MODE, result)
        self._after_autopilot()

    def _on_manual_control(self, link: Link, msg) -> None:
        if msg.target != self.config.system_id:
            self.stats["wrong_target"] += 1
            return
        self.autopilot.manual_control(self.vehicle.t_s, msg.x, msg.y, msg.z, msg.r)

    def _on_ping(self, link: Link, msg) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            link.send(link.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_timesync(self, link: Link, msg) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock (ns) and echo theirs
            link.send(link.mav.timesync_encode(self.vehicle.t_us * 1000, msg.ts1))

    def _on_odometry(self, link: Link, msg) -> None:
        """ODOMETRY from a companion: PX4's mavlink_receiver publishes MAV_ESTIMATOR_TYPE_VISION /
        VIO / NAIVE / UNKNOWN as vehicle_visual_odometry (MOCAP goes to vehicle_mocap_odometry,
        which EKF2 does not read); the pose in MAV_FRAME_LOCAL_NED or LOCAL_FRD. A usable one is
        counted and, when EKF2's parameters select vision, followed by the estimate."""
        ok_frame = msg.frame_id in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD)
        vision = msg.estimator_type in (M.MAV_ESTIMATOR_TYPE_UNKNOWN, M.MAV_ESTIMATOR_TYPE_NAIVE,
                                        M.MAV_ESTIMATOR_TYPE_VISION, M.MAV_ESTIMATOR_TYPE_VIO)
        pos = (msg.x, msg.y, msg.z)
        if not (ok_frame and vision and all(math.isfinite(v) for v in pos)):
            self.stats["odometry_rejected"] += 1
            return
        self.stats["vision_odometry"] += 1
        params = self.autopilot.params
        if (int(params["EKF2_EV_CTRL"]) & 3 == 3 and int(params["EKF2_HGT_REF"]) == 3
                and not int(params["EKF2_GPS_CTRL"]) & 7):
            self.vehicle.vision_pose(pos)


_MAVLINK_COMMANDS = {
    M.MAV_CMD_REQUEST_MESSAGE: MavlinkReceiver._cmd_request_message,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MavlinkReceiver._cmd_autopilot_capabilities,
    M.MAV_CMD_REQUEST_PROTOCOL_VERSION: MavlinkReceiver._cmd_protocol_version,
    M.MAV_CMD_GET_HOME_POSITION: MavlinkReceiver._cmd_home,
    M.MAV_CMD_SET_MESSAGE_INTERVAL: MavlinkReceiver._cmd_set_message_interval,
    M.MAV_CMD_GET_MESSAGE_INTERVAL: MavlinkReceiver._cmd_get_message_interval,
    M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: MavlinkReceiver._cmd_reboot,
}

_HANDLERS = {
    "HEARTBEAT": MavlinkReceiver._on_heartbeat,
    "COMMAND_LONG": MavlinkReceiver._on_command_long,
    "COMMAND_INT": MavlinkReceiver._on_command_int,
    "SET_ATTITUDE_TARGET": MavlinkReceiver._on_set_attitude_target,
    "SET_POSITION_TARGET_LOCAL_NED": MavlinkReceiver._on_set_position_target_local_ned,
    "SET_MODE": MavlinkReceiver._on_set_mode,
    "MANUAL_CONTROL": MavlinkReceiver._on_manual_control,
    "PING": MavlinkReceiver._on_ping,
    "TIMESYNC": MavlinkReceiver._on_timesync,
    "ODOMETRY": MavlinkReceiver._on_odometry,
    "PARAM_REQUEST_LIST": MavlinkParameters._on_param_request_list,
    "PARAM_REQUEST_READ": MavlinkParameters._on_param_request_read,
    "PARAM_SET": MavlinkParameters._on_param_set,
}
