"""Validated readers of what a recording holds: planner steps, mission metadata, the field.

A recording is outside input: a file from another machine, another version, or a hostile
sender. Everything ``replay``, ``plot`` and ``run --resume`` take from one goes through the
msgspec schemas here, and whatever does not fit raises one
:class:`~adapters.errors.BadRecordError` naming the channel, the record (index and log time)
and the problem, so the command exits 2 with one line instead of a traceback. The layout is
documented for users in docs/mcap.md.

The checks are the ones the consumers rely on: types, finite and bounded numbers, nesting
(a 100k-deep payload is refused by the decoder's depth limit), UGV lists of one length, node
indices inside the recorded field (see :func:`check_steps`), and a parsable field, origin and
planner config.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np

from adapters.errors import BadRecordError, RecordingError
from adapters.mcap_read import Recording
from adapters.topics import ATTACHMENT_FIELD, METADATA_MISSION, TOPIC_PLANNER_STEP
from planner.errors import InputError
from planner.field import Field, parse_field
from planner.model import Params

__all__ = [
    "StepRecord",
    "StepInputsRecord",
    "MissionMeta",
    "RecordedStep",
    "decode_step",
    "require_records",
    "read_steps",
    "check_steps",
    "mission_meta",
    "recorded_field",
    "recorded_params",
    "graph_hash",
    "same_graph",
    "GRAPH_HASH_KEY",
    "ATTACHMENT_CONFIG",
]

GRAPH_HASH_KEY = "graph_hash"
"""``mission`` metadata key holding :func:`graph_hash` of the mission's field."""
ATTACHMENT_CONFIG = "mission.toml"

MAX_NODE = 10_000_000
MAX_UGVS = 1000
MAX_ITEMS = 1_000_000
_COORD_M = 1e7           # 10,000 km: any field's local metres, with room to spare
_SPEED_MPS = 1e4

Node = Annotated[int, msgspec.Meta(ge=0, le=MAX_NODE)]
Coord = Annotated[float, msgspec.Meta(ge=-_COORD_M, le=_COORD_M)]
Speed = Annotated[float, msgspec.Meta(ge=-_SPEED_MPS, le=_SPEED_MPS)]
Id = Annotated[int, msgspec.Meta(ge=-(2**63), le=2**63 - 1)]
Finite = Annotated[float, msgspec.Meta(ge=-1e300, le=1e300)]
UgvIndex = Annotated[int, msgspec.Meta(ge=0, lt=MAX_UGVS)]
Point = tuple[Coord, Coord]


class MudRecord(msgspec.Struct):
    """A mud patch as the step saw it."""

    id: Id
    severity: Annotated[float, msgspec.Meta(ge=0, le=1e6)]
    polygon_m: Annotated[list[Point], msgspec.Meta(min_length=3, max_length=100_000)]


class HotspotRecord(msgspec.Struct):
    """A hotspot disc as the step saw it."""

    center_m: Point
    radius_m: Annotated[float, msgspec.Meta(gt=0, le=_COORD_M)]
    weight: Annotated[float, msgspec.Meta(ge=-1e6, le=1e6)]


class StepInputsRecord(msgspec.Struct):
    """Everything a recorded planner step depended on (``inputs`` of a ``/planner/step``).

    One entry per UGV in ``positions``, ``active``, ``goals`` and ``crossing``; ``plan`` lists
    the UGV indices re-planned. Unknown keys are ignored (newer versions may add some).
    """

    positions: Annotated[list[Node], msgspec.Meta(max_length=MAX_UGVS)]
    active: Annotated[list[bool], msgspec.Meta(max_length=MAX_UGVS)]
    visited: Annotated[list[Node], msgspec.Meta(max_length=MAX_ITEMS)]
    goals: Annotated[list[Node | None], msgspec.Meta(max_length=MAX_UGVS)]
    crossing: Annotated[list[tuple[Node, Node] | None], msgspec.Meta(max_length=MAX_UGVS)]
    plan: Annotated[list[UgvIndex], msgspec.Meta(max_length=MAX_UGVS)] = []
    obstacles: Annotated[list[tuple[Id, Coord, Coord, Speed, Speed]],
                         msgspec.Meta(max_length=MAX_ITEMS)] = []
    mud: Annotated[list[MudRecord], msgspec.Meta(max_length=MAX_ITEMS)] = []
    hotspots: Annotated[list[HotspotRecord], msgspec.Meta(max_length=MAX_ITEMS)] = []
    #: coverage "rows": boxes whose long side was driven (or is being driven: see
    #: gateway.recordings.resume), by index in the field's boxes
    rows_done: Annotated[list[Annotated[int, msgspec.Meta(ge=0, le=MAX_NODE)]],
                         msgspec.Meta(max_length=MAX_ITEMS)] = []
    #: per UGV, the nodes it refused to drive to (absent: none)
    refused: Annotated[list[Annotated[list[Node], msgspec.Meta(max_length=MAX_ITEMS)]],
                       msgspec.Meta(max_length=MAX_UGVS)] = []
    #: nodes given up, blocked past ``gateway.blocked_timeout_s`` (absent: none)
    given_up: Annotated[list[Node], msgspec.Meta(max_length=MAX_ITEMS)] = []


