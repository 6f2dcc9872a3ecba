"""Issue 14's fault table, reproduced row by row against a `mavquad sitl` process and
`mavquad fly --connect` — in lockstep (`--lockstep` on both: the same outcome whatever the
machine's load) unless the fault's subject is the wall clock (a pilot's timing, the offboard-loss
failsafe, a slow link: marked ``wallclock``) — through tests/faultproxy.py (loopback only) where the link is at fault,
with a second pymavlink client on the SITL's GCS port as the pilot. Each test asserts what the
user sees (exit code, stderr, summary.json) and what went over the wire (the tlog, read back).

Rows covered elsewhere: full disk (tests/test_tlog.py), signed autopilot (tests/test_signing.py).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from faultproxy import Impairment, drop_messages, rewrite_fields

REPO_ROOT = Path(__file__).resolve().parents[1]

MISSION = """
[mission]
name = "faults"
duration_s = {duration}
[vehicle]
preset = "thesis"
[controller]
name = "{controller}"
interface = "{interface}"
rate_hz = 250.0
[start]
mode = "takeoff"
altitude_m = 2.0
[[waypoints]]
position_m = [1.0, 1.0, 1.0]
"""

DO_SET_MODE, NAV_LAND, NAV_TAKEOFF = 176, 21, 22
#: The SITL in lockstep (with `mavquad fly --lockstep`): the faults whose subject is not the wall
#: clock end the same way whatever the machine's load; 20 ms steps while the autopilot flies
LOCKSTEP = ("--lockstep", "--lockstep-idle-step-ms", 20)
_PROGRESS = re.compile(r"t = +([0-9.]+) /")


class Fly:
    """`mavquad fly MISSION --connect URL --out DIR ARGS` as a subprocess; stderr read as it comes
    (the progress line), so a test can act at a mission time."""

    def __init__(self, tmp_path: Path, url: str, *args, duration: float = 8.0, name: str = "out",
                 interface: str = "attitude") -> None:
        self.mission = tmp_path / f"{name}.toml"
        # "position": the autopilot's own position controller (SET_POSITION_TARGET_LOCAL_NED)
        controller = "autopilot" if interface == "position" else "pid"
        self.mission.write_text(MISSION.format(duration=duration, controller=controller, interface=interface))
        self.out = tmp_path / name
        self.proc = subprocess.Popen([sys.executable, "-m", "mavquad", "fly", str(self.mission), "--connect", url,
                                      "--out", str(self.out), *map(str, args)], cwd=REPO_ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.err = ""
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            c = self.proc.stderr.read(1)
            if not c:
                return
            with self._lock:
                self.err += c

    def mission_time_s(self) -> float:
        """The latest mission time the progress line showed (-1 before the first)."""
        with self._lock:
            times = _PROGRESS.findall(self.err[-4000:])
        return float(times[-1]) if times else -1.0

    def wait_progress(self, t_s: float, timeout_s: float = 90.0) -> None:
        """Until the progress line shows mission time ``t_s`` or later (once a second; a stalled
        machine may skip a value)."""
        deadline = time.monotonic() + timeout_s
        while self.mission_time_s() < t_s:
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.wait(5)
                raise AssertionError(f"mavquad fly did not reach t = {t_s}: rc {self.proc.returncode}\n{self.err}")
            time.sleep(0.02)

    def wait(self, timeout_s: float = 120.0) -> int:
        # not communicate(): it would read stderr too, and steal from the reader thread
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"mavquad fly did not end in {timeout_s} s:\n{self.err}")
        self.stdout = self.proc.stdout.read()
        self._reader.join(5)
        assert "Traceback" not in self.err, self.err
        return self.proc.returncode

    @property
    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def tlog(self, types=None) -> list:
        from mavquad.tlog import read_tlog

        return list(read_tlog(self.out / "flight.tlog", types=types))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for pipe in (self.proc.stdout, self.proc.stderr):
            try:
                pipe.close()
            except OSError:
                pass


@pytest.fixture
def fly(tmp_path):
    made = []

    def start(url, *args, **kw) -> Fly:
        f = Fly(tmp_path, url, *args, **kw)
        made.append(f)
        return f

    yield start
    for f in made:
        f.kill()


def _bridge_commands_after(f: Fly, t_unix: float) -> list:
    return [(t, m.command) for t, m in f.tlog({"COMMAND_LONG", "COMMAND_INT"})
            if m.get_srcSystem() == 245 and t > t_unix]


def _last_setpoint_t(f: Fly) -> float:
    return max(t for t, m in f.tlog({"SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"})
               if m.get_srcSystem() == 245)


# ------------------------------------------------------------------------------------------------
# row 1: the pilot switches mode from a GCS mid-flight
# ------------------------------------------------------------------------------------------------

@pytest.mark.wallclock  # a pilot acting at a moment of the wall clock; stopped within 1.5 s
@pytest.mark.parametrize("pilot_mode,interface", [("LOITER", "attitude"), ("POSCTL", "attitude"),
                                                  ("LOITER", "position")])
def test_pilot_takeover_from_a_gcs_is_noticed_and_never_overridden(fault_link, mav_client, fly, pilot_mode, interface):
    link = fault_link(gcs=True)
    pilot = mav_client(link.gcs_url, target_system=1)
    pilot.wait_heartbeat(timeout=20)
    f = fly(link.url, duration=15.0, interface=interface)
    pilot.wait_mode("OFFBOARD", timeout=90)
    f.wait_progress(3.0)
    m = pilot.mavlink
    if pilot_mode == "POSCTL":  # a pilot on sticks: POSCTL needs MANUAL_CONTROL (centred sticks, hover)
        pilot.stream(lambda: pilot.mav.manual_control_encode(1, 0, 0, 500, 0, 0), 20.0)
        time.sleep(0.3)
        main, sub = 3, 0
    else:
        main, sub = 4, 3  # AUTO.LOITER (Hold)
    pilot.send_heartbeat()
    t_takeover = time.time()
    base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED
    ack = pilot.command(m.MAV_CMD_DO_SET_MODE, base, main, sub)
    assert ack is not None and ack.result == 0, ack
    rc = f.wait(60)
    # the bridge said what happened, exited 3, and the summary says taken_over
    assert rc == 3, f.err
    assert "vehicle left OFFBOARD" in f.err and "(pilot or failsafe)" in f.err, f.err
    s = f.summary
    assert s["outcome"] == "taken_over" and "vehicle left OFFBOARD" in s["reason"], s
    assert not (s["hand_back"] or {}).get("mode"), s["hand_back"]
    # it stopped streaming within 1.5 s and sent no mode command (nor LAND) afterwards
    stopped_s = _last_setpoint_t(f) - t_takeover
    setpoint = "SET_POSITION_TARGET_LOCAL_NED" if interface == "position" else "SET_ATTITUDE_TARGET"
    assert any(m.get_srcSystem() == 245 for _, m in f.tlog(setpoint)), f"no {setpoint} in the tlog"
    print(f"\n{pilot_mode}: last setpoint {stopped_s:.3f} s after the pilot's DO_SET_MODE")
    assert stopped_s <= 1.5
    assert not [c for _, c in _bridge_commands_after(f, t_takeover) if c in (DO_SET_MODE, NAV_LAND)]
    # the vehicle is still in the pilot's mode after the bridge is gone
    pilot.poll(1.5)
    want = "LOITER" if pilot_mode == "LOITER" else "POSCTL"
    assert pilot.flightmode() == want and pilot.armed


@pytest.mark.wallclock  # noticed at the next 1 Hz heartbeat, on the wall clock
@pytest.mark.parametrize("mode", ["POSCTL"])  # LOITER: the pilot's takeover above (the bridge reads any mode alike)
def test_a_vehicle_whose_heartbeat_reports_another_mode_is_a_takeover(fault_link, fly, mode):
    """Row 2, a hostile autopilot: the vehicle's HEARTBEAT claims LOITER / POSCTL mid-flight (the
    proxy rewrites it through pymavlink). The bridge believes the vehicle: it stops, sends no mode
    command, exits 3."""
    lie = multiprocessing.get_context("fork").Event()  # set here, read in the proxy's process
    custom = {"LOITER": (4 << 16) | (3 << 24), "POSCTL": 3 << 16}[mode]
    link = fault_link(down=Impairment(rewrite=rewrite_fields(
        "HEARTBEAT", when=lambda: lie.is_set(), custom_mode=lambda m: custom if m.get_srcComponent() == 1
        else m.custom_mode)))
    f = fly(link.url, duration=12.0)
    f.wait_progress(3.0)
    lie.set()
    t_lie = time.time()
    rc = f.wait(60)
    assert rc == 3, f.err
    assert "vehicle left OFFBOARD" in f.err, f.err
    assert f.summary["outcome"] == "taken_over"
    assert _last_setpoint_t(f) - t_lie <= 1.5 + 0.1  # PX4 heartbeats at 1 Hz: noticed at the next one
    assert not [c for _, c in _bridge_commands_after(f, t_lie) if c in (DO_SET_MODE, NAV_LAND)]


# ------------------------------------------------------------------------------------------------
# row 3: the SITL's own offboard-loss failsafe fires
# ------------------------------------------------------------------------------------------------

@pytest.mark.wallclock  # the link cut for 2 s of wall clock against COM_OF_LOSS_T
def test_the_sitls_offboard_loss_failsafe_is_reported_not_completed(fault_link, fly):
    """Everything the bridge sends is lost for 2 s (COM_OF_LOSS_T 1 s): the SITL's failsafe
    switches to POSCTL (COM_OBL_RC_ACT 0, no sticks: descend and land, as PX4 v1.15.2). The bridge still hears the vehicle: it sees the mode, says so, exits 3."""
    link = fault_link()
    f = fly(link.url, duration=12.0)
    f.wait_progress(3.0)
    link.proxy.set("up", loss=1.0)
    t_cut = time.time()
    time.sleep(2.0)
    link.proxy.set("up", loss=0.0)
    rc = f.wait(60)
    assert rc == 3, f.err
    # PX4 v1.15.2's COM_OBL_RC_ACT 0 without sticks: POSCTL, descending (the SITL does the same)
    assert "vehicle left OFFBOARD: now POSCTL (pilot or failsafe)" in f.err, f.err
    assert f.summary["outcome"] == "taken_over"
    # nothing the bridge sent after the failsafe tried to take the vehicle back
    assert not [c for _, c in _bridge_commands_after(f, t_cut) if c in (DO_SET_MODE, NAV_LAND)]


# ------------------------------------------------------------------------------------------------
# row 5: the take-off command's ACK is lost
# ------------------------------------------------------------------------------------------------

def test_a_lost_takeoff_ack_is_confirmed_by_the_heartbeat(fault_link, fly):
    """Every COMMAND_ACK of NAV_TAKEOFF is dropped on the way back: the vehicle did take off (its
    heartbeat says TAKEOFF, then HOLD); the bridge takes that as the answer and flies the mission."""
    link = fault_link(*LOCKSTEP, down=Impairment(rewrite=drop_messages(
        lambda m: m.get_type() == "COMMAND_ACK" and m.command == NAV_TAKEOFF)))
    f = fly(link.url, "--lockstep", duration=6.0)
    rc = f.wait(120)
    assert link.proxy.stats()["down"]["rewritten_away"] >= 1  # the ACK really was lost
    assert rc == 0, f.err
    assert f.summary["outcome"] == "completed"


# ------------------------------------------------------------------------------------------------
# row 6: NaN in ODOMETRY
# ------------------------------------------------------------------------------------------------

class OffboardClock:
    """A down-direction rewrite hook that changes nothing and watches the vehicle's own clock:
    ``after(s)`` is true once the vehicle's ODOMETRY time is ``s`` seconds past the first
    HEARTBEAT in OFFBOARD: a moment of the flight, not of the wall clock (in lockstep the same
    packet in every run, whatever the load)."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import common

        self._mav = common.MAVLink(None)
        self._mav.robust_parsing = True
        self.offboard = False
        self.t0_us = None
        self.t_us = None

    def __call__(self, data: bytes) -> bytes:
        try:
            m = self._mav.decode(bytearray(data))
        except Exception:
            return data
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1 and (m.custom_mode >> 16) & 0xFF == 6:
            self.offboard = True
        elif m.get_type() == "ODOMETRY" and self.offboard:
            self.t_us = m.time_usec
            self.t0_us = self.t0_us if self.t0_us is not None else m.time_usec
        return data

    def after(self, s: float):
        return lambda: self.t0_us is not None and self.t_us - self.t0_us >= s * 1e6


