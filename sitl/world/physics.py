"""Rigid-body quadrotor of spec §2: eqs (1), (2), (6) with motors, limits, ground, disturbances.

One implementation for one vehicle or a batch. A state is a tuple of ``STATE_SIZE`` scalars
in the order of ``STATE_FIELDS``; each scalar is a Python float (one vehicle: no numpy
overhead on a 17-element state) or a numpy array of shape ``(N,)`` (N vehicles). The same
source code runs both, so a vehicle's trajectory is bit-identical in either form.

Frames (DESIGN.md): world ENU (z up), body FLU; the attitude is the unit quaternion
``(qw, qx, qy, qz)`` rotating body vectors into the world (``R_BW`` of spec §2.2). Using the
quaternion as the integrated attitude chart makes the dynamics identical to eqs (1), (2), (6)
(ZYX Euler rates, eq 6, are a different chart of the same kinematics; a test integrates the
literal Euler-angle equations with ``solve_ivp`` and matches) while needing no trigonometry
on the hot path and having no singularity at 90° pitch.

Inputs are held constant over a step (zero-order hold, as a digital controller and an ESC
apply them): the four motor force commands, a world-frame force (wind at the centre of mass),
a body-frame force along +z_B (forces on the rotor axes, wind case I) and a body torque.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mavquad import _jit
from mavquad.vehicle import QuadrotorParams, mixer_wrench

STATE_FIELDS = (
    "x", "y", "z",  # position, world ENU [m]
    "vx", "vy", "vz",  # velocity, world ENU [m/s]
    "qw", "qx", "qy", "qz",  # attitude quaternion, body FLU -> world ENU
    "p", "q", "r",  # body rates about x_B, y_B, z_B [rad/s]
    "f1", "f2", "f3", "f4",  # actual motor forces [N]
)
STATE_SIZE = len(STATE_FIELDS)
IDX = {name: i for i, name in enumerate(STATE_FIELDS)}


class External(NamedTuple):
    """Disturbance inputs for one step (floats, or arrays of shape (N,)); SI units."""

    fx_world_N: float = 0.0
    fy_world_N: float = 0.0
    fz_world_N: float = 0.0
    fz_body_N: float = 0.0  # along +z_B, rotates with the vehicle
    tx_body_Nm: float = 0.0
    ty_body_Nm: float = 0.0
    tz_body_Nm: float = 0.0


NO_EXTERNAL = External()


def hover_state(params: QuadrotorParams, x: float = 0.0, y: float = 0.0, z: float = 0.0,
                yaw_rad: float = 0.0) -> tuple:
    """A vehicle hovering at rest (spec §2.9 initial condition), motors at hover force."""
    f = params.hover_force_per_motor_N
    return (x, y, z, 0.0, 0.0, 0.0, math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2),
            0.0, 0.0, 0.0, f, f, f, f)


def rest_state(params: QuadrotorParams, x: float = 0.0, y: float = 0.0, yaw_rad: float = 0.0) -> tuple:
    """A vehicle standing on the ground, motors stopped."""
    s = hover_state(params, x, y, 0.0, yaw_rad)
    return s[:13] + (0.0, 0.0, 0.0, 0.0)


def batch(states) -> tuple:
    """Stack single-vehicle states into one batch state (a tuple of arrays of shape (N,))."""
    arr = np.asarray(states, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != STATE_SIZE:
        raise ValueError(f"expected N states of {STATE_SIZE} values, got shape {arr.shape}")
    return tuple(np.ascontiguousarray(arr[:, i]) for i in range(STATE_SIZE))


def unbatch(state, i: int) -> tuple:
    """Vehicle ``i`` of a batch state, as a single-vehicle tuple of floats."""
    return tuple(float(s[i]) for s in state)


@dataclass(frozen=True)
class Physics:
    """Fixed-step RK4 integrator of the quadrotor (spec §2.9: dt = 1 ms).

    ``saturate``: clip motor force commands to ``[0, F_max]`` (rotor speed within
    ``[0, w_max]``). ``False`` gives the thesis's ideal actuators (forces may be negative,
    spec A-3); it requires ``params.motor_time_constant_s == 0``. ``ground``: a ground
    plane at z = 0 (the thesis has none, spec A-14).

    Two entry points, one kernel: ``step`` (a pure function on state tuples, for one vehicle
    or a batch) and ``step_inplace`` (arrays of shape (17, N), what the runners use: no
    conversion, about a microsecond per vehicle-step compiled).
    """

    params: QuadrotorParams
    dt_s: float = 1e-3
    saturate: bool = True
    ground: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.dt_s, (int, float)) and math.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be positive, got {self.dt_s!r}")
        tau = self.params.motor_time_constant_s
        if tau > 0 and not self.saturate:
            raise ValueError("a motor lag needs saturated (physical, non-negative) motors")
        p = self.params
        h = float(self.dt_s)
        # Rotor-speed lag solved exactly over a step (w -> w_c with time constant tau):
        # decay factors to the RK4 stage times t + h/2 and t + h.
        e_half, e_full = (math.exp(-0.5 * h / tau), math.exp(-h / tau)) if tau > 0 else (0.0, 0.0)
        consts = np.array([
            1.0 / p.mass_kg, p.arm_length_m, p.km_N_m_s2 / p.kf_N_s2,
            # Gyroscopic coefficients of (2), divided by the inertia.
            (p.Iyy_kg_m2 - p.Izz_kg_m2) / p.Ixx_kg_m2, (p.Izz_kg_m2 - p.Ixx_kg_m2) / p.Iyy_kg_m2,
            (p.Ixx_kg_m2 - p.Iyy_kg_m2) / p.Izz_kg_m2,
            1.0 / p.Ixx_kg_m2, 1.0 / p.Iyy_kg_m2, 1.0 / p.Izz_kg_m2, p.g_m_s2,
            h, 0.5 * h, 0.25 * h, h / 6.0, h / 12.0, h * h / 6.0,
            p.motor_force_max_N, 1.0 if self.saturate else 0.0, 1.0 if self.ground else 0.0,
            1.0 if tau > 0 else 0.0, e_half, e_full, p.kf_N_s2,
        ])
        consts.setflags(write=False)
        object.__setattr__(self, "_consts", consts)

    def step_inplace(self, state: np.ndarray, motor_cmd_N: np.ndarray, ext: np.ndarray) -> None:
        """Advance every vehicle of ``state`` (float64, shape (17, N)) by one step, in place.

        ``motor_cmd_N``: (4, N) commanded motor forces, held over the step; ``ext``: (7, N)
        disturbance inputs in the order of ``External``. All C-contiguous float64.
        """
        _step_many(self._consts, state, motor_cmd_N, ext)

    def step_one(self, state: np.ndarray, f1: float, f2: float, f3: float, f4: float,
                 ext: np.ndarray) -> None:
        """``step_inplace`` for one vehicle (``state`` (17, 1), ``ext`` (7, 1)), commands as floats."""
        _step_one(self._consts, state, f1, f2, f3, f4, ext)

    def step_one_n(self, state: np.ndarray, f1: float, f2: float, f3: float, f4: float,
                   ext: np.ndarray, n: int) -> None:
        """``n`` calls of ``step_one`` with the same command and disturbance, in one call."""
        _step_one_n(self._consts, state, f1, f2, f3, f4, ext, n)

    def step_one_series(self, state: np.ndarray, f1: float, f2: float, f3: float, f4: float,
                        ext_series: np.ndarray, k0: int, n: int) -> None:
        """``n`` calls of ``step_one`` with the same command, the disturbance of the k-th taken
        from column ``k0 + k`` of ``ext_series`` (7, K), C-contiguous float64."""
        _step_one_series(self._consts, state, f1, f2, f3, f4, ext_series, k0, n)

    def step(self, state: tuple, motor_cmd_N, ext=NO_EXTERNAL) -> tuple:
        """Advance ``state`` by one step of ``dt_s``; pure (returns a new state tuple).

        ``state`` is a tuple of 17 floats (one vehicle) or of 17 arrays of shape (N,);
        ``motor_cmd_N`` = (F1, F2, F3, F4) commanded [N]; ``ext`` an ``External``.
        """
        single = not any(isinstance(v, np.ndarray) for v in (state[0], *motor_cmd_N, *ext))
        n = 1 if single else max(np.size(v) for v in (*state, *motor_cmd_N, *ext))

        def arr(values):
            return np.ascontiguousarray(
                np.vstack([np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)) for v in values]))

        s, cmd, e = arr(state), arr(motor_cmd_N), arr(ext)
        if s.shape[0] != STATE_SIZE or cmd.shape[0] != 4 or e.shape[0] != len(External._fields):
            raise ValueError("state, motor command or external input of the wrong size")
        _step_many(self._consts, s, cmd, e)
        if single:
            return tuple(s[:, 0].tolist())
        return tuple(s[i].copy() for i in range(STATE_SIZE))


def _vehicle_step(c, s, cmd, ext, i):
    """One vehicle (column ``i``) one step: motor limits and lag, RK4, ground; in place."""
    _vehicle_step_ex(c, s, cmd, i, (ext[0, i], ext[1, i], ext[2, i], ext[3, i], ext[4, i], ext[5, i], ext[6, i]))


def _vehicle_step_ex(c, s, cmd, i, ex):
    """``_vehicle_step`` with the disturbance given as a 7-tuple (the order of ``External``)."""
    lo, fmax, saturate, ground, lag = 0.0, c[16], c[17], c[18], c[19]
    c1, c2, c3, c4 = cmd[0, i], cmd[1, i], cmd[2, i], cmd[3, i]
    if saturate > 0.0:
        c1 = min(max(c1, lo), fmax)
        c2 = min(max(c2, lo), fmax)
        c3 = min(max(c3, lo), fmax)
        c4 = min(max(c4, lo), fmax)
    l, cyaw = c[1], c[2]
    if lag > 0.0:
        # Rotor speed w(t) = w_c + (w_0 - w_c) e^(-t/tau), forces F = kf w^2, sampled at the
        # RK4 stage times t, t + h/2, t + h: the motor's exact response to a held command.
        kf, e_half, e_full = c[22], c[20], c[21]
        wc1, wc2, wc3, wc4 = math.sqrt(c1 / kf), math.sqrt(c2 / kf), math.sqrt(c3 / kf), math.sqrt(c4 / kf)
        d1 = math.sqrt(s[13, i] / kf) - wc1
        d2 = math.sqrt(s[14, i] / kf) - wc2
        d3 = math.sqrt(s[15, i] / kf) - wc3
        d4 = math.sqrt(s[16, i] / kf) - wc4
        w0 = _mixer_wrench(l, cyaw, s[13, i], s[14, i], s[15, i], s[16, i])
        wm = _mixer_wrench(l, cyaw, _lag_force(kf, wc1, d1, e_half), _lag_force(kf, wc2, d2, e_half),
                           _lag_force(kf, wc3, d3, e_half), _lag_force(kf, wc4, d4, e_half))
        f1, f2 = _lag_force(kf, wc1, d1, e_full), _lag_force(kf, wc2, d2, e_full)
        f3, f4 = _lag_force(kf, wc3, d3, e_full), _lag_force(kf, wc4, d4, e_full)
        w1 = _mixer_wrench(l, cyaw, f1, f2, f3, f4)
    else:
        # Ideal motors: the actual forces are the commands, constant over the step.
        f1, f2, f3, f4 = c1, c2, c3, c4
        w0 = _mixer_wrench(l, cyaw, f1, f2, f3, f4)
        wm = w0
        w1 = w0
    st = (s[0, i], s[1, i], s[2, i], s[3, i], s[4, i], s[5, i], s[6, i], s[7, i], s[8, i], s[9, i],
          s[10, i], s[11, i], s[12, i])
    r = _rk4(c, st, w0, wm, w1, ex)
    for k in range(13):
        s[k, i] = r[k]
    s[13, i], s[14, i], s[15, i], s[16, i] = f1, f2, f3, f4
    if ground > 0.0 and s[2, i] <= 0.0:
        # Ground plane at z = 0, inelastic. While the vertical force (the thrust's vertical
        # part plus any world-frame vertical force) does not exceed the weight, friction and
        # the normal force hold the vehicle: velocity and body rates are zeroed.
        s[2, i] = 0.0
        qx, qy = s[7, i], s[8, i]
        lift = ((1.0 - 2.0 * (qx * qx + qy * qy)) * (w1[0] + ex[3]) + ex[2]) * c[0] - c[9]
        if lift <= 0.0:
            for k in (3, 4, 5, 10, 11, 12):
                s[k, i] = 0.0
        elif s[5, i] < 0.0:
            s[5, i] = 0.0


def _lag_force(kf, w_c, w0_minus_wc, decay):
    """Motor force kf w^2 at rotor speed w = w_c + (w_0 - w_c) * decay."""
    w = w_c + w0_minus_wc * decay
    return kf * w * w


def _step_many_py(c, s, cmd, ext):
    for i in range(s.shape[1]):
        _vehicle_step(c, s, cmd, ext, i)


def _step_one_py(c, s, f1, f2, f3, f4, ext):
    """One vehicle, commands as plain floats: the cheapest call from Python's hot loop."""
    cmd = np.empty((4, 1))
    cmd[0, 0], cmd[1, 0], cmd[2, 0], cmd[3, 0] = f1, f2, f3, f4
    _vehicle_step(c, s, cmd, ext, 0)


