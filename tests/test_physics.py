"""Pin the maths of sitl.world.physics: the thesis quadrotor, eqs (1), (2), (6), RK4, ZOH inputs.

Frames: world ENU (z up), body FLU; motor 1 at +x_B, 2 at -y_B, 3 at -x_B, 4 at +y_B.
The reference solutions below are written out independently of the implementation
(Euler angles, rotation matrices), never by calling into sitl.world.physics internals.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mavquad.frames import euler_from_quaternion, quaternion_from_euler, rotation_matrix_from_quaternion
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams, motor_forces_from_wrench
from sitl.world.physics import (
    IDX,
    STATE_FIELDS,
    STATE_SIZE,
    External,
    Physics,
    batch,
    hover_state,
    rest_state,
    unbatch,
)

P = THESIS_QUADROTOR
# Spec §2.8, written out (not read back from the params object).
M, L, IXX, IYY, IZZ, KF, KM, G = 1.08, 0.12, 0.0311, 0.0311, 0.0622, 2.2e-4, 5.4e-6, 9.81
C = KM / KF
HOVER = M * G / 4
DT = 1e-3

IDEAL = Physics(P, saturate=False, ground=False)


def run(phys, state, cmd, n, ext=External()):
    for _ in range(n):
        state = phys.step(state, cmd, ext)
    return state


def test_state_layout():
    assert STATE_SIZE == 17 == len(STATE_FIELDS)
    assert [IDX[k] for k in ("x", "vx", "qw", "p", "f1", "f4")] == [0, 3, 6, 10, 13, 16]
    s = hover_state(P, 1.0, 2.0, 3.0, yaw_rad=0.4)
    assert len(s) == STATE_SIZE and s[:3] == (1.0, 2.0, 3.0)
    assert s[13:] == (P.hover_force_per_motor_N,) * 4
    assert euler_from_quaternion(*s[6:10])[2] == pytest.approx(0.4, abs=1e-15)
    r = rest_state(P, 1.0, 2.0, yaw_rad=0.4)
    assert r[:13] == hover_state(P, 1.0, 2.0, 0.0, yaw_rad=0.4)[:13] and r[13:] == (0.0,) * 4


# ---------------------------------------------------------------------------------------
# Equilibrium, free fall, torque steps, attitude -> acceleration direction
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, 1.1])
def test_hover_equilibrium(yaw):
    s0 = hover_state(P, 1.0, -2.0, 3.0, yaw_rad=yaw)
    s = run(IDEAL, s0, (HOVER,) * 4, 1000)
    for i in range(13):
        assert s[i] == pytest.approx(s0[i], abs=1e-12), STATE_FIELDS[i]


def test_free_fall_is_exact():
    s0 = hover_state(P, 0.0, 0.0, 0.0)
    for phys in (IDEAL, Physics(P, saturate=True, ground=False)):
        s = run(phys, s0, (0.0,) * 4, 1000)
        assert s[IDX["z"]] == pytest.approx(-G * 1.0**2 / 2, abs=1e-9)
        assert s[IDX["vz"]] == pytest.approx(-G * 1.0, abs=1e-9)
        assert s[0] == s[1] == s[3] == s[4] == 0.0
        assert s[6:13] == s0[6:13]


def _one_step_rates(forces):
    s = IDEAL.step(hover_state(P, z=10.0), forces)
    return tuple(v / DT for v in s[10:13]), s


@pytest.mark.parametrize("d", [0.05, 0.4, -0.3])
def test_roll_torque_step(d):
    (pd, qd, rd), s = _one_step_rates((HOVER, HOVER - d, HOVER, HOVER + d))
    assert pd == pytest.approx(2 * d * L / IXX, rel=1e-12)
    assert qd == 0.0 and rd == 0.0
    # Right-hand rule about +x_B: the +y_B side (motor 4) goes up, phi grows.
    phi, theta, psi = euler_from_quaternion(*s[6:10])
    assert math.copysign(1.0, phi) == math.copysign(1.0, d) and theta == 0.0 and psi == 0.0


@pytest.mark.parametrize("d", [0.05, 0.4, -0.3])
def test_pitch_torque_step(d):
    (pd, qd, rd), s = _one_step_rates((HOVER - d, HOVER, HOVER + d, HOVER))
    assert qd == pytest.approx(2 * d * L / IYY, rel=1e-12)
    assert pd == 0.0 and rd == 0.0
    phi, theta, psi = euler_from_quaternion(*s[6:10])
    assert math.copysign(1.0, theta) == math.copysign(1.0, d) and phi == 0.0 and psi == 0.0


@pytest.mark.parametrize("d", [0.05, 0.4, -0.3])
def test_yaw_torque_step(d):
    (pd, qd, rd), s = _one_step_rates((HOVER - d, HOVER + d, HOVER - d, HOVER + d))
    assert rd == pytest.approx(C * 4 * d / IZZ, rel=1e-12)
    assert pd == 0.0 and qd == 0.0
    # The collective thrust is unchanged: still hovering vertically.
    assert s[IDX["vz"]] == pytest.approx(0.0, abs=1e-14)


def test_external_body_torque_step():
    tx, ty, tz = 0.01, -0.02, 0.005
    s = IDEAL.step(hover_state(P, z=10.0), (HOVER,) * 4, External(tx_body_Nm=tx, ty_body_Nm=ty, tz_body_Nm=tz))
    pqr = np.array(s[10:13])
    # Gyroscopic terms are O(h^2) over the first step.
    np.testing.assert_allclose(pqr / DT, [tx / IXX, ty / IYY, tz / IZZ], rtol=1e-6)


def test_gyroscopic_terms_of_eq2():
    params = QuadrotorParams(Ixx_kg_m2=0.02, Iyy_kg_m2=0.035, Izz_kg_m2=0.05)
    phys = Physics(params, saturate=False, ground=False)
    p, q, r = 2.0, -3.0, 1.5
    s0 = hover_state(params, z=10.0)[:10] + (p, q, r) + (0.0,) * 4
    h = 1e-7
    s = Physics(params, dt_s=h, saturate=False, ground=False).step(s0, (0.0,) * 4)
    expect = ((0.035 - 0.05) / 0.02 * q * r, (0.05 - 0.02) / 0.035 * r * p, (0.02 - 0.035) / 0.05 * p * q)
    np.testing.assert_allclose((np.array(s[10:13]) - (p, q, r)) / h, expect, rtol=1e-6)
    assert phys.step(s0, (0.0,) * 4)[10] != p


@pytest.mark.parametrize("phi,theta", [(0.1, 0.0), (0.0, 0.1), (-0.2, 0.15)])
def test_tilt_direction_of_thrust(phi, theta):
    """Eq (1): R_BW [0, 0, T/m]; +phi (right-hand about x_B) pushes toward -y, +theta toward +x."""
    q = quaternion_from_euler(phi, theta, 0.0)
    s0 = (0.0, 0.0, 10.0, 0.0, 0.0, 0.0) + tuple(q) + (0.0, 0.0, 0.0) + (HOVER,) * 4
    s = IDEAL.step(s0, (HOVER,) * 4)
    a = np.array(s[3:6]) / DT
    expect = [G * math.cos(phi) * math.sin(theta), -G * math.sin(phi), G * math.cos(phi) * math.cos(theta) - G]
    np.testing.assert_allclose(a, expect, atol=1e-12)


def test_external_world_and_body_forces():
    ext = External(fx_world_N=0.5, fy_world_N=-0.25, fz_world_N=0.1, fz_body_N=0.3)
    q = quaternion_from_euler(0.0, 0.2, 0.0)
    s0 = (0.0, 0.0, 10.0, 0.0, 0.0, 0.0) + tuple(q) + (0.0, 0.0, 0.0) + (0.0,) * 4
    s = IDEAL.step(s0, (HOVER,) * 4, ext)
    t = 4 * HOVER + 0.3  # the body force adds to the thrust along z_B
    expect = [0.5 / M + t / M * math.sin(0.2), -0.25 / M, 0.1 / M + t / M * math.cos(0.2) - G]
    np.testing.assert_allclose(np.array(s[3:6]) / DT, expect, atol=1e-12)


# ---------------------------------------------------------------------------------------
# 5 s open-loop manoeuvre vs solve_ivp of the literal Euler-angle equations (1), (2), (6)
# ---------------------------------------------------------------------------------------


def _r_bw(phi, theta, psi):
    """Spec §2.2: R_BW = Rz(psi) Ry(theta) Rx(phi), written out."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cs, ss = math.cos(psi), math.sin(psi)
    return np.array([
        [ct * cs, sf * st * cs - cf * ss, cf * st * cs + sf * ss],
        [ct * ss, sf * st * ss + cf * cs, cf * st * ss - sf * cs],
        [-st, sf * ct, cf * ct],
    ])


