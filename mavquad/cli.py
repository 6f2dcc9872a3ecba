"""The ``mavquad`` command.

``mavquad sim``: the direct, in-process runner (a controller flying the thesis quadrotor
with no MAVLink), reporting metrics and optionally writing time series and figures.
``mavquad sitl``: the built-in PX4-like SITL (``sitl/cli.py``, also ``python -m sitl``).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

from mavquad.argtypes import finite as _finite, positive as _positive

log = logging.getLogger("mavquad")

CONTROLLERS = ("pid", "smc", "hosmc")
WINDS = ("none", "case1", "case2")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mavquad",
        description="Sliding-mode quadrotor controllers (Sudakar 2020) over MAVLink, with a built-in SITL.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    _add_global_options(parser, False)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser(
        "sim", help="fly a controller on the thesis quadrotor in-process (no MAVLink)",
        description="Fly a controller on the thesis quadrotor in-process. Thesis defaults: start "
                    "hovering at the origin, ideal actuators, no ground, RK4 at 1 kHz, step waypoint. "
                    "With --mission FILE the scenario comes from a mission file (mavquad/mission.py); "
                    "--waypoint, --duration, --wind, --control-rate, --limits, --motor-lag, --ground and "
                    "--integration, "
                    "when given, override the mission's values.")
    sim.add_argument("--mission", type=Path, default=None, metavar="FILE",
                     help="mission file (TOML): vehicle, controller and gains, start, waypoints, SITL settings; "
                          "explicit options below override it (not --controller: the mission names its own)")
    sim.add_argument("--controller", choices=CONTROLLERS, default=None, help="controller (default pid)")
    sim.add_argument("--waypoint", nargs=3, type=_finite, metavar=("X", "Y", "Z"), default=None,
                     help="waypoint in the thesis frame (ENU, z up) [m]; default 1 1 1")
    sim.add_argument("--duration", type=_positive, default=None, help="flight time [s] (default 15)")
    sim.add_argument("--wind", choices=WINDS, default=None,
                     help="disturbance: thesis case II (smooth wind at the CoM), case I (reconstructed "
                          "profile of forces on arms 1 and 4), or none (default)")
    sim.add_argument("--dt", type=_positive, default=1e-3, help="physics step [s] (default 0.001)")
    sim.add_argument("--control-rate", type=_positive, default=None, metavar="HZ",
                     help="controller rate [Hz]; default: every physics step (a mission: its rate_hz)")
    sim.add_argument("--limits", action="store_true",
                     help="saturate motors to [0, F_max] (thrust-to-weight 2) instead of ideal actuators")
    sim.add_argument("--motor-lag", type=_finite, default=None, metavar="TAU_S",
                     help="motor time constant [s] (needs --limits); default 0 = ideal")
    sim.add_argument("--ground", action="store_true", help="add a ground plane at z = 0")
    sim.add_argument("--integration", choices=("sampled", "continuous"), default=None,
                     help="sampled (default; a mission: its sitl.integration): the controller at its rate, its "
                          "output held, its states stepped by Euler, as a flight computer. continuous: the "
                          "controller at every RK4 stage, its states integrated with the plant, as the thesis "
                          "simulated it (ideal or saturating motors without lag, no ground)")
    sim.add_argument("--reference", action="store_true",
                     help="fly the plain-Python reference loop instead of the compiled kernels (the same "
                          "results, ~50x slower; for debugging and checking)")
    sim.add_argument("--settle-time", type=_finite, default=10.0, metavar="S",
                     help="metrics window starts here [s] (default 10, as the thesis spec)")
    sim.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="write record.csv, record.npz, metrics.json and PNG figures here")
    sim.add_argument("--interface", choices=("direct", "attitude", "rates", "position"), default="direct",
                     help="direct (default): the controller's torques straight to the physics, as the thesis. "
                          "attitude / rates / position (needs --mission; position: controller 'autopilot', the "
                          "emulated PX4's own position controller): the mission flown as `mavquad fly` flies it — "
                          "takeoff, offboard, land — through the built-in SITL's PX4 inner loop in lockstep, "
                          "with MAVLink messages handed over in process instead of bytes")
    sim.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    sim.set_defaults(func=cmd_sim)

    from sitl.cli import add_arguments as add_sitl_arguments

    sitl = sub.add_parser(
        "sitl", help="run the built-in PX4-like SITL quadrotor (MAVLink on PX4 SITL's ports)",
        description="Run the built-in PX4-like SITL: the thesis quadrotor behind a MAVLink endpoint that "
                    "MAVSDK, pymavlink and ground stations fly as a PX4 vehicle. Ctrl-C stops it.")
    add_sitl_arguments(sitl)
    sitl.set_defaults(func=cmd_sitl)

    fly = sub.add_parser(
        "fly", help="fly a mission over MAVLink: the built-in SITL (lockstep) unless --connect",
        description="Fly a mission file over MAVLink, log every packet both ways to a tlog, and report. "
                    "Without --connect the built-in SITL is started in this process and stepped in "
                    "lockstep (deterministic, faster than real time); with --connect URL (pymavlink "
                    "syntax: udpin:0.0.0.0:14540, tcp:host:port, /dev/ttyACM0,921600) a real or external "
                    "PX4 is flown on the wall clock.")
    fly.add_argument("mission", type=Path, help="mission file (TOML), e.g. missions/thesis/pid_waypoint.toml")
    fly.add_argument("--connect", metavar="URL", default=None, help="autopilot connection (default: built-in SITL)")
    fly.add_argument("--lockstep", action="store_true",
                     help="with --connect: the autopilot is a 'mavquad sitl --lockstep' (its clock moves one control "
                          "period per setpoint): fly it on its clock, deterministic whatever the machine's load")
    fly.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="write flight.tlog, summary.json, record.csv and figures/ here (default runs/<mission>)")
    fly.add_argument("--on-abort", choices=("hold", "land"), default="hold",
                     help="what the autopilot does when mavquad hands control back (default hold)")
    fly.add_argument("--geofence", type=_positive, default=20.0, metavar="M",
                     help="abort outside this box around the offboard origin [m] (default 20)")
    fly.add_argument("--max-attitude", type=_positive, default=60.0, metavar="DEG",
                     help="abort (loss of control) when the measured tilt exceeds this [deg] (default 60, as "
                          "PX4's FD_FAIL_R/P)")
    fly.add_argument("--settle-time", type=_finite, default=10.0, metavar="S",
                     help="metrics window starts here, from the start of offboard control [s] (default 10)")
    fly.add_argument("--connect-timeout", type=_positive, default=20.0, metavar="S",
                     help="give up if no vehicle heartbeat within this time [s] (default 20)")
    fly.add_argument("--signing-key-file", type=Path, default=None, metavar="FILE",
                     help="MAVLink 2 signing: the key in FILE (64 hex digits, or a passphrase hashed with SHA-256 "
                          "as MAVProxy's 'signing setup' and 'mavquad sitl --signing-key' take it)")
    fly.add_argument("--max-latency-ms", type=_positive, default=None, metavar="MS",
                     help="hand control back when the link's round trip (TIMESYNC) exceeds this [ms] "
                          "(default: no limit; the progress line says when the link is poor)")
    fly.add_argument("--ready-timeout", type=_positive, default=120.0, metavar="S",
                     help="wait up to this long for the autopilot to accept arming (PX4 refuses for ~40 s after "
                          "boot, ArduPilot until its EKF uses GPS), showing its reason [s] (default 120)")
    fly.add_argument("--allow-param-change", action="store_true",
                     help="ArduPilot: let mavquad set GUID_OPTIONS bit 3 (thrust as thrust) if it is not set; "
                          "with --external-position: set the estimator's parameters it needs (restored at the end)")
    fly.add_argument("--external-position", choices=("sim-truth",), default=None, metavar="SOURCE",
                     help="forward an external position to the autopilot's estimator, as a motion-capture lab does "
                          "(PX4: ODOMETRY for EKF2's vision fusion; ArduPilot: VISION_POSITION_ESTIMATE for EKF3's "
                          "ExternalNav); sim-truth relays the simulator's ground truth. Its EKF parameters are "
                          "checked at connect (--allow-param-change sets them and restores them at the end). "
                          "Default: the mission's [external_position], else none")
    fly.add_argument("--external-position-rate", type=_positive, default=None, metavar="HZ",
                     help="poses forwarded per second (default: the mission's, else 50)")
    fly.add_argument("--external-position-latency-ms", type=_finite, default=None, metavar="MS",
                     help="sim-truth: delay each pose by this [ms] (default: the mission's, else 0)")
    fly.add_argument("--external-position-noise-m", type=_finite, default=None, metavar="M",
                     help="sim-truth: Gaussian noise on each position axis [m] (seeded; default: the mission's, "
                          "else 0)")
    fly.add_argument("--no-figures", action="store_true", help="write no figures/ (the tlog has everything to "
                                                                "draw them later: mavquad plot)")
    fly.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    fly.set_defaults(func=cmd_fly)

    plot = sub.add_parser("plot", help="metrics and thesis-style figures from a tlog or a PX4 ULog",
                          description="Read a tlog (mavquad fly's flight.tlog, or any PX4 flight logged with the "
                                      "offboard reference) and write metrics_from_tlog.json, record_from_tlog.csv "
                                      "and the figures; or a PX4 ULog (FLIGHT.ulg: the autopilot's own log) and "
                                      "write the same from the autopilot's side (_from_ulog, ulog_*.png). With "
                                      "--ulog, a tlog is also overlaid with the ULog of the same flight: what the "
                                      "bridge sent, PX4's setpoint and attitude, and the latency between them "
                                      "(overlay.json, attitude_overlay.png).")
    plot.add_argument("tlog", type=Path, metavar="LOG", help="a tlog, or a PX4 ULog (.ulg)")
    plot.add_argument("--ulog", type=Path, default=None, metavar="FLIGHT.ulg",
                      help="PX4's ULog of the same flight: overlay the bridge's setpoints on what PX4 did, with "
                           "the latency (the tlog's clock aligned to PX4's: mavquad/overlay.py)")
    plot.add_argument("--out", type=Path, default=None, metavar="DIR", help="default: the tlog's directory")
    plot.add_argument("--settle-time", type=_finite, default=10.0, metavar="S")
    plot.add_argument("--json", action="store_true")
    plot.set_defaults(func=cmd_plot)
    _add_reproduce_parser(sub)
    _add_study_parser(sub)
    _add_tune_parser(sub)
    _add_arena_parser(sub)
    _add_schema_parser(sub)
    _global_options_everywhere(parser)
    return parser


#: (flags, help) of the options every command takes, before or after its name
GLOBAL_OPTIONS = ((("-v", "--verbose"), "log progress to stderr"),
                  (("-q", "--quiet"), "no progress bar or progress line, log messages below ERROR off; "
                                      "results still go to stdout"))


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mavquad")
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown (not installed)"


def _add_global_options(parser: argparse.ArgumentParser, default) -> None:
    for flags, text in GLOBAL_OPTIONS:
        parser.add_argument(*flags, action="store_true", default=default, help=text)


def _global_options_everywhere(parser: argparse.ArgumentParser) -> None:
    """``mavquad fly MISSION -v`` as ``mavquad -v fly MISSION``: every subcommand (and theirs) takes
    the global options too, with a SUPPRESS default so that leaving them out there does not undo
    them given before the command's name."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in set(action.choices.values()):
                taken = {s for a in sub._actions for s in a.option_strings}
                for flags, text in GLOBAL_OPTIONS:
                    free = [f for f in flags if f not in taken]
                    if free:
                        sub.add_argument(*free, dest=flags[-1].lstrip("-"), action="store_true",
                                         default=argparse.SUPPRESS, help=text)
                _global_options_everywhere(sub)


