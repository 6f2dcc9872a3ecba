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

The format (thesis frame: world x east, y north, z up; SI units; times in seconds)::

    [mission]
    name = "pid_waypoint"        # required: a safe file name, it becomes runs/<name>/: 1 to
                                 # 64 of A-Z a-z 0-9 . _ -, starting with a letter or digit,
                                 # no "..", no path separator
    description = "..."          # optional, string of at most 2000 characters
    duration_s = 15.0            # required, in [0.1, 3600]: flight time from the start of
                                 # offboard control (direct runs: the whole run)

    [vehicle]
    preset = "thesis"            # required: one of VEHICLE_PRESETS (mavquad/vehicle.py):
                                 # "thesis" (THESIS_QUADROTOR), "px4_sih_quadx" (PX4 v1.15.2
                                 # SIH), "ardupilot_sitl_quad_plus" (ArduPilot SITL '+')
    # optional overrides of QuadrotorParams fields, each within its physical range
    # (vehicle.PARAM_BOUNDS: any real multirotor from 20 g to 30 kg fits):
    # mass_kg [0.01, 100], arm_length_m [0.01, 5], Ixx_kg_m2, Iyy_kg_m2, Izz_kg_m2 [1e-7, 100]
    # (each at most the sum of the other two), kf_N_s2 [1e-12, 1], km_N_m_s2 [1e-15, 1]
    # (km / kf in [1e-4, 1] m), g_m_s2 [1, 30], thrust_to_weight (1, 50] (strictly above 1:
    # a vehicle that cannot hover cannot fly), motor_time_constant_s [0, 1]

    [controller]
    name = "pid"                 # required; one of CONTROLLERS: "pid", "smc", "hosmc",
                                 # "adaptive_pd" (Design II), "autotune_pd" (Design III),
                                 # "autopilot" (the autopilot's own position controller: the
                                 # baseline; no gains, interface "position", mavquad fly only)
    interface = "attitude"       # required; "direct" | "attitude" | "rates" | "position", and
                                 # one the controller supports (PIDController.interfaces;
                                 # "position" is the autopilot's controller's one)
    rate_hz = 250.0              # required, in [10, 1000]: setpoint / control rate
    adaptation_freeze_s = 30.0   # optional, in [0, 3600]: adaptive controllers freeze their
                                 # coefficients from then on; others ignore it (a notice)

    [controller.gains]           # optional; keys: fields of the controller's gain dataclass
    # kp_pos = [4.0, 4.0, 4.0]   # (PIDGains for "pid"); a per-axis field takes one number
                                 # or an array of as many numbers as its default has; a
                                 # field that takes one or four (gamma_x) either. Every
                                 # number finite and within [-1e6, 1e6] (MAX_GAIN_ABS), and
                                 # within the gain dataclass's own ranges (e.g. max_tilt_deg)

    [start]
    mode = "takeoff"             # required: "takeoff" (the autopilot takes off to altitude_m
                                 # under its own control, offboard control begins there),
                                 # "ground" (offboard control from standing on the ground) or
                                 # "hover" (the thesis: start hovering at the origin; direct
                                 # runs only). Direct runs start hovering at the origin for
                                 # "takeoff" too, as the thesis does.
    altitude_m = 2.5             # required for "takeoff" (and only there), in [0.5, 100]

    [[waypoints]]                # at least one; positions relative to where offboard
    position_m = [1.0, 1.0, 1.0] # control begins (|each| <= 1000 m; not below the ground)
    yaw_rad = 0.0                # optional, default 0, within [-2 pi, 2 pi]
    hold_s = 10.0                # optional, in [0, 3600]: hold after reaching it (default:
                                 # until the next waypoint's start_s, or the end)
    acceptance_radius_m = 0.1    # optional, default 0.1, in (0, 1000] (the bridge only)
    start_s = 0.0                # optional, >= 0: switch to this waypoint at this time. If
                                 # absent, the bridge switches after reaching the previous
                                 # waypoint and holding its hold_s; direct runs (no "reached"
                                 # test) start it at the previous start + the previous hold_s,
                                 # so the previous waypoint then needs hold_s. The first
                                 # waypoint starts at 0; start times increase and are
                                 # < duration_s.

    [trajectory]                 # optional: a moving reference, after the waypoints (from
    kind = "circle"              # start_s, required with waypoints) or instead of them (start
    start_s = 5.0                # point held from 0); kind: TRAJECTORY_KINDS (control/trajectory.py):
                                 # "circle": centre_m, radius_m, period_s, turns (1), ramp_s (0),
                                 # phase_rad (0); "figure8": centre_m, half_length_m, period_s,
                                 # turns, ramp_s; "minimum_jerk": points_m = [[x, y, z], ...],
                                 # times_s (from 0, increasing); all: yaw_rad. Refused if it ends
                                 # after duration_s, goes below the ground, or needs more tilt
                                 # than the controller's max_tilt_deg / the bridge's 35 deg, or
                                 # more thrust than the vehicle's.

    [wind]                       # optional, instead of sitl.wind: steady + Dryden turbulence
    speed_m_s = 5.0              # required, [0, 30]; from_deg [0, 360] (compass, blowing from);
    turbulence = "light"         # "none" | "light" | "moderate" | "severe" (MIL-F-8785C W20) or
                                 # turbulence_w20_m_s; height_m (default the take-off altitude),
                                 # drag_area_m2 (0.05), seed, start_s: the built-in simulator's.
                                 # ArduPilot's SITL: SIM_WIND_* (--allow-param-change).

    [sitl]                       # optional; SITL-only: ignored, with a notice, against a
    wind = "none"                # real autopilot. wind: one of WIND_NAMES
    wind_force_N = [0.5, 0, 0]   # required for "constant" / "gust" (and only there), world
                                 # ENU, each within [-1000, 1000] N
    wind_start_s = 0.0           # "case1", "case2", "gust": wind clock start, in [0, 3600]
                                 # (default 0), from the start of the run (direct) or of
                                 # offboard control (mavquad fly: the built-in SITL is calm
                                 # until OFFBOARD)
    gust_duration_s = 1.0        # "gust" only, in (0, 3600] (default 1)
    noise = { position_m = 0.0, velocity_m_s = 0.0, attitude_deg = 0.0, gyro_deg_s = 0.0,
              accel_m_s2 = 0.0 } # sensor noise sigmas, >= 0 (default 0), at most 10 m,
                                 # 10 m/s, 45 deg, 1000 deg/s, 100 m/s^2; the SITL only:
                                 # direct runs give the controller the true state
    seed = 0                     # noise seed, integer in [0, 2^63 - 1]
    estimator_drift = "none"     # the SITL's estimate: "none" (the truth, default) or
                                 # "px4_sih_gnss" (a GNSS-aided EKF's slow position wander,
                                 # fitted to real PX4 SIH: sitl.vehicle.ESTIMATOR_DRIFTS)
    ideal_actuators = true       # direct runs: the thesis's ideal actuators (true, default)
                                 # or saturated motors (false); the SITL is always saturated
    ground = false               # direct runs: ground plane (forced on by start.mode "ground")
    integration = "sampled"      # direct runs: "sampled" (the controller at rate_hz, its output
                                 # held, its states stepped by Euler: a flight computer; default)
                                 # or "continuous" (the controller at every RK4 stage, its
                                 # states integrated with the plant: the thesis's simulation)

    [external_position]          # optional, mavquad fly only: a pose source the bridge forwards
    source = "sim-truth"         # to the autopilot's estimator, as a motion-capture lab does
                                 # (mavquad.link.external_pose); required: "sim-truth" relays
                                 # the simulator's ground truth (a real vehicle has none)
    rate_hz = 50.0               # poses per second, in [1, 250] (default 50)
    latency_ms = 0.0             # delay of each pose, in [0, 300] ms (default 0)
    noise_m = 0.0                # Gaussian noise per position axis, in [0, 0.5] m (default 0)
    seed = 0                     # the noise's seed, integer in [0, 2^31 - 1]

