"""The field: row boxes, mud, interest areas, and the directed graph built on the box corners.

Load one from a GeoJSON file (:func:`load_field`), build a synthetic grid in local metres
(:func:`grid_field`), or write a grid out as GeoJSON (:func:`grid_geojson`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from planner.errors import FieldError
from planner.geo import LocalFrame, mean_origin, wrap_lon
from planner.model import Box, Interest, MudPatch

__all__ = ["Field", "load_field", "parse_field", "grid_field", "grid_geojson", "build_graph",
           "near_points", "n_groups", "DEFAULT_ORIGIN", "gaussian_phi", "MAX_BOXES", "MAX_FEATURES", "MAX_FIELD_FILE_BYTES",
           "MAX_RING_VERTICES", "FOREIGN_MEMBER", "file_origin", "check_box_count"]

#: Where synthetic fields are put on the globe when no origin is given (a farm near Davis, CA).
DEFAULT_ORIGIN = (38.5382, -121.7617)

_ROW_TOL_M = 0.3       # corners whose northing differs by less than this share a node row

#: The most row boxes a field may have (field files, ``field grid``, ``--grid``, a survey):
#: 400,000 nodes. Larger inputs are refused with one line before anything is built.
MAX_BOXES = 100_000
#: The most features a field file may hold (rows plus mud, interest and boundary features).
MAX_FEATURES = 2 * MAX_BOXES
#: The largest field file read (bytes); checked before the file is read. A file of
#: MAX_BOXES rows as ``fieldgw field grid`` writes it is about 48 MB.
MAX_FIELD_FILE_BYTES = 128 * 1024 * 1024
#: The most JSON arrays (``[``: positions and rings) a field file may hold, counted in its
#: bytes before they are parsed, so that parsing stays within a few hundred MB.
MAX_JSON_ARRAYS = 8 * MAX_FEATURES
#: The most vertices of one polygon ring (mud, interest, boundary).
MAX_RING_VERTICES = 10_000
#: The RFC 7946 foreign member of a field file's FeatureCollection that carries the frame
#: origin: ``"fieldgw": {"origin": [lat, lon]}``.
FOREIGN_MEMBER = "fieldgw"
_MIN_BOX_AREA_M2 = 0.01


@dataclass(frozen=True)
class EdgeIndex:
    """Undirected edges (``und``: the lower-index direction) and a k-d tree of midpoints."""

    tree: Any
    und: np.ndarray
    half_max: float


@dataclass(frozen=True, eq=False)
class Field:
    """A field and its directed graph.

    Attributes
    ----------
    boxes : tuple of Box
        The plant-row boxes (ENU metres).
    xy_m : ndarray, shape (V, 2)
        Node positions, numbered from the top-left, row by row.
    src, dst : ndarray of int, shape (E,)
        Directed edges, sorted by (src, dst). Every edge has its reverse.
    length_m : ndarray, shape (E,)
        Base weight c0 of each edge (Euclidean length).
    mud : tuple of MudPatch
        Mud patches known from the field file.
    interests : tuple of Interest
        Areas of interest (phi > 0); empty means the paper's centred Gaussian.
    frame : LocalFrame
        The geodetic anchor of the ENU frame.
    name : str
        Where the field came from (file name or "grid RxC").
    """

    boxes: tuple[Box, ...]
    xy_m: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    length_m: np.ndarray
    mud: tuple[MudPatch, ...] = ()
    interests: tuple[Interest, ...] = ()
    frame: LocalFrame = field(default_factory=lambda: LocalFrame(*DEFAULT_ORIGIN))
    name: str = "field"
    boundary_m: tuple[tuple[float, float], ...] = ()
    node_box: np.ndarray | None = None   # box index of each node

    @property
    def n_nodes(self) -> int:
        return int(self.xy_m.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.src.shape[0])

    @cached_property
    def out_ptr(self) -> np.ndarray:
        """CSR row pointer: the out-edges of node v are ``out_ptr[v]:out_ptr[v+1]``."""
        return np.searchsorted(self.src, np.arange(self.n_nodes + 1)).astype(np.int64)

    @cached_property
    def reverse_edge(self) -> np.ndarray:
        """Index of the reverse of each edge."""
        key = self.src.astype(np.int64) * self.n_nodes + self.dst
        rkey = self.dst.astype(np.int64) * self.n_nodes + self.src
        idx = np.searchsorted(key, rkey)
        return idx.astype(np.int64)

    @cached_property
    def undirected_id(self) -> np.ndarray:
        """The same id for an edge and its reverse (the lower of the two edge indices)."""
        return np.minimum(np.arange(self.n_edges), self.reverse_edge)

    @cached_property
    def exit_m(self) -> np.ndarray:
        """Length of each node's shortest out-edge (the quickest way off it; 0 if none)."""
        out = np.zeros(self.n_nodes)
        has = np.diff(self.out_ptr) > 0
        out[has] = np.minimum.reduceat(self.length_m, self.out_ptr[:-1][has])
        return out

    @cached_property
    def edge_geoms(self) -> np.ndarray:
        """Shapely LineStrings of the edges (for geometric queries)."""
        coords = np.stack([self.xy_m[self.src], self.xy_m[self.dst]], axis=1)
        return shapely.linestrings(coords)

    @cached_property
    def edge_index_geometry(self) -> EdgeIndex:
        """A k-d tree over the midpoints of the undirected edges (for obstacle snapping)."""
        from scipy.spatial import cKDTree

        und = np.nonzero(self.src < self.dst)[0]
        mid = (self.xy_m[self.src[und]] + self.xy_m[self.dst[und]]) / 2
        return EdgeIndex(cKDTree(mid), und, float(self.length_m.max()) / 2)

    def edge_index(self, u: int, v: int) -> int:
        """Index of edge u -> v, or -1."""
        lo, hi = int(self.out_ptr[u]), int(self.out_ptr[u + 1])
        j = lo + int(np.searchsorted(self.dst[lo:hi], v))
        return j if j < hi and int(self.dst[j]) == v else -1

    def neighbours(self, v: int) -> np.ndarray:
        """Out-neighbours of node v, ascending."""
        return self.dst[self.out_ptr[v]:self.out_ptr[v + 1]]

    def nearest_node(self, x_m: float, y_m: float) -> int:
        """The node closest to a point."""
        d = np.hypot(self.xy_m[:, 0] - x_m, self.xy_m[:, 1] - y_m)
        return int(np.argmin(d))

    def phi(self) -> np.ndarray:
        """Density phi of every node: from the interest areas, else the paper's Gaussian."""
        if not self.interests:
            return gaussian_phi(self.xy_m)
        phi = np.zeros(self.n_nodes)
        pts = shapely.points(self.xy_m)
        for it in self.interests:
            if it.radius_m > 0:
                c = it.polygon_m[0]
                inside = np.hypot(self.xy_m[:, 0] - c[0], self.xy_m[:, 1] - c[1]) <= it.radius_m
            else:
                poly = Polygon(it.polygon_m)
                inside = shapely.covers(poly, pts)
            phi[inside] += it.weight
        return phi

    def with_mud(self, mud: Sequence[MudPatch]) -> Field:
        """A copy with other mud patches (the graph is shared)."""
        return replace(self, mud=tuple(mud))

    def with_interests(self, interests: Sequence[Interest]) -> Field:
        """A copy with other interest areas, so another phi (the graph is shared)."""
        return replace(self, interests=tuple(interests))

    def to_geojson(self) -> dict[str, Any]:
        """The field as a GeoJSON FeatureCollection in WGS84 (RFC 7946 lon/lat order)."""
        feats: list[dict[str, Any]] = []

        def ring(pts: Sequence[tuple[float, float]]) -> list[list[float]]:
            # RFC 7946 section 3.1.6: exterior rings counterclockwise (in the ENU plane)
            xs = np.array([p[0] for p in pts])
            ys = np.array([p[1] for p in pts])
            if _signed_area(xs, ys) < 0:
                xs, ys = xs[::-1], ys[::-1]
            lat, lon = self.frame.to_geodetic(xs, ys)
            lon = wrap_lon(lon)
            r = [[round(float(lo), 9), round(float(la), 9)] for la, lo in zip(lat, lon, strict=True)]
            return r + [r[0]]

        for b in self.boxes:
            feats.append({"type": "Feature", "properties": {"kind": "row", "row_id": b.row_id},
                          "geometry": {"type": "Polygon", "coordinates": [ring(b.corners_m)]}})
        for m in self.mud:
            feats.append({"type": "Feature",
                          "properties": {"kind": "mud", "severity": m.severity, "id": m.patch_id},
                          "geometry": {"type": "Polygon", "coordinates": [ring(m.polygon_m)]}})
        for it in self.interests:
            if it.radius_m > 0:
                lat, lon = self.frame.to_geodetic(it.polygon_m[0][0], it.polygon_m[0][1])
                geom = {"type": "Point", "coordinates": [round(float(wrap_lon(lon)), 9),
                                                         round(float(lat), 9)]}
                props = {"kind": "interest", "weight": it.weight, "radius_m": it.radius_m}
            else:
                geom = {"type": "Polygon", "coordinates": [ring(it.polygon_m)]}
                props = {"kind": "interest", "weight": it.weight}
            feats.append({"type": "Feature", "properties": props, "geometry": geom})
        if self.boundary_m:
            feats.append({"type": "Feature", "properties": {"kind": "boundary"},
                          "geometry": {"type": "Polygon", "coordinates": [ring(self.boundary_m)]}})
        # RFC 7946 section 7.1: no "properties" member on a FeatureCollection; the frame's
        # origin travels in a foreign member of our own (docs/field-file.md)
        return {"type": "FeatureCollection",
                FOREIGN_MEMBER: {"origin": [self.frame.lat0_deg, self.frame.lon0_deg]},
                "features": feats}


