"""Design II: PD controller with self-adapting sliding-surface coefficients (spec §6, eqs (27)–(58)).

The law, in the thesis frame (ENU world, FLU body, SI units), with errors ``e = desired − actual``:

* z and yaw: fixed-coefficient sliding surfaces (34), (37) and the laws (42), (43).
* x–θ and y–φ: coupled surfaces (45) ``S_x = Cx1 e_x + Cx2 eV_x + Cx3 e_th + Cx4 e_q`` (and
  ``S_y`` alike), the control laws (49), (54), and the adaptation laws (50)–(53), (55)–(58)
  ``dC_i/dt = −gamma_i (de_i/dt) / S``.
* The error derivatives are the linear model's (A2)/(A3) (spec §10.4, A-20), so that the law
  is exactly the PD (32)/(31) with the coefficient-dependent gains (A4):
  ``de_x/dt = eV_x``, ``deV_x/dt = g e_th (+ a_des)``, ``de_th/dt = e_q = −q``,
  ``de_q/dt = −U3/Iyy``; ``deV_y/dt = −g e_phi (+ a_des)``, ``de_p/dt = −U2/Ixx``.

**Regularisation (spec §6.5, [ADD], not in the thesis).** The exact law is singular at
``S = 0`` (1/S in (50)–(58), reached in finite time, §6.5) and at ``C4 = 0`` (1/C4 in (49),
(54)). ``AdaptivePDGains.regularisation`` selects the treatment:

* ``"safe"`` (default): (A5) ``1/S -> S/(S^2 + eps_S^2)``, (A6) ``|dC_i/dt| <= Cdot_max``,
  (A7) ``C4_used = sign(C4) max(|C4|, C4_min)`` in (49)/(54); optionally the C4 projection
  (``C4_projection``: dC4/dt := 0 while ``|C4| <= C4_min`` and dC4/dt points toward 0).
* ``"exact"``: the thesis's law literally (for study). Its discrete-time solution is decided
  by the step size once S crosses 0; a division by an exact zero gives ±inf / NaN (never an
  exception), which the runner reports as a diverged flight.

(A8) ``adaptation_freeze_s``: from that time on dC/dt := 0 and the coefficients are kept
(Case IV); ``adaptation_freeze_s = 0`` flies the fixed-coefficient PD of the initial set.

**Integration.** The coefficients are controller states integrated by explicit Euler between
calls: ``C(t) = C(t_prev) + (t − t_prev) dC/dt(t_prev)`` (at 1 kHz in ``studies.direct``); the
plant is RK4 (spec §2.9 integrates both together; the difference is O(dt)).

**Interfaces.** ``("direct", "rates")``. The x–θ law (49) is one torque from the position,
velocity, attitude and rate errors together; there is no honest position/attitude split:
rewriting (49) as ``kp_th (theta_d − theta) − kd_th q`` needs ``theta_d = (kp_x e_x + kd_x
eV_x)/kp_th``, and ``kp_th = Iyy (g Cx2 + Kx Cx3)/Cx4`` is negative for the thesis's own Case
III start (and passes through 0 while the coefficients adapt); an autopilot's attitude loop
would also replace the law's ``kp_th, kd_th``, so (53), which needs the applied U3, would no
longer describe the loop. So no ``"attitude"``. For ``"rates"``, ``position_loop`` runs the
whole law (and the adaptation) and returns the collective thrust U1 with the thesis's attitude
reference (27) (level, heading psi_des), which the rates interface does not send;
``attitude_loop`` then returns the torque of that same law, and must follow ``position_loop``
at the same time ``t``.

**Heading.** The thesis flies psi = 0. The horizontal errors are rotated into the frame of the
reference heading psi_des (A-11), an identity at psi_des = 0.

Batches: every gain, initial coefficient and the state may be numpy arrays of shape (N,)
(``studies.direct.fly_batch``); the arithmetic is the same code through ``mavquad._xp``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from mavquad._jit import jitable
from mavquad._xp import array_divide, backend, is_array
from mavquad.control.types import AttitudeTarget, Reference, State, Wrench
from mavquad.frames import quaternion_from_euler
from mavquad.vehicle import QuadrotorParams

REGULARISATIONS = ("safe", "exact")


def _finite(name: str, v, positive: bool = False, nonneg: bool = False) -> None:
    a = np.asarray(v, dtype=float)
    if a.ndim > 1 or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite number(s) (a float or an (N,) array), got {v!r}")
    if positive and not np.all(a > 0):
        raise ValueError(f"{name} must be > 0, got {v!r}")
    if nonneg and not np.all(a >= 0):
        raise ValueError(f"{name} must be >= 0, got {v!r}")


def _four(name: str, v) -> tuple:
    """A per-coefficient value (i = 1..4) from one value or a 4-tuple."""
    if isinstance(v, (tuple, list)):
        if len(v) != 4:
            raise ValueError(f"{name} must be one value or 4 values, got {v!r}")
        return tuple(v)
    return (v,) * 4


def check_coefficients(name: str, c, n: int) -> None:
    if not isinstance(c, (tuple, list)) or len(c) != n:
        raise ValueError(f"{name} must be {n} coefficients, got {c!r}")
    for i, v in enumerate(c):
        _finite(f"{name}[{i}]", v)


@dataclass(frozen=True)
class SlidingPDGains:
    """What Designs II and III share (spec §6.2–6.3, §10.4): loop gains and coefficient sets.

    ``Cx``, ``Cy``: the initial x–θ and y–φ coefficients (C1..C4) of (45); any entry may be an
    (N,) array (one set per vehicle of a batch). ``Cz``, ``Cpsi``: the fixed z and yaw
    coefficients of (34), (37). ``Kx .. Kpsi`` [1/s]: the reaching gains of (42), (43), (49),
    (54). ``tilt_compensation``: U1 / (cos phi cos theta) (A-25, not in the thesis; off).
    """

    Kx: float = 1.0
    Ky: float = 1.0
    Kz: float = 1.0
    Kpsi: float = 1.0
    Cz: tuple = (1.0, 1.0)
    Cpsi: tuple = (1.0, 1.0)
    Cx: tuple = (1.0, 1.0, 1.0, 1.0)
    Cy: tuple = (-1.0, -1.0, 1.0, 1.0)
    tilt_compensation: bool = False

    def __post_init__(self) -> None:
        for k in ("Kx", "Ky", "Kz", "Kpsi"):
            _finite(k, getattr(self, k), positive=True)  # C-17: stable for any *positive* K
        check_coefficients("Cz", self.Cz, 2)
        check_coefficients("Cpsi", self.Cpsi, 2)
        check_coefficients("Cx", self.Cx, 4)
        check_coefficients("Cy", self.Cy, 4)
        if not all(np.all(np.asarray(c[1], dtype=float) != 0) for c in (self.Cz, self.Cpsi)):
            raise ValueError("Cz2 and Cpsi2 must be non-zero ((42), (43) divide by them)")


@dataclass(frozen=True)
class AdaptivePDGains(SlidingPDGains):
    """Design II settings (spec §10.4). ``gamma_x``, ``gamma_y``: adaptation gains of (50)–(58)
    (one value for all four coefficients, as the thesis sets them, or four), SI units.

    ``regularisation``: ``"safe"`` ((A5)–(A7) with ``eps_S``, ``Cdot_max`` [1/s],
    ``C4_min``, optional ``C4_projection``) or ``"exact"`` (the thesis's law, singular).
    """

    gamma_x: object = 0.1
    gamma_y: object = 0.1
    regularisation: str = "safe"
    eps_S: float = 0.01
    Cdot_max: float = 2.0
    C4_min: float = 0.05
    C4_projection: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        for k in ("gamma_x", "gamma_y"):
            for i, v in enumerate(_four(k, getattr(self, k))):
                _finite(f"{k}[{i}]", v, nonneg=True)
        if self.regularisation not in REGULARISATIONS:
            raise ValueError(f"regularisation must be one of {REGULARISATIONS}, got {self.regularisation!r}")
        _finite("eps_S", self.eps_S, positive=True)
        if not np.all(np.asarray(self.Cdot_max, dtype=float) > 0):  # math.inf: no rate clip
            raise ValueError(f"Cdot_max must be > 0 (inf for no clip), got {self.Cdot_max!r}")
        _finite("C4_min", self.C4_min, nonneg=True)


def _num(v):
    """A float, or a float array for an (N,) per-vehicle value."""
    return np.asarray(v, dtype=float) if isinstance(v, (np.ndarray, list)) else float(v)


@jitable
def _div(a, b):
    """a / b; for floats a division by an exact zero gives ±inf or NaN, as numpy does."""
    if is_array(b) or is_array(a):
        return array_divide(a, b)
    if b != 0.0:
        return a / b
    if a == 0.0 or a != a:
        return math.nan
    return math.copysign(math.inf, a) * math.copysign(1.0, b)


@jitable
def c4_floor(C4, m):
    """(A7): ``sign(C4) max(|C4|, m)``, the C4 that (49)/(54) divide by (sign(0) = +)."""
    if m == 0.0:
        return C4
    if is_array(C4):
        xp = backend(C4)
        return xp.where(C4 >= 0.0, xp.maximum(C4, m), xp.minimum(C4, -m))
    return (C4 if C4 > m else m) if C4 >= 0.0 else (C4 if C4 < -m else -m)


# -- the laws, on plain numbers (floats, or (N,) arrays): the one source of Designs II, III ----
@jitable
def sliding_pd_outputs(k, pv, Cx, Cy, state: State, ref: Reference):
    """The surfaces (34)–(37), (45) and the laws (42), (43), (49), (54) at the coefficients
    ``Cx``, ``Cy`` (4 each): ``(U1, U2, U3, U4, psi_des, (S_x, S_y, S_z, S_psi), e_x, de_x, e_y, de_y)``
    with the errors ``e_x = (e_x, eV_x, e_th, e_q)`` and their rates (A2), ``e_y``, ``de_y`` (A3).

    ``k`` = (g, m, Ixx, Iyy, Izz, C4_min of (A7) (0: exact 1/C4), tilt compensation 1.0 / 0.0,
    thrust limit flag, thrust limit [N]); ``pv`` = (Kx, Ky, Kz, Kpsi, Cz1, Cz2, Cpsi1, Cpsi2),
    which may be per-vehicle.
    """
    g, mass, ixx, iyy, izz, c4_min, tilt_comp, has_tmax, tmax = k
    Kx, Ky, Kz, Kpsi, cz1, cz2, cp1, cp2 = pv
    x, y, z = state.position_m
    xp = backend(x)
    vx, vy, vz = state.velocity_m_s
    rx, ry, rz = ref.position_m
    rvx, rvy, rvz = ref.velocity_m_s
    rax, ray, raz = ref.acceleration_m_s2
    phi, theta, psi = state.euler_rad
    p, q, r = state.body_rates_rad_s
    psi_d = ref.yaw_rad
    # Errors desired - actual, horizontal ones in the reference-heading frame.
    ex, ey, ez = rx - x, ry - y, rz - z
    evx, evy, evz = rvx - vx, rvy - vy, rvz - vz
    if is_array(psi_d) or psi_d != 0.0:  # psi_d = 0 (thesis): identity
        c, s = xp.cos(psi_d), xp.sin(psi_d)
        ex, ey = c * ex + s * ey, c * ey - s * ex
        evx, evy = c * evx + s * evy, c * evy - s * evx
        rax, ray = c * rax + s * ray, c * ray - s * rax
    eth, eq = -theta, -q  # theta_des = q_des = 0 (27), (28); e_q = -q
    ephi, ep = -phi, -p
    # (A2), (A3): de_x/dt = eV_x, deV_x/dt = g e_th (+ a_des), de_th/dt = e_q; y with -g.
    dvx = rax + g * eth
    dvy = ray - g * ephi
    cx1, cx2, cx3, cx4 = Cx
    cy1, cy2, cy3, cy4 = Cy
    Sx = cx1 * ex + cx2 * evx + cx3 * eth + cx4 * eq  # (45)
    Sy = cy1 * ey + cy2 * evy + cy3 * ephi + cy4 * ep  # (35)
    Sz = cz1 * ez + cz2 * evz  # (34), (39)
    er = -r
    Spsi = cp1 * xp.wrap_pi(psi_d - psi) + cp2 * er  # (37)
    # (49): U3 = (Iyy/Cx4) [Cx1 de_x/dt + Cx2 deV_x/dt + Cx3 de_th/dt + Kx S_x]; (54) for U2.
    nx = cx1 * evx + cx2 * dvx + cx3 * eq + Kx * Sx
    ny = cy1 * evy + cy2 * dvy + cy3 * ep + Ky * Sy
    if c4_min > 0.0:
        U3 = iyy * nx / c4_floor(cx4, c4_min)
        U2 = ixx * ny / c4_floor(cy4, c4_min)
    else:  # exact: 1/C4 may be 1/0
        U3 = iyy * _div(nx, cx4)
        U2 = ixx * _div(ny, cy4)
    # (42): U1 = m (g + Vzdot_des + (1/Cz2)(Cz1 de_z/dt + Kz S_z)), de_z/dt = eV_z
    U1 = mass * (g + raz + (cz1 * evz + Kz * Sz) / cz2)
    if tilt_comp > 0.0:
        U1 = U1 / xp.maximum(xp.cos(phi) * xp.cos(theta), 0.2)
    if has_tmax > 0.0:
        U1 = xp.clip(U1, 0.0, tmax)
    # (43): U4 = Izz (rdot_des + (1/Cpsi2)(Cpsi1 de_psi/dt + Kpsi S_psi)), de_psi/dt ~ e_r
    U4 = izz * (cp1 * er + Kpsi * Spsi) / cp2
    return (U1, U2, U3, U4, psi_d, (Sx, Sy, Sz, Spsi), (ex, evx, eth, eq), (evx, dvx, eq, -U3 / iyy),
            (ey, evy, ephi, ep), (evy, dvy, ep, -U2 / ixx))


@jitable
def adaptive_rates(gammas, derivs, S, C4, safe, eps2, cmax, projection, c4_min):
    """(50)–(53) / (55)–(58) at one sample, ``dC_i/dt = -gamma_i (de_i/dt) / S``, with (A5),
    (A6) and the optional C4 projection when ``safe`` (1.0 / 0.0; exact 1/S otherwise)."""
    d1, d2, d3, d4 = derivs
    g1, g2, g3, g4 = gammas
    if safe > 0.0:
        inv = S / (S * S + eps2)  # (A5)
    else:
        inv = _div(1.0, S)
    r1, r2, r3, r4 = -g1 * d1 * inv, -g2 * d2 * inv, -g3 * d3 * inv, -g4 * d4 * inv
    if safe > 0.0:
        if is_array(cmax) or cmax != math.inf:  # (A6)
            xp = backend(r1)
            r1, r2, r3, r4 = (xp.clip(r1, -cmax, cmax), xp.clip(r2, -cmax, cmax), xp.clip(r3, -cmax, cmax),
                              xp.clip(r4, -cmax, cmax))
        if projection > 0.0:  # no dC4/dt pushing |C4| further below C4_min
            xp = backend(r4)
            toward_zero = (xp.fabs(C4) <= c4_min) & (r4 * C4 < 0.0)
            r4 = xp.where(toward_zero, 0.0 * r4, r4)
    return (r1, r2, r3, r4)


@jitable
def adaptive_pd_step(k, mem, t, state: State, ref: Reference, advance):
    """Design II, one sample: ``(U1, U2, U3, U4, mem, (S_x, S_y, S_z, S_psi, psi_des))``.

    Advances the coefficients to ``t`` by explicit Euler with the stored rates (``advance``;
    up to the freeze time), evaluates the laws, then the rates at this sample (0 once frozen).
    ``k`` = (the constants of :func:`sliding_pd_outputs`, freeze time [s] (inf: never), safe,
    C4 projection); ``mem`` = (Cx 4, Cy 4, dCx 4, dCy 4, t_prev, then the per-vehicle
    parameters: the ``pv`` of :func:`sliding_pd_outputs`, gamma_x 4, gamma_y 4, eps_S^2, Cdot_max).
    """
    kb, freeze, safe, projection = k
    Cx, Cy, dCx, dCy, t_prev = mem[0:4], mem[4:8], mem[8:12], mem[12:16], mem[16]
    pv, gx, gy, eps2, cmax = mem[17:25], mem[25:29], mem[29:33], mem[33], mem[34]
    t_adapt_end = t if t < freeze else freeze
    if advance and t_adapt_end > t_prev:
        dt = t_adapt_end - t_prev
        Cx = (Cx[0] + dt * dCx[0], Cx[1] + dt * dCx[1], Cx[2] + dt * dCx[2], Cx[3] + dt * dCx[3])
        Cy = (Cy[0] + dt * dCy[0], Cy[1] + dt * dCy[1], Cy[2] + dt * dCy[2], Cy[3] + dt * dCy[3])
        t_prev = t_adapt_end
    U1, U2, U3, U4, psi_d, surf, ex, dex, ey, dey = sliding_pd_outputs(kb, pv, Cx, Cy, state, ref)
    if t >= freeze:
        zero = 0.0 * Cx[0]
        dCx = (zero, zero, zero, zero)
        dCy = (zero, zero, zero, zero)
    else:
        dCx = adaptive_rates(gx, dex, surf[0], Cx[3], safe, eps2, cmax, projection, kb[5])
        dCy = adaptive_rates(gy, dey, surf[1], Cy[3], safe, eps2, cmax, projection, kb[5])
    return U1, U2, U3, U4, Cx + Cy + dCx + dCy + (t_prev,) + mem[17:], surf + (psi_d,)


@jitable
def adaptive_pd_update(k, mem, t, state: State, ref: Reference):
    """Design II, direct mode, one sampled call (:func:`adaptive_pd_step` advancing)."""
    return adaptive_pd_step(k, mem, t, state, ref, True)


@jitable
def adaptive_pd_continuous(k, mem, t, state: State, ref: Reference):
    """Design II in continuous time, one evaluation (studies/continuous.py: at every RK4 stage):
    :func:`adaptive_pd_step` without advancing, and ``dx`` = d/dt of the coefficients
    ``mem[0:8]``, the rates (50)–(53), (55)–(58) it computed (0 once frozen)."""
    U1, U2, U3, U4, mem, info = adaptive_pd_step(k, mem, t, state, ref, False)
    return U1, U2, U3, U4, mem, info, mem[8:16]


class SlidingPDBase:
    """The common part of Designs II and III: errors, surfaces (34)–(37), laws (42), (43),
    (49), (54), the freeze, internals and the PD export. Subclasses add the adaptation."""

    name = "sliding_pd"
    interfaces = ("direct", "rates")
    telemetry_needs = ("position", "velocity", "attitude", "body_rates")
    _C4_MIN = 0.0  # the floor of (A7) used in (49)/(54); set per instance

    def __init__(self, params: QuadrotorParams, gains: SlidingPDGains,
                 thrust_max_N: Optional[float] = None, adaptation_freeze_s: Optional[float] = None) -> None:
        if adaptation_freeze_s is not None and not (math.isfinite(adaptation_freeze_s) and adaptation_freeze_s >= 0):
            raise ValueError(f"adaptation_freeze_s must be >= 0 or None, got {adaptation_freeze_s!r}")
        self.params = params
        self.gains = gains
        self.thrust_max_N = thrust_max_N
        self.adaptation_freeze_s = adaptation_freeze_s
        self.reset(None, 0.0)

    # -- memory --------------------------------------------------------------------------
    def reset(self, state: Optional[State], t: float) -> None:
        zero = 0.0 * state.position_m[0] if state is not None else 0.0
        g = self.gains
        self.Cx = [zero + c for c in g.Cx]
        self.Cy = [zero + c for c in g.Cy]
        self._reset_adaptation(zero)
        self._t_prev = t
        self.t_s = t
        self.Sx = self.Sy = self.Sz = self.Spsi = zero
        self._last = None  # (t, torque) of the last position_loop, for attitude_loop

    def _reset_adaptation(self, zero) -> None:
        raise NotImplementedError

    def frozen(self, t: Optional[float] = None) -> bool:
        """Whether the adaptation is stopped at time ``t`` (default: the last update)."""
        t = self.t_s if t is None else t
        return self.adaptation_freeze_s is not None and t >= self.adaptation_freeze_s

    # -- the law ---------------------------------------------------------------------------
    def c4_used(self, C4):
        """(A7): ``sign(C4) max(|C4|, C4_min)``, the C4 that (49)/(54) divide by (sign(0) = +)."""
        return c4_floor(C4, self._C4_MIN)

    def _base_constants(self) -> tuple:
        """``k`` of :func:`sliding_pd_outputs` (shared by a batch)."""
        P = self.params
        return (float(P.g_m_s2), float(P.mass_kg), float(P.Ixx_kg_m2), float(P.Iyy_kg_m2), float(P.Izz_kg_m2),
                float(self._C4_MIN), 1.0 if self.gains.tilt_compensation else 0.0,
                0.0 if self.thrust_max_N is None else 1.0,
                0.0 if self.thrust_max_N is None else float(self.thrust_max_N))

    def _base_per_vehicle(self) -> tuple:
        """``pv`` of :func:`sliding_pd_outputs` (floats or (N,) arrays)."""
        g = self.gains
        return (g.Kx, g.Ky, g.Kz, g.Kpsi) + tuple(g.Cz) + tuple(g.Cpsi)

    def _freeze_time(self) -> float:
        return math.inf if self.adaptation_freeze_s is None else float(self.adaptation_freeze_s)

    def kernel_constants(self) -> tuple:
        """``k`` of the law (``law``): constants shared by a batch, plain floats."""
        raise NotImplementedError

    def kernel_memory(self) -> tuple:
        """``mem`` of the law: the adaptive states, the time they were last advanced to, and the
        per-vehicle parameters (floats, or (N,) arrays for a batch)."""
        raise NotImplementedError

    def set_kernel_memory(self, mem) -> None:
        raise NotImplementedError

    def _step(self, t: float, state: State, ref: Reference, advance: bool = True):
        """One sample: advance the adaptation to ``t`` (``advance``; continuous time integrates
        it outside instead), then the surfaces (34)–(37), (45) and the laws (42), (43), (49),
        (54) at the current C, then the adaptation rates at this sample (the law ``_law_step``)."""
        U1, U2, U3, U4, mem, info = self._law_step(self.kernel_constants(), self.kernel_memory(), t, state, ref,
                                                   advance)
        self.set_kernel_memory(mem)
        self.set_kernel_info(t, info)
        return U1, (U2, U3, U4), info[4]

    def set_kernel_info(self, t: float, info) -> None:
        """What a law call at ``t`` reports besides its memory: the surfaces (S_x, S_y, S_z,
        S_psi, psi_des); ``t`` is the time of the last update (``t_s``)."""
        self.t_s = t
        self.Sx, self.Sy, self.Sz, self.Spsi, _ = info

    # -- the contract -----------------------------------------------------------------------
    def update(self, t: float, state: State, reference: Reference) -> Wrench:
        """Direct mode: thrust U1 [N] and torques (U2, U3, U4) = (U_phi, U_theta, U_psi) [N m]."""
        U1, torque, _ = self._step(t, state, reference)
        return Wrench(U1, torque)

    # -- continuous time (studies.continuous): the same law, the adaptive states integrated outside --
    def evaluate(self, t: float, state: State, reference: Reference) -> Wrench:
        """The law at the current coefficients, without advancing them (``update`` minus its
        explicit-Euler step: the law ``continuous_law``); ``internal_derivative`` then gives
        the adaptation's rates."""
        U1, U2, U3, U4, mem, info, self._dx = self.continuous_law(self.kernel_constants(), self.kernel_memory(), t,
                                                                  state, reference)
        self.set_kernel_memory(mem)
        self.set_kernel_info(t, info)
        return Wrench(U1, (U2, U3, U4))

    def internal_derivative(self) -> tuple:
        """d/dt of ``internal_state()`` at the last ``evaluate`` (the law's; 0 once frozen)."""
        return self._dx

    def position_loop(self, t: float, state: State, reference: Reference) -> AttitudeTarget:
        """``rates`` interface, first half: the whole law runs here (see the module docstring);
        returns U1 and the thesis's attitude reference (27), level at psi_des."""
        U1, torque, psi_d = self._step(t, state, reference)
        self._last = (t, torque)
        return AttitudeTarget(U1, quaternion_from_euler(0.0 * psi_d, 0.0 * psi_d, psi_d))

    def attitude_loop(self, t: float, state: State, target: AttitudeTarget) -> Wrench:
        """``rates`` interface, second half: the torque of the law computed by ``position_loop``
        at this same ``t`` (the coupled law has no separate attitude part)."""
        if self._last is None or self._last[0] != t:
            raise RuntimeError(f"{self.name}: attitude_loop needs position_loop at the same t first "
                               "(the x-theta law couples position and attitude)")
        return Wrench(target.thrust_N, self._last[1])

    # -- what is logged and exported ------------------------------------------------------------
    def internals(self) -> dict:
        """Live coefficients and sliding surfaces, names <= 10 chars (NAMED_VALUE_FLOAT);
        floats for one vehicle, (N,) arrays for a batch."""
        out = {f"Cx{i + 1}": c for i, c in enumerate(self.Cx)}
        out.update({f"Cy{i + 1}": c for i, c in enumerate(self.Cy)})
        out.update(Sx=self.Sx, Sy=self.Sy, Sz=self.Sz, Spsi=self.Spsi)
        return out

    def coefficients(self, index: Optional[int] = None) -> dict:
        """The current coefficient sets as plain floats: {"Cx": 4, "Cy": 4, "Cz": 2, "Cpsi": 2}
        (of vehicle ``index`` for a batch controller)."""
        pick = _picker(index)
        return {"Cx": tuple(pick(c) for c in self.Cx), "Cy": tuple(pick(c) for c in self.Cy),
                "Cz": tuple(pick(c) for c in self.gains.Cz), "Cpsi": tuple(pick(c) for c in self.gains.Cpsi)}

    def loop_gains(self, index: Optional[int] = None) -> dict:
        """The reaching gains Kx, Ky, Kz, Kpsi as plain floats."""
        pick = _picker(index)
        return {k: pick(getattr(self.gains, k)) for k in ("Kx", "Ky", "Kz", "Kpsi")}

    def pd_gains(self, index: Optional[int] = None) -> dict:
        """The PD gains (A4) of the current coefficients (with the (A7) floor applied to C4)."""
        c = self.coefficients(index)
        return pd_gains_from_coefficients(self.params, c["Cx"], c["Cy"], c["Cz"], c["Cpsi"],
                                          C4_min=self._C4_MIN, **self.loop_gains(index))


def _picker(index: Optional[int]):
    """A float from a float or from an (N,) array (element ``index``; required if N > 1)."""
    def pick(v) -> float:
        a = np.asarray(v, dtype=float).reshape(-1)
        if index is None:
            if a.size != 1 and not np.all(a == a[0]):
                raise ValueError("a batch controller: give the vehicle index")
            return float(a[0])
        return float(a[0] if a.size == 1 else a[index])
    return pick


def pd_gains_from_coefficients(params: QuadrotorParams, Cx, Cy, Cz=(1.0, 1.0), Cpsi=(1.0, 1.0),
                               Kx: float = 1.0, Ky: float = 1.0, Kz: float = 1.0, Kpsi: float = 1.0,
                               C4_min: float = 0.0) -> dict:
    """Spec (A4): the PD gains of (30)–(33) that a coefficient set stands for.

    ``U3 = kp_x e_x + kd_x eV_x + kp_th e_th + kd_th e_q``, ``U2`` alike (y, phi, p),
    ``U1 = m g + kp_z e_z + kd_z eV_z``, ``U4 = kp_psi e_psi + kd_psi e_r``, errors
    ``desired − actual``. Units: kp_x, kp_y [N m/m]; kd_x, kd_y [N m s/m]; kp_th, kp_phi,
    kp_psi [N m/rad]; kd_* of angles [N m s/rad]; kp_z [N/m]; kd_z [N s/m]. ``C4_min``: the
    (A7) floor the controller applies to C4 and Cy4.
    """
    g, m = params.g_m_s2, params.mass_kg
    Ixx, Iyy, Izz = params.Ixx_kg_m2, params.Iyy_kg_m2, params.Izz_kg_m2

    def floor(c4):
        return math.copysign(max(abs(c4), C4_min), c4 if c4 != 0 else 1.0) if C4_min > 0 else c4

    x1, x2, x3, x4 = (float(v) for v in Cx)
    y1, y2, y3, y4 = (float(v) for v in Cy)
    x4, y4 = floor(x4), floor(y4)
    z1, z2 = (float(v) for v in Cz)
    p1, p2 = (float(v) for v in Cpsi)
    return {
        "kp_x": Iyy * Kx * x1 / x4, "kd_x": Iyy * (x1 + Kx * x2) / x4,
        "kp_theta": Iyy * (g * x2 + Kx * x3) / x4, "kd_theta": Iyy * (x3 + Kx * x4) / x4,
        "kp_y": Ixx * Ky * y1 / y4, "kd_y": Ixx * (y1 + Ky * y2) / y4,
        "kp_phi": Ixx * (-g * y2 + Ky * y3) / y4, "kd_phi": Ixx * (y3 + Ky * y4) / y4,
        "kp_z": m * Kz * z1 / z2, "kd_z": m * (z1 / z2 + Kz), "thrust_ff_N": m * g,
        "kp_psi": Izz * Kpsi * p1 / p2, "kd_psi": Izz * (p1 / p2 + Kpsi),
    }


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(a) for a in v) + "]"
    f = float(v)
    if math.isnan(f):
        return "nan"
    if math.isinf(f):
        return "inf" if f > 0 else "-inf"
    return repr(f)