class StepRecord(msgspec.Struct):
    """One ``/planner/step`` message. Unknown keys are ignored."""

    inputs: StepInputsRecord
    step: Annotated[int, msgspec.Meta(ge=0, le=2**53)] = 0
    H: Finite | None = None
    H_after: Finite | None = None
    moves: Annotated[list[Node | None], msgspec.Meta(max_length=MAX_UGVS)] | None = None
    reasons: Annotated[list[Annotated[str, msgspec.Meta(max_length=200)]],
                       msgspec.Meta(max_length=MAX_UGVS)] | None = None
    mode: Annotated[str, msgspec.Meta(max_length=64)] | None = None
    decision_time_s: Annotated[float, msgspec.Meta(ge=0, le=1e9)] | None = None
    t_ns: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)] | None = None


class MissionMeta(msgspec.Struct):
    """The ``mission`` metadata record (every value a string, as MCAP stores them)."""

    field_id: Annotated[str, msgspec.Meta(max_length=200)] | None = None
    ugvs: Annotated[str, msgspec.Meta(max_length=100_000)] | None = None
    mode: Annotated[str, msgspec.Meta(max_length=64)] | None = None
    origin: Annotated[str, msgspec.Meta(max_length=200)] | None = None
    graph_hash: Annotated[str, msgspec.Meta(max_length=200)] | None = None
    start_t_ns: Annotated[str, msgspec.Meta(max_length=40)] | None = None

    def origin_deg(self, path: str) -> tuple[float, float] | None:
        """``origin`` as ``(lat, lon)`` degrees; None when absent.

        Raises
        ------
        BadRecordError
            Not two finite numbers, or outside -90..90 / -180..180.
        """
        if not self.origin:
            return None
        parts = self.origin.split(",")
        try:
            lat, lon = (float(x) for x in parts)
        except ValueError:
            raise BadRecordError(path, f"metadata {METADATA_MISSION}",
                                 f"origin {self.origin[:60]!r} is not 'lat,lon'") from None
        if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90
                and abs(lon) <= 180):
            raise BadRecordError(path, f"metadata {METADATA_MISSION}",
                                 f"origin {self.origin[:60]!r} is not a place on Earth")
        return lat, lon


@dataclass(frozen=True)
class RecordedStep:
    """One validated ``/planner/step``: its index on the channel, log time, schema view, and
    the decoded JSON (unknown keys kept, for consumers that pass it on)."""

    index: int
    t_ns: int
    record: StepRecord
    raw: dict[str, Any]


_STEP = msgspec.json.Decoder(StepRecord)
_ANY = msgspec.json.Decoder()


def _problem(e: Exception) -> str:
    if isinstance(e, RecursionError):
        return "nested too deeply"
    return str(e) or type(e).__name__


def decode_step(data: bytes, path: str, index: int, t_ns: int, *,
                require_decisions: bool = False) -> RecordedStep:
    """Validate one ``/planner/step`` payload.

    ``raw`` of the result is the payload with every schema field in its validated form
    (defaults filled in) and any other key kept as recorded.

    Raises
    ------
    BadRecordError
        Not JSON, not an object of the step schema, lists of different UGV counts, a UGV
        index in ``plan`` beyond them, or (``require_decisions``) no ``moves`` / ``reasons``.
    """
    try:
        rec = _STEP.decode(data)
        raw = _ANY.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError) as e:
        raise BadRecordError(path, TOPIC_PLANNER_STEP, _problem(e), index, t_ns) from None
    if require_decisions:
        for name in ("moves", "reasons"):
            if getattr(rec, name) is None:
                raise BadRecordError(path, TOPIC_PLANNER_STEP, f"missing {name!r} (the "
                                     "decisions a check compares)", index, t_ns)
    raw_inputs = raw.get("inputs")
    raw = {**raw, **msgspec.to_builtins(rec)}
    raw["inputs"] = {**(raw_inputs if isinstance(raw_inputs, dict) else {}),
                     **msgspec.to_builtins(rec.inputs)}
    inp = rec.inputs
    n = len(inp.positions)
    lens = {"active": len(inp.active), "goals": len(inp.goals), "crossing": len(inp.crossing)}
    if rec.moves is not None:
        lens["moves"] = len(rec.moves)
    if rec.reasons is not None:
        lens["reasons"] = len(rec.reasons)
    for name, k in lens.items():
        if k != n:
            raise BadRecordError(path, TOPIC_PLANNER_STEP, f"{name} has {k} entries, "
                                 f"positions {n} (one per UGV)", index, t_ns)
    bad = [u for u in inp.plan if u >= n]
    if bad:
        raise BadRecordError(path, TOPIC_PLANNER_STEP, f"inputs.plan names UGV {bad[0]}, "
                             f"there are {n}", index, t_ns)
    return RecordedStep(index, t_ns, rec, raw)


