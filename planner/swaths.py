"""Row boxes as swaths: their long sides, the edges that drive them, and the field's row axis.

A row box counts as covered (``coverage = "rows"``) once one of its two long sides has been
driven end to end, in either direction, as a swath is in Fields2Cover. On the graph a long
side is one edge each way between two corners of the box (:func:`long_sides`).

The row axis (:func:`row_angle`) is the direction of the boxes' long sides; rows of nodes
along it (:func:`axis_rows`) are what the lawnmower sweeps, also on fields whose rows are not
aligned with east.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

from planner.field import Field

__all__ = ["long_sides", "swath_box", "row_angle", "axis_rows", "box_rows"]


@lru_cache(maxsize=16)
def _sides(f: Field) -> np.ndarray:
    corners = np.array([c for b in f.boxes for c in b.corners_m], dtype=float).reshape(-1, 4, 2)
    if corners.size == 0:
        return np.zeros((0, 2, 2), dtype=np.int64)
    _, idx = cKDTree(f.xy_m).query(corners.reshape(-1, 2))
    ids = np.asarray(idx, dtype=np.int64).reshape(-1, 4)
    la = np.hypot(*(corners[:, 1] - corners[:, 0]).T)
    lb = np.hypot(*(corners[:, 2] - corners[:, 1]).T)
    a_long = la >= lb
    out = np.empty((len(ids), 2, 2), dtype=np.int64)
    out[a_long] = np.stack([ids[a_long][:, [0, 1]], ids[a_long][:, [2, 3]]], axis=1)
    out[~a_long] = np.stack([ids[~a_long][:, [1, 2]], ids[~a_long][:, [3, 0]]], axis=1)
    return out


def long_sides(f: Field) -> np.ndarray:
    """Node pairs of the two long sides of every box, shape (B, 2, 2)."""
    return _sides(f)


@lru_cache(maxsize=16)
def _swath_box(f: Field) -> np.ndarray:
    out = np.full(f.n_edges, -1, dtype=np.int64)
    for b, sides in enumerate(_sides(f)):
        for a, c in sides:
            for u, v in ((a, c), (c, a)):
                e = f.edge_index(int(u), int(v))
                if e >= 0:
                    out[e] = b
    return out


def swath_box(f: Field) -> np.ndarray:
    """Per directed edge: the box whose long side it drives (-1: none)."""
    return _swath_box(f)


def row_angle(f: Field) -> float:
    """Direction of the rows (radians from east, in [-pi/2, pi/2)): the median direction of
    the boxes' long sides (0 on a field with no boxes)."""
    s = _sides(f)
    if len(s) == 0:
        return 0.0
    d = f.xy_m[s[:, 0, 1]] - f.xy_m[s[:, 0, 0]]
    ang = np.arctan2(d[:, 1], d[:, 0])
    # directions modulo pi, averaged on the doubled-angle circle
    a2 = np.angle(np.mean(np.exp(2j * ang))) / 2
    return float((a2 + math.pi / 2) % math.pi - math.pi / 2)


def _along_across(f: Field) -> tuple[np.ndarray, np.ndarray]:
    a = row_angle(f)
    c, s = math.cos(a), math.sin(a)
    x, y = f.xy_m[:, 0], f.xy_m[:, 1]
    return x * c + y * s, -x * s + y * c


def axis_rows(f: Field, tol_m: float = 0.3) -> list[np.ndarray]:
    """Nodes grouped into rows along the row axis, from the top (most "north" across the
    rows) down; each row ordered along the axis (west to east when the angle is 0)."""
    along, across = _along_across(f)
    order = np.argsort(-across, kind="stable")
    rows: list[list[int]] = []
    ref = math.inf
    for v in order:
        if ref - across[v] > tol_m:
            rows.append([])
            ref = across[v]
        rows[-1].append(int(v))
    return [np.array(sorted(r, key=lambda v: along[v]), dtype=np.int64) for r in rows]


def box_rows(f: Field, tol_m: float = 0.3) -> list[list[int]]:
    """Boxes grouped into rows along the row axis (top first), each ordered along it."""
    s = _sides(f)
    if len(s) == 0:
        return []
    along, across = _along_across(f)
    mid_across = across[s.reshape(len(s), -1)].mean(axis=1)
    mid_along = along[s.reshape(len(s), -1)].mean(axis=1)
    order = np.argsort(-mid_across, kind="stable")
    rows: list[list[int]] = []
    ref = math.inf
    for b in order:
        if ref - mid_across[b] > tol_m:
            rows.append([])
            ref = mid_across[b]
        rows[-1].append(int(b))
    return [sorted(r, key=lambda b: mid_along[b]) for r in rows]
