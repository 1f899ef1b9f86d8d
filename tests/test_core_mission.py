"""The mission core on fake time: events in, actions out, no sockets (see tests/core_rig.py)."""

from __future__ import annotations

import math
from typing import Any

import pytest
from core_rig import MS, CoreRig, S

from adapters.events import LinkHealth, ObstacleTrack
from adapters.topics import TOPIC_OBSTACLES, TOPIC_PLANNER_STEP, TOPIC_UAV_STATE
from adapters.zenoh_payloads import UgvState
from gateway.core.actions import Finish, RequestPlan, SendWaypoint
from gateway.core.events import (
    Joined,
    PlanDone,
    RecordingFailed,
    StateIn,
    Stop,
    Tick,
    decode_record,
    encode_record,
)
from gateway.core.mission import FINISHED, SURVEYING
from gateway.core.planning import PlanOutcome
from gateway.core.state import DecisionTimes, Settings

LANE_Y = 2.5


def _standing(rig: CoreRig) -> None:
    """Every UGV stands on the node it was driving to (white-box set-up)."""
    for s in rig.m.slots:
        if s.target is not None:
            s.node, s.target = s.target, None


def _ready_rig(**kw: object) -> CoreRig:
    rig = CoreRig(**kw)  # type: ignore[arg-type]
    rig.join_all()
    rig.heartbeat()
    return rig


# -- a detection, from datagram to waypoint -------------------------------------------------


def test_a_new_track_is_recorded_logged_and_planned_for_at_once() -> None:
    rig = CoreRig(auto_plan=False)
    rig.join_all()
    while rig.jobs:
        rig.answer()
    _standing(rig)
    acts = rig.feed(rig.adsb(104, -16.0, LANE_Y, 8.0, 0.0), 10 * MS)
    (tr,) = rig.records(acts, TOPIC_OBSTACLES)
    assert isinstance(tr, ObstacleTrack) and tr.track_id == 104
    assert any("machinery 104 seen" in t for t in rig.logs(acts))
    (req,) = [a for a in acts if isinstance(a, RequestPlan)]
    assert [o.track_id for o in req.job.inputs.obstacles] == [104]
    # the planner's answer is applied: a step record and the waypoints, in that order
    acts = rig.answer(5 * MS)
    (step,) = rig.records(acts, TOPIC_PLANNER_STEP)
    assert step["inputs"]["obstacles"][0][0] == 104 and step["weights_changed"]
    kinds = [type(a).__name__ for a in acts]
    assert kinds.index("Record") < kinds.index("Log") < kinds.index("SendWaypoint")
    assert {u for u, _wp in rig.waypoints(acts)} == {"ugv1", "ugv2", "ugv3"}


def test_a_refresh_on_the_same_edge_waits_for_the_period_another_edge_does_not() -> None:
    rig = CoreRig(auto_plan=False)
    rig.join_all()
    while rig.jobs:
        rig.answer()
    rig.feed(rig.adsb(104, -16.0, LANE_Y, 8.0, 0.0), 10 * MS)
    rig.answer()
    same = rig.feed(rig.adsb(104, -15.9, LANE_Y, 8.0, 0.0), 10 * MS)
    assert not [a for a in same if isinstance(a, RequestPlan)]
    moved = rig.feed(rig.adsb(104, -4.0, LANE_Y, 8.0, 0.0), 10 * MS)
    assert [a for a in moved if isinstance(a, RequestPlan)]


def test_one_plan_in_flight_changes_meanwhile_are_planned_next() -> None:
    rig = CoreRig(auto_plan=False)
    rig.join_all()                                  # the first job once all are in
    rig.tick(300 * MS)                              # a re-plan period during it
    rig.feed(rig.state("ugv1", 0))
    assert len(rig.jobs) == 1                       # ticks and states during it: no new job
    acts = rig.answer()
    assert [a for a in acts if isinstance(a, RequestPlan)]   # what came meanwhile
    rig.jobs.clear()


def test_a_stale_answer_is_ignored() -> None:
    rig = CoreRig(auto_plan=False)
    rig.join_all()
    job = rig.jobs[0]
    out = rig.solver.solve(job)
    wrong = PlanOutcome(job.job + 7, out.plan, out.stepped, out.moves, out.decisions,
                        out.goals, out.H, out.H_after, out.cells, out.weights_key, out.send_back)
    assert rig.m.handle(PlanDone(job.job + 7, 0.0, wrong), rig.now) == []
    assert rig.m.pending is not None


