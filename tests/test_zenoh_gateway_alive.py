"""The gateway's liveliness token ``fieldgw/<field>/gateway/alive`` end to end: a mock UGV
(a real process) holds at once when the token drops, and drives again on the next waypoint.

Two ways the token drops: the gateway closes its link (the token is undeclared: seen at
once), and the gateway process is frozen with SIGSTOP (seen after the lease its session
announced, 1 s here). Everyone is a client of a router process, and the test watches the
UGV's states with its own session, so it sees them while the gateway is gone.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from adapters.ugv_link import UgvLink
from adapters.zenoh_payloads import UgvState, decode_state, gateway_alive_key, state_key
from adapters.zenoh_session import open_session
from tests.procs import Proc, free_port, free_tcp_port, start, stop, wait_for
from tests.test_ugv_link import FIELD_ID, GRID, waypoint

CMD = [sys.executable, "-m", "gateway"]


@dataclass
class Watch:
    """States of the UGVs as a bystander session sees them: (monotonic time, state)."""

    seen: list[tuple[float, UgvState]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        try:
            st = decode_state(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:
            return
        with self.lock:
            self.seen.append((time.monotonic(), st))

    def of(self, ugv: str, since: float = 0.0) -> list[tuple[float, UgvState]]:
        with self.lock:
            return [(t, s) for t, s in self.seen if s.ugv == ugv and t >= since]

    def last(self, ugv: str) -> UgvState | None:
        s = self.of(ugv)
        return s[-1][1] if s else None


@pytest.fixture
def router() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen", ep], "READY", 20)
    try:
        yield ep
    finally:
        stop(r)


def _ugv(ep: str, ugv: str, node: int, field_id: str = FIELD_ID, grid: str = "2x2",
         field_file: Path | None = None, speed: float = 2.0) -> Proc:
    where = ["--field", str(field_file)] if field_file else ["--grid", grid]
    return start(CMD + ["mock", "ugv", "--id", ugv, "--field-id", field_id, *where,
                        "--start-node", str(node), "--speed-mps", str(speed),
                        "--turn-rate-dps", "720", "--zenoh-mode", "client",
                        "--zenoh-connect", ep], f"READY {ugv}", 30)


def _xy(st: UgvState) -> tuple[float, float]:
    assert st.x_m is not None and st.y_m is not None
    return st.x_m, st.y_m


@pytest.mark.timeout(90)
def test_ugv_holds_at_once_when_the_gateway_closes_and_resumes_on_the_next_waypoint(
        router: str) -> None:
    import asyncio

    watch = Watch()
    bystander = open_session({"mode": "client", "connect": [router]})
    sub = bystander.declare_subscriber(state_key(FIELD_ID, "ugv1"), watch)
    ugv = _ugv(router, "ugv1", 0)
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    sessions: list[Any] = []

    def open_link() -> UgvLink:
        s = open_session({"mode": "client", "connect": [router]})
        sessions.append(s)
        return UgvLink(s, FIELD_ID, ["ugv1"], loop, lambda ev: None)

    try:
        assert wait_for(lambda: watch.last("ugv1") is not None, 10)
        # the UGV sees the gateway's token (the bystander's liveliness query too)
        link = open_link()
        assert wait_for(lambda: list(bystander.liveliness().get(
            gateway_alive_key(FIELD_ID), timeout=1)), 5)
        time.sleep(0.5)
        link.publish_waypoint("ugv1", waypoint(1, 1))          # 0 -> 1: 10 m east at 2 m/s
        assert wait_for(lambda: (s := watch.last("ugv1")) is not None and s.status == "driving"
                        and _xy(s)[0] > -8.0, 10), watch.last("ugv1")
        t_gone = time.monotonic()
        link.close()                                           # the token is undeclared
        assert wait_for(lambda: any(s.status == "holding" for _, s in watch.of(
            "ugv1", t_gone)), 3), watch.last("ugv1")
        t_hold = min(t for t, s in watch.of("ugv1", t_gone) if s.status == "holding")
        held = [s for t, s in watch.of("ugv1", t_hold)]
        x_hold = _xy(held[0])[0]
        time.sleep(1.5)  # watch that the UGV stays held
        later = [s for _, s in watch.of("ugv1", t_hold)]
        # stopped at once, mid-edge: no node, not moving, x no longer changes
        assert all(s.status == "holding" and s.node is None and s.speed_mps == 0
                   for s in later), later[-1]
        assert all(abs(_xy(s)[0] - x_hold) < 1e-6 for s in later)
        assert -8.0 < x_hold < -1.0, x_hold            # between node 0 (-10.5) and 1 (-0.5)
        assert t_hold - t_gone < 1.0, t_hold - t_gone
        print(f"FIGURE hold after the gateway closed its link: {t_hold - t_gone:.3f} s, "
              f"stopped at x = {x_hold:.2f} m (mid-edge)")
        # the gateway comes back: its token alone does not move the UGV ...
        link2 = open_link()
        time.sleep(1.5)  # its token alone must not move the UGV: watch
        assert watch.last("ugv1").status == "holding"          # type: ignore[union-attr]
        assert abs(_xy(watch.last("ugv1"))[0] - x_hold) < 1e-6  # type: ignore[arg-type]
        # ... the next waypoint does
        link2.publish_waypoint("ugv1", waypoint(2, 1))
        assert wait_for(lambda: watch.last("ugv1").node == 1, 15), watch.last("ugv1")
        link2.close()
    finally:
        stop(ugv)
        sub.undeclare()
        bystander.close()
        for s in sessions:
            s.close()
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


def _write_mission(root: Path, ep: str, mav_port: int, speed: float) -> Path:
    from planner.field import DEFAULT_ORIGIN, grid_field

    f = grid_field(2, 3, 10, 2, 1, DEFAULT_ORIGIN)
    (root / "field.geojson").write_text(json.dumps(f.to_geojson()), encoding="utf-8")
    cfg = f"""[mission]
