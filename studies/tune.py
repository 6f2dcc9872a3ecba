"""``mavquad tune``: a controller's position gains by Bayesian optimisation (Optuna's TPE).

The procedure of docs/design1.md ("The tuning procedure"), one for the three position
controllers of Chapter 4 (PID, classical SMC, Design I's HOSMC):

* **Search space** (:data:`SEARCH_SPACES`): two principal position gains per controller, for
  the x/y axes and for the z axis separately (four parameters), each on a log scale; every
  other gain stays as the mission file has it (the attitude loops at spec §10). Design II
  (``adaptive_pd``, Chapter 5) is searched the same way through its initial coefficients: the
  real root and the complex pair's frequency of the x-theta / y-phi surfaces' cubic (A9), the z
  surface's slope and Kz (its law and adaptation unchanged; :func:`_adaptive_pd_gains`).
* **Candidate** (:func:`evaluate`): the mission's controller with the candidate's gains flown
  on each scenario — by default D1-0 (the step to the waypoint, no wind, 15 s), D1-I and D1-II
  (the same step in the Case I and Case II winds, 60 s; through the SITL D1-0 and D1-II), or
  ``dryden:SECONDS``: the same step in the mission's own ``[wind]`` table (a steady wind + Dryden
  turbulence, its gusts seeded by the table's ``seed``: the wind of a real autopilot's SITL,
  SIM_WIND_*, with ``drag_area_m2`` matched to that vehicle's drag; docs/howto/tune.md) —
  directly (``via="direct"``: ``studies.reproduce.
  run_mission``, the thesis's ideal actuators) or through MAVLink on the embedded SITL in
  lockstep (``via="sitl"``: ``sitl.embedded.fly_embedded``, as ``mavquad fly``).
* **Objective**: the sum over x, y, z of the per-axis max deviation over t >= 10 s in the wind
  scenario [m] (the largest over the wind scenarios if there are several). The x/y gains act
  on x and y and the z gains on z, so minimising the sum minimises both parts: what the grid
  search's two passes (x, y, z alike, then z alone) did one after the other.
* **Constraints** (:data:`LIMITS`, per ``via``): every run completes (a safety abort, a link
  error or a diverged direct run makes the candidate infeasible), the final error of the
  no-wind scenario below 2 cm (the spec §9 D1-0 check), the tilt within 35°, the chattering
  index of every scenario (over its settle window; at rest as well as in the wind) within a
  bound per wind (direct: 1 N/s at rest and in Case II, 3.2 N/s in Case I; SITL 36 N/s: about
  twice what the spec §10 sets give there), and directly the peak |F_i| within 20 N. They are Optuna constraints
  (``Trial.set_constraint``, one per limit, the normalised violation ``value / limit - 1``),
  not a penalty on the objective: TPE ranks infeasible trials by their total violation behind
  every feasible one, and the best trial is the best feasible one. A candidate whose runs do
  not all complete has no objective to measure: it is told :data:`INFEASIBLE_OBJECTIVE_M` with
  the ``completed`` constraint violated.

:func:`run_study` asks trials from a seeded multivariate TPE sampler in batches of ``batch``,
evaluates a batch through an injectable ``map_fn`` (default: the built-in ``map``, in this
process; ``mavquad tune --jobs N`` / ``--scheduler URL``: a local or an existing Dask cluster,
``studies.cluster.task_map``) and tells the results back in order, so a study is a
function of (seed, batch size, scenarios) whatever runs the candidates. ``evaluate`` is a plain
module-level function of picklable arguments for that reason. With a storage URL
(``sqlite:///study.db``) the study is resumed where it stopped. :func:`write_report` writes the
result: ``best.toml`` (the mission with the best gains), ``report.md`` / ``report.json`` (the
top trials) and the figures ``history.png``, ``importance.png``.

Optuna (the ``[tune]`` extra) is imported only by the functions that drive a study, so that
:func:`evaluate` runs in a worker without it.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterable, Optional

VIAS = ("direct", "sitl")
#: Direct candidates fly in each of these integrations (``--integration``; studies/direct.py):
#: "both" by default, so that the gains hold in the thesis's simulation (continuous: the verdict
#: of ``mavquad reproduce``) and on a flight computer (sampled at the mission's rate). Through the
#: SITL the controller is always sampled.
INTEGRATION_CHOICES = {"sampled": ("sampled",), "continuous": ("continuous",), "both": ("sampled", "continuous")}
#: A scenario's wind: none (the step, D1-0), the thesis's Case I / Case II (``sitl.wind``), or
#: "dryden": the mission's own ``[wind]`` table (a steady wind + Dryden turbulence, seeded by its
#: ``seed``: the wind a real autopilot's SITL blows, SIM_WIND_*, on the built-in simulator).
WINDS = ("none", "case1", "case2", "dryden")
SETTLE_TIME_S = 10.0  # spec §9: "max dev" is over t >= 10 s
#: Told as the objective of a candidate whose runs do not all complete (it is infeasible by
#: its ``completed`` constraint; TPE orders it by that, not by this value). Above any measured
#: objective of a completed run (the bridge's geofence is 20 m, direct runs stop at 10 m).
INFEASIBLE_OBJECTIVE_M = 100.0
#: Significant digits of every gain a candidate flies (and best.toml carries): the trial is
#: exactly what the mission file says.
GAIN_DIGITS = 4
#: Fewest feasible trials for a parameter-importance estimate (PED-ANOVA on the feasible ones).
MIN_TRIALS_FOR_IMPORTANCE = 10

#: The constraint limits of docs/design1.md, per ``via``. Direct: the peak |F_i| of 20 N is the
#: envelope of the spec's own §10 sets at the step (-11…+18 N); the chattering index, per wind,
#: about twice what the §10 sets give there: Case II 1 N/s (they give < 0.5), Case I 3.2 N/s (1.26
#: to 1.59: the RECON gusts move the forces whatever the gains), and 1 N/s at rest (they give
#: 0.00). SITL: the peak-force bound is dropped (the
#: SITL's motors saturate in [0, F_max] = [0, 5.3] N, so SERVO_OUTPUT_RAW never exceeds it); the
#: chattering bound is re-measured on SERVO_OUTPUT_RAW (integer µs, one quantum F_max / 1000 =
#: 5.3 mN: a 1-µs dither on the four motors at 250 Hz alone is 5.3 N/s) and set, as the direct
#: one, at about twice what the §10 sets give there (over 10-20 s of Case II through the SITL:
#: HOSMC 18.0, SMC 7.7, PID 0.6 N/s) -> 36 N/s (the ideal-actuator HOSMC's limit cycle: 98 N/s).
LIMITS = {
    "direct": {"final_error_m": 0.02, "peak_motor_force_N": 20.0, "max_tilt_deg": 35.0,
               # "dryden" directly was not measured: Case I's bound (a turbulent wind as the RECON gusts)
               "chattering_n_per_s": {"none": 1.0, "case1": 3.2, "case2": 1.0, "dryden": 3.2}},
    # Case I and "dryden" through the SITL are not default scenarios and were not measured for the
    # bound: the Case II one.
    "sitl": {"final_error_m": 0.02, "max_tilt_deg": 35.0,
             "chattering_n_per_s": {"none": 36.0, "case1": 36.0, "case2": 36.0, "dryden": 36.0}},
}
#: Directly, the three D1 scenarios the tuned missions fly (docs/design1.md): D1-0, D1-I and
#: D1-II; with D1-II alone, the first studies' best gains limit-cycled or crept in the others
#: (the SMC's: 2053 N/s sampled in D1-I). Through the SITL, D1-0 and the whole D1-II: the
#: earlier grid search's budget, D1-II's first 20 s, under-states the Case II wind, which grows
#: after 20 s; the SMC tuned on it deviated 58.7 cm over the full 60 s against the grid's 40.2
#: (docs/design1.md, "Tuned on the SITL").
DEFAULT_SCENARIOS = {"direct": ("none:15", "case1:60", "case2:60"), "sitl": ("none:15", "case2:60")}


@dataclass(frozen=True)
class Param:
    """One log-scale search dimension: ``name`` in [``low``, ``high``]."""

    name: str
    low: float
    high: float
    what: str


def _widened(low: float, high: float) -> tuple:
    """A grid range of the earlier grid search, widened by its fine grid's factor sqrt(2) each
    way: every point that search could reach lies inside."""
    f = math.sqrt(2.0)
    return low / f, high * f


def _space(a: str, a_range: tuple, a_what: str, b: str, b_range: tuple, b_what: str) -> tuple:
    return (Param(f"{a}_xy", *_widened(*a_range), f"{a_what}, x and y"),
            Param(f"{b}_xy", *_widened(*b_range), f"{b_what}, x and y"),
            Param(f"{a}_z", *_widened(*a_range), f"{a_what}, z"),
            Param(f"{b}_z", *_widened(*b_range), f"{b_what}, z"))


#: Per controller: the two principal position gains for x/y and for z, log-uniform. The ranges
#: are the union of the earlier grid search's coarse grids (direct and on the SITL), widened by
#: sqrt(2): PID w 0.5-8 rad/s, damping 0.5-4; SMC lambda 0.5-32 1/s, k 1-16 m/s^2; HOSMC lambda
#: 0.25-2 1/s, K2 0.25-32 m/s^3. PID: natural frequency w and damping zeta of the position loop
#: (kp = w^2, kd = 2 zeta w, ki = w^3 / 8, the spec §10.3 ratio: w = 2, zeta = 0.875 there). SMC:
#: lambda_pos and k_pos of (C1)-(C3). HOSMC: lambda_pos of (9), (17), (19) and the switching gain
#: K2 on sat(S) (k_sgnS_pos) of (15), (18), (20) (spec §4.8 step 3: raise the switching gains;
#: they reject the disturbance without enlarging the step's force spike the way K1 does).
SEARCH_SPACES = {
    "pid": _space("w", (0.5, 8.0), "natural frequency of the position loop [rad/s]",
                  "zeta", (0.5, 4.0), "damping ratio of the position loop"),
    "smc": _space("lambda_pos", (0.5, 32.0), "sliding-surface slope lambda (C8) [1/s]",
                  "k_pos", (1.0, 16.0), "switching gain k (C1)-(C3) [m/s^2]"),
    "hosmc": _space("lambda_pos", (0.25, 2.0), "sliding-surface slope lambda (9), (17), (19) [1/s]",
                    "k_sgnS_pos", (0.25, 32.0), "switching gain K2 on sat(S) (15), (18), (20) [m/s^3]"),
    # Design II: its gains are the initial coefficients of the x-theta / y-phi surfaces (45) and the
    # z loop (42), not per-axis position gains; the ranges hold the settings the SITL sweep flew
    # (docs/arena.md, "Design II on the SITL": p 1.5-3, w 20-ish at the stability edge 25, Kz 4).
    "adaptive_pd": (Param("p_xy", 0.5, 8.0, "real root p of the x-theta / y-phi surfaces' cubic (A9) [1/s]"),
                    Param("w_xy", 2.0, 40.0, "natural frequency w of the cubic's complex pair (damping "
                                             "ADAPTIVE_PD_ZETA) [rad/s]"),
                    Param("lambda_z", 0.5, 8.0, "slope Cz1 / Cz2 of the z surface (34) [1/s] (Cz2 = 1)"),
                    Param("K_z", 0.5, 16.0, "reaching gain Kz of (42) [1/s]")),
}
#: The damping of the complex pair of Design II's searched cubic (A9): (s + p)(s^2 + 2 zeta w s + w^2).
#: Fixed, not searched: at 0.8 the SITL sweep flew every w up to its stability edge.
ADAPTIVE_PD_ZETA = 0.8


def _round(v: float) -> float:
    return float(f"{v:.{GAIN_DIGITS}g}")


def gains_from_params(controller: str, params: dict) -> dict:
    """The gain-field values (x, y, z tuples, rounded to GAIN_DIGITS significant digits) of one
    point of ``controller``'s search space, e.g. ``{"lambda_pos": (0.5, 0.5, 0.7071), ...}``."""
    if controller not in SEARCH_SPACES:
        raise ValueError(f"controller {controller!r} has no search space; tune takes "
                         f"{', '.join(SEARCH_SPACES)}")
    if controller == "adaptive_pd":
        return _adaptive_pd_gains(params)
    if controller == "pid":
        per_axis = {}
        for ax in ("xy", "z"):
            w, zeta = params[f"w_{ax}"], params[f"zeta_{ax}"]
            per_axis[ax] = {"kp_pos": w * w, "kd_pos": 2.0 * zeta * w, "ki_pos": w ** 3 / 8.0}
    else:
        a, b = SEARCH_SPACES[controller][0].name[:-3], SEARCH_SPACES[controller][1].name[:-3]
        per_axis = {ax: {a: params[f"{a}_{ax}"], b: params[f"{b}_{ax}"]} for ax in ("xy", "z")}
    return {k: (_round(per_axis["xy"][k]), _round(per_axis["xy"][k]), _round(per_axis["z"][k]))
            for k in per_axis["xy"]}