A file is at most 1 MiB of UTF-8 text (a byte-order mark is allowed), nested at most 16
levels deep (MAX_NESTING); anything else, and every value outside the ranges above, is a
MissionError naming the file, the key and the problem, before anything is connected.

Direct runs fly the controller's direct form (its torques straight to the physics, as the
thesis); ``interface`` is what ``mavquad fly`` sends. A motor lag
(``vehicle.motor_time_constant_s > 0``) needs ``sitl.ideal_actuators = false``.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Union

import numpy as np

from mavquad.atmosphere import TURBULENCE_W20_M_S  # [wind] turbulence: MIL-F-8785C W20 by intensity
from mavquad.control.adaptive_pd import AdaptivePDController, AdaptivePDGains
from mavquad.control.autopilot import AutopilotController
from mavquad.control.autotune_pd import AutotunePDController, AutotunePDGains
from mavquad.control.hosmc import HOSMCController, HOSMCGains
from mavquad.control.pid import PIDController, PIDGains
from mavquad.control.smc import SMCController, SMCGains
from mavquad.control.trajectory import Circle, FigureEight, MinimumJerk, Scheduled, peak_demand
from mavquad.vehicle import _STRICT_LOWER, PARAM_BOUNDS, VEHICLE_PRESETS, QuadrotorParams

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
# Loading and validation
# ---------------------------------------------------------------------------------------------

