"""Metrics on hand-built synthetic FlightRecords with hand-checkable answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mavquad.metrics import chattering_window, flight_metrics
from mavquad.record import FlightRecord

REQUIRED_KEYS = {
    "final_error_m", "final_error_axis_m", "max_deviation_m", "max_deviation_axis_m",
    "settle_window_s", "rms_error_m", "rms_error_axis_m", "settling_time_s",
    "settling_time_axis_s", "overshoot_m", "overshoot_axis_m", "max_tilt_deg",
    "control_effort_N2s", "chattering_n_per_s", "chattering_total_n_per_s",
    "min_motor_force_N", "max_motor_force_N", "negative_force_fraction", "duration_s",
    "samples",
}


def make_record(t, position, reference=None, forces=None, euler=None, meta=None):
    t = np.asarray(t, dtype=float)
    K = len(t)
    position = np.asarray(position, dtype=float)
    if reference is None:
        reference = np.zeros((K, 3))
    reference = np.broadcast_to(np.asarray(reference, dtype=float), (K, 3)).copy()
    forces = np.full((K, 4), 2.0) if forces is None else np.asarray(forces, dtype=float)
    euler = np.zeros((K, 3)) if euler is None else np.broadcast_to(
        np.asarray(euler, dtype=float), (K, 3)).copy()
    return FlightRecord(
        t_s=t, position_m=position, velocity_m_s=np.zeros((K, 3)), euler_rad=euler,
        body_rates_rad_s=np.zeros((K, 3)), reference_position_m=reference,
        motor_forces_N=forces, motor_speeds_rad_s=np.full((K, 4), 400.0),
        wind_force_N=np.zeros((K, 3)), meta=dict(meta or {}))


def _assert_plain(obj):
    """Only JSON-native Python types (no numpy scalars), and strict JSON works."""
    if isinstance(obj, dict):
        for v in obj.values():
            _assert_plain(v)
    elif isinstance(obj, list):
        for v in obj:
            _assert_plain(v)
    else:
        assert obj is None or type(obj) in (float, int, bool), (obj, type(obj))


def check_json(m):
    _assert_plain(m)
    json.dumps(m, allow_nan=False)
    assert REQUIRED_KEYS <= set(m)


def exp_step(dt=0.01, T=20.0):
    """z climbs to the 1 m reference as 1 - exp(-t): |e| = exp(-t)."""
    t = np.arange(int(round(T / dt)) + 1) * dt
    pos = np.zeros((len(t), 3))
    pos[:, 2] = 1.0 - np.exp(-t)
    return make_record(t, pos, reference=[0.0, 0.0, 1.0])


def test_exp_step_settling_and_no_overshoot():
    rec = exp_step()
    m = flight_metrics(rec, band_m=0.05)
    check_json(m)
    t = rec.t_s
    # first sample with exp(-t) <= 0.05, i.e. t >= ln 20 = 2.9957 -> 3.00 on a 10 ms grid
    expected = t[np.argmax(np.exp(-t) <= 0.05)]
    assert expected == pytest.approx(3.0)
    assert m["settling_time_s"] == pytest.approx(expected)
    assert m["settling_time_axis_s"] == [0.0, 0.0, pytest.approx(expected)]
    assert m["reference_switch_time_s"] == 0.0
    assert m["overshoot_m"] == 0.0 and m["overshoot_axis_m"] == [0.0, 0.0, 0.0]
    assert m["final_error_m"] == pytest.approx(math.exp(-20.0))
    assert m["final_error_axis_m"] == [0.0, 0.0, pytest.approx(math.exp(-20.0))]
    assert m["settle_window_s"] == [10.0, 20.0] and m["settle_window_fallback"] is False
    assert m["max_deviation_m"] == pytest.approx(math.exp(-10.0))
    assert m["max_deviation_axis_m"] == [0.0, 0.0, pytest.approx(math.exp(-10.0))]
    assert m["duration_s"] == pytest.approx(20.0) and m["samples"] == len(t)


def test_piecewise_linear_overshoot_and_settling():
    # z: 0 -> 1.2 linearly over [0, 2], back to 1.0 over [2, 3], then holds; ref z = 1.
    # x: 0 -> -2.3 over [0, 2], back to -2.0 over [2, 3]; ref x = -2 (travel is negative).
    t = np.arange(0, 121) / 10.0  # 0 .. 12 s, 0.1 s
    z = np.interp(t, [0, 2, 3, 12], [0, 1.2, 1.0, 1.0])
    x = np.interp(t, [0, 2, 3, 12], [0, -2.3, -2.0, -2.0])
    pos = np.column_stack([x, np.zeros_like(t), z])
    rec = make_record(t, pos, reference=[-2.0, 0.0, 1.0])
    m = flight_metrics(rec, band_m=0.07)
    check_json(m)
    assert m["overshoot_axis_m"] == [pytest.approx(0.3), 0.0, pytest.approx(0.2)]
    assert m["overshoot_m"] == pytest.approx(0.3)
    # z error on [2, 3] is 0.2 (3 - t) <= 0.07 from t >= 2.65 -> first sample 2.7
    # (the climb crossed the band near t = 1.9 but left it again: not settled then)
    assert m["settling_time_axis_s"][2] == pytest.approx(2.7)
    # x error 0.3 (3 - t) <= 0.07 from t >= 2.7667 -> 2.8
    assert m["settling_time_axis_s"][0] == pytest.approx(2.8)
    # norm: sqrt(0.09 + 0.04) (3 - t) <= 0.07 from t >= 2.8059 -> 2.9
    assert m["settling_time_s"] == pytest.approx(2.9)
    assert m["final_error_m"] == pytest.approx(0.0, abs=1e-12)


def test_rms_of_constant_offset():
    t = np.linspace(0.0, 20.0, 201)
    ref = np.array([1.0, 2.0, 3.0])
    pos = np.tile(ref + [0.03, -0.04, 0.0], (len(t), 1))
    m = flight_metrics(make_record(t, pos, reference=ref))
    check_json(m)
    assert m["rms_error_m"] == pytest.approx(0.05)
    assert m["rms_error_axis_m"] == [pytest.approx(0.03), pytest.approx(0.04), 0.0]
    assert m["max_deviation_m"] == pytest.approx(0.05)
    assert m["final_error_axis_m"] == [pytest.approx(0.03), pytest.approx(0.04), 0.0]
    # a 0.05 m offset never enters a 0.04 m band; it is inside a 0.06 m band from the start
    assert flight_metrics(make_record(t, pos, reference=ref), band_m=0.04)["settling_time_s"] is None
    assert flight_metrics(make_record(t, pos, reference=ref), band_m=0.06)["settling_time_s"] == 0.0


def test_short_run_uses_last_20_percent():
    t = np.arange(51) / 10.0  # 0 .. 5 s < settle_time_s = 10
    pos = np.zeros((51, 3))
    pos[:, 0] = t  # x error = t
    m = flight_metrics(make_record(t, pos), settle_time_s=10.0)
    check_json(m)
    assert m["settle_window_fallback"] is True
    assert m["settle_window_s"] == [pytest.approx(4.0), pytest.approx(5.0)]  # last 11 samples
    assert m["max_deviation_m"] == pytest.approx(5.0)
    assert m["rms_error_m"] == pytest.approx(math.sqrt(np.mean(t[40:] ** 2)))


def square_forces(A=0.5):
    """t = k/100, 0..20 s. Forces 5 N for t < 10; then 5 +/- A, half period 50 samples (1 Hz)."""
    k = np.arange(2001)
    t = k / 100.0
    level = np.where((k // 50) % 2 == 0, A, -A)
    F = np.where(k < 1000, 5.0, 5.0 + level)
    return t, np.tile(F[:, None], (1, 4))


def test_chattering_square_wave():
    A = 0.5
    t, F = square_forces(A)
    rec = make_record(t, np.zeros((len(t), 3)), forces=F)
    m = flight_metrics(rec, settle_time_s=10.0)
    check_json(m)
    # window k = 1000..2000: jumps at k = 1050, 1100, ..., 2000 -> 20 jumps of 2A on 4 motors
    assert m["chattering_n_per_s"] == pytest.approx(20 * 2 * A * 4 / 10.0)  # 8 N/s
    # whole run: plus the single step of A at k = 1000, over 20 s
    assert m["chattering_total_n_per_s"] == pytest.approx((20 * 2 * A * 4 + A * 4) / 20.0)
    # arbitrary windows: 12..14 s -> jumps at 12.5, 13, 13.5, 14
    assert chattering_window(rec, 12.0, 14.0) == pytest.approx(4 * 2 * A * 4 / 2.0)
    assert chattering_window(rec, 0.0, 9.0) == 0.0
    assert chattering_window(rec, 30.0, 40.0) is None  # no samples


def test_control_effort_constant_forces():
    t = np.linspace(0.0, 20.0, 2001)
    F = np.full((len(t), 4), 3.0)
    m = flight_metrics(make_record(t, np.zeros((len(t), 3)), forces=F))
    assert m["control_effort_N2s"] == pytest.approx(4 * 3.0 ** 2 * 20.0)
    assert m["min_motor_force_N"] == 3.0 and m["max_motor_force_N"] == 3.0
    assert m["negative_force_fraction"] == 0.0
    assert m["chattering_n_per_s"] == 0.0


def test_negative_force_fraction():
    t = np.linspace(0.0, 20.0, 100)
    F = np.full((100, 4), 2.0)
    F[:25, 1] = -0.5
    m = flight_metrics(make_record(t, np.zeros((100, 3)), forces=F))
    assert m["negative_force_fraction"] == pytest.approx(0.25)
    assert m["min_motor_force_N"] == -0.5 and m["max_motor_force_N"] == 2.0


def test_tilt_of_constant_roll_and_pitch():
    t = np.linspace(0.0, 5.0, 51)
    roll = math.radians(10.0)
    m = flight_metrics(make_record(t, np.zeros((51, 3)), euler=[roll, 0.0, 1.0]))
    assert m["max_tilt_deg"] == pytest.approx(10.0)
    pitch = math.radians(20.0)
    m = flight_metrics(make_record(t, np.zeros((51, 3)), euler=[roll, pitch, -2.0]))
    assert m["max_tilt_deg"] == pytest.approx(
        math.degrees(math.acos(math.cos(roll) * math.cos(pitch))))


def test_reference_switch_measures_settling_from_last_waypoint_change():
    # hover at (0,0,1) until t = 5 (perfectly), then the waypoint jumps to (1,0,1);
    # x then follows 1 - exp(-(t - 5)).
    t = np.arange(2001) / 100.0
    ref = np.tile([0.0, 0.0, 1.0], (len(t), 1))
    ref[t >= 5.0, 0] = 1.0
    pos = np.tile([0.0, 0.0, 1.0], (len(t), 1))
    after = t >= 5.0
    pos[after, 0] = 1.0 - np.exp(-(t[after] - 5.0))
    rec = make_record(t, pos, reference=ref)
    m = flight_metrics(rec, band_m=0.05)
    check_json(m)
    assert m["reference_switch_time_s"] == pytest.approx(5.0)
    # within band before the switch does not count; measured from the switch: ln 20 -> 3.00
    assert m["settling_time_s"] == pytest.approx(3.0)
    assert m["settling_time_axis_s"] == [pytest.approx(3.0), 0.0, 0.0]
    assert m["overshoot_axis_m"] == [0.0, 0.0, 0.0]

    # an x overshoot on the new leg is measured in its direction of travel (+x)
    pos2 = pos.copy()
    pos2[after, 0] = 1.0 + 0.4 * np.sin(math.pi * (t[after] - 5.0)) * np.exp(-(t[after] - 5.0))
    pos2[after, 0] = np.where(t[after] < 5.0 + 0.5, t[after] - 5.0, pos2[after, 0])
    m2 = flight_metrics(make_record(t, pos2, reference=ref))
    e = pos2[after, 0] - 1.0
    assert m2["overshoot_axis_m"][0] == pytest.approx(max(0.0, e.max()))
    assert m2["overshoot_m"] == pytest.approx(e.max())


def test_nan_tail_is_ignored():
    rec = exp_step()
    for name in ("position_m", "velocity_m_s", "euler_rad", "motor_forces_N"):
        getattr(rec, name)[-100:] = np.nan
    m = flight_metrics(rec)
    check_json(m)
    last = rec.t_s[-101]  # last finite sample, t = 19.00
    assert m["final_error_m"] == pytest.approx(math.exp(-last))
    assert m["settle_window_s"] == [10.0, pytest.approx(last)]
    assert m["settling_time_s"] == pytest.approx(3.0)
    assert m["samples"] == 2001 and m["finite_samples"] == 1901
    assert m["control_effort_N2s"] == pytest.approx(4 * 4.0 * last)
    assert m["max_tilt_deg"] == 0.0


def test_all_nan_returns_none_not_errors():
    rec = exp_step(T=1.0)
    for name in ("position_m", "euler_rad", "motor_forces_N"):
        getattr(rec, name)[:] = np.nan
    m = flight_metrics(rec)
    check_json(m)
    assert m["final_error_m"] is None and m["max_deviation_m"] is None
    assert m["settling_time_s"] is None and m["overshoot_m"] is None
    assert m["settle_window_s"] == [None, None]
    assert m["max_tilt_deg"] is None and m["control_effort_N2s"] is None
    assert m["chattering_n_per_s"] is None and m["chattering_total_n_per_s"] is None
