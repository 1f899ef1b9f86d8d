"""One source of truth for the config (issue #17, item 6).

Every default lives in :mod:`gateway.config.schema` alone: the runtime reads the typed
sections (``cfg.gateway.replan_period_s``), never a key with a fallback of its own
(``_get(section, "replan_period_s", 0.5)``), and passes explicit arguments instead of
sniffing signatures. A config in which every key the runtime reads differs from its default
must arrive unchanged in the core's ``Settings``, the survey stage and the HEARTBEAT; a
fallback default repeated anywhere would show up as the default instead.
"""

from __future__ import annotations

import ast
import dataclasses
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import msgspec
import pytest

from gateway.config import DEFAULTS, SECTIONS, SUBSECTIONS, load_config, parse_config, render_config
from gateway.core import settings_from
from gateway.core.state import Settings

ROOT = Path(__file__).resolve().parent.parent
GATEWAY = ROOT / "gateway"

# Every key the runtime reads, each away from its default (checked below).
CHANGED: dict[str, dict[str, Any]] = {
    "mission": {"mode": "greedy", "coverage": "rows", "rows_wait_s": 12.0,
                "row_merge_iou": 0.3, "min_row_confidence": 0.7},
    "planner": {"route_budget_s": 3.5},
    "gateway": {"obstacle_ttl_s": 4.5, "max_obstacle_speed_mps": 11.0, "outside_margin_m": 33.0,
                "hold_radius_m": 22.0, "ugv_speed_mps": 1.5, "ugv_turn_rate_dps": 60.0,
                "ugv_accel_mps2": 0.5,
                "replan_period_s": 0.3, "status_period_s": 2.5, "max_duration_s": 900.0,
                "max_tracks": 40, "blocked_timeout_s": 120.0, "ugv_join_timeout_s": 7.0,
                "max_ugv_speed_mps": 6.0, "hold_standoff_m": 0.2},
    "mavlink": {"url": "tcp:127.0.0.1:5760", "uav_sysid": 3, "uav_timeout_s": 8.0,
                "sysid": 240, "compid": 190, "heartbeat_hz": 2.0},
    "record": {"on_error": "continue"},
}


