"""A tlog read back as a ``FlightRecord``: the same metrics and figures for a real flight.

The vehicle's messages are decoded by ``VehicleTelemetry`` (the one decoder); a sample is
taken at every ODOMETRY (or LOCAL_POSITION_NED when the vehicle sends no ODOMETRY), on the
vehicle's clock, from the switch to OFFBOARD — the COMMAND_ACK accepting a DO_SET_MODE to
OFFBOARD (PX4 switches before it ACKs, its 1 Hz heartbeat shows it up to a second later), or
the first HEARTBEAT showing OFFBOARD if no such ACK is logged — to the ACK of the switch out of
it, or the first HEARTBEAT that no longer shows it.
Positions and time are relative to where offboard control began, as in ``mavquad fly``'s
own record (which starts at the first setpoint, a few steps earlier); the reference comes
from the NAMED_VALUE_FLOAT ``ref_x/ref_y/ref_z`` records mavquad logs from the offboard
component (a moving reference also logs its velocity ``ref_vx/ref_vy/ref_vz``: between two
records the reference is then extrapolated, r + v (t - t_record), second-order accurate at the
50 Hz it is logged at; ``meta["moving_reference_s"]`` is the [first, last] sample time it
moved, None for waypoints alone), and any other NAMED_VALUE_FLOAT (controller internals) goes to
``meta["internals"]`` as ``{name: {"t_s": [...], "values": [...]}}``. Motor forces are the last SERVO_OUTPUT_RAW's outputs 1-4 through PX4's PWM range
(``mavquad.vehicle.motor_force_from_pwm`` with ``params``, the thesis vehicle unless given);
NaN where the log has none.

The simulator's ground truth (HIL_STATE_QUATERNION from PX4 SIH or the built-in SITL, SIM_STATE
from ArduPilot SITL), where the log has it, becomes a second record (:func:`flight_records_from_tlog`)
sampled at each truth message over the same window: true positions relative to the true position
at the start of offboard control (interpolated between the truth samples around it), against the
same reference — the target carried into the true frame where offboard control began.
For an ArduPilot flight (no OFFBOARD mode: GUIDED from take-off) the window opens at the first
``ref_*`` record, the bridge's first mission step.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavquad.frames import euler_from_quaternion, position_ned_to_enu, quaternion_ned_frd_to_enu_flu, body_rates_frd_to_flu, velocity_ned_to_enu
from mavquad.link import px4
from mavquad.link.telemetry import VehicleTelemetry
from mavquad.record import FlightRecord
from mavquad.tlog import read_tlog
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams, rotor_speed_from_force

OFFBOARD_MAIN_MODE = px4.MODES[px4.OFFBOARD_MODE][0]
OFFBOARD_CUSTOM_MODE = OFFBOARD_MAIN_MODE << 16
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
_NAN4 = (float("nan"),) * 4


TRUTH_MESSAGES = ("HIL_STATE_QUATERNION", "SIM_STATE")


class FlightRecords(NamedTuple):
    """A tlog's offboard flight: what the autopilot estimated, and (where a simulator gave it) the truth."""

    estimate: FlightRecord
    truth: Optional[FlightRecord]
    truth_source: Optional[str]  # the message the truth came from, None without truth


def record_from_tlog(path, vehicle_system: int | None = None, params: QuadrotorParams = THESIS_QUADROTOR) -> FlightRecord:
    return flight_records_from_tlog(path, vehicle_system, params).estimate


