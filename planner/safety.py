"""Who must make way: the planning order when a UGV stands in an obstacle's path.

A UGV on a danger node moves off it when it can (EVADE). If every escape (a neighbour
reached by an unblocked edge, not itself in danger) is held by another UGV, those UGVs
make way first (YIELD): they are planned before everyone else in the step and move to their
best safe neighbour even if H does not fall, so the escape is free when the UGV in danger
is planned.

An idle UGV (nothing left on its route) that stands in the way of a UGV blocked on its
route moves aside (:func:`make_way`), through a chain of idle UGVs if its own neighbours
are held: a UGV that has finished never keeps another from its work. One that has
finished beside a machine's way drives a node off it (:func:`park_clear`).

A UGV between two nodes when its way becomes unsafe drives on while that still leaves it
time to spare, else drives on or turns back (:func:`turn_back`), whichever leaves it more
time to spare before the machinery arrives.
"""

from __future__ import annotations

import heapq
from collections.abc import Collection, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from planner.field import Field
from planner.model import Params
from planner.weights import EdgeWeights, segment_distance

__all__ = ["yielders", "plan_order", "make_way", "transit_margins", "turn_back",
           "refuge_forbidden", "machinery_ways", "standoff", "park_clear", "UNDER_WAY_SHARE",
           "STANDOFF_EDGE_SHARE", "PARK_CLEAR_FACTOR"]

#: Share of the fixed part of the safety horizon (``safety_horizon_s``: two half turns and
#: two planning periods) a UGV already under way still needs when it drives on: one
#: planning period and one half turn at the node it reaches (the other half was its
#: start-up, spent once the move was sent). See :func:`turn_back`.
UNDER_WAY_SHARE = 0.5

#: A stand-off point lies at most this share of its edge's length from the node (so that it
#: stays nearer its node than any other, on every field).
STANDOFF_EDGE_SHARE = 0.25

#: An idle UGV nearer than this times ``clearance_m`` to a machine's way parks off it
#: (:func:`park_clear`).
PARK_CLEAR_FACTOR = 1.5


def yielders(f: Field, w: EdgeWeights, positions: Sequence[int], active: Sequence[bool],
             plan: Sequence[int]) -> list[int]:
    """UGVs (in index order) that hold the only escape nodes of a planned UGV in danger."""
    todo = set(plan)
    holder = {int(positions[k]): k for k in range(len(positions)) if active[k]}
    out: set[int] = set()
    for k in sorted(todo):
        if not active[k]:
            continue
        here = int(positions[k])
        if not w.danger[here]:
            continue
        lo, hi = int(f.out_ptr[here]), int(f.out_ptr[here + 1])
        escapes = [int(f.dst[e]) for e in range(lo, hi)
                   if not w.blocked[e] and not w.danger[int(f.dst[e])]]
        if any(u not in holder for u in escapes):
            continue
        for u in escapes:
            j = holder[u]
            if j in todo and j != k:
                out.add(j)
    return sorted(out)


def plan_order(f: Field, w: EdgeWeights, positions: Sequence[int], active: Sequence[bool],
               plan: Sequence[int]) -> tuple[list[int], set[int]]:
    """The order in which UGVs are planned this step, and the set that must yield.

    Index order (Algorithm 1), except that UGVs that must make way come first.
    """
    y = yielders(f, w, positions, active, plan)
    rest = [k for k in range(len(positions)) if k not in y]
    return y + rest, set(y)


