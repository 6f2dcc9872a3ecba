"""Setpoints for the wire: the controllers' outputs (thesis frame, newtons) -> MAVLink fields.

The one place that decides what a SET_ATTITUDE_TARGET (and, for the autopilot's own position
controller, a SET_POSITION_TARGET_LOCAL_NED) carries, and that guarantees it never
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
from mavquad.frames import (body_rates_flu_to_frd, position_enu_to_ned, quaternion_enu_flu_to_ned_frd,
                            quaternion_normalize, vector_enu_to_ned, yaw_enu_to_ned)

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


# ---------------------------------------------------------------------------------------------
# SET_POSITION_TARGET_LOCAL_NED: the autopilot's own position controller (interface "position")
# ---------------------------------------------------------------------------------------------

#: POSITION_TARGET_TYPEMASK bits: yaw rate ignored (2048), everything else flown: position,
#: velocity and acceleration feed-forward, yaw. In PX4's PositionControl (_positionControl,
#: _velocityControl: _addIfNotNanVector) a NaN (ignored) feed-forward takes the loop's own term and
#: a zero one adds nothing, so the zeros of a waypoint fly as ignoring them would; ArduCopter's
#: GUIDED takes position + velocity + acceleration as one kinematic target (a position alone it
#: flies as a waypoint of its own path planner).
POSITION_MASK = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
VELOCITY_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                   | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
ACCELERATION_IGNORE = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                       | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
POSITION_FRAME = mavlink.MAV_FRAME_LOCAL_NED


class PositionTargetFields(NamedTuple):
    type_mask: int
    coordinate_frame: int  # MAV_FRAME_LOCAL_NED
    position_ned_m: tuple  # absolute LOCAL_NED (x north, y east, z down)
    velocity_ned_m_s: tuple
    acceleration_ned_m_s2: tuple
    yaw_rad: float  # from north, clockwise
    yaw_rate_rad_s: float  # ignored (POSITION_MASK): always 0.0 on the wire, never a NaN


def position_setpoint(reference, origin_enu, ignore_zero_feedforward: bool = False) -> PositionTargetFields:
    """The SET_POSITION_TARGET_LOCAL_NED fields (MAV_FRAME_LOCAL_NED) for a thesis-frame ``Reference``.

    ``reference.position_m`` is relative to ``origin_enu``, the vehicle's local position (ENU,
    the autopilot's LOCAL_NED origin) where offboard control began: the target is
    ``position_enu_to_ned(origin_enu + position_m)``, velocity and acceleration feed-forward
    converted as free vectors, the thesis heading as a MAVLink yaw. Type mask POSITION_MASK;
    with ``ignore_zero_feedforward`` a velocity or acceleration that is exactly zero is marked
    ignored instead of sent. Any non-finite input is a SetpointError: nothing with a NaN goes
    on the wire (the mask, not a NaN, says what is ignored).
    """
    pos = tuple(reference.position_m)
    vel = tuple(reference.velocity_m_s)
    acc = tuple(reference.acceleration_m_s2)
    origin = tuple(origin_enu)
    yaw = reference.yaw_rad
    for name, v in (("position_m", pos), ("velocity_m_s", vel), ("acceleration_m_s2", acc), ("origin_enu", origin)):
        if len(v) != 3 or not all(_isfinite(x) for x in v):
            raise SetpointError(f"position target {name} not three finite numbers: {v!r}")
    if not _isfinite(yaw):
        raise SetpointError(f"position target yaw_rad not finite: {yaw!r}")
    mask = POSITION_MASK
    if ignore_zero_feedforward:
        if vel == (0.0, 0.0, 0.0):
            mask |= VELOCITY_IGNORE
        if acc == (0.0, 0.0, 0.0):
            mask |= ACCELERATION_IGNORE
    position_ned = position_enu_to_ned(origin[0] + pos[0], origin[1] + pos[1], origin[2] + pos[2])
    return PositionTargetFields(mask, POSITION_FRAME, position_ned, vector_enu_to_ned(*vel), vector_enu_to_ned(*acc),
                                yaw_enu_to_ned(yaw), 0.0)