def flight_records_from_tlog(path, vehicle_system: int | None = None,
                             params: QuadrotorParams = THESIS_QUADROTOR) -> FlightRecords:
    tel = VehicleTelemetry(system_id=vehicle_system)
    ref = [np.nan, np.nan, np.nan]
    ref_v = [0.0, 0.0, 0.0]  # the reference's velocity where logged (a trajectory), else 0
    ref_ms = [0]  # time_boot_ms of the last reference record
    # one pass over the tlog: a sample at every ODOMETRY where the vehicle sent it (the lockstep
    # SITL's state, PX4's estimate at the stream's rate), else at every LOCAL_POSITION_NED; both
    # collected, the choice made at the end (a first pass only to count them cost as much as this)
    samples = {"ODOMETRY": ([], [None]), "LOCAL_POSITION_NED": ([], [None])}  # rows, [first, last] moving
    truth_rows = []
    truth_origin = None  # the true position (local NED of Truth) at the start of offboard control
    truth_before = None  # the last truth sample before that start
    internals: dict = {}  # name -> (t_s list, value list), NAMED_VALUE_FLOAT other than ref_*
    origin = t0 = None
    asked_offboard = seen_offboard = False
    # common: every message decoded here is in it (SIM_STATE too); an ArduPilot-only one stays
    # MAVLink_unknown, skipped below. The "all" dialect would cost its 6.6 MB of generated code
    # in a bridge that never speaks it.
    for _, msg in read_tlog(Path(path), dialect="common"):
        mtype = msg.get_type()
        if mtype == "NAMED_VALUE_FLOAT":
            if msg.name in ("ref_x", "ref_y", "ref_z"):
                ref["xyz".index(msg.name[-1])] = msg.value
                ref_ms[0] = msg.time_boot_ms
                if msg.name == "ref_x":
                    ref_v[:] = [0.0, 0.0, 0.0]  # a step unless its velocity follows
                if (origin is None and tel.autopilot not in (None, mavlink.MAV_AUTOPILOT_PX4) and tel.has_state
                        and tel.armed):
                    # ArduPilot: GUIDED since take-off; the bridge's first mission step opens the window
                    s = tel.state(0.0)
                    origin, t0 = s.position_m, msg.time_boot_ms / 1000.0
            elif msg.name in ("ref_vx", "ref_vy", "ref_vz"):
                ref_v["xyz".index(msg.name[-1])] = msg.value
            elif origin is not None:  # a controller internal, on the vehicle's clock
                series = internals.setdefault(msg.name, ([], []))
                series[0].append(msg.time_boot_ms / 1000.0 - t0)
                series[1].append(msg.value)
            continue
        if mtype == "COMMAND_LONG" and msg.command == MAV_CMD_DO_SET_MODE:
            asked_offboard = int(msg.param2) == OFFBOARD_MAIN_MODE  # the offboard side asks for OFFBOARD
            continue
        if msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1 and mtype != "HEARTBEAT":
            continue
        tel.update(msg)
        if mtype in TRUTH_MESSAGES and tel.truth is not None and tel.truth.source == mtype:
            truth = tel.truth
            if origin is None:
                truth_before = truth
                continue
            t = truth.time_boot_ms / 1000.0 - t0
            if truth_origin is None:
                truth_origin = _truth_at(truth_before, truth, t0)
            n, e, d = (truth.position_ned_m[i] - truth_origin[i] for i in range(3))
            q = quaternion_ned_frd_to_enu_flu(*truth.q_ned_frd)
            truth_rows.append((t, position_ned_to_enu(n, e, d), velocity_ned_to_enu(*truth.velocity_ned_m_s),
                               euler_from_quaternion(*q),
                               body_rates_frd_to_flu(*truth.rates_frd) if truth.rates_frd else (np.nan,) * 3,
                               _reference_at(ref, ref_v, ref_ms[0], truth.time_boot_ms)))
            continue
        if mtype == "COMMAND_ACK" and msg.command == MAV_CMD_DO_SET_MODE and msg.result == mavlink.MAV_RESULT_ACCEPTED:
            if asked_offboard and origin is None and tel.has_state:
                s = tel.state(0.0)
                origin, t0 = s.position_m, tel.time_boot_ms / 1000.0
                seen_offboard = False
            elif not asked_offboard and origin is not None:
                break  # the offboard side switched out of OFFBOARD (Hold at the mission's end)
        if (mtype == "HEARTBEAT" and msg.get_srcSystem() == tel.system_id
                and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1):
            offboard = tel.custom_mode & 0x00FF0000 == OFFBOARD_CUSTOM_MODE and tel.autopilot == mavlink.MAV_AUTOPILOT_PX4
            if origin is None and offboard and tel.has_state:
                s = tel.state(0.0)
                origin, t0 = s.position_m, tel.time_boot_ms / 1000.0
                seen_offboard = True
            elif origin is not None and offboard:
                seen_offboard = True
            elif origin is not None and not offboard and seen_offboard:
                break  # offboard control ended (Hold, Land, a failsafe): the flight of interest is over
        if origin is None or not tel.has_state or mtype not in samples:
            continue
        rows, moving = samples[mtype]
        t = tel.time_boot_ms / 1000.0 - t0
        s = tel.state(t, origin)
        if ref_v != [0.0, 0.0, 0.0]:
            moving[0] = [t, t] if moving[0] is None else [moving[0][0], t]
        rows.append((t, s.position_m, s.velocity_m_s, s.euler_rad, s.body_rates_rad_s,
                     _reference_at(ref, ref_v, ref_ms[0], tel.time_boot_ms),
                     tel.motor_forces_N(params) or _NAN4))
    rows, (moving,) = samples["ODOMETRY"] if samples["ODOMETRY"][0] else samples["LOCAL_POSITION_NED"]
    if not rows:
        raise ValueError(f"{path}: no offboard flight in this tlog (no HEARTBEAT showing OFFBOARD with telemetry)")
    estimate = _flight_record(rows, params, [tuple(r[6]) for r in rows])
    estimate.meta.update({"source": str(path), "controller": "from tlog", "moving_reference_s": moving,
                          "internals": {k: {"t_s": t, "values": v} for k, (t, v) in internals.items()}})
    truth_record = None
    if len(truth_rows) >= 2:
        truth_record = _flight_record(truth_rows, params, [_NAN4] * len(truth_rows))
        truth_record.meta.update({"source": str(path), "controller": "from tlog (simulator truth)"})
    return FlightRecords(estimate, truth_record, tel.truth.source if truth_record is not None else None)


