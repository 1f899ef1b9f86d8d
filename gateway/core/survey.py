"""The survey phase of a mission whose field comes from the UAV (``mission.rows_from_uav``).

Pure (no I/O, no clock): the runner feeds it the UAV's FIELD_ROW_BOX and FIELD_SURVEY_STATUS
events with their receive times and asks it, on its own timer, whether the field is ready.

- Until the mission starts the UGVs are told to hold (:attr:`SurveyPhase.started` is False).
- The mission starts on the first ``done`` survey status, or once ``rows_wait_s`` have passed
  without a new row; in either case only once at least one row is held and the rows make a
  field (:class:`planner.survey.RowMerger`). :meth:`SurveyPhase.poll` then returns the first
  :class:`SurveyField`.
- Rows that come after the start (a second pass) make the phase ask for a rebuild
  (:meth:`SurveyPhase.rebuild_due`); the runner builds it off the event loop from a snapshot
  (:meth:`SurveyPhase.snapshot` on the loop, :func:`build_field` in a worker thread), then
  swaps the field in, carrying visited nodes over by position
  (:func:`planner.survey.carry_nodes`), so that a planning step never waits for a rebuild.

The rows' corners are converted from WGS84 into the phase's frame: a field file's frame if the
rows refine one, else the configured origin, else (fixed when the mission starts) the centre of
the rows held then (:func:`planner.geo.mean_origin`), so that the surveyed field is anchored
as its field file would be; until then a provisional frame at the first row reported.
docs/field-file.md describes the rules and the config keys.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from adapters.events import RowBox, SurveyStatus
from planner.errors import FieldError
from planner.field import Field, parse_field
from planner.geo import LocalFrame, mean_origin
from planner.survey import MergeParams, RowMerger

#: Rows further than this from the frame's origin (the field file's, ``mission.origin`` or the
#: first row's) are no part of this field: counted as ``too_far`` and ignored.
MAX_RANGE_M = 5000.0

__all__ = ["SurveyPhase", "SurveyField", "build_field", "starts_on", "carry_state", "CarriedState", "MAX_RANGE_M",
           "apply_field"]


@dataclass(frozen=True)
class SurveyField:
    """A field built from the survey.

    Attributes
    ----------
    field : Field
    geojson : str
        The field as GeoJSON text (RFC 7946, origin in the ``fieldgw`` member): written next
        to the recording and kept in it, so replay, plot and resume use exactly this graph.
    version : int
        1 for the field the mission starts on, then one more per rebuild.
    reason : str
        Why it was built: ``"done"`` (a survey said so), ``"quiet"`` (``rows_wait_s`` without
        a new row) or ``"more rows"`` (a rebuild after the start).
    """

    field: Field
    geojson: str
    version: int
    reason: str


def build_field(merger: RowMerger, frame: LocalFrame, base: Field | None, version: int,
                reason: str) -> SurveyField:
    """Build the field of a merger snapshot (slow: run it off the event loop).

    Raises
    ------
    FieldError
        No row held.
    """
    name = f"survey v{version}" if base is None else f"{base.name} + survey v{version}"
    f = merger.field(frame, base.mud if base else (), base.interests if base else (),
                     base.boundary_m if base else (), name)
    doc = f.to_geojson()
    doc["fieldgw"]["survey"] = {"version": version, "reason": reason, **merger.summary()}
    text = json.dumps(doc)
    # the mission runs on the field as read back from its GeoJSON (coordinates to 9 decimals),
    # so that replay, plot and resume, which read the recorded text, get the same numbers
    g = parse_field(json.loads(text), name, (frame.lat0_deg, frame.lon0_deg),
                    merger.p.max_link_m)
    return SurveyField(g, text, version, reason)


class SurveyPhase:
    """Collects the survey and decides when the mission starts (see the module docstring).

    Parameters
    ----------
    params : MergeParams
        ``mission.row_merge_iou`` and ``mission.min_row_confidence`` (and the link length).
    rows_wait_s : float
        Start after this long without a new row (``mission.rows_wait_s``).
    base : Field, optional
        A field file the rows refine (its rows seed the merger, its frame is used).
    origin : (lat, lon), optional
        ``mission.origin``: the frame's anchor when there is no field file.
    """

    def __init__(self, params: MergeParams | None = None, rows_wait_s: float = 30.0,
                 base: Field | None = None, origin: tuple[float, float] | None = None) -> None:
        if not rows_wait_s > 0:
            raise ValueError("rows_wait_s must be > 0")
        self.merger = RowMerger(params)
        self.base = base
        self.frame: LocalFrame | None = base.frame if base is not None else (
            LocalFrame(*origin) if origin is not None else None)
        self._provisional = self.frame is None      # re-anchored at the rows' centre at start
        if base is not None:
            self.merger.seed(base)
        self.rows_wait_ns = int(rows_wait_s * 1e9)
        self.started = False
        self.start_reason = ""
        self.version = 0
        self.last_row_ns: int | None = None
        self.first_ns: int | None = None
        self.done_surveys: set[int] = set()
        self.surveys: dict[int, SurveyStatus] = {}
        self._built_rows_version = -1
        self._done_pending = False
        self.rows_seen = 0
        self.build_error = ""

    # -------------------------------------------------------------------- events

    def on_row(self, ev: RowBox, now_ns: int) -> str:
        """A FIELD_ROW_BOX; returns the merger's outcome."""
        self.rows_seen += 1
        if self.first_ns is None:
            self.first_ns = now_ns
        if self.frame is None:
            lat = [c[0] for c in ev.corners_deg]
            lon = [c[1] for c in ev.corners_deg]
            self.frame = LocalFrame(*mean_origin(lat, lon))
        lat_a = np.array([c[0] for c in ev.corners_deg], dtype=float)
        lon_a = np.array([c[1] for c in ev.corners_deg], dtype=float)
        x, y = self.frame.to_enu(lat_a, lon_a)
        if not np.all(np.hypot(x, y) <= MAX_RANGE_M):
            self.merger.counts["too_far"] += 1
            return "too_far"
        out = self.merger.add_box(ev.row_id, list(zip(x.tolist(), y.tolist(), strict=True)),
                                  ev.confidence)
        if out == "new":           # a row seen again is no new row: it does not delay the start
            self.last_row_ns = now_ns
        return out

    def on_status(self, ev: SurveyStatus, now_ns: int) -> None:
        """A FIELD_SURVEY_STATUS (a ``done`` one may start the mission)."""
        if self.first_ns is None:
            self.first_ns = now_ns
        self.surveys[ev.survey_id] = ev
        if ev.done and ev.survey_id not in self.done_surveys:
            self.done_surveys.add(ev.survey_id)
            self._done_pending = True

    # -------------------------------------------------------------------- decisions

    def start_due(self, now_ns: int) -> str:
        """Why the mission may start now (``"done"``, ``"quiet"``), or ``""`` (keep holding)."""
        if self.started or self.merger.n_rows == 0:
            return ""
        if self._done_pending:
            return "done"
        if self.last_row_ns is not None and now_ns - self.last_row_ns >= self.rows_wait_ns:
            return "quiet"
        return ""

    def poll(self, now_ns: int) -> SurveyField | None:
        """Before the start: the first field once the start rule holds (built here, on the
        caller's thread; it is the moment the mission waits for anyway), else None."""
        why = self.start_due(now_ns)
        if not why:
            return None
        assert self.frame is not None
        if self._provisional:
            self._anchor()
        try:
            sf = build_field(self.merger, self.frame, self.base, self.version + 1, why)
        except FieldError as e:
            self.build_error = str(e)
            return None
        self.version = sf.version
        self.started, self.start_reason = True, why
        self._done_pending = False
        self._built_rows_version = self.merger.rows_version
        return sf

    def _anchor(self) -> None:
        """Move the rows from the provisional frame to one at their centre (once)."""
        assert self.frame is not None
        old = self.frame
        pts = np.concatenate(self.merger.corners())
        lat, lon = old.to_geodetic(pts[:, 0], pts[:, 1])
        new = LocalFrame(*mean_origin(lat, lon))

        def move(c: np.ndarray) -> np.ndarray:
            la, lo = old.to_geodetic(c[:, 0], c[:, 1])
            x, y = new.to_enu(la, lo)
            return np.c_[x, y]

        self.merger.transform(move)
        self.frame = new
        self._provisional = False

    def rebuild_due(self) -> bool:
        """After the start: rows were added since the field in use was built."""
        return self.started and self.merger.rows_version != self._built_rows_version

    def snapshot(self) -> tuple[RowMerger, LocalFrame, Field | None, int]:
        """What :func:`build_field` needs, copied on the loop so a thread can build from it
        while more rows arrive; marks the rows as built."""
        assert self.frame is not None
        self._built_rows_version = self.merger.rows_version
        self.version += 1
        return copy.deepcopy(self.merger), self.frame, self.base, self.version

    def status(self) -> dict[str, Any]:
        """For the ``/survey/status`` channel and the status queryable."""
        return {"started": self.started, "start_reason": self.start_reason,
                "field_version": self.version, "rows_received": self.rows_seen,
                "surveys": {str(k): {"rows_total": v.rows_total, "rows_sent": v.rows_sent,
                                     "done": v.done} for k, v in sorted(self.surveys.items())},
                "origin": [self.frame.lat0_deg, self.frame.lon0_deg] if self.frame else None,
                "build_error": self.build_error, "too_far": self.merger.counts.get("too_far", 0),
                **self.merger.summary()}


