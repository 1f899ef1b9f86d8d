"""Zenoh key expressions and JSON payloads of the UGV link (docs/zenoh.md), sans I/O.

Keys, with ``<field>`` the mission's field id and ``<ugv>`` a UGV id::

    fieldgw/<field>/ugv/<ugv>/waypoint   gateway -> UGV   Waypoint
    fieldgw/<field>/ugv/<ugv>/state      UGV -> gateway   UgvState
    fieldgw/<field>/ugv/<ugv>/alive      the UGV's liveliness token (no payload)
    fieldgw/<field>/gateway/alive        the gateway's liveliness token (no payload)
    fieldgw/<field>/plan                 gateway          Plan
    fieldgw/<field>/status               queryable        Status

Payloads are one JSON object per sample (``application/json``), times in int nanoseconds
(``t_ns``), units in the names. ``encode_*`` return bytes; ``decode_*`` take the sample's key
and bytes and either return a validated Struct or raise :class:`~adapters.errors.DecodeError`
whose ``reason`` is a counter key (``"bad_json"``, ``"missing_field"``, ``"wrong_type"``,
``"nan"``, ``"out_of_range"``, ``"key_mismatch"``, ``"future"``, ``"too_large"``, ...).
Unknown extra JSON fields are ignored (a newer UGV may send more).

Examples
--------
>>> state_key("demo", "ugv1")
'fieldgw/demo/ugv/ugv1/state'
>>> parse_ugv_key("fieldgw/demo/ugv/ugv1/alive")
('demo', 'ugv1', 'alive')
>>> s = UgvState(t_ns=10, lat=45.0, lon=7.0, heading_deg=0.0, speed_mps=0.0, node=3,
...              status="idle")
>>> decode_state(state_key("demo", "ugv1"), encode_state(s), now_ns=10).ugv
'ugv1'
"""

from __future__ import annotations

import math
import re
from typing import Any, Literal

import msgspec

from adapters.errors import DecodeError, EncodeError
from adapters.topics import (  # the keys live with every other name (docs/zenoh.md)
    STATUS_WILDCARD,
    alive_key,
    alive_wildcard,
    check_id,
    gateway_alive_key,
    parse_status_key,
    parse_ugv_key,
    plan_key,
    state_key,
    status_key,
    waypoint_key,
)

__all__ = [
    "Waypoint", "UgvState", "PlanUgv", "Plan", "Status", "UgvJoined", "UgvLeft", "UgvEvent",
    "waypoint_key", "state_key", "alive_key", "alive_wildcard", "plan_key", "status_key",
    "parse_ugv_key", "check_id",
    "encode_waypoint", "encode_state", "encode_plan", "encode_status",
    "decode_waypoint", "decode_state", "decode_plan", "decode_status",
    "payload_schema", "ENCODING", "MAX_PAYLOAD_BYTES", "MAX_FUTURE_NS", "STATUSES",
    "MAX_STATUS_CHARS", "gateway_alive_key", "STATUS_WILDCARD", "parse_status_key",
    "is_known_status", "AWAY_STATUSES", "MAX_REASON_CHARS", "is_away", "REFUSAL_PREFIX",
    "refused_node_of",
]

ENCODING = "application/json"
#: Larger samples are rejected unread (``too_large``).
MAX_PAYLOAD_BYTES = 64 * 1024
#: A sample stamped further than this ahead of the receiver's clock is rejected (``future``).
MAX_FUTURE_NS = 5_000_000_000
#: The ``status`` values a UGV may report (docs/zenoh.md). Others are kept and counted.
STATUSES = frozenset({"idle", "driving", "holding", "fault", "manual", "starting",
                      "unavailable"})
#: Statuses of a UGV that is not the gateway's to drive: not joined yet (``starting``), never
#: became ready (``unavailable``), taken over by a person (``manual``). The gateway plans
#: without it while it reports one of them (docs/zenoh.md, "UGV state").
AWAY_STATUSES = frozenset({"starting", "unavailable", "manual"})
#: A longer ``status`` string is cut to this many characters.
MAX_STATUS_CHARS = 64
#: A longer ``reason`` string is cut to this many characters.
MAX_REASON_CHARS = 256
#: The documented start of a refusal's ``reason`` (``fieldgw ugv-bridge``): ``waypoint to
#: node N refused: <why>``. A state with status ``idle`` or ``holding`` whose reason starts so
#: (and that carries no ``refused_node`` of its own) refused node N (docs/zenoh.md).
REFUSAL_PREFIX = "waypoint to node "
_REFUSAL_RE = re.compile(r"waypoint to node (\d{1,9}) refused: ")
_MAX_SPEED_MPS = 100.0
_MAX_PATH = 1000



# --------------------------------------------------------------------------------------------
# Payload types


