"""PX4's rate controller: ``RateControl`` (src/lib/rate_control/rate_control.cpp) as
mc_rate_control (MulticopterRateControl) runs it: PID on the body-rate error, D on the
(low-passed) derivative of the *measured* rate, integrator limits and anti-windup (landed /
allocator saturation).

Frames are PX4's (body FRD); the output is normalized torque, the contract with
:class:`sitl.px4.control_allocator.ControlAllocator`. Parameters (``MC_*RATE_*``,
``IMU_DGYRO_CUTOFF``) are defined in :mod:`sitl.px4.parameters`, read through a
:class:`~sitl.px4.parameters.ParamVector` (again only after a PARAM_SET). The kernels are
compiled by numba (``MAVQUAD_NO_JIT=1``: Python, bit-identical).
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from sitl.px4.parameters import ParamVector
from mavquad import _jit

_TWO_PI = 2.0 * math.pi

_I_FACTOR_RATE = math.radians(400.0)  # rate_control.cpp: I-gain reduction for large rate errors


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
        self._par = ParamVector(params, _RATE_PARAMS)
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
# Compiled kernels
# ---------------------------------------------------------------------------------------------
# As sitl/world/physics.py: the scalar kernels above are compiled by numba unless MAVQUAD_NO_JIT=1
# asks for plain Python. IEEE arithmetic without fast-math, and the same libm: a flight is the
# same to the bit either way.

if _jit.ENABLED:
    import numba

    _rate_pid = numba.njit(cache=True)(_rate_pid)
    _rate_control = numba.njit(cache=True)(_rate_control)
    _rate_control_step = numba.njit(cache=True)(_rate_control_step)
