"""The MAVLink rover bridge (``fieldgw ugv-bridge``) against the mock rover over UDP loopback:
a waypoint on Zenoh drives the rover there, and its state comes back on Zenoh.

Two independent autopilot stacks: the pymavlink mock rover (ArduPilot and PX4 dialogues,
``sitl_mocks/rover.py``) and a rover on MAVSDK's server plugins (``sitl_mocks/mavsdk_rover.py``,
MAVSDK's C++ MAVLink), which also shows that MAVSDK discovers the bridge by its HEARTBEAT."""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest

from adapters.zenoh_payloads import Waypoint
from planner.geo import LocalFrame
from tests.procs import Proc, free_port, free_tcp_port, start, stop, wait_for
from tests.test_ugv_link import close_gateway, open_gateway

START = (38.5382, -121.7617)
FRAME = LocalFrame(*START)


def _wp(seq: int, node: int, x_m: float, y_m: float, hold: bool = False) -> Waypoint:
    lat, lon = FRAME.to_geodetic(x_m, y_m)
    return Waypoint(seq=seq, t_ns=time.time_ns(), node=node, lat=float(lat), lon=float(lon),
                    x_m=x_m, y_m=y_m, hold=hold)


@pytest.mark.timeout(90)
@pytest.mark.parametrize(("flags", "ignore_first", "autopilot"),
                         [([], 0, "ardupilot"), (["--use-reposition"], 0, "ardupilot"),
                          ([], 2, "ardupilot"), ([], 0, "px4"), ([], 2, "px4")],
                         ids=["mission_item", "reposition", "retried", "px4", "px4_retried"])
