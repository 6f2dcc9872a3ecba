"""Link & streams: what telemetry the vehicle is asked for, and whether it comes.

MAVSDK's telemetry plugin's ``set_rate_*`` side: at connect the flavour's streams
(``px4.TELEMETRY_STREAMS`` / ``ardupilot.TELEMETRY_STREAMS``), the simulator's ground truth, the
motor outputs, and — in lockstep, where the per-step ODOMETRY carries the state — the streams
that repeat it switched off; before arming what a controller's ``telemetry_needs`` add, and the
wait until the vehicle has a state and a home. The messages themselves are decoded in one place,
``mavquad/link/telemetry.py``, as they arrive on the link (``mavquad/link/connection.py``).
"""

from __future__ import annotations

import logging
import math
from typing import Optional

from mavquad.link import ardupilot, px4
from mavquad.link.connection import RESULT_NAMES, LinkError, LinkLost
from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("mavquad.offboard")

#: Streams a lockstep run can do without (state from ODOMETRY, landed state from
#: EXTENDED_SYS_STATE, acceleration from HIGHRES_IMU stay): ATTITUDE, ATTITUDE_QUATERNION,
#: LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_RAW_INT, ALTITUDE, ATTITUDE_TARGET,
#: POSITION_TARGET_LOCAL_NED, VFR_HUD, SYSTEM_TIME, GPS_GLOBAL_ORIGIN, SCALED_PRESSURE.
TRIMMED_STREAMS = tuple(getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in (
    "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "ALTITUDE",
    "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "VFR_HUD", "SYSTEM_TIME", "GPS_GLOBAL_ORIGIN",
    "SCALED_PRESSURE"))
#: Trimmed too before arming when the controller does not need the acceleration (telemetry_needs).
HIGHRES_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
SERVO_OUTPUT_RAW = mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
MAV_CMD_SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
#: What every State has; ``telemetry_needs`` beyond these are asked for and waited for.
BASIC_STATE = frozenset({"position", "velocity", "attitude", "body_rates"})


