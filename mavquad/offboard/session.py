"""The offboard session: a controller stepped at the setpoint rate, its setpoints limited and sent.

MAVSDK's offboard plugin (start, stop, the attitude / rates / position setpoints), with what it
needs around it: the hover thrust that scales a thrust in newtons to the autopilot's normalized
thrust (the parameter at connect, then measured in Hold after take-off), the mission clock and
origin (from the moment the vehicle flies the bridge's setpoints), the pacing at ``rate_hz`` on
the wall clock or — in lockstep — one vehicle step per setpoint, and the setpoint limits
(``max_tilt_deg``, ``max_thrust_norm``). Each step asks the safety watch first
(``mavquad/offboard/watch.py``); the pose feed forwards at each step's end.

One step, from the controller to the wire: :meth:`OffboardSession.step` → the watch's
``check_step`` (the State, judged) → ``controller.position_loop`` (and ``attitude_loop`` →
``rate_setpoint_from_torque`` for ``rates``) → :meth:`OffboardSession.limit` →
``mavquad.link.setpoints.attitude_setpoint`` → :meth:`OffboardSession.send_attitude` →
``Connection.send`` (the ``position`` interface: ``position_setpoint`` →
SET_POSITION_TARGET_LOCAL_NED instead) → in lockstep :meth:`OffboardSession.wait_step` until
the step's ODOMETRY.
"""

from __future__ import annotations

import contextlib
import logging
import math
import statistics
import time
from typing import Callable, Optional

from mavquad.control.rates import rate_setpoint_from_torque
from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import euler_from_quaternion, quaternion_from_euler
from mavquad.link import ardupilot
from mavquad.link.connection import LinkError, LinkLost
from mavquad.link.setpoints import ATTITUDE_MASK, SetpointError, attitude_setpoint, position_setpoint
from mavquad.offboard.actions import HOVER_STILL_M_S, MAV_CMD_DO_SET_MODE
from mavquad.offboard.streams import BASIC_STATE, MAV_CMD_SET_MESSAGE_INTERVAL
from mavquad.offboard.watch import SafetyAbort
from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("mavquad.offboard")

ATTITUDE_TARGET = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
#: Setpoints stream this long before OFFBOARD is asked for (PX4 accepts it only with a stream).
PRESTREAM_S = 0.3
#: How long the autopilot's own thrust is watched in Hold after take-off to measure the hover thrust.
HOVER_MEASURE_S = 2.0
HOVER_SETTLE_S = 5.0  # waited for at most, after the take-off, for the vehicle to hover still
LOCKSTEP_RESEND_S = 0.01  # lockstep: a setpoint whose step's ODOMETRY did not come in this long is sent again
LOCKSTEP_LOST_S = 2.0  # lockstep: no step for this long (wall clock) is a lost link


def _peak_rss_mb() -> Optional[float]:
    try:
        import resource
    except ImportError:  # not POSIX
        return None
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)  # Linux: KiB


