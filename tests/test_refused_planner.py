"""Nodes a UGV refused (``FleetState.refused``, docs/planner.md "Refused nodes"): the fast
planner and the networkx oracle agree on them, no UGV is sent to (or through) a node it
refused, and the route plan gives each such node to a UGV that did not refuse it."""

from __future__ import annotations

from dataclasses import replace

import networkx as nx
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_planner_equivalence import worlds

from planner.fast import FastPlanner
from planner.field import grid_field
from planner.fleet import FleetState, out_of_reach
from planner.model import Obstacle, Params
from planner.oracle import oracle_step
from planner.routes import plan_routes
from planner.weights import edge_weights

LIMIT = 20


def _refusals(draw: st.DrawFn, n_ugvs: int, n_nodes: int) -> tuple[frozenset[int], ...]:
    node = st.integers(0, n_nodes - 1)
    return tuple(frozenset(draw(st.lists(node, max_size=3))) for _ in range(n_ugvs))


@st.composite
def refusing_worlds(draw: st.DrawFn):
    f, starts, obs, mud, p = draw(worlds())
    return f, starts, obs, mud, p, _refusals(draw, len(starts), f.n_nodes)


def _never_into_refused(state: FleetState, moves: tuple[int | None, ...]) -> None:
    for k, m in enumerate(moves):
        assert m is None or m not in state.refused[k], (k, m, state.refused[k])


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(refusing_worlds(), st.integers(1, 5))
def test_fast_equals_oracle_with_refused_nodes(world, n_steps) -> None:
    f, starts, obs, mud, p, refused = world
    phi = f.phi()
    fp = FastPlanner(f, p)
    state = replace(FleetState.start(starts, f.n_nodes), refused=refused)
    for i in range(n_steps):
        moved = [Obstacle(o.track_id, o.x_m + i * o.vx_mps, o.y_m + i * o.vy_mps, o.vx_mps,
                          o.vy_mps) for o in obs]
        w = edge_weights(f, moved, mud, p)
        ro = oracle_step(f, w, phi, state, p)
        rf = fp.step(w, phi, state)
        assert ro.moves == rf.moves, (i, ro, rf)
        assert ro.goals == rf.goals
        assert [d.reason for d in ro.decisions] == [d.reason for d in rf.decisions]
        assert ro.blocked == rf.blocked
        assert np.isclose(ro.H, rf.H, rtol=1e-9) and np.array_equal(ro.owner, rf.owner)
        _never_into_refused(state, rf.moves)
        state = state.after(ro)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(refusing_worlds(), st.integers(2, 8))
def test_route_following_with_refused_nodes_equals_the_oracle(world, n_steps) -> None:
    f, starts, obs, _mud, _p, refused = world
    p = Params()
    phi = f.phi()
    fp = FastPlanner(f, p)
    state = replace(FleetState.start(starts, f.n_nodes), refused=refused)
    w0 = edge_weights(f, obs, [], p)
    # a plan made before the refusals (they came later): followers skip what they refused
    rp = plan_routes(f, w0, FleetState.start(starts, f.n_nodes), None, p, 0.0,
                     solution_limit=LIMIT)
    for i in range(n_steps):
        moved = [Obstacle(o.track_id, o.x_m + i * o.vx_mps, o.y_m + i * o.vy_mps, o.vx_mps,
                          o.vy_mps) for o in obs]
        w = edge_weights(f, moved, [], p)
        rf = fp.step(w, phi, state, routes=rp)
        ro = oracle_step(f, w, phi, state, p, routes=rp)
        assert rf.moves == ro.moves and rf.goals == ro.goals
        assert [d.reason for d in rf.decisions] == [d.reason for d in ro.decisions]
        assert rf.blocked == ro.blocked and rf.needs_routes == ro.needs_routes
        _never_into_refused(state, rf.moves)
        state = state.after(rf)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(refusing_worlds())
