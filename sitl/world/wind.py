"""Disturbances (spec wind cases) as ``External`` inputs for ``sitl.world.physics.Physics.step``.

Each model has ``external(t_s, state) -> External`` (called once per 1 ms physics step, so
plain ``math`` on floats) and ``force_world_N(t_s, state) -> (fx, fy, fz)`` for plots (body
forces rotated into the world with the state's attitude quaternion). ``t_s`` is a float;
``state`` may be a batch (numpy arrays): every model here depends on time only, so its
scalars broadcast against the batch.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from mavquad.frames import rotation_matrix_from_quaternion
from mavquad.vehicle import QuadrotorParams
from sitl.world.physics import IDX, NO_EXTERNAL, External

_QW = IDX["qw"]


class Wind:
    """Base: no disturbance. Subclasses override ``external``."""

    name = "none"

    def external(self, t_s: float, state) -> External:
        return NO_EXTERNAL

    def external_series(self, step0: int, dt_s: float, n: int) -> np.ndarray:
        """``external`` at the times ``(step0 + k) * dt_s``, k < n, as a (7, n) C-contiguous
        array (the physics' ``step_one_series`` input). Every model here depends on time
        only, which is what lets a simulator tabulate the wind ahead of the physics."""
        return self.external_at((step0 + np.arange(n)) * dt_s)

    def external_at(self, t_s: np.ndarray) -> np.ndarray:
        """``external`` at each of the times ``t_s`` (an array), as a (7, n) C-contiguous
        array (the compiled continuous loop tabulates its RK4 stage times with it)."""
        t_s = np.asarray(t_s, dtype=np.float64)
        out = np.empty((7, t_s.size))
        for k, t in enumerate(t_s.tolist()):
            out[:, k] = self.external(t, None)
        return out

    def force_world_N(self, t_s: float, state) -> tuple:
        """Total disturbance force in world ENU [N]: world part + R_BW (0, 0, fz_body)."""
        e = self.external(t_s, state)
        fb = e.fz_body_N
        if isinstance(fb, (int, float)) and fb == 0.0:
            return e.fx_world_N, e.fy_world_N, e.fz_world_N
        r = rotation_matrix_from_quaternion(*state[_QW:_QW + 4])
        return (e.fx_world_N + r[0][2] * fb, e.fy_world_N + r[1][2] * fb, e.fz_world_N + r[2][2] * fb)


class NoWind(Wind):
    """No disturbance (spec nominal runs)."""


class ConstantWind(Wind):
    """Constant world-frame force at the centre of mass [N]."""

    name = "constant"

    def __init__(self, fx: float, fy: float, fz: float = 0.0) -> None:
        self.force = (float(fx), float(fy), float(fz))
        self._ext = External(*self.force)

    def external(self, t_s: float, state) -> External:
        return self._ext


class StepGust(Wind):
    """World-frame force ``force`` [N] on ``start_s <= t < start_s + duration_s``, else 0."""

    name = "gust"

    def __init__(self, force=(0.0, 0.0, 0.0), start_s: float = 0.0, duration_s: float = 1.0) -> None:
        if len(force) != 3:
            raise ValueError(f"gust force must be (fx, fy, fz), got {force!r}")
        if not (math.isfinite(start_s) and math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"gust needs finite start_s and duration_s >= 0, got {start_s!r}, {duration_s!r}")
        self.force = tuple(float(f) for f in force)
        self.start_s, self.duration_s = float(start_s), float(duration_s)
        self._end_s = self.start_s + self.duration_s
        self._ext = External(*self.force)

    def external(self, t_s: float, state) -> External:
        return self._ext if self.start_s <= t_s < self._end_s else NO_EXTERNAL


def thesis_case2_force_N(t):
    """Eq (WII): world-frame wind force [N] at time t [s] (t = 0 at the wind's start).

    Works on floats (``math``) or numpy arrays of times.
    """
    sin, cos = (math.sin, math.cos) if isinstance(t, (int, float)) else (np.sin, np.cos)
    return (4.0 * sin(t / 5.0) * cos(t / 2.0) * sin(t / 9.0),
            sin(2.0 * t) + 1.6 * cos(t / 2.0) + sin(3.0 * cos(t / 3.0)),
            2.0 * sin(t / 2.0) * cos(t / 5.0))


class ThesisCaseII(Wind):
    """Wind case II of the thesis, eq (WII), at the CoM in the world frame.

    Applied from ``start_s`` with the profile's clock starting there (so it opens with the
    Wy(0) = 1.6 + sin 3 = 1.741 N step); zero before.
    """

    name = "case2"

    def __init__(self, start_s: float = 0.0) -> None:
        self.start_s = float(start_s)

    def external(self, t_s: float, state) -> External:
        if t_s < self.start_s:
            return NO_EXTERNAL
        return External(*thesis_case2_force_N(t_s - self.start_s))

    def external_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64)
        out = np.zeros((7, t.size))
        on = t >= self.start_s
        fx, fy, fz = thesis_case2_force_N(t - self.start_s)
        out[0], out[1], out[2] = np.where(on, fx, 0.0), np.where(on, fy, 0.0), np.where(on, fz, 0.0)
        return out


def _switching(t: float) -> tuple:
    return (0.75 if math.floor((t - 50.0) / 0.5) % 2 == 0 else 0.0), 0.0


# RECON (not from the thesis): a reconstruction of the case I profile. Rows are
# (end time [s], t -> (W1, W4) [N]) valid from the previous row's end; after the last, 0.
RECON_CASE_I_TABLE = (
    (10.0, lambda t: (0.0, 0.0)),
    (30.0, lambda t: (0.05 * (t - 10.0), 0.05 * (t - 10.0))),
    (40.0, lambda t: (0.5 + 0.5 * math.sin(math.pi * (t - 30.0)), 0.5 - 0.5 * math.sin(math.pi * (t - 30.0)))),
    (42.0, lambda t: (1.5, 1.5)),
    (50.0, lambda t: (0.0, 0.0)),
    (60.0, _switching),
)


def recon_case1_profile(t: float, table=RECON_CASE_I_TABLE) -> tuple:
    """RECON (not from the thesis): (W1, W4) [N] at time t from ``table``."""
    if t < 0.0:
        return 0.0, 0.0
    for end, fn in table:
        if t < end:
            return fn(t)
    return 0.0, 0.0


class ThesisCaseIReconstructed(Wind):
    """Wind case I, RECON (not from the thesis): forces W1, W4 >= 0 along +z_B at the tips of
    arm 1 (+x_B) and arm 4 (+y_B).

    Equivalent at the CoM: fz_body = W1 + W4, torque (l W4, -l W1, 0) with l the arm length
    (r x F for r = l e_x, l e_y and F = W e_z). ``profile``: t -> (W1, W4), default the
    RECON table ``RECON_CASE_I_TABLE``; ``start_s`` shifts its clock.
    """

    name = "case1"

    def __init__(self, params: QuadrotorParams,
                 profile: Callable[[float], tuple] | None = None, start_s: float = 0.0) -> None:
        self.arm_length_m = float(params.arm_length_m)
        self.profile = recon_case1_profile if profile is None else profile
        self.start_s = float(start_s)

    def external(self, t_s: float, state) -> External:
        w1, w4 = self.profile(t_s - self.start_s)
        if w1 == 0.0 and w4 == 0.0:
            return NO_EXTERNAL
        l = self.arm_length_m
        return External(0.0, 0.0, 0.0, w1 + w4, l * w4, -l * w1, 0.0)


WIND_NAMES = ("none", "case1", "case2", "constant", "gust")


def _pop(kw: dict, *names, what: str):
    for n in names:
        if n in kw:
            return kw.pop(n)
    raise ValueError(f"wind {what!r} needs {names[0]}=...")


def make_wind(name: str, params: QuadrotorParams | None = None, **kw) -> Wind:
    """Wind model by name: "none", "case1" (profile=, start_s=), "case2" (start_s=),
    "constant" (force=(fx, fy, fz)), "gust" (force=, start_s= or start=, duration_s= or duration=).
    """
    key = str(name).strip().lower()
    if key == "none":
        w = NoWind()
    elif key == "case1":
        w = ThesisCaseIReconstructed(params if params is not None else QuadrotorParams(),
                                     kw.pop("profile", None), kw.pop("start_s", 0.0))
    elif key == "case2":
        w = ThesisCaseII(kw.pop("start_s", 0.0))
    elif key == "constant":
        force = _pop(kw, "force", what=key)
        if len(force) != 3:
            raise ValueError(f"constant wind force must be (fx, fy, fz), got {force!r}")
        w = ConstantWind(*force)
    elif key == "gust":
        w = StepGust(_pop(kw, "force", what=key), _pop(kw, "start_s", "start", what=key),
                     _pop(kw, "duration_s", "duration", what=key))
    else:
        raise ValueError(f"unknown wind {name!r}; valid names: {', '.join(WIND_NAMES)}")
    if kw:
        raise ValueError(f"wind {key!r} got unexpected parameters: {', '.join(sorted(kw))}")
    return w