def _step_one_n_py(c, s, f1, f2, f3, f4, ext, n):
    """``n`` steps of one vehicle with the command held (a controller slower than the physics)."""
    cmd = np.empty((4, 1))
    cmd[0, 0], cmd[1, 0], cmd[2, 0], cmd[3, 0] = f1, f2, f3, f4
    for _ in range(n):
        _vehicle_step(c, s, cmd, ext, 0)


def _step_one_series_py(c, s, f1, f2, f3, f4, ext_series, k0, n):
    """``n`` steps of one vehicle with the command held and the disturbance of step k taken
    from column ``k0 + k`` of ``ext_series`` (7, K): a time-varying wind tabulated ahead."""
    cmd = np.empty((4, 1))
    cmd[0, 0], cmd[1, 0], cmd[2, 0], cmd[3, 0] = f1, f2, f3, f4
    for k in range(k0, k0 + n):
        _vehicle_step_ex(c, s, cmd, 0, (ext_series[0, k], ext_series[1, k], ext_series[2, k], ext_series[3, k],
                                        ext_series[4, k], ext_series[5, k], ext_series[6, k]))


def _rk4(c, state, w0, wm, w1, ext):
    """Classical RK4 (spec §2.9) of eqs (1), (2) and the quaternion kinematics.

    ``w0``, ``wm``, ``w1`` are (T, U_phi, U_theta, U_psi) from eqs (3)–(5) at the stage
    times t, t + h/2 and t + h. Written out stage by stage: this is the hot path of
    every simulation: compiled by numba (``_rk4_one``, ``_rk4_many``) it costs about a
    microsecond per vehicle-step; the same source runs as plain Python without numba.
    """
    inv_m, a_p, a_q, a_r, inv_ixx, inv_iyy, inv_izz, g = c[0], c[3], c[4], c[5], c[6], c[7], c[8], c[9]
    h, h2, h4, h6, h12, hh6 = c[10], c[11], c[12], c[13], c[14], c[15]
    x, y, z, vx, vy, vz, qw, qx, qy, qz, p, q, r = state
    ex, ey, ez, eb, tx, ty, tz = ext
    # World-frame disturbance and gravity, eq (1): constant over the step.
    bx = ex * inv_m
    by = ey * inv_m
    bz = ez * inv_m - g

    # Per stage time: t2m = 2 T/m (for R_BW e3 T/m), and (U + disturbance torque) / I.
    t2m = 2.0 * (w0[0] + eb) * inv_m
    ux, uy, uz = (w0[1] + tx) * inv_ixx, (w0[2] + ty) * inv_iyy, (w0[3] + tz) * inv_izz
    t2m_m = 2.0 * (wm[0] + eb) * inv_m
    ux_m, uy_m, uz_m = (wm[1] + tx) * inv_ixx, (wm[2] + ty) * inv_iyy, (wm[3] + tz) * inv_izz
    t2m_1 = 2.0 * (w1[0] + eb) * inv_m
    ux_1, uy_1, uz_1 = (w1[1] + tx) * inv_ixx, (w1[2] + ty) * inv_iyy, (w1[3] + tz) * inv_izz

    # Stage 1 (t).
    dp1 = ux + a_p * q * r  # (2)
    dq1 = uy + a_q * r * p
    dr1 = uz + a_r * p * q
    ax1 = (qx * qz + qw * qy) * t2m  # (1): R_BW [0 0 T/m]^T
    ay1 = (qy * qz - qw * qx) * t2m
    az1 = 0.5 * t2m - (qx * qx + qy * qy) * t2m
    w1_ = -(qx * p + qy * q + qz * r)  # 2 qdot = q (x) (0, p, q, r)
    x1 = qw * p + qy * r - qz * q
    y1 = qw * q - qx * r + qz * p
    z1 = qw * r + qx * q - qy * p

    # Stage 2 (t + h/2).
    t2m, ux, uy, uz = t2m_m, ux_m, uy_m, uz_m
    sw = qw + h4 * w1_
    sx = qx + h4 * x1
    sy = qy + h4 * y1
    sz = qz + h4 * z1
    sp = p + h2 * dp1
    sq = q + h2 * dq1
    sr = r + h2 * dr1
    dp2 = ux + a_p * sq * sr
    dq2 = uy + a_q * sr * sp
    dr2 = uz + a_r * sp * sq
    ax2 = (sx * sz + sw * sy) * t2m
    ay2 = (sy * sz - sw * sx) * t2m
    az2 = 0.5 * t2m - (sx * sx + sy * sy) * t2m
    w2 = -(sx * sp + sy * sq + sz * sr)
    x2 = sw * sp + sy * sr - sz * sq
    y2 = sw * sq - sx * sr + sz * sp
    z2 = sw * sr + sx * sq - sy * sp

    # Stage 3 (t + h/2).
    sw = qw + h4 * w2
    sx = qx + h4 * x2
    sy = qy + h4 * y2
    sz = qz + h4 * z2
    sp = p + h2 * dp2
    sq = q + h2 * dq2
    sr = r + h2 * dr2
    dp3 = ux + a_p * sq * sr
    dq3 = uy + a_q * sr * sp
    dr3 = uz + a_r * sp * sq
    ax3 = (sx * sz + sw * sy) * t2m
    ay3 = (sy * sz - sw * sx) * t2m
    az3 = 0.5 * t2m - (sx * sx + sy * sy) * t2m
    w3 = -(sx * sp + sy * sq + sz * sr)
    x3 = sw * sp + sy * sr - sz * sq
    y3 = sw * sq - sx * sr + sz * sp
    z3 = sw * sr + sx * sq - sy * sp

    # Stage 4 (t + h).
    t2m, ux, uy, uz = t2m_1, ux_1, uy_1, uz_1
    sw = qw + h2 * w3
    sx = qx + h2 * x3
    sy = qy + h2 * y3
    sz = qz + h2 * z3
    sp = p + h * dp3
    sq = q + h * dq3
    sr = r + h * dr3
    dp4 = ux + a_p * sq * sr
    dq4 = uy + a_q * sr * sp
    dr4 = uz + a_r * sp * sq
    ax4 = (sx * sz + sw * sy) * t2m
    ay4 = (sy * sz - sw * sx) * t2m
    az4 = 0.5 * t2m - (sx * sx + sy * sy) * t2m
    w4 = -(sx * sp + sy * sq + sz * sr)
    x4 = sw * sp + sy * sr - sz * sq
    y4 = sw * sq - sx * sr + sz * sp
    z4 = sw * sr + sx * sq - sy * sp

    # Translation is a double integrator driven by the stage accelerations, so RK4's
    # position update is exactly p + h v + h^2/6 (a1 + a2 + a3).
    nx = x + h * vx + hh6 * (ax1 + ax2 + ax3 + 3.0 * bx)
    ny = y + h * vy + hh6 * (ay1 + ay2 + ay3 + 3.0 * by)
    nz = z + h * vz + hh6 * (az1 + az2 + az3 + 3.0 * bz)
    nvx = vx + h6 * (ax1 + 2.0 * (ax2 + ax3) + ax4) + h * bx
    nvy = vy + h6 * (ay1 + 2.0 * (ay2 + ay3) + ay4) + h * by
    nvz = vz + h6 * (az1 + 2.0 * (az2 + az3) + az4) + h * bz
    nqw = qw + h12 * (w1_ + 2.0 * (w2 + w3) + w4)
    nqx = qx + h12 * (x1 + 2.0 * (x2 + x3) + x4)
    nqy = qy + h12 * (y1 + 2.0 * (y2 + y3) + y4)
    nqz = qz + h12 * (z1 + 2.0 * (z2 + z3) + z4)
    # RK4 keeps |q| = 1 only to O(h^5); project back onto the unit sphere.
    n = 1.0 / math.sqrt(nqw * nqw + nqx * nqx + nqy * nqy + nqz * nqz)
    return (nx, ny, nz, nvx, nvy, nvz, nqw * n, nqx * n, nqy * n, nqz * n,
            p + h6 * (dp1 + 2.0 * (dp2 + dp3) + dp4),
            q + h6 * (dq1 + 2.0 * (dq2 + dq3) + dq4),
            r + h6 * (dr1 + 2.0 * (dr2 + dr3) + dr4))


# The hot path is compiled when numba is there (a declared dependency) and the user has not
# asked for plain Python (MAVQUAD_NO_JIT=1: for debugging, profiling and coverage). Both run
# the source above; IEEE arithmetic without fast-math makes every vehicle's result the same
# to the bit whether it flies alone or in a batch.
_mixer_wrench = mixer_wrench

if not _jit.ENABLED:
    _step_many = _step_many_py
    _step_one = _step_one_py
    _step_one_n = _step_one_n_py
    _step_one_series = _step_one_series_py
else:
    import numba

    _rk4 = numba.njit(cache=True)(_rk4)
    _mixer_wrench = numba.njit(cache=True)(mixer_wrench)
    _lag_force = numba.njit(cache=True)(_lag_force)
    _vehicle_step_ex = numba.njit(cache=True)(_vehicle_step_ex)
    _vehicle_step = numba.njit(cache=True)(_vehicle_step)
    _step_many = numba.njit(cache=True)(_step_many_py)
    _step_one = numba.njit(cache=True)(_step_one_py)
    _step_one_n = numba.njit(cache=True)(_step_one_n_py)
    _step_one_series = numba.njit(cache=True)(_step_one_series_py)
