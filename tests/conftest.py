"""Shared pytest fixtures.

Add fixtures here; do not remove or change the ones other test modules use.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import math
import os
import re
import shutil
import struct
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# Property tests have no deadline: the suite runs on shared, loaded machines (a per-example time
# limit is a timed assertion), and the properties are about values, not speed.
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile("mavquad", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("mavquad")


# ===================================================================================================
# Parallel runs (pytest-xdist, ``-n N``; README's test command, `-n 3`)
#
# Most of the suite waits on the wall clock (SITL flights in real time, real autopilots), so the
# tests run in several worker processes. The SITL tests use fixed PX4 ports (14540+N, 14580+N),
# so each worker first moves into a network namespace of its own, with only its loopback up:
# workers cannot see each other's ports (the workers talk to the controller over pipes, not the
# network). Where a private namespace is refused (no CAP_SYS_ADMIN), every test goes to one
# worker: the run is then serial, and says why. The tests of the real autopilots all go to one
# worker (they share the booted instances, and their flights run in that worker's background:
# "Real flights in the background" below), with the other tests that wait on the wall clock
# (``wallclock``), which it runs in its foreground meanwhile; the other workers compute.
# ===================================================================================================

_CLONE_NEWNET = 0x40000000
_NAMESPACE_REFUSED = pytest.StashKey[str]()
_REAL_GROUP = "real autopilots"


def _is_xdist_worker(config) -> bool:
    return hasattr(config, "workerinput")


def _private_network() -> str | None:
    """Move this process into a new network namespace and bring its loopback up; None, or why not.
    (Linux unshare(2); os.unshare is Python 3.12+.)"""
    import ctypes
    import fcntl
    import socket

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.unshare(_CLONE_NEWNET) != 0:
            return f"unshare(CLONE_NEWNET): {os.strerror(ctypes.get_errno())}"
    except (OSError, AttributeError) as e:
        return f"unshare(CLONE_NEWNET): {e}"
    siocgifflags, siocsifflags, iff_up = 0x8913, 0x8914, 0x1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        ifr = fcntl.ioctl(s, siocgifflags, struct.pack("16sH22x", b"lo", 0))
        flags = struct.unpack("16sH22x", ifr)[1]
        fcntl.ioctl(s, siocsifflags, struct.pack("16sH22x", b"lo", flags | iff_up))
    return None


def pytest_configure(config):
    config.addinivalue_line("markers", "xdist_group(name): tests that run in the same xdist worker")
    if _is_xdist_worker(config):
        reason = _private_network()
        if reason:
            config.stash[_NAMESPACE_REFUSED] = reason
    elif not config.option.collectonly:
        _start_kernel_warmup()


# ---------------------------------------------------------------------------------------------------
# The SITL's numba kernels, compiled once before the first test
#
# A SITL process prints its banner and sends its first HEARTBEAT only after its kernels are
# compiled or loaded (sitl.vehicle.warm_kernels). On a fresh clone the cache is empty, and the
# first SITL a worker started compiled them itself (~17 s of CPU) under the tests' 20-30 s start
# bounds, while other workers compiled the same kernels beside it. So the session's first process
# compiles them once, in a subprocess, while the workers start and collect; each worker's first
# test waits for it (nothing to wait for on a warm cache: ~1 s).
# ---------------------------------------------------------------------------------------------------

_WARMUP_ENV = "MAVQUAD_TESTS_KERNELS_WARMED"  # the file the warm-up writes when done (inherited by workers)
_WARMUP_WAIT_S = 300.0
_WARMUP_SCRIPT = (  # the file is written however it ends: a failed warm-up holds nobody up
    "import sys\n"
    "try:\n"
    "    from sitl.vehicle import warm_kernels\n"
    "    warm_kernels()\n"
    "finally:\n"
    "    open(sys.argv[1], 'w').close()\n")
_WARMUP_WAITED = False
_WARMUP_OWN: list = []  # this process's warm-up: (its process, its directory), ended at unconfigure


def _start_kernel_warmup() -> None:
    if os.environ.get(_WARMUP_ENV):  # a pytest run inside the suite: its outer run did it
        return
    import tempfile

    done = Path(tempfile.mkdtemp(prefix="mavquad-tests-warmup-")) / "done"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")])))
    _WARMUP_OWN.append(subprocess.Popen([sys.executable, "-c", _WARMUP_SCRIPT, str(done)], cwd=REPO_ROOT, env=env,
                                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL))
    _WARMUP_OWN.append(done.parent)
    os.environ[_WARMUP_ENV] = str(done)



def _end_kernel_warmup() -> None:
    if _WARMUP_OWN:
        proc, directory = _WARMUP_OWN
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        shutil.rmtree(directory, ignore_errors=True)


def _await_kernel_warmup() -> None:
    global _WARMUP_WAITED
    if _WARMUP_WAITED:
        return
    _WARMUP_WAITED = True
    path = os.environ.get(_WARMUP_ENV)
    if not path:
        return
    deadline = time.monotonic() + _WARMUP_WAIT_S
    while not os.path.exists(path) and time.monotonic() < deadline:
        time.sleep(0.1)
    # not done, or failed: the tests go on; a SITL then compiles (or fails) on its own, and says so


def _on_a_real_autopilot(item) -> bool:
    return bool(_AUTOPILOT_FIXTURES.keys() & set(getattr(item, "fixturenames", ())))


def pytest_collection_modifyitems(session, config, items):
    for item in items:  # a real autopilot runs in real time only (the built-in SITL: tests/test_layout.py)
        if _on_a_real_autopilot(item):
            item.add_marker(pytest.mark.wallclock)
    # The real autopilots' tests report last (the same order in every xdist worker): their bodies
    # fly in the background from the start, and a report waiting for its flight would hold up the
    # tests behind it.
    # Among them, a test that ends its shared autopilot (kills it: ``ends_shared_autopilot``) comes
    # after every other user of that instance, which would otherwise get a new boot: the ULog test
    # reads one of the shared PX4's flights of the boot, and after the link-lost test it booted a
    # PX4 and flew its own flight instead (~85 s of the real flights' critical chain, 2026-12-25).
    # And a test of the shared PX4 while it boots (``px4_booting``) comes first: it can have that
    # boot only before any other test has had the instance.
    real = [it for it in items if _on_a_real_autopilot(it)]
    real.sort(key=lambda it: (0 if "px4_booting" in getattr(it, "fixturenames", ()) else
                              2 if it.get_closest_marker("ends_shared_autopilot") else 1))  # stable
    items[:] = [it for it in items if not _on_a_real_autopilot(it)] + real
    if not _is_xdist_worker(config):
        return
    refused = config.stash.get(_NAMESPACE_REFUSED, None)
    for item in items:
        if refused:
            item.add_marker(pytest.mark.xdist_group("serial: no private network namespace"))
        elif item.get_closest_marker("wallclock") and item.path.stem in _WALLCLOCK_ELSEWHERE:
            item.add_marker(pytest.mark.xdist_group(f"wallclock: {item.path.name}"))
        elif item.get_closest_marker("wallclock"):
            # One worker flies the real autopilots in its background; its foreground would only
            # wait for them, so it runs the tests that wait on the wall clock meanwhile, and the
            # other workers compute (on two cores: ~11.5 -> ~10 min, docs/results/test_suite.md).
            item.add_marker(pytest.mark.xdist_group(_REAL_GROUP))


#: Wall-clock modules that do not join the real autopilots' worker but go, as one unit each (their
#: module fixtures shared), to another worker at the start (xdist gives the largest groups out
#: first). With all 60 wall-clock tests the real worker's foreground took ~560 s against its
#: background's ~480-540 s, and the computing workers ended ~90 s before it, a core idle meanwhile
#: (2026-12-25, per-test timings of a -n 3 run). test_faults: 8 tests, ~165 s of flights through
#: the fault proxy, at nice 0 beside a worker that computes at nice 10 for most of the run.
_WALLCLOCK_ELSEWHERE = frozenset({"test_faults"})


# The tests that do not wait on the wall clock (all but ``wallclock``: direct and lockstep
# simulations, the studies, the command line's refusals; their outcome does not depend on the load)
# yield the CPU to the ones that do: a SITL or a real autopilot flying in real time beside them must
# not miss its telemetry (3 s without a heartbeat is a lost link). Each such test runs at nice +10
# (the nice value of its thread and of the processes it starts: Linux keeps it per thread); the
# wallclock tests, the real autopilots' background threads and what they start stay at the
# session's own. Until 2026-12-25 only 16 computing modules were niced: in ci81 test_faults'
# NaN-odometry flight (wallclock) shared the two cores at equal priority with the lockstep and
# command-line tests of the other workers, its SITL slipped ("cannot keep up with speedup 1") and
# the bridge lost the link while landing. Where the thread cannot be reniced back (no
# CAP_SYS_NICE and a hard RLIMIT_NICE), nothing is niced: a worker would keep +10 for its later
# wallclock tests.
_LOAD_FREE_NICE = 10


def _thread_nice() -> int | None:
    try:
        return os.getpriority(os.PRIO_PROCESS, 0)  # who=0: the calling thread (Linux/NPTL)
    except (OSError, AttributeError):
        return None


def _set_thread_nice(value: int) -> bool:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, value)
        return True
    except (OSError, AttributeError):
        return False


@functools.cache
def _can_renice() -> bool:
    """Whether a thread can raise its nice value and lower it back (tried in a throwaway thread)."""
    ok: list = []

    def probe() -> None:
        base = _thread_nice()
        if base is not None and _set_thread_nice(base + 1):
            ok.append(_set_thread_nice(base))

    t = threading.Thread(target=probe, name="renice probe")
    t.start()
    t.join()
    return bool(ok and ok[0])


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    base = _thread_nice() if item.get_closest_marker("wallclock") is None and _can_renice() else None
    niced = base is not None and _set_thread_nice(base + _LOAD_FREE_NICE)
    try:
        yield
    finally:
        if niced:
            _set_thread_nice(base)


def pytest_report_header(config):
    if _is_xdist_worker(config) and config.stash.get(_NAMESPACE_REFUSED, None):
        return [f"mavquad: the tests run in one worker (serial): {config.stash[_NAMESPACE_REFUSED]}"]


# ===================================================================================================
# SITL over raw MAVLink (pymavlink): tests/test_sitl_pymavlink.py, tests/test_sitl_fuzz.py
#
# ``sitl_process`` / ``module_sitl_process`` start ``python -m sitl`` as a user would;
# ``sitl_server`` runs a SitlServer in-process (for its ``stats``); ``mav_client`` opens a
# pymavlink connection wrapped in :class:`MavClient`. Each test module picks its own PX4
# instance numbers (ports 14580+N / 14540+N, system id 1+N), never 0 (the MAVSDK tests' ports).
# ===================================================================================================

def mavutil_v2():
    """pymavlink's mavutil speaking MAVLink 2 (its default ``all`` dialect, a superset of ``common``),
    switching to v2 ``common`` if mavutil was imported before without MAVLINK20."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":
        mavutil.set_dialect("common")
    return mavutil


