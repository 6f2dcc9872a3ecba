"""mavquad.link.unread: the messages the bridge does not read stay packed, and are still exactly
pymavlink's messages the moment anything reads them."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavquad.link.unread import READ_TYPES, UNREAD_IDS, SelectiveMAVLink


def _frame(msg, seq=7) -> bytearray:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = seq
    return bytearray(msg.pack(mav))


def _attitude():
    return mavlink.MAVLink_attitude_message(1234, 0.1, -0.2, 0.3, 0.01, 0.02, -0.03)


def test_an_unread_message_has_its_header_and_frame_and_decodes_on_first_read():
    frame = _frame(_attitude())
    m = SelectiveMAVLink(None).decode(bytearray(frame))
    assert type(m).__name__ == "Unread_ATTITUDE" and "roll" not in m.__dict__  # not unpacked
    assert isinstance(m, mavlink.MAVLink_attitude_message)
    assert (m.get_type(), m.id, m.get_msgId(), m.get_seq(), m.get_srcSystem(), m.get_srcComponent()) == \
        ("ATTITUDE", mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_ATTITUDE, 7, 1, 1)
    assert bytes(m.get_msgbuf()) == bytes(frame) and not m.get_signed()
    assert m.roll == pytest.approx(0.1) and m.yawspeed == pytest.approx(-0.03)  # the first read decodes
    assert type(m) is mavlink.MAVLink_attitude_message
    ref = mavlink.MAVLink(None).decode(bytearray(frame))
    assert m.to_dict() == ref.to_dict() and m.get_payload() == ref.get_payload() and m.get_crc() == ref.get_crc()


def test_what_the_bridge_reads_is_decoded_at_once():
    assert mavlink.MAVLINK_MSG_ID_ODOMETRY not in UNREAD_IDS and "ODOMETRY" in READ_TYPES
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 157, 6 << 16, 4, 3)
    m = SelectiveMAVLink(None).decode(_frame(hb))
    assert type(m) is mavlink.MAVLink_heartbeat_message and m.__dict__["custom_mode"] == 6 << 16


def test_a_bad_crc_or_length_is_refused_as_pymavlink_refuses_it():
    frame = _frame(_attitude())
    frame[12] ^= 0xFF  # a payload byte
    with pytest.raises(mavlink.MAVError, match="CRC"):
        SelectiveMAVLink(None).decode(frame)
    with pytest.raises(mavlink.MAVError, match="length"):
        SelectiveMAVLink(None).decode(_frame(_attitude())[:-3])


def test_the_parser_hands_out_unread_messages_and_resynchronises_past_garbage():
    mav = SelectiveMAVLink(None)
    mav.robust_parsing = True
    out = mav.parse_buffer(b"\x01\x02garbage" + bytes(_frame(_attitude())) + bytes(_frame(_attitude(), seq=8)))
    good = [m for m in out if m.get_type() != "BAD_DATA"]
    assert [m.get_seq() for m in good] == [7, 8] and all(m.get_type() == "ATTITUDE" for m in good)


def test_signed_frames_and_links_with_a_key_go_through_pymavlinks_decode():
    key = bytes(range(32))
    sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    sender.signing.secret_key, sender.signing.sign_outgoing, sender.signing.link_id = key, True, 0
    signed = bytearray(_attitude().pack(sender))
    m = SelectiveMAVLink(None).decode(bytearray(signed))
    assert type(m) is mavlink.MAVLink_attitude_message  # decoded in full: pymavlink counts the signature
    keyed = SelectiveMAVLink(None)
    keyed.signing.secret_key = key
    with pytest.raises(mavlink.MAVError, match="signature"):  # unsigned on a keyed link: pymavlink's rule
        keyed.decode(_frame(_attitude()))


def test_global_position_int_is_read_only_when_its_height_is_asked():
    """GLOBAL_POSITION_INT (50 Hz) comes unread; VehicleTelemetry.relative_alt_m decodes the last
    one when asked: the value a full decode gives."""
    from mavquad.link.telemetry import VehicleTelemetry

    gpi = mavlink.MAVLink_global_position_int_message(5000, 473977418, 85455939, 490000, 2512, 10, -20, 30, 9000)
    m = SelectiveMAVLink(None).decode(_frame(gpi))
    assert type(m).__name__ == "Unread_GLOBAL_POSITION_INT" and "relative_alt" not in m.__dict__
    t = VehicleTelemetry()
    assert t.relative_alt_m is None
    t.update(m, 12.5)
    assert "relative_alt" not in m.__dict__ and t.relative_alt_wall_s == 12.5  # taken, not decoded
    assert t.relative_alt_m == pytest.approx(2.512) and t.height_above_home_m() == pytest.approx(2.512)
    full = VehicleTelemetry()
    full.update(mavlink.MAVLink(None).decode(_frame(gpi)), 12.5)
    assert full.relative_alt_m == t.relative_alt_m
