"""MAVSDK-Python 4.x (the native ctypes binding, no mavsdk_server) flies the built-in SITL, as a user would.

The SITL runs as ``python -m sitl --speedup S`` in a subprocess on PX4 SITL's default ports (it sends
to 127.0.0.1:14540); MAVSDK connects with ``udpin://0.0.0.0:14540`` from this process or from the
example script ``missions/examples/mavsdk_offboard.py`` run as a subprocess. Only one SITL runs at a
time (the ports are fixed); the flights get a freshly started SITL each.

As on a real PX4 v1.15.2 (docs/sitl_vs_px4.md) the vehicle accepts arming only after its readiness
delay (5 s of vehicle time by default), and its local NED origin lies above home: heights are
MAVSDK's ``position().relative_altitude_m`` (GLOBAL_POSITION_INT.relative_alt), not ``-down_m``.

S (``MAVQUAD_MAVSDK_SPEEDUP``, default 2) stays small because MAVSDK's timeouts are wall-clock
(3 s heartbeat, 0.5 s command, 3 s offboard mode watchdog); timed phases and rates are measured on
the vehicle's clock (ATTITUDE time_boot_ms), so the numbers do not depend on S.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

# wallclock (docs/results/test_suite.md): MAVSDK-Python cannot step a lockstep SITL: it flies a realtime one (speed-up)
pytestmark = pytest.mark.wallclock

try:
    import mavsdk
except ImportError as e:  # not installed, or its native library does not load here
    pytest.skip(f"MAVSDK-Python is not usable (pip install 'mavsdk>=4,<5'): {e}", allow_module_level=True)
try:
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio import Vehicle as VehicleType
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
    from mavsdk.asyncio.plugins.info import InfoAsync, InfoError
    from mavsdk.asyncio.plugins.offboard import Attitude, AttitudeRate, OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync
except ImportError as e:  # e.g. MAVSDK-Python 3.x (gRPC): a different API
    pytest.skip(f"needs the native MAVSDK-Python 4.x API (mavsdk.asyncio): {e}", allow_module_level=True)

MAVSDK_VERSION = getattr(mavsdk, "__version__", "?")
REPO_ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = REPO_ROOT / "missions" / "examples" / "mavsdk_offboard.py"
SPEEDUP = float(os.environ.get("MAVQUAD_MAVSDK_SPEEDUP", "2"))
URL = "udpin://0.0.0.0:14540"
API_PORT = 14540  # where the SITL's offboard link sends (PX4 SITL default)
PX4_HOME = (47.397742, 8.545594)
TAKEOFF_ALT = 2.5  # PX4's MIS_TAKEOFF_ALT default


def wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


# ------------------------------------------------------------------------------------------ SITL


def wait_px4_heartbeat(port: int, timeout: float) -> dict:
    """Bind ``port`` (as the API client would) and return the first MAVLink 2 HEARTBEAT's fields."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        try:
            s.bind(("0.0.0.0", port))
        except OSError as e:
            pytest.fail(f"UDP port {port} is busy ({e}): another PX4 SITL, MAVSDK or QGC instance is running")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            s.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data, _ = s.recvfrom(2048)
            except socket.timeout:
                break
            # MAVLink 2: 0xFD len incompat compat seq sysid compid msgid[3] payload
            if len(data) >= 19 and data[0] == 0xFD and data[7:10] == b"\0\0\0":
                custom_mode, mav_type, autopilot, base_mode, status, version = struct.unpack_from("<IBBBBB", data, 10)
                return dict(sysid=data[5], compid=data[6], type=mav_type, autopilot=autopilot, base_mode=base_mode,
                            custom_mode=custom_mode, system_status=status)
        return {}
    finally:
        s.close()