def _adaptive_pd_gains(params: dict) -> dict:
    """Design II's gain fields of one point: Cx = (p w^2 / g, (w^2 + 2 zeta w p) / g, 2 zeta w + p, 1),
    the coefficients whose sliding-surface cubic (A9) ``C4 s^3 + C3 s^2 + g C2 s + g C1`` is
    (s + p)(s^2 + 2 zeta w s + w^2) (Hurwitz for every p, w > 0: spec §8), Cy its mirror (-, -, +, +)
    with the same cubic; Cz = (lambda_z, 1) and Kz. C4 = 1 as in the thesis's Case I: the law (49) is
    the same for any scale of C, the adaptation (50)-(53) is not."""
    from mavquad.control.stability import G_M_S2

    p, w, z = params["p_xy"], params["w_xy"], ADAPTIVE_PD_ZETA
    c1, c2, c3 = _round(p * w * w / G_M_S2), _round((w * w + 2.0 * z * w * p) / G_M_S2), _round(2.0 * z * w + p)
    return {"Cx": (c1, c2, c3, 1.0), "Cy": (-c1, -c2, c3, 1.0), "Cz": (_round(params["lambda_z"]), 1.0),
            "Kz": _round(params["K_z"])}


def _adaptive_pd_params(get) -> Optional[dict]:
    """The (p, w, lambda_z, K_z) of Design II's gains when they are of :func:`_adaptive_pd_gains`'
    form (C4 = 1, Cy the mirror of Cx, a cubic with one real root and a pair of damping
    ADAPTIVE_PD_ZETA, Cz2 = 1), else None (e.g. the thesis's Case I: its pair is undamped)."""
    import numpy as np

    from mavquad.control.stability import G_M_S2

    cx, cy, cz = (tuple(float(v) for v in get(k)) for k in ("Cx", "Cy", "Cz"))
    kz = float(get("Kz"))
    if cx[3] != 1.0 or cy != (-cx[0], -cx[1], cx[2], cx[3]) or cz[1] != 1.0:
        return None
    roots = np.roots([1.0, cx[2], G_M_S2 * cx[1], G_M_S2 * cx[0]])
    real, pair = roots[np.abs(roots.imag) < 1e-9].real, roots[roots.imag > 1e-9]
    if len(real) != 1 or len(pair) != 1:
        return None
    w = abs(pair[0])
    if not math.isclose(-pair[0].real / w, ADAPTIVE_PD_ZETA, rel_tol=1e-3):
        return None
    return {"p_xy": float(-real[0]), "w_xy": float(w), "lambda_z": cz[0], "K_z": kz}


