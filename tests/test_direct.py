"""studies.direct: the in-process runner (``fly``, ``fly_batch``) as a user runs it."""

from __future__ import annotations


import numpy as np
import pytest

from mavquad.control.pid import PIDController
from mavquad.control.types import Wrench
from mavquad.metrics import flight_metrics
from mavquad.vehicle import THESIS_QUADROTOR as P
from studies.direct import ExitStatus, Scenario, Waypoint, fly, fly_batch
from sitl.world.physics import rest_state
from sitl.world.wind import make_wind

MG = P.mass_kg * P.g_m_s2


class Constant:
    """A 'controller' that always returns the same wrench."""

    name = "constant"

    def __init__(self, wrench: Wrench) -> None:
        self.wrench = wrench

    def reset(self, state, t):
        pass

    def update(self, t, state, reference):
        return self.wrench


def assert_finite_record(rec):
    for k in rec.ARRAYS:
        assert np.isfinite(getattr(rec, k)).all(), k


# --- the thesis rows --------------------------------------------------------------------

def test_thesis_d1_0_pid_row():
    # Defaults: waypoint (1, 1, 1), 15 s, ideal actuators, no ground, hovering start.
    r = fly(PIDController(P), Scenario())
    assert r.status is ExitStatus.COMPLETED and not r.diverged and r.reason == ""
    m = flight_metrics(r.record)
    assert m["final_error_m"] < 0.02
    assert_finite_record(r.record)
    assert len(r.record) == 15001
    assert r.record.t_s[0] == 0.0 and r.record.t_s[-1] == pytest.approx(15.0)
    assert r.record.meta["status"] == "completed" and r.record.meta["controller"] == "pid"
    np.testing.assert_array_equal(r.record.position_m[-1], r.final_state[:3])
    np.testing.assert_array_equal(r.record.reference_position_m, np.tile([1.0, 1.0, 1.0], (15001, 1)))


def test_thesis_case2_wind():
    # Case II wind for 60 s. Max deviation per axis after 10 s: we measured 0.80 / 0.82 / 0.45 m
    # (x / y / z); the thesis spec's scratch model got the same 0.80 / 0.82 / 0.45 m. Asserted
    # within ±15 % of those numbers (and the x, y values inside the broader 0.3 .. 1.5 m band).
    r = fly(PIDController(P), Scenario(duration_s=60.0, wind=make_wind("case2", P)))
    assert not r.diverged
    m = flight_metrics(r.record, settle_time_s=10.0)
    dx, dy, dz = m["max_deviation_axis_m"]
    assert 0.3 < dx < 1.5 and 0.3 < dy < 1.5
    for got, want in zip((dx, dy, dz), (0.80, 0.82, 0.45)):
        assert got == pytest.approx(want, rel=0.15)
    assert r.record.meta["wind"] == "case2"
    assert np.abs(r.record.wind_force_N).max() > 0.5


# --- divergence: stop early, report, never raise --------------------------------------

def test_divergence_by_tilt():
    # 5 N m of roll torque: p grows at 5 / 0.0311 = 161 rad/s², past 90° in ~0.14 s.
    r = fly(Constant(Wrench(MG, (5.0, 0.0, 0.0))), Scenario())
    assert r.status is ExitStatus.DIVERGED and r.diverged
    assert "tilt" in r.reason
    assert r.record.t_s[-1] < 1.0 and len(r.record) < 15001
    assert r.record.meta["status"] == "diverged" and r.record.meta["reason"] == r.reason
    flight_metrics(r.record)  # metrics of a diverged record work


def test_divergence_by_non_finite_thrust():
    r = fly(Constant(Wrench(float("nan"), (0.0, 0.0, 0.0))), Scenario())
    assert r.diverged and "non-finite" in r.reason
    assert len(r.record) < 15001
    m = flight_metrics(r.record)
    assert m["final_error_m"] is not None  # the finite rows still give metrics


def test_divergence_by_position_error():
    # 100 m g of thrust: ~99 g upward, 100 m of error after ~0.45 s.
    r = fly(Constant(Wrench(100.0 * MG, (0.0, 0.0, 0.0))), Scenario())
    assert r.diverged and "position error" in r.reason
    assert r.record.t_s[-1] < 1.0
    # A well-behaved controller sent 1000 m away is over the 100 m rule at once.
    r = fly(PIDController(P), Scenario(waypoints=(Waypoint((1000.0, 0.0, 0.0)),)))
    assert r.diverged and "position error" in r.reason
    assert len(r.record) == 2


def test_divergence_record_time_matches_reason_with_record_every():
    r = fly(Constant(Wrench(MG, (5.0, 0.0, 0.0))), Scenario(record_every=7))
    assert r.diverged
    t_reason = float(r.reason.rsplit("t = ", 1)[1].split()[0])
    assert r.record.t_s[-1] == pytest.approx(t_reason, abs=1e-9)
    assert np.all(np.diff(r.record.t_s) > 0)


# --- batch ------------------------------------------------------------------------------

WAYPOINTS = np.array([[1.0, 1.0, 1.0], [-2.0, 0.5, 3.0], [0.0, -1.5, -0.5], [0.3, 0.0, 0.0]])


