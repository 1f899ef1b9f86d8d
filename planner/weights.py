"""Edge weights of Eq. 1-3, rebuilt from the base lengths at every step, and the safety sets.

c = c0 + mud (Eq. 3) + look-ahead (Eq. 2) + obstacle (Eq. 1); see docs/planner.md.

- Mud: ``beta * exp(T)`` on every edge that intersects a patch (the largest T if several).
- Obstacle: the edge an obstacle is on (of the edges within ``obstacle_snap_m``, for a
  moving obstacle those within 45 degrees of its motion if any, then the nearest; of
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
import itertools
import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from planner.field import Field
from planner.model import MudPatch, Obstacle, Params

__all__ = ["EdgeWeights", "edge_weights", "snap_edge", "MudCache", "mud_penalty", "obstacle_path", "obstacle_factor",
           "predict_obstacle", "route_edges", "COS_CONTINUE", "CLEARANCE_TOL_M",
           "segment_distance",
           "snap_edges", "predict_obstacles", "near_field"]

#: A look-ahead edge continues the motion if its direction is within 45 degrees of it.
COS_CONTINUE = math.cos(math.radians(45)) - 1e-9
_EXP_CAP = 700.0
#: "Closer than clearance_m" to the millimetre: field corners converted from WGS84 carry
#: float error (about 3e-5 m), which must not put the far side of a 1 m gap in danger.
CLEARANCE_TOL_M = 1e-3


class DangerMask(np.ndarray):
    """A danger mask (bool per node) that also carries :attr:`EdgeWeights.parked`: which of
    its nodes a *standing* machine puts in danger (the step model's weights), so that route
    following waits for a moving machine and not for a parked one wherever it is handed
    the mask (:func:`planner.routes.staging`: the fast planner and the oracle alike).
    Views, copies and results of operations on it carry no ``parked`` (None: the rule
    without it, push back)."""

    parked: np.ndarray | None = None

    def __array_finalize__(self, obj: Any) -> None:
        self.parked = None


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
    parked : ndarray of bool (V,) or None
        Without a timed horizon (``arrival_s`` None, the step model of ``fieldgw
        simulate``): the nodes a *standing* machine (slower than ``min_obstacle_speed_mps``)
        puts in danger; a danger node not in it is on a moving machine's way, which passes
        (route following waits for it, :func:`planner.routes.staging`).
    """

    c: np.ndarray
    pre: np.ndarray
    blocked: np.ndarray
    danger: np.ndarray
    key: bytes
    penalty: np.ndarray
    arrival_s: np.ndarray | None = None
    parked: np.ndarray | None = None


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
        The obstacles currently known (ENU position and velocity). Those further from the
        field than ``obstacle_snap_m`` and ``clearance_m`` (on no edge, near no node: they
        weigh nothing) are left out first, and so are those without a finite position; the
        cost of a step grows with the obstacles near the field only.
    mud : sequence of MudPatch, or ndarray (E,)
        Mud patches, or their precomputed :func:`mud_penalty` (the patches change rarely).
    p : Params
    """
    obstacles = near_field(f, obstacles, p)
    mud_pen = mud if isinstance(mud, np.ndarray) else mud_penalty(f, mud, p)
    pre = f.length_m + mud_pen
    c = pre.copy()
    blocked = np.zeros(f.n_edges, dtype=bool)
    danger = np.zeros(f.n_nodes, dtype=bool)
    timed = p.safety_horizon_s > 0 and p.ugv_speed_mps > 0
    arrival = np.full(f.n_nodes, np.inf) if timed else None
    if len(obstacles) > _BATCH_FROM:
        # all obstacles at once (the same arithmetic as the loop below; see _obstacle_batch)
        _obstacle_batch(f, obstacles, pre, p, c, blocked, danger, arrival)
    else:
        for o in obstacles:
            _one_obstacle(f, o, pre, p, c, blocked, danger, arrival)
    parked: np.ndarray | None = None
    if arrival is not None:
        arrival[danger & np.isinf(arrival)] = 0.0
    else:
        # the step model: which danger is a standing machine's (the same rule, on them alone)
        parked = np.zeros(f.n_nodes, dtype=bool)
        standing = [o for o in obstacles if not o.speed_mps >= p.min_obstacle_speed_mps]
        if standing:
            c_s, blocked_s = pre.copy(), np.zeros(f.n_edges, dtype=bool)
            if len(standing) > _BATCH_FROM:
                _obstacle_batch(f, standing, pre, p, c_s, blocked_s, parked, None)
            else:
                for o in standing:
                    _one_obstacle(f, o, pre, p, c_s, blocked_s, parked, None)
    key = hashlib.blake2b(c.tobytes(), digest_size=16).digest()
    if parked is not None:
        mask = danger.view(DangerMask)
        mask.parked = parked
        danger = mask
    return EdgeWeights(c, pre, blocked, danger, key, c - f.length_m, arrival, parked)


def near_field(f: Field, obstacles: Sequence[Obstacle], p: Params) -> Sequence[Obstacle]:
    """The obstacles that can weigh on the field (in their order): a finite position within
    ``max(obstacle_snap_m, clearance_m)`` (plus 1 m) of the box around the field's nodes.

    An obstacle further out is on no edge (it is more than ``obstacle_snap_m`` from every
    edge) and near no node, so :func:`edge_weights` gives the same with or without it.
    """
    if not obstacles or f.n_nodes == 0:
        return obstacles
    tb = _tables(f)
    margin = max(float(p.obstacle_snap_m), float(p.clearance_m), 0.0) + 1.0
    q = np.fromiter((v for o in obstacles for v in (o.x_m, o.y_m)), dtype=float,
                    count=2 * len(obstacles)).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        keep = np.all((q >= tb.lo - margin) & (q <= tb.hi + margin), axis=1)
    if keep.all():
        return obstacles
    return [o for o, k in zip(obstacles, keep, strict=True) if k]


#: Below this many obstacles the one-obstacle functions are quicker than the array passes
#: (both give the same results).
_BATCH_FROM = 2


def _one_obstacle(f: Field, o: Obstacle, pre: np.ndarray, p: Params, c: np.ndarray,
                  blocked: np.ndarray, danger: np.ndarray, arrival: np.ndarray | None) -> None:
    """The part of :func:`edge_weights` for one obstacle (in place)."""
    rev = f.reverse_edge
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


def segment_distance(q: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distance (n,) of each point q[i] (n, 2) to the nearest of the segments A[j] -> B[j]
    (points where A == B); S >= 1 segments."""
    P = q[:, None, :]                            # (n, 1, 2)
    AB = (B - A)[None, :, :]                     # (1, S, 2)
    L2 = np.einsum("ijk,ijk->ij", AB, AB)        # (1, S)
    t = np.einsum("ijk,ijk->ij", P - A[None], AB) / np.where(L2 > 0, L2, 1.0)
    t = np.clip(np.where(L2 > 0, t, 0.0), 0.0, 1.0)
    proj = A[None] + t[..., None] * AB
    d = np.hypot(P[..., 0] - proj[..., 0], P[..., 1] - proj[..., 1])
    return d.min(axis=1)


def _near_segments(xy: np.ndarray, A: np.ndarray, B: np.ndarray, r: float) -> np.ndarray:
    """Nodes closer than r to any of the segments A[i] -> B[i] (points where A == B)."""
    lo = np.minimum(A, B).min(axis=0) - r
    hi = np.maximum(A, B).max(axis=0) + r
    cand = np.nonzero(np.all((xy >= lo) & (xy <= hi), axis=1))[0]
    out = np.zeros(len(xy), dtype=bool)
    if cand.size == 0:
        return out
    out[cand] = segment_distance(xy[cand], A, B) < r - CLEARANCE_TOL_M
    return out


# -- all obstacles at once ------------------------------------------------------------------
#
# The functions above handle one obstacle; a flood of tracks (up to ``gateway.max_tracks``)
# made a step cost ~0.35 ms per obstacle. The batched forms below do the same arithmetic,
# in the same order where the order matters (the weight sums), on arrays over all obstacles:
# the results are bit-for-bit those of the one-obstacle functions (tests/test_weights_batch.py
# holds them against a copy of the one-obstacle implementation).
#
# The look-ahead walk keeps a set of the edges it used; it never needs it: every edge it takes
# is within 45 degrees of the (fixed) motion, so the walk's position along the motion strictly
# grows and it cannot come back to a node or an edge. The batched walk is therefore a function
# of (head node, direction) alone, one array step for all walks at once.


class _Tables:
    """Per-field arrays for the batched obstacle functions (built once per field)."""

    def __init__(self, f: Field) -> None:
        deg = np.diff(f.out_ptr)
        D = max(int(deg.max()) if deg.size else 1, 1)
        tab = np.full((f.n_nodes, D), -1, dtype=np.int64)
        col = np.arange(f.n_edges) - np.repeat(f.out_ptr[:-1], deg)
        tab[f.src, col] = np.arange(f.n_edges)
        self.out_tab = tab
        self.vec = f.xy_m[f.dst] - f.xy_m[f.src]
        self.hyp = np.hypot(self.vec[:, 0], self.vec[:, 1])
        self.src = f.src.astype(np.int64)
        self.dst = f.dst.astype(np.int64)
        self.rev = f.reverse_edge
        self.lmax = float(f.length_m.max()) if f.n_edges else 0.0
        self.lo = f.xy_m.min(axis=0) if f.n_nodes else np.zeros(2)
        self.hi = f.xy_m.max(axis=0) if f.n_nodes else np.zeros(2)
        self._near: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._node_tree: Any = None
        self.f = weakref.ref(f)

    def node_tree(self) -> Any:
        if self._node_tree is None:
            from scipy.spatial import cKDTree
            f = self.f()
            assert f is not None
            self._node_tree = cKDTree(f.xy_m)
        return self._node_tree

    def near_nodes(self, r: float) -> tuple[np.ndarray, np.ndarray]:
        """CSR (ptr, nodes): the nodes closer than ``r`` to each directed edge, measured as
        :func:`_near_segments` measures them (a node's distance to a segment depends on the
        two alone, so it is computed once per field)."""
        got = self._near.get(r)
        if got is not None:
            return got
        f = self.f()
        assert f is not None
        xy = f.xy_m
        A, B = xy[f.src], xy[f.dst]
        if f.n_edges == 0:
            got = (np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64))
        else:
            lists = self.node_tree().query_ball_point((A + B) / 2, self.hyp / 2 + r + 1e-6)
            cnt = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
            seg = np.repeat(np.arange(f.n_edges), cnt)
            nodes = (np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])
                     if cnt.sum() else np.zeros(0, dtype=np.int64))
            Pp, Ap = xy[nodes], A[seg]
            AB = (B - A)[seg]
            L2 = np.einsum("ij,ij->i", AB, AB)
            t = np.einsum("ij,ij->i", Pp - Ap, AB) / np.where(L2 > 0, L2, 1.0)
            t = np.clip(np.where(L2 > 0, t, 0.0), 0.0, 1.0)
            proj = Ap + t[:, None] * AB
            d = np.hypot(Pp[:, 0] - proj[:, 0], Pp[:, 1] - proj[:, 1])
            keep = d < r - CLEARANCE_TOL_M
            seg, nodes = seg[keep], nodes[keep]
            ptr = np.concatenate([[0], np.cumsum(np.bincount(seg, minlength=f.n_edges))])
            got = (ptr.astype(np.int64), nodes)
        self._near[r] = got
        return got