def test_routes_give_no_ugv_a_node_it_refused(world) -> None:
    f, starts, obs, _mud, _p, refused = world
    p = Params()
    state = replace(FleetState.start(starts, f.n_nodes), refused=refused)
    w = edge_weights(f, obs, [], p)
    rp = plan_routes(f, w, state, None, p, 0.0, solution_limit=LIMIT)
    nobody = out_of_reach(f, state)
    for k, r in enumerate(rp.routes):
        assert not set(r) & refused[k], (k, r, refused[k])
        assert not set(r) & nobody
    # the rest of the open work is on some route (what a UGV reaches, as without refusals)
    plain = plan_routes(f, w, FleetState.start(starts, f.n_nodes), None, p, 0.0,
                        solution_limit=LIMIT)
    g = nx.DiGraph((int(f.src[e]), int(f.dst[e])) for e in range(f.n_edges))

    def reaches(k: int, v: int) -> bool:
        sub = g.subgraph(set(g.nodes) - refused[k] | {starts[k]})
        return v in sub and nx.has_path(sub, starts[k], v)

    want = {v for r in plain.routes for v in r
            if any(reaches(k, v) for k in range(len(starts)))}
    assert want <= {v for r in rp.routes for v in r}


def test_a_node_one_ugv_refused_goes_to_the_other_and_the_mission_completes() -> None:
    """4x4 boxes, 2 UGVs; ugv0 refused node 1 (next to its start): ugv1 covers it, and the
    planner alone (simulated arrivals) visits every node."""
    f = grid_field(4, 4, 10, 2, 1)
    p = Params()
    fp = FastPlanner(f, p)
    state = replace(FleetState.start([0, 63], f.n_nodes), refused=(frozenset({1}), frozenset()))
    w = edge_weights(f, [], [], p)
    phi = f.phi()
    rp = plan_routes(f, w, state, None, p, 0.0, solution_limit=LIMIT)
    assert 1 not in rp.routes[0] and 1 in rp.routes[1]
    who: dict[int, int] = {}
    for _ in range(200):
        r = fp.step(w, phi, state, routes=rp)
        for k, m in enumerate(r.moves):
            if m is not None:
                who.setdefault(m, k)
        _never_into_refused(state, r.moves)
        state = state.after(r)
        if state.visited[phi > 0].all():
            break
    assert state.visited[phi > 0].all() and who[1] == 1


def test_a_ugv_boxed_in_by_its_refusals_gets_no_route() -> None:
    """ugv0 at corner node 0 refused both its neighbours: every node goes to ugv1."""
    f = grid_field(2, 2, 10, 2, 1)
    p = Params()
    nb = {int(f.dst[e]) for e in range(int(f.out_ptr[0]), int(f.out_ptr[1]))}
    state = replace(FleetState.start([0, f.n_nodes - 1], f.n_nodes),
                    refused=(frozenset(nb), frozenset()))
    rp = plan_routes(f, edge_weights(f, [], [], p), state, None, p, 0.0, solution_limit=LIMIT)
    assert rp.routes[0] == ()
    assert set(rp.routes[1]) == set(np.flatnonzero(~state.visited & (f.phi() > 0)).tolist())


def test_out_of_reach_is_what_every_ugv_refused_or_cannot_get_to_past_its_refusals() -> None:
    f = grid_field(2, 2, 10, 2, 1)
    nb = frozenset(int(f.dst[e]) for e in range(int(f.out_ptr[0]), int(f.out_ptr[1])))
    start = FleetState.start([0, f.n_nodes - 1], f.n_nodes)
    assert out_of_reach(f, replace(start, refused=(nb, frozenset()))) == frozenset()
    boxed = replace(start, refused=(nb, frozenset({5})))
    assert out_of_reach(f, boxed) == {5}
    # an inactive UGV's refusals do not count
    assert out_of_reach(f, replace(boxed, active=(False, True))) == {5}
    assert out_of_reach(f, replace(boxed, active=(True, False))) == set(range(1, f.n_nodes))
