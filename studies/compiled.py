"""Compiled direct runs: the controller's law, the mixer and the physics in one numba loop.

``studies.direct.fly`` / ``fly_batch`` with a controller in Python cost ~15 µs per step (the
State, the law, the mixer as Python objects around a compiled physics step). Here the
whole closed loop of a sampled run is compiled: the physics' own kernel
(``sitl.world.physics._vehicle_step_ex``), the controller's law function (``controller.law``,
e.g. :func:`mavquad.control.pid.pid_update`: the very function the readable class calls, so
there is one source of each law; mavquad/_jit.py compiles it), the exact inverse mixer, the
State the controller sees (``studies.direct.controller_state``, ``plant_accelerations``), the
waypoint schedule, the record and the divergence rule of the reference runners.

Same operations in the same order as the reference path, IEEE arithmetic without fast-math:
a flight is bit-identical or within an ulp of the transcendental functions (tests/
test_compiled.py holds it to 1e-9 m on the thesis scenarios).

Scope: the "sampled" integration (the controller at its own rate, its output held, its
states advanced by explicit Euler between calls), one vehicle or a batch, and the
"continuous" integration (the controller at every RK4 stage, its internal states integrated
with the plant: studies/continuous.py's ``ClosedLoop.step``), one vehicle or a batch: the controller's
``continuous_law`` (e.g. :func:`mavquad.control.hosmc.hosmc_continuous`, what its
``evaluate`` / ``internal_derivative`` call) and ``continuous_output`` (the HOSMC's
``state_output``) in :func:`_fly_one_continuous`, with the plant's right-hand side
(``studies.continuous.plant_rhs_k``) and the same RK4 stage arithmetic, and continuous
batches (:func:`_fly_many_continuous`, the basin study's "continuous" integration). Winds that depend on time only (every model of
sitl/world/wind.py: tabulated ahead with ``external_series`` / ``external_at``, at the RK4
stage times for continuous runs). :func:`supported` says why a run cannot go here.
``MAVQUAD_NO_JIT=1`` runs these same loops as plain Python (slow; for debugging and coverage).

A batch is N independent single-vehicle loops, split over threads (the kernel releases the
GIL), each vehicle the same code as ``fly``'s loop: its result does not depend on the batch
around it or on the split.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import types
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mavquad import _jit
from mavquad.control.types import Reference, State
from mavquad.frames import euler_from_quaternion
from mavquad.vehicle import mixer_wrench, motor_forces
from sitl.world import physics
from sitl.world.physics import STATE_SIZE, External, hover_state
from studies.continuous import check_continuous, plant_constants, plant_rhs_k
from studies.direct import (DIVERGENCE_ERROR_M, BatchResult, ExitStatus, Result, Scenario, _divergence,
                            _reference_schedule, _window_result, controller_state, derivative_constants,
                            make_record, needs_derivatives, plant_accelerations, record_meta, state_for_controller)

_jit.activate()  # the laws callable from the kernels below (numba comes in here, not with the controllers)
if _jit.ENABLED:
    import numba
    from numba.np.unsafe.ndarray import to_fixed_tuple
else:
    def to_fixed_tuple(a, n):
        return tuple(a[j] for j in range(n))

N_EXT = len(External._fields)
#: A compile longer than this is reported (once per kernel; numba caches it on disk after).
SLOW_COMPILE_S = 10.0


def supported(controller, scenario: Scenario) -> str:
    """Why the compiled path cannot fly this run ("" when it can)."""
    if getattr(scenario, "trajectory", None) is not None:
        return "a trajectory (the compiled loops fly waypoints; the reference loop samples the trajectory)"
    if scenario.integration == "continuous":
        return supported_continuous(controller, scenario)
    if scenario.integration != "sampled":
        return f"integration {scenario.integration!r} (the compiled kernels cover 'sampled')"
    name = getattr(controller, "name", type(controller).__name__)
    cls = type(controller)
    owner = next((c for c in cls.__mro__ if "law" in vars(c)), None)
    if owner is None:
        return f"controller {name!r} has no kernel"
    # A subclass or an instance that overrides the law's methods flies its own code, not the kernel.
    for attr in ("update", "reset", "_step", "_position", "_attitude", "kernel_constants", "kernel_memory",
                 "set_kernel_memory", "law", "_law_step"):
        if attr in vars(controller) or getattr(cls, attr, None) is not getattr(owner, attr, None):
            return f"controller {name!r} overrides {attr} (its own code, not the compiled law)"
    wind = scenario.wind
    if wind is not None and type(wind).__module__ != "sitl.world.wind":
        return "a wind model from outside sitl.world.wind (only those are known to depend on time alone)"
    return ""


#: What a controller flown by the compiled continuous loop must not override (its own code).
CONTINUOUS_LAW_METHODS = ("reset", "evaluate", "internal_state", "set_internal_state", "internal_derivative",
                          "state_output", "continuous_law", "continuous_output", "kernel_constants", "kernel_memory",
                          "set_kernel_memory", "set_kernel_info")


def supported_continuous(controller, scenario: Scenario) -> str:
    """Why the compiled continuous loop cannot fly this run ("" when it can)."""
    name = getattr(controller, "name", type(controller).__name__)
    cls = type(controller)
    owner = next((c for c in cls.__mro__ if "continuous_law" in vars(c)), None)
    if owner is None:
        return f"controller {name!r} has no continuous-time kernel"
    for attr in CONTINUOUS_LAW_METHODS:
        if attr in vars(controller) or getattr(cls, attr, None) is not getattr(owner, attr, None):
            return f"controller {name!r} overrides {attr} (its own code, not the compiled law)"
    if needs_derivatives(controller) and getattr(controller, "continuous_output", None) is None:
        return f"controller {name!r} reads the acceleration but has no continuous_output"
    try:
        check_continuous(controller, scenario)
    except ValueError as e:
        return str(e)
    wind = scenario.wind
    if wind is not None and type(wind).__module__ != "sitl.world.wind":
        return "a wind model from outside sitl.world.wind (only those are known to depend on time alone)"
    return ""


# -- the controller's view of the physics state ------------------------------------------
def _view_plain(t, s, dk, ex):
    return controller_state(t, s, None, None)


def _view_acc(t, s, dk, ex):
    acc, alpha = plant_accelerations(dk, s, ex)
    return controller_state(t, s, acc, alpha)


if _jit.ENABLED:
    _view_plain = numba.njit(cache=True)(_view_plain)
    _view_acc = numba.njit(cache=True)(_view_acc)


# -- the loops (templates: LAW, VIEW, NMEM are bound per controller, see _kernel) -----------
LAW = VIEW = None
NMEM = 0


def _fly_one(K, M, c, mk, dk, S, n_steps, dt, ctrl_every, rec_every, sched_k, sched_p, E, has_wind, lim2,
             rec_s, rec_e, rec_r):
    """One vehicle, ``studies.direct.fly``'s loop. ``S`` (17, 1) stepped in place; ``sched_k``,
    ``sched_p`` (W,), (W, 4): the waypoints' start steps and (x, y, z, yaw); ``E`` (7, n_steps)
    the wind when ``has_wind``; ``rec_*`` the record rows (row 0, the start, filled by the
    caller). Returns (steps flown, diverged, record rows, memory, x, y, z of the reference)."""
    cmd = np.zeros((4, 1))
    nsw = sched_k.shape[0]
    j = 0
    nxt = 1
    while nxt < nsw and sched_k[nxt] <= 0:
        j = nxt
        nxt += 1
    rx, ry, rz, yaw = sched_p[j, 0], sched_p[j, 1], sched_p[j, 2], sched_p[j, 3]
    zero3 = (0.0, 0.0, 0.0)
    ex = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    n_rec = 1
    for k in range(n_steps):
        t = k * dt
        if has_wind:
            ex = (E[0, k], E[1, k], E[2, k], E[3, k], E[4, k], E[5, k], E[6, k])
        if k % ctrl_every == 0:
            out = LAW(K, M, t, VIEW(t, S[:, 0], dk, ex), Reference((rx, ry, rz), zero3, zero3, yaw, zero3))
            M = out[4]
            f1, f2, f3, f4 = motor_forces(mk[0], mk[1], out[0], out[1], out[2], out[3])
            cmd[0, 0] = f1
            cmd[1, 0] = f2
            cmd[2, 0] = f3
            cmd[3, 0] = f4
        physics._vehicle_step_ex(c, S, cmd, 0, ex)
        while nxt < nsw and k + 1 >= sched_k[nxt]:
            rx, ry, rz, yaw = sched_p[nxt, 0], sched_p[nxt, 1], sched_p[nxt, 2], sched_p[nxt, 3]
            nxt += 1
        if (k + 1) % rec_every == 0:
            for i in range(17):
                rec_s[n_rec, i] = S[i, 0]
            for i in range(7):
                rec_e[n_rec, i] = ex[i]
            rec_r[n_rec, 0] = rx
            rec_r[n_rec, 1] = ry
            rec_r[n_rec, 2] = rz
            n_rec += 1
        ex_, ey_, ez_ = S[0, 0] - rx, S[1, 0] - ry, S[2, 0] - rz
        if not (ex_ * ex_ + ey_ * ey_ + ez_ * ez_ < lim2) or S[7, 0] * S[7, 0] + S[8, 0] * S[8, 0] > 0.5:
            return k + 1, True, n_rec, M, rx, ry, rz
    return n_steps, False, n_rec, M, rx, ry, rz


def _fly_many(K, M0, c, mk, dk, S, n_steps, dt, ctrl_every, wp, E, has_wind, lim2, t_from, diverged_at, wmax2,
              Mout, i0, i1):
    """Vehicles ``i0 <= i < i1`` of a batch, ``studies.direct.fly_batch``'s rule: vehicle i flies
    to ``wp[i]`` from its column of ``S`` (17, N, stepped in place) with its memory column of
    ``M0`` (NMEM, N); the divergence check every 10 steps puts a diverged vehicle back where
    it was last sound and stops it (``diverged_at[i]`` = the time). ``wmax2[i]``: the largest
    squared distance to the waypoint at the controller calls at ``t >= t_from``. ``Mout`` gets
    the final memories. Threads may fly disjoint ranges at once (no GIL)."""
    zero3 = (0.0, 0.0, 0.0)
    col = np.empty((17, 1))  # the vehicle's state, contiguous while it flies
    good = np.empty(17)
    u = np.zeros((4, 1))
    for i in range(i0, i1):
        M = to_fixed_tuple(M0[:, i], NMEM)
        for m in range(17):
            col[m, 0] = S[m, i]
            good[m] = S[m, i]
        rx, ry, rz = wp[i, 0], wp[i, 1], wp[i, 2]
        ref = Reference((rx, ry, rz), zero3, zero3, 0.0, zero3)
        ex = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        w2 = 0.0
        for k in range(n_steps):
            t = k * dt
            if has_wind:
                ex = (E[0, k], E[1, k], E[2, k], E[3, k], E[4, k], E[5, k], E[6, k])
            if k % ctrl_every == 0:
                if t >= t_from:
                    e2 = (col[0, 0] - rx) ** 2 + (col[1, 0] - ry) ** 2 + (col[2, 0] - rz) ** 2
                    if e2 > w2:
                        w2 = e2
                out = LAW(K, M, t, VIEW(t, col[:, 0], dk, ex), ref)
                M = out[4]
                f1, f2, f3, f4 = motor_forces(mk[0], mk[1], out[0], out[1], out[2], out[3])
                u[0, 0] = f1
                u[1, 0] = f2
                u[2, 0] = f3
                u[3, 0] = f4
            physics._vehicle_step_ex(c, col, u, 0, ex)
            if k % 10 == 9 or k == n_steps - 1:
                e2 = (col[0, 0] - rx) ** 2 + (col[1, 0] - ry) ** 2 + (col[2, 0] - rz) ** 2
                if not (e2 < lim2) or col[7, 0] * col[7, 0] + col[8, 0] * col[8, 0] > 0.5:
                    diverged_at[i] = t + dt
                    for m in range(17):
                        col[m, 0] = good[m]
                    break
                for m in range(17):
                    good[m] = col[m, 0]
        wmax2[i] = w2
        for m in range(17):
            S[m, i] = col[m, 0]
        for m in range(NMEM):
            Mout[m, i] = M[m]


#: Vehicles per chunk of a threaded batch (:func:`fly_batch`).
CHUNK_VEHICLES = 32


def default_threads() -> int:
    """Threads a batch flies on by default: ``MAVQUAD_THREADS`` if set (our local cluster gives
    each worker its share of the cores this way), else ``OMP_NUM_THREADS`` if set (the usual cap
    on a numerical library's threads; Dask's nanny sets it to 1 in every worker it spawns, so
    ``dask worker --nworkers $(nproc)`` gets one thread per worker), else the CPUs this process
    may run on."""
    env = os.environ.get("MAVQUAD_THREADS", "").strip()
    if env:
        try:
            v = int(env)
        except ValueError:
            v = 0
        if v < 1:
            raise ValueError(f"MAVQUAD_THREADS must be a positive integer, got {env!r}")
        return v
    omp = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()  # OpenMP's "outer,inner" form
    if omp.isdigit() and int(omp) >= 1:  # anything else is OpenMP's business, not a cap we read
        return int(omp)
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


_KERNELS: dict = {}
_SAID_SLOW: set = set()
_STAMP: list = []


def _source_stamp() -> str:
    """A hash of the sources the kernels compile: numba's disk cache checks only the file of
    the compiled function itself (this one), not the laws it calls; the stamp in the kernel's
    name makes an edited law compile afresh instead of loading a stale kernel."""
    if not _STAMP:
        import hashlib

        root = Path(__file__).resolve().parents[1]
        files = sorted((root / "mavquad" / "control").glob("*.py")) + [
            root / "mavquad" / n for n in ("_jit.py", "_xp.py", "frames.py", "vehicle.py")] + [
            root / "studies" / "direct.py", root / "studies" / "continuous.py", root / "sitl" / "world" / "physics.py"]
        h = hashlib.sha1()
        for f in files:
            h.update(f.read_bytes())
        _STAMP.append(h.hexdigest()[:12])
    return _STAMP[0]


def _kernel(template, controller, nmem: int):
    """``template`` with the controller's law bound in (compiled once per law; on disk).

    ``template`` is any loop of this module that calls ``LAW``, ``VIEW`` and reads ``NMEM``
    (``_fly_one``, ``_fly_many``; a new loop joins the same way). The law and what it calls
    are compiled once per process and argument types (mavquad._jit.jitable) and inlined by
    LLVM into each kernel, so a further template costs only its own loop's compile."""
    law = controller.law
    view = _view_acc if needs_derivatives(controller) else _view_plain
    key = (template.__name__, law, view, nmem)
    fn = _KERNELS.get(key)
    if fn is None:
        g = dict(template.__globals__, LAW=law, VIEW=view, NMEM=nmem)
        fn = types.FunctionType(template.__code__, g, template.__name__)
        name = getattr(law, "__name__", "law")
        # The qualname names numba's cache file: one per (loop, law, view, memory size).
        fn.__qualname__ = (f"{template.__name__}__{name}__{'acc' if view is _view_acc else 'plain'}__{nmem}__"
                           f"{_source_stamp()}")
        if _jit.ENABLED:
            fn = numba.njit(cache=True, nogil=True)(fn)
        _KERNELS[key] = fn
    return fn


