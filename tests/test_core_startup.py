"""The start waits for the fleet (docs/mission-core.md, "The start"), on fake time.

No UGV gets a move before every configured UGV has joined and reported a position, or
``ugv_join_timeout_s`` after the first one joined; until then the joined ones are told to
hold. The first route plan is asked for at the start, so it covers the whole fleet.
"""

from __future__ import annotations

from typing import Any

from core_rig import MS, CoreRig, S

from gateway.core.actions import Log, RequestPlan, RequestRoutes, SendWaypoint
from gateway.core.events import Joined, RoutesDone
from gateway.core.mission import Mission
from gateway.core.state import Settings


def _settings(timeout_s: float = 10.0) -> Settings:
    return Settings(obstacle_ttl_s=0.6, uav_timeout_s=60.0, replan_period_s=0.2,
                    turn_back_s=0.25, ugv_join_timeout_s=timeout_s)


def _moves(acts: list[Any]) -> list[SendWaypoint]:
    return [a for a in acts if isinstance(a, SendWaypoint) and not a.wp.hold]


def _holds(acts: list[Any]) -> list[str]:
    return [a.ugv for a in acts if isinstance(a, SendWaypoint) and a.wp.hold]


def _texts(acts: list[Any]) -> list[str]:
    return [a.text for a in acts if isinstance(a, Log)]


def _routes(acts: list[Any]) -> list[RequestRoutes]:
    return [a for a in acts if isinstance(a, RequestRoutes)]


def test_no_move_before_every_ugv_is_in_then_routes_for_the_fleet() -> None:
    rig = CoreRig(settings=_settings())
    rig.heartbeat()                                 # the UAV is up
    acts = rig.feed(Joined("ugv1")) + rig.feed(rig.state("ugv1", 0))
    assert _holds(acts) == ["ugv1"]                 # told to hold, once
    assert "waiting for UGVs: ugv2, ugv3 (10 s left)" in _texts(acts)
    for _ in range(10):                             # 2 s of ticks and states
        acts += rig.tick(200 * MS) + rig.feed(rig.state("ugv1", 0))
    acts += rig.feed(Joined("ugv2")) + rig.feed(rig.state("ugv2", 24))
    acts += rig.feed(Joined("ugv3"), 500 * MS)      # joined, but no position yet
    acts += rig.tick()
    assert not _moves(acts)
    assert not _routes(acts)
    assert not [a for a in acts if isinstance(a, RequestPlan)]
    assert sum("waiting for UGVs" in t for t in _texts(acts)) == 1   # logged once
    assert sorted(_holds(acts)) == ["ugv1", "ugv2"]

    acts = rig.feed(rig.state("ugv3", 56))           # the last one reports: the start
    assert "all 3 UGVs in: mission starts" in _texts(acts)
    reqs = _routes(acts)
    assert len(reqs) == 1
    assert all(reqs[0].job.inputs.active), "the first route plan covers the whole fleet"
    assert {w.ugv for w in _moves(acts)} == {"ugv1", "ugv2", "ugv3"}


def test_the_start_comes_after_the_timeout_and_a_late_ugv_joins_as_before() -> None:
    rig = CoreRig(settings=_settings(timeout_s=3.0))
    rig.heartbeat()
    acts = rig.feed(Joined("ugv1")) + rig.feed(rig.state("ugv1", 0))
    assert "waiting for UGVs: ugv2, ugv3 (3 s left)" in _texts(acts)
    for _ in range(14):                             # 2.8 s: still waiting
        acts += rig.tick(200 * MS)
    assert not _moves(acts) and not _routes(acts)
    acts = rig.tick(200 * MS)                        # 3.0 s after the first join
    assert any("mission starts with 1 UGVs" in t for t in _texts(acts))
    assert [w.ugv for w in _moves(acts)] == ["ugv1"]
    first = _routes(acts)
    assert len(first) == 1 and list(first[0].job.inputs.active) == [True, False, False]

    # ugv2 joins late: it is planned at once, and the routes are planned again with it
    acts = rig.feed(Joined("ugv2"), 100 * MS) + rig.feed(rig.state("ugv2", 24))
    assert "ugv2" in {w.ugv for w in _moves(acts)}
    assert not any("waiting for UGVs" in t for t in _texts(acts))
    rig.feed(RoutesDone(first[0].job.job, None, "not solved in this test"))  # greedy serves
    later: list[Any] = []
    for _ in range(20):                             # past the re-plan rate limit (3 s)
        later += rig.tick(200 * MS)
    again = _routes(later)
    assert again and list(again[0].job.inputs.active)[:2] == [True, True]


