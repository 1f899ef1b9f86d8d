"""Every MCAP channel name and every Zenoh key the gateway uses, in one place.

The recording layout (channels, schemas, encodings) is documented for users in docs/mcap.md;
the Zenoh key space in docs/zenoh.md. Use these names instead of string literals so a rename
is one edit.

MCAP channels
-------------
>>> zenoh_topic("in", "fieldgw/demo/ugv/ugv1/state")
'/zenoh/in/fieldgw/demo/ugv/ugv1/state'
>>> viz_ugv_topic("ugv1")
'/viz/ugv/ugv1'

Zenoh keys
----------
>>> state_key("demo", "ugv1")
'fieldgw/demo/ugv/ugv1/state'
>>> ugv_wildcard("demo", "alive")
'fieldgw/demo/ugv/*/alive'
"""

from __future__ import annotations

import re
from typing import Literal

from adapters.errors import EncodeError

__all__ = [
    # MCAP channels
    "TOPIC_MAVLINK",
    "TOPIC_UAV_STATE",
    "TOPIC_OBSTACLES",
    "TOPIC_TERRAIN",
    "TOPIC_ROWS",
    "TOPIC_HOTSPOTS",
    "TOPIC_PLANNER_STEP",
    "TOPIC_PLANNER_ROUTES",
    "TOPIC_GATEWAY_EVENTS",
    "TOPIC_SURVEY_STATUS",
    "TOPIC_VIZ_FIELD",
    "TOPIC_VIZ_OBSTACLES",
    "VIZ_UGV_PREFIX",
    "ZENOH_PREFIX",
    "ZENOH_IN_PREFIX",
    "ZENOH_OUT_PREFIX",
    "ATTACHMENT_FIELD",
    "METADATA_MISSION",
    "METADATA_RESUMED_FROM",
    "zenoh_topic",
    "viz_ugv_topic",
    "ugv_state_topic",
    "ugv_alive_topic",
    "ugv_waypoint_topic",
    "GATEWAY_TOPIC_ROOTS",
    "is_gateway_topic",
    # Zenoh keys
    "KEY_ROOT",
    "UgvKeyKind",
    "check_id",
    "field_prefix",
    "waypoint_key",
    "state_key",
    "alive_key",
    "gateway_alive_key",
    "ugv_wildcard",
    "alive_wildcard",
    "plan_key",
    "status_key",
    "field_wildcard",
    "STATUS_WILDCARD",
    "parse_ugv_key",
    "parse_status_key",
]

# --------------------------------------------------------------------------------------------
# MCAP channels

TOPIC_MAVLINK = "/mavlink/in"
"""Raw MAVLink frames from the UAV link (message encoding ``mavlink``)."""
TOPIC_UAV_STATE = "/uav/state"
TOPIC_OBSTACLES = "/obstacles"
TOPIC_TERRAIN = "/terrain"
TOPIC_ROWS = "/rows"
TOPIC_HOTSPOTS = "/hotspots"
TOPIC_PLANNER_STEP = "/planner/step"
"""One JSON record per planner step (inputs and decisions)."""
TOPIC_PLANNER_ROUTES = "/planner/routes"
"""Route plans as computed (``RoutePlan.to_json``), so replay feeds them back."""
TOPIC_GATEWAY_EVENTS = "/gateway/events"
"""Timer ticks and plan completions the mission core needs for whole-gateway replay."""
TOPIC_SURVEY_STATUS = "/survey/status"
"""Live-survey progress (``adapters.events.SurveyStatus``)."""
TOPIC_VIZ_FIELD = "/viz/field"
TOPIC_VIZ_OBSTACLES = "/viz/obstacles"
VIZ_UGV_PREFIX = "/viz/ugv/"
ZENOH_PREFIX = "/zenoh/"
ZENOH_IN_PREFIX = "/zenoh/in/"
ZENOH_OUT_PREFIX = "/zenoh/out/"

ATTACHMENT_FIELD = "field.geojson"
"""Name of the attachment holding the mission's field file."""
METADATA_MISSION = "mission"
METADATA_RESUMED_FROM = "resumed_from"


GATEWAY_TOPIC_ROOTS = frozenset(t.split("/")[1] for t in (
    TOPIC_MAVLINK, TOPIC_UAV_STATE, TOPIC_OBSTACLES, TOPIC_TERRAIN, TOPIC_ROWS, TOPIC_HOTSPOTS,
    TOPIC_PLANNER_STEP, TOPIC_PLANNER_ROUTES, TOPIC_GATEWAY_EVENTS, TOPIC_SURVEY_STATUS,
    TOPIC_VIZ_FIELD, VIZ_UGV_PREFIX, ZENOH_PREFIX))
"""First names of the gateway's own channels (``mavlink``, ``planner``, ``zenoh``...): a ROS 2
topic recorded in the same file (``/ugv1/odom``) may not start with one."""


def is_gateway_topic(topic: str) -> bool:
    """Whether ``topic`` lies among the gateway's own channels (a ROS topic must not).

    >>> is_gateway_topic("/planner/step"), is_gateway_topic("/zenoh/x"), is_gateway_topic("/ugv1/odom")
    (True, True, False)
    """
    return topic.strip("/").split("/")[0] in GATEWAY_TOPIC_ROOTS


