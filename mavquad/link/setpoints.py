"""Setpoints for the wire: the controllers' outputs (thesis frame, newtons) -> MAVLink fields.

The one place that decides what a SET_ATTITUDE_TARGET carries, and that guarantees it never
carries a NaN, an unnormalised quaternion or a thrust outside 0..1 (issue #4): invalid input
raises ``SetpointError`` so the caller can hand control back instead of sending garbage.

PX4 semantics (``protocol/PX4_OFFBOARD.md`` §3.6): ``q`` rotates body FRD into LOCAL_NED,
``thrust`` is normalized collective thrust (0..1, PX4 hover = MPC_THR_HOVER), body rates are
FRD in rad/s; type_mask 7 = attitude (+ thrust), 128 = body rates (+ thrust).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from pymavlink.dialects.v20 import common as mavlink
from mavquad.control.types import AttitudeTarget
from mavquad.frames import body_rates_flu_to_frd, quaternion_enu_flu_to_ned_frd, quaternion_normalize

#: body rates ignored (7): attitude + thrust (MAVSDK's set_attitude)
ATTITUDE_MASK = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                 | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
#: attitude ignored (128): body rates + thrust (MAVSDK's set_attitude_rate)
RATES_MASK = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


_isfinite = math.isfinite


class SetpointError(ValueError):
    """A controller output that must not go on the wire."""


class AttitudeTargetFields(NamedTuple):
    type_mask: int
    q: tuple  # (w, x, y, z) body FRD -> NED
    body_rates_frd: tuple
    thrust: float  # normalized 0..1


def thrust_norm(thrust_N: float, hover_thrust_N: float, hover_thrust_norm: float) -> float:
    """Newtons -> normalized thrust, linear through the hover point (PX4: MPC_THR_HOVER,
    ArduPilot: MOT_THST_HOVER), clipped to [0, 1]."""
    if not (math.isfinite(thrust_N) and hover_thrust_N > 0 and 0 < hover_thrust_norm < 1):
        raise SetpointError(f"thrust {thrust_N!r} N cannot be normalized")
    return min(1.0, max(0.0, thrust_N / hover_thrust_N * hover_thrust_norm))


def attitude_setpoint(target: AttitudeTarget, hover_thrust_N: float, hover_thrust_norm: float,
                      interface: str = "attitude") -> AttitudeTargetFields:
    """The SET_ATTITUDE_TARGET fields for a thesis-frame ``AttitudeTarget``.

    ``interface`` "attitude": quaternion + thrust (the body-rate feed-forward is carried but
    ignored, as MAVSDK does); "rates": body rates + thrust, quaternion ignored (zeros).
    """
    thrust = thrust_norm(target.thrust_N, hover_thrust_N, hover_thrust_norm)
    rates = body_rates_flu_to_frd(*target.body_rates_ff_rad_s)
    if not (_isfinite(rates[0]) and _isfinite(rates[1]) and _isfinite(rates[2])):
        raise SetpointError(f"body rates not finite: {target.body_rates_ff_rad_s!r}")
    if interface == "rates":
        return AttitudeTargetFields(RATES_MASK, (0.0, 0.0, 0.0, 0.0), rates, thrust)
    if interface != "attitude":
        raise SetpointError(f"interface {interface!r} has no SET_ATTITUDE_TARGET form")
    q = quaternion_normalize(*target.attitude_q)
    if q is None:
        raise SetpointError(f"attitude quaternion not usable: {target.attitude_q!r}")
    q_ned = quaternion_normalize(*quaternion_enu_flu_to_ned_frd(*q))
    if q_ned[0] < 0:  # same rotation; w >= 0 keeps logs readable
        q_ned = (-q_ned[0], -q_ned[1], -q_ned[2], -q_ned[3])
    return AttitudeTargetFields(ATTITUDE_MASK, q_ned, rates, thrust)