class SetpointStream:
    """Sends ``factory()`` at ``rate_hz`` from a thread, as an offboard client streams setpoints.

    ``factory`` returns a pymavlink message (built fresh each time) or None to skip a cycle;
    swap it with :meth:`set`. :attr:`last_sent` is the ``time.monotonic()`` of the last send.
    """

    def __init__(self, client: "MavClient", factory, rate_hz: float) -> None:
        self.client = client
        self.factory = factory
        self.period = 1.0 / rate_hz
        self.sent = 0
        self.last_sent = None
        self.error = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="setpoints", daemon=True)
        self._thread.start()

    def set(self, factory) -> None:
        self.factory = factory

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                msg = self.factory()
                if msg is not None:
                    self.client.send(msg)
                    self.sent += 1
                    self.last_sent = time.monotonic()
            except Exception as e:  # surfaced by stop(); a dead stream must not look like a SITL failsafe
                self.error = e
                return
            next_t += self.period
            delay = next_t - time.monotonic()
            if delay < -0.5:  # fell far behind (a stalled test machine): restart the schedule
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def stop(self) -> float:
        """Stop streaming; returns the monotonic time of the last setpoint sent."""
        self._stop.set()
        self._thread.join(2.0)
        if self.error is not None:
            raise RuntimeError(f"the setpoint stream died: {self.error!r}") from self.error
        return self.last_sent

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()


