"""The in-process runner: a controller flying the physics with no MAVLink (``mavquad sim``).

This reproduces the thesis (spec §2.9, §13 A-14): by default the vehicle starts hovering at
the origin with ideal actuators and no ground, the controller's torques go straight to the
physics (the ``direct`` interface), and the waypoint is a step. The same physics runs the
SITL with the real limits switched on; only the settings differ.

``fly`` runs one vehicle on plain floats; ``fly_batch`` runs N vehicles at once on numpy
arrays through the very same physics and controller code.
"""

from __future__ import annotations

import gc
import math
import os
from itertools import chain
from dataclasses import dataclass, field
from enum import Enum
from typing import Optional, Sequence

import numpy as np

from mavquad._jit import ENABLED as jit_enabled_at_import, jitable
from mavquad.control.types import Reference, State
from mavquad.frames import euler_from_quaternion, rotation_matrix_from_quaternion
from mavquad.record import FlightRecord
from mavquad.vehicle import (THESIS_QUADROTOR, QuadrotorParams, mixer_wrench, motor_forces_from_wrench,
                             rotor_speed_from_force)
from sitl.world.physics import NO_EXTERNAL, STATE_SIZE, External, Physics, hover_state

#: Divergence criteria (issue #2): tilt beyond 90°, a non-finite state, or an error over 100 m.
DIVERGENCE_ERROR_M = 100.0
#: How the controller and the plant are integrated together (``Scenario.integration``):
#: "sampled" (the controller at its own rate, its output held over the physics steps, its
#: states advanced by explicit Euler between calls: a flight computer) or "continuous" (the
#: controller evaluated at every RK4 stage, its states integrated with the plant: the thesis's
#: simulation, spec §2.9; studies/continuous.py).
INTEGRATIONS = ("sampled", "continuous")
#: Which loop flies a run: "compiled" (the default where it applies: a run of a thesis
#: controller, law, mixer and physics in one compiled loop, studies/compiled.py; same results;
#: continuous runs of one vehicle, sampled runs of one vehicle and of batches) or
#: "reference" (the Python loops below, always). ``MAVQUAD_DIRECT_PATH`` sets the default;
#: ``fly(..., path=...)`` / ``fly_batch(..., path=...)`` choose per run.
PATHS = ("compiled", "reference")


class ExitStatus(str, Enum):
    COMPLETED = "completed"
    DIVERGED = "diverged"


@dataclass(frozen=True)
class Waypoint:
    """A position to hold from ``start_s`` on (thesis frame, z up, relative to the origin)."""

    position_m: tuple
    start_s: float = 0.0
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """Everything a direct run needs besides the controller. Defaults are the thesis's."""

    waypoints: tuple = (Waypoint((1.0, 1.0, 1.0)),)
    duration_s: float = 15.0
    params: QuadrotorParams = THESIS_QUADROTOR
    dt_s: float = 1e-3
    control_period_steps: int = 1  # the controller runs every k physics steps (ZOH between)
    saturate: bool = False  # thesis: ideal actuators
    ground: bool = False  # thesis: no ground
    wind: Optional[object] = None  # a sitl.world.wind model: external(t, state) -> External
    initial_state: Optional[tuple] = None  # default: hovering at the origin
    record_every: int = 1
    integration: str = "sampled"  # INTEGRATIONS; "continuous" ignores control_period_steps
    #: a trajectory on the run's clock (``mavquad.control.trajectory.Scheduled``): from its
    #: ``start_s`` on, the reference is ``trajectory.reference(t)`` at every control step
    #: instead of the waypoint in force (the reference loop flies it, sampled only)
    trajectory: Optional[object] = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be positive, got {self.duration_s!r}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be positive, got {self.dt_s!r}")
        n_steps = self.duration_s / self.dt_s  # the runners fly round(n_steps) steps
        if not (math.isfinite(n_steps) and round(n_steps) >= 1):
            raise ValueError(f"duration_s = {self.duration_s!r} s with dt_s = {self.dt_s!r} s "
                             "is not a usable number of physics steps")
        if not self.waypoints:
            raise ValueError("a scenario needs at least one waypoint")
        for w in self.waypoints:
            if len(w.position_m) != 3 or not all(math.isfinite(float(v)) for v in w.position_m):
                raise ValueError(f"waypoint position must be 3 finite numbers, got {w.position_m!r}")
        if int(self.control_period_steps) < 1 or int(self.record_every) < 1:
            raise ValueError("control_period_steps and record_every must be >= 1")
        if self.integration not in INTEGRATIONS:
            raise ValueError(f"integration must be one of {', '.join(INTEGRATIONS)}, got {self.integration!r}")
        if self.trajectory is not None and self.integration != "sampled":
            raise ValueError("a trajectory is flown with integration 'sampled' (the controller at its rate, "
                             "the reference sampled at each control step), not 'continuous'")

    def physics(self) -> Physics:
        return Physics(self.params, self.dt_s, saturate=self.saturate, ground=self.ground)


