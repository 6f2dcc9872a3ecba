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

# MIL-F-8785C's low-altitude scale lengths and intensities: one source, mavquad/atmosphere.py
from mavquad.atmosphere import TURBULENCE_W20_M_S, dryden_low_altitude  # noqa: F401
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


# ---------------------------------------------------------------------------------------------
# Steady wind + Dryden turbulence (MIL-F-8785C §3.7.2, MIL-HDBK-1797 Appendix A: the low-altitude
# model), as RotorPy's DrydenWind: forming filters driven by seeded white noise.
# ---------------------------------------------------------------------------------------------

AIR_DENSITY_KG_M3 = 1.225  # ISA sea level
#: The gusts are generated on this grid and interpolated linearly (the fastest Dryden pole at
#: 3 m and 1 m/s is V / L_w = 0.33 rad/s: a 100 Hz grid resolves it a thousand times over).
GUST_STEP_S = 0.01
_GUST_BLOCK = 4096


def dryden_longitudinal(sigma_m_s: float, scale_m: float, airspeed_m_s: float, dt_s: float, n: int, rng,
                        x0=None) -> tuple:
    """The longitudinal forming filter H_u(s) = sigma sqrt(2 L / (pi V)) / (1 + (L / V) s)
    (MIL-F-8785C Table III) discretised exactly: the first-order Gauss-Markov process
    x[k+1] = phi x[k] + sigma sqrt(1 - phi^2) n[k], phi = exp(-V dt / L), whose autocorrelation
    is sigma^2 exp(-V |tau| / L) (the Dryden u spectrum), started stationary. Returns the ``n``
    samples and the state after them."""
    phi = math.exp(-airspeed_m_s * dt_s / scale_m)
    x = np.empty(n)
    x_prev = rng.standard_normal() * sigma_m_s if x0 is None else float(x0)
    from scipy.signal import lfilter

    drive = rng.standard_normal(n) * (sigma_m_s * math.sqrt(1.0 - phi * phi))
    # x[k] = phi x[k-1] + drive[k], x[-1] = the state before
    x[:], _ = lfilter([1.0], [1.0, -phi], drive, zi=[phi * x_prev])
    return x, x[-1]


def dryden_transverse(sigma_m_s: float, scale_m: float, airspeed_m_s: float, dt_s: float, n: int, rng,
                      x0=None) -> tuple:
    """The lateral / vertical forming filter H(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) (L / V) s)
    / (1 + (L / V) s)^2 (MIL-F-8785C Table III) discretised exactly.

    With a = L / V and p = 1 / a, H is proportional to sqrt(3) a / (s + p) + (1 - sqrt(3)) / (s + p)^2:
    the states x1' = -p x1 + n, x2' = x1 - p x2 (n unit white noise), y = sqrt(3) a x1 + (1 - sqrt(3)) x2.
    Over a step d: x[k+1] = e^{-p d} [[1, 0], [d, 1]] x[k] + w[k], w ~ N(0, Q),
    Q = int_0^d e^{-2 p t} [[1, t], [t, t^2]] dt (Van Loan); stationary covariance the same
    integral to infinity, [[1/(2p), 1/(4p^2)], [1/(4p^2), 1/(4p^3)]], for which var(y) = 1/p^3: the
    output is scaled by sigma p^(3/2) to variance sigma^2. Its autocorrelation is
    sigma^2 exp(-|tau| / a) (1 - |tau| / (2 a)), the Dryden transverse one. Returns the samples
    and the state after them."""
    from scipy.signal import lfilter

    a = scale_m / airspeed_m_s
    p = 1.0 / a
    d = dt_s
    e = math.exp(-p * d)
    e2 = e * e
    c = 2.0 * p
    i0 = (1.0 - e2) / c
    i1 = (1.0 - e2 * (1.0 + c * d)) / (c * c)
    i2 = (2.0 - e2 * (c * c * d * d + 2.0 * c * d + 2.0)) / (c ** 3)
    q = np.linalg.cholesky(np.array([[i0, i1], [i1, i2]]))
    if x0 is None:
        # stationary: P = [[1/(2p), 1/(4p^2)], [1/(4p^2), 1/(4p^3)]]
        pinf = np.array([[1.0 / (2 * p), 1.0 / (4 * p * p)], [1.0 / (4 * p * p), 1.0 / (4 * p ** 3)]])
        x0 = np.linalg.cholesky(pinf) @ rng.standard_normal(2)
    w = rng.standard_normal((n, 2)) @ q.T
    # x1[k] = e x1[k-1] + w1[k]; x2[k] = e x2[k-1] + d e x1[k-1] + w2[k]
    x1, _ = lfilter([1.0], [1.0, -e], w[:, 0], zi=[e * x0[0]])
    x1_prev = np.concatenate([[x0[0]], x1[:-1]])
    x2, _ = lfilter([1.0], [1.0, -e], d * e * x1_prev + w[:, 1], zi=[e * x0[1]])
    y = (math.sqrt(3.0) * a * x1 + (1.0 - math.sqrt(3.0)) * x2) * (sigma_m_s * p ** 1.5)
    return y, np.array([x1[-1], x2[-1]])