class MavClient:
    """A pymavlink connection with the waiting/bookkeeping a test needs.

    Every received message passes through :meth:`recv`, which remembers the latest message of
    each type (:attr:`last`), all STATUSTEXTs (:attr:`statustexts`, ``(monotonic, severity,
    text)``) and the vehicle's latest HEARTBEAT (:attr:`heartbeat`, compid 1 of the target).
    Sends are serialized by a lock so a :class:`SetpointStream` thread can share the link.
    """

    def __init__(self, url: str, target_system: int = 1, target_component: int = 1, source_system: int = 255,
                 source_component: int = 190, signing_key: bytes | None = None) -> None:
        self.mavutil = mavutil_v2()
        self.mavlink = self.mavutil.mavlink
        self.conn = self.mavutil.mavlink_connection(url, source_system=source_system,
                                                    source_component=source_component)
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.mav = self.conn.mav
        self.target_system = target_system
        self.target_component = target_component
        self.lock = threading.Lock()
        self.last: dict = {}
        self.statustexts: list = []
        self.heartbeat = None
        self.heartbeat_time = None
        self.received = 0
        self.streams: list[SetpointStream] = []
        self.t0 = time.monotonic()

    def note(self, text: str) -> None:
        """A timestamped line in the test's captured output (shown when the test fails)."""
        print(f"[{time.monotonic() - self.t0:7.2f} s] {text}", flush=True)

    # ------------------------------------------------------------------ receive

    def recv(self, timeout: float = 0.1):
        """One message (or None after ``timeout`` s), recorded in the bookkeeping."""
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is None:
            return None
        self.received += 1
        mtype = m.get_type()
        self.last[mtype] = m
        if mtype == "STATUSTEXT":
            self.statustexts.append((time.monotonic(), m.severity, m.text))
        elif (mtype == "HEARTBEAT" and m.get_srcSystem() == self.target_system
              and m.get_srcComponent() == self.target_component):
            self.heartbeat = m
            self.heartbeat_time = time.monotonic()
        return m

    def wait(self, mtype, cond=None, timeout: float = 5.0, what: str | None = None):
        """The first message of type ``mtype`` (a name, a set of names, or None: any) satisfying ``cond``."""
        types = None if mtype is None else {mtype} if isinstance(mtype, str) else set(mtype)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            m = self.recv(min(left, 0.2))
            if m is not None and (types is None or m.get_type() in types) and (cond is None or cond(m)):
                return m
        raise AssertionError(f"timed out after {timeout:g} s waiting for {what or sorted(types or ['any'])}; "
                             f"heartbeat={self.heartbeat}, last statustexts={self.statustexts[-5:]}")

    def poll(self, duration: float) -> None:
        """Receive (and record) everything for ``duration`` seconds."""
        end = time.monotonic() + duration
        while time.monotonic() < end:
            self.recv(min(0.05, max(0.0, end - time.monotonic())))

    def drain(self) -> int:
        """Read what is already queued, without waiting."""
        n = 0
        while self.conn.recv_match(blocking=False) is not None:
            n += 1
        return n

    def wait_heartbeat(self, cond=None, timeout: float = 5.0, what: str | None = None):
        def ok(m):
            return (m.get_srcSystem() == self.target_system and m.get_srcComponent() == self.target_component
                    and (cond is None or cond(m)))
        return self.wait("HEARTBEAT", ok, timeout, what or "vehicle HEARTBEAT")

    def wait_steady(self, mtype: str, cond, hold_s: float, timeout: float = 10.0, what: str | None = None):
        """Wait until every ``mtype`` message satisfies ``cond`` for ``hold_s`` seconds in a row."""
        deadline = time.monotonic() + timeout
        since = None
        last = None
        while time.monotonic() < deadline:
            m = self.recv(0.2)
            if m is None or m.get_type() != mtype:
                continue
            last = m
            now = time.monotonic()
            if cond(m):
                since = since if since is not None else now
                if now - since >= hold_s:
                    return m
            else:
                since = None
        raise AssertionError(f"timed out after {timeout:g} s waiting for {what or mtype} to hold {hold_s:g} s; "
                             f"last {mtype}: {last}; heartbeat={self.heartbeat}; "
                             f"last statustexts={self.statustexts[-5:]}")

    def flightmode(self, hb=None) -> str:
        hb = hb or self.heartbeat
        return self.mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode)

    def wait_mode(self, name: str, timeout: float = 5.0):
        return self.wait_heartbeat(lambda m: self.flightmode(m) == name, timeout, f"flight mode {name}")

    def wait_armed(self, armed: bool = True, timeout: float = 5.0):
        flag = self.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return self.wait_heartbeat(lambda m: bool(m.base_mode & flag) == armed, timeout,
                                   "armed" if armed else "disarmed")

    @property
    def armed(self) -> bool:
        return bool(self.heartbeat and self.heartbeat.base_mode & self.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    # ------------------------------------------------------------------ send

    def send(self, msg) -> None:
        with self.lock:
            self.mav.send(msg)

    def send_heartbeat(self) -> None:
        m = self.mavlink
        self.send(self.mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def command(self, command: int, *params: float, target_system: int | None = None,
                target_component: int | None = None, timeout: float = 2.0, retries: int = 0):
        """COMMAND_LONG; returns its COMMAND_ACK (or None if none came in ``timeout``)."""
        p = list(params) + [0.0] * (7 - len(params))
        ts = self.target_system if target_system is None else target_system
        tc = self.target_component if target_component is None else target_component
        for attempt in range(retries + 1):
            self.send(self.mav.command_long_encode(ts, tc, command, attempt, *p))
            try:
                return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout, f"ACK of command {command}")
            except AssertionError:
                continue
        return None

    def command_result(self, command: int, *params: float, **kw) -> int | None:
        ack = self.command(command, *params, **kw)
        return None if ack is None else ack.result

    def set_mode(self, main: int, sub: int = 0, **kw) -> int | None:
        """DO_SET_MODE(CUSTOM_MODE_ENABLED | armed, main, sub) as MAVSDK sends it; the ACK result."""
        m = self.mavlink
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        return self.command_result(m.MAV_CMD_DO_SET_MODE, base, main, sub, **kw)

    def stream(self, factory, rate_hz: float) -> SetpointStream:
        s = SetpointStream(self, factory, rate_hz)
        self.streams.append(s)
        return s

    # ------------------------------------------------------------------ setpoint builders

    def attitude_target(self, q=(1.0, 0.0, 0.0, 0.0), thrust: float = 0.5, rates=(0.0, 0.0, 0.0), type_mask: int = 7):
        return self.mav.set_attitude_target_encode(int(time.monotonic() * 1000) & 0xFFFFFFFF, self.target_system,
                                                   self.target_component, type_mask, list(q), *rates, thrust)

    def position_target_local_ned(self, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0),
                                  yaw: float = 0.0, yaw_rate: float = 0.0, type_mask: int = 0x9F8,
                                  frame: int = 1):
        return self.mav.set_position_target_local_ned_encode(
            int(time.monotonic() * 1000) & 0xFFFFFFFF, self.target_system, self.target_component, frame, type_mask,
            *pos, *vel, *acc, yaw, yaw_rate)

    # ------------------------------------------------------------------ parameters

    @staticmethod
    def int_to_wire(value: int) -> float:
        """PX4 byte-wise int32 encoding: the int's bits reinterpreted as the float param_value."""
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]

    @staticmethod
    def wire_to_int(value: float) -> int:
        return struct.unpack("<i", struct.pack("<f", value))[0]

    def param_value(self, m) -> float:
        """A PARAM_VALUE's value, int32 decoded byte-wise (param_type 6)."""
        return float(self.wire_to_int(m.param_value)) if m.param_type == 6 else m.param_value

    def param_set(self, name: str, value: float, param_type: int = 9, timeout: float = 1.0):
        """PARAM_SET (int32 types sent byte-wise); returns the PARAM_VALUE echo or None."""
        wire = self.int_to_wire(value) if param_type == 6 else float(value)
        self.send(self.mav.param_set_encode(self.target_system, self.target_component, name.encode(), wire,
                                            param_type))
        try:
            return self.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout, f"PARAM_VALUE {name}")
        except AssertionError:
            return None

    def param_get(self, name: str, timeout: float = 1.0):
        self.send(self.mav.param_request_read_encode(self.target_system, self.target_component, name.encode(), -1))
        try:
            return self.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout, f"PARAM_VALUE {name}")
        except AssertionError:
            return None

    def param_list(self, timeout: float = 5.0) -> list:
        """PARAM_REQUEST_LIST; every PARAM_VALUE received until all ``param_count`` indexes came."""
        self.send(self.mav.param_request_list_encode(self.target_system, self.target_component))
        got: list = []
        indexes: set = set()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.recv(0.2)
            if m is None or m.get_type() != "PARAM_VALUE":
                continue
            got.append(m)
            indexes.add(m.param_index)
            if len(indexes) >= m.param_count:
                break
        return got

    # ------------------------------------------------------------------ telemetry shortcuts

    def position_ned(self, timeout: float = 2.0):
        m = self.wait("LOCAL_POSITION_NED", timeout=timeout)
        return (m.x, m.y, m.z)

    def close(self) -> None:
        for s in self.streams:
            try:
                s.stop()
            except RuntimeError:
                pass
        self.streams.clear()
        self.conn.close()


