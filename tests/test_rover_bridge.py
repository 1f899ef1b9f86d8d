"""The MAVLink rover bridge (``fieldgw ugv-bridge``) against the mock rover over UDP loopback:
a waypoint on Zenoh drives the rover there, and its state comes back on Zenoh.

Two independent autopilot stacks: the pymavlink mock rover (ArduPilot and PX4 dialogues,
``sitl_mocks/rover.py``) and a rover on MAVSDK's server plugins (``sitl_mocks/mavsdk_rover.py``,
MAVSDK's C++ MAVLink), which also shows that MAVSDK discovers the bridge by its HEARTBEAT."""

from __future__ import annotations

import sys
import time

import pytest

from adapters.zenoh_payloads import Waypoint
from planner.geo import LocalFrame
from tests.procs import free_port, free_tcp_port, start, stop, wait_for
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
        assert wait_for(lambda: gw.last_state("ugv1") is not None, 10), gw.link.counters
        # the bridge is a MAVLink component of its own: the rover hears its HEARTBEAT
        assert rover.wait_line(r"^PEER 250 192 type=18$", 5), rover.history
        st0 = gw.last_state("ugv1")
        assert st0.lat == pytest.approx(START[0], abs=1e-6) and st0.status == "idle"
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 0.0, 8.0))
        assert wait_for(lambda: gw.last_state("ugv1").status == "driving", 5), gw.last_state("ugv1")
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        st = gw.last_state("ugv1")
        x, y = FRAME.to_enu(st.lat, st.lon)
        assert abs(float(x)) < 0.6 and abs(float(y) - 8.0) < 0.6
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
        assert wait_for(lambda: gw.last_state("ugv1") is not None, 10), gw.link.counters
        assert rover.wait_line(r"^PEER 250 192$", 8), (rover.history, rover.stderr_text()[-800:])
        st0 = gw.last_state("ugv1")
        assert st0.lat == pytest.approx(START[0], abs=1e-6) and st0.status == "idle"
        gw.link.publish_waypoint("ugv1", _wp(1, 5, 6.0, 8.0))
        assert wait_for(lambda: gw.last_state("ugv1").node == 5, 15), gw.last_state("ugv1")
        st = gw.last_state("ugv1")
        x, y = FRAME.to_enu(st.lat, st.lon)
        assert abs(float(x) - 6.0) < 0.6 and abs(float(y) - 8.0) < 0.6
        gw.link.publish_waypoint("ugv1", _wp(2, 5, 6.0, 8.0, hold=True))
        assert wait_for(lambda: gw.last_state("ugv1").status == "holding", 5)
    finally:
        for p in (bridge, rover):
            if p is not None:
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
