"""The bridge against a REAL ArduCopter (4.7.0-dev SITL, '+' quadrotor), on the user's path.

Every flight is ``mavquad fly MISSION --connect tcp:127.0.0.1:5760 --allow-param-change`` run as
a subprocess inside the autopilot's network namespace (``--allow-param-change``: the bridge sets
GUID_OPTIONS bit 3 so that SET_ATTITUDE_TARGET's thrust is a thrust, not a climb rate); what is
judged is what the user gets: the exit code, stderr, ``summary.json`` and ``flight.tlog``.
Targets as for PX4 (issue 13, part 3). An observer uses SERIAL1 (TCP 5762). About 7 minutes of
real time (the SITL runs at --speedup 1; its EKF uses GPS ~41 s after the first connection).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time

import pytest

import real_autopilots as ra
from real_autopilots import REPO_ROOT


def test_fresh_boot_bridge_waits_for_ekf_and_flies_pid(arducopter_fresh, tmp_path):
    """The bridge is the first client of an ArduCopter started now: it starts the physics, waits
    (bounded, showing why) until the EKF uses GPS and arming is accepted, then flies the PID
    attitude mission to the targets, landed and disarmed."""
    ac = arducopter_fresh
    mission = ra.mission_file("ardupilot", "pid", tmp_path, "attitude")
    flight = ra.fly(ac, mission, tmp_path / "out")
    figures = ra.flight_figures(flight)
    err = ra._progress_free(flight.stderr)
    figures["wait_lines"] = [line for line in err.splitlines() if re.search(r"\bwait", line, re.I)][:4]
    ra.record_figures("arducopter fresh boot: pid attitude", figures)
    assert re.search(r"\bwait", err, re.I), "the user is not told that the bridge waits" + flight.describe()
    ra.assert_flight_ok(flight)


@pytest.mark.parametrize("controller,interface", ra.pairings("arducopter"))
def test_mission_on_ready_arducopter(arducopter, tmp_path, controller, interface):
    """The PID and the HOSMC waypoint missions, attitude and rates interfaces, on the shared ArduCopter."""
    mission = ra.mission_file("ardupilot", controller, tmp_path, interface)
    flight = ra.fly(arducopter, mission, tmp_path / "out")
    ra.record_figures(f"arducopter: {controller} {interface}", ra.flight_figures(flight))
    ra.assert_flight_ok(flight)
    if interface == "rates":
        assert flight.tlog.setpoint_type_masks and all(m & 0x80 for m in flight.tlog.setpoint_type_masks), \
            f"rates flight sent type_masks {flight.tlog.setpoint_type_masks}"


#: issue 22's target: on one ArduCopter boot, the best thesis controller's max deviation from the
#: TRUE position (summary.json truth.max_deviation_m, from SIM_STATE) at most this factor of
#: ArduCopter's own position controller's on the same (14 s test) mission.
OWN_CONTROLLER_RATIO = 1.25
#: NOT met reliably (2026-12-24, load average 4-9; ArduCopter's own 2.6-7.7 cm from the truth):
#: best thesis / own on the truth 0.88 (the suite's chain: PID rates 4.1 / 4.7 cm), 1.58 and 3.60
#: (PID rates alone), 2.04 (PID attitude alone), 2.62 (HOSMC attitude alone) on the 14 s test
#: mission; on the 20 s missions 0.44 (HOSMC 3.4 / 7.7 cm, ArduCopter's own the boot's first
#: flight), 2.1 and 1.68 (HOSMC 8.1 / 3.8 cm and 7.7 / 4.5 cm, the HOSMC first). The estimate
#: itself is 2-4 cm off the truth, worst on a boot's first flights (ArduCopter SITL replays a
#: boot's first flight to the millimetre), as large as the deviations compared: which controller
#: flies first decides as much as which flies better: recorded, not asserted, until the comparison
#: is made on equal estimator footing (docs/arena.md measures it per task on one boot).


def test_arducopter_own_position_controller_beside_the_thesis_controllers(arducopter, tmp_path):
    """ArduCopter's own position controller flies the same waypoint mission (controller
    "autopilot", interface "position": SET_POSITION_TARGET_LOCAL_NED in GUIDED) on the shared
    boot, after the thesis controllers' flights above, WITHOUT --allow-param-change (a position
    target has no thrust: GUID_OPTIONS is not needed): it completes, lands and disarms with only
    position targets sent, within the issue's 5 cm final / 10 cm max deviation against the
    estimate; the best thesis controller's deviation from the truth against ArduCopter's own is
    recorded beside it (not asserted: see OWN_CONTROLLER_RATIO)."""
    thesis = [s for s in ra.boot_flights(arducopter) if s.get("controller") != "autopilot"]
    if not any((s.get("controller"), s.get("interface")) == ("pid", "rates") for s in thesis):
        # the best thesis controller on ArduCopter's truth (2026-12-24: PID rates 4.1 cm, HOSMC
        # attitude 7.8 and 8.2 cm, PID attitude 8.6 cm on the 14 s test mission)
        pid = ra.fly(arducopter, ra.mission_file("ardupilot", "pid", tmp_path, "rates"), tmp_path / "pid")
        ra.record_figures("arducopter: pid rates (beside ArduCopter's own controller)", ra.flight_figures(pid))
        ra.assert_flight_ok(pid, targets=False)
        thesis.append(pid.summary)
    flight = ra.fly(arducopter, ra.mission_file("ardupilot", "autopilot", tmp_path, "position"), tmp_path / "own")
    figures = ra.flight_figures(flight)
    s = flight.summary or {}
    own = (s.get("truth") or {}).get("max_deviation_m")
    with_truth = [t for t in thesis if (t.get("truth") or {}).get("max_deviation_m") is not None]
    best = min(with_truth, key=lambda t: t["truth"]["max_deviation_m"]) if with_truth else None
    figures.update(argv_has_allow_param_change="--allow-param-change" in flight.argv,
                   setpoint_types=flight.tlog and flight.tlog.setpoint_types, truth=s.get("truth"),
                   truth_reason=s.get("truth_reason"),
                   thesis_on_this_boot=[{"controller": t.get("controller"), "interface": t.get("interface"),
                                         "final_error_m": t.get("final_error_m"),
                                         "max_deviation_m": t.get("max_deviation_m"),
                                         "truth_max_deviation_m": (t.get("truth") or {}).get("max_deviation_m")}
                                        for t in thesis],
                   best_thesis_on_truth=best and f"{best['controller']} {best['interface']}",
                   ratio_best_thesis_to_own_truth=best and own and round(best["truth"]["max_deviation_m"] / own, 3))
    ra.record_figures("arducopter: autopilot position (ArduCopter's own controller)", figures)
    assert "--allow-param-change" not in flight.argv
    # completed, landed, disarmed, the setpoint rate, SIM_STATE's truth, 5 cm / 10 cm against the estimate
    ra.assert_flight_ok(flight)
    assert set(flight.tlog.setpoint_types) == {"SET_POSITION_TARGET_LOCAL_NED"}, figures
    assert own is not None, f"no truth in summary.json: {s.get('truth_reason')}"
    assert best is not None, f"no thesis flight on this boot has a truth block: {figures['thesis_on_this_boot']}"
    # The "best thesis <= 1.25 x ArduCopter's own on the truth" is measured and recorded
    # (ratio_best_thesis_to_own_truth), not asserted: on these 14 s flights it was 0.88-3.60 from
    # boot to boot and flight order to flight order (the comment above), a coin toss a test must
    # not be. The arena measures it fairly (RMS over each task, one boot: docs/arena.md).


def _tilt_deg(d: dict) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, math.cos(d["roll"]) * math.cos(d["pitch"])))))


def test_guided_timeout_after_bridge_killed(arducopter, tmp_path):
    """SIGKILL the bridge mid-flight (its TCP link closes). Measured from SERIAL1: ArduCopter
    stays in GUIDED, armed, and after GUID_TIMEOUT without an attitude target levels and holds
    its climb rate at zero (ArduCopter's documented behaviour) — it neither falls nor flies off.
    The test then lands it (mode LAND) and waits for the disarm."""
    ac = arducopter
    watch = ra.Watcher(ac, ac.gcs_url, tmp_path / "serial1.jsonl", position=True, request=True,
                       params=("GUID_TIMEOUT", "GUID_OPTIONS"))
    mission = ra.mission_file("ardupilot", "pid", tmp_path, "attitude", duration_s=60.0)
    err_path = tmp_path / "bridge.stderr"
    observe_s = 12.0
    with open(err_path, "w") as stderr:
        bridge = ac.popen(ra.fly_argv(ac, mission, tmp_path / "out"), cwd=REPO_ROOT, stdout=subprocess.DEVNULL,
                          stderr=stderr)
        try:
            ra.wait_progress(err_path, 6.0, 150.0, bridge)  # at the waypoint, hovering
            t_kill = time.monotonic()
            os.kill(bridge.pid, signal.SIGKILL)
            bridge.wait(5)
            time.sleep(observe_s)
        finally:
            watch.stop()
    params = {d["param_id"]: d["param_value"] for d in watch.events("PARAM_VALUE")}
    guid_timeout = params.get("GUID_TIMEOUT", 3.0)
    hbs = [d for d in watch.heartbeats() if d["t"] >= t_kill]
    att = [d for d in watch.events("ATTITUDE") if d["t"] >= t_kill]
    pos = [d for d in watch.events("GLOBAL_POSITION_INT") if d["t"] >= t_kill]
    assert hbs and att and pos, f"the observer saw too little: {len(hbs)} heartbeats, {len(att)} ATTITUDE, {len(pos)} positions"

    def alt(d):
        return d["relative_alt"] / 1000.0

    after = [d for d in pos if d["t"] >= t_kill + guid_timeout + 1.0]  # the timeout's reaction settled
    after_att = [d for d in att if d["t"] >= t_kill + guid_timeout + 1.0]
    before = [d for d in pos if d["t"] < t_kill + guid_timeout]
    climb_after = ((alt(after[-1]) - alt(after[0])) / (after[-1]["t"] - after[0]["t"])) if len(after) > 1 else None
    figures = {
        "GUID_TIMEOUT_s": guid_timeout, "GUID_OPTIONS": params.get("GUID_OPTIONS"),
        "modes_after_kill": sorted({d["custom_mode"] for d in hbs}),
        "armed_throughout": all(d["base_mode"] & ra.MAV_MODE_FLAG_SAFETY_ARMED for d in hbs),
        "alt_at_kill_m": round(alt(pos[0]), 2),
        "alt_change_until_timeout_m": round(alt(before[-1]) - alt(pos[0]), 3) if before else None,
        "climb_rate_after_timeout_m_s": None if climb_after is None else round(climb_after, 3),
        "alt_min_after_kill_m": round(min(alt(d) for d in pos), 2),
        "max_tilt_after_timeout_deg": round(max(_tilt_deg(d) for d in after_att), 2) if after_att else None,
        "horizontal_drift_m_s": None,
        "load": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    lpos = [d for d in watch.events("LOCAL_POSITION_NED") if d["t"] >= t_kill + guid_timeout + 1.0]
    if len(lpos) > 1:
        figures["horizontal_drift_m_s"] = round(math.hypot(lpos[-1]["x"] - lpos[0]["x"], lpos[-1]["y"] - lpos[0]["y"])
                                                / (lpos[-1]["t"] - lpos[0]["t"]), 3)
    ra.record_figures("arducopter: bridge SIGKILLed (GUID_TIMEOUT)", figures)
    landed = ac.run([sys.executable, ra.__file__, "land", ac.url, "--timeout", "90"], 120)
    assert landed.returncode == 0, f"ArduCopter did not land and disarm: {landed.stdout[-2000:]}"
    assert figures["modes_after_kill"] == [ra.ARDUCOPTER_MODE_GUIDED], figures
    assert figures["armed_throughout"], figures
    assert figures["alt_min_after_kill_m"] > 1.0, f"it sank towards the ground: {figures}"
    assert after and abs(climb_after) < 0.2, f"no climb-rate hold after GUID_TIMEOUT: {figures}"
    assert figures["max_tilt_after_timeout_deg"] is not None and figures["max_tilt_after_timeout_deg"] < 5.0, \
        f"not level after GUID_TIMEOUT: {figures}"


def test_link_closed_mid_flight_bridge_stops_at_once(arducopter, tmp_path):
    """ArduCopter dies mid-flight (SIGKILL, the TCP link closes): the bridge exits 1 with a clear
    message within about a second, without spinning on the CPU (pymavlink alone reads "EOF on
    TCP socket" in a tight loop). (The shared ArduCopter, last: marked dirty, a later user gets
    a fresh start.)"""
    ac = arducopter
    mission = ra.mission_file("ardupilot", "pid", tmp_path, "attitude", duration_s=60.0)
    out = tmp_path / "out"
    err_path = tmp_path / "bridge.stderr"
    with open(err_path, "w") as stderr:
        bridge = ac.popen(ra.fly_argv(ac, mission, out), cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=stderr)
        ra.wait_progress(err_path, 3.0, 200.0, bridge)
        cpu0 = ra.cpu_seconds(bridge.pid)
        t_stop = time.monotonic()
        ac.dirty = True
        ac.stop_autopilot(signal.SIGKILL)
        t_dead = time.monotonic()
        waited, code, cpu_total = ra.wait_with_rusage(bridge, 20.0)
    err = ra._progress_free(err_path.read_text())
    assert waited is not None, f"the bridge still runs 20 s after ArduCopter died:\n{err[-2000:]}"
    exit_after = t_dead - t_stop + waited
    cpu_after = cpu_total - cpu0
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    figures = {"exit": code, "exit_after_link_closed_s": round(exit_after, 2),
               "cpu_after_link_closed_s": round(cpu_after, 3),
               "cpu_fraction": round(cpu_after / max(exit_after, 1e-3), 3),
               "eof_lines": err.count("EOF on TCP socket"),
               "last_stderr": [line for line in err.strip().splitlines() if line.strip()][-3:],
               "outcome": summary and summary.get("outcome"), "hand_back": summary and summary.get("hand_back"),
               "load": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    ra.record_figures("arducopter: link closed mid-flight (SITL killed)", figures)
    assert code == 1, f"exit {code}, not 1 (aborted):\n{err[-2000:]}"
    assert "Traceback" not in err, err[-3000:]
    assert figures["eof_lines"] <= 3, f"pymavlink's EOF loop: {figures}"
    assert exit_after <= 1.5, f"a closed TCP link is known at once: {figures}"
    # No spin: pymavlink's EOF loop burns a core for as long as it runs (the exit within 1.5 s and
    # no EOF lines above catch it). What the bridge does legitimately after the link is gone —
    # writing summary.json, reading the tlog back for the simulator's truth (0.2 s of CPU measured,
    # 2026-12-24, 82 % of a 0.26 s exit) — is bounded absolutely, not as a share of a short exit.
    assert cpu_after <= 0.75, f"busy while the link was closed: {figures}"
    assert summary is not None and summary.get("outcome") == "aborted", figures
    assert summary.get("hand_back") is None or summary["hand_back"].get("confirmed") is False, figures
