"""``fieldgw field grid``: write a synthetic field as GeoJSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from gateway.cli.args import parse_origin, parse_pair
from planner.errors import FieldError
from planner.field import DEFAULT_ORIGIN, grid_geojson, load_field


def add_parser(sub: Any) -> None:
    p = sub.add_parser("field", help="make or check field files",
                       description="Make or check field GeoJSON files.")
    fs = p.add_subparsers(dest="field_cmd", metavar="ACTION")
    g = fs.add_parser("grid", help="write a synthetic grid field",
                      description="Write a field of R x C row boxes as GeoJSON (WGS84).")
    g.add_argument("--rows", type=int, required=True, help="box rows")
    g.add_argument("--cols", type=int, required=True, help="box columns")
    g.add_argument("--box", default="10x2", metavar="LxW", help="box size in metres (10x2)")
    g.add_argument("--gap", type=float, default=1.0, metavar="G", help="gap in metres (1)")
    g.add_argument("--origin", default=f"{DEFAULT_ORIGIN[0]},{DEFAULT_ORIGIN[1]}",
                   metavar="LAT,LON", help="centre of the field")
    g.add_argument("--angle", type=float, default=0.0, metavar="DEG",
                   help="turn the rows this many degrees counter-clockwise from east (0)")
    g.add_argument("--missing", type=float, default=0.0, metavar="FRAC",
                   help="leave out this share of the boxes at random, 0..1 (0)")
    g.add_argument("--seed", type=int, default=0, metavar="S",
                   help="random seed of --missing (0)")
    g.add_argument("-o", "--output", default="-", help="output file (default: stdout)")
    g.add_argument("--force", action="store_true", help="overwrite an existing file")
    g.set_defaults(func=_grid)
    c = fs.add_parser("check", help="load a field file and describe its graph")
    c.add_argument("file")
    c.set_defaults(func=_check)
    from gateway.cli import field_detect  # `field detect`: its own module (orthomosaics)
    field_detect.add_parser(fs)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _grid(args: argparse.Namespace) -> int:
    bl, bw = parse_pair(args.box, "--box")
    origin = parse_origin(args.origin)
    assert origin is not None
    if args.rows < 1 or args.cols < 1:
        raise FieldError("--rows/--cols", "", "must be >= 1")
    doc = grid_geojson(args.rows, args.cols, bl, bw, args.gap, origin, angle_deg=args.angle,
                       missing=args.missing, seed=args.seed)
    text = json.dumps(doc, indent=1)
    if args.output == "-":
        sys.stdout.write(text + "\n")
        return 0
    out = Path(args.output)
    if out.exists() and not args.force:
        raise FieldError(str(out), "", "exists; not overwriting it (use --force)")
    out.write_text(text + "\n", encoding="utf-8")
    n_boxes = sum(1 for ft in doc["features"] if ft["properties"].get("kind") == "row")
    print(f"wrote {out}: {n_boxes} of {args.rows}x{args.cols} boxes of {bl:g} x {bw:g} m, gap "
          f"{args.gap:g} m, rows at {args.angle:g} deg, {4 * n_boxes} nodes", file=sys.stderr)
    return 0


def _check(args: argparse.Namespace) -> int:
    f = load_field(args.file)
    print(f"{args.file}: {len(f.boxes)} rows, {f.n_nodes} nodes, {f.n_edges} edges, "
          f"{len(f.mud)} mud patches, {len(f.interests)} interest areas; origin "
          f"{f.frame.lat0_deg:.6f},{f.frame.lon0_deg:.6f}")
    return 0