_TABLES: weakref.WeakKeyDictionary[Field, _Tables] = weakref.WeakKeyDictionary()


def _tables(f: Field) -> _Tables:
    t = _TABLES.get(f)
    if t is None:
        t = _TABLES[f] = _Tables(f)
    return t


def _as_arrays(obstacles: Sequence[Obstacle]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (n, 2), velocities (n, 2) and speeds (n,) of the obstacles."""
    n = len(obstacles)
    a = np.fromiter((v for o in obstacles for v in (o.x_m, o.y_m, o.vx_mps, o.vy_mps)),
                    dtype=float, count=4 * n).reshape(n, 4)
    q, vel = a[:, :2].copy(), a[:, 2:].copy()
    return q, vel, np.hypot(vel[:, 0], vel[:, 1])


def _flatten(lists: Any) -> tuple[np.ndarray, np.ndarray]:
    """Lengths and concatenation of a k-d tree's lists of indices."""
    cnt = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
    flat = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64,
                       count=int(cnt.sum()))
    return cnt, flat


def snap_edges(f: Field, obstacles: Sequence[Obstacle], p: Params) -> np.ndarray:
    """:func:`snap_edge` of every obstacle at once: (n,) directed edge indices, -1 = none."""
    q, vel, speed = _as_arrays(obstacles)
    return _snap_batch(f, obstacles, q, vel, speed, p)


