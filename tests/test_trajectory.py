"""Trajectories (mavquad/control/trajectory.py): the maths against hand-checked values."""

import math

import numpy as np
import pytest

from mavquad.control.trajectory import Circle, FigureEight, MinimumJerk, Scheduled, peak_demand


def _fd(traj, t, h=1e-5):
    """Central finite differences of position and velocity at the times t."""
    pp, vp, _ = traj.sample(t + h)
    pm, vm, _ = traj.sample(t - h)
    return (pp - pm) / (2 * h), (vp - vm) / (2 * h)


def _fd_jerk(traj, t, h=1e-5):
    """Central finite difference of the acceleration: the jerk the HOSMC's (15), (18), (20) read."""
    return (traj.sample(t + h)[2] - traj.sample(t - h)[2]) / (2 * h)


def test_circle_at_full_speed_radius_speed_acceleration_and_orthogonality():
    # r = 1.5 m, T = 6 s: |v| = 2 pi 1.5 / 6 = 1.5708 m/s, |a| = 4 pi^2 1.5 / 36 = 1.6449 m/s^2
    c = Circle((1.0, -2.0, 3.0), radius_m=1.5, period_s=6.0, turns=2.0, ramp_s=2.0)
    t = np.linspace(2.0, c.duration_s - 2.0, 101)  # the cruise, between the ramps
    p, v, a = c.sample(t)
    assert np.allclose(np.linalg.norm(p - np.array([1.0, -2.0, 3.0]), axis=1), 1.5, atol=1e-12)
    assert np.allclose(np.linalg.norm(v, axis=1), 1.5707963267948966, atol=1e-12)
    assert np.allclose(np.linalg.norm(a, axis=1), 1.6449340668482264, atol=1e-12)
    assert np.allclose(np.einsum("ij,ij->i", v, a), 0.0, atol=1e-12)
    # a points at the centre
    assert np.allclose(a / np.linalg.norm(a, axis=1)[:, None], -(p - [1, -2, 3]) / 1.5, atol=1e-12)
    assert c.duration_s == pytest.approx(14.0)  # 2 turns of 6 s + one ramp


def test_circle_ramp_is_continuous_from_rest_and_back_to_rest():
    c = Circle((0.0, 0.0, 0.0), radius_m=1.0, period_s=4.0, turns=1.0, ramp_s=2.0)
    p0, v0, a0 = c.sample(np.array([0.0, c.duration_s]))
    assert np.allclose(v0, 0.0, atol=1e-12) and np.allclose(a0, 0.0, atol=1e-12)
    assert np.allclose(p0[0], [1.0, 0.0, 0.0]) and np.allclose(p0[1], [1.0, 0.0, 0.0], atol=1e-12)  # one turn
    # continuity at the ramp joins (left and right limits agree)
    for tj in (2.0, c.duration_s - 2.0):
        l, r = c.sample(np.array([tj - 1e-9])), c.sample(np.array([tj + 1e-9]))
        for x, y in zip(l, r):
            assert np.allclose(x, y, atol=1e-7)
    # derivatives are the finite differences of the positions everywhere
    t = np.linspace(0.01, c.duration_s - 0.01, 257)
    dp, dv = _fd(c, t)
    _, v, a = c.sample(t)
    assert np.allclose(dp, v, atol=1e-6) and np.allclose(dv, a, atol=1e-5)


def test_circle_without_ramp_starts_tangentially_at_full_speed():
    c = Circle((0.0, 0.0, 2.0), radius_m=2.0, period_s=8.0, turns=1.0, phase_rad=math.pi / 2)
    r = c.reference(0.0)
    assert r.position_m == pytest.approx((0.0, 2.0, 2.0), abs=1e-12)
    assert r.velocity_m_s == pytest.approx((-math.pi / 2, 0.0, 0.0), abs=1e-12)  # 2 pi 2 / 8, tangent
    # before and after it: at rest at its start and end points
    assert c.reference(-1.0) == (pytest.approx((0.0, 2.0, 2.0)), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, (0.0, 0.0, 0.0))
    assert c.reference(9.0).velocity_m_s == (0.0, 0.0, 0.0) and c.reference(9.0).position_m == pytest.approx((0, 2, 2))


def test_figure8_derivatives_by_finite_differences_and_hand_values():
    f = FigureEight((0.5, 0.5, 2.0), half_length_m=2.0, period_s=10.0, turns=1.0, ramp_s=3.0)
    t = np.linspace(0.01, f.duration_s - 0.01, 301)
    dp, dv = _fd(f, t)
    p, v, a = f.sample(t)
    assert np.allclose(dp, v, atol=1e-6) and np.allclose(dv, a, atol=1e-5)
    assert np.allclose(f.sample(np.array([0.0]))[0], [0.5, 0.5, 2.0])  # starts at the crossing
    g = FigureEight((0.0, 0.0, 0.0), half_length_m=2.0, period_s=2 * math.pi, turns=1.0)  # theta = t
    p, v, a = g.sample(np.array([math.pi / 2]))
    # x = 2 sin(t) = 2, y = sin(2t) = 0; v = (2 cos t, 2 cos 2t) = (0, -2); a = (-2 sin t, -4 sin 2t) = (-2, 0)
    assert np.allclose(p, [[2.0, 0.0, 0.0]]) and np.allclose(v, [[0.0, -2.0, 0.0]]) and np.allclose(a, [[-2.0, 0, 0]])


