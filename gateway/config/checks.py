"""Checks of the config's values that a type and two bounds cannot say.

Host names and ports of the MAVLink URL and of the Zenoh endpoints, serial devices, the free-form
zenoh tables, and the whole ``[zenoh]`` table as zenoh reads it. Nothing here opens a socket,
looks a name up or writes a file. Each check raises through ``bad(key, problem)``, which the
caller turns into the one :class:`~planner.errors.InputError` line.
"""

from __future__ import annotations

import ipaddress
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
from msgspec import UNSET

from gateway.config.schema import ZenohSection, show_value
from planner.errors import InputError

__all__ = ["Bad", "host_ok", "check_mavlink_url", "check_endpoint", "check_raw", "check_zenoh"]

#: ``bad(key, problem)``: the error to raise for a key.
Bad = Callable[[str, str], InputError]

MAX_RAW_DEPTH = 16             # nesting of the free-form zenoh tables
MAX_RAW_ITEMS = 1000           # values in the free-form zenoh tables
_I64 = 2 ** 63


_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def host_ok(host: str) -> bool:
    """Whether ``host`` is an IPv4 address, a bracketed IPv6 address (``[fe80::1%eth0]``) or
    an RFC 1123 host name. Nothing is looked up.

    Examples
    --------
    >>> host_ok("127.0.0.1"), host_ok("[::1]"), host_ok("router.local"), host_ok("999.1.1.1")
    (True, True, True, False)
    """
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        try:
            return isinstance(ipaddress.ip_address(host.split("%")[0]), ipaddress.IPv6Address)
        except ValueError:
            return False
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", host):
        return False            # looks like an IPv4 address but is not one (999.1.1.1)
    if len(host) > 253:
        return False
    return all(_HOST_LABEL.match(lbl) for lbl in host.rstrip(".").split("."))


def _host_port(text: str) -> tuple[str, str] | None:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        return None
    if ":" in host and not host.startswith("["):
        return None             # IPv6 needs brackets: [::1]:7447
    return host, port


def check_mavlink_url(url: str, bad: Bad, check_files: bool = True) -> None:
    """Check a MAVLink URL as :func:`adapters.mavlink_transport.parse_url` reads it, plus its
    host, its port (1..65535; 0 too where it listens) and its baud rate.

    Parameters
    ----------
    url : str
        ``udpin:HOST:PORT``, ``udpout:...``, ``tcp:...``, ``tcpin:...``, ``serial:DEV:BAUD``.
    bad : callable
        ``bad(key, problem)`` gives the error to raise.
    check_files : bool
        Also check that a serial device (``/dev/...``) exists.
    """
    from adapters.errors import TransportError
    from adapters.mavlink_transport import parse_url

    key = "mavlink.url"
    u = url.strip()
    try:
        lu = parse_url(u)
    except TransportError as e:
        raise bad(key, str(e)) from None
    if lu.scheme == "serial":
        if not 50 <= lu.baud <= 20_000_000:
            raise bad(key, f"{url!r}: baud rate {lu.baud} is not 50..20000000")
        if check_files and lu.device.startswith("/") and not Path(lu.device).exists():
            raise bad(key, f"{url!r}: no serial device {lu.device} (is the radio plugged in?)")
        return
    hp = _host_port(u.partition(":")[2])
    if hp is None or not host_ok(hp[0]):
        raise bad(key, f"{url!r}: the host is not an IP address or host name (IPv6 in "
                  "brackets: udpin:[::1]:14550)")
    listening = lu.scheme in ("udpin", "tcpin")
    lo = 0 if listening else 1
    if not lo <= lu.port <= 65535:
        raise bad(key, f"{url!r}: port must be {lo}..65535"
                  + (" (0: any free port)" if listening else ""))


_ZENOH_IP_PROTOS = ("tcp", "tls", "udp", "quic", "ws")
_ZENOH_PROTOS = (*_ZENOH_IP_PROTOS, "unixsock-stream")