# -- UGVs -------------------------------------------------------------------------------------


def test_first_states_snap_to_nodes_and_waypoints_follow() -> None:
    rig = CoreRig()
    acts = rig.join_all()
    assert [s.node for s in rig.m.slots] == [0, 24, 56]
    assert {u for u, wp in rig.waypoints(acts) if not wp.hold} == {"ugv1", "ugv2", "ugv3"}
    seqs = [wp.seq for u, wp in rig.waypoints(rig.log) if u == "ugv1"]
    assert seqs == sorted(seqs) and seqs[0] == 1


def test_a_ugv_back_after_leaving_is_told_to_hold_first() -> None:
    rig = _ready_rig()
    rig.feed(rig.state("ugv2", None, xy=(3.0, 0.4), status="driving"), 50 * MS)
    rig.leave("ugv2")
    s = rig.m.by_name["ugv2"]
    assert not s.present and s.node is None and s.target is None
    acts = rig.feed(Joined("ugv2"), 1 * S)
    (wp,) = [wp for u, wp in rig.waypoints(acts) if u == "ugv2"]
    assert wp.hold and wp.node == rig.f.nearest_node(3.0, 0.4)


def test_a_ugv_back_between_nodes_is_sent_to_the_nearest_node_first() -> None:
    rig = _ready_rig()
    rig.leave("ugv2")
    rig.feed(Joined("ugv2"), 1 * S)
    acts = rig.feed(rig.state("ugv2", None, xy=(3.0, 0.4), status="idle"), 10 * MS)
    near = rig.f.nearest_node(3.0, 0.4)
    assert ("ugv2", near) in [(u, wp.node) for u, wp in rig.waypoints(acts) if not wp.hold]
    s = rig.m.by_name["ugv2"]
    assert s.node == near and s.target == near
    assert any("between nodes" in t for t in rig.logs(acts))


def test_a_ugv_that_left_owns_nothing_and_the_others_go_on() -> None:
    rig = _ready_rig()
    rig.leave("ugv3")
    _standing(rig)
    acts = rig.tick()
    (step,) = rig.records(acts, TOPIC_PLANNER_STEP)[-1:]
    assert step["inputs"]["active"] == [True, True, False]
    assert rig.m.cells.get("ugv3", 0) == 0
    fin = rig.run_to_end()
    assert fin.reason == "covered" and fin.exit_code == 0


# -- the UAV link -----------------------------------------------------------------------------


def test_uav_link_loss_makes_ghosts_and_holds_ugvs_near_them() -> None:
    rig = _ready_rig(settings=Settings(obstacle_ttl_s=0.6, uav_timeout_s=2.0,
                                       replan_period_s=0.2, hold_radius_m=100.0))
    _standing(rig)
    rig.m.pending = None
    rig.feed(rig.adsb(104, -16.0, LANE_Y, 8.0, 0.0), 10 * MS)
    _standing(rig)
    acts = rig.tick(2_500 * MS)                        # no heartbeat for 2.5 s: lost
    links = [r for r in rig.records(acts, TOPIC_UAV_STATE) if isinstance(r, LinkHealth)]
    assert links and not links[0].up
    assert 104 in rig.m.ghosts and not rig.m.link_up
    assert any("UAV link lost" in t for t in rig.logs(acts))
    free, held = rig.m.ready()
    assert held and not free
    acts = rig.heartbeat(100 * MS)                     # back: ghosts gone
    assert rig.m.link_up and not rig.m.ghosts
    assert any("UAV link up" in t for t in rig.logs(acts))


def test_tracks_expire_only_while_the_uav_is_heard() -> None:
    rig = _ready_rig()
    rig.feed(rig.adsb(104, -16.0, LANE_Y, 0.0, 0.0), 10 * MS)
    rig.tick(1_000 * MS)                               # silent UAV: the track is kept
    assert len(rig.m.tracks) == 1
    rig.heartbeat(100 * MS)
    acts = rig.tick(100 * MS)
    assert len(rig.m.tracks) == 0
    assert any("not seen" in t for t in rig.logs(acts))


