"""``fieldgw replay``: re-run a recorded mission's planner (--check) or re-send it (--live)."""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path
from typing import Any

from gateway.resume import planner_steps
from planner.errors import InputError
from planner.fast import FastPlanner
from planner.field import parse_field
from planner.model import Params


def add_parser(sub: Any) -> None:
    p = sub.add_parser("replay", help="re-run or re-send a recorded mission",
                       description="--check: re-run the planner on the recorded inputs in "
                                   "recorded order and compare its decisions (exit 1 at the "
                                   "first divergence). --live: re-send the recorded MAVLink "
                                   "datagrams with their timing scaled by --rate.")
    p.add_argument("file", metavar="FILE.mcap")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", action="store_true")
    g.add_argument("--live", action="store_true")
    p.add_argument("--rate", type=float, default=1.0, help="--live speed factor (default 1)")
    p.add_argument("--mavlink", default="udpout:127.0.0.1:14550",
                   help="--live: where to send the MAVLink datagrams")
    p.set_defaults(func=run)


def _mission(rec: Any, path: Path) -> tuple[Any, Params]:
    meta = rec.metadata().get("mission", {})
    att = {a.name: a.data for a in rec.attachments()}
    if "field.geojson" not in att:
        raise InputError(str(path), "attachment field.geojson", "missing: not a fieldgw recording")
    origin = tuple(float(x) for x in str(meta.get("origin", "")).split(",")) if meta.get(
        "origin") else None
    f = parse_field(json.loads(att["field.geojson"]), f"{path} (field.geojson)",
                    origin)  # type: ignore[arg-type]
    import tomllib

    cfg = tomllib.loads(att["mission.toml"].decode()) if "mission.toml" in att else {}
    pl = dict(cfg.get("planner", {}))
    pl["mode"] = cfg.get("mission", {}).get("mode", meta.get("mode", "complete"))
    return f, Params.from_mapping(pl, f"{path} (mission.toml)")


def run(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if args.live:
        return _live(path, args.rate, args.mavlink)
    from gateway.mission import StepInputs, run_step

    steps, rec = planner_steps(path)
    f, p = _mission(rec, path)
    planner = FastPlanner(f, p)
    cache: dict[Any, Any] = {}
    t0 = time.perf_counter()
    tty = sys.stderr.isatty()
    for i, (_t, st) in enumerate(steps):
        res, _w = run_step(planner, f, p, StepInputs.from_json(st["inputs"]), cache)
        want_moves = [None if m is None else int(m) for m in st["moves"]]
        if list(res.moves) != want_moves or [d.reason for d in res.decisions] != st["reasons"]:
            print(f"{path}: step {st['step']} differs: recorded moves {want_moves} "
                  f"({st['reasons']}), re-run {list(res.moves)} "
                  f"({[d.reason for d in res.decisions]})")
            return 1
        if tty and i % 20 == 0:
            print(f"\rchecking step {i + 1}/{len(steps)}", end="", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    if tty:
        print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
    span = rec.time_span()
    real = (span[1] - span[0]) / 1e9 if span else 0.0
    speed = f", {real / wall:.0f}x real time" if wall > 0 and real > 0 else ""
    end = "" if rec.end_state.complete else f" (recording ends early: {rec.end_state.describe()})"
    print(f"{path}: {len(steps)} planner steps re-run, all decisions identical ({wall:.2f} s for "
          f"{real:.1f} s of mission{speed}){end}")
    return 0


def _live(path: Path, rate: float, url: str) -> int:
    from adapters.mcap_read import open_recording

    if rate <= 0:
        raise InputError("--rate", "", "must be > 0")
    if not url.startswith("udpout:"):
        raise InputError("--mavlink", "", "replay --live sends to a udpout:HOST:PORT endpoint")
    host, _, port = url[len("udpout:"):].rpartition(":")
    rec = open_recording(path)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n = 0
    t_first = None
    start = time.monotonic()
    for _topic, t_ns, data in rec.messages(["/mavlink/in"]):
        if t_first is None:
            t_first = t_ns
        due = start + (t_ns - t_first) / 1e9 / rate
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        sock.sendto(data, (host, int(port)))
        n += 1
    sock.close()
    print(f"re-sent {n} MAVLink datagrams to {host}:{port} at {rate:g}x")
    return 0