@dataclass
class Result:
    record: FlightRecord
    status: ExitStatus
    reason: str = ""
    final_state: tuple = field(default=(), repr=False)

    @property
    def diverged(self) -> bool:
        return self.status is ExitStatus.DIVERGED


#: State fields beyond position, velocity, attitude and rates that the runners can provide.
DERIVATIVE_NEEDS = ("acceleration", "angular_acceleration")


def jit_enabled() -> bool:
    """Whether numba compiles the kernels (MAVQUAD_NO_JIT unset at import)."""
    return jit_enabled_at_import


def plant_derivatives(params: QuadrotorParams, s, ext=NO_EXTERNAL) -> tuple:
    """Exact accelerations of the physics at state ``s``: ``(world acceleration, body angular
    acceleration)``, eqs (1) and (2), with the state's motor forces ``s[13:17]`` (the forces
    being applied) and the disturbance ``ext`` (an ``External``). Floats or (N,) arrays."""
    return plant_accelerations(derivative_constants(params), s, ext)


def derivative_constants(params: QuadrotorParams) -> tuple:
    """The vehicle constants :func:`plant_accelerations` reads, plain floats."""
    return (float(params.arm_length_m), float(params.yaw_moment_ratio_m), float(params.mass_kg),
            float(params.g_m_s2), float(params.Ixx_kg_m2), float(params.Iyy_kg_m2), float(params.Izz_kg_m2))


@jitable
def plant_accelerations(k, s, ext) -> tuple:
    """:func:`plant_derivatives` with the vehicle as ``k`` = :func:`derivative_constants`
    (what the compiled kernels call)."""
    arm, cyaw, mass, g, ixx, iyy, izz = k
    qw, qx, qy, qz, p, q, r = s[6], s[7], s[8], s[9], s[10], s[11], s[12]
    thrust, u_phi, u_theta, u_psi = mixer_wrench(arm, cyaw, s[13], s[14], s[15], s[16])
    inv_m = 1.0 / mass
    t2m = 2.0 * (thrust + ext[3]) * inv_m  # 2 T / m, for R_BW e3 T / m
    acc = ((qx * qz + qw * qy) * t2m + ext[0] * inv_m,  # (1)
           (qy * qz - qw * qx) * t2m + ext[1] * inv_m,
           (0.5 - (qx * qx + qy * qy)) * t2m + ext[2] * inv_m - g)
    alpha = ((u_phi + ext[4]) / ixx + (iyy - izz) / ixx * q * r,  # (2)
             (u_theta + ext[5]) / iyy + (izz - ixx) / iyy * r * p,
             (u_psi + ext[6]) / izz + (ixx - iyy) / izz * p * q)
    return acc, alpha


def needs_derivatives(controller) -> bool:
    """Whether a controller reads the acceleration fields of State (its ``telemetry_needs``)."""
    return any(n in getattr(controller, "telemetry_needs", ()) for n in DERIVATIVE_NEEDS)


def state_for_controller(t: float, s, params: Optional[QuadrotorParams] = None, ext=NO_EXTERNAL) -> State:
    """The controller's view of a physics state (perfect state knowledge in direct mode).

    With ``params``: also the exact world acceleration and body angular acceleration
    (``plant_derivatives``, disturbance ``ext`` included), for jerk-level controllers.
    """
    if params is None:
        return controller_state(t, s, None, None)
    acc, alpha = plant_derivatives(params, s, ext)
    return controller_state(t, s, acc, alpha)


@jitable
def controller_state(t: float, s, acc, alpha) -> State:
    """The State of physics state ``s`` at ``t`` with the given accelerations (or None)."""
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    return State(t, (s[0], s[1], s[2]), (s[3], s[4], s[5]), (qw, qx, qy, qz),
                 euler_from_quaternion(qw, qx, qy, qz), (s[10], s[11], s[12]), acc, alpha)


