"""Route plans (planner.routes) and the complete mode that follows them.

Routes cover the open work once; every move is an edge of the graph and keeps every safety
rule; repair keeps the route order and avoids penalised edges; a parked machine is reported;
a UGV that leaves hands its work to the others. OR-tools runs with a solution limit, so
every result here depends only on the input.
"""

from dataclasses import replace

import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from planner.errors import PlanningError, ScenarioError
from planner.fast import FastPlanner
from planner.field import grid_field
from planner.fleet import FleetState, Reason
from planner.model import Obstacle, Params
from planner.oracle import oracle_step
from planner.routes import RoutePlan, check_plan, plan_routes
from planner.scenario import load_scenario, parse_scenario, resolve
from planner.simulate import default_starts, simulate
from planner.weights import EdgeWeights, edge_weights

LIMIT = 8          # OR-tools solutions per search: reproducible and quick


def _plan(f, w, state, p=None, **kw):
    kw.setdefault("solution_limit", LIMIT)
    return plan_routes(f, w, state, None, p or Params(), 0.0, **kw)


@st.composite
def fields(draw, max_side=4):
    rows, cols = draw(st.integers(1, max_side)), draw(st.integers(2, max_side))
    angle = draw(st.sampled_from([0.0, 0.0, 17.0, -35.0, 90.0]))
    missing = draw(st.sampled_from([0.0, 0.0, 0.15]))
    box = draw(st.sampled_from([(10.0, 2.0, 1.0), (30.0, 1.5, 0.75), (4.0, 1.5, 1.3)]))
    try:
        f = grid_field(rows, cols, *box, angle_deg=angle, missing=missing,
                       seed=draw(st.integers(0, 5)))
    except Exception:               # a gap that cuts the field in two: another field
        f = grid_field(rows, cols, *box, angle_deg=angle)
    return f


@st.composite
def worlds(draw, max_side=4):
    f = draw(fields(max_side))
    n = draw(st.integers(1, min(4, f.n_nodes - 1)))
    starts = draw(st.lists(st.integers(0, f.n_nodes - 1), min_size=n, max_size=n, unique=True))
    lo, hi = f.xy_m.min(axis=0), f.xy_m.max(axis=0)
    obs = draw(st.lists(st.builds(
        Obstacle, st.integers(1, 9), st.floats(lo[0], hi[0]), st.floats(lo[1], hi[1]),
        st.floats(-3, 3), st.floats(-3, 3)), max_size=2))
    return f, starts, obs


# -- the plan ---------------------------------------------------------------------------


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds(), st.sampled_from(["nodes", "rows"]))
def test_routes_cover_the_open_work_once_each(world, coverage):
    f, starts, obs = world
    p = Params()
    w = edge_weights(f, obs, [], p)
    state = FleetState.start(starts, f.n_nodes)
    rp = _plan(f, w, state, p, coverage=coverage)
    check_plan(rp, f, len(starts))
    assert rp == RoutePlan.from_json(rp.to_json())
    if coverage == "nodes":
        flat = [v for r in rp.routes for v in r]
        assert len(flat) == len(set(flat)), "a node on two routes, or twice on one"
        assert set(flat) == set(np.flatnonzero(~state.visited & (f.phi() > 0)).tolist())
    else:
        from planner.swaths import long_sides

        sides = long_sides(f)
        boxes = []
        for k in range(len(starts)):
            for a, b in rp.swaths(k):
                hit = [i for i in range(len(sides))
                       if {a, b} in ({int(x) for x in s} for s in sides[i])]
                assert len(hit) == 1, "a swath that is no long side of a box"
                boxes.append(hit[0])
        assert sorted(boxes) == list(range(len(f.boxes))), "every box once"


def test_plan_is_reproducible_with_a_solution_limit_and_balanced():
    f = grid_field(8, 8)
    p = Params()
    state = FleetState.start(default_starts(f, 3), f.n_nodes)
    w = edge_weights(f, [], [], p)
    a, b = _plan(f, w, state, p), _plan(f, w, state, p)
    assert a == b
    c = np.array(a.cost_m)
    assert c.max() <= 1.15 * c.mean(), c


