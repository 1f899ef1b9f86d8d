"""Georeferenced RGB orthomosaics (GeoTIFF, rasterio): open and validate, read windows, map
pixels to the file's CRS and to WGS84, and run the tiled row detection of
:mod:`planner.row_detect` over a whole file. User documentation: docs/field-detect.md.

Every problem with the file is an :class:`~planner.errors.InputError` (one line, exit code 2):
not a GeoTIFF, no georeference, fewer than three bands, pixels that are not square on the
ground, no vegetation.
"""

from __future__ import annotations

import contextlib
import logging
import math
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from rasterio.enums import ColorInterp, Resampling
from rasterio.errors import NotGeoreferencedWarning, RasterioError, RasterioIOError
from rasterio.warp import transform as warp_transform
from rasterio.windows import Window

from planner.errors import InputError
from planner.geo import LocalFrame
from planner.row_detect import (
    DetectOptions,
    Fragment,
    RowRect,
    clean_mask,
    estimate_row_angle,
    excess_green,
    exg_histogram,
    merge_fragments,
    otsu_threshold,
    tile_fragments,
)

__all__ = ["Orthomosaic", "open_orthomosaic", "Detection", "detect_rows", "tile_grid"]

WGS84 = "EPSG:4326"
_MAX_ANISOTROPY = 0.03       # ground pixel width and height may differ by this fraction
_MIN_VEG_FRACTION = 1e-4     # fewer vegetation pixels than this in the samples: none found
_GDAL_CACHE_MB = 128         # GDAL's block cache (its default is 5% of the machine's RAM)


