"""Benchmark: every controller beside the autopilot's own, on the truth, one boot per autopilot.

Flies the same waypoint mission (missions/<px4|ardupilot>/<controller>_waypoint.toml, 14 s:
the targets are judged over its last 4 s) on ONE boot of each real autopilot, one flight after
the other: the autopilot's own position controller (``[controller] name = "autopilot"``), then
the PID and the HOSMC (Design I) — and, on PX4, the same again on a second boot with the
external position source (``--external-position sim-truth --allow-param-change``). Prints a
table: controller x autopilot x position source, the error against the estimate the controller
flew on and against the simulator's truth (final / max after 10 s / RMS), the estimate minus
the truth (peak to peak per axis), and the issue-22 ratios:

* PX4 SIH on GNSS: best thesis controller's max deviation against the estimate / PX4's own (target <= 1.0);
* ArduCopter, and PX4 with the external position source: the same on the truth (target <= 1.0).

    python bench/bench_yardstick.py [--autopilots px4,px4-ev,arducopter] [--controllers autopilot,pid,hosmc]
        [--json FILE]

Needs the real autopilots' archives ($MAVQUAD_AUTOPILOTS, as the tests) and root (unshare -n).
About 2-4 minutes of real time per boot.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

import real_autopilots as ra  # noqa: E402

SESSIONS = {"px4": ("px4", "px4", ()), "px4-ev": ("px4", "px4", ("--external-position", "sim-truth",
                                                                 "--allow-param-change")),
            "arducopter": ("arducopter", "ardupilot", ())}


def _fmt(v, nd=3):
    return "-" if v is None else f"{v:.{nd}f}"


def fly_session(name: str, controllers: list[str], workdir: Path) -> list[dict]:
    kind, flavour, extra = SESSIONS[name]
    ap = ra.RealAutopilot(kind, workdir / name).start()
    rows = []
    try:
        ap.wait_ready()
        for c in controllers:
            interface = "position" if c == "autopilot" else "attitude"
            mission = ra.mission_file(flavour, c, workdir / name / "missions", interface)
            f = ra.fly(ap, mission, workdir / name / c, *extra)
            s = f.summary or {}
            truth, err = s.get("truth") or {}, s.get("estimate_error") or {}
            rows.append({"session": name, "controller": c, "interface": interface, "exit": f.returncode,
                         "outcome": s.get("outcome"), "reason": s.get("reason"),
                         "estimate": {k: s.get(k) for k in ("final_error_m", "max_deviation_m", "rms_error_m")},
                         "truth": {k: truth.get(k) for k in ("final_error_m", "max_deviation_m", "rms_error_m")},
                         "estimate_minus_truth_p2p_m": err.get("p2p_m"),
                         "setpoint_rate_hz": (s.get("link") or {}).get("setpoint_rate_hz"),
                         "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())})
            print(f"  {name}: {c} {interface}: exit {f.returncode}, {s.get('outcome')}", file=sys.stderr, flush=True)
    finally:
        ap.stop()
    return rows


def ratios(rows: list[dict]) -> list[str]:
    out = []
    for session in dict.fromkeys(r["session"] for r in rows):
        mine = [r for r in rows if r["session"] == session and r["outcome"] == "completed"]
        own = next((r for r in mine if r["controller"] == "autopilot"), None)
        thesis = [r for r in mine if r["controller"] != "autopilot"]
        frame = "estimate" if session == "px4" else "truth"
        if own is None or not thesis or own[frame]["max_deviation_m"] in (None, 0):
            out.append(f"{session}: no ratio (the autopilot's own flight or a thesis flight did not complete)")
            continue
        best = min(thesis, key=lambda r: r[frame]["max_deviation_m"] or float("inf"))
        ratio = best[frame]["max_deviation_m"] / own[frame]["max_deviation_m"]
        out.append(f"{session}: best thesis controller ({best['controller']}) max deviation on the {frame} "
                   f"{best[frame]['max_deviation_m']:.3f} m / the autopilot's own {own[frame]['max_deviation_m']:.3f} m "
                   f"= {ratio:.2f} (target <= 1.0)")
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--autopilots", default="px4,px4-ev,arducopter")
    p.add_argument("--controllers", default="autopilot,pid,hosmc")
    p.add_argument("--json", type=Path, help="also write the rows as JSON here")
    args = p.parse_args()
    sessions = [s for s in args.autopilots.split(",") if s]
    for s in sessions:
        if s not in SESSIONS:
            p.error(f"unknown autopilot session {s!r} (one of {', '.join(SESSIONS)})")
        why = ra.unavailable_reason(SESSIONS[s][0])
        if why:
            print(f"bench_yardstick: {s}: {why}", file=sys.stderr)
            return 2
    controllers = [c for c in args.controllers.split(",") if c]
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="yardstick-") as tmp:
        for s in sessions:
            rows += fly_session(s, controllers, Path(tmp))
    print(f"{'session':<11} {'controller':<10} {'outcome':<10} {'estimate final/max/rms [m]':<28} "
          f"{'truth final/max/rms [m]':<26} {'est-truth p2p x/y/z [m]':<24} {'rate [Hz]':>9}")
    for r in rows:
        e, t = r["estimate"], r["truth"]
        p2p = "/".join(_fmt(v, 2) for v in r["estimate_minus_truth_p2p_m"] or (None,) * 3)
        print(f"{r['session']:<11} {r['controller']:<10} {str(r['outcome']):<10} "
              f"{_fmt(e['final_error_m'])}/{_fmt(e['max_deviation_m'])}/{_fmt(e['rms_error_m']):<16} "
              f"{_fmt(t['final_error_m'])}/{_fmt(t['max_deviation_m'])}/{_fmt(t['rms_error_m']):<14} "
              f"{p2p:<24} {_fmt(r['setpoint_rate_hz'], 1):>9}")
    for line in ratios(rows):
        print(line)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
