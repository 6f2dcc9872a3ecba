"""PX4's position controller: ``PositionControl`` (mc_pos_control/PositionControl/PositionControl.cpp,
with :mod:`sitl.px4.control_math`): position P -> velocity PID (hover-thrust scaled) ->
acceleration -> thrust vector -> attitude setpoint for :mod:`sitl.px4.mc_att_control`.

Frames are PX4's: LOCAL_NED (x north, y east, z down), body FRD, quaternions ``(w, x, y, z)``.
Parameters (``MPC_*``) are defined in :mod:`sitl.px4.parameters` and read at every update, so a
PARAM_SET takes effect at the next control step. Plain Python on floats (it runs at the
decimated position rate of :mod:`sitl.px4.commander`).
"""

from __future__ import annotations

import math
from typing import Mapping

from sitl.px4.control_math import _add_if_not_nan, _constrain, bodyz_to_attitude, constrain_xy, limit_tilt

NAN = float("nan")
#: PX4's CONSTANTS_ONE_G (geo.h). The position controller scales thrust by hover_thrust / g.
CONSTANTS_ONE_G = 9.80665

_isfinite = math.isfinite
_sqrt = math.sqrt
_D2R = math.pi / 180.0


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
