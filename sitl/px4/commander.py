"""PX4's commander, with the parts of navigator and flight_mode_manager it drives: arming,
modes, offboard rules, failsafes, auto modes (carrot setpoints), and the call into the control
modules (``mc_pos_control``, then ``inner_loop``: attitude, rate, allocation, land detection).

Pure: no sockets, no clocks, no files. The MAVLink endpoint (``sitl/mavlink/``) decodes MAVLink
and calls the handlers here with plain numbers and the simulation time; the simulation
(``sitl/vehicle.py``) calls :meth:`Autopilot.update` with the state estimate at the control rate
and applies the motor forces it returns. What the autopilot wants to say (STATUSTEXT) is
queued in :attr:`Autopilot.statustexts` for the server to send.

Behaviour follows PX4 (``protocol/PX4_OFFBOARD.md`` §3, read from PX4's Commander,
mavlink_receiver, failsafe and navigator): custom-mode encoding, COMMAND_ACK results,
offboard proof of life (``offboard_control_mode``), offboard-loss failsafe after
COM_OF_LOSS_T, SET_ATTITUDE_TARGET / SET_POSITION_TARGET_LOCAL_NED semantics, land detection
and auto-disarm. Everything is in PX4's frames (LOCAL_NED, body FRD); the conversion from the
physics' ENU/FLU happens in ``sitl/vehicle.py`` through ``mavquad/frames.py``.

Simplifications, each deliberate and documented:
* No RC. POSCTL runs from MANUAL_CONTROL messages (what a joystick client such as MAVSDK's
  ManualControl sends) and is refused without them; the stick-only modes MANUAL,
  STABILIZED, ALTCTL and ACRO are refused with a STATUSTEXT.
* Offboard loss with COM_OBL_RC_ACT 0 (Position) and no sticks does what a real PX4 v1.15.2
  SIH did: the heartbeat shows POSCTL and the vehicle descends at MPC_LAND_SPEED, lands and
  disarms. The other actions that need RC (1 Altitude, 2 Manual) fall back to Hold, and so does
  the loss of MANUAL_CONTROL in POSCTL.
* No missions: AUTO.MISSION is refused. Auto modes fly straight-line "carrot" setpoints at
  PX4's speed parameters instead of PX4's jerk-limited trajectories.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import NamedTuple, Optional

from pymavlink.dialects.v20 import common as mavlink

from mavquad.frames import euler_from_quaternion, quaternion_rotate
from mavquad.vehicle import QuadrotorParams
from sitl.px4.parameters import ParamStore
from sitl.px4.inner_loop import InnerLoop
from sitl.px4.mc_pos_control import PositionControl

NAN = float("nan")
FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2: force arm/disarm (skip checks)

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mavlink.MAV_RESULT_DENIED
UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
FAILED = mavlink.MAV_RESULT_FAILED

# px4_custom_mode.h
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND = 1, 2, 3, 4, 5, 6

# MAV_MODE_FLAG
_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_MANUAL = mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
_STAB = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
_GUIDED = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
_AUTO = mavlink.MAV_MODE_FLAG_AUTO_ENABLED

# SET_ATTITUDE_TARGET type_mask (ATTITUDE_TARGET_TYPEMASK)
ATT_ROLL_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
ATT_PITCH_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
ATT_YAW_RATE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
ATT_THRUST_BODY_SET = 32  # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET: newer than this pymavlink's common.xml
ATT_THROTTLE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
ATT_ATTITUDE_IGNORE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
# SET_POSITION_TARGET_LOCAL_NED type_mask (POSITION_TARGET_TYPEMASK)
POS_X, POS_Y, POS_Z = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE,
                       mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
POS_VX, POS_VY, POS_VZ = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE,
                          mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
POS_AX, POS_AY, POS_AZ = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE,
                          mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
POS_FORCE_SET = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
POS_YAW, POS_YAW_RATE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

#: SYS_STATUS sensor bits the SITL simulates (gyro, accel, mag, baro, GPS, AHRS, battery),
#: all present, enabled and healthy; PREARM_CHECK is added to health (alone, as PX4) when the vehicle can arm.
SENSORS_PRESENT = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_AHRS
                   | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
PREARM_CHECK = mavlink.MAV_SYS_STATUS_PREARM_CHECK

#: PositionControl runs every 5th control step (250 Hz / 5 = 50 Hz, the local-position rate
#: its gains are tuned for); attitude, rate control and allocation run every step.
POSITION_CONTROL_DECIMATION = 5
AUTO_ACCEPTANCE_M = 0.3  # a carrot leg is complete within this distance
TAKEOFF_ACCEPTANCE_M = 0.3

#: Readiness as a real PX4 v1.15.2 SIH boot shows it (measured, docs/sitl_vs_px4.md): COMMAND_ACK
#: TEMPORARILY_REJECTED with this STATUSTEXT (to GCS links) for every arming attempt before
#: ready, plus the failing check as "Preflight Fail: ..." when it changes.
NOT_READY_TEXT = "Arming denied: Resolve system health failures first"
PREFLIGHT_FAIL_EARLY = "Preflight Fail: vertical velocity unstable"
PREFLIGHT_FAIL_LATE = "Preflight Fail: horizontal velocity unstable"
#: ATTITUDE / ATTITUDE_QUATERNION / GLOBAL_POSITION_INT start at this fraction of the delay
#: (real PX4 v1.15.2 SIH: 35.06 s of 36.72 s, 34.92 s of 36.6 s)
ATTITUDE_VALID_FRACTION = 0.95


class NavState(str, Enum):
    """Navigation states this SITL runs, with their PX4 (main, sub) custom mode."""

    POSCTL = "POSCTL"
    OFFBOARD = "OFFBOARD"
    AUTO_TAKEOFF = "AUTO.TAKEOFF"
    AUTO_LOITER = "AUTO.LOITER"
    AUTO_LAND = "AUTO.LAND"
    AUTO_RTL = "AUTO.RTL"


# Read at every control step: as module globals (an Enum member looked up on its class costs
# about ten times a global's).
_OFFBOARD, _POSCTL = NavState.OFFBOARD, NavState.POSCTL

CUSTOM_MODE = {
    NavState.POSCTL: (MAIN_POSCTL, 0),
    NavState.OFFBOARD: (MAIN_OFFBOARD, 0),
    NavState.AUTO_TAKEOFF: (MAIN_AUTO, SUB_AUTO_TAKEOFF),
    NavState.AUTO_LOITER: (MAIN_AUTO, SUB_AUTO_LOITER),
    NavState.AUTO_LAND: (MAIN_AUTO, SUB_AUTO_LAND),
    NavState.AUTO_RTL: (MAIN_AUTO, SUB_AUTO_RTL),
}


def custom_mode_word(main: int, sub: int) -> int:
    """PX4's custom_mode union {uint16 reserved; uint8 main_mode; uint8 sub_mode}."""
    return (main << 16) | (sub << 24)


