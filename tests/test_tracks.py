"""Track table (TTL expiry) and link monitor (lost after the timeout, back on a HEARTBEAT)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from adapters.events import ObstacleTrack
from adapters.tracks import LinkMonitor, TrackTable
from planner.model import Obstacle

S = 1_000_000_000


def track(tid: int, t_ns: int, x: float = 1.0) -> ObstacleTrack:
    return ObstacleTrack(t_ns, tid, "adsb", 38.5, -121.7, x, 2.0, 3.0, -1.0, 18)


def test_tracks_update_and_expire_after_ttl() -> None:
    t = TrackTable(ttl_s=3.0)
    t.update(track(1, 0))
    t.update(track(2, 1 * S))
    t.update(track(1, 2 * S, x=5.0))
    assert t.current() == [Obstacle(1, 5.0, 2.0, 3.0, -1.0), Obstacle(2, 1.0, 2.0, 3.0, -1.0)]
    assert t.expire(4 * S) == []
    lost = t.expire(4 * S + 1)
    assert [e.track_id for e in lost] == [2] and lost[0].t_ns == 4 * S + 1
    assert [o.track_id for o in t.current()] == [1]
    assert [e.track_id for e in t.expire(5 * S + 1)] == [1]
    assert len(t) == 0 and t.expire(10 * S) == []


def test_an_older_report_does_not_replace_a_newer_one() -> None:
    t = TrackTable()
    t.update(track(1, 5 * S, x=9.0))
    t.update(track(1, 4 * S, x=0.0))
    assert t.current()[0].x_m == 9.0


@given(st.lists(st.tuples(st.integers(1, 5), st.integers(0, 20 * S)), max_size=50),
       st.integers(0, 30 * S))
def test_expire_keeps_exactly_the_fresh_tracks(reports: list[tuple[int, int]], now: int) -> None:
    t = TrackTable(ttl_s=3.0)
    newest: dict[int, int] = {}
    for tid, ts in sorted(reports, key=lambda r: r[1]):
        t.update(track(tid, ts))
        newest[tid] = ts
    lost = {e.track_id for e in t.expire(now)}
    assert lost == {k for k, v in newest.items() if now - v > 3 * S}
    assert {o.track_id for o in t.current()} == set(newest) - lost


def test_link_monitor_lost_and_back() -> None:
    m = LinkMonitor(timeout_s=5.0)
    assert m.check(100 * S) is None                 # never up: nothing to lose
    up = m.heartbeat(1 * S)
    assert up is not None and up.up
    assert m.heartbeat(2 * S) is None
    assert m.check(7 * S) is None
    lost = m.check(7 * S + 1)
    assert lost is not None and not lost.up and "5 s" in lost.reason
    assert m.check(8 * S) is None                   # reported once
    back = m.heartbeat(9 * S)
    assert back is not None and back.up


def test_bad_parameters() -> None:
    with pytest.raises(ValueError):
        TrackTable(0)
    with pytest.raises(ValueError):
        LinkMonitor(-1)
