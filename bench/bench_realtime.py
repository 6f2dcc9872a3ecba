"""Benchmark: the realtime 250 Hz setpoint stream against a separate `mavquad sitl`.

The SITL runs as its own process (realtime clock), instrumented to note when each
SET_ATTITUDE_TARGET arrives and when the autopilot first runs with it (its 250 Hz control
tick). The client is mavquad's offboard API flying the PID at 250 Hz on the wall clock (a
hold after takeoff). Printed: the stream's period error (p50 / p99 / max, target p99 < 1 ms)
and the time from sending a setpoint to the vehicle applying it (target: within one control
period, 4 ms). Every setpoint is matched to its arrival (in order, by MAVLink sequence number).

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
from sitl.mavlink.main import SitlServer, SitlConfig, px4_links
from sitl.vehicle import SitlVehicle
out, seconds = sys.argv[1], float(sys.argv[2])
vehicle = SitlVehicle()
server = SitlServer(vehicle, SitlConfig(links=px4_links(%d, gcs=False), system_id=%d))
received = []  # (MAVLink seq, wall time received, control tick count then), in arrival order
ticks = []     # (control tick count, wall time it ran), every tick
original_on = server._on_set_attitude_target
k = vehicle.control_period_steps
def on_sat(link, msg):
    received.append((msg.get_seq(), time.time(), vehicle.steps // k))
    original_on(link, msg)
import sitl.mavlink.receiver as s
s._HANDLERS["SET_ATTITUDE_TARGET"] = lambda srv, link, msg: on_sat(link, msg)
original_step = server._step
def step(t):
    before = vehicle.steps // k
    original_step(t)
    if vehicle.steps // k > before:
        ticks.append((vehicle.steps // k, time.time()))
server._step = step
server.start()
time.sleep(seconds)
server.stop()
json.dump({"received": received, "ticks": ticks}, open(out, "w"))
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
        sent = []  # (MAVLink seq, wall time sent) of every SET_ATTITUDE_TARGET
        try:
            ob = Offboard(f"udpin:127.0.0.1:{14540 + INSTANCE}", rate_hz=250.0)
            with ob:
                ob.arm()
                ob.takeoff(2.5)
                original_send = ob.link.send

                def send(msg):
                    original_send(msg)
                    if msg.get_type() == "SET_ATTITUDE_TARGET":
                        sent.append((msg.get_seq(), time.time()))

                ob.link.send = send
                ob.start(PIDController(THESIS_QUADROTOR, thrust_max_N=THESIS_QUADROTOR.thrust_max_N))
                ob.run(ob._hold_ref, args.seconds)
                ob.link.send = original_send
                ob.hold()
        finally:
            proc.wait(args.seconds + 60)
        sitl = json.load(open(out))
    times = np.array([t for _, t in sent])
    period_err_ms = np.abs(np.diff(times) - 1 / 250.0) * 1e3
    # Pair every send with its arrival: both sides log in order (UDP on the loopback keeps it),
    # the 8-bit MAVLink sequence number must agree, and the arrival must come within 0.5 s
    # after the send (a number comes back every 256 packets, about 1 s): a setpoint that never
    # arrived is counted as lost instead of being paired with a later namesake.
    rx = sitl["received"]
    tick_count = np.array([c for c, _ in sitl["ticks"]])
    tick_wall = np.array([w for _, w in sitl["ticks"]])
    lat_rx, lat_apply = [], []
    lost = 0
    j = 0
    for seq, t_send in sent:
        while j < len(rx) and rx[j][1] < t_send - 0.001:
            j += 1  # arrivals from before this send (earlier setpoints that were not matched)
        k = j
        while k < len(rx) and rx[k][1] <= t_send + 0.5 and rx[k][0] != seq:
            k += 1
        if k == len(rx) or rx[k][0] != seq or rx[k][1] > t_send + 0.5:
            lost += 1
            continue
        _, t_rx, tick_then = rx[k]
        lat_rx.append(t_rx - t_send)
        i = np.searchsorted(tick_count, tick_then, side="right")  # the first control tick after it came
        if i < len(tick_count):
            lat_apply.append(tick_wall[i] - t_send)
        j = k + 1
    def pct(a, q):
        return float(np.percentile(a, q)) if len(a) else float("nan")
    print(f"250 Hz stream, {len(times)} setpoints over {times[-1] - times[0]:.1f} s: period error p50 "
          f"{pct(period_err_ms, 50):.3f} ms, p99 {pct(period_err_ms, 99):.3f} ms, max {period_err_ms.max():.3f} ms "
          f"(target p99 < 1 ms)")
    lat_rx_ms, lat_ap_ms = np.array(lat_rx) * 1e3, np.array(lat_apply) * 1e3
    print(f"send -> SITL receives ({len(lat_rx)} of {len(sent)} matched, {lost} not received): p50 {pct(lat_rx_ms, 50):.3f} ms, "
          f"p99 {pct(lat_rx_ms, 99):.3f} ms, max {lat_rx_ms.max() if len(lat_rx_ms) else float('nan'):.3f} ms")
    within = float(np.mean(lat_ap_ms <= 4.0)) * 100 if len(lat_ap_ms) else float("nan")
    print(f"send -> autopilot applies it (its next 250 Hz tick): p50 {pct(lat_ap_ms, 50):.3f} ms, "
          f"p99 {pct(lat_ap_ms, 99):.3f} ms, max {lat_ap_ms.max() if len(lat_ap_ms) else float('nan'):.3f} ms; "
          f"{within:.2f} % within one 4 ms period (target: within one period)")

if __name__ == "__main__":
    main()
