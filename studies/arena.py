"""The arena: every controller against the autopilot's own, on the same tasks, judged on the truth.

An arena file (TOML) names controllers — each a mission file that brings its vehicle, its
controller, its gains and its start (a thesis controller, or ``[controller] name =
"autopilot"``: the autopilot's own position controller) — and tasks — each the motion to fly
(waypoints, or a trajectory), its duration and, optionally, the simulator's wind. Every
(controller, task) cell is one ``mavquad fly`` of the controller's mission with the task's
motion (take-off, offboard control, Hold, land: each cell lands and takes off again), one after
the other, against the built-in SITL by default or one autopilot (``--connect``: the same boot
for every cell). A cell already flown (its ``summary.json`` in the output) is not flown again.

    [arena]
    name = "sitl"                       # required
    description = "..."
    settle_time_s = 10.0                # default window start of every task's metrics
    judge_on = "auto"                   # the ratios' frame: "truth", "estimate", or "auto" (the
                                        # truth where every cell's estimate stayed within 5 cm of it)
    fly_options = ["--allow-param-change"]   # added to every cell's mavquad fly

    [[controller]]
    name = "pid"                        # the row's label (unique)
    mission = "../thesis/pid_sitl_waypoint.toml"   # relative to the arena file

    [[task]]
    name = "hold"                       # the column's label (unique)
    duration_s = 20.0                   # the cell mission's [mission] duration_s
    settle_time_s = 10.0                # optional, else the arena's
    waypoints = [{ position_m = [0, 0, 0] }]   # or: trajectory = { ... }: replaces the mission's motion
    sitl = { wind = "case2" }           # optional: merged key by key into the mission's [sitl]

Any other key of a task is a top-level mission table, replacing the controller mission's own
(e.g. ``[task.wind]``, where the mission format has it). The cell mission is written as TOML
beside the cell's outputs and validated by ``mavquad.mission`` like any mission, so a bad task is
refused with the file, the key and the problem.

Outputs (``--out DIR``): ``arena.json`` (``{"cells": [{"controller", "task", "outcome", "truth":
{"rms_error_m", "max_error_m", "final_error_m"}, "estimate": {...}, "estimate_error_p2p_m",
"setpoint_rate_hz", ...}], "ratios": [...]}``), ``arena.md`` (a row per controller, a column per
task: true RMS / max error, setpoint rate, outcome; then the ratio of the best thesis controller
to the autopilot's own per task), ``cells/<controller>/<task>/`` (the flight's tlog, summary.json,
the cell's mission) and ``overlay_<task>.png`` (every controller's true path and the reference).

Pure of the command line: the flight itself is a callable the CLI injects (``fly(mission_path,
out_dir, extra_args) -> int``), so this module never imports ``mavquad.cli``.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from mavquad.mission import MissionError, load_mission

ARENA_KEYS = ("name", "description", "settle_time_s", "fly_options", "judge_on")
JUDGE_ON = ("auto", "truth", "estimate")
CONTROLLER_KEYS = ("name", "mission")
TASK_RESERVED = ("name", "duration_s", "settle_time_s", "description")
#: The mission tables a task may replace (its motion) or merge into (sitl).
MOTION_TABLES = ("waypoints", "trajectory")
AUTOPILOT = "autopilot"
#: estimate minus truth below this (peak to peak, every axis, every cell of the session): the
#: estimate is a fair yardstick and the truth decides; above it (PX4 SIH on GNSS) the truth is
#: the estimator's wander and the ratio is taken against the estimate the controllers flew on.
FAIR_ESTIMATE_P2P_M = 0.05


@dataclass(frozen=True)
class ArenaController:
    name: str
    mission: Path


@dataclass(frozen=True)
class ArenaTask:
    name: str
    duration_s: float
    settle_time_s: float
    tables: dict  # top-level mission tables of the task (waypoints / trajectory / sitl / ...)


@dataclass(frozen=True)
class Arena:
    name: str
    source: Path
    controllers: tuple
    tasks: tuple
    fly_options: tuple = ()
    description: str = ""
    judge_on: str = "auto"  # JUDGE_ON: the frame of the ratios (auto: truth where the estimate is fair)


class ArenaError(ValueError):
    """A malformed arena file: ``file: key: problem``."""

    def __init__(self, source, key: str, problem: str) -> None:
        super().__init__(f"{source}: {key}: {problem}")


def _unknown(source, where: str, data: dict, allowed) -> None:
    for k in data:
        if k not in allowed:
            raise ArenaError(source, f"{where}.{k}" if where else k,
                             f"unknown key (valid: {', '.join(allowed)})")


def _number(source, key: str, v, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo < v <= hi:
        raise ArenaError(source, key, f"must be a number in ({lo:g}, {hi:g}], got {v!r}")
    return float(v)


def _label(source, key: str, v, seen: set) -> str:
    if not isinstance(v, str) or not v or not all(c.isalnum() or c in "_-" for c in v):
        raise ArenaError(source, key, f"must be a non-empty name of letters, digits, '_' or '-', got {v!r}")
    if v in seen:
        raise ArenaError(source, key, f"{v!r} is used twice")
    seen.add(v)
    return v


def load_arena(path) -> Arena:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ArenaError(path, "file", e.strerror or str(e)) from None
    except tomllib.TOMLDecodeError as e:
        raise ArenaError(path, "TOML", str(e)) from None
    _unknown(path, "", data, ("arena", "controller", "task"))
    head = data.get("arena")
    if not isinstance(head, dict):
        raise ArenaError(path, "arena", "missing: an [arena] table with at least name")
    _unknown(path, "arena", head, ARENA_KEYS)
    name = _label(path, "arena.name", head.get("name"), set())
    settle = _number(path, "arena.settle_time_s", head.get("settle_time_s", 10.0), -1e-9, 3600.0)
    judge = head.get("judge_on", "auto")
    if judge not in JUDGE_ON:
        raise ArenaError(path, "arena.judge_on", f"must be one of {', '.join(JUDGE_ON)}, got {judge!r}")
    opts = head.get("fly_options", [])
    if not isinstance(opts, list) or not all(isinstance(o, str) for o in opts):
        raise ArenaError(path, "arena.fly_options", f"must be a list of strings, got {opts!r}")
    controllers, seen = [], set()
    raw_c = data.get("controller")
    if not isinstance(raw_c, list) or not raw_c:
        raise ArenaError(path, "controller", "missing: at least one [[controller]] with name and mission")
    for i, c in enumerate(raw_c):
        where = f"controller[{i}]"
        if not isinstance(c, dict):
            raise ArenaError(path, where, "must be a table")
        _unknown(path, where, c, CONTROLLER_KEYS)
        label = _label(path, f"{where}.name", c.get("name"), seen)
        m = c.get("mission")
        if not isinstance(m, str):
            raise ArenaError(path, f"{where}.mission", f"must be a mission file's path, got {m!r}")
        mpath = (path.parent / m).resolve()
        if not mpath.is_file():
            raise ArenaError(path, f"{where}.mission", f"no such file: {mpath}")
        controllers.append(ArenaController(label, mpath))
    tasks, seen = [], set()
    raw_t = data.get("task")
    if not isinstance(raw_t, list) or not raw_t:
        raise ArenaError(path, "task", "missing: at least one [[task]] with name, duration_s and its motion")
    for i, t in enumerate(raw_t):
        where = f"task[{i}]"
        if not isinstance(t, dict):
            raise ArenaError(path, where, "must be a table")
        label = _label(path, f"{where}.name", t.get("name"), seen)
        duration = _number(path, f"{where}.duration_s", t.get("duration_s"), 0.0, 3600.0)
        task_settle = _number(path, f"{where}.settle_time_s", t.get("settle_time_s", settle), -1e-9, 3600.0)
        tables = {k: v for k, v in t.items() if k not in TASK_RESERVED}
        if not any(k in tables for k in MOTION_TABLES):
            raise ArenaError(path, where, f"no motion: give waypoints or trajectory")
        for k in ("mission", "controller", "vehicle", "start"):
            if k in tables:
                raise ArenaError(path, f"{where}.{k}", "is the controller's mission's, not a task's")
        tasks.append(ArenaTask(label, duration, task_settle, tables))
    return Arena(name, path, tuple(controllers), tuple(tasks), tuple(opts), str(head.get("description", "")), judge)


# ------------------------------------------------------------------ cell missions

def cell_mission_data(base: dict, controller: ArenaController, task: ArenaTask) -> dict:
    """The controller's mission (parsed TOML) with the task's motion, duration and sitl settings."""
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items() if k not in MOTION_TABLES}
    data.setdefault("mission", {})
    data["mission"]["name"] = f"{controller.name}__{task.name}"
    data["mission"]["duration_s"] = task.duration_s
    for k, v in task.tables.items():
        if k == "sitl" and isinstance(v, dict):
            merged = dict(data.get("sitl", {}))
            merged.update(v)
            data["sitl"] = merged
        else:
            data[k] = v
    return data


def to_toml(data: dict) -> str:
    """A mission's data as TOML (the subset missions use: tables, arrays of tables, inline values)."""
    lines: list[str] = []
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict) and not _table_array(v)}
    for k, v in scalars.items():
        lines.append(f"{k} = {_value(v)}")
    for k, v in data.items():
        if isinstance(v, dict):
            _table(lines, [k], v)
        elif _table_array(v):
            for item in v:
                lines.append("")
                lines.append(f"[[{_key(k)}]]")
                for kk, vv in item.items():
                    if isinstance(vv, dict):
                        lines.append(f"{_key(kk)} = {_inline(vv)}")
                    else:
                        lines.append(f"{_key(kk)} = {_value(vv)}")
    return "\n".join(lines).lstrip("\n") + "\n"


