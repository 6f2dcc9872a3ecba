"""The Python API for offboard mission scripts: a controller of the thesis flying a vehicle
over MAVLink, handing control back to the autopilot on exit, error or Ctrl-C.

    from mavquad.offboard import Offboard
    from mavquad.control.pid import PIDController
    with Offboard("udpin:0.0.0.0:14540", tlog_path="runs/x/flight.tlog") as ob:
        ob.arm()
        ob.takeoff(2.5)
        ob.start(PIDController(ob.vehicle), interface="attitude")
        ob.fly_to((1.0, 1.0, 1.0), hold_s=5.0)     # thesis frame, relative to where offboard began
        ob.land()

Waypoints are in the thesis frame (x east, y north, z up) relative to the point where
offboard control began. The control loop runs at ``rate_hz`` on the wall clock, or — against
the embedded SITL in lockstep — one step per setpoint, on the vehicle's clock (each step
ends with the vehicle's ODOMETRY). The flavour comes from the HEARTBEAT: PX4 (OFFBOARD,
MPC_THR_HOVER) or ArduPilot (GUIDED with GUID_OPTIONS bit 3, MOT_THST_HOVER; see
``link/ardupilot.py``, not yet flown against a real ArduCopter from this code).

Safety (every step): telemetry older than ``telemetry_timeout_s``, a position outside the
geofence box around the offboard origin, a measured tilt beyond ``max_attitude_deg`` (loss of
control), or any exception → control handed back (Hold, or
Land if ``on_abort="land"``) and said so; setpoints are limited to ``max_tilt_deg`` and
``max_thrust_norm`` before they are sent.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

from mavquad.control.rates import rate_setpoint_from_torque
from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import euler_from_quaternion, quaternion_from_euler
from mavquad.link import ardupilot, px4
from mavquad.link.connection import Connection, LinkError
from mavquad.link.setpoints import SetpointError, attitude_setpoint
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams

log = logging.getLogger("mavquad.offboard")


#: Streams a lockstep run can do without (state from ODOMETRY, landed state from
#: EXTENDED_SYS_STATE, acceleration from HIGHRES_IMU stay): ATTITUDE, ATTITUDE_QUATERNION,
#: LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_RAW_INT, ALTITUDE, ATTITUDE_TARGET,
#: POSITION_TARGET_LOCAL_NED, VFR_HUD, SYSTEM_TIME, GPS_GLOBAL_ORIGIN, SCALED_PRESSURE.
TRIMMED_STREAMS = (30, 31, 32, 33, 24, 141, 83, 85, 74, 2, 49, 29)
#: Trimmed too at start() when the controller does not need the acceleration (telemetry_needs).
HIGHRES_IMU = 105


class SafetyAbort(RuntimeError):
    """The flight was stopped by a safety rule; control went back to the autopilot."""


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
    def __init__(self, url: Optional[str] = None, *, transport=None, lockstep: bool = False, tlog=None,
                 vehicle: QuadrotorParams = THESIS_QUADROTOR, rate_hz: float = 250.0, safety: Safety = Safety(),
                 hover_thrust_norm: Optional[float] = None, allow_param_change: bool = False,
                 trim_streams: bool = False, servo_output_hz: Optional[float] = None,
                 on_step: Optional[Callable] = None, signing_key: Optional[bytes] = None) -> None:
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
            raise ValueError(f"rate_hz must be in (0, 1000], got {rate_hz!r}")
        self.link = Connection(url, transport=transport, tlog=tlog, signing_key=signing_key)
        self.link.quality.expected_setpoint_hz = rate_hz
        self.lockstep = lockstep
        self.vehicle = vehicle
        self.rate_hz = rate_hz
        self.safety = safety
        self.hover_thrust_norm = hover_thrust_norm  # None: read MPC_THR_HOVER / MOT_THST_HOVER at connect
        self.allow_param_change = allow_param_change
        self.trim_streams = trim_streams
        # SERVO_OUTPUT_RAW rate to ask for (PX4 streams 10 Hz on the onboard link): the motor
        # forces of the record and the tlog, e.g. the control rate for a chattering index.
        if servo_output_hz is not None and not (math.isfinite(servo_output_hz) and 0 < servo_output_hz <= 1000):
            raise ValueError(f"servo_output_hz must be in (0, 1000], got {servo_output_hz!r}")
        self.servo_output_hz = servo_output_hz
        self.flavour = None
        self.on_step = on_step  # called with (t, state, reference, target) after each setpoint
        self.controller = None
        self.interface = None
        self.origin_enu = None
        self.t0_s = None
        self.active = False
        self._last_state_time_ms = None

    # ------------------------------------------------------------------ lifecycle
    connect_timeout_s = 20.0

    def __enter__(self) -> "Offboard":
        try:
            self.connect(self.connect_timeout_s)
        except BaseException:
            self.link.close()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None and self.active:
            why = "interrupted (Ctrl-C)" if exc_type is KeyboardInterrupt else f"{exc_type.__name__}: {exc}"
            self.hand_back(why)
        self.link.close()
        return False

    def connect(self, timeout_s: float = 20.0) -> None:
        """Wait for the vehicle, detect its flavour (PX4 or ArduPilot), read its hover thrust."""
        t = self.link.wait_vehicle(timeout_s)
        if t.autopilot == 12:
            self.flavour = "px4"
        elif t.autopilot == 3:
            self.flavour = "ardupilot"
            ardupilot.check_thrust_semantics(self.link, self.allow_param_change)
        else:
            raise LinkError(f"autopilot type {t.autopilot} is neither PX4 (12) nor ArduPilot (3)")
        self._wait(lambda: t.has_state and t.home is not None, 10.0, "position, attitude and home telemetry")
        if self.trim_streams and self.lockstep:
            # The state comes from the per-step ODOMETRY: switch off the streams that repeat it
            # (a lockstep run is as fast as the messages it has to parse).
            for msg_id in TRIMMED_STREAMS:
                self._run_lockstep(lambda link, m=msg_id: link.command(511, m, -1))
        if self.servo_output_hz is not None:
            result = self._run_lockstep(lambda link: link.command(511, 36, 1e6 / self.servo_output_hz))
            if result != 0:
                log.warning("the autopilot refused SERVO_OUTPUT_RAW at %g Hz (MAV_RESULT %s)", self.servo_output_hz,
                            result)
        if self.hover_thrust_norm is None:
            self.hover_thrust_norm = self._run_lockstep(
                lambda link: link.param_get("MPC_THR_HOVER") if self.flavour == "px4"
                else ardupilot.hover_thrust_norm(link))

    @property
    def telemetry(self):
        return self.link.telemetry

    def now_s(self) -> float:
        """Mission time: the vehicle's clock (lockstep) or the wall clock, from offboard start."""
        base = self.link.telemetry.time_boot_ms / 1000.0 if self.lockstep else time.monotonic()
        return base - (self.t0_s or 0.0)

    def _wait(self, predicate, timeout_s: float, what: str) -> None:
        """Wait for ``predicate``; in lockstep the vehicle only moves while we step it."""
        if not self.lockstep:
            self.link.wait_for(predicate, timeout_s, what)
            return
        t = self.telemetry
        deadline_us = t.odometry_time_us + int(round(timeout_s * 1e6))  # the vehicle's clock, whatever its step
        while not predicate():
            if t.odometry_time_us >= deadline_us:
                raise LinkError(f"timed out after {timeout_s:g} s (vehicle time) waiting for {what}")
            self._step_idle()

    def _step_idle(self) -> None:
        """One lockstep step with a proof-of-life setpoint that PX4 ignores outside OFFBOARD."""
        t = self.telemetry
        q = t.q_ned_frd or (1.0, 0.0, 0.0, 0.0)
        self._send_attitude(7, q, (0.0, 0.0, 0.0), 0.0)
        self._wait_step()

    def _wait_step(self) -> None:
        t = self.link.telemetry
        before = t.odometry_time_us
        for _ in range(200):
            self.link.poll(0.01)
            if t.odometry_time_us > before:
                return
        raise LinkError("the lockstep SITL stopped stepping")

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
            return
        m = msg[1]
        m.time_boot_ms = t.time_boot_ms & 0xFFFFFFFF
        m.target_system = t.system_id or 1
        m.type_mask = mask
        m.q = list(q)
        m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate = rates
        m.thrust = thrust
        link.send(m)

    _attitude_target = None

    # ------------------------------------------------------------------ autopilot actions
    def _run_lockstep(self, fn, *args, **kw):
        """Commands over a lockstep link: the ACK comes once the vehicle has stepped."""
        if not self.lockstep:
            return fn(self.link, *args, **kw)
        link = self.link
        original = link.wait_for

        def stepping_wait(predicate, timeout_s, what):
            self._wait(predicate, timeout_s, what)

        link.wait_for = stepping_wait
        try:
            return fn(link, *args, **kw)
        finally:
            link.wait_for = original

    @property
    def _ap(self):
        return ardupilot if self.flavour == "ardupilot" else px4

    def arm(self) -> None:
        if self.flavour == "ardupilot":
            self._run_lockstep(ardupilot.set_mode, "GUIDED")  # setpoints fly in GUIDED; take off from it
        self._run_lockstep(self._ap.arm)

    def takeoff(self, altitude_m: float) -> None:
        self._run_lockstep(self._ap.takeoff, altitude_m)

    def land(self) -> None:
        self.active = False
        self._run_lockstep(self._ap.land)

    def hold(self) -> None:
        self.active = False
        self._run_lockstep(self._ap.set_mode, "HOLD" if self.flavour != "ardupilot" else "BRAKE")

    def hand_back(self, why: str) -> None:
        """Stop offboard control: Hold (or Land) and say why."""
        action = "LAND" if self.safety.on_abort == "land" else "HOLD"
        log.warning("handing control back to the autopilot (%s): %s", action, why)
        self.active = False
        try:
            if action == "LAND":
                self._run_lockstep(self._ap.land, wait_disarm=False)
            elif self.flavour == "ardupilot":
                self._run_lockstep(ardupilot.set_mode, "BRAKE")
            else:
                self._run_lockstep(px4.set_mode, "HOLD")
        except LinkError as e:
            log.error("the autopilot did not confirm %s: %s", action, e)

    # ------------------------------------------------------------------ offboard control
    def start(self, controller, interface: str = "attitude") -> None:
        """Stream the controller's setpoints, then switch to OFFBOARD (PX4 needs the stream first)."""
        if interface not in getattr(controller, "interfaces", ()):
            raise ValueError(f"controller {getattr(controller, 'name', controller)!r} does not support interface "
                             f"{interface!r} (it supports {', '.join(controller.interfaces)})")
        if interface == "direct":
            raise ValueError("the 'direct' interface is in-process only (mavquad sim); over MAVLink use "
                             "'attitude' or 'rates'")
        needs = set(getattr(controller, "telemetry_needs", ())) - {"position", "velocity", "attitude", "body_rates"}
        missing = needs - self.telemetry.available()
        if missing:
            raise LinkError(f"controller {getattr(controller, 'name', controller)!r} needs {', '.join(sorted(missing))} "
                            "but the vehicle's telemetry gives none (acceleration comes from HIGHRES_IMU, angular "
                            "acceleration from successive body rates)")
        self.controller, self.interface = controller, interface
        if self.trim_streams and self.lockstep and "acceleration" not in getattr(controller, "telemetry_needs", ()):
            # nothing reads the IMU from here on: one stream fewer to pack, parse and log
            if self._run_lockstep(lambda link: link.command(511, HIGHRES_IMU, -1)) == 0:
                self.telemetry.specific_force_frd = None  # no stale acceleration in the State
        state = self.telemetry.state(0.0)
        self.origin_enu = state.position_m
        self.t0_s = None
        self.t0_s = self.now_s()
        here = self.state()
        controller.reset(here, 0.0)
        self._hold_ref = Reference((0.0, 0.0, 0.0), yaw_rad=here.euler_rad[2])
        self.step(self._hold_ref)
        self.active = True
        if self.flavour == "ardupilot":
            if ardupilot.current_mode(self.link) != "GUIDED":
                self._run_lockstep(ardupilot.set_mode, "GUIDED")
        else:
            self._run_lockstep(px4.set_mode, "OFFBOARD")

    def state(self) -> State:
        return self.link.telemetry.state(self.now_s(), self.origin_enu or (0.0, 0.0, 0.0))

    def step(self, reference: Reference) -> AttitudeTarget:
        """One control step: read telemetry, check safety, compute, limit, send."""
        if not self.lockstep:
            link, t = self.link, self.link.telemetry
            link.poll(0.0)
            if time.monotonic() - t.last_state_wall_s > self.safety.telemetry_timeout_s:
                raise SafetyAbort(f"no telemetry for more than {self.safety.telemetry_timeout_s:g} s")
            if self.safety.max_latency_ms is not None:
                why = link.quality.latency_exceeded(self.safety.max_latency_ms)
                if why:
                    raise SafetyAbort(why)
        state = self.state()
        fence = self.safety.geofence_m
        x, y, z = state.position_m
        if abs(x) > fence or abs(y) > fence or abs(z) > fence:
            raise SafetyAbort(f"geofence: {tuple(round(v, 2) for v in state.position_m)} m is outside the "
                              f"{fence:g} m box around the offboard origin")
        limits = self._limits()
        phi, theta, _ = state.euler_rad
        cos_tilt = math.cos(phi) * math.cos(theta)
        if not cos_tilt > limits[3]:  # not far inside the limit: the exact rule decides
            tilt_deg = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))
            if tilt_deg > self.safety.max_attitude_deg:
                raise SafetyAbort(f"loss of control: the vehicle is tilted {tilt_deg:.1f}°, beyond "
                                  f"{self.safety.max_attitude_deg:g}° (as PX4's failure detector FD_FAIL_R/P)")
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
            raise SafetyAbort(f"the controller produced an invalid setpoint: {e}") from e
        self._send_attitude(f.type_mask, f.q, f.body_rates_frd, f.thrust)
        if self.lockstep:
            self._wait_step()
        if self.on_step is not None:
            self.on_step(state.t_s, state, reference, target)
        return target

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

    def run(self, reference: Reference, duration_s: float, until: Optional[Callable[[State], bool]] = None) -> State:
        """Fly ``reference`` for ``duration_s`` (or until ``until(state)``); returns the last state."""
        if not self.active:
            raise RuntimeError("offboard control is not active: call start() first")
        period = 1.0 / self.rate_hz
        end = self.now_s() + duration_s
        next_tick = time.monotonic()
        while self.now_s() < end:
            self.step(reference)
            state = self.state()
            if until is not None and until(state):
                return state
            if not self.lockstep:
                next_tick += period
                if next_tick < time.monotonic() - period:
                    next_tick = time.monotonic()  # fell behind by more than a period: do not burst
                while True:  # read telemetry until the tick (poll returns early once it has read)
                    delay = next_tick - time.monotonic()
                    if delay <= 0:
                        break
                    self.link.poll(delay - 0.0015 if delay > 0.0025 else 0.0)  # sleep, then spin the last 1.5 ms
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