class LinkStreams:
    """The telemetry streams of one :class:`~mavquad.offboard.Offboard`'s vehicle (``ob``: its link,
    flavour, clock and waits; its external position source, whose relay sets the truth's rate)."""

    def __init__(self, ob, trim_streams: bool, servo_output_hz: Optional[float], truth: bool) -> None:
        # SERVO_OUTPUT_RAW rate to ask for (PX4 streams 10 Hz on the onboard link): the motor
        # forces of the record and the tlog, e.g. the control rate for a chattering index.
        if servo_output_hz is not None and not (math.isfinite(servo_output_hz) and 0 < servo_output_hz <= 1000):
            raise ValueError(f"servo_output_hz must be in (0, 1000], got {servo_output_hz!r}")
        self._ob = ob
        self.trim_streams = trim_streams
        self.servo_output_hz = servo_output_hz
        #: ask the vehicle for its simulator's ground truth (``px4.TRUTH_STREAMS`` /
        #: ``ardupilot.TRUTH_STREAMS``): logged in the tlog, judged after the flight, never flown on
        self.ask_truth = truth
        self.truth_request: Optional[str] = None  # how the request went ("accepted", a refusal, ...)
        #: message id -> rate [Hz] asked for, and what arrived (``check_streams``)
        self.requested_streams: dict = {}
        self.stream_rates_hz: dict = {}

    def request_at_connect(self) -> None:
        """The flavour known: its telemetry streams (PX4 in lockstep streams what the bridge needs
        unasked), the trimmed ones off, the simulator's truth and the motor outputs asked for."""
        ob = self._ob
        if ob.flavour == "px4":
            if not ob.lockstep:
                self.request(px4.TELEMETRY_STREAMS)
        else:
            self.request(ardupilot.TELEMETRY_STREAMS)
        if self.trim_streams and ob.lockstep:
            # The state comes from the per-step ODOMETRY: switch off the streams that repeat it
            # (a lockstep run is as fast as the messages it has to parse).
            for msg_id in TRIMMED_STREAMS:
                ob._run_lockstep(lambda link, m=msg_id: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, m, -1))
        if self.ask_truth:
            self._request_truth()
        if self.servo_output_hz is not None:
            result = ob._run_lockstep(
                lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, SERVO_OUTPUT_RAW, 1e6 / self.servo_output_hz))
            if result != MAV_RESULT_ACCEPTED:
                log.warning("the autopilot refused SERVO_OUTPUT_RAW at %g Hz (MAV_RESULT %s)", self.servo_output_hz,
                            result)

    def request(self, streams: dict) -> None:
        """Ask for each message id of ``streams`` at its rate [Hz]; a refusal or a lost answer is
        warned about (what arrives is checked anyway, ``check_streams``), a lost link is not."""
        ob = self._ob
        self.requested_streams.update(streams)
        for msg_id, rate_hz in streams.items():
            try:
                result = ob._run_lockstep(
                    lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz, retries=5))
            except LinkLost:
                raise
            except LinkError as e:  # a lost ACK on a lossy link: what arrives is checked anyway (check_streams)
                log.warning("no answer to the request for message %d at %g Hz: %s", msg_id, rate_hz, e)
                continue
            if result != MAV_RESULT_ACCEPTED:
                log.warning("the autopilot refused message %d at %g Hz (MAV_RESULT %s)", msg_id, rate_hz,
                            RESULT_NAMES.get(result, result))

    def _request_truth(self) -> None:
        """Ask a simulator for its ground truth. A real vehicle refuses or sends nothing: not an
        error (``truth_request`` says how it went; the tlog shows whether any came)."""
        ob = self._ob
        for msg_id, rate_hz in ob._ap.TRUTH_STREAMS.items():
            ext = ob.external_feed.external
            if ext is not None and ext.relay is not None:
                rate_hz = max(rate_hz, ext.rate_hz)  # the relay forwards no faster than the truth comes
            try:
                result = ob._run_lockstep(
                    lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz, retries=3))
            except LinkLost:
                raise
            except LinkError as e:
                self.truth_request = f"no answer ({e})"
                continue
            self.truth_request = "accepted" if result == MAV_RESULT_ACCEPTED else \
                f"refused ({RESULT_NAMES.get(result, result)})"
            log.debug("simulator truth (message %d at %g Hz): %s", msg_id, rate_hz, self.truth_request)

    def require_telemetry(self, controller, timeout_s: float = 3.0) -> None:
        """Before arming: ask for what ``controller.telemetry_needs`` adds to the basic state, and
        refuse (LinkError, nothing armed) if the vehicle does not give it."""
        ob = self._ob
        needs = set(getattr(controller, "telemetry_needs", ())) - BASIC_STATE
        if not ob.lockstep:
            for need in sorted(needs):
                self.request(ob._ap.EXTRA_STREAMS.get(need, {}))
        if self.trim_streams and ob.lockstep and "acceleration" not in needs:
            # nothing reads the IMU from here on: one stream fewer to pack, parse and log
            imu_off = ob._run_lockstep(lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, HIGHRES_IMU, -1))
            if imu_off == MAV_RESULT_ACCEPTED:
                ob.telemetry.specific_force_frd = None  # no stale acceleration in the State
        name = getattr(controller, "name", controller)
        try:
            ob._wait(lambda: not (needs - ob.telemetry.available()), timeout_s, "the controller's telemetry")
        except LinkError:
            missing = needs - ob.telemetry.available()
            raise LinkError(f"controller {name!r} needs {', '.join(sorted(missing))} but the vehicle's telemetry "
                            "gives none (acceleration comes from HIGHRES_IMU, angular acceleration from successive "
                            "body rates); nothing was armed") from None

    def check_streams(self, window_s: float = 1.0) -> dict:
        """What arrives of the streams asked for, over ``window_s``: name -> rate [Hz] (kept in
        ``stream_rates_hz``); a stream below 40 % of its asked rate is warned about."""
        ob = self._ob
        counts = ob.telemetry.counts
        names = {i: mavlink.mavlink_map[i].msgname for i in self.requested_streams if i in mavlink.mavlink_map}
        before = {n: counts.get(n, 0) for n in names.values()}
        start = ob._clock()
        ob._wait_for_time(start + window_s)
        span = ob._clock() - start
        for msg_id, name in names.items():
            rate = (counts.get(name, 0) - before[name]) / span
            self.stream_rates_hz[name] = round(rate, 1)
            asked = self.requested_streams[msg_id]
            if rate < 0.4 * asked:  # PX4 sends ODOMETRY at its estimator rate (~124 Hz) when asked for 250
                log.warning("%s arrives at %.1f Hz (asked for %g Hz)", name, rate, asked)
        log.info("telemetry rates: %s", self.stream_rates_hz)
        return self.stream_rates_hz

    def withdraw_repeated_attitude(self) -> bool:
        """ATTITUDE_QUATERNION was asked for at the control rate because PX4's ODOMETRY may come
        slower (v1.15.2 SIH: its estimator's 124 Hz; the state's attitude and rates then come from
        both). When ``check_streams`` saw ODOMETRY alone at the control rate, every
        ATTITUDE_QUATERNION repeats the attitude and rates of an ODOMETRY of the same instant:
        it goes back to the autopilot's default rate (PX4's onboard link: 50 Hz, still a fallback
        if ODOMETRY stops being usable), one message fewer to read and log per step. True if
        withdrawn."""
        ob = self._ob
        att_q = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
        odometry_hz = self.stream_rates_hz.get("ODOMETRY", 0.0)
        if (ob.flavour != "px4" or ob.lockstep or att_q not in self.requested_streams
                or odometry_hz < 0.9 * ob.rate_hz):
            return False
        try:
            result = ob._run_lockstep(lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, att_q, 0))
        except LinkLost:
            raise
        except LinkError as e:  # it keeps coming at the control rate: more to read, nothing wrong
            log.debug("ATTITUDE_QUATERNION not returned to its default rate: %s", e)
            return False
        if result != MAV_RESULT_ACCEPTED:
            return False
        log.info("ODOMETRY arrives at %.0f Hz: ATTITUDE_QUATERNION back to the autopilot's default rate", odometry_hz)
        return True

    def wait_ready(self) -> None:
        """Wait (``ready_timeout_s``) for the state, home and — ArduPilot — the streams it was asked for."""
        ob = self._ob
        t = ob.telemetry
        what = "position, attitude and home telemetry"
        if ob.flavour == "ardupilot":
            what += " (ArduPilot: " + ", ".join(ardupilot.REQUIRED_STREAMS.values()) + ", HOME_POSITION)"
        if not (t.has_state and t.home is not None):
            log.warning("waiting up to %g s for the vehicle's %s", ob.ready_timeout_s, what)
        ob._wait(lambda: t.has_state and t.home is not None, ob.ready_timeout_s, what)
