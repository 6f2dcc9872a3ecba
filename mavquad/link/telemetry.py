"""Telemetry: the one place MAVLink messages from the vehicle are decoded into numbers.

``VehicleTelemetry.update(msg)`` keeps the latest of each quantity in MAVLink's frames
(LOCAL_NED, body FRD); ``state()`` gives the controllers' ``State`` in the thesis frame
(ENU / FLU) through ``mavquad.frames``, with the linear acceleration from HIGHRES_IMU's
specific force when the vehicle sends it.

Bad telemetry is named as such, here, once: a message whose fields are non-finite or out of
physical range (``_BOUNDS``) is dropped and counted in ``dropped`` (by message type), never
half-applied; the bridge then sees a state that stops updating and says "non-finite telemetry".
ODOMETRY is read per its frame_id / child_frame_id (MAVLink's MAV_FRAME): pose in LOCAL_NED,
velocity in LOCAL_NED (PX4 v1.15) or BODY_FRD; any other frame pair is ignored with one warning.

A simulator's ground truth — PX4 SIH's HIL_STATE_QUATERNION, ArduPilot SITL's SIM_STATE, the
built-in SITL's HIL_STATE_QUATERNION — is decoded into ``truth`` (a :class:`Truth`), never into
the state a controller sees: it is what the flight is judged on, not what it is flown on.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

from pymavlink.dialects.v20 import common as mavlink
from mavquad.control.types import State
from mavquad.link.param_encoding import wire_to_int32
from mavquad.frames import (ned_from_geodetic, body_frd_to_flu, body_rates_frd_to_flu, euler_from_quaternion, position_ned_to_enu,
                            quaternion_ned_frd_to_enu_flu, quaternion_normalize, quaternion_rotate,
                            velocity_ned_to_enu)
from mavquad.vehicle import motor_force_from_pwm

G_M_S2 = 9.80665
#: Angular acceleration is estimated by differencing the body rates and low-passing the result
#: (first order, this cut-off), as PX4 derives its own rate derivative (IMU_DGYRO_CUTOFF, 30 Hz).
ANGULAR_ACCEL_CUTOFF_HZ = 30.0
_ANGULAR_ACCEL_TAU_S = 1.0 / (2.0 * math.pi * ANGULAR_ACCEL_CUTOFF_HZ)
MAV_AUTOPILOT_PX4 = mavlink.MAV_AUTOPILOT_PX4
MAV_AUTOPILOT_ARDUPILOTMEGA = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_FRAME_LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED
MAV_FRAME_BODY_FRD = mavlink.MAV_FRAME_BODY_FRD

log = logging.getLogger("mavquad.telemetry")

#: Plausibility bounds of what a multirotor's autopilot reports; beyond them a field is corrupt.
POSITION_BOUND_M = 1e6
VELOCITY_BOUND_M_S = 1e3
RATE_BOUND_RAD_S = 100.0  # PX4's and ArduPilot's gyros saturate near 35 rad/s (2000 deg/s)
ACCEL_BOUND_M_S2 = 2e3


class Truth(NamedTuple):
    """One ground-truth sample of a simulator (MAVLink frames: LOCAL NED, body FRD).

    ``position_ned_m`` is about ``VehicleTelemetry.truth_origin`` (the first truth sample's
    latitude, longitude and altitude, fixed for the link's life; PX4's azimuthal equidistant
    projection, ``frames.ned_from_geodetic``), so it is a local frame of its own: compare it with
    the estimate by differences since a common instant (the start of offboard control), not
    absolutely. ``time_boot_ms`` is the vehicle's clock (HIL_STATE_QUATERNION.time_usec; SIM_STATE
    has no time field: the vehicle time of the telemetry last received)."""

    time_boot_ms: float
    position_ned_m: tuple
    velocity_ned_m_s: tuple
    q_ned_frd: tuple
    rates_frd: Optional[tuple]
    lat_deg: float
    lon_deg: float
    alt_m: float
    source: str  # the message it came from


_new_tuple = tuple.__new__  # a State with another time: the NamedTuple's fields, without its __new__


def _finite(*values) -> bool:
    # one subtraction for the lot: any NaN or inf makes the sum's difference with itself NaN
    s = sum(values)
    return s - s == 0.0


@dataclass
class VehicleTelemetry:
    """Latest values from the autopilot (component 1 of ``system_id``), MAVLink frames."""

    system_id: Optional[int] = None
    autopilot: Optional[int] = None  # HEARTBEAT.autopilot: 12 PX4, 3 ArduPilot
    vehicle_type: Optional[int] = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    landed_state: int = 0
    time_boot_ms: int = 0
    odometry_time_us: int = 0  # lockstep: the step's last message is ODOMETRY at the new time
    state_time_us: int = 0  # the vehicle time of the last ODOMETRY that was valid
    position_ned: Optional[tuple] = None
    velocity_ned: Optional[tuple] = None
    q_ned_frd: Optional[tuple] = None
    rates_frd: Optional[tuple] = None
    specific_force_frd: Optional[tuple] = None
    angular_accel_frd: Optional[tuple] = None  # estimated, see ANGULAR_ACCEL_CUTOFF_HZ
    servo_raw_us: Optional[tuple] = None  # SERVO_OUTPUT_RAW outputs 1-4 (the motors) [µs PWM]
    _forces_cache: Optional[tuple] = None
    _state_cache: Optional[tuple] = None
    _rates_t_s: Optional[float] = None
    home: Optional[tuple] = None  # (lat_deg, lon_deg, alt_m)
    home_count: int = 0  # HOME_POSITION messages taken (a fresh one after arming: PX4 resets home then)
    home_local_ned: Optional[tuple] = None  # HOME_POSITION x, y, z: home in the local frame [m]
    _global_position_msg: object = None  # the last GLOBAL_POSITION_INT, as received: see relative_alt_m
    relative_alt_wall_s: float = -math.inf
    attitude_target_thrust: Optional[float] = None  # ATTITUDE_TARGET.thrust: what the autopilot commands
    attitude_target_samples: int = 0
    estimator_flags: Optional[int] = None  # ESTIMATOR_STATUS.flags (ESTIMATOR_STATUS_FLAGS)
    #: SYS_STATUS's MAV_SYS_STATUS_PREARM_CHECK health bit (MAVSDK's ``health.is_armable``): the
    #: autopilot's own "I would arm now" (PX4 v1.15.2 and ArduCopter 4.7 set it; PX4 in health
    #: alone, not in present); None before the first SYS_STATUS
    prearm_ok: Optional[bool] = None
    counts: dict = field(default_factory=dict)  # message type -> messages received from the vehicle
    dropped: dict = field(default_factory=dict)  # message type -> messages dropped as non-finite/out of range
    _warned_frames: set = field(default_factory=set)
    statustexts: list = field(default_factory=list)
    _text_id: int = 0
    acks: dict = field(default_factory=dict)  # command -> (result, time)
    params: dict = field(default_factory=dict)  # name -> (wire value, MAV_PARAM_TYPE) from PARAM_VALUE
    #: the latest simulator ground-truth sample (HIL_STATE_QUATERNION / SIM_STATE), None if none came
    truth: Optional[Truth] = None
    truth_origin: Optional[tuple] = None  # (lat_deg, lon_deg, alt_m) that Truth.position_ned_m is about
    heartbeats: int = 0
    last_heartbeat_wall_s: float = -math.inf
    last_state_wall_s: float = -math.inf

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def update(self, msg, wall_s: float = 0.0) -> None:
        """Take one received message (anything not from the autopilot is ignored)."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type == mavlink.MAV_TYPE_GCS:
                return  # a GCS or another companion, not the vehicle
            if self.system_id is None:
                self.system_id = msg.get_srcSystem()
            if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
                return
            self.autopilot, self.vehicle_type = msg.autopilot, msg.type
            self.base_mode, self.custom_mode, self.system_status = msg.base_mode, msg.custom_mode, msg.system_status
            self.heartbeats += 1
            self.last_heartbeat_wall_s = wall_s
            return
        if self.system_id is not None and msg.get_srcSystem() != self.system_id:
            return
        counts = self.counts
        counts[mtype] = counts.get(mtype, 0) + 1
        handler = _DECODERS.get(mtype)
        if handler is not None:
            handler(self, msg, wall_s)

    def _drop(self, mtype: str) -> None:
        self.dropped[mtype] = self.dropped.get(mtype, 0) + 1

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    def _odometry(self, msg, wall_s):
        child = msg.child_frame_id
        if msg.frame_id != MAV_FRAME_LOCAL_NED or child not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD):
            pair = (msg.frame_id, child)
            if pair not in self._warned_frames:
                self._warned_frames.add(pair)
                log.warning("ignoring ODOMETRY with frame_id %d, child_frame_id %d (read: LOCAL_NED pose with "
                            "LOCAL_NED or BODY_FRD velocity)", *pair)
            return
        # lockstep: the step's last message is ODOMETRY at the new time, usable or not
        self.odometry_time_us = msg.time_usec
        self.time_boot_ms = msg.time_usec // 1000
        x, y, z, vx, vy, vz = msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz
        p, q_, r = msg.rollspeed, msg.pitchspeed, msg.yawspeed
        if not (_finite(x, y, z, vx, vy, vz, p, q_, r) and abs(x) + abs(y) + abs(z) < POSITION_BOUND_M
                and abs(vx) + abs(vy) + abs(vz) < VELOCITY_BOUND_M_S and abs(p) + abs(q_) + abs(r) < RATE_BOUND_RAD_S):
            self._drop("ODOMETRY")
            return
        q = quaternion_normalize(*msg.q)
        if q is None:
            self._drop("ODOMETRY")
            return
        self.position_ned = (x, y, z)
        self.q_ned_frd = q
        self.velocity_ned = (vx, vy, vz) if child == MAV_FRAME_LOCAL_NED else quaternion_rotate(*q, vx, vy, vz)
        self._new_rates((p, q_, r), msg.time_usec * 1e-6)
        self.state_time_us = msg.time_usec
        self.last_state_wall_s = wall_s

    def _local_position(self, msg, wall_s):
        if not (_finite(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
                and abs(msg.x) + abs(msg.y) + abs(msg.z) < POSITION_BOUND_M
                and abs(msg.vx) + abs(msg.vy) + abs(msg.vz) < VELOCITY_BOUND_M_S):
            self._drop("LOCAL_POSITION_NED")
            return
        self.position_ned = (msg.x, msg.y, msg.z)
        self.velocity_ned = (msg.vx, msg.vy, msg.vz)
        self.time_boot_ms = msg.time_boot_ms
        self.last_state_wall_s = wall_s

    def _attitude_quaternion(self, msg, wall_s):
        p, q_, r = msg.rollspeed, msg.pitchspeed, msg.yawspeed
        q = quaternion_normalize(msg.q1, msg.q2, msg.q3, msg.q4)
        if q is None or not (_finite(p, q_, r) and abs(p) + abs(q_) + abs(r) < RATE_BOUND_RAD_S):
            self._drop("ATTITUDE_QUATERNION")
            return
        self.q_ned_frd = q
        self._new_rates((p, q_, r), msg.time_boot_ms * 1e-3)

    def _new_rates(self, rates: tuple, t_s: float) -> None:
        """Body rates at the vehicle's time ``t_s``; updates the angular-acceleration estimate."""
        prev, t_prev = self.rates_frd, self._rates_t_s
        self.rates_frd = rates
        if prev is None or t_prev is None or not t_s > t_prev:
            if t_prev is None or t_s > t_prev:
                self._rates_t_s = t_s
            return
        dt = t_s - t_prev
        self._rates_t_s = t_s
        r0, r1, r2 = (rates[0] - prev[0]) / dt, (rates[1] - prev[1]) / dt, (rates[2] - prev[2]) / dt
        if self.angular_accel_frd is None:
            self.angular_accel_frd = (r0, r1, r2)
            return
        alpha = dt / (dt + _ANGULAR_ACCEL_TAU_S)
        a0, a1, a2 = self.angular_accel_frd
        self.angular_accel_frd = (a0 + alpha * (r0 - a0), a1 + alpha * (r1 - a1), a2 + alpha * (r2 - a2))

    def _highres_imu(self, msg, wall_s):
        ax, ay, az = msg.xacc, msg.yacc, msg.zacc
        if not (_finite(ax, ay, az) and abs(ax) + abs(ay) + abs(az) < ACCEL_BOUND_M_S2):
            self._drop("HIGHRES_IMU")
            return
        self.specific_force_frd = (ax, ay, az)

    def _servo_output_raw(self, msg, wall_s):
        if msg.port == 0:  # outputs 1-8: the motors of a quadrotor
            self.servo_raw_us = (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw)

    def _extended_sys_state(self, msg, wall_s):
        self.landed_state = msg.landed_state

    def _home(self, msg, wall_s):
        if not (_finite(msg.x, msg.y, msg.z) and abs(msg.x) + abs(msg.y) + abs(msg.z) < POSITION_BOUND_M):
            self._drop("HOME_POSITION")
            return
        self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        self.home_local_ned = (msg.x, msg.y, msg.z)
        self.home_count += 1

    def _global_position(self, msg, wall_s):
        self._global_position_msg = msg  # not read here: see relative_alt_m
        self.relative_alt_wall_s = wall_s

    @property
    def relative_alt_m(self) -> Optional[float]:
        """GLOBAL_POSITION_INT.relative_alt [m]: height above home; None before the first. Read
        during the take-off only (once home is known the local position says it), so the message
        comes unread (mavquad.link.unread) and the read decodes it: not each of its 50 a second."""
        msg = self._global_position_msg
        return None if msg is None else msg.relative_alt * 1e-3

    def _estimator_status(self, msg, wall_s):
        self.estimator_flags = msg.flags

    def _sys_status(self, msg, wall_s):
        self.prearm_ok = bool(msg.onboard_control_sensors_health & _PREARM_CHECK)

    def _hil_state_quaternion(self, msg, wall_s):
        # PX4 SIH (mavlink stream HIL_STATE_QUATERNION: vehicle_*_groundtruth), the built-in SITL
        t_ms = msg.time_usec / 1000.0
        if not abs(t_ms - self.time_boot_ms) < 10_000.0:  # not on the boot clock: take the latest vehicle time
            t_ms = float(self.time_boot_ms)
        self._truth(msg, t_ms, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                    (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01), msg.attitude_quaternion,
                    (msg.rollspeed, msg.pitchspeed, msg.yawspeed), "HIL_STATE_QUATERNION")

    def _sim_state(self, msg, wall_s):
        # ArduPilot SITL: lat_int / lon_int [degE7] (MAVLink 2 extension), else the deprecated float degrees
        lat = msg.lat_int * 1e-7 if msg.lat_int else msg.lat
        lon = msg.lon_int * 1e-7 if msg.lon_int else msg.lon
        self._truth(msg, float(self.time_boot_ms), lat, lon, msg.alt, (msg.vn, msg.ve, msg.vd),
                    (msg.q1, msg.q2, msg.q3, msg.q4), (msg.xgyro, msg.ygyro, msg.zgyro), "SIM_STATE")

    def _truth(self, msg, t_ms, lat, lon, alt, vel, q, rates, source):
        mtype = msg.get_type()
        if not (_finite(lat, lon, alt, *vel, *rates) and abs(lat) <= 90.0 and abs(lon) <= 180.0
                and abs(alt) < POSITION_BOUND_M and abs(vel[0]) + abs(vel[1]) + abs(vel[2]) < VELOCITY_BOUND_M_S
                and (lat != 0.0 or lon != 0.0)):  # 0, 0: no truth yet (a simulator before its first step)
            self._drop(mtype)
            return
        qn = quaternion_normalize(*q)
        if qn is None:
            self._drop(mtype)
            return
        if self.truth_origin is None:
            self.truth_origin = (lat, lon, alt)
        lat0, lon0, alt0 = self.truth_origin
        north, east = ned_from_geodetic(lat, lon, lat0, lon0)
        self.truth = Truth(t_ms, (north, east, alt0 - alt), tuple(vel), qn, tuple(rates), lat, lon, alt, source)

    def readiness(self) -> str:
        """What the vehicle's own status messages say about its readiness, for a user waiting on an
        autopilot that refuses to arm without a STATUSTEXT (PX4 sends its reasons as EVENTs)."""
        parts = [f"system status {_SYSTEM_STATUS.get(self.system_status, self.system_status)}"]
        if self.estimator_flags is not None:
            missing = [name for bit, name in _ESTIMATOR_NEEDS if not self.estimator_flags & bit]
            parts.append("estimator lacks " + ", ".join(missing) if missing else "estimator has position and attitude")
        if self.home is None:
            parts.append("no home position yet")
        return "; ".join(parts)

    def _attitude_target(self, msg, wall_s):
        if _finite(msg.thrust) and 0.0 <= msg.thrust <= 1.0:
            self.attitude_target_thrust = msg.thrust
            self.attitude_target_samples += 1

    def _statustext(self, msg, wall_s):
        # a text over 50 characters comes in chunks sharing an id (MAVLink 2); PX4 ends the texts it
        # also sends as EVENTs with a tab
        text = msg.text
        chunk_id = getattr(msg, "id", 0)
        if chunk_id and chunk_id == self._text_id and self.statustexts:
            severity, before = self.statustexts[-1]
            self.statustexts[-1] = (severity, (before + text).rstrip("\t"))
        else:
            self.statustexts.append((msg.severity, text.rstrip("\t")))
        self._text_id = chunk_id

    def _ack(self, msg, wall_s):
        self.acks[msg.command] = (msg.result, wall_s)

    def _param_value(self, msg, wall_s):
        self.params[msg.param_id] = (msg.param_value, msg.param_type)

    def param(self, name: str):
        """A parameter's value as the autopilot means it: PX4 sends int32 byte-wise
        (PARAM_ENCODE_BYTEWISE), ArduPilot as a float cast (PARAM_ENCODE_C_CAST)."""
        if name not in self.params:
            return None
        wire, ptype = self.params[name]
        if self.autopilot == MAV_AUTOPILOT_PX4 and ptype == mavlink.MAV_PARAM_TYPE_INT32:
            return float(wire_to_int32(wire))
        return float(wire)

    def height_above_home_m(self) -> Optional[float]:
        """Height above home, as the autopilot's take-off counts it: the local position against
        HOME_POSITION's local z (PX4's local origin is not home: HOME_POSITION.z is about +1.2 m
        on SIH), else GLOBAL_POSITION_INT.relative_alt; None before either is known."""
        pos, home = self.position_ned, self.home_local_ned
        if pos is not None and home is not None:
            return home[2] - pos[2]
        return self.relative_alt_m

    @property
    def has_state(self) -> bool:
        return None not in (self.position_ned, self.velocity_ned, self.q_ned_frd, self.rates_frd)

    def state(self, t_s: float, origin_enu=(0.0, 0.0, 0.0)) -> State:
        """The controllers' State (thesis frame), positions relative to ``origin_enu``."""
        pos, vel, q_frd, rates, force, ang_acc = (self.position_ned, self.velocity_ned, self.q_ned_frd,
                                                  self.rates_frd, self.specific_force_frd, self.angular_accel_frd)
        c = self._state_cache
        # Asked several times per control step (safety, controller, stop condition): the inputs are
        # immutable tuples replaced on every update, so the same objects mean the same State. On the
        # wall clock each ask has a time of its own (the stop condition's, after the setpoint went
        # out): only the time is new then.
        if (c is not None and c[2] is pos and c[3] is vel and c[4] is q_frd and c[5] is rates and c[6] is force
                and c[7] is ang_acc and c[1] == origin_enu):
            state = c[8]
            if c[0] == t_s:
                return state
            return _new_tuple(State, (t_s,) + state[1:])
        if pos is None or vel is None or q_frd is None or rates is None:
            raise RuntimeError("no position/attitude telemetry from the vehicle yet")
        x, y, z = position_ned_to_enu(*pos)
        q = quaternion_ned_frd_to_enu_flu(*q_frd)
        acc = None
        if force is not None:
            fx, fy, fz = quaternion_rotate(*q, *body_frd_to_flu(*force))
            acc = (fx, fy, fz - G_M_S2)  # a = specific force + gravity (ENU, z up)
        ang = body_rates_frd_to_flu(*ang_acc) if ang_acc is not None else None
        state = State(t_s, (x - origin_enu[0], y - origin_enu[1], z - origin_enu[2]),
                      velocity_ned_to_enu(*vel), q, euler_from_quaternion(*q),
                      body_rates_frd_to_flu(*rates), acc, ang)
        self._state_cache = (t_s, tuple(origin_enu), pos, vel, q_frd, rates, force, ang_acc, state)
        return state

    def motor_forces_N(self, params) -> Optional[tuple]:
        """The motors' commanded forces from SERVO_OUTPUT_RAW (PX4's PWM range, thrust
        proportional to output: mavquad.vehicle.motor_force_from_pwm), or None if none came."""
        raw = self.servo_raw_us
        if raw is None:
            return None
        cached = self._forces_cache
        if cached is not None and cached[0] is raw and cached[1] is params:
            return cached[2]  # asked every control step, changed at the stream's rate
        forces = tuple(motor_force_from_pwm(params, pwm) for pwm in raw)
        self._forces_cache = (raw, params, forces)
        return forces

    def available(self) -> set:
        """Which optional State fields the telemetry so far can fill."""
        out = set()
        if self.specific_force_frd is not None:
            out.add("acceleration")
        if self.angular_accel_frd is not None:
            out.add("angular_acceleration")
        return out


_SYSTEM_STATUS = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL",
                  6: "EMERGENCY", 7: "POWEROFF", 8: "FLIGHT_TERMINATION"}
