"""Tour segments (planner.routes.tour_segments, _Solver.segment_routes): the best tour cut
into segments, shared out whole among the UGVs under a route cap: a start for the joint
search that consecutive pieces of the tour cannot give when the UGVs start spread round
the field (issue #18 item 3; docs/planner.md "Route plans")."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import planner.routes as routes_mod
from planner.field import grid_field
from planner.model import Params
from planner.routes import _Solver, tour_segments
from planner.simulate import default_starts
from planner.turns import TurnGraph
from planner.weights import edge_weights


def _points(m, nv, seed):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 50, size=(m, 2))
    Mm = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    starts = rng.uniform(0, 50, size=(nv, 2))
    Ms = np.hypot(*(starts[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    return rng, Mm, Ms


def _cost(Ms, Mm, k, r):
    return 0.0 if not r else float(Ms[k, r[0]] + Mm[r[:-1], r[1:]].sum())


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 60), st.integers(1, 50), st.integers(0, 10**6))
def test_segments_are_the_tour_cut_at_its_long_legs(m, n_pieces, seed):
    rng, Mm, _ = _points(m, 1, seed)
    tour = rng.permutation(m)
    segs = tour_segments(tour, Mm, n_pieces)
    assert all(len(g) for g in segs)
    assert np.concatenate(segs).tolist() == tour.tolist()
    assert len(segs) <= max(1, m)
    if m > 1:
        legs = Mm[tour[:-1], tour[1:]]
        long_ = legs > routes_mod._SEG_CUT * float(np.median(legs))
        at = {int(v): i for i, v in enumerate(tour)}
        for g in segs:             # no long leg inside a segment
            i0 = at[int(g[0])]
            assert not long_[i0:i0 + len(g) - 1].any()


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 40), st.integers(1, 5), st.integers(0, 10**6))
def test_segments_are_shared_out_whole_within_the_cap(m, nv, seed):
    rng, Mm, Ms = _points(m, nv, seed)
    tour = rng.permutation(m)
    segs = tour_segments(tour, Mm, 8)
    f = grid_field(1, 1)
    p = Params()
    w = edge_weights(f, [], [], p)
    tg = TurnGraph(f, p.turn_deg)
    solver = _Solver(f, tg, tg.data(w.c, p.lam), w.c, p, 50)
    one = float(Mm[tour[:-1], tour[1:]].sum()) + float(Ms.max())   # any one UGV can do it all
    for cap in (one, 0.6 * one):
        got = solver.segment_routes(segs, Ms, Mm, cap, 0.0)
        out = None if got is None else got[0]
        if out is None:
            assert cap < one
            continue
        assert sorted(v for r in out for v in r) == list(range(m))
        for k, r in enumerate(out):
            assert _cost(Ms, Mm, k, r) <= cap + 1e-3 * (len(r) + 1)
            for g in segs:          # a segment is driven whole, one way or the other
                if int(g[0]) in r:
                    i = r.index(int(g[0]))
                    fwd = r[i:i + len(g)] == [int(x) for x in g]
                    bwd = r[max(i - len(g) + 1, 0):i + 1] == [int(x) for x in g[::-1]]
                    assert fwd or bwd
    assert solver.segment_routes(segs, Ms, Mm, 1e-3, 0.0) is None     # no room at all


def test_segments_beat_the_tour_split_with_ugvs_spread_round_the_field():
    """The bench's turned 16x16 field with missing boxes and 10 UGVs from the default starts
    (spread round the field). Consecutive pieces of one tour send UGVs across the field to
    their pieces: the cheapest split within 1.1x the most balanced one's longest route
    drives 1778 m (the 2 s first plan from it: 1716-1740 m, the best known plan 1549 m).
    Shared out as segments under the same cap, each UGV takes the bands near it.
    Deterministic (a solution limit at the segments' level, a plain descent)."""
    from scipy.sparse.csgraph import dijkstra

    from planner.routes import serpentines, split_tour
    from planner.swaths import _along_across

    f = grid_field(16, 16, angle_deg=20, missing=0.15, seed=1)
    n = 10
    p = Params()
    starts = default_starts(f, n)
    w = edge_weights(f, [], [], p)
    tg = TurnGraph(f, p.turn_deg)
    data = tg.data(w.c, p.lam)
    d = dijkstra(tg.matrix(data), directed=True,
                 indices=np.asarray(tg.start_state(np.array(starts))))
    Jk = np.atleast_2d(tg.node_min(d))
    solver = _Solver(f, tg, data, w.c, p, 100)
    nodes = np.array([v for v in range(f.n_nodes) if v not in set(starts)], dtype=np.int64)
    Mm = solver._fill(solver._j_block(nodes, nodes), nodes, nodes, exact=True)
    Ms = np.stack([solver._fill(Jk[i][nodes][None, :], np.array([starts[i]]), nodes)[0]
                   for i in range(n)])
    along, across = _along_across(f)
    tours = serpentines(along[nodes], across[nodes])
    longest = [max(_cost(Ms, Mm, k, r) for k, r in enumerate(split_tour(t, Ms, Mm)))
               for t in tours]
    t_best, lbest = tours[int(np.argmin(longest))], min(longest)
    cap = 1.1 * lbest
    split_best = min(sum(_cost(Ms, Mm, k, r) for k, r in enumerate(split_tour(t, Ms, Mm, j)))
                     for t in tours for j in range(1, n + 1)
                     if max(_cost(Ms, Mm, k, r)
                            for k, r in enumerate(split_tour(t, Ms, Mm, j))) <= cap)
    got = solver.segment_routes(tour_segments(t_best, Mm, routes_mod._SEG_COUNT), Ms, Mm,
                                cap, 0.0)
    assert got is not None
    seg = [_cost(Ms, Mm, k, r) for k, r in enumerate(got[0])]
    assert sorted(v for r in got[0] for v in r) == list(range(len(nodes)))
    assert max(seg) <= cap + 1e-3 * len(nodes)
    assert sum(seg) < 0.93 * split_best, (sum(seg), split_best)