def require_records(rec: Recording) -> None:
    """The recording holds something: a channel, metadata or an attachment.

    Raises
    ------
    RecordingError
        Nothing was recorded (the MCAP magic alone, or a header and no record after it):
        one line with the path and the file's size.
    """
    if not rec.empty:
        return
    end = rec.end_state
    what = ("only the MCAP magic" if end.file_bytes <= 8 else
            "no channel, metadata or attachment")
    raise RecordingError(f"{rec.path}: an empty recording ({end.file_bytes} bytes, {what}): "
                         "nothing to read")


def read_steps(rec: Recording, *, require_decisions: bool = False,
               data: Iterable[tuple[int, bytes]] | None = None) -> list[RecordedStep]:
    """Every ``/planner/step`` of the intact part, validated (see :func:`decode_step`).

    ``data``: the channel's ``(log time, payload)`` pairs when the caller has read them
    already (in one pass with other channels), else they are read here.
    """
    path = str(rec.path)
    if data is None:
        data = ((t, d) for _topic, t, d in rec.messages([TOPIC_PLANNER_STEP]))
    return [decode_step(d, path, i, t, require_decisions=require_decisions)
            for i, (t, d) in enumerate(data)]


def check_steps(steps: list[RecordedStep], n_nodes: int, path: str) -> None:
    """Every node index the steps name exists in a field of ``n_nodes`` nodes.

    Raises
    ------
    BadRecordError
        The first step naming a node that does not exist.
    """
    for s in steps:
        inp, r = s.record.inputs, s.record
        groups: list[tuple[str, list[int]]] = [
            ("inputs.positions", inp.positions), ("inputs.visited", inp.visited),
            ("inputs.goals", [g for g in inp.goals if g is not None]),
            ("inputs.crossing", [v for c in inp.crossing if c for v in c]),
            ("moves", [m for m in (r.moves or []) if m is not None])]
        for name, nodes in groups:
            if nodes and max(nodes) >= n_nodes:
                raise BadRecordError(path, TOPIC_PLANNER_STEP,
                                     f"{name} names node {max(nodes)}, the recorded field has "
                                     f"{n_nodes} nodes", s.index, s.t_ns)


def mission_meta(rec: Recording) -> MissionMeta:
    """The ``mission`` metadata, validated (an empty one when the recording has none).

    Raises
    ------
    BadRecordError
        A key of the wrong kind or size.
    """
    raw = rec.metadata().get(METADATA_MISSION, {})
    known = {k: v for k, v in raw.items() if k in MissionMeta.__struct_fields__}
    try:
        return msgspec.convert(known, MissionMeta)
    except msgspec.ValidationError as e:
        raise BadRecordError(str(rec.path), f"metadata {METADATA_MISSION}", str(e)) from None


def _attachment(rec: Recording, name: str, first: bool = False) -> bytes | None:
    found = [a.data for a in rec.attachments() if a.name == name]
    return (found[0] if first else found[-1]) if found else None


def recorded_field(rec: Recording, meta: MissionMeta | None = None, *,
                   first: bool = False) -> Field | None:
    """The field of the ``field.geojson`` attachment (None when there is none), in the
    recorded origin's frame. A surveyed mission whose graph was rebuilt has several: the
    last is the graph it ended on (resume, plot), ``first=True`` the one it started on
    (replay).

    Raises
    ------
    BadRecordError
        The attachment is not JSON (NaN and Infinity are not JSON), not a usable field, or the
        metadata origin is garbage.
    """
    path = str(rec.path)
    data = _attachment(rec, ATTACHMENT_FIELD, first)
    if data is None:
        return None
    meta = meta if meta is not None else mission_meta(rec)
    origin = meta.origin_deg(path)
    where = f"attachment {ATTACHMENT_FIELD}"
    try:
        doc = _ANY.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError) as e:
        raise BadRecordError(path, where, _problem(e)) from None
    try:
        return parse_field(doc, ATTACHMENT_FIELD, origin)
    except InputError as e:
        raise BadRecordError(path, where, f"{e.where}: {e.problem}" if e.where
                             else e.problem) from None
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, OverflowError,
            RecursionError) as e:      # parse_field is written for files; be safe here
        raise BadRecordError(path, where, f"not a usable field ({_problem(e)})") from None


