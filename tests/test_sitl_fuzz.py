"""Malformed and hostile MAVLink at the SITL's UDP port: it must survive, count, and still fly.

Seeded (``SITL_FUZZ_SEED=<int>`` to change the seed; every failure message prints it), so a
failure reproduces exactly. The SITL runs in-process (PX4 instance 6: 14586 -> 14546, system
id 7) to read its counters; datagrams come from the test client's own socket (so telemetry
keeps flowing to it) and are paced on the server's ``rx_bytes`` so that none is lost in a
full socket buffer: every one of them is parsed.
"""

from __future__ import annotations

import logging
import math
import os
import random
import socket
import struct
import time

import pytest

# wallclock (docs/results/test_suite.md): hostile input while the SITL streams on its realtime clock, then a flight on it
pytestmark = pytest.mark.wallclock

os.environ["MAVLINK20"] = "1"  # before mavutil picks its dialect
from pymavlink import mavutil  # noqa: E402

if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "") != "2.0":
    mavutil.set_dialect("common")
M = mavutil.mavlink

INSTANCE = 6
SYSID = 1 + INSTANCE
SITL_ADDR = ("127.0.0.1", 14580 + INSTANCE)
URL = f"udpin:127.0.0.1:{14540 + INSTANCE}"
SEED = int(os.environ.get("SITL_FUZZ_SEED", "20240613"))
NAN, INF = math.nan, math.inf
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4

#: Commands the SITL implements (sitl/px4/commander.py, sitl/mavlink/receiver.py): fuzzed with NaN/inf
#: parameters only, random ids avoid them (a random valid ARM + TAKEOFF would be a flight).
IMPLEMENTED = {400, 176, 22, 21, 20, 17, 185, 192, 512, 520, 519, 410, 511, 510, 246}
#: Frames SET_POSITION_TARGET_LOCAL_NED does not support in PX4 (only LOCAL_NED 1, BODY_NED 8).
UNSUPPORTED_FRAMES = [0, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 200, 255]

_F32_MAX = 3.4028234663852886e38


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


