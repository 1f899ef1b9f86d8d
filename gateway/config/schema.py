"""The mission config's schema: one frozen :class:`msgspec.Struct` per ``[section]``.

The annotations carry each key's type and bounds (``msgspec.Meta``; its ``extra`` holds the
unit and a line for the docs), the defaults are the config's defaults. Parsing
(:mod:`gateway.config.read`), the error messages, ``--print-config`` and the key tables of
``docs/config.md`` (:func:`key_reference`) are all read from here.

Sections read as attributes (``cfg.gateway.ugv_speed_mps``) and as read-only mappings
(``cfg.gateway["ugv_speed_mps"]``, ``cfg.zenoh.get("mode")``, ``dict(cfg.zenoh)``); optional
keys that were not given are ``UNSET`` and left out of the mapping view.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import fields
from typing import Annotated, Any, Literal, get_args, get_origin, get_type_hints

import msgspec
from msgspec import UNSET, Meta, UnsetType

from gateway.config.toml_out import toml_value
from planner.model import Params

__all__ = ["Section", "MissionSection", "PlannerSection", "GatewaySection", "MavlinkSection",
           "ZenohSection", "ZenohTls", "ZenohUsrpwd", "RecordSection", "Ros2Section",
           "ConfigFile", "SECTIONS", "SUBSECTIONS", "DEFAULTS", "PLANNER_ALIASES", "DERIVED_KEYS", "PARAM_KEYS",
           "MAX_CONFIG_BYTES", "strip_type", "type_meta", "type_at", "fields_at",
           "describe_type", "key_reference", "show_value"]

MAX_CONFIG_BYTES = 1 << 20      # a mission config is a few hundred bytes; refuse anything huge


def _unit(unit: str, doc: str) -> dict[str, str]:
    return {"unit": unit, "doc": doc}


class Section(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A config section: attribute access plus a read-only mapping view of the keys set."""

    def __getitem__(self, key: str) -> Any:
        if key not in self.__struct_fields__:
            raise KeyError(key)
        v = getattr(self, key)
        if v is UNSET:
            raise KeyError(key)
        return v

    def get(self, key: str, default: Any = None) -> Any:
        """The value of ``key``, or ``default`` if the section has no such key (or it is unset)."""
        try:
            return self[key]
        except KeyError:
            return default

    def keys(self) -> list[str]:
        """The keys that have a value (unset optional keys are left out)."""
        return [k for k in self.__struct_fields__ if getattr(self, k) is not UNSET]

    def items(self) -> list[tuple[str, Any]]:
        return [(k, getattr(self, k)) for k in self.keys()]

    def values(self) -> list[Any]:
        return [getattr(self, k) for k in self.keys()]

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    def __len__(self) -> int:
        return len(self.keys())

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in self.keys()


# A section is read by zenoh_session and older call sites as a Mapping (isinstance checks).
Mapping.register(Section)