def _settings_expected(c: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """What each Settings field must be, from plain config values (schema defaults or
    CHANGED): the mapping settings_from implements, written out once more on purpose."""
    g, m = c["gateway"], c["mavlink"]
    return {
        "obstacle_ttl_s": g["obstacle_ttl_s"], "hold_radius_m": g["hold_radius_m"],
        "uav_timeout_s": m["uav_timeout_s"], "turn_back_s": 180.0 / g["ugv_turn_rate_dps"]
        + (g["ugv_speed_mps"] / g["ugv_accel_mps2"] if g.get("ugv_accel_mps2") else 0.0),
        "replan_period_s": g["replan_period_s"], "status_period_s": g["status_period_s"],
        "max_duration_s": g["max_duration_s"], "blocked_timeout_s": g["blocked_timeout_s"],
        "uav_sysid": m["uav_sysid"], "field_margin_m": g["outside_margin_m"],
        "max_obstacle_speed_mps": g["max_obstacle_speed_mps"],
        "mavlink_stream": not m["url"].startswith("udp"), "max_tracks": g["max_tracks"],
        "mode": c["mission"]["mode"], "route_budget_s": c["planner"]["route_budget_s"],
        "coverage": c["mission"]["coverage"], "record_on_error": c["record"]["on_error"],
        "ugv_join_timeout_s": g["ugv_join_timeout_s"],
        "first_routes_wait_s": c["planner"]["route_budget_s"] + 2.0,
        "hold_standoff_m": g["hold_standoff_m"],
    }


def _merged(changes: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out = {sec: dict(vals) for sec, vals in DEFAULTS.items()}
    for sec, vals in changes.items():
        out[sec].update(vals)
    return out


@pytest.fixture
def changed_cfg(tmp_path: Path) -> Any:
    return parse_config(CHANGED, "changed.toml", tmp_path)


def test_the_changed_config_changes_every_key_it_names() -> None:
    for sec, vals in CHANGED.items():
        for k, v in vals.items():
            assert k in DEFAULTS[sec], f"{sec}.{k} is not a schema key"
            assert v != DEFAULTS[sec][k], f"{sec}.{k}: pick a value other than the default"


def test_settings_carry_every_changed_value(changed_cfg: Any) -> None:
    s = settings_from(changed_cfg, b"k" * 32)
    want = _settings_expected(_merged(CHANGED))
    # every field of Settings comes from the config (a new one needs a line here)
    assert set(want) | {"signing_key"} == {f.name for f in dataclasses.fields(Settings)}
    got = dataclasses.asdict(s)
    assert got.pop("signing_key") == b"k" * 32
    assert got == want
    # none of them is the core's own default: nothing fell back to one
    dflt = Settings()
    for k, v in want.items():
        assert getattr(dflt, k) != v, f"Settings.{k}: the changed value equals its default"


def test_settings_from_the_schema_defaults() -> None:
    s = settings_from(load_config(None))
    got = dataclasses.asdict(s)
    del got["signing_key"]
    assert got == _settings_expected(DEFAULTS)
    # The core's dataclass defaults (used only when the core runs without a config, in its
    # tests) must agree with the schema wherever they copy a key.
    copied = {"obstacle_ttl_s", "hold_radius_m", "uav_timeout_s", "replan_period_s",
              "status_period_s", "max_duration_s", "blocked_timeout_s", "uav_sysid",
              "field_margin_m", "max_obstacle_speed_mps", "mavlink_stream", "max_tracks", "mode",
              "route_budget_s", "coverage", "record_on_error", "ugv_join_timeout_s",
              "hold_standoff_m"}
    core = dataclasses.asdict(Settings())
    assert {k: core[k] for k in copied} == {k: got[k] for k in copied}


def test_planner_params_follow_the_changed_gateway(changed_cfg: Any) -> None:
    g = CHANGED["gateway"]
    p = changed_cfg.params
    assert p.ugv_speed_mps == g["ugv_speed_mps"]
    assert p.safety_horizon_s == pytest.approx(2 * 180 / g["ugv_turn_rate_dps"]
                                               + 2 * g["replan_period_s"]
                                               + 2 * g["ugv_speed_mps"] / g["ugv_accel_mps2"])
    assert p.mode == CHANGED["mission"]["mode"]


def test_survey_stage_takes_the_changed_values(changed_cfg: Any) -> None:
    from gateway.runtime.survey_stage import SurveyStage

    st = SurveyStage(changed_cfg, None)
    mi, g, mv = CHANGED["mission"], CHANGED["gateway"], CHANGED["mavlink"]
    assert st.phase.merger.p.merge_iou == mi["row_merge_iou"]
    assert st.phase.merger.p.min_confidence == mi["min_row_confidence"]
    assert st.phase.rows_wait_ns == int(mi["rows_wait_s"] * 1e9)
    assert st.decoder.uav_sysid == mv["uav_sysid"]
    assert st.decoder._max_speed == g["max_obstacle_speed_mps"]
    assert st.decoder.link.timeout_ns == int(mv["uav_timeout_s"] * 1e9)
    assert st.stream is True                                   # tcp: a byte stream


def test_heartbeat_has_the_configured_identity(changed_cfg: Any) -> None:
    from gateway.runtime.runner import _heartbeat_encoder

    frame = _heartbeat_encoder(changed_cfg)()
    assert frame[0] == 0xFD                                   # MAVLink 2
    assert (frame[5], frame[6]) == (CHANGED["mavlink"]["sysid"], CHANGED["mavlink"]["compid"])


def test_a_section_replaced_in_place_reaches_the_settings(tmp_path: Path) -> None:
    """A section changed after parsing (msgspec.structs.replace) is read as it is."""
    cfg = load_config(None)
    cfg = dataclasses.replace(cfg, gateway=msgspec.structs.replace(
        cfg.gateway, replan_period_s=0.7, status_period_s=3.0, blocked_timeout_s=60.0))
    s = settings_from(cfg)
    assert (s.replan_period_s, s.status_period_s, s.blocked_timeout_s) == (0.7, 3.0, 60.0)


def test_print_config_prints_every_default(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "gateway", "run", "--print-config"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    printed = tomllib.loads(r.stdout)
    assert r.stdout == render_config(load_config(None))
    assert set(printed) == set(DEFAULTS)
    for sec, vals in DEFAULTS.items():
        for k, v in vals.items():
            assert printed[sec][k] == v, f"{sec}.{k}"
        extra = set(printed[sec]) - set(vals)        # only the values derived from [gateway]
        assert extra == ({"safety_horizon_s", "ugv_speed_mps"} if sec == "planner" else set())
    g = DEFAULTS["gateway"]
    assert printed["planner"]["ugv_speed_mps"] == g["ugv_speed_mps"]
    assert printed["planner"]["safety_horizon_s"] == pytest.approx(
        2 * 180 / g["ugv_turn_rate_dps"] + 2 * g["replan_period_s"])


# -- no second source in the code ---------------------------------------------------------

_SECTION_NAMES = set(SECTIONS)
_CONFIG_KEYS = {k for cls in (*SECTIONS.values(), *SUBSECTIONS.values())
                for k in cls.__struct_fields__}


def _is_section(node: ast.expr) -> bool:
    """``<anything>.gateway`` (.mavlink, .mission ...): a config section."""
    return isinstance(node, ast.Attribute) and node.attr in _SECTION_NAMES


def _config_lookups(tree: ast.AST) -> list[tuple[int, str]]:
    out: list[tuple[int, str]] = []
    for n in ast.walk(tree):
        if isinstance(n, ast.FunctionDef) and n.name in ("_get", "_cfg"):
            out.append((n.lineno, f"def {n.name}"))
        if isinstance(n, ast.Subscript) and _is_section(n.value) and isinstance(
                n.slice, ast.Constant) and n.slice.value in _CONFIG_KEYS:
            out.append((n.lineno, ast.unparse(n)))          # cfg.gateway["key"]: use .key
        if not isinstance(n, ast.Call):
            continue
        f, a = n.func, n.args
        name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
        if name in ("_get", "_cfg", "signature"):
            out.append((n.lineno, ast.unparse(n)))
        elif name == "getattr" and len(a) == 3 and (
                _is_section(a[0]) or (isinstance(a[0], ast.Name) and a[0].id == "cfg")):
            out.append((n.lineno, ast.unparse(n)))           # getattr(cfg..., key, default)
        elif name in ("get", "hasattr") and isinstance(f, ast.Attribute) and _is_section(f.value):
            out.append((n.lineno, ast.unparse(n)))           # cfg.gateway.get("key", default)
        elif name == "hasattr" and a and isinstance(a[0], ast.Name) and a[0].id == "cfg":
            out.append((n.lineno, ast.unparse(n)))
    return out


def test_no_fallback_lookups_or_signature_sniffing_in_gateway() -> None:
    found = []
    for p in sorted(GATEWAY.rglob("*.py")):
        text = p.read_text()
        if "inspect.signature" in text:
            found.append(f"{p.relative_to(ROOT)}: inspect.signature")
        found += [f"{p.relative_to(ROOT)}:{ln}: {what}"
                  for ln, what in _config_lookups(ast.parse(text))]
    assert not found, "\n".join(found)


def test_the_scan_finds_what_it_forbids() -> None:
    bad = ('def _get(s, k, d):\n    return d\n'
           'a = _cfg(cfg.mavlink, "sysid", 250)\n'
           'b = cfg.gateway["replan_period_s"]\n'
           'c = getattr(cfg.gateway, "max_tracks", 64)\n'
           'd = self.cfg.gateway.get("status_period_s", 1.0)\n'
           'e = inspect.signature(UgvLink).parameters\n'
           'f = getattr(cfg, "planner", {})\n')
    assert len(_config_lookups(ast.parse(bad))) == 7
    good = 'a = cfg.gateway.replan_period_s\nb = meta.get("mode", "complete")\n'
    assert _config_lookups(ast.parse(good)) == []


def _calls(name: str) -> list[tuple[Path, ast.Call]]:
    out = []
    for p in sorted(GATEWAY.rglob("*.py")):
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, ast.Call) and (
                    (isinstance(n.func, ast.Name) and n.func.id == name)
                    or (isinstance(n.func, ast.Attribute) and n.func.attr == name)):
                out.append((p, n))
    return out


@pytest.mark.parametrize(("callee", "keys"), [
    ("UgvLink", {"max_ugv_speed_mps"}),
    ("MavlinkDecoder", {"max_obstacle_speed_mps", "uav_timeout_s", "field_margin_m"}),
])
def test_config_backed_arguments_are_always_passed(callee: str, keys: set[str]) -> None:
    """The adapters' own defaults for these equal the schema's today; a call that left one
    out would follow the adapter, not the config, once the schema's default changed."""
    calls = _calls(callee)
    assert calls, callee
    for p, c in calls:
        given = {k.arg for k in c.keywords}
        assert keys <= given, f"{p.relative_to(ROOT)}:{c.lineno}: {callee} without " \
                              f"{sorted(keys - given)}"