def _values(v) -> tuple:
    """A gain field's value(s) as a tuple of floats: a per-axis / per-coefficient tuple, or one number."""
    return tuple(float(x) for x in v) if isinstance(v, (tuple, list)) else (float(v),)


def params_from_gains(controller: str, gains) -> Optional[dict]:
    """The point of ``controller``'s search space that flies ``gains`` (a gains object or dict of
    x, y, z tuples), or None when there is none: x and y differ, a gain lies outside the bounds,
    (PID) ki is not the space's w^3 / 8, or (Design II) the coefficients are not of the space's form. The inverse of :func:`gains_from_params` to its
    rounding (a PID's ki may come back one unit off in its fourth digit)."""
    space = SEARCH_SPACES[controller]
    get = gains.get if isinstance(gains, dict) else (lambda k: getattr(gains, k, None))
    try:
        if controller == "adaptive_pd":
            params = _adaptive_pd_params(get)
            if params is None:
                return None
            ok = True
        elif controller == "pid":
            kp, kd, ki = (tuple(float(v) for v in get(k)) for k in ("kp_pos", "kd_pos", "ki_pos"))
            params = {}
            for ax, i in (("xy", 0), ("z", 2)):
                w = math.sqrt(kp[i])
                params[f"w_{ax}"], params[f"zeta_{ax}"] = w, kd[i] / (2.0 * w)
            ok = kp[0] == kp[1] and kd[0] == kd[1] and ki[0] == ki[1]
        else:
            a, b = space[0].name[:-3], space[1].name[:-3]
            va, vb = tuple(float(v) for v in get(a)), tuple(float(v) for v in get(b))
            params = {f"{a}_xy": va[0], f"{b}_xy": vb[0], f"{a}_z": va[2], f"{b}_z": vb[2]}
            ok = va[0] == va[1] and vb[0] == vb[1]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    tol = 10.0 ** (1 - GAIN_DIGITS)  # a rounded gain just past a bound is the bound
    params = {p.name: min(max(params[p.name], p.low), p.high) if p.low * (1 - tol) <= params[p.name] <= p.high * (1 + tol)
              else params[p.name] for p in space}
    if not ok or not all(p.low <= params[p.name] <= p.high for p in space):
        return None
    back = gains_from_params(controller, params)
    if not all(math.isclose(x, y, rel_tol=tol) for k, v in back.items()
               for x, y in zip(_values(v), _values(get(k)))):
        return None  # (PID) the mission's ki is not the space's w^3 / 8: not a point of the space
    return params


