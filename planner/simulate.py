"""Planner-only missions: the paper's scenarios with simulated obstacle motion, no network.

A step moves each UGV at most one edge (as Algorithm 1 does) and every obstacle along its
route for ``step_s`` seconds at its speed. Distances to obstacles are measured against where
the obstacles really are (detected or not), sampled along each step.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from dataclasses import field as dc_field
from typing import Any

import numpy as np

from planner.errors import PlanningError
from planner.fast import FastPlanner
from planner.field import Field
from planner.fleet import FleetState, StepResult
from planner.model import Params
from planner.routes import COVERAGES, RoutePlan, plan_routes
from planner.scenario import ResolvedScenario
from planner.weights import EdgeWeights, MudCache, edge_weights

__all__ = ["SimResult", "simulate", "default_starts", "lawnmower"]

_SUBSAMPLES = 11


@dataclass
class SimResult:
    """What a simulated mission did (the JSON of ``fieldgw simulate``)."""

    planner: str
    mode: str
    scenario: str
    field: str
    n_nodes: int
    steps: int = 0
    covered_fraction: float = 0.0
    H: list[float] = dc_field(default_factory=list)
    distance_m: dict[str, Any] = dc_field(default_factory=dict)
    positions: list[list[int]] = dc_field(default_factory=list)
    min_obstacle_distance_m: float | None = None
    min_detected_obstacle_distance_m: float | None = None
    min_ugv_distance_m: float | None = None
    obstacle_conflicts: int = 0
    ugv_conflicts: int = 0
    step_time_s: list[float] = dc_field(default_factory=list)
    reason: str = ""
    obstacles: list[list[list[float]]] = dc_field(default_factory=list)  # per step: [id, x, y]
    cells: list[int] = dc_field(default_factory=list)
    reasons: list[list[str]] = dc_field(default_factory=list)
    coverage: str = "nodes"
    rows_covered: int | None = None
    blocked: dict[int, str] = dc_field(default_factory=dict)   # at the last step
    replans: int = 0
    plan_time_s: list[float] = dc_field(default_factory=list)
    ugv_steps: list[int] = dc_field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["blocked"] = {str(k): v for k, v in self.blocked.items()}
        d["min_obstacle_distance_m"] = _r(self.min_obstacle_distance_m)
        d["min_ugv_distance_m"] = _r(self.min_ugv_distance_m)
        d["min_detected_obstacle_distance_m"] = _r(self.min_detected_obstacle_distance_m)
        return d


def _r(x: float | None) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 4)


def default_starts(f: Field, n: int) -> list[int]:
    """Start nodes for n UGVs: the west end of node rows spread evenly from top to bottom.

    On the 4x4-box field with 3 UGVs this gives nodes 0, 24 and 56.
    """
    from planner.scenario import _node_rows

    rows = _node_rows(f)
    if n > f.n_nodes:
        raise PlanningError(f"{n} UGVs do not fit on {f.n_nodes} nodes")
    starts: list[int] = []
    for i in range(n):
        r = rows[(i * (len(rows) - 1)) // max(n - 1, 1)] if n > 1 else rows[0]
        r = r[np.argsort(f.xy_m[r, 0])]
        for v in r:
            if int(v) not in starts:
                starts.append(int(v))
                break
        else:
            starts.append(next(v for v in range(f.n_nodes) if v not in starts))
    return starts


class _Tracker:
    """Distances to obstacles and between UGVs, sampled along each step."""

    def __init__(self, f: Field, sc: ResolvedScenario | None, clearance_m: float) -> None:
        self.f, self.sc, self.clear = f, sc, clearance_m
        self.min_obs = np.inf
        self.min_seen = np.inf
        self.min_ugv = np.inf
        self.obs_conflicts = 0
        self.ugv_conflicts = 0

    def step(self, t_s: float, step_s: float, before: Sequence[int],
             after: Sequence[int]) -> None:
        a = self.f.xy_m[list(before)]
        b = self.f.xy_m[list(after)]
        hit_o = hit_u = False
        for s in np.linspace(0.0, 1.0, _SUBSAMPLES):
            pts = a + (b - a) * s
            if self.sc is not None:
                seen = {o.track_id for o in self.sc.obstacles_at(t_s)}
                for o in self.sc.true_obstacles_at(t_s + s * step_s):
                    d = float(np.min(np.hypot(pts[:, 0] - o.x_m, pts[:, 1] - o.y_m)))
                    self.min_obs = min(self.min_obs, d)
                    if o.track_id in seen:
                        self.min_seen = min(self.min_seen, d)
                    hit_o |= d < self.clear - 1e-6
            if len(pts) > 1:
                diff = pts[:, None, :] - pts[None, :, :]
                dd = np.hypot(diff[..., 0], diff[..., 1])
                dd[np.diag_indices(len(pts))] = np.inf
                m = float(dd.min())
                self.min_ugv = min(self.min_ugv, m)
                hit_u |= m < 1e-6
        self.obs_conflicts += hit_o
        self.ugv_conflicts += hit_u


def simulate(f: Field, sc: ResolvedScenario, p: Params, starts: Sequence[int],
             max_steps: int = 1000, stall_steps: int = 30,
             clock: Callable[[], float] | None = None,
             on_step: Callable[[int, StepResult], None] | None = None,
             step_fn: Callable[..., StepResult] | None = None, *,
             coverage: str = "nodes", route_budget_s: float = 2.0,
             route_solution_limit: int | None = None, replan_every: int = 5,
             leave: Mapping[int, int] | None = None, give_up_steps: int = 20) -> SimResult:
    """Run the adaptive planner on a scenario until coverage, a stall or ``max_steps``.

    Parameters
    ----------
    f : Field
    sc : ResolvedScenario
    p : Params
    starts : sequence of int
        Start node of each UGV.
    max_steps, stall_steps : int
        Stop after this many steps, or after this many steps in a row with no move (a
        static scenario stalls at the first step with no move).
    clock : callable, optional
        Wall clock (seconds) to time each planner step; without it the times are 0.
    on_step : callable, optional
        Called with (step, result) after each step (progress display).
    step_fn : callable, optional
        ``step_fn(f, w, phi, state, p[, routes]) -> StepResult`` instead of the fast planner
        (the oracle, in tests; ``routes`` is passed in mode ``complete`` only).
    coverage : str
        ``"nodes"`` (phi-nodes visited) or ``"rows"`` (a long side of every box driven).
    route_budget_s : float
        Mode ``complete``: OR-tools time budget of each route plan.
    route_solution_limit : int, optional
        Mode ``complete``: OR-tools solution limit instead (reproducible runs).
    replan_every : int
        Mode ``complete``: a re-plan the step asks for (``needs_routes``) is made at most
        every this many steps (at once when a UGV leaves). Here the plan is made between
        steps; the gateway makes it in the background while the old plan serves.
    leave : mapping of int to int, optional
        UGV index -> step at which it leaves the fleet (becomes inactive).
    give_up_steps : int
        A node reported blocked in this many steps in all is given up (the step model's
        ``gateway.blocked_timeout_s``): route following stops waiting beside it for a moving
        machine to pass (``FleetState.given_up``). When every node left is given up and
        nothing moves any more, the run ends ``"covered except blocked nodes"``, as the
        gateway's mission does; 0: never.
    """
    if coverage not in COVERAGES:
        raise PlanningError(f"coverage must be one of {COVERAGES}, not {coverage!r}")
    phi = f.phi()
    if sc.hotspots:
        phi = f.with_interests(sc.hotspots).phi()
    todo = phi > 0
    n_boxes = len(f.boxes)
    res = SimResult("adaptive", p.mode, sc.scenario.name, f.name, f.n_nodes)
    res.coverage = coverage
    state = FleetState.start(list(starts), f.n_nodes)
    res.positions.append(list(state.positions))
    planner = FastPlanner(f, p) if step_fn is None else None
    tg = planner.tg if planner is not None else None
    step_s = sc.scenario.step_s
    tracker = _Tracker(f, sc, p.clearance_m)
    dist = np.zeros(len(starts))
    ugv_steps = np.zeros(len(starts), dtype=np.int64)
    mud_cache = MudCache(f, p)
    dynamic = any(r.speed_mps > 0 for r in sc.routes)
    last_detect = max([r.detect_s for r in sc.routes] + list(sc.mud_detect_s) + [0.0])
    leaving = dict(leave or {})
    blocked_steps: dict[int, int] = {}
    idle = 0
    routes: RoutePlan | None = None
    last_plan = -10**9
    res.reason = "max_steps"

    def done(st: FleetState) -> bool:
        if coverage == "rows":
            return len(st.rows_done) >= n_boxes
        return bool(np.all(st.visited[todo]))

    def replan(st: FleetState, w: EdgeWeights, owner: np.ndarray | None) -> RoutePlan:
        t0 = clock() if clock else 0.0
        rp = plan_routes(f, w, st, owner, p, route_budget_s, coverage, phi=phi,
                         solution_limit=route_solution_limit, tg=tg, previous=routes)
        res.plan_time_s.append(round((clock() - t0) if clock else 0.0, 4))
        res.replans += 1
        return rp

    for i in range(max_steps):
        if done(state):
            res.reason = "covered"
            break
        left_now = [k for k, s_ in leaving.items() if s_ == i and state.active[k]]
        if left_now:
            act = tuple(a and k not in left_now for k, a in enumerate(state.active))
            state = replace(state, active=act)
        t_s = i * step_s
        mud = list(f.mud) + sc.mud_at(t_s)
        w = edge_weights(f, sc.obstacles_at(t_s), mud_cache.penalty(mud), p)
        replanned = False
        if p.mode == "complete" and (routes is None or left_now):
            routes, last_plan, replanned = replan(state, w, None), i, True
        t0 = clock() if clock else 0.0
        if planner is not None:
            r = planner.step(w, phi, state, routes=routes)
        else:
            assert step_fn is not None
            r = (step_fn(f, w, phi, state, p) if p.mode != "complete"
                 else step_fn(f, w, phi, state, p, routes=routes))
        res.step_time_s.append(round((clock() - t0) if clock else 0.0, 6))
        if i == 0:
            res.cells = [int(x) for x in r.owner]
        new = state.after(r)
        for k, m in enumerate(r.moves):
            if m is not None:
                e = f.edge_index(state.positions[k], m)
                dist[k] += float(f.length_m[e])
                ugv_steps[k] += 1
        tracker.step(t_s, step_s, state.positions, new.positions)
        res.obstacles.append([[o.track_id, round(o.x_m, 3), round(o.y_m, 3)]
                              for o in sc.true_obstacles_at(t_s)])
        res.H.append(float(r.H))
        res.reasons.append([d.reason for d in r.decisions])
        res.blocked = {int(v): c for v, c in r.blocked.items()}
        if give_up_steps > 0 and res.blocked:
            gone = set(new.given_up)
            for v in res.blocked:
                blocked_steps[v] = blocked_steps.get(v, 0) + 1
                if blocked_steps[v] >= give_up_steps:
                    gone.add(v)
            if len(gone) > len(new.given_up):
                new = replace(new, given_up=frozenset(gone))
        state = new
        res.positions.append(list(state.positions))
        res.steps = i + 1
        if on_step:
            on_step(i, r)
        if (p.mode == "complete" and r.needs_routes and not done(state)
                and i + 1 - last_plan >= replan_every):
            routes, last_plan, replanned = replan(state, w, r.owner), i + 1, True
        moved = any(m is not None for m in r.moves)
        idle = 0 if moved else idle + 1
        if not moved:
            # static: nothing changes any more, unless a new plan is (being) made
            waiting = p.mode == "complete" and (replanned or r.needs_routes) and (
                idle <= replan_every)
            if idle >= stall_steps or (not dynamic and t_s >= last_detect and not waiting):
                left = np.flatnonzero(todo & ~state.visited)
                res.reason = ("covered except blocked nodes" if coverage == "nodes" and
                              left.size and state.given_up.issuperset(left.tolist())
                              else "stalled")
                break
    else:
        if done(state):
            res.reason = "covered"
    if coverage == "rows":
        res.rows_covered = len(state.rows_done)
    _finish(res, state.visited, todo, dist, tracker, ugv_steps,
            None if coverage == "nodes" else len(state.rows_done) / max(n_boxes, 1))
    return res


def _finish(res: SimResult, visited: np.ndarray, todo: np.ndarray, dist: np.ndarray,
            tracker: _Tracker, ugv_steps: np.ndarray | None = None,
            rows_fraction: float | None = None) -> None:
    if rows_fraction is not None:
        res.covered_fraction = round(rows_fraction, 6)
    else:
        res.covered_fraction = round(float(np.mean(visited[todo])) if todo.any() else 1.0, 6)
    res.distance_m = {"total": round(float(dist.sum()), 3),
                      "per_ugv": [round(float(d), 3) for d in dist]}
    if ugv_steps is not None:
        res.ugv_steps = [int(x) for x in ugv_steps]
    res.min_obstacle_distance_m = None if np.isinf(tracker.min_obs) else tracker.min_obs
    res.min_ugv_distance_m = None if np.isinf(tracker.min_ugv) else tracker.min_ugv
    res.min_detected_obstacle_distance_m = (None if np.isinf(tracker.min_seen)
                                            else tracker.min_seen)
    res.obstacle_conflicts = tracker.obs_conflicts
    res.ugv_conflicts = tracker.ugv_conflicts


def _tours(lines: list[list[np.ndarray]], along: np.ndarray, across: np.ndarray,
           starts: Sequence[int], xy: np.ndarray) -> list[list[int]]:
    """Boustrophedon tours: rows split evenly among the UGVs (bands, each to the UGV whose
    start is nearest its first row), swept end to end, each from its end nearer the last
    point; a row may offer alternative lines (a box row's two long sides), the nearer is
    taken."""
    n = len(starts)
    bands = np.array_split(np.arange(len(lines)), n)
    free = list(range(n))
    tours = []

    def key_row(i: int) -> float:
        return float(across[lines[i][0][0]])

    for s in starts:
        sy = float(across[s])
        bi = min(free, key=lambda b: (min(abs(key_row(int(i)) - sy) for i in bands[b])
                                      if len(bands[b]) else 1e18, b))
        free.remove(bi)
        band = [int(i) for i in bands[bi]]
        if band and abs(key_row(band[-1]) - sy) < abs(key_row(band[0]) - sy):
            band = band[::-1]
        tour: list[int] = []
        cur = int(s)
        for ri in band:
            def near(L: np.ndarray, cur: int = cur) -> float:
                return float(min(np.hypot(*(xy[L[0]] - xy[cur])), np.hypot(*(xy[L[-1]] - xy[cur]))))
            line = min(lines[ri], key=near)
            if abs(along[line[-1]] - along[cur]) < abs(along[line[0]] - along[cur]):
                line = line[::-1]
            tour.extend(int(v) for v in line)
            cur = int(line[-1])
        tours.append(tour)
    return tours


def _sweep_lines(f: Field, coverage: str) -> tuple[list[list[np.ndarray]], np.ndarray,
                                                   np.ndarray]:
    """What the lawnmower sweeps: node rows along the row axis (nodes), or per box row its
    two long-side lines (rows); and the along/across coordinates."""
    from planner.swaths import _along_across, axis_rows, box_rows, long_sides

    along, across = _along_across(f)
    if coverage == "nodes":
        return [[r] for r in axis_rows(f)], along, across
    sides = long_sides(f)
    lines = []
    for row in box_rows(f):
        alt = []
        for j in (0, 1):
            # the side of each box on the same side of the row (more across first)
            pts: list[int] = []
            for b in row:
                a_, b_ = sides[b]
                hi_, lo_ = (a_, b_) if across[a_].mean() >= across[b_].mean() else (b_, a_)
                side = hi_ if j == 0 else lo_
                pts += sorted((int(v) for v in side), key=lambda v: along[v])
            alt.append(np.array(pts, dtype=np.int64))
        lines.append(alt)
    return lines, along, across


def lawnmower(f: Field, sc: ResolvedScenario, starts: Sequence[int], clearance_m: float = 1.0,
              max_steps: int = 100_000, coverage: str = "nodes") -> SimResult:
    """The boustrophedon baseline: rows split evenly among the UGVs and swept, ignoring
    obstacles, one edge per step, reported like :func:`simulate`.

    ``coverage = "nodes"`` sweeps every node row; ``"rows"`` one long side of every box
    row (the nearer one), rows along the field's row axis (also on turned fields)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    from planner.swaths import swath_box

    A = sp.csr_matrix((f.length_m, (f.src, f.dst)), shape=(f.n_nodes, f.n_nodes))
    lines, along, across = _sweep_lines(f, coverage)
    routes: list[list[int]] = []
    for s, tour in zip(starts, _tours(lines, along, across, starts, f.xy_m), strict=True):
        route = [int(s)]
        for wp in tour:
            if wp == route[-1]:
                continue
            if f.edge_index(route[-1], wp) >= 0:
                route.append(wp)
                continue
            _, pred = dijkstra(A, indices=route[-1], return_predecessors=True)
            seg = [wp]
            while seg[-1] != route[-1]:
                seg.append(int(pred[seg[-1]]))
            route.extend(reversed(seg[:-1]))
        routes.append(route)
    phi = f.phi()
    todo = phi > 0
    sbox = swath_box(f)
    rows_done: set[int] = set()
    res = SimResult("lawnmower", "lawnmower", sc.scenario.name, f.name, f.n_nodes)
    res.coverage = coverage
    tracker = _Tracker(f, sc, clearance_m)
    visited = np.zeros(f.n_nodes, dtype=bool)
    visited[list(starts)] = True
    pos = [r[0] for r in routes]
    res.positions.append(list(pos))
    dist = np.zeros(len(starts))
    ugv_steps = np.zeros(len(starts), dtype=np.int64)
    step_s = sc.scenario.step_s
    steps = max(len(r) for r in routes) - 1
    for i in range(min(steps, max_steps)):
        t_s = i * step_s
        new = [r[min(i + 1, len(r) - 1)] for r in routes]
        for k in range(len(pos)):
            if new[k] != pos[k]:
                e = f.edge_index(pos[k], new[k])
                dist[k] += float(f.length_m[e])
                ugv_steps[k] += 1
                visited[new[k]] = True
                if sbox[e] >= 0:
                    rows_done.add(int(sbox[e]))
        tracker.step(t_s, step_s, pos, new)
        res.obstacles.append([[o.track_id, round(o.x_m, 3), round(o.y_m, 3)]
                              for o in sc.true_obstacles_at(t_s)])
        pos = new
        res.positions.append(list(pos))
        res.step_time_s.append(0.0)
        res.steps = i + 1
    if coverage == "rows":
        res.rows_covered = len(rows_done)
        ok = len(rows_done) >= len(f.boxes)
    else:
        ok = bool(np.all(visited[todo]))
    res.reason = "covered" if ok else "max_steps"
    _finish(res, visited, todo, dist, tracker, ugv_steps,
            None if coverage == "nodes" else len(rows_done) / max(len(f.boxes), 1))
    return res
