"""Hostile MAVLink at the adapter level (issue #12): each input of the flood that slowed the
planner, and the bound that now holds for it.

The flood (``tests/hostile_mavlink.py``) is decoded here with the gateway's own decoder and
track table, as the gateway does, without processes: the bounds are properties of
:class:`~adapters.mavlink_codec.MavlinkDecoder` and :class:`~adapters.tracks.TrackTable`.
Findings and figures: docs/mavlink.md ("Hostile input").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.events import Hotspot, ObstacleTrack, TerrainPatch
from adapters.mavlink_codec import (
    MAX_HOTSPOT_WEIGHT,
    REASONS,
    MavlinkDecoder,
    MavlinkEncoder,
    field_bounds_of,
    field_extent_m,
)
from adapters.tracks import DEFAULT_MAX_TRACKS, TrackTable
from planner.field import DEFAULT_ORIGIN, grid_field
from planner.model import Interest, Params
from planner.weights import edge_weights
from tests.hostile_mavlink import BAD_RADII, adsb_frames, bad_frames, far_frames

FIELD = grid_field(4, 4, 10, 2, 1, DEFAULT_ORIGIN)
BOUNDS = field_bounds_of(FIELD.xy_m)
MARGIN_M = 50.0
S = 1_000_000_000


def decoder(**kw: Any) -> MavlinkDecoder:
    return MavlinkDecoder(FIELD.frame, 1, field_bounds=BOUNDS, field_margin_m=MARGIN_M,
                          emit_raw=False, **kw)


def decode_all(dec: MavlinkDecoder, frames: list[bytes], t0_ns: int = 0,
               dt_ns: int = 100_000) -> list[Any]:
    out: list[Any] = []
    for i, fr in enumerate(frames):
        out += dec.receive_datagram(fr, t0_ns + i * dt_ns)
    return out


def geo(x: float, y: float) -> tuple[float, float]:
    lat, lon = FIELD.frame.to_geodetic(x, y)
    return float(lat), float(lon)


# -- 1. 10,000 distinct ICAO addresses: the planner's obstacles ------------------------------

def test_adsb_flood_holds_at_most_max_tracks_and_keeps_the_tracked_machine() -> None:
    """10,000 ICAO addresses on the field, with a real machine tracked before and refreshed
    during the flood: the table holds 64, the machine among them, the rest counted."""
    dec = decoder()
    table = TrackTable(ttl_s=3.0, field_bounds=BOUNDS)
    enc = MavlinkEncoder(1)
    machine = lambda t: enc.adsb_vehicle(101, *geo(10, 5), 0.0, 1.0, 0.0)  # noqa: E731
    for ev in dec.receive_datagram(machine(0), 0):
        assert table.update(ev)
    flood = adsb_frames(FIELD, n_icao=10_000)
    held = 0
    t = 0
    for i, fr in enumerate(flood):
        t = (i + 1) * 100_000                 # 10,000 frames/s
        for ev in dec.receive_datagram(fr, t):
            held += table.update(ev)
        if i % 1000 == 999:                    # the machine reported at 10 Hz
            for ev in dec.receive_datagram(machine(t), t):
                assert table.update(ev)
    assert dec.counters()["accepted"] == 10_000 + 1 + 10
    assert len(table) == DEFAULT_MAX_TRACKS
    assert 101 in {tr.track_id for tr in table.tracks()}
    assert table.dropped_by_cap == 10_000 - (DEFAULT_MAX_TRACKS - 1)
    assert held == DEFAULT_MAX_TRACKS - 1
    assert len(table.current()) <= DEFAULT_MAX_TRACKS
    # what the planner gets is what 64 obstacles cost
    w = edge_weights(FIELD, table.current(), np.zeros(FIELD.n_edges), Params())
    assert np.isfinite(w.c).all()


def _track(tid: int, t_ns: int, x: float, y: float = 5.0) -> ObstacleTrack:
    return ObstacleTrack(t_ns, tid, "adsb", 0.0, 0.0, x, y, 0.0, 0.0, 18)


def test_a_full_table_keeps_the_nearest_to_the_field() -> None:
    """Full: a newcomer nearer the field replaces the farthest held track (``evicted``); one
    at the same distance or farther is dropped (``dropped_by_cap``); stale tracks go first."""
    xmax = BOUNDS[2]
    t = TrackTable(ttl_s=3.0, max_tracks=3, field_bounds=BOUNDS)
    assert t.update(_track(1, 0, 5.0))              # on the field
    assert t.update(_track(2, 0, xmax + 40.0))      # 40 m off
    assert t.update(_track(3, 0, xmax + 10.0))      # 10 m off
    assert not t.update(_track(4, 1, xmax + 45.0))  # farther than all: dropped
    assert t.dropped_by_cap == 1
    assert t.update(_track(5, 2, 6.0))              # on the field: replaces 2 (the farthest)
    assert {o.track_id for o in t.current()} == {1, 3, 5}
    assert t.evicted_by_cap == 1 and [e.track_id for e in t.take_lost()] == [2]
    assert t.update(_track(6, 3, 7.0))              # on the field: replaces 3 (10 m off)
    assert [e.track_id for e in t.take_lost()] == [3]
    assert not t.update(_track(8, 4, 8.0))          # on the field, all held on it: dropped
    assert t.dropped_by_cap == 2 and t.evicted_by_cap == 2
    # 1 and 6 go stale (not refreshed for 3 s); 5 refreshed
    assert t.update(_track(5, 2 * S, 6.0))
    assert t.update(_track(7, 3 * S + 10, 30.0))    # room made by dropping the stale ones
    assert {o.track_id for o in t.current()} == {5, 7}
    assert t.dropped_stale == 2 and {e.track_id for e in t.take_lost()} == {1, 6}
    assert t.counters() == {"tracks": 2, "dropped_by_cap": 2, "evicted_by_cap": 2,
                            "dropped_stale": 2, "readmitted": 0}


def test_a_tracked_machine_is_kept_through_a_flood_and_comes_back_at_its_next_report() -> None:
    """The defect of issue #17: under the flood the machine's reports queue behind thousands
    of frames or are lost; once it went a TTL without one it expired, and its next report,
    a newcomer to a table full of the flood's tracks on the field, was dropped for as long as
    the flood lasted. Now, while the flood goes on, it is kept up to ``flood_hold_s`` without
    a report; and should it be lost even so, it keeps its seniority: its next report takes
    the junior track's place."""
    t = TrackTable(ttl_s=3.0, max_tracks=4, field_bounds=BOUNDS, flood_hold_s=6.0)
    assert t.update(_track(101, 0, 5.0))                         # the machine, first
    for k in range(3):                                           # the flood fills the table
        assert t.update(_track(1000 + k, 10 + k, 6.0 + k))
    for lap in (1, 2, 3, 4, 5):                                  # flood refreshed, machine late
        for k in range(3):
            t.update(_track(1000 + k, lap * S, 6.0 + k))
        assert not t.update(_track(2000 + lap, lap * S, 9.0))   # a new flood id: dropped
        assert t.congested(lap * S) and t.expire(lap * S) == []
    assert 101 in {o.track_id for o in t.current()}              # 5 s without a report: kept
    now = 7 * S                                                  # past flood_hold_s:
    for k in range(3):
        t.update(_track(1000 + k, now, 6.0 + k))
    assert t.update(_track(2007, now, 9.0))                      # stale, it makes room
    assert t.dropped_stale == 1 and [e.track_id for e in t.take_lost()] == [101]
    assert t.update(_track(101, now + 1, 5.5))                   # seen again: back at once
    assert 101 in {o.track_id for o in t.current()} and len(t) == 4
    assert t.readmitted == 1 and [e.track_id for e in t.take_lost()] == [2007]   # the junior
    # a flood id that never held a place cannot do the same, nor one that came after it
    assert not t.update(_track(3000, now + 2, 7.0))
    assert not t.update(_track(2007, now + 3, 7.0))
    assert {o.track_id for o in t.current()} == {101, 1000, 1001, 1002}


