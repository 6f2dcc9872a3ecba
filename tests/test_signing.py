"""MAVLink 2 signing on the bridge (issue 14, part 5): one key format for `mavquad fly
--signing-key-file` and `mavquad sitl --signing-key`, flights against a signing SITL process,
every unsigned packet rejected there, and a clear error without the key."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

# wallclock (docs/results/test_suite.md): the signing handshake and signed flights over a realtime link
pytestmark = pytest.mark.wallclock

from mavquad.link.signing import parse_signing_key, read_signing_key_file

REPO_ROOT = Path(__file__).resolve().parents[1]
PASSPHRASE = "correct horse battery staple"
SHORT_MISSION = """
[mission]
name = "short"
duration_s = 3.0
[vehicle]
preset = "thesis"
[controller]
name = "pid"
interface = "attitude"
rate_hz = 250.0
[start]
mode = "takeoff"
altitude_m = 2.0
[[waypoints]]
position_m = [0.5, 0.5, 0.5]
"""


def test_key_format_is_the_sitls():
    hexkey = bytes(range(32)).hex()
    assert parse_signing_key(hexkey) == bytes(range(32))
    assert parse_signing_key(f"  {hexkey.upper()}\n") == bytes(range(32))
    assert parse_signing_key(PASSPHRASE) == hashlib.sha256(PASSPHRASE.encode()).digest()  # MAVProxy's rule
    assert parse_signing_key("z" * 64) == hashlib.sha256(b"z" * 64).digest()  # 64 chars, not hex
    for bad in ("", "   \n", "two\nlines", "nul\x00"):
        with pytest.raises(ValueError):
            parse_signing_key(bad)
    # the SITL's --signing-key is this very function
    from sitl.cli import signing_key

    assert signing_key(PASSPHRASE) == parse_signing_key(PASSPHRASE)


def test_key_files(tmp_path):
    f = tmp_path / "key"
    f.write_text(PASSPHRASE + "\n")
    assert read_signing_key_file(f) == parse_signing_key(PASSPHRASE)
    cases = {"missing": None, "empty": b"", "binary": bytes(range(256))[128:160], "lines": b"a\nb\n"}
    for name, content in cases.items():
        p = tmp_path / name
        if content is not None:
            p.write_bytes(content)
        with pytest.raises(ValueError) as e:
            read_signing_key_file(p)
        assert str(p) in str(e.value), name


def _fly(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "mavquad", "fly", *map(str, args)], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("content", ["missing", "empty", "binary"])
def test_fly_with_a_bad_key_file_is_rc_2_before_connecting(tmp_path, content):
    key = tmp_path / "key"
    if content == "empty":
        key.write_text("")
    elif content == "binary":
        key.write_bytes(b"\xff\xfe" * 16)
    r = _fly("missions/thesis/pid_waypoint.toml", "--connect", "udpin:127.0.0.1:9", "--signing-key-file", key,
             "--out", tmp_path / "out", "--connect-timeout", "1", timeout=60)
    assert r.returncode == 2, r.stderr
    assert "signing key file" in r.stderr and str(key) in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out" / "flight.tlog").exists()  # nothing was connected


def _signing_sitl(sitl_process, instance):
    return sitl_process(instance, "--signing-key", PASSPHRASE, "--ready-delay", 0)  # signing is the subject


def test_fly_signed_against_a_signing_sitl_and_every_unsigned_packet_is_rejected(tmp_path, sitl_process):
    """`mavquad sitl --signing-key K` (a process, realtime): `mavquad fly --signing-key-file`
    flies a short mission; the same without the key gets the signing error; the SITL rejected
    exactly the packets the unsigned bridge sent, 100 %, and none of the signed ones."""
    from mavquad.tlog import tlog_summary

    sitl = _signing_sitl(sitl_process, 58)
    mission = tmp_path / "short.toml"
    mission.write_text(SHORT_MISSION)
    key = tmp_path / "key"
    key.write_text(PASSPHRASE + "\n")
    r = _fly(mission, "--connect", sitl.url, "--signing-key-file", key, "--out", tmp_path / "signed")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    signed = tlog_summary(tmp_path / "signed" / "flight.tlog")
    bridge_frames = signed["sources"]["245/191"] - signed["counts"].get("NAMED_VALUE_FLOAT", 0)  # the wire's
    assert signed["mavlink1"] == 0  # MAVLink 2 only: a v1 frame cannot be signed
    assert signed["signed"] >= signed["sources"]["59/1"] + bridge_frames  # both directions signed
    summary = json.loads((tmp_path / "signed" / "summary.json").read_text())
    assert summary["link"]["vehicle_signed_frames"] == summary["link"]["vehicle_frames"] > 0

    r2 = _fly(mission, "--connect", sitl.url, "--out", tmp_path / "unsigned", timeout=120)
    assert r2.returncode == 1, r2.stderr
    assert "no response to commands: is the link signed? (the vehicle's packets are signed; give " \
           "--signing-key-file)" in r2.stderr
    assert "Traceback" not in r2.stderr
    unsigned = tlog_summary(tmp_path / "unsigned" / "flight.tlog")
    sent_unsigned = unsigned["sources"]["245/191"] - unsigned["counts"].get("NAMED_VALUE_FLOAT", 0)
    assert sent_unsigned > 0 and unsigned["signed"] == unsigned["sources"]["59/1"]  # only the vehicle signs

    sitl.stop()
    tail = sitl.stdout_tail
    rejected = int(tail.split(" unsigned rejected")[0].rsplit(",", 1)[1])
    assert rejected == sent_unsigned, (tail, sent_unsigned)  # 100 % of the unsigned input, nothing signed


def test_the_api_signs_too(sitl_process, tmp_path):
    """Offboard(signing_key=...) / Connection(signing_key=...): parameters answered over a signed link."""
    from mavquad.link.connection import Connection

    sitl = _signing_sitl(sitl_process, 59)
    link = Connection(sitl.url, signing_key=parse_signing_key(PASSPHRASE))
    try:
        link.wait_vehicle(15.0)
        assert link.param_get("MPC_THR_HOVER") == pytest.approx(0.5, abs=0.2)
        assert link.mav.signing.goodsig_count > 0 and link.mav.signing.badsig_count == 0
    finally:
        link.close()
    wrong = Connection(sitl.url, signing_key=bytes(32))
    try:
        from mavquad.link.connection import LinkError

        with pytest.raises(LinkError) as e:
            wrong.wait_vehicle(3.0)
        assert "signs with another key" in str(e.value)
    finally:
        wrong.close()
