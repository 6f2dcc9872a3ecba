"""Simulator ground truth: decoded in one place, judged on after the flight, never flown on.

PX4 SIH streams HIL_STATE_QUATERNION on request, ArduPilot SITL SIM_STATE; the built-in SITL
emulates PX4 SIH. summary.json's ``truth`` repeats the tracking metrics against the true
position (the target carried into the true frame where offboard control began) and
``estimate_error`` says how far the autopilot's estimate was from it.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavquad.cli import main
from mavquad.frames import EARTH_RADIUS_M
from mavquad.link.telemetry import VehicleTelemetry
from mavquad.metrics import estimate_error_metrics, truth_metrics
from mavquad.record import FlightRecord

MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def _decoded(msg):
    """``msg`` packed and parsed as the link would (so its source ids and field types are real)."""
    buf = msg.pack(MAV)
    parser = mavlink.MAVLink(None)
    return parser.parse_char(buf)


def _hil(lat_e7, lon_e7, alt_mm, vel_cm_s=(0, 0, 0), time_usec=5_000_000, q=(1.0, 0.0, 0.0, 0.0)):
    return _decoded(mavlink.MAVLink_hil_state_quaternion_message(
        time_usec, list(q), 0.1, -0.2, 0.3, lat_e7, lon_e7, alt_mm, *vel_cm_s, 0, 0, 0, 0, -1000))


def _telemetry_at(time_boot_ms=5000) -> VehicleTelemetry:
    tel = VehicleTelemetry(system_id=1, autopilot=mavlink.MAV_AUTOPILOT_PX4)
    tel.time_boot_ms = time_boot_ms
    return tel


def test_hil_state_quaternion_is_the_truth_in_local_ned_about_its_first_sample():
    tel = _telemetry_at()
    tel.update(_hil(473977420, 85455940, 488_000))
    assert tel.truth.position_ned_m == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert tel.truth_origin == pytest.approx((47.397742, 8.545594, 488.0))
    # 100 degE7 north = 1e-5 deg = R * 1e-5 * pi / 180 = 1.111949 m; 2.5 m up is -2.5 m down
    tel.update(_hil(473977420 + 100, 85455940, 490_500, vel_cm_s=(150, -20, -35), time_usec=5_020_000))
    t = tel.truth
    assert t.position_ned_m[0] == pytest.approx(EARTH_RADIUS_M * math.radians(1e-5), rel=1e-6)
    assert t.position_ned_m[0] == pytest.approx(1.111949, abs=1e-6)
    assert abs(t.position_ned_m[1]) < 1e-6 and t.position_ned_m[2] == pytest.approx(-2.5)
    assert t.velocity_ned_m_s == pytest.approx((1.5, -0.2, -0.35))
    assert t.rates_frd == pytest.approx((0.1, -0.2, 0.3))
    assert t.time_boot_ms == pytest.approx(5020.0) and t.source == "HIL_STATE_QUATERNION"
    # the truth is not the state a controller flies on
    assert tel.position_ned is None and not tel.has_state


def test_sim_state_prefers_lat_int_and_takes_the_vehicle_time():
    tel = _telemetry_at(time_boot_ms=12_345)
    tel.autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    msg = mavlink.MAVLink_sim_state_message(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -9.8, 0.01, 0.02, 0.03,
                                            -35.0, 149.0, 584.0, 0.0, 0.0, 0.5, 0.25, -0.1, -353632610, 1491652300)
    tel.update(_decoded(msg))
    t = tel.truth
    assert t.lat_deg == pytest.approx(-35.363261) and t.lon_deg == pytest.approx(149.16523)
    assert t.velocity_ned_m_s == pytest.approx((0.5, 0.25, -0.1)) and t.time_boot_ms == 12_345.0
    assert t.source == "SIM_STATE"


@pytest.mark.parametrize("fields", [dict(lat_e7=0, lon_e7=0), dict(lat_e7=2_000_000_000, lon_e7=0)])
def test_a_truth_sample_out_of_range_is_dropped_and_counted(fields):
    tel = _telemetry_at()
    tel.update(_hil(alt_mm=488_000, **fields))
    assert tel.truth is None and tel.dropped == {"HIL_STATE_QUATERNION": 1}


def _record(t, pos, ref):
    k = len(t)
    return FlightRecord(t_s=np.asarray(t, float), position_m=np.asarray(pos, float), velocity_m_s=np.zeros((k, 3)),
                        euler_rad=np.zeros((k, 3)), body_rates_rad_s=np.zeros((k, 3)),
                        reference_position_m=np.asarray(ref, float), motor_forces_N=np.full((k, 4), np.nan),
                        motor_speeds_rad_s=np.full((k, 4), np.nan), wind_force_N=np.zeros((k, 3)))


def test_estimate_error_is_the_estimators_drift_since_offboard_began():
    # The estimate holds the target exactly; the truth drifts 1 cm/s east from t = 10 s: the vehicle
    # follows its estimate, so the true error is the drift, and the estimate minus the truth is minus it.
    t_est = np.arange(0.0, 20.0 + 1e-9, 0.004)
    ref = np.tile((1.0, 1.0, 1.0), (len(t_est), 1))
    est = _record(t_est, ref, ref)
    t_tr = np.arange(0.0, 20.0 + 1e-9, 0.02)
    drift = np.clip(t_tr - 10.0, 0.0, None) * 0.01
    true_pos = np.column_stack([1.0 + drift, np.ones_like(t_tr), np.ones_like(t_tr)])
    truth = _record(t_tr, true_pos, np.tile((1.0, 1.0, 1.0), (len(t_tr), 1)))
    err = estimate_error_metrics(est, truth, settle_time_s=10.0)
    assert err["max_m"] == pytest.approx(0.10, abs=1e-9)
    assert err["p2p_m"] == pytest.approx([0.10, 0.0, 0.0], abs=1e-9)
    assert err["rms_m"] == pytest.approx(0.10 / math.sqrt(3), rel=0.01)  # a ramp's RMS
    assert err["window_s"] == pytest.approx([10.0, 20.0])
    m = truth_metrics(truth, settle_time_s=10.0)
    assert m["final_error_m"] == pytest.approx(0.10) and m["max_deviation_m"] == pytest.approx(0.10)


def test_estimate_error_of_records_that_do_not_overlap_is_empty_not_an_error():
    a = _record([0.0, 1.0], [[0, 0, 0]] * 2, [[0, 0, 0]] * 2)
    b = _record([5.0, 6.0], [[0, 0, 0]] * 2, [[0, 0, 0]] * 2)
    assert estimate_error_metrics(a, b)["max_m"] is None


@pytest.fixture(scope="module")
def main_job(tmp_path_factory):
    out = tmp_path_factory.mktemp("truth")
    assert main(["fly", "missions/thesis/pid_waypoint.toml", "--out", str(out), "--quiet"]) == 0
    return out


def test_fly_on_the_built_in_sitl_logs_the_truth_and_reports_it(main_job):
    s = json.loads((main_job / "summary.json").read_text())
    truth, err = s["truth"], s["estimate_error"]
    assert truth["source"] == "HIL_STATE_QUATERNION" and "truth_reason" not in s
    assert truth["samples"] > 15 * 50 * 0.9  # 50 Hz over the 15 s of offboard control
    # the built-in SITL's estimate is the truth (no noise asked for): they differ by the message's
    # resolution only (lat/lon in 1e-7 degrees: 1.1 cm north, 0.75 cm east at 47.4 deg N)
    assert max(err["p2p_m"]) <= 0.0115 and err["max_m"] < 0.01, err
    assert abs(truth["final_error_m"] - s["final_error_m"]) < 0.01
    assert abs(truth["max_deviation_m"] - s["max_deviation_m"]) < 0.01


def test_plot_reads_the_truth_back_from_the_tlog(main_job, tmp_path, capsys):
    assert main(["plot", str(main_job / "flight.tlog"), "--out", str(tmp_path), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    s = json.loads((main_job / "summary.json").read_text())
    assert m["truth"]["max_deviation_m"] == pytest.approx(s["truth"]["max_deviation_m"], abs=1e-9)
    assert m["estimate_error"]["p2p_m"] == pytest.approx(s["estimate_error"]["p2p_m"], abs=1e-9)
    assert (tmp_path / "tlog_position.png").stat().st_size > 0


def test_a_tlog_without_truth_says_so(main_job, tmp_path, capsys):
    # the same flight with the truth taken out of its log: what a real vehicle's tlog looks like
    from mavquad.tlog import TlogWriter, iter_tlog_records

    stripped = tmp_path / "no_truth.tlog"
    with TlogWriter(stripped) as w:
        for rec in iter_tlog_records(main_job / "flight.tlog"):
            if rec.msg is None or rec.msg.get_type() != "HIL_STATE_QUATERNION":
                w.write_bytes(rec.packet, rec.t_unix_s)
    assert main(["plot", str(stripped), "--out", str(tmp_path / "p"), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["truth"] is None and m["estimate_error"] is None and "ground truth" in m["truth_reason"]
    assert m["max_deviation_m"] is not None


# ------------------------------------------------------------------ the built-in SITL's estimator drift

def _drift_series(drift, seconds: float = 400.0):
    from sitl.vehicle import SitlVehicle

    v = SitlVehicle(estimator_drift=drift, ground=True)
    est, truth = [], []
    dt = v.dt_s * v.control_period_steps
    for k in range(1, int(seconds / dt)):
        v.advance_to(k * dt)
        est.append(v.estimate.position_ned)
        s = v.truth()
        truth.append((s[1] + v.home_local_ned[0], s[0] + v.home_local_ned[1], -s[2] + v.home_local_ned[2]))
    return np.asarray(est) - np.asarray(truth), dt


def test_estimator_drift_is_off_by_default_and_the_estimate_is_the_truth():
    from sitl.vehicle import EstimatorDrift

    d, _ = _drift_series(EstimatorDrift(), seconds=2.0)
    assert np.abs(d).max() < 1e-9


def test_estimator_drift_has_the_fitted_standard_deviation_and_correlation_time():
    # a first-order Gauss-Markov process: stationary std sigma, lag-tau autocorrelation 1/e
    from sitl.vehicle import ESTIMATOR_DRIFTS

    drift = ESTIMATOR_DRIFTS["px4_sih_gnss"]
    d, dt = _drift_series(drift)
    for axis, sigma, tau in ((0, drift.horizontal_m, drift.tau_horizontal_s), (1, drift.horizontal_m, drift.tau_horizontal_s),
                             (2, drift.vertical_m, drift.tau_vertical_s)):
        x = d[:, axis]
        n_independent = len(x) * dt / (2 * tau)  # samples one correlation time apart, roughly
        assert x.std() == pytest.approx(sigma, rel=4 / math.sqrt(n_independent)), (axis, x.std(), sigma)
        if axis < 2:  # ~200 correlation times: the lag-tau autocorrelation's estimate is within +-0.15
            lag = int(round(tau / dt))
            rho = np.corrcoef(x[:-lag], x[lag:])[0, 1]
            assert rho == pytest.approx(math.exp(-1.0), abs=0.15), (axis, rho)
    # reproducible by seed, different with another
    again, _ = _drift_series(drift, seconds=5.0)
    assert np.array_equal(again, d[:len(again)])
    import dataclasses

    other, _ = _drift_series(dataclasses.replace(drift, seed=1), seconds=5.0)
    assert not np.allclose(other, again)


def test_a_mission_with_estimator_drift_flies_and_the_truth_shows_the_wander(tmp_path):
    mission = tmp_path / "drift.toml"
    text = open("missions/thesis/pid_sitl_waypoint.toml").read()
    mission.write_text(text.replace("[sitl]\n", '[sitl]\nestimator_drift = "px4_sih_gnss"\n', 1))
    assert main(["fly", str(mission), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    p2p = s["estimate_error"]["p2p_m"]
    # decimetres, as on real PX4 SIH (0.27 / 0.33 / 0.86 m measured), not the millimetres of no drift
    assert 0.05 < min(p2p[:2]) and max(p2p[:2]) < 0.8 and 0.2 < p2p[2] < 2.0, p2p
    assert s["truth"]["max_deviation_m"] > 2 * 0.0115


def test_estimator_drift_is_validated_like_every_key(tmp_path, capsys):
    mission = tmp_path / "bad.toml"
    text = open("missions/thesis/pid_sitl_waypoint.toml").read()
    mission.write_text(text.replace("[sitl]\n", '[sitl]\nestimator_drift = "gps"\n', 1))
    assert main(["fly", str(mission), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "sitl.estimator_drift" in err and "px4_sih_gnss" in err and "Traceback" not in err
