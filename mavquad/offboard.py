"""The Python API for offboard mission scripts: a controller of the thesis flying a vehicle
over MAVLink, handing control back to the autopilot on exit, error or Ctrl-C.

    from mavquad.offboard import Offboard
    from mavquad.control.pid import PIDController
    with Offboard("udpin:0.0.0.0:14540", tlog_path="runs/x/flight.tlog") as ob:
        ob.arm()                                   # waits (bounded) until the autopilot accepts
        ob.takeoff(2.5)                            # height above home
        ob.start(PIDController(ob.vehicle), interface="attitude")
        ob.fly_to((1.0, 1.0, 1.0), hold_s=5.0)     # thesis frame, relative to where offboard began
        ob.land()

Waypoints are in the thesis frame (x east, y north, z up) relative to the point where
offboard control began. The control loop runs at ``rate_hz`` on the wall clock, or — against
the embedded SITL in lockstep — one step per setpoint, on the vehicle's clock (each step
ends with the vehicle's ODOMETRY). The flavour comes from the HEARTBEAT: PX4 (OFFBOARD,
MPC_THR_HOVER) or ArduPilot (GUIDED with GUID_OPTIONS bit 3, MOT_THST_HOVER; see
``link/ardupilot.py``).

Entering and leaving control is one state machine with no gaps (``_command``): every
command is sent, re-sent when its ACK does not come, and confirmed by the ACK *or* by the
heartbeat showing its effect (a lost ACK is not a failure); while the bridge is streaming,
the stream goes on at the control rate during every wait (PX4 drops OFFBOARD after
COM_OF_LOSS_T without it). Setpoints stream for ``PRESTREAM_S`` before OFFBOARD is asked for.

The bridge watches the vehicle every step: if it leaves the bridge's mode (OFFBOARD / GUIDED)
or disarms for any reason the bridge did not cause — a pilot's mode change, a failsafe — the
bridge stops streaming at once, sends no mode command and raises :class:`VehicleTakeover`.
A pilot's choice is never overridden.

Safety (every step): telemetry older than ``telemetry_timeout_s`` (or only non-finite), a
position outside the geofence box around the offboard origin, a measured tilt beyond
``max_attitude_deg`` (loss of control), a lost link, or any exception → control handed back
(Hold, or Land if ``on_abort="land"``), confirmed, and said so; setpoints are limited to
``max_tilt_deg`` and ``max_thrust_norm`` before they are sent. The ``position``
interface (controller ``autopilot``: the autopilot's own position controller as the baseline)
sends the reference as SET_POSITION_TARGET_LOCAL_NED instead, with the same take-off, watch and
hand-back; the autopilot limits its own tilt and thrust then. From the moment the bridge arms
a vehicle until it has landed and disarmed, or handed back and confirmed, every exit path
hands back — or says plainly that it could not.
"""

from __future__ import annotations

import gc
import logging
import math
import statistics
import time
from dataclasses import dataclass
from typing import Callable, Optional

from mavquad.control.rates import rate_setpoint_from_torque
from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import euler_from_quaternion, quaternion_from_euler
from mavquad.link import ardupilot, external_pose, px4
from mavquad.link.external_pose import ExternalPosition, Pose
from mavquad.link.connection import RESULT_NAMES, Connection, LinkError, LinkLost
from mavquad.link.setpoints import ATTITUDE_MASK, SetpointError, attitude_setpoint, position_setpoint
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams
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
ATTITUDE_TARGET = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
SERVO_OUTPUT_RAW = mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
MAV_CMD_SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_CMD_REQUEST_MESSAGE = mavlink.MAV_CMD_REQUEST_MESSAGE
MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
MAV_CMD_NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
MAV_CMD_NAV_LAND = mavlink.MAV_CMD_NAV_LAND
MAV_LANDED_STATE_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
MAV_AUTOPILOT_PX4 = mavlink.MAV_AUTOPILOT_PX4
SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MAV_AUTOPILOT_ARDUPILOTMEGA = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
MAV_RESULT_TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_FAILED = mavlink.MAV_RESULT_FAILED
_RESULTS_NOT_NOW = (MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_FAILED)  # refusals worth retrying
#: Setpoints stream this long before OFFBOARD is asked for (PX4 accepts it only with a stream).
PRESTREAM_S = 0.3
#: How long the autopilot's own thrust is watched in Hold after take-off to measure the hover thrust.
HOVER_MEASURE_S = 2.0
HOVER_SETTLE_S = 5.0  # waited for at most, after the take-off, for the vehicle to hover still
HOVER_STILL_M_S = 0.1  # |vz| below this (and the horizontal speed below twice it): hovering still
TAKEOFF_HOLD_SETTLED_S = 3.0  # PX4 in Hold, still, short of the take-off height this long: its take-off stands
LOCKSTEP_RESEND_S = 0.01  # lockstep: a setpoint whose step's ODOMETRY did not come in this long is sent again
LOCKSTEP_LOST_S = 2.0  # lockstep: no step for this long (wall clock) is a lost link
HEARTBEAT_CONFIRM_S = 3.0  # an ACCEPTED mode change must show in the (1 Hz) heartbeat within this
_COMMAND_RETRY_S = 0.5  # PX4 / MAVSDK: an ACK not in 0.5 s is re-sent
_COMMAND_RETRIES = 3
_REJECTED_RETRY_S = 1.0  # a "not now" (TEMPORARILY_REJECTED, FAILED) is asked again after this
TRUTH_WAIT_S = 5.0  # a simulator's truth stream (sim-truth relay) must show within this after connect
EXTERNAL_PRESTREAM_S = 1.0  # poses forwarded this long before the estimator is told to use them
EXTERNAL_ENGAGE_S = 10.0  # the estimate must follow the external position within this once set
EXTERNAL_HANDOVER_S = 3.0  # poses forwarded this long after the parameters are restored in the air


class SafetyAbort(RuntimeError):
    """The flight was stopped by a safety rule; control went back to the autopilot."""


class VehicleTakeover(RuntimeError):
    """The vehicle left the bridge's control for a reason the bridge did not cause (a pilot's mode
    change, a failsafe, a disarm): the bridge stopped streaming and sent no mode command."""


