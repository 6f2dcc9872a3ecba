"""PX4's multicopter flight-control core, in pure Python on floats, for the built-in SITL.

The cascade is PX4's, module by module, with PX4's parameter names:

=====================  ===============================================================
``PositionControl``    mc_pos_control ``PositionControl.cpp`` (+ ``ControlMath``
                       ``thrustToAttitude`` / ``bodyzToAttitude`` / ``limitTilt`` /
                       ``constrainXY`` / ``addIfNotNan``): position P -> velocity PID
                       (hover-thrust scaled) -> acceleration -> thrust vector -> attitude.
``AttitudeControl``    mc_att_control ``AttitudeControl.cpp``: quaternion error with
                       reduced yaw priority (``MC_YAW_WEIGHT``), P gains, yaw feed-forward,
                       rate limits ``MC_*RATE_MAX``.
``RateControl``        ``src/lib/rate_control/rate_control.cpp``: PID on the body-rate
                       error, D on the (low-passed) derivative of the *measured* rate,
                       integrator limits and anti-windup (landed / allocator saturation).
``ControlAllocator``   control_allocator ``ControlAllocationSequentialDesaturation.cpp``
                       for the thesis '+' quadrotor: normalized thrust + torque -> four
                       motor forces, desaturating roll/pitch first, then yaw.
``LandDetector``       land_detector ``MulticopterLandDetector.cpp`` (+ ``LandDetector.cpp``
                       hysteresis): ground contact -> maybe landed -> landed.
=====================  ===============================================================

Frames (PX4's): world LOCAL_NED (x north, y east, z down), body FRD, quaternions ``(w, x, y,
z)`` (Hamilton) rotating body FRD vectors into NED. The caller converts the simulator's ENU/FLU
state with :mod:`mavquad.frames`; the only frame change in this module is the FRD -> FLU
torque handed to the thesis mixer, through :func:`mavquad.frames.body_frd_to_flu`.

Parameters are read from the ``params`` mapping given at construction *at every update*, so a
PARAM_SET takes effect at the next control step (the compiled controllers keep the values of a
:class:`sitl.px4.parameters.ParamStore` in an array until its change counter moves; any other mapping is
read at every call). :data:`CONTROL_PARAMS` lists every parameter
read here (plus the two take-off/landing speeds the flight-task layer in ``sitl/px4/commander.py``
reads) with defaults tuned for the thesis vehicle, as a PX4 airframe file would tune them.

The per-step code is scalar ``math`` on floats (no allocation beyond small tuples): it runs at
250 Hz inside a simulator that must run many times faster than real time. The attitude and rate
controllers, the allocator and the land detector are module-level kernels on plain numbers and
small float arrays (their state; ``_attitude_rate_sp``, ``_rate_control``, ``_allocate``,
``_land_detect``) that numba compiles as it does the physics (``sitl/world/physics.py``;
``MAVQUAD_NO_JIT=1`` runs them as Python, with bit-identical results). :class:`InnerLoop` runs
the four of them in one compiled call per control step: a call into numba costs about a
microsecond of argument boxing, as much as a controller's body.
"""

from __future__ import annotations

import math
import os
from typing import Mapping

import numpy as np

from mavquad.frames import body_flu_to_frd, body_frd_to_flu, quaternion_conjugate, quaternion_multiply
from mavquad.vehicle import QuadrotorParams, mixer_wrench, motor_forces_from_wrench

NAN = float("nan")
#: PX4's CONSTANTS_ONE_G (geo.h). The position controller scales thrust by hover_thrust / g.
CONSTANTS_ONE_G = 9.80665
#: MulticopterLandDetector: "close to ground" when the distance to the ground is below this [m].
DIST_FROM_GROUND_THRESHOLD = 1.0

_isfinite = math.isfinite
_sqrt = math.sqrt
_D2R = math.pi / 180.0
_TWO_PI = 2.0 * math.pi
# frames.py's quaternion maths as the compiled kernels call it (compiled too: see the end)
_quaternion_multiply = quaternion_multiply
_quaternion_conjugate = quaternion_conjugate
_mixer_wrench = mixer_wrench
_body_flu_to_frd = body_flu_to_frd

# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------
#
# How the defaults were chosen (thesis vehicle: m = 1.08 kg, Ixx = Iyy = 0.0311, Izz = 0.0622
# kg m^2, arm l = 0.12 m, thrust/weight 2, so F_max = 5.30 N per motor, c = km/kf = 0.0245 m):
#
# * Torque normalization (ControlAllocator): 1 on roll/pitch = l * F_max = 0.636 N m, which
#   gives only 0.636 / 0.0311 = 20.4 rad/s^2 of angular acceleration; 1 on yaw = 2 c F_max =
#   0.260 N m, i.e. 4.18 rad/s^2. A typical PX4 frame has several times more authority per unit
#   of normalized torque, so PX4's stock rate gains (MC_ROLLRATE_P 0.15) would give a rate loop
#   crossover of ~3 rad/s here. The rate P gains are scaled so that the loop crossover
#   (P * authority) is ~25 rad/s on roll/pitch (1.2 * 20.4) and ~12 rad/s on yaw (3.0 * 4.18),
#   below the 50 rad/s motor pole (tau = 20 ms) and the 250 Hz loop delay; then P, I, D were
#   refined in closed loop on the physics (rate step: 5 % settling ~0.1 s, ~3 % overshoot; the
#   roll loop stays stable up to P = 4, i.e. > 10 dB gain margin).
# * Attitude P gains are PX4's defaults (6.5 roll/pitch, 2.8 yaw), about 1/4 of the rate-loop
#   crossover; rate limits keep PX4's values on roll/pitch and are reduced on yaw (90 deg/s) to
#   what the 4 rad/s^2 of yaw authority can stop in ~0.4 s.
# * Position/velocity gains are PX4's defaults (MPC_*) except MPC_XY_VEL_P_ACC 2.5 (PX4 1.8,
#   range 1.2..5): the loops are in accelerations (hover-thrust scaled), so they are vehicle
#   independent as long as the attitude loop is fast enough; 2.5 takes the 1 m step overshoot
#   from 13 % to 4 %. MPC_THR_HOVER = 1 / thrust_to_weight = 0.5.
# * Land detector: PX4's defaults.
#
# The closed-loop step responses these give are measured in tests/test_px4_control.py.