def test_without_a_flood_a_track_expires_after_its_ttl() -> None:
    t = TrackTable(ttl_s=3.0, max_tracks=4, field_bounds=BOUNDS, flood_hold_s=6.0)
    assert t.update(_track(1, 0, 5.0))
    assert not t.congested(S) and t.expire(3 * S) == []
    assert [e.track_id for e in t.expire(3 * S + 1)] == [1]
    t.update(_track(2, 4 * S, 5.0))
    t.note_congestion(5 * S)                                     # the caller saw a flood
    assert t.expire(7 * S + 1) == [] and t.congested(7 * S + 1)
    assert not t.congested(8 * S + 1)
    assert [e.track_id for e in t.expire(8 * S + 1)] == [2]


def test_a_flood_churning_through_the_table_does_not_wash_out_the_machines_seniority() -> None:
    """Under the flood thousands of tracks go stale and are dropped (and remembered); the
    memory keeps the senior ones, so the machine still comes back after all of them."""
    t = TrackTable(ttl_s=1.0, max_tracks=4, field_bounds=BOUNDS, memory_s=1e6)
    assert t.update(_track(101, 0, 5.0))
    now = 0
    for k in range(2000):                    # each flood id held once, then stale
        now = (k + 2) * 2 * S
        t.update(_track(5000 + k, now, 6.0))
    assert len(t._recent) <= 16
    assert 101 not in {o.track_id for o in t.current()}
    for k in range(3):                       # the table full of fresh flood tracks
        t.update(_track(9000 + k, now + 1, 6.0))
    assert len(t) == 4
    assert t.update(_track(101, now + 2, 5.0)) and t.readmitted >= 1


