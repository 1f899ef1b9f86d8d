"""The mission config: one schema, every bad value one line, no side effects before it."""

from __future__ import annotations

import datetime as dt
import math
import socket
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any, get_type_hints

import msgspec
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gateway.config import (
    DEFAULTS,
    MAX_CONFIG_BYTES,
    SECTIONS,
    SUBSECTIONS,
    MissionConfig,
    key_reference,
    load_config,
    params_from_recording,
    parse_config,
    render_config,
)
from planner.errors import InputError
from planner.model import Params

ROOT = Path(__file__).resolve().parent.parent
CMD = [sys.executable, "-m", "gateway"]

# (TOML body, the key the one error line must name)
BAD: list[tuple[str, str]] = [
    ('[mission]\nmode = "fast"', "mission.mode"),
    ('[mission]\ncoverage = "edges"', "mission.coverage"),
    ('[mission]\nwhat = 1', "mission.what"),
    ('[mission]\nfield_id = "a/b"', "mission.field_id"),
    ('[mission]\nfield_id = "*"', "mission.field_id"),
    ('[mission]\nugvs = []', "mission.ugvs"),
    ('[mission]\nugvs = ["a", 3]', "mission.ugvs[1]"),
    ('[mission]\nugvs = ["a", "a"]', "mission.ugvs"),
    ('[mission]\nugvs = ["a b"]', "mission.ugvs[0]"),
    ('[mission]\nstarts = [1, 2]', "mission.starts"),
    ('[mission]\nstarts = [1, -2, 3]', "mission.starts[1]"),
    ('[mission]\nstarts = [1, 1, 3]', "mission.starts"),
    ('[mission]\norigin = [100.0, 0.0]', "mission.origin"),
    ('[mission]\norigin = [1.0]', "mission.origin"),
    ('[mission]\nfield = ""', "mission.field"),
    ('[mission]\nrows_from_uav = "yes"', "mission.rows_from_uav"),
    ('[mission]\nrows_wait_s = 0', "mission.rows_wait_s"),
    ('[mission]\nrow_merge_iou = 1.5', "mission.row_merge_iou"),
    ('[mission]\nmin_row_confidence = -0.1', "mission.min_row_confidence"),
    ('[mission]\nscenario = "mud"', "mission.scenario"),
    ('[planner]\nn_lookahead = 1e9', "planner.n_lookahead"),
    ('[planner]\nn_lookahead = 0', "planner.n_lookahead"),
    ('[planner]\nN = 1000', "planner.N"),
    ('[planner]\nalpha = nan', "planner.alpha"),
    ('[planner]\nalpha = inf', "planner.alpha"),
    ('[planner]\nv0_mps = 0', "planner.v0_mps"),
    ('[planner]\nlambda = 1\nlam = 2', "planner.lam"),
    ('[planner]\nroute_budget_s = 0', "planner.route_budget_s"),
    ('[planner]\nroute_budget_s = 1e6', "planner.route_budget_s"),
    ('[planner]\nobstacle_ttl_s = 3', "planner.obstacle_ttl_s"),
    ('[planner]\nmode = "paper"', "planner.mode"),
    ('[planner]\nsafety_horizon_s = 99.0', "planner.safety_horizon_s"),
    ('[planner]\nugv_speed_mps = 3.0', "planner.ugv_speed_mps"),
    ('[gateway]\nreplan_period_s = 0', "gateway.replan_period_s"),
    ('[gateway]\nugv_speed_mps = 0', "gateway.ugv_speed_mps"),
    ('[gateway]\nugv_speed_mps = 6', "gateway.max_ugv_speed_mps"),
    ('[gateway]\nmax_tracks = 0', "gateway.max_tracks"),
    ('[gateway]\nmax_tracks = 1e9', "gateway.max_tracks"),
    ('[gateway]\nmax_tracks = true', "gateway.max_tracks"),
    ('[gateway]\nblocked_timeout_s = -1', "gateway.blocked_timeout_s"),
    ('[gateway]\nmax_ugv_speed_mps = 0', "gateway.max_ugv_speed_mps"),
    ('[gateway]\nstatus_period_s = 0', "gateway.status_period_s"),
    ('[gateway]\nugv_turn_rate_dps = 0', "gateway.ugv_turn_rate_dps"),
    ('[gateway]\nugv_join_timeout_s = 601', "gateway.ugv_join_timeout_s"),
    ('[gateway]\nobstacle_ttl_s = "3"', "gateway.obstacle_ttl_s"),
    ('[mavlink]\nuav_sysid = 0', "mavlink.uav_sysid"),
    ('[mavlink]\nuav_sysid = 256', "mavlink.uav_sysid"),
    ('[mavlink]\nsysid = 1', "mavlink.sysid"),
    ('[mavlink]\ncompid = 0', "mavlink.compid"),
    ('[mavlink]\nheartbeat_hz = 0', "mavlink.heartbeat_hz"),
    ('[mavlink]\nurl = "http://x"', "mavlink.url"),
    ('[mavlink]\nurl = "udpin:999.1.1.1:14550"', "mavlink.url"),
    ('[mavlink]\nurl = "udpin:0.0.0.0:65536"', "mavlink.url"),
    ('[mavlink]\nurl = "udpout:127.0.0.1:0"', "mavlink.url"),
    ('[mavlink]\nurl = "udpout:bad host:14550"', "mavlink.url"),
    ('[mavlink]\nurl = "udpin::::14550"', "mavlink.url"),
    ('[mavlink]\nurl = "tcp:127.0.0.1"', "mavlink.url"),
    ('[mavlink]\nurl = "serial:/dev/ttyUSB0:fast"', "mavlink.url"),
    ('[mavlink]\nurl = "/dev/ttyNOPE0:57600"', "mavlink.url"),
    ('[mavlink]\nurl = "serial:/dev/null:10"', "mavlink.url"),
    ('[mavlink]\nsigning_key_file = "missing.key"', "mavlink.signing_key_file"),
    ('[mavlink]\nsigning_key_file = "empty.key"', "mavlink.signing_key_file"),
    ('[mavlink]\nsigning_key_file = "two_lines.key"', "mavlink.signing_key_file"),
    ('[mavlink]\nsigning_key_file = "folder"', "mavlink.signing_key_file"),
    ('[zenoh]\nmode = "server"', "zenoh.mode"),
    ('[zenoh]\nmode = "client"', "zenoh.connect"),
    ('[zenoh]\nmode = "router"\nlisten = []', "zenoh.listen"),
    ('[zenoh]\nlisten = "tcp/127.0.0.1:7447"', "zenoh.listen"),
    ('[zenoh]\nlisten = ["tcp/127.0.0.1:70000"]', "zenoh.listen[0]"),
    ('[zenoh]\nlisten = ["http/127.0.0.1:7447"]', "zenoh.listen[0]"),
    ('[zenoh]\nlisten = ["tcp/127.0.0.1"]', "zenoh.listen[0]"),
    ('[zenoh]\nconnect = ["tcp/127.0.0.1:0"]', "zenoh.connect[0]"),
    ('[zenoh]\nconnect = ["tcp/foo bar:7447"]', "zenoh.connect[0]"),
    ('[zenoh]\nconnect = ["tcp/::1:7447"]', "zenoh.connect[0]"),
    ('[zenoh]\nlease_ms = 5', "zenoh.lease_ms"),
    ('[zenoh]\nlease_ms = 1.5', "zenoh.lease_ms"),
    ('[zenoh]\nkeep_alive = 0', "zenoh.keep_alive"),
    ('[zenoh]\nmulticast_scouting = 1', "zenoh.multicast_scouting"),
    ('[zenoh]\nfoo = 1', "zenoh.foo"),
    ('[zenoh.tls]\nroot_ca_certificate = "nope.pem"', "zenoh.tls.root_ca_certificate"),
    ('[zenoh.tls]\nenable_mtls = "yes"', "zenoh.tls.enable_mtls"),
    ('[zenoh.tls]\ncipher = "x"', "zenoh.tls.cipher"),
    ('[zenoh.usrpwd]\nuser = ""', "zenoh.usrpwd.user"),
    ('[zenoh.usrpwd]\ndictionary_file = "nope.txt"', "zenoh.usrpwd.dictionary_file"),
    ('[zenoh.access_control]\nenabled = "x"', "zenoh.access_control"),
    ('[zenoh]\naccess_control = 3', "zenoh.access_control"),
    ('[zenoh]\nconfig = 3', "zenoh.config"),
    ('[zenoh.config]\n"no/such/key" = 1', "zenoh.config.no/such/key"),
    ('[zenoh.config]\nx = 1979-05-27', "zenoh.config.x"),
    ('[zenoh.config]\nx = nan', "zenoh.config.x"),
    ('[record]\non_error = "ignore"', "record.on_error"),
    ('[record]\ndir = ""', "record.dir"),
    ('[record]\ndir = "afile"', "record.dir"),
    ('[gateway]\nx = 1\n[nonsense]\ny = 2', "[nonsense]"),
    ('mission = 3', "mission"),
]