def test_plan_leaves_inactive_ugvs_out():
    f = grid_field(4, 4)
    state = replace(FleetState.start([0, 24, 56], f.n_nodes), active=(True, False, True))
    rp = _plan(f, edge_weights(f, [], [], Params()), state)
    assert rp.routes[1] == () and rp.active == (True, False, True)
    assert len({v for r in rp.routes for v in r}) == 64 - 3


@pytest.mark.parametrize("text", [b"", b"[]", b'{"routes": [[1, -2]]}',
                                  b'{"routes": [[1]], "coverage": "rows"}',
                                  b'{"routes": [[1]], "active": [1]}',
                                  b'{"routes": [[1]], "cost_m": [NaN]}', b"\xff"])
def test_route_plan_json_rejects_garbage(text):
    with pytest.raises(PlanningError):
        RoutePlan.from_json(text)


def test_check_plan_rejects_unknown_nodes():
    f = grid_field(2, 2)
    with pytest.raises(PlanningError):
        check_plan(RoutePlan(((1, 99),)), f, 1)
    with pytest.raises(PlanningError):
        check_plan(RoutePlan(((0, 5),), "rows"), f, 1)      # 0-5 is no edge


# -- following --------------------------------------------------------------------------


def _edges_nx(f):
    G = nx.DiGraph()
    G.add_edges_from(zip(f.src.tolist(), f.dst.tolist(), strict=True))
    return G


def _check_safe(f, w, state, r):
    """Every safety rule of the step (docs/planner.md: safety) on the moves of one step."""
    taken = set()
    for k, m in enumerate(r.moves):
        if m is None:
            continue
        here = state.positions[k]
        e = f.edge_index(here, m)
        assert e >= 0, "a move that is no edge"
        assert not w.blocked[e], "onto a blocked edge"
        assert not w.danger[m], "onto a danger node"
        assert m not in taken, "two UGVs sent to one node"
        taken.add(m)
        final = {(r.moves[j] if r.moves[j] is not None else state.positions[j])
                 for j in range(len(state.positions)) if j != k and state.active[j]}
        assert m not in final, "onto another UGV's node"
        for j, mj in enumerate(r.moves):
            if j != k and mj == here:
                assert state.positions[j] != m, "two UGVs swap along one edge"
        for j, c in enumerate(state.crossing):
            if j != k and c:
                assert (here, m) != (c[1], c[0]), "head-on along a crossed edge"


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds(), st.integers(3, 12), st.sampled_from(["nodes", "rows"]))
def test_following_keeps_every_safety_rule_and_equals_the_oracle(world, n_steps, coverage):
    f, starts, obs = world
    p = Params()
    phi = f.phi()
    fp = FastPlanner(f, p)
    state = FleetState.start(starts, f.n_nodes)
    w0 = edge_weights(f, obs, [], p)
    rp = _plan(f, w0, state, p, coverage=coverage)
    for i in range(n_steps):
        moved = [Obstacle(o.track_id, o.x_m + i * o.vx_mps, o.y_m + i * o.vy_mps, o.vx_mps,
                          o.vy_mps) for o in obs]
        w = edge_weights(f, moved, [], p)
        rf = fp.step(w, phi, state, routes=rp)
        ro = oracle_step(f, w, phi, state, p, routes=rp)
        assert rf.moves == ro.moves and rf.goals == ro.goals
        assert [d.reason for d in rf.decisions] == [d.reason for d in ro.decisions]
        assert rf.blocked == ro.blocked and rf.needs_routes == ro.needs_routes
        assert rf.swaths == ro.swaths
        assert np.isclose(rf.H, ro.H, rtol=1e-9) and np.array_equal(rf.owner, ro.owner)
        _check_safe(f, w, state, rf)
        state = state.after(rf)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds(max_side=4), st.sampled_from(["none", "regular", "headon", "sudden", "mud"]),
       st.sampled_from(["nodes", "rows"]))
