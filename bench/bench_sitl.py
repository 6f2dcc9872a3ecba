"""Benchmark: how much faster than real time the built-in SITL flies over MAVLink.

Lockstep (the issue's target: a 60 s flight at least 20x faster than real time): the SITL
runs as its own process (``python -m sitl --lockstep``, as the bridge will start it); a
pymavlink client plays the bridge: it streams one SET_POSITION_TARGET_LOCAL_NED per 4 ms
step and waits for the step's ODOMETRY before the next, arms, takes off, switches to
OFFBOARD, flies a square for the rest of the flight and lands. The figure printed is
simulated seconds per wall-clock second for the whole flight, MAVLink both ways included.

Also measured in the same run: the vehicle alone (physics + PX4-like autopilot, no MAVLink)
and the realtime clock at a high ``--speedup`` (the speed the SITL sustains on this machine).

Four lockstep runs: setpoints at 250 Hz (4 ms steps, the bridge's default rate) and at
100 Hz (``--lockstep-step-ms 10``), each with PX4's onboard streams at their default rates
and with every stream but the per-step ODOMETRY switched off (SET_MESSAGE_INTERVAL -1, what
a bridge that reads its state from ODOMETRY does).

    python bench/bench_sitl.py            # 60 s flight
    python bench/bench_sitl.py --quick    # 20 s flight
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

MASK_POSITION = 0x9F8  # position + yaw (MAVSDK's set_position_ned)
ACCEPTED = mavutil.mavlink.MAV_RESULT_ACCEPTED
PX4_MAIN_MODE_OFFBOARD = mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD
INSTANCE = 11


def _decode(mav, data: bytes):
    """One whole packet through pymavlink's decode(), else its byte-wise parser (as the SITL)."""
    if mav.buf_len() == 0:
        try:
            return [mav.decode(bytearray(data))]
        except Exception:
            pass
    return mav.parse_buffer(data) or []


class _Conn:
    """A bare UDP endpoint with a pymavlink codec: bind, reply to whoever talks to us.

    (pymavlink's ``recv_match`` costs far more per message than the SITL's whole step; the
    bridge reads its socket the same way.)
    """

    def __init__(self, port: int) -> None:
        import socket

        from pymavlink.dialects.v20 import common as mavlink

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.peer = None
        self.mav = mavlink.MAVLink(self, 245, 190)
        self.mav.robust_parsing = True
        self.pending = []

    def write(self, buf: bytes) -> None:
        if self.peer is not None:
            self.sock.sendto(buf, self.peer)

    def recv_match(self, blocking=True, timeout=5.0):
        """Busy-polls (see SitlServer._serve_lockstep: a blocking wake-up costs more than a step)."""
        deadline = time.monotonic() + timeout
        while not self.pending:
            try:
                data, self.peer = self.sock.recvfrom(65535)
            except BlockingIOError:
                if time.monotonic() > deadline:
                    return None
                continue
            self.pending.extend(_decode(self.mav, data))
        return self.pending.pop(0)

    def wait_heartbeat(self, timeout=10.0):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            m = self.recv_match()
            if m is not None and m.get_type() == "HEARTBEAT":
                return m
        return None


class _LoopbackConn(_Conn):
    """The same client over the embedded SITL's in-process loopback link (no socket)."""

    def __init__(self, loopback) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        self.loop = loopback
        self.mav = mavlink.MAVLink(self, 245, 190)
        self.mav.robust_parsing = True
        self.pending = []

    def write(self, buf: bytes) -> None:
        self.loop.send(buf)

    def recv_match(self, blocking=True, timeout=5.0):
        if not self.pending:
            data = self.loop.recv()
            if not data:
                return None
            self.pending.extend(_decode(self.mav, data))
        return self.pending.pop(0) if self.pending else None