_TOP_KEYS = ("mission", "vehicle", "controller", "start", "waypoints", "trajectory", "wind", "sitl",
             "external_position")
_WIND_KEYS = ("speed_m_s", "from_deg", "turbulence", "turbulence_w20_m_s", "height_m", "drag_area_m2", "seed",
              "start_s")
_TRAJECTORY_KEYS = {
    "circle": ("kind", "start_s", "centre_m", "radius_m", "period_s", "turns", "ramp_s", "phase_rad", "yaw_rad"),
    "figure8": ("kind", "start_s", "centre_m", "half_length_m", "period_s", "turns", "ramp_s", "yaw_rad"),
    "minimum_jerk": ("kind", "start_s", "points_m", "times_s", "yaw_rad"),
}
_EXTERNAL_POSITION_KEYS = ("source", "rate_hz", "latency_ms", "noise_m", "seed")
_MISSION_KEYS = ("name", "description", "duration_s")
_CONTROLLER_KEYS = ("name", "interface", "rate_hz", "adaptation_freeze_s", "gains")
_START_KEYS = ("mode", "altitude_m")
_WAYPOINT_KEYS = ("position_m", "yaw_rad", "hold_s", "acceptance_radius_m", "start_s")
_SITL_KEYS = ("wind", "wind_force_N", "wind_start_s", "gust_duration_s", "noise", "seed",
              "ideal_actuators", "ground", "integration", "estimator_drift")
#: The SITL's estimator-error models by name (sitl.vehicle.ESTIMATOR_DRIFTS holds their numbers).
ESTIMATOR_DRIFT_NAMES = ("none", "px4_sih_gnss")
_NOISE_KEYS = tuple(f.name for f in fields(NoiseSpec))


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


class _Table:
    """One TOML table under validation: typed getters that raise MissionError naming the key."""

    def __init__(self, source: str, path: str, data, valid: tuple, what: str = "keys") -> None:
        self.source, self.path = source, path
        if not isinstance(data, Mapping):
            raise MissionError(source, path or "<top level>", f"expected a table, got {_type_name(data)}")
        self.data = data
        for key in data:
            if key not in valid:
                close = difflib.get_close_matches(str(key), valid, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise MissionError(source, self.key(key),
                                   f"unknown key{hint}; valid {what}: {', '.join(valid)}")

    def key(self, k: str) -> str:
        k = _short(str(k))
        return f"{self.path}.{k}" if self.path else k

    def error(self, k: str, problem: str) -> MissionError:
        return MissionError(self.source, self.key(k), problem)

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str, required: bool):
        if k not in self.data:
            if required:
                raise self.error(k, "missing required key")
            return None
        v = self.data[k]
        if v is None:  # TOML has no null; a dict given to parse_mission may
            raise self.error(k, "expected a value, got None")
        return v

    def string(self, k: str, required: bool = True, choices: Optional[tuple] = None,
               default: Optional[str] = None) -> Optional[str]:
        v = self.raw(k, required)
        if v is None:
            return default
        if not isinstance(v, str):
            raise self.error(k, f"expected a string, got {_type_name(v)}")
        if choices is not None and v not in choices:
            raise self.error(k, f"{v!r} is not one of: {', '.join(choices)}")
        return v

    def boolean(self, k: str, default: bool) -> bool:
        v = self.raw(k, False)
        if v is None:
            return default
        if not isinstance(v, bool):
            raise self.error(k, f"expected true or false, got {_type_name(v)}")
        return v

    def number(self, k: str, required: bool = False, default: Optional[float] = None, **bounds) -> Optional[float]:
        v = self.raw(k, required)
        if v is None:
            return default
        return _check_number(v, lambda problem: self.error(k, problem), **bounds)

    def integer(self, k: str, default: int, minimum: int, maximum: Optional[int] = None) -> int:
        v = self.raw(k, False)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(k, f"expected an integer, got {_type_name(v)}")
        if v < minimum:
            raise self.error(k, f"must be >= {minimum}, got {v}")
        if maximum is not None and v > maximum:
            raise self.error(k, f"must be <= {maximum}, got {_int_text(v)}")
        return v

    def vector(self, k: str, n: int, required: bool = True, **bounds) -> Optional[tuple]:
        v = self.raw(k, required)
        if v is None:
            return None
        if not isinstance(v, (list, tuple)):
            raise self.error(k, f"expected an array of {n} numbers, got {_type_name(v)}")
        if len(v) != n:
            raise self.error(k, f"expected {n} numbers, got {len(v)}")
        return tuple(_check_number(a, lambda problem, i=i: self.error(f"{k}[{i}]", problem), **bounds)
                     for i, a in enumerate(v))


