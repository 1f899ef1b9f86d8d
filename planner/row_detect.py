"""Plant rows from an RGB orthomosaic by classical vegetation segmentation (no model weights).

Pure: arrays in, rectangles out; the file reading and the georeference live in
:mod:`adapters.orthomosaic`. User documentation: docs/field-detect.md.

The method, per step:

1. **Vegetation index.** Excess green on chromatic coordinates,
   ``ExG = (2G - R - B) / (R + G + B)`` (:func:`excess_green`): brightness cancels, so shadow
   and sun give the same index. The threshold is Otsu's (:func:`otsu_threshold`) on a
   histogram pooled over sample windows, never below ``DetectOptions.exg_floor`` (Otsu
   always splits a histogram, even one with soil alone).
2. **Row direction** (:func:`estimate_row_angle`): a Radon-like projection of vegetation
   pixels onto the axis across the rows; the angle whose profile is sharpest (largest sum of
   squared bin counts) is the row direction. Coarse (0.5 degree) then fine (0.01 degree).
3. **Closing along the rows.** Each tile is resampled (nearest neighbour) into a row-aligned
   lattice ``U = x cos(a) + y sin(a)`` (along the rows), ``V = -x sin(a) + y cos(a)`` (across),
   common to all tiles, so a structuring element along the rows is a 1-D filter
   (:func:`scipy.ndimage.maximum_filter1d`, O(1) per pixel for any length). A closing of
   length ``gap_m`` fills the space between plants; longer gaps stay open and split a row
   into boxes. An opening of length ``weed_m`` then removes weeds and the thin bridges they
   make between rows.
4. **Components and rectangles.** Connected components of each tile become
   :class:`Fragment` s: the histograms of their pixels along U and V, counted only for the
   tile's core (each image pixel lies in exactly one core), plus their full extent with the
   overlap. Fragments of neighbouring tiles that overlap along U and across V are one row
   (:func:`merge_fragments`): the histograms add up exactly, so a row that crosses tile
   borders gets the same rectangle as if the image were one tile. The rectangle of a row is
   row-aligned: its edges are where the histograms fall below ``edge_frac`` of their
   plateau (robust to weeds touching the row, and to ragged canopy edges).

Pixel coordinates here: ``x`` = column, ``y`` = row, pixel ``(i, j)`` covers
``[i, i+1) x [j, j+1)`` (rasterio's convention, so ``transform * (x, y)`` maps them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from planner.errors import InputError

__all__ = ["DetectOptions", "Fragment", "RowRect", "MatchResult", "excess_green",
           "exg_histogram", "otsu_threshold", "estimate_row_angle", "clean_mask",
           "tile_fragments", "merge_fragments", "match_boxes", "rows_geojson",
           "EXG_BINS", "EXG_RANGE"]

EXG_BINS = 600
EXG_RANGE = (-1.0, 2.0)        # ExG on chromatic coordinates lies in [-1, 2]


@dataclass(frozen=True)
class DetectOptions:
    """Tuning of the row detection (defaults suit 1-5 cm/px imagery of row crops).

    Attributes
    ----------
    row_width_min_m, row_width_max_m : float
        A row box narrower or wider than this is not a row (weeds, merged canopy).
    min_row_length_m : float
        Shorter boxes are dropped (weed patches, single plants).
    gap_m : float
        Gaps along a row longer than this split it into boxes; shorter ones (a missing
        plant) are closed.
    weed_m : float
        Green blobs shorter than this along the rows are removed (after the closing), as are
        bridges of that width between rows.
    exg_floor : float
        The vegetation threshold never falls below this ExG.
    edge_frac : float
        A box side is where the row's histogram across (V) falls below this fraction of its
        peak.
    end_frac : float
        A box ends where the row's histogram along (U; vegetation pixels per column, before
        the closing) falls below this fraction of its median; runs of such columns longer than ``gap_m`` split boxes (a
        weed in a gap is thinner than the row).
    split_frac : float
        Columns of the closed row thinner than this fraction of its median are gap: a run
        of them ``gap_m`` or longer splits the row.
    min_cover : float
        Boxes whose vegetation (before the closing) covers less than this fraction of their
        area are dropped (weeds strung along a line).
    angle_deg : float or None
        Row direction in the image (degrees from the +column axis towards +row); None
        estimates it.
    """

    row_width_min_m: float = 0.08
    row_width_max_m: float = 1.5
    min_row_length_m: float = 1.0
    gap_m: float = 0.5
    weed_m: float = 0.3
    exg_floor: float = 0.05
    edge_frac: float = 0.3
    end_frac: float = 0.6
    split_frac: float = 0.3
    min_cover: float = 0.4
    angle_deg: float | None = None

    def check(self, source: str = "options") -> None:
        """Raise InputError on impossible values."""
        vals = {"row width min": self.row_width_min_m, "row width max": self.row_width_max_m,
                "min row length": self.min_row_length_m, "gap": self.gap_m,
                "weed size": self.weed_m}
        for k, v in vals.items():
            if not math.isfinite(v) or v <= 0:
                raise InputError(source, k, f"must be a finite number > 0, not {v!r}")
        if self.row_width_min_m >= self.row_width_max_m:
            raise InputError(source, "row width", f"min {self.row_width_min_m:g} m must be "
                             f"below max {self.row_width_max_m:g} m")
        if not (0 < self.edge_frac < 1 and 0 < self.end_frac < 1 and 0 < self.split_frac < 1
                and 0 <= self.min_cover < 1):
            raise InputError(source, "edge fraction", "must be in (0, 1)")
        if self.angle_deg is not None and not math.isfinite(self.angle_deg):
            raise InputError(source, "angle", "must be finite")


# --------------------------------------------------------------------------------------------
# 1. vegetation index and threshold


def excess_green(rgb: np.ndarray, dark: float = 0.0) -> np.ndarray:
    """Excess-green index on chromatic coordinates, ``(2G - R - B) / (R + G + B)``.

    Parameters
    ----------
    rgb : ndarray, shape (3, H, W)
        Red, green, blue (any numeric dtype).
    dark : float
        Pixels whose R + G + B is at most this get -1 (too dark for a colour).

    Returns
    -------
    ndarray of float32, shape (H, W)

    Examples
    --------
    >>> px = np.array([[[60]], [[130]], [[40]]], dtype=np.uint8)   # a leaf
    >>> round(float(excess_green(px)[0, 0]), 3)
    0.696
    """
    r = rgb[0].astype(np.float32)
    g = rgb[1].astype(np.float32)
    b = rgb[2].astype(np.float32)
    s = r + g + b
    ok = s > max(dark, 0.0)
    out = np.full(s.shape, -1.0, dtype=np.float32)
    np.divide(2 * g - r - b, s, out=out, where=ok)
    return out


def exg_histogram(exg: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Counts of ExG values in :data:`EXG_BINS` bins over :data:`EXG_RANGE` (add them up)."""
    v = exg if valid is None else exg[valid]
    h, _ = np.histogram(v, bins=EXG_BINS, range=EXG_RANGE)
    return h.astype(np.int64)


