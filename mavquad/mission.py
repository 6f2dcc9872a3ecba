"""Mission files (TOML) -> validated, immutable mission objects.

A mission is the product's main input: the same file runs in-process with ``mavquad sim``
(the direct runner, reproducing the thesis) and against an autopilot with ``mavquad fly``.
:func:`load_mission` reads a file, :func:`parse_mission` a string or an already parsed dict;
both return a :class:`Mission` or raise :class:`MissionError`, whose message is
``"{file}: {key path}: {problem}"``, e.g.
``missions/x.toml: waypoints[1].position_m: expected 3 numbers, got 2``. Everything is
checked: TOML syntax (with tomllib's line and column), unknown keys at every level (the error
lists the valid ones), missing required keys, types (a boolean is not a number, an integer
is a number), finiteness and ranges. This module imports nothing from ``sitl``.

The format is defined once, by the pydantic models below (``mission_model()``): they give
these checks and their messages, the JSON Schema that ``mavquad schema`` prints (shipped as
mavquad/schemas/mission.schema.json, which editors read from each mission's ``#:schema`` line)
and the reference docs/reference/missions.md (every table and key, with its type, unit, bounds,
default and meaning). The tables and keys, from the models (thesis frame: world x east, y north,
z up; SI units; times in seconds):

{summary}

A file is at most 1 MiB of UTF-8 text (a byte-order mark is allowed), nested at most 16
levels deep (MAX_NESTING); anything else, and every value outside its range (the reference), is a
MissionError naming the file, the key and the problem, before anything is connected.

Direct runs fly the controller's direct form (its torques straight to the physics, as the
thesis); ``interface`` is what ``mavquad fly`` sends. A motor lag
(``vehicle.motor_time_constant_s > 0``) needs ``sitl.ideal_actuators = false``.
"""

from __future__ import annotations

import difflib
import inspect
import json
import math
import re
import textwrap
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated, Any, Callable, ClassVar, Literal, Mapping, Optional, Union

import numpy as np
from pydantic import (BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, PrivateAttr, Tag, ValidationError,
                      WrapValidator, create_model, model_validator)
from pydantic.json_schema import GenerateJsonSchema
from pydantic_core import PydanticCustomError, core_schema

from mavquad.atmosphere import TURBULENCE_W20_M_S  # [wind] turbulence: MIL-F-8785C W20 by intensity
from mavquad.control.adaptive_pd import AdaptivePDController, AdaptivePDGains
from mavquad.control.autopilot import AutopilotController
from mavquad.control.autotune_pd import AutotunePDController, AutotunePDGains
from mavquad.control.hosmc import HOSMCController, HOSMCGains
from mavquad.control.pid import PIDController, PIDGains
from mavquad.control.smc import SMCController, SMCGains
from mavquad.control.trajectory import Circle, FigureEight, MinimumJerk, Scheduled, peak_demand
from mavquad.vehicle import _BOUND_REASONS, _STRICT_LOWER, PARAM_BOUNDS, VEHICLE_PRESETS, QuadrotorParams

#: Wind models of ``sitl.world.wind`` (kept equal to ``sitl.world.wind.WIND_NAMES`` by a test).
WIND_NAMES = ("none", "case1", "case2", "constant", "gust")
MAX_WIND_SPEED_M_S = 30.0
#: Direct-run integration modes (kept equal to ``studies.direct.INTEGRATIONS`` by a test).
INTEGRATIONS = ("sampled", "continuous")
INTERFACES = ("direct", "attitude", "rates", "position")
#: ``[trajectory] kind``: mavquad/control/trajectory.py
TRAJECTORY_KINDS = ("circle", "figure8", "minimum_jerk")
#: The bridge's setpoint tilt limit (kept equal to ``mavquad.offboard.Safety().max_tilt_deg`` by a
#: test; not imported: loading a mission must not import the MAVLink stack).
BRIDGE_MAX_TILT_DEG = 35.0
MAX_TRAJECTORY_POINTS = 1000
START_MODES = ("takeoff", "ground", "hover")
MAX_RATE_HZ = 1000.0
#: Below this an offboard stream is too slow to fly (PX4 drops offboard after COM_OF_LOSS_T
#: without setpoints; a position loop at a few Hz is unstable on any of these vehicles).
MIN_RATE_HZ = 10.0
MAX_DURATION_S = 3600.0
MIN_DURATION_S = 0.1
MAX_COORDINATE_M = 1000.0
MAX_TAKEOFF_ALTITUDE_M = 100.0
MIN_TAKEOFF_ALTITUDE_M = 0.5
DEFAULT_ACCEPTANCE_RADIUS_M = 0.1
#: Every number in [controller.gains]: no real loop gain is near it (the largest shipped is
#: Cdot_max = 1e6, which the Design II missions use to mean "no bound").
MAX_GAIN_ABS = 1e6
MAX_WIND_FORCE_N = 1000.0
#: Sensor-noise sigmas beyond these are not a sensor (file units: degrees for attitude, gyro).
MAX_NOISE = {"position_m": 10.0, "velocity_m_s": 10.0, "attitude_deg": 45.0, "gyro_deg_s": 1000.0,
             "accel_m_s2": 100.0}
MAX_SEED = 2**63 - 1
#: The mission's name becomes the directory runs/<name>/: a plain file name only.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
MAX_DESCRIPTION_CHARS = 2000
MAX_FILE_BYTES = 1 << 20
#: Tables and arrays nested deeper than this are no mission (the deepest valid key,
#: waypoints[i].position_m[k], is 4 levels down).
MAX_NESTING = 16