@dataclass(frozen=True)
class CarriedState:
    """The mission's graph state carried from an old field onto a rebuilt one.

    Attributes
    ----------
    visited : ndarray of bool, shape (V_new,)
        Nodes of the new field at a visited node's position.
    nodes : dict
        Each UGV's node on the new field (None stays None).
    lost_visited : list of int
        Old visited nodes with no new node within ``max_move_m`` (their row went or moved).
    relocated : list of str
        UGVs whose node has no new node within ``max_move_m``: they are given the nearest
        node and must be sent to it.
    """

    visited: np.ndarray
    nodes: dict[str, int | None]
    lost_visited: list[int]
    relocated: list[str]


def carry_state(old: Field, new: Field, visited: np.ndarray,
                nodes: dict[str, int | None], max_move_m: float = 1.0) -> CarriedState:
    """Map the visited nodes and the UGVs' nodes of ``old`` onto ``new`` by position
    (node numbers change in a rebuild; :func:`planner.survey.carry_nodes`)."""
    from planner.survey import carry_nodes

    vis_old = np.nonzero(np.asarray(visited, dtype=bool))[0]
    mapping, lost = carry_nodes(old.xy_m, new.xy_m, vis_old, max_move_m)
    vis_new = np.zeros(new.n_nodes, dtype=bool)
    vis_new[list(mapping.values())] = True
    out_nodes: dict[str, int | None] = {}
    relocated: list[str] = []
    for name, v in nodes.items():
        if v is None:
            out_nodes[name] = None
            continue
        m, miss = carry_nodes(old.xy_m, new.xy_m, [v], max_move_m)
        if miss:
            x, y = old.xy_m[v]
            out_nodes[name] = new.nearest_node(float(x), float(y))
            relocated.append(name)
        else:
            out_nodes[name] = m[v]
    return CarriedState(vis_new, out_nodes, lost, relocated)


