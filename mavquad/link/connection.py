"""A MAVLink connection to one autopilot: any pymavlink URL, or an in-process transport.

``Connection(url)`` opens what pymavlink opens (``udpin:0.0.0.0:14540``, ``udpout:…``,
``tcp:host:port``, ``/dev/ttyACM0,921600``); ``Connection(transport=…)`` speaks through an
object with ``send(bytes)`` / ``recv() -> bytes`` (the embedded SITL's loopback link). It
heartbeats as MAVSDK does (MAV_TYPE_GCS: PX4 sends STATUSTEXT only to links where it saw a GCS
heartbeat, so only then does the user learn why the autopilot refused something), keeps
:class:`VehicleTelemetry` up to date, logs every packet both ways to a tlog when given a
writer, and runs commands with PX4/MAVSDK's retry rule (0.5 s timeout, 3 retries) and a clear
error naming what the autopilot said.

A link that dies — a TCP peer gone (EOF), a serial device unplugged, no vehicle HEARTBEAT for
``heartbeat_timeout_s`` — raises :class:`LinkLost` from :meth:`Connection.poll` at once,
instead of reading a closed socket in a tight loop.

Unused COMMAND_LONG parameters are sent as 0: a NaN there kills ArduPilot's SITL (floating
point exception); callers pass NaN explicitly only where PX4 documents it as "unchanged".
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable, Optional

from pymavlink.dialects.v20 import common as mavlink

from mavquad.link.messages import stamp
from mavquad.link.param_encoding import int32_to_wire
from mavquad.link.quality import LinkQuality
from mavquad.link.signing import UNSIGNED_ALLOWED, silence_hint
from mavquad.link.telemetry import VehicleTelemetry
from mavquad.link.unread import SelectiveMAVLink, make_selective

MAV_TYPE_GCS = mavlink.MAV_TYPE_GCS
MAV_AUTOPILOT_INVALID = mavlink.MAV_AUTOPILOT_INVALID
MAV_STATE_ACTIVE = mavlink.MAV_STATE_ACTIVE
MAV_COMP_ID_ONBOARD_COMPUTER = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
_MAGIC_V2 = mavlink.PROTOCOL_MARKER_V2
_SETPOINT_IDS = (mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED)

RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                5: "IN_PROGRESS", 6: "CANCELLED"}


#: Bytes asked of a stream link (TCP, serial) per read; a UDP read is one datagram whatever it is.
_READ_BYTES = 4096
#: One poll reads for at most this long once its wait is over (one 250 Hz control period).
POLL_BUDGET_S = 0.004


class LinkError(RuntimeError):
    """The vehicle did not do what was asked; the message says what it said."""


class LinkLost(LinkError):
    """The link itself is gone (peer closed, device removed, heartbeats stopped)."""


class Connection:
    def __init__(self, url: Optional[str] = None, *, transport=None, source_system: int = 245,
                 source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER, tlog=None,
                 clock: Callable[[], float] = time.monotonic, heartbeat_timeout_s: Optional[float] = 3.0,
                 signing_key: Optional[bytes] = None) -> None:
        if (url is None) == (transport is None):
            raise ValueError("give a connection URL or a transport, not both")
        self.url = url or "loopback"
        self.clock = clock
        self.tlog = tlog
        self._rx_logged: list = []  # (t_unix_s, frame) received in the current poll, not yet written
        self.telemetry = VehicleTelemetry()
        #: No vehicle HEARTBEAT for this long (once one came) is a lost link; None: never (lockstep,
        #: where the vehicle's clock only moves when stepped and the stepping has its own bound).
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._transport = transport
        # An in-process transport that takes message objects (mavquad.link.messages): no bytes.
        self._messages = bool(getattr(transport, "messages", False))
        self._packets = hasattr(transport, "recv_packets")  # one packet per item: decode each directly
        #: A sent message is packed at once and not kept (bytes on the wire, or a pymavlink URL):
        #: a sender may refill and send the same message object again.
        self.packs_at_send = not self._messages
        if self._messages and tlog is not None:
            raise ValueError("a message-object transport has no wire bytes to log: no tlog")
        if transport is not None:
            self.mav = SelectiveMAVLink(self, source_system, source_component)
            self.mav.robust_parsing = True
            self._master = None
        else:
            from pymavlink import mavutil

            # MAVLink 2 from the first byte: mavutil picks its v1 dialect unless MAVLINK20 is set,
            # and a v1 frame cannot be signed (nor carry the newer fields)
            os.environ.setdefault("MAVLINK20", "1")
            try:
                self._master = mavutil.mavlink_connection(url, source_system=source_system,
                                                          source_component=source_component, dialect="common",
                                                          robust_parsing=True)
            except Exception as e:  # pymavlink raises many kinds for a bad URL / busy port / no device
                raise LinkError(f"cannot open {url!r}: {e}") from e
            self.mav = self._master.mav
            make_selective(self.mav)  # the messages nobody reads stay packed (mavquad.link.unread)
            self.mav.set_send_callback(self._on_send)
            # pymavlink prints "EOF on TCP socket" and tries to reconnect, returning nothing, so a
            # reader of a closed TCP link spins forever: make the end of the link an error instead.
            if hasattr(self._master, "handle_eof"):
                self._master.handle_eof = self._peer_closed
                self._master.handle_disconnect = self._peer_closed
        self._next_heartbeat = -math.inf
        self._last_rx = -math.inf
        #: Round-trip time, loss, setpoint rate (mavquad.link.quality), fed by poll() and send().
        self.quality = LinkQuality()
        self.signing = signing_key is not None
        if signing_key is not None:
            self._setup_signing(signing_key)

    def _setup_signing(self, key: bytes) -> None:
        """MAVLink 2 signing, pymavlink's own: sign everything sent, drop unsigned input (but
        what PX4 also takes unsigned: radio status, ADS-B)."""
        if not isinstance(key, (bytes, bytearray)) or len(key) != 32:
            raise ValueError("a MAVLink 2 signing key is 32 bytes (mavquad.link.signing.parse_signing_key)")
        if self._messages:
            raise ValueError("a message-object transport has no bytes to sign")
        if self._master is not None:
            self._master.setup_signing(bytes(key), sign_outgoing=True, link_id=0,
                                       allow_unsigned_callback=lambda mav, msg_id: msg_id in UNSIGNED_ALLOWED)
            return
        s = self.mav.signing  # what mavutil's setup_signing fills, for the in-process transport
        s.secret_key = bytes(key)
        s.sign_outgoing = True
        s.link_id = 0
        s.allow_unsigned_callback = lambda mav, msg_id: msg_id in UNSIGNED_ALLOWED
        s.timestamp = int((max(time.time(), 1420070400) - 1420070400) * 100_000)  # 10 µs since 2015

    # ------------------------------------------------------------------ bytes
    def _peer_closed(self) -> None:
        raise LinkLost(f"the link to the vehicle was closed ({self.url}: the other end went away)")

    def _flush_received(self) -> None:
        records = self._rx_logged[:]
        self._rx_logged.clear()
        self.tlog.write_frames(records)

    def write(self, buf: bytes) -> None:  # the loopback MAVLink object writes here
        self._transport.send(buf)
        if self.tlog is not None:
            if self._rx_logged:
                self._flush_received()
            self.tlog.write_frame(buf, hold=True)  # packed by pymavlink; the reply's record takes it along

    def _on_send(self, msg, *args) -> None:  # pymavlink's send callback (URL connections)
        if self.tlog is not None:
            if self._rx_logged:
                self._flush_received()
            # the next record takes it along: the next poll's, 4 ms later while streaming (one
            # write a tick instead of two), as the loopback's reply does in write()
            self.tlog.write_frame(msg.get_msgbuf(), hold=True)

    def send(self, msg) -> None:
        if self._master is not None and msg.get_msgId() in _SETPOINT_IDS:  # a real link's setpoints: the achieved rate
            self.quality.setpoint_sent(self.clock())
        if self._messages:
            self._transport.send_message(stamp(msg, self.mav))
            return
        self.mav.send(msg)

    def _receive_batch(self):
        """What has arrived, as a sequence of messages (empty if nothing)."""
        if self._master is not None:
            # One read (a datagram; what a stream has), parsed whole: mavutil's recv_msg would
            # take one message per call and run its post_message bookkeeping on each (a GCS's
            # per-system message cache, mode strings: ~11 us a message, as much as the decode),
            # which nothing here reads.
            m = self._master
            try:
                data = m.recv(_READ_BYTES)
            except LinkLost:
                raise
            except OSError as e:  # a serial device unplugged, a socket error (pyserial's errors are OSErrors)
                raise LinkLost(f"the link to the vehicle failed ({self.url}): {e}") from e
            if not data:
                return ()
            if m.first_byte:
                m.auto_mavlink_version(data)
            return self._parse(data)
        if self._messages:
            return self._transport.recv_messages()
        if self._packets:
            out = []
            for packet in self._transport.recv_packets():
                out.extend(self._parse(packet))
            return out
        data = self._transport.recv()
        return self._parse(data) if data else ()

    def _parse(self, data) -> list:
        """The messages in one read: a datagram, a loopback packet, what a stream had.

        A read that is exactly one whole unsigned MAVLink 2 frame, with nothing left in the parser
        from before, goes to pymavlink's ``decode`` directly. Every UDP datagram from PX4 is one;
        ``parse_buffer`` would only find the frame's end and then call the same ``decode``, which
        checks the frame (length, CRC with CRC_EXTRA). The parser's framing adds ~4 us a message
        to the decode (hot loop, this machine: ODOMETRY 19.9 against 15.6 us, an unread ATTITUDE
        6.4 against 3.2 us), at ~680 messages a second. The counters ``parse_char`` keeps are kept
        here too.

        Anything else goes through ``parse_buffer``, which resynchronises and reports BAD_DATA as
        usual: a partial frame, several frames, garbage, MAVLink 1, a signed frame or flags it
        does not know, a link with a key (a signature's check has side effects, so it runs once,
        in the parser), a parser with a callback, a frame ``decode`` refuses. Without a key,
        ``decode`` of an unsigned frame changes nothing, so the parser may decode it again."""
        mav = self.mav
        n = len(data)
        if (n >= 12 and data[0] == _MAGIC_V2 and data[2] == 0 and n == data[1] + 12 and mav.buf_index == len(mav.buf)
                and mav.signing.secret_key is None and mav.callback is None):
            try:
                msg = mav.decode(bytearray(data))
            except Exception:  # pymavlink's MAVError, or worse: the parser says what is wrong with it
                pass
            else:
                mav.total_bytes_received += n
                mav.total_packets_received += 1
                mav.have_prefix_error = False
                return [msg]
        return mav.parse_buffer(data) or []

    def poll(self, timeout_s: float = 0.0) -> list:
        """Receive every message available (waiting up to ``timeout_s`` for the first)."""
        out = []
        clock, tlog, telemetry = self.clock, self.tlog, self.telemetry
        now = start = clock()
        deadline = now + timeout_s
        self.heartbeat_if_due(now)
        # link quality is a real link's (a URL): the in-process loopback loses nothing, and
        # its lockstep runs are as fast as the work done per message
        quality = self.quality if self._master is not None else None
        if quality is not None:
            self._timesync_if_due(now)
        # what arrives is logged in one write when the poll ends, or before anything is sent
        # meanwhile (the log stays in order): TlogWriter.write_frames
        logged = self._rx_logged if tlog is not None else None
        try:
            return self._poll_loop(out, start, deadline, telemetry, quality, logged)
        finally:
            if logged:
                self._flush_received()

    def _poll_loop(self, out, start, deadline, telemetry, quality, logged) -> list:
        clock = self.clock
        while True:
            batch = self._receive_batch()
            if not batch:
                if out:
                    return out
                now = clock()
                if self.heartbeat_timeout_s is not None and telemetry.heartbeats:
                    silent = now - telemetry.last_heartbeat_wall_s
                    # No heartbeat for the timeout and nothing else for a second: dead. A lossy link
                    # that still carries telemetry loses 3 heartbeats in a row now and then (30 %
                    # loss: 2.7 % of 3 s windows); it is lost only at twice the timeout, since
                    # without heartbeats the vehicle's mode cannot be watched.
                    if silent > self.heartbeat_timeout_s and (now - self._last_rx > 1.0
                                                              or silent > 2 * self.heartbeat_timeout_s):
                        raise LinkLost(f"no HEARTBEAT from the vehicle for {silent:.1f} s on {self.url}: "
                                       "the link is lost")
                if now >= deadline:
                    return out
                self.heartbeat_if_due(now)  # while waiting: the vehicle's link timeout counts on it
                if self._master is not None:
                    self._master.select(min(0.01, max(0.0, deadline - now)))
                continue
            now = clock()  # arrived together: one receive time
            self._last_rx = now
            wall = self.tlog.clock() if logged is not None else 0.0
            for msg in batch:
                if msg.get_type() == "BAD_DATA":
                    continue
                if logged is not None:
                    logged.append((wall, msg.get_msgbuf()))  # the frame pymavlink decoded it from
                telemetry.update(msg, now)
                if quality is not None:
                    quality.observe(msg, now)
                out.append(msg)
            if quality is not None and quality.vehicle is None and telemetry.system_id is not None:
                quality.vehicle = (telemetry.system_id, 1)
            if out and self._transport is not None:
                return out  # an in-process transport hands over all it has at once: no second look
            if now - start > POLL_BUDGET_S and now >= deadline:
                return out  # a flood of telemetry must not hold the setpoint stream: the rest next call

    def heartbeat_if_due(self, now: Optional[float] = None) -> None:
        if now is None:
            now = self.clock()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            if self._master is None or self._can_send():
                self.send(self.mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE))

    def _timesync_if_due(self, now: float) -> None:
        """About once a second, a TIMESYNC request: its answer gives the round-trip time."""
        if self.quality.timesync_due(now) and self.telemetry.heartbeats > 0:
            self.send(self.mav.timesync_encode(0, self.quality.timesync_request(now)))

    def _can_send(self) -> bool:
        """Whether a packet sent now has somewhere to go. A udpin connection knows no peer before
        the vehicle spoke: pymavlink's server mode collects its peers in ``clients`` (it never
        sets ``last_address``, which only its broadcast mode fills); a udpout or TCP/serial link
        always has its peer."""
        m = self._master
        if getattr(m, "udp_server", False):
            return bool(m.clients)
        if getattr(m, "broadcast", False):
            return m.last_address is not None
        return True

    def close(self) -> None:
        if self._master is not None:
            self._master.close()

    # ------------------------------------------------------------------ waiting
    def wait_for(self, predicate, timeout_s: float, what: str):
        """Poll until ``predicate()`` is true; LinkError naming ``what`` otherwise."""
        deadline = self.clock() + timeout_s
        while not predicate():
            if self.clock() > deadline:
                raise LinkError(f"timed out after {timeout_s:g} s waiting for {what}{self._last_words()}")
            self.poll(0.02)

    def wait_vehicle(self, timeout_s: float = 15.0) -> VehicleTelemetry:
        self.wait_for(lambda: self.telemetry.heartbeats > 0, timeout_s, f"a vehicle HEARTBEAT on {self.url}")
        return self.telemetry

    def _last_words(self, since: int = 0) -> str:
        texts = [t for _, t in self.telemetry.statustexts[max(since, len(self.telemetry.statustexts) - 3):]]
        said = f" (vehicle said: {' | '.join(texts)})" if texts else ""
        hint = self.silence_hint()
        return f"{said}: {hint}" if hint else said

    def silence_hint(self) -> str:
        """Why the vehicle may be ignoring us, if signing explains it ("" otherwise)."""
        frames, signed = self.quality.vehicle_signed()
        s = self.mav.signing
        return silence_hint(self.signing, frames, signed, s.reject_count, s.badsig_count)

    last_words = _last_words

    # ------------------------------------------------------------------ commands
    def command(self, command: int, *params: float, timeout_s: float = 0.5, retries: int = 3,
                accept_in_progress: bool = False) -> int:
        """COMMAND_LONG with retries; returns the MAV_RESULT. Raises LinkError on no answer.
        Parameters not given are 0 (see the module docstring: never NaN unless asked for)."""
        t = self.telemetry
        for attempt in range(retries + 1):
            t.acks.pop(command, None)
            self.send_command(command, *params, confirmation=attempt)
            try:
                self.wait_for(lambda: command in t.acks, timeout_s, f"COMMAND_ACK of command {command}")
            except LinkError:
                continue
            result = t.acks[command][0]
            if result == mavlink.MAV_RESULT_IN_PROGRESS and not accept_in_progress:  # wait for the final ACK
                t.acks.pop(command, None)
                self.wait_for(lambda: command in t.acks, 3.0, f"the final COMMAND_ACK of command {command}")
                result = t.acks[command][0]
            return result
        raise LinkError(f"no COMMAND_ACK for command {command} after {retries + 1} tries{self._last_words()}")

    def send_command(self, command: int, *params: float, confirmation: int = 0) -> None:
        """One COMMAND_LONG, not waited for (the answer lands in ``telemetry.acks``)."""
        if len(params) > 7:
            raise ValueError("COMMAND_LONG has 7 parameters")
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        t = self.telemetry
        target = t.system_id if t.system_id is not None else 1
        self.send(self.mav.command_long_encode(target, 1, command, confirmation, *p))

    def param_get(self, name: str, timeout_s: float = 1.0, retries: int = 5) -> float:
        """PARAM_REQUEST_READ by name; LinkError if the autopilot does not answer."""
        t = self.telemetry
        for _ in range(retries + 1):
            t.params.pop(name, None)
            self.send(self.mav.param_request_read_encode(t.system_id or 1, 1, name.encode(), -1))
            try:
                self.wait_for(lambda: name in t.params, timeout_s, f"parameter {name}")
            except LinkError:
                continue
            return t.param(name)
        raise LinkError(f"the autopilot did not send parameter {name}{self._last_words()}")

    def param_set(self, name: str, value: float, timeout_s: float = 1.0) -> float:
        """PARAM_SET in the autopilot's encoding of its current type; returns the value it reports."""
        t = self.telemetry
        if name not in t.params:
            self.param_get(name)
        _, ptype = t.params[name]
        wire = float(value)
        if t.autopilot == mavlink.MAV_AUTOPILOT_PX4 and ptype == mavlink.MAV_PARAM_TYPE_INT32:
            wire = int32_to_wire(value)
        t.params.pop(name, None)
        self.send(self.mav.param_set_encode(t.system_id or 1, 1, name.encode(), wire, ptype))
        self.wait_for(lambda: name in t.params, timeout_s, f"the new value of {name}")
        return t.param(name)

    def require(self, command: int, *params: float, what: str) -> None:
        result = self.command(command, *params)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise LinkError(f"{what} refused: {RESULT_NAMES.get(result, result)}{self._last_words()}")
