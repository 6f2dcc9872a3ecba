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
import os
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mavquad._xp import ARRAY, FLOAT
from mavquad.vehicle import QuadrotorParams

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
        consts = (
            1.0 / p.mass_kg, p.arm_length_m, p.km_N_m_s2 / p.kf_N_s2,
            # Gyroscopic coefficients of (2), divided by the inertia.
            (p.Iyy_kg_m2 - p.Izz_kg_m2) / p.Ixx_kg_m2, (p.Izz_kg_m2 - p.Ixx_kg_m2) / p.Iyy_kg_m2,
            (p.Ixx_kg_m2 - p.Iyy_kg_m2) / p.Izz_kg_m2,
            1.0 / p.Ixx_kg_m2, 1.0 / p.Iyy_kg_m2, 1.0 / p.Izz_kg_m2, p.g_m_s2,
            h, 0.5 * h, 0.25 * h, h / 6.0, h / 12.0, h * h / 6.0,
        )
        object.__setattr__(self, "_consts", consts)
        # Rotor-speed lag solved exactly over a step (w -> w_c with time constant tau):
        # decay factors to the RK4 stage times t + h/2 and t + h.
        lag = (math.exp(-0.5 * h / tau), math.exp(-h / tau)) if tau > 0 else None
        object.__setattr__(self, "_lag", lag)

    def step(self, state: tuple, motor_cmd_N, ext: External = NO_EXTERNAL) -> tuple:
        """Advance ``state`` by one step of ``dt_s``; pure (returns a new state tuple).

        ``motor_cmd_N``: commanded motor forces (F1, F2, F3, F4) [N], held over the step.
        """
        c = self._consts
        x = state[0]
        xp = ARRAY if isinstance(x, np.ndarray) or isinstance(motor_cmd_N[0], np.ndarray) else FLOAT
        c1, c2, c3, c4 = motor_cmd_N
        if self.saturate:
            fmax = self.params.motor_force_max_N
            clip = xp.clip
            c1, c2, c3, c4 = clip(c1, 0.0, fmax), clip(c2, 0.0, fmax), clip(c3, 0.0, fmax), clip(c4, 0.0, fmax)
        l, cyaw = c[1], c[2]
        lag = self._lag
        if lag is None:
            # Ideal motors: the actual forces are the commands, constant over the step.
            w0 = wm = w1 = (c1 + c2 + c3 + c4, (c4 - c2) * l, (c3 - c1) * l, cyaw * (c2 + c4 - c1 - c3))
            forces = (c1, c2, c3, c4)
        else:
            kf = self.params.kf_N_s2
            sqrt = xp.sqrt
            _, _, _, _, _, _, _, _, _, _, _, _, _, f1, f2, f3, f4 = state
            wc = (sqrt(c1 / kf), sqrt(c2 / kf), sqrt(c3 / kf), sqrt(c4 / kf))
            w_0 = (sqrt(f1 / kf), sqrt(f2 / kf), sqrt(f3 / kf), sqrt(f4 / kf))
            stage = []
            for e in (1.0, lag[0], lag[1]):
                fs = [kf * (a + (b - a) * e) * (a + (b - a) * e) for a, b in zip(wc, w_0)]
                stage.append((fs[0] + fs[1] + fs[2] + fs[3], (fs[3] - fs[1]) * l, (fs[2] - fs[0]) * l,
                              cyaw * (fs[1] + fs[3] - fs[0] - fs[2]), fs))
            w0, wm, w1 = (s[:4] for s in stage)
            forces = tuple(stage[2][4])
        if xp is FLOAT:
            new = _rk4_one(c, state[:13], w0, wm, w1, ext)
        else:
            new = _rk4_many(c, *_as_batch(state[:13], w0, wm, w1, ext))
        if self.ground:
            new = _ground_contact(xp, c, new, w1[0] + ext[3], ext[2])
        return new + forces


def _as_batch(state13, w0, wm, w1, ext):
    """Every batch input as a contiguous float64 array of shape (N,) (floats broadcast)."""
    n = max(np.size(v) for group in (state13, w0, ext) for v in group)

    def arr(group):
        return tuple(np.ascontiguousarray(np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)))
                     for v in group)

    w0a = arr(w0)
    return (arr(state13), w0a, w0a if wm is w0 else arr(wm), w0a if w1 is w0 else arr(w1), arr(ext))


