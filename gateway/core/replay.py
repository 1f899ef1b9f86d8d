"""Whole-gateway replay: the recorded inputs through the same core, every output compared.

``fieldgw replay --check`` reads a recording (gateway/cli/replay.py) and hands this module
plain data: the inputs in the order the gateway handled them (datagrams of ``/mavlink/in``
and the :class:`~gateway.core.events.EventRecord` of ``/gateway/events``, merged by their
place in the input order), the recorded route plans of ``/planner/routes``, and the outputs
to compare: every waypoint of ``/zenoh/out/.../waypoint`` and every ``/planner/step``.

The core is fed with the recorded clock. Its plan requests are solved here, in process, with
:func:`gateway.core.planning.solve` (the planner worker's code) and answered at the recorded
completion time with the recorded decision time; route requests are answered with the
recorded route plans (OR-tools is time-budgeted, so it is not re-run). Each waypoint must be
byte-identical to the recorded one, each step record too; the first difference stops the
check, naming the message and the field.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import msgspec

from adapters.topics import TOPIC_PLANNER_STEP, ugv_waypoint_topic
from adapters.zenoh_payloads import encode_waypoint

from .actions import FieldChanged, Finish, Record, RequestPlan, SendWaypoint
from .events import EventRecord, MavlinkIn, PlanDone, RoutesDone
from .mission import Mission
from .planning import PlanJob, Solver

__all__ = ["Recorded", "Divergence", "ReplayReport", "replay", "merge_inputs"]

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
    divergence: Divergence | None = None
    unmatched: list[str] = field(default_factory=list)   # outputs one side has, not the other
    finished: str = ""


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
        for a in mission.handle(ev, now_ns):
            if isinstance(a, RequestPlan):
                jobs[a.job.job] = (a.job, solver)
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