def _add_reproduce_parser(sub) -> None:
    rep = sub.add_parser(
        "reproduce", help="reproduce a thesis design's scenarios (spec §9): figures and a metrics table",
        description="Run every scenario of a thesis design from its mission files (missions/thesis/), write the "
                    "thesis-style figures and a table of per-axis max deviation, RMS error, chattering index and "
                    "control effort per controller and case (design1.md, design1.json), and evaluate the spec §9 "
                    "checks. design1: HOSMC vs classical SMC vs PID, rows D1-* (docs/design1.md). design2 / "
                    "design3: the self-adapting PD / the PD auto-tuner, rows D2-* / D3-*: converged, diverged, "
                    "final error and coefficients, their Hurwitz verdict, time to converge (docs/design2_3.md).")
    rep.add_argument("design", choices=("design1", "design2", "design3"), help="which design")
    rep.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="write DESIGN.md, DESIGN.json and figures/ here (default runs/DESIGN)")
    rep.add_argument("--via", choices=("direct", "mavlink"), default="direct",
                     help="how each mission is flown: direct = in-process on the thesis physics (default); "
                          "mavlink = also through the bridge and the embedded SITL in lockstep, in each interface "
                          "the controller supports (attitude, rates; design2/3: rates only), side by side with "
                          "direct (a few minutes)")
    rep.add_argument("--jobs", type=int, default=None, metavar="N",
                     help="local worker processes (default: the CPU count, at most 4, with dask[distributed] "
                          "installed; 1 runs in this process)")
    _add_scheduler_option(rep, "--jobs")
    rep.add_argument("--json", action="store_true",
                     help='print {"scenarios": {id: {controller: metrics}}, "checks": ...} as one JSON object '
                          '(design2/3: {"scenarios": {id: {converged, diverged, final_error_m, final_coefficients, '
                          'final_hurwitz, time_to_converge_s, check, ...}}})')
    rep.set_defaults(func=cmd_reproduce)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from studies import reproduce as rep
    from studies.reproduce import _json_safe

    if args.jobs is not None and args.jobs < 1:
        raise ValueError("--jobs must be >= 1")
    if args.jobs is not None and args.scheduler is not None:
        raise ValueError("--jobs and --scheduler exclude each other (the cluster has its own workers)")
    if args.out is None:
        args.out = Path("runs") / args.design
    if args.design == "design1":
        result = rep.reproduce_design1(args.out, via=args.via, jobs=args.jobs, scheduler=args.scheduler)
    else:  # designs II and III: studies/reproduce_adaptive.py
        from studies import reproduce_adaptive as rep

        result = rep.reproduce_adaptive(args.design, args.out, via=args.via, jobs=args.jobs,
                                        scheduler=args.scheduler)
    rep.write_report(result, args.out)
    if args.json:
        print(json.dumps(_json_safe(result)))
    else:
        print(rep.markdown_table(result))
        print(f"wrote {args.out}/{args.design}.md, {args.design}.json and figures/")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from mavquad.flightlog import flight_records_from_tlog
    from mavquad.metrics import flight_metrics
    from mavquad.plots import write_figures

    from mavquad.ulog import is_ulog

    for path in (args.tlog, args.ulog):
        if path is not None and not path.is_file():
            raise ValueError(f"{path}: no such file")
    out: Path = args.out if args.out is not None else args.tlog.parent
    if is_ulog(args.tlog):
        if args.ulog is not None:
            raise ValueError("--ulog goes with a tlog: mavquad plot flight.tlog --ulog FLIGHT.ulg")
        return _plot_ulog(args, out)
    if args.ulog is not None and not is_ulog(args.ulog):
        raise ValueError(f"{args.ulog}: not a ULog (no ULog header)")
    records = flight_records_from_tlog(args.tlog)
    record = records.estimate
    out.mkdir(parents=True, exist_ok=True)
    metrics = {k: _json_safe(v) for k, v in flight_metrics(record, settle_time_s=args.settle_time).items()}
    metrics["tlog"] = str(args.tlog)
    if records.truth is not None:
        metrics.update(_truth_blocks(records, args.settle_time))
    else:
        metrics.update(truth=None, estimate_error=None,
                       truth_reason="no simulator ground truth in this tlog (HIL_STATE_QUATERNION / SIM_STATE)")
    moving = record.meta.get("moving_reference_s")
    if moving:  # a trajectory was flown: its metrics over the span the logged reference moved
        from mavquad.metrics import trajectory_metrics

        metrics["trajectory"] = {"start_s": moving[0], "end_s": moving[1], **{
            k: _json_safe(v) for k, v in trajectory_metrics(record, moving[0], moving[1]).items()}}
        if records.truth is not None:
            metrics["truth"]["trajectory"] = {"start_s": moving[0], "end_s": moving[1], **{
                k: _json_safe(v) for k, v in trajectory_metrics(records.truth, moving[0], moving[1]).items()}}
    overlay = None
    if args.ulog is not None:
        from mavquad.overlay import build_overlay
        from mavquad.plots import plot_attitude_overlay

        from mavquad.overlay import reference_from_tlog
        from mavquad.ulog import read_topics, record_from_ulog

        topics = read_topics(args.ulog)
        overlay = build_overlay(args.tlog, args.ulog, topics=topics)
        overlay.summary.update(tlog=str(args.tlog), ulog=str(args.ulog))
        # PX4's own side of the same flight, with the bridge's reference (on PX4's clock already)
        px4_record = record_from_ulog(args.ulog, topics=topics, reference=reference_from_tlog(args.tlog))
        px4_metrics = {k: _json_safe(v) for k, v in flight_metrics(px4_record, settle_time_s=args.settle_time).items()}
        px4_metrics.update(ulog=str(args.ulog), segment=px4_record.meta["segment"], reference="from the tlog")
        px4_record.save_csv(out / "record_from_ulog.csv")
        (out / "metrics_from_ulog.json").write_text(json.dumps(px4_metrics, indent=2) + "\n")
        write_figures(px4_record, out, prefix="ulog_")
        overlay.summary["px4_side"] = {k: px4_metrics.get(k) for k in ("final_error_m", "max_deviation_m",
                                                                        "rms_error_m", "max_tilt_deg")}
        (out / "overlay.json").write_text(json.dumps(_json_safe_dict(overlay.summary), indent=2) + "\n")
        plot_attitude_overlay(overlay, out / "attitude_overlay.png")
        metrics["ulog_overlay"] = _json_safe_dict(overlay.summary)
    record.save_csv(out / "record_from_tlog.csv")
    (out / "metrics_from_tlog.json").write_text(json.dumps(metrics, indent=2) + "\n")
    figures = write_figures(record, out, prefix="tlog_", truth=records.truth)
    if args.json:
        print(json.dumps(metrics))
    else:
        print(f"{args.tlog}: {len(record)} samples over {record.t_s[-1]:.1f} s of offboard flight")
        print(f"  final error      {_fmt(metrics.get('final_error_m'), ' m', nd=4)}")
        print(f"  max deviation    {_fmt(metrics.get('max_deviation_m'), ' m', nd=4)}")
        _print_truth(metrics)
        if overlay is not None:
            _print_overlay(overlay.summary)
        print(f"  wrote {out}/ (metrics_from_tlog.json, record_from_tlog.csv, {len(figures)} figures tlog_*.png"
              + (", overlay.json, attitude_overlay.png, the same _from_ulog / ulog_*.png from PX4's log"
                 if overlay is not None else "") + ")")
    return 0


