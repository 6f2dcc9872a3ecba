"""Real autopilots for the tests: PX4 v1.15.2 (SIH quadrotor) and ArduCopter 4.7.0-dev SITL.

The built-in SITL is this project's own emulation of PX4 and can agree with the bridge on a
mistake; these two cannot. Their archives are read from ``$MAVQUAD_AUTOPILOTS`` (default
``<repo>/../shared/autopilots``, its README says how they were built and what was measured on
them). ``tests/conftest.py`` registers the fixtures ``px4``, ``px4_fresh``, ``px4_booting``,
``arducopter`` and ``arducopter_fresh`` on top of :class:`RealAutopilot`.

Both autopilots bind every interface, so each instance runs in its own network namespace
(``unshare -n``, loopback up), held open by a ``sleep infinity``; :meth:`RealAutopilot.run` and
:meth:`RealAutopilot.popen` run a client command inside it with ``nsenter -n``, so nothing
leaves that namespace's 127.0.0.1 and two instances never see each other. The namespace also
has a private ``/tmp`` (mount namespace; only the autopilot enters it): PX4 keeps its instance
lock and command socket at ``/tmp/px4_lock-0`` / ``/tmp/px4-sock-0``, which two PX4s (ours,
or another user's on the same machine) would otherwise fight over.

Every wait is bounded; :meth:`RealAutopilot.stop` kills everything the instance started
(process groups; the processes also die with the test process, ``PR_SET_PDEATHSIG``).

Run as a script, this module is also the small pymavlink client the tests start inside a
namespace (``python tests/real_autopilots.py watch|land|wait-ready ...``, see :func:`main`).
"""

from __future__ import annotations

import atexit
import ctypes
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
ENV_VAR = "MAVQUAD_AUTOPILOTS"
#: Every controller x interface pairing on each autopilot, not only the default suite's. By
#: default PX4 flies the HOSMC rates mission (its hardest pairing) and ArduCopter the HOSMC
#: attitude and PID rates ones (its HOSMC rates flight is the known weak one: 0.33-1.18 m final
#: error measured, docs/real_autopilots.md), beside each fresh boot's PID attitude; the others
#: add ~1 min of real time each and fly with MAVQUAD_REAL_ALL=1.
ALL_FLIGHTS = os.environ.get("MAVQUAD_REAL_ALL", "") not in ("", "0")
_DEFAULT_PAIRINGS = {"px4": {("hosmc", "rates")}, "arducopter": {("hosmc", "attitude"), ("pid", "rates")}}


def pairings(kind: str) -> list:
    """The (controller, interface) pairings flown on a ready ``kind`` autopilot."""
    import pytest

    extended = pytest.mark.skipif(not ALL_FLIGHTS, reason="one more real-time flight: MAVQUAD_REAL_ALL=1 flies it")
    return [pytest.param(c, i, marks=() if (c, i) in _DEFAULT_PAIRINGS[kind] else extended)
            for c, i in (("hosmc", "rates"), ("hosmc", "attitude"), ("pid", "rates"))]

#: kind -> (archive file name, directory it unpacks to)
ARCHIVES = {
    "px4": ("px4-v1.15.2-sitl.tar.xz", "px4-v1.15.2-sitl"),
    "arducopter": ("arducopter-4.7.0-dev-sitl.tar.xz", "arducopter-4.7.0-dev-sitl"),
}

#: PX4's "ready" line: commander prints it when every arming check passes (~40 s after boot).
PX4_READY_LINE = "Ready for takeoff!"
#: ArduCopter's STATUSTEXT when its EKF starts using GPS (~41 s after its first client connects);
#: home and LOCAL_POSITION_NED exist from then on and arming is accepted at once.
ARDUPILOT_READY_TEXT = "is using GPS"
#: ArduCopter SITL's home (the autotest's CMAC field), as ../shared/autopilots/README.md starts it.
ARDUPILOT_HOME = "-35.363261,149.165230,584,353"