def test_simulated_missions_complete_on_graph_edges(world, scen, coverage):
    f, starts, _ = world
    # the built-in scenarios drive machines along node rows/columns of north-aligned grids;
    # on a field of one box row the machine owns a whole side (the greedy rule stalls too),
    # a UGV that starts under the machine is hit at step 0 whatever the rule, and with gaps
    # narrower than the clearance a machine bouncing along a row keeps the next row in
    # danger for good (the greedy rule stalls there too)
    dyn = scen not in ("none", "mud")
    assume(not dyn or ("deg" not in f.name and len({round(b.corners_m[0][1], 3)
                                                    for b in f.boxes}) >= 2
                       and f.length_m.min() >= Params().clearance_m))
    try:
        sc = resolve(load_scenario(scen), f)
    except ScenarioError:
        assume(False)
    w0 = edge_weights(f, sc.obstacles_at(0.0), [], Params())
    assume(not w0.danger[starts].any())
    r = simulate(f, sc, Params(), starts, max_steps=30 * f.n_nodes, coverage=coverage,
                 route_solution_limit=LIMIT)
    G = _edges_nx(f)
    for a, b in zip(r.positions, r.positions[1:], strict=False):
        assert len(set(b)) == len(b), "two UGVs on one node"
        for u, v in zip(a, b, strict=True):
            assert u == v or G.has_edge(u, v), "a step that is no edge of the graph"
    if r.min_detected_obstacle_distance_m is not None:
        assert r.min_detected_obstacle_distance_m >= p_clear() - 1e-6
    if dyn and coverage == "nodes" and r.reason == "covered except blocked nodes":
        # a machine that shuttles on a row for good: its nodes are given up, the rest done
        left = _left(f, r)
        assert left and all(r.blocked.get(v) == "machinery" for v in left), (left, r.blocked)
        return
    assert r.reason == "covered" and r.covered_fraction == 1.0, (r.reason, r.blocked)


def _left(f, r) -> set[int]:
    """Nodes of interest no UGV stood on during the run ``r``."""
    seen = {v for pos in r.positions for v in pos}
    return {v for v in range(f.n_nodes) if f.phi()[v] > 0 and v not in seen}


def test_a_machine_shuttling_beside_the_route_is_given_up_not_waited_for():
    """Found by hypothesis: a machine shuttles for good on the one 10 m row of a field's
    top (a box is missing), and the UGV's route starts at that row's end. Route following
    waits beside a node for a moving machine to pass (staging); this one never passes. The
    UGV waited at its start for the whole run (8 % covered, "stalled"). Now the node is
    given up after ``give_up_steps`` steps blocked, as the gateway gives one up after
    ``blocked_timeout_s``: the UGV covers the rest, and the run ends as the gateway's
    mission does, naming the two nodes the machine never leaves."""
    f = grid_field(2, 2, missing=0.15, seed=1)
    sc = resolve(load_scenario("headon"), f)
    r = simulate(f, sc, Params(), [2], max_steps=30 * f.n_nodes, route_solution_limit=LIMIT)
    assert r.reason == "covered except blocked nodes", (r.reason, r.covered_fraction)
    assert _left(f, r) == {0, 1} and r.blocked == {0: "machinery", 1: "machinery"}
    assert r.covered_fraction == pytest.approx(10 / 12, abs=1e-6)
    assert r.min_detected_obstacle_distance_m >= p_clear() - 1e-6
    # without giving up, the old stall
    r0 = simulate(f, sc, Params(), [2], max_steps=30 * f.n_nodes, route_solution_limit=LIMIT,
                  give_up_steps=0)
    assert r0.reason == "stalled" and r0.covered_fraction < 0.1


def p_clear():
    return Params().clearance_m


def test_the_first_edge_is_a_shortest_path_toward_the_route_node():
    """A plain networkx follower: the move is the first edge of a least-weight path."""
    f = grid_field(3, 3)
    p = Params(lam=0.0)
    w = edge_weights(f, [], [], p)
    route = (30, 7, 20)
    state = FleetState.start([0], f.n_nodes)
    r = FastPlanner(f, p).step(w, f.phi(), state, routes=RoutePlan((route,)))
    G = nx.DiGraph()
    for e in range(f.n_edges):
        G.add_edge(int(f.src[e]), int(f.dst[e]), weight=float(w.c[e]))
    best = nx.dijkstra_path_length(G, 0, 30)
    m = r.moves[0]
    assert r.goals[0] == 30 and r.decisions[0].reason == Reason.ROUTE
    assert np.isclose(w.c[f.edge_index(0, m)] + nx.dijkstra_path_length(G, m, 30), best)