def _print_overlay(s: dict) -> None:
    px4 = s.get("px4_side") or {}
    print(f"  in PX4's log     final error {_fmt(px4.get('final_error_m'), ' m', nd=4)}, max deviation "
          f"{_fmt(px4.get('max_deviation_m'), ' m', nd=4)} (its own estimate, the bridge's reference)")
    lat = s["latency"]
    if lat.get("matched"):
        print(f"  bridge -> PX4    at most median {lat['median_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms, max "
              f"{lat['max_ms']:.1f} ms ({lat['matched']} of {s['px4_setpoint_samples']} PX4 setpoints matched to "
              f"the {s['interface']} setpoint sent)")
    else:
        print(f"  bridge -> PX4    no PX4 setpoint matched a sent one ({s['px4_setpoint_samples']} logged)")
    lag = s.get("attitude_response_lag_ms")
    print(f"  attitude lag     {_fmt(None if lag is None else lag, ' ms', nd=0)} behind PX4's setpoint")
    c = s["clock"]
    step = f", PX4's clock in {c['px4_clock_step_ms']:g} ms steps" if c.get("px4_clock_step_ms") else ""
    print(f"  clock alignment  {c['pairs']} time_boot_ms pairs, PX4's clock "
          f"{c['px4_clock_slower_than_wall_percent']:.2f} % slower than the wall clock{step}")


def _plot_ulog(args: argparse.Namespace, out: Path) -> int:
    """``mavquad plot FLIGHT.ulg``: the tlog's metrics and figures, from PX4's own log."""
    from mavquad.metrics import flight_metrics
    from mavquad.plots import plot_attitude_overlay, write_figures
    from mavquad.ulog import read_topics, record_from_ulog, setpoint_series, truth_from_ulog

    topics = read_topics(args.tlog)
    record = record_from_ulog(args.tlog, topics=topics)
    truth = truth_from_ulog(topics, record)
    out.mkdir(parents=True, exist_ok=True)
    metrics = {k: _json_safe(v) for k, v in flight_metrics(record, settle_time_s=args.settle_time).items()}
    metrics.update(ulog=str(args.tlog), segment=record.meta["segment"], segment_start_boot_s=record.meta["t0_boot_s"],
                   sampled_on=record.meta["sampled_on"], missing_topics=record.meta["missing"])
    if truth is not None:
        from mavquad.metrics import estimate_error_metrics

        metrics["estimate_error"] = {k: _json_safe(v) for k, v in
                                     estimate_error_metrics(record, truth, args.settle_time).items()}
    record.save_csv(out / "record_from_ulog.csv")
    (out / "metrics_from_ulog.json").write_text(json.dumps(metrics, indent=2) + "\n")
    for name in record.meta["missing"]:
        print(f"mavquad plot: {args.tlog}: no {name} in this ULog: its columns are empty (NaN) and its figure "
              "blank", file=sys.stderr)
    figures = write_figures(record, out, prefix="ulog_", truth=truth)
    t0 = record.meta["t0_boot_s"]
    figures.append(plot_attitude_overlay({"px4": setpoint_series(topics, t0, t0 + float(record.t_s[-1])),
                                          "t0_boot_s": t0}, out / "ulog_attitude_setpoint.png"))
    if args.json:
        print(json.dumps(metrics))
    else:
        print(f"{args.tlog}: {len(record)} samples over {record.t_s[-1]:.1f} s of the {record.meta['segment']} "
              f"segment (PX4's own log)")
        print(f"  max tilt         {_fmt(metrics.get('max_tilt_deg'), ' deg', nd=1)}")
        print(f"  chattering       {_fmt(metrics.get('chattering_n_per_s'), ' N/s', nd=2)}")
        print("  tracking error   n/a: a ULog has no offboard reference (mavquad plot flight.tlog --ulog FLIGHT.ulg)")
        print(f"  wrote {out}/ (metrics_from_ulog.json, record_from_ulog.csv, {len(figures)} figures ulog_*.png)")
    return 0


