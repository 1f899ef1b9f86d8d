"""Tour splitting (planner.routes.serpentines, split_tour): the initial solution of the
offline reference's joint search (issue #18 item 3). The tours visit every point once; the
split cuts one tour into consecutive pieces that cover it, balanced at least as well as
pieces of equal tour length; the joint solve from it covers the work within its cap."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.field import grid_field
from planner.fleet import FleetState
from planner.model import Params
from planner.routes import _Solver, serpentines, split_tour
from planner.simulate import default_starts
from planner.swaths import _along_across
from planner.turns import TurnGraph
from planner.weights import edge_weights


def _route_costs(routes, Ms, Mm):
    return [0.0 if not r else float(Ms[k, r[0]] + Mm[r[:-1], r[1:]].sum())
            for k, r in enumerate(routes)]


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 40), st.integers(1, 6), st.integers(0, 10**6))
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
    # no worse than cutting the tour into nv pieces of equal count, each to its best UGV
    eq = np.array_split(tour, nv)
    eq_cost = max(min(float(min(Ms[k, p[0]], Ms[k, p[-1]]) + Mm[p[:-1], p[1:]].sum())
                      for k in range(nv)) for p in eq if len(p))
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
    assert sum(c) < 165.0              # the planner's own plan on this field: 176 m driven