def _signed_area(xs: np.ndarray, ys: np.ndarray) -> float:
    """Twice the signed area of a ring (> 0: counterclockwise)."""
    return float(np.dot(xs, np.roll(ys, -1)) - np.dot(np.roll(xs, -1), ys))


def gaussian_phi(xy_m: np.ndarray) -> np.ndarray:
    """The paper's density: a Gaussian bump centred on the nodes' bounding box.

    sx and sy are a quarter of the box's width and height (docs/planner.md, "The graph").
    """
    lo = xy_m.min(axis=0)
    hi = xy_m.max(axis=0)
    c = (lo + hi) / 2
    s = np.maximum((hi - lo) / 4, 1e-9)
    d = (xy_m - c) / s
    return np.exp(-0.5 * (d[:, 0] ** 2 + d[:, 1] ** 2))


# --------------------------------------------------------------------------------------------
# graph construction


def _number_nodes(pts: np.ndarray) -> np.ndarray:
    """Order of corners: top row first (northing descending), then west to east."""
    order = np.lexsort((pts[:, 0], -pts[:, 1]))
    rows = np.empty(len(pts), dtype=np.int64)
    row = -1
    y_ref = math.inf
    for i in order:
        if y_ref - pts[i, 1] > _ROW_TOL_M:
            row += 1
            y_ref = pts[i, 1]
        rows[i] = row
    return np.lexsort((pts[:, 0], rows))