#: `mavquad fly` exit codes (README "Exit codes"): the outcome of the flight, for scripts and CI.
EXIT_COMPLETED, EXIT_ABORTED, EXIT_INVALID_INPUT, EXIT_TAKEN_OVER, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def cmd_fly(args: argparse.Namespace) -> int:
    from mavquad.mission import load_mission

    mission = load_mission(args.mission)  # a bad file is refused before the flight's imports (~1 s)
    mission.check_autopilot()

    from mavquad.link.connection import LinkError
    from mavquad.metrics import flight_metrics
    from mavquad.offboard import Offboard, Safety, SafetyAbort, VehicleTakeover
    from mavquad.runner import fly_mission
    from mavquad.tlog import TlogWriter, estimate_tlog_bytes, free_space_ok

    signing_key = None
    if args.signing_key_file is not None:
        from mavquad.link.signing import read_signing_key_file

        if args.connect is None:
            raise ValueError("--signing-key-file needs --connect (the built-in lockstep SITL does not sign)")
        signing_key = read_signing_key_file(args.signing_key_file)  # ValueError: rc 2, nothing connected
    if args.lockstep and args.connect is None:
        raise ValueError("--lockstep needs --connect (the built-in SITL is always flown in lockstep)")
    external = _external_position(args, mission)  # ValueError: rc 2, nothing connected
    out: Path = args.out if args.out is not None else Path("runs") / mission.name
    out.mkdir(parents=True, exist_ok=True)
    safety = Safety(geofence_m=args.geofence, on_abort=args.on_abort, max_attitude_deg=args.max_attitude,
                    max_latency_ms=args.max_latency_ms)
    rate = mission.controller.rate_hz
    # before anything is armed: a flight whose log cannot be written is a flight nobody can review
    space = free_space_ok(out / "flight.tlog", estimate_tlog_bytes(mission.duration_s, rate))
    if not space:
        print(f"mavquad fly: {space.message}; nothing was connected or armed", file=sys.stderr)
        return EXIT_ABORTED
    tlog = TlogWriter(out / "flight.tlog")
    ob = server = None
    record = None
    outcome, reason, code = "completed", None, EXIT_COMPLETED
    where = args.connect or "the built-in SITL (lockstep)"
    try:
        try:
            if args.connect is None:
                from sitl.embedded import embedded_sitl

                notices = mission.notices_for_sitl()
                server = embedded_sitl(mission)
                ob = Offboard(transport=server.open_loopback(), lockstep=True, tlog=tlog,
                              vehicle=server.vehicle.vehicle, rate_hz=rate, safety=safety, trim_streams=True,
                              ready_timeout_s=args.ready_timeout, allow_param_change=args.allow_param_change,
                              external_position=external)
            else:
                notices = mission.notices_for_real_autopilot()
                ob = Offboard(args.connect, lockstep=args.lockstep, tlog=tlog, vehicle=mission.vehicle_params(),
                              rate_hz=rate, safety=safety,
                              allow_param_change=args.allow_param_change, ready_timeout_s=args.ready_timeout,
                              signing_key=signing_key, position_only=mission.controller.interface == "position",
                              external_position=external)
            for text in notices:
                print(f"mavquad: notice: {text}", file=sys.stderr)
            log.info("flying %s on %s", mission.name, where)

            def progress(t, state, reference):
                err = math.dist(state.position_m, reference.position_m)
                x, y, z = state.position_m
                poor = ob.link.quality.poor(ob.link.clock())
                print(f"\rmavquad fly: t = {t:5.1f} / {mission.duration_s:g} s  position ({x:+.2f}, {y:+.2f}, "
                      f"{z:+.2f}) m  error {err:.3f} m{'  ' + poor if poor else '':<48}", end="", file=sys.stderr,
                      flush=True)

            ob.connect_timeout_s = args.connect_timeout
            with ob:
                try:
                    quiet_line = args.json or args.quiet
                    record = fly_mission(mission, ob, tlog, progress=None if quiet_line else progress,
                                         set_sim_wind=args.connect is not None)
                finally:
                    if not quiet_line:
                        print(file=sys.stderr)
        except VehicleTakeover as e:
            outcome, reason, code = "taken_over", str(e), EXIT_TAKEN_OVER
            record = getattr(e, "record", None)
        except KeyboardInterrupt as e:
            outcome, reason, code = "interrupted", "interrupted (Ctrl-C)", EXIT_INTERRUPTED
            record = getattr(e, "record", None)
        except (LinkError, SafetyAbort) as e:
            outcome, reason, code = "aborted", str(e), EXIT_ABORTED
            record = getattr(e, "record", None)
        except Exception as e:  # a bug of ours: said in one line, the vehicle handed back by Offboard.__exit__
            log.debug("unexpected error", exc_info=True)
            outcome, reason, code = "aborted", f"internal error: {type(e).__name__}: {e} (-v for the traceback)", \
                EXIT_ABORTED
            record = getattr(e, "record", None)
    finally:
        tlog.close()
    summary = {"outcome": outcome, "reason": reason,
               "hand_back": _hand_back_summary(ob),
               "external_position": _external_summary(ob),
               "hover_thrust_norm": ob.hover_thrust_norm if ob is not None else None,
               "hover_thrust_source": ob.hover_thrust_source if ob is not None else None,
               "link": _link_summary(ob, record)}
    if record is not None:
        metrics = flight_metrics(record, settle_time_s=args.settle_time)
        summary.update({k: _json_safe(v) for k, v in metrics.items()})
        if mission.trajectory is not None:
            summary["trajectory"] = _trajectory_summary(record, mission)
    summary.update(mission=mission.name, mission_file=str(args.mission), connect=args.connect or "built-in SITL",
                   controller=mission.controller.name, interface=mission.controller.interface,
                   waypoint_m=list(mission.waypoints[-1].position_m), tlog=str(out / "flight.tlog"),
                   tlog_records=tlog.records)
    truth_record = figures_input = None
    truth_request = getattr(ob, "truth_request", None)
    # The flight is over and summarised: its link, telemetry and built-in SITL are let go, so the
    # tlog's read-back below and matplotlib's ~40 MB of imports reuse their memory instead of
    # adding to it (peak RSS: what a companion computer has to hold).
    ob = server = None
    gc.collect()
    if record is not None:
        truth_record = _add_truth(summary, out / "flight.tlog", args.settle_time, truth_request)
        if truth_record is not None and mission.trajectory is not None and summary.get("truth"):
            summary["truth"]["trajectory"] = _trajectory_summary(truth_record, mission)
    tlog_error = getattr(tlog, "error", None)
    if tlog_error:
        summary["tlog_error"] = str(tlog_error)
    if tlog_error:
        print(f"\nmavquad fly: {tlog_error}; the flight went on without it", file=sys.stderr)
    # The flight is over: a disk that cannot take its outputs (full, read-only) is said, and the
    # exit code stays the flight's own (2 would claim that nothing was connected).
    try:
        if record is not None:
            record.save_csv(out / "record.csv")
        (out / "summary.json").write_text(json.dumps(_json_safe_dict(summary), indent=2) + "\n")
        if record is not None and outcome == "completed" and not args.no_figures:
            if getattr(args, "figures_after_exec", False):
                figures_input = _save_figures_input(record, truth_record)
            else:
                from mavquad.plots import write_figures  # matplotlib only once the flight is over

                write_figures(record, out / "figures", truth=truth_record)
    except OSError as e:
        print(f"mavquad fly: could not write the flight's outputs to {out}: {e.strerror or e}", file=sys.stderr)
    if args.json:
        print(json.dumps(_json_safe_dict(summary)))
    if outcome != "completed":
        print(f"mavquad fly: {reason}", file=sys.stderr)
        hb = summary["hand_back"]
        if hb is not None and hb.get("mode") and not hb.get("confirmed"):
            print("mavquad fly: the hand-back to the autopilot was NOT confirmed: the vehicle is left to its own "
                  "failsafes", file=sys.stderr)
        print(f"mavquad fly: the tlog so far is in {out / 'flight.tlog'}", file=sys.stderr)
        return code
    if not args.json:
        print(f"{mission.name} over MAVLink ({where}): completed")
        print(f"  final error      {_fmt(summary.get('final_error_m'), ' m', nd=4)}")
        print(f"  max deviation    {_fmt(summary.get('max_deviation_m'), ' m', nd=4)}")
        print(f"  rms error        {_fmt(summary.get('rms_error_m'), ' m', nd=4)}")
        tr = summary.get("trajectory")
        if tr:
            print(f"  {tr['kind']:<16} rms {_fmt(tr['rms_error_m'], ' m', nd=4)}, max "
                  f"{_fmt(tr['max_error_m'], ' m', nd=4)}, lag {_fmt(tr['lag_s'], ' s', nd=3)}")
        _print_truth(summary)
        print(f"  wrote {out}/ (flight.tlog: {tlog.records} records, summary.json, record.csv, figures/)")
    if figures_input is not None:
        return _exec_figures(figures_input, out / "figures", EXIT_COMPLETED)
    return EXIT_COMPLETED


def _save_figures_input(record, truth_record) -> Path:
    """The records the figures are drawn from, in a temporary directory for
    :mod:`mavquad._figures_process` (which removes it)."""
    import shutil
    import tempfile

    from mavquad._figures_process import save_inputs

    d = Path(tempfile.mkdtemp(prefix="mavquad-figures-"))
    try:
        save_inputs(record, truth_record, d)
    except BaseException:
        shutil.rmtree(d, ignore_errors=True)
        raise
    return d


