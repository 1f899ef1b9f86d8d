"""``fieldgw field detect ORTHO.tif -o field.geojson [--plot detect.png]``: plant-row boxes
from a georeferenced RGB orthomosaic (docs/field-detect.md)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from adapters.orthomosaic import Detection, Orthomosaic, detect_rows, open_orthomosaic
from gateway.cli.args import parse_pair
from planner.errors import FieldError, InputError
from planner.field import parse_field
from planner.row_detect import DetectOptions, rows_geojson

__all__ = ["add_parser"]

_D = DetectOptions()


def add_parser(fs: Any) -> None:
    """Add ``detect`` to the ``field`` sub-commands."""
    d = fs.add_parser(
        "detect", help="detect plant-row boxes in a drone orthomosaic (GeoTIFF)",
        description="Detect plant rows in a georeferenced RGB orthomosaic (GeoTIFF from "
                    "OpenDroneMap, Pix4D, DroneDeploy...) by vegetation segmentation, and "
                    "write them as a field GeoJSON (WGS84). Defaults suit 1-5 cm/px.")
    d.add_argument("ortho", metavar="ORTHO.tif", help="the orthomosaic (RGB or RGBA GeoTIFF)")
    d.add_argument("-o", "--output", required=True, help="field GeoJSON to write ('-': stdout)")
    d.add_argument("--plot", metavar="PNG", help="also draw the boxes over the image")
    d.add_argument("--row-width", metavar="MIN,MAX",
                   default=f"{_D.row_width_min_m:g},{_D.row_width_max_m:g}",
                   help="accepted row widths in metres (default %(default)s)")
    d.add_argument("--min-length", type=float, default=_D.min_row_length_m, metavar="M",
                   help="shortest row box in metres (default %(default)s)")
    d.add_argument("--gap", type=float, default=_D.gap_m, metavar="M",
                   help="gaps along a row longer than this split it into boxes; shorter ones "
                        "are closed (default %(default)s m)")
    d.add_argument("--weed", type=float, default=_D.weed_m, metavar="M",
                   help="green blobs shorter than this along the rows are weeds "
                        "(default %(default)s m)")
    d.add_argument("--angle", type=float, default=None, metavar="DEG",
                   help="row direction in the image, degrees clockwise from the image's "
                        "+x axis (default: estimated)")
    d.add_argument("--min-exg", type=float, default=_D.exg_floor, metavar="T",
                   help="lowest excess-green threshold (default %(default)s; the threshold "
                        "is Otsu's above it)")
    d.add_argument("--tile", type=int, default=2048, metavar="PX",
                   help="tile side in pixels (default %(default)s)")
    d.add_argument("--no-check", action="store_true",
                   help="skip building the mission graph from the boxes (a check that takes "
                        "seconds per thousand boxes)")
    d.add_argument("--force", action="store_true", help="overwrite existing output files")
    d.set_defaults(func=_detect)


class _Bar:
    """Tile progress: a rich bar on a terminal, a plain line every 10% on a pipe."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self._prog: Any = None
        self._task: Any = None
        self._last = -1

    def __call__(self, done: int, total: int) -> None:
        if self.tty:
            if self._prog is None:
                from rich.progress import (
                    BarColumn,
                    MofNCompleteColumn,
                    Progress,
                    TextColumn,
                    TimeRemainingColumn,
                )

                self._prog = Progress(TextColumn("detect"), BarColumn(), MofNCompleteColumn(),
                                      TextColumn("tiles"), TimeRemainingColumn(),
                                      transient=True)
                self._prog.start()
                self._task = self._prog.add_task("tiles", total=total)
            self._prog.update(self._task, completed=done)
            return
        step = int(10 * done / total)
        if step != self._last or done == total:
            self._last = step
            print(f"detect: tile {done}/{total} ({100 * done / total:.0f}%)", file=sys.stderr,
                  flush=True)

    def close(self) -> None:
        if self._prog is not None:
            self._prog.stop()


