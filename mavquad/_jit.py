"""Compiled controller laws: numba on the very source the readable classes run.

The controllers are written once, with arithmetic and the functions of a backend namespace
``xp = backend(x)`` (:mod:`mavquad._xp`): ``math`` on floats, numpy on (N,) arrays. Inside
numba-compiled code ``backend`` resolves to :data:`JIT`, a module of the same functions on
floats (the ``FLOAT`` namespace's own helpers, compiled), so a law function marked
:func:`jitable` runs unchanged three ways: plain Python on floats (the reference), numpy on
arrays (the batch reference), and compiled on floats (the kernels of studies/compiled.py).
There is no second copy of any law.

``MAVQUAD_NO_JIT=1`` (as for the physics) switches numba off: :data:`ENABLED` is False,
:func:`jitable` is the identity and the kernels run as plain Python. This module is the one
place that decides, for the controllers here and for the built-in SITL's kernels
(sitl/world/physics.py, sitl/px4/*): they ask :data:`ENABLED` when they are imported.
:func:`prefer_python_for_one_flight` is the default of a process that flies one vehicle once.
"""

from __future__ import annotations

import math
import os
import sys
import types

from mavquad import _xp

#: MAVQUAD_NO_JIT as the user set it: None when unset (then the process's command decides).
_ASKED = os.environ.get("MAVQUAD_NO_JIT") or None
#: Whether the kernels are compiled (MAVQUAD_NO_JIT unset or 0, unless
#: :func:`prefer_python_for_one_flight` ran first).
ENABLED = _ASKED in (None, "0")

#: The modules that compile kernels at import (they read ENABLED then).
_COMPILING_MODULES = ("sitl.world.physics", "sitl.px4.inner_loop", "sitl.px4.control_allocator",
                      "sitl.px4.control_math", "sitl.px4.land_detector", "sitl.px4.mc_att_control",
                      "sitl.px4.mc_rate_control", "studies.compiled")


def prefer_python_for_one_flight() -> bool:
    """Run the kernels as plain Python in this process unless MAVQUAD_NO_JIT says otherwise.

    For a process whose command is one flight of one vehicle (``mavquad fly`` on the built-in
    SITL): numba and llvmlite cost ~120 MB of RSS (a 60 s main-job flight peaks at 213 MB with
    them, 91 MB without, figures apart) and ~1 s to import and load the cached kernels, while
    the Python kernels cost ~40 % more CPU on a 60 s flight and about the same on a 15 s one
    (docs/results/benchmarks_bridge.md). The results are the same to the bit (IEEE arithmetic, no
    fast-math, the same libm). Studies, tuning, the arena and a long-running ``mavquad sitl``
    keep numba. Returns whether the kernels will run as Python; only effective before a
    kernel module is imported (an explicit MAVQUAD_NO_JIT always wins).
    """
    global ENABLED
    if _ASKED is None and not _ACTIVE and not any(m in sys.modules for m in _COMPILING_MODULES):
        ENABLED = False
    return not ENABLED

#: Laws marked :func:`jitable` before numba was brought in (``activate``): registered then.
_PENDING: list = []
_ACTIVE = False
#: The float backend inside compiled code (the names of ``_xp.FLOAT``), once activated.
JIT = None


def jitable(fn):
    """``fn`` unchanged for Python, and callable from compiled code once :func:`activate` has run
    (what compiles kernels calls it first: studies/compiled.py at import). numba is not imported
    for this: a bridge flying a real vehicle (``mavquad fly --connect``) never compiles a law and
    does without numba's ~60 MB.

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
    if ENABLED:
        if _ACTIVE:
            _register(fn)
        else:
            _PENDING.append(fn)
    return fn


def _register(fn) -> None:
    from numba.extending import register_jitable

    register_jitable(forceinline=True)(fn)


def njit(fn):
    """``fn`` compiled (cached on disk: numba ``cache=True``); ``fn`` itself without numba."""
    if not ENABLED:
        return fn
    activate()
    import numba

    return numba.njit(cache=True)(fn)


def activate() -> None:
    """Bring numba in and make every :func:`jitable` law callable from compiled code (idempotent;
    a no-op with MAVQUAD_NO_JIT=1)."""
    global _ACTIVE, JIT
    if not ENABLED or _ACTIVE:
        return
    import numba
    from numba.extending import overload

    jit = types.ModuleType("mavquad._jit.JIT")
    jit.sqrt, jit.sin, jit.cos, jit.tan = math.sqrt, math.sin, math.cos, math.tan
    jit.asin, jit.atan2, jit.fabs, jit.isfinite = math.asin, math.atan2, abs, math.isfinite
    jit.minimum, jit.maximum = min, max
    jit.clip = numba.njit(cache=True)(_xp._fclip)
    jit.where = numba.njit(cache=True)(_xp._fwhere)
    jit.wrap_pi = numba.njit(cache=True)(_xp._fwrap_pi)
    jit.sign = numba.njit(cache=True)(_xp._fsign)
    JIT = jit

    @overload(_xp.backend, inline="always")
    def _backend_compiled(x):
        return lambda x: jit

    @overload(_xp.is_array, inline="always")
    def _is_array_compiled(x):
        return lambda x: False  # compiled code runs on floats only

    @overload(_xp.array_divide)
    def _array_divide_compiled(a, b):
        return lambda a, b: a / b  # never reached: the laws call it for arrays only

    # The frame conversions the laws call (mavquad.frames, written on the same backend).
    from mavquad import frames as _frames
    from mavquad import vehicle as _vehicle

    _ACTIVE = True
    for _name in ("euler_from_quaternion", "euler_rates_from_body_rates", "body_rates_from_euler_rates",
                  "quaternion_from_euler"):
        _register(getattr(_frames, _name))
    _register(_vehicle.mixer_wrench)
    _register(_vehicle.motor_forces)
    pending, _PENDING[:] = list(_PENDING), []
    for fn in pending:
        _register(fn)
