"""Benchmark: lockstep `mavquad fly` of a 60 s thesis mission, simulated seconds per wall second.

Flies missions/thesis/pid_wind_case2.toml (takeoff, 60 s of PID offboard flight in Case II
wind, land) exactly as `mavquad fly` does — embedded SITL, loopback MAVLink link, lockstep,
tlog written — and times the flight itself (not the imports, not the figures). The issue's
target is 20x real time. Then the same flight with MAVLink message objects instead of bytes
(``mavquad sim --interface``), to say what the wire costs, and the whole command's wall time.

    python bench/bench_fly.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MISSION = REPO / "missions/thesis/pid_wind_case2.toml"


def fly_once(out: Path, messages: bool = False) -> tuple:
    from mavquad.mission import load_mission
    from mavquad.offboard import Offboard
    from mavquad.runner import fly_mission
    from mavquad.tlog import TlogWriter
    from sitl.embedded import embedded_sitl

    mission = load_mission(MISSION)
    server = embedded_sitl(mission)  # exactly what `mavquad fly` flies
    params = server.vehicle.vehicle
    with TlogWriter(out / "flight.tlog") as tlog:
        # messages=True: `mavquad sim --interface`, the same run with message objects, no bytes, no tlog
        ob = Offboard(transport=server.open_loopback(messages=messages), lockstep=True,
                      tlog=None if messages else tlog, vehicle=params,
                      rate_hz=mission.controller.rate_hz, trim_streams=True)
        wall0 = time.perf_counter()
        with ob:
            fly_mission(mission, ob, tlog)
        wall = time.perf_counter() - wall0
    return server.vehicle.t_s, wall


def codec_floor_s_per_step(steps: int = 5000) -> float:
    """Wall time per control step of the MAVLink codec alone: what every lockstep step must
    pack and decode through pymavlink whatever else is done — one SET_ATTITUDE_TARGET and one
    ODOMETRY each way, and HIGHRES_IMU at 50 Hz (one step in five at 250 Hz)."""
    from pymavlink.dialects.v20 import common as mavlink

    from mavquad.link.setpoints import ATTITUDE_MASK

    client, vehicle = mavlink.MAVLink(None, 245, 191), mavlink.MAVLink(None, 1, 1)
    nan21 = [math.nan] * 21
    t0 = time.perf_counter()
    for k in range(steps):
        sat = client.set_attitude_target_encode(k, 1, 1, ATTITUDE_MASK, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5)
        vehicle.decode(bytearray(sat.pack(client)))
        odo = vehicle.odometry_encode(k * 4000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 0.1, 0.2,
                                      -2.5, [1.0, 0.0, 0.0, 0.0], 0.01, 0.02, 0.03, 0.001, 0.002, 0.003, nan21,
                                      nan21, 0, 0, 0)
        client.decode(bytearray(odo.pack(vehicle)))
        if k % 5 == 0:
            imu = vehicle.highres_imu_encode(k * 4000, *([0.1] * 13), 0)
            client.decode(bytearray(imu.pack(vehicle)))
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    ratios = []
    with tempfile.TemporaryDirectory() as d:
        for _ in range(args.repeat):
            sim_s, wall = fly_once(Path(d))
            ratios.append(sim_s / wall)
        ratios.sort()
        print(f"lockstep mavquad fly of {MISSION.name}: {sim_s:.1f} s simulated (takeoff + 60 s offboard + land) "
              f"in {wall:.2f} s; median {ratios[len(ratios) // 2]:.1f}x real time [{ratios[0]:.1f}..{ratios[-1]:.1f}] "
              f"(target >= 20x)")
        wire = []
        for _ in range(args.repeat):
            sim_s, wall = fly_once(Path(d), messages=True)
            wire.append(sim_s / wall)
        wire.sort()
        median = wire[len(wire) // 2]
        print(f"the same flight without the wire (mavquad sim --interface attitude: message objects, no tlog): "
              f"median {median:.1f}x real time; MAVLink bytes + tlog cost "
              f"{100 * (1 - ratios[len(ratios) // 2] / median):.0f}% of the lockstep rate")
        floor = codec_floor_s_per_step()
        step_s = 1.0 / 250.0
        print(f"the MAVLink codec alone (pymavlink pack + decode of what one 250 Hz step must carry): "
              f"{floor * 1e6:.0f} us per step, a ceiling of {step_s / floor:.0f}x real time; the flight above "
              f"spends {step_s / ratios[len(ratios) // 2] * 1e6:.0f} us per step")
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "mavquad", "fly", str(MISSION), "--out", d, "--json"], check=True,
                       capture_output=True, cwd=REPO)
        print(f"whole command (imports, flight, tlog, summary, figures): {time.perf_counter() - t0:.1f} s wall")


if __name__ == "__main__":
    main()
