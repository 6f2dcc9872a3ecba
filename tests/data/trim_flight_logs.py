"""Cut a real PX4 flight's ULog and its mavquad tlog down to a small test fixture.

How ``px4_sih_offboard.ulg`` / ``px4_sih_offboard.tlog`` were made (README.md beside this file):

    python tests/data/trim_flight_logs.py FLIGHT.ulg flight.tlog tests/data/px4_sih_offboard

The ULog keeps every definition, parameter and info message (the perf counters and the event
metadata excepted) and, from the data, only the topics ``mavquad plot`` reads, within the
OFFBOARD segment (vehicle_status.nav_state) +- ``--margin`` seconds, the fast ones thinned to
``--rate`` Hz. The tlog keeps, over the same stretch of PX4's clock, every SET_ATTITUDE_TARGET
(the latency is measured per setpoint), the commands, ACKs, heartbeats and reference records,
and the vehicle's ATTITUDE / ODOMETRY thinned. Byte for byte what the autopilot and the bridge
wrote, only fewer records: ``pyulog`` and ``read_tlog`` read them as the originals.
"""

from __future__ import annotations

import argparse
import struct
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

KEEP_TOPICS = {"vehicle_status": None, "vehicle_local_position": 25.0, "vehicle_attitude": 50.0,
               "vehicle_attitude_setpoint": None, "vehicle_rates_setpoint": None,
               "vehicle_angular_velocity": 50.0, "actuator_outputs": None, "actuator_motors": None,
               "vehicle_land_detected": None}
DROP_INFO = (b"perf_counter_preflight", b"perf_counter_postflight", b"metadata_events")
OFFBOARD_NAV_STATE = 14  # vehicle_status.NAVIGATION_STATE_OFFBOARD


def offboard_window_s(ulog_path: Path) -> tuple[float, float]:
    from mavquad.ulog import read_topics

    vs = read_topics(ulog_path, ["vehicle_status"])["vehicle_status"]
    t, on = vs["timestamp"] * 1e-6, vs["nav_state"] == OFFBOARD_NAV_STATE
    if not on.any():
        raise SystemExit(f"{ulog_path}: no OFFBOARD segment")
    first = int(on.argmax())
    after = first + int((~on[first:]).argmax()) if (~on[first:]).any() else len(t) - 1
    return float(t[first]), float(t[after])


def trim_ulog(src: Path, dst: Path, t0_s: float, t1_s: float, rate: float) -> None:
    b = src.read_bytes()
    out = bytearray(b[:16])
    i = 16
    ids: dict = {}  # msg_id -> (topic, min interval [us] or None)
    last: dict = {}
    while i + 3 <= len(b):
        size, typ = struct.unpack_from("<HB", b, i)
        msg = b[i:i + 3 + size]
        p = msg[3:]
        i += 3 + size
        if len(p) < size:
            break
        typ = chr(typ)
        if typ == "B":
            if any(struct.unpack_from("<3Q", p, 16)):
                raise SystemExit(f"{src}: appended data (flag bits) not supported")
        elif typ == "M" and any(name in p[:80] for name in DROP_INFO):
            continue
        elif typ == "A":
            msg_id, name = struct.unpack_from("<H", p, 1)[0], p[3:].decode()
            if name not in KEEP_TOPICS:
                continue
            hz = KEEP_TOPICS[name] if KEEP_TOPICS[name] is not None else None
            ids[msg_id] = (name, None if hz is None else 1e6 / hz)
        elif typ == "D":
            msg_id, ts = struct.unpack_from("<HQ", p, 0)
            if msg_id not in ids or not t0_s * 1e6 <= ts <= t1_s * 1e6:
                continue
            gap = ids[msg_id][1]
            if gap is not None and ts - last.get(msg_id, -1e18) < gap:
                continue
            last[msg_id] = ts
        out += msg
    dst.write_bytes(bytes(out))


def _raw(rec) -> bytes:
    return struct.pack(">Q", rec.usec) + bytes(rec.packet)


def trim_tlog(src: Path, dst: Path, t0_s: float, t1_s: float, rate: float) -> None:
    """Records of ``src`` whose PX4 time (the ULog's clock, via the alignment) is in the window."""
    from mavquad.overlay import ClockMap
    from mavquad.tlog import iter_tlog_records

    clock = ClockMap.from_tlog(src)
    keep_all = {"SET_ATTITUDE_TARGET", "HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK", "NAMED_VALUE_FLOAT",
                "EXTENDED_SYS_STATE", "SERVO_OUTPUT_RAW", "HOME_POSITION"}
    thinned = {"ATTITUDE": 25.0, "ODOMETRY": 10.0}
    last: dict = {}
    out = bytearray()
    refs_before: dict = {}
    for rec in iter_tlog_records(src):
        mtype = rec.msg.get_type()
        t_px4 = clock.px4_time_s(rec.t_unix_s)
        if mtype == "NAMED_VALUE_FLOAT" and t_px4 < t0_s:
            refs_before[rec.msg.name] = _raw(rec)  # the reference in force when the window opens
            continue
        if not t0_s <= t_px4 <= t1_s:
            continue
        if refs_before:
            for raw in refs_before.values():
                out += raw
            refs_before = {}
        if mtype in thinned:
            if t_px4 - last.get(mtype, -1e9) < 1.0 / thinned[mtype]:
                continue
            last[mtype] = t_px4
        elif mtype not in keep_all:
            continue
        out += _raw(rec)
    dst.write_bytes(bytes(out))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ulog", type=Path)
    ap.add_argument("tlog", type=Path)
    ap.add_argument("stem", type=Path, help="write STEM.ulg and STEM.tlog")
    ap.add_argument("--margin", type=float, default=1.0, help="seconds kept around the OFFBOARD segment")
    ap.add_argument("--rate", type=float, default=25.0)
    args = ap.parse_args(argv)
    t0, t1 = offboard_window_s(args.ulog)
    t0, t1 = t0 - args.margin, t1 + args.margin
    trim_ulog(args.ulog, args.stem.with_suffix(".ulg"), t0, t1, args.rate)
    trim_tlog(args.tlog, args.stem.with_suffix(".tlog"), t0, t1, args.rate)
    for ext in (".ulg", ".tlog"):
        p = args.stem.with_suffix(ext)
        print(f"{p}: {p.stat().st_size / 1024:.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
