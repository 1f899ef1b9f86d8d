"""REFERENCE COPY, do not edit: planner/weights.py as it was at commit ec981fc, before the
obstacle functions were batched across obstacles. tests/test_weights_batch.py and
bench/obstacle_weights.py hold the batched implementation against it (results bit for bit).
One change since: _snap takes the rule of issue #18 item 1 (a moving obstacle prefers the
edges within 45 degrees of its motion), the same in planner/weights.py.

The original module docstring follows.

Edge weights of Eq. 1-3, rebuilt from the base lengths at every step, and the safety sets.

c = c0 + mud (Eq. 3) + look-ahead (Eq. 2) + obstacle (Eq. 1); see docs/planner.md.

- Mud: ``beta * exp(T)`` on every edge that intersects a patch (the largest T if several).
- Obstacle: the edge an obstacle is on (the nearest edge within ``obstacle_snap_m``; of
  equally near edges the one best aligned with its motion, then the lowest index) gets
  ``P = alpha * exp(v^2 / v0^2)`` in both directions.
- Look-ahead: from the head of that edge (in the direction of motion), the N edges that best
  continue the motion (within 45 degrees of it) get ``P * exp(-d / d0)``, in both directions,
  where d sums the pre-obstacle weights (c0 + mud) from the obstacle's edge to that edge,
  both inclusive.

Safety sets: ``blocked`` holds every edge an obstacle is on or will be on within the
look-ahead (both directions), extended along its motion to ``speed * safety_horizon_s``
metres ahead when that is further; ``danger`` holds the nodes on those edges and every node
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

__all__ = ["EdgeWeights", "edge_weights", "snap_edge", "MudCache", "mud_penalty", "obstacle_path", "obstacle_factor",
           "predict_obstacle", "route_edges", "COS_CONTINUE", "CLEARANCE_TOL_M"]

#: A look-ahead edge continues the motion if its direction is within 45 degrees of it.
COS_CONTINUE = math.cos(math.radians(45)) - 1e-9
_EXP_CAP = 700.0
#: "Closer than clearance_m" to the millimetre: field corners converted from WGS84 carry
#: float error (about 3e-5 m), which must not put the far side of a 1 m gap in danger.
CLEARANCE_TOL_M = 1e-3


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
    arrival_s : ndarray (V,) or None
        Seconds until the first obstacle reaches each node along its predicted way (inf if
        none does within the safety reach; 0 on a danger node without a time), when the
        safety horizon is timed (``ugv_speed_mps`` > 0).
    """

    c: np.ndarray
    pre: np.ndarray
    blocked: np.ndarray
    danger: np.ndarray
    key: bytes
    penalty: np.ndarray
    arrival_s: np.ndarray | None = None


def obstacle_factor(speed_mps: float, p: Params) -> float:
    """P = alpha * exp(v_obs^2 / v0^2) of Eq. 1 (the exponent capped to stay finite)."""
    return p.alpha * math.exp(min(speed_mps ** 2 / p.v0_mps ** 2, _EXP_CAP))


class MudCache:
    """Eq. 3 penalties per set of mud patches, computed once per set (patches change rarely,
    the geometry test is the costly part of a weight update)."""

    def __init__(self, f: Field, p: Params) -> None:
        self.f, self.p = f, p
        self._by_key: dict[tuple[tuple[int, float, tuple[tuple[float, float], ...]], ...],
                           np.ndarray] = {}

    def penalty(self, mud: Sequence[MudPatch]) -> np.ndarray:
        """:func:`mud_penalty` of these patches (cached)."""
        key = tuple(sorted((m.patch_id, m.severity, m.polygon_m) for m in mud))
        pen = self._by_key.get(key)
        if pen is None:
            pen = self._by_key[key] = mud_penalty(self.f, mud, self.p)
        return pen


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


def snap_edge(f: Field, o: Obstacle, p: Params) -> int:
    """Directed edge index the obstacle is on (in its direction of motion), or -1."""
    return _snap(f, o, p)


