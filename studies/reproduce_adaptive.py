"""``mavquad reproduce design2`` / ``design3``: the thesis's Chapters 5.5 and 6.3 (spec §9 rows
D2-*, D3-*), Designs II (self-adapting PD) and III (PD auto-tuner).

The same shape as ``studies/reproduce.py`` (Design I): every scenario is one mission file of
``missions/thesis/`` (:data:`SCENARIOS`), flown by :func:`studies.reproduce.run_mission`
(``via="direct"``, the thesis setting, or ``"mavlink"``, the bridge and the embedded SITL in
lockstep as ``mavquad fly``), in a process pool; each worker computes the design1 metrics
(:func:`studies.reproduce.run_metrics`), the adaptive summary (:func:`summarise`: converged,
diverged, final error, final coefficients and their spec §8 Hurwitz verdict, time to
converge) and writes its figures (thesis Figures 16–24 and 26–32: positions and attitude,
and the coefficient histories). :func:`adaptive_checks` evaluates each row's spec §9 check
with the criteria of ``tests/test_design2_3.py``: where the thesis claim does not reproduce,
the row also reports whether the measured ("not reproduced") behaviour held.

Direct runs: ``studies.direct.fly`` on ``scenario_from_mission`` (hover at the origin, ideal
actuators, RK4 at 1 ms, the controller every step, record every 10 ms), with
``internals_period_s``: ``internals()`` sampled at 10 Hz into ``record.meta["internals"]``
(:class:`studies.direct.InternalsSampler`) as ``mavquad.runner.fly_mission`` does over MAVLink.

MAVLink runs fly the mission's "rates" interface: the only offboard interface these
controllers have (their coupled x-theta / y-phi laws give torques, not an attitude setpoint,
docs/design2_3.md). The final coefficients there are the last 10 Hz internals sample. A
safety abort (the bridge's loss-of-control rule: tilt > 60°) leaves no record: the run is
"diverged" with an unknown time.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

import numpy as np

from studies.reproduce import MISSIONS_DIR, _json_safe, _write_figure, run_jobs, run_metrics, run_mission

DESIGNS = ("design2", "design3")
VIAS = ("direct", "mavlink")
TOL_M = 0.02  # "converged": within 2 cm of the waypoint ...
SETTLE_WINDOW_S = 10.0  # ... over the whole last 10 s (as studies/basin.py)
INTERNALS_PERIOD_S = 0.1  # as mavquad.runner.INTERNALS_LOG_PERIOD_S
RECORD_EVERY = 10  # direct record at 100 Hz (physics and control at 1 kHz)
#: Each row twice: "continuous" (the controller at every RK4 stage, the coefficients integrated
#: with the plant: the thesis's simulation, spec §2.9) is the row's verdict; "sampled" (the
#: controller at the mission's rate_hz, zero-order hold, the coefficients by explicit Euler: a
#: flight computer) is reported beside it, under the scenario's "sampled" key.
INTEGRATIONS = ("continuous", "sampled")


@dataclass(frozen=True)
class Scenario:
    sid: str
    mission: str  # file in missions/thesis
    description: str
    figures: tuple = ()  # ((file name, kind "pose" | "coefficients", thesis figure number or None), ...)


def _s(sid, mission, description, pose=None, coeffs=None, tag=""):
    figs = []
    stem = mission[:-5]
    if pose is not None:
        figs.append((f"fig{pose}{tag}_{stem}_pose.png", "pose", pose))
    if coeffs is not None:
        figs.append((f"fig{coeffs}{tag}_{stem}_coefficients.png", "coefficients", coeffs))
    return Scenario(sid, mission, description, tuple(figs))


SCENARIOS = {
    "design2": (
        _s("D2-I-0", "adaptive_pd_case1_fixed.toml", "Case I, no adaptation, (0.5, 0.5, 0.5), 60 s", pose=16),
        _s("D2-I", "adaptive_pd_case1.toml", "Case I, adaptive, spec §10.4 gains, 60 s", pose=17, coeffs=18),
        _s("D2-I-found", "adaptive_pd_case1_found.toml",
           "[ADD] Case I, adaptive, the one converging setting found (gamma 0.3, eps_S 0.03, no rate clip, "
           "C4 projection), 60 s", pose=17, coeffs=18, tag="b"),
        _s("D2-II-0", "adaptive_pd_case2_fixed.toml", "Case II, no adaptation, 30 s"),
        _s("D2-II", "adaptive_pd_case2.toml", "Case II, adaptive, 60 s", pose=19, coeffs=20),
        _s("D2-III-0", "adaptive_pd_case3_fixed.toml", "Case III, no adaptation, 30 s"),
        _s("D2-III", "adaptive_pd_case3.toml", "Case III, adaptive, 60 s", pose=21, coeffs=22),
        _s("D2-IV", "adaptive_pd_case4.toml",
           "Case IV: Case III adaptive, frozen at 45 s and (1, 1, 1) from 45 s, 90 s", pose=23, coeffs=24),
    ),
    "design3": (
        _s("D3-1-0", "autotune_pd_case1_fixed.toml", "Case 1, no adaptation, (1, 1, 1), 60 s", pose=26),
        _s("D3-1", "autotune_pd_case1.toml", "Case 1, adaptive, 60 s", pose=27, coeffs=28),
        _s("D3-2-0", "autotune_pd_case2_fixed.toml", "Case 2, no adaptation, 60 s"),
        _s("D3-2", "autotune_pd_case2.toml", "Case 2, adaptive, 60 s", pose=29, coeffs=30),
        _s("D3-3-0", "autotune_pd_case3_fixed.toml", "Case 3, no adaptation, 100 s"),
        _s("D3-3", "autotune_pd_case3.toml",
           "Case 3, adaptive, frozen at 60 s, then (2, 2, 2) from 60 s, 100 s", pose=31, coeffs=32),
    ),
}


# ---------------------------------------------------------------------------------------------
# One run
# ---------------------------------------------------------------------------------------------

def fly_direct(mission, integration: Optional[str] = None):
    """``(record, status, reason, final internals)`` of a direct run, with
    ``record.meta["internals"]`` sampled at 10 Hz; ``integration``: "continuous" | "sampled"
    (default: the mission's)."""
    from studies.direct import fly, scenario_from_mission

    scenario, controller = scenario_from_mission(mission, integration=integration)
    result = fly(controller, replace(scenario, record_every=RECORD_EVERY), internals_period_s=INTERNALS_PERIOD_S)
    return result.record, result.status.value, result.reason, {k: float(v) for k, v in controller.internals().items()}


def fly_mavlink(mission):
    """``(record, status, reason, at_abort)``: :func:`studies.reproduce.run_mission` via MAVLink,
    with the controller the runner builds tracked, so that an aborted run (no record) still
    says when (``at_abort["t_s"]``, the last control step's mission time) and with which
    coefficients (``at_abort["internals"]``) it lost control."""
    from mavquad.mission import Mission

    seen: dict = {"t_s": None, "internals": None, "controller": None}

    class _Tracked(Mission):
        def build_controller(self, *a, **kw):
            c = super().build_controller(*a, **kw)
            inner = c.position_loop

            def position_loop(t, state, reference):
                seen["t_s"] = float(t)
                return inner(t, state, reference)

            c.position_loop = position_loop
            seen["controller"] = c
            return c

    from dataclasses import fields

    tracked = _Tracked(**{f.name: getattr(mission, f.name) for f in fields(mission)})
    record, status, reason = run_mission(tracked, via="mavlink")
    if seen["controller"] is not None:
        seen["internals"] = {k: float(v) for k, v in seen.pop("controller").internals().items()}
    return record, status, reason, seen


def _coeffs(internals: dict) -> Optional[dict]:
    try:
        return {"Cx": [float(internals[f"Cx{i}"]) for i in range(1, 5)],
                "Cy": [float(internals[f"Cy{i}"]) for i in range(1, 5)]}
    except KeyError:
        return None


def _coefficient_verdict(coeffs: Optional[dict], gains) -> dict:
    """``final_coefficients`` and their spec §8 verdict (``final_hurwitz``, ``final_margin_1_s``)."""
    from mavquad.control.stability import coefficients_stable

    out = {"final_coefficients": coeffs, "final_hurwitz": None, "final_margin_1_s": None}
    if coeffs is not None and all(math.isfinite(v) for v in coeffs["Cx"] + coeffs["Cy"]):
        ok, margin = coefficients_stable(coeffs["Cx"], coeffs["Cy"], getattr(gains, "Kx", 1.0),
                                         getattr(gains, "Ky", 1.0))
        out["final_hurwitz"], out["final_margin_1_s"] = bool(ok), float(margin)
    return out


def summarise(record, status: str, reason: str, mission, final_internals: Optional[dict]) -> dict:
    """The adaptive summary of one run (lengths in metres, times in seconds; None where a
    MAVLink abort left no record)."""
    from mavquad.metrics import flight_metrics

    c = mission.controller
    g = c.gains
    out = {"status": status, "reason": reason, "mission": Path(mission.source).name,
           "interface": c.interface, "duration_s": mission.duration_s,
           "adaptation_freeze_s": c.adaptation_freeze_s,
           "initial_coefficients": {"Cx": [float(v) for v in g.Cx], "Cy": [float(v) for v in g.Cy]}}
    diverged = status in ("diverged", "aborted")
    out["diverged"] = diverged
    out["diverged_at_s"] = None
    keys = ("converged", "final_error_m", "time_to_converge_s", "amplitude_20_60_m", "amplitude_40_60_m",
            "error_at_45_m", "error_at_59_9_m", "final_coefficients", "final_hurwitz", "final_margin_1_s",
            "coefficient_ptp_last_10s", "min_Cx2", "min_Cy2", "min_C4", "max_abs_dC_final", "frozen",
            "overshoot_second_leg_m", "reference_switch_time_s", "t_end_s")
    out.update({k: None for k in keys})
    if record is None:  # an aborted MAVLink run: the controller's state at the abort, if known
        out["converged"] = False
        out.update(_coefficient_verdict(_coeffs(final_internals or {}), g))
        return out
    t = np.asarray(record.t_s, dtype=float)
    e = np.asarray(record.position_m, dtype=float) - np.asarray(record.reference_position_m, dtype=float)
    d = np.linalg.norm(e, axis=1)
    finite = np.isfinite(d)
    if not finite.all():
        diverged = out["diverged"] = True
    if status == "diverged":
        out["diverged_at_s"] = float(t[-1])
    out["t_end_s"] = float(t[-1])
    end = mission.duration_s
    win = t >= end - SETTLE_WINDOW_S - 1e-9
    out["converged"] = bool(not diverged and t[-1] >= end - 0.01 and win.any() and (d[win] < TOL_M).all())
    out["final_error_m"] = float(d[-1]) if finite[-1] else None
    if not diverged and d[-1] < TOL_M:
        outside = np.nonzero(~(d < TOL_M))[0]
        out["time_to_converge_s"] = float(t[outside[-1] + 1]) if len(outside) else float(t[0])

    def amp(t0, t1):
        m = (t >= t0) & (t <= t1)
        return [float(v) for v in np.abs(e[m]).max(axis=0)] if m.any() and not diverged else None

    out["amplitude_20_60_m"], out["amplitude_40_60_m"] = amp(20, 60), amp(40, 60)

    def at(tq):
        if t[-1] < tq - 0.01:
            return None
        return float(d[np.argmin(np.abs(t - tq))])

    out["error_at_45_m"], out["error_at_59_9_m"] = at(45.0), at(59.9)
    internals = (record.meta or {}).get("internals") or {}
    if final_internals is None and internals.get("t_s"):
        final_internals = {k: v[-1] for k, v in internals.items() if k != "t_s" and v}
    out.update(_coefficient_verdict(_coeffs(final_internals or {}), g))
    if final_internals:
        dc = [abs(v) for k, v in final_internals.items() if k.startswith("dC")]
        out["max_abs_dC_final"] = max(dc) if dc else None
    ts = np.asarray(internals.get("t_s", ()), dtype=float)
    if len(ts):
        last = ts >= ts[-1] - SETTLE_WINDOW_S
        names = [f"C{a}{i}" for a in "xy" for i in range(1, 5)]
        out["coefficient_ptp_last_10s"] = max(float(np.ptp(np.asarray(internals[n])[last])) for n in names)
        out["min_Cx2"] = float(np.min(internals["Cx2"]))
        out["min_Cy2"] = float(np.min(internals["Cy2"]))
        c4 = [v for n in ("Cx4", "Cy4") for v in internals[n]]
        if final_internals:
            c4 += [final_internals.get("Cx4", math.inf), final_internals.get("Cy4", math.inf)]
        out["min_C4"] = float(np.min(c4))
    freeze = c.adaptation_freeze_s
    out["frozen"] = bool(freeze is not None and t[-1] >= freeze)
    if len(mission.waypoints) > 1 and not diverged:
        m = flight_metrics(record)
        out["overshoot_second_leg_m"] = m.get("overshoot_m")
        out["reference_switch_time_s"] = m.get("reference_switch_time_s")
    return out


def _coefficients_figure(record, path: Path, title: str) -> Path:
    """Thesis-style "Coefficients of the sliding surfaces": Cx1..4 and Cy1..4 vs time."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    s = record.meta.get("internals") or {}
    t = np.asarray(s.get("t_s", ()), dtype=float)
    fig = Figure(figsize=(10.0, 5.5))  # fixed margins: see studies.reproduce._pose_figure
    fig.subplots_adjust(left=0.07, right=0.985, bottom=0.1, top=0.91, wspace=0.2)
    axes = fig.subplots(1, 2, sharex=True)
    for ax, a in zip(axes, "xy"):
        for i in range(1, 5):
            ax.plot(t, s.get(f"C{a}{i}", [math.nan] * len(t)), lw=1.2, label=f"C{a}{i}")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"C{a}")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    FigureCanvasAgg(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, format="png")
    return path


def _job(args) -> tuple:
    """Worker: fly one scenario one way, summarise it, write its figures."""
    scen, via, missions_dir, out_dir, duration_s = args
    from mavquad.mission import load_mission

    mission = load_mission(Path(missions_dir) / scen.mission)
    if duration_s is not None:
        mission = replace(mission, duration_s=duration_s)
    via, _, how = via.partition(":")  # "direct:continuous", "direct:sampled", "mavlink"
    if via == "mavlink":
        record, status, reason, abort = fly_mavlink(mission)
        final_internals = None if record is not None else abort["internals"]
    else:
        record, status, reason, final_internals = fly_direct(mission, how)
    out = summarise(record, status, reason, mission, final_internals)
    if via == "mavlink" and record is None:
        out["diverged_at_s"] = abort["t_s"]  # the last control step before the abort
    out["via"] = via
    out["integration"] = how or "sampled"
    out["control_rate_hz"] = mission.controller.rate_hz if out["integration"] == "sampled" else None
    out["metrics"] = run_metrics(record, status, reason, mission)
    out["figures"] = []
    if out_dir is not None and record is not None and via == "direct" and how == "continuous":
        for name, kind, num in scen.figures:
            title = f"{mission.controller.name}, {scen.sid}" + (f" (thesis Fig. {num})" if num else "")
            path = Path(out_dir) / "figures" / name
            if kind == "coefficients":
                _coefficients_figure(record, path, f"Coefficients of the sliding surfaces | {title}")
            else:
                _write_figure(record, "pose", path, title)
            out["figures"].append(f"figures/{name}")
    return (scen.sid, f"{via}:{how}" if how else via), out


# ---------------------------------------------------------------------------------------------
# Checks (spec §9, the criteria of tests/test_design2_3.py)
# ---------------------------------------------------------------------------------------------

def _lt(v, lim) -> bool:
    return v is not None and v < lim


def _diverged_within(s: dict, limit_s: float) -> bool:
    # an aborted MAVLink run has no record: diverged, time not known
    return bool(s["diverged"] and (s["diverged_at_s"] is None or s["diverged_at_s"] < limit_s))


def _check_row(sid: str, s: dict, scen: dict) -> tuple:
    """``(spec check text, passed, measured behaviour text or None, measured held)`` of row ``sid``;
    the second pair only where the thesis claim is not reproduced by our measurements."""
    hz, margin = s["final_hurwitz"], s["final_margin_1_s"]
    if sid in ("D2-I-0",):
        a = s["amplitude_40_60_m"]
        return ("x, y oscillation amplitude > 1 cm in 40-60 s, no divergence, C unchanged, marginal (not Hurwitz)",
                bool(not s["diverged"] and a and a[0] > 0.01 and a[1] > 0.01
                     and s["final_coefficients"] == s["initial_coefficients"] and hz is False), None, None)
    if sid in ("D2-I", "D2-I-found"):
        a = s["amplitude_20_60_m"]
        passed = bool(not s["diverged"] and a and max(a) < 0.01 and hz and margin > 0.1
                      and _lt(s["coefficient_ptp_last_10s"], 1e-6))
        text = "error < 1 cm after 20 s; final C Hurwitz (margin > 0.1); C constant over the last 10 s"
        if sid == "D2-I-found":
            return text, passed, None, None
        # Sampled, Cx2 changes sign; continuous, the adaptation drives a C4 through 0 (where the
        # ODE's solution ends: docs/design2_3.md) and the integrator's step decides what follows.
        return (text, passed, "diverges at 5-15 s; final C not Hurwitz; Cx2 or a C4 changes sign",
                bool(_diverged_within(s, 15.0) and (s["diverged_at_s"] is None or s["diverged_at_s"] > 5.0)
                     and hz is not True and (s["min_Cx2"] is None or s["min_Cx2"] < 0.0
                                             or (s["min_C4"] is not None and s["min_C4"] <= 0.0))))
    if sid in ("D2-II-0", "D2-III-0"):
        return ("diverges within 10 s", _diverged_within(s, 10.0), None, None)
    if sid in ("D3-2-0", "D3-3-0"):
        return ("diverges within 15 s", _diverged_within(s, 15.0), None, None)
    if sid in ("D2-II", "D2-III"):
        return ("[xfail/characterize] converges (within 2 cm over the last 10 s); final C Hurwitz",
                bool(s["converged"] and hz), "diverges within 12 s", _diverged_within(s, 12.0))
    if sid == "D2-IV":
        return ("[xfail/characterize] within 2 cm at 45 s; frozen at 45 s; the frozen PD within 2 cm of (1, 1, 1) "
                "at 90 s", bool(not s["diverged"] and _lt(s["error_at_45_m"], TOL_M) and s["frozen"]
                                and _lt(s["final_error_m"], TOL_M)),
                "diverges before the freeze at 45 s (the frozen leg is never flown)",
                bool(_diverged_within(s, 45.0) and not s["frozen"]))
    if sid == "D3-1-0":
        a = s["amplitude_20_60_m"]
        return ("not settled at 20 s: x, y oscillation > 1 cm in 20-60 s; no divergence",
                bool(not s["diverged"] and a and min(a[:2]) > 0.01), None, None)
    if sid == "D3-1":
        base = scen.get("D3-1-0", {}).get("amplitude_40_60_m")
        a = s["amplitude_40_60_m"]
        better = None if not (base and a) else max(a) < max(base)
        return ("error < 2 cm at 60 s; final C Hurwitz (margin > 0.05); dC/dt ~ 0 at the end (< 1e-3); "
                "40-60 s deviation below D3-1-0's",
                bool(not s["diverged"] and _lt(s["final_error_m"], TOL_M) and hz and margin > 0.05
                     and _lt(s["max_abs_dC_final"], 1e-3) and better is not False), None, None)
    if sid == "D3-2":
        return ("error < 2 cm at 60 s; final C Hurwitz (margin > 0.05)",
                bool(not s["diverged"] and _lt(s["final_error_m"], TOL_M) and hz and margin > 0.05), None, None)
    if sid == "D3-3":
        return ("error < 2 cm at 59.9 s and at 100 s; frozen at 60 s; final C Hurwitz; second-leg overshoot < 5 cm",
                bool(not s["diverged"] and _lt(s["error_at_59_9_m"], TOL_M) and _lt(s["final_error_m"], TOL_M)
                     and s["frozen"] and hz and _lt(s["overshoot_second_leg_m"], 0.05)), None, None)
    raise ValueError(f"no check for scenario {sid!r}")


def adaptive_checks(scen: dict) -> dict:
    """``{sid: {"check", "passed", "verdict", "measured_behaviour", "measured_held"}}``.

    ``verdict``: "reproduced" when the spec §9 check passes; otherwise "not reproduced", and
    for the rows docs/design2_3.md reports as not reproduced, ``measured_held`` says whether
    the measured behaviour (``measured_behaviour``, as tests/test_design2_3.py asserts it) held.
    """
    out = {}
    for sid, s in scen.items():
        text, passed, behaviour, held = _check_row(sid, s, scen)
        out[sid] = {"check": text, "passed": passed, "verdict": "reproduced" if passed else "not reproduced",
                    "measured_behaviour": behaviour, "measured_held": held}
    return out


# ---------------------------------------------------------------------------------------------
# The whole design
# ---------------------------------------------------------------------------------------------

def reproduce_adaptive(design: str, out_dir: Optional[Path] = None, via: str = "direct",
                       jobs: Optional[int] = None, missions_dir: Path = MISSIONS_DIR,
                       scenarios: Optional[tuple] = None, mavlink_duration_s: Optional[dict] = None,
                       scheduler: Optional[str] = None) -> dict:
    """Fly the D2 (``design="design2"``) or D3 scenarios; ``{"scenarios": {sid: summary}, ...}``.

    Each summary is the direct run's (:func:`summarise`, its ``check`` and its design1
    ``metrics``); with ``via="mavlink"`` it also has ``"mavlink"``: the same for the run through
    the bridge (and ``check`` evaluated on it). ``out_dir``: figures go to ``out_dir/figures/``
    (None: none). ``jobs``: local worker processes (default the CPU count, at most 4; 1:
    in-process); ``scheduler``: a Dask cluster instead (:func:`studies.reproduce.run_jobs`).
    ``mavlink_duration_s``: {sid: seconds} to shorten MAVLink runs (tests).
    """
    if design not in DESIGNS:
        raise ValueError(f"design {design!r} is not available; choose from {', '.join(DESIGNS)}")
    if via not in VIAS:
        raise ValueError(f"via {via!r} is not available; choose from {', '.join(VIAS)}")
    all_s = {s.sid: s for s in SCENARIOS[design]}
    if scenarios is not None:
        unknown = [k for k in scenarios if k not in all_s]
        if unknown:
            raise ValueError(f"unknown scenario(s) {', '.join(unknown)}; choose from {', '.join(all_s)}")
    chosen = [s for s in all_s.values() if scenarios is None or s.sid in scenarios]
    t0 = time.perf_counter()
    from mavquad.mission import load_mission

    dur = {s.sid: load_mission(Path(missions_dir) / s.mission).duration_s for s in chosen}
    args = [(s, f"direct:{how}", Path(missions_dir), out_dir, None) for s in chosen for how in INTEGRATIONS]
    if via == "mavlink":
        md = mavlink_duration_s or {}
        args += [(s, "mavlink", Path(missions_dir), None, md.get(s.sid)) for s in chosen]
    # MAVLink (about 0.5 s of wall time per flight second) first, longest first
    args.sort(key=lambda a: (a[1] != "mavlink", -(a[4] or dur[a[0].sid])))
    results = run_jobs(_job, args, jobs, scheduler)
    # The continuous run is the row (its flags at the top level: the verdict); the sampled one beside.
    scen = {s.sid: results[(s.sid, "direct:continuous")] for s in chosen}
    sampled = {s.sid: results[(s.sid, "direct:sampled")] for s in chosen}
    for sid, c in adaptive_checks(scen).items():
        scen[sid]["check"] = c
    for sid, c in adaptive_checks(sampled).items():
        sampled[sid]["check"] = c
        scen[sid]["sampled"] = sampled[sid]
    if via == "mavlink":
        ml = {s.sid: results[(s.sid, "mavlink")] for s in chosen}
        for sid, c in adaptive_checks(ml).items():
            ml[sid]["check"] = c
            scen[sid]["mavlink"] = ml[sid]
    return {"design": design, "via": via, "scenarios": scen,
            "descriptions": {s.sid: s.description for s in chosen},
            "converged_tolerance_m": TOL_M, "settle_window_s": SETTLE_WINDOW_S,
            "runtime_s": time.perf_counter() - t0}


def reproduce_design2(out_dir: Optional[Path] = None, **kw) -> dict:
    return reproduce_adaptive("design2", out_dir, **kw)


def reproduce_design3(out_dir: Optional[Path] = None, **kw) -> dict:
    return reproduce_adaptive("design3", out_dir, **kw)


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------

def _cm(v) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{100 * v:.2f}"


def _num(v, nd: int = 2) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def _vec(v, nd: int = 3) -> str:
    return "(" + ", ".join(_num(x, nd) for x in v) + ")" if v else "–"


def outcome(s: dict) -> str:
    """One cell: converged / diverged at T / aborted / bounded, not settled."""
    if s["status"] == "aborted":
        at = f" at {s['diverged_at_s']:.2f} s" if s["diverged_at_s"] is not None else ""
        why = "loss of control" if "loss of control" in s["reason"] else s["reason"][:40]
        return f"aborted{at} ({why})"
    if s["diverged"]:
        return f"diverged at {s['diverged_at_s']:.2f} s" if s["diverged_at_s"] is not None else "diverged"
    if s["converged"]:
        return f"converged (2 cm from {s['time_to_converge_s']:.1f} s)"
    return "bounded, not settled"


def _err(s: dict) -> str:
    """The final error, "–" for a diverged run (its last sample is the flip, not a result)."""
    return "–" if s["diverged"] else _cm(s["final_error_m"])


def _short(c: dict) -> str:
    if c["passed"]:
        return "pass"
    if c["measured_behaviour"]:
        return f"fail; measured behaviour {'held' if c['measured_held'] else 'NOT held'}"
    return "fail"


def _hurwitz(s: dict) -> str:
    if s["final_hurwitz"] is None:
        return "–"
    return f"{'yes' if s['final_hurwitz'] else 'no'} ({_num(s['final_margin_1_s'], 3)})"


def markdown_table(result: dict) -> str:
    design = result["design"]
    title = {"design2": "Design II (self-adapting PD), spec §9 rows D2-*",
             "design3": "Design III (PD auto-tuner), spec §9 rows D3-*"}[design]
    lines = [f"# {title}", "",
             f"via `{result['via']}`; this table: the direct runs (the thesis setting: hover start at the origin, "
             "ideal actuators, RK4 at 1 ms), each twice: continuous (the controller at every RK4 stage, the "
             "coefficients integrated with the plant, as the thesis simulated it: the row's verdict) and sampled "
             "(the controller at the mission's rate, zero-order hold, the coefficients by explicit Euler: a flight "
             "computer; the last two columns). Converged: within " f"{100 * result['converged_tolerance_m']:g} cm of the waypoint "
             f"over the whole last {result['settle_window_s']:g} s; time to converge: from when the error stays "
             "below that to the end. Hurwitz: spec §8 verdict on the final coefficients (margin in 1/s). "
             "Verdict: the spec §9 check; where it fails, whether the measured behaviour of docs/design2_3.md held.",
             "",
             "| row | outcome | final error [cm] (– diverged) | final Cx | final Cy | Hurwitz (margin) | check | verdict "
             "| sampled: outcome | sampled: check |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for sid, s in result["scenarios"].items():
        c = s["check"]
        fc = s["final_coefficients"] or {}
        verdict = c["verdict"]
        if not c["passed"] and c["measured_behaviour"]:
            verdict += f"; measured ({c['measured_behaviour']}): {'held' if c['measured_held'] else 'NOT held'}"
        smp = s.get("sampled")
        smp_cells = (f"{outcome(smp)} ({smp['control_rate_hz']:g} Hz) | {_short(smp['check'])}" if smp else "– | –")
        lines.append(f"| {sid} | {outcome(s)} | {_err(s)} | {_vec(fc.get('Cx'))} | "
                     f"{_vec(fc.get('Cy'))} | {_hurwitz(s)} | {c['check']} | {verdict} | {smp_cells} |")
    lines.append("")
    if any("mavlink" in s for s in result["scenarios"].values()):
        lines += ["## Direct vs through MAVLink", "",
                  "MAVLink: the bridge and the embedded SITL in lockstep (`mavquad fly`: takeoff to 2.5 m under the "
                  "autopilot, then the controller in the `rates` interface at 1 kHz through the SITL's PX4-like "
                  "rate loop, saturating motors with 20 ms lag; final coefficients: the last 10 Hz internals "
                  "sample, or the controller's at an abort on loss of control (tilt > 60°), which leaves no record; "
                  "times after offboard began).", "",
                  "| row | outcome: direct | MAVLink | final error [cm]: direct | MAVLink | Hurwitz: direct | "
                  "MAVLink | final Cx / Cy over MAVLink | check: direct | MAVLink |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for sid, s in result["scenarios"].items():
            m = s["mavlink"]
            fc = m["final_coefficients"] or {}
            lines.append(f"| {sid} | {outcome(s)} | {outcome(m)} | {_err(s)} | "
                         f"{_err(m)} | {_hurwitz(s)} | {_hurwitz(m)} | "
                         f"{_vec(fc.get('Cx'))} / {_vec(fc.get('Cy'))} | "
                         f"{_short(s['check'])} | {_short(m['check'])} |")
        lines.append("")
    figs = [f for s in result["scenarios"].values() for f in s.get("figures", ())]
    if figs:
        lines += ["Figures: " + ", ".join(f"`{f}`" for f in figs), ""]
    lines += [f"runtime {result['runtime_s']:.1f} s", ""]
    return "\n".join(lines)


def write_report(result: dict, out_dir: Path) -> list:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md, js = out_dir / f"{result['design']}.md", out_dir / f"{result['design']}.json"
    md.write_text(markdown_table(result))
    js.write_text(json.dumps(_json_safe(result), indent=1) + "\n")
    return [md, js]


def main(argv=None) -> int:
    import sys

    argv = sys.argv[1:] if argv is None else argv
    design = argv[0] if argv else "design3"
    res = reproduce_adaptive(design, Path(argv[1]) if len(argv) > 1 else None)
    print(markdown_table(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
