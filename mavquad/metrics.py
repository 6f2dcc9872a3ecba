"""Flight metrics of a :class:`~mavquad.record.FlightRecord`: pure numpy, JSON-ready.

Everything is in the record's units (thesis frame ENU/FLU, SI): metres, seconds, newtons,
radians (tilt reported in degrees). The tracking error is ``e = position - reference``.

Windows
-------
* **whole run** -- every usable sample (``max_tilt_deg``, ``control_effort_N2s``,
  ``chattering_total_n_per_s``, motor-force extremes).
* **settle window** -- samples with ``t >= settle_time_s`` (steady-state metrics:
  ``max_deviation*``, ``rms_error*``, ``chattering_n_per_s``). When no sample reaches
  ``settle_time_s`` the last 20 % of the samples are used instead and
  ``settle_window_fallback`` is True. ``settle_window_s`` = [first, last] sample time of
  the window actually used.
* **current leg** -- samples from the last change of the reference (waypoint switch) to
  the end (``settling_time*``, ``overshoot*``); ``reference_switch_time_s`` is its start
  (the first sample time when the reference never changes).

Non-finite data (a diverged run may end in NaN rows) are ignored row by row: each metric
uses the rows where the arrays it reads are finite; a metric with nothing left is None.
All values are plain Python floats / ints / bools / lists / None.
"""

from __future__ import annotations

import math

import numpy as np

from mavquad.record import FlightRecord

AXES = ("x", "y", "z")
FALLBACK_FRACTION = 0.2
_REF_CHANGE_TOL_M = 1e-9


