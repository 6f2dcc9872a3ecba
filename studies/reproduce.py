"""``mavquad reproduce design1``: the thesis's Chapter 4 comparison (spec §9, rows D1-*).

Every (scenario, controller) run is built FROM a mission file of ``missions/thesis/``
(``mavquad.mission.load_mission`` and ``studies.direct.scenario_from_mission``, the conversion
``mavquad sim --mission`` makes) and goes through :func:`run_mission`, whose ``via``
argument selects how it is flown: ``"direct"`` (the in-process runner, the thesis's ideal
setting) or ``"mavlink"`` (the bridge and the embedded SITL in lockstep, as ``mavquad fly``;
``reproduce_design1(via="mavlink")`` flies every run both ways, MAVLink in each interface the
controller supports, and the table puts them side by side). The runs are spread over worker processes; each
worker computes the metrics (``mavquad.metrics``) and writes its figures (the thesis's
Figures 3–14); :func:`design1_checks` evaluates the spec §9 "Proposed check" of every D1
row on the metrics; :func:`write_report` writes ``design1.md`` and ``design1.json``.

:func:`tune_design1` is the tuning procedure the D1 missions' gains come from (docs/design1.md):
``python -m studies.reproduce tune``; :func:`tune_design1_sitl` is the same procedure with every
candidate flown through MAVLink on the embedded SITL: ``python -m studies.reproduce tune --via sitl``.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional

import numpy as np

#: The thesis missions (repository checkout; the package is installed editable).
MISSIONS_DIR = Path(__file__).resolve().parents[1] / "missions" / "thesis"
VIAS = ("direct", "mavlink")
#: The offboard interfaces a MAVLink run flies, each where the controller supports it.
MAVLINK_INTERFACES = ("attitude", "rates")
SETTLE_TIME_S = 10.0  # spec §9: "max dev" is over t >= 10 s
CONTROLLER_ORDER = ("hosmc", "smc", "pid")


@dataclass(frozen=True)
class Run:
    """One flight of a scenario: the mission file flown, and the variations a row needs."""

    label: str  # column of the table: "hosmc", "smc", "pid", or a variant's label
    mission: str  # file name in the missions directory
    saturate: Optional[bool] = None  # override sitl.ideal_actuators (None: the mission's)
    spec10_gains: bool = False  # fly the gains dataclass defaults (spec §10) instead of the file's
    overrides: tuple = ()  # ((gain field, value), ...) applied last (e.g. eta = 0 for sign())

    @property
    def key(self) -> tuple:
        return (self.mission, self.saturate, self.spec10_gains, self.overrides)


def _trio(stem: str, **kw) -> tuple:
    return (Run("hosmc", f"hosmc_{stem}.toml", **kw), Run("smc", f"smc_{stem}.toml", **kw),
            Run("pid", f"pid_tuned_{stem}.toml", **kw))


#: The spec §10 gains with sign() in every surface (D1-S with §10 gains: "the sign() variant
#: uses the same gains", spec §10.1).
_SIGN_HOSMC = (("eta_S_pos", (0.0, 0.0, 0.0)), ("eta_Sd_pos", (0.0, 0.0, 0.0)),
               ("eta_S_att", (0.0, 0.0, 0.0)), ("eta_Sd_att", (0.0, 0.0, 0.0)))
_SIGN_SMC = (("eta_pos", (0.0, 0.0, 0.0)), ("eta_att", (0.0, 0.0, 0.0)))
#: D1-I-lambda with the spec §10 gains: lambda_z 1 -> 3 (spec §9), x and y at §10's 1.
_LAMBDA_Z3 = (("lambda_pos", (1.0, 1.0, 3.0)),)


#: Spec §9 rows D1-* (and two [ADD] rows): id -> (what it is, its runs).
SCENARIOS: dict = {
    "D1-0": ("no wind, step to (1, 1, 1), 15 s, ideal actuators", _trio("waypoint")),
    "D1-0-sat": ("[ADD] D1-0 with saturating motors (F_i in [0, F_max]); the controllers' anti-windup on",
                 _trio("waypoint", saturate=True)),
    "D1-S": ("sign() instead of sat in every surface, Case II wind, 30 s, control at 1 kHz",
             (Run("hosmc", "hosmc_sign_wind_case2.toml"), Run("smc", "smc_sign_wind_case2.toml"))),
    "D1-I": ("Case I wind (RECON profile, forces on arms 1 and 4), 60 s", _trio("wind_case1")),
    "D1-I-m": ("Case I, HOSMC motor speeds (same run as D1-I)", (Run("hosmc", "hosmc_wind_case1.toml"),)),
    "D1-I-lambda": ("Case I, HOSMC with lambda_z raised x3", (Run("hosmc", "hosmc_wind_case1.toml"),
                                                              Run("hosmc_lz3", "hosmc_wind_case1_lambda_z3.toml"))),
    "D1-II": ("Case II wind (eq WII at the CoM), 60 s", _trio("wind_case2")),
    "D1-I-spec10": ("[ADD] D1-I with the spec §10 gains (the dataclass defaults) instead of the tuned ones",
                    _trio("wind_case1", spec10_gains=True)),
    "D1-II-spec10": ("[ADD] D1-II with the spec §10 gains (the dataclass defaults) instead of the tuned ones",
                     _trio("wind_case2", spec10_gains=True)),
    # Spec §9 specifies the §10 gains for every D1 row; the rows above without "-spec10" fly the
    # missions' tuned gains (docs/design1.md). These are the remaining rows as written.
    "D1-0-spec10": ("D1-0 with the spec §10 gains (spec §9 as written)", _trio("waypoint", spec10_gains=True)),
    "D1-S-spec10": ("D1-S with the spec §10 gains and every eta = 0 (spec §9 as written; control at 1 kHz)",
                    (Run("hosmc", "hosmc_sign_wind_case2.toml", spec10_gains=True, overrides=_SIGN_HOSMC),
                     Run("smc", "smc_sign_wind_case2.toml", spec10_gains=True, overrides=_SIGN_SMC))),
    "D1-I-m-spec10": ("D1-I-m with the spec §10 gains (same run as D1-I-spec10)",
                      (Run("hosmc", "hosmc_wind_case1.toml", spec10_gains=True),)),
    "D1-I-lambda-spec10": ("D1-I-lambda with the spec §10 gains: lambda_z 1 -> 3 (spec §9 as written)",
                           (Run("hosmc", "hosmc_wind_case1.toml", spec10_gains=True),
                            Run("hosmc_lz3", "hosmc_wind_case1.toml", spec10_gains=True, overrides=_LAMBDA_Z3))),
}
#: How each row is integrated: "continuous" (the controller at every RK4 stage, its states
#: with the plant: the thesis's simulation, spec §2.9) is the row's verdict; "sampled" (the
#: controller at the mission's rate_hz, zero-order hold, Euler states: a flight computer) is
#: reported beside it (docs/design1.md).
INTEGRATIONS = ("continuous", "sampled")

#: Thesis figure -> (scenario, run label, kind). kinds: pose (position + orientation),
#: motor_forces, motor_speeds, wind.
FIGURES = {
    "fig03_hosmc_sign_case2_pose.png": ("D1-S", "hosmc", "pose"),
    "fig04_smc_sign_case2_pose.png": ("D1-S", "smc", "pose"),
    "fig05_wind_case1.png": ("D1-I", "hosmc", "wind"),
    "fig06_hosmc_case1_pose.png": ("D1-I", "hosmc", "pose"),
    "fig07_hosmc_case1_motor_forces.png": ("D1-I", "hosmc", "motor_forces"),
    "fig08_smc_case1_pose.png": ("D1-I", "smc", "pose"),
    "fig09_pid_case1_pose.png": ("D1-I", "pid", "pose"),
    "fig10_wind_case2.png": ("D1-II", "hosmc", "wind"),
    "fig11_hosmc_case2_pose.png": ("D1-II", "hosmc", "pose"),
    "fig12_smc_case2_pose.png": ("D1-II", "smc", "pose"),
    "fig13_pid_case2_pose.png": ("D1-II", "pid", "pose"),
    "fig14_hosmc_case1_motor_speeds.png": ("D1-I", "hosmc", "motor_speeds"),
}


# ---------------------------------------------------------------------------------------------
# One run
# ---------------------------------------------------------------------------------------------

def load_run_mission(run: Run, missions_dir: Path = MISSIONS_DIR):
    """The mission of ``run`` (with the spec §10 gains swapped in if it asks for them)."""
    from mavquad.mission import load_mission

    mission = load_mission(Path(missions_dir) / run.mission)
    if run.spec10_gains:
        c = mission.controller
        mission = replace(mission, controller=replace(c, gains=c.entry.gains_type(), gains_given=()))
    if run.overrides:
        c = mission.controller
        mission = replace(mission, controller=replace(c, gains=replace(c.gains, **dict(run.overrides))))
    return mission


def run_mission(mission, via: str = "direct", saturate: Optional[bool] = None, integration: Optional[str] = None):
    """Fly one mission; returns ``(FlightRecord, status, reason)``.

    ``via``: ``"direct"`` flies the mission's controller in-process on the thesis physics
    (``studies.direct.fly`` on ``scenario_from_mission``: start hovering at the origin, the
    mission's actuators unless ``saturate`` overrides them).
    ``"mavlink"`` flies it as ``mavquad fly`` does: the bridge, MAVLink bytes over the loopback
    link, the embedded SITL in lockstep (takeoff under the autopilot, the mission relative to
    where offboard control begins, the SITL's saturating, lagging motors whatever ``saturate``
    says; always sampled at the mission's rate, whatever ``integration`` says), in the mission's interface, with SERVO_OUTPUT_RAW at the control rate so that the
    motor forces (chattering, effort) are measured at every step. A safety abort (geofence,
    tilt, link) is a status "aborted" with no record.
    """
    if via not in VIAS:
        raise ValueError(f"via {via!r} is not available; choose from {', '.join(VIAS)}")
    if via == "mavlink":
        from mavquad.link.connection import LinkError
        from mavquad.offboard import SafetyAbort
        from sitl.embedded import fly_embedded

        try:
            record, _ = fly_embedded(mission, servo_output_hz=mission.controller.rate_hz)
        except (LinkError, SafetyAbort) as e:
            return None, "aborted", str(e)
        return record, "completed", ""
    from studies.direct import fly, scenario_from_mission

    scenario, controller = scenario_from_mission(mission, saturate=saturate, integration=integration)
    result = fly(controller, scenario)
    return result.record, result.status.value, result.reason


def _motor_speed_windows(record, windows=((10.0, 30.0), (40.0, 43.0), (50.0, 60.0)), trend_s: float = 1.0) -> dict:
    """Motor-speed deviation from its local trend (centred 1-s moving average) and its rate,
    RMS over all four motors, per window (spec §9 D1-I-m)."""
    t = np.asarray(record.t_s, dtype=float)
    w = np.asarray(record.motor_speeds_rad_s, dtype=float)
    if len(t) < 3 or not np.isfinite(w).all():
        return {}
    dt = float(np.median(np.diff(t)))
    n = max(1, int(round(trend_s / dt)))
    kernel = np.ones(n) / n
    pad = np.pad(w, ((n // 2, n - 1 - n // 2), (0, 0)), mode="edge")
    trend = np.column_stack([np.convolve(pad[:, i], kernel, mode="valid") for i in range(w.shape[1])])
    dev = w - trend
    rate = np.gradient(w, t, axis=0)
    out = {}
    for a, b in windows:
        sel = (t >= a) & (t <= b)
        if sel.sum() < 2:
            continue
        out[f"{a:g}-{b:g}"] = {"dev_rms_rad_s": float(np.sqrt(np.mean(dev[sel] ** 2))),
                               "rate_rms_rad_s2": float(np.sqrt(np.mean(rate[sel] ** 2))),
                               "min_rad_s": float(w[sel].min()), "max_rad_s": float(w[sel].max())}
    return out


_METRIC_KEYS = ("max_deviation_axis_m", "max_deviation_m", "rms_error_axis_m", "rms_error_m", "final_error_m",
                "settling_time_s", "chattering_n_per_s", "chattering_total_n_per_s", "control_effort_N2s",
                "max_tilt_deg", "min_motor_force_N", "max_motor_force_N", "negative_force_fraction")


def run_metrics(record, status: str, reason: str, mission) -> dict:
    """The table's metrics of one run (units in the names; lengths in metres). ``record`` None
    (an aborted MAVLink run): every number None."""
    from mavquad.metrics import chattering_window, flight_metrics

    if record is None:
        out = {k: None for k in _METRIC_KEYS}
        out["max_deviation_axis_m"] = out["rms_error_axis_m"] = [None, None, None]
        out["chattering_10_30_n_per_s"] = None
        out["all_finite"] = False
    else:
        m = flight_metrics(record, settle_time_s=SETTLE_TIME_S)
        out = {k: m[k] for k in _METRIC_KEYS}
        out["chattering_10_30_n_per_s"] = chattering_window(record, 10.0, 30.0)
        out["all_finite"] = bool(np.isfinite(record.position_m).all() and np.isfinite(record.motor_forces_N).all())
    out["status"], out["reason"] = status, reason
    out["mission"] = Path(mission.source).name
    out["controller"] = mission.controller.name
    out["rate_hz"] = mission.controller.rate_hz
    out["wind"] = mission.sitl.wind
    out["interface"] = mission.controller.interface
    meta = record.meta if record is not None else {}
    out["dt_s"] = meta.get("dt_s")
    out["integration"] = meta.get("integration")
    out["saturate"] = meta.get("saturate")
    out["gains"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(mission.controller.gains).items()}
    if mission.sitl.wind == "case1" and record is not None:
        out["motor_speed_windows"] = _motor_speed_windows(record)
    return out


def _downsample(record, every: int):
    from mavquad.record import FlightRecord

    return FlightRecord(**{k: np.asarray(getattr(record, k))[::every] for k in FlightRecord.ARRAYS},
                        meta=dict(record.meta))


def _pose_figure(record, path: Path, title: str) -> Path:
    """Thesis-style "Position and Orientation of Quad": x, y, z and phi, theta, psi vs time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    t = np.asarray(record.t_s)
    pos, ref, eul = np.asarray(record.position_m), np.asarray(record.reference_position_m), np.asarray(record.euler_rad)
    # Fixed margins, not layout="constrained": the constraint solver took half of the
    # figure's time (measured: 1.9 s -> 0.9 s a figure), for the same six panels.
    fig = Figure(figsize=(10.0, 6.5))
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.08, top=0.92, wspace=0.18, hspace=0.12)
    axes = fig.subplots(3, 2, sharex=True)
    for i, n in enumerate("xyz"):
        ax = axes[i, 0]
        ax.plot(t, pos[:, i], lw=1.2, label=n)
        ax.plot(t, ref[:, i], "--", lw=1.0, color="tab:red", label=f"{n} ref")
        ax.set_ylabel(f"{n} [m]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    for i, n in enumerate(("phi", "theta", "psi")):
        ax = axes[i, 1]
        ax.plot(t, np.degrees(eul[:, i]), lw=1.0, color="tab:green")
        ax.set_ylabel(f"{n} [deg]")
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s]")
    fig.suptitle(title)
    FigureCanvasAgg(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, format="png")
    return path


def _write_figure(record, kind: str, path: Path, title: str) -> Path:
    from mavquad import plots

    rec = _downsample(record, max(1, len(record.t_s) // 6000))
    rec.meta["controller"] = title
    if kind == "pose":
        return _pose_figure(rec, path, f"Position and orientation | {title} | wind: {rec.meta.get('wind')}")
    fn = {"motor_forces": plots.plot_motor_forces, "motor_speeds": plots.plot_motor_speeds,
          "wind": plots.plot_wind}[kind]
    return fn(rec, path)


def _job(args) -> tuple:
    """Worker: fly one run, compute its metrics, write its figures. Returns (key, metrics).

    ``via``: "direct:continuous", "direct:sampled" or "mavlink:INTERFACE"."""
    run, via, missions_dir, out_dir, figures = args
    mission = load_run_mission(run, missions_dir)
    via, _, how = via.partition(":")
    if via == "mavlink":  # "mavlink:rates": that interface instead of the mission's
        mission = replace(mission, controller=replace(mission.controller, interface=how))
    record, status, reason = run_mission(mission, via=via, saturate=run.saturate,
                                         integration=how if via == "direct" else None)
    metrics = run_metrics(record, status, reason, mission)
    metrics["via"] = via
    if out_dir is not None and record is not None:
        for name, kind, title in figures:
            _write_figure(record, kind, Path(out_dir) / "figures" / name, title)
    return (_mavlink_key(run), f"{via}:{how}") if via == "mavlink" else (run.key, f"{via}:{how}"), metrics


# ---------------------------------------------------------------------------------------------
# The whole design
# ---------------------------------------------------------------------------------------------

def reproduce_design1(out_dir: Optional[Path] = None, via: str = "direct", jobs: Optional[int] = None,
                      missions_dir: Path = MISSIONS_DIR, scenarios: Optional[tuple] = None) -> dict:
    """Run every D1 scenario; ``{"scenarios": {id: {label: metrics}}, "checks": ..., ...}``.

    ``out_dir``: where the figures go (``out_dir/figures/``); None writes nothing.
    ``jobs``: worker processes (default: the CPU count, at most 4; 1 runs in-process).
    """
    if via not in VIAS:
        raise ValueError(f"via {via!r} is not available; choose from {', '.join(VIAS)}")
    t0 = time.perf_counter()
    chosen = {k: v for k, v in SCENARIOS.items() if scenarios is None or k in scenarios}
    runs: dict = {}
    for sid, (_, rs) in chosen.items():
        for r in rs:
            runs.setdefault(r.key, r)
    figs: dict = {k: [] for k in runs}
    for name, (sid, label, kind) in FIGURES.items():
        if sid in chosen:
            r = next(r for r in chosen[sid][1] if r.label == label)
            num = name[3:5]
            figs[r.key].append((name, kind, f"{label}, {sid}" + (f" (thesis Fig. {int(num)})" if num.isdigit() else "")))
    # Longest first, so the pool's tail is short. Direct runs always (the thesis's setting,
    # and the checks); with via "mavlink" each run also through the bridge in every interface
    # its controller supports, MAVLink figures left out (the direct ones are the thesis's).
    # The figures are the continuous runs' (the thesis's simulation).
    order = sorted(runs, key=lambda k: -_duration(runs[k], missions_dir))
    args = [(runs[k], f"direct:{how}", Path(missions_dir), out_dir if how == "continuous" else None,
             figs[k] if how == "continuous" else []) for k in order for how in INTEGRATIONS]
    if via == "mavlink":
        mavlink_runs = {_mavlink_key(r): r for r in runs.values()}  # saturate: the SITL's own
        for k in sorted(mavlink_runs, key=lambda k: -_duration(mavlink_runs[k], missions_dir)):
            r = mavlink_runs[k]
            for itf in _interfaces(r, missions_dir):
                args.insert(0, (r, f"mavlink:{itf}", Path(missions_dir), None, []))
    results = run_jobs(_job, args, jobs)
    # Each run: the continuous metrics at the top level (the verdict), the sampled ones beside.
    scen = {sid: {r.label: dict(results[(r.key, "direct:continuous")], sampled=results[(r.key, "direct:sampled")])
                  for r in rs} for sid, (_, rs) in chosen.items()}
    if via == "mavlink":
        for sid, (_, rs) in chosen.items():
            for r in rs:
                scen[sid][r.label]["mavlink"] = {
                    itf: results[(_mavlink_key(r), f"mavlink:{itf}")] for itf in MAVLINK_INTERFACES
                    if (_mavlink_key(r), f"mavlink:{itf}") in results}
    out = {"scenarios": scen, "descriptions": {sid: d for sid, (d, _) in chosen.items()},
           "via": via, "settle_time_s": SETTLE_TIME_S}
    out["checks"] = design1_checks(scen)
    sampled = design1_checks({sid: {k: m["sampled"] for k, m in runs.items()} for sid, runs in scen.items()})
    for row, c in out["checks"].items():
        c["sampled"] = {k: v for k, v in sampled[row].items() if k != "check"}
    out["integration"] = {"verdict": "continuous", "beside": "sampled"}
    out["runtime_s"] = time.perf_counter() - t0
    return out


def _mavlink_key(run: Run) -> tuple:
    """A MAVLink run's identity: the SITL's motors always saturate, so ``saturate`` is moot."""
    return (run.mission, run.spec10_gains)


def _interfaces(run: Run, missions_dir: Path) -> tuple:
    """The MAVLink interfaces ``run``'s controller supports, of MAVLINK_INTERFACES."""
    mission = load_run_mission(run, missions_dir)
    return tuple(i for i in MAVLINK_INTERFACES if i in mission.controller.entry.interfaces)


def _duration(run: Run, missions_dir: Path) -> float:
    try:
        from mavquad.mission import load_mission

        return load_mission(Path(missions_dir) / run.mission).duration_s
    except ValueError:
        return 0.0


def _axes(m: dict, key: str = "max_deviation_axis_m") -> list:
    v = m.get(key)
    return [math.inf if a is None else a for a in v] if v else [math.inf] * 3


def design1_checks(scen: dict) -> dict:
    """Spec §9 "Proposed check" of each D1 row on the measured metrics.

    ``{row: {"check": text, "passed": bool, "measured": {...}}}``; a row whose runs are
    missing is left out. The checks are the spec's, unchanged; whether the thesis claim
    holds is what they report (docs/design1.md discusses every one).
    """
    out: dict = {}

    def add(row, check, passed, **measured):
        out[row] = {"check": check, "passed": bool(passed), "measured": measured}

    for row, s in scen.items():
        base = row[:-len("-spec10")] if row.endswith("-spec10") else row
        if base == "D1-0":
            fe = {k: m["final_error_m"] for k, m in s.items()}
            add(row, "final error < 2 cm for all three; no NaN",
                all(m["status"] == "completed" and m["all_finite"] and m["final_error_m"] is not None
                    and m["final_error_m"] < 0.02 for m in s.values()), final_error_m=fe)
        elif base == "D1-0-sat":
            h = s.get("hosmc", {})
            add(row, "[ADD] with saturating motors the HOSMC (anti-windup on) does not diverge; final error < 2 cm",
                h.get("status") == "completed" and h.get("final_error_m") is not None and h["final_error_m"] < 0.02,
                status={k: m["status"] for k, m in s.items()},
                final_error_m={k: m["final_error_m"] for k, m in s.items()})
        elif base == "D1-S" and {"hosmc", "smc"} <= set(s):
            h, c = s["hosmc"], s["smc"]
            tv_ratio = h["chattering_10_30_n_per_s"] / c["chattering_10_30_n_per_s"]
            md_h, md_c = _axes(h), _axes(c)
            add(row, "motor-force total variation over 10-30 s: HOSMC <= 1/10 of SMC; HOSMC max dev < SMC max dev",
                tv_ratio <= 0.1 and h["max_deviation_m"] < c["max_deviation_m"],
                tv_ratio=tv_ratio, tv_hosmc_n_per_s=h["chattering_10_30_n_per_s"],
                tv_smc_n_per_s=c["chattering_10_30_n_per_s"],
                max_dev_hosmc_m=h["max_deviation_m"], max_dev_smc_m=c["max_deviation_m"],
                per_axis_hosmc_below_smc=[a < b for a, b in zip(md_h, md_c)])
        elif base == "D1-I" and "hosmc" in s:
            h = _axes(s["hosmc"])
            others = {k: _axes(m)[2] for k, m in s.items() if k != "hosmc"}
            add(row, "HOSMC x, y max dev < 1 cm and z max dev < 10 cm; HOSMC z max dev < SMC's and < PID's",
                h[0] < 0.01 and h[1] < 0.01 and h[2] < 0.10 and all(h[2] < v for v in others.values()),
                hosmc_max_dev_m=h, z_max_dev_others_m=others)
        elif base == "D1-I-m" and s["hosmc"].get("motor_speed_windows"):
            w = s["hosmc"]["motor_speed_windows"]
            b = w["10-30"]
            larger = {k: (w[k]["dev_rms_rad_s"] > b["dev_rms_rad_s"] and w[k]["rate_rms_rad_s2"] > b["rate_rms_rad_s2"])
                      for k in ("40-43", "50-60")}
            add(row, "motor-speed deviation from its local trend, and its rate, larger in 40-43 s and 50-60 s "
                "than in 10-30 s", all(larger.values()), windows=w, larger=larger)
        elif base == "D1-I-lambda" and len(s) >= 2:
            pts = sorted((m["gains"]["lambda_pos"][2], _axes(m)[2]) for m in s.values())
            add(row, "z max dev grows with lambda_z", all(b[1] > a[1] for a, b in zip(pts, pts[1:])),
                lambda_z_vs_z_max_dev_m=pts)
        elif base == "D1-II" and set(CONTROLLER_ORDER) <= set(s):
            h, c, p = (_axes(s[k]) for k in CONTROLLER_ORDER)
            rank = [a < b < d for a, b, d in zip(h, c, p)]
            smc_rms = _axes(s["smc"], "rms_error_axis_m")
            add(row, "ranking per axis of max dev HOSMC < SMC < PID; HOSMC max dev < 10 cm; SMC rms within 2-15 cm",
                all(rank) and max(h) < 0.10 and all(0.02 <= v <= 0.15 for v in smc_rms),
                ranking_per_axis=rank, hosmc_max_dev_m=h, smc_max_dev_m=c, pid_max_dev_m=p, smc_rms_m=smc_rms)
    return out


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------

def _cm(v) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{100 * v:.2f}"


def _num(v, nd: int = 2) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def markdown_table(result: dict) -> str:
    lines = ["# Design I reproduction (spec §9 rows D1-*)", "",
             "Each run twice: continuous (the controller at every RK4 stage, its states integrated with the plant, "
             "as the thesis simulated it: the verdict) and sampled at the mission's control rate (zero-order hold). ",
             f"via `{result['via']}`; metrics over t >= {result['settle_time_s']:g} s (max dev, RMS, chattering = "
             "total variation of the motor forces per second); control effort = integral of sum F_i^2 over the run.",
             ""]
    for sid, runs in result["scenarios"].items():
        lines += [f"## {sid}: {result['descriptions'][sid]}", "",
                  "| controller | status | max dev x / y / z [cm] | RMS x / y / z [cm] | chattering [N/s] | "
                  "TV 10–30 s [N/s] | effort [N² s] | max tilt [deg] | mission |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for label, m0 in runs.items():
            for m, how in ((m0, "continuous"), (m0.get("sampled"), f"sampled {m0.get('rate_hz') or 0:g} Hz")):
                if m is None:
                    continue
                md = " / ".join(_cm(v) for v in m["max_deviation_axis_m"])
                rms = " / ".join(_cm(v) for v in m["rms_error_axis_m"])
                lines.append(f"| {label}, {how} | {m['status']} | {md} | {rms} | {_num(m['chattering_n_per_s'])} | "
                             f"{_num(m['chattering_10_30_n_per_s'])} | {_num(m['control_effort_N2s'], 0)} | "
                             f"{_num(m['max_tilt_deg'], 1)} | `{m['mission']}` |")
        lines.append("")
        if any("mavlink" in m for m in runs.values()):
            lines += _mavlink_columns(runs)
    lines += ["## Spec §9 proposed checks", "",
              "Verdict: the continuous runs (the thesis's simulation); sampled: the controller at the mission's "
              "rate, zero-order hold, as a flight computer.", "",
              "| row | check | continuous (verdict) | sampled |", "|---|---|---|---|"]
    for row, c in result["checks"].items():
        smp = c.get("sampled")
        lines.append(f"| {row} | {c['check']} | {'pass' if c['passed'] else 'FAIL'} | "
                     f"{'–' if smp is None else ('pass' if smp['passed'] else 'FAIL')} |")
    lines += ["", f"runtime {result['runtime_s']:.1f} s", ""]
    return "\n".join(lines)


def _mavlink_columns(runs: dict) -> list:
    """Direct and MAVLink (bridge + embedded SITL, lockstep) side by side for one scenario."""
    lines = ["Direct vs through MAVLink (`mavquad fly`: takeoff under the autopilot, the SITL's PX4-like "
             "inner loop, saturating motors with 20 ms lag; motor forces from SERVO_OUTPUT_RAW at the "
             "control rate):", "",
             "| controller | max dev x / y / z [cm]: direct | attitude | rates | chattering [N/s]: direct | "
             "attitude | rates | MAVLink status |", "|---|---|---|---|---|---|---|---|"]
    for label, m in runs.items():
        ml = m.get("mavlink", {})

        def dev(x):
            return " / ".join(_cm(v) for v in x["max_deviation_axis_m"]) if x else "n/a"

        def chat(x):
            return _num(x["chattering_n_per_s"]) if x else "n/a"

        status = "; ".join(f"{i}: {x['status']}" + (f" ({x['reason'][:60]})" if x.get("reason") else "")
                           for i, x in ml.items()) or "n/a"
        lines.append(f"| {label} | {dev(m)} | {dev(ml.get('attitude'))} | {dev(ml.get('rates'))} | {chat(m)} | "
                     f"{chat(ml.get('attitude'))} | {chat(ml.get('rates'))} | {status} |")
    return lines + [""]


def run_jobs(job, args: list, jobs: Optional[int] = None) -> dict:
    """``dict(map(job, args))``, over ``jobs`` worker processes (default: up to 4, one per core);
    ``job`` returns ``(key, value)`` and must be a module-level function (it is pickled)."""
    n_jobs = jobs if jobs is not None else min(4, os.cpu_count() or 1)
    from mavquad.progress import bar  # stderr, a terminal only: stdout stays the table or JSON

    if n_jobs <= 1:
        return dict(bar(map(job, args), total=len(args), desc="runs", unit="run"))
    with ProcessPoolExecutor(max_workers=n_jobs) as pool:
        return dict(bar(pool.map(job, args), total=len(args), desc="runs", unit="run"))


def _json_safe(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, np.floating):
        return _json_safe(float(v))
    return v


def write_report(result: dict, out_dir: Path) -> list:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md, js = out_dir / "design1.md", out_dir / "design1.json"
    md.write_text(markdown_table(result))
    js.write_text(json.dumps(_json_safe(result), indent=1) + "\n")
    return [md, js]


# ---------------------------------------------------------------------------------------------
# The tuning procedure (docs/design1.md)
# ---------------------------------------------------------------------------------------------

#: One procedure for the three controllers: each has two principal position gains (the
#: attitude gains and the rest stay at spec §10); a coarse grid of factor-2 steps, then a
#: fine grid of factor sqrt(2) around the coarse optimum; every point is flown on D1-0 and
#: D1-II (direct, the missions' rate); the feasible point with the smallest largest per-axis
#: D1-II max deviation wins. PID: natural frequency w and damping z of the position loop
#: (kp = w^2, kd = 2 z w, ki = w^3 / 8, the spec §10.3 ratio: w = 2, z = 0.875 there).
#: SMC: lambda_pos and k_pos (C1)-(C3). HOSMC: lambda_pos and the switching gain K2 on sat(S)
#: (k_sgnS_pos) of (15), (18), (20) (spec §4.8 step 3).
TUNING_PARAMS = {
    "pid": (("w", (1.0, 2.0, 4.0, 8.0)), ("z", (0.5, 1.0, 2.0, 4.0))),
    "smc": (("lambda_pos", (2.0, 4.0, 8.0, 16.0, 32.0)), ("k_pos", (2.0, 4.0, 8.0, 16.0))),
    "hosmc": (("lambda_pos", (0.25, 0.5, 1.0, 2.0)), ("k_sgnS_pos", (1.0, 2.0, 4.0, 8.0, 16.0, 32.0))),
}
TUNING_LIMITS = {"final_error_d1_0_m": 0.02, "peak_motor_force_N": 20.0, "max_tilt_deg": 35.0,
                 "chattering_n_per_s": 1.0}
_TUNING_BASES = {"pid": "pid_tuned", "smc": "smc", "hosmc": "hosmc"}


def tuning_gains(name: str, a: float, b: float, base=None, axes: tuple = (0, 1, 2)) -> dict:
    """Gain-field overrides of grid point (a, b) of controller ``name`` on the position
    ``axes`` (the other axes keep their values in ``base``, a gains object)."""
    if name == "pid":
        vals = {"kp_pos": a * a, "kd_pos": 2.0 * b * a, "ki_pos": a ** 3 / 8.0}
    else:
        (pa, _), (pb, _) = TUNING_PARAMS[name]
        vals = {pa: a, pb: b}
    out = {}
    for k, v in vals.items():
        cur = list(getattr(base, k)) if base is not None else [v, v, v]
        for i in axes:
            cur[i] = v
        out[k] = tuple(cur)
    return out


def _tune_job(args) -> tuple:
    name, point, overrides, missions_dir = args
    from mavquad.metrics import flight_metrics

    out = {}
    for case in ("waypoint", "wind_case2"):
        mission = load_run_mission(Run(name, f"{_TUNING_BASES[name]}_{case}.toml"), missions_dir)
        c = mission.controller
        mission = replace(mission, controller=replace(c, gains=replace(c.gains, **overrides)))
        record, status, _ = run_mission(mission)
        m = flight_metrics(record, settle_time_s=SETTLE_TIME_S)
        m["status"] = status
        out[case] = m
    return name, point, out


def tuning_score(out: dict, axes: tuple = (0, 1, 2)) -> tuple:
    """(feasible, objective): the largest D1-II max deviation over ``axes`` [m], under TUNING_LIMITS."""
    lim = TUNING_LIMITS
    w, c = out["waypoint"], out["wind_case2"]
    ok = (w["status"] == c["status"] == "completed"
          and w["final_error_m"] is not None and w["final_error_m"] < lim["final_error_d1_0_m"]
          and all(max(abs(m["min_motor_force_N"]), abs(m["max_motor_force_N"])) <= lim["peak_motor_force_N"]
                  and m["max_tilt_deg"] <= lim["max_tilt_deg"] for m in (w, c))
          and c["chattering_n_per_s"] is not None and c["chattering_n_per_s"] <= lim["chattering_n_per_s"])
    return ok, max(_axes(c)[i] for i in axes)


def _two_pass_search(params: dict, missions_dir: Path, pool_map, job, job_args, score, report=None) -> dict:
    """The search both tuning procedures share: for each controller of ``params`` (name ->
    ((gain a, coarse values), (gain b, coarse values))), two passes — x, y, z alike, then z
    alone — each a coarse grid, then the factor sqrt(2) grid around its optimum. A candidate is
    ``job(job_args(name, point, overrides))`` -> (name, point, out), mapped by ``pool_map``;
    ``score(out, axes)`` -> (feasible, objective); ``report(pass, name, point, ok, objective,
    out)`` prints a line. Returns ``{controller: {"base", "gains", "passes"}}``."""
    from mavquad.mission import load_mission

    result: dict = {}
    for name in params:
        base = load_mission(Path(missions_dir) / f"{_TUNING_BASES[name]}_wind_case2.toml").controller.gains
        result[name] = {"base": base, "gains": {}, "passes": {}}
    f = math.sqrt(2.0)
    for pass_name, axes in (("xyz", (0, 1, 2)), ("z", (2,))):
        for name in result:
            result[name]["passes"][pass_name] = {"table": [], "best": None}

        def stage(points):
            args = []
            for name, pts in points.items():
                r = result[name]
                seen = {row[0] for row in r["passes"][pass_name]["table"]}
                gains = replace(r["base"], **r["gains"])
                args += [job_args(name, pt, tuning_gains(name, *pt, gains, axes)) for pt in pts if pt not in seen]
            for name, pt, out in pool_map(job, args):
                ok, obj = score(out, axes)
                result[name]["passes"][pass_name]["table"].append((pt, ok, obj, out))
                if report is not None:
                    report(pass_name, name, pt, ok, obj, out)
            for name, r in result.items():
                p = r["passes"][pass_name]
                feasible = [row for row in p["table"] if row[1]]
                if feasible:
                    best = min(feasible, key=lambda row: row[2])
                    p["best"], p["objective_m"] = best[0], best[2]

        stage({name: [(a, b) for a in pa for b in pb] for name, ((_, pa), (_, pb)) in params.items()})
        stage({name: [(r["passes"][pass_name]["best"][0] * i, r["passes"][pass_name]["best"][1] * j)
                      for i in (1 / f, 1.0, f) for j in (1 / f, 1.0, f)]
               for name, r in result.items() if r["passes"][pass_name]["best"] is not None})
        for name, r in result.items():
            best = r["passes"][pass_name]["best"]
            if best is not None:
                r["gains"] = tuning_gains(name, *best, replace(r["base"], **r["gains"]), axes)
    return result


def tune_design1(jobs: Optional[int] = None, missions_dir: Path = MISSIONS_DIR, stream=None) -> dict:
    """The tuning procedure (see TUNING_PARAMS), in two passes: all three position axes with
    the same gains (as spec §10), objective the largest per-axis max deviation; then the z
    axis alone (x, y kept), objective the z max deviation. Each pass: coarse grid, then the
    fine grid around its optimum. Returns ``{controller: {"gains": overrides of the final
    point, "passes": {pass: {"best": (a, b), "objective_m": .., "table": [...]}}}}``."""
    n_jobs = jobs if jobs is not None else min(4, os.cpu_count() or 1)

    def report(pass_name, name, pt, ok, obj, out):
        c, w = out["wind_case2"], out["waypoint"]
        peak = max(max(abs(m["min_motor_force_N"] or 0), abs(m["max_motor_force_N"] or 0)) for m in (w, c))
        (pa, _), (pb, _) = TUNING_PARAMS[name]
        md = "/".join(_cm(v) for v in _axes(c))
        print(f"{pass_name:3s} {name:5s} {pa}={pt[0]:<7.4g} {pb}={pt[1]:<7.4g} "
              f"{'ok ' if ok else 'no '} objective {_cm(obj):>7s} cm (x/y/z {md})  D1-0 final "
              f"{_cm(w['final_error_m'])} cm  peak |F| {peak:6.1f} N  tilt "
              f"{max(w['max_tilt_deg'], c['max_tilt_deg']):5.1f}  chattering "
              f"{_num(c['chattering_n_per_s'])}", file=stream, flush=True)

    with ProcessPoolExecutor(max_workers=n_jobs) as pool:
        return _two_pass_search(TUNING_PARAMS, missions_dir, pool.map, _tune_job,
                                lambda name, pt, overrides: (name, pt, overrides, Path(missions_dir)),
                                tuning_score, report if stream is not None else None)


# ---------------------------------------------------------------------------------------------
# The same tuning procedure on the SITL (docs/design1.md, "Tuned on the SITL")
# ---------------------------------------------------------------------------------------------

#: The same two principal gains per controller as TUNING_PARAMS, the coarse grids extended
#: downwards (factor 2; the spec §10 points included): under PX4's attitude loop (P 6.5 rad/s)
#: a useful position loop is slower than on ideal actuators.
TUNING_PARAMS_SITL = {
    "pid": (("w", (0.5, 1.0, 2.0, 4.0, 8.0)), ("z", (0.5, 1.0, 2.0, 4.0))),
    "smc": (("lambda_pos", (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)), ("k_pos", (1.0, 2.0, 4.0, 8.0, 16.0))),
    "hosmc": (("lambda_pos", (0.25, 0.5, 1.0, 2.0)), ("k_sgnS_pos", (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0))),
}
#: TUNING_LIMITS on the SITL. The peak-force bound is dropped: the SITL's motors saturate in
#: [0, F_max] = [0, 5.3] N, so SERVO_OUTPUT_RAW never exceeds it. The chattering bound is
#: re-measured on SERVO_OUTPUT_RAW (integer µs, one quantum = F_max / 1000 = 5.3 mN: a 1-µs
#: dither on the four motors at 250 Hz alone is 5.3 N/s) and set, as the direct one, at about
#: twice what the spec §10 sets give there: over 10-20 s of Case II through the SITL, HOSMC
#: 18.0, SMC 7.7, PID 0.6 N/s (direct: below 0.5) -> 36 N/s (the ideal-actuator HOSMC's limit
#: cycle: 98 N/s).
TUNING_LIMITS_SITL = {"final_error_d1_0_m": 0.02, "max_tilt_deg": 35.0, "chattering_n_per_s": 36.0}
#: The search flies D1-0 (15 s) and the first SITL_TUNING_CASE2_S of D1-II (metrics over
#: t >= 10 s); the winners are then flown on the full missions.
SITL_TUNING_CASE2_S = 20.0


def _fly_sitl_metrics(mission) -> dict:
    """``mission`` through the bridge on the embedded SITL (message objects, SERVO_OUTPUT_RAW at
    the control rate); flight_metrics plus "status" ("completed"/"aborted") and "reason"."""
    from mavquad.link.connection import LinkError
    from mavquad.metrics import flight_metrics
    from mavquad.offboard import SafetyAbort
    from sitl.embedded import fly_embedded

    try:
        record, _ = fly_embedded(mission, messages=True, servo_output_hz=mission.controller.rate_hz)
    except (LinkError, SafetyAbort) as e:
        return {"status": "aborted", "reason": str(e)}
    m = flight_metrics(record, settle_time_s=SETTLE_TIME_S)
    m["status"], m["reason"] = "completed", ""
    return m


def _tune_sitl_job(args) -> tuple:
    name, point, overrides, missions_dir, case2_s = args
    out = {}
    for case in ("waypoint", "wind_case2"):
        mission = load_run_mission(Run(name, f"{_TUNING_BASES[name]}_{case}.toml"), missions_dir)
        c = mission.controller
        mission = replace(mission, controller=replace(c, gains=replace(c.gains, **overrides), interface="attitude"))
        if case == "wind_case2" and case2_s is not None:
            mission = replace(mission, duration_s=min(mission.duration_s, case2_s))
        out[case] = _fly_sitl_metrics(mission)
    return name, point, out


def tuning_score_sitl(out: dict, axes: tuple = (0, 1, 2)) -> tuple:
    """(feasible, objective) of a SITL candidate under TUNING_LIMITS_SITL; objective as
    tuning_score (an aborted flight: infeasible, objective inf)."""
    lim = TUNING_LIMITS_SITL
    w, c = out["waypoint"], out["wind_case2"]
    if not (w["status"] == c["status"] == "completed"):
        return False, math.inf
    ok = (w["final_error_m"] is not None and w["final_error_m"] < lim["final_error_d1_0_m"]
          and all(m["max_tilt_deg"] is not None and m["max_tilt_deg"] <= lim["max_tilt_deg"] for m in (w, c))
          and c["chattering_n_per_s"] is not None and c["chattering_n_per_s"] <= lim["chattering_n_per_s"])
    return ok, max(_axes(c)[i] for i in axes)


def tune_design1_sitl(jobs: int = 2, missions_dir: Path = MISSIONS_DIR, stream=None,
                      case2_s: Optional[float] = SITL_TUNING_CASE2_S, params: Optional[dict] = None,
                      confirm: bool = True) -> dict:
    """:func:`tune_design1`'s procedure with every candidate flown through MAVLink on the
    embedded SITL (``fly_embedded(mission, messages=True)``, the attitude interface, takeoff
    to 2.5 m): the same two passes (x, y, z alike; then z alone), coarse grid then the factor
    sqrt(2) grid around its optimum, on TUNING_PARAMS_SITL under TUNING_LIMITS_SITL, D1-II
    shortened to ``case2_s``. ``confirm``: the winners are flown again on the full D1-0 and
    D1-II missions (``result[name]["confirm"]``). Same result layout as tune_design1, plus
    "confirm" and "runtime_s"."""
    t0 = time.perf_counter()
    params = TUNING_PARAMS_SITL if params is None else params

    def report(pass_name, name, pt, ok, obj, out):
        (pa, _), (pb, _) = params[name]
        c, w = out["wind_case2"], out["waypoint"]
        if "completed" != w["status"] or "completed" != c["status"]:
            print(f"{pass_name:3s} {name:5s} {pa}={pt[0]:<7.4g} {pb}={pt[1]:<7.4g} no  aborted: "
                  f"{(w['reason'] or c['reason'])[:80]}", file=stream, flush=True)
            return
        md = "/".join(_cm(v) for v in _axes(c))
        print(f"{pass_name:3s} {name:5s} {pa}={pt[0]:<7.4g} {pb}={pt[1]:<7.4g} "
              f"{'ok ' if ok else 'no '} objective {_cm(obj):>7s} cm (x/y/z {md})  D1-0 final "
              f"{_cm(w['final_error_m'])} cm  tilt {max(w['max_tilt_deg'], c['max_tilt_deg']):5.1f}  "
              f"chattering {_num(c['chattering_n_per_s'])}", file=stream, flush=True)

    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        result = _two_pass_search(
            params, missions_dir, pool.map, _tune_sitl_job,
            lambda name, pt, overrides: (name, pt, overrides, Path(missions_dir), case2_s),
            tuning_score_sitl, report if stream is not None else None)
        if confirm:
            names = [n for n in result if result[n]["gains"]]
            args = [(n, "final", result[n]["gains"], Path(missions_dir), None) for n in names]
            for name, _, out in pool.map(_tune_sitl_job, args):
                result[name]["confirm"] = out
                if stream is not None:
                    c, w = out["wind_case2"], out["waypoint"]
                    print(f"confirm {name}: full missions " + "; ".join(
                        f"{k} {m['status']}" + (f" final {_cm(m['final_error_m'])} cm max dev "
                                                f"{'/'.join(_cm(v) for v in _axes(m))} cm tilt "
                                                f"{_num(m['max_tilt_deg'], 1)} chattering "
                                                f"{_num(m['chattering_n_per_s'])}" if m["status"] == "completed" else "")
                        for k, m in (("D1-0", w), ("D1-II", c))), file=stream, flush=True)
    for r in result.values():
        r["runtime_s"] = time.perf_counter() - t0
    return result


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["tune"] and argv[1:] in (["--via", "sitl"], ["--via=sitl"]):
        res = tune_design1_sitl(stream=sys.stdout)
        for name, r in res.items():
            bests = {k: (p["best"], _cm(p.get("objective_m"))) for k, p in r["passes"].items()}
            print(f"tuned on the SITL {name}: {r['gains']}  (per pass: best point, objective [cm]: {bests})")
        print(f"runtime {next(iter(res.values()))['runtime_s']:.0f} s")
        return 0
    if argv[:1] == ["tune"]:
        res = tune_design1(stream=sys.stdout)
        for name, r in res.items():
            bests = {k: (p["best"], _cm(p.get("objective_m"))) for k, p in r["passes"].items()}
            print(f"tuned {name}: {r['gains']}  (per pass: best point, objective [cm]: {bests})")
        return 0
    res = reproduce_design1(Path(argv[0]) if argv else None)
    print(markdown_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
