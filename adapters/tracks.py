"""Obstacle tracks and UAV link health over time (pure: the caller passes the clock).

:class:`TrackTable` keeps the newest report of every obstacle track and expires a track not
refreshed within ``ttl_s``. :class:`LinkMonitor` says when the UAV link is lost (no HEARTBEAT
for ``timeout_s``) and when it is back (the next HEARTBEAT).
"""

from __future__ import annotations

from adapters.events import LinkHealth, ObstacleLost, ObstacleTrack
from planner.model import Obstacle

__all__ = ["TrackTable", "LinkMonitor"]


class TrackTable:
    """The obstacle tracks currently alive.

    Parameters
    ----------
    ttl_s : float
        A track whose newest report is older than this expires.

    Examples
    --------
    >>> t = TrackTable(ttl_s=3.0)
    >>> t.update(ObstacleTrack(0, 7, "adsb", 0.0, 0.0, 1.0, 2.0, 0.5, 0.0))
    >>> [o.track_id for o in t.current()]
    [7]
    >>> [e.track_id for e in t.expire(3_000_000_001)]
    [7]
    >>> t.current()
    []
    """

    def __init__(self, ttl_s: float = 3.0) -> None:
        if not ttl_s > 0:
            raise ValueError("ttl_s must be > 0")
        self.ttl_ns = int(ttl_s * 1e9)
        self._tracks: dict[int, ObstacleTrack] = {}

    def __len__(self) -> int:
        return len(self._tracks)

    def update(self, track: ObstacleTrack) -> None:
        """Record a report; an older report than the one held is ignored."""
        old = self._tracks.get(track.track_id)
        if old is None or track.t_ns >= old.t_ns:
            self._tracks[track.track_id] = track

    def expire(self, now_ns: int) -> list[ObstacleLost]:
        """Drop the tracks not refreshed within the TTL; one :class:`ObstacleLost` each."""
        lost = [ObstacleLost(now_ns, tid) for tid, tr in self._tracks.items()
                if now_ns - tr.t_ns > self.ttl_ns]
        for e in lost:
            del self._tracks[e.track_id]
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
    pass without one, and up again at the next.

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

    def check(self, now_ns: int) -> LinkHealth | None:
        """The ``lost`` event if the link just timed out, else None."""
        if not self.up or self.last_heartbeat_ns is None:
            return None
        if now_ns - self.last_heartbeat_ns > self.timeout_ns:
            self.up = False
            return LinkHealth(now_ns, False,
                              f"no HEARTBEAT for {self.timeout_ns / 1e9:g} s")
        return None