def _snap_batch(f: Field, obstacles: Sequence[Obstacle], q: np.ndarray, vel: np.ndarray,
                speed: np.ndarray, p: Params) -> np.ndarray:
    n = len(q)
    out = np.full(n, -1, dtype=np.int64)
    if n == 0 or f.n_edges == 0:
        return out
    g = f.edge_index_geometry
    lists = g.tree.query_ball_point(q, p.obstacle_snap_m + g.half_max + 1e-9,
                                    return_sorted=True)
    cnt, near = _flatten(lists)
    if not cnt.any():
        return out
    owner = np.repeat(np.arange(n), cnt)      # owner-major, each owner's edges ascending
    cand0 = g.und[near]
    qq = q[owner]
    a = f.xy_m[f.src[cand0]]
    ab = f.xy_m[f.dst[cand0]] - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", qq - a, ab) / L2, 0.0, 1.0)
    proj = a + ab * t[:, None]
    d = np.hypot(proj[:, 0] - qq[:, 0], proj[:, 1] - qq[:, 1])
    has = np.nonzero(cnt)[0]
    start = np.concatenate([[0], np.cumsum(cnt)])[:-1]
    moving = speed >= p.min_obstacle_speed_mps
    # a moving obstacle: the edges within 45 degrees of its motion first, if any is near
    # enough (_snap's rule); the cosines as _snap computes them, element by element
    mv_row = moving[owner]
    u = np.zeros((len(owner), 2))
    u[mv_row] = vel[owner[mv_row]] / speed[owner[mv_row]][:, None]
    cos = np.abs(ab[:, 0] * u[:, 0] + ab[:, 1] * u[:, 1]) / np.sqrt(L2)
    within = d <= p.obstacle_snap_m
    aligned = mv_row & within & (cos >= COS_CONTINUE)
    pool = np.where((np.bincount(owner[aligned], minlength=n) > 0)[owner], aligned, True)
    # speeds (np.hypot here, math.hypot in Obstacle.speed_mps) may differ in the last bit:
    # a cosine next to the 45-degree line is left to _snap itself
    redo = np.zeros(n, dtype=bool)
    redo[owner[mv_row & within & (np.abs(cos - COS_CONTINUE) < 1e-9)]] = True
    dmin = np.full(n, np.inf)
    dmin[has] = np.minimum.reduceat(np.where(pool, d, np.inf), start[has])
    sel = pool & (d <= dmin[owner] + 1e-6)
    nsel = np.bincount(owner[sel], minlength=n)
    ok = dmin <= p.obstacle_snap_m
    # the first (lowest index) of the nearest edges; ties of moving obstacles: the scalar rule
    first = np.full(n, -1, dtype=np.int64)
    idx = np.nonzero(sel)[0]                     # sorted by owner, then edge
    o1, at1 = np.unique(owner[idx], return_index=True)
    first[o1] = cand0[idx[at1]]
    out[ok] = first[ok]
    tie = ok & moving & (nsel > 1)
    if tie.any():
        # equally near edges: the one best aligned with the motion (cosine to 9 decimals),
        # then the lowest index. A cosine next to a rounding boundary is left to _snap.
        k = np.nonzero(sel & tie[owner])[0]
        ok_ = owner[k]
        scaled = cos[k] * 1e9
        edge = np.abs(scaled - np.floor(scaled) - 0.5) < 1e-4
        rc = np.round(cos[k], 9)
        o = np.lexsort((cand0[k], -rc, ok_))
        firsts = o[np.concatenate([[True], ok_[o][1:] != ok_[o][:-1]])]
        out[ok_[firsts]] = cand0[k[firsts]]
        redo[ok_[edge]] = True
    for i in np.nonzero(redo & ok)[0]:
        out[i] = _snap(f, obstacles[int(i)], p)
        moving[i] = False           # _snap has turned it already
    turn = np.nonzero(ok & moving)[0]
    if turn.size:
        e = out[turn]
        vec = f.xy_m[f.dst[e]] - f.xy_m[f.src[e]]
        back = np.vecdot(vec, vel[turn]) < 0
        out[turn[back]] = f.reverse_edge[e[back]]
    return out