class SitlRunner:
    """One ``python -m sitl --speedup S ARGS`` at a time, output to a log file."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.proc = None
        self.args: tuple = ()
        self.dirty = True  # the vehicle may not be in its boot state
        self.starts = 0
        self.log_path = None
        self._log = None

    def start(self, *args: str) -> "SitlRunner":
        self.stop()
        self.starts += 1
        self.args = tuple(args)
        self.log_path = self.log_dir / f"sitl-{self.starts}.log"
        self._log = open(self.log_path, "w")
        cmd = [sys.executable, "-m", "sitl", "--speedup", f"{SPEEDUP:g}", *args]
        self.proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30.0
        while "mavquad SITL:" not in self.output():
            if self.proc.poll() is not None:
                pytest.fail(f"{' '.join(cmd)} exited with {self.proc.returncode}: {self.output()}")
            if time.monotonic() > deadline:
                self.stop()
                pytest.fail(f"{' '.join(cmd)} printed no start banner in 30 s: {self.output()}")
            time.sleep(0.05)
        hb = wait_px4_heartbeat(API_PORT, 5.0)
        assert hb, f"no HEARTBEAT on udp {API_PORT} within 5 s of the SITL start: {self.output()}"
        assert (hb["autopilot"], hb["type"], hb["sysid"], hb["compid"]) == (12, 2, 1, 1), \
            f"expected a PX4 (12) quadrotor (2) 1/1, got {hb}"
        self.dirty = False
        return self

    def fresh(self) -> "SitlRunner":
        """A SITL in its boot state with default arguments (restarted unless it already is)."""
        if self.dirty or self.args or not self.alive:
            self.start()
        return self

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def output(self) -> str:
        if self.log_path is None:
            return ""
        if self._log and not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(10)
            self.proc = None
        if self._log:
            self._log.close()
            self._log = None
        self.dirty = True


@pytest.fixture(scope="module")
def sitl(tmp_path_factory):
    """The module's SITL manager; started here, always stopped at the end."""
    runner = SitlRunner(tmp_path_factory.mktemp("sitl_mavsdk"))
    try:
        runner.start()
        yield runner
    finally:
        runner.stop()


# ------------------------------------------------------------------------------------------ client


class Drone:
    """A MAVSDK system with its plugins and the telemetry a test measures, kept by subscriptions.

    ``t`` is the vehicle's clock [s] (ATTITUDE time_boot_ms); ``trace`` lists the changes of armed,
    flight mode, landed state and in-air as ``(t, name, value)``; ``att`` all attitude samples
    ``(t, roll, pitch, yaw)`` [deg]; ``texts`` the STATUSTEXTs.
    """

    def __init__(self, system) -> None:
        self.system = system
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.telemetry = TelemetryAsync(system)
        self.param = ParamAsync(system)
        self.info = InfoAsync(system)
        self.latest: dict = {}
        self.trace: list = []
        self.att: list = []
        self.texts: list = []
        self._tasks: list = []

    @property
    def t(self) -> float:
        a = self.latest.get("attitude")
        return a.timestamp_us / 1e6 if a else math.nan

    @property
    def ned(self) -> tuple:
        p = self.latest["pv"].position
        return (p.north_m, p.east_m, p.down_m)

    @property
    def speed(self) -> float:
        v = self.latest["pv"].velocity
        return math.sqrt(v.north_m_s ** 2 + v.east_m_s ** 2 + v.down_m_s ** 2)

    @property
    def alt(self) -> float:
        """Height above home [m] (the local origin is not the ground)."""
        return self.latest["position"].relative_altitude_m

    def get(self, name):
        return self.latest.get(name)

    def seen(self, name: str, value) -> bool:
        return any(n == name and v == value for _, n, v in self.trace)

    def first_time(self, name: str, value, after: float = -math.inf) -> float:
        return next((t for t, n, v in self.trace if n == name and v == value and t >= after), math.nan)

    def window(self, t0: float, t1: float = math.inf) -> list:
        return [s for s in self.att if t0 <= s[0] <= t1]

    def describe(self) -> str:
        def name(v):
            return getattr(v, "name", v)
        pv = f"ned=({', '.join(f'{x:.2f}' for x in self.ned)}) speed={self.speed:.2f}" if "pv" in self.latest else ""
        return (f"[t={self.t:.2f} s armed={self.get('armed')} mode={name(self.get('flight_mode'))} "
                f"landed={name(self.get('landed_state'))} {pv}; statustexts={self.texts[-6:]}]")

    async def start(self, needs=("attitude", "pv", "position", "armed", "flight_mode", "landed_state",
                                 "health")) -> None:
        """Subscribe, and wait for the first of each telemetry in ``needs``."""
        tel = self.telemetry

        async def attitude():
            async for a in tel.subscribe_attitude_euler():
                self.latest["attitude"] = a
                self.att.append((a.timestamp_us / 1e6, a.roll_deg, a.pitch_deg, a.yaw_deg))

        async def keep(name, gen, traced=False):
            async for v in gen:
                if traced and (name not in self.latest or self.latest[name] != v):
                    self.trace.append((self.t, name, v))
                self.latest[name] = v

        async def texts():
            async for s in tel.subscribe_status_text():
                self.texts.append(s.text)

        coros = [attitude(), keep("pv", tel.subscribe_position_velocity_ned()),
                 keep("position", tel.subscribe_position()),
                 keep("quaternion", tel.subscribe_attitude_quaternion()), keep("health", tel.subscribe_health()),
                 keep("armed", tel.subscribe_armed(), True), keep("flight_mode", tel.subscribe_flight_mode(), True),
                 keep("landed_state", tel.subscribe_landed_state(), True),
                 keep("in_air", tel.subscribe_in_air(), True), texts()]
        self._tasks = [asyncio.create_task(c) for c in coros]
        await self.until(lambda: all(k in self.latest for k in needs), "first telemetry", 10.0)

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)

    async def until(self, pred, what: str, vehicle_s: float) -> float:
        """Wait until ``pred()`` holds, at most ``vehicle_s`` of vehicle time (and a wall-clock guard
        in case the vehicle clock stops); returns the vehicle time it took."""
        t0, w0 = self.t, time.monotonic()
        wall_limit = vehicle_s / SPEEDUP * 2.0 + 5.0
        while True:
            try:
                if pred():
                    return self.t - t0 if math.isfinite(t0) else 0.0
            except (KeyError, AttributeError, TypeError):
                pass  # telemetry not there yet
            if (math.isfinite(t0) and self.t - t0 > vehicle_s) or time.monotonic() - w0 > wall_limit:
                raise AssertionError(f"timed out after {vehicle_s:g} s (vehicle time; "
                                     f"{time.monotonic() - w0:.1f} s wall) waiting for {what}; {self.describe()}")
            await asyncio.sleep(0.01)

    async def sleep(self, vehicle_s: float) -> None:
        t_end = self.t + vehicle_s
        await self.until(lambda: self.t >= t_end, f"{vehicle_s:g} s of vehicle time", vehicle_s + 1.0)


