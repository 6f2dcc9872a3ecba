"""A fault-injecting UDP proxy between an autopilot and its offboard client (loopback only).

    vehicle (SITL)  <-UDP->  [vehicle side : FaultProxy : client side]  <-UDP->  mavquad fly --connect udpin:...

The SITL's offboard link sends to the proxy's vehicle-side port (``--offboard-remote``); the
proxy forwards each datagram to the client's ``udpin`` port and the client's replies back to
the SITL's own port, as a radio in between would. Each direction (``"down"``: vehicle to
client, ``"up"``: client to vehicle) has its own :class:`Impairment` — loss, delay, jitter,
duplication, reordering — and its own seeded random generator, so a run is reproducible for a
given seed and packet order. A ``rewrite`` hook per direction sees each datagram and returns
what to send instead (bytes), or None to drop it: that is how a single message type is lost
(a take-off ACK) or a field rewritten through pymavlink's decoder and encoder (NaN in ODOMETRY).

Bounded: at most ``max_queue`` datagrams wait per direction (more are dropped and counted),
its own process (forked: see :meth:`start`), stopped by :meth:`stop` (the fixture does it at teardown). Sockets bind 127.0.0.1
only; a datagram from any other address is ignored.
"""

from __future__ import annotations

import gc
import heapq
import itertools
import os
import random
import select
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

