"""PX4's byte-wise parameter encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE): an
int32 parameter's four bytes travel as the float ``param_value``. The one place that does it,
for the bridge (reading PX4) and the SITL (being PX4)."""

from __future__ import annotations

import struct


def int32_to_wire(value) -> float:
    """int32 -> the float whose bytes are the int's (what PARAM_VALUE / PARAM_SET carry)."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def wire_to_int32(wire: float) -> int:
    """The float of PARAM_VALUE / PARAM_SET -> the int32 whose bytes it carries."""
    return struct.unpack("<i", struct.pack("<f", wire))[0]
