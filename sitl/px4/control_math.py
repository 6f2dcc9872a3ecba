"""PX4's ControlMath (mc_pos_control/PositionControl/ControlMath.cpp) and the quaternion maths of
PX4's matrix library that :mod:`mavquad.frames` lacks (rotations within one frame; no frame
conversion): the helpers of :mod:`sitl.px4.mc_pos_control` and :mod:`sitl.px4.mc_att_control`.

Frames are PX4's: LOCAL_NED, body FRD, quaternions ``(w, x, y, z)`` rotating FRD into NED.
Pure scalar ``math`` on floats; :func:`_quat_from_two_vectors` is compiled by numba with the
attitude controller's kernel (``MAVQUAD_NO_JIT=1``: Python).
"""

from __future__ import annotations

import math
from mavquad import _jit

_isfinite = math.isfinite
_sqrt = math.sqrt


def _constrain(v: float, lo: float, hi: float) -> float:
    """math::constrain; NaN stays NaN."""
    return lo if v < lo else (hi if v > hi else v)


def _add_if_not_nan(setpoint: float, addition: float) -> float:
    """ControlMath::addIfNotNan: NaN setpoint takes the addition, a NaN addition adds nothing."""
    if _isfinite(setpoint):
        return setpoint + addition if _isfinite(addition) else setpoint
    return addition


# ---------------------------------------------------------------------------------------------
# Quaternion maths that frames.py lacks (rotations within one frame; no frame conversion)
# ---------------------------------------------------------------------------------------------


def _quat_from_two_vectors(sx, sy, sz, dx, dy, dz):
    """matrix::Quaternion(src, dst): the shortest rotation taking vector src to dst."""
    cx, cy, cz = sy * dz - sz * dy, sz * dx - sx * dz, sx * dy - sy * dx
    dot = sx * dx + sy * dy + sz * dz
    if cx * cx + cy * cy + cz * cz < 1e-10 and dot < 0.0:
        # 180 degrees: any axis orthogonal to src
        ax, ay, az = abs(sx), abs(sy), abs(sz)
        if ax < ay:
            cx, cy, cz = (0.0, sz, -sy) if ax < az else (sy, -sx, 0.0)
        else:
            cx, cy, cz = (-sz, 0.0, sx) if ay < az else (sy, -sx, 0.0)
        w = 0.0
    else:
        w = dot + _sqrt((sx * sx + sy * sy + sz * sz) * (dx * dx + dy * dy + dz * dz))
    n = _sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