def _penalised(w, f, edges, extra):
    c = w.c.copy()
    for a, b in edges:
        for e in (f.edge_index(a, b), f.edge_index(b, a)):
            c[e] += extra
    return EdgeWeights(c, w.pre, w.blocked, w.danger, c.tobytes(), c - f.length_m, w.arrival_s)


def test_repair_avoids_penalised_edges_and_keeps_the_route_order():
    f = grid_field(4, 4)
    p = Params()
    phi = f.phi()
    state = FleetState.start([0], f.n_nodes)
    w0 = edge_weights(f, [], [], p)
    rp = _plan(f, w0, state, p)
    route = rp.routes[0]
    # mud on the first two legs' edges, after the plan was made
    bad = [(0, route[0]), (route[0], route[1])]
    bad = [(a, b) for a, b in bad if f.edge_index(a, b) >= 0]
    w = _penalised(w0, f, bad, 50.0)
    fp = FastPlanner(f, p)
    driven, targets = [], []
    for _ in range(400):
        if np.all(state.visited):
            break
        r = fp.step(w, phi, state, routes=rp)
        if r.moves[0] is None:
            break
        driven.append((state.positions[0], r.moves[0]))
        targets.append(r.goals[0] if r.goals[0] is not None else r.moves[0])
        state = state.after(r)
    assert np.all(state.visited)
    assert not {(a, b) for a, b in driven} & {e for ab in bad for e in (ab, ab[::-1])}
    # route order kept: the targets driven to appear in the route's order
    idx = [route.index(t) for t in targets]
    assert idx == sorted(idx)


def test_an_unsafe_route_node_is_pushed_back_reported_and_visited_later():
    f = grid_field(4, 4)
    p = Params()
    phi = f.phi()
    state = FleetState.start([0], f.n_nodes)
    w0 = edge_weights(f, [], [], p)
    rp = _plan(f, w0, state, p)
    route = rp.routes[0]
    parked_at = route[3]
    x, y = f.xy_m[parked_at]
    machine = [Obstacle(7, float(x), float(y))]
    fp = FastPlanner(f, p)
    targets, reported = [], {}
    for i in range(400):
        if np.all(state.visited):
            break
        w = edge_weights(f, machine if i < 25 else [], [], p)    # it drives away at 25
        r = fp.step(w, phi, state, routes=rp)
        reported.update(r.blocked)
        t = r.goals[0] if r.goals[0] is not None else r.moves[0]
        if t is not None and (not targets or targets[-1] != t):
            targets.append(t)
        state = state.after(r)
    assert np.all(state.visited)
    assert reported.get(parked_at) == "machinery"
    # pushed back (every node the machine made unsafe): targeted only after a later route
    # node; the others in route order
    assert parked_at in targets
    before = targets[:targets.index(parked_at)]
    assert any(route.index(t) > route.index(parked_at) for t in before)
    rest = [route.index(t) for t in targets if t not in reported]
    assert rest == sorted(rest)


PARKED = """
name = "parked"
step_s = 1.0
[[obstacles]]
id = 9
speed_mps = 0.0
points_frac = [[0.5, 0.0], [0.5, 0.0]]
detect_step = 0
"""


@pytest.mark.parametrize("mode", ["complete", "greedy"])
def test_a_parked_machine_gives_blocked_nodes_with_their_cause(mode):
    f = grid_field(4, 4)
    sc = resolve(parse_scenario(PARKED), f)
    r = simulate(f, sc, Params(mode=mode), [0, 24, 56], max_steps=600,
                 route_solution_limit=LIMIT)
    assert r.reason == "stalled" and r.covered_fraction < 1.0
    assert r.blocked and set(r.blocked.values()) == {"machinery"}
    w = edge_weights(f, sc.obstacles_at(0.0), [], Params())
    assert set(r.blocked) == set(np.flatnonzero(w.danger & ~_visited(r, f)).tolist())
    assert r.min_detected_obstacle_distance_m >= 1.0 - 1e-6


def _visited(r, f):
    v = np.zeros(f.n_nodes, dtype=bool)
    for ps in r.positions:
        v[ps] = True
    return v


