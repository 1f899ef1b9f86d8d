"""A UGV told to hold beside the machinery's way stands back from its node.

On ArduRover SITL a rover holding on a node 1 m from the tractor's lane (the demo's
clearance, exactly) stopped up to 0.1 m off it toward the lane: 0.93-0.98 m from the tractor
as it passed. The gateway now holds it ``hold_standoff_m`` back along the edge leading away
(:func:`planner.safety.standoff`); docs/rover-bridge.md "Holding back from the machinery".
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from gateway.core.planning import PlanJob, Solver, StepInputs
from planner.field import grid_field
from planner.model import Obstacle, Params
from planner.safety import STANDOFF_EDGE_SHARE, machinery_ways, standoff
from planner.weights import edge_weights, segment_distance

F = grid_field(4, 4, 10, 2, 1)  # the demo's field; lanes y = -0.5, 0.5, ...
P = Params(safety_horizon_s=3.0, ugv_speed_mps=1.0)  # the gateway's timed horizon
LANE_Y = -0.5  # the demo's tractor lane


def node_at(x: float, y: float) -> int:
    return int(np.argmin(np.hypot(F.xy_m[:, 0] - x, F.xy_m[:, 1] - y)))


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def tractor(x: float = -15.0, vx: float = 3.0) -> Obstacle:
    return Obstacle(101, x, LANE_Y, vx, 0.0)


def test_a_node_across_the_gap_from_the_lane_holds_back_along_the_box_side():
    o = tractor()
    w = edge_weights(F, [o], [], P)
    beside = node_at(-10.5, 0.5)  # 1.0 m from the lane: not in danger
    assert not w.danger[beside]
    pt = standoff(
        F, w, machinery_ways(F, w, np.array([[o.x_m, o.y_m]])), beside, P.clearance_m, 0.15
    )
    assert pt is not None
    assert math.isclose(pt[0], -10.5, abs_tol=1e-9) and math.isclose(pt[1], 0.65, abs_tol=1e-9)
    # the corner of the box west of the gap column: its edges along y = 0.5 run beside the
    # lane, so north along that box's side too
    west = node_at(-11.5, 0.5)
    pt = standoff(F, w, machinery_ways(F, w, np.array([[o.x_m, o.y_m]])), west, P.clearance_m, 0.15)
    assert pt is not None and math.isclose(pt[0], -11.5) and math.isclose(pt[1], 0.65)


def test_nothing_near_means_the_node_itself():
    o = tractor()
    w = edge_weights(F, [o], [], P)
    xy = machinery_ways(F, w, np.array([[o.x_m, o.y_m]]))
    assert standoff(F, w, xy, node_at(-10.5, 2.5), P.clearance_m, 0.15) is None  # 3 m away
    assert standoff(F, w, xy, node_at(-10.5, 0.5), P.clearance_m, 0.0) is None  # switched off
    w0 = edge_weights(F, [], [], P)
    assert (
        standoff(
            F, w0, machinery_ways(F, w0, np.zeros((0, 2))), node_at(-10.5, 0.5), P.clearance_m, 0.15
        )
        is None
    )
    # the machine far down the lane, going away: its way does not pass this node
    far = tractor(x=15.0, vx=3.0)
    wf = edge_weights(F, [far], [], Params())  # untimed: the look-ahead edges only
    assert (
        standoff(
            F,
            wf,
            machinery_ways(F, wf, np.array([[far.x_m, far.y_m]])),
            node_at(-10.5, 0.5),
            P.clearance_m,
            0.15,
        )
        is None
    )


def test_no_standoff_along_the_machines_way():
    """A node whose edges all run beside the lane (none leads away) holds on the node."""
    o = tractor()
    w = edge_weights(F, [o], [], P)
    beside = node_at(-10.5, 0.5)
    blocked = w.blocked.copy()
    lo, hi = int(F.out_ptr[beside]), int(F.out_ptr[beside + 1])
    for e in range(lo, hi):  # only the edges along y = 0.5 left
        if abs(F.xy_m[F.dst[e], 1] - 0.5) > 1e-9:
            blocked[e] = True
    from dataclasses import replace

    pt = standoff(
        F,
        replace(w, blocked=blocked),
        machinery_ways(F, w, np.array([[o.x_m, o.y_m]])),
        beside,
        P.clearance_m,
        0.15,
    )
    assert pt is None


@settings(max_examples=60, deadline=None)
@example(x=0.5, vx=0.0, node=0, margin=0.5)     # a standing machine on a node
@given(
    x=st.floats(-21.5, 21.5),
    vx=st.sampled_from([-3.0, -1.0, 0.0, 1.0, 3.0]),
    node=st.integers(0, F.n_nodes - 1),
    margin=st.floats(0.01, 0.5),
)
def test_a_standoff_is_on_an_edge_of_the_node_and_farther_from_the_machinery(
    x: float, vx: float, node: int, margin: float
) -> None:
    o = tractor(x=x, vx=vx)
    w = edge_weights(F, [o], [], P)
    A, B = machinery_ways(F, w, np.array([[o.x_m, o.y_m]]))
    pt = standoff(F, w, (A, B), node, P.clearance_m, margin)
    # a moving machine's ways are its own: where it is and lane edges it reaches, not the
    # edges leading onto them from beside (a standing one's reach is the nodes around it)
    if vx != 0.0:
        assert np.all(np.isclose(A[:, 1], LANE_Y) & np.isclose(B[:, 1], LANE_Y))
    d_node = float(segment_distance(F.xy_m[node][None], A, B)[0])
    if d_node >= P.clearance_m + margin:
        assert pt is None
    if pt is None:
        return
    here = F.xy_m[node]
    lo, hi = int(F.out_ptr[node]), int(F.out_ptr[node + 1])
    on = [
        e
        for e in range(lo, hi)
        if not w.blocked[e]
        and abs(_cross(F.xy_m[F.dst[e]] - here, np.array(pt) - here)) < 1e-9
        and np.dot(F.xy_m[F.dst[e]] - here, np.array(pt) - here) > 0
    ]
    assert on, "not on an unblocked edge of its node"
    step = math.hypot(pt[0] - here[0], pt[1] - here[1])
    assert step <= min(margin, STANDOFF_EDGE_SHARE * float(F.length_m[on[0]])) + 1e-9
    d_pt = float(segment_distance(np.array([pt]), A, B)[0])
    assert d_pt >= d_node + 0.5 * step - 1e-9


def test_the_solver_holds_a_waiting_ugv_back_from_the_lane():
    """Through the gateway's solve: a UGV beside the lane whose only goal lies across it
    waits (the lane is blocked), and is told where to stand."""
    f, p = F, P
    beside = node_at(-10.5, 0.5)
    target = node_at(-10.5, -1.5)  # across the lane
    visited = tuple(v for v in range(f.n_nodes) if v != target and v != node_at(-10.5, -0.5))
    o = tractor(x=-13.0, vx=3.0)
    inp = StepInputs(
        obstacles=(o,),
        mud=(),
        hotspots=(),
        positions=(beside,),
        active=(True,),
        visited=visited,
        goals=(None,),
        crossing=(None,),
        plan=(0,),
    )
    s = Solver(f, p.with_mode("greedy"))
    out = s.solve(PlanJob(1, inp, standoff_m=0.15))
    assert out.stepped and out.moves == (None,)
    assert [k for k, _x, _y in out.standoff] == [0]
    _k, x, y = out.standoff[0]
    assert math.isclose(x, -10.5, abs_tol=1e-9) and math.isclose(y, 0.65, abs_tol=1e-9)
    # switched off: on the node
    assert s.solve(PlanJob(2, inp, standoff_m=0.0)).standoff == ()


def test_the_mission_sends_the_standoff_once_and_again_when_it_changes():
    """The core turns the solver's stand-off into the hold waypoint's point (the node stays
    the node), does not repeat an unchanged hold, and sends a new hold when the point
    changes: onto the node again once the machinery has gone."""
    from dataclasses import replace

    from gateway.core.events import PlanDone
    from gateway.core.state import Settings
    from tests.core_rig import CoreRig

    rig = CoreRig(settings=Settings(obstacle_ttl_s=0.6, uav_timeout_s=2.0,
                                    replan_period_s=0.2, turn_back_s=0.25,
                                    hold_standoff_m=0.15), auto_plan=False)
    rig.join_all()
    node = rig.starts[1]                         # ugv2's start, (-21.5, 0.5): beside the lane
    nx, ny = (float(v) for v in rig.f.xy_m[node])

    def answer(standoff: tuple[tuple[int, float, float], ...]) -> list[tuple[str, object]]:
        while not rig.jobs:
            rig.tick()
        job = rig.jobs.pop(0)
        assert job.standoff_m == 0.15
        res = rig.solver.solve(job)
        n = len(res.moves)
        res = replace(res, stepped=True, moves=(None,) * n,
                      decisions=tuple((k, None, "blocked") for k in range(n)),
                      standoff=standoff)
        acts = rig.feed(PlanDone(job.job, 0.0, res))
        return [(u, wp) for u, wp in rig.waypoints(acts) if u == "ugv2"]

    sent = answer(((1, nx, ny + 0.15),))
    assert len(sent) == 1 and sent[0][1].hold and sent[0][1].node == node
    assert (sent[0][1].x_m, sent[0][1].y_m) == (nx, ny + 0.15)
    lat, lon = rig.f.frame.to_geodetic(nx, ny + 0.15)
    assert math.isclose(sent[0][1].lat, float(lat)) and math.isclose(sent[0][1].lon, float(lon))
    assert answer(((1, nx, ny + 0.16),)) == []        # the same point: not repeated
    back = answer(())                                  # nothing near any more: on the node
    assert len(back) == 1 and back[0][1].hold and (back[0][1].x_m, back[0][1].y_m) == (nx, ny)
    assert answer(()) == []


def test_a_recording_from_before_the_standoff_replays_as_it_was():
    """A recording holds its whole config; one without ``hold_standoff_m`` came from a
    gateway that held UGVs on their node, and ``replay --check`` re-runs it so."""
    from gateway.cli.replay import as_recorded

    old = {"gateway": {"hold_radius_m": 15.0}, "mission": {"field_id": "demo"}}
    assert as_recorded(old)["gateway"]["hold_standoff_m"] == 0.0
    new = {"gateway": {"hold_standoff_m": 0.15}}
    assert as_recorded(new)["gateway"]["hold_standoff_m"] == 0.15
    assert as_recorded({"mission": {}}) == {"mission": {}}     # no table: the schema decides
