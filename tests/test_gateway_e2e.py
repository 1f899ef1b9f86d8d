"""End to end, in processes on loopback: gateway + mock UAV + 3 mock UGVs (``fieldgw demo``)."""

import json
import re
import subprocess
import sys

import pytest
from mcap.reader import make_reader

CMD = [sys.executable, "-m", "gateway"]
CHANNELS = {"/mavlink/in", "/uav/state", "/obstacles", "/planner/step", "/viz/field",
            "/viz/obstacles"}


@pytest.mark.timeout(240)
# regular in the default suite; sudden, mud and headon (their plans are the golden
# scenarios' of tests/test_golden.py) through the whole gateway with the soaks
@pytest.mark.parametrize("scenario", ["regular", pytest.param("sudden", marks=pytest.mark.soak),
                                      pytest.param("mud", marks=pytest.mark.soak),
                                      pytest.param("headon", marks=pytest.mark.soak)])
def test_demo_mission_completes_and_replays(tmp_path, scenario):
    out = tmp_path / "demo"
    r = subprocess.run(CMD + ["demo", "--scenario", scenario, "--out", str(out), "--speedup", "8", "--route-budget", "0.5",
                              "--timeout", "150"], capture_output=True, text=True, timeout=220)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "100% covered" in r.stdout
    # the mission shows as it runs (a pipe: plain progress lines with a bar)
    progress = [ln for ln in r.stdout.splitlines() if "] [" in ln and "covered" in ln]
    assert len(progress) >= 2, r.stdout
    # UGV states (10 Hz) against the machine's track extrapolated to the same instant; the
    # grid's lanes are exactly 1 m apart, so allow the sampling error of a 10 Hz report.
    d = re.search(r"min distance to machinery ([0-9.]+) m", r.stdout)
    if scenario != "mud":
        assert d is not None and float(d.group(1)) >= 0.9, r.stdout
    recs = sorted((out / "runs").glob("*.mcap"))
    assert len(recs) == 1
    with recs[0].open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert topics >= CHANNELS
        assert any(t.endswith("/waypoint") for t in topics)
        assert any(t.endswith("/state") for t in topics)
        steps = [json.loads(m.data) for _s, c, m in reader.iter_messages(topics=["/planner/step"])]
    assert steps and steps[-1]["inputs"]["visited"]
    # every message the gateway counted in and out is in the recording
    from adapters.mcap_read import open_recording

    rec = open_recording(recs[0])
    counters = json.loads(rec.metadata()["result"]["counters"])
    counts = rec.counts()
    assert counts["/mavlink/in"] == counters["datagrams"] > 0
    assert sum(n for t, n in counts.items() if t.startswith("/zenoh/in/")) == counters["zenoh_in"]
    waypoints = sum(n for t, n in counts.items() if t.endswith("/waypoint"))
    assert waypoints == counters["waypoints"] > 0
    assert counts["/planner/step"] == counters["steps"]
    # the Foxglove views decode as their schemas say
    for _t, _ts, data in rec.messages(["/viz/ugv/ugv1"]):
        fix = json.loads(data)
        assert {"latitude", "longitude", "timestamp"} <= set(fix)
        break
    else:
        raise AssertionError("no /viz/ugv/ugv1 message")
    # the whole gateway replays byte-identical: every waypoint and every planner step
    chk = subprocess.run(CMD + ["replay", str(recs[0]), "--check"], capture_output=True,
                         text=True, timeout=240)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    assert "whole gateway replayed" in chk.stdout and "identical" in chk.stdout
    n_wp = int(re.search(r"(\d+) waypoints", chk.stdout).group(1))
    assert n_wp == waypoints, chk.stdout
    n_steps = int(re.search(r"(\d+) planner steps", chk.stdout).group(1))
    assert n_steps == counts["/planner/step"], chk.stdout
    assert (out / "plots").is_dir() and any((out / "plots").glob("*.png"))
    if scenario == "regular":
        # the planner-only check (a mode of its own, the same on every scenario: once)
        chk = subprocess.run(CMD + ["replay", str(recs[0]), "--check", "--planner-only"],
                             capture_output=True, text=True, timeout=120)
        assert chk.returncode == 0 and "all decisions identical" in chk.stdout, chk.stdout
        # a recording cut in the middle (a power cut): inspect and replay read what is
        # intact, say where it ends, and leave the file as it is
        cut = tmp_path / "cut.mcap"
        data = recs[0].read_bytes()
        cut.write_bytes(data[: len(data) // 2])
        before = cut.read_bytes()
        ins = subprocess.run(CMD + ["inspect", str(cut)], capture_output=True, text=True,
                             timeout=60)
        assert ins.returncode == 0 and "INCOMPLETE" in ins.stdout.upper(), ins.stdout
        chk = subprocess.run(CMD + ["replay", str(cut), "--check"], capture_output=True,
                             text=True, timeout=120)
        assert chk.returncode == 1, chk.stdout + chk.stderr       # a partial check fails...
        assert "only part of the mission was checked" in chk.stdout
        assert re.search(r"\d+ waypoints and \d+ planner steps", chk.stdout), chk.stdout
        chk = subprocess.run(CMD + ["replay", str(cut), "--check", "--allow-partial"],
                             capture_output=True, text=True, timeout=120)
        assert chk.returncode == 0 and "ends early" in chk.stdout, chk.stdout + chk.stderr
        assert cut.read_bytes() == before


def test_replay_check_finds_a_divergence(tmp_path):
    """A recording whose recorded move was tampered with fails the check with exit 1."""
    from adapters.mcap_record import Recorder
    from planner.field import grid_field

    f = grid_field(2, 2)
    rec = Recorder.open(tmp_path, {"field_id": "t", "ugvs": "a", "mode": "complete"},
                        [("field.geojson", "application/geo+json",
                          json.dumps(f.to_geojson()).encode())])
    inputs = {"obstacles": [], "mud": [], "hotspots": [], "positions": [0], "active": [True],
              "visited": [0], "goals": [None], "crossing": [None], "plan": [0]}
    rec.write_event("/planner/step", {"step": 1, "moves": [15], "reasons": ["descent"],
                                      "inputs": inputs, "H": 0.0}, 1)
    rec.close()
    r = subprocess.run(CMD + ["replay", str(rec.path), "--check"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and "step 1 differs" in r.stdout, r.stdout + r.stderr


def test_bad_config_is_one_line_exit_2(tmp_path):
    cfg = tmp_path / "m.toml"
    cfg.write_text('[mission]\nmode = "fast"\n')
    r = subprocess.run(CMD + ["run", "--config", str(cfg)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "m.toml" in lines[0] and "mission.mode" in lines[0]
    cfg.write_text('[mission]\nfield_id = "x"\n[mavlink]\nuav_sysid = 0\n')
    r = subprocess.run(CMD + ["run", "--config", str(cfg)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "uav_sysid" in r.stderr
    cfg.write_text('[mission]\nwhat = 1\n')
    r = subprocess.run(CMD + ["run", "--config", str(cfg)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "mission.what" in r.stderr


@pytest.mark.parametrize("body, key", [
    ('[zenoh]\nmode = "router"\nlisten = ["tcp/127.0.0.1:1"]\nlease_ms = -4\n', "zenoh"),
    ('[mavlink]\nurl = "udpin:127.0.0.1:99999"\n', "mavlink.url"),
    ('[mavlink]\nsigning_key_file = "missing.key"\n', "signing_key_file"),
    ('[gateway]\nreplan_period_s = 0\n', "replan_period_s"),
])
def test_a_rejected_config_has_no_side_effect(tmp_path, body, key):
    """Validated before anything is opened: no recording, no log line, one error line."""
    _field(tmp_path)
    cfg = tmp_path / "m.toml"
    cfg.write_text('[record]\ndir = "runs"\n' + body)
    r = subprocess.run(CMD + ["run", "--config", str(cfg)], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and key in lines[0], r.stderr
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").glob("*.mcap"))


def test_print_config_shows_every_default():
    r = subprocess.run(CMD + ["run", "--print-config"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0
    import tomllib

    doc = tomllib.loads(r.stdout)
    assert doc["mavlink"]["url"] == "udpin:0.0.0.0:14550" and doc["planner"]["alpha"] == 5.0
    assert doc["mission"]["ugvs"] == ["ugv1", "ugv2", "ugv3"]


def test_missing_field_file_exit_2(tmp_path):
    cfg = tmp_path / "m.toml"
    cfg.write_text('[mission]\nfield = "nope.geojson"\n')
    r = subprocess.run(CMD + ["run", "--config", str(cfg)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "nope.geojson" in r.stderr


def _field(tmp_path):
    f = tmp_path / "field.geojson"
    subprocess.run(CMD + ["field", "grid", "--rows", "2", "--cols", "2", "-o", str(f)],
                   check=True, capture_output=True, timeout=60)
    return f


def test_port_in_use_is_one_clear_line(tmp_path):
    import socket

    _field(tmp_path)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        cfg = tmp_path / "m.toml"
        cfg.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{port}"\n[record]\ndir = "runs"\n'
                       '[zenoh]\nlisten = []\n')
        r = subprocess.run(CMD + ["run", "--config", str(cfg)], capture_output=True, text=True,
                           timeout=60)
    assert r.returncode == 2, r.stderr
    errors = [x for x in r.stderr.splitlines() if "error" in x]
    assert len(errors) == 1 and str(port) in errors[0] and "in use" in errors[0]
    assert "Traceback" not in r.stderr
    assert not list(tmp_path.glob("runs/*.mcap"))        # the sockets open first


def test_zenoh_port_in_use_is_one_clear_line(tmp_path):
    import socket

    _field(tmp_path)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cfg = tmp_path / "m.toml"
        cfg.write_text('[mavlink]\nurl = "udpin:127.0.0.1:0"\n'
                       f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n')
        r = subprocess.run(CMD + ["run", "--config", str(cfg)], capture_output=True, text=True,
                           timeout=60)
    assert r.returncode == 2, r.stderr
    errors = [x for x in r.stderr.splitlines() if "error" in x]
    assert len(errors) == 1 and str(port) in errors[0], r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.timeout(90)
def test_run_with_foxglove_serves_the_visual_channels_and_stops_on_sigint(tmp_path):
    """`fieldgw run --foxglove`: a WebSocket client sees /viz/field advertised; Ctrl-C
    (SIGINT) stops the gateway with exit 0 and a readable recording."""
    import os
    import re as _re
    import signal
    import time

    from test_foxglove_live import WsClient

    _field(tmp_path)
    cfg = tmp_path / "m.toml"
    cfg.write_text('[mavlink]\nurl = "udpin:127.0.0.1:0"\n[zenoh]\nlisten = []\n')
    p = subprocess.Popen(CMD + ["run", "--config", str(cfg), "--foxglove", "--foxglove-port",
                                "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    try:
        port = None
        end = time.monotonic() + 40
        assert p.stderr is not None
        while time.monotonic() < end and port is None:
            line = p.stderr.readline()
            m = _re.search(r"ws://127\.0\.0\.1:(\d+)", line)
            if m:
                port = int(m.group(1))
        assert port, "no Foxglove log line"
        ws = WsClient(port)
        topics = set()
        for _op, payload in ws.frames(3.0):
            try:
                msg = json.loads(payload)
            except ValueError:
                continue
            if msg.get("op") == "advertise":
                topics |= {c["topic"] for c in msg["channels"]}
            if "/viz/field" in topics:
                break
        ws.close()
        assert "/viz/field" in topics
        os.killpg(p.pid, signal.SIGINT)
        assert p.wait(timeout=30) == 0
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    recs = list((tmp_path / "runs").glob("*.mcap"))
    r = subprocess.run(CMD + ["inspect", str(recs[0])], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "complete" in r.stdout


@pytest.mark.timeout(90)
def test_gateway_heartbeat_identity_and_exposure_warning(tmp_path):
    """The gateway sends a 1 Hz HEARTBEAT on its MAVLink link as 250:191, type
    ONBOARD_CONTROLLER (18), to the UAV it hears; listening beyond loopback without TLS and
    authentication is warned about once; SIGINT ends it with exit 0."""
    import os
    import signal
    import socket
    import time

    from adapters.mavlink_codec import MavlinkEncoder
    from tests.procs import free_port, free_tcp_port, start, stop

    _field(tmp_path)
    mav = free_port()
    cfg = tmp_path / "m.toml"
    cfg.write_text(f'[mavlink]\nurl = "udpin:127.0.0.1:{mav}"\n[zenoh]\n'
                   f'listen = ["tcp/0.0.0.0:{free_tcp_port()}"]\n')
    gw = start(CMD + ["run", "--config", str(cfg)], r"^READY gateway", 60)
    try:
        uav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        uav.settimeout(0.5)
        enc = MavlinkEncoder(sysid=1)
        seen = []
        end = time.monotonic() + 10
        while time.monotonic() < end and len(seen) < 2:
            uav.sendto(enc.heartbeat(), ("127.0.0.1", mav))
            try:
                data, _ = uav.recvfrom(2048)
            except TimeoutError:
                continue
            if data[:1] == b"\xfd" and data[7:10] == b"\x00\x00\x00":      # HEARTBEAT v2
                seen.append((data[5], data[6], data[10 + 4], time.monotonic()))
        uav.close()
        assert len(seen) >= 2, seen
        assert all(s[:3] == (250, 191, 18) for s in seen), seen
        assert 0.5 <= seen[1][3] - seen[0][3] <= 2.0          # about 1 Hz
        os.killpg(gw.pid, signal.SIGINT)
        assert gw.popen.wait(timeout=30) == 0
    finally:
        stop(gw)
    err = gw.stderr_text()
    warn = [ln for ln in err.splitlines() if "WARNING" in ln and "0.0.0.0" in ln]
    assert len(warn) == 1 and "TLS" in warn[0], err[-2000:]
