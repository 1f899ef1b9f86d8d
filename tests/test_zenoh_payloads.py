"""Codecs of the Zenoh payloads: round trips, every rejection reason, and a fuzz property."""

from __future__ import annotations

import contextlib
import json
import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.errors import DecodeError, EncodeError
from adapters.zenoh_payloads import (
    MAX_FUTURE_NS,
    MAX_STATUS_CHARS,
    STATUSES,
    Plan,
    PlanUgv,
    UgvState,
    Waypoint,
    alive_key,
    alive_wildcard,
    decode_plan,
    decode_state,
    decode_status,
    decode_waypoint,
    encode_plan,
    encode_state,
    encode_status,
    encode_waypoint,
    gateway_alive_key,
    is_known_status,
    parse_status_key,
    parse_ugv_key,
    payload_schema,
    plan_key,
    state_key,
    status_key,
    waypoint_key,
)

NOW = 1_700_000_000_000_000_000
KEY = state_key("demo", "ugv1")
GOOD = {"t_ns": NOW, "lat": 38.5, "lon": -121.7, "heading_deg": 90.0, "speed_mps": 1.0,
        "node": 3, "status": "driving"}


def enc(d: dict) -> bytes:
    return json.dumps(d).encode()


def test_keys_and_parser() -> None:
    assert waypoint_key("demo", "ugv1") == "fieldgw/demo/ugv/ugv1/waypoint"
    assert alive_key("demo", "ugv1") == "fieldgw/demo/ugv/ugv1/alive"
    assert alive_wildcard("demo") == "fieldgw/demo/ugv/*/alive"
    assert plan_key("demo") == "fieldgw/demo/plan"
    assert status_key("demo") == "fieldgw/demo/status"
    for kind, fn in (("waypoint", waypoint_key), ("state", state_key), ("alive", alive_key)):
        assert parse_ugv_key(fn("f-1", "u.2")) == ("f-1", "u.2", kind)
    for bad in ("fieldgw/demo/plan", "fieldgw/demo/ugv/*/state", "fieldgw/demo/ugv/a/b/state",
                "x/demo/ugv/a/state", "fieldgw/demo/ugv/a/state/", ""):
        assert parse_ugv_key(bad) is None
    for bad_id in ("", "*", "a/b", "$x", "a b", "x" * 65, "-a"):
        with pytest.raises(EncodeError):
            state_key("demo", bad_id)


def test_state_round_trip_and_key_fills_ugv() -> None:
    s = UgvState(t_ns=NOW, lat=1.0, lon=2.0, heading_deg=45.0, speed_mps=0.5, node=None,
                 status="idle", x_m=1.5, y_m=-2.0)
    raw = encode_state(s)
    doc = json.loads(raw)
    assert doc["node"] is None and "ugv" not in doc      # null kept; empty ugv omitted
    back = decode_state(KEY, raw, NOW)
    assert back == msgspec.structs.replace(s, ugv="ugv1")
    assert decode_state(KEY, enc({**GOOD, "ugv": "ugv1", "extra": [1, 2]}), NOW).node == 3
    assert decode_state(KEY, enc({**GOOD, "heading_deg": -90}), NOW).heading_deg == 270.0


def test_waypoint_plan_status_round_trip() -> None:
    wp = Waypoint(seq=4, t_ns=NOW, node=12, lat=38.5, lon=-121.7, x_m=3.0, y_m=-1.0,
                  hold=False, path=(13, 14))
    assert decode_waypoint(waypoint_key("demo", "u"), encode_waypoint(wp), NOW) == wp
    plan = Plan(step=3, t_ns=NOW, H=12.5, mode="complete",
                ugvs=(PlanUgv("ugv1", 3, 20, 1.0, 2.0, 4),))
    assert decode_plan(encode_plan(plan)) == plan
    st_ = decode_status(encode_status({"t_ns": NOW, "counters": {"rx": 3}}))
    assert st_.counters == {"rx": 3} and st_.t_ns == NOW


@pytest.mark.parametrize("status", ["moving", "", "FAULT", "x" * 200, "\u00e9tat"])
def test_unknown_status_keeps_the_state(status: str) -> None:
    """One bad field must not drop the whole state: position, node and all are kept."""
    st = decode_state(KEY, enc({**GOOD, "status": status}), NOW)
    assert (st.lat, st.lon, st.node, st.speed_mps) == (38.5, -121.7, 3, 1.0)
    assert st.status == status[:MAX_STATUS_CHARS]
    assert not is_known_status(st.status)
    assert all(is_known_status(s) for s in STATUSES)
    assert {"idle", "driving", "holding", "fault", "manual", "starting", "unavailable"} == STATUSES


def test_gateway_and_status_keys() -> None:
    assert gateway_alive_key("north") == "fieldgw/north/gateway/alive"
    assert parse_status_key(status_key("f.2")) == "f.2"
    for bad in ("fieldgw/*/status", "fieldgw/a/b/status", "fieldgw/a/plan", "x/a/status"):
        assert parse_status_key(bad) is None
    with pytest.raises(EncodeError):
        gateway_alive_key("a/*")


@pytest.mark.parametrize(("doc", "reason"), [
    ({k: v for k, v in GOOD.items() if k != "lat"}, "missing_field"),
    ({**GOOD, "lat": "38.5"}, "wrong_type"),
    ({**GOOD, "node": 1.5}, "wrong_type"),
    ({**GOOD, "node": True}, "wrong_type"),
    ({**GOOD, "t_ns": 1.5}, "wrong_type"),
    ({**GOOD, "lat": 91.0}, "out_of_range"),
    ({**GOOD, "lon": -181}, "out_of_range"),
    ({**GOOD, "speed_mps": -1}, "out_of_range"),
    ({**GOOD, "node": -1}, "out_of_range"),
    ({**GOOD, "t_ns": 0}, "out_of_range"),
    ({**GOOD, "t_ns": NOW + MAX_FUTURE_NS + 1}, "future"),
    ({**GOOD, "ugv": "ugv2"}, "key_mismatch"),
])
def test_state_rejections(doc: dict, reason: str) -> None:
    with pytest.raises(DecodeError) as ei:
        decode_state(KEY, enc(doc), NOW)
    assert ei.value.reason == reason


