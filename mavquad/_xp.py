"""Scalar / array backend: one source of numerics for one vehicle or a batch.

The physics and the controllers are written once, with arithmetic operators and the
few functions below. Called with Python floats they run on the ``math`` module (no
numpy per-call overhead on 12-element states); called with ``numpy`` arrays of shape
``(N,)`` they run vectorised over N vehicles. ``+ - * /`` and ``sqrt`` are correctly
rounded in both, so a vehicle's trajectory is bit-identical in either form wherever
only those are used (the physics). The transcendental functions of the array backend are
libm's, element by element (``_libm``), not numpy's own loops: on a CPU with AVX-512 numpy
computes sin, cos, tan, arcsin and arctan2 with its SIMD kernels, which differ from libm
in the last ulp, and a near-divergent vehicle (the basin studies' random coefficient sets)
amplifies one ulp to metres within seconds — the batch reference would then depend on the
machine it runs on, and no longer equal the single-vehicle and compiled paths (numba calls
libm). Element-wise libm costs ~0.1 µs per value: the reference path is for checking.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np


def _fclip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


def _fwhere(cond: bool, a: float, b: float) -> float:
    return a if cond else b


def _fwrap_pi(a: float) -> float:
    # Same formula (and so the same [-pi, pi) convention) as the array path.
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _fsign(a: float) -> float:
    """sign(a) as a float, ``(a > 0) - (a < 0)`` (0 at 0 and for NaN)."""
    return (a > 0.0) - (a < 0.0) + 0.0


def _awrap_pi(a: np.ndarray) -> np.ndarray:
    return np.remainder(a + math.pi, 2.0 * math.pi) - math.pi


FLOAT = SimpleNamespace(
    sqrt=math.sqrt,
    sin=math.sin,
    cos=math.cos,
    tan=math.tan,
    asin=math.asin,
    atan2=math.atan2,
    fabs=abs,
    clip=_fclip,
    where=_fwhere,
    minimum=min,
    maximum=max,
    wrap_pi=_fwrap_pi,
    isfinite=math.isfinite,
    sign=_fsign,
)

def _libm(fn, nargs: int):
    """``fn`` (a ``math`` function) over arrays, element by element, as float64."""
    ufunc = np.frompyfunc(fn, nargs, 1)

    def apply(*args):
        r = ufunc(*args)
        return r.astype(float) if isinstance(r, np.ndarray) else np.float64(r)  # as numpy's own would

    apply.__name__ = f"libm_{fn.__name__}"
    return apply


def _nan_safe(fn):
    """``math`` raises on a domain error (asin(2)) where numpy gives NaN: give NaN, as numpy did."""
    def f(*a):
        try:
            return fn(*a)
        except (ValueError, OverflowError):
            return math.nan

    f.__name__ = fn.__name__
    return f


ARRAY = SimpleNamespace(
    sqrt=np.sqrt,
    sin=_libm(_nan_safe(math.sin), 1),
    cos=_libm(_nan_safe(math.cos), 1),
    tan=_libm(_nan_safe(math.tan), 1),
    asin=_libm(_nan_safe(math.asin), 1),
    atan2=_libm(_nan_safe(math.atan2), 2),
    fabs=np.abs,
    clip=np.clip,
    where=np.where,
    minimum=np.minimum,
    maximum=np.maximum,
    wrap_pi=_awrap_pi,
    isfinite=np.isfinite,
    sign=np.sign,
)


def is_array(x) -> bool:
    """Whether ``x`` is a numpy array (a batch value); always False in compiled code."""
    return isinstance(x, np.ndarray)


def array_divide(a, b):
    """``a / b`` on arrays, a division by zero giving ±inf / NaN without a warning."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return a / b


def backend(x) -> SimpleNamespace:
    """The namespace that fits ``x``: ``ARRAY`` for numpy arrays, ``FLOAT`` otherwise."""
    return ARRAY if isinstance(x, np.ndarray) else FLOAT
