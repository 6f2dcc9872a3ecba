"""Continuous-time closed loop: the plant and the controller as one ODE (spec §2.9).

The thesis simulated its controllers in MATLAB with the plant and every controller state —
integrators, desired-angle integrators, adaptive coefficients — integrated together, and
spec §2.9 asks for exactly that: "fixed-step RK4, dt = 1e-3 s, with the plant and all
controller internal states integrated together". ``studies.direct.fly`` in its default
``sampled`` mode does what a flight computer does instead: the controller runs at its own
rate, its output is held over the physics steps (zero-order hold) and its states advance
by explicit Euler between calls. Both are legitimate; they are different experiments
(docs/design2_3.md, "Continuous time against sampled control").

Here (``integration = "continuous"``) the controller is evaluated at every RK4 stage, at the
stage's time and state, and its internal states are integrated by the same RK4 step as the
plant. The controller supplies the law and nothing else, through four methods each of the
five controllers has (one source of every equation for both modes: ``update`` in sampled
mode is ``evaluate`` plus an explicit-Euler step of the same derivatives):

* ``internal_state()`` / ``set_internal_state(x)``: its states as a flat tuple;
* ``evaluate(t, state, reference) -> Wrench``: the law at the current states, which are not
  advanced;
* ``internal_derivative()``: d/dt of ``internal_state()`` at the last ``evaluate``;
* ``state_output()`` (only controllers that read the acceleration, the HOSMC): the applied
  inputs when they are states, so that the acceleration at a stage is the plant's under the
  input being applied there (spec §4.6 step 1: no algebraic loop).

Once per step the runner reads the states back after evaluating the step's start
(``internal_state()`` after stage 1): what the law does to its own states there — a clamp of
the anti-windup, the freeze of the adaptation, the SMC's filter started at its first call —
is kept. The disturbance is evaluated at the stage times (every wind model depends on time
only). Supported: ideal actuators (the thesis) or saturating motors without lag, no ground;
anything else is a ``ValueError`` (the sampled mode has them).

Works on floats (one vehicle) or (N,) arrays (a batch), the same code.
"""

from __future__ import annotations

import math

import numpy as np

from mavquad._jit import jitable
from mavquad.control.types import State
from mavquad.frames import euler_from_quaternion
from mavquad.vehicle import mixer_wrench, motor_forces_from_wrench
from sitl.world.physics import NO_EXTERNAL

CONTINUOUS_METHODS = ("internal_state", "set_internal_state", "evaluate", "internal_derivative")


def check_continuous(controller, scenario) -> None:
    """``ValueError`` unless ``controller`` and ``scenario`` can be integrated in continuous time."""
    missing = [m for m in CONTINUOUS_METHODS if not hasattr(controller, m)]
    if missing:
        raise ValueError(f"controller {getattr(controller, 'name', controller)!r} has no continuous-time form "
                         f"(missing {', '.join(missing)})")
    if scenario.params.motor_time_constant_s > 0:
        raise ValueError("continuous integration models ideal or instantaneous saturating motors; "
                         "a motor lag needs integration 'sampled'")
    if scenario.ground:
        raise ValueError("continuous integration has no ground model; use integration 'sampled' with a ground")


def plant_rhs(params, s, wrench, ext) -> tuple:
    """d/dt of the 13 rigid-body states (position, velocity, quaternion, body rates) under the
    applied ``wrench`` = (T, (U_phi, U_theta, U_psi)) and the disturbance ``ext``: eqs (1), (2)
    and the quaternion kinematics, written as the physics kernel writes them
    (``sitl.world.physics._rk4``; ``studies.direct.plant_derivatives`` is the same (1), (2))."""
    return make_plant_rhs(params)(s, wrench, ext)