@contextlib.asynccontextmanager
async def connect(timeout_s: float = 15.0, needs=None):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(URL)
        system = await sdk.first_autopilot(timeout_s=timeout_s)
        assert system is not None, f"MAVSDK {MAVSDK_VERSION} found no autopilot on {URL} within {timeout_s:g} s"
        drone = Drone(system)
        await (drone.start() if needs is None else drone.start(needs))
        try:
            yield drone
        finally:
            await drone.stop()


def run(coro, timeout: float = 60.0):
    """Run a test coroutine to completion (plain pytest, no plugin), at most ``timeout`` s wall."""
    return asyncio.run(asyncio.wait_for(coro, timeout))


# ------------------------------------------------------------------------------------------ tests


def test_connect_sees_px4_quadrotor(sitl):
    sitl.fresh()

    async def body():
        async with connect() as d:
            assert await d.system.is_connected()
            assert await d.system.autopilot_type() == Autopilot.PX4
            assert await d.system.vehicle_type() == VehicleType.MULTICOPTER
            assert await d.system.get_system_id() == 1
            assert 1 in await d.system.component_ids()
            assert await d.system.has_autopilot()
            for _ in range(30):  # AUTOPILOT_VERSION is requested at discovery; allow it to arrive
                try:
                    v = await d.info.get_version()
                    break
                except InfoError:
                    await asyncio.sleep(0.1)
            else:
                v = await d.info.get_version()
            assert (v.flight_sw_major, v.flight_sw_minor) >= (1, 13), f"PX4 version {v}"
            assert v.flight_sw_version_type.name == "RELEASE", v

    run(body())


