"""``fieldgw mock uav``: a mock survey UAV speaking MAVLink 2 over UDP (see sitl_mocks.uav)."""

from __future__ import annotations

import argparse
import re
from typing import Any

from planner.errors import InputError

__all__ = ["add_parser"]


def _share(v: str) -> float:
    try:
        x = float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{v!r} is not a number") from None
    if not 0.0 <= x <= 1.0:
        raise argparse.ArgumentTypeError(f"a share is in 0..1, not {v}")
    return x


def _positive(v: str) -> float:
    try:
        x = float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{v!r} is not a number") from None
    if not x > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, not {v}")
    return x


def _nonneg(v: str) -> float:
    try:
        x = float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{v!r} is not a number") from None
    if not (x >= 0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, not {v}")
    return x


def _sysid(v: str) -> int:
    if not v.isdigit() or not 1 <= int(v) <= 255:
        raise argparse.ArgumentTypeError(f"a system id is 1..255, not {v}")
    return int(v)


def add_parser(subparsers: Any) -> None:
    """Add the ``uav`` sub-parser to the ``mock`` sub-parsers."""
    p = subparsers.add_parser(
        "uav", help="mock survey UAV: MAVLink over UDP from a scenario",
        description="Fly a lawnmower survey over the field and report the scenario's "
                    "obstacles (ADSB_VEHICLE), mud (FIELD_TERRAIN_PATCH), hotspots and row "
                    "boxes over MAVLink 2. Prints 'READY uav sysid=N ...' when it starts "
                    "sending.")
    p.add_argument("--mavlink", required=True, metavar="udpout:HOST:PORT",
                   help="where to send (the gateway's udpin endpoint)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--field", metavar="FILE", help="field GeoJSON")
    src.add_argument("--grid", metavar="RxC", help="synthetic grid field, e.g. 4x4")
    p.add_argument("--box", default="10x2", metavar="LxW", help="grid box size in m (10x2)")
    p.add_argument("--gap", type=_positive, default=1.0, metavar="G", help="grid gap in m (1)")
    p.add_argument("--scenario", default="none", metavar="NAME|FILE",
                   help="built-in scenario name or scenario TOML (default none)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S",
                   help="stop after S wall seconds (default: run until killed)")
    p.add_argument("--sysid", type=_sysid, default=1, help="system id (1)")
    p.add_argument("--compid", type=_sysid, default=None,
                   help="component id (1, the autopilot's; 191 with --companion)")
    p.add_argument("--companion", action="store_true",
                   help="be the UAV's companion computer, not the UAV: send the scenario's "
                        "detections and a companion's HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER), "
                        "no GLOBAL_POSITION_INT; with the --sysid of a real autopilot whose "
                        "own telemetry gives the UAV's position (see sitl_mocks.companion)")
    p.add_argument("--signing-key-file", metavar="F", help="sign frames with this key file")
    p.add_argument("--altitude-m", type=_positive, default=30.0, help="survey height (30)")
    p.add_argument("--rows-at-start", action="store_true",
                   help="send a FIELD_ROW_BOX for every box at start")
    sv = p.add_argument_group(
        "survey", "report the field's rows as a detector would (FIELD_ROW_BOX with noise, "
        "FIELD_SURVEY_STATUS); rows missed on the first pass come on a second pass "
        "--survey-repass-s after it (0: never)")
    sv.add_argument("--survey", action="store_true",
                    help="survey the rows (for a gateway with mission.rows_from_uav = true)")
    sv.add_argument("--survey-jitter-m", type=_nonneg, default=0.1, metavar="M",
                    help="corner jitter, standard deviation in m (0.1)")
    sv.add_argument("--survey-miss", type=_share, default=0.1, metavar="FRAC",
                    help="share of rows missed on the first pass (0.1)")
    sv.add_argument("--survey-dup", type=_share, default=0.3, metavar="FRAC",
                    help="share of rows reported twice, overlapping passes (0.3)")
    sv.add_argument("--survey-false", type=_share, default=0.1, metavar="FRAC",
                    help="false low-confidence boxes per row (0.1)")
    sv.add_argument("--survey-rate", type=_positive, default=20.0, metavar="HZ",
                    help="row reports per wall second (20)")
    sv.add_argument("--survey-repass-s", type=_nonneg, default=5.0, metavar="S",
                    help="second pass over the missed rows this long after the first (5; "
                         "0: missed rows are never reported)")
    p.add_argument("--time-scale", type=_positive, default=1.0, metavar="K",
                   help="scenario time runs K times faster than wall time (1)")
    p.add_argument("--speed-mps", type=_positive, default=5.0, help="survey speed (5)")
    faults = p.add_argument_group("faults")
    faults.add_argument("--drop-share", type=_share, default=0.0, metavar="P",
                        help="drop this share of frames")
    faults.add_argument("--corrupt-share", type=_share, default=0.0, metavar="P",
                        help="flip a byte in this share of frames")
    faults.add_argument("--pause-at", type=float, default=None, metavar="S",
                        help="stop sending at S wall seconds ...")
    faults.add_argument("--pause-for", type=float, default=0.0, metavar="N",
                        help="... for N seconds")
    faults.add_argument("--wrong-sysid", type=_sysid, default=None, metavar="N",
                        help="send from system id N instead")
    faults.add_argument("--unsigned", action="store_true",
                        help="send unsigned frames even with a key file")
    faults.add_argument("--seed", type=int, default=0,
                        help="seed of the fault and survey dice (0)")
    p.set_defaults(func=run)


def _grid(args: argparse.Namespace) -> Any:
    from planner.field import grid_field

    m = re.fullmatch(r"(\d+)x(\d+)", args.grid.strip().lower())
    b = re.fullmatch(r"([0-9.]+)x([0-9.]+)", args.box.strip().lower())
    if not m:
        raise InputError("--grid", "RxC", f"expected rows x columns like 4x4, not {args.grid!r}")
    if not b:
        raise InputError("--box", "LxW", f"expected length x width like 10x2, not {args.box!r}")
    try:
        bl, bw = float(b.group(1)), float(b.group(2))
    except ValueError:
        raise InputError("--box", "LxW", f"not numbers: {args.box!r}") from None
    return grid_field(int(m.group(1)), int(m.group(2)), bl, bw, args.gap)


def run(args: argparse.Namespace) -> int:
    """Run the mock UAV; exit code 0 at the end of ``--duration``."""
    from adapters.mavlink_signing import load_signing_key
    from adapters.mavlink_transport import parse_url
    from planner.field import load_field
    from planner.scenario import load_scenario, resolve
    from sitl_mocks.companion import COMPANION_COMPID, Companion
    from sitl_mocks.uav import MockUav, MockUavConfig

    link = parse_url(args.mavlink)
    if link.scheme != "udpout":
        raise InputError("--mavlink", "", f"the mock UAV sends to udpout:HOST:PORT, not "
                         f"{args.mavlink!r}")
    if args.pause_for < 0:
        raise InputError("--pause-for", "", "must be >= 0")
    field = load_field(args.field) if args.field else _grid(args)
    scenario = resolve(load_scenario(args.scenario), field)
    key = load_signing_key(args.signing_key_file) if args.signing_key_file else None
    compid = args.compid if args.compid is not None else (
        COMPANION_COMPID if args.companion else 1)
    cfg = MockUavConfig(host=link.host, port=link.port, sysid=args.sysid, compid=compid,
                        signing_key=key,
                        altitude_m=args.altitude_m, rows_at_start=args.rows_at_start,
                        time_scale=args.time_scale, duration_s=args.duration,
                        drop_share=args.drop_share, corrupt_share=args.corrupt_share,
                        pause_at_s=args.pause_at, pause_for_s=args.pause_for,
                        wrong_sysid=args.wrong_sysid, unsigned=args.unsigned,
                        survey_speed_mps=args.speed_mps, seed=args.seed,
                        survey=args.survey, survey_jitter_m=args.survey_jitter_m,
                        survey_miss=args.survey_miss, survey_dup=args.survey_dup,
                        survey_false=args.survey_false, survey_rows_per_s=args.survey_rate,
                        survey_repass_s=args.survey_repass_s)
    return (Companion if args.companion else MockUav)(field, scenario, cfg).run()
