"""The bridge's telemetry streams (mavquad/offboard/streams.py): what it asks the vehicle for.

Against fakes of the link: what it sends, for each rate the vehicle gave. The flights that use
these rules are in test_offboard.py / test_real_px4.py.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from mavquad.link.connection import LinkError
from mavquad.offboard.streams import LinkStreams
from pymavlink.dialects.v20 import common as mavlink

ATT_Q = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
ODOMETRY = mavlink.MAVLINK_MSG_ID_ODOMETRY


class _Link:
    def __init__(self, result=mavlink.MAV_RESULT_ACCEPTED):
        self.sent, self.result = [], result

    def command(self, command, *params, **kw):
        self.sent.append((command, *params))
        if isinstance(self.result, Exception):
            raise self.result
        return self.result


def _streams(link, odometry_hz, flavour="px4", lockstep=False, rate_hz=250.0):
    ob = SimpleNamespace(flavour=flavour, lockstep=lockstep, rate_hz=rate_hz, _run_lockstep=lambda f: f(link))
    s = LinkStreams(ob, trim_streams=False, servo_output_hz=None, truth=False)
    s.requested_streams = {ODOMETRY: 250.0, ATT_Q: 250.0}
    s.stream_rates_hz = {"ODOMETRY": odometry_hz, "ATTITUDE_QUATERNION": 248.0}
    return s


def test_attitude_quaternion_goes_back_to_its_default_when_odometry_alone_comes_at_the_control_rate():
    link = _Link()
    assert _streams(link, odometry_hz=248.0).withdraw_repeated_attitude()
    assert link.sent == [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, ATT_Q, 0)]  # 0: the autopilot's default rate


@pytest.mark.parametrize("odometry_hz, kw", [
    (124.0, {}),  # real PX4 v1.15.2 SIH: ODOMETRY at its estimator's rate; ATTITUDE_QUATERNION is fresher
    (248.0, {"flavour": "ardupilot"}),  # ArduPilot sends no ODOMETRY stream
    (248.0, {"lockstep": True}),  # in lockstep the per-step ODOMETRY is the state (trim_streams)
    (248.0, {"rate_hz": 500.0}),  # a faster control rate than ODOMETRY comes at
])
def test_attitude_quaternion_stays_at_the_control_rate_otherwise(odometry_hz, kw):
    link = _Link()
    assert not _streams(link, odometry_hz, **kw).withdraw_repeated_attitude()
    assert link.sent == []


@pytest.mark.parametrize("result", [mavlink.MAV_RESULT_DENIED, LinkError("no COMMAND_ACK")])
def test_a_refused_or_lost_withdrawal_only_leaves_the_stream_as_it_was(result):
    link = _Link(result)
    assert not _streams(link, odometry_hz=248.0).withdraw_repeated_attitude()
    assert len(link.sent) == 1