def test_telemetry_on_the_ground(sitl):
    sitl.fresh()

    async def body():
        async with connect() as d:
            await d.until(lambda: d.get("health").is_home_position_ok, "home position", 5.0)
            # armable once the emulated PX4's early preflight check clears (--ready-delay, on the
            # vehicle's clock): after home on a quiet machine, not always under load (a -n 3 run)
            await d.until(lambda: d.get("health").is_armable, "armable", 10.0)
            await d.sleep(1.0)
            h = d.get("health")
            assert (h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
                    and h.is_magnetometer_calibration_ok and h.is_local_position_ok and h.is_global_position_ok
                    and h.is_home_position_ok and h.is_armable), h
            assert await d.telemetry.health_all_ok()

            pv = d.get("pv")
            # at rest at home; the local origin is not the ground (default: 1.3 m above it, as on real PX4 boots)
            assert math.hypot(d.ned[0], d.ned[1]) < 0.05 and d.ned[2] > 0.5 and d.speed < 0.05, pv
            assert abs(d.alt) < 0.05, d.get("position")
            a = d.get("attitude")
            assert abs(a.roll_deg) < 1.0 and abs(a.pitch_deg) < 1.0 and math.isfinite(a.yaw_deg), a
            q = d.get("quaternion")
            assert abs(math.hypot(q.w, q.x, q.y, q.z) - 1.0) < 1e-3, q
            yaw_q = math.degrees(math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y ** 2 + q.z ** 2)))
            assert abs(wrap180(yaw_q - a.yaw_deg)) < 1.0, f"quaternion yaw {yaw_q:.2f} vs euler {a.yaw_deg:.2f}"
            samples = d.window(d.t - 1.0)
            dts = sorted(b[0] - a_[0] for a_, b in zip(samples, samples[1:]))
            assert dts and dts[len(dts) // 2] <= 0.021, \
                f"ATTITUDE median interval {dts[len(dts) // 2] if dts else None} s (PX4 onboard link: 100 Hz)"

            assert d.get("armed") is False
            assert d.get("flight_mode") == FlightMode.HOLD, d.describe()
            assert d.get("landed_state") == LandedState.ON_GROUND, d.describe()
            assert d.get("in_air") is False
            home = await d.telemetry.home()
            assert abs(home.latitude_deg - PX4_HOME[0]) < 1e-6 and abs(home.longitude_deg - PX4_HOME[1]) < 1e-6, home
            assert abs(home.relative_altitude_m) < 0.1 and math.isfinite(home.absolute_altitude_m), home
            pos = await d.telemetry.position()
            assert abs(pos.latitude_deg - PX4_HOME[0]) < 1e-5 and abs(pos.longitude_deg - PX4_HOME[1]) < 1e-5, pos
            assert abs(pos.relative_altitude_m) < 0.1, pos

    run(body())


def test_params_get_and_set(sitl):
    sitl.fresh().dirty = True  # until the parameters are restored

    async def body():
        async with connect() as d:
            p = d.param
            assert await p.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(TAKEOFF_ALT)
            assert await d.action.get_takeoff_altitude() == pytest.approx(TAKEOFF_ALT)
            assert await p.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0)
            vel = await p.get_param_float("MPC_XY_VEL_MAX")
            try:
                await p.set_param_float("MPC_XY_VEL_MAX", 8.0)
                assert await p.get_param_float("MPC_XY_VEL_MAX") == pytest.approx(8.0)
                await d.action.set_takeoff_altitude(3.5)
                assert await p.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(3.5)
                # int32 parameter (PX4 encodes them byte-wise in PARAM_VALUE)
                assert await p.get_param_int("MAV_SYS_ID") == 1
                await p.set_param_int("COM_OBL_RC_ACT", 5)
                assert await p.get_param_int("COM_OBL_RC_ACT") == 5
            finally:
                await p.set_param_float("MPC_XY_VEL_MAX", vel)
                await p.set_param_float("MIS_TAKEOFF_ALT", TAKEOFF_ALT)
                await p.set_param_int("COM_OBL_RC_ACT", 0)
            assert await p.get_param_float("MPC_XY_VEL_MAX") == pytest.approx(vel)
            every = await p.get_all_params()
            floats = {x.name: x.value for x in every.float_params}
            ints = {x.name: x.value for x in every.int_params}
            assert floats.get("MIS_TAKEOFF_ALT") == pytest.approx(TAKEOFF_ALT), sorted(floats)
            assert ints.get("MAV_SYS_ID") == 1 and ints.get("COM_OBL_RC_ACT") == 0, ints

    run(body())
    sitl.dirty = False  # defaults restored, still disarmed on the ground