def _check_number(v, err, gt: Optional[float] = None, ge: Optional[float] = None,
                  le: Optional[float] = None, abs_le: Optional[float] = None, hint: str = "") -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise err(f"expected a number, got {_type_name(v)}")
    try:
        x = float(v)
    except OverflowError:
        raise err(f"number too large: {_int_text(v)}") from None
    if not math.isfinite(x):
        raise err(f"must be a finite number, got {x!r}")
    if gt is not None and not x > gt:
        raise err(f"must be > {gt:g}, got {x:g}")
    if ge is not None and not x >= ge:
        raise err(f"must be >= {ge:g}, got {x:g}")
    if le is not None and not x <= le:
        raise err(f"must be <= {le:g}, got {x:g}{hint}")
    if abs_le is not None and not abs(x) <= abs_le:
        raise err(f"must be within [-{abs_le:g}, {abs_le:g}], got {x:g}{hint}")
    return x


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
        return _parse_mission(data, source)
    except RecursionError:  # a structure this module has not foreseen: still a clean error
        raise MissionError(source, "", "structure nested too deeply to validate") from None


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


def _check_name(m: "_Table", name: str) -> None:
    if ".." in name or "/" in name or "\\" in name or not NAME_PATTERN.fullmatch(name):
        shown = name if len(name) <= 80 else name[:77] + "..."
        raise m.error("name", f"{shown!r} is not a safe file name (it becomes the directory runs/<name>/): use 1 to "
                              "64 of A-Z a-z 0-9 . _ -, starting with a letter or digit, without '..'")


def _parse_mission(data, source: str) -> Mission:
    top = _Table(source, "", data, _TOP_KEYS, "top-level keys")
    for k in ("mission", "vehicle", "controller", "start"):
        if not top.has(k):
            raise MissionError(source, k, f"missing required table [{k}]")

    m = _Table(source, "mission", data["mission"], _MISSION_KEYS)
    name = m.string("name")
    if not name.strip():
        raise m.error("name", "must not be empty")
    _check_name(m, name)
    description = m.string("description", required=False, default="")
    if len(description) > MAX_DESCRIPTION_CHARS:
        raise m.error("description", f"{len(description)} characters, more than {MAX_DESCRIPTION_CHARS}")
    duration = m.number("duration_s", required=True, ge=MIN_DURATION_S, le=MAX_DURATION_S)

    vehicle = _parse_vehicle(_Table(source, "vehicle", data["vehicle"], ("preset",) + _VEHICLE_FIELDS))
    controller = _parse_controller(_Table(source, "controller", data["controller"], _CONTROLLER_KEYS))
    start = _parse_start(_Table(source, "start", data["start"], _START_KEYS))
    trajectory = None
    if "trajectory" in data:
        trajectory = _parse_trajectory(source, data["trajectory"], start, duration, data.get("waypoints"),
                                       vehicle.params(), controller)
    if trajectory is not None and data.get("waypoints") is None:
        # no waypoints: hold the trajectory's start point until it begins
        begin = trajectory.build()
        waypoints = (WaypointSpec(tuple(begin.start_m), begin.yaw_rad, start_s=0.0),)
    else:
        waypoints = _parse_waypoints(source, data.get("waypoints"), start)
    sitl = _parse_sitl(_Table(source, "sitl", data.get("sitl", {}), _SITL_KEYS))
    wind = None
    if "wind" in data:
        wind = _parse_wind(_Table(source, "wind", data["wind"], _WIND_KEYS), start)
        if sitl.wind != "none":
            raise MissionError(source, "sitl.wind", f"{sitl.wind!r} and a [wind] table: one wind at a time (remove "
                               "sitl.wind, or the [wind] table)")
    external = _parse_external_position(_Table(source, "external_position", data.get("external_position", {}),
                                               _EXTERNAL_POSITION_KEYS))

    starts = _direct_starts(waypoints, duration, source)  # timing is checked once, here
    if trajectory is not None and starts[-1] > trajectory.start_s:
        raise MissionError(source, "trajectory.start_s", f"the trajectory starts at t = {trajectory.start_s:g} s, "
                           f"before the last waypoint (t = {starts[-1]:g} s): it is flown after the waypoints")
    if sitl.ideal_actuators and vehicle.params().motor_time_constant_s > 0:
        key = "sitl.ideal_actuators" if "ideal_actuators" in sitl.given else "vehicle.motor_time_constant_s"
        raise MissionError(source, key, "a motor lag (vehicle.motor_time_constant_s > 0) needs saturated "
                           "motors: set sitl.ideal_actuators = false")
    if start.mode == "ground" and "ground" in sitl.given and not sitl.ground:
        raise MissionError(source, "sitl.ground", "start.mode = 'ground' needs the ground plane: "
                           "remove sitl.ground or set it to true")
    return Mission(name=name, duration_s=duration, vehicle=vehicle, controller=controller, start=start,
                   waypoints=waypoints, sitl=sitl, description=description, source=source, trajectory=trajectory, wind=wind,
                   external_position=external)


