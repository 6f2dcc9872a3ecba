"""``Offboard``: the one object a script makes, the parts it is made of, and the waits they share.

As MAVSDK's ``System`` with its plugins around it, an ``Offboard`` owns the link (one
``Connection``), the autopilot's flavour, the configuration and the two clocks, and composes
five parts, one job each:

=================  ====================================  ===================================
part               job                                   MAVSDK
=================  ====================================  ===================================
``streams``        the telemetry asked for, and checked  telemetry (``set_rate_*``)
``actions``        arm, take off, modes, land; commands  action (and its command sender)
``session``        a controller stepped, limited, sent   offboard
``watch``          takeover, safety rules, hand-back     (the user's own, there)
``external_feed``  poses to the estimator, its params    mocap (and param, for it)
=================  ====================================  ===================================

What joins them is here: **waiting without gaps** (:meth:`Offboard._wait`). Whatever a part
waits for (an ACK, a height, a heartbeat), each tick of the wait is a control step while the
session streams (paced at the control rate: PX4 drops OFFBOARD after COM_OF_LOSS_T without
it), else a lockstep step or a short read of the link, the pose feed's slot and the watch's
look at the vehicle. The public methods are the parts' own (``Offboard.arm`` is
``VehicleActions.arm``), and so are the attributes a script reads (``hand_back_result``,
``hover_thrust_norm``, ...): they read through to the part that keeps them.
"""

from __future__ import annotations

import functools
import gc
import math
import time
from typing import Callable, Optional

from mavquad.link import ardupilot, px4
from mavquad.link.connection import Connection, LinkError
from mavquad.link.external_pose import ExternalPosition
from mavquad.offboard.actions import VehicleActions
from mavquad.offboard.external import ExternalPositionFeed
from mavquad.offboard.session import OffboardSession
from mavquad.offboard.streams import LinkStreams
from mavquad.offboard.watch import Safety, SafetyAbort, SafetyWatch
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams
from pymavlink.dialects.v20 import common as mavlink

MAV_AUTOPILOT_PX4 = mavlink.MAV_AUTOPILOT_PX4
MAV_AUTOPILOT_ARDUPILOTMEGA = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA


class _PartAttribute:
    """An attribute of ``Offboard`` kept by one of its parts: read and written through to it."""

    def __init__(self, part: str, name: Optional[str] = None) -> None:
        self.part, self.name = part, name

    def __set_name__(self, owner, name: str) -> None:
        self.name = self.name or name

    def __get__(self, ob, owner=None):
        if ob is None:
            return self
        return getattr(getattr(ob, self.part), self.name)

    def __set__(self, ob, value) -> None:
        setattr(getattr(ob, self.part), self.name, value)