CONTROL_PARAMS: dict[str, tuple[float, str, str]] = {
    # --- mc_rate_control (torque normalized: 1 = l*F_max on roll/pitch, 2*c*F_max on yaw) ---
    "MC_ROLLRATE_P": (1.2, "float", "Roll rate P gain [1/(rad/s)]; ~25 rad/s loop crossover on the "
                      "thesis vehicle (20.4 rad/s^2 per unit torque), PX4 stock 0.15 is for stronger frames"),
    "MC_ROLLRATE_I": (0.6, "float", "Roll rate I gain [1/rad]"),
    "MC_ROLLRATE_D": (0.01, "float", "Roll rate D gain [1/(rad/s^2)], on the measured angular acceleration"),
    "MC_ROLLRATE_K": (1.0, "float", "Roll rate controller gain: scales P, I and D"),
    "MC_ROLLRATE_FF": (0.0, "float", "Roll rate feed-forward [1/(rad/s)]"),
    "MC_RR_INT_LIM": (0.3, "float", "Roll rate integrator limit (normalized torque)"),
    "MC_PITCHRATE_P": (1.2, "float", "Pitch rate P gain [1/(rad/s)] (Iyy = Ixx: same as roll)"),
    "MC_PITCHRATE_I": (0.6, "float", "Pitch rate I gain [1/rad]"),
    "MC_PITCHRATE_D": (0.01, "float", "Pitch rate D gain [1/(rad/s^2)], on the measured angular acceleration"),
    "MC_PITCHRATE_K": (1.0, "float", "Pitch rate controller gain: scales P, I and D"),
    "MC_PITCHRATE_FF": (0.0, "float", "Pitch rate feed-forward [1/(rad/s)]"),
    "MC_PR_INT_LIM": (0.3, "float", "Pitch rate integrator limit (normalized torque)"),
    "MC_YAWRATE_P": (3.0, "float", "Yaw rate P gain [1/(rad/s)]; ~12 rad/s crossover (4.18 rad/s^2 per unit)"),
    "MC_YAWRATE_I": (0.5, "float", "Yaw rate I gain [1/rad]"),
    "MC_YAWRATE_D": (0.0, "float", "Yaw rate D gain [1/(rad/s^2)]"),
    "MC_YAWRATE_K": (1.0, "float", "Yaw rate controller gain: scales P, I and D"),
    "MC_YAWRATE_FF": (0.0, "float", "Yaw rate feed-forward [1/(rad/s)]"),
    "MC_YR_INT_LIM": (0.3, "float", "Yaw rate integrator limit (normalized torque)"),
    "IMU_DGYRO_CUTOFF": (30.0, "float", "Low-pass cutoff of the angular acceleration for the rate D term [Hz]"),
    # --- mc_att_control ---
    "MC_ROLL_P": (6.5, "float", "Roll P gain [(rad/s)/rad] (PX4 default; ~1/3 of the rate-loop crossover)"),
    "MC_PITCH_P": (6.5, "float", "Pitch P gain [(rad/s)/rad] (PX4 default)"),
    "MC_YAW_P": (2.8, "float", "Yaw P gain [(rad/s)/rad] (PX4 default)"),
    "MC_YAW_WEIGHT": (0.4, "float", "Yaw weight: priority of yaw against roll/pitch in the attitude error (0..1)"),
    "MC_ROLLRATE_MAX": (220.0, "float", "Max roll rate setpoint [deg/s]"),
    "MC_PITCHRATE_MAX": (220.0, "float", "Max pitch rate setpoint [deg/s]"),
    "MC_YAWRATE_MAX": (90.0, "float", "Max yaw rate setpoint [deg/s]; 4.18 rad/s^2 of yaw authority stops "
                       "1.6 rad/s in ~0.4 s (PX4 200)"),
    # --- control allocator ---
    "MC_AIRMODE": (1, "int", "Air-mode: 0 off (collective only reduced to keep roll/pitch, else roll/pitch "
                   "reduced), 1 roll/pitch (collective shifted up or down to keep roll/pitch)"),
    # --- mc_pos_control ---
    "MPC_XY_P": (0.95, "float", "Horizontal position P gain [1/s] (PX4 default)"),
    "MPC_Z_P": (1.0, "float", "Vertical position P gain [1/s] (PX4 default)"),
    "MPC_XY_VEL_P_ACC": (2.5, "float", "Horizontal velocity P gain [(m/s^2)/(m/s)] (PX4 1.8; 2.5 cuts the "
                         "position-step overshoot to ~4 % on the thesis vehicle)"),
    "MPC_XY_VEL_I_ACC": (0.4, "float", "Horizontal velocity I gain [(m/s^2)/m] (PX4 default)"),
    "MPC_XY_VEL_D_ACC": (0.2, "float", "Horizontal velocity D gain [(m/s^2)/(m/s^2)] (PX4 default)"),
    "MPC_Z_VEL_P_ACC": (4.0, "float", "Vertical velocity P gain [(m/s^2)/(m/s)] (PX4 default)"),
    "MPC_Z_VEL_I_ACC": (2.0, "float", "Vertical velocity I gain [(m/s^2)/m] (PX4 default)"),
    "MPC_Z_VEL_D_ACC": (0.0, "float", "Vertical velocity D gain [(m/s^2)/(m/s^2)] (PX4 default)"),
    "MPC_VELD_LP": (5.0, "float", "Low-pass cutoff of the numerical velocity derivative (D term) [Hz]"),
    "MPC_XY_VEL_MAX": (12.0, "float", "Maximum horizontal velocity [m/s] (PX4 default)"),
    "MPC_Z_VEL_MAX_UP": (3.0, "float", "Maximum ascent velocity [m/s] (PX4 default)"),
    "MPC_Z_VEL_MAX_DN": (1.5, "float", "Maximum descent velocity [m/s] (PX4 default)"),
    "MPC_TILTMAX_AIR": (45.0, "float", "Maximum tilt angle in air [deg] (PX4 default)"),
    "MPC_THR_HOVER": (0.5, "float", "Hover thrust (normalized): 1/thrust_to_weight = 0.5 for the thesis vehicle"),
    "MPC_THR_MIN": (0.12, "float", "Minimum collective thrust in flight (normalized) (PX4 default)"),
    "MPC_THR_MAX": (1.0, "float", "Maximum collective thrust (normalized) (PX4 default)"),
    "MPC_THR_XY_MARG": (0.3, "float", "Horizontal thrust margin kept when prioritizing vertical thrust (PX4 default)"),
    "MPC_LAND_SPEED": (0.7, "float", "Landing descent speed [m/s] (PX4 default; read by the flight-task layer)"),
    "MPC_TKO_SPEED": (1.5, "float", "Take-off climb speed [m/s] (PX4 default; read by the flight-task layer)"),
    # --- land_detector ---
    "LNDMC_Z_VEL_MAX": (0.25, "float", "Vertical velocity threshold to detect landing [m/s] (PX4 default)"),
    "LNDMC_XY_VEL_MAX": (1.5, "float", "Maximum horizontal velocity in the landed state [m/s] (PX4 default)"),
    "LNDMC_ROT_MAX": (20.0, "float", "Maximum roll/pitch rotation rate in the landed state [deg/s] (PX4 default)"),
    "LNDMC_TRIG_TIME": (1.0, "float", "Land detector trigger time [s] (PX4 default)"),
}


def default_params() -> dict[str, float]:
    """A plain ``{name: default}`` dict of :data:`CONTROL_PARAMS` (tests, stand-alone use)."""
    return {name: float(v[0]) for name, v in CONTROL_PARAMS.items()}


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
# Rate control
# ---------------------------------------------------------------------------------------------

_I_FACTOR_RATE = math.radians(400.0)  # rate_control.cpp: I-gain reduction for large rate errors


