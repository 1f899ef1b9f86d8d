"""Route plans: a visiting order per UGV over the open work of its cell, by OR-tools.

``complete`` mode drives what a route optimiser drives. :func:`plan_routes` (slow, pure, run
in the background) gives every active UGV a route over the work left in its cell:

- **Work.** ``coverage = "nodes"``: the unvisited nodes with phi > 0 (the paper's
  objective). ``coverage = "rows"``: the boxes none of whose long sides has been driven;
  a box is done by driving one long side end to end, either way (a swath, as in
  Fields2Cover), so each box offers four directed swaths and the route takes one of them
  (a generalised TSP: one OR-tools disjunction per box).
- **Cells.** Eq. 6 decides who covers what: a node goes to the UGV with the least J, a box
  to the owner of most of its corners. Where that leaves one UGV much more work (an
  estimate of each cell's route length above 1.10x the mean), the cell boundaries are
  moved: each node goes to the least ``J_k + b_k``, with offsets ``b_k`` raised for the
  UGVs with too much work and lowered for the others (a few cheap rounds on the estimate,
  then one round on the solved routes if the longest is still above 1.15x the mean).
- **Leg costs.** J (metres under the current weights, Eq. 1-3, plus lambda per turn)
  between every pair of a cell's work nodes: one vectorised scipy Dijkstra on the
  turn-aware sub-graph around the cell (paths may leave the cell by a margin); from the UGV
  to its work, the exact J of a full search. A leg's cost does not see the turn between
  two legs (OR-tools' arc costs depend on two nodes only).
- **Solver.** OR-tools' routing library, one vehicle per cell, from the UGV's node with a
  free end (a dummy end node every node reaches for 0): path-cheapest-arc, then guided
  local search for the cell's share of ``budget_s``. Cells bigger than ``_CHUNK`` work
  items are cut into chunks by recursive halving across their longer extent, visited
  nearer half first, and solved one after the other (each from the end of the last), so
  the matrix stays small (a 20k-node field with 10 UGVs plans in a few seconds).
  With ``solution_limit`` the result depends only on the input (tests); the time
  limit is the production cap and makes results depend on the machine's load.
- **The fleet jointly.** Up to ``_JOINT_MAX`` items, one OR-tools problem over every UGV.
  Nodes coverage: the *mission* is the least longest route known (the most balanced
  *tour split*: one boustrophedon tour over all the work, :func:`serpentines`, cut into a
  consecutive piece per UGV, :func:`split_tour`; the cells' routes; a short search for
  the least longest from them). The least total with no route above ``1 + _CAP_SLACK``
  times the mission, each metre above ``1 + _SOFT_SLACK`` times it costing more (a soft
  cap per route), from the cheapest split within the cap. The legs the bounded searches
  do not reach are estimated by a search on the field graph (they see the detours around
  missing boxes). Above ``_JOINT_MAX``: that split alone, when cheaper than the cells'
  routes (:meth:`_Solver.split_only`). Rows: a span cost.

The plan is a frozen :class:`RoutePlan` (JSON round trip, so a recording can carry it and a
replay feed it back instead of re-solving). Following it is the step's job
(:meth:`planner.fast.FastPlanner.step`, :func:`follow`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse.csgraph import dijkstra

from planner.errors import PlanningError
from planner.field import Field
from planner.fleet import FleetState
from planner.model import Params
from planner.swaths import _along_across, long_sides, swath_box
from planner.turns import TurnGraph
from planner.weights import EdgeWeights

__all__ = ["RoutePlan", "plan_routes", "follow", "COVERAGES", "route_cost", "check_plan",
           "FAR_FACTOR", "pending_items", "staging", "detour_wait", "open_blocked", "work_nodes"]

COVERAGES = ("nodes", "rows")
_SCALE = 1000.0          # OR-tools integer arc costs: millimetres
_CHUNK = 700             # work items per OR-tools sub-problem
_BIG = 10**9             # arc cost standing for "no path" (mm)
_EST_TOL = 0.10          # move boundaries when the estimated longest cell is above this
_BAL_TOL = 0.15          # ... and once more when the solved longest route is above this
_JOINT_MAX = 1100        # work items up to which the fleet's routes are also solved jointly
_SPAN_COEF = 2.0         # joint solve: cost of the longest route, per metre and UGV, on top
                         # of the sum (balance: the longest route counts as much as 2 means)
_CELLS_SHARE = 0.6       # joint solve: shares of the budget for the cells' routes, the
_REBAL_SHARE = 0.1       # second round on solved lengths, and (the rest) the joint search
#: nodes coverage with the tour split: the *mission* is the least longest route known (the
#: most balanced tour split, the cells' routes, and a short search for the least longest
#: from the better of them: ``_MINMAX_SHARE`` of the joint budget, a span cost of
#: ``_MINMAX_COEF`` per metre and UGV). The joint solve then minimises the total with no
#: route above ``1 + _CAP_SLACK`` times the mission, and each metre a route drives above
#: ``1 + _SOFT_SLACK`` times it costs ``_SOFT_COEF / n`` metres more (n UGVs): a UGV is not
#: left a short route when that makes the mission much longer (2x2 field: 24 + 5 m against
#: 19 + 19 m under the cap alone), while a big fleet that starts side by side may still
#: leave a UGV near its start (it would drive far for little)
_CAP_SLACK = 0.2
_CAP_CELLS = True         # the cells' routes count for the mission (else the splits only)
_MINMAX_SHARE = 0.15
_MINMAX_COEF = 10.0
_SOFT_SLACK: float | None = 0.05
_SOFT_COEF = 3.0
_CAP_SPAN = 0.0           # a span cost per metre and UGV on top (tried; none)
_SPLIT_CELLS_SHARE = 0.05  # the cells' share of the budget with the tour split (a start only)
_CAP_MODEL = True         # with the tour split: a route cap instead of the span cost
#: the tour split (issue #18 item 3): the joint solve starts from it under the mission's
#: caps, and above the joint limit it is the plan when it is cheaper within the cap
_TOUR_SPLIT = True
#: tour segments (issue #18 item 3): the tour of the most balanced split cut at its long
#: legs (above ``_SEG_CUT`` times the median: band to band, across a missing box) and into
#: pieces of at most ``1 / _SEG_COUNT`` of its length, shared among the UGVs whole (either
#: way) by a small OR-tools problem under the mission's soft cap and a hard cap of each of
#: ``_SEG_CAPS`` times the mission (``_SEG_QUICK_SHARE`` of the joint budget each, not taken
#: from it unless used). When the cheapest is ``_SEG_GAIN`` cheaper than the start the
#: consecutive pieces give, it is searched on for ``_SEG_SHARE`` of the budget and starts the
#: joint search: UGVs spread round a field take the bands near them (turned 16x16 field, 10
#: UGVs: a start of 1568 m against the pieces' 1778 m, the best known plan 1549 m)
_SEG_SHARE = 0.4
_SEG_QUICK_SHARE = 0.05
_SEG_COUNT = 40
_SEG_CAPS = (1.0, 1.05, 1.1)
_SEG_GAIN = 0.05
_SEG_CUT = 3.0
#: a re-plan keeps what is left of the plan being followed unless the new plan is better by
#: more than this share of the joint cost (sum + span): each re-plan that moves work between
#: UGVs costs metres the plan does not see (turned 16x16 field, 10 UGVs: 1802 m driven in
#: 3 re-plans, 1730 m in 2 with the margin)
_KEEP_MARGIN = 0.1
_MAX_SKIP = 4            # route items tried per step before a UGV holds
#: a leg dearer than this times the straight line (times sqrt 2) plus twice the step's
#: search scale means the plan is far from the state (StepResult.needs_routes)
FAR_FACTOR = 2.0


@dataclass(frozen=True)
class RoutePlan:
    """A route per UGV, as planned.

    Attributes
    ----------
    routes : tuple of tuple of int
        Per UGV index: the nodes to visit, in order (inactive UGVs: empty). Row coverage:
        swaths, flattened: ``(start0, end0, start1, end1, ...)``, each pair a long side of
        a box driven from start to end.
    coverage : str
        ``"nodes"`` or ``"rows"``.
    starts : tuple of int
        The UGVs' nodes it was planned from.
    active : tuple of bool
        The UGVs that were active.
    cost_m : tuple of float
        Each route's planned cost (J: metres under the weights of the time, plus turns).
    """

    routes: tuple[tuple[int, ...], ...]
    coverage: str = "nodes"
    starts: tuple[int, ...] = ()
    active: tuple[bool, ...] = ()
    cost_m: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.coverage not in COVERAGES:
            raise PlanningError(f"route plan: coverage must be one of {COVERAGES}, "
                                f"not {self.coverage!r}")
        n = len(self.routes)
        for name in ("starts", "active", "cost_m"):
            v = getattr(self, name)
            if v and len(v) != n:
                raise PlanningError(f"route plan: {name} has {len(v)} entries for {n} routes")
        if self.coverage == "rows" and any(len(r) % 2 for r in self.routes):
            raise PlanningError("route plan: a rows route must hold (start, end) pairs")

    def swaths(self, k: int) -> list[tuple[int, int]]:
        """UGV k's swaths as (start, end) node pairs (row coverage)."""
        r = self.routes[k]
        return [(r[i], r[i + 1]) for i in range(0, len(r), 2)]

    def to_json(self) -> str:
        """The plan as one JSON object (the ``/planner/routes`` channel's payload)."""
        return json.dumps({"coverage": self.coverage, "routes": [list(r) for r in self.routes],
                           "starts": list(self.starts), "active": list(self.active),
                           "cost_m": [round(c, 4) for c in self.cost_m]},
                          separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str | bytes) -> RoutePlan:
        """Parse :meth:`to_json`'s output.

        Raises
        ------
        PlanningError
            On anything that is not such a document (node ids are checked against a field
            by :func:`check_plan`).
        """
        try:
            d = json.loads(text)
        except (ValueError, UnicodeDecodeError) as e:
            raise PlanningError(f"route plan: not JSON ({e})") from None
        if not isinstance(d, dict) or not isinstance(d.get("routes"), list):
            raise PlanningError("route plan: expected an object with a 'routes' list")

        def ints(v: Any, what: str) -> tuple[int, ...]:
            if not isinstance(v, list) or not all(
                    isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in v):
                raise PlanningError(f"route plan: {what} must be a list of node ids")
            return tuple(v)

        routes = tuple(ints(r, "each route") for r in d["routes"])
        starts = ints(d.get("starts", []), "starts")
        active = d.get("active", [])
        if not isinstance(active, list) or not all(isinstance(a, bool) for a in active):
            raise PlanningError("route plan: active must be a list of booleans")
        cost = d.get("cost_m", [])
        if not isinstance(cost, list) or not all(
                isinstance(c, int | float) and not isinstance(c, bool) and math.isfinite(c)
                for c in cost):
            raise PlanningError("route plan: cost_m must be a list of finite numbers")
        cov = d.get("coverage", "nodes")
        if not isinstance(cov, str):
            raise PlanningError("route plan: coverage must be a string")
        return cls(routes, cov, starts, tuple(active), tuple(float(c) for c in cost))


