"""Shared controller types (DESIGN.md, the controller contract).

A controller is an object with ``reset(state, t)`` and ``update(t, state, reference)``;
``update`` is a pure function of its inputs and the controller's own memory. All values are
in the thesis frame (ENU world, FLU body), SI units. Every scalar in these types is a
Python float for one vehicle or a numpy array of shape ``(N,)`` for a batch.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Protocol, Tuple

Vec3 = Tuple[float, float, float]
Quat = Tuple[float, float, float, float]

ZERO3: Vec3 = (0.0, 0.0, 0.0)


class State(NamedTuple):
    """What the controller knows of the vehicle at time ``t_s``."""

    t_s: float
    position_m: Vec3
    velocity_m_s: Vec3
    attitude_q: Quat  # (w, x, y, z), body FLU -> world ENU
    euler_rad: Vec3  # ZYX (phi, theta, psi), consistent with attitude_q
    body_rates_rad_s: Vec3  # (p, q, r) about the body axes
    acceleration_m_s2: Optional[Vec3] = None  # world frame, where measured or modelled
    angular_acceleration_rad_s2: Optional[Vec3] = None  # body frame, where estimated


class Reference(NamedTuple):
    """A waypoint or trajectory sample; the thesis flies steps (velocity, acceleration, jerk 0).
    The jerk is the HOSMC's Vxddot_des, Vyddot_des, Vzddot_des ((15), (18), (20))."""

    position_m: Vec3
    velocity_m_s: Vec3 = ZERO3
    acceleration_m_s2: Vec3 = ZERO3
    yaw_rad: float = 0.0
    jerk_m_s3: Vec3 = ZERO3


class Wrench(NamedTuple):
    """The thesis's own outputs (direct mode): collective thrust and body torques."""

    thrust_N: float
    torque_Nm: Vec3  # (U_phi, U_theta, U_psi)


class AttitudeTarget(NamedTuple):
    """What goes over MAVLink: thrust, attitude and body-rate feed-forward (thesis frame)."""

    thrust_N: float
    attitude_q: Quat
    body_rates_ff_rad_s: Vec3 = ZERO3


class Controller(Protocol):
    """The contract every controller in ``mavquad.control`` implements."""

    name: str
    interfaces: Tuple[str, ...]  # which of "direct", "attitude", "rates", "position" it supports
    # Optional: State fields it reads beyond position, velocity, attitude and body rates
    # ("acceleration", "angular_acceleration"); the bridge refuses to start without them.
    telemetry_needs: Tuple[str, ...]

    def reset(self, state: State, t: float) -> None: ...

    def update(self, t: float, state: State, reference: Reference) -> Wrench: ...