def build_graph(boxes: Sequence[Box], max_link_m: float = 6.0,
                source: str = "field") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                np.ndarray]:
    """Nodes and directed edges of a set of row boxes.

    Every box side is an edge both ways. From each corner, in each of its two outward
    directions (opposite its two box sides), the nearest corner of another box within 45
    degrees of that direction and ``max_link_m`` is linked both ways, if the segment crosses
    no box interior and passes through no other corner. On a regular grid this is the
    4-neighbour lattice of corners.

    Returns
    -------
    xy_m, src, dst, length_m, node_box
    """
    corners = np.array([c for b in boxes for c in b.corners_m], dtype=float)
    owner = np.repeat(np.arange(len(boxes)), 4)
    order = _number_nodes(corners)
    xy = corners[order]
    node_box = owner[order]
    new_id = np.empty(len(order), dtype=np.int64)
    new_id[order] = np.arange(len(order))
    polys = [Polygon(b.corners_m) for b in boxes]
    tree = shapely.STRtree(polys)

    pairs: set[tuple[int, int]] = set()
    for bi in range(len(boxes)):
        ids = [int(new_id[4 * bi + k]) for k in range(4)]
        for k in range(4):
            a, b = ids[k], ids[(k + 1) % 4]
            pairs.add((min(a, b), max(a, b)))

    near = near_points(xy, max_link_m)
    n = len(xy)
    for v in range(n):
        bi = int(node_box[v])
        ids = [int(new_id[4 * bi + k]) for k in range(4)]
        k = ids.index(v)
        p = xy[v]
        for nb in (ids[(k + 1) % 4], ids[(k - 1) % 4]):
            d = p - xy[nb]
            norm = float(np.hypot(*d))
            if norm == 0:
                continue
            out_dir = d / norm
            idx = np.asarray(near[v], dtype=np.int64)
            rel = xy[idx] - p
            dist = np.hypot(rel[:, 0], rel[:, 1])
            with np.errstate(invalid="ignore", divide="ignore"):
                cosang = (rel @ out_dir) / dist
            ok = np.nonzero((node_box[idx] != bi) & (dist > 1e-9) & (dist <= max_link_m)
                            & (cosang >= math.cos(math.radians(45)) - 1e-9))[0]
            if ok.size == 0:
                continue
            ok = ok[np.lexsort((-cosang[ok], dist[ok]))]
            for w in idx[ok]:
                seg = LineString([p, xy[w]])
                if _crosses_box(seg, tree, polys):
                    continue
                # no other corner strictly inside the segment
                between = idx[_points_on_segment(xy[idx], p, xy[w])]
                if np.any((between != v) & (between != w)):
                    continue
                pairs.add((min(v, int(w)), max(v, int(w))))
                break
    und = np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)
    src = np.concatenate([und[:, 0], und[:, 1]])
    dst = np.concatenate([und[:, 1], und[:, 0]])
    o = np.lexsort((dst, src))
    src, dst = src[o], dst[o]
    length = np.hypot(*(xy[dst] - xy[src]).T)
    return xy, src, dst, length, node_box