class LockstepClient:
    """The bridge's side of lockstep: one setpoint per step, then wait for the step's ODOMETRY."""

    def __init__(self, port: int, step_ms: int = 4, loopback=None) -> None:
        self.conn = _Conn(port) if loopback is None else _LoopbackConn(loopback)
        self.step_ms = step_ms
        self.t_ms = 0
        self.setpoint = (0.0, 0.0, 0.0, 0.0)
        self.last = {}
        self.target = 1

    def wait_heartbeat(self, timeout_s: float = 10.0) -> None:
        hb = self.conn.wait_heartbeat(timeout=timeout_s)
        if hb is None:
            raise RuntimeError("no heartbeat from the SITL")
        self.target = hb.get_srcSystem()

    def step(self) -> None:
        n, e, d, yaw = self.setpoint
        self.conn.mav.set_position_target_local_ned_send(self.t_ms, self.target, 1, 1, MASK_POSITION, n, e, d,
                                                         0, 0, 0, 0, 0, 0, yaw, 0)
        target = self.t_ms + self.step_ms
        deadline = time.monotonic() + 5.0
        while True:
            m = self.conn.recv_match(blocking=True, timeout=5.0)
            if m is None or time.monotonic() > deadline:
                raise RuntimeError(f"the SITL stopped stepping at t = {self.t_ms} ms")
            self.last[m.get_type()] = m
            if m.get_type() == "ODOMETRY" and m.time_usec >= target * 1000:
                self.t_ms = m.time_usec // 1000
                return

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [math.nan] * (7 - len(params))
        self.last.pop("COMMAND_ACK", None)
        self.conn.mav.command_long_send(self.target, 1, cmd, 0, *p)
        for _ in range(50):
            self.step()
            ack = self.last.get("COMMAND_ACK")
            if ack is not None and ack.command == cmd:
                return ack.result
        raise RuntimeError(f"no ACK for command {cmd}")

    def mode(self) -> str:
        hb = self.last.get("HEARTBEAT")
        return mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode) if hb else "?"


TRIMMED_STREAMS = tuple(getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name}") for name in (
    "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "HIGHRES_IMU", "ALTITUDE",
    "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "EXTENDED_SYS_STATE", "SYS_STATUS", "BATTERY_STATUS",
    "HOME_POSITION", "SYSTEM_TIME", "VFR_HUD", "GPS_RAW_INT"))


def _fly(c: "LockstepClient", duration_s: float, trim_streams: bool) -> dict:
    """Arm, OFFBOARD, a square at 2.5 m for ``duration_s``; the wall time of it all."""
    wall0 = time.perf_counter()
    c.setpoint = (0.0, 0.0, -2.5, 0.0)
    for _ in range(10):
        c.step()
    if trim_streams:
        # The bridge needs only the per-step ODOMETRY, HEARTBEAT and ACKs: switch the rest off.
        for msg_id in TRIMMED_STREAMS:
            assert c.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1) == ACCEPTED, \
                f"SET_MESSAGE_INTERVAL {msg_id} refused"
    assert c.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED, "arm refused"
    base_mode = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert c.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, base_mode, PX4_MAIN_MODE_OFFBOARD, 0) == ACCEPTED, "offboard refused"
    square = [(0.0, 0.0), (3.0, 0.0), (3.0, 3.0), (0.0, 3.0)]
    steps = int(duration_s * 1000 / c.step_ms)
    for k in range(steps):
        n, e = square[(k * c.step_ms // 5000) % 4]
        c.setpoint = (n, e, -2.5, 0.0)
        c.step()
    wall = time.perf_counter() - wall0
    pos = c.last.get("ODOMETRY")
    sim_s = c.t_ms / 1000.0
    return dict(sim_s=sim_s, wall_s=wall, ratio=sim_s / wall, mode=c.mode(),
                final_position_ned=(round(pos.x, 2), round(pos.y, 2), round(pos.z, 2)) if pos else None)


def fly_lockstep_embedded(duration_s: float, trim_streams: bool = False, step_ms: int = 4) -> dict:
    """The embedded SITL in this process, over its loopback link: no socket, no second process."""
    from sitl.mavlink.main import SitlConfig, SitlServer
    from sitl.vehicle import SitlVehicle

    # ready at once: the readiness delay (5 s of idle steps) is not what this measures
    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep", lockstep_step_s=step_ms / 1000.0,
                                               ready_delay_s=0.0))
    c = LockstepClient(0, step_ms, loopback=srv.open_loopback())
    c.wait_heartbeat()
    return _fly(c, duration_s, trim_streams)