def plant_constants(params) -> tuple:
    """The vehicle constants :func:`plant_rhs_k` reads, plain floats: (1/m, g, Ixx, Iyy, Izz,
    (Iyy - Izz)/Ixx, (Izz - Ixx)/Iyy, (Ixx - Iyy)/Izz)."""
    ixx, iyy, izz = float(params.Ixx_kg_m2), float(params.Iyy_kg_m2), float(params.Izz_kg_m2)
    return (1.0 / params.mass_kg, float(params.g_m_s2), ixx, iyy, izz, (iyy - izz) / ixx, (izz - ixx) / iyy,
            (ixx - iyy) / izz)


@jitable
def plant_rhs_k(pk, s, thrust, u_phi, u_theta, u_psi, ext) -> tuple:
    """:func:`plant_rhs` with the vehicle as ``pk`` = :func:`plant_constants` and the wrench
    as four numbers (what the compiled continuous loop calls). The same operations in the
    same order as the physics kernel (so the same bits): ``(iyy - izz) / ixx * q * r`` is
    ``((iyy - izz) / ixx) * q * r``."""
    inv_m, g, ixx, iyy, izz, a_p, a_q, a_r = pk
    qw, qx, qy, qz, p, q, r = s[6], s[7], s[8], s[9], s[10], s[11], s[12]
    t2m = 2.0 * (thrust + ext[3]) * inv_m  # 2 T / m, for R_BW e3 T / m
    return (s[3], s[4], s[5],
            (qx * qz + qw * qy) * t2m + ext[0] * inv_m,  # (1)
            (qy * qz - qw * qx) * t2m + ext[1] * inv_m,
            (0.5 - (qx * qx + qy * qy)) * t2m + ext[2] * inv_m - g,
            -0.5 * (qx * p + qy * q + qz * r), 0.5 * (qw * p + qy * r - qz * q),  # 2 qdot = q (x) (0, w)
            0.5 * (qw * q - qx * r + qz * p), 0.5 * (qw * r + qx * q - qy * p),
            (u_phi + ext[4]) / ixx + a_p * q * r,  # (2)
            (u_theta + ext[5]) / iyy + a_q * r * p,
            (u_psi + ext[6]) / izz + a_r * p * q)


def make_plant_rhs(params):
    """:func:`plant_rhs` for one vehicle's ``params``, its constants computed once: the
    closed loop calls it at every RK4 stage (:func:`plant_rhs_k`)."""
    pk = plant_constants(params)

    def rhs(s, wrench, ext) -> tuple:
        thrust, (u_phi, u_theta, u_psi) = wrench
        return plant_rhs_k(pk, s, thrust, u_phi, u_theta, u_psi, ext)

    return rhs


_new_state = tuple.__new__  # State(...) without its Python-level __new__ (a stage builds one)


def _stage(s, h, k) -> list:
    """The RK4 stage state ``s + h k`` of the 13 plant states (written out: the closed loop's
    hot path; the same ``a + h * b`` per element as a comprehension would compute)."""
    s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11, s12 = s
    k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11, k12 = k
    return [s0 + h * k0, s1 + h * k1, s2 + h * k2, s3 + h * k3, s4 + h * k4, s5 + h * k5, s6 + h * k6,
            s7 + h * k7, s8 + h * k8, s9 + h * k9, s10 + h * k10, s11 + h * k11, s12 + h * k12]


def _rk4_sum(s, h6, k1, k2, k3, k4) -> list:
    """``s + h/6 (k1 + 2 (k2 + k3) + k4)`` of the 13 plant states, element by element."""
    return [a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]