def make_way(f: Field, w: EdgeWeights, positions: Sequence[int | None],
             idle: Sequence[int], needs: Sequence[tuple[int, Sequence[int]]],
             work: Collection[int] = ()) -> list[list[tuple[int, int]]]:
    """Moves of idle UGVs that clear the way of UGVs blocked on their routes.

    The route model does not see the fleet, and a UGV with nothing left to do holds where
    it finished: on the end of another UGV's swath, or, with others, across the only way
    to another UGV's work. Such a UGV makes way (the rule shared by the fast planner and
    the oracle, run after every UGV's own decision of the step):

    1. For each blocked UGV k (``needs``, in order) that no path (no blocked edge, no
       danger node, no node of an idle UGV) takes to any of its blocked route nodes, its
       *way*: the least path (weights ``w.c``) by the same rule but through the nodes of
       idle UGVs, to the nearest of them (ties to the lowest node id). UGVs at work count
       as passing: a UGV held up only by them (they drive on) needs nobody to make way.
    2. Each idle UGV on a way (in that order) moves to the nearest node that no UGV holds
       and that is on no way, by the same edge rule; a node of ``work`` (what is left on
       the routes) only if no other is within reach, so that it does not park on the
       next swath of the UGV it made way for. If its neighbours are held by idle
       UGVs, the way there may lead through them: each UGV of that chain moves one edge
       along it, the last one first, so every move goes to a node free at that moment.

    A way with no idle UGV on it (machinery, or UGVs still at work) moves nobody. The
    caller still applies every safety rule of the step to each move, in order, and drops
    the rest of a chain at the first move that is not allowed.

    Parameters
    ----------
    f : Field
    w : EdgeWeights
    positions : sequence of (int or None)
        Each UGV's node after this step's moves (None: inactive).
    idle : sequence of int
        UGVs that hold this step with nothing left on their routes.
    needs : sequence of (int, sequence of int)
        Blocked UGVs and their route nodes that no safe path reaches ("no safe path").
    work : collection of int, optional
        Nodes of the work left on the routes (:func:`planner.routes.work_nodes`).

    Returns
    -------
    list of list of (int, int)
        Chains of (UGV, node it moves to), each in the order the moves are to be made.
    """
    idle_set = set(idle)
    held = {int(v): k for k, v in enumerate(positions) if v is not None}
    if not idle_set or not needs:
        return []
    parked = np.zeros(f.n_nodes, dtype=bool)
    parked[[v for v, k in held.items() if k in idle_set]] = True
    ok = ~w.blocked & ~w.danger[f.dst]

    def graph(m: np.ndarray) -> sp.csr_matrix:
        return sp.csr_matrix((w.c[m], (f.src[m], f.dst[m])), shape=(f.n_nodes, f.n_nodes))

    A0, A = graph(ok & ~parked[f.dst]), graph(ok)
    ways: list[list[int]] = []
    for k, targets in needs:
        here = positions[k]
        if here is None or not targets:
            continue
        d0 = dijkstra(A0, directed=True, indices=int(here))
        if np.isfinite(d0[np.asarray(targets, dtype=np.int64)]).any():
            continue
        dist, pred = dijkstra(A, directed=True, indices=int(here), return_predecessors=True)
        reach = [int(t) for t in targets if np.isfinite(dist[t])]
        if not reach:
            continue
        t = min(reach, key=lambda t: (float(dist[t]), t))
        way = [t]
        while way[-1] != here:
            way.append(int(pred[way[-1]]))
        ways.append(way[-2::-1])       # from the first node after ``here`` to t
    keep = {v for way in ways for v in way}
    moved: set[int] = set()
    chains: list[list[tuple[int, int]]] = []
    for way in ways:
        for v in way:
            j = held.get(v)
            if j is None or j not in idle_set or j in moved:
                continue
            chain = (_aside(f, w, ok, v, held, idle_set - moved, keep | set(work))
                     or _aside(f, w, ok, v, held, idle_set - moved, keep))
            if not chain:
                continue
            links = [(held[a], b) for a, b in zip(chain, chain[1:], strict=False)][::-1]
            for (k, b), a in zip(links, chain[-2::-1], strict=True):
                del held[a]
                held[b] = k
                moved.add(k)
            chains.append(links)
    return chains


