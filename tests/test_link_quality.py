"""mavquad.link.quality: loss from sequence numbers, TIMESYNC round trips, setpoint rate (pure),
and the built-in SITL answering TIMESYNC through a real Connection."""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import common as M

from mavquad.link.quality import LinkQuality


class _Vehicle:
    """pymavlink frames from system 1 / component 1, decoded as the bridge sees them."""

    def __init__(self, sysid=1, compid=1):
        self.enc = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.dec = M.MAVLink(None)

    def frames(self, n):
        out = []
        for i in range(n):
            buf = M.MAVLink_attitude_message(i, 0, 0, 0, 0, 0, 0).pack(self.enc)
            self.enc.seq = (self.enc.seq + 1) % 256
            out.append(bytes(buf))
        return out

    def decode(self, buf):
        return self.dec.decode(bytearray(buf))


def _feed(q, vehicle, frames, t0=0.0, dt=0.004):
    for i, f in enumerate(frames):
        q.observe(vehicle.decode(f), t0 + i * dt)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_loss_counted_across_the_wrap_with_duplicates_and_reordering(seed):
    rng = random.Random(seed)
    v = _Vehicle()
    sent = v.frames(2000)  # wraps the 8-bit sequence number 7 times
    kept = [f for f in sent if rng.random() >= 0.1]
    # reorder: swap some neighbours; duplicate some
    for i in range(0, len(kept) - 1, 17):
        kept[i], kept[i + 1] = kept[i + 1], kept[i]
    arrived = []
    for f in kept:
        arrived.append(f)
        if rng.random() < 0.05:
            arrived.append(f)
    q = LinkQuality()
    q.vehicle = (1, 1)
    _feed(q, v, arrived)
    s = q.summary()["vehicle"]
    # last frame may be a swapped one: the count is exact up to the frames never followed by a later one
    assert s["received"] == len(kept)
    lost = len(sent) - len(kept)
    missing_at_end = sent.index(kept[-1]) if kept[-1] in sent else 0
    tail = len(sent) - 1 - max(sent.index(f) for f in kept)  # lost after the last arrival: invisible
    assert s["lost"] == lost - tail, (s, lost, tail, missing_at_end)
    assert s["duplicates"] == len(arrived) - len(kept)
    assert s["reordered"] > 0
    assert s["loss"] == pytest.approx((lost - tail) / (len(kept) + lost - tail))


def test_sources_are_separate_and_a_long_silence_restarts_the_count():
    a, b = _Vehicle(1, 1), _Vehicle(1, 154)
    q = LinkQuality()
    q.vehicle = (1, 1)
    fa, fb = a.frames(300), b.frames(300)
    for i in range(300):
        q.observe(a.decode(fa[i]), i * 0.01)
        if i % 2 == 0:  # b loses every other frame
            q.observe(b.decode(fb[i]), i * 0.01)
    s = q.summary()
    assert s["vehicle"]["lost"] == 0 and s["sources"]["1/154"]["lost"] == 149
    # 5 s of silence, then the sequence goes on 100 frames further: not counted as 99 lost
    more = a.frames(200)
    q.observe(a.decode(more[100]), 300 * 0.01 + 5.0)
    assert q.summary()["vehicle"]["lost"] == 0 and q.summary()["vehicle"]["restarts"] == 1