def zenoh_topic(direction: str, key: str) -> str:
    """The MCAP channel of a Zenoh sample: ``/zenoh/<direction>/<key>``."""
    return f"{ZENOH_PREFIX}{direction}/{key.strip('/')}"


def viz_ugv_topic(ugv: str) -> str:
    """``/viz/ugv/<ugv>``: one UGV's position as ``foxglove.LocationFix``."""
    return VIZ_UGV_PREFIX + ugv


def ugv_state_topic(field_id: str, ugv: str) -> str:
    """``/zenoh/in/fieldgw/<field>/ugv/<ugv>/state``."""
    return zenoh_topic("in", state_key(field_id, ugv))


def ugv_alive_topic(field_id: str, ugv: str) -> str:
    """``/zenoh/in/fieldgw/<field>/ugv/<ugv>/alive``."""
    return zenoh_topic("in", alive_key(field_id, ugv))


def ugv_waypoint_topic(field_id: str, ugv: str) -> str:
    """``/zenoh/out/fieldgw/<field>/ugv/<ugv>/waypoint``."""
    return zenoh_topic("out", waypoint_key(field_id, ugv))


# --------------------------------------------------------------------------------------------
# Zenoh keys

KEY_ROOT = "fieldgw"
UgvKeyKind = Literal["waypoint", "state", "alive"]

_ID = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"
_ID_RE = re.compile(rf"^{_ID}$")
_UGV_KEY_RE = re.compile(rf"^{KEY_ROOT}/({_ID})/ugv/({_ID})/(waypoint|state|alive)$")


def check_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a usable key chunk (field id or UGV id), else raise.

    An id is 1-64 characters of letters, digits, ``_``, ``.``, ``-``, starting with a letter
    or digit, so it can never widen a key expression (no ``*``, ``$``, ``/``).

    Raises
    ------
    EncodeError
        The id cannot be put in a key.
    """
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise EncodeError(f"{what} {value!r} is not a valid key chunk (1-64 of A-Z a-z 0-9 _ . -,"
                          " starting with a letter or digit)")
    return value


def field_prefix(field_id: str) -> str:
    """``fieldgw/<field>``."""
    return f"{KEY_ROOT}/{check_id(field_id, 'field id')}"


def _ugv_key(field_id: str, ugv: str, kind: str) -> str:
    return f"{field_prefix(field_id)}/ugv/{check_id(ugv, 'UGV id')}/{kind}"


def waypoint_key(field_id: str, ugv: str) -> str:
    """``fieldgw/<field>/ugv/<ugv>/waypoint``."""
    return _ugv_key(field_id, ugv, "waypoint")


def state_key(field_id: str, ugv: str) -> str:
    """``fieldgw/<field>/ugv/<ugv>/state``."""
    return _ugv_key(field_id, ugv, "state")


def alive_key(field_id: str, ugv: str) -> str:
    """``fieldgw/<field>/ugv/<ugv>/alive`` (the liveliness token)."""
    return _ugv_key(field_id, ugv, "alive")


def gateway_alive_key(field_id: str) -> str:
    """``fieldgw/<field>/gateway/alive``: the gateway's own liveliness token."""
    return f"{field_prefix(field_id)}/gateway/alive"


def ugv_wildcard(field_id: str, kind: UgvKeyKind) -> str:
    """``fieldgw/<field>/ugv/*/<kind>``: that key of every UGV."""
    return f"{field_prefix(field_id)}/ugv/*/{kind}"


def alive_wildcard(field_id: str) -> str:
    """``fieldgw/<field>/ugv/*/alive``: every UGV's token (the gateway's roster subscription)."""
    return ugv_wildcard(field_id, "alive")


def plan_key(field_id: str) -> str:
    """``fieldgw/<field>/plan``."""
    return f"{field_prefix(field_id)}/plan"


def status_key(field_id: str) -> str:
    """``fieldgw/<field>/status``."""
    return f"{field_prefix(field_id)}/status"


def field_wildcard(field_id: str) -> str:
    """``fieldgw/<field>/**``: every key of one field."""
    return f"{field_prefix(field_id)}/**"


STATUS_WILDCARD = f"{KEY_ROOT}/*/status"
"""Every field's status queryable (``fieldgw status``)."""
_STATUS_KEY_RE = re.compile(rf"^{KEY_ROOT}/({_ID})/status$")


def parse_status_key(key: str) -> str | None:
    """The ``<field>`` of a ``fieldgw/<field>/status`` key, else None.

    Examples
    --------
    >>> parse_status_key("fieldgw/north-1/status")
    'north-1'
    >>> parse_status_key("fieldgw/a/b/status") is None
    True
    """
    m = _STATUS_KEY_RE.match(str(key))
    return m.group(1) if m else None


def parse_ugv_key(key: str) -> tuple[str, str, UgvKeyKind] | None:
    """Split a per-UGV key into ``(field_id, ugv, kind)``; None if it is not one.

    Examples
    --------
    >>> parse_ugv_key("fieldgw/demo/ugv/u-2/waypoint")
    ('demo', 'u-2', 'waypoint')
    >>> parse_ugv_key("fieldgw/demo/plan") is None
    True
    """
    m = _UGV_KEY_RE.match(str(key))
    if m is None:
        return None
    return m.group(1), m.group(2), m.group(3)  # type: ignore[return-value]