def _call(fn, *args):
    """Call a kernel; a first call that compiles (or loads) for longer than SLOW_COMPILE_S
    says so once per kernel and process (a UserWarning). A first call holds the kernel's
    compile lock (:func:`_compile_lock`) while it compiles or loads."""
    first = _jit.ENABLED and not getattr(fn, "signatures", None)
    t0 = time.perf_counter()
    waited = 0.0
    if first:
        with _compile_lock(fn.__qualname__):
            waited = time.perf_counter() - t0
            out = fn(*args)
    else:
        out = fn(*args)
    took = time.perf_counter() - t0
    if first and took > SLOW_COMPILE_S and fn.__qualname__ not in _SAID_SLOW:
        _SAID_SLOW.add(fn.__qualname__)
        how = (f"compiling the {fn.__qualname__.split('__')[1]} kernel took {took:.0f} s"
               if waited < 1.0 else
               f"the {fn.__qualname__.split('__')[1]} kernel took {took:.0f} s to compile or load, {waited:.0f} s "
               "of it waiting for another process compiling it")
        warnings.warn(f"{how}; numba caches it on disk (cache=True), later runs start at once", stacklevel=3)
    return out


@contextlib.contextmanager
def _compile_lock(qualname: str):
    """One process at a time compiles a kernel: an exclusive flock(2) on a file named by the
    kernel's cache name (its loop, law, view, memory size and source stamp), in the temporary
    directory. numba's on-disk cache has no lock of its own, so processes that first call the
    same kernel at once (a local Dask cluster's workers, the test suite's workers, two studies)
    each compiled it, 10-30 s of CPU apiece (a fresh clone's test run compiled three kernels
    twice). Waiting here, the next one finds the kernel in the cache when the first has written
    it and loads it (~0.1 s). The lock goes with the process if it dies; where flock is missing
    (not POSIX) or the file cannot be made, the kernel compiles without it."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    import tempfile

    try:
        d = Path(tempfile.gettempdir()) / "mavquad-compile-locks"
        d.mkdir(mode=0o700, exist_ok=True)
        f = open(d / f"{qualname}.lock", "a")
    except OSError:
        yield
        return
    with f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _common(controller, scenario: Scenario):
    reason = supported(controller, scenario)
    if reason:
        raise ValueError(f"the compiled path cannot fly this run: {reason}")
    params = scenario.params
    phys = scenario.physics()
    mk = (float(params.arm_length_m), float(params.km_N_m_s2 / params.kf_N_s2))
    return params, phys._consts, mk, derivative_constants(params)


def _memory(controller) -> tuple:
    return tuple(controller.kernel_memory())


def fly(controller, scenario: Scenario = Scenario()) -> Result:
    """``studies.direct.fly`` on the compiled path (same Result, same record)."""
    if scenario.integration == "continuous":
        return fly_continuous(controller, scenario)
    params, c, mk, dk = _common(controller, scenario)
    dt = float(scenario.dt_s)
    n_steps = int(round(scenario.duration_s / dt))
    initial = [float(v) for v in (scenario.initial_state or hover_state(params))]
    if len(initial) != STATE_SIZE:
        raise ValueError(f"initial_state must have {STATE_SIZE} values")
    schedule = _reference_schedule(scenario)
    sched_k = np.array([k for k, _ in schedule], dtype=np.int64)
    sched_p = np.array([tuple(r.position_m) + (r.yaw_rad,) for _, r in schedule], dtype=np.float64)
    ctrl_every, rec_every = int(scenario.control_period_steps), int(scenario.record_every)
    wind = scenario.wind
    E = (np.ascontiguousarray(wind.external_series(0, dt, n_steps), dtype=np.float64) if wind is not None
         else np.zeros((N_EXT, 1)))
    acc_params = params if needs_derivatives(controller) else None
    controller.reset(state_for_controller(0.0, initial, acc_params), 0.0)
    M = tuple(float(v) for v in _memory(controller))
    S = np.array(initial, dtype=np.float64).reshape(STATE_SIZE, 1)
    n_rec_max = n_steps // rec_every + 2
    rec_s, rec_e, rec_r = np.empty((n_rec_max, STATE_SIZE)), np.zeros((n_rec_max, N_EXT)), np.empty((n_rec_max, 3))
    rec_s[0] = initial
    # The record's first reference: the waypoint in force at t = 0.
    j = 0
    while j + 1 < len(schedule) and schedule[j + 1][0] <= 0:
        j += 1
    rec_r[0] = schedule[j][1].position_m
    lim2 = DIVERGENCE_ERROR_M * DIVERGENCE_ERROR_M
    kernel = _kernel(_fly_one, controller, len(M))
    with np.errstate(all="ignore"):
        n_done, diverged, n_rec, M, rx, ry, rz = _call(
            kernel, controller.kernel_constants(), M, c, mk, dk, S, n_steps, dt, ctrl_every, rec_every, sched_k,
            sched_p, E, wind is not None, lim2, rec_s, rec_e, rec_r)
    controller.set_kernel_memory(tuple(M))
    s = S[:, 0].tolist()
    record, status, reason = _record(controller, scenario, params, s, diverged, n_done, n_rec, rec_s, rec_e, rec_r,
                                     E if wind is not None else None, (rx, ry, rz), lim2)
    return Result(record, status, reason, tuple(s))


def _record(controller, scenario, params, s, diverged, n_done, n_rec, rec_s, rec_e, rec_r, E, ref, lim2):
    """``(record, status, reason)`` of a compiled flight from its recorded rows; the last state
    always in the record, even off the grid. ``E``: the disturbance series (None without wind)."""
    dt, rec_every = float(scenario.dt_s), int(scenario.record_every)
    rx, ry, rz = ref
    status, reason = ExitStatus.COMPLETED, ""
    if diverged:
        status = ExitStatus.DIVERGED
        reason = _divergence(s, rx, ry, rz, (n_done - 1) * dt + dt, lim2)
    t_s = np.arange(n_rec + 1, dtype=float) * (dt * rec_every)
    if n_done % rec_every != 0:
        rec_s[n_rec] = s
        rec_e[n_rec] = E[:, n_done - 1] if E is not None else 0.0
        rec_r[n_rec] = (rx, ry, rz)
        t_s[n_rec] = n_done * dt
        n_rec += 1
    record = make_record(params, t_s[:n_rec], rec_s[:n_rec], rec_e[:n_rec], rec_r[:n_rec])
    record.meta.update(record_meta(controller, scenario, status, reason))
    return record, status, reason


def fly_batch(controller, waypoints_m: np.ndarray, scenario: Scenario = Scenario(),
              initial_states: Optional[Sequence] = None, threads: Optional[int] = None,
              window_from_s: Optional[float] = None) -> BatchResult:
    """``studies.direct.fly_batch`` on the compiled path (same BatchResult; ``window_from_s`` as
    there). The controller is built as for the reference batch. ``threads``: how many threads
    fly the vehicles (default :func:`default_threads`); each vehicle's result is the same
    whatever the split."""
    params, c, mk, dk = _common(controller, scenario)
    wp = np.ascontiguousarray(np.asarray(waypoints_m, dtype=float))
    if wp.ndim != 2 or wp.shape[1] != 3:
        raise ValueError(f"waypoints_m must have shape (N, 3), got {wp.shape}")
    n = wp.shape[0]
    dt = float(scenario.dt_s)
    n_steps = int(round(scenario.duration_s / dt))
    if initial_states is None:
        initial_states = [scenario.initial_state or hover_state(params)] * n
    S = np.ascontiguousarray(np.asarray(initial_states, dtype=np.float64).T)
    if S.shape != (STATE_SIZE, n):
        raise ValueError(f"initial_states must be N = {n} states of {STATE_SIZE} values")
    wind = scenario.wind
    acc_params = params if needs_derivatives(controller) else None
    controller.reset(state_for_controller(0.0, tuple(S), acc_params), 0.0)
    mem0 = _memory(controller)
    M0 = np.ascontiguousarray(np.vstack([np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)) for v in mem0]))
    Mout = np.empty_like(M0)
    diverged_at = np.full(n, np.nan)
    wmax2 = np.zeros(n)
    lim2 = DIVERGENCE_ERROR_M * DIVERGENCE_ERROR_M
    t_from = math.inf if window_from_s is None else float(window_from_s)
    if scenario.integration == "continuous":
        nx = len(controller.internal_state())
        if not all(np.array_equal(np.broadcast_to(a, (n,)), np.broadcast_to(b, (n,)))
                   for a, b in zip(controller.internal_state(), mem0[:nx])):
            raise ValueError(f"controller {controller.name!r}: internal_state() is not the start of kernel_memory()")
        E1, E2, E4 = _stage_winds(wind, dt, n_steps)
        mk4 = (float(params.arm_length_m), float(params.km_N_m_s2 / params.kf_N_s2), float(params.arm_length_m),
               float(params.yaw_moment_ratio_m))
        kernel = _continuous_kernel(_fly_many_continuous, controller, nx, len(mem0))
        args = (controller.kernel_constants(), M0, plant_constants(params), mk4, bool(scenario.saturate),
                float(params.motor_force_max_N), S, n_steps, dt, wp, E1, E2, E4, wind is not None, lim2, t_from,
                diverged_at, wmax2, Mout)
    else:
        E = (np.ascontiguousarray(wind.external_series(0, dt, n_steps), dtype=np.float64) if wind is not None
             else np.zeros((N_EXT, 1)))
        kernel = _kernel(_fly_many, controller, len(mem0))
        args = (controller.kernel_constants(), M0, c, mk, dk, S, n_steps, dt, int(scenario.control_period_steps),
                wp, E, wind is not None, lim2, t_from, diverged_at, wmax2, Mout)
    jobs = max(1, min(int(threads or default_threads()), n)) if _jit.ENABLED else 1
    with np.errstate(all="ignore"):
        # The first slice compiles (if not cached) before the others start.
        first = min(n, max(1, n // (16 * jobs)))
        _call(kernel, *args, 0, first)
        if jobs == 1:
            kernel(*args, first, n)
        else:
            # Many more chunks than threads, taken as threads free up: flights end at different
            # times (a diverged one stops), so equal halves would leave a core idle.
            size = max(1, min(CHUNK_VEHICLES, -(-(n - first) // jobs)))
            with ThreadPoolExecutor(jobs) as pool:
                list(pool.map(lambda a: kernel(*args, a, min(n, a + size)), range(first, n, size)))
    # Shared (scalar) memory entries are the times of the last calls: the batch's latest (a
    # diverged vehicle stopped early; the reference batch keeps calling its controller).
    controller.set_kernel_memory(tuple(Mout[j].copy() if isinstance(v, np.ndarray) else float(np.max(Mout[j]))
                                       for j, v in enumerate(mem0)))
    diverged = ~np.isnan(diverged_at)
    s = tuple(S[i].copy() for i in range(STATE_SIZE))
    rx, ry, rz = wp[:, 0], wp[:, 1], wp[:, 2]
    err = np.sqrt((s[0] - rx) ** 2 + (s[1] - ry) ** 2 + (s[2] - rz) ** 2)
    err[diverged] = np.nan
    return _window_result(BatchResult(s, diverged, diverged_at, err), wmax2, window_from_s)


# -- continuous integration: studies/continuous.py's ClosedLoop as one compiled loop ---------
# The templates below are bound per controller (_continuous_kernel): CLAW is its
# ``continuous_law``, OUTPUT its ``continuous_output`` (the applied inputs when they are states,
# the HOSMC's), STAGE one of the two stage evaluations, NX the size of its internal state (the
# first NX entries of its kernel memory, ``internal_state()``), NMEM the memory's size.
CLAW = OUTPUT = STAGE = None
NX = 0


def _applied(mk, sat, f_max, T, u_phi, u_theta, u_psi):
    """``ClosedLoop.forces`` and ``ClosedLoop.applied``: the motor forces (M3) of a wrench,
    clipped to [0, F_max] with saturating motors (Python's ``min(max(f, 0), F_max)``, NaN
    included), and the wrench the plant receives. ``mk`` = (arm, km/kf, arm, yaw moment ratio)."""
    f1, f2, f3, f4 = motor_forces(mk[0], mk[1], T, u_phi, u_theta, u_psi)
    if sat:
        f1 = 0.0 if 0.0 > f1 else f1
        f1 = f_max if f_max < f1 else f1
        f2 = 0.0 if 0.0 > f2 else f2
        f2 = f_max if f_max < f2 else f2
        f3 = 0.0 if 0.0 > f3 else f3
        f3 = f_max if f_max < f3 else f3
        f4 = 0.0 if 0.0 > f4 else f4
        f4 = f_max if f_max < f4 else f4
        T, u_phi, u_theta, u_psi = mixer_wrench(mk[2], mk[3], f1, f2, f3, f4)
    return (f1, f2, f3, f4), (T, u_phi, u_theta, u_psi)


if _jit.ENABLED:
    _applied = numba.njit(cache=True)(_applied)


def _stage_plain(K, M, t, s, ref, ext, pk, mk, sat, f_max):
    """``ClosedLoop.rhs`` of a controller that does not read the acceleration: the law at
    stage (t, s), then the plant under its wrench. Returns (d/dt of the 13 plant states, the
    memory after the law, its info, d/dt of its internal states, the motor forces)."""
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    st = State(t, (s[0], s[1], s[2]), (s[3], s[4], s[5]), (qw, qx, qy, qz), euler_from_quaternion(qw, qx, qy, qz),
               (s[10], s[11], s[12]), None, None)
    out = CLAW(K, M, t, st, ref)
    f, w = _applied(mk, sat, f_max, out[0], out[1], out[2], out[3])
    return plant_rhs_k(pk, s, w[0], w[1], w[2], w[3], ext), out[4], out[5], out[6], f


def _stage_acc(K, M, t, s, ref, ext, pk, mk, sat, f_max):
    """``ClosedLoop.rhs`` of a controller that reads the acceleration: the plant under the
    applied inputs, which are the controller's states (OUTPUT), then the law with the
    plant's accelerations (spec §4.6 step 1)."""
    y = OUTPUT(K, M)
    _, w = _applied(mk, sat, f_max, y[0], y[1], y[2], y[3])
    ds = plant_rhs_k(pk, s, w[0], w[1], w[2], w[3], ext)
    qw, qx, qy, qz = s[6], s[7], s[8], s[9]
    st = State(t, (s[0], s[1], s[2]), (s[3], s[4], s[5]), (qw, qx, qy, qz), euler_from_quaternion(qw, qx, qy, qz),
               (s[10], s[11], s[12]), (ds[3], ds[4], ds[5]), (ds[10], ds[11], ds[12]))
    out = CLAW(K, M, t, st, ref)
    f, _ = _applied(mk, sat, f_max, out[0], out[1], out[2], out[3])
    return ds, out[4], out[5], out[6], f


