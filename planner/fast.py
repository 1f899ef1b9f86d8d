"""The product's planner: the step rule of :mod:`planner.oracle`, computed fast.

What makes it fast (and still exact):

- The turn-aware graph is built once per field (:class:`planner.turns.TurnGraph`); a weight
  change only refills the CSR data array.
- **J with bounds.** The planner keeps, per node q (while the weights stay the same), an
  *entry* ``(U, L)``: two arrays with ``L <= J(q, .) <= U`` everywhere; J is known where
  ``L == U``. A full search gives ``L = U = J``. Most entries come from *bounded* searches
  on a sub-graph (``TurnGraph.sub_matrix``): distances there are costs of real paths, so
  ``U >= J``; and a bounded search carries a certificate (below) ``J < B => U = J``, so
  ``L = min(U, B)`` is a lower bound (where ``U >= B``, J < B is impossible). Entries for one
  node are merged by ``U = min(U1, U2)``, ``L = max(L1, L2)``.
- **What H and the partition need.** H does not depend on how ties are split, only on
  ``sum(phi * min_k J_k)``. Every consumer checks that the minimum it needs is determined:
  ``min_k L_k == min_k U_k`` on the nodes that matter (phi > 0 for H and scores; every node
  for the partition, which also needs each ``J_k <= thr`` decided: ``U_k <= thr`` or
  ``L_k > thr``). Where a check fails, the entries that leave it open are searched again
  (a bounded search against the current fleet, then, if still open, a full search): the
  result never depends on the bounds, only the work does.
- **The certificate.** Let m be any minimum of true J's (of some UGVs) and S >= 0 a slack. On
  a least path from q to a node v with ``J_q(v) < m(v) + S``, a state at node x with cost d
  has ``d <= J_q(v) - rest`` and ``m(v) <= m(x) + rest + lam`` (from m's best state at x,
  follow the path: at most one more turn), so ``d < m(x) + S + lam``, and ``J_q(x) <= d``.
  So a search on the sub-graph of the nodes x where a lower bound ``lb_q(x)`` of ``J_q(x)``
  is below ``m_hi(x) + S + lam`` (``m_hi >= m``) finds every such v exactly: ``B = m_lo + S``
  with ``m_lo <= m``; it may also stop at the largest threshold on the region (``limit``),
  since every state it needs costs less. Lower bounds of J: the straight-line distance
  and landmarks (both need every weight at least its base length, which Eq. 1-3
  guarantee; checked per weights, else left out): ``J(q, x) >= J0(l, x) - J0(l, q) - lam`` for J0 on the base
  lengths from a few extreme nodes l, computed once per field (on a grid, the corners give
  the Manhattan distance); an older entry's L; and for a candidate u next to p,
  ``J_u(x) >= J_p(x) - c(p, u) - lam`` (p -> u, then u's path, at most one more turn).
  ``S`` = the longest edge plus two turns: a neighbour's candidate is at most one edge from
  it, so an entry stays useful for the next UGVs and steps. A region of most of the field
  is searched in full instead (exact, and no sub-graph to build).
- **Candidates.** A UGV's candidates are searched together on one sub-graph (m = the other
  UGVs' least cost): its own cell plus a band, instead of the whole field; and only those
  whose score can matter: the score's lower bound from ``lb_u`` prunes the others
  (:meth:`FastPlanner._scores` argues why the choice cannot change). The node a UGV moves
  to was a candidate, so its entry is usually there: no full search after a move. With
  several positions unknown (a new field or new weights) one multi-source search gives
  the fleet's exact least cost m, then one bounded search per position. Entries live
  across steps while the weights do not change.
- Goal searches (complete mode) are bounded by ``limit`` and widened only when needed; the
  safe graph and its transpose share one masked weight array.

What limits it: scipy's Dijkstra over the cells and bands (each UGV's own cell is searched
about twice per step: once as a position when weights change, once for its best candidate),
plus per-search overhead (sub-graph and CSR construction, input validation) on small fields.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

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
from planner.turns import TurnGraph
from planner.weights import EdgeWeights

__all__ = ["FastPlanner"]

_CACHE_ENTRIES = 96
#: a region with more than this share of the nodes is searched in full
_FULL_SHARE = 0.6
_GOAL_CACHE = 64         # goals whose reverse search is kept (long route legs)
#: relative and absolute slack on region tests (rounding of summed weights)
_EPS_REL, _EPS_ABS = 1e-9, 1e-9

# an entry: (U, L) with L <= J <= U; L is U itself when the entry is exact
_Entry = tuple[np.ndarray, np.ndarray]


def _better(a: float, b: float, tol: float) -> bool:
    return a < b - tol * abs(b) - 1e-12


def _has_route(routes: RoutePlan | None, k: int) -> bool:
    """Whether the plan has a route for UGV k (it was active when planned)."""
    return (routes is not None and k < len(routes.routes)
            and (not routes.active or bool(routes.active[k])))


def _far(f: Field, here: int, target: int, cost: float, scale: float) -> bool:
    """A leg much dearer than the straight line (a long detour): the plan is far from
    the state, a new one is wanted."""
    d = float(np.hypot(*(f.xy_m[target] - f.xy_m[here])))
    return cost > FAR_FACTOR * d * math.sqrt(2) + 2 * scale


def _safe_edges(f: Field, w: EdgeWeights, state: FleetState, pos: Sequence[int], k: int
                ) -> tuple[list[int], set[int], set[tuple[int, int]]]:
    """UGV k's safe first edges (by head node), the nodes others hold or leave, and the
    edges others cross (reversed: head-on for k), with the fleet at ``pos``."""
    here = pos[k]
    active = state.active
    reserved = {pos[j] for j in range(len(pos)) if j != k and active[j]}
    if not w.danger[here]:  # a UGV in danger may take a node another is leaving
        reserved |= {c[0] for j, c in enumerate(state.crossing) if j != k and c and active[j]}
    reserved |= state.refused[k]        # nodes it refused: never sent there, nor through
    head_on = {(c[1], c[0]) for j, c in enumerate(state.crossing) if j != k and c}
    lo, hi = int(f.out_ptr[here]), int(f.out_ptr[here + 1])
    no_way_out = refuge_forbidden(f, w, pos, active, k)
    edges = [e for e in range(lo, hi)           # sorted by dst already
             if not (w.blocked[e] or w.danger[f.dst[e]] or int(f.dst[e]) in reserved
                     or int(f.dst[e]) in no_way_out or (here, int(f.dst[e])) in head_on)]
    return edges, reserved, head_on


def _causes(nodes: np.ndarray, w: EdgeWeights) -> dict[int, str]:
    return {int(v): ("machinery" if w.danger[v] else "no safe path") for v in nodes}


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
        self._J: OrderedDict[int, _Entry] = OrderedDict()
        self._refreshed: set[int] = set()
        # the Euclidean lower bound needs every weight >= the straight-line edge length
        chord = np.hypot(*(f.xy_m[f.dst] - f.xy_m[f.src]).T)
        self._chord_ok = bool(np.all(f.length_m >= chord * (1 - 1e-12)))
        self._eu_ok = False
        self._marks = self._landmarks()
        self._marks_ok = np.isfinite(self._marks)
        self._x, self._y = f.xy_m[:, 0].copy(), f.xy_m[:, 1].copy()
        self._lb0: dict[int, np.ndarray] = {}     # _euclid per node (weight-independent)
        # certificate slack of seeds and refreshes (positions: next steps move UGVs an edge)
        self._slack = float(np.max(f.length_m, initial=0.0)) + 2.0 * p.lam
        # certificate slack of candidate searches (tuning only; any value >= 0 is exact)
        self._cand_slack = self._slack
        self._hop_cost = math.inf
        # long route legs: per goal, the reverse search on the graph without the edges
        # unsafe for everyone (reused while the weights and safety sets stay; _cached_hop)
        self._goal_base: np.ndarray | None = None
        self._goal_key = b""
        self._goals: OrderedDict[int, tuple[np.ndarray, sp.csr_matrix]] = OrderedDict()
        self._goal_fwd: sp.csr_matrix | None = None
        self._state_edge = np.full(self.tg.n_states, -1, dtype=np.int64)
        self._state_edge[self.tg.edge_state] = np.arange(f.n_edges)
        self._route_key: tuple[int, tuple[frozenset[int], ...]] | None = None
        self._route_ref: RoutePlan | None = None
        self._route_mask = np.zeros(0, dtype=bool)
        self.stats = {"full_searches": 0, "bounded_searches": 0, "goal_searches": 0,
                      "cache_hits": 0, "multi_searches": 0, "refreshes": 0}

    # -- weights and entries ------------------------------------------------------------

    def _set_weights(self, w: EdgeWeights) -> None:
        if w.key != self._key:
            self._key = w.key
            self._data = self.tg.data(w.c, self.p.lam)
            self._A = self.tg.matrix(self._data)
            self._J.clear()
            self._eu_ok = bool(np.all(w.c >= self.f.length_m))

    def _entry(self, v: int) -> _Entry | None:
        e = self._J.get(v)
        if e is not None:
            self._J.move_to_end(v)
            self.stats["cache_hits"] += 1
        return e

    def _put(self, v: int, U: np.ndarray, L: np.ndarray) -> None:
        """Store (or merge into the stored) entry of v."""
        old = self._J.get(v)
        if old is not None and old[1] is old[0]:
            U = L = old[0]                  # already exact
        elif old is not None and L is not U:
            U = np.minimum(U, old[0])
            L = np.minimum(np.maximum(L, old[1]), U)
        self._J[v] = (U, L)
        self._J.move_to_end(v)

    def _trim(self) -> None:
        """Drop the least recently used entries (between steps only: during a step every
        entry it touched must stay)."""
        while len(self._J) > _CACHE_ENTRIES:
            self._J.popitem(last=False)

    def _full(self, nodes: Sequence[int]) -> None:
        """Exact entries for ``nodes`` (one batched search)."""
        nodes = list(dict.fromkeys(int(v) for v in nodes))
        if not nodes:
            return
        d = dijkstra(self._A, directed=True,
                     indices=np.asarray(self.tg.start_state(np.array(nodes))))
        J = self.tg.node_min(d)
        self.stats["full_searches"] += len(nodes)
        for i, v in enumerate(nodes):
            J[i, v] = 0.0
            U = J[i].copy()
            self._J.pop(v, None)
            self._put(v, U, U)

    def j_from(self, w: EdgeWeights, v: int) -> np.ndarray:
        """J(v, .) for this step's weights."""
        self._set_weights(w)
        e = self._J.get(int(v))
        if e is None or e[1] is not e[0]:
            self._full([int(v)])
            e = self._J[int(v)]
        return e[0]

    def _landmarks(self) -> np.ndarray:
        """J0 (J on the base lengths) from a few extreme nodes, once per field (rows)."""
        xy = self.f.xy_m
        if len(xy) == 0:
            return np.zeros((0, 0))
        keys = [xy[:, 0] + xy[:, 1], xy[:, 0] - xy[:, 1], xy[:, 0], xy[:, 1]]
        marks = sorted({int(np.argmin(k)) for k in keys} | {int(np.argmax(k)) for k in keys})
        A0 = self.tg.matrix(self.tg.data(self.f.length_m, self.p.lam))
        d = dijkstra(A0, directed=True, indices=np.asarray(self.tg.start_state(np.array(marks))))
        D = self.tg.node_min(d)
        D[np.arange(len(marks)), marks] = 0.0
        return D

    def _euclid(self, v: int) -> np.ndarray:
        """A lower bound of J(v, .) valid while every weight is at least its base length.

        The straight-line distance (edges are at least their chords), and for each
        landmark l (module :meth:`_landmarks`): ``J0(l, x) <= J0(l, v) + J0(v, x) + lam``
        (l's path to v, then v's path: at most one more turn), so
        ``J(v, x) >= J0(v, x) >= J0(l, x) - J0(l, v) - lam``. 0 when a weight is below its
        base length.
        """
        if not self._eu_ok:
            return np.zeros(self.f.n_nodes)
        got = self._lb0.get(v)
        if got is None:
            if len(self._lb0) >= _CACHE_ENTRIES:
                self._lb0.clear()
            got = self._lb0[v] = self._euclid_new(v)
        return got

    def _euclid_new(self, v: int) -> np.ndarray:
        if self._chord_ok:
            lb = np.hypot(self._x - self._x[v], self._y - self._y[v])
        else:
            lb = np.zeros(self.f.n_nodes)
        D, lam = self._marks, self.p.lam
        for r in range(D.shape[0]):
            if self._marks_ok[r, v]:
                np.maximum(lb, D[r] - (D[r, v] + lam), out=lb)
        return lb * (1 - 1e-9) - 1e-9

    def _bounded(self, sources: Sequence[int], region: np.ndarray, bound_hi: np.ndarray
                 ) -> tuple[np.ndarray, bool]:
        """J from each source on the sub-graph of ``region`` (rows: sources), and whether
        it is exact (a full search, when the region is most of the field).

        ``bound_hi`` is the region's threshold (``m_hi + S + lam``); states costlier than
        its largest value on the region lie on no path the certificate needs, so the
        search stops there (``limit``).
        """
        tg = self.tg
        src = np.asarray(sources, dtype=np.int64)
        region = region.copy()
        region[src] = True
        if np.count_nonzero(region) > _FULL_SHARE * len(region):
            # most of the field: a plain full search is as cheap, and exact
            d = dijkstra(self._A, directed=True, indices=np.asarray(tg.start_state(src)))
            self.stats["full_searches"] += len(src)
            J = tg.node_min(d)
            J[np.arange(len(src)), src] = 0.0
            return J, True
        sub, nodes, n_e = tg.sub_matrix(region, self._data, src)
        ne = int(n_e[0])
        hi = bound_hi[nodes]
        lim = float(hi.max()) if len(hi) else 0.0
        limit = lim * (1 + _EPS_REL) + _EPS_ABS if np.isfinite(lim) else np.inf
        d = dijkstra(sub, directed=True, indices=ne + np.arange(len(src)), limit=limit)
        self.stats["bounded_searches"] += len(src)
        J = tg.sub_node_min(d, nodes, ne)
        J[np.arange(len(src)), src] = 0.0
        return J, False

    def _store(self, q: int, U: np.ndarray, exact: bool, cert: np.ndarray) -> None:
        """Store a bounded search's result with its certificate ``J < cert => U == J``.

        The lower bound also takes the geometric one (:meth:`_euclid`): far from q it is
        much stronger than the certificate, so other UGVs' checks pass without searches.
        """
        if exact:
            self._put(q, U, U)
            return
        low = np.maximum(np.minimum(U, cert), self._euclid(q))
        self._put(q, U, np.minimum(low, U))

    @staticmethod
    def _in_region(lb: np.ndarray, hi: np.ndarray) -> np.ndarray:
        return lb < hi * (1 + _EPS_REL) + _EPS_ABS

    def _min_of(self, qs: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """(min U, min L) over the entries of ``qs`` (inf if none)."""
        V = self.f.n_nodes
        if not qs:
            return np.full(V, np.inf), np.full(V, np.inf)
        es = [self._J[q] for q in qs]
        mu = es[0][0].copy()
        ml = es[0][1].copy()
        for U, L in es[1:]:
            np.minimum(mu, U, out=mu)
            np.minimum(ml, L, out=ml)
        return mu, ml

    def _seed(self, fleet: Sequence[int]) -> None:
        """Entries for the fleet's positions that have none.

        One missing: a full search. Several: one multi-source search gives the exact least
        cost m over the fleet, then each missing position q gets a bounded search on
        ``{x : lb_q(x) < m(x) + S + lam}`` with ``B = m + S`` (module docstring).
        """
        missing = [q for q in dict.fromkeys(fleet) if q not in self._J]
        for q in fleet:
            if q in self._J:
                self._entry(q)
        if len(missing) <= 1:
            self._full(missing)
            return
        tg = self.tg
        d = dijkstra(self._A, directed=True, indices=np.asarray(tg.start_state(np.array(fleet))),
                     min_only=True)
        self.stats["multi_searches"] += 1
        m = tg.node_min(d)[0]
        m[list(fleet)] = 0.0
        S, lam = self._slack, self.p.lam
        hi = m + S + lam
        for q in missing:
            region = self._in_region(self._euclid(q), hi)
            J, exact = self._bounded([q], region, hi)
            self._store(q, J[0], exact, m + S)

    def _ensure(self, q: int, fleet: Sequence[int]) -> None:
        """An entry for q (a node a UGV moved to whose score was not needed): a bounded
        search against the rest of ``fleet``, as in :meth:`_refresh`."""
        if q in self._J:
            return
        others = [j for j in fleet if j != q]
        if not others:
            self._full([q])
            return
        mu, ml = self._min_of(others)
        hi = mu + self._slack + self.p.lam
        J, exact = self._bounded([q], self._in_region(self._euclid(q), hi), hi)
        self._store(q, J[0], exact, ml + self._slack)

    def _refresh(self, q: int, fleet: Sequence[int]) -> None:
        """Tighten q's entry: a bounded search against the rest of ``fleet`` the first
        time in a step, a full search after that."""
        self.stats["refreshes"] += 1
        others = [j for j in fleet if j != q]
        if q in self._refreshed or not others or q not in self._J:
            self._full([q])
            return
        self._refreshed.add(q)
        mu, ml = self._min_of(others)
        S, lam = self._slack, self.p.lam
        hi = mu + S + lam
        lb = np.maximum(self._euclid(q), self._J[q][1])
        J, exact = self._bounded([q], self._in_region(lb, hi), hi)
        self._store(q, J[0], exact, ml + S)

    def _exact_min(self, qs: Sequence[int], need: np.ndarray, fleet: Sequence[int]
                   ) -> tuple[np.ndarray, np.ndarray]:
        """(min U, min L) over ``qs``, refreshed until both are equal on ``need``."""
        while True:
            mu, ml = self._min_of(qs)
            open_ = need & (ml < mu)
            if not open_.any():
                return mu, ml
            for q in qs:
                U, L = self._J[q]
                if L is not U and np.any(open_ & (mu > L)):
                    self._refresh(q, fleet)

    def _exact_partition(self, qs: Sequence[int | None], need: np.ndarray,
                         fleet: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Owner per node (Eq. 6, ties to the lowest index, -1 unreachable) and the least
        J; exact on ``need``. ``qs[k]`` is UGV k's node (None: inactive)."""
        present = [q for q in qs if q is not None]
        tol = self.p.tol_rel
        while True:
            m, _ = self._exact_min(present, need, fleet)
            thr = m + tol * np.abs(m) + 1e-12
            again = False
            for q in present:
                U, L = self._J[q]
                if L is not U and np.any(need & (thr >= L) & (thr < U)):
                    self._refresh(q, fleet)
                    again = True
            if not again:
                break
        owner = np.full(m.shape[0], -1, dtype=np.int64)
        for k in range(len(qs) - 1, -1, -1):
            qk = qs[k]
            if qk is not None:
                owner[self._J[qk][0] <= thr] = k
        owner[np.isinf(m)] = -1
        return owner, m

    def _scores(self, here: int, cand_edges: Sequence[int], cands: Sequence[int],
                others: Sequence[int], need: np.ndarray, fleet: Sequence[int],
                phi: np.ndarray) -> dict[int, float]:
        """Exact scores of the candidates that can matter to the choice (by node).

        A candidate's score has the lower bound ``sum(phi * min(lb_u, M_lo))`` (+ its edge
        penalty in complete mode), ``lb_u`` a lower bound of J_u (:meth:`_lower_cand`).
        The candidate with the least bound is scored exactly first; a candidate is left
        out only while its bound exceeds ``(s_max + 1e-12) / (1 - tol)`` for the largest
        exact score s_max. Leaving such candidates out does not change the choice of the
        step rule's loop (in node order, replace the best when lower by more than tol):
        a left-out u is higher than every scored one, so it can be the best only while
        no scored candidate has been seen (a scored one never loses to it), and the next
        scored candidate replaces it (lower by more than tol), as it replaces "none" in
        the loop without u.
        """
        p = self.p
        tol = p.tol_rel
        pen = {int(self.f.dst[e]): (float(self._w.penalty[e]) if p.completes else 0.0)
               for e in cand_edges}
        mu, ml = self._min_of(others)
        lb_s: dict[int, float] = {}
        for u in cands:
            lb = self._lower_cand(here, cand_edges, u)
            lb_s[u] = self._dot(phi, np.minimum(lb, ml), need) + pen[u]
        scored: dict[int, float] = {}
        todo = [min(cands, key=lambda u: (lb_s[u], u))]
        while todo:
            M, Us = self._candidates(here, cand_edges, todo, others, need, fleet)
            for u, U in zip(todo, Us, strict=True):
                scored[u] = self._dot(phi, np.minimum(U, M), need) + pen[u]
            s_max = max(scored.values())
            cut = (s_max * (1 + 1e-11) + 2e-12) / (1 - tol) if tol < 1 else math.inf
            todo = [u for u in cands if u not in scored and not lb_s[u] > cut]
        return scored

    def _lower_cand(self, here: int, cand_edges: Sequence[int], u: int) -> np.ndarray:
        """A lower bound of J_u for a candidate u next to ``here`` (see _search_cands)."""
        c = next(float(self._w.c[e]) for e in cand_edges if int(self.f.dst[e]) == u)
        lb = np.maximum(self._euclid(u), self._J[here][1] - c - self.p.lam)
        e = self._J.get(u)
        if e is not None:
            np.maximum(lb, e[1], out=lb)
        return lb

    def _candidates(self, here: int, cand_edges: Sequence[int], cands: Sequence[int],
                    others: Sequence[int], need: np.ndarray, fleet: Sequence[int]
                    ) -> tuple[np.ndarray, list[np.ndarray]]:
        """The others' least cost M and each candidate's U, such that
        ``min(J_u, M_true) == min(U_u, M)`` on ``need`` for every candidate u.

        A score is decided at v when ``min(L_u, M_lo) == min(U_u, M_hi)``. Where it is not
        and M is open there, the others' entries are tightened; where M is known, u's own
        entry is: a fresh bounded search against this M always decides it (where
        ``U_u < M_lo + S`` it is exact, elsewhere both sides are M), and a full search is
        the last resort.
        """
        fresh: set[int] = set()
        full_done: set[int] = set()
        first = True
        while True:
            mu, ml = self._min_of(others)
            todo = [u for u in cands if u not in self._J]
            if first:
                # cached entries too weak where M is known: search them with the rest
                todo += [u for u in cands if u in self._J
                         and self._open(u, mu, ml, need)[1]]
                first = False
            if todo:
                self._search_cands(here, cand_edges, todo, mu, ml)
                fresh.update(todo)
            bad_m = np.zeros(self.f.n_nodes, dtype=bool)
            bad_u: list[int] = []
            for u in cands:
                m_open, u_open = self._open(u, mu, ml, need)
                if m_open is not None:
                    bad_m |= m_open
                elif u_open:
                    bad_u.append(u)
            if not bad_m.any() and not bad_u:
                return mu, [self._J[u][0] for u in cands]
            if bad_m.any():
                # the others' minimum is open where it decides a score
                self._exact_min(others, bad_m, fleet)
                continue
            # M is known there: the candidate's own entry is too weak
            again = [u for u in bad_u if u not in fresh]
            if again:
                fresh.update(again)
                self._search_cands(here, cand_edges, again, mu, ml)
                continue
            last = [u for u in bad_u if u not in full_done]
            if not last:
                raise AssertionError("an exact entry left a score open")
            self._full(last)
            full_done.update(last)

    def _open(self, u: int, mu: np.ndarray, ml: np.ndarray, need: np.ndarray
              ) -> tuple[np.ndarray | None, bool]:
        """Where u's score is undecided: (nodes where M is open too, or None; whether it
        is undecided where M is known)."""
        up, low = self._J[u]
        if low is up and np.isinf(ml).all():
            return None, False
        open_ = need & (np.minimum(low, ml) < np.minimum(up, mu))
        if not open_.any():
            return None, False
        m_open = open_ & (ml < mu)
        if m_open.any():
            return m_open, False
        return None, True

    def _search_cands(self, here: int, cand_edges: Sequence[int], todo: Sequence[int],
                      mu: np.ndarray, ml: np.ndarray) -> None:
        """Bounded entries for candidates ``todo`` of a UGV at ``here`` (one search).

        m = the others' least cost (``mu >= m >= ml``). Region: nodes x where some
        candidate's lower bound ``max(|x - u|, L_here(x) - c(here, u) - lam)`` is below
        ``mu(x) + S + lam``; certificate ``B = ml + S`` (module docstring), with
        ``S = _cand_slack``. A score alone would need ``S = 0`` (J_u only matters below
        m), but the node the UGV moves to becomes a position the other UGVs and the next
        steps read up to an edge beyond m; measured, the same S as for seeds is cheapest
        (smaller ones make later consumers refresh, often twice).
        """
        S, lam = self._cand_slack, self.p.lam
        hi = mu + S + lam
        lb = np.full(self.f.n_nodes, np.inf)
        for u in todo:
            np.minimum(lb, self._lower_cand(here, cand_edges, u), out=lb)
        J, exact = self._bounded(list(todo), self._in_region(lb, hi), hi)
        cert = ml + S
        for i, u in enumerate(todo):
            self._store(u, J[i], exact, cert)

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

    def _masked(self, unsafe: np.ndarray) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """The graph without unsafe edges (inf weights), and its transpose."""
        data = np.where(unsafe[self.tg.t_edge], np.inf, self._data)
        return self.tg.matrix(data), self.tg.transpose(data)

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

    def _next_hop(self, AT: sp.csr_matrix, here: int, goal: int, first_edges: Sequence[int],
                  scale: float) -> int | None:
        """First node of the least safe turn-aware path here -> goal (ties: lowest id).

        ``AT`` is the transposed safe graph: one search from the goal's states gives every
        state's cost to the goal.
        """
        tg, f, tol = self.tg, self.f, self.p.tol_rel
        if not first_edges:
            return None
        lo = int(tg.node_start[goal])
        targets = np.arange(lo, lo + int(tg.node_count[goal]))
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
                self._hop_cost = best
                return best_u
            if np.isinf(limit):
                self._hop_cost = math.inf
                return None
            limit = limit * 4 if limit < 1e12 else np.inf

    def _local_hop(self, w: EdgeWeights, base: np.ndarray, here: int, goal: int,
                   first_edges: Sequence[int], reserved: set[int],
                   head_on: set[tuple[int, int]], scale: float) -> int | None:
        """:meth:`_next_hop` on a small sub-graph around ``here`` and ``goal`` (a route
        leg is short), with the same answer.

        The region is the bounding box of the two nodes grown by a margin M (plus the
        first edges' heads). A path that leaves it travels at least M out and M back, so
        costs at least 2M when every weight is at least its straight-line length; a best
        cost below 2M (with the tie tolerance) is therefore the least over the whole safe
        graph, and so are all costs it ties with. Otherwise M grows; most of the field:
        the full search. ``base`` is this step's transition weights with the edges unsafe
        for everyone (blocked, or into a danger node) at inf; this UGV's own unsafe edges
        (into reserved nodes, head-on) are masked on the sub-graph only.
        """
        f, tg, tol = self.f, self.tg, self.p.tol_rel
        if not first_edges:
            self._hop_cost = math.inf
            return None
        fe = sorted(first_edges, key=lambda e: int(f.dst[e]))
        if self._goal_base is base and goal in self._goals:
            u = self._cached_hop(w, base, here, goal, fe, reserved, head_on)
            if u is not None:
                return u
        heads = np.array([int(f.dst[e]) for e in fe], dtype=np.int64)
        xy = f.xy_m
        M = scale
        while self._eu_ok and self._chord_ok:
            lo = np.minimum(xy[here], xy[goal]) - M
            hi = np.maximum(xy[here], xy[goal]) + M
            region = np.all((xy >= lo) & (xy <= hi), axis=1)
            region[heads] = True
            region[here] = True
            if np.count_nonzero(region) > _FULL_SHARE * len(region):
                break
            sub, nodes, ne_a = tg.sub_matrix(region, base, np.array([here]))
            cnt = tg.node_count[nodes]
            off = np.cumsum(cnt) - cnt

            def local(states: np.ndarray, off: np.ndarray = off,
                      nodes: np.ndarray = nodes) -> np.ndarray:
                v = tg.state_node[states]
                return off[np.searchsorted(nodes, v)] + (states - tg.node_start[v])

            bad: list[np.ndarray] = []
            for v in reserved:
                if region[v]:
                    lo_s = int(tg.node_start[v])
                    bad.append(local(np.arange(lo_s, lo_s + int(tg.node_count[v]))))
            for a, b in head_on:
                e = f.edge_index(a, b)
                if e >= 0 and region[b]:
                    bad.append(local(np.array([int(tg.edge_state[e])])))
            if bad:
                sub.data[np.isin(sub.indices, np.concatenate(bad))] = np.inf
            src = local(tg.edge_state[np.asarray(fe, dtype=np.int64)])
            g0 = int(tg.node_start[goal])
            gl = local(np.arange(g0, g0 + int(tg.node_count[goal])))
            d = dijkstra(sub, directed=True, indices=src, limit=2 * M * (1 + 1e-9) + 1e-9)
            self.stats["goal_searches"] += 1
            dg = np.atleast_2d(d)[:, gl].min(axis=1)
            best_u, best = None, math.inf
            for i, e in enumerate(fe):
                if not np.isfinite(dg[i]):
                    continue
                cost = float(w.c[e]) + float(dg[i])
                if best_u is None or _better(cost, best, tol):
                    best_u, best = int(f.dst[e]), cost
            if best_u is not None and best * (1 + 10 * tol) + 1e-9 < 2 * M:
                self._hop_cost = best
                return best_u
            M *= 4
        u = self._cached_hop(w, base, here, goal, fe, reserved, head_on)
        if u is not None:
            return u
        masked = self._masked(self._unsafe_edges(w, reserved, head_on))
        return self._next_hop(masked[1], here, goal, list(first_edges), scale)

    def _cached_hop(self, w: EdgeWeights, base: np.ndarray, here: int, goal: int,
                    fe: Sequence[int], reserved: set[int], head_on: set[tuple[int, int]]
                    ) -> int | None:
        """:meth:`_next_hop`'s answer from one reverse search per goal, kept while the
        weights and the safety sets stay the same (a UGV driving a long leg to the start of
        its route asks the same goal every step; the full search each time cost ~30 ms per
        UGV at 20k nodes), or None when it cannot tell.

        The search runs on ``base`` (only the edges unsafe for everyone removed), so its
        costs are lower bounds of this UGV's (its reserved nodes and head-on edges removed
        too). The first edges are scanned as in :meth:`_next_hop`; if the least path of the
        chosen one uses none of this UGV's unsafe edges, its cost is the same on this UGV's
        graph while every other first edge's cost can only rise, so the scan there picks
        the same edge: the answer is exact. Otherwise None (the caller searches).
        """
        tg, f, tol = self.tg, self.f, self.p.tol_rel
        if base is not self._goal_base:
            key = w.key + hashlib.blake2b(w.blocked.tobytes() + w.danger.tobytes(),
                                          digest_size=16).digest()
            if key != self._goal_key:
                self._goals.clear()
                self._goal_key = key
                self._goal_fwd = None
            self._goal_base = base
        hit = self._goals.get(goal)
        if hit is None:
            lo = int(tg.node_start[goal])
            targets = np.arange(lo, lo + int(tg.node_count[goal]))
            if self._goal_fwd is None:
                self._goal_fwd = tg.matrix(base)
            d = dijkstra(tg.transpose(base), directed=True, indices=targets, min_only=True)
            self.stats["goal_searches"] += 1
            hit = (d, self._goal_fwd)
            self._goals[goal] = hit
            while len(self._goals) > _GOAL_CACHE:
                self._goals.popitem(last=False)
        else:
            self._goals.move_to_end(goal)
        d, A = hit
        # this UGV's cost of each first edge: the base cost plus the least excess of a path
        # it may drive (its unsafe edges removed), searched only up to a small excess B
        unsafe = self._unsafe_edges(w, reserved, head_on)
        known: list[tuple[int, float]] = []
        low: list[float] = []                 # lower bounds of the costs above base + B
        for e in fe:
            st = int(tg.edge_state[e])
            if not np.isfinite(d[st]):
                continue
            b0 = float(self._data_first(e)) + float(d[st])
            B = 20.0 * tol * max(1.0, b0) + 1e-9
            x = None if unsafe[e] else self._excess(A, d, st, unsafe, B)
            if x is None:
                low.append(b0 + B)
            else:
                known.append((e, b0 + x))
        best_e, best = -1, math.inf
        for e, cost in known:
            if best_e < 0 or _better(cost, best, tol):
                best_e, best = e, cost
        if best_e < 0 or any(lb < (best + 1e-12) / (1.0 - tol) + 1e-12 for lb in low):
            return None
        self._hop_cost = best
        return int(f.dst[best_e])

    def _excess(self, A: sp.csr_matrix, d: np.ndarray, st0: int, unsafe: np.ndarray,
                B: float) -> float | None:
        """The least excess over the cost-to-goal ``d[st0]`` of a path from state ``st0`` to
        the goal without ``unsafe`` edges, if it is at most ``B`` (else None): a search on
        the reduced costs (weight + cost after - cost before >= 0) that only walks the
        transitions that keep within B of the least cost."""
        import heapq

        ptr, idx, dat = A.indptr, A.indices, A.data
        best = {st0: 0.0}
        heap = [(0.0, st0)]
        while heap:
            x, s_ = heapq.heappop(heap)
            if x > best.get(s_, math.inf):
                continue
            ds = float(d[s_])
            if ds == 0.0:
                return x
            for j in range(int(ptr[s_]), int(ptr[s_ + 1])):
                t = int(idx[j])
                y = x + max(float(dat[j]) + float(d[t]) - ds, 0.0)
                if y > B or y >= best.get(t, math.inf):
                    continue
                e = int(self._state_edge[t])
                if e >= 0 and unsafe[e]:
                    continue
                best[t] = y
                heapq.heappush(heap, (y, t))
        return None

    def _data_first(self, e: int) -> float:
        return float(self._w.c[e])

    # -- the step -----------------------------------------------------------------------

    def step(self, w: EdgeWeights, phi0: np.ndarray, state: FleetState,
             plan: Sequence[int] | None = None, routes: RoutePlan | None = None) -> StepResult:
        """One planning step; identical decisions to :func:`planner.oracle.oracle_step`.

        Parameters
        ----------
        w : EdgeWeights
        phi0 : ndarray (V,)
            Density before visits.
        state : FleetState
        plan : sequence of int, optional
            The UGVs to plan (default: every active UGV).
        routes : RoutePlan, optional
            Mode ``complete``: the routes to follow (:mod:`planner.routes`); without one
            (or for a UGV it has no route for) the greedy rule serves.
        """
        f, p = self.f, self.p
        tol = p.tol_rel
        self._set_weights(w)
        self._w = w
        self._refreshed = set()
        self._trim()
        n = len(state.positions)
        pos = list(state.positions)
        visited = state.visited.copy()
        goals = list(state.goals)
        active = state.active
        todo = set(range(n) if plan is None else plan)
        phi = phi0 * ~visited
        need = phi > 0
        scale = 4.0 * float(np.median(f.length_m)) + 4 * p.lam + 1.0
        following = p.mode == "complete" and routes is not None
        rows_done = set(state.rows_done)
        sbox = swath_box(f)
        swaths: list[int] = []
        blocked: dict[int, str] = {}
        far = False
        base: np.ndarray | None = None      # route legs: transition weights, unsafe at inf

        act = [k for k in range(n) if active[k]]
        fleet = [pos[k] for k in act]
        self._seed(fleet)
        m0, _ = self._exact_min(fleet, need, fleet)
        H_start = self._dot(phi, m0, need)
        moves: list[int | None] = [None] * n
        decisions: list[Decision | None] = [None] * n
        idle: list[int] = []                # on route, nothing left, holding
        needs_way: list[tuple[int, list[int]]] = []     # on route, blocked at these nodes
        order, must_yield = plan_order(f, w, pos, active, sorted(todo))

        def take(k: int, u: int) -> None:
            """UGV k moves by the edge to u: the fleet, the swaths and phi as after it."""
            e = f.edge_index(pos[k], u)
            if e >= 0 and sbox[e] >= 0:
                swaths.append(int(sbox[e]))
                rows_done.add(int(sbox[e]))
            pos[k] = u
            self._ensure(u, [pos[j] for j in act])
            visited[u] = True
            phi[u] = 0.0
            need[u] = False
            moves[k] = u

        for k in order:
            if k not in todo or not active[k]:
                decisions[k] = Decision(k, None, Reason.IDLE)
                continue
            here = pos[k]
            fleet = [pos[j] for j in act]
            others = [pos[j] for j in act if j != k]
            on_route = following and _has_route(routes, k)
            escape = bool(w.danger[here]) or k in must_yield
            cand_edges, reserved, head_on = _safe_edges(f, w, state, pos, k)
            cands = [int(f.dst[e]) for e in cand_edges]
            best_u, best_s = None, math.inf
            H_cur = math.nan
            if cands and (escape or not on_route):
                if not on_route:
                    m_all, _ = self._exact_min(fleet, need, fleet)
                    H_cur = self._dot(phi, m_all, need)
                scored = self._scores(here, cand_edges, cands, others, need, fleet, phi)
                for u in cands:
                    if u in scored and (best_u is None or _better(scored[u], best_s, tol)):
                        best_u, best_s = u, scored[u]
            elif not on_route:
                m_all, _ = self._exact_min(fleet, need, fleet)
                H_cur = self._dot(phi, m_all, need)

            move: int | None = None
            reason = Reason.HOLD
            if escape and best_u is not None:
                move, reason = best_u, Reason.EVADE if w.danger[here] else Reason.YIELD
            elif on_route:
                assert routes is not None
                if base is None:
                    unsafe0 = w.blocked | w.danger[f.dst]
                    base = np.where(unsafe0[self.tg.t_edge], np.inf, self._data)
                direct = set(cands)
                hops: dict[int, tuple[int | None, float]] = {}

                def hop(g: int, base: np.ndarray = base, here: int = here,
                        cand_edges: list[int] = cand_edges, reserved: set[int] = reserved,
                        head_on: set[tuple[int, int]] = head_on,
                        hops: dict[int, tuple[int | None, float]] = hops) -> int | None:
                    u = self._local_hop(w, base, here, g, cand_edges, reserved, head_on, scale)
                    hops[g] = (u, self._hop_cost)
                    return u

                def box_of(a: int, b: int) -> int:
                    return int(sbox[f.edge_index(a, b)])

                def direct_ok(v: int, direct: set[int] = direct) -> bool:
                    return v in direct

                def stage(v: int, here: int = here,
                          hop: Callable[[int], int | None] = hop) -> tuple[bool, int | None]:
                    if v in state.given_up:       # no more waiting for it
                        return False, None
                    return staging(f, w.arrival_s, w.danger, here, v, hop, w.parked)

                def wait(v: int, here: int = here,
                         hops: dict[int, tuple[int | None, float]] = hops) -> bool:
                    if v in state.given_up:
                        return False
                    return detour_wait(f, w.arrival_s, w.danger, here, v, hops[v][1], scale,
                                       w.parked)

                seen = visited
                if state.refused[k]:            # its refused nodes are not its work
                    seen = visited.copy()
                    seen[list(state.refused[k])] = True
                mv, target, bl, left = follow(routes.routes[k], routes.coverage, here,
                                              seen, rows_done, box_of, w.danger,
                                              direct_ok, hop, stage, wait)
                blocked.update(bl)
                if bl:
                    far = True          # work pushed back: a new order may do better
                    stuck = [v for v, c in bl.items() if c == "no safe path"]
                    if stuck:
                        needs_way.append((k, stuck))
                elif mv is None and not left:
                    idle.append(k)
                if mv is not None:
                    move, reason = mv, Reason.ROUTE
                    goals[k] = target
                    if target in hops and _far(f, here, target, hops[target][1], scale):
                        far = True
                else:
                    goals[k] = None
                    reason = Reason.BLOCKED if left else Reason.HOLD
            else:
                g = goals[k]
                if p.completes and g is not None and (visited[g] or phi0[g] <= 0):
                    g = goals[k] = None
                masked2: tuple[sp.csr_matrix, sp.csr_matrix] | None = None
                if p.completes and g is not None:
                    masked2 = self._masked(self._unsafe_edges(w, reserved, head_on))
                    hop2 = self._next_hop(masked2[1], here, g, cand_edges, scale)
                    if hop2 is not None:
                        move, reason = hop2, Reason.GOAL
                    else:
                        goals[k] = None
                if move is None and p.completes and goals[k] is None and (
                        best_u is None or not _better(best_s, H_cur, tol)):
                    open_ = (~visited) & (phi0 > 0)
                    if open_.any():
                        if masked2 is None:
                            masked2 = self._masked(self._unsafe_edges(w, reserved, head_on))
                        qs = [pos[j] if active[j] else None for j in range(n)]
                        owner, _ = self._exact_partition(qs, open_, fleet)
                        mine = open_ & (owner == k)
                        pools = [mine, open_] if mine.any() else [open_]
                        g = self._nearest_goal(masked2[0], here, pools, scale)
                        hop2 = None if g is None else self._next_hop(masked2[1], here, g,
                                                                     cand_edges, scale)
                        if g is not None and hop2 is not None:
                            goals[k] = g
                            move, reason = hop2, Reason.GOAL
                        else:
                            reason = Reason.BLOCKED
                            if g is None:
                                blocked.update(_causes(np.flatnonzero(open_), w))
                elif move is None and best_u is not None and _better(best_s, H_cur, tol):
                    move, reason = best_u, Reason.DESCENT
            if move is not None:
                take(k, move)
                if goals[k] == move:
                    goals[k] = None
            decisions[k] = Decision(k, move, reason, best_s if best_u is not None else math.nan)

        def aside(k: int, u: int) -> None:
            """UGV k makes way, or parks, by the edge to u (reason ``yield``)."""
            take(k, u)
            decisions[k] = Decision(k, u, Reason.YIELD)

        if idle and needs_way:
            qs0 = [pos[k] if active[k] else None for k in range(n)]
            assert routes is not None
            work = work_nodes(f, routes, active, visited, rows_done)
            for chain in make_way(f, w, qs0, sorted(idle), sorted(needs_way), work):
                for k, u in chain:
                    if u not in {int(f.dst[e]) for e in _safe_edges(f, w, state, pos, k)[0]}:
                        break               # the rest of the chain holds
                    aside(k, u)
        for k in idle:                      # finished beside a machine's way: off it
            if moves[k] is None:
                to = park_clear(f, w, pos[k], [int(f.dst[e]) for e in
                                              _safe_edges(f, w, state, pos, k)[0]],
                                p.clearance_m)
                if to is not None:
                    aside(k, to)
        fleet = [pos[k] for k in act]
        self._seed(fleet)       # a no-op unless a UGV moved to a node without an entry
        qs = [pos[k] if active[k] else None for k in range(n)]
        owner, m = self._exact_partition(qs, np.ones(f.n_nodes, dtype=bool), fleet)
        H_after = self._dot(phi, m, need)
        blocked = open_blocked(f, blocked, routes.coverage if following and routes else "nodes",
                               visited, rows_done)
        needs = p.mode == "complete" and (
            routes is None or far
            or self._uncovered(routes, state, visited, phi0, rows_done, owner, blocked))
        return StepResult(tuple(moves), tuple(d for d in decisions if d is not None),
                          tuple(goals), H_start, H_after, owner, blocked, needs,
                          tuple(dict.fromkeys(swaths)))

    def _uncovered(self, routes: RoutePlan | None, state: FleetState, visited: np.ndarray,
                   phi0: np.ndarray, rows_done: set[int], owner: np.ndarray,
                   blocked: dict[int, str]) -> bool:
        """Whether the plan misses something: a UGV left or joined, or open work (reached
        by some UGV) is on no active UGV's route."""
        assert routes is not None
        n = len(state.positions)
        if len(routes.routes) != n or (routes.active and tuple(routes.active) != state.active):
            return True
        key = (id(routes), state.refused)
        if self._route_key != key:
            self._route_key = key
            self._route_ref = routes
            mask = np.zeros(self.f.n_nodes if routes.coverage == "nodes"
                            else len(self.f.boxes), dtype=bool)
            sbox = swath_box(self.f)
            for k, r in enumerate(routes.routes):
                if not state.active[k] or not r:
                    continue
                if routes.coverage == "nodes":
                    mask[np.asarray([v for v in r if v not in state.refused[k]],
                                    dtype=np.int64)] = True
                else:
                    for a, b in routes.swaths(k):
                        bx = int(sbox[self.f.edge_index(a, b)])
                        if bx >= 0:
                            mask[bx] = True
            self._route_mask = mask
        mask = self._route_mask
        if routes.coverage == "nodes":
            open_ = (~visited) & (phi0 > 0) & (owner >= 0) & ~mask
            if blocked:
                open_[list(blocked)] = False
            nobody = out_of_reach(self.f, state)      # no UGV will go there: not a route's job
            if nobody:
                open_[list(nobody)] = False
            return bool(open_.any())
        left = np.ones(len(self.f.boxes), dtype=bool)
        if rows_done:
            left[list(rows_done)] = False
        return bool((left & ~mask).any())

    # -- helpers ------------------------------------------------------------------------

    @staticmethod
    def _dot(phi: np.ndarray, J: np.ndarray, need: np.ndarray) -> float:
        """sum(phi * J) over the nodes with phi > 0 (``need``).

        Not ``np.dot``: BLAS threads spin badly on a busy 2-core machine."""
        return float(np.sum(phi[need] * J[need]))
