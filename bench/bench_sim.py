"""Simulator speed: real-time factor of one vehicle, vehicle-seconds per second of a batch.

    python bench/bench_sim.py [--quick] [--controllers pid,smc,...] [--threads N]

Prints one line per figure, each compiled figure (studies/compiled.py) with its ratio to the
plain-Python reference loop (studies/direct.py, ``path="reference"``) measured in the same run.
Targets (issue #16, 2-core machine): one vehicle, any thesis controller at 1 kHz, >= 300x real
time; batch N = 10,000 at 1 kHz RK4 >= 5,000 vehicle-s/s with the PID and >= 3,000 with the
HOSMC; peak RSS of a compiled batch of N = 10,000 under 500 MB (measured in a fresh child
process). Earlier targets (issue #2) for the reference loops: >= 100x real time single,
>= 2,000 vehicle-s/s for a batch.
The machines are shared: each figure is the best of a few repeats. The first call of each
kernel in the run (numba compile, or a load from its on-disk cache) is timed separately, in
wall and CPU seconds (``NUMBA_CACHE_DIR=$(mktemp -d)`` for a cold compile).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mavquad.control.adaptive_pd import AdaptivePDController  # noqa: E402
from mavquad.control.autotune_pd import AutotunePDController  # noqa: E402
from mavquad.control.hosmc import HOSMCController  # noqa: E402
from mavquad.control.pid import PIDController  # noqa: E402
from mavquad.control.smc import SMCController  # noqa: E402
from mavquad.vehicle import THESIS_QUADROTOR  # noqa: E402
from studies import compiled  # noqa: E402
from studies.direct import Scenario, Waypoint, fly, fly_batch  # noqa: E402

CONTROLLERS = {"pid": PIDController, "smc": SMCController, "hosmc": HOSMCController,
               "adaptive_pd": AdaptivePDController, "autotune_pd": AutotunePDController}


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


#: The thesis waypoint of each design (spec §9: D1-0, D2-I, D3-1).
WAYPOINTS = {"adaptive_pd": (0.5, 0.5, 0.5)}
#: Design II's D2-I, sampled at 1 kHz, tilts past 90° at t = 8.4 s (the same on both paths):
#: its single-vehicle figure is of an 8 s flight.
MAX_FLIGHT_S = {"adaptive_pd": 8.0}


def single(name: str, duration_s: float, control_period_steps: int, repeats: int, path: str,
           integration: str = "sampled") -> float:
    """Real-time factor of one vehicle flying to its thesis waypoint ((1, 1, 1); Design II (0.5, 0.5, 0.5))."""
    scenario = Scenario(waypoints=(Waypoint(WAYPOINTS.get(name, (1.0, 1.0, 1.0))),), duration_s=duration_s,
                        control_period_steps=control_period_steps, integration=integration)

    def run():
        result = fly(CONTROLLERS[name](THESIS_QUADROTOR), scenario, path=path)
        assert not result.diverged
    return duration_s / _best(run, repeats)


def _waypoints(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(0.5, 2.0, n)])


def batched(name: str, n: int, duration_s: float, repeats: int, path: str, threads=None) -> tuple:
    """(vehicle-s per wall s, largest final distance to the waypoint) of a batch of N."""
    wp = _waypoints(n)
    scenario = Scenario(duration_s=duration_s)
    out = {}

    def run():
        c = CONTROLLERS[name](THESIS_QUADROTOR)
        if path == "compiled" and threads is not None:
            out["r"] = compiled.fly_batch(c, wp, scenario, threads=threads)
        else:
            out["r"] = fly_batch(c, wp, scenario, path=path)
    return n * duration_s / _best(run, repeats), float(np.nanmax(out["r"].final_error_m))


def first_calls(names) -> dict:
    """(wall, CPU) time of the first call of each kernel in this process (compile or cache
    load) [s]: ((single wall, single CPU), (batch wall, batch CPU)). The compile runs in this
    thread, so the process's CPU time is its cost whatever else the machine runs; the first
    single kernel also compiles what all kernels share (the physics step, the state views)."""
    out = {}
    for name in names:
        t0, c0 = time.perf_counter(), time.process_time()
        fly(CONTROLLERS[name](THESIS_QUADROTOR), Scenario(duration_s=0.01))
        t1, c1 = time.perf_counter(), time.process_time()
        fly_batch(CONTROLLERS[name](THESIS_QUADROTOR), _waypoints(2), Scenario(duration_s=0.01))
        out[name] = ((t1 - t0, c1 - c0), (time.perf_counter() - t1, time.process_time() - c1))
    return out


def rss_child(name: str, n: int, duration_s: float) -> None:
    batched(name, n, duration_s, 1, "compiled")
    print(json.dumps({"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (a smoke check, noisier)")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated (default: all five)")
    ap.add_argument("--threads", type=int, default=None, help="threads of the compiled batch (default: one per CPU)")
    ap.add_argument("--rss-child", nargs=3, metavar=("NAME", "N", "DURATION"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.rss_child:
        rss_child(args.rss_child[0], int(args.rss_child[1]), float(args.rss_child[2]))
        return
    names = [c for c in args.controllers.split(",") if c]
    reps = 1 if args.quick else 3
    dur = 5.0 if args.quick else 20.0

    for name, (one, many) in first_calls(names).items():
        print(f"first call of the {name} kernels (compile, or load from numba's disk cache): "
              f"single {one[0]:.1f} s ({one[1]:.1f} s CPU), batch {many[0]:.1f} s ({many[1]:.1f} s CPU)")
    for name in names:
        d = min(dur, MAX_FLIGHT_S.get(name, dur))
        ref = single(name, d / 4, 1, 1 if args.quick else 2, "reference")
        fast = single(name, d, 1, reps, "compiled")
        print(f"single vehicle, {name} at 1 kHz, 1 kHz RK4 physics, {d:.0f} s flight: "
              f"{fast:,.0f}x real time compiled, {ref:.1f}x reference ({fast / ref:.0f}x)")
    for name in names:  # the thesis's simulation: the controller at every RK4 stage (spec §2.9)
        d = min(dur, 5.0)  # (D2-I continuous loses control at 5.7 s)
        ref = single(name, d / 20, 1, 1, "reference", "continuous")
        fast = single(name, d, 1, reps, "compiled", "continuous")
        print(f"single vehicle, {name} continuous (at every RK4 stage, 1 ms), {d:.0f} s flight: "
              f"{fast:,.0f}x real time compiled, {ref:.1f}x reference ({fast / ref:.0f}x)")
    ref = single("pid", dur / 4, 4, 1 if args.quick else 2, "reference")
    fast = single("pid", dur, 4, reps, "compiled")
    print(f"single vehicle, pid at 250 Hz (the offboard stream rate), 1 kHz physics: "
          f"{fast:,.0f}x real time compiled, {ref:.1f}x reference ({fast / ref:.0f}x)")
    n = 10_000
    d_fast = 0.5 if args.quick else 2.0
    d_ref = 0.2 if args.quick else 0.5
    for name in [c for c in ("pid", "hosmc") if c in names] + [c for c in names if c not in ("pid", "hosmc")]:
        rate, err = batched(name, n, d_fast, reps, "compiled", args.threads)
        ref_rate, ref_err = batched(name, n, d_ref, 1, "reference")
        print(f"batch N = {n:,}, {name} at 1 kHz, 1 kHz RK4: {rate:,.0f} vehicle-s per wall s compiled, "
              f"{ref_rate:,.0f} reference ({rate / ref_rate:.1f}x) (largest distance to the waypoint after "
              f"{d_fast:g} s: {err:.2f} m)")
    for name in [c for c in ("pid", "hosmc") if c in names]:
        child = subprocess.run([sys.executable, __file__, "--rss-child", name, str(n), str(d_fast)],
                               capture_output=True, text=True, check=True)
        mb = json.loads(child.stdout.strip().splitlines()[-1])["peak_rss_mb"]
        print(f"peak RSS of a process flying a compiled batch of N = {n:,} ({name}, {d_fast:g} s): {mb:.0f} MB")


if __name__ == "__main__":
    main()