def test_seniority_is_forgotten_after_memory_s() -> None:
    t = TrackTable(ttl_s=1.0, max_tracks=2, field_bounds=BOUNDS, memory_s=10.0)
    assert t.update(_track(1, 0, 5.0))
    assert t.update(_track(2, 1, 6.0))
    t.update(_track(2, 2 * S, 6.0))
    assert [e.track_id for e in t.expire(2 * S)] == [1]
    assert t.update(_track(3, 2 * S + 1, 7.0))                  # room: 3 takes 1's place
    t.update(_track(2, 13 * S, 6.0))
    t.update(_track(3, 13 * S, 7.0))
    assert not t.update(_track(1, 13 * S + 1, 5.0))             # lost 11 s ago: a newcomer


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 400), st.floats(-200, 200), st.integers(0, 10 * S)),
                max_size=300), st.integers(1, 20))
def test_the_table_never_holds_more_than_max_tracks(reports: list[tuple[int, float, int]],
                                                    cap: int) -> None:
    t = TrackTable(ttl_s=3.0, max_tracks=cap, field_bounds=BOUNDS)
    for tid, x, ts in sorted(reports, key=lambda r: r[2]):
        t.update(_track(tid, ts, x))
        assert len(t) <= cap
        assert len(t.current()) == len(t)


def test_bad_max_tracks_is_refused() -> None:
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError):
            TrackTable(3.0, max_tracks=bad)  # type: ignore[arg-type]


def test_cap_drops_are_logged_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    t = TrackTable(ttl_s=3.0, max_tracks=2)
    with caplog.at_level("WARNING", logger="adapters.tracks"):
        for k in range(1000):
            t.update(_track(k, k * 10_000_000, 1.0))      # 10 s of reports, 100 per second
    lines = [r.getMessage() for r in caplog.records if "track table full" in r.getMessage()]
    assert 1 <= len(lines) <= 3, lines
    assert "max_tracks = 2" in lines[0]


# -- 2. positions far off the field ---------------------------------------------------------

def test_positions_far_off_the_field_never_reach_the_tracks() -> None:
    dec = decoder()
    evs = decode_all(dec, far_frames(FIELD, n_icao=3000))
    assert not [e for e in evs if isinstance(e, ObstacleTrack)]
    c = dec.counters()
    assert c["outside_field"] == 3000 + 300 + 300      # ADSB, camera, the UAV 100 km away
    assert c["accepted"] == c["outside_field"]


@settings(max_examples=300, deadline=None)
@given(st.floats(-500, 500), st.floats(-500, 500))
def test_the_field_margin_decides_exactly(x: float, y: float) -> None:
    """An ADSB track is kept if and only if it lies within the margin of the field's extent
    (to the centimetre the degE7 wire format carries)."""
    dec = decoder()
    enc = MavlinkEncoder(1)
    evs = [e for e in dec.receive_datagram(enc.adsb_vehicle(9, *geo(x, y), 0, 0, 0), 0)
           if isinstance(e, ObstacleTrack)]
    dx = max(BOUNDS[0] - x, 0.0, x - BOUNDS[2])
    dy = max(BOUNDS[1] - y, 0.0, y - BOUNDS[3])
    if max(dx, dy) > MARGIN_M + 0.05:
        assert not evs and dec.rejected["outside_field"] == 1
    elif max(dx, dy) < MARGIN_M - 0.05:
        assert len(evs) == 1