PX4_MAIN_MODE_OFFBOARD = 6  # px4_custom_mode.h
ARDUCOPTER_MODE_GUIDED, ARDUCOPTER_MODE_LAND = 4, 9
MAV_MODE_FLAG_SAFETY_ARMED = 128

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """preexec_fn: the child gets SIGKILL when the test process dies (even by SIGKILL), so an
    interrupted run never leaves an autopilot flying in the background."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except Exception:
        pass


def autopilots_dir() -> Path:
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else REPO_ROOT.parent / "shared" / "autopilots"


_NAMESPACE_PROBE: list = []  # cached reason (or None) of the one unshare probe


def _namespace_unavailable() -> str | None:
    if not _NAMESPACE_PROBE:
        reason = None
        missing = [t for t in ("unshare", "nsenter", "ip", "tar") if shutil.which(t) is None]
        if missing:
            reason = f"{', '.join(missing)} not found (util-linux / iproute2)"
        else:
            try:
                r = subprocess.run(["unshare", "-n", "-m", "--propagation", "private", "--", "sh", "-c",
                                    "ip link set lo up && mount -t tmpfs tmpfs /tmp"],
                                   stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=20)
                if r.returncode != 0:
                    reason = (f"no permission for a private network namespace (unshare -n -m: "
                              f"{(r.stderr or r.stdout).strip() or 'exit ' + str(r.returncode)}; needs root)")
            except (OSError, subprocess.SubprocessError) as e:
                reason = f"unshare failed: {e}"
        _NAMESPACE_PROBE.append(reason)
    return _NAMESPACE_PROBE[0]


def unavailable_reason(kind: str) -> str | None:
    """Why the real ``kind`` cannot run here (for pytest.skip), or None."""
    archive = autopilots_dir() / ARCHIVES[kind][0]
    if not archive.is_file():
        return (f"real {kind}: archive {archive} not found (set {ENV_VAR} to the directory holding "
                f"{ARCHIVES[kind][0]})")
    why = _namespace_unavailable()
    if why:
        return f"real {kind}: {why}"
    return None


def _kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL, wait_s: float = 5.0) -> None:
    """Signal ``proc``'s process group (it leads one: start_new_session) and reap it."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        except PermissionError:
            proc.send_signal(sig)
    try:
        proc.wait(wait_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(wait_s)


_LIVE: "set[RealAutopilot]" = set()
_LIVE_LOCK = threading.Lock()


@atexit.register
def stop_all() -> None:
    """Stop every instance still running (the session's last resort, also on Ctrl-C)."""
    with _LIVE_LOCK:
        live = list(_LIVE)
    for ap in live:
        try:
            ap.stop()
        except Exception:
            pass


#: A passed test's flight logs are deleted but the newest this many (~40 s flights: ~7 MB each)
NEWEST_LOGS_KEPT = 8


class CommandTimeout(AssertionError):
    """A command run beside the autopilot did not end in time (it was killed)."""


class RealAutopilot:
    """One real autopilot in its own network namespace and working directory.

    ``kind`` is "px4" or "arducopter". ``url`` is the client URL a bridge connects with
    (PX4: its onboard/offboard link, UDP 14540; ArduCopter: SERIAL0, TCP 5760), ``gcs_url`` a
    second link for an observer (PX4: its GCS link, UDP 14550; ArduCopter: SERIAL1, TCP 5762).
    ``workdir`` holds the unpacked archive and the autopilot's own directory (PX4 ``rootfs/``:
    parameters.bson, log/*.ulg, px4.log; ArduCopter ``wd/``: eeprom.bin, logs/, sitl.log).
    """

    def __init__(self, kind: str, workdir: Path, archive_dir: Path | None = None,
                 boot_params: dict | None = None) -> None:
        if kind not in ARCHIVES:
            raise ValueError(f"unknown autopilot {kind!r} (px4 or arducopter)")
        if boot_params and kind != "arducopter":
            raise ValueError("boot_params: ArduCopter only (its --defaults file); set PX4's with param_set")
        self.kind = kind
        #: ArduCopter parameters it boots with (added to its --defaults file): the ones it reads only
        #: at boot, e.g. VISO_TYPE (tests/test_real_external_position.py)
        self.boot_params = dict(boot_params or {})
        self.archive_dir = Path(archive_dir) if archive_dir else autopilots_dir()
        self.base_dir = Path(workdir)
        self.workdir = self.base_dir
        if kind == "px4":
            self.url, self.gcs_url = "udpin:0.0.0.0:14540", "udpin:0.0.0.0:14550"
        else:
            self.url, self.gcs_url = "tcp:127.0.0.1:5760", "tcp:127.0.0.1:5762"
        self.keep = False  # keep flight logs (ULog/dataflash) at cleanup: a test using it failed
        self.dirty = False  # a test left it in an unknown state: restart before reuse
        self.started_at: float | None = None  # time.monotonic() of the autopilot's start
        self.started_at_unix: float | None = None  # and time.time() (tlog records are Unix time)
        self.ready_after_s: float | None = None
        self.boots = 0
        self._holder: subprocess.Popen | None = None
        self._proc: subprocess.Popen | None = None
        self._log_file = None
        self._clients: list[subprocess.Popen] = []
        self._ready_probe: subprocess.Popen | None = None
        self._preserved_logs: set[Path] = set()
        self.log_path: Path | None = None
        self.ap_dir: Path | None = None

    # ------------------------------------------------------------------ paths

    @property
    def dist_dir(self) -> Path:
        return self.workdir / ARCHIVES[self.kind][1]

    def __repr__(self) -> str:
        return f"RealAutopilot({self.kind}, {self.workdir}, running={self.alive})"

    # ------------------------------------------------------------------ start / stop

    def start(self) -> "RealAutopilot":
        """Unpack a fresh copy, create the namespace and start the autopilot (not waited for)."""
        if self._proc is not None:
            raise RuntimeError(f"{self} already started")
        self.boots += 1
        # every boot gets a fresh directory: PX4 keeps its parameters in rootfs/parameters.bson
        self.workdir = self.base_dir if self.boots == 1 else self.base_dir / f"boot{self.boots}"
        self.workdir.mkdir(parents=True, exist_ok=True)
        archive = self.archive_dir / ARCHIVES[self.kind][0]
        r = subprocess.run(["tar", "xJf", str(archive), "-C", str(self.workdir)], capture_output=True, text=True,
                           timeout=120)
        if r.returncode != 0:
            raise RuntimeError(f"could not unpack {archive}: {r.stderr.strip()}")
        if self.boot_params:
            with open(self.dist_dir / "copter.parm", "a") as defaults:
                defaults.write("".join(f"\n{name} {value}" for name, value in self.boot_params.items()) + "\n")
        self.ap_dir = self.workdir / ("rootfs" if self.kind == "px4" else "wd")
        self.ap_dir.mkdir(exist_ok=True)
        self.log_path = self.ap_dir / ("px4.log" if self.kind == "px4" else "sitl.log")
        with _LIVE_LOCK:
            _LIVE.add(self)
        try:
            self._start_namespace()
            dist = f"../{ARCHIVES[self.kind][1]}"
            if self.kind == "px4":
                argv = [f"{dist}/bin/px4", "-d", f"{dist}/etc"]
                env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
            else:
                argv = [f"{dist}/arducopter", "--model", "+", "--speedup", "1", "-w", "--defaults",
                        f"{dist}/copter.parm", "-I0", "--home", ARDUPILOT_HOME]
                env = dict(os.environ)
            self._log_file = open(self.log_path, "wb")
            self._proc = subprocess.Popen(self._enter(mount=True, cwd=self.ap_dir) + argv, stdin=subprocess.DEVNULL,
                                          stdout=self._log_file, stderr=subprocess.STDOUT, env=env,
                                          start_new_session=True, preexec_fn=_die_with_parent)
            self.started_at = time.monotonic()
            self.started_at_unix = time.time()
            self.ready_after_s = None
        except BaseException:
            self.stop()
            raise
        return self

    def _start_namespace(self) -> None:
        # The holder: a private network namespace with loopback up, and a private mount namespace
        # whose /tmp is a fresh tmpfs (PX4's lock and socket) with our working directory bound back
        # at its own path (it may itself lie under /tmp). "ready" once all of that is done.
        script = ('ip link set lo up && exec 3<"$1" && mount -t tmpfs tmpfs /tmp && mkdir -p "$1" '
                  '&& mount --no-canonicalize --bind /proc/self/fd/3 "$1" && exec 3<&- '
                  '&& echo ready && exec sleep infinity')
        self._holder = subprocess.Popen(["unshare", "-n", "-m", "--propagation", "private", "--", "sh", "-c", script,
                                         "sh", str(self.workdir)], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, start_new_session=True,
                                        preexec_fn=_die_with_parent)
        line: list = []
        t = threading.Thread(target=lambda: line.append(self._holder.stdout.readline()), daemon=True)
        t.start()
        t.join(20.0)
        if not line or line[0].strip() != "ready":
            err = ""
            if self._holder.poll() is not None:
                err = self._holder.stderr.read()
            raise RuntimeError(f"could not create the network namespace for {self.kind}: {err.strip() or 'timed out'}")

    def _enter(self, mount: bool = False, cwd: Path | None = None) -> list[str]:
        """The nsenter prefix entering the holder's network (and with ``mount``, mount) namespace.
        nsenter execs the command itself (no fork), so a Popen's pid is the command's."""
        if self._holder is None or self._holder.poll() is not None:
            raise RuntimeError(f"the namespace of {self.kind} is gone")
        argv = ["nsenter", "-t", str(self._holder.pid), "-n"]
        if mount:
            # entering a mount namespace resets the working directory: give it explicitly
            argv += ["-m", f"--wd={cwd or self.ap_dir}"]
        return argv + ["--"]

    def stop_autopilot(self, sig: int = signal.SIGKILL) -> None:
        """Stop the autopilot process only (the namespace and the clients in it stay): the link
        closing under a client. Returns once it is gone."""
        if self._proc is not None and self._proc.poll() is None:
            _kill_group(self._proc, sig)

    def stop(self) -> None:
        """Stop the clients, the autopilot (SIGTERM, then SIGKILL) and the namespace. Idempotent."""
        for p in self._clients:
            _kill_group(p)
        self._clients.clear()
        if self._ready_probe is not None:
            _kill_group(self._ready_probe)
            self._ready_probe = None
        if self._proc is not None:
            if self._proc.poll() is None:
                try:
                    os.killpg(self._proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
                try:
                    self._proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    pass
            _kill_group(self._proc)
            self._proc = None
        if self._holder is not None:
            _kill_group(self._holder)
            for f in (self._holder.stdout, self._holder.stderr):
                if f:
                    f.close()
            self._holder = None
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        with _LIVE_LOCK:
            _LIVE.discard(self)

    def restart(self) -> "RealAutopilot":
        """A fresh boot (new directory, default parameters) of the same kind."""
        self.stop()
        self.dirty = False
        return self.start()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    # ------------------------------------------------------------------ log

    def log(self) -> str:
        """The autopilot's console output so far."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")

    def tail(self, lines: int = 40) -> str:
        text = self.log().splitlines()
        return "\n".join(text[-lines:])

    def wait_log(self, substring: str, timeout_s: float) -> float:
        """Wait until ``substring`` is in the log; returns the seconds since the autopilot started.
        AssertionError (with the log's tail) on timeout or if the autopilot exits first."""
        deadline = time.monotonic() + timeout_s
        while True:
            if substring in self.log():
                return time.monotonic() - (self.started_at or time.monotonic())
            if not self.alive:
                raise AssertionError(f"{self.kind} is not running (exit {self._proc and self._proc.returncode}) "
                                     f"while waiting for {substring!r}; its log ends:\n{self.tail()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{self.kind}: {substring!r} not in its log after {timeout_s:g} s; it ends:\n"
                                     f"{self.tail()}")
            time.sleep(0.2)

    # ------------------------------------------------------------------ readiness

    def begin_ready_wait(self) -> None:
        """Start what readiness needs without waiting for it. ArduCopter starts its physics (and
        its EKF's ~41 s) only when the first client connects on SERIAL0: connect one now."""
        if self.kind == "arducopter" and self._ready_probe is None and self.ready_after_s is None:
            self.wait_log("Waiting for connection", 30.0)
            self._ready_probe = self.popen([sys.executable, __file__, "wait-ready", self.url, "--timeout", "150"],
                                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def wait_ready(self, timeout_s: float = 150.0) -> float:
        """Wait until the autopilot accepts arming; returns the seconds it took from its start."""
        if self.ready_after_s is not None:
            return self.ready_after_s
        if self.kind == "px4":
            self.ready_after_s = self.wait_log(PX4_READY_LINE, timeout_s)
            return self.ready_after_s
        self.begin_ready_wait()
        probe = self._ready_probe
        try:
            out, _ = probe.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(probe)
            out = probe.stdout.read() if probe.stdout else ""
            probe.returncode = probe.returncode if probe.returncode is not None else -9
        self._ready_probe = None
        if probe.returncode != 0:
            raise AssertionError(f"arducopter not ready (EKF on GPS) within {timeout_s:g} s: {out.strip()[-2000:]}\n"
                                 f"its log ends:\n{self.tail()}")
        self.ready_after_s = time.monotonic() - self.started_at
        return self.ready_after_s

    def wait_listening(self, timeout_s: float = 30.0) -> None:
        """ArduCopter: wait until SERIAL0 accepts a connection (a client connecting earlier is refused)."""
        if self.kind == "arducopter":
            self.wait_log("Waiting for connection", timeout_s)

    # ------------------------------------------------------------------ commands beside it

    def popen(self, argv, **kw) -> subprocess.Popen:
        """Start ``argv`` inside the autopilot's network namespace (stopped by :meth:`stop`)."""
        kw.setdefault("stdin", subprocess.DEVNULL)
        kw.setdefault("start_new_session", True)
        kw.setdefault("preexec_fn", _die_with_parent)
        p = subprocess.Popen(self._enter() + [str(a) for a in argv], **kw)
        self._clients = [c for c in self._clients if c.poll() is None]
        self._clients.append(p)
        return p

    def run(self, argv, timeout_s: float, **popen_kw) -> subprocess.CompletedProcess:
        """Run ``argv`` inside the namespace to its end; stdout/stderr captured as text unless
        given. :class:`CommandTimeout` (after killing it) if it takes longer than ``timeout_s``."""
        popen_kw.setdefault("stdout", subprocess.PIPE)
        popen_kw.setdefault("stderr", subprocess.PIPE)
        popen_kw.setdefault("text", True)
        p = self.popen(argv, **popen_kw)
        try:
            out, err = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(p)
            out, err = p.communicate(timeout=10)
            raise CommandTimeout(f"{' '.join(map(str, argv))} did not end within {timeout_s:g} s (killed)\n"
                                 f"--- its stderr ends:\n{_tail_text(err)}\n--- its stdout ends:\n{_tail_text(out)}\n"
                                 f"--- {self.kind}'s log ends:\n{self.tail()}") from None
        return subprocess.CompletedProcess(p.args, p.returncode, out, err)

    # ------------------------------------------------------------------ PX4 parameters

    def _px4_shell(self, command: str, *args: str) -> subprocess.CompletedProcess:
        """``command args`` at the px4 shell, as ``bin/px4-COMMAND`` runs it from its rootfs."""
        if self.kind != "px4":
            raise TypeError(f"px4-{command}: PX4 only")
        # px4-<command> talks to the running px4 through /tmp/px4-sock-0: inside the private /tmp
        return subprocess.run(self._enter(mount=True, cwd=self.ap_dir) + [f"../{ARCHIVES['px4'][1]}/bin/px4-{command}",
                                                                          *args],
                              stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=20)

    def _px4_param(self, *args: str) -> str:
        if self.kind != "px4":
            raise TypeError("param_set/param_get: PX4 only (ArduPilot: PARAM_SET over MAVLink)")
        r = self._px4_shell("param", *args)
        if r.returncode != 0:
            raise RuntimeError(f"px4-param {' '.join(args)} failed (exit {r.returncode}): "
                               f"{(r.stdout + r.stderr).strip()}")
        return r.stdout

    def preflight_check(self) -> tuple[bool, list[str]]:
        """PX4's own verdict on arming now (``commander check``: the checks an arming request runs,
        the same state as SYS_STATUS's PREARM_CHECK bit), and the failures PX4 last named on its
        console ("Preflight Fail: High Accelerometer Bias", ...: v1.15's ``commander check`` answers
        only OK or FAILED; PX4 prints the reasons on an arming request or a new GCS link)."""
        r = self._px4_shell("commander", "check")
        ok = "Preflight check: OK" in r.stdout + r.stderr
        recent = "\n".join(self.log().splitlines()[-40:])
        return ok, [] if ok else sorted(set(re.findall(r"Preflight Fail: (.*\S)", recent)))

    def param_set(self, name: str, value) -> None:
        """Set a PX4 parameter as a user at the px4 shell does (``param set NAME VALUE``)."""
        self._px4_param("set", name, str(value))
        got = self.param_get(name)
        if not math.isclose(got, float(value), rel_tol=1e-6, abs_tol=1e-9):
            raise RuntimeError(f"PX4 {name}: set {value}, reads back {got}")

    def param_get(self, name: str) -> float:
        """A PX4 parameter's current value (``param show NAME``)."""
        out = self._px4_param("show", name)
        m = re.search(rf"\b{re.escape(name)}\b\s*\[[^\]]*\]\s*:\s*(\S+)", out)
        if not m:
            raise RuntimeError(f"PX4 parameter {name} not found: {out.strip()}")
        return float(m.group(1))

    # ------------------------------------------------------------------ flight logs

    def flight_logs(self) -> list[Path]:
        """PX4's ULogs / ArduPilot's dataflash logs written so far (all boots)."""
        pats = ("*.ulg",) if self.kind == "px4" else ("*.BIN", "*.bin")
        return sorted(p for pat in pats for p in self.base_dir.rglob(pat))

    def preserve_flight_logs(self) -> None:
        """Keep the flight logs written so far (a test failed with them)."""
        self._preserved_logs.update(self.flight_logs())

    def delete_flight_logs(self) -> None:
        """ULogs are ~10 MB a flight minute: delete those no failed test needs, except the newest
        NEWEST_LOGS_KEPT (tests/test_ulog.py reads one of the session's flights instead of flying one
        of its own: the newest of an attitude flight of the bridge, not always the newest)."""
        logs = sorted(self.flight_logs(), key=lambda p: p.stat().st_mtime)
        for p in logs[:-NEWEST_LOGS_KEPT]:
            if p in self._preserved_logs:
                continue
            try:
                p.unlink()
            except OSError:
                pass


def _tail_text(text, lines: int = 30) -> str:
    if not text:
        return ""
    if isinstance(text, bytes):
        text = text.decode(errors="replace")
    return "\n".join(text.splitlines()[-lines:])


def make_workdir(kind: str) -> Path:
    """A directory for a session-wide instance (function-scoped ones use the test's tmp_path)."""
    return Path(tempfile.mkdtemp(prefix=f"mavquad-real-{kind}-"))


# ===================================================================================================
# Reading a flight back (the user's artefacts: flight.tlog, summary.json)
# ===================================================================================================

def mavutil_v2():
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":
        mavutil.set_dialect("all")
    return mavutil


class TlogFlight:
    """What a ``mavquad fly`` tlog says, read with pymavlink as any log tool reads it.

    ``setpoint_times`` are the record times (Unix s) of the bridge's setpoints: SET_ATTITUDE_TARGET,
    or SET_POSITION_TARGET_LOCAL_NED for the autopilot's own controller (``setpoint_types`` counts each);
    ``heartbeats`` (t, base_mode, custom_mode) are the vehicle's (system 1, component 1);
    ``landed_states`` (t, EXTENDED_SYS_STATE.landed_state).
    """

    def __init__(self, path: Path, vehicle_system: int = 1, vehicle_component: int = 1) -> None:
        mavutil = mavutil_v2()
        self.path = Path(path)
        self.setpoint_times: list[float] = []
        self.setpoint_type_masks: set[int] = set()
        self.setpoint_types: dict[str, int] = {}
        self.heartbeats: list[tuple] = []
        self.landed_states: list[tuple] = []
        self.statustexts: list[tuple] = []
        self.types: dict[str, int] = {}
        log = mavutil.mavlink_connection(str(self.path))
        try:
            while True:
                m = log.recv_match()
                if m is None:
                    break
                t = m.get_type()
                self.types[t] = self.types.get(t, 0) + 1
                src = (m.get_srcSystem(), m.get_srcComponent())
                if t in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"):
                    self.setpoint_times.append(m._timestamp)
                    self.setpoint_type_masks.add(m.type_mask)
                    self.setpoint_types[t] = self.setpoint_types.get(t, 0) + 1
                elif t == "HEARTBEAT" and src == (vehicle_system, vehicle_component):
                    self.heartbeats.append((m._timestamp, m.base_mode, m.custom_mode))
                elif t == "EXTENDED_SYS_STATE" and src[0] == vehicle_system:
                    self.landed_states.append((m._timestamp, m.landed_state))
                elif t == "STATUSTEXT" and src[0] == vehicle_system:
                    self.statustexts.append((m._timestamp, m.severity, m.text))
        finally:
            log.close()

    def setpoint_rate_hz(self) -> float:
        """Mean setpoint rate from the first to the last one sent."""
        ts = self.setpoint_times
        return (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 0.0

    def setpoint_rate_min_1s_hz(self) -> float:
        """The fewest setpoints in any whole 1 s window between the first and the last."""
        ts = self.setpoint_times
        if len(ts) < 2 or ts[-1] - ts[0] < 1.0:
            return 0.0
        worst = math.inf
        j = 0
        for i, t in enumerate(ts):
            if t + 1.0 > ts[-1]:
                break
            while j < len(ts) and ts[j] < t + 1.0:
                j += 1
            worst = min(worst, j - i)
        return float(worst)

    def setpoint_max_gap_s(self) -> float:
        ts = self.setpoint_times
        return max((b - a for a, b in zip(ts, ts[1:])), default=math.inf)

    def armed_flags(self, last: int = 3) -> list[bool]:
        return [bool(b & MAV_MODE_FLAG_SAFETY_ARMED) for _, b, _ in self.heartbeats[-last:]]

    def ever_armed(self) -> bool:
        return any(b & MAV_MODE_FLAG_SAFETY_ARMED for _, b, _ in self.heartbeats)


# ===================================================================================================
# Flying with the CLI, as a user does, and reading the flight back
# ===================================================================================================

#: The mission files the real-autopilot tests fly: the vehicle presets' own (missions/px4/,
#: missions/ardupilot/) where they exist, else the thesis missions they derive from.
THESIS_MISSIONS = {"pid": "pid_waypoint.toml", "hosmc": "hosmc_sitl_waypoint.toml"}
#: Flight time of the test missions: 10 s to settle + a 4 s window the targets are judged on (it was
#: 20 s: 14 keeps the suite short, the flights run in real time).
TEST_DURATION_S = 14.0

#: The yardstick (issue 22): what a controller can be blamed for is how it tracks the position it is
#: given, not the estimator's drift. On ArduCopter SITL (its estimate within 2-3 cm of SIM_STATE's
#: truth, measured) every flight is held to these against the estimate, and the best thesis controller
#: to ArduCopter's own on the truth; on PX4 SIH with GNSS (its estimate wanders by decimetres from
#: HIL_STATE_QUATERNION's truth within one flight) no controller can meet them, PX4's own position
#: controller included, so there a flight is judged against PX4's own controller flown on the same
#: boot (tests/test_real_px4.py), and the truth is logged and reported, not judged.
TARGET_FINAL_ERROR_M = 0.05
TARGET_MAX_DEVIATION_M = 0.10  # after 10 s (mavquad fly --settle-time default)
ESTIMATE_TARGETS = {"arducopter": True, "px4": False}
#: The setpoint stream every flight must sustain (mean over the flight, SET_ATTITUDE_TARGET or
#: SET_POSITION_TARGET_LOCAL_NED as the tlog shows them): the controllers are designed for 250 Hz;
#: 225-249 Hz measured on this 2-core machine with other engineers' tests beside it.
TARGET_SETPOINT_RATE_HZ = 200.0

MAV_LANDED_STATE_ON_GROUND = 1


def mavquad_argv() -> list[str]:
    """The ``mavquad`` command of this Python's environment (the user's entry point)."""
    exe = Path(sys.executable).with_name("mavquad")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "mavquad"]


def with_duration(text: str, duration_s: float, src: Path) -> str:
    """A mission file's ``text`` (read from ``src``) with its one [mission] ``duration_s`` set."""
    text, n = re.subn(r"(?m)^duration_s\s*=\s*[0-9.eE+-]+", f"duration_s = {duration_s}", text)
    if n != 1:
        raise ValueError(f"{src}: expected one [mission] duration_s line, found {n}")
    return text


def mission_file(flavour: str, controller: str, dest: Path, interface: str = "attitude",
                 duration_s: float | None = TEST_DURATION_S) -> Path:
    """A copy in ``dest`` of the ``controller`` waypoint mission for ``flavour`` ("px4" or
    "ardupilot"), with ``interface`` and ``duration_s`` of flight (None: the file's)."""
    own = REPO_ROOT / "missions" / flavour / f"{controller}_waypoint.toml"
    src = own if own.exists() else REPO_ROOT / "missions" / "thesis" / THESIS_MISSIONS[controller]
    text = src.read_text()
    if duration_s is not None:
        text = with_duration(text, duration_s, src)
    text, n = re.subn(r'(?m)^interface\s*=\s*"[^"]*"', f'interface = "{interface}"', text)
    if n != 1:
        raise ValueError(f"{src}: expected one [controller] interface line, found {n}")
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / f"{flavour}_{controller}_{interface}.toml"
    out.write_text(f"# from {src.relative_to(REPO_ROOT)} (interface {interface}, test duration)\n" + text)
    return out


def fly_argv(ap: RealAutopilot, mission: Path, out: Path, *extra) -> list[str]:
    argv = mavquad_argv() + ["fly", str(mission), "--connect", ap.url, "--out", str(out)]
    if ap.kind == "arducopter" and not re.search(r'(?m)^interface\s*=\s*"position"', mission.read_text()):
        # GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust (a position target has no thrust)
        argv.append("--allow-param-change")
    return argv + [str(a) for a in extra]


class Flight:
    """One ``mavquad fly`` run: its exit code and output, summary.json and the tlog."""

    def __init__(self, ap: RealAutopilot, argv, out: Path, returncode: int, stdout: str, stderr: str,
                 wall_s: float) -> None:
        self.ap, self.argv, self.out = ap, argv, Path(out)
        self.returncode, self.stdout, self.stderr, self.wall_s = returncode, stdout or "", stderr or "", wall_s
        path = self.out / "summary.json"
        self.summary = json.loads(path.read_text()) if path.exists() else None
        tlog = self.out / "flight.tlog"
        self.tlog = TlogFlight(tlog) if tlog.exists() and tlog.stat().st_size else None

    def describe(self) -> str:
        """For a failure message: what the user would have seen."""
        keys = ("outcome", "reason", "hand_back", "final_error_m", "max_deviation_m", "hover_thrust_norm",
                "hover_thrust_source", "link", "max_tilt_deg")
        summ = {k: self.summary.get(k) for k in keys} if self.summary else None
        return (f"\n$ {' '.join(map(str, self.argv))}\nexit {self.returncode} after {self.wall_s:.1f} s\n"
                f"summary.json: {summ}\n--- stderr ends:\n{_tail_text(_progress_free(self.stderr), 25)}\n"
                f"--- stdout ends:\n{_tail_text(self.stdout, 10)}")


def _progress_free(text: str) -> str:
    """stderr without the \\r-refreshed progress line's history (only its last state)."""
    return "\n".join(line.rstrip("\r").rsplit("\r", 1)[-1] for line in text.split("\n"))


def fly(ap: RealAutopilot, mission: Path, out: Path, *extra, timeout_s: float = 300.0) -> Flight:
    argv = fly_argv(ap, mission, out, *extra)
    t0 = time.monotonic()
    r = ap.run(argv, timeout_s, cwd=REPO_ROOT)
    flight = Flight(ap, argv, out, r.returncode, r.stdout, r.stderr, time.monotonic() - t0)
    if flight.summary is not None and flight.summary.get("outcome") == "completed":
        _BOOT_FLIGHTS.setdefault(_boot(ap), []).append(flight.summary)
    return flight


#: summary.json of every completed ``fly`` per autopilot boot: a comparison on one boot (the
#: autopilot's own controller beside the thesis controllers: issue 22) reads what flew before it.
_BOOT_FLIGHTS: dict = {}


def _boot(ap: RealAutopilot) -> tuple:
    return id(ap), ap.started_at


def boot_flights(ap: RealAutopilot) -> list:
    """The summaries of the missions completed on ``ap``'s current boot, in the order flown."""
    return list(_BOOT_FLIGHTS.get(_boot(ap), ()))


def flight_figures(f: Flight) -> dict:
    s = f.summary or {}
    t = f.tlog
    return {
        "autopilot": f.ap.kind, "mission": s.get("mission"), "controller": s.get("controller"),
        "interface": s.get("interface"), "exit": f.returncode, "outcome": s.get("outcome"),
        "final_error_m": s.get("final_error_m"), "max_deviation_m": s.get("max_deviation_m"),
        "max_deviation_axis_m": s.get("max_deviation_axis_m"), "final_error_axis_m": s.get("final_error_axis_m"),
        "rms_error_m": s.get("rms_error_m"), "max_tilt_deg": s.get("max_tilt_deg"),
        "hover_thrust_norm": s.get("hover_thrust_norm"), "hover_thrust_source": s.get("hover_thrust_source"),
        "setpoint_rate_hz": round(t.setpoint_rate_hz(), 1) if t else None,
        "setpoint_rate_min_1s_hz": t.setpoint_rate_min_1s_hz() if t else None,
        "setpoint_max_gap_ms": round(1e3 * t.setpoint_max_gap_s(), 1) if t and t.setpoint_times else None,
        "truth": s.get("truth"), "estimate_error": s.get("estimate_error"),
        "link": s.get("link"), "wall_s": round(f.wall_s, 1), "load": os.getloadavg()[0],
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


# A test body run in a background thread (tests/conftest.py, "real flights in the background")
# collects its output and warnings here, to be given back by the test in the foreground:
# pytest's capture and warning recorder belong to whichever test the main thread runs meanwhile.
background = threading.local()


def say(text: str) -> None:
    """print(), or into the background test's own output."""
    lines = getattr(background, "lines", None)
    if lines is None:
        print(text, flush=True)
    else:
        lines.append(text)


def warn(warning: Warning) -> None:
    """warnings.warn(), or into the background test's own warnings."""
    sink = getattr(background, "warnings", None)
    if sink is None:
        warnings.warn(warning, stacklevel=3)
    else:
        sink.append(warning)


def record_figures(name: str, figures: dict) -> None:
    """Print the test's measured figures (shown with -rP / -s; in the report of a failure) and
    append them to $MAVQUAD_REAL_FIGURES (JSON lines) when set: docs/real_autopilots.md cites them."""
    line = json.dumps({"test": name, **figures}, default=str)
    say(f"REAL-FIGURES {line}")
    path = os.environ.get("MAVQUAD_REAL_FIGURES")
    if path:
        with open(path, "a") as fh:
            fh.write(line + "\n")


def flight_problems(f: Flight, targets: bool = True) -> list[str]:
    """Everything wrong with a flight that should have completed, landed and disarmed; with
    ``targets``, also the missed targets (the setpoint rate, the simulator's truth in summary.json,
    and where the estimate is a fair yardstick, ``ESTIMATE_TARGETS``, the accuracy against it)."""
    problems = []
    if f.returncode != 0:
        problems.append(f"exit code {f.returncode}, not 0")
    s = f.summary
    if s is None:
        problems.append("no summary.json")
    elif s.get("outcome") != "completed":
        problems.append(f"summary.json outcome {s.get('outcome')!r} (reason {s.get('reason')!r}), not 'completed'")
    t = f.tlog
    if t is None:
        problems.append("no flight.tlog")
        return problems
    if not t.ever_armed():
        problems.append("the tlog never shows the vehicle armed")
    if not t.heartbeats or t.armed_flags(1) != [False]:
        problems.append(f"the tlog's last vehicle heartbeat is not disarmed (last armed flags {t.armed_flags(3)})")
    if t.landed_states and t.landed_states[-1][1] != MAV_LANDED_STATE_ON_GROUND:
        problems.append(f"last EXTENDED_SYS_STATE landed_state {t.landed_states[-1][1]}, not ON_GROUND (1)")
    if targets:
        rate = t.setpoint_rate_hz()
        if rate < TARGET_SETPOINT_RATE_HZ:
            problems.append(f"setpoints at {rate:.1f} Hz over the link, target >= "
                            f"{TARGET_SETPOINT_RATE_HZ:g} (load average {os.getloadavg()[0]:.1f})")
    if targets and s is not None:
        truth = s.get("truth")
        want = "HIL_STATE_QUATERNION" if f.ap.kind == "px4" else "SIM_STATE"
        if not truth or truth.get("source") != want:
            problems.append(f"summary.json truth {truth and truth.get('source')!r}, not the simulator's {want} "
                            f"({s.get('truth_reason')})")
        if ESTIMATE_TARGETS[f.ap.kind]:
            fe, md = s.get("final_error_m"), s.get("max_deviation_m")
            if fe is None or not fe <= TARGET_FINAL_ERROR_M:
                problems.append(f"final error {fe} m against the estimate, target <= {TARGET_FINAL_ERROR_M} m")
            if md is None or not md <= TARGET_MAX_DEVIATION_M:
                problems.append(f"max deviation after 10 s {md} m against the estimate, target <= "
                                f"{TARGET_MAX_DEVIATION_M} m")
    return problems


class TargetMissed(AssertionError):
    """The flight was sound (completed, landed, disarmed) but missed a target: the test fails, and
    the autopilot is in a known state and can be reused."""


class TargetMissedWarning(UserWarning):
    """What PX4 or ArduPilot did by itself that is not under test (e.g. PX4's own take-off on a
    fresh boot whose estimate still wanders); never a missed target of the bridge's."""


def assert_flight_ok(f: Flight, targets: bool = True) -> None:
    problems = flight_problems(f, targets=False)
    assert not problems, "; ".join(problems) + f.describe()
    if targets:
        missed = flight_problems(f, targets=True)
        if missed:
            raise TargetMissed("; ".join(missed) + f.describe())


def progress_s(stderr_text: str) -> float:
    """The latest mission time in ``mavquad fly``'s progress line (-1 before offboard control)."""
    times = re.findall(r"t =\s*([0-9.]+) /", stderr_text)
    return float(times[-1]) if times else -1.0


def wait_progress(err_path: Path, t_s: float, timeout_s: float, proc: subprocess.Popen) -> None:
    """Wait until the bridge writing its stderr to ``err_path`` is ``t_s`` into offboard control."""
    deadline = time.monotonic() + timeout_s
    while progress_s(Path(err_path).read_text(errors="replace")) < t_s:
        if proc.poll() is not None:
            raise AssertionError(f"the bridge exited ({proc.returncode}) before {t_s:g} s of offboard control:\n"
                                 f"{_tail_text(_progress_free(Path(err_path).read_text(errors='replace')))}")
        if time.monotonic() > deadline:
            raise AssertionError(f"the bridge not {t_s:g} s into offboard control after {timeout_s:g} s:\n"
                                 f"{_tail_text(_progress_free(Path(err_path).read_text(errors='replace')))}")
        time.sleep(0.1)


# -------------------------------------------------------------------------------------------------
# Watching a vehicle from a second link, and process timing
# -------------------------------------------------------------------------------------------------

class Watcher:
    """``python tests/real_autopilots.py watch URL`` beside the autopilot: the vehicle's messages
    as JSON lines with their CLOCK_MONOTONIC arrival time (comparable with time.monotonic())."""

    def __init__(self, ap: RealAutopilot, url: str, out: Path, position: bool = False, request: bool = False,
                 params=()) -> None:
        self.ap, self.path = ap, Path(out)
        argv = [sys.executable, __file__, "watch", url, "--out", str(self.path)]
        argv += ["--position"] if position else []
        argv += ["--request"] if request else []
        argv += ["--params", ",".join(params)] if params else []
        self.stderr_path = self.path.with_suffix(".stderr")
        self._stderr = open(self.stderr_path, "w")
        self.proc = ap.popen(argv, stdout=self._stderr, stderr=subprocess.STDOUT)

    def events(self, msg: str | None = None) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                d = json.loads(line)
            except json.JSONDecodeError:  # a line being written
                continue
            if msg is None or d["msg"] == msg:
                out.append(d)
        return out

    def heartbeats(self, since: float = -math.inf) -> list[dict]:
        return [d for d in self.events("HEARTBEAT") if d["src"] == [1, 1] and d["t"] >= since]

    def wait_for(self, pred, timeout_s: float, what: str):
        """The first event satisfying ``pred`` (checked as they arrive)."""
        deadline = time.monotonic() + timeout_s
        while True:
            for d in self.events():
                if pred(d):
                    return d
            if self.proc.poll() is not None:
                raise AssertionError(f"the watcher exited ({self.proc.returncode}) waiting for {what}: "
                                     f"{_tail_text(self.stderr_path.read_text())}")
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout_s:g} s; last heartbeats: {self.heartbeats()[-3:]}")
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                _kill_group(self.proc)
        self._stderr.close()


def px4_main_mode(custom_mode: int) -> int:
    return (int(custom_mode) >> 16) & 0xFF


def cpu_seconds(pid: int) -> float:
    """user + system CPU time of a running process so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_with_rusage(proc: subprocess.Popen, timeout_s: float):
    """Reap ``proc`` with wait4: (seconds waited, exit code, its total user+system CPU time), or
    (None, None, None) if it is still running after ``timeout_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return time.monotonic() - t0, proc.returncode, ru.ru_utime + ru.ru_stime
        time.sleep(0.01)
    return None, None, None


# ===================================================================================================
# The client the tests run inside a namespace: python tests/real_autopilots.py COMMAND ...
# ===================================================================================================

def _connect(url: str, timeout_s: float):
    mavutil = mavutil_v2()
    m = mavutil.mavlink_connection(url, source_system=255, source_component=190, retries=5)
    if isinstance(m, mavutil.mavtcp):
        # pymavlink's TCP client prints "EOF on TCP socket" and retries forever once the peer is
        # gone: this client ends instead
        def closed(*_):
            raise SystemExit(f"the link {url} closed")

        m.handle_eof = m.handle_disconnect = closed
    hb = m.wait_heartbeat(timeout=timeout_s)
    if hb is None:
        raise SystemExit(f"no heartbeat on {url} within {timeout_s:g} s")
    return mavutil, m, hb


def _request_streams(m, mavutil, streams: dict) -> None:
    """SET_MESSAGE_INTERVAL for an ArduPilot link (it streams nothing unasked); 0 in every
    unused parameter: a NaN there kills the ArduPilot SITL."""
    for name, hz in streams.items():
        msg_id = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name}")
        m.mav.command_long_send(m.target_system, m.target_component, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                0, msg_id, 1e6 / hz, 0, 0, 0, 0, 0)


def cmd_wait_ready(args) -> int:
    """ArduCopter: connect (which starts its physics) and wait for its EKF to use GPS."""
    deadline = time.monotonic() + args.timeout
    mavutil, m, hb = _connect(args.url, args.timeout)
    texts = []
    next_hb = 0.0
    while time.monotonic() < deadline:
        if time.monotonic() >= next_hb:
            # ArduPilot sends STATUSTEXT only on a link it has heard from: heartbeat as a GCS does
            m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            next_hb = time.monotonic() + 1.0
        msg = m.recv_match(type=["STATUSTEXT", "LOCAL_POSITION_NED"], blocking=True, timeout=0.5)
        if msg is None:
            continue
        if msg.get_type() == "LOCAL_POSITION_NED" or ARDUPILOT_READY_TEXT in msg.text:
            print(f"ready: {getattr(msg, 'text', 'LOCAL_POSITION_NED streams')}", flush=True)
            m.close()
            return 0
        texts.append(msg.text)
    print(f"not ready after {args.timeout:g} s; statustexts: {texts[-10:]}", flush=True)
    return 1


def cmd_watch(args) -> int:
    """Record the vehicle's HEARTBEAT / CURRENT_MODE / EXTENDED_SYS_STATE / STATUSTEXT (and with
    ``--position``, LOCAL_POSITION_NED and ATTITUDE at 10 Hz) as JSON lines with the
    CLOCK_MONOTONIC time of arrival (the same clock as the test's time.monotonic()). Runs until
    SIGTERM or ``--duration``. Sends nothing but stream requests (``--request``, ArduPilot)."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    mavutil, m, hb = _connect(args.url, args.timeout)
    if args.request:
        _request_streams(m, mavutil, {"ATTITUDE": 10, "LOCAL_POSITION_NED": 10, "EXTENDED_SYS_STATE": 2,
                                      "GLOBAL_POSITION_INT": 10})
    out = open(args.out, "a", buffering=1)
    end = time.monotonic() + args.duration
    last_sample: dict = {}
    types = ["HEARTBEAT", "CURRENT_MODE", "EXTENDED_SYS_STATE", "STATUSTEXT", "PARAM_VALUE"]
    for name in filter(None, args.params.split(",")):
        m.mav.param_request_read_send(m.target_system, m.target_component, name.encode(), -1)
    if args.position:
        types += ["LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT"]

    def write(t, msg):
        # "msg", not "type": HEARTBEAT has a field called type
        d = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        d.update(t=t, msg=msg.get_type(), src=[msg.get_srcSystem(), msg.get_srcComponent()])
        out.write(json.dumps(d) + "\n")

    write(time.monotonic(), hb)
    while not stop.is_set() and time.monotonic() < end:
        msg = m.recv_match(type=types, blocking=True, timeout=0.2)
        if msg is None:
            continue
        now = time.monotonic()
        t = msg.get_type()
        if t in ("LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT"):
            if now - last_sample.get(t, 0.0) < 0.095:
                continue
            last_sample[t] = now
        write(now, msg)
    out.close()
    m.close()
    return 0


def cmd_land(args) -> int:
    """Land (PX4: NAV_LAND; ArduCopter: mode LAND) and wait for the disarm, leaving PX4 out of
    OFFBOARD (Hold). Exit 0 once disarmed."""
    mavutil, m, hb = _connect(args.url, 10.0)
    M = mavutil.mavlink
    ardupilot = hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    deadline = time.monotonic() + args.timeout
    next_cmd = 0.0
    last = hb
    while time.monotonic() < deadline:
        if time.monotonic() >= next_cmd and last.base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
            if ardupilot:
                if last.custom_mode != ARDUCOPTER_MODE_LAND:
                    m.mav.command_long_send(m.target_system, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUCOPTER_MODE_LAND, 0, 0, 0, 0, 0)
            elif (last.custom_mode >> 16) & 0xFF != 4 or (last.custom_mode >> 24) & 0xFF != 6:  # AUTO.LAND
                m.mav.command_long_send(m.target_system, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan,
                                        math.nan, math.nan, math.nan)
            next_cmd = time.monotonic() + 2.0
        msg = m.recv_match(type=["HEARTBEAT", "COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.5)
        if msg is None:
            continue
        if msg.get_type() == "HEARTBEAT" and (msg.get_srcSystem(), msg.get_srcComponent()) == (m.target_system, 1):
            last = msg
            if not msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
                if not ardupilot and px4_main_mode(msg.custom_mode) == PX4_MAIN_MODE_OFFBOARD:
                    # PX4 returns to the last mode a user chose once it disarms after a landing:
                    # after an offboard session that is OFFBOARD, which refuses the next arming
                    # without setpoints. Leave it in Hold, as a pilot would.
                    m.mav.command_long_send(m.target_system, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 0, 0, 0, 0)
                    continue
                print(json.dumps({"disarmed": True, "custom_mode": msg.custom_mode}), flush=True)
                return 0
        elif msg.get_type() != "HEARTBEAT":
            print(json.dumps({"type": msg.get_type(), **{k: v for k, v in msg.to_dict().items()
                                                          if k != "mavpackettype"}}), flush=True)
    print(json.dumps({"disarmed": False, "custom_mode": last.custom_mode, "base_mode": last.base_mode}), flush=True)
    return 1


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="pymavlink helpers the real-autopilot tests run inside a namespace")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("wait-ready")
    p.add_argument("url")
    p.add_argument("--timeout", type=float, default=150.0)
    p = sub.add_parser("watch")
    p.add_argument("url")
    p.add_argument("--out", required=True)
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--timeout", type=float, default=20.0)
    p.add_argument("--position", action="store_true")
    p.add_argument("--request", action="store_true", help="request the streams (ArduPilot)")
    p.add_argument("--params", default="", help="comma-separated parameters to read once (PARAM_VALUE lines)")
    p = sub.add_parser("land")
    p.add_argument("url")
    p.add_argument("--timeout", type=float, default=90.0)
    args = ap.parse_args(argv)
    return {"wait-ready": cmd_wait_ready, "watch": cmd_watch, "land": cmd_land}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