#: fields up to this many nodes are searched in numpy, larger ones with scipy (whose import,
#: 0.4-0.5 s, then pays for itself): near_points, n_groups
_NUMPY_MAX_NODES = 3000


def near_points(xy: np.ndarray, radius_m: float) -> list[np.ndarray]:
    """For each point, the indices (ascending) of the points within ``radius_m`` of it, itself
    included (and any a rounding error beyond): scipy's ``cKDTree.query_ball_point``, on a
    square grid of ``radius_m`` cells in numpy up to ``_NUMPY_MAX_NODES`` points (importing
    scipy.spatial took 0.4-0.5 s of every mock vehicle's start).

    Parameters
    ----------
    xy : ndarray, shape (N, 2)
        Points, metres.
    radius_m : float
        The search radius, > 0.

    Returns
    -------
    list of ndarray of int64
        ``near[i]``: the points ``j`` with ``|xy[j] - xy[i]| <= radius_m``, ascending.
    """
    n = len(xy)
    if n == 0:
        return []
    if n > _NUMPY_MAX_NODES:     # there the import pays for itself (16k points: 0.09 s, 0.45 here)
        from scipy.spatial import cKDTree

        return [np.asarray(v, dtype=np.int64)
                for v in cKDTree(xy).query_ball_point(xy, radius_m, return_sorted=True)]
    # cells a hair wider than the radius: with cells of exactly radius_m, two points
    # radius_m apart could round into cells two apart and never meet
    cell = np.floor((xy - xy.min(axis=0)) / (radius_m * (1 + 1e-6))).astype(np.int64)
    width = int(cell[:, 1].max()) + 3
    key = (cell[:, 0] + 1) * width + (cell[:, 1] + 1)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    uniq, first = np.unique(ks, return_index=True)
    bucket = {int(k): order[f:f2] for k, f, f2 in zip(uniq, first, list(first[1:]) + [n],
                                                       strict=True)}
    r2 = radius_m * radius_m * (1 + 1e-9)   # a hair wide: callers filter on the distance
    empty = np.empty(0, dtype=np.int64)
    out: list[np.ndarray] = []
    for i in range(n):
        k = int(key[i])
        cand = np.concatenate([bucket.get(k + dx * width + dy, empty)
                               for dx in (-1, 0, 1) for dy in (-1, 0, 1)])
        d = xy[cand] - xy[i]
        out.append(np.sort(cand[(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) <= r2]))
    return out


def _crosses_box(seg: LineString, tree: shapely.STRtree, polys: list[Polygon]) -> bool:
    return any(seg.relate_pattern(polys[int(j)], "T********") for j in tree.query(seg))


