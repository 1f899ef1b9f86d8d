"""Restart a mission from its recording: visited nodes, last known positions and (coverage
"rows") the boxes whose long side was driven.

Everything read goes through the validated readers of :mod:`gateway.recordings.contents`; a
recording of another field (its ``graph_hash`` metadata differs from the mission's field, or,
for recordings made before the hash existed, it names nodes the field does not have) is refused
with one line. See docs/mcap.md.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Annotated, Any

import msgspec

from adapters.errors import BadRecordError
from adapters.mcap_read import Recording, open_recording
from adapters.topics import ZENOH_IN_PREFIX, parse_ugv_key
from gateway.recordings.contents import (
    GRAPH_HASH_KEY,
    MAX_NODE,
    RecordedStep,
    check_steps,
    describe_graph,
    graph_hash,
    mission_meta,
    read_steps,
    recorded_field,
    recorded_params,
    require_records,
    same_graph,
)
from planner.field import Field

__all__ = ["resume_state", "planner_steps", "load_steps"]


class _StateNode(msgspec.Struct):
    node: Annotated[int, msgspec.Meta(ge=0, le=MAX_NODE)] | None = None


_STATE = msgspec.json.Decoder(_StateNode)


def load_steps(rec: Recording, *, with_field: bool = True, require_decisions: bool = False,
               data: Iterable[tuple[int, bytes]] | None = None) -> list[RecordedStep]:
    """The validated ``/planner/step`` records of an open recording.

    With ``with_field`` and a ``field.geojson`` attachment, the field, the origin and the
    ``mission.toml`` planner table are validated too, and every node a step names must exist
    in that field. ``require_decisions``: every step must carry ``moves`` and ``reasons``.
