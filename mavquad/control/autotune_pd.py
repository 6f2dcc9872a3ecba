"""Design III: PD auto-tuner with second-order coefficient adaptation (spec §7, eqs (59)–(94)).

Unchanged from Design II (:mod:`mavquad.control.adaptive_pd`): the surfaces (66)–(69), the z
and yaw laws (70)–(75) (with the C-8 parenthesisation), the control laws (81) = (49) and
(90) = (54) with the linear-model error derivatives (A2)/(A3), the heading frame, and the
interfaces ``("direct", "rates")`` for the same reason (the coupled x–θ law is one torque;
no honest position/attitude split, see that module's docstring).

Only the adaptation differs: each coefficient is a damped second-order filter of ``e_i S``,

    (86)–(89)  d2Cx_i/dt2 = −(1/gx_i) [ e_i S_x + eta_i  dCx_i/dt ],   e = (e_x, eV_x, e_th, e_q)
    (91)–(94)  d2Cy_i/dt2 = −(1/gy_i) [ e_i S_y + beta_i dCy_i/dt ],   e = (e_y, eV_y, e_phi, e_p)

with the corrections C-11 (eta4, beta4 multiply dC4/dt) and C-12 (e_phi in (93)). With
``eta = beta = 0`` it is the undamped law (82)–(85). There is no 1/S; the (A7) floor
``C4_min`` guards the 1/C4 of (81)/(90). States per axis: C_i and dC_i/dt (initially 0,
[ADD]); explicit Euler between calls, ``dC(t) = dC(t_prev) + dt d2C(t_prev)``,
``C(t) = C(t_prev) + dt dC(t_prev)`` (stable for ``dt < 2 gamma/eta``: 0.2 s by default).
``adaptation_freeze_s``: from then on dC/dt = d2C/dt2 = 0 and C is kept (A-23).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from mavquad._jit import jitable
from mavquad.control.adaptive_pd import SlidingPDBase, SlidingPDGains, _finite, _four, sliding_pd_outputs
from mavquad.control.types import Reference, State
from mavquad.vehicle import QuadrotorParams


# -- the law, on plain numbers (floats, or (N,) arrays): the one source of Design III ---------
@jitable
def autotune_pd_step(k, mem, t, state: State, ref: Reference, advance):
    """Design III, one sample: ``(U1, U2, U3, U4, mem, (S_x, S_y, S_z, S_psi, psi_des))``.

    Advances C and dC/dt to ``t`` by explicit Euler (``advance``; up to the freeze time),
    evaluates the laws (81) = (49), (90) = (54), (70)–(75), then (86)–(89), (91)–(94) at
    this sample (all rates 0 once frozen). ``k`` = (the constants of
    :func:`mavquad.control.adaptive_pd.sliding_pd_outputs`, freeze time [s] (inf: never));
    ``mem`` = (Cx 4, Cy 4, dCx 4, dCy 4, ddCx 4, ddCy 4, t_prev, then the per-vehicle
    parameters: ``pv`` of sliding_pd_outputs, 1/gx 4, 1/gy 4, eta 4, beta 4).
    """
    kb, freeze = k
    Cx, Cy, dCx, dCy, ddCx, ddCy = mem[0:4], mem[4:8], mem[8:12], mem[12:16], mem[16:20], mem[20:24]
    t_prev = mem[24]
    pv, igx, igy, eta, beta = mem[25:33], mem[33:37], mem[37:41], mem[41:45], mem[45:49]
    t_adapt_end = t if t < freeze else freeze
    if advance and t_adapt_end > t_prev:
        dt = t_adapt_end - t_prev
        Cx = (Cx[0] + dt * dCx[0], Cx[1] + dt * dCx[1], Cx[2] + dt * dCx[2], Cx[3] + dt * dCx[3])
        Cy = (Cy[0] + dt * dCy[0], Cy[1] + dt * dCy[1], Cy[2] + dt * dCy[2], Cy[3] + dt * dCy[3])
        dCx = (dCx[0] + dt * ddCx[0], dCx[1] + dt * ddCx[1], dCx[2] + dt * ddCx[2], dCx[3] + dt * ddCx[3])
        dCy = (dCy[0] + dt * ddCy[0], dCy[1] + dt * ddCy[1], dCy[2] + dt * ddCy[2], dCy[3] + dt * ddCy[3])
        t_prev = t_adapt_end
    U1, U2, U3, U4, psi_d, surf, ex, dex, ey, dey = sliding_pd_outputs(kb, pv, Cx, Cy, state, ref)
    if t >= freeze:
        zero = 0.0 * Cx[0]
        dCx = dCy = ddCx = ddCy = (zero, zero, zero, zero)
    else:
        Sx, Sy = surf[0], surf[1]
        # (86)-(89) with C-11; (91)-(94) with C-11, C-12
        ddCx = (-igx[0] * (ex[0] * Sx + eta[0] * dCx[0]), -igx[1] * (ex[1] * Sx + eta[1] * dCx[1]),
                -igx[2] * (ex[2] * Sx + eta[2] * dCx[2]), -igx[3] * (ex[3] * Sx + eta[3] * dCx[3]))
        ddCy = (-igy[0] * (ey[0] * Sy + beta[0] * dCy[0]), -igy[1] * (ey[1] * Sy + beta[1] * dCy[1]),
                -igy[2] * (ey[2] * Sy + beta[2] * dCy[2]), -igy[3] * (ey[3] * Sy + beta[3] * dCy[3]))
    return U1, U2, U3, U4, Cx + Cy + dCx + dCy + ddCx + ddCy + (t_prev,) + mem[25:], surf + (psi_d,)


@jitable
def autotune_pd_update(k, mem, t, state: State, ref: Reference):
    """Design III, direct mode, one sampled call (:func:`autotune_pd_step` advancing)."""
    return autotune_pd_step(k, mem, t, state, ref, True)


@jitable
def autotune_pd_continuous(k, mem, t, state: State, ref: Reference):
    """Design III in continuous time, one evaluation (studies/continuous.py: at every RK4
    stage): :func:`autotune_pd_step` without advancing, and ``dx`` = d/dt of the adaptive
    states ``mem[0:16]`` = (C, dC/dt): (dC/dt, (86)–(89), (91)–(94)) (0 once frozen)."""
    U1, U2, U3, U4, mem, info = autotune_pd_step(k, mem, t, state, ref, False)
    return U1, U2, U3, U4, mem, info, mem[8:24]


@dataclass(frozen=True)
class AutotunePDGains(SlidingPDGains):
    """Design III settings (spec §10.5): ``gamma_x``, ``gamma_y`` (the gx_i, gy_i of (78)) and
    the damping ``eta`` (x, (86)–(89)) and ``beta`` (y, (91)–(94)); each one value for all four
    coefficients (the thesis) or four. ``C4_min``: the (A7) floor in (81)/(90) (0 = off)."""

    gamma_x: object = 0.01
    gamma_y: object = 0.01
    eta: object = 0.1
    beta: object = 0.1
    C4_min: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        for k in ("gamma_x", "gamma_y"):
            for i, v in enumerate(_four(k, getattr(self, k))):
                _finite(f"{k}[{i}]", v, positive=True)
        for k in ("eta", "beta"):
            for i, v in enumerate(_four(k, getattr(self, k))):
                _finite(f"{k}[{i}]", v, nonneg=True)
        _finite("C4_min", self.C4_min, nonneg=True)


class AutotunePDController(SlidingPDBase):
    """Design III (spec §7). ``dCx``, ``dCy``: the coefficient rates (adaptive states);
    ``ddCx``, ``ddCy``: their derivatives (86)–(89), (91)–(94) at the last sample."""

    name = "autotune_pd"
    #: The law of one sampled call (what the compiled kernels run), and of one sample.
    law = staticmethod(autotune_pd_update)
    _law_step = staticmethod(autotune_pd_step)
    #: The law of one continuous-time evaluation (``evaluate``; the compiled continuous loop).
    continuous_law = staticmethod(autotune_pd_continuous)

    def __init__(self, params: QuadrotorParams, gains: AutotunePDGains = AutotunePDGains(),
                 thrust_max_N: Optional[float] = None, adaptation_freeze_s: Optional[float] = None) -> None:
        self._C4_MIN = float(gains.C4_min)
        self._inv_gx = tuple(1.0 / np.asarray(v, dtype=float) if isinstance(v, np.ndarray) else 1.0 / v
                             for v in _four("gamma_x", gains.gamma_x))
        self._inv_gy = tuple(1.0 / np.asarray(v, dtype=float) if isinstance(v, np.ndarray) else 1.0 / v
                             for v in _four("gamma_y", gains.gamma_y))
        self._eta = _four("eta", gains.eta)
        self._beta = _four("beta", gains.beta)
        super().__init__(params, gains, thrust_max_N, adaptation_freeze_s)

    def _reset_adaptation(self, zero) -> None:
        self.dCx = [zero] * 4
        self.dCy = [zero] * 4
        self.ddCx = [zero] * 4
        self.ddCy = [zero] * 4

    def kernel_constants(self) -> tuple:
        return (self._base_constants(), self._freeze_time())

    def kernel_memory(self) -> tuple:
        return (tuple(self.Cx) + tuple(self.Cy) + tuple(self.dCx) + tuple(self.dCy) + tuple(self.ddCx)
                + tuple(self.ddCy) + (self._t_prev,) + self._base_per_vehicle() + tuple(self._inv_gx)
                + tuple(self._inv_gy) + tuple(self._eta) + tuple(self._beta))

    def set_kernel_memory(self, mem) -> None:
        self.Cx, self.Cy, self.dCx, self.dCy = list(mem[0:4]), list(mem[4:8]), list(mem[8:12]), list(mem[12:16])
        self.ddCx, self.ddCy = list(mem[16:20]), list(mem[20:24])
        self._t_prev = mem[24]

    def internal_state(self) -> tuple:
        """The adaptive states: (Cx1..4, Cy1..4, dCx1..4, dCy1..4)."""
        return tuple(self.Cx) + tuple(self.Cy) + tuple(self.dCx) + tuple(self.dCy)

    def set_internal_state(self, x) -> None:
        self.Cx, self.Cy, self.dCx, self.dCy = list(x[0:4]), list(x[4:8]), list(x[8:12]), list(x[12:16])

    def internals(self) -> dict:
        out = super().internals()
        out.update({f"dCx{i + 1}": d for i, d in enumerate(self.dCx)})
        out.update({f"dCy{i + 1}": d for i, d in enumerate(self.dCy)})
        return out