def _exec_figures(input_dir: Path, figures_dir: Path, code: int) -> int:
    """Become the figures' process (os.execv; see :mod:`mavquad._figures_process` for why), which
    exits with ``code``; where the exec is refused, draw them here."""
    import os

    from mavquad import _figures_process

    argv = [str(input_dir), str(figures_dir), str(code)]
    sys.stdout.flush()
    sys.stderr.flush()
    for handler in logging.getLogger().handlers:
        handler.flush()
    try:
        os.execv(sys.executable, [sys.executable, "-m", _figures_process.__name__, *argv])
    except OSError as e:
        log.warning("could not start the figures' process (%s); drawing them in this one", e)
    return _figures_process.main(argv)


def _add_truth(summary: dict, tlog_path: Path, settle_time_s: float, truth_request=None):
    """summary.json's ``truth`` (the tracking metrics against the simulator's true position, the
    target carried into the true frame where offboard control began) and ``estimate_error`` (the
    estimate minus the truth since then), both read back from the tlog; ``null`` with
    ``truth_reason`` where the vehicle gave no truth. Returns the truth record (None without)."""
    from mavquad.flightlog import flight_records_from_tlog

    try:
        records = flight_records_from_tlog(tlog_path)
    except (OSError, ValueError) as e:
        summary.update(truth=None, estimate_error=None, truth_reason=f"the tlog could not be read back: {e}")
        return None
    if records.truth is None:
        asked = truth_request
        summary.update(truth=None, estimate_error=None, truth_reason=(
            "the vehicle streamed no simulator ground truth (HIL_STATE_QUATERNION from PX4 SIH, SIM_STATE from "
            "ArduPilot SITL): a real vehicle has none" + (f"; the request was {asked}" if asked else "")))
        return None
    summary.update(_truth_blocks(records, settle_time_s))
    return records.truth


def _truth_blocks(records, settle_time_s: float) -> dict:
    """``truth`` and ``estimate_error`` of a tlog's records that have the truth (JSON-ready)."""
    from mavquad.metrics import estimate_error_metrics, truth_metrics

    truth = {k: _json_safe(v) for k, v in truth_metrics(records.truth, settle_time_s).items()}
    truth["source"] = records.truth_source
    err = estimate_error_metrics(records.estimate, records.truth, settle_time_s)
    return {"truth": truth, "estimate_error": {k: _json_safe(v) for k, v in err.items()}}


def _print_truth(summary: dict) -> None:
    truth, err = summary.get("truth"), summary.get("estimate_error")
    if not truth:
        return
    print(f"  on the truth     final {_fmt(truth.get('final_error_m'), ' m', nd=4)}, max deviation "
          f"{_fmt(truth.get('max_deviation_m'), ' m', nd=4)}, rms {_fmt(truth.get('rms_error_m'), ' m', nd=4)}")
    if err and err.get("p2p_m") and None not in err["p2p_m"]:
        p2p = ", ".join(f"{v:.3f}" for v in err["p2p_m"])
        print(f"  estimate - truth max {_fmt(err.get('max_m'), ' m', nd=4)}, peak to peak x/y/z ({p2p}) m")


def _external_position(args: argparse.Namespace, mission):
    """The flight's ExternalPosition (None: none): the mission's [external_position], the options over it."""
    spec = mission.external_position
    source = args.external_position or spec.source
    given = [f"--external-position-{n}" for n in ("rate", "latency-ms", "noise-m")
             if getattr(args, f"external_position_{n.replace('-', '_')}") is not None]
    if source is None:
        if given:
            raise ValueError(f"{', '.join(given)} needs --external-position (or the mission's [external_position])")
        return None
    from mavquad.link.external_pose import ExternalPosition

    def pick(value, default):
        return default if value is None else value

    return ExternalPosition(source, rate_hz=pick(args.external_position_rate, spec.rate_hz),
                            latency_ms=pick(args.external_position_latency_ms, spec.latency_ms),
                            noise_m=pick(args.external_position_noise_m, spec.noise_m), seed=spec.seed)


def _external_summary(ob) -> Optional[dict]:
    ext = getattr(ob, "external", None) if ob is not None else None
    if ext is None:
        return None
    out = ext.describe()
    out["params_restored"] = ob.restored_params
    return out


def _hand_back_summary(ob) -> Optional[dict]:
    if ob is None or ob.hand_back_result is None:
        return None
    return dict(ob.hand_back_result)


def _link_summary(ob, record) -> dict:
    """Link figures for summary.json: the achieved setpoint rate from the record, the link's own
    quality figures where the link measures them."""
    out: dict = {}
    if record is not None and len(record.t_s) > 1:
        span = float(record.t_s[-1] - record.t_s[0])
        out["setpoint_rate_hz"] = (len(record.t_s) - 1) / span if span > 0 else None
    if ob is not None:
        t = ob.link.telemetry
        out["dropped_telemetry"] = dict(t.dropped)
        if ob.streaming_cpu is None:
            ob.session.note_cpu()  # the flight ended before its hold: up to now
        out["bridge_cpu"] = ob.streaming_cpu  # this process's CPU while it streamed (the SITL's too, in lockstep)
        out["stream_rates_hz"] = dict(ob.stream_rates_hz)
        quality = getattr(ob.link, "quality", None)
        if quality is not None and hasattr(quality, "summary"):
            measured = out.get("setpoint_rate_hz")
            out.update(quality.summary())
            if out.get("setpoint_rate_hz") is None:  # lockstep: the link measures no wall-clock rate
                out["setpoint_rate_hz"] = measured
    return out


def _json_safe_dict(d: dict) -> dict:
    return {k: (_json_safe_dict(v) if isinstance(v, dict) else _json_safe(v)) for k, v in d.items()}


