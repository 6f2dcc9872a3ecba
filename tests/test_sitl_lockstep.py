"""Lockstep: the vehicle advances only per setpoint, the step ends with ODOMETRY, runs repeat
bit for bit — over the embedded loopback link and over UDP to a `python -m sitl --lockstep`."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as M

from sitl.mavlink.main import SitlConfig, SitlServer
from sitl.vehicle import SitlVehicle

INSTANCE = 9
REPO = Path(__file__).resolve().parents[1]


class Client:
    """The stepping side: one SET_ATTITUDE_TARGET per step, read up to the step's ODOMETRY."""

    def __init__(self, send, recv) -> None:
        self._send, self._recv = send, recv
        self.mav = M.MAVLink(self, 245, 190)
        self.mav.robust_parsing = True
        self.pending: list = []
        self.t_us = 0
        self.last: dict = {}
        self.target = 1

    def write(self, buf: bytes) -> None:
        self._send(buf)

    def next_message(self, timeout_s: float = 5.0):
        deadline = time.monotonic() + timeout_s
        while not self.pending:
            data = self._recv()
            if data:
                self.pending.extend(self.mav.parse_buffer(data) or ())
            elif time.monotonic() > deadline:
                raise TimeoutError("the SITL sent nothing")
        m = self.pending.pop(0)
        self.last[m.get_type()] = m
        if m.get_type() == "HEARTBEAT":
            self.target = m.get_srcSystem()
        return m

    def step(self, thrust: float = 0.6, roll_rad: float = 0.0) -> object:
        q = (math.cos(roll_rad / 2), math.sin(roll_rad / 2), 0.0, 0.0)
        self.mav.set_attitude_target_send(self.t_us // 1000, self.target, 1, 7, q, 0, 0, 0, thrust)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            m = self.next_message()
            if m.get_type() == "ODOMETRY" and m.time_usec > self.t_us:
                self.t_us = m.time_usec
                return m
        raise TimeoutError("the lockstep SITL did not step")

    def command(self, command: int, *p: float) -> int:
        self.last.pop("COMMAND_ACK", None)
        self.mav.command_long_send(self.target, 1, command, 0, *(list(p) + [math.nan] * (7 - len(p))))
        for _ in range(20):
            self.step()
            ack = self.last.get("COMMAND_ACK")
            if ack is not None and ack.command == command:
                return ack.result
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def arm_when_ready(self, retry_s: float = 0.5, limit_s: float = 30.0) -> tuple:
        """Arm, retrying every ``retry_s`` of vehicle time until accepted; (vehicle time [s], results)."""
        results = []
        while self.t_us < limit_s * 1e6:
            results.append(self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
            if results[-1] == M.MAV_RESULT_ACCEPTED:
                return self.t_us * 1e-6, results
            t_next = self.t_us + retry_s * 1e6
            while self.t_us < t_next:
                self.step(thrust=0.0)
        raise AssertionError(f"arming never accepted: {results}")


def fly_embedded() -> tuple:
    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep"))
    loop = srv.open_loopback()
    c = Client(loop.send, loop.recv)
    assert c.next_message().get_type() == "HEARTBEAT"
    armed_at_s, results = c.arm_when_ready()  # the readiness delay runs on the vehicle's clock
    assert c.command(M.MAV_CMD_DO_SET_MODE, 129, 6, 0) == M.MAV_RESULT_ACCEPTED
    track = []
    for k in range(500):  # 2 s: climb, then roll
        m = c.step(thrust=0.6, roll_rad=0.1 if k > 250 else 0.0)
        track.append((m.time_usec, m.x, m.y, m.z, *m.q))
    return track, armed_at_s, results


def test_embedded_lockstep_is_deterministic_and_steps_4_ms():
    (a, armed_a, results_a), (b, armed_b, results_b) = fly_embedded(), fly_embedded()
    assert a == b and armed_a == armed_b and results_a == results_b  # bit for bit
    # arming refused until SitlConfig.ready_delay_s (5 s) of vehicle time, then accepted
    assert results_a[:-1] and set(results_a[:-1]) == {M.MAV_RESULT_TEMPORARILY_REJECTED}
    assert 5.0 <= armed_a <= 5.0 + 0.5 + 0.1
    times = [row[0] for row in a]
    assert all(t1 - t0 == 4000 for t0, t1 in zip(times, times[1:]))
    assert a[-1][3] < a[0][3] - 0.2  # it climbed (NED z up-negative; the ground is at z = +1.3)
    assert abs(a[-1][2]) > 0.05  # and the roll moved it sideways


def test_lockstep_idle_step_applies_outside_offboard_only():
    # SitlConfig.lockstep_idle_step_s (the embedded SITL: 20 ms) while the autopilot flies by
    # itself; in OFFBOARD one control period per setpoint, as without it
    srv = SitlServer(SitlVehicle(), SitlConfig(links=[], clock="lockstep", lockstep_idle_step_s=0.02,
                                               ready_delay_s=0.0))
    loop = srv.open_loopback()
    c = Client(loop.send, loop.recv)
    assert c.next_message().get_type() == "HEARTBEAT"
    t0 = c.step().time_usec
    assert c.step().time_usec - t0 == 20000  # not in OFFBOARD: 20 ms
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_DO_SET_MODE, 129, 6, 0) == M.MAV_RESULT_ACCEPTED  # OFFBOARD
    t1 = c.step().time_usec
    assert c.step().time_usec - t1 == 4000
    assert c.command(M.MAV_CMD_DO_SET_MODE, 129, 4, 3) == M.MAV_RESULT_ACCEPTED  # AUTO.LOITER (Hold)
    t2 = c.step().time_usec
    assert c.step().time_usec - t2 == 20000


def test_lockstep_idle_step_is_validated():
    import pytest

    for bad in (0.0, -0.01, math.nan, 2.0):
        with pytest.raises(ValueError, match="idle step"):
            SitlConfig(links=[], clock="lockstep", lockstep_idle_step_s=bad)


def test_lockstep_over_udp_advances_only_per_setpoint(tmp_path):
    log = open(tmp_path / "sitl.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "--lockstep", "--instance", str(INSTANCE), "--no-gcs"],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env={**os.environ})
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", 14540 + INSTANCE))
        sock.settimeout(0.05)
        peer = []

        def recv():
            try:
                data, addr = sock.recvfrom(65535)
            except socket.timeout:
                return b""
            peer[:] = [addr]
            return data

        def send(buf):
            sock.sendto(buf, peer[0])

        c = Client(send, recv)
        deadline = time.monotonic() + 20
        while "HEARTBEAT" not in c.last:
            assert time.monotonic() < deadline, "no heartbeat from the lockstep SITL"
            try:
                c.next_message(timeout_s=1.0)
            except TimeoutError:
                pass
        # Idle: simulation time stands still (only the 1 Hz wall-clock heartbeat comes).
        t_idle = [m.time_boot_ms for m in [c.last.get("ATTITUDE")] if m is not None]
        time.sleep(1.5)
        while True:
            try:
                c.next_message(timeout_s=0.2)
            except TimeoutError:
                break
        if t_idle and "ATTITUDE" in c.last:
            assert c.last["ATTITUDE"].time_boot_ms == t_idle[0]
        c.t_us = 0
        first = c.step()
        second = c.step()
        assert second.time_usec - first.time_usec == 4000
        assert first.time_usec == 4000
    finally:
        sock.close()
        proc.terminate()
        proc.wait(10)
        log.close()


def test_telemetry_view_equals_the_snapshot():
    # the streams read a lazy view (fields computed on first use); it must say what telemetry() says
    from sitl.vehicle import Telemetry

    v = SitlVehicle()
    v.state[2, 0], v.state[3, 0], v.state[4, 0] = 10.0, 1.5, -0.7  # falling, drifting: every field moves
    v.advance_to(0.5)
    snap, view = v.telemetry(), v.telemetry_view()
    for name in Telemetry._fields:
        assert getattr(view, name) == getattr(snap, name), name
