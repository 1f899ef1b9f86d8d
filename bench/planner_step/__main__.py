"""One full planning step (all UGVs, all candidates): networkx oracle vs the fast planner.

    python bench/planner_step                    # 1k, 5k, 20k nodes x 3 and 10 UGVs
    python bench/planner_step --oracle-cap 120 --sizes 1k,5k

The oracle is measured once per case with a time cap: when a case would take longer than
``--oracle-cap`` seconds (estimated from its first UGV), the time is extrapolated from the
UGVs it did plan and marked with '~'; when it ran in full, ``same`` says whether its decisions
equal the fast planner's. "Cold" is a fresh planner's first step (the planner, with its turn
graph and landmarks, is built per field beforehand, as the gateway does); "warm" is the next
step with unchanged weights. The last column counts the searches of each (full or
multi-source, and bounded). Also prints a full-coverage run of the fast planner.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from planner.fast import FastPlanner
from planner.field import grid_field
from planner.fleet import FleetState
from planner.model import Params
from planner.oracle import oracle_step
from planner.scenario import load_scenario, resolve
from planner.simulate import default_starts, simulate
from planner.weights import edge_weights

SIZES = {"1k": (16, 16), "5k": (25, 50), "20k": (50, 100)}


def oracle_time(f, w, phi, state, p, cap_s):
    """Seconds for one oracle step (extrapolated from its first UGV past the cap), and the
    oracle's result when the whole step was run (else None)."""
    n = len(state.positions)
    t0 = time.perf_counter()
    oracle_step(f, w, phi, state, p, plan=[0])
    one = time.perf_counter() - t0
    if one * n <= cap_s:
        t0 = time.perf_counter()
        r = oracle_step(f, w, phi, state, p)
        return time.perf_counter() - t0, r
    return one * n, None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1k,5k,20k")
    ap.add_argument("--ugvs", default="3,10")
    ap.add_argument("--oracle-cap", type=float, default=90.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-run", action="store_true", help="skip the full-coverage runs")
    a = ap.parse_args()
    p = Params()
    print(f"{'field':>8} {'nodes':>6} {'UGVs':>4} | {'oracle s':>10} | {'fast cold s':>11} "
          f"{'fast warm s':>11} | {'ratio cold':>10} {'ratio warm':>10} | same  "
          f"searches cold / warm (full+multi, bounded)")
    for size in a.sizes.split(","):
        R, C = SIZES[size]
        f = grid_field(R, C)
        phi = f.phi()
        for n in (int(x) for x in a.ugvs.split(",")):
            starts = default_starts(f, n)
            state = FleetState.start(starts, f.n_nodes)
            w = edge_weights(f, [], [], p)
            colds, warms = [], []
            for _ in range(a.repeat):
                fp = FastPlanner(f, p)      # per field: turn graph and landmarks
                t0 = time.perf_counter()
                r = fp.step(w, phi, state)
                colds.append(time.perf_counter() - t0)
                st_cold = dict(fp.stats)
                # warm: the next step, weights unchanged (J reused across steps)
                s2 = state.after(r)
                t0 = time.perf_counter()
                fp.step(w, phi, s2)
                warms.append(time.perf_counter() - t0)
                st_warm = {k: v - st_cold[k] for k, v in fp.stats.items()}
            cold, warm = min(colds), min(warms)
            to, ro = oracle_time(f, w, phi, state, p, a.oracle_cap)
            mark = " " if ro is not None else "~"
            same = "-" if ro is None else ("yes" if ro.same_decisions(r) else "NO")

            def searches(st):
                return (f"{st['full_searches'] + st['multi_searches']:>3}+"
                        f"{st['bounded_searches']:<3}")

            print(f"{R}x{C:<5} {f.n_nodes:>6} {n:>4} | {mark}{to:>9.2f} | {cold:>11.4f} "
                  f"{warm:>11.4f} | {to / cold:>10.0f} {to / warm:>10.0f} | {same:<4}  "
                  f"{searches(st_cold)} / {searches(st_warm)}", flush=True)
    if a.no_run:
        return
    print()
    print("full coverage runs (fast planner, complete mode, scenario regular):")
    for size in a.sizes.split(","):
        R, C = SIZES[size]
        f = grid_field(R, C)
        for n in (int(x) for x in a.ugvs.split(",")):
            sc = resolve(load_scenario("regular"), f)
            t0 = time.perf_counter()
            res = simulate(f, sc, p, default_starts(f, n), max_steps=20 * f.n_nodes,
                           clock=time.perf_counter)
            wall = time.perf_counter() - t0
            st = np.array(res.step_time_s)
            print(f"  {f.n_nodes:>6} nodes {n:>3} UGVs: {res.steps} steps ({res.reason}, "
                  f"lower bound {(f.n_nodes - n) // n}), {wall:.1f} s, step p50 "
                  f"{np.median(st) * 1e3:.1f} ms p99 {np.percentile(st, 99) * 1e3:.1f} ms",
                  flush=True)


if __name__ == "__main__":
    main()
