"""The built-in SITL against a real PX4 v1.15.2 SIH: one scripted pymavlink session, run on both.

``px4_session.session(url, gcs_url)`` (tests/px4_session.py) boots-to-landing in one go: arming
tried once a second until accepted (readiness), commands on the ground, take-off, OFFBOARD with
and without setpoints, offboard loss, LAND; a type-18 client on the GCS port counts the
STATUSTEXTs it gets. The transcript of the emulator (a ``mavquad sitl`` process, realtime) is
checked on its own (``test_emulator_session_*``, no real autopilot needed) and compared with the
real PX4's (``test_emulator_matches_real_px4``, skipped with the reason where the archive or
``unshare`` is missing). Every difference is either fixed in the emulator or known — the streams
in :data:`KNOWN_NOT_EMULATED`, and what :func:`compare` allows for (readiness 5 s instead of ~36 s,
the origin's height that differs per real boot, PX4's "Preflight Fail" reports on some boots only)
— with the figures measured in docs/sitl_vs_px4.md.

Real-time cost: the real PX4's session ~85 s (36 s of it the boot), the emulator's ~45 s; the
module ~135 s.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

# wallclock (docs/results/test_suite.md): the emulator against a real PX4, which runs in real time only
pytestmark = pytest.mark.wallclock

import px4_session
import real_autopilots as ra

REPO_ROOT = Path(__file__).resolve().parents[1]
SESSION = Path(px4_session.__file__).resolve()
SESSION_TIMEOUT_S = 240.0

#: Without a private network namespace the emulator runs as PX4 instance 23 on the host (system id
#: forced to 1, as a real PX4).
EMULATOR_INSTANCE = 23
EMULATOR_GCS_PORT = 24573  # the GCS link's remote (PX4: 14550), off the ports other tests use

#: Messages a real PX4 v1.15.2 streams on the onboard link that the emulator does not (none of them
#: used by the bridge), with the rate measured [Hz]. Anything else PX4 streams must be in the
#: emulator's streams at the same rate (+-20 %).
KNOWN_NOT_EMULATED = {
    "TIMESYNC": 10.0, "DISTANCE_SENSOR": 10.0, "ESTIMATOR_STATUS": 1.0, "MISSION_CURRENT": 1.0,
    "OPEN_DRONE_ID_LOCATION": 1.0, "OPEN_DRONE_ID_SYSTEM": 1.0, "PING": 1.0, "VIBRATION": 0.5,
    "CURRENT_MODE": 0.5, "POSITION_TARGET_GLOBAL_INT": 5.9,  # the last only in auto modes
}
#: Replies and texts, not streams: their "rates" follow the script.
NOT_STREAMS = {"COMMAND_ACK", "COMMAND_LONG", "PARAM_VALUE", "STATUSTEXT", "AUTOPILOT_VERSION",
               "GPS_GLOBAL_ORIGIN", "BAD_DATA"}
RATE_TOLERANCE = 0.20


#: The failing checks real PX4 v1.15.2 SIH reported before ready (to a GCS link), on some boots.
PREFLIGHT_TEXTS = ("Preflight Fail: vertical velocity unstable", "Preflight Fail: horizontal velocity unstable")


# ----------------------------------------------------------------------------------------- helpers


def joined_texts(texts) -> list:
    """STATUSTEXTs (t, severity, text, id, chunk_seq) with PX4's chunks joined (same id)."""
    out, parts = [], {}
    for t, sev, text, msg_id, seq in texts:
        if msg_id == 0:
            out.append((t, sev, text))
            continue
        parts.setdefault(msg_id, []).append((seq, text))
        if len(text) < 50:
            out.append((t, sev, "".join(x for _, x in sorted(parts.pop(msg_id)))))
    return out


def status_changes(heartbeats) -> list:
    """(t, system_status) each time it changed."""
    out, last = [], None
    for t, status, *_ in heartbeats:
        if status != last:
            out.append((t, status))
            last = status
    return out


def streamed(rates: dict) -> dict:
    return {k: v for k, v in rates.items() if k not in NOT_STREAMS and not k.startswith("UNKNOWN")}


