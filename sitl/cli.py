"""Command line of the built-in SITL: ``mavquad sitl`` and ``python -m sitl`` (same options)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import sys
import threading
from typing import Optional, Sequence

from mavquad.argtypes import finite as _finite, nonnegative as _nonneg, positive as _positive

log = logging.getLogger("sitl")


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1..65535, got {v}")
    return v


def _host_port(text: str) -> tuple:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, _port(port)


def _param(text: str) -> tuple:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name.strip().upper(), _finite(value)


def signing_key(text: str) -> bytes:
    """64 hex digits are the key itself; anything else is a passphrase hashed with SHA-256
    (as MAVProxy's ``signing setup`` does): ``mavquad.link.signing``, shared with ``mavquad fly
    --signing-key-file``."""
    from mavquad.link.signing import parse_signing_key

    try:
        return parse_signing_key(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("links (defaults as PX4 SITL: offboard 14580->14540, GCS 18570->14550)")
    g.add_argument("--instance", type=int, default=0, metavar="N",
                   help="PX4 multi-vehicle instance: ports +N, system id 1+N (default 0)")
    g.add_argument("--host", default="127.0.0.1", help="address to bind and send to (default 127.0.0.1)")
    g.add_argument("--offboard-port", type=_port, default=None, metavar="PORT",
                   help="local UDP port of the offboard/API link (default 14580+N)")
    g.add_argument("--offboard-remote", type=_host_port, default=None, metavar="HOST:PORT",
                   help="where the offboard link sends until a peer talks to it (default HOST:14540+N)")
    g.add_argument("--gcs-port", type=_port, default=None, metavar="PORT", help="local UDP port of the GCS link (18570+N)")
    g.add_argument("--gcs-remote", type=_host_port, default=None, metavar="HOST:PORT",
                   help="where the GCS link sends (default HOST:14550)")
    g.add_argument("--no-gcs", action="store_true", help="no GCS link")
    g.add_argument("--tcp-port", type=_port, default=None, metavar="PORT",
                   help="also listen for MAVLink over TCP on this port (onboard stream set)")
    g.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default 1+N)")
    g.add_argument("--signing-key", type=signing_key, default=None, metavar="KEY",
                   help="MAVLink 2 signing: sign everything and reject unsigned input (64 hex digits, "
                        "or a passphrase hashed with SHA-256). Off by default: MAVSDK cannot sign")

    c = p.add_argument_group("clock")
    c.add_argument("--speedup", type=_positive, default=1.0, help="realtime clock times this factor (default 1)")
    c.add_argument("--lockstep", action="store_true",
                   help="advance only per setpoint received (the mavquad bridge's deterministic mode)")
    c.add_argument("--lockstep-step-ms", type=_positive, default=4.0,
                   help="simulation time per setpoint in lockstep [ms] (default 4 = 250 Hz)")
    c.add_argument("--lockstep-idle-step-ms", type=_positive, default=None, metavar="MS",
                   help="lockstep: simulation time per setpoint while the vehicle is not in OFFBOARD (take-off, "
                        "hold, landing: the autopilot flies, the client only watches) [ms] (default: the step)")
    c.add_argument("--duration", type=_positive, default=None, metavar="S",
                   help="stop after this much simulation time [s] (default: run until Ctrl-C)")

    w = p.add_argument_group("world")
    w.add_argument("--home", nargs=3, type=_finite, metavar=("LAT", "LON", "ALT"), default=None,
                   help="home position [deg, deg, m AMSL] (default PX4's 47.397742 8.545594 488)")
    w.add_argument("--home-local-ned", nargs=3, type=_finite, metavar=("N", "E", "D"), default=None,
                   help="home in the local NED frame the vehicle reports [m] (default 0 0 1.3: as on a real "
                        "PX4, the local origin lies above the ground, so the ground reads z = +1.3)")
    w.add_argument("--ready-delay", type=_nonneg, default=None, metavar="S",
                   help="vehicle seconds from boot until arming is accepted (default 5; a real PX4 SIH "
                        "boot takes ~37 s). Before: arming TEMPORARILY_REJECTED with PX4's reason")
    w.add_argument("--wind", choices=("none", "case1", "case2", "constant", "gust", "dryden"), default="none",
                   help="disturbance model (thesis cases I/II, constant or step gust force, or dryden: a steady "
                        "wind + MIL-F-8785C turbulence, a mission's [wind])")
    w.add_argument("--wind-speed", type=_nonneg, default=5.0, metavar="M/S", help="--wind dryden: mean wind (default 5)")
    w.add_argument("--wind-from", type=_nonneg, default=270.0, metavar="DEG",
                   help="--wind dryden: compass direction it blows from (default 270, from the west)")
    w.add_argument("--turbulence", choices=("none", "light", "moderate", "severe"), default="light",
                   help="--wind dryden: MIL-F-8785C intensity (default light; gusts seeded by --seed)")
    w.add_argument("--wind-force", nargs=3, type=_finite, metavar=("FX", "FY", "FZ"), default=None,
                   help="force for --wind constant/gust, world ENU [N]")
    w.add_argument("--wind-start", type=_nonneg, default=0.0, metavar="S", help="wind start time [s]")
    w.add_argument("--gust-duration", type=_positive, default=1.0, metavar="S", help="gust length [s]")
    w.add_argument("--noise-position", type=_nonneg, default=0.0, metavar="M", help="position noise sigma [m]")
    w.add_argument("--noise-velocity", type=_nonneg, default=0.0, metavar="M/S", help="velocity noise sigma")
    w.add_argument("--noise-attitude", type=_nonneg, default=0.0, metavar="DEG", help="attitude noise sigma [deg]")
    w.add_argument("--noise-gyro", type=_nonneg, default=0.0, metavar="DEG/S", help="gyro noise sigma [deg/s]")
    w.add_argument("--noise-accel", type=_nonneg, default=0.0, metavar="M/S2", help="accelerometer noise sigma")
    w.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    w.add_argument("--estimator-drift", choices=("none", "px4_sih_gnss"), default="none",
                   help="the estimate's slow position wander: none (the estimate is the truth, default) or "
                        "px4_sih_gnss (a GNSS-aided EKF's, fitted to real PX4 SIH); HIL_STATE_QUATERNION gives the truth")
    w.add_argument("--latency-ms", type=_nonneg, default=0.0, help="delay of everything the vehicle sends [ms]")
    w.add_argument("--motor-time-constant", type=_nonneg, default=None, metavar="S",
                   help="rotor-speed lag [s] (default 0.02)")
    w.add_argument("--thrust-to-weight", type=_positive, default=None,
                   help="motor limit as total max thrust / weight (default 2)")
    w.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter at start (repeatable), e.g. COM_OF_LOSS_T=2")


def build(args):
    """(SitlVehicle, SitlConfig) from parsed arguments; ValueError with a clear message on bad input."""
    from sitl.px4.parameters import default_store
    from sitl.mavlink.main import LinkConfig, SitlConfig
    from sitl.vehicle import DEFAULT_HOME, ESTIMATOR_DRIFTS, SITL_QUADROTOR, SensorNoise, SitlVehicle
    from sitl.world.wind import make_wind

    n = args.instance
    if not 0 <= n <= 200:
        raise ValueError(f"--instance must be 0..200, got {n}")
    host = args.host
    links = [LinkConfig("offboard", (host, args.offboard_port or 14580 + n),
                        args.offboard_remote or (host, 14540 + n), "onboard")]
    if not args.no_gcs:
        links.append(LinkConfig("gcs", (host, args.gcs_port or 18570 + n), args.gcs_remote or (host, 14550), "normal"))
    if args.tcp_port is not None:
        links.append(LinkConfig("tcp", (host, args.tcp_port), None, "onboard", "tcp"))
    ports = [lc.local for lc in links]
    if len(set(ports)) != len(ports):
        raise ValueError(f"two links on the same port: {ports}")

    vehicle = SITL_QUADROTOR
    if args.motor_time_constant is not None:
        vehicle = dataclasses.replace(vehicle, motor_time_constant_s=args.motor_time_constant)
    if args.thrust_to_weight is not None:
        vehicle = dataclasses.replace(vehicle, thrust_to_weight=args.thrust_to_weight)

    wind_kw = {}
    if args.wind in ("constant", "gust"):
        if args.wind_force is None:
            raise ValueError(f"--wind {args.wind} needs --wind-force FX FY FZ")
        wind_kw["force"] = tuple(args.wind_force)
    if args.wind in ("gust", "case1", "case2"):
        wind_kw["start_s"] = args.wind_start
    if args.wind == "gust":
        wind_kw["duration_s"] = args.gust_duration
    if args.wind == "dryden":
        from mavquad.atmosphere import TURBULENCE_W20_M_S

        if args.turbulence != "none" and not args.wind_speed > 0:
            raise ValueError("--turbulence needs a mean wind to carry it past the vehicle: --wind-speed > 0")
        wind_kw.update(speed_m_s=args.wind_speed, from_deg=args.wind_from % 360.0,
                       w20_m_s=TURBULENCE_W20_M_S[args.turbulence], seed=args.seed, start_s=args.wind_start)
    wind = make_wind(args.wind, vehicle, **wind_kw)

    params = default_store()
    sysid = args.sysid if args.sysid is not None else 1 + n
    for name, value in [("MAV_SYS_ID", sysid)] + list(args.param):
        why = params.set(name, value)
        if why:
            raise ValueError(f"--param {name}: {why}")
    noise = SensorNoise(args.noise_position, args.noise_velocity, math.radians(args.noise_attitude),
                        math.radians(args.noise_gyro), args.noise_accel, args.seed)
    home = tuple(args.home) if args.home else DEFAULT_HOME
    if not (-90 <= home[0] <= 90 and -180 <= home[1] <= 180):
        raise ValueError(f"--home latitude/longitude out of range: {home[0]}, {home[1]}")
    boot = {}
    if args.ready_delay is not None:
        boot["ready_delay_s"] = args.ready_delay
    if args.home_local_ned is not None:
        boot["home_local_ned_m"] = tuple(args.home_local_ned)
    config = SitlConfig(links=links, system_id=int(params["MAV_SYS_ID"]),
                        clock="lockstep" if args.lockstep else "realtime", speedup=args.speedup,
                        lockstep_step_s=args.lockstep_step_ms / 1000.0,
                        lockstep_idle_step_s=None if args.lockstep_idle_step_ms is None else args.lockstep_idle_step_ms / 1000.0,
                        latency_s=args.latency_ms / 1000.0,
                        signing_key=args.signing_key, **boot)
    drift = dataclasses.replace(ESTIMATOR_DRIFTS[args.estimator_drift], seed=args.seed)
    sim = SitlVehicle(vehicle, params, wind=wind, noise=noise, home=home, home_local_ned=config.home_local_ned_m,
                      ready_delay_s=config.ready_delay_s, estimator_drift=drift)
    return sim, config


def run(args) -> int:
    """Run the SITL in the foreground until Ctrl-C / SIGTERM / --duration; returns an exit code."""
    from sitl.mavlink.main import SitlServer

    try:
        sim, config = build(args)
        server = SitlServer(sim, config)
        server.bind()
    except (ValueError, OSError) as e:
        print(f"mavquad sitl: error: {e}", file=sys.stderr)
        return 2
    from sitl.vehicle import watch_compiles

    # every kernel is compiled by now (sitl.vehicle.warm_kernels, before the first heartbeat): one
    # compiled later stalls the vehicle's stream, and is said
    watch_compiles(lambda name: log.warning("numba compiled %s while the SITL runs: its stream stalls meanwhile",
                                            name))
    names = ", ".join(f"{lc.name} {lc.kind} {lc.local[0]}:{lc.local[1]}"
                      + (f" -> {lc.remote[0]}:{lc.remote[1]}" if lc.remote else "") for lc in config.links)
    clock = "lockstep" if config.clock == "lockstep" else f"realtime x{config.speedup:g}"
    hx, hy, hz = config.home_local_ned_m
    print(f"mavquad SITL: PX4-like quadrotor, system {config.system_id}, {clock}; {names}; arming accepted "
          f"{config.ready_delay_s:g} s after boot; home at local NED ({hx:g}, {hy:g}, {hz:g}) m", flush=True)

    done = threading.Event()

    def on_signal(signum, frame):
        done.set()
        server._stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    thread = threading.Thread(target=server._run_guarded, name="sitl", daemon=True)
    server._thread = thread
    thread.start()
    try:
        while thread.is_alive():
            if args.duration is not None and sim.t_s >= args.duration:
                break
            done.wait(0.1)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        try:
            server.stop()
        except RuntimeError as e:
            print(f"mavquad sitl: error: {e}", file=sys.stderr)
            return 1
    st = server.stats
    print(f"mavquad SITL stopped at t={sim.t_s:.1f} s: rx {st['rx_packets']} packets, "
          f"{st['bad_crc'] + st['bad_data'] + st['unknown_message']} malformed, "
          f"{st['unsigned_rejected']} unsigned rejected, {st['setpoints_rejected']} setpoints rejected", flush=True)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl", description="The built-in PX4-like SITL quadrotor.")
    p.add_argument("-v", "--verbose", action="store_true")
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    return run(args)