# ---------------------------------------------------------------------------------------------
# Scenarios and one candidate
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Scenario:
    """The tuned mission flown with ``wind`` ("none": the step, D1-0; "dryden": the mission's
    ``[wind]`` table) for ``duration_s``."""

    wind: str
    duration_s: float

    @property
    def label(self) -> str:
        return f"{self.wind}:{self.duration_s:g}"


def parse_scenario(text: str) -> Scenario:
    """``"case2:60"`` -> Scenario("case2", 60.0); a ValueError saying what is wrong otherwise."""
    wind, sep, dur = str(text).partition(":")
    if not sep or wind not in WINDS:
        raise ValueError(f"scenario {text!r}: expected WIND:SECONDS with WIND one of {', '.join(WINDS)} "
                         "(e.g. none:15, case2:60, dryden:30)")
    try:
        d = float(dur)
    except ValueError:
        raise ValueError(f"scenario {text!r}: duration {dur!r} is not a number") from None
    if not (math.isfinite(d) and 0.1 <= d <= 3600.0):
        raise ValueError(f"scenario {text!r}: duration must be in [0.1, 3600] s")
    return Scenario(wind, d)


def check_scenarios(scenarios: Iterable[Scenario], settle_time_s: float) -> tuple:
    scenarios = tuple(scenarios)
    winds = [s for s in scenarios if s.wind != "none"]
    if not winds:
        raise ValueError("the scenarios need at least one wind scenario (the objective is its max deviation), "
                         "e.g. --scenario case2:60")
    for s in scenarios:  # the wind ones' max deviation, and every one's chattering, are measured there
        if s.duration_s <= settle_time_s:
            raise ValueError(f"scenario {s.label}: no time after the settle time ({settle_time_s:g} s) to "
                             f"measure the {'max deviation' if s.wind != 'none' else 'chattering'}; "
                             "lengthen it or lower --settle-time")
    return scenarios


def check_mission_wind(mission, scenarios: Iterable[Scenario], mission_path="the mission") -> None:
    """A "dryden" scenario flies the mission's ``[wind]`` table: refused, saying so, without one."""
    for s in scenarios:
        if s.wind == "dryden" and mission.wind is None:
            raise ValueError(f"scenario {s.label}: {mission_path} has no [wind] table, the wind a dryden scenario "
                             "flies (e.g. [wind] speed_m_s = 5.0, from_deg = 270.0, turbulence = \"light\", seed = 1)")


def _scenario_mission(mission, scenario: Scenario, gains: dict, integration: str = "sampled"):
    """The mission of one scenario: its wind is the scenario's alone (a "dryden" one the mission's
    ``[wind]`` table, with ``sitl.wind`` none; every other one without the table, so that the step
    of "none" is calm even when the mission carries a [wind] table)."""
    c = mission.controller
    dryden = scenario.wind == "dryden"
    return replace(mission, duration_s=scenario.duration_s, wind=mission.wind if dryden else None,
                   sitl=replace(mission.sitl, wind="none" if dryden else scenario.wind, integration=integration),
                   controller=replace(c, gains=replace(c.gains, **gains)))


def _fly_direct(mission, settle_time_s: float) -> dict:
    from mavquad.metrics import flight_metrics
    from studies.reproduce import run_mission

    record, status, reason = run_mission(mission, via="direct")
    m = flight_metrics(record, settle_time_s=settle_time_s) if record is not None else {}
    m["status"], m["reason"] = status, reason
    return m


def _fly_sitl(mission, settle_time_s: float) -> dict:
    """``mission`` through the bridge on the embedded SITL in lockstep (message objects,
    SERVO_OUTPUT_RAW at the control rate so that the motor forces are measured every step)."""
    from mavquad.link.connection import LinkError
    from mavquad.metrics import flight_metrics
    from mavquad.offboard import SafetyAbort
    from sitl.embedded import fly_embedded

    try:
        record, _ = fly_embedded(mission, messages=True, servo_output_hz=mission.controller.rate_hz)
    except (LinkError, SafetyAbort) as e:
        return {"status": "aborted", "reason": str(e)}
    m = flight_metrics(record, settle_time_s=settle_time_s)
    m["status"], m["reason"] = "completed", ""
    return m


def _finite(v) -> Optional[float]:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _run_summary(scenario: Scenario, m: dict, integration: str = "sampled") -> dict:
    lo, hi = _finite(m.get("min_motor_force_N")), _finite(m.get("max_motor_force_N"))
    axis = m.get("max_deviation_axis_m") or [None, None, None]
    return {"scenario": scenario.label, "wind": scenario.wind, "integration": integration, "status": m["status"],
            "reason": m.get("reason") or "",
            "max_deviation_axis_m": [_finite(v) for v in axis],
            "final_error_m": _finite(m.get("final_error_m")),
            "max_tilt_deg": _finite(m.get("max_tilt_deg")),
            "peak_motor_force_N": None if lo is None or hi is None else max(abs(lo), abs(hi)),
            "chattering_n_per_s": _finite(m.get("chattering_n_per_s"))}


