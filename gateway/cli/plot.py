"""``fieldgw plot FILE.mcap -o DIR``: the paper-style figures of a recorded mission.

The paths are what the UGVs reported (``/zenoh/in/fieldgw/<field>/ugv/<ugv>/state``), each
starting where that UGV first reported; a UGV that never joined is not drawn. A recording
without UGV states (an offline one) falls back to the planner steps' positions, taken only
while each UGV was active. Exit 2 with one line for a file that is not a usable recording.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adapters.errors import DecodeError
from adapters.mcap_read import Recording, open_recording
from adapters.topics import ZENOH_IN_PREFIX, parse_ugv_key
from gateway.recordings.contents import RecordedStep, field_of, mission_meta
from gateway.recordings.resume import load_steps
from planner.field import Field

__all__ = ["add_parser", "run", "plot_recording", "reported_tracks", "RecordedTracks"]

_OFF_FIELD_M = 1000.0     # reported points this far outside the field are not drawn


def add_parser(sub: Any) -> None:
    p = sub.add_parser("plot", help="figures of a recorded mission",
                       description="Paths (as the UGVs reported them) on the field, H over "
                                   "steps, UGV and obstacle positions over time, from a "
                                   "recording.")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("-o", "--out", default=".", metavar="DIR", help="output folder")
    p.set_defaults(func=run)


@dataclass
class RecordedTracks:
    """What the plot draws for the UGVs."""

    tracks: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    source: str = "states"          # "states" or "steps" (fallback)
    rejected: int = 0               # state samples that did not decode
    off_field: int = 0              # decoded samples far outside the field


def _ugv_names(meta_ugvs: str | None, n: int) -> list[str]:
    names: list[str] = []
    if meta_ugvs:
        try:
            v = json.loads(meta_ugvs)
            names = [str(u) for u in v] if isinstance(v, list) else []
        except (ValueError, RecursionError):
            names = [u.strip() for u in meta_ugvs.split(",") if u.strip()]
    return [names[k] if k < len(names) else f"UGV {k + 1}" for k in range(n)]


def reported_tracks(rec: Recording, f: Field, t0_ns: int,
                    steps: list[RecordedStep] | None = None,
                    ugv_names: list[str] | None = None) -> RecordedTracks:
    """Each UGV's path from its recorded state samples (times s since ``t0_ns``, ENU m).

    Samples are validated as the gateway validates them live
    (:func:`adapters.zenoh_payloads.decode_state`); rejected ones are counted, not drawn.
    Without any state channel, paths come from ``steps``: the position of each UGV at each
    step where it was active (a UGV not yet joined has a placeholder position there).
    """
    from adapters.zenoh_payloads import decode_state

    out = RecordedTracks()
    keys: dict[str, tuple[str, str]] = {}
    for c in rec.channels():
        if not c.topic.startswith(ZENOH_IN_PREFIX):
            continue
        key = c.metadata.get("zenoh_key") or c.topic[len(ZENOH_IN_PREFIX):]
        parsed = parse_ugv_key(key)
        if parsed is not None and parsed[2] == "state":
            keys[c.topic] = (key, parsed[1])
    if not keys:
        out.source = "steps"
        n = max((len(s.record.inputs.positions) for s in steps or []), default=0)
        names = ugv_names if ugv_names and len(ugv_names) >= n else _ugv_names(None, n)
        pts: dict[str, list[tuple[float, int]]] = {}
        for s in steps or []:
            inp = s.record.inputs
            for k, (pos, act) in enumerate(zip(inp.positions, inp.active, strict=True)):
                if act:
                    pts.setdefault(names[k], []).append(((s.t_ns - t0_ns) / 1e9, pos))
        for ugv, seq in pts.items():
            nodes = np.array([p for _t, p in seq], dtype=np.int64)
            out.tracks[ugv] = (np.array([t for t, _p in seq]), f.xy_m[nodes])
        return out
    lo = f.xy_m.min(axis=0) - _OFF_FIELD_M
    hi = f.xy_m.max(axis=0) + _OFF_FIELD_M
    raw: dict[str, tuple[list[float], list[float], list[float]]] = {}
    for topic, t_ns, data in rec.messages(list(keys)):
        key, ugv = keys[topic]
        try:
            st = decode_state(key, data)
        except DecodeError:
            out.rejected += 1
            continue
        t, la, lo_ = raw.setdefault(ugv, ([], [], []))
        t.append((t_ns - t0_ns) / 1e9)
        la.append(st.lat)
        lo_.append(st.lon)
    for ugv, (t, la, lo_) in raw.items():
        east, north = f.frame.to_enu(np.array(la), np.array(lo_))
        xy = np.stack([np.atleast_1d(east), np.atleast_1d(north)], axis=1)
        ok = np.all((xy >= lo) & (xy <= hi), axis=1)
        out.off_field += int((~ok).sum())
        if ok.any():
            out.tracks[ugv] = (np.array(t)[ok], xy[ok])
    return out


def plot_recording(path: Path, out: Path) -> list[Path]:
    """Write ``<stem>.png`` and ``<stem>_time.png`` for a recording; returns the paths.

    Raises
    ------
    RecordingError
        Not an MCAP file; or (``BadRecordError``) a step, the field, the metadata or the
        planner config is unusable: one line naming the channel, the record and the problem.
    """
    from gateway.recordings.plots import plot_tracks, plot_tracks_time

    with open_recording(path, verify=True) as rec:
        steps = load_steps(rec)
        meta = mission_meta(rec)
        f = field_of(rec, path)
        span = rec.time_span()
        t0 = span[0] if span else 0
        n = max((len(s.record.inputs.positions) for s in steps), default=0)
        got = reported_tracks(rec, f, t0, steps, _ugv_names(meta.ugvs, n))
    H = [s.record.H for s in steps if s.record.H is not None]
    obstacles = [((s.t_ns - t0) / 1e9, [(o[0], o[1], o[2]) for o in s.record.inputs.obstacles])
                 for s in steps]
    out.mkdir(parents=True, exist_ok=True)
    stem = path.stem
    a = plot_tracks(f, got.tracks, H, out / f"{stem}.png", f"{stem}: paths and H", obstacles)
    b = plot_tracks_time(f, got.tracks, obstacles, out / f"{stem}_time.png",
                         f"{stem}: over time")
    if got.rejected or got.off_field:
        print(f"{path}: {got.rejected} UGV state samples rejected, {got.off_field} far off the "
              "field: not drawn", file=sys.stderr)
    if got.source == "steps" and got.tracks:
        print(f"{path}: no UGV states recorded: paths from the planner steps", file=sys.stderr)
    return [a, b]


def run(args: argparse.Namespace) -> int:
    for p in plot_recording(Path(args.file), Path(args.out)):
        print(p)
    return 0