def starts_on(starts: Sequence[int], f: Field) -> tuple[tuple[int, ...], str]:
    """``mission.starts`` on the field a survey built: the starts to use, and a warning
    (empty if none).

    A start is a node of the field the mission starts on, numbered as a field file of the
    same rows numbers it (docs/field-file.md: from the top-left corner, row by row; a
    survey of every row gives exactly the field file's graph). The core honours it as it
    does on a field file (:meth:`gateway.core.mission.Mission._first_node`): a UGV within
    2.5 m of its start stands on it. A start beyond the surveyed field's nodes (rows
    missed, so the numbers are not the ones meant) drops them all, with the warning: each
    UGV then starts at the node nearest its first position.
    """
    bad = [int(v) for v in starts if not 0 <= int(v) < f.n_nodes]
    if bad:
        return (), (f"mission.starts ignored: node {bad[0]} is not on the surveyed field "
                    f"({f.n_nodes} nodes); each UGV starts at the node nearest its first "
                    "position")
    return tuple(int(v) for v in starts), ""


def apply_field(mission: Any, new: Field, now_ns: int) -> list[Any]:
    """Swap a rebuilt survey field into a running :class:`gateway.core.mission.Mission`.

    Node numbers change in a rebuild; everything that names nodes is carried by position
    (:func:`carry_state`) or reset: visited nodes stay visited, each UGV keeps the node it
    stands on (one whose node went is sent to the nearest node of the new graph), goals,
    routes, blocked nodes and the plan in flight are dropped (its answer is for the old
    graph), phi and the mud cache are rebuilt, and a plan is asked for.

    Returns the actions: waypoints for relocated UGVs and a
    :class:`gateway.core.actions.FieldChanged` for the runner (re-create the planner on the
    new field) and for replay.

    Raises
    ------
    ValueError
        The new field is in another frame (a rebuild keeps the mission's frame).
    """
    from adapters.mavlink_codec import field_bounds_of
    from gateway.core.actions import FieldChanged, SendWaypoint
    from gateway.core.planning import phi_for
    from planner.weights import MudCache

    m = mission
    old: Field = m.f
    if new.frame != old.frame:
        raise ValueError("a rebuilt field must keep the mission's frame")
    out: list[Any] = []
    nodes: dict[str, int | None] = {s.name: s.node for s in m.slots}
    targets = {s.name: s.target for s in m.slots if s.target is not None and s.target != s.node}
    cs = carry_state(old, new, m.visited, nodes)
    ct = carry_state(old, new, np.zeros(old.n_nodes, dtype=bool), dict(targets))
    m.f = new
    m.visited = cs.visited
    m.phi = phi_for(new, list(m.hotspots.values()))
    m.todo = m.phi > 0
    m._mud_cache = MudCache(new, m.p)
    m.goals = [None] * len(m.slots)
    m.blocked, m.blocked_since_ns, m.given_up = {}, {}, {}
    m.blocked_total_ns, m.blocked_cause = {}, {}
    if getattr(m, "box_blocking", None) is not None:
        from gateway.core.rows import BoxBlocking

        m.box_blocking = BoxBlocking(new)          # box numbers change with the graph
    m._track_sig = {}
    m.cells = {}
    m.weights_key = None
    m.pending = None                       # its PlanDone is for the old graph: ignored
    m.routes = None
    m.routes_pending = None
    m._routes_dirty = m.routes_wanted
    m.plan_needed = True
    bounds = field_bounds_of(new.xy_m)
    if hasattr(m.decoder, "_bounds"):
        m.decoder._bounds = bounds
    for s in m.slots:
        s.node = cs.nodes[s.name]
        if s.node is None:
            s.target = None
            continue
        if s.name in cs.relocated or (s.name in targets and s.name in ct.relocated):
            s.target = s.node                    # its node or target went: to the nearest
        elif s.name in targets:
            s.target = ct.nodes[s.name]
        else:
            s.target = None
        s.holding = False
        # the UGV reports node ids of the waypoints it got: give it the new ids at once (a
        # waypoint to where it stands or drives; a UGV standing there just takes the id)
        go = s.target if s.target is not None else s.node
        assert go is not None
        out.append(SendWaypoint(s.name, m.waypoint(s, go, now_ns, False)))
    out.append(FieldChanged(new, len(cs.lost_visited), tuple(cs.relocated)))
    return out
