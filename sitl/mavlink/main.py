"""The SITL's MAVLink endpoint, as PX4's ``mavlink_main.cpp``: links, clocks, the server.

Every byte goes through pymavlink (MAVLink 2, ``common`` dialect): one ``MAVLink`` object
per link packs what we send and parses what we receive. The vehicle (``sitl/vehicle.py``) and
its autopilot (``sitl/px4/``) are pure; this package is the shell around them, split as PX4's
mavlink module is:

==========================  ====================================================================
``main.py`` (this file)     mavlink_main.cpp: :class:`LinkConfig`, :class:`Link` (socket, peer,
                            codec, stream schedule), :class:`SitlServer` (sockets, the realtime
                            and lockstep clocks, parsing), :class:`LoopbackConnection`
``receiver.py``             mavlink_receiver.cpp: incoming messages and the command handlers
``parameters.py``           mavlink_parameters.cpp: the parameter protocol
``streams.py``              mavlink_messages.cpp / streams/: stream rates and message builders
==========================  ====================================================================

Defaults mirror PX4 SITL (``ROMFS/.../px4-rc.mavlink``): the offboard/API link binds
127.0.0.1:14580+i and sends to 14540+i with the "onboard" stream set; the GCS link binds
18570+i and sends to 14550 with the "normal" stream set; system id 1+i. As PX4's UDP links,
a link replies to the address it last heard from, so ``udpout:127.0.0.1:14580`` clients work
too. Clocks: realtime (optionally sped up) or lockstep (see :class:`SitlServer`).

Malformed input never crashes the server: bad CRC, garbage bytes, unknown message ids and
unsigned packets (signing on) are dropped and counted in :attr:`SitlServer.stats`; invalid
setpoints are rejected, counted and announced by a rate-limited STATUSTEXT; commands are
always answered with COMMAND_ACK.
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from mavquad.link.messages import stamp
from sitl.mavlink.parameters import MavlinkParameters
from sitl.mavlink.receiver import MavlinkReceiver
from sitl.mavlink.streams import NEED_ATTITUDE, STATUSTEXT_QUEUE, STREAM_SETS, MavlinkStreams, _odometry
from sitl.px4 import commander as ap
from sitl.vehicle import DEFAULT_HOME_LOCAL_NED, DEFAULT_READY_DELAY_S, SitlVehicle

log = logging.getLogger("sitl")
M = mavlink

# Messages PX4 accepts unsigned even with signing on (mavlink_sign_control.cpp).
UNSIGNED_ALLOWED = frozenset({M.MAVLINK_MSG_ID_RADIO_STATUS, M.MAVLINK_MSG_ID_ADSB_VEHICLE,
                              M.MAVLINK_MSG_ID_COLLISION})
SIGNING_EPOCH_S = 1420070400  # 2015-01-01, MAVLink 2 signing timestamps count 10 µs from here

_NAV_OFFBOARD = ap.NavState.OFFBOARD  # read at every lockstep step: a global, not an Enum lookup

LOCKSTEP_SPIN_S = 0.5  # lockstep: keep busy-polling this long after the last packet


@dataclass(frozen=True)
class LinkConfig:
    """One MAVLink link. UDP: bind ``local`` and send to ``remote`` until a peer is heard."""

    name: str
    local: tuple  # (host, port)
    remote: Optional[tuple]  # (host, port) for UDP; None for a TCP server
    mode: str = "onboard"  # stream set: "onboard" or "normal"
    kind: str = "udp"  # "udp" or "tcp" (listening server, one Link per accepted client)


def px4_links(instance: int = 0, host: str = "127.0.0.1", gcs: bool = True, tcp_port: Optional[int] = None):
    """PX4 SITL's link layout for ``instance`` (px4-rc.mavlink): ports offset by the instance."""
    links = [LinkConfig("offboard", (host, 14580 + instance), (host, 14540 + instance), "onboard")]
    if gcs:
        links.append(LinkConfig("gcs", (host, 18570 + instance), (host, 14550), "normal"))
    if tcp_port is not None:
        links.append(LinkConfig("tcp", (host, tcp_port), None, "onboard", "tcp"))
    return links


