"""What the mission core knows: the UGVs, the machinery, the mud, the hotspots, the nodes
visited, and the pure questions asked of it (who is ready, what obstacles does the planner
see, what would a waypoint to node n look like).

Nothing here decides what to do; :mod:`gateway.core.mission` does, in ``handle``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from adapters.events import ObstacleLost, ObstacleTrack
from adapters.tracks import TrackTable
from adapters.zenoh_payloads import UgvState, Waypoint
from planner.field import Field
from planner.fleet import unreachable
from planner.model import Interest, MudPatch, Obstacle, Params
from planner.weights import (
    EdgeWeights,
    MudCache,
    edge_weights,
    predict_obstacle,
    route_edges,
    snap_edge,
)

from .planning import StepInputs, phi_for

__all__ = ["UgvSlot", "Settings", "MissionState", "DecisionTimes", "NODE_SNAP_M", "Refusal"]

NODE_SNAP_M = 2.5
"""A UGV's first fix within this distance of a node stands on it."""


@dataclass(frozen=True)
class Refusal:
    """A waypoint a UGV refused to drive (docs/zenoh.md, "Refused moves")."""

    node: int                        # the node it was sent to
    at: int | None                   # the node it stood on
    reason: str                      # why, in the UGV's words
    t_ns: int                        # when the gateway learnt it


@dataclass
class UgvSlot:
    """What the gateway knows of one UGV."""

    name: str
    index: int
    present: bool = False
    node: int | None = None          # node it stands on / last reached
    target: int | None = None        # node it was sent to (None: none pending)
    seq: int = 0
    x_m: float = math.nan
    y_m: float = math.nan
    last_t_ns: int = 0
    holding: bool = False
    hold_xy: tuple[float, float] | None = None   # where it was told to hold, off its node
    reason: str = ""
    left_before: bool = False      # it left once: it is told to hold when it comes back
    away: str = ""                 # it reports starting / unavailable / manual: not planned
    away_reason: str = ""          # why, in the UGV's words
    state_t_ns: int = 0            # the UGV's own stamp of the last state taken
    refused: dict[int, Refusal] = field(default_factory=dict)   # node -> its refusal
    #: (u, v): it was sent back to u from edge u -> v (machinery ahead) and has not
    #: answered yet; a refusal of u then means it cannot turn back
    sent_back: tuple[int, int] | None = None
    #: it refused to turn back (a U-turn too tight for it): never sent back again, it
    #: drives on (until it rejoins)
    no_turn_back: bool = False
    #: the nodes it cannot reach were set refused from its reported kinematics (once per
    #: presence: a person may turn or move it while it is away)
    reach_known: bool = False


@dataclass(frozen=True)
class Settings:
    """The core's knobs (from the mission config, see :func:`gateway.core.settings_from`).

    Attributes
    ----------
    obstacle_ttl_s, hold_radius_m, uav_timeout_s, turn_back_s :
        Track lifetime; radius around a ghost inside which UGVs hold while the UAV link is
        down; UAV link timeout; seconds a UGV needs to turn round.
    replan_period_s, status_period_s, max_duration_s :
        Periodic re-plan; progress line; give up after this long (0: never).
    blocked_timeout_s :
        A node no safe path reaches is given up after this long blocked.
    uav_sysid, signing_key, field_margin_m, max_obstacle_speed_mps, mavlink_stream :
        The MAVLink decoder's settings (``mavlink_stream``: serial/TCP, not datagrams).
    max_tracks :
        The most obstacle tracks held (``gateway.max_tracks``).
    mode, route_budget_s, coverage :
        Planner mode; OR-tools budget per re-route; nodes or rows.
    record_on_error :
        ``"hold"``: a failed recording write ends the mission (UGVs hold, exit 1);
        ``"continue"``: it goes on (exit 1 at the end).
    ugv_join_timeout_s :
        The mission starts when every configured UGV has joined and reported a position,
        or this long after the first one joined (docs/mission-core.md, "The start").
    first_routes_wait_s :
        At the start (mode "complete"), hold for the first route plan at most this long
        instead of driving the greedy rule until it comes; 0: do not wait.
    hold_standoff_m :
        A UGV told to hold beside the machinery stands this far back from its node
        (``gateway.hold_standoff_m``); 0: on the node.
    """

    obstacle_ttl_s: float = 3.0
    hold_radius_m: float = 15.0
    uav_timeout_s: float = 5.0
    turn_back_s: float = 0.0
    replan_period_s: float = 0.5
    status_period_s: float = 1.0
    max_duration_s: float = 0.0
    blocked_timeout_s: float = 300.0
    uav_sysid: int = 1
    signing_key: bytes | None = None
    field_margin_m: float = 50.0
    max_obstacle_speed_mps: float = 15.0
    mavlink_stream: bool = False
    max_tracks: int = 64
    mode: str = "complete"
    route_budget_s: float = 2.0
    coverage: str = "nodes"
    record_on_error: str = "hold"
    ugv_join_timeout_s: float = 10.0
    first_routes_wait_s: float = 0.0
    hold_standoff_m: float = 0.15


