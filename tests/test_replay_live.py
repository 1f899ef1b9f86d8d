"""``fieldgw replay FILE --live``: the recorded MAVLink datagrams go to a real UDP socket and the
recorded UGV states to a real Zenoh peer, byte for byte, in order, at the recorded pace / R."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from adapters.mcap_record import Recorder
from adapters.zenoh_session import open_session
from gateway.cli import main
from tests.procs import free_port, free_tcp_port, stop_popen

FIELD = "t1"
RATE = 10.0
T0 = 1_700_000_000_000_000_000


def _heartbeat(seq: int) -> bytes:
    from pymavlink.dialects.v20 import common as mav

    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    m.seq = seq
    return bytes(m.heartbeat_encode(2, 3, 0, 0, 4).pack(m))


def _state(ugv: str, t_ns: int, node: int | None) -> bytes:
    # deliberately not the encoder's own spacing: the payload must arrive exactly as recorded
    return (b'{"t_ns": %d, "lat": 45.0, "lon": 7.0, "heading_deg": 90.0, "speed_mps": 0.5, '
            b'"node": %s, "status": "driving", "extra": "%s"}'
            % (t_ns, b"null" if node is None else str(node).encode(), ugv.encode()))


def _alive(t_ns: int, up: bool) -> bytes:
    return b'{"t_ns":%d,"alive":%s}' % (t_ns, b"true" if up else b"false")


def make_recording(folder: Path) -> tuple[Path, list[tuple[str, int, str, bytes]]]:
    """A small recording: datagrams, two UGVs' states, their liveliness, a waypoint out and a
    plan (which must not be re-sent). Returns the file and the expected stream
    ``(kind, t_ns, key, data)`` in log-time order."""
    ms = 1_000_000
    events: list[tuple[str, int, str, bytes]] = []
    t_ms = [0, 120, 300, 310, 700, 1000, 1450, 1500, 2200, 2600, 3000, 3400, 4000]
    for i, t in enumerate(t_ms):
        tn = T0 + t * ms
        if i % 3 == 1:
            ugv = "ugv1" if i % 2 else "ugv2"
            key = f"fieldgw/{FIELD}/ugv/{ugv}/state"
            events.append(("state", tn, key, _state(ugv, tn, i if i % 4 else None)))
        else:
            data = _heartbeat(i) if i % 2 == 0 else bytes([0xFD, 0, i, 0xAA]) + bytes(range(i))
            events.append(("mavlink", tn, "", data))
    alive = [("alive", T0 + 50 * ms, f"fieldgw/{FIELD}/ugv/ugv1/alive", _alive(T0 + 50 * ms, True)),
             ("alive", T0 + 60 * ms, f"fieldgw/{FIELD}/ugv/ugv2/alive", _alive(T0 + 60 * ms, True)),
             ("alive", T0 + 2300 * ms, f"fieldgw/{FIELD}/ugv/ugv2/alive",
              _alive(T0 + 2300 * ms, False))]
    rec = Recorder.open(folder, {"field_id": FIELD, "ugvs": ["ugv1", "ugv2"]}, start_t_ns=T0)
    try:
        for kind, tn, key, data in sorted(events + alive, key=lambda e: e[1]):
            if kind == "mavlink":
                rec.write_mavlink(data, tn)
            else:
                rec.write_zenoh("in", key, data, tn)
        # gateway output and non-state input: recorded, never re-sent
        rec.write_zenoh("out", f"fieldgw/{FIELD}/ugv/ugv1/waypoint", b'{"seq":1}', T0 + 400 * ms)
        rec.write_zenoh("in", f"fieldgw/{FIELD}/plan", b'{"step":1}', T0 + 500 * ms)
        rec.write_event("/planner/step", {"step": 1}, T0 + 800 * ms)
    finally:
        rec.close()
    return rec.path, sorted(events + alive, key=lambda e: e[1])


class Listener:
    """A UDP socket and a zenoh peer that note what arrives, with monotonic arrival times."""

    def __init__(self) -> None:
        self.udp_port = free_port()
        self.zenoh_port = free_tcp_port()
        self.got: list[tuple[float, str, str, bytes]] = []   # (t, kind, key, data)
        self._lock = threading.Lock()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", self.udp_port))
        self.sock.settimeout(0.1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._udp_loop, daemon=True)
        self._thread.start()
        self.session = open_session({"mode": "peer",
                                     "listen": [f"tcp/127.0.0.1:{self.zenoh_port}"]})
        self.sub = self.session.declare_subscriber(f"fieldgw/{FIELD}/ugv/*/state", self._on_state)
        self.alive_sub = self.session.liveliness().declare_subscriber(
            f"fieldgw/{FIELD}/ugv/*/alive", self._on_alive)
        self.other = self.session.declare_subscriber(f"fieldgw/{FIELD}/**", self._on_any)
        self.others: list[str] = []

    def _note(self, kind: str, key: str, data: bytes) -> None:
        with self._lock:
            self.got.append((time.monotonic(), kind, key, data))

    def _udp_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self._note("mavlink", "", data)

    def _on_state(self, s: zenoh.Sample) -> None:
        self._note("state", str(s.key_expr), s.payload.to_bytes())

    def _on_alive(self, s: zenoh.Sample) -> None:
        self._note("alive", str(s.key_expr), b"true" if s.kind == zenoh.SampleKind.PUT
                   else b"false")

    def _on_any(self, s: zenoh.Sample) -> None:
        if not str(s.key_expr).endswith("/state"):
            self.others.append(str(s.key_expr))

    def snapshot(self) -> list[tuple[float, str, str, bytes]]:
        with self._lock:
            return list(self.got)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()
        for d in (self.sub, self.alive_sub, self.other):
            with contextlib.suppress(Exception):
                d.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


@pytest.fixture
def listener() -> Any:
    lst = Listener()
    try:
        yield lst
    finally:
        lst.close()


def _run_replay(cmd: list[str], timeout: float = 60) -> subprocess.CompletedProcess[str]:
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, stdin=subprocess.DEVNULL)
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        stop_popen(p)      # kills the group if still running (never an orphan)
    return subprocess.CompletedProcess(cmd, p.returncode, out, err)


@pytest.mark.timeout(120)
def test_live_replay_sends_datagrams_and_states_in_order_at_rate(
        tmp_path: Path, listener: Listener) -> None:
    path, expected = make_recording(tmp_path)
    cmd = [sys.executable, "-m", "gateway", "replay", str(path), "--live", "--rate", str(RATE),
           "--mavlink", f"udpout:127.0.0.1:{listener.udp_port}",
           "--zenoh-connect", f"tcp/127.0.0.1:{listener.zenoh_port}"]
    res = _run_replay(cmd)
    assert res.returncode == 0, res.stderr
    want_data = [e for e in expected if e[0] != "alive"]
    n_dg = sum(1 for e in want_data if e[0] == "mavlink")
    n_st = len(want_data) - n_dg
    assert f"re-sent {n_dg} MAVLink datagrams" in res.stdout, res.stdout
    assert f"{n_st} UGV states" in res.stdout, res.stdout
    # every datagram and state, byte-identical, in one order (replay lingers before closing)
    deadline = time.monotonic() + 5
    while (len([g for g in listener.snapshot() if g[1] != "alive"]) < len(want_data)
           and time.monotonic() < deadline):
        time.sleep(0.02)
    got = listener.snapshot()
    got_data = [g for g in got if g[1] != "alive"]
    # every datagram and every state byte-identical and in order on its own transport; across
    # the two (UDP and a Zenoh peer, different paths through the kernel) the order is held
    # by the timing below, not by arrival order (12 ms apart here, 1.2 ms in places)
    for kind in ("mavlink", "state"):
        assert ([(g[2], g[3]) for g in got_data if g[1] == kind]
                == [(e[2], e[3]) for e in want_data if e[0] == kind]), kind
    pairs = [(g, e) for kind in ("mavlink", "state")
             for g, e in zip([g for g in got_data if g[1] == kind],
                             [e for e in want_data if e[0] == kind], strict=True)]
    # spacing: the recorded offsets divided by RATE, from the first arrival
    t_first_rec, t_first_got = want_data[0][1], got_data[0][0]
    errors = [abs((g[0] - t_first_got) - (e[1] - t_first_rec) / 1e9 / RATE) for g, e in pairs]
    assert max(errors) < 0.06, errors
    span_got = got_data[-1][0] - t_first_got
    span_want = (want_data[-1][1] - t_first_rec) / 1e9 / RATE
    assert abs(span_got - span_want) < 0.15 * span_want + 0.03, (span_got, span_want)
    # liveliness: both tokens declared, ugv2's dropped where the recording says
    alive = [(g[2], g[3]) for g in got if g[1] == "alive"]
    assert alive[:3] == [(f"fieldgw/{FIELD}/ugv/ugv1/alive", b"true"),
                         (f"fieldgw/{FIELD}/ugv/ugv2/alive", b"true"),
                         (f"fieldgw/{FIELD}/ugv/ugv2/alive", b"false")], alive
    drop_at = next(g[0] for g in got if g[1] == "alive" and g[3] == b"false")
    before = [g for g in got_data if g[0] < drop_at]
    assert len(before) == sum(1 for e in want_data if e[1] < T0 + 2300 * 1_000_000)
    # what the gateway sent or other channels are never re-sent
    assert listener.others == []


@pytest.mark.timeout(60)
def test_live_replay_no_zenoh_sends_only_datagrams(tmp_path: Path) -> None:
    path, expected = make_recording(tmp_path)
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))
        sock.settimeout(5)
        cmd = [sys.executable, "-m", "gateway", "replay", str(path), "--live", "--rate", "50",
               "--mavlink", f"udpout:127.0.0.1:{port}", "--no-zenoh"]
        res = _run_replay(cmd)
        assert res.returncode == 0, res.stderr
        want = [e[3] for e in expected if e[0] == "mavlink"]
        got = [sock.recv(65536) for _ in want]
    assert got == want
    assert "UGV states not re-sent" in res.stderr


@pytest.mark.timeout(60)
def test_live_replay_of_a_cut_recording_sends_the_intact_part(tmp_path: Path) -> None:
    path, expected = make_recording(tmp_path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", port))
        sock.settimeout(0.5)
        res = _run_replay([sys.executable, "-m", "gateway", "replay", str(cut), "--live",
                           "--rate", "100", "--mavlink", f"udpout:127.0.0.1:{port}",
                           "--no-zenoh"])
        got = []
        with contextlib.suppress(TimeoutError):
            while True:
                got.append(sock.recv(65536))
    assert res.returncode == 0, res.stderr
    assert "recording ends early" in res.stderr
    want = [e[3] for e in expected if e[0] == "mavlink"]
    assert got == want[: len(got)]      # a prefix, byte for byte (possibly empty)


@pytest.mark.parametrize(("flags", "needle"), [
    (["--rate", "0"], "--rate"),
    (["--rate", "nan"], "--rate"),
    (["--rate", "-2"], "--rate"),
    (["--mavlink", "udpin:0.0.0.0:14550"], "--mavlink"),
    (["--mavlink", "udpout:127.0.0.1:notaport"], "port"),
    (["--mavlink", "udpout:127.0.0.1:70000"], "out of range"),
    (["--mavlink", "udpout:14550"], "--mavlink"),
    (["--wait-s", "-1"], "--wait-s"),
    (["--zenoh-connect", "127.0.0.1:7447"], "zenoh"),
])
def test_bad_live_flags_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             flags: list[str], needle: str) -> None:
    path, _ = make_recording(tmp_path)
    code = main(["replay", str(path), "--live", *flags])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and needle in err, err


def test_missing_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["replay", str(tmp_path / "nope.mcap"), "--live", "--no-zenoh",
                 "--mavlink", f"udpout:127.0.0.1:{free_port()}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "no such file" in err, err


def test_recording_fixture_is_what_it_claims(tmp_path: Path) -> None:
    """The fixture itself: the recorded payloads are valid state JSON and in time order."""
    _, expected = make_recording(tmp_path)
    times = [e[1] for e in expected]
    assert times == sorted(times)
    for kind, _t, _k, data in expected:
        if kind == "state":
            assert json.loads(data)["status"] == "driving"
