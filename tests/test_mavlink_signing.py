"""MAVLink 2 signing: the key file, right key accepted; unsigned, wrong key, replay rejected."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from adapters.errors import TransportError
from adapters.events import Hotspot
from adapters.mavlink_codec import MavlinkDecoder, MavlinkEncoder, RawFrame
from adapters.mavlink_signing import (
    SignatureVerifier,
    SigningKeyError,
    key_from_passphrase,
    load_signing_key,
)
from planner.geo import LocalFrame

FRAME = LocalFrame(38.5382, -121.7617)
KEY = key_from_passphrase("field secret")
OTHER = key_from_passphrase("not the field secret")


def hotspot_frame(enc: MavlinkEncoder, hid: int = 1) -> bytes:
    return enc.hotspot(hid, 38.5382, -121.7617, 2.0, 1.0)


def hotspots(dec: MavlinkDecoder, frame: bytes) -> list[int]:
    return [e.hotspot_id for e in dec.receive_datagram(frame, 1) if isinstance(e, Hotspot)]


def test_key_file_passphrase_is_mavproxy_sha256(tmp_path: Path) -> None:
    p = tmp_path / "key"
    p.write_text("field secret\n")
    assert load_signing_key(p) == hashlib.sha256(b"field secret").digest() == KEY


def test_key_file_hex_line_is_the_key(tmp_path: Path) -> None:
    p = tmp_path / "key"
    p.write_text("  " + KEY.hex().upper() + "\n\n")
    assert load_signing_key(p) == KEY


@pytest.mark.parametrize("content,needle", [("", "empty"), ("a\nb\n", "one line")])
def test_bad_key_files_are_one_line_errors(tmp_path: Path, content: str, needle: str) -> None:
    p = tmp_path / "key"
    p.write_text(content)
    with pytest.raises(SigningKeyError) as ei:
        load_signing_key(p)
    assert needle in str(ei.value) and str(p) in str(ei.value) and "\n" not in str(ei.value)
    assert isinstance(ei.value, TransportError)


def test_missing_key_file(tmp_path: Path) -> None:
    with pytest.raises(SigningKeyError, match="not found"):
        load_signing_key(tmp_path / "nope")


def test_signed_frames_with_the_right_key_are_accepted() -> None:
    enc = MavlinkEncoder(1, signing_key=KEY)
    dec = MavlinkDecoder(FRAME, 1, signing_key=KEY)
    frames = [hotspot_frame(enc, i) for i in range(1, 21)]
    assert all(f[2] & 1 for f in frames)               # the signed flag
    got = [h for f in frames for h in hotspots(dec, f)]
    assert got == list(range(1, 21))
    assert dec.counters()["accepted"] == 20


def test_unsigned_wrong_key_and_replay_are_rejected_and_counted() -> None:
    dec = MavlinkDecoder(FRAME, 1, signing_key=KEY)
    good = MavlinkEncoder(1, signing_key=KEY)
    first = hotspot_frame(good, 1)
    assert hotspots(dec, first) == [1]
    assert hotspots(dec, hotspot_frame(MavlinkEncoder(1), 2)) == []
    assert hotspots(dec, hotspot_frame(MavlinkEncoder(1, signing_key=OTHER), 3)) == []
    assert hotspots(dec, first) == []                   # the same frame again
    tampered = bytearray(hotspot_frame(good, 4))
    tampered[-1] ^= 0x01
    assert hotspots(dec, bytes(tampered)) == []
    c = dec.counters()
    assert (c["unsigned"], c["bad_signature"], c["replay"]) == (1, 2, 1)
    # the stream goes on: a newer genuine frame is accepted
    assert hotspots(dec, hotspot_frame(good, 5)) == [5]
    raws = [e for e in dec.receive_datagram(hotspot_frame(good, 6), 1) if isinstance(e, RawFrame)]
    assert len(raws) == 1 and raws[0].data[2] & 1


def test_forged_frame_cannot_push_the_timestamp_forward() -> None:
    """pymavlink's own check records the timestamp before the signature; ours does not."""
    good = MavlinkEncoder(1, signing_key=KEY)
    forger = MavlinkEncoder(1, signing_key=OTHER)
    forger.mav.signing.timestamp = good.mav.signing.timestamp + 10**9
    dec = MavlinkDecoder(FRAME, 1, signing_key=KEY)
    assert hotspots(dec, hotspot_frame(forger, 1)) == []
    assert hotspots(dec, hotspot_frame(good, 2)) == [2]
    assert dec.counters()["bad_signature"] == 1


def test_old_timestamp_on_a_new_stream_is_a_replay() -> None:
    v = SignatureVerifier(KEY)
    a = MavlinkEncoder(1, compid=1, signing_key=KEY)
    b = MavlinkEncoder(1, compid=2, signing_key=KEY)
    b.mav.signing.timestamp = a.mav.signing.timestamp - 61 * 100_000   # 61 s older
    assert v.check(hotspot_frame(a), 1, 1) is None
    assert v.check(hotspot_frame(b), 1, 2) == "replay"


def test_wrong_sysid_is_checked_before_the_signature() -> None:
    dec = MavlinkDecoder(FRAME, 1, signing_key=KEY)
    assert hotspots(dec, hotspot_frame(MavlinkEncoder(9, signing_key=OTHER))) == []
    assert dec.counters()["wrong_sysid"] == 1 and dec.counters()["bad_signature"] == 0


def test_signing_off_accepts_signed_frames() -> None:
    dec = MavlinkDecoder(FRAME, 1)
    assert hotspots(dec, hotspot_frame(MavlinkEncoder(1, signing_key=OTHER), 3)) == [3]