def test_the_start_replays_identically() -> None:
    rig = CoreRig(settings=_settings(timeout_s=2.0))
    rig.feed(Joined("ugv1"))
    rig.feed(rig.state("ugv1", 0))
    for _ in range(12):
        rig.tick(200 * MS)
    rig.feed(Joined("ugv2"), S)
    rig.feed(rig.state("ugv2", 24))
    twin = Mission(rig.f, ("ugv1", "ugv2", "ugv3"), rig.m.p, rig.starts, _settings(2.0))
    again: list[Any] = []
    for _seq, now_ns, ev in rig.recorded:
        again += twin.handle(ev, now_ns)
    assert [repr(a) for a in again] == [repr(a) for a in rig.log]


def test_with_first_routes_wait_the_fleet_holds_for_the_first_route_plan() -> None:
    from gateway.runtime.planner_worker import solve_routes

    st = Settings(obstacle_ttl_s=0.6, uav_timeout_s=60.0, replan_period_s=0.2,
                  turn_back_s=0.25, ugv_join_timeout_s=10.0, first_routes_wait_s=4.0)
    rig = CoreRig(settings=st)
    acts = rig.join_all()
    reqs = _routes(acts)
    assert len(reqs) == 1 and all(reqs[0].job.inputs.active)
    for _ in range(5):                              # 1 s: no plan yet, nobody drives
        acts += rig.tick(200 * MS)
    assert not _moves(acts)
    assert not [a for a in acts if isinstance(a, RequestPlan)]
    routes, err = solve_routes(rig.f, rig.m.p, reqs[0].job)
    assert routes is not None, err
    acts = rig.feed(RoutesDone(reqs[0].job.job, routes, ""), 100 * MS)
    assert {w.ugv for w in _moves(acts)} == {"ugv1", "ugv2", "ugv3"}   # along the routes
    assert rig.m.routes is not None


def test_the_first_routes_wait_ends_after_its_limit() -> None:
    st = Settings(obstacle_ttl_s=0.6, uav_timeout_s=60.0, replan_period_s=0.2,
                  turn_back_s=0.25, first_routes_wait_s=1.0)
    rig = CoreRig(settings=st)
    acts = rig.join_all()
    for _ in range(4):
        acts += rig.tick(200 * MS)                  # 0.8 s
    assert not _moves(acts)
    acts = rig.tick(200 * MS)                        # 1.0 s: the greedy rule drives
    assert _moves(acts)


def test_the_ugvs_hold_until_the_uav_has_reported_or_the_join_timeout() -> None:
    """No word from the UAV yet is no knowledge of machinery, not its absence: with every
    UGV in, they hold until the UAV's first message (measured before on PX4 SITL rovers: the
    demo's UAV came up 23 s after the start, and the tractor, first seen then, was 0.33 m from
    a rover that had driven into its lane meanwhile). Without a UAV the mission starts at
    ``ugv_join_timeout_s`` after the first join, with a warning."""
    rig = CoreRig(settings=_settings(timeout_s=3.0))
    acts = rig.join_all(uav=False)
    assert "all 3 UGVs in: mission starts" in _texts(acts)
    assert any("waiting for the UAV" in t for t in _texts(acts)), _texts(acts)
    for _ in range(5):
        acts += rig.tick(200 * MS)
    assert not _moves(acts)
    assert sum("waiting for the UAV" in t for t in _texts(acts)) == 1
    acts = rig.heartbeat(100 * MS)                   # the UAV: the first moves go out
    acts += rig.tick()
    assert {w.ugv for w in _moves(acts)} == {"ugv1", "ugv2", "ugv3"}

    rig = CoreRig(settings=_settings(timeout_s=3.0))
    acts = rig.join_all(uav=False)
    for _ in range(14):                              # 2.8 s: still no UAV, still holding
        acts += rig.tick(200 * MS)
    assert not _moves(acts)
    acts = rig.tick(200 * MS)
    assert any("no word from the UAV 3 s after the first UGV joined" in t
               for t in _texts(acts)), _texts(acts)
    acts += rig.tick()
    assert _moves(acts)
