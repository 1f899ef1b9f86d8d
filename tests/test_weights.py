import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.field import grid_field
from planner.model import MudPatch, Obstacle, Params
from planner.weights import edge_weights, obstacle_factor

F = grid_field(4, 4)
P = Params()


def test_no_obstacle_no_mud_is_base_length():
    w = edge_weights(F, [], [], P)
    assert np.array_equal(w.c, F.length_m)
    assert not w.blocked.any() and not w.danger.any()


def test_eq1_on_the_obstacle_edge_both_ways():
    # obstacle on the middle of the top side of box 0 (edge 0 -> 1), moving east at 3 m/s
    x = (F.xy_m[0, 0] + F.xy_m[1, 0]) / 2
    o = Obstacle(1, x, F.xy_m[0, 1], 3.0, 0.0)
    w = edge_weights(F, [o], [], P)
    e01, e10 = F.edge_index(0, 1), F.edge_index(1, 0)
    Pv = 5.0 * math.exp(9.0)
    assert math.isclose(w.c[e01], 10.0 + Pv) and math.isclose(w.c[e10], 10.0 + Pv)
    assert w.blocked[e01] and w.blocked[e10]
    # Eq. 2: the next N=3 edges straight ahead: 1->2 (1 m), 2->3 (10 m), 3->4 (1 m)
    d = 10.0
    for a, b, L in [(1, 2, 1.0), (2, 3, 10.0), (3, 4, 1.0)]:
        d += L
        e = F.edge_index(a, b)
        assert math.isclose(w.c[e], L + Pv * math.exp(-d / 1.0), rel_tol=1e-12)
        assert math.isclose(w.c[F.edge_index(b, a)], w.c[e])
        assert w.blocked[e]
    # nothing further ahead, nothing behind
    assert w.c[F.edge_index(4, 5)] == 10.0
    assert w.danger[[0, 1, 2, 3, 4]].all() and not w.danger[5]


def test_eq3_mud_on_edges_through_the_patch():
    c = F.xy_m[9]
    patch = MudPatch(1, ((c[0] - 0.5, c[1] - 0.5), (c[0] + 0.5, c[1] - 0.5),
                         (c[0] + 0.5, c[1] + 0.5), (c[0] - 0.5, c[1] + 0.5)), 2.0)
    w = edge_weights(F, [], [patch], P)
    touched = np.nonzero(w.c != F.length_m)[0]
    assert set(F.src[touched]) | set(F.dst[touched]) >= {9}
    assert np.allclose(w.c[touched] - F.length_m[touched], math.exp(2.0))
    assert all(9 in (F.src[e], F.dst[e]) for e in touched)


def test_obstacle_far_from_every_edge_weighs_nothing():
    w = edge_weights(F, [Obstacle(1, 500.0, 500.0, 1.0, 0.0)], [], P)
    assert np.array_equal(w.c, F.length_m)


def test_factor_stays_finite_for_absurd_speeds():
    assert math.isfinite(obstacle_factor(1e6, P))


obstacles = st.lists(st.builds(
    Obstacle, st.integers(1, 50), st.floats(-25, 25), st.floats(-7, 7),
    st.floats(-6, 6), st.floats(-6, 6)), max_size=4)


@settings(max_examples=60, deadline=None)
@given(obstacles, obstacles)
def test_weights_never_accumulate(a, b):
    """Weights are rebuilt from c0 each step: the result depends only on this step's input."""
    w_a = edge_weights(F, a, [], P)
    edge_weights(F, b, [], P)
    again = edge_weights(F, a, [], P)
    assert np.array_equal(w_a.c, again.c)
    assert np.all(w_a.c >= F.length_m)
    assert np.array_equal(edge_weights(F, [], [], P).c, F.length_m)


def test_timed_safety_blocks_what_the_machine_reaches_first():
    # machine on node row 4 (y = -0.5) heading east at 3 m/s from the west end
    f = F
    row4 = [v for v in range(f.n_nodes) if abs(f.xy_m[v, 1] - f.xy_m[32, 1]) < 1e-9]
    o = Obstacle(1, f.xy_m[32, 0] + 0.5, f.xy_m[32, 1], 3.0, 0.0)
    base = edge_weights(f, [o], [], P)
    timed = edge_weights(f, [o], [], Params(safety_horizon_s=2.0, ugv_speed_mps=1.0))
    # never less safe than the look-ahead alone, and the weights are the same
    assert np.all(timed.blocked >= base.blocked) and np.all(timed.danger >= base.danger)
    assert np.array_equal(timed.c, base.c)
    # the far end of the row: reached after ~42 m, i.e. 14 s: safe to visit briefly
    assert not timed.danger[row4[-1]]
    # a long horizon: the machine turns round at the row's end and comes back, so the row
    # behind it is unsafe too
    # (from x = 11.0 to the east end and back to node 36 at x = 0.5 is 31.5 m: 10.5 s)
    o2 = Obstacle(1, f.xy_m[38, 0] - 0.5, f.xy_m[38, 1], 3.0, 0.0)
    long = edge_weights(f, [o2], [], Params(safety_horizon_s=10.0, ugv_speed_mps=1.0))
    short = edge_weights(f, [o2], [], Params(safety_horizon_s=5.0, ugv_speed_mps=1.0))
    assert long.danger[36] and not short.danger[36]
    assert not edge_weights(f, [o2], [], P).danger[36]