class MissionError(ValueError):
    """An invalid mission: ``"{file}: {key path}: {problem}"`` (no key path for file-level problems)."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source, self.key, self.problem = source, key, problem
        # one line whatever a key holds: control characters (a newline in a quoted key) escaped
        shown = key.encode("unicode_escape").decode("ascii") if key and not key.isprintable() else key
        super().__init__(f"{source}: {shown}: {problem}" if key else f"{source}: {problem}")


# ---------------------------------------------------------------------------------------------
# Controller registry: name -> gains dataclass, supported interfaces, factory.
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ControllerEntry:
    """How a mission names and builds a controller.

    ``factory(params, gains, thrust_max_N, adaptation_freeze_s)`` returns the controller;
    ``adaptive``: whether ``adaptation_freeze_s`` means anything to it. ``gains_type`` None:
    the controller has no gains of its own (the autopilot's: ``[controller.gains]`` is refused).
    """

    name: str
    gains_type: type
    interfaces: tuple
    factory: Callable[..., Any]
    adaptive: bool = False


def _make_pid(params: QuadrotorParams, gains: PIDGains, thrust_max_N: Optional[float] = None,
              adaptation_freeze_s: Optional[float] = None) -> PIDController:
    return PIDController(params, gains, thrust_max_N=thrust_max_N)


def _make_smc(params: QuadrotorParams, gains: SMCGains, thrust_max_N: Optional[float] = None,
              adaptation_freeze_s: Optional[float] = None) -> SMCController:
    return SMCController(params, gains, thrust_max_N=thrust_max_N)


def _make_hosmc(params: QuadrotorParams, gains: HOSMCGains, thrust_max_N: Optional[float] = None,
                adaptation_freeze_s: Optional[float] = None) -> HOSMCController:
    return HOSMCController(params, gains, thrust_max_N=thrust_max_N)


def _make_adaptive(cls):
    def factory(params: QuadrotorParams, gains, thrust_max_N: Optional[float] = None,
                adaptation_freeze_s: Optional[float] = None):
        return cls(params, gains, thrust_max_N=thrust_max_N, adaptation_freeze_s=adaptation_freeze_s)
    return factory


CONTROLLERS: dict = {
    "pid": ControllerEntry("pid", PIDGains, tuple(PIDController.interfaces), _make_pid),
    "smc": ControllerEntry("smc", SMCGains, tuple(SMCController.interfaces), _make_smc),
    "hosmc": ControllerEntry("hosmc", HOSMCGains, tuple(HOSMCController.interfaces), _make_hosmc),
    "adaptive_pd": ControllerEntry("adaptive_pd", AdaptivePDGains, tuple(AdaptivePDController.interfaces),
                                   _make_adaptive(AdaptivePDController), adaptive=True),
    "autotune_pd": ControllerEntry("autotune_pd", AutotunePDGains, tuple(AutotunePDController.interfaces),
                                   _make_adaptive(AutotunePDController), adaptive=True),
    "autopilot": ControllerEntry("autopilot", None, tuple(AutopilotController.interfaces),
                                 lambda params, gains, thrust_max_N=None, adaptation_freeze_s=None:
                                 AutopilotController(params)),
}


def register_controller(entry: ControllerEntry) -> None:
    """Make a controller available to missions under ``entry.name``."""
    CONTROLLERS[entry.name] = entry


# ---------------------------------------------------------------------------------------------
# The mission objects
# ---------------------------------------------------------------------------------------------

_VEHICLE_FIELDS = tuple(f.name for f in fields(QuadrotorParams) if f.name != "name")


@dataclass(frozen=True)
class VehicleSpec:
    preset: str = "thesis"
    overrides: tuple = ()  # ((QuadrotorParams field, value), ...) in file order

    def params(self) -> QuadrotorParams:
        return replace(VEHICLE_PRESETS[self.preset], **dict(self.overrides))


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    interface: str
    rate_hz: float
    gains: Any  # an instance of the controller's gains dataclass (PIDGains for "pid"); None: "autopilot"
    adaptation_freeze_s: Optional[float] = None
    gains_given: tuple = ()  # the gain keys the file set

    @property
    def entry(self) -> ControllerEntry:
        return CONTROLLERS[self.name]


@dataclass(frozen=True)
class StartSpec:
    mode: str
    altitude_m: Optional[float] = None


@dataclass(frozen=True)
class WaypointSpec:
    position_m: tuple
    yaw_rad: float = 0.0
    hold_s: Optional[float] = None
    acceptance_radius_m: float = DEFAULT_ACCEPTANCE_RADIUS_M
    start_s: Optional[float] = None


@dataclass(frozen=True)
class NoiseSpec:
    """Sensor noise sigmas in the file's units (degrees for attitude and gyro)."""

    position_m: float = 0.0
    velocity_m_s: float = 0.0
    attitude_deg: float = 0.0
    gyro_deg_s: float = 0.0
    accel_m_s2: float = 0.0

    @property
    def any(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in fields(self))


@dataclass(frozen=True)
class SitlSpec:
    wind: str = "none"
    wind_force_N: Optional[tuple] = None
    wind_start_s: float = 0.0
    gust_duration_s: float = 1.0
    noise: NoiseSpec = NoiseSpec()
    seed: int = 0
    ideal_actuators: bool = True
    ground: bool = False
    given: tuple = ()  # the [sitl] keys the file set, in file order
    integration: str = "sampled"  # direct runs only: INTEGRATIONS
    estimator_drift: str = "none"  # the SITL only: ESTIMATOR_DRIFT_NAMES

    def wind_kwargs(self) -> dict:
        """Keyword arguments of ``sitl.world.wind.make_wind(self.wind, params, **kw)``."""
        kw: dict = {}
        if self.wind in ("constant", "gust"):
            kw["force"] = self.wind_force_N
        if self.wind in ("case1", "case2", "gust"):
            kw["start_s"] = self.wind_start_s
        if self.wind == "gust":
            kw["duration_s"] = self.gust_duration_s
        return kw


@dataclass(frozen=True)
class ExternalPositionSpec:
    """``[external_position]``: a pose source the bridge forwards to the autopilot's estimator
    (``mavquad.link.external_pose``); ``source`` None: none."""

    source: Optional[str] = None  # external_pose.SOURCES
    rate_hz: float = 50.0
    latency_ms: float = 0.0
    noise_m: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class WindSpec:
    """``[wind]``: the air on any simulator -- a steady wind plus Dryden turbulence. The built-in
    SITL and ``mavquad sim`` fly ``sitl.world.wind.SteadyTurbulentWind``; ArduPilot's SITL gets
    its SIM_WIND_* parameters (``mavquad.link.sim_wind``, with --allow-param-change)."""

    speed_m_s: float = 0.0
    from_deg: float = 0.0
    turbulence: str = "none"  # TURBULENCE_W20_M_S key, or "custom" with w20_m_s given
    w20_m_s: float = 0.0
    height_m: float = 2.5
    drag_area_m2: float = 0.05
    seed: int = 0
    start_s: float = 0.0

    def model_kwargs(self) -> dict:
        """Keyword arguments of ``sitl.world.wind.make_wind("dryden", params, **kw)``."""
        return {"speed_m_s": self.speed_m_s, "from_deg": self.from_deg, "w20_m_s": self.w20_m_s,
                "height_m": self.height_m, "drag_area_m2": self.drag_area_m2, "seed": self.seed,
                "start_s": self.start_s}


@dataclass(frozen=True)
class TrajectorySpec:
    """``[trajectory]``: one of TRAJECTORY_KINDS from ``start_s`` (mission time) on."""

    kind: str
    start_s: float
    params: tuple  # ((keyword of the trajectory class, value), ...)

    def build(self):
        """The trajectory object (mavquad/control/trajectory.py), t = 0 at its own start."""
        cls = {"circle": Circle, "figure8": FigureEight, "minimum_jerk": MinimumJerk}[self.kind]
        return cls(**dict(self.params))

    def scheduled(self) -> Scheduled:
        """The trajectory on the mission clock: ``reference(t)`` for t from the start of offboard control."""
        return Scheduled(self.build(), self.start_s)


@dataclass(frozen=True)
class Mission:
    name: str
    duration_s: float
    vehicle: VehicleSpec
    controller: ControllerSpec
    start: StartSpec
    waypoints: tuple  # of WaypointSpec
    sitl: SitlSpec = SitlSpec()
    description: str = ""
    source: str = field(default="<string>", compare=False)
    trajectory: Optional[TrajectorySpec] = None  # flown from trajectory.start_s on, after the waypoints
    wind: Optional[WindSpec] = None  # [wind]: steady + turbulence (instead of sitl.wind)
    external_position: ExternalPositionSpec = ExternalPositionSpec()  # [external_position]: mavquad fly only

    def wind_model(self) -> tuple:
        """``(name, kwargs)`` of the simulators' wind: ``sitl.world.wind.make_wind(name, params, **kwargs)``."""
        if self.wind is not None:
            return "dryden", self.wind.model_kwargs()
        return self.sitl.wind, self.sitl.wind_kwargs()

    def vehicle_params(self) -> QuadrotorParams:
        return self.vehicle.params()

    def build_controller(self, params: Optional[QuadrotorParams] = None, thrust_max_N: Optional[float] = None):
        """The mission's controller with its gains, for ``params`` (default: the mission's vehicle)."""
        entry = self.controller.entry
        return entry.factory(params or self.vehicle_params(), self.controller.gains, thrust_max_N,
                             self.controller.adaptation_freeze_s)

    def direct_waypoints(self) -> list:
        """``[(position_m, start_s, yaw_rad), ...]`` for the direct runner (switching by time)."""
        starts = _direct_starts(self.waypoints, self.duration_s, self.source)
        return [(w.position_m, s, w.yaw_rad) for w, s in zip(self.waypoints, starts)]

    def notices(self) -> list:
        """Settings every run ignores."""
        out = []
        c = self.controller
        if c.adaptation_freeze_s is not None and not c.entry.adaptive:
            out.append(f"{self.source}: controller.adaptation_freeze_s: ignored: controller {c.name!r} "
                       "does not adapt its coefficients")
        return out

    def notices_for_direct(self) -> list:
        """Settings a direct run (``mavquad sim``) ignores."""
        out = self.notices()
        given = self.sitl.given
        for key in ("noise", "seed", "estimator_drift"):
            if key in given:
                out.append(f"{self.source}: sitl.{key}: ignored in direct runs: the controller sees the "
                           "true state (sensor noise and the estimator's drift are simulated by the SITL)")
        if self.external_position.source is not None:
            out.append(f"{self.source}: external_position: ignored in direct runs: no autopilot estimator to "
                       "feed (mavquad fly forwards it)")
        return out

    def notices_for_sitl(self) -> list:
        """Settings a run against the built-in SITL ignores (its motors are saturated, it has ground)."""
        out = self.notices()
        if "ideal_actuators" in self.sitl.given and self.sitl.ideal_actuators:
            out.append(f"{self.source}: sitl.ideal_actuators: ignored: the SITL's motors are always saturated")
        if "ground" in self.sitl.given and not self.sitl.ground:
            out.append(f"{self.source}: sitl.ground: ignored: the SITL always has a ground")
        if self.sitl.integration != "sampled":
            out.append(f"{self.source}: sitl.integration: ignored: the SITL runs the controller sampled "
                       "at rate_hz, as a flight computer")
        return out

    def notices_for_real_autopilot(self) -> list:
        """The SITL-only settings a real autopilot run ignores: each ``[sitl]`` key the file sets
        to something other than its default."""
        out = self.notices()
        default = SitlSpec()
        for key in self.sitl.given:
            value = getattr(self.sitl, key)
            if value == getattr(default, key):
                continue
            shown = _toml_value(value)
            out.append(f"{self.source}: sitl.{key} = {shown}: ignored: SITL-only setting, "
                       "the vehicle is a real autopilot")
        if self.wind is not None:
            default = WindSpec()
            for key in ("drag_area_m2", "seed", "start_s"):
                value = getattr(self.wind, key)
                if value != getattr(default, key):
                    out.append(f"{self.source}: wind.{key} = {_toml_value(value)}: ignored: the built-in simulator's "
                               "setting (ArduPilot's SITL has its own drag, random numbers and clock)")
        return out

    def check_autopilot(self) -> None:
        """Raise MissionError if this mission cannot fly against an autopilot (``mavquad fly``)."""
        if self.start.mode == "hover":
            raise MissionError(self.source, "start.mode", "'hover' is for direct runs only (a vehicle "
                               "on an autopilot starts on the ground): use 'takeoff' or 'ground'")
        if self.controller.interface == "direct":
            raise MissionError(self.source, "controller.interface", "'direct' (torques to the physics) "
                               "is for direct runs only: use 'attitude' or 'rates' against an autopilot")

    def check_direct(self) -> None:
        """Raise MissionError if this mission has no direct (in-process, no autopilot) form."""
        if "direct" not in self.controller.entry.interfaces:
            raise MissionError(self.source, "controller.name", f"controller {self.controller.name!r} is the "
                               "autopilot's own position controller: it needs an autopilot (mavquad fly, or "
                               "mavquad sim --interface position --mission FILE on the emulated PX4)")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, NoiseSpec):
        return "{ " + ", ".join(f"{f.name} = {getattr(v, f.name):g}" for f in fields(v)) + " }"
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(a) for a in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


# ---------------------------------------------------------------------------------------------
# The format, defined once: pydantic models whose fields give the checks (with this module's
# messages), the JSON Schema (``mavquad schema``, mavquad/schemas/mission.schema.json) and the
# generated reference (docs/reference/missions.md).
# ---------------------------------------------------------------------------------------------

#: The SITL's estimator-error models by name (sitl.vehicle.ESTIMATOR_DRIFTS holds their numbers).
ESTIMATOR_DRIFT_NAMES = ("none", "px4_sih_gnss")
#: ``[external_position]``: the pose forwarder's sources and option bounds (mavquad.link.external_pose
#: uses these: defined here so that checking a mission does not import the MAVLink stack).
EXTERNAL_POSE_SOURCES = ("sim-truth",)
#: a lab's mocap runs at 30-360 Hz; EKF2 buffers EV samples up to EKF2_EV_DELAY's 300 ms maximum
EXTERNAL_POSE_RATE_HZ_RANGE = (1.0, 250.0)
EXTERNAL_POSE_LATENCY_MS_RANGE = (0.0, 300.0)
EXTERNAL_POSE_NOISE_M_RANGE = (0.0, 0.5)
_RADIANS_HINT = " (radians, not degrees; 2 pi = 6.283)"
_GAIN_HINT = " (every gain is bounded to +-1e6)"


def _short(text: str, limit: int = 60) -> str:
    """A value as an error message shows it: long ones cut (a message is one readable line)."""
    return text if len(text) <= limit else f"{text[:limit - 3]}..."


def _int_text(v: int) -> str:
    digits = len(str(abs(v))) if abs(v) < 10**100 else None
    return str(v) if digits is not None and digits <= 30 else "of more than 30 digits"


