"""Everything the mission core asks the runner to do, as plain frozen data.

:meth:`gateway.core.mission.Mission.handle` returns a list of these; the runner
(:mod:`gateway.runtime.runner`) carries them out in order and decides nothing itself;
``fieldgw replay --check`` compares the :class:`SendWaypoint` and the ``/planner/step``
:class:`Record` actions with the recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from adapters.zenoh_payloads import Plan, Waypoint

__all__ = ["SendWaypoint", "PublishPlan", "Record", "RecordVizUgv", "RecordVizObstacles",
           "Log", "RequestPlan", "RequestRoutes", "RestartWorker", "Finish", "FieldChanged",
           "Action"]


@dataclass(frozen=True)
class SendWaypoint:
    """Publish ``wp`` on ``fieldgw/<field>/ugv/<ugv>/waypoint``."""

    ugv: str
    wp: Waypoint


@dataclass(frozen=True)
class PublishPlan:
    """Publish a planning step on ``fieldgw/<field>/plan`` (display only, best effort)."""

    plan: Plan


@dataclass(frozen=True)
class Record:
    """Write ``payload`` (a msgspec Struct or a JSON-able dict) on MCAP channel ``topic``."""

    topic: str
    payload: Any
    t_ns: int


@dataclass(frozen=True)
class RecordVizUgv:
    """A UGV position for Foxglove (``/viz/ugv/<ugv>``, and the live view)."""

    ugv: str
    lat: float
    lon: float
    heading_deg: float | None
    t_ns: int


@dataclass(frozen=True)
class RecordVizObstacles:
    """The machinery as GeoJSON for Foxglove (``/viz/obstacles``, and the live view)."""

    geojson: dict[str, Any]
    t_ns: int


@dataclass(frozen=True)
class Log:
    """A log line (``level``: a :mod:`logging` level number)."""

    level: int
    text: str


@dataclass(frozen=True)
class RequestPlan:
    """Solve ``job`` (a :class:`gateway.core.planning.PlanJob`) in the planner worker and
    hand back a :class:`gateway.core.events.PlanDone`."""

    job: Any


@dataclass(frozen=True)
class RequestRoutes:
    """Compute routes for ``job`` (a :class:`gateway.core.planning.RouteJob`) in the
    background and hand back a :class:`gateway.core.events.RoutesDone`."""

    job: Any


@dataclass(frozen=True)
class FieldChanged:
    """The mission now runs on ``field`` (a survey rebuilt it, see
    :func:`gateway.core.survey.apply_field`): re-create the planner on it, show it."""

    field: Any
    lost_visited: int = 0
    relocated: tuple[str, ...] = ()


@dataclass(frozen=True)
class RestartWorker:
    """A planner process died: start a new one (``what``: ``"planner worker"`` or ``"route
    worker"``); the job it had is asked for again by the core."""

    what: str


@dataclass(frozen=True)
class Finish:
    """The mission is over: stop, close, print ``RESULT`` and exit with ``exit_code``.

    ``result`` is the core's part of the RESULT line (coverage, distance, steps, clearance,
    blocked nodes); ``error`` is set when a fault ended it.
    """

    reason: str
    exit_code: int
    result: dict[str, Any]
    error: str = ""


Action = (SendWaypoint | PublishPlan | Record | RecordVizUgv | RecordVizObstacles | Log
          | RequestPlan | RequestRoutes | RestartWorker | Finish | FieldChanged)