class MissionSection(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[mission]``: which field, which UGVs, how the field is covered."""

    field_id: Annotated[str, Meta(extra=_unit(
        "", "the `<field>` of the Zenoh keys: 1-64 of `A-Z a-z 0-9 _ . -`, starting with a "
            "letter or digit"))] = "demo"
    field: Annotated[str, Meta(max_length=4096, extra=_unit(
        "path", "the field file (GeoJSON), relative to the config's folder; may be empty "
                "when `rows_from_uav = true`"))] = "field.geojson"
    rows_from_uav: Annotated[bool, Meta(extra=_unit(
        "", "take the plant rows from the UAV's live survey instead of a field file"))] = False
    rows_wait_s: Annotated[float, Meta(gt=0, le=3600, extra=_unit(
        "s", "with `rows_from_uav`: the mission starts when the UAV reports the survey done, "
             "or after this long without a new row"))] = 30.0
    row_merge_iou: Annotated[float, Meta(ge=0, le=1, extra=_unit(
        "", "with `rows_from_uav`: two row detections overlapping by at least this "
            "intersection-over-union are one row"))] = 0.5
    min_row_confidence: Annotated[float, Meta(ge=0, le=1, extra=_unit(
        "", "with `rows_from_uav`: row detections below this confidence are "
            "ignored"))] = 0.5
    ugvs: Annotated[list[str], Meta(min_length=1, max_length=100, extra=_unit(
        "", "the UGV ids (same rule as `field_id`), 1 to 100, all different"))] = msgspec.field(
        default_factory=lambda: ["ugv1", "ugv2", "ugv3"])
    starts: Annotated[list[Annotated[int, Meta(ge=0, le=10_000_000)]], Meta(
        max_length=100, extra=_unit(
            "node ids", "one start node per UGV, all different; empty: the node nearest each "
                        "UGV's first reported position"))] = []
    mode: Annotated[Literal["complete", "greedy", "paper"], Meta(extra=_unit(
        "", "`complete`: routes within cells, every node visited; `greedy`: the one-step "
            "complete rule (for comparison); `paper`: the paper's rule as published"))] = \
        "complete"
    coverage: Annotated[Literal["nodes", "rows"], Meta(extra=_unit(
        "", "`nodes`: every corner node visited (the paper's objective); `rows`: every row "
            "box's long side driven"))] = "nodes"
    origin: Annotated[list[float], Meta(max_length=2, extra=_unit(
        "deg", "`[lat, lon]` of the local ENU frame; empty: from the field file"))] = []


class PlannerSection(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[planner]``: the coverage planner's parameters (the paper's Section 4 defaults)."""

    alpha: Annotated[float, Meta(ge=0, le=1e6, extra=_unit(
        "m", "obstacle weight scale (Eq. 1, 2)"))] = 5.0
    beta: Annotated[float, Meta(ge=0, le=1e6, extra=_unit(
        "m", "mud weight scale (Eq. 3)"))] = 1.0
    v0_mps: Annotated[float, Meta(gt=0, le=1000, extra=_unit(
        "m/s", "obstacle speed scale (Eq. 1, 2); alias `v0`"))] = 1.0
    lam: Annotated[float, Meta(ge=0, le=1e6, extra=_unit(
        "m", "turn penalty lambda (Eq. 4); alias `lambda`"))] = 0.1
    d0_m: Annotated[float, Meta(gt=0, le=1e4, extra=_unit(
        "m", "decay length of the look-ahead penalty (Eq. 2); alias `d0`"))] = 1.0
    n_lookahead: Annotated[int, Meta(ge=1, le=50, extra=_unit(
        "edges", "N of Eq. 2: edges ahead of a moving obstacle that are penalised; "
                 "alias `N`"))] = 3
    turn_deg: Annotated[float, Meta(ge=0, le=180, extra=_unit(
        "deg", "turns of at least this angle cost `lam`"))] = 90.0
    obstacle_snap_m: Annotated[float, Meta(ge=0, le=1000, extra=_unit(
        "m", "an obstacle further than this from every edge weighs nothing"))] = 2.0
    min_obstacle_speed_mps: Annotated[float, Meta(ge=0, le=100, extra=_unit(
        "m/s", "below this speed an obstacle has no direction (no look-ahead)"))] = 0.05
    clearance_m: Annotated[float, Meta(ge=0, le=1000, extra=_unit(
        "m", "nodes closer than this to an obstacle's predicted path are not entered"))] = 1.0
    tol_rel: Annotated[float, Meta(ge=0, le=0.1, extra=_unit(
        "", "relative tolerance of \"H strictly falls\" and of ties"))] = 1e-9
    route_budget_s: Annotated[float, Meta(gt=0, le=600, extra=_unit(
        "s", "time budget of the route solver per re-plan (mode `complete`)"))] = 2.0
    # Written by the gateway into recordings and --print-config: the effective values it
    # derives from [gateway]. Given by hand they must equal the derived ones.
    safety_horizon_s: Annotated[float, Meta(ge=0, le=3600, extra=_unit(
        "s", "derived, not set: the effective safety horizon (see `gateway.safety_horizon_s`)"
    ))] | UnsetType = UNSET
    ugv_speed_mps: Annotated[float, Meta(gt=0, le=100, extra=_unit(
        "m/s", "derived, not set: the UGV speed the planner times edges with (= "
               "`gateway.ugv_speed_mps`)"))] | UnsetType = UNSET


class GatewaySection(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[gateway]``: the running gateway's timing, safety and resource limits."""

    obstacle_ttl_s: Annotated[float, Meta(gt=0, le=3600, extra=_unit(
        "s", "a track not reported for this long expires (while the UAV link is up)"))] = 3.0
    max_obstacle_speed_mps: Annotated[float, Meta(gt=0, le=1000, extra=_unit(
        "m/s", "track reports implying a faster obstacle are rejected"))] = 15.0
    outside_margin_m: Annotated[float, Meta(ge=0, le=100_000, extra=_unit(
        "m", "tracks further than this outside the field are ignored"))] = 50.0
    hold_radius_m: Annotated[float, Meta(ge=0, le=10_000, extra=_unit(
        "m", "when the UAV link is lost, UGVs this close to a last-known obstacle "
             "hold"))] = 15.0
    ugv_speed_mps: Annotated[float, Meta(gt=0, le=100, extra=_unit(
        "m/s", "the UGVs' driving speed (times each edge for the safety horizon)"))] = 1.0
    ugv_turn_rate_dps: Annotated[float, Meta(ge=1, le=36_000, extra=_unit(
        "deg/s", "the UGVs' turn rate on the spot"))] = 90.0
    ugv_accel_mps2: Annotated[float, Meta(ge=0, le=100, extra=_unit(
        "m/s^2", "0: the UGVs reach their speed at once; > 0: their acceleration (and "
                 "braking), for the safety horizon"))] = 0.0
    safety_horizon_s: Annotated[float, Meta(ge=0, le=3600, extra=_unit(
        "s", "0: two half turns plus two re-plan periods; > 0: this horizon instead"))] = 0.0
    replan_period_s: Annotated[float, Meta(ge=0.01, le=60, extra=_unit(
        "s", "the planner steps at most this often (plus on every change)"))] = 0.5
    status_period_s: Annotated[float, Meta(ge=0.05, le=3600, extra=_unit(
        "s", "period of the status line, the console and `/gateway/status`"))] = 1.0
    max_duration_s: Annotated[float, Meta(ge=0, le=10_000_000, extra=_unit(
        "s", "0: no limit; > 0: the mission gives up after this long (exit 1)"))] = 0.0
    max_tracks: Annotated[int, Meta(ge=1, le=10_000, extra=_unit(
        "tracks", "obstacle tracks held at once; when full, the ones nearest the field are "
                  "kept and the others dropped, counted"))] = 64
    blocked_timeout_s: Annotated[float, Meta(gt=0, le=86_400, extra=_unit(
        "s", "a node no safe path reaches for this long is given up (logged); when only such "
             "nodes are left the mission ends, exit 1"))] = 300.0
    ugv_join_timeout_s: Annotated[float, Meta(ge=0, le=600, extra=_unit(
        "s", "the mission starts when every configured UGV has joined and reported a "
             "position and the UAV has been heard, or this long after the first UGV joined "
             "(the others join later)"))] = 10.0
    max_ugv_speed_mps: Annotated[float, Meta(gt=0, le=1000, extra=_unit(
        "m/s", "UGV states that jump faster than this are rejected (`rej_jump`); at least "
               "`ugv_speed_mps`"))] = 5.0
    hold_standoff_m: Annotated[float, Meta(ge=0, le=1, extra=_unit(
        "m", "a UGV told to hold within `planner.clearance_m` + this of the machinery "
             "stands this far back from its node, along the edge leading away (at most a "
             "quarter of it); 0: on the node"))] = 0.15




class MavlinkSection(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[mavlink]``: the link to the UAV and the gateway's own MAVLink identity."""

    url: Annotated[str, Meta(min_length=1, max_length=4096, extra=_unit(
        "", "`udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcp:HOST:PORT`, `tcpin:HOST:PORT`, "
            "`serial:DEVICE:BAUD` (or `/dev/ttyUSB0:57600`)"))] = "udpin:0.0.0.0:14550"
    uav_sysid: Annotated[int, Meta(ge=1, le=255, extra=_unit(
        "", "the UAV's MAVLink system id; frames from other systems are rejected"))] = 1
    signing_key_file: Annotated[str, Meta(max_length=4096, extra=_unit(
        "path", "MAVLink 2 signing key file (64 hex characters or a passphrase, one line); "
                "empty: signing off"))] = ""
    uav_timeout_s: Annotated[float, Meta(gt=0, le=3600, extra=_unit(
        "s", "the UAV link is lost after this long without a frame"))] = 5.0
    sysid: Annotated[int, Meta(ge=1, le=255, extra=_unit(
        "", "the gateway's own system id in its HEARTBEAT (not `uav_sysid`)"))] = 250
    compid: Annotated[int, Meta(ge=1, le=255, extra=_unit(
        "", "the gateway's component id (191: MAV_COMP_ID_ONBOARD_COMPUTER)"))] = 191
    heartbeat_hz: Annotated[float, Meta(ge=0.1, le=10, extra=_unit(
        "Hz", "rate of the gateway's HEARTBEAT (type MAV_TYPE_ONBOARD_CONTROLLER)"))] = 1.0

    @property
    def stream(self) -> bool:
        """The link is a byte stream (serial, TCP), not UDP datagrams."""
        return not self.url.startswith("udp")


_FilePath = Annotated[str, Meta(min_length=1, max_length=4096)]


class ZenohTls(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[zenoh.tls]``: certificate files (relative to the config's folder) and TLS options."""

    root_ca_certificate: Annotated[_FilePath, Meta(extra=_unit(
        "path", "the CA that signed the other side's certificate"))] | UnsetType = UNSET
    listen_certificate: Annotated[_FilePath, Meta(extra=_unit(
        "path", "this side's certificate on `tls/` listen endpoints"))] | UnsetType = UNSET
    listen_private_key: Annotated[_FilePath, Meta(extra=_unit(
        "path", "its private key"))] | UnsetType = UNSET
    connect_certificate: Annotated[_FilePath, Meta(extra=_unit(
        "path", "this side's certificate on `tls/` connect endpoints (mutual TLS)"))] | \
        UnsetType = UNSET
    connect_private_key: Annotated[_FilePath, Meta(extra=_unit(
        "path", "its private key"))] | UnsetType = UNSET
    enable_mtls: Annotated[bool, Meta(extra=_unit(
        "", "require a client certificate (mutual TLS)"))] | UnsetType = UNSET
    verify_name_on_connect: Annotated[bool, Meta(extra=_unit(
        "", "check the server certificate's name against the endpoint's host"))] | \
        UnsetType = UNSET
    close_link_on_expiration: Annotated[bool, Meta(extra=_unit(
        "", "close a link when its certificate expires"))] | UnsetType = UNSET


class ZenohUsrpwd(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[zenoh.usrpwd]``: user/password authentication."""

    user: Annotated[str, Meta(min_length=1, max_length=1024, extra=_unit(
        "", "the user this side logs in as"))] | UnsetType = UNSET
    password: Annotated[str, Meta(min_length=1, max_length=1024, extra=_unit(
        "", "its password"))] | UnsetType = UNSET
    dictionary_file: Annotated[_FilePath, Meta(extra=_unit(
        "path", "`user:password` lines, on the side that checks (the router)"))] | \
        UnsetType = UNSET


_Endpoints = Annotated[list[Annotated[str, Meta(min_length=1, max_length=1024)]],
                       Meta(max_length=64)]


class ZenohSection(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[zenoh]``: the gateway's Zenoh session (see docs/zenoh.md for the secure profile)."""

    mode: Annotated[Literal["peer", "client", "router"], Meta(extra=_unit(
        "", "`peer`, `client` (needs `connect`) or `router` (needs `listen`)"))] = "peer"
    listen: Annotated[_Endpoints, Meta(extra=_unit(
        "endpoints", "where the session listens, e.g. `tcp/127.0.0.1:7447` (port 0: any "
                     "free port)"))] = msgspec.field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: Annotated[_Endpoints, Meta(extra=_unit(
        "endpoints", "routers or peers to connect to"))] = []
    multicast_scouting: Annotated[bool, Meta(extra=_unit(
        "", "find peers by multicast (off: peers are connected explicitly)"))] = False
    lease_ms: Annotated[int, Meta(ge=100, le=3_600_000, extra=_unit(
        "ms", "the lease this session announces (peers notice it gone after it); unset: "
              "1000 (zenoh's own default, 10 s, would hide a frozen gateway)"))] | UnsetType = UNSET
    keep_alive: Annotated[int, Meta(ge=1, le=100, extra=_unit(
        "", "keep-alives per lease; unset: zenoh's default"))] | UnsetType = UNSET
    tls: Annotated[ZenohTls, Meta(extra=_unit(
        "table", "TLS certificates, see below"))] = msgspec.field(default_factory=ZenohTls)
    usrpwd: Annotated[ZenohUsrpwd, Meta(extra=_unit(
        "table", "user/password authentication, see below"))] = msgspec.field(
        default_factory=ZenohUsrpwd)
    access_control: Annotated[dict[str, Any], Meta(extra=_unit(
        "table", "zenoh's own access control (rules, subjects, policies), passed as "
                 "is"))] | UnsetType = UNSET
    config: Annotated[dict[str, Any], Meta(extra=_unit(
        "table", "any other zenoh config key (`\"a/b/c\" = value`), inserted last"))] = {}


class RecordSection(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[record]``: where the MCAP recording goes and what a failed write does."""

    dir: Annotated[str, Meta(min_length=1, max_length=4096, extra=_unit(
        "path", "folder of the recordings, relative to the config's folder"))] = "runs"
    on_error: Annotated[Literal["hold", "continue"], Meta(extra=_unit(
        "", "when the recording cannot be written: `hold` the UGVs and exit 1, or "
            "`continue` the mission unrecorded"))] = "hold"


_RosName = Annotated[str, Meta(max_length=256)]


class Ros2Section(Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[ros2]``: ROS 2 robots (Nav2 over rmw_zenoh) the gateway drives itself (docs/ros2.md)."""

    robots: Annotated[list[Annotated[str, Meta(max_length=512)]], Meta(
        max_length=100, extra=_unit(
            "", "the ROS 2 robots, each `UGV` or `UGV=/namespace` (namespace default `/UGV`); "
                "each UGV is one of `mission.ugvs`; empty: none"))] = []
    map_origin: Annotated[list[float], Meta(max_length=3, extra=_unit(
        "deg, m", "`[lat, lon]` or `[lat, lon, alt]` of the robots' `map` frame (WGS84, "
                  "ellipsoidal metres); required with `robots`"))] = []
    domain_id: Annotated[int, Meta(ge=0, le=232, extra=_unit(
        "", "the ROS domain; unset: `$ROS_DOMAIN_ID`, else 0 (the recording holds the value "
            "used)"))] | UnsetType = UNSET
    node_name: Annotated[_RosName, Meta(min_length=1, extra=_unit(
        "", "the gateway's node in the robots' ROS graph"))] = "fieldgw_gateway"
    node_namespace: Annotated[_RosName, Meta(extra=_unit(
        "", "its namespace"))] = "/"
    goal_topic: Annotated[_RosName, Meta(min_length=1, extra=_unit(
        "", "Nav2 goals (geometry_msgs/msg/PoseStamped), relative to each robot's namespace "
            "(a name starting with `/` as it is)"))] = "goal_pose"
    odom_topic: Annotated[_RosName, Meta(min_length=1, extra=_unit(
        "", "odometry (nav_msgs/msg/Odometry), relative as `goal_topic`"))] = "odom"
    fix_topic: Annotated[_RosName, Meta(min_length=1, extra=_unit(
        "", "GNSS fix (sensor_msgs/msg/NavSatFix), relative as `goal_topic`"))] = "fix"
    map_frame: Annotated[_RosName, Meta(min_length=1, extra=_unit(
        "", "the goals' frame (Nav2's global frame)"))] = "map"
    odom_yaw_deg: Annotated[float, Meta(ge=-360, le=360, extra=_unit(
        "deg", "yaw of the robots' `odom` frame in `map`, for odometry not given in "
               "`map`"))] = 0.0
    arrive_m: Annotated[float, Meta(gt=0, le=100, extra=_unit(
        "m", "a waypoint is reached when the odometry is this close"))] = 0.5
    odom_timeout_s: Annotated[float, Meta(gt=0, le=3600, extra=_unit(
        "s", "odometry older than this: the robot is lost"))] = 1.0
    rate_hz: Annotated[float, Meta(gt=0, le=100, extra=_unit(
        "Hz", "UGV states per second per robot"))] = 10.0
    mode: Annotated[Literal["peer", "client"], Meta(extra=_unit(
        "", "the ROS side's Zenoh session: `peer` as rmw_zenoh's, or `client` (all through "
            "the router)"))] = "peer"
    connect: Annotated[_Endpoints, Meta(min_length=1, extra=_unit(
        "endpoints", "the robots' Zenoh router (`rmw_zenohd`)"))] = msgspec.field(
        default_factory=lambda: ["tcp/localhost:7447"])
    listen: Annotated[_Endpoints, Meta(extra=_unit(
        "endpoints", "peer mode: where the ROS side listens, as rmw_zenoh's "
                     "`tcp/localhost:0`"))] = msgspec.field(
        default_factory=lambda: ["tcp/127.0.0.1:0"])


class ConfigFile(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The whole file: one table per section, each optional."""

    mission: MissionSection = msgspec.field(default_factory=MissionSection)
    planner: PlannerSection = msgspec.field(default_factory=PlannerSection)
    gateway: GatewaySection = msgspec.field(default_factory=GatewaySection)
    mavlink: MavlinkSection = msgspec.field(default_factory=MavlinkSection)
    zenoh: ZenohSection = msgspec.field(default_factory=ZenohSection)
    record: RecordSection = msgspec.field(default_factory=RecordSection)
    ros2: Ros2Section = msgspec.field(default_factory=Ros2Section)


SECTIONS: dict[str, type[Section]] = {
    "mission": MissionSection, "planner": PlannerSection, "gateway": GatewaySection,
    "mavlink": MavlinkSection, "zenoh": ZenohSection, "record": RecordSection,
    "ros2": Ros2Section}
SUBSECTIONS: dict[str, type[Section]] = {"zenoh.tls": ZenohTls, "zenoh.usrpwd": ZenohUsrpwd}

#: The defaults of every section, as plain values (what ``--print-config`` prints untouched).
DEFAULTS: dict[str, dict[str, Any]] = msgspec.to_builtins(ConfigFile())

PLANNER_ALIASES = {"lambda": "lam", "v0": "v0_mps", "d0": "d0_m", "N": "n_lookahead"}
DERIVED_KEYS = ("safety_horizon_s", "ugv_speed_mps")
# Params fields the [planner] section sets; the rest come from [mission] and [gateway].
PARAM_KEYS = tuple(f.name for f in fields(Params)
                    if f.name in PlannerSection.__struct_fields__ and f.name not in DERIVED_KEYS)


# -- introspection, for error messages and docs ---------------------------------------------

def show_value(v: Any) -> str:
    """A value as an error message shows it (cut at 60 characters)."""
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def fields_at(steps: list[str | int]) -> list[str]:
    cls: Any = ConfigFile
    for s in steps:
        if not isinstance(s, str):
            return []
        hints = get_type_hints(cls, include_extras=True)
        if s not in hints:
            return []
        cls = strip_type(hints[s])
    if isinstance(cls, type) and issubclass(cls, msgspec.Struct):
        return [f for f in cls.__struct_fields__]
    return []


def strip_type(tp: Any) -> Any:
    """The type without Annotated and without ``| UnsetType``."""
    while True:
        if get_origin(tp) is Annotated:
            tp = get_args(tp)[0]
            continue
        args = get_args(tp)
        if args and UnsetType in args:
            rest = [a for a in args if a is not UnsetType]
            if len(rest) == 1:
                tp = rest[0]
                continue
        return tp


def type_meta(tp: Any) -> list[Meta]:
    out: list[Meta] = []
    while True:
        if get_origin(tp) is Annotated:
            a = get_args(tp)
            out += [x for x in a[1:] if isinstance(x, Meta)]
            tp = a[0]
            continue
        args = get_args(tp)
        if args and UnsetType in args:
            rest = [a for a in args if a is not UnsetType]
            if len(rest) == 1:
                tp = rest[0]
                continue
        return out


def type_at(steps: list[str | int]) -> Any:
    tp: Any = ConfigFile
    for s in steps:
        base = strip_type(tp)
        if isinstance(s, str):
            if not (isinstance(base, type) and issubclass(base, msgspec.Struct)):
                return None
            hints = get_type_hints(base, include_extras=True)
            if s not in hints:
                return None
            tp = hints[s]
        else:
            if get_origin(base) is not list:
                return None
            tp = get_args(base)[0]
    return tp


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _bounds(metas: list[Meta]) -> str:
    parts: list[str] = []
    for strict, loose in (("gt", "ge"), ("lt", "le")):
        for attr, op in ((strict, "> " if strict == "gt" else "< "),
                         (loose, ">= " if loose == "ge" else "<= ")):
            v = next((getattr(m, attr) for m in metas if getattr(m, attr) is not None), None)
            if v is not None:
                parts.append(f"{op}{_num(v)}")
                break
    return " and ".join(parts)


def describe_type(tp: Any) -> str | None:
    """The allowed values of a schema type, in words (None: say msgspec's message)."""
    base = strip_type(tp)
    metas = type_meta(tp)
    if base is bool:
        return "true or false"
    if base is int:
        b = _bounds(metas)
        return "a whole number" + (f" {b}" if b else "")
    if base is float:
        b = _bounds(metas)
        return "a number" + (f" {b}" if b else "")
    if base is str:
        return "a string"
    if get_origin(base) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(base))
    if get_origin(base) is list:
        inner = describe_type(get_args(base)[0]) or "values"
        n = next((m.max_length for m in metas if m.max_length is not None), None)
        lo = next((m.min_length for m in metas if m.min_length is not None), None)
        size = f" of {lo} to {n}" if lo and n else (f" of at most {n}" if n else "")
        inner = inner.replace("a whole number", "whole numbers").replace(
            "a number", "numbers").replace("a string", "strings")
        return f"a list{size} {inner}" if size else f"a list of {inner}"
    if get_origin(base) is dict or (isinstance(base, type) and issubclass(base, msgspec.Struct)):
        return "a table"
    return None


def key_reference(section: str) -> list[tuple[str, str, str, str, str]]:
    """Rows (key, default, unit, bounds, description) of one section (``"mission"`` ...,
    ``"zenoh.tls"``, ``"zenoh.usrpwd"``), from the schema.

    ``docs/config.md`` is checked against these rows by the tests.
    """
    cls = SECTIONS.get(section) or SUBSECTIONS[section]
    hints = get_type_hints(cls, include_extras=True)
    defaults = msgspec.to_builtins(cls())
    rows = []
    for k in cls.__struct_fields__:
        tp = hints[k]
        extra: dict[str, str] = {}
        for m in type_meta(tp):
            extra.update(m.extra or {})
        default = toml_value(defaults[k]) if k in defaults and not isinstance(
            defaults[k], dict) else ("(unset)" if k not in defaults else "{}")
        rows.append((k, default, extra.get("unit", ""), describe_type(tp) or "",
                     extra.get("doc", "")))
    return rows
