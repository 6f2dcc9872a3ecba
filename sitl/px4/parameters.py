"""The SITL's parameters: PX4 names, PX4 types, and the PX4 parameter-protocol encoding.

Every parameter here changes behaviour when set (the autopilot and the flight-control core
read them at each update). Names, types and units are PX4's; defaults are PX4's except the
flight-control gains, which are tuned for the thesis vehicle as a PX4 airframe file would
(see ``sitl/px4/mc_pos_control.py``).

PX4 sends int32 parameters *byte-wise* (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``):
the int's four bytes are reinterpreted as the float ``param_value`` of PARAM_VALUE and
PARAM_SET. ``encode``/``decode`` are the one place that does this.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from mavquad.link.param_encoding import int32_to_wire, wire_to_int32

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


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
    ParamDef("MAV_TYPE", 2, "int", "MAVLink vehicle type (2 = quadrotor)", 0, 30),
    ParamDef("MAV_FWDEXTSP", 1, "int", "Forward external setpoint messages to the controllers", 0, 1),
    ParamDef("SYS_AUTOSTART", 4001, "int", "Airframe (4001 = generic quadcopter)", 0, 9999999),
    ParamDef("BAT1_N_CELLS", 4, "int", "Number of battery cells", 1, 16),
    ParamDef("BAT1_CAPACITY", 5000.0, "float", "Battery capacity [mAh]", 0.0, 100000.0),
)


def encode(kind: str, value: float) -> float:
    """Value -> the float that goes in ``param_value`` (int32 byte-wise, as PX4)."""
    if kind == "int":
        return int32_to_wire(value)
    return float(value)


def decode(mav_type: int, wire_value: float) -> float:
    """``param_value`` of PARAM_SET with ``param_type`` -> the value (int32 byte-wise)."""
    if mav_type in (MAV_PARAM_TYPE_INT32, 1, 2, 3, 4, 5):  # the int types are all sent byte-wise
        raw = struct.pack("<f", wire_value)
        n = wire_to_int32(wire_value)
        if mav_type in (1, 2):  # uint8 / int8 in the low byte
            n = raw[0] if mav_type == 1 else struct.unpack("<b", raw[:1])[0]
        elif mav_type in (3, 4):
            n = struct.unpack("<H" if mav_type == 3 else "<h", raw[:2])[0]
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
    """The SITL's parameter set: autopilot parameters plus the flight-control core's."""
    from sitl.px4.mc_pos_control import CONTROL_PARAMS

    defs = list(AUTOPILOT_PARAMS)
    names = {d.name for d in defs}
    for name, (default, kind, description) in CONTROL_PARAMS.items():
        if name not in names:
            lo, hi = CONTROL_PARAM_RANGES.get(name, (0.0 if default >= 0 else -math.inf, math.inf))
            defs.append(ParamDef(name, default, kind, description, lo, hi))
    defs.extend(extra_defs)
    return ParamStore(defs)