def _snap(f: Field, o: Obstacle, p: Params) -> int:
    """Directed edge index the obstacle is on, or -1.

    Of the edges within ``obstacle_snap_m``, a moving obstacle (``min_obstacle_speed_mps``
    or faster) takes those within 45 degrees of its motion if there are any (near a
    junction a cross edge can be nearer by a few centimetres on a surveyed field, and the
    lane ahead would not be marked), then the nearest; of equally near edges the one best
    aligned with the motion, then the lowest index. A standing obstacle takes the nearest.

    Only the undirected edges whose midpoint lies within ``obstacle_snap_m`` plus half the
    longest edge are measured (a k-d tree over the midpoints, built once per field): any
    edge within ``obstacle_snap_m`` of the obstacle is among them.
    """
    g = f.edge_index_geometry
    q = np.array([o.x_m, o.y_m])
    near = g.tree.query_ball_point(q, p.obstacle_snap_m + g.half_max + 1e-9)
    if not near:
        return -1
    cand0 = g.und[np.sort(np.asarray(near, dtype=np.int64))]
    a = f.xy_m[f.src[cand0]]
    ab = f.xy_m[f.dst[cand0]] - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", q - a, ab) / L2, 0.0, 1.0)
    proj = a + ab * t[:, None]
    d = np.hypot(proj[:, 0] - q[0], proj[:, 1] - q[1])
    pool = d <= p.obstacle_snap_m
    if not pool.any():
        return -1
    speed = o.speed_mps
    moving = speed >= p.min_obstacle_speed_mps
    cos = np.zeros(len(cand0))
    if moving:
        vel = np.array([o.vx_mps, o.vy_mps]) / speed
        cos = np.abs(ab[:, 0] * vel[0] + ab[:, 1] * vel[1]) / np.sqrt(L2)
        aligned = pool & (cos >= COS_CONTINUE)
        if aligned.any():
            pool = aligned
    dmin = float(d[pool].min())
    sel = np.nonzero(pool & (d <= dmin + 1e-6))[0]
    cand = cand0[sel]
    if moving and len(cand) > 1:
        best = cand[np.lexsort((cand, -np.round(cos[sel], 9)))]
        e = int(best[0])
    else:
        e = int(cand[0])
    if moving:
        vec = f.xy_m[f.dst[e]] - f.xy_m[f.src[e]]
        if float(vec @ np.array([o.vx_mps, o.vy_mps])) < 0:
            e = int(f.reverse_edge[e])
    return e


def _walk(f: Field, e0: int, vel: np.ndarray):  # type: ignore[no-untyped-def]
    """Edges that continue the motion from edge e0, one by one (straightest within 45 deg)."""
    used = {int(f.undirected_id[e0])}
    head = int(f.dst[e0])
    while True:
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
            return
        yield best
        used.add(int(f.undirected_id[best]))
        head = int(f.dst[best])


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
    if speed < p.min_obstacle_speed_mps or p.n_lookahead < 1:
        return out
    vel = np.array([o.vx_mps, o.vy_mps]) / speed
    d = float(pre[e0])
    for i, e in enumerate(_walk(f, e0, vel)):
        d += float(pre[e])
        out.append((e, math.exp(-d / p.d0_m)))
        if i + 1 >= int(p.n_lookahead):
            break
    return out


def safety_path(f: Field, o: Obstacle, path: list[tuple[int, float]], reach_m: float
                ) -> list[tuple[int, float, float]]:
    """Where the obstacle goes next: edges in the order it drives them, with the distances
    (metres along its way) at which it enters and leaves each, up to ``reach_m``.

    First its own edge and the look-ahead edges, then the edges that continue its motion.
    Machinery turns round at the end of a row: when the motion cannot go on (no edge within
    45 degrees of it) before ``reach_m``, the way back is added, past the obstacle's position,
    along the way it came.
    """
    if not path:
        return []
    q = np.array([o.x_m, o.y_m])
    e0 = path[0][0]
    d = float(np.hypot(*(f.xy_m[f.dst[e0]] - q)))
    out = [(e0, 0.0, d)]
    for e, _ in path[1:]:
        out.append((e, d, d + float(f.length_m[e])))
        d += float(f.length_m[e])
    speed = o.speed_mps
    if d >= reach_m or speed <= 0:
        return out
    vel = np.array([o.vx_mps, o.vy_mps]) / speed
    for i, e in enumerate(_walk(f, e0, vel)):
        if i < len(path) - 1:
            continue
        out.append((e, d, d + float(f.length_m[e])))
        d += float(f.length_m[e])
        if d >= reach_m or len(out) > 10_000:
            return out
    # dead end: back the way it came
    d = 2 * d
    r0 = int(f.reverse_edge[e0])
    back = float(np.hypot(*(f.xy_m[f.src[e0]] - q)))
    out.append((r0, d, d + back))
    d += back
    for e in _walk(f, r0, -vel):
        if d >= reach_m or len(out) > 10_000:
            break
        out.append((e, d, d + float(f.length_m[e])))
        d += float(f.length_m[e])
    return out


