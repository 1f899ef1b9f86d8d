"""What a planning step needs and gives back, and the one function that solves it.

The core (:mod:`gateway.core.mission`) builds a :class:`PlanJob` from its state on the
event loop: a snapshot, nothing shared. :func:`solve` runs it; the planner worker process
(:mod:`gateway.runtime.planner_worker`), ``fieldgw replay --check`` and the unit tests all
call it through a :class:`Solver`, so the three cannot drift apart. The
:class:`PlanOutcome` holds only what the core needs (no per-node arrays), so it crosses a
process boundary cheaply.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from planner.fast import FastPlanner
from planner.field import Field
from planner.fleet import FleetState, Reason, StepResult
from planner.model import Interest, MudPatch, Obstacle, Params
from planner.safety import machinery_ways, standoff, turn_back
from planner.weights import EdgeWeights, MudCache, edge_weights

__all__ = ["StepInputs", "PlanJob", "PlanOutcome", "RouteJob", "Solver", "solve", "run_step",
           "phi_for"]


@dataclass(frozen=True)
class StepInputs:
    """Everything a planning step depends on (recorded, so replay can re-run it)."""

    obstacles: tuple[Obstacle, ...]
    mud: tuple[MudPatch, ...]
    hotspots: tuple[Interest, ...]
    positions: tuple[int, ...]
    active: tuple[bool, ...]
    visited: tuple[int, ...]
    goals: tuple[int | None, ...]
    crossing: tuple[tuple[int, int] | None, ...]
    plan: tuple[int, ...]
    rows_done: tuple[int, ...] = ()     # coverage "rows": boxes whose long side was driven
    #: per UGV, the nodes it refused to drive to (sorted; ``FleetState.refused``); () if none
    refused: tuple[tuple[int, ...], ...] = ()
    #: nodes given up, blocked past ``gateway.blocked_timeout_s`` (``FleetState.given_up``)
    given_up: tuple[int, ...] = ()

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "obstacles": [[o.track_id, o.x_m, o.y_m, o.vx_mps, o.vy_mps] for o in self.obstacles],
            "mud": [{"id": m.patch_id, "severity": m.severity, "polygon_m": m.polygon_m}
                    for m in self.mud],
            "hotspots": [{"center_m": h.polygon_m[0], "radius_m": h.radius_m, "weight": h.weight}
                         for h in self.hotspots],
            "positions": list(self.positions), "active": list(self.active),
            "visited": list(self.visited), "goals": list(self.goals),
            "crossing": [list(c) if c else None for c in self.crossing], "plan": list(self.plan),
        }
        if self.rows_done:                  # absent in node coverage (older records alike)
            d["rows_done"] = list(self.rows_done)
        if any(self.refused):               # absent without refusals (older records alike)
            d["refused"] = [list(r) for r in self.refused]
        if self.given_up:                   # absent when none (older records alike)
            d["given_up"] = list(self.given_up)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> StepInputs:
        return cls(
            tuple(Obstacle(int(o[0]), *map(float, o[1:5])) for o in d["obstacles"]),
            tuple(MudPatch(int(m["id"]), tuple(tuple(p) for p in m["polygon_m"]),
                           float(m["severity"])) for m in d["mud"]),
            tuple(Interest((tuple(h["center_m"]),), float(h["weight"]), float(h["radius_m"]))
                  for h in d.get("hotspots", [])),
            tuple(d["positions"]), tuple(bool(a) for a in d["active"]), tuple(d["visited"]),
            tuple(d["goals"]), tuple(tuple(c) if c else None for c in d["crossing"]),
            tuple(d["plan"]), tuple(int(b) for b in d.get("rows_done", ())),
            tuple(tuple(int(v) for v in r) for r in d.get("refused", ())),
            tuple(int(v) for v in d.get("given_up", ())))


@dataclass(frozen=True)
class PlanJob:
    """One planning request.

    Attributes
    ----------
    job : int
        Its number (the core matches the answer to it).
    inputs : StepInputs
        The snapshot; ``inputs.plan`` are the UGVs ready to move.
    held : tuple of int
        UGVs held by the lost UAV link (near a ghost): planned only if they stand on a
        danger node of this moment's weights (they evade), else left alone.
    transit : tuple of (ugv, u, v, done_m)
        UGVs driving edge u -> v, ``done_m`` metres along it: checked for turning back.
    turn_back_s : float
        Seconds a UGV needs to turn round.
    routes : object, optional
        The current ``planner.routes.RoutePlan`` (mode "complete"), else None.
    routes_job : int
        The route job that plan came from (its record on ``/planner/routes``), 0: none.
    standoff_m : float
        How far a UGV told to hold beside the machinery stands back from its node
        (``gateway.hold_standoff_m``; :func:`planner.safety.standoff`), 0: on the node.
    """

    job: int
    inputs: StepInputs
    held: tuple[int, ...] = ()
    transit: tuple[tuple[int, int, int, float], ...] = ()
    turn_back_s: float = 0.0
    routes: Any = None
    routes_job: int = 0
    standoff_m: float = 0.0


@dataclass(frozen=True)
class PlanOutcome:
    """What came of a :class:`PlanJob` (``stepped`` False: nobody was planned, only the
    UGVs in transit were checked). ``plan``: the UGVs planned (the job's, plus held ones
    that evade); the job's inputs with this plan are what the step ran on."""

    job: int
    plan: tuple[int, ...]
    stepped: bool
    moves: tuple[int | None, ...]
    decisions: tuple[tuple[int, int | None, str], ...]
    goals: tuple[int | None, ...]
    H: float
    H_after: float
    cells: tuple[int, ...]
    weights_key: bytes
    send_back: tuple[int, ...]
    blocked: tuple[tuple[int, str], ...] = ()
    needs_routes: bool = False
    decision_time_s: float = 0.0
    weights_time_s: float = 0.0     # of decision_time_s: the weights (the rest: the step)
    cpu_time_s: float = 0.0         # the CPU time of the solve (thread time); less than
    #                                 decision_time_s when the process waited for a core
    #: (ugv, x_m, y_m): where a UGV told to hold stands back from its node, away from the
    #: machinery (:func:`planner.safety.standoff`); the others hold on their node
    standoff: tuple[tuple[int, float, float], ...] = ()


