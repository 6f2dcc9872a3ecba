"""The SITL's MAVLink endpoint: links, telemetry streams, commands, parameters, clocks.

Every byte goes through pymavlink (MAVLink 2, ``common`` dialect): one ``MAVLink`` object
per link packs what we send and parses what we receive. The vehicle (``sitl/vehicle.py``) and
its logic (``sitl/px4/commander.py``) are pure; this module is the shell around them.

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
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

from mavquad.frames import euler_from_quaternion, geodetic_from_ned, ned_from_geodetic
from mavquad.link.messages import stamp
from mavquad.vehicle import PWM_DISARMED_US, pwm_from_motor_force
from sitl.px4 import commander as ap
from sitl.px4.parameters import decode as param_decode
from sitl.vehicle import DEFAULT_HOME_LOCAL_NED, DEFAULT_READY_DELAY_S, SitlVehicle, Telemetry

log = logging.getLogger("sitl")

# PX4 AUTOPILOT_VERSION (mavlink_main.cpp send_autopilot_capabilities)
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "1.15.0 release"

# PX4 default stream rates [Hz] (mavlink_main.cpp, MAVLINK_MODE_ONBOARD / NORMAL), for the
# messages this SITL produces; onboard rates checked against a real v1.15.2 SIH
# (tests/test_differential_px4.py, docs/sitl_vs_px4.md). HEARTBEAT is separate: strictly 1 Hz,
# nothing extra on a mode change (a mode switch shows up to 1 s late, as on PX4).
M = mavlink
ONBOARD_STREAMS = {
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0, M.MAVLINK_MSG_ID_ODOMETRY: 30.0, M.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5, M.MAVLINK_MSG_ID_HOME_POSITION: 0.5, M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_VFR_HUD: 10.0, M.MAVLINK_MSG_ID_GPS_RAW_INT: 8.0,  # measured 7.95 (SIH's GPS rate)
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 0.0, M.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
}
NORMAL_STREAMS = {
    M.MAVLINK_MSG_ID_ATTITUDE: 15.0, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    M.MAVLINK_MSG_ID_ALTITUDE: 1.0, M.MAVLINK_MSG_ID_ATTITUDE_TARGET: 2.0,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1.5, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0, M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5, M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0, M.MAVLINK_MSG_ID_VFR_HUD: 4.0, M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 0.0, M.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
}
STREAM_SETS = {"onboard": ONBOARD_STREAMS, "normal": NORMAL_STREAMS}
# Rate 0 above: sent once per link (PX4 sends GPS_GLOBAL_ORIGIN when the origin is set, not as a
# stream: one per boot measured). Until the attitude estimate is valid (a fraction of the
# readiness delay) PX4 sends no ATTITUDE, ATTITUDE_QUATERNION or GLOBAL_POSITION_INT.
NEED_ATTITUDE = frozenset({M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                           M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT})

# Messages PX4 accepts unsigned even with signing on (mavlink_sign_control.cpp).
UNSIGNED_ALLOWED = frozenset({M.MAVLINK_MSG_ID_RADIO_STATUS, M.MAVLINK_MSG_ID_ADSB_VEHICLE,
                              M.MAVLINK_MSG_ID_COLLISION})
SIGNING_EPOCH_S = 1420070400  # 2015-01-01, MAVLink 2 signing timestamps count 10 µs from here

# Commands the MAVLink module answers itself (mavlink_receiver.cpp); these also accept
# target_system 0 for the two capability requests.
TARGET_SYSTEM_ZERO_OK = {M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_REQUEST_PROTOCOL_VERSION}

_ZERO3 = (0.0, 0.0, 0.0)
_NAV_OFFBOARD = ap.NavState.OFFBOARD  # read at every lockstep step: a global, not an Enum lookup
STATUSTEXT_REJECT_INTERVAL_S = 5.0  # at most one "setpoint rejected" STATUSTEXT per link per 5 s
STATUSTEXT_QUEUE = 8  # texts kept for a link until it heartbeats as a GCS
STATUSTEXT_CHUNK = 50  # STATUSTEXT.text is char[50]: PX4 sends longer texts in chunks (same id, chunk_seq)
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


class SitlServer:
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
                          tx_packets=0, tx_dropped=0, tx_errors=0, behind_realtime_s=0.0)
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

    # ------------------------------------------------------------------ input

    def _handle(self, link: Link, msg) -> None:
        mtype = msg.get_type()
        handler = _HANDLERS.get(mtype)
        if handler is None:
            if mtype == "BAD_DATA":
                reason = getattr(msg, "reason", "")
                if "signature" in reason:
                    self.stats["unsigned_rejected"] += 1
                elif "CRC" in reason or "crc" in reason:
                    self.stats["bad_crc"] += 1
                elif "unknown" in reason.lower():
                    self.stats["unknown_message"] += 1
                else:
                    self.stats["bad_data"] += 1
                return
            if mtype.startswith("UNKNOWN_"):  # pymavlink's MAVLink_unknown: a valid frame, unknown id
                self.stats["unknown_message"] += 1
                return
        self.stats["rx_packets"] += 1
        cfg = self.config
        if msg.get_srcSystem() == cfg.system_id and msg.get_srcComponent() == cfg.component_id:
            return  # our own packets echoed back
        if handler is None:
            if mtype not in ("SYSTEM_TIME", "REQUEST_DATA_STREAM", "RADIO_STATUS"):
                self.stats["unhandled"] += 1
            return
        handler(self, link, msg)

    def _for_us(self, target_system: int, target_component: int) -> bool:
        cfg = self.config
        return target_system in (0, cfg.system_id) and target_component in (0, cfg.component_id)

    def _on_command_long(self, link: Link, msg) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(link, msg, msg.command, p, None)

    def _on_command_int(self, link: Link, msg) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(link, msg, msg.command, p, msg.frame)

    def _command(self, link: Link, msg, command: int, p: tuple, frame_int: Optional[int]) -> None:
        self.stats["commands"] += 1
        cfg = self.config
        ts, tc = msg.target_system, msg.target_component
        ok = ts == cfg.system_id or (ts == 0 and command in TARGET_SYSTEM_ZERO_OK)
        if not (ok and tc in (0, cfg.component_id)):
            self.stats["wrong_target"] += 1
            self._ack(link, msg, command, ap.FAILED)
            return
        t = self.vehicle.t_s
        if command == M.MAV_CMD_DO_REPOSITION or command == M.MAV_CMD_NAV_TAKEOFF:
            p = self._global_params(command, p, frame_int)
        handler = _MAVLINK_COMMANDS.get(command)
        if handler is not None:
            result = handler(self, link, msg, p)
            if result is not None:
                self._ack(link, msg, command, result)
            return
        if command in ap.AUTOPILOT_COMMANDS:
            result = self.autopilot.command(t, command, p)
        else:
            result = ap.UNSUPPORTED
        self._ack(link, msg, command, result)
        self._after_autopilot()

    def _global_params(self, command: int, p: tuple, frame_int: Optional[int]) -> tuple:
        """Global coordinates of DO_REPOSITION / NAV_TAKEOFF into the autopilot's terms."""
        home = self.vehicle.home
        lat, lon, alt = p[4], p[5], p[6]
        if frame_int is not None:
            lat, lon = lat * 1e-7, lon * 1e-7
            if frame_int in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT) and math.isfinite(alt):
                alt = alt + home[2]
        if command == M.MAV_CMD_NAV_TAKEOFF:
            return p[:6] + (alt,)
        hx, hy, hz = self.vehicle.home_local_ned  # into the local frame, where home is not the origin
        north = east = math.nan
        if math.isfinite(lat) and math.isfinite(lon) and (lat != 0.0 or lon != 0.0):
            north, east = ned_from_geodetic(lat, lon, home[0], home[1])
            north, east = north + hx, east + hy
        down = hz - (alt - home[2]) if math.isfinite(alt) else math.nan
        return p[:4] + (north, east, down)

    def _ack(self, link: Link, msg, command: int, result: int) -> None:
        link.send(link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _after_autopilot(self) -> None:
        """Send what the autopilot said. No heartbeat here: PX4 heartbeats strictly at 1 Hz, a
        mode change shows in the next one."""
        a = self.autopilot
        if a.statustexts:
            for sev, text in a.statustexts:
                self.send_statustext(sev, text)
            a.statustexts.clear()

    # commands answered by the MAVLink module (return the result, or None if already acked)

    def _cmd_request_message(self, link: Link, msg, p: tuple):
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        builder = _BUILDERS.get(msg_id)
        if builder is None:
            return ap.DENIED
        # the message, then the ACK: PX4's receiver sends it while handling the command (measured:
        # AUTOPILOT_VERSION arrives before the COMMAND_ACK)
        link.send(builder(self, link, self.vehicle.telemetry()))
        self._ack(link, msg, M.MAV_CMD_REQUEST_MESSAGE, ap.ACCEPTED)
        return None

    def _cmd_autopilot_capabilities(self, link: Link, msg, p: tuple):
        link.send(_build_autopilot_version(self, link, None))
        self._ack(link, msg, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, ap.ACCEPTED)
        return None

    def _cmd_home(self, link: Link, msg, p: tuple):
        link.send(_build_home_position(self, link, None))
        self._ack(link, msg, M.MAV_CMD_GET_HOME_POSITION, ap.ACCEPTED)
        return None

    def _cmd_set_message_interval(self, link: Link, msg, p: tuple):
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return ap.DENIED
        msg_id, interval_us = int(p[0]), p[1]
        if msg_id not in _BUILDERS or msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return ap.FAILED
        if interval_us < 0:
            link.intervals.pop(msg_id, None)
        elif interval_us == 0:
            default = STREAM_SETS[link.config.mode].get(msg_id)
            if default is None:
                link.intervals.pop(msg_id, None)
            else:
                link.intervals[msg_id] = 1.0 / default
        else:
            link.intervals[msg_id] = max(interval_us * 1e-6, 1e-3)
        t = self.vehicle.t_s
        link.next_due[msg_id] = max(t, self.autopilot.attitude_valid_at_s()) if msg_id in NEED_ATTITUDE else t
        link.next_any_due = t
        return ap.ACCEPTED

    def _cmd_get_message_interval(self, link: Link, msg, p: tuple):
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id not in _BUILDERS:
            return ap.DENIED
        interval = link.intervals.get(msg_id)
        us = 1_000_000 if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT else (-1 if interval is None else int(interval * 1e6))
        link.send(link.mav.message_interval_encode(msg_id, us))
        self._ack(link, msg, M.MAV_CMD_GET_MESSAGE_INTERVAL, ap.ACCEPTED)
        return None

    def _cmd_reboot(self, link: Link, msg, p: tuple):
        action = int(p[0]) if math.isfinite(p[0]) else -1
        if action == 0:
            return ap.ACCEPTED
        if action not in (1, 3):
            return ap.UNSUPPORTED
        if self.autopilot.armed:
            return ap.DENIED
        self._ack(link, msg, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, ap.ACCEPTED)
        self.vehicle.autopilot.reset()
        self.autopilot.boot_s = self.vehicle.t_s  # readiness starts over
        self.send_statustext(M.MAV_SEVERITY_INFO, "Rebooting: autopilot state reset")
        self._after_autopilot()
        return None

    def _cmd_protocol_version(self, link: Link, msg, p: tuple):
        return ap.ACCEPTED  # PROTOCOL_VERSION (300) is not in pymavlink's common dialect

    # setpoints and other messages

    def _on_set_attitude_target(self, link: Link, msg) -> None:
        cfg = self.config
        if not (msg.target_system in (0, cfg.system_id) and msg.target_component in (0, cfg.component_id)):
            self.stats["wrong_target"] += 1  # not _for_us: this runs at the control rate
            return
        self.stats["setpoints"] += 1
        a = self.autopilot
        if a.params["MAV_FWDEXTSP"]:
            # q and thrust_body as decoded (lists): set_attitude_target only reads them
            why = a.set_attitude_target(
                self.vehicle.t_s, msg.type_mask, msg.q,
                (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), msg.thrust,
                getattr(msg, "thrust_body", _ZERO3))
            if why:
                self._setpoint_rejected(link, why)
        if cfg.clock == "lockstep":
            self._lockstep_advance(link)

    def _on_set_position_target_local_ned(self, link: Link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats["wrong_target"] += 1
            return
        self.stats["setpoints"] += 1
        if self.autopilot.params["MAV_FWDEXTSP"]:
            why = self.autopilot.set_position_target_local_ned(
                self.vehicle.t_s, msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate)
            if why:
                self._setpoint_rejected(link, why)
        if self.config.clock == "lockstep":
            self._lockstep_advance(link)

    def _setpoint_rejected(self, link: Link, why: str) -> None:
        self.stats["setpoints_rejected"] += 1
        self._warn_limited(link, f"Setpoint rejected: {why}")

    def _warn_limited(self, link: Link, text: str) -> None:
        """A warning STATUSTEXT to ``link``, at most one per STATUSTEXT_REJECT_INTERVAL_S."""
        t = self.vehicle.t_s
        if link.gcs_seen and t - link.last_reject_text_s >= STATUSTEXT_REJECT_INTERVAL_S:
            link.last_reject_text_s = t
            self._statustext(link, M.MAV_SEVERITY_WARNING, text)

    def _on_heartbeat(self, link: Link, msg) -> None:
        if msg.type == M.MAV_TYPE_GCS and not link.gcs_seen:
            link.gcs_seen = True
            while link.pending_texts:
                self._statustext(link, *link.pending_texts.popleft())

    def _on_set_mode(self, link: Link, msg) -> None:
        """SET_MODE (11): PX4 turns it into DO_SET_MODE and answers with COMMAND_ACK(176)."""
        if msg.target_system not in (0, self.config.system_id):
            self.stats["wrong_target"] += 1
            return
        main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
        result = self.autopilot.set_mode(self.vehicle.t_s, msg.base_mode, main, sub)
        self._ack(link, msg, M.MAV_CMD_DO_SET_MODE, result)
        self._after_autopilot()

    def _on_manual_control(self, link: Link, msg) -> None:
        if msg.target != self.config.system_id:
            self.stats["wrong_target"] += 1
            return
        self.autopilot.manual_control(self.vehicle.t_s, msg.x, msg.y, msg.z, msg.r)

    def _on_ping(self, link: Link, msg) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            link.send(link.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_timesync(self, link: Link, msg) -> None:
        if msg.tc1 == 0:  # a request: answer with our clock (ns) and echo theirs
            link.send(link.mav.timesync_encode(self.vehicle.t_us * 1000, msg.ts1))

    def _on_param_request_list(self, link: Link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats["wrong_target"] += 1
            return
        link.param_queue.extend(self.autopilot.params)

    def _on_param_request_read(self, link: Link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats["wrong_target"] += 1
            return
        params = self.autopilot.params
        name = msg.param_id if msg.param_index < 0 else params.name_at(msg.param_index)
        if name in params:
            self._send_param(link, name)

    def _on_param_set(self, link: Link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.stats["wrong_target"] += 1
            return
        params = self.autopilot.params
        name = msg.param_id
        if name not in params:
            self._warn_limited(link, f"Parameter {name} not found")
            return
        d = params.definition(name)
        if msg.param_type != d.mav_type:  # PX4 mavlink_parameters.cpp: INT32/INT32, REAL32/REAL32 only
            self._warn_limited(link, f"Param {name}: types mismatch")
            return
        value = param_decode(msg.param_type, msg.param_value)
        why = params.set(name, value)
        if why:  # the param protocol's "rejected": answer with the unchanged value
            self.send_statustext(M.MAV_SEVERITY_WARNING, f"Param set rejected: {why}")
        self._send_param(link, name)

    def _send_param(self, link: Link, name: str) -> None:
        params = self.autopilot.params
        d = params.definition(name)
        link.send(link.mav.param_value_encode(name.encode(), params.wire_value(name), d.mav_type,
                                              len(params), params.index(name)))

    # ------------------------------------------------------------------ output

    def _boot_ms(self) -> int:
        return (self.vehicle.t_us // 1000) & 0xFFFFFFFF

    def _unix_us(self) -> int:
        return int(self._boot_unix_s * 1e6) + self.vehicle.t_us

    def send_statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT to every link on which a GCS heartbeat was seen (as PX4)."""
        for link in self.links:
            if link.gcs_seen:
                self._statustext(link, severity, text)
            else:
                link.pending_texts.append((severity, text))

    @staticmethod
    def _statustext(link: Link, severity: int, text: str) -> None:
        """One text on ``link`` as PX4 sends it: numbered, in 50-character chunks sharing the number."""
        data = text.encode()
        msg_id = link.statustext_id
        link.statustext_id = msg_id % 0xFFFF + 1  # 1..65535
        for seq, start in enumerate(range(0, max(len(data), 1), STATUSTEXT_CHUNK)):
            link.send(link.mav.statustext_encode(severity, data[start:start + STATUSTEXT_CHUNK], msg_id, seq))

    def _send_heartbeat(self, link: Link) -> None:
        link.send(_build_heartbeat(self, link, None))

    def _send_heartbeat_all(self) -> None:
        for link in self.links:
            self._send_heartbeat(link)

    def _emit_due(self, t: float, marker_link: Optional[Link] = None) -> None:
        """Send everything due at simulation time ``t``: autopilot output, heartbeat, streams."""
        a = self.autopilot
        if a.statustexts:
            self._after_autopilot()
        t_eps = t + 1e-9
        if t_eps >= self._next_heartbeat_s:
            self._next_heartbeat_s = t + 1.0
            self._send_heartbeat_all()
        tel = None
        for link in self.links:
            if link.param_queue or link.delayed:
                for _ in range(min(len(link.param_queue), 20)):  # parameter list, paced
                    self._send_param(link, link.param_queue.popleft())
                if link.delayed:
                    link.flush_delayed(t)
            if t_eps < link.next_any_due:
                continue
            due = link.next_due
            earliest = math.inf
            for msg_id, interval in link.intervals.items():
                nd = due.get(msg_id, 0.0)
                if t_eps >= nd:
                    if link is marker_link and msg_id == M.MAVLINK_MSG_ID_ODOMETRY:
                        nd = due[msg_id] = t + interval
                    else:
                        if tel is None:
                            tel = self.vehicle.telemetry_view()  # fields computed as the builders ask
                        link.send(_BUILDERS[msg_id](self, link, tel))
                        # keep the phase; after a long gap restart from now
                        nd += interval
                        if nd <= t:
                            nd = t + interval
                        due[msg_id] = nd
                if nd < earliest:
                    earliest = nd
            link.next_any_due = earliest


# ---------------------------------------------------------------------- message builders
# One function per message the SITL produces: (server, link, telemetry) -> pymavlink message.


def _ms(srv: SitlServer) -> int:
    return srv._boot_ms()


def _us(srv: SitlServer) -> int:
    return srv.vehicle.t_us


def _build_heartbeat(srv, link, tel):
    a = srv.autopilot
    return link.mav.heartbeat_encode(int(a.params["MAV_TYPE"]), M.MAV_AUTOPILOT_PX4, a.base_mode, a.custom_mode,
                                     a.system_status, 3)


def _build_attitude(srv, link, tel: Telemetry):
    roll, pitch, yaw = euler_from_quaternion(*tel.q_ned_frd)
    return link.mav.attitude_encode(_ms(srv), roll, pitch, yaw, *tel.rates_frd)


def _build_attitude_quaternion(srv, link, tel: Telemetry):
    return link.mav.attitude_quaternion_encode(_ms(srv), *tel.q_ned_frd, *tel.rates_frd, [0.0, 0.0, 0.0, 0.0])


def _build_local_position_ned(srv, link, tel: Telemetry):
    return link.mav.local_position_ned_encode(_ms(srv), *tel.position_ned, *tel.velocity_ned)


def _heading_cdeg(tel: Telemetry) -> int:
    yaw = euler_from_quaternion(*tel.q_ned_frd)[2]
    return int(round(math.degrees(yaw) % 360.0 * 100.0)) % 36000


def _build_global_position_int(srv, link, tel: Telemetry):
    vn, ve, vd = tel.velocity_ned
    return link.mav.global_position_int_encode(
        _ms(srv), int(round(tel.lat_deg * 1e7)), int(round(tel.lon_deg * 1e7)), int(round(tel.alt_amsl_m * 1000)),
        int(round(_height_above_home(srv, tel) * 1000)), _clip16(vn * 100), _clip16(ve * 100), _clip16(vd * 100),
        _heading_cdeg(tel))


def _height_above_home(srv, tel) -> float:
    """GLOBAL_POSITION_INT.relative_alt / ALTITUDE.altitude_relative: above home, not above the
    local origin (which lies above the ground, see SitlConfig.home_local_ned_m)."""
    return srv.vehicle.home_local_ned[2] - tel.position_ned[2]


def _clip16(v: float) -> int:
    return int(max(-32767, min(32767, round(v))))


def _build_gps_raw_int(srv, link, tel: Telemetry):
    vn, ve, vd = tel.velocity_ned
    speed = math.hypot(vn, ve)
    cog = int(round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100)) % 36000 if speed > 0.1 else 65535
    return link.mav.gps_raw_int_encode(
        _us(srv), M.GPS_FIX_TYPE_3D_FIX, int(round(tel.lat_deg * 1e7)), int(round(tel.lon_deg * 1e7)),
        int(round(tel.alt_amsl_m * 1000)), 70, 100, min(65534, int(speed * 100)), cog, 12,
        int(round(tel.alt_amsl_m * 1000)), 500, 800, 100, 0, 0)


def _pressure_hpa(alt_amsl_m: float) -> float:
    """ISA barometric pressure at an altitude (what the simulated barometer reads)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def _build_scaled_pressure(srv, link, tel: Telemetry):
    return link.mav.scaled_pressure_encode(_ms(srv), _pressure_hpa(tel.alt_amsl_m), 0.0, 2500, 0)


def _build_gps_global_origin(srv, link, tel):
    """The local frame's origin: home moved by minus home's local position (z down: above home)."""
    v = srv.vehicle
    hx, hy, hz = v.home_local_ned
    lat, lon = geodetic_from_ned(-hx, -hy, v.home[0], v.home[1])
    return link.mav.gps_global_origin_encode(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                             int(round((v.home[2] + hz) * 1000)), _us(srv))


def _build_highres_imu(srv, link, tel: Telemetry):
    alt = tel.alt_amsl_m
    pressure_hpa = _pressure_hpa(alt)
    return link.mav.highres_imu_encode(_us(srv), *tel.accel_frd, *tel.rates_frd, 0.21, 0.0, 0.43,
                                       pressure_hpa, 0.0, alt, 25.0, 0x1FFF, 0)


_UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20  # MAVLink: first element NaN = covariance unknown


def _build_odometry(srv, link, tel: Telemetry):
    """ODOMETRY as PX4 v1.15 streams it: pose in LOCAL_NED (frame_id 1), and the twist in LOCAL_NED
    too (child_frame_id 1: velocity in local NED, not body FRD; rates are body FRD as always)."""
    return _odometry(srv, link, tel.position_ned, tel.velocity_ned, tel.q_ned_frd, tel.rates_frd)


def _odometry(srv, link, position_ned, velocity_ned, q, rates_frd):
    """ODOMETRY of a pose, NED velocity and FRD rates (the lockstep marker sends it every step).

    On a bytes link the message object is reused: every caller sends it at once, pymavlink
    packs it then, and nothing keeps it (a link of message objects gets a new one each time)."""
    msg = link.odometry_message
    if msg is None:
        msg = link.mav.odometry_encode(
            srv.vehicle.t_us, _FRAME_LOCAL_NED, _FRAME_LOCAL_NED, *position_ned, list(q),
            *velocity_ned, *rates_frd, _UNKNOWN_COVARIANCE, _UNKNOWN_COVARIANCE, 0, _ESTIMATOR_NAIVE, 100)
        if not link._messages:
            link.odometry_message = msg
        return msg
    msg.time_usec = srv.vehicle.t_us
    msg.x, msg.y, msg.z = position_ned
    msg.q = list(q)
    msg.vx, msg.vy, msg.vz = velocity_ned
    msg.rollspeed, msg.pitchspeed, msg.yawspeed = rates_frd
    return msg


_FRAME_LOCAL_NED, _ESTIMATOR_NAIVE = M.MAV_FRAME_LOCAL_NED, M.MAV_ESTIMATOR_TYPE_NAIVE


def _build_servo_output_raw(srv, link, tel: Telemetry):
    """The motor commands as PWM, servo i = thesis motor i (the SITL's airframe is the thesis's
    '+' frame in its own numbering); PWM_DISARMED_US while disarmed, as PX4's PWM_MAIN_DISn."""
    a = srv.autopilot
    if a.armed:
        pwm = [pwm_from_motor_force(srv.vehicle.vehicle, f) for f in a.last_motor_forces]
    else:
        pwm = [PWM_DISARMED_US] * 4
    return link.mav.servo_output_raw_encode(srv.vehicle.t_us & 0xFFFFFFFF, 0, *pwm, 0, 0, 0, 0)


def _build_altitude(srv, link, tel: Telemetry):
    rel = _height_above_home(srv, tel)
    return link.mav.altitude_encode(_us(srv), tel.alt_amsl_m, tel.alt_amsl_m, -tel.position_ned[2], rel,
                                    math.nan, rel)


def _build_attitude_target(srv, link, tel):
    a = srv.autopilot
    q = a.last_q_sp
    return link.mav.attitude_target_encode(_ms(srv), 0, list(q), *a.last_rates_sp, a.last_thrust_norm)


def _build_position_target_local_ned(srv, link, tel):
    a = srv.autopilot
    sp = a.trajectory_sp if a.nav_state is ap.NavState.OFFBOARD else None
    if sp is None:
        pos = tuple(a._carrot) if a._carrot is not None else (math.nan,) * 3
        sp = (pos, (math.nan,) * 3, (math.nan,) * 3, a._hold[1] if a._hold else math.nan, math.nan)
    pos, vel, acc, yaw, yr = sp
    return link.mav.position_target_local_ned_encode(_ms(srv), M.MAV_FRAME_LOCAL_NED, 0, *pos, *vel, *acc, yaw, yr)


def _build_extended_sys_state(srv, link, tel):
    return link.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, srv.autopilot.landed_state)


def _battery(srv):
    """A simple battery: 4S, 1 % per minute from 100 % down to a floor of 20 % (no battery failsafe)."""
    remaining = max(20, 100 - int(srv.vehicle.t_s / 60.0))
    cell_v = 3.5 + 0.7 * remaining / 100.0
    return remaining, cell_v * int(srv.autopilot.params["BAT1_N_CELLS"])


def _build_sys_status(srv, link, tel):
    a = srv.autopilot
    health = a.sensors_health(srv.vehicle.t_s)
    present = ap.SENSORS_PRESENT | ap.PREARM_CHECK
    remaining, volts = _battery(srv)
    return link.mav.sys_status_encode(present, present, health, 250, int(volts * 1000), 1000 if a.armed else 100,
                                      remaining, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def _build_battery_status(srv, link, tel):
    remaining, volts = _battery(srv)
    n = int(srv.autopilot.params["BAT1_N_CELLS"])
    cells = [int(volts / n * 1000)] * n + [65535] * (10 - n)
    return link.mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500, cells,
                                          1000 if srv.autopilot.armed else 100, -1, -1, remaining, 0,
                                          M.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0)


def _build_home_position(srv, link, tel):
    """HOME_POSITION: home geodetic and in the local frame. Until the estimate is valid PX4 sends
    it with x = y = z = 0 (measured): a client must not take the local frame from it then."""
    v = srv.vehicle
    lat, lon, alt = v.home
    x, y, z = v.home_local_ned if v.t_s >= srv.autopilot.attitude_valid_at_s() else _ZERO3
    return link.mav.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                         x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, _us(srv))


def _build_system_time(srv, link, tel):
    return link.mav.system_time_encode(srv._unix_us(), srv._boot_ms())


def _build_vfr_hud(srv, link, tel: Telemetry):
    vn, ve, vd = tel.velocity_ned
    return link.mav.vfr_hud_encode(math.hypot(vn, ve), math.hypot(vn, ve), _heading_cdeg(tel) // 100,
                                   int(round(srv.autopilot.last_thrust_norm * 100)), tel.alt_amsl_m, -vd)


def _build_autopilot_version(srv, link, tel):
    sysid = srv.config.system_id
    return link.mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                             0, 0, 0x4D41565155414400 + sysid, [0] * 18)


_BUILDERS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: _build_heartbeat,
    M.MAVLINK_MSG_ID_ATTITUDE: _build_attitude,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _build_attitude_quaternion,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _build_local_position_ned,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: _build_global_position_int,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: _build_gps_raw_int,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: _build_highres_imu,
    M.MAVLINK_MSG_ID_ODOMETRY: _build_odometry,
    M.MAVLINK_MSG_ID_ALTITUDE: _build_altitude,
    M.MAVLINK_MSG_ID_ATTITUDE_TARGET: _build_attitude_target,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: _build_position_target_local_ned,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _build_extended_sys_state,
    M.MAVLINK_MSG_ID_SYS_STATUS: _build_sys_status,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: _build_battery_status,
    M.MAVLINK_MSG_ID_HOME_POSITION: _build_home_position,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: _build_system_time,
    M.MAVLINK_MSG_ID_VFR_HUD: _build_vfr_hud,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: _build_autopilot_version,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: _build_gps_global_origin,
    M.MAVLINK_MSG_ID_SCALED_PRESSURE: _build_scaled_pressure,
    M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: _build_servo_output_raw,
}

_MAVLINK_COMMANDS = {
    M.MAV_CMD_REQUEST_MESSAGE: SitlServer._cmd_request_message,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: SitlServer._cmd_autopilot_capabilities,
    M.MAV_CMD_REQUEST_PROTOCOL_VERSION: SitlServer._cmd_protocol_version,
    M.MAV_CMD_GET_HOME_POSITION: SitlServer._cmd_home,
    M.MAV_CMD_SET_MESSAGE_INTERVAL: SitlServer._cmd_set_message_interval,
    M.MAV_CMD_GET_MESSAGE_INTERVAL: SitlServer._cmd_get_message_interval,
    M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: SitlServer._cmd_reboot,
}

_HANDLERS = {
    "HEARTBEAT": SitlServer._on_heartbeat,
    "COMMAND_LONG": SitlServer._on_command_long,
    "COMMAND_INT": SitlServer._on_command_int,
    "SET_ATTITUDE_TARGET": SitlServer._on_set_attitude_target,
    "SET_POSITION_TARGET_LOCAL_NED": SitlServer._on_set_position_target_local_ned,
    "SET_MODE": SitlServer._on_set_mode,
    "MANUAL_CONTROL": SitlServer._on_manual_control,
    "PING": SitlServer._on_ping,
    "TIMESYNC": SitlServer._on_timesync,
    "PARAM_REQUEST_LIST": SitlServer._on_param_request_list,
    "PARAM_REQUEST_READ": SitlServer._on_param_request_read,
    "PARAM_SET": SitlServer._on_param_set,
}
