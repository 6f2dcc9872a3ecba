"""The bridge against a REAL PX4 (v1.15.2, SIH quadrotor), on the user's path.

Every flight is ``mavquad fly MISSION --connect udpin:0.0.0.0:14540`` run as a subprocess inside
the autopilot's network namespace; what is judged is what the user gets: the exit code, stderr,
``summary.json`` and ``flight.tlog`` (read back with pymavlink). Targets (issue 13, part 3): final
error <= 5 cm, max deviation after 10 s <= 10 cm, SET_ATTITUDE_TARGET >= 245 Hz over the link,
every flight landed and disarmed. Fixtures: tests/conftest.py, tests/real_autopilots.py. About
8 minutes of real time (PX4 runs in real time only; a boot takes ~40 s).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

import real_autopilots as ra
from real_autopilots import REPO_ROOT


def _reasons_in_log(px4) -> list[str]:
    """PX4's own words for refusing to arm, as its console printed them (the same text goes out
    as STATUSTEXT to a link that heartbeats as a GCS)."""
    texts = []
    for line in px4.log().splitlines():
        m = re.search(r"WARN\s+\[(?:commander|health_and_arming_checks)\]\s+(.*\S)", line)
        if m and ("denied" in m.group(1).lower() or "fail" in m.group(1).lower()):
            texts.append(m.group(1))
    return texts


def _arm_commands(tlog) -> tuple[int, int, float | None, float | None]:
    """(COMPONENT_ARM_DISARM(1) commands the bridge sent, TEMPORARILY_REJECTED ACKs it got, the
    Unix times of the first refusal and of the acceptance) from the tlog."""
    mavutil = ra.mavutil_v2()
    sent = rejected = 0
    first_refused = accepted = None
    log = mavutil.mavlink_connection(str(tlog.path))
    try:
        while (m := log.recv_match(type=["COMMAND_LONG", "COMMAND_ACK"])) is not None:
            if m.get_type() == "COMMAND_LONG" and m.command == 400 and m.param1 == 1:
                sent += 1
            elif m.get_type() == "COMMAND_ACK" and m.command == 400 and m.result == 1:
                rejected += 1
                first_refused = first_refused or m._timestamp
            elif m.get_type() == "COMMAND_ACK" and m.command == 400 and m.result == 0 and accepted is None:
                accepted = m._timestamp
    finally:
        log.close()
    return sent, rejected, first_refused, accepted


def test_fresh_boot_arming_refused_with_reason_then_bridge_waits_and_flies_pid(px4_booting, tmp_path):
    """From a PX4 booting now: (1) with a short --ready-timeout the bridge says it waits, asks to
    arm when the timeout is up, shows PX4's reason for refusing, gives up without arming (exit 1);
    (2) started before PX4 is ready, the PID attitude mission waits for PX4's pre-arm checks by
    itself, arms at the first request and flies to the targets, landed, disarmed.
    Every finding is collected, so one run reports them all. (The session's shared PX4 while it
    boots, when this test is the first to have it: conftest's ``px4_booting``.)"""
    px4 = px4_booting
    problems = []
    mission = ra.mission_file("px4", "pid", tmp_path, "attitude")
    early = ra.fly(px4, mission, tmp_path / "early", "--ready-timeout", "8", timeout_s=60)
    booted_s = time.monotonic() - px4.started_at
    err = ra._progress_free(early.stderr)
    reasons = sorted(set(_reasons_in_log(px4)))
    assert ra.PX4_READY_LINE not in px4.log(), f"PX4 became ready within {booted_s:.0f} s: nothing was tested"
    assert reasons, f"PX4 printed no arming refusal in {booted_s:.0f} s:\n{px4.tail()}"
    if early.returncode != 1:
        problems.append(f"not ready: exit {early.returncode}, not 1")
    if "Traceback" in early.stderr:
        problems.append("a traceback")
    if not [r for r in reasons if r[:30].lower() in err.lower()]:
        problems.append(f"none of PX4's own reasons {reasons} reached the user")
    if not re.search(r"\bwait", err, re.I):
        problems.append("the user is not told that the bridge waits")
    if early.wall_s < 8.0:
        problems.append(f"gave up after {early.wall_s:.1f} s, before --ready-timeout 8")
    if early.tlog is not None:
        sent, rejected, _, _ = _arm_commands(early.tlog)
        if early.tlog.ever_armed():
            problems.append("armed although PX4 was not ready")
        if rejected < 1:
            problems.append(f"no TEMPORARILY_REJECTED arming in the tlog ({sent} arm commands sent)")
    if early.summary is None or early.summary.get("outcome") != "aborted":
        problems.append(f"summary.json outcome {early.summary and early.summary.get('outcome')!r}, not 'aborted'")
    # the guard the shared PX4 gets before each test (conftest._reboot_if_dirty) sees this boot unready
    armable, failing = px4.preflight_check()
    if armable and ra.PX4_READY_LINE not in px4.log():
        problems.append(f"PX4's own pre-arm check (commander check) passed while PX4 was not ready (its last "
                        f"reasons: {failing})")
    if problems:
        problems.append("[early attempt]" + early.describe())

    started_s = time.monotonic() - px4.started_at
    assert ra.PX4_READY_LINE not in px4.log(), "PX4 was ready before the flight: its readiness wait is untested"
    flight = ra.fly(px4, mission, tmp_path / "flight")
    figures = ra.flight_figures(flight)
    if flight.tlog is not None:
        sent, rejected, refused_t, accepted_t = _arm_commands(flight.tlog)
        figures.update(arm_commands=sent, arm_refusals=rejected,
                       arm_accepted_after_boot_s=accepted_t and round(accepted_t - px4.started_at_unix, 1))
        # the bridge waits for PX4's own readiness signal (SYS_STATUS PREARM_CHECK, MAVSDK's
        # is_armable) before its first request: at 1 Hz without it, a cold boot refused 31 (one
        # refusal is allowed: PX4's health bit and its arming check are two reads of one state)
        if rejected > 1 or not accepted_t:
            problems.append(f"{sent} arm commands, {rejected} refused: the bridge did not wait for PX4's pre-arm "
                            "checks (SYS_STATUS PREARM_CHECK)")
    figures.update(started_after_boot_s=round(started_s, 1),
                   px4_refusals=reasons, early_exit=early.returncode, early_gave_up_after_s=round(early.wall_s, 1),
                   early_stderr=[line for line in err.splitlines() if line.strip()][-4:])
    ra.record_figures("px4 fresh boot: pid attitude", figures)
    if not re.search(r"\bwait", ra._progress_free(flight.stderr), re.I):
        problems.append("the flight did not say it waits for PX4's readiness")
    flight_problems = ra.flight_problems(flight, targets=False)
    if flight_problems and _px4_own_takeoff_failed(flight):
        # Seen on a fresh boot (2026-12-17 15:40 UTC, and likely stop 18's CI failure): PX4 armed
        # with its altitude estimate still wandering (HOME_POSITION.altitude 31.9-33.3 m within
        # 20 s on the ground), then its own TAKEOFF mode climbed for 40 s without its estimate
        # leaving the ground. The bridge's part was sound: it timed out and handed PX4 back to
        # Hold, confirmed. What PX4 flies by itself is not under test here: a warning, not a failure.
        assert not problems, "\n".join(problems)
        ra.warn(ra.TargetMissedWarning(f"px4 fresh boot: PX4's own take-off did not climb "
                                       f"({flight.summary.get('reason')}); the bridge handed back to Hold"))
        return
    if flight_problems:
        problems += flight_problems + ["[flight]" + flight.describe()]
    assert not problems, "\n".join(problems)
    ra.assert_flight_ok(flight)  # the targets: warned about, or failed beyond the regression bounds


def _px4_own_takeoff_failed(flight) -> bool:
    """The bridge timed out on PX4's own take-off (PX4 still in its TAKEOFF mode) and handed back
    to Hold with PX4's confirmation."""
    s = flight.summary or {}
    reason, hand_back = str(s.get("reason") or ""), s.get("hand_back") or {}
    return (s.get("outcome") == "aborted" and "waiting for the takeoff" in reason and "mode TAKEOFF" in reason
            and hand_back.get("confirmed") is True and flight.returncode == 1)


@pytest.mark.parametrize("controller,interface", ra.pairings("px4"))
def test_mission_on_ready_px4(px4, tmp_path, controller, interface):
    """The PID and the HOSMC waypoint missions, attitude and rates interfaces, on the shared PX4."""
    mission = ra.mission_file("px4", controller, tmp_path, interface)
    flight = ra.fly(px4, mission, tmp_path / "out")
    ra.record_figures(f"px4: {controller} {interface}", ra.flight_figures(flight))
    ra.assert_flight_ok(flight)
    if interface == "rates":
        # body rates + thrust, attitude ignored (SET_ATTITUDE_TARGET type_mask bit 7)
        assert flight.tlog.setpoint_type_masks and all(m & 0x80 for m in flight.tlog.setpoint_type_masks), \
            f"rates flight sent type_masks {flight.tlog.setpoint_type_masks}"


#: issue 22: on one PX4 boot, the best thesis controller's max deviation against PX4's estimate
#: (summary.json max_deviation_m) is at most this factor of PX4's own position controller's on the
#: same mission, beyond what the estimate's own movement explains (_estimate_wander_m). PX4 SIH's
#: GNSS estimate wanders by decimetres, so the 5 cm target cannot be met by any controller; "as
#: well as PX4 flies itself" can.
OWN_CONTROLLER_RATIO = 1.25


def _estimate_wander_m(summary) -> float:
    """How far PX4's estimate moved against the truth in a flight's settle window, the window
    max_deviation_m is taken over (the largest axis of summary.json ``estimate_error.p2p_m``); 0
    without the truth. A controller holding the estimate still follows that movement, so two
    flights' deviations against the estimate differ by up to this much whoever flies them: ci44
    (2026-12-25) had the best thesis controller at 0.169 m against PX4's own 0.133 m (1.27 x),
    with the estimate moving 0.115 m in PX4's own window; five earlier boots had 0.55-0.88 x."""
    p2p = ((summary or {}).get("estimate_error") or {}).get("p2p_m")
    return max(p2p) if p2p else 0.0


def test_px4_own_position_controller_beside_the_thesis_controllers(px4, tmp_path):
    """PX4's own position controller flies the same waypoint mission (controller "autopilot",
    interface "position": SET_POSITION_TARGET_LOCAL_NED, PX4's mc_pos_control in OFFBOARD) on the
    shared boot, after the thesis controllers' flights above (the PID attitude mission is flown
    here first when none flew on this boot): it completes, lands and disarms with only position
    targets sent, and the best thesis controller of the boot deviates at most
    OWN_CONTROLLER_RATIO times as much as PX4 itself against PX4's estimate, plus the larger of the
    two flights' estimate movement (the resolution of a comparison against a wandering estimate)."""
    thesis = [s for s in ra.boot_flights(px4) if s.get("controller") != "autopilot"]
    if not any(s.get("controller") == "pid" for s in thesis):
        pid = ra.fly(px4, ra.mission_file("px4", "pid", tmp_path, "attitude"), tmp_path / "pid")
        ra.record_figures("px4: pid attitude (beside PX4's own controller)", ra.flight_figures(pid))
        ra.assert_flight_ok(pid, targets=False)
        thesis.append(pid.summary)
    flight = ra.fly(px4, ra.mission_file("px4", "autopilot", tmp_path, "position"), tmp_path / "own")
    figures = ra.flight_figures(flight)
    own = (flight.summary or {}).get("max_deviation_m")
    best = min(thesis, key=lambda s: s["max_deviation_m"])
    figures.update(setpoint_types=flight.tlog and flight.tlog.setpoint_types,
                   thesis_on_this_boot=[{k: s.get(k) for k in ("controller", "interface", "final_error_m",
                                                               "max_deviation_m")} for s in thesis],
                   best_thesis=f"{best['controller']} {best['interface']}",
                   ratio_best_thesis_to_own=own and round(best["max_deviation_m"] / own, 3))
    wander = max(_estimate_wander_m(best), _estimate_wander_m(flight.summary))
    figures.update(estimate_wander_m=round(wander, 3))
    ra.record_figures("px4: autopilot position (PX4's own controller)", figures)
    ra.assert_flight_ok(flight)
    assert set(flight.tlog.setpoint_types) == {"SET_POSITION_TARGET_LOCAL_NED"}, figures
    assert flight.tlog.setpoint_type_masks == {2048}, figures  # yaw rate ignored, nothing else
    assert best["max_deviation_m"] <= OWN_CONTROLLER_RATIO * own + wander, figures


def _example(px4, script: str, tmp_path, timeout_s: float, *args) -> tuple[subprocess.CompletedProcess, dict]:
    r = px4.run([sys.executable, str(REPO_ROOT / "missions" / "examples" / script), *args], timeout_s, cwd=tmp_path)
    try:
        summary = json.loads(r.stdout[r.stdout.index("{"):])
    except ValueError:
        summary = {}
    return r, summary


def test_example_pymavlink_offboard_on_real_px4(px4, tmp_path):
    """missions/examples/pymavlink_offboard.py, as its docstring runs it, against the real PX4."""
    r, s = _example(px4, "pymavlink_offboard.py", tmp_path, 240, "--url", px4.url)
    ra.record_figures("px4: pymavlink_offboard.py", {k: s.get(k) for k in (
        "ok", "takeoff_relative_alt_m", "final_error_m", "final_mode", "setpoint_rate_hz", "offboard_s", "elapsed_s", "error")})
    assert r.returncode == 0 and s.get("ok"), f"exit {r.returncode}: {s}\n{r.stderr[-3000:]}"
    assert s["reached"] and s["disarmed"], s
    # left in a mode that arms again (PX4 returns to the last chosen mode after a landing)
    assert s["final_mode"][0] != ra.PX4_MAIN_MODE_OFFBOARD, s
    # its take-off check is relative to home (PX4's local origin lies ~1.2 m above the ground)
    assert s["takeoff_relative_alt_m"] >= 0.9 * s["takeoff_alt_m"], s


def test_example_mavsdk_offboard_on_real_px4(px4, tmp_path):
    """missions/examples/mavsdk_offboard.py (MAVSDK-Python 4) against the real PX4."""
    pytest.importorskip("mavsdk", reason="MAVSDK-Python (the test extra) is not installed")
    r, s = _example(px4, "mavsdk_offboard.py", tmp_path, 300, "--url", "udpin://0.0.0.0:14540", "--timeout", "60")
    ra.record_figures("px4: mavsdk_offboard.py", {
        "ok": s.get("ok"), "takeoff": s.get("takeoff"), "roll_error_deg": s.get("set_attitude", {}).get("roll_error_deg"),
        "yaw_rate_deg_s": s.get("set_attitude_rate", {}).get("yaw_rate_deg_s"),
        "final_error_m": s.get("set_position_ned", {}).get("final_error_m"), "error": s.get("error")})
    assert r.returncode == 0 and s.get("ok"), f"exit {r.returncode}: {s.get('error')}\n{r.stderr[-3000:]}"
    assert s["disarmed"] and s["landed"], s
    to = s["takeoff"]
    assert to["alt_m"] >= 0.95 * to["target_alt_m"], to  # relative to home, not -local z


def test_offboard_loss_px4_failsafe_after_bridge_killed(px4, tmp_path):
    """SIGKILL the bridge mid-flight: PX4 leaves OFFBOARD on its own within COM_OF_LOSS_T + 0.5 s,
    as a second client on the GCS link (UDP 14550) sees it. PX4 heartbeats at 1 Hz, so the
    heartbeat showing the new mode may come up to 1 s after the switch."""
    loss_t = px4.param_get("COM_OF_LOSS_T")
    watch = ra.Watcher(px4, px4.gcs_url, tmp_path / "gcs.jsonl")
    mission = ra.mission_file("px4", "pid", tmp_path, "attitude", duration_s=60.0)
    out = tmp_path / "out"
    stderr = open(tmp_path / "bridge.stderr", "w")
    bridge = px4.popen(ra.fly_argv(px4, mission, out), cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=stderr)
    try:
        on = watch.wait_for(lambda d: d["msg"] == "HEARTBEAT" and d["src"] == [1, 1]
                            and ra.px4_main_mode(d["custom_mode"]) == ra.PX4_MAIN_MODE_OFFBOARD
                            and d["base_mode"] & ra.MAV_MODE_FLAG_SAFETY_ARMED, 150, "armed OFFBOARD heartbeat")
        time.sleep(max(0.0, on["t"] + 3.0 - time.monotonic()))  # mid-flight, on the way to the waypoint
        assert bridge.poll() is None, f"the bridge ended before it was killed: {(tmp_path / 'bridge.stderr').read_text()[-2000:]}"
        t_kill, t_kill_unix = time.monotonic(), time.time()
        os.kill(bridge.pid, signal.SIGKILL)
        bridge.wait(5)
        left = watch.wait_for(lambda d: d["msg"] == "HEARTBEAT" and d["src"] == [1, 1] and d["t"] > t_kill
                              and ra.px4_main_mode(d["custom_mode"]) != ra.PX4_MAIN_MODE_OFFBOARD,
                              loss_t + 10, "heartbeat out of OFFBOARD after the bridge died")
        time.sleep(1.5)  # the heartbeats after
    finally:
        watch.stop()
        stderr.close()
    hbs = watch.heartbeats()
    last_off = max(d["t"] for d in hbs if d["t"] <= left["t"] and ra.px4_main_mode(d["custom_mode"]) == 6)
    modes = [d for d in watch.events("CURRENT_MODE") if d["t"] > t_kill]
    tlog = ra.TlogFlight(out / "flight.tlog") if (out / "flight.tlog").exists() else None
    last_sp = (t_kill_unix - tlog.setpoint_times[-1]) if tlog and tlog.setpoint_times else None
    figures = {"COM_OF_LOSS_T_s": loss_t, "mode_after": left["custom_mode"],
               "px4_main_mode_after": ra.px4_main_mode(left["custom_mode"]),
               "switch_seen_after_kill_s": round(left["t"] - t_kill, 3),
               "last_offboard_heartbeat_after_kill_s": round(last_off - t_kill, 3),
               "current_mode_after_kill": [(round(d["t"] - t_kill, 3), d.get("custom_mode")) for d in modes][:3],
               "last_logged_setpoint_before_kill_s": None if last_sp is None else round(last_sp, 3),
               "load": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    ra.record_figures("px4: offboard loss (bridge SIGKILLed)", figures)
    # the switch lies between the last OFFBOARD heartbeat and the first other one: the one seen
    # at most one heartbeat period (1 s) after it happened
    assert left["t"] - t_kill <= loss_t + 0.5 + 1.0, figures
    assert last_off - t_kill <= loss_t + 0.5, figures
    landed = px4.run([sys.executable, ra.__file__, "land", px4.url, "--timeout", "90"], 120)
    assert landed.returncode == 0, f"PX4 did not land and disarm after the failsafe: {landed.stdout[-2000:]}"
    final = json.loads(landed.stdout.strip().splitlines()[-1])
    assert ra.px4_main_mode(final["custom_mode"]) != ra.PX4_MAIN_MODE_OFFBOARD, final


@pytest.mark.ends_shared_autopilot
def test_link_lost_mid_flight_bridge_stops_at_once(px4, tmp_path):
    """PX4 dies mid-flight (SIGKILL): the bridge notices the silent link (no heartbeat for 3 s),
    exits 1 with a clear message, without spinning on the CPU meanwhile. (The shared PX4, after
    every other test of it (``ends_shared_autopilot``): it is marked dirty, a later user gets a new boot.)"""
    watch = ra.Watcher(px4, px4.gcs_url, tmp_path / "gcs.jsonl")
    mission = ra.mission_file("px4", "pid", tmp_path, "attitude", duration_s=60.0)
    out = tmp_path / "out"
    err_path = tmp_path / "bridge.stderr"
    with open(err_path, "w") as stderr:
        bridge = px4.popen(ra.fly_argv(px4, mission, out), cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=stderr)
        try:
            on = watch.wait_for(lambda d: d["msg"] == "HEARTBEAT" and d["src"] == [1, 1]
                                and ra.px4_main_mode(d["custom_mode"]) == ra.PX4_MAIN_MODE_OFFBOARD
                                and d["base_mode"] & ra.MAV_MODE_FLAG_SAFETY_ARMED, 200, "armed OFFBOARD heartbeat")
            time.sleep(max(0.0, on["t"] + 2.0 - time.monotonic()))
        finally:
            watch.stop()
        assert bridge.poll() is None, f"the bridge ended early: {err_path.read_text()[-2000:]}"
        cpu0 = ra.cpu_seconds(bridge.pid)
        t_stop = time.monotonic()
        px4.dirty = True
        px4.stop_autopilot(signal.SIGKILL)
        t_dead = time.monotonic()
        waited, code, cpu_total = ra.wait_with_rusage(bridge, 20.0)
    err = ra._progress_free(err_path.read_text())
    assert waited is not None, f"the bridge still runs 20 s after PX4 died:\n{err[-2000:]}"
    exit_after = t_dead - t_stop + waited
    cpu_after = cpu_total - cpu0
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    figures = {"exit": code, "exit_after_link_lost_s": round(exit_after, 2),
               "cpu_after_link_lost_s": round(cpu_after, 3), "cpu_fraction": round(cpu_after / max(exit_after, 1e-3), 3),
               "last_stderr": err.strip().splitlines()[-3:], "outcome": summary and summary.get("outcome"),
               "hand_back": summary and summary.get("hand_back"), "load": os.getloadavg()[0],
               "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    ra.record_figures("px4: link lost mid-flight (PX4 killed)", figures)
    assert code == 1, f"exit {code}, not 1 (aborted):\n{err[-2000:]}"
    assert "Traceback" not in err, err[-3000:]
    # UDP has no EOF: silence is the signal; 3 s without a heartbeat, noticed within a second
    assert exit_after <= 4.0 + 0.5, figures
    assert cpu_after <= 0.5 * exit_after, f"busy while the link was dead: {figures}"
    assert summary is not None and summary.get("outcome") == "aborted", figures
    assert summary.get("hand_back") is None or summary["hand_back"].get("confirmed") is False, figures
