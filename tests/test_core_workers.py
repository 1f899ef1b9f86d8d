"""A planner process that dies, seen by the mission core on fake time: restarted, its job
asked for again, counted in the status; the third death within a minute stops the mission
(every UGV holds, exit 1). The process side: tests/test_supervision.py."""

from __future__ import annotations

from gateway.core.actions import Finish, RequestPlan, RestartWorker, SendWaypoint
from gateway.core.events import WorkerDied
from tests.core_rig import MS, CoreRig, S


def _rig() -> CoreRig:
    rig = CoreRig(auto_plan=False)
    rig.join_all()
    rig.heartbeat()
    rig.tick()
    assert rig.jobs, "a plan job is asked for"
    return rig


def test_a_death_restarts_the_worker_and_asks_for_the_job_again() -> None:
    rig = _rig()
    lost = rig.jobs.pop()
    acts = rig.feed(WorkerDied("planner worker", "exit code -9"), 10 * MS)
    assert RestartWorker("planner worker") in acts
    assert not any(isinstance(a, Finish) for a in acts)
    acts += rig.tick()
    again = [a.job for a in acts if isinstance(a, RequestPlan)]
    assert again and again[0].job > lost.job          # a new job, for the same work
    assert rig.m.summary()["worker_restarts"] == {"planner worker": 1}
    rig.answer()                                      # and the mission goes on
    assert any(isinstance(a, SendWaypoint) for a in rig.log)


def test_three_deaths_within_a_minute_stop_the_mission_safely() -> None:
    rig = _rig()
    acts: list = []
    for k in range(3):
        acts = rig.feed(WorkerDied("planner worker", f"exit code {k}"), 20 * S)
        rig.tick()
    fin = [a for a in acts if isinstance(a, Finish)]
    assert fin and fin[0].exit_code == 1, acts
    assert "planner worker died 3 times within 60 s (last: exit code 2)" in fin[0].error
    holds = [a for a in acts if isinstance(a, SendWaypoint)]
    assert holds and all(a.wp.hold for a in holds)


def test_deaths_a_minute_apart_are_each_restarted() -> None:
    rig = _rig()
    for _ in range(4):
        acts = rig.feed(WorkerDied("route worker", "exit code -9"), 31 * S)
        assert RestartWorker("route worker") in acts
        assert not any(isinstance(a, Finish) for a in acts)
        rig.tick()
    assert rig.m.summary()["worker_restarts"] == {"route worker": 4}