def test_full_offboard_flight(sitl):
    """arm -> takeoff -> hold -> offboard attitude / body rates / position -> hold -> land -> auto-disarm."""
    sitl.fresh().dirty = True  # the next test needs a restarted SITL

    async def body():
        async with connect() as d:
            await d.until(lambda: d.get("health").is_home_position_ok and d.get("health").is_armable
                          and d.get("health").is_global_position_ok, "health OK", 8.0)
            assert d.get("flight_mode") == FlightMode.HOLD and d.get("landed_state") == LandedState.ON_GROUND

            # MAVSDK asks for EXTENDED_SYS_STATE at 1 Hz at connect; 10 Hz times touchdown -> disarm
            await d.telemetry.set_rate_landed_state(10.0)

            # -- arm
            await d.action.arm()
            dt = await d.until(lambda: d.get("armed"), "armed", 2.0)
            print(f"armed after {dt:.2f} s")

            # -- takeoff to MIS_TAKEOFF_ALT, then Hold
            t_takeoff = d.t
            await d.action.takeoff()
            await d.until(lambda: d.alt > TAKEOFF_ALT - 0.2, f"altitude {TAKEOFF_ALT - 0.2} m", 15.0)
            await d.until(lambda: d.get("landed_state") == LandedState.IN_AIR
                          and d.get("flight_mode") == FlightMode.HOLD, "IN_AIR and Hold after takeoff", 10.0)
            assert d.seen("flight_mode", FlightMode.TAKEOFF), f"Takeoff mode never reported: {d.trace}"
            print(f"takeoff: {d.alt:.2f} m after {d.t - t_takeoff:.2f} s")

            # -- hold
            await d.sleep(2.0)
            p0 = d.ned
            await d.sleep(1.0)
            drift = math.dist(p0, d.ned)
            assert abs(d.alt - TAKEOFF_ALT) < 0.15 and drift < 0.1 and d.get("flight_mode") == FlightMode.HOLD, \
                f"hold: altitude {d.alt:.3f} m (want {TAKEOFF_ALT} +- 0.15), drift {drift:.3f} m in 1 s; {d.describe()}"

            # -- offboard start (one setpoint first, as MAVSDK requires)
            yaw0 = d.get("attitude").yaw_deg
            await d.offboard.set_attitude(Attitude(0.0, 0.0, yaw0, 0.5))
            await d.offboard.start()
            dt = await d.until(lambda: d.get("flight_mode") == FlightMode.OFFBOARD, "flight mode OFFBOARD", 3.0)
            assert await d.offboard.is_active()
            print(f"offboard after {dt:.2f} s")

            # -- set_attitude: roll +10, then -10 (brakes the drift), then level
            alt0 = d.alt
            thrust = 0.5 / math.cos(math.radians(10.0))
            prev = 0.0
            for roll, dur in ((10.0, 1.5), (-10.0, 1.5), (0.0, 1.0)):
                t0 = d.t
                await d.offboard.set_attitude(Attitude(roll, 0.0, yaw0, thrust if roll else 0.5))
                await d.sleep(dur)
                # 0.6 s from the vehicle's first move toward the new roll, not from the call: the
                # setpoint goes through gRPC and mavsdk_server, a few hundred ms of wall time late
                # under load (twice that in vehicle time at SPEEDUP 2; a fresh clone's -n 3 run,
                # 2026-12-25: the window then began on the way up, at +5.7 deg)
                toward = math.copysign(1.0, roll - prev)
                moved = [s[0] for s in d.window(t0) if (s[1] - prev) * toward >= 1.0]
                assert moved, f"the roll never left {prev:+.0f} deg toward {roll:+.0f} deg: {d.describe()}"
                settled = d.window(moved[0] + 0.6, d.t)
                prev = roll
                assert len(settled) > 20, f"only {len(settled)} attitude samples"
                rolls = [s[1] for s in settled]
                err = max(abs(r - roll) for r in rolls)
                pitch = max(abs(s[2]) for s in settled)
                yaw_err = max(abs(wrap180(s[3] - yaw0)) for s in settled)
                mean = sum(rolls) / len(rolls)
                print(f"set_attitude roll {roll:+.0f}: moving {moved[0] - t0:.2f} s after the call; mean {mean:+.2f}, "
                      f"range {min(rolls):+.2f}..{max(rolls):+.2f}, pitch {pitch:.2f}, yaw err {yaw_err:.2f} deg")
                assert err < 2.0, (f"roll {roll:+.0f} deg commanded: measured {min(rolls):+.2f}..{max(rolls):+.2f} "
                                   f"(mean {mean:+.2f}) from 0.6 s after it began to move ({moved[0] - t0:.2f} s "
                                   f"after the call), max error {err:.2f} deg")
                assert pitch < 2.0 and yaw_err < 3.0, f"pitch up to {pitch:.2f} deg, yaw error {yaw_err:.2f} deg"
            assert abs(d.alt - alt0) < 1.0, f"altitude {alt0:.2f} -> {d.alt:.2f} m during set_attitude"
            assert d.get("flight_mode") == FlightMode.OFFBOARD, d.describe()

            # -- set_attitude_rate: yaw 30 deg/s
            rate_cmd = 30.0
            t0 = d.t
            await d.offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, rate_cmd, 0.5))
            await d.sleep(3.0)
            samples = d.window(t0 + 0.5, d.t)
            ts, ys, prev = [], [], None
            for t, _, _, y in samples:
                y = y if prev is None else prev + wrap180(y - prev)
                ts.append(t)
                ys.append(y)
                prev = y
            mt, my = sum(ts) / len(ts), sum(ys) / len(ys)
            rate = sum((t - mt) * (y - my) for t, y in zip(ts, ys)) / sum((t - mt) ** 2 for t in ts)
            tilt = max(max(abs(s[1]), abs(s[2])) for s in samples)
            change = ys[-1] - ys[0]
            print(f"set_attitude_rate: yaw rate {rate:.2f} deg/s (cmd {rate_cmd}), {change:.1f} deg in "
                  f"{ts[-1] - ts[0]:.2f} s, tilt {tilt:.2f} deg")
            assert abs(rate - rate_cmd) < 0.1 * rate_cmd, \
                f"yaw rate {rate:.2f} deg/s measured over {ts[-1] - ts[0]:.2f} s, commanded {rate_cmd}"
            assert tilt < 3.0, f"roll/pitch up to {tilt:.2f} deg while yawing with zero roll/pitch rates"

            # -- set_position_ned: 2 m north, 1 m east, z = -3 m in the local frame (4.3 m above home), yaw 45
            target = (2.0, 1.0, -3.0)
            start = d.ned
            overshoot = 0.0
            axis = [b - a_ for a_, b in zip(start, target)]
            length = math.sqrt(sum(x * x for x in axis))

            def arrived():
                nonlocal overshoot
                along = sum((p_ - a_) * x for p_, a_, x in zip(d.ned, start, axis)) / length
                overshoot = max(overshoot, along - length)
                return math.dist(d.ned, target) < 0.3 and d.speed < 0.1

            await d.offboard.set_position_ned(PositionNedYaw(*target, 45.0))
            t_arrive = await d.until(arrived, f"within 0.3 m of {target} and below 0.1 m/s", 15.0)
            worst = 0.0
            t_end = d.t + 1.5
            while d.t < t_end:
                worst = max(worst, math.dist(d.ned, target))
                await asyncio.sleep(0.01)
            err = math.dist(d.ned, target)
            yaw_err = abs(wrap180(d.get("attitude").yaw_deg - 45.0))
            print(f"set_position_ned: from {length:.2f} m away, settled within 0.3 m after {t_arrive:.2f} s "
                  f"(overshoot {overshoot:.3f} m), then max {worst:.3f} m, final {err:.3f} m, "
                  f"yaw error {yaw_err:.2f} deg")
            assert worst < 0.3 and err < 0.3, \
                f"position {d.ned} vs target {target}: final error {err:.3f} m, max {worst:.3f} m after arrival"
            assert yaw_err < 5.0, f"yaw {d.get('attitude').yaw_deg:.2f} deg, commanded 45"
            assert overshoot < 1.0, f"overshot the target by {overshoot:.2f} m along the path"

            # -- offboard stop -> Hold
            await d.offboard.stop()
            await d.until(lambda: d.get("flight_mode") == FlightMode.HOLD, "Hold after offboard stop", 3.0)
            assert not await d.offboard.is_active()
            p0 = d.ned
            await d.sleep(1.0)
            assert math.dist(p0, d.ned) < 0.2, f"Hold moved {math.dist(p0, d.ned):.3f} m"

            # -- land -> ON_GROUND -> auto-disarm (COM_DISARM_LAND 2 s)
            t_land = d.t
            await d.action.land()
            await d.until(lambda: d.get("landed_state") == LandedState.ON_GROUND, "landed state ON_GROUND", 20.0)
            t_ground = d.first_time("landed_state", LandedState.ON_GROUND, after=t_land)
            assert d.seen("flight_mode", FlightMode.LAND), f"Land mode never reported: {d.trace}"
            assert d.alt < 0.15, f"ON_GROUND at altitude {d.alt:.3f} m"
            await d.until(lambda: d.get("armed") is False, "auto-disarm after landing", 6.0)
            t_disarm = d.first_time("armed", False, after=t_land)
            delay = t_disarm - t_ground
            print(f"land: on ground {t_ground - t_land:.2f} s after land(), disarmed {delay:.2f} s later; "
                  f"statustexts {d.texts}")
            # armed comes from the HEARTBEAT, strictly 1 Hz (as PX4): seen up to 1 s after it happened
            assert 1.6 <= delay <= 2.0 + 1.0 + 0.2, \
                f"auto-disarm {delay:.2f} s after touchdown (PX4 COM_DISARM_LAND = 2 s)"
            assert d.get("in_air") is False and d.get("flight_mode") in (FlightMode.LAND, FlightMode.HOLD)

    run(body(), timeout=120.0)


