"""Everything the mission core is told, as plain frozen data (msgspec Structs, tagged).

Each input reaches :meth:`gateway.core.mission.Mission.handle` as one of these with the time
it happened (``now_ns``, the gateway's clock). The runner records every input except the
MAVLink datagrams (already on ``/mavlink/in``) on ``/gateway/events`` as an
:class:`EventRecord`, so that ``fieldgw replay --check`` can feed the same inputs, in the same
order and at the same times, through the same core (docs/mission-core.md, "Whole-gateway replay").
"""

from __future__ import annotations

from typing import Any

import msgspec

from adapters.zenoh_payloads import UgvState

__all__ = ["MavlinkIn", "StateIn", "Joined", "Left", "Tick", "PlanDone", "RoutesDone",
           "FieldRebuilt",
           "Resumed", "WorkerDied", "RecordingFailed", "Stop", "Event", "RecordedEvent", "EventRecord",
           "record_of", "encode_record", "decode_record"]


class MavlinkIn(msgspec.Struct, frozen=True, tag=True):
    """Bytes from the UAV link: one UDP datagram, or a chunk of a serial/TCP stream (the
    core decodes them with its :class:`adapters.mavlink_codec.MavlinkDecoder`)."""

    data: bytes


class StateIn(msgspec.Struct, frozen=True, tag=True):
    """A UGV state accepted by the UGV link (``state.ugv`` names the UGV)."""

    state: UgvState


class Joined(msgspec.Struct, frozen=True, tag=True):
    """A UGV's liveliness token appeared."""

    ugv: str


class Left(msgspec.Struct, frozen=True, tag=True):
    """A UGV's liveliness token dropped (lease expired, process gone)."""

    ugv: str


class Tick(msgspec.Struct, frozen=True, tag=True):
    """The runner's timer (every ``gateway.replan_period_s``): expiry, link timeout, the
    periodic re-plan, progress, the duration limit."""


class PlanDone(msgspec.Struct, frozen=True, tag=True):
    """The planner worker finished job ``job``.

    ``outcome`` is the :class:`gateway.core.planning.PlanOutcome` (a pickled-through
    object, never recorded: replay re-computes it and compares); ``decision_time_s`` is the
    worker's measured step time (recorded, so replay writes the same ``/planner/step``).
    """

    job: int
    decision_time_s: float
    outcome: Any = None


class RoutesDone(msgspec.Struct, frozen=True, tag=True):
    """The route worker finished route job ``job``: ``routes`` is ``RoutePlan.to_json()``
    (None: it failed, ``error`` says why). Recorded in full on ``/planner/routes``."""

    job: int
    routes: Any = None
    error: str = ""


class Resumed(msgspec.Struct, frozen=True, tag=True):
    """``run --resume``: the nodes the earlier run visited, where its UGVs were last and
    (coverage "rows") the boxes whose long side it drove (absent in older recordings)."""

    source: str
    visited: tuple[int, ...]
    positions: dict[str, int]
    rows_done: tuple[int, ...] = ()


class WorkerDied(msgspec.Struct, frozen=True, tag=True):
    """The planner worker process exited (``what``: which worker, ``detail``: exit code)."""

    what: str
    detail: str


class RecordingFailed(msgspec.Struct, frozen=True, tag=True):
    """The recorder's first failed write or flush (disk full)."""

    error: str


class FieldRebuilt(msgspec.Struct, frozen=True, tag=True):
    """The survey rebuilt the field from rows that came after the start (``geojson``: the
    new field, RFC 7946 text; ``version``: the survey's field version), docs/field-file.md.
    Recorded whole, so replay swaps in exactly the same graph."""

    geojson: str
    version: int


class Stop(msgspec.Struct, frozen=True, tag=True):
    """The operator asked to stop (SIGINT / SIGTERM)."""

    reason: str = "stopped by operator"


Event = MavlinkIn | StateIn | Joined | Left | Tick | PlanDone | RoutesDone | Resumed | \
    WorkerDied | RecordingFailed | Stop | FieldRebuilt
RecordedEvent = StateIn | Joined | Left | Tick | PlanDone | RoutesDone | Resumed | \
    WorkerDied | RecordingFailed | Stop | FieldRebuilt


class EventRecord(msgspec.Struct, frozen=True):
    """One ``/gateway/events`` message.

    Attributes
    ----------
    seq : int
        The input's place among every input handled (datagrams included, counted from 0):
        the datagrams of ``/mavlink/in`` fill the numbers no record holds, in their order.
    now_ns : int
        The time the core was given.
    event : RecordedEvent
    """

    seq: int
    now_ns: int
    event: RecordedEvent


_enc = msgspec.json.Encoder()
_dec = msgspec.json.Decoder(EventRecord)


def record_of(seq: int, now_ns: int, ev: RecordedEvent) -> EventRecord:
    """The ``/gateway/events`` record of one input (a :class:`PlanDone` without its
    outcome, a :class:`RoutesDone` without its routes: they are on ``/planner/routes``)."""
    if isinstance(ev, PlanDone) and ev.outcome is not None:
        ev = PlanDone(ev.job, ev.decision_time_s)
    elif isinstance(ev, RoutesDone) and ev.routes is not None:
        ev = RoutesDone(ev.job, None, ev.error)
    return EventRecord(seq, now_ns, ev)


def encode_record(seq: int, now_ns: int, ev: RecordedEvent) -> bytes:
    """The ``/gateway/events`` payload of one input (see :func:`record_of`)."""
    return _enc.encode(record_of(seq, now_ns, ev))


def decode_record(payload: bytes) -> EventRecord:
    """Parse one ``/gateway/events`` payload.

    Raises
    ------
    msgspec.DecodeError, msgspec.ValidationError
        Not an :class:`EventRecord`.
    """
    return _dec.decode(payload)