def _aside(f: Field, w: EdgeWeights, ok: np.ndarray, start: int, held: dict[int, int],
           idle: set[int], keep: set[int]) -> list[int]:
    """Nodes from ``start`` to the nearest free node off ``keep`` (least ``w.c``, ties to
    the lowest id), through nodes held by UGVs in ``idle`` only; [] if there is none."""
    dist = {start: 0.0}
    prev: dict[int, int] = {}
    heap = [(0.0, start)]
    while heap:
        d, v = heapq.heappop(heap)
        if d > dist[v]:
            continue
        if v != start and v not in held:
            out = [v]
            while out[-1] != start:
                out.append(prev[out[-1]])
            return out[::-1]
        lo, hi = int(f.out_ptr[v]), int(f.out_ptr[v + 1])
        for e in range(lo, hi):
            u = int(f.dst[e])
            if not ok[e] or u in keep or (u in held and held[u] not in idle):
                continue
            du = d + float(w.c[e])
            if du < dist.get(u, np.inf):
                dist[u] = du
                prev[u] = v
                heapq.heappush(heap, (du, u))
    return []


def transit_margins(f: Field, w: EdgeWeights, u: int, v: int, done_m: float, p: Params,
                    turn_back_s: float) -> tuple[float, float]:
    """Seconds to spare, for a UGV ``done_m`` metres along edge u -> v, if it drives on to v
    and if it turns back to u.

    Either way it must reach the node and leave it by its shortest edge (the fixed part
    ``safety_horizon_s`` covers the turns and the planning periods) before the first
    machine gets there (``w.arrival_s``); turning back costs ``turn_back_s`` more.

    Returns
    -------
    (on_s, back_s) : tuple of float
        Negative means the machine gets there first; inf means none is coming.
    """
    if w.arrival_s is None or p.ugv_speed_mps <= 0:
        raise ValueError("transit margins need timed weights (ugv_speed_mps > 0)")
    e = f.edge_index(u, v)
    L = float(f.length_m[e]) if e >= 0 else float(np.hypot(*(f.xy_m[v] - f.xy_m[u])))
    done = min(max(done_m, 0.0), L)
    sp, T = p.ugv_speed_mps, p.safety_horizon_s
    on = float(w.arrival_s[v]) - ((L - done) / sp + T + float(f.exit_m[v]) / sp)
    back = float(w.arrival_s[u]) - (turn_back_s + done / sp + T + float(f.exit_m[u]) / sp)
    return on, back


def turn_back(f: Field, w: EdgeWeights, u: int, v: int, done_m: float, p: Params,
              turn_back_s: float = 0.0) -> bool:
    """Whether a UGV ``done_m`` metres along edge u -> v should turn back to u.

    Only when its way on (the edge, or v) is unsafe, driving on does not leave it time to
    spare, and turning back leaves more (:func:`transit_margins`). Without timed weights:
    when the way on is unsafe and u is not in danger.

    "Unsafe" is judged by the edge rule of :mod:`planner.weights`, which is the rule for a
    UGV *standing* at u (the whole fixed part ``T`` of the horizon still ahead: a start-up
    half turn and planning period, then the same at v). A UGV already sent needs only the
    part at v (``UNDER_WAY_SHARE * T``) to drive on: judging it by the standing rule again
    turned back, one planning period later, every UGV sent onto a machine's lane with less
    than that to spare, and sent it again after the machine had passed, lap after lap (the
    "sent back ... machinery ahead" stall, tests/test_stalls.py). It drives on while that
    margin holds; it still turns back as soon as it does not and turning back is better.
    """
    e = f.edge_index(u, v)
    if not ((e >= 0 and w.blocked[e]) or w.danger[v]):
        return False
    if w.arrival_s is None or p.ugv_speed_mps <= 0:
        return not bool(w.danger[u])
    on, back = transit_margins(f, w, u, v, done_m, p, turn_back_s)
    if on + (1.0 - UNDER_WAY_SHARE) * p.safety_horizon_s >= 0:
        return False
    return back > on