def check_endpoint(ep: str, listening: bool) -> str | None:
    """What is wrong with a zenoh endpoint (``tcp/HOST:PORT[?meta][#config]``), or None.

    Listen endpoints may use port 0 (any free port), connect endpoints may not.

    Examples
    --------
    >>> check_endpoint("tcp/[::1]:7447", listening=False) is None
    True
    >>> check_endpoint("tcp/127.0.0.1:0", listening=False)
    "'tcp/127.0.0.1:0': port must be 1..65535"
    """
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in _ZENOH_PROTOS:
        return (f"{ep!r} is not a zenoh endpoint: it starts with one of "
                f"{', '.join(p + '/' for p in _ZENOH_PROTOS)} (e.g. tcp/127.0.0.1:7447)")
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    if proto == "unixsock-stream":
        return None if addr else f"{ep!r}: no socket path"
    hp = _host_port(addr)
    if hp is None or not host_ok(hp[0]):
        return f"{ep!r}: expected {proto}/HOST:PORT (IPv6 in brackets: {proto}/[::1]:7447)"
    lo = 0 if listening else 1
    if not hp[1].isdigit() or not lo <= int(hp[1]) <= 65535:
        return f"{ep!r}: port must be {lo}..65535" + (" (0: any free port)" if listening else "")
    return None


def check_raw(v: Any, key: str, bad: Bad, depth: int = 0, count: list[int] | None = None
              ) -> None:
    """Free-form zenoh values must be JSON: no dates, no NaN, 64-bit integers, bounded."""
    count = count if count is not None else [0]
    count[0] += 1
    if count[0] > MAX_RAW_ITEMS:
        raise bad(key, f"more than {MAX_RAW_ITEMS} values")
    if depth > MAX_RAW_DEPTH:
        raise bad(key, f"nested deeper than {MAX_RAW_DEPTH}")
    if isinstance(v, bool | str):
        return
    if isinstance(v, int):
        if not -_I64 <= v < _I64:
            raise bad(key, f"{v} does not fit in 64 bits")
        return
    if isinstance(v, float):
        if not math.isfinite(v):
            raise bad(key, f"must be finite, not {v!r}")
        return
    if isinstance(v, list):
        for i, x in enumerate(v):
            check_raw(x, f"{key}[{i}]", bad, depth + 1, count)
        return
    if isinstance(v, dict):
        for k, x in v.items():
            check_raw(x, f"{key}.{k}", bad, depth + 1, count)
        return
    raise bad(key, f"must be a string, number, boolean, list or table, not {show_value(v)}")


def check_zenoh(z: ZenohSection, base_dir: Path, source: str, check_files: bool,
                bad: Bad) -> None:
    """Check the ``[zenoh]`` table: every endpoint, the free-form tables, and (with
    ``check_files``) the table as zenoh reads it, by building a ``zenoh.Config`` with
    :func:`adapters.zenoh_session.zenoh_config` (mode rules, TLS and credential files,
    access control, raw keys) without opening a session.
    """
    for name, eps in (("listen", z.listen), ("connect", z.connect)):
        for i, ep in enumerate(eps):
            problem = check_endpoint(ep, name == "listen")
            if problem:
                raise bad(f"zenoh.{name}[{i}]", problem)
    if z.access_control is not UNSET:
        check_raw(z.access_control, "zenoh.access_control", bad)
    check_raw(z.config, "zenoh.config", bad)
    if not check_files:
        return
    from adapters.zenoh_session import zenoh_config

    # Builds the zenoh.Config (mode rules, file paths, credentials, access control, raw keys
    # as zenoh itself reads them) without opening a session.
    try:
        zenoh_config(_zenoh_settings(z), base_dir, source)
    except InputError as e:
        raise InputError(e.source, e.where, _tidy_zenoh(e.problem)) from None


def _tidy_zenoh(problem: str) -> str:
    """zenoh's JSON5 errors without their Rust debug wrapping."""
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', problem) or re.search(
        r'Str\("((?:[^"\\]|\\.)*)"\)', problem)
    if m is None:
        return problem
    head = problem.split(": Json5Err", 1)[0].split(": Str(", 1)[0]
    try:
        msg = json.loads(f'"{m.group(1)}"')     # Rust's debug escapes are JSON's, mostly
    except ValueError:
        msg = m.group(1)
    return f"{head}: {msg}"


def _zenoh_settings(z: ZenohSection) -> dict[str, Any]:
    return msgspec.to_builtins(z)

