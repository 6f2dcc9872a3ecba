"""Telemetry logs (``.tlog``) written and read exactly as MAVProxy / pymavlink do.

Format (pymavlink ``mavutil.mavfile.recv_msg`` writes it, ``mavutil.mavlogfile`` reads it; see
``../shared/protocol/PX4_OFFBOARD.md`` section 4.1): no file header, just records back to back, each

* 8 bytes: big-endian uint64 microseconds since the Unix epoch (``struct.pack('>Q', usec)``).
  pymavlink writes ``int(time.time() * 1e6) & ~3`` and its reader hands the low two bits back as
  ``msg._link`` (``tusec & 0x3``); MAVProxy stores the link number there. The reader does *not* strip
  those bits from the time: ``msg._timestamp == tusec * 1.0e-6``. :func:`read_tlog` reports the same.
* the raw MAVLink frame: v1 (``0xFE``, 6-byte header + payload + 2-byte CRC) or v2 (``0xFD``,
  10-byte header + payload + CRC + 13-byte signature when ``incompat_flags & 1``), byte for byte as it
  went over the wire (MAVLink 2 trailing-zero payload truncation and signatures included).

pymavlink's UDP connections (``mavudp``) never write a log (their ``recv_msg`` skips the logging the
serial/TCP base class does), so the project writes tlogs itself, for both directions, with
:class:`TlogWriter`. Such a file opens in ``mavlogdump.py``, MAVProxy's log tools, MAVExplorer and
``mavutil.mavlink_connection(path)``.
"""

from __future__ import annotations

import logging
import math
import mmap
import os
import shutil
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Optional

__all__ = [
    "TlogWriter",
    "TlogError",
    "SpaceCheck",
    "estimate_tlog_bytes",
    "free_space_ok",
    "TlogRecord",
    "iter_tlog_records",
    "read_tlog",
    "tlog_summary",
    "trim_truncated_tail",
    "OFFBOARD_SYSTEM_ID",
    "OFFBOARD_COMPONENT_ID",
]

log = logging.getLogger("mavquad.tlog")

#: MAVSDK's default own system id (``mavsdk_server --sysid`` default 245).
OFFBOARD_SYSTEM_ID = 245
#: MAV_COMP_ID_ONBOARD_COMPUTER (191) - an offboard controller's natural component id.
OFFBOARD_COMPONENT_ID = 191

_MAGIC_V1 = 0xFE
_MAGIC_V2 = 0xFD
_SIGNED_FLAG = 0x01  # MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = 13
_MAX_FRAME = 10 + 255 + 2 + _SIGNATURE_LEN  # 280 bytes
_TS = struct.Struct(">Q")
#: pymavlink's resync window: after bad data it accepts a timestamp within 3 days of the last good one.
_RESYNC_WINDOW_US = 3 * 24 * 60 * 60 * 1_000_000
_FLOAT32_MAX = 3.4028234663852886e38
_NAME_LEN = 10  # char[10] in NAMED_VALUE_FLOAT / DEBUG_FLOAT_ARRAY
_DEBUG_ARRAY_LEN = 58


def _frame_length(buf, start: int = 0) -> int | None:
    """Length of the MAVLink frame starting at ``buf[start]`` from its header, or None if the magic
    byte is wrong or the header is not all there."""
    n = len(buf) - start
    if n < 2:
        return None
    magic = buf[start]
    if magic == _MAGIC_V1:
        return 6 + buf[start + 1] + 2
    if magic == _MAGIC_V2:
        if n < 3:
            return None
        sig = _SIGNATURE_LEN if buf[start + 2] & _SIGNED_FLAG else 0
        return 10 + buf[start + 1] + 2 + sig
    return None


def _check_packet(packet) -> bytes:
    """Cheap structural check of one whole MAVLink frame (magic byte and header-declared length;
    the CRC is not recomputed). Returns it as ``bytes``; raises ValueError otherwise."""
    if isinstance(packet, str) or not isinstance(packet, (bytes, bytearray, memoryview)):
        raise ValueError(f"packet must be bytes, not {type(packet).__name__}")
    packet = bytes(packet)
    if not packet:
        raise ValueError("empty packet")
    if packet[0] not in (_MAGIC_V1, _MAGIC_V2):
        raise ValueError(f"not a MAVLink frame: magic byte 0x{packet[0]:02X} (want 0xFE or 0xFD)")
    min_len = 8 if packet[0] == _MAGIC_V1 else 12
    if len(packet) < min_len:
        raise ValueError(f"truncated MAVLink frame: {len(packet)} bytes, a header+CRC needs {min_len}")
    want = _frame_length(packet)
    if len(packet) != want:
        raise ValueError(f"MAVLink frame length {len(packet)} != {want} declared by its header "
                         "(one whole frame per record, signature included)")
    return packet


