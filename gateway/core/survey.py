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
from dataclasses import dataclass
from typing import Any

import numpy as np

from adapters.events import RowBox, SurveyStatus
from planner.errors import FieldError
from planner.field import Field, parse_field
from planner.geo import LocalFrame, mean_origin
from planner.survey import MergeParams, RowMerger

__all__ = ["SurveyPhase", "SurveyField", "build_field", "carry_state", "CarriedState"]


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
        out = self.merger.add_box(ev.row_id, list(zip(x.tolist(), y.tolist(), strict=True)),
                                  ev.confidence)
        if out in ("new", "merged"):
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
                "build_error": self.build_error, **self.merger.summary()}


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
