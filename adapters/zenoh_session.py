"""Zenoh sessions built from the mission config's ``[zenoh]`` table.

The table (TOML, or the same keys in a dict)::

    [zenoh]
    mode = "peer"                        # peer | client | router
    listen = ["tcp/127.0.0.1:7447"]      # endpoints to listen on (default: none)
    connect = []                         # endpoints to connect to
    multicast_scouting = false           # off by default: peers are connected explicitly
    lease_ms = 1000                      # transport/link/tx/lease this session announces
                                         # (default 1000 here; zenoh's own is 10000)
    keep_alive = 4                       # keep-alives per lease
    [zenoh.tls]                          # -> transport/link/tls/*
    root_ca_certificate = "certs/ca.pem"
    listen_certificate = "certs/router.pem"
    listen_private_key = "certs/router-key.pem"
    connect_certificate = "certs/gateway.pem"
    connect_private_key = "certs/gateway-key.pem"
    enable_mtls = true
    [zenoh.usrpwd]                       # -> transport/auth/usrpwd/*
    user = "gateway"
    password = "..."
    dictionary_file = "credentials.txt" # on the side that checks (the router)
    [zenoh.access_control]               # -> access_control (zenoh's own rules/subjects/policies)
    enabled = true
    [zenoh.config]                       # any other zenoh JSON5 key, inserted last (wins)
    "transport/link/tx/queue/congestion_control/drop/wait_before_drop" = 1000

Relative file paths in ``tls`` and ``usrpwd`` are taken from ``base_dir`` (the mission
config's folder). The lease matters for presence: a peer that freezes is noticed after the
lease *it* announced, so UGVs need a short one (1000 ms is noticed in 0.75-1.0 s), and so does
the gateway, whose token the UGVs watch (docs/zenoh.md). Unset, it is :data:`DEFAULT_LEASE_MS`
(1000), not zenoh's 10 s: with that a gateway frozen for 5 s would never be noticed.

The default profile (plain TCP, no authentication) is for loopback and trusted links:
:func:`exposure_warning` says when a table reaches beyond that.
"""

from __future__ import annotations

import ipaddress
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zenoh

from adapters.errors import TransportError
from planner.errors import InputError

__all__ = ["zenoh_config", "open_session", "settings_from_flags", "exposure_warning",
           "endpoint_host", "MODES", "DEFAULT_LEASE_MS"]

MODES = ("peer", "client", "router")
#: The lease a session announces when the table sets none (zenoh's own default is 10000 ms).
DEFAULT_LEASE_MS = 1000
_TLS_KEYS = ("root_ca_certificate", "listen_certificate", "listen_private_key",
             "connect_certificate", "connect_private_key", "enable_mtls",
             "verify_name_on_connect", "close_link_on_expiration")
_TLS_FILES = {"root_ca_certificate", "listen_certificate", "listen_private_key",
              "connect_certificate", "connect_private_key"}
_USRPWD_KEYS = ("user", "password", "dictionary_file")
_TOP_KEYS = {"mode", "listen", "connect", "multicast_scouting", "lease_ms", "keep_alive", "tls",
             "usrpwd", "access_control", "config"}
_ENDPOINT_RE = re.compile(r"^(tcp|tls|udp|quic|ws|unixsock-stream)/\S+$")


def _bad(where: str, problem: str, source: str) -> InputError:
    return InputError(source, f"key zenoh.{where}", problem)


def _insert(cfg: zenoh.Config, key: str, value: Any, source: str, where: str) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as e:
        raise _bad(where, f"zenoh rejects {key} = {json.dumps(value)}: {_first_line(e)}",
                   source) from None


def _endpoints(v: Any, where: str, source: str) -> list[str]:
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
        raise _bad(where, f"must be a list of endpoint strings, not {v!r}", source)
    for e in v:
        if not _ENDPOINT_RE.match(e):
            raise _bad(where, f"{e!r} is not a zenoh endpoint (e.g. tcp/127.0.0.1:7447)", source)
    return list(v)