def _points_on_segment(xy: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    L2 = float(ab @ ab)
    t = ((xy - a) @ ab) / L2
    proj = a + np.outer(t, ab)
    d = np.hypot(*(xy - proj).T)
    return np.nonzero((t > 1e-9) & (t < 1 - 1e-9) & (d < 1e-6))[0]


def _make_field(boxes: Sequence[Box], frame: LocalFrame, name: str, source: str,
                mud: Sequence[MudPatch] = (), interests: Sequence[Interest] = (),
                boundary: tuple[tuple[float, float], ...] = (), max_link_m: float = 6.0) -> Field:
    xy, src, dst, length, node_box = build_graph(boxes, max_link_m, source)
    f = Field(tuple(boxes), xy, src, dst, length, tuple(mud), tuple(interests), frame, name,
              boundary, node_box)
    _check_connected(f, source)
    return f


def n_groups(n_nodes: int, src: np.ndarray, dst: np.ndarray) -> int:
    """The number of strongly connected groups of the directed graph ``src -> dst``.

    Up to ``_NUMPY_MAX_NODES`` nodes with every edge both ways (build_graph's graphs), by label
    propagation in numpy (importing scipy.sparse took 0.4 s of every mock vehicle's start);
    otherwise scipy's ``connected_components``.

    Parameters
    ----------
    n_nodes : int
        Number of nodes.
    src, dst : ndarray of int
        The directed edges.

    Returns
    -------
    int
        The number of groups (1: every node reaches every other).
    """
    src = np.asarray(src, dtype=np.int64)
    dst = np.asarray(dst, dtype=np.int64)
    fwd = np.unique(src * n_nodes + dst)
    if n_nodes <= _NUMPY_MAX_NODES and np.array_equal(fwd, np.unique(dst * n_nodes + src)):
        lab = np.arange(n_nodes)
        while True:            # each node takes its least neighbour's label, then jumps
            new = lab.copy()
            np.minimum.at(new, src, lab[dst])
            new = new[new]
            if np.array_equal(new, lab):
                return int(np.unique(lab).size)
            lab = new
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    g = csr_matrix((np.ones(len(src)), (src, dst)), shape=(n_nodes, n_nodes))
    return int(connected_components(g, directed=True, connection="strong")[0])


def _check_connected(f: Field, source: str) -> None:
    ncomp = n_groups(f.n_nodes, f.src, f.dst)
    if ncomp != 1:
        raise FieldError(source, "rows", f"the rows make {ncomp} separate groups that no edge "
                         "joins (gaps wider than max_link_m?); a UGV could not reach them all")


def grid_field(rows: int, cols: int, box_l_m: float = 10.0, box_w_m: float = 2.0,
               gap_m: float = 1.0, origin: tuple[float, float] = DEFAULT_ORIGIN,
               mud: Sequence[MudPatch] = (), interests: Sequence[Interest] = (),
               angle_deg: float = 0.0, missing: float = 0.0, seed: int = 0) -> Field:
    """A regular field of ``rows`` x ``cols`` boxes, built in local metres (no geodesy).

    Boxes are ``box_l_m`` long (east) and ``box_w_m`` wide (north), ``gap_m`` apart, and the
    field is centred on the frame origin. Node 0 is the top-left corner.

    ``angle_deg`` turns the whole grid counter-clockwise about the origin (rows not aligned
    with east); ``missing`` leaves out that share of the boxes, drawn with ``seed`` (a field
    with gaps; the rest must stay connected).

    Examples
    --------
    >>> f = grid_field(4, 4)
    >>> f.n_nodes, f.n_edges
    (64, 224)
    """
    if rows < 1 or cols < 1:
        raise FieldError("--grid", "RxC", "needs at least one row and one column")
    check_box_count(rows, cols)      # before anything is allocated
    if min(box_l_m, box_w_m) <= 0 or gap_m <= 0:
        raise FieldError("--grid", "--box/--gap", "box sizes and gap must be > 0")
    if not (math.isfinite(angle_deg) and -360.0 <= angle_deg <= 360.0):
        raise FieldError("--grid", "--angle", f"must be an angle in degrees, not {angle_deg}")
    if not (math.isfinite(missing) and 0.0 <= missing < 1.0):
        raise FieldError("--grid", "--missing", f"must be a share in [0, 1), not {missing}")
    width = cols * box_l_m + (cols - 1) * gap_m
    height = rows * box_w_m + (rows - 1) * gap_m
    x0, y0 = -width / 2, height / 2
    keep = _kept_boxes(rows * cols, missing, seed)
    ca, sa = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))

    def turn(x: float, y: float) -> tuple[float, float]:
        return (x, y) if angle_deg == 0.0 else (x * ca - y * sa, x * sa + y * ca)

    boxes: list[Box] = []
    for r in range(rows):
        for c in range(cols):
            if not keep[r * cols + c]:
                continue
            xl = x0 + c * (box_l_m + gap_m)
            yt = y0 - r * (box_w_m + gap_m)
            corners = ((xl, yt), (xl + box_l_m, yt), (xl + box_l_m, yt - box_w_m),
                       (xl, yt - box_w_m))
            boxes.append(Box(len(boxes), tuple(turn(x, y) for x, y in corners)))
    link = max(gap_m * 1.5, 1e-3) + 1e-6
    name = f"grid {rows}x{cols}"
    if angle_deg:
        name += f" at {angle_deg:g} deg"
    if missing:
        name += f", {missing:.0%} missing (seed {seed})"
    return _make_field(boxes, LocalFrame(*origin), name, "--grid", mud, interests,
                       max_link_m=link)