@dataclass(frozen=True)
class RouteJob:
    """One route request (mode "complete"): the inputs of ``planner.routes.plan_routes``."""

    job: int
    inputs: StepInputs
    owner: tuple[int, ...]
    budget_s: float
    coverage: str = "nodes"
    #: the plan being followed (``RoutePlan.to_json()``), "" if none: the planner keeps
    #: what is left of it when the new plan is no cheaper (``plan_routes(previous=...)``)
    previous: str = ""


def phi_for(f: Field, hotspots: Sequence[Interest]) -> np.ndarray:
    """phi from the field's interest areas, plus hotspots from the UAV if any."""
    if not hotspots:
        return f.phi()
    return f.with_interests(tuple(f.interests) + tuple(hotspots)).phi()


def _state(f: Field, inp: StepInputs) -> FleetState:
    visited = np.zeros(f.n_nodes, dtype=bool)
    visited[list(inp.visited)] = True
    return FleetState(inp.positions, visited, inp.active, inp.goals, inp.crossing,
                      frozenset(inp.rows_done), tuple(frozenset(r) for r in inp.refused),
                      frozenset(inp.given_up))


def run_step(planner: FastPlanner, f: Field, p: Params, inp: StepInputs,
             mud_cache: MudCache | None = None, routes: Any = None
             ) -> tuple[StepResult, EdgeWeights]:
    """One planning step from its recorded inputs (``--planner-only`` replay uses this)."""
    cache = mud_cache if mud_cache is not None else MudCache(f, p)
    w = edge_weights(f, inp.obstacles, cache.penalty(list(f.mud) + list(inp.mud)), p)
    return _step(planner, f, w, inp, routes), w


def _step(planner: FastPlanner, f: Field, w: EdgeWeights, inp: StepInputs,
          routes: Any) -> StepResult:
    return planner.step(w, phi_for(f, inp.hotspots), _state(f, inp), plan=list(inp.plan),
                        routes=routes)