def predict_obstacle(f: Field, o: Obstacle, dt_s: float, p: Params) -> Obstacle:
    """Where the obstacle is ``dt_s`` seconds after it was seen, moving along the field's edges.

    Machinery follows the lanes: from the edge it is on it takes the edges that continue its
    motion (as :func:`safety_path` does) and turns round at the end of a row, onto the edge
    it came by. A straight-line extrapolation would carry it off the end of the row, where it
    snaps to no edge and so blocks nothing. An obstacle on no edge, or slower than
    ``min_obstacle_speed_mps``, moves in a straight line.

    Returns
    -------
    Obstacle
        The same track at its predicted position, with its speed kept and its velocity along
        the edge it is then on.
    """
    speed = o.speed_mps
    if dt_s <= 0:
        return o
    straight = Obstacle(o.track_id, o.x_m + o.vx_mps * dt_s, o.y_m + o.vy_mps * dt_s,
                        o.vx_mps, o.vy_mps)
    if speed < p.min_obstacle_speed_mps:
        return straight
    e0 = _snap(f, o, p)
    if e0 < 0:
        return straight
    s = speed * dt_s
    xy = f.xy_m
    pts = [np.array([o.x_m, o.y_m])]
    e, vel = e0, np.array([o.vx_mps, o.vy_mps]) / speed
    done = 0.0
    for _ in range(64):               # legs: each ends where it reaches s or the end of a row
        pts.append(xy[f.dst[e]])
        done += float(np.hypot(*(pts[-1] - pts[-2])))
        last = e
        if done < s:
            for e2 in _walk(f, e, vel):
                pts.append(xy[f.dst[e2]])
                done += float(f.length_m[e2])
                last = e2
                if done >= s or len(pts) > 20_000:
                    break
        if done >= s or len(pts) > 20_000:
            break
        e = int(f.reverse_edge[last])         # end of the row: turn round
        vel = xy[f.dst[e]] - xy[f.src[e]]
        vel = vel / float(np.hypot(*vel))
    return _along(o, np.asarray(pts, dtype=float), s, speed)


def _along(o: Obstacle, pts: np.ndarray, s: float, speed: float) -> Obstacle:
    """The point ``s`` metres along the polyline (its end if shorter), heading along it."""
    seg = np.diff(pts, axis=0)
    L = np.hypot(seg[:, 0], seg[:, 1])
    keep = L > 1e-9
    seg, L, start = seg[keep], L[keep], pts[:-1][keep]
    if len(L) == 0:
        return Obstacle(o.track_id, float(pts[0, 0]), float(pts[0, 1]), o.vx_mps, o.vy_mps)
    cum = np.concatenate([[0.0], np.cumsum(L)])
    i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(L) - 1)
    u = seg[i] / L[i]
    pos = start[i] + u * min(s - cum[i], L[i])
    return Obstacle(o.track_id, float(pos[0]), float(pos[1]),
                    float(u[0] * speed), float(u[1] * speed))


def route_edges(f: Field, o: Obstacle, reach_m: float, p: Params) -> list[int]:
    """The edges an obstacle drives within ``reach_m`` along its predicted way
    (:func:`safety_path`: the edges that continue its motion, round at the row end), each
    once (either direction), in the order it reaches them; empty if it is on no edge or
    slower than ``min_obstacle_speed_mps``."""
    if o.speed_mps < p.min_obstacle_speed_mps:
        return []
    path = obstacle_path(f, o, f.length_m, p)
    out: list[int] = []
    seen: set[int] = set()
    for e, d_in, _ in safety_path(f, o, path, reach_m):
        u = int(f.undirected_id[e])
        if d_in <= reach_m and u not in seen:
            seen.add(u)
            out.append(int(e))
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
    timed = p.safety_horizon_s > 0 and p.ugv_speed_mps > 0
    arrival = np.full(f.n_nodes, np.inf) if timed else None
    for o in obstacles:
        P = obstacle_factor(o.speed_mps, p)
        path = obstacle_path(f, o, pre, p)
        for e, fac in path:
            c[e] += P * fac
            c[rev[e]] += P * fac
        for e, _ in path:       # on it or within the look-ahead: never entered
            blocked[e] = blocked[rev[e]] = True
            danger[f.src[e]] = danger[f.dst[e]] = True
        near = [e for e, _ in path]
        if p.safety_horizon_s > 0 and path and o.speed_mps >= p.min_obstacle_speed_mps:
            near += _timed_safety(f, o, path, p, blocked, danger, arrival)
        # nodes near the obstacle or its predicted path
        A = np.vstack([[o.x_m, o.y_m], f.xy_m[f.src[near]]])
        B = np.vstack([[o.x_m, o.y_m], f.xy_m[f.dst[near]]])
        danger |= _near_segments(f.xy_m, A, B, p.clearance_m)
    if arrival is not None:
        arrival[danger & np.isinf(arrival)] = 0.0
    key = hashlib.blake2b(c.tobytes(), digest_size=16).digest()
    return EdgeWeights(c, pre, blocked, danger, key, c - f.length_m, arrival)


