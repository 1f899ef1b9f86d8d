"""The mission config (TOML): one schema for parsing, defaults, errors and ``--print-config``.

Each ``[section]`` of the file is a frozen :class:`msgspec.Struct` below; its annotations carry
the type and the bounds of every key, its defaults are the config's defaults, and
:func:`render_config` prints what the same schema serialises. Every key, its default, unit and
bounds are listed for users in ``docs/config.md`` (a test keeps that page and this schema in
step).

Sections read as attributes (``cfg.gateway.ugv_speed_mps``) and, for older call sites, as
read-only mappings (``cfg.gateway["ugv_speed_mps"]``, ``cfg.zenoh.get("mode")``).

:func:`load_config` checks everything before anything is opened: the types and bounds of every
key, the ids, the MAVLink URL (host and port), the signing key file (read, never written), the
whole ``[zenoh]`` table (endpoints, lease, TLS files, credentials, access control and raw zenoh
keys, by building a ``zenoh.Config`` without opening a session). It opens no socket and writes
no file. Every problem is one :class:`~planner.errors.InputError` naming the file, the key and
the problem (``fieldgw`` exits 2).
"""

from __future__ import annotations

import ipaddress
import json
import math
import os
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin, get_type_hints

import msgspec
from msgspec import UNSET, Meta, UnsetType

from planner.errors import InputError
from planner.model import Params

__all__ = ["MissionConfig", "load_config", "parse_config", "render_config", "DEFAULTS",
           "ConfigFile", "MissionSection", "PlannerSection", "GatewaySection", "MavlinkSection",
           "ZenohSection", "ZenohTls", "ZenohUsrpwd", "RecordSection", "SECTIONS",
           "params_from_recording", "MAX_CONFIG_BYTES", "key_reference"]

MAX_CONFIG_BYTES = 1 << 20      # a mission config is a few hundred bytes; refuse anything huge
_MAX_RAW_DEPTH = 16             # nesting of the free-form zenoh tables
_MAX_RAW_ITEMS = 1000           # values in the free-form zenoh tables
_I64 = 2 ** 63


def _unit(unit: str, doc: str) -> dict[str, str]:
    return {"unit": unit, "doc": doc}


class _Section(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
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
Mapping.register(_Section)


class MissionSection(_Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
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
        "s", "with `rows_from_uav`: how long to wait for the survey before the mission "
             "starts"))] = 30.0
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


