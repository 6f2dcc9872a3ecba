"""PX4's own log: ``mavquad plot FLIGHT.ulg`` and ``mavquad plot flight.tlog --ulog FLIGHT.ulg``.

Two kinds of test:

* on ``tests/data/px4_sih_offboard.{ulg,tlog}``, one real PX4 v1.15.2 SIH flight (PID, attitude
  interface, 8 s of OFFBOARD) cut down by ``tests/data/trim_flight_logs.py``: the reader, the clock
  alignment and the latency, everywhere, with no autopilot;
* on the session's real PX4 (fixture ``px4``): the newest ULog it wrote, which after
  ``tests/test_real_px4.py`` is one of its flights (``RealAutopilot.delete_flight_logs`` keeps
  the newest), with that flight's tlog from the session's tmp directories. Only when the session
  has none (this file run alone) is one short mission flown here. Skipped, with the reason, where
  the autopilot archives are absent.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from mavquad.cli import main
from mavquad.flightlog import record_from_tlog
from mavquad.overlay import ClockMap, build_overlay, match_latency, response_lag_s
from mavquad.plots import FIGURE_NAMES
from mavquad.ulog import is_ulog, read_topics, record_from_ulog

DATA = Path(__file__).resolve().parent / "data"
ULG = DATA / "px4_sih_offboard.ulg"
TLOG = DATA / "px4_sih_offboard.tlog"


# ------------------------------------------------------------------ the reader, on the fixture

def test_fixture_is_a_real_px4_ulog_of_a_few_hundred_kb():
    assert is_ulog(ULG) and not is_ulog(TLOG)
    assert ULG.stat().st_size < 400_000 and TLOG.stat().st_size < 400_000
    topics = read_topics(ULG)
    for name in ("vehicle_status", "vehicle_local_position", "vehicle_attitude", "vehicle_attitude_setpoint",
                 "actuator_outputs"):
        assert name in topics, name


def test_ulog_record_is_the_offboard_segment_in_the_thesis_frame():
    r = record_from_ulog(ULG)
    assert r.meta["segment"] == "offboard"
    assert 7.0 < r.t_s[-1] < 8.5  # the mission's 8 s of OFFBOARD
    assert r.t_s[0] == pytest.approx(0.0, abs=0.05)
    np.testing.assert_allclose(r.position_m[0], 0.0, atol=0.05)  # relative to where OFFBOARD began
    assert np.isnan(r.reference_position_m).all()  # a ULog knows no waypoint
    # The PID stepped to (1, 1, 1) from the take-off point: east, north and up, in ENU
    assert r.position_m[-1, 0] > 0.5 and r.position_m[-1, 1] > 0.5
    # In flight: the four motors between idle and full, near hover (SIH, 1 kg)
    f = r.motor_forces_N[len(r) // 2]
    assert np.all(f > 0.5) and np.all(f < r.motor_forces_N.max() + 1e-9)
    assert np.isfinite(r.body_rates_rad_s).all() and np.isfinite(r.euler_rad).all()


def test_ulog_and_tlog_of_one_flight_agree():
    # Two decoders, one flight: PX4's estimate as it logged it and as it streamed it over MAVLink.
    u, t = record_from_ulog(ULG), record_from_tlog(TLOG)
    assert abs(u.t_s[-1] - t.t_s[-1]) < 0.5
    ut = np.interp(t.t_s, u.t_s, u.position_m[:, 0]), np.interp(t.t_s, u.t_s, u.position_m[:, 1])
    sel = t.t_s > 1.0
    np.testing.assert_allclose(ut[0][sel], t.position_m[sel, 0], atol=0.1)
    np.testing.assert_allclose(ut[1][sel], t.position_m[sel, 1], atol=0.1)
    np.testing.assert_allclose(np.interp(t.t_s[sel], u.t_s, u.euler_rad[:, 0]), t.euler_rad[sel, 0], atol=0.05)


# ------------------------------------------------------------------ the alignment, pure

def test_clock_map_recovers_offset_and_drift_under_random_delays():
    rng = np.random.default_rng(1)
    px4 = np.sort(rng.uniform(40.0, 80.0, 4000))
    wall = 1.8e9 + px4 * 1.011 + rng.exponential(0.004, px4.size) + (rng.random(px4.size) < 0.05) * 0.2
    m = ClockMap.from_pairs(wall, px4)
    probe = np.linspace(45.0, 75.0, 50)
    err = m.px4_time_s(1.8e9 + probe * 1.011) - probe
    assert np.abs(err).max() < 0.002  # the fastest deliveries of each 0.5 s
    assert m.drift() == pytest.approx(0.011 / 1.011, rel=0.05)


def test_match_latency_takes_the_latest_equal_setpoint():
    t = np.arange(0.0, 1.0, 0.004)
    v = np.column_stack([np.sin(7 * t), np.cos(5 * t)])
    v[100:110] = v[100]  # a repeated setpoint: the latest copy is the one PX4 took
    px4_t = t[[20, 60, 109]] + 0.003
    lat = match_latency(t, v, px4_t, v[[20, 60, 109]])
    np.testing.assert_allclose(lat, 0.003, atol=1e-9)
    assert np.isnan(match_latency(t, v, np.array([0.5]), np.array([[9.0, 9.0]])))[0]


def test_response_lag_finds_a_known_delay():
    t = np.arange(0.0, 6.0, 0.01)
    sp = np.column_stack([np.sin(2 * t), np.sin(3 * t + 1)])
    att = np.column_stack([np.sin(2 * (t - 0.12)), np.sin(3 * (t - 0.12) + 1)])
    assert response_lag_s(t, sp, t, att) == pytest.approx(0.12, abs=0.006)


def test_overlay_of_the_fixture_matches_every_px4_setpoint():
    o = build_overlay(TLOG, ULG)
    s = o.summary
    assert s["interface"] == "attitude"
    assert s["latency"]["matched"] == s["px4_setpoint_samples"] > 100
    # sent -> taken by PX4: a few ms apart on PX4's clock (its SIH clock steps by 4 ms), except
    # in the ~1.5 s of this loaded-machine flight when the telemetry queued (the bound is then loose)
    assert abs(s["latency"]["median_ms"]) < 10.0
    assert s["latency"]["max_ms"] < 400.0
    assert 20.0 < s["attitude_response_lag_ms"] < 400.0
    assert 0.0 < s["clock"]["px4_clock_slower_than_wall_percent"] < 5.0
    assert s["clock"]["px4_clock_step_ms"] == 4.0  # SIH's lockstep clock


# ------------------------------------------------------------------ the command line

def test_cli_plot_ulog_writes_metrics_and_figures(tmp_path, capsys):
    assert main(["plot", str(ULG), "--out", str(tmp_path), "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    m = json.loads(out[0])
    assert m["segment"] == "offboard" and m["final_error_m"] is None  # no reference in a ULog
    assert 5.0 < m["max_tilt_deg"] < 45.0 and m["chattering_n_per_s"] > 0
    assert json.loads((tmp_path / "metrics_from_ulog.json").read_text()) == m
    assert (tmp_path / "record_from_ulog.csv").stat().st_size > 0
    for name in (*FIGURE_NAMES, "attitude_setpoint.png"):
        assert (tmp_path / f"ulog_{name}").stat().st_size > 10_000, name


def test_cli_plot_tlog_with_ulog_overlays_and_says_the_latency(tmp_path, capsys):
    assert main(["plot", str(TLOG), "--ulog", str(ULG), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "bridge -> PX4    at most median" in out and "attitude lag" in out and "in PX4's log" in out, out
    s = json.loads((tmp_path / "overlay.json").read_text())
    assert s["latency"]["matched"] > 100 and s["ulog"] == str(ULG)
    assert (tmp_path / "attitude_overlay.png").stat().st_size > 20_000
    m = json.loads((tmp_path / "metrics_from_tlog.json").read_text())
    assert m["ulog_overlay"]["latency"]["matched"] == s["latency"]["matched"]
    # PX4's side of the same flight, with the bridge's reference: the same tracking within a few cm
    u = json.loads((tmp_path / "metrics_from_ulog.json").read_text())
    assert u["reference"] == "from the tlog"
    assert u["final_error_m"] == pytest.approx(m["final_error_m"], abs=0.05)
    assert (tmp_path / "ulog_position.png").exists()


@pytest.mark.parametrize("argv, needle", [
    (["plot", str(ULG), "--ulog", str(ULG)], "--ulog goes with a tlog"),
    (["plot", str(TLOG), "--ulog", str(TLOG)], "not a ULog"),
    (["plot", str(TLOG), "--ulog", "/nonexistent.ulg"], "no such file"),
])
def test_cli_plot_ulog_bad_input_is_a_clean_error(tmp_path, capsys, argv, needle):
    assert main(argv + ["--out", str(tmp_path)]) == 2
    assert needle in capsys.readouterr().err


def test_a_broken_ulog_is_a_clean_error(tmp_path, capsys):
    bad = tmp_path / "cut.ulg"
    bad.write_bytes(ULG.read_bytes()[:3000])  # header and a few definitions, no data
    assert main(["plot", str(bad), "--out", str(tmp_path)]) == 2
    assert "mavquad: error:" in capsys.readouterr().err


# ------------------------------------------------------------------ on the session's real PX4

def _tlog_span_unix(path: Path) -> tuple[float, float] | None:
    from mavquad.tlog import iter_tlog_records

    first = last = None
    for rec in iter_tlog_records(path):
        first = rec.t_unix_s if first is None else first
        last = rec.t_unix_s
    return None if first is None else (first, last)


def _tlog_of(ulog: Path, search_dirs) -> Path | None:
    """The tlog of the completed ``mavquad fly`` flight (summary.json beside it) that PX4's ULog
    ``ulog`` recorded: its records around the time PX4 closed the ULog, at disarm."""
    closed = ulog.stat().st_mtime
    best = None
    for d in search_dirs:
        for tlog in Path(d).rglob("flight.tlog"):
            if abs(tlog.stat().st_mtime - closed) > 600:
                continue
            try:
                completed = json.loads((tlog.parent / "summary.json").read_text()).get("outcome") == "completed"
            except (OSError, ValueError):
                completed = False
            span = _tlog_span_unix(tlog) if completed else None
            if span and span[0] - 5 <= closed <= span[1] + 60:
                gap = abs(span[1] - closed)
                if best is None or gap < best[0]:
                    best = (gap, tlog)
    return None if best is None else best[1]


def _newest_pair(px4, search_dirs, why_not: list | None = None) -> tuple[Path, Path] | None:
    """The newest ULog of the session's PX4 that records a completed attitude-interface flight of
    the bridge, with that flight's tlog, or None. Not only the newest ULog: the shared boot's last
    flights before this test are an example script's (no tlog of ours) and a bridge SIGKILLed
    mid-flight, a position flight's setpoints are PX4's own, and a rates flight has no attitude
    setpoint to measure PX4's response lag on (ci71, 2026-12-25: this test flew a flight of its
    own, ~35 s of the shared PX4's chain, beside eight it could have read)."""
    import real_autopilots as ra

    why_not = [] if why_not is None else why_not  # why each newer ULog was not read
    for ulog in sorted(px4.flight_logs(), key=lambda p: p.stat().st_mtime, reverse=True)[:ra.NEWEST_LOGS_KEPT]:
        tlog = _tlog_of(ulog, search_dirs)
        if tlog is None:
            why_not.append(f"{ulog.name}: no completed flight's tlog")
            continue
        try:
            interface = build_overlay(tlog, ulog).interface
        except ValueError as e:  # not the same flight (a reboot between them), or no setpoint of ours
            why_not.append(f"{ulog.name}: {e}")
            continue
        if interface != "attitude":
            why_not.append(f"{ulog.name}: a {interface} flight")
            continue
        return ulog, tlog
    return None