class SteadyTurbulentWind(Wind):
    """A steady wind plus Dryden turbulence, as a force on the vehicle (world ENU).

    The air velocity is W(t) = W_mean + gust(t): the mean ``speed_m_s`` blowing FROM the compass
    direction ``from_deg`` (0 north, 90 east: the meteorological convention of ArduPilot's
    SIM_WIND_DIR), so W_mean = -speed (sin(from), cos(from), 0) in (east, north, up); the gust's
    u component along the mean wind, v across it (horizontal, to the left of downwind), w up, each
    the Dryden forming filter's output (``dryden_longitudinal``, ``dryden_transverse``) with the
    low-altitude scale lengths and intensities of ``dryden_low_altitude(height_m, w20_m_s)``,
    the frozen field carried past the hovering vehicle at the mean wind speed (Taylor's
    hypothesis: time = distance / V). ``seed`` fixes the white noise (numpy PCG64): the same seed,
    the same gusts, sample for sample.

    The force is the drag of the air on the body, F = 1/2 rho CdA |W| W (``drag_area_m2`` = Cd A),
    with W the air velocity alone: the thesis's vehicle has no drag of its own motion, and a force
    of time alone is what the simulators tabulate ahead (every model here depends on time only).
    The gusts are generated on a ``GUST_STEP_S`` grid in blocks as time advances, always from t = 0
    in order, and interpolated linearly: a pure function of (parameters, seed, t). Zero before
    ``start_s``; the model's clock starts there.
    """

    name = "dryden"

    def __init__(self, speed_m_s: float, from_deg: float = 0.0, w20_m_s: float = 0.0, height_m: float = 2.5,
                 drag_area_m2: float = 0.05, seed: int = 0, start_s: float = 0.0,
                 air_density_kg_m3: float = AIR_DENSITY_KG_M3) -> None:
        if not (math.isfinite(speed_m_s) and speed_m_s >= 0 and math.isfinite(w20_m_s) and w20_m_s >= 0):
            raise ValueError(f"wind speed and W20 must be finite and >= 0, got {speed_m_s!r}, {w20_m_s!r}")
        if w20_m_s > 0 and not speed_m_s > 0:
            raise ValueError("turbulence needs a mean wind to carry it past the vehicle (speed_m_s > 0)")
        self.speed_m_s, self.from_deg, self.w20_m_s = float(speed_m_s), float(from_deg), float(w20_m_s)
        self.height_m, self.drag_area_m2, self.seed = float(height_m), float(drag_area_m2), int(seed)
        self.start_s, self.air_density_kg_m3 = float(start_s), float(air_density_kg_m3)
        self.dryden = dryden_low_altitude(self.height_m, self.w20_m_s)
        f = math.radians(self.from_deg)
        self.downwind = (-math.sin(f), -math.cos(f))  # unit vector the air moves along (east, north)
        self.mean_m_s = (self.speed_m_s * self.downwind[0], self.speed_m_s * self.downwind[1], 0.0)
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._gust = np.zeros((0, 3))  # (u, v, w) on the grid from t = 0
        self._states = (None, None, None)

    def _extend(self, n_needed: int) -> None:
        while self._gust.shape[0] < n_needed:
            d, V = self.dryden, self.speed_m_s
            n = _GUST_BLOCK
            if self.w20_m_s == 0.0:
                block = np.zeros((n, 3))
            else:
                su, sv, sw = self._states
                u, su = dryden_longitudinal(d["sigma_u_m_s"], d["L_u_m"], V, GUST_STEP_S, n, self._rng, su)
                v, sv = dryden_transverse(d["sigma_v_m_s"], d["L_v_m"], V, GUST_STEP_S, n, self._rng, sv)
                w, sw = dryden_transverse(d["sigma_w_m_s"], d["L_w_m"], V, GUST_STEP_S, n, self._rng, sw)
                self._states = (su, sv, sw)
                block = np.column_stack([u, v, w])
            self._gust = np.concatenate([self._gust, block])

    def gust_m_s(self, t_s) -> np.ndarray:
        """(u, v, w) gust [m/s] at the model times ``t_s`` (array, from the model's start), (n, 3)."""
        t = np.maximum(np.asarray(t_s, dtype=float), 0.0)
        k = t / GUST_STEP_S
        self._extend(int(np.ceil(k.max())) + 2 if k.size else 0)
        i = np.floor(k).astype(int)
        f = (k - i)[:, None]
        return self._gust[i] * (1.0 - f) + self._gust[i + 1] * f

    def air_velocity_m_s(self, t_s) -> np.ndarray:
        """The air's velocity in world ENU [m/s] at the model times ``t_s``: mean + gust, (n, 3)."""
        g = self.gust_m_s(t_s)
        ex, ey = self.downwind
        # u along the downwind direction, v to its left (rotate +90 deg), w up
        return np.column_stack([self.mean_m_s[0] + g[:, 0] * ex - g[:, 1] * ey,
                                self.mean_m_s[1] + g[:, 0] * ey + g[:, 1] * ex, g[:, 2]])

    def external_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        out = np.zeros((7, t.size))
        on = t >= self.start_s
        if on.any():
            W = self.air_velocity_m_s(t[on] - self.start_s)
            k = 0.5 * self.air_density_kg_m3 * self.drag_area_m2 * np.linalg.norm(W, axis=1)
            out[0, on], out[1, on], out[2, on] = k * W[:, 0], k * W[:, 1], k * W[:, 2]
        return out

    def external(self, t_s: float, state) -> External:
        if t_s < self.start_s:
            return NO_EXTERNAL
        return External(*self.external_at(np.array([t_s]))[:, 0].tolist())