def otsu_threshold(hist: np.ndarray, value_range: tuple[float, float] = EXG_RANGE) -> float:
    """Otsu's threshold of a histogram: the value that maximises the between-class variance.

    Examples
    --------
    >>> h = np.zeros(600, dtype=np.int64); h[200] = 90; h[400] = 10
    >>> -0.1 < otsu_threshold(h) < 1.0
    True
    """
    h = np.asarray(hist, dtype=np.float64)
    n = h.size
    edges = np.linspace(value_range[0], value_range[1], n + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    total = h.sum()
    if total <= 0:
        return float(value_range[1])
    w0 = np.cumsum(h)
    m0 = np.cumsum(h * centres)
    w1 = total - w0
    mt = m0[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        var = (mt * w0 - m0 * total) ** 2 / (w0 * w1)
    var[~np.isfinite(var)] = -1
    k = int(np.argmax(var))
    return float(edges[k + 1])


def clean_mask(mask: np.ndarray) -> np.ndarray:
    """Remove isolated pixels and one-pixel lines (an opening with a 3x3 cross)."""
    return ndimage.binary_opening(mask, structure=ndimage.generate_binary_structure(2, 1))


# --------------------------------------------------------------------------------------------
# 2. row direction


def _profile_score(xy: np.ndarray, ang: float) -> float:
    c, s = math.cos(ang), math.sin(ang)
    v = -xy[:, 0] * s + xy[:, 1] * c
    b = np.floor(v - v.min()).astype(np.int64)
    h = np.bincount(b).astype(np.float64)
    return float(h @ h)


def estimate_row_angle(point_sets: Sequence[np.ndarray], max_points: int = 60_000,
                       coarse_points: int = 8_000) -> float:
    """The row direction (radians in [0, pi)) from vegetation pixel positions.

    A coarse search every 0.5 degrees on each set thinned to ``coarse_points``, then two
    finer ones (0.05 and 0.005 degrees) round the best on the sets thinned to ``max_points``:
    the coarse pass only has to land within 0.75 degrees of the peak, which a few thousand
    points do (a 0.5 degree turn smears a row across a 1600 px window by 14 px), and it was
    nine tenths of the time.

    Parameters
    ----------
    point_sets : sequence of ndarray, shape (N_i, 2)
        Vegetation pixel centres (x = column, y = row) of separate sample windows; each set
        is scored on its own (windows far apart would alias by whole row spacings).
    max_points : int
        Each set is thinned to about this many points for the fine searches.
    coarse_points : int
        ... and to about this many for the coarse one.

    Returns
    -------
    float
        Angle of the rows from the +x (column) axis towards +y (row), in [0, pi).

    Raises
    ------
    InputError
        No set has enough points to see a direction.
    """
    full = [np.asarray(p, dtype=np.float64) for p in point_sets if len(p) >= 50]
    if not full:
        raise InputError("image", "", "no vegetation found to estimate the row direction")

    def thinned(n: int) -> list[np.ndarray]:
        return [p[:: max(1, len(p) // n)] for p in full]

    def best_of(sets: list[np.ndarray], grid: np.ndarray) -> float:
        scores = [sum(_profile_score(p, math.radians(g)) for p in sets) for g in grid]
        return float(grid[int(np.argmax(scores))])

    best = best_of(thinned(coarse_points), np.arange(0.0, 180.0, 0.5))
    fine = thinned(max_points)
    for half, inc in ((0.75, 0.05), (0.06, 0.005)):
        best = best_of(fine, best + np.arange(-half, half + inc / 2, inc))
    return math.radians(best % 180.0)


# --------------------------------------------------------------------------------------------
# 3-4. tiles -> fragments -> rows


@dataclass(frozen=True)
class Fragment:
    """A connected component of one tile, in the row-aligned lattice (U along, V across).

    ``u_hist[k]`` counts the component's core vegetation pixels (before the closing, and
    within its V band) in lattice column ``u_off + k``, ``c_hist[k]`` the same after the
    closing; ``v_hist`` counts its core pixels (after the closing) in
    lattice row ``v_off + k``. ``u_full``/``v_band`` are the extent with the tile overlap
    (``v_band``: where the full V histogram is at least ``edge_frac`` of its peak), used to
    decide which fragments of neighbouring tiles are the same row.
    """

    u_full: tuple[int, int]
    v_band: tuple[int, int]
    u_off: int
    u_hist: np.ndarray
    c_hist: np.ndarray
    v_off: int
    v_hist: np.ndarray


@dataclass(frozen=True)
class RowRect:
    """A detected row box in the row-aligned lattice: ``[u0, u1] x [v0, v1]`` pixels.

    Attributes
    ----------
    angle_rad : float
        Row direction in the image (from +column towards +row).
    pixels : int
        Vegetation pixels in the box's row (after the closing).
    """

    u0: float
    u1: float
    v0: float
    v1: float
    angle_rad: float
    pixels: int = 0
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def length_px(self) -> float:
        return self.u1 - self.u0

    @property
    def width_px(self) -> float:
        return self.v1 - self.v0

    def corners_px(self) -> np.ndarray:
        """The 4 corners, shape (4, 2) as (x, y) pixel coordinates, in ring order."""
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        uv = np.array([[self.u0, self.v0], [self.u1, self.v0], [self.u1, self.v1],
                       [self.u0, self.v1]])
        return np.stack([uv[:, 0] * c - uv[:, 1] * s, uv[:, 0] * s + uv[:, 1] * c], axis=1)


def _band(h: np.ndarray, frac: float, ref: float) -> tuple[int, int] | None:
    idx = np.nonzero(h >= frac * ref)[0]
    if idx.size == 0:
        return None
    return int(idx[0]), int(idx[-1])


def tile_fragments(mask: np.ndarray, core: tuple[int, int, int, int], x0: int, y0: int,
                   angle_rad: float, pixel_m: float, opts: DetectOptions,
                   min_pixels: int = 16) -> list[Fragment]:
    """The row fragments of one tile.

    Parameters
    ----------
    mask : ndarray of bool, shape (H, W)
        Vegetation of the tile (with its overlap).
    core : (row0, row1, col0, col1)
        The tile's core inside ``mask`` (half-open); pixels outside are overlap.
    x0, y0 : int
        Image column and row of ``mask[0, 0]``.
    angle_rad : float
        Row direction.
    pixel_m : float
        Ground size of a pixel.
    opts : DetectOptions
    min_pixels : int
        Smaller components are ignored.
    """
    h, w = mask.shape
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    xs = np.array([x0, x0 + w, x0, x0 + w], dtype=np.float64)
    ys = np.array([y0, y0, y0 + h, y0 + h], dtype=np.float64)
    us = xs * c + ys * s
    vs = -xs * s + ys * c
    u_lo, v_lo = math.floor(us.min()), math.floor(vs.min())
    shape = (math.ceil(vs.max()) - v_lo, math.ceil(us.max()) - u_lo)
    code = mask.astype(np.uint8)
    r0, r1, c0, c1 = core
    code[r0:r1, c0:c1] |= 2
    # lattice pixel (ro, co) has centre U = u_lo + co + .5, V = v_lo + ro + .5; its image
    # position x = U c - V s, y = U s + V c, i.e. array index (y - y0 - .5, x - x0 - .5)
    matrix = np.array([[c, s], [-s, c]])
    offset = np.array([(u_lo + .5) * s + (v_lo + .5) * c - y0 - .5,
                       (u_lo + .5) * c - (v_lo + .5) * s - x0 - .5])
    rot = ndimage.affine_transform(code, matrix, offset=offset, output_shape=shape, order=0,
                                   mode="constant", cval=0, prefilter=False)
    veg0 = (rot & 1) > 0
    incore = (rot & 2) > 0
    veg = rot & 1
    del rot
    # odd lengths: the windows are centred, so the closing and the opening shift nothing
    close_px = _odd(opts.gap_m / pixel_m)
    open_px = _odd(opts.weed_m / pixel_m)
    veg = ndimage.maximum_filter1d(veg, close_px, axis=1, mode="nearest")
    veg = ndimage.minimum_filter1d(veg, close_px, axis=1, mode="nearest")
    veg = ndimage.minimum_filter1d(veg, open_px, axis=1, mode="nearest")
    veg = ndimage.maximum_filter1d(veg, open_px, axis=1, mode="nearest")
    lab, n = ndimage.label(veg)
    del veg
    out: list[Fragment] = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None:
            continue
        sub = lab[sl] == k
        vfull = sub.sum(axis=1)
        if int(vfull.sum()) < min_pixels:
            continue
        cols = np.nonzero(sub.any(axis=0))[0]
        band = _band(vfull, opts.edge_frac, float(vfull.max()))
        assert band is not None
        subc = sub & incore[sl]
        inband = subc[band[0]:band[1] + 1]
        uh = (inband & veg0[sl][band[0]:band[1] + 1]).sum(axis=0).astype(np.int64)
        ch = inband.sum(axis=0).astype(np.int64)
        vh = subc.sum(axis=1).astype(np.int64)
        uo = u_lo + sl[1].start
        vo = v_lo + sl[0].start
        out.append(Fragment((uo + int(cols[0]), uo + int(cols[-1])),
                            (vo + band[0], vo + band[1]), uo, uh, ch, vo, vh))
    return out


def _odd(n: float) -> int:
    return 2 * max(0, round((n - 1) / 2)) + 1


class _DSU:
    def __init__(self, n: int) -> None:
        self.p = list(range(n))

    def find(self, a: int) -> int:
        while self.p[a] != a:
            self.p[a] = self.p[self.p[a]]
            a = self.p[a]
        return a

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.p[max(ra, rb)] = min(ra, rb)


def _add_hists(parts: list[tuple[int, np.ndarray]]) -> tuple[int, np.ndarray]:
    lo = min(o for o, _ in parts)
    hi = max(o + len(h) for o, h in parts)
    acc = np.zeros(hi - lo, dtype=np.int64)
    for o, h in parts:
        acc[o - lo:o - lo + len(h)] += h
    return lo, acc


def merge_fragments(frags: Sequence[Fragment], angle_rad: float, pixel_m: float,
                    opts: DetectOptions) -> list[RowRect]:
    """Join the fragments of all tiles into row boxes, and keep those shaped like rows.

    Two fragments are one row when their U extents overlap (by a pixel or more) and their V
    bands overlap by at least half the narrower one. A joined row is split again at every
    gap of at least ``opts.gap_m`` in its U histogram after the closing (columns thinner
    than ``split_frac`` of the row's median count are gap), and each box ends where the
    vegetation before the closing gets thinner than ``end_frac`` of its median. Boxes outside the width range or
    shorter than ``opts.min_row_length_m`` are dropped.

    Returns
    -------
    list of RowRect
        Sorted across the rows (V), then along them (U).
    """
    n = len(frags)
    dsu = _DSU(n)
    order = sorted(range(n), key=lambda i: frags[i].v_band[0])
    for a_pos, i in enumerate(order):
        fi = frags[i]
        for j in order[a_pos + 1:]:
            fj = frags[j]
            if fj.v_band[0] > fi.v_band[1]:
                break
            ov = min(fi.v_band[1], fj.v_band[1]) - max(fi.v_band[0], fj.v_band[0]) + 1
            wmin = min(fi.v_band[1] - fi.v_band[0], fj.v_band[1] - fj.v_band[0]) + 1
            if ov < 0.5 * wmin:
                continue
            if min(fi.u_full[1], fj.u_full[1]) >= max(fi.u_full[0], fj.u_full[0]):
                dsu.union(i, j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(dsu.find(i), []).append(i)
    gap_px = max(1, round(opts.gap_m / pixel_m))
    wmin_px = opts.row_width_min_m / pixel_m
    wmax_px = opts.row_width_max_m / pixel_m
    lmin_px = opts.min_row_length_m / pixel_m
    rows: list[RowRect] = []
    for members in groups.values():
        uo, uh = _add_hists([(frags[i].u_off, frags[i].u_hist) for i in members])
        _, ch = _add_hists([(frags[i].u_off, frags[i].c_hist) for i in members])
        vo, vh = _add_hists([(frags[i].v_off, frags[i].v_hist) for i in members])
        total = int(vh.sum())
        if total == 0:
            continue
        vb = _band(vh, opts.edge_frac, float(vh.max()))
        assert vb is not None
        v0, v1 = vo + vb[0], vo + vb[1] + 1
        width = v1 - v0
        if not wmin_px <= width <= wmax_px:
            continue
        # split where the closed row is thin for gap_px or more (the closing bridged what is
        # shorter, including a weed near a row's end); end each box where the vegetation
        # itself (before the closing) is thin, so a bridged weed does not lengthen it
        u_ref = float(np.median(uh[uh > 0])) if np.any(uh > 0) else 0.0
        c_ref = float(np.median(ch[ch > 0]))
        for a, b in _pieces(ch >= opts.split_frac * c_ref, gap_px):
            strong = np.nonzero(uh[a:b] >= opts.end_frac * u_ref)[0]
            if strong.size == 0:
                continue
            a, b = a + int(strong[0]), a + int(strong[-1]) + 1
            u0, u1 = uo + a, uo + b
            if u1 - u0 < lmin_px:
                continue
            cover = float(uh[a:b].sum()) / ((b - a) * width)
            if cover < opts.min_cover:
                continue
            rows.append(RowRect(float(u0), float(u1), float(v0), float(v1), angle_rad,
                                int(uh[a:b].sum()), {"cover": round(cover, 3)}))
    rows.sort(key=lambda r: (round((r.v0 + r.v1) / 2), r.u0))
    return rows


def _pieces(h: np.ndarray, gap_px: int) -> list[tuple[int, int]]:
    """Index ranges from the first to the last true element of ``h`` between runs of at
    least ``gap_px`` false ones."""
    nz = np.nonzero(h > 0)[0]
    if nz.size == 0:
        return []
    breaks = np.nonzero(np.diff(nz) > gap_px)[0]
    starts = np.concatenate([[nz[0]], nz[breaks + 1]])
    ends = np.concatenate([nz[breaks], [nz[-1]]]) + 1
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


# --------------------------------------------------------------------------------------------
# quality: match detected boxes against the truth


@dataclass(frozen=True)
class MatchResult:
    """Detected boxes against true boxes, matched one-to-one at an IoU threshold.

    Attributes
    ----------
    precision, recall : float
        Matched / detected, matched / true.
    corner_err_m : ndarray
        For each matched pair, the largest distance between corresponding corners.
    pairs : tuple of (int, int, float)
        (detected index, true index, IoU).
    """

    precision: float
    recall: float
    corner_err_m: np.ndarray
    pairs: tuple[tuple[int, int, float], ...]
    n_detected: int
    n_true: int

    @property
    def max_corner_err_m(self) -> float:
        return float(self.corner_err_m.max()) if self.corner_err_m.size else math.inf

    @property
    def mean_corner_err_m(self) -> float:
        return float(self.corner_err_m.mean()) if self.corner_err_m.size else math.inf


def _corner_err(a: np.ndarray, b: np.ndarray) -> float:
    best = math.inf
    for rev in (a, a[::-1]):
        for k in range(4):
            d = float(np.hypot(*(np.roll(rev, k, axis=0) - b).T).max())
            best = min(best, d)
    return best


def match_boxes(detected: Sequence[np.ndarray], truth: Sequence[np.ndarray],
                iou_min: float = 0.5) -> MatchResult:
    """Match boxes (each shape (4, 2), metres in one plane) greedily by decreasing IoU.

    Examples
    --------
    >>> sq = np.array([[0, 0], [4, 0], [4, 1], [0, 1]], dtype=float)
    >>> r = match_boxes([sq + 0.05], [sq])
    >>> r.precision, r.recall, round(r.max_corner_err_m, 3)
    (1.0, 1.0, 0.071)
    """
    import shapely

    dp = [shapely.Polygon(d) for d in detected]
    tp = [shapely.Polygon(t) for t in truth]
    tree = shapely.STRtree(tp)
    cand: list[tuple[float, int, int]] = []
    for i, p in enumerate(dp):
        for j in tree.query(p):
            q = tp[int(j)]
            inter = p.intersection(q).area
            if inter <= 0:
                continue
            iou = inter / (p.area + q.area - inter)
            if iou >= iou_min:
                cand.append((iou, i, int(j)))
    cand.sort(reverse=True)
    used_d: set[int] = set()
    used_t: set[int] = set()
    pairs = []
    errs = []
    for iou, i, j in cand:
        if i in used_d or j in used_t:
            continue
        used_d.add(i)
        used_t.add(j)
        pairs.append((i, j, iou))
        errs.append(_corner_err(np.asarray(detected[i], float), np.asarray(truth[j], float)))
    nd, nt = len(dp), len(tp)
    return MatchResult(len(pairs) / nd if nd else 0.0, len(pairs) / nt if nt else 0.0,
                       np.array(errs), tuple(pairs), nd, nt)


# --------------------------------------------------------------------------------------------
# output


def rows_geojson(rings_lonlat: Sequence[np.ndarray], meta: dict[str, Any] | None = None,
                 origin: tuple[float, float] | None = None) -> dict[str, Any]:
    """An RFC 7946 field FeatureCollection of ``row`` boxes (docs/field-file.md).

    Parameters
    ----------
    rings_lonlat : sequence of ndarray, shape (4, 2)
        Box corners as (lon, lat) WGS84 degrees, in ring order.
    meta : dict, optional
        Kept in the foreign member ``"fieldgw"`` (RFC 7946 allows foreign members; a
        FeatureCollection carries no top-level ``properties``).
    origin : (lat, lon), optional
        Stored as ``fieldgw.origin``.
    """
    feats = []
    for i, ring in enumerate(rings_lonlat):
        pts = [[round(float(lo), 9), round(float(la), 9)] for lo, la in ring]
        if _signed_area(np.asarray(ring, float)) < 0:      # RFC 7946: exterior ring CCW
            pts = pts[::-1]
        feats.append({"type": "Feature", "properties": {"kind": "row", "row_id": i},
                      "geometry": {"type": "Polygon", "coordinates": [pts + [pts[0]]]}})
    doc: dict[str, Any] = {"type": "FeatureCollection", "features": feats}
    member: dict[str, Any] = dict(meta or {})
    if origin is not None:
        member["origin"] = [float(origin[0]), float(origin[1])]
    if member:
        doc["fieldgw"] = member
    return doc


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