@pytest.fixture
def cfgdir(tmp_path: Path) -> Path:
    (tmp_path / "empty.key").write_text("\n")
    (tmp_path / "two_lines.key").write_text("one\ntwo\n")
    (tmp_path / "folder").mkdir()
    (tmp_path / "afile").write_text("not a folder")
    return tmp_path


@pytest.mark.parametrize(("body", "key"), BAD, ids=[k for _, k in BAD])
def test_every_bad_value_is_one_input_error_naming_file_and_key(cfgdir, body, key):
    p = cfgdir / "m.toml"
    p.write_text(body + "\n")
    with pytest.raises(InputError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: "), msg
    assert key in ei.value.where, msg
    assert ei.value.problem and len(msg) < 400, msg


def test_problems_say_what_is_allowed(tmp_path):
    def problem(body: str) -> str:
        with pytest.raises(InputError) as ei:
            parse_config(tomllib.loads(body), "m.toml", tmp_path)
        return ei.value.problem

    assert problem("[gateway]\nreplan_period_s = 0") == \
        "must be a number >= 0.01 and <= 60, not 0"
    assert problem("[planner]\nn_lookahead = 1e9") == \
        "must be a whole number >= 1 and <= 50, not 1000000000.0"
    assert problem('[mission]\nmode = "fast"') == \
        "must be one of 'complete', 'greedy', 'paper', not 'fast'"
    assert problem("[mission]\nbogus = 1").startswith("unknown key (known: field_id, field,")
    assert "belongs in [gateway]" in problem("[planner]\nreplan_period_s = 1")
    assert problem('[planner]\nmode = "paper"') == "unknown key here: it belongs in [mission]"
    assert problem("[gateway]\nsysid = 3") == "unknown key here: it belongs in [mavlink]"
    assert problem("[mission]\nugv_speed_mps = 3") == "unknown key here: it belongs in [gateway]"
    # zenoh's own complaints, without their Rust debug wrapping
    assert problem('[zenoh.access_control]\nenabled = "x"').endswith(
        'invalid type: string "x", expected a boolean')
    assert problem('[zenoh.config]\n"no/such" = 1').endswith(": unknown key")


def test_record_dir_must_be_writable(tmp_path, monkeypatch):
    import os

    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if Path(p) == tmp_path else real(p, m))
    with pytest.raises(InputError, match="record.dir"):
        parse_config({"record": {"dir": "runs/deeper"}}, "m", tmp_path)
    assert not (tmp_path / "runs").exists()


