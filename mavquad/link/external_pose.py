"""An external position source, as a motion-capture lab has: poses the bridge forwards to the
autopilot's estimator (issue 22, part 3).

* PX4: ODOMETRY (331) with ``estimator_type`` MAV_ESTIMATOR_TYPE_VISION, which PX4's
  ``mavlink_receiver.cpp`` publishes as ``vehicle_visual_odometry`` for EKF2's external-vision
  fusion (MAV_ESTIMATOR_TYPE_MOCAP goes to ``vehicle_mocap_odometry``, which EKF2 does not read).
  Pose in MAV_FRAME_LOCAL_NED, velocity in the body (child_frame_id MAV_FRAME_BODY_FRD, as MAVSDK's
  Mocap plugin and MAVROS's odom plugin send it).
* ArduPilot: VISION_POSITION_ESTIMATE (102), what MAVROS's vision_pose plugin sends and
  ``AP_VisualOdom_MAV`` reads for EKF3's ExternalNav (EK3_SRCn_* = 6).

The pieces here are pure but the parameter checks: :class:`Pose` (MAVLink frames), the message
fields for a pose (:func:`odometry_fields`, :func:`vision_position_estimate_fields`), the
simulator-truth relay (:class:`TruthRelay`: latency, seeded noise) and the forwarder's pacing
(:class:`PoseForwarder`); ``mavquad.offboard.Offboard`` calls the forwarder during every wait. The
thesis frame (ENU/FLU) of the Python API is converted in ``mavquad.frames`` only.

The ``time_usec`` sent is the measurement's time on the bridge's clock (the clock its TIMESYNC
requests carry). Real PX4 v1.15 stamps the sample with its own arrival time unless its timesync
with the sender has converged (``Timesync::sync_stamp``; the bridge answers no TIMESYNC request),
so a latency is compensated with EKF2_EV_DELAY, not with the stamp.
"""

from __future__ import annotations

import math
import random
from collections import deque
from typing import Callable, NamedTuple, Optional

from pymavlink.dialects.v20 import common as mavlink

from mavquad.frames import (euler_from_quaternion, position_enu_to_ned, quaternion_conjugate,
                            quaternion_enu_flu_to_ned_frd, quaternion_normalize, quaternion_rotate,
                            velocity_enu_to_ned)
from mavquad.mission import (EXTERNAL_POSE_LATENCY_MS_RANGE, EXTERNAL_POSE_NOISE_M_RANGE,
                             EXTERNAL_POSE_RATE_HZ_RANGE, EXTERNAL_POSE_SOURCES)

#: pose_covariance / velocity_covariance with a NaN first element: "unknown" (MAVLink), so the
#: autopilot uses its own noise parameters (PX4 EKF2_EVP_NOISE / EKF2_EVV_NOISE / EKF2_EVA_NOISE)
UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20
MESSAGES = ("ODOMETRY", "VISION_POSITION_ESTIMATE")
#: bounds of the options (mission keys and CLI): defined with the mission format, whose schema
#: states them (mavquad.mission: a lab's mocap runs at 30-360 Hz; EKF2 buffers EV samples up to
#: EKF2_EV_DELAY's 300 ms maximum)
RATE_HZ_RANGE = EXTERNAL_POSE_RATE_HZ_RANGE
LATENCY_MS_RANGE = EXTERNAL_POSE_LATENCY_MS_RANGE
NOISE_M_RANGE = EXTERNAL_POSE_NOISE_M_RANGE
SOURCES = EXTERNAL_POSE_SOURCES


class ParamNeed(NamedTuple):
    """An autopilot parameter an external position source needs: ``ok(value)`` says whether the
    value will do, ``wanted(value)`` what to set instead (a bit mask keeps its other bits);
    ``at_boot``: the autopilot reads it only when it boots (it cannot be set for this flight)."""

    name: str
    ok: Callable[[float], bool]
    wanted: Callable[[float], float]
    why: str
    at_boot: bool = False


def need_equal(name: str, value: float, why: str, tolerance: float = 0.0, at_boot: bool = False) -> ParamNeed:
    return ParamNeed(name, lambda v: abs(v - value) <= tolerance, lambda v: value, why, at_boot)


def need_bits(name: str, set_bits: int, clear_bits: int, why: str) -> ParamNeed:
    """A bit mask with ``set_bits`` set and ``clear_bits`` clear (its other bits as they are)."""
    return ParamNeed(name, lambda v: int(v) & set_bits == set_bits and not int(v) & clear_bits,
                     lambda v: float((int(v) | set_bits) & ~clear_bits), why)


class Pose(NamedTuple):
    """One pose measurement in MAVLink's frames: position in the local NED frame of the source [m],
    attitude q (w, x, y, z) rotating body FRD into it, velocity NED [m/s] or None (not measured),
    ``time_s`` the measurement's time on the bridge's clock."""

    time_s: float
    position_ned_m: tuple
    q_ned_frd: tuple
    velocity_ned_m_s: Optional[tuple] = None