class DecisionTimes:
    """Planner step times: a bounded window (for percentiles) and running totals."""

    def __init__(self, window: int = 4096) -> None:
        self.recent: deque[float] = deque(maxlen=window)
        self.count = 0
        self.total_s = 0.0
        self.max_s = 0.0

    def add(self, dt_s: float) -> None:
        self.recent.append(dt_s)
        self.count += 1
        self.total_s += dt_s
        self.max_s = max(self.max_s, dt_s)

    def __len__(self) -> int:
        return self.count

    def p99_s(self) -> float:
        if not self.recent:
            return math.nan
        return float(np.percentile(np.fromiter(self.recent, float), 99))


@dataclass
class MissionState:
    """The mission's state and the pure questions about it (see module docstring)."""

    f: Field
    p: Params
    cfg: Settings
    slots: list[UgvSlot]
    starts: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        f = self.f
        self.by_name = {s.name: s for s in self.slots}
        self.tracks = TrackTable(self.cfg.obstacle_ttl_s)
        self.mud: dict[int, MudPatch] = {}
        self.hotspots: dict[int, Interest] = {}
        self.visited = np.zeros(f.n_nodes, dtype=bool)
        self.phi = phi_for(f, ())
        self.todo = self.phi > 0
        self.goals: list[int | None] = [None] * len(self.slots)
        self.step_no = 0
        self.link_up = True
        self.ghosts: dict[int, Obstacle] = {}       # last known obstacles while the link is down
        self.last_H = math.nan
        self.weights_key: bytes | None = None
        self._mud_cache = MudCache(f, self.p)
        self.distance_m = [0.0] * len(self.slots)
        self.min_obstacle_distance_m = math.inf        # once seen for the reaction time
        self.min_obstacle_distance_any_m = math.inf    # including the moment of first sight
        self.first_seen_ns: dict[int, int] = {}
        self.uav_heard_ns = 0
        self.decision_times = DecisionTimes()
        self.cells: dict[str, int] = {}
        self._track_sig: dict[int, tuple[int, float]] = {}
        self.last_seen: dict[int, ObstacleTrack] = {}
        self.uav_timeout_ns = int(self.cfg.uav_timeout_s * 1e9)
        self.hold_radius_m = self.cfg.hold_radius_m
        self.blocked: dict[int, str] = {}               # node -> cause, as the planner says
        self.blocked_since_ns: dict[int, int] = {}      # start of the current blocked spell
        self.blocked_total_ns: dict[int, int] = {}      # earlier spells, summed
        self.blocked_cause: dict[int, str] = {}
        self.given_up: dict[int, str] = {}              # blocked past blocked_timeout_s
        self.worker_restarts: dict[str, int] = {}       # planner process -> times restarted
        # coverage "rows": boxes one of whose long sides a UGV drove end to end, learnt from
        # the nodes each UGV reports reaching (an edge u -> v that is a box's long side)
        self.rows_mode = self.cfg.coverage == "rows"
        self.rows_done: set[int] = set()
        self.rows_total = len(f.boxes) if self.rows_mode else 0
        self._swath_box: np.ndarray | None = None

    # -- rows (coverage "rows") -------------------------------------------------------------

    @property
    def lane_half_width_m(self) -> float:
        """Room each side of a lattice line: half the narrowest gap between boxes (the
        shortest edge between two boxes' corners), 0.5 m if no edge crosses a gap (the rover
        bridge's own default, ``--lane-half-width-m``)."""
        nb = self.f.node_box
        if nb is None or self.f.n_edges == 0:
            return 0.5
        cross = np.asarray(nb)[self.f.src] != np.asarray(nb)[self.f.dst]
        if not cross.any():
            return 0.5
        return float(self.f.length_m[cross].min()) / 2.0

    def swath_of(self, u: int, v: int) -> int:
        """The box whose long side edge u -> v drives (-1: none, or node coverage)."""
        if not self.rows_mode or u == v:
            return -1
        if self._swath_box is None:
            from planner.swaths import swath_box

            self._swath_box = swath_box(self.f)
        e = self.f.edge_index(int(u), int(v))
        return int(self._swath_box[e]) if e >= 0 else -1

    def drove(self, u: int, v: int) -> None:
        """A UGV went from node u to node v: a box's long side counts as driven."""
        b = self.swath_of(u, v)
        if b >= 0:
            self.rows_done.add(b)

    # -- progress -------------------------------------------------------------------------

    def covered_fraction(self) -> float:
        if self.rows_mode:
            return len(self.rows_done) / self.rows_total if self.rows_total else 1.0
        t = self.todo
        return float(self.visited[t].mean()) if t.any() else 1.0

    def done(self) -> bool:
        if self.rows_mode:
            return len(self.rows_done) >= self.rows_total
        return bool(np.all(self.visited[self.todo]))

    def left_to_visit(self) -> list[int]:
        return [int(v) for v in np.nonzero(self.todo & ~self.visited)[0]]

    def restore(self, visited: Sequence[int], positions: dict[str, int]) -> None:
        """Resume: nodes already visited and last known nodes of the UGVs."""
        self.visited[list(visited)] = True
        for name, node in positions.items():
            if name in self.by_name:
                self.by_name[name].node = node

    # -- the world model --------------------------------------------------------------------

    def update_track(self, tr: ObstacleTrack) -> tuple[bool, bool] | None:
        """A track report: ``(new, changed)``, None if the table did not take it (older than
        the report held, or dropped by ``max_tracks``). ``changed``: the planner sees it
        differently now (a new track, another edge, a speed change of more than 10 %)."""
        new = tr.track_id not in self._track_sig
        if not self.tracks.update(tr):
            return None
        self.last_seen[tr.track_id] = tr
        self.first_seen_ns.setdefault(tr.track_id, tr.t_ns)
        o = Obstacle(tr.track_id, tr.x_m, tr.y_m, tr.vx_mps, tr.vy_mps)
        sig = (snap_edge(self.f, o, self.p), o.speed_mps)
        old = self._track_sig.get(tr.track_id)
        self._track_sig[tr.track_id] = sig
        return new, (old is None or old[0] != sig[0]
                     or abs(old[1] - sig[1]) > 0.1 * max(old[1], 0.1))

    def expire_tracks(self, now_ns: int) -> list[ObstacleLost]:
        """Drop the tracks the UAV stopped reporting (one :class:`ObstacleLost` each).

        A track expires after ``obstacle_ttl_s`` without a report while the UAV itself
        is heard (the machine left its view). While the UAV is silent its tracks are kept,
        predicted along their lanes, until the link is declared lost and they become
        ghosts; a silent UAV must not make the machinery vanish.
        """
        if self.link_up and now_ns - self.uav_heard_ns > self.tracks.ttl_ns:
            return []
        lost = self.tracks.expire(now_ns)
        for e in lost:
            self.first_seen_ns.pop(e.track_id, None)
            self._track_sig.pop(e.track_id, None)
        return lost

    def set_link(self, up: bool, t_ns: int) -> None:
        """The UAV link went up or down.

        When it goes down, every track reported within the link timeout plus the track
        TTL before the loss becomes a *ghost*: the machine as last seen, at its last
        reported position with its last velocity. Its way from there is closed to the UGVs
        (:meth:`ghost_obstacles`), and UGVs within ``hold_radius_m`` of its last known
        position hold (unless they stand in its way: they move off it), until the link
        returns.
        """
        if up:
            self.ghosts.clear()
        elif self.link_up:                  # (already down: the ghosts of that loss stay)
            window = self.uav_timeout_ns + self.tracks.ttl_ns
            self.ghosts = {}
            for tid, tr in self.last_seen.items():
                if t_ns - tr.t_ns <= window:
                    self.ghosts[tid] = Obstacle(tid, tr.x_m, tr.y_m, tr.vx_mps, tr.vy_mps)
        self.link_up = up

    def note_clearance(self, s: UgvSlot, t_ns: int) -> None:
        """Measure the UGV's distance to every machine, predicted to ``t_ns``.

        Two minima: over all time, and counting only machines seen for at least the
        reaction time (``safety_horizon_s``: a machine first seen next to a UGV cannot be
        avoided, the UAV saw it too late).
        """
        if math.isnan(s.x_m) or math.isnan(s.y_m):
            return
        react_ns = int(self.p.safety_horizon_s * 1e9)
        for tr in self.tracks.tracks():
            dt_s = max(0.0, (t_ns - tr.t_ns) / 1e9)
            # along its lane the machine is at most speed * dt from where it was reported:
            # skip the prediction (run for every UGV state) when it cannot set a new minimum
            near_m = math.hypot(tr.x_m - s.x_m, tr.y_m - s.y_m) - math.hypot(
                tr.vx_mps, tr.vy_mps) * dt_s
            if near_m >= self.min_obstacle_distance_any_m and (
                    near_m >= self.min_obstacle_distance_m
                    or t_ns - self.first_seen_ns.get(tr.track_id, tr.t_ns) < react_ns):
                continue
            o = self.predicted(tr, dt_s)
            d = math.hypot(o.x_m - s.x_m, o.y_m - s.y_m)
            self.min_obstacle_distance_any_m = min(self.min_obstacle_distance_any_m, d)
            if t_ns - self.first_seen_ns.get(tr.track_id, tr.t_ns) >= react_ns:
                self.min_obstacle_distance_m = min(self.min_obstacle_distance_m, d)

    def predicted(self, tr: ObstacleTrack, dt_s: float) -> Obstacle:
        """A track ``dt_s`` seconds after its report, moved along the lanes
        (:func:`planner.weights.predict_obstacle`: it turns round at the end of a row)."""
        return predict_obstacle(self.f, Obstacle(tr.track_id, tr.x_m, tr.y_m, tr.vx_mps,
                                                 tr.vy_mps), dt_s, self.p)

    def obstacles(self, now_ns: int) -> list[Obstacle]:
        """Known obstacles, predicted to ``now_ns`` along the lanes by their last velocity;
        while the UAV link is down, the ghosts of the tracks it can no longer report
        (:meth:`ghost_obstacles`)."""
        out = []
        live = set()
        for tr in self.tracks.tracks():
            live.add(tr.track_id)
            out.append(self.predicted(tr, max(0.0, (now_ns - tr.t_ns) / 1e9)))
        if not self.link_up:
            for tid, g in sorted(self.ghosts.items()):
                if tid not in live:
                    out += self.ghost_obstacles(g, now_ns)
        return out

    def ghost_obstacles(self, g: Obstacle, now_ns: int) -> list[Obstacle]:
        """A machine not seen since the link went down, as standing obstacles: where it was
        last seen, and every edge of its way from there that it could have reached since
        (its last speed over the time since it was seen, plus the safety horizon; round at
        the row end), as one standing obstacle in the middle of each edge of that way. Its
        lane is closed to the UGVs until the UAV sees it again."""
        seen = self.last_seen.get(g.track_id)
        age_s = 0.0 if seen is None else max(0.0, (now_ns - seen.t_ns) / 1e9)
        reach_m = g.speed_mps * (age_s + self.p.safety_horizon_s)
        out = [Obstacle(g.track_id, g.x_m, g.y_m)]
        for e in route_edges(self.f, g, reach_m, self.p):     # one at each edge's middle
            x, y = (self.f.xy_m[self.f.src[e]] + self.f.xy_m[self.f.dst[e]]) / 2
            out.append(Obstacle(g.track_id, float(x), float(y)))
        return out

    def current_weights(self, now_ns: int) -> EdgeWeights:
        """This moment's weights and safety sets (tests and diagnostics; the planner
        worker computes its own)."""
        mud = self._mud_cache.penalty(list(self.f.mud) + list(self.mud.values()))
        return edge_weights(self.f, self.obstacles(now_ns), mud, self.p)

    # -- the fleet --------------------------------------------------------------------------

    def inputs(self, now_ns: int, plan: Sequence[int]) -> StepInputs:
        """The planner's snapshot: obstacles predicted to ``now_ns``, the UGVs (one in
        transit counts as at its target, the edge it drives is ``crossing``), ``plan``."""
        n = len(self.slots)
        pos: list[int] = []
        active: list[bool] = []
        crossing: list[tuple[int, int] | None] = []
        visited = self.visited.copy()
        rows = set(self.rows_done)
        for s in self.slots:
            ok = s.present and s.node is not None
            active.append(ok)
            if not ok or s.node is None:
                pos.append(0)
                crossing.append(None)
                continue
            if s.target is not None and s.target != s.node:
                pos.append(s.target)
                crossing.append((s.node, s.target))
                visited[s.target] = True
                b = self.swath_of(s.node, s.target)     # driving a long side now: as done,
                if b >= 0:                              # like its target counts as visited
                    rows.add(b)
            else:
                pos.append(s.node)
                crossing.append(None)
        # inactive UGVs park on a node no one else uses (they own nothing, block nothing)
        used = {pos[k] for k in range(n) if active[k]}
        spare = (v for v in range(self.f.n_nodes) if v not in used)
        for k in range(n):
            if not active[k]:
                pos[k] = next(spare)
        refused = tuple(tuple(sorted(s.refused)) for s in self.slots)
        return StepInputs(tuple(self.obstacles(now_ns)), tuple(self.mud.values()),
                          tuple(self.hotspots.values()), tuple(pos), tuple(active),
                          tuple(np.flatnonzero(visited).tolist()), tuple(self.goals),
                          tuple(crossing), tuple(plan), tuple(sorted(rows)),
                          refused if any(refused) else (), tuple(sorted(self.given_up)))

    def refused_by_all(self) -> dict[int, str]:
        """Nodes left to visit that every UGV in the mission now (present) refused, or can
        get to only through a node it refused, with who and why: no UGV will be sent
        there, they are not covered (:func:`planner.fleet.unreachable`)."""
        fleet = [s for s in self.slots if s.present]
        if not fleet or not all(s.refused and s.node is not None for s in fleet):
            return {}
        out = unreachable(self.f, [int(s.node) for s in fleet if s.node is not None],
                          [frozenset(s.refused) for s in fleet])

        def why(s: UgvSlot, v: int) -> str:
            if v in s.refused:
                return f"{s.name} refused it: {s.refused[v].reason}"
            return (f"{s.name} cannot get there without a node it refused "
                    f"({', '.join(str(u) for u in sorted(s.refused))})")

        return {v: "; ".join(why(s, v) for s in fleet)
                for v in sorted(out) if self.todo[v] and not self.visited[v]}

    def refusals(self) -> int:
        """Refusals standing (a UGV and a node it refused to drive to)."""
        return sum(len(s.refused) for s in self.slots)

    def ready(self) -> tuple[list[int], list[int]]:
        """UGVs standing at a node with nothing pending: ``(free, held)``.

        While the UAV link is down, those near a ghost are ``held``: the planner moves one
        only if it stands on a danger node (it evades), see
        :func:`gateway.core.planning.solve`.
        """
        free, held = [], []
        for s in self.slots:
            if s.present and s.node is not None and s.target is None:
                if not self.link_up and self.near_ghost(s):
                    held.append(s.index)
                else:
                    free.append(s.index)
        return free, held

    def in_transit(self) -> list[tuple[int, int, int, float]]:
        """``(ugv, u, v, done_m)`` for each UGV driving an edge that may be sent back (not one
        that refused to turn back: it drives on)."""
        out = []
        for s in self.slots:
            if s.present and s.node is not None and s.target is not None and \
                    s.target != s.node and not s.no_turn_back:
                a, b = self.f.xy_m[s.node], self.f.xy_m[s.target]
                ab = b - a
                L2 = float(ab @ ab)
                done = 0.0
                if L2 > 0 and not (math.isnan(s.x_m) or math.isnan(s.y_m)):
                    t = float((np.array([s.x_m, s.y_m]) - a) @ ab) / L2
                    done = min(max(t, 0.0), 1.0) * math.sqrt(L2)
                out.append((s.index, s.node, s.target, done))
        return out

    def near_ghost(self, s: UgvSlot) -> bool:
        if s.node is None:
            return False
        x, y = self.f.xy_m[s.node]
        return any(math.hypot(g.x_m - x, g.y_m - y) <= self.hold_radius_m
                   for g in self.ghosts.values())

    def held_by_link(self) -> list[str]:
        return [s.name for s in self.slots if s.present and not self.link_up
                and self.near_ghost(s)]

    def waypoint(self, s: UgvSlot, node: int, now_ns: int, hold: bool,
                 at_xy_m: tuple[float, float] | None = None) -> Waypoint:
        """The next waypoint of UGV ``s`` (its sequence number counts up; any earlier
        send-back is answered by it). ``at_xy_m``: a hold's stand-off point beside ``node``
        (:func:`planner.safety.standoff`), else the node itself."""
        s.seq += 1
        s.sent_back = None
        s.hold_xy = at_xy_m if hold else None
        x, y = self.f.xy_m[node] if at_xy_m is None else at_xy_m
        lat, lon = self.f.frame.to_geodetic(x, y)
        g = self.goals[s.index]
        return Waypoint(s.seq, now_ns, int(node), float(lat), float(lon), float(x), float(y),
                        hold, (int(g),) if g is not None and g != node else ())

    def position_of(self, s: UgvSlot, st: UgvState) -> None:
        if st.x_m is not None and st.y_m is not None:
            s.x_m, s.y_m = st.x_m, st.y_m
        else:
            x, y = self.f.frame.to_enu(st.lat, st.lon)
            s.x_m, s.y_m = float(x), float(y)

    def obstacles_geojson(self) -> dict[str, Any]:
        feats = []
        for tr in self.tracks.tracks():
            feats.append({"type": "Feature", "properties": {"track_id": tr.track_id},
                          "geometry": {"type": "Point", "coordinates": [tr.lon_deg, tr.lat_deg]}})
        return {"type": "FeatureCollection", "features": feats}

    def summary(self) -> dict[str, Any]:
        """The ``progress`` part of the status (console, ``fieldgw/<field>/status``)."""
        return {
            "step": self.step_no, "H": self.last_H, "covered_fraction": self.covered_fraction(),
            "visited": int(self.visited[self.todo].sum()), "to_visit": int(self.todo.sum()),
            "ugvs": {s.name: {"present": s.present, "node": s.node, "target": s.target,
                              "reason": (f"{s.away}: {s.away_reason}" if s.away and
                                         s.away_reason else s.away or s.reason),
                              "distance_m": round(self.distance_m[s.index], 2),
                              "cell_size": self.cells.get(s.name),
                              **({"refused": {str(v): r.reason
                                              for v, r in sorted(s.refused.items())}}
                                 if s.refused else {}),
                              **({"away": s.away, "away_reason": s.away_reason}
                                 if s.away else {})}
                     for s in self.slots},
            "obstacles": len(self.tracks), "uav_link_up": self.link_up,
            "held_by_link": self.held_by_link(),
            "blocked": {str(v): c for v, c in sorted(self.blocked.items())},
            **({"refusals": self.refusals(),
                "refused_by_all": {str(v): c for v, c in self.refused_by_all().items()}}
               if self.refusals() else {}),
            "worker_restarts": dict(sorted(self.worker_restarts.items())),
            **self.rows_summary(),
        }

    def rows_summary(self) -> dict[str, Any]:
        """Coverage "rows": ``rows_covered`` of ``rows_total`` (empty in node coverage)."""
        if not self.rows_mode:
            return {}
        return {"coverage": "rows", "rows_covered": len(self.rows_done),
                "rows_total": self.rows_total}
