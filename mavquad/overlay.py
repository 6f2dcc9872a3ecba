"""What the bridge sent (its tlog) beside what PX4 did (its ULog), on one clock, with the latency.

**The shared clock.** Every ULog timestamp, and the ``time_boot_ms`` of PX4's MAVLink messages,
is PX4's boot clock (hrt_absolute_time). The tlog stamps each record with the bridge's wall
clock when it is written (sent or received). So a vehicle message in the tlog gives one pair
(wall time of receipt, PX4 time of the sample) with ``wall - px4 = offset + delay``, delay >= 0.
``ClockMap`` takes the smallest ``wall - px4`` of each 0.5 s window of ATTITUDE /
ATTITUDE_QUATERNION / LOCAL_POSITION_NED (the window's fastest delivery) and interpolates
between windows: an upper bound of the offset, equal to it within the fastest delivery's delay,
well under a millisecond on a loopback whenever the link back has a quiet moment in the window.
One constant offset is not enough: PX4 SITL's clock runs slower than the wall clock on a loaded
machine (1.1 % measured with SIH, 0.46 s over a 40 s log) and now and then pauses, so the
envelope follows it window by window. A bridge message written at wall time ``w`` was sent at
PX4 time ``w - envelope(w)``.

**The latency.** PX4 copies a SET_ATTITUDE_TARGET's quaternion into ``vehicle_attitude_setpoint``
(``q_d``) when it receives it (body rates into ``vehicle_rates_setpoint`` for the rates
interface), stamped with its receipt time. Each logged setpoint is matched to the sent message
with the same quaternion (float32: equal within ``tol``) and the latency is the difference of the
two times on PX4's clock, sent by the bridge -> taken by PX4. Since the envelope is an upper bound
of the offset, so is this of the latency: it is the setpoint's way there plus the fastest
telemetry's way back in the same half second. On a quiet link that second term is nil and the
figure is the one-way latency; where every telemetry message of a window was queued (a backlog
at PX4's sender or the bridge's receiver), it includes the backlog, and the round trip is what was
measured. ``response_lag_s`` is a second figure, what PX4 *did* with it: the delay that best lines
up PX4's attitude with its attitude setpoint (cross-correlation of roll and pitch).

**Resolution.** In SITL PX4's clock advances in the simulator's steps (SIH: 4 ms; every ULog
timestamp is then a multiple of it, reported as ``px4_clock_step_ms``): a setpoint is stamped
with the step it arrived in, up to one step early against the continuous wall clock, so the
latency is measured to within one step and sits at -step..0 when the link is faster than that
(as on a loopback). On hardware the clock runs in microseconds and this term vanishes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mavquad.tlog import read_tlog

#: vehicle messages whose ``time_boot_ms`` is PX4's sample time (the clock pairs)
CLOCK_MESSAGES = ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")
VEHICLE_COMPONENT = 1


@dataclass
class ClockMap:
    """The tlog's wall clock -> PX4's boot clock (module docstring)."""

    wall_s: np.ndarray  # envelope points: wall time of the fastest delivery in each window
    offset_s: np.ndarray  # wall - px4 at those points
    pairs: int = 0  # how many (wall, px4) pairs the envelope was taken from
    spread_ms: float = 0.0  # median delay above the envelope: how noisy the link was

    @classmethod
    def from_pairs(cls, wall_s, px4_s, window_s: float = 0.5) -> "ClockMap":
        wall_s, px4_s = np.asarray(wall_s, dtype=float), np.asarray(px4_s, dtype=float)
        if len(wall_s) < 2:
            raise ValueError("fewer than two vehicle messages with PX4's time: no clock alignment")
        order = np.argsort(wall_s)
        wall_s, off = wall_s[order], (wall_s - px4_s)[order]
        bins = np.floor((wall_s - wall_s[0]) / window_s).astype(np.int64)
        edges = np.flatnonzero(np.diff(bins)) + 1
        pts_w, pts_o = [], []
        for seg in np.split(np.arange(len(wall_s)), edges):
            j = seg[np.argmin(off[seg])]
            pts_w.append(wall_s[j])
            pts_o.append(off[j])
        m = cls(np.asarray(pts_w), np.asarray(pts_o), pairs=len(wall_s))
        m.spread_ms = float(np.median(off - m.offset_at(wall_s)) * 1e3)
        return m

    @classmethod
    def from_tlog(cls, path, vehicle_system: int | None = None, window_s: float = 0.5) -> "ClockMap":
        wall, px4 = [], []
        for t, msg in read_tlog(Path(path), types=set(CLOCK_MESSAGES)):
            if msg.get_srcComponent() != VEHICLE_COMPONENT:
                continue
            if vehicle_system is None:
                vehicle_system = msg.get_srcSystem()
            if msg.get_srcSystem() == vehicle_system:
                wall.append(t)
                px4.append(msg.time_boot_ms * 1e-3)
        return cls.from_pairs(wall, px4, window_s)

    def offset_at(self, wall_s) -> np.ndarray:
        return np.interp(wall_s, self.wall_s, self.offset_s)

    def px4_time_s(self, wall_s):
        """PX4 boot time [s] of the tlog's wall times ``wall_s`` (scalar or array)."""
        return np.asarray(wall_s, dtype=float) - self.offset_at(wall_s)

    def drift(self) -> float:
        """How much slower PX4's clock runs than the wall clock (d offset / d wall; 0: same rate):
        the median of the envelope's pairwise slopes (Theil-Sen), which one bad window cannot move."""
        w, o = self.wall_s, self.offset_s
        if len(w) < 2:
            return 0.0
        i, j = np.triu_indices(len(w), 1)
        dw = w[j] - w[i]
        ok = dw > 0
        return float(np.median((o[j] - o[i])[ok] / dw[ok])) if ok.any() else 0.0


