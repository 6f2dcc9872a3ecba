"""mavquad.control.hosmc: Design I (spec §4) at fixed states, hand-computed, plus closed loops.

Thesis vehicle: m = 1.08 kg, g = 9.81, Ixx = Iyy = 0.0311, Izz = 0.0622 kg m². Default gains
(spec §10.1): position lambda = 1, K1 = 40, K2 = 1 (sat S), K3 = 0.5 (sat dS), K4 = 6, eta =
0.05; roll/pitch lambda = 20, K1 = 1600, K2 = 2, K3 = 80 (dS), K4 = 1 (sat dS); yaw lambda =
5, (100, 0.5, 20, 0.5); sat(s) = s / (|s| + eta). The controller starts with T = m g,
phi_des = theta_des = 0, tau = 0; its first call (dt = 0) integrates nothing.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from mavquad.control.hosmc import HOSMCController, HOSMCGains
from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import euler_rates_from_body_rates, quaternion_from_euler
from mavquad.vehicle import THESIS_QUADROTOR as P
from studies.direct import Scenario, fly

M, G = P.mass_kg, P.g_m_s2
IXX, IYY, IZZ = P.Ixx_kg_m2, P.Iyy_kg_m2, P.Izz_kg_m2


def sat(s, eta=0.05):
    return s / (abs(s) + eta)


def state(pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0),
          acc=(0.0, 0.0, 0.0), alpha=(0.0, 0.0, 0.0), t=0.0) -> State:
    return State(t, tuple(pos), tuple(vel), quaternion_from_euler(*euler), tuple(euler), tuple(rates),
                 tuple(acc), tuple(alpha))


def fresh(gains=HOSMCGains(), **kw) -> HOSMCController:
    c = HOSMCController(P, gains, **kw)
    c.reset(state(), 0.0)
    return c


# --- (9), (10), (15): altitude ---------------------------------------------------------

def test_altitude_law_15_at_hover_below_the_waypoint():
    # z_des - z = 1, level, at rest: S_z = lambda * 1 = 1 (9), dS_z/dt = 0 (10); model zddot = 0.
    # (15): Tdot = m / 1 * (K1 S + K2 sat(S) + K3 sat(0) + K4 0) = 1.08 (40 + 1/1.05) = 44.228571 N/s.
    c = fresh()
    c.update(0.0, state(), Reference((0.0, 0.0, 1.0)))
    assert c.Tdot == pytest.approx(1.08 * (40.0 + 1.0 / 1.05), rel=1e-14)
    assert c.Tdot == pytest.approx(44.228571428571, rel=1e-12)
    assert c.internals()["S_z"] == 1.0 and c.internals()["Sd_z"] == 0.0
    assert c.thetadot_des == 0.0 and c.phidot_des == 0.0


def test_altitude_law_15_tilted_with_pitch_rate():
    # At the waypoint, pitched theta = 0.1 with q = 0.2 (= thetadot at phi = 0), T = m g, measured
    # vertical acceleration = model = g (cos 0.1 - 1) (no disturbance):
    # S_z = 0, dS_z/dt = -a_z; (15): Tdot = m / cos(0.1) * (T thetadot sin(0.1) / m
    #     + lambda (0 - a_z) + K3 sat(dS) + K4 dS).
    th, q = 0.1, 0.2
    az = G * (math.cos(th) - 1.0)
    c = fresh()
    c.update(0.0, state(euler=(0.0, th, 0.0), rates=(0.0, q, 0.0), acc=(G * math.sin(th), 0.0, az)),
             Reference((0.0, 0.0, 0.0)))
    sd = -az
    expected = M / math.cos(th) * (M * G * q * math.sin(th) / M + 1.0 * (0.0 - az) + 0.5 * sat(sd) + 6.0 * sd)
    assert c.Tdot == pytest.approx(expected, rel=1e-13)
    assert c.Tdot == pytest.approx(0.85361452, rel=1e-6)


# --- (17), (18): x -------------------------------------------------------------------

def test_x_law_18_position_error():
    # x_des - x = 1: S_x = 1, dS_x/dt = 0; Tdot = 0 (z on the waypoint).
    # (18): thetadot_des = m / (T c c) (K1 + K2 sat(1)) = (40 + 1/1.05) / g = 4.174555 rad/s.
    c = fresh()
    c.update(0.0, state(), Reference((1.0, 0.0, 0.0)))
    assert c.Tdot == 0.0
    assert c.thetadot_des == pytest.approx((40.0 + 1.0 / 1.05) / G, rel=1e-14)
    assert c.thetadot_des == pytest.approx(4.1745546, rel=1e-7)


def test_x_law_18_acceleration_feedback():
    # On the waypoint, a wind pushes ax = 0.5 m/s² (measured, A-7): S_x = 0, dS_x/dt = -0.5;
    # model xddot = 0: thetadot_des = (K3 sat(-0.5) + K4 (-0.5)) / g = -(0.5 * 0.5/0.55 + 3) / g.
    c = fresh()
    c.update(0.0, state(acc=(0.5, 0.0, 0.0)), Reference((0.0, 0.0, 0.0)))
    assert c.thetadot_des == pytest.approx((0.5 * sat(-0.5) + 6.0 * -0.5) / G, rel=1e-14)
    assert c.thetadot_des == pytest.approx(-0.3521452, rel=1e-6)


# --- (19), (20): y -------------------------------------------------------------------

def test_y_law_20_rolls_negative_for_a_plus_y_error():
    # y_des - y = 1: phidot_des = m / T (-K1 S - K2 sat(S)) = -(40 + 1/1.05) / g (yddot = -g phi).
    c = fresh()
    c.update(0.0, state(), Reference((0.0, 1.0, 0.0)))
    assert c.phidot_des == pytest.approx(-(40.0 + 1.0 / 1.05) / G, rel=1e-14)


def test_y_law_20_with_tdot_and_roll():
    # Rolled phi = 0.2 (rates 0), below the waypoint by 1 m: Tdot from (15) enters (20) through
    # -Tdot sin(phi)/m; the model yddot = -(T/m) sin(phi); the measured acceleration equals it.
    phi = 0.2
    T = M * G
    ay, az = -(T / M) * math.sin(phi), (T / M) * math.cos(phi) - G
    c = fresh()
    c.update(0.0, state(euler=(phi, 0.0, 0.0), acc=(0.0, ay, az)), Reference((0.0, 0.0, 1.0)))
    s_z, sd_z = 1.0, -az
    tdot = M / math.cos(phi) * (1.0 * (0.0 - az) + 40.0 * s_z + sat(s_z) + 0.5 * sat(sd_z) + 6.0 * sd_z)
    assert c.Tdot == pytest.approx(tdot, rel=1e-13)
    s_y, sd_y = 0.0, -ay  # (19) with the measured acceleration
    phidot = M / (T * math.cos(phi)) * (-tdot * math.sin(phi) / M - 1.0 * (0.0 - ay) - 0.0 - sat(s_y)
                                        - 0.5 * sat(sd_y) - 6.0 * sd_y)
    assert c.phidot_des == pytest.approx(phidot, rel=1e-12)


# --- (21)-(26): attitude -----------------------------------------------------------------

def test_attitude_laws_22_24_26_with_gyroscopic_terms():
    # Desired phi = 0.1 (rates 0), level vehicle with body rates (0.1, 0.3, 0.2) = Euler rates,
    # tau = 0; measured angular acceleration = model: pdot = (Iyy-Izz)/Ixx q r = -0.06,
    # qdot = (Izz-Ixx)/Iyy r p = 0.02, rdot = 0.
    p, q, r = 0.1, 0.3, 0.2
    pd, qd, rd = (IYY - IZZ) / IXX * q * r, (IZZ - IXX) / IYY * r * p, 0.0
    assert (pd, qd) == pytest.approx((-0.06, 0.02), rel=1e-12)
    c = fresh()
    c.attitude_loop(0.0, state(rates=(p, q, r), alpha=(pd, qd, rd)),
                    AttitudeTarget(M * G, quaternion_from_euler(0.1, 0.0, 0.0)))
    # Roll (21), (22): S = (0 - 0.1) + 20 * 0.1 = 1.9; dS = -pdot + 20 (0 - 0.1) = -1.94.
    s, sd = 1.9, 0.06 - 2.0
    gyro = -(qd * r + q * rd) * (IYY - IZZ) / IXX
    assert gyro == pytest.approx(0.004, rel=1e-12)
    taudot_phi = IXX * (gyro + 20.0 * (0.0 - pd) + 1600.0 * s + 2.0 * sat(s) + 80.0 * sd + 1.0 * sat(sd))
    assert c.taudot_phi == pytest.approx(taudot_phi, rel=1e-12)
    assert c.taudot_phi == pytest.approx(89.785011, rel=1e-6)
    # Pitch (23), (24): S = -0.3, dS = -0.02 + 20 (0 - 0.3) = -6.02.
    s, sd = -0.3, -0.02 - 6.0
    taudot_theta = IYY * (-(rd * p + r * pd) * (IZZ - IXX) / IYY + 20.0 * (0.0 - qd)
                          + 1600.0 * s + 2.0 * sat(s) + 80.0 * sd + 1.0 * sat(sd))
    assert c.taudot_theta == pytest.approx(taudot_theta, rel=1e-12)
    # Yaw (25), (26) [CORR C-2: K_psi gains]: S = -0.2, dS = -0 + 5 (0 - 0.2) = -1; Ixx = Iyy: no coupling.
    s, sd = -0.2, -1.0
    taudot_psi = IZZ * (5.0 * (0.0 - rd) + 100.0 * s + 0.5 * sat(s) + 20.0 * sd + 0.5 * sat(sd))
    assert c.taudot_psi == pytest.approx(taudot_psi, rel=1e-12)
    i = c.internals()
    assert (i["S_phi"], i["Sd_phi"], i["S_theta"], i["S_psi"]) == pytest.approx((1.9, -1.94, -0.3, -0.2), rel=1e-12)


def test_states_are_integrated_explicitly_and_applied():
    # Fig. 2: the applied inputs are the integrator states; each call first advances them by
    # dt * (derivative of the previous call).
    c = fresh()
    ref = Reference((0.0, 0.0, 1.0))
    w0 = c.update(0.0, state(), ref)
    assert w0.thrust_N == M * G and w0.torque_Nm == (0.0, 0.0, 0.0)
    tdot0 = c.Tdot
    w1 = c.update(0.004, state(t=0.004), ref)
    assert w1.thrust_N == pytest.approx(M * G + 0.004 * tdot0, rel=1e-15)


def test_attitude_loop_reads_the_desired_rates_from_the_feed_forward():
    # position_loop sends thetadot_des (18) as the body-rate feed-forward; attitude_loop on it
    # gives the same torques as update.
    st = state(pos=(0.2, -0.1, 0.3), vel=(0.1, 0.2, -0.1), euler=(0.05, -0.03, 0.02), rates=(0.1, -0.2, 0.05),
               acc=(0.3, -0.2, 0.1), alpha=(0.5, -0.4, 0.1))
    ref = Reference((1.0, 1.0, 1.0))
    a, b = fresh(), fresh()
    for t in (0.0, 0.004, 0.008):
        w = a.update(t, st._replace(t_s=t), ref)
        tgt = b.position_loop(t, st._replace(t_s=t), ref)
        w2 = b.attitude_loop(t, st._replace(t_s=t), tgt)
        assert w2.thrust_N == w.thrust_N
        assert w2.torque_Nm == pytest.approx(w.torque_Nm, rel=1e-9, abs=1e-12)


def test_needs_the_measured_accelerations():
    c = fresh()
    with pytest.raises(ValueError, match="acceleration"):
        c.update(0.0, State(0.0, (0.0,) * 3, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3),
                 Reference((1.0, 1.0, 1.0)))
    assert {"acceleration", "angular_acceleration"} <= set(HOSMCController.telemetry_needs)


def test_batch_equals_floats():
    st = state(pos=(0.2, -0.1, 0.3), vel=(0.1, 0.2, -0.1), euler=(0.05, -0.03, 0.02), rates=(0.1, -0.2, 0.05),
               acc=(0.3, -0.2, 0.1), alpha=(0.5, -0.4, 0.1))
    ref = Reference((1.0, 1.0, 1.0))
    b = lambda v: tuple(np.array([a, a]) for a in v)  # noqa: E731
    stb = State(0.0, *(b(f) for f in st[1:]))
    single, batch = HOSMCController(P), HOSMCController(P)
    single.reset(st, 0.0)
    batch.reset(stb, 0.0)
    for t in (0.0, 0.004):
        w1 = single.update(t, st._replace(t_s=t), ref)
        w2 = batch.update(t, stb._replace(t_s=t), Reference(b(ref.position_m)))
    assert w2.thrust_N == pytest.approx(np.array([w1.thrust_N] * 2), rel=1e-12)
    for x, v in zip(w2.torque_Nm, w1.torque_Nm):
        assert x == pytest.approx(np.array([v, v]), rel=1e-9)


def test_internals_names_fit_named_value_float():
    c = fresh()
    c.update(0.0, state(), Reference((1.0, 1.0, 1.0)))
    out = c.internals()
    assert {"S_z", "Sd_z", "S_phi", "T", "phi_des", "theta_des", "tau_phi", "L_z"} <= set(out)
    assert all(len(k) <= 10 and isinstance(v, float) for k, v in out.items())


# --- Lyapunov function (13) along disturbance-free runs ---------------------------------

class _LyapunovLog(HOSMCController):
    def reset(self, state, t):
        super().reset(state, t)
        self.L = []

    def update(self, t, state, reference):
        w = super().update(t, state, reference)
        self.L.append(self.lyapunov_z())
        return w


@pytest.mark.parametrize("sign_z", [False, True])
def test_lyapunov_13_decreases_without_disturbance(sign_z):
    # (16) with D = 0: dL/dt = -K3 |dS| - K4 dS^2 <= 0 (sign), and with sat the same holds for
    # L with K2 (|S| - eta ln(1 + |S|/eta)) as its middle term. Measured on D1-0 (1 kHz,
    # ideal actuators): with sat L never rises by more than 5e-9 (2e-10 of L(0)) between
    # steps; with sign() the discrete-time chattering lets it rise by up to ~1e-4 (5e-6 of
    # L(0)) per step once it reaches the chattering floor.
    g = HOSMCGains(eta_S_pos=(0.05, 0.05, 0.0), eta_Sd_pos=(0.05, 0.05, 0.0)) if sign_z else HOSMCGains()
    c = _LyapunovLog(P, g)
    res = fly(c, Scenario(duration_s=15.0))
    assert not res.diverged
    L = np.array(c.L)
    l0 = 0.5 * 40.0 * 1.0 + 1.0 * (1.0 if sign_z else 1.0 - 0.05 * math.log1p(1.0 / 0.05))
    assert L[0] == pytest.approx(l0, rel=1e-12)  # S_z = lambda * 1 = 1, dS_z = 0
    rise = np.diff(L).max() / L[0]
    if sign_z:
        assert rise < 1e-4 and L[-1] < 1e-5 * L[0]
    else:
        assert rise < 1e-8 and L[-1] < 1e-12 * L[0]
    assert L[1000] < 0.01 * L[0]  # mostly gone after 1 s
    # Decreasing at the scale of 0.5 s windows until it reaches the floor.
    w = L[::500]
    assert all(b <= a for a, b in zip(w, w[1:]) if a > 1e-6 * L[0])


# --- anti-windup with saturating motors (spec §2.7, A-3) --------------------------------

class _BoundsLog(HOSMCController):
    def reset(self, state, t):
        super().reset(state, t)
        self.peak = {"T_lo": math.inf, "T_hi": -math.inf, "tilt_des": 0.0}

    def update(self, t, state, reference):
        w = super().update(t, state, reference)
        pk = self.peak
        pk["T_lo"], pk["T_hi"] = min(pk["T_lo"], self.T), max(pk["T_hi"], self.T)
        pk["tilt_des"] = max(pk["tilt_des"], abs(self.phi_des), abs(self.theta_des))
        f = (w.thrust_N / 4 - w.torque_Nm[1] / (2 * P.arm_length_m), w.thrust_N / 4 + w.torque_Nm[0] / (2 * P.arm_length_m))
        pk.setdefault("F", []).append(f)
        return w


def test_unprotected_hosmc_diverges_on_saturating_motors():
    # Spec §2.7/§12: the integrated inputs wind up; without the anti-windup (no thrust_max_N given
    # to the controller) the step to (1, 1, 1) diverges within a second (measured 0.80 s).
    res = fly(HOSMCController(P), Scenario(duration_s=5.0, saturate=True))
    assert res.diverged and float(res.reason.split("t = ")[1].split()[0]) < 1.5


@pytest.mark.parametrize("mission_gains", [False, True])
def test_anti_windup_d1_0_with_saturating_motors(mission_gains):
    # With thrust_max_N the integrators are clamped: D1-0 completes and reaches the waypoint,
    # T stays in [0.1, 0.9] thrust_max, the desired tilt within 35 deg, the commands within
    # [0, F_max] (so the motors never clip). Spec §10.1 gains and the tuned D1 gains.
    gains = HOSMCGains()
    if mission_gains:
        from mavquad.mission import load_mission
        from studies.reproduce import MISSIONS_DIR

        gains = load_mission(MISSIONS_DIR / "hosmc_waypoint.toml").controller.gains
    c = _BoundsLog(P, gains, thrust_max_N=P.thrust_max_N)
    res = fly(c, Scenario(duration_s=15.0, saturate=True, control_period_steps=4))
    assert not res.diverged
    assert res.record.position_m[-1] == pytest.approx((1.0, 1.0, 1.0), abs=0.02)
    tmax = P.thrust_max_N
    assert 0.1 * tmax - 1e-9 <= c.peak["T_lo"] and c.peak["T_hi"] <= 0.9 * tmax + 1e-9
    assert c.peak["tilt_des"] <= math.radians(35.0) + 1e-12
    F = np.array(res.record.motor_forces_N)
    assert F.min() >= -1e-9 and F.max() <= P.motor_force_max_N + 1e-9


def test_anti_windup_is_off_with_ideal_actuators():
    # No thrust_max_N: the thesis law, unclamped (the step spike exceeds F_max, spec §12).
    res = fly(HOSMCController(P), Scenario(duration_s=1.0))
    assert np.array(res.record.motor_forces_N).max() > P.motor_force_max_N


def test_gains_validation():
    with pytest.raises(ValueError, match="k_S_pos"):
        HOSMCGains(k_S_pos=(1.0, float("nan"), 1.0))
    with pytest.raises(ValueError, match="thrust_reserve_fraction"):
        HOSMCGains(thrust_reserve_fraction=0.6)
    assert replace(HOSMCGains(), eta_S_pos=(0.0,) * 3).eta_S_pos == (0.0, 0.0, 0.0)  # 0 = sign()


def test_euler_rates_used_in_the_surfaces():
    # (21) uses the Euler rate from (6), not the body rate: at phi = 0.3, theta = 0.2 with r = 1,
    # phidot = p + (sin phi q + cos phi r) tan theta.
    phi, th = 0.3, 0.2
    c = fresh()
    c.attitude_loop(0.0, state(euler=(phi, th, 0.0), rates=(0.0, 0.0, 1.0)),
                    AttitudeTarget(M * G, quaternion_from_euler(phi, th, 0.0)))
    phidot, _, _ = euler_rates_from_body_rates(phi, th, 0.0, 0.0, 1.0)
    assert phidot == pytest.approx(math.cos(phi) * math.tan(th), rel=1e-12)
    assert c.internals()["S_phi"] == pytest.approx(-phidot, rel=1e-9)


# --- the acceleration signal of dS/dt (gains.accel_signal) ----------------------------------

def test_accel_signal_defaults_to_the_measured_acceleration():
    # The thesis: the State's acceleration as it comes (test_x_law_18_acceleration_feedback
    # pins the law with it); an explicit "measured" is the same controller.
    assert HOSMCGains().accel_signal == "measured" and HOSMCGains().accel_cutoff_hz == 30.0
    a, b = fresh(), fresh(replace(HOSMCGains(), accel_signal="measured"))
    for c in (a, b):
        for k in range(3):
            c.update(0.004 * k, state(vel=(0.1, 0.0, 0.0), euler=(0.02, 0.05, 0.3), acc=(0.5, -0.2, 0.3 * k)),
                     Reference((1.0, 1.0, 1.0)))
    assert a.internals() == b.internals()
    assert set(a.telemetry_needs) == set(b.telemetry_needs) >= {"acceleration", "angular_acceleration"}


def test_accel_signal_lowpass_by_hand():
    # First call: the filter starts at the sample, 0.5 m/s² (= "measured"). Second call 4 ms later
    # with 1.5 m/s²: k = 1 - exp(-2 pi 30 * 0.004) = 0.529510, y = 0.5 + k * 1.0 = 1.029510.
    # On the waypoint, at rest, level, T = m g (Tdot = 0): thetadot_des = (K3 sat(-y) + K4 (-y)) / g.
    c = fresh(replace(HOSMCGains(), accel_signal="lowpass"))
    c.update(0.0, state(acc=(0.5, 0.0, 0.0)), Reference((0.0, 0.0, 0.0)))
    assert c.thetadot_des == pytest.approx((0.5 * sat(-0.5) + 6.0 * -0.5) / G, rel=1e-14)
    c.update(0.004, state(acc=(1.5, 0.0, 0.0), t=0.004), Reference((0.0, 0.0, 0.0)))
    k = 1.0 - math.exp(-2.0 * math.pi * 30.0 * 0.004)
    assert k == pytest.approx(0.529510, abs=1e-6)
    y = 0.5 + k * 1.0
    assert c.internals()["Sd_x"] == pytest.approx(-y, rel=1e-14)
    assert c.thetadot_des == pytest.approx((0.5 * sat(-y) + 6.0 * -y) / G, rel=1e-12)
    assert c.thetadot_des == pytest.approx(-0.678278, rel=1e-6)  # -(0.5 * 0.953683 + 6.17706) / 9.81
    # A lower cut-off filters more: 5 Hz, k = 1 - exp(-2 pi 5 * 0.004) = 0.118089.
    c5 = fresh(replace(HOSMCGains(), accel_signal="lowpass", accel_cutoff_hz=5.0))
    c5.update(0.0, state(acc=(0.5, 0.0, 0.0)), Reference((0.0, 0.0, 0.0)))
    c5.update(0.004, state(acc=(1.5, 0.0, 0.0), t=0.004), Reference((0.0, 0.0, 0.0)))
    assert c5.internals()["Sd_x"] == pytest.approx(-(0.5 + 0.118089), abs=1e-6)


def test_accel_signal_lowpass_white_noise_sigma():
    # White noise held for 5 steps of 4 ms (a 50 Hz HIGHRES_IMU read at 250 Hz), sigma 1 m/s²:
    # the filter's output sigma drops with the cut-off, its mean stays. Per 20 ms sample the
    # filter is y' = a y + (1 - a) u with a = exp(-2 pi fc 0.02), sigma_y^2 = (1 - a) / (1 + a):
    # 30 Hz: a = 0.023, sigma ~0.98 at the sample ends (less between); 5 Hz: a = 0.533, ~0.55.
    rng = np.random.default_rng(1)
    samples = np.repeat(rng.normal(0.0, 1.0, 4000), 5) + 2.0
    out = {}
    for fc in (30.0, 5.0):
        c = fresh(replace(HOSMCGains(), accel_signal="lowpass", accel_cutoff_hz=fc))
        ys = []
        for i, a in enumerate(samples):
            c.update(0.004 * i, state(acc=(float(a), 0.0, 0.0), t=0.004 * i), Reference((0.0, 0.0, 0.0)))
            ys.append(-c.internals()["Sd_x"])
        ys = np.array(ys[200:])
        out[fc] = (ys.mean(), ys.std())
    assert out[30.0][0] == pytest.approx(2.0, abs=0.1) and out[5.0][0] == pytest.approx(2.0, abs=0.1)
    assert 0.8 < out[30.0][1] < 1.0 and 0.45 < out[5.0][1] < 0.6


def test_accel_signal_model_by_hand():
    # "model": a = R e3 T / m - g e3 from the thrust state (T = m g at reset) and the measured
    # attitude; the measured acceleration (here absurd) is not read. Pitched 0.1 rad, yawed 0.5:
    # world a = g sin 0.1 (cos 0.5, sin 0.5, .) and a_z = g (cos 0.1 - 1); in the frame of the
    # heading a_x = g sin 0.1, a_y = 0. On the waypoint, at rest: dS/dt = -a.
    c = fresh(replace(HOSMCGains(), accel_signal="model"))
    c.update(0.0, state(euler=(0.0, 0.1, 0.5), acc=(50.0, -50.0, 50.0)), Reference((0.0, 0.0, 0.0), yaw_rad=0.5))
    s = c.internals()
    assert s["Sd_x"] == pytest.approx(-G * math.sin(0.1), rel=1e-12)
    assert s["Sd_y"] == pytest.approx(0.0, abs=1e-12)
    assert s["Sd_z"] == pytest.approx(-G * (math.cos(0.1) - 1.0), rel=1e-9)
    assert s["Sd_x"] == pytest.approx(-0.979366, rel=1e-6)
    # Rolled 0.2 rad (level pitch): a_y = -g sin 0.2 (y left, roll right-wing-down moves -y).
    c = fresh(replace(HOSMCGains(), accel_signal="model"))
    c.update(0.0, state(euler=(0.2, 0.0, 0.0)), Reference((0.0, 0.0, 0.0)))
    assert c.internals()["Sd_y"] == pytest.approx(G * math.sin(0.2), rel=1e-12)


def test_accel_signal_model_needs_no_imu():
    c = fresh(replace(HOSMCGains(), accel_signal="model"))
    assert "acceleration" not in c.telemetry_needs and "angular_acceleration" in c.telemetry_needs
    assert "acceleration" in HOSMCController.telemetry_needs  # the class (and "measured") still do
    no_imu = State(0.0, (0.0,) * 3, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3, None, (0.0,) * 3)
    c.update(0.0, no_imu, Reference((0.0, 0.0, 1.0)))
    assert c.Tdot == pytest.approx(1.08 * (40.0 + 1.0 / 1.05), rel=1e-14)  # as with the true a = 0
    with pytest.raises(ValueError, match="accel_signal = 'model'"):
        fresh(replace(HOSMCGains(), accel_signal="lowpass")).update(0.0, no_imu, Reference((0.0, 0.0, 1.0)))


def test_accel_signal_complementary_by_hand():
    # The model's acceleration plus the low-passed (measured - model). Level, T = m g: model a = 0.
    # First call: the filter starts at measured - model = 0.5, so a = 0.5 (= "measured"). 4 ms later
    # with 1.5 m/s² at 0.3 Hz: k = 1 - exp(-2 pi 0.3 * 0.004) = 0.0075118, a = 0.5 + k * 1.0.
    c = fresh(replace(HOSMCGains(), accel_signal="complementary", accel_cutoff_hz=0.3))
    assert "acceleration" in c.telemetry_needs
    c.update(0.0, state(acc=(0.5, 0.0, 0.0)), Reference((0.0, 0.0, 0.0)))
    assert c.internals()["Sd_x"] == pytest.approx(-0.5, rel=1e-14)
    c.update(0.004, state(acc=(1.5, 0.0, 0.0), t=0.004), Reference((0.0, 0.0, 0.0)))
    k = 1.0 - math.exp(-2.0 * math.pi * 0.3 * 0.004)
    assert k == pytest.approx(0.0075118, rel=1e-4)
    assert c.internals()["Sd_x"] == pytest.approx(-(0.5 + k), rel=1e-13)
    # A constant offset between IMU and model (a thrust-model error) is taken up by the filter:
    # after 20 s of 1.5 m/s² measured against a = 0, dS/dt = -1.5 (to 1e-6).
    for i in range(2, 5001):
        c.update(0.004 * i, state(acc=(1.5, 0.0, 0.0), t=0.004 * i), Reference((0.0, 0.0, 0.0)))
    assert c.internals()["Sd_x"] == pytest.approx(-1.5 + 1.0 * math.exp(-2 * math.pi * 0.3 * 0.004 * 4999), abs=1e-9)


@pytest.mark.parametrize("signal", ["lowpass", "model", "complementary"])
def test_accel_signal_closed_loop_d1_0(signal):
    # The thesis step (D1-0, direct, ideal actuators): each signal reaches the waypoint.
    c = HOSMCController(P, replace(HOSMCGains(), accel_signal=signal))
    res = fly(c, Scenario(duration_s=15.0))
    err = np.linalg.norm(res.record.position_m[-1] - np.array([1.0, 1.0, 1.0]))
    assert not res.diverged and err < 0.02, (signal, err)


def test_accel_signal_validation():
    with pytest.raises(ValueError, match="accel_signal"):
        HOSMCGains(accel_signal="imu")
    for bad in (0.0, -1.0, float("nan"), 2000.0, True):
        with pytest.raises(ValueError, match="accel_cutoff_hz"):
            HOSMCGains(accel_cutoff_hz=bad)