def _kept_boxes(n: int, missing: float, seed: int) -> np.ndarray:
    """Which of n boxes stay: ``round(missing * n)`` left out at random (``seed``)."""
    keep = np.ones(n, dtype=bool)
    k = int(round(missing * n))
    if k >= n:
        raise FieldError("--grid", "--missing", f"leaves none of the {n} boxes")
    if k:
        keep[np.random.default_rng(seed).choice(n, size=k, replace=False)] = False
    return keep


def check_box_count(rows: int, cols: int, source: str = "--grid") -> None:
    """Refuse a grid of more than :data:`MAX_BOXES` boxes before anything is allocated.

    Raises
    ------
    FieldError
        One line: the box count asked for and the limit.
    """
    if rows * cols > MAX_BOXES:
        raise FieldError(source, "", f"{rows} x {cols} = {rows * cols} boxes is more than "
                         f"the {MAX_BOXES} a field may have")


def grid_geojson(rows: int, cols: int, box_l_m: float = 10.0, box_w_m: float = 2.0,
                 gap_m: float = 1.0, origin: tuple[float, float] = DEFAULT_ORIGIN,
                 angle_deg: float = 0.0, missing: float = 0.0, seed: int = 0) -> dict[str, Any]:
    """The GeoJSON of a regular grid field (see :func:`grid_field`).

    Raises
    ------
    FieldError
        More than :data:`MAX_BOXES` boxes (checked before anything is built).
    """
    check_box_count(rows, cols, "--rows/--cols")
    return grid_field(rows, cols, box_l_m, box_w_m, gap_m, origin, angle_deg=angle_deg,
                      missing=missing, seed=seed).to_geojson()


# --------------------------------------------------------------------------------------------
# GeoJSON loading


