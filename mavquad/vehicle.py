"""The thesis quadrotor: parameters (spec §2.8), the '+' mixer (eqs 3–5) and its inverse (M3).

Motor layout (spec §2.1, A-2): motor 1 on the +x_B arm, motor 2 on −y_B, motor 3 on −x_B,
motor 4 on +y_B; motors 2 and 4 spin clockwise seen from above, 1 and 3 counter-clockwise.
Every function here works on Python floats or on numpy arrays of shape ``(N,)`` alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace


@dataclass(frozen=True)
class QuadrotorParams:
    """Vehicle constants, SI units. Defaults are the thesis's Tables 1–3 (spec §2.8).

    ``thrust_to_weight`` sets the maximum rotor speed: all four motors at
    ``rotor_speed_max_rad_s`` give ``thrust_to_weight * m * g``. The minimum rotor speed
    is 0 (motors do not reverse).
    """

    mass_kg: float = 1.08
    arm_length_m: float = 0.12
    Ixx_kg_m2: float = 0.0311
    Iyy_kg_m2: float = 0.0311
    Izz_kg_m2: float = 0.0622
    kf_N_s2: float = 2.2e-4  # F_i = kf * w_i^2, w in rad/s
    km_N_m_s2: float = 5.4e-6  # M_i = km * w_i^2
    g_m_s2: float = 9.81
    thrust_to_weight: float = 2.0
    motor_time_constant_s: float = 0.0  # first-order rotor-speed lag; 0 = ideal (thesis)
    name: str = field(default="thesis", compare=False)

    def __post_init__(self) -> None:
        for f in ("mass_kg", "arm_length_m", "Ixx_kg_m2", "Iyy_kg_m2", "Izz_kg_m2",
                  "kf_N_s2", "km_N_m_s2", "g_m_s2", "thrust_to_weight"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"vehicle parameter {f} must be a positive finite number, got {v!r}")
        t = self.motor_time_constant_s
        if not (isinstance(t, (int, float)) and math.isfinite(t) and t >= 0):
            raise ValueError(f"vehicle parameter motor_time_constant_s must be >= 0, got {t!r}")

    # Derived quantities (computed, never stored, so they cannot disagree with the fields).
    @property
    def yaw_moment_ratio_m(self) -> float:
        """c = km / kf [m], eq (5)."""
        return self.km_N_m_s2 / self.kf_N_s2

    @property
    def weight_N(self) -> float:
        return self.mass_kg * self.g_m_s2

    @property
    def hover_force_per_motor_N(self) -> float:
        return self.weight_N / 4.0

    @property
    def motor_force_max_N(self) -> float:
        return self.thrust_to_weight * self.weight_N / 4.0

    @property
    def thrust_max_N(self) -> float:
        return 4.0 * self.motor_force_max_N

    @property
    def rotor_speed_max_rad_s(self) -> float:
        return math.sqrt(self.motor_force_max_N / self.kf_N_s2)

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        return math.sqrt(self.hover_force_per_motor_N / self.kf_N_s2)

    @property
    def hover_thrust_norm(self) -> float:
        """Normalized collective thrust that hovers this vehicle (PX4's MPC_THR_HOVER)."""
        return 1.0 / self.thrust_to_weight

    def with_rotor_speed_max(self, rotor_speed_max_rad_s: float) -> "QuadrotorParams":
        """The same vehicle with its motor limit given as a maximum rotor speed."""
        f_max = self.kf_N_s2 * rotor_speed_max_rad_s**2
        return replace(self, thrust_to_weight=4.0 * f_max / self.weight_N)


THESIS_QUADROTOR = QuadrotorParams()


def wrench_from_motor_forces(params: QuadrotorParams, f1, f2, f3, f4):
    """Collective thrust and body torques from the four motor forces, eqs (3)–(5).

    Returns ``(T, U_phi, U_theta, U_psi)`` in N and N·m (FLU body frame).
    """
    return mixer_wrench(params.arm_length_m, params.km_N_m_s2 / params.kf_N_s2, f1, f2, f3, f4)


def mixer_wrench(arm_length_m, yaw_moment_ratio_m, f1, f2, f3, f4):
    """Eqs (3)–(5) on plain numbers: ``(T, U_phi, U_theta, U_psi)`` from the motor forces.

    Parameter-object-free so the compiled physics kernel can use the very same lines.
    """
    thrust = f1 + f2 + f3 + f4
    u_phi = (f4 - f2) * arm_length_m  # (3)
    u_theta = (f3 - f1) * arm_length_m  # (4)
    u_psi = yaw_moment_ratio_m * (f2 + f4 - f1 - f3)  # (5)
    return thrust, u_phi, u_theta, u_psi


def motor_forces_from_wrench(params: QuadrotorParams, thrust, u_phi, u_theta, u_psi):
    """The exact inverse of eqs (3)–(5), spec (M3): motor forces ``(F1, F2, F3, F4)`` in N.

    Unclipped: with ideal actuators a force may come out negative (the thesis allows it).
    """
    l = params.arm_length_m
    c = params.km_N_m_s2 / params.kf_N_s2
    t4 = thrust * 0.25
    a_theta = u_theta / (2.0 * l)
    a_phi = u_phi / (2.0 * l)
    a_psi = u_psi / (4.0 * c)
    return (t4 - a_theta - a_psi, t4 - a_phi + a_psi, t4 + a_theta - a_psi, t4 + a_phi + a_psi)


def rotor_speed_from_force(params: QuadrotorParams, force_N, xp=None):
    """w_i = sqrt(max(F_i, 0) / kf) in rad/s (spec M3, for plots of motor speed)."""
    from mavquad._xp import backend

    xp = xp or backend(force_N)
    return xp.sqrt(xp.maximum(force_N, 0.0) / params.kf_N_s2)


def thrust_to_norm(params: QuadrotorParams, thrust_N):
    """Collective thrust in N -> PX4-style normalized thrust (0..1 = zero..all motors at max).

    Linear: the built-in SITL's mixer inverts its motor curve as PX4 does with a matched
    THR_MDL_FAC, so normalized thrust is proportional to thrust. Not clipped.
    """
    return thrust_N / params.thrust_max_N


def norm_to_thrust(params: QuadrotorParams, thrust_norm):
    """PX4-style normalized collective thrust -> N for this vehicle (inverse of thrust_to_norm)."""
    return thrust_norm * params.thrust_max_N


#: PX4's PWM output range for armed motors (PWM_MAIN_MINn / PWM_MAIN_MAXn defaults) and the
#: disarmed value (PWM_MAIN_DISn) [µs], as reported in SERVO_OUTPUT_RAW.
PWM_MIN_US, PWM_MAX_US, PWM_DISARMED_US = 1000, 2000, 900


def pwm_from_motor_force(params: QuadrotorParams, force_N: float) -> int:
    """Motor force [N] -> PWM [µs] in [PWM_MIN_US, PWM_MAX_US]: output proportional to thrust,
    which is what PX4 outputs with a matched THR_MDL_FAC (see thrust_to_norm)."""
    u = min(max(force_N / params.motor_force_max_N, 0.0), 1.0)
    return int(round(PWM_MIN_US + u * (PWM_MAX_US - PWM_MIN_US)))


def motor_force_from_pwm(params: QuadrotorParams, pwm_us: float) -> float:
    """Inverse of pwm_from_motor_force; a disarmed or idle output (<= PWM_MIN_US) is 0 N."""
    u = min(max((pwm_us - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US), 0.0), 1.0)
    return u * params.motor_force_max_N