def fly_lockstep(duration_s: float, trim_streams: bool = False, step_ms: int = 4) -> dict:
    log = open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench_sitl.log"), "w")
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "--lockstep", "--instance", str(INSTANCE), "--no-gcs",
                             "--lockstep-step-ms", str(step_ms), "--ready-delay", "0"],
                            stdout=subprocess.DEVNULL, stderr=log)
    try:
        c = LockstepClient(14540 + INSTANCE, step_ms)
        c.wait_heartbeat()  # the idle heartbeat; from then on udpin replies to the SITL's port
        r = _fly(c, duration_s, trim_streams)
        c.conn.sock.close()
        return r
    finally:
        proc.terminate()
        proc.wait(5)


def vehicle_only(duration_s: float) -> float:
    from pymavlink.dialects.v20 import common as m
    from sitl.vehicle import SitlVehicle

    v = SitlVehicle(ready_delay_s=0.0)
    a = v.autopilot
    v.advance_to(0.1)
    a.command(v.t_s, m.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0))
    a.command(v.t_s, m.MAV_CMD_NAV_TAKEOFF, (math.nan,) * 7)
    t0 = time.perf_counter()
    v.advance_to(duration_s)
    return duration_s / (time.perf_counter() - t0)


def realtime_sustained(speedup: float, wall_s: float) -> float:
    from sitl.mavlink.main import SitlConfig, SitlServer, px4_links
    from sitl.vehicle import SitlVehicle

    v = SitlVehicle()
    srv = SitlServer(v, SitlConfig(links=px4_links(INSTANCE + 1, gcs=False), speedup=speedup)).start()
    try:
        time.sleep(wall_s)
    finally:
        srv.stop()
    return v.t_s / wall_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="20 s flights instead of 60 s, one run each")
    ap.add_argument("--repeat", type=int, default=3, help="runs per configuration (default 3)")
    args = ap.parse_args()
    duration = 20.0 if args.quick else 60.0
    if args.quick:
        args.repeat = 1
    print(f"vehicle alone (physics 1 kHz + autopilot 250 Hz, no MAVLink): {vehicle_only(duration):.1f}x real time")
    print(f"realtime clock asked for x100, sustained for 3 s: {realtime_sustained(100.0, 3.0):.1f}x real time")
    print(f"lockstep flights of {duration:.0f} s (target >= 20x real time); each the median of {args.repeat} "
          f"runs [min..max]:")
    for where, fn in (("SITL process over UDP", fly_lockstep), ("embedded SITL, loopback link", fly_lockstep_embedded)):
        for step_ms, trim in ((4, False), (4, True), (10, False), (10, True)):
            runs = [fn(duration, trim_streams=trim, step_ms=step_ms) for _ in range(args.repeat)]
            ratios = sorted(r["ratio"] for r in runs)
            r = runs[0]
            what = "only the per-step ODOMETRY" if trim else "PX4 onboard streams"
            print(f"  {where:29s} {1000 // step_ms:3d} Hz setpoints, {what:27s}: "
                  f"{ratios[len(ratios) // 2]:5.1f}x [{ratios[0]:.1f}..{ratios[-1]:.1f}]  "
                  f"(mode {r['mode']}, final NED {r['final_position_ned']})")


if __name__ == "__main__":
    main()
