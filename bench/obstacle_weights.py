"""Cost of the obstacles in a planning step: the one-obstacle implementation (kept as
tests/_weights_reference.py) vs the batched one in planner/weights.py.

    python bench/obstacle_weights.py                 # demo field, 1k and 5k nodes
    python bench/obstacle_weights.py --sizes demo --reps 50

For 1, 16, 64 and 256 obstacles spread over the field (a flood of tracks within the field
plus a margin, the kind ``gateway.max_tracks`` lets through), it prints the milliseconds per
call of ``edge_weights`` and of predicting every obstacle (``predict_obstacle`` one by one vs
``predict_obstacles``), old and new, with their ratio, and a planning step as the gateway runs
it (``edge_weights`` + ``FastPlanner.step`` for 3 UGVs, fresh weights each step), relative to
the same step with one obstacle; the last column is ``FastPlanner.step`` alone (new weights). The obstacles move a little between repetitions, so every
step has new weights (no cache hit). Times are the least of ``--reps`` calls. Both implementations' results are checked equal.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from planner.fast import FastPlanner  # noqa: E402
from planner.field import DEFAULT_ORIGIN, Field, grid_field  # noqa: E402
from planner.fleet import FleetState  # noqa: E402
from planner.model import Obstacle, Params  # noqa: E402
from planner.simulate import default_starts  # noqa: E402
from planner.weights import edge_weights, predict_obstacles  # noqa: E402
from tests import _weights_reference as ref  # noqa: E402

FIELDS = {"demo": (4, 4), "1k": (16, 16), "5k": (25, 50)}
COUNTS = (1, 16, 64, 256)


def flood(f: Field, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    lo, hi = f.xy_m.min(axis=0) - 2, f.xy_m.max(axis=0) + 2
    return rng.uniform(lo, hi, (n, 2)), rng.normal(0, 1.0, (n, 2))


def at(xy: np.ndarray, v: np.ndarray, t_s: float) -> list[Obstacle]:
    p = xy + v * t_s
    return [Obstacle(i, float(p[i, 0]), float(p[i, 1]), float(v[i, 0]), float(v[i, 1]))
            for i in range(len(xy))]


def best_ms(fn, reps: int) -> float:  # type: ignore[no-untyped-def]
    """The least milliseconds of ``reps`` calls (the machine is shared: the least is the
    figure least disturbed by other processes)."""
    ts = []
    for r in range(reps):
        t0 = time.perf_counter()
        fn(r)
        ts.append(time.perf_counter() - t0)
    return 1e3 * min(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="demo,1k,5k")
    ap.add_argument("--reps", type=int, default=20)
    args = ap.parse_args()
    # the gateway's parameters: safety horizon 2 half turns + 2 periods, UGVs at 1 m/s
    p = Params(safety_horizon_s=5.0, ugv_speed_mps=1.0)
    print(f"{'field':>6} {'obst':>5} | {'edge_weights ms':>22} | {'predict all ms':>22} |"
          f" {'step ms (ew+FastPlanner)':>26} | {'FastPl.':>6}")
    print(f"{'':>6} {'':>5} | {'old':>6} {'new':>6} {'ratio':>8} | {'old':>6} {'new':>6}"
          f" {'ratio':>8} | {'old':>7} {'new':>6} {'new/1obst':>10} | {'ms':>6}")
    for name in args.sizes.split(","):
        rows, cols = FIELDS[name]
        f = grid_field(rows, cols, 10, 2, 1, DEFAULT_ORIGIN)
        mud = np.zeros(f.n_edges)
        fp = FastPlanner(f, p)
        phi = f.phi()
        state = FleetState.start(default_starts(f, 3), f.n_nodes)
        edge_weights(f, at(*flood(f, 4, 0), 0.0), mud, p)        # build the field's tables
        base_new = None
        for n in COUNTS:
            reps = args.reps if n <= 64 else max(3, args.reps // 4)
            row = case(f, fp, phi, state, mud, p, n, reps)
            if base_new is None:
                base_new = row[-2]
            ew_old, ew_new, pr_old, pr_new, st_old, st_new, fp_ms = row
            print(f"{name:>6} {n:>5} | {ew_old:6.2f} {ew_new:6.2f} {ew_old / ew_new:7.1f}x |"
                  f" {pr_old:6.2f} {pr_new:6.2f} {pr_old / pr_new:7.1f}x |"
                  f" {st_old:7.2f} {st_new:6.2f} {st_new / base_new:9.2f}x | {fp_ms:6.2f}",
                  flush=True)


def case(f: Field, fp: FastPlanner, phi: np.ndarray, state: FleetState, mud: np.ndarray,
         p: Params, n: int, reps: int) -> tuple[float, ...]:
    """Milliseconds of (edge_weights old, new, predict old, new, step old, new, and
    FastPlanner.step alone)."""
    xy, v = flood(f, n, n)
    dt = np.full(n, 0.7)
    for r in range(3):                                    # equal results
        obs = at(xy, v, 0.1 * r)
        a, b = edge_weights(f, obs, mud, p), ref.edge_weights(f, obs, mud, p)
        assert a.key == b.key and np.array_equal(a.danger, b.danger)
        assert np.array_equal(a.blocked, b.blocked)
        assert predict_obstacles(f, obs, dt, p) == [ref.predict_obstacle(f, o, 0.7, p)
                                                     for o in obs]
    obs = at(xy, v, 0.0)
    ws = [edge_weights(f, at(xy, v, 0.1 * r + 0.05), mud, p) for r in range(reps)]

    def step(r: int, ew=ref.edge_weights) -> None:  # type: ignore[no-untyped-def]
        fp.step(ew(f, at(xy, v, 0.1 * r + 0.05), mud, p), phi, state)

    return (best_ms(lambda r: ref.edge_weights(f, at(xy, v, 0.1 * r), mud, p), reps),
            best_ms(lambda r: edge_weights(f, at(xy, v, 0.1 * r), mud, p), reps),
            best_ms(lambda r: [ref.predict_obstacle(f, o, 0.7, p) for o in obs], reps),
            best_ms(lambda r: predict_obstacles(f, obs, dt, p), reps),
            best_ms(step, reps),
            best_ms(lambda r: step(r, edge_weights), reps),
            best_ms(lambda r: fp.step(ws[r], phi, state), reps))


if __name__ == "__main__":
    main()
