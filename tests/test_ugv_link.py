"""The UGV link with real processes on loopback: mock UGVs (``fieldgw mock ugv``) and the
gateway side (:class:`adapters.ugv_link.UgvLink`) in this process, peer-to-peer and through a
router process with everyone as clients."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from adapters.ugv_link import UgvLink
from adapters.zenoh_payloads import UgvJoined, UgvLeft, UgvState, Waypoint, status_key
from adapters.zenoh_session import open_session
from planner.field import grid_field
from tests.procs import Proc, free_tcp_port, start, stop, wait_for

FIELD_ID = "t1"
GRID = grid_field(2, 2)          # nodes 0..7; 0 -> 1 is 10 m east, 0 -> 4 is 2 m south
SPEED = ["--speed-mps", "20", "--turn-rate-dps", "720"]


def waypoint(seq: int, node: int, hold: bool = False) -> Waypoint:
    x, y = (float(v) for v in GRID.xy_m[node])
    lat, lon = GRID.frame.to_geodetic(x, y)
    return Waypoint(seq=seq, t_ns=time.time_ns(), node=node, lat=float(lat), lon=float(lon),
                    x_m=x, y_m=y, hold=hold)


@dataclass
class Gateway:
    """The gateway side in this process: a session, a UgvLink, its loop on a thread."""

    link: UgvLink
    session: Any
    loop: asyncio.AbstractEventLoop
    thread: threading.Thread
    events: list[Any] = field(default_factory=list)
    taps: list[tuple[str, str]] = field(default_factory=list)

    def states(self, ugv: str) -> list[UgvState]:
        return [e for e in list(self.events) if isinstance(e, UgvState) and e.ugv == ugv]

    def last_state(self, ugv: str) -> UgvState | None:
        s = self.states(ugv)
        return s[-1] if s else None

    def presence(self, ugv: str) -> list[tuple[str, float]]:
        """(joined|left, monotonic time seen) per liveliness event of ``ugv``."""
        return [(type(e).__name__, t) for e, t in self._seen if e.ugv == ugv
                and isinstance(e, UgvJoined | UgvLeft)]

    _seen: list[tuple[Any, float]] = field(default_factory=list)


def open_gateway(settings: dict[str, Any], ugvs: list[str]) -> Gateway:
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    session = open_session(settings)
    gw: Gateway

    def on_event(ev: Any) -> None:
        gw.events.append(ev)
        gw._seen.append((ev, time.monotonic()))

    def tap(direction: str, key: str, payload: bytes, t_ns: int) -> None:
        gw.taps.append((direction, key))

    link = UgvLink(session, FIELD_ID, ugvs, loop, on_event, tap=tap)
    gw = Gateway(link, session, loop, thread)
    return gw


def close_gateway(gw: Gateway) -> None:
    gw.link.close()
    gw.session.close()
    gw.loop.call_soon_threadsafe(gw.loop.stop)
    gw.thread.join(5)
    gw.loop.close()


@dataclass
class Topology:
    """Where the UGVs connect and with which flags."""

    name: str
    ugv_flags: list[str]
    gateway_settings: dict[str, Any]
    procs: list[Proc] = field(default_factory=list)


@pytest.fixture(params=["peer", "router"])
def topo(request: pytest.FixtureRequest) -> Iterator[Topology]:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    if request.param == "peer":
        t = Topology("peer", ["--zenoh-connect", ep], {"mode": "peer", "listen": [ep]})
        yield t
    else:
        router = start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen", ep],
                       "READY", 20)
        try:
            yield Topology("router", ["--zenoh-mode", "client", "--zenoh-connect", ep],
                           {"mode": "client", "connect": [ep]}, [router])
        finally:
            stop(router)


def mock_ugv(topo: Topology, ugv: str, node: int, *extra: str) -> Proc:
    cmd = [sys.executable, "-m", "gateway", "mock", "ugv", "--id", ugv, "--field-id", FIELD_ID,
           "--grid", "2x2", "--start-node", str(node), *SPEED, *topo.ugv_flags, *extra]
    return start(cmd, f"READY {ugv}", 30)


@contextlib.contextmanager
def fleet(topo: Topology, ugvs: dict[str, int], *extra: str) -> Iterator[tuple[Gateway, dict[str, Proc]]]:
    gw = open_gateway(topo.gateway_settings, list(ugvs))
    procs: dict[str, Proc] = {}
    try:
        for u, n in ugvs.items():
            procs[u] = mock_ugv(topo, u, n, *extra)
        for u in ugvs:
            assert wait_for(lambda u=u: gw.last_state(u) is not None, 10), \
                f"no state from {u} ({topo.name}); counters {gw.link.counters}"
            assert wait_for(lambda u=u: any(k == "UgvJoined" for k, _ in gw.presence(u)), 5)
        yield gw, procs
    finally:
        for p in procs.values():
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(90)
def test_waypoint_reaches_only_its_ugv_and_states_come_back(topo: Topology) -> None:
    with fleet(topo, {"ugv1": 0, "ugv2": 7}) as (gw, _procs):
        assert gw.last_state("ugv1").node == 0
        assert gw.last_state("ugv2").node == 7
        n2 = len(gw.states("ugv2"))
        gw.link.publish_waypoint("ugv1", waypoint(1, 1))
        assert wait_for(lambda: gw.last_state("ugv1").node == 1, 10), gw.last_state("ugv1")
        st = gw.last_state("ugv1")
        assert st.status == "idle"
        assert st.x_m == pytest.approx(GRID.xy_m[1, 0], abs=1e-3)
        assert st.y_m == pytest.approx(GRID.xy_m[1, 1], abs=1e-3)
        assert any(s.status == "driving" for s in gw.states("ugv1"))
        # ugv2 kept reporting and never moved
        later = gw.states("ugv2")[n2:]
        assert len(later) >= 5
        assert all(s.node == 7 and s.status == "idle" and s.speed_mps == 0 for s in later)
        # hold: stops where it is
        gw.link.publish_waypoint("ugv1", waypoint(2, 0))
        assert wait_for(lambda: gw.last_state("ugv1").status == "driving", 5)
        gw.link.publish_waypoint("ugv1", waypoint(3, 0, hold=True))
        assert wait_for(lambda: gw.last_state("ugv1").status == "holding", 5)
        x_hold = gw.last_state("ugv1").x_m
        time.sleep(0.5)
        assert gw.last_state("ugv1").x_m == x_hold
        assert gw.link.counters.get("tx_waypoint") == 3
        assert not any(k.startswith("rej_") for k in gw.link.counters)
        assert ("out", f"fieldgw/{FIELD_ID}/ugv/ugv1/waypoint") in gw.taps
        assert ("in", f"fieldgw/{FIELD_ID}/ugv/ugv2/state") in gw.taps


def _left_within(gw: Gateway, ugv: str, t0: float, limit_s: float) -> float:
    assert wait_for(lambda: any(k == "UgvLeft" and t >= t0 for k, t in gw.presence(ugv)),
                    limit_s + 3), f"{ugv} departure not seen: {gw.presence(ugv)}"
    t_left = min(t for k, t in gw.presence(ugv) if k == "UgvLeft" and t >= t0)
    return t_left - t0


@pytest.mark.timeout(90)
def test_killed_ugv_leaves_and_restarted_rejoins(topo: Topology) -> None:
    with fleet(topo, {"ugv1": 0, "ugv2": 7}) as (gw, procs):
        t0 = time.monotonic()
        procs["ugv1"].signal(signal.SIGKILL)
        dt = _left_within(gw, "ugv1", t0, 2.0)
        assert dt < 2.0, f"killed UGV seen leaving after {dt:.2f} s ({topo.name})"
        assert not any(k == "UgvLeft" for k, _ in gw.presence("ugv2"))
        stop(procs["ugv1"])
        t1 = time.monotonic()
        procs["ugv1"] = mock_ugv(topo, "ugv1", 4)
        assert wait_for(lambda: any(k == "UgvJoined" and t >= t1
                                    for k, t in gw.presence("ugv1")), 10)
        assert wait_for(lambda: gw.last_state("ugv1").node == 4, 5)
        gw.link.publish_waypoint("ugv1", waypoint(1, 0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 0, 10)


@pytest.mark.timeout(90)
def test_frozen_ugv_leaves_within_lease(topo: Topology) -> None:
    with fleet(topo, {"ugv1": 0, "ugv2": 7}) as (gw, procs):
        t0 = time.monotonic()
        procs["ugv1"].signal(signal.SIGSTOP)
        dt = _left_within(gw, "ugv1", t0, 2.0)
        assert dt < 2.0, f"frozen UGV seen leaving after {dt:.2f} s ({topo.name})"
        n = len(gw.states("ugv1"))
        time.sleep(0.3)
        assert len(gw.states("ugv1")) == n   # nothing while frozen
        assert not any(k == "UgvLeft" for k, _ in gw.presence("ugv2"))
        t1 = time.monotonic()
        procs["ugv1"].signal(signal.SIGCONT)   # thawed: it reconnects and rejoins
        assert wait_for(lambda: any(k == "UgvJoined" and t >= t1
                                    for k, t in gw.presence("ugv1")), 15), gw.presence("ugv1")
        assert wait_for(lambda: len(gw.states("ugv1")) > n + 3, 5)


@pytest.mark.timeout(60)
def test_freeze_switch_stops_in_process() -> None:
    """``--freeze-after`` freezes the mock by itself; the peer gateway sees it leave."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    topo = Topology("peer", ["--zenoh-connect", ep], {"mode": "peer", "listen": [ep]})
    with fleet(topo, {"ugv1": 0}, "--freeze-after", "1.5") as (gw, procs):
        assert procs["ugv1"].wait_line(r"^FREEZE ugv1", 10) is not None
        t0 = time.monotonic()
        dt = _left_within(gw, "ugv1", t0 - 0.05, 2.0)
        assert dt < 2.0
        assert procs["ugv1"].poll() is None   # stopped, not dead