class Estimate(NamedTuple):
    """What PX4's estimator gives the controllers: LOCAL_NED / body FRD, SI units."""

    t_s: float
    position_ned: tuple
    velocity_ned: tuple
    q_ned_frd: tuple  # (w, x, y, z), body FRD -> NED
    rates_frd: tuple


class Autopilot:
    """The vehicle's onboard logic. Call the handlers with the simulation time ``t_s``."""

    def __init__(self, vehicle: QuadrotorParams, params: ParamStore) -> None:
        self.vehicle = vehicle
        self.params = params
        self.position_control = PositionControl(params)
        # attitude control -> rate control -> allocation -> land detection: one compiled call
        # per step (armed)
        self.inner_loop = InnerLoop(vehicle, params)
        self.attitude_control = self.inner_loop.attitude_control
        self.rate_control = self.inner_loop.rate_control
        self.allocator = self.inner_loop.allocator
        self.land_detector = self.inner_loop.land_detector
        self.statustexts: list[tuple[int, str]] = []
        self.home_alt_m = 0.0  # home altitude AMSL [m] (NAV_TAKEOFF param7 is AMSL)
        # Home in the local NED frame [m]: PX4's local origin is where the estimator started, not
        # the ground (HOME_POSITION.z -0.5..+1.5 m over five real v1.15.2 SIH boots): every altitude the
        # autopilot flies (take-off, return, land detection) is relative to this, never to z = 0.
        self.home_ned = (0.0, 0.0, 0.0)
        # Readiness: PX4 refuses to arm until its estimator has converged (~40 s after a cold SIH
        # boot); until then HEARTBEAT system_status is UNINIT. ``boot_s`` is when the autopilot
        # (re)booted, on the simulation clock.
        self.ready_delay_s = 0.0
        self.boot_s = 0.0
        self._takeoff_alt_amsl = None
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        """Boot state: disarmed, on the ground, in Hold (PX4's default without RC)."""
        self.armed = False
        self.nav_state = NavState.AUTO_LOITER
        self.failsafe = False
        self.t_s = 0.0
        self.estimate: Optional[Estimate] = None
        self.rate_control.reset()
        self.position_control.reset()
        self.land_detector.reset(landed=True)
        self.landed = True
        self._armed_at_s = 0.0
        self._landed_since_s = 0.0
        self._last_update_s: Optional[float] = None
        # offboard_control_mode: time of the last accepted setpoint and its flags
        self.ocm_t_s = -math.inf
        self.ocm = dict(position=False, velocity=False, acceleration=False, attitude=False, body_rate=False)
        self.trajectory_sp = None  # (pos, vel, acc, yaw, yawspeed), NED, NaN = not controlled
        self.attitude_sp = None  # (q_d, thrust_body_frd, yaw_sp_move_rate)
        self.rates_sp = None  # (rates_frd, thrust_body_frd)
        self.manual_t_s = -math.inf
        self.manual = (0.0, 0.0, 0.5, 0.0)  # x, y in [-1,1], z in [0,1], r in [-1,1]
        # auto-mode setpoint generator
        self._hold = None  # (pos_ned, yaw)
        self._carrot = None
        self._phase = None
        self._takeoff_target_d = None
        self.last_motor_forces = (0.0, 0.0, 0.0, 0.0)
        self.last_thrust_norm = 0.0
        self.last_q_sp = (1.0, 0.0, 0.0, 0.0)
        self.last_rates_sp = (0.0, 0.0, 0.0)
        self.counters = {"setpoints_accepted": 0, "setpoints_rejected": 0}
        self._preflight_reported = None

    def say(self, severity: int, text: str, event: bool = True) -> None:
        """Queue a STATUSTEXT. PX4 ends a text that also goes out as an EVENT with a tab (QGC's
        cue to show only one of the two): its commander texts do, its health reports do not.
        Long texts are split into chunks by the server, as PX4 does."""
        self.statustexts.append((severity, text + "\t" if event else text))

    @property
    def custom_mode(self) -> int:
        return custom_mode_word(*CUSTOM_MODE[self.nav_state])

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode as PX4's HEARTBEAT stream builds it from vehicle_control_mode."""
        mode = _CUSTOM
        if self.armed:
            mode |= _ARMED
        if self.nav_state is NavState.POSCTL:
            mode |= _MANUAL | _STAB
        elif self.nav_state is NavState.OFFBOARD:
            if not self.ocm["body_rate"]:
                mode |= _STAB  # attitude control enabled; body-rate setpoints leave it off
        else:
            mode |= _AUTO | _STAB | _GUIDED
        return mode

    def ready(self, t_s: float) -> bool:
        """Past the readiness delay: the estimator has converged, arming checks may pass."""
        return t_s >= self.boot_s + self.ready_delay_s

    def attitude_valid_at_s(self) -> float:
        """When the attitude estimate becomes valid (ATTITUDE streams from then on)."""
        return self.boot_s + ATTITUDE_VALID_FRACTION * self.ready_delay_s

    def preflight_text(self, t_s: float) -> Optional[str]:
        """The failing health check PX4 reports while not ready (its "Preflight Fail: ...")."""
        if self.ready(t_s):
            return None
        return PREFLIGHT_FAIL_EARLY if t_s < self.attitude_valid_at_s() else PREFLIGHT_FAIL_LATE

    @property
    def system_status(self) -> int:
        if not self.armed:
            # PX4 shows UNINIT until the vehicle may arm (measured: 0 until ~36 s, then STANDBY)
            # and in a mode it cannot arm in (measured: OFFBOARD without setpoints, LAND disarmed)
            return mavlink.MAV_STATE_STANDBY if self.arming_check(self.t_s) is None else mavlink.MAV_STATE_UNINIT
        return mavlink.MAV_STATE_CRITICAL if self.failsafe else mavlink.MAV_STATE_ACTIVE

    @property
    def landed_state(self) -> int:
        """EXTENDED_SYS_STATE landed_state."""
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.nav_state is NavState.AUTO_TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.nav_state is NavState.AUTO_LAND or (self.nav_state is NavState.AUTO_RTL and self._phase == "land"):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def offboard_available(self, t_s: float) -> bool:
        """offboardCheck.cpp: any OCM flag and the last setpoint younger than COM_OF_LOSS_T."""
        return any(self.ocm.values()) and t_s < self.ocm_t_s + self.params["COM_OF_LOSS_T"]

    def manual_available(self, t_s: float) -> bool:
        return t_s < self.manual_t_s + self.params["COM_RC_LOSS_T"]

    def arming_check(self, t_s: float) -> Optional[str]:
        """Pre-arm checks; None if the vehicle may arm, else PX4's reason."""
        if t_s < self.boot_s + self.ready_delay_s:
            return NOT_READY_TEXT  # PX4 then also reports the failing check (see preflight_text)
        if self.estimate is None:
            return "Arming denied: no position estimate"
        if not self.landed:
            return "Arming denied: vehicle not landed"
        if self.nav_state in (NavState.AUTO_LAND, NavState.AUTO_RTL):
            return "Arming denied: not allowed in current mode"
        if self.nav_state is NavState.OFFBOARD and not self.offboard_available(t_s):
            return "Arming denied: no offboard signal"
        if self.nav_state is NavState.POSCTL and not self.manual_available(t_s):
            return "Arming denied: manual control lost"
        return None

    def sensors_health(self, t_s: float) -> int:
        """SYS_STATUS onboard_control_sensors_health: PREARM_CHECK while the vehicle can arm (PX4
        v1.15.2 sets it in health only, not in present or enabled)."""
        health = SENSORS_PRESENT
        if self.armed or self.arming_check(t_s) is None:
            health |= PREARM_CHECK
        return health

    # ------------------------------------------------------------------ commands

    def command(self, t_s: float, command: int, p: tuple) -> int:
        """A COMMAND_LONG / COMMAND_INT addressed to this vehicle; returns the MAV_RESULT.

        ``p`` = (param1 .. param7) as floats; for COMMAND_INT the caller passes x, y as
        degrees and z as the altitude (the frame already applied).
        """
        handler = _COMMANDS.get(command)
        if handler is None:
            return UNSUPPORTED
        return handler(self, t_s, p)

    def _cmd_arm_disarm(self, t_s: float, p: tuple) -> int:
        p1 = p[0]
        if not math.isfinite(p1) or round(p1) not in (0, 1):
            self.say(mavlink.MAV_SEVERITY_CRITICAL, "Unsupported ARM_DISARM param")
            return UNSUPPORTED
        force = math.isfinite(p[1]) and int(round(p[1])) == FORCE_MAGIC
        if round(p1) == 1:
            if self.armed:
                return ACCEPTED
            why = None if force else self.arming_check(t_s)
            if why:
                self.say(mavlink.MAV_SEVERITY_CRITICAL, why)
                failing = self.preflight_text(t_s)
                if failing is not None and failing != self._preflight_reported:
                    # PX4 reports a failing health check when it changes, after the denial
                    self._preflight_reported = failing
                    self.say(mavlink.MAV_SEVERITY_CRITICAL, failing, event=False)
                return TEMPORARILY_REJECTED
            self.arm(t_s)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not (self.landed or force):
            self.say(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self.disarm("Disarmed by external command")
        return ACCEPTED

    def arm(self, t_s: float) -> None:
        self.armed = True
        self._armed_at_s = t_s
        self._landed_since_s = t_s
        self.rate_control.reset()
        self.position_control.reset()
        self.say(mavlink.MAV_SEVERITY_INFO, "Armed by external command")
        if self.nav_state is NavState.AUTO_LOITER and self.estimate is not None:
            self._enter(NavState.AUTO_LOITER, t_s, announce=False)

    def disarm(self, why: str) -> None:
        self.armed = False
        self.failsafe = False
        self.say(mavlink.MAV_SEVERITY_INFO, why)

    def _cmd_set_mode(self, t_s: float, p: tuple) -> int:
        if not all(math.isfinite(v) for v in p[:3]):
            return DENIED
        return self.set_mode(t_s, int(p[0]) & 0xFF, int(p[1]) & 0xFF, int(p[2]) & 0xFF)

    def set_mode(self, t_s: float, base_mode: int, main: int, sub: int) -> int:
        """DO_SET_MODE / SET_MODE decoding as Commander::handle_command (main, sub as uint8)."""
        if not base_mode & _CUSTOM:
            # Legacy base-mode decoding.
            if base_mode & _AUTO:
                main, sub = MAIN_AUTO, SUB_AUTO_MISSION
            elif base_mode & _MANUAL and base_mode & _GUIDED:
                main, sub = MAIN_POSCTL, 0
            elif base_mode & _MANUAL:
                main, sub = (MAIN_STABILIZED if base_mode & _STAB else MAIN_MANUAL), 0
            else:
                return ACCEPTED  # no mode flag at all: PX4's TRANSITION_NOT_CHANGED
        if main == MAIN_AUTO:
            target = {SUB_AUTO_TAKEOFF: NavState.AUTO_TAKEOFF, SUB_AUTO_LOITER: NavState.AUTO_LOITER,
                      SUB_AUTO_RTL: NavState.AUTO_RTL, SUB_AUTO_LAND: NavState.AUTO_LAND}.get(sub)
            if sub in (0, SUB_AUTO_MISSION):
                self.say(mavlink.MAV_SEVERITY_CRITICAL, "Mission mode: no mission available")
                return TEMPORARILY_REJECTED
            if target is None:
                self.say(mavlink.MAV_SEVERITY_CRITICAL, "Unsupported auto mode")
                return TEMPORARILY_REJECTED
        elif main == MAIN_OFFBOARD:
            target = NavState.OFFBOARD
            # PX4 (UserModeIntention::change): any mode change is allowed while disarmed; armed,
            # the mode must be able to run (measured on v1.15.2: disarmed without setpoints
            # ACCEPTED, armed in the air TEMPORARILY_REJECTED with this text)
            if self.armed and not self.offboard_available(t_s):
                self.say(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return TEMPORARILY_REJECTED
        elif main == MAIN_POSCTL:
            target = NavState.POSCTL
            if self.armed and not self.manual_available(t_s):
                self.say(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Position is currently not available")
                return TEMPORARILY_REJECTED
        elif main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_ACRO, MAIN_STABILIZED):
            self.say(mavlink.MAV_SEVERITY_CRITICAL, "Mode not available in this SITL (needs RC)")
            return TEMPORARILY_REJECTED
        else:
            return ACCEPTED  # unknown main mode: PX4 leaves the state alone and still accepts
        self._enter(target, t_s)
        return ACCEPTED

    def _cmd_takeoff(self, t_s: float, p: tuple) -> int:
        alt_amsl = p[6]
        self._takeoff_alt_amsl = alt_amsl if math.isfinite(alt_amsl) else None
        if self._takeoff_alt_amsl is None:  # PX4 v1.15.2's words (measured)
            self.say(mavlink.MAV_SEVERITY_INFO, f"Using default takeoff altitude: {self.params['MIS_TAKEOFF_ALT']:.1f} m")
        self._enter(NavState.AUTO_TAKEOFF, t_s)
        return ACCEPTED

    def _cmd_land(self, t_s: float, p: tuple) -> int:
        self._enter(NavState.AUTO_LAND, t_s)
        return ACCEPTED

    def _cmd_rtl(self, t_s: float, p: tuple) -> int:
        self._enter(NavState.AUTO_RTL, t_s)
        return ACCEPTED

    def _cmd_loiter(self, t_s: float, p: tuple) -> int:
        self._enter(NavState.AUTO_LOITER, t_s)
        return ACCEPTED

    def _cmd_termination(self, t_s: float, p: tuple) -> int:
        if not (math.isfinite(p[0]) and p[0] > 0.5):
            return ACCEPTED
        if not self.armed:
            return DENIED
        self.disarm("Flight termination active")
        return ACCEPTED

    def _cmd_reposition(self, t_s: float, p: tuple) -> int:
        """DO_REPOSITION: Hold at a new local position (the caller converts lat/lon to NED)."""
        if self.estimate is None or not self.armed or self.landed:
            return DENIED
        north, east, down, yaw = p[4], p[5], p[6], p[3]
        here = self.estimate.position_ned
        target = tuple(v if math.isfinite(v) else h for v, h in zip((north, east, down), here))
        self._enter(NavState.AUTO_LOITER, t_s)
        self._hold = (target, math.radians(yaw) if math.isfinite(yaw) else self._hold[1])
        return ACCEPTED

    # ------------------------------------------------------------------ setpoints

    def set_attitude_target(self, t_s: float, type_mask: int, q: tuple, body_rates_frd: tuple,
                            thrust: float, thrust_body: tuple = (0.0, 0.0, 0.0)) -> Optional[str]:
        """SET_ATTITUDE_TARGET as PX4's receiver: returns None if accepted, else why not.

        Rejected (counted, no proof of life): a non-finite or (near-)zero quaternion when the
        attitude is used, non-finite used body rates, a non-finite or out-of-range thrust.
        A quaternion whose norm is off by more than 1e-3 is rejected too (PX4 would fly it
        renormalised; an unnormalised quaternion is a client bug worth a message); within
        that it is renormalised.
        """
        use_attitude = not type_mask & ATT_ATTITUDE_IGNORE
        use_rates = not (type_mask & ATT_ROLL_RATE_IGNORE) and not (type_mask & ATT_PITCH_RATE_IGNORE)
        if not (use_attitude or use_rates):
            return self._reject("attitude target ignores both attitude and rates")
        if type_mask & ATT_THROTTLE_IGNORE:
            thrust_frd = (NAN, NAN, NAN)
        elif type_mask & ATT_THRUST_BODY_SET and use_attitude:
            if not all(math.isfinite(v) and -1.0 <= v <= 1.0 for v in thrust_body):
                return self._reject("thrust_body not finite or outside [-1, 1]")
            thrust_frd = tuple(float(v) for v in thrust_body)
        else:
            if not (math.isfinite(thrust) and -1.0 <= thrust <= 1.0):
                return self._reject("thrust not finite or outside [-1, 1]")
            thrust_frd = (0.0, 0.0, -float(thrust))  # multicopter fill_thrust: thrust_body[2] = -thrust
        isfinite = math.isfinite
        q_d = None
        if use_attitude:
            qw, qx, qy, qz = q
            n = (math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
                 if isfinite(qw) and isfinite(qx) and isfinite(qy) and isfinite(qz) else NAN)
            if not (isfinite(n) and abs(n - 1.0) <= 1e-3):
                return self._reject("attitude quaternion not unit")
            q_d = (qw / n, qx / n, qy / n, qz / n)  # quaternion_normalize, the norm just computed
        rates = None
        if use_rates:
            yaw_rate = NAN if type_mask & ATT_YAW_RATE_IGNORE else body_rates_frd[2]
            rates = (body_rates_frd[0], body_rates_frd[1], yaw_rate)
            if not (isfinite(rates[0]) and isfinite(rates[1])) or not (isfinite(yaw_rate) or math.isnan(yaw_rate)):
                return self._reject("body rates not finite")
        yaw_move = body_rates_frd[2] if not type_mask & ATT_YAW_RATE_IGNORE else NAN
        if use_attitude and not isfinite(yaw_move):
            yaw_move = NAN
        self._set_ocm(False, False, False, use_attitude, use_rates)
        self.ocm_t_s = t_s
        self.attitude_sp = (q_d, thrust_frd, yaw_move) if use_attitude else None
        self.rates_sp = (rates, thrust_frd) if use_rates else None
        self.counters["setpoints_accepted"] += 1
        return None

    def set_position_target_local_ned(self, t_s: float, frame: int, type_mask: int, pos: tuple,
                                      vel: tuple, acc: tuple, yaw: float, yaw_rate: float) -> Optional[str]:
        """SET_POSITION_TARGET_LOCAL_NED as PX4's receiver (LOCAL_NED and BODY_NED frames)."""
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            return self._reject(f"coordinate frame {frame} unsupported")
        if type_mask & POS_FORCE_SET and (type_mask & (POS_AX | POS_AY | POS_AZ)) != (POS_AX | POS_AY | POS_AZ):
            return self._reject("force setpoints are not supported")  # PX4: FORCE_SET with acceleration

        isfinite = math.isfinite
        p = (NAN if type_mask & POS_X else float(pos[0]), NAN if type_mask & POS_Y else float(pos[1]),
             NAN if type_mask & POS_Z else float(pos[2]))
        v = (NAN if type_mask & POS_VX else float(vel[0]), NAN if type_mask & POS_VY else float(vel[1]),
             NAN if type_mask & POS_VZ else float(vel[2]))
        a = (NAN if type_mask & POS_AX else float(acc[0]), NAN if type_mask & POS_AY else float(acc[1]),
             NAN if type_mask & POS_AZ else float(acc[2]))
        y = NAN if type_mask & POS_YAW else float(yaw)
        yr = NAN if type_mask & POS_YAW_RATE else float(yaw_rate)
        # Used fields must be finite: NaN means "ignored" only through the mask bits.
        for name, used, bits in (("position", p, POS_X | POS_Y | POS_Z), ("velocity", v, POS_VX | POS_VY | POS_VZ),
                                 ("acceleration", a, POS_AX | POS_AY | POS_AZ)):
            if type_mask & bits != bits and not (isfinite(used[0] + used[1] + used[2])) and any(
                    not type_mask & b and not isfinite(x) for x, b in zip(used, _BITS[bits])):
                return self._reject(f"{name} setpoint not finite")
        if (not type_mask & POS_YAW and not isfinite(y)) or (not type_mask & POS_YAW_RATE and not isfinite(yr)):
            return self._reject("yaw setpoint not finite")
        if frame == mavlink.MAV_FRAME_BODY_NED:
            if self.estimate is None:
                return self._reject("no attitude estimate for BODY_NED")
            p = (NAN, NAN, NAN)  # PX4: position forced NaN in BODY_NED
            _, _, heading = euler_from_quaternion(*self.estimate.q_ned_frd)
            c, s = math.cos(heading), math.sin(heading)
            if all(math.isfinite(x) for x in v[:2]):
                v = (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])
            if all(math.isfinite(x) for x in a):
                a = quaternion_rotate(*self.estimate.q_ned_frd, *a)
        has_p = isfinite(p[0]) or isfinite(p[1]) or isfinite(p[2])
        has_v = isfinite(v[0]) or isfinite(v[1]) or isfinite(v[2])
        has_a = isfinite(a[0]) or isfinite(a[1]) or isfinite(a[2])
        if not (has_p or has_v or has_a):
            return self._reject("position target with every field ignored")
        self._set_ocm(has_p, has_v, has_a, False, False)
        self.ocm_t_s = t_s
        self.trajectory_sp = (p, v, a, y, yr)
        self.counters["setpoints_accepted"] += 1
        return None

    def manual_control(self, t_s: float, x: float, y: float, z: float, r: float) -> None:
        """MANUAL_CONTROL (x, y, r in -1000..1000, z in 0..1000 for multicopters)."""
        vals = (x, y, z, r)
        if not all(math.isfinite(v) for v in vals):
            return
        self.manual = (max(-1.0, min(1.0, x / 1000.0)), max(-1.0, min(1.0, y / 1000.0)),
                       max(0.0, min(1.0, z / 1000.0)), max(-1.0, min(1.0, r / 1000.0)))
        self.manual_t_s = t_s

    def _set_ocm(self, position: bool, velocity: bool, acceleration: bool, attitude: bool, body_rate: bool) -> None:
        """offboard_control_mode's flags of an accepted setpoint (a new dict only when they change:
        a client streams the same kind of setpoint at the control rate)."""
        key = (position, velocity, acceleration, attitude, body_rate)
        if key != self._ocm_key or self.ocm is not self._ocm_dict:
            self.ocm = self._ocm_dict = dict(position=position, velocity=velocity, acceleration=acceleration,
                                             attitude=attitude, body_rate=body_rate)
            self._ocm_key = key

    _ocm_key = None
    _ocm_dict = None

    def _reject(self, why: str) -> str:
        self.counters["setpoints_rejected"] += 1
        return why

    # ------------------------------------------------------------------ modes

    def _enter(self, state: NavState, t_s: float, announce: bool = True) -> None:
        self._pos_out = None
        self.nav_state = state
        if self.failsafe and announce:
            self.failsafe = False
        est = self.estimate
        here = est.position_ned if est is not None else (0.0, 0.0, 0.0)
        yaw = euler_from_quaternion(*est.q_ned_frd)[2] if est is not None else 0.0
        self._hold = (tuple(here), yaw)
        self._carrot = list(here)
        self._phase = None
        if state is NavState.AUTO_TAKEOFF:
            alt = self._takeoff_alt_amsl
            # MIS_TAKEOFF_ALT (or param7, AMSL) above home, in the local frame
            self._takeoff_target_d = self.home_ned[2] - ((alt - self.home_alt_m) if alt is not None
                                                         else self.params["MIS_TAKEOFF_ALT"])
            self._takeoff_alt_amsl = None
        if state is NavState.AUTO_RTL:
            self._phase = "climb"
        self._descend = False

    def _failsafe_action(self, t_s: float, reason: str) -> None:
        action = int(self.params["COM_OBL_RC_ACT"]) if reason == "no offboard signal" else 5  # RC loss: Hold
        if action == 0:
            # Position mode; without sticks PX4 v1.15.2 (measured) shows POSCTL and descends at
            # ~0.7 m/s to the ground, lands and disarms
            self._enter(NavState.POSCTL, t_s, announce=False)
            self._descend = not self.manual_available(t_s)
            self.failsafe = True
            self.say(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated")
            return
        if action == 3:
            target = NavState.AUTO_RTL
        elif action == 4:
            target = NavState.AUTO_LAND
        elif action in (6, 7):
            self.say(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated")  # PX4's words (v1.15.2)
            self.disarm("Disarmed by failsafe")
            self._enter(NavState.AUTO_LOITER, t_s, announce=False)
            return
        else:
            target = NavState.AUTO_LOITER
        self._enter(target, t_s, announce=False)
        self.failsafe = True
        self.say(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated")  # PX4's words: the action shows in the mode

    # ------------------------------------------------------------------ control step

    def update(self, t_s: float, est: Estimate) -> tuple:
        """One control step at time ``t_s`` with the estimate; returns motor forces F1..F4 [N]."""
        last = self._last_update_s
        dt = 0.0 if last is None else t_s - last
        dt = dt if dt > 0.0 else 0.0  # max(0, dt), NaN included
        self._last_update_s = t_s
        self.t_s = t_s
        first = self.estimate is None
        self.estimate = est
        if first:
            self._enter(self.nav_state, t_s, announce=False)

        # Failsafes (Commander, checked every cycle; only armed: a disarmed PX4 stays in OFFBOARD
        # without setpoints, its heartbeat showing UNINIT, i.e. not armable)
        nav = self.nav_state
        if self.armed:
            if nav is _OFFBOARD and not self.offboard_available(t_s):
                self._failsafe_action(t_s, "no offboard signal")
            elif nav is _POSCTL and not self._descend and not self.manual_available(t_s):
                self._failsafe_action(t_s, "manual control lost")

        if not self.armed:
            self._idle()
            self.landed = self.land_detector.update(dt, False, 0.0, est.velocity_ned, est.rates_frd,
                                                    self.home_ned[2] - est.position_ned[2])
            return self.last_motor_forces

        q_sp, thrust_frd, rates_sp = self._setpoints(dt, est)
        if rates_sp is None:
            self.last_q_sp = q_sp
        else:
            q_sp = None  # the body-rate setpoint is flown: no attitude control
        thrust_norm = -thrust_frd[2] if math.isfinite(thrust_frd[2]) else self.last_thrust_norm
        thrust_norm = thrust_norm if thrust_norm < 1.0 else 1.0  # max(0, min(1, thrust_norm))
        thrust_norm = thrust_norm if thrust_norm > 0.0 else 0.0
        # AttitudeControl (unless body rates are commanded) -> RateControl (anti-windup from the
        # last allocation's saturation) -> ControlAllocator -> LandDetector, in one call
        was_landed = self.landed
        vz_sp = self.position_control.vel_sp[2] if self._pos_out is not None else NAN
        self.last_motor_forces, self.landed, self.last_rates_sp = self.inner_loop.step(
            dt, est.q_ned_frd, est.rates_frd, q_sp, self._yawspeed_ff, rates_sp, thrust_norm, was_landed,
            est.velocity_ned, self.home_ned[2] - est.position_ned[2], vz_sp)
        self.last_thrust_norm = thrust_norm

        if self.landed != was_landed:
            if self.landed:
                self._landed_since_s = t_s
                self.say(mavlink.MAV_SEVERITY_INFO, "Landing detected")
            else:
                self.say(mavlink.MAV_SEVERITY_INFO, "Takeoff detected")
        # Auto-disarm: after landing (COM_DISARM_LAND) or when never taking off (COM_DISARM_PRFLT)
        if self.landed:
            t_land, t_preflight = self.params["COM_DISARM_LAND"], self.params["COM_DISARM_PRFLT"]
            ever_flew = self._landed_since_s > self._armed_at_s
            limit = t_land if ever_flew else t_preflight
            if limit > 0 and t_s - max(self._landed_since_s, self._armed_at_s) >= limit:
                self.disarm("Disarmed by landing" if ever_flew else "Disarmed by auto preflight disarming")
                self._idle()
                if self.nav_state in (NavState.AUTO_LAND, NavState.AUTO_RTL):
                    # PX4 v1.15.2 (measured): landed and disarmed after LAND, the heartbeat shows
                    # AUTO.LOITER (Hold) and STANDBY, ready to arm again
                    self._enter(NavState.AUTO_LOITER, t_s, announce=False)
        return self.last_motor_forces

    def _idle(self) -> None:
        self._pos_out = None
        self.rate_control.reset()
        self.position_control.reset()
        self.allocator.clear_saturation()
        self.last_motor_forces = (0.0, 0.0, 0.0, 0.0)
        self.last_thrust_norm = 0.0

    _yawspeed_ff = 0.0
    _descend = False
    _pos_out = None
    _pos_dt = 0.0
    _pos_count = 0

    def _setpoints(self, dt: float, est: Estimate):
        """(q_sp, thrust_body_frd, rates_sp or None) for the current navigation state."""
        self._yawspeed_ff = 0.0
        if self.nav_state is _OFFBOARD:
            if self.ocm["body_rate"] and self.rates_sp is not None:
                rates, thrust = self.rates_sp
                return None, thrust, rates
            if self.ocm["attitude"] and self.attitude_sp is not None:
                q_d, thrust, yaw_move = self.attitude_sp
                self._yawspeed_ff = yaw_move if math.isfinite(yaw_move) else 0.0
                return q_d, thrust, None
            if self.trajectory_sp is not None:
                pos, vel, acc, yaw, yawspeed = self.trajectory_sp
                return self._position_control(dt, est, pos, vel, acc, yaw, yawspeed)
        pos, vel, yaw, yawspeed = self._auto_setpoint(dt, est)
        return self._position_control(dt, est, pos, vel, (NAN, NAN, NAN), yaw, yawspeed)

    def _position_control(self, dt, est, pos, vel, acc, yaw, yawspeed):
        """PositionControl at 1/POSITION_CONTROL_DECIMATION of the control rate, output held.

        On the ground, PX4's TakeoffHandling keeps the motors at idle (zero thrust, level)
        until the setpoint asks to climb: a position setpoint more than 0.2 m above the
        vehicle or an upward velocity setpoint. Without it, holding "position z = 0" on the
        ground would spin the motors up to hover thrust and the vehicle would never count
        as landed. Once the land detector says "maybe landed", thrust goes to idle the same
        way (PX4 zeroes the thrust setpoint then, to confirm the landing).
        """
        ld = self.land_detector
        if self.landed or ld.maybe_landed or ld.ground_contact:
            d = est.position_ned[2]
            climb = (math.isfinite(pos[2]) and pos[2] < d - 0.2) or (math.isfinite(vel[2]) and vel[2] < -0.1) \
                or (math.isfinite(acc[2]) and acc[2] < -0.5)
            if not climb:
                self.position_control.reset()
                self._pos_out = None
                _, _, heading = euler_from_quaternion(*est.q_ned_frd)
                c, s = math.cos(0.5 * heading), math.sin(0.5 * heading)
                self._yawspeed_ff = 0.0
                return (c, 0.0, 0.0, s), (0.0, 0.0, 0.0), None
        self._pos_dt += dt
        self._pos_count += 1
        if self._pos_out is None or self._pos_count >= POSITION_CONTROL_DECIMATION:
            _, _, heading = euler_from_quaternion(*est.q_ned_frd)
            q_sp, thrust_norm, _ = self.position_control.update(
                self._pos_dt if self._pos_out is not None else dt, est.position_ned, est.velocity_ned,
                pos, vel, acc, yaw, yawspeed, heading)
            self._pos_out = (q_sp, (0.0, 0.0, -thrust_norm), None)
            self._pos_dt, self._pos_count = 0.0, 0
        self._yawspeed_ff = yawspeed if math.isfinite(yawspeed) else 0.0
        return self._pos_out

    def _move_carrot(self, dt: float, target, speed: float) -> bool:
        """Move the carrot toward ``target`` at ``speed``; True once it is there."""
        c = self._carrot
        d = [t - x for t, x in zip(target, c)]
        dist = math.sqrt(sum(v * v for v in d))
        step = speed * dt
        if dist <= step or dist < 1e-9:
            self._carrot = list(target)
            return True
        self._carrot = [x + v * step / dist for x, v in zip(c, d)]
        return False

    def _near(self, est: Estimate, target, radius: float) -> bool:
        return math.dist(est.position_ned, target) < radius

    def _auto_setpoint(self, dt: float, est: Estimate):
        """Navigator: (pos_sp, vel_sp, yaw_sp, yawspeed_sp) for the auto modes and POSCTL."""
        hold_pos, hold_yaw = self._hold
        state = self.nav_state
        if state is NavState.AUTO_TAKEOFF:
            target = (hold_pos[0], hold_pos[1], self._takeoff_target_d)
            there = self._move_carrot(dt, target, self.params["MPC_TKO_SPEED"])
            if there and self._near(est, target, TAKEOFF_ACCEPTANCE_M):
                self._enter(NavState.AUTO_LOITER, est.t_s)
                self._hold = (target, hold_yaw)
                self._carrot = list(target)
                return target, (0.0, 0.0, 0.0), hold_yaw, NAN
            return tuple(self._carrot), (NAN, NAN, NAN), hold_yaw, NAN
        if state is NavState.AUTO_LAND:
            return (hold_pos[0], hold_pos[1], NAN), (NAN, NAN, self.params["MPC_LAND_SPEED"]), hold_yaw, NAN
        if state is NavState.AUTO_RTL:
            return self._rtl_setpoint(dt, est, hold_yaw)
        if state is NavState.POSCTL:
            if self._descend:  # the offboard-loss failsafe without sticks (see _failsafe_action)
                return (hold_pos[0], hold_pos[1], NAN), (NAN, NAN, self.params["MPC_LAND_SPEED"]), hold_yaw, NAN
            x, y, z, r = self.manual
            _, _, heading = euler_from_quaternion(*est.q_ned_frd)
            c, s = math.cos(heading), math.sin(heading)
            vmax = self.params["MPC_VEL_MANUAL"]
            vz = (0.5 - z) * 2.0 * (self.params["MPC_Z_VEL_MAX_UP"] if z > 0.5 else self.params["MPC_Z_VEL_MAX_DN"])
            vn, ve = (c * x - s * y) * vmax, (s * x + c * y) * vmax
            yawspeed = r * math.radians(self.params["MC_YAWRATE_MAX"])
            if abs(x) < 0.05 and abs(y) < 0.05 and abs(z - 0.5) < 0.05:
                return tuple(self._carrot), (0.0, 0.0, 0.0), NAN, yawspeed
            self._carrot = list(est.position_ned)
            return (NAN, NAN, NAN), (vn, ve, vz), NAN, yawspeed
        # AUTO.LOITER (Hold): fly to / hold the hold position
        self._move_carrot(dt, hold_pos, self.params["MPC_XY_CRUISE"])
        return tuple(self._carrot), (NAN, NAN, NAN), hold_yaw, NAN

    def _rtl_setpoint(self, dt: float, est: Estimate, yaw: float):
        """Return: climb to RTL_RETURN_ALT, fly home at MPC_XY_CRUISE, land."""
        if self._phase == "climb":
            # PX4: climb to RTL_RETURN_ALT, or stay at the current altitude if higher
            target = (self._carrot[0], self._carrot[1],
                      min(self._hold[0][2], self.home_ned[2] - self.params["RTL_RETURN_ALT"]))
            if self._move_carrot(dt, target, self.params["MPC_Z_VEL_MAX_UP"]) and self._near(est, target, 1.0):
                self._phase = "return"
            return tuple(self._carrot), (NAN, NAN, NAN), yaw, NAN
        if self._phase == "return":
            target = (self.home_ned[0], self.home_ned[1], self._carrot[2])
            if self._move_carrot(dt, target, self.params["MPC_XY_CRUISE"]) and self._near(est, target, 1.0):
                self._phase = "land"
            return tuple(self._carrot), (NAN, NAN, NAN), yaw, NAN
        return (self.home_ned[0], self.home_ned[1], NAN), (NAN, NAN, self.params["MPC_LAND_SPEED"]), yaw, NAN


_BITS = {POS_X | POS_Y | POS_Z: (POS_X, POS_Y, POS_Z), POS_VX | POS_VY | POS_VZ: (POS_VX, POS_VY, POS_VZ),
         POS_AX | POS_AY | POS_AZ: (POS_AX, POS_AY, POS_AZ)}

_COMMANDS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: Autopilot._cmd_arm_disarm,
    mavlink.MAV_CMD_DO_SET_MODE: Autopilot._cmd_set_mode,
    mavlink.MAV_CMD_NAV_TAKEOFF: Autopilot._cmd_takeoff,
    mavlink.MAV_CMD_NAV_LAND: Autopilot._cmd_land,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: Autopilot._cmd_rtl,
    mavlink.MAV_CMD_NAV_LOITER_UNLIM: Autopilot._cmd_loiter,
    mavlink.MAV_CMD_DO_FLIGHTTERMINATION: Autopilot._cmd_termination,
    mavlink.MAV_CMD_DO_REPOSITION: Autopilot._cmd_reposition,
}

#: Commands the autopilot logic itself executes (the server handles the MAVLink-module ones).
AUTOPILOT_COMMANDS = frozenset(_COMMANDS)
