"""Adaptive (complete mode) vs the lawnmower baseline on random fields: distance and safety.

    python bench/coverage.py [--fields 50]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from test_complete_random import _case  # noqa: E402

from planner.model import Params  # noqa: E402
from planner.scenario import load_scenario, resolve  # noqa: E402
from planner.simulate import lawnmower, simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fields", type=int, default=50)
    a = ap.parse_args()
    static, dyn = [], []
    for i in range(a.fields):
        f, starts, scen = _case(i)
        sc = resolve(load_scenario(scen), f)
        ad = simulate(f, sc, Params(), starts, max_steps=20 * f.n_nodes)
        lm = lawnmower(f, sc, starts)
        if scen in ("none", "mud"):
            static.append(ad.distance_m["total"] / lm.distance_m["total"])
        else:
            dyn.append((ad.obstacle_conflicts, lm.obstacle_conflicts,
                        ad.min_detected_obstacle_distance_m or np.inf,
                        lm.min_obstacle_distance_m or np.inf))
    s = np.array(static)
    print(f"static fields ({len(s)}): adaptive/lawnmower distance median {np.median(s):.3f}, "
          f"mean {s.mean():.3f}, max {s.max():.3f}")
    d = np.array(dyn)
    print(f"dynamic fields ({len(d)}): steps within 1 m of machinery: adaptive "
          f"{int(d[:, 0].sum())} (min distance to detected machinery {d[:, 2].min():.2f} m), "
          f"lawnmower {int(d[:, 1].sum())} in {int((d[:, 1] > 0).sum())} of {len(d)} fields "
          f"(min distance {d[:, 3].min():.2f} m)")


if __name__ == "__main__":
    main()
