"""A PX4 ULog read as a ``FlightRecord``: the same metrics and figures, from the autopilot's side.

PX4 logs its own uORB topics (``pyulog`` reads them); the one decoder of the format is here, as
``mavquad.flightlog`` is the one of a tlog. A sample is taken at every ``vehicle_local_position``
(PX4's estimate, NED) within the OFFBOARD segment (``vehicle_status.nav_state`` =
NAVIGATION_STATE_OFFBOARD), or the armed segment when the flight never was in OFFBOARD; the
other topics are held at their latest value (zero-order hold): ``vehicle_attitude`` (q, body
FRD -> NED), ``vehicle_angular_velocity`` (FRD), ``actuator_outputs`` (PWM, through
``mavquad.vehicle.motor_force_from_pwm`` as SERVO_OUTPUT_RAW is in a tlog: it is the same
output). Converted to the thesis frame by ``mavquad.frames``; positions and time relative to the
segment's start, as ``record_from_tlog`` does. ULog timestamps are PX4's boot clock
(hrt_absolute_time, microseconds): the clock of ``time_boot_ms`` in its MAVLink messages.

The ULog knows nothing of the bridge's waypoints: ``reference_position_m`` is NaN (the tracking
metrics None) unless a reference is passed (``mavquad plot flight.tlog --ulog`` passes the tlog's).
``setpoint_series`` gives PX4's attitude setpoint beside its attitude, for the overlay figure.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from mavquad.frames import (body_rates_frd_to_flu, euler_from_quaternion, position_ned_to_enu,
                            quaternion_ned_frd_to_enu_flu)
from mavquad.record import FlightRecord
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams, motor_force_from_pwm, rotor_speed_from_force

#: vehicle_status.nav_state of OFFBOARD, and vehicle_status.arming_state of ARMED (PX4 v1.15 msg/)
NAVIGATION_STATE_OFFBOARD = 14
ARMING_STATE_ARMED = 2
TOPICS = ("vehicle_status", "vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity",
          "actuator_outputs", "vehicle_attitude_setpoint", "vehicle_rates_setpoint",
          "vehicle_local_position_groundtruth")
#: What the record is sampled on, in order of preference: the first of these the log has.
SAMPLE_TOPICS = ("vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity", "actuator_outputs")
#: What a record's columns come from (a missing topic leaves its columns NaN and is named in meta["missing"]).
RECORD_TOPICS = ("vehicle_status", "vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity",
                 "actuator_outputs")


def read_topics(path, topics=TOPICS) -> dict:
    """``{topic: {field: array}}`` for the first instance (multi id 0) of each topic in the ULog
    at ``path`` that has data; fields named as pyulog names them (``q[0]``, ``output[3]``)."""
    try:
        from pyulog import ULog
    except ImportError as e:  # a dependency of mavquad: only a broken install gets here
        raise ValueError(f"reading a ULog needs pyulog ({e}); pip install pyulog") from None
    try:
        ulog = ULog(str(path), list(topics), parse_header_only=False)
    except (OSError, ValueError, IndexError, KeyError, TypeError, UnicodeDecodeError, struct.error) as e:
        raise ValueError(f"{path}: not a readable ULog ({type(e).__name__}: {e})") from None
    out: dict = {}
    for d in ulog.data_list:
        if d.multi_id == 0 and len(d.data.get("timestamp", ())):
            out[d.name] = {k: np.asarray(v) for k, v in d.data.items()}
    return out


def segment_us(status: dict) -> tuple[int, int, str]:
    """(start, end, what) [us, PX4 boot clock] of the OFFBOARD segment, else of the armed one."""
    t = status["timestamp"].astype(np.int64)
    for what, on in (("offboard", status["nav_state"] == NAVIGATION_STATE_OFFBOARD),
                     ("armed", status["arming_state"] == ARMING_STATE_ARMED)):
        if on.any():
            first = int(on.argmax())
            rest = ~on[first:]
            end = int(t[first + int(rest.argmax())]) if rest.any() else np.iinfo(np.int64).max
            return int(t[first]), end, what
    raise ValueError("the vehicle was never armed in this ULog (vehicle_status)")


def _held(t_src: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``values`` at the latest ``t_src <= t`` (NaN before the first sample)."""
    idx = np.searchsorted(t_src, t, side="right") - 1
    out = values[np.clip(idx, 0, None)].astype(float)
    out[idx < 0] = np.nan
    return out