class Solver:
    """A field's planner, built once (the worker holds one, replay and tests too)."""

    def __init__(self, f: Field, p: Params) -> None:
        self.f, self.p = f, p
        self.planner = FastPlanner(f, p)
        self.mud_cache = MudCache(f, p)
        self._last: tuple[tuple[Obstacle, ...], tuple[MudPatch, ...], EdgeWeights] | None = None

    def weights(self, inp: StepInputs) -> EdgeWeights:
        """This moment's weights; the last ones again when obstacles and mud are unchanged
        (standing machinery, a periodic re-plan), as they would be recomputed equal."""
        last = self._last
        if last is not None and last[0] == inp.obstacles and last[1] == inp.mud:
            return last[2]
        w = edge_weights(self.f, inp.obstacles,
                         self.mud_cache.penalty(list(self.f.mud) + list(inp.mud)), self.p)
        self._last = (inp.obstacles, inp.mud, w)
        return w

    def solve(self, job: PlanJob) -> PlanOutcome:
        """Run one job (see :func:`solve`)."""
        return solve(self, job)

    def forget(self) -> None:
        """After a solve was interrupted (the worker cancels a job a newer one replaced):
        drop what the planner keeps between steps, which may be half updated. Its answers
        never depend on these caches, only its work does (``planner.fast``), so the next
        answers are the same as those of a solver that never ran the interrupted job."""
        pl: Any = self.planner
        pl._key = None                 # the weights' CSR data: rebuilt at the next step
        pl._J.clear()                  # the cost-to-go entries
        pl._route_key = None           # the route mask
        pl._route_ref = None
        self._last = None


def solve(s: Solver, job: PlanJob) -> PlanOutcome:
    """The weights of this moment, the UGVs to plan (the ready ones, plus held ones standing
    in danger), one planner step if any, and who in transit turns back.

    The decision time measured is that of the weights and the step together.
    """
    f, p = s.f, s.p
    t0 = time.perf_counter()
    c0 = time.thread_time()
    inp = job.inputs
    w = s.weights(inp)
    tw = time.perf_counter() - t0
    plan = set(inp.plan)
    plan.update(k for k in job.held if w.danger[inp.positions[k]])
    if plan != set(inp.plan):
        inp = replace(inp, plan=tuple(sorted(plan)))
    n = len(inp.positions)
    res: StepResult | None = None
    if inp.plan:
        res = _step(s.planner, f, w, inp, job.routes)
    dt = time.perf_counter() - t0
    back = tuple(k for k, u, v, done in job.transit
                 if turn_back(f, w, u, v, done, p, job.turn_back_s))
    cpu = time.thread_time() - c0
    if res is None:
        return PlanOutcome(job.job, inp.plan, False, (None,) * n, (), inp.goals, float("nan"),
                           float("nan"), (), w.key, back, decision_time_s=dt,
                           weights_time_s=tw, cpu_time_s=cpu)
    cells = tuple(int(c) for c in np.bincount(res.owner[res.owner >= 0], minlength=n)[:n]) \
        if res.owner.size else (0,) * n
    stand: list[tuple[int, float, float]] = []
    holds = [d for d in res.decisions if d.move is None and d.reason != Reason.IDLE]
    if job.standoff_m > 0 and holds and inp.obstacles:
        ways = machinery_ways(f, w, np.array([(o.x_m, o.y_m) for o in inp.obstacles]))
        for d in holds:
            pt = standoff(f, w, ways, int(inp.positions[d.ugv]), p.clearance_m, job.standoff_m)
            if pt is not None:
                stand.append((int(d.ugv), pt[0], pt[1]))
    return PlanOutcome(
        job.job, inp.plan, True, tuple(res.moves),
        tuple((d.ugv, d.move, str(d.reason)) for d in res.decisions), tuple(res.goals),
        float(res.H), float(res.H_after), cells, w.key, back,
        tuple(sorted((int(k), str(v)) for k, v in res.blocked.items())),
        res.needs_routes, dt, tw, cpu, tuple(stand))
