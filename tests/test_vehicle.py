"""Vehicle model of spec §2.8: parameters, the '+' mixer (eqs 3–5) and its inverse (M3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mavquad.vehicle import (
    THESIS_QUADROTOR,
    QuadrotorParams,
    motor_forces_from_wrench,
    norm_to_thrust,
    rotor_speed_from_force,
    thrust_to_norm,
    wrench_from_motor_forces,
)

P = THESIS_QUADROTOR
M, G, L, KF, KM = 1.08, 9.81, 0.12, 2.2e-4, 5.4e-6

# Vehicles with other arm lengths and yaw-moment ratios, so the mixer is not checked
# only at the thesis constants.
# Plausible ranges: arm 5 cm..1 m, yaw-moment ratio c = km/kf 1 mm..10 cm.
PARAMS = st.one_of(
    st.just(P),
    st.tuples(st.floats(0.05, 1.0), st.floats(1e-6, 1e-2), st.floats(1e-3, 0.1)).map(
        lambda a: QuadrotorParams(arm_length_m=a[0], kf_N_s2=a[1], km_N_m_s2=a[1] * a[2])),
)
FORCE = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
TORQUE = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)


def _close(a, b, scale):
    """Equal up to accumulated rounding of a few operations on values of size ``scale``."""
    return abs(a - b) <= 1e-13 * (1.0 + scale)


def _scale(params, *vals):
    # Values pass through division by the lever arms (l, c) one way and multiplication
    # by them the other way; rounding errors scale with both.
    l, c = params.arm_length_m, params.yaw_moment_ratio_m
    return max(max(abs(v) for v in vals) * (1.0 + 1.0 / l + 1.0 / c) * (1.0 + l + c), 1.0)


# ---------------------------------------------------------------------------------------
# Mixer and inverse mixer
# ---------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(PARAMS, FORCE, FORCE, FORCE, FORCE)
def test_forces_to_wrench_to_forces_is_identity_float(params, f1, f2, f3, f4):
    w = wrench_from_motor_forces(params, f1, f2, f3, f4)
    back = motor_forces_from_wrench(params, *w)
    s = _scale(params, f1, f2, f3, f4)
    for a, b in zip(back, (f1, f2, f3, f4)):
        assert isinstance(a, float)
        assert _close(a, b, s), (back, (f1, f2, f3, f4))


@settings(max_examples=300, deadline=None)
@given(PARAMS, FORCE, TORQUE, TORQUE, TORQUE)
def test_wrench_to_forces_to_wrench_is_identity_float(params, t, u_phi, u_theta, u_psi):
    f = motor_forces_from_wrench(params, t, u_phi, u_theta, u_psi)
    back = wrench_from_motor_forces(params, *f)
    s = _scale(params, t, u_phi, u_theta, u_psi)
    for a, b in zip(back, (t, u_phi, u_theta, u_psi)):
        assert isinstance(a, float)
        assert _close(a, b, s), (back, (t, u_phi, u_theta, u_psi))


def _arrays(elements, n):
    return hnp.arrays(np.float64, n, elements=elements)


@settings(max_examples=100, deadline=None)
@given(PARAMS, st.integers(1, 20).flatmap(lambda n: st.tuples(*[_arrays(FORCE, n)] * 4)))
def test_forces_to_wrench_to_forces_is_identity_array(params, forces):
    w = wrench_from_motor_forces(params, *forces)
    back = motor_forces_from_wrench(params, *w)
    s = _scale(params, *(float(np.max(np.abs(f))) for f in forces))
    for a, b in zip(back, forces):
        assert isinstance(a, np.ndarray) and a.shape == b.shape
        assert np.all(np.abs(a - b) <= 1e-13 * (1.0 + s))


@settings(max_examples=100, deadline=None)
@given(PARAMS, st.integers(1, 20).flatmap(
    lambda n: st.tuples(_arrays(FORCE, n), _arrays(TORQUE, n), _arrays(TORQUE, n), _arrays(TORQUE, n))))
def test_wrench_to_forces_to_wrench_is_identity_array(params, wrench):
    f = motor_forces_from_wrench(params, *wrench)
    back = wrench_from_motor_forces(params, *f)
    s = _scale(params, *(float(np.max(np.abs(w))) for w in wrench))
    for a, b in zip(back, wrench):
        assert isinstance(a, np.ndarray) and a.shape == b.shape
        assert np.all(np.abs(a - b) <= 1e-13 * (1.0 + s))


@settings(max_examples=50, deadline=None)
@given(FORCE, FORCE, FORCE, FORCE)
def test_array_mixer_matches_float_mixer_exactly(f1, f2, f3, f4):
    w_float = wrench_from_motor_forces(P, f1, f2, f3, f4)
    w_arr = wrench_from_motor_forces(P, *(np.array([v]) for v in (f1, f2, f3, f4)))
    assert tuple(float(a[0]) for a in w_arr) == w_float
    f_float = motor_forces_from_wrench(P, *w_float)
    f_arr = motor_forces_from_wrench(P, *(np.array([v]) for v in w_float))
    assert tuple(float(a[0]) for a in f_arr) == f_float


def test_mixer_equations_by_hand():
    # Eqs (3)-(5) with motor 1 at +x_B, 2 at -y_B, 3 at -x_B, 4 at +y_B.
    t, u_phi, u_theta, u_psi = wrench_from_motor_forces(P, 1.0, 2.0, 3.0, 5.0)
    assert t == 11.0
    assert u_phi == pytest.approx((5.0 - 2.0) * L, abs=1e-15)
    assert u_theta == pytest.approx((3.0 - 1.0) * L, abs=1e-15)
    assert u_psi == pytest.approx(KM / KF * (2.0 + 5.0 - 1.0 - 3.0), abs=1e-15)
    assert P.yaw_moment_ratio_m == pytest.approx(KM / KF, rel=1e-15)


def test_hover_wrench_gives_equal_forces():
    forces = motor_forces_from_wrench(P, M * G, 0.0, 0.0, 0.0)
    for f in forces:
        assert f == pytest.approx(2.6487, abs=1e-12)
        assert f == pytest.approx(P.hover_force_per_motor_N, rel=1e-15)
    assert P.hover_force_per_motor_N == pytest.approx(2.6487, abs=1e-12)
    assert P.weight_N == pytest.approx(M * G, rel=1e-15)


def test_pure_roll_torque_moves_only_f2_and_f4():
    hover = P.hover_force_per_motor_N
    u = 0.03  # N m
    f1, f2, f3, f4 = motor_forces_from_wrench(P, M * G, u, 0.0, 0.0)
    d = u / (2 * L)
    assert f1 == pytest.approx(hover, abs=1e-14)
    assert f3 == pytest.approx(hover, abs=1e-14)
    assert f4 == pytest.approx(hover + d, abs=1e-14) and f4 > hover
    assert f2 == pytest.approx(hover - d, abs=1e-14) and f2 < hover


def test_pure_pitch_and_yaw_torques_by_hand():
    hover = P.hover_force_per_motor_N
    f1, f2, f3, f4 = motor_forces_from_wrench(P, M * G, 0.0, 0.03, 0.0)
    # +U_theta (nose down in FLU: about +y_B) raises the rear motor 3, lowers the front 1.
    assert f3 > hover > f1 and f2 == pytest.approx(hover, abs=1e-14) and f4 == pytest.approx(hover, abs=1e-14)
    f1, f2, f3, f4 = motor_forces_from_wrench(P, M * G, 0.0, 0.0, 0.01)
    # +U_psi raises the clockwise motors 2 and 4 equally, lowers 1 and 3 equally.
    d = 0.01 / (4 * KM / KF)
    assert f2 == pytest.approx(hover + d, abs=1e-14) and f4 == pytest.approx(hover + d, abs=1e-14)
    assert f1 == pytest.approx(hover - d, abs=1e-14) and f3 == pytest.approx(hover - d, abs=1e-14)


def test_inverse_mixer_is_unclipped():
    f = motor_forces_from_wrench(P, 0.0, 0.0, 0.0, 0.1)
    assert min(f) < 0.0  # ideal actuators of the thesis: negative forces allowed


# ---------------------------------------------------------------------------------------
# Rotor speeds, thrust normalisation
# ---------------------------------------------------------------------------------------


def test_hover_rotor_speed_matches_spec():
    assert P.hover_rotor_speed_rad_s == pytest.approx(109.7, abs=0.05)
    assert P.hover_rotor_speed_rad_s == pytest.approx(math.sqrt(M * G / 4 / KF), rel=1e-15)
    assert rotor_speed_from_force(P, P.hover_force_per_motor_N) == pytest.approx(P.hover_rotor_speed_rad_s,
                                                                                  rel=1e-15)


def test_default_thrust_to_weight_gives_sqrt2_hover_speed_max():
    assert P.thrust_to_weight == 2.0
    assert P.rotor_speed_max_rad_s == pytest.approx(math.sqrt(2.0) * P.hover_rotor_speed_rad_s, rel=1e-14)
    assert P.motor_force_max_N == pytest.approx(2.0 * P.hover_force_per_motor_N, rel=1e-15)
    assert P.thrust_max_N == pytest.approx(2.0 * M * G, rel=1e-15)
    assert KF * P.rotor_speed_max_rad_s**2 == pytest.approx(P.motor_force_max_N, rel=1e-14)


@pytest.mark.parametrize("w_max", [120.0, 155.2, 200.0, 500.0])
def test_with_rotor_speed_max_round_trip(w_max):
    q = P.with_rotor_speed_max(w_max)
    assert q.rotor_speed_max_rad_s == pytest.approx(w_max, rel=1e-14)
    assert q.thrust_to_weight == pytest.approx(4 * KF * w_max**2 / (M * G), rel=1e-14)
    # Only the motor limit changed.
    assert (q.mass_kg, q.arm_length_m, q.kf_N_s2, q.km_N_m_s2) == (P.mass_kg, P.arm_length_m, P.kf_N_s2,
                                                                    P.km_N_m_s2)
    assert q.with_rotor_speed_max(P.rotor_speed_max_rad_s).thrust_to_weight == pytest.approx(2.0, rel=1e-14)


def test_rotor_speed_from_force_clamps_negative_and_takes_arrays():
    assert rotor_speed_from_force(P, -1.0) == 0.0
    f = np.array([-1.0, 0.0, KF * 100.0**2, P.motor_force_max_N])
    w = rotor_speed_from_force(P, f)
    np.testing.assert_allclose(w, [0.0, 0.0, 100.0, P.rotor_speed_max_rad_s], rtol=1e-15)


def test_thrust_normalisation():
    assert thrust_to_norm(P, M * G) == pytest.approx(0.5, rel=1e-15)
    assert P.hover_thrust_norm == 0.5
    assert thrust_to_norm(P, P.weight_N) == pytest.approx(P.hover_thrust_norm, rel=1e-15)
    assert thrust_to_norm(P, 0.0) == 0.0
    assert thrust_to_norm(P, P.thrust_max_N) == pytest.approx(1.0, rel=1e-15)
    assert norm_to_thrust(P, 0.5) == pytest.approx(M * G, rel=1e-15)
    q = QuadrotorParams(thrust_to_weight=2.5)
    assert q.hover_thrust_norm == pytest.approx(thrust_to_norm(q, q.weight_N), rel=1e-15)


@settings(max_examples=200, deadline=None)
@given(st.floats(-100.0, 100.0), st.floats(1.1, 5.0))
def test_norm_to_thrust_inverts_thrust_to_norm(thrust, t2w):
    q = QuadrotorParams(thrust_to_weight=t2w)
    assert norm_to_thrust(q, thrust_to_norm(q, thrust)) == pytest.approx(thrust, rel=1e-14, abs=1e-14)
    assert thrust_to_norm(q, norm_to_thrust(q, thrust / 100.0)) == pytest.approx(thrust / 100.0, rel=1e-14,
                                                                                  abs=1e-14)


def test_normalisation_on_arrays():
    t = np.array([0.0, M * G, 2 * M * G])
    np.testing.assert_allclose(thrust_to_norm(P, t), [0.0, 0.5, 1.0], rtol=1e-15)
    np.testing.assert_allclose(norm_to_thrust(P, thrust_to_norm(P, t)), t, rtol=1e-15)


# ---------------------------------------------------------------------------------------
# Parameter validation
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("field", ["mass_kg", "arm_length_m", "Ixx_kg_m2", "Iyy_kg_m2", "Izz_kg_m2",
                                   "kf_N_s2", "km_N_m_s2", "g_m_s2", "thrust_to_weight"])
@pytest.mark.parametrize("bad", [-1.0, 0.0, math.nan, math.inf, -math.inf, "1.0", None])
def test_invalid_params_raise(field, bad):
    with pytest.raises(ValueError):
        QuadrotorParams(**{field: bad})


@pytest.mark.parametrize("bad", [-0.01, math.nan, math.inf, "0.02", None])
def test_invalid_motor_time_constant_raises(bad):
    with pytest.raises(ValueError):
        QuadrotorParams(motor_time_constant_s=bad)


def test_valid_params_accepted():
    assert QuadrotorParams(motor_time_constant_s=0.02).motor_time_constant_s == 0.02
    assert QuadrotorParams(mass_kg=2).mass_kg == 2
    assert QuadrotorParams() == P
    assert QuadrotorParams(name="other") == P  # the name is a label, not a constant


def test_pwm_mapping_is_px4s_range_and_round_trips():
    from mavquad.vehicle import PWM_MAX_US, PWM_MIN_US, motor_force_from_pwm, pwm_from_motor_force

    p = THESIS_QUADROTOR
    assert pwm_from_motor_force(p, 0.0) == PWM_MIN_US == 1000
    assert pwm_from_motor_force(p, p.motor_force_max_N) == PWM_MAX_US == 2000
    assert pwm_from_motor_force(p, -3.0) == 1000 and pwm_from_motor_force(p, 99.0) == 2000  # clipped
    assert motor_force_from_pwm(p, 900) == 0.0  # disarmed (PWM_MAIN_DISn)
    for f in (0.3, p.weight_N / 4, 0.9 * p.motor_force_max_N):
        # 1 µs of PWM is F_max / 1000: the wire's resolution
        assert motor_force_from_pwm(p, pwm_from_motor_force(p, f)) == pytest.approx(f, abs=p.motor_force_max_N / 1999)


# ---------------------------------------------------------------------------------------
# Presets of the real vehicles, and the physical bounds
# ---------------------------------------------------------------------------------------

def test_preset_registry_is_the_one_missions_use():
    from mavquad import mission
    from mavquad.vehicle import ARDUPILOT_SITL_QUAD_PLUS, PX4_SIH_QUADX, VEHICLE_PRESETS

    assert mission.VEHICLE_PRESETS is VEHICLE_PRESETS
    assert VEHICLE_PRESETS == {"thesis": THESIS_QUADROTOR, "px4_sih_quadx": PX4_SIH_QUADX,
                               "ardupilot_sitl_quad_plus": ARDUPILOT_SITL_QUAD_PLUS}
    assert all(p.name == k for k, p in VEHICLE_PRESETS.items())


def test_px4_sih_preset_is_sihs_defaults():
    # v1.15.2 `px4-param show SIH_*`: MASS 1.0, IXX 0.025, IYY 0.025, IZZ 0.030, T_MAX 5.0,
    # Q_MAX 0.1, L_ROLL 0.2, T_TAU 0.05; thrust = T_MAX u per motor.
    from mavquad.vehicle import PX4_SIH_QUADX as S

    assert (S.mass_kg, S.Ixx_kg_m2, S.Iyy_kg_m2, S.Izz_kg_m2) == (1.0, 0.025, 0.025, 0.030)
    assert S.motor_force_max_N == pytest.approx(5.0, rel=1e-15)  # SIH_T_MAX
    assert S.yaw_moment_ratio_m == pytest.approx(0.1 / 5.0, rel=1e-15)  # SIH_Q_MAX / SIH_T_MAX
    assert S.motor_time_constant_s == 0.05 and S.g_m_s2 == 9.80665
    assert S.hover_thrust_norm == pytest.approx(9.80665 / 20.0, rel=1e-15)  # 0.4903 (MPC_THR_HOVER reads 0.5)
    # SIH's X rolls with 4 motors at 0.2 m: +/- d on each pair gives 4 * 0.2 d; the '+' model, 2 motors
    # at l = 0.4 m: 2 * 0.4 d. Same torque for the same differential thrust.
    d = 1.0
    t, u_phi, u_theta, _ = wrench_from_motor_forces(S, 2.5, 2.5 - d, 2.5, 2.5 + d)
    assert u_phi == pytest.approx(4 * 0.2 * d, rel=1e-15) and t == 10.0


def test_ardupilot_plus_preset_is_sim_frames_defaults():
    # SIM_Frame.h default_model (read out of the 4.7.0-dev binary): mass 3.0, diagonal_size 0.35;
    # inertia of SIM_Frame::init: m/4 (d/2)^2 and m/2 (d/2)^2; hover at 0.366 (measured).
    from mavquad.vehicle import ARDUPILOT_SITL_QUAD_PLUS as A

    assert A.mass_kg == 3.0 and A.arm_length_m == 0.35
    assert A.Ixx_kg_m2 == A.Iyy_kg_m2 == pytest.approx(0.0229688, rel=1e-5)
    assert A.Izz_kg_m2 == pytest.approx(0.0459375, rel=1e-5)
    assert A.hover_thrust_norm == pytest.approx(0.366, rel=1e-12)
    assert A.motor_time_constant_s == 0.0


@pytest.mark.parametrize("field, bad", [
    ("mass_kg", 1e-300), ("mass_kg", 1e300), ("thrust_to_weight", 0.5), ("thrust_to_weight", 1.0),
    ("arm_length_m", 1e3), ("Ixx_kg_m2", 1e-12), ("kf_N_s2", 2.0), ("g_m_s2", 0.1), ("motor_time_constant_s", 5.0)])
def test_out_of_range_params_raise_naming_the_field(field, bad):
    with pytest.raises(ValueError, match=field):
        QuadrotorParams(**{field: bad})


def test_inertia_must_be_a_rigid_body_and_yaw_ratio_plausible():
    with pytest.raises(ValueError, match="sum of the other two"):
        QuadrotorParams(Izz_kg_m2=0.1)  # > 0.0311 + 0.0311
    assert QuadrotorParams(Izz_kg_m2=0.0622).Izz_kg_m2 == 0.0622  # a flat body: Izz = Ixx + Iyy
    with pytest.raises(ValueError, match="yaw-moment ratio"):
        QuadrotorParams(km_N_m_s2=1e-3)  # c = 4.5 m


def test_bounds_admit_real_multirotors_from_20_g_to_30_kg():
    QuadrotorParams(mass_kg=0.02, arm_length_m=0.03, Ixx_kg_m2=1.4e-5, Iyy_kg_m2=1.4e-5, Izz_kg_m2=2.2e-5,
                    kf_N_s2=3e-8, km_N_m_s2=2e-10, thrust_to_weight=2.5)  # Crazyflie class
    QuadrotorParams(mass_kg=30.0, arm_length_m=1.0, Ixx_kg_m2=2.5, Iyy_kg_m2=2.5, Izz_kg_m2=4.8,
                    kf_N_s2=3e-4, km_N_m_s2=6e-6, thrust_to_weight=1.8)  # heavy lifter
