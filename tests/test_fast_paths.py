"""The fast planner's bounded searches, on fields big enough that they are really bounded.

The property tests of test_planner_equivalence.py use fields of at most 64 nodes, where a
UGV's search region is most of the field. Here: fields of 150-260 nodes with up to 8 UGVs,
obstacles and mud, over several steps (entries reused across steps), in both modes; the
same with the slacks set to 0 (so entries are too weak for the next consumer and the
refresh paths run); weights below the base lengths (no geometric lower bound); and the
bounds invariant ``L <= J <= U`` of every stored entry.
"""

import numpy as np
import pytest

from planner.fast import FastPlanner
from planner.field import grid_field
from planner.fleet import FleetState
from planner.model import MudPatch, Obstacle, Params
from planner.oracle import oracle_step
from planner.weights import EdgeWeights, edge_weights


def _world(seed):
    rng = np.random.default_rng(seed)
    rows, cols = int(rng.integers(5, 9)), int(rng.integers(6, 9))
    f = grid_field(rows, cols, float(rng.choice([4.0, 10.0])), 2.0, float(rng.choice([1.0, 1.5])))
    n = int(rng.integers(3, 9))
    starts = [int(s) for s in rng.choice(f.n_nodes, size=n, replace=False)]
    lo, hi = f.xy_m.min(axis=0), f.xy_m.max(axis=0)
    obs = [Obstacle(i + 1, float(rng.uniform(lo[0], hi[0])), float(rng.uniform(lo[1], hi[1])),
                    float(rng.uniform(-3, 3)), float(rng.uniform(-3, 3)))
           for i in range(int(rng.integers(0, 3)))]
    mud = []
    for i in range(int(rng.integers(0, 3))):
        cx, cy = rng.uniform(lo[0], hi[0]), rng.uniform(lo[1], hi[1])
        r = float(rng.uniform(1, 6))
        mud.append(MudPatch(i, ((cx - r, cy - r), (cx + r, cy - r), (cx + r, cy + r),
                                (cx - r, cy + r)), float(rng.uniform(0, 3))))
    return f, starts, obs, mud


def _check_entries(fp, w):
    """Every stored entry brackets the true J."""
    exact = FastPlanner(fp.f, fp.p)
    for v, (up, low) in list(fp._J.items()):
        J = exact.j_from(w, v)
        fin = np.isfinite(J)
        assert np.all(low[fin] <= J[fin] * (1 + 1e-12) + 1e-9), v
        assert np.all(up >= J * (1 - 1e-12) - 1e-9), v


def _run(f, starts, obs, mud, p, steps, slack=None, moving=True, check=False, weights=None):
    phi = f.phi()
    fp = FastPlanner(f, p)
    if slack is not None:
        fp._slack = fp._cand_slack = slack
    state = FleetState.start(starts, f.n_nodes)
    for i in range(steps):
        t = i if moving else 0
        moved = [Obstacle(o.track_id, o.x_m + t * o.vx_mps, o.y_m + t * o.vy_mps, o.vx_mps,
                          o.vy_mps) for o in obs]
        w = edge_weights(f, moved, mud, p) if weights is None else weights
        ro = oracle_step(f, w, phi, state, p)
        rf = fp.step(w, phi, state)
        assert ro.moves == rf.moves, (i, ro, rf)
        assert ro.goals == rf.goals, i
        assert [d.reason for d in ro.decisions] == [d.reason for d in rf.decisions], i
        assert np.isclose(ro.H, rf.H, rtol=1e-9), i
        assert np.isclose(ro.H_after, rf.H_after, rtol=1e-9), i
        assert np.array_equal(ro.owner, rf.owner), i
        for a, b in zip(ro.decisions, rf.decisions, strict=True):
            assert np.isnan(a.score) == np.isnan(b.score)
            if not np.isnan(a.score):
                assert np.isclose(a.score, b.score, rtol=1e-8), (i, a, b)
        if check:
            _check_entries(fp, w)
        state = state.after(ro)
    return fp


@pytest.mark.timeout(300)
# three random worlds in the default suite, six in the soak (the oracle is plain networkx)
@pytest.mark.parametrize("seed", [0, 1, 2] + [pytest.param(s, marks=pytest.mark.soak)
                                              for s in (3, 4, 5)])
@pytest.mark.parametrize("mode", ["complete", "paper"])
def test_bounded_searches_equal_the_oracle_on_larger_fields(seed, mode):
    f, starts, obs, mud = _world(seed)
    # static weights first (entries reused across steps), then moving obstacles
    fp = _run(f, starts, obs, mud, Params(mode=mode), 4, moving=False, check=seed < 2)
    assert fp.stats["bounded_searches"] > 0
    _run(f, starts, obs, mud, Params(mode=mode), 3, moving=True)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("seed", range(4))
def test_zero_slack_runs_the_refresh_paths_and_stays_exact(seed):
    f, starts, obs, mud = _world(100 + seed)
    fp = _run(f, starts, obs, mud, Params(), 4, slack=0.0, moving=False, check=True)
    assert fp.stats["refreshes"] > 0


@pytest.mark.timeout(300)
def test_weights_below_the_base_length_drop_the_geometric_bound():
    f, starts, _obs, _mud = _world(7)
    p = Params()
    base = edge_weights(f, [], [], p)
    rng = np.random.default_rng(3)
    c = f.length_m * rng.uniform(0.3, 1.0, f.n_edges)
    c = np.maximum(c, c[f.reverse_edge])          # symmetric, like the real weights
    w = EdgeWeights(c, c.copy(), base.blocked, base.danger, b"below-base", c - f.length_m)
    fp = _run(f, starts, [], [], p, 3, weights=w, check=True)
    assert not fp._eu_ok


@pytest.mark.soak     # the default suite: the same equivalence on the smaller worlds here
@pytest.mark.timeout(300)
def test_many_ugvs_on_a_medium_field():
    f = grid_field(6, 10)
    rng = np.random.default_rng(11)
    starts = [int(s) for s in rng.choice(f.n_nodes, size=12, replace=False)]
    _run(f, starts, [Obstacle(1, 0.0, 0.0, 2.0, 0.0)], [], Params(), 3, check=True)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("seed", range(3))
def test_partial_plans_and_crossing_ugvs(seed):
    """The gateway plans only the UGVs that arrived; the others are crossing an edge."""
    f, starts, obs, mud = _world(200 + seed)
    p = Params()
    phi = f.phi()
    fp = FastPlanner(f, p)
    state = FleetState.start(starts, f.n_nodes)
    rng = np.random.default_rng(seed)
    for i in range(4):
        w = edge_weights(f, obs, mud, p)
        n = len(state.positions)
        plan = sorted(int(k) for k in rng.choice(n, size=max(1, n // 2), replace=False))
        crossing = []
        for k, v in enumerate(state.positions):
            nb = f.neighbours(v)
            crossing.append(None if k in plan or not len(nb) else (int(nb[0]), int(v)))
        st = FleetState(state.positions, state.visited, state.active, state.goals,
                        tuple(crossing))
        ro = oracle_step(f, w, phi, st, p, plan=plan)
        rf = fp.step(w, phi, st, plan=plan)
        assert ro.same_decisions(rf), (i, ro, rf)
        assert np.isclose(ro.H_after, rf.H_after, rtol=1e-9)
        state = state.after(ro)