def _table_array(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(lines: list, path: list, d: dict) -> None:
    lines.append("")
    lines.append("[" + ".".join(_key(p) for p in path) + "]")
    subs = []
    for k, v in d.items():
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in subs:
        _table(lines, path + [k], v)


def _key(k: str) -> str:
    return k if all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def _inline(d: dict) -> str:
    return "{ " + ", ".join(f"{_key(k)} = {_inline(v) if isinstance(v, dict) else _value(v)}"
                            for k, v in d.items()) + " }"


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_inline(x) if isinstance(x, dict) else _value(x) for x in v) + "]"
    if isinstance(v, dict):
        return _inline(v)
    raise TypeError(f"cannot write {v!r} as TOML")


def write_cell_mission(controller: ArenaController, task: ArenaTask, out_dir: Path) -> Path:
    base = tomllib.loads(controller.mission.read_text(encoding="utf-8"))
    data = cell_mission_data(base, controller, task)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "mission.toml"
    path.write_text(f"# arena cell: controller {controller.name} ({controller.mission.name}), task {task.name}\n"
                    + to_toml(data))
    try:
        load_mission(path)
    except MissionError as e:
        raise ArenaError(task.name, f"cell {controller.name} x {task.name}", f"the cell's mission is invalid: {e}") \
            from None
    return path