@dataclass
class _Walked:
    """Steps of a batched walk, step-major: owner, edge, and the distances in and out."""

    owner: np.ndarray
    edge: np.ndarray
    d_in: np.ndarray
    d_out: np.ndarray
    pre: np.ndarray       # cumulative pre-obstacle weight after each step (look-ahead)
    step: np.ndarray      # 1-based
    dead: np.ndarray      # (n,) the walk ended for want of an edge that continues
    d: np.ndarray         # (n,) the distance where each walk stopped


def _walk_batch(tb: _Tables, e0: np.ndarray, vel: np.ndarray, d: np.ndarray,
                reach: np.ndarray, n_free: np.ndarray, lim: np.ndarray,
                pre: np.ndarray | None = None, dp: np.ndarray | None = None,
                length: np.ndarray | None = None) -> _Walked:
    """:func:`_walk` from every ``e0[i]`` with direction ``vel[i]`` at once.

    Step k of walk i is taken if k <= n_free[i], or if d < reach[i] and k <= lim[i], where
    d starts at d[i] and grows by the edge lengths (the rule of :func:`safety_path`).
    """
    n = len(e0)
    assert length is not None
    d_all = d.astype(float).copy()
    dp_all = np.zeros(n) if dp is None else dp.astype(float).copy()
    dead = np.zeros(n, dtype=bool)
    # the state of the walks still going, compressed to them
    act = np.arange(n)
    head = tb.dst[e0] if n else np.zeros(0, dtype=np.int64)
    dd, dpp, vv = d_all.copy(), dp_all.copy(), vel
    nf, rc, lm = n_free, reach, lim
    parts: list[tuple[np.ndarray, ...]] = []
    k = 1
    D = tb.out_tab.shape[1]
    while act.size:
        go = (k <= nf) | ((dd < rc) & (k <= lm))
        if not go.all():
            d_all[act], dp_all[act] = dd, dpp
            act, head, dd, dpp, vv = act[go], head[go], dd[go], dpp[go], vv[go]
            nf, rc, lm = nf[go], rc[go], lm[go]
            if not act.size:
                break
        cand = tb.out_tab[head]
        valid = cand >= 0
        cc = np.where(valid, cand, 0)
        cos = np.where(valid, np.vecdot(tb.vec[cc], vv[:, None, :]) / tb.hyp[cc], -np.inf)
        # _walk's rule: the first edge more than 1e-12 straighter than the best so far. That
        # is the straightest edge unless another is within 1e-12 of it: those rows (exact
        # ties, e.g. a motion at 45 degrees to the rows) take the rule itself
        if D > 1:
            srt = np.sort(cos, axis=1)
            top = srt[:, -1]
        else:
            top = cos[:, 0]
        j = np.argmax(cos, axis=1)
        best = np.where(top > COS_CONTINUE + 1e-12,
                        np.take_along_axis(cand, j[:, None], axis=1)[:, 0], -1)
        if D > 1:
            near_tie = np.nonzero((srt[:, -2] >= top - 1e-12) & (top > COS_CONTINUE))[0]
            for r in near_tie:
                b, bc = -1, COS_CONTINUE
                for jj in range(D):
                    if valid[r, jj] and cos[r, jj] > bc + 1e-12:
                        b, bc = int(cand[r, jj]), float(cos[r, jj])
                best[r] = b
        stop = best < 0
        if stop.any():
            dead[act[stop]] = True
            d_all[act], dp_all[act] = dd, dpp
            keep = ~stop
            act, head, dd, dpp, vv, best = (act[keep], head[keep], dd[keep], dpp[keep],
                                           vv[keep], best[keep])
            nf, rc, lm = nf[keep], rc[keep], lm[keep]
        d_in = dd
        dd = d_in + length[best]
        if pre is not None:
            dpp = dpp + pre[best]
        parts.append((act, best, d_in, dd, dpp, np.full(len(act), k)))
        head = tb.dst[best]
        k += 1
    d_all[act], dp_all[act] = dd, dpp
    d = d_all
    if parts:
        cols = [np.concatenate(c) for c in zip(*parts, strict=True)]
    else:
        cols = [np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0),
                np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64)]
    return _Walked(cols[0], cols[1], cols[2], cols[3], cols[4], cols[5], dead, d)


