"""Basin-of-attraction study of Designs II and III (issue #6; ``mavquad study basin``).

The thesis claims that with the adaptation "a random set of coefficients" needs no manual
tuning. This study measures it: draw N initial coefficient sets (Cx, Cy) from the documented
distribution below, fly every set twice with :func:`studies.direct.fly_batch` (batches of
:data:`BATCH_SIZE` vehicles per mode, each a task of :mod:`studies.cluster`), and classify
each flight.

**Modes.** ``adaptive``: the design's adaptation on (Design II (50)–(58), Design III
(86)–(94)). ``fixed``: ``adaptation_freeze_s = 0`` (A8), i.e. the fixed PD (A4) of the
initial coefficients. Same gains (default spec §10.4 / §10.5), same scenario.

**Distribution** (:data:`DISTRIBUTION`, drawn per sample, x and y sets independent):

* magnitudes ``|C_i|``, i = 1..4, log-uniform on [0.25, 4] (the thesis's cases use 0.3..3);
* signs relative to the stable pattern of spec §8 (x: ``+ + + +``, y: ``− − + +``): C1 and C2
  each get the *wrong* sign with probability 0.25, independently. These are the thesis's
  wrong-sign coefficients (Design II Case III: Cx2 and Cy1). C3 and C4 keep their signs:
  ``C4 > 0`` is no loss of generality (flipping all four signs leaves (49)/(54) and both
  adaptation laws unchanged), and the thesis never flips C3.

One coefficient set per sample; both axes of the sample are stable under §8 (Hurwitz) for
about 7 % of draws (both axes need correct signs and ``|C2| C3 > |C1| C4``).

**Outcomes** (``tol_m`` = 2 cm, ``settle_window_s`` = 10 s by default; T = the duration):

* ``diverged``: the batch runner's divergence flag (tilt beyond 90°, an error over 100 m or a
  non-finite state, checked every 10 ms) or a non-finite final or window error;
* ``converged``: not diverged and the distance to the waypoint stays below ``tol_m`` over the
  whole window ``[T − settle_window_s, T]`` (sampled at every controller call, or every
  step's start in the continuous integration, and at T; ``fly_batch(window_from_s=)``);
* ``oscillating``: neither (bounded in T but not settled inside ``tol_m``: a sustained or
  growing oscillation, a slow drift, or a convergence still under way).

Also recorded per sample: whether the initial set is Hurwitz on both axes (spec §8,
:func:`mavquad.control.stability.coefficients_stable`) with the smaller margin, and for the
adaptive mode the same for the final coefficients (NaN coefficients and margin, ``False``,
for a diverged flight, whose coefficients are not meaningful after the vehicle was stopped;
its window and final errors are NaN too).

Both integrations fly on the compiled batch (studies/compiled.py, where numba is on); a
sample's result is the same on the reference batch loop (``MAVQUAD_DIRECT_PATH=reference``).

Deterministic for a given seed (the runtime fields aside). Conditions otherwise those of
spec §9: hover start at the origin, step waypoint, ideal actuators, no ground, RK4 at 1 ms,
the controller every step.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Optional

import numpy as np

from mavquad.control.adaptive_pd import AdaptivePDController, AdaptivePDGains
from mavquad.control.autotune_pd import AutotunePDController, AutotunePDGains
from mavquad.control.stability import coefficients_stable
from mavquad.vehicle import THESIS_QUADROTOR
from studies.cluster import run_tasks
from studies.direct import Scenario, Waypoint, fly_batch

OUTCOMES = ("converged", "oscillating", "diverged")
MODES = ("fixed", "adaptive")

#: The "wide" sampling distribution of the initial coefficients (see the module docstring): the
#: study's first one, kept as it was (DISTRIBUTIONS["wide"]).
DISTRIBUTION = {
    "magnitude": "log-uniform",
    "magnitude_range": (0.25, 4.0),
    "stable_signs_x": (1, 1, 1, 1),
    "stable_signs_y": (-1, -1, 1, 1),
    "wrong_sign_probability": (0.25, 0.25, 0.0, 0.0),  # per coefficient C1..C4
    "axes": "Cx and Cy drawn independently",
    "description": ("|C_i| log-uniform on [0.25, 4] for i = 1..4 on each axis; signs from the spec §8 stable "
                    "pattern (x: + + + +, y: - - + +) with C1 and C2 each flipped (wrong sign) with "
                    "probability 0.25, independently; C3, C4 keep their signs (C4 > 0 without loss of "
                    "generality); Cx and Cy independent; gamma fixed at spec §10"),
    "gamma": "spec",
}

#: The "thesis" distribution: coefficient sets that look like the thesis's own (spec §6.6, §7.3:
#: Design II Cases I-III, Design III Cases 1-3). Their magnitudes are 0.3..3; one case in six
#: (Design II Case III) has wrong signs, one per axis (Cx2, Cy1); and the thesis tuned gamma per
#: case ("highly sensitive"), so gamma is drawn too, x = y as the thesis sets it, log-uniform over
#: a decade centred on the spec §10 value (II: 0.1, III: 0.01; eta = beta = 0.1 kept).
THESIS_DISTRIBUTION = {
    "magnitude": "log-uniform",
    "magnitude_range": (0.3, 3.0),
    "stable_signs_x": (1, 1, 1, 1),
    "stable_signs_y": (-1, -1, 1, 1),
    "wrong_sign_sample_probability": 1.0 / 6.0,  # then one of C1, C2 flipped on each axis
    "axes": "Cx and Cy magnitudes independent; the wrong-sign draw per sample",
    "gamma": "drawn",
    "gamma_range": {2: (0.1 / math.sqrt(10.0), 0.1 * math.sqrt(10.0)), 3: (0.01 / math.sqrt(10.0), 0.01 * math.sqrt(10.0))},
    "description": ("|C_i| log-uniform on [0.3, 3] on each axis (the thesis's sets use 0.3..3); signs the spec §8 "
                    "stable pattern, except with probability 1/6 per sample (the thesis: 1 case of 6), where one "
                    "of C1, C2 (uniformly) is flipped on each axis (as Design II Case III: Cx2, Cy1); gamma_x = "
                    "gamma_y drawn per sample log-uniform on [0.0316, 0.316] (Design II, around spec §10.4's 0.1) "
                    "or [0.00316, 0.0316] (Design III, around §10.5's 0.01)"),
}
DISTRIBUTIONS = {"wide": DISTRIBUTION, "thesis": THESIS_DISTRIBUTION}
#: The classes of an initial set the headline is split by (distribution-free: given the class).
CLASSES = ("initially_hurwitz", "correct_signs_not_hurwitz", "wrong_signs")
INTEGRATIONS = ("continuous", "sampled")
#: Samples per task (:func:`fly_task`): seconds of work on the batch path, few enough tasks that
#: the scheduler's overhead is nothing, many enough to share 10^4 samples among workers. The
#: result does not depend on it.
BATCH_SIZE = 1000

#: Per design: the thesis's waypoint and duration (spec §6.6, §7.3), controller and gains.
DESIGNS = {
    2: {"controller": AdaptivePDController, "gains": AdaptivePDGains, "waypoint": (0.5, 0.5, 0.5),
        "duration_s": 60.0, "spec": "§6 (Design II), gains §10.4"},
    3: {"controller": AutotunePDController, "gains": AutotunePDGains, "waypoint": (1.0, 1.0, 1.0),
        "duration_s": 60.0, "spec": "§7 (Design III), gains §10.5"},
}


def draw_coefficients(samples: int, seed: int = 0, distribution: str = "wide") -> tuple:
    """``(Cx, Cy)``, each an array of shape (samples, 4), from ``DISTRIBUTIONS[distribution]``."""
    if distribution == "thesis":
        return _draw_thesis(samples, seed)[:2]
    if distribution != "wide":
        raise ValueError(f"distribution must be one of {', '.join(DISTRIBUTIONS)}, got {distribution!r}")
    rng = np.random.default_rng(seed)
    lo, hi = DISTRIBUTION["magnitude_range"]
    flip_p = np.asarray(DISTRIBUTION["wrong_sign_probability"], dtype=float)
    out = []
    for signs in (DISTRIBUTION["stable_signs_x"], DISTRIBUTION["stable_signs_y"]):
        mag = np.exp(rng.uniform(math.log(lo), math.log(hi), size=(samples, 4)))
        wrong = rng.random(size=(samples, 4)) < flip_p
        out.append(mag * np.asarray(signs, dtype=float) * np.where(wrong, -1.0, 1.0))
    return out[0], out[1]


def _draw_thesis(samples: int, seed: int, design: int = 2) -> tuple:
    """(Cx, Cy, gamma) from :data:`THESIS_DISTRIBUTION` (gamma for ``design``)."""
    d = THESIS_DISTRIBUTION
    rng = np.random.default_rng(seed)
    lo, hi = d["magnitude_range"]
    wrong = rng.random(samples) < d["wrong_sign_sample_probability"]
    out = []
    for signs in (d["stable_signs_x"], d["stable_signs_y"]):
        mag = np.exp(rng.uniform(math.log(lo), math.log(hi), size=(samples, 4)))
        which = rng.integers(0, 2, size=samples)  # C1 or C2
        flip = np.ones((samples, 4))
        flip[np.arange(samples), which] = np.where(wrong, -1.0, 1.0)
        out.append(mag * np.asarray(signs, dtype=float) * flip)
    glo, ghi = d["gamma_range"][design]
    gamma = np.exp(rng.uniform(math.log(glo), math.log(ghi), size=samples))
    return out[0], out[1], gamma


def coefficient_class(Cx: np.ndarray, Cy: np.ndarray, hurwitz: np.ndarray) -> np.ndarray:
    """Index into :data:`CLASSES` per set: Hurwitz on both axes; all signs the spec §8 pattern but
    not Hurwitz; at least one coefficient with the wrong sign."""
    right = (np.all(np.sign(Cx) == np.asarray(DISTRIBUTION["stable_signs_x"]), axis=1)
             & np.all(np.sign(Cy) == np.asarray(DISTRIBUTION["stable_signs_y"]), axis=1))
    return np.where(hurwitz, 0, np.where(right, 1, 2))


def _classify(diverged: np.ndarray, final_err: np.ndarray, window_max: np.ndarray, tol_m: float) -> np.ndarray:
    """Outcome index into :data:`OUTCOMES` per vehicle (criteria in the module docstring)."""
    bad = diverged | ~np.isfinite(final_err) | ~np.isfinite(window_max)
    ok = ~bad & (window_max < tol_m) & (final_err < tol_m)
    return np.where(bad, 2, np.where(ok, 0, 1))


def _gains_dict(gains) -> dict:
    d = {}
    for f in dataclasses.fields(gains):
        if f.name in ("Cx", "Cy"):
            continue
        v = getattr(gains, f.name)
        d[f.name] = list(v) if isinstance(v, tuple) else v
    return d


def _fly_mode(design: int, gains, Cx: np.ndarray, Cy: np.ndarray, scenario: Scenario, waypoint,
              window_s: float, tol_m: float, adaptive: bool, gamma: Optional[np.ndarray] = None) -> dict:
    spec = DESIGNS[design]
    n = Cx.shape[0]
    g = dataclasses.replace(gains, Cx=tuple(Cx[:, i].copy() for i in range(4)),
                            Cy=tuple(Cy[:, i].copy() for i in range(4)))
    if gamma is not None:
        g = dataclasses.replace(g, gamma_x=gamma.copy(), gamma_y=gamma.copy())
    ctrl = spec["controller"](scenario.params, g, adaptation_freeze_s=None if adaptive else 0.0)
    t0 = time.perf_counter()
    res = fly_batch(ctrl, np.tile(np.asarray(waypoint, dtype=float), (n, 1)), scenario,
                    window_from_s=scenario.duration_s - window_s)
    runtime = time.perf_counter() - t0
    final_err = np.asarray(res.final_error_m, dtype=float)
    window_max = res.window_max_error_m
    outcome = _classify(res.diverged, final_err, window_max, tol_m)
    Cx_f = np.column_stack([np.broadcast_to(np.asarray(c, dtype=float), (n,)) for c in ctrl.Cx])
    Cy_f = np.column_stack([np.broadcast_to(np.asarray(c, dtype=float), (n,)) for c in ctrl.Cy])
    with np.errstate(all="ignore"):
        ok_f, margin_f = coefficients_stable(tuple(Cx_f.T), tuple(Cy_f.T), gains.Kx, gains.Ky,
                                             scenario.params.g_m_s2)
    dead = outcome == 2
    # A diverged vehicle was stopped: its coefficients after that are not meaningful (and differ
    # between the compiled batch, which stops its memory too, and the reference one).
    Cx_f[dead] = np.nan
    Cy_f[dead] = np.nan
    ok_f = np.where(dead, False, ok_f)
    margin_f = np.where(dead, np.nan, margin_f)
    return {"outcome": outcome, "final_error_m": final_err, "window_max_error_m": window_max,
            "diverged_at_s": np.asarray(res.diverged_at_s, dtype=float), "Cx_final": Cx_f, "Cy_final": Cy_f,
            "final_hurwitz": np.asarray(ok_f, dtype=bool), "final_margin_1_s": np.asarray(margin_f, dtype=float),
            "runtime_s": runtime}


def _counts(outcome: np.ndarray, mask: Optional[np.ndarray] = None) -> dict:
    o = outcome if mask is None else outcome[mask]
    return {name: int(np.count_nonzero(o == i)) for i, name in enumerate(OUTCOMES)}


def _fractions(counts: dict) -> dict:
    n = sum(counts.values())
    return {k: (v / n if n else None) for k, v in counts.items()}


def _list(a) -> list:
    """An array as JSON-ready nested lists (NaN/inf -> None)."""
    a = np.asarray(a)
    if a.dtype == bool:
        return a.tolist()
    return [_list(r) if np.ndim(r) else (float(r) if math.isfinite(float(r)) else None) for r in a]


def basin_study(design: int, samples: Optional[int], seed: int = 0, duration_s: Optional[float] = None,
                waypoint: Optional[tuple] = None, gains=None, coefficients: Optional[tuple] = None,
                settle_window_s: float = 10.0, tol_m: float = 0.02, dt_s: float = 1e-3,
                distribution: str = "wide", integration: str = "sampled", batch_size: int = BATCH_SIZE,
                workers: Optional[int] = None, scheduler: Optional[str] = None) -> dict:
    """Run the basin-of-attraction study of Design ``design`` (2 or 3); returns a JSON-ready dict.

    ``samples`` coefficient sets are drawn from :data:`DISTRIBUTION` with ``seed``, unless
    ``coefficients = (Cx, Cy)`` (each (N, 4)) gives them (then ``samples`` may be None or must
    be N). ``duration_s`` and ``waypoint`` default to the thesis's for the design (spec §6.6:
    (0.5, 0.5, 0.5), §7.3: (1, 1, 1); 60 s). ``gains``: an ``AdaptivePDGains`` /
    ``AutotunePDGains`` (its Cx, Cy are replaced by the samples); default §10.4 / §10.5.

    ``distribution``: "wide" (:data:`DISTRIBUTION`, gamma fixed) or "thesis"
    (:data:`THESIS_DISTRIBUTION`, gamma drawn per sample). ``integration``: "sampled" (the
    controller every 1 ms step, zero-order hold, Euler coefficients), "continuous" (at every
    RK4 stage, studies/continuous.py) or "both" (continuous at the top level, the sampled result
    under ``"sampled"``, the same keys).

    Result keys: ``fractions`` and ``counts`` per mode (``fixed``, ``adaptive``),
    ``by_initial_stability`` (initially Hurwitz or not × outcome, per mode), ``transitions``
    (fixed outcome × adaptive outcome), ``final_hurwitz`` (adaptive mode, per outcome),
    ``distribution``, ``criteria``, ``scenario``, ``gains``, ``seed``, ``runtime_s`` (``wall``:
    the flights' wall time; ``total``, ``fixed``, ``adaptive``: flight seconds summed over the
    tasks; ``tasks``: their number) and the per-sample data under ``per_sample``.

    Where it runs (:func:`studies.cluster.run_tasks`): the flights are tasks of ``batch_size``
    samples, one mode and one integration each (:func:`fly_task`); ``workers`` local worker
    processes or the Dask cluster at ``scheduler``, in this process by default. The samples
    are drawn here, each with its own fixed place in the draw, so the result (``runtime_s``
    aside) is the same whatever the batch size, the workers or the cluster.
    """
    if isinstance(design, bool) or design not in DESIGNS:
        raise ValueError(f"design must be 2 or 3, got {design!r}")
    spec = DESIGNS[design]
    if coefficients is not None:
        Cx, Cy = (np.asarray(c, dtype=float) for c in coefficients)
        if Cx.ndim != 2 or Cx.shape[1] != 4 or Cy.shape != Cx.shape or Cx.shape[0] < 1:
            raise ValueError("coefficients must be (Cx, Cy), each of shape (N, 4) with N >= 1")
        if not (np.all(np.isfinite(Cx)) and np.all(np.isfinite(Cy))):
            raise ValueError("coefficients must be finite")
        if samples is not None and samples != Cx.shape[0]:
            raise ValueError(f"samples = {samples} but {Cx.shape[0]} coefficient sets were given")
        samples = Cx.shape[0]
        source = "given"
        gamma = None
    else:
        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples <= 0:
            raise ValueError(f"samples must be a positive integer, got {samples!r}")
        if distribution not in DISTRIBUTIONS:
            raise ValueError(f"distribution must be one of {', '.join(DISTRIBUTIONS)}, got {distribution!r}")
        if distribution == "thesis":
            Cx, Cy, gamma = _draw_thesis(int(samples), seed, design)
        else:
            Cx, Cy = draw_coefficients(int(samples), seed)
            gamma = None
        source = "drawn"
    if integration not in INTEGRATIONS + ("both",):
        raise ValueError(f"integration must be one of continuous, sampled, both, got {integration!r}")
    samples = int(samples)
    duration_s = float(spec["duration_s"] if duration_s is None else duration_s)
    waypoint = tuple(float(v) for v in (spec["waypoint"] if waypoint is None else waypoint))
    if len(waypoint) != 3 or not all(math.isfinite(v) for v in waypoint):
        raise ValueError(f"waypoint must be 3 finite numbers, got {waypoint!r}")
    if not (math.isfinite(settle_window_s) and 0 < settle_window_s <= duration_s):
        raise ValueError(f"settle_window_s must be in (0, duration_s], got {settle_window_s!r}")
    if not (math.isfinite(tol_m) and tol_m > 0):
        raise ValueError(f"tol_m must be > 0, got {tol_m!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    gains = spec["gains"]() if gains is None else gains
    if not isinstance(gains, spec["gains"]):
        raise ValueError(f"design {design} needs {spec['gains'].__name__} gains, got {type(gains).__name__}")
    params = THESIS_QUADROTOR
    with np.errstate(all="ignore"):
        ok0, margin0 = coefficients_stable(tuple(Cx.T), tuple(Cy.T), gains.Kx, gains.Ky, params.g_m_s2)
    ok0 = np.asarray(ok0, dtype=bool)
    cls = coefficient_class(Cx, Cy, ok0)
    hows = INTEGRATIONS if integration == "both" else (integration,)
    scenarios = {how: Scenario(waypoints=(Waypoint(waypoint),), duration_s=duration_s, params=params, dt_s=dt_s,
                               integration=how) for how in hows}
    keys, tasks = [], []
    for how in hows:
        for m in MODES:
            for lo in range(0, samples, int(batch_size)):
                sl = slice(lo, min(samples, lo + int(batch_size)))
                keys.append((how, m))
                tasks.append((design, gains, Cx[sl], Cy[sl], scenarios[how], waypoint, settle_window_s, tol_m,
                              m == "adaptive", None if gamma is None else gamma[sl]))
    t0 = time.perf_counter()
    done = run_tasks(fly_task, tasks, scheduler=scheduler, workers=workers,
                     progress=f"basin ({samples} sets)")
    wall_s = time.perf_counter() - t0
    per = {how: _study_one({m: _join([r for k, r in zip(keys, done) if k == (how, m)]) for m in MODES}, ok0, cls)
           for how in hows}
    out = per[hows[0]]
    out["integration"] = hows[0]
    if integration == "both":
        out["sampled"] = per["sampled"]
        out["sampled"]["integration"] = "sampled"
    per_sample = {
        "Cx0": _list(Cx), "Cy0": _list(Cy), "initial_hurwitz": _list(ok0), "initial_margin_1_s": _list(margin0),
        "class": [CLASSES[i] for i in cls],
    }
    if gamma is not None:
        per_sample["gamma"] = _list(gamma)
    for how, r in per.items():
        (per_sample if how == hows[0] else per_sample.setdefault("sampled", {})).update(r.pop("_per_sample"))
    dist = DISTRIBUTIONS[distribution] if source == "drawn" else {"description": "coefficient sets given by the caller"}
    out.update({
        "study": "basin",
        "design": design,
        "controller": spec["controller"].name,
        "spec": spec["spec"],
        "samples": samples,
        "seed": int(seed) if source == "drawn" else None,
        "coefficients": source,
        "distribution_name": distribution if source == "drawn" else "given",
        "distribution": _jsonable(dist),
        "criteria": {
            "diverged": "studies.direct.fly_batch divergence flag (tilt > 90 deg, error > 100 m or non-finite state, "
                        "checked every 10 ms), or a non-finite final/window error",
            "converged": f"not diverged and distance to the waypoint < {tol_m} m over the whole last "
                         f"{settle_window_s} s (every controller call, and at the end)",
            "oscillating": "neither: bounded but not settled within the tolerance in the window",
            "hurwitz": "spec §8 Routh-Hurwitz of both the x-theta and y-phi sliding cubics (A9); margin = "
                       "-max Re(closed-loop poles), the smaller of the two axes",
            "modes": "fixed = adaptation_freeze_s 0 (the fixed PD of the initial coefficients); "
                     "adaptive = the design's adaptation on for the whole flight",
            "classes": "initially_hurwitz: both axes Hurwitz (spec §8); correct_signs_not_hurwitz: every sign the "
                       "§8 stable pattern, not Hurwitz; wrong_signs: at least one coefficient of the wrong sign",
            "integration": "continuous: the controller at every RK4 stage, the coefficients integrated with the "
                           "plant (the thesis's simulation); sampled: the controller every 1 ms step, zero-order "
                           "hold, coefficients by explicit Euler",
        },
        "scenario": {"waypoint_m": list(waypoint), "duration_s": duration_s, "dt_s": dt_s,
                     "settle_window_s": settle_window_s, "tol_m": tol_m,
                     "start": "hovering at the origin", "actuators": "ideal", "ground": False},
        "gains": _gains_dict(gains),
        "initial_hurwitz": {"count": int(np.count_nonzero(ok0)), "fraction": float(np.mean(ok0))},
        "class_counts": {c: int(np.count_nonzero(cls == i)) for i, c in enumerate(CLASSES)},
        "per_sample": per_sample,
    })
    if "sampled" in out:
        out["runtime_s"]["sampled"] = out["sampled"]["runtime_s"]["total"]
    out["runtime_s"]["wall"] = wall_s
    out["runtime_s"]["tasks"] = len(tasks)
    return out


def _jsonable(d: dict) -> dict:
    return {str(k): (list(v) if isinstance(v, tuple) else _jsonable(v) if isinstance(v, dict) else v)
            for k, v in d.items()}


def fly_task(task: tuple) -> dict:
    """One task of the study (a worker runs it): one mode of one integration for a batch of
    samples, ``task = (design, gains, Cx, Cy, scenario, waypoint, settle_window_s, tol_m, adaptive,
    gamma)``. Returns the per-sample summaries only (numpy arrays: 25 bytes a sample in the fixed
    mode, 98 in the adaptive one, plus the pickle's fixed overhead), never the flight records."""
    design, gains, Cx, Cy, scenario, waypoint, window_s, tol_m, adaptive, gamma = task
    r = _fly_mode(design, gains, Cx, Cy, scenario, waypoint, window_s, tol_m, adaptive, gamma)
    r["outcome"] = r["outcome"].astype(np.int8)
    if not adaptive:  # the final coefficients of a frozen adaptation are the initial ones
        for k in ("Cx_final", "Cy_final", "final_hurwitz", "final_margin_1_s"):
            del r[k]
    return r


def _join(parts: list) -> dict:
    """The tasks of one mode, in sample order, as one :func:`fly_task` result; ``runtime_s`` the
    sum of theirs (flight seconds, not wall time)."""
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "runtime_s"}
    out["runtime_s"] = float(sum(p["runtime_s"] for p in parts))
    return out