def score(runs: list, via: str) -> tuple:
    """``(objective_m, constraints)`` of a candidate's run summaries (:func:`_run_summary`):
    the objective of the module docstring (None when a wind run has no max deviation) and each
    constraint's normalised violation (<= 0: satisfied; a limit with nothing to measure it on —
    a run that did not complete — counts as violated, 1)."""
    lim = LIMITS[via]
    done = [r for r in runs if r["status"] == "completed"]
    constraints = {"completed": float(len(runs) - len(done))}

    def worst(values: list, limit: float) -> float:
        # measured on the runs that completed; nothing to measure it on counts as violated
        if not values or any(v is None for v in values):
            return 1.0
        return max(values) / limit - 1.0

    steps = [r for r in done if r["wind"] == "none"]
    winds = [r for r in done if r["wind"] != "none"]
    if any(r["wind"] == "none" for r in runs):
        constraints["final_error_m"] = worst([r["final_error_m"] for r in steps], lim["final_error_m"])
    constraints["max_tilt_deg"] = worst([r["max_tilt_deg"] for r in done], lim["max_tilt_deg"])
    # Every scenario, not only the wind ones: a wind can hold a gain set off the limit cycle it
    # falls into at rest (docs/design1.md: the first HOSMC study's best trial, 34 N/s in D1-0).
    chat = lim["chattering_n_per_s"]  # per wind: relative to its own limit
    constraints["chattering_n_per_s"] = worst(
        [None if r["chattering_n_per_s"] is None else r["chattering_n_per_s"] / chat[r["wind"]] for r in done], 1.0)
    if "peak_motor_force_N" in lim:
        constraints["peak_motor_force_N"] = worst([r["peak_motor_force_N"] for r in done], lim["peak_motor_force_N"])
    sums = [sum(r["max_deviation_axis_m"]) if all(v is not None for v in r["max_deviation_axis_m"]) else None
            for r in winds]
    objective = None if len(done) < len(runs) or any(s is None for s in sums) else max(sums)
    return objective, constraints


def evaluate(controller_name: str, gains: dict, mission_path: str, scenarios: tuple, via: str = "direct",
             settle_time_s: float = SETTLE_TIME_S, integrations: tuple = ("sampled",)) -> dict:
    """Fly one candidate: the mission at ``mission_path`` with its controller's ``gains``
    overridden (gain field -> value, e.g. :func:`gains_from_params`) on each of ``scenarios``
    (Scenario or "WIND:SECONDS"), ``via`` "direct" (in each of ``integrations``: one run per
    scenario and integration, the objective the largest over them, every constraint on every
    run) or "sitl" (``integrations`` must be ("sampled",)). Returns ``{"objective_m",
    "constraints": {name: violation}, "feasible", "runs": [per-scenario summary]}``; plain data
    only, and a function of its arguments alone (a worker process or a cluster may run it)."""
    from mavquad.mission import load_mission

    if via not in VIAS:
        raise ValueError(f"via {via!r} is not available; choose from {', '.join(VIAS)}")
    mission = load_mission(mission_path)
    if mission.controller.name != controller_name:
        raise ValueError(f"{mission_path}: controller {mission.controller.name!r}, not {controller_name!r}")
    integrations = check_integrations(integrations, via)
    scenarios = tuple(sc if isinstance(sc, Scenario) else parse_scenario(sc) for sc in scenarios)
    check_mission_wind(mission, scenarios, mission_path)
    fly = _fly_direct if via == "direct" else _fly_sitl
    runs = []
    for sc in scenarios:
        for how in integrations:
            runs.append(_run_summary(sc, fly(_scenario_mission(mission, sc, gains, how), settle_time_s), how))
    objective, constraints = score(runs, via)
    return {"objective_m": objective, "constraints": constraints,
            "feasible": objective is not None and all(v <= 0.0 for v in constraints.values()), "runs": runs}


def check_integrations(integrations, via: str) -> tuple:
    """``integrations`` as a tuple of studies.direct integrations, checked against ``via``."""
    if isinstance(integrations, str):
        if integrations not in INTEGRATION_CHOICES:
            raise ValueError(f"--integration {integrations!r}: choose from {', '.join(INTEGRATION_CHOICES)}")
        integrations = INTEGRATION_CHOICES[integrations]
    integrations = tuple(integrations)
    if not integrations or any(i not in INTEGRATION_CHOICES["both"] for i in integrations) \
            or len(set(integrations)) != len(integrations):
        raise ValueError(f"integrations must be distinct values of sampled, continuous; got {integrations!r}")
    if via == "sitl" and integrations != ("sampled",):
        raise ValueError("--integration: through the SITL the controller is always sampled at its rate "
                         "(continuous runs are direct only)")
    return integrations


def evaluate_task(task: dict) -> dict:
    """:func:`evaluate` of one task dict (the keyword arguments): what ``map_fn`` maps."""
    return evaluate(**task)


# ---------------------------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------------------------

def _require_optuna():
    try:
        import optuna
    except ImportError:
        raise ValueError("mavquad tune needs Optuna: pip install -e '.[tune]' (or pip install optuna)") from None
    return optuna


def check_storage(url: Optional[str]) -> Optional[str]:
    if url is None:
        return None
    if not re.fullmatch(r"sqlite:///.+", str(url)):
        raise ValueError(f"--storage: expected sqlite:///PATH (e.g. sqlite:///study.db), got {url!r}")
    path = Path(str(url)[len("sqlite:///"):])
    if not path.parent.is_dir():
        raise ValueError(f"--storage {url}: directory {str(path.parent)!r} does not exist")
    return url


def study_settings(mission, via: str, scenarios: tuple, settle_time_s: float,
                   integrations: tuple = ("sampled",)) -> dict:
    """What a stored study was made for; resuming it with other settings is refused."""
    from dataclasses import asdict

    c = mission.controller
    space = SEARCH_SPACES[c.name]
    searched = gains_from_params(c.name, {p.name: p.low for p in space})
    fixed = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(c.gains).items() if k not in searched}
    return {"controller": c.name, "mission": mission.name, "via": via,
            "scenarios": [s.label for s in scenarios], "settle_time_s": settle_time_s,
            "integrations": list(integrations),
            "search_space": [[p.name, p.low, p.high] for p in space],
            "interface": c.interface, "rate_hz": c.rate_hz, "fixed_gains": fixed}