class _ParamVector:
    """Some parameters' values as a float array, in a fixed order, for the compiled kernels.

    Reading ~25 names from the mapping at every control step costs more than the control
    law, so a :class:`sitl.px4.parameters.ParamStore` (which counts its changes in ``version``) is
    read again only after a PARAM_SET; a plain mapping is read at every call, so a change
    made to it directly still takes effect at the next step. ``tail``: constants appended.
    """

    __slots__ = ("_params", "_names", "_tail", "_version", "_values", "_counted")

    def __init__(self, params: Mapping[str, float], names, tail=()) -> None:
        self._params = params
        self._names = tuple(names)
        self._tail = tuple(float(v) for v in tail)
        self._counted = isinstance(getattr(params, "version", None), int)
        self._version = None
        self._values = None

    def values(self) -> np.ndarray:
        p = self._params
        if self._counted:
            if p.version == self._version:
                return self._values
            self._version = p.version
        self._values = np.array([p[n] for n in self._names] + list(self._tail), dtype=np.float64)
        return self._values


#: The parameters of :func:`_rate_control`, in the order of its arguments.
_RATE_PARAMS = ("IMU_DGYRO_CUTOFF",
                "MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_ROLLRATE_K", "MC_ROLLRATE_FF", "MC_RR_INT_LIM",
                "MC_PITCHRATE_P", "MC_PITCHRATE_I", "MC_PITCHRATE_D", "MC_PITCHRATE_K", "MC_PITCHRATE_FF",
                "MC_PR_INT_LIM",
                "MC_YAWRATE_P", "MC_YAWRATE_I", "MC_YAWRATE_D", "MC_YAWRATE_K", "MC_YAWRATE_FF", "MC_YR_INT_LIM")
#: RateControl state: filtered angular acceleration [0:3], previous rates [3:6] (valid if
#: [6] != 0), integrals [7:10]
_RC_N = 10


class RateControl:
    """PX4 ``RateControl`` (src/lib/rate_control/rate_control.cpp) with MulticopterRateControl's
    parameter handling (``MC_*RATE_K`` scales P, I and D; FF is not scaled).

    ``torque = K*P*e + integral - K*D*d(rate)/dt + FF*rate_sp`` per FRD axis, ``e = rate_sp -
    rate``; the derivative is of the *measured* rate (no derivative kick), low-passed at
    ``IMU_DGYRO_CUTOFF`` as PX4's vehicle_angular_velocity does. The integrator (``K*I``, with
    PX4's i_factor for large errors) is limited to ``MC_*_INT_LIM``, frozen while ``landed``, and
    only allowed to unwind on a saturated axis (``saturated`` from the allocator, or the output
    clip at +-1; the direction of saturation is the sign of the requested torque, as PX4's
    positive/negative saturation flags).

    The state is a small float array (``state``: given by :class:`InnerLoop`, which runs this
    controller, the allocator and the land detector in one compiled call).
    """

    def __init__(self, params: Mapping[str, float], state: np.ndarray | None = None) -> None:
        self._params = params
        self._par = _ParamVector(params, _RATE_PARAMS)
        self._st = np.zeros(_RC_N) if state is None else state
        self.reset()

    def reset(self) -> None:
        """Zero the integrators and the derivative filter (PX4 resetIntegral + filter reset)."""
        self._st.fill(0.0)

    def reset_integral(self) -> None:
        """RateControl::resetIntegral."""
        self._st[7:10] = 0.0

    @property
    def integral(self) -> tuple[float, float, float]:
        """Current integrator state (normalized torque), PX4's rate_ctrl_status *speed_integ."""
        st = self._st
        return float(st[7]), float(st[8]), float(st[9])

    def update(self, dt_s: float, rates_frd, rates_sp_frd, landed: bool,
               saturated=(False, False, False)) -> tuple[float, float, float]:
        """One step: normalized FRD torque, each component clipped to [-1, 1]."""
        r0, r1, r2 = rates_frd
        s0, s1, s2 = rates_sp_frd
        return _rate_control_step(self._st, self._par.values(), float(dt_s), float(r0), float(r1), float(r2),
                                  float(s0), float(s1), float(s2), bool(landed),
                                  bool(saturated[0]), bool(saturated[1]), bool(saturated[2]))


def _rate_control_step(st, par, dt_s, r0, r1, r2, s0, s1, s2, landed, sat0, sat1, sat2):
    """:func:`_rate_control` on the state array ``st`` (updated in place) and the parameter
    array ``par`` (:data:`_RATE_PARAMS`); returns the torque ``(u0, u1, u2)``."""
    a0, a1, a2, i0, i1, i2, u0, u1, u2 = _rate_control(
        dt_s, r0, r1, r2, s0, s1, s2, st[0], st[1], st[2], st[6] != 0.0, st[3], st[4], st[5],
        st[7], st[8], st[9], landed, sat0, sat1, sat2,
        par[0], par[1], par[2], par[3], par[4], par[5], par[6], par[7], par[8], par[9], par[10], par[11],
        par[12], par[13], par[14], par[15], par[16], par[17], par[18])
    st[0], st[1], st[2] = a0, a1, a2
    st[3], st[4], st[5], st[6] = r0, r1, r2, 1.0
    st[7], st[8], st[9] = i0, i1, i2
    return u0, u1, u2


def _rate_control(dt_s, r0, r1, r2, s0, s1, s2, a0, a1, a2, has_prev, q0, q1, q2, i0, i1, i2, landed,
                  sat0, sat1, sat2, dgyro_cutoff_hz,
                  roll_p, roll_i, roll_d, roll_k, roll_ff, roll_lim,
                  pitch_p, pitch_i, pitch_d, pitch_k, pitch_ff, pitch_lim,
                  yaw_p, yaw_i, yaw_d, yaw_k, yaw_ff, yaw_lim):
    """:meth:`RateControl.update` on plain numbers: rates ``r``, setpoints ``s``, the filtered
    angular acceleration ``a``, the previous rates ``q`` (if ``has_prev``), the integrals ``i``;
    returns ``(a0, a1, a2, i0, i1, i2, u0, u1, u2)``. Compiled by numba (see the end)."""
    if has_prev and dt_s > 0.0:
        # angular acceleration: derivative of the measured rate, first-order low pass
        fc = dgyro_cutoff_hz
        k = dt_s / (dt_s + 1.0 / (_TWO_PI * fc)) if fc > 0.0 else 1.0
        kd = k / dt_s
        n0 = a0 + kd * (r0 - q0) - k * a0
        n1 = a1 + kd * (r1 - q1) - k * a1
        n2 = a2 + kd * (r2 - q2) - k * a2
        # a non-finite rate sample leaves the estimate as it was
        a0 = n0 if n0 - n0 == 0.0 else a0
        a1 = n1 if n1 - n1 == 0.0 else a1
        a2 = n2 if n2 - n2 == 0.0 else a2
    dt_i = dt_s if (not landed and dt_s > 0.0) else 0.0  # no integration while landed
    u0, i0 = _rate_pid(s0 - r0, s0, a0, i0, roll_p, roll_i, roll_d, roll_k, roll_ff, roll_lim, sat0, dt_i)
    u1, i1 = _rate_pid(s1 - r1, s1, a1, i1, pitch_p, pitch_i, pitch_d, pitch_k, pitch_ff, pitch_lim, sat1, dt_i)
    u2, i2 = _rate_pid(s2 - r2, s2, a2, i2, yaw_p, yaw_i, yaw_d, yaw_k, yaw_ff, yaw_lim, sat2, dt_i)
    return a0, a1, a2, i0, i1, i2, u0, u1, u2


