"""``fieldgw ugv-bridge``: drive a MAVLink rover (ArduPilot / PX4) from its Zenoh waypoints.

Prints ``READY <ugv>`` once the rover is ready (sensors up, GUIDED, armed) and the UGV's
token is declared, and ``STATUS <ugv> <status>[: <reason>]`` at every change of the UGV's
status (``starting``, ``unavailable``, ``manual``, ``idle``, ...). SIGUSR1 asks a rover in
``manual`` or ``unavailable`` to rejoin (bring-up again). docs/rover-bridge.md.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from typing import Any

from gateway.cli.args import add_zenoh_flags, zenoh_settings_from_args

__all__ = ["add_parser", "run"]


def add_parser(subparsers: Any) -> None:
    """Add ``ugv-bridge``."""
    p = subparsers.add_parser(
        "ugv-bridge", help="drive a MAVLink rover from its Zenoh waypoints",
        description="Bring the rover up (3D GPS fix and EKF, then GUIDED and ARM, refusals "
                    "retried with backoff), hold the UGV's liveliness token while it is ready, "
                    "drive it to the waypoints on fieldgw/<field>/ugv/<ugv>/waypoint (GUIDED + "
                    "MISSION_ITEM_INT current=2, or DO_REPOSITION), publish its state, and let "
                    "go of it (status manual) when someone else changes its mode or disarms "
                    "it. SIGUSR1: rejoin. See docs/rover-bridge.md.")
    p.add_argument("--ugv", required=True, help="UGV id")
    p.add_argument("--field-id", required=True, help="the mission's field id")
    p.add_argument("--mavlink", required=True, metavar="URL",
                   help="pymavlink URL of the rover, e.g. udpin:127.0.0.1:14551, "
                        "tcp:127.0.0.1:5760, /dev/ttyUSB0")
    p.add_argument("--sysid", type=int, default=0, help="rover's system id (0: first heard)")
    p.add_argument("--source-sysid", type=int, default=250,
                   help="the bridge's own MAVLink system id (its HEARTBEAT and commands)")
    p.add_argument("--source-compid", type=int, default=192,
                   help="the bridge's own component id (192, MAV_COMP_ID_ONBOARD_COMPUTER2; "
                        "the gateway uses 191)")
    p.add_argument("--heartbeat-hz", type=float, default=1.0,
                   help="rate of the bridge's own HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER); "
                        "0 sends none")
    p.add_argument("--use-reposition", action="store_true",
                   help="ArduPilot: send MAV_CMD_DO_REPOSITION instead of MISSION_ITEM_INT "
                        "current=2 (a PX4 rover, known by its HEARTBEAT, always gets it)")
    p.add_argument("--ack-timeout-s", type=float, default=0.5)
    p.add_argument("--retries", type=int, default=5)
    p.add_argument("--heartbeat-timeout-s", type=float, default=3.0)
    p.add_argument("--arrive-m", type=float, default=1.0,
                   help="report the waypoint's node when the rover's own GLOBAL_POSITION_INT "
                        "is this close (m; 1)")
    p.add_argument("--ready-timeout-s", type=float, default=120.0,
                   help="a rover not ready (GPS, EKF, GUIDED, armed) this long after its first "
                        "HEARTBEAT is reported unavailable, with the last reason (bring-up "
                        "goes on; 120)")
    p.add_argument("--speed-mps", type=float, default=0.0,
                   help="ground speed set with DO_CHANGE_SPEED each time the rover enters "
                        "GUIDED (0: its own WP_SPEED / CRUISE_SPEED)")
    p.add_argument("--backoff-s", type=float, default=1.0,
                   help="wait after a refused GUIDED or ARM, doubled per refusal (1)")
    p.add_argument("--backoff-max-s", type=float, default=8.0,
                   help="the longest wait between bring-up attempts (8)")
    p.add_argument("--state-hz", type=float, default=10.0,
                   help="UGV states published per second at most (10)")
    p.add_argument("--turn-radius-m", type=_radius, default=0.0, metavar="R|auto",
                   help="the vehicle's minimum turning radius (m; 0: it turns on the spot, "
                        "skid steering; auto: read from the autopilot at bring-up: PX4 "
                        "RA_WHEEL_BASE / tan(RA_MAX_STR_ANG), ArduRover TURN_RADIUS, or 0 for a "
                        "skid-steer ArduRover that pivots). A waypoint whose turn, from "
                        "the rover's heading, would leave the lane is refused with the reason "
                        "in the UGV's state")
    p.add_argument("--lane-half-width-m", type=float, default=0.5,
                   help="room each side of a lattice line before the plants (m; 0.5)")
    p.add_argument("--carrot-m", type=float, default=1.0,
                   help="PX4 in OFFBOARD: stream a setpoint this far ahead of the rover along "
                        "its leg's lattice line, not the node, so that it steers back onto the "
                        "line (m; 1; 0: the node)")
    p.add_argument("--stop-arrive-m", type=float, default=0.4,
                   help="a rover that has stopped this close to its node (but farther than "
                        "--arrive-m) has arrived: it comes no nearer (m; 0.4; 0: off)")
    p.add_argument("--stop-overshoot-m", type=float, default=0.0,
                   help="ArduPilot: send each leg's target this far short of its node along "
                        "the way (the autopilot's stop overshoot; ArduRover SITL 0.07) so "
                        "that the rover stops on the node (m; 0)")
    add_zenoh_flags(p)
    p.set_defaults(func=run)


def _radius(text: str) -> float | str:
    """``--turn-radius-m``: metres, or ``auto``."""
    return "auto" if text.strip().lower() == "auto" else float(text)


def run(args: argparse.Namespace) -> int:
    """Run until SIGTERM / Ctrl-C."""
    from adapters.zenoh_payloads import check_id
    from adapters.zenoh_session import exposure_warning, open_session
    from gateway.cli import UsageError
    from gateway.ugv.bridge import BridgeOptions, RoverBridge

    check_id(args.ugv, "--ugv")
    check_id(args.field_id, "--field-id")
    if args.retries < 1 or not (args.ack_timeout_s > 0 and args.heartbeat_timeout_s > 0):
        raise UsageError("--retries must be >= 1, timeouts > 0")
    for flag, v in (("--sysid", args.sysid), ("--source-sysid", args.source_sysid),
                    ("--source-compid", args.source_compid)):
        if not (0 if flag == "--sysid" else 1) <= v <= 255:
            raise UsageError(f"{flag} must be {'0' if flag == '--sysid' else '1'}..255, not {v}")
    if not 0 <= args.heartbeat_hz <= 50:
        raise UsageError(f"--heartbeat-hz must be 0..50, not {args.heartbeat_hz}")
    for flag, v in (("--arrive-m", args.arrive_m), ("--ready-timeout-s", args.ready_timeout_s),
                    ("--backoff-s", args.backoff_s), ("--backoff-max-s", args.backoff_max_s),
                    ("--state-hz", args.state_hz)):
        if not (v > 0 and math.isfinite(v)):
            raise UsageError(f"{flag} must be > 0, not {v}")
    auto = args.turn_radius_m == "auto"
    radius = 0.0 if auto else float(args.turn_radius_m)
    for flag, v in (("--turn-radius-m", radius),
                    ("--lane-half-width-m", args.lane_half_width_m),
                    ("--carrot-m", args.carrot_m), ("--stop-arrive-m", args.stop_arrive_m),
                    ("--stop-overshoot-m", args.stop_overshoot_m)):
        if not (0 <= v < 100):
            raise UsageError(f"{flag} must be 0..100, not {v}")
    if not (0 <= args.speed_mps <= 50):
        raise UsageError(f"--speed-mps must be 0..50, not {args.speed_mps}")
    opts = BridgeOptions(args.ugv, args.field_id, args.mavlink, args.sysid, args.use_reposition,
                         args.ack_timeout_s, args.retries, args.heartbeat_timeout_s,
                         args.arrive_m, source_system=args.source_sysid,
                         source_component=args.source_compid, heartbeat_hz=args.heartbeat_hz,
                         ready_timeout_s=args.ready_timeout_s, speed_mps=args.speed_mps,
                         backoff_s=args.backoff_s, backoff_max_s=args.backoff_max_s,
                         state_hz=args.state_hz, turn_radius_m=radius, turn_radius_auto=auto,
                         lane_half_width_m=args.lane_half_width_m, carrot_m=args.carrot_m,
                         stop_arrive_m=args.stop_arrive_m,
                         stop_overshoot_m=args.stop_overshoot_m)
    settings = zenoh_settings_from_args(args)
    warning = exposure_warning(settings)
    if warning:
        print(f"fieldgw ugv-bridge: warning: {warning}", file=sys.stderr, flush=True)
    session = open_session(settings, source="--zenoh-* flags")
    try:
        def on_status(status: str, reason: str) -> None:
            print(f"STATUS {args.ugv} {status}" + (f": {reason}" if reason else ""), flush=True)

        bridge = RoverBridge(session, opts,
                             on_ready=lambda: print(f"READY {args.ugv}", flush=True),
                             on_status=on_status)
        signal.signal(signal.SIGTERM, lambda *_: bridge.stop())
        signal.signal(signal.SIGINT, lambda *_: bridge.stop())
        signal.signal(signal.SIGUSR1, lambda *_: bridge.rejoin())
        worker = threading.Thread(target=bridge.run, daemon=True)
        worker.start()
        while worker.is_alive():
            worker.join(0.2)
    finally:
        session.close()
    return 0