@pytest.mark.parametrize(("raw", "reason"), [
    (b"", "bad_json"), (b"{", "bad_json"), (b"[1,2]", "not_object"), (b"null", "not_object"),
    (b'{"t_ns": NaN}', "bad_json"), (b"\xff\xfe", "bad_json"),
    (enc({**GOOD, "lat": 1}).replace(b'"lat": 1', b'"lat": 1e999'), "nan"),
    (b" " * 70_000, "too_large"),
])
def test_state_rejects_raw(raw: bytes, reason: str) -> None:
    with pytest.raises(DecodeError) as ei:
        decode_state(KEY, raw, NOW)
    assert ei.value.reason == reason


def test_state_on_wrong_key_is_rejected() -> None:
    for key in (waypoint_key("demo", "ugv1"), "fieldgw/demo/plan", "other"):
        with pytest.raises(DecodeError) as ei:
            decode_state(key, enc(GOOD), NOW)
        assert ei.value.reason == "bad_key"


def test_encoders_refuse_non_finite() -> None:
    with pytest.raises(EncodeError):
        encode_waypoint(Waypoint(seq=1, t_ns=NOW, node=1, lat=math.nan, lon=0.0, x_m=0, y_m=0))
    with pytest.raises(EncodeError):
        encode_waypoint(Waypoint(seq=1, t_ns=NOW, node=-1, lat=0.0, lon=0.0, x_m=0, y_m=0))
    with pytest.raises(EncodeError):
        encode_state(UgvState(t_ns=NOW, lat=0.0, lon=0.0, heading_deg=math.inf, speed_mps=0,
                              node=None, status="idle"))
    with pytest.raises(EncodeError):
        encode_status({"x": object()})


def test_schemas() -> None:
    for kind in ("waypoint", "state", "plan", "status"):
        sch = payload_schema(kind)  # type: ignore[arg-type]
        json.dumps(sch)
        assert "$defs" in sch
    req = payload_schema("state")["$defs"]["UgvState"]["required"]
    assert set(req) == {"t_ns", "lat", "lon", "heading_deg", "speed_mps", "node", "status"}


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids,
                                                              max_size=4),
    max_leaves=20)
near_state = st.fixed_dictionaries(
    {}, optional={k: json_values | st.just(v) for k, v in GOOD.items()})


@settings(max_examples=400, deadline=None)
@given(st.one_of(json_values.map(lambda v: json.dumps(v).encode()),
                 near_state.map(enc), st.binary(max_size=64)))
def test_fuzz_decode_state_only_decode_errors(raw: bytes) -> None:
    """Random JSON either decodes to a valid state or raises DecodeError, never anything else."""
    try:
        s = decode_state(KEY, raw, NOW)
    except DecodeError as e:
        assert e.reason
        return
    assert s.ugv == "ugv1" and 0 <= s.heading_deg < 360
    assert isinstance(s.status, str) and len(s.status) <= MAX_STATUS_CHARS
    assert math.isfinite(s.lat) and -90 <= s.lat <= 90 and s.speed_mps >= 0
    assert decode_state(KEY, encode_state(s), NOW) == s


@settings(max_examples=200, deadline=None)
@given(json_values.map(lambda v: json.dumps(v).encode()) | st.binary(max_size=64))
def test_fuzz_decode_waypoint_only_decode_errors(raw: bytes) -> None:
    with contextlib.suppress(DecodeError):
        decode_waypoint(waypoint_key("demo", "u"), raw, NOW)


# -- refused moves (docs/zenoh.md, "Refused moves") ------------------------------------------


def test_a_refusal_comes_from_the_field_or_from_the_documented_reason() -> None:
    why = "waypoint to node 17 refused: a 90° turn needs 1.50 m beside the lattice line"
    st = decode_state(KEY, enc({**GOOD, "status": "idle", "node": 3, "reason": why}), NOW)
    assert st.refused_node == 17 and st.reason == why
    st = decode_state(KEY, enc({**GOOD, "status": "holding", "refused_node": 4,
                                "reason": "turn too tight"}), NOW)
    assert st.refused_node == 4
    # older senders: no field, no such reason -> none; a driving UGV refused nothing
    assert decode_state(KEY, enc({**GOOD, "status": "idle"}), NOW).refused_node is None
    assert decode_state(KEY, enc({**GOOD, "status": "driving", "reason": why}),
                        NOW).refused_node is None
    assert decode_state(KEY, enc({**GOOD, "status": "idle", "reason": "x " + why}),
                        NOW).refused_node is None
    # and it round-trips (the gateway records the decoded state)
    assert b"refused_node" not in encode_state(decode_state(KEY, enc(GOOD), NOW))
    back = decode_state(KEY, encode_state(st), NOW)
    assert back.refused_node == 4


@pytest.mark.parametrize(("value", "reason"), [(-1, "out_of_range"), ("4", "wrong_type"),
                                                (1.5, "wrong_type"), (True, "wrong_type")])
def test_a_bad_refused_node_is_rejected(value: object, reason: str) -> None:
    with pytest.raises(DecodeError) as ei:
        decode_state(KEY, enc({**GOOD, "status": "idle", "refused_node": value}), NOW)
    assert ei.value.reason == reason
