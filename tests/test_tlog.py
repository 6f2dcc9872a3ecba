"""mavquad.tlog: .tlog files byte-compatible with pymavlink / MAVProxy (read back by pymavlink itself)."""

from __future__ import annotations

import csv
import importlib.util
import io
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as M

from mavquad.tlog import (TlogWriter, iter_tlog_records, read_tlog, tlog_summary,
                          trim_truncated_tail)

REPO_ROOT = Path(__file__).resolve().parents[1]
T0 = 1_700_000_000.123456  # a Unix time with a full microsecond part


def _mavutil_v2():
    """pymavlink's mavutil speaking MAVLink 2 (same recipe as tests/conftest.py's mavutil_v2)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":
        mavutil.set_dialect("common")
    return mavutil


def _usec(t: float, link: int = 0) -> int:
    return (int(round(t * 1e6)) & ~3) | link


class _Sender:
    """A pymavlink MAVLink 2 encoder standing in for a vehicle (1/1 by default)."""

    def __init__(self, sysid=1, compid=1, signing_key: bytes | None = None, sign_link_id=0):
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = sign_link_id
            self.mav.signing.timestamp = 123_456_789

    def pack(self, msg, force_mavlink1=False):
        msg.pack(self.mav, force_mavlink1=force_mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return msg


def _flight_log(path: Path):
    """Write a small mixed log; return [(usec, packet_bytes, type, expected fields)] in file order."""
    veh = _Sender(1, 1)
    signed = _Sender(1, 1, signing_key=bytes(range(32)), sign_link_id=7)
    gcs = _Sender(255, 190)
    msgs = [
        (veh.pack(M.MAVLink_heartbeat_message(2, 12, 157, 0x00060000, 4, 3)), 0,
         {"custom_mode": 0x00060000, "base_mode": 157}),
        (veh.pack(M.MAVLink_attitude_message(1234, 0.125, -0.25, 1.5, 0.01, -0.02, 0.03)), 1,
         {"time_boot_ms": 1234, "roll": 0.125, "pitch": -0.25, "yaw": 1.5}),
        (veh.pack(M.MAVLink_local_position_ned_message(1240, 1.0, -2.0, -3.5, 0.5, 0, -0.25)), 0,
         {"x": 1.0, "y": -2.0, "z": -3.5, "vx": 0.5}),
        (gcs.pack(M.MAVLink_command_long_message(1, 1, 400, 0, 1, math.nan, 0, 0, 0, 0, 0)), 2,
         {"command": 400, "param1": 1.0}),
        (veh.pack(M.MAVLink_sys_status_message(1, 1, 1, 500, 12000, -1, 80, 0, 0, 0, 0, 0, 0),
                  force_mavlink1=True), 3, {"voltage_battery": 12000, "battery_remaining": 80}),
        (signed.pack(M.MAVLink_altitude_message(1300, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0)), 1,
         {"altitude_amsl": 11.0}),
    ]
    out = []
    with TlogWriter(path) as w:
        for i, (msg, link, fields) in enumerate(msgs):
            t = T0 + 0.01 * i
            w.write_message(msg, t, link_id=link)
            out.append((_usec(t, link), bytes(msg.get_msgbuf()), msg.get_type(), fields))
        t = T0 + 0.01 * len(msgs)
        w.log_named_value("s_roll", -0.75, 1400, t_unix_s=t)
        out.append((_usec(t), None, "NAMED_VALUE_FLOAT", {"name": "s_roll", "value": -0.75}))
        t += 0.01
        w.log_debug_array("smc_k", [1.5, -2.5, 3.25], 1410, array_id=3, t_unix_s=t)
        out.append((_usec(t), None, "DEBUG_FLOAT_ARRAY", {"name": "smc_k", "array_id": 3}))
        assert w.records == len(out)
    return out


def _check_fields(msg, fields):
    for k, v in fields.items():
        assert getattr(msg, k) == pytest.approx(v), (msg.get_type(), k)


# --------------------------------------------------------------------------------------------
# the bytes
# --------------------------------------------------------------------------------------------

def test_record_is_big_endian_usec_plus_raw_frame(tmp_path):
    veh = _Sender()
    hb = veh.pack(M.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3))
    p = tmp_path / "a.tlog"
    with TlogWriter(p) as w:
        w.write_message(hb, T0, link_id=2)
        w.write_bytes(hb.get_msgbuf(), T0 + 1.0)
    data = p.read_bytes()
    n = len(hb.get_msgbuf())
    assert len(data) == 2 * (8 + n)  # no file header
    assert data[:8] == struct.pack(">Q", _usec(T0, 2)) and data[8:8 + n] == hb.get_msgbuf()
    assert struct.unpack(">Q", data[8 + n:16 + n])[0] == 1_700_000_001_123_456 & ~3
    assert w.records == 2 and w.path == p and w.closed


def test_creates_parent_dirs_truncates_and_uses_clock(tmp_path):
    p = tmp_path / "deep" / "er" / "x.tlog"
    clock = iter([T0, T0 + 0.5]).__next__
    with TlogWriter(p, clock=clock) as w:
        w.log_named_value("a", 1.0, 0)
    with TlogWriter(p, clock=clock) as w:  # a new writer starts a fresh file
        w.log_named_value("b", 2.0, 0)
    recs = list(read_tlog(p))
    assert [m.name for _, m in recs] == ["b"]
    assert recs[0][0] == _usec(T0 + 0.5) * 1e-6


# --------------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------------

def test_roundtrip_read_tlog(tmp_path):
    p = tmp_path / "flight.tlog"
    expected = _flight_log(p)
    got = list(read_tlog(p))
    assert [m.get_type() for _, m in got] == [e[2] for e in expected]
    for (t, msg), (usec, packet, _, fields) in zip(got, expected):
        assert t == usec * 1e-6 == msg._timestamp  # what pymavlink reports, link bits included
        assert msg._link == usec & 3
        if packet is not None:
            assert bytes(msg.get_msgbuf()) == packet
        _check_fields(msg, fields)
    assert [m.get_type() for _, m in read_tlog(p, types="ATTITUDE")] == ["ATTITUDE"]
    assert {m.get_type() for _, m in read_tlog(p, types=["HEARTBEAT", "NAMED_VALUE_FLOAT"])} == {
        "HEARTBEAT", "NAMED_VALUE_FLOAT"}
    recs = list(iter_tlog_records(p))
    assert [r.usec for r in recs] == [e[0] for e in expected]
    assert recs[0].offset == 0 and recs[1].offset == 8 + len(recs[0].packet)


def test_roundtrip_pymavlink_mavlink_connection(tmp_path):
    mavutil = _mavutil_v2()
    p = tmp_path / "flight.tlog"
    expected = _flight_log(p)
    conn = mavutil.mavlink_connection(str(p))
    got = []
    try:
        while (m := conn.recv_match()) is not None:
            got.append(m)
    finally:
        conn.close()
    assert [m.get_type() for m in got] == [e[2] for e in expected]
    for msg, (usec, packet, _, fields) in zip(got, expected):
        assert msg._timestamp == usec * 1e-6  # pymavlink: tusec * 1.0e-6
        assert round(msg._timestamp * 1e6) == usec  # preserved to the microsecond
        assert msg._link == usec & 3
        if packet is not None:
            assert bytes(msg.get_msgbuf()) == packet  # signature and v1 frame included
        _check_fields(msg, fields)
    nv = got[-2]
    assert (nv.get_srcSystem(), nv.get_srcComponent()) == (245, 191)

    # the non-mmap reader (mavlogfile, robust parsing) agrees
    f = mavutil.mavlogfile(str(p))
    try:
        seen = []
        while (m := f.recv_match()) is not None:
            seen.append((m.get_type(), m._timestamp, m._link))
    finally:
        f.close()
    assert seen == [(m.get_type(), m._timestamp, m._link) for m in got]


def _mavlogdump(*args):
    """pymavlink's own mavlogdump.py as a user runs it (the module if importable, else the script
    pip put next to the interpreter)."""
    if importlib.util.find_spec("pymavlink.tools.mavlogdump") is not None:
        cmd = [sys.executable, "-m", "pymavlink.tools.mavlogdump"]
    else:
        cmd = [sys.executable, str(Path(sys.executable).with_name("mavlogdump.py"))]
    r = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_mavlogdump_reads_it(tmp_path):
    p = tmp_path / "flight.tlog"
    expected = _flight_log(p)
    out = _mavlogdump("--types", "ATTITUDE,NAMED_VALUE_FLOAT", "--format", "csv", str(p))
    rows = list(csv.DictReader(io.StringIO(out)))
    assert len(rows) == 2
    att = next(r for r in rows if r["ATTITUDE.roll"])
    nv = next(r for r in rows if r["NAMED_VALUE_FLOAT.name"])
    assert float(att["ATTITUDE.roll"]) == 0.125 and float(att["ATTITUDE.yaw"]) == 1.5
    assert int(att["ATTITUDE.time_boot_ms"]) == 1234
    assert nv["NAMED_VALUE_FLOAT.name"] == "s_roll" and float(nv["NAMED_VALUE_FLOAT.value"]) == -0.75
    usec = {e[2]: e[0] for e in expected}
    assert round(float(att["timestamp"]) * 1e6) == usec["ATTITUDE"]
    assert round(float(nv["timestamp"]) * 1e6) == usec["NAMED_VALUE_FLOAT"]

    # the default format, source ids and link filter (mavlogdump --link compares msg._link)
    out = _mavlogdump("--types", "DEBUG_FLOAT_ARRAY,SYS_STATUS,ALTITUDE", "--show-source", str(p))
    assert "name : smc_k" in out and "array_id : 3" in out and "1.5, -2.5, 3.25" in out
    assert "srcSystem=245 srcComponent=191" in out
    assert "voltage_battery : 12000" in out and "altitude_amsl : 11.0" in out
    out = _mavlogdump("--link", "1", str(p))
    assert [line.split(": ", 1)[1].split()[0] for line in out.splitlines()] == ["ATTITUDE", "ALTITUDE"]


def test_signed_mavlink2_frames_are_kept_byte_for_byte(tmp_path):
    key = bytes(range(32))
    s = _Sender(1, 1, signing_key=key, sign_link_id=9)
    frames = [bytes(s.pack(M.MAVLink_attitude_message(i, 0.1 * i, 0, 0, 0, 0, 0)).get_msgbuf())
              for i in range(3)]
    assert all(f[0] == 0xFD and f[2] & 1 and len(f) == 10 + f[1] + 2 + 13 for f in frames)
    p = tmp_path / "signed.tlog"
    with TlogWriter(p) as w:
        for i, f in enumerate(frames):
            w.write_bytes(f, T0 + i)
    data = p.read_bytes()
    assert data == b"".join(struct.pack(">Q", _usec(T0 + i)) + f for i, f in enumerate(frames))
    recs = list(iter_tlog_records(p))
    # (pymavlink sets msg._signed only after verifying with a key; a keyless decoder keeps the bytes)
    assert [r.packet for r in recs] == frames and [bytes(r.msg.get_msgbuf()) for r in recs] == frames
    assert tlog_summary(p)["signed"] == 3

    # pymavlink with the key verifies the logged signatures
    rx = M.MAVLink(None)
    rx.signing.secret_key = key
    for r in recs:
        m = rx.decode(bytearray(r.packet))
        assert m._signed and m._link_id == 9
    assert rx.signing.goodsig_count == 3 and rx.signing.badsig_count == 0


# --------------------------------------------------------------------------------------------
# damaged files
# --------------------------------------------------------------------------------------------

def test_truncated_last_record_is_skipped(tmp_path):
    p = tmp_path / "flight.tlog"
    expected = _flight_log(p)
    data = p.read_bytes()
    last = list(iter_tlog_records(p))[-1]
    rec_len = len(data) - last.offset
    for cut in range(1, rec_len):
        q = tmp_path / f"cut{cut}.tlog"
        q.write_bytes(data[:-cut])
        got = list(read_tlog(q))
        assert [m.get_type() for _, m in got] == [e[2] for e in expected[:-1]], cut
        s = tlog_summary(q)
        assert (s["records"], s["bad_records"], s["truncated_bytes"]) == (len(expected) - 1, 0,
                                                                            rec_len - cut), cut
    # pymavlink's mmap reader crashes on such a file when the cut record is the first of its type
    # (AttributeError in mavmmaplog.init_arrays); trimming the tail makes it readable
    q = tmp_path / "cut1.tlog"
    assert trim_truncated_tail(q) == rec_len - 1 and trim_truncated_tail(q) == 0
    assert q.read_bytes() == data[:last.offset]
    mavutil = _mavutil_v2()
    conn = mavutil.mavlink_connection(str(q))
    n = 0
    while conn.recv_match() is not None:
        n += 1
    conn.close()
    assert n == len(expected) - 1


def test_corrupt_bytes_mid_file_are_skipped(tmp_path):
    p = tmp_path / "flight.tlog"
    expected = _flight_log(p)
    recs = list(iter_tlog_records(p))
    data = bytearray(p.read_bytes())
    data[recs[2].offset + 8 + 12] ^= 0xFF  # a payload byte of LOCAL_POSITION_NED: CRC fails
    garbage = b"\x00\xfe\x09junk\xfd\xff" * 3
    data[recs[4].offset:recs[4].offset] = garbage  # noise between two records
    p.write_bytes(bytes(data))
    types = [m.get_type() for _, m in read_tlog(p)]
    assert types == [e[2] for i, e in enumerate(expected) if i != 2]
    s = tlog_summary(p)
    assert s["records"] == len(expected) - 1 and s["bad_records"] == 2
    assert s["bad_bytes"] == len(recs[2].packet) + 8 + len(garbage)


def test_empty_and_tiny_files(tmp_path):
    p = tmp_path / "e.tlog"
    TlogWriter(p).close()
    assert p.read_bytes() == b"" and list(read_tlog(p)) == []
    s = tlog_summary(p)
    assert s["records"] == 0 and s["first_t"] is None and s["truncated_bytes"] == 0
    p.write_bytes(b"\x00\x01\x02")
    assert list(read_tlog(p)) == [] and tlog_summary(p)["truncated_bytes"] == 3


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------

def test_invalid_packets_raise_and_write_nothing(tmp_path):
    s = _Sender()
    v2 = bytes(s.pack(M.MAVLink_attitude_message(1, 0.5, 0, 0, 0, 0, 0)).get_msgbuf())
    v1 = bytes(s.pack(M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3), force_mavlink1=True).get_msgbuf())
    signed_flag_no_sig = bytes([v2[0], v2[1], v2[2] | 1]) + v2[3:]
    bad = [b"", b"\x00" * 20, b"\xfd", v2[:-1], v2 + b"\x00", v1[:-1], v1 + b"\x00", v2[:9],
           signed_flag_no_sig, "not bytes", None, 42]
    p = tmp_path / "v.tlog"
    with TlogWriter(p) as w:
        for b in bad:
            with pytest.raises(ValueError):
                w.write_bytes(b, T0)
        with pytest.raises(ValueError):
            w.write_message(M.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0), T0)  # never packed
        for kw in ({"link_id": 4}, {"link_id": -1}):
            with pytest.raises(ValueError):
                w.write_bytes(v2, T0, **kw)
        for t in (-1.0, math.nan, math.inf):
            with pytest.raises(ValueError):
                w.write_bytes(v2, t)
        with pytest.raises(ValueError):
            w.log_named_value("eleven_char", 1.0, 0)
        with pytest.raises(ValueError):
            w.log_named_value("ünï", 1.0, 0)
        with pytest.raises(ValueError):
            w.log_named_value("ok", 1.0, -1)
        with pytest.raises(ValueError):
            w.log_named_value("ok", 1e39, 0)  # beyond float32
        with pytest.raises(ValueError):
            w.log_debug_array("ok", [0.0] * 59, 0)
        with pytest.raises(ValueError):
            w.log_debug_array("ok", [1.0], 0, array_id=70000)
        assert w.records == 0 and p.stat().st_size == 0
        w.write_bytes(v1, T0)
        w.write_bytes(v2, T0)
    w.write_bytes(v2, T0)  # closed: dropped and counted, never raised (a hand-back may outlive the log)
    w.log_named_value("late", 1.0, 0)
    assert w.dropped == 2 and w.records == 2 and w.error is None
    assert [m.get_type() for _, m in read_tlog(p)] == ["HEARTBEAT", "ATTITUDE"]
    assert tlog_summary(p)["mavlink1"] == 1


def test_named_value_and_debug_array_encoding(tmp_path):
    p = tmp_path / "nv.tlog"
    with TlogWriter(p) as w:
        w.log_named_value("sigma_roll", math.nan, 10, t_unix_s=T0)  # exactly 10 chars; NaN allowed
        w.log_named_value("k", math.inf, 20, t_unix_s=T0)
        w.log_debug_array("gains", [0.5 * i for i in range(1, 59)], 30, array_id=65535, t_unix_s=T0)
        w.log_debug_array("empty", [], 40, t_unix_s=T0)
    with TlogWriter(tmp_path / "other.tlog", source_system=7, source_component=42) as w2:
        w2.log_named_value("x", 1.0, 0, t_unix_s=T0)
    (t, a), (_, b), (_, c), (_, d) = read_tlog(p)
    assert a.name == "sigma_roll" and math.isnan(a.value) and a.time_boot_ms == 10
    assert b.value == math.inf
    assert c.name == "gains" and c.array_id == 65535 and c.data == [0.5 * i for i in range(1, 59)]
    assert c.time_usec == 30_000
    assert d.name == "empty" and d.data == [0.0] * 58
    for m in (a, b, c, d):
        assert (m.get_srcSystem(), m.get_srcComponent()) == (245, 191)
        assert m.get_msgbuf()[0] == 0xFD
    assert [m.get_seq() for m in (a, b, c, d)] == [0, 1, 2, 3]
    ((_, o),) = read_tlog(tmp_path / "other.tlog")
    assert (o.get_srcSystem(), o.get_srcComponent()) == (7, 42)
    assert (w2.source_system, w2.source_component) == (7, 42)


# --------------------------------------------------------------------------------------------
# crash safety and threads
# --------------------------------------------------------------------------------------------

_CHILD = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, {root!r})
    from mavquad.tlog import TlogWriter
    w = TlogWriter({path!r})
    n = int(sys.argv[1])
    i = 0
    while n < 0 or i < n:
        w.log_named_value("i", float(i), i, t_unix_s={t0!r} + i * 1e-3)
        i += 1
        if i == 50 and n < 0:
            print("ready", flush=True)
    os._exit(0)  # no close(), no interpreter shutdown: only what reached the OS survives
""")


