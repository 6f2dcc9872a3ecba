"""Link quality, measured from what the link carries anyway: no I/O here, the connection feeds it.

* **Round-trip time** from TIMESYNC (MAVLink's time-synchronisation protocol: the bridge sends
  ``tc1 = 0, ts1 = its clock``, the autopilot answers ``tc1 = its clock, ts1`` echoed; PX4,
  ArduPilot and the built-in SITL all answer). RTT = receive time − ``ts1``. One request about
  every second (:data:`TIMESYNC_PERIOD_S`); a reply that never comes (loss) is dropped after
  :data:`TIMESYNC_TIMEOUT_S`.
* **Loss** from the MAVLink sequence numbers, per source (system, component): every sender
  counts 0..255 and wraps, so a forward jump of ``d`` means ``d − 1`` frames lost; a frame from
  up to 128 back (reordered) is recovered from the count, a frame seen before (duplicated) is
  counted but not received twice. A silence longer than :data:`STREAM_RESTART_S` restarts the
  count (what was lost in it cannot be told from 8 bits; the connection's dead-link rule speaks
  for it).
* **Setpoint rate achieved**: setpoints the bridge sent per second, and the longest gap
  between two (PX4's COM_OF_LOSS_T and ArduPilot's guided timeout watch that gap).

``summary()`` is the ``link`` object of summary.json; ``poor()`` a short reason for the
progress line when the link is bad, else None; :meth:`LinkQuality.latency_exceeded` the
``--max-latency-ms`` safety rule.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Optional

from pymavlink.dialects.v20 import common as mavlink

TIMESYNC_PERIOD_S = 1.0
TIMESYNC_TIMEOUT_S = 3.0
STREAM_RESTART_S = 2.0
#: poor() looks at the last few seconds, not the whole flight: a bad minute ago is history.
RECENT_WINDOW_S = 5.0
#: Thresholds of poor(). A 250 Hz controller sees a 50 ms round trip as 12 steps of dead time.
POOR_RTT_MS = 50.0
POOR_LOSS = 0.05
POOR_SETPOINT_FRACTION = 0.8
_WINDOW = 128  # how far back a reordered frame is recognised (half the sequence space)
_MASK = (1 << _WINDOW) - 1


class _Stream:
    """Sequence-number bookkeeping of one (system, component)."""

    __slots__ = ("last_seq", "seen", "received", "lost", "duplicates", "reordered", "last_t", "restarts")

    def __init__(self, seq: int, t: float) -> None:
        self.last_seq = seq
        self.seen = 1  # bit k: frame last_seq - k arrived
        self.received = 1
        self.lost = 0
        self.duplicates = 0
        self.reordered = 0
        self.last_t = t
        self.restarts = 0

    def update(self, seq: int, t: float) -> None:
        if t - self.last_t > STREAM_RESTART_S:
            self.last_seq, self.seen, self.last_t = seq, 1, t
            self.received += 1
            self.restarts += 1
            return
        self.last_t = t
        d = (seq - self.last_seq) & 0xFF
        if d == 0:
            self.duplicates += 1
        elif d < _WINDOW:  # forward: the d - 1 in between are missing (for now)
            self.seen = ((self.seen << d) | 1) & _MASK
            self.last_seq = seq
            self.received += 1
            self.lost += d - 1
        else:  # up to 128 back: late, or seen already
            k = 256 - d
            bit = 1 << k
            if k < _WINDOW and self.seen & bit:
                self.duplicates += 1
            elif k < _WINDOW:
                self.seen |= bit
                self.received += 1
                self.reordered += 1
                if self.lost:
                    self.lost -= 1
            else:  # exactly 128 back: ambiguous, count as a late arrival of unknown fate
                self.received += 1

    def as_dict(self) -> dict:
        total = self.received + self.lost
        return {"received": self.received, "lost": self.lost, "duplicates": self.duplicates,
                "reordered": self.reordered, "restarts": self.restarts,
                "loss": self.lost / total if total else None}


class LinkQuality:
    """Feed it every received message (:meth:`observe`), every setpoint sent
    (:meth:`setpoint_sent`) and the TIMESYNC requests (:meth:`timesync_request`); times are
    the connection's clock in seconds (monotonic). ``vehicle`` is (system, component) of the
    autopilot once known (the loss and signing figures that matter are its own)."""

    def __init__(self, expected_setpoint_hz: Optional[float] = None) -> None:
        self.streams: dict = {}
        self.vehicle: Optional[tuple] = None
        self.expected_setpoint_hz = expected_setpoint_hz
        self.frames = 0
        self.signed_frames: dict = {}  # source -> frames carrying a signature
        self.rtt_ms: deque = deque(maxlen=600)  # (t, rtt_ms) of every answered TIMESYNC, last ten minutes
        self.rtt_recent_ms: Optional[float] = None  # the smaller of the last two: one slow reply is not a trend
        self.timesync_sent = 0
        self.timesync_answered = 0
        self._pending: dict = {}  # ts1 [ns] -> sent time [s]
        self._next_timesync = -math.inf
        self.setpoints = 0
        self.first_setpoint_t: Optional[float] = None
        self.last_setpoint_t: Optional[float] = None
        self.max_setpoint_gap_s = 0.0
        self.lockstep_resends = 0  # lockstep over a network link: setpoints sent again (no ODOMETRY came)
        self._setpoint_times: deque = deque()  # of the recent window, for the achieved rate now
        self._loss_marks: deque = deque()  # (t, received, lost) of the vehicle, about once a second
        self._next_mark = -math.inf

    # ------------------------------------------------------------------ feeding
    def observe(self, msg, t: float) -> None:
        """One received, decoded message (not BAD_DATA)."""
        self.frames += 1
        header = msg._header
        key = (header.srcSystem, header.srcComponent)
        s = self.streams.get(key)
        seq = header.seq
        if s is None:
            self.streams[key] = _Stream(seq, t)
        elif (seq - s.last_seq) & 0xFF == 1 and t - s.last_t <= STREAM_RESTART_S:  # the next one: most frames
            s.seen = ((s.seen << 1) | 1) & _MASK
            s.last_seq = seq
            s.received += 1
            s.last_t = t
        else:
            s.update(seq, t)
        if header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED:
            self.signed_frames[key] = self.signed_frames.get(key, 0) + 1
        # the header's id: a STATUSTEXT's field ``id`` (its chunk number) shadows pymavlink's class
        # attribute, and chunk 111 would pass for a TIMESYNC (a real PX4 sent one: AttributeError tc1)
        if header.msgId == mavlink.MAVLINK_MSG_ID_TIMESYNC:
            self._timesync(msg, t)
        if t >= self._next_mark and self.vehicle is not None:
            self._next_mark = t + 1.0
            v = self.streams.get(self.vehicle)
            if v is not None:
                marks = self._loss_marks
                marks.append((t, v.received, v.lost))
                while marks and marks[0][0] < t - RECENT_WINDOW_S - 1.0:
                    marks.popleft()

    def _timesync(self, msg, t: float) -> None:
        if msg.tc1 == 0:
            return  # a request from the other side, not an answer
        sent = self._pending.pop(msg.ts1, None)
        if sent is None:
            return  # not ours, or answered twice (a duplicated frame)
        rtt = (t - sent) * 1000.0
        self.timesync_answered += 1
        prev = self.rtt_ms[-1][1] if self.rtt_ms else None
        self.rtt_ms.append((t, rtt))
        self.rtt_recent_ms = rtt if prev is None else min(prev, rtt)

    def timesync_due(self, t: float) -> bool:
        return t >= self._next_timesync

    def timesync_request(self, t: float) -> int:
        """Note a TIMESYNC request sent at ``t``; returns the ``ts1`` to put in it [ns]: the
        send time itself, unique per request, so the answer's echo finds it again."""
        self._next_timesync = t + TIMESYNC_PERIOD_S
        for ts1, sent in list(self._pending.items()):
            if t - sent > TIMESYNC_TIMEOUT_S:
                del self._pending[ts1]  # lost on the way there or back
        ts1 = int(t * 1e9)
        while ts1 in self._pending or ts1 <= 0:
            ts1 += 1
        self._pending[ts1] = t
        self.timesync_sent += 1
        return ts1

    def setpoint_sent(self, t: float) -> None:
        last = self.last_setpoint_t
        if last is None:
            self.first_setpoint_t = t
        elif t - last > self.max_setpoint_gap_s:
            self.max_setpoint_gap_s = t - last
        self.last_setpoint_t = t
        self.setpoints += 1
        times = self._setpoint_times
        times.append(t)
        while times[0] < t - RECENT_WINDOW_S:
            times.popleft()

    # ------------------------------------------------------------------ figures
    def vehicle_signed(self) -> tuple:
        """(frames, signed frames) from the vehicle (0, 0 before its first heartbeat)."""
        v = self.vehicle
        if v is None or v not in self.streams:
            return 0, 0
        s = self.streams[v]
        return s.received + s.duplicates, self.signed_frames.get(v, 0)

    def recent_loss(self, t: float) -> Optional[float]:
        """The vehicle's loss over about the last RECENT_WINDOW_S (None until a second of data)."""
        marks = self._loss_marks
        v = self.streams.get(self.vehicle) if self.vehicle is not None else None
        if v is None or not marks:
            return None
        base = marks[0]
        for m in marks:
            if m[0] >= t - RECENT_WINDOW_S:
                base = m
                break
        if t - base[0] < 1.0:
            return None
        received, lost = v.received - base[1], v.lost - base[2]
        return lost / (received + lost) if received + lost > 0 else None

    def setpoint_rate_hz(self, t: Optional[float] = None) -> Optional[float]:
        """Setpoints per second: over the recent window if ``t`` is given, else the whole stream."""
        if t is not None:
            times = self._setpoint_times
            if len(times) < 2 or t - times[0] < 1.0:
                return None
            n = sum(1 for x in times if x >= t - RECENT_WINDOW_S)
            return n / min(RECENT_WINDOW_S, t - times[0])
        if self.setpoints < 2 or self.last_setpoint_t == self.first_setpoint_t:
            return None
        return (self.setpoints - 1) / (self.last_setpoint_t - self.first_setpoint_t)

    def summary(self) -> dict:
        """The ``link`` object of summary.json (JSON types only; None where nothing was measured)."""
        rtts = sorted(r for _, r in self.rtt_ms)
        v = self.streams.get(self.vehicle) if self.vehicle is not None else None
        frames, signed = self.vehicle_signed()
        return {
            "rtt_ms": {"median": _quantile(rtts, 0.5), "p95": _quantile(rtts, 0.95),
                       "max": rtts[-1] if rtts else None, "samples": len(rtts),
                       "requests": self.timesync_sent},
            "vehicle_loss": v.as_dict()["loss"] if v is not None else None,
            "vehicle": v.as_dict() if v is not None else None,
            "sources": {f"{k[0]}/{k[1]}": s.as_dict() for k, s in sorted(self.streams.items())},
            "vehicle_signed_frames": signed,
            "vehicle_frames": frames,
            "setpoints": self.setpoints,
            "setpoint_rate_hz": self.setpoint_rate_hz(),
            "expected_setpoint_hz": self.expected_setpoint_hz,
            "max_setpoint_gap_s": self.max_setpoint_gap_s if self.setpoints > 1 else None,
            "lockstep_resends": self.lockstep_resends,
        }

    def poor(self, t: float) -> Optional[str]:
        """A short reason ("loss 12 %, round trip 210 ms") when the link is poor now, else None."""
        why = []
        loss = self.recent_loss(t)
        if loss is not None and loss > POOR_LOSS:
            why.append(f"loss {loss * 100:.0f} %")
        rtt = self.rtt_recent_ms
        if rtt is not None and rtt > POOR_RTT_MS and self.rtt_ms and t - self.rtt_ms[-1][0] < RECENT_WINDOW_S:
            why.append(f"round trip {rtt:.0f} ms")
        want = self.expected_setpoint_hz
        if want and self.last_setpoint_t is not None and t - self.last_setpoint_t < 1.0:
            rate = self.setpoint_rate_hz(t)
            if rate is not None and rate < POOR_SETPOINT_FRACTION * want:
                why.append(f"setpoints {rate:.0f}/{want:g} Hz")
        return "link poor: " + ", ".join(why) if why else None

    def latency_exceeded(self, max_rtt_ms: float) -> Optional[str]:
        """The ``--max-latency-ms`` rule: a reason when the last two TIMESYNC round trips both
        exceeded ``max_rtt_ms`` (one slow reply on a busy computer is not a slow link), else None."""
        rtt = self.rtt_recent_ms
        if rtt is None or rtt <= max_rtt_ms:
            return None
        return (f"link latency: round trip {rtt:.0f} ms (the last two TIMESYNC answers), above the "
                f"{max_rtt_ms:g} ms limit (--max-latency-ms)")


def _quantile(sorted_values: list, q: float) -> Optional[float]:
    if not sorted_values:
        return None
    i = min(len(sorted_values) - 1, max(0, int(math.ceil(q * len(sorted_values))) - 1))
    return sorted_values[i]
