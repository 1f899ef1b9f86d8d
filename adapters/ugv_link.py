"""The UGV link over Zenoh: the gateway's side (:class:`UgvLink`) and the UGV's (:class:`UgvEndpoint`).

Zenoh runs its callbacks on its own threads. :class:`UgvLink` decodes and validates there,
counts rejections, and hands every valid event to the asyncio loop with
``loop.call_soon_threadsafe``, so ``on_event`` always runs on the loop. Subscriptions are
declared on the exact per-UGV keys, never on a wider wildcard: under access control a
subscriber wider than its allowed keys is itself denied. The roster comes from a
liveliness subscriber with history on ``fieldgw/<field>/ugv/*/alive``.

Every sample in and out is also given to ``tap(direction, key, payload, t_ns)`` (direction
``"in"`` or ``"out"``) for the recorder. Liveliness changes have no payload; they are tapped
as ``{"t_ns": ..., "alive": true|false}`` on the token's key.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from adapters.errors import DecodeError, TransportError
from adapters.zenoh_payloads import (
    ENCODING,
    Plan,
    UgvEvent,
    UgvJoined,
    UgvLeft,
    UgvState,
    Waypoint,
    alive_key,
    alive_wildcard,
    check_id,
    decode_state,
    decode_waypoint,
    encode_plan,
    encode_state,
    encode_status,
    encode_waypoint,
    parse_ugv_key,
    plan_key,
    state_key,
    status_key,
    waypoint_key,
)

__all__ = ["UgvLink", "UgvEndpoint", "Tap", "RateLimitedLog"]

log = logging.getLogger(__name__)

Tap = Callable[[str, str, bytes, int], None]
"""``tap(direction, key, payload, t_ns)``: direction is ``"in"`` or ``"out"``."""

_STATUS_TIMEOUT_S = 1.0


class RateLimitedLog:
    """Log one line per rejection reason at most every ``interval_s`` (with the count since).

    Parameters
    ----------
    logger : logging.Logger
    interval_s : float
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._log = logger
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._lock = threading.Lock()

    def reject(self, where: str, err: DecodeError) -> None:
        """Note one rejected input."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(err.reason)
            if last is not None and now - last < self._interval_s:
                self._suppressed[err.reason] += 1
                return
            n = self._suppressed.pop(err.reason, 0)
            self._last[err.reason] = now
        more = f" (+{n} more since)" if n else ""
        self._log.warning("rejected sample on %s: %s%s", where, err, more)


class _Counters:
    def __init__(self) -> None:
        self._c: Counter[str] = Counter()
        self._lock = threading.Lock()

    def add(self, reason: str) -> None:
        with self._lock:
            self._c[reason] += 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)


def _bytes(sample: zenoh.Sample) -> bytes:
    return sample.payload.to_bytes()


def _alive_payload(t_ns: int, alive: bool) -> bytes:
    return b'{"t_ns":%d,"alive":%s}' % (t_ns, b"true" if alive else b"false")


class UgvLink:
    """The gateway's Zenoh link to its UGVs.

    Parameters
    ----------
    session : zenoh.Session
        An open session (see :func:`adapters.zenoh_session.open_session`); not closed here.
    field_id : str
        The ``<field>`` of the keys.
    ugv_ids : iterable of str
        The mission's UGVs; a state subscriber is declared on each one's exact state key.
        Liveliness tokens of other UGVs are counted (``unknown_ugv``) and ignored.
    loop : asyncio.AbstractEventLoop
        Where ``on_event`` runs.
    on_event : callable
        ``on_event(event)`` with a :class:`UgvState` (``ugv`` set), :class:`UgvJoined` or
        :class:`UgvLeft`; called on ``loop``.
    tap : callable, optional
        ``tap(direction, key, payload, t_ns)`` for every sample in and out (called on zenoh's
        threads for incoming samples and on the caller's thread for outgoing ones; it must be
        thread-safe).
    clock : callable
        ``clock() -> int`` ns, the receive clock (default ``time.time_ns``).

    Attributes
    ----------
    counters : dict of str to int
        A snapshot: ``rx_state``, ``tx_waypoint``, ``tx_plan``, ``status_queries`` and one
        key per rejection reason (``rej_<reason>``).
    """

    def __init__(self, session: zenoh.Session, field_id: str, ugv_ids: Iterable[str],
                 loop: asyncio.AbstractEventLoop, on_event: Callable[[UgvEvent], None],
                 tap: Tap | None = None, clock: Callable[[], int] = time.time_ns) -> None:
        self._session = session
        self.field_id = check_id(field_id, "field id")
        self.ugv_ids = tuple(check_id(u, "UGV id") for u in ugv_ids)
        self._loop = loop
        self._on_event = on_event
        self._tap = tap
        self._clock = clock
        self._counters = _Counters()
        self._rlog = RateLimitedLog(log)
        self._closed = False
        self._decls: list[Any] = []
        self._wp_pubs: dict[str, zenoh.Publisher] = {}
        self._plan_pub: zenoh.Publisher | None = None
        self._status_q: Any = None
        self._lock = threading.Lock()
        try:
            for u in self.ugv_ids:
                key = state_key(self.field_id, u)
                self._decls.append(session.declare_subscriber(key, self._on_state_sample))
                self._wp_pubs[u] = session.declare_publisher(
                    waypoint_key(self.field_id, u), encoding=zenoh.Encoding(ENCODING),
                    express=True, priority=zenoh.Priority.INTERACTIVE_HIGH)
            self._plan_pub = session.declare_publisher(plan_key(self.field_id),
                                                       encoding=zenoh.Encoding(ENCODING))
            self._decls.append(session.liveliness().declare_subscriber(
                alive_wildcard(self.field_id), self._on_alive_sample, history=True))
        except zenoh.ZError as e:
            self.close()
            raise TransportError(f"zenoh: cannot declare the UGV link: {e}") from None

    # -- incoming (zenoh threads) ---------------------------------------------------------

    @property
    def counters(self) -> dict[str, int]:
        return self._counters.snapshot()

    def _deliver(self, ev: UgvEvent) -> None:
        if self._closed:
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: we are shutting down
            self._loop.call_soon_threadsafe(self._on_event, ev)

    def _reject(self, where: str, err: DecodeError) -> None:
        self._counters.add(f"rej_{err.reason}")
        self._rlog.reject(where, err)

    def _on_state_sample(self, sample: zenoh.Sample) -> None:
        t_ns = self._clock()
        key = str(sample.key_expr)
        try:
            payload = _bytes(sample)
        except Exception:  # pragma: no cover - zenoh gives bytes
            self._reject(key, DecodeError("wrong_type", "payload not readable"))
            return
        if self._tap is not None:
            self._tap("in", key, payload, t_ns)
        if sample.kind != zenoh.SampleKind.PUT:
            self._reject(key, DecodeError("delete", "DELETE sample on a state key"))
            return
        try:
            st = decode_state(key, payload, now_ns=t_ns)
        except DecodeError as e:
            self._reject(key, e)
            return
        self._counters.add("rx_state")
        self._deliver(st)

    def _on_alive_sample(self, sample: zenoh.Sample) -> None:
        t_ns = self._clock()
        key = str(sample.key_expr)
        parsed = parse_ugv_key(key)
        if parsed is None or parsed[2] != "alive" or parsed[0] != self.field_id:
            self._reject(key, DecodeError("bad_key", "not a UGV liveliness key"))
            return
        ugv = parsed[1]
        if ugv not in self.ugv_ids:
            self._reject(key, DecodeError("unknown_ugv", f"UGV {ugv!r} is not in the mission"))
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        if self._tap is not None:
            self._tap("in", key, _alive_payload(t_ns, alive), t_ns)
        self._counters.add("rx_joined" if alive else "rx_left")
        self._deliver(UgvJoined(ugv, t_ns) if alive else UgvLeft(ugv, t_ns))

    # -- outgoing ----------------------------------------------------------------------------

    def _put(self, pub: zenoh.Publisher, key: str, payload: bytes, counter: str) -> None:
        if self._closed:
            raise TransportError("the UGV link is closed")
        try:
            pub.put(payload)
        except zenoh.ZError as e:
            raise TransportError(f"zenoh: cannot publish on {key}: {e}") from None
        self._counters.add(counter)
        if self._tap is not None:
            self._tap("out", key, payload, self._clock())

    def publish_waypoint(self, ugv: str, wp: Waypoint) -> bytes:
        """Send a waypoint to one UGV; returns the payload sent.

        Raises
        ------
        EncodeError
            The waypoint is invalid (NaN coordinates, negative node).
        KeyError
            ``ugv`` is not one of the link's UGVs.
        TransportError
            The session is closed.
        """
        pub = self._wp_pubs[ugv]
        payload = encode_waypoint(wp)
        self._put(pub, waypoint_key(self.field_id, ugv), payload, "tx_waypoint")
        return payload

    def publish_plan(self, plan: Plan) -> bytes:
        """Publish a planning step on ``fieldgw/<field>/plan``; returns the payload sent."""
        assert self._plan_pub is not None
        payload = encode_plan(plan)
        self._put(self._plan_pub, plan_key(self.field_id), payload, "tx_plan")
        return payload

    def serve_status(self, handler: Callable[[], dict[str, Any]]) -> None:
        """Answer queries on ``fieldgw/<field>/status`` with ``handler()`` (run on the loop).

        The handler returns a JSON-able dict (link health, counters, progress); ``t_ns`` is
        added when missing. If the loop does not run it within 1 s the query gets an error
        reply.
        """
        key = status_key(self.field_id)

        def on_query(query: zenoh.Query) -> None:
            self._counters.add("status_queries")
            try:
                doc = self._call_on_loop(handler)
                doc = dict(doc)
                doc.setdefault("t_ns", self._clock())
                payload = encode_status(doc)
            except Exception as e:  # the handler's failure must not kill zenoh's thread
                log.warning("status handler failed: %s", e)
                query.reply_err(f"status unavailable: {e}".encode())
                return
            query.reply(key, payload, encoding=zenoh.Encoding(ENCODING))
            if self._tap is not None:
                self._tap("out", key, payload, self._clock())

        try:
            self._status_q = self._session.declare_queryable(key, on_query)
        except zenoh.ZError as e:
            raise TransportError(f"zenoh: cannot declare the status queryable: {e}") from None

    def _call_on_loop(self, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        fut: concurrent.futures.Future[dict[str, Any]] = concurrent.futures.Future()

        def run() -> None:
            try:
                fut.set_result(fn())
            except Exception as e:
                fut.set_exception(e)

        self._loop.call_soon_threadsafe(run)
        return fut.result(timeout=_STATUS_TIMEOUT_S)

    def close(self) -> None:
        """Undeclare everything (the session stays open; its owner closes it)."""
        self._closed = True
        with self._lock:
            objs: list[Any] = [*self._decls, *self._wp_pubs.values(), self._plan_pub,
                               self._status_q]
            self._decls, self._wp_pubs, self._plan_pub, self._status_q = [], {}, None, None
        for o in objs:
            if o is None:
                continue
            with contextlib.suppress(zenoh.ZError):
                o.undeclare()


class UgvEndpoint:
    """The UGV's side: liveliness token, waypoint subscriber, state publisher.

    Shared by the mock UGV and the MAVLink rover bridge.

    Parameters
    ----------
    session : zenoh.Session
        An open session; set a short ``lease_ms`` on it (1000) so a frozen UGV is noticed.
    field_id, ugv : str
    on_waypoint : callable
        ``on_waypoint(wp)`` with each valid :class:`Waypoint` that is not a late duplicate
        (``seq`` and ``t_ns`` both not newer than the last one taken); called on a zenoh
        thread.
    tap : callable, optional
        As for :class:`UgvLink`.
    clock : callable
        ``clock() -> int`` ns.

    Attributes
    ----------
    counters : dict of str to int
    """

    def __init__(self, session: zenoh.Session, field_id: str, ugv: str,
                 on_waypoint: Callable[[Waypoint], None], tap: Tap | None = None,
                 clock: Callable[[], int] = time.time_ns) -> None:
        self.field_id = check_id(field_id, "field id")
        self.ugv = check_id(ugv, "UGV id")
        self._on_waypoint = on_waypoint
        self._tap = tap
        self._clock = clock
        self._counters = _Counters()
        self._rlog = RateLimitedLog(log)
        self._last_seq = -1
        self._last_t_ns = 0
        self._seq_lock = threading.Lock()
        self._state_key = state_key(self.field_id, self.ugv)
        self._closed = False
        try:
            self._pub = session.declare_publisher(self._state_key,
                                                  encoding=zenoh.Encoding(ENCODING), express=True)
            self._sub = session.declare_subscriber(waypoint_key(self.field_id, self.ugv),
                                                   self._on_sample)
            self._token = session.liveliness().declare_token(alive_key(self.field_id, self.ugv))
        except zenoh.ZError as e:
            raise TransportError(f"zenoh: cannot declare UGV {ugv}'s keys: {e}") from None

    @property
    def counters(self) -> dict[str, int]:
        return self._counters.snapshot()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        t_ns = self._clock()
        key = str(sample.key_expr)
        payload = _bytes(sample)
        if self._tap is not None:
            self._tap("in", key, payload, t_ns)
        try:
            wp = decode_waypoint(key, payload, now_ns=t_ns)
        except DecodeError as e:
            self._counters.add(f"rej_{e.reason}")
            self._rlog.reject(key, e)
            return
        with self._seq_lock:
            # An older seq with an older stamp is a late duplicate; an older seq with a newer
            # stamp is a restarted gateway (its seq starts again), which is taken.
            if wp.seq <= self._last_seq and wp.t_ns <= self._last_t_ns:
                self._counters.add("rej_stale_seq")
                return
            self._last_seq, self._last_t_ns = wp.seq, wp.t_ns
        self._counters.add("rx_waypoint")
        try:
            self._on_waypoint(wp)
        except Exception:  # the vehicle's handler must not kill zenoh's thread
            log.exception("waypoint handler failed")

    def publish_state(self, st: UgvState) -> bytes:
        """Publish one state sample; returns the payload sent.

        Raises
        ------
        EncodeError
            NaN or infinite numbers.
        TransportError
            The session is closed.
        """
        if self._closed:
            raise TransportError("the UGV endpoint is closed")
        payload = encode_state(st)
        try:
            self._pub.put(payload)
        except zenoh.ZError as e:
            raise TransportError(f"zenoh: cannot publish on {self._state_key}: {e}") from None
        self._counters.add("tx_state")
        if self._tap is not None:
            self._tap("out", self._state_key, payload, self._clock())
        return payload

    def close(self) -> None:
        """Drop the token (the gateway sees the UGV leave at once) and undeclare."""
        if self._closed:
            return
        self._closed = True
        for o in (self._token, self._sub, self._pub):
            with contextlib.suppress(zenoh.ZError):
                o.undeclare()