def test_last_seen_reports_do_not_grow_with_every_track_ever_heard() -> None:
    rig = _ready_rig()
    for i in range(200):
        rig.feed(rig.adsb(1000 + i, -16.0 + (i % 30), LANE_Y, 0.0, 0.0), 1 * MS)
        if i % 10 == 0:
            rig.heartbeat()
    for _ in range(30):
        rig.heartbeat(200 * MS)
        rig.tick(0)
    assert len(rig.m.tracks) == 0 and len(rig.m.last_seen) == 0


# -- in transit: driving on or turning back ---------------------------------------------------


def _heading_into_the_machine() -> tuple[CoreRig, Any, list[Any]]:
    """ugv1 1 m out of 18 on its way east to 19; the machine comes west down the lane.
    Returns the rig, ugv1's slot and what the core did when the machine was seen."""
    rig = CoreRig(starts=(18, 40, 56))
    rig.join_all()
    s = rig.m.by_name["ugv1"]
    s.node, s.target = 18, 19
    rig.feed(rig.state("ugv1", None, xy=(-9.5, LANE_Y), status="driving"), 10 * MS)
    return rig, s, rig.feed(rig.adsb(104, 16.4, LANE_Y, -14.0, 0.0), 10 * MS)


def test_a_ugv_heading_into_the_machine_is_sent_back() -> None:
    rig, s, acts = _heading_into_the_machine()
    back = [wp for u, wp in rig.waypoints(acts) if u == "ugv1"]
    assert back and back[-1].node == 18 and not back[-1].hold
    assert s.target == 18
    assert any("ugv1 sent back to node 18" in t for t in rig.logs(acts))


def test_a_ugv_that_cannot_turn_back_drives_on_and_is_not_sent_back_again() -> None:
    """The same UGV refuses the U-turn (a car-like rover behind ``fieldgw ugv-bridge
    --turn-radius-m``, idle mid-edge with ``refused_node`` 18): the core sends it on to 19,
    the only way off the edge it has, and never sends it back again (until it rejoins).
    Left standing on the machine's way it waited for it (a PX4 SIH rover: 0.09 m)."""
    rig, s, acts = _heading_into_the_machine()
    assert [wp.node for u, wp in rig.waypoints(acts) if u == "ugv1"][-1] == 18
    lat, lon = rig.f.frame.to_geodetic(-9.5, LANE_Y)
    refusal = StateIn(UgvState(rig.now, float(lat), float(lon), 90.0, 0.0, 18, "idle", -9.5,
                               LANE_Y, "ugv1", "waypoint to node 18 refused: a 180° turn needs "
                               "3.00 m beside the lattice line (minimum turning radius 1.50 "
                               "m), the lane leaves 0.50 m", 18))
    acts = rig.feed(refusal, 100 * MS)
    on = [wp for u, wp in rig.waypoints(acts) if u == "ugv1"]
    assert on and on[0].node == 19 and not on[0].hold, on
    assert s.target == 19 and s.no_turn_back and 18 not in s.refused
    assert any("ugv1 cannot turn back to node 18" in t and "drives on to node 19" in t
               for t in rig.logs(acts))
    # still driving the edge with the machine coming: not sent back again
    acts = rig.feed(rig.state("ugv1", None, xy=(-9.2, LANE_Y), status="driving"), 10 * MS)
    acts += rig.feed(rig.adsb(104, 12.0, LANE_Y, -14.0, 0.0), 100 * MS)
    assert not any(wp.node == 18 and not wp.hold
                   for u, wp in rig.waypoints(acts) if u == "ugv1")
    assert not any("ugv1 sent back" in t for t in rig.logs(acts))


# -- ending -------------------------------------------------------------------------------------


def test_the_mission_ends_covered_with_every_ugv_told_to_hold() -> None:
    rig = _ready_rig()
    fin = rig.run_to_end()
    assert fin.reason == "covered" and fin.exit_code == 0
    assert fin.result["covered_fraction"] == 1.0 and fin.result["blocked_nodes"] == {}
    holds = {u for u, wp in rig.waypoints(rig.log[-10:]) if wp.hold}
    assert holds == {"ugv1", "ugv2", "ugv3"}
    assert rig.m.phase == FINISHED and rig.tick() == []


