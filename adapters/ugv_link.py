"""The UGV link over Zenoh: the gateway's side (:class:`UgvLink`) and the UGV's (:class:`UgvEndpoint`).

Zenoh runs its callbacks on its own threads. :class:`UgvLink` decodes and validates there,
counts rejections, and hands every valid event to the asyncio loop with
``loop.call_soon_threadsafe``, so ``on_event`` always runs on the loop.

Zenoh's receive task is never made to wait for Python. A state sample is counted
(``rx_state_samples``) and put in its UGV's bounded inbox (:class:`_Inbox`) on zenoh's own
thread; one thread per UGV decodes and validates from there. A full inbox drops the sample
and counts it (``rx_state_dropped``). The alternative, a plain callable (zenoh-python runs it
on a thread fed by zenoh's FIFO of 256 samples, which *blocks* zenoh's receive task when
full), pushes a flood back through TCP, but a gateway whose Python stalls for longer than a
peer's lease (1 s) while blocked there stops reading that peer's keep-alives and drops its
link: under a flood on ugv1's key, the flooder's link and ugv1's own (docs/zenoh.md, "Where
samples can be lost"). So every state sample handed over is, once its inbox is empty,
accepted (``rx_state``), rejected (``rej_<reason>``) or dropped (``rx_state_dropped``).

Subscriptions are declared on the exact per-UGV keys, never on a wider wildcard: under access
control a subscriber wider than its allowed keys is itself denied. The roster comes from a
liveliness subscriber with history on ``fieldgw/<field>/ugv/*/alive``.

Every sample in and out is also given to ``tap(direction, key, payload, t_ns)`` (direction
``"in"`` or ``"out"``) for the recorder. Liveliness changes have no payload; they are tapped
as ``{"t_ns": ..., "alive": true|false}`` on the token's key.

The gateway holds its own liveliness token ``fieldgw/<field>/gateway/alive`` while the link is
open: UGVs hold when it drops (:class:`UgvEndpoint`'s ``on_gateway``). Without authentication
anyone may publish on a UGV's state key, so states that jump faster than the UGV can drive
are rejected (:class:`JumpGuard`, ``rej_jump``), and a waypoint the UGV visibly did not take
(it stands still elsewhere) is sent again (``tx_resend``). Key space and payloads: docs/zenoh.md.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from typing import Any, NamedTuple

import msgspec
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
    gateway_alive_key,
    is_away,
    is_known_status,
    parse_ugv_key,
    plan_key,
    state_key,
    status_key,
    waypoint_key,
)

__all__ = ["UgvLink", "UgvEndpoint", "Tap", "RateLimitedLog", "JumpGuard"]

log = logging.getLogger(__name__)

Tap = Callable[[str, str, bytes, int], None]
"""``tap(direction, key, payload, t_ns)``: direction is ``"in"`` or ``"out"``."""

_STATUS_TIMEOUT_S = 1.0
#: A UGV's state inbox holds at most this many samples and bytes (payloads of up to 64 KiB
#: are read; 2048 samples is ~0.3 s of a 10k/s flood, 200 s of a UGV's 10 Hz states).
INBOX_SAMPLES = 2048
INBOX_BYTES = 4 * 1024 * 1024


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


_M_PER_DEG = 111_320.0


def _ground_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Distance in metres between two WGS84 points (equirectangular; fine below ~10 km)."""
    dlon = (lon2 - lon1 + 180.0) % 360.0 - 180.0
    k = math.cos(math.radians(0.5 * (lat1 + lat2)))
    return _M_PER_DEG * math.hypot(lat2 - lat1, dlon * k)


class _Anchor(NamedTuple):
    t_ns: int          # the UGV's stamp
    rx_ns: int         # our receive clock
    lat: float
    lon: float
    x_m: float | None
    y_m: float | None


class _Track:
    """A run of mutually consistent states of one UGV key: its last state and its length."""

    __slots__ = ("last", "streak", "extended_rx_ns")

    def __init__(self, last: _Anchor) -> None:
        self.last = last
        self.streak = 1
        self.extended_rx_ns = last.rx_ns