@dataclass
class SentSetpoints:
    """The bridge's SET_ATTITUDE_TARGET records of a tlog, on PX4's clock."""

    t_px4_s: np.ndarray  # (N,)
    q: np.ndarray  # (N, 4) w x y z, body FRD -> NED
    rates_frd: np.ndarray  # (N, 3)
    thrust: np.ndarray  # (N,) normalized
    type_mask: np.ndarray  # (N,)

    @classmethod
    def from_tlog(cls, path, clock: ClockMap, vehicle_system: int = 1) -> "SentSetpoints":
        rows = [(t, tuple(m.q), (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate), m.thrust, m.type_mask)
                for t, m in read_tlog(Path(path), types="SET_ATTITUDE_TARGET")
                if m.target_system == vehicle_system]
        if not rows:
            raise ValueError(f"{path}: no SET_ATTITUDE_TARGET in this tlog")
        t, q, r, th, mask = (np.asarray(c) for c in zip(*rows))
        return cls(clock.px4_time_s(t.astype(float)), q.astype(float), r.astype(float), th.astype(float),
                   mask.astype(int))


def match_latency(sent_t: np.ndarray, sent_v: np.ndarray, px4_t: np.ndarray, px4_v: np.ndarray,
                  tol: float = 1e-6, window_s: float = 1.0) -> np.ndarray:
    """Per PX4 sample ``px4_v[j]`` (at ``px4_t[j]``): ``px4_t[j] - sent_t[i]`` for the sent vector
    ``sent_v[i]`` equal to it (max abs difference <= ``tol``) within ``window_s`` before it; the
    latest such i when several are equal (a repeated setpoint). NaN where none matches."""
    out = np.full(len(px4_t), np.nan)
    lo = np.searchsorted(sent_t, px4_t - window_s)
    hi = np.searchsorted(sent_t, px4_t + 0.05)  # slack: the alignment's own error
    for j in range(len(px4_t)):
        if hi[j] <= lo[j]:
            continue
        d = np.max(np.abs(sent_v[lo[j]:hi[j]] - px4_v[j]), axis=1)
        hits = np.flatnonzero(d <= tol)
        if hits.size:
            out[j] = px4_t[j] - sent_t[lo[j] + hits[-1]]
    return out