def run_study(mission_path, trials: int, *, via: str = "direct", scenarios: Optional[Iterable] = None,
              storage: Optional[str] = None, study_name: Optional[str] = None, seed: int = 0, batch: int = 1,
              map_fn: Callable = map, settle_time_s: float = SETTLE_TIME_S, progress: Optional[Callable] = None,
              on_trial: Optional[Callable] = None, integration=None):
    """Run (or resume) the study of the mission at ``mission_path`` until it holds ``trials``
    finished trials; returns the ``optuna.Study``.

    Trials are asked ``batch`` at a time from ``TPESampler(seed=seed + finished trials,
    multivariate=True, constant_liar=True)`` (the offset: a resumed study continues instead of
    drawing its first startup points again, and is itself reproducible), their candidates
    evaluated by ``map_fn(evaluate_task, tasks)`` (results in task order) and told in order.
    ``storage``: ``sqlite:///PATH``, the study ``study_name`` (default ``<mission>-<via>``)
    loaded if it exists; trials left running by an interrupted run are marked failed and do
    not count. ``integration``: "sampled", "continuous" or "both" (:data:`INTEGRATION_CHOICES`;
    default "both" directly, "sampled" through the SITL). ``progress(iterable, total)`` wraps the
    per-trial loop (a progress bar);
    ``on_trial(trial, result)`` is called after each tell."""
    optuna = _require_optuna()
    from mavquad.mission import load_mission

    if via not in VIAS:
        raise ValueError(f"--via {via!r}: choose from {', '.join(VIAS)}")
    if int(trials) != trials or trials < 1:
        raise ValueError(f"--trials must be >= 1, got {trials}")
    if int(batch) != batch or batch < 1:
        raise ValueError(f"--batch must be >= 1, got {batch}")
    mission = load_mission(mission_path)
    name = mission.controller.name
    if name not in SEARCH_SPACES:
        raise ValueError(f"{mission_path}: controller {name!r} has no search space; tune takes "
                         f"{', '.join(SEARCH_SPACES)}")
    if via == "sitl" and mission.controller.interface == "direct":
        raise ValueError(f"{mission_path}: --via sitl flies the mission's interface over MAVLink; "
                         "'direct' is not one (use attitude or rates)")
    scenarios = check_scenarios((s if isinstance(s, Scenario) else parse_scenario(s)
                                 for s in (scenarios or DEFAULT_SCENARIOS[via])), settle_time_s)
    check_mission_wind(mission, scenarios, mission_path)
    storage = check_storage(storage)
    integrations = check_integrations(integration or ("both" if via == "direct" else "sampled"), via)
    study_name = study_name or f"{mission.name}-{via}"
    settings = study_settings(mission, via, scenarios, settle_time_s, integrations)

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        study = optuna.create_study(storage=storage, study_name=study_name, direction="minimize",
                                    load_if_exists=True)
    except Exception as e:  # sqlalchemy / optuna: a file that is not a study database, ...
        raise ValueError(f"--storage {storage}: {str(e).splitlines()[0][:200]}") from None
    stored = study.user_attrs.get("mavquad_tune")
    if stored is None:
        study.set_user_attr("mavquad_tune", settings)
    elif stored != json.loads(json.dumps(settings)):
        diff = [k for k in settings if json.loads(json.dumps(settings[k])) != stored.get(k)]
        raise ValueError(f"study {study_name!r} in {storage} was made with other settings ({', '.join(diff)}: "
                         f"{', '.join(str(stored.get(k)) for k in diff)}); use another --study-name or storage")
    TrialState = optuna.trial.TrialState
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        study.tell(t.number, state=TrialState.FAIL)  # left by an interrupted run
    done = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    remaining = max(0, int(trials) - done)
    study.sampler = optuna.samplers.TPESampler(seed=int(seed) + done, multivariate=True, constant_liar=True)
    space = SEARCH_SPACES[name]
    start = params_from_gains(name, mission.controller.gains)
    if not study.trials and start is not None:
        # Trial 0 flies the mission's own gains: the study's best is never worse than what the
        # mission had (a point TPE's first random draws would otherwise have to stumble on).
        study.enqueue_trial(start)

    def told():
        left = remaining
        while left > 0:
            asked = [study.ask() for _ in range(min(int(batch), left))]
            tasks = []
            for trial in asked:
                params = {p.name: trial.suggest_float(p.name, p.low, p.high, log=True) for p in space}
                tasks.append({"controller_name": name, "gains": gains_from_params(name, params),
                              "mission_path": str(mission_path), "scenarios": scenarios, "via": via,
                              "settle_time_s": settle_time_s, "integrations": integrations})
            try:
                results = list(map_fn(evaluate_task, tasks))
            except BaseException:
                for trial in asked:
                    study.tell(trial, state=TrialState.FAIL)
                raise
            for trial, task, res in zip(asked, tasks, results):
                trial.set_user_attr("gains", {k: list(v) if isinstance(v, tuple) else v
                                              for k, v in task["gains"].items()})
                trial.set_user_attr("runs", res["runs"])
                trial.set_user_attr("feasible", res["feasible"])
                for key, v in res["constraints"].items():
                    trial.set_constraint(key, v)
                value = res["objective_m"] if res["objective_m"] is not None else INFEASIBLE_OBJECTIVE_M
                study.tell(trial, min(value, INFEASIBLE_OBJECTIVE_M))
                if on_trial is not None:
                    on_trial(trial, res)
                left -= 1
                yield trial.number

    loop = told() if progress is None else progress(told(), remaining)
    for _ in loop:
        pass
    return study


# ---------------------------------------------------------------------------------------------
# The result
# ---------------------------------------------------------------------------------------------

def _finished(study) -> list:
    import optuna

    return study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))


def is_feasible(trial) -> bool:
    return bool(trial.user_attrs.get("feasible"))


def best_trial(study):
    """The feasible trial with the smallest objective (the lowest number on a tie), or None."""
    feasible = [t for t in _finished(study) if is_feasible(t)]
    return min(feasible, key=lambda t: (t.value, t.number)) if feasible else None