def _refuge(w: EdgeWeights, v: int) -> bool:
    """No machine comes to v within the safety reach, and v is not in danger."""
    assert w.arrival_s is not None
    return not w.danger[v] and bool(np.isinf(w.arrival_s[v]))


def _free_refuges(f: Field, w: EdgeWeights, v: int, taken: set[int]) -> set[int]:
    lo, hi = int(f.out_ptr[v]), int(f.out_ptr[v + 1])
    return {int(f.dst[e]) for e in range(lo, hi)
            if not w.blocked[e] and int(f.dst[e]) not in taken and _refuge(w, int(f.dst[e]))}


def refuge_forbidden(f: Field, w: EdgeWeights, positions: Sequence[int],
                     active: Sequence[bool], k: int) -> set[int]:
    """Neighbours of UGV k's node it must not move to, so that every UGV keeps a way out.

    A node is *threatened* when a machine reaches it within the safety reach
    (``w.arrival_s`` finite), and a *refuge* when none does and it is not in danger. The
    timed rule lets a UGV onto a threatened node if it can leave it in time; this makes
    sure there is somewhere to go:

    - k does not move to a threatened node that has no refuge neighbour (by an unblocked
      edge) that no other UGV holds or heads for;
    - k does not take the last such refuge of another UGV standing on (or heading for) a
      threatened node.

    Only with timed weights, and not for a UGV in danger (getting out comes first).
    """
    here = int(positions[k])
    if w.arrival_s is None or w.danger[here]:
        return set()
    others = {j: int(positions[j]) for j in range(len(positions)) if active[j] and j != k}
    taken = set(others.values())
    lo, hi = int(f.out_ptr[here]), int(f.out_ptr[here + 1])
    out: set[int] = set()
    for e in range(lo, hi):
        u = int(f.dst[e])
        if np.isfinite(w.arrival_s[u]) and not _free_refuges(f, w, u, taken):
            out.add(u)
    for j, pj in others.items():
        if not np.isfinite(w.arrival_s[pj]):
            continue
        exits = _free_refuges(f, w, pj, {p for i, p in others.items() if i != j})
        if len(exits) == 1:
            out |= exits
    return out