def _f(x) -> float | None:
    """Plain float, or None for None / non-finite."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _fl(xs) -> list:
    return [_f(x) for x in xs]


def _rows_finite(*arrays: np.ndarray) -> np.ndarray:
    """Mask of rows where every given array (1-D or 2-D, same length) is finite."""
    ok = np.ones(len(arrays[0]), dtype=bool)
    for a in arrays:
        a = np.asarray(a, dtype=float)
        ok &= np.isfinite(a).all(axis=1) if a.ndim > 1 else np.isfinite(a)
    return ok


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    if len(t) < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def chattering_window(record: FlightRecord, t0: float | None = None,
                      t1: float | None = None) -> float | None:
    """Total variation of the motor forces per second in ``t0 <= t <= t1`` [N/s].

    ``sum_i sum_k |F_i[k+1] - F_i[k]| / (t_last - t_first)`` over the finite samples in the
    window (all four motors summed; None bounds = open). None if fewer than two samples or
    zero duration.
    """
    t = np.asarray(record.t_s, dtype=float)
    F = np.asarray(record.motor_forces_N, dtype=float)
    ok = _rows_finite(t, F)
    if t0 is not None:
        ok &= t >= t0
    if t1 is not None:
        ok &= t <= t1
    t, F = t[ok], F[ok]
    if len(t) < 2 or t[-1] <= t[0]:
        return None
    return _f(np.abs(np.diff(F, axis=0)).sum() / (t[-1] - t[0]))


def _settle_window(t: np.ndarray, settle_time_s: float) -> tuple[np.ndarray, bool]:
    """Indices (into ``t``) of the settle window and whether the 20 % fallback was used."""
    idx = np.nonzero(t >= settle_time_s)[0]
    if len(idx) or len(t) == 0:
        return idx, False
    n = max(1, int(math.ceil(FALLBACK_FRACTION * len(t))))
    return np.arange(len(t) - n, len(t)), True


def _settling_time(t: np.ndarray, inside: np.ndarray, t_switch: float) -> float | None:
    """Time from ``t_switch`` to the first sample after which ``inside`` holds to the end."""
    if len(inside) == 0 or not inside[-1]:
        return None
    outside = np.nonzero(~inside)[0]
    first = 0 if len(outside) == 0 else outside[-1] + 1
    return float(t[first] - t_switch)


def flight_metrics(record: FlightRecord, settle_time_s: float = 10.0,
                   band_m: float = 0.05) -> dict:
    """Tracking, attitude and actuator metrics of one flight (see module docstring).

    Keys (units in the name; ``*_axis_*`` are [x, y, z] lists):

    * ``final_error_m``, ``final_error_axis_m`` -- |e| and |e_i| at the last finite sample.
    * ``max_deviation_m``, ``max_deviation_axis_m`` -- max |e|, max |e_i| over the settle window.
    * ``rms_error_m``, ``rms_error_axis_m`` -- sqrt(mean |e|^2), sqrt(mean e_i^2), same window.
    * ``settle_window_s`` [start, end], ``settle_window_fallback`` (last 20 % used).
    * ``settling_time_s``, ``settling_time_axis_s`` -- time from the last reference switch
      to the first sample after which |e| (|e_i|) <= ``band_m`` until the end (sample
      resolution); None if the last sample is outside the band.
    * ``reference_switch_time_s``, ``band_m``.
    * ``overshoot_axis_m``, ``overshoot_m`` -- on the current leg, per axis
      max(0, max_k d_i (p_i - r_i)) with d_i = sign(r_i - p_i at leg start) (0 when the
      axis does not travel); ``overshoot_m`` is the max over axes.
    * ``max_tilt_deg`` -- max of acos(cos(phi) cos(theta)) over the run [deg].
    * ``control_effort_N2s`` -- trapezoid integral of sum_i F_i^2 dt [N^2 s].
    * ``chattering_n_per_s`` (settle window), ``chattering_total_n_per_s`` (whole run) --
      see :func:`chattering_window` [N/s].
    * ``min_motor_force_N``, ``max_motor_force_N``, ``negative_force_fraction`` (fraction
      of samples with any F_i < 0).
    * ``duration_s`` (last - first finite time), ``samples`` (all rows),
      ``finite_samples`` (rows with finite t, position and reference).
    """
    t_all = np.asarray(record.t_s, dtype=float)
    pos = np.asarray(record.position_m, dtype=float)
    ref = np.asarray(record.reference_position_m, dtype=float)
    F_all = np.asarray(record.motor_forces_N, dtype=float)
    eul = np.asarray(record.euler_rad, dtype=float)

    out: dict = {"samples": int(len(t_all)), "band_m": float(band_m)}
    tf = t_all[np.isfinite(t_all)]
    out["duration_s"] = float(tf[-1] - tf[0]) if len(tf) else 0.0

    # --- tracking error -------------------------------------------------------------
    ok = _rows_finite(t_all, pos, ref)
    t, p, r = t_all[ok], pos[ok], ref[ok]
    e = p - r
    en = np.linalg.norm(e, axis=1)
    ea = np.abs(e)
    out["finite_samples"] = int(len(t))
    nan3 = [None, None, None]
    if len(t):
        out["final_error_m"] = _f(en[-1])
        out["final_error_axis_m"] = _fl(ea[-1])
    else:
        out["final_error_m"], out["final_error_axis_m"] = None, nan3

    w, fallback = _settle_window(t, settle_time_s)
    out["settle_window_fallback"] = bool(fallback)
    if len(w):
        out["settle_window_s"] = [float(t[w[0]]), float(t[w[-1]])]
        out["max_deviation_m"] = _f(en[w].max())
        out["max_deviation_axis_m"] = _fl(ea[w].max(axis=0))
        out["rms_error_m"] = _f(np.sqrt(np.mean(en[w] ** 2)))
        out["rms_error_axis_m"] = _fl(np.sqrt(np.mean(e[w] ** 2, axis=0)))
    else:
        out["settle_window_s"] = [None, None]
        out["max_deviation_m"], out["max_deviation_axis_m"] = None, nan3
        out["rms_error_m"], out["rms_error_axis_m"] = None, nan3

    # --- current leg: settling time and overshoot ------------------------------------
    if len(t):
        changes = np.nonzero(np.abs(np.diff(r, axis=0)).max(axis=1) > _REF_CHANGE_TOL_M)[0] \
            if len(t) > 1 else np.array([], dtype=int)
        k0 = int(changes[-1] + 1) if len(changes) else 0
        t_switch = float(t[k0])
        tl, el, eal, pl, rl = t[k0:], en[k0:], ea[k0:], p[k0:], r[k0:]
        out["reference_switch_time_s"] = t_switch
        out["settling_time_s"] = _f(_settling_time(tl, el <= band_m, t_switch))
        out["settling_time_axis_s"] = [_f(_settling_time(tl, eal[:, i] <= band_m, t_switch))
                                       for i in range(3)]
        # direction of travel: from the position at the start of the leg to the reference
        travel = rl[0] - pl[0]
        d = np.where(np.abs(travel) > _REF_CHANGE_TOL_M, np.sign(travel), 0.0)
        past = (d * (pl - rl)).max(axis=0)
        ov = np.where(d != 0.0, np.maximum(past, 0.0), 0.0)
        out["overshoot_axis_m"] = _fl(ov)
        out["overshoot_m"] = _f(ov.max())
    else:
        out["reference_switch_time_s"] = None
        out["settling_time_s"], out["settling_time_axis_s"] = None, nan3
        out["overshoot_m"], out["overshoot_axis_m"] = None, nan3

    # --- attitude ---------------------------------------------------------------------
    ok_e = _rows_finite(eul[:, :2])
    if ok_e.any():
        c = np.clip(np.cos(eul[ok_e, 0]) * np.cos(eul[ok_e, 1]), -1.0, 1.0)
        out["max_tilt_deg"] = _f(np.degrees(np.arccos(c)).max())
    else:
        out["max_tilt_deg"] = None

    # --- actuators --------------------------------------------------------------------
    ok_f = _rows_finite(t_all, F_all)
    tF, F = t_all[ok_f], F_all[ok_f]
    if len(tF):
        out["control_effort_N2s"] = _f(_trapz((F ** 2).sum(axis=1), tF))
        out["min_motor_force_N"] = _f(F.min())
        out["max_motor_force_N"] = _f(F.max())
        out["negative_force_fraction"] = _f(np.mean((F < 0).any(axis=1)))
    else:
        out["control_effort_N2s"] = None
        out["min_motor_force_N"] = out["max_motor_force_N"] = None
        out["negative_force_fraction"] = None
    t0w, t1w = out["settle_window_s"]
    if t0w is None and len(tF):  # no tracking data: window on the force samples' times
        wf, _ = _settle_window(tF, settle_time_s)
        t0w, t1w = float(tF[wf[0]]), float(tF[wf[-1]])
    out["chattering_n_per_s"] = chattering_window(record, t0w, t1w) if t0w is not None else None
    out["chattering_total_n_per_s"] = chattering_window(record)
    return out


#: Time shifts the lag search tries: from -0.5 s (the vehicle ahead) to +2 s (behind), in steps of
#: LAG_STEP_S, refined by a parabola through the best three.
LAG_RANGE_S = (-0.5, 2.0)
LAG_STEP_S = 0.005
LAG_MAX_SAMPLES = 20_000


def trajectory_metrics(record: FlightRecord, t0_s: float, t1_s: float,
                       lag_range_s: tuple = LAG_RANGE_S) -> dict:
    """Tracking of a moving reference over the trajectory window ``t0_s <= t <= t1_s``.

    * ``rms_error_m`` -- sqrt(mean |p(t) - r(t)|^2), ``max_error_m`` -- max |p - r|, and
      ``rms_error_axis_m`` over the window's finite samples.
    * ``lag_s`` -- the time shift tau that best aligns the flown path with the reference:
      argmin over tau of mean_t |p(t) - r(t - tau)|^2 (least squares; r linearly interpolated
      in the record's own reference samples, only the t with t - tau inside the window), on a
      grid of ``LAG_STEP_S`` over ``lag_range_s`` refined by the parabola through the minimum
      and its neighbours; positive: the vehicle follows the reference late.
    * ``rms_error_after_lag_m`` -- the RMS error at that shift: what is left once the delay is
      taken out (the path's shape error).
    * ``window_s`` [first, last] sample time, ``samples``.
    None where the window holds fewer than two finite samples.
    """
    t_all = np.asarray(record.t_s, dtype=float)
    ok = _rows_finite(t_all, record.position_m, record.reference_position_m) & (t_all >= t0_s) & (t_all <= t1_s)
    t = t_all[ok]
    p = np.asarray(record.position_m, dtype=float)[ok]
    r = np.asarray(record.reference_position_m, dtype=float)[ok]
    out: dict = {"window_s": [_f(t[0]) if len(t) else None, _f(t[-1]) if len(t) else None],
                 "samples": int(len(t))}
    if len(t) < 2:
        out.update(rms_error_m=None, max_error_m=None, rms_error_axis_m=[None] * 3, lag_s=None,
                   rms_error_after_lag_m=None)
        return out
    e = p - r
    en = np.linalg.norm(e, axis=1)
    out["rms_error_m"] = _f(np.sqrt(np.mean(en ** 2)))
    out["max_error_m"] = _f(en.max())
    out["rms_error_axis_m"] = _fl(np.sqrt(np.mean(e ** 2, axis=0)))

    # the lag search on at most LAG_MAX_SAMPLES evenly strided samples (an hour at 250 Hz would
    # otherwise cost 500 interpolations of 900,000 points); the reference interpolated in all of them
    stride = max(1, len(t) // LAG_MAX_SAMPLES)
    tq, pq = t[::stride], p[::stride]

    def cost(tau: float) -> float:
        ts = tq - tau
        use = (ts >= t[0]) & (ts <= t[-1])
        if use.sum() < 2:
            return math.inf
        rs = np.column_stack([np.interp(ts[use], t, r[:, i]) for i in range(3)])
        return float(np.mean(np.sum((pq[use] - rs) ** 2, axis=1)))

    taus = np.arange(lag_range_s[0], lag_range_s[1] + LAG_STEP_S / 2, LAG_STEP_S)
    costs = np.array([cost(float(x)) for x in taus])
    k = int(np.argmin(costs))
    lag = float(taus[k])
    if 0 < k < len(taus) - 1 and all(math.isfinite(c) for c in costs[k - 1:k + 2]):
        c0, c1, c2 = costs[k - 1:k + 2]
        den = c0 - 2 * c1 + c2
        if den > 0:
            lag += 0.5 * LAG_STEP_S * (c0 - c2) / den
    out["lag_s"] = _f(lag)
    out["rms_error_after_lag_m"] = _f(math.sqrt(cost(lag)))
    return out


def estimate_error_metrics(estimate: FlightRecord, truth: FlightRecord, settle_time_s: float = 10.0) -> dict:
    """How far the autopilot's estimate was from the simulator's truth over the settle window.

    Both records are relative to where offboard control began (the estimate to the estimated
    position then, the truth to the true position then), so the difference
    ``estimate(t) - truth(t)`` (the estimate interpolated at each truth sample's time) is the
    estimator's drift since offboard control began: what separates the error a controller is
    flown on from the true error (``e_estimate - e_truth``). Window as ``flight_metrics``'s
    settle window, on the truth's samples.

    Keys: ``rms_m`` (sqrt(mean |d|^2)), ``rms_axis_m``, ``p2p_m`` ([x, y, z] max - min),
    ``max_m`` (max |d|), ``max_axis_m``, ``samples``, ``window_s``; None values where the records
    do not overlap.
    """
    te = np.asarray(estimate.t_s, dtype=float)
    pe = np.asarray(estimate.position_m, dtype=float)
    tt = np.asarray(truth.t_s, dtype=float)
    pt = np.asarray(truth.position_m, dtype=float)
    ok_e = _rows_finite(te, pe)
    te, pe = te[ok_e], pe[ok_e]
    ok_t = _rows_finite(tt, pt)
    tt, pt = tt[ok_t], pt[ok_t]
    empty = {"rms_m": None, "rms_axis_m": [None] * 3, "p2p_m": [None] * 3, "max_m": None,
             "max_axis_m": [None] * 3, "samples": 0, "window_s": [None, None]}
    if len(te) < 2 or len(tt) == 0:
        return empty
    inside = (tt >= te[0]) & (tt <= te[-1])  # no extrapolation of the estimate
    tt, pt = tt[inside], pt[inside]
    w, _ = _settle_window(tt, settle_time_s)
    if len(w) == 0:
        return empty
    tt, pt = tt[w], pt[w]
    d = np.column_stack([np.interp(tt, te, pe[:, i]) for i in range(3)]) - pt
    dn = np.linalg.norm(d, axis=1)
    return {"rms_m": _f(np.sqrt(np.mean(dn ** 2))), "rms_axis_m": _fl(np.sqrt(np.mean(d ** 2, axis=0))),
            "p2p_m": _fl(d.max(axis=0) - d.min(axis=0)), "max_m": _f(dn.max()), "max_axis_m": _fl(np.abs(d).max(axis=0)),
            "samples": int(len(tt)), "window_s": [float(tt[0]), float(tt[-1])]}


#: The keys of ``flight_metrics`` that summary.json's ``truth`` repeats against the true position.
TRUTH_KEYS = ("final_error_m", "final_error_axis_m", "max_deviation_m", "max_deviation_axis_m", "rms_error_m",
              "rms_error_axis_m", "settle_window_s", "settling_time_s", "overshoot_m", "max_tilt_deg", "samples")


def truth_metrics(truth: FlightRecord, settle_time_s: float = 10.0) -> dict:
    """``flight_metrics``'s tracking keys (``TRUTH_KEYS``) of a truth record (see flightlog)."""
    m = flight_metrics(truth, settle_time_s=settle_time_s)
    return {k: m[k] for k in TRUTH_KEYS}