def _session_flight(px4, tmp_path_factory, why_not: list | None = None) -> tuple[Path, Path, bool]:
    """(ULog, tlog, flown here) of one flight of the session's PX4 (_newest_pair); a flight of our
    own (8 s of the PID mission) only if the session flew none this test can read."""
    import real_autopilots as ra

    pair = _newest_pair(px4, [tmp_path_factory.getbasetemp()], why_not=why_not)
    if pair is not None:
        return pair[0], pair[1], False
    out = tmp_path_factory.mktemp("ulog_flight")
    mission = ra.mission_file("px4", "pid", out, "attitude", duration_s=8.0)
    flight = ra.fly(px4, mission, out / "out")
    ra.assert_flight_ok(flight, targets=False)
    deadline = time.monotonic() + 10  # PX4 closes the ULog at disarm
    while (pair := _newest_pair(px4, [out])) is None and time.monotonic() < deadline:
        time.sleep(0.5)
    assert pair is not None, f"no ULog in {px4.workdir} after the flight{flight.describe()}"
    return pair[0], pair[1], True


def _mavquad(*args, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    import real_autopilots as ra

    return subprocess.run(ra.mavquad_argv() + [str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout_s)


def test_real_px4_ulog_plotted_and_overlaid_on_its_tlog(px4, tmp_path, tmp_path_factory):
    # only the fixtures conftest's background runner gives (px4, tmp_path, tmp_path_factory): this
    # test joins the px4 chain there, after tests/test_real_px4.py, one of whose flights it reads
    import real_autopilots as ra

    why_not: list = []
    ulog, tlog, own = _session_flight(px4, tmp_path_factory, why_not)
    r = _mavquad("plot", ulog, "--out", tmp_path / "ulog", "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["segment"] == "offboard", m
    assert m["max_tilt_deg"] is not None and math.isfinite(m["max_tilt_deg"])
    for name in (*FIGURE_NAMES, "attitude_setpoint.png"):
        assert (tmp_path / "ulog" / f"ulog_{name}").exists(), name

    r = _mavquad("plot", tlog, "--ulog", ulog, "--out", tmp_path / "overlay", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)["ulog_overlay"]
    lat = s["latency"]
    # PX4 logs its setpoint at ~20 Hz; each logged one is a quaternion the bridge sent
    assert lat["matched"] >= 0.8 * s["px4_setpoint_samples"] > 20, s
    # on the loopback the link is faster than PX4's SITL clock step (SIH: 4 ms): -step..0
    step = s["clock"]["px4_clock_step_ms"] or 1.0
    assert -2 * step < lat["median_ms"] < 50.0, s
    assert s["attitude_response_lag_ms"] is not None
    assert (tmp_path / "overlay" / "attitude_overlay.png").exists()
    ra.record_figures("ulog_overlay", {
        "ulog": ulog.name, "own_flight": own, "not_read": why_not, "interface": s["interface"], "latency": lat,
        "attitude_response_lag_ms": s["attitude_response_lag_ms"], "clock": s["clock"],
        "load": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())})


def test_a_ulog_without_vehicle_attitude_is_plotted_with_what_it_has(tmp_path, monkeypatch, capsys):
    # A log of a boot that never got an attitude estimate: plotted, and the missing topic named.
    import mavquad.ulog as ulog_mod

    full = read_topics(ULG)
    partial = {k: v for k, v in full.items() if k != "vehicle_attitude"}
    r = record_from_ulog(ULG, topics=partial)
    assert r.meta["missing"] == ["vehicle_attitude"] and r.meta["sampled_on"] == "vehicle_local_position"
    assert np.isnan(r.euler_rad).all() and np.isfinite(r.position_m).all()
    monkeypatch.setattr(ulog_mod, "read_topics", lambda path, topics=ulog_mod.TOPICS: partial)
    assert main(["plot", str(ULG), "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "no vehicle_attitude in this ULog" in err and "Traceback" not in err
    assert (tmp_path / "ulog_position.png").stat().st_size > 0
    # with no position either, it is sampled on what is left
    r = record_from_ulog(ULG, topics={k: v for k, v in partial.items() if k != "vehicle_local_position"})
    assert r.meta["sampled_on"] == "vehicle_angular_velocity" and np.isnan(r.position_m).all()
    with pytest.raises(ValueError, match="nothing to plot"):
        record_from_ulog(ULG, topics={"vehicle_status": full["vehicle_status"]})