def run_session_subprocess(argv_prefix, url: str, gcs_url: str, timeout_s: float, run=None) -> dict:
    """The session as a script (``run(argv, timeout_s)`` runs it where the vehicle is: inside the
    real PX4's network namespace); its JSON transcript."""
    argv = [*argv_prefix, sys.executable, str(SESSION), url, gcs_url]
    if run is not None:
        p = run(argv, timeout_s)
    else:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=REPO_ROOT)
    assert p.returncode == 0, f"the session failed ({p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
    return json.loads(p.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------ the emulator side


def mavquad_sitl_argv() -> list:
    exe = Path(sys.executable).with_name("mavquad")
    return [str(exe), "sitl"] if exe.exists() else [sys.executable, "-m", "sitl"]


def _private_namespace():
    """A holder process in a fresh ``unshare -n`` (loopback up), or None where that is not allowed:
    there the emulator gets PX4's own ports and no other test's SITL (or another worktree running
    this test) can answer in its place."""
    if shutil.which("unshare") is None or shutil.which("nsenter") is None:
        return None
    holder = subprocess.Popen(["unshare", "-n", "sh", "-c", "ip link set lo up && exec sleep 100000"],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    # its own signal: the shell exec'ed sleep, so the loopback is up (not a guessed 0.3 s)
    deadline = time.monotonic() + 20.0
    while holder.poll() is None and time.monotonic() < deadline:
        try:
            if Path(f"/proc/{holder.pid}/comm").read_text().strip() == "sleep":
                return holder
        except OSError:
            pass
        time.sleep(0.02)
    if holder.poll() is None:
        os.killpg(holder.pid, signal.SIGKILL)
        holder.wait(10)
    return None


def _wait_listening(session: subprocess.Popen, timeout_s: float = 60.0) -> None:
    """Until the session script says its links are bound (px4_session.LISTENING on its stderr)."""
    line: list = []
    reader = threading.Thread(target=lambda: line.append(session.stderr.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not line or px4_session.LISTENING not in line[0]:
        raise AssertionError(f"the session did not start listening within {timeout_s:g} s "
                             f"(exit {session.poll()}): {line[0] if line else ''!r}")


_EMULATOR = {}
_EMULATOR_LOCK = threading.Lock()


@pytest.fixture(scope="module")
def emulator_transcript(tmp_path_factory):
    return emulator_transcript_once(tmp_path_factory)


def emulator_transcript_once(tmp_path_factory):
    """:func:`emulator_transcript_of_a_session`, once per test session (the real-PX4 comparison
    asks for it from a background thread, tests/conftest.py: hence a lock, not only a fixture)."""
    with _EMULATOR_LOCK:
        if "transcript" not in _EMULATOR:
            _EMULATOR["transcript"] = emulator_transcript_of_a_session(tmp_path_factory)
        return _EMULATOR["transcript"]


def emulator_transcript_of_a_session(tmp_path_factory):
    """The session against ``mavquad sitl`` (realtime, its defaults: readiness 5 s, home at local z +1.3),
    in a private network namespace on PX4's ports where possible, else as PX4 instance 23 on the host."""
    log = tmp_path_factory.mktemp("emulator") / "sitl.log"
    holder = _private_namespace()
    if holder is not None:
        enter = ["nsenter", "-t", str(holder.pid), "-n"]
        argv, url, gcs_url = mavquad_sitl_argv(), "udpin:127.0.0.1:14540", "udpin:127.0.0.1:14550"
    else:
        n = EMULATOR_INSTANCE
        enter = []
        argv = [*mavquad_sitl_argv(), "--instance", str(n), "--sysid", "1", "--gcs-remote",
                f"127.0.0.1:{EMULATOR_GCS_PORT}"]
        url, gcs_url = f"udpin:127.0.0.1:{14540 + n}", f"udpin:127.0.0.1:{EMULATOR_GCS_PORT}"
    # the session first (as the real PX4's: its client listens before PX4 sends anything), so that
    # it sees what is sent once at boot
    session = subprocess.Popen([*enter, sys.executable, str(SESSION), url, gcs_url], cwd=REPO_ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_listening(session)  # its own signal: both links bound (python + pymavlink start-up takes ~1 s)
    with open(log, "w") as out:
        proc = subprocess.Popen([*enter, *argv], cwd=REPO_ROOT, stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT)
    try:
        stdout, stderr = session.communicate(timeout=SESSION_TIMEOUT_S)
        assert session.returncode == 0, f"the session failed ({session.returncode}):\n{stdout[-2000:]}\n" \
                                        f"{stderr[-3000:]}\n{log.read_text()}"
        transcript = json.loads(stdout.strip().splitlines()[-1])
    finally:
        if session.poll() is None:
            session.kill()
            session.communicate()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        if holder is not None:
            os.killpg(holder.pid, signal.SIGKILL)
            holder.wait(10)
    return transcript


# ------------------------------------------------------------------------------ the real PX4 side

# The real PX4: the shared fixture ``px4_fresh`` (tests/real_autopilots.py, registered in
# tests/conftest.py): a fresh boot, not waited for readiness (the session measures it), ``.run``
# runs the session inside its private network namespace; skipped with the reason where the
# archive or ``unshare`` is missing.


# ------------------------------------------------------------------------- the emulator on its own


def test_emulator_session_readiness(emulator_transcript):
    e = emulator_transcript
    attempts = e["arm_attempts"]
    assert [r for _, r in attempts[:-1]] and {r for _, r in attempts[:-1]} == {1}, attempts  # TEMPORARILY_REJECTED
    assert attempts[-1][1] == 0 and 5.0 <= e["ready_boot_s"] <= 5.0 + 1.1, (attempts, e["ready_boot_s"])
    texts = [text for _, _, text in joined_texts(e["texts_before_ready"])]
    assert texts.count("Arming denied: Resolve system health failures first\t") == len(attempts) - 1, texts
    assert PREFLIGHT_TEXTS[0] in texts, texts  # the failing check, once
    assert [s for _, s in status_changes(e["heartbeats"])][:2] == [0, 3]  # UNINIT, then STANDBY
    boot = e["first_seen_boot_s"]  # the vehicle's clock
    assert boot["LOCAL_POSITION_NED"] < 0.5 and "ODOMETRY" in e["first_seen_s"]  # from boot
    assert boot["ATTITUDE"] == pytest.approx(0.95 * 5.0, abs=0.02), boot  # only once attitude is valid
    assert e["counts"]["GPS_GLOBAL_ORIGIN"] == 1  # once, not streamed


def test_emulator_session_frames_and_modes(emulator_transcript):
    e = emulator_transcript
    g = e["ground"]
    assert g["odometry"][3:] == [1.0, 1.0]  # frame_id, child_frame_id: MAV_FRAME_LOCAL_NED
    assert abs(g["home_xyz"][2] - 1.3) < 0.01 and abs(g["local_ned"][2] - 1.3) < 0.05  # origin above home
    assert abs(g["relative_alt_m"]) < 0.05
    assert e["acks"] == {"set_message_interval": 0, "request_message_autopilot_version": 0,
                         "request_message_home_position": 0, "arm_ready": 0, "nav_takeoff": 0}
    assert e["autopilot_version_received"]
    m = e["modes"]
    assert m["offboard_disarmed_no_setpoints"]["result"] == 0 and m["offboard_armed_no_setpoints"]["result"] == 1
    for name, change in m.items():
        if isinstance(change, dict) and change["result"] == 0:
            assert change["heartbeat_s"] is not None and change["heartbeat_s"] <= 1.1, (name, change)
    tk = e["takeoff"]
    assert abs(tk["relative_alt_m"] - e["params"]["MIS_TAKEOFF_ALT"]) < 0.3, tk
    assert abs(tk["home_z"] - tk["local_ned"][2] - tk["relative_alt_m"]) < 0.05, tk
    err = [a - b for a, b in zip(e["offboard_reached"], e["offboard_target"])]
    assert max(abs(v) for v in err) < 0.2, (e["offboard_reached"], e["offboard_target"])
    loss_t = e["params"]["COM_OF_LOSS_T"]
    assert loss_t - 0.1 <= e["offboard_loss"]["after_s"] <= loss_t + 1.3, e["offboard_loss"]  # 1 Hz heartbeat
    assert e["offboard_loss"]["mode"] == [3, 0]  # COM_OBL_RC_ACT 0 without sticks: POSCTL (descending)
    assert e["land"]["disarmed_after_s"] is not None
    assert e["type18_link"]["statustexts"] == 0 and e["type18_link"]["heartbeats"] > 10
    assert 0.95 <= e["rates_hz"]["HEARTBEAT"] <= 1.05  # strictly 1 Hz, nothing extra on mode changes


# ----------------------------------------------------------------------------- against real PX4


def compare(real: dict, emu: dict) -> list:
    """Every difference between the two transcripts that is neither fixed nor known, as text."""
    bad = []

    def check(ok: bool, what: str) -> None:
        if not ok:
            bad.append(what)

    # readiness: refused (TEMPORARILY_REJECTED) with the same words, then accepted
    for name, t in (("real", real), ("emulator", emu)):
        check(t["ready_s"] is not None and t["arm_attempts"][-1][1] == 0, f"{name}: never ready")
        check({r for _, r in t["arm_attempts"][:-1]} == {1}, f"{name}: early arming results {t['arm_attempts']}")
    rt = {x for _, _, x in joined_texts(real["texts_before_ready"])}
    et = {x for _, _, x in joined_texts(emu["texts_before_ready"])}
    denied = "Arming denied: Resolve system health failures first\t"
    check(denied in rt and denied in et, f"denial text: real {sorted(rt)}, emulator {sorted(et)}")
    # real PX4 sends its failing check ("Preflight Fail: ...") on some boots only (2 of 4 measured);
    # the emulator sends the ones it did send, and nothing else. What real PX4 says as the accepted
    # arming happens ("Armed by external command", the logger's new ULog) can reach us before its
    # COMMAND_ACK, whose arrival is "ready" (seen 2026-12-17 15:18 UTC): the arming, not a text before it.
    allowed = {denied, *PREFLIGHT_TEXTS}
    arming = ("[logger]", "Armed by external command")
    check(et <= allowed and not {x for x in rt if not x.startswith(arming)} - allowed,
          f"texts before ready: real {sorted(rt)}, emulator {sorted(et)}")
    # UNINIT until ready, then STANDBY; real PX4's 1 Hz heartbeat can miss the STANDBY second when
    # the session's next arming attempt (one a second) is accepted within it: UNINIT, then ACTIVE
    real_status = [s for _, s in status_changes(real["heartbeats"])][:2]
    check(real_status in ([0, 3], [0, 4]) and [s for _, s in status_changes(emu["heartbeats"])][:2] == [0, 3],
          f"system_status UNINIT then STANDBY (real {real_status})")
    for name, t in (("real", real), ("emulator", emu)):
        boot = t["first_seen_boot_s"]
        check(boot["LOCAL_POSITION_NED"] < 3.0 and "ODOMETRY" in t["first_seen_s"], f"{name}: position from boot {boot}")
        frac = boot["ATTITUDE"] / t["ready_boot_s"]  # the vehicle's clock
        check(0.85 <= frac <= 1.0, f"{name}: ATTITUDE first at {boot['ATTITUDE']} s of ready {t['ready_boot_s']} s")
        check(t["counts"].get("GPS_GLOBAL_ORIGIN") == 1, f"{name}: GPS_GLOBAL_ORIGIN {t['counts'].get('GPS_GLOBAL_ORIGIN')}x")

    # the message set and rates on the onboard link
    r, e = streamed(real["rates_hz"]), streamed(emu["rates_hz"])
    for msg, hz in sorted(r.items()):
        if msg in KNOWN_NOT_EMULATED:
            check(msg not in e, f"{msg} is emulated now: take it out of KNOWN_NOT_EMULATED")
            continue
        check(msg in e, f"{msg}: real PX4 streams it at {hz} Hz, the emulator not")
        if msg in e:
            check(abs(e[msg] - hz) <= RATE_TOLERANCE * hz, f"{msg}: real {hz} Hz, emulator {e[msg]} Hz")
    for msg in sorted(set(e) - set(r)):
        bad.append(f"{msg}: the emulator streams it at {e[msg]} Hz, real PX4 not")

    # COMMAND_ACK results, mode numbers, timing of mode changes
    check(real["acks"] == emu["acks"], f"ACKs: real {real['acks']}, emulator {emu['acks']}")
    check(real["autopilot_version_received"] and emu["autopilot_version_received"], "AUTOPILOT_VERSION on request")
    check(real["request_message_order"] == emu["request_message_order"],
          f"REQUEST_MESSAGE: real {real['request_message_order']}, emulator {emu['request_message_order']}")
    for name, rm in real["modes"].items():
        em = emu["modes"].get(name)
        if not isinstance(rm, dict):
            check(em is not None and (rm is None) == (em is None) and (rm is None or abs(rm - em) <= 1.1),
                  f"{name}: real {rm}, emulator {em}")
            continue
        check(rm["result"] == em["result"], f"{name}: ACK real {rm['result']}, emulator {em['result']}")
        if rm["result"] == 0:  # the next 1 Hz heartbeat shows it, on both (real PX4's beat jitters
            # on a busy machine: 1.18 s seen)
            check(rm["heartbeat_s"] is not None and em["heartbeat_s"] is not None
                  and rm["heartbeat_s"] <= 1.3 and em["heartbeat_s"] <= 1.1,
                  f"{name}: heartbeat shows it after real {rm['heartbeat_s']} s, emulator {em['heartbeat_s']} s")
    check(real["heartbeat_mode_on_ground"] == emu["heartbeat_mode_on_ground"] == [4, 3], "boot mode AUTO.LOITER")
    modes_seen = {tuple(h[2:4]) for h in real["heartbeats"]}, {tuple(h[2:4]) for h in emu["heartbeats"]}
    check(modes_seen[0] == modes_seen[1],
          f"modes in the heartbeat: real {sorted(modes_seen[0])}, emulator {sorted(modes_seen[1])}")
    for name, t in (("real", real), ("emulator", emu)):
        check(0.95 <= t["rates_hz"]["HEARTBEAT"] <= 1.05, f"{name}: HEARTBEAT at {t['rates_hz']['HEARTBEAT']} Hz")

    # offboard loss: failsafe after COM_OF_LOSS_T, seen in the next heartbeat
    for name, t in (("real", real), ("emulator", emu)):
        loss_t, after = t["params"]["COM_OF_LOSS_T"], t["offboard_loss"]["after_s"]
        check(after is not None and loss_t - 0.1 <= after <= loss_t + 1.3, f"{name}: left OFFBOARD {after} s after "
                                                                      f"the last setpoint (COM_OF_LOSS_T {loss_t})")
    check(real["offboard_loss"]["mode"] == emu["offboard_loss"]["mode"] == [3, 0],  # COM_OBL_RC_ACT 0: POSCTL
          f"offboard-loss mode: real {real['offboard_loss']['mode']}, emulator {emu['offboard_loss']['mode']}")

    # the local frame: origin above home, heights relative to home, LOCAL_NED setpoints in it
    for name, t in (("real", real), ("emulator", emu)):
        g, tk = t["ground"], t["takeoff"]
        check(g["odometry"][3:] == [1.0, 1.0], f"{name}: ODOMETRY frames {g['odometry'][3:]}")
        # the origin's height varies per real boot (home z measured -0.1 .. +1.5 m): only consistency
        check(abs(g["local_ned"][2] - g["home_xyz"][2]) < 0.5,
              f"{name}: on the ground local z {g['local_ned'][2]}, home z {g['home_xyz'][2]}")
        check(abs(g["relative_alt_m"]) < 0.6, f"{name}: relative_alt on the ground {g['relative_alt_m']}")
        check(abs(tk["relative_alt_m"] - t["params"]["MIS_TAKEOFF_ALT"]) < 0.6,
              f"{name}: {tk['relative_alt_m']} m above home after the take-off")
        check(abs(tk["home_z"] - tk["local_ned"][2] - tk["relative_alt_m"]) < 0.5, f"{name}: take-off frames {tk}")
        err = max(abs(a - b) for a, b in zip(t["offboard_reached"], t["offboard_target"]))
        check(err < 0.6, f"{name}: LOCAL_NED setpoint {t['offboard_target']} reached {t['offboard_reached']}")
        if t["land"]["disarmed_after_s"] is None and name == "real":
            # A fresh SIH boot's altitude estimate can wander (docs/real_autopilots.md): PX4's land
            # detector then never sees the ground, and PX4 itself, not the protocol, keeps it armed.
            # Seen once (2026-12-17, a fresh clone's serial suite): 30 s after LAND its estimate
            # still said 0.63 m above home. Only that case is a warning; any other is a difference.
            above = tk["home_z"] - t["land"]["local_ned"][2]
            if above > 0.3:
                ra.warn(ra.TargetMissedWarning(f"real PX4 not disarmed 30 s after LAND: its own estimate still "
                                               f"{above:.2f} m above home (the fresh boot's wandering altitude)"))
            else:
                check(False, f"{name}: not disarmed after LAND")
        else:
            check(t["land"]["disarmed_after_s"] is not None, f"{name}: not disarmed after LAND")
        check(t["type18_link"]["statustexts"] == 0 and t["type18_link"]["heartbeats"] > 10,
              f"{name}: type-18 link got {t['type18_link']}")
    return bad


def test_emulator_matches_real_px4(px4_fresh, tmp_path_factory):
    real = run_session_subprocess([], px4_fresh.url, px4_fresh.gcs_url, SESSION_TIMEOUT_S, run=px4_fresh.run)
    emulator_transcript = emulator_transcript_once(tmp_path_factory)
    ra.say("real PX4 transcript: " + json.dumps(real))
    ra.say("emulator transcript: " + json.dumps(emulator_transcript))
    bad = compare(real, emulator_transcript)
    assert not bad, "the emulator differs from real PX4 v1.15.2:\n  " + "\n  ".join(bad)