def _parse_external_position(t: _Table) -> ExternalPositionSpec:
    if not t.data:
        return ExternalPositionSpec()
    # here, not at the top: a mission without the table is checked without pymavlink's import
    from mavquad.link.external_pose import LATENCY_MS_RANGE, NOISE_M_RANGE, RATE_HZ_RANGE, SOURCES

    return ExternalPositionSpec(
        source=t.string("source", choices=SOURCES),
        rate_hz=t.number("rate_hz", default=50.0, ge=RATE_HZ_RANGE[0], le=RATE_HZ_RANGE[1]),
        latency_ms=t.number("latency_ms", default=0.0, ge=LATENCY_MS_RANGE[0], le=LATENCY_MS_RANGE[1]),
        noise_m=t.number("noise_m", default=0.0, ge=NOISE_M_RANGE[0], le=NOISE_M_RANGE[1]),
        seed=t.integer("seed", default=0, minimum=0, maximum=2**31 - 1))


def _parse_vehicle(t: _Table) -> VehicleSpec:
    preset = t.string("preset", choices=tuple(VEHICLE_PRESETS))
    overrides = []
    for k in t.data:
        if k == "preset":
            continue
        lo, hi = PARAM_BOUNDS[k]
        v = t.number(k, le=hi, **({} if k in _STRICT_LOWER else {"ge": lo}))
        if k in _STRICT_LOWER and not v > lo:
            why = " (all four motors at full thrust must lift more than the weight: a vehicle that cannot hover " \
                  "cannot fly)" if k == "thrust_to_weight" else ""
            raise t.error(k, f"must be > {lo:g}, got {v:g}{why}")
        overrides.append((k, v))
    spec = VehicleSpec(preset, tuple(overrides))
    try:
        spec.params()
    except ValueError as exc:  # the parameter object's cross checks (inertia, km / kf): name a key the file set
        named = [k for k, _ in overrides if re.search(rf"\b{re.escape(k)}\b", str(exc))]
        raise MissionError(t.source, f"vehicle.{named[-1]}" if named else "vehicle.preset", str(exc)) from None
    return spec


def _parse_controller(t: _Table) -> ControllerSpec:
    name = t.string("name", choices=tuple(CONTROLLERS))
    entry = CONTROLLERS[name]
    interface = t.string("interface", choices=INTERFACES)
    if interface not in entry.interfaces:
        if interface == "position":
            raise t.error("interface", f"controller {name!r} does not support interface 'position' (the reference "
                                       "sent to the autopilot's own position controller: that is controller "
                                       f"'autopilot'); {name!r} supports: {', '.join(entry.interfaces)}")
        raise t.error("interface", f"controller {name!r} does not support interface {interface!r}; "
                                   f"it supports: {', '.join(entry.interfaces)}")
    rate = t.number("rate_hz", required=True, ge=MIN_RATE_HZ, le=MAX_RATE_HZ)
    freeze = t.number("adaptation_freeze_s", ge=0.0, le=MAX_DURATION_S)
    gains, given = _parse_gains(t, entry)
    return ControllerSpec(name, interface, rate, gains, freeze, given)


def _parse_gains(t: _Table, entry: ControllerEntry):
    cls = entry.gains_type
    if cls is None:
        if t.has("gains"):
            keys = ", ".join(k for k in _CONTROLLER_KEYS if k != "gains")
            raise t.error("gains", f"controller {entry.name!r} has no gains: it flies the autopilot's own position "
                                   "controller, whose gains are the autopilot's parameters (PX4 MPC_*, ArduPilot "
                                   f"PSC_*); valid keys of [controller] for it: {keys}")
        return None, ()
    defaults = cls()
    valid = tuple(f.name for f in fields(cls))
    if not t.has("gains"):
        return defaults, ()
    g = _Table(t.source, "controller.gains", t.data["gains"], valid,
               f"gains of controller {entry.name!r} ({cls.__name__})")
    kw = {}
    one_or_more = {f.name for f in fields(cls) if f.type in ("object", object)}  # a number, or one per element
    bound = {"abs_le": MAX_GAIN_ABS, "hint": " (every gain is bounded to +-1e6)"}
    for k, v in g.data.items():
        default = getattr(defaults, k)
        if isinstance(default, bool):
            kw[k] = g.boolean(k, default)
        elif isinstance(default, str):
            kw[k] = g.string(k)
        elif k in one_or_more and isinstance(v, list):
            if not v:
                raise g.error(k, "expected one number or an array of numbers, got an empty array")
            kw[k] = g.vector(k, len(v), **bound)
        elif isinstance(default, tuple):
            n = len(default)
            if isinstance(v, (list, tuple)):
                kw[k] = g.vector(k, n, **bound)
            else:
                x = _check_number(v, lambda p, k=k: g.error(k, f"{p} (or an array of {n} numbers)"), **bound)
                kw[k] = (x,) * n
        else:
            kw[k] = g.number(k, **bound)
    try:
        gains = cls(**kw)
    except (ValueError, TypeError) as exc:  # the gain dataclass's own checks: name the gain when the message does
        named = [k for k in kw if re.search(rf"\b{re.escape(k)}\b", str(exc))]
        raise MissionError(t.source, f"controller.gains.{named[0]}" if len(named) == 1 else "controller.gains",
                           str(exc)) from None
    return gains, tuple(kw)


