"""The mission runner: a validated mission flown through the offboard API, with its record.

``fly_mission(mission, offboard)`` takes off (or starts on the ground), starts offboard with
the mission's controller and interface, flies the waypoints — switching by ``start_s`` where
the mission gives one, else after reaching a waypoint within its acceptance radius and
holding ``hold_s`` — until ``duration_s`` after offboard began, then Holds and lands. It
returns a ``FlightRecord`` of what the controller saw (thesis frame, relative to the offboard
origin) and logs the reference into the tlog as NAMED_VALUE_FLOAT (on change and once a second;
a moving one, a mission's ``[trajectory]`` flown from its ``start_s`` on, at 50 Hz with its
velocity ref_vx/vy/vz), so the tlog alone says what was flown; a controller with ``internals()`` has them logged the
same way at 10 Hz (and in ``record.meta["internals"]``). Motor forces are the last SERVO_OUTPUT_RAW's commands
(PX4 streams it at 10 Hz on the onboard link; NaN until the first), speeds follow from them.
"""

from __future__ import annotations

import itertools
import logging
import math

import numpy as np

from mavquad.control.types import Reference
from mavquad.mission import Mission
from mavquad.offboard import Offboard
from mavquad.record import FlightRecord
from mavquad.vehicle import rotor_speed_from_force

log = logging.getLogger("mavquad.runner")

# The reference is logged on every change, which is what a reader needs (it holds the last value);
# the periodic repeat only lets a log cut anywhere say what is flown. Once a second keeps that at
# a tenth of the packing that 10 Hz cost (three NAMED_VALUE_FLOAT each time).
REFERENCE_LOG_PERIOD_S = 1.0
#: A moving reference (a trajectory) is logged at 50 Hz, not at every step (250 Hz would be five
#: times the records for nothing): position and velocity (ref_vx/vy/vz), from which
#: mavquad/flightlog.py rebuilds the reference between records to within a |a| dt^2 / 2 (0.3 mm
#: at 1.5 m/s^2).
MOVING_REFERENCE_LOG_PERIOD_S = 0.02
INTERNALS_LOG_PERIOD_S = 0.1
_NAN4 = (math.nan,) * 4
_ZERO3 = (0.0, 0.0, 0.0)


def fly_mission(mission: Mission, ob: Offboard, tlog=None, progress=None, progress_period_s: float = 1.0,
                set_sim_wind: bool = False) -> FlightRecord:
    """Fly ``mission``; ``progress(t, state, reference)`` is called every ``progress_period_s``
    of mission time (the CLI's progress line). ``set_sim_wind``: the mission's ``[wind]`` is
    set on the autopilot's own simulator (ArduPilot SITL's SIM_WIND_*, ``mavquad.link.sim_wind``)
    before arming and restored after the flight, whatever its outcome (the built-in SITL flies
    it in its physics instead)."""
    mission.check_autopilot()
    params = mission.vehicle_params()
    controller = mission.build_controller(params, thrust_max_N=params.thrust_max_N)
    rows: list = []
    next_progress = [0.0]
    last_ref = [None, -1.0, False, False]  # position, time, moving, velocity logged last time
    internals_of = getattr(controller, "internals", None)
    internals: dict = {"t_s": []}
    next_internals = [0.0]

    telemetry = ob.link.telemetry

    def on_step(t, state, reference, target):
        if progress is not None and t >= next_progress[0]:
            next_progress[0] = t + progress_period_s
            progress(t, state, reference)
        rows.append((t, state.position_m, state.velocity_m_s, state.euler_rad, state.body_rates_rad_s,
                     reference.position_m, telemetry.motor_forces_N(params) or _NAN4))
        moving = reference.velocity_m_s != _ZERO3 or reference.acceleration_m_s2 != _ZERO3
        if tlog is not None and (t >= last_ref[1] + (MOVING_REFERENCE_LOG_PERIOD_S - 1e-9 if moving
                                                      else REFERENCE_LOG_PERIOD_S)
                                 or (not moving and reference.position_m != last_ref[0]) or moving != last_ref[2]):
            # a step on every change, a moving reference at 50 Hz with its velocity, and once a
            # second so a log cut anywhere still says what is flown
            last_ref[:3] = [reference.position_m, t, moving]
            ms = int(telemetry.time_boot_ms)
            pos = reference.position_m
            if moving:  # sampled at the step's state time t, stamped now (lockstep: a step later)
                age_s = ob.now_s() - t
                pos = tuple(p + v * age_s for p, v in zip(pos, reference.velocity_m_s))
            values = list(zip(("ref_x", "ref_y", "ref_z"), pos))
            if moving or last_ref[3]:
                last_ref[3] = moving
                values += zip(("ref_vx", "ref_vy", "ref_vz"), reference.velocity_m_s)
            tlog.log_named_values(values, ms)  # one write for the lot
        if internals_of is not None and t >= next_internals[0]:
            # the controller's own states (sliding surfaces, adaptive coefficients, integrators)
            # at 10 Hz: in the record's meta, and in the tlog as NAMED_VALUE_FLOAT
            next_internals[0] = t + INTERNALS_LOG_PERIOD_S
            values = internals_of()
            internals["t_s"].append(t)
            ms = int(telemetry.time_boot_ms)
            logged = []
            for name, v in values.items():
                v = float(v)
                internals.setdefault(name, []).append(v)
                logged.append((name, v))
            if tlog is not None:
                tlog.log_named_values(logged, ms)  # one write for the lot (22 values for HOSMC)

    def record():
        r = _record(rows, mission, params)
        if internals_of is not None:
            r.meta["internals"] = internals
        return r

    ob.on_step = on_step
    sim_wind = None
    try:
        if set_sim_wind and mission.wind is not None:
            from mavquad.link.sim_wind import SimWind

            sim_wind = SimWind(ob.link, ob.flavour, mission.wind, ob.allow_param_change)
            sim_wind.apply()  # before arming: a refusal leaves the vehicle untouched
        _fly(mission, ob, controller)
    except BaseException as e:
        # what flew until then, for the caller's summary (a takeover or an abort keeps its record)
        e.record = record() if rows else None
        raise
    finally:
        if sim_wind is not None:
            sim_wind.restore()
    return record()