def test_minimum_jerk_one_segment_is_the_classic_quintic():
    m = MinimumJerk([[0, 0, 0], [2, 0, -1]], [0.0, 4.0])
    tau = 0.3
    s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
    p, v, a = m.sample(np.array([4.0 * tau]))
    assert np.allclose(p, [[2 * s, 0.0, -s]])
    sd = (30 * tau ** 2 - 60 * tau ** 3 + 30 * tau ** 4) / 4.0
    assert np.allclose(v, [[2 * sd, 0.0, -sd]])


def test_minimum_jerk_boundary_conditions_and_continuity_at_the_joins():
    pts = [[0, 0, 0], [1, 2, 0.5], [3, 1, 1], [2, -1, 0]]
    times = [0.0, 2.0, 3.5, 6.0]
    m = MinimumJerk(pts, times)
    p, v, a = m.sample(np.array(times))
    assert np.allclose(p, pts, atol=1e-10)  # through every waypoint on time
    assert np.allclose(v[[0, -1]], 0, atol=1e-10) and np.allclose(a[[0, -1]], 0, atol=1e-10)
    for tj in times[1:-1]:  # p, v, a continuous across each join; jerk too (C4 spline)
        l, r = m.sample(np.array([tj - 1e-7])), m.sample(np.array([tj + 1e-7]))
        for x, y in zip(l, r):
            assert np.allclose(x, y, atol=1e-5)
        i = times.index(tj)
        cl, cr = m.coefficients[i - 1], m.coefficients[i]
        h = times[i] - times[i - 1]
        jerk_left = 6 * cl[3] + 24 * cl[4] * h + 60 * cl[5] * h * h
        assert np.allclose(jerk_left, 6 * cr[3], atol=1e-8)
    t = np.linspace(0.01, 5.99, 199)
    dp, dv = _fd(m, t)
    _, v, a = m.sample(t)
    assert np.allclose(dp, v, atol=1e-6) and np.allclose(dv, a, atol=1e-5)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="ramp_s"):
        Circle((0, 0, 0), 1.0, 2.0, turns=1.0, ramp_s=3.0)
    with pytest.raises(ValueError, match="increase"):
        MinimumJerk([[0, 0, 0], [1, 0, 0]], [0.0, 0.0])


def test_scheduled_and_peak_demand():
    c = Circle((0.0, 0.0, 0.0), radius_m=2.0, period_s=4.0, turns=1.0)
    s = Scheduled(c, 5.0)
    assert s.reference(5.0) == c.reference(0.0) and s.end_s == 9.0
    d = peak_demand(c, 9.81)
    # |a| = 4 pi^2 2 / 16 = 4.9348 m/s^2, tilt atan(4.9348 / 9.81) = 26.70 deg
    assert d["peak_acceleration_m_s2"] == pytest.approx(4.934802200544679, rel=1e-9)
    assert d["peak_tilt_deg"] == pytest.approx(math.degrees(math.atan2(4.934802200544679, 9.81)), rel=1e-9)


@pytest.mark.parametrize("traj", [
    Circle((0.0, 0.0, 1.0), radius_m=1.0, period_s=4.0, turns=1.5, ramp_s=2.0, phase_rad=0.3),
    FigureEight((0.5, 0.0, 2.0), half_length_m=2.0, period_s=10.0, turns=1.0, ramp_s=3.0),
    MinimumJerk([[0, 0, 0], [1, 2, 0.5], [3, 1, 1], [2, -1, 0]], [0.0, 2.0, 3.5, 6.0]),
], ids=["circle", "figure8", "minimum_jerk"])
def test_jerk_is_the_derivative_of_the_acceleration(traj):
    # away from the ramp joins, where the jerk steps (the smoothstep's third derivative)
    t = np.linspace(0.013, traj.duration_s - 0.013, 401)
    joins = [getattr(traj, "ramp_s", 0.0), traj.duration_s - getattr(traj, "ramp_s", 0.0)]
    t = t[np.min(np.abs(t[:, None] - np.array(joins)[None, :]), axis=1) > 1e-3]
    assert np.allclose(traj.jerk(t), _fd_jerk(traj, t), atol=1e-4)
    r = traj.reference(float(t[7]))
    assert r.jerk_m_s3 == pytest.approx(tuple(traj.jerk(t[7:8])[0]))


def test_circle_jerk_at_full_speed_is_hand_checked():
    # cruise: j = -r omega^3 (-sin, cos, 0); r = 2 m, T = 8 s: r omega^3 = 2 (pi / 4)^3 = 0.9689 m/s^3
    c = Circle((0.0, 0.0, 0.0), radius_m=2.0, period_s=8.0, turns=1.0)
    j = c.jerk(np.array([0.0, 2.0]))
    assert np.allclose(j, [[0.0, -2 * (math.pi / 4) ** 3, 0.0], [2 * (math.pi / 4) ** 3, 0.0, 0.0]], atol=1e-12)