def _part_method(part: str, method):
    """``Offboard``'s method that is ``method`` of its part ``part`` (same signature and docstring)."""
    name = method.__name__

    @functools.wraps(method)
    def call(self, *args, **kw):
        return getattr(getattr(self, part), name)(*args, **kw)

    return call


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
    Its parts (``streams``, ``actions``, ``session``, ``watch``, ``external_feed``): see
    ``mavquad/offboard/bridge.py``.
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
        # lockstep: the vehicle's clock moves only when stepped, and the session's wait_step bounds that itself
        self.link = Connection(url, transport=transport, tlog=tlog, heartbeat_timeout_s=None if lockstep else 3.0,
                               signing_key=signing_key)
        self.link.quality.expected_setpoint_hz = rate_hz
        self.lockstep = lockstep
        self.vehicle = vehicle
        self.rate_hz = rate_hz
        self.safety = safety
        self.allow_param_change = allow_param_change
        # Only SET_POSITION_TARGET_LOCAL_NED will be flown (the autopilot's own controller): no
        # thrust setpoint, so ArduPilot's GUID_OPTIONS thrust bit is neither demanded nor set.
        self.position_only = position_only
        self.ready_timeout_s = ready_timeout_s
        self.flavour = None
        self.on_step = on_step  # called with (t, state, reference, target) after each setpoint
        self.streams = LinkStreams(self, trim_streams, servo_output_hz, truth)
        self.actions = VehicleActions(self)
        self.session = OffboardSession(self, hover_thrust_norm, measure_hover)
        self.watch = SafetyWatch(self)
        self.external_feed = ExternalPositionFeed(self, external_position)

    # What a script reads (and the CLI's summary), kept by the parts.
    hover_thrust_norm = _PartAttribute("session")
    hover_thrust_source = _PartAttribute("session")
    measure_hover = _PartAttribute("session")
    controller = _PartAttribute("session")
    interface = _PartAttribute("session")
    origin_enu = _PartAttribute("session")
    t0_s = _PartAttribute("session")
    active = _PartAttribute("session")
    streaming_cpu = _PartAttribute("session")
    _hold_ref = _PartAttribute("session", "hold_ref")
    in_control = _PartAttribute("watch")
    taken_over = _PartAttribute("watch")
    hand_back_result = _PartAttribute("watch")
    trim_streams = _PartAttribute("streams")
    servo_output_hz = _PartAttribute("streams")
    ask_truth = _PartAttribute("streams")
    truth_request = _PartAttribute("streams")
    requested_streams = _PartAttribute("streams")
    stream_rates_hz = _PartAttribute("streams")
    external = _PartAttribute("external_feed")
    changed_params = _PartAttribute("external_feed")
    restored_params = _PartAttribute("external_feed")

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
        watch = self.watch
        if exc_type is not None and watch.in_control and watch.taken_over is None:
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
        elif t.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            self.flavour = "ardupilot"
            if not self.position_only:
                ardupilot.check_thrust_semantics(self.link, self.allow_param_change)
        else:
            raise LinkError(f"autopilot type {t.autopilot} is neither PX4 ({MAV_AUTOPILOT_PX4}) nor ArduPilot "
                            f"({MAV_AUTOPILOT_ARDUPILOTMEGA})")
        self.streams.request_at_connect()
        if self.external_feed.external is not None:
            self.external_feed.start()
        if self.session.hover_thrust_norm is None:
            self.session.read_hover_param()
        if not self.lockstep:
            # A full garbage collection scans every live object, pymavlink's dialect tables too:
            # 0.1-0.7 s measured mid-flight (gen-2 passes as the record grows), a hole in the
            # 250 Hz setpoint stream that a loaded machine stretches towards COM_OF_LOSS_T.
            # Collect once now, while nothing streams, and freeze what lives: the flight's own
            # collections then scan only what the flight makes.
            gc.collect()
            gc.freeze()

    @property
    def telemetry(self):
        return self.link.telemetry

    @property
    def _ap(self):
        """The flavour's module (``mavquad.link.px4`` / ``mavquad.link.ardupilot``)."""
        return ardupilot if self.flavour == "ardupilot" else px4

    def _clock(self) -> float:
        """The clock waits count on: the vehicle's (lockstep) or the wall clock."""
        return self.link.telemetry.odometry_time_us * 1e-6 if self.lockstep else time.monotonic()

    # ------------------------------------------------------------------ waiting without gaps
    def _tick(self) -> None:
        """One unit of waiting: a control step while streaming (paced at the control rate), else a
        lockstep step with a proof-of-life setpoint, else a short read of the link. The vehicle is
        watched at each."""
        session = self.session
        if session.active:
            session.step(session.hold_ref if session.reference is None else session.reference)
            session.pace()
            return
        feed = self.external_feed
        if self.lockstep:
            session.step_idle()
        else:
            self.link.poll(0.005 if feed.external is not None else 0.02)  # the forwarder's slots are 20-30 ms
        feed.forward()
        self.watch.check()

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

    def _wait_for_time(self, until: float) -> None:
        while self._clock() < until:
            self._tick()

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

    def _run_lockstep(self, fn, *args, **kw):
        """A blocking link call (parameters, stream requests): over a lockstep link the answer
        comes once the vehicle has stepped."""
        if not self.lockstep:
            return fn(self.link, *args, **kw)
        return self._run_ticking(fn, *args, **kw)

    # ------------------------------------------------------------------ the parts' methods
    now_s = _part_method("session", OffboardSession.now_s)
    require_telemetry = _part_method("streams", LinkStreams.require_telemetry)
    check_streams = _part_method("streams", LinkStreams.check_streams)
    wait_ready = _part_method("streams", LinkStreams.wait_ready)
    arm = _part_method("actions", VehicleActions.arm)

    def takeoff(self, altitude_m: float, timeout_s: float = 40.0) -> None:
        """Take off to ``altitude_m`` above home and wait there (PX4: until it holds in Hold); then
        (``measure_hover``) measure the hover thrust the vehicle holds there."""
        self.actions.takeoff(altitude_m, timeout_s)
        if self.session.measure_hover:
            self.session.measure_hover_thrust()

    measure_hover_thrust = _part_method("session", OffboardSession.measure_hover_thrust)
    hold = _part_method("session", OffboardSession.hold)
    land = _part_method("actions", VehicleActions.land)
    hand_back = _part_method("watch", SafetyWatch.hand_back)
    start = _part_method("session", OffboardSession.start)
    state = _part_method("session", OffboardSession.state)
    step = _part_method("session", OffboardSession.step)
    run = _part_method("session", OffboardSession.run)
    fly_to = _part_method("session", OffboardSession.fly_to)
    send_external_pose = _part_method("external_feed", ExternalPositionFeed.submit)
    restore_params = _part_method("external_feed", ExternalPositionFeed.restore_params)
    # the session's own names from before the split, which the tests use
    _limit = _part_method("session", OffboardSession.limit)
    _step_idle = _part_method("session", OffboardSession.step_idle)