def check_plan(plan: RoutePlan, f: Field, n_ugvs: int) -> None:
    """Raise :class:`PlanningError` unless every id of ``plan`` exists on ``f`` (and, for
    rows, every pair is an edge) and it has a route per UGV."""
    if len(plan.routes) != n_ugvs:
        raise PlanningError(f"route plan: {len(plan.routes)} routes for {n_ugvs} UGVs")
    for r in plan.routes + (plan.starts,):
        if any(v >= f.n_nodes for v in r):
            raise PlanningError(f"route plan: node id beyond the field's {f.n_nodes} nodes")
    if plan.coverage == "rows":
        for k in range(len(plan.routes)):
            for a, b in plan.swaths(k):
                if f.edge_index(a, b) < 0:
                    raise PlanningError(f"route plan: swath {a}->{b} is no edge of the field")


def route_cost(f: Field, c: np.ndarray, start: int, route: Sequence[int]) -> float:
    """Metres of shortest paths (weights ``c``) from ``start`` through ``route``."""
    import scipy.sparse as sp

    A = sp.csr_matrix((c, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
    pts = [int(start)] + [int(v) for v in route]
    if len(pts) < 2:
        return 0.0
    D = dijkstra(A, indices=np.unique(pts[:-1]))
    row = {int(v): i for i, v in enumerate(np.unique(pts[:-1]))}
    return float(sum(D[row[a], b] for a, b in zip(pts, pts[1:], strict=False)))


# --------------------------------------------------------------------------------------
# planning


def plan_routes(field: Field, weights: EdgeWeights, state: FleetState, owner: np.ndarray | None,
                params: Params, budget_s: float, coverage: str = "nodes", *,
                phi: np.ndarray | None = None, solution_limit: int | None = None,
                tg: TurnGraph | None = None, previous: RoutePlan | None = None) -> RoutePlan:
    """A route per active UGV over the open work of its cell (module docstring).

    Parameters
    ----------
    field : Field
    weights : EdgeWeights
        The weights of the time (leg costs are J under them).
    state : FleetState
        Positions, visited nodes, active UGVs, ``rows_done``.
    owner : ndarray of int (V,) or None
        The Eq. 6 partition (``StepResult.owner``); None: computed here.
    params : Params
    budget_s : float
        OR-tools time budget for the whole plan (0: first solutions only).
    coverage : str
        ``"nodes"`` or ``"rows"``.
    phi : ndarray (V,), optional
        Density (default ``field.phi()``); nodes mode covers its positive nodes.
    solution_limit : int, optional
        Stop each OR-tools search after this many solutions (reproducible results).
    tg : TurnGraph, optional
        The field's turn-aware graph, if one exists already.
    previous : RoutePlan, optional
        The plan being followed. If it still covers all the open work for the same fleet
        and what is left of it costs at most ``1 + _KEEP_MARGIN`` times the new plan (by
        the joint cost: sum + span), what is left of it is returned instead: a re-plan
        replaces the plan being followed only when it is clearly better.

    Returns
    -------
    RoutePlan
    """
    if coverage not in COVERAGES:
        raise PlanningError(f"coverage must be one of {COVERAGES}, not {coverage!r}")
    if not (math.isfinite(budget_s) and budget_s >= 0):
        raise PlanningError(f"route budget must be a finite number >= 0, not {budget_s!r}")
    f, p = field, params
    n = len(state.positions)
    act = [k for k in range(n) if state.active[k]]
    empty = tuple(() for _ in range(n))
    if not act:
        return RoutePlan(empty, coverage, tuple(state.positions), tuple(state.active),
                         (0.0,) * n)
    tg = tg if tg is not None else TurnGraph(f, p.turn_deg)
    data = tg.data(weights.c, p.lam)
    pos = np.array([state.positions[k] for k in act], dtype=np.int64)
    d = dijkstra(tg.matrix(data), directed=True, indices=np.asarray(tg.start_state(pos)))
    Jk = np.atleast_2d(tg.node_min(d))
    for i, k in enumerate(act):         # a UGV's J avoids the nodes it refused
        if state.refused[k]:
            bad = np.zeros(f.n_nodes, dtype=bool)
            bad[list(state.refused[k])] = True
            dk = dijkstra(tg.matrix(np.where(bad[f.dst][tg.t_edge], np.inf, data)),
                          directed=True, indices=int(tg.start_state(int(pos[i]))))
            Jk[i] = tg.node_min(dk)[0]
    Jk[np.arange(len(act)), pos] = 0.0
    if owner is None:
        owner = _partition(Jk, act, f.n_nodes, p.tol_rel)
    items, item_nodes = _work(f, state, coverage, phi)
    solver = _Solver(f, tg, data, weights.c, p, solution_limit)
    if not items:
        return RoutePlan(empty, coverage, tuple(state.positions), tuple(state.active),
                         (0.0,) * n)
    # J of each active UGV to each item, and the Eq. 6 owner of each item
    if coverage == "nodes":
        idx = np.asarray(items, dtype=np.int64)
        Jitem, ow = Jk[:, idx], owner[idx]
    else:
        Jitem = np.stack([Jk[:, nodes].min(axis=1) for nodes in item_nodes], axis=1)
        ow = np.array([_item_owner(owner, nodes, n) for nodes in item_nodes])
    # a node a UGV refused is not its work (docs/planner.md, "Refused nodes"): its J to
    # the item is inf, so the item goes to the nearest UGV that did not refuse it, and an
    # item every active UGV refused is on no route
    refused = [state.refused[k] for k in act]
    for i, r in enumerate(refused):
        if r:
            for j, nodes in enumerate(item_nodes):
                if all(int(v) in r for v in nodes):
                    Jitem[i, j] = np.inf
    slot = {k: i for i, k in enumerate(act)}
    assign = np.array([slot.get(int(o), -1) for o in ow])
    if any(refused):
        assign[[j for j, a in enumerate(assign) if a >= 0 and np.isinf(Jitem[a, j])]] = -1
    reach = np.isfinite(Jitem).any(axis=0)
    assign[(assign < 0) & reach] = np.argmin(Jitem[:, (assign < 0) & reach], axis=0)
    keep = assign >= 0                   # items no active UGV reaches are left out
    est = solver.estimate(items, item_nodes, coverage)
    assign = _balance(assign, Jitem, est, keep, len(act))
    total_items = max(int(keep.sum()), 1)

    def solve_all(assign: np.ndarray, share: float) -> tuple[list[tuple[int, ...]], list[float]]:
        rs, cs = [], []
        for i, k in enumerate(act):
            mine = [j for j in range(len(items)) if keep[j] and assign[j] == i]
            b = budget_s * share * len(mine) / total_items
            r, c = solver.route(int(state.positions[k]), Jk[i], [items[j] for j in mine],
                                [item_nodes[j] for j in mine], coverage, b)
            rs.append(r)
            cs.append(c)
        return rs, cs

    # (the joint problem would move refused items back: with refusals, the cells only)
    joint = len(act) > 1 and int(keep.sum()) <= _JOINT_MAX and not any(refused)
    # with the tour split the cells' routes are one start of the joint search among others:
    # most of the budget goes to that search
    cells_share = (_SPLIT_CELLS_SHARE if _TOUR_SPLIT and coverage == "nodes"
                   else _CELLS_SHARE)
    routes, costs = solve_all(assign, cells_share if joint else 0.7)
    mean = float(np.mean(costs))
    if len(act) > 1 and mean > 0 and max(costs) > (1 + _BAL_TOL) * mean:
        # one more round on the solved lengths
        est2 = est.copy()
        for i in range(len(act)):
            cell = keep & (assign == i)
            if cell.any() and costs[i] > 0:
                est2[cell] *= costs[i] / max(float(est[cell].sum()), 1e-9)
        assign2 = _balance(assign, Jitem, est2, keep, len(act))
        if not np.array_equal(assign2, assign):
            r2, c2 = solve_all(assign2, _REBAL_SHARE if joint else 0.3)
            if max(c2) < max(costs):
                routes, costs = r2, c2
    if joint:
        # small enough for one problem over the whole fleet: OR-tools moves work across
        # cell boundaries, from the cells' routes, under a span cost on the longest route
        starts = [int(state.positions[k]) for k in act]
        routes, costs = solver.joint(starts, Jk, routes, costs, coverage,
                                     [items[j] for j in range(len(items)) if keep[j]],
                                     budget_s * (1.0 - cells_share - _REBAL_SHARE),
                                     tour_split=_TOUR_SPLIT)
    elif (_TOUR_SPLIT and coverage == "nodes" and len(act) > 1 and not any(refused)
          and keep.any()):
        # too big for the joint problem: the tour split alone, against the cells' routes
        routes, costs = solver.split_only([int(state.positions[k]) for k in act], Jk,
                                          routes, costs,
                                          [items[j] for j in range(len(items)) if keep[j]])
    if previous is not None:
        kept = _keep_previous(previous, solver, state, act, Jk, coverage, items, keep, costs,
                              joint)
        if kept is not None:
            routes, costs = kept
    out: list[tuple[int, ...]] = list(empty)
    cost_m = [0.0] * n
    for i, k in enumerate(act):
        out[k] = routes[i]
        cost_m[k] = round(float(costs[i]), 4)
    return RoutePlan(tuple(out), coverage, tuple(int(v) for v in state.positions),
                     tuple(state.active), tuple(cost_m))


def _partition(Jk: np.ndarray, act: Sequence[int], V: int, tol: float) -> np.ndarray:
    m = Jk.min(axis=0)
    thr = m + tol * np.abs(m) + 1e-12
    owner = np.full(V, -1, dtype=np.int64)
    for i in range(len(act) - 1, -1, -1):
        owner[Jk[i] <= thr] = act[i]
    owner[np.isinf(m)] = -1
    return owner


def _item_owner(owner: np.ndarray, nodes: np.ndarray, n: int) -> int:
    o = owner[nodes]
    o = o[o >= 0]
    if o.size == 0:
        return -1
    return int(np.argmax(np.bincount(o, minlength=n)))


def _work(f: Field, state: FleetState, coverage: str, phi: np.ndarray | None
          ) -> tuple[list[Any], list[np.ndarray]]:
    """The work items and the nodes each is reached at: nodes (one each), or boxes (their
    long sides' corners)."""
    if coverage == "nodes":
        ph = f.phi() if phi is None else phi
        todo = np.flatnonzero((ph > 0) & ~state.visited)
        return [int(v) for v in todo], [np.array([v]) for v in todo]
    sides = long_sides(f)
    items: list[Any] = []
    nodes: list[np.ndarray] = []
    for b in range(len(sides)):
        if b in state.rows_done:
            continue
        items.append(b)
        nodes.append(np.unique(sides[b].ravel()))
    return items, nodes


def _balance(assign: np.ndarray, Jitem: np.ndarray, est: np.ndarray, keep: np.ndarray,
             n: int) -> np.ndarray:
    """Move cell boundaries (offsets b_k on J) until no cell's estimated work is above
    ``_EST_TOL`` over the mean; the given assignment when it already is (or nothing
    better is found)."""
    if n < 2 or not keep.any():
        return assign

    def work(a: np.ndarray) -> np.ndarray:
        return np.bincount(a[keep], weights=est[keep], minlength=n)

    W = work(assign)
    if W.max() <= (1 + _EST_TOL) * W.mean():
        return assign
    J = np.where(np.isfinite(Jitem), Jitem, 1e18)
    scale = float(np.median(J.min(axis=0)[keep])) + 1.0
    b = np.zeros(n)
    a = np.argmin(J, axis=0)
    a[~keep] = -1
    Wb = work(a)
    best, best_r = (assign, W.max() / W.mean())
    cur_r = Wb.max() / Wb.mean()
    if cur_r < best_r:
        best, best_r = a, cur_r
    step = 0.25 * scale
    for _ in range(120):
        if best_r <= 1 + _EST_TOL / 2 or step < 1e-3:
            break
        nb = b + step * (Wb - Wb.mean()) / Wb.mean()
        a = np.argmin(J + nb[:, None], axis=0)
        a[~keep] = -1
        W = work(a)
        r = W.max() / W.mean()
        if r < best_r - 1e-9:
            best, best_r = a, r
        if r <= cur_r:
            b, Wb, cur_r = nb, W, r
        else:
            step *= 0.5
    return best


def _objective(costs: Sequence[float]) -> float:
    return float(sum(costs)) + _SPAN_COEF * len(costs) * float(max(costs, default=0.0))


def _keep_previous(prev: RoutePlan, solver: _Solver, state: FleetState, act: list[int],
                   Jk: np.ndarray, coverage: str, items: list[Any], keep: np.ndarray,
                   costs: list[float], exact: bool = False
                   ) -> tuple[list[tuple[int, ...]], list[float]] | None:
    """What is left of ``prev`` and its cost, if it is for the same fleet and coverage,
    covers every work item, and costs at most ``1 + _KEEP_MARGIN`` times ``costs``; else
    None. ``exact``: ``costs`` are the joint problem's (its far-leg estimates, which
    ``prev``'s cost then uses too)."""
    n = len(state.positions)
    if (prev.coverage != coverage or len(prev.routes) != n
            or (prev.active and tuple(prev.active) != tuple(state.active))):
        return None
    f = solver.f
    sbox = swath_box(f)
    left: list[tuple[int, ...]] = []
    for k in act:
        r = prev.routes[k]
        if coverage == "nodes":
            left.append(tuple(int(v) for v in r if not state.visited[v]))
        else:
            left.append(tuple(x for a, b in prev.swaths(k)
                              if int(sbox[f.edge_index(a, b)]) not in state.rows_done
                              for x in (a, b)))
    if coverage == "nodes" and any(v in state.refused[k] for k, r in zip(act, left, strict=True)
                                   for v in r):
        return None                     # it gives a UGV a node it refused
    want = {items[j] for j in range(len(items)) if keep[j]}
    if coverage == "nodes":
        have = {v for r in left for v in r}
    else:
        have = {int(sbox[f.edge_index(r[i], r[i + 1])]) for r in left
                for i in range(0, len(r), 2)}
    if not want <= have:
        return None
    old = [solver.chain_cost(int(state.positions[k]), Jk[i], left[i], coverage, exact)
           for i, k in enumerate(act)]
    if _objective(old) <= (1.0 + _KEEP_MARGIN) * _objective(costs) + 1e-6:
        return left, old
    return None


class _Solver:
    """Cell routes with OR-tools; leg costs from the turn-aware graph."""

    def __init__(self, f: Field, tg: TurnGraph, data: np.ndarray, c: np.ndarray, p: Params,
                 solution_limit: int | None) -> None:
        self.f, self.tg, self.data, self.c, self.p = f, tg, data, c, p
        self.solution_limit = solution_limit
        emax = float(np.max(f.length_m, initial=1.0))
        self.margin_m = emax + 1.0
        #: legs longer than this are not searched: their cost is estimated (below)
        self.reach_m = 2.0 * emax + 4.0 * p.lam + 1.0

    # -- estimates of work ----------------------------------------------------------

    def estimate(self, items: Sequence[Any], item_nodes: Sequence[np.ndarray],
                 coverage: str) -> np.ndarray:
        """A route-length share per item: nodes, the cheapest edge to another open node
        (else the cheapest edge); rows, the swath plus the cheapest edge off its end."""
        f = self.f
        if coverage == "nodes":
            open_ = np.zeros(f.n_nodes, dtype=bool)
            open_[np.asarray(items, dtype=np.int64)] = True
            c = np.where(open_[f.dst], self.c, np.inf)
            out = np.full(f.n_nodes, np.inf)
            np.minimum.at(out, f.src, c)
            fallback = np.full(f.n_nodes, np.inf)
            np.minimum.at(fallback, f.src, self.c)
            out = np.where(np.isfinite(out), out, fallback)
            return out[np.asarray(items, dtype=np.int64)]
        sides = long_sides(f)
        est = []
        for b in items:
            a, e = sides[b][0]
            est.append(float(np.hypot(*(f.xy_m[e] - f.xy_m[a]))) + float(f.exit_m[e]))
        return np.array(est)

    # -- leg costs ------------------------------------------------------------------

    def _j_block(self, sources: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """J from each source (rows) to each target (columns), on the sub-graph of the
        nodes within the margin of the sources' bounding box, up to ``reach_m`` (inf
        beyond).

        Legs beyond the reach (or the region) get an estimate instead (:meth:`_fill`): a
        route planner needs only the short legs exactly; a long leg is at the end of a
        chunk or between chunks, and the follower drives the real shortest path anyway.
        Within the reach, values are costs of real paths.
        """
        f, tg = self.f, self.tg
        xy = f.xy_m[np.concatenate([sources, targets])]
        lo, hi = xy.min(axis=0) - self.margin_m, xy.max(axis=0) + self.margin_m
        region = np.all((f.xy_m >= lo) & (f.xy_m <= hi), axis=1)
        region[sources] = True
        region[targets] = True
        lim = self.reach_m
        if region.mean() > 0.6:
            d = dijkstra(tg.matrix(self.data), directed=True,
                         indices=np.asarray(tg.start_state(sources)), limit=lim)
            nodes = np.arange(f.n_nodes)
            ne = f.n_edges
            d = np.atleast_2d(d)[:, :ne]
        else:
            sub, nodes, ne_a = tg.sub_matrix(region, self.data, sources)
            ne = int(ne_a[0])
            d = dijkstra(sub, directed=True, indices=ne + np.arange(len(sources)), limit=lim)
            d = np.atleast_2d(d)[:, :ne]
        cnt = tg.node_count[nodes]
        Jr = np.minimum.reduceat(d, np.cumsum(cnt) - cnt, axis=1)   # per region node
        J = Jr[:, np.searchsorted(nodes, targets)]
        J[sources[:, None] == targets[None, :]] = 0.0
        return J

    def _fill(self, J: np.ndarray, a: np.ndarray, b: np.ndarray, exact: bool = False
              ) -> np.ndarray:
        """Unsearched legs a[i] -> b[j] of ``J`` (inf) estimated (see :meth:`_j_block`).

        ``exact``: from a search on the field graph without turns instead (the sub-graph
        around a and b, weights ``c``; at least ``reach_m``, the searched legs' bound): a
        lower bound of J that sees the detours around boxes and missing boxes, which the
        straight-line estimate does not (on a turned field with missing boxes a 27 m
        estimate stood for a 47 m leg, and the joint solve took such legs). For the joint
        problem (up to ``_JOINT_MAX`` items); a straight-line estimate where it finds none.
        """
        bad = ~np.isfinite(J)
        if bad.any():
            xy = self.f.xy_m
            ii, jj = np.nonzero(bad)
            J = J.copy()
            est = np.hypot(*(xy[a[ii]] - xy[b[jj]]).T) * math.sqrt(2) + self.reach_m
            if exact:
                D = self._plain(a[ii], b[jj])
                est = np.where(np.isfinite(D), np.maximum(D, self.reach_m), est)
            J[ii, jj] = est
        return J

    def _plain(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Least cost u[i] -> v[i] on the field graph (weights ``c``, no turns), on the
        sub-graph of the nodes within the margin of their bounding box (inf: none)."""
        import scipy.sparse as sp

        f = self.f
        xy = f.xy_m[np.concatenate([u, v])]
        lo, hi = xy.min(axis=0) - self.margin_m, xy.max(axis=0) + self.margin_m
        region = np.all((f.xy_m >= lo) & (f.xy_m <= hi), axis=1)
        region[u] = True
        region[v] = True
        ok = region[f.src] & region[f.dst] & np.isfinite(self.c)
        nodes = np.flatnonzero(region)
        at = np.full(f.n_nodes, -1, dtype=np.int64)
        at[nodes] = np.arange(len(nodes))
        A = sp.csr_matrix((self.c[ok], (at[f.src[ok]], at[f.dst[ok]])),
                          shape=(len(nodes), len(nodes)))
        su, inv = np.unique(u, return_inverse=True)
        D = np.atleast_2d(dijkstra(A, directed=True, indices=at[su]))
        return D[inv, at[v]]

    def chain_cost(self, start: int, J_start: np.ndarray, route: Sequence[int],
                   coverage: str, exact: bool = False) -> float:
        """The planned cost of following ``route`` from ``start`` (same leg costs as the
        solver's; ``exact``: far legs as the joint problem estimates them, :meth:`_fill`)."""
        if not route:
            return 0.0
        if coverage == "nodes":
            pts = np.asarray(route, dtype=np.int64)
            first = float(self._fill(J_start[pts[:1]][None, :], np.array([start]), pts[:1],
                                     exact)[0, 0])
            if len(pts) == 1:
                return first
            return first + float(self._legs(pts[:-1], pts[1:], exact).sum())
        s_ = np.asarray(route[0::2], dtype=np.int64)
        e_ = np.asarray(route[1::2], dtype=np.int64)
        L = sum(float(self.c[self.f.edge_index(int(a), int(b))]) for a, b in zip(s_, e_,
                                                                                  strict=True))
        first = float(self._fill(J_start[s_[:1]][None, :], np.array([start]), s_[:1],
                                 exact)[0, 0])
        if len(s_) == 1:
            return first + L
        return first + L + float(self._legs(e_[:-1], s_[1:], exact).sum())

    def _legs(self, a: np.ndarray, b: np.ndarray, exact: bool) -> np.ndarray:
        """J of the legs ``a[i] -> b[i]``, far ones estimated as :meth:`_fill` does."""
        J = np.diag(self._j_block(a, b)).copy()
        bad = ~np.isfinite(J)
        if bad.any():
            xy = self.f.xy_m
            est = np.hypot(*(xy[a[bad]] - xy[b[bad]]).T) * math.sqrt(2) + self.reach_m
            if exact:
                D = self._plain(a[bad], b[bad])
                est = np.where(np.isfinite(D), np.maximum(D, self.reach_m), est)
            J[bad] = est
        return J

    # -- one cell ---------------------------------------------------------------------

    def route(self, start: int, J_start: np.ndarray, items: list[Any],
              item_nodes: list[np.ndarray], coverage: str, budget_s: float
              ) -> tuple[tuple[int, ...], float]:
        """The route of one UGV from ``start`` over ``items``, and its planned cost."""
        if not items:
            return (), 0.0
        chunks = self._chunks(start, items, item_nodes)
        out: list[int] = []
        total = 0.0
        here = start
        J_here: np.ndarray | None = J_start
        for ch in chunks:
            its = [items[j] for j in ch]
            b = budget_s * len(ch) / len(items)
            if coverage == "nodes":
                r, cost = self._nodes_path(here, J_here, np.asarray(its, dtype=np.int64), b)
            else:
                r, cost = self._rows_path(here, J_here, its, b)
            out.extend(r)
            total += cost
            if r:
                here = r[-1]
                J_here = None
        return tuple(out), total

    def _chunks(self, start: int, items: list[Any], item_nodes: list[np.ndarray]
                ) -> list[list[int]]:
        """Items cut into chunks of at most ``_CHUNK`` by recursive halving across the
        longer extent, in visiting order (the half nearer the current point first)."""
        xy = np.array([self.f.xy_m[nd].mean(axis=0) for nd in item_nodes])
        out: list[list[int]] = []

        def rec(idx: np.ndarray, at: np.ndarray) -> np.ndarray:
            if len(idx) <= _CHUNK:
                out.append([int(i) for i in idx])
                return xy[idx].mean(axis=0) if len(idx) else at
            pts = xy[idx]
            ax = int(np.argmax(pts.max(axis=0) - pts.min(axis=0)))
            order = idx[np.argsort(pts[:, ax], kind="stable")]
            h = len(order) // 2
            a, b = order[:h], order[h:]
            da = float(np.min(np.hypot(*(xy[a] - at).T)))
            db = float(np.min(np.hypot(*(xy[b] - at).T)))
            first, second = (a, b) if da <= db else (b, a)
            # end the first half on the side of the second
            end = rec(first, at)
            return rec(second, end)

        rec(np.arange(len(items)), self.f.xy_m[start])
        return [c for c in out if c]

    def _nodes_path(self, start: int, J_start: np.ndarray | None, nodes: np.ndarray,
                    budget_s: float) -> tuple[list[int], float]:
        if J_start is None:
            src = np.append(nodes, start)
            Jb = self._fill(self._j_block(src, nodes), src, nodes)
            J, row = Jb[:-1], Jb[-1]
        else:
            J = self._fill(self._j_block(nodes, nodes), nodes, nodes)
            row = self._fill(J_start[nodes][None, :], np.array([start]), nodes)[0]
        m = len(nodes)
        M = np.zeros((m + 2, m + 2))
        M[0, 1:m + 1] = row
        M[1:m + 1, 1:m + 1] = J
        order, cost = self._solve(M, None, budget_s)
        return [int(nodes[i]) for i in order], cost

    def _rows_path(self, start: int, J_start: np.ndarray | None, boxes: list[int],
                   budget_s: float) -> tuple[list[int], float]:
        sw, groups = self._swath_list(boxes)      # (start, end, cost of the swath)
        ends = np.unique([x for s_, t_, _ in sw for x in (s_, t_)])
        col = {int(v): i for i, v in enumerate(ends)}
        if J_start is None:
            src = np.append(ends, start)
            Jb = self._fill(self._j_block(src, ends), src, ends)
            J, row = Jb[:-1], Jb[-1]
        else:
            J = self._fill(self._j_block(ends, ends), ends, ends)
            row = self._fill(J_start[ends][None, :], np.array([start]), ends)[0]
        m = len(sw)
        s_idx = np.array([col[s_] for s_, _, _ in sw])
        e_idx = np.array([col[t_] for _, t_, _ in sw])
        L = np.array([x for _, _, x in sw])
        M = np.zeros((m + 2, m + 2))
        M[0, 1:m + 1] = row[s_idx] + L
        M[1:m + 1, 1:m + 1] = J[e_idx][:, s_idx] + L[None, :]
        order, cost = self._solve(M, [[i + 1 for i in g] for g in groups if g], budget_s)
        out: list[int] = []
        for i in order:
            out += [sw[i][0], sw[i][1]]
        return out, cost

    def _swath_list(self, boxes: Sequence[int]) -> tuple[list[tuple[int, int, float]],
                                                          list[list[int]]]:
        f = self.f
        sides = long_sides(f)
        sw: list[tuple[int, int, float]] = []
        groups: list[list[int]] = []
        for b in boxes:
            g = []
            for a, e in sides[b]:
                for s_, t_ in ((int(a), int(e)), (int(e), int(a))):
                    ei = f.edge_index(s_, t_)
                    if ei < 0:
                        continue
                    g.append(len(sw))
                    sw.append((s_, t_, float(self.c[ei])))
            groups.append(g)
        return sw, groups

    def joint(self, starts: list[int], Jk: np.ndarray, routes: list[tuple[int, ...]],
              costs: list[float], coverage: str, items: list[Any], budget_s: float,
              span_coef: float | None = None, tour_split: bool = True,
              cap_m: float | None = None, metaheuristic: str = "GUIDED_LOCAL_SEARCH"
              ) -> tuple[list[tuple[int, ...]], list[float]]:
        """One OR-tools problem over every UGV (a vehicle each, from its node, free end),
        started from the best of ``routes`` and the tour splits; keeps that start unless
        the result is better by the same objective.

        Nodes coverage (``tour_split``): the objective is the total cost with no route
        above a cap (``cap_m``, default ``1 + _CAP_SLACK`` times the longest route of the
        most balanced split of a boustrophedon tour, :func:`serpentines`,
        :func:`split_tour`); the start is the cheapest split within the cap (pieces for
        fewer UGVs too) or ``routes`` when they are within it and cheaper. Otherwise
        (rows): sum + ``span_coef`` x longest, from ``routes``. ``metaheuristic``: an
        OR-tools ``LocalSearchMetaheuristic`` name (the offline reference tries several).
        """
        from ortools.constraint_solver import pywrapcp, routing_enums_pb2

        nv = len(starts)
        coef = int(round(_SPAN_COEF * nv)) if span_coef is None else int(round(span_coef))
        if coverage == "nodes":
            nodes = np.asarray(items, dtype=np.int64)
            J = self._fill(self._j_block(nodes, nodes), nodes, nodes, exact=True)
            rowJ = np.stack([self._fill(Jk[i][nodes][None, :], np.array([starts[i]]),
                                        nodes)[0] for i in range(nv)])
            groups = None
            m = len(nodes)
            Mmid = J
            Mstart = rowJ
            index_of = {int(v): i for i, v in enumerate(nodes)}
            init = [[index_of[v] for v in r] for r in routes]
        else:
            sw, groups_ = self._swath_list(items)
            ends = np.unique([x for s_, t_, _ in sw for x in (s_, t_)])
            col = {int(v): i for i, v in enumerate(ends)}
            J = self._fill(self._j_block(ends, ends), ends, ends, exact=True)
            s_idx = np.array([col[s_] for s_, _, _ in sw])
            e_idx = np.array([col[t_] for _, t_, _ in sw])
            L = np.array([x for _, _, x in sw])
            m = len(sw)
            Mmid = J[e_idx][:, s_idx] + L[None, :]
            Mstart = np.stack([self._fill(Jk[i][ends][None, :], np.array([starts[i]]), ends)[0]
                               [s_idx] + L for i in range(nv)])
            groups = groups_
            index_of_sw = {(s_, t_): i for i, (s_, t_, _) in enumerate(sw)}
            init = [[index_of_sw[(r[j], r[j + 1])] for j in range(0, len(r), 2)] for r in routes]
        if m == 0:
            return routes, costs
        N = m + 2 * nv
        M = np.full((N, N), np.inf)
        M[:m, :m] = Mmid
        for i in range(nv):
            M[m + i, :m] = Mstart[i]
        M[:, m + nv:] = 0.0

        soft: float | None = None        # above it each metre of a route costs _SOFT_COEF

        def objective(cs: Sequence[float]) -> float:
            over = 0.0 if soft is None else sum(max(c - soft, 0.0) for c in cs)
            return (float(sum(cs)) + coef * float(max(cs, default=0.0))
                    + _SOFT_COEF / nv * over)

        def as_routes(idx: list[list[int]]) -> tuple[list[tuple[int, ...]], list[float]]:
            rs, cs = [], []
            for v, r in enumerate(idx):
                c = 0.0
                if r:
                    c = float(M[m + v, r[0]] + M[r[:-1], r[1:]].sum())
                if coverage == "nodes":
                    rs.append(tuple(int(nodes[b]) for b in r))
                else:
                    rs.append(tuple(x for b in r for x in (sw[b][0], sw[b][1])))
                cs.append(c)
            return rs, cs

        def search(init: list[list[int]], cap: float | None, coef: int, budget: float,
                   soft: float | None = None) -> tuple[list[list[int]], list[float]] | None:
            """OR-tools from ``init`` (item indices per vehicle): the least total plus
            ``coef`` x the longest route, no route above ``cap``; None: no search."""
            prm = pywrapcp.DefaultRoutingSearchParameters()
            prm.local_search_metaheuristic = getattr(
                routing_enums_pb2.LocalSearchMetaheuristic, metaheuristic)
            if self.solution_limit is not None:
                prm.solution_limit = int(self.solution_limit)
                prm.time_limit.FromSeconds(3600)
                if cap is not None:
                    # under a hard cap a small problem may have fewer solutions than the
                    # limit: guided local search would then run to the time limit; a plain
                    # descent ends at its local optimum (reproducible, quick)
                    prm.local_search_metaheuristic = (
                        routing_enums_pb2.LocalSearchMetaheuristic.GREEDY_DESCENT)
            elif budget > 1e-3:
                prm.time_limit.FromMilliseconds(max(int(budget * 1000), 1))
            else:
                return None
            out_i = _fleet_solve(M, m, nv, prm, cap, coef, soft, groups, init)
            if out_i is None:
                return None
            out_c = [float(M[m + v, r[0]] + M[r[:-1], r[1:]].sum()) if r else 0.0
                     for v, r in enumerate(out_i)]
            return out_i, out_c

        cap = cap_m
        if coverage == "nodes" and tour_split and nv > 1:
            if all(math.isfinite(c) and c < 1e17 for c in costs):
                # the given routes' costs on this problem's legs (comparable with the splits')
                costs = as_routes(init)[1]
            # one boustrophedon tour over all the work, cut into a piece per UGV: on a
            # lattice a far better start than the cells' routes. The mission (the least
            # longest route known: the most balanced cut, the cells' routes, a short
            # search for the least longest from them) sets the cap; the fewest total
            # metres within it is the objective (pieces for fewer UGVs too: a UGV far
            # from all work may stay where it is)
            along, across = _along_across(self.f)
            tours = serpentines(along[nodes], across[nodes])
            lbest: float | None = None
            t_best: np.ndarray | None = None      # the tour of the most balanced split
            if not _CAP_MODEL:
                # the span-cost objective: the most balanced split of each tour competes
                for t_ in tours:
                    idx = split_tour(t_, Mstart, Mmid)
                    r_, c_ = as_routes(idx)
                    if objective(c_) < objective(costs) - 1e-6:
                        routes, costs, init = r_, c_, idx
                tours = []
            elif cap is None:
                bal = [split_tour(t_, Mstart, Mmid) for t_ in tours]
                known = [(max(as_routes(i_)[1]), i_) for i_ in bal]
                if _CAP_CELLS and costs and max(costs) < 1e17:
                    known.append((max(costs), init))
                lbest, ibest = min(known, key=lambda x: x[0])
                t_best = tours[int(np.argmin([k_ for k_, _ in known[:len(bal)]]))]
                if _MINMAX_SHARE > 0:
                    res = search(ibest, None, int(round(_MINMAX_COEF * nv)),
                                 budget_s * _MINMAX_SHARE)
                    budget_s *= 1.0 - _MINMAX_SHARE
                    if res is not None and max(res[1]) < lbest - 1e-6:
                        lbest, ibest = max(res[1]), res[0]
                cap = (1.0 + _CAP_SLACK) * lbest
                if _SOFT_SLACK is not None:
                    soft = (1.0 + _SOFT_SLACK) * lbest
                if sum(as_routes(ibest)[1]) < sum(costs) or max(costs) > cap:
                    routes, costs = as_routes(ibest)
                    init = ibest
            best: tuple[float, list[tuple[int, ...]], list[float], list[list[int]]] | None = None
            for t_ in tours:
                for j in range(nv, 0, -1):
                    idx = split_tour(t_, Mstart, Mmid, j)
                    r_, c_ = as_routes(idx)
                    if cap is None or max(c_) > cap:
                        break
                    if best is None or sum(c_) < best[0]:
                        best = (sum(c_), r_, c_, idx)
            if best is not None and cap is not None and (max(costs) > cap
                                                         or sum(costs) > best[0]):
                _, routes, costs, init = best
            if _CAP_MODEL:
                coef = int(round(_CAP_SPAN * nv))
            if t_best is not None and lbest is not None and _SEG_SHARE > 0 and cap is not None:
                # the best tour's segments shared out whole under caps round the mission:
                # a start (and a mission) no consecutive pieces give when the UGVs start
                # spread round the field. A short solve per cap (not counted in the
                # budget unless used); the best, if clearly cheaper than the start above,
                # searched on at the segments' level, then the start of the search below
                quick_s = budget_s * _SEG_QUICK_SHARE
                segs = tour_segments(t_best, Mmid, _SEG_COUNT)
                tried = []
                for frac in _SEG_CAPS:
                    got = self.segment_routes(segs, Mstart, Mmid, frac * lbest, quick_s,
                                              soft_m=soft)
                    if got is not None:
                        tried.append((objective(as_routes(got[0])[1]), frac * lbest, got))
                if tried and min(tried, key=lambda x: x[0])[0] < (
                        1.0 - _SEG_GAIN) * objective(costs):
                    key0, cap0, got = min(tried, key=lambda x: x[0])
                    more = self.segment_routes(segs, Mstart, Mmid, cap0,
                                               budget_s * _SEG_SHARE, init=got[1], soft_m=soft)
                    budget_s *= 1.0 - _SEG_SHARE - len(_SEG_CAPS) * _SEG_QUICK_SHARE
                    if more is not None and objective(as_routes(more[0])[1]) < key0:
                        got = more
                    routes, costs = as_routes(got[0])
                    init = got[0]
                    if max(costs) < lbest:          # a shorter mission
                        lbest = max(costs)
                        cap = (1.0 + _CAP_SLACK) * lbest
                        if _SOFT_SLACK is not None:
                            soft = (1.0 + _SOFT_SLACK) * lbest
        res = search(init, cap, coef, budget_s, soft)
        if res is None:
            return routes, costs
        new_r, new_c = as_routes(res[0])
        if objective(new_c) < objective(costs) - 1e-6:
            return new_r, new_c
        return routes, costs

    def _search_params(self, budget_s: float, limited: str) -> Any | None:
        """OR-tools search parameters from path-cheapest-arc: with ``solution_limit``, the
        metaheuristic ``limited`` for that many solutions (reproducible); else guided local
        search for ``budget_s``; None when there is no budget."""
        from ortools.constraint_solver import pywrapcp, routing_enums_pb2

        meta = routing_enums_pb2.LocalSearchMetaheuristic
        prm = pywrapcp.DefaultRoutingSearchParameters()
        prm.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
        if self.solution_limit is not None:
            prm.local_search_metaheuristic = getattr(meta, limited)
            prm.solution_limit = int(self.solution_limit)
            prm.time_limit.FromSeconds(3600)
        elif budget_s > 1e-3:
            prm.local_search_metaheuristic = meta.GUIDED_LOCAL_SEARCH
            prm.time_limit.FromMilliseconds(max(int(budget_s * 1000), 1))
        else:
            return None
        return prm

    def segment_routes(self, segs: list[np.ndarray], Mstart: np.ndarray, Mmid: np.ndarray,
                       cap_m: float, budget_s: float, init: list[list[int]] | None = None,
                       soft_m: float | None = None
                       ) -> tuple[list[list[int]], list[list[int]]] | None:
        """Share tour segments (:func:`tour_segments`) among the vehicles: one small OR-tools
        problem, each segment driven whole and either way (a disjunction of its two
        directions), every vehicle from its start with a free end, the least total with no
        route above ``cap_m`` and each metre above ``soft_m`` costing ``_SOFT_COEF / n``
        more (as in :meth:`joint`), from ``init`` if given (a previous result's second part).
        Returns per vehicle its items in driving order and its segments (``2 g + d``:
        segment g, d = 1 backwards), or None (no solution within the cap or the time).

        ``Mstart[k, i]``: vehicle k's start to item i; ``Mmid[i, j]``: item to item."""

        nv, S = Mstart.shape[0], len(segs)
        if S == 0:
            return None
        ent = np.array([x for g in segs for x in (g[0], g[-1])], dtype=np.int64)
        ext = np.array([x for g in segs for x in (g[-1], g[0])], dtype=np.int64)
        inner = np.array([x for g in segs for x in (float(Mmid[g[:-1], g[1:]].sum()),
                                                     float(Mmid[g[1:], g[:-1]].sum()))])
        m = 2 * S
        N = m + 2 * nv
        M = np.zeros((N, N))
        M[:m, :m] = Mmid[ext][:, ent] + inner[None, :]
        M[m:m + nv, :m] = Mstart[:, ent] + inner[None, :]
        M[:m + nv, m:m + nv] = np.inf         # no way back to a start
        prm = self._search_params(budget_s, "GREEDY_DESCENT")
        if prm is None:
            return None
        by_seg = _fleet_solve(M, m, nv, prm, cap_m, 0, soft_m,
                              [[2 * g, 2 * g + 1] for g in range(S)], init)
        if by_seg is None:
            return None
        out = [[int(x) for b in gs for x in (segs[b // 2] if b % 2 == 0 else segs[b // 2][::-1])]
               for gs in by_seg]
        if sum(len(r) for r in out) != sum(len(g) for g in segs):
            return None                         # a segment left out (no room under the cap)
        return out, by_seg

    def tour_legs(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Leg costs along a tour of nodes: ``pts[i] -> pts[i + 1]`` and back. A leg along
        one edge costs that edge (J's first edge carries no turn); the others (a line that
        skips a missing box, say) are searched together (:meth:`_j_block`, estimated
        beyond its reach)."""
        import scipy.sparse as sp

        f = self.f
        a, b = pts[:-1], pts[1:]
        C = sp.csr_matrix((self.c, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
        out = []
        for u, v in ((a, b), (b, a)):
            leg = np.asarray(C[u, v], dtype=float).ravel()
            far = np.flatnonzero(leg <= 0)
            if far.size:
                su, sv = np.unique(u[far]), np.unique(v[far])
                J = self._fill(self._j_block(su, sv), su, sv, exact=True)
                leg[far] = J[np.searchsorted(su, u[far]), np.searchsorted(sv, v[far])]
            out.append(leg)
        return out[0], out[1]

    def split_only(self, starts: list[int], Jk: np.ndarray, routes: list[tuple[int, ...]],
                   costs: list[float], items: list[Any]
                   ) -> tuple[list[tuple[int, ...]], list[float]]:
        """Nodes coverage above the joint limit: the tour split alone, no search (the
        same rule as :meth:`joint`'s start: the cheapest split within the cap, pieces for
        fewer UGVs too, unless ``routes`` are within it and cheaper); its legs from
        :meth:`tour_legs`, so no matrix over all the work."""
        nv = len(starts)
        nodes = np.asarray(items, dtype=np.int64)
        if nv < 2 or len(nodes) < 2:
            return routes, costs
        Mstart = np.stack([self._fill(Jk[i][nodes][None, :], np.array([starts[i]]),
                                      nodes)[0] for i in range(nv)])
        along, across = _along_across(self.f)
        cands = []
        for t in serpentines(along[nodes], across[nodes]):
            lf, lb = self.tour_legs(nodes[t])
            at = np.empty(len(t), dtype=np.int64)
            at[t] = np.arange(len(t))
            cands.append((t, (lf, lb), at))

        def as_routes(idx: list[list[int]], lf: np.ndarray, lb: np.ndarray, at: np.ndarray
                      ) -> tuple[list[tuple[int, ...]], list[float]]:
            rs, cs = [], []
            for k, r in enumerate(idx):
                c = 0.0
                if r:
                    q = at[np.asarray(r, dtype=np.int64)]
                    c = float(Mstart[k, r[0]])
                    if len(q) > 1:
                        c += float(lf[q[:-1]].sum() if q[1] > q[0] else lb[q[1:]].sum())
                rs.append(tuple(int(nodes[i]) for i in r))
                cs.append(c)
            return rs, cs

        cap = (1.0 + _CAP_SLACK) * min(
            max(as_routes(split_tour(t, Mstart, None, legs=lg), *lg, at)[1])
            for t, lg, at in cands)
        best: tuple[float, list[tuple[int, ...]], list[float]] | None = None
        for t, lg, at in cands:
            for j in range(nv, 0, -1):
                r_, c_ = as_routes(split_tour(t, Mstart, None, j, legs=lg), *lg, at)
                if max(c_) > cap:
                    break
                if best is None or sum(c_) < best[0]:
                    best = (sum(c_), r_, c_)
        if best is not None and (max(costs) > cap or sum(costs) > best[0]):
            return best[1], best[2]
        return routes, costs

    def _solve(self, M: np.ndarray, groups: list[list[int]] | None, budget_s: float
               ) -> tuple[list[int], float]:
        """An open path 0 -> ... -> last (dummy end, reached for 0) over the middle
        nodes of the cost matrix ``M`` (metres); ``groups``: visit exactly one node of
        each (the others are dropped). Returns the middle nodes' order (0-based) and the
        path's cost."""
        from ortools.constraint_solver import pywrapcp, routing_enums_pb2

        n = M.shape[0]
        m = n - 2
        Mi = np.where(np.isfinite(M), np.rint(M * _SCALE), _BIG).astype(np.int64)
        Mi[:, -1] = 0
        Mi[-1, :] = 0
        np.fill_diagonal(Mi, 0)
        if m == 1 and groups is None:
            return [0], float(M[0, 1])
        man = pywrapcp.RoutingIndexManager(n, 1, [0], [n - 1])
        rm = pywrapcp.RoutingModel(man)
        cb = rm.RegisterTransitMatrix(Mi.tolist())
        rm.SetArcCostEvaluatorOfAllVehicles(cb)
        if groups is not None:
            pen = int(min(_BIG * 4, np.iinfo(np.int64).max // (4 * max(len(groups), 1))))
            for g in groups:
                rm.AddDisjunction([man.NodeToIndex(i) for i in g], pen, 1)
        prm = self._search_params(budget_s, "GUIDED_LOCAL_SEARCH")
        if prm is None:                     # no time: the first solution
            prm = pywrapcp.DefaultRoutingSearchParameters()
            prm.first_solution_strategy = (
                routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC)
            prm.solution_limit = 1
        sol = rm.SolveWithParameters(prm)
        if sol is None and self.solution_limit is None:
            # the time ran out before a first solution: take the first one, unlimited
            prm = pywrapcp.DefaultRoutingSearchParameters()
            prm.first_solution_strategy = (
                routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC)
            prm.solution_limit = 1
            sol = rm.SolveWithParameters(prm)
        if sol is None:
            raise PlanningError(f"OR-tools found no route over {m} items")
        order: list[int] = []
        i = rm.Start(0)
        cost = 0.0
        while not rm.IsEnd(i):
            j = sol.Value(rm.NextVar(i))
            a, b = man.IndexToNode(i), man.IndexToNode(j)
            if b != n - 1:
                order.append(b - 1)
                cost += float(M[a, b])
            i = j
        return order, cost


# --------------------------------------------------------------------------------------
# tour splitting: one tour over all the work, cut into a consecutive piece per UGV


def _groups(key: np.ndarray, idx: np.ndarray, tol_m: float) -> list[np.ndarray]:
    """``idx`` sorted by ``key`` and split where consecutive keys differ by more than tol."""
    order = idx[np.argsort(key[idx], kind="stable")]
    return np.split(order, np.flatnonzero(np.diff(key[order]) > tol_m) + 1)


def serpentines(along: np.ndarray, across: np.ndarray, tol_m: float = 0.3) -> list[np.ndarray]:
    """Boustrophedon tours over points (indices into ``along``/``across``).

    For each axis: the points in lines (equal coordinate on that axis, within ``tol_m``),
    each line swept along the other axis, alternating direction. Then the same with lines
    closer than half the widest spacing between lines merged into one band (the two sides
    of a gap between boxes), each band swept as a ladder: its points by levels across the
    band, each level zig-zagging between the band's lines.

    >>> [t.tolist() for t in serpentines(np.array([0., 0., 5., 5.]), np.array([0., 1., 0., 1.]))]
    [[0, 1, 3, 2], [0, 2, 3, 1]]
    """
    out: list[np.ndarray] = []
    every = np.arange(len(along))
    for key, sweep in ((along, across), (across, along)):
        lines = _groups(key, every, tol_m)
        tour: list[int] = []
        for g, grp in enumerate(lines):
            grp = grp[np.argsort(sweep[grp], kind="stable")]
            tour.extend(int(v) for v in (grp if g % 2 == 0 else grp[::-1]))
        out.append(np.asarray(tour, dtype=np.int64))
        if len(lines) < 3:
            continue
        pos = np.array([float(np.mean(key[grp])) for grp in lines])
        gaps = np.diff(pos)
        close = gaps < 0.5 * float(gaps.max())
        if not close.any():
            continue
        bands: list[list[np.ndarray]] = [[lines[0]]]
        for i, c in enumerate(close):
            if c:
                bands[-1].append(lines[i + 1])
            else:
                bands.append([lines[i + 1]])
        tour = []
        for g, band in enumerate(bands):
            levels = _groups(sweep, np.concatenate(band), tol_m)
            if g % 2:
                levels = levels[::-1]
            for h, lv in enumerate(levels):
                lv = lv[np.argsort(key[lv], kind="stable")]
                tour.extend(int(v) for v in (lv if h % 2 == 0 else lv[::-1]))
        out.append(np.asarray(tour, dtype=np.int64))
    return out


def _fleet_solve(M: np.ndarray, m: int, nv: int, prm: Any, cap: float | None, coef: int,
                 soft: float | None, groups: list[list[int]] | None,
                 init: list[list[int]] | None) -> list[list[int]] | None:
    """One OR-tools routing problem over a fleet: items ``0 .. m-1``, vehicle v from node
    ``m + v`` to its free end ``m + nv + v`` (``M``, metres, inf: no arc). The least total
    (arc costs in nv-ths of a mm, for the soft cap's integer coefficient per UGV) plus
    ``coef`` x the longest route, no route above ``cap`` (each arc rounds by at most half a
    mm), each mm a route drives above ``soft`` costing ``_SOFT_COEF``; ``groups``: visit
    one item of each. From ``init`` (items per vehicle) if given, else ``prm``'s first
    solution. Returns the items per vehicle, or None (no solution)."""
    from ortools.constraint_solver import pywrapcp

    N = m + 2 * nv
    Mi = np.where(np.isfinite(M), np.rint(M * _SCALE), _BIG).astype(np.int64)
    np.fill_diagonal(Mi, 0)
    man = pywrapcp.RoutingIndexManager(N, nv, [m + i for i in range(nv)],
                                       [m + nv + i for i in range(nv)])
    rm = pywrapcp.RoutingModel(man)
    cb = rm.RegisterTransitMatrix(Mi.tolist())
    rm.SetArcCostEvaluatorOfAllVehicles(rm.RegisterTransitMatrix((Mi * nv).tolist()))
    rm.AddDimension(cb, 0, 10**15 if cap is None else int(math.ceil(cap * _SCALE)) + N,
                    True, "cost")
    dim = rm.GetDimensionOrDie("cost")
    dim.SetGlobalSpanCostCoefficient(coef * nv)
    if soft is not None:
        for v in range(nv):
            dim.SetCumulVarSoftUpperBound(rm.End(v), int(soft * _SCALE), int(_SOFT_COEF))
    if groups is not None:
        pen = int(min(_BIG * 4, np.iinfo(np.int64).max // (4 * max(len(groups), 1))))
        for g in groups:
            if g:
                rm.AddDisjunction([man.NodeToIndex(i) for i in g], pen, 1)
    if init is None:
        sol = rm.SolveWithParameters(prm)
    else:
        rm.CloseModelWithParameters(prm)
        a0 = rm.ReadAssignmentFromRoutes(init, True)
        if a0 is None:
            return None
        sol = rm.SolveFromAssignmentWithParameters(a0, prm)
    if sol is None:
        return None
    out: list[list[int]] = []
    for v in range(nv):
        i = rm.Start(v)
        seq: list[int] = []
        while not rm.IsEnd(i):
            i = sol.Value(rm.NextVar(i))
            b = man.IndexToNode(i)
            if b < m:
                seq.append(int(b))
        out.append(seq)
    return out


def tour_segments(tour: np.ndarray, Mmid: np.ndarray, n_pieces: int) -> list[np.ndarray]:
    """Cut ``tour`` (item indices, in order) into segments: at its long legs (above
    ``_SEG_CUT`` times the median leg: from one band of the field to the next, across a
    missing box), then each part into equal pieces of at most ``1 / n_pieces`` of the
    tour's length. The pieces :meth:`_Solver.segment_routes` shares out.

    >>> M = np.abs(np.subtract.outer(np.arange(6.), np.arange(6.)))
    >>> M[2, 3] = M[3, 2] = 9.0
    >>> [g.tolist() for g in tour_segments(np.arange(6), M, 2)]
    [[0, 1, 2], [3, 4, 5]]
    """
    t = np.asarray(tour, dtype=np.int64)
    if len(t) < 2:
        return [t] if len(t) else []
    legs = Mmid[t[:-1], t[1:]]
    cut = np.flatnonzero(legs > _SEG_CUT * float(np.median(legs))) + 1
    seg_m = max(float(np.sum(legs[np.isfinite(legs)])) / max(n_pieces, 1), 1e-9)
    out: list[np.ndarray] = []
    for part in np.split(t, cut):
        inner = np.nan_to_num(Mmid[part[:-1], part[1:]], posinf=0.0)
        k = min(max(1, int(math.ceil(float(inner.sum()) / seg_m))), len(part))
        out.extend(np.array_split(part, k))
    return out


def split_tour(tour: np.ndarray, Mstart: np.ndarray, Mmid: np.ndarray | None,
               n_pieces: int | None = None, rounds: int = 4,
               legs: tuple[np.ndarray, np.ndarray] | None = None) -> list[list[int]]:
    """Cut ``tour`` (item indices, in order) into consecutive pieces, one per vehicle used,
    each vehicle driving from its start to the nearer end of its piece and along it (tour
    splitting).

    ``Mstart[k, i]``: cost from vehicle k's start to item i; ``Mmid[i, j]``: item to item.
    ``n_pieces`` (default: every vehicle) pieces are cut, for the vehicles that reach them
    cheapest. The cuts minimise the longest route for an order of the vehicles along the
    tour (a bisection on the longest, each vehicle taking the farthest cut within it); the
    order is the least-cost assignment (Hungarian) of vehicles to the pieces of the last
    cut, starting from pieces of equal tour length, repeated while it changes. Returns per
    vehicle its items in driving order (none for a vehicle not used): of the rounds, the
    one with the least longest route (then the least total).

    ``legs`` (instead of ``Mmid``, which is then not read): the costs along the tour,
    ``(fw, bw)``, ``fw[i]`` from ``tour[i]`` to ``tour[i + 1]`` and ``bw[i]`` back (all a
    split needs; fields too big for a full matrix).
    """
    from scipy.optimize import linear_sum_assignment

    t = np.asarray(tour, dtype=np.int64)
    m, nv = len(t), Mstart.shape[0]
    j = nv if n_pieces is None else max(1, min(int(n_pieces), nv))
    if m == 0:
        return [[] for _ in range(nv)]
    if legs is None:
        assert Mmid is not None
        legs = (Mmid[t[:-1], t[1:]], Mmid[t[1:], t[:-1]])
    fw = np.concatenate([[0.0], np.cumsum(legs[0])])
    bw = np.concatenate([[0.0], np.cumsum(legs[1])])
    E = Mstart[:, t]
    pos = np.arange(m)

    def piece(k: int, a: int, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fwd = E[k, a] + fw[b] - fw[a]
        rev = E[k, b] + bw[b] - bw[a]
        return np.minimum(fwd, rev), rev < fwd

    def cuts(order: Sequence[int], cap: float) -> list[tuple[int, int]] | None:
        a, out = 0, []
        for k in order:
            if a >= m:
                out.append((a, a - 1))
                continue
            c, _ = piece(k, a, pos[a:])
            ok = np.flatnonzero(c <= cap)
            e = a - 1 if ok.size == 0 else a + int(ok[-1])
            out.append((a, e))
            a = e + 1
        return out if a >= m else None

    def bisect(order: Sequence[int]) -> list[tuple[int, int]]:
        lo, hi = 0.0, float(E.max() + fw[-1] + bw[-1]) + 1.0
        best = cuts(order, hi)
        assert best is not None
        for _ in range(40):
            if hi - lo <= 1e-3 * max(hi, 1.0):
                break
            mid = 0.5 * (lo + hi)
            c = cuts(order, mid)
            if c is None:
                lo = mid
            else:
                hi, best = mid, c
        return best

    def routes_of(order: Sequence[int], cs: list[tuple[int, int]]
                  ) -> tuple[list[list[int]], list[float]]:
        r: list[list[int]] = [[] for _ in range(nv)]
        cost = [0.0] * nv
        for k, (a, e) in zip(order, cs, strict=True):
            if e < a:
                continue
            c, rev = piece(k, a, np.array([e]))
            seg = t[a:e + 1]
            r[k] = [int(v) for v in (seg[::-1] if rev[0] else seg)]
            cost[k] = float(c[0])
        return r, cost

    def assign(cs: list[tuple[int, int]]) -> list[int]:
        C = np.zeros((nv, len(cs)))
        for i, (a, e) in enumerate(cs):
            if e >= a:
                C[:, i] = np.minimum(E[:, a] + fw[e] - fw[a], E[:, e] + bw[e] - bw[a])
        rows, cols = linear_sum_assignment(C)
        order = [0] * len(cs)
        for k, i in zip(rows, cols, strict=True):
            order[int(i)] = int(k)
        return order

    bounds = np.searchsorted(fw, np.linspace(0.0, fw[-1], j + 1)[1:-1], side="right")
    edges = [0, *[int(b) for b in bounds], m]
    order = assign([(edges[i], max(edges[i + 1] - 1, edges[i] - 1)) for i in range(j)])
    best: tuple[tuple[float, float], list[list[int]]] | None = None
    seen: set[tuple[int, ...]] = set()
    for _ in range(rounds):
        if tuple(order) in seen:
            break
        seen.add(tuple(order))
        cs = bisect(order)
        r, cost = routes_of(order, cs)
        key = (max(cost), sum(cost))
        if best is None or key < best[0]:
            best = (key, r)
        order = assign(cs)
    assert best is not None
    return best[1]

def pending_items(f: Field, routes: RoutePlan, k: int, visited: np.ndarray,
                  rows_done: frozenset[int] | set[int]) -> int:
    """Items of UGV k's route still to do (nodes not visited / swaths of boxes not done)."""
    r = routes.routes[k]
    if routes.coverage == "nodes":
        return int(np.count_nonzero(~visited[np.asarray(r, dtype=np.int64)])) if r else 0
    sbox = swath_box(f)
    return sum(1 for a, b in routes.swaths(k) if int(sbox[f.edge_index(a, b)]) not in rows_done)


def follow(route: Sequence[int], coverage: str, here: int, visited: np.ndarray,
           rows_done: frozenset[int] | set[int], box_of: Callable[[int, int], int],
           danger: np.ndarray, direct: Callable[[int], bool],
           hop: Callable[[int], int | None],
           stage: Callable[[int], tuple[bool, int | None]] | None = None,
           wait: Callable[[int], bool] | None = None
           ) -> tuple[int | None, int | None, dict[int, str], bool]:
    """The route-following rule for one UGV (shared by the fast planner and the oracle).

    Work left: the route's nodes not visited (nodes), or its swaths whose box is not done
    (rows). The first item a safe path reaches now is the target; items before it that
    none reaches are *pushed back* (kept, in order, for the next steps) and reported.
    At most ``_MAX_SKIP`` items are tried in a step.

    Parameters
    ----------
    route, coverage : the UGV's route and the plan's coverage
    here : its node
    visited, rows_done : what is done
    box_of : ``box_of(a, b)`` the box whose long side a -> b is, or -1
    danger : nodes in danger this step
    direct : ``direct(v)``: the edge here -> v may be taken now (a safe candidate)
    hop : ``hop(goal)``: first node of the least safe path to ``goal``, or None
    stage : ``stage(v) -> (ok, move)``, optional (nodes coverage): for the *first* item left
        when a machine only passes it (:func:`staging`): wait next to it (move None) or go
        there, instead of pushing it back and driving off to a later item, then back again
        when the machine has passed (the demo's oscillation between two lane targets).
    wait : ``wait(v) -> bool``, optional (nodes coverage): for the *first* item left, after
        a safe path to it was found: True when that path is a long detour round a moving
        machine (:func:`detour_wait`): hold where it is (reported blocked by "machinery")
        rather than drive off round it and back when the machine has gone by.

    Returns
    -------
    (move, target, blocked, left) : move (or None), the item's node driven to, the nodes
    no safe path reaches with their cause, and whether any work is left on the route.
    """
    blocked: dict[int, str] = {}
    tried = 0
    if coverage == "nodes":
        pending = (int(v) for v in route if not visited[v])
        left = False
        for v in pending:
            left = True
            if tried >= _MAX_SKIP:
                break
            tried += 1
            if danger[v]:
                blocked[v] = "machinery"
                if tried == 1 and stage is not None:
                    ok, u = stage(v)
                    if ok:
                        return u, v, blocked, True
                continue
            u = hop(v)
            if u is not None:
                if tried == 1 and wait is not None and wait(v):
                    blocked[v] = "machinery"
                    return None, v, blocked, True
                return u, v, blocked, True
            blocked[v] = "no safe path"
        return None, None, blocked, left
    left = False
    for i in range(0, len(route), 2):
        s, e = int(route[i]), int(route[i + 1])
        if box_of(s, e) in rows_done:
            continue
        left = True
        if tried >= _MAX_SKIP:
            break
        tried += 1
        if here in (s, e):
            other = e if here == s else s
            if not danger[other] and direct(other):
                return other, other, blocked, True
            blocked[other] = "machinery" if danger[other] else "no safe path"
            continue
        for entry in (s, e):
            if danger[entry]:
                blocked[entry] = "machinery"
                continue
            u = hop(entry)
            if u is not None:
                blocked.pop(s, None)
                return u, entry, blocked, True
            blocked[entry] = "no safe path"
    return None, None, blocked, left


def work_nodes(f: Field, routes: RoutePlan, active: Sequence[bool], visited: np.ndarray,
               rows_done: frozenset[int] | set[int]) -> set[int]:
    """Nodes of the work left on the active UGVs' routes: unvisited route nodes (nodes),
    both ends of every swath whose box is not done (rows)."""
    out: set[int] = set()
    sbox = swath_box(f)
    for k, r in enumerate(routes.routes):
        if k >= len(active) or not active[k]:
            continue
        if routes.coverage == "nodes":
            out.update(int(v) for v in r if not visited[v])
        else:
            for a, b in routes.swaths(k):
                if int(sbox[f.edge_index(a, b)]) not in rows_done:
                    out.update((int(a), int(b)))
    return out


def open_blocked(f: Field, blocked: dict[int, str], coverage: str, visited: np.ndarray,
                 rows_done: frozenset[int] | set[int]) -> dict[int, str]:
    """The entries of a step's ``blocked`` report that are still work after its moves.

    Nodes coverage: the nodes not visited. Rows coverage: the nodes that are a corner of a
    box not done (a swath's end is often visited, by the UGV that drove there or one that
    holds it; dropping it hid why a UGV stalled); a node of no box as in nodes coverage.
    """
    if coverage != "rows":
        return {v: c for v, c in blocked.items() if not visited[v]}
    sbox = swath_box(f)
    out = {}
    for v, c in blocked.items():
        lo, hi = int(f.out_ptr[v]), int(f.out_ptr[v + 1])
        boxes = {int(b) for b in sbox[lo:hi] if b >= 0}
        if any(b not in rows_done for b in boxes) or (not boxes and not visited[v]):
            out[v] = c
    return out


def staging(f: Field, arrival: np.ndarray | None, danger: np.ndarray, here: int, v: int,
            hop: Callable[[int], int | None], parked: np.ndarray | None = None
            ) -> tuple[bool, int | None]:
    """Where to wait for route node ``v`` while a *moving* machine passes it.

    Only when a machine's timed path is at or next to v (some node of v and its neighbours
    has a finite, positive arrival time): a parked machine (no timed path) is pushed back as
    before, so no UGV waits for ever next to it. Without timed weights (``arrival`` None,
    the step model) the same with ``parked`` (:attr:`EdgeWeights.parked`; by default the
    one ``danger`` carries, :class:`planner.weights.DangerMask`): when some node of v and
    its neighbours is in danger from a moving machine only. Then: hold if
    ``here`` is next to v; else take the first safe hop toward the safe neighbour of v
    nearest ``here`` (straight line, ties by id) that a safe path reaches. ``(False,
    None)``: no staging (push v back).
    """
    lo, hi = int(f.out_ptr[v]), int(f.out_ptr[v + 1])
    nbrs = [int(f.dst[e]) for e in range(lo, hi)]
    near = np.asarray([v] + nbrs, dtype=np.int64)
    if arrival is None:
        if parked is None:
            parked = getattr(danger, "parked", None)    # weights.DangerMask
        if parked is None or bool(np.any(parked[near])) or not bool(np.any(danger[near])):
            return False, None
    else:
        a = arrival[near]
        if not bool(np.any((a > 0) & np.isfinite(a))):
            return False, None
    if here in nbrs:
        return True, None
    d = np.hypot(*(f.xy_m[np.asarray(nbrs, dtype=np.int64)] - f.xy_m[here]).T)
    for i in sorted(range(len(nbrs)), key=lambda i: (round(float(d[i]), 9), nbrs[i])):
        n = nbrs[i]
        if danger[n]:
            continue
        u = hop(n)
        if u is not None:
            return True, u
    return False, None


def detour_wait(f: Field, arrival: np.ndarray | None, danger: np.ndarray, here: int, v: int,
                cost: float, scale: float, parked: np.ndarray | None = None) -> bool:
    """Whether a UGV at ``here`` should wait for a moving machine to pass rather than drive
    the least safe path to its route node ``v`` (of turn-aware cost ``cost``).

    True when that path is far dearer than the straight line (``cost`` above
    :data:`FAR_FACTOR` x the straight line x sqrt 2 + ``scale`` / 2; the rule that calls for
    a new route plan allows 2 ``scale``, 19 m on the demo's field, and a 25 m detour round the
    tractor's lane for a 4 m leg passed it) and a *moving* machine is what makes it so: some
    node of the corridor
    from ``here`` to ``v`` (the nodes x with |x - here| + |x - v| <= 2 |v - here| + 1 m) has
    a finite, positive ``arrival`` time (without timed weights: is in danger, and none of
    them from a parked machine, as in :func:`staging`). A parked machine blocks for good,
    so the detour is driven.

    Measured on the SITL demo (speed factor 5): a rover at node 45, its next route node 29
    across the tractor's lane, was sent 10 m to node 44 and round by the far end of the lane
    while the tractor came toward 45's crossing, and back from 44 when it bounced toward
    44's: to and fro for 50 s until the mission timed out at 80 %; and one on node 26, its
    next node 49 across the lane, sent 10 m along the lane's neighbour line to 27 and back.
    """
    xy = f.xy_m
    d = float(np.hypot(*(xy[v] - xy[here])))
    if not cost > FAR_FACTOR * d * math.sqrt(2) + 0.5 * scale:
        return False
    span = (np.hypot(*(xy - xy[here]).T) + np.hypot(*(xy - xy[v]).T))
    near = np.nonzero(span <= 2 * d + 1.0)[0]
    if arrival is None:
        if parked is None:
            parked = getattr(danger, "parked", None)    # weights.DangerMask
        return (parked is not None and not bool(np.any(parked[near]))
                and bool(np.any(danger[near])))
    a = arrival[near]
    return bool(np.any((a > 0) & np.isfinite(a)))
