"""Several fields, one network: two gateways (``fieldgw run``) for two fields, each with its own
mock UAV and two mock UGVs with the *same* ids (``ugv1``, ``ugv2``), all clients of one Zenoh
router process. A bystander session subscribed to ``fieldgw/**`` sees every waypoint and
state on the network; ``fieldgw status`` lists both fields from their queryables.

No waypoint crosses fields: every waypoint on ``fieldgw/<F>/ugv/<u>/waypoint`` is a node of
field F, and every state a UGV of field F reports lies on field F (the fields are 120 m apart,
so a UGV that took the other gateway's waypoint would be seen there).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from adapters.zenoh_payloads import decode_state, decode_waypoint, parse_ugv_key
from adapters.zenoh_session import open_session
from planner.field import DEFAULT_ORIGIN, Field, grid_field
from tests.procs import Proc, free_port, free_tcp_port, start, stop

CMD = [sys.executable, "-m", "gateway"]
SPEED = 4.0
FIELDS = {"north": DEFAULT_ORIGIN,
          "south": (DEFAULT_ORIGIN[0] - 120 / 111_320.0, DEFAULT_ORIGIN[1])}
UGVS = ("ugv1", "ugv2")


@dataclass
class Spy:
    """Every sample under ``fieldgw/**``: (key, payload)."""

    got: list[tuple[str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, s: zenoh.Sample) -> None:
        with self.lock:
            self.got.append((str(s.key_expr), s.payload.to_bytes()))

    def samples(self, kind: str) -> list[tuple[str, str, bytes, str]]:
        """(field, ugv, payload, key) of every ``kind`` sample."""
        out = []
        with self.lock:
            got = list(self.got)
        for k, p in got:
            parsed = parse_ugv_key(k)
            if parsed is not None and parsed[2] == kind:
                out.append((parsed[0], parsed[1], p, k))
        return out


def write_mission(root: Path, field_id: str, origin: tuple[float, float], router: str,
                  mav_port: int) -> tuple[Path, Path, Field]:
    f = grid_field(2, 2, 10, 2, 1, origin)
    d = root / field_id
    d.mkdir()
    fpath = d / "field.geojson"
    fpath.write_text(json.dumps(f.to_geojson()), encoding="utf-8")
    cfg = d / "mission.toml"
    cfg.write_text(f"""[mission]
field_id = "{field_id}"
field = "field.geojson"
ugvs = {json.dumps(list(UGVS))}
starts = [0, {f.n_nodes - 1}]
mode = "complete"

[planner]
v0_mps = {SPEED}

[gateway]
ugv_speed_mps = {SPEED}
ugv_turn_rate_dps = 720.0
max_duration_s = 150.0
replan_period_s = 0.2
status_period_s = 0.5

[mavlink]
url = "udpin:127.0.0.1:{mav_port}"
uav_sysid = 1

[zenoh]
mode = "client"
connect = ["{router}"]
listen = []
lease_ms = 1000

[record]
dir = "runs"
""", encoding="utf-8")
    return cfg, fpath, f


def status_cli(router: str, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(CMD + ["status", "--connect", router, "--timeout", "3", *extra],
                          capture_output=True, text=True, timeout=60)


@pytest.fixture
def router() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen", ep], "READY", 20)
    try:
        yield ep
    finally:
        stop(r)


def _near_any_node(f: Field, x: float, y: float, tol_m: float) -> bool:
    return bool(np.min(np.hypot(f.xy_m[:, 0] - x, f.xy_m[:, 1] - y)) <= tol_m)


def _inside(f: Field, x: float, y: float, margin_m: float) -> bool:
    lo, hi = f.xy_m.min(axis=0) - margin_m, f.xy_m.max(axis=0) + margin_m
    return bool(lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_two_fields_one_router_no_waypoint_crosses_and_status_lists_both(
        router: str, tmp_path: Path) -> None:
    spy = Spy()
    bystander = open_session({"mode": "client", "connect": [router]})
    sub = bystander.declare_subscriber("fieldgw/**", spy)
    procs: list[Proc] = []
    fields: dict[str, Field] = {}
    gws: dict[str, Proc] = {}
    try:
        setups = {}
        for fid, origin in FIELDS.items():
            setups[fid] = write_mission(tmp_path, fid, origin, router, free_port())
            fields[fid] = setups[fid][2]
        for fid, (cfg, _fp, _f) in setups.items():
            gws[fid] = start(CMD + ["run", "--config", str(cfg)], r"^READY gateway", 60)
            procs.append(gws[fid])
        for fid, (_cfg, fpath, f) in setups.items():
            for u, n in zip(UGVS, (0, f.n_nodes - 1), strict=True):
                procs.append(start(CMD + [
                    "mock", "ugv", "--id", u, "--field-id", fid, "--field", str(fpath),
                    "--start-node", str(n), "--speed-mps", str(SPEED), "--turn-rate-dps", "720",
                    "--zenoh-mode", "client", "--zenoh-connect", router], f"READY {u}", 30))
        # both fields answer `fieldgw status` while they run (asked again while one of the
        # two has not answered yet: on a loaded machine a gateway can miss one 3 s window)
        doc: dict[str, Any] = {}
        for _ in range(6):
            r = status_cli(router, "--json")
            assert r.returncode == 0, r.stderr
            doc = json.loads(r.stdout)
            if set(doc) == set(FIELDS):
                break
        assert set(doc) == set(FIELDS), doc.keys()
        for fid in FIELDS:
            ugvs = doc[fid]["progress"]["ugvs"]
            assert set(ugvs) == set(UGVS), ugvs
        for _ in range(6):
            text = status_cli(router)
            assert text.returncode == 0, text.stderr
            if all(f"field {fid}:" in text.stdout for fid in FIELDS):
                break
        for fid in FIELDS:
            assert f"field {fid}:" in text.stdout, text.stdout
        assert "ugv1: present" in text.stdout and "UAV link" in text.stdout, text.stdout
        one = status_cli(router, "--json", "--field", "south")
        assert one.returncode == 0 and set(json.loads(one.stdout)) == {"south"}
        for cfg, fpath, _f in setups.values():
            mav = cfg.read_text().split('url = "udpin:127.0.0.1:')[1].split('"')[0]
            procs.append(start(CMD + ["mock", "uav", "--mavlink", f"udpout:127.0.0.1:{mav}",
                                      "--field", str(fpath), "--scenario", "none"],
                               "READY", 30))
        results = {}
        for fid, gw in gws.items():
            line = gw.wait_line(r"^RESULT ", 200)
            assert line is not None, (fid, gw.stderr_text()[-3000:])
            results[fid] = json.loads(line.split(" ", 1)[1])
        for fid, res in results.items():
            assert res["reason"] == "covered", (fid, res)
        time.sleep(0.3)
    finally:
        for p in reversed(procs):
            stop(p)
        sub.undeclare()
        bystander.close()
    # -- no waypoint crossed fields ---------------------------------------------------------
    wps = spy.samples("waypoint")
    assert {(f, u) for f, u, _, _ in wps} == {(f, u) for f in FIELDS for u in UGVS}, \
        "every UGV of both fields got waypoints"
    for fid, _u, p, key in wps:
        wp = decode_waypoint(key, p)
        own, other = fields[fid], fields[next(f for f in FIELDS if f != fid)]
        x, y = own.frame.to_enu(wp.lat, wp.lon)
        assert _near_any_node(own, float(x), float(y), 0.01), (key, wp)
        ox, oy = other.frame.to_enu(wp.lat, wp.lon)
        assert not _inside(other, float(ox), float(oy), 20.0), (key, wp)
    states = spy.samples("state")
    assert len(states) > 100
    for fid, _u, p, key in states:
        st = decode_state(key, p)
        own = fields[fid]
        x, y = own.frame.to_enu(st.lat, st.lon)
        assert _inside(own, float(x), float(y), 1.0), (key, st)
    # nothing answers once both gateways are gone
    r = status_cli(router, "--timeout", "1")
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "no field answered" in r.stdout


def test_status_cli_exits_1_when_nobody_answers(router: str) -> None:
    r = subprocess.run(CMD + ["status", "--connect", router, "--timeout", "0.5", "--json"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and json.loads(r.stdout) == {}, (r.stdout, r.stderr)


def test_status_cli_bad_flags_exit_2() -> None:
    for flags in (["--timeout", "0"], ["--timeout", "nan"], ["--field", "a/*"],
                  ["--connect", "nonsense"]):
        r = subprocess.run(CMD + ["status", *flags], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2, (flags, r.stdout, r.stderr)
        assert r.stderr.count("\n") == 1, r.stderr


def test_status_formatting_tolerates_odd_answers() -> None:
    from gateway.cli.status import format_field

    assert format_field("x", {})[0].startswith("field x: -")
    lines = format_field("f", {"progress": {"covered_fraction": 0.5, "visited": 8,
                                            "to_visit": 16, "step": 3, "H": 1.5,
                                            "ugvs": {"u1": {"present": True, "node": 3,
                                                            "target": 4, "distance_m": 12.0}}},
                               "links": {"uav": "lost", "ugvs": {"u1": True, "u2": False}},
                               "counters": {"zenoh_rej_jump": 3, "mavlink_rejected_x": 2,
                                            "other": 9}})
    assert lines[0] == "field f: 50% covered (8/16 nodes), step 3, H 1.5, UAV link lost"
    assert lines[1] == "  u1: present, node 3 -> 4, 12.0 m driven"
    assert lines[2] == "  u2: ABSENT, node ?"
    assert lines[3] == "  inputs rejected: 5"
    odd: dict[str, Any] = {"progress": {"covered_fraction": float("nan"), "ugvs": [1]},
                           "links": "x", "counters": {"a": "b"}}
    assert format_field("g", odd)[0].startswith("field g: -")


def test_status_cli_against_a_peer_gateway_on_loopback() -> None:
    """The default setup has no router: `fieldgw status --connect` the gateway's own listen
    endpoint (a client session to a peer) gets its answer."""
    import asyncio

    from adapters.ugv_link import UgvLink

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    session = open_session({"mode": "peer", "listen": [ep]})
    link = UgvLink(session, "east", ["u1"], loop, lambda ev: None)
    try:
        link.serve_status(lambda: {"progress": {"covered_fraction": 0.5, "visited": 2,
                                                "to_visit": 4, "ugvs": {"u1": {
                                                    "present": False, "node": None}}},
                                   "links": {"uav": "lost", "ugvs": {"u1": False}}})
        r = status_cli(ep)
        assert r.returncode == 0, r.stderr
        assert r.stdout.splitlines()[:2] == ["field east: 50% covered (2/4 nodes), UAV link lost",
                                             "  u1: ABSENT, node ?"], r.stdout
    finally:
        link.close()
        session.close()
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()