def pose_from_thesis(position_m, q_enu_flu, velocity_m_s=None, time_s: float = 0.0) -> Pose:
    """A pose given in the thesis frame (world ENU: x east, y north, z up; body FLU), as MAVROS's
    vision_pose takes it, in MAVLink's frames. Raises ValueError on a non-finite value or an
    unusable quaternion."""
    p = tuple(float(v) for v in position_m)
    if len(p) != 3 or not all(math.isfinite(v) for v in p):
        raise ValueError(f"external pose position must be three finite numbers [m], got {position_m!r}")
    q = quaternion_normalize(*(float(v) for v in q_enu_flu)) if len(tuple(q_enu_flu)) == 4 else None
    if q is None:
        raise ValueError(f"external pose attitude must be a quaternion (w, x, y, z) of non-zero norm, got "
                         f"{q_enu_flu!r}")
    v = None
    if velocity_m_s is not None:
        v = tuple(float(x) for x in velocity_m_s)
        if len(v) != 3 or not all(math.isfinite(x) for x in v):
            raise ValueError(f"external pose velocity must be three finite numbers [m/s], got {velocity_m_s!r}")
        v = velocity_enu_to_ned(*v)
    if not math.isfinite(time_s):
        raise ValueError(f"external pose time must be finite [s], got {time_s!r}")
    return Pose(float(time_s), position_enu_to_ned(*p), quaternion_normalize(*quaternion_enu_flu_to_ned_frd(*q)), v)


def odometry_fields(pose: Pose, reset_counter: int = 0) -> dict:
    """ODOMETRY's fields for ``pose`` (keyword arguments of pymavlink's ``odometry_encode``)."""
    q = pose.q_ned_frd
    if pose.velocity_ned_m_s is None:
        vx = vy = vz = math.nan  # not measured: PX4 fuses no EV velocity from a NaN
    else:
        vx, vy, vz = quaternion_rotate(*quaternion_conjugate(*q), *pose.velocity_ned_m_s)  # NED -> body FRD
    x, y, z = pose.position_ned_m
    return dict(time_usec=max(0, int(round(pose.time_s * 1e6))), frame_id=mavlink.MAV_FRAME_LOCAL_NED,
                child_frame_id=mavlink.MAV_FRAME_BODY_FRD, x=x, y=y, z=z, q=list(q), vx=vx, vy=vy, vz=vz,
                rollspeed=math.nan, pitchspeed=math.nan, yawspeed=math.nan,
                pose_covariance=list(UNKNOWN_COVARIANCE), velocity_covariance=list(UNKNOWN_COVARIANCE),
                reset_counter=reset_counter & 0xFF, estimator_type=mavlink.MAV_ESTIMATOR_TYPE_VISION, quality=100)


def vision_position_estimate_fields(pose: Pose, reset_counter: int = 0) -> dict:
    """VISION_POSITION_ESTIMATE's fields for ``pose``: NED position, Euler roll/pitch/yaw of FRD in NED."""
    roll, pitch, yaw = euler_from_quaternion(*pose.q_ned_frd)
    x, y, z = pose.position_ned_m
    # covariance zeros, not MAVLink's NaN-first "unknown": ArduPilot 4.7 does not read it, and a NaN
    # reaching its arithmetic aborts its SITL (a floating point exception, as a NaN COMMAND_LONG
    # parameter does); an ArduPilot that reads it floors a zero error at VISO_POS_M_NSE
    return dict(usec=max(0, int(round(pose.time_s * 1e6))), x=x, y=y, z=z, roll=roll, pitch=pitch, yaw=yaw,
                covariance=[0.0] * 21, reset_counter=reset_counter & 0xFF)


class TruthRelay:
    """A simulator's ground truth as a motion-capture system would report it: each new truth
    sample (``push``) comes out ``latency_s`` later (``pop_due``), its position with seeded Gaussian
    noise of ``noise_m`` per axis (the attitude and velocity unchanged), at most ``rate_hz``."""

    def __init__(self, latency_s: float = 0.0, noise_m: float = 0.0, seed: int = 0) -> None:
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"latency must be a finite number >= 0 [s], got {latency_s!r}")
        if not (math.isfinite(noise_m) and noise_m >= 0):
            raise ValueError(f"noise must be a finite number >= 0 [m], got {noise_m!r}")
        self.latency_s = float(latency_s)
        self.noise_m = float(noise_m)
        self._rng = random.Random(seed)
        self._queue: deque = deque()
        self._last = None

    def push(self, now_s: float, truth) -> bool:
        """Take a truth sample (``mavquad.link.telemetry.Truth``: ``position_ned_m``,
        ``velocity_ned_m_s``, ``q_ned_frd``) received at ``now_s``; the same sample twice is taken
        once. Returns whether it was new."""
        if truth is None or truth is self._last:  # the object held, not its id (an id is reused once freed)
            return False
        self._last = truth
        self._queue.append((now_s, truth))
        return True

    def pop_due(self, now_s: float) -> Optional[Pose]:
        """The newest sample at least ``latency_s`` old as a noised :class:`Pose` (older ones are
        dropped: a forwarder slower than the truth sends the latest), or None."""
        due = None
        q = self._queue
        while q and now_s - q[0][0] >= self.latency_s - 1e-9:
            due = q.popleft()
        if due is None:
            return None
        t, truth = due
        n, e, d = truth.position_ned_m
        if self.noise_m:
            g = self._rng.gauss
            n, e, d = n + g(0.0, self.noise_m), e + g(0.0, self.noise_m), d + g(0.0, self.noise_m)
        return Pose(t, (n, e, d), tuple(truth.q_ned_frd), tuple(truth.velocity_ned_m_s))


