"""ArduCopter's side of the handshakes (GUIDED), from ``protocol/ARDUPILOT_GUIDED.md``.

Differences from PX4 that matter to a thesis controller:
* there is no OFFBOARD mode: setpoints are flown in GUIDED, which must be entered *before*
  the takeoff (NAV_TAKEOFF works only in GUIDED, armed);
* SET_ATTITUDE_TARGET's ``thrust`` is a climb-rate demand unless GUID_OPTIONS has bit 3
  (value 8): only then is it collective thrust 0..1 as the controllers need. We refuse to
  fly without it, or set it when the user consents (``allow_param_change``);
* newtons map to 0..1 through MOT_THST_HOVER (PX4: MPC_THR_HOVER);
* arming is refused for the first ~40 s after boot ("Need Position Estimate"): we retry,
  reading STATUSTEXT, within a bound;
* targets expire after GUID_TIMEOUT (3 s): the streamer runs far faster than that;
* it streams nothing until asked (SRx_* = 0): ``TELEMETRY_STREAMS`` is what the bridge asks
  for with SET_MESSAGE_INTERVAL, checked against what arrives;
* a NaN in an unused COMMAND_LONG parameter kills its SITL (floating point exception):
  every parameter sent here is a number (``Connection.send_command`` pads with 0).

Flown against a real ArduCopter 4.7.0-dev SITL by ``tests/test_real_arducopter.py``.
"""

from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import common as mavlink
from mavquad.link.connection import Connection, LinkError

MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
         "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16, "BRAKE": 17,
         "THROW": 18, "SMART_RTL": 21, "GUIDED_NOGPS": 20}
OFFBOARD_MODE = "GUIDED"
HOLD_MODE = "BRAKE"  # holds position with no pilot input (LOITER would follow the throttle stick)
LAND_MODE = "LAND"
TAKEOFF_MODES = ("GUIDED",)
#: message id -> rate [Hz] the bridge asks for: the state (ATTITUDE_QUATERNION,
#: LOCAL_POSITION_NED), home and height above home, landed state, motor outputs, the
#: autopilot's own thrust (hover measurement). HIGHRES_IMU only when a controller needs
#: the acceleration (``EXTRA_STREAMS``).
TELEMETRY_STREAMS = {mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 100.0,
                     mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 100.0,
                     mavlink.MAVLINK_MSG_ID_HOME_POSITION: 1.0, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
                     mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
                     mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0, mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0}