def test_a_ugv_that_leaves_mid_route_leaves_its_nodes_to_the_others():
    f = grid_field(4, 4)
    sc = resolve(load_scenario("none"), f)
    full = simulate(f, sc, Params(), [0, 24, 56], route_solution_limit=LIMIT)
    r = simulate(f, sc, Params(), [0, 24, 56], route_solution_limit=LIMIT, leave={1: 6})
    assert r.reason == "covered" and r.covered_fraction == 1.0
    stay = r.positions[6][1]
    assert all(ps[1] == stay for ps in r.positions[6:]), "an inactive UGV moved"
    assert r.replans >= 2 and r.steps > full.steps


def test_no_route_yet_the_greedy_rule_serves_and_asks_for_one():
    f = grid_field(4, 4)
    p = Params()
    w = edge_weights(f, [], [], p)
    state = FleetState.start([0, 24, 56], f.n_nodes)
    r = FastPlanner(f, p).step(w, f.phi(), state)
    g = FastPlanner(f, Params(mode="greedy")).step(w, f.phi(), state)
    assert r.needs_routes and not g.needs_routes
    assert r.moves == g.moves and [d.reason for d in r.decisions] == [
        d.reason for d in g.decisions]


def test_a_ugv_joining_or_work_off_the_routes_asks_for_a_new_plan():
    f = grid_field(4, 4)
    p = Params()
    w = edge_weights(f, [], [], p)
    state = FleetState.start([0, 24, 56], f.n_nodes)
    rp = _plan(f, w, state, p)
    fp = FastPlanner(f, p)
    assert not fp.step(w, f.phi(), state, routes=rp).needs_routes
    joined = replace(rp, routes=rp.routes[:2] + ((),), active=(True, True, False))
    assert fp.step(w, f.phi(), state, routes=joined).needs_routes
    partial = replace(rp, routes=(rp.routes[0][:-3],) + rp.routes[1:])
    assert fp.step(w, f.phi(), state, routes=partial).needs_routes


def test_the_step_model_waits_for_a_moving_machine_not_a_parked_one() -> None:
    """Untimed weights (``fieldgw simulate``'s step model: no arrival times): the same rule
    from ``EdgeWeights.parked``: a node a moving machine puts in danger is staged for, one
    a standing machine does, pushed back."""
    from planner.routes import staging

    SPEED = 24.0
    DEMO = Params(v0_mps=8.0, safety_horizon_s=0.9, ugv_speed_mps=8.0)
    f = grid_field(4, 4)
    p = Params()
    x, y = (float(c) for c in f.xy_m[35])
    parked = edge_weights(f, [Obstacle(7, x, y, 0.0, 0.0)], [], p)
    assert parked.arrival_s is None and parked.parked is not None
    assert parked.danger[35] and parked.parked[35]
    assert staging(f, None, parked.danger, 20, 35, lambda g: 28, parked.parked) == (False, None)
    moving = edge_weights(f, [Obstacle(7, x, y, SPEED, 0.0)], [], p)
    assert moving.danger[35] and moving.parked is not None and not moving.parked.any()
    assert staging(f, None, moving.danger, 43, 35, lambda g: None, moving.parked) == (True,
                                                                                       None)
    # both at once: the standing machine's node is not waited for
    both = edge_weights(f, [Obstacle(7, x, y, SPEED, 0.0), Obstacle(8, x, y, 0.0, 0.0)], [], p)
    assert both.parked is not None and both.parked[35]
    assert staging(f, None, both.danger, 43, 35, lambda g: None, both.parked) == (False, None)
    # timed weights carry no such mask (their arrival times decide)
    assert edge_weights(f, [], [], DEMO).parked is None