def _reference_schedule(scenario: Scenario):
    """(step index at which each waypoint starts, its Reference), in time order."""
    out = []
    for w in sorted(scenario.waypoints, key=lambda w: w.start_s):
        k = max(0, int(round(w.start_s / scenario.dt_s)))
        out.append((k, Reference(tuple(float(v) for v in w.position_m), yaw_rad=float(w.yaw_rad))))
    if out[0][0] != 0:
        raise ValueError("the first waypoint must start at t = 0")
    return out


def _divergence(s, rx, ry, rz, t_end: float, lim2: float) -> str:
    """The divergence reason of state ``s`` at time ``t_end`` ("" while sound)."""
    ex, ey, ez = s[0] - rx, s[1] - ry, s[2] - rz
    # NaN fails every comparison, so "not (e2 < lim2)" also catches it;
    # qx^2 + qy^2 > 1/2 is R_BW[2][2] < 0, i.e. a tilt beyond 90°.
    if ex * ex + ey * ey + ez * ez < lim2 and not s[7] * s[7] + s[8] * s[8] > 0.5:
        return ""
    if not all(math.isfinite(v) for v in s):
        return f"non-finite state at t = {t_end:.3f} s"
    if s[7] * s[7] + s[8] * s[8] > 0.5:
        return f"tilt beyond 90 deg at t = {t_end:.3f} s"
    return f"position error beyond {DIVERGENCE_ERROR_M:.0f} m at t = {t_end:.3f} s"


def use_compiled(controller, scenario: Scenario, path: Optional[str] = None) -> bool:
    """Whether a run goes through the compiled kernels (``PATHS``; numba on, and
    ``studies.compiled.supported``: a sampled run of a thesis controller, a time-only wind)."""
    path = path or os.environ.get("MAVQUAD_DIRECT_PATH", "") or "compiled"
    if path not in PATHS:
        raise ValueError(f"path must be one of {', '.join(PATHS)}, got {path!r}")
    if path == "reference" or not jit_enabled():
        return False
    from studies.compiled import supported

    return not supported(controller, scenario)


class InternalsSampler:
    """Wraps a controller for :func:`fly`: ``internals()`` every ``period_s``, in the runner's
    shape ``{"t_s": [...], name: [...]}`` (``series``), as ``mavquad.runner.fly_mission`` logs
    them over MAVLink. Sampled runs: after each control call at a time ``t >= next - 1e-9``;
    continuous runs: where the runner reads the states back, once per step after evaluating
    the step's start. (The compiled continuous loop records the same samples itself.)"""

    def __init__(self, inner, period_s: float) -> None:
        self.inner, self.name, self.interfaces = inner, inner.name, inner.interfaces
        self.telemetry_needs = getattr(inner, "telemetry_needs", ())
        self.period_s = period_s
        self.series: dict = {"t_s": []}
        self._next = 0.0

    def reset(self, state, t):
        self.inner.reset(state, t)

    def _sample(self, t):
        if t >= self._next - 1e-9:
            self._next = t + self.period_s
            self.series["t_s"].append(t)
            for k, v in self.inner.internals().items():
                self.series.setdefault(k, []).append(float(v))

    def update(self, t, state, ref):
        w = self.inner.update(t, state, ref)
        self._sample(t)
        return w

    def evaluate(self, t, state, ref):
        self._t_eval = t
        return self.inner.evaluate(t, state, ref)

    def internal_state(self):
        x = self.inner.internal_state()
        if hasattr(self, "_t_eval"):
            self._sample(self._t_eval)
        return x

    def set_internal_state(self, x):
        self.inner.set_internal_state(x)

    def internal_derivative(self):
        return self.inner.internal_derivative()

    def state_output(self):
        return self.inner.state_output()


