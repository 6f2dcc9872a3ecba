"""Messages nobody reads, left packed: pymavlink's own frame check, the payload unpacked on demand.

A PX4 onboard link streams ~860 messages a second to a bridge asking for 250 Hz attitude and
odometry (measured against ``mavquad sitl``; PX4 SIH is alike): ATTITUDE at 100 Hz, GPS_RAW_INT,
ALTITUDE, VFR_HUD, POSITION_TARGET_LOCAL_NED, ... which the bridge never reads, only logs. pymavlink
unpacks every field of every one of them. :class:`SelectiveMAVLink` is pymavlink's ``MAVLink``
with one change in ``decode``: an unsigned MAVLink 2 frame of an id in :data:`UNREAD_IDS`, whole
and with the right CRC (checked as pymavlink checks it, with the message's CRC_EXTRA), comes out
as an *unread* message — an instance of pymavlink's own class for that id whose fields are not
unpacked yet. Its header, frame (``get_msgbuf``, what the tlog writes), type and id are there;
the first read of anything else decodes the frame with pymavlink's ``decode``, and the object
becomes exactly the message pymavlink would have made. Anything else — MAVLink 1, a signed frame,
a link with a signing key, a wrong length or CRC — goes to pymavlink's ``decode`` unchanged, which
checks signatures and says what is wrong with a bad frame.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

#: What the bridge reads of the messages it receives as they arrive (mavquad.link.telemetry and
#: mavquad.link.quality; the rest is logged). Reading another message's field still works: it
#: is decoded then. GLOBAL_POSITION_INT (50 Hz on PX4's onboard link) is kept as it came and read
#: only during the take-off (``VehicleTelemetry.relative_alt_m``).
READ_TYPES = frozenset({
    "HEARTBEAT", "TIMESYNC", "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE", "SYS_STATUS", "ESTIMATOR_STATUS",
    "ODOMETRY", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "EXTENDED_SYS_STATE",
    "SERVO_OUTPUT_RAW", "HOME_POSITION", "ATTITUDE_TARGET", "HIL_STATE_QUATERNION",
    "SIM_STATE", "GPS_GLOBAL_ORIGIN", "MESSAGE_INTERVAL", "AUTOPILOT_VERSION", "MISSION_ACK",
    "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_CURRENT",
})
#: The common dialect's ids outside READ_TYPES.
UNREAD_IDS = frozenset(i for i, t in mavlink.mavlink_map.items() if t.msgname not in READ_TYPES)

_V2 = mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_crc16 = mavlink.x25crc
_plain = mavlink.MAVLink(None)  # decodes unread frames on demand: unsigned frames only, no signing state
_plain.robust_parsing = True


class _Unread:
    """Mixed into pymavlink's class of the message's id: a missing attribute decodes the frame."""

    def __getattr__(self, name):
        d = self.__dict__
        if name.startswith("__") or "_msgbuf" not in d:
            raise AttributeError(name)
        full = _plain.decode(bytearray(d["_msgbuf"]))
        d.update(full.__dict__)
        self.__class__ = type(full)
        return getattr(self, name)


_UNREAD_CLASSES: dict = {}


def _unread_class(msgtype):
    cls = _UNREAD_CLASSES.get(msgtype)
    if cls is None:
        cls = _UNREAD_CLASSES[msgtype] = type(f"Unread_{msgtype.msgname}", (_Unread, msgtype), {})
    return cls


class SelectiveMAVLink(mavlink.MAVLink):
    """pymavlink's MAVLink, the frames of :data:`UNREAD_IDS` left unread (see the module's doc)."""

    def decode(self, msgbuf):
        if (msgbuf[0] == _V2 and not msgbuf[2] & _SIGNED and len(msgbuf) == msgbuf[1] + 12
                and self.signing.secret_key is None):
            msg_id = msgbuf[7] | msgbuf[8] << 8 | msgbuf[9] << 16
            if msg_id in UNREAD_IDS:
                msgtype = mavlink.mavlink_map[msg_id]
                crc = msgbuf[-2] | msgbuf[-1] << 8
                crcbuf = msgbuf[1:-2]
                crcbuf.append(msgtype.crc_extra)
                if _crc16(crcbuf).crc == crc:
                    m = object.__new__(_unread_class(msgtype))
                    m.__dict__.update(
                        _header=mavlink.MAVLink_header(msg_id, 0, msgbuf[3], msgbuf[1], msgbuf[4], msgbuf[5],
                                                       msgbuf[6]),
                        _msgbuf=msgbuf, _crc=crc, _type=msgtype.msgname, _signed=False, _link_id=None)
                    return m
        return mavlink.MAVLink.decode(self, msgbuf)


def make_selective(mav) -> None:
    """Turn a pymavlink ``MAVLink`` object (one that mavutil made) into a :class:`SelectiveMAVLink`."""
    if type(mav) is mavlink.MAVLink:
        mav.__class__ = SelectiveMAVLink
