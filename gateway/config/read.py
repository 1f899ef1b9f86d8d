"""Reading a mission config: TOML text -> checked :class:`MissionConfig`, and back.

:func:`load_config` checks everything before anything is opened: types and bounds (the
schema), ids, cross-key rules, the MAVLink URL, the signing key file (read, never written) and
the whole ``[zenoh]`` table (:mod:`gateway.config.checks`). The first problem is one
:class:`~planner.errors.InputError` naming the file, the key and what is allowed.
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
from msgspec import UNSET

from gateway.config.checks import check_mavlink_url, check_zenoh
from gateway.config.schema import (
    DERIVED_KEYS,
    MAX_CONFIG_BYTES,
    PARAM_KEYS,
    PLANNER_ALIASES,
    SECTIONS,
    ConfigFile,
    GatewaySection,
    MavlinkSection,
    MissionSection,
    PlannerSection,
    RecordSection,
    Ros2Section,
    ZenohSection,
    describe_type,
    fields_at,
    show_value,
    type_at,
)
from gateway.config.toml_out import toml_table
from planner.errors import InputError
from planner.model import Params

__all__ = ["MissionConfig", "load_config", "parse_config", "render_config",
           "params_from_recording"]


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
    ros2: Ros2Section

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
        name = PLANNER_ALIASES.get(k, k)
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
        name = str(steps[-1])
        home = [sec for sec, cls in SECTIONS.items() if name in cls.__struct_fields__
                and [sec] != steps[:-1] and not (sec == "planner" and name in DERIVED_KEYS)]
        if home and len(steps) == 2:
            return where, f"unknown key here: it belongs in [{home[0]}]"
        known = fields_at(steps[:-1])
        return where, f"unknown key (known: {', '.join(known)})" if known else "unknown key"
    value: Any = d
    try:
        for s in steps:
            value = value[s]
    except (KeyError, IndexError, TypeError):
        return where, text
    tp = type_at(steps)
    want = describe_type(tp) if tp is not None else None
    if want is None:
        return where, text
    return where, f"must be {want}, not {show_value(value)}"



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
    check_mavlink_url(mv.url, bad, check_files)
    if mv.signing_key_file and check_files:
        from adapters.mavlink_signing import SigningKeyError, load_signing_key

        kp = _rel(mv.signing_key_file, base_dir)
        if not kp.is_file():
            raise bad("mavlink.signing_key_file", f"{kp}: no such file")
        try:
            load_signing_key(kp)
        except SigningKeyError as e:
            raise bad("mavlink.signing_key_file", str(e)) from None
    check_zenoh(cf.zenoh, base_dir, source, check_files, bad)
    rdir = _rel(rec.dir, base_dir)
    if rdir.exists() and not rdir.is_dir():
        raise bad("record.dir", f"{rdir} exists and is not a folder")
    if check_files:
        probe = rdir
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
            raise bad("record.dir", f"{probe} is not a folder this user can write to")
    ros2 = _check_ros2(cf, bad)
    params = _params(cf, source)
    for k in DERIVED_KEYS:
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
        planner=cf.planner, record=rec, ros2=ros2)


_ROS_NODE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_FRAME_ID = re.compile(r"[A-Za-z0-9_./\-]+")


def _check_ros2(cf: ConfigFile, bad: Any) -> Ros2Section:
    """``[ros2]`` (docs/ros2.md): names, robots, origin, endpoints; an unset ``domain_id`` of
    a section with robots becomes ``$ROS_DOMAIN_ID`` (else 0), so the recording says it."""
    r = cf.ros2
    if r == Ros2Section():
        return r
    from adapters.errors import AdapterError
    from adapters.ros2_wire import check_namespace, qualify
    from adapters.topics import is_gateway_topic
    from adapters.zenoh_payloads import check_id
    from gateway.config.checks import check_endpoint

    def ros_name(key: str, v: str) -> str:
        try:
            return check_namespace(v)
        except AdapterError as e:
            raise bad(f"ros2.{key}", str(e)) from None

    ros_name("node_namespace", r.node_namespace)
    if not _ROS_NODE_NAME.fullmatch(r.node_name):
        raise bad("ros2.node_name", f"{r.node_name!r} is not a ROS node name (letters, digits "
                  "and _, not starting with a digit)")
    for k in ("goal_topic", "odom_topic", "fix_topic"):
        ros_name(k, getattr(r, k))
    if not _FRAME_ID.fullmatch(r.map_frame):
        raise bad("ros2.map_frame", f"{r.map_frame!r} is not a frame id (letters, digits, "
                  "_ . / -)")
    o = r.map_origin
    if o and not (len(o) in (2, 3) and all(math.isfinite(v) for v in o)
                  and -90 <= o[0] <= 90 and -180 <= o[1] <= 180):
        raise bad("ros2.map_origin", f"must be [lat, lon] or [lat, lon, alt] (degrees, "
                  f"metres), not {show_value(o)}")
    for i, ep in enumerate(r.connect):
        problem = check_endpoint(ep, listening=False)
        if problem:
            raise bad(f"ros2.connect[{i}]", problem)
    for i, ep in enumerate(r.listen):
        problem = check_endpoint(ep, listening=True)
        if problem:
            raise bad(f"ros2.listen[{i}]", problem)
    ugvs, namespaces, topics = set(), set(), set()
    for i, spec in enumerate(r.robots):
        ugv, _, ns = spec.partition("=")
        try:
            check_id(ugv, "UGV id")
        except AdapterError as e:
            raise bad(f"ros2.robots[{i}]", f"{spec!r}: {e}") from None
        if ugv not in cf.mission.ugvs:
            raise bad(f"ros2.robots[{i}]", f"UGV {ugv!r} is not one of mission.ugvs")
        ns = ros_name(f"robots[{i}]", ns or f"/{ugv}")
        if ugv in ugvs or ns in namespaces:
            raise bad(f"ros2.robots[{i}]", f"{spec!r}: each UGV and namespace once")
        ugvs.add(ugv)
        namespaces.add(ns)
        for t in (r.goal_topic, r.odom_topic, r.fix_topic):
            topic = qualify(ns, t)
            if is_gateway_topic(topic):
                raise bad(f"ros2.robots[{i}]", f"{spec!r}: its topic {topic} would be among "
                          f"the recording's own channels (/{topic.strip('/').split('/')[0]}/...)")
            if topic in topics:
                raise bad(f"ros2.robots[{i}]", f"{spec!r}: two robots on one topic {topic}")
            topics.add(topic)
    if not r.robots:
        return r
    if not o:
        raise bad("ros2.map_origin", "required with ros2.robots: [lat, lon] or "
                  "[lat, lon, alt] of the robots' map frame")
    if r.domain_id is UNSET:
        env = os.environ.get("ROS_DOMAIN_ID", "").strip()
        if env and not (env.isdigit() and int(env) <= 232):
            raise bad("ros2.domain_id", f"unset, and $ROS_DOMAIN_ID is {show_value(env)}: "
                      "must be a whole number 0..232")
        r = msgspec.structs.replace(r, domain_id=int(env) if env else 0)
    return r


def _rel(p: str, base_dir: Path) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else base_dir / q


#: the planner's bound on safety_horizon_s (planner.safety_horizon_s in the schema)
_MAX_HORIZON_S = 3600.0


def _derived(g: GatewaySection) -> tuple[float, float]:
    """(safety horizon, UGV speed) the planner runs with, from ``[gateway]``.

    A UGV sent onto a node must be able to reach it, wait for its next plan and leave it
    again before the machinery gets there: the fixed part of the horizon is two half turns at
    the UGV's turn rate and two planning periods, and, for UGVs that accelerate at
    ``ugv_accel_mps2`` a > 0, the time two moves from standstill to standstill lose against
    driving at speed v throughout (v / a each: v / 2a speeding up, v / 2a braking), unless
    ``safety_horizon_s`` > 0 sets it.
    """
    h = g.safety_horizon_s
    if h <= 0:
        h = 2 * (180.0 / g.ugv_turn_rate_dps) + 2 * g.replan_period_s
        if g.ugv_accel_mps2 > 0:
            # an acceleration so small that the horizon passes the planner's bound (an hour)
            # blocks all the machinery will ever reach: held at the bound
            h = min(h + 2 * g.ugv_speed_mps / g.ugv_accel_mps2, _MAX_HORIZON_S)
    return h, g.ugv_speed_mps


def _params(cf: ConfigFile, source: str) -> Params:
    h, v = _derived(cf.gateway)
    kw: dict[str, Any] = {k: getattr(cf.planner, k) for k in PARAM_KEYS}
    try:
        return Params(**kw, mode=cf.mission.mode, safety_horizon_s=h, ugv_speed_mps=v)
    except InputError as e:
        where = "mission.mode" if e.where == "mode" else f"planner.{e.where}"
        raise InputError(source, f"key {where}", e.problem) from None


# -- printing ---------------------------------------------------------------------------------

def _effective_doc(cfg: MissionConfig) -> dict[str, dict[str, Any]]:
    planner = dict(msgspec.to_builtins(cfg.planner))
    for k in PARAM_KEYS:
        planner[k] = getattr(cfg.params, k)
    for k in DERIVED_KEYS:
        planner[k] = getattr(cfg.params, k)
    mission = dict(msgspec.to_builtins(cfg.mission))
    mission["mode"] = cfg.params.mode
    return {"mission": mission, "planner": planner,
            "gateway": msgspec.to_builtins(cfg.gateway),
            "mavlink": msgspec.to_builtins(cfg.mavlink),
            "zenoh": msgspec.to_builtins(cfg.zenoh),
            "record": msgspec.to_builtins(cfg.record),
            "ros2": msgspec.to_builtins(cfg.ros2)}


def render_config(cfg: MissionConfig) -> str:
    """The effective config as TOML: every key, defaults filled in.

    ``[planner]`` also carries ``safety_horizon_s`` and ``ugv_speed_mps``, the values the
    gateway derived from ``[gateway]`` (so a recording says what the planner ran with);
    the output parses back to the same config.
    """
    doc = _effective_doc(cfg)
    lines = ["# fieldgw mission config: every key, its unit and bounds in docs/config.md", ""]
    for sec, vals in doc.items():
        lines += toml_table(sec, vals)
        if sec == "planner":
            i = next(n for n, ln in enumerate(lines) if ln.startswith("safety_horizon_s"))
            lines.insert(i, "# derived from [gateway]; change those keys, not these")
    return "\n".join(lines).rstrip("\n") + "\n"



# -- recordings and docs ----------------------------------------------------------------------

def params_from_recording(doc: Mapping[str, Any], source: str,
                          default_mode: str = "complete") -> Params:
    """The planner parameters a recorded run used, from its ``mission.toml`` attachment.

    Reads the ``[planner]`` table as written by :func:`render_config` (the effective values,
    safety horizon and UGV speed included) and the mode of ``[mission]``, within the same
    bounds as a mission config (a recording cannot ask replay for ``n_lookahead = 1e9``).
    Keys a recording of another version may carry that are not planner parameters are
    skipped, so recordings of older and newer versions both read. ``default_mode`` serves
    when ``[mission]`` has no mode.

    Raises
    ------
    InputError
        A value is not a valid planner parameter (naming ``source`` and the key).
    """
    pl = doc.get("planner", {}) if isinstance(doc, Mapping) else {}
    mi = doc.get("mission", {}) if isinstance(doc, Mapping) else {}
    if not isinstance(pl, Mapping) or not isinstance(mi, Mapping):
        raise InputError(source, "", "[planner] and [mission] must be tables")
    vals, written = _planner_aliases(
        {k: v for k, v in pl.items()
         if isinstance(k, str) and PLANNER_ALIASES.get(k, k) in PlannerSection.__struct_fields__},
        source)
    try:
        sec = _convert({"planner": vals}, source).planner
    except InputError as e:
        k = e.where.removeprefix("key planner.")
        raise InputError(source, f"key planner.{written.get(k, k)}", e.problem) from None
    kw: dict[str, Any] = {k: getattr(sec, k) for k in PARAM_KEYS}
    kw.update({k: getattr(sec, k) for k in DERIVED_KEYS if getattr(sec, k) is not UNSET})
    mode = mi.get("mode", default_mode)
    try:
        return Params(**kw, mode=mode)
    except InputError as e:
        where = "mission.mode" if e.where == "mode" else f"planner.{e.where}"
        raise InputError(source, f"key {where}", e.problem) from None