# -- 3. terrain patches and hotspots of absurd radii ----------------------------------------

@pytest.mark.parametrize(("radius", "reason"), [
    (0.0, "bad_radius"), (-5.0, "bad_radius"), (math.nan, "nan"), (math.inf, "nan"),
    (-math.inf, "nan"), (1e9, "too_large"), (9000.0, "too_large")])
@pytest.mark.parametrize("kind", ["patch", "hotspot"])
def test_absurd_radius_rejected_with_its_reason(radius: float, reason: str, kind: str) -> None:
    dec = decoder()
    enc = MavlinkEncoder(1)
    d = enc.dialect
    la, lo = (round(v * 1e7) for v in geo(10, 5))
    msg = (d.MAVLink_field_terrain_patch_message(1, la, lo, radius, 3.0, 0, [0] * 8, [0] * 8)
           if kind == "patch" else d.MAVLink_field_hotspot_message(1, la, lo, radius, 5.0))
    evs = dec.receive_datagram(enc.pack(msg), 0)
    assert not [e for e in evs if isinstance(e, TerrainPatch | Hotspot)]
    assert dec.rejected[reason] == 1, dec.counters()
    assert sum(dec.rejected.values()) == 1


def test_radius_up_to_the_field_extent_is_accepted() -> None:
    dec = decoder()
    enc = MavlinkEncoder(1)
    ext = field_extent_m(BOUNDS, MARGIN_M)
    assert dec.max_radius_m == ext and 100 < ext < 200          # a 4x4-box field
    evs = dec.receive_datagram(enc.hotspot(1, *geo(10, 5), ext, 2.0), 0)
    evs += dec.receive_datagram(enc.terrain_patch(2, *geo(10, 5), ext, 3.0), 0)
    assert [type(e).__name__ for e in evs] == ["Hotspot", "TerrainPatch"]
    assert not dec.receive_datagram(enc.hotspot(3, *geo(10, 5), ext * 1.01, 2.0), 0)
    assert dec.rejected["too_large"] == 1


def test_a_polygon_patch_needs_no_radius_but_its_vertices_must_be_near() -> None:
    dec = decoder()
    enc = MavlinkEncoder(1)
    square = [geo(0, 0), geo(5, 0), geo(5, 5), geo(0, 5)]
    evs = dec.receive_datagram(enc.terrain_patch(1, *geo(2, 2), 0.0, 3.0, square), 0)
    assert isinstance(evs[0], TerrainPatch) and len(evs[0].vertices_m) == 4
    far = [geo(0, 0), geo(5000, 0), geo(5000, 5000), geo(0, 5000)]
    assert not dec.receive_datagram(enc.terrain_patch(2, *geo(2, 2), 0.0, 3.0, far), 0)
    assert dec.rejected["outside_field"] == 1


def test_the_bad_phase_of_the_flood_delivers_nothing() -> None:
    """Every terrain patch and hotspot of the flood's ``bad`` phase is rejected, each counted
    under its reason: nothing of it reaches the mud penalty or phi."""
    dec = decoder()
    n = 20
    evs = decode_all(dec, bad_frames(FIELD, n_bad_ids=n))
    assert not [e for e in evs if isinstance(e, TerrainPatch | Hotspot)]
    c = dec.counters()
    nonfinite = sum(1 for r in BAD_RADII if not math.isfinite(r))
    assert c["bad_radius"] == 2 * 2 * n                  # 0 and -5, patch and hotspot
    assert c["too_large"] == 2 * 2 * n                   # 1e9 and 9000
    assert c["nan"] == 2 * nonfinite * n + 2 * n         # NaN/Inf radii; NaN/Inf weights
    assert c["bad_weight"] == 3 * n                      # 1e30, 0, -1
    assert c["accepted"] == len(bad_frames(FIELD, n_bad_ids=n))


