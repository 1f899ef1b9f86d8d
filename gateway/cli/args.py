"""Command-line options shared by several commands: the field (``--field FILE`` or
``--grid RxC``) and the ``--zenoh-*`` flags."""

from __future__ import annotations

import argparse
import re
from typing import Any

from planner.errors import FieldError, InputError
from planner.field import DEFAULT_ORIGIN, Field, grid_field, load_field

__all__ = ["add_field_args", "field_from_args", "parse_pair", "parse_origin", "add_zenoh_flags",
           "zenoh_settings_from_args"]


def add_field_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    """Add --field / --grid / --box / --gap / --origin to a parser."""
    g = p.add_mutually_exclusive_group(required=required)
    g.add_argument("--field", metavar="FILE", help="field GeoJSON file")
    g.add_argument("--grid", metavar="RxC", help="synthetic field of R x C boxes, in local metres")
    p.add_argument("--box", metavar="LxW", default="10x2",
                   help="box length x width in metres for --grid (default 10x2)")
    p.add_argument("--gap", metavar="G", type=float, default=1.0,
                   help="gap between boxes in metres for --grid (default 1)")
    p.add_argument("--origin", metavar="LAT,LON", default=None,
                   help="geodetic origin of the local frame (default: the field's centroid; "
                        f"{DEFAULT_ORIGIN[0]},{DEFAULT_ORIGIN[1]} for --grid)")


def parse_pair(text: str, what: str, sep: str = "x", as_int: bool = False) -> tuple[float, float]:
    """'10x2' -> (10.0, 2.0); raises InputError naming the option."""
    m = re.fullmatch(r"\s*([-+0-9.eE]+)\s*" + re.escape(sep) + r"\s*([-+0-9.eE]+)\s*", text)
    if not m:
        raise InputError(what, "", f"expected A{sep}B, got {text!r}")
    try:
        a, b = (int(m.group(1)), int(m.group(2))) if as_int else (float(m.group(1)),
                                                                 float(m.group(2)))
    except ValueError:
        raise InputError(what, "", f"expected numbers, got {text!r}") from None
    return a, b


def parse_origin(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    lat, lon = parse_pair(text, "--origin", sep=",")
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise InputError("--origin", "", f"{text!r} is not a valid LAT,LON")
    return lat, lon


def field_from_args(args: argparse.Namespace) -> Field:
    """The field chosen on the command line."""
    origin = parse_origin(args.origin)
    if getattr(args, "field", None):
        return load_field(args.field, origin=origin)
    if getattr(args, "grid", None):
        r, c = parse_pair(args.grid, "--grid", as_int=True)
        bl, bw = parse_pair(args.box, "--box")
        if r < 1 or c < 1 or r * c > 100_000:
            raise FieldError("--grid", "", f"{args.grid!r}: rows and columns must be >= 1 "
                             "(and at most 100000 boxes)")
        return grid_field(int(r), int(c), bl, bw, args.gap, origin or DEFAULT_ORIGIN)
    raise InputError("field", "", "give --field FILE or --grid RxC")


def add_zenoh_flags(p: argparse.ArgumentParser, lease_ms: int | None = 1000) -> None:
    """The ``--zenoh-*`` flags shared by the mocks and the bridge."""
    g = p.add_argument_group("zenoh")
    g.add_argument("--zenoh-mode", choices=["peer", "client"], default=None,
                   help="peer (default) or client (to a router)")
    g.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--zenoh-listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on (repeatable)")
    g.add_argument("--zenoh-config", metavar="FILE.json5",
                   help="a JSON object of [zenoh] keys (tls, usrpwd, config, ...)")
    if lease_ms is not None:
        g.add_argument("--lease-ms", type=int, default=lease_ms,
                       help=f"transport lease this UGV announces (default {lease_ms} ms): a "
                            "frozen UGV is noticed after about this long")


def zenoh_settings_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The ``[zenoh]`` table the flags describe."""
    from adapters.zenoh_session import settings_from_flags

    return settings_from_flags(args.zenoh_mode, args.zenoh_listen, args.zenoh_connect,
                               args.zenoh_config, getattr(args, "lease_ms", None))
