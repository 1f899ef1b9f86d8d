"""Complete mode (routes) covers 100% on random fields up to 8x8 boxes with 2-10 UGVs.

The default suite runs the first five fields (every scenario once); ``pytest -m soak`` runs
all fifty."""

import numpy as np
import pytest

from planner.field import grid_field
from planner.model import Params
from planner.scenario import load_scenario, resolve
from planner.simulate import lawnmower, simulate


def _case(i):
    rng = np.random.default_rng(1000 + i)
    rows, cols = int(rng.integers(3, 9)), int(rng.integers(2, 9))
    f = grid_field(rows, cols, float(rng.choice([6.0, 10.0])), 2.0, float(rng.choice([1.0, 1.5])))
    n = int(rng.integers(2, 11))
    n = min(n, f.n_nodes // 4)
    starts = [int(s) for s in rng.choice(f.n_nodes, size=n, replace=False)]
    scen = ["none", "regular", "headon", "sudden", "mud"][i % 5]
    return f, starts, scen


@pytest.mark.timeout(600)
@pytest.mark.parametrize("cases", [pytest.param(range(5), id="five"),
                                   pytest.param(range(50), id="fifty", marks=pytest.mark.soak)])
def test_random_fields_are_fully_covered(cases):
    ratios = []
    for i in cases:
        f, starts, scen = _case(i)
        sc = resolve(load_scenario(scen), f)
        r = simulate(f, sc, Params(), starts, max_steps=20 * f.n_nodes, route_solution_limit=10)
        assert r.covered_fraction == 1.0, (i, f.name, starts, scen, r.reason)
        for step in r.positions:
            assert len(set(step)) == len(step)
        if r.min_detected_obstacle_distance_m is not None:
            assert r.min_detected_obstacle_distance_m >= 1.0 - 1e-6, (i, scen)
        if scen in ("none", "mud"):
            ratios.append(r.distance_m["total"] / lawnmower(f, sc, starts).distance_m["total"])
    assert np.median(ratios) < 1.0          # routes drive less than the lawnmower