# ------------------------------------------------------------------ flying and judging

@dataclass
class ArenaResult:
    arena: Arena
    cells: list = field(default_factory=list)
    ratios: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"arena": self.arena.name, "source": str(self.arena.source), "cells": self.cells, "ratios": self.ratios}


def cell_dir(out: Path, controller: str, task: str) -> Path:
    return out / "cells" / controller / task


def run_arena(arena: Arena, out: Path, fly: Callable[[Path, Path, list], int], extra_args: tuple = (),
              controllers: Optional[list] = None, tasks: Optional[list] = None, progress=None) -> ArenaResult:
    """Fly every cell not flown yet (in ``out``), then judge them all. ``fly(mission, out_dir,
    args)`` flies one mission (``mavquad fly``) and returns its exit code; ``progress(i, n, label)``
    is told before each cell."""
    ctrl = [c for c in arena.controllers if controllers is None or c.name in controllers]
    tsks = [t for t in arena.tasks if tasks is None or t.name in tasks]
    for names, have, what in ((controllers, arena.controllers, "controller"), (tasks, arena.tasks, "task")):
        for n in names or ():
            if n not in {x.name for x in have}:
                raise ArenaError(arena.source, what, f"{n!r} is not in the arena (it has {', '.join(x.name for x in have)})")
    cells = [(c, t) for t in tsks for c in ctrl]
    result = ArenaResult(arena)
    for i, (c, t) in enumerate(cells):
        d = cell_dir(out, c.name, t.name)
        if progress is not None:
            progress(i, len(cells), f"{c.name} x {t.name}")
        if not _flown(d):
            mission = write_cell_mission(c, t, d)
            args = list(arena.fly_options) + list(extra_args) + ["--settle-time", repr(t.settle_time_s)]
            code = fly(mission, d, args)
            (d / "exit_code").write_text(f"{code}\n")
        result.cells.append(judge_cell(d, c, t))
    result.ratios = ratios(result.cells, [t.name for t in tsks], arena.judge_on)
    return result