def _path(v: Any, base_dir: Path | None, where: str, source: str) -> str:
    if not isinstance(v, str) or not v:
        raise _bad(where, f"must be a file path, not {v!r}", source)
    p = Path(v).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    if not p.is_file():
        raise _bad(where, f"file {str(p)!r} does not exist", source)
    return str(p)


def zenoh_config(settings: Mapping[str, Any], base_dir: str | Path | None = None,
                 source: str = "mission config") -> zenoh.Config:
    """Build a :class:`zenoh.Config` from a ``[zenoh]`` table.

    Parameters
    ----------
    settings : mapping
        The table (see the module docstring). Empty gives a peer that listens nowhere,
        connects nowhere and does not scout by multicast.
    base_dir : path, optional
        Folder relative certificate and dictionary paths are taken from.
    source : str
        Name of the config for error messages.

    Returns
    -------
    zenoh.Config

    Raises
    ------
    InputError
        An unknown key, a bad value, a missing certificate file, or a raw key zenoh rejects.

    Examples
    --------
    >>> cfg = zenoh_config({"mode": "client", "connect": ["tcp/127.0.0.1:7447"]})
    >>> cfg.get_json("mode")
    '"client"'
    """
    bd = Path(base_dir) if base_dir is not None else None
    unknown = set(settings) - _TOP_KEYS
    if unknown:
        raise _bad(sorted(unknown)[0], f"unknown key (known: {', '.join(sorted(_TOP_KEYS))})",
                   source)
    mode = settings.get("mode", "peer")
    if mode not in MODES:
        raise _bad("mode", f"must be one of {', '.join(MODES)}, not {mode!r}", source)
    listen = _endpoints(settings.get("listen", []), "listen", source)
    connect = _endpoints(settings.get("connect", []), "connect", source)
    if mode == "router" and not listen:
        raise _bad("listen", "a router needs at least one listen endpoint", source)
    if mode == "client" and not connect:
        raise _bad("connect", "a client needs at least one connect endpoint (the router)",
                   source)
    cfg = zenoh.Config()
    _insert(cfg, "mode", mode, source, "mode")
    # Always set listen explicitly: zenoh's default listens on every interface ([::]).
    _insert(cfg, "listen/endpoints", listen, source, "listen")
    _insert(cfg, "connect/endpoints", connect, source, "connect")
    mcast = settings.get("multicast_scouting", False)
    if not isinstance(mcast, bool):
        raise _bad("multicast_scouting", f"must be true or false, not {mcast!r}", source)
    _insert(cfg, "scouting/multicast/enabled", mcast, source, "multicast_scouting")
    lease = settings.get("lease_ms", DEFAULT_LEASE_MS)
    if lease is None:
        lease = DEFAULT_LEASE_MS
    if isinstance(lease, bool) or not isinstance(lease, int) or lease < 100:
        raise _bad("lease_ms", f"must be a whole number of ms >= 100, not {lease!r}", source)
    _insert(cfg, "transport/link/tx/lease", lease, source, "lease_ms")
    if "keep_alive" in settings:
        ka = settings["keep_alive"]
        if isinstance(ka, bool) or not isinstance(ka, int) or ka < 1:
            raise _bad("keep_alive", f"must be a whole number >= 1, not {ka!r}", source)
        _insert(cfg, "transport/link/tx/keep_alive", ka, source, "keep_alive")
    tls = settings.get("tls", {})
    if not isinstance(tls, Mapping):
        raise _bad("tls", "must be a table", source)
    for k, v in tls.items():
        if k not in _TLS_KEYS:
            raise _bad(f"tls.{k}", f"unknown key (known: {', '.join(_TLS_KEYS)})", source)
        if k in _TLS_FILES:
            v = _path(v, bd, f"tls.{k}", source)
        elif not isinstance(v, bool):
            raise _bad(f"tls.{k}", f"must be true or false, not {v!r}", source)
        _insert(cfg, f"transport/link/tls/{k}", v, source, f"tls.{k}")
    usrpwd = settings.get("usrpwd", {})
    if not isinstance(usrpwd, Mapping):
        raise _bad("usrpwd", "must be a table", source)
    for k, v in usrpwd.items():
        if k not in _USRPWD_KEYS:
            raise _bad(f"usrpwd.{k}", f"unknown key (known: {', '.join(_USRPWD_KEYS)})", source)
        if k == "dictionary_file":
            v = _path(v, bd, "usrpwd.dictionary_file", source)
        elif not isinstance(v, str) or not v:
            raise _bad(f"usrpwd.{k}", "must be a non-empty string", source)
        _insert(cfg, f"transport/auth/usrpwd/{k}", v, source, f"usrpwd.{k}")
    if "access_control" in settings:
        acl = settings["access_control"]
        if not isinstance(acl, Mapping):
            raise _bad("access_control", "must be a table", source)
        _insert(cfg, "access_control", dict(acl), source, "access_control")
    raw = settings.get("config", {})
    if not isinstance(raw, Mapping):
        raise _bad("config", "must be a table of zenoh JSON5 keys", source)
    for k, v in raw.items():
        _insert(cfg, str(k), v, source, f"config.{k}")
    return cfg