def test_defaults_round_trip_through_render_and_parse(tmp_path):
    cfg = load_config(None)
    text = render_config(cfg)
    back = parse_config(tomllib.loads(text), "printed", tmp_path)
    _same(cfg, back)
    assert render_config(back) == text
    assert msgspec.to_builtins(back.gateway) == DEFAULTS["gateway"]


def _same(a: MissionConfig, b: MissionConfig) -> None:
    for name in ("mission", "planner", "gateway", "mavlink", "zenoh", "record"):
        if name == "planner":
            # the printed [planner] also carries the derived values; they parse back equal
            continue
        assert getattr(a, name) == getattr(b, name), name
    assert a.params == b.params
    assert (a.field_id, a.field, a.ugvs, a.starts, a.mode, a.origin) == \
        (b.field_id, b.field, b.ugvs, b.starts, b.mode, b.origin)


def test_defaults_are_the_agreed_ones():
    cfg = load_config(None)
    m, g, mv, r = cfg.mission, cfg.gateway, cfg.mavlink, cfg.record
    assert (m.mode, m.coverage, m.rows_wait_s, m.row_merge_iou, m.min_row_confidence) == \
        ("complete", "nodes", 30.0, 0.5, 0.5)
    assert cfg.planner.route_budget_s == 2.0 and cfg.params.n_lookahead == 3
    assert (g.max_tracks, g.blocked_timeout_s, g.max_ugv_speed_mps) == (64, 300.0, 5.0)
    assert (mv.sysid, mv.compid, mv.heartbeat_hz) == (250, 191, 1.0)
    assert (r.dir, r.on_error) == ("runs", "hold")
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"] and cfg.zenoh.mode == "peer"


