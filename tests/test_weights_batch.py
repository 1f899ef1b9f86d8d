"""The batched obstacle functions of planner/weights.py give exactly what the one-obstacle
implementation gave (tests/_weights_reference.py, a copy of it): same weights, same sets,
same keys, on random fields (regular, turned, with gaps, jittered like surveyed fields) and
random obstacle sets (on nodes, on edges, between them, off the field; standing or moving)."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.field import Field, grid_field
from planner.model import Obstacle, Params
from planner.weights import edge_weights, near_field, predict_obstacles, snap_edge, snap_edges
from tests import _weights_reference as ref


def _field(rows: int, cols: int, angle: float, missing: float, jitter: float, seed: int) -> Field:
    f = grid_field(rows, cols, 10.0, 2.0, 1.0, angle_deg=angle, missing=missing, seed=seed)
    if jitter:
        rng = np.random.default_rng(seed)
        xy = f.xy_m + rng.normal(0, jitter, f.xy_m.shape)
        vec = xy[f.dst] - xy[f.src]
        f = dataclasses.replace(f, xy_m=xy, length_m=np.hypot(vec[:, 0], vec[:, 1]))
    return f


def _obstacles(f: Field, rng: np.random.Generator, n: int) -> list[Obstacle]:
    lo, hi = f.xy_m.min(axis=0) - 3, f.xy_m.max(axis=0) + 3
    out = []
    for i in range(n):
        kind = rng.integers(5)
        if kind == 0:                                    # on a node
            x, y = f.xy_m[rng.integers(f.n_nodes)]
        elif kind == 1:                                  # on an edge
            e = rng.integers(f.n_edges)
            t = rng.choice([0.5, rng.uniform()])
            x, y = f.xy_m[f.src[e]] * (1 - t) + f.xy_m[f.dst[e]] * t
        else:
            x, y = rng.uniform(lo, hi)
        vk = rng.integers(4)
        if vk == 0:
            vx = vy = 0.0
        elif vk == 1:                                    # along the axes
            vx, vy = rng.choice([-1.0, 1.0, 0.0], 2) * rng.choice([0.5, 1.0, 3.0])
        elif vk == 2:
            vx, vy = rng.normal(0, 0.05, 2)              # about min_obstacle_speed_mps
        else:
            vx, vy = rng.normal(0, 2.0, 2)
        out.append(Obstacle(i, float(x), float(y), float(vx), float(vy)))
    return out


def _same(a, b) -> None:  # type: ignore[no-untyped-def]
    assert np.array_equal(a.c, b.c)
    assert np.array_equal(a.pre, b.pre)
    assert np.array_equal(a.blocked, b.blocked)
    assert np.array_equal(a.danger, b.danger)
    assert a.key == b.key
    assert np.array_equal(a.penalty, b.penalty)
    assert (a.arrival_s is None) == (b.arrival_s is None)
    if a.arrival_s is not None:
        assert np.array_equal(a.arrival_s, b.arrival_s)


params_st = st.builds(
    Params,
    n_lookahead=st.integers(1, 6),
    obstacle_snap_m=st.sampled_from([0.5, 2.0, 4.0]),
    clearance_m=st.sampled_from([0.3, 1.0, 1.5, 3.0]),
    safety_horizon_s=st.sampled_from([0.0, 2.0, 5.0, 30.0]),
    ugv_speed_mps=st.sampled_from([0.0, 0.5, 1.0]),
    d0_m=st.sampled_from([1.0, 7.5]),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rows=st.integers(1, 5), cols=st.integers(1, 5), angle=st.sampled_from([0.0, 30.0, 90.0]),
       missing=st.sampled_from([0.0, 0.2]), jitter=st.sampled_from([0.0, 0.1, 0.4]),
       seed=st.integers(0, 2**16), n=st.integers(0, 40), p=params_st)
def test_edge_weights_equal_the_reference(rows: int, cols: int, angle: float, missing: float,
                                          jitter: float, seed: int, n: int, p: Params) -> None:
    try:
        f = _field(rows, cols, angle, missing, jitter, seed)
    except Exception:       # a field with gaps that would not be connected
        return
    rng = np.random.default_rng(seed + 1)
    obs = _obstacles(f, rng, n)
    mud = rng.uniform(0, 3, f.n_edges) * (rng.uniform(size=f.n_edges) < 0.2)
    _same(edge_weights(f, obs, mud, p), ref.edge_weights(f, obs, mud, p))
    assert list(snap_edges(f, obs, p)) == [ref.snap_edge(f, o, p) for o in obs]
    assert [snap_edge(f, o, p) for o in obs] == [ref.snap_edge(f, o, p) for o in obs]
    dt = rng.choice([0.0, -1.0, 0.3, rng.uniform(0, 60)], n)
    assert predict_obstacles(f, obs, dt, p) == [ref.predict_obstacle(f, o, float(t), p)
                                                 for o, t in zip(obs, dt, strict=True)]


def test_a_flood_on_the_demo_field_equals_the_reference() -> None:
    f = grid_field(4, 4)
    p = Params(safety_horizon_s=5.0, ugv_speed_mps=1.0)
    rng = np.random.default_rng(7)
    for n in (1, 16, 64, 256):
        obs = _obstacles(f, rng, n)
        _same(edge_weights(f, obs, np.zeros(f.n_edges), p),
              ref.edge_weights(f, obs, np.zeros(f.n_edges), p))


def test_the_array_pass_for_one_and_two_obstacles(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Below ``_BATCH_FROM`` obstacles edge_weights takes the one-obstacle loop; the array
    pass gives the same there too."""
    from planner import weights

    monkeypatch.setattr(weights, "_BATCH_FROM", 0)
    rng = np.random.default_rng(3)
    for seed in range(40):
        f = _field(3, 3, [0.0, 30.0][seed % 2], 0.0, [0.0, 0.2][seed % 2], seed)
        p = Params(safety_horizon_s=[0.0, 5.0][seed % 2], ugv_speed_mps=[0.0, 1.0][seed % 3 > 0])
        for n in (1, 2):
            obs = _obstacles(f, rng, n)
            _same(edge_weights(f, obs, np.zeros(f.n_edges), p),
                  ref.edge_weights(f, obs, np.zeros(f.n_edges), p))
            dt = rng.uniform(0, 30, n)
            assert predict_obstacles(f, obs, dt, p) == [
                ref.predict_obstacle(f, o, float(t), p) for o, t in zip(obs, dt, strict=True)]