def test_waypoint_drives_rover_and_state_comes_back(flags: list[str], ignore_first: int,
                                                    autopilot: str) -> None:
    """A PX4 rover answers a guided mission item with UNSUPPORTED and knows no GUIDED mode:
    the bridge must see PX4 in the HEARTBEAT and use DO_REPOSITION and AUTO.LOITER."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    udp = free_port()
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    rover = bridge = None
    try:
        rover = start([sys.executable, "-m", "sitl_mocks.rover", "--mavlink",
                       f"udpout:127.0.0.1:{udp}", "--start", f"{START[0]},{START[1]}",
                       "--speed-mps", "5", "--ignore-first", str(ignore_first),
                       "--autopilot", autopilot], "READY", 20)
        bridge = start([sys.executable, "-m", "gateway", "ugv-bridge", "--ugv", "ugv1",
                        "--field-id", "t1", "--mavlink", f"udpin:127.0.0.1:{udp}",
                        "--zenoh-connect", ep, "--ack-timeout-s", "0.3", *flags],
                       "READY ugv1", 30)
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10), gw.link.counters
        # the bridge is a MAVLink component of its own: the rover hears its HEARTBEAT
        assert rover.wait_line(r"^PEER 250 192 type=18$", 5), rover.history
        # bring-up: starting (GPS, EKF, ARM) before ready
        assert bridge.history.index("READY ugv1") > max(
            i for i, ln in enumerate(bridge.history) if ln.startswith("STATUS ugv1 starting"))
        st0 = gw.last_state("ugv1")
        assert st0.lat == pytest.approx(START[0], abs=1e-6) and st0.status == "idle"
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 8.0))
        assert wait_for(lambda: gw.last_state("ugv1").status == "driving", 5), gw.last_state("ugv1")
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        st = gw.last_state("ugv1")
        x, y = FRAME.to_enu(st.lat, st.lon)
        assert math.hypot(float(x), float(y) - 8.0) <= 1.0     # --arrive-m 1
        assert any(abs(s.heading_deg) < 1 or abs(s.heading_deg - 360) < 1
                   for s in gw.states("ugv1") if s.status == "driving")   # drove north
        # hold: HOLD mode, status holding
        gw.link.publish_waypoint("ugv1", _wp(2, 5, 0.0, 8.0, hold=True))
        assert wait_for(lambda: gw.last_state("ugv1").status == "holding", 5)
        # the rover goes away: the token drops
        stop(rover)
        rover = None
        assert wait_for(lambda: any(k == "UgvLeft" for k, _ in gw.presence("ugv1")), 6)
    finally:
        for p in (bridge, rover):
            if p is not None:
                stop(p)
        close_gateway(gw)


@pytest.mark.timeout(90)
@pytest.mark.parametrize("flags", [["--use-reposition"], []], ids=["reposition", "mission_item"])
def test_bridge_drives_a_rover_built_on_mavsdk(flags: list[str]) -> None:
    """MAVSDK as the vehicle: its autopilot heartbeat, GLOBAL_POSITION_INT from
    TelemetryServer, commands answered through MavlinkDirectServer. MAVSDK lists the bridge
    as system 250, component 192."""
    pytest.importorskip("mavsdk", minversion="4.1")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    udp = free_port()
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    rover = bridge = None
    try:
        rover = start([sys.executable, "-m", "sitl_mocks.mavsdk_rover", "--mavlink",
                       f"udpout://127.0.0.1:{udp}", "--start", f"{START[0]},{START[1]}",
                       "--speed-mps", "5"], "READY mavsdk-rover", 20)
        bridge = start([sys.executable, "-m", "gateway", "ugv-bridge", "--ugv", "ugv1",
                        "--field-id", "t1", "--mavlink", f"udpin:127.0.0.1:{udp}",
                        "--zenoh-connect", ep, "--ack-timeout-s", "0.3", *flags],
                       "READY ugv1", 30)
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10), gw.link.counters
        assert rover.wait_line(r"^PEER 250 192$", 8), (rover.history, rover.stderr_text()[-800:])
        st0 = gw.last_state("ugv1")
        assert st0.lat == pytest.approx(START[0], abs=1e-6) and st0.status == "idle"
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 6.0, 8.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        st = gw.last_state("ugv1")
        x, y = FRAME.to_enu(st.lat, st.lon)
        assert math.hypot(float(x) - 6.0, float(y) - 8.0) <= 1.0
        gw.link.publish_waypoint("ugv1", _wp(2, 5, 6.0, 8.0, hold=True))
        assert wait_for(lambda: gw.last_state("ugv1").status == "holding", 5)
    finally:
        for p in (bridge, rover):
            if p is not None:
                stop(p)
        close_gateway(gw)


def _mock_and_bridge(gw_ep: str, rover_flags: list[str], bridge_flags: list[str],
                     ready: str = "READY ugv1") -> tuple[Proc, Proc]:
    udp = free_port()
    rover = start([sys.executable, "-m", "sitl_mocks.rover", "--mavlink",
                   f"udpout:127.0.0.1:{udp}", "--start", f"{START[0]},{START[1]}",
                   "--speed-mps", "5", *rover_flags], "READY", 20)
    try:
        bridge = start([sys.executable, "-m", "gateway", "ugv-bridge", "--ugv", "ugv1",
                        "--field-id", "t1", "--mavlink", f"udpin:127.0.0.1:{udp}",
                        "--zenoh-connect", gw_ep, "--ack-timeout-s", "0.3", *bridge_flags],
                       ready, 30)
    except Exception:
        stop(rover)
        raise
    return rover, bridge


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("steering", "radius"), [("skid", 0.0), ("car", 0.9)])
def test_turn_radius_auto_reads_an_ardurovers_parameters(steering: str, radius: float) -> None:
    """``--turn-radius-m auto`` on ArduPilot: a skid-steer rover that pivots turns on the spot
    (0), a car-like one on its TURN_RADIUS (0.9 m: a 90° turn needs more than the lane's
    0.5 m, refused with the reason)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, ["--steering", steering], ["--turn-radius-m", "auto"])
        bridge = procs[1]
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        assert f"minimum turning radius {radius:.2f} m" in bridge.stderr_text(), \
            bridge.stderr_text()[-1500:]
        st0 = gw.last_state("ugv1")
        heading = st0.heading_deg
        # a node 8 m off at 90° to the rover's heading
        x, y = 8 * math.sin(math.radians(heading + 90)), 8 * math.cos(math.radians(heading + 90))
        gw.link.publish_waypoint("ugv1", _wp(1, 5, x, y))
        if radius == 0.0:
            assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        else:
            assert wait_for(lambda: gw.last_state("ugv1").reason.startswith(
                "waypoint to node 5 refused: a 90° turn needs 0.90 m"), 5), gw.last_state("ugv1")
            assert gw.last_state("ugv1").refused_node == 5
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_hold_on_the_node_just_reached_stops_the_rover_on_it_not_short_of_it() -> None:
    """The node is reported at ``--arrive-m`` (1 m) before the rover is on it. A hold on that
    node leaves the rover its GUIDED target (no HOLD mode: it would stop up to 1 m short,
    where the gateway does not plan it); a hold far from the node it drives to is HOLD, at
    once, where it is."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, ["--speed-mps", "1"], [])
        rover = procs[0]
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 3.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        gw.link.publish_waypoint("ugv1", _wp(2, 5, 0.0, 3.0, hold=True))
        assert wait_for(lambda: gw.last_state("ugv1").status == "holding", 5)

        def off_node() -> float:
            st = gw.last_state("ugv1")
            x, y = FRAME.to_enu(st.lat, st.lon)
            return math.hypot(float(x), float(y) - 3.0)
        assert wait_for(lambda: off_node() < 0.05, 5), off_node()    # on the node
        assert not any(ln.startswith("MODE 4 ") for ln in rover.history), rover.history
        # far from the node it drives to: HOLD where it is
        gw.link.publish_waypoint("ugv1", _wp(3, 6, 0.0, 13.0))
        assert wait_for(lambda: gw.last_state("ugv1").status == "driving", 5)
        time.sleep(1.5)                   # 1.5 m into the 10 m leg at 1 m/s
        gw.link.publish_waypoint("ugv1", _wp(4, 6, 0.0, 13.0, hold=True))
        assert rover.wait_line(r"^MODE 4 armed=1$", 5), rover.history
        assert wait_for(lambda: gw.last_state("ugv1").status == "holding", 5)
        st = gw.last_state("ugv1")
        assert float(FRAME.to_enu(st.lat, st.lon)[1]) < 10.0        # stopped, not driven on
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@contextlib.contextmanager
def _idle_rover_at_quarter_metre() -> Iterator[tuple[Any, Proc]]:
    """A gateway side, the mock rover and its bridge (``--arrive-m 0.25``), the rover
    reported idle; everything stopped afterwards."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, [], ["--speed-mps", "1", "--arrive-m", "0.25"])
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        yield gw, procs[0]
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_a_hold_on_the_start_node_drives_a_rover_standing_off_it_onto_it() -> None:
    """The mission's first waypoint holds each UGV on its start node. A rover standing 0.15 m
    off it (within ``--arrive-m``) is driven onto it, so that its first leg starts on the
    lattice line; one on it stays (no HOLD mode either way, no leg)."""
    with _idle_rover_at_quarter_metre() as (gw, rover):
        gw.link.publish_waypoint("ugv1", _wp(1, 0, 0.0, 0.15, hold=True))
        assert wait_for(lambda: gw.last_state("ugv1").status == "holding", 5)

        def off_node() -> float:
            st = gw.last_state("ugv1")
            x, y = FRAME.to_enu(st.lat, st.lon)
            return math.hypot(float(x), float(y) - 0.15)
        assert wait_for(lambda: off_node() < 0.02, 5), off_node()
        assert gw.last_state("ugv1").node == 0
        assert not any(ln.startswith("MODE 4 ") for ln in rover.history), rover.history


