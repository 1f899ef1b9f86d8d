"""The live survey: noisy row detections from the UAV merged into a field.

A survey UAV reports every plant row it detects as a box (FIELD_ROW_BOX: a row id, four
corners, a confidence). Detections are noisy: the same row is seen again from overlapping
passes (under the same id or another), its corners jitter, some rows are missed, and false
boxes of low confidence appear. :class:`RowMerger` turns them into one box per row and builds
the field's graph with the same builder as a field file (:func:`planner.field.build_graph`),
so perfect detections give exactly the graph of the field file they came from.

The rules (docs/field-file.md, "The live survey"):

- a detection below ``min_confidence`` is counted and ignored; so is one that is not a
  simple quadrilateral of finite corners with sides of at most ``max_side_m``;
- a detection is the same row as a held one if it has the same row id and overlaps it, or if
  its IoU with it is above ``merge_iou``; the row's corners are then the confidence-weighted
  mean of its detections, corners matched by position (not by their order in the message);
- any other detection starts a new row; when the field is built, rows that overlap are
  resolved by weight (the sum of their detections' confidences): the heavier row stays, the
  lighter is clipped clear of it (``clip_gap_m`` away) if most of it remains, else dropped;
- rows that no edge joins to the main group (a false box far off the field) are left out;
  so the field built is always one connected graph, of at most :data:`MAX_BOXES` rows.

Rows that arrive after the mission started make a new graph in which node numbers change;
:func:`carry_nodes` maps nodes of the old graph onto the new one by position (visited nodes
stay visited).

Pure: no I/O, no clock, no randomness.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import shapely
from shapely.geometry import Polygon

from planner.errors import FieldError, InputError
from planner.field import MAX_BOXES, Field, _check_connected, build_graph
from planner.geo import LocalFrame
from planner.model import Box, Interest, MudPatch

__all__ = ["RowMerger", "MergeParams", "Detection", "carry_nodes", "OUTCOMES"]

#: What :meth:`RowMerger.add` can answer, and the counter keys of :attr:`RowMerger.counts`.
OUTCOMES = ("new", "merged", "low_confidence", "invalid", "cap")

_OVERLAP_M2 = 1e-6       # the overlap parse_field refuses between row boxes


class Detection(Protocol):
    """Anything with a row id, four corners in ENU metres and a confidence
    (``adapters.events.RowBox`` is one)."""

    @property
    def row_id(self) -> int: ...

    @property
    def corners_m(self) -> Sequence[tuple[float, float]]: ...

    @property
    def confidence(self) -> float: ...


@dataclass(frozen=True)
class MergeParams:
    """How detections are merged (the ``mission.row_merge_iou`` and
    ``mission.min_row_confidence`` keys, and the field builder's ``max_link_m``).

    Attributes
    ----------
    merge_iou : float
        A detection whose IoU with a held row is above this is that row (0..1; 1: only the
        same row id merges).
    min_confidence : float
        Detections below this confidence are counted and ignored.
    max_link_m : float
        Longest edge across a gap between rows (as for a field file).
    max_rows : int
        The most rows held (further new rows are counted as ``cap``).
    max_side_m : float
        A detection with a longer side is no plant row (counted as ``invalid``).
    clip_gap_m : float
        A row clipped clear of a heavier one keeps this distance from it.
    min_clip_keep : float
        A clipped row is kept only if at least this share of its area remains.
    seed_weight : float
        Weight of a row from a field file, as that many full-confidence detections.
    """

    merge_iou: float = 0.5
    min_confidence: float = 0.5
    max_link_m: float = 6.0
    max_rows: int = MAX_BOXES
    max_side_m: float = 1000.0
    clip_gap_m: float = 0.3
    min_clip_keep: float = 0.5
    seed_weight: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.merge_iou <= 1.0:
            raise InputError("survey", "row_merge_iou", f"must be in 0..1, not {self.merge_iou}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise InputError("survey", "min_row_confidence",
                             f"must be in 0..1, not {self.min_confidence}")
        if not (self.max_link_m > 0 and self.max_side_m > 0 and self.clip_gap_m >= 0
                and 0 < self.min_clip_keep <= 1 and self.seed_weight > 0):
            raise InputError("survey", "merge parameters", "out of range")
        if not 1 <= self.max_rows <= MAX_BOXES:
            raise InputError("survey", "max_rows", f"must be in 1..{MAX_BOXES}")


@dataclass
class _Row:
    """One merged row: the weighted mean of its detections' corners (counterclockwise)."""

    row_id: int
    corners: np.ndarray          # (4, 2)
    weight: float                # sum of the detections' confidences
    n: int
    seq: int                     # creation order (ties)
    seeded: bool = False

    def polygon(self) -> Polygon:
        return Polygon(self.corners)


def _ccw(c: np.ndarray) -> np.ndarray:
    x, y = c[:, 0], c[:, 1]
    area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
    return c if area2 >= 0 else c[::-1].copy()


def _match_corners(ref: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``c`` (counterclockwise) cycled so that its corners face those of ``ref``."""
    best, best_d = c, math.inf
    for k in range(4):
        r = np.roll(c, -k, axis=0)
        d = float(((r - ref) ** 2).sum())
        if d < best_d:
            best, best_d = r, d
    return best


def _iou(a: Polygon, b: Polygon) -> float:
    inter = a.intersection(b).area
    if inter <= 0:
        return 0.0
    return float(inter / (a.area + b.area - inter))


class RowMerger:
    """Merges row detections into rows, and rows into a field (see the module docstring).

    Parameters
    ----------
    params : MergeParams, optional

    Examples
    --------
    >>> from planner.field import grid_field
    >>> g = grid_field(2, 2)
    >>> m = RowMerger()
    >>> for b in g.boxes:
    ...     _ = m.add_box(b.row_id, b.corners_m, 0.9)
    >>> m.add_box(0, g.boxes[0].corners_m, 0.8)
    'merged'
    >>> f = m.field(g.frame)
    >>> f.n_nodes == g.n_nodes and bool((f.src == g.src).all())
    True
    """

    def __init__(self, params: MergeParams | None = None) -> None:
        self.p = params or MergeParams()
        self._rows: list[_Row] = []
        self._by_id: dict[int, int] = {}
        cap = 64
        self._bounds = np.empty((cap, 4))
        #: Detections by outcome (:data:`OUTCOMES`), plus ``id_reused`` (a known row id on a
        #: box that does not overlap that row: merged by position instead).
        self.counts: Counter[str] = Counter()
        #: What the last :meth:`field` left out: ``clipped``, ``dropped_overlap``,
        #: ``isolated`` (rows no edge joins to the main group).
        self.build_counts: Counter[str] = Counter()
        #: Bumped whenever a row is added or its corners move.
        self.version = 0
        #: Bumped only when a row is added (a rebuild changes the graph's shape).
        self.rows_version = 0

    # ------------------------------------------------------------------ input

    @property
    def n_rows(self) -> int:
        """Rows held (before overlaps are resolved)."""
        return len(self._rows)

    def add(self, det: Detection) -> str:
        """Merge one detection (an ``adapters.events.RowBox`` or alike); returns its outcome."""
        return self.add_box(det.row_id, det.corners_m, det.confidence)

    def add_box(self, row_id: int, corners_m: Sequence[Sequence[float]],
                confidence: float) -> str:
        """Merge one detection given by its parts; returns its outcome (:data:`OUTCOMES`)."""
        out = self._add(row_id, corners_m, confidence, seeded=False)
        self.counts[out] += 1
        return out

    def seed(self, f: Field) -> None:
        """Start from the rows of a field file (each weighs ``seed_weight`` detections)."""
        for b in f.boxes:
            self._add(b.row_id, b.corners_m, self.p.seed_weight, seeded=True)

    def _add(self, row_id: int, corners_m: Sequence[Sequence[float]], confidence: float,
             seeded: bool) -> str:
        try:
            conf = float(confidence)
            c = np.asarray(corners_m, dtype=float)
        except (TypeError, ValueError):
            return "invalid"
        if not math.isfinite(conf) or conf < 0:
            return "invalid"
        if not seeded and conf < self.p.min_confidence:
            return "low_confidence"
        if c.shape != (4, 2) or not np.all(np.isfinite(c)):
            return "invalid"
        c = _ccw(c)
        sides = np.hypot(*(np.roll(c, -1, axis=0) - c).T)
        poly = Polygon(c)
        if sides.max() > self.p.max_side_m or not poly.is_valid or poly.area < 0.01:
            return "invalid"
        near = self._overlapping(poly.bounds)
        # the same id, if it overlaps the row held under it
        j = self._by_id.get(int(row_id))
        if j is not None:
            if j in near and self._rows[j].polygon().intersection(poly).area > _OVERLAP_M2:
                return self._merge(j, c, conf)
            self.counts["id_reused"] += 1
        best, best_iou = -1, self.p.merge_iou
        for k in near:
            iou = _iou(self._rows[k].polygon(), poly)
            if iou > best_iou:
                best, best_iou = k, iou
        if best >= 0:
            return self._merge(best, c, conf)
        if len(self._rows) >= self.p.max_rows:
            return "cap"
        k = len(self._rows)
        self._rows.append(_Row(int(row_id), c, conf, 1, k, seeded))
        if k >= len(self._bounds):
            self._bounds = np.concatenate([self._bounds, np.empty_like(self._bounds)])
        self._bounds[k] = poly.bounds
        self._by_id[int(row_id)] = k
        self.version += 1
        self.rows_version += 1
        return "new"

    def _merge(self, k: int, c: np.ndarray, conf: float) -> str:
        r = self._rows[k]
        c = _match_corners(r.corners, c)
        w = r.weight + conf
        mean = (r.corners * r.weight + c * conf) / w if w > 0 else r.corners
        if not Polygon(mean).is_valid:
            return "invalid"
        r.corners, r.weight, r.n = mean, w, r.n + 1
        self._bounds[k] = Polygon(mean).bounds
        self.version += 1
        return "merged"

    def _overlapping(self, bb: tuple[float, float, float, float]) -> list[int]:
        n = len(self._rows)
        if n == 0:
            return []
        b = self._bounds[:n]
        hit = (b[:, 0] <= bb[2]) & (b[:, 2] >= bb[0]) & (b[:, 1] <= bb[3]) & (b[:, 3] >= bb[1])
        return [int(i) for i in np.nonzero(hit)[0]]

    def corners(self) -> list[np.ndarray]:
        """The held rows' corners (copies), before overlaps are resolved."""
        return [r.corners.copy() for r in self._rows]

    def transform(self, fn: Any) -> None:
        """Move every held row into another frame: ``fn((4, 2) metres) -> (4, 2) metres``
        (e.g. from a provisional frame to the field's final one, before the first build)."""
        for k, r in enumerate(self._rows):
            r.corners = _ccw(np.asarray(fn(r.corners), dtype=float))
            self._bounds[k] = Polygon(r.corners).bounds
        self.version += 1

    # ------------------------------------------------------------------ output

    def resolved_boxes(self) -> list[Box]:
        """The held rows with overlaps resolved (heaviest first kept; see module docstring)."""
        return self._resolve()[0]

    def _resolve(self) -> tuple[list[Box], list[float]]:
        self.build_counts = Counter()
        order = sorted(range(len(self._rows)),
                       key=lambda k: (-self._rows[k].weight, self._rows[k].seq))
        kept: list[Polygon] = []
        kb = np.empty((max(len(order), 1), 4))
        boxes: list[Box] = []
        weights: list[float] = []
        for k in order:
            r = self._rows[k]
            poly = r.polygon()
            n = len(kept)
            bb = poly.bounds
            b = kb[:n]
            g = self.p.clip_gap_m
            hit = np.nonzero((b[:, 0] <= bb[2] + g) & (b[:, 2] >= bb[0] - g)
                             & (b[:, 1] <= bb[3] + g) & (b[:, 3] >= bb[1] - g))[0]
            clash = [kept[int(i)] for i in hit
                     if kept[int(i)].intersection(poly).area > _OVERLAP_M2]
            corners = r.corners
            if clash:
                rect = self._clip(poly, [kept[int(i)] for i in hit])
                if rect is None:
                    self.build_counts["dropped_overlap"] += 1
                    continue
                self.build_counts["clipped"] += 1
                corners = rect
                poly = Polygon(rect)
            kept.append(poly)
            kb[n] = poly.bounds
            boxes.append(Box(r.row_id, tuple((float(x), float(y)) for x, y in corners)))
            weights.append(r.weight)
        return boxes, weights

    def _clip(self, poly: Polygon, others: list[Polygon]) -> np.ndarray | None:
        """The largest rectangle of ``poly`` clear of ``others`` by ``clip_gap_m``, or None."""
        rest = poly.difference(shapely.union_all([o.buffer(self.p.clip_gap_m, join_style=2)
                                                  for o in others]))
        parts = [g for g in getattr(rest, "geoms", [rest]) if isinstance(g, Polygon)
                 and not g.is_empty]
        if not parts:
            return None
        piece = max(parts, key=lambda g: g.area)
        rect = piece.minimum_rotated_rectangle
        if not isinstance(rect, Polygon) or rect.area < self.p.min_clip_keep * poly.area:
            return None
        if any(rect.intersection(o).area > _OVERLAP_M2 for o in others):
            return None
        c = np.asarray(rect.exterior.coords[:4], dtype=float)
        return _ccw(c)

    def field(self, frame: LocalFrame, mud: Sequence[MudPatch] = (),
              interests: Sequence[Interest] = (),
              boundary: tuple[tuple[float, float], ...] = (), name: str = "survey") -> Field:
        """The field of the rows held: overlaps resolved, one connected graph.

        Parameters
        ----------
        frame : LocalFrame
            The frame the detections' metres are in (it anchors the field).
        mud, interests, boundary :
            Kept from a field file the survey refines, if any.
        name : str

        Raises
        ------
        FieldError
            No row held yet.
        """
        boxes, weights = self._resolve()
        if not boxes:
            raise FieldError("survey", "rows", "no row box detected yet")
        xy, src, dst, length, node_box = build_graph(boxes, self.p.max_link_m, "survey")
        keep = _main_group(len(boxes), src, dst, node_box, weights)
        if len(keep) < len(boxes):
            self.build_counts["isolated"] += len(boxes) - len(keep)
            boxes = [boxes[i] for i in keep]
            xy, src, dst, length, node_box = build_graph(boxes, self.p.max_link_m, "survey")
        f = Field(tuple(boxes), xy, src, dst, length, tuple(mud), tuple(interests), frame, name,
                  boundary, node_box)
        _check_connected(f, "survey")
        return f

    def summary(self) -> dict[str, Any]:
        """Counters for the status and the recording."""
        return {"rows": self.n_rows, **{k: self.counts.get(k, 0) for k in OUTCOMES},
                "id_reused": self.counts.get("id_reused", 0),
                **{k: self.build_counts.get(k, 0)
                   for k in ("clipped", "dropped_overlap", "isolated")}}


def _main_group(n_boxes: int, src: np.ndarray, dst: np.ndarray, node_box: np.ndarray,
                weight: list[float]) -> list[int]:
    """Indices of the boxes of the heaviest connected group (ties: more boxes, then the
    group of the lowest box index)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    nb = np.asarray(node_box, dtype=np.int64)
    bs, bd = nb[src], nb[dst]
    g = csr_matrix((np.ones(len(bs)), (bs, bd)), shape=(n_boxes, n_boxes))
    ncomp, lab = connected_components(g, directed=False)
    if ncomp == 1:
        return list(range(n_boxes))
    w = np.zeros(ncomp)
    cnt = np.zeros(ncomp)
    first = np.full(ncomp, n_boxes)
    for i in range(n_boxes):
        w[lab[i]] += weight[i]
        cnt[lab[i]] += 1
        first[lab[i]] = min(first[lab[i]], i)
    best = min(range(ncomp), key=lambda c: (-w[c], -cnt[c], first[c]))
    return [i for i in range(n_boxes) if lab[i] == best]


def carry_nodes(old_xy: np.ndarray, new_xy: np.ndarray, nodes: Sequence[int] | np.ndarray,
                max_move_m: float = 1.0) -> tuple[dict[int, int], list[int]]:
    """Map nodes of an old graph onto a new one by position.

    Parameters
    ----------
    old_xy, new_xy : ndarray, shape (V, 2)
        Node positions of the two graphs (the same frame).
    nodes : sequence of int
        Nodes of the old graph to carry (e.g. the visited ones).
    max_move_m : float
        A node whose nearest new node is further than this is lost (its row was dropped or
        moved).

    Returns
    -------
    mapping : dict
        Old node -> new node.
    lost : list of int
        Old nodes with no new node within ``max_move_m``.
    """
    from scipy.spatial import cKDTree

    idx = [int(v) for v in nodes]
    if not idx or len(new_xy) == 0:
        return {}, idx
    d, j = cKDTree(new_xy).query(np.asarray(old_xy)[idx])
    mapping: dict[int, int] = {}
    lost: list[int] = []
    for v, dist, w in zip(idx, np.atleast_1d(d), np.atleast_1d(j), strict=True):
        if dist <= max_move_m:
            mapping[v] = int(w)
        else:
            lost.append(v)
    return mapping, lost