def _nan_after(when, *types):
    """NaN in the x field of each of ``types`` while ``when()``."""
    hooks = [rewrite_fields(t, when=when, x=math.nan) for t in types]

    def hook(data):
        for h in hooks:
            data = h(data)
        return data

    return hook


def test_nan_position_in_every_state_message_aborts_naming_the_telemetry(fault_link, fly):
    clock = OffboardClock()
    nan = _nan_after(clock.after(2.0), "ODOMETRY", "LOCAL_POSITION_NED")
    link = fault_link(*LOCKSTEP, down=Impairment(rewrite=lambda data: nan(clock(data))))
    f = fly(link.url, "--lockstep", duration=10.0)
    rc = f.wait(60)
    assert rc == 1, f.err
    assert "non-finite telemetry" in f.err and "invalid setpoint" not in f.err, f.err
    s = f.summary
    assert s["outcome"] == "aborted" and "non-finite telemetry" in s["reason"]
    assert s["hand_back"]["mode"] == "HOLD" and s["hand_back"]["confirmed"], s["hand_back"]
    # no NaN ever went out as a setpoint
    for _, m in f.tlog("SET_ATTITUDE_TARGET"):
        assert all(math.isfinite(v) for v in (*m.q, m.thrust, m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate))


@pytest.mark.wallclock  # in lockstep the step's ODOMETRY is the state (a NaN one aborts: test_bridge_watch);
# the fallback to LOCAL_POSITION_NED and ATTITUDE_QUATERNION is the realtime bridge's
def test_nan_in_odometry_alone_is_dropped_and_counted_the_flight_goes_on(fault_link, fly):
    clock = OffboardClock()
    nan = _nan_after(clock.after(1.0), "ODOMETRY")
    link = fault_link(down=Impairment(rewrite=lambda data: nan(clock(data))))
    f = fly(link.url, duration=6.0)
    rc = f.wait(60)
    assert rc == 0, f.err
    dropped = f.summary["link"]["dropped_telemetry"]
    assert dropped.get("ODOMETRY", 0) > 50, dropped
    for _, m in f.tlog("SET_ATTITUDE_TARGET"):
        assert math.isfinite(m.thrust) and all(math.isfinite(v) for v in m.q)