def fly(controller, scenario: Scenario = Scenario(), path: Optional[str] = None,
        internals_period_s: Optional[float] = None) -> Result:
    """Fly one vehicle for ``scenario.duration_s``; stops early (DIVERGED) on divergence.

    ``scenario.integration``: "sampled" (default) or "continuous" (studies/continuous.py).
    ``path``: "compiled" (default where it applies) or "reference" (``PATHS``).
    ``internals_period_s``: also ``record.meta["internals"]``, the controller's ``internals()``
    every that many seconds (:class:`InternalsSampler`)."""
    if internals_period_s is not None:
        if scenario.integration == "continuous" and use_compiled(controller, scenario, path):
            from studies import compiled

            return compiled.fly_continuous(controller, scenario, internals_period_s)
        sampler = InternalsSampler(controller, internals_period_s)
        result = fly(sampler, scenario, path)
        result.record.meta["internals"] = sampler.series
        return result
    if use_compiled(controller, scenario, path):
        from studies import compiled

        return compiled.fly(controller, scenario)
    if scenario.integration == "continuous":
        return _fly_continuous(controller, scenario)
    physics = scenario.physics()
    params = scenario.params
    dt = scenario.dt_s
    n_steps = int(round(scenario.duration_s / dt))
    initial = [float(v) for v in (scenario.initial_state or hover_state(params))]
    if len(initial) != STATE_SIZE:
        raise ValueError(f"initial_state must have {STATE_SIZE} values")
    schedule = _reference_schedule(scenario)
    wind = scenario.wind
    ctrl_every = int(scenario.control_period_steps)
    rec_every = int(scenario.record_every)

    # The physics state lives in a (17, 1) array stepped in place by the compiled kernel;
    # the controller and the record see it as plain floats (one tolist() per step).
    S = np.array(initial, dtype=np.float64).reshape(STATE_SIZE, 1)
    E = np.zeros((len(External._fields), 1))
    e_col, s_col = E[:, 0], S[:, 0]
    f1 = f2 = f3 = f4 = 0.0
    s = initial
    # Jerk-level controllers read the accelerations: exact from the physics derivative.
    acc_params = params if needs_derivatives(controller) else None
    controller.reset(state_for_controller(0.0, s, acc_params), 0.0)
    step = physics.step_one
    mix = motor_forces_from_wrench
    update = controller.update
    lim2 = DIVERGENCE_ERROR_M * DIVERGENCE_ERROR_M

    states = [s]
    exts = [NO_EXTERNAL]
    # ``ref`` is the waypoint in force at the current time; one that starts at step k is
    # flown from step k on and shows in the record from the sample at t = k dt on.
    next_switch = 1
    ref = schedule[0][1]
    while next_switch < len(schedule) and schedule[next_switch][0] <= 0:
        ref = schedule[next_switch][1]
        next_switch += 1
    refs = [ref.position_m]
    rx, ry, rz = ref.position_m
    ext = NO_EXTERNAL
    status, reason = ExitStatus.COMPLETED, ""
    n_done = n_steps
    traj = scenario.trajectory
    traj_k0 = n_steps + 1 if traj is None else max(0, int(math.ceil(traj.start_s / dt - 1e-9)))
    # The loop appends ~20,000 small lists; the cyclic garbage collector would re-scan them
    # all again and again (about 15% of the loop, measured). Nothing here makes cycles.
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for k in range(n_steps):
            t = k * dt
            if wind is not None:
                ext = wind.external(t, s)
                e_col[:] = ext
            if k % ctrl_every == 0:
                if k >= traj_k0:  # a trajectory: its sample at this control step (feed-forward v, a)
                    ref = traj.reference(t)
                    rx, ry, rz = ref.position_m
                w = update(t, state_for_controller(t, s, acc_params, ext), ref)
                f1, f2, f3, f4 = mix(params, w.thrust_N, *w.torque_Nm)
            step(S, f1, f2, f3, f4, E)
            s = s_col.tolist()
            # Switch before recording: the sample at (k + 1) dt carries the waypoint in force then.
            while next_switch < len(schedule) and k + 1 >= schedule[next_switch][0]:
                ref = schedule[next_switch][1]
                rx, ry, rz = ref.position_m
                next_switch += 1
            if (k + 1) % rec_every == 0:
                states.append(s)
                exts.append(ext)
                refs.append(ref.position_m)
            ex, ey, ez = s[0] - rx, s[1] - ry, s[2] - rz
            # Divergence: NaN fails every comparison, so "not (e2 < lim2)" also catches it;
            # qx^2 + qy^2 > 1/2 is R_BW[2][2] < 0, i.e. a tilt beyond 90°.
            if not (ex * ex + ey * ey + ez * ez < lim2) or s[7] * s[7] + s[8] * s[8] > 0.5:
                status = ExitStatus.DIVERGED
                reason = _divergence(s, rx, ry, rz, t + dt, lim2)
                n_done = k + 1
                break
    finally:
        if gc_was_enabled:
            gc.enable()
    result = _result(controller, scenario, states, exts, refs, s, ext, ref, n_done, status, reason)
    if traj is not None:
        # the record's reference at each sample's own time (the controller saw it at its steps)
        r = result.record
        on = r.t_s >= traj.start_s - 1e-12
        if on.any():
            r.reference_position_m[on] = traj.trajectory.sample(r.t_s[on] - traj.start_s)[0]
    return result