class OffboardSession:
    """The setpoint stream of one :class:`~mavquad.offboard.Offboard` (``ob``: its link, flavour,
    ``vehicle``, ``safety``, ``rate_hz``, ``on_step``, clocks and waits; its watch, actions,
    streams and pose feed)."""

    def __init__(self, ob, hover_thrust_norm: Optional[float], measure_hover: bool) -> None:
        self._ob = ob
        #: None: the autopilot's parameter (MPC_THR_HOVER / MOT_THST_HOVER) at connect, then the
        #: thrust the vehicle itself holds in Hold after take-off (``measure_hover``)
        self.hover_thrust_norm = hover_thrust_norm
        self.hover_thrust_source = "given" if hover_thrust_norm is not None else None
        self.measure_hover = measure_hover and hover_thrust_norm is None
        self.controller = None
        self.interface = None
        self.origin_enu = None
        self.t0_s = None
        #: streaming setpoints (from the pre-stream before OFFBOARD until control is handed over)
        self.active = False
        #: the reference flown while nothing else is: where offboard began, its heading
        self.hold_ref: Optional[Reference] = None
        #: what the stream keeps flying while a command is waited for (the last ``run``'s)
        self.reference = None
        #: this process's CPU while it streamed setpoints (start to hold): {"cpu_s", "wall_s", "percent_of_core"}
        self.streaming_cpu: Optional[dict] = None
        self._cpu_start = None
        self._next_tick = None
        self._last_setpoint = None
        self._attitude_target = None
        self._limits_cache = None

    # ------------------------------------------------------------------ hover thrust
    def read_hover_param(self) -> None:
        """At connect: the autopilot's hover thrust parameter, the first guess."""
        ob = self._ob
        name = "MPC_THR_HOVER" if ob.flavour == "px4" else "MOT_THST_HOVER"
        self.hover_thrust_norm = ob._run_lockstep(
            lambda link: link.param_get(name) if ob.flavour == "px4" else ardupilot.hover_thrust_norm(link))
        self.hover_thrust_source = f"parameter {name}"

    def measure_hover_thrust(self, duration_s: float = HOVER_MEASURE_S) -> Optional[float]:
        """The hover thrust the vehicle itself holds: the median of the autopilot's ATTITUDE_TARGET
        thrust (tilt-compensated) over ``duration_s`` of hovering. The parameter read at connect
        stays if too few samples come or the median is implausible. Returns the value used."""
        ob = self._ob
        t = ob.telemetry
        ob._run_lockstep(lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, ATTITUDE_TARGET, 20000))
        samples: list = []
        seen = [t.attitude_target_samples]

        def still() -> bool:  # the thrust of a vehicle still settling after the climb is not its hover thrust
            v = t.velocity_ned
            return v is not None and abs(v[2]) < HOVER_STILL_M_S and abs(v[0]) + abs(v[1]) < 2 * HOVER_STILL_M_S

        try:
            ob._wait(still, HOVER_SETTLE_S, "the vehicle to hover still")
        except LinkError:
            log.warning("the vehicle did not settle within %g s after take-off: measuring the hover thrust anyway",
                        HOVER_SETTLE_S)
        end = ob._clock() + duration_s
        while ob._clock() < end:
            if t.attitude_target_samples != seen[0]:
                seen[0] = t.attitude_target_samples
                q = t.q_ned_frd
                if q is not None and still():
                    w, x, y, z = q
                    samples.append(t.attitude_target_thrust * (1.0 - 2.0 * (x * x + y * y)))  # x cos(tilt)
            ob._tick()
        restore = -1 if ob.streams.trim_streams and ob.lockstep else 0
        ob._run_lockstep(lambda link: link.command(MAV_CMD_SET_MESSAGE_INTERVAL, ATTITUDE_TARGET, restore))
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

    # ------------------------------------------------------------------ start and stop
    def start(self, controller, interface: str = "attitude") -> None:
        """Stream the controller's setpoints, then switch to OFFBOARD (PX4 needs the stream first)
        while the stream goes on; GUIDED (ArduPilot) is already the mode since take-off."""
        ob = self._ob
        if interface not in getattr(controller, "interfaces", ()):
            raise ValueError(f"controller {getattr(controller, 'name', controller)!r} does not support interface "
                             f"{interface!r} (it supports {', '.join(controller.interfaces)})")
        if interface == "direct":
            raise ValueError("the 'direct' interface is in-process only (mavquad sim); over MAVLink use "
                             "'attitude' or 'rates'")
        if ob.position_only and interface != "position":
            raise ValueError(f"this Offboard was made with position_only=True (ArduPilot's thrust semantics were not "
                             f"checked): it flies only the 'position' interface, not {interface!r}")
        needs = set(getattr(controller, "telemetry_needs", ())) - BASIC_STATE
        missing = needs - ob.telemetry.available()
        if missing:
            raise LinkError(f"controller {getattr(controller, 'name', controller)!r} needs {', '.join(sorted(missing))} "
                            "but the vehicle's telemetry gives none (acceleration comes from HIGHRES_IMU, angular "
                            "acceleration from successive body rates)")
        self.controller, self.interface = controller, interface
        self._begin(controller)
        self.reference = None
        ap = ob._ap
        watch = ob.watch
        offboard = ap.custom_mode(ap.OFFBOARD_MODE)
        self._next_tick = None
        if ob.streams.requested_streams and not ob.lockstep:
            ob.streams.check_streams()  # the vehicle is ready now (PX4 streams no attitude before)
            ob.streams.withdraw_repeated_attitude()
        self.active = True
        self._cpu_start = (time.process_time(), time.monotonic())
        if ob.telemetry.custom_mode == offboard:  # ArduPilot: GUIDED since take-off
            watch.allowed_modes = frozenset((offboard,))
            self.step(self.hold_ref)
            return
        hold = ob.telemetry.custom_mode
        watch.allowed_modes = frozenset((hold, offboard))
        with self._not_recorded():  # proof of life, not yet the mission
            ob._wait_for_time(ob._clock() + PRESTREAM_S)
            how = ob.actions.command(f"mode {ap.OFFBOARD_MODE}", MAV_CMD_DO_SET_MODE,
                                     ap.set_mode_params(ob.link, ap.OFFBOARD_MODE),
                                     confirmed=ob.actions.mode_is(ap.OFFBOARD_MODE), retry_not_now_s=3.0,
                                     done_when_accepted=True)
        if how == "confirmed":
            watch.allowed_modes = frozenset((offboard,))
        else:
            watch.confirm_by_heartbeat(offboard)
        # The mission begins when the vehicle flies the bridge's setpoints (it switched at the ACK,
        # or the heartbeat showed it): time, origin and controller start from here.
        self._begin(controller)
        self._next_tick = None

    def _begin(self, controller) -> None:
        """Mission time, origin and the controller's memory start here; the hold reference is here."""
        self.origin_enu = self._ob.telemetry.state(0.0).position_m
        self.t0_s = None
        self.t0_s = self.now_s()
        here = self.state()
        controller.reset(here, 0.0)
        self.hold_ref = Reference((0.0, 0.0, 0.0), yaw_rad=here.euler_rad[2])

    @contextlib.contextmanager
    def _not_recorded(self):
        """Steps that are not the mission's (the pre-stream, the hand-over to Hold): no ``on_step``."""
        ob = self._ob
        on_step, ob.on_step = ob.on_step, None
        try:
            yield
        finally:
            ob.on_step = on_step

    def hold(self) -> None:
        """Leave offboard control into the autopilot's own position hold (the stream goes on until
        the vehicle shows the mode)."""
        ob = self._ob
        watch = ob.watch
        self.note_cpu()
        ap = ob._ap
        offboard, hold = ap.custom_mode(ap.OFFBOARD_MODE), ap.custom_mode(ap.HOLD_MODE)
        watch.confirm_mode = None
        watch.allowed_modes = frozenset((offboard, hold))
        with self._not_recorded():  # the mission is over: the hand-over is not recorded
            ob.actions.set_mode(ap.HOLD_MODE)
        self.active = False
        watch.allowed_modes = frozenset((hold,))

    def note_cpu(self) -> None:
        """``streaming_cpu`` from ``start`` until now (once)."""
        if self._cpu_start is None:
            return
        cpu0, wall0 = self._cpu_start
        cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
        self.streaming_cpu = {"cpu_s": cpu, "wall_s": wall, "percent_of_core": 100.0 * cpu / wall if wall > 0 else None,
                              "peak_rss_mb": _peak_rss_mb()}  # the process's peak so far: the flight's, before any figure
        self._cpu_start = None

    # ------------------------------------------------------------------ mission clock and state
    def now_s(self) -> float:
        """Mission time: the vehicle's clock (lockstep) or the wall clock, from offboard start."""
        ob = self._ob
        base = ob.link.telemetry.time_boot_ms / 1000.0 if ob.lockstep else time.monotonic()
        return base - (self.t0_s or 0.0)

    def state(self) -> State:
        return self._ob.link.telemetry.state(self.now_s(), self.origin_enu or (0.0, 0.0, 0.0))

    # ------------------------------------------------------------------ stepping
    def step(self, reference) -> AttitudeTarget:
        """One control step: read telemetry, watch the vehicle, check safety, compute, limit, send.
        ``reference``: a Reference, or a function of mission time returning one (a trajectory's
        ``reference``), sampled at this step's state time."""
        ob = self._ob
        if not ob.lockstep:
            ob.link.poll(0.0)
        state = ob.watch.check_step()
        limits = self._limits()
        if not isinstance(reference, Reference):
            reference = reference(state.t_s)
        if self.interface == "position":
            return self._step_position(state, reference)
        target = self.controller.position_loop(state.t_s, state, reference)
        target = self.limit(target, limits)
        if self.interface == "rates":
            # the controller's own attitude law offboard; its torque -> a body-rate setpoint
            wrench = self.controller.attitude_loop(state.t_s, state, target)
            rates = rate_setpoint_from_torque(ob.vehicle, state.body_rates_rad_s, wrench.torque_Nm)
            target = AttitudeTarget(target.thrust_N, target.attitude_q, rates)
        try:
            f = attitude_setpoint(target, limits[5], self.hover_thrust_norm, self.interface)
        except SetpointError as e:
            raise SafetyAbort(f"the controller produced an invalid setpoint from a valid state: {e}") from e
        self.send_attitude(f.type_mask, f.q, f.body_rates_frd, f.thrust)
        return self._sent(state, reference, target)

    def _sent(self, state: State, reference: Reference, target):
        """After a step's setpoint went out: the pose forwarder, the lockstep step, the record."""
        ob = self._ob
        feed = ob.external_feed
        if feed.external is not None:
            feed.forward()
        if ob.lockstep:
            self.wait_step()
        if ob.on_step is not None:
            ob.on_step(state.t_s, state, reference, target)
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
        link = self._ob.link
        t = link.telemetry
        link.send(link.mav.set_position_target_local_ned_encode(
            t.time_boot_ms & 0xFFFFFFFF, t.system_id or 1, 1, f.coordinate_frame, f.type_mask, *f.position_ned_m,
            *f.velocity_ned_m_s, *f.acceleration_ned_m_s2, f.yaw_rad, f.yaw_rate_rad_s))
        return self._sent(state, reference, target)

    def _limits(self) -> tuple:
        """(safety, vehicle, hover thrust, cos of the setpoint tilt limit + 1e-6, the thrust limit
        [N], the vehicle's weight [N]): what each step's setpoint is limited by, computed again only
        when one of the first three changes. The cosine margin sends every case near the boundary
        to the exact degree rule."""
        c = self._limits_cache
        ob = self._ob
        safety, vehicle, hover = ob.safety, ob.vehicle, self.hover_thrust_norm
        if c is None or c[0] is not safety or c[1] is not vehicle or c[2] != hover:
            c = self._limits_cache = (
                safety, vehicle, hover, math.cos(math.radians(safety.max_tilt_deg)) + 1e-6,
                safety.max_thrust_norm * vehicle.weight_N / hover, vehicle.weight_N)
        return c

    def limit(self, target: AttitudeTarget, limits: Optional[tuple] = None) -> AttitudeTarget:
        """``target`` within ``max_tilt_deg`` (roll and pitch scaled by limit / tilt) and the thrust
        limit; the same object when nothing changes."""
        if limits is None:
            limits = self._limits()
        max_tilt_deg = limits[0].max_tilt_deg
        q = target.attitude_q
        qw, qx, qy, qz = q
        # cos(tilt) = cos(phi) cos(theta) = 1 - 2 (qx^2 + qy^2) / |q|^2: far inside the limit
        # (the usual case) nothing changes, and the Euler angles are not needed; the 1e-6 margin
        # leaves the boundary cases to the exact Euler test
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        if not (n2 > 0.0 and 1.0 - 2.0 * (qx * qx + qy * qy) / n2 > limits[3]):
            phi, theta, psi = euler_from_quaternion(*q)
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta)))))
            if tilt > max_tilt_deg:
                k = max_tilt_deg / tilt
                q = quaternion_from_euler(phi * k, theta * k, psi)
        thrust_max = limits[4]
        if target.thrust_N <= thrust_max and q is target.attitude_q:
            return target
        return AttitudeTarget(min(target.thrust_N, thrust_max), q, target.body_rates_ff_rad_s)

    def run(self, reference, duration_s: float, until: Optional[Callable[[State], bool]] = None) -> State:
        """Fly ``reference`` (a Reference, or a function of mission time returning one) for
        ``duration_s`` (or until ``until(state)``); returns the last state."""
        if not self.active:
            raise RuntimeError("offboard control is not active: call start() first")
        self.reference = reference  # what the stream keeps flying while a command is waited for
        end = self.now_s() + duration_s
        while self.now_s() < end:
            self.step(reference)
            state = self.state()
            if until is not None and until(state):
                return state
            self.pace()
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

    # ------------------------------------------------------------------ the setpoint clock
    def pace(self) -> None:
        """Realtime: wait for the next control tick (a no-op in lockstep)."""
        ob = self._ob
        if ob.lockstep:
            return
        period = 1.0 / ob.rate_hz
        now = time.monotonic()
        nxt = self._next_tick
        nxt = now + period if nxt is None else nxt + period
        if nxt < now - period:
            nxt = now  # fell behind by more than a period: do not burst
        self._next_tick = nxt
        delay = nxt - time.monotonic()
        if delay > 0:
            # Sleep to the tick; step() reads what came meanwhile, first thing. The state a step
            # flies on is the same as if each datagram had been read on arrival, and the bridge
            # wakes once a tick instead of once a datagram: PX4's onboard streams at 250 Hz are
            # ~860 datagrams a second, and a wake-up (the switch, the cold caches, the select and
            # the empty read after it) cost more than the decode of the message it brought. What
            # it costs: a receive time (TIMESYNC's round trip, the state's age) is the step's,
            # late by up to one period.
            time.sleep(delay)

    def send_attitude(self, mask, q, rates, thrust) -> None:
        """SET_ATTITUDE_TARGET; where the link packs at send, one message object refilled each step."""
        link = self._ob.link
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

    def step_idle(self) -> None:
        """One lockstep step with a proof-of-life setpoint that PX4 ignores outside OFFBOARD."""
        t = self._ob.telemetry
        q = t.q_ned_frd or (1.0, 0.0, 0.0, 0.0)
        self.send_attitude(ATTITUDE_MASK, q, (0.0, 0.0, 0.0), 0.0)
        self.wait_step()

    def wait_step(self) -> None:
        """Until the step's ODOMETRY. Over a network link a setpoint or its ODOMETRY may be lost
        (a lossy radio, tests/faultproxy.py): after LOCKSTEP_RESEND_S without it the setpoint is
        sent again (if only the ODOMETRY was lost, the vehicle steps twice: a longer step, as a
        late packet would make it); nothing for LOCKSTEP_LOST_S is a lost link."""
        ob = self._ob
        t = ob.link.telemetry
        before = t.odometry_time_us
        start = sent = time.monotonic()
        while True:
            ob.link.poll(0.002)
            if t.odometry_time_us > before:
                return
            now = time.monotonic()
            if now - start > LOCKSTEP_LOST_S:
                raise LinkLost("the lockstep SITL stopped stepping")
            if now - sent > LOCKSTEP_RESEND_S and self._last_setpoint is not None:
                ob.link.send(self._last_setpoint)
                ob.link.quality.lockstep_resends += 1
                sent = now
