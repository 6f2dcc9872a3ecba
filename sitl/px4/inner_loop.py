"""The per-step chain of the armed vehicle below the setpoints, as PX4's uORB chains its
modules: :mod:`~sitl.px4.mc_att_control` (unless a body-rate setpoint is given) ->
:mod:`~sitl.px4.mc_rate_control` -> :mod:`~sitl.px4.control_allocator` ->
:mod:`~sitl.px4.land_detector`, in one compiled call per control step (250 Hz).

PX4 has no such module: each of its modules runs on its own uORB topic. Here a call into numba
costs about a microsecond of argument boxing, as much as a controller's body, so
:class:`InnerLoop` keeps the four controllers' states in one array and their parameters in one
vector and crosses into compiled code once per step (``MAVQUAD_NO_JIT=1``: Python,
bit-identical).
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from mavquad import _jit
from mavquad.vehicle import QuadrotorParams
from sitl.px4.control_allocator import _AL_N, ControlAllocator, _allocate
from sitl.px4.land_detector import _LAND_PARAMS, _LD_N, LandDetector, _land_detect
from sitl.px4.mc_att_control import _ATT_PARAMS, AttitudeControl, _attitude_rate_sp
from sitl.px4.mc_rate_control import _RATE_PARAMS, _RC_N, RateControl, _rate_control_step
from sitl.px4.parameters import ParamVector

NAN = float("nan")
_isfinite = math.isfinite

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
    again only after a ParamStore change, see :class:`ParamVector`), so a control step is one
    crossing. The objects stay usable on their own (same state): the autopilot runs the land
    detector alone while disarmed, and reads its and the rate controller's state.
    """

    def __init__(self, vehicle: QuadrotorParams, params: Mapping[str, float]) -> None:
        self.state = np.zeros(_IL_N)
        self.attitude_control = AttitudeControl(params)
        self.rate_control = RateControl(params, self.state[_IL_RC:_IL_AL])
        self.allocator = ControlAllocator(vehicle, params, self.state[_IL_AL:_IL_LD])
        self.land_detector = LandDetector(params, self.state[_IL_LD:_IL_N])
        self._par = ParamVector(params, _RATE_PARAMS + ("MC_AIRMODE",) + _LAND_PARAMS + _ATT_PARAMS,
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

if _jit.ENABLED:
    import numba

    _inner_loop = numba.njit(cache=True)(_inner_loop)
