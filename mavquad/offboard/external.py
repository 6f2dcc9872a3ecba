"""The external position feed: poses to the autopilot's estimator, and the parameters it needs.

MAVSDK's mocap plugin with the part of its param plugin that serves it. The pose source (an
``ExternalPosition``, ``mavquad/link/external_pose.py``: the simulator-truth relay or the poses a
user's own mocap client hands over) is asked at every tick of every wait and at every control
step; what it gives goes out as ODOMETRY (PX4) or VISION_POSITION_ESTIMATE (ArduPilot). At
connect, before anything is armed, the estimator's parameters are checked against poses already
flowing (set, with ``allow_param_change``); every parameter changed is put back on every way out
(:meth:`ExternalPositionFeed.restore_params`), while the poses still flow.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Optional

from mavquad.link import external_pose
from mavquad.link.connection import LinkError
from mavquad.link.external_pose import ExternalPosition

log = logging.getLogger("mavquad.offboard")

TRUTH_WAIT_S = 5.0  # a simulator's truth stream (sim-truth relay) must show within this after connect
EXTERNAL_PRESTREAM_S = 1.0  # poses forwarded this long before the estimator is told to use them
EXTERNAL_ENGAGE_S = 10.0  # the estimate must follow the external position within this once set
EXTERNAL_HANDOVER_S = 3.0  # poses forwarded this long after the parameters are restored in the air
#: A user's own source (the API) runs on its own clock, the wall's: its first pose is waited for
#: this long of wall time at connect, before the prestream. In lockstep the prestream's second of
#: simulation can pass in less wall time than a mocap thread takes to be scheduled: a fresh-clone
#: run once saw no pose at all in it, and nothing was armed.
API_FIRST_POSE_WAIT_S = 5.0
#: In lockstep the simulation runs as fast as it is stepped, and would outrun a source on the wall
#: clock (a mocap thread got a pose in for one slot in ten): at each of the forwarder's slots with
#: no pose waiting, the bridge gives the source up to this much wall time (sleeping, so that its
#: thread runs) before it steps on without one.
LOCKSTEP_POSE_WAIT_S = 0.002


class ExternalPositionFeed:
    """The external position of one :class:`~mavquad.offboard.Offboard` (``ob``: its link, flavour,
    clock, waits and ``allow_param_change``)."""

    def __init__(self, ob, external: Optional[ExternalPosition]) -> None:
        self._ob = ob
        #: the pose source forwarded to the autopilot's estimator (None: none)
        self.external = external
        #: (name, value before) of every parameter the bridge changed for it, restored on exit
        self.changed_params: list = []
        self.restored_params: Optional[bool] = None

    def submit(self, position_m, q, velocity_m_s=None, time_s: Optional[float] = None) -> None:
        """Hand the bridge one pose of an external position source (a motion-capture client's):
        ``position_m`` in the thesis frame (world ENU: x east, y north, z up; the mocap's own
        origin, not the offboard origin), ``q`` (w, x, y, z) rotating body FLU into ENU,
        ``velocity_m_s`` ENU or None, ``time_s`` the measurement's time on the bridge's clock
        (default now). It only hands the pose over (safe from the mocap client's own thread): the
        bridge's forwarder sends the latest one at its next slot (ODOMETRY to PX4,
        VISION_POSITION_ESTIMATE to ArduPilot) in every wait, from ``connect`` on. Give the
        constructor ``external_position=ExternalPosition("api")`` and start handing poses over
        before ``connect``: it checks the estimator's parameters against poses already flowing."""
        ob = self._ob
        if self.external is None:
            self.external = ExternalPosition("api")
        if time_s is None:
            time_s = ob._clock() if ob.lockstep else time.monotonic()
        self.external.submit(external_pose.pose_from_thesis(position_m, q, velocity_m_s, time_s))

    def forward(self) -> None:
        """The pose due at this slot, if any, on the wire."""
        ob = self._ob
        ext = self.external
        if ext is None or ob.flavour is None:
            return
        now = ob._clock()
        if ob.lockstep and ext.relay is None and ext.sent > 0 and not ext.forwarder.pending \
                and ext.forwarder.slot_open(now):
            self._await_pose(LOCKSTEP_POSE_WAIT_S, tick=False)
        pose = ext.due(now, getattr(ob.telemetry, "truth", None))
        if pose is None:
            return
        link = ob.link
        if ob.flavour == "ardupilot":
            link.send(link.mav.vision_position_estimate_encode(**external_pose.vision_position_estimate_fields(pose)))
        else:
            link.send(link.mav.odometry_encode(**external_pose.odometry_fields(pose)))

    def start(self) -> None:
        """At connect, before anything is armed: the source gives poses, the forwarder runs, and the
        autopilot's estimator is set to fuse them (checked; set with ``allow_param_change``)."""
        ob = self._ob
        ext = self.external
        t = ob.telemetry
        if ext.source == "sim-truth":
            try:
                ob._wait(lambda: getattr(t, "truth", None) is not None, TRUTH_WAIT_S, "the simulator's truth")
            except LinkError:
                raise LinkError("--external-position sim-truth relays a simulator's ground truth, but the vehicle "
                                f"sent none in {TRUTH_WAIT_S:g} s (PX4 SIH: HIL_STATE_QUATERNION, ArduPilot SITL: "
                                "SIM_STATE): a real vehicle needs a real position source (the Python API, "
                                "Offboard.send_external_pose); nothing was armed") from None
        if ext.relay is None and ext.sent == 0 and not ext.forwarder.pending:
            self._await_pose(API_FIRST_POSE_WAIT_S)
        # the estimator sees poses before it is told to use them
        ob._wait_for_time(ob._clock() + EXTERNAL_PRESTREAM_S)
        if ext.sent == 0:
            raise LinkError("the external position source gave no pose to forward; nothing was armed")
        self._check_params()

    def _await_pose(self, timeout_s: float, tick: bool = True) -> None:
        """Up to ``timeout_s`` of wall time for the user's source to hand a pose over, sleeping a
        little at a time so that the source's thread runs; ``tick``: the waits go on meanwhile
        (heartbeats, lockstep idle steps: the truth a simulated mocap reads comes on)."""
        fwd = self.external.forwarder
        deadline = time.monotonic() + timeout_s
        while not fwd.pending and time.monotonic() < deadline:
            if tick:
                self._ob._tick()
            time.sleep(0.0005 if tick else 0.0002)

    def _check_params(self) -> None:
        ob = self._ob
        ap = ob._ap
        needs = ap.external_position_params(self.external)
        wrong = []
        for need in needs:
            value = ob._run_ticking(lambda link, n=need.name: link.param_get(n))
            if not need.ok(value):
                wrong.append((need, value))
        if not wrong:
            return
        at_boot = [(n, v) for n, v in wrong if n.at_boot]
        if at_boot or not ob.allow_param_change:
            items = at_boot or wrong
            text = "; ".join(f"{n.name} = {v:g}, needed {n.wanted(v):g} ({n.why})" for n, v in items)
            if at_boot:
                raise LinkError(f"the external position needs, before the autopilot boots: {text}. Set "
                                f"{'it' if len(items) == 1 else 'them'} and reboot the autopilot; nothing was armed")
            raise LinkError(f"the external position needs {text}. Set them, or let mavquad set them and restore "
                            "them at the end (--allow-param-change); nothing was armed")
        for need, value in wrong:
            want = need.wanted(value)
            got = ob._run_ticking(lambda link, n=need.name, w=want: link.param_set(n, w))
            self.changed_params.append((need.name, value))
            if not need.ok(got):
                raise LinkError(f"the autopilot did not accept {need.name} = {want:g} (it reports {got:g}); "
                                "nothing was armed")
            log.info("external position: %s %g -> %g (restored at the end)", need.name, value, got)
        check = getattr(ap, "external_position_engaged", None)
        if check is not None:
            ok = lambda: check(ob.telemetry, self.external)  # noqa: E731
            try:
                ob._wait(ok, EXTERNAL_ENGAGE_S, "the estimator to fuse the external position")
            except LinkError:
                raise LinkError(f"the autopilot took the parameters but its estimate did not follow the external "
                                f"position within {EXTERNAL_ENGAGE_S:g} s; nothing was armed") from None

    def restore_params(self) -> None:
        """Put back every parameter the bridge changed (the external position's), while the
        forwarder still runs; said loudly, with the values, if it cannot."""
        ob = self._ob
        changed, self.changed_params = self.changed_params, []
        if not changed:
            return
        failed = []
        for name, value in reversed(changed):
            try:
                got = ob._run_ticking(lambda link, n=name, v=value: link.param_set(n, v))
                if got != value and not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-9):
                    failed.append(f"{name} (reports {got:g}, was {value:g})")
            except Exception as e:  # a lost link: say what is left to do by hand
                failed.append(f"{name} = {value:g} ({e})")
        self.restored_params = not failed
        if ob.telemetry.armed and self.external is not None:
            # still flying (a hand-back in the air): the poses go on a moment so that the estimator
            # has its own sources again (PX4 SIH: GNSS, barometer) before they stop with the bridge
            try:
                ob._wait_for_time(ob._clock() + EXTERNAL_HANDOVER_S)
            except Exception as e:  # noqa: BLE001 - the link may be what failed
                log.warning("could not keep forwarding the external position after restoring: %s", e)
        if failed:
            log.error("could NOT restore the parameters: %s; set them back by hand", "; ".join(failed))
        else:
            log.info("restored %s", ", ".join(f"{n} = {v:g}" for n, v in changed))