def _result(controller, scenario, states, exts, refs, s, ext, ref, n_done, status, reason) -> Result:
    """The record (and Result) of a single-vehicle run from its sampled lists."""
    params, dt, wind = scenario.params, scenario.dt_s, scenario.wind
    rec_every = int(scenario.record_every)
    off_grid = n_done % rec_every != 0
    if off_grid:
        # The last state (final or diverged) is always in the record, even off the grid.
        states.append(s)
        exts.append(ext)
        refs.append(ref.position_m)

    t_s = np.arange(len(states), dtype=float) * (dt * rec_every)
    if off_grid:
        t_s[-1] = n_done * dt
    # Lists of tuples -> arrays: fromiter over a flat chain is several times faster than
    # np.array's type inference on a list of sequences.
    n_rec = len(states)
    states_a = np.fromiter(chain.from_iterable(states), dtype=np.float64, count=n_rec * STATE_SIZE)
    exts_a = (np.fromiter(chain.from_iterable(exts), dtype=np.float64, count=n_rec * len(External._fields))
              if wind is not None else np.zeros(n_rec * len(External._fields)))
    refs_a = np.fromiter(chain.from_iterable(refs), dtype=np.float64, count=n_rec * 3)
    record = make_record(params, t_s, states_a.reshape(n_rec, STATE_SIZE),
                         exts_a.reshape(n_rec, len(External._fields)), refs_a.reshape(n_rec, 3))
    record.meta.update(record_meta(controller, scenario, status, reason))
    return Result(record, status, reason, tuple(s))


def record_meta(controller, scenario: Scenario, status: ExitStatus, reason: str) -> dict:
    """The ``meta`` of a single-vehicle run's record."""
    dt, wind = scenario.dt_s, scenario.wind
    return {
        "controller": getattr(controller, "name", type(controller).__name__),
        "wind": getattr(wind, "name", "none") if wind is not None else "none",
        "dt_s": dt, "control_period_s": dt * int(scenario.control_period_steps)
        if scenario.integration == "sampled" else 0.0,
        "integration": scenario.integration, "saturate": scenario.saturate,
        "ground": scenario.ground, "status": status.value, "reason": reason,
    }


def _fly_continuous(controller, scenario: Scenario) -> Result:
    """``fly`` with the controller evaluated at every RK4 stage (studies/continuous.py)."""
    from studies.continuous import ClosedLoop, check_continuous

    check_continuous(controller, scenario)
    params, dt = scenario.params, scenario.dt_s
    n_steps = int(round(scenario.duration_s / dt))
    s = [float(v) for v in (scenario.initial_state or hover_state(params))]
    if len(s) != STATE_SIZE:
        raise ValueError(f"initial_state must have {STATE_SIZE} values")
    schedule = _reference_schedule(scenario)
    rec_every = int(scenario.record_every)
    needs_acc = needs_derivatives(controller)
    if needs_acc and not hasattr(controller, "state_output"):
        raise ValueError(f"controller {controller.name!r} reads the acceleration but has no state_output()")
    loop = ClosedLoop(controller, params, scenario.wind, scenario.saturate, needs_acc)
    controller.reset(state_for_controller(0.0, s, params if needs_acc else None), 0.0)
    xc = tuple(controller.internal_state())
    lim2 = DIVERGENCE_ERROR_M * DIVERGENCE_ERROR_M
    next_switch = 1
    ref = schedule[0][1]
    while next_switch < len(schedule) and schedule[next_switch][0] <= 0:
        ref = schedule[next_switch][1]
        next_switch += 1
    rx, ry, rz = ref.position_m
    states, exts, refs = [s], [NO_EXTERNAL], [ref.position_m]
    ext = NO_EXTERNAL
    status, reason, n_done = ExitStatus.COMPLETED, "", n_steps
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        with np.errstate(all="ignore"):
            for k in range(n_steps):
                t = k * dt
                s13, xc, forces, ext = loop.step(t, dt, s[:13], xc, ref)
                # The record's motor forces: those applied at the step's start (as the sampled
                # runner records the forces held over the step).
                s = list(s13) + list(forces)
                while next_switch < len(schedule) and k + 1 >= schedule[next_switch][0]:
                    ref = schedule[next_switch][1]
                    rx, ry, rz = ref.position_m
                    next_switch += 1
                if (k + 1) % rec_every == 0:
                    states.append(s)
                    exts.append(ext)
                    refs.append(ref.position_m)
                ex, ey, ez = s[0] - rx, s[1] - ry, s[2] - rz
                if not (ex * ex + ey * ey + ez * ez < lim2) or s[7] * s[7] + s[8] * s[8] > 0.5:  # as _divergence
                    status, n_done = ExitStatus.DIVERGED, k + 1
                    reason = _divergence(s, rx, ry, rz, t + dt, lim2)
                    break
    finally:
        if gc_was_enabled:
            gc.enable()
    return _result(controller, scenario, states, exts, refs, s, ext, ref, n_done, status, reason)


