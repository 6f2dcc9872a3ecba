"""The vehicle actions: the commands that change what the vehicle does, sent without gaps.

MAVSDK's action plugin (arm, takeoff, land, set mode) with its command sender in one: every
command goes through :meth:`VehicleActions.command`, which sends it, re-sends it when its ACK
does not come, and takes it as done on the ACK *or* on the heartbeat showing its effect (a lost
ACK is not a failure). Its waits are the bridge's (``Offboard._wait``): the setpoint stream, the
pose forwarder and the safety watch go on during every one of them.

The actions tell the safety watch which modes the vehicle may be in as they change them
(``SafetyWatch.allowed_modes``), and that the bridge has the vehicle from the first arming
request on (``in_control``).
"""

from __future__ import annotations

import logging
import math
from typing import Callable, Optional

from mavquad.link import px4
from mavquad.link.connection import RESULT_NAMES, LinkError, LinkLost
from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("mavquad.offboard")

HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
MAV_CMD_REQUEST_MESSAGE = mavlink.MAV_CMD_REQUEST_MESSAGE
MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
MAV_CMD_NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
MAV_CMD_NAV_LAND = mavlink.MAV_CMD_NAV_LAND
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
MAV_RESULT_TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_FAILED = mavlink.MAV_RESULT_FAILED
_RESULTS_NOT_NOW = (MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_FAILED)  # refusals worth retrying
_COMMAND_RETRY_S = 0.5  # PX4 / MAVSDK: an ACK not in 0.5 s is re-sent
_COMMAND_RETRIES = 3
_REJECTED_RETRY_S = 1.0  # a "not now" (TEMPORARILY_REJECTED, FAILED) is asked again after this
HOVER_STILL_M_S = 0.1  # |vz| below this (and the horizontal speed below twice it): hovering still
TAKEOFF_HOLD_SETTLED_S = 3.0  # PX4 in Hold, still, short of the take-off height this long: its take-off stands


