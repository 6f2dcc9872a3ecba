"""Soak: hostile input, then lossy links, against a realtime `mavquad sitl` and `mavquad fly --connect`.

Benchmark-style: it prints figures and a table, it asserts nothing about time. Three parts:

1. **Fuzz**: >= 10^5 datagrams into a `mavquad sitl` process's offboard port, from the client's
   own address (so the link's peer stays the client): frames of random message types with random
   field values (NaN, inf, extremes; pymavlink-packed, valid CRC), the same frames with bits
   flipped / cut / extended, MAVLink 1 and foreign-signed frames, and random bytes. Paced so the
   socket buffer does not drop them. Then a normal flight on the same SITL. Reported: the SITL's
   RSS before and after, its own counters, the flight's outcome and final error.
2. **Lossy flights** through tests/faultproxy.py, each on a fresh SITL, seeded: N with 10 % loss
   and 50 ms delay each way, N with 30 % loss each way, against two loss-free references (no
   delay; 50 ms delay only). Tabulated: completed, within 2 cm of the reference's final position,
   handed back with the reason, taken over, tracebacks (must be 0).
   Part ``lockstep`` (not in the default set): the same two lossy conditions, loss only, flown in
   lockstep (`mavquad sitl --lockstep`, `mavquad fly --lockstep`): the ending must not depend on
   the machine's load.
3. **Takeovers**: K flights where a pilot on the GCS port switches to LOITER at t = 3 s: the time
   from the pilot's command to the bridge's last setpoint (target: 1.5 s, every time), and that
   no mode command followed.

    python bench/soak.py [--flights 10] [--takeovers 5] [--fuzz 100000] [--seed 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as _common

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))
os.environ["MAVLINK20"] = "1"

from faultproxy import FaultProxy, Impairment, free_udp_port  # noqa: E402

MISSION = REPO / "missions" / "thesis" / "pid_waypoint.toml"


# ------------------------------------------------------------------------------------------------
# processes
# ------------------------------------------------------------------------------------------------

class Sitl:
    """`python -m sitl` (= `mavquad sitl`) on free loopback ports, realtime."""

    def __init__(self, workdir: Path, remote_port: int, gcs_remote: int | None = None, *extra) -> None:
        self.port = free_udp_port()
        args = [sys.executable, "-m", "sitl", "--offboard-port", str(self.port), "--offboard-remote",
                f"127.0.0.1:{remote_port}", *map(str, extra)]
        if gcs_remote is None:
            args.append("--no-gcs")
        else:
            args += ["--gcs-port", str(free_udp_port()), "--gcs-remote", f"127.0.0.1:{gcs_remote}"]
        self.log = open(workdir / f"sitl-{self.port}.log", "w+")
        self.proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=self.log, text=True)
        self.banner = self.proc.stdout.readline().strip()
        if not self.banner:
            raise RuntimeError(f"the SITL did not start: {self.stderr()}")
        self.tail = ""

    def stderr(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def rss_kb(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        return -1

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.tail = self.proc.stdout.read().strip()
        self.proc.stdout.close()
        self.log.close()
        return self.tail


def fly(url: str, out: Path, *args, mission: Path = MISSION, timeout_s: float = 240.0, on_line=None) -> dict:
    """`mavquad fly MISSION --connect URL --out OUT`; what the user sees, and the final position."""
    cmd = [sys.executable, "-m", "mavquad", "fly", str(mission), "--connect", url, "--out", str(out), *map(str, args)]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    err: list = []

    def read():
        buf = ""
        while True:
            c = proc.stderr.read(1)
            if not c:
                break
            buf += c
            if on_line is not None:
                on_line(buf)
        err.append(buf)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:  # not communicate(): it would read stderr too, and steal from the reader thread
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    stdout = proc.stdout.read()
    proc.stdout.close()
    reader.join(5)
    proc.stderr.close()
    stderr = err[0] if err else ""
    res = {"rc": proc.returncode, "wall_s": time.monotonic() - t0, "stderr": stderr,
           "traceback": "Traceback" in stderr or "Traceback" in stdout}
    try:
        res["summary"] = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        res["summary"] = {}
    res["final_pos"] = _final_position(out / "record.csv")
    return res


def _final_position(path: Path):
    try:
        lines = path.read_text().splitlines()
        head = lines[0].split(",")
        last = lines[-1].split(",")
        return tuple(float(last[head.index(k)]) for k in ("x", "y", "z"))
    except (OSError, ValueError, IndexError):
        return None


# ------------------------------------------------------------------------------------------------
# 1. fuzz
# ------------------------------------------------------------------------------------------------

def _random_value(rng: random.Random, ftype: str):
    if ftype in ("float", "double"):
        return rng.choice([rng.uniform(-1e3, 1e3), math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 0.0, 1e-45])
    if ftype == "char":
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 17)))
    bits = {"int8_t": 8, "uint8_t": 8, "int16_t": 16, "uint16_t": 16, "int32_t": 32, "uint32_t": 32,
            "int64_t": 64, "uint64_t": 64, "uint8_t_mavlink_version": 8}.get(ftype, 8)
    if ftype.startswith("u") or ftype == "uint8_t_mavlink_version":
        return rng.choice([0, (1 << bits) - 1, rng.randrange(1 << bits)])
    return rng.choice([-(1 << (bits - 1)), (1 << (bits - 1)) - 1, rng.randrange(-(1 << (bits - 1)), 1 << (bits - 1))])


#: Commands the SITL implements: a random ARM + TAKEOFF would be a flight, not a fuzz.
IMPLEMENTED = {getattr(_common, f"MAV_CMD_{name}") for name in (
    "COMPONENT_ARM_DISARM", "DO_SET_MODE", "NAV_TAKEOFF", "NAV_LAND", "NAV_RETURN_TO_LAUNCH", "NAV_LOITER_UNLIM",
    "DO_FLIGHTTERMINATION", "DO_REPOSITION", "REQUEST_MESSAGE", "REQUEST_AUTOPILOT_CAPABILITIES",
    "REQUEST_PROTOCOL_VERSION", "GET_HOME_POSITION", "SET_MESSAGE_INTERVAL", "GET_MESSAGE_INTERVAL",
    "PREFLIGHT_REBOOT_SHUTDOWN")}


def random_frame(rng: random.Random, M, classes: list, sysid: int) -> bytes | None:
    """A pymavlink-packed frame of a random message type with random field values."""
    cls = rng.choice(classes)
    args = []
    for name, ftype, n in zip(cls.fieldnames, cls.fieldtypes, cls.array_lengths):
        if n and ftype != "char":
            args.append([_random_value(rng, ftype) for _ in range(n)])
        else:
            args.append(_random_value(rng, ftype))
    try:
        msg = cls(*args)
        if hasattr(msg, "target_system") and rng.random() < 0.5:
            msg.target_system = sysid  # half of them aimed at the vehicle itself
        if getattr(msg, "command", None) in IMPLEMENTED and cls.__name__.startswith("MAVLink_command"):
            msg.command = 31000 + rng.randrange(100)  # an unknown command instead: answered UNSUPPORTED
        if cls.id == M.MAVLINK_MSG_ID_SET_MODE and getattr(msg, "target_system", None) == sysid:
            # a valid mode change is a GCS's right, not a fuzz: a random one leaves the vehicle in
            # POSCTL, where PX4 refuses to arm without sticks (found by this soak: the flight after
            # waited 120 s for "arming refused: TEMPORARILY_REJECTED")
            msg.target_system = (sysid + 1 + rng.randrange(254)) % 256
        mav = M.MAVLink(None, srcSystem=rng.randrange(256), srcComponent=rng.randrange(256))
        mav.seq = rng.randrange(256)
        if rng.random() < 0.1:  # signed with a key the vehicle does not hold
            mav.signing.secret_key = bytes(rng.randrange(256) for _ in range(32))
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = rng.randrange(1 << 40)
        return bytes(msg.pack(mav, force_mavlink1=rng.random() < 0.1))
    except Exception:  # a value the encoder refuses (a too-long char array, an id MAVLink 1 cannot carry)
        return None


def fuzz(sitl: Sitl, client_port: int, n: int, seed: int) -> dict:
    from pymavlink.dialects.v20 import common as M

    rng = random.Random(seed)
    classes = sorted({c for c in M.mavlink_map.values()}, key=lambda c: c.id)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", client_port))  # the client's own address: the SITL's peer does not move
    sock.setblocking(False)
    counts = {"valid_random_fields": 0, "mutated": 0, "garbage": 0}
    sent = 0
    t0 = time.monotonic()
    while sent < n:
        for _ in range(100):
            r = rng.random()
            data = None
            if r < 0.45:
                data = random_frame(rng, M, classes, 1)
                kind = "valid_random_fields"
            elif r < 0.8:
                base = random_frame(rng, M, classes, 1)
                if base:
                    b = bytearray(base)
                    how = rng.random()
                    if how < 0.5:
                        for _ in range(rng.randrange(1, 4)):
                            i = rng.randrange(len(b))
                            b[i] ^= 1 << rng.randrange(8)
                    elif how < 0.75:
                        b = b[:rng.randrange(1, len(b))]
                    else:
                        b += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
                    data = bytes(b)
                kind = "mutated"
            else:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
                kind = "garbage"
            if not data:
                continue
            try:
                sock.sendto(data, ("127.0.0.1", sitl.port))
            except (BlockingIOError, InterruptedError):
                time.sleep(0.005)
                continue
            counts[kind] += 1
            sent += 1
            try:  # read what the SITL answers so our buffer never fills
                while sock.recv(65536):
                    pass
            except (BlockingIOError, InterruptedError, OSError):
                pass
        time.sleep(0.008)  # ~10^4 datagrams/s: the SITL parses them all
    wall = time.monotonic() - t0
    time.sleep(0.5)
    sock.close()
    return {"sent": sent, "by_kind": counts, "wall_s": wall, "rate_per_s": sent / wall}


def _sitl_counters(tail: str) -> str:
    return tail.splitlines()[-1] if tail else ""


def part_fuzz(work: Path, n: int, seed: int) -> dict:
    client = free_udp_port()
    sitl = Sitl(work, client)
    try:
        time.sleep(1.0)
        rss0 = sitl.rss_kb()
        f = fuzz(sitl, client, n, seed)
        rss1 = sitl.rss_kb()
        alive = sitl.proc.poll() is None
        flight = fly(f"udpin:127.0.0.1:{client}", work / "after_fuzz") if alive else None
        rss2 = sitl.rss_kb() if sitl.proc.poll() is None else -1
    finally:
        tail = sitl.stop()
    return {"fuzz": f, "sitl_alive_after_fuzz": alive, "rss_kb_before": rss0, "rss_kb_after_fuzz": rss1,
            "rss_kb_after_flight": rss2, "sitl_counters": _sitl_counters(tail),
            "flight": _brief(flight) if flight else None}


# ------------------------------------------------------------------------------------------------
# 2. lossy flights
# ------------------------------------------------------------------------------------------------

def proxied_flight(work: Path, name: str, up: Impairment, down: Impairment, seed: int) -> dict:
    client = free_udp_port()
    proxy_holder = {}
    vehicle_side = free_udp_port()
    sitl = Sitl(work, vehicle_side)
    proxy = FaultProxy(sitl.port, client, up=up, down=down, seed=seed, vehicle_side_port=vehicle_side).start()
    proxy_holder["p"] = proxy
    try:
        res = fly(f"udpin:127.0.0.1:{client}", work / name)
    finally:
        res_stats = proxy.stats()
        proxy.stop()
        sitl.stop()
    res["proxy"] = res_stats
    return res


def _brief(r: dict) -> dict:
    s = r.get("summary") or {}
    link = s.get("link") or {}
    rtt = link.get("rtt_ms") or {}
    return {"rc": r["rc"], "outcome": s.get("outcome"), "reason": s.get("reason"),
            "hand_back": s.get("hand_back"), "final_error_m": s.get("final_error_m"), "final_pos": r["final_pos"],
            "traceback": r["traceback"], "wall_s": round(r["wall_s"], 1),
            "vehicle_loss": link.get("vehicle_loss"), "rtt_median_ms": rtt.get("median"),
            "max_setpoint_gap_s": link.get("max_setpoint_gap_s"),
            "last_stderr": r["stderr"].strip().splitlines()[-1][-160:] if r["stderr"].strip() else ""}


def _dist(a, b):
    return math.dist(a, b) if a is not None and b is not None else None


def part_lossy(work: Path, flights: int, seed: int) -> dict:
    refs = {
        "loss-free": proxied_flight(work, "ref_clean", Impairment(), Impairment(), seed),
        "delay 50 ms only": proxied_flight(work, "ref_delay", Impairment(delay_s=0.05), Impairment(delay_s=0.05),
                                           seed),
    }
    conditions = {
        "10 % loss + 50 ms": lambda: (Impairment(loss=0.10, delay_s=0.05), Impairment(loss=0.10, delay_s=0.05)),
        "30 % loss": lambda: (Impairment(loss=0.30), Impairment(loss=0.30)),
    }
    runs = {}
    for cname, make in conditions.items():
        runs[cname] = []
        for i in range(flights):
            up, down = make()
            r = proxied_flight(work, f"{cname.split()[0]}pct_{i}", up, down, seed * 1000 + i)
            b = _brief(r)
            b["from_loss_free_m"] = _dist(b["final_pos"], refs["loss-free"]["final_pos"])
            b["from_delay_only_m"] = _dist(b["final_pos"], refs["delay 50 ms only"]["final_pos"])
            runs[cname].append(b)
            print(f"  {cname:18s} #{i}: rc {b['rc']} {b['outcome']}  final error {b['final_error_m']}  "
                  f"from loss-free {b['from_loss_free_m']}  {b['reason'] or ''}", flush=True)
    return {"references": {k: _brief(v) for k, v in refs.items()}, "runs": runs}


def lockstep_flight(work: Path, name: str, loss: float, seed: int) -> dict:
    """One lossy flight in lockstep: `mavquad sitl --lockstep` and `mavquad fly --lockstep` through
    the proxy (loss only: a delay in lockstep only slows each step)."""
    client, vehicle_side = free_udp_port(), free_udp_port()
    sitl = Sitl(work, vehicle_side, None, "--lockstep", "--lockstep-idle-step-ms", 20, "--ready-delay", 0)
    proxy = FaultProxy(sitl.port, client, up=Impairment(loss=loss), down=Impairment(loss=loss), seed=seed,
                       vehicle_side_port=vehicle_side).start()
    try:
        res = fly(f"udpin:127.0.0.1:{client}", work / name, "--lockstep")
    finally:
        res_stats = proxy.stats()
        proxy.stop()
        sitl.stop()
    res["proxy"] = res_stats
    return res


def part_lockstep(work: Path, flights: int, seed: int) -> dict:
    runs = {}
    for loss in (0.10, 0.30):
        cname = f"lockstep {loss * 100:.0f} % loss"
        runs[cname] = []
        for i in range(flights):
            b = _brief(lockstep_flight(work, f"ls{loss * 100:.0f}pct_{i}", loss, seed * 1000 + i))
            b["from_loss_free_m"] = b["from_delay_only_m"] = None
            runs[cname].append(b)
            print(f"  {cname:22s} #{i}: rc {b['rc']} {b['outcome']}  final error {b['final_error_m']}  "
                  f"{b['reason'] or ''}  ({b['wall_s']} s)", flush=True)
    return {"references": {}, "runs": runs}


# ------------------------------------------------------------------------------------------------
# 3. takeovers
# ------------------------------------------------------------------------------------------------

def takeover_flight(work: Path, i: int) -> dict:
    from conftest import MavClient  # tests/conftest.py: the pilot's pymavlink client

    client, gcs = free_udp_port(), free_udp_port()
    sitl = Sitl(work, client, gcs)
    pilot = MavClient(f"udpin:127.0.0.1:{gcs}", target_system=1)
    state: dict = {}
    try:
        pilot.wait_heartbeat(timeout=20)

        def act():
            try:
                act_once()
            except (AssertionError, OSError) as e:  # the flight ended first: reported as "pilot did not act"
                state["actor_error"] = repr(e)

        def act_once():
            pilot.wait_mode("OFFBOARD", timeout=120)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not state.get("done"):  # until the progress line shows t >= 3 s
                times = re.findall(r"t = +([0-9.]+) /", state.get("err", "")[-2000:])
                if times and float(times[-1]) >= 3.0:
                    break
                pilot.poll(0.05)
            if state.get("done"):
                return  # the flight ended before the pilot could act: reported as "not acted"
            m = pilot.mavlink
            pilot.send_heartbeat()
            state["t_takeover"] = time.time()
            ack = pilot.command(m.MAV_CMD_DO_SET_MODE, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                                | m.MAV_MODE_FLAG_SAFETY_ARMED, 4, 3)
            state["ack"] = None if ack is None else ack.result

        actor = threading.Thread(target=act, daemon=True)
        actor.start()
        r = fly(f"udpin:127.0.0.1:{client}", work / f"takeover_{i}", on_line=lambda buf: state.__setitem__("err", buf))
        state["done"] = True
        actor.join(70)
        pilot.poll(1.0)
        mode_after = pilot.flightmode() if pilot.heartbeat else None
    finally:
        pilot.close()
        sitl.stop()
    from mavquad.tlog import read_tlog

    tl = work / f"takeover_{i}" / "flight.tlog"
    t0 = state.get("t_takeover")
    last_sp = max((t for t, m in read_tlog(tl, types="SET_ATTITUDE_TARGET") if m.get_srcSystem() == 245), default=None)
    cmds = [m.command for t, m in read_tlog(tl, types={"COMMAND_LONG", "COMMAND_INT"})
            if m.get_srcSystem() == 245 and t0 is not None and t > t0]
    b = _brief(r)
    b.update(ack=state.get("ack"), stopped_after_s=(last_sp - t0) if (last_sp and t0) else None,
             mode_commands_after=[c for c in cmds if c in (_common.MAV_CMD_DO_SET_MODE, _common.MAV_CMD_NAV_LAND)], mode_after=mode_after)
    return b


# ------------------------------------------------------------------------------------------------

def _table(lossy: dict) -> str:
    rows = ["| condition | flights | completed | within 2 cm of loss-free | within 2 cm of delay-only | "
            "handed back (reason) | taken over | tracebacks | final error [m] |", "|---" * 9 + "|"]
    for cname, runs in lossy["runs"].items():
        done = [r for r in runs if r["outcome"] == "completed"]
        near = [r for r in runs if r["from_loss_free_m"] is not None and r["from_loss_free_m"] <= 0.02]
        near_d = [r for r in runs if r["from_delay_only_m"] is not None and r["from_delay_only_m"] <= 0.02]
        back = [r for r in runs if r["outcome"] == "aborted"]
        taken = [r for r in runs if r["outcome"] == "taken_over"]
        tbs = sum(r["traceback"] for r in runs)
        errs = [r["final_error_m"] for r in runs if r["final_error_m"] is not None]
        reasons = sorted({(r["reason"] or "")[:70] for r in back + taken})
        rows.append(f"| {cname} | {len(runs)} | {len(done)} | {len(near)} | {len(near_d)} | "
                    f"{len(back)} {reasons if reasons else ''} | {len(taken)} | {tbs} | "
                    + (f"{min(errs):.4f}–{max(errs):.4f}" if errs else "n/a") + " |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=10, help="lossy flights per condition (default 10)")
    ap.add_argument("--takeovers", type=int, default=5, help="pilot takeovers (default 5)")
    ap.add_argument("--fuzz", type=int, default=100_000, help="fuzzed datagrams (default 100000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--parts", default="fuzz,lossy,takeover", help="any of fuzz,lossy,lockstep,takeover")
    ap.add_argument("--json", type=Path, default=None, help="write every figure here")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    result: dict = {"seed": args.seed}
    with tempfile.TemporaryDirectory(prefix="mavquad-soak-") as d:
        work = Path(d)
        if "fuzz" in parts:
            print(f"fuzz: {args.fuzz} datagrams into a mavquad sitl process, then a normal flight", flush=True)
            fz = part_fuzz(work, args.fuzz, args.seed)
            result["fuzz"] = fz
            f = fz["fuzz"]
            print(f"  sent {f['sent']} ({f['by_kind']}) in {f['wall_s']:.1f} s ({f['rate_per_s']:.0f}/s); "
                  f"SITL alive: {fz['sitl_alive_after_fuzz']}; RSS {fz['rss_kb_before'] / 1024:.0f} -> "
                  f"{fz['rss_kb_after_fuzz'] / 1024:.0f} MB (after the flight {fz['rss_kb_after_flight'] / 1024:.0f} MB)")
            print(f"  SITL: {fz['sitl_counters']}")
            print(f"  flight after the fuzz: {fz['flight']}", flush=True)
        if "lossy" in parts:
            print(f"lossy flights: {args.flights} per condition, pid_waypoint (15 s) through the fault proxy",
                  flush=True)
            lossy = part_lossy(work, args.flights, args.seed)
            result["lossy"] = lossy
            for k, v in lossy["references"].items():
                print(f"  reference {k}: {v}")
            print(_table(lossy), flush=True)
        if "lockstep" in parts:
            print(f"lockstep lossy flights: {args.flights} per condition, pid_waypoint through the fault proxy, "
                  "`mavquad sitl --lockstep` / `mavquad fly --lockstep`", flush=True)
            ls = part_lockstep(work, args.flights, args.seed)
            result["lockstep"] = ls
            print(_table(ls), flush=True)
        if "takeover" in parts:
            print(f"takeovers: {args.takeovers} pilot switches to LOITER at t = 3 s", flush=True)
            tk = [takeover_flight(work, i) for i in range(args.takeovers)]
            result["takeovers"] = tk
            for b in tk:
                print(f"  rc {b['rc']} {b['outcome']}: stopped {b['stopped_after_s']} s after the pilot; mode "
                      f"commands after: {b['mode_commands_after']}; vehicle then in {b['mode_after']}; "
                      f"traceback {b['traceback']}", flush=True)
            stops = [b["stopped_after_s"] for b in tk if b["stopped_after_s"] is not None]
            ok = sum(1 for b in tk if b["rc"] == 3 and b["stopped_after_s"] is not None
                     and b["stopped_after_s"] <= 1.5 and not b["mode_commands_after"])
            print(f"  noticed within 1.5 s and not overridden: {ok} of {len(tk)}; stop delay "
                  + (f"{min(stops):.3f}–{max(stops):.3f} s" if stops else "n/a"), flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
