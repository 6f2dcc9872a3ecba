"""The thesis quadrotor: parameters (spec §2.8), the '+' mixer (eqs 3–5) and its inverse (M3).

Motor layout (spec §2.1, A-2): motor 1 on the +x_B arm, motor 2 on −y_B, motor 3 on −x_B,
motor 4 on +y_B; motors 2 and 4 spin clockwise seen from above, 1 and 3 counter-clockwise.
Every function here works on Python floats or on numpy arrays of shape ``(N,)`` alike.

``VEHICLE_PRESETS`` names the vehicles a mission can fly (``[vehicle] preset``): the thesis
quadrotor, PX4 v1.15.2's SIH quadrotor and ArduPilot's SITL '+' quadrotor, each as this '+'
model with the numbers of its source (cited field by field). ``PARAM_BOUNDS`` are the
physical ranges every ``QuadrotorParams`` is checked against: wide enough for any real
multirotor from a 20 g micro quad to a 30 kg heavy lifter, narrow enough that a typo
(``mass_kg = 1e-300``) or a vehicle that cannot hover (``thrust_to_weight <= 1``) is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace


#: Physical range of every vehicle parameter ``(low, high)``, SI units; inclusive except the
#: lower bounds in ``_STRICT_LOWER``. Real multirotors span about 20 g (micro quads: Ixx
#: ~1e-5 kg m^2, 3 cm arms) to 30 kg (heavy lifters: Izz ~5 kg m^2, 1 m arms); the bounds
#: leave a margin around that, and admit the thesis, PX4 SIH and ArduPilot SITL presets.
PARAM_BOUNDS = {
    "mass_kg": (0.01, 100.0),
    "arm_length_m": (0.01, 5.0),
    "Ixx_kg_m2": (1e-7, 100.0),
    "Iyy_kg_m2": (1e-7, 100.0),
    "Izz_kg_m2": (1e-7, 100.0),
    "kf_N_s2": (1e-12, 1.0),
    "km_N_m_s2": (1e-15, 1.0),
    "g_m_s2": (1.0, 30.0),
    # A vehicle that cannot hover cannot fly: the motors together must lift more than its weight.
    "thrust_to_weight": (1.0, 50.0),
    "motor_time_constant_s": (0.0, 1.0),  # 0 = ideal motors (the thesis)
}
_STRICT_LOWER = frozenset({"thrust_to_weight"})
_BOUND_REASONS = {"thrust_to_weight": " (all four motors at full thrust must lift more than the weight: "
                                      "a vehicle that cannot hover cannot fly)"}
#: c = km / kf [m], the yaw torque per newton of rotor thrust (eq (5)): real propellers give
#: about 0.005 to 0.06 m.
YAW_MOMENT_RATIO_BOUNDS_M = (1e-4, 1.0)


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
        for f, (lo, hi) in PARAM_BOUNDS.items():
            v = getattr(self, f)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"vehicle parameter {f} must be a finite number, got {v!r}")
            low_ok = v > lo if f in _STRICT_LOWER else v >= lo
            if not (low_ok and v <= hi):
                left = "(" if f in _STRICT_LOWER else "["
                why = _BOUND_REASONS.get(f, "") if v <= lo else ""
                raise ValueError(f"vehicle parameter {f} must be in {left}{lo:g}, {hi:g}], got {v!r}{why}")
        c = self.km_N_m_s2 / self.kf_N_s2
        lo, hi = YAW_MOMENT_RATIO_BOUNDS_M
        if not lo <= c <= hi:
            raise ValueError(f"vehicle parameters km_N_m_s2 / kf_N_s2 (the yaw-moment ratio c, eq (5)) must be in "
                             f"[{lo:g}, {hi:g}] m, got {c:g} m (km = {self.km_N_m_s2:g}, kf = {self.kf_N_s2:g})")
        # A rigid body's principal moments obey the triangle inequality (each <= the sum of the
        # other two; equality for a flat body). Rounding of a flat body's numbers is allowed.
        i = (self.Ixx_kg_m2, self.Iyy_kg_m2, self.Izz_kg_m2)
        for k, name in enumerate(("Ixx_kg_m2", "Iyy_kg_m2", "Izz_kg_m2")):
            others = sum(i) - i[k]
            if i[k] > others * (1.0 + 1e-9):
                raise ValueError(f"vehicle parameter {name} = {i[k]:g} exceeds the sum of the other two principal "
                                 f"moments of inertia ({others:g} kg m^2): no rigid body has such an inertia")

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

#: PX4 v1.15.2's SIH quadrotor (airframe 10040 ``sihsim_quadx``, the one in
#: ../shared/autopilots), as this '+' model. Numbers: the SIH_* parameter defaults of
#: src/modules/simulation/simulator_sih/sih_params.c, read back from the running v1.15.2
#: binary with ``px4-param show SIH_*`` (SIH_MASS 1.0, SIH_IXX 0.025, SIH_IYY 0.025,
#: SIH_IZZ 0.030, SIH_T_MAX 5.0, SIH_Q_MAX 0.1, SIH_L_ROLL 0.2, SIH_L_PITCH 0.2, SIH_T_TAU
#: 0.05; also SIH_KDV 1.0 N/(m/s) and SIH_KDW 0.025 N m/(rad/s) of linear drag, which this
#: model has not), and sih.cpp's force model: thrust ``SIH_T_MAX * u`` per motor (linear in
#: the command u, THR_MDL_FAC 0), roll torque ``SIH_L_ROLL * SIH_T_MAX * (-u0 + u1 + u2 - u3)``.
PX4_SIH_QUADX = QuadrotorParams(
    mass_kg=1.0,  # SIH_MASS
    # SIH is an X quad: each of its 4 motors acts on roll with lever SIH_L_ROLL = 0.2 m. The
    # '+' mixer (eq (3)) rolls with 2 motors at lever l: l = 2 * SIH_L_ROLL = 0.4 m gives the
    # same torque per unit of differential thrust (pitch likewise, SIH_L_PITCH = 0.2 m). The
    # geometric arm of the X (centre to motor) would be 0.2 * sqrt(2) = 0.28 m.
    arm_length_m=2 * 0.2,
    Ixx_kg_m2=0.025,  # SIH_IXX
    Iyy_kg_m2=0.025,  # SIH_IYY
    Izz_kg_m2=0.030,  # SIH_IZZ (SIH_IXY = SIH_IXZ = SIH_IYZ = 0)
    # SIH models thrust, not rotor speed: kf only sets the rotor speeds this project reports
    # (the thesis value is kept, so SIH_T_MAX = 5 N is at 150.8 rad/s). km keeps SIH's yaw
    # torque per newton of thrust, SIH_Q_MAX / SIH_T_MAX = 0.1 / 5 = 0.02 m.
    kf_N_s2=2.2e-4,
    km_N_m_s2=2.2e-4 * 0.1 / 5.0,
    g_m_s2=9.80665,  # CONSTANTS_ONE_G, SIH's gravity
    thrust_to_weight=4 * 5.0 / (1.0 * 9.80665),  # 4 SIH_T_MAX / (SIH_MASS g) = 2.039 (MPC_THR_HOVER 0.5)
    motor_time_constant_s=0.05,  # SIH_T_TAU: first-order lag of each motor command
    name="px4_sih_quadx")

#: ArduPilot's SITL '+' quadrotor (``arducopter --model +``, the 4.7.0-dev build in
#: ../shared/autopilots, commit 90700977c5), as this model. Its libraries/SITL/SIM_Frame.h
#: ``default_model`` was read out of that binary's data (mass 3.0, diagonal_size 0.35,
#: hoverThrOut 0.39, propExpo 0.65, slew_max 150, moment_of_inertia 0 = estimated);
#: SIM_Frame.cpp and SIM_Motor.cpp (upstream, 2024-25) give the geometry, inertia and torques.
ARDUPILOT_SITL_QUAD_PLUS = QuadrotorParams(
    mass_kg=3.0,  # SIM_Frame.h default_model.mass
    # SIM_Motor::setup_params puts each motor at diagonal_size * (cos a, sin a) from the
    # centre, a = 90, -90, 0, 180 deg for '+' (quad_plus_motors): arm = diagonal_size.
    arm_length_m=0.35,
    # SIM_Frame::init with no moment_of_inertia given: "50% of mass on ring around center",
    # Ixx = Iyy = m * 0.25 * (diagonal_size / 2)^2, Izz = m * 0.5 * (diagonal_size / 2)^2.
    Ixx_kg_m2=3.0 * 0.25 * (0.35 / 2) ** 2,  # 0.02297
    Iyy_kg_m2=3.0 * 0.25 * (0.35 / 2) ** 2,
    Izz_kg_m2=3.0 * 0.5 * (0.35 / 2) ** 2,  # 0.04594
    # No rotor speed in the model (thrust from a momentum-disc outflow velocity): kf only sets
    # the reported rotor speeds (thesis value). SIM_Motor's rotor torque is
    # 0.05 * diagonal_size * thrust * command: 0.0096 m of thrust at the hover command 0.55.
    kf_N_s2=2.2e-4,
    km_N_m_s2=2.2e-4 * 0.05 * 0.35 * 0.55,
    g_m_s2=9.80665,  # GRAVITY_MSS
    # Normalized thrust 1 over the thrust that hovers: the vehicle holds 0.366 throttle in a
    # hover (dataflash CTUN.ThO, measured: ../shared/autopilots/README.md), so 1 / 0.366.
    # (The model's own hoverThrOut 0.39 is at refVoltage 12.09 V; the simulated battery is
    # at 12.6 V, and thrust grows with the voltage squared.)
    thrust_to_weight=1.0 / 0.366,
    # SIM_Motor has no first-order lag, only a slew limit of 150 /s on the command (full
    # range in 6.7 ms): ideal here, and the built-in SITL then uses its own default lag.
    motor_time_constant_s=0.0,
    name="ardupilot_sitl_quad_plus")

#: The vehicles a mission names with ``[vehicle] preset`` (mavquad/mission.py).
VEHICLE_PRESETS = {
    "thesis": THESIS_QUADROTOR,
    "px4_sih_quadx": PX4_SIH_QUADX,
    "ardupilot_sitl_quad_plus": ARDUPILOT_SITL_QUAD_PLUS,
}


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
    return motor_forces(params.arm_length_m, params.km_N_m_s2 / params.kf_N_s2, thrust, u_phi, u_theta, u_psi)


def motor_forces(l, c, thrust, u_phi, u_theta, u_psi):
    """:func:`motor_forces_from_wrench` on plain numbers (arm length ``l`` [m], yaw moment
    ratio ``c`` = km / kf [m]), for the compiled kernels."""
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