def machinery_ways(f: Field, w: EdgeWeights, machines_xy_m: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The machinery's ways as segments A[i] -> B[i] (ENU metres): each machine where it is
    (a point), and the edges between nodes it reaches along its predicted way (both ends
    with a finite ``w.arrival_s``; without timed weights, the blocked edges between two
    danger nodes). Not the edges merely blocked because they lead onto its way."""
    if w.arrival_s is not None:
        on = np.isfinite(w.arrival_s)
        way = on[f.src] & on[f.dst]
    else:
        way = w.blocked & w.danger[f.src] & w.danger[f.dst]
    pts = np.asarray(machines_xy_m, dtype=float).reshape(-1, 2)
    e = np.nonzero(way)[0]
    return (np.vstack([f.xy_m[f.src[e]], pts]), np.vstack([f.xy_m[f.dst[e]], pts]))


def standoff(f: Field, w: EdgeWeights, ways: tuple[np.ndarray, np.ndarray], node: int,
             clearance_m: float, standoff_m: float) -> tuple[float, float] | None:
    """Where a UGV told to hold on ``node`` should stand: a little back from the machinery.

    A UGV that stops on a node ``clearance_m`` from a machine's way stops closer whenever
    it stops short of or past the node toward it (measured on ArduRover SITL: p95 0.10 m
    off its node; docs/rover-bridge.md "Holding back from the machinery"). When the node is
    less than ``clearance_m + standoff_m`` from the machinery's ways (``ways``, from
    :func:`machinery_ways`), the UGV holds ``standoff_m`` along the one of the node's
    unblocked edges that leads farthest from them (at most :data:`STANDOFF_EDGE_SHARE` of
    that edge, on the lattice line: never into the plants), if that takes it at least half
    of that step farther away.

    Parameters
    ----------
    f : Field
        The field graph.
    w : EdgeWeights
        This moment's weights (an edge they block is no way to stand back along).
    ways : (A, B) of ndarray (S, 2)
        The machinery's ways, :func:`machinery_ways`.
    node : int
        The node the UGV holds on.
    clearance_m, standoff_m : float
        The clearance the planner keeps, and how far the UGV may stand back from its node.

    Returns
    -------
    (x_m, y_m) or None
        The point to hold at, or None: hold on the node (nothing near, no edge leads away,
        ``standoff_m`` 0).
    """
    A, B = ways
    if standoff_m <= 0 or len(A) == 0:
        return None
    xy = f.xy_m
    here = xy[node]
    reach = clearance_m + standoff_m
    near = ((np.minimum(A[:, 0], B[:, 0]) <= here[0] + reach)
            & (np.maximum(A[:, 0], B[:, 0]) >= here[0] - reach)
            & (np.minimum(A[:, 1], B[:, 1]) <= here[1] + reach)
            & (np.maximum(A[:, 1], B[:, 1]) >= here[1] - reach))
    if not near.any():
        return None
    A, B = A[near], B[near]
    d0 = float(segment_distance(here[None], A, B)[0])
    if d0 >= reach - 1e-9:
        return None
    lo, hi = int(f.out_ptr[node]), int(f.out_ptr[node + 1])
    out = np.arange(lo, hi)
    out = out[~w.blocked[out] & (f.length_m[out] > 0)]
    if out.size == 0:
        return None
    L = f.length_m[out]
    step = np.minimum(standoff_m, STANDOFF_EDGE_SHARE * L)
    cand = here[None] + (xy[f.dst[out]] - here[None]) * (step / L)[:, None]
    d = segment_distance(cand, A, B)
    best = int(np.argmax(d))
    if d[best] < d0 + 0.5 * float(step[best]):
        return None                  # no edge leads away (along the machine's way, say)
    return float(cand[best, 0]), float(cand[best, 1])


def park_clear(f: Field, w: EdgeWeights, here: int, heads: Collection[int],
               clearance_m: float) -> int | None:
    """Where an idle UGV (nothing left on its route) at ``here`` parks, off a machine's way.

    A UGV that has finished beside a machine's way (the edges between the nodes its timed
    path reaches, or the edge it stands on: :func:`machinery_ways` without the machines'
    points; a standing machine may drive off at any moment) nearer than
    :data:`PARK_CLEAR_FACTOR` x ``clearance_m`` waits there for the rest of the mission, the
    machine passing by it again and again at the clearance, less what its autopilot lets it
    settle off its node: measured on the SITL mixed-fleet demo, a PX4 Ackermann rover
    finished on node 24 beside the tractor's turning point and stood 0.15-0.2 m off it toward
    the lane for 25 s, 0.78-0.84 m from the tractor each time it turned. It moves to the one
    of ``heads`` (its safe neighbours) farthest from the way, if that is farther than
    ``here`` (ties to the lowest id); None: it stays (no way near, no neighbour farther).

    With timed weights only (``w.arrival_s``: the gateway's, for vehicles that settle off
    their nodes); the step model's UGVs stand exactly on their nodes, and there a parking
    move was metres for nothing (``bench/coverage.py``, 4x4 field: headon 161 -> 169 m,
    sudden 149 -> 163 m).
    """
    if w.arrival_s is None:
        return None
    A, B = machinery_ways(f, w, np.empty((0, 2)))
    if len(A) == 0 or not heads:
        return None
    xy = f.xy_m
    d0 = float(segment_distance(xy[here][None], A, B)[0])
    if d0 >= PARK_CLEAR_FACTOR * clearance_m:
        return None
    cands = sorted(int(u) for u in heads)
    d = segment_distance(xy[cands], A, B)
    best = int(np.argmax(d))
    if d[best] <= d0 + 1e-9:
        return None
    return cands[best]
