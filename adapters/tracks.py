"""Obstacle tracks and UAV link health over time (pure: the caller passes the clock).

:class:`TrackTable` keeps the newest report of every obstacle track, at most ``max_tracks``
of them (the nearest to the field), and expires a track not refreshed within ``ttl_s``.
:class:`LinkMonitor` says when the UAV link is lost (nothing from the UAV for ``timeout_s``)
and when it is back (the next HEARTBEAT). docs/mavlink.md has the rules for integrators.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict

from adapters.events import LinkHealth, ObstacleLost, ObstacleTrack
from planner.model import Obstacle

__all__ = ["TrackTable", "LinkMonitor", "DEFAULT_MAX_TRACKS", "FLOOD_FRAMES_PER_S"]

log = logging.getLogger(__name__)

#: ``gateway.max_tracks`` by default.
DEFAULT_MAX_TRACKS = 64
_LOG_INTERVAL_NS = 5_000_000_000
#: Datagrams per second on the UAV link above which it counts as flooded (the gateway then
#: holds tracks longer, :class:`TrackTable`): a UAV sends tens to a few hundred a second.
FLOOD_FRAMES_PER_S = 2000.0


class TrackTable:
    """The obstacle tracks currently alive, at most ``max_tracks`` of them.

    Parameters
    ----------
    ttl_s : float
        A track whose newest report is older than this expires.
    max_tracks : int
        The most tracks held (``gateway.max_tracks``, 64 by default), so that the work a
        planning step does is bounded whatever the UAV link carries.
    field_bounds : (xmin, ymin, xmax, ymax), optional
        The field's extent in ENU metres; a track's distance to it decides who is kept when
        the table is full. None: every track counts as on the field.
    memory_s : float, optional
        How long a lost track keeps its seniority (default ``max(30 s, 10 * ttl_s)``).
    flood_hold_s : float, optional
        How long a held track lasts without a report while the link is congested (default
        ``max(10 s, 10 * ttl_s)``).

    Notes
    -----
    When a report of a new track arrives and the table is full, the tracks not refreshed
    within ``ttl_s`` are dropped first (they would expire at the next :meth:`expire`). If it is
    still full, the track **nearest to the field** is kept: the newcomer replaces the held
    track farthest from the field if it is strictly nearer, and is dropped otherwise. At
    equal distance (on the field, for instance) the **senior** track wins, the one first
    seen earlier: a flood of new track ids cannot push out a machine that is being tracked.

    Seniority outlives a short gap. A track that expired (or was dropped as stale) is
    remembered, with the time it was first seen, for ``memory_s`` (the ``4 * max_tracks``
    most senior of them): when it is reported again it comes back with its seniority and
    replaces the junior held track. Without this a machine whose reports were delayed
    behind a flood long enough to expire came back as a newcomer, lost to the flood's
    tracks, and stayed out of the planner's view while the flood lasted.

    A flood also delays and loses the machine's own reports (the kernel drops datagrams the
    gateway cannot read in time). While the link is **congested** (a newcomer dropped by the
    cap, or the caller's :meth:`note_congestion`, within the last ``ttl_s``) a held track
    does not expire for want of a report until ``flood_hold_s`` without one: the planner
    keeps the machine, predicted along its lane from its last report, rather than losing it
    to the flood (the safe side: a machine that did leave is kept a little longer).

    Each newcomer dropped is counted in :attr:`dropped_by_cap`, each held track replaced in
    :attr:`evicted_by_cap`, each senior track taken back in :attr:`readmitted`; a warning is
    logged at most every 5 s of report time. Replaced and dropped-as-stale tracks are handed
    out by :meth:`take_lost`.

    Examples
    --------
    >>> t = TrackTable(ttl_s=3.0)
    >>> t.update(ObstacleTrack(0, 7, "adsb", 0.0, 0.0, 1.0, 2.0, 0.5, 0.0))
    True
    >>> [o.track_id for o in t.current()]
    [7]
    >>> [e.track_id for e in t.expire(3_000_000_001)]
    [7]
    >>> t.current()
    []
    >>> t = TrackTable(max_tracks=1)
    >>> t.update(ObstacleTrack(0, 1, "adsb", 0.0, 0.0, 1.0, 2.0, 0.0, 0.0))
    True
    >>> t.update(ObstacleTrack(1, 2, "adsb", 0.0, 0.0, 3.0, 2.0, 0.0, 0.0))
    False
    >>> t.dropped_by_cap
    1
    """

    def __init__(self, ttl_s: float = 3.0, max_tracks: int = DEFAULT_MAX_TRACKS,
                 field_bounds: tuple[float, float, float, float] | None = None,
                 memory_s: float | None = None, flood_hold_s: float | None = None) -> None:
        if not ttl_s > 0:
            raise ValueError("ttl_s must be > 0")
        if isinstance(max_tracks, bool) or not isinstance(max_tracks, int) or max_tracks < 1:
            raise ValueError(f"max_tracks must be an integer >= 1, not {max_tracks!r}")
        self.ttl_ns = int(ttl_s * 1e9)
        self.max_tracks = max_tracks
        self._bounds = field_bounds
        self._tracks: dict[int, ObstacleTrack] = {}
        self._dist: dict[int, float] = {}
        self._first: dict[int, int] = {}        # held track -> first seen (ns)
        # lost track -> (first seen, lost at) (ns), oldest loss first
        self._recent: OrderedDict[int, tuple[int, int]] = OrderedDict()
        self.memory_ns = int((max(30.0, 10 * ttl_s) if memory_s is None else memory_s) * 1e9)
        self.flood_hold_ns = int((max(10.0, 10 * ttl_s) if flood_hold_s is None
                                  else flood_hold_s) * 1e9)
        self._congested_ns: int | None = None
        self._lost: list[ObstacleLost] = []
        #: Reports of new tracks dropped because the table was full of nearer tracks.
        self.dropped_by_cap = 0
        #: Held tracks replaced by a nearer newcomer.
        self.evicted_by_cap = 0
        #: Held tracks dropped (as stale) to make room for a newcomer.
        self.dropped_stale = 0
        #: Lost tracks reported again and taken back with their seniority over a junior one.
        self.readmitted = 0
        self._last_log_ns: int | None = None
        self._unlogged = 0
        # (oldest report time, the held track to replace first), valid until the table changes
        self._full_cache: tuple[int, int] | None = None

    def __len__(self) -> int:
        return len(self._tracks)

    def distance_to_field_m(self, x_m: float, y_m: float) -> float:
        """How far a point lies outside the field's extent (0 on it, or with no bounds)."""
        bb = self._bounds
        if bb is None:
            return 0.0
        dx = max(bb[0] - x_m, 0.0, x_m - bb[2])
        dy = max(bb[1] - y_m, 0.0, y_m - bb[3])
        return math.hypot(dx, dy)

    def update(self, track: ObstacleTrack) -> bool:
        """Record a report; True if the track is now held with this report.

        False if an older report than the one held (ignored) or a new track dropped by the
        cap (see the class notes).
        """
        tid = track.track_id
        old = self._tracks.get(tid)
        if old is not None:
            if track.t_ns < old.t_ns:
                return False
            self._tracks[tid] = track
            self._dist[tid] = self.distance_to_field_m(track.x_m, track.y_m)
            self._full_cache = None
            return True
        d = self.distance_to_field_m(track.x_m, track.y_m)
        first = track.t_ns
        back = self._recent.get(tid)
        if back is not None and track.t_ns - back[1] <= self.memory_ns:
            first = min(back[0], track.t_ns)
        # O(1) per dropped newcomer while the table does not change (a flood)
        if len(self._tracks) >= self.max_tracks and (
                track.t_ns - self._full()[0] > self._ttl(track.t_ns)):
            self._drop_stale(track.t_ns)
        if len(self._tracks) >= self.max_tracks:
            worst = self._full()[1]
            if d < self._dist[worst]:
                what = f"track {worst} ({self._dist_text(worst)}) replaced by the nearer {tid}"
            elif d == self._dist[worst] and first < self._first[worst]:
                what = f"track {worst} replaced by {tid}, tracked before it and seen again"
                self.readmitted += 1
            else:
                self.dropped_by_cap += 1
                self.note_congestion(track.t_ns)
                self._note_cap(track, f"new track {tid} dropped")
                return False
            self._remove(worst, track.t_ns)
            self.evicted_by_cap += 1
            self._note_cap(track, what)
        self._recent.pop(tid, None)
        self._tracks[tid] = track
        self._dist[tid] = d
        self._first[tid] = first
        self._full_cache = None
        return True

    def _full(self) -> tuple[int, int]:
        """(oldest report time, the held track to replace first: farthest, then junior,
        then stalest)."""
        if self._full_cache is None:
            self._full_cache = (
                min(tr.t_ns for tr in self._tracks.values()),
                max(self._dist, key=lambda k: (self._dist[k], self._first[k],
                                               -self._tracks[k].t_ns)))
        return self._full_cache

    def _dist_text(self, tid: int) -> str:
        d = self._dist[tid]
        return "on the field" if d == 0 else f"{d:.0f} m off the field"

    def _ttl(self, now_ns: int) -> int:
        """A held track's life without a report (ns): ``flood_hold_s`` while congested."""
        return self.flood_hold_ns if self.congested(now_ns) else self.ttl_ns

    def _drop_stale(self, now_ns: int) -> None:
        ttl = self._ttl(now_ns)
        for tid in [k for k, tr in self._tracks.items() if now_ns - tr.t_ns > ttl]:
            self._remove(tid, now_ns)
            self.dropped_stale += 1

    def _remove(self, tid: int, now_ns: int) -> None:
        self._forget(tid, now_ns)
        self._lost.append(ObstacleLost(now_ns, tid))

    def _forget(self, tid: int, now_ns: int) -> None:
        """Take a held track out, remembering its seniority (:attr:`memory_ns`)."""
        del self._tracks[tid]
        del self._dist[tid]
        self._recent.pop(tid, None)
        self._recent[tid] = (self._first.pop(tid), now_ns)
        while self._recent and now_ns - next(iter(self._recent.values()))[1] > self.memory_ns:
            self._recent.popitem(last=False)
        if len(self._recent) > 4 * self.max_tracks:
            # full: forget the junior one (a flood's churn must not wash out the machine)
            del self._recent[max(self._recent, key=lambda k: self._recent[k][0])]
        self._full_cache = None

    def _note_cap(self, track: ObstacleTrack, what: str) -> None:
        now = track.t_ns
        if self._last_log_ns is not None and now - self._last_log_ns < _LOG_INTERVAL_NS:
            self._unlogged += 1
            return
        more, self._unlogged = self._unlogged, 0
        self._last_log_ns = now
        log.warning("obstacle track table full (max_tracks = %d): %s%s; %d dropped, %d "
                    "replaced so far", self.max_tracks, what,
                    f" (+{more} more since the last line)" if more else "",
                    self.dropped_by_cap, self.evicted_by_cap)

    def take_lost(self) -> list[ObstacleLost]:
        """The tracks :meth:`update` removed since the last call (replaced by a nearer
        track or dropped as stale to make room), as :class:`ObstacleLost` events."""
        out, self._lost = self._lost, []
        return out

    def counters(self) -> dict[str, int]:
        """``tracks``, ``dropped_by_cap``, ``evicted_by_cap``, ``dropped_stale`` and
        ``readmitted``."""
        return {"tracks": len(self._tracks), "dropped_by_cap": self.dropped_by_cap,
                "evicted_by_cap": self.evicted_by_cap, "dropped_stale": self.dropped_stale,
                "readmitted": self.readmitted}

    def note_congestion(self, now_ns: int) -> None:
        """The link carrying the reports is flooded at ``now_ns`` (see the class notes)."""
        if self._congested_ns is None or now_ns > self._congested_ns:
            self._congested_ns = now_ns

    def congested(self, now_ns: int) -> bool:
        """Whether the link was congested within the last ``ttl_s``."""
        return self._congested_ns is not None and now_ns - self._congested_ns <= self.ttl_ns

    def expire(self, now_ns: int) -> list[ObstacleLost]:
        """Drop the tracks not refreshed within the TTL (``flood_hold_s`` while the link is
        congested); one :class:`ObstacleLost` each."""
        ttl = self._ttl(now_ns)
        lost = [ObstacleLost(now_ns, tid) for tid, tr in self._tracks.items()
                if now_ns - tr.t_ns > ttl]
        for e in lost:
            self._forget(e.track_id, now_ns)
        return lost

    def tracks(self) -> list[ObstacleTrack]:
        """The newest report of every live track, by track id."""
        return [self._tracks[k] for k in sorted(self._tracks)]

    def current(self) -> list[Obstacle]:
        """The live tracks as planner obstacles (field ENU metres, m/s), by track id."""
        return [Obstacle(t.track_id, t.x_m, t.y_m, t.vx_mps, t.vy_mps) for t in self.tracks()]


class LinkMonitor:
    """UAV link health from HEARTBEATs.

    The link is unknown until the first HEARTBEAT, up from then on, lost once ``timeout_s``
    pass without a HEARTBEAT or any other frame of the UAV (:meth:`heard`), and up again at
    the next HEARTBEAT.

    Parameters
    ----------
    timeout_s : float
        Silence after which the link is lost (``uav_timeout_s``).
    """

    def __init__(self, timeout_s: float = 5.0) -> None:
        if not timeout_s > 0:
            raise ValueError("timeout_s must be > 0")
        self.timeout_ns = int(timeout_s * 1e9)
        self.last_heartbeat_ns: int | None = None
        self.up = False

    def heartbeat(self, t_ns: int) -> LinkHealth | None:
        """Record a HEARTBEAT; returns the ``up`` event if the link was not up."""
        if self.last_heartbeat_ns is None or t_ns > self.last_heartbeat_ns:
            self.last_heartbeat_ns = t_ns
        if self.up:
            return None
        self.up = True
        return LinkHealth(t_ns, True, "heartbeat")

    def heard(self, t_ns: int) -> None:
        """Any other authentic frame of the UAV: keeps an up link up (it does not bring a
        lost link back; only a HEARTBEAT does). Under a flood the kernel may drop the UAV's
        few HEARTBEATs among thousands of frames; its other frames still say it talks."""
        if self.up and (self.last_heartbeat_ns is None or t_ns > self.last_heartbeat_ns):
            self.last_heartbeat_ns = t_ns

    def check(self, now_ns: int) -> LinkHealth | None:
        """The ``lost`` event if the link just timed out, else None."""
        if not self.up or self.last_heartbeat_ns is None:
            return None
        if now_ns - self.last_heartbeat_ns > self.timeout_ns:
            self.up = False
            return LinkHealth(now_ns, False,
                              f"no HEARTBEAT for {self.timeout_ns / 1e9:g} s")
        return None
