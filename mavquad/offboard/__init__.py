"""The Python API for offboard mission scripts: a controller of the thesis flying a vehicle
over MAVLink, handing control back to the autopilot on exit, error or Ctrl-C.

    from mavquad.offboard import Offboard
    from mavquad.control.pid import PIDController
    from mavquad.tlog import TlogWriter
    with TlogWriter("runs/x/flight.tlog") as tlog, Offboard("udpin:0.0.0.0:14540", tlog=tlog) as ob:
        ob.arm()                                   # waits (bounded) until the autopilot accepts
        ob.takeoff(2.5)                            # height above home
        ob.start(PIDController(ob.vehicle), interface="attitude")
        ob.fly_to((1.0, 1.0, 1.0), hold_s=5.0)     # thesis frame, relative to where offboard began
        ob.land()

Waypoints are in the thesis frame (x east, y north, z up) relative to the point where
offboard control began. The control loop runs at ``rate_hz`` on the wall clock, or — against
the embedded SITL in lockstep — one step per setpoint, on the vehicle's clock (each step
ends with the vehicle's ODOMETRY). The flavour comes from the HEARTBEAT: PX4 (OFFBOARD,
MPC_THR_HOVER) or ArduPilot (GUIDED with GUID_OPTIONS bit 3, MOT_THST_HOVER; see
``link/ardupilot.py``).

Entering and leaving control is one state machine with no gaps (``VehicleActions.command``): every
command is sent, re-sent when its ACK does not come, and confirmed by the ACK *or* by the
heartbeat showing its effect (a lost ACK is not a failure); while the bridge is streaming,
the stream goes on at the control rate during every wait (PX4 drops OFFBOARD after
COM_OF_LOSS_T without it). Setpoints stream for ``PRESTREAM_S`` before OFFBOARD is asked for.

The bridge watches the vehicle every step: if it leaves the bridge's mode (OFFBOARD / GUIDED)
or disarms for any reason the bridge did not cause — a pilot's mode change, a failsafe — the
bridge stops streaming at once, sends no mode command and raises :class:`VehicleTakeover`.
A pilot's choice is never overridden.

Safety (every step): telemetry older than ``telemetry_timeout_s`` (or only non-finite), a
position outside the geofence box around the offboard origin, a measured tilt beyond
``max_attitude_deg`` (loss of control), a lost link, or any exception → control handed back
(Hold, or Land if ``on_abort="land"``), confirmed, and said so; setpoints are limited to
``max_tilt_deg`` and ``max_thrust_norm`` before they are sent. The ``position``
interface (controller ``autopilot``: the autopilot's own position controller as the baseline)
sends the reference as SET_POSITION_TARGET_LOCAL_NED instead, with the same take-off, watch and
hand-back; the autopilot limits its own tilt and thrust then. From the moment the bridge arms
a vehicle until it has landed and disarmed, or handed back and confirmed, every exit path
hands back — or says plainly that it could not.

``Offboard`` is made of a few parts with one job each, as MAVSDK's plugins around one system
(``mavquad/offboard/bridge.py`` says which, and how they wait together):

    streams.py   LinkStreams            the telemetry asked for at connect and before arming, and checked
    actions.py   VehicleActions         arm, take off, mode changes, land: commands sent without gaps
    session.py   OffboardSession        hover thrust, start / hold, the controller stepped, limited, sent
    watch.py     SafetyWatch            takeover, the safety rules, the hand-back (Safety and its errors)
    external.py  ExternalPositionFeed   poses to the estimator, the parameters it needs, restored
"""

from __future__ import annotations

from mavquad.offboard.actions import (HOME_POSITION, HOVER_STILL_M_S, MAV_CMD_COMPONENT_ARM_DISARM,
                                      MAV_CMD_DO_SET_MODE, MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF,
                                      MAV_CMD_REQUEST_MESSAGE, MAV_RESULT_FAILED, MAV_RESULT_IN_PROGRESS,
                                      MAV_RESULT_TEMPORARILY_REJECTED, TAKEOFF_HOLD_SETTLED_S, VehicleActions)
from mavquad.offboard.bridge import MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4, Offboard
from mavquad.offboard.external import (EXTERNAL_ENGAGE_S, EXTERNAL_HANDOVER_S, EXTERNAL_PRESTREAM_S, TRUTH_WAIT_S,
                                       ExternalPositionFeed)
from mavquad.offboard.session import (ATTITUDE_TARGET, HOVER_MEASURE_S, HOVER_SETTLE_S, LOCKSTEP_LOST_S,
                                      LOCKSTEP_RESEND_S, PRESTREAM_S, OffboardSession)
from mavquad.offboard.streams import (HIGHRES_IMU, MAV_CMD_SET_MESSAGE_INTERVAL, MAV_RESULT_ACCEPTED,
                                      SERVO_OUTPUT_RAW, TRIMMED_STREAMS, LinkStreams)
from mavquad.offboard.watch import (HEARTBEAT_CONFIRM_S, MAV_LANDED_STATE_ON_GROUND, SAFETY_ARMED, Safety,
                                    SafetyAbort, SafetyWatch, VehicleTakeover)
# importable from here as they were from mavquad/offboard.py before it was split into parts
from mavquad.control.rates import rate_setpoint_from_torque
from mavquad.control.types import AttitudeTarget, Reference, State
from mavquad.frames import euler_from_quaternion, quaternion_from_euler
from mavquad.link import ardupilot, external_pose, px4
from mavquad.link.connection import RESULT_NAMES, Connection, LinkError, LinkLost
from mavquad.link.external_pose import ExternalPosition, Pose
from mavquad.link.setpoints import ATTITUDE_MASK, SetpointError, attitude_setpoint, position_setpoint
from mavquad.offboard.watch import log
from mavquad.vehicle import THESIS_QUADROTOR, QuadrotorParams