class ClosedLoop:
    """The right-hand side of plant + controller, and its RK4 step (floats or (N,) arrays).

    ``rhs(t, s, xc, ref)`` -> (ds (13), dxc, the controller's wrench, ext): the stage derivative;
    ``step(t, h, s, xc, ref)`` -> (s, xc, forces at the step's start, ext there).
    """

    def __init__(self, controller, params, wind=None, saturate: bool = False, needs_acc: bool = False) -> None:
        self.c = controller
        self.params = params
        self.wind = wind
        self.saturate = saturate
        self.f_max = params.motor_force_max_N
        self.needs_acc = needs_acc
        self._ext_t, self._ext = None, NO_EXTERNAL
        self._plant = make_plant_rhs(params)

    def _external(self, t, s):
        """The disturbance at time ``t``; every wind model depends on time only, so the two RK4
        stages at t + h/2 and the last stage and the next step's first (t + h) share one call."""
        if self.wind is None:
            return NO_EXTERNAL
        if t == self._ext_t:
            return self._ext
        self._ext_t, self._ext = t, self.wind.external(t, s)
        return self._ext

    def forces(self, w):
        """The motor forces (M3) of wrench ``w``, clipped to [0, F_max] with saturating motors."""
        f = motor_forces_from_wrench(self.params, w.thrust_N, *w.torque_Nm)
        if self.saturate:
            lo, hi = 0.0, self.f_max
            if isinstance(f[0], np.ndarray):
                return tuple(np.clip(v, lo, hi) for v in f)
            return tuple(min(max(v, lo), hi) for v in f)
        return f

    def applied(self, w):
        """The wrench the plant receives: the controller's, or that of the clipped forces."""
        if not self.saturate:
            return w.thrust_N, w.torque_Nm
        thrust, u_phi, u_theta, u_psi = mixer_wrench(self.params.arm_length_m, self.params.yaw_moment_ratio_m,
                                                     *self.forces(w))
        return thrust, (u_phi, u_theta, u_psi)

    def rhs(self, t, s, xc, ref):
        """(d/dt of the 13 plant states, d/dt of the controller states, the controller's wrench, ext)."""
        c = self.c
        c.set_internal_state(xc)
        ext = self._external(t, s) if self.wind is not None else NO_EXTERNAL
        qw, qx, qy, qz = s[6], s[7], s[8], s[9]
        euler = euler_from_quaternion(qw, qx, qy, qz)
        if self.needs_acc:
            # The input applied at this stage is the controller's state: its acceleration is the plant's.
            ds = self._plant(s, self.applied(c.state_output()), ext)
            st = _new_state(State, (t, (s[0], s[1], s[2]), (s[3], s[4], s[5]), (qw, qx, qy, qz), euler,
                                    (s[10], s[11], s[12]), ds[3:6], ds[10:13]))
            w = c.evaluate(t, st, ref)
        else:
            st = _new_state(State, (t, (s[0], s[1], s[2]), (s[3], s[4], s[5]), (qw, qx, qy, qz), euler,
                                    (s[10], s[11], s[12]), None, None))
            w = c.evaluate(t, st, ref)
            ds = self._plant(s, self.applied(w), ext)
        return ds, c.internal_derivative(), w, ext

    def step(self, t, h, s, xc, ref):
        rhs = self.rhs
        k1, d1, w0, e0 = rhs(t, s, xc, ref)
        xc = self.c.internal_state()  # read back: what the law did to its states at the step's start
        h2 = 0.5 * h
        k2, d2, _, _ = rhs(t + h2, _stage(s, h2, k1), [a + h2 * b for a, b in zip(xc, d1)], ref)
        k3, d3, _, _ = rhs(t + h2, _stage(s, h2, k2), [a + h2 * b for a, b in zip(xc, d2)], ref)
        k4, d4, _, _ = rhs(t + h, _stage(s, h, k3), [a + h * b for a, b in zip(xc, d3)], ref)
        h6 = h / 6.0
        s_new = _rk4_sum(s, h6, k1, k2, k3, k4)
        xc_new = tuple([a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(xc, d1, d2, d3, d4)])
        # RK4 keeps |q| = 1 only to O(h^5); project back onto the unit sphere (as the physics does).
        qw, qx, qy, qz = s_new[6:10]
        sq = qw * qw + qx * qx + qy * qy + qz * qz
        n = 1.0 / (np.sqrt(sq) if isinstance(sq, np.ndarray) else math.sqrt(sq))
        s_new[6:10] = (qw * n, qx * n, qy * n, qz * n)
        self.c.set_internal_state(xc_new)
        return s_new, xc_new, self.forces(w0), e0