class Orthomosaic:
    """An open, validated orthomosaic. Use :func:`open_orthomosaic`; close it (or ``with``).

    Attributes
    ----------
    path : str
    width, height : int
        Pixels.
    pixel_m : float
        Ground size of a pixel at the image centre (metres).
    rgb_bands : tuple of int
        1-based band indexes of red, green, blue.
    """

    def __init__(self, ds: Any, path: str, env: Any = None) -> None:
        self._ds = ds
        self._env = env
        self.path = path
        self.width = int(ds.width)
        self.height = int(ds.height)
        self.crs = ds.crs
        self.transform = ds.transform
        self.rgb_bands = _rgb_bands(ds, path)
        self.pixel_m = self._ground_pixel_m()

    def __enter__(self) -> Orthomosaic:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._ds.close()
        if self._env is not None:
            self._env.__exit__(None, None, None)
            self._env = None

    @property
    def dtype(self) -> str:
        return str(self._ds.dtypes[self.rgb_bands[0] - 1])

    def read_rgb(self, col0: int, row0: int, width: int, height: int
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Red, green, blue of a window (shape (3, h, w)) and its valid-data mask (h, w)."""
        win = Window(col0, row0, width, height)
        try:
            rgb = self._ds.read(list(self.rgb_bands), window=win)
            valid = self._ds.dataset_mask(window=win) > 0
        except RasterioError as e:
            raise InputError(self.path, f"window col {col0} row {row0}",
                             f"cannot read the image data ({e})") from None
        return rgb, valid

    def read_preview(self, max_px: int = 1600) -> tuple[np.ndarray, float]:
        """The whole image scaled down to at most ``max_px`` on its long side: (h, w, 3) uint8
        for display, and the scale (preview pixels per image pixel)."""
        scale = min(1.0, max_px / max(self.width, self.height))
        h = max(1, round(self.height * scale))
        w = max(1, round(self.width * scale))
        rgb = self._ds.read(list(self.rgb_bands), out_shape=(3, h, w),
                            resampling=Resampling.average).astype(np.float32)
        hi = float(np.percentile(rgb, 99.5)) or 1.0
        img = np.clip(rgb / hi * 255, 0, 255).astype(np.uint8)
        return np.moveaxis(img, 0, -1), w / self.width

    def pixel_to_crs(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (x = column, y = row; pixel (i, j) covers [i, i+1) x [j, j+1))
        to the file's CRS."""
        t = self.transform
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        return t.a * x + t.b * y + t.c, t.d * x + t.e * y + t.f

    def crs_to_pixel(self, e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`pixel_to_crs`."""
        inv = ~self.transform
        e = np.asarray(e, dtype=float)
        n = np.asarray(n, dtype=float)
        return inv.a * e + inv.b * n + inv.c, inv.d * e + inv.e * n + inv.f

    def crs_to_lonlat(self, e: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The file's CRS to WGS84 longitude, latitude (degrees)."""
        lon, lat = warp_transform(self.crs, WGS84, list(np.ravel(e)), list(np.ravel(n)))
        return np.asarray(lon), np.asarray(lat)

    def lonlat_to_crs(self, lon: np.ndarray, lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 longitude, latitude to the file's CRS."""
        e, n = warp_transform(WGS84, self.crs, list(np.ravel(lon)), list(np.ravel(lat)))
        return np.asarray(e), np.asarray(n)

    def pixel_to_lonlat(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.crs_to_lonlat(*self.pixel_to_crs(x, y))

    def _ground_pixel_m(self) -> float:
        cx, cy = self.width / 2, self.height / 2
        lon, lat = self.pixel_to_lonlat(np.array([cx, cx + 1, cx]), np.array([cy, cy, cy + 1]))
        if not (np.all(np.isfinite(lon)) and np.all(np.isfinite(lat))
                and np.all(np.abs(lat) <= 90)):
            raise InputError(self.path, "georeference", "the image centre does not map to a "
                             "valid WGS84 position (wrong CRS?)")
        frame = LocalFrame(float(lat[0]), float(lon[0]))
        ex, ny = frame.to_enu(lat, lon)
        dx = math.hypot(ex[1] - ex[0], ny[1] - ny[0])
        dy = math.hypot(ex[2] - ex[0], ny[2] - ny[0])
        if not (dx > 0 and dy > 0):
            raise InputError(self.path, "georeference", "pixels have zero size on the ground")
        if abs(dx - dy) / max(dx, dy) > _MAX_ANISOTROPY:
            raise InputError(self.path, "georeference",
                             f"pixels are not square on the ground ({100 * dx:.2f} x "
                             f"{100 * dy:.2f} cm, CRS {self.crs}); reproject to a projected "
                             "CRS first, e.g. gdalwarp -t_srs EPSG:326NN (UTM)")
        return (dx + dy) / 2


def _rgb_bands(ds: Any, path: str) -> tuple[int, int, int]:
    if ds.count < 3:
        raise InputError(path, "bands", f"has {ds.count} band{'s' if ds.count != 1 else ''}; "
                         "an RGB orthomosaic (3 or 4 bands: red, green, blue[, alpha]) is "
                         "needed")
    ci = list(ds.colorinterp)
    try:
        return (ci.index(ColorInterp.red) + 1, ci.index(ColorInterp.green) + 1,
                ci.index(ColorInterp.blue) + 1)
    except ValueError:
        return (1, 2, 3)


@contextlib.contextmanager
def _quiet_gdal() -> Iterator[None]:
    """GDAL's own complaint about a file is logged by rasterio; our one error line says it."""
    lg = logging.getLogger("rasterio")
    old = lg.level
    lg.setLevel(logging.ERROR)
    try:
        yield
    finally:
        lg.setLevel(old)


def open_orthomosaic(path: str | Path) -> Orthomosaic:
    """Open and validate a georeferenced RGB GeoTIFF.

    Raises
    ------
    InputError
        Not a GeoTIFF, no georeference (CRS and transform), fewer than 3 bands, or pixels
        that are not square on the ground.
    """
    p = str(path)
    if not Path(p).is_file():
        raise InputError(p, "", "no such file")
    env = rasterio.Env(GDAL_CACHEMAX=_GDAL_CACHE_MB)
    env.__enter__()
    try:
        with warnings.catch_warnings(), _quiet_gdal():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            ds = rasterio.open(p)
    except RasterioIOError:
        env.__exit__(None, None, None)
        raise InputError(p, "", "not a GeoTIFF (GDAL cannot open it as a raster)") from None
    try:
        if ds.driver != "GTiff":
            raise InputError(p, "", f"not a GeoTIFF (it is a {ds.driver} raster); export the "
                             "orthomosaic as GeoTIFF")
        if ds.crs is None or ds.transform.is_identity:
            raise InputError(p, "georeference", "the GeoTIFF has no georeference (no CRS or "
                             "no geotransform); export a georeferenced orthomosaic")
        return Orthomosaic(ds, p, env)
    except BaseException:
        ds.close()
        env.__exit__(None, None, None)
        raise


# --------------------------------------------------------------------------------------------
# tiled detection


@dataclass(frozen=True)
class Detection:
    """The result of :func:`detect_rows`.

    Attributes
    ----------
    rows : list of RowRect
        Row boxes in the row-aligned pixel lattice.
    corners_px : list of ndarray (4, 2)
        Their corners in image pixels (x = column, y = row).
    corners_lonlat : list of ndarray (4, 2)
        Their corners in WGS84 (lon, lat).
    angle_deg : float
        Row direction in the image (from +column towards +row).
    threshold : float
        The ExG threshold used.
    veg_fraction : float
        Share of valid sample pixels above it.
    pixel_m : float
    tiles : int
    """

    rows: list[RowRect]
    corners_px: list[np.ndarray]
    corners_lonlat: list[np.ndarray]
    angle_deg: float
    threshold: float
    veg_fraction: float
    pixel_m: float
    tiles: int


def tile_grid(width: int, height: int, tile_px: int) -> Iterator[tuple[int, int, int, int]]:
    """Core tiles (col0, row0, w, h) covering an image."""
    for r in range(0, height, tile_px):
        for c in range(0, width, tile_px):
            yield c, r, min(tile_px, width - c), min(tile_px, height - r)


def _sample_windows(width: int, height: int, n: int = 4, size: int = 768
                    ) -> list[tuple[int, int, int, int]]:
    if width <= size * 2 and height <= size * 2:
        return [(0, 0, width, height)]
    out = []
    sw, sh = min(size, width), min(size, height)
    for i in range(n):
        for j in range(n):
            c = round((width - sw) * (j + 0.5) / n)
            r = round((height - sh) * (i + 0.5) / n)
            out.append((c, r, sw, sh))
    return out


def _dark_level(rgb: np.ndarray) -> float:
    s = rgb.astype(np.float32).sum(axis=0)
    return 0.03 * float(np.percentile(s, 99)) if s.size else 0.0


def detect_rows(ortho: Orthomosaic, opts: DetectOptions | None = None, tile_px: int = 2048,
                progress: Callable[[int, int], None] | None = None) -> Detection:
    """Run the row detection over a whole orthomosaic, tile by tile.

    Two passes: sample windows (a 4 x 4 grid of 768-px windows) give the ExG threshold
    (Otsu) and the row direction; then every tile, read with an overlap of
    ``2 * (gap + weed) + 32`` px, gives fragments that :func:`merge_fragments` joins. Memory
    is a few tiles, whatever the image size.

    Raises
    ------
    InputError
        No vegetation, or no plant rows, found.
    """
    opts = opts or DetectOptions()
    opts.check()
    px = ortho.pixel_m
    samples = _sample_windows(ortho.width, ortho.height)
    hist = np.zeros(0, dtype=np.int64)
    reads = []
    dark = 0.0
    for c, r, w, h in samples:
        rgb, valid = ortho.read_rgb(c, r, w, h)
        dark = max(dark, _dark_level(rgb[:, valid]))
        reads.append((c, r, rgb, valid))
    n_valid = 0
    for _c, _r, rgb, valid in reads:
        e = excess_green(rgb, dark)
        hh = exg_histogram(e, valid)
        hist = hh if hist.size == 0 else hist + hh
        n_valid += int(valid.sum())
    if n_valid == 0:
        raise InputError(ortho.path, "", "no valid pixels (the image is all nodata)")
    thr = max(otsu_threshold(hist), opts.exg_floor)
    point_sets = []
    n_veg = 0
    for c, r, rgb, valid in reads:
        m = clean_mask((excess_green(rgb, dark) > thr) & valid)
        yy, xx = np.nonzero(m)
        n_veg += len(xx)
        point_sets.append(np.stack([xx + c + 0.5, yy + r + 0.5], axis=1))
    del reads
    frac = n_veg / n_valid
    if frac < _MIN_VEG_FRACTION:
        raise InputError(ortho.path, "", f"no vegetation found ({100 * frac:.3f}% of sampled "
                         f"pixels green at ExG > {thr:.2f}); is this an RGB image of a crop?")
    if opts.angle_deg is not None:
        angle = math.radians(opts.angle_deg % 180.0)
    else:
        try:
            angle = estimate_row_angle(point_sets)
        except InputError:
            raise InputError(ortho.path, "", "no vegetation found to see a row "
                             "direction") from None
    del point_sets
    pad = 2 * (round(opts.gap_m / px) + round(opts.weed_m / px)) + 32
    tiles = list(tile_grid(ortho.width, ortho.height, tile_px))
    frags: list[Fragment] = []
    for k, (c, r, w, h) in enumerate(tiles):
        c0, r0 = max(0, c - pad), max(0, r - pad)
        c1, r1 = min(ortho.width, c + w + pad), min(ortho.height, r + h + pad)
        rgb, valid = ortho.read_rgb(c0, r0, c1 - c0, r1 - r0)
        mask = clean_mask((excess_green(rgb, dark) > thr) & valid)
        del rgb, valid
        frags.extend(tile_fragments(mask, (r - r0, r - r0 + h, c - c0, c - c0 + w), c0, r0,
                                    angle, px, opts))
        del mask
        if progress is not None:
            progress(k + 1, len(tiles))
    rows = merge_fragments(frags, angle, px, opts)
    if not rows:
        raise InputError(ortho.path, "", f"no plant rows found ({100 * frac:.2f}% of pixels "
                         f"green, but no box {opts.row_width_min_m:g}-{opts.row_width_max_m:g} m "
                         f"wide and at least {opts.min_row_length_m:g} m long); see the "
                         "--row-width and --min-length options")
    corners_px = [rr.corners_px() for rr in rows]
    allc = np.concatenate(corners_px)
    lon, lat = ortho.pixel_to_lonlat(allc[:, 0], allc[:, 1])
    ll = np.stack([lon, lat], axis=1).reshape(-1, 4, 2)
    return Detection(rows, corners_px, list(ll), math.degrees(angle), thr, frac, px,
                     len(tiles))