def _json_safe(v):
    """NaN/inf (e.g. control effort, unknown over MAVLink) become null: JSON has no NaN."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def cmd_sitl(args: argparse.Namespace) -> int:
    from sitl.cli import run

    return run(args)


def make_controller(name: str, params, thrust_max_N: Optional[float] = None):
    if name == "pid":
        from mavquad.control.pid import PIDController

        return PIDController(params, thrust_max_N=thrust_max_N)
    if name in ("smc", "hosmc"):  # spec §10 default gains, as the PID's
        from mavquad.mission import CONTROLLERS as REGISTRY

        entry = REGISTRY[name]
        return entry.factory(params, entry.gains_type(), thrust_max_N)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")


def _sim_setup(args: argparse.Namespace):
    """(scenario, controller, controller name, wind name, final waypoint, mission or None) for ``sim``.

    Without --mission: the command line alone, thesis defaults. With --mission: the mission's
    scenario (direct runs start hovering at the origin for start modes "hover" and "takeoff",
    at rest on the ground for "ground"), overridden by the options given explicitly.
    """
    from dataclasses import replace

    from mavquad.vehicle import THESIS_QUADROTOR
    from studies.direct import Scenario, Waypoint
    from sitl.world.physics import rest_state
    from sitl.world.wind import make_wind

    mission = None
    if args.mission is not None:
        from mavquad.mission import load_mission

        if args.controller is not None:
            raise ValueError("--controller cannot be combined with --mission (the mission names its controller "
                             "and gains)")
        mission = load_mission(args.mission)
        mission.check_direct()
        for notice in mission.notices_for_direct():
            print(f"mavquad: notice: {notice}", file=sys.stderr)
        if mission.start.mode == "takeoff":
            log.info("direct run: starting hovering at the origin (as the thesis) instead of taking off to %g m",
                     mission.start.altitude_m)

    if args.motor_lag is not None and args.motor_lag < 0:
        raise ValueError("--motor-lag must be >= 0")
    params = mission.vehicle_params() if mission else THESIS_QUADROTOR
    if args.motor_lag is not None:
        params = replace(params, motor_time_constant_s=args.motor_lag)
    saturate = args.limits or (mission is not None and not mission.sitl.ideal_actuators)
    if params.motor_time_constant_s > 0 and not saturate:
        raise ValueError("--motor-lag needs --limits (a lagging motor is a physical, saturated motor)")
    on_ground = mission is not None and mission.start.mode == "ground"
    ground = args.ground or on_ground or (mission is not None and mission.sitl.ground)

    control_rate = args.control_rate if args.control_rate is not None else (
        mission.controller.rate_hz if mission else None)
    control_period = 1
    if control_rate is not None:
        control_period = max(1, int(round(1.0 / (control_rate * args.dt))))

    if args.waypoint is not None:
        waypoints = (Waypoint(tuple(args.waypoint)),)
    elif mission is not None:
        waypoints = tuple(Waypoint(tuple(p), s, y) for p, s, y in mission.direct_waypoints())
    else:
        waypoints = (Waypoint((1.0, 1.0, 1.0)),)
    duration = args.duration if args.duration is not None else (mission.duration_s if mission else 15.0)

    if args.wind is not None:
        wind_name, wind_kw = args.wind, {}
    elif mission is not None:
        wind_name, wind_kw = mission.wind_model()
    else:
        wind_name, wind_kw = "none", {}
    wind = None if wind_name == "none" else make_wind(wind_name, params, **wind_kw)

    integration = args.integration or (mission.sitl.integration if mission else "sampled")
    trajectory = None  # a mission's trajectory, unless --waypoint replaces what is flown
    if mission is not None and mission.trajectory is not None and args.waypoint is None:
        trajectory = mission.trajectory.scheduled()
    if integration == "continuous" and args.control_rate is not None:
        raise ValueError("--control-rate has no meaning with --integration continuous (the controller is "
                         "evaluated at every RK4 stage)")
    scenario = Scenario(waypoints=waypoints, duration_s=duration, params=params, dt_s=args.dt,
                        control_period_steps=control_period, saturate=saturate, ground=ground, wind=wind,
                        initial_state=rest_state(params) if on_ground else None, integration=integration,
                        trajectory=trajectory)
    thrust_max = params.thrust_max_N if saturate else None
    if mission is not None:
        name = mission.controller.name
        controller = mission.build_controller(params, thrust_max)
    else:
        name = args.controller or "pid"
        controller = make_controller(name, params, thrust_max)
    final_wp = list(max(waypoints, key=lambda w: w.start_s).position_m)
    return scenario, controller, name, wind_name, final_wp, mission


_DIRECT_ONLY_SIM_OPTIONS = ("controller", "waypoint", "duration", "wind", "control_rate", "limits", "motor_lag",
                            "ground", "integration")


def _sim_through_autopilot(args: argparse.Namespace) -> int:
    """``mavquad sim --interface attitude|rates``: the mission on the SITL's inner loop, no wire."""
    import dataclasses

    from mavquad.link.connection import LinkError
    from mavquad.metrics import flight_metrics
    from mavquad.mission import load_mission
    from mavquad.offboard import SafetyAbort

    if args.mission is None:
        raise ValueError(f"--interface {args.interface} needs --mission (it flies the mission as `mavquad fly` does)")
    given = [f"--{k.replace('_', '-')}" for k in _DIRECT_ONLY_SIM_OPTIONS
             if getattr(args, k) not in (None, False) and not (k == "dt" and args.dt == 1e-3)]
    if given or args.dt != 1e-3:
        raise ValueError(f"{', '.join(given + (['--dt'] if args.dt != 1e-3 else []))}: direct runs only; "
                         f"--interface {args.interface} flies the mission's own settings on the SITL")
    mission = load_mission(args.mission)
    entry = mission.controller.entry
    if args.interface not in entry.interfaces:
        raise ValueError(f"controller {mission.controller.name!r} does not support interface {args.interface!r} "
                         f"(it supports {', '.join(entry.interfaces)})")
    mission = dataclasses.replace(mission, controller=dataclasses.replace(mission.controller, interface=args.interface))
    mission.check_autopilot()
    for notice in mission.notices_for_sitl():
        print(f"mavquad: notice: {notice}", file=sys.stderr)
    from sitl.embedded import fly_embedded

    try:
        record, server = fly_embedded(mission, messages=True)
    except (LinkError, SafetyAbort) as e:
        print(f"mavquad sim: {e}", file=sys.stderr)
        return 1
    record.meta["source"] = "sitl inner loop (in process, no MAVLink bytes)"
    metrics = {k: _json_safe(v) for k, v in flight_metrics(record, settle_time_s=args.settle_time).items()}
    metrics.update(diverged=False, status="completed", controller=mission.controller.name, interface=args.interface,
                   wind=mission.wind_model()[0], waypoint_m=list(mission.waypoints[-1].position_m), mission=mission.name,
                   mission_file=mission.source, sim_time_s=server.vehicle.t_s)
    if mission.trajectory is not None:
        metrics["trajectory"] = _trajectory_summary(record, mission)
    _write_sim_outputs(args, record, metrics)
    return 0


def _write_sim_outputs(args: argparse.Namespace, record, metrics: dict) -> None:
    if args.out is not None:
        from mavquad.plots import write_figures

        out: Path = args.out
        out.mkdir(parents=True, exist_ok=True)
        record.save_csv(out / "record.csv")
        record.save_npz(out / "record.npz")
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        figures = write_figures(record, out)
        log.info("wrote %s", ", ".join(str(p) for p in [out / "record.csv", out / "metrics.json", *figures]))
    if args.json:
        print(json.dumps(metrics))
    else:
        _print_summary(metrics, args.out)


def cmd_sim(args: argparse.Namespace) -> int:
    from mavquad.metrics import flight_metrics
    from studies.direct import fly

    if args.interface != "direct":
        return _sim_through_autopilot(args)

    scenario, controller, controller_name, wind_name, final_wp, mission = _sim_setup(args)
    log.info("flying %s to %s for %.1f s (wind %s)", controller_name, final_wp, scenario.duration_s, wind_name)
    result = fly(controller, scenario, path="reference" if getattr(args, "reference", False) else None)
    metrics = flight_metrics(result.record, settle_time_s=args.settle_time)
    metrics["diverged"] = result.diverged
    metrics["status"] = result.status.value
    if result.reason:
        metrics["reason"] = result.reason
    metrics["controller"] = controller_name
    metrics["wind"] = wind_name
    metrics["waypoint_m"] = final_wp
    metrics["dt_s"] = args.dt
    metrics["integration"] = scenario.integration
    if mission is not None:
        metrics["mission"] = mission.name
        metrics["mission_file"] = mission.source
    if scenario.trajectory is not None:
        metrics["trajectory"] = _trajectory_summary(result.record, mission)

    _write_sim_outputs(args, result.record, metrics)
    return 0


def _trajectory_summary(record, mission) -> dict:
    """summary.json's / metrics.json's ``trajectory``: its kind and window, RMS / max error and lag
    over it (``mavquad.metrics.trajectory_metrics``)."""
    from mavquad.metrics import trajectory_metrics

    sched = mission.trajectory.scheduled()
    out = {"kind": mission.trajectory.kind, "start_s": sched.start_s, "end_s": sched.end_s}
    out.update({k: _json_safe(v) for k, v in trajectory_metrics(record, sched.start_s, sched.end_s).items()})
    return out


def _fmt(v, unit: str = "", scale: float = 1.0, nd: int = 3) -> str:
    return "n/a" if v is None else f"{v * scale:.{nd}f}{unit}"


def _print_summary(m: dict, out: Optional[Path]) -> None:
    status = "DIVERGED: " + m.get("reason", "") if m["diverged"] else "completed"
    print(f"{m['controller']} to {m['waypoint_m']} (wind {m['wind']}): {status}")
    print(f"  final error      {_fmt(m['final_error_m'], ' m', nd=4)}")
    w0, w1 = m["settle_window_s"]
    print(f"  max deviation    {_fmt(m['max_deviation_m'], ' m', nd=4)}  (t in [{w0:.1f}, {w1:.1f}] s)")
    axis = m.get("max_deviation_axis_m")
    if axis:
        print("    per axis       " + "  ".join(f"{n}={_fmt(v, ' m', nd=4)}" for n, v in zip("xyz", axis)))
    print(f"  rms error        {_fmt(m['rms_error_m'], ' m', nd=4)}")
    tr = m.get("trajectory")
    if tr:
        print(f"  {tr['kind']:<16} rms {_fmt(tr['rms_error_m'], ' m', nd=4)}, max {_fmt(tr['max_error_m'], ' m', nd=4)}, "
              f"lag {_fmt(tr['lag_s'], ' s', nd=3)} (t in [{tr['start_s']:g}, {tr['end_s']:g}] s)")
    print(f"  settling (5 cm)  {_fmt(m['settling_time_s'], ' s', nd=2)}")
    print(f"  max tilt         {_fmt(m['max_tilt_deg'], ' deg', nd=1)}")
    print(f"  chattering       {_fmt(m['chattering_n_per_s'], ' N/s', nd=2)}")
    if out is not None:
        print(f"  wrote {out}/ (record.csv, record.npz, metrics.json, figures)")