def _type_name(v) -> str:
    if isinstance(v, bool):
        return f"boolean {'true' if v else 'false'}"
    if isinstance(v, int):
        return f"integer {_int_text(v)}"
    if isinstance(v, float):
        return f"float {v!r}"
    if isinstance(v, str):
        return f"string {_short(repr(v))}"
    if isinstance(v, (list, tuple)):
        return f"array of {len(v)}"
    if isinstance(v, Mapping):
        return "table"
    return type(v).__name__  # dates and times


def _fail(problem: str, at: tuple = (), top: bool = False):
    """Raise a problem for pydantic to collect: ``at`` is the key path below the value being
    validated (("kp_z",), (1,)); :func:`_mission_error` turns it into a MissionError."""
    raise PydanticCustomError("mission", "{problem}", {"problem": problem, "at": at, "top": top})


def _refuse_unknown(data: Mapping, valid: tuple, what: str = "keys") -> None:
    for key in data:
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            _fail(f"unknown key{hint}; valid {what}: {', '.join(valid)}", (_short(str(key)),))


class _Value:
    """A mission value's type: its ``check(v, at)`` gives the value or this module's message, its
    ``json_schema()`` the same rule for editors: one set of numbers for both."""

    def _field(self, v):
        if v is None:  # TOML has no null; a dict given to parse_mission may
            _fail("expected a value, got None")
        return self.check(v)

    def __get_pydantic_core_schema__(self, source, handler):
        return core_schema.no_info_plain_validator_function(self._field)

    def __get_pydantic_json_schema__(self, schema, handler):
        return self.json_schema()


@dataclass(frozen=True)
class Number(_Value):
    """A finite number (an integer is one, a boolean is not) within the bounds; ``unit`` for
    the schema and the reference."""

    gt: Optional[float] = None
    ge: Optional[float] = None
    le: Optional[float] = None
    abs_le: Optional[float] = None
    unit: str = ""
    hint: str = ""  # after an upper-bound problem
    low_hint: str = ""  # after a lower-bound problem
    suffix: str = ""  # after every problem

    def check(self, v, at: tuple = ()) -> float:
        def err(problem):
            _fail(problem + self.suffix, at)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            err(f"expected a number, got {_type_name(v)}")
        try:
            x = float(v)
        except OverflowError:
            err(f"number too large: {_int_text(v)}")
        if not math.isfinite(x):
            err(f"must be a finite number, got {x!r}")
        if self.gt is not None and not x > self.gt:
            err(f"must be > {self.gt:g}, got {x:g}{self.low_hint}")
        if self.ge is not None and not x >= self.ge:
            err(f"must be >= {self.ge:g}, got {x:g}{self.low_hint}")
        if self.le is not None and not x <= self.le:
            err(f"must be <= {self.le:g}, got {x:g}{self.hint}")
        if self.abs_le is not None and not abs(x) <= self.abs_le:
            err(f"must be within [-{self.abs_le:g}, {self.abs_le:g}], got {x:g}{self.hint}")
        return x

    def json_schema(self) -> dict:
        out: dict = {"type": "number"}
        if self.gt is not None:
            out["exclusiveMinimum"] = self.gt
        if self.ge is not None:
            out["minimum"] = self.ge
        if self.abs_le is not None:
            out["minimum"], out["maximum"] = -self.abs_le, self.abs_le
        if self.le is not None:
            out["maximum"] = self.le
        if self.unit:
            out["x-unit"] = self.unit
        return out


@dataclass(frozen=True)
class Vector(_Value):
    """An array of ``n`` numbers, each a :class:`Number` ``element``."""

    n: int
    element: Number = Number()

    def check(self, v, at: tuple = ()) -> tuple:
        if not isinstance(v, (list, tuple)):
            _fail(f"expected an array of {self.n} numbers, got {_type_name(v)}", at)
        if len(v) != self.n:
            _fail(f"expected {self.n} numbers, got {len(v)}", at)
        return tuple(self.element.check(a, at + (i,)) for i, a in enumerate(v))

    def json_schema(self) -> dict:
        return {"type": "array", "items": self.element.json_schema(), "minItems": self.n, "maxItems": self.n}


@dataclass(frozen=True)
class Text(_Value):
    """A string, one of ``choices`` if given, at most ``max_chars`` long."""

    choices: Optional[tuple] = None
    max_chars: Optional[int] = None

    def check(self, v, at: tuple = ()) -> str:
        if not isinstance(v, str):
            _fail(f"expected a string, got {_type_name(v)}", at)
        if self.choices is not None and v not in self.choices:
            _fail(f"{v!r} is not one of: {', '.join(self.choices)}", at)
        if self.max_chars is not None and len(v) > self.max_chars:
            _fail(f"{len(v)} characters, more than {self.max_chars}", at)
        return v

    def json_schema(self) -> dict:
        out: dict = {"type": "string"}
        if self.choices is not None:
            out["enum"] = list(self.choices)
        if self.max_chars is not None:
            out["maxLength"] = self.max_chars
        return out


@dataclass(frozen=True)
class SafeName(Text):
    """The mission's name: it becomes the directory runs/<name>/."""

    def check(self, v, at: tuple = ()) -> str:
        name = super().check(v, at)
        if not name.strip():
            _fail("must not be empty", at)
        if ".." in name or "/" in name or "\\" in name or not NAME_PATTERN.fullmatch(name):
            shown = name if len(name) <= 80 else name[:77] + "..."
            _fail(f"{shown!r} is not a safe file name (it becomes the directory runs/<name>/): use 1 to 64 of "
                  "A-Z a-z 0-9 . _ -, starting with a letter or digit, without '..'", at)
        return name

    def json_schema(self) -> dict:
        return {"type": "string", "pattern": f"^{NAME_PATTERN.pattern}$", "not": {"pattern": r"\.\."}}


@dataclass(frozen=True)
class Flag(_Value):
    def check(self, v, at: tuple = ()) -> bool:
        if not isinstance(v, bool):
            _fail(f"expected true or false, got {_type_name(v)}", at)
        return v

    def json_schema(self) -> dict:
        return {"type": "boolean"}


@dataclass(frozen=True)
class Integer(_Value):
    minimum: int
    maximum: int

    def check(self, v, at: tuple = ()) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            _fail(f"expected an integer, got {_type_name(v)}", at)
        if v < self.minimum:
            _fail(f"must be >= {self.minimum}, got {v}", at)
        if v > self.maximum:
            _fail(f"must be <= {self.maximum}, got {_int_text(v)}", at)
        return v

    def json_schema(self) -> dict:
        return {"type": "integer", "minimum": self.minimum, "maximum": self.maximum}


_GAIN = Number(abs_le=MAX_GAIN_ABS, hint=_GAIN_HINT)


@dataclass(frozen=True)
class PerAxisGain(_Value):
    """A gain per axis: one number (every axis) or an array of ``n``."""

    n: int

    def _field(self, v):
        return self.check(v)  # None too: "expected a number, got NoneType (or an array of n numbers)"

    def check(self, v, at: tuple = ()) -> tuple:
        if isinstance(v, (list, tuple)):
            return Vector(self.n, _GAIN).check(v, at)
        return (replace(_GAIN, suffix=f" (or an array of {self.n} numbers)").check(v, at),) * self.n

    def json_schema(self) -> dict:
        return {"anyOf": [_GAIN.json_schema(), Vector(self.n, _GAIN).json_schema()]}


@dataclass(frozen=True)
class OneOrMoreGains(_Value):
    """A gain that takes one number or one per element (the dataclass says how many: gamma_x)."""

    def check(self, v, at: tuple = ()):
        if isinstance(v, list):
            if not v:
                _fail("expected one number or an array of numbers, got an empty array", at)
            return Vector(len(v), _GAIN).check(v, at)
        return _GAIN.check(v, at)

    def json_schema(self) -> dict:
        return {"anyOf": [_GAIN.json_schema(), {"type": "array", "items": _GAIN.json_schema(), "minItems": 1}]}


@dataclass(frozen=True)
class Points(_Value):
    """``[trajectory] points_m``: 2 to MAX_TRAJECTORY_POINTS points [x, y, z]."""

    def check(self, v, at: tuple = ()) -> tuple:
        if not isinstance(v, list) or not 2 <= len(v) <= MAX_TRAJECTORY_POINTS:
            _fail(f"expected an array of 2 to {MAX_TRAJECTORY_POINTS} points [x, y, z], got {_type_name(v)}", at)
        for i, p in enumerate(v):
            if p is None:
                _fail("expected a value, got None", at + (i,))
        return tuple(_COORDINATES.check(p, at + (i,)) for i, p in enumerate(v))

    def json_schema(self) -> dict:
        return {"type": "array", "items": _COORDINATES.json_schema(), "minItems": 2,
                "maxItems": MAX_TRAJECTORY_POINTS}


@dataclass(frozen=True)
class PointTimes(_Value):
    """``[trajectory] times_s``: one time per point of ``points_m`` (a field checked before this one)."""

    def __get_pydantic_core_schema__(self, source, handler):
        return core_schema.with_info_plain_validator_function(self._with_points)

    def _with_points(self, v, info):
        if v is None:
            _fail("expected a value, got None")
        points = info.data.get("points_m", ())
        if not isinstance(v, list) or len(v) != len(points):
            _fail(f"expected one time per point ({len(points)} numbers), got {_type_name(v)}")
        return tuple(_TIME.check(a, (i,)) for i, a in enumerate(v))

    def json_schema(self) -> dict:
        return {"type": "array", "items": _TIME.json_schema(), "minItems": 2, "maxItems": MAX_TRAJECTORY_POINTS}


_TIME = Number(ge=0.0, le=MAX_DURATION_S, unit="s")
_COORDINATE = Number(abs_le=MAX_COORDINATE_M, unit="m")
_COORDINATES = Vector(3, _COORDINATE)
_ANGLE = Number(abs_le=2 * math.pi, hint=_RADIANS_HINT, unit="rad")
_SEED = Integer(0, MAX_SEED)


def _title(name: str, info) -> str:
    return name


