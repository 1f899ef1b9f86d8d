"""Fuzzing the MAVLink decoder: random bytes and mutated frames never raise; datagrams are
boundaries; in a byte stream the resync loss is measured and bounded."""

from __future__ import annotations

import logging
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.events import Hotspot, ObstacleTrack, UavState
from adapters.mavlink_codec import MavlinkDecoder, MavlinkEncoder, RawFrame
from planner.field import grid_field

FIELD = grid_field(4, 4)
FRAME = FIELD.frame


@pytest.fixture(autouse=True)
def _quiet_rejections() -> None:
    logging.getLogger("adapters.mavlink_codec").setLevel(logging.ERROR)


def geo(x: float, y: float) -> tuple[float, float]:
    lat, lon = FRAME.to_geodetic(x, y)
    return float(lat), float(lon)


def valid_frames(n: int, seed: int = 0) -> list[bytes]:
    """A mix of every message the gateway reads, each with a distinct sequence."""
    rng = random.Random(seed)
    enc = MavlinkEncoder(1)
    out = []
    for i in range(n):
        x, y = rng.uniform(-20, 20), rng.uniform(-5, 5)
        k = i % 5
        if k == 0:
            out.append(enc.global_position_int(*geo(x, y), 30, 30, 1, 2, 0, 90, i))
        elif k == 1:
            out.append(enc.adsb_vehicle(1000 + i, *geo(x, y), 0, 2, 1, 18))
        elif k == 2:
            out.append(enc.hotspot(i, *geo(x, y), 3, 1))
        elif k == 3:
            out.append(enc.heartbeat())
        else:
            out.append(enc.terrain_patch(i, *geo(x, y), 2, 1.5))
    return out


def mutate(frame: bytes, rng: random.Random) -> bytes:
    b = bytearray(frame)
    op = rng.randrange(6)
    if op == 0:                                  # flip bytes
        for _ in range(rng.randint(1, 3)):
            b[rng.randrange(len(b))] ^= rng.randrange(1, 256)
    elif op == 1:                                # truncate
        del b[rng.randrange(1, len(b)):]
    elif op == 2:                                # insert random bytes
        i = rng.randrange(len(b) + 1)
        b[i:i] = rng.randbytes(rng.randint(1, 20))
    elif op == 3:                                # delete a span
        i = rng.randrange(len(b))
        del b[i:i + rng.randint(1, 10)]
    elif op == 4:                                # lie about the length
        b[1] = rng.randrange(256)
    else:                                        # a random prefix ending in a start marker
        b[0:0] = rng.randbytes(rng.randint(0, 8)) + bytes([rng.choice((0xFD, 0xFE))])
    return bytes(b)


def test_one_mebibyte_of_random_bytes_never_raises() -> None:
    rng = random.Random(42)
    data = rng.randbytes(1 << 20)
    dec = MavlinkDecoder(FRAME, 1)
    pos = 0
    while pos < len(data):
        n = rng.randint(1, 1500)
        for e in dec.receive_datagram(data[pos:pos + n], 0):
            assert isinstance(e, RawFrame | UavState | ObstacleTrack | Hotspot) or e is not None
        pos += n
    stream = MavlinkDecoder(FRAME, 1)
    for i in range(0, len(data), 4096):
        stream.receive_stream(data[i:i + 4096], 0)
    c = dec.counters()
    assert c["garbage"] > 0 and sum(c.values()) > 0
    assert len(stream._pending) < 300                     # never buffers more than a frame


def test_ten_thousand_mutated_datagrams_interleaved_with_valid_ones() -> None:
    rng = random.Random(7)
    frames = valid_frames(500)
    dec = MavlinkDecoder(FRAME, 1)
    valid_after_bad = 0
    for i in range(10_000):
        bad = mutate(frames[i % len(frames)], rng)
        dec.receive_datagram(bad, i)                        # anything, but no exception
        good = frames[(i * 7) % len(frames)]
        ev = dec.receive_datagram(good, i)
        raws = [e for e in ev if isinstance(e, RawFrame)]
        assert len(raws) == 1 and raws[0].data == good, (bad.hex(), good.hex())
        valid_after_bad += 1
    assert valid_after_bad == 10_000
    c = dec.counters()
    for reason in ("bad_crc", "truncated", "garbage"):
        assert c[reason] > 100, c


def _stream_loss(decoder_feed, frames: list[bytes], rng: random.Random,
                 corrupt_every: int) -> tuple[int, int]:
    """Corrupt every k-th frame in a byte stream; (intact frames sent, intact frames lost)."""
    parts = []
    intact = []
    for i, f in enumerate(frames):
        if i % corrupt_every == corrupt_every - 1:
            parts.append(mutate(f, rng))
        else:
            parts.append(f)
            intact.append(f)
    data = b"".join(parts)
    got = decoder_feed(data)
    want = set(intact)
    return len(intact), len(want - got)


def test_stream_resync_loss_is_bounded_and_smaller_than_pymavlink() -> None:
    from adapters.mavlink_dialect import load_dialect

    frames = valid_frames(20_000, seed=3)     # sequence numbers and contents make most unique
    rng = random.Random(11)

    def ours(data: bytes) -> set[bytes]:
        dec = MavlinkDecoder(FRAME, 1)
        got: set[bytes] = set()
        for i in range(0, len(data), 1024):
            got.update(e.data for e in dec.receive_stream(data[i:i + 1024], 0)
                       if isinstance(e, RawFrame))
        return got

    def pymavlink(data: bytes) -> set[bytes]:
        mav = load_dialect().MAVLink(None)
        mav.robust_parsing = True
        got: set[bytes] = set()
        for i in range(0, len(data), 1024):
            for m in mav.parse_buffer(data[i:i + 1024]) or []:
                if m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN"):
                    got.add(bytes(m.get_msgbuf()))
        return got

    sent, lost = _stream_loss(ours, frames, random.Random(11), corrupt_every=10)
    sent_p, lost_p = _stream_loss(pymavlink, frames, random.Random(11), corrupt_every=10)
    print(f"\nstream resync loss, 1 frame in 10 corrupted: ours {lost}/{sent} "
          f"({lost / sent:.3%}), pymavlink parse_buffer {lost_p}/{sent_p} ({lost_p / sent_p:.3%})")
    assert sent == sent_p
    assert lost / sent <= 0.002           # measured: ~0
    assert lost <= lost_p
    del rng


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600), st.integers(1, 4096))
def test_junk_in_a_stream_costs_only_the_frames_it_can_reach(junk: bytes, chunk: int) -> None:
    """A false start in the junk spans at most 280 bytes, and may end inside one real frame:
    every frame that starts more than 280 + 300 bytes after the junk must arrive."""
    frames = valid_frames(40)
    data = junk + b"".join(frames)
    dec = MavlinkDecoder(FRAME, 1)
    got: set[bytes] = set()
    for i in range(0, len(data), chunk):
        got.update(e.data for e in dec.receive_stream(data[i:i + chunk], 0)
                   if isinstance(e, RawFrame))
    start = len(junk)
    for f in frames:
        if start > len(junk) + 580:
            assert f in got
        start += len(f)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=400))
def test_any_datagram_is_a_boundary(junk: bytes) -> None:
    dec = MavlinkDecoder(FRAME, 1)
    frame = valid_frames(3)[2]
    dec.receive_datagram(junk, 0)
    ev = dec.receive_datagram(frame, 1)
    assert [e.data for e in ev if isinstance(e, RawFrame)] == [frame]
    assert [type(e) for e in ev if not isinstance(e, RawFrame)] == [Hotspot]