WIND_NAMES = ("none", "case1", "case2", "constant", "gust")
#: make_wind's names: WIND_NAMES (a mission's sitl.wind) and "dryden" (a mission's [wind] table).
MODEL_NAMES = WIND_NAMES + ("dryden",)


def _pop(kw: dict, *names, what: str):
    for n in names:
        if n in kw:
            return kw.pop(n)
    raise ValueError(f"wind {what!r} needs {names[0]}=...")


def make_wind(name: str, params: QuadrotorParams | None = None, **kw) -> Wind:
    """Wind model by name: "none", "case1" (profile=, start_s=), "case2" (start_s=),
    "constant" (force=(fx, fy, fz)), "gust" (force=, start_s= or start=, duration_s= or duration=),
    "dryden" (speed_m_s=, from_deg=, w20_m_s=, height_m=, drag_area_m2=, seed=, start_s=: SteadyTurbulentWind).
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
    elif key == "dryden":
        w = SteadyTurbulentWind(_pop(kw, "speed_m_s", what=key), kw.pop("from_deg", 0.0), kw.pop("w20_m_s", 0.0),
                                kw.pop("height_m", 2.5), kw.pop("drag_area_m2", 0.05), kw.pop("seed", 0),
                                kw.pop("start_s", 0.0))
    else:
        raise ValueError(f"unknown wind {name!r}; valid names: {', '.join(MODEL_NAMES)}")
    if kw:
        raise ValueError(f"wind {key!r} got unexpected parameters: {', '.join(sorted(kw))}")
    return w