class Waypoint(msgspec.Struct, frozen=True, forbid_unknown_fields=False):
    """The next node a UGV drives to (gateway to UGV).

    Attributes
    ----------
    seq : int
        Increases by one per waypoint sent to this UGV (a UGV ignores older ones).
    t_ns : int
        Gateway clock when sent.
    node : int
        Target node id of the field graph.
    lat, lon : float
        Target, WGS84 degrees.
    x_m, y_m : float
        Target in the field's ENU frame.
    hold : bool
        True: stop and stay where you are (``node`` is where to hold).
    path : tuple of int
        The next nodes planned after ``node`` (for display).
    """

    seq: int
    t_ns: int
    node: int
    lat: float
    lon: float
    x_m: float
    y_m: float
    hold: bool = False
    path: tuple[int, ...] = ()


class UgvState(msgspec.Struct, frozen=True, omit_defaults=True, forbid_unknown_fields=False):
    """What a UGV reports (UGV to gateway), about 10 Hz.

    Attributes
    ----------
    t_ns : int
        The UGV's clock when measured.
    lat, lon : float
        Position, WGS84 degrees.
    heading_deg : float
        Heading, degrees clockwise from north, in [0, 360).
    speed_mps : float
        Ground speed, >= 0.
    node : int or None
        The node the UGV stands on (reached), else None.
    status : str
        One of :data:`STATUSES` (``idle``, ``driving``, ``holding``, ``fault``, ``manual``,
        ``starting``, ``unavailable``). Any other value is kept as given (the receiver counts
        it as ``unknown_status``). In one of :data:`AWAY_STATUSES` the UGV is not available
        to the gateway, and ``lat``/``lon`` may be 0 (no fix yet): they are not used then.
    x_m, y_m : float or None
        Position in the field's ENU frame, if the UGV knows it.
    ugv : str
        The UGV id. Optional on the wire (the key names the UGV); when present it must match
        the key. :func:`decode_state` always fills it from the key.
    reason : str
        Why the UGV is in its status, in words (``starting``: what it waits for, the
        autopilot's last refusal; ``manual``: who took it; ``unavailable``: the last reason).
        Optional (``""``, not sent); cut to :data:`MAX_REASON_CHARS`.
    refused_node : int or None
        The node of a waypoint the UGV refused to drive (a move it cannot make, e.g. a turn
        too tight for its turning radius inside the lane); the UGV stays where it is, in
        ``idle`` or ``holding``, and ``reason`` says why. Optional (not sent when None).
        :func:`decode_state` also fills it from a ``reason`` of the documented form
        ``waypoint to node N refused: ...`` (:data:`REFUSAL_PREFIX`) when it is absent.
    turn_radius_m : float or None
        The vehicle's minimum turning radius (0: it turns on the spot), if it knows it: the
        gateway then plans it only to the nodes it can reach making the turns that fit in
        the lanes (docs/zenoh.md, "Refused moves"). Optional (not sent when None).
    """

    t_ns: int
    lat: float
    lon: float
    heading_deg: float
    speed_mps: float
    node: int | None
    status: str
    x_m: float | None = None
    y_m: float | None = None
    ugv: str = ""
    reason: str = ""
    refused_node: int | None = None
    turn_radius_m: float | None = None


class PlanUgv(msgspec.Struct, frozen=True, forbid_unknown_fields=False):
    """One UGV's share of a plan."""

    ugv: str
    node: int | None
    cell_size: int
    x_m: float | None = None
    y_m: float | None = None
    target: int | None = None


class Plan(msgspec.Struct, frozen=True, forbid_unknown_fields=False):
    """A planning step as published on ``fieldgw/<field>/plan``."""

    step: int
    t_ns: int
    H: float
    mode: str
    ugvs: tuple[PlanUgv, ...] = ()


class Status(msgspec.Struct, frozen=True, forbid_unknown_fields=False):
    """The gateway's reply on ``fieldgw/<field>/status``: link health, counters, progress."""

    t_ns: int
    links: dict[str, Any] = {}
    counters: dict[str, int] = {}
    progress: dict[str, Any] = {}


class UgvJoined(msgspec.Struct, frozen=True, tag=True):
    """A UGV's liveliness token appeared (``t_ns``: the gateway's clock)."""

    ugv: str
    t_ns: int


class UgvLeft(msgspec.Struct, frozen=True, tag=True):
    """A UGV's liveliness token dropped (``t_ns``: the gateway's clock)."""

    ugv: str
    t_ns: int


UgvEvent = UgvState | UgvJoined | UgvLeft


# --------------------------------------------------------------------------------------------
# Keys


def is_known_status(status: str) -> bool:
    """True if ``status`` is one of :data:`STATUSES`."""
    return status in STATUSES


