"""The plain networkx implementation of one planning step: the test oracle and benchmark baseline.

Everything is recomputed from scratch for every candidate: the turn-aware graph, J from
every UGV, the partition and H. It is slow on purpose-free, obvious code; the fast planner
(:mod:`planner.fast`) must make identical decisions.

The step rule (docs/planner.md, both modes):

For each UGV k that is planned this step, in index order (but see YIELD), with the UGVs before it already
moved (and their new nodes visited):

1. ``cands``: k's out-neighbours u that are *safe*: the edge k -> u is not blocked by an
   obstacle (on it or within the look-ahead), u is not a danger node, no other UGV holds u,
   heads for u or drives u -> k, and none is leaving u (unless k stands on a danger node:
   getting out of the machinery's way comes first, and the other UGV drives away from u
   as fast as k drives to it); with timed weights, u is not a threatened node without a
   free refuge next to it, nor another threatened UGV's last free refuge
   (:func:`planner.safety.refuge_forbidden`); and u is not a node k refused
   (``FleetState.refused``: treated as a node another UGV holds, so no path of k's goes
   through it either, and in route following it is not k's work).
2. ``score(u)`` = H with k at u; in ``complete`` mode plus the penalty part (c - c0) of the
   edge k -> u.
3. If k stands on a danger node and ``cands`` is not empty: move to the best candidate
   (EVADE). UGVs holding the only escapes of a UGV in danger are planned first and move to
   their best candidate too (YIELD; :mod:`planner.safety`).
4. ``complete`` mode, with a committed goal still unvisited and reachable by safe edges:
   take the first edge of the turn-aware path there (GOAL).
5. If the best score is below H (relative tolerance ``tol_rel``): move there (DESCENT).
6. ``greedy`` mode (and ``complete`` mode without a route for k): commit to the unvisited
   phi-node of k's own cell (else of the whole field) nearest by the safe turn-aware cost,
   and take the first edge toward it (GOAL); if no goal is reachable, hold (BLOCKED) and
   report every open node (cause "machinery" on a danger node, else "no safe path").
   Paper mode: hold (HOLD).

4b. ``complete`` mode with a route for k (:class:`planner.routes.RoutePlan`), instead of
   4-6 (after 3): :func:`planner.routes.follow`: the first route item (node not visited,
   or swath whose box is not done) that is not a danger node and that a safe path
   reaches is the target; k takes the first edge of the least safe turn-aware path there
   (ROUTE; a swath it stands at the end of is driven along its edge, if that edge is a
   safe candidate). Items before it are pushed back (kept, reported as blocked); the first
   item is waited for where k stands when the path is a long detour round a moving machine
   (:func:`planner.routes.detour_wait`; BLOCKED, the item reported). No
   target: BLOCKED if work is left on the route, else HOLD. ``needs_routes``: no plan,
   a UGV left or joined, open work (reached by some UGV, not blocked) on no active
   route, or a leg dearer than ``FAR_FACTOR`` x the straight line x sqrt(2) + 2 scale.
7. After every UGV's decision: UGVs that hold with nothing left on their route make way for
   UGVs whose route nodes no safe path reaches (:func:`planner.safety.make_way`; YIELD),
   each move checked by rule 1 with the fleet as it is then. ``blocked`` keeps what is
   still work after the moves (:func:`planner.routes.open_blocked`).
8. Then those of them that did not move and stand beside a machine's way (timed weights)
   park a node off it (:func:`planner.safety.park_clear`; YIELD), checked by rule 1.

Ties: candidates whose scores are equal within ``tol_rel`` go to the lowest node id; a node
whose J from two UGVs is equal within ``tol_rel`` goes to the lower UGV index.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import networkx as nx
import numpy as np

from planner.field import Field
from planner.fleet import Decision, FleetState, Reason, StepResult, out_of_reach
from planner.model import Params
from planner.routes import (
    FAR_FACTOR,
    RoutePlan,
    detour_wait,
    follow,
    open_blocked,
    staging,
    work_nodes,
)
from planner.safety import make_way, park_clear, plan_order, refuge_forbidden
from planner.swaths import swath_box
from planner.weights import EdgeWeights

__all__ = ["oracle_step", "turn_graph", "j_from", "partition", "coverage_cost", "is_turn",
           "next_hop"]

_SRC = "src"


def is_turn(f: Field, e1: tuple[int, int], e2: tuple[int, int], turn_deg: float) -> bool:
    """True if going e1 then e2 turns by ``turn_deg`` or more."""
    a, b = f.xy_m[e1[0]], f.xy_m[e1[1]]
    c = f.xy_m[e2[1]]
    d1, d2 = b - a, c - b
    cos = float(d1 @ d2) / (math.hypot(*d1) * math.hypot(*d2))
    return cos <= math.cos(math.radians(turn_deg)) + 1e-9


def turn_graph(f: Field, c: np.ndarray, p: Params,
               removed: Iterable[int] = ()) -> nx.DiGraph:
    """The turn-aware graph: a state is (node, incoming edge) = a directed edge.

    Node ``(_SRC, v)`` is "at v with no incoming edge" (a path's start); ``(a, b)`` is "at b,
    arrived from a". Moving on from (a, b) along (b, c) costs c_bc plus lambda if it turns by
    ``turn_deg`` or more. Edges whose index is in ``removed`` are left out.
    """
    gone = set(removed)
    G = nx.DiGraph()
    edges = [(int(f.src[e]), int(f.dst[e]), float(c[e])) for e in range(f.n_edges)
             if e not in gone]
    out: dict[int, list[tuple[int, float]]] = {}
    for a, b, w in edges:
        out.setdefault(a, []).append((b, w))
    for v in range(f.n_nodes):
        G.add_node((_SRC, v))
        for b, w in out.get(v, []):
            G.add_edge((_SRC, v), (v, b), weight=w)
    for a, b, _w in edges:
        for cc, w2 in out.get(b, []):
            pen = p.lam if is_turn(f, (a, b), (b, cc), p.turn_deg) else 0.0
            G.add_edge((a, b), (b, cc), weight=w2 + pen)
    return G


def j_from(f: Field, T: nx.DiGraph, v: int) -> np.ndarray:
    """J(v, w) for every node w (Eq. 4-5): least turn-aware cost; J(v, v) = 0."""
    dist = nx.single_source_dijkstra_path_length(T, (_SRC, v), weight="weight")
    J = np.full(f.n_nodes, np.inf)
    for state, d in dist.items():
        node = state[1]
        if d < J[node]:
            J[node] = d
    J[v] = 0.0
    return J


def partition(Js: Sequence[np.ndarray | None], tol: float) -> np.ndarray:
    """Owner of every node (Eq. 6): least J, ties to the lowest UGV index; -1 if unreachable."""
    n_nodes = len(next(J for J in Js if J is not None))
    owner = np.full(n_nodes, -1, dtype=np.int64)
    for v in range(n_nodes):
        vals = [(J[v] if J is not None else math.inf) for J in Js]
        m = min(vals)
        if math.isinf(m):
            continue
        for k, x in enumerate(vals):
            if x <= m + tol * abs(m) + 1e-12:
                owner[v] = k
                break
    return owner


def coverage_cost(Js: Sequence[np.ndarray | None], phi: np.ndarray, tol: float) -> float:
    """H of Eq. 7: sum over UGVs of J times phi over the nodes of its cell."""
    owner = partition(Js, tol)
    H = 0.0
    for v in range(len(phi)):
        k = int(owner[v])
        if phi[v] > 0 and k >= 0:
            J = Js[k]
            assert J is not None
            H += float(J[v]) * float(phi[v])
    return H


def _better(a: float, b: float, tol: float) -> bool:
    """a is lower than b by more than the tolerance."""
    return a < b - tol * abs(b) - 1e-12


def next_hop(f: Field, T: nx.DiGraph, p_node: int, goal: int, first_edges: Sequence[int],
             tol: float) -> tuple[int | None, float]:
    """First node of the least turn-aware path p -> goal (ties to the lowest node id).

    ``first_edges`` are the edges out of p that may be taken.
    """
    R = T.reverse(copy=False)
    targets = [s for s in T.nodes if s[0] != _SRC and s[1] == goal]
    if not targets:
        return None, math.inf
    togo = nx.multi_source_dijkstra_path_length(R, targets, weight="weight")
    best_u, best = None, math.inf
    for e in sorted(first_edges, key=lambda e: int(f.dst[e])):
        a, b = int(f.src[e]), int(f.dst[e])
        if (a, b) not in togo:
            continue
        cost = T[(_SRC, a)][(a, b)]["weight"] + togo[(a, b)]
        if best_u is None or _better(cost, best, tol):
            best_u, best = b, cost
    return best_u, best


def oracle_step(f: Field, w: EdgeWeights, phi0: np.ndarray, state: FleetState, p: Params,
                plan: Sequence[int] | None = None, routes: RoutePlan | None = None
                ) -> StepResult:
    """One planning step, computed the plain way (see the module docstring for the rule).

    Parameters
    ----------
    f : Field
    w : EdgeWeights
        This step's weights and safety sets.
    phi0 : ndarray (V,)
        Density before visits (visited nodes are zeroed here).
    state : FleetState
    p : Params
    plan : sequence of int, optional
        The UGVs to plan (default: every active UGV).
    routes : RoutePlan, optional
        Mode ``complete``: the routes to follow (rule 4b of the module docstring).
    """
    n = len(state.positions)
    tol = p.tol_rel
    T = turn_graph(f, w.c, p)
    pos = list(state.positions)
    visited = state.visited.copy()
    goals = list(state.goals)
    active = state.active
    todo = set(range(n) if plan is None else plan)
    following = p.mode == "complete" and routes is not None
    rows_done = set(state.rows_done)
    sbox = swath_box(f)
    swaths: list[int] = []
    blocked: dict[int, str] = {}
    far = False
    scale = 4.0 * float(np.median(f.length_m)) + 4 * p.lam + 1.0

    def Js_for(positions: Sequence[int]) -> list[np.ndarray | None]:
        return [j_from(f, T, positions[k]) if active[k] else None for k in range(n)]

    def H_of(positions: Sequence[int]) -> float:
        return coverage_cost(Js_for(positions), phi0 * ~visited, tol)

    def safe_heads(k: int) -> set[int]:
        """Nodes UGV k may move to now (rule 1), with the fleet at ``pos``."""
        here = pos[k]
        res = {pos[j] for j in range(n) if j != k and active[j]}
        if not w.danger[here]:
            res |= {c[0] for j, c in enumerate(state.crossing) if j != k and c and active[j]}
        res |= state.refused[k]
        ho = {(c[1], c[0]) for j, c in enumerate(state.crossing) if j != k and c}
        nwo = refuge_forbidden(f, w, pos, active, k)
        return {int(f.dst[e]) for e in range(f.n_edges) if int(f.src[e]) == here
                and not (w.blocked[e] or w.danger[f.dst[e]] or int(f.dst[e]) in res
                         or int(f.dst[e]) in nwo or (here, int(f.dst[e])) in ho)}

    H_start = H_of(pos)
    moves: list[int | None] = [None] * n
    decisions: list[Decision | None] = [None] * n
    idle: list[int] = []
    needs_way: list[tuple[int, list[int]]] = []
    order, must_yield = plan_order(f, w, pos, active, sorted(todo))
    for k in order:
        if k not in todo or not active[k]:
            decisions[k] = Decision(k, None, Reason.IDLE)
            continue
        here = pos[k]
        reserved = {pos[j] for j in range(n) if j != k and active[j]}
        if not w.danger[here]:      # a UGV in danger may take a node another is leaving
            reserved |= {c[0] for j, c in enumerate(state.crossing) if j != k and c and active[j]}
        reserved |= state.refused[k]    # rule 1: nodes it refused, never entered
        head_on = {(c[1], c[0]) for j, c in enumerate(state.crossing) if j != k and c}

        def safe(e: int, reserved: set[int] = reserved, head_on: set[tuple[int, int]] = head_on
                 ) -> bool:
            a, b = int(f.src[e]), int(f.dst[e])
            return not (w.blocked[e] or w.danger[b] or b in reserved or (a, b) in head_on)

        no_way_out = refuge_forbidden(f, w, pos, active, k)
        out_edges = [e for e in range(f.n_edges) if int(f.src[e]) == here]
        cand_edges = sorted((e for e in out_edges if safe(e) and int(f.dst[e]) not in no_way_out),
                            key=lambda e: int(f.dst[e]))
        H_cur = H_of(pos)
        scores: list[tuple[float, int]] = []
        for e in cand_edges:
            u = int(f.dst[e])
            trial = list(pos)
            trial[k] = u
            s = H_of(trial)
            if p.completes:
                s += float(w.penalty[e])
            scores.append((s, u))
        best_u, best_s = None, math.inf
        for s, u in scores:
            if best_u is None or _better(s, best_s, tol):
                best_u, best_s = u, s

        move: int | None = None
        reason = Reason.HOLD
        on_route = following and routes is not None and k < len(routes.routes) and (
            not routes.active or bool(routes.active[k]))
        if (w.danger[here] or k in must_yield) and best_u is not None:
            move, reason = best_u, Reason.EVADE if w.danger[here] else Reason.YIELD
        elif on_route:
            assert routes is not None
            unsafe = [e for e in range(f.n_edges) if not safe(e)]
            Tr = turn_graph(f, w.c, p, unsafe)
            hops: dict[int, float] = {}
            direct = {int(f.dst[e]) for e in cand_edges}

            def route_hop(g: int, Tr: nx.DiGraph = Tr, here: int = here,
                          cand_edges: list[int] = cand_edges, hops: dict[int, float] = hops
                          ) -> int | None:
                u, c = next_hop(f, Tr, here, g, cand_edges, tol)
                hops[g] = c
                return u

            def box_of(a: int, b: int) -> int:
                return int(sbox[f.edge_index(a, b)])

            def direct_ok(v: int, direct: set[int] = direct) -> bool:
                return v in direct

            def stage(v: int, here: int = here) -> tuple[bool, int | None]:
                if v in state.given_up:           # no more waiting for it
                    return False, None
                return staging(f, w.arrival_s, w.danger, here, v, route_hop)

            def wait(v: int, here: int = here, hops: dict[int, float] = hops) -> bool:
                if v in state.given_up:
                    return False
                return detour_wait(f, w.arrival_s, w.danger, here, v, hops[v], scale)

            seen = visited.copy()
            seen[list(state.refused[k])] = True     # its refused nodes are not its work
            mv, target, bl, left = follow(routes.routes[k], routes.coverage, here, seen,
                                          rows_done, box_of, w.danger, direct_ok, route_hop,
                                          stage, wait)
            blocked.update(bl)
            far |= bool(bl)
            stuck = [v for v, c in bl.items() if c == "no safe path"]
            if stuck:
                needs_way.append((k, stuck))
            elif mv is None and not left:
                idle.append(k)
            if mv is not None:
                move, reason = mv, Reason.ROUTE
                goals[k] = target
                if target in hops:
                    dd = float(np.hypot(*(f.xy_m[target] - f.xy_m[here])))
                    far |= hops[target] > FAR_FACTOR * dd * math.sqrt(2) + 2 * scale
            else:
                goals[k] = None
                reason = Reason.BLOCKED if left else Reason.HOLD
        else:
            g = goals[k]
            if p.completes and g is not None and (visited[g] or phi0[g] <= 0):
                g = goals[k] = None
            unsafe = [e for e in range(f.n_edges) if not safe(e)]
            Tm = None
            if p.completes and g is not None:
                Tm = turn_graph(f, w.c, p, unsafe)
                hop, _ = next_hop(f, Tm, here, g, cand_edges, tol)
                if hop is not None:
                    move, reason = hop, Reason.GOAL
                else:
                    goals[k] = None
            if move is None and p.completes and goals[k] is None and (
                    best_u is None or not _better(best_s, H_cur, tol)):
                Tm = Tm or turn_graph(f, w.c, p, unsafe)
                Jm = j_from(f, Tm, here)
                owner = partition(Js_for(pos), tol)
                open_ = (~visited) & (phi0 > 0) & np.isfinite(Jm)
                mine = open_ & (owner == k)
                pool = mine if mine.any() else open_
                if pool.any():
                    idx = np.nonzero(pool)[0]
                    g = int(idx[np.argmin(Jm[idx])])
                    ties = [int(v) for v in idx if not _better(Jm[g], Jm[v], tol)]
                    g = min(ties)
                    hop, _ = next_hop(f, Tm, here, g, cand_edges, tol)
                    if hop is not None:
                        goals[k] = g
                        move, reason = hop, Reason.GOAL
                    else:
                        reason = Reason.BLOCKED
                elif (~visited & (phi0 > 0)).any():
                    reason = Reason.BLOCKED
                    for v in np.flatnonzero(~visited & (phi0 > 0)):
                        blocked[int(v)] = "machinery" if w.danger[v] else "no safe path"
            elif move is None and best_u is not None and _better(best_s, H_cur, tol):
                move, reason = best_u, Reason.DESCENT
        if move is not None:
            e = f.edge_index(here, move)
            if e >= 0 and sbox[e] >= 0:
                swaths.append(int(sbox[e]))
                rows_done.add(int(sbox[e]))
            pos[k] = move
            visited[move] = True
            moves[k] = move
            if goals[k] == move:
                goals[k] = None
        decisions[k] = Decision(k, move, reason, best_s if best_u is not None else math.nan)

    def aside(k: int, u: int) -> None:
        """UGV k makes way, or parks, by the edge to u (reason ``yield``)."""
        e = f.edge_index(pos[k], u)
        if sbox[e] >= 0:
            swaths.append(int(sbox[e]))
            rows_done.add(int(sbox[e]))
        pos[k] = u
        visited[u] = True
        moves[k] = u
        decisions[k] = Decision(k, u, Reason.YIELD)

    # rule 7: idle UGVs make way for blocked ones
    work = (work_nodes(f, routes, active, visited, rows_done)
            if routes is not None and idle and needs_way else set())
    chains = make_way(f, w, [pos[k] if active[k] else None for k in range(n)], sorted(idle),
                      sorted(needs_way), work)
    for chain in chains:
        for k, u in chain:
            if u not in safe_heads(k):
                break
            aside(k, u)
    # rule 8: idle UGVs beside a machine's way park off it
    for k in idle:
        if moves[k] is None:
            to = park_clear(f, w, pos[k], safe_heads(k), p.clearance_m)
            if to is not None:
                aside(k, to)
    Js = Js_for(pos)
    owner = partition(Js, tol)
    H_after = coverage_cost(Js, phi0 * ~visited, tol)
    blocked = open_blocked(f, blocked, routes.coverage if following and routes else "nodes",
                           visited, rows_done)
    needs = p.mode == "complete" and (
        routes is None or far
        or _uncovered(f, routes, state, visited, phi0, rows_done, owner, blocked, sbox))
    return StepResult(tuple(moves), tuple(d for d in decisions if d is not None), tuple(goals),
                      H_start, H_after, owner, blocked, needs, tuple(dict.fromkeys(swaths)))


def _uncovered(f: Field, routes: RoutePlan, state: FleetState, visited: np.ndarray,
               phi0: np.ndarray, rows_done: set[int], owner: np.ndarray,
               blocked: dict[int, str], sbox: np.ndarray) -> bool:
    """A UGV left or joined, or open work that some UGV reaches is on no active route."""
    n = len(state.positions)
    if len(routes.routes) != n or (routes.active and tuple(routes.active) != state.active):
        return True
    if routes.coverage == "nodes":
        on = {v for k, r in enumerate(routes.routes) if state.active[k] for v in r
              if v not in state.refused[k]}
        nobody = out_of_reach(f, state)
        return any(not visited[v] and phi0[v] > 0 and owner[v] >= 0 and v not in on
                   and v not in blocked and v not in nobody for v in range(f.n_nodes))
    on_b = {int(sbox[f.edge_index(a, b)]) for k in range(n) if state.active[k]
            for a, b in routes.swaths(k)}
    return any(b not in rows_done and b not in on_b for b in range(len(f.boxes)))