class _Table(BaseModel):
    """One TOML table: its fields are its valid keys (an unknown one is refused with the list of
    them, before its values are checked, as a reader expects); ``_given`` the keys the file set, in
    file order."""

    model_config = ConfigDict(extra="forbid", field_title_generator=_title, defer_build=True)
    _what: ClassVar[str] = "keys"
    _given: tuple = PrivateAttr(default=())

    @model_validator(mode="wrap")
    @classmethod
    def _table(cls, data, handler):
        if not isinstance(data, Mapping):
            _fail(f"expected a table, got {_type_name(data)}", top=True)
        _refuse_unknown(data, cls.keys(), cls._what)
        cls._before_values(data)
        table = handler(dict(data))
        table._given = tuple(data)
        return table

    @classmethod
    def keys(cls) -> tuple:
        return tuple(cls.model_fields)

    @classmethod
    def _before_values(cls, data: Mapping) -> None:
        """Checks of the table as a whole before its values (none by default)."""


class MissionTable(_Table):
    """[mission]: what the run is called and how long it flies."""

    name: Annotated[str, SafeName()] = Field(
        description="A safe file name, it becomes runs/<name>/: 1 to 64 of A-Z a-z 0-9 . _ -, starting with a "
                    "letter or digit, no '..', no path separator.")
    description: Annotated[str, Text(max_chars=MAX_DESCRIPTION_CHARS)] = Field("", description="Free text.")
    duration_s: Annotated[float, Number(ge=MIN_DURATION_S, le=MAX_DURATION_S, unit="s")] = Field(
        description="Flight time from the start of offboard control (direct runs: the whole run).")


#: the units the names of QuadrotorParams's fields spell (for the schema and the reference)
_VEHICLE_UNITS = {"mass_kg": "kg", "arm_length_m": "m", "Ixx_kg_m2": "kg m^2", "Iyy_kg_m2": "kg m^2",
                  "Izz_kg_m2": "kg m^2", "kf_N_s2": "N s^2", "km_N_m_s2": "N m s^2", "g_m_s2": "m/s^2",
                  "motor_time_constant_s": "s"}


#: what a vehicle override means beyond its bounds
_VEHICLE_NOTES = {
    "Ixx_kg_m2": " Each principal moment at most the sum of the other two (a rigid body).",
    "Iyy_kg_m2": " Each principal moment at most the sum of the other two (a rigid body).",
    "Izz_kg_m2": " Each principal moment at most the sum of the other two (a rigid body).",
    "km_N_m_s2": " km / kf (the yaw torque per newton of thrust) within [1e-4, 1] m.",
    "thrust_to_weight": " Sets the rotor-speed limit; above 1: a vehicle that cannot hover cannot fly.",
    "motor_time_constant_s": " A rotor-speed lag (0: ideal motors); direct runs need sitl.ideal_actuators = false "
                             "for it."}


def _vehicle_field(k: str):
    lo, hi = PARAM_BOUNDS[k]
    bound = (Number(gt=lo, le=hi, low_hint=_BOUND_REASONS.get(k, "")) if k in _STRICT_LOWER
             else Number(ge=lo, le=hi))
    return (Annotated[float, replace(bound, unit=_VEHICLE_UNITS.get(k, ""))],
            Field(None, description=f"Overrides the preset's QuadrotorParams.{k} (mavquad/vehicle.py, "
                                    "vehicle.PARAM_BOUNDS)." + _VEHICLE_NOTES.get(k, "")))


class _VehicleBase(_Table):
    """[vehicle]: a preset of mavquad/vehicle.py and optional overrides of its QuadrotorParams fields,
    each within its physical range (any real multirotor from 20 g to 30 kg fits)."""

    @model_validator(mode="after")
    def _params(self):
        try:
            self.spec().params()
        except ValueError as exc:  # the parameter object's cross checks (inertia, km / kf): name a key the file set
            named = [k for k, _ in self.spec().overrides if re.search(rf"\b{re.escape(k)}\b", str(exc))]
            _fail(str(exc), (named[-1],) if named else ("preset",))
        return self

    def spec(self) -> VehicleSpec:
        return VehicleSpec(self.preset, tuple((k, getattr(self, k)) for k in self._given if k != "preset"))


VehicleTable = create_model(
    "VehicleTable", __base__=_VehicleBase, __doc__=_VehicleBase.__doc__,
    preset=(Annotated[str, Text(choices=tuple(VEHICLE_PRESETS))],
            Field(description="One of VEHICLE_PRESETS (mavquad/vehicle.py): 'thesis' (THESIS_QUADROTOR), "
                              "'px4_sih_quadx' (PX4 v1.15.2 SIH), 'ardupilot_sitl_quad_plus' (ArduPilot SITL '+').")),
    **{k: _vehicle_field(k) for k in _VEHICLE_FIELDS})


class _Gains(_Table):
    """[controller.gains]: fields of the controller's gain dataclass; a per-axis field takes one
    number or an array of as many numbers as its default has. Every number within +-1e6
    (MAX_GAIN_ABS) and within the gain dataclass's own ranges."""

    _gains_type: ClassVar[type] = object
    _gains: Any = PrivateAttr(None)  # the gain dataclass built from the table

    @model_validator(mode="after")
    def _build(self):
        kw = {k: getattr(self, k) for k in self._given}
        try:
            self._gains = self._gains_type(**kw)
        except (ValueError, TypeError) as exc:  # the gain dataclass's own checks: name the gain when the message does
            named = [k for k in kw if re.search(rf"\b{re.escape(k)}\b", str(exc))]
            _fail(str(exc), (named[0],) if len(named) == 1 else ())
        return self


def _field_comments(cls: type) -> dict:
    """``{field: its trailing comment}`` in the gain dataclass's source (units, meaning), for the schema."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):  # a class defined where its source cannot be read
        return {}
    return dict(re.findall(r"^\s+(\w+)\s*:[^#\n]*=[^#\n]*#\s*(.+?)\s*$", source, re.M))


def _gains_model(entry: ControllerEntry) -> type:
    cls = entry.gains_type
    defaults = cls()
    one_or_more = {f.name for f in fields(cls) if f.type in ("object", object)}  # a number, or one per element
    comments = _field_comments(cls)
    kinds = {}
    for f in fields(cls):
        d = getattr(defaults, f.name)
        kind = (Flag() if isinstance(d, bool) else Text() if isinstance(d, str) else OneOrMoreGains()
                if f.name in one_or_more else PerAxisGain(len(d)) if isinstance(d, tuple) else _GAIN)
        kinds[f.name] = (Annotated[Any, kind], Field(d, description=comments.get(f.name)))
    model = create_model(f"{cls.__name__}Table", __base__=_Gains,
                         __doc__=f"[controller.gains] of controller {entry.name!r}: fields of {cls.__name__}. "
                                 + (cls.__doc__ or "").strip().split("\n\n")[0], **kinds)
    model._what = f"gains of controller {entry.name!r} ({cls.__name__})"
    model._gains_type = cls
    return model


class _ControllerBase(_Table):
    """[controller]: which controller, what it sends, how fast, and its gains."""

    @model_validator(mode="after")
    def _interface(self):
        entry = CONTROLLERS[self.name]
        if self.interface not in entry.interfaces:
            name, interface = self.name, self.interface
            if interface == "position":
                _fail(f"controller {name!r} does not support interface 'position' (the "
                      "reference sent to the autopilot's own position controller: that is controller "
                      f"'autopilot'); {name!r} supports: {', '.join(entry.interfaces)}", ("interface",))
            _fail(f"controller {name!r} does not support interface {interface!r}; "
                  f"it supports: {', '.join(entry.interfaces)}", ("interface",))
        return self

    def spec(self) -> ControllerSpec:
        gains_table = getattr(self, "gains", None)
        if CONTROLLERS[self.name].gains_type is None:
            gains, given = None, ()
        elif gains_table is None:
            gains, given = CONTROLLERS[self.name].gains_type(), ()
        else:
            gains, given = gains_table._gains, gains_table._given
        return ControllerSpec(self.name, self.interface, self.rate_hz, gains, self.adaptation_freeze_s, given)


def _controller_model(entry: ControllerEntry) -> type:
    adaptive = ("adaptive controllers freeze their coefficients from then on" if entry.adaptive else
                f"ignored by {entry.name!r} (it does not adapt: a notice)")
    kw: dict = dict(
        name=(Literal[entry.name], Field(description="One of CONTROLLERS (mavquad/mission.py).")),
        interface=(Annotated[str, Text(choices=INTERFACES)],
                   Field(description="What mavquad fly sends: 'direct' (torques, direct runs only), 'attitude', "
                                     "'rates' or 'position' (the autopilot's own position controller); one the "
                                     f"controller supports: {', '.join(entry.interfaces)}.",
                         json_schema_extra={"enum": list(entry.interfaces)})),
        rate_hz=(Annotated[float, Number(ge=MIN_RATE_HZ, le=MAX_RATE_HZ, unit="Hz")],
                 Field(description="Setpoint / control rate.")),
        adaptation_freeze_s=(Annotated[float, Number(ge=0.0, le=MAX_DURATION_S, unit="s")],
                             Field(None, description=f"Mission time of the adaptation freeze: {adaptive}.")))
    if entry.gains_type is not None:
        kw["gains"] = (_gains_model(entry), Field(None, description=f"Overrides of {entry.gains_type.__name__}'s "
                                                                    "defaults."))
    return create_model(f"Controller_{entry.name}", __base__=_ControllerBase,
                        __doc__=f"[controller] flying {entry.name!r}." + (
                            " The autopilot's own position controller: the baseline; no gains, interface "
                            "'position', mavquad fly only." if entry.gains_type is None else ""), **kw)


_CONTROLLER_KEYS = ("name", "interface", "rate_hz", "adaptation_freeze_s", "gains")


def _controller_table(v):
    """[controller] before its variant is chosen by ``name``: a table, known keys, a known name."""
    if not isinstance(v, Mapping):
        _fail(f"expected a table, got {_type_name(v)}", top=True)
    _refuse_unknown(v, _CONTROLLER_KEYS)
    if "name" not in v:
        _fail("missing required key", ("name",))
    if v["name"] is None:
        _fail("expected a value, got None", ("name",))
    name = Text(choices=tuple(CONTROLLERS)).check(v["name"], ("name",))
    if CONTROLLERS[name].gains_type is None and "gains" in v:
        keys = ", ".join(k for k in _CONTROLLER_KEYS if k != "gains")
        _fail(f"controller {name!r} has no gains: it flies the autopilot's own position controller, whose gains "
              f"are the autopilot's parameters (PX4 MPC_*, ArduPilot PSC_*); valid keys of [controller] for it: "
              f"{keys}", ("gains",))
    return v


class StartTable(_Table):
    """[start]: how offboard control begins."""

    mode: Annotated[str, Text(choices=START_MODES)] = Field(
        description="'takeoff' (the autopilot takes off to altitude_m under its own control, offboard control "
                    "begins there), 'ground' (offboard control from standing on the ground) or 'hover' (the thesis: "
                    "start hovering at the origin; direct runs only). Direct runs start hovering at the origin for "
                    "'takeoff' too, as the thesis does.")
    altitude_m: Annotated[float, Number(ge=MIN_TAKEOFF_ALTITUDE_M, le=MAX_TAKEOFF_ALTITUDE_M, unit="m")] = Field(
        None, description="Take-off altitude: required for mode 'takeoff', and only there.")

    @model_validator(mode="after")
    def _altitude(self):
        if self.mode == "takeoff" and self.altitude_m is None:
            _fail("missing required key", ("altitude_m",))
        if self.mode != "takeoff" and self.altitude_m is not None:
            _fail(f"only for mode 'takeoff', not {self.mode!r}", ("altitude_m",))
        return self

    def floor_m(self) -> Optional[float]:
        """The ground's z relative to where offboard control begins (None: no ground, 'hover')."""
        return {"ground": 0.0, "takeoff": -self.altitude_m if self.altitude_m else 0.0}.get(self.mode)

    def ground_text(self) -> str:
        return "the ground" if self.mode == "ground" else f"the ground ({self.altitude_m:g} m below the start)"