def _options(args: argparse.Namespace) -> DetectOptions:
    wmin, wmax = parse_pair(args.row_width, "--row-width", sep=",")
    if args.tile < 256:
        raise InputError("--tile", "", f"must be at least 256 px, not {args.tile}")
    opts = DetectOptions(row_width_min_m=wmin, row_width_max_m=wmax,
                         min_row_length_m=args.min_length, gap_m=args.gap, weed_m=args.weed,
                         exg_floor=args.min_exg, angle_deg=args.angle)
    opts.check("options")
    return opts


def _detect(args: argparse.Namespace) -> int:
    opts = _options(args)
    out = None if args.output == "-" else Path(args.output)
    for p in (out, Path(args.plot) if args.plot else None):
        if p is not None and p.exists() and not args.force:
            raise InputError(str(p), "", "exists; not overwriting it (use --force)")
    t0 = time.perf_counter()
    with open_orthomosaic(args.ortho) as ortho:
        if ortho.pixel_m > 0.1:
            print(f"fieldgw: warning: {args.ortho}: {100 * ortho.pixel_m:.0f} cm/px is coarse; "
                  "plant rows need about 1-5 cm/px", file=sys.stderr)
        bar = None if getattr(args, "quiet", False) else _Bar()
        try:
            det = detect_rows(ortho, opts, tile_px=args.tile, progress=bar)
        finally:
            if bar is not None:
                bar.close()
        meta = {"source": Path(args.ortho).name, "detector": "exg-otsu-closing",
                "pixel_m": round(det.pixel_m, 5), "row_angle_deg": round(det.angle_deg, 3),
                "exg_threshold": round(det.threshold, 4), "crs": str(ortho.crs)}
        doc = rows_geojson(det.corners_lonlat, meta)
        text = json.dumps(doc, indent=1)
        if out is None:
            sys.stdout.write(text + "\n")
        else:
            try:
                out.write_text(text + "\n", encoding="utf-8")
            except OSError as e:
                raise InputError(str(out), "", f"cannot write: {e.strerror or e}") from None
        if args.plot:
            _plot(ortho, det, Path(args.plot))
    dt = time.perf_counter() - t0
    where = "stdout" if out is None else str(out)
    if not getattr(args, "quiet", False):
        print(f"wrote {where}: {len(det.rows)} row boxes, row direction {det.angle_deg:.2f} "
              f"deg, {100 * det.pixel_m:.2f} cm/px, ExG threshold {det.threshold:.3f} "
              f"({100 * det.veg_fraction:.1f}% green), {det.tiles} tiles, {dt:.1f} s",
              file=sys.stderr)
    if args.no_check:
        return 0
    try:
        parse_field(doc, where)
    except FieldError as e:
        print(f"fieldgw: warning: the boxes do not make a usable mission graph yet: {e}; "
              "edit the file or tune --gap/--row-width/--min-length", file=sys.stderr)
    return 0


def _plot(ortho: Orthomosaic, det: Detection, path: Path) -> None:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    img, scale = ortho.read_preview(2400)
    h, w = img.shape[:2]
    dpi = 200
    fig, ax = plt.subplots(figsize=(w / dpi, h / dpi), dpi=dpi)
    ax.imshow(img, interpolation="nearest")
    polys = [c * scale for c in det.corners_px]
    # lines a third of a box wide (in figure points), so dense fields stay readable
    width_px = float(np.median([r.width_px for r in det.rows])) * scale
    lw = float(np.clip(width_px / 3 * 72 / dpi, 0.08, 0.8))
    ax.add_collection(PolyCollection(polys, facecolors="none", edgecolors="#ff2d95",
                                     linewidths=lw))
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_title(f"{Path(ortho.path).name}: {len(det.rows)} row boxes, rows at "
                 f"{det.angle_deg:.1f} deg, {100 * det.pixel_m:.1f} cm/px", fontsize=6)
    ax.set_axis_off()
    fig.tight_layout()
    try:
        fig.savefig(path)
    except OSError as e:
        raise InputError(str(path), "", f"cannot write the plot: {e.strerror or e}") from None
    finally:
        plt.close(fig)