def _owner_major(owner: np.ndarray) -> np.ndarray:
    return np.argsort(owner, kind="stable")


def _obstacle_batch(f: Field, obstacles: Sequence[Obstacle], pre: np.ndarray, p: Params,
                    c: np.ndarray, blocked: np.ndarray, danger: np.ndarray,
                    arrival: np.ndarray | None) -> None:
    """The obstacle part of :func:`edge_weights` for all obstacles at once (in place)."""
    n = len(obstacles)
    if n == 0:
        return
    tb = _tables(f)
    rev = tb.rev
    q, vel, speed = _as_arrays(obstacles)
    e0 = _snap_batch(f, obstacles, q, vel, speed, p)
    on = e0 >= 0
    moving = on & (speed >= p.min_obstacle_speed_mps)
    N = int(p.n_lookahead) if p.n_lookahead >= 1 else 0
    T = p.safety_horizon_s
    v = p.ugv_speed_mps
    safety = T > 0
    mv = np.nonzero(moving)[0]
    unit = vel[mv] / speed[mv][:, None]
    # the look-ahead and the safety path: one walk (the look-ahead is its first N steps)
    if safety:
        reach = speed[mv] * (T + 2 * tb.lmax / v) if v > 0 else speed[mv] * T
    else:
        reach = np.full(len(mv), -np.inf)
    em = e0[mv]
    d_start = np.hypot(f.xy_m[tb.dst[em], 0] - q[mv, 0], f.xy_m[tb.dst[em], 1] - q[mv, 1])
    m = len(mv)
    back = np.hypot(f.xy_m[tb.src[em], 0] - q[mv, 0], f.xy_m[tb.src[em], 1] - q[mv, 1])
    if safety:
        # the way back past a row's end (safety_path) walks from the reverse edge against
        # the motion; its edges do not depend on where the forward walk ended, so both walk
        # together: the way back as far as it could be needed (from 2 * d_start + back,
        # which is at most where it starts), cut to the exact rule below
        both = _walk_batch(tb, np.concatenate([em, rev[em]]), np.concatenate([unit, -unit]),
                           np.concatenate([d_start, 2 * d_start + back]),
                           np.concatenate([reach, reach]),
                           np.concatenate([np.full(m, N), np.zeros(m, dtype=np.int64)]),
                           np.full(2 * m, 10_000), pre=pre,
                           dp=np.concatenate([pre[em], pre[rev[em]]]), length=f.length_m)
        fw = both.owner < m
        w = _Walked(both.owner[fw], both.edge[fw], both.d_in[fw], both.d_out[fw],
                    both.pre[fw], both.step[fw], both.dead[:m], both.d[:m])
        b_owner, b_edge, b_step = both.owner[~fw] - m, both.edge[~fw], both.step[~fw]
    else:
        w = _walk_batch(tb, em, unit, d_start, reach, np.full(m, N), np.full(m, 10_000),
                        pre=pre, dp=pre[em], length=f.length_m)
    # weights: per obstacle its edge (factor 1), then its look-ahead edges, in that order
    P = np.array([obstacle_factor(float(s), p) for s in speed])
    look = np.nonzero(w.step <= N)[0]
    fac = np.fromiter((math.exp(-x / p.d0_m) for x in w.pre[look]), dtype=float,
                      count=len(look))
    own_on = np.nonzero(on)[0]
    pe_owner = np.concatenate([own_on, mv[w.owner[look]]])
    pe_edge = np.concatenate([e0[own_on], w.edge[look]])
    pe_fac = np.concatenate([np.ones(len(own_on)), fac])
    o = _owner_major(pe_owner)
    pe_owner, pe_edge, pe_fac = pe_owner[o], pe_edge[o], pe_fac[o]
    add = P[pe_owner] * pe_fac
    np.add.at(c, np.stack([pe_edge, rev[pe_edge]], axis=1).ravel(), np.repeat(add, 2))
    blocked[pe_edge] = True
    blocked[rev[pe_edge]] = True
    danger[tb.src[pe_edge]] = True
    danger[tb.dst[pe_edge]] = True
    near = [pe_edge]
    if safety and mv.size:
        # the safety path: edge, look-ahead and on; round at the row end
        sp_o = [np.arange(len(mv)), w.owner]
        sp_e = [em, w.edge]
        sp_in = [np.zeros(len(mv)), w.d_in]
        sp_out = [d_start, w.d_out]
        nwalk = np.bincount(w.owner, minlength=len(mv))
        bk = np.nonzero(w.dead & (w.d < reach))[0]
        if bk.size:
            r0 = rev[em[bk]]
            d2 = 2 * w.d[bk]
            sp_o.append(bk)
            sp_e.append(r0)
            sp_in.append(d2)
            sp_out.append(d2 + back[bk])
            # then the way back, step j while d < reach and j <= 9999 - (forward steps)
            row = np.full(m, -1, dtype=np.int64)
            row[bk] = np.arange(len(bk))
            sel = row[b_owner] >= 0
            rr, col, ee = row[b_owner[sel]], b_step[sel] - 1, b_edge[sel]
            if col.size:
                J = int(col.max()) + 1
                E = np.full((len(bk), J), -1, dtype=np.int64)
                E[rr, col] = ee
                Lm = np.where(E >= 0, f.length_m[np.maximum(E, 0)], 0.0)
                cs = np.cumsum(np.concatenate([(d2 + back[bk])[:, None], Lm], axis=1), axis=1)
                jj = np.arange(1, J + 1)[None, :]
                ok = ((E >= 0) & (cs[:, :-1] < reach[bk][:, None])
                      & (jj <= 9999 - nwalk[bk][:, None]))
                rr, col = np.nonzero(np.logical_and.accumulate(ok, axis=1))
                sp_o.append(bk[rr])
                sp_e.append(E[rr, col])
                sp_in.append(cs[rr, col])
                sp_out.append(cs[rr, col + 1])
        so = np.concatenate(sp_o)
        se = np.concatenate(sp_e)
        s_in = np.concatenate(sp_in)
        s_out = np.concatenate(sp_out)
        spd = speed[mv][so]
        soon = s_in < spd * T
        near.append(se[soon])
        if v <= 0:
            blocked[se[soon]] = True
            blocked[rev[se[soon]]] = True
            danger[tb.src[se[soon]]] = True
            danger[tb.dst[se[soon]]] = True
        else:
            L = f.length_m
            b = s_in < spd * (T + L[se] / v)
            blocked[se[b]] = True
            blocked[rev[se[b]]] = True
            nodes = np.concatenate([tb.src[se], tb.dst[se]])
            when = np.concatenate([s_in, s_out])
            sp2 = np.concatenate([spd, spd])
            if arrival is not None:
                np.minimum.at(arrival, nodes, when / sp2)
            exit_m = f.exit_m[nodes]
            danger[nodes[when < sp2 * (T + exit_m / v)]] = True
            outs = tb.out_tab[nodes]
            ok = outs >= 0
            r = rev[np.where(ok, outs, 0)]
            hit = ok & (when[:, None] < sp2[:, None] * (T + (L[r] + exit_m[:, None]) / v))
            blocked[r[hit]] = True
    # nodes near an obstacle or its predicted path
    ptr, nn = tb.near_nodes(float(p.clearance_m))
    ne = np.unique(np.concatenate(near))
    if ne.size:
        lo, hi = ptr[ne], ptr[ne + 1]
        cnt = hi - lo
        if cnt.sum():
            idx = np.repeat(lo - np.cumsum(np.concatenate([[0], cnt[:-1]])), cnt) + np.arange(
                cnt.sum())
            danger[nn[idx]] = True
    r_m = float(p.clearance_m)
    cnt, cand = _flatten(tb.node_tree().query_ball_point(q, max(r_m, 0.0) + 1e-6))
    if cand.size:
        owner = np.repeat(np.arange(n), cnt)
        dq = np.hypot(f.xy_m[cand, 0] - q[owner, 0], f.xy_m[cand, 1] - q[owner, 1])
        danger[cand[dq < r_m - CLEARANCE_TOL_M]] = True