class Fuzzer:
    """Seeded generator of hostile MAVLink datagrams (pymavlink packs the valid ones)."""

    INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
                  "uint32_t": (0, 2 ** 32 - 1), "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint64_t": (0, 2 ** 64 - 1),
                  "int64_t": (-2 ** 63, 2 ** 63 - 1), "uint8_t_mavlink_version": (0, 255)}

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.classes = sorted(M.mavlink_map.values(), key=lambda c: c.id)

    # -- values
    def f(self) -> float:
        """A hostile float32: NaN, +-inf, huge, tiny, zero, ordinary, or any bit pattern."""
        r = self.rng
        k = r.randrange(10)
        if k == 0:
            return NAN
        if k == 1:
            return r.choice((INF, -INF))
        if k == 2:
            return r.choice((_F32_MAX, -_F32_MAX, 1e30, -1e30, 1e-45, -0.0, 0.0))
        if k == 3:
            return struct.unpack("<f", r.randbytes(4))[0]
        if k < 7:
            return r.uniform(-2.0, 2.0)
        return r.uniform(-1e6, 1e6)

    def wrong_target(self) -> int:
        return self.rng.choice([t for t in range(1, 256) if t != SYSID])

    def random_message(self, cls, **fixed):
        """An instance of ``cls`` with random field values (fields in ``fixed`` as given)."""
        r = self.rng
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        values = []
        for name, ftype in zip(cls.fieldnames, cls.fieldtypes):
            if name in fixed:
                values.append(fixed[name])
                continue
            n = lengths.get(name, 0)
            base = ftype.split("[")[0]
            if base == "char":
                values.append(r.randbytes(r.randint(0, n)) if n else r.randbytes(1))
                continue

            def one():
                if base in ("float", "double"):
                    return self.f()
                lo, hi = self.INT_RANGES[base]
                return r.choice((lo, hi, 0, r.randint(lo, hi)))
            values.append([one() for _ in range(n)] if n else one())
        if "target_system" in cls.fieldnames and "target_system" not in fixed:
            values[cls.fieldnames.index("target_system")] = self.wrong_target()  # never us: no side effects
        return cls(*values)

    def pack(self, msg, v1: bool = False, src=(255, 190)) -> bytes:
        self.mav.srcSystem, self.mav.srcComponent = src
        buf = msg.pack(self.mav, force_mavlink1=v1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def any_valid_packet(self) -> bytes:
        cls = self.rng.choice(self.classes)
        v1 = cls.id < 256 and self.rng.random() < 0.2
        return self.pack(self.random_message(cls), v1=v1)

    # -- mutations of a valid packet
    def mutate(self, buf: bytes) -> tuple:
        """(kind, mutated bytes)."""
        r = self.rng
        b = bytearray(buf)
        kind = r.choice(("bitflip", "truncate", "extend", "bad_crc", "length", "concat", "signed_flag", "header"))
        if kind == "bitflip":
            for _ in range(r.randint(1, 8)):
                i = r.randrange(len(b))
                b[i] ^= 1 << r.randrange(8)
        elif kind == "truncate":
            b = b[:r.randrange(1, len(b))]
        elif kind == "extend":
            b += r.randbytes(r.randint(1, 40))
        elif kind == "bad_crc":
            b[-1] ^= 0xFF if b[0] != 0xFD or not b[2] & 1 else 0
            b[-2] ^= r.randint(1, 255)
        elif kind == "length":
            b[1] = r.randrange(256)
        elif kind == "concat":
            b += self.any_valid_packet() + bytes(self.mutate(self.any_valid_packet())[1])
        elif kind == "signed_flag" and b[0] == 0xFD:
            b[2] ^= r.choice((1, 2, 0x80))
        elif kind == "header":
            b[r.randrange(min(10, len(b)))] = r.randrange(256)
        return kind, bytes(b)

    def unknown_id_packet(self) -> bytes:
        """A MAVLink 2 frame with a message id no dialect here knows (CRC unknowable)."""
        r = self.rng
        while True:
            msgid = r.choice((r.randrange(2 ** 24), r.randrange(20000, 40000), r.randrange(60000, 2 ** 24)))
            if msgid not in M.mavlink_map:
                break
        payload = r.randbytes(r.randint(1, 60))
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, r.randrange(256), 255, 190, msgid & 0xFFFF,
                          msgid >> 16)
        return hdr + payload + r.randbytes(2)

    def garbage(self) -> bytes:
        r = self.rng
        n = r.choice((0, 1, 2, r.randint(3, 40), r.randint(40, 300), r.randint(300, 2000)))
        data = bytearray(r.randbytes(n))
        for _ in range(r.randint(0, 4)):  # sprinkle magic bytes to reach the parser's deeper states
            if data:
                data[r.randrange(len(data))] = r.choice((0xFD, 0xFE))
        return bytes(data)


class Barrage:
    """Sends datagrams from the client's socket, paced on the server's ``rx_bytes``."""

    def __init__(self, srv, sock: socket.socket) -> None:
        self.srv = srv
        self.sock = sock
        self.sent_bytes = 0
        self.datagrams = 0
        self.base = srv.stats["rx_bytes"]
        self._burst = 0

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, SITL_ADDR)
        self.sent_bytes += len(data)
        self.datagrams += 1
        self._burst += 1
        if self._burst >= 32:
            self.sync()

    def sync(self, timeout: float = 10.0) -> None:
        """Wait until the server has read every byte sent so far."""
        self._burst = 0
        deadline = time.monotonic() + timeout
        while self.srv.stats["rx_bytes"] - self.base < self.sent_bytes:
            if time.monotonic() > deadline:
                raise AssertionError(f"seed {SEED}: the SITL stopped reading "
                                     f"({self.srv.stats['rx_bytes'] - self.base} of {self.sent_bytes} bytes)")
            time.sleep(0.0005)

    def flush_parser(self) -> None:
        """300 zero bytes (> the longest MAVLink 2 frame, 280): completes, and fails, any partial frame
        the parser is still waiting on, so the next datagram starts clean."""
        self.send(bytes(300))
        self.sync()