``data``: the steps' ``(log time, payload)`` pairs, if read already (see
:func:`~gateway.recordings.contents.read_steps`).

    Raises
    ------
    RecordingError
        Nothing was recorded (see :func:`~gateway.recordings.contents.require_records`).
    BadRecordError
        One line naming the channel, the record and the problem.
    """
    require_records(rec)
    steps = read_steps(rec, require_decisions=require_decisions, data=data)
    if with_field:
        meta = mission_meta(rec)
        f = recorded_field(rec, meta)
        if f is not None:
            recorded_params(rec, meta)
            check_steps(steps, f.n_nodes, str(rec.path))
    return steps


def planner_steps(path: Path) -> tuple[list[tuple[int, dict[str, Any]]], Recording]:
    """The recorded ``/planner/step`` messages (log time, decoded JSON) and the recording,
    validated (see :func:`load_steps`; every step must carry its decisions), for
    ``replay --check``. The caller closes the recording.

    Raises
    ------
    RecordingError
        The file cannot be opened as MCAP (one line, the path once).
    BadRecordError
        A step, the field attachment, the metadata or the planner config is unusable.
    """
    rec = open_recording(path, verify=True)
    try:
        steps = load_steps(rec, require_decisions=True)
    except BaseException:
        rec.close()
        raise
    return [(s.t_ns, s.raw) for s in steps], rec


def _check_same_field(rec: Recording, field: Field, steps: list[RecordedStep]) -> None:
    path = str(rec.path)
    meta = mission_meta(rec)
    want = graph_hash(field)
    if meta.graph_hash is not None:
        other = recorded_field(rec, meta)
        if not same_graph(meta.graph_hash, other, field):
            them = f"{describe_graph(other)}, " if other is not None else ""
            raise BadRecordError(path, "metadata mission",
                                 f"recorded on another field ({them}{GRAPH_HASH_KEY} "
                                 f"{meta.graph_hash}) than this mission's ("
                                 f"{describe_graph(field)}, {want}); resume needs the same "
                                 "field")
        return
    # Recorded before the hash existed: at least every node named must exist here.
    other = recorded_field(rec, meta)
    if other is not None and not same_graph(graph_hash(other), other, field):
        raise BadRecordError(path, "attachment field.geojson",
                             f"recorded on another field ({describe_graph(other)}, this one has"
                             f" {describe_graph(field)}); resume needs the same field")
    check_steps(steps, field.n_nodes, path)


def resume_state(path: Path, ugvs: list[str], field: Field | None = None,
                 since_ns: int | None = None, rows_field: Field | None = None
                 ) -> dict[str, Any]:
    """Visited nodes, last known positions and the rows driven.

    Visited: every node a UGV reported reaching, and every node a step saw visited except
    the nodes UGVs were then driving to (a step counts a UGV's target as visited so that no
    one else heads there; a UGV killed or sent back on its way never reached it). The steps
    carry what an earlier run of a resumed mission covered.

    Rows driven (coverage "rows", ``rows_done``): every box a step saw done
    (``StepInputs.rows_done``) except the boxes whose long side a UGV was then driving (a
    step counts those as done, as it does targets), and every box whose long side a UGV
    reported driving: two nodes reported one after the other at the ends of a long side.
    Empty in node coverage.

    Parameters
    ----------
    path : Path
        The recording.
    ugvs : list of str
        The mission's UGV ids, in planning order.
    field : Field, optional
        The mission's field: the recording must be of the same graph (see
        :func:`~gateway.recordings.contents.graph_hash`), and states naming nodes outside it
        are ignored.
    since_ns : int, optional
        Only the steps from this log time on (a surveyed mission whose graph was rebuilt:
        node numbers changed then; the steps after it carry every node visited before, by
        position). The UGVs' own node reports are not used then.
    rows_field : Field, optional
        The field whose boxes the steps name (default ``field``): which edges are long
        sides. Without either, the steps' rows are taken as they are.

    Raises
    ------
    RecordingError
        The file cannot be opened as MCAP.
    BadRecordError
        A record is unusable, or the recording is of another field.
    """
    with open_recording(path, verify=True) as rec:
        steps = load_steps(rec, with_field=field is None)
        if field is not None:
            _check_same_field(rec, field, steps)
        n_nodes = field.n_nodes if field is not None else MAX_NODE + 1
        visited: set[int] = set()
        rows: set[int] = set()
        positions: dict[str, int] = {}
        last_t = None
        graph = rows_field if rows_field is not None else field
        box_of = _box_of(graph)
        for s in steps:
            if since_ns is not None and s.t_ns < since_ns:
                continue
            inp = s.record.inputs
            heading_for = {c[1] for c in inp.crossing if c}
            visited.update(v for v in inp.visited if v not in heading_for)
            if inp.rows_done:
                driving = {box_of(c[0], c[1]) for c in inp.crossing if c}
                rows.update(b for b in inp.rows_done if b not in driving)
            for k, (pos, act) in enumerate(zip(inp.positions, inp.active, strict=True)):
                if act and k < len(ugvs):
                    positions[ugvs[k]] = pos
            last_t = s.t_ns
        topics = {c.topic: c for c in rec.channels() if c.topic.startswith(ZENOH_IN_PREFIX)
                  and c.topic.endswith("/state")}
        if since_ns is not None:
            topics = {}
        last_node: dict[str, int] = {}
        for topic, _t, data in rec.messages(list(topics)) if topics else []:
            try:
                node = _STATE.decode(data).node    # as received: a bad one was ignored live
            except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
                continue
            if node is None or node >= n_nodes:
                continue
            visited.add(node)
            key = topics[topic].metadata.get("zenoh_key") or topic[len(ZENOH_IN_PREFIX):]
            parsed = parse_ugv_key(key)
            ugv = parsed[1] if parsed else str(topic).split("/")[-2]
            if ugv in ugvs:
                positions[ugv] = node
            before = last_node.get(ugv)
            if before is not None and before != node:
                b = box_of(before, node)
                if b >= 0:
                    rows.add(b)
            last_node[ugv] = node
        end = rec.end_state.describe()
    n_boxes = len(graph.boxes) if graph is not None else None
    return {"path": str(path), "visited": sorted(visited), "positions": positions,
            "rows_done": sorted(b for b in rows if n_boxes is None or 0 <= b < n_boxes),
            "last_t_ns": last_t, "end": end}


def _box_of(f: Field | None) -> Callable[[int, int], int]:
    """``box_of(u, v)``: the box whose long side edge u -> v is (-1: none, or no field)."""
    if f is None:
        return lambda u, v: -1
    from planner.swaths import swath_box

    sbox = swath_box(f)

    def box_of(u: int, v: int) -> int:
        if not (0 <= u < f.n_nodes and 0 <= v < f.n_nodes):
            return -1
        e = f.edge_index(int(u), int(v))
        return int(sbox[e]) if e >= 0 else -1

    return box_of