class JumpGuard:
    """Rejects UGV states that move faster than a UGV can drive (sans-I/O, fake-time testable).

    Each UGV has an accepted track: its last accepted state. A new state extends it when it is
    no farther from it than ``max_speed_mps * dt + slack_m``; ``dt`` is the time between the two
    on *our* receive clock, plus at most ``stamp_credit_s`` more when the UGV's own stamps say
    more time passed (samples delayed and delivered in a bunch). A state whose stamp is not
    newer than the accepted one's is ``stale``; one too far is a ``jump``. Both lat/lon and,
    when both states carry them, ``x_m``/``y_m`` are checked.

    Rejected states are kept as candidate tracks (up to ``max_candidates``), each extended by
    the states consistent with it. A candidate that reached ``switch_streak`` consistent states
    while the accepted track was not extended for ``switch_silence_s`` becomes the accepted
    track: a UGV carried elsewhere, or a real UGV whose key an impostor's state had captured,
    is followed again within about a second. The first state of a UGV (and the first after
    :meth:`forget`, when its token dropped) is accepted as it comes.

    An impostor that publishes states on a UGV's key while the UGV reports is thereby rejected,
    unless its states form a believable track of their own before the real UGV's do; the
    secure profile stops that (docs/zenoh-field-setup.md).

    Parameters
    ----------
    max_speed_mps : float
        The fastest a UGV drives (``gateway.max_ugv_speed_mps``).
    slack_m : float
        Position noise allowed on top (GNSS jumps, rounding).
    stamp_credit_s : float
    switch_streak : int
    switch_silence_s : float
    max_candidates : int
    on_switch : callable, optional
        ``on_switch(ugv)`` after a candidate became the accepted track (outside the lock).

    Examples
    --------
    >>> from adapters.zenoh_payloads import UgvState
    >>> g = JumpGuard(max_speed_mps=5.0, slack_m=1.0)
    >>> s0 = UgvState(t_ns=10**9, lat=45.0, lon=7.0, heading_deg=0, speed_mps=0, node=None,
    ...               status="idle")
    >>> g.check("u", s0, rx_ns=10**9) is None
    True
    >>> far = msgspec.structs.replace(s0, t_ns=2 * 10**9, lat=45.001)   # 111 m in 1 s
    >>> g.check("u", far, rx_ns=2 * 10**9)
    'jump'
    """

    def __init__(self, max_speed_mps: float = 5.0, slack_m: float = 3.0,
                 stamp_credit_s: float = 1.0, switch_streak: int = 5,
                 switch_silence_s: float = 1.0, max_candidates: int = 4,
                 on_switch: Callable[[str], None] | None = None) -> None:
        if not (math.isfinite(max_speed_mps) and max_speed_mps > 0):
            raise ValueError(f"max_speed_mps must be > 0, not {max_speed_mps!r}")
        self.max_speed_mps = float(max_speed_mps)
        self.slack_m = float(slack_m)
        self.stamp_credit_s = float(stamp_credit_s)
        self.switch_streak = int(switch_streak)
        self.switch_silence_ns = int(switch_silence_s * 1e9)
        self.max_candidates = int(max_candidates)
        self.switches = 0
        self._on_switch = on_switch
        self._accepted: dict[str, _Track] = {}
        self._candidates: dict[str, list[_Track]] = {}
        self._lock = threading.Lock()

    def forget(self, ugv: str) -> None:
        """Drop what is known of ``ugv`` (its token dropped: it may come back elsewhere)."""
        with self._lock:
            self._accepted.pop(ugv, None)
            self._candidates.pop(ugv, None)

    def _fits(self, a: _Anchor, new: _Anchor) -> bool:
        """``new`` is reachable from ``a`` (stamps aside)."""
        rx_dt = max(0.0, (new.rx_ns - a.rx_ns) / 1e9)
        stamp_dt = (new.t_ns - a.t_ns) / 1e9
        dt = max(rx_dt, min(stamp_dt, rx_dt + self.stamp_credit_s))
        limit = self.max_speed_mps * dt + self.slack_m
        if _M_PER_DEG * abs(new.lat - a.lat) > limit:     # cheap: the north-south part alone
            return False
        if (a.x_m is not None and a.y_m is not None and new.x_m is not None
                and new.y_m is not None
                and math.hypot(new.x_m - a.x_m, new.y_m - a.y_m) > limit):
            return False
        return _ground_m(a.lat, a.lon, new.lat, new.lon) <= limit

    def check(self, ugv: str, st: UgvState, rx_ns: int) -> str | None:
        """None if ``st`` is accepted (it extends, or now is, the accepted track), else the
        reason: ``"jump"`` or ``"stale"``."""
        why = self._check(ugv, st, rx_ns)
        if why == "switched":
            if self._on_switch is not None:
                self._on_switch(ugv)
            return None
        return why

    def _check(self, ugv: str, st: UgvState, rx_ns: int) -> str | None:
        new = _Anchor(st.t_ns, rx_ns, st.lat, st.lon, st.x_m, st.y_m)
        with self._lock:
            acc = self._accepted.get(ugv)
            if acc is None:
                self._accepted[ugv] = _Track(new)
                return None
            if st.t_ns > acc.last.t_ns and self._fits(acc.last, new):
                acc.last, acc.extended_rx_ns = new, rx_ns
                acc.streak += 1
                return None
            why = "stale" if st.t_ns <= acc.last.t_ns else "jump"
            cands = self._candidates.setdefault(ugv, [])
            for c in cands:
                if st.t_ns > c.last.t_ns and self._fits(c.last, new):
                    c.last = new
                    c.streak += 1
                    if (c.streak >= self.switch_streak
                            and rx_ns - acc.extended_rx_ns >= self.switch_silence_ns):
                        cands.remove(c)
                        c.extended_rx_ns = rx_ns
                        self._accepted[ugv] = c
                        self.switches += 1
                        return "switched"
                    return why
            if len(cands) >= self.max_candidates:
                cands.remove(min(cands, key=lambda c: c.last.rx_ns))
            cands.append(_Track(new))
            return why