def response_lag_s(t_sp: np.ndarray, sp: np.ndarray, t_att: np.ndarray, att: np.ndarray,
                   max_lag_s: float = 0.5, dt_s: float = 0.005) -> float | None:
    """The delay [s] (0..max_lag_s) that best lines up ``att`` with ``sp`` (columns summed):
    argmax over lag of the correlation of the mean-removed signals, both resampled every ``dt_s``."""
    if len(t_sp) < 4 or len(t_att) < 4:
        return None
    t = np.arange(max(t_sp[0], t_att[0]), min(t_sp[-1], t_att[-1]), dt_s)
    if len(t) < 20:
        return None
    lags = np.arange(0, int(max_lag_s / dt_s) + 1)
    best, best_lag = -np.inf, None
    for L in lags:
        if len(t) - L < 10:
            break
        c = 0.0
        for i in range(sp.shape[1]):
            a = np.interp(t, t_sp, sp[:, i])
            b = np.interp(t, t_att, att[:, i])
            a, b = a[:len(t) - L] - a[:len(t) - L].mean(), b[L:] - b[L:].mean()
            den = np.sqrt((a * a).sum() * (b * b).sum())
            c += (a * b).sum() / den if den > 0 else 0.0
        if c > best:
            best, best_lag = c, L
    return None if best_lag is None else float(best_lag * dt_s)


def _stats_ms(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)] * 1e3
    if not x.size:
        return {"matched": 0}
    return {"matched": int(x.size), "median_ms": float(np.median(x)), "p95_ms": float(np.percentile(x, 95)),
            "min_ms": float(x.min()), "max_ms": float(x.max())}


@dataclass
class Overlay:
    """The bridge's setpoints and PX4's setpoint and attitude, on PX4's clock; the latency."""

    clock: ClockMap
    sent: SentSetpoints
    px4: dict  # ulog.setpoint_series(...)
    t0_boot_s: float  # the ULog's segment start: the figures' time zero
    latency_s: np.ndarray  # per matched PX4 setpoint sample (NaN: unmatched)
    latency_t_s: np.ndarray
    interface: str  # "attitude" or "rates"
    response_lag_s: float | None
    summary: dict = field(default_factory=dict)