@pytest.mark.timeout(60)
def test_a_hold_beside_the_node_stands_the_rover_there_still_on_its_node() -> None:
    """The gateway holds a rover back from machinery passing beside its node: a hold whose
    point is within ``--arrive-m`` of the node just reached (a stand-off, docs/zenoh.md
    "Waypoint") drives it there and it stays on its node, holding; a hold on the node itself
    brings it back; no HOLD mode either way."""
    with _idle_rover_at_quarter_metre() as (gw, rover):
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 3.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")

        def at(x_m: float, y_m: float) -> float:
            """How far from (x_m, y_m) the rover holds, stopped (inf until it does: on its
            way north it passes 2.85 m before it stops on the node)."""
            st = gw.last_state("ugv1")
            x, y = FRAME.to_enu(st.lat, st.lon)
            if st.status != "holding" or st.speed_mps > 0.05:
                return math.inf
            return math.hypot(float(x) - x_m, float(y) - y_m)
        gw.link.publish_waypoint("ugv1", _wp(2, 5, 0.0, 2.85, hold=True))
        assert wait_for(lambda: at(0.0, 2.85) < 0.03, 8), at(0.0, 2.85)
        st = gw.last_state("ugv1")
        assert (st.status, st.node) == ("holding", 5), st
        gw.link.publish_waypoint("ugv1", _wp(3, 5, 0.0, 3.0, hold=True))     # back on it
        assert wait_for(lambda: at(0.0, 3.0) < 0.03, 8), at(0.0, 3.0)
        st = gw.last_state("ugv1")
        assert (st.status, st.node) == ("holding", 5), st
        assert not any(ln.startswith("MODE 4 ") for ln in rover.history), rover.history
        # and on from there as from the node
        gw.link.publish_waypoint("ugv1", _wp(4, 6, 0.0, 5.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 6, 15), gw.last_state("ugv1")


@pytest.mark.timeout(60)
def test_a_stand_off_on_the_way_in_stops_the_rover_short_of_its_node() -> None:
    """A stand-off hold that comes while the rover is still driving onto its node, the
    stand-off on the edge it drives in on (the gateway's: the edge leading farthest from the
    machinery, often the way the rover came): the rover stops there, short of the node,
    instead of driving onto the node and back. On ArduRover SITL the way back took a stop,
    a 180° pivot and the 0.15 m, over 3 s: the rover stood 0.1 m past its node toward the
    tractor's lane, still pivoting when the tractor passed 0.90 m off."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, [], ["--speed-mps", "0.5", "--arrive-m", "0.25"])
        bridge = procs[1]
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 3.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 20, interval=0.005), \
            gw.last_state("ugv1")
        n0 = len(gw.states("ugv1"))
        y_then = float(FRAME.to_enu(gw.last_state("ugv1").lat, gw.last_state("ugv1").lon)[1])
        gw.link.publish_waypoint("ugv1", _wp(2, 5, 0.0, 2.85, hold=True))

        def stopped_at() -> float | None:
            st = gw.last_state("ugv1")
            if st.status != "holding" or st.speed_mps > 0.02:
                return None
            return float(FRAME.to_enu(st.lat, st.lon)[1])
        assert wait_for(lambda: (y := stopped_at()) is not None and abs(y - 2.85) < 0.03, 8), \
            stopped_at()
        ys = [float(FRAME.to_enu(st.lat, st.lon)[1]) for st in gw.states("ugv1")[n0:]]
        assert y_then < 2.85 and max(ys) < 2.9, (y_then, max(ys))   # never onto the node
        assert "short of node 5" in bridge.stderr_text(), bridge.stderr_text()[-1500:]
        assert gw.last_state("ugv1").node == 5
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_a_car_like_rover_stands_off_straight_on_past_its_node_and_stays_there() -> None:
    """A car-like rover (turning radius 0.9 m) cannot drive 0.15 m aside, but a stand-off on
    its own line, straight on past the node it drives onto, needs no turn: it stops there.
    A hold on the node afterwards leaves it where it is (back onto the node would be a
    reversal). Before, a car-like rover held on its node whatever the stand-off: PX4's, 0.21 m
    short of it toward the tractor's lane, 0.79 m from the tractor."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, ["--steering", "car"],
                                  ["--turn-radius-m", "auto", "--speed-mps", "0.5",
                                   "--arrive-m", "0.25"])
        bridge = procs[1]
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        st0 = gw.last_state("ugv1")
        h = math.radians(st0.heading_deg)            # straight ahead, 3 m
        nx, ny = 3 * math.sin(h), 3 * math.cos(h)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, nx, ny))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 20, interval=0.005), \
            gw.last_state("ugv1")
        sx, sy = 3.15 * math.sin(h), 3.15 * math.cos(h)
        gw.link.publish_waypoint("ugv1", _wp(2, 5, sx, sy, hold=True))

        def off(x_m: float, y_m: float) -> float:
            st = gw.last_state("ugv1")
            if st.status != "holding" or st.speed_mps > 0.02:
                return math.inf
            x, y = FRAME.to_enu(st.lat, st.lon)
            return math.hypot(float(x) - x_m, float(y) - y_m)
        assert wait_for(lambda: off(sx, sy) < 0.03, 8), off(sx, sy)
        assert "past node 5" in bridge.stderr_text(), bridge.stderr_text()[-1500:]
        gw.link.publish_waypoint("ugv1", _wp(3, 5, nx, ny, hold=True))    # the node again
        time.sleep(1.5)
        assert off(sx, sy) < 0.03 and gw.last_state("ugv1").node == 5
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_a_turn_is_made_on_the_node_once_the_rover_has_stopped_there() -> None:
    """The node is reported at ``--arrive-m`` (1 m) before the rover is on it, and the gateway
    sends the next one at once. A 90° turn waits until the rover has stopped on the node: the
    rover drives the lattice lines (here x = 0, then y = 3), not the diagonal across the box
    inside the corner. Straight on goes at once (no stop)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, [], ["--speed-mps", "1"])
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 3.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        n_before = len(gw.states("ugv1"))
        gw.link.publish_waypoint("ugv1", _wp(2, 6, 3.0, 3.0))        # 90° to the right
        assert wait_for(lambda: gw.last_state("ugv1").node == 6, 15), gw.last_state("ugv1")
        # straight on from node 6 (still moving at 1 m/s when it is reported): no stop
        gw.link.publish_waypoint("ugv1", _wp(3, 7, 6.0, 3.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 7, 15), gw.last_state("ugv1")
        pts = [(st, *(float(v) for v in FRAME.to_enu(st.lat, st.lon)))
               for st in gw.states("ugv1")[n_before:]]
        # every position on one of the two lines: x = 0 (until the node) or y = 3
        off = max(min(abs(x), abs(y - 3.0)) for _st, x, y in pts)
        assert off < 0.02, off
        east = [st for st, x, _y in pts if x > 3.05 and x < 5.0]
        assert east and min(st.speed_mps for st in east) > 0.5, \
            [round(st.speed_mps, 2) for st in east]          # through node 6 without a stop
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_a_rover_held_where_it_settled_off_its_node_turns_on_and_resends_keep_the_wait() -> None:
    """PX4's rover passes within 0.1 m of its setpoint, then settles about 0.3 m short of it
    (the mock: ``--settle-short-m 0.35``). Reported at its node (``--arrive-m 0.25``) and held
    there, it stood 0.35 m off: a 90° turn waited for it to come within ``arrive_m`` of the
    node, which it never does, and each re-send of the waypoint by the gateway (every 3 s)
    started the bridge's 10 s wait again. On the PX4 mixed-fleet demo the rover so stayed on
    the tractor's lane, 0.04 m from the tractor. Now a held rover that has stopped is at its
    corner: the turn goes at once, re-sends or not."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, ["--settle-short-m", "0.35"],
                                  ["--speed-mps", "1", "--arrive-m", "0.25"])
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 3.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        gw.link.publish_waypoint("ugv1", _wp(2, 5, 0.0, 3.0, hold=True))

        def off_node() -> float:
            st = gw.last_state("ugv1")
            x, y = FRAME.to_enu(st.lat, st.lon)
            return math.hypot(float(x), float(y) - 3.0)
        assert wait_for(lambda: off_node() > 0.3 and gw.last_state("ugv1").speed_mps < 0.05,
                        5), off_node()                      # settled short, held there
        turn = _wp(3, 6, 3.0, 3.0)                          # 90° to the right
        t0 = time.monotonic()
        gw.link.publish_waypoint("ugv1", turn)
        while time.monotonic() - t0 < 6.0 and gw.last_state("ugv1").node != 6:
            time.sleep(1.0)
            gw.link.publish_waypoint("ugv1", turn)           # the gateway's re-sends
        assert gw.last_state("ugv1").node == 6, gw.last_state("ugv1")
        assert time.monotonic() - t0 < 6.0
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("aim", [True, False], ids=["aimed-short", "node"])
def test_an_ardupilot_rover_that_stops_past_its_target_is_aimed_short(aim: bool) -> None:
    """ArduRover SITL stops 0.07 m past its GUIDED target on average (0.00-0.11 m along the
    leg); driving toward the tractor's lane, a rover so stood 0.09 m past its node toward
    the lane while it pivoted there, 0.91 m from the tractor passing. With
    ``--stop-overshoot-m`` the bridge sends each leg's target that far short of its node,
    along the way (the mock: ``--overshoot-m 0.08``): the rover stops on its node.
    ``node``: without, it stops 0.08 m past."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(
            ep, ["--overshoot-m", "0.08"],
            ["--speed-mps", "1", "--arrive-m", "0.25",
             *(["--stop-overshoot-m", "0.08"] if aim else [])])
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 3.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        assert wait_for(lambda: gw.last_state("ugv1").speed_mps < 0.05, 5)
        time.sleep(0.5)
        st = gw.last_state("ugv1")
        x, y = (float(v) for v in FRAME.to_enu(st.lat, st.lon))
        assert abs(x) < 0.02
        if aim:
            assert abs(y - 3.0) < 0.02, y
        else:
            assert y - 3.0 == pytest.approx(0.08, abs=0.02)
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("stop_arrive", [True, False], ids=["arrives", "off"])
def test_a_rover_that_stops_short_of_its_node_has_arrived_there(stop_arrive: bool) -> None:
    """PX4's Ackermann rover stopped 0.27 m short of a node of the tractor's lane (its own
    acceptance radius) and crawled there for 3 s; within ``--arrive-m 0.25`` it never came,
    so the gateway took it for under way, planned nothing for it, and when the tractor came
    sent it on through the lane's end as the tractor turned there (the gateway's own
    figure: 0.02 m). A rover stopped within ``--stop-arrive-m`` (0.4 m) of its node for five
    positions has arrived (the mock: ``--stop-short-m 0.3``). ``off``: ``--stop-arrive-m
    0``, the behaviour before: still driving, never at the node."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(
            ep, ["--stop-short-m", "0.3"],
            ["--speed-mps", "1", "--arrive-m", "0.25",
             *([] if stop_arrive else ["--stop-arrive-m", "0"])])
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 3.0))

        def off_node() -> float:
            st = gw.last_state("ugv1")
            x, y = FRAME.to_enu(st.lat, st.lon)
            return math.hypot(float(x), float(y) - 3.0)
        if stop_arrive:
            assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
            assert gw.last_state("ugv1").status == "idle" and 0.25 < off_node() <= 0.4
        else:
            assert wait_for(lambda: off_node() < 0.45 and gw.last_state("ugv1").speed_mps < 0.05,
                            15), off_node()
            time.sleep(2.0)                   # stopped 0.3 m short: no arrival, ever
            st = gw.last_state("ugv1")
            assert st.node != 5 and st.status == "driving" and off_node() > 0.25, st
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("carrot", [True, False], ids=["carrot", "node"])
def test_px4_offboard_setpoint_leads_the_rover_back_onto_its_line(carrot: bool) -> None:
    """PX4's rover steers straight at its OFFBOARD position setpoint (the mock with
    ``--offboard`` does the same). Settled 0.35 m short of node 5 and turned toward node 6,
    it drove the leg at a slant with the node as its setpoint, beside the lattice line for
    metres (on the SIH Ackermann rover: across the line and 0.19 m into the row). The bridge
    now streams a point ``carrot_m`` (1 m) ahead of the rover along the leg's line: the rover
    is back on the line within about two metres. ``node``: the same with ``carrot_m`` 0 (the
    behaviour before), to show what the test tells apart."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(
            ep, ["--autopilot", "px4", "--offboard", "--settle-short-m", "0.35",
                 "--speed-mps", "1"],
            ["--speed-mps", "1", "--arrive-m", "0.25", *([] if carrot else ["--carrot-m", "0"])])
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 3.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        gw.link.publish_waypoint("ugv1", _wp(2, 5, 0.0, 3.0, hold=True))

        def xy() -> tuple[float, float]:
            st = gw.last_state("ugv1")
            x, y = FRAME.to_enu(st.lat, st.lon)
            return float(x), float(y)
        assert wait_for(lambda: xy()[1] < 2.7 and gw.last_state("ugv1").speed_mps < 0.05,
                        5), xy()                             # settled 0.35 m short
        n0 = len(gw.states("ugv1"))
        gw.link.publish_waypoint("ugv1", _wp(3, 6, 3.0, 3.0))   # 90° right, along y = 3
        assert wait_for(lambda: gw.last_state("ugv1").node == 6, 15), gw.last_state("ugv1")
        off = [abs(float(y) - 3.0) for s in gw.states("ugv1")[n0:]
               for x, y in [FRAME.to_enu(s.lat, s.lon)] if 1.8 <= float(x) <= 2.2]
        assert off, gw.states("ugv1")[n0:]
        # the pursuit of a point 1 m ahead: 0.35 m e^-s, 0.06 m at 1.8 m along; at a slant
        # from where it settled to the node: 0.09-0.14 m
        if carrot:
            assert max(off) <= 0.08, off
        else:
            assert min(off) > 0.08, off
    finally:
        for p in procs[::-1]:
            stop(p)
        close_gateway(gw)


def test_a_car_held_on_a_setpoint_it_has_overshot_stops_where_it_is() -> None:
    """A car-like PX4 rover held on a point behind it (a stand-off it overshot at speed) was
    kept on it: 12 s later PX4's Ackermann rover drove a loop back to it, through the row, to
    0.47 m from the tractor passing its node. Now, held with the setpoint more than 90° off the
    way it faces, the bridge streams a zero velocity instead (velocity-only type_mask), and
    the rover stays where it stopped; a setpoint ahead, or a rover that turns on the spot,
    keeps the point. The bridge's own setpoint stream, fed a position, without a link."""
    from types import SimpleNamespace

    from gateway.ugv.bridge import BridgeOptions, RoverBridge

    b = RoverBridge(None, BridgeOptions("ugv1", "t1", f"udpin:127.0.0.1:{free_port()}"))  # type: ignore[arg-type]
    link = b.mav
    sent: list[tuple[int, int, int]] = []
    b.mav = SimpleNamespace(target_component=1, close=lambda: None, mav=SimpleNamespace(
        set_position_target_global_int_send=lambda *a: sent.append((a[4], a[5], a[6]))))
    b._frame = FRAME
    lat, lon = FRAME.to_geodetic(0.0, 3.3)              # 0.3 m past (0, 3), facing north
    b._pos = SimpleNamespace(lat=int(round(float(lat) * 1e7)), lon=int(round(float(lon) * 1e7)),
                             hdg=0, vx=0, vy=0)

    def point(y_m: float) -> tuple[int, int]:
        la, lo = FRAME.to_geodetic(0.0, y_m)
        return int(round(float(la) * 1e7)), int(round(float(lo) * 1e7))

    def stream(sp: tuple[int, int], radius: float, holding: bool = True) -> int:
        sent.clear()
        b._sp, b._stop_sp, b.holding, b.turn_radius_m, b._next_sp = sp, False, holding, radius, 0.0
        b._send_setpoint()
        return sent[-1][0]
    assert stream(point(3.15), 0.56) == 0x0DC7 and b._sp is None      # behind: stop
    assert b.counters["hold_passed_setpoint"] == 1
    b._next_sp = 0.0
    b._send_setpoint()
    assert sent[-1][0] == 0x0DC7                                      # and stays stopped
    assert stream(point(3.6), 0.56) == 0x0DF8                         # ahead: the point
    assert stream(point(3.15), 0.0) == 0x0DF8                         # turns on the spot
    assert stream(point(3.15), 0.56, holding=False) == 0x0DF8         # driving, not held
    assert stream(point(3.28), 0.56) == 0x0DF8                        # within settle_m
    link.close()