def _euler_rhs(forces, ext):
    f1, f2, f3, f4 = forces
    thrust = f1 + f2 + f3 + f4 + ext.fz_body_N
    u_phi = (f4 - f2) * L + ext.tx_body_Nm
    u_theta = (f3 - f1) * L + ext.ty_body_Nm
    u_psi = C * (f2 + f4 - f1 - f3) + ext.tz_body_Nm
    w = np.array([ext.fx_world_N, ext.fy_world_N, ext.fz_world_N])

    def rhs(_t, s):
        _, _, _, vx, vy, vz, phi, theta, psi, p, q, r = s
        acc = _r_bw(phi, theta, psi) @ np.array([0.0, 0.0, thrust / M]) - np.array([0.0, 0.0, G]) + w / M  # (1)
        pd = u_phi / IXX + (IYY - IZZ) / IXX * q * r  # (2)
        qd = u_theta / IYY + (IZZ - IXX) / IYY * r * p
        rd = u_psi / IZZ + (IXX - IYY) / IZZ * p * q
        sf, cf, tt, ct = math.sin(phi), math.cos(phi), math.tan(theta), math.cos(theta)
        e6 = np.array([[1.0, sf * tt, cf * tt], [0.0, cf, -sf], [0.0, sf / ct, cf / ct]])  # (6)
        phid, thetad, psid = e6 @ np.array([p, q, r])
        return [vx, vy, vz, acc[0], acc[1], acc[2], phid, thetad, psid, pd, qd, rd]

    return rhs


