"""Edge weights of Eq. 1-3, rebuilt from the base lengths at every step, and the safety sets.

c = c0 + mud (Eq. 3) + look-ahead (Eq. 2) + obstacle (Eq. 1); see DESIGN.md section 1.

- Mud: ``beta * exp(T)`` on every edge that intersects a patch (the largest T if several).
- Obstacle: the edge an obstacle is on (the nearest edge within ``obstacle_snap_m``; of
  equally near edges the one best aligned with its motion, then the lowest index) gets
  ``P = alpha * exp(v^2 / v0^2)`` in both directions.
- Look-ahead: from the head of that edge (in the direction of motion), the N edges that best
  continue the motion (within 45 degrees of it) get ``P * exp(-d / d0)``, in both directions,
  where d sums the pre-obstacle weights (c0 + mud) from the obstacle's edge to that edge,
  both inclusive.

Safety sets: ``blocked`` holds every edge an obstacle is on or will be on within the
look-ahead (both directions); ``danger`` holds the nodes on those edges and every node
closer than ``clearance_m`` to an obstacle or to its predicted path.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from planner.field import Field
from planner.model import MudPatch, Obstacle, Params

__all__ = ["EdgeWeights", "edge_weights", "mud_penalty", "obstacle_path", "obstacle_factor",
           "COS_CONTINUE"]

#: A look-ahead edge continues the motion if its direction is within 45 degrees of it.
COS_CONTINUE = math.cos(math.radians(45)) - 1e-9
_EXP_CAP = 700.0


@dataclass(frozen=True, eq=False)
class EdgeWeights:
    """The weights of one planning step.

    Attributes
    ----------
    c : ndarray (E,)
        Total weight of each edge.
    pre : ndarray (E,)
        Pre-obstacle weight, c0 + mud.
    blocked : ndarray of bool (E,)
        Edges an obstacle is on or will be on within the look-ahead.
    danger : ndarray of bool (V,)
        Nodes a UGV must not enter (and should leave).
    key : bytes
        Digest of ``c``: equal keys mean equal weights (the fast planner's J cache key).
    penalty : ndarray (E,)
        The part of each weight above its base length, c - c0 (the driven-edge penalty).
    """

    c: np.ndarray
    pre: np.ndarray
    blocked: np.ndarray
    danger: np.ndarray
    key: bytes
    penalty: np.ndarray


def obstacle_factor(speed_mps: float, p: Params) -> float:
    """P = alpha * exp(v_obs^2 / v0^2) of Eq. 1 (the exponent capped to stay finite)."""
    return p.alpha * math.exp(min(speed_mps ** 2 / p.v0_mps ** 2, _EXP_CAP))


def mud_penalty(f: Field, mud: Sequence[MudPatch], p: Params) -> np.ndarray:
    """Eq. 3 on every edge: ``beta * exp(T)`` for the worst patch the edge intersects."""
    out = np.zeros(f.n_edges)
    if not mud:
        return out
    worst = np.full(f.n_edges, -np.inf)
    geoms = f.edge_geoms
    for m in mud:
        hit = shapely.intersects(geoms, Polygon(m.polygon_m))
        worst[hit] = np.maximum(worst[hit], m.severity)
    has = np.isfinite(worst)
    out[has] = p.beta * np.exp(worst[has])
    return out


def _snap(f: Field, o: Obstacle, p: Params) -> int:
    """Directed edge index the obstacle is on, or -1."""
    a = f.xy_m[f.src]
    b = f.xy_m[f.dst]
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    q = np.array([o.x_m, o.y_m])
    t = np.clip(np.einsum("ij,ij->i", q - a, ab) / L2, 0.0, 1.0)
    proj = a + ab * t[:, None]
    d = np.hypot(proj[:, 0] - q[0], proj[:, 1] - q[1])
    und = f.src < f.dst
    d = np.where(und, d, np.inf)
    dmin = float(d.min())
    if dmin > p.obstacle_snap_m:
        return -1
    cand = np.nonzero(d <= dmin + 1e-6)[0]
    speed = o.speed_mps
    if speed >= p.min_obstacle_speed_mps and len(cand) > 1:
        vel = np.array([o.vx_mps, o.vy_mps]) / speed
        cos = np.abs(ab[cand] @ vel) / np.sqrt(L2[cand])
        best = cand[np.lexsort((cand, -np.round(cos, 9)))]
        e = int(best[0])
    else:
        e = int(cand[0])
    if speed >= p.min_obstacle_speed_mps and float(ab[e] @ np.array([o.vx_mps, o.vy_mps])) < 0:
        e = int(f.reverse_edge[e])
    return e


def obstacle_path(f: Field, o: Obstacle, pre: np.ndarray, p: Params) -> list[tuple[int, float]]:
    """The obstacle's edge and its look-ahead edges with their penalty factors.

    Returns
    -------
    list of (edge index, factor)
        First the obstacle's own edge with factor 1, then up to N continuation edges with
        ``exp(-d_edge / d0)``. Empty if the obstacle is on no edge.
    """
    e0 = _snap(f, o, p)
    if e0 < 0:
        return []
    out = [(e0, 1.0)]
    speed = o.speed_mps
    if speed < p.min_obstacle_speed_mps:
        return out
    vel = np.array([o.vx_mps, o.vy_mps]) / speed
    d = float(pre[e0])
    used = {int(f.undirected_id[e0])}
    head = int(f.dst[e0])
    for _ in range(int(p.n_lookahead)):
        lo, hi = int(f.out_ptr[head]), int(f.out_ptr[head + 1])
        best, best_cos = -1, COS_CONTINUE
        for e in range(lo, hi):
            if int(f.undirected_id[e]) in used:
                continue
            vec = f.xy_m[f.dst[e]] - f.xy_m[head]
            cos = float(vec @ vel) / float(np.hypot(*vec))
            if cos > best_cos + 1e-12:
                best, best_cos = e, cos
        if best < 0:
            break
        d += float(pre[best])
        out.append((best, math.exp(-d / p.d0_m)))
        used.add(int(f.undirected_id[best]))
        head = int(f.dst[best])
    return out


def edge_weights(f: Field, obstacles: Sequence[Obstacle], mud: Sequence[MudPatch] | np.ndarray,
                 p: Params) -> EdgeWeights:
    """Weights and safety sets for one step.

    Parameters
    ----------
    f : Field
    obstacles : sequence of Obstacle
        The obstacles currently known (ENU position and velocity).
    mud : sequence of MudPatch, or ndarray (E,)
        Mud patches, or their precomputed :func:`mud_penalty` (the patches change rarely).
    p : Params
    """
    mud_pen = mud if isinstance(mud, np.ndarray) else mud_penalty(f, mud, p)
    pre = f.length_m + mud_pen
    c = pre.copy()
    blocked = np.zeros(f.n_edges, dtype=bool)
    danger = np.zeros(f.n_nodes, dtype=bool)
    rev = f.reverse_edge
    for o in obstacles:
        P = obstacle_factor(o.speed_mps, p)
        path = obstacle_path(f, o, pre, p)
        for e, fac in path:
            c[e] += P * fac
            c[rev[e]] += P * fac
            blocked[e] = blocked[rev[e]] = True
            danger[f.src[e]] = danger[f.dst[e]] = True
        # nodes near the obstacle or its predicted path
        segs = [((o.x_m, o.y_m), (o.x_m, o.y_m))]
        segs += [(tuple(f.xy_m[f.src[e]]), tuple(f.xy_m[f.dst[e]])) for e, _ in path]
        for a, b in segs:
            danger |= _near_segment(f.xy_m, np.array(a), np.array(b), p.clearance_m)
    key = hashlib.blake2b(c.tobytes(), digest_size=16).digest()
    return EdgeWeights(c, pre, blocked, danger, key, c - f.length_m)


def _near_segment(xy: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    ab = b - a
    L2 = float(ab @ ab)
    if L2 == 0:
        d = np.hypot(xy[:, 0] - a[0], xy[:, 1] - a[1])
    else:
        t = np.clip(((xy - a) @ ab) / L2, 0, 1)
        proj = a + np.outer(t, ab)
        d = np.hypot(xy[:, 0] - proj[:, 0], xy[:, 1] - proj[:, 1])
    return np.asarray(d < r - 1e-9)