LOOPBACK = "127.0.0.1"


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 nobody holds right now (the kernel's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def _close_inherited_fds(keep: set) -> None:
    """In the forked proxy: close every descriptor it does not use. Another thread of the parent
    may be between pipe() and exec of a subprocess: a write end kept open here would hold back
    that pipe's EOF (CLOEXEC does not help a fork that never execs)."""
    try:
        fds = [int(n) for n in os.listdir("/proc/self/fd")]
    except OSError:
        return
    for fd in fds:
        if fd not in keep:
            try:
                os.close(fd)
            except OSError:
                pass


@dataclass
class Impairment:
    """What one direction does to each datagram (probabilities in [0, 1], times in seconds).

    ``delay_s`` + a uniform ``jitter_s`` in [0, jitter_s] is each datagram's transit time (jitter
    alone reorders); ``reorder`` holds a datagram back a further ``reorder_s`` so later ones
    overtake it; ``duplicate`` sends it twice (the copy ``duplicate_gap_s`` later)."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.005
    duplicate_gap_s: float = 0.0005
    rewrite: Optional[Callable[[bytes], Optional[bytes]]] = None

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s", "reorder_s", "duplicate_gap_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0")


@dataclass
class DirectionStats:
    received: int = 0
    forwarded: int = 0
    lost: int = 0
    rewritten_away: int = 0  # rewrite hook returned None
    duplicated: int = 0
    reordered: int = 0
    overflow: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class _Direction:
    impairment: Impairment
    rng: random.Random
    stats: DirectionStats = field(default_factory=DirectionStats)
    queue: list = field(default_factory=list)  # heap of (release time, order, datagram)


class FaultProxy:
    """``FaultProxy(vehicle_port, client_port)``: forwards between the SITL's offboard port and
    a client's ``udpin`` port. ``vehicle_side_port`` is where the SITL must send
    (``--offboard-remote 127.0.0.1:<it>``). Use as a context manager or call start()/stop()."""

    def __init__(self, vehicle_port: int, client_port: int, *, up: Optional[Impairment] = None,
                 down: Optional[Impairment] = None, seed: int = 0, max_queue: int = 10_000,
                 vehicle_side_port: Optional[int] = None) -> None:
        self.vehicle_addr = (LOOPBACK, int(vehicle_port))
        self.client_addr = (LOOPBACK, int(client_port))
        self.max_queue = int(max_queue)
        self._dirs = {"up": _Direction(up or Impairment(), random.Random(f"{seed}/up")),
                      "down": _Direction(down or Impairment(), random.Random(f"{seed}/down"))}
        self._lock = threading.Lock()
        self._order = itertools.count()
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind((LOOPBACK, vehicle_side_port or 0))
        self.client_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client_side.bind((LOOPBACK, 0))
        for s in (self.vehicle_side, self.client_side):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.setblocking(False)
        self.vehicle_side_port = self.vehicle_side.getsockname()[1]
        self._stop = threading.Event()
        self._pid: Optional[int] = None  # the proxy's process, once started
        self._ctl = None  # the control pipe's end
        self.error: Optional[BaseException] = None

    # ------------------------------------------------------------------ control
    # The proxy runs in a process of its own, forked from the one that starts it (the hooks and
    # their closures come along). A thread in the starting process shares its GIL and its
    # stalls: a thread sleeping 10 ms at a time in pytest's process woke up to 0.53 s late in a
    # suite run (in-process flights, numba loads and compiles, imports, the background
    # real-autopilot tests' work), and a proxy thread there forwards nothing for as long. A bridge's 0.5 s telemetry timeout fired so in a fresh-clone
    # CI run (test_the_sitls_offboard_loss_failsafe_is_reported_not_completed, exit 1): the fault
    # was the test's, not the link's. Control (set, stats, stop) goes over a pipe and is answered,
    # so a change is in effect when set() returns.

    def set(self, direction: str, **changes) -> None:
        """Change one direction's impairment while running, e.g. ``set("up", loss=1.0)`` (plain
        values: a rewrite hook is given at construction)."""
        if direction not in self._dirs:
            raise KeyError(f"direction is 'up' or 'down', not {direction!r}")
        Impairment(**{**self._dirs[direction].impairment.__dict__, **changes})  # bad values raise here
        if self._pid is None:
            self._apply(direction, changes)
        else:
            self._call(("set", direction, changes))

    def stats(self) -> dict:
        if self._pid is None:
            return self._stats_now()
        return self._call(("stats",))

    def start(self) -> "FaultProxy":
        import multiprocessing

        ours, theirs = multiprocessing.Pipe()
        pid = os.fork()
        if pid == 0:  # the proxy's process: run, report, never return into the caller's code
            code = 0
            try:
                ours.close()
                self._ctl = theirs
                _close_inherited_fds(keep={0, 1, 2, theirs.fileno(), self.vehicle_side.fileno(),
                                           self.client_side.fileno()})
                gc.freeze()  # the caller's heap, inherited: no collection walks it here
                self._run_guarded()
                theirs.send(("stopped", None if self.error is None else repr(self.error), self._stats_now()))
            except BaseException:  # noqa: BLE001 - a child must not unwind into pytest
                code = 1
            finally:
                os._exit(code)
        theirs.close()
        self._ctl, self._pid = ours, pid
        for s in (self.vehicle_side, self.client_side):
            s.close()  # the child's now: the port numbers stay known
        return self

    def stop(self) -> None:
        if self._pid is None:
            for s in (self.vehicle_side, self.client_side):
                s.close()
            return
        pid, self._pid = self._pid, None
        final = None
        try:
            self._ctl.send(("stop",))
            if self._ctl.poll(5.0):
                final = self._ctl.recv()
        except (OSError, EOFError):
            pass
        deadline = time.monotonic() + 5.0
        while os.waitpid(pid, os.WNOHANG) == (0, 0):
            if time.monotonic() > deadline:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                raise RuntimeError("the fault proxy process did not stop")
            time.sleep(0.01)
        self._ctl.close()
        if final is None:
            raise RuntimeError("the fault proxy process ended without a word")
        if final[1] is not None:
            raise RuntimeError(f"the fault proxy failed: {final[1]}")

    def _call(self, request):
        if self._pid is None:
            raise RuntimeError("the fault proxy is not running")
        self._ctl.send(request)
        if not self._ctl.poll(5.0):
            raise RuntimeError(f"the fault proxy did not answer {request[0]!r}")
        return self._ctl.recv()

    def _apply(self, direction: str, changes: dict) -> None:
        with self._lock:
            d = self._dirs[direction]
            d.impairment = Impairment(**{**d.impairment.__dict__, **changes})

    def _stats_now(self) -> dict:
        with self._lock:
            return {k: d.stats.as_dict() for k, d in self._dirs.items()}

    def __enter__(self) -> "FaultProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ the loop (in the proxy's process)
    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as e:  # reported by stop()
            self.error = e

    def _control(self) -> None:
        """Requests from the starting process; its end of the pipe gone: stop."""
        try:
            while self._ctl.poll():
                request = self._ctl.recv()
                if request[0] == "set":
                    self._apply(request[1], request[2])
                    self._ctl.send(None)
                elif request[0] == "stats":
                    self._ctl.send(self._stats_now())
                elif request[0] == "stop":
                    self._stop.set()
                    return
        except (EOFError, OSError):
            self._stop.set()

    def _run(self) -> None:
        ctl = self._ctl
        socks = [self.vehicle_side, self.client_side]
        while not self._stop.is_set():
            now = time.monotonic()
            wait = 0.05
            with self._lock:
                for d in self._dirs.values():
                    if d.queue:
                        wait = min(wait, max(0.0, d.queue[0][0] - now))
            readable, _, _ = select.select(socks + [ctl], [], [], wait)
            now = time.monotonic()
            for s in readable:
                if s is ctl:
                    self._control()
                else:
                    self._drain(s, now)
            self._release(time.monotonic())

    def _drain(self, sock: socket.socket, now: float) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from a previous send: the peer is not up yet
                continue
            if addr[0] != LOOPBACK:
                continue
            if sock is self.vehicle_side:
                self.vehicle_addr = addr  # the SITL's port (it may have been given as a guess)
                self._accept("down", data, now)
            else:
                self.client_addr = addr  # the client replies from its own port
                self._accept("up", data, now)

    def _accept(self, direction: str, data: bytes, now: float) -> None:
        with self._lock:
            d = self._dirs[direction]
            imp, rng, st = d.impairment, d.rng, d.stats
            st.received += 1
            if imp.rewrite is not None:
                data = imp.rewrite(data)
                if data is None:
                    st.rewritten_away += 1
                    return
            # every draw is made for every datagram, so the sequence of draws (and the run)
            # depends only on the seed and the number of datagrams, not on earlier outcomes
            lost, dup, reord, jit = rng.random() < imp.loss, rng.random(), rng.random(), rng.random()
            if lost:
                st.lost += 1
                return
            t = now + imp.delay_s + jit * imp.jitter_s
            if reord < imp.reorder:
                t += imp.reorder_s
                st.reordered += 1
            self._queue(d, t, data)
            if dup < imp.duplicate:
                st.duplicated += 1
                self._queue(d, t + imp.duplicate_gap_s, data)

    def _queue(self, d: _Direction, t: float, data: bytes) -> None:
        if len(d.queue) >= self.max_queue:
            d.stats.overflow += 1
            return
        heapq.heappush(d.queue, (t, next(self._order), data))

    def _release(self, now: float) -> None:
        for name, sock, addr_of in (("down", self.client_side, lambda: self.client_addr),
                                    ("up", self.vehicle_side, lambda: self.vehicle_addr)):
            with self._lock:
                d = self._dirs[name]
                due = []
                while d.queue and d.queue[0][0] <= now:
                    due.append(heapq.heappop(d.queue)[2])
            for data in due:
                try:
                    sock.sendto(data, addr_of())
                    d.stats.forwarded += 1
                except OSError:
                    d.stats.send_errors += 1


# ---------------------------------------------------------------------------------------------
# rewrite hooks (pymavlink decodes and encodes: never hand-packed bytes)
# ---------------------------------------------------------------------------------------------

def _mavlink():
    from pymavlink.dialects.v20 import common

    return common


def drop_messages(predicate) -> Callable[[bytes], Optional[bytes]]:
    """A rewrite hook dropping each datagram whose (one) MAVLink message satisfies
    ``predicate(msg)``; undecodable datagrams pass."""
    M = _mavlink()
    mav = M.MAVLink(None)
    mav.robust_parsing = True

    def hook(data: bytes) -> Optional[bytes]:
        try:
            msg = mav.decode(bytearray(data))
        except Exception:
            return data
        return None if predicate(msg) else data

    return hook


def rewrite_fields(mtype: str, when: Callable[[], bool] = lambda: True, **fields) -> Callable[[bytes], Optional[bytes]]:
    """A rewrite hook setting ``fields`` of every ``mtype`` message while ``when()`` is true,
    re-encoded by pymavlink with the sender's own system, component and sequence number (the
    receiver sees no gap). Fields may be values or functions of the message."""
    M = _mavlink()
    dec = M.MAVLink(None)
    dec.robust_parsing = True

    def hook(data: bytes) -> Optional[bytes]:
        try:
            msg = dec.decode(bytearray(data))
        except Exception:
            return data
        if msg.get_type() != mtype or not when():
            return data
        for k, v in fields.items():
            setattr(msg, k, v(msg) if callable(v) else v)
        enc = M.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
        enc.seq = msg.get_seq()
        return bytes(msg.pack(enc))

    return hook