@pytest.fixture
def target(sitl_server, mav_client):
    # speedup 3; COM_OF_LOSS_T 3 s: the in-process server shares the GIL with the test's threads;
    # ready at once (readiness is tested in test_sitl_pymavlink / test_sitl_mavsdk, not here)
    srv = sitl_server(INSTANCE, speedup=3.0, params={"COM_OF_LOSS_T": 3.0}, ready_delay_s=0.0)
    client = mav_client(URL, target_system=SYSID)
    client.wait_heartbeat(timeout=5)
    return srv, client


def _fly_normal_sequence(c) -> None:
    """Arm, take off, offboard attitude (roll 8 deg), land, auto-disarm (as test_sitl_pymavlink)."""
    assert c.set_mode(4, 3, retries=2) == ACCEPTED  # back to Hold: the barrage may have left TAKEOFF / LAND
    assert c.command_result(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, retries=2) == ACCEPTED
    c.wait_armed(True)
    assert c.command_result(M.MAV_CMD_NAV_TAKEOFF, *(NAN,) * 7) == ACCEPTED
    c.wait_mode("LOITER", timeout=10)
    home_z = c.wait("HOME_POSITION", timeout=3).z  # the local origin lies above home
    c.wait_steady("LOCAL_POSITION_NED", lambda m: abs(home_z - m.z - 2.5) < 0.3 and abs(m.vz) < 0.3, 0.3, 10,
                  "hover 2.5 m above home")
    level = euler_to_quaternion(0, 0, 0)
    stream = c.stream(lambda: c.attitude_target(level, 0.5), 50)
    time.sleep(0.1)
    assert c.set_mode(6, 0) == ACCEPTED
    c.wait_mode("OFFBOARD", timeout=3)
    roll = math.radians(8)
    q = euler_to_quaternion(roll, 0, 0)
    stream.set(lambda: c.attitude_target(q, 0.5 / math.cos(roll)))
    c.wait_steady("ATTITUDE", lambda m: abs(m.roll - roll) < math.radians(1.0), 0.2, 5, "roll 8 deg")
    stream.set(lambda: c.attitude_target(level, 0.5))
    assert c.command_result(M.MAV_CMD_NAV_LAND, *(NAN,) * 7) == ACCEPTED
    c.wait_mode("LAND", timeout=2)
    stream.stop()
    c.wait_armed(False, timeout=15)


