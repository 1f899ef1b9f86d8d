"""``fieldgw replay``: re-run a recorded mission's planner (--check) or re-send it (--live)."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gateway.recordings.resume import planner_steps
from planner.errors import InputError
from planner.fast import FastPlanner
from planner.field import parse_field
from planner.model import Params
from planner.weights import MudCache


def add_parser(sub: Any) -> None:
    from gateway.cli.args import add_zenoh_flags

    p = sub.add_parser("replay", help="re-run or re-send a recorded mission",
                       description="--check: re-run the planner on the recorded inputs in "
                                   "recorded order and compare its decisions (exit 1 at the "
                                   "first divergence). --live: re-send, in one time-ordered "
                                   "stream, the recorded MAVLink datagrams to a UDP endpoint "
                                   "and the recorded UGV states (and liveliness tokens) to "
                                   "Zenoh, with their timing scaled by --rate.")
    p.add_argument("file", metavar="FILE.mcap")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", action="store_true")
    g.add_argument("--live", action="store_true")
    p.add_argument("--rate", type=float, default=1.0, help="--live speed factor (default 1)")
    p.add_argument("--mavlink", default="udpout:127.0.0.1:14550",
                   help="--live: where to send the MAVLink datagrams (udpout:HOST:PORT, "
                        "default udpout:127.0.0.1:14550)")
    p.add_argument("--no-zenoh", action="store_true",
                   help="--live: re-send the MAVLink datagrams only")
    p.add_argument("--wait-s", type=float, default=5.0,
                   help="--live: wait up to this long for a Zenoh subscriber of the UGV "
                        "states before starting (default 5 s; 0: do not wait)")
    add_zenoh_flags(p)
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

    from gateway.config import params_from_recording

    cfg = tomllib.loads(att["mission.toml"].decode()) if "mission.toml" in att else {}
    return f, params_from_recording(cfg, f"{path} (mission.toml)",
                                    str(meta.get("mode", "complete")))


def run(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if args.live:
        return _live(path, args)
    from gateway.core.mission import StepInputs, run_step

    steps, rec = planner_steps(path)
    f, p = _mission(rec, path)
    planner = FastPlanner(f, p)
    cache = MudCache(f, p)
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


# ------------------------------------------------------------------------------------------
# --live: re-send the recorded MAVLink datagrams and UGV states, one time-ordered stream

_ZENOH_IN = "/zenoh/in/"
_DEFAULT_ZENOH_CONNECT = "tcp/127.0.0.1:7447"     # the gateway's default listen endpoint
_PROGRESS_TTY_S = 0.25
_PROGRESS_LOG_S = 10.0
_LINGER_S = 0.3                                    # let zenoh's queues drain before closing


@dataclass(frozen=True)
class LiveTarget:
    """What a live replay sends where (validated flags).

    Attributes
    ----------
    rate : float
        Speed factor: recorded gaps are divided by it.
    host, port : str, int
        The UDP endpoint of the MAVLink datagrams.
    zenoh : dict or None
        The ``[zenoh]`` table of the session the states go out on; None: no Zenoh.
    wait_s : float
        How long to wait for a subscriber of the UGV states before starting.
    """

    rate: float
    host: str
    port: int
    zenoh: dict[str, Any] | None
    wait_s: float


@dataclass
class LiveStats:
    """What a live replay did."""

    datagrams: int = 0
    states: int = 0
    alive_changes: int = 0
    send_errors: int = 0
    skipped: int = 0
    max_late_s: float = 0.0
    wall_s: float = 0.0
    span_s: float = 0.0
    waited_s: float = 0.0
    subscribers_matched: bool = True
    notes: list[str] = field(default_factory=list)


def parse_udpout(url: str) -> tuple[str, int]:
    """``udpout:HOST:PORT`` to ``(host, port)``.

    Raises
    ------
    InputError
        Not a ``udpout:`` URL, or a bad port.
    """
    if not url.startswith("udpout:"):
        raise InputError("--mavlink", url, "replay --live sends to a udpout:HOST:PORT endpoint")
    host, sep, port = url[len("udpout:"):].rpartition(":")
    host = host.strip("[]")
    if not sep or not host:
        raise InputError("--mavlink", url, "expected udpout:HOST:PORT")
    try:
        n = int(port)
    except ValueError:
        raise InputError("--mavlink", url, f"port {port!r} is not a number") from None
    if not 0 < n < 65536:
        raise InputError("--mavlink", url, f"port {n} out of range 1-65535")
    return host, n


def live_target(args: argparse.Namespace) -> LiveTarget:
    """Validate the ``--live`` flags (before anything is opened).

    Raises
    ------
    InputError
        A bad ``--rate``, ``--mavlink``, ``--wait-s`` or ``--zenoh-*`` flag.
    """
    from adapters.zenoh_session import zenoh_config
    from gateway.cli.args import zenoh_settings_from_args

    rate = float(args.rate)
    if not (math.isfinite(rate) and rate > 0):
        raise InputError("--rate", str(args.rate), "must be a number > 0")
    wait_s = float(args.wait_s)
    if not (math.isfinite(wait_s) and wait_s >= 0):
        raise InputError("--wait-s", str(args.wait_s), "must be a number >= 0")
    host, port = parse_udpout(args.mavlink)
    zenoh_settings: dict[str, Any] | None = None
    if not args.no_zenoh:
        if not (args.zenoh_connect or args.zenoh_listen or args.zenoh_config):
            args.zenoh_connect = [_DEFAULT_ZENOH_CONNECT]
        zenoh_settings = zenoh_settings_from_args(args)
        check = {k: v for k, v in zenoh_settings.items() if k != "_base_dir"}
        zenoh_config(check, zenoh_settings.get("_base_dir"), "--zenoh-* flags")  # validate now
    return LiveTarget(rate, host, port, zenoh_settings, wait_s)


def _zenoh_key(topic: str, meta: dict[str, str]) -> str:
    return meta.get("zenoh_key") or topic[len(_ZENOH_IN):]


def _plan_topics(rec: Any) -> tuple[dict[str, str], dict[str, str]]:
    """The recorded UGV ``state`` and ``alive`` topics: ``{topic: zenoh key}`` each."""
    from adapters.zenoh_payloads import parse_ugv_key

    states: dict[str, str] = {}
    alive: dict[str, str] = {}
    for ch in rec.channels():
        if not ch.topic.startswith(_ZENOH_IN):
            continue
        key = _zenoh_key(ch.topic, ch.metadata)
        parsed = parse_ugv_key(key)
        if parsed is None:
            continue
        if parsed[2] == "state":
            states[ch.topic] = key
        elif parsed[2] == "alive":
            alive[ch.topic] = key
    return states, alive


def _alive_of(payload: bytes) -> bool | None:
    try:
        doc = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return None
    v = doc.get("alive") if isinstance(doc, dict) else None
    return v if isinstance(v, bool) else None


class _Progress:
    """``re-sent i/N`` on stderr: redrawn in place on a terminal, a line every 10 s otherwise."""

    def __init__(self, total: int, span_s: float, rate: float) -> None:
        self.total = total
        self.span_s = span_s
        self.rate = rate
        self.tty = sys.stderr.isatty()
        self._next = time.monotonic() + (_PROGRESS_TTY_S if self.tty else _PROGRESS_LOG_S)
        self.shown = False

    def tick(self, done: int, rec_s: float) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + (_PROGRESS_TTY_S if self.tty else _PROGRESS_LOG_S)
        pct = 100.0 * done / self.total if self.total else 100.0
        text = (f"replay: {done}/{self.total} messages ({pct:.0f}%), {rec_s:.1f}/"
                f"{self.span_s:.1f} s of mission at {self.rate:g}x")
        if self.tty:
            print("\r" + text, end="", file=sys.stderr, flush=True)
            self.shown = True
        else:
            print(text, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.shown:
            print("\r" + " " * 78 + "\r", end="", file=sys.stderr, flush=True)


def _wait_matching(pubs: list[Any], session: Any, wait_s: float) -> bool:
    """Wait until every state publisher has a subscriber (or, with no state publisher, until
    the session has a peer or router); False on timeout."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            if pubs:
                ok = all(p.matching_status for p in pubs)
            else:
                info = session.info
                ok = bool(list(info.peers_zid()) or list(info.routers_zid()))
        except Exception:  # noqa: BLE001 - an unstable zenoh API must not stop a replay
            return False
        if ok:
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def live_replay(path: Path, target: LiveTarget) -> LiveStats:
    """Re-send a recording's MAVLink datagrams (UDP) and UGV states (Zenoh) with their
    recorded timing divided by ``target.rate``.

    One pass over :meth:`~adapters.mcap_read.Recording.messages` (log-time order across
    topics): ``/mavlink/in`` payloads go to ``target.host:port`` as datagrams, byte for byte;
    ``/zenoh/in/fieldgw/<field>/ugv/<ugv>/state`` payloads are put, exactly as recorded, on
    their key; ``.../alive`` records (``{"t_ns":..,"alive":true|false}``) declare or
    undeclare a liveliness token on their key. A message falling behind schedule goes at
    once (no catching up by skipping). Only the intact part of a cut recording is sent.

    Raises
    ------
    RecordingError
        The file cannot be opened as MCAP.
    TransportError
        The Zenoh session cannot be opened.
    """
    from adapters.mcap_read import open_recording
    from adapters.zenoh_session import open_session

    stats = LiveStats()
    rec = open_recording(path)
    session: Any = None
    tokens: dict[str, Any] = {}
    sock: socket.socket | None = None
    progress: _Progress | None = None
    try:
        states, alive = _plan_topics(rec)
        counts = rec.counts()
        span = rec.time_span()
        stats.span_s = (span[1] - span[0]) / 1e9 if span else 0.0
        use_zenoh = target.zenoh is not None and bool(states or alive)
        if not use_zenoh:
            if states or alive:
                stats.notes.append("UGV states not re-sent (--no-zenoh)")
            states, alive = {}, {}
        topics = ["/mavlink/in", *states, *alive]
        total = sum(counts.get(t, 0) for t in topics)
        pubs: dict[str, Any] = {}
        if use_zenoh:
            import zenoh

            assert target.zenoh is not None
            session = open_session(target.zenoh, source="--zenoh-* flags")
            for topic, key in list(states.items()):
                try:
                    pubs[topic] = session.declare_publisher(
                        key, encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK, express=True)
                except zenoh.ZError as e:
                    stats.notes.append(f"{key}: not a usable key expression ({e}); skipped")
                    del states[topic]
            if target.wait_s > 0:
                t0 = time.monotonic()
                stats.subscribers_matched = _wait_matching(list(pubs.values()), session,
                                                           target.wait_s)
                stats.waited_s = time.monotonic() - t0
                if not stats.subscribers_matched:
                    stats.notes.append(f"no subscriber of the UGV states after {target.wait_s:g}"
                                       " s: states sent anyway")
        sock = socket.socket(socket.AF_INET6 if ":" in target.host else socket.AF_INET,
                             socket.SOCK_DGRAM)
        try:
            addr = socket.getaddrinfo(target.host, target.port, sock.family,
                                      socket.SOCK_DGRAM)[0][4]
        except socket.gaierror as e:
            raise InputError("--mavlink", f"udpout:{target.host}:{target.port}",
                             f"cannot resolve {target.host!r}: {e.strerror}") from None
        progress = _Progress(total, stats.span_s, target.rate)
        t_first: int | None = None
        start = 0.0
        for done, (topic, t_ns, data) in enumerate(rec.messages(topics), start=1):
            if t_first is None:
                t_first, start = t_ns, time.monotonic()
            due = start + (t_ns - t_first) / 1e9 / target.rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                stats.max_late_s = max(stats.max_late_s, -delay)
            if topic == "/mavlink/in":
                try:
                    sock.sendto(data, addr)
                    stats.datagrams += 1
                except OSError:
                    stats.send_errors += 1
            elif topic in pubs:
                try:
                    pubs[topic].put(data)
                    stats.states += 1
                except Exception:  # noqa: BLE001 - zenoh.ZError; a closed session ends below
                    stats.send_errors += 1
            elif topic in alive:
                up = _alive_of(data)
                key = alive[topic]
                if up is None:
                    stats.skipped += 1
                elif up and key not in tokens:
                    try:
                        tokens[key] = session.liveliness().declare_token(key)
                        stats.alive_changes += 1
                    except Exception:  # noqa: BLE001
                        stats.send_errors += 1
                elif not up and key in tokens:
                    with contextlib.suppress(Exception):
                        tokens.pop(key).undeclare()
                    stats.alive_changes += 1
            progress.tick(done, (t_ns - t_first) / 1e9)
        stats.wall_s = time.monotonic() - start if t_first is not None else 0.0
        if session is not None:
            time.sleep(_LINGER_S)
    finally:
        if progress is not None:
            progress.close()
        for tok in tokens.values():
            with contextlib.suppress(Exception):
                tok.undeclare()
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
        if sock is not None:
            sock.close()
        end = rec.end_state
        rec.close()
    if not end.complete:
        stats.notes.append(f"recording ends early: {end.describe()}")
    return stats


def _live(path: Path, args: argparse.Namespace) -> int:
    target = live_target(args)
    st = live_replay(path, target)
    zen = (f", {st.states} UGV states and {st.alive_changes} liveliness changes to Zenoh"
           if target.zenoh is not None else "")
    late = f", at most {st.max_late_s * 1e3:.0f} ms late" if st.max_late_s >= 0.001 else ""
    errs = f", {st.send_errors} send errors" if st.send_errors else ""
    print(f"{path}: re-sent {st.datagrams} MAVLink datagrams to {target.host}:{target.port}"
          f"{zen} at {target.rate:g}x ({st.span_s:.1f} s of mission in {st.wall_s:.1f} s"
          f"{late}{errs})")
    for note in st.notes:
        print(f"{path}: {note}", file=sys.stderr)
    return 0
