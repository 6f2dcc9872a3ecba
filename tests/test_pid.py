"""mavquad.control.pid: the cascaded PID of spec §3.2 at fixed states, hand-computed.

Thesis vehicle: m = 1.08 kg, g = 9.81 m/s², Ixx = Iyy = 0.0311, Izz = 0.0622 kg m².
Default gains (spec §10.3): Kp = 4, Ki = 1, Kd = 3.5 per position axis; attitude Kp = 400,
Kd = 40; yaw Kp = 100, Kd = 20; tilt clamp 35°; integrator clamp 2 m/s² (so 2 m s at Ki = 1).
Frame: ENU world, FLU body, so xddot = g θ (pitch > 0 tilts the thrust toward +x) and
yddot = −g φ (roll > 0 tilts the thrust toward −y).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavquad.control.pid import PIDController, PIDGains
from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import euler_from_quaternion, quaternion_from_euler
from mavquad.vehicle import THESIS_QUADROTOR as P

M, G = P.mass_kg, P.g_m_s2
MG = M * G  # 10.5948 N
KP, KI = 4.0, 1.0
TILT_MAX = math.radians(35.0)  # 0.610865 rad


def state(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0),
          t=0.0) -> State:
    """A controller State with a quaternion consistent with the Euler angles."""
    return State(t, tuple(pos), tuple(vel), quaternion_from_euler(*euler), tuple(euler), tuple(rates))


def ref(pos, yaw=0.0) -> Reference:
    return Reference(tuple(pos), yaw_rad=yaw)


def fresh(**kw) -> PIDController:
    c = PIDController(P, **kw)
    c.reset(state(), 0.0)
    return c


# --- position part (P1)-(P4) and the inversion (C10) ----------------------------------

def test_hover_on_the_waypoint_is_exactly_m_g_and_zero_torque():
    # e = 0, v = 0 -> ux = uy = 0, az + g = g -> phi_d = theta_d = 0, T = m g / (1 * 1).
    c = fresh()
    w = c.update(0.0, state((1.0, 1.0, 1.0)), ref((1.0, 1.0, 1.0)))
    assert w.thrust_N == MG
    assert w.torque_Nm == (0.0, 0.0, 0.0)
    assert c.limited is False


def test_plus_x_error_pitches_nose_down_toward_plus_x():
    # e = (1, 0, 0): ux = Kp e = 4 -> theta_d = atan2(4, 9.81) = 0.3871671 rad (22.18°) > 0,
    # phi_d = asin((4 * sin 0 - 0 * cos 0) / |u|) = 0. Level vehicle: T = m g.
    c = fresh()
    tgt = c.position_loop(0.0, state(), ref((1.0, 0.0, 0.0)))
    phi_d, theta_d, psi_d = euler_from_quaternion(*tgt.attitude_q)
    assert theta_d == pytest.approx(math.atan2(KP * 1.0, G), abs=1e-15)
    assert theta_d == pytest.approx(0.3871671024477466, abs=1e-12)
    assert theta_d > 0
    assert phi_d == pytest.approx(0.0, abs=1e-15) and psi_d == pytest.approx(0.0, abs=1e-15)
    assert tgt.thrust_N == MG
    assert not c.limited
    # The torque through update: U_theta = Iyy * 400 * theta_d = 0.0311 * 400 * 0.387167 = 4.81636.
    w = fresh().update(0.0, state(), ref((1.0, 0.0, 0.0)))
    assert w.torque_Nm[1] == pytest.approx(4.8163587544499675, rel=1e-13)
    assert w.torque_Nm[0] == 0.0 and w.torque_Nm[2] == 0.0


def test_plus_y_error_rolls_negative():
    # e = (0, 1, 0): uy = 4 -> phi_d = asin(-4 / sqrt(4² + 9.81²)) = -0.3871671 rad (< 0,
    # yddot = -g phi), theta_d = atan2(0, 9.81) = 0.
    c = fresh()
    tgt = c.position_loop(0.0, state(), ref((0.0, 1.0, 0.0)))
    phi_d, theta_d, _ = euler_from_quaternion(*tgt.attitude_q)
    e = 1.0
    assert phi_d == pytest.approx(math.asin(-KP * e / math.sqrt((KP * e) ** 2 + G ** 2)), abs=1e-15)
    assert phi_d == pytest.approx(-0.38716710244774655, abs=1e-12)
    assert phi_d < 0
    assert theta_d == pytest.approx(0.0, abs=1e-15)


def test_inversion_with_heading():
    # psi_d = pi/2 (nose along +y): a +y error must now be a pitch (nose down toward +y):
    # phi_d = asin((0 * 1 - 4 * 0) / |u|) = 0, theta_d = atan2(0 * 0 + 4 * 1, g) = 0.387167.
    c = fresh()
    tgt = c.position_loop(0.0, state(), ref((0.0, 1.0, 0.0), yaw=math.pi / 2))
    phi_d, theta_d, psi_d = euler_from_quaternion(*tgt.attitude_q)
    assert phi_d == pytest.approx(0.0, abs=1e-12)
    assert theta_d == pytest.approx(math.atan2(4.0, G), abs=1e-12)
    assert psi_d == pytest.approx(math.pi / 2, abs=1e-12)


def test_thrust_compensates_the_measured_tilt():
    # (P4): T = m (az + g) / (cos phi cos theta) = 10.5948 / (cos 0.2 cos 0.1) = 10.864564 N.
    c = fresh()
    w = c.update(0.0, state(euler=(0.2, 0.1, 0.0)), ref((0.0, 0.0, 0.0)))
    assert w.thrust_N == pytest.approx(MG / (math.cos(0.2) * math.cos(0.1)), rel=1e-15)
    assert w.thrust_N == pytest.approx(10.864563558246331, rel=1e-12)


def test_vertical_error_and_velocity_damping():
    # e_z = 0.5, v_z = 0.2 -> az = 4 * 0.5 - 3.5 * 0.2 = 1.3 -> T = 1.08 * (1.3 + 9.81) = 11.9988 N.
    c = fresh()
    w = c.update(0.0, state(vel=(0.0, 0.0, 0.2)), ref((0.0, 0.0, 0.5)))
    assert w.thrust_N == pytest.approx(M * (4.0 * 0.5 - 3.5 * 0.2 + G), rel=1e-15)
    assert w.thrust_N == pytest.approx(11.9988, rel=1e-12)


@pytest.mark.parametrize("err, axis", [((10.0, 0.0, 0.0), 1), ((-10.0, 0.0, 0.0), 1),
                                       ((0.0, 10.0, 0.0), 0), ((0.0, -50.0, 0.0), 0)])
def test_tilt_clamp_at_35_degrees(err, axis):
    # e = 10 m: theta_d = atan2(40, 9.81) = 76.2° -> clamped to 35° (0.610865 rad), limited.
    c = fresh()
    tgt = c.position_loop(0.0, state(), ref(err))
    angles = euler_from_quaternion(*tgt.attitude_q)
    assert abs(angles[axis]) == pytest.approx(TILT_MAX, abs=1e-12)
    assert abs(angles[1 - axis]) == pytest.approx(0.0, abs=1e-12)
    assert c.limited


def test_thrust_max_caps_thrust_and_sets_limited():
    # e_z = 100 m: T = 1.08 * (400 + 9.81) = 442.6 N, capped at the thrust limit 2 m g = 21.1896 N.
    c = fresh(thrust_max_N=P.thrust_max_N)
    w = c.update(0.0, state(), ref((0.0, 0.0, 100.0)))
    assert w.thrust_N == P.thrust_max_N == pytest.approx(21.1896)
    assert c.limited
    # Below the cap nothing changes (hover).
    c = fresh(thrust_max_N=P.thrust_max_N)
    assert c.update(0.0, state(), ref((0.0, 0.0, 0.0))).thrust_N == MG
    assert not c.limited


def test_thrust_is_never_negative():
    # e_z = -10: az + g = -40 + 9.81 < 0; rotors only push up, so T >= 0 (at most the 5 % of
    # m g floor the controller keeps for the attitude inversion) and a limit is flagged.
    c = fresh()
    w = c.update(0.0, state(), ref((0.0, 0.0, -10.0)))
    assert 0.0 <= w.thrust_N <= 0.05 * MG + 1e-12
    assert c.limited


def test_pure_descent_asks_for_no_tilt():
    # e = (0, 0, -5): ux = uy = 0, az + g = -20 + 9.81 = -10.19. No horizontal error, so the
    # desired attitude must stay level. (The literal (C10) gives theta_d = atan2(0, -10.19) = pi,
    # clamped to a 35° pitch: a bug, since fixed in pid.py by flooring az + g at 0.05 g.)
    c = fresh()
    tgt = c.position_loop(0.0, state(), ref((0.0, 0.0, -5.0)))
    phi_d, theta_d, _ = euler_from_quaternion(*tgt.attitude_q)
    assert abs(theta_d) < 1e-12 and abs(phi_d) < 1e-12
    # A small horizontal error during such a descent asks for a tilt toward it, not away.
    tgt = fresh().position_loop(0.0, state(), ref((0.01, 0.0, -5.0)))
    assert euler_from_quaternion(*tgt.attitude_q)[1] > 0


# --- anti-windup --------------------------------------------------------------------

def test_integrators_frozen_while_tilt_clamped():
    # 10 s of 1 ms updates with a 10 m x error: always clamped (76° > 35°), so the conditional
    # integration never integrates: every integral stays exactly 0.
    c = fresh()
    s = state()
    r = ref((10.0, 0.0, 0.0))
    for k in range(10_000):
        c.update(k * 1e-3, s, r)
        assert c.limited
    assert (c._ix, c._iy, c._iz) == (0.0, 0.0, 0.0)


def test_integrators_frozen_while_thrust_capped():
    c = fresh(thrust_max_N=P.thrust_max_N)
    s = state()
    r = ref((0.0, 0.0, 100.0))
    for k in range(1000):
        c.update(k * 1e-2, s, r)
    assert c.limited
    assert c._iz == 0.0


def test_integral_grows_as_e_t_and_is_clamped():
    # e_x = 0.1 m, never clamped (ux <= 0.4 + 2 -> theta_d <= atan2(2.4, 9.81) = 13.7°):
    # integral = e t = 0.5 m s after 5 s; clamped at integral_limit / Ki = 2 / 1 = 2 m s (t = 20 s).
    c = fresh()
    s = state()
    r = ref((0.1, 0.0, 0.0))
    dt = 0.01
    for k in range(1, 501):
        c.update(k * dt, s, r)
        assert not c.limited
    assert c._ix == pytest.approx(0.1 * 5.0, rel=1e-9)
    assert c._iy == 0.0 and c._iz == 0.0
    # The integral acts on the output: ux = 4 * 0.1 + 1 * 0.5 = 0.9 -> theta_d = atan2(0.9, g).
    # (ux uses the integral before this update's integration step.)
    ix = c._ix
    tgt = c.position_loop(501 * dt, s, r)
    theta_d = euler_from_quaternion(*tgt.attitude_q)[1]
    assert theta_d == pytest.approx(math.atan2(0.4 + 1.0 * ix, G), abs=1e-12)
    assert theta_d == pytest.approx(math.atan2(0.9, G), abs=1e-9)
    for k in range(502, 3001):
        c.update(k * dt, s, r)
    assert c._ix == 2.0  # PIDGains.integral_limit_m_s2 / Ki
    # The clamp depends on Ki: with Ki = 4 the integral is clamped at 2 / 4 = 0.5 m s.
    c = PIDController(P, PIDGains(ki_pos=(4.0, 4.0, 4.0)))
    for k in range(1, 3001):
        c.update(k * dt, s, r)
    assert c._ix == 0.5


def test_no_integration_on_first_update_or_repeated_time():
    c = fresh()
    s, r = state(), ref((0.1, 0.2, 0.3))
    c.update(0.0, s, r)  # reset at t = 0: dt = 0
    c.update(0.0, s, r)
    assert (c._ix, c._iy, c._iz) == (0.0, 0.0, 0.0)
    c.update(0.5, s, r)
    assert (c._ix, c._iy, c._iz) == pytest.approx((0.05, 0.1, 0.15), rel=1e-12)


# --- attitude part (P5) -------------------------------------------------------------

def test_roll_error_gives_proportional_torque():
    # phi_d = 0 (hover on the waypoint), phi = -0.1, zero rates: e_phi = 0.1 ->
    # U_phi = Ixx * 400 * 0.1 = 0.0311 * 40 = 1.244 N m; no pitch or yaw torque.
    c = fresh()
    w = c.update(0.0, state(euler=(-0.1, 0.0, 0.0)), ref((0.0, 0.0, 0.0)))
    assert w.torque_Nm[0] == pytest.approx(P.Ixx_kg_m2 * 400.0 * 0.1, rel=1e-14)
    assert w.torque_Nm[0] == pytest.approx(1.244, rel=1e-12)
    assert w.torque_Nm[1] == 0.0 and w.torque_Nm[2] == 0.0


def test_roll_error_through_attitude_loop():
    # Target roll 0.1 from a level vehicle: U_phi = 1.244 N m; thrust passed through.
    c = fresh()
    w = c.attitude_loop(0.0, state(), AttitudeTarget(7.0, quaternion_from_euler(0.1, 0.0, 0.0)))
    assert w.thrust_N == 7.0
    assert w.torque_Nm[0] == pytest.approx(1.244, rel=1e-12)
    assert w.torque_Nm[1] == pytest.approx(0.0, abs=1e-14)
    assert w.torque_Nm[2] == pytest.approx(0.0, abs=1e-14)


def test_rate_damping():
    # Level, zero error, p = 1 rad/s: phidot = p -> U_phi = -Ixx * 40 * 1 = -1.244 N m.
    # r = 1 rad/s: psidot = r -> U_psi = -Izz * 20 * 1 = -1.244 N m.
    c = fresh()
    w = c.update(0.0, state(rates=(1.0, 0.0, 1.0)), ref((0.0, 0.0, 0.0)))
    assert w.torque_Nm[0] == pytest.approx(-P.Ixx_kg_m2 * 40.0, rel=1e-14)
    assert w.torque_Nm[2] == pytest.approx(-P.Izz_kg_m2 * 20.0, rel=1e-14)
    assert w.torque_Nm[1] == pytest.approx(0.0, abs=1e-15)


def test_yaw_error_wraps():
    # psi_d - psi = (pi - 0.05) - (-pi + 0.05) = 2 pi - 0.1 -> wrapped to -0.1:
    # U_psi = Izz * 100 * (-0.1) = 0.0622 * (-10) = -0.622 N m (not +38.4 N m).
    s = state(euler=(0.0, 0.0, -math.pi + 0.05))
    w = fresh().update(0.0, s, ref((0.0, 0.0, 0.0), yaw=math.pi - 0.05))
    assert w.torque_Nm[2] == pytest.approx(P.Izz_kg_m2 * 100.0 * -0.1, rel=1e-9)
    assert w.torque_Nm[2] == pytest.approx(-0.622, rel=1e-9)
    # ... and the same in the batch form.
    b = PIDController(P)
    sb = State(0.0, (np.zeros(2),) * 3, (np.zeros(2),) * 3, quaternion_from_euler(*(np.array([0.0, 0.0]),
               np.zeros(2), np.array([-math.pi + 0.05, 0.3]))),
               (np.zeros(2), np.zeros(2), np.array([-math.pi + 0.05, 0.3])), (np.zeros(2),) * 3)
    b.reset(sb, 0.0)
    wb = b.update(0.0, sb, Reference((np.zeros(2),) * 3, yaw_rad=np.array([math.pi - 0.05, 0.2])))
    np.testing.assert_allclose(wb.torque_Nm[2], [-0.622, P.Izz_kg_m2 * 100.0 * -0.1], rtol=1e-9)


# --- batch form, composition -----------------------------------------------------------

RNG = np.random.default_rng(20240607)
N = 7
BATCH_STATES = [
    dict(pos=RNG.uniform(-2, 2, 3), vel=RNG.uniform(-1, 1, 3), euler=RNG.uniform(-0.4, 0.4, 3),
         rates=RNG.uniform(-1, 1, 3))
    for _ in range(N)
]
BATCH_STATES[0] = dict(pos=np.zeros(3), vel=np.zeros(3), euler=np.zeros(3), rates=np.zeros(3))
BATCH_REFS = [(RNG.uniform(-2, 2, 3), RNG.uniform(-3, 3)) for _ in range(N)]
BATCH_REFS[0] = (np.zeros(3), 0.0)  # hover on the waypoint
BATCH_REFS[1] = (np.array([20.0, -5.0, 1.0]), 0.3)  # tilt-clamped
BATCH_REFS[2] = (np.array([0.0, 0.0, 50.0]), 0.0)  # thrust-capped


def _vehicle(i, t, drift=0.0):
    d = BATCH_STATES[i]
    e = d["euler"] + drift
    return state(tuple(float(v) for v in d["pos"] + drift), tuple(float(v) for v in d["vel"]),
                 tuple(float(v) for v in e), tuple(float(v) for v in d["rates"]), t)


def _batch(t, drift=0.0):
    singles = [_vehicle(i, t, drift) for i in range(N)]
    col = lambda get, j: np.array([get(s)[j] for s in singles])  # noqa: E731
    return State(t, tuple(col(lambda s: s.position_m, j) for j in range(3)),
                 tuple(col(lambda s: s.velocity_m_s, j) for j in range(3)),
                 tuple(col(lambda s: s.attitude_q, j) for j in range(4)),
                 tuple(col(lambda s: s.euler_rad, j) for j in range(3)),
                 tuple(col(lambda s: s.body_rates_rad_s, j) for j in range(3)))


@pytest.mark.parametrize("gains", [PIDGains(), PIDGains(ki_att=5.0)], ids=["default", "ki_att"])
def test_batch_matches_float_calls(gains):
    tmax = P.thrust_max_N
    batch = PIDController(P, gains, thrust_max_N=tmax)
    batch.reset(_batch(0.0), 0.0)
    singles = [PIDController(P, gains, thrust_max_N=tmax) for _ in range(N)]
    for i, c in enumerate(singles):
        c.reset(_vehicle(i, 0.0), 0.0)
    ref_b = Reference(tuple(np.array([r[0][j] for r in BATCH_REFS]) for j in range(3)),
                      yaw_rad=np.array([r[1] for r in BATCH_REFS]))
    for step, t in enumerate((0.0, 0.01, 0.02, 0.05)):  # integrators act from the 2nd update
        drift = 0.01 * step
        wb = batch.update(t, _batch(t, drift), ref_b)
        for i, c in enumerate(singles):
            w = c.update(t, _vehicle(i, t, drift), Reference(tuple(float(v) for v in BATCH_REFS[i][0]),
                                                             yaw_rad=float(BATCH_REFS[i][1])))
            np.testing.assert_allclose(wb.thrust_N[i], w.thrust_N, rtol=1e-14, atol=1e-15)
            np.testing.assert_allclose([u[i] for u in wb.torque_Nm], w.torque_Nm, rtol=1e-14, atol=1e-15)
            assert bool(batch.limited[i]) == bool(c.limited)
    assert list(batch.limited[:3]) == [False, True, True]
    # vehicle 0 hovers on its waypoint at a level attitude: exactly (m g, 0, 0, 0)
    wb0 = PIDController(P, gains).update(0.0, _batch(0.0), ref_b)
    assert wb0.thrust_N[0] == MG and [u[0] for u in wb0.torque_Nm] == [0.0, 0.0, 0.0]


def test_position_and_attitude_loops_compose_to_update():
    for i in range(N):
        a, b = fresh(thrust_max_N=P.thrust_max_N), fresh(thrust_max_N=P.thrust_max_N)
        r = Reference(tuple(float(v) for v in BATCH_REFS[i][0]), yaw_rad=float(BATCH_REFS[i][1]))
        for step, t in enumerate((0.0, 0.01, 0.02)):
            s = _vehicle(i, t, 0.01 * step)
            w = a.update(t, s, r)
            w2 = b.attitude_loop(t, s, b.position_loop(t, s, r))
            assert w2.thrust_N == pytest.approx(w.thrust_N, abs=1e-12)
            assert w2.torque_Nm == pytest.approx(w.torque_Nm, abs=1e-12)
            assert a.limited == b.limited


# --- gains validation ------------------------------------------------------------------

@pytest.mark.parametrize("kw", [
    dict(kp_att=-1.0), dict(kd_att=float("nan")), dict(kp_yaw=float("inf")),
    dict(kp_pos=(4.0, -4.0, 4.0)), dict(ki_pos=(1.0, float("nan"), 1.0)), dict(kd_pos=-3.5),
    dict(kp_pos=(4.0, 4.0)), dict(integral_limit_m_s2=-2.0),
    dict(max_tilt_deg=0.0), dict(max_tilt_deg=90.0), dict(max_tilt_deg=float("nan")),
])
def test_gains_reject_bad_values(kw):
    with pytest.raises(ValueError):
        PIDGains(**kw)


def test_gains_accept_scalars_and_zeros():
    g = PIDGains(kp_pos=2.0, ki_pos=(0.0, 0.0, 0.0))
    c = PIDController(P, g)
    c.reset(state(), 0.0)
    w = c.update(0.0, state(), ref((0.0, 0.0, 1.0)))
    assert w.thrust_N == pytest.approx(M * (2.0 + G), rel=1e-15)
    c.update(1.0, state(), ref((0.0, 0.0, 1.0)))
    assert c._iz == 0.0  # Ki = 0: the integrator clamp is 0


def test_rate_setpoint_from_torque_inverts_a_first_order_rate_loop():
    """w_sp = w + alpha / K with alpha from eq (2): a rate loop dw/dt = K (w_sp - w) then gives
    exactly the angular acceleration the torque asks for."""
    from mavquad.control.rates import rate_setpoint_from_torque
    from mavquad.vehicle import THESIS_QUADROTOR as P

    w = (0.3, -0.2, 0.5)
    tau = (0.01, -0.02, 0.003)
    k = 25.0
    sp = rate_setpoint_from_torque(P, w, tau, k)
    alpha = [k * (s - x) for s, x in zip(sp, w)]
    ix, iy, iz = P.Ixx_kg_m2, P.Iyy_kg_m2, P.Izz_kg_m2
    p, q, r = w
    # I alpha + w x (I w) == tau
    assert abs(ix * alpha[0] + (q * iz * r - r * iy * q) - tau[0]) < 1e-12
    assert abs(iy * alpha[1] + (r * ix * p - p * iz * r) - tau[1]) < 1e-12
    assert abs(iz * alpha[2] + (p * iy * q - q * ix * p) - tau[2]) < 1e-12
    assert rate_setpoint_from_torque(P, w, (0.0, 0.0, 0.0), k) != w  # gyroscopic term still acts