def quaternion_from_dcm(r):
    """matrix::Quaternion(Dcm): unit quaternion of a rotation matrix given as 3 rows."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
    t = r00 + r11 + r22
    if t > 0.0:
        t = _sqrt(1.0 + t)
        w = 0.5 * t
        t = 0.5 / t
        return (w, (r21 - r12) * t, (r02 - r20) * t, (r10 - r01) * t)
    if r00 > r11 and r00 > r22:
        t = _sqrt(1.0 + r00 - r11 - r22)
        x = 0.5 * t
        t = 0.5 / t
        return ((r21 - r12) * t, x, (r10 + r01) * t, (r02 + r20) * t)
    if r11 > r22:
        t = _sqrt(1.0 - r00 + r11 - r22)
        y = 0.5 * t
        t = 0.5 / t
        return ((r02 - r20) * t, (r10 + r01) * t, y, (r21 + r12) * t)
    t = _sqrt(1.0 - r00 - r11 + r22)
    z = 0.5 * t
    t = 0.5 / t
    return ((r10 - r01) * t, (r02 + r20) * t, (r21 + r12) * t, z)


# ---------------------------------------------------------------------------------------------
# ControlMath
# ---------------------------------------------------------------------------------------------


def bodyz_to_attitude(body_z_ned, yaw_sp_rad: float):
    """ControlMath::bodyzToAttitude: the attitude whose body z axis (FRD, down) is ``body_z_ned``
    and whose heading is ``yaw_sp_rad``; returns q (w, x, y, z) rotating FRD into NED.

    ``body_z_ned`` need not be unit; a zero vector gives level. PX4 keeps the nose to the front
    when inverted and handles a horizontal body z.
    """
    zx, zy, zz = body_z_ned
    n2 = zx * zx + zy * zy + zz * zz
    if not n2 >= 1.1920929e-07:  # FLT_EPSILON; also catches NaN
        zx, zy, zz, n2 = 0.0, 0.0, 1.0, 1.0
    n = _sqrt(n2)
    zx, zy, zz = zx / n, zy / n, zz / n
    # desired yaw direction in the xy plane, rotated by pi/2
    ycx, ycy = -math.sin(yaw_sp_rad), math.cos(yaw_sp_rad)
    # body_x = y_C x body_z (y_C has no z component)
    xx, xy, xz = ycy * zz, -ycx * zz, ycx * zy - ycy * zx
    if zz < 0.0:  # keep the nose to the front while inverted
        xx, xy, xz = -xx, -xy, -xz
    if abs(zz) < 1e-6:  # thrust in the xy plane: yaw is not used
        xx, xy, xz = 0.0, 0.0, 1.0
    n = _sqrt(xx * xx + xy * xy + xz * xz)
    xx, xy, xz = xx / n, xy / n, xz / n
    # body_y = body_z x body_x
    yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
    return quaternion_from_dcm(((xx, yx, zx), (xy, yy, zy), (xz, yz, zz)))


def thrust_to_attitude(thr_sp_ned, yaw_sp_rad: float):
    """ControlMath::thrustToAttitude (default mode): ``(q_sp, collective thrust >= 0)``.

    The body z axis points along ``-thr_sp`` (thrust is along -z_FRD); the collective is
    ``|thr_sp|`` (PX4's ``thrust_body[2] = -|thr_sp|``).
    """
    tx, ty, tz = thr_sp_ned
    return bodyz_to_attitude((-tx, -ty, -tz), yaw_sp_rad), _sqrt(tx * tx + ty * ty + tz * tz)


def limit_tilt(body_unit, world_unit, max_angle_rad: float):
    """ControlMath::limitTilt: rotate the unit vector ``body_unit`` toward ``world_unit`` so that
    the angle between them is at most ``max_angle_rad``; returns the limited unit vector."""
    bx, by, bz = body_unit
    wx, wy, wz = world_unit
    dot = bx * wx + by * wy + bz * wz
    angle = math.acos(_constrain(dot, -1.0, 1.0))
    if angle <= max_angle_rad:
        return body_unit
    angle = max_angle_rad
    rx, ry, rz = bx - dot * wx, by - dot * wy, bz - dot * wz
    n2 = rx * rx + ry * ry + rz * rz
    if n2 < 1.1920929e-07:  # exactly parallel: any rejection direction
        rx, ry, rz, n2 = 1.0, 0.0, 0.0, 1.0
    n = _sqrt(n2)
    c, s = math.cos(angle), math.sin(angle) / n
    return (c * wx + s * rx, c * wy + s * ry, c * wz + s * rz)


def constrain_xy(v0x, v0y, v1x, v1y, max_norm):
    """ControlMath::constrainXY: ``v0 + v1`` limited to ``max_norm``, ``v0`` having priority."""
    sx, sy = v0x + v1x, v0y + v1y
    if _sqrt(sx * sx + sy * sy) <= max_norm:
        return sx, sy
    n0 = _sqrt(v0x * v0x + v0y * v0y)
    if n0 >= max_norm:
        return v0x / n0 * max_norm, v0y / n0 * max_norm
    dx, dy = v1x - v0x, v1y - v0y
    if _sqrt(dx * dx + dy * dy) < 0.001:
        return v0x / n0 * max_norm, v0y / n0 * max_norm
    n1 = _sqrt(v1x * v1x + v1y * v1y)
    if n0 < 0.001:
        return v1x / n1 * max_norm, v1y / n1 * max_norm
    ux, uy = v1x / n1, v1y / n1
    m = ux * v0x + uy * v0y
    c = v0x * v0x + v0y * v0y - max_norm * max_norm
    s = -m + _sqrt(m * m - c)
    return v0x + ux * s, v0y + uy * s


# ---------------------------------------------------------------------------------------------
# Compiled kernels
# ---------------------------------------------------------------------------------------------
# As sitl/world/physics.py: the scalar kernels above are compiled by numba unless MAVQUAD_NO_JIT=1
# asks for plain Python. IEEE arithmetic without fast-math, and the same libm: a flight is the
# same to the bit either way.

if _jit.ENABLED:
    import numba

    _quat_from_two_vectors = numba.njit(cache=True)(_quat_from_two_vectors)
