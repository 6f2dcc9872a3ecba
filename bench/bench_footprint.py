"""Benchmark: what `mavquad fly` costs its computer: peak RSS and CPU per flight-second.

Two cases, as a companion computer sees them:

* the README's main job (`mavquad fly missions/thesis/hosmc_sitl_wind_case2.toml`): the built-in
  SITL in the same process, in lockstep (target: peak RSS < 150 MB);
* the bridge alone against an autopilot in another process (`--connect`): a realtime
  `mavquad sitl` on PX4 SITL's ports in a private network namespace (`unshare -n`, root), the
  HOSMC streaming 250 Hz setpoints (targets: peak RSS < 100 MB, CPU < 10 % of one core while
  streaming).

Each flight runs as its own process under wait4, so its RSS and CPU are its own. Printed per
case: wall time, CPU seconds (user + system) of the whole run, that per flight-second (the
mission's offboard time), the CPU while it streamed setpoints (summary.json
``link.bridge_cpu``: the process's own CPU from offboard start to the hold; in lockstep that
includes the SITL it steps), the peak RSS at the hold ("in flight": before the tlog's read-back
and the figures) and the process's whole peak RSS; with figures and with --no-figures.

    python bench/bench_footprint.py [--skip-connect]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MAIN_JOB = REPO / "missions" / "thesis" / "hosmc_sitl_wind_case2.toml"
CONNECT_MISSION = REPO / "missions" / "thesis" / "hosmc_sitl_waypoint.toml"


def _mavquad() -> list:
    exe = Path(sys.executable).with_name("mavquad")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "mavquad"]


def measure(argv: list, out: Path) -> dict:
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.monotonic() - t0
    err = proc.stderr.read().decode(errors="replace")
    s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    flight_s = (s.get("settle_window_s") or [None, None])[1]
    cpu = ru.ru_utime + ru.ru_stime
    streaming = (s.get("link") or {}).get("bridge_cpu") or {}
    return {"exit": os.waitstatus_to_exitcode(status), "outcome": s.get("outcome"), "wall_s": round(wall, 2),
            "streaming_percent_of_core": streaming.get("percent_of_core"),
            "in_flight_rss_mb": streaming.get("peak_rss_mb"),
            "cpu_s": round(cpu, 2), "flight_s": flight_s,
            "cpu_per_flight_s": round(cpu / flight_s, 3) if flight_s else None,
            "peak_rss_mb": round(ru.ru_maxrss / 1024, 1), "stderr_tail": err.strip().splitlines()[-1:]}


CONNECT_SCRIPT = r'''
ip link set lo up
"$MAVQUAD" sitl --no-gcs > "$OUT/sitl.log" 2>&1 &
sp=$!
sleep 5
"$PY" "$BENCH" --_measure-connect "$OUT" $EXTRA
rc=$?
kill $sp
exit $rc
'''


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--skip-connect", action="store_true", help="only the main job (no namespace needed)")
    p.add_argument("--_measure-connect", dest="measure_connect", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--no-figures", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.measure_connect is not None:  # inside the namespace, beside the realtime SITL
        out = args.measure_connect / ("connect_nofig" if args.no_figures else "connect")
        argv = _mavquad() + ["fly", str(CONNECT_MISSION), "--connect", "udpin:0.0.0.0:14540", "--out", str(out),
                             "--quiet"] + (["--no-figures"] if args.no_figures else [])
        print(json.dumps(measure(argv, out)))
        return 0
    rows = []
    with tempfile.TemporaryDirectory(prefix="footprint-") as tmp:
        tmp = Path(tmp)
        for figures in (True, False):
            out = tmp / f"main{'' if figures else '_nofig'}"
            argv = _mavquad() + ["fly", str(MAIN_JOB), "--out", str(out), "--quiet"] + ([] if figures else ["--no-figures"])
            rows.append(("main job (built-in SITL, lockstep)", figures, measure(argv, out)))
        if not args.skip_connect:
            for figures in (True, False):
                env = dict(os.environ, MAVQUAD=_mavquad()[0], PY=sys.executable, BENCH=str(Path(__file__).resolve()),
                           OUT=str(tmp), EXTRA="" if figures else "--no-figures")
                r = subprocess.run(["unshare", "-n", "bash", "-c", CONNECT_SCRIPT], env=env, capture_output=True,
                                   text=True, timeout=300)
                line = [x for x in r.stdout.splitlines() if x.startswith("{")]
                if not line:
                    print(f"bench_footprint: the --connect case failed: {r.stderr.strip()[-300:]}", file=sys.stderr)
                    return 1
                rows.append(("--connect (realtime mavquad sitl)", figures, json.loads(line[-1])))
    print(f"{'case':<38} {'figures':<8} {'outcome':<10} {'wall [s]':>8} {'CPU [s]':>8} "
          f"{'CPU/flight-s':>12} {'streaming':>10} {'in flight [MB]':>14} {'peak RSS [MB]':>13}")
    for case, figures, m in rows:
        per = "-" if m["cpu_per_flight_s"] is None else f"{100 * m['cpu_per_flight_s']:.1f} %"
        st = "-" if m["streaming_percent_of_core"] is None else f"{m['streaming_percent_of_core']:.1f} %"
        fl = "-" if m.get("in_flight_rss_mb") is None else f"{m['in_flight_rss_mb']:.1f}"
        print(f"{case:<38} {'yes' if figures else 'no':<8} {str(m['outcome']):<10} {m['wall_s']:>8.1f} "
              f"{m['cpu_s']:>8.2f} {per:>12} {st:>10} {fl:>14} {m['peak_rss_mb']:>13.1f}")
    print(f"load average {os.getloadavg()[0]:.1f}; targets: main job < 150 MB; --connect < 100 MB and < 10 % of a core")
    return 0


if __name__ == "__main__":
    sys.exit(main())
