"""PX4's control allocator: control_allocator ``ControlAllocationSequentialDesaturation.cpp`` for
the thesis '+' quadrotor: normalized thrust + torque (from
:class:`sitl.px4.mc_rate_control.RateControl`) -> four motor forces, desaturating roll/pitch
first, then yaw; the saturation flags go back to the rate controller's anti-windup.

The only frame change in the emulated autopilot is here: the FRD torque handed to the thesis
mixer, through :func:`mavquad.frames.body_frd_to_flu`. ``MC_AIRMODE`` is defined in
:mod:`sitl.px4.parameters`. :func:`_allocate` is compiled by numba (``MAVQUAD_NO_JIT=1``: Python).
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from mavquad import _jit
from mavquad.frames import body_flu_to_frd, body_frd_to_flu
from mavquad.vehicle import QuadrotorParams, mixer_wrench, motor_forces_from_wrench

_isfinite = math.isfinite
# the mixer and the frame change as the compiled kernel calls them (compiled too: see the end)
_mixer_wrench = mixer_wrench
_body_flu_to_frd = body_flu_to_frd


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
# Compiled kernels
# ---------------------------------------------------------------------------------------------
# As sitl/world/physics.py: the scalar kernels above are compiled by numba unless MAVQUAD_NO_JIT=1
# asks for plain Python. IEEE arithmetic without fast-math, and the same libm: a flight is the
# same to the bit either way.

if _jit.ENABLED:
    import numba

    _mixer_wrench = numba.njit(cache=True)(mixer_wrench)
    _body_flu_to_frd = numba.njit(cache=True)(body_flu_to_frd)
    _desaturation_gain = numba.njit(cache=True)(_desaturation_gain)
    _desaturate = numba.njit(cache=True)(_desaturate)
    _allocate = numba.njit(cache=True)(_allocate)