def param_importances(study) -> tuple:
    """``(importances or None, note)``: PED-ANOVA (Optuna's, no scikit-learn) over the feasible
    trials, which needs MIN_TRIALS_FOR_IMPORTANCE of them and >= 2 parameters."""
    import optuna

    feasible = [t for t in _finished(study) if is_feasible(t)]
    n_params = len({p for t in feasible for p in t.params})
    if len(feasible) < MIN_TRIALS_FOR_IMPORTANCE or n_params < 2:
        return None, (f"parameter importance not estimated: {len(feasible)} feasible trial(s) of "
                      f"{len(_finished(study))}, {n_params} parameter(s); it needs at least "
                      f"{MIN_TRIALS_FOR_IMPORTANCE} feasible trials and 2 parameters")
    sub = optuna.create_study(direction="minimize")
    sub.add_trials(feasible)
    try:
        imp = optuna.importance.get_param_importances(
            sub, evaluator=optuna.importance.PedAnovaImportanceEvaluator())
    except (ValueError, RuntimeError) as e:
        return None, f"parameter importance not estimated: {e}"
    return {k: float(v) for k, v in imp.items()}, (f"PED-ANOVA over the {len(feasible)} feasible trials "
                                                   "(Optuna's PedAnovaImportanceEvaluator)")


def _trial_row(t) -> dict:
    return {"number": t.number, "objective_m": t.value if t.value < INFEASIBLE_OBJECTIVE_M else None,
            "feasible": is_feasible(t), "params": dict(t.params), "gains": t.user_attrs.get("gains"),
            "constraints": {k.split(":", 1)[-1]: v for k, v in _constraints(t).items()},
            "runs": t.user_attrs.get("runs")}


def _constraints(t) -> dict:
    return {k: v for k, v in t.system_attrs.items() if k.startswith("constraints:")}


def study_summary(study, top: int = 10) -> dict:
    """Plain data of a study: settings, counts, the best trial, the ``top`` feasible trials, every
    finished trial ("all")."""
    trials = _finished(study)
    feasible = sorted((t for t in trials if is_feasible(t)), key=lambda t: (t.value, t.number))
    best = best_trial(study)
    imp, note = param_importances(study)
    return {"study_name": study.study_name, "settings": study.user_attrs.get("mavquad_tune"),
            "trials": len(trials), "feasible": len(feasible),
            "not_completed": sum(1 for t in trials if t.user_attrs.get("runs")
                                 and any(r["status"] != "completed" for r in t.user_attrs["runs"])),
            "best": _trial_row(best) if best is not None else None,
            "top": [_trial_row(t) for t in feasible[:top]],
            "all": [_trial_row(t) for t in sorted(trials, key=lambda t: t.number)],
            "importance": imp, "importance_note": note}


def mission_text_with_gains(text: str, gains: dict, header: str = "") -> str:
    """``text`` (a mission file) with each of ``gains`` (field -> value or tuple) set in its
    ``[controller.gains]`` table: an existing line's value is replaced (its comment kept), a
    missing key is added, a missing table is created after ``[controller]``. ``header``: comment
    lines put first. The rest of the file is unchanged."""
    from mavquad.mission import _toml_value

    lines = text.splitlines()
    heads = [i for i, ln in enumerate(lines) if re.match(r"\s*\[", ln)]

    def section(name: str):
        for i in heads:
            if re.match(rf"\s*\[\s*{re.escape(name)}\s*\]\s*(#.*)?$", lines[i]):
                end = next((j for j in heads if j > i), len(lines))
                return i, end
        return None

    sec = section("controller.gains")
    if sec is None:
        ctl = section("controller")
        if ctl is None:
            raise ValueError("the mission has no [controller] table")
        at = ctl[1]
        while at > ctl[0] + 1 and not lines[at - 1].strip():
            at -= 1
        lines[at:at] = ["", "[controller.gains]"]
        sec = (at + 1, at + 2)
    start, end = sec
    for key, value in gains.items():
        v = _toml_value(tuple(float(x) for x in value) if isinstance(value, (tuple, list)) else float(value))
        pat = re.compile(rf"^(\s*){re.escape(key)}\s*=\s*(\[[^\]]*\]|[^#\s]+)(\s*#.*)?$")
        for i in range(start + 1, end):
            m = pat.match(lines[i])
            if m:
                lines[i] = f"{m.group(1)}{key} = {v}{m.group(3) or ''}"
                break
        else:
            at = end
            while at > start + 1 and not lines[at - 1].strip():
                at -= 1
            lines.insert(at, f"{key} = {v}")
            end += 1
    body = "\n".join(lines) + "\n"
    return (header.rstrip("\n") + "\n" + body) if header else body


def _cm(v) -> str:
    return "–" if v is None else f"{100.0 * v:.2f}"


def write_report(study, mission_path, out_dir, top: int = 10) -> dict:
    """Write DIR/best.toml (when a feasible trial exists), report.md, report.json, history.png and
    importance.png (when importance can be estimated). Returns the summary, with "written"."""
    from mavquad.mission import load_mission, parse_mission

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    s = study_summary(study, top)
    written = []
    best = s["best"]
    if best is not None:
        st = s["settings"]
        header = (f"# mavquad tune: the best feasible trial (#{best['number']} of {s['trials']}, study "
                  f"{s['study_name']!r}, via {st['via']}, scenarios {' '.join(st['scenarios'])}, "
                  f"{'+'.join(st.get('integrations', ['sampled']))}): objective "
                  f"{_cm(best['objective_m'])} cm\n# (the sum of the per-axis max deviations in the wind scenario; "
                  "docs/design1.md). Only the controller's position gains below differ from\n"
                  f"# {Path(mission_path).name}.")
        text = mission_text_with_gains(Path(mission_path).read_text(), best["gains"], header)
        parsed = parse_mission(text, source=str(out / "best.toml"))
        base = load_mission(mission_path)
        for k, v in best["gains"].items():  # the file says what the trial flew
            if _values(getattr(parsed.controller.gains, k)) != _values(v):
                raise RuntimeError(f"best.toml: {k} = {getattr(parsed.controller.gains, k)}, trial flew {v}")
        if replace(parsed.controller, gains=base.controller.gains, gains_given=()) != \
                replace(base.controller, gains_given=()):
            raise RuntimeError("best.toml: the controller differs from the mission beyond its gains")
        (out / "best.toml").write_text(text)
        written.append(out / "best.toml")
    written.append(_history_figure(study, out / "history.png"))
    if s["importance"] is not None:
        written.append(_importance_figure(s["importance"], s["importance_note"], out / "importance.png"))
    (out / "report.json").write_text(json.dumps(s, indent=1) + "\n")
    (out / "report.md").write_text(report_markdown(s))
    written += [out / "report.json", out / "report.md"]
    s["written"] = [str(p) for p in written]
    return s


