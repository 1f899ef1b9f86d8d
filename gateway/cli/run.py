"""``fieldgw run``: the gateway on the field laptop."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from gateway.config import load_config, render_config
from planner.errors import InputError
from planner.field import load_field


def add_parser(sub: Any) -> None:
    p = sub.add_parser("run", help="run the gateway (the mission)",
                       description="Run a mission: MAVLink from the UAV, coverage planning, "
                                   "waypoints to the UGVs over Zenoh, everything recorded to "
                                   "MCAP. Ctrl-C holds the UGVs and closes the recording.")
    p.add_argument("--config", metavar="mission.toml", help="mission config (TOML)")
    p.add_argument("--print-config", action="store_true",
                   help="print the effective config (defaults filled in) and exit")
    p.add_argument("--resume", metavar="FILE.mcap",
                   help="restart a mission from its recording: visited nodes and positions")
    p.add_argument("--foxglove", action="store_true",
                   help="also serve a live Foxglove WebSocket view on 127.0.0.1:8765")
    p.add_argument("--foxglove-port", type=int, default=8765, metavar="PORT",
                   help="port of the Foxglove view (default 8765; 0 picks a free one)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.print_config:
        sys.stdout.write(render_config(cfg))
        return 0
    if cfg.rows_from_uav:            # the field from the UAV's survey (docs/field-file.md)
        code = _surveyed(cfg, args)
        if code is not None:
            return code
    fpath = cfg.path(cfg.field)
    field = load_field(fpath, origin=cfg.origin)
    if cfg.starts:
        bad = [s for s in cfg.starts if s >= field.n_nodes]
        if bad:
            raise InputError(cfg.source, "key mission.starts", f"node {bad[0]} does not exist "
                             f"(the field has {field.n_nodes} nodes)")
    resume = None
    if args.resume:
        from gateway.recordings.resume import resume_state

        resume = resume_state(Path(args.resume), list(cfg.ugvs), field)
    from gateway.runtime.runner import run_gateway

    return run_gateway(cfg, field, fpath.read_text(encoding="utf-8"), resume,
                       args.foxglove_port if args.foxglove else None)


def _surveyed(cfg: Any, args: argparse.Namespace) -> int | None:
    """``mission.rows_from_uav``: survey, then run (the survey helper's part of run).

    With ``--resume`` the recording's surveyed field is used again (no new survey). A field
    file that exists is refined by the rows; ``field = ""`` (or a missing file) surveys from
    the rows alone.
    """
    import logging

    from planner.field import Field

    if args.resume:
        from adapters.mcap_read import open_recording
        from gateway.recordings.contents import field_of
        from gateway.recordings.resume import resume_state
        from gateway.runtime.runner import run_gateway

        with open_recording(Path(args.resume)) as rec:
            field = field_of(rec, args.resume)            # the graph it ended on
            fields = [a for a in rec.attachments() if a.name == "field.geojson"]
        if len(fields) > 1:
            # rebuilt during the mission: node ids changed then; the steps after the last
            # rebuild carry every visited node (by position) in the final graph's ids
            resume = resume_state(Path(args.resume), list(cfg.ugvs), None,
                                  since_ns=fields[-1].log_time_ns, rows_field=field)
        else:
            resume = resume_state(Path(args.resume), list(cfg.ugvs), field)
        import json

        return run_gateway(cfg, field, json.dumps(field.to_geojson()), resume,
                           args.foxglove_port if args.foxglove else None)
    base: Field | None = None
    if cfg.field:
        fpath = cfg.path(cfg.field)
        if fpath.exists():
            base = load_field(fpath, origin=cfg.origin)
        else:
            logging.getLogger("fieldgw.survey").info(
                "mission.field %s does not exist: the field comes from the UAV's rows alone",
                fpath)
    from gateway.runtime.survey_stage import run_surveyed_gateway

    return run_surveyed_gateway(cfg, base, args.foxglove_port if args.foxglove else None)
