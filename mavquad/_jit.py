"""Compiled controller laws: numba on the very source the readable classes run.

The controllers are written once, with arithmetic and the functions of a backend namespace
``xp = backend(x)`` (:mod:`mavquad._xp`): ``math`` on floats, numpy on (N,) arrays. Inside
numba-compiled code ``backend`` resolves to :data:`JIT`, a module of the same functions on
floats (the ``FLOAT`` namespace's own helpers, compiled), so a law function marked
:func:`jitable` runs unchanged three ways: plain Python on floats (the reference), numpy on
arrays (the batch reference), and compiled on floats (the kernels of studies/compiled.py).
There is no second copy of any law.

``MAVQUAD_NO_JIT=1`` (as for the physics) switches numba off: :data:`ENABLED` is False,
:func:`jitable` is the identity and the kernels run as plain Python.
"""

from __future__ import annotations

import math
import os
import types

from mavquad import _xp

#: Whether the kernels are compiled (numba there and MAVQUAD_NO_JIT unset or 0).
ENABLED = os.environ.get("MAVQUAD_NO_JIT", "") in ("", "0")

if ENABLED:
    import numba
    from numba.extending import overload, register_jitable

    def jitable(fn):
        """``fn`` unchanged for Python, and callable from compiled code.

        Compiled once per argument types (numba's type inference and lowering run once, shared
        by every kernel that calls it) and marked ``alwaysinline`` for LLVM (numba's
        ``forceinline``), so LLVM inlines it into each kernel when it links the kernel's
        module: the law's tuples are then not passed through a call, and the kernel optimises
        as one function. Numba's own IR inlining (``inline="always"``) gives the same speed
        but re-types every inlined body at every call site and in every kernel: first compiles
        were 20-85 s per controller with it, 4-11 s with this (docs/benchmarks.md); without
        any inlining LLVM keeps the large laws (HOSMC, SMC, Designs II, III) as calls and a
        batch runs ~1.5x slower. IEEE arithmetic either way (no fast-math): the same results.
        """
        return register_jitable(forceinline=True)(fn)

    def njit(fn):
        """``fn`` compiled (cached on disk: numba ``cache=True``)."""
        return numba.njit(cache=True)(fn)

    #: The float backend inside compiled code (the names of ``_xp.FLOAT``).
    JIT = types.ModuleType("mavquad._jit.JIT")
    JIT.sqrt, JIT.sin, JIT.cos, JIT.tan = math.sqrt, math.sin, math.cos, math.tan
    JIT.asin, JIT.atan2, JIT.fabs, JIT.isfinite = math.asin, math.atan2, abs, math.isfinite
    JIT.minimum, JIT.maximum = min, max
    JIT.clip = numba.njit(cache=True)(_xp._fclip)
    JIT.where = numba.njit(cache=True)(_xp._fwhere)
    JIT.wrap_pi = numba.njit(cache=True)(_xp._fwrap_pi)
    JIT.sign = numba.njit(cache=True)(_xp._fsign)

    @overload(_xp.backend, inline="always")
    def _backend_compiled(x):
        return lambda x: JIT

    @overload(_xp.is_array, inline="always")
    def _is_array_compiled(x):
        return lambda x: False  # compiled code runs on floats only

    @overload(_xp.array_divide)
    def _array_divide_compiled(a, b):
        return lambda a, b: a / b  # never reached: the laws call it for arrays only

    # The frame conversions the laws call (mavquad.frames, written on the same backend).
    from mavquad import frames as _frames

    for _name in ("euler_from_quaternion", "euler_rates_from_body_rates", "body_rates_from_euler_rates",
                  "quaternion_from_euler"):
        jitable(getattr(_frames, _name))
    from mavquad import vehicle as _vehicle

    jitable(_vehicle.mixer_wrench)
    jitable(_vehicle.motor_forces)
else:
    def jitable(fn):
        return fn

    def njit(fn):
        return fn
