"""MAVLink 2 signing keys, in the one format the bridge and the built-in SITL share.

A key is written as 64 hex digits (the 32-byte secret itself) or as a passphrase, hashed
with SHA-256 as MAVProxy's ``signing setup PASSPHRASE`` does, so a key set on an autopilot
from MAVProxy is given here by the same passphrase. ``mavquad sitl --signing-key KEY`` takes
it on the command line, ``mavquad fly --signing-key-file F`` from a file (a key on a
command line is visible to every user of the machine in ``ps``). The signing itself is
pymavlink's (``MAVLink.signing``, as ``mavutil.mavfile.setup_signing`` fills it): this
module only parses keys and words the errors a signed link produces.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["parse_signing_key", "read_signing_key_file", "UNSIGNED_ALLOWED", "silence_hint"]

KEY_BYTES = 32
#: What PX4 accepts unsigned even with signing on (mavlink_sign_control.cpp): a radio's own
#: status and traffic reports come from equipment that holds no key.
UNSIGNED_ALLOWED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE,
                              mavlink.MAVLINK_MSG_ID_COLLISION})


def parse_signing_key(text: str) -> bytes:
    """The 32-byte key for ``text``: 64 hex digits are the key itself; anything else is a
    passphrase hashed with SHA-256. Surrounding whitespace is ignored; ValueError if nothing is
    left or the text holds control characters (a line break, a NUL: not a typed passphrase)."""
    if not isinstance(text, str):
        raise ValueError(f"a signing key is text, not {type(text).__name__}")
    t = text.strip()
    if not t:
        raise ValueError("empty signing key")
    if any(ord(c) < 32 or ord(c) == 127 for c in t):
        raise ValueError("the signing key holds control characters (a line break?): give 64 hex digits or a "
                         "one-line passphrase")
    if len(t) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(t)
        except ValueError:
            pass  # 64 characters that are not hex: a passphrase
    return hashlib.sha256(t.encode()).digest()


def read_signing_key_file(path) -> bytes:
    """The key in the file at ``path`` (its text as :func:`parse_signing_key` takes it);
    ValueError naming the file and the problem: missing, unreadable, binary, empty, several lines."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ValueError(f"signing key file {p}: cannot read it: {e.strerror or e}") from None
    if len(raw) > 4096:
        raise ValueError(f"signing key file {p}: {len(raw)} bytes is not a key (64 hex digits or a passphrase)")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"signing key file {p}: not text (a raw binary key?): write the key as 64 hex digits "
                         "or a passphrase") from None
    try:
        return parse_signing_key(text)
    except ValueError as e:
        raise ValueError(f"signing key file {p}: {e}") from None


def silence_hint(signing: bool, vehicle_frames: int, vehicle_signed: int, rejected_unsigned: int = 0,
                 bad_signatures: int = 0) -> str:
    """Why the vehicle may not be answering, from what its packets looked like ("" if nothing
    points at signing). ``vehicle_frames`` / ``vehicle_signed``: frames seen from the vehicle and
    how many carried a signature; ``rejected_unsigned`` / ``bad_signatures``: what our own
    pymavlink dropped (``MAVLink.signing.reject_count`` / ``badsig_count``)."""
    if not signing:
        if vehicle_signed > 0:
            return ("no response to commands: is the link signed? (the vehicle's packets are signed; give "
                    "--signing-key-file)")
        return ""
    if bad_signatures > 0:
        return (f"the vehicle signs with another key ({bad_signatures} packets with a wrong signature dropped): "
                "check --signing-key-file")
    if rejected_unsigned > 0 and vehicle_signed == 0:
        return (f"the vehicle does not sign its packets ({rejected_unsigned} unsigned packets dropped): set the key "
                "on the autopilot or drop --signing-key-file")
    return ""
