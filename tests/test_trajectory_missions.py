"""Trajectory missions on the user's path: a mission file through the CLI (mavquad sim, mavquad
fly on the built-in SITL), the tlog read back by mavquad plot, and the validation of [trajectory]."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mavquad.cli import main
from mavquad.control.types import Reference, State
from mavquad.metrics import trajectory_metrics
from mavquad.mission import BRIDGE_MAX_TILT_DEG, MissionError, load_mission, parse_mission
from mavquad.record import FlightRecord

REPO = Path(__file__).resolve().parents[1]
CIRCLE = str(REPO / "missions/thesis/pid_sitl_circle.toml")
FIGURE8 = str(REPO / "missions/thesis/pid_sitl_figure8.toml")

BASE = """
[mission]
name = "t"
duration_s = 20.0
[vehicle]
preset = "thesis"
[controller]
name = "pid"
interface = "attitude"
rate_hz = 250.0
[start]
mode = "takeoff"
altitude_m = 2.5
"""


def _json(capsys, *argv) -> dict:
    code = main([*argv, "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_shipped_trajectory_missions_one_of_each_kind_per_vehicle_folder():
    for folder in ("thesis", "px4", "ardupilot"):
        for kind in ("circle", "figure8"):
            files = sorted((REPO / "missions" / folder).glob(f"*{kind}*.toml"))
            assert files, (folder, kind)
            for f in files:
                m = load_mission(f)
                assert m.trajectory is not None and m.trajectory.kind == kind
                assert m.trajectory.scheduled().end_s <= m.duration_s


def test_bridge_tilt_limit_is_the_offboard_default():
    from mavquad.offboard import Safety

    assert BRIDGE_MAX_TILT_DEG == Safety().max_tilt_deg


def test_unknown_key_lists_the_valid_ones():
    with pytest.raises(MissionError) as e:
        parse_mission(BASE + '[trajectory]\nkind = "circle"\ncentre_m = [0, 0, 0]\nradius_m = 1\nperiod_s = 8\n'
                             'radius = 2\n', "x.toml")
    assert str(e.value).startswith("x.toml: trajectory.radius: unknown key (did you mean 'radius_m'?); valid keys of a "
                                   "'circle' trajectory: kind, start_s, centre_m, radius_m")


def test_infeasible_circle_is_refused_with_its_numbers():
    # r = 2 m, T = 2 s: |a| = 4 pi^2 2 / 4 = 19.74 m/s^2 -> atan(19.74 / 9.81) = 63.6 deg of tilt
    text = BASE + '[trajectory]\nkind = "circle"\ncentre_m = [0, 0, 0]\nradius_m = 2\nperiod_s = 2\n'
    with pytest.raises(MissionError) as e:
        parse_mission(text, "x.toml")
    assert str(e.value) == ("x.toml: trajectory: circle: peak acceleration 19.7 m/s² needs 63.6° tilt, beyond "
                            "the bridge's setpoint tilt limit (35°): make it larger, slower (period_s) or ramp in "
                            "(ramp_s)")
    with pytest.raises(MissionError, match=r"needs 63.6° tilt, beyond controller 'pid''s max_tilt_deg \(30°\)"):
        parse_mission(text.replace("rate_hz = 250.0", "rate_hz = 250.0\n[controller.gains]\nmax_tilt_deg = 30.0"),
                      "x.toml")
    # the same circle slowed to T = 6 s needs atan(2.19 / 9.81) = 12.6 deg: flown
    assert parse_mission(text.replace("period_s = 2", "period_s = 6")).trajectory.kind == "circle"


def test_thrust_beyond_the_vehicle_is_refused():
    # r = 2 m: at T = 6 s |f| = sqrt(2.19^2 + 9.81^2) = 1.025 g < 1.05 g; at T = 4 s
    # sqrt(4.93^2 + 9.81^2) = 1.12 g > 1.05 g (and 26.7 deg of tilt, within 35)
    text = (BASE.replace('preset = "thesis"', 'preset = "thesis"\nthrust_to_weight = 1.05')
            + '[trajectory]\nkind = "circle"\ncentre_m = [0, 0, 0]\nradius_m = 2\nperiod_s = 6\n')
    parse_mission(text)
    with pytest.raises(MissionError, match=r"trajectory: circle: peak acceleration 4.93 m/s² needs .* N of thrust, "
                                           r"beyond the vehicle's"):
        parse_mission(text.replace("period_s = 6", "period_s = 4"), "x.toml")


@pytest.mark.parametrize("extra, where, words", [
    ('kind = "spiral"', "trajectory.kind", "'spiral' is not one of: circle, figure8, minimum_jerk"),
    ('kind = "circle"\ncentre_m = [0, 0, 0]\nradius_m = 1\nperiod_s = 8\nramp_s = 9', "trajectory.ramp_s",
     "the ramp-in and ramp-out would overlap"),
    ('kind = "circle"\ncentre_m = [0, 0, 0]\nradius_m = 1\nperiod_s = 8\nturns = 3', "trajectory.period_s",
     "the circle ends at t = 24 s (0 s + 24 s), after the end of the mission"),
    ('kind = "circle"\ncentre_m = [0, 0, -3]\nradius_m = 1\nperiod_s = 8', "trajectory",
     "below the ground (2.5 m below the start)"),
    ('kind = "minimum_jerk"\npoints_m = [[0, 0, 0], [1, 0, 0]]\ntimes_s = [0, 0]', "trajectory.times_s[1]",
     "0 s is not after times_s[0] = 0 s"),
    ('kind = "minimum_jerk"\npoints_m = [[0, 0, 0], [1, 0]]\ntimes_s = [0, 3]', "trajectory.points_m[1]",
     "expected 3 numbers, got 2"),
])
def test_bad_trajectories_are_one_line_errors(extra, where, words):
    with pytest.raises(MissionError) as e:
        parse_mission(BASE + "[trajectory]\n" + extra + "\n", "x.toml")
    assert e.value.key == where, str(e.value)
    assert words in e.value.problem, str(e.value)


def test_waypoints_then_trajectory_need_its_start_time():
    wp = '[[waypoints]]\nposition_m = [-1, 0, 0]\nhold_s = 3\n'
    traj = '[trajectory]\nkind = "circle"\ncentre_m = [0, 0, 0]\nradius_m = 1\nperiod_s = 8\nphase_rad = 3.141592653589793\n'
    with pytest.raises(MissionError, match="trajectory.start_s: missing: with \\[\\[waypoints\\]\\]"):
        parse_mission(BASE + wp + traj, "x.toml")
    m = parse_mission(BASE + wp + traj + "start_s = 3.0\n")
    assert m.waypoints[0].position_m == (-1.0, 0.0, 0.0) and m.trajectory.start_s == 3.0


def test_every_thesis_controller_uses_the_reference_velocity_and_acceleration():
    """Feed-forward: each position law reads the reference's derivatives (a moving reference
    changes the command; with them zeroed it would not)."""
    from mavquad.mission import CONTROLLERS
    from mavquad.vehicle import THESIS_QUADROTOR

    s = State(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
              (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    still = Reference((0.0, 0.0, 0.0))
    for name in ("pid", "smc", "hosmc", "adaptive_pd", "autotune_pd"):  # the thesis's laws (not the autopilot's own)
        entry = CONTROLLERS[name]
        for ref in (Reference((0.0, 0.0, 0.0), velocity_m_s=(0.5, 0.0, 0.0)),
                    Reference((0.0, 0.0, 0.0), acceleration_m_s2=(0.0, 0.5, 0.0))):
            a = entry.factory(THESIS_QUADROTOR, entry.gains_type())
            b = entry.factory(THESIS_QUADROTOR, entry.gains_type())
            a.reset(s, 0.0)
            b.reset(s, 0.0)
            for k in range(1, 4):  # the HOSMC integrates its attitude command: its torque follows a step later
                wa, wb = a.update(0.004 * k, s, still), b.update(0.004 * k, s, ref)
            assert (wa.thrust_N, wa.torque_Nm) != (wb.thrust_N, wb.torque_Nm), (name, ref)
    # the HOSMC's (15), (18), (20) also read the reference's jerk (Vzddot_des, Vxddot_des, Vyddot_des)
    entry = CONTROLLERS["hosmc"]
    for jerk in ((0.5, 0.0, 0.0), (0.0, 0.5, 0.0), (0.0, 0.0, 0.5)):
        a, b = entry.factory(THESIS_QUADROTOR, entry.gains_type()), entry.factory(THESIS_QUADROTOR, entry.gains_type())
        a.reset(s, 0.0)
        b.reset(s, 0.0)
        for k in range(1, 4):
            wa = a.update(0.004 * k, s, still)
            wb = b.update(0.004 * k, s, Reference((0.0, 0.0, 0.0), jerk_m_s3=jerk))
        assert (wa.thrust_N, wa.torque_Nm) != (wb.thrust_N, wb.torque_Nm), jerk


def test_sim_flies_the_circle_direct_and_reports_its_metrics(capsys):
    m = _json(capsys, "sim", "--mission", CIRCLE)
    tr = m["trajectory"]
    assert m["status"] == "completed" and tr["kind"] == "circle"
    assert (tr["start_s"], tr["end_s"]) == (1.0, 16.0)
    # measured 7.5 mm RMS, 10 mm max, lag -7 ms (feed-forward of the reference's v and a)
    assert tr["rms_error_m"] < 0.02 and tr["max_error_m"] < 0.03 and abs(tr["lag_s"]) < 0.05
    assert "rms_error_m" in m


def test_sim_record_reference_is_the_circle(tmp_path, capsys):
    assert main(["sim", "--mission", CIRCLE, "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    rec = FlightRecord.load_npz(tmp_path / "record.npz")
    t, ref = rec.t_s, rec.reference_position_m
    on = (t >= 1.0) & (t <= 16.0)
    assert np.allclose(np.linalg.norm(ref[on] - [-1.0, 0.0, 0.0], axis=1), 1.0, atol=1e-9)
    assert np.allclose(ref[t < 1.0], 0.0)
    # a moving reference also gets the path seen from above; a waypoint step does not
    from mavquad.plots import PATH_FIGURE_NAME, moving_reference

    assert (tmp_path / PATH_FIGURE_NAME).stat().st_size > 10_000 and moving_reference(rec)
    import dataclasses

    step = dataclasses.replace(rec, reference_position_m=np.where(t[:, None] < 5.0, 0.0, 1.0) * np.ones((1, 3)))
    assert not moving_reference(step)


def test_fly_circle_on_the_sitl_and_plot_from_the_tlog_reproduces_the_metrics(tmp_path, capsys):
    s = _json(capsys, "fly", CIRCLE, "--out", str(tmp_path / "fly"))
    assert s["outcome"] == "completed"
    tr = s["trajectory"]
    assert tr["kind"] == "circle" and s["rms_error_m"] is not None
    # measured on the built-in SITL: 11.6 mm RMS, 16.7 mm max, lag -11 ms
    assert tr["rms_error_m"] < 0.03 and tr["max_error_m"] < 0.05 and abs(tr["lag_s"]) < 0.1
    p = _json(capsys, "plot", str(tmp_path / "fly" / "flight.tlog"), "--out", str(tmp_path / "plot"))
    pt = p["trajectory"]
    # the 50 Hz reference records with their velocity rebuild the reference to well under a millimetre
    assert pt["rms_error_m"] == pytest.approx(tr["rms_error_m"], rel=0.05)
    assert pt["max_error_m"] == pytest.approx(tr["max_error_m"], rel=0.05)
    assert pt["lag_s"] == pytest.approx(tr["lag_s"], abs=0.003)
    # a moving reference at 50 Hz, not at every 250 Hz step: about 15 s x 50 x 6 records
    from mavquad.tlog import read_tlog

    n = sum(1 for _, msg in read_tlog(tmp_path / "fly" / "flight.tlog")
            if msg.get_type() == "NAMED_VALUE_FLOAT" and msg.name == "ref_x")
    assert 700 < n < 900, n


def test_trajectory_metrics_lag_of_a_delayed_copy():
    t = np.arange(0.0, 20.0, 0.004)
    ref = np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])
    lag = 0.123
    pos = np.column_stack([np.cos(t - lag), np.sin(t - lag), np.zeros_like(t)])
    rec = FlightRecord(t_s=t, position_m=pos, velocity_m_s=np.zeros_like(pos), euler_rad=np.zeros_like(pos),
                       body_rates_rad_s=np.zeros_like(pos), reference_position_m=ref,
                       motor_forces_N=np.zeros((len(t), 4)), motor_speeds_rad_s=np.zeros((len(t), 4)),
                       wind_force_N=np.zeros_like(pos), meta={})
    m = trajectory_metrics(rec, 2.0, 18.0)
    assert m["lag_s"] == pytest.approx(lag, abs=1e-4)
    # |p - r| = 2 sin(lag / 2) on the unit circle: 0.12284 m everywhere
    assert m["rms_error_m"] == pytest.approx(2 * math.sin(lag / 2), rel=1e-6)
    assert m["rms_error_after_lag_m"] < 1e-4


def test_minimum_jerk_example_passes_its_corners_on_time(tmp_path, capsys):
    path = str(REPO / "missions/examples/smooth_square.toml")
    assert main(["sim", "--mission", path, "--out", str(tmp_path), "--json"]) == 0
    m = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    tr = m["trajectory"]
    assert tr["kind"] == "minimum_jerk" and (tr["start_s"], tr["end_s"]) == (1.0, 13.0)
    assert tr["rms_error_m"] < 0.01  # measured 1.7 mm (feed-forward; 2.3 deg of tilt at most)
    rec = FlightRecord.load_npz(tmp_path / "record.npz")
    for t_corner, corner in ((4.0, (1, 0, 0.5)), (7.0, (1, 1, 0.5)), (10.0, (0, 1, 0))):
        k = int(np.argmin(np.abs(rec.t_s - t_corner)))
        assert np.allclose(rec.reference_position_m[k], corner, atol=1e-9)


def test_trajectory_arena_cells_are_valid_missions(tmp_path):
    """missions/arena/sitl_trajectories.toml: each (controller, task) cell written as the arena
    writes it is a valid mission, with the task's trajectory or [wind]."""
    from studies.arena import load_arena, write_cell_mission

    arena = load_arena(REPO / "missions/arena/sitl_trajectories.toml")
    kinds = set()
    for c in arena.controllers:
        for t in arena.tasks:
            m = load_mission(write_cell_mission(c, t, tmp_path / c.name / t.name))
            kinds.add(m.trajectory.kind if m.trajectory is not None else ("wind" if m.wind is not None else None))
    assert kinds == {"circle", "figure8", "wind"}