def _timed_safety(f: Field, o: Obstacle, path: list[tuple[int, float]], p: Params,
                  blocked: np.ndarray, danger: np.ndarray,
                  arrival: np.ndarray | None = None) -> list[int]:
    """Block what the obstacle reaches before a UGV could be through (``safety_horizon_s``).

    With the UGVs' speed v (``ugv_speed_mps``) and the fixed part T (``safety_horizon_s``:
    turns and one planning period), a UGV that takes edge u -> v must reach v, and leave it
    by v's shortest edge, before the machine gets to v:

    - node v is a danger node if the machine reaches it within T + (shortest edge of v) / v;
    - edge u -> v is blocked if the machine reaches v within T + (c0(u, v) + shortest edge
      of v) / v, or reaches the edge itself within T + c0(u, v) / v (both directions).

    Without ``ugv_speed_mps`` every edge within ``speed * T`` is blocked outright. Returns the
    edges the machine reaches within T (for the clearance check). ``arrival`` (V,), if given,
    is lowered to the seconds at which this machine reaches each node on its way.
    """
    speed = o.speed_mps
    v = p.ugv_speed_mps
    T = p.safety_horizon_s
    rev = f.reverse_edge
    if v <= 0:
        sp = safety_path(f, o, path, speed * T)
        for e, d_in, _ in sp:
            if d_in < speed * T:
                blocked[e] = blocked[rev[e]] = True
                danger[f.src[e]] = danger[f.dst[e]] = True
        return [e for e, d_in, _ in sp if d_in < speed * T]
    Lmax = float(f.length_m.max())
    sp = safety_path(f, o, path, speed * (T + 2 * Lmax / v))
    arrive: dict[int, float] = {}
    soon = []
    for e, d_in, d_out in sp:
        a, b = int(f.src[e]), int(f.dst[e])
        arrive[a] = min(arrive.get(a, np.inf), d_in)
        arrive[b] = min(arrive.get(b, np.inf), d_out)
        if d_in < speed * (T + float(f.length_m[e]) / v):
            blocked[e] = blocked[rev[e]] = True
        if d_in < speed * T:
            soon.append(e)
    ptr = f.out_ptr
    if arrival is not None:
        nodes = np.fromiter(arrive.keys(), dtype=np.int64, count=len(arrive))
        when_s = np.fromiter(arrive.values(), dtype=float, count=len(arrive)) / speed
        np.minimum.at(arrival, nodes, when_s)
    for node, when in arrive.items():
        lo, hi = int(ptr[node]), int(ptr[node + 1])
        exit_m = float(f.exit_m[node])
        if when < speed * (T + exit_m / v):
            danger[node] = True
        for e in range(lo, hi):          # out-edges; their reverses are the ways in
            r = int(rev[e])
            if when < speed * (T + (float(f.length_m[r]) + exit_m) / v):
                blocked[r] = True
    return soon


def _near_segments(xy: np.ndarray, A: np.ndarray, B: np.ndarray, r: float) -> np.ndarray:
    """Nodes closer than r to any of the segments A[i] -> B[i] (points where A == B)."""
    lo = np.minimum(A, B).min(axis=0) - r
    hi = np.maximum(A, B).max(axis=0) + r
    cand = np.nonzero(np.all((xy >= lo) & (xy <= hi), axis=1))[0]
    out = np.zeros(len(xy), dtype=bool)
    if cand.size == 0:
        return out
    P = xy[cand][:, None, :]                     # (n, 1, 2)
    AB = (B - A)[None, :, :]                     # (1, S, 2)
    L2 = np.einsum("ijk,ijk->ij", AB, AB)        # (1, S)
    t = np.einsum("ijk,ijk->ij", P - A[None], AB) / np.where(L2 > 0, L2, 1.0)
    t = np.clip(np.where(L2 > 0, t, 0.0), 0.0, 1.0)
    proj = A[None] + t[..., None] * AB
    d = np.hypot(P[..., 0] - proj[..., 0], P[..., 1] - proj[..., 1])
    out[cand] = d.min(axis=1) < r - CLEARANCE_TOL_M
    return out