def _parse_start(t: _Table) -> StartSpec:
    mode = t.string("mode", choices=START_MODES)
    if mode == "takeoff":
        alt = t.number("altitude_m", required=True, ge=MIN_TAKEOFF_ALTITUDE_M, le=MAX_TAKEOFF_ALTITUDE_M)
    else:
        if t.has("altitude_m"):
            raise t.error("altitude_m", f"only for mode 'takeoff', not {mode!r}")
        alt = None
    return StartSpec(mode, alt)


def _parse_waypoints(source: str, raw, start: StartSpec) -> tuple:
    if raw is None:
        raise MissionError(source, "waypoints", "missing: at least one [[waypoints]] table is required")
    if not isinstance(raw, list):
        raise MissionError(source, "waypoints", f"expected an array of tables ([[waypoints]]), got {_type_name(raw)}")
    if not raw:
        raise MissionError(source, "waypoints", "at least one waypoint is required")
    floor = {"ground": 0.0, "takeoff": -start.altitude_m if start.altitude_m else 0.0}.get(start.mode)
    out = []
    for i, w in enumerate(raw):
        t = _Table(source, f"waypoints[{i}]", w, _WAYPOINT_KEYS)
        pos = t.vector("position_m", 3, abs_le=MAX_COORDINATE_M)
        if floor is not None and pos[2] < floor:
            where = "the ground" if start.mode == "ground" else f"the ground ({start.altitude_m:g} m below the start)"
            raise t.error("position_m", f"z = {pos[2]:g} m is below {where}: z is relative to where "
                                        "offboard control begins, up")
        yaw = t.number("yaw_rad", default=0.0, abs_le=2 * math.pi, hint=" (radians, not degrees; 2 pi = 6.283)")
        hold = t.number("hold_s", ge=0.0, le=MAX_DURATION_S)
        radius = t.number("acceptance_radius_m", default=DEFAULT_ACCEPTANCE_RADIUS_M, gt=0.0, le=MAX_COORDINATE_M)
        start_s = t.number("start_s", ge=0.0, le=MAX_DURATION_S)
        out.append(WaypointSpec(pos, yaw, hold, radius, start_s))
    return tuple(out)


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


def _parse_sitl(t: _Table) -> SitlSpec:
    wind = t.string("wind", required=False, choices=WIND_NAMES, default="none")
    uses_force = wind in ("constant", "gust")
    uses_start = wind in ("case1", "case2", "gust")
    if uses_force:
        force = t.vector("wind_force_N", 3, required=False, abs_le=MAX_WIND_FORCE_N)
        if force is None:
            raise t.error("wind_force_N", f"missing: wind {wind!r} needs wind_force_N = [fx, fy, fz] (N, world ENU)")
    else:
        if t.has("wind_force_N"):
            raise t.error("wind_force_N", f"only for wind 'constant' or 'gust', not {wind!r}")
        force = None
    if not uses_start and t.has("wind_start_s"):
        raise t.error("wind_start_s", f"only for wind 'case1', 'case2' or 'gust', not {wind!r}")
    if wind != "gust" and t.has("gust_duration_s"):
        raise t.error("gust_duration_s", f"only for wind 'gust', not {wind!r}")
    start_s = t.number("wind_start_s", default=0.0, ge=0.0, le=MAX_DURATION_S)
    gust = t.number("gust_duration_s", default=1.0, gt=0.0, le=MAX_DURATION_S)
    noise = NoiseSpec()
    if t.has("noise"):
        n = _Table(t.source, "sitl.noise", t.data["noise"], _NOISE_KEYS)
        noise = NoiseSpec(**{k: n.number(k, default=0.0, ge=0.0, le=MAX_NOISE[k]) for k in _NOISE_KEYS})
    seed = t.integer("seed", 0, 0, MAX_SEED)
    ideal = t.boolean("ideal_actuators", True)
    ground = t.boolean("ground", False)
    integration = t.string("integration", required=False, choices=INTEGRATIONS, default="sampled")
    drift = t.string("estimator_drift", required=False, choices=ESTIMATOR_DRIFT_NAMES, default="none")
    return SitlSpec(wind, force, start_s, gust, noise, seed, ideal, ground, tuple(t.data), integration, drift)


