"""ROS 2 bridge: goal-to-robot latency and CDR encode/decode throughput (docs/ros2.md).

Latency: a gateway side (:class:`adapters.ugv_link.UgvLink`) here publishes waypoints to one
UGV; ``fieldgw ros2-bridge`` (a process) turns each into a Nav2 goal; a fake Nav2 robot
(``sitl_mocks/nav2_robot.py``, a process, behind a Zenoh router standing in for rmw_zenohd)
prints each goal it takes with the attachment's source timestamp and its receive time. Per
goal: waypoint published -> robot received (the whole path), split at the bridge's publish
(the attachment's source timestamp). Same host, one clock. Waypoints alternate between two
points 2 m apart, ``--rate-hz`` apart, so every one is a new goal.

Throughput: encode and decode of PoseStamped, Odometry and NavSatFix through
:mod:`adapters.ros2_wire` (rosbags' CDR plus our checks), and the attachment, in this process.

    python bench/ros2_bridge.py [--goals 300] [--rate-hz 20] [--cdr-n 20000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from adapters.ros2_wire import (  # noqa: E402
    Fix,
    Goal,
    Odom,
    decode_attachment,
    decode_fix,
    decode_goal,
    decode_odom,
    encode_attachment,
    encode_fix,
    encode_goal,
    encode_odom,
)
from adapters.zenoh_payloads import Waypoint  # noqa: E402
from planner.geo import LocalFrame  # noqa: E402
from tests.procs import free_tcp_port, start, stop, wait_for  # noqa: E402
from tests.test_ugv_link import FIELD_ID, close_gateway, open_gateway  # noqa: E402

ORIGIN = (38.5382, -121.7617, 15.0)


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def latency(n_goals: int, rate_hz: float) -> None:
    frame = LocalFrame(*ORIGIN)
    ros_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    fg_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    gw = open_gateway({"mode": "peer", "listen": [fg_ep]}, ["ugv1"])
    procs = []
    try:
        procs.append(start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen", ros_ep],
                           "READY", 20))
        lat0, lon0 = frame.to_geodetic(0.0, 0.0)
        robot = start([sys.executable, "-m", "sitl_mocks.nav2_robot", "--ns", "/ugv1",
                       "--connect", ros_ep, "--map-origin", ",".join(map(str, ORIGIN)),
                       "--start", f"{float(lat0)},{float(lon0)}", "--speed-mps", "0.001"],
                      "READY", 20)
        procs.append(robot)
        procs.append(start([sys.executable, "-m", "gateway", "-q", "ros2-bridge", "--field-id",
                            FIELD_ID, "--robot", "ugv1", "--map-origin",
                            ",".join(map(str, ORIGIN)), "--ros-connect", ros_ep,
                            "--zenoh-connect", fg_ep], "READY ros2-bridge", 30))
        assert wait_for(lambda: gw.last_state("ugv1") is not None, 15), "the robot never joined"
        sent: dict[int, int] = {}
        for i in range(1, n_goals + 1):
            x = 2.0 if i % 2 else 0.0
            lat, lon = frame.to_geodetic(x, 0.0)
            t = time.time_ns()
            gw.link.publish_waypoint("ugv1", Waypoint(seq=i, t_ns=t, node=i % 2, lat=float(lat),
                                                      lon=float(lon), x_m=x, y_m=0.0))
            sent[i] = t
            time.sleep(1.0 / rate_hz)
        time.sleep(1.0)
        goals = [ln.split() for ln in robot.history if ln.startswith("GOAL ")]
        total, to_bridge, to_robot = [], [], []
        for n, (_g, _seq, src, rx, _x, _y) in enumerate(goals, start=1):
            if n in sent:           # the bridge's goal n is the answer to waypoint n
                total.append((int(rx) - sent[n]) / 1e6)
                to_bridge.append((int(src) - sent[n]) / 1e6)
                to_robot.append((int(rx) - int(src)) / 1e6)
    finally:
        for p in reversed(procs):
            stop(p)
        close_gateway(gw)
    print(f"goal-to-robot latency, {len(total)} of {n_goals} goals at {rate_hz:g} Hz "
          "(waypoint published -> goal received by the robot):")
    for name, xs in (("whole path", total), ("  waypoint -> bridge publishes", to_bridge),
                     ("  bridge -> robot receives", to_robot)):
        if xs:
            print(f"  {name:32s} p50 {_pct(xs, 0.5):7.2f} ms   p99 {_pct(xs, 0.99):7.2f} ms   "
                  f"max {max(xs):7.2f} ms")


def _rate(fn: object, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()  # type: ignore[operator]
    return n / (time.perf_counter() - t0)


def cdr(n: int) -> None:
    t = time.time_ns()
    goal = Goal("map", 12.5, -3.25, 0.7, t)
    odom = Odom("odom", "base_link", 1.0, 2.0, 0.0, 0.3, 1.2, 0.0, 0.1, t)
    fix = Fix("gps", 38.5, -121.7, 15.0, 0, t)
    rows = []
    for name, enc, dec in (("PoseStamped", lambda: encode_goal(goal), decode_goal),
                           ("Odometry", lambda: encode_odom(odom), decode_odom),
                           ("NavSatFix", lambda: encode_fix(fix), decode_fix)):
        data = enc()
        rows.append((name, len(data), _rate(enc, n), _rate(lambda d=data, f=dec: f(d), n)))
    att = encode_attachment(1, t, bytes(16))
    rows.append(("attachment", len(att), _rate(lambda: encode_attachment(1, t, bytes(16)), n),
                 _rate(lambda: decode_attachment(att), n)))
    print(f"CDR through adapters.ros2_wire (rosbags), {n} each, one core:")
    for name, size, e, d in rows:
        print(f"  {name:12s} {size:4d} B   encode {e:9.0f} msg/s   decode {d:9.0f} msg/s")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--goals", type=int, default=300)
    p.add_argument("--rate-hz", type=float, default=20.0)
    p.add_argument("--cdr-n", type=int, default=20000)
    p.add_argument("--cdr-only", action="store_true")
    a = p.parse_args()
    cdr(a.cdr_n)
    if not a.cdr_only:
        latency(a.goals, a.rate_hz)


if __name__ == "__main__":
    main()