def _as_row(info):
    """A law's info as a tuple (the PID's is one flag)."""
    return info if isinstance(info, tuple) else (info,)


def _row_size(info) -> int:
    """The length of a law's info tuple, -1 for a single flag (:func:`_as_row`)."""
    return len(info) if isinstance(info, tuple) else -1


def _info_from_row(row, size: int):
    """The inverse of :func:`_as_row` on a recorded row: the info a ``set_kernel_info`` takes."""
    return tuple(float(v) for v in row[:size]) if size >= 0 else bool(row[0])


if _jit.ENABLED:
    from numba.core import types as _nbtypes
    from numba.extending import overload

    @overload(_as_row)
    def _as_row_compiled(info):
        if isinstance(info, _nbtypes.BaseTuple):
            return lambda info: info
        return lambda info: (info,)

    @overload(_row_size)
    def _row_size_compiled(info):
        if isinstance(info, _nbtypes.BaseTuple):
            n = len(info)
            return lambda info: n
        return lambda info: -1


def _axpy(a, h, b):
    """The tuple ``a + h b``, element by element (a stage's internal states)."""
    return tuple([x + h * y for x, y in zip(a, b)])


def _rk4_sum(x, h6, d1, d2, d3, d4):
    """The tuple ``x + h6 (d1 + 2 (d2 + d3) + d4)``, element by element (RK4's step)."""
    return tuple([v + h6 * (a + 2.0 * (b + c) + d) for v, a, b, c, d in zip(x, d1, d2, d3, d4)])