def test_fuzz_barrage_then_fly(target, caplog):
    srv, c = target
    caplog.set_level(logging.ERROR, logger="sitl")
    fz = Fuzzer(SEED)
    sock = c.conn.port  # the client's own socket: telemetry keeps coming to the client
    t0 = time.monotonic()
    params_before = {m.param_id: (m.param_value, m.param_type) for m in c.param_list()}
    assert params_before, "no parameters"
    stats0 = dict(srv.stats)
    b = Barrage(srv, sock)
    sent = dict.fromkeys(("garbage", "mutated", "unknown_id", "valid_other", "att_reject", "att_any", "pos_frame",
                          "pos_any", "commands", "commands_wrong_target", "param_set", "param_read", "misc"), 0)

    # --- 1. raw garbage, mutated valid packets, unknown message ids
    for _ in range(1500):
        b.send(fz.garbage())
        sent["garbage"] += 1
    for _ in range(2000):
        kind, data = fz.mutate(fz.any_valid_packet())
        b.send(data)
        sent["mutated"] += 1
    b.flush_parser()
    for _ in range(300):
        b.send(fz.unknown_id_packet())
        sent["unknown_id"] += 1
    b.flush_parser()
    for _ in range(500):  # valid packets of every type, never addressed to the vehicle
        b.send(fz.any_valid_packet())
        sent["valid_other"] += 1
    b.flush_parser()
    stats1 = dict(srv.stats)

    # --- 2. semantic garbage addressed to the vehicle, one valid packet per datagram
    r = fz.rng
    mav = fz.mav

    def bad_attitude():
        k = r.randrange(6)
        q = list(euler_to_quaternion(r.uniform(-1, 1), r.uniform(-1, 1), r.uniform(-3, 3)))
        thrust = 0.5
        mask = r.choice((0, 7, 128, 4, 1))
        if k == 0:
            thrust = r.choice((NAN, INF, -INF))
        elif k == 1:
            thrust = r.choice((1e30, -1e30, 1.5, -7.0, _F32_MAX))
        elif k == 2:
            q, mask = [0.0, 0.0, 0.0, 0.0], r.choice((0, 7))
        elif k == 3:
            q, mask = [v * r.choice((2.0, 0.5, 1e20, 1e-20)) for v in q], r.choice((0, 7))
        elif k == 4:
            q, mask = [r.choice((NAN, INF, 1.0)) for _ in q], r.choice((0, 7))
            q[0] = NAN
        else:
            mask = r.choice((128, 0))  # rates used
            return mav.set_attitude_target_encode(0, SYSID, 1, mask, q, NAN, r.choice((INF, NAN)), 0.0, 0.5)
        return mav.set_attitude_target_encode(0, SYSID, 1, mask, q, 0.0, 0.0, 0.0, thrust)

    for _ in range(400):  # each of these must be rejected
        b.send(fz.pack(bad_attitude()))
        sent["att_reject"] += 1
    for _ in range(300):  # anything at all (huge rates, random masks): accepted or rejected, never a crash
        msg = mav.set_attitude_target_encode(r.randrange(2 ** 32), r.choice((SYSID, 0)), r.choice((1, 0)),
                                             r.randrange(256), [fz.f() for _ in range(4)], fz.f(), fz.f(), fz.f(),
                                             fz.f())
        b.send(fz.pack(msg))
        sent["att_any"] += 1
    for _ in range(300):  # unsupported frames: always rejected
        msg = mav.set_position_target_local_ned_encode(0, SYSID, 1, r.choice(UNSUPPORTED_FRAMES), 0x9F8,
                                                       *(r.uniform(-5, 5) for _ in range(9)), 0.0, 0.0)
        b.send(fz.pack(msg))
        sent["pos_frame"] += 1
    for _ in range(300):  # random masks / NaN / huge values in the supported frames
        msg = mav.set_position_target_local_ned_encode(0, SYSID, 1, r.choice((1, 8)), r.randrange(65536),
                                                       *(fz.f() for _ in range(11)))
        b.send(fz.pack(msg))
        sent["pos_any"] += 1

    acks = []
    real_ack = srv._ack

    def counting_ack(link, msg, command, result):  # test-side spy: every command gets exactly one ACK
        acks.append((command, result))
        real_ack(link, msg, command, result)

    srv._ack = counting_ack
    n_commands_0 = srv.stats["commands"]
    expected_failed = 0
    try:
        for i in range(600):
            if i % 3 == 0:  # implemented commands, parameters NaN / inf / absurd
                cmd = r.choice(sorted(IMPLEMENTED))
                params = [r.choice((NAN, INF, -INF, _F32_MAX, NAN)) for _ in range(7)]
            else:  # random command ids with random parameters
                ids = [c_ for c_ in (r.randrange(65536), r.randrange(600)) if c_ not in IMPLEMENTED]
                cmd = r.choice(ids or [31999])
                params = [fz.f() for _ in range(7)]
            wrong = r.random() < 0.2
            ts = fz.wrong_target() if wrong else SYSID
            expected_failed += wrong
            if r.random() < 0.25:
                frame = r.randrange(256)
                msg = mav.command_int_encode(ts, 1, frame, cmd, 0, 0, *params[:4], r.randrange(-2 ** 31, 2 ** 31),
                                             r.randrange(-2 ** 31, 2 ** 31), params[6])
            else:
                msg = mav.command_long_encode(ts, 1, cmd, r.randrange(256), *params)
            b.send(fz.pack(msg))
            sent["commands"] += 1
            sent["commands_wrong_target"] += wrong
        # wrong-target commands that would change state if obeyed
        for cmd, params in ((400, (1, 0)), (400, (1, 21196)), (22, (NAN,) * 7), (176, (1, 6, 0)), (246, (1,))):
            for ts in (0, 99, SYSID - 1):
                b.send(fz.pack(mav.command_long_encode(ts, 1, cmd, 0, *params, *(0,) * (7 - len(params)))))
                sent["commands"] += 1
                sent["commands_wrong_target"] += 1
                expected_failed += 1
        b.sync()
    finally:
        srv._ack = real_ack
    n_commands = srv.stats["commands"] - n_commands_0

    # PARAM_SET that no parameter may accept under any reading of param_type (so the parameter
    # set must come out unchanged; type-mismatched *valid* values are test_param_set_type_mismatch)
    known = sorted(params_before)
    int_params = [n for n in known if params_before[n][1] == M.MAV_PARAM_TYPE_INT32]
    for _ in range(300):
        k = r.randrange(4)
        if k == 0:  # a real name, a non-finite float
            name, value, ptype = r.choice(known).encode(), r.choice((NAN, INF, -INF)), M.MAV_PARAM_TYPE_REAL32
        elif k == 1:  # unknown names: random bytes, non-ASCII, 16 characters without a terminator
            name, value, ptype = r.randbytes(r.randint(0, 16)), fz.f(), r.randrange(256)
            if name.rstrip(b"\0").decode("ascii", "replace") in params_before:
                continue
        elif k == 2:  # near misses of real names
            name, value, ptype = r.choice(known)[:-1].encode() + b"~", 1.0, r.choice((6, 9))
        else:  # int32 params, byte-wise: negative (every int parameter here has min >= 0)
            negative = struct.unpack("<f", struct.pack("<i", -r.randint(1, 2 ** 31)))[0]
            name, value, ptype = r.choice(int_params).encode(), negative, M.MAV_PARAM_TYPE_INT32
        b.send(fz.pack(mav.param_set_encode(r.choice((SYSID, 0)), r.choice((1, 0)), name, value, ptype)))
        sent["param_set"] += 1
    for _ in range(200):
        b.send(fz.pack(mav.param_request_read_encode(SYSID, 1, r.randbytes(r.randint(0, 16)),
                                                     r.choice((-1, -32768, 32767, r.randrange(-32768, 32768))))))
        sent["param_read"] += 1
    for _ in range(300):  # MANUAL_CONTROL, SET_MODE, PING, TIMESYNC, spoofed vehicle ids
        k = r.randrange(5)
        if k == 0:
            msg = mav.manual_control_encode(SYSID, *(r.randrange(-32768, 32768) for _ in range(4)), r.randrange(65536))
        elif k == 1:
            msg = mav.set_mode_encode(fz.wrong_target(), r.randrange(256), r.randrange(2 ** 32))
        elif k == 2:
            msg = mav.ping_encode(r.randrange(2 ** 64), r.randrange(2 ** 32), r.randrange(256), r.randrange(256))
        elif k == 3:
            msg = mav.timesync_encode(r.randrange(-2 ** 63, 2 ** 63), r.randrange(-2 ** 63, 2 ** 63))
        else:  # "from the vehicle itself": ignored
            msg = mav.command_long_encode(SYSID, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0)
            b.send(fz.pack(msg, src=(SYSID, 1)))
            sent["misc"] += 1
            continue
        b.send(fz.pack(msg))
        sent["misc"] += 1
    b.flush_parser()
    barrage_s = time.monotonic() - t0
    stats2 = dict(srv.stats)
    d = {k: stats2[k] - stats0[k] for k in stats0 if isinstance(stats0[k], (int, float))}
    why = f"seed {SEED}; sent {sent}; counter deltas {d}"

    # --- the server survived, said why it dropped things, and did not obey what it should not
    assert srv._thread is not None and srv._thread.is_alive(), why
    assert srv._error is None, why
    errors = [r_.getMessage() + (f" {r_.exc_info[1]!r}" if r_.exc_info else "") for r_ in caplog.records
              if r_.levelno >= logging.ERROR]
    assert not errors, f"{why}; handler errors: {errors[:5]}"
    assert d["rx_bytes"] == b.sent_bytes, why  # every byte was read (the pacing worked)
    d1 = {k: stats1[k] - stats0[k] for k in ("bad_crc", "bad_data", "unhandled", "rx_packets")}
    c.note(f"phase 1 counter deltas {d1}")
    assert d1["bad_crc"] >= 0.2 * sent["mutated"], why  # mutations mostly break the CRC ...
    assert d1["bad_data"] >= 0.5 * sent["garbage"], why  # ... garbage gives bad prefixes / lengths
    assert d1["unhandled"] >= sent["unknown_id"], why  # (unknown ids land here: test_unknown_message_ids)
    assert d["setpoints_rejected"] >= sent["att_reject"] + sent["pos_frame"], why
    assert d["wrong_target"] >= sent["commands_wrong_target"], why
    assert n_commands == sent["commands"], why  # every command parsed ...
    assert len(acks) == n_commands, why  # ... and answered exactly once
    assert sum(1 for _, res in acks if res == FAILED) >= expected_failed, why
    assert all(res in (ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED) for _, res in acks), why

    c.drain()
    c.send_heartbeat()
    hb = c.wait_heartbeat(timeout=3)
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, why  # nothing armed it
    params_after = {m.param_id: (m.param_value, m.param_type) for m in c.param_list()}
    changed = {k: (params_before[k], params_after.get(k)) for k in params_before
               if params_after.get(k) != params_before[k]
               and not (math.isnan(params_before[k][0]) and math.isnan(params_after.get(k, (0,))[0]))}
    assert set(params_after) == set(params_before) and not changed, f"{why}; changed: {changed}"

    # --- and it still flies the normal offboard sequence
    t1 = time.monotonic()
    _fly_normal_sequence(c)
    c.note(f"barrage {b.datagrams} datagrams / {b.sent_bytes} bytes in {barrage_s:.1f} s, "
           f"flight {time.monotonic() - t1:.1f} s; {why}")
    assert srv._thread.is_alive(), why