def pd_gains_toml(controller: SlidingPDBase, index: Optional[int] = None) -> str:
    """The controller's current (typically frozen) coefficients as a PD gain set, TOML text.

    Tables: ``[pd]`` the (A4) gains of (30)–(33); ``[coefficients]`` Cx, Cy, Cz, Cpsi and K
    (enough to fly the same PD again as this controller with ``adaptation_freeze_s = 0``);
    ``[stability]`` the §8 verdict of each coefficient set.
    """
    from mavquad.control.stability import surface_stability

    c = controller.coefficients(index)
    K = controller.loop_gains(index)
    pd = controller.pd_gains(index)
    sx = surface_stability(c["Cx"], "x", K["Kx"], controller.params.g_m_s2)
    sy = surface_stability(c["Cy"], "y", K["Ky"], controller.params.g_m_s2)
    lines = [
        f"# PD gains equivalent to the {controller.name} coefficients at t = {controller.t_s:.6g} s",
        "# (spec §6.1 eqs (30)-(33) with (A4); errors are desired - actual, SI units, thesis frame).",
        f"# adaptation frozen: {'yes' if controller.frozen() else 'no (still adapting when exported)'}",
        "",
        "[pd]",
        f"source = {_toml_value(controller.name)}",
        f"t_s = {_toml_value(controller.t_s)}",
        f"adaptation_frozen = {_toml_value(controller.frozen())}",
    ]
    lines += [f"{k} = {_toml_value(v)}" for k, v in pd.items()]
    lines += ["", "[coefficients]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in c.items()]
    lines += [f"{k} = {_toml_value(v)}" for k, v in K.items()]
    lines += ["", "[stability]",
              f"hurwitz_x = {_toml_value(sx.hurwitz)}", f"margin_x_1_s = {_toml_value(sx.margin_1_s)}",
              f"hurwitz_y = {_toml_value(sy.hurwitz)}", f"margin_y_1_s = {_toml_value(sy.margin_1_s)}", ""]
    return "\n".join(lines)


def write_pd_gains_toml(controller: SlidingPDBase, path, index: Optional[int] = None) -> Path:
    """Write :func:`pd_gains_toml` to ``path``; returns the path."""
    path = Path(path)
    path.write_text(pd_gains_toml(controller, index), encoding="utf-8")
    return path


class AdaptivePDController(SlidingPDBase):
    """Design II (spec §6): (42), (43), (49), (54) with the adaptation (50)–(53), (55)–(58).

    ``dCx``, ``dCy``: the adaptation rates at the last sample (after (A5)/(A6)).
    """

    name = "adaptive_pd"
    #: The law of one sampled call (what the compiled kernels run), and of one sample.
    law = staticmethod(adaptive_pd_update)
    _law_step = staticmethod(adaptive_pd_step)
    #: The law of one continuous-time evaluation (``evaluate``; the compiled continuous loop).
    continuous_law = staticmethod(adaptive_pd_continuous)

    def __init__(self, params: QuadrotorParams, gains: AdaptivePDGains = AdaptivePDGains(),
                 thrust_max_N: Optional[float] = None, adaptation_freeze_s: Optional[float] = None) -> None:
        self._safe = gains.regularisation == "safe"
        self._C4_MIN = float(gains.C4_min) if self._safe else 0.0
        self._gx = _four("gamma_x", gains.gamma_x)
        self._gy = _four("gamma_y", gains.gamma_y)
        self._eps2 = _num(gains.eps_S) ** 2
        self._cmax = _num(gains.Cdot_max)
        super().__init__(params, gains, thrust_max_N, adaptation_freeze_s)

    def _reset_adaptation(self, zero) -> None:
        self.dCx = [zero] * 4
        self.dCy = [zero] * 4

    def internal_state(self) -> tuple:
        """The adaptive coefficients (Cx1..4, Cy1..4)."""
        return tuple(self.Cx) + tuple(self.Cy)

    def set_internal_state(self, x) -> None:
        self.Cx, self.Cy = list(x[0:4]), list(x[4:8])

    def kernel_constants(self) -> tuple:
        return (self._base_constants(), self._freeze_time(), 1.0 if self._safe else 0.0,
                1.0 if self.gains.C4_projection else 0.0)

    def kernel_memory(self) -> tuple:
        return (tuple(self.Cx) + tuple(self.Cy) + tuple(self.dCx) + tuple(self.dCy) + (self._t_prev,)
                + self._base_per_vehicle() + tuple(self._gx) + tuple(self._gy) + (self._eps2, self._cmax))

    def set_kernel_memory(self, mem) -> None:
        self.Cx, self.Cy, self.dCx, self.dCy = list(mem[0:4]), list(mem[4:8]), list(mem[8:12]), list(mem[12:16])
        self._t_prev = mem[16]

    def internals(self) -> dict:
        out = super().internals()
        out.update({f"dCx{i + 1}": d for i, d in enumerate(self.dCx)})
        out.update({f"dCy{i + 1}": d for i, d in enumerate(self.dCy)})
        return out