class WaypointTable(_Table):
    """[[waypoints]]: positions relative to where offboard control begins (thesis frame: x east,
    y north, z up), flown in order."""

    position_m: Annotated[tuple, _COORDINATES] = Field(description="[x, y, z]; not below the ground.")
    yaw_rad: Annotated[float, _ANGLE] = Field(0.0, description="Heading.")
    hold_s: Annotated[float, Number(ge=0.0, le=MAX_DURATION_S, unit="s")] = Field(
        None, description="Hold after reaching it (default: until the next waypoint's start_s, or the end).")
    acceptance_radius_m: Annotated[float, Number(gt=0.0, le=MAX_COORDINATE_M, unit="m")] = Field(
        DEFAULT_ACCEPTANCE_RADIUS_M, description="When the bridge counts it reached (the bridge only).")
    start_s: Annotated[float, _TIME] = Field(
        None, description="Switch to this waypoint at this time. If absent, the bridge switches after reaching the "
                          "previous waypoint and holding its hold_s; direct runs (no 'reached' test) start it at the "
                          "previous start + the previous hold_s, so the previous waypoint then needs hold_s. The first "
                          "waypoint starts at 0; start times increase and are < duration_s.")

    def spec(self) -> WaypointSpec:
        return WaypointSpec(self.position_m, self.yaw_rad, self.hold_s, self.acceptance_radius_m, self.start_s)


def _waypoints_array(v, handler, info):
    """[[waypoints]]: an array of tables, at least one unless a [trajectory] replaces them, none
    below the ground."""
    if v is None:
        if info.data.get("trajectory") is not None:
            return None
        _fail("missing: at least one [[waypoints]] table is required")
    if not isinstance(v, list):
        _fail(f"expected an array of tables ([[waypoints]]), got {_type_name(v)}")
    if not v:
        _fail("at least one waypoint is required")
    waypoints = handler(v)
    start = info.data.get("start")
    floor = start.floor_m() if start is not None else None
    for i, w in enumerate(waypoints):
        if floor is not None and w.position_m[2] < floor:
            _fail(f"z = {w.position_m[2]:g} m is below {start.ground_text()}: z is relative to where offboard "
                  "control begins, up", (i, "position_m"))
    return waypoints


class _TrajectoryBase(_Table):
    """[trajectory]: a moving reference (mavquad/control/trajectory.py), after the waypoints (from
    start_s, required with waypoints) or instead of them (its start point held from 0). Refused if
    it ends after duration_s, goes below the ground, or needs more tilt than the controller's
    max_tilt_deg / the bridge's 35 deg, or more thrust than the vehicle's."""

    @model_validator(mode="after")
    def _ramp(self):
        ramp, turns, period = getattr(self, "ramp_s", 0.0), getattr(self, "turns", 1.0), getattr(self, "period_s", 0)
        if ramp > turns * period:
            _fail(f"{ramp:g} s is longer than the {turns:g} turns of {period:g} s "
                  f"({turns * period:g} s): the ramp-in and ramp-out would overlap", ("ramp_s",))
        times = getattr(self, "times_s", None)
        if times is not None:
            if times[0] != 0.0:
                _fail(f"must be 0 (times count from the trajectory's start_s), got {times[0]:g}", ("times_s", 0))
            for i in range(1, len(times)):
                if not times[i] > times[i - 1]:
                    _fail(f"{times[i]:g} s is not after times_s[{i - 1}] = {times[i - 1]:g} s", ("times_s", i))
        return self

    _listed: ClassVar[tuple] = ()  # the keys in the format's order, if not the fields' (checking) order

    @classmethod
    def keys(cls) -> tuple:
        """kind and start_s first (every kind has them), then the kind's own keys."""
        return cls._listed or ("kind", "start_s") + tuple(k for k in cls.model_fields if k not in ("kind", "start_s"))

    def spec(self, start_s: float) -> TrajectorySpec:
        """The trajectory class's keywords are the fields but kind and start_s."""
        return TrajectorySpec(self.kind, start_s, tuple((k, getattr(self, k)) for k in type(self).model_fields
                                                        if k not in ("kind", "start_s")))


_TRAJECTORY_START = Field(None, description="Mission time at which it begins: required with [[waypoints]] (it takes "
                                            "over from them; not before the last waypoint's start), default 0 "
                                            "without (the start point held until then).")
_TRAJECTORY_YAW = Field(0.0, description="Heading held along the path.")
_RAMP_TEXT = ("The phase rate ramps from 0 to 2 pi / period_s over ramp_s (smoothstep 3 tau^2 - 2 tau^3) and back "
              "at the end: velocity and acceleration continuous from a hover; 0 starts tangentially at full speed "
              "(a velocity step). At most turns x period_s.")
_KIND = "Which trajectory: one of TRAJECTORY_KINDS (mavquad/control/trajectory.py)."
_PERIOD = Number(gt=0.0, le=MAX_DURATION_S, unit="s")
_TURNS = Number(gt=0.0, le=1000.0)
_RAMP = Number(ge=0.0, le=MAX_DURATION_S, unit="s")
_RADIUS = Number(gt=0.0, le=MAX_COORDINATE_M, unit="m")


class CircleTrajectory(_TrajectoryBase):
    """[trajectory] kind = 'circle'."""

    _what: ClassVar[str] = "keys of a 'circle' trajectory"
    _listed: ClassVar[tuple] = ("kind", "start_s", "centre_m", "radius_m", "period_s", "turns", "ramp_s",
                                "phase_rad", "yaw_rad")
    kind: Literal["circle"] = Field(description=_KIND)
    centre_m: Annotated[tuple, _COORDINATES] = Field(description="Centre [x, y, z].")
    radius_m: Annotated[float, _RADIUS] = Field(description="Radius.")
    phase_rad: Annotated[float, _ANGLE] = Field(0.0, description="The start point: centre + radius (cos, sin, 0) "
                                                             "of it.")
    period_s: Annotated[float, _PERIOD] = Field(description="One turn at full speed (|v| = 2 pi r / T, "
                                                          "|a| = 4 pi^2 r / T^2).")
    turns: Annotated[float, _TURNS] = Field(1.0, description="Number of turns; the circle lasts turns x period_s "
                                                             "+ ramp_s.")
    ramp_s: Annotated[float, _RAMP] = Field(0.0, description=_RAMP_TEXT)
    yaw_rad: Annotated[float, _ANGLE] = _TRAJECTORY_YAW
    start_s: Annotated[float, _TIME] = _TRAJECTORY_START


class Figure8Trajectory(_TrajectoryBase):
    """[trajectory] kind = 'figure8'."""

    _what: ClassVar[str] = "keys of a 'figure8' trajectory"
    kind: Literal["figure8"] = Field(description=_KIND)
    centre_m: Annotated[tuple, _COORDINATES] = Field(description="Centre [x, y, z].")
    half_length_m: Annotated[float, _RADIUS] = Field(
        description="A of the lemniscate of Gerono x = A sin th, y = (A/2) sin 2 th: 2A long, A wide, starting at "
                    "its crossing.")
    period_s: Annotated[float, _PERIOD] = Field(description="One pair of loops at full speed.")
    turns: Annotated[float, _TURNS] = Field(1.0, description="Number of figure eights; it lasts turns x period_s + "
                                                             "ramp_s.")
    ramp_s: Annotated[float, _RAMP] = Field(0.0, description=_RAMP_TEXT)
    yaw_rad: Annotated[float, _ANGLE] = _TRAJECTORY_YAW
    start_s: Annotated[float, _TIME] = _TRAJECTORY_START


class MinimumJerkTrajectory(_TrajectoryBase):
    """[trajectory] kind = 'minimum_jerk': through points at times."""

    _what: ClassVar[str] = "keys of a 'minimum_jerk' trajectory"
    kind: Literal["minimum_jerk"] = Field(description=_KIND)
    points_m: Annotated[tuple, Points()] = Field(description="[[x, y, z], ...], 2 to 1000 points.")
    times_s: Annotated[tuple, PointTimes()] = Field(
        description="One time per point, from 0, increasing: the minimum-jerk spline through the points (a quintic "
                    "per segment, C4 at the joins, at rest at both ends).")
    yaw_rad: Annotated[float, _ANGLE] = _TRAJECTORY_YAW
    start_s: Annotated[float, _TIME] = _TRAJECTORY_START


_TRAJECTORIES = {"circle": CircleTrajectory, "figure8": Figure8Trajectory, "minimum_jerk": MinimumJerkTrajectory}