if _jit.ENABLED:
    # Straight-line code for a tuple of any fixed size: the memory stays a tuple in registers.
    # (to_fixed_tuple of a 49-entry array cost 1.5 us, four times a step.)
    def _unrolled(name, args, expr, n):
        body = ", ".join(expr.format(i=i) for i in range(n))
        ns: dict = {}
        exec(f"def {name}({args}):\n    return ({body}{',' if n == 1 else ''})\n", ns)  # noqa: S102
        return ns[name]

    @overload(_axpy)
    def _axpy_compiled(a, h, b):
        return _unrolled("axpy", "a, h, b", "a[{i}] + h * b[{i}]", len(a))

    @overload(_rk4_sum)
    def _rk4_sum_compiled(x, h6, d1, d2, d3, d4):
        return _unrolled("rk4_sum", "x, h6, d1, d2, d3, d4",
                         "x[{i}] + h6 * (d1[{i}] + 2.0 * (d2[{i}] + d3[{i}]) + d4[{i}])", len(x))


def _fly_one_continuous(K, M0, pk, mk, sat, f_max, S, n_steps, dt, rec_every, sched_k, sched_p, E1, E2, E4,
                        has_wind, lim2, rec_s, rec_e, rec_r, smp_period, smp_t, smp_m, smp_i, last_i):
    """One vehicle, ``studies.direct._fly_continuous``'s loop (``ClosedLoop.step``): the
    controller at every RK4 stage, its internal states ``M[:NX]`` integrated with the plant's
    13 by the same RK4 step, read back after the step's first stage. ``S`` (17,) the start,
    stepped in place; ``M0`` (NMEM,) the memory after reset, updated in place; ``E1``, ``E2``,
    ``E4`` (7, n_steps) the wind at t, t + h/2 and t + h of every step (when ``has_wind``);
    ``rec_*`` the record rows (row 0 filled by the caller). With ``smp_period`` > 0 the
    memory and the info after each read-back at a time ``t >= next - 1e-9`` go to
    ``smp_t``, ``smp_m``, ``smp_i`` (``InternalsSampler``'s rule); ``last_i`` gets the last
    law call's info. Returns (steps flown, diverged, record rows, samples, the last law
    call's time, the info's size (:func:`_row_size`), x, y, z of the reference)."""
    nsw = sched_k.shape[0]
    j = 0
    nxt = 1
    while nxt < nsw and sched_k[nxt] <= 0:
        j = nxt
        nxt += 1
    rx, ry, rz, yaw = sched_p[j, 0], sched_p[j, 1], sched_p[j, 2], sched_p[j, 3]
    zero3 = (0.0, 0.0, 0.0)
    e1 = e2 = e4 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    s = np.empty(13)
    for i in range(13):
        s[i] = S[i]
    ss = np.empty(13)
    M = to_fixed_tuple(M0, NMEM)  # the memory, a tuple from here on
    xc = M[:NX]
    h = dt
    h2 = 0.5 * h
    h6 = h / 6.0
    n_rec = 1
    n_smp = 0
    nxt_smp = 0.0
    t_last = 0.0
    n_info = 0
    for k in range(n_steps):
        t = k * dt
        if has_wind:
            e1 = (E1[0, k], E1[1, k], E1[2, k], E1[3, k], E1[4, k], E1[5, k], E1[6, k])
            e2 = (E2[0, k], E2[1, k], E2[2, k], E2[3, k], E2[4, k], E2[5, k], E2[6, k])
            e4 = (E4[0, k], E4[1, k], E4[2, k], E4[3, k], E4[4, k], E4[5, k], E4[6, k])
        ref = Reference((rx, ry, rz), zero3, zero3, yaw, zero3)
        # set_internal_state(xc), the law at the step's start, then read back what it did to its states
        k1, M, info, d1, f = STAGE(K, xc + M[NX:], t, s, ref, e1, pk, mk, sat, f_max)
        xc = M[:NX]
        if smp_period > 0.0 and t >= nxt_smp - 1e-9:
            nxt_smp = t + smp_period
            smp_t[n_smp] = t
            for i in range(NMEM):
                smp_m[n_smp, i] = M[i]
            row = _as_row(info)
            for i in range(len(row)):
                smp_i[n_smp, i] = row[i]
            n_smp += 1
        for i in range(13):
            ss[i] = s[i] + h2 * k1[i]
        k2, M, info, d2, _ = STAGE(K, _axpy(xc, h2, d1) + M[NX:], t + h2, ss, ref, e2, pk, mk, sat, f_max)
        for i in range(13):
            ss[i] = s[i] + h2 * k2[i]
        k3, M, info, d3, _ = STAGE(K, _axpy(xc, h2, d2) + M[NX:], t + h2, ss, ref, e2, pk, mk, sat, f_max)
        for i in range(13):
            ss[i] = s[i] + h * k3[i]
        t_last = t + h
        k4, M, info, d4, _ = STAGE(K, _axpy(xc, h, d3) + M[NX:], t_last, ss, ref, e4, pk, mk, sat, f_max)
        row = _as_row(info)
        n_info = _row_size(info)
        for i in range(len(row)):
            last_i[i] = row[i]
        for i in range(13):
            s[i] = s[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])
        xc = _rk4_sum(xc, h6, d1, d2, d3, d4)
        # RK4 keeps |q| = 1 only to O(h^5); project back onto the unit sphere (as the physics does).
        qw, qx, qy, qz = s[6], s[7], s[8], s[9]
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        s[6], s[7], s[8], s[9] = qw * n, qx * n, qy * n, qz * n
        for i in range(13):
            S[i] = s[i]
        S[13], S[14], S[15], S[16] = f[0], f[1], f[2], f[3]  # the forces at the step's start
        while nxt < nsw and k + 1 >= sched_k[nxt]:
            rx, ry, rz, yaw = sched_p[nxt, 0], sched_p[nxt, 1], sched_p[nxt, 2], sched_p[nxt, 3]
            nxt += 1
        if (k + 1) % rec_every == 0:
            for i in range(17):
                rec_s[n_rec, i] = S[i]
            for i in range(7):
                rec_e[n_rec, i] = e1[i]
            rec_r[n_rec, 0] = rx
            rec_r[n_rec, 1] = ry
            rec_r[n_rec, 2] = rz
            n_rec += 1
        ex_, ey_, ez_ = S[0] - rx, S[1] - ry, S[2] - rz
        if not (ex_ * ex_ + ey_ * ey_ + ez_ * ez_ < lim2) or S[7] * S[7] + S[8] * S[8] > 0.5:
            M = xc + M[NX:]
            for i in range(NMEM):
                M0[i] = M[i]
            return k + 1, True, n_rec, n_smp, t_last, n_info, rx, ry, rz
    M = xc + M[NX:]  # set_internal_state(xc) of the last step
    for i in range(NMEM):
        M0[i] = M[i]
    return n_steps, False, n_rec, n_smp, t_last, n_info, rx, ry, rz


