"""``fieldgw simulate``: the planner alone on the paper's scenarios (no network)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from gateway.cli.args import add_field_args, field_from_args
from planner.errors import InputError
from planner.model import Params
from planner.scenario import builtin_scenarios, load_scenario, resolve
from planner.simulate import default_starts, lawnmower, simulate


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "simulate", help="run the planner alone on a scenario (no network)",
        description="Run the coverage planner on a field and scenario with simulated obstacle "
                    "motion; write the result as JSON and paper-style plots.")
    add_field_args(p)
    p.add_argument("--scenario", default="regular",
                   help=f"built-in ({', '.join(builtin_scenarios())}) or a TOML file "
                        "(default regular)")
    p.add_argument("--mode", choices=["complete", "greedy", "paper"], default="complete",
                   help="complete (default: follow OR-tools route plans within the cells), "
                        "greedy (nearest goal, no routes) or paper (Algorithm 1 as written)")
    p.add_argument("--coverage", choices=["nodes", "rows"], default="nodes",
                   help="nodes (default: visit every node with phi > 0) or rows (drive one "
                        "long side of every row box)")
    p.add_argument("--route-budget", type=float, default=2.0, metavar="S",
                   help="OR-tools time budget per route plan, seconds (default 2)")
    p.add_argument("--planner", choices=["adaptive", "lawnmower"], default="adaptive",
                   help="adaptive (default) or the lawnmower baseline")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--ugvs", type=int, default=3, help="number of UGVs (default 3)")
    g.add_argument("--starts", help="start node ids, comma separated")
    p.add_argument("--max-steps", type=int, default=2000, help="step limit (default 2000)")
    p.add_argument("--json", metavar="OUT.json", help="write the result here")
    p.add_argument("--plot", metavar="OUT.png",
                   help="write the paths/cells/H figure here, and OUT_time.png beside it")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    f = field_from_args(args)
    sc = resolve(load_scenario(args.scenario), f)
    if args.starts:
        try:
            starts = [int(s) for s in args.starts.split(",") if s.strip()]
        except ValueError:
            raise InputError("--starts", "", f"{args.starts!r} is not a list of node ids") from None
        bad = [s for s in starts if not 0 <= s < f.n_nodes]
        if bad:
            raise InputError("--starts", "", f"node {bad[0]} does not exist (0..{f.n_nodes - 1})")
        if len(set(starts)) != len(starts):
            raise InputError("--starts", "", "two UGVs cannot start on one node")
    else:
        if not 1 <= args.ugvs <= f.n_nodes:
            raise InputError("--ugvs", "", f"must be 1..{f.n_nodes}")
        starts = default_starts(f, args.ugvs)
    p = Params(mode=args.mode)
    if not 1 <= args.max_steps <= 1_000_000:
        raise InputError("--max-steps", "", f"must be 1..1000000, not {args.max_steps}")
    if not (math.isfinite(args.route_budget) and 0 <= args.route_budget <= 3600):
        raise InputError("--route-budget", "", f"must be 0..3600 s, not {args.route_budget}")
    t0 = time.perf_counter()
    if args.planner == "lawnmower":
        res = lawnmower(f, sc, starts, coverage=args.coverage)
    else:
        tty = sys.stderr.isatty()

        def progress(i: int, r: Any) -> None:
            if tty and (i % 5 == 0):
                print(f"\rstep {i + 1}  H {r.H:,.1f}", end="", file=sys.stderr, flush=True)

        res = simulate(f, sc, p, starts, max_steps=args.max_steps, clock=time.perf_counter,
                       on_step=progress, coverage=args.coverage,
                       route_budget_s=args.route_budget)
        if tty:
            print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
    wall = time.perf_counter() - t0
    out = res.to_json()
    out["starts"] = starts
    out["wall_time_s"] = round(wall, 3)
    if args.json:
        Path(args.json).write_text(json.dumps(out) + "\n", encoding="utf-8")
    if args.plot:
        from gateway.recordings.plots import plot_mission, plot_time

        png = Path(args.plot)
        title = f"{res.planner} / {res.mode} / {res.scenario}: {res.covered_fraction:.0%} covered"
        plot_mission(f, res.positions, res.H, res.cells, png, title, sc.mud, res.obstacles)
        plot_time(f, res.positions, res.obstacles,
                  png.with_name(png.stem + "_time" + (png.suffix or ".png")), title)
    mo = res.min_obstacle_distance_m
    what = "rows" if args.coverage == "rows" else "nodes"
    blocked = "".join(f", node {v} blocked ({c})" for v, c in sorted(res.blocked.items()))
    print(f"{res.planner} ({res.mode}) on {res.field}, scenario {res.scenario}: {res.reason} "
          f"after {res.steps} steps, {res.covered_fraction:.1%} of {what} covered{blocked}, "
          f"{res.distance_m['total']:.0f} m driven, min distance to machinery "
          f"{'-' if mo is None else f'{mo:.2f} m'}, {wall:.2f} s")
    return 0
