"""Messages handed over in process, without the wire.

The embedded SITL can give its client pymavlink message objects instead of the bytes they pack
to (``SitlServer.open_loopback(messages=True)``): the same encoders on one side and the same
decoders on the other, minus packing, parsing and float32 rounding. That is how ``mavquad sim
--interface attitude|rates`` flies a mission through the SITL's inner loop without MAVLink
bytes, and it isolates what the wire itself changes in a ``mavquad fly`` run.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink


def stamp(msg, mav: mavlink.MAVLink):
    """Give ``msg`` the header ``mav.send`` would (sequence number, system and component ids,
    which the receiver reads with ``get_srcSystem()`` and friends) without packing it."""
    msg._header = mavlink.MAVLink_header(type(msg).id, 0, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent)
    mav.seq = (mav.seq + 1) % 256
    return msg