#: ESTIMATOR_STATUS_FLAGS an offboard position controller needs
_ESTIMATOR_NEEDS = ((1, "attitude"), (2, "horizontal velocity"), (4, "vertical velocity"),
                    (8, "relative horizontal position"), (32, "absolute vertical position"))

_PREARM_CHECK = mavlink.MAV_SYS_STATUS_PREARM_CHECK

_DECODERS = {
    "ESTIMATOR_STATUS": VehicleTelemetry._estimator_status,
    "SYS_STATUS": VehicleTelemetry._sys_status,
    "ODOMETRY": VehicleTelemetry._odometry,
    "LOCAL_POSITION_NED": VehicleTelemetry._local_position,
    "ATTITUDE_QUATERNION": VehicleTelemetry._attitude_quaternion,
    "HIGHRES_IMU": VehicleTelemetry._highres_imu,
    "EXTENDED_SYS_STATE": VehicleTelemetry._extended_sys_state,
    "SERVO_OUTPUT_RAW": VehicleTelemetry._servo_output_raw,
    "HOME_POSITION": VehicleTelemetry._home,
    "GLOBAL_POSITION_INT": VehicleTelemetry._global_position,
    "ATTITUDE_TARGET": VehicleTelemetry._attitude_target,
    "STATUSTEXT": VehicleTelemetry._statustext,
    "COMMAND_ACK": VehicleTelemetry._ack,
    "PARAM_VALUE": VehicleTelemetry._param_value,
    "HIL_STATE_QUATERNION": VehicleTelemetry._hil_state_quaternion,
    "SIM_STATE": VehicleTelemetry._sim_state,
}