@dataclass
class SitlConfig:
    links: list = field(default_factory=px4_links)
    system_id: int = 1
    component_id: int = 1
    clock: str = "realtime"  # "realtime" or "lockstep"
    speedup: float = 1.0  # realtime only: simulation seconds per wall-clock second
    lockstep_step_s: float = 0.004  # lockstep: simulation time advanced per setpoint received
    # lockstep: the time a setpoint advances while the vehicle is not in OFFBOARD, where setpoints
    # are only proof of life and the autopilot flies (take-off, hold, landing); None: lockstep_step_s
    lockstep_idle_step_s: Optional[float] = None
    latency_s: float = 0.0  # added to everything the vehicle sends (simulation time)
    signing_key: Optional[bytes] = None  # 32 bytes: sign everything sent, reject unsigned input
    # Vehicle seconds from boot until arming is accepted (PX4's estimator converging; a real SIH
    # boot takes ~37 s). Before: arming TEMPORARILY_REJECTED with PX4's reason, HEARTBEAT
    # system_status UNINIT, no ATTITUDE yet. Vehicle time, so lockstep stays deterministic.
    ready_delay_s: float = DEFAULT_READY_DELAY_S
    # Home in the local NED frame [m]: PX4's local origin is not the ground (real: z -0.5..+1.5)
    home_local_ned_m: tuple = DEFAULT_HOME_LOCAL_NED

    def __post_init__(self) -> None:
        if self.clock not in ("realtime", "lockstep"):
            raise ValueError(f"clock must be 'realtime' or 'lockstep', got {self.clock!r}")
        if not (math.isfinite(self.speedup) and self.speedup > 0):
            raise ValueError(f"speedup must be > 0, got {self.speedup!r}")
        if not (math.isfinite(self.lockstep_step_s) and 0 < self.lockstep_step_s <= 1.0):
            raise ValueError(f"lockstep step must be in (0, 1] s, got {self.lockstep_step_s!r}")
        if self.lockstep_idle_step_s is not None and not (
                math.isfinite(self.lockstep_idle_step_s) and 0 < self.lockstep_idle_step_s <= 1.0):
            raise ValueError(f"lockstep idle step must be in (0, 1] s, got {self.lockstep_idle_step_s!r}")
        if not (math.isfinite(self.latency_s) and 0 <= self.latency_s <= 5.0):
            raise ValueError(f"latency must be in [0, 5] s, got {self.latency_s!r}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes")
        if not 1 <= self.system_id <= 250:
            raise ValueError(f"system id must be 1..250, got {self.system_id}")
        if not (isinstance(self.ready_delay_s, (int, float)) and math.isfinite(self.ready_delay_s)
                and 0 <= self.ready_delay_s <= 600):
            raise ValueError(f"readiness delay must be in [0, 600] s, got {self.ready_delay_s!r}")
        home = tuple(self.home_local_ned_m)
        if len(home) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) and abs(v) <= 1000
                                     for v in home):
            raise ValueError(f"home in the local frame must be three finite metres (|v| <= 1000), got {home!r}")
        self.home_local_ned_m = tuple(float(v) for v in home)