def test_the_oracle_waits_for_a_moving_machine_as_the_fast_planner_does() -> None:
    """The step model's danger mask carries the standing machines' part of it
    (``weights.DangerMask``), so ``staging`` called with the mask alone (the oracle's route
    following) decides as with ``parked`` given (the fast planner's); a copy of the mask
    carries none (push back, the rule without it)."""
    from planner.routes import staging
    from planner.weights import DangerMask

    f = grid_field(4, 4)
    x, y = (float(c) for c in f.xy_m[35])
    for speed in (0.0, 24.0):
        w = edge_weights(f, [Obstacle(7, x, y, speed, 0.0)], [], Params())
        assert isinstance(w.danger, DangerMask) and w.danger.parked is w.parked
        for here in (43, 20):
            assert (staging(f, None, w.danger, here, 35, lambda g: 28)
                    == staging(f, None, w.danger, here, 35, lambda g: 28, w.parked))
        assert staging(f, None, w.danger.copy(), 43, 35, lambda g: None) == (False, None)
    assert staging(f, None, w.danger, 43, 35, lambda g: None) == (True, None)


def test_a_replan_keeps_the_plan_being_followed_unless_clearly_better() -> None:
    """``previous``: what is left of the plan being followed is kept when it costs at most
    ``1 + _KEEP_MARGIN`` times the new plan (joint cost: sum + span), so re-plans do not move
    work between UGVs for a small gain; a much dearer one is replaced."""
    import planner.routes as routes_mod
    from planner.routes import route_cost

    f = grid_field(4, 4)
    p = Params()
    starts = default_starts(f, 3)
    w = edge_weights(f, [], [], p)
    state = FleetState.start(starts, f.n_nodes)
    new = _plan(f, w, state, p)
    r = [list(x) for x in new.routes]
    k = max(range(3), key=lambda i: len(r[i]))
    r[k][-2], r[k][-1] = r[k][-1], r[k][-2]          # a little dearer: the last two swapped
    near = RoutePlan(tuple(tuple(x) for x in r), "nodes", new.starts, new.active)
    c_new = [route_cost(f, w.c, starts[i], new.routes[i]) for i in range(3)]
    c_near = [route_cost(f, w.c, starts[i], near.routes[i]) for i in range(3)]
    assert routes_mod._objective(c_near) <= (1 + routes_mod._KEEP_MARGIN) * routes_mod._objective(
        c_new)
    assert _plan(f, w, state, p, previous=near).routes == near.routes
    one = RoutePlan((tuple(v for x in new.routes for v in x), (), ()), "nodes", new.starts,
                    new.active)                       # one UGV does it all: far dearer
    assert _plan(f, w, state, p, previous=one).routes == new.routes


def test_a_ugv_waits_for_a_machine_to_cross_its_way_rather_than_drive_round_it() -> None:
    """Seen on the SITL demo (speed factor 5, recorded step 258): a UGV on node 45, its next
    route node 29 across the tractor's lane (one node, 37, between them), was sent 10 m to
    node 44 to cross the lane behind the tractor coming toward 37, and from 44 back to 45
    when the tractor bounced toward 44's crossing: to and fro for 50 s, the mission timed
    out at 80 %. It now waits on 45 (reported blocked by the machinery), fast planner and
    oracle alike, and crosses once the machine is by; a parked machine on 37 is driven
    round, and so is one that would not make the way a long detour. The same on node 26 with
    node 49 across the lane (seen in a later run: to and fro between 26 and 27)."""
    f = grid_field(4, 4)
    p = Params(v0_mps=5.0, ugv_speed_mps=5.0, safety_horizon_s=2.0, mode="complete")
    rp = RoutePlan(((29, 54, 53), (), ()))
    state = FleetState.start([45, 26, 16], f.n_nodes)

    def step(obstacles):
        w = edge_weights(f, obstacles, [], p)
        fast = FastPlanner(f, p).step(w, f.phi(), state, plan=[0], routes=rp)
        slow = oracle_step(f, w, f.phi(), state, p, plan=[0], routes=rp)
        assert fast.moves[0] == slow.moves[0], (fast.moves, slow.moves)
        assert fast.decisions[0].reason == slow.decisions[0].reason
        return fast, w

    coming = [Obstacle(101, -8.2, -0.5, 15.0, 0.0)]       # toward 37, 1.2 s off
    r, w = step(coming)
    assert w.blocked[f.edge_index(45, 37)] or w.danger[37]
    assert r.moves[0] is None and r.decisions[0].reason == Reason.BLOCKED
    assert r.blocked.get(29) == "machinery"
    # the machine is by, on its way to the lane's far end: straight across
    r, _ = step([Obstacle(101, 0.0, -0.5, -15.0, 0.0)])
    assert r.moves[0] == 37 and r.decisions[0].reason == Reason.ROUTE
    # a parked machine between 37 and 38 never passes: round it (the detour by 44)
    r, _ = step([Obstacle(101, 11.0, -0.5, 0.0, 0.0)])
    assert r.moves[0] == 44 and r.decisions[0].reason == Reason.ROUTE
    # from 44 (recorded step 272), the machine past 37 toward 36: by 45 and 37 is no long
    # detour, and is taken
    state = FleetState.start([44, 26, 16], f.n_nodes)
    r, _ = step([Obstacle(101, 8.7, -0.5, -15.0, 0.0)])
    assert r.moves[0] == 45 and r.decisions[0].reason == Reason.ROUTE
    # recorded step 239 of another run: on node 26, its next node 49 across the lane, the
    # tractor coming toward 26's crossing (34): it was sent 10 m along the line to 27 (a 25 m
    # way round for a 4 m leg) and back from there when the tractor turned; now it waits
    rp = RoutePlan(((49, 48), (), ()))
    state = FleetState.start([26, 7, 16], f.n_nodes)
    r, _ = step([Obstacle(101, -2.5, -0.5, -15.0, 0.0)])
    assert r.moves[0] is None and r.decisions[0].reason == Reason.BLOCKED
    assert r.blocked.get(49) == "machinery"


