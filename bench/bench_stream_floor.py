"""Benchmark: what a 250 Hz offboard loop in Python costs before the bridge does anything of its own.

Issue 25 asks for the bridge's CPU while it streams 250 Hz setpoints to stay under 10 % of one
core against a realtime ``mavquad sitl``. This prints the floor under that figure, layer by
layer, each measured in a process of its own (user + system CPU over the wall time, as
summary.json's ``link.bridge_cpu``) while a sender process streams what PX4's onboard link sends
a bridge that asked for ODOMETRY at 250 Hz (the mix measured in a ``--connect`` flight's tlog
against ``mavquad sitl``, ~650 messages a second, one message a datagram as PX4 sends them):

1. ``sleep``: wake at each 4 ms tick, nothing else;
2. ``recv``: and read every datagram that came (until EAGAIN), bytes only;
3. ``pymavlink``: and decode each with pymavlink's ``MAVLink.decode``, then pack and send one
   SET_ATTITUDE_TARGET a tick (the rule: pymavlink for every byte on the wire);
4. ``link``: mavquad's own link instead: ``Connection.poll`` (decode of what is read, the
   telemetry, link quality, the tlog of every frame) and ``Connection.send`` of the setpoint;
   ``link-notlog``: the same without a tlog (the log's share).

The rest of the bridge's figure (the controller, the safety watch, the State, the record) comes
on top of layer 4. Figures vary by ±20 % between runs on this VM: compare layers of one run.

    python bench/bench_stream_floor.py [--seconds 15] [--rounds 2] [--trimmed]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RATE_HZ = 250.0

#: PX4's onboard link to a bridge asking ODOMETRY at 250 Hz (built-in SITL, messages a second)
MIX_HZ = {
    "ODOMETRY": 250, "ATTITUDE": 100, "GLOBAL_POSITION_INT": 50, "HIGHRES_IMU": 50, "HIL_STATE_QUATERNION": 50,
    "ATTITUDE_QUATERNION": 50, "LOCAL_POSITION_NED": 30, "ATTITUDE_TARGET": 10, "ALTITUDE": 10,
    "POSITION_TARGET_LOCAL_NED": 10, "VFR_HUD": 10, "SERVO_OUTPUT_RAW": 10, "GPS_RAW_INT": 8,
    "EXTENDED_SYS_STATE": 5, "SYS_STATUS": 5, "HEARTBEAT": 1,
}
#: ``--trimmed``: only what the bridge reads while it streams (ODOMETRY at the control rate
#: carries the state; the truth; the IMU for a controller needing acceleration; the motors; the
#: landed state, health and mode): what asking PX4 to switch the rest off would leave
TRIMMED = ("ODOMETRY", "HIGHRES_IMU", "HIL_STATE_QUATERNION", "SERVO_OUTPUT_RAW", "EXTENDED_SYS_STATE",
           "SYS_STATUS", "HEARTBEAT")

SENDER = r'''
import ast, os, sys, time, socket
os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink
port, seconds = int(sys.argv[1]), float(sys.argv[2])
mix = ast.literal_eval(sys.argv[3])
mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
def frame(name):
    cls = getattr(mavlink, "MAVLink_" + name.lower() + "_message")
    args = []
    for f, t in zip(cls.fieldnames, cls.fieldtypes):
        n = cls.array_lengths[cls.ordered_fieldnames.index(f)]
        v = 0.0 if t in ("float", "double") else 0
        if f == "q" or (n and t == "float"):
            v = [1.0] + [0.0] * (n - 1)
        elif n:
            v = [0] * n
        args.append(v)
    m = cls(*args)
    if name == "ODOMETRY":
        m.frame_id = m.child_frame_id = 1
        m.q = [1.0, 0.0, 0.0, 0.0]
    if name == "HEARTBEAT":
        m.autopilot, m.type, m.base_mode = 12, 2, 128 | 1
    return m
msgs = {n: frame(n) for n in mix}
sched = sorted((k / hz, n) for n, hz in mix.items() for k in range(int(hz * seconds)))
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
t0 = time.monotonic()
for t, n in sched:
    d = t0 + t - time.monotonic()
    if d > 0:
        time.sleep(d)
    m = msgs[n]
    if hasattr(m, "time_usec"):
        m.time_usec = int(t * 1e6)
    if hasattr(m, "time_boot_ms"):
        m.time_boot_ms = int(t * 1e3)
    s.sendto(m.pack(mav), ("127.0.0.1", port))
'''

RECEIVER = r'''
import os, sys, time, socket
os.environ["MAVLINK20"] = "1"
layer, port, seconds, tlog_dir = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
sys.path.insert(0, sys.argv[5])
from pymavlink.dialects.v20 import common as mavlink
period = 1.0 / %(rate)r
if layer.startswith("link"):
    from mavquad.link.connection import Connection
    from mavquad.tlog import TlogWriter
    tlog = None if layer == "link-notlog" else TlogWriter(os.path.join(tlog_dir, "floor.tlog"))
    link = Connection(f"udpin:127.0.0.1:{port}", tlog=tlog)
    mav = link.mav
else:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.setblocking(False)
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)
    mav.robust_parsing = True
peer = None
sat = None
received = 0
def tick():
    global peer, sat, received
    if layer == "sleep":
        return
    if layer.startswith("link"):
        received += len(link.poll(0.0))
        if link.telemetry.heartbeats:
            if sat is None:
                sat = mav.set_attitude_target_encode(0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5)
            sat.time_boot_ms = link.telemetry.time_boot_ms & 0xFFFFFFFF
            sat.thrust = 0.5
            link.send(sat)
        return
    while True:
        try:
            data, peer = sock.recvfrom(65535)
        except BlockingIOError:
            break
        received += 1
        if layer == "pymavlink":
            mav.decode(bytearray(data))
    if layer == "pymavlink" and peer is not None:
        sat = mav.set_attitude_target_encode(0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.5)
        sock.sendto(sat.pack(mav), peer)
# from one second after the first message on, measure
end_warm = None
nxt = time.monotonic()
measuring = False
while True:
    now = time.monotonic()
    if end_warm is None and (received or layer == "sleep"):
        end_warm = now + 1.0
    if not measuring and end_warm is not None and now >= end_warm:
        measuring, cpu0, wall0, n0 = True, time.process_time(), now, received
    if measuring and now - wall0 >= seconds:
        break
    tick()
    nxt += period
    d = nxt - time.monotonic()
    if d > 0:
        time.sleep(d)
    elif d < -period:
        nxt = time.monotonic()
cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
print(f"{100.0 * cpu / wall:.2f} {(received - n0) / wall:.0f}")
''' % {"rate": RATE_HZ}


def run_layer(layer: str, port: int, seconds: float, tmp: str, mix: dict = MIX_HZ) -> tuple[float, float]:
    py = sys.executable
    rx = subprocess.Popen([py, "-c", RECEIVER, layer, str(port), str(seconds), tmp, str(REPO)],
                          stdout=subprocess.PIPE, text=True)
    # the receiver binds (after importing mavquad, for the link layers) before the sender starts;
    # its measurement starts a second after the first message
    time.sleep(1.5 if layer.startswith("link") else 0.5)
    tx = subprocess.Popen([py, "-c", SENDER, str(port), str(seconds + 5.0), repr(mix)])
    out, _ = rx.communicate(timeout=seconds + 60)
    tx.kill()
    tx.wait()
    if rx.returncode != 0:
        raise SystemExit(f"layer {layer}: the receiver failed (exit {rx.returncode})")
    percent, rate = out.split()
    return float(percent), float(rate)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="measured time per layer (default 15)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds of all the layers, alternating (default 2)")
    ap.add_argument("--trimmed", action="store_true",
                    help="stream only what the bridge reads while it streams (TRIMMED), not PX4's onboard set")
    args = ap.parse_args()
    mix = {k: v for k, v in MIX_HZ.items() if k in TRIMMED} if args.trimmed else MIX_HZ
    print(f"stream: {sum(mix.values())} messages/s ({', '.join(f'{k} {v}' for k, v in mix.items())}); "
          f"ticks at {RATE_HZ:g} Hz; load {os.getloadavg()[0]:.1f}")
    layers = ("sleep", "recv", "pymavlink", "link", "link-notlog")
    results = {k: [] for k in layers}
    with tempfile.TemporaryDirectory(prefix="mavquad-floor-") as tmp:
        port = 14900
        for _ in range(args.rounds):
            for layer in layers:
                port += 1
                results[layer].append(run_layer(layer, port, args.seconds, tmp, mix))
    print(f"{'layer':12s} {'CPU [% of a core] per round':34s} {'median':>7s} {'messages/s read':>16s}")
    for layer in layers:
        cpus = sorted(p for p, _ in results[layer])
        listed = ", ".join(f"{p:.2f}" for p, _ in results[layer])
        print(f"{layer:12s} {listed:34s} {cpus[len(cpus) // 2]:7.2f} {results[layer][-1][1]:16.0f}")


if __name__ == "__main__":
    main()