def _trajectory_table(v):
    """[trajectory] before its variant is chosen by ``kind``: a table with a known kind."""
    if not isinstance(v, Mapping):
        _fail(f"expected a table ([trajectory]), got {_type_name(v)}")
    if "kind" not in v:
        _fail("missing required key", ("kind",))
    if v["kind"] is None:
        _fail("expected a value, got None", ("kind",))
    Text(choices=TRAJECTORY_KINDS).check(v["kind"], ("kind",))
    return v


class NoiseTable(_Table):
    """[sitl] noise: sensor noise sigmas (the SITL only: direct runs give the controller the true state)."""

    position_m: Annotated[float, Number(ge=0.0, le=MAX_NOISE["position_m"], unit="m")] = Field(
        0.0, description="Position, per axis.")
    velocity_m_s: Annotated[float, Number(ge=0.0, le=MAX_NOISE["velocity_m_s"], unit="m/s")] = Field(
        0.0, description="Velocity, per axis.")
    attitude_deg: Annotated[float, Number(ge=0.0, le=MAX_NOISE["attitude_deg"], unit="deg")] = Field(
        0.0, description="Roll, pitch and yaw.")
    gyro_deg_s: Annotated[float, Number(ge=0.0, le=MAX_NOISE["gyro_deg_s"], unit="deg/s")] = Field(
        0.0, description="Body rates.")
    accel_m_s2: Annotated[float, Number(ge=0.0, le=MAX_NOISE["accel_m_s2"], unit="m/s^2")] = Field(
        0.0, description="Accelerometer, per axis.")


class SitlTable(_Table):
    """[sitl]: SITL-only settings (ignored, with a notice, against a real autopilot) and the direct
    runs' plant."""

    wind: Annotated[str, Text(choices=WIND_NAMES)] = Field(
        "none", description="The thesis's Case I (reconstructed) and Case II, a constant or a step-gust world force "
                            "(sitl.world.wind).")
    wind_force_N: Annotated[tuple, Vector(3, Number(abs_le=MAX_WIND_FORCE_N, unit="N"))] = Field(
        None, description="World ENU force: required for wind 'constant' / 'gust', and only there.")
    wind_start_s: Annotated[float, _TIME] = Field(
        0.0, description="'case1', 'case2', 'gust': wind clock start, from the start of the run (direct) or of "
                         "offboard control (mavquad fly: the built-in SITL is calm until OFFBOARD).")
    gust_duration_s: Annotated[float, Number(gt=0.0, le=MAX_DURATION_S, unit="s")] = Field(
        1.0, description="'gust' only.")
    noise: NoiseTable = Field(default_factory=NoiseTable, description="Sensor-noise sigmas of the SITL.")
    seed: Annotated[int, _SEED] = Field(0, description="Noise seed (and the estimator drift's).")
    ideal_actuators: Annotated[bool, Flag()] = Field(
        True, description="Direct runs: the thesis's ideal actuators (true) or saturated motors (false); the SITL "
                          "is always saturated.")
    ground: Annotated[bool, Flag()] = Field(
        False, description="Direct runs: ground plane (forced on by start.mode 'ground').")
    integration: Annotated[str, Text(choices=INTEGRATIONS)] = Field(
        "sampled", description="Direct runs: 'sampled' (the controller at rate_hz, its output held, its states "
                               "stepped by Euler: a flight computer) or 'continuous' (the controller at every RK4 "
                               "stage, its states integrated with the plant: the thesis's simulation).")
    estimator_drift: Annotated[str, Text(choices=ESTIMATOR_DRIFT_NAMES)] = Field(
        "none", description="The SITL's estimate: 'none' (the truth) or 'px4_sih_gnss' (the truth plus a GNSS-aided "
                            "EKF's slow position wander: a per-axis Gauss-Markov error fitted to real PX4 SIH, "
                            "sigma 0.10 / 0.25 m and tau 2 / 5 s horizontal / vertical, "
                            "sitl.vehicle.ESTIMATOR_DRIFTS). HIL_STATE_QUATERNION keeps giving the truth, so "
                            "summary.json estimate_error shows the wander; ignored in direct runs.")

    @model_validator(mode="after")
    def _wind_keys(self):
        wind, given = self.wind, self._given
        if wind in ("constant", "gust") and self.wind_force_N is None:
            _fail(f"missing: wind {wind!r} needs wind_force_N = [fx, fy, fz] (N, world ENU)", ("wind_force_N",))
        if wind not in ("constant", "gust") and "wind_force_N" in given:
            _fail(f"only for wind 'constant' or 'gust', not {wind!r}", ("wind_force_N",))
        if wind not in ("case1", "case2", "gust") and "wind_start_s" in given:
            _fail(f"only for wind 'case1', 'case2' or 'gust', not {wind!r}", ("wind_start_s",))
        if wind != "gust" and "gust_duration_s" in given:
            _fail(f"only for wind 'gust', not {wind!r}", ("gust_duration_s",))
        return self

    def spec(self) -> SitlSpec:
        noise = NoiseSpec(**{k: getattr(self.noise, k) for k in _NOISE_KEYS})
        return SitlSpec(self.wind, self.wind_force_N, self.wind_start_s, self.gust_duration_s, noise, self.seed,
                        self.ideal_actuators, self.ground, self._given, self.integration, self.estimator_drift)


class WindTable(_Table):
    """[wind]: steady wind plus Dryden turbulence, instead of sitl.wind, on any simulator (the built-in
    one flies it; ArduPilot's SITL gets SIM_WIND_*, with --allow-param-change)."""

    speed_m_s: Annotated[float, Number(ge=0.0, le=MAX_WIND_SPEED_M_S, unit="m/s")] = Field(
        description="The mean wind at the flight height.")
    from_deg: Annotated[float, Number(ge=0.0, le=360.0, unit="deg",
                                      hint=" (compass degrees the wind blows from: 0 north, 90 east)")] = Field(
        0.0, description="The compass direction it blows from (0 north, 90 east: ArduPilot's SIM_WIND_DIR "
                         "convention).")
    turbulence: Annotated[str, Text(choices=tuple(TURBULENCE_W20_M_S))] = Field(
        None, description="MIL-F-8785C intensity by the wind at 20 ft, W20 = 0, 15, 30, 45 kt (default 'none'); "
                          "or give turbulence_w20_m_s. Turbulence needs speed_m_s > 0.")
    turbulence_w20_m_s: Annotated[float, Number(ge=0.0, le=MAX_WIND_SPEED_M_S, unit="m/s")] = Field(
        None, description="The turbulence's W20 (wind speed at 20 ft) itself, instead of turbulence.")
    height_m: Annotated[float, Number(gt=0.0, le=MAX_COORDINATE_M, unit="m")] = Field(
        None, description="Sets the turbulence's scale lengths and intensities (below 10 ft: 10 ft); default: the "
                          "take-off altitude, else 2.5.")
    drag_area_m2: Annotated[float, Number(ge=0.0, le=10.0, unit="m^2")] = Field(
        0.05, description="The built-in simulator's Cd A of the force 1/2 rho CdA |W| W.")
    seed: Annotated[int, _SEED] = Field(0, description="The built-in simulator's seed of the gusts' white noise.")
    start_s: Annotated[float, _TIME] = Field(0.0, description="The built-in simulator's wind clock start (from "
                                                              "offboard control, as sitl.wind_start_s).")

    @model_validator(mode="after")
    def _turbulence(self):
        if "turbulence" in self._given and "turbulence_w20_m_s" in self._given:
            _fail("give turbulence (an intensity) or turbulence_w20_m_s, not both", ("turbulence_w20_m_s",))
        if self.w20_m_s() > 0 and not self.speed_m_s > 0:
            _fail("turbulence needs a mean wind to carry it past the vehicle: speed_m_s > 0", ("speed_m_s",))
        return self

    def w20_m_s(self) -> float:
        if self.turbulence_w20_m_s is not None:
            return self.turbulence_w20_m_s
        return TURBULENCE_W20_M_S[self.turbulence or "none"]

    def spec(self, start: StartTable) -> WindSpec:
        turbulence = "custom" if self.turbulence_w20_m_s is not None else self.turbulence or "none"
        height = self.height_m if self.height_m is not None else (
            start.altitude_m if start.altitude_m is not None else 2.5)
        return WindSpec(self.speed_m_s, self.from_deg, turbulence, self.w20_m_s(), height, self.drag_area_m2,
                        self.seed, self.start_s)


class ExternalPositionTable(_Table):
    """[external_position]: mavquad fly only: a pose source the bridge forwards to the autopilot's
    estimator, as a motion-capture lab does (mavquad.link.external_pose)."""

    model_config = ConfigDict(json_schema_extra={"anyOf": [{"maxProperties": 0}, {"required": ["source"]}]})
    source: Annotated[str, Text(choices=EXTERNAL_POSE_SOURCES)] = Field(
        None, description="Required (unless the table is empty): 'sim-truth' relays the simulator's ground truth "
                          "(a real vehicle has none: refused at connect).")
    rate_hz: Annotated[float, Number(ge=EXTERNAL_POSE_RATE_HZ_RANGE[0], le=EXTERNAL_POSE_RATE_HZ_RANGE[1],
                                     unit="Hz")] = Field(50.0, description="Poses per second.")
    latency_ms: Annotated[float, Number(ge=EXTERNAL_POSE_LATENCY_MS_RANGE[0], le=EXTERNAL_POSE_LATENCY_MS_RANGE[1],
                                        unit="ms")] = Field(0.0, description="Delay of each pose.")
    noise_m: Annotated[float, Number(ge=EXTERNAL_POSE_NOISE_M_RANGE[0], le=EXTERNAL_POSE_NOISE_M_RANGE[1],
                                     unit="m")] = Field(0.0, description="Gaussian noise per position axis.")
    seed: Annotated[int, Integer(0, 2**31 - 1)] = Field(0, description="The noise's seed.")

    @model_validator(mode="after")
    def _source(self):
        if self._given and self.source is None:
            _fail("missing required key", ("source",))
        return self

    def spec(self) -> ExternalPositionSpec:
        return ExternalPositionSpec(self.source, self.rate_hz, self.latency_ms, self.noise_m, self.seed)