def test_a_ugv_that_has_finished_beside_a_machine_s_way_parks_off_it() -> None:
    """Seen on the SITL mixed-fleet demo: a PX4 rover finished its route on node 24, 1 m
    from the tractor's lane where the tractor turns, and stood there (0.15-0.2 m off its
    node toward the lane, as PX4 settles) for the rest of the mission, 0.78-0.84 m from the
    tractor each time it turned. A UGV with nothing left on its route nearer than 1.5 x the
    clearance to a machine's way now drives to the neighbour farthest from it (node
    16, 3 m off), fast planner and oracle alike, as it does from a machine standing on the
    lane beside it; with the machine far, or none, it stays, and the step model (its UGVs
    stand exactly on their nodes) does not park."""
    from planner.safety import PARK_CLEAR_FACTOR

    f = grid_field(4, 4)
    p = Params(v0_mps=5.0, ugv_speed_mps=5.0, safety_horizon_s=2.0, mode="complete")
    rp = RoutePlan(((), (29, 30), ()))
    state = FleetState.start([24, 26, 54], f.n_nodes)

    def step(obstacles):
        w = edge_weights(f, obstacles, [], p)
        fast = FastPlanner(f, p).step(w, f.phi(), state, plan=[0, 1, 2], routes=rp)
        slow = oracle_step(f, w, f.phi(), state, p, plan=[0, 1, 2], routes=rp)
        assert fast.moves == slow.moves
        assert [d.reason for d in fast.decisions] == [d.reason for d in slow.decisions]
        return fast

    assert PARK_CLEAR_FACTOR * p.clearance_m > 1.0       # node 24 is 1 m from the lane
    r = step([Obstacle(101, -12.0, -0.5, -15.0, 0.0)])   # toward the lane's end by 24
    assert r.moves[0] == 16 and r.decisions[0].reason == Reason.YIELD
    assert r.moves[2] is None          # ugv3, finished on node 54 3 m from the lane: stays
    # one standing on the lane by 24 may drive off any moment: off it too
    r = step([Obstacle(101, -12.0, -0.5, 0.0, 0.0)])
    assert r.moves[0] == 16 and r.decisions[0].reason == Reason.YIELD
    # one standing on the lane's other half is 10 m off: it stays
    r = step([Obstacle(101, 12.0, -0.5, 0.0, 0.0)])
    assert r.moves[0] is None and r.decisions[0].reason == Reason.HOLD
    # no machine: it stays
    r = step([])
    assert r.moves[0] is None and r.decisions[0].reason == Reason.HOLD
    # the step model (untimed weights: UGVs stand exactly on their nodes) does not park
    p = Params(mode="complete")
    r = step([Obstacle(101, -12.0, -0.5, -3.0, 0.0)])
    assert r.moves[0] is None and r.decisions[0].reason == Reason.HOLD