field_id = "demo"
field = "field.geojson"
ugvs = ["ugv1", "ugv2"]
starts = [0, {f.n_nodes - 1}]
mode = "complete"

[planner]
v0_mps = {speed}

[gateway]
ugv_speed_mps = {speed}
ugv_turn_rate_dps = 720.0
max_duration_s = 120.0
replan_period_s = 0.2
status_period_s = 0.5

[mavlink]
url = "udpin:127.0.0.1:{mav_port}"
uav_sysid = 1

[zenoh]
mode = "client"
connect = ["{ep}"]
listen = []

[record]
dir = "runs"
"""
    path = root / "mission.toml"
    path.write_text(cfg, encoding="utf-8")
    return path


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_frozen_gateway_process_makes_the_ugvs_hold_and_the_mission_resumes(
        router: str, tmp_path: Path) -> None:
    """``fieldgw run`` frozen with SIGSTOP for 5 s (the issue's case), with the default lease
    (no ``lease_ms`` in the config: 1000 ms): the UGVs hold within lease + margin (a driving one
    mid-edge), and when it is thawed the mission goes on to full coverage."""
    import signal

    speed = 2.0
    mav_port = free_port()
    cfg = _write_mission(tmp_path, router, mav_port, speed)
    watch = Watch()
    bystander = open_session({"mode": "client", "connect": [router]})
    subs = [bystander.declare_subscriber(state_key("demo", u), watch) for u in ("ugv1", "ugv2")]
    procs: list[Proc] = []
    try:
        gw = start(CMD + ["run", "--config", str(cfg)], r"^READY gateway", 40)
        procs.append(gw)
        for u, n in (("ugv1", 0), ("ugv2", 23)):
            procs.append(_ugv(router, u, n, "demo", field_file=tmp_path / "field.geojson",
                              speed=speed))
        procs.append(start(CMD + ["mock", "uav", "--mavlink", f"udpout:127.0.0.1:{mav_port}",
                                  "--field", str(tmp_path / "field.geojson"), "--scenario",
                                  "none"], "READY", 30))

        def driving_mid_edge() -> bool:
            s = watch.last("ugv1")
            return s is not None and s.status == "driving" and s.speed_mps > 0.5
        assert wait_for(driving_mid_edge, 40), watch.last("ugv1")
        time.sleep(0.3)
        t_stop = time.monotonic()
        gw.signal(signal.SIGSTOP)
        time.sleep(5.0)  # the gateway frozen this long (the fault)
        holds = {}
        for u in ("ugv1", "ugv2"):
            h = [t for t, s in watch.of(u, t_stop) if s.status == "holding"]
            assert h, (u, watch.last(u))
            holds[u] = h[0] - t_stop
            after = [s for t, s in watch.of(u, h[0])]
            assert all(s.status == "holding" and s.speed_mps == 0 for s in after), after[-1]
            assert len({_xy(s) for s in after}) == 1        # stands still
        # noticed after the gateway's 1 s lease (+ scheduling on a loaded machine)
        assert max(holds.values()) < 3.0, holds
        t_cont = time.monotonic()
        gw.signal(signal.SIGCONT)
        for u in ("ugv1", "ugv2"):
            assert wait_for(lambda u=u: any(s.status == "driving"
                                            for _, s in watch.of(u, t_cont)), 30), \
                (u, watch.last(u), gw.stderr_text()[-3000:])
        line = gw.wait_line(r"^RESULT ", 120)
        assert line is not None, gw.stderr_text()[-2000:]
        result = json.loads(line.split(" ", 1)[1])
        assert result["reason"] == "covered", result
        assert math.isclose(float(result["covered_fraction"]), 1.0)
        print(f"FIGURE hold after SIGSTOP of the gateway (default lease 1 s): "
              f"{', '.join(f'{u} {v:.2f} s' for u, v in holds.items())}")
    finally:
        for p in reversed(procs):
            with_cont = p is procs[0]
            if with_cont and p.poll() is None:
                p.signal(signal.SIGCONT)
            stop(p)
        for s in subs:
            s.undeclare()
        bystander.close()


@pytest.mark.timeout(120)
# ArduPilot's hold on a lost gateway is shown on the real firmware in the default suite
# (tests/test_sitl_ardurover.py); the mock ArduPilot rover's with the soaks
@pytest.mark.parametrize("autopilot", [pytest.param("ardupilot", marks=pytest.mark.soak),
                                       "px4"])
def test_rover_bridge_holds_the_rover_when_the_gateway_goes(router: str, autopilot: str) -> None:
    """``fieldgw ugv-bridge`` on the mock rover: the gateway's token drops while the rover
    drives, the bridge sets HOLD (ArduPilot) or AUTO.LOITER (PX4) (status ``holding``, the rover
    stops), and the next waypoint drives it on."""
    import asyncio

    from adapters.zenoh_payloads import Waypoint
    from planner.geo import LocalFrame

    start_ll = (38.5382, -121.7617)
    frame = LocalFrame(*start_ll)

    def wp(seq: int, node: int, x: float, y: float) -> Waypoint:
        lat, lon = frame.to_geodetic(x, y)
        return Waypoint(seq=seq, t_ns=time.time_ns(), node=node, lat=float(lat),
                        lon=float(lon), x_m=x, y_m=y)

    watch = Watch()
    bystander = open_session({"mode": "client", "connect": [router]})
    sub = bystander.declare_subscriber(state_key(FIELD_ID, "ugv1"), watch)
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    sessions: list[Any] = []
    procs: list[Proc] = []

    def open_link() -> UgvLink:
        s = open_session({"mode": "client", "connect": [router]})
        sessions.append(s)
        return UgvLink(s, FIELD_ID, ["ugv1"], loop, lambda ev: None)

    try:
        udp = free_port()
        procs.append(start([sys.executable, "-m", "sitl_mocks.rover", "--mavlink",
                            f"udpout:127.0.0.1:{udp}", "--start",
                            f"{start_ll[0]},{start_ll[1]}", "--speed-mps", "2",
                            "--autopilot", autopilot], "READY", 20))
        procs.append(start(CMD + ["ugv-bridge", "--ugv", "ugv1", "--field-id", FIELD_ID,
                                  "--mavlink", f"udpin:127.0.0.1:{udp}", "--zenoh-mode",
                                  "client", "--zenoh-connect", router, "--ack-timeout-s",
                                  "0.3"], "READY ugv1", 30))
        link = open_link()
        assert wait_for(lambda: watch.last("ugv1") is not None, 10)
        time.sleep(0.5)
        link.publish_waypoint("ugv1", wp(1, 5, 0.0, 30.0))       # 30 m north at 2 m/s
        assert wait_for(lambda: (s := watch.last("ugv1")) is not None and s.speed_mps > 1.0
                        and float(frame.to_enu(s.lat, s.lon)[1]) > 3.0, 15), watch.last("ugv1")
        t_gone = time.monotonic()
        link.close()
        assert wait_for(lambda: any(s.status == "holding" for _, s in watch.of(
            "ugv1", t_gone)), 5), (watch.last("ugv1"), procs[1].stderr_text()[-2000:])
        t_hold = min(t for t, s in watch.of("ugv1", t_gone) if s.status == "holding")
        time.sleep(1.5)  # watch that the rover stays held
        last = watch.last("ugv1")
        assert last is not None and last.status == "holding" and last.speed_mps < 0.05, last
        y_hold = float(frame.to_enu(last.lat, last.lon)[1])
        assert 3.0 < y_hold < 25.0, y_hold                       # stopped short of the target
        print(f"FIGURE bridge ({autopilot}): rover held {t_hold - t_gone:.2f} s after the "
              "gateway closed, "
              f"at {y_hold:.1f} m of 30")
        link2 = open_link()
        time.sleep(1.0)  # watch that it stays held
        assert watch.last("ugv1").status == "holding"            # type: ignore[union-attr]
        link2.publish_waypoint("ugv1", wp(2, 5, 0.0, 30.0))
        assert wait_for(lambda: watch.last("ugv1").node == 5, 30), watch.last("ugv1")
        link2.close()
    finally:
        for p in reversed(procs):
            stop(p)
        sub.undeclare()
        bystander.close()
        for s in sessions:
            s.close()
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


def test_mock_ugv_holds_at_once_mid_edge_and_resumes_on_the_next_waypoint() -> None:
    """The mock's rule on fake time (no sockets): the gateway's token drops mid-edge -> it
    stops where it is (status holding, node null); the token's return alone does not move it;
    the next waypoint does."""
    from sitl_mocks.ugv import MockUgv

    f = GRID
    mock = MockUgv("ugv1", FIELD_ID, f.frame, (float(f.xy_m[0, 0]), float(f.xy_m[0, 1])), 0,
                   f, speed_mps=2.0, turn_rate_dps=720.0)
    mock.on_waypoint(waypoint(1, 1))              # 0 -> 1: 10 m east
    for _ in range(20):
        mock.tick(0.1)
    x_mid = mock.model.x_m
    assert mock.status == "driving" and -9.0 < x_mid < -2.0
    mock.on_gateway(False)
    mock.tick(0.1)
    st = mock.state(1)
    assert (st.status, st.node, st.speed_mps) == ("holding", None, 0.0)
    assert abs(mock.model.x_m - x_mid) < 1e-9          # not one step further
    mock.on_gateway(True)
    for _ in range(20):
        mock.tick(0.1)
    assert mock.status == "holding" and abs(mock.model.x_m - x_mid) < 1e-9
    mock.on_waypoint(waypoint(2, 1))
    for _ in range(60):
        mock.tick(0.1)
    assert (mock.status, mock.node) == ("idle", 1)
    assert mock.gateway_holds == 1