def make_record(params: QuadrotorParams, t_s, states, exts, refs) -> FlightRecord:
    """Physics states (K, 17) and disturbance inputs (K, 7) -> a FlightRecord."""
    with np.errstate(invalid="ignore", over="ignore"):
        qw, qx, qy, qz = states[:, 6], states[:, 7], states[:, 8], states[:, 9]
        euler = np.column_stack(euler_from_quaternion(qw, qx, qy, qz))
        forces = states[:, 13:17]
        # World-frame disturbance force: the world part plus the body +z part rotated.
        rot = rotation_matrix_from_quaternion(qw, qx, qy, qz)
        fb = exts[:, 3]
        wind = np.column_stack([exts[:, 0] + rot[0][2] * fb, exts[:, 1] + rot[1][2] * fb,
                                exts[:, 2] + rot[2][2] * fb])
        speeds = rotor_speed_from_force(params, forces)
    return FlightRecord(t_s=t_s, position_m=states[:, 0:3].copy(), velocity_m_s=states[:, 3:6].copy(),
                        euler_rad=euler, body_rates_rad_s=states[:, 10:13].copy(),
                        reference_position_m=np.asarray(refs, dtype=float), motor_forces_N=forces.copy(),
                        motor_speeds_rad_s=speeds, wind_force_N=wind, meta={})


@dataclass
class BatchResult:
    final_state: tuple  # tuple of STATE_SIZE arrays of shape (N,)
    diverged: np.ndarray  # (N,) bool
    diverged_at_s: np.ndarray  # (N,) time of divergence, NaN where none
    final_error_m: np.ndarray  # (N,) distance to the last waypoint, NaN where diverged
    #: (N,) the largest distance to the waypoint over the window (``fly_batch(window_from_s=)``),
    #: NaN where diverged; None when no window was asked.
    window_max_error_m: Optional[np.ndarray] = None