def endpoint_host(endpoint: str) -> str | None:
    """The host of a ``proto/host:port[#...]`` endpoint (brackets of IPv6 removed); None
    for a Unix socket.

    Examples
    --------
    >>> endpoint_host("tcp/[::1]:7447"), endpoint_host("tls/192.168.1.10:7447#iface=eth0")
    ('::1', '192.168.1.10')
    """
    proto, _, rest = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    if rest.startswith("["):
        return rest[1:].split("]", 1)[0]
    host, sep, _port = rest.rpartition(":")
    return host if sep else rest


def _is_loopback(host: str | None) -> bool:
    if host is None:          # a Unix socket: this machine only
        return True
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:        # a host name: it resolves who knows where
        return False


_ENABLE = ("enable the secure profile: tls/ endpoints with [zenoh.tls] certificates "
           "(mutual TLS), [zenoh.usrpwd] user/password and [zenoh.access_control] rules "
           "(docs/zenoh-field-setup.md; `fieldgw demo --secure` runs a working example)")


def exposure_warning(settings: Mapping[str, Any]) -> str | None:
    """A warning to log when a ``[zenoh]`` table reaches beyond loopback unprotected, else None.

    Exposed: a listen or connect endpoint whose host is not loopback (``0.0.0.0``, ``[::]``,
    a LAN address, a host name), or multicast scouting on. Protected: every such endpoint
    is ``tls/`` or ``quic/`` with a ``[zenoh.tls]`` table, *and* ``[zenoh.usrpwd]`` holds a
    user and password or a dictionary file. Without both, anyone who reaches the endpoint
    can read every position and waypoint, publish states on any UGV's key, declare a UGV's
    token, and send waypoints to the UGVs.

    Parameters
    ----------
    settings : mapping
        The ``[zenoh]`` table (as for :func:`zenoh_config`).

    Returns
    -------
    str or None

    Examples
    --------
    >>> exposure_warning({"mode": "peer", "listen": ["tcp/127.0.0.1:7447"]}) is None
    True
    >>> print(exposure_warning({"listen": ["tcp/0.0.0.0:7447"]}).split(":")[0])
    zenoh
    """
    def eps(k: str) -> list[str]:
        v = settings.get(k, [])
        v = [v] if isinstance(v, str) else v
        return [e for e in v if isinstance(e, str)] if isinstance(v, list) else []

    exposed = [e for e in eps("listen") + eps("connect") if not _is_loopback(endpoint_host(e))]
    mcast = settings.get("multicast_scouting", False) is True
    if not exposed and not mcast:
        return None
    tls_v, up_v = settings.get("tls"), settings.get("usrpwd")
    tls: Mapping[str, Any] = tls_v if isinstance(tls_v, Mapping) else {}
    up: Mapping[str, Any] = up_v if isinstance(up_v, Mapping) else {}
    tls_ok = bool(tls) and all(e.split("/", 1)[0] in ("tls", "quic") for e in exposed)
    auth_ok = bool(up.get("dictionary_file")) or bool(up.get("user") and up.get("password"))
    if tls_ok and auth_ok:
        return None
    where = []
    if exposed:
        where.append("endpoints " + ", ".join(exposed))
    if mcast:
        where.append("multicast scouting (any peer on the LAN finds this one)")
    missing = " and ".join(m for m, ok in (("TLS", tls_ok), ("authentication", auth_ok))
                           if not ok)
    return (f"zenoh: reachable beyond loopback ({'; '.join(where)}) without {missing}: anyone "
            "on that network can read every UGV's position and waypoint, publish states on "
            "any UGV's key, declare a UGV's liveliness token and send the UGVs waypoints; "
            f"{_ENABLE}")


