"""The coverage bench's reference route plans: the best known solution per static field,
found by a long offline search and kept in ``bench/coverage_reference.json``.

    python bench/coverage_reference.py [--fields SUBSTR] [--scale K] [--out FILE]

What a patient user would get from the planner's own multi-vehicle model (issue #18 item 3):
the same field graph, starts (``default_starts``), work (every node with phi > 0), leg costs
(J on the empty field: metres plus lambda per turn) and objective as the planner's joint
solve (``planner.routes._Solver.joint``). The stored entries (5b1857c, bfb7037) were found
under the objective of that time: the least total with no route above ``1 + _CAP_SLACK``
times the longest route of the most balanced split of one boustrophedon tour. Since
091ef0d's round the joint solve caps routes against the *mission* (the least longest
route known) and adds a soft cap (docs/planner.md): a new run searches that model, and
keeps the least total as before. Per field, every search below runs and the least total (expanded into shortest paths
on the base lengths, metres) is kept; a field's entry is only replaced by a better one
(``--out`` the same file, the default), so the file holds the best solution ever found:

- ``plan_routes``: the production planner with a long budget (cells, then the joint search);
- ``joint:<metaheuristic>``: the joint search alone from the cheapest tour split within the
  cap (or the planner's routes if cheaper), for each of guided local search, tabu search
  and simulated annealing (OR-tools' searches are deterministic from a start: these give
  different descents).

Budgets grow with the field (``--scale`` multiplies them): 4x4 10 s, 8x8 30 s, 16x16 60 s
per search. Fields above the planner's joint limit (32x32: 4096 nodes) get the tour split and
the planner's long-budget plan, no joint search. Run it with ``nice -n 10`` on a shared
machine; the whole file takes about 15 minutes at ``--scale 1``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse.csgraph import dijkstra

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from planner.field import Field  # noqa: E402
from planner.fleet import FleetState  # noqa: E402
from planner.model import Params  # noqa: E402
from planner.routes import _JOINT_MAX, _Solver, plan_routes  # noqa: E402
from planner.simulate import default_starts  # noqa: E402
from planner.turns import TurnGraph  # noqa: E402
from planner.weights import edge_weights  # noqa: E402

HERE = Path(__file__).resolve().parent
DEFAULT = HERE / "coverage_reference.json"
METAHEURISTICS = ("GUIDED_LOCAL_SEARCH", "TABU_SEARCH", "SIMULATED_ANNEALING")


def metres(f: Field, starts: list[int], routes: list[list[int]] | tuple[tuple[int, ...], ...]
           ) -> list[float]:
    """Each route's metres: shortest paths on the base lengths from its start through it."""
    import scipy.sparse as sp

    A = sp.csr_matrix((f.length_m, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
    out = []
    for s, r in zip(starts, routes, strict=True):
        pts = [int(s)] + [int(v) for v in r]
        if len(pts) < 2:
            out.append(0.0)
            continue
        src = np.unique(pts[:-1])
        D = dijkstra(A, indices=src)
        row = {int(v): i for i, v in enumerate(src)}
        out.append(float(sum(D[row[a], b] for a, b in zip(pts, pts[1:], strict=False))))
    return out


def check_covers(f: Field, starts: list[int], routes: list[list[int]]) -> None:
    """Raise ValueError unless the routes visit every node of interest not a start."""
    todo = set(np.flatnonzero(f.phi() > 0).tolist()) - set(starts)
    seen = {int(v) for r in routes for v in r}
    if not todo <= seen:
        raise ValueError(f"routes miss {len(todo - seen)} nodes of interest")


def _budget(f: Field, scale: float) -> float:
    n = f.n_nodes
    return scale * (10.0 if n <= 100 else 30.0 if n <= 400 else 60.0)


def search(name: str, f: Field, n: int, scale: float) -> dict[str, Any]:
    """Every search of the module docstring on one field; the best as a file entry."""
    p = Params()
    starts = default_starts(f, n)
    w = edge_weights(f, [], [], p)
    state = FleetState.start(starts, f.n_nodes)
    tg = TurnGraph(f, p.turn_deg)
    data = tg.data(w.c, p.lam)
    d = dijkstra(tg.matrix(data), directed=True,
                 indices=np.asarray(tg.start_state(np.asarray(starts))))
    Jk = np.atleast_2d(tg.node_min(d))
    Jk[np.arange(n), starts] = 0.0
    items = [int(v) for v in np.flatnonzero((f.phi() > 0) & ~state.visited)]
    b = _budget(f, scale)
    tried: list[dict[str, Any]] = []

    def note(how: str, routes: Any, wall: float) -> None:
        rs = [[int(v) for v in r] for r in routes]
        check_covers(f, starts, rs)
        m = metres(f, starts, rs)
        tried.append({"found_by": how, "routes": rs, "total_m": round(sum(m), 3),
                      "longest_m": round(max(m), 3), "search_s": round(wall, 1)})
        print(f"  {name}: {how}: {sum(m):.1f} m, longest {max(m):.1f} m ({wall:.0f} s)",
              flush=True)

    t0 = time.perf_counter()
    rp = plan_routes(f, w, state, None, p, b, tg=tg)
    note(f"plan_routes budget {b:g} s", rp.routes, time.perf_counter() - t0)
    solver = _Solver(f, tg, data, w.c, p, None)
    if len(items) <= _JOINT_MAX:
        base = [tuple(r) for r in rp.routes]
        base_c = [solver.chain_cost(starts[k], Jk[k], base[k], "nodes") for k in range(n)]
        for mh in METAHEURISTICS:
            t0 = time.perf_counter()
            r, _c = solver.joint(starts, Jk, base, base_c, "nodes", items, b, metaheuristic=mh,
                                 tour_split=True)
            note(f"joint {mh} {b:g} s", r, time.perf_counter() - t0)
    else:
        t0 = time.perf_counter()
        big = [1e18] * n
        r, _c = solver.joint(starts, Jk, [()] * n, big, "nodes", items, 0.0, tour_split=True)
        note("tour split (no search: above the joint limit)", r, time.perf_counter() - t0)
    best = min(tried, key=lambda e: (e["total_m"], e["longest_m"]))
    best = dict(best)
    best["starts"] = starts
    best["tried"] = [{k: v for k, v in e.items() if k != "routes"} for e in tried]
    return best


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=HERE, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def load(path: Path = DEFAULT) -> dict[str, Any]:
    """The reference file's fields (name -> entry), empty if there is none."""
    if not path.exists():
        return {}
    d: dict[str, Any] = json.loads(path.read_text(encoding="utf-8")).get("fields", {})
    return d


def main() -> None:
    from coverage import static_fields  # the bench's own field list

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fields", default="", help="only fields whose name contains this")
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every budget")
    ap.add_argument("--out", default=str(DEFAULT), help=f"the file (default {DEFAULT.name})")
    a = ap.parse_args()
    out = Path(a.out)
    doc = json.loads(out.read_text(encoding="utf-8")) if out.exists() else {}
    fields = doc.setdefault("fields", {})
    doc["about"] = ("best known route plans of bench/coverage.py's static node fields; "
                    "made by bench/coverage_reference.py (its docstring says how)")
    commit = _commit()          # the code this run loaded (HEAD may move while it runs)
    for name, f, n in static_fields(quick=False):
        key = f"{name}, {n} UGVs"
        if a.fields not in key:
            continue
        print(key, flush=True)
        e = search(key, f, n, a.scale)
        e["commit"] = commit
        e["date"] = time.strftime("%Y-%m-%d")
        old = fields.get(key)
        if old is None or e["total_m"] < old["total_m"] - 1e-6:
            fields[key] = e
            print(f"  kept: {e['total_m']:.1f} m ({e['found_by']})", flush=True)
        else:
            print(f"  the file's {old['total_m']:.1f} m stays", flush=True)
        out.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