def predict_obstacles(f: Field, obstacles: Sequence[Obstacle], dt_s: Sequence[float] | np.ndarray,
                      p: Params) -> list[Obstacle]:
    """:func:`predict_obstacle` of every obstacle at once (``dt_s[i]`` for obstacle i).

    The same positions and velocities, bit for bit, as calling :func:`predict_obstacle` on
    each; the lane walks of all obstacles run as array steps together.
    """
    n = len(obstacles)
    dts = np.asarray(dt_s, dtype=float).reshape(-1)
    if dts.shape != (n,):
        raise ValueError(f"dt_s has {dts.size} values for {n} obstacles")
    if n <= _BATCH_FROM:
        return [predict_obstacle(f, o, float(t), p) for o, t in zip(obstacles, dts, strict=True)]
    out: list[Obstacle] = list(obstacles)
    q, vel, speed = _as_arrays(obstacles)
    finite = np.isfinite(q).all(axis=1) & np.isfinite(vel).all(axis=1) & np.isfinite(dts)
    for i in np.nonzero(~finite)[0]:       # as the one-obstacle rule has it
        out[int(i)] = predict_obstacle(f, obstacles[int(i)], float(dts[i]), p)
    pos = finite & (dts > 0)
    e0 = np.full(n, -1, dtype=np.int64)
    fast = pos & (speed >= p.min_obstacle_speed_mps)
    idx = np.nonzero(fast)[0]
    if idx.size:
        e0[idx] = _snap_batch(f, [obstacles[int(i)] for i in idx], q[idx], vel[idx],
                              speed[idx], p)
    for i in np.nonzero(pos & (e0 < 0))[0]:
        o, t = obstacles[int(i)], float(dts[i])
        out[int(i)] = Obstacle(o.track_id, o.x_m + o.vx_mps * t, o.y_m + o.vy_mps * t,
                               o.vx_mps, o.vy_mps)
    act = np.nonzero(e0 >= 0)[0]
    if not act.size:
        return out
    tb = _tables(f)
    xy = f.xy_m
    m = len(act)
    spd = speed[act]
    s = spd * dts[act]
    e = e0[act]
    u = vel[act] / spd[:, None]
    prev = q[act].copy()
    done = np.zeros(m)
    npts = np.ones(m, dtype=np.int64)
    cum = np.zeros(m)
    ch_start = q[act].copy()
    ch_seg = np.zeros((m, 2))
    ch_L = np.zeros(m)
    ch_cum = np.zeros(m)
    has = np.zeros(m, dtype=bool)

    def segment(k: np.ndarray, end: np.ndarray) -> None:
        """The polyline of walks k goes on to ``end`` (as :func:`_along` measures it)."""
        seg = end - prev[k]
        L = np.hypot(seg[:, 0], seg[:, 1])
        keep = L > 1e-9
        k, seg, L, start = k[keep], seg[keep], L[keep], prev[k][keep]
        take = cum[k] <= s[k]
        t = k[take]
        ch_start[t], ch_seg[t], ch_L[t], ch_cum[t] = start[take], seg[take], L[take], cum[k][take]
        has[t] = True
        cum[k] = cum[k] + L

    live = np.arange(m)
    for _ in range(64):                  # legs: each ends where it reaches s or a row's end
        if not live.size:
            break
        end = xy[tb.dst[e[live]]]
        step = end - prev[live]
        done[live] = done[live] + np.hypot(step[:, 0], step[:, 1])
        segment(live, end)
        prev[live] = end
        npts[live] += 1
        last = e[live].copy()
        lim = np.maximum(20_001 - npts[live], 1)
        w = _walk_batch(tb, e[live], u[live], done[live], s[live],
                        np.zeros(len(live), dtype=np.int64), lim, length=f.length_m)
        if w.edge.size:
            bounds = np.concatenate([[0], np.nonzero(np.diff(w.step))[0] + 1, [w.edge.size]])
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                k = live[w.owner[a:b]]
                end = xy[tb.dst[w.edge[a:b]]]
                segment(k, end)
                prev[k] = end
                npts[k] += 1
            # step-major: an owner's last entry is its last edge
            ro = w.owner[::-1]
            o1, at1 = np.unique(ro, return_index=True)
            last[o1] = w.edge[::-1][at1]
        done[live] = w.d
        fin = (done[live] >= s[live]) | (npts[live] > 20_000)
        turn = ~fin
        e[live[turn]] = tb.rev[last[turn]]
        et = e[live[turn]]
        u[live[turn]] = tb.vec[et] / tb.hyp[et][:, None]
        live = live[turn]
    for j, i in enumerate(act):
        o = obstacles[int(i)]
        if not has[j]:
            out[int(i)] = Obstacle(o.track_id, float(q[i, 0]), float(q[i, 1]), o.vx_mps, o.vy_mps)
            continue
        uu = ch_seg[j] / ch_L[j]
        pp = ch_start[j] + uu * min(s[j] - ch_cum[j], ch_L[j])
        out[int(i)] = Obstacle(o.track_id, float(pp[0]), float(pp[1]),
                               float(uu[0] * spd[j]), float(uu[1] * spd[j]))
    return out