class PoseForwarder:
    """Paces the poses sent: one per slot of ``1 / rate_hz`` s on the caller's clock, never the same
    pose twice (an estimator must not fuse one measurement twice) and no burst after a stall. A
    pose may go up to half a period before its slot, and the next slot is a period after the later
    of the two: a source at the forwarder's own rate is sent as each pose arrives (no wait for a
    slot: real PX4 stamps a pose with its arrival, so a wait is an unmodelled, varying delay), a
    faster one is thinned to the rate. ``offer(pose)`` keeps the latest pose; ``due(now_s)``
    returns it when it may go."""

    def __init__(self, rate_hz: float = 50.0) -> None:
        lo, hi = RATE_HZ_RANGE
        if not (math.isfinite(rate_hz) and lo <= rate_hz <= hi):
            raise ValueError(f"external position rate must be in [{lo:g}, {hi:g}] Hz, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self._period_s = 1.0 / rate_hz
        self._next_s = -math.inf
        self._pending: Optional[Pose] = None
        self.sent = 0

    def offer(self, pose: Optional[Pose]) -> None:
        if pose is not None:
            self._pending = pose

    @property
    def pending(self) -> bool:
        """A pose waits to be sent."""
        return self._pending is not None

    def slot_open(self, now_s: float) -> bool:
        """A pose offered now would go at once (its slot has come)."""
        return now_s >= self._next_s - 0.5 * self._period_s

    def due(self, now_s: float) -> Optional[Pose]:
        pose = self._pending
        if pose is None or not self.slot_open(now_s):
            return None
        self._pending = None
        self._next_s = max(self._next_s + self._period_s, now_s + self._period_s)
        self.sent += 1
        return pose


class ExternalPosition:
    """The bridge's pose source: the simulator-truth relay (``source="sim-truth"``: the truth the
    vehicle streams, ``VehicleTelemetry.truth``, delayed and noised) or the Python API
    (``source="api"``: poses a user's own mocap client hands over with :meth:`submit`), paced by a
    :class:`PoseForwarder` at ``rate_hz``. ``mavquad.offboard.Offboard`` asks :meth:`due` at every
    tick of its waits and sends what it returns."""

    def __init__(self, source: str = "api", rate_hz: float = 50.0, latency_ms: float = 0.0, noise_m: float = 0.0,
                 seed: int = 0) -> None:
        if source not in SOURCES + ("api",):
            raise ValueError(f"external position source must be one of {', '.join(SOURCES + ('api',))}, got "
                             f"{source!r}")
        for name, v, (lo, hi) in (("latency_ms", latency_ms, LATENCY_MS_RANGE), ("noise_m", noise_m, NOISE_M_RANGE)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"external position {name} must be in [{lo:g}, {hi:g}], got {v!r}")
        if source == "api" and (latency_ms or noise_m):
            raise ValueError("external position latency and noise are the sim-truth relay's: the API sends the "
                             "poses it is given")
        self.source = source
        self.rate_hz = float(rate_hz)
        self.latency_ms = float(latency_ms)
        self.noise_m = float(noise_m)
        self.seed = int(seed)
        self.forwarder = PoseForwarder(rate_hz)
        self.relay = TruthRelay(latency_ms * 1e-3, noise_m, seed) if source == "sim-truth" else None
        self.last_sent: Optional[Pose] = None

    @property
    def sent(self) -> int:
        return self.forwarder.sent

    def submit(self, pose: Pose) -> None:
        """A pose from the user's own source (the API), sent at the forwarder's next slot."""
        if self.relay is not None:
            raise RuntimeError("this external position source relays the simulator's truth: it takes no poses")
        self.forwarder.offer(pose)

    def due(self, now_s: float, truth=None) -> Optional[Pose]:
        """The pose to send now (None: nothing due); ``truth``: the vehicle's latest truth sample."""
        relay = self.relay
        if relay is not None:
            relay.push(now_s, truth)
            self.forwarder.offer(relay.pop_due(now_s))
        pose = self.forwarder.due(now_s)
        if pose is not None:
            self.last_sent = pose
        return pose

    def describe(self) -> dict:
        """For summary.json."""
        out = {"source": self.source, "rate_hz": self.rate_hz, "poses_sent": self.sent}
        if self.relay is not None:
            out.update(latency_ms=self.latency_ms, noise_m=self.noise_m, seed=self.seed)
        return out