def test_sections_read_as_attributes_and_as_mappings():
    cfg = load_config(None)
    assert cfg.gateway.ugv_speed_mps == cfg.gateway["ugv_speed_mps"] == 1.0
    assert cfg.mavlink.get("url") == "udpin:0.0.0.0:14550"
    assert cfg.zenoh.get("lease_ms") is None and cfg.zenoh.get("lease_ms", 7) == 7
    assert "lease_ms" not in cfg.zenoh and "mode" in cfg.zenoh
    with pytest.raises(KeyError):
        cfg.gateway["nope"]
    with pytest.raises(KeyError):
        cfg.zenoh["lease_ms"]                       # unset optional key
    assert dict(cfg.zenoh)["listen"] == ["tcp/127.0.0.1:7447"]
    assert set(cfg.gateway) == set(DEFAULTS["gateway"])
    with pytest.raises(AttributeError):
        cfg.gateway.ugv_speed_mps = 2.0              # type: ignore[misc]


def test_derived_planner_values_follow_the_gateway(tmp_path):
    doc = tomllib.loads("[gateway]\nugv_speed_mps = 2.0\nugv_turn_rate_dps = 45\n"
                        "replan_period_s = 0.25\nmax_ugv_speed_mps = 4.0\n")
    cfg = parse_config(doc, "m.toml", tmp_path)
    assert cfg.params.ugv_speed_mps == 2.0
    assert math.isclose(cfg.params.safety_horizon_s, 2 * 180 / 45 + 2 * 0.25)
    fixed = parse_config(tomllib.loads("[gateway]\nsafety_horizon_s = 7.5\n"), "m", tmp_path)
    assert fixed.params.safety_horizon_s == 7.5
    # the printed config carries them and parses back unchanged
    again = parse_config(tomllib.loads(render_config(cfg)), "printed", tmp_path)
    assert again.params == cfg.params


def test_planner_aliases_and_modes(tmp_path):
    cfg = parse_config(tomllib.loads("[planner]\nlambda = 0.5\nN = 7\nv0 = 2.0\nd0 = 3.0\n"
                                     "[mission]\nmode = \"paper\"\n"), "m", tmp_path)
    p = cfg.params
    assert (p.lam, p.n_lookahead, p.v0_mps, p.d0_m, p.mode) == (0.5, 7, 2.0, 3.0, "paper")
    for mode in ("complete", "greedy", "paper"):
        c = parse_config({"mission": {"mode": mode}}, "m", tmp_path)
        assert c.params.mode == mode == c.mode


def test_rows_from_uav_makes_the_field_optional(tmp_path):
    cfg = parse_config({"mission": {"rows_from_uav": True, "field": ""}}, "m", tmp_path)
    assert cfg.rows_from_uav and cfg.field == "" and cfg.rows_wait_s == 30.0
    with pytest.raises(InputError, match="mission.field"):
        parse_config({"mission": {"field": ""}}, "m", tmp_path)