def _rk4(c, state, w0, wm, w1, ext):
    """Classical RK4 (spec §2.9) of eqs (1), (2) and the quaternion kinematics.

    ``w0``, ``wm``, ``w1`` are (T, U_phi, U_theta, U_psi) from eqs (3)–(5) at the stage
    times t, t + h/2 and t + h. Written out stage by stage: this is the hot path of
    every simulation: compiled by numba (``_rk4_one``, ``_rk4_many``) it costs about a
    microsecond per vehicle-step; the same source runs as plain Python without numba.
    """
    inv_m, l, cyaw, a_p, a_q, a_r, inv_ixx, inv_iyy, inv_izz, g, h, h2, h4, h6, h12, hh6 = c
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


def _rk4_many_py(c, state, w0, wm, w1, ext):
    """``_rk4`` over a batch: vehicle i of every input array -> vehicle i of the output."""
    n = state[0].shape[0]
    out = np.empty((13, n))
    for i in range(n):
        si = (state[0][i], state[1][i], state[2][i], state[3][i], state[4][i], state[5][i], state[6][i],
              state[7][i], state[8][i], state[9][i], state[10][i], state[11][i], state[12][i])
        w0i = (w0[0][i], w0[1][i], w0[2][i], w0[3][i])
        wmi = (wm[0][i], wm[1][i], wm[2][i], wm[3][i])
        w1i = (w1[0][i], w1[1][i], w1[2][i], w1[3][i])
        ei = (ext[0][i], ext[1][i], ext[2][i], ext[3][i], ext[4][i], ext[5][i], ext[6][i])
        r = _rk4_one(c, si, w0i, wmi, w1i, ei)
        for k in range(13):
            out[k, i] = r[k]
    return (out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7], out[8], out[9], out[10],
            out[11], out[12])


# The hot path is compiled when numba is there (a declared dependency) and the user has not
# asked for plain Python (MAVQUAD_NO_JIT=1: for debugging, profiling and coverage). Both run
# the source above; IEEE arithmetic without fast-math makes them agree to the bit.
if os.environ.get("MAVQUAD_NO_JIT", "") not in ("", "0"):
    _rk4_one = _rk4
    _rk4_many = _rk4_many_py
else:
    import numba

    _rk4_one = numba.njit(cache=True)(_rk4)
    _rk4_many = numba.njit(cache=True)(_rk4_many_py)


def _ground_contact(xp, c, s, thrust_N, fz_world_N):
    """Ground plane at z = 0: no penetration; a vehicle on it that is not lifting off is held.

    The contact is inelastic. While the vertical force (the thrust's vertical part plus any
    world-frame vertical force) does not exceed the weight, friction and the normal force
    hold the vehicle: velocity and body rates are zeroed, so it stays put.
    """
    x, y, z, vx, vy, vz, qw, qx, qy, qz, p, q, r = s
    inv_m, g = c[0], c[9]
    if xp is FLOAT:
        if z > 0.0:
            return s
        lift = ((1.0 - 2.0 * (qx * qx + qy * qy)) * thrust_N + fz_world_N) * inv_m - g
        if lift <= 0.0:
            return (x, y, 0.0, 0.0, 0.0, 0.0, qw, qx, qy, qz, 0.0, 0.0, 0.0)
        return (x, y, 0.0, vx, vy, (vz if vz > 0.0 else 0.0), qw, qx, qy, qz, p, q, r)
    on = z <= 0.0
    if not on.any():
        return s
    lift = ((1.0 - 2.0 * (qx * qx + qy * qy)) * thrust_N + fz_world_N) * inv_m - g
    held = on & (lift <= 0.0)
    w = np.where
    return (x, y, w(on, 0.0, z), w(held, 0.0, vx), w(held, 0.0, vy),
            w(on, w(held, 0.0, np.maximum(vz, 0.0)), vz), qw, qx, qy, qz,
            w(held, 0.0, p), w(held, 0.0, q), w(held, 0.0, r))
