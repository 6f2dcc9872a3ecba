"""The ArduPilot flavour's logic against a scripted ArduCopter (the answers of
protocol/ARDUPILOT_GUIDED.md): GUID_OPTIONS gating, MOT_THST_HOVER, GUIDED by ACK and heartbeat,
arming retried while the EKF is not ready. Not a substitute for a real ArduCopter SITL."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as M

from mavquad.link import ardupilot
from mavquad.link.connection import Connection, LinkError


class FakeArduCopter:
    """Answers like ArduCopter: float-cast params, custom_mode = mode number, arm refused N times."""

    def __init__(self, guid_options: int = 0, refuse_arm: int = 2) -> None:
        self.mav = M.MAVLink(None, 1, 1)
        self.params = {"GUID_OPTIONS": (float(guid_options), M.MAV_PARAM_TYPE_INT32),
                       "MOT_THST_HOVER": (0.39, M.MAV_PARAM_TYPE_REAL32)}
        self.mode, self.armed, self.refuse_arm = 0, False, refuse_arm
        self.parser = M.MAVLink(None, 1, 1)
        self.out = bytearray()
        self._emit(self._heartbeat())

    def _heartbeat(self):
        return self.mav.heartbeat_encode(2, 3, 1 | (128 if self.armed else 0), self.mode, 3, 3)

    def _emit(self, msg) -> None:
        self.out.extend(msg.pack(self.mav))

    def send(self, data: bytes) -> None:
        for m in self.parser.parse_buffer(data) or ():
            t = m.get_type()
            if t == "PARAM_REQUEST_READ" and m.param_id in self.params:
                v, ty = self.params[m.param_id]
                self._emit(self.mav.param_value_encode(m.param_id.encode(), v, ty, len(self.params), 0))
            elif t == "PARAM_SET" and m.param_id in self.params:
                self.params[m.param_id] = (m.param_value, self.params[m.param_id][1])
                self._emit(self.mav.param_value_encode(m.param_id.encode(), m.param_value, m.param_type, 2, 0))
            elif t == "COMMAND_LONG":
                result = 0
                if m.command == 176:
                    self.mode = int(m.param2)
                elif m.command == 400:
                    if self.refuse_arm > 0:
                        self.refuse_arm -= 1
                        result = 4
                        self._emit(self.mav.statustext_encode(3, b"Arm: Need Position Estimate"))
                    else:
                        self.armed = True
                self._emit(self.mav.command_ack_encode(m.command, result, 0, 0, 245, 191))
                self._emit(self._heartbeat())

    def recv(self) -> bytes:
        data, self.out = bytes(self.out), bytearray()
        return data


def connect(fake) -> Connection:
    link = Connection(transport=fake)
    link.wait_vehicle(2.0)
    assert link.telemetry.autopilot == 3
    return link


def test_guid_options_without_thrust_bit_is_refused_without_consent():
    link = connect(FakeArduCopter(guid_options=0))
    with pytest.raises(LinkError, match="GUID_OPTIONS = 0.*climb rate"):
        ardupilot.check_thrust_semantics(link, allow_param_change=False)


def test_guid_options_set_with_consent_and_hover_thrust_read():
    fake = FakeArduCopter(guid_options=2)
    link = connect(fake)
    ardupilot.check_thrust_semantics(link, allow_param_change=True)
    assert fake.params["GUID_OPTIONS"][0] == 10.0  # 2 | 8, sent as a float cast (not PX4's byte-wise int)
    assert abs(ardupilot.hover_thrust_norm(link) - 0.39) < 1e-6


def test_guided_and_arming_retried_until_the_ekf_is_ready():
    fake = FakeArduCopter(guid_options=8, refuse_arm=2)
    link = connect(fake)
    ardupilot.check_thrust_semantics(link, allow_param_change=False)  # bit already set: nothing to do
    ardupilot.set_mode(link, "GUIDED")
    assert ardupilot.current_mode(link) == "GUIDED"
    ardupilot.arm(link, timeout_s=20.0, clock=iter(range(100)).__next__)
    assert link.telemetry.armed
    assert any("Need Position Estimate" in text for _, text in link.telemetry.statustexts)