def recorded_params(rec: Recording, meta: MissionMeta | None = None) -> Params:
    """The planner parameters of the ``mission.toml`` attachment (defaults without one), with
    the mission mode.

    Raises
    ------
    BadRecordError
        The attachment is not UTF-8 TOML or its ``[planner]`` table is not valid.
    """
    path = str(rec.path)
    meta = meta if meta is not None else mission_meta(rec)
    data = _attachment(rec, ATTACHMENT_CONFIG)
    where = f"attachment {ATTACHMENT_CONFIG}"
    try:
        cfg = tomllib.loads(data.decode()) if data is not None else {}
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as e:
        raise BadRecordError(path, where, _problem(e)) from None
    from gateway.config import params_from_recording

    try:
        return params_from_recording(cfg, ATTACHMENT_CONFIG, meta.mode or "complete")
    except InputError as e:
        raise BadRecordError(path, where, f"{e.where}: {e.problem}" if e.where
                             else e.problem) from None
    except (ValueError, TypeError) as e:
        raise BadRecordError(path, where, _problem(e)) from None


def graph_hash(f: Field) -> str:
    """A fingerprint of a field's graph: ``v1:<topology>:<geometry>``.

    The topology part hashes the node count and the directed edges, exactly; the geometry part
    the node positions rounded to 1 cm (in the field's local frame). Equal hashes: the same
    graph, node numbers meaning the same corners. Recorded as ``mission`` metadata
    ``graph_hash``; ``run --resume`` refuses a recording of another graph (see
    :func:`same_graph` for positions that sit on a rounding boundary).

    Examples
    --------
    >>> from planner.field import grid_field
    >>> graph_hash(grid_field(3, 3)) == graph_hash(grid_field(3, 3))
    True
    >>> graph_hash(grid_field(3, 3)) == graph_hash(grid_field(4, 4))
    False
    """
    topo = hashlib.sha256(b"fieldgw-graph-topology-v1")
    topo.update(np.int64(f.n_nodes).tobytes())
    edges = np.stack([np.asarray(f.src, dtype=np.int64), np.asarray(f.dst, dtype=np.int64)],
                     axis=1)
    edges = edges[np.lexsort((edges[:, 1], edges[:, 0]))] if len(edges) else edges
    topo.update(np.ascontiguousarray(edges).tobytes())
    geom = hashlib.sha256(b"fieldgw-graph-geometry-v1")
    xy = np.rint(np.asarray(f.xy_m, dtype=np.float64) * 100.0).astype(np.int64)
    geom.update(np.ascontiguousarray(xy).tobytes())
    return f"v1:{topo.hexdigest()[:16]}:{geom.hexdigest()[:16]}"


SAME_NODE_M = 0.05
"""Node positions closer than this are the same corner (a field written to GeoJSON and read
back moves its nodes by well under a millimetre)."""


def same_graph(recorded_hash: str, recorded: Field | None, f: Field) -> bool:
    """Whether a recording's graph (its ``graph_hash``, and its field when attached) is the
    graph of ``f``: the same topology, and node positions equal to 1 cm (or, when the rounded
    positions differ but the recorded field is at hand, within :data:`SAME_NODE_M`)."""
    want = graph_hash(f)
    if recorded_hash == want:
        return True
    parts, mine = recorded_hash.split(":"), want.split(":")
    if len(parts) != 3 or parts[:2] != mine[:2] or recorded is None:
        return False
    if recorded.n_nodes != f.n_nodes:
        return False
    d = np.hypot(*(np.asarray(recorded.xy_m) - np.asarray(f.xy_m)).T)
    return bool(np.all(d <= SAME_NODE_M))


def describe_graph(f: Field) -> str:
    """``N nodes, E edges`` for messages."""
    return f"{f.n_nodes} nodes, {len(f.src)} edges"


def field_of(rec: Recording, path: Path | str | None = None) -> Field:
    """:func:`recorded_field`, required.

    Raises
    ------
    BadRecordError
        No ``field.geojson`` attachment (not a fieldgw recording), or a bad one.
    """
    f = recorded_field(rec)
    if f is None:
        raise BadRecordError(str(path or rec.path), f"attachment {ATTACHMENT_FIELD}",
                             "missing: not a fieldgw recording")
    return f