def _fly_many_continuous(K, M0, pk, mk, sat, f_max, S, n_steps, dt, wp, E1, E2, E4, has_wind, lim2, t_from,
                         diverged_at, wmax2, Mout, i0, i1):
    """Vehicles ``i0 <= i < i1`` of a continuous batch, ``studies.direct._fly_batch_continuous``'s
    rule: each vehicle :func:`_fly_one_continuous`'s step to ``wp[i]`` (yaw 0), from its
    column of ``S`` (17, N; stepped in place) with its memory column of ``M0`` (NMEM, N); the
    divergence check every 10 steps puts a diverged vehicle back where it was last sound, its
    controller states too, zeroes its forces and stops it (``diverged_at[i]`` = the time).
    ``wmax2[i]``: the largest squared distance to the waypoint at the steps' starts at
    ``t >= t_from``. ``Mout`` gets the final memories. Threads may fly disjoint ranges at once."""
    zero3 = (0.0, 0.0, 0.0)
    e1 = e2 = e4 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    s = np.empty(13)
    ss = np.empty(13)
    good = np.empty(13)
    h = dt
    h2 = 0.5 * h
    h6 = h / 6.0
    for v in range(i0, i1):
        rx, ry, rz = wp[v, 0], wp[v, 1], wp[v, 2]
        ref = Reference((rx, ry, rz), zero3, zero3, 0.0, zero3)
        for i in range(13):
            s[i] = S[i, v]
            good[i] = s[i]
        M = to_fixed_tuple(M0[:, v], NMEM)  # the memory, a tuple from here on
        xc = M[:NX]
        good_xc = xc
        f = (S[13, v], S[14, v], S[15, v], S[16, v])
        w2 = 0.0
        for k in range(n_steps):
            t = k * dt
            if t >= t_from:
                e2_ = (s[0] - rx) ** 2 + (s[1] - ry) ** 2 + (s[2] - rz) ** 2
                if e2_ > w2:
                    w2 = e2_
            if has_wind:
                e1 = (E1[0, k], E1[1, k], E1[2, k], E1[3, k], E1[4, k], E1[5, k], E1[6, k])
                e2 = (E2[0, k], E2[1, k], E2[2, k], E2[3, k], E2[4, k], E2[5, k], E2[6, k])
                e4 = (E4[0, k], E4[1, k], E4[2, k], E4[3, k], E4[4, k], E4[5, k], E4[6, k])
            # set_internal_state(xc), the law at the step's start, then read back what it did to its states
            k1, M, info, d1, f = STAGE(K, xc + M[NX:], t, s, ref, e1, pk, mk, sat, f_max)
            xc = M[:NX]
            for i in range(13):
                ss[i] = s[i] + h2 * k1[i]
            k2, M, info, d2, _ = STAGE(K, _axpy(xc, h2, d1) + M[NX:], t + h2, ss, ref, e2, pk, mk, sat, f_max)
            for i in range(13):
                ss[i] = s[i] + h2 * k2[i]
            k3, M, info, d3, _ = STAGE(K, _axpy(xc, h2, d2) + M[NX:], t + h2, ss, ref, e2, pk, mk, sat, f_max)
            for i in range(13):
                ss[i] = s[i] + h * k3[i]
            k4, M, info, d4, _ = STAGE(K, _axpy(xc, h, d3) + M[NX:], t + h, ss, ref, e4, pk, mk, sat, f_max)
            for i in range(13):
                s[i] = s[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])
            xc = _rk4_sum(xc, h6, d1, d2, d3, d4)
            qw, qx, qy, qz = s[6], s[7], s[8], s[9]
            n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            s[6], s[7], s[8], s[9] = qw * n, qx * n, qy * n, qz * n
            if k % 10 == 9 or k == n_steps - 1:
                e2_ = (s[0] - rx) ** 2 + (s[1] - ry) ** 2 + (s[2] - rz) ** 2
                if not (e2_ < lim2) or s[7] * s[7] + s[8] * s[8] > 0.5:
                    diverged_at[v] = t + dt
                    for i in range(13):
                        s[i] = good[i]
                    xc = good_xc
                    f = (0.0, 0.0, 0.0, 0.0)
                    break
                for i in range(13):
                    good[i] = s[i]
                good_xc = xc
        wmax2[v] = w2
        for i in range(13):
            S[i, v] = s[i]
        S[13, v], S[14, v], S[15, v], S[16, v] = f[0], f[1], f[2], f[3]
        M = xc + M[NX:]  # set_internal_state(xc)
        for i in range(NMEM):
            Mout[i, v] = M[i]