class PlannerSection(_Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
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


class GatewaySection(_Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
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
    safety_horizon_s: Annotated[float, Meta(ge=0, le=3600, extra=_unit(
        "s", "0: two half turns plus two re-plan periods; > 0: this horizon instead"))] = 0.0
    replan_period_s: Annotated[float, Meta(ge=0.01, le=60, extra=_unit(
        "s", "the planner steps at most this often (plus on every change)"))] = 0.5
    status_period_s: Annotated[float, Meta(ge=0.05, le=3600, extra=_unit(
        "s", "period of the status line, the console and `/gateway/status`"))] = 1.0
    max_duration_s: Annotated[float, Meta(ge=0, le=10_000_000, extra=_unit(
        "s", "0: no limit; > 0: the mission gives up after this long (exit 1)"))] = 0.0
    max_tracks: Annotated[int, Meta(ge=1, le=10_000, extra=_unit(
        "tracks", "tracks kept at once; a new track beyond the cap is dropped and "
                  "counted"))] = 64
    blocked_timeout_s: Annotated[float, Meta(gt=0, le=86_400, extra=_unit(
        "s", "a node blocked this long is given up for the mission and reported"))] = 300.0
    max_ugv_speed_mps: Annotated[float, Meta(gt=0, le=1000, extra=_unit(
        "m/s", "UGV states that jump faster than this are rejected (`rej_jump`); at least "
               "`ugv_speed_mps`"))] = 5.0


_LINK_SCHEMES = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:", "serial:")


class MavlinkSection(_Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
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


_FilePath = Annotated[str, Meta(min_length=1, max_length=4096)]


class ZenohTls(_Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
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


class ZenohUsrpwd(_Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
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


class ZenohSection(_Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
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
              "zenoh's default"))] | UnsetType = UNSET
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


class RecordSection(_Section, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[record]``: where the MCAP recording goes and what a failed write does."""

    dir: Annotated[str, Meta(min_length=1, max_length=4096, extra=_unit(
        "path", "folder of the recordings, relative to the config's folder"))] = "runs"
    on_error: Annotated[Literal["hold", "continue"], Meta(extra=_unit(
        "", "when the recording cannot be written: `hold` the UGVs and exit 1, or "
            "`continue` the mission unrecorded"))] = "hold"


class ConfigFile(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The whole file: one table per section, each optional."""

    mission: MissionSection = msgspec.field(default_factory=MissionSection)
    planner: PlannerSection = msgspec.field(default_factory=PlannerSection)
    gateway: GatewaySection = msgspec.field(default_factory=GatewaySection)
    mavlink: MavlinkSection = msgspec.field(default_factory=MavlinkSection)
    zenoh: ZenohSection = msgspec.field(default_factory=ZenohSection)
    record: RecordSection = msgspec.field(default_factory=RecordSection)


SECTIONS: dict[str, type[_Section]] = {
    "mission": MissionSection, "planner": PlannerSection, "gateway": GatewaySection,
    "mavlink": MavlinkSection, "zenoh": ZenohSection, "record": RecordSection}
_SUBSECTIONS: dict[str, type[_Section]] = {"zenoh.tls": ZenohTls, "zenoh.usrpwd": ZenohUsrpwd}

#: The defaults of every section, as plain values (what ``--print-config`` prints untouched).
DEFAULTS: dict[str, dict[str, Any]] = msgspec.to_builtins(ConfigFile())

_PLANNER_ALIASES = {"lambda": "lam", "v0": "v0_mps", "d0": "d0_m", "N": "n_lookahead"}
_DERIVED = ("safety_horizon_s", "ugv_speed_mps")
# Params fields the [planner] section sets; the rest come from [mission] and [gateway].
_PARAM_KEYS = tuple(f.name for f in fields(Params)
                    if f.name in PlannerSection.__struct_fields__ and f.name not in _DERIVED)


@dataclass(frozen=True)
class MissionConfig:
    """The effective mission config.

    ``params`` are the planner parameters the gateway runs with: ``[planner]``, the mode of
    ``[mission]``, and the safety horizon and UGV speed derived from ``[gateway]``.
    """

    source: str
    base_dir: Path
    field_id: str
    field: str
    rows_from_uav: bool
    rows_wait_s: float
    ugvs: tuple[str, ...]
    starts: tuple[int, ...]
    mode: str
    origin: tuple[float, float] | None
    params: Params
    gateway: GatewaySection
    mavlink: MavlinkSection
    zenoh: ZenohSection
    record_dir: Path
    mission: MissionSection
    planner: PlannerSection
    record: RecordSection

    @property
    def coverage(self) -> str:
        """``"nodes"`` or ``"rows"`` (``[mission] coverage``)."""
        return self.mission.coverage

    @property
    def raw(self) -> dict[str, dict[str, Any]]:
        """The effective config as plain TOML values (what :func:`render_config` prints)."""
        return _effective_doc(self)

    def path(self, p: str) -> Path:
        """A path of the config, relative to the config file's folder."""
        q = Path(p).expanduser()
        return q if q.is_absolute() else self.base_dir / q


# -- reading ----------------------------------------------------------------------------------

def load_config(path: str | Path | None) -> MissionConfig:
    """Read and validate a mission config file (None: all defaults).

    Parameters
    ----------
    path : str or Path or None
        The TOML file. Relative paths inside it are taken from its folder.

    Returns
    -------
    MissionConfig

    Raises
    ------
    InputError
        One line naming the file, the key and the problem. Nothing has been opened for
        writing and no socket exists.
    """
    if path is None:
        return parse_config({}, "<defaults>", Path.cwd())
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as e:
        raise InputError(str(p), "", f"cannot read: {e.strerror or e}") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise InputError(str(p), "", f"larger than {MAX_CONFIG_BYTES // 1024} KiB: not a "
                         "mission config")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(str(p), f"byte {e.start}", "not UTF-8 text") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(str(p), "", f"not valid TOML: {e}") from None
    except RecursionError:
        raise InputError(str(p), "", "not valid TOML: nested too deeply") from None
    return parse_config(doc, str(p), p.resolve().parent)


def parse_config(doc: Mapping[str, Any], source: str, base_dir: Path,
                 check_files: bool = True) -> MissionConfig:
    """Validate a parsed mission config (a TOML document as a dict).

    Parameters
    ----------
    doc : mapping
        The document, as :func:`tomllib.loads` returns it.
    source : str
        The file's name, for error messages.
    base_dir : Path
        The folder relative paths are taken from.
    check_files : bool
        Check the signing key, TLS and credential files (False to read a recorded config on
        another machine).

    Raises
    ------
    InputError
        The first problem found, naming ``source`` and the key.
    """
    if not isinstance(doc, Mapping):
        raise InputError(source, "", "must be a TOML document of tables")
    for sec, val in doc.items():
        if sec not in SECTIONS:
            raise InputError(source, f"[{sec}]", f"unknown section (known: "
                             f"{', '.join(SECTIONS)})")
        if not isinstance(val, Mapping):
            raise InputError(source, f"key {sec}", "must be a table")
    d = {k: dict(v) for k, v in doc.items()}
    written: dict[str, str] = {}
    if "planner" in d:
        d["planner"], written = _planner_aliases(d["planner"], source)
    try:
        cf = _convert(d, source)
    except InputError as e:
        k = e.where.removeprefix("key planner.")
        if e.where.startswith("key planner.") and k in written:
            raise InputError(source, f"key planner.{written[k]}", e.problem) from None
        raise
    return _build(cf, source, base_dir, check_files)


def _planner_aliases(pl: dict[str, Any], source: str) -> tuple[dict[str, Any], dict[str, str]]:
    """``[planner]`` with the paper's names (``lambda``, ``N``...) replaced by the keys, and
    which key was written under which alias (for error messages)."""
    out: dict[str, Any] = {}
    written: dict[str, str] = {}
    for k, v in pl.items():
        name = _PLANNER_ALIASES.get(k, k)
        if name in out:
            raise InputError(source, f"key planner.{k}", f"given twice (as {name} too)")
        if name not in PlannerSection.__struct_fields__ and name in GatewaySection.__struct_fields__:
            raise InputError(source, f"key planner.{k}", "belongs in [gateway]")
        out[name] = v
        if name != k:
            written[name] = k
    return out, written


def _convert(d: dict[str, Any], source: str) -> ConfigFile:
    try:
        return msgspec.convert(d, ConfigFile, strict=True)
    except msgspec.ValidationError as e:
        where, problem = _explain(str(e), d)
        raise InputError(source, where, problem) from None
    except RecursionError:
        raise InputError(source, "", "nested too deeply") from None


_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)
_STEP = re.compile(r"\.([A-Za-z0-9_\-]+)|\[(\d+)\]|\[(\"[^\"]*\")\]")


def _explain(msg: str, d: dict[str, Any]) -> tuple[str, str]:
    """A msgspec validation error as (``key a.b``, problem in words)."""
    m = _AT.match(msg)
    assert m is not None
    text, path = m.group("msg"), m.group("path") or ""
    steps: list[str | int] = []
    for mt in _STEP.finditer(path):
        if mt.group(1) is not None:
            steps.append(mt.group(1))
        elif mt.group(2) is not None:
            steps.append(int(mt.group(2)))
        else:
            steps.append(json.loads(mt.group(3)))
    unknown = re.match(r"Object contains unknown field `(.*)`", text)
    if unknown:
        steps.append(unknown.group(1))
    key = ""
    for s in steps:
        key += f"[{s}]" if isinstance(s, int) else (f".{s}" if key else str(s))
    where = f"key {key}" if key else ""
    if unknown:
        known = _fields_at(steps[:-1])
        return where, f"unknown key (known: {', '.join(known)})" if known else "unknown key"
    value: Any = d
    try:
        for s in steps:
            value = value[s]
    except (KeyError, IndexError, TypeError):
        return where, text
    tp = _type_at(steps)
    want = _describe(tp) if tp is not None else None
    if want is None:
        return where, text
    return where, f"must be {want}, not {_show(value)}"


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _fields_at(steps: list[str | int]) -> list[str]:
    cls: Any = ConfigFile
    for s in steps:
        if not isinstance(s, str):
            return []
        hints = get_type_hints(cls, include_extras=True)
        if s not in hints:
            return []
        cls = _strip(hints[s])
    if isinstance(cls, type) and issubclass(cls, msgspec.Struct):
        return [f for f in cls.__struct_fields__]
    return []


def _strip(tp: Any) -> Any:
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


def _metas(tp: Any) -> list[Meta]:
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


def _type_at(steps: list[str | int]) -> Any:
    tp: Any = ConfigFile
    for s in steps:
        base = _strip(tp)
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


def _describe(tp: Any) -> str | None:
    """The allowed values of a schema type, in words (None: say msgspec's message)."""
    base = _strip(tp)
    metas = _metas(tp)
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
        inner = _describe(get_args(base)[0]) or "values"
        n = next((m.max_length for m in metas if m.max_length is not None), None)
        lo = next((m.min_length for m in metas if m.min_length is not None), None)
        size = f" of {lo} to {n}" if lo and n else (f" of at most {n}" if n else "")
        inner = inner.replace("a whole number", "whole numbers").replace(
            "a number", "numbers").replace("a string", "strings")
        return f"a list{size} {inner}" if size else f"a list of {inner}"
    if get_origin(base) is dict or (isinstance(base, type) and issubclass(base, msgspec.Struct)):
        return "a table"
    return None


# -- cross-key checks -------------------------------------------------------------------------

def _build(cf: ConfigFile, source: str, base_dir: Path, check_files: bool) -> MissionConfig:
    from adapters.errors import AdapterError
    from adapters.zenoh_payloads import check_id

    def bad(key: str, problem: str) -> InputError:
        return InputError(source, f"key {key}", problem)

    m, g, mv, rec = cf.mission, cf.gateway, cf.mavlink, cf.record
    try:
        check_id(m.field_id, "field_id")
    except AdapterError as e:
        raise bad("mission.field_id", str(e)) from None
    for i, u in enumerate(m.ugvs):
        try:
            check_id(u, "UGV id")
        except AdapterError as e:
            raise bad(f"mission.ugvs[{i}]", str(e)) from None
    if len(set(m.ugvs)) != len(m.ugvs):
        raise bad("mission.ugvs", "two UGVs share one id")
    if m.starts and len(m.starts) != len(m.ugvs):
        raise bad("mission.starts", f"must be {len(m.ugvs)} node ids (one per UGV), or empty")
    if len(set(m.starts)) != len(m.starts):
        raise bad("mission.starts", "two UGVs cannot start on one node")
    if m.origin and not (len(m.origin) == 2 and -90 <= m.origin[0] <= 90
                         and -180 <= m.origin[1] <= 180):
        raise bad("mission.origin", f"must be [lat, lon] in degrees, not {m.origin!r}")
    if not m.field and not m.rows_from_uav:
        raise bad("mission.field", "must name a field file (or set rows_from_uav = true)")
    if g.max_ugv_speed_mps < g.ugv_speed_mps:
        raise bad("gateway.max_ugv_speed_mps", f"must be at least gateway.ugv_speed_mps "
                  f"({g.ugv_speed_mps:g}), or every UGV state would be rejected as a jump")
    if mv.sysid == mv.uav_sysid:
        raise bad("mavlink.sysid", f"must differ from mavlink.uav_sysid ({mv.uav_sysid}): it "
                  "is the gateway's own system id")
    _check_mavlink_url(mv.url, bad, check_files)
    if mv.signing_key_file and check_files:
        from adapters.mavlink_signing import SigningKeyError, load_signing_key

        kp = _rel(mv.signing_key_file, base_dir)
        if not kp.is_file():
            raise bad("mavlink.signing_key_file", f"{kp}: no such file")
        try:
            load_signing_key(kp)
        except SigningKeyError as e:
            raise bad("mavlink.signing_key_file", str(e)) from None
    _check_zenoh(cf.zenoh, base_dir, source, check_files, bad)
    rdir = _rel(rec.dir, base_dir)
    if rdir.exists() and not rdir.is_dir():
        raise bad("record.dir", f"{rdir} exists and is not a folder")
    if check_files:
        probe = rdir
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
            raise bad("record.dir", f"{probe} is not a folder this user can write to")
    params = _params(cf, source)
    for k in _DERIVED:
        given = getattr(cf.planner, k)
        if given is not UNSET and not math.isclose(given, getattr(params, k), rel_tol=1e-9,
                                                   abs_tol=1e-12):
            raise bad(f"planner.{k}", f"is derived from [gateway] ({getattr(params, k):g} "
                      f"here), not set: change gateway.ugv_speed_mps, ugv_turn_rate_dps, "
                      "replan_period_s or safety_horizon_s instead")
    return MissionConfig(
        source=source, base_dir=base_dir, field_id=m.field_id, field=m.field,
        rows_from_uav=m.rows_from_uav, rows_wait_s=m.rows_wait_s, ugvs=tuple(m.ugvs),
        starts=tuple(m.starts), mode=m.mode,
        origin=(m.origin[0], m.origin[1]) if m.origin else None, params=params,
        gateway=g, mavlink=mv, zenoh=cf.zenoh, record_dir=rdir, mission=m,
        planner=cf.planner, record=rec)


def _rel(p: str, base_dir: Path) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else base_dir / q


def _derived(g: GatewaySection) -> tuple[float, float]:
    """(safety horizon, UGV speed) the planner runs with, from ``[gateway]``.

    A UGV sent onto a node must be able to reach it, wait for its next plan and leave it
    again before the machinery gets there: the fixed part of the horizon is two half turns at
    the UGV's turn rate and two planning periods, unless ``safety_horizon_s`` > 0 sets it.
    """
    h = g.safety_horizon_s
    if h <= 0:
        h = 2 * (180.0 / g.ugv_turn_rate_dps) + 2 * g.replan_period_s
    return h, g.ugv_speed_mps


def _params(cf: ConfigFile, source: str) -> Params:
    h, v = _derived(cf.gateway)
    kw: dict[str, Any] = {k: getattr(cf.planner, k) for k in _PARAM_KEYS}
    try:
        return Params(**kw, mode=cf.mission.mode, safety_horizon_s=h, ugv_speed_mps=v)
    except InputError as e:
        where = "mission.mode" if e.where == "mode" else f"planner.{e.where}"
        raise InputError(source, f"key {where}", e.problem) from None


_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def _host_ok(host: str) -> bool:
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        try:
            return isinstance(ipaddress.ip_address(host.split("%")[0]), ipaddress.IPv6Address)
        except ValueError:
            return False
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", host):
        return False            # looks like an IPv4 address but is not one (999.1.1.1)
    if len(host) > 253:
        return False
    return all(_HOST_LABEL.match(lbl) for lbl in host.rstrip(".").split("."))


def _host_port(text: str) -> tuple[str, str] | None:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        return None
    if ":" in host and not host.startswith("["):
        return None             # IPv6 needs brackets: [::1]:7447
    return host, port


def _check_mavlink_url(url: str, bad: Any, check_files: bool = True) -> None:
    from adapters.errors import TransportError
    from adapters.mavlink_transport import parse_url

    key = "mavlink.url"
    u = url.strip()
    try:
        lu = parse_url(u)
    except TransportError as e:
        raise bad(key, str(e)) from None
    if lu.scheme == "serial":
        if not 50 <= lu.baud <= 20_000_000:
            raise bad(key, f"{url!r}: baud rate {lu.baud} is not 50..20000000")
        if check_files and lu.device.startswith("/") and not Path(lu.device).exists():
            raise bad(key, f"{url!r}: no serial device {lu.device} (is the radio plugged in?)")
        return
    hp = _host_port(u.partition(":")[2])
    if hp is None or not _host_ok(hp[0]):
        raise bad(key, f"{url!r}: the host is not an IP address or host name (IPv6 in "
                  "brackets: udpin:[::1]:14550)")
    listening = lu.scheme in ("udpin", "tcpin")
    lo = 0 if listening else 1
    if not lo <= lu.port <= 65535:
        raise bad(key, f"{url!r}: port must be {lo}..65535"
                  + (" (0: any free port)" if listening else ""))


_ZENOH_IP_PROTOS = ("tcp", "tls", "udp", "quic", "ws")
_ZENOH_PROTOS = (*_ZENOH_IP_PROTOS, "unixsock-stream")


def _check_endpoint(ep: str, listening: bool) -> str | None:
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in _ZENOH_PROTOS:
        return (f"{ep!r} is not a zenoh endpoint: it starts with one of "
                f"{', '.join(p + '/' for p in _ZENOH_PROTOS)} (e.g. tcp/127.0.0.1:7447)")
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    if proto == "unixsock-stream":
        return None if addr else f"{ep!r}: no socket path"
    hp = _host_port(addr)
    if hp is None or not _host_ok(hp[0]):
        return f"{ep!r}: expected {proto}/HOST:PORT (IPv6 in brackets: {proto}/[::1]:7447)"
    lo = 0 if listening else 1
    if not hp[1].isdigit() or not lo <= int(hp[1]) <= 65535:
        return f"{ep!r}: port must be {lo}..65535" + (" (0: any free port)" if listening else "")
    return None


def _check_raw(v: Any, key: str, bad: Any, depth: int = 0, count: list[int] | None = None
               ) -> None:
    """Free-form zenoh values must be JSON: no dates, no NaN, 64-bit integers, bounded."""
    count = count if count is not None else [0]
    count[0] += 1
    if count[0] > _MAX_RAW_ITEMS:
        raise bad(key, f"more than {_MAX_RAW_ITEMS} values")
    if depth > _MAX_RAW_DEPTH:
        raise bad(key, f"nested deeper than {_MAX_RAW_DEPTH}")
    if isinstance(v, bool | str):
        return
    if isinstance(v, int):
        if not -_I64 <= v < _I64:
            raise bad(key, f"{v} does not fit in 64 bits")
        return
    if isinstance(v, float):
        if not math.isfinite(v):
            raise bad(key, f"must be finite, not {v!r}")
        return
    if isinstance(v, list):
        for i, x in enumerate(v):
            _check_raw(x, f"{key}[{i}]", bad, depth + 1, count)
        return
    if isinstance(v, dict):
        for k, x in v.items():
            _check_raw(x, f"{key}.{k}", bad, depth + 1, count)
        return
    raise bad(key, f"must be a string, number, boolean, list or table, not {_show(v)}")


def _check_zenoh(z: ZenohSection, base_dir: Path, source: str, check_files: bool,
                 bad: Any) -> None:
    for name, eps in (("listen", z.listen), ("connect", z.connect)):
        for i, ep in enumerate(eps):
            problem = _check_endpoint(ep, name == "listen")
            if problem:
                raise bad(f"zenoh.{name}[{i}]", problem)
    if z.access_control is not UNSET:
        _check_raw(z.access_control, "zenoh.access_control", bad)
    _check_raw(z.config, "zenoh.config", bad)
    if not check_files:
        return
    from adapters.zenoh_session import zenoh_config

    # Builds the zenoh.Config (mode rules, file paths, credentials, access control, raw keys
    # as zenoh itself reads them) without opening a session.
    try:
        zenoh_config(_zenoh_settings(z), base_dir, source)
    except InputError as e:
        raise InputError(e.source, e.where, _tidy_zenoh(e.problem)) from None


def _tidy_zenoh(problem: str) -> str:
    """zenoh's JSON5 errors without their Rust debug wrapping."""
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', problem) or re.search(
        r'Str\("((?:[^"\\]|\\.)*)"\)', problem)
    if m is None:
        return problem
    head = problem.split(": Json5Err", 1)[0].split(": Str(", 1)[0]
    return f"{head}: {m.group(1).encode().decode('unicode_escape')}"


def _zenoh_settings(z: ZenohSection) -> dict[str, Any]:
    return msgspec.to_builtins(z)


# -- printing ---------------------------------------------------------------------------------

def _effective_doc(cfg: MissionConfig) -> dict[str, dict[str, Any]]:
    planner = dict(msgspec.to_builtins(cfg.planner))
    for k in _PARAM_KEYS:
        planner[k] = getattr(cfg.params, k)
    for k in _DERIVED:
        planner[k] = getattr(cfg.params, k)
    mission = dict(msgspec.to_builtins(cfg.mission))
    mission["mode"] = cfg.params.mode
    return {"mission": mission, "planner": planner,
            "gateway": msgspec.to_builtins(cfg.gateway),
            "mavlink": msgspec.to_builtins(cfg.mavlink),
            "zenoh": msgspec.to_builtins(cfg.zenoh),
            "record": msgspec.to_builtins(cfg.record)}


def render_config(cfg: MissionConfig) -> str:
    """The effective config as TOML: every key, defaults filled in.

    ``[planner]`` also carries ``safety_horizon_s`` and ``ugv_speed_mps``, the values the
    gateway derived from ``[gateway]`` (so a recording says what the planner ran with);
    the output parses back to the same config.
    """
    doc = _effective_doc(cfg)
    lines = ["# fieldgw mission config: every key, its unit and bounds in docs/config.md", ""]
    for sec, vals in doc.items():
        lines += _table(sec, vals)
        if sec == "planner":
            i = next(n for n, ln in enumerate(lines) if ln.startswith("safety_horizon_s"))
            lines.insert(i, "# derived from [gateway]; change those keys, not these")
    return "\n".join(lines).rstrip("\n") + "\n"


def _table(name: str, vals: Mapping[str, Any]) -> list[str]:
    out = [f"[{name}]"]
    subs = [(k, v) for k, v in vals.items() if isinstance(v, dict)]
    out += [f"{_key(k)} = {_value(v)}" for k, v in vals.items() if not isinstance(v, dict)]
    out.append("")
    for k, v in subs:
        out += _table(f"{name}.{_key(k)}", v)
    return out


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _string(k)


def _string(s: str) -> str:
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return ("-inf" if v < 0 else "inf") if math.isinf(v) else "nan"
        r = repr(v)
        return r if any(c in r for c in ".en") else r + ".0"
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}")


# -- recordings and docs ----------------------------------------------------------------------

def params_from_recording(doc: Mapping[str, Any], source: str,
                          default_mode: str = "complete") -> Params:
    """The planner parameters a recorded run used, from its ``mission.toml`` attachment.

    Reads the ``[planner]`` table as written by :func:`render_config` (the effective values,
    safety horizon and UGV speed included) and the mode of ``[mission]``; keys that are not
    planner parameters (``route_budget_s``) are skipped, so recordings of older and newer
    versions both read. ``default_mode`` serves when ``[mission]`` has no mode.

    Raises
    ------
    InputError
        A value is not a valid planner parameter.
    """
    pl = doc.get("planner", {}) if isinstance(doc, Mapping) else {}
    mi = doc.get("mission", {}) if isinstance(doc, Mapping) else {}
    if not isinstance(pl, Mapping) or not isinstance(mi, Mapping):
        raise InputError(source, "", "[planner] and [mission] must be tables")
    known = {f.name for f in fields(Params)}
    vals = {k: v for k, v in pl.items() if _PLANNER_ALIASES.get(k, k) in known}
    vals["mode"] = mi.get("mode", default_mode)
    return Params.from_mapping(vals, source)


def key_reference(section: str) -> list[tuple[str, str, str, str, str]]:
    """Rows (key, default, unit, bounds, description) of one section (``"mission"`` ...,
    ``"zenoh.tls"``, ``"zenoh.usrpwd"``), from the schema.

    ``docs/config.md`` is checked against these rows by the tests.
    """
    cls = SECTIONS.get(section) or _SUBSECTIONS[section]
    hints = get_type_hints(cls, include_extras=True)
    defaults = msgspec.to_builtins(cls())
    rows = []
    for k in cls.__struct_fields__:
        tp = hints[k]
        extra: dict[str, str] = {}
        for m in _metas(tp):
            extra.update(m.extra or {})
        default = _value(defaults[k]) if k in defaults and not isinstance(
            defaults[k], dict) else ("(unset)" if k not in defaults else "{}")
        rows.append((k, default, extra.get("unit", ""), _describe(tp) or "",
                     extra.get("doc", "")))
    return rows