def is_away(status: str) -> bool:
    """True if a UGV reporting ``status`` is not available to the gateway
    (:data:`AWAY_STATUSES`)."""
    return status in AWAY_STATUSES


# --------------------------------------------------------------------------------------------
# Encoding

_ENC = msgspec.json.Encoder()


def _finite(name: str, v: float | None) -> None:
    if v is not None and not math.isfinite(v):
        raise EncodeError(f"{name} is {v!r}: JSON payloads carry finite numbers only")


def encode_waypoint(wp: Waypoint) -> bytes:
    """JSON bytes of a waypoint.

    Raises
    ------
    EncodeError
        A coordinate is NaN or infinite, or the node is negative.
    """
    for name in ("lat", "lon", "x_m", "y_m"):
        _finite(name, getattr(wp, name))
    if wp.node < 0 or any(n < 0 for n in wp.path):
        raise EncodeError(f"waypoint node ids must be >= 0: node {wp.node}, path {wp.path}")
    return _ENC.encode(wp)


def encode_state(st: UgvState) -> bytes:
    """JSON bytes of a UGV state (the ``ugv`` field is written only if set)."""
    for name in ("lat", "lon", "heading_deg", "speed_mps", "x_m", "y_m"):
        _finite(name, getattr(st, name))
    return _ENC.encode(st)


def encode_plan(plan: Plan) -> bytes:
    """JSON bytes of a plan step."""
    _finite("H", plan.H)
    return _ENC.encode(plan)


def encode_status(status: Status | dict[str, Any]) -> bytes:
    """JSON bytes of a status reply (a :class:`Status` or a plain JSON-able dict)."""
    try:
        return _ENC.encode(status)
    except (TypeError, OverflowError) as e:
        raise EncodeError(f"status is not JSON-encodable: {e}") from None


# --------------------------------------------------------------------------------------------
# Decoding

_DEC_WAYPOINT = msgspec.json.Decoder(Waypoint)
_DEC_STATE = msgspec.json.Decoder(UgvState)
_DEC_PLAN = msgspec.json.Decoder(Plan)
_DEC_STATUS = msgspec.json.Decoder(Status)


