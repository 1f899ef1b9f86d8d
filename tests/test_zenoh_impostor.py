"""Impostor traffic in the default (unauthenticated) profile, with real Zenoh sessions and real
mock UGV processes: states forged on another UGV's key are rejected by the jump guard while
the real UGV drives, and a forged waypoint does not stall the UGV (the gateway sends its
waypoint again)."""

from __future__ import annotations

import contextlib
import math
import random
import sys
import threading
import time
from typing import Any

import pytest

from adapters.zenoh_payloads import UgvState, Waypoint, encode_waypoint, state_key, waypoint_key
from adapters.zenoh_session import open_session
from tests.procs import free_tcp_port, start, stop, wait_for
from tests.test_ugv_link import FIELD_ID, GRID, Topology, fleet, waypoint

SLOW = ("--speed-mps", "2", "--turn-rate-dps", "720")


def _dist_to_segment(p: tuple[float, float], a: tuple[float, float],
                     b: tuple[float, float]) -> float:
    ax, ay = a
    bx, by = b
    px, py = p
    dx, dy = bx - ax, by - ay
    t = max(0.0, min(1.0, ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy)))
    return math.hypot(px - (ax + t * dx), py - (ay + t * dy))


def _xy(node: int) -> tuple[float, float]:
    return float(GRID.xy_m[node, 0]), float(GRID.xy_m[node, 1])


def _peer() -> Topology:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    return Topology("peer", ["--zenoh-connect", ep], {"mode": "peer", "listen": [ep]})


@pytest.mark.timeout(90)
def test_impostor_states_on_another_ugvs_key_are_rejected_while_it_drives() -> None:
    topo = _peer()
    ep = topo.gateway_settings["listen"][0]
    with fleet(topo, {"ugv1": 0, "ugv2": 7}, *SLOW) as (gw, _procs):
        imp = open_session({"mode": "peer", "connect": [ep]})
        done = threading.Event()
        sent = [0]

        def forge() -> None:
            """20 Hz of well-formed ugv2 states 30-300 m off, claiming nodes, stamped now."""
            rng = random.Random(3)
            pub = imp.declare_publisher(state_key(FIELD_ID, "ugv2"))
            while not done.is_set():
                ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(30, 300)
                x, y = 10.5 + r * math.cos(ang), 0.5 + r * math.sin(ang)
                lat, lon = GRID.frame.to_geodetic(x, y)
                st = (b'{"t_ns":%d,"lat":%.9f,"lon":%.9f,"heading_deg":0,"speed_mps":0,'
                      b'"node":%d,"status":"idle","x_m":%.3f,"y_m":%.3f}'
                      % (time.time_ns(), float(lat), float(lon), rng.randrange(16), x, y))
                pub.put(st)
                sent[0] += 1
                time.sleep(0.05)

        forger = threading.Thread(target=forge, daemon=True)
        try:
            forger.start()
            assert wait_for(lambda: gw.link.counters.get("rej_jump", 0) >= 5, 10), \
                gw.link.counters
            n0 = len(gw.states("ugv2"))
            gw.link.publish_waypoint("ugv2", waypoint(1, 6))       # 7 -> 6: 10 m west
            assert wait_for(lambda: gw.last_state("ugv2").node == 6, 20), gw.last_state("ugv2")
            time.sleep(0.5)
        finally:
            done.set()
            forger.join(5)
            imp.close()
        seen = gw.states("ugv2")[n0:]
        assert len(seen) >= 30
        # the gateway's view of ugv2 follows the real one: every state it was given lies on
        # the edge the real UGV drove, and says only nodes 7 or 6
        worst = max(_dist_to_segment((s.x_m, s.y_m), _xy(7), _xy(6)) for s in seen)
        assert worst < 0.05, worst
        assert {s.node for s in seen} <= {None, 6, 7}
        assert any(s.status == "driving" for s in seen)
        c = gw.link.counters
        assert c["rej_jump"] >= 0.8 * sent[0] - 5, (c, sent)
        print(f"FIGURE impostor: {sent[0]} forged states, {c['rej_jump']} rej_jump, "
              f"{c.get('rej_stale', 0)} rej_stale; worst offset of an accepted ugv2 state from "
              f"its real edge {worst:.4f} m")
        # ugv1 never affected
        assert all(s.node == 0 for s in gw.states("ugv1"))