# -- 4. hotspot weight 1e30 -----------------------------------------------------------------

def test_hotspot_weight_1e30_rejected_and_the_largest_accepted_keeps_phi_meaningful() -> None:
    dec = decoder()
    enc = MavlinkEncoder(1)
    assert not dec.receive_datagram(enc.hotspot(1, *geo(10, 5), 3.0, 1e30), 0)
    assert dec.rejected["bad_weight"] == 1
    ok = [e for e in dec.receive_datagram(enc.hotspot(2, *geo(10, 5), 3.0,
                                                      MAX_HOTSPOT_WEIGHT), 0)]
    assert isinstance(ok[0], Hotspot)
    # phi with the heaviest accepted hotspot: finite, and a weight-1 node still counts in
    # sum(phi * J) (with 1e30 it vanishes in rounding: 1e30 + 1e2 == 1e30)
    h = ok[0]
    f = FIELD.with_interests((Interest(((h.x_m, h.y_m),), h.weight, h.radius_m),
                              Interest(((0.0, 0.0),), 1.0, 0.5)))
    phi = f.phi()
    assert np.isfinite(phi).all() and phi.max() == MAX_HOTSPOT_WEIGHT
    J = np.full(FIELD.n_nodes, 100.0)
    total = float(np.sum(phi * J))
    assert total + 100.0 != total
    assert 1e30 * 100 + 100.0 == 1e30 * 100          # why 1e30 is refused


def test_every_new_reason_is_counted() -> None:
    assert {"bad_radius", "too_large", "bad_weight"} <= set(REASONS)
    assert set(decoder().counters()) == {"accepted", *REASONS}


# -- 5. the UAV's HEARTBEATs lost among the flood --------------------------------------------

def test_the_uav_link_stays_up_while_its_other_frames_come() -> None:
    """Under the flood the kernel drops datagrams; the UAV's few HEARTBEATs may be among
    them. Its other authentic frames keep the link up (no ghosts of every track); only a
    silence of every frame loses it, and only a HEARTBEAT brings it back."""
    dec = decoder(uav_timeout_s=5.0)
    enc = MavlinkEncoder(1)
    assert any(getattr(e, "up", False) for e in dec.receive_datagram(enc.heartbeat(), 0))
    for k in range(1, 20):                        # 19 s of positions, no HEARTBEAT
        dec.receive_datagram(enc.global_position_int(*geo(5, 5), 30.0, 30.0), k * S)
        assert dec.tick(k * S + S // 2) == []
    lost = dec.tick(19 * S + 5 * S + 1)
    assert len(lost) == 1 and not lost[0].up
    dec.receive_datagram(enc.global_position_int(*geo(5, 5), 30.0, 30.0), 25 * S)
    assert not dec.link.up                        # a position does not bring it back
    back = [e for e in dec.receive_datagram(enc.heartbeat(), 26 * S) if hasattr(e, "up")]
    assert back and back[0].up


# -- 6. valid patches and hotspots of 10,000 distinct ids -----------------------------------

def test_distinct_patch_and_hotspot_ids_are_capped() -> None:
    """Not in the issue's flood but the same attack on the id tables: phi is recomputed for
    every new hotspot id (134 ms with 10,000 of them, on the event loop) and the mud penalty
    for every new set of patches (1.5 s with 10,000). The decoder holds 64 ids of each; a
    held id still updates, a new one beyond is ``too_many_ids``."""
    from tests.hostile_mavlink import many_frames

    dec = decoder()
    evs = decode_all(dec, many_frames(FIELD, n_ids=1000))
    patches = {e.patch_id for e in evs if isinstance(e, TerrainPatch)}
    hotspots = {e.hotspot_id for e in evs if isinstance(e, Hotspot)}
    assert len(patches) == len(hotspots) == 64
    assert dec.counters()["too_many_ids"] == 2 * (1000 - 64)
    enc = MavlinkEncoder(1)
    again = dec.receive_datagram(enc.hotspot(min(hotspots), *geo(3, 3), 2.0, 1.0), 1)
    assert isinstance(again[0], Hotspot)          # a held id is updated
    small = decoder(max_patches=2, max_hotspots=1)
    decode_all(small, many_frames(FIELD, n_ids=5))
    assert small.counters()["too_many_ids"] == 3 + 4
