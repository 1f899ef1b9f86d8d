"""MAVLink codec: round trips of every message, and every kind of bad frame counted."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.events import Hotspot, LinkHealth, ObstacleTrack, RowBox, TerrainPatch, UavState
from adapters.mavlink_codec import (
    REASONS,
    FastEnu,
    MavlinkDecoder,
    MavlinkEncoder,
    RawFrame,
    field_bounds_of,
)
from adapters.mavlink_dialect import load_dialect
from planner.field import grid_field
from planner.geo import LocalFrame

FIELD = grid_field(4, 4)
FRAME = FIELD.frame
BOUNDS = field_bounds_of(FIELD.xy_m)


def geo(x: float, y: float) -> tuple[float, float]:
    lat, lon = FRAME.to_geodetic(x, y)
    return float(lat), float(lon)


def decoder(**kw: object) -> MavlinkDecoder:
    kw.setdefault("field_bounds", BOUNDS)
    return MavlinkDecoder(FRAME, uav_sysid=1, **kw)  # type: ignore[arg-type]


def domain(events: list[object]) -> list[object]:
    return [e for e in events if not isinstance(e, RawFrame)]


def one(dec: MavlinkDecoder, frame: bytes, t_ns: int = 7) -> object:
    ev = dec.receive_datagram(frame, t_ns)
    raws = [e for e in ev if isinstance(e, RawFrame)]
    assert len(raws) == 1 and raws[0].data == frame and raws[0].t_ns == t_ns
    d = domain(ev)
    assert len(d) == 1, (ev, dec.counters())
    return d[0]


def test_dialect_ids_are_free_in_common_and_ardupilotmega() -> None:
    from pymavlink.dialects.v20 import ardupilotmega

    d = load_dialect()
    for msgid in (52500, 52501, 52502):
        assert msgid in d.mavlink_map
        assert msgid not in ardupilotmega.mavlink_map
    assert d.mavlink_map[52500].msgname == "FIELD_TERRAIN_PATCH"
    assert 246 in d.mavlink_map and 276 in d.mavlink_map   # common.xml is included


def test_fast_enu_matches_local_frame() -> None:
    fe = FastEnu(LocalFrame(38.5382, -121.7617, 12.0))
    ref = LocalFrame(38.5382, -121.7617, 12.0)
    rng = np.random.default_rng(1)
    for x, y in rng.uniform(-3000, 3000, size=(200, 2)):
        lat, lon = ref.to_geodetic(x, y)
        e, n = fe.xy(float(lat), float(lon))
        ex, ny = ref.to_enu(float(lat), float(lon))
        assert abs(e - float(ex)) < 1e-6 and abs(n - float(ny)) < 1e-6
        assert abs(e - x) < 1e-3 and abs(n - y) < 1e-3


def test_heartbeat_brings_link_up_then_timeout_and_back() -> None:
    enc = MavlinkEncoder(1)
    dec = decoder(uav_timeout_s=5.0)
    ev = one(dec, enc.heartbeat(), 1_000)
    assert ev == LinkHealth(1_000, True, "heartbeat")
    assert domain(dec.receive_datagram(enc.heartbeat(), 2_000)) == []   # already up
    assert dec.tick(2_000 + 4_000_000_000) == []
    lost = dec.tick(2_000 + 5_000_000_001)
    assert len(lost) == 1 and not lost[0].up
    assert dec.tick(2_000 + 9_000_000_000) == []                        # said once
    back = one(dec, enc.heartbeat(), 10_000_000_000)
    assert isinstance(back, LinkHealth) and back.up


@pytest.mark.parametrize("x,y,vx,vy,vz,hdg", [(0, 0, 0, 0, 0, 0), (12.3, -4.5, 3.2, -1.1, 0.4, 271.5),
                                              (-40, 30, -9.99, 0.01, -2, None)])
def test_global_position_int_round_trip(x: float, y: float, vx: float, vy: float, vz: float,
                                        hdg: float | None) -> None:
    enc = MavlinkEncoder(1)
    lat, lon = geo(x, y)
    ev = one(decoder(), enc.global_position_int(lat, lon, FRAME.alt0_m + 30, 30, vx, vy, vz, hdg))
    assert isinstance(ev, UavState)
    assert ev.x_m == pytest.approx(x, abs=0.1) and ev.y_m == pytest.approx(y, abs=0.1)
    assert ev.z_m == pytest.approx(30, abs=1e-3) and ev.alt_m == pytest.approx(30, abs=1e-3)
    assert (ev.vx_mps, ev.vy_mps, ev.vz_mps) == pytest.approx((vx, vy, vz), abs=0.006)
    if hdg is None:
        assert ev.heading_deg == pytest.approx(math.degrees(math.atan2(vx, vy)) % 360, abs=0.5)
    else:
        assert ev.heading_deg == pytest.approx(hdg, abs=0.01)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-60, 60), y=st.floats(-50, 50), speed=st.floats(0, 15),
       ang=st.floats(0, 2 * math.pi), emitter=st.sampled_from([18, 19]),
       icao=st.integers(1, 2**32 - 1))
def test_adsb_vehicle_round_trip(x: float, y: float, speed: float, ang: float, emitter: int,
                                 icao: int) -> None:
    enc = MavlinkEncoder(1)
    vx, vy = speed * math.sin(ang), speed * math.cos(ang)
    ev = one(decoder(), enc.adsb_vehicle(icao, *geo(x, y), FRAME.alt0_m, vx, vy, emitter))
    assert isinstance(ev, ObstacleTrack)
    assert ev.track_id == icao and ev.source == "adsb" and ev.emitter_type == emitter
    assert math.hypot(ev.x_m - x, ev.y_m - y) < 0.1
    assert math.hypot(ev.vx_mps - vx, ev.vy_mps - vy) < 0.01


def test_camera_tracking_round_trip() -> None:
    enc = MavlinkEncoder(1, compid=100)
    ev = one(decoder(), enc.camera_tracking_geo_status(3, *geo(5, 6), 10, 1.5, -2.0))
    assert isinstance(ev, ObstacleTrack) and ev.source == "camera" and ev.track_id == 3
    assert (ev.x_m, ev.y_m) == pytest.approx((5, 6), abs=0.1)
    assert (ev.vx_mps, ev.vy_mps) == pytest.approx((1.5, -2.0), abs=1e-5)
    # a MAVLink camera (device id 0): the track id is its component id
    ev = one(decoder(), enc.camera_tracking_geo_status(0, *geo(5, 6), 10, 0, 0))
    assert isinstance(ev, ObstacleTrack) and ev.track_id == 100
    # not tracking: counted, no event
    dec = decoder()
    assert domain(dec.receive_datagram(enc.camera_tracking_geo_status(
        3, *geo(5, 6), 10, 0, 0, tracking_status=0), 1)) == []
    assert dec.rejected["not_tracking"] == 1


def test_terrain_patch_round_trip_disc_and_polygon() -> None:
    enc = MavlinkEncoder(1)
    ev = one(decoder(), enc.terrain_patch(9, *geo(-3, 4), 2.5, 3.0))
    assert isinstance(ev, TerrainPatch) and ev.patch_id == 9 and ev.vertices_m == ()
    assert (ev.x_m, ev.y_m, ev.radius_m, ev.severity) == pytest.approx((-3, 4, 2.5, 3.0),
                                                                        abs=0.1)
    poly = [(-3 + 2 * math.cos(a), 4 + 2 * math.sin(a)) for a in np.linspace(0, 6, 8)]
    ev = one(decoder(), enc.terrain_patch(10, *geo(-3, 4), 0.0, 1.25, [geo(*p) for p in poly]))
    assert isinstance(ev, TerrainPatch) and len(ev.vertices_m) == 8
    for (px, py), (qx, qy) in zip(poly, ev.vertices_m, strict=True):
        assert math.hypot(px - qx, py - qy) < 0.1


def test_row_box_and_hotspot_round_trip() -> None:
    enc = MavlinkEncoder(1)
    for b in FIELD.boxes[:5]:
        ev = one(decoder(), enc.row_box(b.row_id, [geo(*c) for c in b.corners_m], 0.75))
        assert isinstance(ev, RowBox) and ev.row_id == b.row_id
        assert ev.confidence == pytest.approx(0.75)
        for (px, py), (qx, qy) in zip(b.corners_m, ev.corners_m, strict=True):
            assert math.hypot(px - qx, py - qy) < 0.1
    ev = one(decoder(), enc.hotspot(4, *geo(7, -8), 5.0, 2.0))
    assert isinstance(ev, Hotspot) and ev.hotspot_id == 4
    assert (ev.x_m, ev.y_m, ev.radius_m, ev.weight) == pytest.approx((7, -8, 5, 2), abs=0.1)


def test_several_frames_in_one_datagram_all_decode() -> None:
    enc = MavlinkEncoder(1)
    data = enc.heartbeat() + enc.hotspot(1, *geo(0, 0), 1, 1) + enc.adsb_vehicle(
        5, *geo(1, 1), 0, 1, 0)
    ev = decoder().receive_datagram(data, 3)
    assert [type(e).__name__ for e in domain(ev)] == ["LinkHealth", "Hotspot", "ObstacleTrack"]


def test_encoder_refuses_invalid_values() -> None:
    from adapters.errors import EncodeError

    enc = MavlinkEncoder(1)
    with pytest.raises(EncodeError):
        enc.hotspot(1, float("nan"), 0, 1, 1)
    with pytest.raises(EncodeError):
        enc.terrain_patch(1, 0, 0, 1, 1, [(0.0, 0.0)] * 9)
    with pytest.raises(EncodeError):
        enc.row_box(1, [(0.0, 0.0)] * 3)


# ---------------------------------------------------------------------------- rejections


def _reframe(enc: MavlinkEncoder, msgid: int, payload: bytes, sysid: int = 1) -> bytes:
    """A valid MAVLink 2 frame of any payload (correct CRC for known ids)."""
    from fastcrc.crc16 import mcrf4xx

    d = enc.dialect
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, sysid, 1, msgid & 0xFFFF,
                      msgid >> 16)
    extra = bytes((d.mavlink_map[msgid].crc_extra,)) if msgid in d.mavlink_map else b"\0"
    crc = mcrf4xx(hdr[1:] + payload + extra)
    return hdr + payload + struct.pack("<H", crc)


def test_every_rejection_is_counted_and_the_next_frame_still_decodes() -> None:
    enc = MavlinkEncoder(1)
    d = enc.dialect
    mav = enc.mav
    good = enc.hotspot(1, *geo(0, 0), 1.0, 1.0)
    bad_crc = bytearray(good)
    bad_crc[12] ^= 0x55
    cases = {
        "unknown_msgid": _reframe(enc, 60999, b"\x01\x02\x03"),
        "bad_crc": bytes(bad_crc),
        "truncated": good[:-5],
        "garbage": b"\x00\x01hello world\x02",
        "wrong_sysid": MavlinkEncoder(7).hotspot(1, *geo(0, 0), 1.0, 1.0),
        "nan": enc.pack(d.MAVLink_field_hotspot_message(1, *map(round, (
            geo(0, 0)[0] * 1e7, geo(0, 0)[1] * 1e7)), float("nan"), 1.0)),
        "out_of_range": enc.pack(d.MAVLink_field_terrain_patch_message(
            1, 0, 0, 1.0, 99.0, 0, [0] * 8, [0] * 8)),
        "too_fast": enc.adsb_vehicle(3, *geo(0, 0), 0, 20.0, 0.0),
        "outside_field": enc.adsb_vehicle(3, *geo(500, 0), 0, 1.0, 0.0),
        "not_obstacle": enc.pack(mav.adsb_vehicle_encode(3, 0, 0, 1, 0, 0, 0, 0, b"X", 2, 0,
                                                         0, 0)),
    }
    dec = decoder()
    for reason, frame in cases.items():
        before = dec.counters()
        ev = dec.receive_datagram(frame, 1)
        assert domain(ev) == [], reason
        after = dec.counters()
        assert after[reason] == before[reason] + 1, (reason, after)
        assert after["accepted"] - before["accepted"] == (
            1 if reason in ("nan", "out_of_range", "too_fast", "outside_field",
                            "not_obstacle") else 0), reason
        assert isinstance(one(dec, good), Hotspot), reason     # the next datagram decodes
    assert set(dec.counters()) == {"accepted", *REASONS}


def test_out_of_range_lat_lon_and_nan_severity() -> None:
    enc = MavlinkEncoder(1)
    d = enc.dialect
    dec = decoder()
    dec.receive_datagram(enc.pack(d.MAVLink_field_hotspot_message(1, 950_000_000, 0, 1.0,
                                                                  1.0)), 1)
    dec.receive_datagram(enc.pack(d.MAVLink_field_terrain_patch_message(
        1, 0, 0, 1.0, float("inf"), 0, [0] * 8, [0] * 8)), 1)
    dec.receive_datagram(enc.pack(d.MAVLink_field_row_box_message(1, [0] * 4, [0] * 4,
                                                                  float("nan"))), 1)
    assert dec.rejected["out_of_range"] == 1 and dec.rejected["nan"] == 2


def test_no_field_bounds_accepts_rows_anywhere() -> None:
    enc = MavlinkEncoder(1)
    dec = MavlinkDecoder(FRAME, 1, field_bounds=None)
    ev = one(dec, enc.row_box(1, [geo(900, 900)] * 4))
    assert isinstance(ev, RowBox)


def test_mavlink1_frames_are_understood() -> None:
    enc = MavlinkEncoder(1)
    lat, lon = geo(3, 3)
    msg = enc.mav.global_position_int_encode(0, round(lat * 1e7), round(lon * 1e7), 0, 0, 0, 0,
                                             0, 0)
    frame = bytes(msg.pack(enc.mav, force_mavlink1=True))
    assert frame[0] == 0xFE
    ev = one(decoder(), frame)
    assert isinstance(ev, UavState) and ev.x_m == pytest.approx(3, abs=0.1)


def test_unused_known_messages_pass_crc_only_as_raw_frames() -> None:
    enc = MavlinkEncoder(1)
    f = enc.pack(enc.mav.sys_status_encode(1, 1, 1, 500, 12000, 100, 80, 0, 0, 0, 0, 0, 0))
    dec = decoder()
    ev = dec.receive_datagram(f, 1)
    assert len(ev) == 1 and isinstance(ev[0], RawFrame) and ev[0].msgid == 1
    bad = bytearray(f)
    bad[-1] ^= 1
    assert dec.receive_datagram(bytes(bad), 1) == [] and dec.rejected["bad_crc"] == 1


def test_rate_limited_log(caplog: pytest.LogCaptureFixture) -> None:
    t = [0]
    dec = MavlinkDecoder(FRAME, 1, clock=lambda: t[0])
    with caplog.at_level("WARNING", logger="adapters.mavlink_codec"):
        for _ in range(100):
            dec.receive_datagram(b"garbage!", 0)
        t[0] = 6_000_000_000
        dec.receive_datagram(b"garbage!", 0)
    lines = [r for r in caplog.records if "garbage" in r.getMessage()]
    assert dec.rejected["garbage"] == 101
    assert len(lines) == 2 and "+99 more" in lines[1].getMessage()


def test_stream_mode_splits_frames_anywhere() -> None:
    enc = MavlinkEncoder(1)
    frames = [enc.hotspot(i, *geo(0, 0), 1.0, 1.0) for i in range(1, 30)]
    data = b"".join(frames)
    dec = decoder()
    got = []
    for i in range(0, len(data), 7):
        got += [e.hotspot_id for e in dec.receive_stream(data[i:i + 7], 1)
                if isinstance(e, Hotspot)]
    assert got == list(range(1, 30))


def test_dialect_generation_is_safe_when_processes_race(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}
    code = ("from adapters.mavlink_dialect import load_dialect; "
            "m = load_dialect(); print(m.MAVLINK_MSG_ID_FIELD_HOTSPOT, m.__file__)")
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    files = {o[0].split()[1] for o in outs}
    assert len(files) == 1 and all(o[0].split()[0] == "52502" for o in outs)
    gen = tmp_path / "fieldgw" / "mavgen"
    assert [p.name for p in gen.iterdir() if p.name.startswith(".gen-")] == []
    assert len(list(gen.iterdir())) == 1
