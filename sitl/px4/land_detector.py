"""PX4's land detector: land_detector ``MulticopterLandDetector.cpp`` (+ ``LandDetector.cpp``
hysteresis): ground contact -> maybe landed -> landed, each ``LNDMC_TRIG_TIME / 3`` after the
previous.

Inputs are in PX4's frames (LOCAL_NED velocity, body FRD rates). Parameters (``LNDMC_*``,
``MPC_THR_MIN``, ``MPC_THR_HOVER``) are defined in :mod:`sitl.px4.parameters`, read through a
:class:`~sitl.px4.parameters.ParamVector`. The kernels are compiled by numba
(``MAVQUAD_NO_JIT=1``: Python, bit-identical).
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from sitl.px4.parameters import ParamVector
from mavquad import _jit

NAN = float("nan")
#: MulticopterLandDetector: "close to ground" when the distance to the ground is below this [m].
DIST_FROM_GROUND_THRESHOLD = 1.0

_isfinite = math.isfinite
_D2R = math.pi / 180.0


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
        self._par = ParamVector(params, _LAND_PARAMS)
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
# Compiled kernels
# ---------------------------------------------------------------------------------------------
# As sitl/world/physics.py: the scalar kernels above are compiled by numba unless MAVQUAD_NO_JIT=1
# asks for plain Python. IEEE arithmetic without fast-math, and the same libm: a flight is the
# same to the bit either way.

if _jit.ENABLED:
    import numba

    _hysteresis = numba.njit(cache=True)(_hysteresis)
    _land_detect = numba.njit(cache=True)(_land_detect)
    _land_detect_disarmed = numba.njit(cache=True)(_land_detect_disarmed)