def _flown(d: Path) -> bool:
    try:
        return "outcome" in json.loads((d / "summary.json").read_text()) and (d / "exit_code").is_file()
    except (OSError, ValueError):
        return False


def judge_cell(d: Path, c: ArenaController, t: ArenaTask) -> dict:
    s = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else {}
    truth = s.get("truth") or None
    err = s.get("estimate_error") or {}
    code = (d / "exit_code").read_text().strip() if (d / "exit_code").is_file() else None
    return {
        "controller": c.name, "task": t.name, "mission": str(c.mission), "outcome": s.get("outcome", "not flown"),
        "reason": s.get("reason"), "exit": int(code) if code not in (None, "") else None,
        "truth": None if truth is None else {"rms_error_m": truth.get("rms_error_m"),
                                             "max_error_m": truth.get("max_deviation_m"),
                                             "final_error_m": truth.get("final_error_m")},
        "truth_reason": s.get("truth_reason"),
        "estimate": {"rms_error_m": s.get("rms_error_m"), "max_error_m": s.get("max_deviation_m"),
                     "final_error_m": s.get("final_error_m")},
        "estimate_error_p2p_m": err.get("p2p_m"), "lag_s": (s.get("trajectory") or {}).get("lag_s"),
        "setpoint_rate_hz": (s.get("link") or {}).get("setpoint_rate_hz"),
        "settle_time_s": t.settle_time_s, "tlog": str(d / "flight.tlog"),
    }


def _fair_estimate(cells: list) -> bool:
    p2p = [v for c in cells if c["estimate_error_p2p_m"] for v in c["estimate_error_p2p_m"] if v is not None]
    return bool(p2p) and max(p2p) < FAIR_ESTIMATE_P2P_M


def ratios(cells: list, tasks: list, judge_on: str = "auto") -> list:
    """Per task: the best thesis controller's RMS error / the autopilot's own, on the truth and on
    the estimate (``ratio_truth``, ``ratio_estimate``); ``frame`` / ``ratio`` are the judged ones:
    ``judge_on`` "truth" or "estimate", or "auto": the truth where every cell has it and the
    estimate stayed within FAIR_ESTIMATE_P2P_M of it, else the estimate."""
    if judge_on == "auto":
        on_truth = all(c["truth"] is not None for c in cells) and _fair_estimate(cells)
        frame = "truth" if on_truth else "estimate"
    else:
        frame = judge_on
    out = []
    for task in tasks:
        row = {"task": task, "frame": frame}
        for f in ("truth", "estimate"):
            done = [c for c in cells if c["task"] == task and c["outcome"] == "completed" and c[f]]
            own = next((c for c in done if c["controller"] == AUTOPILOT), None)
            thesis = [c for c in done if c["controller"] != AUTOPILOT and c[f]["rms_error_m"] is not None]
            own_rms = own[f]["rms_error_m"] if own is not None else None
            best = min(thesis, key=lambda c: c[f]["rms_error_m"]) if thesis else None
            row[f"autopilot_rms_error_m_{f}"] = own_rms
            row[f"best_{f}"] = best["controller"] if best else None
            row[f"best_rms_error_m_{f}"] = best[f]["rms_error_m"] if best else None
            row[f"ratio_{f}"] = best[f]["rms_error_m"] / own_rms if best and own_rms else None
        row.update(autopilot_rms_error_m=row[f"autopilot_rms_error_m_{frame}"], best=row[f"best_{frame}"],
                   best_rms_error_m=row[f"best_rms_error_m_{frame}"], ratio=row[f"ratio_{frame}"])
        out.append(row)
    return out