def _add_study_parser(sub) -> None:
    study = sub.add_parser(
        "study", help="studies of the thesis designs (basin: Designs II/III from random coefficient sets)",
        description="Studies of the thesis designs on the batch simulator (studies/basin.py).")
    studies = study.add_subparsers(dest="study", required=True, metavar="STUDY")
    basin = studies.add_parser(
        "basin", help="basin of attraction: random initial coefficient sets, with and without adaptation",
        description="Draw N initial coefficient sets (Cx, Cy) from --distribution, fly each with the design's "
                    "adaptation and with it frozen at 0 (the fixed PD of the initial set) on the batch simulator, "
                    "and report, per class of initial set (initially Hurwitz, correct signs but not Hurwitz, "
                    "wrong signs) and in total, how many converge, oscillate or diverge (docs/design2_3.md).")
    basin.add_argument("--design", type=int, required=True, metavar="2|3", help="Design II or Design III")
    basin.add_argument("--samples", type=int, required=True, metavar="N", help="number of coefficient sets")
    basin.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    basin.add_argument("--duration", type=_positive, default=None, metavar="S",
                       help="flight time [s] (default: the thesis's, 60)")
    basin.add_argument("--settle-window", type=_positive, default=10.0, metavar="S",
                       help="converged = within 2 cm over the last S seconds (default 10)")
    basin.add_argument("--distribution", choices=("thesis", "wide"), default="thesis",
                       help="thesis (default): sets like the thesis's own (|C_i| in 0.3..3, 1 in 6 with wrong signs, "
                            "gamma drawn around spec §10); wide: |C_i| in 0.25..4, C1 and C2 each wrong with "
                            "probability 0.25, gamma fixed (docs/design2_3.md)")
    basin.add_argument("--integration", choices=("both", "continuous", "sampled"), default="both",
                       help="both (default): continuous (the controller at every RK4 stage, as the thesis simulated "
                            "it) and sampled (every 1 ms, zero-order hold); or one of them")
    basin.add_argument("--out", type=Path, default=None, metavar="DIR", help="write basin.json and basin.png here")
    basin.add_argument("--json", action="store_true", help="print the result as one JSON object")
    basin.add_argument("--workers", type=int, default=None, metavar="N",
                       help="local worker processes (needs dask[distributed]; default: in this process)")
    _add_scheduler_option(basin, "--workers")
    basin.add_argument("--batch-size", type=int, default=None, metavar="N",
                       help="samples per task (default 1000); the result does not depend on it")
    basin.set_defaults(func=cmd_study)


def _add_scheduler_option(parser: argparse.ArgumentParser, local_option: str) -> None:
    """``--scheduler``: the same command on an existing Dask cluster (studies/cluster.py)."""
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                        help=f"run the tasks on the Dask cluster of this scheduler instead of here (excludes "
                             f"{local_option}; its workers need mavquad installed; docs/scaling.md)")