def test_timesync_round_trip_and_what_is_not_an_answer():
    q = LinkQuality()
    enc = M.MAVLink(None, srcSystem=1, srcComponent=1)
    dec = M.MAVLink(None)

    def reply(tc1, ts1):
        buf = M.MAVLink_timesync_message(tc1, ts1).pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return dec.decode(bytearray(buf))

    assert q.timesync_due(0.0)
    ts1 = q.timesync_request(10.0)
    assert not q.timesync_due(10.5) and q.timesync_due(11.0)
    q.observe(reply(0, ts1), 10.01)  # tc1 = 0: the vehicle's own request, not an answer
    q.observe(reply(123, ts1 + 1), 10.02)  # not one of ours
    assert q.rtt_recent_ms is None
    q.observe(reply(123, ts1), 10.2)
    assert q.rtt_recent_ms == pytest.approx(200.0)
    q.observe(reply(123, ts1), 10.3)  # a duplicated answer counts once
    assert q.summary()["rtt_ms"]["samples"] == 1
    ts2 = q.timesync_request(11.0)
    q.observe(reply(5, ts2), 11.01)
    assert q.rtt_recent_ms == pytest.approx(10.0)  # the smaller of the last two
    assert q.latency_exceeded(150.0) is None
    ts3 = q.timesync_request(12.0)
    q.observe(reply(5, ts3), 12.3)
    assert q.rtt_recent_ms == pytest.approx(10.0)  # one slow answer is not a trend
    ts4 = q.timesync_request(13.0)
    q.observe(reply(5, ts4), 13.25)
    why = q.latency_exceeded(150.0)
    assert why and "round trip 250 ms" in why and "--max-latency-ms" in why
    assert "round trip 250 ms" in q.poor(13.3)


def test_setpoint_rate_and_gap_and_poor():
    q = LinkQuality(expected_setpoint_hz=250.0)
    t = 0.0
    for i in range(1000):
        q.setpoint_sent(t)
        t += 0.004
    assert q.setpoint_rate_hz() == pytest.approx(250.0)
    assert q.poor(t) is None
    t += 0.6  # a 0.6 s stall
    for i in range(400):
        q.setpoint_sent(t)
        t += 0.02  # then 50 Hz
    s = q.summary()
    assert s["max_setpoint_gap_s"] == pytest.approx(0.6 + 0.004)
    assert "setpoints 50/250 Hz" in q.poor(t)


def test_recent_loss_shows_in_poor_and_clears():
    v = _Vehicle()
    q = LinkQuality()
    q.vehicle = (1, 1)
    frames = v.frames(3000)
    t = 0.0
    for i, f in enumerate(frames):
        lossy = 1000 <= i < 2000
        if not (lossy and i % 5 == 0):  # 20 % lost for 10 s
            q.observe(v.decode(f), t)
        if i == 1999:
            assert "loss 20 %" in q.poor(t)
        t += 0.01
    assert q.poor(t) is None  # 10 s clean again


@pytest.mark.wallclock  # TIMESYNC measures the wall-clock round trip
def test_the_built_in_sitl_answers_timesync(sitl_process):
    """A real Connection to a realtime `python -m sitl`: TIMESYNC about once a second, answered."""
    from mavquad.link.connection import Connection

    sitl = sitl_process(57)
    link = Connection(sitl.url)
    try:
        link.wait_vehicle(15.0)
        end = link.clock() + 4.0
        while link.clock() < end:
            link.poll(0.05)
    finally:
        link.close()
    s = link.quality.summary()
    assert s["rtt_ms"]["requests"] >= 3 and s["rtt_ms"]["samples"] >= 3, s
    assert 0 < s["rtt_ms"]["median"] < 50, s  # loopback: well under a millisecond usually
    assert s["vehicle"]["received"] > 100 and s["vehicle_loss"] == 0.0, s


def test_a_statustext_chunk_numbered_like_timesync_is_not_a_timesync():
    """STATUSTEXT has a field called ``id`` (its chunk number), which shadows pymavlink's class
    attribute ``id``: chunk 111 (TIMESYNC's message id) of a real PX4's long text once passed for a
    TIMESYNC and killed a flight with AttributeError 'tc1'. The link quality reads the header's id."""
    q = LinkQuality()
    enc = M.MAVLink(None, srcSystem=1, srcComponent=1)
    text = M.MAVLink_statustext_message(6, b"a chunk of a long text", M.MAVLINK_MSG_ID_TIMESYNC, 1)
    msg = M.MAVLink(None).decode(bytearray(text.pack(enc)))
    assert msg.id == M.MAVLINK_MSG_ID_TIMESYNC  # the field, as pymavlink decodes it
    q.observe(msg, 1.0)
    assert q.frames == 1 and q.timesync_answered == 0
