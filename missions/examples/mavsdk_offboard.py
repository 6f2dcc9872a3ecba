#!/usr/bin/env python3
"""Fly PX4 offboard control with MAVSDK-Python 4.x — a plain user script, nothing mavquad-specific.

What it does: connect, wait until the vehicle is healthy (global position, home position,
armable), print who it is and its flight mode, arm, take off (PX4 AUTO.TAKEOFF to
MIS_TAKEOFF_ALT), hold, start offboard (one setpoint first, as MAVSDK requires), then fly

1. ``set_attitude``: roll +10 deg, then -10 deg (brakes the sideways drift), then level;
2. ``set_attitude_rate``: yaw at 30 deg/s for 3 s;
3. ``set_position_ned``: go to 2 m north, 1 m east, 3 m up (NED down = -3) on the heading the
   yaw left it at, and wait to arrive;

then stop offboard (Hold), land and wait for the automatic disarm. At the end it prints a JSON
summary of what it measured to stdout (progress goes to stderr); exit code 0 if every step
completed, 1 with ``mavsdk_offboard: error: ...`` on stderr (and ``"ok": false`` in the JSON) if not.

Needs the native MAVSDK-Python 4.x (``pip install "mavsdk>=4,<5"``; no mavsdk_server, no gRPC).

Against the built-in SITL (PX4 SITL's ports: it sends to 127.0.0.1:14540)::

    mavquad sitl                 # terminal 1 (or: python -m sitl)
    python missions/examples/mavsdk_offboard.py      # terminal 2

Against a real PX4 SITL (``make px4_sitl gz_x500``) the same command works unchanged. Against a
real vehicle use its link, e.g. ``--url serial:///dev/ttyACM0:57600`` or
``--url udpin://0.0.0.0:14550`` — and only outdoors with room: it flies about 5 m sideways
and 3 m up, with no obstacle checks.

Timed phases are measured on the vehicle's clock (ATTITUDE time_boot_ms), so the script flies
the same manoeuvre against a SITL run with ``--speedup``.

Altitudes (the take-off check, the reported heights) are relative to home, MAVSDK's
``position().relative_altitude_m`` (GLOBAL_POSITION_INT.relative_alt), never ``-down_m``: PX4's
local NED origin is not home (on a real PX4 it lay 1.1-1.4 m above the ground). The
``set_position_ned`` target is a local NED position, as PX4 takes it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time

try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
    from mavsdk.asyncio.plugins.info import InfoAsync, InfoError
    from mavsdk.asyncio.plugins.offboard import (Attitude, AttitudeRate, OffboardAsync, OffboardError,
                                                 PositionNedYaw)
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
except ImportError as e:  # pragma: no cover - depends on the environment
    sys.exit(f"mavsdk_offboard: error: needs MAVSDK-Python 4.x (pip install 'mavsdk>=4,<5'): {e}")

ROLL_DEG = 10.0  # set_attitude roll command
ROLL_PHASE_S = 1.5  # per roll direction
YAW_RATE_DEG_S = 30.0  # set_attitude_rate yaw-rate command
YAW_PHASE_S = 3.0
HOVER_THRUST = 0.5  # PX4 MPC_THR_HOVER default; set_attitude thrust is normalised 0..1
TARGET_NED = (2.0, 1.0, -3.0)  # set_position_ned target [m], down negative = up
ARRIVE_RADIUS_M = 0.3
ARRIVE_SPEED_M_S = 0.1


class Failure(Exception):
    """A step did not complete; the message says which and why."""


def log(msg: str) -> None:
    print(f"-- {msg}", file=sys.stderr, flush=True)


def wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


class State:
    """Latest telemetry, kept up to date by subscription tasks (MAVSDK's usual pattern)."""

    def __init__(self) -> None:
        self.attitude = None  # EulerAngle
        self.pv = None  # PositionVelocityNed
        self.position = None  # Position: relative_altitude_m is the height above home
        self.armed = None
        self.flight_mode = None
        self.landed_state = None
        self.in_air = None
        self.health = None
        self.texts: list[str] = []
        self.att_log: list[tuple[float, float, float, float]] = []  # (t_vehicle_s, roll, pitch, yaw) deg
        self.recording = False
        self.last_rx = None  # time.monotonic() of the last attitude message

    def describe(self) -> str:
        """The last known state, for error messages."""
        if self.last_rx is None:
            return "no telemetry received"
        quiet = time.monotonic() - self.last_rx
        if quiet > 2.0:
            return f"no telemetry for {quiet:.1f} s: connection lost?"
        mode = self.flight_mode.name if self.flight_mode is not None else None
        landed = self.landed_state.name if self.landed_state is not None else None
        ned = ", ".join(f"{x:.2f}" for x in self.ned) if self.pv else None
        return f"mode {mode}, {landed}, armed {self.armed}, NED ({ned}) m"

    @property
    def vehicle_t(self) -> float:
        """Vehicle time [s] from the last ATTITUDE (time_boot_ms)."""
        return self.attitude.timestamp_us / 1e6 if self.attitude else 0.0

    @property
    def ned(self) -> tuple:
        p = self.pv.position
        return (p.north_m, p.east_m, p.down_m)

    @property
    def height(self) -> float:
        """Height above home [m]."""
        return self.position.relative_altitude_m

    @property
    def speed(self) -> float:
        v = self.pv.velocity
        return math.sqrt(v.north_m_s ** 2 + v.east_m_s ** 2 + v.down_m_s ** 2)


async def follow(state: State, telemetry: TelemetryAsync) -> list:
    """Start the subscription tasks; returns them (cancel them at the end)."""

    async def attitude():
        async for a in telemetry.subscribe_attitude_euler():
            state.attitude = a
            state.last_rx = time.monotonic()
            if state.recording:
                state.att_log.append((a.timestamp_us / 1e6, a.roll_deg, a.pitch_deg, a.yaw_deg))

    async def keep(name, gen):
        async for v in gen:
            setattr(state, name, v)

    async def texts():
        async for t in telemetry.subscribe_status_text():
            state.texts.append(t.text)
            log(f"vehicle says: {t.text}")

    coros = [attitude(), keep("pv", telemetry.subscribe_position_velocity_ned()),
             keep("position", telemetry.subscribe_position()),
             keep("armed", telemetry.subscribe_armed()), keep("flight_mode", telemetry.subscribe_flight_mode()),
             keep("landed_state", telemetry.subscribe_landed_state()), keep("in_air", telemetry.subscribe_in_air()),
             keep("health", telemetry.subscribe_health()), texts()]
    return [asyncio.create_task(c) for c in coros]


async def wait_until(pred, timeout: float, what: str, state: State | None = None, period: float = 0.02):
    """Poll ``pred()`` until true; Failure after ``timeout`` seconds (wall clock)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if pred():
                return
        except (AttributeError, TypeError):  # telemetry not there yet
            pass
        if time.monotonic() > deadline:
            raise Failure(f"timed out after {timeout:g} s waiting for {what}"
                          + (f" ({state.describe()})" if state else ""))
        await asyncio.sleep(period)


async def vehicle_sleep(state: State, seconds: float, timeout: float) -> None:
    """Sleep ``seconds`` of vehicle time (falls back to failing if the vehicle clock stops)."""
    t_end = state.vehicle_t + seconds
    await wait_until(lambda: state.vehicle_t >= t_end, timeout + seconds, f"{seconds:g} s of vehicle time", state)


def yaw_rate_fit(samples) -> tuple:
    """Least-squares yaw rate [deg/s] of (t, yaw) samples with the yaw unwrapped; also the total change."""
    ts, ys = [], []
    prev = None
    for t, y in samples:
        if prev is not None:
            y = prev + wrap180(y - prev)
        ts.append(t)
        ys.append(y)
        prev = y
    n = len(ts)
    if n < 2:
        return math.nan, math.nan
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    rate = sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / den if den > 0 else math.nan
    return rate, ys[-1] - ys[0]


async def fly(args, summary: dict) -> None:
    timeout = args.timeout
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        log(f"connecting to {args.url}")
        await mavsdk.add_any_connection(args.url)
        system = await mavsdk.first_autopilot(timeout_s=timeout)
        if system is None:
            raise Failure(f"no autopilot found on {args.url} within {timeout:g} s")
        action, offboard = ActionAsync(system), OffboardAsync(system)
        telemetry, info = TelemetryAsync(system), InfoAsync(system)
        state = State()
        tasks = await follow(state, telemetry)
        try:
            await mission(args, summary, system, action, offboard, telemetry, info, state)
        except Exception:
            await emergency_land(action, offboard, state, timeout)
            raise
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)


async def mission(args, summary, system, action, offboard, telemetry, info, state) -> None:
    timeout = args.timeout
    t_start = time.monotonic()

    def until(pred, what: str):
        return wait_until(pred, timeout, what, state)

    log("waiting for global position, home position and armable")
    await until(lambda: state.health.is_global_position_ok and state.health.is_home_position_ok
                and state.health.is_armable, "health (global position, home, armable)")
    await until(lambda: state.flight_mode is not None and state.attitude is not None
                and state.pv is not None and state.position is not None and state.landed_state is not None,
                "telemetry")

    # -- who is it
    summary["system_id"] = await system.get_system_id()
    summary["autopilot"] = (await system.autopilot_type()).name
    summary["vehicle_type"] = (await system.vehicle_type()).name
    try:
        v = await info.get_version()
        summary["flight_sw_version"] = f"{v.flight_sw_major}.{v.flight_sw_minor}.{v.flight_sw_patch}"
    except InfoError as e:  # AUTOPILOT_VERSION not (yet) received: not needed to fly
        summary["flight_sw_version"] = None
        log(f"no version information: {e}")
    home = await telemetry.home()
    summary["home"] = {"lat_deg": home.latitude_deg, "lon_deg": home.longitude_deg,
                       "alt_amsl_m": home.absolute_altitude_m}
    summary["boot_flight_mode"] = state.flight_mode.name
    summary["boot_landed_state"] = state.landed_state.name
    log(f"system {summary['system_id']}: {summary['autopilot']} {summary['vehicle_type']}, "
        f"version {summary['flight_sw_version']}, flight mode {state.flight_mode.name}, "
        f"{state.landed_state.name}, home {home.latitude_deg:.6f} {home.longitude_deg:.6f}")

    # -- arm and take off
    log("arming")
    # is_armable and PX4's own arming check are two reads of one state: just after a landing PX4
    # may refuse once ("height estimate not stable") although health said armable. Retry a
    # refusal for up to 10 s, as the bridge does.
    deadline = time.monotonic() + 10.0
    while True:
        try:
            await action.arm()
            break
        except ActionError as e:
            if time.monotonic() > deadline:
                raise
            log(f"arming refused ({e}); retrying")
            await asyncio.sleep(1.0)
    await until(lambda: state.armed, "armed")
    takeoff_alt = await action.get_takeoff_altitude()
    log(f"taking off to {takeoff_alt:.2f} m")
    t0 = time.monotonic()
    await action.takeoff()
    await until(lambda: state.height >= 0.95 * takeoff_alt, f"{0.95 * takeoff_alt:.2f} m above home")
    await until(lambda: state.landed_state == LandedState.IN_AIR, "landed state IN_AIR")
    await until(lambda: state.flight_mode == FlightMode.HOLD, "Hold after takeoff")
    summary["takeoff"] = {"target_alt_m": takeoff_alt, "alt_m": state.height, "time_s": time.monotonic() - t0,
                          "mode_after": state.flight_mode.name}

    # -- hold
    log("holding")
    await vehicle_sleep(state, 2.0, timeout)
    h0 = state.ned
    await vehicle_sleep(state, 1.0, timeout)
    h1 = state.ned
    summary["hold"] = {"alt_m": state.height, "drift_1s_m": math.dist(h0, h1), "flight_mode": state.flight_mode.name}

    # -- offboard: attitude
    yaw0 = state.attitude.yaw_deg
    thrust = HOVER_THRUST / math.cos(math.radians(ROLL_DEG))  # keeps the vertical thrust while tilted
    await offboard.set_attitude(Attitude(0.0, 0.0, yaw0, HOVER_THRUST))  # the setpoint MAVSDK requires first
    log("starting offboard")
    try:
        await offboard.start()
    except OffboardError as e:
        raise Failure(f"offboard start failed: {e}") from e
    await until(lambda: state.flight_mode == FlightMode.OFFBOARD, "flight mode OFFBOARD")

    log(f"set_attitude: roll {ROLL_DEG:+g} deg, then {-ROLL_DEG:+g} deg, then level")
    phases = {}
    alt_before = state.height
    for name, roll, th, dur in (("pos", ROLL_DEG, thrust, ROLL_PHASE_S), ("neg", -ROLL_DEG, thrust, ROLL_PHASE_S),
                                ("level", 0.0, HOVER_THRUST, 1.0)):
        state.att_log = []
        state.recording = True
        t_begin = state.vehicle_t
        await offboard.set_attitude(Attitude(roll, 0.0, yaw0, th))
        await vehicle_sleep(state, dur, timeout)
        state.recording = False
        settled = [s for s in state.att_log if s[0] >= t_begin + 0.5]  # after 0.5 s of response
        rolls = [s[1] for s in settled] or [math.nan]
        phases[name] = {"cmd_deg": roll, "mean_deg": sum(rolls) / len(rolls), "max_deg": max(rolls),
                        "min_deg": min(rolls), "samples": len(settled),
                        "max_abs_pitch_deg": max((abs(s[2]) for s in settled), default=math.nan),
                        "max_yaw_err_deg": max((abs(wrap180(s[3] - yaw0)) for s in settled), default=math.nan)}
    summary["set_attitude"] = {
        "roll_cmd_deg": ROLL_DEG, "thrust": thrust, "yaw_cmd_deg": yaw0,
        "max_roll_deg": phases["pos"]["max_deg"], "min_roll_deg": phases["neg"]["min_deg"],
        "roll_error_deg": max(abs(phases["pos"]["mean_deg"] - ROLL_DEG), abs(phases["neg"]["mean_deg"] + ROLL_DEG)),
        "alt_change_m": state.height - alt_before, "phases": phases}

    # -- offboard: body rates
    log(f"set_attitude_rate: yaw {YAW_RATE_DEG_S:g} deg/s for {YAW_PHASE_S:g} s")
    state.att_log = []
    state.recording = True
    t_begin = state.vehicle_t
    await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, YAW_RATE_DEG_S, HOVER_THRUST))
    await vehicle_sleep(state, YAW_PHASE_S, timeout)
    state.recording = False
    samples = [(s[0], s[3]) for s in state.att_log]
    settled = [(t, y) for t, y in samples if t >= t_begin + 0.5]
    rate, _ = yaw_rate_fit(settled)
    _, change = yaw_rate_fit(samples)
    summary["set_attitude_rate"] = {
        "yaw_rate_cmd_deg_s": YAW_RATE_DEG_S, "yaw_rate_deg_s": rate, "yaw_change_deg": change,
        "duration_s": samples[-1][0] - samples[0][0] if samples else math.nan,
        "max_abs_roll_deg": max((abs(s[1]) for s in state.att_log), default=math.nan),
        "max_abs_pitch_deg": max((abs(s[2]) for s in state.att_log), default=math.nan)}

    # -- offboard: position
    target = TARGET_NED
    log(f"set_position_ned: north {target[0]:g} m, east {target[1]:g} m, down {target[2]:g} m")
    t0v = state.vehicle_t
    # The heading the yaw left it at, not back to north: a 60-90 deg yaw step together with the
    # climb saturated PX4's mixer on SIH (two motors at their minimum for half a second, its thrust
    # cut) and the vehicle, 2.3 m up, fell to the ground and stayed there in OFFBOARD (2026-12-25).
    target_yaw_deg = state.attitude.yaw_deg
    await offboard.set_position_ned(PositionNedYaw(*target, target_yaw_deg))
    await until(lambda: math.dist(state.ned, target) < ARRIVE_RADIUS_M and state.speed < ARRIVE_SPEED_M_S,
                f"arrival within {ARRIVE_RADIUS_M} m of {target} below {ARRIVE_SPEED_M_S} m/s")
    arrive_s = state.vehicle_t - t0v
    worst = 0.0
    t_end = state.vehicle_t + 1.0
    while state.vehicle_t < t_end:  # stays there?
        worst = max(worst, math.dist(state.ned, target))
        await asyncio.sleep(0.02)
    final = state.ned
    summary["set_position_ned"] = {"target_ned_m": list(target), "final_ned_m": list(final),
                                   "final_error_m": math.dist(final, target), "time_to_arrive_s": arrive_s,
                                   "max_error_after_arrival_m": worst,
                                   "yaw_deg": state.attitude.yaw_deg,
                                   "yaw_cmd_deg": target_yaw_deg,
                                   "yaw_error_deg": abs(wrap180(state.attitude.yaw_deg - target_yaw_deg))}

    log("stopping offboard")
    try:
        await offboard.stop()
    except OffboardError as e:
        raise Failure(f"offboard stop failed: {e}") from e
    await until(lambda: state.flight_mode == FlightMode.HOLD, "Hold after offboard stop")
    summary["offboard_stop_mode"] = state.flight_mode.name

    # -- land
    log("landing")
    t0 = time.monotonic()
    await action.land()
    await until(lambda: state.landed_state == LandedState.ON_GROUND, "landed state ON_GROUND")
    summary["landed"] = True
    summary["landed_ned_m"] = list(state.ned)
    await until(lambda: state.armed is False, "auto-disarm after landing")
    summary["disarmed"] = True
    summary["land_time_s"] = time.monotonic() - t0
    summary["total_time_s"] = time.monotonic() - t_start


async def emergency_land(action, offboard, state, timeout) -> None:
    """Best effort after a failure: leave offboard and land if still flying."""
    if not state.armed:
        return
    try:
        if state.flight_mode == FlightMode.OFFBOARD:
            await asyncio.wait_for(offboard.stop(), 3)
    except Exception:
        pass
    try:
        if state.in_air:
            log("failure while flying: landing")
            await asyncio.wait_for(action.land(), 3)
            await wait_until(lambda: state.armed is False, timeout, "disarm after emergency landing", state)
    except Exception:
        pass


def finite(obj):
    """The summary with NaN/inf as null, so that it is strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default="udpin://0.0.0.0:14540",
                   help="MAVSDK connection URL (default udpin://0.0.0.0:14540, PX4 SITL's offboard link)")
    p.add_argument("--timeout", type=float, default=30.0,
                   help="seconds to wait for each step: connection, health, takeoff, arrival, landing (default 30)")
    args = p.parse_args(argv)
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        p.error("--timeout must be positive")
    summary = {"ok": False, "url": args.url}
    code = 0
    try:
        asyncio.run(fly(args, summary))
        summary["ok"] = True
    except KeyboardInterrupt:
        summary["error"] = "interrupted"
        code = 130
    except Failure as e:
        summary["error"] = str(e)
        code = 1
    except (ActionError, OffboardError) as e:  # the vehicle refused a command, or did not answer
        summary["error"] = f"MAVSDK {e.origin} failed: {getattr(e.result, 'name', e.result)}"
        code = 1
    except Exception as e:  # a bug or an unexpected MAVSDK error: still one clear line
        summary["error"] = f"{type(e).__name__}: {e}"
        code = 1
    print(json.dumps(finite(summary), indent=2, default=str, allow_nan=False), flush=True)
    if code:
        print(f"mavsdk_offboard: error: {summary['error']}", file=sys.stderr, flush=True)
    else:
        log("done")
    return code


if __name__ == "__main__":
    sys.exit(main())