def test_writer_killed_without_close_keeps_every_record(tmp_path):
    p = tmp_path / "killed.tlog"
    script = _CHILD.format(root=str(REPO_ROOT), path=str(p), t0=T0)
    r = subprocess.run([sys.executable, "-c", script, "37"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    vals = [m.value for _, m in read_tlog(p)]
    assert vals == [float(i) for i in range(37)]
    assert tlog_summary(p)["truncated_bytes"] == 0


def test_writer_sigkilled_mid_stream_loses_at_most_one_record(tmp_path):
    p = tmp_path / "sigkill.tlog"
    script = _CHILD.format(root=str(REPO_ROOT), path=str(p), t0=T0)
    proc = subprocess.Popen([sys.executable, "-c", script, "-1"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
    vals = [m.value for _, m in read_tlog(p)]
    assert len(vals) >= 50 and vals == [float(i) for i in range(len(vals))]
    s = tlog_summary(p)
    assert s["bad_records"] == 0 and s["records"] == len(vals)


def test_concurrent_writers_threads(tmp_path):
    p = tmp_path / "threads.tlog"
    with TlogWriter(p) as w:
        def run(k):
            s = _Sender(1, k + 1)
            for i in range(200):
                w.write_message(s.pack(M.MAVLink_attitude_message(i, k, 0, 0, 0, 0, 0)), link_id=k)
                w.log_named_value(f"t{k}", float(i), i)
        threads = [threading.Thread(target=run, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    s = tlog_summary(p)
    assert s["records"] == w.records == 1600 and s["bad_records"] == 0
    assert s["counts"] == {"ATTITUDE": 800, "NAMED_VALUE_FLOAT": 800}
    assert s["links"] == {0: 1000, 1: 200, 2: 200, 3: 200}  # named values: link 0
    seqs = [m.get_seq() for _, m in read_tlog(p, types="NAMED_VALUE_FLOAT")]
    assert seqs == [i % 256 for i in range(800)]  # one encoder, seq advanced once per frame


def test_summary(tmp_path):
    p = tmp_path / "flight.tlog"
    expected = _flight_log(p)
    s = tlog_summary(p)
    assert s["records"] == len(expected) and s["bytes"] == p.stat().st_size
    assert s["counts"]["NAMED_VALUE_FLOAT"] == 1 and sum(s["counts"].values()) == len(expected)
    assert s["first_t"] == expected[0][0] * 1e-6 and s["last_t"] == expected[-1][0] * 1e-6
    assert s["sources"] == {"1/1": 5, "255/190": 1, "245/191": 2}
    assert (s["bad_records"], s["truncated_bytes"], s["signed"], s["mavlink1"]) == (0, 0, 1, 1)


def test_write_frame_hold_waits_for_the_next_record_and_close_writes_it(tmp_path):
    # The bridge's sent frames wait for the vehicle's reply: both go to the OS in one write,
    # never more than one record waits, and close() writes a waiting one.
    p = tmp_path / "held.tlog"
    veh, ctl = _Sender(1, 1), _Sender(245, 191)
    sat = ctl.pack(M.MAVLink_set_attitude_target_message(1, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5))
    odo = veh.pack(M.MAVLink_attitude_message(4, 0.1, 0.2, 0.3, 0, 0, 0))
    with TlogWriter(p, clock=lambda: T0) as w:
        w.write_frame(sat.get_msgbuf(), hold=True)
        assert p.stat().st_size == 0 and w.records == 1  # waiting
        w.write_frame(odo.get_msgbuf())
        assert [m.get_type() for _, m in read_tlog(p)] == ["SET_ATTITUDE_TARGET", "ATTITUDE"]
        w.write_frame(sat.get_msgbuf(), hold=True)
        w.write_frame(sat.get_msgbuf(), hold=True)  # a second one does not wait behind the first
        assert len(list(read_tlog(p))) == 4
        w.write_frame(sat.get_msgbuf(), hold=True)
        w.log_named_value("x", 1.0, 5)  # any record takes a waiting one along, in order
        assert [m.get_type() for _, m in read_tlog(p)][-2:] == ["SET_ATTITUDE_TARGET", "NAMED_VALUE_FLOAT"]
        w.write_frame(sat.get_msgbuf(), hold=True)
    assert w.records == 7 and len(list(read_tlog(p))) == 7 and tlog_summary(p)["bad_records"] == 0


# --------------------------------------------------------------------------------------------
# a failing disk never reaches the caller (issue 14, part 4)
# --------------------------------------------------------------------------------------------

class _FailingFile:
    """Stands in for the writer's raw file: takes ``room`` bytes, then writes what still fits
    and raises OSError(``errno``) as a full disk does (a short write first, then the error)."""

    def __init__(self, f, room: int, errno_: int = 28) -> None:
        self._f, self.room, self.errno = f, room, errno_

    def write(self, data):
        if self.room <= 0:
            raise OSError(self.errno, os.strerror(self.errno))
        n = self._f.write(bytes(data[:self.room]))
        self.room -= n
        return n

    def fileno(self):
        return self._f.fileno()

    @property
    def closed(self):
        return self._f.closed

    def close(self):
        self._f.close()


def _read_back_with_pymavlink(path) -> list:
    mavutil = _mavutil_v2()
    log = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        m = log.recv_match()
        if m is None:
            return out
        out.append(m)


def test_a_full_disk_stops_logging_without_raising_and_keeps_whole_records(tmp_path, caplog):
    p = tmp_path / "full.tlog"
    veh = _Sender(1, 1)
    att = bytes(veh.pack(M.MAVLink_attitude_message(1, 0.5, 0, 0, 0, 0, 0)).get_msgbuf())
    record_len = 8 + len(att)
    nvf_len = 8 + len(M.MAVLink_named_value_float_message(0, b"i", 0.0).pack(M.MAVLink(None)))
    lengths = [record_len, nvf_len, record_len] * 30  # the order written below
    room = sum(lengths[:10]) + lengths[10] // 2  # the 11th record fits by half
    w = TlogWriter(p, clock=lambda: T0)
    w._f = _FailingFile(w._f, room=room)
    with caplog.at_level("ERROR", logger="mavquad.tlog"):
        for i in range(30):
            w.write_frame(att)  # never raises
            w.log_named_value("i", float(i), i)
            w.write_frame(att, hold=True)  # held: goes out with the next record, in one write
    assert w.error is not None and w.error.errno == 28
    assert w.error.records == 10 and w.error.bytes == sum(lengths[:10])
    assert w.records == 10 and w.dropped == 90 - 10
    assert "No space left on device" in str(w.error) and "after 10 records" in str(w.error)
    errors = [r for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and "logging stopped" in errors[0].getMessage()
    w.close()
    # cut back to its last whole record: pymavlink itself reads every record, nothing half
    assert p.stat().st_size == sum(lengths[:10])
    assert tlog_summary(p)["truncated_bytes"] == 0 and tlog_summary(p)["records"] == 10
    assert [m.get_type() for m in _read_back_with_pymavlink(p)] == ["ATTITUDE", "NAMED_VALUE_FLOAT",
                                                                      "ATTITUDE"] * 3 + ["ATTITUDE"]


@pytest.mark.parametrize("how", ["eio_on_fsync", "closed_under_the_writer"])
def test_other_write_errors_stop_logging_the_same_way(tmp_path, how, monkeypatch):
    p = tmp_path / f"{how}.tlog"
    veh = _Sender(1, 1)
    att = bytes(veh.pack(M.MAVLink_attitude_message(1, 0.5, 0, 0, 0, 0, 0)).get_msgbuf())
    w = TlogWriter(p, clock=lambda: T0, fsync=how == "eio_on_fsync")
    w.write_frame(att)
    if how == "eio_on_fsync":
        def eio(fd):
            raise OSError(5, os.strerror(5))
        monkeypatch.setattr(os, "fsync", eio)
    else:
        w._f.close()
    w.write_frame(att)
    w.log_named_value("x", 1.0, 0)
    assert w.error is not None
    if how == "eio_on_fsync":
        assert w.error.errno == 5 and "Input/output error" in str(w.error)
        assert w.error.records == 1 and p.stat().st_size == 8 + len(att)  # the unsynced record cut off
    else:
        assert "closed" in str(w.error) and w.error.records == 1
    assert w.dropped == 2
    w.close()
    assert len(list(read_tlog(p))) == 1


def test_free_space_check_and_the_flight_estimate(tmp_path):
    from mavquad.tlog import estimate_tlog_bytes, free_space_ok

    need = estimate_tlog_bytes(15.0, 250.0)
    # 15 s at 250 Hz + 180 s around it: a few MB, above what the measured 30 s flight wrote (905 kB)
    assert 5e6 < need < 5e7
    assert estimate_tlog_bytes(600.0, 250.0) > need
    ok = free_space_ok(tmp_path / "not" / "yet" / "flight.tlog", 1000)
    assert ok and ok.ok and ok.directory == str(tmp_path)
    bad = free_space_ok(tmp_path / "flight.tlog", 10**18)
    assert not bad and "not enough free space for the tlog" in bad.message and str(tmp_path) in bad.message
    assert "--out" in bad.message
    with pytest.raises(ValueError):
        estimate_tlog_bytes(math.nan, 250.0)


def _mount_tmpfs(d: Path, size: str) -> None:
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root): {r.stderr.strip()}")


@pytest.fixture
def tiny_disk(tmp_path):
    """A 200 kB tmpfs (root only): a disk that fills during a flight."""
    d = tmp_path / "tiny"
    _mount_tmpfs(d, "200k")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


@pytest.fixture
def small_disk(tmp_path):
    """A 24 MB tmpfs: room for a 15 s flight's tlog by the pre-arm estimate, until something fills it."""
    d = tmp_path / "small"
    _mount_tmpfs(d, "24m")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def test_full_disk_during_a_flight_of_the_embedded_sitl(tiny_disk):
    """A real ENOSPC mid-flight (a 200 kB tmpfs, the flight writes ~2 MB): the flight flies to its
    end, the error is recorded with the number of records on disk, and the tlog up to it reads
    back in pymavlink."""
    from mavquad.mission import load_mission
    from mavquad.tlog import free_space_ok
    from sitl.embedded import fly_embedded

    mission = load_mission(REPO_ROOT / "missions/thesis/pid_waypoint.toml")
    path = tiny_disk / "flight.tlog"
    assert not free_space_ok(path, 2_000_000)  # the pre-arm check would have said so
    with TlogWriter(path) as tlog:
        record, server = fly_embedded(mission, tlog=tlog)
    assert tlog.error is not None and tlog.error.errno == 28, tlog
    assert tlog.dropped > 1000 and tlog.records == tlog.error.records > 100
    # the flight was not disturbed: it reached the waypoint as a flight with a log does (< 2 cm)
    assert record.t_s[-1] > 14.9
    final = record.position_m[-1] - record.reference_position_m[-1]
    assert math.sqrt(sum(v * v for v in final)) < 0.02
    msgs = _read_back_with_pymavlink(path)
    assert len(msgs) == tlog.records and path.stat().st_size == tlog.error.bytes
    assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK"} <= {m.get_type() for m in msgs}


def test_fly_with_a_disk_filling_mid_flight_reports_it_and_flies_on(small_disk):
    """`mavquad fly --out` on a disk that another process fills mid-flight (a 24 MB tmpfs filled at
    t = 2 s): no traceback, the tlog failure named, the flight flies to its end; the tlog up to the
    error reads back in pymavlink."""
    out = small_disk / "run"
    proc = subprocess.Popen([sys.executable, "-m", "mavquad", "fly", "missions/thesis/pid_waypoint.toml", "--out",
                             str(out)], cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = ""
    try:
        while "t =   2.0" not in err:
            c = proc.stderr.read(1)
            assert c, err
            err += c
        with open(small_disk / "filler", "wb") as f:  # someone else fills the disk
            try:
                while True:
                    f.write(b"\0" * (1 << 20))
            except OSError:
                pass
        stdout, rest = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    err += rest
    text = stdout + err
    assert "Traceback" not in text, text
    assert "tlog write failed" in err and "No space left on device" in err, text
    assert proc.returncode == 0, text  # the flight itself completed
    assert "completed" in stdout
    assert len(_read_back_with_pymavlink(out / "flight.tlog")) > 1000


def test_fly_refuses_to_arm_when_the_disk_cannot_hold_the_tlog(tiny_disk):
    """Free space is checked before arming (mavquad.tlog.free_space_ok with estimate_tlog_bytes):
    200 kB free for a 15 s flight is refused with the reason, and nothing was armed."""
    out = tiny_disk / "run"
    r = subprocess.run([sys.executable, "-m", "mavquad", "fly", "missions/thesis/pid_waypoint.toml", "--out",
                        str(out)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode in (1, 2), r.stderr
    assert "not enough free space for the tlog" in r.stderr, r.stderr
    tlog = out / "flight.tlog"
    if tlog.exists():
        arms = [m for _, m in read_tlog(tlog, types="COMMAND_LONG") if m.command == 400 and m.param1 == 1]
        assert not arms


def test_named_values_in_one_write_are_the_same_records_as_one_by_one(tmp_path):
    """log_named_values: the bytes log_named_value writes pair by pair (sequence numbers, time
    stamps, a waiting record taken along first), in one write; bad input writes nothing."""
    pairs = [("S_x", 0.25), ("Sd_x", -1.5), ("L_z", math.nan), ("S_x", 0.5)]
    sat = _Sender(245, 191).pack(M.MAVLink_set_attitude_target_message(1, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5))
    one, batch = tmp_path / "one.tlog", tmp_path / "batch.tlog"
    with TlogWriter(one, clock=lambda: T0) as w:
        w.write_frame(sat.get_msgbuf(), hold=True)
        for name, v in pairs:
            w.log_named_value(name, v, 1400)
    with TlogWriter(batch, clock=lambda: T0) as w:
        w._f = _CountedFile(w._f)
        writes = w._f.writes
        w.write_frame(sat.get_msgbuf(), hold=True)
        w.log_named_values(pairs, 1400)
        assert len(writes) == 1 and w.records == 5
        for bad in ([("ok", 1.0), ("eleven_char", 1.0)], [("ok", 1e39)], [(None, 1.0)]):
            with pytest.raises(ValueError):
                w.log_named_values(bad, 1400)
        with pytest.raises(ValueError):
            w.log_named_values([("ok", 1.0)], -1)
        w.log_named_values([], 1400)
        assert len(writes) == 1 and w.records == 5
    assert batch.read_bytes() == one.read_bytes()
    w.log_named_values(pairs, 1400)  # closed: dropped and counted
    assert w.dropped == 4


class _CountedFile:
    """The writer's raw file, its writes counted (their sizes in ``writes``)."""

    def __init__(self, f) -> None:
        self._f, self.writes = f, []

    def write(self, data):
        self.writes.append(len(data))
        return self._f.write(data)

    def fileno(self):
        return self._f.fileno()

    def close(self):
        self._f.close()

    @property
    def closed(self):
        return self._f.closed
