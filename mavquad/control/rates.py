"""The ``rates`` interface: a controller's torque as a body-rate setpoint (DESIGN.md, mode 3).

Over MAVLink an autopilot takes body rates, not torques. Its rate loop makes the body rates
follow a setpoint roughly as a first-order system, dw/dt ≈ K (w_sp − w) with K its
closed-loop bandwidth. To get the angular acceleration the thesis torque asks for,
alpha = I⁻¹ (tau − w × I w) (eq 2), the setpoint is therefore w_sp = w + alpha / K.
``rate_loop_bandwidth_rad_s`` is that model's one constant: the built-in SITL's rate loop
(MC_ROLLRATE_P 1.2 on the thesis vehicle) crosses over near 25 rad/s; set it for the
autopilot flown. Pure function, thesis frame (FLU body rates, N·m).
"""

from __future__ import annotations

from mavquad.vehicle import QuadrotorParams

DEFAULT_RATE_LOOP_BANDWIDTH_RAD_S = 25.0


def rate_setpoint_from_torque(params: QuadrotorParams, body_rates_rad_s, torque_Nm,
                              rate_loop_bandwidth_rad_s: float = DEFAULT_RATE_LOOP_BANDWIDTH_RAD_S) -> tuple:
    """Body-rate setpoint (FLU, rad/s) that makes a first-order rate loop produce ``torque_Nm``."""
    p, q, r = body_rates_rad_s
    ix, iy, iz = params.Ixx_kg_m2, params.Iyy_kg_m2, params.Izz_kg_m2
    tx, ty, tz = torque_Nm
    # eq (2): I w_dot = tau - w x (I w)
    ax = (tx - (q * iz * r - r * iy * q)) / ix
    ay = (ty - (r * ix * p - p * iz * r)) / iy
    az = (tz - (p * iy * q - q * ix * p)) / iz
    k = rate_loop_bandwidth_rad_s
    return p + ax / k, q + ay / k, r + az / k