def _full_config(d: Path) -> Path:
    """A config with every file it can name, all present and valid."""
    (d / "certs").mkdir()
    for n in ("ca.pem", "gw.pem", "gw-key.pem"):
        (d / "certs" / n).write_text("-----BEGIN CERTIFICATE-----\n")
    (d / "signing.key").write_text("a" * 64 + "\n")
    (d / "creds.txt").write_text("gateway:secret\n")
    p = d / "mission.toml"
    p.write_text("""
[mission]
field_id = "north-40"
field = "north.geojson"
ugvs = ["r1", "r2"]
starts = [0, 5]
mode = "greedy"
coverage = "rows"
origin = [38.5, -121.7]

[planner]
alpha = 4.0
N = 5
route_budget_s = 1.5

[gateway]
ugv_speed_mps = 1.5
max_tracks = 32
blocked_timeout_s = 120

[mavlink]
url = "udpin:[::1]:14550"
uav_sysid = 3
signing_key_file = "signing.key"
sysid = 200
heartbeat_hz = 2.0

[zenoh]
mode = "client"
connect = ["tls/router.local:7447", "tcp/[fe80::1%eth0]:7447"]
listen = ["tls/0.0.0.0:0"]
lease_ms = 1000
keep_alive = 4

[zenoh.tls]
root_ca_certificate = "certs/ca.pem"
connect_certificate = "certs/gw.pem"
connect_private_key = "certs/gw-key.pem"
enable_mtls = true

[zenoh.usrpwd]
user = "gateway"
password = "secret"

[zenoh.config]
"transport/link/tx/queue/congestion_control/drop/wait_before_drop" = 1000

[record]
dir = "recs"
on_error = "continue"
""")
    return p


def test_a_full_config_loads_and_its_printout_parses_back_identically(tmp_path):
    p = _full_config(tmp_path)
    cfg = load_config(p)
    assert cfg.zenoh.tls.enable_mtls is True and cfg.zenoh["lease_ms"] == 1000
    assert cfg.params.n_lookahead == 5 and cfg.planner.route_budget_s == 1.5
    assert cfg.record_dir == tmp_path / "recs" and cfg.record.on_error == "continue"
    printed = tmp_path / "printed.toml"
    printed.write_text(render_config(cfg))
    back = load_config(printed)
    _same(cfg, back)
    assert render_config(back) == printed.read_text()


def test_zenoh_section_builds_a_zenoh_config_as_the_runner_passes_it(tmp_path):
    from adapters.zenoh_session import zenoh_config

    cfg = load_config(_full_config(tmp_path))
    zc = zenoh_config(cfg.zenoh, cfg.base_dir)  # type: ignore[arg-type]  # a Mapping at run time
    assert zc.get_json("mode") == '"client"'
    assert "router.local:7447" in zc.get_json("connect/endpoints")
    plain = zenoh_config(msgspec.to_builtins(cfg.zenoh), cfg.base_dir)
    assert plain.get_json("connect/endpoints") == zc.get_json("connect/endpoints")