class VehicleActions:
    """Arm, take off, switch modes and land one :class:`~mavquad.offboard.Offboard`'s vehicle
    (``ob``: its link, flavour and waits; its safety watch's modes)."""

    def __init__(self, ob) -> None:
        self._ob = ob

    def command(self, what: str, command: int, params: tuple, confirmed: Optional[Callable[[], bool]] = None,
                timeout_s: float = 3.0, retry_not_now_s: float = 0.0, on_refusal: Optional[Callable] = None,
                done_when_accepted: bool = False) -> str:
        """Send ``command`` and tick until it took effect.

        Done when ``confirmed()`` holds (whatever became of the ACK: a lost ACK is answered by the
        heartbeat), or — with no ``confirmed`` — on ACCEPTED. No ACK within 0.5 s: sent again (3
        times, as PX4/MAVSDK). TEMPORARILY_REJECTED / FAILED ("not now") are asked again every
        second for ``retry_not_now_s`` (``on_refusal(result, reason)`` is told each time); any other
        refusal, or "not now" after that, raises LinkError with the autopilot's own words.
        ``done_when_accepted``: ACCEPTED ends the wait too (the caller watches for the heartbeat).
        Returns how it ended: "confirmed" or "accepted".
        """
        ob = self._ob
        t, link = ob.telemetry, ob.link
        start = ob._clock()
        texts_before = len(t.statustexts)
        sends = 0
        unanswered = 0  # sends in a row that got no ACK at all
        accepted = False
        while True:
            t.acks.pop(command, None)
            link.send_command(command, *params, confirmation=min(sends, 255))
            sends += 1
            unanswered += 1
            sent = ob._clock()
            resend_at = sent + _COMMAND_RETRY_S
            while True:
                if confirmed is not None and confirmed():
                    return "confirmed"
                ack = t.acks.get(command)
                now = ob._clock()
                if ack is not None and ack[0] != MAV_RESULT_IN_PROGRESS:  # the final ACK follows
                    result = ack[0]
                    unanswered = 0
                    t.acks.pop(command, None)
                    if result == MAV_RESULT_ACCEPTED:
                        if confirmed is None or done_when_accepted:
                            return "accepted"
                        accepted = True
                        resend_at = math.inf  # accepted: only the confirmation is missing
                    elif result in _RESULTS_NOT_NOW and now - start < retry_not_now_s:
                        if on_refusal is not None:
                            on_refusal(result, link.last_words(texts_before))
                        texts_before = len(t.statustexts)
                        ob._wait_for_time(now + _REJECTED_RETRY_S)
                        break
                    else:
                        raise LinkError(f"{what} refused: {RESULT_NAMES.get(result, result)}"
                                        f"{link.last_words(texts_before)}")
                if accepted and now - sent > timeout_s:
                    raise LinkError(f"{what}: accepted, but the vehicle did not show it within {timeout_s:g} s"
                                    f"{link.last_words(texts_before)}")
                if now >= resend_at:
                    if unanswered > _COMMAND_RETRIES:
                        signed = " (is the link signed? the bridge's commands get no answer)" \
                            if getattr(t, "signed_heartbeats", 0) else ""
                        raise LinkError(f"no answer to {what} after {sends} tries{signed}"
                                        f"{link.last_words(texts_before)}")
                    break
                ob._tick()

    def mode_is(self, name: str) -> Callable[[], bool]:
        ob = self._ob
        want = ob._ap.custom_mode(name)
        return lambda: ob.telemetry.custom_mode == want

    def set_mode(self, name: str, timeout_s: float = 3.0) -> None:
        ob = self._ob
        self.command(f"mode {name}", MAV_CMD_DO_SET_MODE, ob._ap.set_mode_params(ob.link, name),
                     confirmed=self.mode_is(name), timeout_s=timeout_s)

    def enter_land(self) -> None:
        """Into the autopilot's own landing: PX4's NAV_LAND (its LAND mode), ArduPilot's LAND mode."""
        ob = self._ob
        if ob.flavour == "px4":
            self.command("land", MAV_CMD_NAV_LAND, px4.land_params(ob.link), confirmed=self.mode_is("LAND"))
        else:
            self.set_mode(ob._ap.LAND_MODE)

    def arm(self) -> None:
        """Arm, waiting (``ready_timeout_s``) while the autopilot says "not now" — PX4 for ~40 s after
        boot, ArduPilot until its EKF uses GPS — and showing its reason as it changes."""
        ob = self._ob
        watch = ob.watch
        started = ob._clock()
        ob.streams.wait_ready()
        if ob.flavour == "ardupilot":
            self.set_mode("GUIDED")  # setpoints fly in GUIDED; take off from it
        elif not ob.telemetry.armed and ob.telemetry.custom_mode != px4.custom_mode("HOLD"):
            # PX4 returns to the last mode asked for after a landing: OFFBOARD after an offboard
            # flight, where it refuses to arm without setpoints. A disarmed vehicle's mode is ours to set.
            self.set_mode("HOLD")
        reasons: list = []

        def refused(result, reason):
            mode = ob._ap.mode_name(ob.telemetry.custom_mode)
            text = reason or f" (no STATUSTEXT; the vehicle reports: mode {mode}; {ob.telemetry.readiness()})"
            if not reasons or reasons[-1] != text:
                reasons.append(text)
                log.warning("the autopilot refuses to arm yet (%s)%s; waiting up to %g s for it to be ready",
                            RESULT_NAMES.get(result, result), text, ob.ready_timeout_s)

        t = ob.telemetry
        if t.prearm_ok is False and ob.flavour in ("px4", "ardupilot"):
            # The autopilot's own readiness signal, as MAVSDK's health.is_armable (both flavours
            # set it, measured): no arming request before it, so no "Arming denied" on the
            # pilot's GCS every second (PX4 refused 31 times after a cold SIH boot, ArduPilot
            # until its EKF is ready). Not there within the timeout: ask anyway; the refusal says why.
            log.warning("the autopilot is not ready to arm yet (SYS_STATUS: pre-arm checks failing; %s); "
                        "waiting up to %g s for its pre-arm checks", t.readiness(), ob.ready_timeout_s)
            try:
                ob._wait(lambda: t.prearm_ok is not False, max(0.0, ob.ready_timeout_s - (ob._clock() - started)),
                         "the autopilot's pre-arm checks")
            except LinkLost:
                raise
            except LinkError:
                pass
        remaining = max(0.0, ob.ready_timeout_s - (ob._clock() - started))
        watch.in_control = True  # from the first arming request: an arming that lands late is ours
        try:
            self.command("arming", MAV_CMD_COMPONENT_ARM_DISARM, (1,), confirmed=lambda: ob.telemetry.armed,
                         retry_not_now_s=remaining, on_refusal=refused)
        except LinkError:
            if not ob.telemetry.armed:
                watch.in_control = False
            raise
        watch.allowed_modes = None

    def takeoff(self, altitude_m: float, timeout_s: float = 40.0) -> None:
        """Take off to ``altitude_m`` above home and wait there (PX4: until it holds in Hold)."""
        ob = self._ob
        t = ob.telemetry
        if ob.flavour == "px4":
            # home is set again at arming: the take-off altitude (AMSL) must come from the new one
            homes = t.home_count
            ob._run_lockstep(lambda link: link.command(MAV_CMD_REQUEST_MESSAGE, HOME_POSITION))
            try:
                ob._wait(lambda: t.home_count > homes, 2.0, "HOME_POSITION after arming")
            except LinkError:
                log.warning("no fresh HOME_POSITION after arming: the take-off altitude uses the last one")
        ap = ob._ap
        params = ap.takeoff_params(ob.link, altitude_m)
        takeoff_modes = [ap.custom_mode(m) for m in ap.TAKEOFF_MODES]
        climbing = self.mode_is("TAKEOFF") if ob.flavour == "px4" else (lambda: False)  # GUIDED: no mode change
        self.command("takeoff", MAV_CMD_NAV_TAKEOFF, params, timeout_s=10.0,
                     confirmed=lambda: climbing() or (t.height_above_home_m() or 0.0) > 0.5)
        ob.watch.allowed_modes = frozenset(takeoff_modes)
        done_mode = takeoff_modes[-1]
        # real PX4 declares its take-off done at ~85 % of the height (2.1 of 2.5 m) and creeps up
        # after, and moves home by up to 0.75 m at arming: done in Hold within 20 % of the height
        reached = altitude_m - max(0.3, 0.2 * altitude_m)
        # Soon after a boot PX4's altitude estimate still wanders (HOME_POSITION.altitude moved by
        # 1.4 m between readings before arming), so the AMSL target it reached may sit lower in the
        # local frame: once the autopilot itself ended the take-off (Hold) and the vehicle has held
        # still there for HOLD_SETTLED_S above half the height, its judgement stands, with a warning.
        held_since = [None]

        def done() -> bool:
            h = t.height_above_home_m() or 0.0
            if t.custom_mode != done_mode or ob.flavour != "px4":
                held_since[0] = None
                return t.custom_mode == done_mode and h > reached
            if h > reached:
                return True
            v = t.velocity_ned
            if h < 0.5 * altitude_m or v is None or abs(v[2]) > HOVER_STILL_M_S:
                held_since[0] = None
                return False
            held_since[0] = held_since[0] if held_since[0] is not None else ob._clock()
            return ob._clock() - held_since[0] >= TAKEOFF_HOLD_SETTLED_S

        def where() -> str:
            h = t.height_above_home_m()
            return (f"the takeoff to {altitude_m:g} m above home (now "
                    f"{'unknown' if h is None else f'{h:.2f} m'} above home, mode {ap.current_mode(ob.link)})")

        ob._wait(done, timeout_s, where)
        h = t.height_above_home_m() or 0.0
        if h <= reached:
            log.warning("the autopilot ended its take-off at %.2f m above home, not %g m (its altitude estimate "
                        "moved since home was set): the mission starts from there", h, altitude_m)

    def land(self, timeout_s: float = 90.0) -> None:
        """Land and wait for the autopilot's auto-disarm."""
        ob = self._ob
        watch = ob.watch
        ap = ob._ap
        land = ap.custom_mode(ap.LAND_MODE)
        if watch.allowed_modes is not None:
            watch.allowed_modes = watch.allowed_modes | {land}
        self.enter_land()
        ob.session.active = False
        watch.allowed_modes = None  # watched here: the disarm that ends a landing is no takeover
        t = ob.telemetry

        def landed() -> bool:
            if not t.armed:
                return True
            if t.custom_mode != land:
                watch.allowed_modes = frozenset((land,))
                watch.vehicle_left()
            return False

        ob._wait(landed, timeout_s, "landing and auto-disarm")
        watch.in_control = False
