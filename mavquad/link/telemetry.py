"""Telemetry: the one place MAVLink messages from the vehicle are decoded into numbers.

``VehicleTelemetry.update(msg)`` keeps the latest of each quantity in MAVLink's frames
(LOCAL_NED, body FRD); ``state()`` gives the controllers' ``State`` in the thesis frame
(ENU / FLU) through ``mavquad.frames``, with the linear acceleration from HIGHRES_IMU's
specific force when the vehicle sends it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from mavquad.control.types import State
from mavquad.link.param_encoding import wire_to_int32
from mavquad.frames import (body_frd_to_flu, body_rates_frd_to_flu, euler_from_quaternion, position_ned_to_enu,
                            quaternion_ned_frd_to_enu_flu, quaternion_normalize, quaternion_rotate,
                            velocity_ned_to_enu)
from mavquad.vehicle import motor_force_from_pwm

G_M_S2 = 9.80665
#: Angular acceleration is estimated by differencing the body rates and low-passing the result
#: (first order, this cut-off), as PX4 derives its own rate derivative (IMU_DGYRO_CUTOFF, 30 Hz).
ANGULAR_ACCEL_CUTOFF_HZ = 30.0
_ANGULAR_ACCEL_TAU_S = 1.0 / (2.0 * math.pi * ANGULAR_ACCEL_CUTOFF_HZ)
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_ARDUPILOTMEGA = 3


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
    statustexts: list = field(default_factory=list)
    acks: dict = field(default_factory=dict)  # command -> (result, time)
    params: dict = field(default_factory=dict)  # name -> (wire value, MAV_PARAM_TYPE) from PARAM_VALUE
    heartbeats: int = 0
    last_heartbeat_wall_s: float = -math.inf
    last_state_wall_s: float = -math.inf

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & 128)

    def update(self, msg, wall_s: float = 0.0) -> None:
        """Take one received message (anything not from the autopilot is ignored)."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if msg.autopilot == 8 or msg.type == 6:  # a GCS or another companion, not the vehicle
                return
            if self.system_id is None:
                self.system_id = msg.get_srcSystem()
            if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != 1:
                return
            self.autopilot, self.vehicle_type = msg.autopilot, msg.type
            self.base_mode, self.custom_mode, self.system_status = msg.base_mode, msg.custom_mode, msg.system_status
            self.heartbeats += 1
            self.last_heartbeat_wall_s = wall_s
            return
        if self.system_id is not None and msg.get_srcSystem() != self.system_id:
            return
        handler = _DECODERS.get(mtype)
        if handler is not None:
            handler(self, msg, wall_s)

    def _odometry(self, msg, wall_s):
        if msg.frame_id != 1 or msg.child_frame_id != 12:  # LOCAL_NED pose, BODY_FRD twist (as PX4)
            return
        q = quaternion_normalize(*msg.q)
        if q is None:
            return
        self.position_ned = (msg.x, msg.y, msg.z)
        self.q_ned_frd = q
        self.velocity_ned = quaternion_rotate(*q, msg.vx, msg.vy, msg.vz)
        self._new_rates((msg.rollspeed, msg.pitchspeed, msg.yawspeed), msg.time_usec * 1e-6)
        self.time_boot_ms = msg.time_usec // 1000
        self.odometry_time_us = msg.time_usec
        self.last_state_wall_s = wall_s

    def _local_position(self, msg, wall_s):
        self.position_ned = (msg.x, msg.y, msg.z)
        self.velocity_ned = (msg.vx, msg.vy, msg.vz)
        self.time_boot_ms = msg.time_boot_ms
        self.last_state_wall_s = wall_s

    def _attitude_quaternion(self, msg, wall_s):
        q = quaternion_normalize(msg.q1, msg.q2, msg.q3, msg.q4)
        if q is not None:
            self.q_ned_frd = q
            self._new_rates((msg.rollspeed, msg.pitchspeed, msg.yawspeed), msg.time_boot_ms * 1e-3)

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
        self.specific_force_frd = (msg.xacc, msg.yacc, msg.zacc)

    def _servo_output_raw(self, msg, wall_s):
        if msg.port == 0:  # outputs 1-8: the motors of a quadrotor
            self.servo_raw_us = (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw)

    def _extended_sys_state(self, msg, wall_s):
        self.landed_state = msg.landed_state

    def _home(self, msg, wall_s):
        self.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _statustext(self, msg, wall_s):
        self.statustexts.append((msg.severity, msg.text))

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
        if self.autopilot == MAV_AUTOPILOT_PX4 and ptype == 6:  # MAV_PARAM_TYPE_INT32
            return float(wire_to_int32(wire))
        return float(wire)

    @property
    def has_state(self) -> bool:
        return None not in (self.position_ned, self.velocity_ned, self.q_ned_frd, self.rates_frd)

    def state(self, t_s: float, origin_enu=(0.0, 0.0, 0.0)) -> State:
        """The controllers' State (thesis frame), positions relative to ``origin_enu``."""
        pos, vel, q_frd, rates, force, ang_acc = (self.position_ned, self.velocity_ned, self.q_ned_frd,
                                                  self.rates_frd, self.specific_force_frd, self.angular_accel_frd)
        c = self._state_cache
        # Asked several times per control step (safety, controller, stop condition): the inputs are
        # immutable tuples replaced on every update, so the same objects mean the same State.
        if (c is not None and c[0] == t_s and c[1] == origin_enu and c[2] is pos and c[3] is vel
                and c[4] is q_frd and c[5] is rates and c[6] is force and c[7] is ang_acc):
            return c[8]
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


_DECODERS = {
    "ODOMETRY": VehicleTelemetry._odometry,
    "LOCAL_POSITION_NED": VehicleTelemetry._local_position,
    "ATTITUDE_QUATERNION": VehicleTelemetry._attitude_quaternion,
    "HIGHRES_IMU": VehicleTelemetry._highres_imu,
    "EXTENDED_SYS_STATE": VehicleTelemetry._extended_sys_state,
    "SERVO_OUTPUT_RAW": VehicleTelemetry._servo_output_raw,
    "HOME_POSITION": VehicleTelemetry._home,
    "STATUSTEXT": VehicleTelemetry._statustext,
    "COMMAND_ACK": VehicleTelemetry._ack,
    "PARAM_VALUE": VehicleTelemetry._param_value,
}
