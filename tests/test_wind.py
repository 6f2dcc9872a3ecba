"""sitl.world.wind: disturbance models, hand-checked values, make_wind."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavquad.frames import quaternion_from_euler, rotation_matrix_from_quaternion
from mavquad.vehicle import QuadrotorParams
from sitl.world import physics
from sitl.world.physics import External, Physics, batch, hover_state
from sitl.world.wind import (ConstantWind, NoWind, StepGust, ThesisCaseII, ThesisCaseIReconstructed, WIND_NAMES,
                       make_wind, recon_case1_profile, thesis_case2_force_N)

P = QuadrotorParams()  # arm_length_m = 0.12
S0 = hover_state(P, z=5.0)


def test_case2_at_zero_is_the_wy_step():
    e = ThesisCaseII().external(0.0, S0)
    assert e.fx_world_N == 0.0 and e.fz_world_N == 0.0
    assert e.fy_world_N == pytest.approx(1.6 + math.sin(3.0))
    assert e.fy_world_N == pytest.approx(1.7411, abs=1e-4)
    assert e[3:] == (0.0, 0.0, 0.0, 0.0)


def test_case2_at_ten_seconds():
    # Wx(10) = 4 sin(2) cos(5) sin(10/9) = 4 * 0.909297 * 0.283662 * 0.896192 = 0.924631
    # Wy(10) = sin(20) + 1.6 cos(5) + sin(3 cos(10/3)) = 0.912945 + 0.453860 - 0.195308 = 1.171497
    # Wz(10) = 2 sin(5) cos(2) = 2 * (-0.958924) * (-0.416147) = 0.798107
    e = ThesisCaseII().external(10.0, S0)
    assert e[:3] == pytest.approx((0.924631, 1.171497, 0.798107), abs=2e-6)


def test_case2_start_shifts_the_clock():
    w = ThesisCaseII(start_s=5.0)
    assert w.external(4.999, S0) == External()
    assert w.external(15.0, S0) == ThesisCaseII().external(10.0, S0)


def test_case2_peaks_over_a_minute():
    fx, fy, fz = thesis_case2_force_N(np.linspace(0.0, 60.0, 60001))
    assert np.max(np.abs(fx)) <= 3.4 and np.max(np.abs(fy)) <= 3.4 and np.max(np.abs(fz)) <= 2.0
    assert np.max(np.abs(fx)) > 3.3 and np.max(np.abs(fy)) > 3.3  # the bounds are tight, not vacuous
    w = ThesisCaseII()
    for t in (0.0, 7.3, 33.3, 59.9):  # array and float paths agree
        assert w.external(t, S0)[:3] == pytest.approx(tuple(float(c[0]) for c in thesis_case2_force_N(np.array([t]))),
                                                      rel=1e-15, abs=1e-15)


def test_float_input_gives_python_floats():
    for w in (ThesisCaseII(), ThesisCaseIReconstructed(P)):
        assert all(type(v) is float for v in w.external(35.2, S0))


def test_case1_ramp_at_twenty_seconds():
    # W1 = W4 = 0.05 (20 - 10) = 0.5 N; torque (l W4, -l W1, 0) = (0.06, -0.06, 0) N m for l = 0.12.
    e = ThesisCaseIReconstructed(P).external(20.0, S0)
    assert e.fz_body_N == pytest.approx(1.0)
    assert (e.tx_body_Nm, e.ty_body_Nm, e.tz_body_Nm) == pytest.approx((0.06, -0.06, 0.0))
    assert e[:3] == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("t,expected", [
    (0.0, (0.0, 0.0)), (9.99, (0.0, 0.0)), (10.0, (0.0, 0.0)), (20.0, (0.5, 0.5)),
    (30.5, (1.0, 0.0)), (31.5, (0.0, 1.0)), (35.0, (0.5, 0.5)), (41.0, (1.5, 1.5)), (45.0, (0.0, 0.0)),
    (50.25, (0.75, 0.0)), (50.75, (0.0, 0.0)), (51.25, (0.75, 0.0)), (59.9, (0.0, 0.0)),
    (60.1, (0.0, 0.0)), (100.0, (0.0, 0.0)), (-1.0, (0.0, 0.0)),
])
def test_case1_profile_table(t, expected):
    assert recon_case1_profile(t) == pytest.approx(expected, abs=1e-12)


def test_case1_switching_torque_and_nonnegative():
    e = ThesisCaseIReconstructed(P).external(50.25, S0)
    assert e.fz_body_N == 0.75 and e.tx_body_Nm == 0.0 and e.ty_body_Nm == pytest.approx(-0.12 * 0.75)
    assert ThesisCaseIReconstructed(P).external(50.75, S0) == External()
    for t in np.arange(0.0, 70.0, 0.01):
        w1, w4 = recon_case1_profile(float(t))
        assert w1 >= 0.0 and w4 >= 0.0


def test_case1_custom_profile_and_arm_length():
    w = ThesisCaseIReconstructed(QuadrotorParams(arm_length_m=0.2), profile=lambda t: (1.0, 2.0))
    e = w.external(3.0, S0)
    assert e.fz_body_N == 3.0 and (e.tx_body_Nm, e.ty_body_Nm) == pytest.approx((0.4, -0.2))


def test_force_world_rotates_body_force():
    w = ThesisCaseIReconstructed(P)
    assert w.force_world_N(20.0, S0) == pytest.approx((0.0, 0.0, 1.0))
    q = quaternion_from_euler(0.3, -0.2, 1.0)
    s = S0[:6] + q + S0[10:]
    r = rotation_matrix_from_quaternion(*q)
    assert w.force_world_N(20.0, s) == pytest.approx((r[0][2], r[1][2], r[2][2]))
    assert ThesisCaseII().force_world_N(0.0, s) == ThesisCaseII().external(0.0, s)[:3]
    # batch state: one force per vehicle
    b = batch([S0, s])
    fx, fy, fz = w.force_world_N(20.0, b)
    assert fz == pytest.approx([1.0, r[2][2]]) and fx == pytest.approx([0.0, r[0][2]])


def test_constant_gust_none():
    assert NoWind().external(1.0, S0) == External()
    assert ConstantWind(1.0, -2.0, 0.5).external(123.0, S0)[:3] == (1.0, -2.0, 0.5)
    g = StepGust(force=(0.0, 3.0, 0.0), start_s=2.0, duration_s=0.5)
    assert g.external(1.999, S0) == External()
    assert g.external(2.0, S0).fy_world_N == 3.0 and g.external(2.499, S0).fy_world_N == 3.0
    assert g.external(2.5, S0) == External()
    assert g.force_world_N(2.2, S0) == (0.0, 3.0, 0.0)


def test_make_wind():
    assert isinstance(make_wind("none", P), NoWind)
    assert isinstance(make_wind("case1", P), ThesisCaseIReconstructed)
    assert isinstance(make_wind("CASE2", P, start_s=1.0), ThesisCaseII)
    assert make_wind("constant", P, force=(1, 2, 3)).external(0.0, S0)[:3] == (1.0, 2.0, 3.0)
    g = make_wind("gust", P, force=(1, 0, 0), start=1.0, duration=2.0)
    assert (g.start_s, g.duration_s) == (1.0, 2.0)
    g = make_wind("gust", P, force=(1, 0, 0), start_s=1.0, duration_s=2.0)
    assert g.external(2.9, S0).fx_world_N == 1.0


def test_make_wind_errors():
    with pytest.raises(ValueError) as ei:
        make_wind("hurricane", P)
    msg = str(ei.value)
    assert "hurricane" in msg and all(n in msg for n in WIND_NAMES)
    with pytest.raises(ValueError, match="force"):
        make_wind("constant", P)
    with pytest.raises(ValueError, match="duration"):
        make_wind("gust", P, force=(1, 0, 0), start=1.0)
    with pytest.raises(ValueError, match="unexpected"):
        make_wind("case2", P, speed=3)


def test_drives_physics_single_and_batch():
    """Winds plug into Physics.step; time-only scalars broadcast over a batch."""
    sim = Physics(P, saturate=False, ground=False)
    f = P.hover_force_per_motor_N
    fb = np.full(2, f)
    for w in (ThesisCaseII(), ThesisCaseIReconstructed(P)):
        s1, sb = S0, batch([S0, S0])
        for k in range(200):
            t = 20.0 + k * sim.dt_s
            s1 = sim.step(s1, (f, f, f, f), w.external(t, s1))
            sb = sim.step(sb, (fb, fb, fb, fb), w.external(t, sb))
        assert physics.unbatch(sb, 1) == pytest.approx(s1, rel=1e-12, abs=1e-12)
        assert s1 != S0


@pytest.mark.parametrize("name, kw", [("case2", {"start_s": 0.5}), ("case1", {}), ("gust", {"force": (1.0, -2.0, 0.5),
                                      "start_s": 0.3, "duration_s": 0.2}), ("constant", {"force": (0.1, 0.2, 0.3)})])
def test_external_series_is_external_at_each_step(name, kw):
    """The SITL tabulates the wind ahead (external_series); it must be external() at every step."""
    w = make_wind(name, QuadrotorParams(), **kw)
    step0, dt, n = 39_500, 1e-3, 1500  # t = 39.5 .. 41 s: across the case I gust at 40 s
    for s0 in (0, step0):
        table = w.external_series(s0, dt, n)
        assert table.shape == (7, n) and table.flags["C_CONTIGUOUS"]
        want = np.array([tuple(w.external((s0 + k) * dt, None)) for k in range(n)]).T
        np.testing.assert_allclose(table, want, rtol=0, atol=1e-12)