class SitlProcess:
    """``python -m sitl --instance N --no-gcs ARGS`` in a subprocess (stderr to a file)."""

    def __init__(self, instance: int, args=(), log_dir: Path | None = None, gcs: bool = False) -> None:
        self.instance = instance
        self.system_id = 1 + instance
        self.local_port = 14580 + instance
        self.remote_port = 14540 + instance
        self.url = f"udpin:127.0.0.1:{self.remote_port}"
        cmd = [sys.executable, "-m", "sitl", "--instance", str(instance), *([] if gcs else ["--no-gcs"]),
               *map(str, args)]
        self.cmd = cmd
        log_dir = Path(log_dir) if log_dir else Path(os.environ.get("TMPDIR", "/tmp"))
        self.stderr_path = log_dir / f"sitl-{instance}-{os.getpid()}-{time.monotonic_ns()}.log"
        self._stderr = open(self.stderr_path, "w+")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO_ROOT),
                                                                         os.environ.get("PYTHONPATH")])))
        self.proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=self._stderr, text=True, env=env)
        # The banner comes after the kernels are compiled or loaded (sitl.vehicle.warm_kernels): on a
        # fresh clone's cold numba cache that is ~17 s of CPU, which took more than 20 s of wall at
        # nice 0 beside two computing workers (2026-12-25, test_sitl_cold_cache). A SITL that does
        # not start at all exits (EOF at once) or is still an error after this bound.
        self.banner = self._read_banner(BANNER_TIMEOUT_S)

    def _read_banner(self, timeout: float) -> str:
        out: list = []
        t = threading.Thread(target=lambda: out.append(self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout)
        if not out or not out[0]:
            self.stop()
            raise RuntimeError(f"SITL {self.cmd} did not start: {self.stderr()}")
        return out[0].strip()

    def stderr(self) -> str:
        if not self._stderr.closed:
            self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGTERM (the CLI's clean stop, it prints its counters), then SIGKILL if needed.
        Idempotent; afterwards :attr:`stdout_tail` holds what it printed after the banner."""
        if self._stderr.closed:
            return self.proc.returncode
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        self.stdout_tail = self.proc.stdout.read() if self.proc.stdout else ""
        if self.proc.stdout:
            self.proc.stdout.close()
        self._stderr.close()
        return self.proc.returncode


#: How long a SITL process may take to print its banner [s] (see SitlProcess).
BANNER_TIMEOUT_S = 120.0


def _process_factory(tmp_dir: Path):
    procs: list[SitlProcess] = []

    def start(instance: int, *args, gcs: bool = False) -> SitlProcess:
        p = SitlProcess(instance, args, tmp_dir, gcs=gcs)
        procs.append(p)
        return p

    return start, procs


@pytest.fixture
def sitl_process(tmp_path):
    """Factory: ``sitl_process(N, "--speedup", 2, ...)`` -> a running :class:`SitlProcess`."""
    start, procs = _process_factory(tmp_path)
    yield start
    for p in procs:
        p.stop()


@pytest.fixture(scope="module")
def module_sitl_process(tmp_path_factory):
    """Module-scoped :func:`sitl_process` (one SITL shared by a module's tests)."""
    start, procs = _process_factory(tmp_path_factory.mktemp("sitl"))
    yield start
    for p in procs:
        p.stop()


@pytest.fixture
def sitl_server():
    """Factory: ``sitl_server(N, speedup=.., params={..}, **SitlConfig kwargs)`` -> a started
    in-process :class:`sitl.mavlink.main.SitlServer` on PX4 instance N's ports (no GCS link).
    Stopped at teardown; a failure inside the server thread fails the test there."""
    servers = []

    def start(instance: int, params: dict | None = None, tcp_port: int | None = None, **config):
        from sitl.mavlink.main import SitlConfig, SitlServer, px4_links
        from sitl.vehicle import SitlVehicle

        vehicle = SitlVehicle()
        for name, value in (params or {}).items():
            why = vehicle.params.set(name, value)
            assert why is None, why
        cfg = SitlConfig(links=px4_links(instance=instance, gcs=False, tcp_port=tcp_port),
                         system_id=1 + instance, **config)
        srv = SitlServer(vehicle, cfg).start()
        servers.append(srv)
        return srv

    yield start
    for srv in servers:
        srv.stop()


@pytest.fixture
def mav_client():
    """Factory: ``mav_client(url, target_system=.., signing_key=..)`` -> :class:`MavClient`, closed at teardown."""
    clients = []

    def connect(url: str, **kw) -> MavClient:
        c = MavClient(url, **kw)
        clients.append(c)
        return c

    yield connect
    for c in clients:
        c.close()


# ===================================================================================================
# Fault injection (issue 14): a realtime SITL process behind tests/faultproxy.py's FaultProxy.
#
# ``fault_link(*sitl_args, up=Impairment(..), down=Impairment(..), seed=0, gcs=False)`` starts
# ``python -m sitl`` (= ``mavquad sitl``) on free loopback ports with its offboard link sending to
# the proxy, and the proxy forwarding to a free port for the client: ``link.url`` is what
# ``mavquad fly --connect`` takes. With ``gcs=True`` the SITL also has a GCS link sending to
# ``link.gcs_url`` (a second pymavlink client: the pilot). Everything is stopped at teardown.
# ===================================================================================================

class FaultLink:
    def __init__(self, sitl: "SitlProcess", proxy, client_port: int, gcs_port: int | None) -> None:
        self.sitl = sitl
        self.proxy = proxy
        self.url = f"udpin:127.0.0.1:{client_port}"
        self.gcs_url = f"udpin:127.0.0.1:{gcs_port}" if gcs_port else None
        self.system_id = 1


@pytest.fixture
def fault_link(tmp_path):
    from faultproxy import FaultProxy, free_udp_port

    made: list = []

    def start(*sitl_args, up=None, down=None, seed: int = 0, gcs: bool = False) -> FaultLink:
        sitl_port, client_port = free_udp_port(), free_udp_port()
        proxy = FaultProxy(sitl_port, client_port, up=up, down=down, seed=seed).start()
        made.append(proxy)
        args = ["--offboard-port", sitl_port, "--offboard-remote", f"127.0.0.1:{proxy.vehicle_side_port}"]
        if "--ready-delay" not in map(str, sitl_args):
            args += ["--ready-delay", 0]  # the faults are the subject: PX4's boot wait is tested elsewhere
        gcs_port = None
        if gcs:
            gcs_port = free_udp_port()
            args += ["--gcs-port", free_udp_port(), "--gcs-remote", f"127.0.0.1:{gcs_port}"]
        sitl = SitlProcess(0, [*args, *sitl_args], tmp_path, gcs=gcs)
        made.append(sitl)
        return FaultLink(sitl, proxy, client_port, gcs_port)

    yield start
    for thing in reversed(made):
        thing.stop()


# ===================================================================================================
# Real autopilots (tests/real_autopilots.py): PX4 v1.15.2 SIH and ArduCopter 4.7.0-dev SITL
#
# ``px4`` / ``arducopter``: one instance per session, shared, booted and ready (PX4: "Ready for
# takeoff!"; ArduCopter: EKF on GPS). A test that fails while using one marks it dirty: the next
# test that asks for it gets a fresh boot. ``px4_fresh`` / ``arducopter_fresh``: a new instance
# per test, just started, NOT waited for (ArduCopter: listening on SERIAL0, its physics not
# started until a client connects). Skipped, with the reason, when the archives or unshare are
# missing. The shared instances start booting as soon as collection finds a test that needs
# them, so PX4's ~40 s boot overlaps the tests that run before. On a failure the test report
# gets the tail of px4.log / sitl.log and the instance's directory is kept (ULogs included);
# otherwise flight logs (~10 MB a minute) are deleted.
# ===================================================================================================

import real_autopilots as _ra  # noqa: E402  (tests/ is on sys.path: rootdir conftest)

_SHARED_AUTOPILOTS: dict = {}
_SHARED_START_ERRORS: dict = {}
_REAL_FAILED = pytest.StashKey[bool]()


def _start_shared(kind: str):
    if kind in _SHARED_START_ERRORS:
        raise RuntimeError(f"the shared {kind} did not start: {_SHARED_START_ERRORS[kind]}")
    ap = _SHARED_AUTOPILOTS.get(kind)
    if ap is None:
        ap = _ra.RealAutopilot(kind, _ra.make_workdir(kind))
        _SHARED_AUTOPILOTS[kind] = ap
        ap.start()
        ap.begin_ready_wait()
    return ap


def pytest_collection_finish(session):
    if session.config.option.collectonly or _is_xdist_worker(session.config):
        return  # an xdist worker starts them when it is given the real autopilots' tests
    _start_real(session)


def _start_real(session) -> None:
    wanted = {_SHARED_KIND[name] for item in session.items for name in getattr(item, "fixturenames", ())
              if name in _SHARED_KIND}
    for kind in sorted(wanted):
        if _ra.unavailable_reason(kind) is None:
            try:
                _start_shared(kind)
            except Exception as e:  # reported by the fixture, in the tests that need it
                _SHARED_START_ERRORS[kind] = repr(e)
    _start_background(session)


def _shared_fixture(kind: str):
    reason = _ra.unavailable_reason(kind)
    if reason:
        pytest.skip(reason)
    ap = _start_shared(kind)
    _HANDED_OUT.add(kind)
    ap.wait_ready(150.0)
    return ap


#: The fixtures of the shared instances: ``px4_booting`` is the shared PX4 while it first boots.
_SHARED_KIND = {"px4": "px4", "arducopter": "arducopter", "px4_booting": "px4"}
#: Kinds whose shared instance some test has had (a booting one is then no longer "booting now").
_HANDED_OUT: set = set()
_HANDED_OUT_LOCK = threading.Lock()


def _booting_shared(kind: str):
    """The shared ``kind`` instance if it is on its first boot, no test has had it and it is not
    ready yet (a test of a booting autopilot then uses the boot the session waits for anyway: one
    PX4 boot, ~40 s of real time, less), else None."""
    if _ra.unavailable_reason(kind) or kind in _SHARED_START_ERRORS:
        return None
    with _HANDED_OUT_LOCK:
        ap = _SHARED_AUTOPILOTS.get(kind)
        if (ap is None or kind in _HANDED_OUT or ap.boots != 1 or not ap.alive or ap.ready_after_s is not None
                or (kind == "px4" and _ra.PX4_READY_LINE in ap.log())):
            return None
        _HANDED_OUT.add(kind)
        return ap


#: "logs kept" lines, said in the terminal summary: a background chain ends while a foreground
#: test runs, and a print then would land in that test's captured stdout (it broke one that
#: parses its own stdout as JSON, in a fresh clone's run)
_KEPT_LOGS: list = []


def _finish_shared(ap) -> None:
    ap.stop()
    if ap.keep:
        _KEPT_LOGS.append(f"{ap.kind}: logs of failed tests kept in {ap.base_dir}")
    else:
        shutil.rmtree(ap.base_dir, ignore_errors=True)


#: the real flights' summary lines (this process's, and an xdist worker's: ``pytest_testnodedown``)
_REAL_SUMMARIES: list = []


def pytest_sessionfinish(session):
    line = _BACKGROUND.summary() if _BACKGROUND is not None else ""
    if line and _is_xdist_worker(session.config):
        session.config.workeroutput["mavquad_real_summary"] = line
    elif line:
        _REAL_SUMMARIES.append(line)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    line = getattr(node, "workeroutput", {}).get("mavquad_real_summary")
    if line:
        _REAL_SUMMARIES.append(line)


def pytest_terminal_summary(terminalreporter):
    for line in _REAL_SUMMARIES:
        terminalreporter.write_line(line)
    for line in _KEPT_LOGS:
        terminalreporter.write_line(line)


@pytest.fixture(scope="session")
def px4():
    """The session's real PX4 (SIH quadrotor), booted and ready; shared by the tests."""
    ap = _shared_fixture("px4")
    yield ap
    _finish_shared(ap)


@pytest.fixture(scope="session")
def arducopter():
    """The session's real ArduCopter SITL ('+' quad), its EKF on GPS; shared by the tests."""
    ap = _shared_fixture("arducopter")
    yield ap
    _finish_shared(ap)


#: How long a shared PX4 may fail its own pre-arm check before a test (its previous flight just
#: landed: "horizontal velocity unstable" clears within seconds) before it is rebooted.
_PREARM_WAIT_S = 30.0
#: The shared instances rebooted because they would not arm, with PX4's reasons (the summary line).
_PREARM_REBOOTS: list = []
#: PX4's sensor voter on a failover ("%s #%i failed: %s%s%s%s%s!", VehicleMagnetometer; "fail:" in
#: voted_sensors_update): the simulated sensor stopped delivering. Seen on PX4 v1.15.2 SIH twice,
#: each just after an arm or a disarm: "MAG #0 failed: TIMEOUT!", then "No valid data from
#: Compass 0 / Baro 0", "Battery unhealthy", again and again,
#: and no arming for good. Between failovers the data comes back, so ``commander check`` may pass
#: in such a window (ci31a: the guard's check passed, the test's arming was refused).
_SENSOR_FAILOVER = re.compile(r"\b(\w+ #\d+) fail(?:ed)?: +([^!\n]*)!")


def _sensor_failovers(ap) -> list:
    """PX4's sensor failovers on this boot's console ("MAG #0: TIMEOUT"), none for another kind."""
    if ap.kind != "px4":
        return []
    return sorted({f"{dev}: {why.strip()}" for dev, why in _SENSOR_FAILOVER.findall(ap.log())})


def _reboot_if_dirty(ap) -> None:
    """The shared autopilot as a test needs it: booted again if a failed test left it in an unknown
    state, or (PX4) if it fails its own pre-arm check for _PREARM_WAIT_S. PX4 SIH's EKF2 learns an
    accelerometer bias over back-to-back flights (accel_bias x -0.04 -> -0.12 m/s^2 over four on one
    boot, 2026-12-25; the check fails beyond 0.75 x EKF2_ABL_LIM + 3 sigma): in ci29 the shared
    instance refused every arming for 200 s after its eighth flight ("Preflight Fail: High
    Accelerometer Bias"). A user power-cycles such a vehicle; the test is of a ready PX4, and the
    bridge's behaviour before PX4 is ready has its own tests (fresh boots). A PX4 whose console shows
    a sensor failover on this boot (``_SENSOR_FAILOVER``) is booted again without asking it."""
    if ap is None:
        return
    failovers = [] if ap.dirty or not ap.alive else _sensor_failovers(ap)
    if failovers:
        # a boot whose simulated sensors have stopped once does it again: no test of it is sound
        _PREARM_REBOOTS.append(f"{ap.kind} boot {ap.boots}: sensor failover ({', '.join(failovers)})")
        _ra.say(f"(the shared {ap.kind} reported a sensor failover on its console: {', '.join(failovers)}; "
                "booted again)")
        ap.dirty = True
    if not ap.dirty and ap.kind == "px4" and ap.alive:
        deadline = time.monotonic() + _PREARM_WAIT_S
        while not (verdict := ap.preflight_check())[0] and time.monotonic() < deadline:
            time.sleep(1.0)
        if not verdict[0]:
            _PREARM_REBOOTS.append(f"{ap.kind} boot {ap.boots}: {', '.join(verdict[1]) or 'no reason printed'}")
            _ra.say(f"(the shared {ap.kind} failed its own pre-arm check for {_PREARM_WAIT_S:g} s: "
                    f"{', '.join(verdict[1]) or 'no reason printed'}; booted again)")
            ap.dirty = True
    if ap.dirty:
        ap.restart()
        ap.begin_ready_wait()
        ap.wait_ready(150.0)


@pytest.fixture(autouse=True)
def _reboot_dirty_shared_autopilot(request):
    """A shared autopilot a failed test may have left flying is rebooted before its next use."""
    for kind in ("px4", "arducopter"):
        if kind in request.fixturenames:
            _reboot_if_dirty(_SHARED_AUTOPILOTS.get(kind))
    yield


def _fresh_fixture(kind: str, tmp_path):
    reason = _ra.unavailable_reason(kind)
    if reason:
        pytest.skip(reason)
    ap = _ra.RealAutopilot(kind, tmp_path / kind)
    try:
        ap.start()
        ap.wait_listening()
        yield ap
    finally:
        ap.stop()


@pytest.fixture
def px4_fresh(tmp_path):
    """A real PX4 booting now (not ready: arming is refused for its first ~40 s); this test's own."""
    yield from _fresh_fixture("px4", tmp_path)


@pytest.fixture
def px4_booting(tmp_path):
    """A real PX4 booting now (not ready: arming is refused for its first ~40 s): the session's
    shared one if no test has had it yet and it is still booting (the first of its chain, flown in
    the background from the collection on), else one of this test's own. A test of it leaves it
    landed and disarmed, as any user of the shared instance."""
    ap = _booting_shared("px4")
    if ap is not None:
        yield ap
    else:
        yield from _fresh_fixture("px4", tmp_path)


@pytest.fixture
def arducopter_fresh(tmp_path):
    """A real ArduCopter started now; its physics and EKF start when the first client connects."""
    yield from _fresh_fixture("arducopter", tmp_path)


def _after_real_test(aps, failed: bool, sound: bool) -> list:
    """A failed test keeps the autopilots' logs and (unless it only missed a target: the vehicle is
    landed and disarmed) marks them dirty; returns the report sections (their logs' tails). A
    passed one deletes the flight logs (~10 MB a minute)."""
    sections = []
    for ap in aps:
        if failed:
            ap.keep = True
            ap.dirty = ap.dirty or not sound
            ap.preserve_flight_logs()
            sections.append((f"{ap.kind} log, last lines (directory kept: {ap.workdir})", ap.tail(60)))
        else:
            ap.delete_flight_logs()
    return sections


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    done = _BACKGROUND.results.get(item.nodeid) if _BACKGROUND is not None else None
    if done is not None:  # flown in the background: its autopilots were seen to there
        if rep.failed and rep.when == "call":
            rep.sections.extend(done.sections)
        return
    aps = [v for v in getattr(item, "funcargs", {}).values() if isinstance(v, _ra.RealAutopilot)]
    if not aps:
        return
    if rep.failed and rep.when in ("setup", "call"):
        item.stash[_REAL_FAILED] = True
        sound = call.excinfo is not None and call.excinfo.errisinstance(_ra.TargetMissed)
        rep.sections.extend(_after_real_test(aps, True, sound))
    elif rep.when == "teardown" and not item.stash.get(_REAL_FAILED, False):
        _after_real_test(aps, False, False)


# ---------------------------------------------------------------------------------------------------
# Real flights in the background
#
# A real autopilot runs in real time only: its flights wait on the clock, not on the CPU (~15 min
# of them in tests/test_real_*.py and tests/test_differential_px4.py). So from the end of
# collection the bodies of those tests run in background threads, while the other tests run in
# the main thread: one chain per autopilot instance (the shared ``px4``, the shared
# ``arducopter``, the fresh boots of each kind), in collection order, at most MAVQUAD_REAL_JOBS
# (default 2) flights at a time. Each such test, when pytest reaches it, waits for its body and
# reports what it did in its usual place: its traceback, skip, output and warnings (replayed).
# MAVQUAD_REAL_JOBS=0 runs them in the foreground as plain tests. A test whose fixtures the
# background cannot give (only these: the five autopilot fixtures, tmp_path, tmp_path_factory,
# parameters) runs in the foreground, and so do all the tests sharing its autopilot.
# ---------------------------------------------------------------------------------------------------

_AUTOPILOT_FIXTURES = {"px4": "px4", "arducopter": "arducopter", "px4_fresh": "px4", "arducopter_fresh": "arducopter",
                       "px4_booting": "px4"}
_BACKGROUND_ARGS = set(_AUTOPILOT_FIXTURES) | {"tmp_path", "tmp_path_factory"}
#: Flights at a time. Two: the shared PX4's chain (its boot and 11 tests, ~540 s) in one slot, the
#: shared ArduCopter's and the fresh boots' (~550 s) in the other. Three were tried (2026-12-25,
#: ci23-ci26): the real flights ended no earlier (541-565 s after the collection, against 549-560 s
#: with two), since the shared PX4's chain is the end either way, and a third flight at once costs
#: ~0.3 of a core more while the suite is short of CPU (the autopilot 0.1-0.17, the bridge ~0.14).
_REAL_JOBS = 2
_BACKGROUND_WAIT_S = 45 * 60.0  # no test body ends later than this after collection (each wait is bounded)


class _BackgroundTest:
    def __init__(self) -> None:
        self.done = threading.Event()
        self.exc: BaseException | None = None
        self.lines: list = []
        self.warnings: list = []
        self.sections: list = []
        self.wall_s = 0.0
        self.start_s = 0.0  # after the collection
        self.chain = ""


#: What a background test takes, for the order of the chains (measured on a quiet machine,
#: 2026-12-24: the shared instances' 18 tests 37-44 s each, a fresh boot's 79-100 s with its boot)
_SHARED_TEST_S, _FRESH_TEST_S = 42.0, 90.0


class _LongestChainFirst:
    """At most ``n`` flights at a time; a free slot goes to the waiting chain with the most work
    left (longest processing time first). With plain first-come slots the shared PX4's chain, the
    longest (11 tests, ~480 s), waited behind the fresh boots and the suite ended ~140 s after
    its real flights could have (681 s against 540 s, the real tests alone)."""

    def __init__(self, n: int) -> None:
        self.free = n
        self.cond = threading.Condition()
        self.waiting: dict = {}  # chain -> work left [s]

    @contextlib.contextmanager
    def slot(self, chain: str, work_left_s: float, after_s: float = 0.0):
        """A slot for one flight of ``chain`` (``work_left_s`` of work left, this flight included);
        ``after_s``: its work left after this flight, for which it queues again as it frees the
        slot, in the same step. Otherwise a chain between two of its flights is not waiting, and
        the slot it frees goes to any chain that is, however short (the shared PX4's chain then
        sat out the fresh ArduCopter's 84 s flight: its flights ended 553 s after the collection,
        81 s more than its own 472 s, a -n 3 run of 2026-12-25)."""
        first = lambda: max(self.waiting, key=lambda k: (self.waiting[k], k))  # noqa: E731
        with self.cond:
            self.waiting[chain] = work_left_s
            while not (self.free > 0 and first() == chain):
                self.cond.wait()
            del self.waiting[chain]
            self.free -= 1
            # the next longest may take a slot still free (all chains queue at the start)
            self.cond.notify_all()
        try:
            yield
        finally:
            with self.cond:
                if after_s > 0:
                    self.waiting[chain] = after_s
                self.free += 1
                self.cond.notify_all()

    def queue(self, work_s: dict) -> None:
        """Chains (``{chain: work [s]}``) that will ask for slots, counted as waiting from now."""
        with self.cond:
            self.waiting.update(work_s)

    def leave(self, chain: str) -> None:
        """``chain`` will not ask again (it stopped early): no longer counted as waiting."""
        with self.cond:
            if self.waiting.pop(chain, None) is not None:
                self.cond.notify_all()


class _RealFlights:
    def __init__(self, session, items) -> None:
        self.config = session.config
        self.slots = _LongestChainFirst(max(1, int(os.environ.get("MAVQUAD_REAL_JOBS", str(_REAL_JOBS)))))
        self.stopping = threading.Event()
        self.started = time.monotonic()
        self.results = {item.nodeid: _BackgroundTest() for item in items}
        chains: dict = {}
        for item in items:
            names = set(item._fixtureinfo.argnames)
            shared = [_SHARED_KIND[n] for n in names if n in _SHARED_KIND]
            chains.setdefault(shared[0] if shared else "fresh " + _AUTOPILOT_FIXTURES[
                next(n for n in names if n in _AUTOPILOT_FIXTURES)], []).append(item)
            item.setup = lambda: None  # no fixtures in the main thread: the background holds them
            item.runtest = (lambda it: lambda: self.report(it))(item)
        # every chain queues before any thread runs: the first thread to ask would otherwise take a
        # slot whatever its length (the shared PX4's, the longest, waited 78 s for the fresh
        # ArduCopter's flight: the real tests alone, 2026-12-25). Between two of its flights a chain
        # hands its slot over in one step (``slot(..., after_s)``), so it flies back to back while it
        # has the most work left. (ci29's shared PX4 refused to arm after eight such flights: PX4's
        # own pre-arm check now guards each use, ``_reboot_if_dirty``.)
        self.slots.queue({key: len(chain) * self._per_test_s(key) for key, chain in chains.items()})
        self.threads = [threading.Thread(target=self._chain, args=(key, chain), name=f"real flights: {key}",
                                         daemon=True) for key, chain in chains.items()]
        for t in self.threads:
            t.start()

    @staticmethod
    def eligible(items) -> list:
        if int(os.environ.get("MAVQUAD_REAL_JOBS", str(_REAL_JOBS))) <= 0:
            return []
        from _pytest.skipping import evaluate_skip_marks  # a test pytest will skip is not flown

        real = [it for it in items if isinstance(it, pytest.Function)
                and any(n in _AUTOPILOT_FIXTURES for n in it.fixturenames) and evaluate_skip_marks(it) is None]
        ok = [it for it in real if set(it._fixtureinfo.argnames) - set(getattr(
            getattr(it, "callspec", None), "params", {})) <= _BACKGROUND_ARGS
            and not inspect.iscoroutinefunction(it.obj)]
        # a foreground test on a shared autopilot would fly it beside the background: keep all its users here
        foreground_shared = {_SHARED_KIND[n] for it in real if it not in ok for n in it.fixturenames
                             if n in _SHARED_KIND}
        return [it for it in ok if not foreground_shared & {_SHARED_KIND.get(n) for n in it.fixturenames}]

    def _chain(self, key: str, chain: list) -> None:
        shared = None
        try:
            for i, item in enumerate(chain):
                if self.stopping.is_set():
                    self.results[item.nodeid].exc = pytest.skip.Exception("the test session ended first")
                    self.results[item.nodeid].done.set()
                    continue
                per_test_s = self._per_test_s(key)
                left = len(chain) - i
                with self.slots.slot(key, left * per_test_s, (left - 1) * per_test_s):
                    self.results[item.nodeid].chain = key
                    shared = self._run(item) or shared
        finally:
            self.slots.leave(key)
            if shared is not None:
                _finish_shared(shared)

    @staticmethod
    def _per_test_s(key: str) -> float:
        return _FRESH_TEST_S if key.startswith("fresh ") else _SHARED_TEST_S

    def _run(self, item):
        res = self.results[item.nodeid]
        factory = self.config._tmp_path_factory
        closers, aps, shared = [], [], None
        _ra.background.lines, _ra.background.warnings = res.lines, res.warnings
        t0 = time.monotonic()
        res.start_s = t0 - self.started
        try:
            kwargs = {}
            params = getattr(getattr(item, "callspec", None), "params", {})
            for name in item._fixtureinfo.argnames:
                if name in params:
                    kwargs[name] = params[name]
                elif name == "tmp_path_factory":
                    kwargs[name] = factory
                elif name == "tmp_path":
                    kwargs[name] = _own_tmp_path(item, factory)
                elif name in ("px4", "arducopter"):
                    ap = _shared_fixture(name)
                    _reboot_if_dirty(ap)
                    kwargs[name] = shared = ap
                    aps.append(ap)
                elif name == "px4_booting" and (ap := _booting_shared("px4")) is not None:
                    kwargs[name] = shared = ap
                    aps.append(ap)
                else:
                    fresh = _fresh_fixture(_AUTOPILOT_FIXTURES[name], _own_tmp_path(item, factory))
                    kwargs[name] = next(fresh)
                    closers.append(fresh.close)
                    aps.append(kwargs[name])
            item.obj(**kwargs)
            res.sections = _after_real_test(aps, False, False)
        except BaseException as e:  # noqa: BLE001 - given back to pytest in the main thread
            res.exc = e
            if not isinstance(e, pytest.skip.Exception):
                res.sections = _after_real_test(aps, True, isinstance(e, _ra.TargetMissed))
        finally:
            for close in reversed(closers):
                try:
                    close()
                except Exception as e:  # noqa: BLE001
                    res.exc = res.exc or e
            _ra.background.lines = _ra.background.warnings = None
            res.wall_s = time.monotonic() - t0
            res.done.set()
        return shared

    def report(self, item) -> None:
        res = self.results[item.nodeid]
        if not res.done.wait(max(1.0, self.started + _BACKGROUND_WAIT_S - time.monotonic())):
            raise AssertionError(f"flown in the background, it did not end within {_BACKGROUND_WAIT_S:g} s "
                                 f"of the collection ({threading.enumerate()})")
        print(f"(flown in the background: {res.wall_s:.1f} s)")
        for line in res.lines:
            print(line)
        for w in res.warnings:  # where the test is, not here
            warnings.warn_explicit(w, type(w), str(item.path), (item.location[1] or 0) + 1)
        if res.exc is not None:
            raise res.exc

    def stop(self) -> None:
        self.stopping.set()

    def summary(self) -> str:
        """One line for the terminal summary: how long the real flights took, chain by chain (the
        suite cannot end before its last background flight)."""
        done = [r for r in self.results.values() if r.done.is_set() and r.chain]
        if not done:
            return ""
        chains: dict = {}
        for r in done:
            n, busy, start, end = chains.get(r.chain, (0, 0.0, math.inf, 0.0))
            chains[r.chain] = (n + 1, busy + r.wall_s, min(start, r.start_s), max(end, r.start_s + r.wall_s))
        last = max(end for *_, end in chains.values())
        rebooted = (f"; booted again (their own pre-arm check failing, or a sensor failover): {'; '.join(_PREARM_REBOOTS)}"
                    if _PREARM_REBOOTS else "")
        return (f"real autopilots: {len(done)} tests flown in the background, the last ended {last:.0f} s after the "
                "collection; " + "; ".join(f"{k}: {n} tests, {busy:.0f} s (from {start:.0f} to {end:.0f} s)"
                                           for k, (n, busy, start, end) in sorted(chains.items())) + rebooted)


def _own_tmp_path(item, factory) -> Path:
    """What pytest's tmp_path fixture would give the test (its name, numbered). Called from the
    background threads too: pytest's TempPathFactory.mktemp checks its argument with
    ``(basetemp / name).resolve().parent == basetemp``, which failed once there ("is not a
    normalized and relative path", a fresh clone under /tmp, 2026-12-24) for a plain name; the
    same directory is then made directly."""
    name = re.sub(r"[\W]", "_", item.name)[:30]
    try:
        return factory.mktemp(name, numbered=True)
    except ValueError:
        import tempfile

        return Path(tempfile.mkdtemp(prefix=f"{name}-", dir=factory.getbasetemp()))


_BACKGROUND: _RealFlights | None = None


def _start_background(session) -> None:
    global _BACKGROUND
    items = _RealFlights.eligible(session.items)
    if items:
        # pytest makes its base temporary directory at the first call, with mkdir(exist_ok=False):
        # made here, before the threads, not by a background thread and the foreground's first
        # tmp_path at once (FileExistsError, fresh-clone ci17, 2026-12-25)
        session.config._tmp_path_factory.getbasetemp()
        _BACKGROUND = _RealFlights(session, items)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """In an xdist worker: the first test of the real autopilots' group given to it starts the
    autopilots and the background flights (the whole group comes to this worker)."""
    global _REAL_STARTED
    _await_kernel_warmup()
    group = item.get_closest_marker("xdist_group")
    if (not _REAL_STARTED and _is_xdist_worker(item.config)
            and group is not None and group.args and group.args[0] == _REAL_GROUP):
        _REAL_STARTED = True
        _start_real(item.session)


_REAL_STARTED = False


def pytest_unconfigure(config):
    _end_kernel_warmup()
    if _BACKGROUND is not None:
        _BACKGROUND.stop()
    _ra.stop_all()