def _fly(mission: Mission, ob: Offboard, controller) -> None:
    ob.require_telemetry(controller)  # before arming: a vehicle that cannot feed the controller is not flown
    ob.arm()
    if mission.start.mode == "takeoff":
        ob.takeoff(mission.start.altitude_m if mission.start.altitude_m is not None else 2.5)
    ob.start(controller, mission.controller.interface)
    end = mission.duration_s
    traj = mission.trajectory.scheduled() if mission.trajectory is not None else None
    if traj is not None:
        end = traj.start_s  # the waypoints until the trajectory takes over
    wps = mission.waypoints
    for i, wp in enumerate(wps):
        ref = Reference(tuple(wp.position_m), yaw_rad=wp.yaw_rad)
        remaining = end - ob.now_s()
        if remaining <= 0:
            break
        nxt = wps[i + 1] if i + 1 < len(wps) else None
        if nxt is None:
            ob.run(ref, remaining)
        elif nxt.start_s is not None:
            ob.run(ref, min(remaining, nxt.start_s - ob.now_s()))
        else:
            state = ob.run(ref, remaining, until=lambda s: math.dist(s.position_m, ref.position_m)
                           <= wp.acceptance_radius_m)
            if math.dist(state.position_m, ref.position_m) <= wp.acceptance_radius_m and wp.hold_s:
                ob.run(ref, min(wp.hold_s, max(0.0, end - ob.now_s())))
    if traj is not None:
        remaining = end - ob.now_s()
        if remaining > 0:  # the last waypoint held until the trajectory begins
            last = wps[-1]
            ob.run(Reference(tuple(last.position_m), yaw_rad=last.yaw_rad), remaining)
        # the trajectory's sample at each step's own time, then its end point held to the end
        ob.run(traj.reference, max(0.0, mission.duration_s - ob.now_s()))
    ob.hold()
    ob.land()


def _record(rows: list, mission: Mission, params) -> FlightRecord:
    k = len(rows)
    if k == 0:
        raise RuntimeError("the mission flew no control step")
    cols = list(zip(*rows))

    def series(col, width):  # rows of fixed-width tuples -> (k, width), flattened in C
        return np.fromiter(itertools.chain.from_iterable(col), float, k * width).reshape(k, width)

    forces = series(cols[6], 4)
    return FlightRecord(
        t_s=np.fromiter(cols[0], float, k), position_m=series(cols[1], 3),
        velocity_m_s=series(cols[2], 3), euler_rad=series(cols[3], 3),
        body_rates_rad_s=series(cols[4], 3), reference_position_m=series(cols[5], 3),
        motor_forces_N=forces, motor_speeds_rad_s=rotor_speed_from_force(params, forces, np),
        wind_force_N=np.zeros((k, 3)),
        meta={"mission": mission.name, "controller": mission.controller.name,
              "interface": mission.controller.interface, "rate_hz": mission.controller.rate_hz,
              "source": "mavlink"})