def test_print_config_cli_output_parses_back_identically(tmp_path):
    p = _full_config(tmp_path)
    r1 = subprocess.run(CMD + ["run", "--config", str(p), "--print-config"], capture_output=True,
                        text=True, timeout=60, cwd=tmp_path)
    assert r1.returncode == 0, r1.stderr
    (tmp_path / "printed.toml").write_text(r1.stdout)
    r2 = subprocess.run(CMD + ["run", "--config", "printed.toml", "--print-config"],
                        capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r2.returncode == 0, r2.stderr
    assert r2.stdout == r1.stdout
    assert tomllib.loads(r1.stdout)["mavlink"]["sysid"] == 200
    r3 = subprocess.run(CMD + ["run", "--print-config"], capture_output=True, text=True,
                        timeout=60, cwd=tmp_path)
    assert tomllib.loads(r3.stdout)["gateway"] == DEFAULTS["gateway"]


@pytest.mark.parametrize("body", [
    '[gateway]\nreplan_period_s = 0',
    '[mavlink]\nurl = "udpout:127.0.0.1:0"',
    '[mavlink]\nsigning_key_file = "missing.key"',
    '[zenoh.tls]\nroot_ca_certificate = "nope.pem"',
    '[zenoh]\nlisten = ["tcp/127.0.0.1:99999"]',
    '[zenoh.config]\n"no/such/key" = 1',
    'not toml at all [',
])
def test_run_with_a_bad_config_leaves_nothing_and_prints_one_line(tmp_path, body):
    """A valid field is there, so only the config stops the run; it stops before any
    recording folder, socket or log line."""
    import json

    from planner.field import DEFAULT_ORIGIN, grid_field

    (tmp_path / "field.geojson").write_text(json.dumps(
        grid_field(2, 2, 10, 2, 1, DEFAULT_ORIGIN).to_geojson()))
    (tmp_path / "bad.toml").write_text(body + "\n")
    r = subprocess.run(CMD + ["run", "--config", "bad.toml"], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("fieldgw: error: bad.toml: "), lines[0]
    assert r.stdout == ""
    assert not (tmp_path / "runs").exists()


def test_loading_opens_no_socket_and_writes_no_file(tmp_path, monkeypatch):
    import builtins
    import io

    import zenoh

    p = _full_config(tmp_path)
    before = sorted(x.name for x in tmp_path.rglob("*"))

    def no_socket(*a: Any, **k: Any) -> Any:
        raise AssertionError("a socket was opened")

    real_open = builtins.open

    def read_only_open(file: Any, mode: str = "r", *a: Any, **k: Any) -> Any:
        if any(c in mode for c in "wax+"):
            raise AssertionError(f"{file} opened for writing")
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr(socket, "socket", no_socket)
    monkeypatch.setattr(zenoh, "open", no_socket)
    monkeypatch.setattr(builtins, "open", read_only_open)
    monkeypatch.setattr(io, "open", read_only_open)
    cfg = load_config(p)
    monkeypatch.undo()
    assert cfg.mavlink.sysid == 200
    assert sorted(x.name for x in tmp_path.rglob("*")) == before


def test_signing_key_forms(tmp_path):
    (tmp_path / "hex.key").write_text("0123456789abcdef" * 4 + "\n")
    (tmp_path / "pass.key").write_text("correct horse battery staple\n")
    for k in ("hex.key", "pass.key", str(tmp_path / "hex.key")):
        cfg = parse_config({"mavlink": {"signing_key_file": k}}, "m", tmp_path)
        assert cfg.path(cfg.mavlink.signing_key_file).is_file()
    # a recorded config read on another machine: the file is not looked at
    cfg = parse_config({"mavlink": {"signing_key_file": "gone.key"}}, "m", tmp_path,
                       check_files=False)
    assert cfg.mavlink.signing_key_file == "gone.key"


def test_file_level_problems(tmp_path):
    big = tmp_path / "big.toml"
    big.write_bytes(b"# " + b"x" * MAX_CONFIG_BYTES + b"\n")
    with pytest.raises(InputError, match="larger than"):
        load_config(big)
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'[mission]\nfield_id = "\xe9"\n')
    with pytest.raises(InputError, match="not UTF-8"):
        load_config(latin)
    deep = tmp_path / "deep.toml"
    deep.write_text("[zenoh.config]\nx = " + "[" * 50_000 + "]" * 50_000 + "\n")
    with pytest.raises(InputError):
        load_config(deep)
    nested = tmp_path / "nested.toml"
    nested.write_text("[zenoh.config]\nx = " + "[" * 40 + "]" * 40 + "\n")
    with pytest.raises(InputError, match="zenoh.config.x"):
        load_config(nested)
    with pytest.raises(InputError, match="cannot read"):
        load_config(tmp_path / "absent.toml")
    with pytest.raises(InputError, match="cannot read"):
        load_config(tmp_path)


def test_params_from_recordings_old_and_new():
    old = {"mission": {"mode": "complete"},
           "planner": {"alpha": 5.0, "safety_horizon_s": 4.4, "ugv_speed_mps": 8.0,
                       "n_lookahead": 3}}
    p = params_from_recording(old, "rec.mcap (mission.toml)")
    assert (p.safety_horizon_s, p.ugv_speed_mps) == (4.4, 8.0)
    cfg = load_config(None)
    new = tomllib.loads(render_config(cfg))
    assert params_from_recording(new, "rec") == cfg.params
    assert params_from_recording({}, "rec", "paper").mode == "paper"
    with pytest.raises(InputError, match="rec"):
        params_from_recording({"planner": {"alpha": -1}}, "rec")


@pytest.mark.parametrize(("planner", "key"), [
    ({"n_lookahead": 1e9}, "planner.n_lookahead"),
    ({"N": 10 ** 9}, "planner.N"),
    ({"alpha": float("nan")}, "planner.alpha"),
    ({"safety_horizon_s": 1e30}, "planner.safety_horizon_s"),
    ({"v0_mps": "fast"}, "planner.v0_mps"),
    ({"lambda": [1, 2]}, "planner.lambda"),
])
def test_a_hostile_recorded_planner_table_is_refused_naming_the_key(planner, key):
    """Replay takes its planner parameters from the recording: same bounds as a config."""
    with pytest.raises(InputError) as ei:
        params_from_recording({"planner": planner}, "rec.mcap (mission.toml)")
    assert ei.value.where == f"key {key}" and "\n" not in str(ei.value)
    with pytest.raises(InputError, match="mission.mode"):
        params_from_recording({"mission": {"mode": "turbo"}}, "rec")
    # unknown keys of another version are skipped, not refused
    assert params_from_recording({"planner": {"future_knob": 1, 3: 4}}, "rec") == Params()


def test_docs_list_every_key_with_its_default_unit_and_bounds():
    text = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    for sec in [*SECTIONS, *SUBSECTIONS]:
        assert f"[{sec}]" in text, sec
        for key, default, unit, bounds, doc in key_reference(sec):
            row = f"| `{key}` | `{default}` | {unit or '-'} | {bounds} | {doc} |"
            assert row in text, f"docs/config.md: the row of {sec}.{key} should read {row}"


def test_every_key_is_read_by_something():
    """No key that nothing reads (the old mission.scenario)."""
    import re

    texts = [p.read_text(encoding="utf-8") for d in ("gateway", "adapters", "planner")
             for p in (ROOT / d).rglob("*.py") if ROOT / "gateway" / "config" not in p.parents]
    for sec, cls in {**SECTIONS, **SUBSECTIONS}.items():
        for key in cls.__struct_fields__:
            pat = re.compile(rf"\b{re.escape(key)}\b")
            assert any(pat.search(t) for t in texts), f"nothing reads {sec}.{key}"


# -- property tests ---------------------------------------------------------------------------

_KEYS = {sec: list(cls.__struct_fields__) + ["N", "lambda", "x"] for sec, cls in SECTIONS.items()}
_scalar = st.one_of(
    st.integers(min_value=-(2 ** 70), max_value=2 ** 70), st.integers(-5, 300),
    st.floats(allow_nan=True, allow_infinity=True), st.booleans(), st.text(max_size=12),
    st.sampled_from(["complete", "greedy", "paper", "rows", "peer", "client", "router", "hold",
                     "udpin:127.0.0.1:0", "udpout:[::1]:14550", "tcp/127.0.0.1:7447",
                     "tls/h.local:0", "ugv1", "a" * 70]),
    st.dates(), st.datetimes(), st.times())
_value = st.recursive(_scalar, lambda c: st.lists(c, max_size=4) | st.dictionaries(
    st.text(max_size=6), c, max_size=3), max_leaves=8)


@st.composite
def _docs(draw: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {}
    for sec in draw(st.lists(st.sampled_from([*SECTIONS, "extra"]), max_size=4, unique=True)):
        keys = _KEYS.get(sec, ["x"])
        if draw(st.integers(0, 9)) == 0:
            doc[sec] = draw(_value)
            continue
        doc[sec] = {k: draw(_value) for k in draw(st.lists(st.sampled_from(keys), max_size=4,
                                                            unique=True))}
    return doc


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_docs())
# found by hypothesis: a key with a newline, a TOML date, a control character zenoh echoes
@example(doc={"zenoh": {"access_control": {"\n": dt.date(2000, 1, 1)}}})
@example(doc={"zenoh": {"access_control": {"\n": 0}}})
@example(doc={"zenoh": {"access_control": {"\x1f": 0}}})
def test_random_configs_parse_or_raise_input_error(tmp_path_factory, doc):
    d = tmp_path_factory.getbasetemp()
    try:
        cfg = parse_config(doc, "rand.toml", d)
    except InputError as e:
        assert "\n" not in str(e) and str(e).startswith("rand.toml: ")
        return
    # what parses, prints and parses back the same
    again = parse_config(tomllib.loads(render_config(cfg)), "printed", d)
    assert again.params == cfg.params and again.gateway == cfg.gateway


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_random_text_loads_or_raises_input_error(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("t") / "m.toml"
    p.write_text(text, encoding="utf-8")
    try:
        load_config(p)
    except InputError as e:
        assert "\n" not in str(e) and str(e).startswith(f"{p}: ")


def _valid_value(sec: str, key: str) -> st.SearchStrategy[Any]:
    """Values the schema allows, drawn from its own bounds."""
    from gateway.config.schema import strip_type, type_meta

    tp = get_type_hints(SECTIONS[sec], include_extras=True)[key]
    base, metas = strip_type(tp), type_meta(tp)

    def bound(a: str) -> Any:
        return next((getattr(m, a) for m in metas if getattr(m, a) is not None), None)

    lo, hi = bound("ge"), bound("le")
    if bound("gt") is not None:
        lo = bound("gt") + 1e-6
    if base is int:
        return st.integers(lo, hi)
    return st.floats(lo, hi, allow_nan=False)


_NUMERIC = [(s, k) for s in ("planner", "gateway", "mavlink") for k in
            SECTIONS[s].__struct_fields__
            if k not in ("safety_horizon_s", "ugv_speed_mps",
                                                    "max_ugv_speed_mps", "sysid", "uav_sysid")
            and get_type_hints(SECTIONS[s])[k] in (int, float)]


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_valid_random_values_round_trip_exactly(tmp_path_factory, data):
    d = tmp_path_factory.getbasetemp()
    doc: dict[str, dict[str, Any]] = {}
    for sec, key in data.draw(st.lists(st.sampled_from(_NUMERIC), max_size=6, unique=True)):
        doc.setdefault(sec, {})[key] = data.draw(_valid_value(sec, key))
    cfg = parse_config(doc, "valid.toml", d)
    text = render_config(cfg)
    back = parse_config(tomllib.loads(text), "printed", d)
    _same(cfg, back)
    assert render_config(back) == text


def test_toml_strings_round_trip():
    from gateway.config.toml_out import toml_value

    for s in ["plain", 'quo"te', "back\\slash", "tab\tnew\nline", "\x7f\x00\x1f", "é ✓ 🚜",
              "", "'"]:
        assert tomllib.loads(f"k = {toml_value(s)}")["k"] == s
    for v in [1e-9, 5.0, 1e300, -0.0, 123456789.125, [1, 2.5, "x"], {"a b": {"c": [True]}},
              dt.date(2020, 1, 1).isoformat()]:
        assert tomllib.loads(f"k = {toml_value(v)}")["k"] == v


_plain = st.recursive(
    st.one_of(st.text(), st.booleans(), st.integers(-(2 ** 63), 2 ** 63 - 1),
              st.floats(allow_nan=False, allow_infinity=False)),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=3),
    max_leaves=10)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.text(max_size=10), _plain, max_size=4))
