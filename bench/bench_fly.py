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
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "mavquad", "fly", str(MISSION), "--out", d, "--json"], check=True,
                       capture_output=True, cwd=REPO)
        print(f"whole command (imports, flight, tlog, summary, figures): {time.perf_counter() - t0:.1f} s wall")


if __name__ == "__main__":
    main()