def settings_from_flags(mode: str | None = None, listen: list[str] | None = None,
                        connect: list[str] | None = None, config_file: str | None = None,
                        lease_ms: int | None = None) -> dict[str, Any]:
    """A ``[zenoh]`` table from command-line flags (``--zenoh-*`` of the mocks and bridge).

    ``config_file`` is a JSON5 file read as a table of the same keys as the mission config's
    ``[zenoh]`` table (parsed as JSON; JSON5 comments ``//`` on their own lines are allowed).
    Flags given override the file's keys.
    """
    s: dict[str, Any] = {}
    if config_file:
        s.update(_read_settings_file(config_file))
    if listen:
        s["listen"] = list(listen)
    if connect:
        s["connect"] = list(connect)
    if mode:
        s["mode"] = mode
    elif "mode" not in s:
        s["mode"] = "peer"
    if lease_ms is not None and "lease_ms" not in s:
        s["lease_ms"] = lease_ms
    if config_file:
        s.setdefault("_base_dir", str(Path(config_file).resolve().parent))
    return s


def _read_settings_file(path: str) -> dict[str, Any]:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(str(p), "", f"cannot read: {e.strerror or e}") from None
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("//")]
    try:
        doc = json.loads("\n".join(lines))
    except json.JSONDecodeError as e:
        raise InputError(str(p), f"line {e.lineno}", f"not JSON: {e.msg}") from None
    if not isinstance(doc, dict):
        raise InputError(str(p), "", "must hold one object of [zenoh] keys")
    return doc


def _first_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return re.sub(r"\s+at /\S+\.rs:\d+\.?", "", msg).strip()


def open_session(settings: Mapping[str, Any], base_dir: str | Path | None = None,
                 source: str = "mission config") -> zenoh.Session:
    """Open a zenoh session from a ``[zenoh]`` table (see :func:`zenoh_config`).

    A ``_base_dir`` key in ``settings`` (as :func:`settings_from_flags` writes) is used when
    ``base_dir`` is not given.

    Raises
    ------
    InputError
        The table is wrong.
    TransportError
        Zenoh could not open the session; one line naming what failed (the endpoint whose
        port is in use, the router that cannot be reached, a TLS or auth refusal).
    """
    s = dict(settings)
    bd = base_dir if base_dir is not None else s.pop("_base_dir", None)
    s.pop("_base_dir", None)
    cfg = zenoh_config(s, bd, source)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        msg = _first_line(e)
        m = re.search(r"bound to (\S+?):\s*\[.*Address already in use", msg)
        if m:
            raise TransportError(f"zenoh: cannot listen on {m.group(1)}: address already in use"
                                 ) from None
        m = re.search(r"Unable to connect to any of \[(.*)\]", msg)
        if m:
            eps = re.findall(r"Single\(([^)]*)\)", m.group(1)) or [m.group(1)]
            raise TransportError(f"zenoh: cannot connect to {', '.join(eps)} (no router there, "
                                 "or TLS / credentials refused)") from None
        raise TransportError(f"zenoh: cannot open session: {msg}") from None
