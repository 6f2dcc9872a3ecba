"""mavquad.control.smc: the classical SMC of spec §3.1 at fixed states, hand-computed.

Thesis vehicle: m = 1.08 kg, g = 9.81, Ixx = Iyy = 0.0311, Izz = 0.0622 kg m². Default
gains (spec §10.2): position lambda = 2, k = 4 m/s² per axis; attitude lambda = (20, 20,
10), k = (40, 40, 20) rad/s² for (phi, theta, psi); eta = 0.2 on every surface; sat(s) =
s / (|s| + eta). Surfaces (C8): S = (velocity - reference) + lambda (position - reference).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavquad.control.pid import PIDController
from mavquad.control.smc import SMCController, SMCGains, switch
from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import euler_from_quaternion, quaternion_from_euler
from mavquad._xp import ARRAY, FLOAT
from mavquad.vehicle import THESIS_QUADROTOR as P

M, G = P.mass_kg, P.g_m_s2
IXX, IYY, IZZ = P.Ixx_kg_m2, P.Iyy_kg_m2, P.Izz_kg_m2


def state(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), t=0.0):
    return State(t, tuple(pos), tuple(vel), quaternion_from_euler(*euler), tuple(euler), tuple(rates))


def fresh(gains=SMCGains(), **kw) -> SMCController:
    c = SMCController(P, gains, **kw)
    c.reset(state(), 0.0)
    return c


def test_switching_function_sat_and_sign():
    # sat(s) = s / (|s| + eta); eta = 0 is sign(s), 0 at s = 0.
    assert switch(-2.0, 0.2, FLOAT) == pytest.approx(-2.0 / 2.2, rel=1e-15)
    assert switch(0.3, 0.2, FLOAT) == pytest.approx(0.6, rel=1e-15)
    assert [switch(s, 0.0, FLOAT) for s in (-3.0, 0.0, 1e-9)] == [-1.0, 0.0, 1.0]
    assert list(switch(np.array([-3.0, 0.0, 2.0]), 0.0, ARRAY)) == [-1.0, 0.0, 1.0]


def test_x_law_c1_and_pitch_mapping_c10():
    # e1 = 1, e2 = 0 -> S_x = -(0 + 2 * 1) = -2 (C8); ux = -4 sat(-2) = 4 * 2/2.2 = 3.636364 (C1).
    # (C10) at psi = 0: theta_des = atan2(ux, g) = 0.354977; phi_des = asin(-uy m / T) = 0.
    c = fresh()
    tgt = c.position_loop(0.0, state(), Reference((1.0, 0.0, 0.0)))
    phi_d, theta_d, _ = euler_from_quaternion(*tgt.attitude_q)
    ux = 4.0 * 2.0 / 2.2
    assert ux == pytest.approx(3.6363636363636362, rel=1e-15)
    assert theta_d == pytest.approx(math.atan2(ux, G), abs=1e-12)
    assert theta_d == pytest.approx(0.3549773, abs=1e-7)
    assert phi_d == pytest.approx(0.0, abs=1e-15)
    assert c.internals()["S_x"] == -2.0
    assert tgt.thrust_N == pytest.approx(M * G, rel=1e-15)  # (C3) level, S_z = 0


def test_y_law_c2_rolls_negative():
    # e3 = 1 -> S_y = -2, uy = 3.636364 (C2); (C10): phi_des = asin(-m uy / T_cmd) < 0 (yddot = -g phi).
    c = fresh()
    tgt = c.position_loop(0.0, state(), Reference((0.0, 1.0, 0.0)))
    phi_d, theta_d, _ = euler_from_quaternion(*tgt.attitude_q)
    uy = 4.0 * 2.0 / 2.2
    assert phi_d == pytest.approx(math.asin(-uy / math.hypot(uy, G)), abs=1e-12)
    assert theta_d == pytest.approx(0.0, abs=1e-15)


def test_thrust_law_c3():
    # e5 = 1 -> S_z = -2, bracket = -4 sat(-2) + g = 3.636364 + 9.81; level: T = m (g + 3.636364) = 14.5221.
    c = fresh()
    w = c.update(0.0, state(), Reference((0.0, 0.0, 1.0)))
    assert w.thrust_N == pytest.approx(M * (G + 4.0 * 2.0 / 2.2), rel=1e-14)
    assert w.thrust_N == pytest.approx(14.522072727, rel=1e-9)
    # At the waypoint, tilted: u = m g / (cos(theta) cos(phi)), the inverse of the vertical projection.
    c = fresh()
    w = c.update(0.0, state(euler=(0.1, 0.2, 0.0)), Reference((0.0, 0.0, 0.0)))
    assert w.thrust_N == pytest.approx(M * G / (math.cos(0.1) * math.cos(0.2)), rel=1e-14)


def test_attitude_laws_c4_c6_and_torques_c9():
    # Desired phi = 0.1, level vehicle, body rates (0.5, -0.3, 0.2) (= Euler rates at phi = theta = 0).
    # First call: the dirty derivative starts at the desired angle, so phidot_r = thetadot_r = 0.
    # Roll:  S_phi = -((0 - 0.5) + 20 * 0.1) = -1.5; tau_phi = -40 (-1.5/1.7) + 20 (-0.5) = 25.294118.
    # Pitch: S_theta = -(0.3 + 0) = -0.3; tau_theta = -40 (-0.3/0.5) + 20 * 0.3 = 30.
    # Yaw:   S_psi = -(-0.2) = 0.2; tau_psi = -20 (0.2/0.4) + 10 (-0.2) = -12.
    # (C9): U = I tau - (inertia difference) * rate products.
    p, q, r = 0.5, -0.3, 0.2
    c = fresh()
    tgt = AttitudeTarget(M * G, quaternion_from_euler(0.1, 0.0, 0.0))
    w = c.attitude_loop(0.0, state(rates=(p, q, r)), tgt)
    tau_phi = -40.0 * (-1.5 / 1.7) + 20.0 * (-0.5)
    assert tau_phi == pytest.approx(25.294117647, rel=1e-10)
    u_phi = IXX * tau_phi - (IYY - IZZ) * q * r
    u_theta = IYY * 30.0 - (IZZ - IXX) * r * p
    u_psi = IZZ * -12.0 - (IXX - IYY) * p * q
    assert w.torque_Nm[0] == pytest.approx(u_phi, rel=1e-12)
    assert w.torque_Nm[0] == pytest.approx(0.78478106, rel=1e-7)
    assert w.torque_Nm[1] == pytest.approx(u_theta, rel=1e-12)
    assert w.torque_Nm[1] == pytest.approx(0.92989, rel=1e-10)
    assert w.torque_Nm[2] == pytest.approx(u_psi, rel=1e-12)
    s = c.internals()
    assert (s["S_phi"], s["S_theta"], s["S_psi"]) == pytest.approx((-1.5, -0.3, 0.2), rel=1e-12)


def test_dirty_derivative_of_the_desired_angles():
    # tau = 0.02 s: after 10 ms with phi_des stepping 0.1 -> 0.2, phidot_r = (0.2 - 0.1) / 0.02 = 5 rad/s.
    c = fresh()
    c.attitude_loop(0.0, state(), AttitudeTarget(M * G, quaternion_from_euler(0.1, 0.0, 0.0)))
    c.attitude_loop(0.01, state(t=0.01), AttitudeTarget(M * G, quaternion_from_euler(0.2, 0.0, 0.0)))
    assert c.internals()["phidot_des"] == pytest.approx(5.0, rel=1e-9)
    # The filter then moves by 1 - exp(-dt/tau) of the gap: 0.1 + 0.393469 * 0.1.
    assert c._phi_f == pytest.approx(0.1 + (1.0 - math.exp(-0.5)) * 0.1, rel=1e-12)


def test_sign_variant_switches_with_the_full_gain():
    z3 = (0.0, 0.0, 0.0)
    c = fresh(SMCGains(eta_pos=z3, eta_att=z3))
    w = c.update(0.0, state(), Reference((0.0, 0.0, 1.0)))
    assert w.thrust_N == pytest.approx(M * (G + 4.0), rel=1e-14)  # -k3 sign(-2) = +4
    assert SMCGains(eta_pos=z3).uses_sign and not SMCGains().uses_sign


def test_thrust_limit_is_respected():
    # With saturating motors the thrust stays within [0.1, 0.9] thrust_max (thrust_reserve_fraction
    # 0.1: every motor keeps a torque margin; before the torque limits it was clipped at 12.0).
    c = fresh(thrust_max_N=12.0)
    assert c.update(0.0, state(), Reference((0.0, 0.0, 1.0))).thrust_N == pytest.approx(10.8, rel=1e-15)


def test_torques_limited_to_what_the_motors_give_with_saturating_motors():
    # [ADD] With thrust_max_N, each torque (C9) is clipped so that every allocated force (M3) stays
    # in [0, F_max] at the commanded thrust (yaw first, to 20 % of the margin); ideal actuators: not.
    from mavquad.vehicle import motor_forces_from_wrench
    st = state(euler=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0))
    tgt = AttitudeTarget(M * G, quaternion_from_euler(0.5, -0.5, 1.0))
    free = fresh().attitude_loop(0.0, st, tgt)
    lim = fresh(thrust_max_N=P.thrust_max_N).attitude_loop(0.0, st, tgt)
    assert all(abs(a) > abs(b) + 1e-6 for a, b in zip(free.torque_Nm, lim.torque_Nm))
    forces = motor_forces_from_wrench(P, lim.thrust_N, *lim.torque_Nm)
    assert all(-1e-9 <= f <= P.motor_force_max_N + 1e-9 for f in forces)
    assert max(forces) == pytest.approx(P.motor_force_max_N, rel=1e-9) or min(forces) == pytest.approx(0.0, abs=1e-9)


def test_batch_equals_floats():
    ref = Reference((1.0, -0.5, 0.7))
    st = state((0.1, 0.2, 0.0), (0.3, -0.1, 0.2), (0.05, -0.02, 0.1), (0.2, 0.1, -0.3))
    w1 = fresh().update(0.0, st, ref)
    b = lambda v: tuple(np.array([a, a]) for a in v)  # noqa: E731
    stb = State(0.0, b(st.position_m), b(st.velocity_m_s), b(st.attitude_q), b(st.euler_rad), b(st.body_rates_rad_s))
    c = SMCController(P)
    c.reset(stb, 0.0)
    w2 = c.update(0.0, stb, Reference(b(ref.position_m)))
    assert w2.thrust_N == pytest.approx(np.array([w1.thrust_N] * 2), rel=1e-12)
    for a, v in zip(w2.torque_Nm, w1.torque_Nm):
        assert a == pytest.approx(np.array([v, v]), rel=1e-12, abs=1e-15)


def test_gains_validation():
    with pytest.raises(ValueError, match="k_pos"):
        SMCGains(k_pos=(-1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="max_tilt_deg"):
        SMCGains(max_tilt_deg=95.0)


@pytest.mark.parametrize("controller", [SMCController, PIDController])
def test_internals_are_named_floats_of_at_most_10_chars(controller):
    c = controller(P)
    c.reset(state(), 0.0)
    c.update(0.01, state(t=0.01), Reference((1.0, 1.0, 1.0)))
    out = c.internals()
    assert out and all(len(k) <= 10 and isinstance(v, float) for k, v in out.items())