_STAGES = {"plain": _stage_plain, "acc": _stage_acc}


def _bind(template, qualname: str, **names):
    """``template`` with ``names`` bound as its globals, compiled (on disk, under ``qualname``)."""
    g = dict(template.__globals__, **names)
    fn = types.FunctionType(template.__code__, g, template.__name__)
    fn.__qualname__ = qualname
    return numba.njit(cache=True, nogil=True)(fn) if _jit.ENABLED else fn


def _continuous_kernel(template, controller, nx: int, nmem: int):
    """``template`` (:func:`_fly_one_continuous`, :func:`_fly_many_continuous`) with the
    controller's continuous law bound in (compiled once per loop and law; on disk). The stage
    evaluation is a function of its own, called four times per step, so the law is compiled
    (inlined) once, not four times."""
    law = controller.continuous_law
    kind = "acc" if needs_derivatives(controller) else "plain"
    output = getattr(controller, "continuous_output", None) if kind == "acc" else None
    key = (template.__name__, law, output, kind, nx, nmem)
    fn = _KERNELS.get(key)
    if fn is None:
        name = getattr(law, "__name__", "law")
        tag = f"{name}__{kind}__{nx}__{nmem}__{_source_stamp()}"
        stage = _bind(_STAGES[kind], f"_stage_{kind}__{tag}", CLAW=law, OUTPUT=output)
        fn = _bind(template, f"{template.__name__}__{tag}", STAGE=stage, NX=nx, NMEM=nmem)
        _KERNELS[key] = fn
    return fn


