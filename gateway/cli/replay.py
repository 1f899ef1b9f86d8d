"""``fieldgw replay``: re-run a recorded mission through the gateway's core (--check) or
re-send it (--live)."""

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
from planner.weights import MudCache

#: keys added since the first recordings, with the value that reproduces what a gateway
#: without them did (a recording holds its whole config, every key written out): a
#: recording from before the stand-off holds held its UGVs on the node
_BEFORE_KEYS = {"gateway": {"hold_standoff_m": 0.0}}


def as_recorded(doc: dict[str, Any]) -> dict[str, Any]:
    """The recorded mission config, with the keys it predates set as its gateway ran
    (:data:`_BEFORE_KEYS`), so that ``replay --check`` re-runs what was recorded."""
    for sec, keys in _BEFORE_KEYS.items():
        table = doc.get(sec)
        if isinstance(table, dict):
            for k, v in keys.items():
                table.setdefault(k, v)
    return doc


def add_parser(sub: Any) -> None:
    from gateway.cli.args import add_zenoh_flags

    p = sub.add_parser("replay", help="re-run or re-send a recorded mission",
                       description="--check: feed the recorded inputs (MAVLink datagrams, UGV "
                                   "states and presence, timer ticks, plan completions, route "
                                   "plans) through the same mission core with the recorded "
                                   "clock, solve every plan job again, take the route plans "
                                   "(OR-tools, not reproducible) from the recording after "
                                   "checking each against the field and the replayed request, "
                                   "and compare every waypoint and every planner step "
                                   "(exit 1 at the first divergence, naming the message and "
                                   "the field; --planner-only: re-run the planner steps "
                                   "alone). --live: re-send, in one time-ordered "
                                   "stream, the recorded MAVLink datagrams to a UDP endpoint "
                                   "and the recorded UGV states (and liveliness tokens) to "
                                   "Zenoh, with their timing scaled by --rate.")
    p.add_argument("file", metavar="FILE.mcap")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", action="store_true")
    g.add_argument("--live", action="store_true")
    p.add_argument("--planner-only", action="store_true",
                   help="--check: re-run only the recorded planner steps (recordings made "
                        "before whole-gateway replay are checked this way)")
    p.add_argument("--allow-partial", action="store_true",
                   help="--check: a recording that ends early (cut, power loss) passes when "
                        "its intact part matches (default: exit 1, saying how much was "
                        "checked)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="--check: the MAVLink signing key file of a signed mission (the "
                        "recording does not hold the key)")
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


def run(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if args.live:
        return _live(path, args)
    if args.planner_only:
        return _planner_only(path, args)
    return _whole(path, args)


def _planner_only(path: Path, args: argparse.Namespace) -> int:
    """Re-run the recorded planner steps (validated) and compare their decisions."""
    from gateway.core.planning import StepInputs, run_step
    from gateway.recordings.contents import mission_meta, recorded_field, recorded_params

    steps, rec = planner_steps(path)
    try:
        meta = mission_meta(rec)
        f = recorded_field(rec, meta)
        if f is None:
            raise InputError(str(path), "attachment field.geojson",
                             "missing: not a fieldgw recording")
        p = recorded_params(rec, meta)
        planner = FastPlanner(f, p)
        cache = MudCache(f, p)
        plans = _route_plans(rec)
        t0 = time.perf_counter()
        tty = sys.stderr.isatty()
        for i, (_t, st) in enumerate(steps):
            routes = plans.get(int(st.get("routes_job") or 0))
            res, _w = run_step(planner, f, p, StepInputs.from_json(st["inputs"]), cache,
                               routes)
            want_moves = [None if m is None else int(m) for m in st["moves"]]
            if list(res.moves) != want_moves or [d.reason for d in res.decisions] != \
                    st["reasons"]:
                print(f"{path}: step {st['step']} differs: recorded moves {want_moves} "
                      f"({st['reasons']}), re-run {list(res.moves)} "
                      f"({[d.reason for d in res.decisions]})")
                return 1
            if tty and i % 20 == 0:
                print(f"\rchecking step {i + 1}/{len(steps)}", end="", file=sys.stderr,
                      flush=True)
        wall = time.perf_counter() - t0
        if tty:
            print("\r" + " " * 40 + "\r", end="", file=sys.stderr)
        span = rec.time_span()
        end = rec.end_state
    finally:
        rec.close()
    real = (span[1] - span[0]) / 1e9 if span else 0.0
    speed = f", {real / wall:.0f}x real time" if wall > 0 and real > 0 else ""
    print(f"{path}: {len(steps)} planner steps re-run, all decisions identical ({wall:.2f} s "
          f"for {real:.1f} s of mission{speed}){_partial_note(end)}")
    return _partial_exit(path, end, args, f"{len(steps)} planner steps")


def _route_plans(rec: Any) -> dict[int, Any]:
    """The recorded route plans (``/planner/routes``) by route job, as RoutePlans."""
    import msgspec

    from adapters.errors import BadRecordError
    from adapters.topics import TOPIC_PLANNER_ROUTES

    out: dict[int, Any] = {}
    for i, (_tp, t, d) in enumerate(rec.messages([TOPIC_PLANNER_ROUTES])):
        try:
            r = msgspec.json.decode(bytes(d))
            if r.get("routes") is None:
                continue
            from planner.routes import RoutePlan

            out[int(r["job"])] = RoutePlan.from_json(r["routes"])
        except Exception as e:  # noqa: BLE001 - any unusable record is one clear line
            raise BadRecordError(str(rec.path), TOPIC_PLANNER_ROUTES,
                                 f"not a route record ({e})", i, t) from None
    return out


def _partial_note(end: Any) -> str:
    return "" if end.complete else f" (recording ends early: {end.describe()})"


def _partial_exit(path: Path, end: Any, args: argparse.Namespace, what: str) -> int:
    if end.complete:
        return 0
    if args.allow_partial:
        return 0
    print(f"{path}: only part of the mission was checked ({what}, up to where the recording "
          f"ends early: {end.describe()}); exit 1 (--allow-partial accepts it)")
    return 1


def _whole(path: Path, args: argparse.Namespace) -> int:
    """Feed the recorded inputs through the core and compare every output."""
    import tomllib

    import msgspec

    from adapters.errors import BadRecordError
    from adapters.mcap_read import open_recording
    from adapters.topics import (
        ATTACHMENT_FIELD,
        TOPIC_GATEWAY_EVENTS,
        TOPIC_MAVLINK,
        TOPIC_PLANNER_ROUTES,
        TOPIC_PLANNER_STEP,
        ugv_waypoint_topic,
    )
    from gateway.config import parse_config
    from gateway.core import settings_from
    from gateway.core.events import decode_record
    from gateway.core.mission import Mission
    from gateway.core.planning import Solver
    from gateway.core.replay import Recorded, merge_inputs, replay
    from gateway.recordings.contents import mission_meta, recorded_field, require_records
    from gateway.recordings.resume import load_steps
    from planner.errors import PlanningError
    from planner.routes import RoutePlan

    t0 = time.perf_counter()
    rec = open_recording(path, verify=True)
    try:
        # Every check that can refuse the file comes before the fall-back note, so that a
        # refused file gives one line (exit 2) and nothing else.
        require_records(rec)
        meta = mission_meta(rec)
        f = recorded_field(rec, meta, first=True)   # a survey may rebuild it (FieldRebuilt)
        if f is None:
            raise BadRecordError(str(path), f"attachment {ATTACHMENT_FIELD}", "missing: not a "
                                 "fieldgw recording")
        topics = {c.topic for c in rec.channels()}
        if TOPIC_GATEWAY_EVENTS not in topics:
            load_steps(rec, require_decisions=True)   # hostile steps: exit 2, one line
            rec.close()
            print(f"{path}: recorded before whole-gateway replay (no {TOPIC_GATEWAY_EVENTS}): "
                  "checking the planner steps only", file=sys.stderr)
            return _planner_only(path, args)
        att = {a.name: a.data for a in rec.attachments()}
        where = "attachment mission.toml"
        try:
            doc = as_recorded(tomllib.loads(att["mission.toml"].decode()))
            cfg = parse_config(doc, f"{path} ({where})", path.parent, check_files=False)
        except KeyError:
            raise BadRecordError(str(path), where, "missing") from None
        except (UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as e:
            raise BadRecordError(str(path), where, str(e)) from None
        except InputError as e:
            raise BadRecordError(str(path), where, f"{e.where}: {e.problem}") from None
        key = None
        if cfg.mavlink.signing_key_file:
            if not args.signing_key:
                raise InputError(str(path), "mavlink.signing_key_file", "the mission was "
                                 "signed: pass its key with --signing-key FILE")
            from adapters.mavlink_signing import load_signing_key

            key = load_signing_key(args.signing_key)
        # One pass over the file for every channel the check reads (each pass decompresses
        # and parses every chunk: nine passes took as long as the replay itself).
        wp_of = {ugv_waypoint_topic(cfg.field_id, u): u for u in cfg.ugvs}
        read: dict[str, list[tuple[int, bytes]]] = {
            t: [] for t in (TOPIC_MAVLINK, TOPIC_GATEWAY_EVENTS, TOPIC_PLANNER_ROUTES,
                            TOPIC_PLANNER_STEP, *wp_of)}
        for tp, t, d in rec.messages(list(read)):
            read[tp].append((t, bytes(d)))
        load_steps(rec, require_decisions=True, data=read[TOPIC_PLANNER_STEP])
        events = []
        for i, (t, d) in enumerate(read[TOPIC_GATEWAY_EVENTS]):
            try:
                events.append(decode_record(d))
            except (msgspec.DecodeError, msgspec.ValidationError, RecursionError) as e:
                raise BadRecordError(str(path), TOPIC_GATEWAY_EVENTS, str(e), i, t) from None
        routes: dict[int, tuple[Any, str]] = {}
        for i, (t, d) in enumerate(read[TOPIC_PLANNER_ROUTES]):
            try:
                r = msgspec.json.decode(d)
                routes[int(r["job"])] = (r.get("routes"), str(r.get("error") or ""))
                if r.get("routes") is not None:          # parses: checked in the replay
                    RoutePlan.from_json(r["routes"])
            except (msgspec.DecodeError, KeyError, TypeError, ValueError, RecursionError,
                    PlanningError) as e:
                raise BadRecordError(str(path), TOPIC_PLANNER_ROUTES, f"not a route record "
                                     f"({e})", i, t) from None
        waypoints = {u: [Recorded(tp, i, t, d) for i, (t, d) in enumerate(read[tp])]
                     for tp, u in wp_of.items()}
        steps = [Recorded(TOPIC_PLANNER_STEP, i, t, d)
                 for i, (t, d) in enumerate(read[TOPIC_PLANNER_STEP])]
        datagrams = read[TOPIC_MAVLINK]
        result = rec.metadata().get("result", {})
        span = rec.time_span()
        end = rec.end_state
    finally:
        rec.close()
    mission = Mission(f, cfg.ugvs, cfg.params, cfg.starts, settings_from(cfg, key))
    solver = Solver(f, cfg.params)
    rep = replay(mission, solver, merge_inputs(datagrams, events), waypoints, steps, routes,
                 cfg.field_id)
    wall = time.perf_counter() - t0
    what = (f"{rep.inputs} inputs ({rep.datagrams} MAVLink datagrams), {rep.waypoints} "
            f"waypoints and {rep.steps} planner steps")
    if rep.divergence is not None:
        print(f"{path}: {rep.divergence.describe()} (after {what} identical)")
        return 1
    crashed = '"error"' in result.get("reason", "")
    unmatched = [u for u in rep.unmatched if not (crashed and "not replayed" in u)]
    if unmatched and end.complete:
        print(f"{path}: {unmatched[0]} (after {what} identical)")
        return 1
    real = (span[1] - span[0]) / 1e9 if span else 0.0
    speed = f", {real / wall:.0f}x real time" if wall > 0 and real > 0 else ""
    print(f"{path}: whole gateway replayed, {what} identical; {rep.checked()} ({wall:.2f} s "
          f"for {real:.1f} s of mission{speed}, reading the file included){_partial_note(end)}")
    return _partial_exit(path, end, args, what)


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
    except (ValueError, UnicodeDecodeError, RecursionError):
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