def _manoeuvre():
    """20 segments of 0.25 s: doublets in roll, pitch, yaw, varying climb, disturbances."""
    doublet = (1.0, -1.0, -1.0, 1.0)
    amp = (2.0, 3.5, 1.5, 3.0, 4.0)
    segs = []
    for k in range(20):
        a, sgn = amp[k // 4], doublet[k % 4]
        wrench = (P.weight_N + 1.6 + 0.8 * math.sin(0.9 * k), 0.02 * a * sgn, -0.025 * a * sgn,
                  0.004 * a * sgn + 0.003)
        forces = motor_forces_from_wrench(P, *wrench)
        ext = External(fx_world_N=0.3 * math.cos(k), fy_world_N=-0.2, fz_world_N=0.1 * math.sin(2 * k),
                       fz_body_N=0.05 * math.sin(k), tx_body_Nm=0.003 * doublet[(k // 4) % 4] * sgn,
                       ty_body_Nm=-0.002 * sgn, tz_body_Nm=0.001)
        segs.append((0.25, forces, ext))
    return segs


def test_manoeuvre_matches_literal_euler_equations():
    phi0, theta0, psi0 = 0.05, -0.03, 0.3
    q0 = quaternion_from_euler(phi0, theta0, psi0)
    pqr0 = (0.02, -0.01, 0.05)
    s = (1.0, -2.0, 5.0, 0.2, -0.1, 0.05) + tuple(q0) + pqr0 + (0.0,) * 4
    ref = np.array([1.0, -2.0, 5.0, 0.2, -0.1, 0.05, phi0, theta0, psi0, *pqr0])
    max_tilt = max_rate = 0.0
    t = 0.0
    for dur, forces, ext in _manoeuvre():
        n = round(dur / DT)
        assert abs(n * DT - dur) < 1e-12  # segment boundaries on step boundaries
        for _ in range(n):
            s = IDEAL.step(s, forces, ext)
            max_tilt = max(max_tilt, math.acos(min(1.0, 1.0 - 2.0 * (s[7] ** 2 + s[8] ** 2))))
        sol = solve_ivp(_euler_rhs(forces, ext), (t, t + dur), ref, method="DOP853", rtol=1e-10, atol=1e-12)
        assert sol.success
        ref = sol.y[:, -1]
        t += dur
        assert np.max(np.abs(np.array(s[0:3]) - ref[0:3])) < 1e-6, t
        assert np.max(np.abs(np.array(s[3:6]) - ref[3:6])) < 1e-6, t
        e = euler_from_quaternion(*s[6:10])
        de = [math.remainder(a - b, 2 * math.pi) for a, b in zip(e, ref[6:9])]
        assert max(abs(v) for v in de) < 1e-6, (t, de)
        assert np.max(np.abs(np.array(s[10:13]) - ref[9:12])) < 1e-6, t
        max_rate = max(max_rate, float(np.max(np.abs(ref[9:12]))))
    # The manoeuvre really excites the vehicle, while staying far from the Euler singularity.
    assert math.radians(15) < max_tilt < math.radians(40)
    assert max_rate > 0.5
    assert abs(ref[8] - psi0) > 0.3 and ref[2] - 5.0 > 1.0


# ---------------------------------------------------------------------------------------
# Batch vs single: bit-identical
# ---------------------------------------------------------------------------------------


N_VEH = 5
N_STEPS = 500


def _air_states(params):
    rng = np.random.default_rng(7)
    out = []
    for i in range(N_VEH):
        q = quaternion_from_euler(*rng.uniform(-0.4, 0.4, 3))
        f = tuple(rng.uniform(0.0, params.motor_force_max_N, 4))
        out.append(tuple(float(v) for v in (*rng.uniform(-5, 5, 2), 10.0 + i, *rng.uniform(-1, 1, 3), *q,
                                            *rng.uniform(-1, 1, 3), *f)))
    return out


def _commands(lo, hi, hold=1, seed=11):
    rng = np.random.default_rng(seed)
    raw = rng.uniform(lo, hi, (N_STEPS // hold + 1, N_VEH, 4))
    return np.repeat(raw, hold, axis=0)[:N_STEPS]


def _externals():
    rng = np.random.default_rng(13)
    return rng.uniform(-0.2, 0.2, (N_VEH, 7)) * np.array([1, 1, 1, 1, 0.01, 0.01, 0.01])


def _assert_batch_equals_single(phys, states, cmds, exts):
    b = batch(states)
    singles = list(states)
    b_ext = External(*(np.ascontiguousarray(exts[:, j]) for j in range(7)))
    s_ext = [External(*(float(v) for v in exts[i])) for i in range(N_VEH)]
    for k in range(N_STEPS):
        b = phys.step(b, tuple(np.ascontiguousarray(cmds[k, :, j]) for j in range(4)), b_ext)
        for i in range(N_VEH):
            singles[i] = phys.step(singles[i], tuple(float(v) for v in cmds[k, i]), s_ext[i])
            assert all(type(v) is float for v in singles[i])
    assert all(isinstance(v, np.ndarray) and v.shape == (N_VEH,) for v in b)
    for i in range(N_VEH):
        assert unbatch(b, i) == singles[i], i  # exact, not approx
    return b


def test_batch_bit_identical_ideal_motors():
    fmax = P.motor_force_max_N
    phys = Physics(P, saturate=False, ground=False)
    _assert_batch_equals_single(phys, _air_states(P), _commands(-0.5, fmax + 0.5), _externals())


def test_batch_bit_identical_saturated_motors():
    fmax = P.motor_force_max_N
    phys = Physics(P, saturate=True, ground=False)
    cmds = _commands(-1.0, fmax + 1.0)
    assert (cmds < 0).any() and (cmds > fmax).any()
    _assert_batch_equals_single(phys, _air_states(P), cmds, _externals())


def test_batch_bit_identical_motor_lag():
    params = replace(P, motor_time_constant_s=0.02)
    fmax = params.motor_force_max_N
    phys = Physics(params, saturate=True, ground=False)
    _assert_batch_equals_single(phys, _air_states(params), _commands(-0.5, fmax + 0.5, hold=37), _externals())


@pytest.mark.parametrize("tau", [0.0, 0.02])
def test_batch_bit_identical_ground_contact(tau):
    params = replace(P, motor_time_constant_s=tau)
    phys = Physics(params, saturate=True, ground=True)
    h = params.hover_force_per_motor_N
    states = [rest_state(params, 0.0, 0.0), rest_state(params, 1.0, 0.0, yaw_rad=0.5),
              rest_state(params, 2.0, 0.0), rest_state(params, 3.0, 0.0, yaw_rad=-1.0),
              hover_state(params, 4.0, 0.0, 0.3)]
    # Below weight, below weight, above weight, above weight then below (lands again),
    # dropping from 0.3 m; small disturbances on all.
    level = np.array([[0.6, 0.95, 1.3, 1.2, 0.5], [0.6, 0.95, 1.3, 0.7, 0.5]]) * h
    cmds = np.empty((N_STEPS, N_VEH, 4))
    cmds[:250] = level[0][None, :, None]
    cmds[250:] = level[1][None, :, None]
    cmds[:, :, 1] *= 1.002  # a small roll torque on everyone
    exts = _externals() * 0.1
    b = _assert_batch_equals_single(phys, states, cmds, exts)
    z = b[IDX["z"]]
    assert z[0] == 0.0 and z[1] == 0.0 and z[2] > 0.1 and z[4] == 0.0


# ---------------------------------------------------------------------------------------
# Ground contact
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
@pytest.mark.parametrize("frac", [0.0, 0.5, 0.99])
def test_ground_holds_vehicle_below_weight(yaw, frac):
    phys = Physics(P)
    s0 = rest_state(P, 1.5, -0.5, yaw_rad=yaw)
    cmd = (frac * HOVER,) * 4
    s = s0
    for _ in range(2000):
        s = phys.step(s, cmd)
        assert s[:13] == s0[:13]
    assert s[13:] == cmd


def test_ground_lift_off_above_weight():
    phys = Physics(P)
    s = rest_state(P)
    cmd = (1.2 * HOVER,) * 4
    for _ in range(1000):
        s = phys.step(s, cmd)
        assert s[2] > 0.0
    a = 0.2 * G
    assert s[2] == pytest.approx(0.5 * a, rel=1e-9)
    assert s[5] == pytest.approx(a, rel=1e-9)


@pytest.mark.parametrize("cmd_frac", [0.0, 0.5])
def test_ground_stops_dropped_vehicle(cmd_frac):
    phys = Physics(P)
    s = hover_state(P, 0.0, 0.0, 1.0)
    touched = None
    for k in range(2000):
        s = phys.step(s, (cmd_frac * HOVER,) * 4)
        assert s[2] >= 0.0
        if touched is None and s[2] == 0.0:
            touched = k
    # Hits the ground at t = sqrt(2 h / a) and stays there, at rest.
    a = G * (1 - cmd_frac)
    assert touched * DT == pytest.approx(math.sqrt(2 * 1.0 / a), abs=2 * DT)
    assert s[:6] == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert s[10:13] == (0.0, 0.0, 0.0)


def test_ground_off_falls_through():
    s = run(Physics(P, ground=False), rest_state(P), (0.0,) * 4, 100)
    assert s[2] < 0.0


# ---------------------------------------------------------------------------------------
# Saturation
# ---------------------------------------------------------------------------------------


def test_saturation_clips_commands():
    fmax = P.motor_force_max_N
    assert fmax == pytest.approx(2 * HOVER, rel=1e-15)
    phys = Physics(P, saturate=True, ground=False)
    s0 = hover_state(P, z=10.0)
    raw = (fmax + 3.0, -2.0, 1.0, 0.5 * fmax)
    clipped = (fmax, 0.0, 1.0, 0.5 * fmax)
    s = phys.step(s0, raw)
    assert s[13:] == clipped
    assert s == phys.step(s0, clipped)  # the dynamics see the clipped forces


def test_no_saturation_passes_negative_forces():
    fmax = P.motor_force_max_N
    phys = Physics(P, saturate=False, ground=False)
    raw = (fmax + 3.0, -2.0, fmax + 3.0, -0.5)
    s = phys.step(hover_state(P, z=10.0), raw)
    assert s[13:] == raw
    # A negative force acts: motor 2 pulling down gives a +roll torque (F4 - F2) l
    # (F1 = F3: no pitch rate, so no gyroscopic q r term in pdot).
    assert s[10] == pytest.approx((-0.5 + 2.0) * L / IXX * DT, rel=1e-9)


def test_saturation_on_batch():
    fmax = P.motor_force_max_N
    phys = Physics(P, saturate=True, ground=False)
    b = batch([hover_state(P, z=10.0)] * 3)
    cmd = (np.array([-1.0, 1.0, fmax + 1]), np.array([fmax * 2, 0.0, -0.0]), np.zeros(3), np.full(3, fmax))
    s = phys.step(b, cmd)
    np.testing.assert_array_equal(s[13], [0.0, 1.0, fmax])
    np.testing.assert_array_equal(s[14], [fmax, 0.0, 0.0])


# ---------------------------------------------------------------------------------------
# Motor lag (first-order rotor-speed lag, solved exactly)
# ---------------------------------------------------------------------------------------


def test_motor_lag_step_response_is_exact():
    tau = 0.05
    params = replace(P, motor_time_constant_s=tau)
    phys = Physics(params, saturate=True, ground=False)
    fmax = params.motor_force_max_N
    wc = math.sqrt(fmax / KF)
    s = hover_state(params, z=100.0)[:13] + (0.0,) * 4
    cmd = (fmax,) * 4
    checks = {round(tau / DT): 1.0, round(2 * tau / DT): 2.0, round(5 * tau / DT): 5.0}
    for k in range(1, max(checks) + 1):
        s = phys.step(s, cmd)
        if k in checks:
            expect = wc * (1.0 - math.exp(-checks[k]))
            for f in s[13:]:
                assert math.sqrt(f / KF) == pytest.approx(expect, rel=1e-9), k
    # And the decay from full speed back to a lower command.
    w_lo = math.sqrt(0.5 * HOVER / KF)
    w0 = math.sqrt(s[13] / KF)
    for _ in range(round(tau / DT)):
        s = phys.step(s, (0.5 * HOVER,) * 4)
    assert math.sqrt(s[13] / KF) == pytest.approx(w_lo + (w0 - w_lo) * math.exp(-1.0), rel=1e-9)


def test_motor_lag_thrust_drives_dynamics():
    """The lagged forces (not the commands) act at every RK4 stage: vz converges (4th order)
    to the integral of the exact lag. Regression: stage 1 once used the commanded force."""
    tau = 0.05
    params = replace(P, motor_time_constant_s=tau)
    fmax = params.motor_force_max_N
    wc = math.sqrt(fmax / KF)
    t = 0.1
    # vz(t) = int_0^t (4 kf w(t')^2 / m - g) dt', w = wc (1 - e^{-t/tau})
    e1, e2 = math.exp(-t / tau), math.exp(-2 * t / tau)
    integral_w2 = wc * wc * (t - 2 * tau * (1 - e1) + 0.5 * tau * (1 - e2))
    vz = 4 * KF * integral_w2 / M - G * t
    err = {}
    for dt in (2e-3, 1e-3):
        phys = Physics(params, dt_s=dt, saturate=True, ground=False)
        s = run(phys, hover_state(params, z=100.0)[:13] + (0.0,) * 4, (fmax,) * 4, round(t / dt))
        err[dt] = abs(s[IDX["vz"]] - vz)
    assert err[1e-3] < 1e-9  # RK4 quadrature error of the exponential rise (~3e-10)
    assert 12.0 < err[2e-3] / err[1e-3] < 20.0  # h^4: no O(h) bias from the lag


# ---------------------------------------------------------------------------------------
# Tumbling: unit quaternion, eq (2) and the attitude kinematics vs an independent R(t)
# ---------------------------------------------------------------------------------------


def test_tumbling_quaternion_unit_and_matches_rotation_matrix_ode():
    params = QuadrotorParams(Ixx_kg_m2=0.02, Iyy_kg_m2=0.035, Izz_kg_m2=0.05)
    phys = Physics(params, saturate=False, ground=False)
    ixx, iyy, izz = 0.02, 0.035, 0.05
    pqr0 = (3.0, -2.0, 5.0)
    s = hover_state(params, z=0.0)[:10] + pqr0 + (0.0,) * 4
    forces = motor_forces_from_wrench(params, 4.0, 0.02, -0.03, 0.01)
    wr = (0.02, -0.03, 0.01)

    def rhs(_t, y):
        r = y[:9].reshape(3, 3)
        p, q, rr = y[9:]
        skew = np.array([[0.0, -rr, q], [rr, 0.0, -p], [-q, p, 0.0]])
        return np.concatenate([(r @ skew).ravel(),
                               [(wr[0] + (iyy - izz) * q * rr) / ixx,
                                (wr[1] + (izz - ixx) * rr * p) / iyy,
                                (wr[2] + (ixx - iyy) * p * q) / izz]])

    sol = solve_ivp(rhs, (0.0, 10.0), np.concatenate([np.eye(3).ravel(), pqr0]), method="DOP853",
                    rtol=1e-11, atol=1e-12, dense_output=True)
    worst_norm = 0.0
    for k in range(1, 10001):
        s = phys.step(s, forces)
        worst_norm = max(worst_norm, abs(math.sqrt(s[6] ** 2 + s[7] ** 2 + s[8] ** 2 + s[9] ** 2) - 1.0))
        if k % 1000 == 0:
            ref = sol.sol(k * DT)
            np.testing.assert_allclose(s[10:13], ref[9:], atol=1e-6)
            np.testing.assert_allclose(np.array(rotation_matrix_from_quaternion(*s[6:10])),
                                       ref[:9].reshape(3, 3), atol=1e-6)
    assert worst_norm < 1e-12


# ---------------------------------------------------------------------------------------
# Construction
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("dt", [0.0, -1e-3, math.nan, math.inf, "0.001", None])
def test_rejects_bad_dt(dt):
    with pytest.raises(ValueError):
        Physics(P, dt_s=dt)


def test_rejects_motor_lag_without_saturation():
    params = replace(P, motor_time_constant_s=0.02)
    with pytest.raises(ValueError):
        Physics(params, saturate=False)
    Physics(params, saturate=True)  # fine
    Physics(P, saturate=False)  # ideal motors without lag: fine


def test_batch_rejects_bad_shapes():
    with pytest.raises(ValueError):
        batch([hover_state(P)[:13]])
    with pytest.raises(ValueError):
        batch(hover_state(P))