@example({"0\n": {}})            # found by the random profile: a key ending in a newline
@example({"0\n": []})
def test_toml_writer_round_trips_any_plain_table(table):
    """The hand-written writer against tomllib: any keys, any strings, any finite float."""
    from gateway.config.toml_out import toml_table

    text = "\n".join(toml_table("t", table))
    assert tomllib.loads(text)["t"] == table


def test_the_configs_the_repository_writes_load(tmp_path):
    """The fault rig's and the benches' mission configs (the demo's is run end to end)."""
    from bench._procs import mission_toml
    from tests.fault_rig import FaultRig

    for speedup in (1.0, 8.0):
        root = tmp_path / f"rig{speedup}"
        root.mkdir()
        cfg = load_config(FaultRig(root, speedup=speedup).config_path)   # starts nothing yet
        assert cfg.gateway.ugv_speed_mps == speedup <= cfg.gateway.max_ugv_speed_mps
    for speed in (1.0, 4.0, 12.0):
        p = mission_toml(tmp_path / f"bench{speed}.toml", tmp_path / "f.geojson", "bench",
                         ["u1", "u2"], [0, 5], 14550, 7447, tmp_path / "runs", speed)
        assert load_config(p).gateway.ugv_speed_mps == speed


def test_the_typical_config_of_the_docs_loads(tmp_path):
    text = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    block = text.split("## A typical config", 1)[1].split("```toml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "certs").mkdir()
    for n in ("ca.pem", "gateway.pem", "gateway-key.pem"):
        (tmp_path / "certs" / n).write_text("pem\n")
    (tmp_path / "signing.key").write_text("a passphrase\n")
    (tmp_path / "mission.toml").write_text(block)
    cfg = load_config(tmp_path / "mission.toml")
    assert cfg.field_id == "north-40" and cfg.zenoh.mode == "client"
