"""The mission's logic, without I/O: who is where, what is known, when to plan, what to send.

The asyncio runner (:mod:`gateway.runtime.runner`) feeds it events with their receive times and
carries out what it returns; ``fieldgw replay --check`` re-runs its planning steps from
the recorded inputs. Planning is event-driven: a UGV is planned when it reaches its node
(or joins), and every UGV standing at a node is re-planned when the weights change.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from adapters.events import Hotspot, ObstacleLost, ObstacleTrack, TerrainPatch
from adapters.tracks import TrackTable
from adapters.zenoh_payloads import UgvState, Waypoint
from planner.fast import FastPlanner
from planner.field import Field
from planner.fleet import FleetState, Reason, StepResult
from planner.model import Interest, MudPatch, Obstacle, Params
from planner.safety import turn_back
from planner.weights import (
    EdgeWeights,
    MudCache,
    edge_weights,
    predict_obstacle,
    route_edges,
    snap_edge,
)

__all__ = ["Mission", "UgvSlot", "StepInputs", "run_step"]

log = logging.getLogger("fieldgw.mission")

_NODE_SNAP_M = 2.5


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
    reason: str = ""
    left_before: bool = False      # it left once: it is told to hold when it comes back
    relocate: bool = False         # a waypoint to its nearest node is due


@dataclass(frozen=True)
class StepInputs:
    """Everything a planning step depends on (recorded, so replay can re-run it)."""

    obstacles: tuple[Obstacle, ...]
    mud: tuple[MudPatch, ...]
    hotspots: tuple[Interest, ...]
    positions: tuple[int, ...]
    active: tuple[bool, ...]
    visited: tuple[int, ...]
    goals: tuple[int | None, ...]
    crossing: tuple[tuple[int, int] | None, ...]
    plan: tuple[int, ...]

    def to_json(self) -> dict[str, Any]:
        return {
            "obstacles": [[o.track_id, o.x_m, o.y_m, o.vx_mps, o.vy_mps] for o in self.obstacles],
            "mud": [{"id": m.patch_id, "severity": m.severity, "polygon_m": m.polygon_m}
                    for m in self.mud],
            "hotspots": [{"center_m": h.polygon_m[0], "radius_m": h.radius_m, "weight": h.weight}
                         for h in self.hotspots],
            "positions": list(self.positions), "active": list(self.active),
            "visited": list(self.visited), "goals": list(self.goals),
            "crossing": [list(c) if c else None for c in self.crossing], "plan": list(self.plan),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> StepInputs:
        return cls(
            tuple(Obstacle(int(o[0]), *map(float, o[1:5])) for o in d["obstacles"]),
            tuple(MudPatch(int(m["id"]), tuple(tuple(p) for p in m["polygon_m"]),
                           float(m["severity"])) for m in d["mud"]),
            tuple(Interest((tuple(h["center_m"]),), float(h["weight"]), float(h["radius_m"]))
                  for h in d.get("hotspots", [])),
            tuple(d["positions"]), tuple(bool(a) for a in d["active"]), tuple(d["visited"]),
            tuple(d["goals"]), tuple(tuple(c) if c else None for c in d["crossing"]),
            tuple(d["plan"]))


def phi_for(f: Field, hotspots: Sequence[Interest]) -> np.ndarray:
    """phi from the field's interest areas, plus hotspots from the UAV if any."""
    if not hotspots:
        return f.phi()
    return f.with_interests(tuple(f.interests) + tuple(hotspots)).phi()


def run_step(planner: FastPlanner, f: Field, p: Params, inp: StepInputs,
             mud_cache: MudCache | None = None) -> tuple[StepResult, EdgeWeights]:
    """One planning step from its recorded inputs (the runner and replay both use this)."""
    cache = mud_cache if mud_cache is not None else MudCache(f, p)
    w = edge_weights(f, inp.obstacles, cache.penalty(list(f.mud) + list(inp.mud)), p)
    visited = np.zeros(f.n_nodes, dtype=bool)
    visited[list(inp.visited)] = True
    state = FleetState(inp.positions, visited, inp.active, inp.goals, inp.crossing)
    phi = phi_for(f, inp.hotspots)
    return planner.step(w, phi, state, plan=list(inp.plan)), w


