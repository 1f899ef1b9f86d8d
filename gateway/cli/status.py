"""``fieldgw status``: every field reachable on the Zenoh network, from their status queryables.

One query on ``fieldgw/*/status`` (every gateway's queryable answers with its field's link
health, progress, UGVs and counters: docs/zenoh.md). Several gateways for several fields on
one network (through a router) all answer. Exit 0 if any field answered, 1 if none did.

::

    fieldgw status --connect tcp/192.168.1.10:7447
    fieldgw status --json --timeout 2
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from gateway.cli import UsageError

__all__ = ["add_parser", "run", "query_fields", "format_field"]

_DEFAULT_EP = "tcp/127.0.0.1:7447"


def add_parser(sub: Any) -> None:
    p = sub.add_parser("status", help="list every field reachable on the Zenoh network",
                       description="Ask every gateway's status queryable (fieldgw/*/status) and "
                                   "list each field: link health, progress, UGVs. Exit 0 if "
                                   "any field answered, 1 if none.")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"a router or gateway to connect to (repeatable; default {_DEFAULT_EP})")
    p.add_argument("--mode", choices=["client", "peer"], default="client",
                   help="zenoh mode of this query session (default client)")
    p.add_argument("--zenoh-config", metavar="FILE.json5",
                   help="a JSON object of [zenoh] keys (tls, usrpwd, ...) for a secure router")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S",
                   help="wait this long for the answers (default 2 s)")
    p.add_argument("--field", metavar="ID", help="ask one field only")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: {field id: status answer}")
    p.set_defaults(func=run)


def query_fields(session: Any, timeout_s: float, field_id: str | None = None
                 ) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Ask ``fieldgw/*/status`` (or one field's); returns ``({field: answer}, [problems])``.

    Answers that are not a JSON object, or come from a key that is not a status key, are
    listed as problems, not raised.
    """
    import zenoh

    from adapters.zenoh_payloads import STATUS_WILDCARD, parse_status_key, status_key

    key = status_key(field_id) if field_id else STATUS_WILDCARD
    fields: dict[str, dict[str, Any]] = {}
    problems: list[str] = []
    replies = session.get(key, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is None:
            err = reply.err
            text = err.payload.to_bytes().decode("utf-8", "replace") if err is not None else "?"
            problems.append(f"a gateway answered with an error: {text[:200]}")
            continue
        k = str(reply.ok.key_expr)
        fid = parse_status_key(k)
        if fid is None:
            problems.append(f"answer on {k[:120]!r}, not a fieldgw/<field>/status key")
            continue
        try:
            doc = json.loads(reply.ok.payload.to_bytes())
        except (ValueError, RecursionError) as e:
            problems.append(f"field {fid}: answer is not JSON ({e})")
            continue
        if not isinstance(doc, dict):
            problems.append(f"field {fid}: answer is not a JSON object")
            continue
        fields[fid] = doc
    return dict(sorted(fields.items())), problems


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v) if math.isfinite(v) else None


def _dict(v: Any) -> dict[str, Any]:
    return v if isinstance(v, dict) else {}


def format_field(field_id: str, doc: dict[str, Any]) -> list[str]:
    """Lines for one field's answer (tolerant of missing keys)."""
    prog, links = _dict(doc.get("progress")), _dict(doc.get("links"))
    cov = _num(prog.get("covered_fraction"))
    visited, todo = _num(prog.get("visited")), _num(prog.get("to_visit"))
    head = f"field {field_id}: "
    head += "-" if cov is None else f"{100 * cov:.0f}% covered"
    if visited is not None and todo is not None:
        head += f" ({visited:.0f}/{todo:.0f} nodes)"
    step, h = _num(prog.get("step")), _num(prog.get("H"))
    if step is not None:
        head += f", step {step:.0f}"
    if h is not None:
        head += f", H {h:.3g}"
    uav = links.get("uav", "up" if prog.get("uav_link_up") else None)
    head += f", UAV link {uav if uav is not None else '?'}"
    obstacles = _num(prog.get("obstacles"))
    if obstacles is not None:
        head += f", {obstacles:.0f} machinery tracks"
    lines = [head]
    ugvs, present = _dict(prog.get("ugvs")), _dict(links.get("ugvs"))
    for name in sorted(set(ugvs) | set(present)):
        u = _dict(ugvs.get(name))
        here = u.get("present", present.get(name))
        where = f"node {u.get('node')}" if u.get("node") is not None else "node ?"
        if u.get("target") is not None:
            where += f" -> {u.get('target')}"
        d = _num(u.get("distance_m"))
        extra = f", {d:.1f} m driven" if d is not None else ""
        if u.get("reason"):
            extra += f", {str(u.get('reason'))[:60]}"
        refused = _dict(u.get("refused"))
        if refused:
            extra += f", refused node {', '.join(str(v) for v in list(refused)[:8])}"
        lines.append(f"  {str(name)[:64]}: {'present' if here else 'ABSENT'}, {where}{extra}")
    counters = _dict(doc.get("counters"))
    rej = sum(int(v) for k, v in counters.items()
              if isinstance(v, int) and ("rej_" in k or "rejected" in k))
    if counters:
        lines.append(f"  inputs rejected: {rej}")
    return lines


def run(args: argparse.Namespace) -> int:
    from adapters.errors import EncodeError, TransportError
    from adapters.zenoh_payloads import check_id
    from adapters.zenoh_session import open_session, settings_from_flags

    if not (math.isfinite(args.timeout) and 0 < args.timeout <= 600):
        raise UsageError(f"--timeout {args.timeout}: must be > 0 and <= 600 s")
    if args.field:
        try:
            check_id(args.field, "--field")
        except EncodeError as e:
            raise UsageError(str(e)) from None
    connect = args.connect or ([] if args.zenoh_config else [_DEFAULT_EP])
    settings = settings_from_flags(args.mode, [], connect, args.zenoh_config)
    settings["mode"] = args.mode
    try:
        session = open_session(settings, source=args.zenoh_config or "--connect flags")
    except TransportError as e:
        print(f"fieldgw: error: {e}", file=sys.stderr)
        return 1
    try:
        fields, problems = query_fields(session, args.timeout, args.field)
    finally:
        session.close()
    if args.json:
        print(json.dumps(fields, sort_keys=True))
    else:
        for fid, doc in fields.items():
            print("\n".join(format_field(fid, doc)))
        if not fields:
            print(f"no field answered within {args.timeout:g} s on "
                  f"{', '.join(settings.get('connect', [])) or 'the network'}")
    for p in problems:
        print(f"fieldgw status: {p}", file=sys.stderr)
    return 0 if fields else 1
