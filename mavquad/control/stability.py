"""Closed-form stability of a fixed coefficient set of Designs II/III (spec §8, [DERIVED]).

With the coefficients held fixed, the law (49) on the linearised x–θ subsystem (44)/(A2)
gives the closed-loop characteristic polynomial (A9)

    x–θ:  (s + Kx) (Cx4 s^3 + Cx3 s^2 + g Cx2 s + g Cx1)
    y–φ:  (s + Ky) (Cy4 s^3 + Cy3 s^2 − g Cy2 s − g Cy1)

``(s + K)`` is the reaching of S; the cubic is the motion on S = 0. Routh–Hurwitz for
``a3 s^3 + a2 s^2 + a1 s + a0`` (normalised to a3 > 0): ``a2, a1, a0 > 0`` and
``a2 a1 > a3 a0``, i.e. for x all ``Cx_i > 0`` and ``Cx2 Cx3 > Cx1 Cx4``; for y (Cy3, Cy4 > 0)
``Cy1, Cy2 < 0`` and ``|Cy2| Cy3 > |Cy1| Cy4``. ``C4 = 0`` makes (49) singular: not stable.

The margin is the decay rate of the slowest closed-loop pole, ``−max Re(s)`` [1/s], with the
cubic's roots in closed form (Cardano, one Newton polish); it is > 0 exactly when Hurwitz
(up to rounding on the boundary, where ``routh_gap = a2 a1 − a3 a0`` is 0).

Every function takes floats or numpy arrays of shape (N,) per coefficient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

G_M_S2 = 9.81


def sliding_cubic(C, axis: str = "x", g: float = G_M_S2) -> tuple:
    """(a3, a2, a1, a0) of the sliding-surface cubic (A9) of ``C = (C1, C2, C3, C4)``."""
    c1, c2, c3, c4 = C
    if axis == "x":
        return c4, c3, g * c2, g * c1
    if axis == "y":
        return c4, c3, -g * c2, -g * c1
    raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")


def cubic_roots(a3, a2, a1, a0) -> np.ndarray:
    """The three roots of ``a3 s^3 + a2 s^2 + a1 s + a0`` (a3 != 0), closed form.

    Cardano in complex arithmetic with the cancellation-free choice of the square-root sign,
    then one Newton step per root. Returns a complex array of shape (3,) or (3, N).
    """
    a3, a2, a1, a0 = (np.asarray(v, dtype=complex) for v in (a3, a2, a1, a0))
    a, b, c = a2 / a3, a1 / a3, a0 / a3  # monic s^3 + a s^2 + b s + c
    d0 = a * a - 3.0 * b
    d1 = 2.0 * a ** 3 - 9.0 * a * b + 27.0 * c
    sq = np.sqrt(d1 * d1 - 4.0 * d0 ** 3)
    big = np.where(np.abs(d1 + sq) >= np.abs(d1 - sq), d1 + sq, d1 - sq)
    cc = (big / 2.0) ** (1.0 / 3.0)
    xi = complex(-0.5, 3 ** 0.5 / 2.0)
    roots = []
    for k in range(3):
        ck = cc * xi ** k
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(np.abs(ck) > 0, -(a + ck + d0 / np.where(ck == 0, 1.0, ck)) / 3.0, -a / 3.0)
        # Newton polish; skipped where the derivative vanishes (multiple root).
        f = ((r + a) * r + b) * r + c
        fp = (3.0 * r + 2.0 * a) * r + b
        ok = np.abs(fp) > 1e-12 * (1.0 + np.abs(a) + np.abs(b))
        r = np.where(ok, r - f / np.where(ok, fp, 1.0), r)
        roots.append(r)
    return np.array(roots)


def routh_hurwitz(a3, a2, a1, a0):
    """(hurwitz, routh_gap) of a cubic: all coefficients one sign and a2 a1 > a3 a0.

    The gap is ``(a2 a1 − a3 a0)`` of the cubic normalised to a3 > 0 (0 on the boundary).
    """
    a3, a2, a1, a0 = (np.asarray(v, dtype=float) for v in (a3, a2, a1, a0))
    sgn = np.where(a3 < 0, -1.0, 1.0)
    a3, a2, a1, a0 = sgn * a3, sgn * a2, sgn * a1, sgn * a0
    with np.errstate(over="ignore", invalid="ignore"):
        gap = a2 * a1 - a3 * a0
    ok = (a3 > 0) & (a2 > 0) & (a1 > 0) & (a0 > 0) & (gap > 0)
    return ok, gap


@dataclass(frozen=True)
class SurfaceStability:
    """Stability of one axis' closed loop with fixed coefficients (spec §8).

    ``poles``: the four closed-loop poles, ``-K`` first, then the cubic's roots (complex,
    shape (4,) or (4, N)). ``margin_1_s = -max Re(poles)``: > 0 iff stable.
    """

    axis: str
    cubic: tuple  # (a3, a2, a1, a0)
    hurwitz: object  # bool, or (N,) bool
    routh_gap: object
    poles: np.ndarray
    margin_1_s: object

    def __bool__(self) -> bool:
        return bool(np.all(self.hurwitz))


def surface_stability(C, axis: str = "x", K=1.0, g: float = G_M_S2) -> SurfaceStability:
    """Hurwitz check and margin of the coefficient set ``C = (C1..C4)`` on ``axis`` (spec §8).

    Floats give floats and bools; (N,) arrays give (N,) arrays.
    """
    a3, a2, a1, a0 = sliding_cubic(tuple(np.asarray(c, dtype=float) for c in C), axis, g)
    K = np.asarray(K, dtype=float)
    ok, gap = routh_hurwitz(a3, a2, a1, a0)
    ok = ok & (K > 0)
    safe_a3 = np.where(a3 == 0, np.nan, a3)  # C4 = 0: the law (49) is undefined
    with np.errstate(invalid="ignore", divide="ignore"):
        roots = cubic_roots(safe_a3, a2, a1, a0)
    poles = np.concatenate([np.broadcast_to(-K + 0j, roots.shape[1:])[None], roots])
    margin = -np.max(poles.real, axis=0)
    margin = np.where(a3 == 0, -np.inf, margin)
    scalar = np.ndim(ok) == 0
    if scalar:
        return SurfaceStability(axis, tuple(float(v) for v in (a3, a2, a1, a0)), bool(ok), float(gap), poles,
                                float(margin))
    return SurfaceStability(axis, (a3, a2, a1, a0), ok, gap, poles, margin)


def coefficients_stable(Cx, Cy, Kx=1.0, Ky=1.0, g: float = G_M_S2):
    """Both horizontal channels Hurwitz, and the smaller of the two margins [1/s]."""
    sx = surface_stability(Cx, "x", Kx, g)
    sy = surface_stability(Cy, "y", Ky, g)
    return sx.hurwitz & sy.hurwitz, np.minimum(sx.margin_1_s, sy.margin_1_s)