#: The simulator's ground truth: ArduPilot SITL streams SIM_STATE when asked (~15 Hz measured for 20 Hz);
#: a real vehicle has no simulator and sends none.
TRUTH_STREAMS = {mavlink.MAVLINK_MSG_ID_SIM_STATE: 20.0}
EXTRA_STREAMS = {"acceleration": {mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 100.0}}
#: what the bridge cannot fly without: it waits for these, and names any that never come
REQUIRED_STREAMS = {mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "ATTITUDE_QUATERNION",
                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED"}
GUID_OPTIONS_THRUST_AS_THRUST = 8
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF


#: EK3_SRCn_* value of ExternalNav; VISO_TYPE of a MAVLink source (VISION_POSITION_ESTIMATE)
EK3_SRC_EXTNAV = 6
VISO_TYPE_MAVLINK = 1


def external_position_params(source) -> list:
    """What EKF3 needs to fly on ``source`` (VISION_POSITION_ESTIMATE): a MAVLink visual-odometry
    backend (VISO_TYPE) and ExternalNav as source set 1's horizontal position, height and yaw, all
    at boot (measured on ArduCopter 4.7.0-dev SITL: VISO_TYPE set at run time gives "PreArm:
    VisOdom: out of memory", the backend is made at boot; booted with VISO_TYPE 1, EK3_SRC1_* switched
    from GPS to ExternalNav at run time did not engage, EKF3 "stopped aiding" 13 s later; booted with
    all of them, "EKF3 IMU0 is using external nav data" 3 s after boot, its estimate within 5 mm of
    the truth); for the sim-truth relay its latency (VISO_DELAY_MS, read as it flies)."""
    from mavquad.link.external_pose import need_equal

    needs = [need_equal("VISO_TYPE", VISO_TYPE_MAVLINK, "MAVLink visual odometry", at_boot=True),
             need_equal("EK3_SRC1_POSXY", EK3_SRC_EXTNAV, "horizontal position: ExternalNav", at_boot=True),
             need_equal("EK3_SRC1_POSZ", EK3_SRC_EXTNAV, "height: ExternalNav", at_boot=True),
             need_equal("EK3_SRC1_YAW", EK3_SRC_EXTNAV, "yaw: ExternalNav", at_boot=True)]
    if source.relay is not None:
        # its stock 10 ms stands for the transport; the relay's own latency comes on top
        needs.append(need_equal("VISO_DELAY_MS", round(source.latency_ms) + 10, "the relay's latency + 10 ms [ms]",
                                tolerance=0.5))
        # not VISO_POS_M_NSE: set to 0.05 at run time (stock 0.2), ArduCopter SITL aborted with a floating
        # point exception within 0.1 s, twice in two tries
    return needs


def external_position_engaged(telemetry, source) -> bool:
    """EKF3 fuses the external position: it says so ("EKF3 IMU0 is using external nav data"). Its
    estimate alone cannot tell: on the SITL the GNSS estimate already sits within 2 cm of the truth,
    and after a source switch EKF3 dead-reckons for seconds before it reports "stopped aiding"."""
    return any("using external nav" in text for _, text in telemetry.statustexts)


_NAMES = {n: name for name, n in MODES.items()}


def custom_mode(name: str) -> int:
    return MODES[name]


def mode_name(custom: int) -> str:
    return _NAMES.get(custom, f"mode {custom}")


def current_mode(link: Connection) -> str:
    return mode_name(link.telemetry.custom_mode)


def set_mode_params(link: Connection, name: str) -> tuple:
    return (1, MODES[name])  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ArduCopter's mode number


def takeoff_params(link: Connection, altitude_m: float) -> tuple:
    return (0.0,) * 6 + (altitude_m,)  # GUIDED take-off: param7 is the height above home


def set_mode(link: Connection, name: str, timeout_s: float = 3.0) -> None:
    number = MODES[name]
    link.require(MAV_CMD_DO_SET_MODE, *set_mode_params(link, name), what=f"mode {name}")
    link.wait_for(lambda: link.telemetry.custom_mode == number, timeout_s, f"the heartbeat to show {name}")


def check_thrust_semantics(link: Connection, allow_param_change: bool) -> None:
    """Make sure ``thrust`` means collective thrust (GUID_OPTIONS bit 3), or refuse."""
    options = int(link.param_get("GUID_OPTIONS"))
    if options & GUID_OPTIONS_THRUST_AS_THRUST:
        return
    if not allow_param_change:
        raise LinkError(f"ArduPilot GUID_OPTIONS = {options}: SET_ATTITUDE_TARGET thrust would be read as a climb "
                        f"rate, not a thrust. Set GUID_OPTIONS to {options | 8} (bit 3, "
                        "SetAttitudeTarget_ThrustAsThrust) or let mavquad set it (--allow-param-change)")
    got = int(link.param_set("GUID_OPTIONS", options | GUID_OPTIONS_THRUST_AS_THRUST))
    if not got & GUID_OPTIONS_THRUST_AS_THRUST:
        raise LinkError(f"ArduPilot did not accept GUID_OPTIONS = {options | 8} (it reports {got})")


def hover_thrust_norm(link: Connection) -> float:
    value = link.param_get("MOT_THST_HOVER")
    if not (math.isfinite(value) and 0.05 < value < 0.95):
        raise LinkError(f"implausible MOT_THST_HOVER = {value!r}")
    return value


def arm(link: Connection, timeout_s: float = 90.0, clock=time.monotonic) -> None:
    """Arm, retrying while the EKF is not ready (ArduPilot refuses for ~40 s after boot)."""
    deadline = clock() + timeout_s
    while True:
        result = link.command(MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            link.wait_for(lambda: link.telemetry.armed, 3.0, "the heartbeat to show armed")
            return
        if clock() > deadline:
            raise LinkError(f"arming refused for {timeout_s:g} s{link._last_words()}")
        link.poll(2.0)


def takeoff(link: Connection, altitude_m: float, timeout_s: float = 60.0) -> None:
    set_mode(link, "GUIDED")
    link.require(MAV_CMD_NAV_TAKEOFF, *takeoff_params(link, altitude_m), what="takeoff")
    t = link.telemetry
    link.wait_for(lambda: (t.height_above_home_m() or 0.0) > altitude_m - 0.3, timeout_s,
                  f"the takeoff to {altitude_m:g} m above home")


def land(link: Connection, timeout_s: float = 90.0, wait_disarm: bool = True) -> None:
    set_mode(link, "LAND")
    if wait_disarm:
        link.wait_for(lambda: not link.telemetry.armed, timeout_s, "landing and auto-disarm")