def test_batch_matches_single_flights():
    b = fly_batch(PIDController(P), WAYPOINTS, Scenario())
    assert not b.diverged.any() and np.isnan(b.diverged_at_s).all()
    assert (b.final_error_m < 0.02).all()
    for i, wp in enumerate(WAYPOINTS):
        r = fly(PIDController(P), Scenario(waypoints=(Waypoint(tuple(wp)),)))
        # Same physics bit for bit; numpy vs math transcendental functions in the controller
        # may differ by an ulp, so agreement to 1e-9 m, not exact equality.
        np.testing.assert_allclose([s[i] for s in b.final_state[:3]], r.final_state[:3], rtol=0, atol=1e-9)
        assert flight_metrics(r.record)["final_error_m"] == pytest.approx(b.final_error_m[i], abs=1e-9)


def test_batch_one_diverging_vehicle():
    wp = WAYPOINTS.copy()
    wp[2] = (500.0, 0.0, 1.0)
    b = fly_batch(PIDController(P), wp, Scenario(duration_s=3.0))
    assert list(b.diverged) == [False, False, True, False]
    assert np.isnan(b.final_error_m[2]) and b.diverged_at_s[2] == pytest.approx(0.01)
    assert np.isnan(b.diverged_at_s[[0, 1, 3]]).all()
    assert np.isfinite(b.final_error_m[[0, 1, 3]]).all()
    # The others fly exactly as without the diverging one.
    ok = fly_batch(PIDController(P), WAYPOINTS[[0, 1, 3]], Scenario(duration_s=3.0))
    np.testing.assert_allclose(b.final_error_m[[0, 1, 3]], ok.final_error_m, rtol=0, atol=1e-12)
    assert all(np.isfinite(s).all() for s in b.final_state)


def test_batch_rejects_bad_waypoints_shape():
    with pytest.raises(ValueError):
        fly_batch(PIDController(P), np.zeros((3, 2)), Scenario(duration_s=0.01))


# --- sampling, control rate ------------------------------------------------------------

def test_record_every_and_control_period():
    r = fly(PIDController(P), Scenario(record_every=10, control_period_steps=4))
    assert not r.diverged
    assert len(r.record) == 1501  # 15000 steps / 10 + the initial sample
    np.testing.assert_allclose(np.diff(r.record.t_s), 0.01, atol=1e-12)
    assert r.record.t_s[-1] == pytest.approx(15.0)
    assert r.record.meta["control_period_s"] == pytest.approx(0.004)
    assert flight_metrics(r.record)["final_error_m"] < 0.02
    np.testing.assert_array_equal(r.record.position_m[-1], r.final_state[:3])


@pytest.mark.parametrize("kw", [dict(duration_s=0.0), dict(duration_s=-1.0), dict(duration_s=float("nan")),
                                dict(waypoints=()), dict(waypoints=(Waypoint((1.0, float("nan"), 1.0)),)),
                                dict(waypoints=(Waypoint((1.0, 1.0)),)), dict(record_every=0),
                                dict(control_period_steps=0)])
def test_scenario_rejects_bad_input(kw):
    with pytest.raises(ValueError):
        Scenario(**kw)


# --- physical limits ---------------------------------------------------------------------

def test_take_off_from_the_ground_with_limits():
    # On the ground, motors stopped; saturated motors (thrust-to-weight 2) and a ground plane.
    scenario = Scenario(saturate=True, ground=True, initial_state=rest_state(P),
                        waypoints=(Waypoint((0.0, 0.0, 1.0)),))
    r = fly(PIDController(P, thrust_max_N=P.thrust_max_N), scenario)
    assert not r.diverged
    z = r.record.position_m[:, 2]
    assert z.min() >= 0.0
    assert abs(z[-1] - 1.0) < 0.05
    F = r.record.motor_forces_N
    assert F.min() >= 0.0 and F.max() <= P.motor_force_max_N + 1e-12


# --- waypoint schedule -------------------------------------------------------------------

@pytest.mark.parametrize("record_every", [1, 100])
def test_waypoint_schedule(record_every):
    scenario = Scenario(waypoints=(Waypoint((1.0, 1.0, 1.0), 0.0), Waypoint((0.0, 0.0, 2.0), 10.0)),
                        duration_s=25.0, record_every=record_every)
    r = fly(PIDController(P), scenario)
    assert not r.diverged
    t, ref = r.record.t_s, r.record.reference_position_m
    before, after = t < 10.0 - 1e-9, t >= 10.0 - 1e-9
    np.testing.assert_array_equal(ref[before], np.tile([1.0, 1.0, 1.0], (before.sum(), 1)))
    np.testing.assert_array_equal(ref[after], np.tile([0.0, 0.0, 2.0], (after.sum(), 1)))
    m = flight_metrics(r.record)
    # A waypoint holds "from start_s on": the record shows it from the sample at t = 10 s.
    assert m["reference_switch_time_s"] == pytest.approx(10.0, abs=1e-9)
    assert m["final_error_m"] < 0.05
    # Before the switch the vehicle had reached the first waypoint.
    i = np.nonzero(before)[0][-1]
    assert np.linalg.norm(r.record.position_m[i] - [1.0, 1.0, 1.0]) < 0.05


def test_first_waypoint_must_start_at_zero():
    with pytest.raises(ValueError):
        fly(PIDController(P), Scenario(waypoints=(Waypoint((1.0, 1.0, 1.0), 1.0),), duration_s=0.1))


def test_record_always_ends_with_the_final_state():
    # 1,005 steps recorded every 10: samples at 0, 10, ..., 1000 steps and the final 1005th.
    r = fly(PIDController(P), Scenario(duration_s=1.005, record_every=10))
    assert r.record.t_s[-1] == pytest.approx(1.005, abs=1e-12)
    np.testing.assert_array_equal(r.record.position_m[-1], r.final_state[:3])
    assert len(r.record) == 102
