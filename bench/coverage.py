"""Coverage bench (issue #9): adaptive ``complete`` mode against the lawnmower and a reference
route plan, static and dynamic, nodes and rows, and the planner's speed at 20k nodes.

    python bench/coverage.py [--quick] [--json OUT.json] [--budget S] [--ref-budget S]
                             [--live-ref]

Per field: metres driven, the longest UGV's metres, and steps (the mission's length: the
longest UGV's), for

- ``adaptive``: ``fieldgw simulate`` in mode ``complete`` (route plans with the production
  budget, followed step by step under every safety rule);
- ``lawnmower``: the boustrophedon baseline (:func:`planner.simulate.lawnmower`);
- ``reference`` (static nodes): the best known plan of the field, kept in
  ``bench/coverage_reference.json`` with how it was found (a long offline search of the
  planner's own multi-vehicle model: ``bench/coverage_reference.py`` makes and improves it);
  for a field the file does not hold, or with ``--live-ref``, the route planner run now with
  a longer budget (``--ref-budget``). Its legs are expanded into shortest paths on the field
  graph (metres, no obstacles).

Ratios are adaptive / reference and adaptive / lawnmower. Targets: static nodes, total
<= 1.10x and longest <= 1.05x the best known plan at every size (issue #18); rows <= 1.05x the lawnmower
on rectangular grids and below it on turned fields with gaps; dynamic (five scenarios):
100 % covered, never within clearance of detected machinery, metres <= 1.3x the static plan
of the same field; one step at 20k nodes / 10 UGVs <= 0.25 s; first plan <= 10 s.

Times are wall-clock on a shared machine (2 cores, several jobs at once): read them as
upper bounds measured under load.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from planner.fast import FastPlanner  # noqa: E402
from planner.field import Field, grid_field  # noqa: E402
from planner.fleet import FleetState  # noqa: E402
from planner.model import Params  # noqa: E402
from planner.routes import plan_routes  # noqa: E402
from planner.scenario import load_scenario, resolve  # noqa: E402
from planner.simulate import default_starts, lawnmower, simulate  # noqa: E402
from planner.weights import edge_weights  # noqa: E402

SCENARIOS = ["regular", "headon", "sudden", "mud"]


def reference(f: Field, starts: list[int], coverage: str, budget_s: float) -> dict[str, Any]:
    """The route planner with a long budget; legs expanded on the base lengths."""
    p = Params()
    w = edge_weights(f, [], [], p)
    state = FleetState.start(starts, f.n_nodes)
    t0 = time.perf_counter()
    rp = plan_routes(f, w, state, None, p, budget_s, coverage)
    wall = time.perf_counter() - t0
    A = sp.csr_matrix((f.length_m, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
    per_m, per_steps = [], []
    for k, s in enumerate(starts):
        pts = [int(s)] + list(rp.routes[k])
        if len(pts) < 2:
            per_m.append(0.0)
            per_steps.append(0)
            continue
        srcs = np.unique(pts[:-1])
        D, P = dijkstra(A, indices=srcs, return_predecessors=True)
        row = {int(v): i for i, v in enumerate(srcs)}
        m, n_e = 0.0, 0
        for a, b in zip(pts, pts[1:], strict=False):
            i = row[a]
            m += float(D[i, b])
            v = b
            while v != a:
                v = int(P[i, v])
                n_e += 1
        per_m.append(m)
        per_steps.append(n_e)
    return {"total": float(sum(per_m)), "longest": float(max(per_m)),
            "steps": int(max(per_steps)), "plan_s": wall}


def _row(name: str, ad: Any, lm: Any, ref: dict[str, Any] | None) -> dict[str, Any]:
    out = {"field": name,
           "adaptive": {"total": ad.distance_m["total"], "longest": max(ad.distance_m["per_ugv"]),
                        "steps": ad.steps, "covered": ad.covered_fraction,
                        "replans": ad.replans},
           "lawnmower": {"total": lm.distance_m["total"],
                         "longest": max(lm.distance_m["per_ugv"]), "steps": lm.steps,
                         "covered": lm.covered_fraction}}
    if ref is not None:
        out["reference"] = ref
    return out


def _fmt(r: dict[str, Any]) -> str:
    a, lm = r["adaptive"], r["lawnmower"]
    s = (f"| {r['field']} | {a['total']:.0f} / {a['longest']:.0f} / {a['steps']} "
         f"| {lm['total']:.0f} / {lm['longest']:.0f} / {lm['steps']} ")
    ref = r.get("reference")
    if ref:
        s += (f"| {ref['total']:.0f} / {ref['longest']:.0f} / {ref['steps']} "
              f"| {a['total'] / ref['total']:.3f} | {a['longest'] / ref['longest']:.3f} ")
    else:
        s += "| - | - | - "
    s += (f"| {a['total'] / lm['total']:.3f} | {a['longest'] / lm['longest']:.3f} "
          f"| {a['covered']:.0%} |")
    return s


HEAD = ("| field | adaptive m / longest m / steps | lawnmower | reference routes "
        "| total / ref | longest / ref | total / lawnmower | longest / lawnmower | covered |\n"
        "|---|---|---|---|---|---|---|---|---|")


def static_table(fields: list[tuple[str, Field, int]], coverage: str, budget: float,
                 ref_budget: float | None, live_ref: bool = False) -> list[dict[str, Any]]:
    rows = []
    for name, f, n in fields:
        starts = default_starts(f, n)
        sc = resolve(load_scenario("none"), f)
        ad = simulate(f, sc, Params(), starts, max_steps=50 * f.n_nodes, coverage=coverage,
                      route_budget_s=budget)
        lm = lawnmower(f, sc, starts, coverage=coverage)
        ref = None
        if coverage == "nodes" and not live_ref:
            ref = stored_reference(f"{name}, {n} UGVs", f, starts)
        if ref is None and ref_budget is not None:
            ref = reference(f, starts, coverage, ref_budget)
        r = _row(f"{name}, {n} UGVs", ad, lm, ref)
        rows.append(r)
        print(_fmt(r), flush=True)
    return rows


def dynamic_table(f: Field, name: str, n: int, budget: float) -> list[dict[str, Any]]:
    starts = default_starts(f, n)
    base = simulate(f, resolve(load_scenario("none"), f), Params(), starts,
                    max_steps=50 * f.n_nodes, route_budget_s=budget)
    static = base.distance_m["total"]
    out = []
    print(f"\n{name}, {n} UGVs: static plan {static:.0f} m\n"
          "| scenario | covered | metres | / static | min distance to detected machinery (m) "
          "| steps within clearance | lawnmower steps within clearance | replans |\n"
          "|---|---|---|---|---|---|---|---|")
    for scen in SCENARIOS:
        sc = resolve(load_scenario(scen), f)
        ad = simulate(f, sc, Params(), starts, max_steps=50 * f.n_nodes, route_budget_s=budget)
        lm = lawnmower(f, sc, starts)
        md = ad.min_detected_obstacle_distance_m
        r = {"scenario": scen, "covered": ad.covered_fraction, "metres": ad.distance_m["total"],
             "ratio": ad.distance_m["total"] / static, "min_detected_m": md,
             "conflicts": ad.obstacle_conflicts, "lawnmower_conflicts": lm.obstacle_conflicts,
             "replans": ad.replans}
        out.append(r)
        print(f"| {scen} | {ad.covered_fraction:.0%} | {r['metres']:.0f} | {r['ratio']:.3f} "
              f"| {'-' if md is None else f'{md:.2f}'} | {ad.obstacle_conflicts} "
              f"| {lm.obstacle_conflicts} | {ad.replans} |", flush=True)
    return out


def speed(rows: int, cols: int, n: int, budget: float, steps: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    f = grid_field(rows, cols)
    t_field = time.perf_counter() - t0
    p = Params()
    fp = FastPlanner(f, p)
    w = edge_weights(f, [], [], p)
    phi = f.phi()
    state = FleetState.start(default_starts(f, n), f.n_nodes)
    r0 = fp.step(w, phi, state)        # warm-up: seeds J (the gateway's first step)
    t0 = time.perf_counter()
    rp = plan_routes(f, w, state, r0.owner, p, budget, tg=fp.tg)
    t_plan = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        r = fp.step(w, phi, state, routes=rp)
        times.append(time.perf_counter() - t0)
        state = state.after(r)
    return {"nodes": f.n_nodes, "ugvs": n, "field_build_s": round(t_field, 2),
            "first_plan_s": round(t_plan, 2), "budget_s": budget,
            "step_s_median": round(float(np.median(times)), 4),
            "step_s_max": round(float(np.max(times)), 4)}


def _grids(quick: bool) -> list[tuple[str, Field, int]]:
    sizes = [4, 8] if quick else [4, 8, 16, 32]
    return [(f"grid {s}x{s}", grid_field(s, s), n) for s in sizes for n in (3, 10)]


def _turned(quick: bool) -> list[tuple[str, Field, int]]:
    return [(f"grid {s}x{s} at 20 deg, 15% missing",
             grid_field(s, s, angle_deg=20, missing=0.15, seed=1), n)
            for s in ([8] if quick else [8, 16]) for n in (3, 10)]


def static_fields(quick: bool) -> list[tuple[str, Field, int]]:
    """The static node fields (name, field, UGVs): the reference file's fields."""
    return _grids(quick) + _turned(quick)


