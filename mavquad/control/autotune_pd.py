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

from mavquad.control.adaptive_pd import SlidingPDBase, SlidingPDGains, _finite, _four
from mavquad.vehicle import QuadrotorParams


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

    def _advance(self, dt: float) -> None:
        self.Cx = [c + dt * d for c, d in zip(self.Cx, self.dCx)]
        self.Cy = [c + dt * d for c, d in zip(self.Cy, self.dCy)]
        self.dCx = [d + dt * dd for d, dd in zip(self.dCx, self.ddCx)]
        self.dCy = [d + dt * dd for d, dd in zip(self.dCy, self.ddCy)]

    def _freeze(self) -> None:
        self._reset_adaptation(0.0 * self.Cx[0])

    def internal_state(self) -> tuple:
        """The adaptive states: (Cx1..4, Cy1..4, dCx1..4, dCy1..4)."""
        return tuple(self.Cx) + tuple(self.Cy) + tuple(self.dCx) + tuple(self.dCy)

    def set_internal_state(self, x) -> None:
        self.Cx, self.Cy, self.dCx, self.dCy = list(x[0:4]), list(x[4:8]), list(x[8:12]), list(x[12:16])

    def internal_derivative(self) -> tuple:
        """d/dt of ``internal_state()``: (dC/dt, the states themselves; (86)–(89), (91)–(94)) at
        the last ``evaluate`` (all 0 once frozen)."""
        return tuple(self.dCx) + tuple(self.dCy) + tuple(self.ddCx) + tuple(self.ddCy)

    def _adapt(self, ex, dex, ey, dey) -> None:
        Sx, Sy = self.Sx, self.Sy
        # (86)-(89) with C-11; (91)-(94) with C-11, C-12
        self.ddCx = [-ig * (ei * Sx + eta * d) for ig, ei, eta, d in zip(self._inv_gx, ex, self._eta, self.dCx)]
        self.ddCy = [-ig * (ei * Sy + b * d) for ig, ei, b, d in zip(self._inv_gy, ey, self._beta, self.dCy)]

    def internals(self) -> dict:
        out = super().internals()
        out.update({f"dCx{i + 1}": d for i, d in enumerate(self.dCx)})
        out.update({f"dCy{i + 1}": d for i, d in enumerate(self.dCy)})
        return out