def _parse_trajectory(source: str, raw, start: StartSpec, duration_s: float, waypoints_raw, params: QuadrotorParams,
                      controller: ControllerSpec) -> TrajectorySpec:
    """``[trajectory]``: keys by kind, ranges, timing against the mission, and feasibility: the
    peak tilt the trajectory needs within the controller's and the bridge's tilt limit, its
    peak thrust within the vehicle's, never below the ground."""
    if not isinstance(raw, Mapping):
        raise MissionError(source, "trajectory", f"expected a table ([trajectory]), got {_type_name(raw)}")
    kind = _Table(source, "trajectory", {k: v for k, v in raw.items() if k == "kind"}, ("kind",)).string(
        "kind", choices=TRAJECTORY_KINDS)
    t = _Table(source, "trajectory", raw, _TRAJECTORY_KEYS[kind], f"keys of a {kind!r} trajectory")
    coord = {"abs_le": MAX_COORDINATE_M}
    kw: list = []
    if kind in ("circle", "figure8"):
        kw.append(("centre_m", t.vector("centre_m", 3, **coord)))
        if kind == "circle":
            kw.append(("radius_m", t.number("radius_m", required=True, gt=0.0, le=MAX_COORDINATE_M)))
            kw.append(("phase_rad", t.number("phase_rad", default=0.0, abs_le=2 * math.pi,
                                             hint=" (radians, not degrees; 2 pi = 6.283)")))
        else:
            kw.append(("half_length_m", t.number("half_length_m", required=True, gt=0.0, le=MAX_COORDINATE_M)))
        period = t.number("period_s", required=True, gt=0.0, le=MAX_DURATION_S)
        turns = t.number("turns", default=1.0, gt=0.0, le=1000.0)
        ramp = t.number("ramp_s", default=0.0, ge=0.0, le=MAX_DURATION_S)
        if ramp > turns * period:
            raise t.error("ramp_s", f"{ramp:g} s is longer than the {turns:g} turns of {period:g} s "
                                    f"({turns * period:g} s): the ramp-in and ramp-out would overlap")
        kw += [("period_s", period), ("turns", turns), ("ramp_s", ramp)]
    else:
        pts = t.raw("points_m", True)
        if not isinstance(pts, list) or not 2 <= len(pts) <= MAX_TRAJECTORY_POINTS:
            raise t.error("points_m", f"expected an array of 2 to {MAX_TRAJECTORY_POINTS} points [x, y, z], got "
                                      f"{_type_name(pts)}")
        points = tuple(_Table(source, "trajectory", {f"points_m[{i}]": p}, (f"points_m[{i}]",)).vector(
            f"points_m[{i}]", 3, **coord) for i, p in enumerate(pts))
        times = t.raw("times_s", True)
        if not isinstance(times, list) or len(times) != len(points):
            raise t.error("times_s", f"expected one time per point ({len(points)} numbers), got {_type_name(times)}")
        times_s = tuple(_check_number(v, lambda p, i=i: t.error(f"times_s[{i}]", p), ge=0.0, le=MAX_DURATION_S)
                        for i, v in enumerate(times))
        if times_s[0] != 0.0:
            raise t.error("times_s[0]", f"must be 0 (times count from the trajectory's start_s), got {times_s[0]:g}")
        for i in range(1, len(times_s)):
            if not times_s[i] > times_s[i - 1]:
                raise t.error(f"times_s[{i}]", f"{times_s[i]:g} s is not after times_s[{i - 1}] = {times_s[i - 1]:g} s")
        kw += [("points_m", points), ("times_s", times_s)]
    kw.append(("yaw_rad", t.number("yaw_rad", default=0.0, abs_le=2 * math.pi,
                                   hint=" (radians, not degrees; 2 pi = 6.283)")))
    if waypoints_raw is None:
        start_s = t.number("start_s", default=0.0, ge=0.0, le=MAX_DURATION_S)
    else:
        start_s = t.number("start_s", ge=0.0, le=MAX_DURATION_S)
        if start_s is None:
            raise t.error("start_s", "missing: with [[waypoints]] the trajectory needs start_s, the mission time "
                                     "at which it takes over from the waypoints")
    spec = TrajectorySpec(kind, start_s, tuple(kw))
    try:
        with np.errstate(all="ignore"):
            traj = spec.build()
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise MissionError(source, "trajectory", f"{kind}: {exc}") from None
    end = start_s + traj.duration_s
    if end > duration_s + 1e-9:
        raise t.error("start_s" if start_s else "period_s",
                      f"the {kind} ends at t = {end:g} s ({start_s:g} s + {traj.duration_s:g} s), after the end of "
                      f"the mission (mission.duration_s = {duration_s:g})")
    floor = {"ground": 0.0, "takeoff": -start.altitude_m if start.altitude_m else 0.0}.get(start.mode)
    with np.errstate(all="ignore"):
        demand = peak_demand(traj, params.g_m_s2)
    if not all(math.isfinite(v) for v in demand.values()):
        raise MissionError(source, "trajectory", f"{kind}: the path is not finite (points too close in time?)")
    if floor is not None:
        zmin = float(traj.sample(np.linspace(0.0, traj.duration_s, 2001))[0][:, 2].min())
        if zmin < floor:
            where = "the ground" if start.mode == "ground" else f"the ground ({start.altitude_m:g} m below the start)"
            raise MissionError(source, "trajectory", f"{kind}: z = {zmin:g} m is below {where}: z is relative to "
                               "where offboard control begins, up")
    tilt_limit, whose = BRIDGE_MAX_TILT_DEG, "the bridge's setpoint tilt limit"
    ctl_tilt = getattr(controller.gains, "max_tilt_deg", None)
    if ctl_tilt is not None and ctl_tilt < tilt_limit:
        tilt_limit, whose = ctl_tilt, f"controller {controller.name!r}'s max_tilt_deg"
    if demand["min_vertical_m_s2"] <= 0.0:
        raise MissionError(source, "trajectory", f"{kind}: a downward acceleration of "
                           f"{params.g_m_s2 - demand['min_vertical_m_s2']:.3g} m/s² exceeds gravity: the rotors "
                           "cannot pull down")
    if demand["peak_tilt_deg"] > tilt_limit:
        raise MissionError(source, "trajectory", f"{kind}: peak acceleration {demand['peak_acceleration_m_s2']:.3g} "
                           f"m/s² needs {demand['peak_tilt_deg']:.1f}° tilt, beyond {whose} ({tilt_limit:g}°): "
                           "make it larger, slower (period_s) or ramp in (ramp_s)")
    thrust_N = params.mass_kg * demand["peak_specific_thrust_m_s2"]
    if thrust_N > params.thrust_max_N:
        raise MissionError(source, "trajectory", f"{kind}: peak acceleration {demand['peak_acceleration_m_s2']:.3g} "
                           f"m/s² needs {thrust_N:.3g} N of thrust, beyond the vehicle's {params.thrust_max_N:.3g} N "
                           f"(thrust_to_weight {params.thrust_to_weight:g})")
    return spec