def _study_one(runs: dict, ok0: np.ndarray, cls: np.ndarray) -> dict:
    """Both modes of one integration (``runs[mode]``, :func:`_join`): the counts, the splits and
    the per-sample data."""
    runtime = sum(runs[m]["runtime_s"] for m in MODES)

    counts = {m: _counts(runs[m]["outcome"]) for m in MODES}
    by_initial = {m: {"hurwitz": _counts(runs[m]["outcome"], ok0), "not_hurwitz": _counts(runs[m]["outcome"], ~ok0)}
                  for m in MODES}
    by_class = {m: {c: _counts(runs[m]["outcome"], cls == i) for i, c in enumerate(CLASSES)} for m in MODES}
    fo, ao = runs["fixed"]["outcome"], runs["adaptive"]["outcome"]
    transitions = {f: {a: int(np.count_nonzero((fo == i) & (ao == j))) for j, a in enumerate(OUTCOMES)}
                   for i, f in enumerate(OUTCOMES)}
    fh = runs["adaptive"]["final_hurwitz"]
    final_hurwitz = {o: {"hurwitz": int(np.count_nonzero((ao == i) & fh)),
                         "not_hurwitz": int(np.count_nonzero((ao == i) & ~fh))}
                     for i, o in enumerate(OUTCOMES) if o != "diverged"}
    per_sample = {}
    for m in MODES:
        r = runs[m]
        per_sample[m] = {"outcome": [OUTCOMES[i] for i in r["outcome"]], "final_error_m": _list(r["final_error_m"]),
                         "window_max_error_m": _list(r["window_max_error_m"]),
                         "diverged_at_s": _list(r["diverged_at_s"])}
    per_sample["adaptive"].update({"Cx_final": _list(runs["adaptive"]["Cx_final"]),
                                   "Cy_final": _list(runs["adaptive"]["Cy_final"]),
                                   "final_hurwitz": _list(fh),
                                   "final_margin_1_s": _list(runs["adaptive"]["final_margin_1_s"])})
    return {
        "counts": counts,
        "fractions": {m: _fractions(counts[m]) for m in MODES},
        "by_class": by_class,
        "by_initial_stability": by_initial,
        "transitions": transitions,
        "final_hurwitz": final_hurwitz,
        "runtime_s": {"total": runtime, **{m: runs[m]["runtime_s"] for m in MODES}},
        "_per_sample": per_sample,
    }