def test_resume_counts_restored_nodes_as_visited() -> None:
    rig = CoreRig()
    rig.m.restore(list(range(40)), {"ugv1": 3})
    assert rig.m.by_name["ugv1"].node == 3
    assert math.isclose(rig.m.covered_fraction(), 40 / 64)


# a dead planner worker is restarted; its third death within a minute stops the mission like
# these: tests/test_core_workers.py
@pytest.mark.parametrize("ev, code, reason", [
    (Stop(), 0, "stopped by operator"),
    (RecordingFailed("disk full"), 1, "recording failed"),
])
def test_stop_and_faults_hold_every_ugv_and_set_the_exit_code(ev: object, code: int,
                                                              reason: str) -> None:
    rig = _ready_rig()
    acts = rig.feed(ev, 10 * MS)
    fin = rig.finish(acts)
    assert fin is not None and fin.exit_code == code and fin.reason == reason
    assert {u for u, wp in rig.waypoints(acts) if wp.hold} == {"ugv1", "ugv2", "ugv3"}


def test_recording_failure_with_continue_goes_on_and_exits_1() -> None:
    rig = _ready_rig(settings=Settings(record_on_error="continue", obstacle_ttl_s=0.6))
    acts = rig.feed(RecordingFailed("No space left on device"), 10 * MS)
    assert rig.finish(acts) is None and rig.m.status()["recording_error"]
    fin = rig.run_to_end()
    assert fin.reason == "covered" and fin.exit_code == 1


def test_max_duration_gives_up_with_exit_1() -> None:
    rig = _ready_rig(settings=Settings(max_duration_s=1.0, obstacle_ttl_s=0.6))
    acts = rig.tick(1_500 * MS)
    fin = rig.finish(acts)
    assert fin is not None and fin.reason == "timeout" and fin.exit_code == 1


def test_nodes_blocked_past_the_timeout_are_given_up_and_named() -> None:
    rig = _ready_rig(settings=Settings(blocked_timeout_s=5.0, obstacle_ttl_s=0.6))
    m = rig.m
    left = [v for v in range(rig.f.n_nodes) if v not in (0, 24, 56)]
    m.visited[left[:-1]] = True
    last = left[-1]
    m._note_blocked({last: "machinery"}, rig.now)
    assert m.status()["blocked"] == {str(last): "machinery"}
    rig.tick(1 * S)
    assert m.phase != FINISHED
    acts = rig.tick(5 * S)
    fin = rig.finish(rig.log)
    assert fin is not None and fin.exit_code == 1
    assert fin.result["blocked_nodes"] == {str(last): "machinery"}
    assert any(f"node {last} given up" in t for t in rig.logs(rig.log))
    del acts


def test_a_surveying_core_does_not_plan_until_it_runs() -> None:
    rig = CoreRig(phase=SURVEYING)
    acts = rig.join_all() + rig.tick()
    assert not [a for a in acts if isinstance(a, RequestPlan | SendWaypoint)]
    rig.m.start_running(rig.now)
    assert [a for a in rig.tick() if isinstance(a, SendWaypoint)]


# -- bookkeeping --------------------------------------------------------------------------------


def test_decision_times_are_bounded() -> None:
    d = DecisionTimes(window=100)
    for i in range(10_000):
        d.add(i * 1e-6)
    assert len(d.recent) == 100 and d.count == 10_000 and d.max_s == 9_999e-6
    assert d.p99_s() >= 9_900e-6


def test_event_records_round_trip() -> None:
    rig = CoreRig()
    st = rig.state("ugv1", 3)
    for ev in (st, Joined("ugv1"), Tick(), Stop("x"), PlanDone(4, 0.0123, object())):
        rec = decode_record(encode_record(7, 123, ev))
        assert rec.seq == 7 and rec.now_ns == 123
        if isinstance(ev, PlanDone):
            assert rec.event == PlanDone(4, 0.0123)
        else:
            assert rec.event == ev


def test_an_unknown_event_is_a_type_error() -> None:
    rig = CoreRig()
    with pytest.raises(TypeError, match="cannot handle"):
        rig.m.handle(object(), rig.now)


def test_finish_result_carries_clearance_and_distance() -> None:
    rig = _ready_rig()
    fin = rig.run_to_end()
    assert isinstance(fin, Finish) and fin.result["distance_m"] > 0
    assert fin.result["steps"] == rig.m.step_no > 0