def cmd_study(args: argparse.Namespace) -> int:
    from studies.basin import basin_study, summary_text, write_outputs

    if args.study != "basin":
        raise ValueError(f"unknown study {args.study!r}")
    if args.design not in (2, 3):
        raise ValueError(f"--design must be 2 or 3, got {args.design}")
    if args.samples <= 0:
        raise ValueError(f"--samples must be >= 1, got {args.samples}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.batch_size is not None and args.batch_size < 1:
        raise ValueError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.workers is not None and args.scheduler is not None:
        raise ValueError("--workers and --scheduler exclude each other (the cluster has its own workers)")
    where = {} if args.batch_size is None else {"batch_size": args.batch_size}
    result = basin_study(args.design, args.samples, seed=args.seed, duration_s=args.duration,
                         settle_window_s=args.settle_window, distribution=args.distribution,
                         integration=args.integration, workers=args.workers, scheduler=args.scheduler, **where)
    if args.out is not None:
        write_outputs(result, args.out)
    if args.json:
        print(json.dumps(result))
    else:
        print(summary_text(result))
        if args.out is not None:
            print(f"  wrote {args.out}/ (basin.json, basin.png)")
    return 0


def _add_tune_parser(sub) -> None:
    tune = sub.add_parser(
        "tune", help="tune a controller's position gains by Bayesian optimisation (Optuna; the [tune] extra)",
        description="Search the mission's controller's principal position gains (x/y and z, log scale; "
                    "studies/tune.py SEARCH_SPACES) with Optuna's seeded multivariate TPE: each trial flies the "
                    "mission with the candidate gains on the scenarios (default D1-0 and D1-II) and minimises the "
                    "sum of the per-axis max deviations in the wind scenario under the constraints of "
                    "docs/design1.md (every run completes, no-wind final error < 2 cm, tilt <= 35 deg, a chattering "
                    "bound; directly peak |F_i| <= 20 N). Writes DIR/best.toml (the mission with the best "
                    "feasible gains), report.md, report.json, history.png and importance.png.")
    tune.add_argument("mission", type=Path, help="mission file (TOML) whose controller (pid, smc, hosmc, adaptive_pd) is tuned, "
                                                 "e.g. missions/thesis/hosmc_wind_case2.toml")
    tune.add_argument("--trials", type=int, required=True, metavar="N",
                      help="trials the study holds when done; with --storage a resumed study runs only the "
                           "missing ones")
    tune.add_argument("--out", type=Path, required=True, metavar="DIR", help="write best.toml and the report here")
    tune.add_argument("--via", choices=("direct", "sitl"), default="direct",
                      help="direct (default): in-process on the thesis physics (ideal actuators, as the mission "
                           "says); sitl: every candidate through MAVLink on the built-in SITL in lockstep, as "
                           "`mavquad fly` (the mission's interface, takeoff first)")
    tune.add_argument("--scenario", action="append", default=None, metavar="WIND:SECONDS",
                      help="a scenario each candidate flies: the mission with WIND (none, case1, case2, or dryden: "
                           "the mission's own [wind] table, steady + seeded Dryden turbulence) for SECONDS; repeat it. Default none:15, case1:60 and case2:60 (D1-0, D1-I, D1-II); --via sitl: none:15 "
                           "and case2:60")
    tune.add_argument("--integration", choices=("both", "sampled", "continuous"), default=None,
                      help="direct candidates: fly each scenario sampled at the mission's rate, in continuous time "
                           "(the thesis's simulation, reproduce's verdict) or both, every limit on every run "
                           "(default both; --via sitl is always sampled)")
    tune.add_argument("--settle-time", type=_finite, default=10.0, metavar="S",
                      help="max deviation and chattering over t >= S [s] (default 10, as the thesis spec)")
    tune.add_argument("--storage", default=None, metavar="URL",
                      help="keep the study in this database and resume it: sqlite:///PATH (default: in memory)")
    tune.add_argument("--study-name", default=None, metavar="NAME", help="default <mission name>-<via>")
    tune.add_argument("--seed", type=int, default=0, help="the sampler's seed (default 0)")
    tune.add_argument("--jobs", type=int, default=1, metavar="N",
                      help="candidates flown in parallel on a local Dask cluster of N worker processes "
                           "(default 1: in this process; the [cluster] extra)")
    _add_scheduler_option(tune, "--jobs")
    tune.add_argument("--batch", type=int, default=None, metavar="K",
                      help="trials asked before their results are told (default: --jobs). The trials are a "
                           "function of --seed, --batch and the scenarios, not of --jobs")
    tune.add_argument("--json", action="store_true", help="print the report (report.json) as one JSON object")
    tune.set_defaults(func=cmd_tune)


def cmd_tune(args: argparse.Namespace) -> int:
    from studies import tune

    if args.trials < 1:
        raise ValueError(f"--trials must be >= 1, got {args.trials}")
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    if args.jobs > 1 and args.scheduler is not None:
        raise ValueError("--jobs and --scheduler exclude each other (the cluster has its own workers)")
    batch = args.jobs if args.batch is None else args.batch
    if batch < 1:
        raise ValueError(f"--batch must be >= 1, got {batch}")
    tune._require_optuna()
    from mavquad.mission import load_mission
    from mavquad.progress import bar

    mission = load_mission(args.mission)  # a malformed mission: its one-line MissionError first
    if mission.controller.name not in tune.SEARCH_SPACES:
        raise ValueError(f"{args.mission}: controller {mission.controller.name!r} has no search space; "
                         f"tune takes {', '.join(tune.SEARCH_SPACES)}")
    scenarios = [tune.parse_scenario(s) for s in args.scenario] if args.scenario else None
    tune.check_storage(args.storage)

    def on_trial(trial, res):
        obj = res["objective_m"]
        log.info("trial %d: %s objective %s cm %s", trial.number, "feasible" if res["feasible"] else "infeasible",
                 "–" if obj is None else f"{100 * obj:.3f}", {k: round(v, 3) for k, v in trial.params.items()})

    def progress(it, total):
        return bar(it, total=total, desc=f"tune {mission.name}", unit="trial")

    from studies.cluster import task_map

    with task_map(scheduler=args.scheduler, workers=None if args.scheduler else args.jobs) as map_fn:
        study = tune.run_study(args.mission, args.trials, via=args.via, scenarios=scenarios, storage=args.storage,
                               study_name=args.study_name, seed=args.seed, batch=batch, map_fn=map_fn,
                               settle_time_s=args.settle_time, progress=progress, on_trial=on_trial,
                               integration=args.integration)
    s = tune.write_report(study, args.mission, args.out)
    if args.json:
        print(json.dumps(s))
        return 0
    b = s["best"]
    print(f"{s['study_name']}: {s['trials']} trials, {s['feasible']} feasible")
    if b is None:
        print("  no feasible trial: best.toml not written")
    else:
        print(f"  best: trial {b['number']}, objective {100 * b['objective_m']:.3f} cm "
              "(sum of the per-axis max deviations in the wind scenario)")
        for k, v in b["gains"].items():
            print(f"    {k} = " + (f"[{', '.join(f'{x:.4g}' for x in v)}]" if isinstance(v, list) else f"{v:.4g}"))
    print(f"  {s['importance_note']}")
    print(f"  wrote {args.out}/ ({', '.join(Path(p).name for p in s['written'])})")
    return 0


def _add_arena_parser(sub) -> None:
    arena = sub.add_parser(
        "arena", help="every controller against the autopilot's own on the same tasks, judged on the truth",
        description="Fly an arena file's matrix of controllers x tasks one cell after the other (each a mavquad "
                    "fly: take-off, the task, Hold, land), against the built-in SITL in lockstep (default) or one "
                    "autopilot (--connect). A cell already flown in --out is not flown again. Writes arena.json, "
                    "arena.md (one table: true RMS / max error, setpoint rate, outcome; the ratio of the best thesis "
                    "controller to the autopilot's own per task), cells/CONTROLLER/TASK/ (tlog, summary.json, the "
                    "cell's mission) and overlay_TASK.png. The format: studies/arena.py; shipped: missions/arena/.")
    arena.add_argument("arena", type=Path, help="arena file (TOML), e.g. missions/arena/sitl_arena.toml")
    arena.add_argument("--out", type=Path, default=None, metavar="DIR", help="default runs/arena-<name>")
    arena.add_argument("--connect", metavar="URL", default=None,
                       help="fly every cell on this autopilot (default: the built-in SITL, in lockstep)")
    arena.add_argument("--allow-param-change", action="store_true",
                       help="passed to every cell's mavquad fly (ArduPilot's GUID_OPTIONS, simulator wind, ...)")
    arena.add_argument("--controllers", default=None, metavar="A,B", help="only these rows")
    arena.add_argument("--tasks", default=None, metavar="X,Y", help="only these columns")
    arena.add_argument("--json", action="store_true", help="print arena.json on stdout")
    arena.set_defaults(func=cmd_arena)


def cmd_arena(args: argparse.Namespace) -> int:
    from studies.arena import load_arena, run_arena, write_outputs

    from mavquad.progress import bar

    arena = load_arena(args.arena)
    out: Path = args.out if args.out is not None else Path("runs") / f"arena-{arena.name}"
    extra = []
    if args.connect:
        extra += ["--connect", args.connect]
    if args.allow_param_change:
        extra.append("--allow-param-change")

    def fly(mission: Path, cell_out: Path, fly_args: list) -> int:
        # one mavquad fly in this process, quiet, no figures (the arena draws its own); what it
        # prints goes to the cell's fly.log, so stdout stays the arena's
        import contextlib

        with open(cell_out / "fly.log", "w") as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
            return main(["fly", str(mission), "--out", str(cell_out), "--quiet", "--no-figures", *fly_args])

    split = (lambda v: [x for x in v.split(",") if x] if v else None)
    cells_total = len(split(args.controllers) or arena.controllers) * len(split(args.tasks) or arena.tasks)
    progress_bar = bar(range(cells_total), total=cells_total, desc=f"arena {arena.name}", unit="cell")

    def progress(i, n, label):
        next(progress_bar, None)
        if not args.quiet and not args.json:
            print(f"mavquad arena: cell {i + 1}/{n}: {label}", file=sys.stderr, flush=True)

    started = time.monotonic()
    result = run_arena(arena, out, fly, tuple(extra), controllers=split(args.controllers), tasks=split(args.tasks),
                       progress=progress)
    wall_s = time.monotonic() - started
    header = f"`mavquad arena {args.arena}" + (f" --connect {args.connect}" if args.connect else "") + \
        f"`, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}: {len(result.cells)} cells, " \
        f"{wall_s:.0f} s wall for the cells flown in this run."
    write_outputs(result, out, header)
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        print((out / "arena.md").read_text())
        print(f"wrote {out}/ (arena.json, arena.md, overlay_*.png, cells/)")
    return 0


def _add_schema_parser(sub) -> None:
    schema = sub.add_parser(
        "schema", help="the mission file's JSON Schema (for editors and other tools)",
        description="Print the JSON Schema (draft 2020-12) of a mission file, from the same models that "
                    "validate missions (mavquad/mission.py): every table and key with its type, unit, bounds, "
                    "default and meaning; unknown keys refused. Shipped as mavquad/schemas/mission.schema.json; "
                    "a mission whose first line is '#:schema PATH' gets completion and errors as you type in "
                    "editors that read it (Taplo, VS Code's Even Better TOML).")
    schema.add_argument("--out", type=Path, default=None, metavar="FILE", help="write it here instead of stdout")
    schema.set_defaults(func=cmd_schema)


def cmd_schema(args: argparse.Namespace) -> int:
    from mavquad.mission import mission_schema_text

    text = mission_schema_text()
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verbose and args.quiet:
        parser.error("--verbose and --quiet exclude each other")
    from mavquad.progress import set_quiet

    set_quiet(args.quiet)
    level = logging.INFO if args.verbose else logging.ERROR if args.quiet else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if argv is None and args.func is cmd_fly and args.connect is None:
        # The process's own command is one flight on the built-in SITL: its kernels as plain
        # Python (91 instead of 213 MB; mavquad._jit.prefer_python_for_one_flight). A caller of
        # main([...]) in process (the arena, tests) keeps what its process chose.
        from mavquad import _jit

        _jit.prefer_python_for_one_flight()
    if argv is None and args.func is cmd_fly:
        # the process is this one flight: its figures are drawn after an exec, by an image that
        # holds nothing of the flight (mavquad._figures_process: peak RSS)
        args.figures_after_exec = True
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:
        print(f"mavquad: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mavquad: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
