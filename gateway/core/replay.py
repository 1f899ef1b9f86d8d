"""Whole-gateway replay: the recorded inputs through the same core, every output compared.

``fieldgw replay --check`` reads a recording (gateway/cli/replay.py) and hands this module
plain data: the inputs in the order the gateway handled them (datagrams of ``/mavlink/in``
and the :class:`~gateway.core.events.EventRecord` of ``/gateway/events``, merged by their
place in the input order), the recorded route plans of ``/planner/routes``, and the outputs
to compare: every waypoint of ``/zenoh/out/.../waypoint`` and every ``/planner/step``.

The core is fed with the recorded clock. Its plan requests are solved here, in process, with
:func:`gateway.core.planning.solve` (the planner worker's code) and answered at the recorded
completion time with the recorded decision time; route requests are answered with the
recorded route plans (OR-tools is time-budgeted, so it is not re-run), each checked first
against the field and the replayed request (:func:`check_route_plan`). Each waypoint must be
byte-identical to the recorded one, each step record too; the first difference stops the
check, naming the message and the field. :meth:`ReplayReport.checked` says in words what was
solved again and what was taken from the recording.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from adapters.topics import TOPIC_PLANNER_ROUTES, TOPIC_PLANNER_STEP, ugv_waypoint_topic
from adapters.zenoh_payloads import encode_waypoint

from .actions import FieldChanged, Finish, Record, RequestPlan, RequestRoutes, SendWaypoint
from .events import EventRecord, MavlinkIn, PlanDone, RoutesDone
from .mission import Mission
from .planning import PlanJob, RouteJob, Solver

__all__ = ["Recorded", "Divergence", "ReplayReport", "replay", "merge_inputs",
           "check_route_plan"]

_json = msgspec.json.Encoder()
_any = msgspec.json.Decoder()


@dataclass(frozen=True)
class Recorded:
    """One recorded output: its channel, its index on that channel, its log time, bytes."""

    topic: str
    index: int
    t_ns: int
    data: bytes


@dataclass(frozen=True)
class Divergence:
    """The first output that differs: which message, which field, both values."""

    message: str
    field: str
    recorded: Any
    replayed: Any

    def describe(self) -> str:
        return (f"{self.message} differs in {self.field}: recorded {_short(self.recorded)}, "
                f"replayed {_short(self.replayed)}")


@dataclass
class ReplayReport:
    """What a replay checked."""

    inputs: int = 0
    datagrams: int = 0
    waypoints: int = 0
    steps: int = 0
    plans_solved: int = 0
    routes_checked: int = 0
    divergence: Divergence | None = None
    unmatched: list[str] = field(default_factory=list)   # outputs one side has, not the other
    finished: str = ""

    def checked(self) -> str:
        """What was re-computed and what was taken from the recording, in words."""
        return (f"{self.plans_solved} plan jobs solved again; {self.routes_checked} route "
                "plans taken from the recording and checked against the field and the "
                "replayed route requests (not solved again)")


def _short(v: Any, n: int = 120) -> str:
    text = repr(v)
    return text if len(text) <= n else text[: n - 3] + "..."


def merge_inputs(datagrams: Iterable[tuple[int, bytes]], events: Iterable[EventRecord]
                 ) -> Iterator[tuple[int, Any]]:
    """``(now_ns, event)`` in the order the gateway handled them: an event record holds its
    place (``seq``) among all inputs, the datagrams fill the other places in their order."""
    evs = sorted(events, key=lambda r: r.seq)
    dg = iter(datagrams)
    seq = 0
    for r in evs:
        while seq < r.seq:
            nxt = next(dg, None)
            if nxt is None:
                break
            yield nxt[0], MavlinkIn(nxt[1])
            seq += 1
        yield r.now_ns, r.event
        seq = r.seq + 1
    for t, data in dg:
        yield t, MavlinkIn(data)


def _first_diff(a: Any, b: Any, path: tuple[str, ...] = ()) -> tuple[str, Any, Any] | None:
    """The first field where two decoded JSON values differ: (dotted path, a, b)."""
    def name(p: tuple[str, ...]) -> str:
        return ".".join(p).replace(".[", "[") or "(value)"

    if isinstance(a, dict) and isinstance(b, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if k not in a or k not in b:
                return name((*path, str(k))), a.get(k, "<missing>"), b.get(k, "<missing>")
            d = _first_diff(a[k], b[k], (*path, str(k)))
            if d is not None:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            d = _first_diff(x, y, (*path, f"[{i}]"))
            if d is not None:
                return d
        if len(a) != len(b):
            return name(path) + " (length)", len(a), len(b)
        return None
    return None if a == b else (name(path), a, b)


def _compare(message: str, recorded: bytes, replayed: bytes) -> Divergence | None:
    if recorded == replayed:
        return None
    try:
        a, b = _any.decode(recorded), _any.decode(replayed)
    except (msgspec.DecodeError, RecursionError):
        return Divergence(message, "(payload)", recorded[:80], replayed[:80])
    d = _first_diff(a, b)
    if d is None:           # same values, other bytes (key order, float text)
        return Divergence(message, "(encoding)", recorded[:80], replayed[:80])
    return Divergence(message, d[0], d[1], d[2])


_ROUTE_COST_TOL_M = 1e-3        # the recorded costs are rounded to 0.1 mm
_ROUTE_COST_WORK = 20_000_000   # sources x nodes above which the cost bound is straight-line


def check_route_plan(routes_json: Any, job: RouteJob, solver: Solver) -> str:
    """What is wrong with a recorded route plan as the answer to the replayed ``job``
    ("" when nothing is), without solving it again (OR-tools is time-budgeted: its answer
    is not reproducible, so replay takes the recorded plan and checks it instead):

    - it parses (``RoutePlan.from_json``) and fits the field (``check_plan``: a route per
      UGV, every node on the field, every rows swath an edge);
    - it was planned from the request's state: the same coverage, starts and active UGVs,
      and no route for an inactive UGV;
    - every route's recorded cost is no less than the metres of shortest paths through its
      nodes under the request's weights (recomputed from the graph: the cost is J, metres
      plus turns under those weights, so it cannot be less). On a large field, where those
      shortest paths would cost more than the check saves, the bound is the straight-line
      metres between the route's nodes (every edge is at least as long).
    """
    from planner.errors import PlanningError
    from planner.routes import RoutePlan, check_plan, route_cost

    f = solver.f
    inp = job.inputs
    try:
        plan = RoutePlan.from_json(routes_json)
        check_plan(plan, f, len(inp.positions))
    except (PlanningError, TypeError) as e:
        return str(e)
    if plan.coverage != job.coverage:
        return f"coverage {plan.coverage!r}, the request's is {job.coverage!r}"
    if plan.starts != inp.positions:
        return f"planned from nodes {list(plan.starts)}, the UGVs were at {list(inp.positions)}"
    if plan.active != inp.active:
        return f"active UGVs {list(plan.active)}, the request's {list(inp.active)}"
    for k, r in enumerate(plan.routes):
        if r and not inp.active[k]:
            return f"a route for UGV {k}, which was not active"
    if plan.cost_m and any(plan.routes):
        w = solver.weights(inp)
        for k, r in enumerate(plan.routes):
            if not r:
                continue
            pts = [inp.positions[k], *r]
            if len(set(pts)) * f.n_nodes <= _ROUTE_COST_WORK:
                low = route_cost(f, w.c, inp.positions[k], r)
            else:
                xy = f.xy_m[np.asarray(pts, dtype=np.int64)]
                low = float(np.hypot(*np.diff(xy, axis=0).T).sum())
            if plan.cost_m[k] < low - _ROUTE_COST_TOL_M - 1e-9 * low:
                return (f"route {k} costs {plan.cost_m[k]:.4f} m as recorded, less than the "
                        f"{low:.4f} m of its shortest paths on the graph")
    return ""


def replay(mission: Mission, solver: Solver, inputs: Iterable[tuple[int, Any]],
           waypoints: dict[str, list[Recorded]], steps: list[Recorded],
           routes: dict[int, tuple[Any, str]], field_id: str) -> ReplayReport:
    """Feed ``inputs`` through ``mission`` and compare its outputs (see module docstring).

    Parameters
    ----------
    mission : Mission
        A fresh core built from the recording's config and field.
    solver : Solver
        Solves the core's plan requests.
    inputs : iterable of (now_ns, event)
        :func:`merge_inputs` of the recording.
    waypoints : dict of ugv to list of Recorded
        The recorded waypoints per UGV, in order.
    steps : list of Recorded
        The recorded ``/planner/step`` messages, in order.
    routes : dict of job to (routes JSON, error)
        The recorded route plans.
    field_id : str
        For the names of the waypoint channels in the report.
    """
    rep = ReplayReport()
    jobs: dict[int, tuple[PlanJob, Solver]] = {}      # each job solved on its own field
    route_jobs: dict[int, tuple[RouteJob, Solver]] = {}
    wp_left = {u: deque(v) for u, v in waypoints.items()}
    st_left = deque(steps)
    for now_ns, ev in inputs:
        rep.inputs += 1
        if isinstance(ev, MavlinkIn):
            rep.datagrams += 1
        elif isinstance(ev, PlanDone):
            got_job = jobs.pop(ev.job, None)
            if got_job is None:
                rep.divergence = Divergence(
                    f"/gateway/events plan completion of job {ev.job}", "job",
                    "a job the gateway asked for", "no such request in the replay")
                return rep
            job, job_solver = got_job
            out = job_solver.solve(job)
            rep.plans_solved += 1
            ev = PlanDone(ev.job, ev.decision_time_s, out)
        elif isinstance(ev, RoutesDone):
            got = routes.get(ev.job)
            ev = RoutesDone(ev.job, got[0] if got else None,
                            got[1] if got else ev.error or "route plan not recorded")
            asked = route_jobs.pop(ev.job, None)
            if ev.routes is not None and asked is not None:   # else the core drops it
                why = check_route_plan(ev.routes, asked[0], asked[1])
                if why:
                    rep.divergence = Divergence(
                        f"{TOPIC_PLANNER_ROUTES} route plan of job {ev.job}", "routes",
                        "a plan that answers the replayed request", why)
                    return rep
                rep.routes_checked += 1
        for a in mission.handle(ev, now_ns):
            if isinstance(a, RequestPlan):
                jobs[a.job.job] = (a.job, solver)
            elif isinstance(a, RequestRoutes):
                route_jobs[a.job.job] = (a.job, solver)
            elif isinstance(a, FieldChanged):      # a survey rebuilt the field
                solver = Solver(a.field, solver.p)
            elif isinstance(a, SendWaypoint):
                q = wp_left.get(a.ugv)
                mine = encode_waypoint(a.wp)
                topic = ugv_waypoint_topic(field_id, a.ugv)
                if not q:
                    rep.unmatched.append(f"{topic}: waypoint seq {a.wp.seq} replayed, not "
                                         "recorded")
                    continue
                r = q.popleft()
                d = _compare(f"{topic} record {r.index} (seq {a.wp.seq})", r.data, mine)
                rep.waypoints += 1
                if d is not None:
                    rep.divergence = d
                    return rep
            elif isinstance(a, Record) and a.topic == TOPIC_PLANNER_STEP:
                mine = _json.encode(a.payload)
                if not st_left:
                    rep.unmatched.append(f"{TOPIC_PLANNER_STEP}: step {a.payload.get('step')} "
                                         "replayed, not recorded")
                    continue
                r = st_left.popleft()
                d = _compare(f"{TOPIC_PLANNER_STEP} record {r.index} (step "
                             f"{a.payload.get('step')})", r.data, mine)
                rep.steps += 1
                if d is not None:
                    rep.divergence = d
                    return rep
            elif isinstance(a, Finish):
                rep.finished = a.reason
    for u, q in wp_left.items():
        if q:
            rep.unmatched.append(f"{ugv_waypoint_topic(field_id, u)}: {len(q)} recorded "
                                 f"waypoint(s) from seq {_any.decode(q[0].data).get('seq')} "
                                 "not replayed")
    if st_left:
        rep.unmatched.append(f"{TOPIC_PLANNER_STEP}: {len(st_left)} recorded step(s) from "
                             f"record {st_left[0].index} not replayed")
    return rep
