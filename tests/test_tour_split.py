"""Tour splitting (planner.routes.serpentines, split_tour): the initial solution of the
offline reference's joint search (issue #18 item 3). The tours visit every point once; the
split cuts one tour into consecutive pieces that cover it, balanced at least as well as
pieces of equal tour length; the joint solve from it covers the work within its cap."""

import itertools

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from planner.field import grid_field
from planner.fleet import FleetState
from planner.model import Params
from planner.routes import _Solver, plan_routes, serpentines, split_tour
from planner.simulate import default_starts
from planner.swaths import _along_across
from planner.turns import TurnGraph
from planner.weights import edge_weights


def _route_costs(routes, Ms, Mm):
    return [0.0 if not r else float(Ms[k, r[0]] + Mm[r[:-1], r[1:]].sum())
            for k, r in enumerate(routes)]


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 40), st.integers(1, 6), st.integers(0, 10**6))
# found by .ci/run's random run: items 0 and 2 apart on the tour, both nearest one UGV (the
# bound once let that UGV take two pieces)
@example(m=3, nv=4, seed=262144)
def test_split_covers_the_tour_in_consecutive_pieces_and_balances(m, nv, seed):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 50, size=(m, 2))
    Mm = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    starts = rng.uniform(0, 50, size=(nv, 2))
    Ms = np.hypot(*(starts[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    tour = rng.permutation(m)
    routes = split_tour(tour, Ms, Mm)
    assert sorted(v for r in routes for v in r) == list(range(m))
    pos = {int(v): i for i, v in enumerate(tour)}
    for r in routes:
        idx = sorted(pos[v] for v in r)
        assert idx == list(range(idx[0], idx[0] + len(idx))) if r else True
    # no worse than cutting the tour into nv pieces of equal count, one UGV each (the best
    # such assignment: a UGV drives one piece, as in the split)
    eq = np.array_split(tour, nv)

    def piece_cost(k: int, p: np.ndarray) -> float:
        if not len(p):
            return 0.0
        return float(min(Ms[k, p[0]], Ms[k, p[-1]]) + Mm[p[:-1], p[1:]].sum())
    eq_cost = min(max(piece_cost(k, p) for k, p in zip(perm, eq, strict=True))
                  for perm in itertools.permutations(range(nv)))
    assert max(_route_costs(routes, Ms, Mm)) <= eq_cost * (nv if nv > 1 else 1) + 1e-6


def test_serpentines_visit_every_node_once_and_the_ladder_is_shortest_on_a_grid():
    f = grid_field(4, 4)
    along, across = _along_across(f)
    tours = serpentines(along, across)
    for t in tours:
        assert sorted(t.tolist()) == list(range(f.n_nodes))
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra
    A = sp.csr_matrix((f.length_m, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
    D = dijkstra(A)
    cost = [float(D[t[:-1], t[1:]].sum()) for t in tours]
    # columns 79 m, the ladder over the gaps' two sides 69 m, rows 347 m
    assert min(cost) == cost[1] < cost[0] < cost[2]


def test_the_joint_solve_from_a_tour_split_covers_the_work_and_is_shorter():
    f = grid_field(4, 4)
    n = 3
    p = Params()
    starts = default_starts(f, n)
    w = edge_weights(f, [], [], p)
    tg = TurnGraph(f, p.turn_deg)
    data = tg.data(w.c, p.lam)
    from scipy.sparse.csgraph import dijkstra
    d = dijkstra(tg.matrix(data), directed=True, indices=np.asarray(tg.start_state(np.array(starts))))
    Jk = np.atleast_2d(tg.node_min(d))
    Jk[np.arange(n), starts] = 0.0
    state = FleetState.start(starts, f.n_nodes)
    items = [int(v) for v in np.flatnonzero((f.phi() > 0) & ~state.visited)]
    solver = _Solver(f, tg, data, w.c, p, 8)
    r, c = solver.joint(starts, Jk, [()] * n, [1e18] * n, "nodes", items, 0.0, tour_split=True)
    assert sorted(v for x in r for v in x) == items
    # the planner's own plan on this field without the split: 176 m driven; the least
    # total under the cap alone 146 m as 72 + 71 + 3 m (the mission capped: below)
    assert sum(c) < 176.0 and max(c) <= 62.0, c


def _metres(f, starts, routes):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    A = sp.csr_matrix((f.length_m, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
    D = dijkstra(A)
    return [float(sum(D[a, b] for a, b in zip([s, *r], r, strict=False))) if r else 0.0
            for s, r in zip(starts, routes, strict=True)]


@pytest.mark.parametrize(("starts", "least"), [((0, 15), 19.0), ((0, 1), 20.0), ((0, 8), 26.0)])
def test_no_route_much_shorter_when_that_makes_the_mission_longer(starts, least):
    """The 2x2 field with two UGVs (the end-to-end rig's field): the least total under the
    old cap alone (1.2x the most balanced tour split's longest) gave 24 m + 5 m against
    19 m + 19 m (the mission 1.26x as long). Now the longest route is within 1.10x of the
    least longest route (``least``: OR-tools 3 s with a span cost of 1000 per metre), and
    no route under 0.4x the longest."""
    f = grid_field(2, 2)
    p = Params()
    w = edge_weights(f, [], [], p)
    state = FleetState.start(list(starts), f.n_nodes)
    rp = plan_routes(f, w, state, None, p, 0.0, solution_limit=100)
    m = _metres(f, starts, rp.routes)
    assert sorted(v for r in rp.routes for v in r) == [v for v in range(16)
                                                        if v not in starts]
    assert max(m) <= 1.10 * least + 1e-6, m
    assert min(m) >= 0.4 * max(m), m


def test_the_mission_caps_the_joint_solve_on_4x4_with_3_ugvs():
    """4x4 with 3 UGVs from the default starts: the least total under the old cap drove
    146 m as 72 + 71 + 3 m (the mission 1.29x the balanced 56 m). Now each metre a route
    drives above 1.05x the mission costs extra: every UGV has work, the longest route within
    1.2x of the mission, and fewer metres than the plan without the tour split (176 m; the
    bench's 2 s plan: 158 m, 1.10x the best known 143 m)."""
    f = grid_field(4, 4)
    n = 3
    p = Params()
    starts = default_starts(f, n)
    w = edge_weights(f, [], [], p)
    state = FleetState.start(starts, f.n_nodes)
    rp = plan_routes(f, w, state, None, p, 0.0, solution_limit=100)
    m = _metres(f, starts, rp.routes)
    assert max(m) <= 1.2 * 56.0 and min(m) >= 0.4 * max(m), m
    assert sum(m) < 176.0, m


def test_far_legs_of_the_joint_problem_see_the_detours():
    """A leg beyond the searched reach: the straight-line estimate (x sqrt 2 + reach) stood
    for 27 m where the UGV drives 47 m on a turned field with missing boxes, and the joint
    solve took such legs (its planned 532 m route drove 637 m). With ``exact`` the estimate
    is a search on the field graph: never below the metres of the leg, and at least the
    reach (what the bounded search already knows)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    f = grid_field(16, 16, angle_deg=20, missing=0.15, seed=1)
    p = Params()
    w = edge_weights(f, [], [], p)
    tg = TurnGraph(f, p.turn_deg)
    solver = _Solver(f, tg, tg.data(w.c, p.lam), w.c, p, None)
    nodes = np.arange(0, f.n_nodes, 4)
    Jb = solver._j_block(nodes, nodes)
    far = ~np.isfinite(Jb)
    assert far.any()
    A = sp.csr_matrix((f.length_m, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
    D = dijkstra(A, indices=nodes)[:, nodes]
    old = solver._fill(Jb, nodes, nodes)
    new = solver._fill(Jb, nodes, nodes, exact=True)
    assert (old[far] < D[far] - 1e-6).any()           # the straight line misses detours
    assert (new[far] >= D[far] - 1e-6).all()
    assert (new[far] >= solver.reach_m - 1e-9).all()
    assert np.array_equal(new[~far], Jb[~far])


def test_above_the_joint_limit_the_plan_is_the_tour_split_when_cheaper(monkeypatch):
    """A field above the joint limit (here the limit lowered to 10 items) gets the tour
    split without a search (its legs along the tour only, ``_Solver.tour_legs``): every
    node on a route, and fewer metres than the cells' routes without it, the longest
    route at most 1.2x theirs."""
    import planner.routes as routes_mod
    from planner.routes import plan_routes, route_cost

    f = grid_field(6, 6)
    n = 4
    p = Params()
    starts = default_starts(f, n)
    w = edge_weights(f, [], [], p)
    state = FleetState.start(starts, f.n_nodes)
    monkeypatch.setattr(routes_mod, "_JOINT_MAX", 10)
    todo = sorted(int(v) for v in np.flatnonzero((f.phi() > 0) & ~state.visited))

    def plan(split):
        monkeypatch.setattr(routes_mod, "_TOUR_SPLIT", split)
        rp = plan_routes(f, w, state, None, p, 0.0, solution_limit=5)
        assert sorted(v for r in rp.routes for v in r) == todo
        return [route_cost(f, w.c, starts[k], rp.routes[k]) for k in range(n)]

    cells, split = plan(False), plan(True)
    assert sum(split) < 0.95 * sum(cells), (sum(split), sum(cells))  # 365 against 405 m
    assert max(split) <= (1 + routes_mod._CAP_SLACK) * max(cells) + 1e-6


def test_tour_legs_are_the_matrix_legs_on_a_grid():
    f = grid_field(4, 4)
    p = Params()
    w = edge_weights(f, [], [], p)
    tg = TurnGraph(f, p.turn_deg)
    solver = _Solver(f, tg, tg.data(w.c, p.lam), w.c, p, None)
    nodes = np.arange(f.n_nodes)
    J = solver._fill(solver._j_block(nodes, nodes), nodes, nodes)
    along, across = _along_across(f)
    for t in serpentines(along, across):
        fw, bw = solver.tour_legs(t)
        assert np.allclose(fw, J[t[:-1], t[1:]]) and np.allclose(bw, J[t[1:], t[:-1]])


@pytest.mark.timeout(300)
@pytest.mark.parametrize("seed", [0] + [pytest.param(s, marks=pytest.mark.soak) for s in (1, 2)])
def test_long_route_legs_from_the_goal_cache_equal_the_oracle(seed, monkeypatch):
    """Route following with every leg answered from the per-goal reverse search
    (``FastPlanner._cached_hop``, there for the long legs to the start of a tour split's
    piece): ``_FULL_SHARE`` 0 sends each hop there first. Many UGVs (their nodes are each
    other's reserved nodes, so cached least paths are often closed to one of them),
    machinery and mud; the same moves, targets and reasons as the oracle, and the cache
    answers most legs."""
    import planner.fast as fast_mod
    from planner.fast import FastPlanner
    from planner.model import Obstacle
    from planner.oracle import oracle_step
    from tests.test_fast_paths import _world

    monkeypatch.setattr(fast_mod, "_FULL_SHARE", 0.0)
    f, starts, obs, mud = _world(300 + seed)
    rng = np.random.default_rng(seed)
    extra = [int(s) for s in rng.choice(np.setdiff1d(np.arange(f.n_nodes), starts), size=4,
                                        replace=False)]
    starts = starts + extra
    p = Params()
    phi = f.phi()
    fp = FastPlanner(f, p)
    answered = 0
    orig = FastPlanner._cached_hop

    def counted(self, *a):
        nonlocal answered
        u = orig(self, *a)
        answered += u is not None
        return u

    monkeypatch.setattr(FastPlanner, "_cached_hop", counted)
    state = FleetState.start(starts, f.n_nodes)
    w = edge_weights(f, [], mud, p)
    rp = plan_routes(f, w, state, None, p, 0.0, solution_limit=5, tg=fp.tg)
    for i in range(8):
        t = max(i - 3, 0)           # static weights first (the cache reused), then machinery
        moved = [Obstacle(o.track_id, o.x_m + t * o.vx_mps, o.y_m + t * o.vy_mps, o.vx_mps,
                          o.vy_mps) for o in obs] if i >= 3 else []
        w = edge_weights(f, moved, mud, p)
        ro = oracle_step(f, w, phi, state, p, routes=rp)
        rf = fp.step(w, phi, state, routes=rp)
        assert ro.moves == rf.moves, (i, ro.moves, rf.moves)
        assert ro.goals == rf.goals, i
        assert [d.reason for d in ro.decisions] == [d.reason for d in rf.decisions], i
        state = state.after(ro)
    assert answered > 10, answered
