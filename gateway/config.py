"""The mission config (TOML, DESIGN.md section 6): every key has a default.

``fieldgw run --print-config`` prints the effective config. Errors name the file, the key
and the problem (exit code 2).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

from planner.errors import InputError
from planner.model import Params

__all__ = ["MissionConfig", "load_config", "parse_config", "DEFAULTS", "render_config"]

DEFAULTS: dict[str, dict[str, Any]] = {
    "mission": {
        "field_id": "demo",
        "field": "field.geojson",
        "rows_from_uav": False,
        "rows_wait_s": 30.0,
        "ugvs": ["ugv1", "ugv2", "ugv3"],
        "starts": [],
        "mode": "complete",
        "origin": [],
        "scenario": "",
    },
    "planner": {},
    "gateway": {
        "obstacle_ttl_s": 3.0,
        "max_obstacle_speed_mps": 15.0,
        "outside_margin_m": 50.0,
        "hold_radius_m": 15.0,
        "ugv_speed_mps": 1.0,
        "ugv_turn_rate_dps": 90.0,
        "safety_horizon_s": 0.0,
        "replan_period_s": 0.5,
        "status_period_s": 1.0,
        "ugv_join_timeout_s": 20.0,
        "max_duration_s": 0.0,
    },
    "mavlink": {
        "url": "udpin:0.0.0.0:14550",
        "uav_sysid": 1,
        "signing_key_file": "",
        "uav_timeout_s": 5.0,
    },
    "zenoh": {
        "mode": "peer",
        "listen": ["tcp/127.0.0.1:7447"],
        "connect": [],
    },
    "record": {
        "dir": "runs",
    },
}


@dataclass(frozen=True)
class MissionConfig:
    """The effective mission config."""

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
    scenario: str
    params: Params
    gateway: dict[str, Any]
    mavlink: dict[str, Any]
    zenoh: dict[str, Any]
    record_dir: Path
    raw: dict[str, Any] = dc_field(default_factory=dict)

    def path(self, p: str) -> Path:
        """A path of the config, relative to the config file's folder."""
        q = Path(p)
        return q if q.is_absolute() else self.base_dir / q


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def load_config(path: str | Path | None) -> MissionConfig:
    """Read and validate a mission config file (None: all defaults)."""
    if path is None:
        return parse_config({}, "<defaults>", Path.cwd())
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(str(p), "", f"cannot read: {e.strerror or e}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(str(p), "", f"not valid TOML: {e}") from None
    return parse_config(doc, str(p), p.resolve().parent)


def parse_config(doc: dict[str, Any], source: str, base_dir: Path) -> MissionConfig:
    """Validate a parsed mission config against :data:`DEFAULTS`."""
    for sec in doc:
        if sec not in DEFAULTS:
            raise InputError(source, f"[{sec}]", f"unknown section (known: "
                             f"{', '.join(DEFAULTS)})")
        if not isinstance(doc[sec], dict):
            raise InputError(source, f"key {sec}", "must be a table")
    eff: dict[str, dict[str, Any]] = {}
    doc = {k: dict(v) for k, v in doc.items()}
    # DESIGN.md lists obstacle_ttl_s and friends under [planner]; they are the gateway's
    for k in list(doc.get("planner", {})):
        if k in DEFAULTS["gateway"]:
            doc.setdefault("gateway", {})[k] = doc["planner"].pop(k)
    for sec, defaults in DEFAULTS.items():
        given = dict(doc.get(sec, {}))
        if sec in ("planner", "zenoh"):
            eff[sec] = {**defaults, **given}
            continue
        for k in given:
            if k not in defaults:
                raise InputError(source, f"key {sec}.{k}", f"unknown key (known: "
                                 f"{', '.join(defaults)})")
        out = dict(defaults)
        for k, v in given.items():
            d = defaults[k]
            if isinstance(d, bool):
                if not isinstance(v, bool):
                    raise InputError(source, f"key {sec}.{k}", f"must be true or false, not {v!r}")
            elif isinstance(d, int | float):
                if not _num(v) or v < 0:
                    raise InputError(source, f"key {sec}.{k}", f"must be a number >= 0, not {v!r}")
                if isinstance(d, int) and not isinstance(d, bool) and not float(v).is_integer():
                    raise InputError(source, f"key {sec}.{k}", f"must be a whole number, not {v!r}")
            elif isinstance(d, str):
                if not isinstance(v, str):
                    raise InputError(source, f"key {sec}.{k}", f"must be a string, not {v!r}")
            elif isinstance(d, list) and not isinstance(v, list):
                raise InputError(source, f"key {sec}.{k}", f"must be a list, not {v!r}")
            out[k] = v
        eff[sec] = out
    m = eff["mission"]
    from adapters.zenoh_payloads import check_id

    try:
        check_id(m["field_id"], "field_id")
    except Exception as e:
        raise InputError(source, "key mission.field_id", str(e)) from None
    ugvs = m["ugvs"]
    if not ugvs or not all(isinstance(u, str) for u in ugvs):
        raise InputError(source, "key mission.ugvs", "must be a non-empty list of UGV ids")
    for u in ugvs:
        try:
            check_id(u, "UGV id")
        except Exception as e:
            raise InputError(source, "key mission.ugvs", str(e)) from None
    if len(set(ugvs)) != len(ugvs):
        raise InputError(source, "key mission.ugvs", "two UGVs share one id")
    starts = m["starts"]
    if starts and (len(starts) != len(ugvs) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in starts)):
        raise InputError(source, "key mission.starts", f"must be {len(ugvs)} node ids (one per "
                         "UGV), or empty")
    if starts and len(set(starts)) != len(starts):
        raise InputError(source, "key mission.starts", "two UGVs cannot start on one node")
    if m["mode"] not in ("complete", "paper"):
        raise InputError(source, "key mission.mode", f"must be 'complete' or 'paper', not "
                         f"{m['mode']!r}")
    origin = m["origin"]
    if origin and not (len(origin) == 2 and all(map(_num, origin)) and -90 <= origin[0] <= 90
                       and -180 <= origin[1] <= 180):
        raise InputError(source, "key mission.origin", "must be [lat, lon] in degrees")
    params = Params.from_mapping({**eff["planner"], "mode": m["mode"]}, source)
    mv = eff["mavlink"]
    if not isinstance(mv["uav_sysid"], int) or not 1 <= mv["uav_sysid"] <= 255:
        raise InputError(source, "key mavlink.uav_sysid", "must be 1..255")
    if not any(str(mv["url"]).startswith(s) for s in ("udpin:", "udpout:", "udp:", "tcp:",
                                                        "tcpin:", "serial:", "/dev/", "COM")):
        raise InputError(source, "key mavlink.url", f"{mv['url']!r} is not a MAVLink URL "
                         "(udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyX:BAUD)")
    return MissionConfig(
        source=source, base_dir=base_dir, field_id=m["field_id"], field=m["field"],
        rows_from_uav=m["rows_from_uav"], rows_wait_s=float(m["rows_wait_s"]),
        ugvs=tuple(ugvs), starts=tuple(starts), mode=m["mode"],
        origin=(float(origin[0]), float(origin[1])) if origin else None,
        scenario=m["scenario"], params=params, gateway=eff["gateway"], mavlink=mv,
        zenoh=eff["zenoh"], record_dir=(base_dir / eff["record"]["dir"]) if not Path(
            eff["record"]["dir"]).is_absolute() else Path(eff["record"]["dir"]),
        raw=eff)


def render_config(cfg: MissionConfig) -> str:
    """The effective config as TOML (planner defaults filled in)."""
    raw = {k: dict(v) for k, v in cfg.raw.items()}
    raw["planner"] = {f.name: getattr(cfg.params, f.name) for f in fields(cfg.params)
                      if f.name != "mode"}
    lines: list[str] = []
    for sec, vals in raw.items():
        lines.append(f"[{sec}]")
        for k, v in vals.items():
            if isinstance(v, dict):
                continue
            lines.append(f"{k} = {_toml(v)}")
        for k, v in vals.items():
            if isinstance(v, dict):
                lines.append(f"[{sec}.{k}]")
                for k2, v2 in v.items():
                    lines.append(f"{_toml_key(k2)} = {_toml(v2)}")
        lines.append("")
    return "\n".join(lines)


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else '"' + k + '"'


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml(x)}" for k, x in v.items()) + " }"
    return repr(v)