def _reference_at(ref: list, ref_v: list, ref_ms: int, now_ms: int) -> tuple:
    """The reference at ``now_ms``: the last record, carried on by its velocity where it moves."""
    if ref_v == [0.0, 0.0, 0.0]:
        return tuple(ref)
    ahead_s = (now_ms - ref_ms) / 1000.0
    return tuple(r + v * ahead_s for r, v in zip(ref, ref_v))


def _truth_at(before, after, t0_s: float) -> tuple:
    """The true position at ``t0_s`` (vehicle seconds), linear between the samples around it."""
    if before is None:
        return after.position_ned_m
    ta, tb = before.time_boot_ms / 1000.0, after.time_boot_ms / 1000.0
    k = 0.0 if tb <= ta else min(1.0, max(0.0, (t0_s - ta) / (tb - ta)))
    return tuple(a + k * (b - a) for a, b in zip(before.position_ned_m, after.position_ned_m))


def _flight_record(rows: list, params, forces: list) -> FlightRecord:
    cols = list(zip(*rows))
    k = len(rows)
    f = np.asarray(forces, dtype=float).reshape(k, 4)
    return FlightRecord(
        t_s=np.asarray(cols[0], dtype=float), position_m=np.asarray(cols[1], dtype=float),
        velocity_m_s=np.asarray(cols[2], dtype=float), euler_rad=np.asarray(cols[3], dtype=float),
        body_rates_rad_s=np.asarray(cols[4], dtype=float), reference_position_m=np.asarray(cols[5], dtype=float),
        motor_forces_N=f, motor_speeds_rad_s=rotor_speed_from_force(params, f, np), wind_force_N=np.zeros((k, 3)),
        meta={})
