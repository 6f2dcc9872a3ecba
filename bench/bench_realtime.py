"""Benchmark: the realtime 250 Hz setpoint stream against a separate `mavquad sitl`.

The SITL runs as its own process (realtime clock), instrumented to note when each
SET_ATTITUDE_TARGET arrives and when the autopilot first runs with it (its 250 Hz control
tick). The client is mavquad's offboard API flying the PID at 250 Hz on the wall clock (a
hold after takeoff). Printed: the stream's period error (p50 / p99 / max, target p99 < 1 ms)
and the time from sending a setpoint to the vehicle applying it (target: within one control
period, 4 ms). Messages are matched by their MAVLink sequence number.

    python bench/bench_realtime.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
INSTANCE = 15

SITL_SCRIPT = r'''
import json, sys, time
from sitl.server import SitlServer, SitlConfig, px4_links
from sitl.sim import SitlVehicle
out, seconds = sys.argv[1], float(sys.argv[2])
vehicle = SitlVehicle()
server = SitlServer(vehicle, SitlConfig(links=px4_links(%d, gcs=False), system_id=%d))
received = {}   # seq -> (wall time received, control tick count then)
applied = {}    # seq -> wall time of the first control tick after it arrived
original_on = server._on_set_attitude_target
def on_sat(link, msg):
    received[msg.get_seq()] = (time.time(), vehicle.steps)
    applied.pop(msg.get_seq(), None)  # sequence numbers wrap at 256: keep the latest use
    original_on(link, msg)
import sitl.server as s
s._HANDLERS["SET_ATTITUDE_TARGET"] = lambda srv, link, msg: on_sat(link, msg)
original_step = server._step
def step(t):
    original_step(t)
    now = time.time()
    for seq, (t_rx, steps) in list(received.items()):
        if seq not in applied and vehicle.steps // vehicle.control_period_steps > steps // vehicle.control_period_steps:
            applied[seq] = now
server._step = step
server.start()
time.sleep(seconds)
server.stop()
json.dump({"received": {k: v[0] for k, v in received.items()}, "applied": applied}, open(out, "w"))
''' % (INSTANCE, 1 + INSTANCE)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="offboard streaming time (default 20)")
    args = ap.parse_args()
    from mavquad.control.pid import PIDController
    from mavquad.offboard import Offboard
    from mavquad.vehicle import THESIS_QUADROTOR

    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "sitl.json"
        proc = subprocess.Popen([sys.executable, "-c", SITL_SCRIPT, str(out), str(args.seconds + 25)], cwd=REPO)
        sent = {}  # seq -> send time of its latest use
        order = []  # (send time, seq)
        try:
            ob = Offboard(f"udpin:127.0.0.1:{14540 + INSTANCE}", rate_hz=250.0)
            with ob:
                ob.arm()
                ob.takeoff(2.5)
                original_send = ob.link.send

                def send(msg):
                    original_send(msg)
                    if msg.get_type() == "SET_ATTITUDE_TARGET":
                        now = time.time()
                        sent[msg.get_seq()] = now
                        order.append(now)

                ob.link.send = send
                ob.start(PIDController(THESIS_QUADROTOR, thrust_max_N=THESIS_QUADROTOR.thrust_max_N))
                ob.run(ob._hold_ref, args.seconds)
                ob.link.send = original_send
                ob.hold()
        finally:
            proc.wait(args.seconds + 60)
        sitl = json.load(open(out))
    times = np.array(order)
    period_err_ms = np.abs(np.diff(times) - 1 / 250.0) * 1e3
    rx = {int(k): v for k, v in sitl["received"].items()}
    app = {int(k): v for k, v in sitl["applied"].items()}
    # MAVLink sequence numbers wrap at 256: both sides keep each number's latest use, so the
    # last 0.8 s of sends (200 setpoints, all numbers distinct) match one to one.
    lat_rx, lat_apply = [], []
    last = [s for s, t in sent.items() if t > times[-1] - 0.8]
    for s in last:
        if s in rx and rx[s] >= sent[s] - 0.001:
            lat_rx.append(rx[s] - sent[s])
            if s in app:
                lat_apply.append(app[s] - sent[s])
    def pct(a, q):
        return float(np.percentile(a, q)) if len(a) else float("nan")
    print(f"250 Hz stream, {len(times)} setpoints over {times[-1] - times[0]:.1f} s: period error p50 "
          f"{pct(period_err_ms, 50):.3f} ms, p99 {pct(period_err_ms, 99):.3f} ms, max {period_err_ms.max():.3f} ms "
          f"(target p99 < 1 ms)")
    lat_rx_ms, lat_ap_ms = np.array(lat_rx) * 1e3, np.array(lat_apply) * 1e3
    print(f"send -> SITL receives (last {len(lat_rx)} matched): p50 {pct(lat_rx_ms, 50):.3f} ms, "
          f"p99 {pct(lat_rx_ms, 99):.3f} ms")
    print(f"send -> autopilot applies it: p50 {pct(lat_ap_ms, 50):.3f} ms, p99 {pct(lat_ap_ms, 99):.3f} ms, "
          f"max {lat_ap_ms.max() if len(lat_ap_ms) else float('nan'):.3f} ms (target within one 4 ms period)")


if __name__ == "__main__":
    main()