def _stage_winds(wind, dt: float, n_steps: int):
    """The wind at the RK4 stage times of every step: (E1, E2, E4) at t = k dt, t + dt/2, t + dt
    (the same floating-point times ``ClosedLoop.step`` evaluates it at)."""
    if wind is None:
        z = np.zeros((N_EXT, 1))
        return z, z, z
    t = np.arange(n_steps) * dt
    return tuple(np.ascontiguousarray(wind.external_at(ts), dtype=np.float64)
                 for ts in (t, t + 0.5 * dt, t + dt))


def fly_continuous(controller, scenario: Scenario, internals_period_s: Optional[float] = None) -> Result:
    """``studies.direct.fly`` of a continuous scenario on the compiled path (same Result, same
    record). ``internals_period_s``: also ``record.meta["internals"]``, the controller's
    ``internals()`` sampled as :class:`studies.direct.InternalsSampler` samples them."""
    reason = supported_continuous(controller, scenario)
    if reason:
        raise ValueError(f"the compiled path cannot fly this run: {reason}")
    params = scenario.params
    dt = float(scenario.dt_s)
    n_steps = int(round(scenario.duration_s / dt))
    initial = [float(v) for v in (scenario.initial_state or hover_state(params))]
    if len(initial) != STATE_SIZE:
        raise ValueError(f"initial_state must have {STATE_SIZE} values")
    schedule = _reference_schedule(scenario)
    sched_k = np.array([k for k, _ in schedule], dtype=np.int64)
    sched_p = np.array([tuple(r.position_m) + (r.yaw_rad,) for _, r in schedule], dtype=np.float64)
    rec_every = int(scenario.record_every)
    wind = scenario.wind
    E1, E2, E4 = _stage_winds(wind, dt, n_steps)
    needs_acc = needs_derivatives(controller)
    controller.reset(state_for_controller(0.0, initial, params if needs_acc else None), 0.0)
    mem = tuple(float(v) for v in controller.kernel_memory())
    nx = len(controller.internal_state())
    if tuple(float(v) for v in controller.internal_state()) != mem[:nx]:
        raise ValueError(f"controller {controller.name!r}: internal_state() is not the start of kernel_memory()")
    M = np.array(mem, dtype=np.float64)
    S = np.array(initial, dtype=np.float64)
    n_rec_max = n_steps // rec_every + 2
    rec_s, rec_e, rec_r = np.empty((n_rec_max, STATE_SIZE)), np.zeros((n_rec_max, N_EXT)), np.empty((n_rec_max, 3))
    rec_s[0] = initial
    j = 0
    while j + 1 < len(schedule) and schedule[j + 1][0] <= 0:
        j += 1
    rec_r[0] = schedule[j][1].position_m
    period = float(internals_period_s or 0.0)
    n_smp_max = int(n_steps * dt / period) + 2 if period > 0 else 1
    smp_t, smp_m, smp_i = np.empty(n_smp_max), np.empty((n_smp_max, len(mem))), np.zeros((n_smp_max, 64))
    last_i = np.zeros(64)
    pk = plant_constants(params)
    mk = (float(params.arm_length_m), float(params.km_N_m_s2 / params.kf_N_s2), float(params.arm_length_m),
          float(params.yaw_moment_ratio_m))
    lim2 = DIVERGENCE_ERROR_M * DIVERGENCE_ERROR_M
    kernel = _continuous_kernel(_fly_one_continuous, controller, nx, len(mem))
    with np.errstate(all="ignore"):
        n_done, diverged, n_rec, n_smp, t_last, n_info, rx, ry, rz = _call(
            kernel, controller.kernel_constants(), M, pk, mk, bool(scenario.saturate),
            float(params.motor_force_max_N), S, n_steps, dt, rec_every, sched_k, sched_p, E1, E2, E4,
            wind is not None, lim2, rec_s, rec_e, rec_r, period, smp_t, smp_m, smp_i, last_i)
    series = None
    if period > 0:  # the controller's internals() at each sample: its memory and info there
        series = {"t_s": []}
        for i in range(n_smp):
            controller.set_kernel_memory(tuple(smp_m[i].tolist()))
            controller.set_kernel_info(float(smp_t[i]), _info_from_row(smp_i[i], n_info))
            series["t_s"].append(float(smp_t[i]))
            for k, v in controller.internals().items():
                series.setdefault(k, []).append(float(v))
    controller.set_kernel_memory(tuple(M.tolist()))
    controller.set_kernel_info(float(t_last), _info_from_row(last_i, n_info))
    s = S.tolist()
    record, status, reason = _record(controller, scenario, params, s, diverged, n_done, n_rec, rec_s, rec_e, rec_r,
                                     E1 if wind is not None else None, (rx, ry, rz), lim2)
    if series is not None:
        record.meta["internals"] = series
    return Result(record, status, reason, tuple(s))
