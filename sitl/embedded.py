"""The built-in SITL as ``mavquad fly`` starts it: one mission, lockstep, in this process.

``embedded_sitl(mission)`` builds the vehicle and server for a mission; ``fly_embedded``
flies the mission through the offboard API over the loopback link — MAVLink bytes (what
``mavquad fly`` does, with a tlog) or, with ``messages=True``, the same messages handed over
as objects (``mavquad sim --interface``) — and returns the record and the server.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

from sitl.mavlink.main import SitlConfig, SitlServer
from sitl.vehicle import ESTIMATOR_DRIFTS, SITL_QUADROTOR, SensorNoise, SitlVehicle
from sitl.world.wind import make_wind


#: Outside OFFBOARD (take-off, hold, landing) the client only watches the autopilot fly: one
#: lockstep step per 20 ms (ODOMETRY at 50 Hz, above PX4's 30 Hz onboard stream) instead of one
#: per control period. The physics (1 kHz) and the autopilot (250 Hz) run as always.
IDLE_STEP_S = 0.02


def embedded_sitl(mission) -> SitlServer:
    """The built-in SITL for ``mission`` in lockstep, one control period per setpoint in OFFBOARD
    (``IDLE_STEP_S`` per setpoint while the autopilot flies by itself): the mission's vehicle
    (with the SITL's motor lag if it gives none), sensor noise and seed, and its wind from the
    moment offboard control begins (the scenario's t = 0, as in a direct run). Readiness and the
    local frame are SitlConfig's defaults, as on a real PX4: arming is refused for the first 5 s of
    vehicle time, and home lies 1.3 m below the local origin (the bridge must measure heights
    from home)."""
    params = mission.vehicle_params()
    if params.motor_time_constant_s == 0:  # the SITL's motors are physical: default lag
        params = dataclasses.replace(params, motor_time_constant_s=SITL_QUADROTOR.motor_time_constant_s)
    n = mission.sitl.noise
    noise = SensorNoise(n.position_m, n.velocity_m_s, math.radians(n.attitude_deg), math.radians(n.gyro_deg_s),
                        n.accel_m_s2, mission.sitl.seed)
    wind_name, wind_kw = mission.wind_model()
    wind = make_wind(wind_name, params, **wind_kw)
    step_s = 1.0 / mission.controller.rate_hz
    drift = dataclasses.replace(ESTIMATOR_DRIFTS[mission.sitl.estimator_drift], seed=mission.sitl.seed)
    return SitlServer(SitlVehicle(params, wind=wind, noise=noise, wind_from_offboard=True, estimator_drift=drift),
                      SitlConfig(links=[], clock="lockstep", lockstep_step_s=step_s,
                                 lockstep_idle_step_s=max(step_s, IDLE_STEP_S)))



def fly_embedded(mission, tlog=None, messages: bool = False, servo_output_hz: Optional[float] = None,
                 safety=None, progress=None):
    """Fly ``mission`` on a fresh embedded SITL; returns ``(record, server)``. Raises LinkError /
    SafetyAbort as ``mavquad fly`` reports them."""
    from mavquad.offboard import Offboard, Safety
    from mavquad.runner import fly_mission

    server = embedded_sitl(mission)
    ob = Offboard(transport=server.open_loopback(messages=messages), lockstep=True, tlog=tlog,
                  vehicle=server.vehicle.vehicle, rate_hz=mission.controller.rate_hz,
                  safety=safety if safety is not None else Safety(), trim_streams=True,
                  servo_output_hz=servo_output_hz)
    with ob:
        record = fly_mission(mission, ob, tlog, progress=progress)
    return record, server