def _rate_pid(e, sp, ang_acc, integ, kp, ki, kd, kk, kff, lim, saturated, dt):
    """One axis of RateControl::update + updateIntegral: ``(clipped torque, new integral)``."""
    u = kk * (kp * e - kd * ang_acc) + integ + kff * sp
    if dt > 0.0:
        if saturated or u > 1.0 or u < -1.0:
            # prevent further saturation: integrate only toward unsaturating the output
            if u > 0.0:
                e = e if e < 0.0 else 0.0
            elif u < 0.0:
                e = e if e > 0.0 else 0.0
        f = e / _I_FACTOR_RATE
        f = 1.0 - f * f  # PX4's i_factor: less I for large rate errors
        if f > 0.0:
            v = integ + f * kk * ki * e * dt
            if v - v == 0.0:  # finite
                integ = lim if v > lim else (-lim if v < -lim else v)
    if u > 1.0:
        return 1.0, integ
    if u < -1.0:
        return -1.0, integ
    return (u if u == u else 0.0), integ


# ---------------------------------------------------------------------------------------------
# Attitude control
# ---------------------------------------------------------------------------------------------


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
# Position control
# ---------------------------------------------------------------------------------------------


class PositionControl:
    """PX4 ``PositionControl`` (mc_pos_control/PositionControl/PositionControl.cpp).

    Setpoints follow trajectory_setpoint: any component may be NaN (= not controlled).
    ``_positionControl``: ``vel_sp += MPC_*_P * (pos_sp - pos)`` on finite axes (addIfNotNan),
    horizontal speed limited with the position term's priority (constrainXY), vertical speed
    limited to ``[-MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN]``. ``_velocityControl``: PID in
    accelerations (D on the low-passed velocity derivative), added to the acceleration
    feed-forward. ``_accelerationControl``: body z from ``(-ax, -ay, g)``, tilt limited to
    ``MPC_TILTMAX_AIR``, collective ``az * hover/g - hover`` projected on the body z and at least
    ``MPC_THR_MIN``. Then vertical priority with ``MPC_THR_XY_MARG``, ``MPC_THR_MAX``, the
    vertical anti-windup and the horizontal tracking anti-reset-windup, the integrator limit
    ``|int_z| <= g``, and ``thrustToAttitude``. A change of ``MPC_THR_HOVER`` is absorbed by the
    integrator (updateHoverThrust).

    An input with an uncontrolled axis (all of pos/vel/acc NaN) or an x/y pair half NaN is
    invalid: as mc_pos_control's failsafe, the controller then stops (velocity 0) and
    ``valid`` is False.

    After ``update``: ``vel_sp``, ``acc_sp``, ``thr_sp`` (NED, normalized thrust), ``yaw_sp``,
    ``yawspeed_sp`` (NaN -> 0, to feed the attitude controller), ``valid``.
    """

    def __init__(self, params: Mapping[str, float]) -> None:
        self._params = params
        self._hover = params["MPC_THR_HOVER"]
        self.reset()

    def reset(self) -> None:
        """Zero the integrators and the velocity-derivative filter."""
        self._int = [0.0, 0.0, 0.0]
        self._vel_prev = None
        self._vel_dot = [0.0, 0.0, 0.0]
        self._acc_sp_z = 0.0
        self.vel_sp = (NAN, NAN, NAN)
        self.acc_sp = (NAN, NAN, NAN)
        self.thr_sp = (0.0, 0.0, 0.0)
        self.yaw_sp = NAN
        self.yawspeed_sp = 0.0
        self.valid = True

    def reset_integral(self) -> None:
        """PositionControl::resetIntegral."""
        self._int = [0.0, 0.0, 0.0]

    @property
    def integral(self) -> tuple[float, float, float]:
        """Velocity integrator (m/s^2)."""
        return tuple(self._int)

    def _update_hover_thrust(self, hover_new: float) -> None:
        """PositionControl::updateHoverThrust: keep the thrust continuous when Th changes."""
        g = CONSTANTS_ONE_G
        if hover_new > 1.1920929e-07 and self._hover > 1.1920929e-07:
            a = self._acc_sp_z
            self._int[2] += (a - g) * self._hover / hover_new + g - a
        self._hover = hover_new

    def update(self, dt_s, pos_ned, vel_ned, pos_sp_ned, vel_sp_ned, acc_sp_ned, yaw_sp_rad,
               yawspeed_sp_rad_s=NAN, yaw_rad=0.0):
        """One step. Returns ``(q_sp_ned_frd, thrust_norm_collective, thrust_vector_ned_norm)``."""
        p = self._params
        g = CONSTANTS_ONE_G
        fin = _isfinite
        hover = p["MPC_THR_HOVER"]
        if hover != self._hover:
            self._update_hover_thrust(hover)
        x, y, z = pos_ned
        vx, vy, vz = vel_ned

        # velocity derivative (mc_pos_control: numerical derivative, low pass MPC_VELD_LP)
        vd = self._vel_dot
        prev = self._vel_prev
        if prev is not None and dt_s > 0.0:
            fc = p["MPC_VELD_LP"]
            a = dt_s / (dt_s + 1.0 / (2.0 * math.pi * fc)) if fc > 0.0 else 1.0
            for i in range(3):
                d = (vel_ned[i] - prev[i]) / dt_s
                if fin(d):
                    vd[i] += a * (d - vd[i])
        self._vel_prev = vel_ned

        psx, psy, psz = pos_sp_ned
        vsx, vsy, vsz = vel_sp_ned
        asx, asy, asz = acc_sp_ned
        # _inputValid
        valid = ((fin(psx) or fin(vsx) or fin(asx)) and (fin(psy) or fin(vsy) or fin(asy))
                 and (fin(psz) or fin(vsz) or fin(asz))
                 and fin(psx) == fin(psy) and fin(vsx) == fin(vsy) and fin(asx) == fin(asy)
                 and (not fin(psx) or (fin(x) and fin(y))) and (not fin(psz) or fin(z))
                 and (not fin(vsx) or (fin(vx) and fin(vy))) and (not fin(vsz) or fin(vz)))
        if not valid:
            # mc_pos_control failsafe(): stop where we are
            psx = psy = psz = asx = asy = asz = NAN
            if fin(vx) and fin(vy):
                vsx = vsy = 0.0
            else:
                vsx = vsy = NAN
                asx = asy = 0.0
            if fin(vz):
                vsz = 0.0
            else:
                vsz = NAN
                asz = 0.3
        self.valid = valid

        # --- _positionControl ---
        kxy, kz = p["MPC_XY_P"], p["MPC_Z_P"]
        epx, epy, epz = kxy * (psx - x), kxy * (psy - y), kz * (psz - z)
        vsx = _add_if_not_nan(vsx, epx)
        vsy = _add_if_not_nan(vsy, epy)
        vsz = _add_if_not_nan(vsz, epz)
        if not fin(epx):
            epx = 0.0
        if not fin(epy):
            epy = 0.0
        if fin(vsx) and fin(vsy):
            vsx, vsy = constrain_xy(epx, epy, vsx - epx, vsy - epy, p["MPC_XY_VEL_MAX"])
        vsz = _constrain(vsz, -p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"])

        # --- _velocityControl ---
        kvxy, kvz = p["MPC_XY_VEL_P_ACC"], p["MPC_Z_VEL_P_ACC"]
        kdxy, kdz = p["MPC_XY_VEL_D_ACC"], p["MPC_Z_VEL_D_ACC"]
        integ = self._int
        evx, evy, evz = vsx - vx, vsy - vy, vsz - vz
        asx = _add_if_not_nan(asx, kvxy * evx + integ[0] - kdxy * vd[0])
        asy = _add_if_not_nan(asy, kvxy * evy + integ[1] - kdxy * vd[1])
        asz = _add_if_not_nan(asz, kvz * evz + integ[2] - kdz * vd[2])

        # --- _accelerationControl ---
        thr_min = max(p["MPC_THR_MIN"], 10e-4)
        thr_max = p["MPC_THR_MAX"]
        bx, by, bz = -asx, -asy, g
        n = _sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = limit_tilt((bx / n, by / n, bz / n), (0.0, 0.0, 1.0),
                                _constrain(p["MPC_TILTMAX_AIR"], 0.0, 89.0) * _D2R)
        collective = (asz * (hover / g) - hover) / bz
        if collective > -thr_min:
            collective = -thr_min
        tx, ty, tz = bx * collective, by * collective, bz * collective

        # vertical integrator anti-windup
        if (tz >= -thr_min and evz >= 0.0) or (tz <= -thr_max and evz <= 0.0):
            evz = 0.0
        # prioritize vertical thrust, keeping a horizontal margin
        txy = _sqrt(tx * tx + ty * ty)
        tmax2 = thr_max * thr_max
        alloc_h = min(txy, p["MPC_THR_XY_MARG"])
        tz = max(tz, -_sqrt(max(tmax2 - alloc_h * alloc_h, 0.0)))
        txy_max2 = tmax2 - tz * tz
        txy_max = _sqrt(txy_max2) if txy_max2 > 0.0 else 0.0
        if txy > txy_max:
            s = txy_max / txy
            tx, ty = tx * s, ty * s
        # horizontal tracking anti-reset-windup (Rundqwist 1990)
        axp, ayp = tx * (g / hover), ty * (g / hover)
        arw = 2.0 / kvxy if kvxy > 0.0 else 0.0
        if asx * asx + asy * asy > axp * axp + ayp * ayp:
            evx -= arw * (asx - axp)
            evy -= arw * (asy - ayp)
        # integrate (NaN errors do not)
        kixy, kiz = p["MPC_XY_VEL_I_ACC"], p["MPC_Z_VEL_I_ACC"]
        if fin(evx):
            integ[0] += evx * kixy * dt_s
        if fin(evy):
            integ[1] += evy * kixy * dt_s
        if fin(evz):
            integ[2] += evz * kiz * dt_s
        integ[2] = _constrain(integ[2], -g, g)

        self._acc_sp_z = asz
        self.vel_sp = (vsx, vsy, vsz)
        self.acc_sp = (asx, asy, asz)
        self.thr_sp = (tx, ty, tz)
        self.yawspeed_sp = yawspeed_sp_rad_s if fin(yawspeed_sp_rad_s) else 0.0
        yaw_sp = yaw_sp_rad if fin(yaw_sp_rad) else yaw_rad
        self.yaw_sp = yaw_sp
        q_sp = bodyz_to_attitude((-tx, -ty, -tz), yaw_sp)
        return q_sp, _sqrt(tx * tx + ty * ty + tz * tz), (tx, ty, tz)


# ---------------------------------------------------------------------------------------------
# Control allocation
# ---------------------------------------------------------------------------------------------


def _desaturation_gain(vec, u, u_max):
    """ControlAllocationSequentialDesaturation::computeDesaturationGain (actuators in [0, u_max])."""
    k_min = 0.0
    k_max = 0.0
    for i in range(4):
        d = vec[i]
        if -1.1920929e-07 < d < 1.1920929e-07:
            continue
        ui = u[i]
        if ui < 0.0:
            k = -ui / d
            if k < k_min:
                k_min = k
            if k > k_max:
                k_max = k
        if ui > u_max:
            k = (u_max - ui) / d
            if k < k_min:
                k_min = k
            if k > k_max:
                k_max = k
    return k_min + k_max


def _desaturate(u, vec, u_max, reduce_only=False):
    """ControlAllocationSequentialDesaturation::desaturateActuators, in place on ``u`` (4 items).

    ``reduce_only``: only a negative gain along ``vec`` is applied (used with the thrust vector:
    "never increase the thrust to unsaturate").
    """
    k = _desaturation_gain(vec, u, u_max)
    if reduce_only and k > 0.0:
        return
    if k != 0.0:
        for i in range(4):
            u[i] += k * vec[i]
    # a second, halved gain reduces the saturation on both sides
    k = 0.5 * _desaturation_gain(vec, u, u_max)
    if k != 0.0:
        for i in range(4):
            u[i] += k * vec[i]


class ControlAllocator:
    """Normalized collective thrust + normalized FRD torque -> four motor forces [N].

    Normalization (the contract with :class:`RateControl`):

    * thrust: ``thrust_norm`` 1 = all four motors at ``F_max`` (``T = thrust_norm * thrust_max_N``,
      as :func:`mavquad.vehicle.norm_to_thrust`), i.e. each motor gets ``thrust_norm`` of F_max;
    * roll/pitch torque 1 = ``arm_length_m * motor_force_max_N`` N m (one motor of the pair at
      full, the other at zero, at hover); yaw torque 1 = ``2 * c * motor_force_max_N`` N m
      (``c = km/kf``).

    The FRD torque goes to the FLU wrench of :func:`mavquad.vehicle.motor_forces_from_wrench`
    through :func:`mavquad.frames.body_frd_to_flu`; those two (linear) maps are evaluated once
    at construction into the mixing columns (motor command / F_max per unit input).

    Desaturation is PX4's sequential desaturation in normalized motor space [0, 1]:
    ``MC_AIRMODE`` 1 (default here): mix thrust + roll + pitch, shift the collective up or down
    to unsaturate (roll/pitch authority kept); 0 (PX4 default): the collective may only be
    reduced, then roll and pitch are reduced. Then yaw is added and reduced if needed (with 15 %
    headroom above full, as PX4's mixYaw), and the collective reduced if still above full.
    Outputs are clipped to [0, F_max]; an axis whose allocated torque differs from the request
    is flagged saturated (PX4's control_allocator_status unallocated torque), for the rate
    controller's anti-windup. ``params`` (optional) is read for ``MC_AIRMODE`` at each call.

    The allocation itself is :func:`_allocate`, on the constants array (mixing columns, F_max,
    arm, c, torque scale) and a state array (allocated / unallocated torque, saturation flags),
    so that :class:`InnerLoop` can run it in the same compiled call as the rate controller.
    """

    def __init__(self, vehicle: QuadrotorParams, params: Mapping[str, float] | None = None,
                 state: np.ndarray | None = None) -> None:
        self.vehicle = vehicle
        self._params = params
        fmax = vehicle.motor_force_max_N
        self._fmax = fmax
        self._l = vehicle.arm_length_m
        self._c = vehicle.yaw_moment_ratio_m
        #: N m per unit of normalized torque, FRD roll, pitch, yaw
        self.torque_scale_Nm = (self._l * fmax, self._l * fmax, 2.0 * self._c * fmax)
        thrust_col = motor_forces_from_wrench(vehicle, vehicle.thrust_max_N, 0.0, 0.0, 0.0)
        self._thrust_col = tuple(f / fmax for f in thrust_col)
        cols = []
        for k in range(3):
            e = [0.0, 0.0, 0.0]
            e[k] = self.torque_scale_Nm[k]
            u_phi, u_theta, u_psi = body_frd_to_flu(*e)
            cols.append(tuple(f / fmax for f in motor_forces_from_wrench(vehicle, 0.0, u_phi, u_theta, u_psi)))
        #: mixing columns (thrust, roll, pitch, yaw): motor command / F_max per unit input
        self._cols = (self._thrust_col, cols[0], cols[1], cols[2])
        #: what :func:`_allocate` needs: the columns [0:16], F_max, arm, c, torque scales [16:22]
        self.constants = np.array(self._cols[0] + self._cols[1] + self._cols[2] + self._cols[3]
                                  + (fmax, self._l, self._c) + self.torque_scale_Nm, dtype=np.float64)
        self._st = np.zeros(_AL_N) if state is None else state
        self._st.fill(0.0)

    @property
    def allocated_thrust_norm(self) -> float:
        return float(self._st[0])

    @property
    def allocated_torque_norm(self) -> tuple[float, float, float]:
        st = self._st
        return float(st[1]), float(st[2]), float(st[3])

    @property
    def unallocated_torque_norm(self) -> tuple[float, float, float]:
        st = self._st
        return float(st[4]), float(st[5]), float(st[6])

    @property
    def saturated(self) -> tuple[bool, bool, bool]:
        """The saturation flags of the last allocation (roll, pitch, yaw)."""
        st = self._st
        return bool(st[7]), bool(st[8]), bool(st[9])

    def clear_saturation(self) -> None:
        """Forget the last allocation's saturation flags (the rate controller is reset)."""
        st = self._st
        st[7] = st[8] = st[9] = 0.0

    def allocate(self, thrust_norm: float, torque_norm_frd):
        """``((F1, F2, F3, F4) in [0, F_max] N, (roll, pitch, yaw saturated))``."""
        tr, tp, ty = torque_norm_frd
        p = self._params
        airmode = 1.0 if p is None else float(p.get("MC_AIRMODE", 1.0))
        f0, f1, f2, f3, s0, s1, s2 = _allocate(self.constants, self._st, float(thrust_norm), float(tr), float(tp),
                                               float(ty), airmode)
        return (f0, f1, f2, f3), (s0, s1, s2)


#: ControlAllocator state: allocated thrust [0] and torque [1:4], unallocated torque [4:7],
#: saturation flags [7:10], scratch motor commands [10:14]
_AL_N = 14


def _allocate(k, st, thrust_norm, tr, tp, ty, airmode):
    """:meth:`ControlAllocator.allocate` on the constants ``k`` and the state ``st`` (updated);
    returns ``(F1, F2, F3, F4, roll, pitch, yaw saturated)``."""
    t = thrust_norm if _isfinite(thrust_norm) else 0.0
    tr = tr if _isfinite(tr) else 0.0
    tp = tp if _isfinite(tp) else 0.0
    ty = ty if _isfinite(ty) else 0.0
    u0 = t * k[0] + tr * k[4] + tp * k[8]
    u1 = t * k[1] + tr * k[5] + tp * k[9]
    u2 = t * k[2] + tr * k[6] + tp * k[10]
    u3 = t * k[3] + tr * k[7] + tp * k[11]
    w0, w1, w2, w3 = u0 + ty * k[12], u1 + ty * k[13], u2 + ty * k[14], u3 + ty * k[15]
    fmax = k[16]
    if (0.0 <= u0 <= 1.0 and 0.0 <= u1 <= 1.0 and 0.0 <= u2 <= 1.0 and 0.0 <= u3 <= 1.0
            and 0.0 <= w0 <= 1.0 and 0.0 <= w1 <= 1.0 and 0.0 <= w2 <= 1.0 and 0.0 <= w3 <= 1.0):
        # nothing saturates: every desaturation step below is a no-op
        st[0], st[1], st[2], st[3] = t, tr, tp, ty
        st[4], st[5], st[6] = 0.0, 0.0, 0.0
        st[7], st[8], st[9] = 0.0, 0.0, 0.0
        return w0 * fmax, w1 * fmax, w2 * fmax, w3 * fmax, False, False, False
    ct, cr, cp, cy = k[0:4], k[4:8], k[8:12], k[12:16]
    u = st[10:14]
    u[0], u[1], u[2], u[3] = u0, u1, u2, u3
    if airmode >= 1.0:
        _desaturate(u, ct, 1.0)  # mixAirmodeRP
    else:
        _desaturate(u, ct, 1.0, True)  # mixAirmodeDisabled
        _desaturate(u, cr, 1.0)
        _desaturate(u, cp, 1.0)
    # mixYaw
    for i in range(4):
        u[i] += ty * cy[i]
    _desaturate(u, cy, 1.15)
    _desaturate(u, ct, 1.0, True)
    f0 = 0.0 if u[0] < 0.0 else (fmax if u[0] > 1.0 else u[0] * fmax)
    f1 = 0.0 if u[1] < 0.0 else (fmax if u[1] > 1.0 else u[1] * fmax)
    f2 = 0.0 if u[2] < 0.0 else (fmax if u[2] > 1.0 else u[2] * fmax)
    f3 = 0.0 if u[3] < 0.0 else (fmax if u[3] > 1.0 else u[3] * fmax)
    # allocated wrench -> saturation flags (PX4 control_allocator_status unallocated torque)
    thrust, u_phi, u_theta, u_psi = _mixer_wrench(k[17], k[18], f0, f1, f2, f3)
    ar, ap, ay = _body_flu_to_frd(u_phi, u_theta, u_psi)
    ar, ap, ay = ar / k[19], ap / k[20], ay / k[21]
    st[0] = thrust / (4.0 * fmax)
    st[1], st[2], st[3] = ar, ap, ay
    dr, dp, dy = tr - ar, tp - ap, ty - ay
    st[4], st[5], st[6] = dr, dp, dy
    eps = 1e-6
    sr, sp, sy = dr > eps or dr < -eps, dp > eps or dp < -eps, dy > eps or dy < -eps
    st[7], st[8], st[9] = 1.0 if sr else 0.0, 1.0 if sp else 0.0, 1.0 if sy else 0.0
    return f0, f1, f2, f3, sr, sp, sy


# ---------------------------------------------------------------------------------------------
# Land detector
# ---------------------------------------------------------------------------------------------


def _hysteresis(st, i, new_state, now, time_from_false):
    """systemlib::Hysteresis on ``st[i:i+3]`` = (state, requested, since): the state turns true
    only after the request has held for ``time_from_false``; it turns false at once
    (time_from_true = 0, as the land detector)."""
    if new_state == (st[i] != 0.0):
        st[i + 1] = 1.0 if new_state else 0.0
        return
    if new_state != (st[i + 1] != 0.0):
        st[i + 1] = 1.0 if new_state else 0.0
        st[i + 2] = now
    if not new_state or now - st[i + 2] >= time_from_false:
        st[i] = 1.0 if new_state else 0.0


#: The parameters of :func:`_land_detect`, in the order it reads them from its array.
_LAND_PARAMS = ("LNDMC_TRIG_TIME", "MPC_THR_MIN", "MPC_THR_HOVER", "LNDMC_Z_VEL_MAX", "LNDMC_XY_VEL_MAX",
                "LNDMC_ROT_MAX")
#: LandDetector state: time [0], then (state, requested, since) of ground contact [1:4], maybe
#: landed [4:7] and landed [7:10]
_LD_N = 10


class LandDetector:
    """PX4 ``MulticopterLandDetector`` (land_detector/MulticopterLandDetector.cpp) with the
    hysteresis of LandDetector.cpp; three states, each ``LNDMC_TRIG_TIME / 3`` after the previous:

    * ground contact: armed, close to the ground (height < 1 m if known), low thrust
      (``<= MPC_THR_MIN + 0.3 (MPC_THR_HOVER - MPC_THR_MIN)``), no vertical movement
      (``|vz| <= LNDMC_Z_VEL_MAX``, x2.5 once maybe landed), no horizontal movement
      (``|v_xy| <= LNDMC_XY_VEL_MAX``);
    * maybe landed: minimal thrust (``<= MPC_THR_MIN + 0.1 (MPC_THR_HOVER - MPC_THR_MIN)``), no
      roll/pitch rotation (``|(p, q)| <= LNDMC_ROT_MAX``, x2.5 once maybe landed) and ground contact;
    * landed: maybe landed.

    Disarmed, all criteria hold (PX4: "when not armed, consider landed"). Any failing criterion
    leaves the state at once. Simplifications: no free-fall detection (no accelerometer input),
    no "commanded descent" requirement on ground contact (no trajectory setpoint input), no
    hover-thrust-estimator relaxation; ``height_above_ground_m`` NaN skips the close-to-ground check.

    The state (time, and the three hysteresis' state / requested / since) is a small float
    array, so that :class:`InnerLoop` can run :func:`_land_detect` in its compiled call.
    """

    def __init__(self, params: Mapping[str, float], state: np.ndarray | None = None) -> None:
        self._params = params
        self._par = _ParamVector(params, _LAND_PARAMS)
        self._st = np.zeros(_LD_N) if state is None else state
        self.reset(landed=True)

    def reset(self, landed: bool = True) -> None:
        st = self._st
        st.fill(1.0 if landed else 0.0)
        st[0] = st[3] = st[6] = st[9] = 0.0

    @property
    def landed(self) -> bool:
        return bool(self._st[7])

    @property
    def ground_contact(self) -> bool:
        return bool(self._st[1])

    @property
    def maybe_landed(self) -> bool:
        return bool(self._st[4])

    def update(self, dt_s, armed, thrust_norm_sp, vel_ned, rates_frd, height_above_ground_m,
               vz_sp_ned: float = NAN) -> bool:
        """Advance by ``dt_s``; returns (and stores in ``landed``) the landed state.

        ``vz_sp_ned``: the vertical velocity setpoint, if any. As PX4's ``_in_descend``, a
        descent commanded faster than 1.1 LNDMC_Z_VEL_MAX that does not move the vehicle is a
        ground contact even before the thrust has dropped ("hit ground").
        """
        if not armed:
            return _land_detect_disarmed(self._st, self._par.values(), float(dt_s))
        vx, vy, vz = vel_ned
        return _land_detect(self._st, self._par.values(), float(dt_s), True, float(thrust_norm_sp),
                            float(vx), float(vy), float(vz), float(rates_frd[0]), float(rates_frd[1]),
                            float(height_above_ground_m), float(vz_sp_ned))


def _land_detect(st, par, dt_s, armed, thrust_norm_sp, vx, vy, vz, rp, rq, height_above_ground_m, vz_sp_ned):
    """:meth:`LandDetector.update` on the state ``st`` (updated) and the parameters ``par``
    (:data:`_LAND_PARAMS`); returns the landed state."""
    st[0] += dt_s if dt_s > 0.0 else 0.0
    now = st[0]
    t_hyst = par[0] / 3.0
    thr_min, thr_hover = par[1], par[2]
    maybe = st[4] != 0.0
    gc = ml = True
    if armed:
        # _get_ground_contact_state
        vz_max = par[3] * (2.5 if maybe else 1.0)
        vertical = not abs(vz) <= vz_max  # NaN velocity counts as movement
        horizontal = vx * vx + vy * vy > par[4] ** 2
        low_thrust = thrust_norm_sp <= thr_min + (thr_hover - thr_min) * 0.3
        close = (height_above_ground_m < DIST_FROM_GROUND_THRESHOLD
                 if _isfinite(height_above_ground_m) else True)
        in_descend = _isfinite(vz_sp_ned) and vz_sp_ned >= 1.1 * par[3]
        gc = close and (low_thrust or in_descend) and not horizontal and not vertical
    _hysteresis(st, 1, gc, now, t_hyst)
    if armed:
        # _get_maybe_landed_state
        rot_max = par[5] * _D2R * (2.5 if maybe else 1.0)
        ml = (thrust_norm_sp <= thr_min + (thr_hover - thr_min) * 0.1
              and rp * rp + rq * rq <= rot_max * rot_max
              and st[1] != 0.0)
    _hysteresis(st, 4, ml, now, t_hyst)
    # _get_landed_state
    _hysteresis(st, 7, True if not armed else st[4] != 0.0, now, t_hyst)
    return bool(st[7] != 0.0)


def _land_detect_disarmed(st, par, dt_s):
    """:func:`_land_detect` disarmed: it reads no input but the time step."""
    return _land_detect(st, par, dt_s, False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, NAN, NAN)


# ---------------------------------------------------------------------------------------------
# Rate control + allocation + land detection, one compiled call per control step
# ---------------------------------------------------------------------------------------------

#: The parameters of :func:`_attitude_rate_sp`, in the order of its arguments.
_ATT_PARAMS = ("MC_YAW_WEIGHT", "MC_YAW_P", "MC_ROLL_P", "MC_PITCH_P", "MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX",
               "MC_YAWRATE_MAX")
#: Where each controller's state sits in :attr:`InnerLoop.state`, and its parameters in the
#: parameter vector (rate control, MC_AIRMODE, land detector, attitude control, then the
#: allocator's constants).
_IL_RC, _IL_AL, _IL_LD, _IL_N = 0, _RC_N, _RC_N + _AL_N, _RC_N + _AL_N + _LD_N
_IP_AIRMODE = len(_RATE_PARAMS)
_IP_LD = _IP_AIRMODE + 1
_IP_ATT = _IP_LD + len(_LAND_PARAMS)
_IP_AL = _IP_ATT + len(_ATT_PARAMS)


class InnerLoop:
    """The per-step chain of the armed vehicle below the setpoints: :class:`AttitudeControl`
    (unless a body-rate setpoint is given) -> :class:`RateControl` -> :class:`ControlAllocator`
    -> :class:`LandDetector`, in one compiled call.

    Each controller is a numba kernel on a few floats; called one by one from Python, the
    boxing of their arguments and the parameter reads cost more than their bodies. Here their
    states are views into one array (:attr:`state`) and their parameters one vector (read
    again only after a ParamStore change, see :class:`_ParamVector`), so a control step is one
    crossing. The objects stay usable on their own (same state): the autopilot runs the land
    detector alone while disarmed, and reads its and the rate controller's state.
    """

    def __init__(self, vehicle: QuadrotorParams, params: Mapping[str, float]) -> None:
        self.state = np.zeros(_IL_N)
        self.attitude_control = AttitudeControl(params)
        self.rate_control = RateControl(params, self.state[_IL_RC:_IL_AL])
        self.allocator = ControlAllocator(vehicle, params, self.state[_IL_AL:_IL_LD])
        self.land_detector = LandDetector(params, self.state[_IL_LD:_IL_N])
        self._par = _ParamVector(params, _RATE_PARAMS + ("MC_AIRMODE",) + _LAND_PARAMS + _ATT_PARAMS,
                                 tail=self.allocator.constants)

    def step(self, dt_s: float, q_ned_frd, rates_frd, q_sp_ned_frd, yawspeed_ff_rad_s: float, rates_sp_frd,
             thrust_norm: float, landed: bool, vel_ned, height_above_ground_m: float, vz_sp_ned: float = NAN):
        """One control step; returns ``((F1..F4), landed, rates_sp)``:

        ``rates_sp = AttitudeControl.update(q_ned_frd, q_sp_ned_frd, yawspeed_ff_rad_s)`` if
        ``q_sp_ned_frd`` is not None, else ``rates_sp_frd``, non-finite components zeroed;
        ``RateControl.update(dt_s, rates_frd, rates_sp, landed, <last saturation>)``; its torque
        and ``thrust_norm`` to ``ControlAllocator.allocate``; then ``LandDetector.update(dt_s,
        True, thrust_norm, vel_ned, rates_frd, height_above_ground_m, vz_sp_ned)``.
        """
        qw, qx, qy, qz = q_ned_frd
        r0, r1, r2 = rates_frd
        if q_sp_ned_frd is None:
            use_att = False
            dw = dx = dy = dz = 0.0
            s0, s1, s2 = rates_sp_frd
        else:
            use_att = True
            dw, dx, dy, dz = q_sp_ned_frd
            s0 = s1 = s2 = 0.0
        vx, vy, vz = vel_ned
        f0, f1, f2, f3, landed, s0, s1, s2 = _inner_loop(
            self.state, self._par.values(), dt_s, qw, qx, qy, qz, r0, r1, r2, use_att, dw, dx, dy, dz,
            yawspeed_ff_rad_s, s0, s1, s2, thrust_norm, landed, vx, vy, vz, height_above_ground_m, vz_sp_ned)
        return (f0, f1, f2, f3), landed, (s0, s1, s2)


def _inner_loop(st, par, dt_s, qw, qx, qy, qz, r0, r1, r2, use_att, dw, dx, dy, dz, yawspeed_ff, s0, s1, s2,
                thrust_norm, landed, vx, vy, vz, height, vz_sp):
    """:meth:`InnerLoop.step` on the state array and the parameter vector."""
    if use_att:
        pa = par[_IP_ATT:_IP_AL]
        s0, s1, s2 = _attitude_rate_sp(qw, qx, qy, qz, dw, dx, dy, dz, yawspeed_ff,
                                       pa[0], pa[1], pa[2], pa[3], pa[4], pa[5], pa[6])
    s0 = s0 if _isfinite(s0) else 0.0
    s1 = s1 if _isfinite(s1) else 0.0
    s2 = s2 if _isfinite(s2) else 0.0
    al = st[_IL_AL:_IL_LD]
    u0, u1, u2 = _rate_control_step(st[_IL_RC:_IL_AL], par[0:_IP_AIRMODE], dt_s, r0, r1, r2, s0, s1, s2, landed,
                                    al[7] != 0.0, al[8] != 0.0, al[9] != 0.0)
    f0, f1, f2, f3, _, _, _ = _allocate(par[_IP_AL:], al, thrust_norm, u0, u1, u2, par[_IP_AIRMODE])
    landed = _land_detect(st[_IL_LD:_IL_N], par[_IP_LD:_IP_ATT], dt_s, True, thrust_norm, vx, vy, vz, r0, r1,
                          height, vz_sp)
    return f0, f1, f2, f3, landed, s0, s1, s2


# ---------------------------------------------------------------------------------------------
# Compiled kernels
# ---------------------------------------------------------------------------------------------
# As sitl/world/physics.py: the scalar kernels above are compiled by numba unless MAVQUAD_NO_JIT=1
# asks for plain Python. IEEE arithmetic without fast-math, and the same libm: a flight is the
# same to the bit either way.

if os.environ.get("MAVQUAD_NO_JIT", "") in ("", "0"):
    import numba

    _quaternion_multiply = numba.njit(cache=True)(quaternion_multiply)
    _quaternion_conjugate = numba.njit(cache=True)(quaternion_conjugate)
    _quat_from_two_vectors = numba.njit(cache=True)(_quat_from_two_vectors)
    _attitude_rate_sp = numba.njit(cache=True)(_attitude_rate_sp)
    _rate_pid = numba.njit(cache=True)(_rate_pid)
    _rate_control = numba.njit(cache=True)(_rate_control)
    _rate_control_step = numba.njit(cache=True)(_rate_control_step)
    _mixer_wrench = numba.njit(cache=True)(mixer_wrench)
    _body_flu_to_frd = numba.njit(cache=True)(body_flu_to_frd)
    _desaturation_gain = numba.njit(cache=True)(_desaturation_gain)
    _desaturate = numba.njit(cache=True)(_desaturate)
    _allocate = numba.njit(cache=True)(_allocate)
    _hysteresis = numba.njit(cache=True)(_hysteresis)
    _land_detect = numba.njit(cache=True)(_land_detect)
    _land_detect_disarmed = numba.njit(cache=True)(_land_detect_disarmed)
    _inner_loop = numba.njit(cache=True)(_inner_loop)
