"""PX4's attitude controller: ``AttitudeControl`` (mc_att_control/AttitudeControl/AttitudeControl.cpp):
quaternion error with reduced yaw priority (``MC_YAW_WEIGHT``), P gains, yaw feed-forward, rate
limits ``MC_*RATE_MAX``; its output is the body-rate setpoint of
:class:`sitl.px4.mc_rate_control.RateControl`.

Frames are PX4's: LOCAL_NED, body FRD, quaternions ``(w, x, y, z)`` rotating FRD into NED.
Parameters are defined in :mod:`sitl.px4.parameters` and read at every update. The kernel
:func:`_attitude_rate_sp` is compiled by numba (``MAVQUAD_NO_JIT=1``: Python, bit-identical).
"""

from __future__ import annotations

import math
from typing import Mapping

from mavquad import _jit
from mavquad.frames import quaternion_conjugate, quaternion_multiply
from sitl.px4.control_math import _quat_from_two_vectors

_isfinite = math.isfinite
_sqrt = math.sqrt
_D2R = math.pi / 180.0
# frames.py's quaternion maths as the compiled kernel calls it (compiled too: see the end)
_quaternion_multiply = quaternion_multiply
_quaternion_conjugate = quaternion_conjugate

#: The parameters of :func:`_attitude_rate_sp`, in the order of its arguments.
_ATT_PARAMS = ("MC_YAW_WEIGHT", "MC_YAW_P", "MC_ROLL_P", "MC_PITCH_P", "MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX",
               "MC_YAWRATE_MAX")


class AttitudeControl:
    """PX4 ``AttitudeControl::update`` (mc_att_control/AttitudeControl/AttitudeControl.cpp),
    the classic controller without the reference model (MC_REF_FF off).

    The tilt (reduced attitude) is corrected with full priority; the remaining yaw rotation is
    scaled by ``MC_YAW_WEIGHT`` (and the yaw gain divided by it, so small yaw errors see
    ``MC_YAW_P``). Rate setpoint = ``2 * imag(canonical(q^-1 q_d)) * P`` + the yaw-speed
    feed-forward about the world z axis expressed in the body, limited to ``MC_*RATE_MAX``.
    """

    def __init__(self, params: Mapping[str, float]) -> None:
        self._params = params

    def reset(self) -> None:
        """Stateless (kept for symmetry with the other controllers)."""

    def update(self, q_ned_frd, q_sp_ned_frd, yawspeed_ff_rad_s: float = 0.0) -> tuple[float, float, float]:
        """Body-rate setpoint (FRD, rad/s) that turns attitude ``q_ned_frd`` into ``q_sp_ned_frd``."""
        p = self._params
        qw, qx, qy, qz = q_ned_frd
        dw, dx, dy, dz = q_sp_ned_frd
        return _attitude_rate_sp(qw, qx, qy, qz, dw, dx, dy, dz, yawspeed_ff_rad_s, p["MC_YAW_WEIGHT"], p["MC_YAW_P"],
                                 p["MC_ROLL_P"], p["MC_PITCH_P"], p["MC_ROLLRATE_MAX"], p["MC_PITCHRATE_MAX"],
                                 p["MC_YAWRATE_MAX"])