def test_unknown_message_ids_are_counted(target):
    srv, c = target
    fz = Fuzzer(SEED + 1)
    b = Barrage(srv, c.conn.port)
    before = srv.stats["unknown_message"]
    for _ in range(50):
        b.send(fz.unknown_id_packet())
    b.flush_parser()
    assert srv.stats["unknown_message"] - before >= 40, dict(srv.stats)


def test_stray_datagram_does_not_hijack_the_link(target):
    srv, c = target
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stray:
        stray.bind(("127.0.0.1", 0))
        stray.sendto(b"\x00garbage\xfd\x01", SITL_ADDR)
        time.sleep(0.2)
        c.drain()
        try:
            c.wait("ATTITUDE", timeout=1.0)  # ATTITUDE streams at 100 Hz; the client sends nothing meanwhile
        finally:
            c.send_heartbeat()  # take the link back for the fixture's teardown


@pytest.mark.parametrize("name,value,ptype", [
    ("MC_ROLL_P", NAN, M.MAV_PARAM_TYPE_INT32),  # NaN's bits as an int32: MC_ROLL_P = 2143289344
    ("MIS_TAKEOFF_ALT", NAN, M.MAV_PARAM_TYPE_UINT8),  # low byte of NaN: MIS_TAKEOFF_ALT = 0
    ("COM_OBL_RC_ACT", 4.0, M.MAV_PARAM_TYPE_REAL32),  # an int32 parameter sent as a float
])
def test_param_set_type_mismatch_changes_nothing(target, name, value, ptype):
    srv, c = target
    before = c.param_get(name)
    c.send(c.mav.param_set_encode(SYSID, 1, name.encode(), value, ptype))
    c.poll(0.3)
    after = c.param_get(name)
    assert (after.param_value, after.param_type) == (before.param_value, before.param_type) or (
        math.isnan(after.param_value) and math.isnan(before.param_value)), (before, after)
