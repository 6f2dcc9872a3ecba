"""Simulator speed: real-time factor of one vehicle, vehicle-seconds per second of a batch.

    python bench/bench_sim.py [--quick]

Prints one line per figure. Targets (issue #2, 2-core machine): one vehicle with the PID
in the loop at 1 kHz physics >= 100x real time; batch N = 10,000 >= 2,000 vehicle-s/s.
The machines are shared: each figure is the best of a few repeats, and the two ratios
are measured in the same run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mavquad.control.pid import PIDController
from mavquad.vehicle import THESIS_QUADROTOR
from studies.direct import Scenario, Waypoint, fly, fly_batch


def single(duration_s: float, control_period_steps: int, repeats: int) -> float:
    scenario = Scenario(waypoints=(Waypoint((1.0, 1.0, 1.0)),), duration_s=duration_s,
                        control_period_steps=control_period_steps)
    best = float("inf")
    for _ in range(repeats):
        controller = PIDController(THESIS_QUADROTOR)
        t0 = time.perf_counter()
        result = fly(controller, scenario)
        best = min(best, time.perf_counter() - t0)
        assert not result.diverged
    return duration_s / best


def batched(n: int, duration_s: float, repeats: int) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    waypoints = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 2.0, n)])
    scenario = Scenario(duration_s=duration_s)
    best = float("inf")
    for _ in range(repeats):
        controller = PIDController(THESIS_QUADROTOR)
        t0 = time.perf_counter()
        result = fly_batch(controller, waypoints, scenario)
        best = min(best, time.perf_counter() - t0)
    return n * duration_s / best, float(np.nanmax(result.final_error_m))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (a smoke check, noisier)")
    args = ap.parse_args()
    reps = 1 if args.quick else 3
    dur = 5.0 if args.quick else 20.0
    print(f"single vehicle, PID at 1 kHz, 1 kHz RK4 physics, {dur:.0f} s flight: "
          f"{single(dur, 1, reps):.1f}x real time")
    print(f"single vehicle, PID at 250 Hz (the offboard stream rate), 1 kHz physics: "
          f"{single(dur, 4, reps):.1f}x real time")
    for n, d in ((1_000, 2.0), (10_000, 2.0)):
        rate, err = batched(n, 0.5 if args.quick else d, reps)
        print(f"batch N = {n:>6,}, PID at 1 kHz, 1 kHz physics: {rate:,.0f} vehicle-s per wall s "
              f"(largest distance to waypoint after the run: {err:.2f} m)")


if __name__ == "__main__":
    main()