def _cm(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def arena_markdown(result: ArenaResult, header: str = "") -> str:
    cells = result.cells
    tasks = list(dict.fromkeys(c["task"] for c in cells))
    ctrls = list(dict.fromkeys(c["controller"] for c in cells))
    by = {(c["controller"], c["task"]): c for c in cells}
    lines = [f"# Arena {result.arena.name}", ""]
    if header:
        lines += [header, ""]
    lines += ["Each cell: RMS / max error on the simulator's truth [cm] (the estimate's where the vehicle gave no "
              "truth, marked *), the mean setpoint rate [Hz], and the outcome when it is not `completed`.", ""]
    lines.append("| controller | " + " | ".join(tasks) + " |")
    lines.append("|---|" + "---|" * len(tasks))
    for ctrl in ctrls:
        row = [ctrl]
        for task in tasks:
            c = by.get((ctrl, task))
            if c is None:
                row.append("")
                continue
            m, star = (c["truth"], "") if c["truth"] else (c["estimate"], "*")
            rate = c["setpoint_rate_hz"]
            text = f"{_cm(m['rms_error_m'])} / {_cm(m['max_error_m'])}{star}, {rate:.0f} Hz" if rate else \
                f"{_cm(m['rms_error_m'])} / {_cm(m['max_error_m'])}{star}"
            if c["outcome"] != "completed":
                text += f", **{c['outcome']}**"
            row.append(text)
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Best thesis controller against the autopilot's own position controller (RMS error; target <= 1.0):", ""]
    lines.append("| task | judged on | the autopilot's own | best thesis controller | ratio | (on the other frame) |")
    lines.append("|---|---|---|---|---|---|")
    for r in result.ratios:
        best = f"{r['best']} {_cm(r['best_rms_error_m'])} cm" if r["best"] else "–"
        ratio = "–" if r["ratio"] is None else f"{r['ratio']:.2f}"
        other = "estimate" if r["frame"] == "truth" else "truth"
        o = r.get(f"ratio_{other}")
        lines.append(f"| {r['task']} | {r['frame']} | {_cm(r['autopilot_rms_error_m'])} cm | {best} | {ratio} | "
                     f"{other}: {'–' if o is None else f'{o:.2f}'} |")
    return "\n".join(lines) + "\n"


def write_overlays(result: ArenaResult, out: Path) -> list:
    """``overlay_<task>.png``: every controller's true path (the estimate's without truth) in the
    horizontal plane and the height over time, with the reference."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from mavquad.flightlog import flight_records_from_tlog

    paths = []
    for task in dict.fromkeys(c["task"] for c in result.cells):
        fig = Figure(figsize=(11.0, 4.8), layout="constrained")
        ax_xy, ax_z = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.4]})
        ref_drawn = False
        for c in result.cells:
            if c["task"] != task:
                continue
            try:
                recs = flight_records_from_tlog(c["tlog"])
            except (OSError, ValueError):
                continue
            r = recs.truth if recs.truth is not None else recs.estimate
            label = c["controller"] + ("" if recs.truth is not None else " (estimate)")
            ax_xy.plot(r.position_m[:, 0], r.position_m[:, 1], lw=1.1, label=label)
            ax_z.plot(r.t_s, r.position_m[:, 2], lw=1.1, label=label)
            if not ref_drawn:
                e = recs.estimate
                ax_xy.plot(e.reference_position_m[:, 0], e.reference_position_m[:, 1], "k--", lw=1.0, label="reference", zorder=10)
                ax_z.plot(e.t_s, e.reference_position_m[:, 2], "k--", lw=1.0, label="reference", zorder=10)
                ref_drawn = True
        ax_xy.set_xlabel("x east [m]")
        ax_xy.set_ylabel("y north [m]")
        ax_xy.set_aspect("equal", adjustable="datalim")
        ax_z.set_xlabel("time since offboard control began [s]")
        ax_z.set_ylabel("z up [m]")
        for ax in (ax_xy, ax_z):
            ax.grid(True, alpha=0.3)
        ax_z.legend(loc="best", fontsize=8)
        fig.suptitle(f"Arena {result.arena.name}, task {task}: the true paths (relative to where offboard control began)")
        FigureCanvasAgg(fig)
        path = out / f"overlay_{task}.png"
        fig.savefig(path, dpi=110, format="png")
        paths.append(path)
    return paths


def write_outputs(result: ArenaResult, out: Path, header: str = "") -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "arena.json").write_text(json.dumps(result.as_dict(), indent=2) + "\n")
    (out / "arena.md").write_text(arena_markdown(result, header))
    write_overlays(result, out)