def _attitude_rate_sp(qw, qx, qy, qz, dw, dx, dy, dz, yawspeed_ff_rad_s, yaw_weight, yaw_p, roll_p, pitch_p,
                      rollrate_max_deg_s, pitchrate_max_deg_s, yawrate_max_deg_s):
    """:meth:`AttitudeControl.update` on plain numbers (the parameters as read from the store):
    scalar arithmetic only, compiled by numba as the physics kernel (``MAVQUAD_NO_JIT=1``: Python)."""
    n = dw * dw + dx * dx + dy * dy + dz * dz
    if not (n > 1e-12 and _isfinite(n)):
        dw, dx, dy, dz = qw, qx, qy, qz  # no usable setpoint: hold the current attitude
    else:
        n = 1.0 / _sqrt(n)
        dw, dx, dy, dz = dw * n, dx * n, dy * n, dz * n
    q = (qw, qx, qy, qz)
    yaw_w = yaw_weight
    yaw_w = 0.0 if yaw_w < 0.0 else (1.0 if yaw_w > 1.0 else yaw_w)
    k_yaw = yaw_p
    if yaw_w > 1e-4:
        k_yaw /= yaw_w  # compensate the yaw weight rescaling the output (setProportionalGain)

    # reduced desired attitude: the rotation of the current thrust axis onto the desired one
    # (body z axes in the world, dcm_z), applied to q: corrects the tilt with full priority
    qd_red = _quat_from_two_vectors(
        2.0 * (qw * qy + qx * qz), 2.0 * (qy * qz - qw * qx), qw * qw - qx * qx - qy * qy + qz * qz,
        2.0 * (dw * dy + dx * dz), 2.0 * (dy * dz - dw * dx), dw * dw - dx * dx - dy * dy + dz * dz)
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        aw, ax, ay, az = dw, dx, dy, dz  # thrust axes opposite: full attitude control
    else:
        aw, ax, ay, az = _quaternion_multiply(qd_red, q)
    # the remaining yaw rotation qd_dyaw = qd_red^-1 qd = (cos, 0, 0, sin), scaled by the weight
    yw, _, _, yz = _quaternion_multiply((aw, -ax, -ay, -az), (dw, dx, dy, dz))
    if yw < 0.0:
        yw, yz = -yw, -yz
    yw = 1.0 if yw > 1.0 else yw
    yz = -1.0 if yz < -1.0 else (1.0 if yz > 1.0 else yz)
    bw, bz = math.cos(yaw_w * math.acos(yw)), math.sin(yaw_w * math.asin(yz))
    # qd = qd_red * (bw, 0, 0, bz)
    qd = (aw * bw - az * bz, ax * bw + ay * bz, ay * bw - ax * bz, aw * bz + az * bw)
    # attitude error qe = q^-1 qd, antipodal ambiguity removed: eq = 2 imag(canonical(qe))
    ew, ex, ey, ez = _quaternion_multiply(_quaternion_conjugate(qw, qx, qy, qz), qd)
    s = 2.0 if ew >= 0.0 else -2.0
    rx = s * ex * roll_p
    ry = s * ey * pitch_p
    rz = s * ez * k_yaw
    # yaw-speed feed-forward about the world z axis, in the body: third row of R(q)
    if yawspeed_ff_rad_s and yawspeed_ff_rad_s - yawspeed_ff_rad_s == 0.0:
        rx += 2.0 * (qx * qz - qw * qy) * yawspeed_ff_rad_s
        ry += 2.0 * (qy * qz + qw * qx) * yawspeed_ff_rad_s
        rz += (qw * qw - qx * qx - qy * qy + qz * qz) * yawspeed_ff_rad_s
    lx = rollrate_max_deg_s * _D2R
    ly = pitchrate_max_deg_s * _D2R
    lz = yawrate_max_deg_s * _D2R
    return (lx if rx > lx else (-lx if rx < -lx else rx),
            ly if ry > ly else (-ly if ry < -ly else ry),
            lz if rz > lz else (-lz if rz < -lz else rz))


# ---------------------------------------------------------------------------------------------
# Compiled kernels
# ---------------------------------------------------------------------------------------------
# As sitl/world/physics.py: the scalar kernels above are compiled by numba unless MAVQUAD_NO_JIT=1
# asks for plain Python. IEEE arithmetic without fast-math, and the same libm: a flight is the
# same to the bit either way.

if _jit.ENABLED:
    import numba

    _quaternion_multiply = numba.njit(cache=True)(quaternion_multiply)
    _quaternion_conjugate = numba.njit(cache=True)(quaternion_conjugate)
    _attitude_rate_sp = numba.njit(cache=True)(_attitude_rate_sp)