class _MissionBase(_Table):
    """A mavquad mission file (TOML; thesis frame: world x east, y north, z up; SI units; times in
    seconds). The same file runs in-process with ``mavquad sim`` and against an autopilot with
    ``mavquad fly``."""

    _what: ClassVar[str] = "top-level keys"

    @classmethod
    def keys(cls) -> tuple:
        return _TOP_KEYS  # listed in the format's order; checked in the fields' (trajectory before waypoints)

    @classmethod
    def _before_values(cls, data: Mapping) -> None:
        for k, f in cls.model_fields.items():
            if f.is_required() and k not in data:
                _fail(f"missing required table [{k}]", (k,))

    @model_validator(mode="after")
    def _across_tables(self):
        vehicle, controller, start = self.vehicle.spec(), self.controller.spec(), self.start
        params = vehicle.params()
        trajectory = None
        if self.trajectory is not None:
            trajectory = self._trajectory(params, controller)
        waypoints = () if self.waypoints is None else tuple(w.spec() for w in self.waypoints)
        sitl = self.sitl.spec() if self.sitl is not None else SitlSpec()
        if self.wind is not None and sitl.wind != "none":
            _fail(f"{sitl.wind!r} and a [wind] table: one wind at a time (remove sitl.wind, "
                  "or the [wind] table)", ("sitl", "wind"))
        if waypoints:
            try:
                starts = _direct_starts(waypoints, self.mission.duration_s, "")  # timing is checked once, here
            except MissionError as exc:
                _fail(exc.problem, tuple(_split_key(exc.key)))
            if trajectory is not None and starts[-1] > trajectory.start_s:
                _fail(f"the trajectory starts at t = {trajectory.start_s:g} s, before the last waypoint "
                      f"(t = {starts[-1]:g} s): it is flown after the waypoints", ("trajectory", "start_s"))
        if sitl.ideal_actuators and params.motor_time_constant_s > 0:
            key = ("sitl", "ideal_actuators") if "ideal_actuators" in sitl.given else ("vehicle",
                                                                                       "motor_time_constant_s")
            _fail("a motor lag (vehicle.motor_time_constant_s > 0) needs saturated motors: set "
                  "sitl.ideal_actuators = false", key)
        if start.mode == "ground" and "ground" in sitl.given and not sitl.ground:
            _fail("start.mode = 'ground' needs the ground plane: remove sitl.ground or "
                  "set it to true", ("sitl", "ground"))
        return self

    def _trajectory(self, params: QuadrotorParams, controller: ControllerSpec) -> TrajectorySpec:
        """Timing against the mission, and feasibility: the peak tilt the trajectory needs within the
        controller's and the bridge's tilt limit, its peak thrust within the vehicle's, never below
        the ground."""
        t, start, duration_s = self.trajectory, self.start, self.mission.duration_s
        kind = t.kind
        if t.start_s is None and self.waypoints is not None:
            _fail("missing: with [[waypoints]] the trajectory needs start_s, the "
                  "mission time at which it takes over from the waypoints", ("trajectory", "start_s"))
        start_s = t.start_s if t.start_s is not None else 0.0
        spec = t.spec(start_s)
        try:
            with np.errstate(all="ignore"):
                traj = spec.build()
        except (ValueError, np.linalg.LinAlgError) as exc:
            _fail(f"{kind}: {exc}", ("trajectory",))
        end = start_s + traj.duration_s
        if end > duration_s + 1e-9:
            _fail(f"the {kind} ends at t = {end:g} s ({start_s:g} s + {traj.duration_s:g} s), after the end of "
                  f"the mission (mission.duration_s = {duration_s:g})",
                  ("trajectory", "start_s" if start_s else "period_s"))
        with np.errstate(all="ignore"):
            demand = peak_demand(traj, params.g_m_s2)
        if not all(math.isfinite(v) for v in demand.values()):
            _fail(f"{kind}: the path is not finite (points too close in time?)", ("trajectory",))
        floor = start.floor_m()
        if floor is not None:
            zmin = float(traj.sample(np.linspace(0.0, traj.duration_s, 2001))[0][:, 2].min())
            if zmin < floor:
                _fail(f"{kind}: z = {zmin:g} m is below {start.ground_text()}: z is relative "
                      "to where offboard control begins, up", ("trajectory",))
        tilt_limit, whose = BRIDGE_MAX_TILT_DEG, "the bridge's setpoint tilt limit"
        ctl_tilt = getattr(controller.gains, "max_tilt_deg", None)
        if ctl_tilt is not None and ctl_tilt < tilt_limit:
            tilt_limit, whose = ctl_tilt, f"controller {controller.name!r}'s max_tilt_deg"
        if demand["min_vertical_m_s2"] <= 0.0:
            _fail(f"{kind}: a downward acceleration of "
                  f"{params.g_m_s2 - demand['min_vertical_m_s2']:.3g} m/s² exceeds gravity: the rotors "
                  "cannot pull down", ("trajectory",))
        if demand["peak_tilt_deg"] > tilt_limit:
            _fail(f"{kind}: peak acceleration {demand['peak_acceleration_m_s2']:.3g} m/s² "
                  f"needs {demand['peak_tilt_deg']:.1f}° tilt, beyond {whose} ({tilt_limit:g}°): make it "
                  "larger, slower (period_s) or ramp in (ramp_s)", ("trajectory",))
        thrust_N = params.mass_kg * demand["peak_specific_thrust_m_s2"]
        if thrust_N > params.thrust_max_N:
            _fail(f"{kind}: peak acceleration {demand['peak_acceleration_m_s2']:.3g} m/s² "
                  f"needs {thrust_N:.3g} N of thrust, beyond the vehicle's {params.thrust_max_N:.3g} N "
                  f"(thrust_to_weight {params.thrust_to_weight:g})", ("trajectory",))
        return spec

    def to_mission(self, source: str) -> Mission:
        """The validated file as the objects the rest of mavquad uses."""
        start = StartSpec(self.start.mode, self.start.altitude_m)
        trajectory = self.trajectory.spec(self.trajectory.start_s or 0.0) if self.trajectory is not None else None
        if trajectory is not None and self.waypoints is None:
            # no waypoints: hold the trajectory's start point until it begins
            begin = trajectory.build()
            waypoints = (WaypointSpec(tuple(begin.start_m), begin.yaw_rad, start_s=0.0),)
        else:
            waypoints = tuple(w.spec() for w in self.waypoints)
        m = self.mission
        return Mission(name=m.name, duration_s=m.duration_s, vehicle=self.vehicle.spec(),
                       controller=self.controller.spec(), start=start, waypoints=waypoints,
                       sitl=self.sitl.spec() if self.sitl is not None else SitlSpec(), description=m.description,
                       source=source, trajectory=trajectory,
                       wind=self.wind.spec(self.start) if self.wind is not None else None,
                       external_position=(self.external_position.spec() if self.external_position is not None
                                          else ExternalPositionSpec()))


def _split_key(key: str) -> list:
    """``"waypoints[1].start_s"`` -> ``["waypoints", 1, "start_s"]``."""
    out: list = []
    for part in key.split("."):
        name, *indices = part.split("[")
        out.append(name)
        out.extend(int(i.rstrip("]")) for i in indices)
    return out


#: Top-level tables in the order they are listed and checked.
_TOP_KEYS = ("mission", "vehicle", "controller", "start", "waypoints", "trajectory", "wind", "sitl",
             "external_position")
#: Fields whose model is picked by a key of theirs (the tag pydantic adds to an error's location).
_TAGGED = ("controller", "trajectory")


def _tag(v):
    return v.get("name", v.get("kind")) if isinstance(v, Mapping) else getattr(v, "name", getattr(v, "kind", None))


#: {(name, id(entry)) of each registered controller: (the entries, the model)}; the entries held so
#: that no id is reused while its model is cached (an entry need not be hashable)
_MODELS: dict = {}


def mission_model() -> type:
    """The pydantic model of a mission file, for the controllers registered now (CONTROLLERS)."""
    key = tuple((name, id(entry)) for name, entry in CONTROLLERS.items())
    if key not in _MODELS:
        if len(_MODELS) >= 4:
            _MODELS.pop(next(iter(_MODELS)))
        entries = tuple(CONTROLLERS.items())
        _MODELS[key] = (entries, _mission_model(entries))
    return _MODELS[key][1]


def _mission_model(controllers_now: tuple) -> type:
    controllers = tuple(Annotated[_controller_model(e), Tag(n)] for n, e in controllers_now)
    trajectories = tuple(Annotated[m, Tag(k)] for k, m in _TRAJECTORIES.items())
    desc = {"mission": "What the run is called and how long it flies.",
            "vehicle": "The airframe.", "controller": "The controller, its interface, rate and gains.",
            "start": "How offboard control begins.",
            "waypoints": "Flown in order: at least one (unless a [trajectory] replaces them).",
            "trajectory": "A moving reference, after the waypoints or instead of them.",
            "wind": "Steady wind + Dryden turbulence (instead of sitl.wind).",
            "sitl": "SITL-only settings and the direct runs' plant.",
            "external_position": "A pose source the bridge forwards to the autopilot (mavquad fly only)."}
    defs: dict = dict(
        mission=(MissionTable, Field(description=desc["mission"])),
        vehicle=(VehicleTable, Field(description=desc["vehicle"])),
        controller=(Annotated[Union[controllers], Discriminator(_tag), BeforeValidator(_controller_table)],
                    Field(description=desc["controller"])),
        start=(StartTable, Field(description=desc["start"])),
        waypoints=(Annotated[list[WaypointTable], WrapValidator(_waypoints_array)],
                   Field(None, validate_default=True, description=desc["waypoints"],
                         json_schema_extra={"minItems": 1})),
        trajectory=(Annotated[Union[trajectories], Discriminator(_tag), BeforeValidator(_trajectory_table)],
                    Field(None, description=desc["trajectory"])),
        wind=(WindTable, Field(None, description=desc["wind"])),
        sitl=(SitlTable, Field(None, description=desc["sitl"])),
        external_position=(ExternalPositionTable, Field(None, description=desc["external_position"])))
    # checked in this order (the trajectory before the waypoints that it may replace); listed in _TOP_KEYS's
    order = ("mission", "vehicle", "controller", "start", "trajectory", "waypoints", "sitl", "wind",
             "external_position")
    return create_model("MissionFile", __base__=_MissionBase, __doc__=_MissionBase.__doc__,
                        **{k: defs[k] for k in order})


