"""The basin study's throughput on 1 and 2 local workers (issue #16 part 4), in one run.

Target: ``mavquad study basin`` of 10^4 Design III coefficient sets, 60 s flights (both modes,
fixed and adaptive: 2 x 10^4 flights; the sampled integration), under 60 s on this machine.
Prints, per worker count: wall time (the cluster's start included), samples/s and simulated
vehicle-seconds/s, in all and per worker, the speed-up of 2 workers over 1, the peak resident
memory of this process and of its workers, and the result's size per sample (what a
10^6-sample study costs the client).

1 worker runs in this process (no Dask); 2 is a ``distributed.LocalCluster``
(studies/cluster.py). Both runs must give the same result (checked, ``runtime_s`` aside).

    nice -n 10 python bench/bench_studies.py                  # the target: 10^4 sets
    nice -n 10 python bench/bench_studies.py --samples 1000   # a tenth, on a slow path
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from studies.basin import BATCH_SIZE, basin_study  # noqa: E402


class PeakRSS:
    """Peak resident memory of this process and, separately, of the sum of its descendants
    (the LocalCluster's nannies and workers), sampled every 0.2 s with psutil."""

    def __init__(self) -> None:
        import psutil

        self._me = psutil.Process()
        self.own_b = 0
        self.children_b = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import psutil

        while not self._stop.is_set():
            self.own_b = max(self.own_b, self._me.memory_info().rss)
            total = 0
            for c in self._me.children(recursive=True):
                try:
                    total += c.memory_info().rss
                except psutil.Error:
                    pass
            self.children_b = max(self.children_b, total)
            self._stop.wait(0.2)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def one_run(workers: int, args) -> dict:
    where = {"workers": workers} if workers > 1 else {}
    with PeakRSS() as rss:
        t0 = time.perf_counter()
        result = basin_study(3, args.samples, seed=args.seed, duration_s=args.duration, integration="sampled",
                             settle_window_s=min(10.0, args.duration), distribution="thesis",
                             batch_size=args.batch_size, **where)
        wall = time.perf_counter() - t0
    return {"result": result, "wall_s": wall, "rss_own_b": rss.own_b, "rss_children_b": rss.children_b}


def task_bytes_per_sample(n: int = 200) -> float:
    """What the workers send back per sample (both modes), measured on a short batch: the size
    does not depend on the flight time."""
    from studies.basin import DESIGNS, _draw_thesis, fly_task
    from studies.direct import Scenario, Waypoint

    Cx, Cy, gamma = _draw_thesis(n, 0, 3)
    sc = Scenario(waypoints=(Waypoint((1.0, 1.0, 1.0)),), duration_s=0.05)
    size = sum(len(pickle.dumps(fly_task((3, DESIGNS[3]["gains"](), Cx, Cy, sc, (1.0, 1.0, 1.0), 0.01, 0.02,
                                          adaptive, gamma)), protocol=5)) for adaptive in (False, True))
    return size / n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--duration", type=float, default=60.0, help="flight time [s] (default 60, the thesis's)")
    ap.add_argument("--batch-size", type=int, default=BATCH_SIZE, help=f"samples per task (default {BATCH_SIZE})")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.samples < 1 or args.batch_size < 1 or not args.duration > 0:
        ap.error("--samples and --batch-size must be >= 1, --duration > 0")
    flights = 2 * args.samples  # fixed and adaptive
    print(f"basin study, Design III, {args.samples} sets x 2 modes, {args.duration:g} s flights, sampled, "
          f"batch {args.batch_size}; load {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
    runs = {}
    for workers in (1, 2):
        r = runs[workers] = one_run(workers, args)
        rt = r["result"]["runtime_s"]
        sps = args.samples / r["wall_s"]
        vps = flights * args.duration / r["wall_s"]
        print(f"  {workers} worker{'s' if workers > 1 else ' (in process)'}: wall {r['wall_s']:.1f} s, "
              f"{rt['tasks']} tasks, flight time summed over tasks {rt['total']:.1f} s; "
              f"{sps:.1f} samples/s ({sps / workers:.1f} per worker), {vps:,.0f} vehicle-s/s "
              f"({vps / workers:,.0f} per worker); peak RSS {r['rss_own_b'] / 2**20:.0f} MiB here, "
              f"{r['rss_children_b'] / 2**20:.0f} MiB in workers; load {os.getloadavg()[0]:.2f}")
    a, b = (dict(runs[w]["result"]) for w in (1, 2))
    a.pop("runtime_s"), b.pop("runtime_s")
    same = json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    speedup = runs[1]["wall_s"] / runs[2]["wall_s"]
    per_sample_json = len(json.dumps(runs[1]["result"])) / args.samples
    print(f"  speed-up 2 workers / 1: {speedup:.2f}x; results identical: {same}")
    print(f"  result: {task_bytes_per_sample():.0f} bytes per sample from the tasks (pickled, both modes), "
          f"{per_sample_json:.0f} bytes of JSON per sample "
          f"({per_sample_json * 1e6 / 2**30:.2f} GiB for 10^6 samples); target 10^4 sets under 60 s: "
          f"{'met' if args.samples >= 10_000 and runs[2]['wall_s'] < 60 else 'not met' if args.samples >= 10_000 else 'n/a (fewer sets)'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