@dataclass(frozen=True)
class Safety:
    geofence_m: float = 20.0  # half-size of the box around the offboard origin (each axis; z above it)
    max_tilt_deg: float = 35.0
    max_thrust_norm: float = 0.9
    telemetry_timeout_s: float = 0.5
    # Measured tilt beyond this is a loss of control (PX4's failure detector FD_FAIL_R/P: 60°):
    # hand back rather than fly a flipped or crashed vehicle to the end of the mission.
    max_attitude_deg: float = 60.0
    on_abort: str = "hold"  # "hold" or "land"
    # Hand back when the link's TIMESYNC round trip exceeds this [ms] (None: no limit), see
    # mavquad.link.quality.LinkQuality.latency_exceeded: a controller steering on old state.
    max_latency_ms: Optional[float] = None

    def __post_init__(self) -> None:
        if self.on_abort not in ("hold", "land"):
            raise ValueError(f"on_abort must be 'hold' or 'land', got {self.on_abort!r}")
        for name in ("geofence_m", "max_tilt_deg", "max_thrust_norm", "telemetry_timeout_s", "max_attitude_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"safety {name} must be a positive number, got {v!r}")
        if self.max_latency_ms is not None and not (math.isfinite(self.max_latency_ms) and self.max_latency_ms > 0):
            raise ValueError(f"safety max_latency_ms must be a positive number, got {self.max_latency_ms!r}")


class Offboard:
    """One vehicle flown offboard over MAVLink: connect, arm, take off, start a controller, step it
    at ``rate_hz``, hold, land.

    ``url`` is a pymavlink connection string (``udpin:0.0.0.0:14540``, ``tcp:127.0.0.1:5760``), or
    ``transport`` an in-process link (the built-in SITL, with ``lockstep``). As a context manager
    it connects on entry and, on any exception while it has control, hands the vehicle back to
    the autopilot (Hold, or Land per ``safety.on_abort``) before closing the link.
    ``position_only``: the flight sends only SET_POSITION_TARGET_LOCAL_NED (interface "position",
    the autopilot's own position controller), so ArduPilot's GUID_OPTIONS thrust bit is neither
    demanded nor set at connect, and ``start`` accepts no other interface.
    ``external_position``: an ``ExternalPosition`` (``mavquad.link.external_pose``) forwarded to the
    autopilot's estimator from connect to close, its estimator parameters checked at connect (set,
    and restored on every way out, with ``allow_param_change``); see :meth:`send_external_pose`.
    """

    def __init__(self, url: Optional[str] = None, *, transport=None, lockstep: bool = False, tlog=None,
                 vehicle: QuadrotorParams = THESIS_QUADROTOR, rate_hz: float = 250.0, safety: Safety = Safety(),
                 hover_thrust_norm: Optional[float] = None, allow_param_change: bool = False,
                 trim_streams: bool = False, servo_output_hz: Optional[float] = None,
                 on_step: Optional[Callable] = None, ready_timeout_s: float = 120.0,
                 measure_hover: bool = True, signing_key: Optional[bytes] = None, truth: bool = True,
                 position_only: bool = False, external_position: Optional[ExternalPosition] = None) -> None:
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
            raise ValueError(f"rate_hz must be in (0, 1000], got {rate_hz!r}")
        if not (math.isfinite(ready_timeout_s) and ready_timeout_s > 0):
            raise ValueError(f"ready_timeout_s must be a positive number, got {ready_timeout_s!r}")
        # lockstep: the vehicle's clock moves only when stepped, and _wait_step bounds that itself
        self.link = Connection(url, transport=transport, tlog=tlog, heartbeat_timeout_s=None if lockstep else 3.0,
                               signing_key=signing_key)
        self.link.quality.expected_setpoint_hz = rate_hz
        self.lockstep = lockstep
        self.vehicle = vehicle
        self.rate_hz = rate_hz
        self.safety = safety
        #: None: the autopilot's parameter (MPC_THR_HOVER / MOT_THST_HOVER) at connect, then the
        #: thrust the vehicle itself holds in Hold after take-off (``measure_hover``)
        self.hover_thrust_norm = hover_thrust_norm
        self.hover_thrust_source = "given" if hover_thrust_norm is not None else None
        self.measure_hover = measure_hover and hover_thrust_norm is None
        self.allow_param_change = allow_param_change
        # Only SET_POSITION_TARGET_LOCAL_NED will be flown (the autopilot's own controller): no
        # thrust setpoint, so ArduPilot's GUID_OPTIONS thrust bit is neither demanded nor set.
        self.position_only = position_only
        self.trim_streams = trim_streams
        self.ready_timeout_s = ready_timeout_s
        # SERVO_OUTPUT_RAW rate to ask for (PX4 streams 10 Hz on the onboard link): the motor
        # forces of the record and the tlog, e.g. the control rate for a chattering index.
        if servo_output_hz is not None and not (math.isfinite(servo_output_hz) and 0 < servo_output_hz <= 1000):
            raise ValueError(f"servo_output_hz must be in (0, 1000], got {servo_output_hz!r}")
        self.servo_output_hz = servo_output_hz
        #: ask the vehicle for its simulator's ground truth (``px4.TRUTH_STREAMS`` /
        #: ``ardupilot.TRUTH_STREAMS``): logged in the tlog, judged after the flight, never flown on
        self.ask_truth = truth
        self.truth_request: Optional[str] = None  # how the request went ("accepted", a refusal, ...)
        self.flavour = None
        self.on_step = on_step  # called with (t, state, reference, target) after each setpoint
        self.controller = None
        self.interface = None
        self.origin_enu = None
        self.t0_s = None
        #: streaming setpoints (from the pre-stream before OFFBOARD until control is handed over)
        self.active = False
        #: the bridge armed the vehicle and has not yet seen it disarmed or handed it back
        self.in_control = False
        #: custom modes the vehicle may be in while the bridge has it; None: not watched
        self._allowed_modes: Optional[frozenset] = None
        self.taken_over: Optional[str] = None
        #: what the last hand-back did: {"mode": "HOLD"|"LAND"|"BRAKE"|"DISARM"|None, "confirmed": bool, "why": str}
        self.hand_back_result: Optional[dict] = None
        self._hold_ref = None
        self._next_tick = None
        #: message id -> rate [Hz] asked for, and what arrived (``check_streams``)
        self.requested_streams: dict = {}
        self.stream_rates_hz: dict = {}
        self._last_state_time_ms = None
        #: the pose source forwarded to the autopilot's estimator (None: none), see send_external_pose
        self.external = external_position
        #: (name, value before) of every parameter the bridge changed for it, restored on exit
        self.changed_params: list = []
        self.restored_params: Optional[bool] = None

    # ------------------------------------------------------------------ lifecycle
    connect_timeout_s = 20.0

    def __enter__(self) -> "Offboard":
        try:
            self.connect(self.connect_timeout_s)
        except BaseException:
            try:
                self.restore_params()  # a check that failed half-way leaves nothing changed
            finally:
                self.link.close()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None and self.in_control and self.taken_over is None:
            if exc_type is KeyboardInterrupt:
                why = "interrupted (Ctrl-C)"
            elif isinstance(exc, (SafetyAbort, LinkError)):
                why = str(exc)
            else:
                why = f"{exc_type.__name__}: {exc}"
            self.hand_back(why)
        try:
            self.restore_params()
        finally:
            self.link.close()
        return False

    def connect(self, timeout_s: float = 20.0) -> None:
        """Wait for the vehicle, detect its flavour (PX4 or ArduPilot), ask for its telemetry,
        read its hover thrust parameter (a first guess; ``measure_hover_thrust`` measures it)."""
        t = self.link.wait_vehicle(timeout_s)
        if t.autopilot == MAV_AUTOPILOT_PX4:
            self.flavour = "px4"
            if not self.lockstep:
                self._request_streams(px4.TELEMETRY_STREAMS)
        elif t.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            self.flavour = "ardupilot"
            if not self.position_only:
                ardupilot.check_thrust_semantics(self.link, self.allow_param_change)
            self._request_streams(ardupilot.TELEMETRY_STREAMS)
        else:
            raise LinkError(f"autopilot type {t.autopilot} is neither PX4 ({MAV_AUTOPILOT_PX4}) nor ArduPilot "
                            f"({MAV_AUTOPILOT_ARDUPILOTMEGA})")
        if self.trim_streams and self.lockstep:
            # The state comes from the per-step ODOMETRY: switch off the streams that repeat it
            # (a lockstep run is as fast as the messages it has to parse).
            for msg_id in TRIMMED_STREAMS:
                self._run_lockstep(lambda link, m=msg_id: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, m, -1))
        if self.ask_truth:
            self._request_truth()
        if self.servo_output_hz is not None:
            result = self._run_lockstep(
                lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, SERVO_OUTPUT_RAW, 1e6 / self.servo_output_hz))
            if result != MAV_RESULT_ACCEPTED:
                log.warning("the autopilot refused SERVO_OUTPUT_RAW at %g Hz (MAV_RESULT %s)", self.servo_output_hz,
                            result)
        if self.external is not None:
            self._start_external_position()
        if self.hover_thrust_norm is None:
            name = "MPC_THR_HOVER" if self.flavour == "px4" else "MOT_THST_HOVER"
            self.hover_thrust_norm = self._run_lockstep(
                lambda link: link.param_get(name) if self.flavour == "px4" else ardupilot.hover_thrust_norm(link))
            self.hover_thrust_source = f"parameter {name}"
        if not self.lockstep:
            # A full garbage collection scans every live object, pymavlink's dialect tables too:
            # 0.1-0.7 s measured mid-flight (gen-2 passes as the record grows), a hole in the
            # 250 Hz setpoint stream that a loaded machine stretches towards COM_OF_LOSS_T.
            # Collect once now, while nothing streams, and freeze what lives: the flight's own
            # collections then scan only what the flight makes.
            gc.collect()
            gc.freeze()

    def _request_streams(self, streams: dict) -> None:
        self.requested_streams.update(streams)
        for msg_id, rate_hz in streams.items():
            try:
                result = self._run_lockstep(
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
        for msg_id, rate_hz in self._ap.TRUTH_STREAMS.items():
            ext = self.external
            if ext is not None and ext.relay is not None:
                rate_hz = max(rate_hz, ext.rate_hz)  # the relay forwards no faster than the truth comes
            try:
                result = self._run_lockstep(
                    lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz, retries=3))
            except LinkLost:
                raise
            except LinkError as e:
                self.truth_request = f"no answer ({e})"
                continue
            self.truth_request = "accepted" if result == MAV_RESULT_ACCEPTED else \
                f"refused ({RESULT_NAMES.get(result, result)})"
            log.debug("simulator truth (message %d at %g Hz): %s", msg_id, rate_hz, self.truth_request)

    @property
    def telemetry(self):
        return self.link.telemetry

    @property
    def _ap(self):
        return ardupilot if self.flavour == "ardupilot" else px4

    def now_s(self) -> float:
        """Mission time: the vehicle's clock (lockstep) or the wall clock, from offboard start."""
        base = self.link.telemetry.time_boot_ms / 1000.0 if self.lockstep else time.monotonic()
        return base - (self.t0_s or 0.0)

    def _clock(self) -> float:
        """The clock waits count on: the vehicle's (lockstep) or the wall clock."""
        return self.link.telemetry.odometry_time_us * 1e-6 if self.lockstep else time.monotonic()

    # ------------------------------------------------------------------ waiting without gaps
    def _tick(self) -> None:
        """One unit of waiting: a control step while streaming (paced at the control rate), else a
        lockstep step with a proof-of-life setpoint, else a short read of the link. The vehicle is
        watched at each."""
        if self.active:
            self.step(self._hold_ref if self._reference is None else self._reference)
            self._pace()
            return
        if self.lockstep:
            self._step_idle()
        else:
            self.link.poll(0.005 if self.external is not None else 0.02)  # the forwarder's slots are 20-30 ms
        self._forward_pose()
        self._watch()

    _reference = None

    def _wait(self, predicate, timeout_s: float, what) -> None:
        """Tick until ``predicate()``; LinkError naming ``what`` (a text, or a function giving it
        as things stand at the timeout) after ``timeout_s`` (the vehicle's clock in lockstep)."""
        deadline = self._clock() + timeout_s
        while not predicate():
            if self._clock() > deadline:
                what = what() if callable(what) else what
                raise LinkError(f"timed out after {timeout_s:g} s{' (vehicle time)' if self.lockstep else ''} "
                                f"waiting for {what}{self.link.last_words()}")
            self._tick()

    def _command(self, what: str, command: int, params: tuple, confirmed: Optional[Callable[[], bool]] = None,
                 timeout_s: float = 3.0, retry_not_now_s: float = 0.0, on_refusal: Optional[Callable] = None,
                 done_when_accepted: bool = False) -> str:
        """Send ``command`` and tick until it took effect.

        Done when ``confirmed()`` holds (whatever became of the ACK: a lost ACK is answered by the
        heartbeat), or — with no ``confirmed`` — on ACCEPTED. No ACK within 0.5 s: sent again (3
        times, as PX4/MAVSDK). TEMPORARILY_REJECTED / FAILED ("not now") are asked again every
        second for ``retry_not_now_s`` (``on_refusal(result, reason)`` is told each time); any other
        refusal, or "not now" after that, raises LinkError with the autopilot's own words.
        ``done_when_accepted``: ACCEPTED ends the wait too (the caller watches for the heartbeat).
        Returns how it ended: "confirmed" or "accepted".
        """
        t, link = self.telemetry, self.link
        start = self._clock()
        texts_before = len(t.statustexts)
        sends = 0
        unanswered = 0  # sends in a row that got no ACK at all
        accepted = False
        while True:
            t.acks.pop(command, None)
            link.send_command(command, *params, confirmation=min(sends, 255))
            sends += 1
            unanswered += 1
            sent = self._clock()
            resend_at = sent + _COMMAND_RETRY_S
            while True:
                if confirmed is not None and confirmed():
                    return "confirmed"
                ack = t.acks.get(command)
                now = self._clock()
                if ack is not None and ack[0] != MAV_RESULT_IN_PROGRESS:  # the final ACK follows
                    result = ack[0]
                    unanswered = 0
                    t.acks.pop(command, None)
                    if result == MAV_RESULT_ACCEPTED:
                        if confirmed is None or done_when_accepted:
                            return "accepted"
                        accepted = True
                        resend_at = math.inf  # accepted: only the confirmation is missing
                    elif result in _RESULTS_NOT_NOW and now - start < retry_not_now_s:
                        if on_refusal is not None:
                            on_refusal(result, link.last_words(texts_before))
                        texts_before = len(t.statustexts)
                        self._wait_for_time(now + _REJECTED_RETRY_S)
                        break
                    else:
                        raise LinkError(f"{what} refused: {RESULT_NAMES.get(result, result)}"
                                        f"{link.last_words(texts_before)}")
                if accepted and now - sent > timeout_s:
                    raise LinkError(f"{what}: accepted, but the vehicle did not show it within {timeout_s:g} s"
                                    f"{link.last_words(texts_before)}")
                if now >= resend_at:
                    if unanswered > _COMMAND_RETRIES:
                        signed = " (is the link signed? the bridge's commands get no answer)" \
                            if getattr(t, "signed_heartbeats", 0) else ""
                        raise LinkError(f"no answer to {what} after {sends} tries{signed}"
                                        f"{link.last_words(texts_before)}")
                    break
                self._tick()

    def _wait_for_time(self, until: float) -> None:
        while self._clock() < until:
            self._tick()

    def _watch(self) -> None:
        """The vehicle is still in a mode the bridge has it in, and armed; else VehicleTakeover."""
        allowed = self._allowed_modes
        if allowed is None:
            return
        t = self.telemetry
        if t.custom_mode not in allowed or not t.base_mode & SAFETY_ARMED:
            self._vehicle_left()

    def _vehicle_left(self) -> None:
        t = self.telemetry
        ap = self._ap
        allowed = self._allowed_modes or ()
        self.active = False  # no setpoint after this one
        self._allowed_modes = None
        self.in_control = False  # nothing to hand back: the vehicle is in someone else's hands
        mode = ap.mode_name(t.custom_mode)
        offboard = ap.custom_mode(ap.OFFBOARD_MODE)
        expected = ap.OFFBOARD_MODE if offboard in allowed else "/".join(sorted(ap.mode_name(m) for m in allowed))
        if not t.armed:
            why = f"vehicle disarmed (now {mode}; by the pilot, a failsafe or the autopilot)"
        else:
            why = f"vehicle left {expected}: now {mode} (pilot or failsafe)"
        self.taken_over = why + self.link.last_words()
        log.warning("%s; the bridge stopped streaming and sent no mode command", self.taken_over)
        raise VehicleTakeover(self.taken_over)

    _confirm_mode = None

    def _confirm_heartbeat(self) -> None:
        """After an ACCEPTED mode switch: narrow the allowed modes once the heartbeat shows it."""
        mode, deadline = self._confirm_mode
        if self.telemetry.custom_mode == mode:
            self._allowed_modes = frozenset((mode,))
            self._confirm_mode = None
        elif self._clock() > deadline:
            self._confirm_mode = None
            raise LinkError(f"the autopilot accepted {self._ap.mode_name(mode)} but its heartbeat did not show it "
                            f"within {HEARTBEAT_CONFIRM_S:g} s (it shows {self._ap.mode_name(self.telemetry.custom_mode)})")

    def _step_idle(self) -> None:
        """One lockstep step with a proof-of-life setpoint that PX4 ignores outside OFFBOARD."""
        t = self.telemetry
        q = t.q_ned_frd or (1.0, 0.0, 0.0, 0.0)
        self._send_attitude(ATTITUDE_MASK, q, (0.0, 0.0, 0.0), 0.0)
        self._wait_step()

    def _wait_step(self) -> None:
        """Until the step's ODOMETRY. Over a network link a setpoint or its ODOMETRY may be lost
        (a lossy radio, tests/faultproxy.py): after LOCKSTEP_RESEND_S without it the setpoint is
        sent again (if only the ODOMETRY was lost, the vehicle steps twice: a longer step, as a
        late packet would make it); nothing for LOCKSTEP_LOST_S is a lost link."""
        t = self.link.telemetry
        before = t.odometry_time_us
        start = sent = time.monotonic()
        while True:
            self.link.poll(0.002)
            if t.odometry_time_us > before:
                return
            now = time.monotonic()
            if now - start > LOCKSTEP_LOST_S:
                raise LinkLost("the lockstep SITL stopped stepping")
            if now - sent > LOCKSTEP_RESEND_S and self._last_setpoint is not None:
                self.link.send(self._last_setpoint)
                self.link.quality.lockstep_resends += 1
                sent = now

    _last_setpoint = None

    def _pace(self) -> None:
        """Realtime: read telemetry until the next control tick (a no-op in lockstep)."""
        if self.lockstep:
            return
        period = 1.0 / self.rate_hz
        now = time.monotonic()
        nxt = self._next_tick
        nxt = now + period if nxt is None else nxt + period
        if nxt < now - period:
            nxt = now  # fell behind by more than a period: do not burst
        self._next_tick = nxt
        while True:  # read telemetry until the tick (poll returns early once it has read)
            delay = nxt - time.monotonic()
            if delay <= 0:
                break
            # select() to the tick itself: Linux wakes within its timer slack (50 us), so spinning
            # the last 1.5 ms bought no precision and cost most of the bridge's CPU (415,935 polls
            # for 3,877 setpoints: ~45 % of a 250 Hz flight's CPU time, cProfile)
            self.link.poll(delay)

    def _send_attitude(self, mask, q, rates, thrust) -> None:
        """SET_ATTITUDE_TARGET; where the link packs at send, one message object refilled each step."""
        link = self.link
        t = link.telemetry
        msg = self._attitude_target
        if msg is None or msg[0] is not link:
            m = link.mav.set_attitude_target_encode(t.time_boot_ms & 0xFFFFFFFF, t.system_id or 1, 1, mask, list(q),
                                                    *rates, thrust)
            if link.packs_at_send:
                self._attitude_target = (link, m)
            link.send(m)
            self._last_setpoint = m
            return
        m = msg[1]
        m.time_boot_ms = t.time_boot_ms & 0xFFFFFFFF
        m.target_system = t.system_id or 1
        m.type_mask = mask
        m.q = list(q)
        m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate = rates
        m.thrust = thrust
        link.send(m)
        self._last_setpoint = m

    _attitude_target = None

    # ------------------------------------------------------------------ autopilot actions
    def _run_lockstep(self, fn, *args, **kw):
        """A blocking link call (parameters, stream requests): over a lockstep link the answer
        comes once the vehicle has stepped."""
        if not self.lockstep:
            return fn(self.link, *args, **kw)
        return self._run_ticking(fn, *args, **kw)

    def _mode_is(self, name: str) -> Callable[[], bool]:
        want = self._ap.custom_mode(name)
        return lambda: self.telemetry.custom_mode == want

    def _set_mode(self, name: str, timeout_s: float = 3.0) -> None:
        self._command(f"mode {name}", MAV_CMD_DO_SET_MODE, self._ap.set_mode_params(self.link, name),
                      confirmed=self._mode_is(name), timeout_s=timeout_s)

    def require_telemetry(self, controller, timeout_s: float = 3.0) -> None:
        """Before arming: ask for what ``controller.telemetry_needs`` adds to the basic state, and
        refuse (LinkError, nothing armed) if the vehicle does not give it."""
        needs = set(getattr(controller, "telemetry_needs", ())) - {"position", "velocity", "attitude", "body_rates"}
        if not self.lockstep:
            for need in sorted(needs):
                self._request_streams(self._ap.EXTRA_STREAMS.get(need, {}))
        if self.trim_streams and self.lockstep and "acceleration" not in needs:
            # nothing reads the IMU from here on: one stream fewer to pack, parse and log
            imu_off = self._run_lockstep(lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, HIGHRES_IMU, -1))
            if imu_off == MAV_RESULT_ACCEPTED:
                self.telemetry.specific_force_frd = None  # no stale acceleration in the State
        name = getattr(controller, "name", controller)
        try:
            self._wait(lambda: not (needs - self.telemetry.available()), timeout_s, "the controller's telemetry")
        except LinkError:
            missing = needs - self.telemetry.available()
            raise LinkError(f"controller {name!r} needs {', '.join(sorted(missing))} but the vehicle's telemetry "
                            "gives none (acceleration comes from HIGHRES_IMU, angular acceleration from successive "
                            "body rates); nothing was armed") from None

    def check_streams(self, window_s: float = 1.0) -> dict:
        """What arrives of the streams asked for, over ``window_s``: name -> rate [Hz] (kept in
        ``stream_rates_hz``); a stream below 40 % of its asked rate is warned about."""
        from pymavlink.dialects.v20 import common as mavlink

        counts = self.telemetry.counts
        names = {i: mavlink.mavlink_map[i].msgname for i in self.requested_streams if i in mavlink.mavlink_map}
        before = {n: counts.get(n, 0) for n in names.values()}
        start = self._clock()
        self._wait_for_time(start + window_s)
        span = self._clock() - start
        for msg_id, name in names.items():
            rate = (counts.get(name, 0) - before[name]) / span
            self.stream_rates_hz[name] = round(rate, 1)
            asked = self.requested_streams[msg_id]
            if rate < 0.4 * asked:  # PX4 sends ODOMETRY at its estimator rate (~124 Hz) when asked for 250
                log.warning("%s arrives at %.1f Hz (asked for %g Hz)", name, rate, asked)
        log.info("telemetry rates: %s", self.stream_rates_hz)
        return self.stream_rates_hz

    def wait_ready(self) -> None:
        """Wait (``ready_timeout_s``) for the state, home and — ArduPilot — the streams it was asked for."""
        t = self.telemetry
        what = "position, attitude and home telemetry"
        if self.flavour == "ardupilot":
            what += " (ArduPilot: " + ", ".join(ardupilot.REQUIRED_STREAMS.values()) + ", HOME_POSITION)"
        if not (t.has_state and t.home is not None):
            log.warning("waiting up to %g s for the vehicle's %s", self.ready_timeout_s, what)
        self._wait(lambda: t.has_state and t.home is not None, self.ready_timeout_s, what)

    def arm(self) -> None:
        """Arm, waiting (``ready_timeout_s``) while the autopilot says "not now" — PX4 for ~40 s after
        boot, ArduPilot until its EKF uses GPS — and showing its reason as it changes."""
        started = self._clock()
        self.wait_ready()
        if self.flavour == "ardupilot":
            self._set_mode("GUIDED")  # setpoints fly in GUIDED; take off from it
        elif not self.telemetry.armed and self.telemetry.custom_mode != px4.custom_mode("HOLD"):
            # PX4 returns to the last mode asked for after a landing: OFFBOARD after an offboard
            # flight, where it refuses to arm without setpoints. A disarmed vehicle's mode is ours to set.
            self._set_mode("HOLD")
        reasons: list = []

        def refused(result, reason):
            mode = self._ap.mode_name(self.telemetry.custom_mode)
            text = reason or f" (no STATUSTEXT; the vehicle reports: mode {mode}; {self.telemetry.readiness()})"
            if not reasons or reasons[-1] != text:
                reasons.append(text)
                log.warning("the autopilot refuses to arm yet (%s)%s; waiting up to %g s for it to be ready",
                            RESULT_NAMES.get(result, result), text, self.ready_timeout_s)

        remaining = max(0.0, self.ready_timeout_s - (self._clock() - started))
        self.in_control = True  # from the first arming request: an arming that lands late is ours
        try:
            self._command("arming", MAV_CMD_COMPONENT_ARM_DISARM, (1,), confirmed=lambda: self.telemetry.armed,
                          retry_not_now_s=remaining, on_refusal=refused)
        except LinkError:
            if not self.telemetry.armed:
                self.in_control = False
            raise
        self._allowed_modes = None

    def takeoff(self, altitude_m: float, timeout_s: float = 40.0) -> None:
        """Take off to ``altitude_m`` above home and wait there (PX4: until it holds in Hold)."""
        t = self.telemetry
        if self.flavour == "px4":
            # home is set again at arming: the take-off altitude (AMSL) must come from the new one
            homes = t.home_count
            self._run_lockstep(lambda link: link.command(MAV_CMD_REQUEST_MESSAGE, HOME_POSITION))
            try:
                self._wait(lambda: t.home_count > homes, 2.0, "HOME_POSITION after arming")
            except LinkError:
                log.warning("no fresh HOME_POSITION after arming: the take-off altitude uses the last one")
        ap = self._ap
        params = ap.takeoff_params(self.link, altitude_m)
        takeoff_modes = [ap.custom_mode(m) for m in ap.TAKEOFF_MODES]
        climbing = self._mode_is("TAKEOFF") if self.flavour == "px4" else (lambda: False)  # GUIDED: no mode change
        self._command("takeoff", MAV_CMD_NAV_TAKEOFF, params, timeout_s=10.0,
                      confirmed=lambda: climbing() or (t.height_above_home_m() or 0.0) > 0.5)
        self._allowed_modes = frozenset(takeoff_modes)
        done_mode = takeoff_modes[-1]
        # real PX4 declares its take-off done at ~85 % of the height (2.1 of 2.5 m) and creeps up
        # after, and moves home by up to 0.75 m at arming: done in Hold within 20 % of the height
        reached = altitude_m - max(0.3, 0.2 * altitude_m)
        # Soon after a boot PX4's altitude estimate still wanders (HOME_POSITION.altitude moved by
        # 1.4 m between readings before arming), so the AMSL target it reached may sit lower in the
        # local frame: once the autopilot itself ended the take-off (Hold) and the vehicle has held
        # still there for HOLD_SETTLED_S above half the height, its judgement stands, with a warning.
        held_since = [None]

        def done() -> bool:
            h = t.height_above_home_m() or 0.0
            if t.custom_mode != done_mode or self.flavour != "px4":
                held_since[0] = None
                return t.custom_mode == done_mode and h > reached
            if h > reached:
                return True
            v = t.velocity_ned
            if h < 0.5 * altitude_m or v is None or abs(v[2]) > HOVER_STILL_M_S:
                held_since[0] = None
                return False
            held_since[0] = held_since[0] if held_since[0] is not None else self._clock()
            return self._clock() - held_since[0] >= TAKEOFF_HOLD_SETTLED_S

        def where() -> str:
            h = t.height_above_home_m()
            return (f"the takeoff to {altitude_m:g} m above home (now "
                    f"{'unknown' if h is None else f'{h:.2f} m'} above home, mode {ap.current_mode(self.link)})")

        self._wait(done, timeout_s, where)
        h = t.height_above_home_m() or 0.0
        if h <= reached:
            log.warning("the autopilot ended its take-off at %.2f m above home, not %g m (its altitude estimate "
                        "moved since home was set): the mission starts from there", h, altitude_m)
        if self.measure_hover:
            self.measure_hover_thrust()

    def measure_hover_thrust(self, duration_s: float = HOVER_MEASURE_S) -> Optional[float]:
        """The hover thrust the vehicle itself holds: the median of the autopilot's ATTITUDE_TARGET
        thrust (tilt-compensated) over ``duration_s`` of hovering. The parameter read at connect
        stays if too few samples come or the median is implausible. Returns the value used."""
        t = self.telemetry
        self._run_lockstep(lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, ATTITUDE_TARGET, 20000))
        samples: list = []
        seen = [t.attitude_target_samples]

        def still() -> bool:  # the thrust of a vehicle still settling after the climb is not its hover thrust
            v = t.velocity_ned
            return v is not None and abs(v[2]) < HOVER_STILL_M_S and abs(v[0]) + abs(v[1]) < 2 * HOVER_STILL_M_S

        try:
            self._wait(still, HOVER_SETTLE_S, "the vehicle to hover still")
        except LinkError:
            log.warning("the vehicle did not settle within %g s after take-off: measuring the hover thrust anyway",
                        HOVER_SETTLE_S)
        end = self._clock() + duration_s
        while self._clock() < end:
            if t.attitude_target_samples != seen[0]:
                seen[0] = t.attitude_target_samples
                q = t.q_ned_frd
                if q is not None and still():
                    w, x, y, z = q
                    samples.append(t.attitude_target_thrust * (1.0 - 2.0 * (x * x + y * y)))  # x cos(tilt)
            self._tick()
        restore = -1 if self.trim_streams and self.lockstep else 0
        self._run_lockstep(lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, ATTITUDE_TARGET, restore))
        first_guess = self.hover_thrust_norm
        if len(samples) >= 5:
            median = statistics.median(samples)
            if 0.05 < median < 0.95 and (first_guess is None or 0.5 * first_guess < median < 1.5 * first_guess):
                self.hover_thrust_norm = median
                self.hover_thrust_source = (f"measured: median of {len(samples)} ATTITUDE_TARGET thrusts hovering "
                                            f"after take-off (parameter: {first_guess:.4f})")
                log.info("hover thrust %.4f (%s)", median, self.hover_thrust_source)
                return median
            log.warning("measured hover thrust %.3f is implausible against the parameter's %s: keeping the parameter",
                        median, first_guess)
        else:
            log.warning("too few ATTITUDE_TARGET messages (%d) to measure the hover thrust: keeping %s",
                        len(samples), self.hover_thrust_source)
        return self.hover_thrust_norm

    def hold(self) -> None:
        """Leave offboard control into the autopilot's own position hold (the stream goes on until
        the vehicle shows the mode)."""
        self._note_cpu()
        ap = self._ap
        offboard, hold = ap.custom_mode(ap.OFFBOARD_MODE), ap.custom_mode(ap.HOLD_MODE)
        self._confirm_mode = None
        self._allowed_modes = frozenset((offboard, hold))
        on_step, self.on_step = self.on_step, None  # the mission is over: the hand-over is not recorded
        try:
            self._set_mode(ap.HOLD_MODE)
        finally:
            self.on_step = on_step
        self.active = False
        self._allowed_modes = frozenset((hold,))

    def land(self, timeout_s: float = 90.0) -> None:
        """Land and wait for the autopilot's auto-disarm."""
        ap = self._ap
        land = ap.custom_mode(ap.LAND_MODE)
        if self._allowed_modes is not None:
            self._allowed_modes = self._allowed_modes | {land}
        if self.flavour == "px4":
            self._command("land", MAV_CMD_NAV_LAND, px4.land_params(self.link), confirmed=self._mode_is("LAND"))
        else:
            self._set_mode(ap.LAND_MODE)
        self.active = False
        self._allowed_modes = None  # watched here: the disarm that ends a landing is no takeover
        t = self.telemetry

        def landed() -> bool:
            if not t.armed:
                return True
            if t.custom_mode != land:
                self._allowed_modes = frozenset((land,))
                self._vehicle_left()
            return False

        self._wait(landed, timeout_s, "landing and auto-disarm")
        self.in_control = False

    def hand_back(self, why: str) -> dict:
        """Stop offboard control: Hold (or Land), confirmed by the vehicle, and say why. Never
        overrides a mode the bridge did not set. Returns (and keeps) what was done."""
        ap = self._ap
        t = self.telemetry
        self.active = False
        allowed, self._allowed_modes = self._allowed_modes, None
        want = ap.LAND_MODE if self.safety.on_abort == "land" else ap.HOLD_MODE
        result = {"mode": None, "confirmed": False, "why": why}
        self.hand_back_result = result
        try:
            if allowed is not None and t.custom_mode not in allowed:
                result["why"] = why + f" (the vehicle is in {ap.mode_name(t.custom_mode)}, not the bridge's mode: " \
                                      "nothing sent)"
                log.warning("not handing back: %s", result["why"])
                result["confirmed"] = True
                return result
            if not t.armed:
                result.update(mode="DISARMED", confirmed=True)
                return result
            if t.landed_state == MAV_LANDED_STATE_ON_GROUND and t.custom_mode != ap.custom_mode(ap.OFFBOARD_MODE):
                log.warning("handing control back (on the ground: disarming): %s", why)
                result["mode"] = "DISARM"
                self._command("disarming", MAV_CMD_COMPONENT_ARM_DISARM, (0,), confirmed=lambda: not t.armed)
                result["confirmed"] = True
                return result
            if t.custom_mode == ap.custom_mode(want) or (want == ap.HOLD_MODE
                                                          and t.custom_mode == ap.custom_mode(ap.LAND_MODE)):
                result.update(mode=ap.mode_name(t.custom_mode), confirmed=True)  # already flying itself
                log.warning("handing control back (%s, already set): %s", result["mode"], why)
                return result
            log.warning("handing control back to the autopilot (%s): %s", want, why)
            result["mode"] = want
            if want == ap.LAND_MODE and self.flavour == "px4":
                self._command("land", MAV_CMD_NAV_LAND, px4.land_params(self.link), confirmed=self._mode_is("LAND"))
            else:
                self._set_mode(want)
            result["confirmed"] = True
            self.in_control = False
        except (LinkError, VehicleTakeover) as e:
            result["error"] = str(e)
            fs = ("PX4's offboard-loss failsafe (COM_OF_LOSS_T, then COM_OBL_RC_ACT)" if self.flavour == "px4"
                  else "ArduPilot's GUID_TIMEOUT / its failsafes")
            log.error("could NOT confirm the hand-back (%s): %s — the vehicle is left to %s", want, e, fs)
        return result

    # ------------------------------------------------------------------ offboard control
    def start(self, controller, interface: str = "attitude") -> None:
        """Stream the controller's setpoints, then switch to OFFBOARD (PX4 needs the stream first)
        while the stream goes on; GUIDED (ArduPilot) is already the mode since take-off."""
        if interface not in getattr(controller, "interfaces", ()):
            raise ValueError(f"controller {getattr(controller, 'name', controller)!r} does not support interface "
                             f"{interface!r} (it supports {', '.join(controller.interfaces)})")
        if interface == "direct":
            raise ValueError("the 'direct' interface is in-process only (mavquad sim); over MAVLink use "
                             "'attitude' or 'rates'")
        if self.position_only and interface != "position":
            raise ValueError(f"this Offboard was made with position_only=True (ArduPilot's thrust semantics were not "
                             f"checked): it flies only the 'position' interface, not {interface!r}")
        needs = set(getattr(controller, "telemetry_needs", ())) - {"position", "velocity", "attitude", "body_rates"}
        missing = needs - self.telemetry.available()
        if missing:
            raise LinkError(f"controller {getattr(controller, 'name', controller)!r} needs {', '.join(sorted(missing))} "
                            "but the vehicle's telemetry gives none (acceleration comes from HIGHRES_IMU, angular "
                            "acceleration from successive body rates)")
        self.controller, self.interface = controller, interface
        state = self.telemetry.state(0.0)
        self.origin_enu = state.position_m
        self.t0_s = None
        self.t0_s = self.now_s()
        here = self.state()
        controller.reset(here, 0.0)
        self._hold_ref = Reference((0.0, 0.0, 0.0), yaw_rad=here.euler_rad[2])
        self._reference = None
        ap = self._ap
        offboard = ap.custom_mode(ap.OFFBOARD_MODE)
        self._next_tick = None
        if self.requested_streams and not self.lockstep:
            self.check_streams()  # the vehicle is ready now (PX4 streams no attitude before)
        self.active = True
        self._cpu_start = (time.process_time(), time.monotonic())
        if self.telemetry.custom_mode == offboard:  # ArduPilot: GUIDED since take-off
            self._allowed_modes = frozenset((offboard,))
            self.step(self._hold_ref)
            return
        hold = self.telemetry.custom_mode
        self._allowed_modes = frozenset((hold, offboard))
        on_step, self.on_step = self.on_step, None  # proof of life, not yet the mission: not recorded
        try:
            self._wait_for_time(self._clock() + PRESTREAM_S)
            how = self._command(f"mode {ap.OFFBOARD_MODE}", MAV_CMD_DO_SET_MODE,
                                ap.set_mode_params(self.link, ap.OFFBOARD_MODE),
                                confirmed=self._mode_is(ap.OFFBOARD_MODE), retry_not_now_s=3.0,
                                done_when_accepted=True)
        finally:
            self.on_step = on_step
        if how == "confirmed":
            self._allowed_modes = frozenset((offboard,))
        else:
            # PX4 switches before it ACKs; its 1 Hz heartbeat shows OFFBOARD up to a second later:
            # until then the old mode is still allowed, after HEARTBEAT_CONFIRM_S it is not.
            self._confirm_mode = (offboard, self._clock() + HEARTBEAT_CONFIRM_S)
        # The mission begins when the vehicle flies the bridge's setpoints (it switched at the ACK,
        # or the heartbeat showed it): time, origin and controller start from here.
        self.origin_enu = self.telemetry.state(0.0).position_m
        self.t0_s = None
        self.t0_s = self.now_s()
        here = self.state()
        controller.reset(here, 0.0)
        self._hold_ref = Reference((0.0, 0.0, 0.0), yaw_rad=here.euler_rad[2])
        self._next_tick = None

    _cpu_start = None
    #: this process's CPU while it streamed setpoints (start to hold): {"cpu_s", "wall_s", "percent_of_core"}
    streaming_cpu: Optional[dict] = None

    def _note_cpu(self) -> None:
        if self._cpu_start is None:
            return
        cpu0, wall0 = self._cpu_start
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        self.streaming_cpu = {"cpu_s": cpu, "wall_s": wall, "percent_of_core": 100.0 * cpu / wall if wall > 0 else None}
        self._cpu_start = None

    def state(self) -> State:
        return self.link.telemetry.state(self.now_s(), self.origin_enu or (0.0, 0.0, 0.0))

    def step(self, reference) -> AttitudeTarget:
        """One control step: read telemetry, watch the vehicle, check safety, compute, limit, send.
        ``reference``: a Reference, or a function of mission time returning one (a trajectory's
        ``reference``), sampled at this step's state time."""
        link, t = self.link, self.link.telemetry
        if not self.lockstep:
            link.poll(0.0)
            stale = time.monotonic() - t.last_state_wall_s
            if self.safety.max_latency_ms is not None:
                why = link.quality.latency_exceeded(self.safety.max_latency_ms)
                if why:
                    raise SafetyAbort(why)
        else:
            stale = (t.odometry_time_us - t.state_time_us) * 1e-6
        allowed = self._allowed_modes
        if allowed is not None and (t.custom_mode not in allowed or not t.base_mode & SAFETY_ARMED):
            self._vehicle_left()
        if self._confirm_mode is not None:
            self._confirm_heartbeat()
        if stale > self.safety.telemetry_timeout_s:
            if t.dropped_total:
                raise SafetyAbort(f"non-finite telemetry: no valid state for {stale:.2f} s ("
                                  + ", ".join(f"{n} {k}" for k, n in sorted(t.dropped.items()))
                                  + " messages with non-finite or out-of-range fields dropped)")
            raise SafetyAbort(f"no telemetry for more than {self.safety.telemetry_timeout_s:g} s")
        state = self.state()
        fence = self.safety.geofence_m
        x, y, z = state.position_m
        if not (abs(x) <= fence and abs(y) <= fence and abs(z) <= fence):  # NaN fails too
            raise SafetyAbort(f"geofence: {tuple(round(v, 2) for v in state.position_m)} m is outside the "
                              f"{fence:g} m box around the offboard origin")
        limits = self._limits()
        phi, theta, _ = state.euler_rad
        cos_tilt = math.cos(phi) * math.cos(theta)
        if not cos_tilt > limits[3]:  # not far inside the limit (or NaN): the exact rule decides
            tilt_deg = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))
            if not tilt_deg <= self.safety.max_attitude_deg:
                raise SafetyAbort(f"loss of control: the vehicle is tilted {tilt_deg:.1f}°, beyond "
                                  f"{self.safety.max_attitude_deg:g}° (as PX4's failure detector FD_FAIL_R/P)")
        if not isinstance(reference, Reference):
            reference = reference(state.t_s)
        if self.interface == "position":
            return self._step_position(state, reference)
        target = self.controller.position_loop(state.t_s, state, reference)
        target = self._limit(target, limits)
        if self.interface == "rates":
            # the controller's own attitude law offboard; its torque -> a body-rate setpoint
            wrench = self.controller.attitude_loop(state.t_s, state, target)
            rates = rate_setpoint_from_torque(self.vehicle, state.body_rates_rad_s, wrench.torque_Nm)
            target = AttitudeTarget(target.thrust_N, target.attitude_q, rates)
        try:
            f = attitude_setpoint(target, limits[6], self.hover_thrust_norm, self.interface)
        except SetpointError as e:
            raise SafetyAbort(f"the controller produced an invalid setpoint from a valid state: {e}") from e
        self._send_attitude(f.type_mask, f.q, f.body_rates_frd, f.thrust)
        return self._sent(state, reference, target)

    def _sent(self, state: State, reference: Reference, target):
        """After a step's setpoint went out: the pose forwarder, the lockstep step, the record."""
        if self.external is not None:
            self._forward_pose()
        if self.lockstep:
            self._wait_step()
        if self.on_step is not None:
            self.on_step(state.t_s, state, reference, target)
        return target

    def _step_position(self, state: State, reference: Reference) -> Reference:
        """The position interface: the controller's output (the reference) as a
        SET_POSITION_TARGET_LOCAL_NED for the autopilot's own position loop, which limits its
        tilt and thrust itself (PX4 MPC_TILTMAX_AIR, ArduPilot ANGLE_MAX)."""
        target = self.controller.position_loop(state.t_s, state, reference)
        try:
            f = position_setpoint(target, self.origin_enu)
        except SetpointError as e:
            raise SafetyAbort(f"the controller produced an invalid setpoint from a valid state: {e}") from e
        link = self.link
        t = link.telemetry
        link.send(link.mav.set_position_target_local_ned_encode(
            t.time_boot_ms & 0xFFFFFFFF, t.system_id or 1, 1, f.coordinate_frame, f.type_mask, *f.position_ned_m,
            *f.velocity_ned_m_s, *f.acceleration_ned_m_s2, f.yaw_rad, f.yaw_rate_rad_s))
        return self._sent(state, reference, target)

    def _limits(self) -> tuple:
        """(safety, vehicle, hover thrust, cos of the failure detector's tilt + 1e-9, cos of the
        setpoint tilt limit + 1e-6, the thrust limit [N], the vehicle's weight [N]): what the
        per-step checks compare against, computed again only when one of the first three
        changes. The cosine margins send every case near a boundary to the exact degree rule."""
        c = self._limits_cache
        safety, vehicle, hover = self.safety, self.vehicle, self.hover_thrust_norm
        if c is None or c[0] is not safety or c[1] is not vehicle or c[2] != hover:
            c = self._limits_cache = (
                safety, vehicle, hover, math.cos(math.radians(safety.max_attitude_deg)) + 1e-9,
                math.cos(math.radians(safety.max_tilt_deg)) + 1e-6,
                safety.max_thrust_norm * vehicle.weight_N / hover, vehicle.weight_N)
        return c

    _limits_cache = None

    def _limit(self, target: AttitudeTarget, limits: Optional[tuple] = None) -> AttitudeTarget:
        if limits is None:
            limits = self._limits()
        q = target.attitude_q
        qw, qx, qy, qz = q
        # cos(tilt) = cos(phi) cos(theta) = 1 - 2 (qx^2 + qy^2) / |q|^2: far inside the limit
        # (the usual case) nothing changes, and the Euler angles are not needed; the 1e-6 margin
        # leaves the boundary cases to the exact Euler test
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        if not (n2 > 0.0 and 1.0 - 2.0 * (qx * qx + qy * qy) / n2 > limits[4]):
            phi, theta, psi = euler_from_quaternion(*q)
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta)))))
            if tilt > self.safety.max_tilt_deg:
                k = self.safety.max_tilt_deg / tilt
                q = quaternion_from_euler(phi * k, theta * k, psi)
        thrust_max = limits[5]
        if target.thrust_N <= thrust_max and q is target.attitude_q:
            return target
        return AttitudeTarget(min(target.thrust_N, thrust_max), q, target.body_rates_ff_rad_s)

    def run(self, reference, duration_s: float, until: Optional[Callable[[State], bool]] = None) -> State:
        """Fly ``reference`` (a Reference, or a function of mission time returning one) for
        ``duration_s`` (or until ``until(state)``); returns the last state."""
        if not self.active:
            raise RuntimeError("offboard control is not active: call start() first")
        self._reference = reference  # what the stream keeps flying while a command is waited for
        end = self.now_s() + duration_s
        while self.now_s() < end:
            self.step(reference)
            state = self.state()
            if until is not None and until(state):
                return state
            self._pace()
        return self.state()

    def fly_to(self, position_m, hold_s: float = 0.0, acceptance_radius_m: float = 0.1, yaw_rad: float = 0.0,
               timeout_s: float = 60.0) -> State:
        """Fly to ``position_m`` (thesis frame, relative to the offboard origin), then hold ``hold_s``."""
        ref = Reference(tuple(float(v) for v in position_m), yaw_rad=yaw_rad)
        state = self.run(ref, timeout_s, until=lambda s: math.dist(s.position_m, ref.position_m) <= acceptance_radius_m)
        if math.dist(state.position_m, ref.position_m) > acceptance_radius_m:
            raise SafetyAbort(f"did not reach {ref.position_m} within {acceptance_radius_m:g} m in {timeout_s:g} s")
        if hold_s > 0:
            state = self.run(ref, hold_s)
        return state

    # ------------------------------------------------------------------ external position
    def send_external_pose(self, position_m, q, velocity_m_s=None, time_s: Optional[float] = None) -> None:
        """Hand the bridge one pose of an external position source (a motion-capture client's):
        ``position_m`` in the thesis frame (world ENU: x east, y north, z up; the mocap's own
        origin, not the offboard origin), ``q`` (w, x, y, z) rotating body FLU into ENU,
        ``velocity_m_s`` ENU or None, ``time_s`` the measurement's time on the bridge's clock
        (default now). It only hands the pose over (safe from the mocap client's own thread): the
        bridge's forwarder sends the latest one at its next slot (ODOMETRY to PX4,
        VISION_POSITION_ESTIMATE to ArduPilot) in every wait, from ``connect`` on. Give the
        constructor ``external_position=ExternalPosition("api")`` and start handing poses over
        before ``connect``: it checks the estimator's parameters against poses already flowing."""
        if self.external is None:
            self.external = ExternalPosition("api")
        if time_s is None:
            time_s = self._clock() if self.lockstep else time.monotonic()
        self.external.submit(external_pose.pose_from_thesis(position_m, q, velocity_m_s, time_s))

    def _forward_pose(self) -> None:
        ext = self.external
        if ext is None or self.flavour is None:
            return
        pose = ext.due(self._clock(), getattr(self.telemetry, "truth", None))
        if pose is None:
            return
        link = self.link
        if self.flavour == "ardupilot":
            link.send(link.mav.vision_position_estimate_encode(**external_pose.vision_position_estimate_fields(pose)))
        else:
            link.send(link.mav.odometry_encode(**external_pose.odometry_fields(pose)))

    def _run_ticking(self, fn, *args, **kw):
        """A blocking link call whose waits tick (the setpoint stream and the pose forwarder go on)."""
        link = self.link
        original = link.wait_for

        def ticking_wait(predicate, timeout_s, what):
            self._wait(predicate, timeout_s, what)

        link.wait_for = ticking_wait
        try:
            return fn(link, *args, **kw)
        finally:
            link.wait_for = original

    def _start_external_position(self) -> None:
        """At connect, before anything is armed: the source gives poses, the forwarder runs, and the
        autopilot's estimator is set to fuse them (checked; set with ``allow_param_change``)."""
        ext = self.external
        t = self.telemetry
        if ext.source == "sim-truth":
            try:
                self._wait(lambda: getattr(t, "truth", None) is not None, TRUTH_WAIT_S, "the simulator's truth")
            except LinkError:
                raise LinkError("--external-position sim-truth relays a simulator's ground truth, but the vehicle "
                                f"sent none in {TRUTH_WAIT_S:g} s (PX4 SIH: HIL_STATE_QUATERNION, ArduPilot SITL: "
                                "SIM_STATE): a real vehicle needs a real position source (the Python API, "
                                "Offboard.send_external_pose); nothing was armed") from None
        # the estimator sees poses before it is told to use them
        self._wait_for_time(self._clock() + EXTERNAL_PRESTREAM_S)
        if ext.sent == 0:
            raise LinkError("the external position source gave no pose to forward; nothing was armed")
        self._check_external_params()

    def _check_external_params(self) -> None:
        ap = self._ap
        needs = ap.external_position_params(self.external)
        wrong = []
        for need in needs:
            value = self._run_ticking(lambda link, n=need.name: link.param_get(n))
            if not need.ok(value):
                wrong.append((need, value))
        if not wrong:
            return
        at_boot = [(n, v) for n, v in wrong if n.at_boot]
        if at_boot or not self.allow_param_change:
            items = at_boot or wrong
            text = "; ".join(f"{n.name} = {v:g}, needed {n.wanted(v):g} ({n.why})" for n, v in items)
            if at_boot:
                raise LinkError(f"the external position needs, before the autopilot boots: {text}. Set "
                                f"{'it' if len(items) == 1 else 'them'} and reboot the autopilot; nothing was armed")
            raise LinkError(f"the external position needs {text}. Set them, or let mavquad set them and restore "
                            "them at the end (--allow-param-change); nothing was armed")
        for need, value in wrong:
            want = need.wanted(value)
            got = self._run_ticking(lambda link, n=need.name, w=want: link.param_set(n, w))
            self.changed_params.append((need.name, value))
            if not need.ok(got):
                raise LinkError(f"the autopilot did not accept {need.name} = {want:g} (it reports {got:g}); "
                                "nothing was armed")
            log.info("external position: %s %g -> %g (restored at the end)", need.name, value, got)
        check = getattr(ap, "external_position_engaged", None)
        if check is not None:
            ok = lambda: check(self.telemetry, self.external)  # noqa: E731
            try:
                self._wait(ok, EXTERNAL_ENGAGE_S, "the estimator to fuse the external position")
            except LinkError:
                raise LinkError(f"the autopilot took the parameters but its estimate did not follow the external "
                                f"position within {EXTERNAL_ENGAGE_S:g} s; nothing was armed") from None

    def restore_params(self) -> None:
        """Put back every parameter the bridge changed (the external position's), while the
        forwarder still runs; said loudly, with the values, if it cannot."""
        changed, self.changed_params = self.changed_params, []
        if not changed:
            return
        failed = []
        for name, value in reversed(changed):
            try:
                got = self._run_ticking(lambda link, n=name, v=value: link.param_set(n, v))
                if got != value and not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-9):
                    failed.append(f"{name} (reports {got:g}, was {value:g})")
            except Exception as e:  # a lost link: say what is left to do by hand
                failed.append(f"{name} = {value:g} ({e})")
        self.restored_params = not failed
        if self.telemetry.armed and self.external is not None:
            # still flying (a hand-back in the air): the poses go on a moment so that the estimator
            # has its own sources again (PX4 SIH: GNSS, barometer) before they stop with the bridge
            try:
                self._wait_for_time(self._clock() + EXTERNAL_HANDOVER_S)
            except Exception as e:  # noqa: BLE001 - the link may be what failed
                log.warning("could not keep forwarding the external position after restoring: %s", e)
        if failed:
            log.error("could NOT restore the parameters: %s; set them back by hand", "; ".join(failed))
        else:
            log.info("restored %s", ", ".join(f"{n} = {v:g}" for n, v in changed))