# ------------------------------------------------------------------------------------------------
# row 12: a slow link (100 ms one way)
# ------------------------------------------------------------------------------------------------

@pytest.mark.wallclock  # a delay in wall-clock time, measured by TIMESYNC
def test_a_100_ms_link_is_measured_shown_and_reported(fault_link, fly):
    link = fault_link(down=Impairment(delay_s=0.1))
    f = fly(link.url, duration=4.0)  # TIMESYNC at 1 Hz from the connection on: >= 10 samples with take-off and landing
    rc = f.wait(120)
    assert rc == 0, f.err
    assert "link poor: round trip" in f.err, f.err
    rtt = f.summary["link"]["rtt_ms"]
    print(f"\n100 ms one-way delay: TIMESYNC round trip median {rtt['median']:.1f} ms, p95 {rtt['p95']:.1f} ms "
          f"({rtt['samples']} samples); final error {f.summary.get('final_error_m')}")
    assert rtt["samples"] >= 5 and 95 <= rtt["median"] <= 200, rtt


@pytest.mark.wallclock  # a delay in wall-clock time, measured by TIMESYNC
def test_max_latency_hands_back_when_exceeded(fault_link, fly):
    link = fault_link(down=Impairment(delay_s=0.1))
    f = fly(link.url, "--max-latency-ms", 60, duration=10.0)
    rc = f.wait(120)
    assert rc == 1, f.err
    assert "link latency: round trip" in f.err and "--max-latency-ms" in f.err, f.err
    s = f.summary
    assert s["outcome"] == "aborted" and s["hand_back"]["confirmed"], s