@pytest.mark.timeout(60)
def test_refused_arm_is_shown_with_the_autopilots_reason_and_retried_with_backoff() -> None:
    """The mock refuses two ARMs (``PreArm: Hardware safety switch``): each refusal reaches
    the gateway as the UGV's reason while it is ``starting``, and the third try arms it."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, ["--refuse-arm", "2", "--boot-s", "2"],
                                  ["--backoff-s", "0.3"])
        bridge = procs[1]
        refusals = [ln for ln in bridge.history
                    if ln.startswith("STATUS ugv1 starting: ARM refused (FAILED): PreArm: "
                                     "Hardware safety switch")]
        assert refusals, bridge.history
        assert bridge.stderr_text().count("retry in") >= 2, bridge.stderr_text()[-2000:]
        assert "retry in 0.3 s" in bridge.stderr_text() and "retry in 0.6 s" in \
            bridge.stderr_text()                                  # doubled
        seen = [s for s in gw.states("ugv1") if s.status == "starting"]
        assert any("PreArm: Hardware safety switch" in s.reason for s in seen), \
            {s.reason for s in seen}
        assert wait_for(lambda: gw.last_state("ugv1").status == "idle", 5)
        assert procs[0].wait_line(r"^MODE 15 armed=1$", 2)
    finally:
        for p in reversed(procs):
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_a_rover_not_ready_in_time_is_reported_unavailable_and_never_joins() -> None:
    """No GPS fix within --ready-timeout-s: ``unavailable`` with the last reason, no token
    (the gateway never sees the UGV join), no ARM sent."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, ["--boot-s", "60"], ["--ready-timeout-s", "1.5"],
                                  ready=r"^STATUS ugv1 unavailable")
        bridge = procs[1]
        assert "waiting for a 3D GPS fix" in bridge.line, bridge.line
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "unavailable", 5), gw.last_state("ugv1")
        assert "GPS" in gw.last_state("ugv1").reason
        time.sleep(0.5)
        assert not gw.presence("ugv1")                     # never joined
        assert not [ln for ln in procs[0].history if ln.startswith("MODE 15")]
        assert "ARM" not in bridge.stderr_text()
    finally:
        for p in reversed(procs):
            stop(p)
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_an_operators_manual_is_not_fought_and_guided_gives_the_rover_back() -> None:
    """The operator switches the driving rover to MANUAL (SIGUSR1 to the mock): the bridge
    reports ``manual``, drops the token, drops the waypoints (the mock never goes back to
    GUIDED); the operator's GUIDED (SIGUSR2) makes it rejoin and drive."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [ep]}, ["ugv1"])
    procs: list[Proc] = []
    try:
        procs += _mock_and_bridge(ep, ["--speed-mps", "2"], [])
        rover, bridge = procs
        assert wait_for(lambda: (s := gw.last_state("ugv1")) is not None
                        and s.status == "idle", 10)
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 30.0))
        assert wait_for(lambda: gw.last_state("ugv1").status == "driving", 5)
        n = len(rover.history)
        rover.signal(signal.SIGUSR1)
        assert rover.wait_line(r"^MODE 0 armed=1$", 3, n)
        assert wait_for(lambda: gw.last_state("ugv1").status == "manual", 3)
        assert gw.last_state("ugv1").reason.startswith("mode changed to MANUAL")
        assert wait_for(lambda: gw.presence("ugv1")[-1][0] == "UgvLeft", 3)
        for k in range(2, 6):                                 # the gateway insists
            gw.link.publish_waypoint("ugv1", _wp(k, 5, 0.0, 30.0))
            time.sleep(0.3)
        assert not [ln for ln in rover.history[n:] if ln.startswith("MODE 15")]
        rover.signal(signal.SIGUSR2)                           # the operator's GUIDED
        assert wait_for(lambda: gw.last_state("ugv1").status == "idle", 5)
        assert wait_for(lambda: gw.presence("ugv1")[-1][0] == "UgvJoined", 3)
        gw.link.publish_waypoint("ugv1", _wp(9, 6, 0.0, 2.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 6, 15), gw.last_state("ugv1")
        assert "taken over" in bridge.stderr_text()
    finally:
        for p in reversed(procs):
            stop(p)
        close_gateway(gw)


def test_heartbeats_of_ground_stations_and_companions_are_not_taken_for_the_rover() -> None:
    """A GCS, the gateway or another bridge on the same link (MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID) must not become 'the rover'."""
    from pymavlink import mavutil

    from adapters.mavlink_codec import MAV_TYPE_GCS, encode_heartbeat
    from gateway.ugv.bridge import BridgeOptions, RoverBridge

    opts = BridgeOptions("ugv1", "t1", "udpin:127.0.0.1:0", heartbeat_hz=0.0)
    bridge = RoverBridge(None, opts)  # type: ignore[arg-type]   # no session needed: ignored
    try:
        parser = mavutil.mavlink.MAVLink(None)
        for frame in (encode_heartbeat(250, 191), encode_heartbeat(255, 190, MAV_TYPE_GCS),
                      encode_heartbeat(7, 1, mav_type=10)):      # a rover type, autopilot INVALID
            for msg in parser.parse_buffer(frame) or []:
                bridge._dispatch(msg)
        assert bridge._sysid == 0 and bridge._endpoint is None
        assert bridge.counters["rx_heartbeat"] == 0
    finally:
        bridge.mav.close()


# -- the gateway core's side: a UGV that is starting, unavailable or manual is not the
# gateway's (docs/zenoh.md, "UGV state"), on fake time


def _away_state(rig: object, ugv: str, status: str, reason: str, node: int | None = None) -> object:
    from adapters.zenoh_payloads import UgvState
    from gateway.core.events import StateIn

    if node is None:        # no fix yet: lat/lon 0, never used
        return StateIn(UgvState(rig.now, 0.0, 0.0, 0.0, 0.0, None, status,  # type: ignore[attr-defined]
                                ugv=ugv, reason=reason))
    st = rig.state(ugv, node).state  # type: ignore[attr-defined]
    import msgspec
    return StateIn(msgspec.structs.replace(st, status=status, reason=reason))


def test_core_a_manual_ugv_leaves_its_cells_go_to_the_others_and_it_rejoins_when_driving() -> None:
    from core_rig import CoreRig

    from gateway.core.events import Joined

    rig = CoreRig()
    rig.join_all()
    rig.tick()
    why = "mode changed to MANUAL (not by the bridge)"
    acts = rig.feed(_away_state(rig, "ugv2", "manual", why, node=24))
    assert any(t.startswith(f"ugv2 left (manual: {why})") for t in rig.logs(acts)), rig.logs(acts)
    s2 = rig.m.by_name["ugv2"]
    assert not s2.present and s2.away == "manual"
    st = rig.m.status()["ugvs"]["ugv2"]
    assert st["present"] is False and st["away"] == "manual" and why in st["reason"]
    n_logs = len(rig.logs(rig.log))
    acts = rig.leave("ugv2") + rig.feed(_away_state(rig, "ugv2", "manual", why, node=24))
    assert len(rig.logs(rig.log)) == n_logs                  # no second "left", no repeat
    # while manual nothing is sent to it; the cells are the others'
    t_manual = len(rig.log)

    def drive(rounds: int, who: tuple[str, ...]) -> None:
        for _ in range(rounds):
            for ugv in who:
                s = rig.m.by_name[ugv]
                if s.present and s.target is not None:
                    rig.arrive(ugv, s.target)
            rig.tick()
            if rig.finish(rig.log):
                return

    drive(6, ("ugv1", "ugv3"))
    assert not [w for u, w in rig.waypoints(rig.log[t_manual:]) if u == "ugv2"]
    assert rig.m.cells.get("ugv2") == 0 and rig.finish(rig.log) is None, rig.m.cells
    # the token comes back while it still says manual: not planned
    rig.feed(Joined("ugv2"))
    assert not rig.m.by_name["ugv2"].present
    # the operator returns it to GUIDED: the bridge reports idle, it rejoins
    acts = rig.feed(rig.state("ugv2", 24))
    assert rig.m.by_name["ugv2"].present and rig.m.by_name["ugv2"].away == ""
    assert any("ugv2 reports 'idle' again (was manual)" in t for t in rig.logs(acts))
    drive(400, ("ugv1", "ugv2", "ugv3"))
    fin = rig.finish(rig.log)
    assert fin is not None and fin.reason == "covered", rig.logs(rig.log)[-5:]
    assert [w for u, w in rig.waypoints(rig.log[t_manual:]) if u == "ugv2"]


def test_core_a_starting_ugv_is_not_joined_and_does_not_start_the_join_timer() -> None:
    from core_rig import CoreRig

    rig = CoreRig()
    acts = rig.feed(_away_state(rig, "ugv1", "starting", "waiting for a 3D GPS fix"))
    acts += rig.tick(5_000_000_000) + rig.tick(6_000_000_000)
    assert not rig.m.by_name["ugv1"].present
    assert not rig.waypoints(acts) and rig.m._first_join_ns is None
    assert rig.m.status()["ugvs"]["ugv1"]["reason"] == "starting: waiting for a 3D GPS fix"
    acts = rig.feed(_away_state(rig, "ugv1", "unavailable", "not ready after 120 s"))
    assert "ugv1 is unavailable: not ready after 120 s" in rig.logs(acts)
    assert not rig.m.by_name["ugv1"].present


# -- the autopilot rules, sans I/O (gateway/ugv/autopilot.py) ---------------------------------


class _Msg:
    def __init__(self, kind: str, **fields: object) -> None:
        self._kind = kind
        self.__dict__.update(fields)

    def get_type(self) -> str:
        return self._kind


def test_health_needs_positive_evidence_of_a_3d_fix_and_an_ekf_using_it() -> None:
    """As ArduRover SITL boots: SYS_STATUS first (pre-arm bit set, AHRS not healthy), then
    GPS_RAW_INT without a fix, EKF in constant-position mode (0xa7), finally 0x33f."""
    from gateway.ugv.autopilot import Health

    h = Health()
    assert h.sensors_ready() == (False, "no GPS, EKF or SYS_STATUS report from the autopilot yet")
    h.update(_Msg("SYS_STATUS", onboard_control_sensors_present=0x1331DC2F,
                  onboard_control_sensors_enabled=0x1221802F,
                  onboard_control_sensors_health=0x1311812F), 0.0)
    ok, why = h.sensors_ready()
    assert not ok and "AHRS" in why, why                      # SYS_STATUS alone is not enough
    h.update(_Msg("GPS_RAW_INT", fix_type=1, satellites_visible=4), 0.1)
    assert h.sensors_ready() == (False, "waiting for a 3D GPS fix (GPS_RAW_INT fix_type 1, 4 "
                                        "satellites)")
    h.update(_Msg("GPS_RAW_INT", fix_type=6, satellites_visible=10), 0.2)
    h.update(_Msg("EKF_STATUS_REPORT", flags=0xA7), 0.2)
    ok, why = h.sensors_ready()
    assert not ok and "constant-position mode" in why and "no absolute position" in why
    h.update(_Msg("EKF_STATUS_REPORT", flags=0x33F), 0.3)
    assert h.sensors_ready() == (True, "")
    h.update(_Msg("SYS_STATUS", onboard_control_sensors_present=0x1331DC2F,
                  onboard_control_sensors_enabled=0x1321DC2F,
                  onboard_control_sensors_health=0x0331DD2F), 0.4)       # pre-arm failing
    h.update(_Msg("STATUSTEXT", severity=2, text="PreArm: Hardware safety switch"), 0.4)
    assert h.sensors_ready() == (False, "pre-arm checks failing: PreArm: Hardware safety switch")
    assert h.last_text(0.35) == "PreArm: Hardware safety switch" and h.last_text(0.5) == ""


def test_health_sees_a_reboot_by_time_boot_ms_going_back() -> None:
    from gateway.ugv.autopilot import Health

    h = Health()
    for t_ms in (5000, 5100, 5200):
        h.update(_Msg("GLOBAL_POSITION_INT", time_boot_ms=t_ms), 0.0)
    assert not h.rebooted
    h.update(_Msg("GLOBAL_POSITION_INT", time_boot_ms=300), 0.0)
    assert h.rebooted


@pytest.mark.parametrize(("px4", "mode", "armed", "bridge_holds", "taken"), [
    (False, 15, True, False, None),                 # GUIDED: the bridge's
    (False, 4, True, True, None),                   # its own HOLD
    (False, 4, True, False, "mode changed to HOLD (not by the bridge)"),
    (False, 0, True, False, "mode changed to MANUAL (not by the bridge)"),
    (False, 1, True, False, "mode changed to ACRO (not by the bridge)"),
    (False, 11, True, False, "mode changed to RTL (not by the bridge)"),
    (False, 15, False, False, "disarmed (not by the bridge)"),
    (True, (4 << 16) | (3 << 24), True, False, None),          # AUTO.LOITER
    (True, 1 << 16, True, False, "mode changed to MANUAL (not by the bridge)"),
    (True, 3 << 16, True, False, "mode changed to POSCTL (not by the bridge)"),
])
def test_takeover_rules(px4: bool, mode: int, armed: bool, bridge_holds: bool,
                        taken: str | None) -> None:
    from gateway.ugv.autopilot import takeover_reason

    assert takeover_reason(px4, mode, armed, bridge_holds) == taken


def test_a_leg_started_off_its_line_is_led_onto_the_line_first() -> None:
    """A rover stopped 0.12 m beside its node (ArduRover's stop after WP_RADIUS) goes first to
    a point 0.5 m along the new leg's line, then (before it stops there) on to the node: it
    drives the line, not a slant beside it for the whole leg. On the line: straight to the
    node. (The bridge's own logic, with its MAVLink sends replaced by a list.)"""
    from types import SimpleNamespace

    from gateway.ugv.bridge import BridgeOptions, RoverBridge

    b = RoverBridge(None, BridgeOptions("ugv1", "t1", "udpin:127.0.0.1:0", arrive_m=0.25))  # type: ignore[arg-type]
    sent: list[Waypoint] = []
    b._goto = lambda wp: sent.append(wp) or True  # type: ignore[method-assign]
    b.mode = 15                                   # GUIDED

    def at(x: float, y: float, vx: int = 0) -> None:
        lat, lon = FRAME.to_geodetic(x, y)
        b._position(SimpleNamespace(lat=int(round(float(lat) * 1e7)),
                                    lon=int(round(float(lon) * 1e7)), vx=vx, vy=0, hdg=0))

    at(0.0, 0.0)
    b._frame = FRAME
    b._leg = _wp(1, 0, 0.0, 0.0)                  # the node it was sent to, (0, 0)
    at(0.0, -0.12)                                # stopped 0.12 m south of it
    east = _wp(2, 1, 10.0, 0.0)
    b._apply(east)
    (lead,) = sent
    lx, ly = (float(v) for v in FRAME.to_enu(lead.lat, lead.lon))
    assert abs(lx - 0.5) < 0.01 and abs(ly) < 0.01, (lx, ly)   # on the line, 0.5 m along
    assert b.target is east and b._lead is not None
    at(0.0, -0.12)                                # pivoting toward the point: speed 0
    b._lead_t -= 2.0
    b._lead_step()
    assert len(sent) == 1                         # not on to the node while it pivots
    at(0.1, -0.08, vx=60)
    b._lead_step()
    assert len(sent) == 1                         # not there yet
    at(0.36, -0.02, vx=60)                        # within a third of the lead-in
    b._lead_step()
    assert sent[-1] is east and b._lead is None
    # on the line (within settle_m): straight to the node
    sent.clear()
    at(10.0, 0.03)
    b._leg = east
    north = _wp(3, 2, 10.0, 4.0)
    b._apply(north)
    assert sent == [north] and b._lead is None