def test_arming_before_ready_refused_with_px4s_reason_then_accepted(sitl):
    """A MAVSDK user arming at once after boot: refused (TEMPORARILY_REJECTED) with PX4's reason as a
    STATUSTEXT, not armable in the health; arming again succeeds after --ready-delay (vehicle time)."""
    sitl.start("--ready-delay", "6").dirty = True

    async def body():
        # no ATTITUDE before the attitude estimate is valid (as PX4): do not wait for it
        async with connect(needs=("pv", "armed", "flight_mode", "landed_state", "health")) as d:
            assert "attitude" not in d.latest and not d.get("health").is_armable, d.get("health")
            refusals = []
            wall0 = time.monotonic()
            while True:
                try:
                    await d.action.arm()
                    break
                except ActionError as e:
                    refusals.append(getattr(e.result, "name", str(e.result)))
                    assert time.monotonic() - wall0 < 6.0 / SPEEDUP + 5.0, f"still refused: {refusals}; {d.describe()}"
                    await asyncio.sleep(0.25)
            await d.until(lambda: d.get("armed"), "armed", 2.0)
            t_armed = d.first_time("armed", True)
            print(f"refused {len(refusals)}x ({set(refusals)}); armed seen at t = {t_armed:.2f} s; "
                  f"statustexts {d.texts}")
            assert len(refusals) >= 2 and set(refusals) == {"COMMAND_DENIED"}, refusals  # TEMPORARILY_REJECTED
            assert 6.0 <= t_armed <= 6.0 + 1.5, t_armed  # vehicle time; armed shows in the 1 Hz heartbeat
            # PX4's 52-character reason comes in two STATUSTEXT chunks, which MAVSDK joins; one per refusal
            # (what was said before the vehicle heard MAVSDK's GCS heartbeat comes with it, as on PX4)
            assert d.texts.count("Arming denied: Resolve system health failures first\t") == len(refusals), d.texts
            # and the failing check, once (at the first refusal, before the attitude is valid)
            assert d.texts.count("Preflight Fail: vertical velocity unstable") == 1, d.texts
            # armable once ready: MAVSDK's health and armed come in two gRPC streams, not ordered
            # against each other (a -n 3 run, 2026-12-25: armed seen, the health not yet updated)
            await d.until(lambda: d.get("health").is_armable, "health.is_armable", 2.0)
            await d.action.disarm()
            await d.until(lambda: d.get("armed") is False, "disarmed", 2.0)

    run(body())