def _bytes(sample: zenoh.Sample) -> bytes:
    return sample.payload.to_bytes()


class _Inbox:
    """A bounded hand-off from zenoh's receive threads to one worker thread.

    :meth:`offer` runs on zenoh's thread and never waits for the worker: a sample that does
    not fit (``max_samples`` queued, or ``max_bytes`` of payload) is dropped and counted as
    ``rx_state_dropped``. The worker calls ``handle(sample, rx_ns)`` in arrival order.
    """

    def __init__(self, name: str, handle: Callable[[zenoh.Sample, int], None],
                 counters: _Counters, clock: Callable[[], int],
                 max_samples: int = INBOX_SAMPLES, max_bytes: int = INBOX_BYTES) -> None:
        self._handle = handle
        self._counters = counters
        self._clock = clock
        self._max_samples = max_samples
        self._max_bytes = max_bytes
        self._q: deque[tuple[zenoh.Sample, int, int]] = deque()
        self._bytes = 0
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def offer(self, sample: zenoh.Sample) -> None:
        """Queue one sample (zenoh's thread): counted first, dropped (and counted) if full."""
        rx_ns = self._clock()
        self._counters.add("rx_state_samples")
        n = len(sample.payload)
        with self._cond:
            if (not self._closed and len(self._q) < self._max_samples
                    and self._bytes + n <= self._max_bytes):
                self._q.append((sample, rx_ns, n))
                self._bytes += n
                self._cond.notify()
                return
        self._counters.add("rx_state_dropped")

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._q and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                sample, rx_ns, n = self._q.popleft()
                self._bytes -= n
            try:
                self._handle(sample, rx_ns)
            except Exception:  # a bug here must not stop the UGV's states
                log.exception("state sample handler failed")

    def close(self) -> None:
        """Stop the worker; what is still queued is discarded (the link is closing)."""
        with self._cond:
            self._closed = True
            self._q.clear()
            self._cond.notify_all()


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
    max_ugv_speed_mps : float
        States that jump faster than this are rejected (``rej_jump``; see :class:`JumpGuard`).
        The mission config's ``gateway.max_ugv_speed_mps``.
    resend_after_s : float or None
        Send a UGV its last waypoint again (same ``seq``, new ``t_ns``; counted ``tx_resend``,
        logged, not given to ``tap``: the recording keeps the mission's own decisions) when,
        this long after it was sent, the UGV reports ``idle`` or ``holding`` on another node:
        the waypoint was lost, or a forged one took its place. None: never.

    Attributes
    ----------
    counters : dict of str to int
        A snapshot: ``rx_state_samples`` (every sample the state subscribers were handed,
        counted before anything else), ``rx_state_dropped`` (of those, dropped because the
        UGV's inbox was full: the gateway reads slower than states come),
        ``rx_state``, ``tx_waypoint``, ``tx_resend``, ``tx_plan``,
        ``status_queries``, ``unknown_status`` (states kept whose status is not one of
        :data:`~adapters.zenoh_payloads.STATUSES`), ``track_switch`` (:class:`JumpGuard`
        followed another run of states) and one key per rejection reason (``rej_<reason>``,
        e.g. ``rej_jump``, ``rej_stale``, ``rej_bad_json``).
    """

    def __init__(self, session: zenoh.Session, field_id: str, ugv_ids: Iterable[str],
                 loop: asyncio.AbstractEventLoop, on_event: Callable[[UgvEvent], None],
                 tap: Tap | None = None, clock: Callable[[], int] = time.time_ns,
                 max_ugv_speed_mps: float = 5.0,
                 resend_after_s: float | None = 3.0) -> None:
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
        self._token: Any = None
        self._lock = threading.Lock()
        self.guard = JumpGuard(max_ugv_speed_mps, on_switch=self._on_track_switch)
        self._resend_ns = None if resend_after_s is None else int(resend_after_s * 1e9)
        self._last_wp: dict[str, tuple[Waypoint, int]] = {}   # ugv -> (waypoint, sent at)
        self._inboxes: list[_Inbox] = []
        try:
            for u in self.ugv_ids:
                key = state_key(self.field_id, u)
                inbox = _Inbox(f"fieldgw-state-{u}", self._on_state_sample, self._counters,
                               clock)
                self._inboxes.append(inbox)
                # indirect=False: offer() runs on zenoh's receive thread (never blocks it)
                self._decls.append(session.declare_subscriber(
                    key, zenoh.handlers.Callback(inbox.offer, indirect=False)))
                self._wp_pubs[u] = session.declare_publisher(
                    waypoint_key(self.field_id, u), encoding=zenoh.Encoding(ENCODING),
                    express=True, priority=zenoh.Priority.INTERACTIVE_HIGH)
            self._plan_pub = session.declare_publisher(plan_key(self.field_id),
                                                       encoding=zenoh.Encoding(ENCODING))
            self._decls.append(session.liveliness().declare_subscriber(
                alive_wildcard(self.field_id), self._on_alive_sample, history=True))
            self._token = session.liveliness().declare_token(gateway_alive_key(self.field_id))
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

    def _on_state_sample(self, sample: zenoh.Sample, t_ns: int) -> None:
        """One state sample (the UGV's inbox thread); ``t_ns``: when it arrived."""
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
        # a UGV that is away (starting, unavailable, manual) reports no position the gateway
        # uses (it may have no fix yet): its states are not part of its track
        why = None if is_away(st.status) else self.guard.check(st.ugv, st, t_ns)
        if why is not None:
            self._reject(key, DecodeError(why, "state moves faster than max_ugv_speed_mps "
                                          f"({self.guard.max_speed_mps:g} m/s) from the last "
                                          "accepted one" if why == "jump" else
                                          "stamp not newer than the last accepted state"))
            return
        if not is_known_status(st.status):
            self._counters.add("unknown_status")
            self._rlog.reject(key, DecodeError("unknown_status", f"status {st.status!r} is not "
                                               "a known one; state kept"))
        self._counters.add("rx_state")
        self._deliver(st)
        self._maybe_resend(st, t_ns)

    def _on_track_switch(self, ugv: str) -> None:
        self._counters.add("track_switch")
        log.warning("UGV %s: following another run of states on its key (the previous one "
                    "stopped while this one moved consistently): carried elsewhere, or states "
                    "from two sources (an impostor? see docs/zenoh-field-setup.md)", ugv)

    def _maybe_resend(self, st: UgvState, t_ns: int) -> None:
        if self._resend_ns is None or st.status not in ("idle", "holding"):
            return
        with self._lock:
            last = self._last_wp.get(st.ugv)
            if (last is None or last[0].hold or st.node == last[0].node
                    or st.refused_node == last[0].node     # refused, not lost: the
                    or t_ns - last[1] < self._resend_ns):  # gateway plans anew
                return
            wp = msgspec.structs.replace(last[0], t_ns=self._clock())
            self._last_wp[st.ugv] = (wp, t_ns)
            pub = self._wp_pubs.get(st.ugv)
        if pub is None:
            return
        log.info("UGV %s stands still at node %s, not at its waypoint's node %d: sending it "
                 "again", st.ugv, st.node, wp.node)
        with contextlib.suppress(TransportError):
            # not tapped: the recording holds what the mission decided (replay compares it),
            # and a re-send is the link repeating it; counted as tx_resend
            self._put(pub, waypoint_key(self.field_id, st.ugv), encode_waypoint(wp),
                      "tx_resend", tap=False)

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
        self.guard.forget(ugv)
        if not alive:
            with self._lock:       # where it is when it comes back is learnt again
                self._last_wp.pop(ugv, None)
        if self._tap is not None:
            self._tap("in", key, _alive_payload(t_ns, alive), t_ns)
        self._counters.add("rx_joined" if alive else "rx_left")
        self._deliver(UgvJoined(ugv, t_ns) if alive else UgvLeft(ugv, t_ns))

    # -- outgoing ----------------------------------------------------------------------------

    def _put(self, pub: zenoh.Publisher, key: str, payload: bytes, counter: str,
             tap: bool = True) -> None:
        if self._closed:
            raise TransportError("the UGV link is closed")
        try:
            pub.put(payload)
        except zenoh.ZError as e:
            raise TransportError(f"zenoh: cannot publish on {key}: {e}") from None
        self._counters.add(counter)
        if tap and self._tap is not None:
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
        with self._lock:
            self._last_wp[ugv] = (wp, self._clock())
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
            except concurrent.futures.TimeoutError:
                # (its str is empty: the log said "status handler failed: " and nothing more)
                why = f"the gateway's loop did not answer within {_STATUS_TIMEOUT_S:g} s"
                self._counters.add("status_timeouts")
                log.warning("status query not answered: %s", why)
                query.reply_err(f"status unavailable: {why}".encode())
                return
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
        """Undeclare everything, the gateway's token first (the UGVs hold at once); the
        session stays open (its owner closes it)."""
        self._closed = True
        with self._lock:
            objs: list[Any] = [self._token, *self._decls, *self._wp_pubs.values(),
                               self._plan_pub, self._status_q]
            self._decls, self._wp_pubs, self._plan_pub, self._status_q = [], {}, None, None
            self._token = None
        for o in objs:
            if o is None:
                continue
            with contextlib.suppress(zenoh.ZError):
                o.undeclare()
        for inbox in self._inboxes:
            inbox.close()


class UgvEndpoint:
    """The UGV's side: liveliness token, waypoint subscriber, state publisher, and a watch
    on the gateway's liveliness token ``fieldgw/<field>/gateway/alive``.

    Shared by the mock UGV and the MAVLink rover bridge. A UGV should hold when the gateway's
    token drops (``on_gateway(False)``) and go on only with the next waypoint it receives
    (docs/zenoh.md, "The gateway's liveliness token").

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
    on_gateway : callable, optional
        ``on_gateway(alive)`` when the gateway's token appears (True: also at start if the
        gateway is already up) or drops (False: the gateway closed its link, or it froze or
        lost the network for longer than the lease *its* session announced); called on a
        zenoh thread.
    alive : bool
        Declare the UGV's liveliness token now (default). False: publish states only, and
        declare the token with :meth:`set_alive` once the UGV can drive (the rover bridge
        during its bring-up, docs/rover-bridge.md).

    Attributes
    ----------
    counters : dict of str to int
        ``rx_waypoint``, ``tx_state``, ``gateway_up``, ``gateway_lost``, ``rej_<reason>``.
    gateway_alive : bool or None
        The gateway's token as last seen (None: never seen).
    """

    def __init__(self, session: zenoh.Session, field_id: str, ugv: str,
                 on_waypoint: Callable[[Waypoint], None], tap: Tap | None = None,
                 clock: Callable[[], int] = time.time_ns,
                 on_gateway: Callable[[bool], None] | None = None,
                 alive: bool = True) -> None:
        self._session = session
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
        self._on_gateway = on_gateway
        self.gateway_alive: bool | None = None
        self._gw_sub: Any = None
        try:
            self._pub = session.declare_publisher(self._state_key,
                                                  encoding=zenoh.Encoding(ENCODING), express=True)
            self._sub = session.declare_subscriber(waypoint_key(self.field_id, self.ugv),
                                                   self._on_sample)
            self._token: Any = None
            if alive:
                self._token = session.liveliness().declare_token(
                    alive_key(self.field_id, self.ugv))
            self._gw_sub = session.liveliness().declare_subscriber(
                gateway_alive_key(self.field_id), self._on_gateway_sample, history=True)
        except zenoh.ZError as e:
            raise TransportError(f"zenoh: cannot declare UGV {ugv}'s keys: {e}") from None

    @property
    def counters(self) -> dict[str, int]:
        return self._counters.snapshot()

    @property
    def alive(self) -> bool:
        """The UGV's liveliness token is declared."""
        return self._token is not None

    def set_alive(self, alive: bool) -> None:
        """Declare (True) or undeclare (False) the UGV's liveliness token: the gateway sees
        the UGV join or leave.

        Raises
        ------
        TransportError
            The session cannot declare it (closed).
        """
        if self._closed or alive == (self._token is not None):
            return
        if alive:
            try:
                self._token = self._session.liveliness().declare_token(
                    alive_key(self.field_id, self.ugv))
            except zenoh.ZError as e:
                raise TransportError(f"zenoh: cannot declare UGV {self.ugv}'s token: "
                                     f"{e}") from None
            self._counters.add("token_declared")
        else:
            token, self._token = self._token, None
            with contextlib.suppress(zenoh.ZError):
                token.undeclare()
            self._counters.add("token_undeclared")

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

    def _on_gateway_sample(self, sample: zenoh.Sample) -> None:
        if self._closed:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        self.gateway_alive = alive
        self._counters.add("gateway_up" if alive else "gateway_lost")
        if alive:
            log.info("UGV %s: the gateway of field %s is up", self.ugv, self.field_id)
        else:
            log.warning("UGV %s: the gateway of field %s is gone (its liveliness token "
                        "dropped)", self.ugv, self.field_id)
        if self._tap is not None:
            t_ns = self._clock()
            self._tap("in", gateway_alive_key(self.field_id), _alive_payload(t_ns, alive), t_ns)
        if self._on_gateway is not None:
            try:
                self._on_gateway(alive)
            except Exception:  # the vehicle's handler must not kill zenoh's thread
                log.exception("gateway presence handler failed")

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
        for o in (self._token, self._gw_sub, self._sub, self._pub):
            if o is None:
                continue
            with contextlib.suppress(zenoh.ZError):
                o.undeclare()
