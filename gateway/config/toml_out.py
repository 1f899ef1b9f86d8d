"""TOML text of plain config values (what :func:`msgspec.to_builtins` gives of the schema).

Only what the schema serialises: strings, booleans, integers, finite floats, lists, tables.
``tomllib`` reads every output back to the same values (a property test holds it).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

__all__ = ["toml_table", "toml_value"]


def toml_table(name: str, vals: Mapping[str, Any]) -> list[str]:
    out = [f"[{name}]"]
    subs = [(k, v) for k, v in vals.items() if isinstance(v, dict)]
    out += [f"{_key(k)} = {toml_value(v)}" for k, v in vals.items() if not isinstance(v, dict)]
    out.append("")
    for k, v in subs:
        out += toml_table(f"{name}.{_key(k)}", v)
    return out


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _key(k: str) -> str:
    # fullmatch: "$" would also match before a trailing newline ("0\n" left bare)
    return k if _BARE_KEY.fullmatch(k) else _string(k)


def _string(s: str) -> str:
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return ("-inf" if v < 0 else "inf") if math.isinf(v) else "nan"
        r = repr(v)
        return r if any(c in r for c in ".en") else r + ".0"
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}")

