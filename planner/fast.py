"""The product's planner: the step rule of :mod:`planner.oracle`, computed fast.

What makes it fast (and still exact):

- The turn-aware graph is built once per field (:class:`planner.turns.TurnGraph`); a weight
  change only refills the CSR data array.
- J from a node is one ``scipy.sparse.csgraph.dijkstra`` run, cached per (weights, node):
  when the weights did not change since the last step, a UGV's J is not searched again.
- H does not depend on how ties are split, only on ``sum(phi * min_k J_k)``. For UGV k at p
  with the others' least cost M, a candidate u scores ``sum(phi * min(J_u, M))``, and J_u
  only matters where it is below M. Every state on such a path has cost < M(v) + lam, and
  J_u >= J_p - c(p, u) - lam, so the search for all of k's candidates runs at once on the
  sub-graph of states at nodes where ``J_p < M + max c(p, u) + 2 lam``: roughly k's own cell
  instead of the whole field. Distances on the sub-graph are exact where they matter and
  too large elsewhere, which ``min(., M)`` absorbs.
- Goal searches (complete mode) are bounded by ``limit`` and widened only when needed.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from planner.field import Field
from planner.fleet import Decision, FleetState, Reason, StepResult
from planner.model import Params
from planner.turns import TurnGraph
from planner.safety import plan_order
from planner.weights import EdgeWeights

__all__ = ["FastPlanner"]

_CACHE_ENTRIES = 64


def _better(a: float, b: float, tol: float) -> bool:
    return a < b - tol * abs(b) - 1e-12


class FastPlanner:
    """Plans steps on one field; keeps caches across steps (results do not depend on them).

    Parameters
    ----------
    f : Field
    p : Params

    Examples
    --------
    >>> from planner.field import grid_field
    >>> from planner.weights import edge_weights
    >>> f = grid_field(4, 4); p = Params(mode="paper")
    >>> fp = FastPlanner(f, p)
    >>> r = fp.step(edge_weights(f, [], [], p), f.phi(), FleetState.start([0, 24, 56], 64))
    >>> round(r.H, 2), r.moves
    (473.44, (1, 25, 57))
    """

    def __init__(self, f: Field, p: Params) -> None:
        self.f = f
        self.p = p
        self.tg = TurnGraph(f, p.turn_deg)
        self._key: bytes | None = None
        self._data: np.ndarray = np.zeros(0)
        self._A: sp.csr_matrix | None = None
        self._J: OrderedDict[int, np.ndarray] = OrderedDict()
        self.stats = {"full_searches": 0, "bounded_searches": 0, "goal_searches": 0,
                      "cache_hits": 0}

    # -- weights and J ------------------------------------------------------------------

    def _set_weights(self, w: EdgeWeights) -> None:
        if w.key != self._key:
            self._key = w.key
            self._data = self.tg.data(w.c, self.p.lam)
            self._A = self.tg.matrix(self._data)
            self._J.clear()

    def _full(self, nodes: Sequence[int]) -> dict[int, np.ndarray]:
        """Full J from each node (cached while the weights stay the same)."""
        out: dict[int, np.ndarray] = {}
        missing = []
        for v in dict.fromkeys(int(v) for v in nodes):
            if v in self._J:
                self._J.move_to_end(v)
                out[v] = self._J[v]
                self.stats["cache_hits"] += 1
            else:
                missing.append(v)
        if missing:
            d = dijkstra(self._A, directed=True,
                         indices=np.asarray(self.tg.start_state(np.array(missing))))
            J = self.tg.node_min(d)
            self.stats["full_searches"] += len(missing)
            for i, v in enumerate(missing):
                J[i, v] = 0.0
                out[v] = self._J[v] = J[i]
            while len(self._J) > _CACHE_ENTRIES:
                self._J.popitem(last=False)
        return out

    def j_from(self, w: EdgeWeights, v: int) -> np.ndarray:
        """J(v, .) for this step's weights."""
        self._set_weights(w)
        return self._full([v])[v]

    def _bounded(self, cands: Sequence[int], region: np.ndarray) -> np.ndarray:
        """J from each candidate, exact where it beats the others (see module docstring)."""
        tg = self.tg
        states = np.concatenate([np.nonzero(region[tg.state_node])[0],
                                 tg.n_edges + np.asarray(cands)])
        sub = self._A[states][:, states]
        src = np.arange(len(states) - len(cands), len(states))
        d = dijkstra(sub, directed=True, indices=src)
        self.stats["bounded_searches"] += len(cands)
        J = np.full((len(cands), tg.n_nodes), np.inf)
        edge_states = states[:-len(cands)]
        nodes = tg.state_node[edge_states]
        for i in range(len(cands)):
            np.minimum.at(J[i], nodes, d[i, :len(edge_states)])
            J[i, cands[i]] = 0.0
        return J

    # -- safety -------------------------------------------------------------------------

    def _unsafe_edges(self, w: EdgeWeights, reserved: set[int],
                      head_on: set[tuple[int, int]]) -> np.ndarray:
        f = self.f
        bad_node = w.danger.copy()
        if reserved:
            bad_node[list(reserved)] = True
        unsafe = w.blocked | bad_node[f.dst]
        for a, b in head_on:
            e = f.edge_index(a, b)
            if e >= 0:
                unsafe[e] = True
        return unsafe

    def _masked(self, unsafe: np.ndarray) -> sp.csr_matrix:
        data = self._data.copy()
        data[unsafe[self.tg.t_edge]] = np.inf
        return self.tg.matrix(data)

    def _nearest_goal(self, Am: sp.csr_matrix, here: int, pools: Sequence[np.ndarray],
                      scale: float) -> int | None:
        """The node of the first non-empty pool with the least safe cost from ``here``."""
        tol = self.p.tol_rel
        limit = scale
        while True:
            d = dijkstra(Am, directed=True, indices=int(self.tg.start_state(here)),
                         limit=limit)
            self.stats["goal_searches"] += 1
            Jm = self.tg.node_min(d)[0]
            Jm[here] = np.inf
            reached_all = not np.isinf(limit)
            for pool in pools:
                idx = np.nonzero(pool & np.isfinite(Jm))[0]
                if idx.size:
                    m = float(Jm[idx].min())
                    # all ties are inside the limit too (the limit has slack)
                    if m * (1 + 10 * tol) + 1e-9 < limit or np.isinf(limit):
                        ties = idx[~(Jm[idx] > m + tol * abs(m) + 1e-12)]
                        return int(ties.min())
                    break
                if pool.any() and reached_all and np.isfinite(limit):
                    break      # the pool has nodes, maybe beyond the limit: widen
            else:
                if np.isinf(limit):
                    return None
            if np.isinf(limit):
                return None
            limit = limit * 4 if limit < 1e12 else np.inf

    def _next_hop(self, Am: sp.csr_matrix, here: int, goal: int, first_edges: Sequence[int],
                  scale: float) -> int | None:
        """First node of the least safe turn-aware path here -> goal (ties: lowest id)."""
        tg, f, tol = self.tg, self.f, self.p.tol_rel
        if not first_edges:
            return None
        AT = Am.T.tocsr()
        lo, hi = int(tg.node_start[goal]), (int(tg.node_start[goal + 1]) if goal + 1 < f.n_nodes
                                             else tg.n_edges)
        targets = np.arange(lo, hi)
        fe = sorted(first_edges, key=lambda e: int(f.dst[e]))
        limit = scale
        while True:
            d = dijkstra(AT, directed=True, indices=targets, limit=limit, min_only=True)
            self.stats["goal_searches"] += 1
            best_u, best = None, math.inf
            for e in fe:
                s = int(tg.edge_state[e])
                if not np.isfinite(d[s]):
                    continue
                cost = float(self._data_first(e)) + float(d[s])
                if best_u is None or _better(cost, best, tol):
                    best_u, best = int(f.dst[e]), cost
            if best_u is not None and (best * (1 + 10 * tol) + 1e-9 < limit or np.isinf(limit)):
                return best_u
            if np.isinf(limit):
                return None
            limit = limit * 4 if limit < 1e12 else np.inf

    def _data_first(self, e: int) -> float:
        return float(self._w.c[e])

    # -- the step -----------------------------------------------------------------------

    def step(self, w: EdgeWeights, phi0: np.ndarray, state: FleetState,
             plan: Sequence[int] | None = None) -> StepResult:
        """One planning step; identical decisions to :func:`planner.oracle.oracle_step`."""
        f, p = self.f, self.p
        tol = p.tol_rel
        self._set_weights(w)
        self._w = w
        n = len(state.positions)
        pos = list(state.positions)
        visited = state.visited.copy()
        goals = list(state.goals)
        active = state.active
        todo = set(range(n) if plan is None else plan)
        phi = phi0 * ~visited
        scale = 4.0 * float(np.median(f.length_m)) + 4 * p.lam + 1.0

        act = [k for k in range(n) if active[k]]
        Js = self._full([pos[k] for k in act])
        H_start = float(np.sum(phi * self._least([Js[pos[k]] for k in act])))
        moves: list[int | None] = [None] * n
        decisions: list[Decision | None] = [None] * n
        order, must_yield = plan_order(f, w, pos, active, sorted(todo))
        for k in order:
            if k not in todo or not active[k]:
                decisions[k] = Decision(k, None, Reason.IDLE)
                continue
            here = pos[k]
            others = [j for j in act if j != k]
            Jfull = self._full([pos[j] for j in act])
            Jp = Jfull[here]
            M = self._least([Jfull[pos[j]] for j in others]) if others else np.full(
                f.n_nodes, np.inf)
            H_cur = float(np.sum(phi * np.minimum(Jp, M)))
            reserved = {pos[j] for j in others}
            reserved |= {c[0] for j, c in enumerate(state.crossing) if j != k and c and active[j]}
            head_on = {(c[1], c[0]) for j, c in enumerate(state.crossing) if j != k and c}
            lo, hi = int(f.out_ptr[here]), int(f.out_ptr[here + 1])
            out_edges = list(range(lo, hi))
            unsafe = self._unsafe_edges(w, reserved, head_on)
            cand_edges = [e for e in out_edges if not unsafe[e]]   # sorted by dst already
            cands = [int(f.dst[e]) for e in cand_edges]
            best_u, best_s = None, math.inf
            if cands:
                cached = [u for u in cands if u in self._J]
                rest = [u for u in cands if u not in self._J]
                Ju: dict[int, np.ndarray] = {u: self._J[u] for u in cached}
                if rest:
                    margin = max(float(w.c[e]) for e in cand_edges) + 2 * p.lam
                    region = Jp < M + margin + 1e-9 * (1 + np.abs(M))
                    region[rest] = True
                    B = self._bounded(rest, region)
                    for i, u in enumerate(rest):
                        Ju[u] = B[i]
                for e, u in zip(cand_edges, cands, strict=True):
                    s = float(np.sum(phi * np.minimum(Ju[u], M)))
                    if p.mode == "complete":
                        s += float(w.penalty[e])
                    if best_u is None or _better(s, best_s, tol):
                        best_u, best_s = u, s

            move: int | None = None
            reason = Reason.HOLD
            if (w.danger[here] or k in must_yield) and best_u is not None:
                move, reason = best_u, Reason.EVADE if w.danger[here] else Reason.YIELD
            else:
                g = goals[k]
                if p.mode == "complete" and g is not None and (visited[g] or phi0[g] <= 0):
                    g = goals[k] = None
                Am = None
                if p.mode == "complete" and g is not None:
                    Am = self._masked(unsafe)
                    hop = self._next_hop(Am, here, g, cand_edges, scale)
                    if hop is not None:
                        move, reason = hop, Reason.GOAL
                    else:
                        goals[k] = None
                if move is None and p.mode == "complete" and goals[k] is None and (
                        best_u is None or not _better(best_s, H_cur, tol)):
                    Am = Am if Am is not None else self._masked(unsafe)
                    open_ = (~visited) & (phi0 > 0)
                    if open_.any():
                        mine = open_ & (Jp <= self._owner_bound(k, act, pos, Jfull, tol))
                        pools = [mine, open_] if mine.any() else [open_]
                        g = self._nearest_goal(Am, here, pools, scale)
                        hop = None if g is None else self._next_hop(Am, here, g, cand_edges,
                                                                    scale)
                        if g is not None and hop is not None:
                            goals[k] = g
                            move, reason = hop, Reason.GOAL
                        else:
                            reason = Reason.BLOCKED
                elif move is None and best_u is not None and _better(best_s, H_cur, tol):
                    move, reason = best_u, Reason.DESCENT
            if move is not None:
                pos[k] = move
                visited[move] = True
                phi[move] = 0.0
                moves[k] = move
                if goals[k] == move:
                    goals[k] = None
            decisions[k] = Decision(k, move, reason, best_s if best_u is not None else math.nan)
        Jfin = self._full([pos[k] for k in act])
        owner = self._partition([Jfin[pos[k]] if active[k] else None for k in range(n)], tol)
        H_after = float(np.sum(phi0 * ~visited * self._least([Jfin[pos[k]] for k in act])))
        return StepResult(tuple(moves), tuple(d for d in decisions if d is not None), tuple(goals), H_start, H_after, owner)

    # -- helpers ------------------------------------------------------------------------

    @staticmethod
    def _least(Js: Sequence[np.ndarray]) -> np.ndarray:
        if not Js:
            return np.zeros(0)
        m = Js[0].copy()
        for J in Js[1:]:
            np.minimum(m, J, out=m)
        return m

    @staticmethod
    def _partition(Js: Sequence[np.ndarray | None], tol: float) -> np.ndarray:
        """Owner of each node: the lowest UGV index whose J is least within ``tol``."""
        present = [J for J in Js if J is not None]
        m = FastPlanner._least(present)
        owner = np.full(m.shape[0], -1, dtype=np.int64)
        thr = m + tol * np.abs(m) + 1e-12
        for k in range(len(Js) - 1, -1, -1):
            J = Js[k]
            if J is not None:
                owner[J <= thr] = k
        owner[np.isinf(m)] = -1
        return owner

    def _owner_bound(self, k: int, act: Sequence[int], pos: Sequence[int],
                     Jfull: dict[int, np.ndarray], tol: float) -> np.ndarray:
        """Threshold such that ``J_k <= bound`` means node v belongs to UGV k's cell."""
        lower = [Jfull[pos[j]] for j in act if j < k]
        higher = [Jfull[pos[j]] for j in act if j > k]
        m_all = self._least([Jfull[pos[j]] for j in act])
        thr = m_all + tol * np.abs(m_all) + 1e-12
        # k owns v iff J_k <= thr and no lower index j has J_j <= thr
        blocked = np.zeros(len(m_all), dtype=bool)
        for J in lower:
            blocked |= J <= thr
        del higher
        return np.where(blocked | np.isinf(m_all), -np.inf, thr)