@pytest.mark.timeout(60)
def test_a_status_query_the_loop_does_not_answer_says_why(caplog: pytest.LogCaptureFixture) -> None:
    """A status handler the gateway's loop does not run within 1 s (the loop busy: seen on the
    three-PX4 demo with the machine loaded) gets an error reply that says so, a counted
    timeout and a log line with the reason; it was ``status handler failed: `` and nothing
    more (the timeout's text is empty)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    other = open_session({"mode": "peer", "connect": [ep]})
    try:
        def busy() -> dict[str, object]:
            time.sleep(1.5)                 # on the loop: it answers too late
            return {"progress": {}}
        gw.link.serve_status(busy)
        replies: list[object] = []
        deadline = time.monotonic() + 10
        with caplog.at_level("WARNING", logger="adapters.ugv_link"):
            while not replies and time.monotonic() < deadline:   # the peers find each other
                replies = list(other.get(status_key(FIELD_ID), timeout=5))
        assert len(replies) == 1 and replies[0].err is not None, replies  # type: ignore[attr-defined]
        why = replies[0].err.payload.to_bytes().decode()  # type: ignore[attr-defined]
        assert why == "status unavailable: the gateway's loop did not answer within 1 s", why
        assert gw.link.counters.get("status_timeouts", 0) >= 1, gw.link.counters
        assert any("status query not answered: the gateway's loop did not answer within 1 s"
                   in r.getMessage() for r in caplog.records), caplog.text
    finally:
        other.close()
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_status_queryable_and_rejections_counted() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    other = open_session({"mode": "peer", "connect": [ep]})
    try:
        gw.link.serve_status(lambda: {"progress": {"visited": 3}, "counters": gw.link.counters})
        key = f"fieldgw/{FIELD_ID}/ugv/ugv1/state"
        good = (b'{"t_ns":%d,"lat":38.5,"lon":-121.7,"heading_deg":370,"speed_mps":0.5,'
                b'"node":null,"status":"driving"}' % time.time_ns())
        bad = [b"not json", b'{"t_ns":1}', b'{"t_ns":1,"lat":"x"}',
               good.replace(b'"status":"driving"', b'"status":"driving","ugv":"ugv9"'),
               good.replace(b'"lat":38.5', b'"lat":1e999')]
        pub = other.declare_publisher(key)
        deadline = time.monotonic() + 10
        while not gw.states("ugv1") and time.monotonic() < deadline:
            for b in bad:
                pub.put(b)
            pub.put(good)
            time.sleep(0.1)
        st = gw.last_state("ugv1")
        assert st is not None and st.heading_deg == pytest.approx(10.0) and st.node is None
        c = gw.link.counters
        for reason in ("rej_bad_json", "rej_missing_field", "rej_wrong_type",
                       "rej_key_mismatch", "rej_nan"):
            assert c.get(reason, 0) >= 1, c
        assert all(isinstance(e, UgvState) for e in gw.events)   # no bad one got through
        replies = list(other.get(status_key(FIELD_ID), timeout=5))
        assert len(replies) == 1 and replies[0].ok is not None
        import json
        doc = json.loads(replies[0].ok.payload.to_bytes())
        assert doc["progress"] == {"visited": 3} and doc["t_ns"] > 0
        assert doc["counters"]["rej_bad_json"] >= 1
    finally:
        other.close()
        close_gateway(gw)