def _decode(dec: msgspec.json.Decoder[Any], payload: bytes) -> Any:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError("wrong_type", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise DecodeError("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        return dec.decode(payload)
    except msgspec.ValidationError as e:
        msg = str(e)
        if msg.startswith("Object missing required field"):
            raise DecodeError("missing_field", msg) from None
        if msg.startswith("Number out of range"):   # 1e999: would be inf
            raise DecodeError("nan", msg) from None
        if msg.startswith("Expected `object`"):
            raise DecodeError("not_object", msg) from None
        raise DecodeError("wrong_type", msg) from None
    except msgspec.DecodeError as e:
        raise DecodeError("bad_json", str(e)) from None
    except RecursionError:      # msgspec's depth limit: [[[[...]]]] from a hostile sender
        raise DecodeError("bad_json", "nested too deeply") from None


def _check_num(name: str, v: float | None, lo: float, hi: float) -> None:
    if v is None:
        return
    if not math.isfinite(v):
        raise DecodeError("nan", f"{name} is {v!r}")
    if not lo <= v <= hi:
        raise DecodeError("out_of_range", f"{name} = {v!r} outside [{lo}, {hi}]")


def _check_key(key: str, kind: str) -> tuple[str, str]:
    parsed = parse_ugv_key(key)
    if parsed is None or parsed[2] != kind:
        raise DecodeError("bad_key", f"{key!r} is not a fieldgw/<field>/ugv/<ugv>/{kind} key")
    return parsed[0], parsed[1]


def _check_time(t_ns: int, now_ns: int | None) -> None:
    if t_ns <= 0:
        raise DecodeError("out_of_range", f"t_ns = {t_ns} must be > 0")
    if now_ns is not None and t_ns - now_ns > MAX_FUTURE_NS:
        raise DecodeError("future", f"t_ns is {(t_ns - now_ns) / 1e9:.1f} s ahead of our clock")


def _check_latlon(lat: float, lon: float) -> None:
    _check_num("lat", lat, -90.0, 90.0)
    _check_num("lon", lon, -180.0, 180.0)


def decode_state(key: str, payload: bytes, now_ns: int | None = None) -> UgvState:
    """Validate a state sample received on ``key``.

    Parameters
    ----------
    key : str
        The sample's key expression; must be ``fieldgw/<field>/ugv/<ugv>/state``.
    payload : bytes
        The sample's payload (JSON).
    now_ns : int, optional
        The receiver's clock (``time.time_ns()``); a ``t_ns`` more than 5 s ahead is rejected.

    Returns
    -------
    UgvState
        With ``ugv`` set from the key and ``heading_deg`` normalised to [0, 360).

    Raises
    ------
    DecodeError
        ``bad_key``, ``bad_json``, ``not_object``, ``missing_field``, ``wrong_type``, ``nan``,
        ``out_of_range``, ``key_mismatch``, ``future``, ``too_large``. A ``status`` outside
        :data:`STATUSES` is *not* an error: the state is returned with the status as given
        (cut to :data:`MAX_STATUS_CHARS`); test it with :func:`is_known_status`.
    """
    _fid, ugv = _check_key(key, "state")
    st: UgvState = _decode(_DEC_STATE, payload)
    if st.ugv and st.ugv != ugv:
        raise DecodeError("key_mismatch", f"payload says ugv {st.ugv!r}, key says {ugv!r}")
    _check_time(st.t_ns, now_ns)
    _check_latlon(st.lat, st.lon)
    _check_num("heading_deg", st.heading_deg, -720.0, 720.0)
    _check_num("speed_mps", st.speed_mps, 0.0, _MAX_SPEED_MPS)
    _check_num("x_m", st.x_m, -1e7, 1e7)
    _check_num("y_m", st.y_m, -1e7, 1e7)
    if st.node is not None and st.node < 0:
        raise DecodeError("out_of_range", f"node = {st.node} must be >= 0 or null")
    _check_num("turn_radius_m", st.turn_radius_m, 0.0, 100.0)
    # An unknown status keeps the state (position and all), recorded as given: the receiver
    # counts it (``unknown_status``, see :func:`is_known_status`). Only its length is bounded.
    status = st.status if len(st.status) <= MAX_STATUS_CHARS else st.status[:MAX_STATUS_CHARS]
    heading = st.heading_deg % 360.0
    reason = st.reason if len(st.reason) <= MAX_REASON_CHARS else st.reason[:MAX_REASON_CHARS]
    refused = st.refused_node
    if refused is not None and refused < 0:
        raise DecodeError("out_of_range", f"refused_node = {refused} must be >= 0 or null")
    if refused is not None and status not in ("idle", "holding"):
        refused = None              # only a UGV standing still can have refused a move
    if refused is None and status in ("idle", "holding"):
        refused = refused_node_of(reason)
    return msgspec.structs.replace(st, ugv=ugv, heading_deg=heading, status=status,
                                   reason=reason, refused_node=refused)


def refused_node_of(reason: str) -> int | None:
    """The node a state's ``reason`` says was refused (``waypoint to node N refused: ...``,
    :data:`REFUSAL_PREFIX`), else None.

    >>> refused_node_of("waypoint to node 17 refused: a 90° turn needs 1.50 m")
    17
    >>> refused_node_of("mode changed to MANUAL (not by the bridge)") is None
    True
    """
    m = _REFUSAL_RE.match(reason)
    return int(m.group(1)) if m else None


def decode_waypoint(key: str, payload: bytes, now_ns: int | None = None) -> Waypoint:
    """Validate a waypoint sample received on ``key`` (the UGV side of :func:`decode_state`).

    Raises
    ------
    DecodeError
        As :func:`decode_state`.
    """
    _check_key(key, "waypoint")
    wp: Waypoint = _decode(_DEC_WAYPOINT, payload)
    _check_time(wp.t_ns, now_ns)
    _check_latlon(wp.lat, wp.lon)
    _check_num("x_m", wp.x_m, -1e7, 1e7)
    _check_num("y_m", wp.y_m, -1e7, 1e7)
    if wp.seq < 0 or wp.node < 0 or any(n < 0 for n in wp.path):
        raise DecodeError("out_of_range", "seq, node and path ids must be >= 0")
    if len(wp.path) > _MAX_PATH:
        raise DecodeError("out_of_range", f"path has {len(wp.path)} nodes > {_MAX_PATH}")
    return wp


def decode_plan(payload: bytes) -> Plan:
    """Validate a plan sample (for tools that watch ``fieldgw/<field>/plan``)."""
    plan: Plan = _decode(_DEC_PLAN, payload)
    _check_num("H", plan.H, -math.inf, math.inf)
    return plan


def decode_status(payload: bytes) -> Status:
    """Validate a status reply."""
    st: Status = _decode(_DEC_STATUS, payload)
    return st


def payload_schema(kind: Literal["waypoint", "state", "plan", "status"]) -> dict[str, Any]:
    """The JSON schema of a payload type (for the MCAP recorder's channel schemas).

    Examples
    --------
    >>> sorted(payload_schema("waypoint")["$defs"]["Waypoint"]["required"])[:3]
    ['lat', 'lon', 'node']
    """
    types: dict[str, type] = {"waypoint": Waypoint, "state": UgvState, "plan": Plan,
                              "status": Status}
    return msgspec.json.schema(types[kind])