def test_example_script(sitl):
    """missions/examples/mavsdk_offboard.py, unmodified, as a subprocess against a fresh SITL."""
    sitl.fresh().dirty = True  # the next test needs a restarted SITL
    p = subprocess.run([sys.executable, str(EXAMPLE), "--url", URL, "--timeout", "30"], cwd=REPO_ROOT,
                       capture_output=True, text=True, timeout=120)
    tail = "\n".join(p.stderr.strip().splitlines()[-25:])
    assert p.returncode == 0, f"exit code {p.returncode}; stdout:\n{p.stdout}\nstderr (tail):\n{tail}"
    try:
        s = json.loads(p.stdout)
    except ValueError as e:
        pytest.fail(f"stdout is not one JSON summary ({e}):\n{p.stdout}")
    assert s["ok"] is True and "error" not in s, s
    assert (s["autopilot"], s["vehicle_type"], s["system_id"]) == ("PX4", "MULTICOPTER", 1), s
    assert s["boot_flight_mode"] == "HOLD" and s["boot_landed_state"] == "ON_GROUND", s
    assert abs(s["home"]["lat_deg"] - PX4_HOME[0]) < 1e-6 and abs(s["home"]["lon_deg"] - PX4_HOME[1]) < 1e-6
    assert s["takeoff"]["target_alt_m"] == pytest.approx(TAKEOFF_ALT) and s["takeoff"]["mode_after"] == "HOLD"
    assert abs(s["hold"]["alt_m"] - TAKEOFF_ALT) < 0.15, s["hold"]
    a = s["set_attitude"]
    assert a["roll_error_deg"] < 2.0 and abs(a["max_roll_deg"] - 10.0) < 2.0, a
    r = s["set_attitude_rate"]
    assert abs(r["yaw_rate_deg_s"] - 30.0) < 3.0 and abs(r["yaw_change_deg"] - 90.0) < 15.0, r
    n = s["set_position_ned"]
    assert n["target_ned_m"] == [2.0, 1.0, -3.0] and n["final_error_m"] < 0.3, n
    assert n["max_error_after_arrival_m"] < 0.3, n
    assert s["offboard_stop_mode"] == "HOLD" and s["landed"] is True and s["disarmed"] is True, s


