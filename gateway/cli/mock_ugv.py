"""``fieldgw mock ugv``: run a mock UGV (a real Zenoh participant) until SIGTERM / Ctrl-C.

Prints ``READY <id>`` on stdout once its token is declared and it publishes state. It holds
(stops where it is) when the gateway's liveliness token drops, and drives again on the next
waypoint (docs/zenoh.md).
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
from typing import Any

from gateway.cli import UsageError
from gateway.cli.args import add_zenoh_flags, zenoh_settings_from_args

__all__ = ["add_parser", "run", "load_mock_field"]


def _pair(text: str, flag: str, sep: str = ",") -> tuple[float, float]:
    parts = text.split(sep)
    try:
        if len(parts) != 2:
            raise ValueError
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected two numbers separated by '{sep}'") from None


def load_mock_field(args: argparse.Namespace) -> Any:
    """The field of ``--field FILE`` or ``--grid RxC [--box LxW --gap G]``, or None."""
    from planner.field import DEFAULT_ORIGIN, grid_field, load_field

    origin = _pair(args.origin, "--origin") if args.origin else None
    if args.field:
        return load_field(args.field, origin=origin)
    if args.grid:
        m = re.fullmatch(r"(\d+)x(\d+)", args.grid)
        if not m:
            raise UsageError(f"--grid {args.grid!r}: expected RxC, e.g. 4x4")
        box_l, box_w = _pair(args.box, "--box", "x")
        return grid_field(int(m.group(1)), int(m.group(2)), box_l, box_w, args.gap,
                          origin or DEFAULT_ORIGIN)
    return None


def add_parser(subparsers: Any) -> None:
    """Add ``mock ugv`` to the ``mock`` sub-parsers."""
    p = subparsers.add_parser(
        "ugv", help="a mock UGV over Zenoh (unicycle model, drives to its waypoints)",
        description="A mock UGV: declares fieldgw/<field>/ugv/<id>/alive, drives to each "
                    "waypoint it receives along the straight line, reports state at 10 Hz.")
    p.add_argument("--id", required=True, help="UGV id (the <ugv> of the keys)")
    p.add_argument("--field-id", required=True, help="the mission's field id")
    s = p.add_mutually_exclusive_group(required=True)
    s.add_argument("--start", metavar="LAT,LON", help="start position")
    s.add_argument("--start-node", type=int, metavar="N", help="start on node N of the field")
    f = p.add_mutually_exclusive_group()
    f.add_argument("--field", metavar="FILE", help="field GeoJSON")
    f.add_argument("--grid", metavar="RxC", help="synthetic grid field of R x C boxes")
    p.add_argument("--box", default="10x2", metavar="LxW", help="grid box size, m (10x2)")
    p.add_argument("--gap", type=float, default=1.0, metavar="G", help="grid gap, m (1)")
    p.add_argument("--origin", metavar="LAT,LON", help="field origin (default: the field's)")
    p.add_argument("--speed-mps", type=float, default=1.0, help="cruise speed (1 m/s)")
    p.add_argument("--turn-rate-dps", type=float, default=90.0, help="turn rate (90 deg/s)")
    p.add_argument("--rate-hz", type=float, default=10.0, help="state reports per second (10)")
    fl = p.add_argument_group("faults")
    fl.add_argument("--freeze-after", type=float, metavar="S",
                    help="SIGSTOP itself after S seconds (socket kept, nothing sent)")
    fl.add_argument("--die-after", type=float, metavar="S", help="SIGKILL itself after S s")
    fl.add_argument("--slow-factor", type=float, default=1.0, metavar="F",
                    help="drive F times slower (>= 1)")
    fl.add_argument("--position-noise-m", type=float, default=0.0, metavar="SIGMA",
                    help="Gaussian noise on the reported position")
    fl.add_argument("--seed", type=int, help="seed of the position noise")
    add_zenoh_flags(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the mock until a signal."""
    import threading
    import time

    from adapters.ugv_link import UgvEndpoint
    from adapters.zenoh_payloads import check_id
    from adapters.zenoh_session import exposure_warning, open_session
    from planner.geo import LocalFrame
    from sitl_mocks.ugv import Faults, MockUgv

    check_id(args.id, "--id")
    check_id(args.field_id, "--field-id")
    if args.speed_mps <= 0 or args.turn_rate_dps <= 0 or args.rate_hz <= 0:
        raise UsageError("--speed-mps, --turn-rate-dps and --rate-hz must be > 0")
    if args.slow_factor < 1:
        raise UsageError("--slow-factor must be >= 1 (it divides the speed)")
    if args.position_noise_m < 0:
        raise UsageError("--position-noise-m must be >= 0")
    fld = load_mock_field(args)
    start_node: int | None = None
    if args.start_node is not None:
        if fld is None:
            raise UsageError("--start-node needs --field FILE or --grid RxC")
        if not 0 <= args.start_node < fld.n_nodes:
            raise UsageError(f"--start-node {args.start_node}: the field has nodes "
                             f"0..{fld.n_nodes - 1}")
        start_node = args.start_node
        frame = fld.frame
        xy = (float(fld.xy_m[start_node, 0]), float(fld.xy_m[start_node, 1]))
    else:
        lat, lon = _pair(args.start, "--start")
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise UsageError(f"--start {args.start}: lat must be in -90..90, lon in -180..180")
        frame = fld.frame if fld is not None else LocalFrame(lat, lon)
        x, y = frame.to_enu(lat, lon)
        xy = (float(x), float(y))
        if fld is not None:
            n = fld.nearest_node(*xy)
            if abs(fld.xy_m[n, 0] - xy[0]) + abs(fld.xy_m[n, 1] - xy[1]) < 0.2:
                start_node = n
    faults = Faults(args.freeze_after, args.die_after, args.slow_factor, args.position_noise_m)
    mock = MockUgv(args.id, args.field_id, frame, xy, start_node, fld, args.speed_mps,
                   args.turn_rate_dps, args.rate_hz, faults, args.seed)
    settings = zenoh_settings_from_args(args)
    warning = exposure_warning(settings)
    if warning:
        print(f"fieldgw mock ugv: warning: {warning}", file=sys.stderr, flush=True)
    session = open_session(settings, source="--zenoh-* flags")
    endpoint = None
    try:
        endpoint = UgvEndpoint(session, args.field_id, args.id, mock.on_waypoint,
                               on_gateway=mock.on_gateway)
        signal.signal(signal.SIGTERM, lambda *_: mock.stop())
        signal.signal(signal.SIGINT, lambda *_: mock.stop())
        endpoint.publish_state(mock.state(time.time_ns()))
        print(f"READY {args.id}", flush=True)
        worker = threading.Thread(target=mock.run, args=(endpoint,), daemon=True)
        worker.start()
        while worker.is_alive():
            worker.join(0.2)
    finally:
        if endpoint is not None:
            endpoint.close()
        session.close()
    print(f"STOPPED {args.id}", file=sys.stderr, flush=True)
    return 0