def _columns(d: dict, names) -> np.ndarray:
    return np.column_stack([np.asarray(d[n], dtype=float) for n in names])


def quaternions_enu_flu(q_ned_frd: np.ndarray) -> np.ndarray:
    """(K, 4) PX4 quaternions (w, x, y, z; body FRD -> NED) -> thesis (ENU/FLU), row by row."""
    return np.column_stack(quaternion_ned_frd_to_enu_flu(*q_ned_frd.T))


def euler_thesis(q_ned_frd: np.ndarray) -> np.ndarray:
    """(K, 4) PX4 quaternions -> (K, 3) thesis ZYX Euler angles (phi, theta, psi) [rad]."""
    return np.column_stack(euler_from_quaternion(*quaternions_enu_flu(q_ned_frd).T))


def record_from_ulog(path, params: QuadrotorParams = THESIS_QUADROTOR, topics: dict | None = None,
                     reference=None) -> FlightRecord:
    """The flight in the ULog at ``path`` as a FlightRecord (module docstring). ``topics``: what
    ``read_topics`` returned, if already read. ``reference``: a callable ``t_boot_s -> (K, 3)``
    reference positions (ENU, relative to the segment's start) or None (NaN).

    Whatever the log holds is used: without ``vehicle_status`` the segment is the whole log,
    without ``vehicle_local_position`` the samples are the next topic of ``SAMPLE_TOPICS`` it has
    (positions NaN), and so on; ``meta["missing"]`` names each topic of ``RECORD_TOPICS`` the log
    lacks. Only a log with none of ``SAMPLE_TOPICS`` is refused. PX4 SIH's own truth over the same
    segment: :func:`truth_from_ulog`."""
    topics = read_topics(path) if topics is None else topics
    missing = [name for name in RECORD_TOPICS if name not in topics]
    clock = next((name for name in SAMPLE_TOPICS if name in topics), None)
    if clock is None:
        raise ValueError(f"{path}: none of {', '.join(SAMPLE_TOPICS)} in this ULog: nothing to plot")
    if "vehicle_status" in topics:
        t0_us, t1_us, what = segment_us(topics["vehicle_status"])
    else:
        t0_us, t1_us, what = int(topics[clock]["timestamp"][0]), int(topics[clock]["timestamp"][-1]), "whole log"
    src = topics[clock]
    t_us = src["timestamp"].astype(np.int64)
    sel = (t_us >= t0_us) & (t_us <= t1_us)
    if sel.sum() < 2:
        raise ValueError(f"{path}: fewer than two {clock} samples in the {what} segment")
    t_us = t_us[sel]
    k = len(t_us)
    origin = np.full(3, np.nan)
    enu = vel = np.full((k, 3), np.nan)
    if clock == "vehicle_local_position":
        lp = src
        ned = _columns(lp, ("x", "y", "z"))[sel]
        enu = np.column_stack(position_ned_to_enu(*ned.T))
        origin = enu[0].copy()
        vel = np.column_stack(position_ned_to_enu(*_columns(lp, ("vx", "vy", "vz"))[sel].T))
    euler = np.full((k, 3), np.nan)
    att = topics.get("vehicle_attitude")
    if att is not None:
        q = _held(att["timestamp"], _columns(att, [f"q[{i}]" for i in range(4)]), t_us)
        ok = np.isfinite(q).all(axis=1)
        if ok.any():
            euler[ok] = euler_thesis(q[ok])
    rates = np.full((k, 3), np.nan)
    av = topics.get("vehicle_angular_velocity")
    if av is not None:
        rates = np.column_stack(body_rates_frd_to_flu(*_held(av["timestamp"],
                                                             _columns(av, ("xyz[0]", "xyz[1]", "xyz[2]")), t_us).T))
    forces = np.full((k, 4), np.nan)
    ao = topics.get("actuator_outputs")
    if ao is not None:
        pwm = _held(ao["timestamp"], _columns(ao, [f"output[{i}]" for i in range(4)]), t_us)
        forces = np.vectorize(lambda u: motor_force_from_pwm(params, u) if np.isfinite(u) else np.nan)(pwm)
    t_s = (t_us - t0_us) * 1e-6
    ref = np.full((k, 3), np.nan) if reference is None else np.asarray(reference(t_us * 1e-6), dtype=float)
    meta = {"source": str(path), "controller": "from ULog", "segment": what, "sampled_on": clock,
            "missing": missing, "t0_boot_s": t0_us * 1e-6, "t1_boot_s": min(t1_us, int(t_us[-1])) * 1e-6,
            "origin_enu_m": origin.tolist()}
    return FlightRecord(
        t_s=t_s, position_m=enu - origin, velocity_m_s=vel, euler_rad=euler, body_rates_rad_s=rates,
        reference_position_m=ref, motor_forces_N=forces,
        motor_speeds_rad_s=rotor_speed_from_force(params, forces, np), wind_force_N=np.zeros((k, 3)), meta=meta)