# ------------------------------------------------------------------------------------------------
# rows 9-11: missions that cannot be flown are rejected before connecting (rc 2, file, key)
# ------------------------------------------------------------------------------------------------

BASE = MISSION.format(duration=5.0, controller="pid", interface="attitude")


def _bad_missions(tmp_path):
    nested = "[" * 5000 + "]" * 5000
    return {
        "dotdot_name": (BASE.replace('name = "faults"', 'name = "../../etc/x"'), "name"),
        "absolute_name": (BASE.replace('name = "faults"', f'name = "{tmp_path}/abs_target"'), "name"),
        "deep_nesting": (BASE + f"\n[extra]\ndeep = {nested}\n", ""),
        "tiny_mass": (BASE.replace('preset = "thesis"', 'preset = "thesis"\nmass_kg = 1e-300'), "mass_kg"),
        "weak_motors": (BASE.replace('preset = "thesis"', 'preset = "thesis"\nthrust_to_weight = 0.5'),
                        "thrust_to_weight"),
        "huge_gain": (BASE.replace('rate_hz = 250.0', 'rate_hz = 250.0\n[controller.gains]\nkp_pos = 1e308'),
                      "kp_pos"),
    }


@pytest.mark.parametrize("case", ["dotdot_name", "absolute_name", "deep_nesting", "tiny_mass", "weak_motors",
                                  "huge_gain"])