def _parse_wind(t: _Table, start: StartSpec) -> WindSpec:
    """``[wind]``: speed, direction, turbulence (a MIL-F-8785C intensity or W20 itself), and the
    built-in simulator's drag area, height, seed and clock start."""
    speed = t.number("speed_m_s", required=True, ge=0.0, le=MAX_WIND_SPEED_M_S)
    from_deg = t.number("from_deg", default=0.0, ge=0.0, le=360.0,
                        hint=" (compass degrees the wind blows from: 0 north, 90 east)")
    if t.has("turbulence") and t.has("turbulence_w20_m_s"):
        raise t.error("turbulence_w20_m_s", "give turbulence (an intensity) or turbulence_w20_m_s, not both")
    if t.has("turbulence_w20_m_s"):
        turbulence, w20 = "custom", t.number("turbulence_w20_m_s", ge=0.0, le=MAX_WIND_SPEED_M_S)
    else:
        turbulence = t.string("turbulence", required=False, choices=tuple(TURBULENCE_W20_M_S), default="none")
        w20 = TURBULENCE_W20_M_S[turbulence]
    if w20 > 0 and not speed > 0:
        raise t.error("speed_m_s", "turbulence needs a mean wind to carry it past the vehicle: speed_m_s > 0")
    default_h = start.altitude_m if start.altitude_m is not None else 2.5
    height = t.number("height_m", default=default_h, gt=0.0, le=MAX_COORDINATE_M)
    drag = t.number("drag_area_m2", default=0.05, ge=0.0, le=10.0)
    seed = t.integer("seed", 0, 0, MAX_SEED)
    start_s = t.number("start_s", default=0.0, ge=0.0, le=MAX_DURATION_S)
    return WindSpec(speed, from_deg, turbulence, w20, height, drag, seed, start_s)