def _usec_field(t_unix_s: float, link_id: int) -> int:
    if not 0 <= link_id <= 3:
        raise ValueError(f"link_id must be 0..3 (the two low timestamp bits), got {link_id}")
    t = float(t_unix_s)
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"timestamp must be a finite non-negative Unix time, got {t_unix_s!r}")
    usec = int(round(t * 1e6))
    if usec >= 1 << 64:
        raise ValueError(f"timestamp {t_unix_s!r} does not fit a uint64 of microseconds")
    return (usec & ~3) | link_id


def _name_bytes(name: str) -> bytes:
    if not isinstance(name, str):
        raise ValueError(f"name must be str, got {type(name).__name__}")
    try:
        raw = name.encode("ascii")
    except UnicodeEncodeError:
        raise ValueError(f"name {name!r} must be ASCII (MAVLink char[10])") from None
    if len(raw) > _NAME_LEN:
        raise ValueError(f"name {name!r} is {len(raw)} chars; MAVLink allows at most {_NAME_LEN}")
    if b"\x00" in raw:
        raise ValueError(f"name {name!r} contains NUL")
    return raw


def _uint(value, bits: int, what: str) -> int:
    try:
        v = int(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{what} must be an integer, got {value!r}") from None
    if v != value or not 0 <= v < (1 << bits):
        raise ValueError(f"{what} must be an integer in 0..{(1 << bits) - 1}, got {value!r}")
    return v


def _float32(value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    try:
        struct.pack("<f", v)
    except (OverflowError, struct.error):
        raise ValueError(f"{what} {value!r} does not fit a float32") from None
    return v


@dataclass(frozen=True)
class TlogError:
    """Why a :class:`TlogWriter` stopped logging: the OS's error (``errno``, its text) and how much
    of the log is on disk, whole records only (``records``, ``bytes``)."""

    errno: Optional[int]
    strerror: str
    records: int
    bytes: int
    path: str

    def __str__(self) -> str:
        code = f"[Errno {self.errno}] " if self.errno is not None else ""
        return (f"tlog write failed after {self.records} records ({self.bytes} bytes): {code}{self.strerror} "
                f"({self.path})")


class TlogWriter:
    """Writes a ``.tlog`` record by record.

    The file is created (parent directories too) and truncated: a tlog is one session; use a new path
    per run rather than appending to an old one, whose last record may be cut short.

    Every record is built in memory and handed to the OS with one unbuffered ``write`` (no Python-side
    buffer), so a process that is killed keeps every record already written and loses at most the one
    being written; readers skip such a truncated tail. The exceptions: :meth:`write_frame` with
    ``hold=True``: that record may wait for the next so both go in one ``write`` (the bridge's
    setpoint and the vehicle's reply), and a kill then loses at most that last record; and
    :meth:`write_frames` (one poll's received frames) and :meth:`log_named_values` (one instant's
    values), each in one ``write``. ``fsync=True`` additionally survives a machine
    crash, at a cost per record. Thread-safe: both directions of a link may log into one writer.

    ``clock`` gives the Unix time for records written without an explicit ``t_unix_s``.
    ``source_system`` / ``source_component`` identify the frames this writer packs itself
    (:meth:`log_named_value`, :meth:`log_debug_array`): by default MAVSDK's system id 245 and
    MAV_COMP_ID_ONBOARD_COMPUTER 191, i.e. "the offboard controller".

    A log must never endanger the flight it records: a write that fails (``ENOSPC`` on a full
    disk, ``EIO``, the file closed under the writer) stops logging instead of raising into the
    bridge's control path. :attr:`error` then says why (a :class:`TlogError`, with the number of
    whole records on disk), one ``logging.error`` line says so, the file is cut back to its last
    whole record, and every later record is dropped and counted in :attr:`dropped`. Records
    written after :meth:`close` are dropped and counted the same way (a hand-back that outlives
    the log must still be sent). Only invalid *input* (a malformed packet, a name too long)
    raises ValueError, and writes nothing.
    """

    def __init__(self, path, *, clock=time.time, source_system: int = OFFBOARD_SYSTEM_ID,
                 source_component: int = OFFBOARD_COMPONENT_ID, fsync: bool = False) -> None:
        from pymavlink.dialects.v20 import common as mavlink  # MAVLink 2, as PX4 and MAVSDK speak

        self.path = Path(path)
        self.clock = clock
        self.records = 0
        #: Why logging stopped (a :class:`TlogError`), or None while the log is whole.
        self.error: Optional[TlogError] = None
        #: Records not logged: after a write error, or after close().
        self.dropped = 0
        self.fsync = bool(fsync)
        self._on_disk = [0, 0]  # whole records and bytes the OS has taken
        self._closed_by_us = False
        self._lock = threading.Lock()
        self._mavlink = mavlink
        self._mav = mavlink.MAVLink(None, srcSystem=_uint(source_system, 8, "source_system"),
                                    srcComponent=_uint(source_component, 8, "source_component"))
        self._names: dict = {}  # name -> its NAMED_VALUE_FLOAT message (name checked), see log_named_value
        self._held: bytes | None = None  # at most one record waiting for the next (write_frame hold)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb", buffering=0)  # raw FileIO: each write() is an os.write()

    @property
    def source_system(self) -> int:
        return self._mav.srcSystem

    @property
    def source_component(self) -> int:
        return self._mav.srcComponent

    @property
    def closed(self) -> bool:
        return self._f.closed

    # -- writing -------------------------------------------------------------------------------

    def write_bytes(self, packet: bytes, t_unix_s: float | None = None, link_id: int = 0) -> None:
        """Append one record: the timestamp (``t_unix_s``, default ``clock()``, rounded to the µs,
        low two bits replaced by ``link_id`` as pymavlink/MAVProxy do) and ``packet``, which must be
        exactly one whole MAVLink v1/v2 frame; anything else raises ValueError and writes nothing,
        because a reader cannot resynchronise reliably past a record with a lying length."""
        packet = _check_packet(packet)
        usec = _usec_field(self.clock() if t_unix_s is None else t_unix_s, link_id)
        with self._lock:
            self._write_locked(usec, packet)

    def write_frame(self, frame, hold: bool = False) -> None:
        """Append one record for a frame pymavlink itself packed or decoded (``mav.send``'s
        buffer, a decoded message's ``get_msgbuf()``), timestamped ``clock()``: the frame is whole
        by construction, so the structural check of :meth:`write_bytes` is skipped. The bridge logs
        every packet of a step this way; anything from elsewhere goes through ``write_bytes``.

        ``hold=True`` (what the bridge sends: the loopback's reply follows at once, a network
        link's next poll within a control period while it streams) lets this record wait in
        memory for the next one, so that both reach the OS in one ``write``; at most one record
        ever waits, so a killed process loses at most its last record, and ``close`` writes it."""
        usec = int(round(self.clock() * 1e6))
        if not 0 <= usec < 1 << 64:
            raise ValueError(f"clock() gave {usec * 1e-6!r}, not a Unix time that fits a uint64 of µs")
        record = _TS.pack(usec & ~3) + frame
        with self._lock:
            self._emit_locked(record, hold)

    def write_frames(self, stamped) -> None:
        """Several frames pymavlink decoded, each with its receive time (``(t_unix_s, frame)``
        pairs), in one ``write``: what one ``Connection.poll`` received (a few ms of telemetry;
        one write a message was a third of the bridge's system calls). A kill loses at most these."""
        if not stamped:
            return
        pack = _TS.pack
        records = []
        for t_unix_s, frame in stamped:
            usec = int(round(t_unix_s * 1e6))
            if not 0 <= usec < 1 << 64:
                raise ValueError(f"{t_unix_s!r} is not a Unix time that fits a uint64 of µs")
            records.append(pack(usec & ~3) + frame)
        with self._lock:
            if self.error is not None or self._f.closed:
                self._drop_locked(len(records))
                return
            self.records += len(records)
            if self._held is not None:
                records.insert(0, self._held)
                self._held = None
            self._write_out(b"".join(records), tuple(map(len, records)))

    def _write_locked(self, usec: int, packet: bytes) -> None:
        self._emit_locked(_TS.pack(usec) + packet)

    def _emit_locked(self, record: bytes, hold: bool = False) -> None:
        if self.error is not None or self._f.closed:
            self._drop_locked(1)
            return
        self.records += 1
        held = self._held
        if held is None:
            if hold:
                self._held = record
                return
            self._write_out(record, (len(record),))
        else:
            self._held = None
            self._write_out(held + record, (len(held), len(record)))

    def _drop_locked(self, n: int) -> None:
        """A record that will not be logged: after an error, or written after close()."""
        if self.error is None and self._f.closed and not self._closed_by_us:
            self._fail(None, "the file was closed under the writer", 0)
        if self.dropped == 0 and self.error is None:
            log.warning("tlog %s is closed: records from now on are not logged", self.path)
        self.dropped += n

    def _write_out(self, data: bytes, lengths: tuple) -> None:
        """Hand ``data`` (records of ``lengths`` bytes, back to back) to the OS in one write."""
        f = self._f
        done = 0
        try:
            done = f.write(data) or 0  # whole records, one write(); a regular file takes them whole
            while done < len(data):  # loop anyway (signals, odd filesystems, a disk filling up)
                done += f.write(memoryview(data)[done:]) or 0
            if self.fsync:
                os.fsync(f.fileno())
        except (OSError, ValueError) as e:  # ENOSPC, EIO, ...; ValueError: the file closed under us
            if self.fsync:
                done = 0  # not synced: nothing of this write is known to be on disk
            whole, size = 0, 0
            for n in lengths:  # records of this write the OS took whole
                if size + n > done:
                    break
                whole, size = whole + 1, size + n
            self._on_disk[0] += whole
            self._on_disk[1] += size
            self._fail(getattr(e, "errno", None), getattr(e, "strerror", None) or str(e), len(lengths) - whole)
            return
        self._on_disk[0] += len(lengths)
        self._on_disk[1] += len(data)

    def _fail(self, errno, strerror: str, n_records: int) -> None:
        """Stop logging: keep the file readable to its last whole record, say so once."""
        records, size = self._on_disk
        f = self._f
        if not f.closed:
            try:  # a write cut short leaves part of a record: cut it off (this frees space, too)
                os.ftruncate(f.fileno(), size)
            except OSError:
                pass  # readers skip a truncated tail anyway
        self.error = TlogError(errno, strerror, records, size, str(self.path))
        self.records = records
        self.dropped += n_records
        log.error("%s; logging stopped, the flight goes on", self.error)

    def write_message(self, msg, t_unix_s: float | None = None, link_id: int = 0) -> None:
        """Log a pymavlink message as it was on the wire (``msg.get_msgbuf()``: the bytes it was
        decoded from, or packed into by ``mav.send``/``msg.pack``). A message that was never packed
        has no wire form and raises ValueError; pack it with the sender's MAVLink instance first."""
        buf = msg.get_msgbuf()
        if not buf:
            raise ValueError(f"{msg.get_type()} has no wire bytes yet (never packed/sent)")
        self.write_bytes(buf, t_unix_s, link_id)

    def _log_own(self, msg, t_unix_s: float | None) -> None:
        """Pack ``msg`` as this writer's component and log it. Packing and writing share the lock, so
        sequence numbers advance once per frame (as ``MAVLink.send`` does) and in file order even with
        several threads: pymavlink's loss counter sees no gaps."""
        usec = _usec_field(self.clock() if t_unix_s is None else t_unix_s, 0)
        with self._lock:
            self._pack_locked(msg, usec)

    def _pack_locked(self, msg, usec: int) -> None:
        if self.error is not None or self._f.closed:
            self._drop_locked(1)  # nothing will be written: not even worth packing
            return
        buf = msg.pack(self._mav)  # pymavlink's frame: whole by construction
        self._write_locked(usec, bytes(buf))
        self._mav.seq = (self._mav.seq + 1) % 256

    def log_named_value(self, name: str, value: float, time_boot_ms: int,
                        t_unix_s: float | None = None) -> None:
        """Log NAMED_VALUE_FLOAT(``name``, ``value``) from this writer's system/component, packed by
        pymavlink's MAVLink 2 encoder. For controller internals (sliding surfaces, adaptive
        coefficients, ...) that no MAVLink message carries. ``name`` is at most 10 ASCII characters
        (the MAVLink field is char[10]; longer raises ValueError). NaN and ±inf are allowed."""
        # the common case checked inline (logged at 10 Hz per value); anything else by the helpers
        if not (type(time_boot_ms) is int and 0 <= time_boot_ms <= 0xFFFFFFFF):
            time_boot_ms = _uint(time_boot_ms, 32, "time_boot_ms")
        if not (type(value) is float and -_FLOAT32_MAX <= value <= _FLOAT32_MAX):
            value = _float32(value, "value")
        try:
            msg = self._names[name]
        except (KeyError, TypeError):
            msg = self._mavlink.MAVLink_named_value_float_message(time_boot_ms, _name_bytes(name), value)
            self._names[name] = msg
        usec = _usec_field(self.clock() if t_unix_s is None else t_unix_s, 0)
        with self._lock:  # one message object per name, refilled and packed under the lock
            msg.time_boot_ms, msg.value = time_boot_ms, value
            self._pack_locked(msg, usec)

    def log_named_values(self, values, time_boot_ms: int, t_unix_s: float | None = None) -> None:
        """:meth:`log_named_value` for several ``(name, value)`` pairs of one instant, in one
        ``write``: a controller's internals (22 values at 10 Hz for HOSMC) cost one system call
        instead of one each. Every pair is checked before anything is written; a killed process
        loses at most these (and a record waiting for them, see :meth:`write_frame`)."""
        if not (type(time_boot_ms) is int and 0 <= time_boot_ms <= 0xFFFFFFFF):
            time_boot_ms = _uint(time_boot_ms, 32, "time_boot_ms")
        checked = []
        names = self._names
        for name, value in values:
            if not (type(value) is float and -_FLOAT32_MAX <= value <= _FLOAT32_MAX):
                value = _float32(value, "value")
            try:
                msg = names[name]
            except (KeyError, TypeError):
                msg = self._mavlink.MAVLink_named_value_float_message(time_boot_ms, _name_bytes(name), value)
                names[name] = msg
            checked.append((msg, value))
        if not checked:
            return
        stamp = _TS.pack(_usec_field(self.clock() if t_unix_s is None else t_unix_s, 0))
        with self._lock:  # packed in order under the lock: one sequence number a frame, as _log_own
            if self.error is not None or self._f.closed:
                self._drop_locked(len(checked))
                return
            mav = self._mav
            records = []
            if self._held is not None:
                records.append(self._held)
                self._held = None
            for msg, value in checked:
                msg.time_boot_ms, msg.value = time_boot_ms, value
                records.append(stamp + msg.pack(mav))
                mav.seq = (mav.seq + 1) % 256
            self.records += len(checked)
            self._write_out(b"".join(records), tuple(map(len, records)))

    def log_debug_array(self, name: str, values: Iterable[float], time_boot_ms: int,
                        array_id: int = 0, t_unix_s: float | None = None) -> None:
        """Log DEBUG_FLOAT_ARRAY(``name``, ``array_id``, ``values``): up to 58 floats (more raises
        ValueError), zero-padded to 58 (MAVLink 2 then drops the trailing zeros on the wire, so the
        reader sees 58 values and must know how many are meaningful). The message's ``time_usec``
        field is ``time_boot_ms * 1000``."""
        data = [_float32(v, "value") for v in values]
        if len(data) > _DEBUG_ARRAY_LEN:
            raise ValueError(f"DEBUG_FLOAT_ARRAY holds at most {_DEBUG_ARRAY_LEN} floats, got {len(data)}")
        data += [0.0] * (_DEBUG_ARRAY_LEN - len(data))
        msg = self._mavlink.MAVLink_debug_float_array_message(
            _uint(time_boot_ms, 32, "time_boot_ms") * 1000, _name_bytes(name),
            _uint(array_id, 16, "array_id"), data)
        self._log_own(msg, t_unix_s)

    # -- lifetime ------------------------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            self._closed_by_us = True
            if not self._f.closed:
                if self._held is not None:
                    held, self._held = self._held, None
                    if self.error is None:
                        self._write_out(held, (len(held),))
                    else:
                        self.dropped += 1
                try:
                    self._f.close()
                except OSError as e:  # raw FileIO has nothing buffered; a network filesystem may still fail
                    if self.error is None:
                        self._fail(e.errno, e.strerror or str(e), 0)

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._f.closed else "open"
        failed = f", failed: {self.error}" if self.error is not None else ""
        return f"TlogWriter({str(self.path)!r}, records={self.records}, {state}{failed})"


# ===========================================================================================
# Free space before a flight
# ===========================================================================================

#: What the vehicle's side of a tlog costs per second. Measured: the built-in SITL's PX4
#: onboard stream set logs 22.6 kB/s (``mavquad fly --connect``, 29.8 s, 674 kB from system 32);
#: a real PX4 with more streams sends more, so the estimate takes twice that.
TELEMETRY_BYTES_PER_S = 45_000
#: One logged SET_ATTITUDE_TARGET: 8-byte timestamp + the MAVLink 2 frame (measured 61.7 B on
#: average with the bridge's heartbeats and reference values).
SETPOINT_RECORD_BYTES = 64
#: Before and after offboard control: waiting for arming (``--ready-timeout``'s default 120 s),
#: take-off, Hold and landing, all logged at the telemetry rate.
FLIGHT_OVERHEAD_S = 180.0
#: The estimate is a bound, not a forecast: what is left on the disk must cover it this many times.
SPACE_MARGIN = 1.5


def estimate_tlog_bytes(flight_s: float, setpoint_rate_hz: float, *,
                        telemetry_bytes_per_s: float = TELEMETRY_BYTES_PER_S,
                        overhead_s: float = FLIGHT_OVERHEAD_S) -> int:
    """Upper estimate of a flight's tlog size [bytes]: the vehicle's telemetry for the whole
    session (``flight_s`` of offboard control plus ``overhead_s`` around it) and one setpoint per
    control step, times :data:`SPACE_MARGIN`."""
    for name, v in (("flight_s", flight_s), ("setpoint_rate_hz", setpoint_rate_hz),
                    ("telemetry_bytes_per_s", telemetry_bytes_per_s), ("overhead_s", overhead_s)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
    per_s = telemetry_bytes_per_s + setpoint_rate_hz * SETPOINT_RECORD_BYTES
    return int(math.ceil(SPACE_MARGIN * (per_s * (flight_s + overhead_s))))


@dataclass(frozen=True)
class SpaceCheck:
    """Result of :func:`free_space_ok`; ``message`` says it in a user's words either way."""

    ok: bool
    free_bytes: int
    need_bytes: int
    directory: str
    message: str

    def __bool__(self) -> bool:
        return self.ok


def _mb(n: int) -> str:
    if n >= 10**9:
        return f"{n / 1e9:.1f} GB"
    return f"{n / 1e6:.1f} MB" if n >= 100_000 else f"{n / 1e3:.1f} kB"


def free_space_ok(path, need_bytes: int) -> SpaceCheck:
    """Whether the filesystem that will hold ``path`` (a tlog file or its directory; the nearest
    existing parent is asked if it does not exist yet) has ``need_bytes`` free for an unprivileged
    writer. Call it before arming, with :func:`estimate_tlog_bytes`: a tlog that fills the disk
    stops logging (see :class:`TlogWriter`) but a flight without its log is a flight nobody can
    review. A directory that cannot be asked (permission, no such device) is reported not ok."""
    p = Path(path).absolute()
    d = p
    while not d.exists() and d != d.parent:
        d = d.parent
    if not d.is_dir():
        d = d.parent
    try:
        free = shutil.disk_usage(d).free  # statvfs f_bavail: what a non-root writer may use
    except OSError as e:
        return SpaceCheck(False, 0, int(need_bytes), str(d),
                          f"cannot tell the free space for the tlog in {d}: {e.strerror or e}")
    need = int(need_bytes)
    if free >= need:
        return SpaceCheck(True, free, need, str(d), f"{_mb(free)} free in {d}; the tlog needs about {_mb(need)}")
    return SpaceCheck(False, free, need, str(d),
                      f"not enough free space for the tlog: {_mb(free)} free in {d}, the flight needs about "
                      f"{_mb(need)}; free some space or give --out on another disk")


# ===========================================================================================
# Reading
# ===========================================================================================

class TlogRecord:
    """One complete, CRC-checked record: ``usec`` is the raw 64-bit field (link id in its low two
    bits), ``packet`` the frame bytes, ``msg`` the decoded pymavlink message, ``offset`` the record's
    position in the file."""

    __slots__ = ("offset", "usec", "packet", "msg")

    def __init__(self, offset: int, usec: int, packet: bytes, msg) -> None:
        self.offset, self.usec, self.packet, self.msg = offset, usec, packet, msg

    @property
    def t_unix_s(self) -> float:
        """As pymavlink reports it (``msg._timestamp``): ``usec * 1e-6``, link bits included."""
        return self.usec * 1.0e-6

    @property
    def link_id(self) -> int:
        return self.usec & 0x3

    def __repr__(self) -> str:
        return (f"TlogRecord(offset={self.offset}, usec={self.usec}, "
                f"type={self.msg.get_type()}, len={len(self.packet)})")


class _WalkStats:
    __slots__ = ("records", "bad_records", "bad_bytes", "truncated_bytes")

    def __init__(self) -> None:
        self.records = self.bad_records = self.bad_bytes = self.truncated_bytes = 0


def _load_dialect(dialect: str):
    import importlib

    return importlib.import_module(f"pymavlink.dialects.v20.{dialect}")


def _walk(data, mav, stats: _WalkStats) -> Iterator[TlogRecord]:
    """Walk records in ``data``. A record is accepted when its frame decodes (length and CRC; for a
    message id unknown to the dialect, which has no CRC-extra, only the length). After bad bytes it
    resynchronises as pymavlink does - the next offset whose timestamp lies within 3 days of the last
    good one - and additionally requires a known, CRC-checked message there. An incomplete record at
    the end (writer killed mid-write) ends the walk and is counted in ``truncated_bytes``."""
    import sys

    MAVError = sys.modules[type(mav).__module__].MAVError  # each dialect module has its own class
    size = len(data)
    ofs = 0
    last_usec: int | None = None

    def try_record(p: int, resync: bool):
        """(record, end) for a good record at p; (None, 'short') if it runs past EOF; (None, None)."""
        if p + 9 > size:
            return None, "short"
        flen = _frame_length(data, p + 8)
        if flen is None:
            if data[p + 8] in (_MAGIC_V1, _MAGIC_V2):
                return None, "short"  # header itself cut off
            return None, None
        end = p + 8 + flen
        if end > size:
            return None, "short"
        (usec,) = _TS.unpack_from(data, p)
        if resync and last_usec is not None and abs(usec - last_usec) > _RESYNC_WINDOW_US:
            return None, None
        frame = bytes(data[p + 8:end])
        try:
            msg = mav.decode(bytearray(frame))
        except (MAVError, struct.error, ValueError, TypeError, IndexError):
            return None, None
        if resync and msg.get_msgId() < 0:  # MAVLink_unknown: nothing validated it
            return None, None
        return TlogRecord(p, usec, frame, msg), end

    while ofs < size:
        rec, end = try_record(ofs, resync=False)
        if rec is None:
            if end == "short" and size - ofs <= 8 + _MAX_FRAME and not _later_record(try_record, ofs, size):
                stats.truncated_bytes = size - ofs
                return
            # bad bytes: scan forward for the next plausible record
            p = ofs + 1
            while p < size:
                rec, end = try_record(p, resync=True)
                if rec is not None:
                    break
                p += 1
            stats.bad_records += 1
            stats.bad_bytes += p - ofs
            if rec is None:
                return
        stats.records += 1
        last_usec = rec.usec
        ofs = end
        yield rec


def _later_record(try_record, ofs: int, size: int) -> bool:
    """Whether a good record starts after ``ofs`` (so the short record at ofs is corruption, not the
    truncated tail of a killed writer)."""
    for p in range(ofs + 1, size - 8):
        rec, _ = try_record(p, True)
        if rec is not None:
            return True
    return False


class _FileData:
    """Read-only bytes of a file, memory-mapped (tlogs can be large); empty files give b''."""

    def __init__(self, path) -> None:
        self._f = open(path, "rb")
        size = os.fstat(self._f.fileno()).st_size
        self._map = mmap.mmap(self._f.fileno(), size, access=mmap.ACCESS_READ) if size else None

    @property
    def data(self):
        return self._map if self._map is not None else b""

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
        self._f.close()


def iter_tlog_records(path, *, dialect: str = "all") -> Iterator[TlogRecord]:
    """Every complete, valid record of the tlog at ``path`` as :class:`TlogRecord`, in file order.
    Frames are decoded by pymavlink's own MAVLink 2 decoder for ``dialect`` (default ``all``, the
    superset pymavlink's ``mavutil`` loads; it also decodes MAVLink 1 frames). Unsigned and signed
    frames are accepted alike (signatures are kept, not verified: a log has no key)."""
    mav = _load_dialect(dialect).MAVLink(None)
    fd = _FileData(path)
    try:
        yield from _walk(fd.data, mav, _WalkStats())
    finally:
        fd.close()


def read_tlog(path, *, types=None, dialect: str = "all") -> Iterator[tuple[float, object]]:
    """``(t_unix_s, msg)`` for every complete record of the tlog at ``path``.

    ``t_unix_s`` is what pymavlink reports as ``msg._timestamp`` for the same record
    (``tusec * 1e-6``, link-id bits included); each message also gets ``_timestamp`` and ``_link``
    like pymavlink's reader sets. ``types``: a message type name or iterable of names to keep
    (e.g. ``{"ATTITUDE", "NAMED_VALUE_FLOAT"}``). Corrupt bytes are skipped (pymavlink-style resync)
    and a truncated last record (writer killed mid-write) is ignored, never raised.
    """
    if isinstance(types, str):
        types = {types}
    elif types is not None:
        types = set(types)
    for rec in iter_tlog_records(path, dialect=dialect):
        msg = rec.msg
        if types is not None and msg.get_type() not in types:
            continue
        t = rec.t_unix_s
        msg._timestamp = t
        msg._link = rec.link_id
        yield t, msg


def tlog_summary(path, *, dialect: str = "all") -> dict:
    """Summary of a tlog: ``records`` (complete valid records), ``counts`` per message type,
    ``sources`` per ``"sys/comp"``, ``links`` per link id, ``first_t`` / ``last_t`` (Unix s of the
    first and last record in file order, None if empty), ``duration_s``, ``bad_records`` (runs of
    corrupt bytes skipped) with ``bad_bytes``, ``truncated_bytes`` (incomplete record at the end),
    ``signed`` (frames carrying a MAVLink 2 signature), ``mavlink1`` (v1 frames) and ``bytes``."""
    counts: dict[str, int] = {}
    sources: dict[str, int] = {}
    links: dict[int, int] = {}
    first = last = None
    signed = v1 = 0
    stats = _WalkStats()
    mav = _load_dialect(dialect).MAVLink(None)
    fd = _FileData(path)
    try:
        size = len(fd.data)
        for rec in _walk(fd.data, mav, stats):
            msg = rec.msg
            name = msg.get_type()
            counts[name] = counts.get(name, 0) + 1
            src = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
            sources[src] = sources.get(src, 0) + 1
            links[rec.link_id] = links.get(rec.link_id, 0) + 1
            if rec.packet[0] == _MAGIC_V1:
                v1 += 1
            elif rec.packet[2] & _SIGNED_FLAG:
                signed += 1
            if first is None:
                first = rec.t_unix_s
            last = rec.t_unix_s
    finally:
        fd.close()
    return {
        "path": str(path),
        "bytes": size,
        "records": stats.records,
        "counts": dict(sorted(counts.items())),
        "sources": sources,
        "links": links,
        "first_t": first,
        "last_t": last,
        "duration_s": (last - first) if first is not None else 0.0,
        "bad_records": stats.bad_records,
        "bad_bytes": stats.bad_bytes,
        "truncated_bytes": stats.truncated_bytes,
        "signed": signed,
        "mavlink1": v1,
    }


def trim_truncated_tail(path) -> int:
    """Cut an incomplete last record (a writer killed mid-write) off the tlog at ``path`` in place;
    returns the number of bytes removed (0 if the file ends on a record boundary). Corrupt bytes
    earlier in the file are left alone.

    Why: pymavlink's ``mavutil.mavlink_connection(path)`` (a ``mavmmaplog``, hence ``mavlogdump.py``
    and MAVExplorer too) raises ``AttributeError: 'NoneType' object has no attribute
    '_instance_field'`` while indexing a tlog whose truncated last record is the first of its message
    type; ``read_tlog`` and ``mavutil.mavlogfile(path)`` cope. Do not call it on a file still being
    written."""
    stats = _WalkStats()
    mav = _load_dialect("all").MAVLink(None)
    fd = _FileData(path)
    try:
        size = len(fd.data)
        for _ in _walk(fd.data, mav, stats):
            pass
    finally:
        fd.close()
    if stats.truncated_bytes:
        os.truncate(path, size - stats.truncated_bytes)
    return stats.truncated_bytes
