"""The ``rates`` interface: a controller's torque as a body-rate setpoint (DESIGN.md, mode 3).

Over MAVLink an autopilot takes body rates, not torques. Its rate loop makes the body rates
follow a setpoint roughly as a first-order system, dw/dt ≈ K (w_sp − w) with K its
closed-loop bandwidth. To get the angular acceleration the thesis torque asks for,
alpha = I⁻¹ (tau − w × I w) (eq 2), the setpoint is therefore w_sp = w + alpha / K.
``rate_loop_bandwidth_rad_s`` is that model's constant, one number or one per axis (roll,
pitch, yaw); set it for the autopilot flown.

The default is the built-in SITL's rate loop on the thesis vehicle (sitl/px4/mc_rate_control.py):
PX4's ``torque = P e − D dw/dt`` in normalised torque (1 = ``l F_max`` N m for roll and
pitch, ``2 c F_max`` for yaw) gives ``alpha = P s e − D s alpha`` with ``s = l F_max / I``
(20.4 /s² per unit for roll and pitch), i.e. ``alpha = P s / (1 + D s) e``: roll and pitch
P 1.2, D 0.01 → K = 24.5 / 1.204 = 20.4 rad/s; yaw P 3, D 0, ``s`` = 4.18 → 12.5 rad/s.
(Until this was measured the model used 25 rad/s on every axis, P s alone: the rate loop then
delivered 0.8 of the roll/pitch and 0.5 of the yaw torque asked for, enough to put the
HOSMC into a limit cycle; docs/design1.md, "Through MAVLink".) Pure function, thesis frame
(FLU body rates, N·m).
"""

from __future__ import annotations

from mavquad.vehicle import QuadrotorParams

#: (roll, pitch, yaw) [rad/s]: the built-in SITL's rate loop on the thesis vehicle (see above).
DEFAULT_RATE_LOOP_BANDWIDTH_RAD_S = (20.4, 20.4, 12.5)


def rate_setpoint_from_torque(params: QuadrotorParams, body_rates_rad_s, torque_Nm,
                              rate_loop_bandwidth_rad_s=DEFAULT_RATE_LOOP_BANDWIDTH_RAD_S) -> tuple:
    """Body-rate setpoint (FLU, rad/s) that makes a first-order rate loop produce ``torque_Nm``;
    ``rate_loop_bandwidth_rad_s``: one K [rad/s] or (K_roll, K_pitch, K_yaw)."""
    p, q, r = body_rates_rad_s
    ix, iy, iz = params.Ixx_kg_m2, params.Iyy_kg_m2, params.Izz_kg_m2
    tx, ty, tz = torque_Nm
    # eq (2): I w_dot = tau - w x (I w)
    ax = (tx - (q * iz * r - r * iy * q)) / ix
    ay = (ty - (r * ix * p - p * iz * r)) / iy
    az = (tz - (p * iy * q - q * ix * p)) / iz
    k = rate_loop_bandwidth_rad_s
    kx, ky, kz = (k, k, k) if isinstance(k, (int, float)) else k
    return p + ax / kx, q + ay / ky, r + az / kz