@pytest.mark.timeout(90)
def test_forged_waypoint_does_not_stall_the_ugv() -> None:
    """A forged hold (seq 10**6, stamped 2 s ahead) stops ugv1 right after its real waypoint;
    the gateway's link sees it stand still off its waypoint and sends the waypoint again, which
    the UGV takes once the forged stamp is past."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen", ep],
                   "READY", 20)
    topo = Topology("router", ["--zenoh-mode", "client", "--zenoh-connect", ep],
                    {"mode": "client", "connect": [ep]}, [router])
    with contextlib.ExitStack() as stack:
        stack.callback(stop, router)
        gw, _procs = stack.enter_context(fleet(topo, {"ugv1": 0}, *SLOW))
        gw.link._resend_ns = 1_000_000_000    # 1 s instead of 3: a shorter test
        imp = open_session({"mode": "client", "connect": [ep]})
        try:
            pub = imp.declare_publisher(waypoint_key(FIELD_ID, "ugv1"))
            time.sleep(0.5)
            gw.link.publish_waypoint("ugv1", waypoint(1, 1))        # 0 -> 1: 10 m east
            assert wait_for(lambda: gw.last_state("ugv1").status == "driving", 5)
            x, y = _xy(0)
            lat, lon = GRID.frame.to_geodetic(x, y)
            forged = Waypoint(seq=10**6, t_ns=time.time_ns() + 2_000_000_000, node=0,
                              lat=float(lat), lon=float(lon), x_m=x, y_m=y, hold=True)

            def held() -> bool:
                pub.put(encode_waypoint(forged))     # the same sample until it got through
                return gw.last_state("ugv1").status == "holding"

            assert wait_for(held, 5, 0.1), "the forged hold did not arrive (proves nothing)"
            t_hold = time.monotonic()
            assert wait_for(lambda: gw.last_state("ugv1").node == 1, 20), \
                (gw.last_state("ugv1"), gw.link.counters)
            stalled_s = time.monotonic() - t_hold
        finally:
            imp.close()
        c = gw.link.counters
        assert c.get("tx_resend", 0) >= 1, c
        # the recording tap got the mission's one waypoint, not the link's re-sends
        assert gw.taps.count(("out", waypoint_key(FIELD_ID, "ugv1"))) == 1, gw.taps
        assert stalled_s < 10, stalled_s
        print(f"FIGURE forged hold: ugv1 reached its node {stalled_s:.2f} s after the forged "
              f"hold stopped it ({c.get('tx_resend', 0)} re-sends)")
        st: UgvState = gw.last_state("ugv1")
        assert st.status == "idle"


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_mission_completes_under_impostor_states_and_a_forged_waypoint(tmp_path: Any) -> None:
    """``fieldgw run`` with two mock UGVs through a router, the default (unauthenticated)
    profile. An impostor publishes 20 Hz of ugv2 states 30-300 m off claiming random nodes,
    and one forged ``hold`` to ugv1 mid-mission. The mission covers the field, and it is real
    coverage: the real UGVs' own reports (inside the field) visited every node."""
    import json

    from planner.field import DEFAULT_ORIGIN, grid_field
    from tests.procs import free_port
    from tests.test_zenoh_gateway_alive import CMD, Watch, _ugv, _write_mission

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen", ep],
                   "READY", 20)
    procs = [router]
    f = grid_field(2, 3, 10, 2, 1, DEFAULT_ORIGIN)
    mav_port = free_port()
    cfg = _write_mission(tmp_path, ep, mav_port, 2.0)
    watch = Watch()
    imp = open_session({"mode": "client", "connect": [ep]})
    subs = [imp.declare_subscriber(state_key("demo", u), watch) for u in ("ugv1", "ugv2")]
    done = threading.Event()
    sent = [0]

    def forge() -> None:
        rng = random.Random(5)
        pub = imp.declare_publisher(state_key("demo", "ugv2"))
        while not done.is_set():
            ang, r = rng.uniform(0, 2 * math.pi), rng.uniform(30, 300)
            x, y = r * math.cos(ang), r * math.sin(ang)
            lat, lon = f.frame.to_geodetic(x, y)
            pub.put(b'{"t_ns":%d,"lat":%.9f,"lon":%.9f,"heading_deg":0,"speed_mps":0,'
                    b'"node":%d,"status":"idle","x_m":%.3f,"y_m":%.3f}'
                    % (time.time_ns(), float(lat), float(lon), rng.randrange(f.n_nodes), x, y))
            sent[0] += 1
            time.sleep(0.05)

    forger = threading.Thread(target=forge, daemon=True)
    try:
        gw = start(CMD + ["run", "--config", str(cfg)], r"^READY gateway", 40)
        procs.append(gw)
        for u, n in (("ugv1", 0), ("ugv2", f.n_nodes - 1)):
            procs.append(_ugv(ep, u, n, "demo", field_file=tmp_path / "field.geojson",
                              speed=2.0))
        forger.start()
        procs.append(start(CMD + ["mock", "uav", "--mavlink", f"udpout:127.0.0.1:{mav_port}",
                                  "--field", str(tmp_path / "field.geojson"), "--scenario",
                                  "none"], "READY", 30))
        assert wait_for(lambda: (s := watch.last("ugv1")) is not None
                        and s.status == "driving", 40)
        x0, y0 = (float(v) for v in f.xy_m[0])
        lat0, lon0 = f.frame.to_geodetic(x0, y0)
        forged = Waypoint(seq=10**6, t_ns=time.time_ns(), node=0, lat=float(lat0),
                          lon=float(lon0), x_m=x0, y_m=y0, hold=True)
        wpub = imp.declare_publisher(waypoint_key("demo", "ugv1"))
        t_forge = time.monotonic()

        def held() -> bool:
            wpub.put(encode_waypoint(forged))
            return any(s.status == "holding" for _, s in watch.of("ugv1", t_forge))
        assert wait_for(held, 10, 0.1), "the forged hold never took effect (proves nothing)"
        line = gw.wait_line(r"^RESULT ", 180)
        assert line is not None, gw.stderr_text()[-3000:]
        result = json.loads(line.split(" ", 1)[1])
    finally:
        done.set()
        forger.join(5)
        for p in reversed(procs):
            stop(p)
        for s in subs:
            s.undeclare()
        imp.close()
    assert result["reason"] == "covered", result
    c = result.get("counters", {})
    assert c.get("zenoh_rej_jump", 0) >= 0.8 * sent[0] - 20, (c, sent)
    assert c.get("zenoh_tx_resend", 0) >= 1, c
    real_nodes: set[int] = set()
    for u in ("ugv1", "ugv2"):
        for _, s in watch.of(u):
            x, y = f.frame.to_enu(s.lat, s.lon)
            inside = abs(float(x)) < 25 and abs(float(y)) < 10
            if inside and s.node is not None:
                real_nodes.add(s.node)
    assert real_nodes == set(range(f.n_nodes)), sorted(real_nodes)
    print(f"FIGURE mission under impostor: covered with {sent[0]} forged ugv2 states "
          f"({c.get('zenoh_rej_jump')} rej_jump) and one forged hold "
          f"({c.get('zenoh_tx_resend')} re-sends)")