_COLOURS = {"converged": "tab:green", "oscillating": "tab:orange", "diverged": "tab:red"}


def plot_basin(result: dict, path) -> Path:
    """Scatter: initial Hurwitz margin (x) vs the largest error in the settling window (y, log),
    one panel per mode (fixed | adaptive), coloured by outcome; diverged flights on a band at
    the top. Matplotlib Figure + Agg (no pyplot state), as :mod:`mavquad.plots`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ps = result["per_sample"]
    margin = np.array([np.nan if v is None else v for v in ps["initial_margin_1_s"]], dtype=float)
    tol = result["scenario"]["tol_m"]
    errs = {m: np.array([np.nan if v is None else v for v in ps[m]["window_max_error_m"]], dtype=float)
            for m in MODES}
    finite = np.concatenate([errs[m][np.isfinite(errs[m]) & (np.array(ps[m]["outcome"]) != "diverged")]
                             for m in MODES])
    top = max(10.0, float(np.max(finite)) * 3.0) if finite.size else 10.0  # the diverged band
    fig = Figure(figsize=(11.0, 4.8), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, mode in zip(axes, MODES):
        r = ps[mode]
        err = errs[mode]
        outcome = np.array(r["outcome"])
        frac = result["fractions"][mode]
        for o in OUTCOMES:
            sel = outcome == o
            y = np.where(sel & (o == "diverged"), top, err)[sel]
            ax.scatter(margin[sel], y, s=9, alpha=0.6, color=_COLOURS[o], marker="x" if o == "diverged" else "o",
                       label=f"{o} {frac[o] * 100:.1f} %")
        ax.axvline(0.0, color="k", lw=0.8, ls="--")
        ax.axhline(tol, color="tab:green", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.set_xlabel("initial Hurwitz margin, min over x and y [1/s] (> 0: stable)")
        ax.set_title(f"{mode}" + (" (adaptation frozen at 0: PD of the initial C)" if mode == "fixed"
                                  else " (adaptation on)"), fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    axes[0].set_ylabel("max error over the settling window [m] (diverged: top band)")
    fig.suptitle(f"Design {'II' if result['design'] == 2 else 'III'} basin of attraction: "
                 f"{result['samples']} initial coefficient sets, seed {result['seed']}, "
                 f"{result['scenario']['duration_s']:g} s to {tuple(result['scenario']['waypoint_m'])}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110, format="png")
    return path


def summary_text(result: dict) -> str:
    """A short human-readable report of a :func:`basin_study` result: the per-class split first
    (the headline: it holds given the class, whatever the distribution), then the totals."""
    lines = [f"basin study: design {result['design']} ({result['controller']}), {result['samples']} sets, "
             f"distribution {result.get('distribution_name')}, seed {result['seed']}, "
             f"{result['scenario']['duration_s']:g} s to {tuple(result['scenario']['waypoint_m'])}",
             f"  initially Hurwitz: {result['initial_hurwitz']['count']} "
             f"({result['initial_hurwitz']['fraction'] * 100:.1f} %); classes: "
             + ", ".join(f"{c.replace('_', ' ')} {n}" for c, n in result["class_counts"].items())]
    views = [(result["integration"], result)] + ([("sampled", result["sampled"])] if "sampled" in result else [])
    for how, r in views:
        lines.append(f"  [{how}] per class: converged / oscillating / diverged")
        for m in MODES:
            cells = []
            for c in CLASSES:
                k = r["by_class"][m][c]
                cells.append(f"{c.replace('_', ' ')} {k['converged']}/{k['oscillating']}/{k['diverged']}")
            lines.append(f"    {m:<9} " + "; ".join(cells))
    for how, r in views:
        lines.append(f"  [{how}] {'mode':<10}" + "".join(f"{o:>13}" for o in OUTCOMES))
        for m in MODES:
            f, c = r["fractions"][m], r["counts"][m]
            lines.append(f"  [{how}] {m:<10}" + "".join(f"{c[o]:>5} {f[o] * 100:5.1f} %" for o in OUTCOMES))
    rt = result["runtime_s"]
    lines.append(f"  runtime {rt['wall']:.1f} s wall, {rt['tasks']} tasks; flights {rt['total']:.1f} s"
                 + (f" (+ sampled {rt['sampled']:.1f} s)" if "sampled" in result else "") + " summed over the tasks")
    return "\n".join(lines)


def write_outputs(result: dict, out_dir) -> tuple:
    """Write ``basin.json`` and ``basin.png`` into ``out_dir``; returns their paths."""
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jp = out / "basin.json"
    jp.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return jp, plot_basin(result, out / "basin.png")