def report_markdown(s: dict) -> str:
    st = s["settings"] or {}
    lines = [f"# mavquad tune: {st.get('mission')} ({st.get('controller')}, via {st.get('via')})", "",
             f"Study `{s['study_name']}`; scenarios {', '.join(st.get('scenarios', []))} "
             f"({', '.join(st.get('integrations', ['sampled']))}); metrics over "
             f"t >= {st.get('settle_time_s')} s. {s['trials']} trials, {s['feasible']} feasible, "
             f"{s['not_completed']} with a run that did not complete (infeasible).", "",
             "Objective: the sum over x, y, z of the per-axis max deviation in the wind scenario. Constraints "
             "(normalised violation value / limit - 1, feasible when <= 0): every run completes, the no-wind "
             "final error, the tilt, the chattering index" + (", the peak motor force" if st.get("via") == "direct"
                                                              else "") + " (docs/design1.md).", ""]
    b = s["best"]
    if b is None:
        lines += ["**No feasible trial**: best.toml is not written.", ""]
    else:
        lines += [f"## Best: trial {b['number']}, objective {_cm(b['objective_m'])} cm", "",
                  "| gain | value (x, y, z for a per-axis gain) |", "|---|---|"]
        lines += [f"| {k} | " + ", ".join(f"{x:.4g}" for x in _values(v)) + " |" for k, v in b["gains"].items()]
        lines += ["", "| scenario | integration | status | max dev x / y / z [cm] | final error [cm] | tilt [deg] | "
                      "peak force [N] | chattering [N/s] |", "|---|---|---|---|---|---|---|---|"]
        for r in b["runs"]:
            lines.append(f"| {r['scenario']} | {r.get('integration', 'sampled')} | {r['status']} | {' / '.join(_cm(v) for v in r['max_deviation_axis_m'])} "
                         f"| {_cm(r['final_error_m'])} | {_fmt(r['max_tilt_deg'], 1)} | "
                         f"{_fmt(r['peak_motor_force_N'], 1)} | {_fmt(r['chattering_n_per_s'], 3)} |")
        lines.append("")
    if s["top"]:
        names = list(s["top"][0]["params"])
        lines += [f"## The top {len(s['top'])} feasible trials", "",
                  "| trial | objective [cm] | " + " | ".join(names) + " | closest limit (value / limit - 1) |",
                  "|---|---|" + "---|" * len(names) + "---|"]
        for t in s["top"]:
            limits = {k: v for k, v in t["constraints"].items() if k != "completed"}
            c = max(limits.items(), key=lambda kv: kv[1]) if limits else ("–", 0.0)
            lines.append(f"| {t['number']} | {_cm(t['objective_m'])} | " +
                         " | ".join(f"{t['params'][n]:.4g}" for n in names) + f" | {c[0]} ({c[1]:+.3f}) |")
        lines.append("")
    lines += ["## Figures", "", "![optimisation history](history.png)", ""]
    if s["importance"] is not None:
        lines += ["![parameter importance](importance.png)", "",
                  "| parameter | importance |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in s["importance"].items()]
        lines.append("")
    lines += [s["importance_note"] + ".", ""]
    return "\n".join(lines)


def _fmt(v, nd: int) -> str:
    return "–" if v is None else f"{v:.{nd}f}"


def _history_figure(study, path: Path) -> Path:
    """Objective per trial (feasible dots, infeasible crosses at their measured objective, an
    aborted or diverged candidate at the top edge) and the best feasible so far."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    trials = sorted(_finished(study), key=lambda t: t.number)
    fig = Figure(figsize=(8.0, 4.5))
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.12, top=0.9)
    ax = fig.subplots()
    ok = [(t.number, 100.0 * t.value) for t in trials if is_feasible(t)]
    bad = [(t.number, 100.0 * t.value) for t in trials if not is_feasible(t) and t.value < INFEASIBLE_OBJECTIVE_M]
    lost = [t.number for t in trials if not is_feasible(t) and t.value >= INFEASIBLE_OBJECTIVE_M]
    if ok:
        ax.plot(*zip(*ok), "o", ms=4, color="tab:blue", label="feasible")
        best, run = math.inf, []
        for t in trials:
            if is_feasible(t):
                best = min(best, 100.0 * t.value)
            run.append((t.number, best if math.isfinite(best) else float("nan")))
        ax.step(*zip(*run), where="post", color="tab:red", lw=1.5, label="best feasible so far")
    if bad:
        ax.plot(*zip(*bad), "x", ms=5, color="tab:gray", label="infeasible (constraint)")
    values = [v for _, v in ok + bad]
    top = max(values) * 1.5 if values else 1.0
    if lost:
        ax.plot(lost, [top] * len(lost), "v", ms=5, color="tab:orange", label="a run did not complete")
    if values:
        ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective: sum of per-axis max deviation [cm]")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(loc="best", fontsize=8)
    st = study.user_attrs.get("mavquad_tune") or {}
    ax.set_title(f"mavquad tune {st.get('mission')} ({st.get('controller')}, via {st.get('via')}): history")
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100, format="png")
    return path


def _importance_figure(importance: dict, note: str, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = list(importance)[::-1]
    fig = Figure(figsize=(7.0, 0.5 * len(names) + 1.6))
    fig.subplots_adjust(left=0.22, right=0.96, bottom=0.25, top=0.85)
    ax = fig.subplots()
    ax.barh(names, [importance[n] for n in names], color="tab:blue")
    ax.set_xlabel("importance (normalised)")
    ax.set_title("parameter importance")
    fig.text(0.01, 0.02, note, fontsize=7)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=100, format="png")
    return path