def build_overlay(tlog_path, ulog_path, topics: dict | None = None) -> Overlay:
    """Align the tlog at ``tlog_path`` with the ULog at ``ulog_path`` and measure the latency."""
    from mavquad import ulog

    topics = ulog.read_topics(ulog_path) if topics is None else topics
    if "vehicle_status" not in topics:
        raise ValueError(f"{ulog_path}: no vehicle_status in this ULog")
    t0_us, t1_us, what = ulog.segment_us(topics["vehicle_status"])
    t0, t1 = t0_us * 1e-6, min(t1_us * 1e-6, 1e12)
    clock = ClockMap.from_tlog(tlog_path)
    sent = SentSetpoints.from_tlog(tlog_path, clock)
    in_seg = (sent.t_px4_s >= t0 - 1.0) & (sent.t_px4_s <= t1 + 1.0)
    if not in_seg.any():
        raise ValueError(f"{tlog_path} and {ulog_path} do not overlap: the tlog's setpoints span PX4 times "
                         f"{sent.t_px4_s[0]:.1f}..{sent.t_px4_s[-1]:.1f} s, the ULog's {what} segment "
                         f"{t0:.1f}..{t1:.1f} s (not the same flight, or not the same boot)")
    rates_if = np.count_nonzero(sent.type_mask[in_seg] & 128) > in_seg.sum() / 2
    series = ulog.setpoint_series(topics, t0, t1)
    if rates_if:
        rs = topics.get("vehicle_rates_setpoint")
        if rs is None:
            raise ValueError(f"{ulog_path}: no vehicle_rates_setpoint to match the bridge's rate setpoints")
        pt = rs["timestamp"] * 1e-6
        pv = np.column_stack([rs["roll"], rs["pitch"], rs["yaw"]]).astype(float)
        sv = sent.rates_frd
    else:
        if "setpoint" not in series:
            raise ValueError(f"{ulog_path}: no vehicle_attitude_setpoint to match the bridge's setpoints")
        pt, _, _, pv = series["setpoint"]
        sv = sent.q
    sel = (pt >= t0) & (pt <= t1)
    pt, pv = pt[sel], pv[sel]
    lat = match_latency(sent.t_px4_s, sv, pt, pv)
    lag = None
    if "setpoint" in series and "attitude" in series:
        (ts, es, _, _), (ta, ea, _) = series["setpoint"], series["attitude"]
        lag = response_lag_s(ts, es[:, :2], ta, ea[:, :2])
    att_ts = topics.get("vehicle_attitude", {}).get("timestamp")
    step_us = int(np.gcd.reduce(att_ts.astype(np.int64))) if att_ts is not None and len(att_ts) else 0
    summary = {
        "interface": "rates" if rates_if else "attitude", "segment": what,
        "segment_boot_s": [t0, t1 if t1 < 1e12 else None],
        "clock": {"method": "lower envelope of tlog receive time - PX4 time_boot_ms, 0.5 s windows (an upper "
                            "bound of the offset, so the latency is one too: mavquad/overlay.py)",
                  "pairs": clock.pairs, "envelope_points": len(clock.wall_s),
                  "median_delay_above_envelope_ms": clock.spread_ms,
                  "px4_clock_slower_than_wall_percent": 100.0 * clock.drift(),
                  # SITL: PX4's clock advances in simulator steps (SIH: 4 ms), every timestamp a
                  # multiple: a setpoint is stamped with the step it arrived in, so latencies
                  # down to minus one step mean "within one step"
                  "px4_clock_step_ms": step_us / 1e3 if step_us >= 100 else None},
        "setpoints_sent_in_segment": int(np.count_nonzero((sent.t_px4_s >= t0) & (sent.t_px4_s <= t1))),
        "px4_setpoint_samples": int(len(pt)),
        "latency": _stats_ms(lat),
        "attitude_response_lag_ms": None if lag is None else lag * 1e3,
    }
    return Overlay(clock, sent, series, t0, lat, pt, summary["interface"], lag, summary)


def reference_from_tlog(path):
    """The bridge's reference (NAMED_VALUE_FLOAT ``ref_x/ref_y/ref_z``, ENU, relative to where
    offboard control began) as a function of PX4's boot time: mavquad stamps those records with
    the vehicle's ``time_boot_ms``, so they need no alignment. ``f(t_boot_s) -> (K, 3)``, the
    reference in force at each time (NaN before the first); None when the tlog has none."""
    rows: dict = {"ref_x": [], "ref_y": [], "ref_z": []}
    for _, msg in read_tlog(Path(path), types="NAMED_VALUE_FLOAT"):
        if msg.name in rows:
            rows[msg.name].append((msg.time_boot_ms * 1e-3, msg.value))
    if not all(rows.values()):
        return None
    series = [np.asarray(sorted(rows[k]), dtype=float) for k in ("ref_x", "ref_y", "ref_z")]

    def reference(t_boot_s):
        t = np.asarray(t_boot_s, dtype=float)
        cols = []
        for s in series:
            i = np.searchsorted(s[:, 0], t, side="right") - 1
            col = s[np.clip(i, 0, None), 1].copy()
            col[i < 0] = np.nan
            cols.append(col)
        return np.column_stack(cols)

    return reference
