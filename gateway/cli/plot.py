"""``fieldgw plot FILE.mcap -o DIR``: the paper-style figures of a recorded mission."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from gateway.recordings.resume import planner_steps


def add_parser(sub: Any) -> None:
    p = sub.add_parser("plot", help="figures of a recorded mission",
                       description="Paths and cells on the field, H over steps, UGV and "
                                   "obstacle positions over time, from a recording.")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("-o", "--out", default=".", metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def plot_recording(path: Path, out: Path) -> list[Path]:
    """Write mission.png and mission_time.png for a recording; returns the paths."""
    from gateway.cli.replay import _mission
    from gateway.recordings.plots import plot_mission, plot_time

    steps, rec = planner_steps(path)
    f, _p = _mission(rec, path)
    positions, H, obstacles = [], [], []
    for _t, st in steps:
        inp = st["inputs"]
        positions.append(inp["positions"])
        H.append(st["H"])
        obstacles.append([[o[0], o[1], o[2]] for o in inp["obstacles"]])
    if steps:
        last = steps[-1][1]
        positions.append([m if m is not None else p for m, p in
                          zip(last["moves"], last["inputs"]["positions"], strict=True)])
    out.mkdir(parents=True, exist_ok=True)
    stem = path.stem
    a = plot_mission(f, positions, H, [], out / f"{stem}.png", f"{stem}: paths and H", (),
                     obstacles)
    b = plot_time(f, positions, obstacles, out / f"{stem}_time.png", f"{stem}: over time")
    return [a, b]


def run(args: argparse.Namespace) -> int:
    for p in plot_recording(Path(args.file), Path(args.out)):
        print(p)
    return 0
