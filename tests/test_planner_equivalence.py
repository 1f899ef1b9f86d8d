"""The fast planner makes the oracle's decisions: J, partition, H and moves."""

import networkx as nx
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.fast import FastPlanner
from planner.field import grid_field
from planner.fleet import FleetState
from planner.model import MudPatch, Obstacle, Params
from planner.oracle import _SRC, j_from, oracle_step, turn_graph
from planner.weights import edge_weights


@st.composite
def worlds(draw):
    rows, cols = draw(st.integers(1, 4)), draw(st.integers(1, 4))
    f = grid_field(rows, cols, draw(st.sampled_from([4.0, 10.0])), draw(st.sampled_from([1.5, 2.0])),
                   draw(st.sampled_from([1.0, 1.3])))
    n = draw(st.integers(1, min(5, f.n_nodes - 1)))
    starts = draw(st.lists(st.integers(0, f.n_nodes - 1), min_size=n, max_size=n, unique=True))
    lo, hi = f.xy_m.min(axis=0), f.xy_m.max(axis=0)
    obs = draw(st.lists(st.builds(
        Obstacle, st.integers(1, 9), st.floats(lo[0], hi[0]), st.floats(lo[1], hi[1]),
        st.floats(-4, 4), st.floats(-4, 4)), max_size=2))
    mud = []
    for i in range(draw(st.integers(0, 2))):
        cx, cy = draw(st.floats(lo[0], hi[0])), draw(st.floats(lo[1], hi[1]))
        r = draw(st.floats(0.5, 4))
        mud.append(MudPatch(i, ((cx - r, cy - r), (cx + r, cy - r), (cx + r, cy + r),
                                (cx - r, cy + r)), draw(st.floats(0, 3))))
    mode = draw(st.sampled_from(["paper", "complete", "greedy"]))
    horizon = draw(st.sampled_from([0.0, 0.0, 1.0, 4.0]))
    ugv_speed = draw(st.sampled_from([0.0, 1.0, 6.0]))
    return f, starts, obs, mud, Params(mode=mode, safety_horizon_s=horizon,
                                       ugv_speed_mps=ugv_speed)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds(), st.integers(1, 6))
def test_fast_equals_oracle_over_steps(world, n_steps):
    f, starts, obs, mud, p = world
    phi = f.phi()
    fp = FastPlanner(f, p)
    state = FleetState.start(starts, f.n_nodes)
    for i in range(n_steps):
        moved = [Obstacle(o.track_id, o.x_m + i * o.vx_mps, o.y_m + i * o.vy_mps, o.vx_mps,
                          o.vy_mps) for o in obs]
        w = edge_weights(f, moved, mud, p)
        ro = oracle_step(f, w, phi, state, p)
        rf = fp.step(w, phi, state)
        assert ro.moves == rf.moves, (i, ro, rf)
        assert ro.goals == rf.goals
        assert [d.reason for d in ro.decisions] == [d.reason for d in rf.decisions]
        assert np.isclose(ro.H, rf.H, rtol=1e-9) and np.isclose(ro.H_after, rf.H_after, rtol=1e-9)
        assert np.array_equal(ro.owner, rf.owner)
        state = state.after(ro)


@settings(max_examples=30, deadline=None)
@given(worlds())
def test_J_matches_and_equals_the_cost_of_its_path(world):
    f, starts, obs, mud, p = world
    w = edge_weights(f, obs, mud, p)
    T = turn_graph(f, w.c, p)
    fp = FastPlanner(f, p)
    s = starts[0]
    J = j_from(f, T, s)
    assert np.allclose(fp.j_from(w, s), J, rtol=1e-12)
    paths = nx.single_source_dijkstra_path(T, (_SRC, s), weight="weight")
    for v in range(f.n_nodes):
        if v == s:
            assert J[v] == 0
            continue
        best = min((st_ for st_ in paths if st_[0] != _SRC and st_[1] == v),
                   key=lambda st_: nx.path_weight(T, paths[st_], "weight"))
        nodes = [s] + [x[1] for x in paths[best][1:]]
        cost = 0.0
        for i in range(1, len(nodes)):
            cost += w.c[f.edge_index(nodes[i - 1], nodes[i])]
            if i >= 2:
                a, b, c = f.xy_m[nodes[i - 2]], f.xy_m[nodes[i - 1]], f.xy_m[nodes[i]]
                d1, d2 = b - a, c - b
                if d1 @ d2 <= 1e-9 * np.hypot(*d1) * np.hypot(*d2):
                    cost += p.lam
        assert np.isclose(cost, J[v], rtol=1e-9)