class Link:
    """A MAVLink channel: a socket, a peer address, a pymavlink codec, stream schedule."""

    def __init__(self, server: "SitlServer", config: LinkConfig, sock: socket.socket,
                 remote: Optional[tuple]) -> None:
        self.server = server
        self.config = config
        self.name = config.name
        self.sock = sock
        self.remote = remote
        self.closed = False
        self._kind = config.kind
        self._messages = config.kind == "loopback" and sock.messages  # message objects, no bytes
        cfg = server.config
        self.mav = mavlink.MAVLink(self, cfg.system_id, cfg.component_id)
        self.mav.robust_parsing = True
        if cfg.signing_key is not None:
            s = self.mav.signing
            s.secret_key = cfg.signing_key
            s.sign_outgoing = True
            s.allow_unsigned_callback = lambda mav, msg_id: msg_id in UNSIGNED_ALLOWED
            s.link_id = len(server.links) & 0xFF
            s.timestamp = int((max(time.time(), SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * 100_000)
        self.intervals = {k: (1.0 / v if v > 0 else math.inf) for k, v in STREAM_SETS[config.mode].items()}
        valid_at = server.autopilot.attitude_valid_at_s()
        self.next_due = {k: (valid_at if k in NEED_ATTITUDE else 0.0) for k in self.intervals}
        self.next_any_due = 0.0  # earliest next_due: most steps send nothing and exit early
        # PX4 sends STATUSTEXT only on a link where a MAV_TYPE_GCS heartbeat was seen (MAVSDK
        # heartbeats as a GCS; an onboard-controller client gets none)
        self.gcs_seen = False
        # what was said before that: PX4 keeps its last few texts (a uORB queue) and sends them once
        # a GCS heartbeat arrives (measured: the boot-time logger text came at the first one)
        self.pending_texts: deque = deque(maxlen=STATUSTEXT_QUEUE)
        # PX4 numbers every STATUSTEXT, its chunks sharing the number; 0 means "the only chunk"
        # (MAVLink), and PX4's id 0 goes to its boot-time logger text, so ours start at 1
        self.statustext_id = 1
        self.delayed: deque = deque()  # (due sim time, bytes) when latency is on
        self.last_reject_text_s = -math.inf
        self.param_queue: deque = deque()
        self.odometry_message = None  # reused on a bytes link, see _odometry
        self.last_step_ms = None  # lockstep: the time stamp of the setpoint that made the last step

    # pymavlink's MAVLink.send() calls file.write(buf)
    def write(self, buf: bytes) -> None:
        srv = self.server
        if srv.config.latency_s > 0:
            self.delayed.append((srv.vehicle.t_s + srv.config.latency_s, bytes(buf)))
            return
        self._send_bytes(buf)

    def _send_bytes(self, buf: bytes) -> None:
        if self.closed:
            return
        srv = self.server
        kind = self._kind
        try:
            if kind == "loopback":
                self.sock.packets.append(bytes(buf))
            elif kind == "udp":
                if self.remote is not None:
                    self.sock.sendto(buf, self.remote)
            else:
                self.sock.sendall(buf)
            srv.stats["tx_packets"] += 1
        except (BlockingIOError, InterruptedError):
            srv.stats["tx_dropped"] += 1  # full socket buffer: drop, as a radio would
        except OSError:
            srv.stats["tx_errors"] += 1
            if self.config.kind == "tcp":
                self.close()

    def flush_delayed(self, t_s: float) -> None:
        while self.delayed and self.delayed[0][0] <= t_s + 1e-9:
            self._send_bytes(self.delayed.popleft()[1])

    def send(self, msg) -> None:
        if self._messages:
            self.sock.message_inbox.append(stamp(msg, self.mav))
            self.server.stats["tx_packets"] += 1
            return
        self.mav.send(msg)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self.config.kind != "loopback":
                try:
                    self.sock.close()
                except OSError:
                    pass


class LoopbackConnection:
    """Client end of :meth:`SitlServer.open_loopback`: ``send(bytes)``, ``recv() -> bytes``, or
    with ``messages=True`` ``send_message(msg)``, ``recv_messages() -> list`` (no bytes at all)."""

    def __init__(self, server: "SitlServer", messages: bool = False) -> None:
        self.server = server
        self.messages = messages
        self.packets: list = []
        self.message_inbox: list = []
        self.link: Optional[Link] = None

    def send_message(self, msg) -> None:
        """Hand a (stamped, see mavquad.link.messages) message to the vehicle, as if parsed."""
        srv = self.server
        srv.stats["rx_packets"] += 1
        try:
            srv._handle(self.link, msg)
        except Exception:  # as _parse: a bug in a handler must not take the vehicle down
            srv.stats["unhandled"] += 1
            log.exception("error handling %s", msg.get_type())

    def recv_messages(self) -> list:
        out, self.message_inbox = self.message_inbox, []
        return out

    def send(self, data: bytes) -> None:
        self.server.stats["rx_bytes"] += len(data)
        self.server._parse(self.link, bytes(data))

    def recv(self) -> bytes:
        data = b"".join(self.packets)
        self.packets.clear()
        return data

    def recv_packets(self) -> list:
        """What the vehicle sent since, one whole MAVLink packet per item (as UDP datagrams)."""
        out, self.packets = self.packets, []
        return out

    def close(self) -> None:
        if self.link is not None:
            self.server._drop_link(self.link)


class SitlServer(MavlinkReceiver, MavlinkParameters, MavlinkStreams):
    """A PX4-like vehicle on MAVLink.

    ``run()`` serves until :meth:`stop`; ``start()`` runs it in a background thread (the
    embedded SITL) and returns once the sockets are bound. Clocks:

    * ``realtime``: simulation time follows the wall clock times ``speedup``.
    * ``lockstep``: simulation time advances only by ``lockstep_step_s`` per
      SET_ATTITUDE_TARGET / SET_POSITION_TARGET_LOCAL_NED received (the project's bridge
      streams one per control step, also before offboard as proof of life). After each
      step the server sends the telemetry due and then ODOMETRY to the stepping link: the
      client waits for that ODOMETRY, so every run is deterministic. While no
      setpoint arrives for a wall-clock second it still heartbeats, so clients can connect.
      With ``lockstep_idle_step_s``, a setpoint outside OFFBOARD (take-off, hold, landing: the
      autopilot flies, the setpoint is only proof of life) advances that much instead; the
      physics and the autopilot keep their own rates, only the client looks less often.
    """

    def __init__(self, vehicle: SitlVehicle, config: Optional[SitlConfig] = None) -> None:
        self.vehicle = vehicle
        self.config = config or SitlConfig()
        vehicle.boot(self.config.home_local_ned_m, self.config.ready_delay_s)
        self.autopilot = vehicle.autopilot
        self.links: list[Link] = []
        self._listeners: list[tuple[LinkConfig, socket.socket]] = []
        self._socket_link: dict = {}
        self.stats = dict(rx_packets=0, rx_bytes=0, bad_data=0, bad_crc=0, unknown_message=0, unsigned_rejected=0,
                          wrong_target=0, commands=0, setpoints=0, setpoints_rejected=0, unhandled=0,
                          tx_packets=0, tx_dropped=0, tx_errors=0, behind_realtime_s=0.0,
                          vision_odometry=0, odometry_rejected=0, lockstep_repeats=0)
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._bound = threading.Event()
        self._error: Optional[BaseException] = None
        self._next_heartbeat_s = 0.0
        self._wall_last_heartbeat = 0.0
        self._boot_unix_s = time.time()

    # ------------------------------------------------------------------ lifecycle

    def bind(self) -> None:
        for lc in self.config.links:
            if lc.kind == "udp":
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                try:
                    sock.bind(lc.local)
                except OSError as e:
                    sock.close()
                    self.close()
                    raise OSError(f"cannot bind {lc.name} link to {lc.local[0]}:{lc.local[1]}: {e.strerror}") from e
                sock.setblocking(False)
                link = Link(self, lc, sock, lc.remote)
                self.links.append(link)
                self._socket_link[sock] = link
            elif lc.kind == "tcp":
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    sock.bind(lc.local)
                except OSError as e:
                    sock.close()
                    self.close()
                    raise OSError(f"cannot bind TCP server to {lc.local[0]}:{lc.local[1]}: {e.strerror}") from e
                sock.listen(4)
                sock.setblocking(False)
                self._listeners.append((lc, sock))
            else:
                raise ValueError(f"unknown link kind {lc.kind!r}")

    def start(self, timeout_s: float = 10.0) -> "SitlServer":
        """Bind and serve in a daemon thread; raises if binding fails."""
        self.bind()
        self._thread = threading.Thread(target=self._run_guarded, name="sitl", daemon=True)
        self._thread.start()
        return self

    def _run_guarded(self) -> None:
        try:
            self.serve()
        except BaseException as e:  # surfaced by stop(); the thread must not die silently
            self._error = e
            log.exception("SITL stopped by an error")

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        self.close()
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError(f"the SITL failed: {err!r}") from err

    def close(self) -> None:
        for link in self.links:
            link.close()
            if link.config.kind == "udp":
                try:
                    link.sock.close()
                except OSError:
                    pass
        for _, sock in self._listeners:
            sock.close()
        self.links, self._listeners, self._socket_link = [], [], {}

    def open_loopback(self, mode: str = "onboard", messages: bool = False) -> "LoopbackConnection":
        """An in-process MAVLink link, for lockstep without sockets (the embedded SITL).

        The client end writes MAVLink bytes with ``send``: the server parses them at once, in
        the caller's thread (so in lockstep a setpoint advances the vehicle before ``send``
        returns), and ``recv`` returns everything the vehicle sent since. The same bytes,
        packed and parsed by pymavlink, as over UDP; no socket, no thread, no wake-up.
        Do not mix with a running ``serve`` thread.

        ``messages=True``: pymavlink message objects instead of bytes, both ways (no packing,
        parsing, float32 rounding, signing or latency): the SITL's inner loop without the wire.
        """
        conn = LoopbackConnection(self, messages)
        lc = LinkConfig(f"loopback{len(self.links)}", ("loopback", 0), None, mode, "loopback")
        link = Link(self, lc, conn, None)
        conn.link = link
        self.links.append(link)
        t = self.vehicle.t_s
        if t + 1e-9 < self._next_heartbeat_s:  # a first heartbeat now, unless the 1 Hz one is due
            self._send_heartbeat(link)
        self._emit_due(t)
        return conn

    def __enter__(self) -> "SitlServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def run(self) -> None:
        """Bind and serve in the calling thread until :meth:`stop` (or Ctrl-C)."""
        self.bind()
        try:
            self.serve()
        finally:
            self.close()

    # ------------------------------------------------------------------ main loop

    def serve(self) -> None:
        self._emit_due(self.vehicle.t_s)
        if self.config.clock == "lockstep":
            self._serve_lockstep()
        else:
            self._serve_realtime()

    def _sockets(self):
        return [link.sock for link in self.links if not link.closed and link.config.kind != "loopback"] + \
            [s for _, s in self._listeners]

    def _serve_realtime(self) -> None:
        speed = self.config.speedup
        tick = self.vehicle.control_period_steps * self.vehicle.dt_s
        wall0, sim0 = time.monotonic(), self.vehicle.t_s
        warned = False
        while not self._stop.is_set():
            target = sim0 + (time.monotonic() - wall0) * speed
            behind = target - self.vehicle.t_s
            if behind > 0.25:  # cannot keep up: let simulation time slip rather than run away
                self.stats["behind_realtime_s"] += behind - 0.25
                sim0 -= behind - 0.25
                target = self.vehicle.t_s + 0.25
                if not warned:
                    log.warning("the SITL cannot keep up with speedup %g; simulation time slips", speed)
                    warned = True
            while self.vehicle.t_s + tick <= target + 1e-9:
                self._step(self.vehicle.t_s + tick)
            next_wall = wall0 + (self.vehicle.t_s + tick - sim0) / speed
            self._poll(max(0.0, min(next_wall - time.monotonic(), 0.05)))

    def _serve_lockstep(self) -> None:
        """Lockstep: busy-poll while the bridge is stepping, sleep in select() once idle.

        A lockstep step is a ping-pong with the client. On a virtual machine, waking a
        process blocked in select() costs one to three hundred microseconds, more than the
        step itself, so while packets keep coming the server polls its sockets without
        blocking (one core at 100 %, as a lockstep simulator is entitled to). After
        LOCKSTEP_SPIN_S without input it blocks again, so an idle SITL costs nothing.
        """
        last_rx = time.monotonic()
        while not self._stop.is_set():
            if self._poll_nowait():
                last_rx = time.monotonic()
                continue
            now = time.monotonic()
            if now - last_rx < LOCKSTEP_SPIN_S:
                os.sched_yield()  # spinning, but the client (and a proxy between) go first when the CPU is short
                continue
            before = self.stats["rx_bytes"]
            self._poll(0.2)
            now = time.monotonic()
            if self.stats["rx_bytes"] != before:
                last_rx = now  # input again: spin for the next setpoint
            if now - self._wall_last_heartbeat > 1.0:  # idle: let clients discover us
                self._send_heartbeat_all()
                self._wall_last_heartbeat = now

    def _poll_nowait(self) -> bool:
        """Read every socket without blocking; True if anything arrived."""
        before = self.stats["rx_bytes"]
        n_links = len(self.links)
        for link in list(self.links):
            if not link.closed and link.config.kind != "loopback":
                self._read(link.sock)
        for _, listener in self._listeners:
            self._read(listener)
        return self.stats["rx_bytes"] != before or len(self.links) != n_links

    def _step(self, t_s: float) -> None:
        self.vehicle.advance_to(t_s)
        self._emit_due(self.vehicle.t_s)

    def _lockstep_advance(self, link: Link) -> None:
        """One lockstep step for the stepping ``link``: advance, send what is due, then ODOMETRY.

        ODOMETRY (time_usec = the new simulation time) is the step's last message, and on the
        stepping link it is sent only here (its regular stream is skipped), so a client that
        reads up to it has seen everything of the step, whatever the timing: deterministic.
        It also carries the full state (position, attitude, velocity, rates).
        """
        vehicle = self.vehicle
        cfg = self.config
        step = cfg.lockstep_step_s
        if cfg.lockstep_idle_step_s is not None and self.autopilot.nav_state is not _NAV_OFFBOARD:
            step = cfg.lockstep_idle_step_s  # the autopilot flies: the client only watches
        vehicle.advance_to(vehicle.t_s + step)
        t = vehicle.t_s
        self._emit_due(t, marker_link=link)
        self._wall_last_heartbeat = time.monotonic()
        if vehicle.noise.accel_m_s2:
            vehicle.telemetry()  # a telemetry snapshot draws the accelerometer noise: keep the sequence
        est = vehicle.estimate  # ODOMETRY is the estimate: no telemetry snapshot needed
        link.send(_odometry(self, link, est.position_ned, est.velocity_ned, est.q_ned_frd, est.rates_frd))
        if link.delayed:
            link.flush_delayed(t)

    def _poll(self, timeout_s: float) -> None:
        socks = self._sockets()
        if not socks:
            time.sleep(timeout_s)
            return
        try:
            readable, _, _ = select.select(socks, [], [], timeout_s)
        except (OSError, ValueError):
            return
        for sock in readable:
            self._read(sock)

    def _read(self, sock: socket.socket) -> None:
        for lc, listener in self._listeners:
            if sock is listener:
                try:
                    conn, addr = listener.accept()
                except OSError:
                    return
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                link = Link(self, lc, conn, addr)
                link.name = f"{lc.name}:{addr[0]}:{addr[1]}"
                self.links.append(link)
                self._socket_link[conn] = link
                log.info("TCP client connected from %s:%s", *addr)
                self._send_heartbeat(link)
                return
        link = self._socket_link.get(sock)
        if link is None:
            return
        for _ in range(64):  # drain, bounded so one flood cannot starve the clock
            try:
                if link.config.kind == "udp":
                    data, addr = sock.recvfrom(65535)
                else:
                    data, addr = sock.recv(65535), link.remote
                    if not data:
                        log.info("TCP client %s disconnected", link.name)
                        self._drop_link(link)
                        return
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionError:
                if link.config.kind == "tcp":
                    self._drop_link(link)
                return
            except OSError:
                return
            self.stats["rx_bytes"] += len(data)
            self._parse(link, data, addr)

    def _drop_link(self, link: Link) -> None:
        link.close()
        self._socket_link.pop(link.sock, None)
        if link in self.links:
            self.links.remove(link)

    def _parse(self, link: Link, data: bytes, addr=None) -> None:
        msgs = None
        if link._kind != "tcp" and link.mav.buf_len() == 0:
            # A datagram is usually exactly one packet: pymavlink's decode() checks the frame
            # (length, CRC, signature) at a fraction of the cost of its byte-wise parser.
            # Anything else (garbage, several packets, a bad CRC) goes through parse_buffer,
            # which resynchronises and reports BAD_DATA as usual.
            try:
                msgs = (link.mav.decode(bytearray(data)),)
            except Exception:
                msgs = None
        try:
            if msgs is None:
                msgs = link.mav.parse_buffer(data)
        except Exception as e:  # robust_parsing makes this rare; never let input kill the server
            self.stats["bad_data"] += 1
            log.debug("unparseable input on %s: %s", link.name, e)
            return
        for msg in msgs or ():
            # Reply to whoever talks MAVLink to us (PX4's UDP links do), but only once a packet
            # proved valid: a stray datagram of garbage must not take the telemetry away.
            if addr is not None and link.config.kind == "udp" and addr != link.remote \
                    and msg.get_type() != "BAD_DATA" and msg.get_srcSystem() != self.config.system_id:
                link.remote = addr
            try:
                self._handle(link, msg)
            except Exception:  # a bug in a handler must not take the vehicle down
                self.stats["unhandled"] += 1
                log.exception("error handling %s", msg.get_type())