def test_armed_on_ground_stays_landed_then_preflight_disarm(sitl):
    """PX4 (mc_pos_control TakeoffHandling) idles on the ground until a takeoff is commanded: armed in
    Hold it stays ON_GROUND, disarms itself after COM_DISARM_PRFLT (set to 3 s here), and accepts a
    disarm command."""
    sitl.start("--param", "COM_DISARM_PRFLT=3").dirty = True

    async def body():
        async with connect() as d:
            await d.until(lambda: d.get("health").is_armable, "armable", 8.0)
            await d.action.arm()
            await d.until(lambda: d.get("armed"), "armed", 2.0)
            t_arm = d.first_time("armed", True)
            await d.sleep(2.0)
            states = [v.name for t, n, v in d.trace if n == "landed_state" and t >= t_arm]
            assert d.get("landed_state") == LandedState.ON_GROUND and not d.seen("in_air", True), \
                (f"armed on the ground in Hold for 2 s at altitude {d.alt:.3f} m: landed states {states}, "
                 f"statustexts {d.texts}")
            await d.until(lambda: d.get("armed") is False, "preflight auto-disarm (COM_DISARM_PRFLT=3)", 5.0)
            delay = d.first_time("armed", False, after=t_arm) - t_arm
            print(f"armed on the ground: stayed {d.get('landed_state').name}, disarmed {delay:.2f} s after arming; "
                  f"statustexts {d.texts}")
            # both seen in the 1 Hz HEARTBEAT (as PX4): each up to 1 s late
            assert 2.0 <= delay <= 4.0, f"disarmed {delay:.2f} s after arming, COM_DISARM_PRFLT = 3 s"

            # and a plain disarm on the ground is accepted (raises ActionError if not)
            await d.action.arm()
            await d.until(lambda: d.get("armed"), "armed again", 2.0)
            await d.sleep(0.5)
            await d.action.disarm()
            await d.until(lambda: d.get("armed") is False, "disarmed by action.disarm()", 2.0)

    run(body())