class Mission:
    """The gateway's mission state.

    Parameters
    ----------
    f : Field
    ugvs : sequence of str
        UGV ids, in planning order.
    p : Params
    starts : sequence of int, optional
        Start nodes; else each UGV's first reported position snaps to the nearest node.
    obstacle_ttl_s, hold_radius_m : float
        Track lifetime; radius around a lost obstacle inside which UGVs hold while the UAV
        link is down.
    uav_timeout_s : float
        UAV link timeout (for the ghosts of its last tracks).
    turn_back_s : float
        Seconds a UGV needs to turn round (180 degrees), for the choice between driving on
        and turning back when its way becomes unsafe.
    """

    def __init__(self, f: Field, ugvs: Sequence[str], p: Params,
                 starts: Sequence[int] = (), obstacle_ttl_s: float = 3.0,
                 hold_radius_m: float = 15.0, uav_timeout_s: float = 5.0,
                 turn_back_s: float = 0.0) -> None:
        self.f, self.p = f, p
        self.turn_back_s = turn_back_s
        self.slots = [UgvSlot(u, i) for i, u in enumerate(ugvs)]
        self.by_name = {s.name: s for s in self.slots}
        self.starts = list(starts)
        self.planner = FastPlanner(f, p)
        self.tracks = TrackTable(obstacle_ttl_s)
        self.mud: dict[int, MudPatch] = {}
        self.hotspots: dict[int, Interest] = {}
        self.visited = np.zeros(f.n_nodes, dtype=bool)
        self.phi = phi_for(f, ())
        self.goals: list[int | None] = [None] * len(self.slots)
        self.step_no = 0
        self.hold_radius_m = hold_radius_m
        self.link_up = True
        self.ghosts: dict[int, Obstacle] = {}       # last known obstacles while the link is down
        self.last_H = math.nan
        self.weights_key: bytes | None = None
        self.last_weights: EdgeWeights | None = None
        self._mud_cache = MudCache(f, p)
        self.distance_m = [0.0] * len(self.slots)
        self.min_obstacle_distance_m = math.inf        # once seen for the reaction time
        self.min_obstacle_distance_any_m = math.inf    # including the moment of first sight
        self.first_seen_ns: dict[int, int] = {}
        self.uav_heard_ns = 0
        self.decision_times_s: list[float] = []
        self.cells: dict[str, int] = {}
        self._track_sig: dict[int, tuple[int, float]] = {}
        self.last_seen: dict[int, ObstacleTrack] = {}
        self.uav_timeout_ns = int(uav_timeout_s * 1e9)

    # -- progress -------------------------------------------------------------------------

    @property
    def todo(self) -> np.ndarray:
        return self.phi > 0

    def covered_fraction(self) -> float:
        t = self.todo
        return float(self.visited[t].mean()) if t.any() else 1.0

    def done(self) -> bool:
        return bool(np.all(self.visited[self.todo]))

    def restore(self, visited: Sequence[int], positions: dict[str, int]) -> None:
        """Resume: nodes already visited and last known nodes of the UGVs."""
        self.visited[list(visited)] = True
        for name, node in positions.items():
            if name in self.by_name:
                self.by_name[name].node = node

    # -- events ---------------------------------------------------------------------------

    def on_track(self, tr: ObstacleTrack) -> bool:
        """A track report; True if it changes what the planner sees: a new track, another
        edge, another direction or a speed change of more than 10 %."""
        self.tracks.update(tr)
        self.last_seen[tr.track_id] = tr
        self.first_seen_ns.setdefault(tr.track_id, tr.t_ns)
        o = Obstacle(tr.track_id, tr.x_m, tr.y_m, tr.vx_mps, tr.vy_mps)
        sig = (snap_edge(self.f, o, self.p), o.speed_mps)
        old = self._track_sig.get(tr.track_id)
        self._track_sig[tr.track_id] = sig
        return old is None or old[0] != sig[0] or abs(old[1] - sig[1]) > 0.1 * max(old[1], 0.1)

    def on_uav_heard(self, t_ns: int) -> None:
        """Any valid message from the UAV (its tracks expire only while it talks)."""
        self.uav_heard_ns = max(self.uav_heard_ns, t_ns)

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
        return lost

    def on_patch(self, tp: TerrainPatch) -> None:
        if tp.vertices_m:
            poly = tuple(tp.vertices_m)
        else:
            poly = tuple((tp.x_m + tp.radius_m * math.cos(a), tp.y_m + tp.radius_m * math.sin(a))
                         for a in np.linspace(0, 2 * math.pi, 8, endpoint=False))
        self.mud[tp.patch_id] = MudPatch(10_000 + tp.patch_id, poly, tp.severity)

    def on_hotspot(self, h: Hotspot) -> None:
        new = Interest(((h.x_m, h.y_m),), h.weight, h.radius_m)
        if self.hotspots.get(h.hotspot_id) != new:
            self.hotspots[h.hotspot_id] = new
            self.phi = phi_for(self.f, list(self.hotspots.values()))

    def on_link(self, up: bool, t_ns: int | None = None) -> None:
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
        else:
            now = t_ns if t_ns is not None else max(
                [t.t_ns for t in self.last_seen.values()] + [0])
            window = self.uav_timeout_ns + self.tracks.ttl_ns
            self.ghosts = {}
            for tid, tr in self.last_seen.items():
                if now - tr.t_ns <= window:
                    self.ghosts[tid] = Obstacle(tid, tr.x_m, tr.y_m, tr.vx_mps, tr.vy_mps)
        self.link_up = up

    def on_joined(self, name: str) -> bool:
        s = self.by_name.get(name)
        if s is None:
            return False
        s.present = True
        return True

    def on_left(self, name: str) -> bool:
        s = self.by_name.get(name)
        if s is None:
            return False
        s.present = False
        s.target = None
        s.node = None            # where it is when it comes back is learnt again
        s.left_before = True
        self.goals[s.index] = None
        return True

    def on_state(self, name: str, st: UgvState, t_ns: int) -> bool:
        """A UGV state; returns True if the UGV now needs a plan (reached its node)."""
        s = self.by_name.get(name)
        if s is None:
            return False
        s.last_t_ns = t_ns
        if st.x_m is not None and st.y_m is not None:
            s.x_m, s.y_m = st.x_m, st.y_m
        else:
            x, y = self.f.frame.to_enu(st.lat, st.lon)
            s.x_m, s.y_m = float(x), float(y)
        if not s.present:
            s.present = True
        node = st.node
        if node is not None and not 0 <= node < self.f.n_nodes:
            node = None
        if s.node is None:
            # first fix: the configured start, else the nearest node
            if node is None:
                near = self.f.nearest_node(s.x_m, s.y_m)
                if math.hypot(*(self.f.xy_m[near] - (s.x_m, s.y_m))) <= _NODE_SNAP_M:
                    node = near
            if node is None:
                if not s.left_before:
                    return False
                # back from a freeze or a restart between nodes: drive to the nearest node
                near = self.f.nearest_node(s.x_m, s.y_m)
                s.node = s.target = near
                s.relocate = True
                return False
            s.node = node
            self.visited[node] = True
            return True
        if node is not None and s.target is not None and node == s.target:
            e = self.f.edge_index(s.node, node)
            if e >= 0:
                self.distance_m[s.index] += float(self.f.length_m[e])
            s.node, s.target = node, None
            self.visited[node] = True
            return True
        if node is not None and s.target is None and node != s.node:
            s.node = node
            self.visited[node] = True
            return True
        return False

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

    # -- planning -------------------------------------------------------------------------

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

    def inputs(self, now_ns: int, plan: Sequence[int]) -> StepInputs:
        n = len(self.slots)
        pos: list[int] = []
        active: list[bool] = []
        crossing: list[tuple[int, int] | None] = []
        visited = self.visited.copy()
        for s in self.slots:
            ok = s.present and s.node is not None
            active.append(ok)
            if not ok:
                pos.append(0)
                crossing.append(None)
                continue
            assert s.node is not None
            if s.target is not None and s.target != s.node:
                pos.append(s.target)
                crossing.append((s.node, s.target))
                visited[s.target] = True
            else:
                pos.append(s.node)
                crossing.append(None)
        # inactive UGVs park on a node no one else uses (they own nothing, block nothing)
        used = {pos[k] for k in range(n) if active[k]}
        spare = (v for v in range(self.f.n_nodes) if v not in used)
        for k in range(n):
            if not active[k]:
                pos[k] = next(spare)
        return StepInputs(tuple(self.obstacles(now_ns)), tuple(self.mud.values()),
                          tuple(self.hotspots.values()), tuple(pos), tuple(active),
                          tuple(int(v) for v in np.nonzero(visited)[0]), tuple(self.goals),
                          tuple(crossing), tuple(plan))

    def ready(self, w: EdgeWeights | None = None) -> list[int]:
        """UGVs standing at a node with nothing pending, and allowed to move.

        While the UAV link is down, UGVs near a ghost hold, except those standing on a
        danger node of ``w`` (this moment's weights): they are planned, so that they move
        off the machine's way (evade) if they can.
        """
        out = []
        for s in self.slots:
            if s.present and s.node is not None and s.target is None:
                if not self.link_up and self._near_ghost(s) and not (
                        w is not None and w.danger[s.node]):
                    continue
                out.append(s.index)
        return out

    def _near_ghost(self, s: UgvSlot) -> bool:
        if s.node is None:
            return False
        x, y = self.f.xy_m[s.node]
        return any(math.hypot(g.x_m - x, g.y_m - y) <= self.hold_radius_m
                   for g in self.ghosts.values())

    def held_by_link(self) -> list[str]:
        return [s.name for s in self.slots if s.present and not self.link_up
                and self._near_ghost(s)]

    def plan(self, now_ns: int, plan: Sequence[int] | None = None
             ) -> tuple[StepInputs, StepResult, float, bool]:
        """Run one planning step for ``plan`` (default: every ready UGV).

        Returns the inputs, the result, the decision time in seconds and whether the
        weights changed since the last step.
        """
        todo = self.ready() if plan is None else list(plan)
        return self.solve(self.inputs(now_ns, todo))

    def solve(self, inp: StepInputs) -> tuple[StepInputs, StepResult, float, bool]:
        """Run one planning step on a snapshot of the inputs (:meth:`inputs`).

        The runner takes the snapshot on the event loop and solves it in a worker thread,
        so the thread never reads state the loop is changing.
        """
        t0 = time.perf_counter()
        res, w = run_step(self.planner, self.f, self.p, inp, self._mud_cache)
        dt = time.perf_counter() - t0
        changed = w.key != self.weights_key
        self.weights_key = w.key
        self.last_weights = w
        self.step_no += 1
        self.last_H = res.H
        self.decision_times_s.append(dt)
        return inp, res, dt, changed

    def apply(self, res: StepResult, now_ns: int) -> list[tuple[str, Waypoint]]:
        """Carry out a step: the waypoints to send (moves, and holds for newly held UGVs)."""
        out = []
        self.goals = list(res.goals)
        for d in res.decisions:
            s = self.slots[d.ugv]
            if d.reason == Reason.IDLE or s.node is None:
                continue
            s.reason = d.reason
            if d.move is not None:
                s.target = d.move
                s.holding = False
                out.append((s.name, self.waypoint(s, d.move, now_ns, False)))
            elif not s.holding:
                s.holding = True
                out.append((s.name, self.waypoint(s, s.node, now_ns, True)))
        return out

    def hold_all(self, now_ns: int) -> list[tuple[str, Waypoint]]:
        out = []
        for s in self.slots:
            if s.present:
                node = s.node if s.node is not None else 0
                s.holding = True
                out.append((s.name, self.waypoint(s, node, now_ns, True)))
        return out

    def waypoint(self, s: UgvSlot, node: int, now_ns: int, hold: bool) -> Waypoint:
        s.seq += 1
        x, y = self.f.xy_m[node]
        lat, lon = self.f.frame.to_geodetic(x, y)
        g = self.goals[s.index]
        return Waypoint(s.seq, now_ns, int(node), float(lat), float(lon), float(x), float(y),
                        hold, (int(g),) if g is not None and g != node else ())

    def current_weights(self, now_ns: int) -> EdgeWeights:
        """This moment's weights and safety sets (for checking UGVs in transit)."""
        mud = self._mud_cache.penalty(list(self.f.mud) + list(self.mud.values()))
        return edge_weights(self.f, self.obstacles(now_ns), mud, self.p)

    def unsafe_in_transit(self, w: EdgeWeights) -> list[int]:
        """UGVs between nodes whose way on became unsafe and that do better to turn back
        (:func:`planner.safety.turn_back`); they are sent back."""
        out = []
        for s in self.slots:
            if s.present and s.node is not None and s.target is not None and s.target != s.node:
                a, b = self.f.xy_m[s.node], self.f.xy_m[s.target]
                ab = b - a
                L2 = float(ab @ ab)
                done = 0.0
                if L2 > 0 and not (math.isnan(s.x_m) or math.isnan(s.y_m)):
                    t = float((np.array([s.x_m, s.y_m]) - a) @ ab) / L2
                    done = min(max(t, 0.0), 1.0) * math.sqrt(L2)
                if turn_back(self.f, w, s.node, s.target, done, self.p, self.turn_back_s):
                    out.append(s.index)
        return out

    def send_back(self, k: int, now_ns: int) -> tuple[str, Waypoint]:
        s = self.slots[k]
        assert s.node is not None
        s.target = s.node
        return s.name, self.waypoint(s, s.node, now_ns, False)

    def summary(self) -> dict[str, Any]:
        return {
            "step": self.step_no, "H": self.last_H, "covered_fraction": self.covered_fraction(),
            "visited": int(self.visited[self.todo].sum()), "to_visit": int(self.todo.sum()),
            "ugvs": {s.name: {"present": s.present, "node": s.node, "target": s.target,
                              "reason": s.reason, "distance_m": round(self.distance_m[s.index], 2),
                              "cell_size": self.cells.get(s.name)}
                     for s in self.slots},
            "obstacles": len(self.tracks), "uav_link_up": self.link_up,
            "held_by_link": self.held_by_link(),
        }


