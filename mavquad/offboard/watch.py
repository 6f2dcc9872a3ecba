"""The safety watch: who has the vehicle, whether it is safe to go on flying it, and handing it back.

It answers three questions, every control step and every tick of a wait:

* **Is the vehicle still the bridge's?** ``allowed_modes`` are the custom modes it may be in
  while the bridge has it (the parts that change the mode set them). Any other mode, or a
  disarm, that the bridge did not cause (a pilot's mode change, a failsafe) is a takeover: the
  stream stops at once, no mode command is sent, :class:`VehicleTakeover` is raised. A pilot's
  choice is never overridden.
* **Is it safe to go on?** (:meth:`SafetyWatch.check_step`) telemetry older than
  ``telemetry_timeout_s`` (or only non-finite), a position outside the geofence, a measured tilt
  beyond ``max_attitude_deg``, a TIMESYNC round trip beyond ``max_latency_ms``: :class:`SafetyAbort`.
* **Who gets it back?** (:meth:`SafetyWatch.hand_back`) a mode the autopilot flies by itself
  (Hold, or Land), confirmed by the vehicle, unless someone else already has it.

As MAVSDK has no plugin for this (its users write it), it sits beside the others: it reads the
link's telemetry and, to hand back, stops the session's stream and sends through the vehicle
actions (``mavquad/offboard/actions.py``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Optional

from mavquad.control.types import State
from mavquad.link.connection import LinkError
from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("mavquad.offboard")

SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MAV_LANDED_STATE_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
HEARTBEAT_CONFIRM_S = 3.0  # an ACCEPTED mode change must show in the (1 Hz) heartbeat within this


class SafetyAbort(RuntimeError):
    """The flight was stopped by a safety rule; control went back to the autopilot."""


class VehicleTakeover(RuntimeError):
    """The vehicle left the bridge's control for a reason the bridge did not cause (a pilot's mode
    change, a failsafe, a disarm): the bridge stopped streaming and sent no mode command."""


@dataclass(frozen=True)
class Safety:
    geofence_m: float = 20.0  # half-size of the box around the offboard origin (each axis; z above it)
    max_tilt_deg: float = 35.0
    max_thrust_norm: float = 0.9
    telemetry_timeout_s: float = 0.5
    # Measured tilt beyond this is a loss of control (PX4's failure detector FD_FAIL_R/P: 60°):
    # hand back rather than fly a flipped or crashed vehicle to the end of the mission.
    max_attitude_deg: float = 60.0
    on_abort: str = "hold"  # "hold" or "land"
    # Hand back when the link's TIMESYNC round trip exceeds this [ms] (None: no limit), see
    # mavquad.link.quality.LinkQuality.latency_exceeded: a controller steering on old state.
    max_latency_ms: Optional[float] = None

    def __post_init__(self) -> None:
        if self.on_abort not in ("hold", "land"):
            raise ValueError(f"on_abort must be 'hold' or 'land', got {self.on_abort!r}")
        for name in ("geofence_m", "max_tilt_deg", "max_thrust_norm", "telemetry_timeout_s", "max_attitude_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"safety {name} must be a positive number, got {v!r}")
        if self.max_latency_ms is not None and not (math.isfinite(self.max_latency_ms) and self.max_latency_ms > 0):
            raise ValueError(f"safety max_latency_ms must be a positive number, got {self.max_latency_ms!r}")


class SafetyWatch:
    """The watch over one :class:`~mavquad.offboard.Offboard`'s vehicle (``ob``: its link, flavour,
    ``safety`` and clocks; its session's state and stream; its actions' commands)."""

    def __init__(self, ob) -> None:
        self._ob = ob
        #: the bridge armed the vehicle and has not yet seen it disarmed or handed it back
        self.in_control = False
        #: custom modes the vehicle may be in while the bridge has it; None: not watched
        self.allowed_modes: Optional[frozenset] = None
        #: (custom mode, deadline): a mode switch the autopilot ACCEPTED that its heartbeat has yet to show
        self.confirm_mode: Optional[tuple] = None
        self.taken_over: Optional[str] = None
        #: what the last hand-back did: {"mode": "HOLD"|"LAND"|"BRAKE"|"DISARM"|None, "confirmed": bool, "why": str}
        self.hand_back_result: Optional[dict] = None
        self._tilt_cache = None

    # ------------------------------------------------------------------ every step, every tick
    def check_step(self) -> State:
        """Before a control step (the link just read): the vehicle still the bridge's, the state
        fresh, inside the geofence and not tilted beyond the failure detector's limit. Returns the
        state to fly on; raises VehicleTakeover or SafetyAbort."""
        ob = self._ob
        link, t, safety = ob.link, ob.link.telemetry, ob.safety
        if not ob.lockstep:
            stale = time.monotonic() - t.last_state_wall_s
            if safety.max_latency_ms is not None:
                why = link.quality.latency_exceeded(safety.max_latency_ms)
                if why:
                    raise SafetyAbort(why)
        else:
            stale = (t.odometry_time_us - t.state_time_us) * 1e-6
        allowed = self.allowed_modes
        if allowed is not None and (t.custom_mode not in allowed or not t.base_mode & SAFETY_ARMED):
            self.vehicle_left()
        if self.confirm_mode is not None:
            self._confirm_heartbeat()
        if stale > safety.telemetry_timeout_s:
            if t.dropped_total:
                raise SafetyAbort(f"non-finite telemetry: no valid state for {stale:.2f} s ("
                                  + ", ".join(f"{n} {k}" for k, n in sorted(t.dropped.items()))
                                  + " messages with non-finite or out-of-range fields dropped)")
            raise SafetyAbort(f"no telemetry for more than {safety.telemetry_timeout_s:g} s")
        state = ob.session.state()
        fence = safety.geofence_m
        x, y, z = state.position_m
        if not (abs(x) <= fence and abs(y) <= fence and abs(z) <= fence):  # NaN fails too
            raise SafetyAbort(f"geofence: {tuple(round(v, 2) for v in state.position_m)} m is outside the "
                              f"{fence:g} m box around the offboard origin")
        phi, theta, _ = state.euler_rad
        cos_tilt = math.cos(phi) * math.cos(theta)
        if not cos_tilt > self._cos_max_attitude(safety):  # not far inside the limit (or NaN): the exact rule decides
            tilt_deg = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))
            if not tilt_deg <= safety.max_attitude_deg:
                raise SafetyAbort(f"loss of control: the vehicle is tilted {tilt_deg:.1f}°, beyond "
                                  f"{safety.max_attitude_deg:g}° (as PX4's failure detector FD_FAIL_R/P)")
        return state

    def _cos_max_attitude(self, safety: Safety) -> float:
        """cos of the failure detector's tilt + 1e-9 (the margin sends every case near the boundary
        to the exact degree rule), computed again only when ``safety`` changes."""
        c = self._tilt_cache
        if c is None or c[0] is not safety:
            c = self._tilt_cache = (safety, math.cos(math.radians(safety.max_attitude_deg)) + 1e-9)
        return c[1]

    def check(self) -> None:
        """The vehicle is still in a mode the bridge has it in, and armed; else VehicleTakeover."""
        allowed = self.allowed_modes
        if allowed is None:
            return
        t = self._ob.telemetry
        if t.custom_mode not in allowed or not t.base_mode & SAFETY_ARMED:
            self.vehicle_left()

    def vehicle_left(self) -> None:
        """Someone else has the vehicle: stop the stream, say so, send nothing, raise VehicleTakeover."""
        ob = self._ob
        t = ob.telemetry
        ap = ob._ap
        allowed = self.allowed_modes or ()
        ob.session.active = False  # no setpoint after this one
        self.allowed_modes = None
        self.in_control = False  # nothing to hand back: the vehicle is in someone else's hands
        mode = ap.mode_name(t.custom_mode)
        offboard = ap.custom_mode(ap.OFFBOARD_MODE)
        expected = ap.OFFBOARD_MODE if offboard in allowed else "/".join(sorted(ap.mode_name(m) for m in allowed))
        if not t.armed:
            why = f"vehicle disarmed (now {mode}; by the pilot, a failsafe or the autopilot)"
        else:
            why = f"vehicle left {expected}: now {mode} (pilot or failsafe)"
        self.taken_over = why + ob.link.last_words()
        log.warning("%s; the bridge stopped streaming and sent no mode command", self.taken_over)
        raise VehicleTakeover(self.taken_over)

    def confirm_by_heartbeat(self, mode: int) -> None:
        """The autopilot ACCEPTED a switch to ``mode`` (PX4 switches before it ACKs; its 1 Hz
        heartbeat shows it up to a second later): until the heartbeat shows it the old mode stays
        allowed, after HEARTBEAT_CONFIRM_S it does not."""
        self.confirm_mode = (mode, self._ob._clock() + HEARTBEAT_CONFIRM_S)

    def _confirm_heartbeat(self) -> None:
        """After an ACCEPTED mode switch: narrow the allowed modes once the heartbeat shows it."""
        ob = self._ob
        mode, deadline = self.confirm_mode
        if ob.telemetry.custom_mode == mode:
            self.allowed_modes = frozenset((mode,))
            self.confirm_mode = None
        elif ob._clock() > deadline:
            self.confirm_mode = None
            raise LinkError(f"the autopilot accepted {ob._ap.mode_name(mode)} but its heartbeat did not show it "
                            f"within {HEARTBEAT_CONFIRM_S:g} s (it shows {ob._ap.mode_name(ob.telemetry.custom_mode)})")

    # ------------------------------------------------------------------ the way out
    def hand_back(self, why: str) -> dict:
        """Stop offboard control: Hold (or Land), confirmed by the vehicle, and say why. Never
        overrides a mode the bridge did not set. Returns (and keeps) what was done."""
        ob = self._ob
        ap = ob._ap
        t = ob.telemetry
        actions = ob.actions
        ob.session.active = False
        allowed, self.allowed_modes = self.allowed_modes, None
        want = ap.LAND_MODE if ob.safety.on_abort == "land" else ap.HOLD_MODE
        result = {"mode": None, "confirmed": False, "why": why}
        self.hand_back_result = result
        try:
            if allowed is not None and t.custom_mode not in allowed:
                result["why"] = why + f" (the vehicle is in {ap.mode_name(t.custom_mode)}, not the bridge's mode: " \
                                      "nothing sent)"
                log.warning("not handing back: %s", result["why"])
                result["confirmed"] = True
                return result
            if not t.armed:
                result.update(mode="DISARMED", confirmed=True)
                return result
            if t.landed_state == MAV_LANDED_STATE_ON_GROUND and t.custom_mode != ap.custom_mode(ap.OFFBOARD_MODE):
                log.warning("handing control back (on the ground: disarming): %s", why)
                result["mode"] = "DISARM"
                actions.command("disarming", MAV_CMD_COMPONENT_ARM_DISARM, (0,), confirmed=lambda: not t.armed)
                result["confirmed"] = True
                return result
            if t.custom_mode == ap.custom_mode(want) or (want == ap.HOLD_MODE
                                                          and t.custom_mode == ap.custom_mode(ap.LAND_MODE)):
                result.update(mode=ap.mode_name(t.custom_mode), confirmed=True)  # already flying itself
                log.warning("handing control back (%s, already set): %s", result["mode"], why)
                return result
            log.warning("handing control back to the autopilot (%s): %s", want, why)
            result["mode"] = want
            if want == ap.LAND_MODE:
                actions.enter_land()
            else:
                actions.set_mode(want)
            result["confirmed"] = True
            self.in_control = False
        except (LinkError, VehicleTakeover) as e:
            result["error"] = str(e)
            fs = ("PX4's offboard-loss failsafe (COM_OF_LOSS_T, then COM_OBL_RC_ACT)" if ob.flavour == "px4"
                  else "ArduPilot's GUID_TIMEOUT / its failsafes")
            log.error("could NOT confirm the hand-back (%s): %s — the vehicle is left to %s", want, e, fs)
        return result