def test_missions_that_cannot_be_flown_are_rc_2_before_connecting(tmp_path, case):
    text, key = _bad_missions(tmp_path)[case]
    work = tmp_path / "work" / "a" / "b"
    work.mkdir(parents=True)
    mission = work / f"{case}.toml"
    mission.write_text(text)
    before = set(tmp_path.rglob("*"))
    # a port nobody answers: if the mission got through, this would wait the connect timeout
    r = subprocess.run([sys.executable, "-m", "mavquad", "fly", str(mission), "--connect", "udpin:127.0.0.1:9",
                        "--connect-timeout", "1"], cwd=work, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr and str(mission.name) in r.stderr, r.stderr
    assert key in r.stderr, r.stderr
    created = set(tmp_path.rglob("*")) - before
    assert not created, created  # no runs/ directory, no tlog, nothing outside either


# ------------------------------------------------------------------------------------------------
# a lossy link in lockstep: the same ending whatever the machine's load
# ------------------------------------------------------------------------------------------------

def test_ten_percent_loss_each_way_in_lockstep_completes(fault_link, fly):
    """10 % of the datagrams lost each way (seeded): the bridge sends a step's setpoint again when
    its ODOMETRY does not come, the SITL answers a repeated step without stepping twice, commands
    are retried, and the flight completes. (30 % loss, in lockstep and realtime, and realtime
    flights at 10 % loss and 50 ms each way: bench/soak.py --parts lossy,lockstep.)"""
    link = fault_link(*LOCKSTEP, up=Impairment(loss=0.10), down=Impairment(loss=0.10), seed=3)
    f = fly(link.url, "--lockstep", duration=4.0)
    rc = f.wait(300)
    lost = link.proxy.stats()
    assert lost["up"]["lost"] > 50 and lost["down"]["lost"] > 50, lost
    assert rc == 0, f.err
    s = f.summary
    assert s["outcome"] == "completed" and s["link"]["lockstep_resends"] > 0, s
    assert s["final_error_m"] < 0.5, s
