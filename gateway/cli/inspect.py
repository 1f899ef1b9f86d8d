"""``fieldgw inspect FILE.mcap``: channels, counts, time span, mission summary, where it ends.

Exit 0 for any MCAP file (complete, truncated or corrupt: the intact part is described), 2 with
one line for a file that does not exist or is not MCAP at all. ``--ros2-out OUT.mcap`` also
copies the ROS 2 channels into a new file of profile ``ros2`` (:func:`adapters.ros2_record.
export_ros2`), which ``ros2 bag`` and rosbags' reader open; the mission's own file mixes them
with the gateway's JSON channels, which they refuse.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from typing import Any

from adapters.errors import RecordingError
from adapters.mcap_read import Recording, open_recording

__all__ = ["add_parser", "run", "mission_summary", "describe"]


def add_parser(subparsers: Any) -> None:
    """Add the ``inspect`` sub-command."""
    p = subparsers.add_parser(
        "inspect", help="describe a recording (channels, counts, time span, mission)",
        description="Describe an MCAP recording: channels, message counts, time span, the "
                    "mission summary, and for a truncated or corrupt file where its intact part "
                    "ends. Never modifies the file.")
    p.add_argument("file", metavar="FILE.mcap", help="the recording")
    p.add_argument("--json", action="store_true", help="machine-readable output (one object)")
    p.add_argument("--no-verify", dest="verify", action="store_false",
                   help="trust an intact summary without CRC-checking every chunk")
    p.add_argument("--ros2-out", metavar="OUT.mcap", default=None,
                   help="also write the recording's ROS 2 channels (ros2msg/cdr) to OUT.mcap, a "
                        "new file of profile ros2 that ros2 bag and rosbags read")
    p.set_defaults(func=run)


def _parse_list(text: str) -> list[str]:
    try:
        value = json.loads(text)
    except (ValueError, RecursionError):
        return [s.strip() for s in text.split(",") if s.strip()]
    return [str(v) for v in value] if isinstance(value, list) else [str(value)]


def _parse_config(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
        return value if isinstance(value, dict) else {}
    except (ValueError, RecursionError):
        pass
    try:
        return tomllib.loads(text)
    except (tomllib.TOMLDecodeError, RecursionError):
        return {}


def _int_or_none(text: str) -> int | None:
    return int(text) if text.isascii() and text.isdigit() and len(text) <= 20 else None


def _short(value: Any, n: int = 200) -> str | None:
    return None if value is None else str(value)[:n]


def mission_summary(meta: dict[str, str]) -> dict[str, Any]:
    """Field id, UGVs and mode from the ``mission`` metadata: its own keys ``field_id``,
    ``ugvs``, ``mode`` first, else the ``[mission]`` table of its ``config`` (TOML or JSON)."""
    cfg = _parse_config(meta.get("config", ""))
    mission = cfg.get("mission", {}) if isinstance(cfg.get("mission"), dict) else {}
    field_id = meta.get("field_id") or mission.get("field_id")
    ugvs: Any = meta.get("ugvs")
    ugv_list = _parse_list(ugvs) if isinstance(ugvs, str) else mission.get("ugvs")
    mode = meta.get("mode") or mission.get("mode")
    if ugv_list is not None and not isinstance(ugv_list, list):
        ugv_list = [ugv_list]
    return {
        "field_id": _short(field_id),
        "ugvs": None if ugv_list is None else [str(u)[:200] for u in ugv_list[:1000]],
        "mode": _short(mode),
        "fieldgw_version": _short(meta.get("fieldgw_version")),
        "start_t_ns": _int_or_none(meta.get("start_t_ns", "")),
    }


def describe(rec: Recording) -> dict[str, Any]:
    """Everything ``inspect`` prints, as one JSON-able dict."""
    end = rec.end_state
    meta = rec.metadata()
    counts = rec.counts()
    span = rec.time_span()
    channels = []
    seen: set[str] = set()
    for c in rec.channels():
        if c.topic in seen:
            continue
        seen.add(c.topic)
        channels.append({"topic": c.topic, "message_encoding": c.message_encoding,
                         "schema": c.schema_name, "count": counts.get(c.topic, 0)})
    return {
        "file": str(rec.path),
        "complete": end.complete,
        "file_bytes": end.file_bytes,
        "intact_bytes": end.intact_bytes,
        "last_log_time_ns": end.last_log_time_ns,
        "error": end.error,
        "start_ns": span[0] if span else None,
        "end_ns": span[1] if span else None,
        "duration_s": (span[1] - span[0]) / 1e9 if span else 0.0,
        "messages": sum(counts.values()),
        "channels": channels,
        "mission": mission_summary(meta["mission"]) if "mission" in meta else None,
        "resumed_from": _short(meta.get("resumed_from", {}).get("path"), 4096),
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)}
                        for a in rec.attachments()],
    }


def _iso(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    sec, ns = divmod(t_ns, 1_000_000_000)
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(sec)) + f".{ns // 1_000_000:03d}Z"


def _print_text(d: dict[str, Any]) -> None:
    out = sys.stdout
    print(f"file:       {d['file']} ({d['file_bytes']} bytes)", file=out)
    if d["complete"]:
        print("status:     complete", file=out)
    else:
        print(f"status:     INCOMPLETE: intact up to byte {d['intact_bytes']} of "
              f"{d['file_bytes']}, last good log time {_iso(d['last_log_time_ns'])}", file=out)
        print(f"            {d['error']}", file=out)
    print(f"time span:  {_iso(d['start_ns'])} .. {_iso(d['end_ns'])} "
          f"({d['duration_s']:.3f} s)", file=out)
    m = d["mission"]
    if m:
        ugvs = ", ".join(m["ugvs"]) if m["ugvs"] else "?"
        print(f"mission:    field {m['field_id'] or '?'}, UGVs {ugvs}, mode {m['mode'] or '?'}"
              f" (fieldgw {m['fieldgw_version'] or '?'})", file=out)
    else:
        print("mission:    (no mission metadata)", file=out)
    if d["resumed_from"]:
        print(f"resumed:    from {d['resumed_from']}", file=out)
    print(f"messages:   {d['messages']}", file=out)
    width = max((len(c["topic"]) for c in d["channels"]), default=5)
    print(f"  {'topic':<{width}}  {'count':>9}  encoding  schema", file=out)
    for c in d["channels"]:
        print(f"  {c['topic']:<{width}}  {c['count']:>9}  {c['message_encoding']:<8}  "
              f"{c['schema'] or '-'}", file=out)
    for a in d["attachments"]:
        print(f"attachment: {a['name']} ({a['media_type']}, {a['bytes']} bytes)", file=out)
    if d.get("ros2_out", {}).get("messages"):
        r = d["ros2_out"]
        print(f"ROS 2 channels written to {r['file']}: " + ", ".join(
            f"{t} {n}" for t, n in sorted(r["messages"].items())), file=out)


def run(args: argparse.Namespace) -> int:
    """Describe ``args.file``; 0 for any MCAP file, 2 (one line on stderr) otherwise."""
    try:
        rec = open_recording(args.file, verify=args.verify)
    except RecordingError as e:
        print(f"fieldgw: error: {e}", file=sys.stderr)
        return 2
    with rec:
        d = describe(rec)
        if args.ros2_out:
            from adapters.ros2_record import export_ros2

            try:
                counts = export_ros2(rec.channels(), rec.messages, args.ros2_out, str(args.file))
            except RecordingError as e:
                print(f"fieldgw: error: {e}", file=sys.stderr)
                return 2
            d["ros2_out"] = {"file": args.ros2_out, "messages": counts}
            if not counts:
                print(f"fieldgw: {args.file}: no ROS 2 channels: {args.ros2_out} not written",
                      file=sys.stderr)
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        _print_text(d)
    return 0
