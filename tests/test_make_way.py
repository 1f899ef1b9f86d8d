"""Idle UGVs make way (planner.safety.make_way): a UGV with nothing left on its route that
stands in the way of a blocked UGV moves aside, through a chain of idle UGVs if needed;
the fast planner and the oracle agree; a stall in rows coverage says where it is blocked."""

import numpy as np

from planner.fast import FastPlanner
from planner.field import grid_field
from planner.fleet import FleetState, Reason
from planner.model import Obstacle, Params
from planner.oracle import oracle_step
from planner.routes import RoutePlan
from planner.safety import make_way
from planner.weights import edge_weights

# one row of 4 boxes of 10 m x 2 m, 1 m gaps: nodes 0-7 along the top, 8-15 below;
# box 0 has the long sides 0-1 and 8-9, box 1 the long sides 2-3 and 10-11
F = grid_field(1, 4, 10.0, 2.0, 1.0)
P = Params()


def _both(state, routes, obstacles=()):
    w = edge_weights(F, list(obstacles), [], P)
    rf = FastPlanner(F, P).step(w, F.phi(), state, routes=routes)
    ro = oracle_step(F, w, F.phi(), state, P, routes=routes)
    assert rf.moves == ro.moves and rf.goals == ro.goals
    assert [d.reason for d in rf.decisions] == [d.reason for d in ro.decisions]
    assert rf.blocked == ro.blocked and rf.swaths == ro.swaths
    assert np.array_equal(rf.owner, ro.owner) and np.isclose(rf.H_after, ro.H_after)
    return rf


def _rows_state(positions, rows_done):
    s = FleetState.start(positions, F.n_nodes)
    return FleetState(s.positions, s.visited, s.active, s.goals, s.crossing,
                      frozenset(rows_done))


def test_an_idle_chain_clears_the_end_of_a_swath():
    """The hypothesis case of tests/test_rows.py at its stall: UGV 1 must drive 1 -> 0;
    idle UGV 0 holds 0, and 0's other neighbour 8 holds idle UGV 3. UGV 3 moves on to 9
    first (driving box 0's other long side), then UGV 0 to 8."""
    state = _rows_state([0, 1, 7, 8], {1, 2, 3})
    routes = RoutePlan(((), (1, 0), (), ()), "rows")
    r = _both(state, routes)
    assert r.moves == (8, None, None, 9)
    assert [d.reason for d in r.decisions] == [Reason.YIELD, Reason.BLOCKED, Reason.HOLD,
                                               Reason.YIELD]
    assert r.swaths == (0,)
    assert make_way(F, edge_weights(F, [], [], P), state.positions, [0, 2, 3], [(1, [0])]) == [
        [(3, 9), (0, 8)]]


def test_idle_ugvs_across_the_field_open_a_way():
    """Nodes coverage: idle UGVs on 3 and 11 cut the row of boxes in two; UGV 0's last
    node 15 is beyond them. The one on its way moves aside, its only free way out through
    the other (which moves first); UGV 0 then gets there."""
    visited = np.ones(F.n_nodes, dtype=bool)
    visited[15] = False
    s0 = FleetState.start([0, 3, 11], F.n_nodes)
    state = FleetState(s0.positions, visited, s0.active, s0.goals, s0.crossing)
    routes = RoutePlan(((15,), (), ()), "nodes")
    r = _both(state, routes)
    assert r.decisions[0].reason == Reason.BLOCKED and 15 in r.blocked
    assert [d.reason for d in r.decisions[1:]] == [Reason.YIELD, Reason.YIELD]
    # the new positions leave a way from 0 to 15 free
    for _ in range(20):
        state = state.after(r)
        if state.visited[15]:
            break
        r = _both(state, routes)
    assert state.visited[15]
    assert len(set(state.positions)) == 3


def test_idle_ugvs_move_only_when_they_are_in_the_way_and_can():
    w = edge_weights(F, [], [], P)
    # idle UGV 0 holds UGV 1's swath end, but its other neighbour holds UGV 2 (at work)
    assert make_way(F, w, [0, 1, 8], [0], [(1, [0])]) == []
    # UGV 1 is held up by UGV 2 at work only (it drives on): idle UGV 0 on 0 stays
    assert make_way(F, w, [0, 1, 2, 9], [0], [(1, [3])]) == []
    # no blocked UGV: the idle ones stay
    assert make_way(F, w, [0, 1, 8], [0, 2], []) == []


def test_a_rows_stall_reports_the_swath_end_it_is_blocked_at():
    """A machine parked in the gap next to 9 leaves idle UGVs 0 (on 0) and 3 (on 8) no
    way aside: UGV 1 stays blocked at node 0, a visited corner of box 0, which is not done:
    the report keeps it (it was dropped as visited, hiding why the mission stalled)."""
    state = _rows_state([0, 1, 7, 8], {1, 2, 3})
    routes = RoutePlan(((), (1, 0), (), ()), "rows")
    r = _both(state, routes, [Obstacle(5, -11.0, -1.0)])
    assert r.moves == (None, None, None, None)
    assert r.decisions[1].reason == Reason.BLOCKED
    assert r.blocked == {0: "no safe path"}