_MISSION_KEYS = MissionTable.keys()
_START_KEYS = StartTable.keys()
_WAYPOINT_KEYS = WaypointTable.keys()
_SITL_KEYS = SitlTable.keys()
_WIND_KEYS = WindTable.keys()
_EXTERNAL_POSITION_KEYS = ExternalPositionTable.keys()
_TRAJECTORY_KEYS = {k: m.keys() for k, m in _TRAJECTORIES.items()}
_NOISE_KEYS = NoiseTable.keys()


def _key_text(loc) -> str:
    text = ""
    for part in loc:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text


def _mission_error(exc: ValidationError, source: str) -> MissionError:
    """The first problem pydantic found, in this module's words (``file: key path: problem``)."""
    err = exc.errors(include_url=False)[0]
    loc = [p for i, p in enumerate(err["loc"]) if not (i == 1 and err["loc"][0] in _TAGGED)]
    ctx = err.get("ctx") or {}
    if err["type"] == "mission":
        loc += list(ctx.get("at", ()))
        problem = ctx["problem"]
        if not loc and ctx.get("top"):
            return MissionError(source, "<top level>", problem)
    elif err["type"] == "missing":
        problem = f"missing required table [{loc[0]}]" if len(loc) == 1 else "missing required key"
    else:  # not foreseen by the types above: pydantic's words, still one line naming the key
        problem = _short(err["msg"], 200)
    return MissionError(source, _key_text(loc), problem)




_TOML_POS = re.compile(r"^(.*?)\s*\(at line (\d+), column (\d+)\)\s*$", re.S)


def _parse_toml(text: str, source: str) -> dict:
    if text.startswith("\ufeff"):  # a byte-order mark (some editors write one): not part of the TOML
        text = text[1:]
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = _TOML_POS.match(msg)
        if m:
            raise MissionError(source, f"line {m.group(2)}, column {m.group(3)}",
                               f"TOML syntax error: {m.group(1)}") from None
        raise MissionError(source, "", f"TOML syntax error: {msg}") from None
    except RecursionError:
        raise MissionError(source, "", f"TOML nested too deeply to parse (tables or arrays nested thousands of "
                                       f"levels; a mission needs at most {MAX_NESTING})") from None
    except (ValueError, OverflowError) as exc:  # e.g. an integer of more digits than Python converts
        why = "an integer of thousands of digits" if "integer string conversion" in str(exc) else _short(str(exc), 120)
        raise MissionError(source, "", f"TOML value cannot be read: {why}") from None


def load_mission(path: Union[str, Path]) -> Mission:
    """Read and validate a mission file; MissionError (naming the file) on any problem."""
    source = str(path)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise MissionError(source, "", f"cannot read the mission file: {exc.strerror or exc}") from None
    if len(data) > MAX_FILE_BYTES:
        raise MissionError(source, "", f"more than {MAX_FILE_BYTES} bytes: not a mission file (a mission is a "
                                       "few kB of TOML)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MissionError(source, "", f"not UTF-8 text (byte {exc.start}): a mission is a TOML file") from None
    return parse_mission(text, source)


def parse_mission(text_or_dict: Union[str, Mapping], source: str = "<string>") -> Mission:
    """Validate a mission given as TOML text or as an already parsed dict."""
    if isinstance(text_or_dict, str):
        if len(text_or_dict) > MAX_FILE_BYTES:
            raise MissionError(source, "", f"more than {MAX_FILE_BYTES} characters: not a mission (a mission is a "
                                           "few kB of TOML)")
        data = _parse_toml(text_or_dict, source)
    else:
        data = text_or_dict
    _check_nesting(data, source)
    try:
        model = mission_model().model_validate(data)
    except ValidationError as exc:
        raise _mission_error(exc, source) from None
    except RecursionError:  # a structure this module has not foreseen: still a clean error
        raise MissionError(source, "", "structure nested too deeply to validate") from None
    return model.to_mission(source)


def _check_nesting(data, source: str) -> None:
    """Refuse tables and arrays nested deeper than MAX_NESTING, naming where (iterative: a
    deep structure cannot exhaust the stack here)."""
    stack = [(data, "", 0)]
    while stack:
        node, path, depth = stack.pop()
        if isinstance(node, Mapping):
            items = [(f"{path}.{k}" if path else str(k), v) for k, v in node.items()]
        elif isinstance(node, (list, tuple)):
            items = [(f"{path}[{i}]", v) for i, v in enumerate(node)]
        else:
            continue
        if depth >= MAX_NESTING:
            raise MissionError(source, path or "<top level>",
                               f"tables or arrays nested more than {MAX_NESTING} levels deep: no mission key is")
        stack.extend((v, p, depth + 1) for p, v in items)


def _direct_starts(waypoints: tuple, duration_s: float, source: str) -> list:
    """Start time of each waypoint in a direct run (time-switched), checked."""
    starts: list = []
    for i, w in enumerate(waypoints):
        key = f"waypoints[{i}].start_s"
        if i == 0:
            if w.start_s not in (None, 0.0):
                raise MissionError(source, key, f"the first waypoint starts when offboard control begins: "
                                                f"start_s must be 0 or absent, got {w.start_s:g}")
            starts.append(0.0)
            continue
        prev = waypoints[i - 1]
        if w.start_s is not None:
            s = w.start_s
        elif prev.hold_s is None:
            raise MissionError(source, key, f"missing: needs start_s, or hold_s on waypoints[{i - 1}], to be "
                                            "timed (direct runs switch waypoints by time)")
        else:
            s = starts[-1] + prev.hold_s
        if not s > starts[-1]:
            raise MissionError(source, key, f"waypoint starts at t = {s:g} s, not after waypoints[{i - 1}] "
                                            f"(t = {starts[-1]:g} s)")
        if not s < duration_s:
            raise MissionError(source, key, f"waypoint starts at t = {s:g} s, not before the end of the "
                                            f"mission (mission.duration_s = {duration_s:g})")
        starts.append(s)
    return starts


# ---------------------------------------------------------------------------------------------
# The JSON Schema and the summary in this module's docstring, both from the models
# ---------------------------------------------------------------------------------------------

#: Where the shipped schema lives (package data); the first line of each shipped mission points at it.
SCHEMA_PATH = Path(__file__).resolve().parent / "schemas" / "mission.schema.json"
SCHEMA_ID = "https://github.com/mavquad/mavquad/blob/main/mavquad/schemas/mission.schema.json"


class _SchemaGenerator(GenerateJsonSchema):
    """Draft 2020-12 with ``$schema`` / ``$id``; no ``default: null`` (TOML has no null: a key
    without a default is one the file may leave out)."""

    def generate(self, schema, mode="validation"):
        out = super().generate(schema, mode=mode)
        _drop_null_defaults(out)
        for prop in out["properties"].values():
            _tagged_as_if_then(prop, out["$defs"])
        return {"$schema": self.schema_dialect, "$id": SCHEMA_ID, **out}


def _tagged_as_if_then(prop: dict, defs: dict) -> None:
    """A table whose model a key picks (controller name, trajectory kind), as pydantic's ``oneOf``
    becomes: that key's choices, and ``if key = X then`` X's table. The same rule; but a checker
    (Taplo) then reports the chosen table's own problem ("5000 is greater than the maximum of
    1000") instead of "not valid under any of the schemas listed in oneOf"."""
    if "oneOf" not in prop:
        return
    refs = [choice["$ref"] for choice in prop.pop("oneOf")]
    tables = [defs[ref.split("/")[-1]] for ref in refs]
    tag = next(k for k, v in tables[0]["properties"].items() if "const" in v)
    tags = [t["properties"][tag]["const"] for t in tables]
    prop.update({"type": "object", "required": [tag], "properties": {tag: {"enum": tags}},
                 "allOf": [{"if": {"properties": {tag: {"const": v}}, "required": [tag]}, "then": {"$ref": ref}}
                           for v, ref in zip(tags, refs)]})


def _drop_null_defaults(node) -> None:
    if isinstance(node, dict):
        if "default" in node and node["default"] is None:
            del node["default"]
        for v in node.values():
            _drop_null_defaults(v)
    elif isinstance(node, list):
        for v in node:
            _drop_null_defaults(v)


def mission_json_schema() -> dict:
    """The JSON Schema (draft 2020-12) of a mission file, from the same models that validate it."""
    schema = mission_model().model_json_schema(schema_generator=_SchemaGenerator)
    schema["properties"] = {k: schema["properties"][k] for k in _TOP_KEYS}  # the format's order
    return schema


def mission_schema_text() -> str:
    """The JSON Schema as ``mavquad schema`` prints it and mavquad/schemas/mission.schema.json holds it."""
    return json.dumps(mission_json_schema(), indent=2, ensure_ascii=False) + "\n"


def _format_summary() -> str:
    """One line per table: its keys, and the choices of each key that has them (no schema build:
    this runs at import)."""
    def keys(model) -> str:
        out = []
        for k in model.keys():
            f = model.model_fields[k]
            kind = next((m for m in f.metadata if isinstance(m, Text) and m.choices), None)
            out.append(f"{k} ({' | '.join(kind.choices)})" if kind else k)
        return ", ".join(out)
    lines = [f"    [mission] {keys(MissionTable)}", f"    [vehicle] preset ({' | '.join(VEHICLE_PRESETS)}), "
             + ", ".join(_VEHICLE_FIELDS),
             f"    [controller] name ({' | '.join(CONTROLLERS)}), interface ({' | '.join(INTERFACES)}), rate_hz, "
             "adaptation_freeze_s, gains (the controller's gain dataclass's fields)",
             f"    [start] {keys(StartTable)}", f"    [[waypoints]] {keys(WaypointTable)}"]
    lines += [f"    [trajectory] kind = {k!r}: {keys(m)}" for k, m in _TRAJECTORIES.items()]
    lines += [f"    [wind] {keys(WindTable)}", f"    [sitl] {keys(SitlTable)}", f"    [sitl.noise] {keys(NoiseTable)}",
              f"    [external_position] {keys(ExternalPositionTable)}"]
    return "\n".join(textwrap.fill(line, 100, subsequent_indent=" " * 8) for line in lines)


__doc__ = __doc__.replace("{summary}", _format_summary())