def stored_reference(name: str, f: Field, starts: list[int]) -> dict[str, Any] | None:
    """The best known plan of ``name`` from bench/coverage_reference.json, re-measured on
    this field (None if the file has none for it, or it no longer fits)."""
    from coverage_reference import check_covers, load, metres

    e = load().get(name)
    if e is None or list(e["starts"]) != list(starts):
        return None
    try:
        check_covers(f, starts, e["routes"])
        m = metres(f, starts, e["routes"])
    except (ValueError, IndexError):
        return None
    A = sp.csr_matrix((f.length_m, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
    steps = 0
    for s, r in zip(starts, e["routes"], strict=True):
        pts = [int(s)] + [int(v) for v in r]
        if len(pts) > 1:
            _, P = dijkstra(A, indices=np.unique(pts[:-1]), return_predecessors=True)
            row = {int(v): i for i, v in enumerate(np.unique(pts[:-1]))}
            n_e = 0
            for a_, b_ in zip(pts, pts[1:], strict=False):
                v = b_
                while v != a_:
                    v = int(P[row[a_], v])
                    n_e += 1
            steps = max(steps, n_e)
    return {"total": float(sum(m)), "longest": float(max(m)), "steps": steps,
            "found_by": e["found_by"], "stored": True}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small fields, short budgets")
    ap.add_argument("--budget", type=float, default=None,
                    help="production route budget, s (default 2; --quick 0.5)")
    ap.add_argument("--ref-budget", type=float, default=None,
                    help="live reference route budget, s (default 20; --quick 4): fields "
                         "the reference file does not hold, or all with --live-ref")
    ap.add_argument("--live-ref", action="store_true",
                    help="static nodes: the reference is the route planner run now with "
                         "--ref-budget, not the best known plans of "
                         "bench/coverage_reference.json")
    ap.add_argument("--json", help="write every figure here")
    a = ap.parse_args()
    budget = a.budget if a.budget is not None else (0.5 if a.quick else 2.0)
    ref_b = a.ref_budget if a.ref_budget is not None else (4.0 if a.quick else 20.0)
    grids, turned = _grids(a.quick), _turned(a.quick)
    thin = [("grid 8x4 of 30x1.5 m boxes, gap 0.75, at 35 deg, 10% missing",
             grid_field(8, 4, 30, 1.5, 0.75, angle_deg=35, missing=0.1, seed=2), 3)]
    out: dict[str, Any] = {"budget_s": budget, "ref_budget_s": ref_b}
    print(f"route budget {budget:g} s, reference budget {ref_b:g} s (timings under load)\n")
    print("## Static, nodes\n" + HEAD)
    out["static_nodes"] = static_table(grids + turned, "nodes", budget, ref_b, a.live_ref)
    print("\n## Static, rows\n" + HEAD)
    out["static_rows"] = static_table(grids[:4] + turned + thin, "rows", budget, None)
    print("\n## Dynamic, nodes")
    dyn_fields = [("grid 4x4", grid_field(4, 4), 3)] + ([] if a.quick else
                                                       [("grid 8x8", grid_field(8, 8), 3)])
    out["dynamic"] = {name: dynamic_table(f, name, n, budget) for name, f, n in dyn_fields}
    print("\n## Speed")
    sp_ = speed(50, 100, 10, budget if a.quick else 2.0, 3 if a.quick else 10)
    out["speed"] = sp_
    print(f"20k nodes ({sp_['nodes']}), 10 UGVs: first plan {sp_['first_plan_s']} s "
          f"(budget {sp_['budget_s']} s; target <= 10 s), one step median "
          f"{sp_['step_s_median']} s, max {sp_['step_s_max']} s (target <= 0.25 s)")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