def test_a_parked_machine_gives_blocked_nodes_the_mission_ends_naming_them() -> None:
    """Issue #9: a machine parked on a node. No UGV waits for ever on it: the nodes no safe
    path reaches are reported with their cause (log, status, step record) and, blocked for
    blocked_timeout_s, given up; the mission ends with exit 1 naming them."""
    rig = CoreRig(settings=Settings(obstacle_ttl_s=0.6, uav_timeout_s=2.0, replan_period_s=0.2,
                                    blocked_timeout_s=3.0, turn_back_s=0.25))
    park = 36                                          # a corner node mid-field
    x, y = map(float, rig.f.xy_m[park])
    rig.join_all()
    rig.heartbeat()
    fin = rig.run_to_end(each_tick=lambda: [rig.adsb(300, x, y)])
    assert fin.exit_code == 1, fin
    named = fin.result["blocked_nodes"]
    assert str(park) in named and named[str(park)], named
    logs = rig.logs(rig.log)
    assert any(f"node {park} blocked" in t for t in logs)
    assert any("nodes left blocked" in t and str(park) in t for t in logs)
    steps = rig.records(rig.log, TOPIC_PLANNER_STEP)
    assert any(str(park) in s.get("blocked", {}) for s in steps)
    # every other node was visited
    assert set(rig.m.left_to_visit()) <= {int(v) for v in named}


def test_the_console_shows_blocked_nodes_and_a_failed_recording() -> None:
    from rich.console import Console

    from gateway.runtime.console import render

    rig = _ready_rig()
    rig.m._note_blocked({36: "machinery"}, rig.now)
    rig.m.recording_error = "No space left on device"
    con = Console(record=True, width=120)
    con.print(render({"progress": rig.m.status()}))
    text = con.export_text()
    assert "blocked nodes: 36 (machinery)" in text and "RECORDING FAILED" in text


def test_a_node_blocked_on_and_off_is_given_up_on_its_total_blocked_time() -> None:
    """A machine that comes and goes: the node is blocked in spells no UGV can use. Their
    sum counts, so the mission ends (exit 1 naming the node) instead of running for ever."""
    rig = _ready_rig(settings=Settings(blocked_timeout_s=5.0, obstacle_ttl_s=0.6))
    m = rig.m
    left = [v for v in range(rig.f.n_nodes) if v not in (0, 24, 56)]
    m.visited[left[:-1]] = True
    last = left[-1]
    for _ in range(4):                       # 1.5 s blocked, 1 s free, four times: 6 s
        m._note_blocked({last: "machinery"}, rig.now)
        rig.now += 1_500 * MS
        m._note_blocked({}, rig.now)
        rig.now += 1_000 * MS
        assert m.phase != FINISHED or m.blocked_total_ns[last] >= 5 * S
    rig.tick(0)
    fin = rig.finish(rig.log)
    assert fin is not None and fin.exit_code == 1
    assert fin.result["blocked_nodes"] == {str(last): "machinery"}


def test_a_node_given_up_goes_to_the_planner_and_the_recording() -> None:
    """A node blocked past ``blocked_timeout_s`` is given up: the planner's inputs carry it
    (``StepInputs.given_up``, ``FleetState.given_up``), so route following stops waiting
    beside it for a machine that never passes (planner.routes.staging), and the step
    records carry it too, so a replay decides the same."""
    rig = _ready_rig(settings=Settings(blocked_timeout_s=5.0, obstacle_ttl_s=0.6))
    m = rig.m
    v = next(u for u in range(rig.f.n_nodes) if not m.visited[u])
    m._note_blocked({v: "machinery"}, rig.now)
    rig.tick(1 * S)
    assert v not in m.given_up
    rig.tick(5 * S)
    assert v in m.given_up and m.phase != FINISHED
    _standing(rig)
    acts = rig.tick(1 * S)
    jobs = [a.job for a in acts if isinstance(a, RequestPlan)]
    assert jobs and v in jobs[-1].inputs.given_up
    rec = rig.records(rig.log, TOPIC_PLANNER_STEP)[-1]
    assert v in rec["inputs"]["given_up"]
    from gateway.core.planning import StepInputs
    assert StepInputs.from_json(rec["inputs"]).given_up == jobs[-1].inputs.given_up
