"""Thesis-style PNG figures of a :class:`~mavquad.record.FlightRecord`.

Headless and side-effect free: figures are built with :class:`matplotlib.figure.Figure`
and rendered by :class:`~matplotlib.backends.backend_agg.FigureCanvasAgg` directly, so
pyplot's global state and the process-wide backend are never touched and no figure is
kept alive after a call returns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mavquad.record import FlightRecord

DPI = 110
FIGSIZE_STACK = (8.0, 7.0)  # one subplot per channel
FIGSIZE_SINGLE = (8.0, 4.5)  # all channels on one axes

FIGURE_NAMES = ("position.png", "orientation.png", "motor_forces.png", "motor_speeds.png",
                "wind.png")


def _title(record: FlightRecord, what: str) -> str:
    bits = [what]
    meta = record.meta or {}
    if meta.get("controller"):
        bits.append(f"controller: {meta['controller']}")
    if meta.get("wind"):
        bits.append(f"wind: {meta['wind']}")
    return " | ".join(bits)


def _save(fig: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI, format="png")
    return path


def _stacked(record: FlightRecord, path, series: np.ndarray, labels, unit: str, what: str,
             reference: np.ndarray | None = None, second: tuple | None = None) -> Path:
    """One subplot per column of ``series``, shared time axis; optional dashed reference, and an
    optional ``second`` series ``(t, values, label)`` on its own times (the truth beside the estimate)."""
    t = np.asarray(record.t_s, dtype=float)
    n = series.shape[1]
    fig = Figure(figsize=FIGSIZE_STACK, layout="constrained")
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for i, ax in enumerate(axes):
        ax.plot(t, series[:, i], lw=1.3, label=labels[i] if second is None else f"{labels[i]} (estimate)")
        if second is not None:
            ax.plot(second[0], second[1][:, i], lw=1.0, color="tab:green", label=f"{labels[i]} ({second[2]})")
        if reference is not None:
            ax.plot(t, reference[:, i], "--", lw=1.1, color="tab:red", label=f"{labels[i]} ref")
            ax.legend(loc="best", fontsize=8)
        ax.set_ylabel(f"{labels[i]} [{unit}]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(_title(record, what))
    return _save(fig, path)


def _overlay(record: FlightRecord, path, series: np.ndarray, labels, ylabel: str,
             what: str) -> Path:
    """All columns of ``series`` on one axes."""
    t = np.asarray(record.t_s, dtype=float)
    fig = Figure(figsize=FIGSIZE_SINGLE, layout="constrained")
    ax = fig.add_subplot()
    for i, lab in enumerate(labels):
        ax.plot(t, series[:, i], lw=1.1, label=lab)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, ncol=len(labels))
    ax.set_title(_title(record, what))
    return _save(fig, path)


def plot_position(record: FlightRecord, path, truth: FlightRecord | None = None) -> Path:
    """x, y, z [m] vs time, one subplot each, reference (waypoint) dashed; with ``truth`` (a
    simulator's ground truth, relative to where it was when offboard control began) beside the
    estimate the controller flew on."""
    second = None
    what = "Position (ENU)"
    if truth is not None:
        second = (np.asarray(truth.t_s, dtype=float), np.asarray(truth.position_m, dtype=float), "truth")
        what = "Position (ENU): the autopilot's estimate and the simulator's truth"
    return _stacked(record, path, np.asarray(record.position_m, dtype=float), ("x", "y", "z"),
                    "m", what, reference=np.asarray(record.reference_position_m, dtype=float), second=second)


def plot_orientation(record: FlightRecord, path) -> Path:
    """Roll phi, pitch theta, yaw psi [deg] vs time, one subplot each."""
    return _stacked(record, path, np.degrees(np.asarray(record.euler_rad, dtype=float)),
                    ("phi", "theta", "psi"), "deg", "Orientation (ZYX Euler)")


def plot_motor_forces(record: FlightRecord, path) -> Path:
    """Motor forces F1..F4 [N] vs time."""
    return _overlay(record, path, np.asarray(record.motor_forces_N, dtype=float),
                    ("F1", "F2", "F3", "F4"), "force [N]", "Motor forces")


def plot_motor_speeds(record: FlightRecord, path) -> Path:
    """Motor speeds w1..w4 [rad/s] vs time."""
    return _overlay(record, path, np.asarray(record.motor_speeds_rad_s, dtype=float),
                    ("w1", "w2", "w3", "w4"), "speed [rad/s]", "Motor speeds")


def plot_wind(record: FlightRecord, path) -> Path:
    """World-frame wind force Wx, Wy, Wz [N] vs time (plotted even when all zero)."""
    W = np.asarray(record.wind_force_N, dtype=float)
    finite = W[np.isfinite(W)]
    what = "Wind force" if finite.size and np.any(finite != 0.0) else "Wind force (none)"
    return _overlay(record, path, W, ("Wx", "Wy", "Wz"), "force [N]", what)


#: Written beside FIGURE_NAMES when the reference moves (a trajectory): the path seen from above.
PATH_FIGURE_NAME = "path_xy.png"
#: A reference with more distinct samples than this is a trajectory, not a few waypoint steps.
MOVING_REFERENCE_SAMPLES = 50


def moving_reference(record: FlightRecord) -> bool:
    """Whether the record's reference moves (a trajectory) rather than steps between waypoints."""
    r = np.asarray(record.reference_position_m, dtype=float)
    r = r[np.isfinite(r).all(axis=1)]
    return len(r) > 1 and int(np.count_nonzero(np.abs(np.diff(r, axis=0)).max(axis=1) > 0)) > MOVING_REFERENCE_SAMPLES


def plot_path_xy(record: FlightRecord, path, truth: FlightRecord | None = None) -> Path:
    """The flown path y against x [m] (seen from above, equal scales), the reference dashed, and
    ``truth`` beside the estimate where given."""
    p = np.asarray(record.position_m, dtype=float)
    r = np.asarray(record.reference_position_m, dtype=float)
    fig = Figure(figsize=(6.5, 6.0), layout="constrained")
    ax = fig.add_subplot()
    ax.plot(r[:, 0], r[:, 1], "--", lw=1.1, color="tab:red", label="reference")
    ax.plot(p[:, 0], p[:, 1], lw=1.3, label="flown" if truth is None else "flown (estimate)")
    if truth is not None:
        q = np.asarray(truth.position_m, dtype=float)
        ax.plot(q[:, 0], q[:, 1], lw=1.0, color="tab:green", label="flown (truth)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(_title(record, "Path (from above)"))
    return _save(fig, path)


def write_figures(record: FlightRecord, out_dir, prefix: str = "", truth: FlightRecord | None = None) -> list[Path]:
    """Write the five figures into ``out_dir`` (created) as ``{prefix}{name}.png``; the position
    figure draws ``truth`` beside the estimate where given. A record whose reference moves (a
    trajectory) also gets ``{prefix}path_xy.png`` (:func:`plot_path_xy`), last.

    Names: position.png, orientation.png, motor_forces.png, motor_speeds.png, wind.png.
    Returns the paths in that order.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [plot_position(record, out_dir / f"{prefix}{FIGURE_NAMES[0]}", truth=truth)]
    funcs = (plot_orientation, plot_motor_forces, plot_motor_speeds, plot_wind)
    paths += [f(record, out_dir / f"{prefix}{name}") for f, name in zip(funcs, FIGURE_NAMES[1:])]
    if moving_reference(record):
        paths.append(plot_path_xy(record, out_dir / f"{prefix}{PATH_FIGURE_NAME}", truth=truth))
    return paths


def plot_attitude_overlay(overlay, path) -> Path:
    """Roll, pitch, yaw [deg] and thrust vs time since the segment's start (PX4's clock): what the
    bridge sent (SET_ATTITUDE_TARGET, from the tlog; when given), PX4's attitude setpoint and its
    attitude (from the ULog). ``overlay``: a :class:`mavquad.overlay.Overlay`, or the ULog's own
    ``{"px4": setpoint_series, "t0_boot_s": t0}`` for a ULog alone (no bridge trace)."""
    from mavquad.ulog import euler_thesis

    px4 = overlay.px4 if hasattr(overlay, "px4") else overlay["px4"]
    t0 = overlay.t0_boot_s if hasattr(overlay, "t0_boot_s") else overlay["t0_boot_s"]
    sent = getattr(overlay, "sent", None)
    fig = Figure(figsize=(8.0, 8.0), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    t1 = max((px4[k][0][-1] for k in px4 if len(px4[k][0])), default=t0)
    if sent is not None and overlay.interface == "attitude":
        sel = (sent.t_px4_s >= t0) & (sent.t_px4_s <= t1)
        ts, es = sent.t_px4_s[sel] - t0, np.degrees(euler_thesis(sent.q[sel]))
        for i in range(3):
            axes[i].plot(ts, es[:, i], lw=1.0, color="tab:gray", label="sent by the bridge")
        axes[3].plot(ts, sent.thrust[sel], lw=1.0, color="tab:gray", label="sent by the bridge")
    if "setpoint" in px4:
        t, e, thrust, _ = px4["setpoint"]
        for i in range(3):
            axes[i].plot(t - t0, np.degrees(e[:, i]), "--", lw=1.2, color="tab:red", label="PX4 setpoint")
        axes[3].plot(t - t0, thrust, "--", lw=1.2, color="tab:red", label="PX4 setpoint")
    if "attitude" in px4:
        t, e, _ = px4["attitude"]
        for i in range(3):
            axes[i].plot(t - t0, np.degrees(e[:, i]), lw=1.2, color="tab:blue", label="PX4 attitude")
    for ax, lab in zip(axes, ("phi [deg]", "theta [deg]", "psi [deg]", "thrust [0..1]")):
        ax.set_ylabel(lab)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time since the segment's start, PX4's clock [s]")
    title = "Attitude: setpoint and response (thesis Euler angles)"
    summary = getattr(overlay, "summary", None)
    if summary:
        lat = summary.get("latency", {})
        if lat.get("matched"):
            title += f"\nbridge -> PX4 latency at most: median {lat['median_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms"
        if summary.get("attitude_response_lag_ms") is not None:
            title += f"; attitude lags its setpoint by {summary['attitude_response_lag_ms']:.0f} ms"
    fig.suptitle(title)
    return _save(fig, path)