def fly_batch(controller, waypoints_m: np.ndarray, scenario: Scenario = Scenario(),
              initial_states: Optional[Sequence] = None, path: Optional[str] = None,
              window_from_s: Optional[float] = None) -> BatchResult:
    """Fly N vehicles at once, each to its own waypoint ``waypoints_m[i]`` (shape (N, 3)).

    The controller must be built for the batch (its arithmetic on arrays of shape (N,));
    the physics is the same code as ``fly``. A vehicle that diverges is frozen where it
    diverged (its state stops changing) and reported; the others fly on.
    ``scenario.integration``: "sampled" (default) or "continuous" (studies/continuous.py).
    ``path``: "compiled" (default where it applies) or "reference" (``PATHS``).
    ``window_from_s``: also measure, per vehicle, the largest distance to its waypoint from
    that time on (``BatchResult.window_max_error_m``; the basin study's settling window): at
    every controller call (sampled) or every step's start (continuous) at ``t >= window_from_s``,
    and at the end; NaN for a diverged vehicle (stopped, like its final error).
    """
    if window_from_s is not None and not math.isfinite(window_from_s):
        raise ValueError(f"window_from_s must be finite, got {window_from_s!r}")
    if use_compiled(controller, scenario, path):
        from studies import compiled

        return compiled.fly_batch(controller, waypoints_m, scenario, initial_states, window_from_s=window_from_s)
    wp = np.asarray(waypoints_m, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 3:
        raise ValueError(f"waypoints_m must have shape (N, 3), got {wp.shape}")
    n = wp.shape[0]
    params = scenario.params
    physics = scenario.physics()
    dt = scenario.dt_s
    n_steps = int(round(scenario.duration_s / dt))
    if initial_states is None:
        initial_states = [scenario.initial_state or hover_state(params)] * n
    S = np.ascontiguousarray(np.asarray(initial_states, dtype=np.float64).T)
    if S.shape != (STATE_SIZE, n):
        raise ValueError(f"initial_states must be N = {n} states of {STATE_SIZE} values")
    ref = Reference((wp[:, 0].copy(), wp[:, 1].copy(), wp[:, 2].copy()))
    rx, ry, rz = ref.position_m
    wind = scenario.wind
    ctrl_every = int(scenario.control_period_steps)
    diverged = np.zeros(n, dtype=bool)
    diverged_at = np.full(n, np.nan)
    s = tuple(S)  # row views: the batch state as the controller sees it
    acc_params = params if needs_derivatives(controller) else None
    controller.reset(state_for_controller(0.0, s, acc_params), 0.0)
    cmd = np.zeros((4, n))
    E = np.zeros((len(External._fields), n))
    lim2 = DIVERGENCE_ERROR_M * DIVERGENCE_ERROR_M
    last_good = S.copy()
    t_from = math.inf if window_from_s is None else float(window_from_s)
    wmax2 = np.zeros(n)
    if scenario.integration == "continuous":
        return _window_result(_fly_batch_continuous(controller, scenario, S, ref, n_steps, acc_params is not None,
                                                    t_from, wmax2), wmax2, window_from_s)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        for k in range(n_steps):
            t = k * dt
            if wind is not None:
                for i, v in enumerate(wind.external(t, s)):
                    E[i] = v
            if k % ctrl_every == 0:
                if t >= t_from:
                    np.maximum(wmax2, (S[0] - rx) ** 2 + (S[1] - ry) ** 2 + (S[2] - rz) ** 2, out=wmax2)
                w = controller.update(t, state_for_controller(t, s, acc_params, tuple(E)), ref)
                for i, f in enumerate(motor_forces_from_wrench(params, w.thrust_N, *w.torque_Nm)):
                    cmd[i] = f
            physics.step_inplace(S, cmd, E)
            if k % 10 == 9 or k == n_steps - 1:
                # A diverged vehicle is put back where it last was sound and stays there.
                e2 = (S[0] - rx) ** 2 + (S[1] - ry) ** 2 + (S[2] - rz) ** 2
                bad = ~(e2 < lim2) | (S[7] * S[7] + S[8] * S[8] > 0.5)
                newly = bad & ~diverged
                if newly.any():
                    diverged_at[newly] = t + dt
                    diverged |= newly
                if diverged.any():
                    S[:, diverged] = last_good[:, diverged]
                    cmd[:, diverged] = 0.0
                last_good[:, ~diverged] = S[:, ~diverged]
    s = tuple(S[i].copy() for i in range(STATE_SIZE))
    err = np.sqrt((s[0] - rx) ** 2 + (s[1] - ry) ** 2 + (s[2] - rz) ** 2)
    err[diverged] = np.nan
    return _window_result(BatchResult(s, diverged, diverged_at, err), wmax2, window_from_s)


def _window_result(res: BatchResult, wmax2: np.ndarray, window_from_s: Optional[float]) -> BatchResult:
    """``res`` with ``window_max_error_m``: the window's largest distance, the final one
    included; NaN where diverged."""
    if window_from_s is None:
        return res
    with np.errstate(invalid="ignore"):
        w = np.sqrt(wmax2)
        w = np.where(res.diverged, np.nan, np.maximum(w, res.final_error_m))
    res.window_max_error_m = w
    return res


def _fly_batch_continuous(controller, scenario: Scenario, S: np.ndarray, ref: Reference, n_steps: int,
                          needs_acc: bool, t_from: float = math.inf, wmax2: Optional[np.ndarray] = None
                          ) -> BatchResult:
    """``fly_batch`` with the controller evaluated at every RK4 stage (studies/continuous.py); the
    same divergence rule (checked every 10 steps; a diverged vehicle frozen where it was last
    sound, its controller states too)."""
    from studies.continuous import ClosedLoop, check_continuous

    check_continuous(controller, scenario)
    n = S.shape[1]
    dt = scenario.dt_s
    rx, ry, rz = ref.position_m
    loop = ClosedLoop(controller, scenario.params, scenario.wind, scenario.saturate, needs_acc)
    s = [S[i].copy() for i in range(13)]
    forces = [S[i].copy() for i in range(13, STATE_SIZE)]
    xc = tuple(np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy() for v in controller.internal_state())
    diverged = np.zeros(n, dtype=bool)
    diverged_at = np.full(n, np.nan)
    lim2 = DIVERGENCE_ERROR_M * DIVERGENCE_ERROR_M
    good_s, good_xc = [v.copy() for v in s], [v.copy() for v in xc]
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        for k in range(n_steps):
            t = k * dt
            if t >= t_from:
                np.maximum(wmax2, (s[0] - rx) ** 2 + (s[1] - ry) ** 2 + (s[2] - rz) ** 2, out=wmax2)
            s, xc, f, _ = loop.step(t, dt, s, xc, ref)
            forces = list(f)
            if k % 10 == 9 or k == n_steps - 1:
                e2 = (s[0] - rx) ** 2 + (s[1] - ry) ** 2 + (s[2] - rz) ** 2
                bad = ~(e2 < lim2) | (s[7] * s[7] + s[8] * s[8] > 0.5)
                newly = bad & ~diverged
                if newly.any():
                    diverged_at[newly] = t + dt
                    diverged |= newly
                if diverged.any():
                    s = [np.where(diverged, g, v) for g, v in zip(good_s, s)]
                    xc = tuple(np.where(diverged, g, v) for g, v in zip(good_xc, xc))
                    forces = [np.where(diverged, 0.0, v) for v in forces]
                good_s = [np.where(diverged, g, v) for g, v in zip(good_s, s)]
                good_xc = [np.where(diverged, g, v) for g, v in zip(good_xc, xc)]
    controller.set_internal_state(xc)
    final = tuple(np.asarray(v, dtype=float).copy() for v in list(s) + list(forces))
    err = np.sqrt((final[0] - rx) ** 2 + (final[1] - ry) ** 2 + (final[2] - rz) ** 2)
    err[diverged] = np.nan
    return BatchResult(final, diverged, diverged_at, err)


def scenario_from_mission(mission, dt_s: float = 1e-3, saturate: Optional[bool] = None,
                          integration: Optional[str] = None):
    """``(Scenario, controller)`` of a :class:`mavquad.mission.Mission` for a direct run.

    The conversion ``mavquad sim --mission FILE`` makes when no option overrides the file:
    the mission's vehicle, waypoints (switched by time), duration, wind, control rate
    (``rate_hz`` -> a whole number of physics steps), actuators and ground; start hovering
    at the origin (start modes "hover" and "takeoff", as the thesis) or at rest on the
    ground ("ground"). ``saturate`` overrides ``sitl.ideal_actuators`` when given; with
    saturated motors the controller gets ``thrust_max_N`` (its anti-windup). ``integration``
    overrides ``sitl.integration`` ("sampled" | "continuous") when given.
    """
    from sitl.world.physics import rest_state
    from sitl.world.wind import make_wind

    mission.check_direct()  # the autopilot's own controller has no torques to fly in process
    params = mission.vehicle_params()
    if saturate is None:
        saturate = not mission.sitl.ideal_actuators
    on_ground = mission.start.mode == "ground"
    control_period = max(1, int(round(1.0 / (mission.controller.rate_hz * dt_s))))
    waypoints = tuple(Waypoint(tuple(p), s, y) for p, s, y in mission.direct_waypoints())
    trajectory = mission.trajectory.scheduled() if mission.trajectory is not None else None
    wind_name, wind_kw = mission.wind_model()
    wind = None if wind_name == "none" else make_wind(wind_name, params, **wind_kw)
    scenario = Scenario(waypoints=waypoints, duration_s=mission.duration_s, params=params, dt_s=dt_s,
                        control_period_steps=control_period, saturate=saturate,
                        ground=on_ground or mission.sitl.ground, wind=wind,
                        initial_state=rest_state(params) if on_ground else None,
                        integration=integration or mission.sitl.integration, trajectory=trajectory)
    controller = mission.build_controller(params, params.thrust_max_N if saturate else None)
    return scenario, controller