def truth_from_ulog(topics: dict, record: FlightRecord, reference=None) -> FlightRecord | None:
    """PX4 SIH's ``vehicle_local_position_groundtruth`` over ``record``'s segment (a
    :func:`record_from_ulog` of the same topics), relative to where it was at the segment's start
    (the target carried into the true frame there); None where the log has no truth."""
    gt = topics.get("vehicle_local_position_groundtruth")
    if gt is None:
        return None
    t0_us, t1_us = int(round(record.meta["t0_boot_s"] * 1e6)), int(round(record.meta["t1_boot_s"] * 1e6))
    t_us = gt["timestamp"].astype(np.int64)
    sel = (t_us >= t0_us) & (t_us <= t1_us)
    if sel.sum() < 2:
        return None
    t_us = t_us[sel]
    k = len(t_us)
    enu = np.column_stack(position_ned_to_enu(*_columns(gt, ("x", "y", "z"))[sel].T))
    vel = np.column_stack(position_ned_to_enu(*_columns(gt, ("vx", "vy", "vz"))[sel].T))
    ref = np.full((k, 3), np.nan) if reference is None else np.asarray(reference(t_us * 1e-6), dtype=float)
    nan4 = np.full((k, 4), np.nan)
    return FlightRecord(t_s=(t_us - t0_us) * 1e-6, position_m=enu - enu[0], velocity_m_s=vel,
                        euler_rad=np.full((k, 3), np.nan), body_rates_rad_s=np.full((k, 3), np.nan),
                        reference_position_m=ref, motor_forces_N=nan4, motor_speeds_rad_s=nan4,
                        wind_force_N=np.zeros((k, 3)), meta={"controller": "from ULog (simulator truth)"})


def setpoint_series(topics: dict, t0_boot_s: float, t1_boot_s: float) -> dict:
    """PX4's attitude setpoint and attitude in ``[t0, t1]`` of the boot clock:
    ``{"setpoint": (t_boot_s, euler, thrust, q_d), "attitude": (t_boot_s, euler, q)}`` with
    ``euler`` thesis ZYX angles [rad], ``thrust`` normalized (0..1, -thrust_body[2]) and the
    quaternions as PX4 logged them (body FRD -> NED); a key is absent when its topic is."""
    out: dict = {}
    for name, key in (("vehicle_attitude_setpoint", "q_d"), ("vehicle_attitude", "q")):
        d = topics.get(name)
        if d is None:
            continue
        t = d["timestamp"] * 1e-6
        sel = (t >= t0_boot_s) & (t <= t1_boot_s)
        q = _columns(d, [f"{key}[{i}]" for i in range(4)])[sel]
        if name == "vehicle_attitude_setpoint":
            out["setpoint"] = (t[sel], euler_thesis(q), -np.asarray(d["thrust_body[2]"], dtype=float)[sel], q)
        else:
            out["attitude"] = (t[sel], euler_thesis(q), q)
    return out


def is_ulog(path) -> bool:
    """A ULog by its magic bytes (whatever its name)."""
    try:
        with open(Path(path), "rb") as fh:
            return fh.read(7) == b"ULog\x01\x12\x35"
    except OSError:
        return False
