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
50 Hz it is logged at), and any other NAMED_VALUE_FLOAT (controller internals) goes to
``meta["internals"]`` as ``{name: {"t_s": [...], "values": [...]}}``; ``meta["moving_reference_s"]``
is the [first, last] sample time the reference moved (None for waypoints alone). Motor forces are the last SERVO_OUTPUT_RAW's outputs 1-4 through PX4's PWM range
(``mavquad.vehicle.motor_force_from_pwm`` with ``params``, the thesis vehicle unless given);
NaN where the log has none.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavquad.link import px4
from mavquad.link.telemetry import VehicleTelemetry
from mavquad.record import FlightRecord
from mavquad.tlog import read_tlog, tlog_summary
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams, rotor_speed_from_force

OFFBOARD_MAIN_MODE = px4.MODES[px4.OFFBOARD_MODE][0]
OFFBOARD_CUSTOM_MODE = OFFBOARD_MAIN_MODE << 16
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
_NAN4 = (float("nan"),) * 4


def record_from_tlog(path, vehicle_system: int | None = None, params: QuadrotorParams = THESIS_QUADROTOR) -> FlightRecord:
    tel = VehicleTelemetry(system_id=vehicle_system)
    ref = [np.nan, np.nan, np.nan]
    ref_v = [0.0, 0.0, 0.0]  # the reference's velocity where logged (a trajectory), else 0
    ref_ms = [0]  # time_boot_ms of the last reference record
    moving = None  # [first, last] sample time with a moving reference (a trajectory)
    rows = []
    internals: dict = {}  # name -> (t_s list, value list), NAMED_VALUE_FLOAT other than ref_*
    origin = t0 = None
    asked_offboard = seen_offboard = False
    sample_on = "ODOMETRY" if tlog_summary(Path(path))["counts"].get("ODOMETRY") else "LOCAL_POSITION_NED"
    for _, msg in read_tlog(Path(path)):
        mtype = msg.get_type()
        if mtype == "NAMED_VALUE_FLOAT":
            if msg.name in ("ref_x", "ref_y", "ref_z"):
                ref["xyz".index(msg.name[-1])] = msg.value
                ref_ms[0] = msg.time_boot_ms
                if msg.name == "ref_x":
                    ref_v[:] = [0.0, 0.0, 0.0]  # a step unless its velocity follows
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
        if mtype == "COMMAND_ACK" and msg.command == MAV_CMD_DO_SET_MODE and msg.result == mavlink.MAV_RESULT_ACCEPTED:
            if asked_offboard and origin is None and tel.has_state:
                s = tel.state(0.0)
                origin, t0 = s.position_m, tel.time_boot_ms / 1000.0
                seen_offboard = False
            elif not asked_offboard and origin is not None:
                break  # the offboard side switched out of OFFBOARD (Hold at the mission's end)
        if (mtype == "HEARTBEAT" and msg.get_srcSystem() == tel.system_id
                and msg.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1):
            offboard = tel.custom_mode & 0x00FF0000 == OFFBOARD_CUSTOM_MODE
            if origin is None and offboard and tel.has_state:
                s = tel.state(0.0)
                origin, t0 = s.position_m, tel.time_boot_ms / 1000.0
                seen_offboard = True
            elif origin is not None and offboard:
                seen_offboard = True
            elif origin is not None and not offboard and seen_offboard:
                break  # offboard control ended (Hold, Land, a failsafe): the flight of interest is over
        if origin is None or not tel.has_state or mtype != sample_on:
            continue
        t = tel.time_boot_ms / 1000.0 - t0
        s = tel.state(t, origin)
        ahead_s = tel.time_boot_ms / 1000.0 - ref_ms[0] / 1000.0
        r_now = tuple(ref) if ref_v == [0.0, 0.0, 0.0] else tuple(r + v * ahead_s for r, v in zip(ref, ref_v))
        if ref_v != [0.0, 0.0, 0.0]:
            moving = [t, t] if moving is None else [moving[0], t]
        rows.append((t, s.position_m, s.velocity_m_s, s.euler_rad, s.body_rates_rad_s, r_now,
                     tel.motor_forces_N(params) or _NAN4))
    if not rows:
        raise ValueError(f"{path}: no offboard flight in this tlog (no HEARTBEAT showing OFFBOARD with telemetry)")
    cols = list(zip(*rows))
    k = len(rows)
    return FlightRecord(
        t_s=np.asarray(cols[0]), position_m=np.asarray(cols[1]), velocity_m_s=np.asarray(cols[2]),
        euler_rad=np.asarray(cols[3]), body_rates_rad_s=np.asarray(cols[4]),
        reference_position_m=np.asarray(cols[5]), motor_forces_N=np.asarray(cols[6], dtype=float),
        motor_speeds_rad_s=rotor_speed_from_force(params, np.asarray(cols[6], dtype=float), np),
        wind_force_N=np.zeros((k, 3)),
        meta={"source": str(path), "controller": "from tlog", "moving_reference_s": moving,
              "internals": {k: {"t_s": t, "values": v} for k, (t, v) in internals.items()}})
