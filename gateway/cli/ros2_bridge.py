"""``fieldgw ros2-bridge``: ROS 2 robots (Nav2 on rmw_zenoh) as the mission's UGVs.

Prints ``READY ros2-bridge`` once its ROS 2 node, publishers and subscriptions are declared;
each robot joins the mission (its UGV token) once its odometry comes and, for odometry in
the odom frame, a fix placed it in the map. See docs/ros2.md.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from typing import Any

from gateway.cli.args import add_zenoh_flags, zenoh_settings_from_args

__all__ = ["add_parser", "run"]


def add_parser(subparsers: Any) -> None:
    """Add ``ros2-bridge``."""
    p = subparsers.add_parser(
        "ros2-bridge", help="drive ROS 2 robots (Nav2 over rmw_zenoh) from their Zenoh waypoints",
        description="For each robot namespace: publish Nav2 goals (geometry_msgs/PoseStamped, "
                    "frame map) on <ns>/goal_pose, read nav_msgs/Odometry on <ns>/odom and "
                    "sensor_msgs/NavSatFix on <ns>/fix in rmw_zenoh's wire format, and make the "
                    "robot a fieldgw UGV (token, waypoints, state). One ROS 2 node in the "
                    "robots' graph.")
    p.add_argument("--field-id", required=True, help="the mission's field id")
    p.add_argument("--robot", action="append", required=True, metavar="UGV[=NAMESPACE]",
                   help="a robot: its UGV id and ROS namespace (default /UGV); repeatable")
    p.add_argument("--map-origin", required=True, metavar="LAT,LON[,ALT]",
                   help="the map frame's origin, WGS84 degrees and ellipsoidal metres (the "
                        "robots' map frame is ENU metres from there)")
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS domain (default: $ROS_DOMAIN_ID, else 0)")
    p.add_argument("--node-name", default="fieldgw_ros2_bridge", help="the bridge's ROS node")
    p.add_argument("--node-namespace", default="/", help="its namespace (default /)")
    p.add_argument("--goal-topic", default="goal_pose", help="relative to each namespace")
    p.add_argument("--odom-topic", default="odom")
    p.add_argument("--fix-topic", default="fix")
    p.add_argument("--map-frame", default="map", help="the goals' frame (Nav2: map)")
    p.add_argument("--odom-yaw-deg", type=float, default=0.0,
                   help="yaw of the robots' odom frame in the map frame (ENU degrees; 0: "
                        "odom axes east/north), for odometry not given in the map frame")
    p.add_argument("--arrive-m", type=float, default=0.5,
                   help="a waypoint is reached when the odometry is this close")
    p.add_argument("--odom-timeout-s", type=float, default=1.0,
                   help="odometry older than this: the robot is lost")
    p.add_argument("--rate-hz", type=float, default=10.0, help="UGV states per second")
    p.add_argument("--record-dir", metavar="DIR",
                   help="record the ROS 2 traffic to DIR/ros2-bridge-*.mcap")
    g = p.add_argument_group("ROS 2 side (the robots' Zenoh router, rmw_zenohd)")
    g.add_argument("--ros-connect", action="append", default=[], metavar="EP",
                   help="endpoint of the robots' router (default tcp/localhost:7447, as "
                        "rmw_zenoh's sessions); repeatable")
    g.add_argument("--ros-mode", choices=["peer", "client"], default="peer",
                   help="peer, as rmw_zenoh's sessions (default; listens on --ros-listen so "
                        "that the robots' nodes on this host connect to it, as they do to "
                        "each other), or client (everything through the router: use it when "
                        "the bridge runs on another host than the router)")
    g.add_argument("--ros-listen", action="append", default=[], metavar="EP",
                   help="peer mode: where to listen (default tcp/127.0.0.1:0, as rmw_zenoh's "
                        "tcp/localhost:0)")
    g.add_argument("--ros-zenoh-config", metavar="FILE.json5",
                   help="a JSON object of [zenoh] keys for the ROS side (tls, usrpwd, ...)")
    add_zenoh_flags(p)
    p.set_defaults(func=run)


def _origin(text: str) -> tuple[float, float, float]:
    from gateway.cli import UsageError

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
        raise UsageError(f"--map-origin {text!r}: expected LAT,LON or LAT,LON,ALT")
    lat, lon, alt = (*vals, 0.0)[:3]
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise UsageError(f"--map-origin {text!r}: latitude or longitude out of range")
    return lat, lon, alt


def run(args: argparse.Namespace) -> int:
    """Run until SIGTERM / Ctrl-C."""
    from adapters.errors import EncodeError
    from adapters.ros2_nav import RobotOptions
    from adapters.ros2_wire import check_domain, check_namespace
    from adapters.zenoh_payloads import check_id
    from adapters.zenoh_session import exposure_warning, open_session, settings_from_flags
    from gateway.cli import UsageError
    from gateway.ros2.bridge import Ros2Bridge, Ros2BridgeOptions

    check_id(args.field_id, "--field-id")
    robots: list[tuple[str, str]] = []
    try:
        for spec in args.robot:
            ugv, _, ns = spec.partition("=")
            check_id(ugv, "--robot")
            robots.append((ugv, check_namespace(ns or f"/{ugv}")))
        domain = args.domain_id
        if domain is None:
            env = os.environ.get("ROS_DOMAIN_ID", "").strip()
            domain = int(env) if env else 0
        check_domain(domain)
        check_namespace(args.node_namespace)
        for t in (args.goal_topic, args.odom_topic, args.fix_topic):
            check_namespace(t)
    except (EncodeError, ValueError) as e:
        raise UsageError(str(e)) from None
    if len({u for u, _ in robots}) != len(robots) or len({n for _, n in robots}) != len(robots):
        raise UsageError("--robot: each UGV id and namespace once")
    if not (args.arrive_m > 0 and args.odom_timeout_s > 0 and 0 < args.rate_hz <= 100):
        raise UsageError("--arrive-m, --odom-timeout-s must be > 0 and --rate-hz 0..100")
    opts = Ros2BridgeOptions(
        args.field_id, tuple(robots), _origin(args.map_origin), domain, args.node_name,
        args.node_namespace, args.goal_topic, args.odom_topic, args.fix_topic,
        RobotOptions(args.map_frame, math.radians(args.odom_yaw_deg), args.arrive_m,
                     args.odom_timeout_s), args.rate_hz, args.record_dir)
    settings = zenoh_settings_from_args(args)
    default_ep = None if args.ros_zenoh_config else ["tcp/localhost:7447"]
    listen = (args.ros_listen or ["tcp/127.0.0.1:0"]) if args.ros_mode == "peer" else []
    ros_settings = settings_from_flags(args.ros_mode, listen, args.ros_connect or default_ep,
                                      args.ros_zenoh_config, None)
    for s in (settings, ros_settings):
        warning = exposure_warning(s)
        if warning:
            print(f"fieldgw ros2-bridge: warning: {warning}", file=sys.stderr, flush=True)
    fg = open_session(settings, source="--zenoh-* flags")
    try:
        ros = open_session(ros_settings, source="--ros-* flags")
        try:
            bridge = Ros2Bridge(fg, ros, opts,
                                on_ready=lambda: print("READY ros2-bridge", flush=True))
            signal.signal(signal.SIGTERM, lambda *_: bridge.stop())
            signal.signal(signal.SIGINT, lambda *_: bridge.stop())
            worker = threading.Thread(target=bridge.run, daemon=True)
            worker.start()
            while worker.is_alive():
                worker.join(0.2)
        finally:
            ros.close()
    finally:
        fg.close()
    return 0