def test_no_obstacles_and_empty_inputs() -> None:
    f = grid_field(2, 2)
    p = Params(safety_horizon_s=5.0, ugv_speed_mps=1.0)
    _same(edge_weights(f, [], [], p), ref.edge_weights(f, [], [], p))
    assert len(snap_edges(f, [], p)) == 0
    assert predict_obstacles(f, [], np.zeros(0), p) == []


def test_obstacles_far_off_or_without_a_position_weigh_nothing() -> None:
    """Tracks far off the field (1e300 m made the k-d tree overflow) or at NaN/inf are left
    out before any work; those near the field give the reference's weights."""
    f = grid_field(4, 4)
    p = Params(safety_horizon_s=5.0, ugv_speed_mps=1.0)
    rng = np.random.default_rng(11)
    near = _obstacles(f, rng, 20)
    far = [Obstacle(100 + i, x, y, 1.0, 0.0) for i, (x, y) in enumerate(
        [(1e300, 0.0), (float("nan"), 0.0), (0.0, float("inf")), (-1e6, 3.0), (60.0, 0.0)])]
    mixed = near[:7] + far[:3] + near[7:] + far[3:]
    assert near_field(f, mixed, p) == near
    _same(edge_weights(f, mixed, np.zeros(f.n_edges), p),
          ref.edge_weights(f, near, np.zeros(f.n_edges), p))
    # just outside the margin, a finite obstacle changes nothing in the reference either
    edge = [Obstacle(1, float(f.xy_m[:, 0].max()) + 3.01, 0.0, -2.0, 0.0)]
    _same(ref.edge_weights(f, edge, np.zeros(f.n_edges), p), ref.edge_weights(f, [], [], p))
    assert near_field(f, edge, p) == []
    # predictions: a NaN velocity gives what the one-obstacle rule gives (NaN compares unequal)
    odd = near + far[3:] + [Obstacle(7, 0.0, 0.0, float("nan"), 0.0)] * 3
    got = predict_obstacles(f, odd, np.ones(len(odd)), p)
    assert repr(got) == repr([ref.predict_obstacle(f, o, 1.0, p) for o in odd])