def load_field(path: str | Path, origin: tuple[float, float] | None = None,
               max_link_m: float = 6.0) -> Field:
    """Load a field from a GeoJSON file.

    Raises
    ------
    FieldError
        One line naming the file, the feature and the problem.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_FIELD_FILE_BYTES:
            raise FieldError(str(p), "", f"{size} bytes is more than the "
                             f"{MAX_FIELD_FILE_BYTES // (1024 * 1024)} MiB a field file may have")
        data = p.read_bytes()
    except OSError as e:
        raise FieldError(str(p), "", f"cannot read: {e.strerror or e}") from None
    # bound the parse before it starts: json.loads of a million features takes gigabytes
    n_feat = data.count(b'"Feature"')
    if n_feat > MAX_FEATURES:
        raise FieldError(str(p), "features", f"{n_feat} features is more than the "
                         f"{MAX_FEATURES} a field file may have (at most {MAX_BOXES} rows)")
    n_arr = data.count(b"[")
    if n_arr > MAX_JSON_ARRAYS:
        raise FieldError(str(p), "", f"{n_arr} JSON arrays (coordinates) is more than the "
                         f"{MAX_JSON_ARRAYS} a field file may have")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise FieldError(str(p), "", "not GeoJSON: not UTF-8 text") from None
    del data
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise FieldError(str(p), f"line {e.lineno} column {e.colno}",
                         f"not GeoJSON: invalid JSON ({e.msg})") from None
    except RecursionError:
        raise FieldError(str(p), "", "not GeoJSON: JSON nested too deeply") from None
    del text
    return parse_field(doc, str(p), origin, max_link_m)


def file_origin(doc: Any) -> tuple[float, float] | None:
    """The frame origin a field document carries, as (lat, lon), or None.

    Read from the foreign member ``"fieldgw": {"origin": [lat, lon]}``; files written before
    it carried the origin in a top-level ``properties`` member (not RFC 7946), still read.
    """
    if not isinstance(doc, dict):
        return None
    for member in (FOREIGN_MEMBER, "properties"):
        m = doc.get(member)
        o = m.get("origin") if isinstance(m, dict) else None
        if isinstance(o, list) and len(o) == 2 and all(map(_num, o)) \
                and -90 <= o[0] <= 90 and -180 <= o[1] <= 180:
            return (float(o[0]), float(o[1]))
    return None


def _num(v: Any) -> TypeGuard[float]:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _lonlat_ring(geom: Any, src: str, where: str) -> list[tuple[float, float]]:
    if not isinstance(geom, dict) or geom.get("type") != "Polygon":
        raise FieldError(src, where, "geometry must be a Polygon")
    coords = geom.get("coordinates")
    if not isinstance(coords, list) or not coords or not isinstance(coords[0], list):
        raise FieldError(src, where, "Polygon has no coordinates")
    ring = coords[0]
    if len(ring) > MAX_RING_VERTICES:
        raise FieldError(src, where, f"{len(ring)} vertices is more than the "
                         f"{MAX_RING_VERTICES} a polygon may have")
    out = []
    for i, c in enumerate(ring):
        if not isinstance(c, list) or len(c) < 2 or not _num(c[0]) or not _num(c[1]):
            raise FieldError(src, f"{where} vertex {i}", f"coordinate {c!r} is not a finite "
                             "[lon, lat] pair")
        lon, lat = float(c[0]), float(c[1])
        if not (-180 <= lon <= 180 and -90 <= lat <= 90):
            raise FieldError(src, f"{where} vertex {i}", f"[{lon}, {lat}] is out of range "
                             "(lon -180..180, lat -90..90; GeoJSON is [lon, lat])")
        out.append((lon, lat))
    if len(out) >= 2 and out[0] == out[-1]:
        out = out[:-1]
    return out


def parse_field(doc: Any, source: str = "<field>", origin: tuple[float, float] | None = None,
                max_link_m: float = 6.0) -> Field:
    """Build a field from a parsed GeoJSON document (see :func:`load_field`)."""
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise FieldError(source, "", "not GeoJSON: expected a FeatureCollection")
    feats = doc.get("features")
    if not isinstance(feats, list):
        raise FieldError(source, "features", "missing or not a list")
    if len(feats) > MAX_FEATURES:
        raise FieldError(source, "features", f"{len(feats)} features is more than the "
                         f"{MAX_FEATURES} a field file may have (at most {MAX_BOXES} rows)")
    rings: list[tuple[int, str, list[tuple[float, float]], dict[str, Any]]] = []
    points: list[tuple[int, tuple[float, float], dict[str, Any]]] = []
    for i, ft in enumerate(feats):
        where = f"feature {i}"
        if not isinstance(ft, dict) or ft.get("type") != "Feature":
            raise FieldError(source, where, "not a GeoJSON Feature")
        props = ft.get("properties") or {}
        if not isinstance(props, dict):
            raise FieldError(source, where, "properties must be an object")
        kind = props.get("kind")
        if kind not in ("row", "mud", "interest", "boundary"):
            raise FieldError(source, where, f"properties.kind must be row, mud, interest or "
                             f"boundary, not {kind!r}")
        geom = ft.get("geometry")
        if kind == "interest" and isinstance(geom, dict) and geom.get("type") == "Point":
            c = geom.get("coordinates")
            if not isinstance(c, list) or len(c) < 2 or not _num(c[0]) or not _num(c[1]) \
                    or not (-180 <= c[0] <= 180 and -90 <= c[1] <= 90):
                raise FieldError(source, where, f"Point coordinate {c!r} is not a valid [lon, lat]")
            points.append((i, (float(c[0]), float(c[1])), props))
            continue
        rings.append((i, str(kind), _lonlat_ring(geom, source, where), props))
    row_rings = [r for r in rings if r[1] == "row"]
    if not row_rings:
        raise FieldError(source, "features", "no 'row' features: a field needs plant rows")
    if len(row_rings) > MAX_BOXES:
        raise FieldError(source, "features", f"{len(row_rings)} row features is more than the "
                         f"{MAX_BOXES} a field may have")
    if origin is None:
        origin = file_origin(doc)
    if origin is None:
        # the centre of the row corners (right across the 180th meridian and near the poles)
        allc = np.array([c for r in row_rings for c in r[2]])
        origin = mean_origin(allc[:, 1], allc[:, 0])
    frame = LocalFrame(origin[0], origin[1])

    def to_m(ring: list[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
        lon = np.array([c[0] for c in ring])
        lat = np.array([c[1] for c in ring])
        x, y = frame.to_enu(lat, lon)
        return tuple((float(a), float(b)) for a, b in zip(x, y, strict=True))

    boxes: list[Box] = []
    mud: list[MudPatch] = []
    interests: list[Interest] = []
    boundary: tuple[tuple[float, float], ...] = ()
    for i, kind, ring, props in rings:
        where = f"feature {i} ({kind})"
        pts = to_m(ring)
        if kind == "row":
            if len(pts) != 4:
                raise FieldError(source, where, f"a row box needs 4 corners, it has {len(pts)}")
        elif len(pts) < 3:
            raise FieldError(source, where, "a polygon needs at least 3 corners")
        if len({(round(x, 4), round(y, 4)) for x, y in pts}) < len(pts):
            raise FieldError(source, where, "polygon is degenerate (repeated corners)")
        poly = Polygon(pts)
        if not poly.is_valid:
            raise FieldError(source, where, f"polygon is self-intersecting or invalid "
                             f"({shapely.is_valid_reason(poly)})")
        if poly.area < _MIN_BOX_AREA_M2:
            raise FieldError(source, where, f"polygon is degenerate (area {poly.area:.3g} m^2)")
        if kind == "row":
            rid = props.get("row_id", len(boxes))
            boxes.append(Box(int(rid) if _num(rid) else len(boxes), pts))
        elif kind == "mud":
            sev = props.get("severity")
            if not _num(sev) or sev < 0 or sev > 50:
                raise FieldError(source, where, f"properties.severity must be a number in "
                                 f"0..50, not {sev!r}")
            mud.append(MudPatch(len(mud), pts, float(sev)))
        elif kind == "interest":
            w = props.get("weight")
            if not _num(w) or w <= 0:
                raise FieldError(source, where, f"properties.weight must be > 0, not {w!r}")
            interests.append(Interest(pts, float(w)))
        else:
            boundary = pts
    for i, (lon, lat), props in points:
        where = f"feature {i} (interest)"
        w, r = props.get("weight"), props.get("radius_m")
        if not _num(w) or w <= 0:
            raise FieldError(source, where, f"properties.weight must be > 0, not {w!r}")
        if not _num(r) or r <= 0:
            raise FieldError(source, where, f"a Point interest needs properties.radius_m > 0, "
                             f"not {r!r}")
        x, y = frame.to_enu(lat, lon)
        interests.append(Interest(((float(x), float(y)),), float(w), float(r)))
    polys = [Polygon(b.corners_m) for b in boxes]
    tree = shapely.STRtree(polys)
    for a, pa in enumerate(polys):
        for b in tree.query(pa):
            if int(b) > a and pa.intersection(polys[int(b)]).area > 1e-6:
                ia = row_rings[a][0]
                ib = row_rings[int(b)][0]
                raise FieldError(source, f"feature {ib} (row)", f"row box overlaps the row box "
                                 f"of feature {ia}")
    f = _make_field(boxes, frame, Path(source).name, source, mud, interests, boundary,
                    max_link_m)
    if f.interests and not np.any(f.phi() > 0):
        raise FieldError(source, "interest", "no node lies in any interest area: nothing to cover")
    return f


def point_in_field(f: Field, x_m: float, y_m: float, margin_m: float) -> bool:
    """True if a point lies within ``margin_m`` of the nodes' bounding box."""
    lo = f.xy_m.min(axis=0) - margin_m
    hi = f.xy_m.max(axis=0) + margin_m
    return bool(lo[0] <= x_m <= hi[0] and lo[1] <= y_m <= hi[1])


