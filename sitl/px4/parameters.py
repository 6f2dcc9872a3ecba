"""The SITL's parameters: PX4 names, PX4 types, and the PX4 parameter-protocol encoding.

As PX4's ``src/lib/parameters``: every parameter the emulated modules read is defined here
(:data:`AUTOPILOT_PARAMS` for commander, navigator and mavlink; :data:`CONTROL_PARAMS` for
mc_pos_control, mc_att_control, mc_rate_control, control_allocator and land_detector), and
:class:`ParamStore` holds the values. Every parameter here changes behaviour when set (the
modules read them at each update). Names, types and units are PX4's; defaults are PX4's
except the flight-control gains, which are tuned for the thesis vehicle as a PX4 airframe file
would (see the comment above :data:`CONTROL_PARAMS`).

PX4 sends int32 parameters *byte-wise* (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``):
the int's four bytes are reinterpreted as the float ``param_value`` of PARAM_VALUE and
PARAM_SET. ``encode``/``decode`` are the one place that does this.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Mapping

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavquad.link.param_encoding import int32_to_wire, wire_to_int32

MAV_PARAM_TYPE_INT32 = mavlink.MAV_PARAM_TYPE_INT32
MAV_PARAM_TYPE_REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
#: the integer types PX4 sends byte-wise in the float ``param_value`` (8, 16 and 32 bits)
_BYTEWISE_INT_TYPES = (MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8,
                       mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT32)


@dataclass(frozen=True)
class ParamDef:
    name: str
    default: float
    kind: str  # "float" or "int"
    description: str
    min: float = -math.inf
    max: float = math.inf

    @property
    def mav_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.kind == "int" else MAV_PARAM_TYPE_REAL32


#: Autopilot parameters that are not flight-control gains (PX4 defaults, commander_params.yaml,
#: navigator and mavlink modules).
AUTOPILOT_PARAMS = (
    ParamDef("COM_OF_LOSS_T", 1.0, "float", "Time-out for detecting offboard signal loss [s]", 0.0, 60.0),
    ParamDef("COM_OBL_RC_ACT", 0, "int",
             "Offboard loss action: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold, "
             "6 Terminate, 7 Disarm (without RC: 0 descends in POSCTL as PX4 does, 1-2 hold)", 0, 7),
    ParamDef("COM_DISARM_LAND", 2.0, "float", "Time-out for auto disarm after landing [s] (<=0 off)", -1.0, 20.0),
    ParamDef("COM_DISARM_PRFLT", 10.0, "float", "Time-out for auto disarm if not taking off [s] (<=0 off)",
             -1.0, 20.0),
    ParamDef("COM_RC_LOSS_T", 0.5, "float", "Manual control (MANUAL_CONTROL) loss time-out [s]", 0.0, 35.0),
    ParamDef("COM_ARM_WO_GPS", 1, "int", "Allow arming without GPS (unused: the SITL has GPS)", 0, 2),
    ParamDef("MIS_TAKEOFF_ALT", 2.5, "float", "Take-off altitude above home [m]", 0.0, 1000.0),
    ParamDef("RTL_RETURN_ALT", 60.0, "float", "Return mode return altitude above home [m]", 0.0, 1000.0),
    ParamDef("RTL_DESCEND_ALT", 30.0, "float", "Return mode loiter altitude before landing [m]", 2.0, 1000.0),
    ParamDef("RTL_LAND_DELAY", 0.0, "float", "Return mode delay before landing [s] (<0: hover)", -1.0, 300.0),
    ParamDef("MPC_VEL_MANUAL", 10.0, "float", "Horizontal speed at full stick in Position mode [m/s]", 3.0, 20.0),
    ParamDef("MPC_XY_CRUISE", 5.0, "float", "Horizontal speed in auto modes [m/s]", 3.0, 20.0),
    ParamDef("MAV_SYS_ID", 1, "int", "MAVLink system ID (read at start)", 1, 250),
    ParamDef("MAV_COMP_ID", 1, "int", "MAVLink component ID (read at start)", 1, 250),
    ParamDef("MAV_TYPE", mavlink.MAV_TYPE_QUADROTOR, "int", "MAVLink vehicle type (2 = quadrotor)", 0, 30),
    ParamDef("MAV_FWDEXTSP", 1, "int", "Forward external setpoint messages to the controllers", 0, 1),
    ParamDef("SYS_AUTOSTART", 4001, "int", "Airframe (4001 = generic quadcopter)", 0, 9999999),
    ParamDef("BAT1_N_CELLS", 4, "int", "Number of battery cells", 1, 16),
    ParamDef("BAT1_CAPACITY", 5000.0, "float", "Battery capacity [mAh]", 0.0, 100000.0),
    # EKF2's external vision (ekf2 module.yaml, v1.15.2 SIH defaults as read from a real boot): the
    # estimate follows the ODOMETRY poses only when they select vision (sitl.vehicle.SitlVehicle.vision_pose)
    ParamDef("EKF2_EV_CTRL", 15, "int", "External vision aiding: bit 0 horizontal position, 1 vertical position, "
             "2 velocity, 3 yaw", 0, 15),
    ParamDef("EKF2_HGT_REF", 1, "int", "Height reference: 0 baro, 1 GNSS, 2 range, 3 vision", 0, 3),
    ParamDef("EKF2_GPS_CTRL", 7, "int", "GNSS aiding: bit 0 lon/lat, 1 altitude, 2 3D velocity, 3 dual antenna "
             "heading", 0, 15),
    ParamDef("EKF2_BARO_CTRL", 1, "int", "Barometric height fusion: 0 off, 1 on", 0, 1),
    ParamDef("EKF2_EVP_NOISE", 0.1, "float", "Vision position noise floor [m] (PX4's minimum 0.01)", 0.0, 10.0),
    ParamDef("EKF2_EV_DELAY", 0.0, "float", "Vision measurement delay relative to the IMU [ms]", 0.0, 300.0),
)


# ---------------------------------------------------------------------------------------------
# Flight-control parameters (the modules' module.yaml, with this airframe's defaults)
# ---------------------------------------------------------------------------------------------
#
# How the defaults were chosen (thesis vehicle: m = 1.08 kg, Ixx = Iyy = 0.0311, Izz = 0.0622
# kg m^2, arm l = 0.12 m, thrust/weight 2, so F_max = 5.30 N per motor, c = km/kf = 0.0245 m):
#
# * Torque normalization (ControlAllocator): 1 on roll/pitch = l * F_max = 0.636 N m, which
#   gives only 0.636 / 0.0311 = 20.4 rad/s^2 of angular acceleration; 1 on yaw = 2 c F_max =
#   0.260 N m, i.e. 4.18 rad/s^2. A typical PX4 frame has several times more authority per unit
#   of normalized torque, so PX4's stock rate gains (MC_ROLLRATE_P 0.15) would give a rate loop
#   crossover of ~3 rad/s here. The rate P gains are scaled so that the loop crossover
#   (P * authority) is ~25 rad/s on roll/pitch (1.2 * 20.4) and ~12 rad/s on yaw (3.0 * 4.18),
#   below the 50 rad/s motor pole (tau = 20 ms) and the 250 Hz loop delay; then P, I, D were
#   refined in closed loop on the physics (rate step: 5 % settling ~0.1 s, ~3 % overshoot; the
#   roll loop stays stable up to P = 4, i.e. > 10 dB gain margin).
# * Attitude P gains are PX4's defaults (6.5 roll/pitch, 2.8 yaw), about 1/4 of the rate-loop
#   crossover; rate limits keep PX4's values on roll/pitch and are reduced on yaw (90 deg/s) to
#   what the 4 rad/s^2 of yaw authority can stop in ~0.4 s.
# * Position/velocity gains are PX4's defaults (MPC_*) except MPC_XY_VEL_P_ACC 2.5 (PX4 1.8,
#   range 1.2..5): the loops are in accelerations (hover-thrust scaled), so they are vehicle
#   independent as long as the attitude loop is fast enough; 2.5 takes the 1 m step overshoot
#   from 13 % to 4 %. MPC_THR_HOVER = 1 / thrust_to_weight = 0.5.
# * Land detector: PX4's defaults.
#
# The closed-loop step responses these give are measured in tests/test_px4_control.py.

CONTROL_PARAMS: dict[str, tuple[float, str, str]] = {
    # --- mc_rate_control (torque normalized: 1 = l*F_max on roll/pitch, 2*c*F_max on yaw) ---
    "MC_ROLLRATE_P": (1.2, "float", "Roll rate P gain [1/(rad/s)]; ~25 rad/s loop crossover on the "
                      "thesis vehicle (20.4 rad/s^2 per unit torque), PX4 stock 0.15 is for stronger frames"),
    "MC_ROLLRATE_I": (0.6, "float", "Roll rate I gain [1/rad]"),
    "MC_ROLLRATE_D": (0.01, "float", "Roll rate D gain [1/(rad/s^2)], on the measured angular acceleration"),
    "MC_ROLLRATE_K": (1.0, "float", "Roll rate controller gain: scales P, I and D"),
    "MC_ROLLRATE_FF": (0.0, "float", "Roll rate feed-forward [1/(rad/s)]"),
    "MC_RR_INT_LIM": (0.3, "float", "Roll rate integrator limit (normalized torque)"),
    "MC_PITCHRATE_P": (1.2, "float", "Pitch rate P gain [1/(rad/s)] (Iyy = Ixx: same as roll)"),
    "MC_PITCHRATE_I": (0.6, "float", "Pitch rate I gain [1/rad]"),
    "MC_PITCHRATE_D": (0.01, "float", "Pitch rate D gain [1/(rad/s^2)], on the measured angular acceleration"),
    "MC_PITCHRATE_K": (1.0, "float", "Pitch rate controller gain: scales P, I and D"),
    "MC_PITCHRATE_FF": (0.0, "float", "Pitch rate feed-forward [1/(rad/s)]"),
    "MC_PR_INT_LIM": (0.3, "float", "Pitch rate integrator limit (normalized torque)"),
    "MC_YAWRATE_P": (3.0, "float", "Yaw rate P gain [1/(rad/s)]; ~12 rad/s crossover (4.18 rad/s^2 per unit)"),
    "MC_YAWRATE_I": (0.5, "float", "Yaw rate I gain [1/rad]"),
    "MC_YAWRATE_D": (0.0, "float", "Yaw rate D gain [1/(rad/s^2)]"),
    "MC_YAWRATE_K": (1.0, "float", "Yaw rate controller gain: scales P, I and D"),
    "MC_YAWRATE_FF": (0.0, "float", "Yaw rate feed-forward [1/(rad/s)]"),
    "MC_YR_INT_LIM": (0.3, "float", "Yaw rate integrator limit (normalized torque)"),
    "IMU_DGYRO_CUTOFF": (30.0, "float", "Low-pass cutoff of the angular acceleration for the rate D term [Hz]"),
    # --- mc_att_control ---
    "MC_ROLL_P": (6.5, "float", "Roll P gain [(rad/s)/rad] (PX4 default; ~1/3 of the rate-loop crossover)"),
    "MC_PITCH_P": (6.5, "float", "Pitch P gain [(rad/s)/rad] (PX4 default)"),
    "MC_YAW_P": (2.8, "float", "Yaw P gain [(rad/s)/rad] (PX4 default)"),
    "MC_YAW_WEIGHT": (0.4, "float", "Yaw weight: priority of yaw against roll/pitch in the attitude error (0..1)"),
    "MC_ROLLRATE_MAX": (220.0, "float", "Max roll rate setpoint [deg/s]"),
    "MC_PITCHRATE_MAX": (220.0, "float", "Max pitch rate setpoint [deg/s]"),
    "MC_YAWRATE_MAX": (90.0, "float", "Max yaw rate setpoint [deg/s]; 4.18 rad/s^2 of yaw authority stops "
                       "1.6 rad/s in ~0.4 s (PX4 200)"),
    # --- control allocator ---
    "MC_AIRMODE": (1, "int", "Air-mode: 0 off (collective only reduced to keep roll/pitch, else roll/pitch "
                   "reduced), 1 roll/pitch (collective shifted up or down to keep roll/pitch)"),
    # --- mc_pos_control ---
    "MPC_XY_P": (0.95, "float", "Horizontal position P gain [1/s] (PX4 default)"),
    "MPC_Z_P": (1.0, "float", "Vertical position P gain [1/s] (PX4 default)"),
    "MPC_XY_VEL_P_ACC": (2.5, "float", "Horizontal velocity P gain [(m/s^2)/(m/s)] (PX4 1.8; 2.5 cuts the "
                         "position-step overshoot to ~4 % on the thesis vehicle)"),
    "MPC_XY_VEL_I_ACC": (0.4, "float", "Horizontal velocity I gain [(m/s^2)/m] (PX4 default)"),
    "MPC_XY_VEL_D_ACC": (0.2, "float", "Horizontal velocity D gain [(m/s^2)/(m/s^2)] (PX4 default)"),
    "MPC_Z_VEL_P_ACC": (4.0, "float", "Vertical velocity P gain [(m/s^2)/(m/s)] (PX4 default)"),
    "MPC_Z_VEL_I_ACC": (2.0, "float", "Vertical velocity I gain [(m/s^2)/m] (PX4 default)"),
    "MPC_Z_VEL_D_ACC": (0.0, "float", "Vertical velocity D gain [(m/s^2)/(m/s^2)] (PX4 default)"),
    "MPC_VELD_LP": (5.0, "float", "Low-pass cutoff of the numerical velocity derivative (D term) [Hz]"),
    "MPC_XY_VEL_MAX": (12.0, "float", "Maximum horizontal velocity [m/s] (PX4 default)"),
    "MPC_Z_VEL_MAX_UP": (3.0, "float", "Maximum ascent velocity [m/s] (PX4 default)"),
    "MPC_Z_VEL_MAX_DN": (1.5, "float", "Maximum descent velocity [m/s] (PX4 default)"),
    "MPC_TILTMAX_AIR": (45.0, "float", "Maximum tilt angle in air [deg] (PX4 default)"),
    "MPC_THR_HOVER": (0.5, "float", "Hover thrust (normalized): 1/thrust_to_weight = 0.5 for the thesis vehicle"),
    "MPC_THR_MIN": (0.12, "float", "Minimum collective thrust in flight (normalized) (PX4 default)"),
    "MPC_THR_MAX": (1.0, "float", "Maximum collective thrust (normalized) (PX4 default)"),
    "MPC_THR_XY_MARG": (0.3, "float", "Horizontal thrust margin kept when prioritizing vertical thrust (PX4 default)"),
    "MPC_LAND_SPEED": (0.7, "float", "Landing descent speed [m/s] (PX4 default; read by the flight-task layer)"),
    "MPC_TKO_SPEED": (1.5, "float", "Take-off climb speed [m/s] (PX4 default; read by the flight-task layer)"),
    # --- land_detector ---
    "LNDMC_Z_VEL_MAX": (0.25, "float", "Vertical velocity threshold to detect landing [m/s] (PX4 default)"),
    "LNDMC_XY_VEL_MAX": (1.5, "float", "Maximum horizontal velocity in the landed state [m/s] (PX4 default)"),
    "LNDMC_ROT_MAX": (20.0, "float", "Maximum roll/pitch rotation rate in the landed state [deg/s] (PX4 default)"),
    "LNDMC_TRIG_TIME": (1.0, "float", "Land detector trigger time [s] (PX4 default)"),
}


def default_params() -> dict[str, float]:
    """A plain ``{name: default}`` dict of :data:`CONTROL_PARAMS` (tests, stand-alone use)."""
    return {name: float(v[0]) for name, v in CONTROL_PARAMS.items()}


def encode(kind: str, value: float) -> float:
    """Value -> the float that goes in ``param_value`` (int32 byte-wise, as PX4)."""
    if kind == "int":
        return int32_to_wire(value)
    return float(value)


def decode(mav_type: int, wire_value: float) -> float:
    """``param_value`` of PARAM_SET with ``param_type`` -> the value (int32 byte-wise)."""
    if mav_type in _BYTEWISE_INT_TYPES:  # the int types are all sent byte-wise
        raw = struct.pack("<f", wire_value)
        n = wire_to_int32(wire_value)
        if mav_type in (mavlink.MAV_PARAM_TYPE_UINT8, mavlink.MAV_PARAM_TYPE_INT8):  # in the low byte
            n = raw[0] if mav_type == mavlink.MAV_PARAM_TYPE_UINT8 else struct.unpack("<b", raw[:1])[0]
        elif mav_type in (mavlink.MAV_PARAM_TYPE_UINT16, mavlink.MAV_PARAM_TYPE_INT16):
            n = struct.unpack("<H" if mav_type == mavlink.MAV_PARAM_TYPE_UINT16 else "<h", raw[:2])[0]
        return float(n)
    return float(wire_value)


class ParamStore(dict):
    """Name -> current value (floats; ints stored as integral floats), with the definitions.

    A plain ``dict`` underneath (the flight-control core reads ``params["MC_ROLL_P"]`` at
    each update, tens of thousands of times per simulated second, so lookups must be C
    speed), but only :meth:`set` changes values: it validates type and range. Indexes are
    the alphabetical order of the names, as PX4's. ``version`` counts the changes, so that a
    controller may cache the values it reads until the next change.
    """

    def __init__(self, defs) -> None:
        self._defs = {d.name: d for d in sorted(defs, key=lambda d: d.name)}
        self._names = list(self._defs)
        self._index = {n: i for i, n in enumerate(self._names)}
        super().__init__((n, float(d.default)) for n, d in self._defs.items())
        self.version = 0

    def __setitem__(self, name, value):
        raise TypeError("use ParamStore.set(name, value): it validates the value")

    def definition(self, name: str) -> ParamDef:
        return self._defs[name]

    def index(self, name: str) -> int:
        return self._index[name]

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def set(self, name: str, value: float) -> str | None:
        """Set a parameter. Returns None on success, else why it was refused (value kept)."""
        d = self._defs.get(name)
        if d is None:
            return f"unknown parameter {name!r}"
        try:
            v = float(value)
        except (TypeError, ValueError):
            return f"{name}: not a number"
        if not math.isfinite(v):
            return f"{name}: value must be finite"
        if d.kind == "int":
            if v != int(v):
                return f"{name}: integer parameter, got {v}"
        if not d.min <= v <= d.max:
            return f"{name}: {v:g} outside [{d.min:g}, {d.max:g}]"
        dict.__setitem__(self, name, v)
        self.version += 1
        return None

    def wire_value(self, name: str) -> float:
        d = self._defs[name]
        return encode(d.kind, self[name])


#: Ranges of flight-control parameters from PX4's parameter metadata, where a value outside
#: would break the controller (the rest only need to be >= 0).
CONTROL_PARAM_RANGES = {
    "MC_AIRMODE": (0, 2), "MC_YAW_WEIGHT": (0.0, 1.0), "MPC_THR_HOVER": (0.1, 0.8), "MPC_THR_MIN": (0.05, 0.5),
    "MPC_THR_MAX": (0.0, 1.0), "MPC_TILTMAX_AIR": (20.0, 89.0), "MPC_THR_XY_MARG": (0.0, 0.5),
}


def default_store(extra_defs=()) -> ParamStore:
    """The SITL's parameter set: autopilot parameters plus the flight-control modules'."""
    defs = list(AUTOPILOT_PARAMS)
    names = {d.name for d in defs}
    for name, (default, kind, description) in CONTROL_PARAMS.items():
        if name not in names:
            lo, hi = CONTROL_PARAM_RANGES.get(name, (0.0 if default >= 0 else -math.inf, math.inf))
            defs.append(ParamDef(name, default, kind, description, lo, hi))
    defs.extend(extra_defs)
    return ParamStore(defs)


class ParamVector:
    """Some parameters' values as a float array, in a fixed order, for the compiled kernels.

    Reading ~25 names from the mapping at every control step costs more than the control
    law, so a :class:`sitl.px4.parameters.ParamStore` (which counts its changes in ``version``) is
    read again only after a PARAM_SET; a plain mapping is read at every call, so a change
    made to it directly still takes effect at the next step. ``tail``: constants appended.
    """

    __slots__ = ("_params", "_names", "_tail", "_version", "_values", "_counted")

    def __init__(self, params: Mapping[str, float], names, tail=()) -> None:
        self._params = params
        self._names = tuple(names)
        self._tail = tuple(float(v) for v in tail)
        self._counted = isinstance(getattr(params, "version", None), int)
        self._version = None
        self._values = None

    def values(self) -> np.ndarray:
        p = self._params
        if self._counted:
            if p.version == self._version:
                return self._values
            self._version = p.version
        self._values = np.array([p[n] for n in self._names] + list(self._tail), dtype=np.float64)
        return self._values
