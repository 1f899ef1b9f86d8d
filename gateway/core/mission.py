"""The mission core: every input in, every decision made here, what to do out as data.

``Mission.handle(event, now_ns) -> list[Action]`` is the one entry point (h11's shape): the
runner (:mod:`gateway.runtime.runner`) turns I/O into :mod:`gateway.core.events` and carries
out the :mod:`gateway.core.actions`; ``fieldgw replay --check`` feeds the recorded inputs
through the same object and compares what comes out; the unit tests drive it with fake
time. No sockets, no clock, no threads in here.

Following one ADSB detection from the datagram to the waypoint, all in this file:

1. :meth:`Mission.handle` gets :class:`MavlinkIn`; :meth:`_datagram` decodes it with the
   sans-I/O :class:`adapters.mavlink_codec.MavlinkDecoder` into an ``ObstacleTrack``;
2. :meth:`_uav_event` records it, updates the track table and, if the planner would see it
   differently (new, another edge, another speed), marks a plan as needed;
3. :meth:`_maybe_plan` (end of every ``handle``) snapshots the state into a
   :class:`gateway.core.planning.PlanJob` and returns :class:`RequestPlan`;
4. the planner worker runs :func:`gateway.core.planning.solve` (the planner:
   :mod:`planner.fast`) and the runner hands back :class:`PlanDone`;
5. :meth:`_plan_done` applies the decisions: :class:`SendWaypoint` per UGV that moves,
   :class:`Record` of the step on ``/planner/step``.

Planning is event-driven: a UGV is planned when it reaches its node (or joins), every UGV
standing at a node when what the planner sees changes, and all of them every
``replan_period_s`` (:class:`Tick`). One job is in flight at a time; what happens meanwhile
is planned next.

Phases: the core starts in :attr:`Mission.phase` ``"running"``, or ``"surveying"`` (no
planning, the UGVs hold) until :meth:`start_running` is called; see docs/mission-core.md.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from adapters.events import (
    Hotspot,
    LinkHealth,
    ObstacleLost,
    ObstacleTrack,
    RowBox,
    TerrainPatch,
    UavState,
)
from adapters.mavlink_codec import MavlinkDecoder, RawFrame, field_bounds_of
from adapters.topics import (
    TOPIC_HOTSPOTS,
    TOPIC_OBSTACLES,
    TOPIC_PLANNER_ROUTES,
    TOPIC_PLANNER_STEP,
    TOPIC_ROWS,
    TOPIC_TERRAIN,
    TOPIC_UAV_STATE,
)
from adapters.tracks import FLOOD_FRAMES_PER_S, TrackTable
from adapters.zenoh_payloads import Plan, PlanUgv, UgvState, is_away
from planner.field import Field
from planner.fleet import Reason
from planner.model import Interest, MudPatch, Obstacle, Params
from planner.weights import near_field

from .actions import (
    Action,
    Finish,
    Log,
    PublishPlan,
    Record,
    RecordVizObstacles,
    RecordVizUgv,
    RequestPlan,
    RequestRoutes,
    RestartWorker,
    SendWaypoint,
)
from .events import (
    FieldRebuilt,
    Joined,
    Left,
    MavlinkIn,
    PlanDone,
    RecordingFailed,
    Resumed,
    RoutesDone,
    StateIn,
    Stop,
    Tick,
    WorkerDied,
)
from .planning import PlanJob, PlanOutcome, RouteJob, StepInputs, phi_for, run_step
from .rows import BoxBlocking
from .state import NODE_SNAP_M, MissionState, Refusal, Settings, UgvSlot

__all__ = ["Mission", "UgvSlot", "StepInputs", "Settings", "run_step", "phi_for",
           "RUNNING", "SURVEYING", "FINISHED"]

INFO, WARNING, ERROR = logging.INFO, logging.WARNING, logging.ERROR
RUNNING, SURVEYING, FINISHED = "running", "surveying", "finished"
#: A planner process that dies this many times within this window stops the mission; fewer
#: deaths are restarted (Mission._worker_died).
WORKER_DEATHS, WORKER_DEATHS_WINDOW_S = 3, 60.0


def _same_point(a: tuple[float, float] | None, b: tuple[float, float] | None) -> bool:
    """Two hold points (None: on the node) within 5 cm of each other."""
    if a is None or b is None:
        return a is b
    return math.hypot(a[0] - b[0], a[1] - b[1]) <= 0.05


def _metres(d: float) -> float | None:
    return None if math.isinf(d) else round(d, 3)


@dataclass
class _Pending:
    job: PlanJob
    sent_ns: int
    supersedes: bool = False        # it replaced a job in flight (so it is not replaced)


class Mission(MissionState):
    """The mission core (see module docstring).

    Parameters
    ----------
    f : Field
    ugvs : sequence of str
        UGV ids, in planning order.
    p : Params
        Planner parameters (with the gateway's safety horizon and UGV speed).
    starts : sequence of int, optional
        Start nodes, one per UGV (``mission.starts``): a UGV whose first fix (without a node
        id) is within :data:`NODE_SNAP_M` of its start stands on it; else, and without
        starts, its first fix snaps to the nearest node within that distance.
    settings : Settings
        Timeouts, periods, the MAVLink decoder's settings.
    phase : str
        ``"running"`` (default) or ``"surveying"``.
    route_planner : callable, optional
        ``route_planner(job) -> bool``: whether routes are wanted (mode "complete" with
        ``planner.routes`` available); None: never.
    """

    def __init__(self, f: Field, ugvs: Sequence[str], p: Params, starts: Sequence[int] = (),
                 settings: Settings | None = None, phase: str = RUNNING, **legacy: Any) -> None:
        cfg = settings or Settings(**{k: v for k, v in legacy.items()
                                      if k in Settings.__dataclass_fields__})
        super().__init__(f, p, cfg, [UgvSlot(u, i) for i, u in enumerate(ugvs)], list(starts))
        bounds = field_bounds_of(f.xy_m)
        self.tracks = TrackTable(cfg.obstacle_ttl_s, max_tracks=cfg.max_tracks,
                                 field_bounds=bounds)
        self.decoder = MavlinkDecoder(
            f.frame, cfg.uav_sysid, cfg.signing_key, field_bounds=bounds,
            field_margin_m=cfg.field_margin_m, max_obstacle_speed_mps=cfg.max_obstacle_speed_mps,
            uav_timeout_s=cfg.uav_timeout_s, emit_raw=False)
        self.phase = phase
        self._accepted = 0
        self._frames = 0                    # datagrams since _frames_t0 (the flood check)
        self._frames_t0: int | None = None
        self.plan_needed = True
        self.pending: _Pending | None = None
        self._weights_dirty = False   # a detection changed what the weights would be
        self._job_no = 0
        self._last_job_ns = 0
        self._next_status_ns: int | None = None
        self._started_ns: int | None = None
        self._last_cov = -1.0
        self.recording_error = ""
        self.routes: Any = None                   # planner.routes.RoutePlan, mode "complete"
        self.routes_wanted = cfg.mode == "complete" and _routes_available()
        self.routes_pending: RouteJob | None = None
        self._route_job_no = 0
        self._next_routes_ns = 0
        self._routes_job = 0
        self._routes_dirty = self.routes_wanted
        self._deaths: dict[str, list[int]] = {}   # worker -> its deaths (ns) in the window
        self._first_join_ns: int | None = None    # the start: docs/mission-core.md
        self._fleet_in_ns: int | None = None
        self._wait_logged = False
        self._uav_wait_logged = False
        self._go = False                          # the first moves may go out
        self.result: dict[str, Any] = {}
        self._out: list[Action] = []
        self._start_warned: set[str] = set()      # UGVs not found at their start
        # coverage "rows": blocked boxes and the ones given up (gateway/core/rows.py)
        self.box_blocking = BoxBlocking(f) if self.rows_mode else None

    # =====================================================================================
    # The entry point

    def handle(self, ev: Any, now_ns: int) -> list[Action]:
        """Take one input that happened at ``now_ns``; return what to do, in order."""
        out: list[Action] = []
        self._out = out
        if self.phase == FINISHED:
            return out
        if self._started_ns is None:
            self._started_ns = now_ns
        if isinstance(ev, MavlinkIn):
            self._datagram(ev.data, now_ns)
        elif isinstance(ev, StateIn):
            self._ugv_state(ev.state, now_ns)
        elif isinstance(ev, Tick):
            self._tick(now_ns)
        elif isinstance(ev, PlanDone):
            self._plan_done(ev, now_ns)
        elif isinstance(ev, Joined):
            self._joined(ev.ugv, now_ns)
        elif isinstance(ev, Left):
            self._left(ev.ugv)
        elif isinstance(ev, RoutesDone):
            self._routes_done(ev, now_ns)
        elif isinstance(ev, Resumed):
            self._resumed(ev)
        elif isinstance(ev, WorkerDied):
            self._worker_died(ev, now_ns)
        elif isinstance(ev, FieldRebuilt):
            self._field_rebuilt(ev, now_ns)
        elif isinstance(ev, RecordingFailed):
            self._recording_failed(ev.error, now_ns)
        elif isinstance(ev, Stop):
            self.finish(ev.reason, now_ns, 0)
        else:
            raise TypeError(f"the mission core cannot handle {type(ev).__name__}")
        if self._first_join_ns is None and any(s.present for s in self.slots):
            self._first_join_ns = now_ns        # the start's timeout counts from here
        if self.phase == RUNNING and self._fleet_in(now_ns):
            self._maybe_plan(now_ns)
        return out

    def _fleet_in(self, now_ns: int) -> bool:
        """The start: True once every configured UGV has joined and reported a position,
        or ``ugv_join_timeout_s`` after the first one joined; until then the joined UGVs
        are told to hold and nothing is planned. The first route plan is asked for then, so
        it covers the fleet, and (``first_routes_wait_s`` > 0) waited for that long at
        most, instead of driving the greedy rule meanwhile. Decided from the inputs and
        their times only, so replay reproduces it (docs/mission-core.md, "The start")."""
        if self._go:
            return True
        if self._first_join_ns is None:
            return False
        ready = [s for s in self.slots if s.present and s.node is not None]
        if self._fleet_in_ns is None:
            missing = [s.name for s in self.slots if not s.present or s.node is None]
            left_s = self.cfg.ugv_join_timeout_s - (now_ns - self._first_join_ns) / 1e9
            if missing and left_s > 0:
                if ready and not self._wait_logged:      # once, when the first one stands
                    self._wait_logged = True
                    self._log(INFO, f"waiting for UGVs: {', '.join(missing)} "
                                    f"({left_s:.0f} s left)")
                self._hold_ready(ready, now_ns)
                return False
            self._fleet_in_ns = now_ns
            self.plan_needed = True
            if missing:
                self._log(WARNING, f"{', '.join(missing)} not in after "
                                   f"{self.cfg.ugv_join_timeout_s:.0f} s: mission starts with "
                                   f"{len(self.slots) - len(missing)} UGVs, the others join "
                                   "later")
            else:
                self._log(INFO, f"all {len(self.slots)} UGVs in: mission starts")
            wait_s = self.cfg.first_routes_wait_s
            if self.routes_wanted and wait_s > 0 and self.routes_pending is None:
                self._request_routes(now_ns)
        if self.routes is None and self.routes_pending is not None and (
                now_ns - self._fleet_in_ns < int(self.cfg.first_routes_wait_s * 1e9)):
            self._hold_ready(ready, now_ns)         # waiting for the first route plan
            return False
        if self.uav_heard_ns == 0 and \
                now_ns - self._first_join_ns < int(self.cfg.ugv_join_timeout_s * 1e9):
            # nothing heard from the UAV yet: no machinery known is not no machinery
            if not self._uav_wait_logged:
                self._uav_wait_logged = True
                self._log(INFO, "waiting for the UAV: the UGVs hold until it reports "
                                "(machinery it has not seen yet may be on the field)")
            self._hold_ready(ready, now_ns)
            return False
        if self.uav_heard_ns == 0:
            self._log(WARNING, f"no word from the UAV {self.cfg.ugv_join_timeout_s:.0f} s "
                               "after the first UGV joined: the UGVs drive without machinery "
                               "reports")
        self._go = True
        return True

    def _hold_ready(self, ready: list[UgvSlot], now_ns: int) -> None:
        for s in ready:
            if not s.holding and s.node is not None:
                s.holding = True
                self._send(s, s.node, now_ns, True)

    def _log(self, level: int, text: str) -> None:
        self._out.append(Log(level, text))

    def _send(self, s: UgvSlot, node: int, now_ns: int, hold: bool) -> None:
        self._out.append(SendWaypoint(s.name, self.waypoint(s, node, now_ns, hold)))

    # =====================================================================================
    # MAVLink: datagram -> domain events -> the world model

    def _datagram(self, data: bytes, now_ns: int) -> None:
        self._frames += 1
        dec = self.decoder
        recv = dec.receive_stream if self.cfg.mavlink_stream else dec.receive_datagram
        events = recv(data, now_ns)
        accepted = sum(dec.accepted.values())
        if accepted != self._accepted:       # any valid frame from the UAV, HEARTBEAT too
            self._accepted = accepted
            # ... or, when a companion sends the detections, a frame of the companion: the
            # autopilot alone talking must not let the machinery's tracks expire
            heard = dec.detections_heard_ns()
            self.uav_heard_ns = max(self.uav_heard_ns, now_ns if heard is None else heard)
        for ev in events:
            self._uav_event(ev, now_ns)
        self._lost(self.tracks.take_lost(), now_ns, "replaced")

    def _uav_event(self, ev: Any, t_ns: int) -> None:
        if not isinstance(ev, LinkHealth | UavState) or self.decoder.detections_heard_ns() is None:
            self.uav_heard_ns = max(self.uav_heard_ns, t_ns)
        if isinstance(ev, ObstacleTrack):
            self._track(ev, t_ns)
        elif isinstance(ev, TerrainPatch):
            fresh = ev.patch_id not in self.mud
            self._patch(ev)
            self._out.append(Record(TOPIC_TERRAIN, ev, t_ns))
            if fresh:
                self._log(INFO, f"mud patch {ev.patch_id} reported, severity {ev.severity:.1f}")
                self.plan_needed = True
        elif isinstance(ev, Hotspot):
            new = Interest(((ev.x_m, ev.y_m),), ev.weight, ev.radius_m)
            self._out.append(Record(TOPIC_HOTSPOTS, ev, t_ns))
            if self.hotspots.get(ev.hotspot_id) != new:
                fresh = ev.hotspot_id not in self.hotspots
                self.hotspots[ev.hotspot_id] = new
                self.phi = phi_for(self.f, list(self.hotspots.values()))
                self.todo = self.phi > 0
                if fresh:
                    self._routes_dirty = self.routes_wanted
        elif isinstance(ev, RowBox):
            self._out.append(Record(TOPIC_ROWS, ev, t_ns))
        elif isinstance(ev, UavState):
            self._out.append(Record(TOPIC_UAV_STATE, ev, t_ns))
        elif isinstance(ev, LinkHealth):
            self._link(ev, t_ns)
        elif isinstance(ev, RawFrame):
            pass

    def _track(self, tr: ObstacleTrack, t_ns: int) -> None:
        self._out.append(Record(TOPIC_OBSTACLES, tr, t_ns))
        got = self.update_track(tr)
        if got is None:                     # older than the report held, or over the cap
            return
        new, changed = got
        if new:
            self._log(INFO, f"machinery {tr.track_id} seen at ({tr.x_m:.1f}, {tr.y_m:.1f}) m, "
                            f"{math.hypot(tr.vx_mps, tr.vy_mps):.1f} m/s")
        # a refresh that keeps it on the same edge at the same speed waits for the period
        if changed:
            self.plan_needed = True
            self._weights_dirty = True

    def _patch(self, tp: TerrainPatch) -> None:
        if tp.vertices_m:
            poly = tuple(tp.vertices_m)
        else:
            poly = tuple((tp.x_m + tp.radius_m * math.cos(a), tp.y_m + tp.radius_m * math.sin(a))
                         for a in np.linspace(0, 2 * math.pi, 8, endpoint=False))
        self.mud[tp.patch_id] = MudPatch(10_000 + tp.patch_id, poly, tp.severity)

    def _link(self, ev: LinkHealth, t_ns: int) -> None:
        self.set_link(ev.up, t_ns)
        self._out.append(Record(TOPIC_UAV_STATE, ev, t_ns))
        if ev.up:
            self._log(INFO, "UAV link up")
        else:
            self._log(WARNING, f"UAV link lost ({ev.reason}); UGVs within "
                               f"{self.hold_radius_m:.0f} m of the last known machinery hold")
        self.plan_needed = True

    def _lost(self, lost: list[ObstacleLost], now_ns: int, why: str = "") -> None:
        for e in lost:
            self.first_seen_ns.pop(e.track_id, None)
            self._track_sig.pop(e.track_id, None)
            if why:
                self._log(INFO, f"machinery track {e.track_id} {why} (track table full)")
            else:
                self._log(INFO, f"machinery {e.track_id} not seen for "
                                f"{self.tracks.ttl_ns / 1e9:.0f} s: track dropped")
            self._out.append(Record(TOPIC_OBSTACLES, e, e.t_ns))
            self.plan_needed = True
            # a job in flight is replaced only if the track weighed on the weights: not for
            # a standing machine that had left the field (on no edge, near no node)
            self._weights_dirty = self._weights_dirty or self._weighed(e.track_id)

    def _weighed(self, track_id: int) -> bool:
        """Whether a lost track can have weighed on the weights: moving, or standing near
        enough to the field to be on an edge or near a node (``near_field``); True when
        its last report is unknown."""
        tr = self.last_seen.get(track_id)
        if tr is None or tr.vx_mps or tr.vy_mps or not math.isfinite(tr.x_m + tr.y_m):
            return True
        return bool(near_field(self.f, [Obstacle(tr.track_id, tr.x_m, tr.y_m)], self.p))

    def _expire(self, now_ns: int) -> None:
        """Expired tracks, the UAV link timeout, and last-seen reports too old to become
        ghosts (so nothing grows with every track ever heard)."""
        self._flood_check(now_ns)
        self._lost(self.expire_tracks(now_ns), now_ns)
        for ev in self.decoder.tick(now_ns):
            self._link(ev, now_ns)
        if self.link_up and len(self.last_seen) > len(self.tracks):
            window = self.uav_timeout_ns + self.tracks.ttl_ns
            for tid in [k for k, tr in self.last_seen.items() if now_ns - tr.t_ns > window]:
                del self.last_seen[tid]

    def _flood_check(self, now_ns: int) -> None:
        """More datagrams than any UAV sends (:data:`FLOOD_FRAMES_PER_S`): the link is
        flooded, its reports late or lost, so tracks are held longer (TrackTable notes)."""
        if self._frames_t0 is None:
            self._frames_t0, self._frames = now_ns, 0
            return
        dt_ns = now_ns - self._frames_t0
        if dt_ns < 250_000_000:
            return
        if self._frames * 1e9 / dt_ns > FLOOD_FRAMES_PER_S:
            self.tracks.note_congestion(now_ns)
        self._frames_t0, self._frames = now_ns, 0

    # =====================================================================================
    # UGVs: presence and states

    def _joined(self, name: str, now_ns: int) -> None:
        s = self.by_name.get(name)
        if s is None:
            return
        if s.away:        # its token, but it still says it is not ours: its state decides
            self._log(INFO, f"{name}'s token is there, but it last reported {s.away}: not "
                            "planned until it reports a driving status")
            return
        back = s.left_before
        s.present = True
        self._log(INFO, f"{name} {'is back: told to hold, then rejoins' if back else 'joined'}")
        if back and s.refused:          # turned, moved or set up anew meanwhile: try again
            self._log(INFO, f"{name} is back: the {len(s.refused)} moves it refused "
                            f"(to node {', '.join(str(v) for v in sorted(s.refused))}) "
                            "may be sent to it again")
            s.refused.clear()
        if back and s.no_turn_back:
            s.no_turn_back = False
        if back:
            s.reach_known = False         # its reach is worked out again where it is now
        if back and not math.isnan(s.x_m):
            self._send(s, self.f.nearest_node(s.x_m, s.y_m), now_ns, True)
        self._routes_dirty = self.routes_wanted
        self.plan_needed = True

    def _left(self, name: str, why: str = "lost") -> None:
        s = self.by_name.get(name)
        if s is None or (s.away and not s.present):
            return                   # already out (it said it is away): nothing to share again
        s.present = False
        s.target = None
        s.node = None            # where it is when it comes back is learnt again
        s.left_before = True
        self.goals[s.index] = None
        self._log(WARNING, f"{name} left ({why}); its cell is shared among the others")
        self._routes_dirty = self.routes_wanted
        self.plan_needed = True

    def _ugv_state(self, st: UgvState, now_ns: int) -> None:
        s = self.by_name.get(st.ugv)
        if s is None:
            return
        if st.t_ns < s.state_t_ns:
            return       # older than the last one taken (a late sample: a stale "starting")
        s.state_t_ns = st.t_ns
        s.last_t_ns = now_ns
        if is_away(st.status):
            self._ugv_away(s, st, now_ns)
            return
        if s.away:                  # back from starting / unavailable / manual: it rejoins
            self._log(INFO, f"{s.name} reports {st.status!r} again (was {s.away})")
            s.away = s.away_reason = ""
            if not s.present:
                self._joined(s.name, now_ns)
        self.position_of(s, st)
        s.present = True
        if st.refused_node is not None:
            self._refusal(s, st, now_ns)
        if self._arrived(s, st, now_ns):
            self.plan_needed = True
        if st.turn_radius_m is not None and not s.reach_known and s.node is not None:
            self._kinematic_reach(s, st, now_ns)
        self.note_clearance(s, now_ns)
        self._out.append(RecordVizUgv(s.name, st.lat, st.lon, st.heading_deg, now_ns))

    def _refusal(self, s: UgvSlot, st: UgvState, now_ns: int) -> None:
        """The UGV refused the waypoint it was sent (``refused_node``: a move it cannot
        make, say a turn too tight for it in the lane) and stands where it was: that node
        is not sent to it again (until it rejoins); the planner gives it to another UGV,
        and if every UGV refused it, it is not covered (docs/zenoh.md, "Refused moves")."""
        v = st.refused_node
        if v is not None and s.sent_back is not None and v == s.sent_back[0] == s.target:
            self._refused_turn_back(s, st, now_ns)
            return
        if v is None or s.target is None or v != s.target or v == s.node or v in s.refused:
            return                          # not the move outstanding: an old reason
        why = st.reason.split(" refused: ", 1)[-1] if st.reason else "refused"
        s.refused[v] = Refusal(v, s.node, why, now_ns)
        s.target = None                     # it stands on s.node: planned again from there
        s.holding = False
        self.goals[s.index] = None
        others = [o.name for o in self.slots if o is not s and v not in o.refused]
        then = (f"node {v} goes to another UGV ({', '.join(others)})" if others else
                f"every UGV refused node {v}: it is not covered")
        self._log(WARNING, f"{s.name} refused to drive from node {s.node} to node {v}: "
                           f"{why}; {then}")
        self._routes_dirty = self.routes_wanted
        self.plan_needed = True

    def _kinematic_reach(self, s: UgvSlot, st: UgvState, now_ns: int) -> None:
        """A UGV that reports its minimum turning radius (``turn_radius_m``): the nodes it
        cannot reach from where it stands and faces, making only the turns that fit in the
        field's lanes (:func:`planner.kinematics.reachable`), count as refused by it from the
        start, with the reason: the planner gives them to the others, or, if no UGV can reach
        them, they are reported not covered (``covered except refused nodes``) instead of
        being sent one at a time and refused (measured before on three PX4 Ackermann SITL
        rovers: the mission timed out at 12 %). One that cannot turn round in the lane is
        never sent back (it drives on). Worked out once per presence (docs/zenoh.md, "Refused
        moves")."""
        from planner.kinematics import reachable, turn_fits, turn_room_m

        assert s.node is not None
        s.reach_known = True
        radius = float(st.turn_radius_m or 0.0)
        if radius <= 0:
            return
        half = self.lane_half_width_m
        ok = reachable(self.f, s.node, st.heading_deg, radius, half)
        if not turn_fits(radius, half, 0.0, 180.0):
            s.no_turn_back = True
        out = [v for v in range(self.f.n_nodes) if not ok[v] and v not in s.refused]
        why = (f"out of its reach from node {s.node} heading {st.heading_deg:.0f}°: a 90° turn "
               f"needs {turn_room_m(radius, 90.0):.2f} m beside the lattice line (minimum "
               f"turning radius {radius:.2f} m), the lanes leave {half:.2f} m")
        for v in out:
            s.refused[v] = Refusal(v, s.node, why, now_ns)
        self._log(WARNING if out else INFO,
                  f"{s.name} turns no tighter than {radius:.2f} m: it can reach "
                  f"{int(ok.sum())} of {self.f.n_nodes} nodes from node {s.node}"
                  + (f" ({why}); the others go to other UGVs" if out else "")
                  + ("; it cannot turn round in a lane, so it is never sent back"
                     if s.no_turn_back else ""))
        if out:
            self._routes_dirty = self.routes_wanted
            self.plan_needed = True

    def _refused_turn_back(self, s: UgvSlot, st: UgvState, now_ns: int) -> None:
        """The UGV, sent back to node u from edge u -> v because machinery was ahead, refused
        the U-turn (a vehicle that cannot turn round in the lane). It stands on that edge: it
        drives on to v, the only way it has off it, and is never sent back again (until it
        rejoins); left where it is, it would wait on the machinery's way (measured on a PX4
        Ackermann SITL rover: the tractor passed it at 0.09 m)."""
        assert s.sent_back is not None
        u, v = s.sent_back
        why = st.reason.split(" refused: ", 1)[-1] if st.reason else "refused"
        s.sent_back = None
        s.no_turn_back = True
        s.holding = False
        self._log(WARNING, f"{s.name} cannot turn back to node {u}: {why}; it drives on to "
                           f"node {v}, and is not sent back again")
        s.target = v
        self._send(s, v, now_ns, False)
        self.plan_needed = True

    def _ugv_away(self, s: UgvSlot, st: UgvState, now_ns: int) -> None:
        """A UGV that says it is not the gateway's to drive (``starting``: not joined yet;
        ``unavailable``; ``manual``: a person took it): it counts as gone, its cell goes to the
        others, and nothing is sent to it until it reports a driving status again
        (docs/zenoh.md, "UGV state")."""
        if st.status != s.away or (st.status != "starting" and st.reason != s.away_reason):
            level = INFO if st.status == "starting" else WARNING
            self._log(level, f"{s.name} is {st.status}" + (f": {st.reason}" if st.reason
                                                            else ""))
        s.away, s.away_reason = st.status, st.reason
        if s.present:
            s.away = ""                          # so that _left does its work once
            self._left(s.name, f"{st.status}: {st.reason}" if st.reason else st.status)
            s.away = st.status
        if st.status == "manual" and (st.lat, st.lon) != (0.0, 0.0):
            self.position_of(s, st)              # where a person drives it, for the views
            self._out.append(RecordVizUgv(s.name, st.lat, st.lon, st.heading_deg, now_ns))

    def _arrived(self, s: UgvSlot, st: UgvState, now_ns: int) -> bool:
        """Where the UGV stands now; True if it reached a node (it needs a plan)."""
        node = st.node
        if node is not None and not 0 <= node < self.f.n_nodes:
            node = None
        stale = getattr(self, "node_ids_stale", None)       # survey: after a field rebuild
        if stale and s.name in stale and node is not None:
            if math.hypot(*(self.f.xy_m[node] - (s.x_m, s.y_m))) > NODE_SNAP_M:
                node = None            # a node id of the old graph: not believed
            else:
                stale.discard(s.name)
        if s.node is None:
            # first fix: the node id it reports if its position agrees (an impostor's state
            # 30-300 m off claiming a node must not put the UGV there: tests/
            # test_zenoh_impostor.py), else the configured start if it stands on it, else the
            # nearest node
            if node is not None and not (math.isnan(s.x_m) or math.isnan(s.y_m)) and \
                    math.hypot(*(self.f.xy_m[node] - (s.x_m, s.y_m))) > NODE_SNAP_M:
                node = None
            if node is None:
                node = self._first_node(s)
            if node is None:
                if s.left_before:
                    # back from a freeze or a restart between nodes: to the nearest node first
                    near = self.f.nearest_node(s.x_m, s.y_m)
                    s.node = s.target = near
                    self._log(INFO, f"{s.name} is between nodes: sent to node {near} first")
                    self._send(s, near, now_ns, False)
                return False
            s.node = node
            self.visited[node] = True
            return True
        if node is not None and s.target is not None and node == s.target:
            e = self.f.edge_index(s.node, node)
            if e >= 0:
                self.distance_m[s.index] += float(self.f.length_m[e])
            self.drove(s.node, node)             # coverage "rows": a long side driven
            s.node, s.target = node, None
            self.visited[node] = True
            return True
        if node is not None and s.target is None and node != s.node:
            self.drove(s.node, node)
            s.node = node
            self.visited[node] = True
            return True
        return False

    def _resumed(self, ev: Resumed) -> None:
        """``run --resume``: the nodes visited, the UGVs' last nodes and (coverage "rows")
        the boxes whose long side was driven, as the earlier run left them."""
        self.restore(ev.visited, ev.positions)
        rows = ""
        if self.rows_mode:
            done = {int(b) for b in ev.rows_done if 0 <= b < self.rows_total}
            self.rows_done |= done
            rows = f", {len(done)} of {self.rows_total} rows already driven"
        self._log(INFO, f"resumed from {ev.source}: {len(ev.visited)} nodes already visited"
                        f"{rows}")

    def _first_node(self, s: UgvSlot) -> int | None:
        """The node a UGV that reported no node id stands on at its first fix: its start
        (``mission.starts``) if it is within :data:`NODE_SNAP_M` of it, even if another node
        is nearer; else the nearest node within that distance (None: on no node). A start
        it is not at is warned about once, and the UGV starts where it is: the gateway does
        not drive it across the field to a start the planner does not need."""
        xy = (s.x_m, s.y_m)
        start = self.starts[s.index] if s.index < len(self.starts) else -1
        if 0 <= start < self.f.n_nodes:
            d_m = math.hypot(*(self.f.xy_m[start] - xy))
            if d_m <= NODE_SNAP_M:
                return int(start)
        near = self.f.nearest_node(s.x_m, s.y_m)
        on = math.hypot(*(self.f.xy_m[near] - xy)) <= NODE_SNAP_M
        if start >= 0 and s.name not in self._start_warned:
            self._start_warned.add(s.name)
            where = (f"first position is {d_m:.1f} m from its start node {start}"
                     if 0 <= start < self.f.n_nodes else
                     f"start node {start} is not on the field ({self.f.n_nodes} nodes)")
            self._log(WARNING, f"{s.name}'s {where}: it starts "
                               + (f"at node {near}, the nearest" if on else
                                  f"once it stands within {NODE_SNAP_M} m of a node"))
        return int(near) if on else None

    # =====================================================================================
    # Timers

    def _tick(self, now_ns: int) -> None:
        # the periodic re-plan: only when no plan was asked for within the period
        if now_ns - self._last_job_ns >= int(self.cfg.replan_period_s * 1e9) * 0.9:
            self.plan_needed = True
        self._expire(now_ns)
        if self._next_status_ns is None or now_ns >= self._next_status_ns:
            self._next_status_ns = now_ns + int(self.cfg.status_period_s * 1e9)
            cov = self.covered_fraction()
            if cov != self._last_cov:
                self._last_cov = cov
                what = (f"{self.rows_total} rows" if self.rows_mode
                        else f"{int(self.todo.sum())} nodes")
                self._log(INFO, f"progress: {100 * cov:.0f}% of {what} "
                                f"covered, step {self.step_no}, {len(self.tracks)} machinery "
                                f"tracks, UAV link {'up' if self.link_up else 'LOST'}")
            self._out.append(RecordVizObstacles(self.obstacles_geojson(), now_ns))
        maxd = self.cfg.max_duration_s
        if maxd > 0 and self._started_ns is not None and (
                now_ns - self._started_ns) / 1e9 > maxd:
            self._log(ERROR, f"mission did not finish within max_duration_s = {maxd:.0f} s")
            self.finish("timeout", now_ns, 1)

    # =====================================================================================
    # Planning

    def _maybe_plan(self, now_ns: int) -> None:
        """Ask for a plan if one is needed and none is in flight.

        A detection that changes the weights (a machine on another edge or at another
        speed, a track dropped) does not wait for the job in flight, whose answer would be
        stale: a new job replaces it at once (the runner cancels the old one in the worker;
        its answer, if it still comes, is ignored as stale). A job that replaced another
        is not replaced itself, so a stream of detections cannot starve the planner: what
        comes during it is planned next, as for every other change."""
        if self.routes_wanted and self._routes_dirty and self.routes_pending is None and \
                now_ns >= self._next_routes_ns:
            self._request_routes(now_ns)
        if not self.plan_needed:
            return
        supersede = False
        if self.pending is not None:
            if not self._weights_dirty or self.pending.supersedes:
                return
            supersede = True
        self.plan_needed = False
        self._weights_dirty = False
        self._expire(now_ns)
        if self._finished_by_coverage(now_ns):
            return
        free, held = self.ready()
        transit = self.in_transit()
        if not (free or held or transit):
            return
        self._job_no += 1
        job = PlanJob(self._job_no, self.inputs(now_ns, free), tuple(held), tuple(transit),
                      self.cfg.turn_back_s, self.routes,
                      self._routes_job if self.routes is not None else 0,
                      self.cfg.hold_standoff_m)
        self.pending = _Pending(job, now_ns, supersede)
        self._last_job_ns = now_ns
        self._out.append(RequestPlan(job))

    def _finished_by_coverage(self, now_ns: int) -> bool:
        """Every node visited, or every one left blocked for ``blocked_timeout_s`` in all.

        The time counts over every spell a node was reported blocked (a machine that comes
        and goes, so that no UGV reaches the node in between, must not keep the mission
        going for ever)."""
        if self.done():
            self.finish("covered", now_ns, 0)
            return True
        if self.box_blocking is not None:
            return self._rows_given_up(now_ns)
        refused = self.refused_by_all()
        if not (self.blocked_since_ns or self.blocked_total_ns or refused):
            return False
        tmo = int(self.cfg.blocked_timeout_s * 1e9)
        # only nodes ever blocked can reach the timeout (> 0), in the order of the nodes
        # left: not a pass over every node left (milliseconds on a 5k-node field, at every
        # plan request)
        left_mask = self.todo & ~self.visited
        n = len(left_mask)
        ever = self.blocked_since_ns.keys() | self.blocked_total_ns.keys()
        for v in sorted(int(u) for u in ever if 0 <= u < n and left_mask[u]):
            if v in self.given_up:
                continue
            t = self.blocked_total_ns.get(v, 0)
            if v in self.blocked_since_ns:
                t += now_ns - self.blocked_since_ns[v]
            if t >= tmo:
                self.given_up[v] = self.blocked_cause.get(v, "blocked")
                self._log(ERROR, f"node {v} given up: blocked for "
                                 f"{self.cfg.blocked_timeout_s:.0f} s ({self.given_up[v]})")
        n_left = int(np.count_nonzero(left_mask))
        out = {v for v in self.given_up if 0 <= v < n and left_mask[v]} | set(refused)
        if n_left and len(out) == n_left:
            blocked = any(v not in refused for v in out)
            what = ("blocked and refused" if blocked and refused else
                    "refused" if refused else "blocked")
            self.finish(f"covered except {what} nodes", now_ns, 1)
            return True
        return False

    def _rows_given_up(self, now_ns: int) -> bool:
        """Coverage "rows": the rule of :meth:`_finished_by_coverage` for boxes
        (:mod:`gateway.core.rows`): a box not done that has been blocked for
        ``blocked_timeout_s`` in all is given up; when every box left is, the mission ends
        "covered except blocked rows" (exit 1)."""
        bb = self.box_blocking
        assert bb is not None
        left = [b for b in range(self.rows_total) if b not in self.rows_done]
        for b in bb.give_up(left, now_ns, int(self.cfg.blocked_timeout_s * 1e9)):
            self._log(ERROR, f"box {b} given up: blocked for "
                             f"{self.cfg.blocked_timeout_s:.0f} s ({bb.given_up[b]})")
        if left and all(b in bb.given_up for b in left):
            self.finish("covered except blocked rows", now_ns, 1)
            return True
        return False

    def _plan_done(self, ev: PlanDone, now_ns: int) -> None:
        pend = self.pending
        if pend is None or ev.job != pend.job.job:
            return                                   # a stale answer (never in practice)
        self.pending = None
        out: PlanOutcome = ev.outcome
        changed = out.weights_key != self.weights_key
        self.weights_key = out.weights_key
        moves: list[Action] = []
        if out.stepped:
            self.step_no += 1
            self.last_H = out.H
            self.decision_times.add(ev.decision_time_s)
            self.goals = list(out.goals)
            stand = {k: (x, y) for k, x, y in out.standoff}
            for k, move, reason in out.decisions:
                s = self.slots[k]
                if reason == Reason.IDLE or s.node is None:
                    continue
                s.reason = reason
                if move is not None:
                    s.target = move
                    s.holding = False
                    moves.append(SendWaypoint(s.name, self.waypoint(s, move, now_ns, False)))
                    continue
                at = stand.get(k)
                # told once, and again when where it should stand changes (the machinery
                # came near, or left: back onto the node)
                if not s.holding or not _same_point(at, s.hold_xy):
                    s.holding = True
                    moves.append(SendWaypoint(s.name, self.waypoint(s, s.node, now_ns, True,
                                                                    at)))
        on_edge = {k: (u, v) for k, u, v, _d in pend.job.transit}
        for k in out.send_back:
            s = self.slots[k]
            if s.node is None or (s.node, s.target) != on_edge.get(k):
                continue                             # it arrived or left meanwhile
            ahead = s.target
            s.target = s.node
            self._log(WARNING, f"{s.name} sent back to node {s.node}: machinery ahead on its way")
            moves.append(SendWaypoint(s.name, self.waypoint(s, s.node, now_ns, False)))
            if ahead is not None:
                s.sent_back = (s.node, ahead)
        if not out.stepped:
            self._out += moves
            return
        names = [s.name for s in self.slots]
        self.cells = {names[k]: c for k, c in enumerate(out.cells)}
        self._note_blocked(dict(out.blocked), now_ns)
        if out.needs_routes:
            self._routes_dirty = self.routes_wanted
        step = {
            "step": self.step_no, "t_ns": now_ns, "mode": self.p.mode,
            "weights_changed": changed, "H": out.H, "H_after": out.H_after,
            "moves": list(out.moves), "reasons": [r for _k, _m, r in out.decisions],
            "goals": list(out.goals), "decision_time_s": ev.decision_time_s,
            "t_request_ns": pend.sent_ns,
            "cells": dict(self.cells),
            "inputs": replace(pend.job.inputs, plan=out.plan).to_json(),
        }
        if out.blocked:
            step["blocked"] = {str(v): c for v, c in out.blocked}
        if pend.job.routes_job:
            step["routes_job"] = pend.job.routes_job      # its plan on /planner/routes
        self._out.append(Record(TOPIC_PLANNER_STEP, step, now_ns))
        text = ", ".join(f"{names[k]}->{m}" if m is not None else f"{names[k]} {r}"
                         for k, m, r in out.decisions if r != Reason.IDLE)
        self._log(INFO, f"step {self.step_no}: H {out.H:.1f}, {text} "
                        f"({ev.decision_time_s * 1e3:.1f} ms), "
                        f"{100 * self.covered_fraction():.0f}% covered")
        self._out += moves
        ugvs = tuple(PlanUgv(s.name, s.node, self.cells.get(s.name, 0),
                             float(self.f.xy_m[s.node][0]) if s.node is not None else None,
                             float(self.f.xy_m[s.node][1]) if s.node is not None else None,
                             s.target) for s in self.slots)
        self._out.append(PublishPlan(Plan(self.step_no, now_ns, float(out.H), self.p.mode,
                                          ugvs)))

    def _note_blocked(self, blocked: dict[int, str], now_ns: int) -> None:
        """Nodes no safe path reaches, with their cause (as the planner reports them). Not
        those every UGV refused (or cannot reach): they are not covered for that reason, not
        blocked (a car-like fleet's reach would log every other node of the field)."""
        if blocked and all(s.refused for s in self.slots if s.present):
            refused = self.refused_by_all()
            blocked = {v: c for v, c in blocked.items() if v not in refused}
        for v, cause in blocked.items():
            self.blocked_cause[v] = cause
            if v not in self.blocked_since_ns:
                self.blocked_since_ns[v] = now_ns
                self._log(WARNING, f"node {v} blocked: {cause}")
        for v in [v for v in self.blocked_since_ns if v not in blocked]:
            self.blocked_total_ns[v] = self.blocked_total_ns.get(v, 0) + (
                now_ns - self.blocked_since_ns.pop(v))
            self._log(INFO, f"node {v} reachable again")
        self.blocked = dict(blocked)
        if self.box_blocking is not None:
            for line in self.box_blocking.note(blocked, self.rows_done, now_ns):
                self._log(WARNING if "blocked" in line else INFO, line)

    # -- routes (mode "complete") ----------------------------------------------------------

    def _request_routes(self, now_ns: int) -> None:
        self._routes_dirty = False
        free, held = self.ready()
        inp = self.inputs(now_ns, sorted(free + held))
        if not any(inp.active):
            self._routes_dirty = True
            return
        self._route_job_no += 1
        # at most one route plan per 2 budgets (and 3 s): a re-plan wanted at every step
        # (UGVs far from their plans) must not keep a core busy with OR-tools
        self._next_routes_ns = now_ns + int(max(2 * self.cfg.route_budget_s, 3.0) * 1e9)
        job = RouteJob(self._route_job_no, inp, (), self.cfg.route_budget_s, self.cfg.coverage,
                       self.routes.to_json() if self.routes is not None else "")
        self.routes_pending = job
        self._out.append(RequestRoutes(job))

    def _routes_done(self, ev: RoutesDone, now_ns: int) -> None:
        if self.routes_pending is None or ev.job != self.routes_pending.job:
            return
        self.routes_pending = None
        self._out.append(Record(TOPIC_PLANNER_ROUTES, {"job": ev.job, "routes": ev.routes,
                                                       "error": ev.error}, now_ns))
        if ev.routes is None:
            self._log(WARNING, f"route plan {ev.job} failed ({ev.error}): the greedy rule "
                               "serves")
            return
        from planner.routes import RoutePlan  # type: ignore[import-not-found]

        self.routes = RoutePlan.from_json(ev.routes)
        self._routes_job = ev.job
        self._log(INFO, f"route plan {ev.job} ready: "
                        f"{', '.join(str(len(r)) for r in self.routes.routes)} nodes per UGV")
        self.plan_needed = True

    # =====================================================================================
    # The survey: a field rebuilt from rows that came after the start (docs/field-file.md)

    def _field_rebuilt(self, ev: FieldRebuilt, now_ns: int) -> None:
        import json

        from planner.errors import InputError
        from planner.field import parse_field

        from .survey import apply_field

        try:
            new = parse_field(json.loads(ev.geojson), f"survey v{ev.version}",
                              (self.f.frame.lat0_deg, self.f.frame.lon0_deg))
            acts = apply_field(self, new, now_ns)
        except (InputError, ValueError) as e:
            self._log(WARNING, f"survey field v{ev.version} not used: {e}")
            return
        self.node_ids_stale = {s.name for s in self.slots if s.present}
        self._log(INFO, f"field rebuilt from the survey (v{ev.version}): {new.n_nodes} nodes, "
                        f"{int(self.visited.sum())} visited carried over by position")
        self._out += acts

    # =====================================================================================
    # Ending

    def _recording_failed(self, error: str, now_ns: int) -> None:
        first = not self.recording_error
        self.recording_error = error
        if not first:
            return
        if self.cfg.record_on_error == "continue":
            self._log(ERROR, f"recording failed: {error}; the mission goes on "
                             "(record.on_error = \"continue\"), exit code 1 at the end")
            return
        self._log(ERROR, f"recording failed: {error}; the UGVs hold "
                         "(record.on_error = \"hold\")")
        self.finish("recording failed", now_ns, 1, error)

    def _worker_died(self, ev: WorkerDied, now_ns: int) -> None:
        """A planner process died (or a job raised in it): restarted, and the job it had is
        asked for again, unless it is the ``WORKER_DEATHS``-th death of that worker within
        ``WORKER_DEATHS_WINDOW_S``: then the mission stops safely (every UGV holds, exit 1)
        with the reason (docs/mission-core.md, "Planner processes")."""
        window_ns = int(WORKER_DEATHS_WINDOW_S * 1e9)
        recent = [t for t in self._deaths.get(ev.what, []) if now_ns - t < window_ns]
        recent.append(now_ns)
        self._deaths[ev.what] = recent
        self.worker_restarts[ev.what] = self.worker_restarts.get(ev.what, 0) + 1
        detail = ev.detail.strip().splitlines()[-1] if ev.detail.strip() else "no detail"
        if len(recent) >= WORKER_DEATHS:
            self.fail(f"{ev.what} died {len(recent)} times within "
                      f"{WORKER_DEATHS_WINDOW_S:.0f} s (last: {detail})", now_ns)
            return
        self._log(WARNING, f"{ev.what} died ({detail}); restarted "
                           f"({len(recent)} of {WORKER_DEATHS} deaths allowed within "
                           f"{WORKER_DEATHS_WINDOW_S:.0f} s); the mission goes on")
        self._out.append(RestartWorker(ev.what))
        if ev.what == "route worker":
            if self.routes_pending is not None:
                self.routes_pending = None
                self._routes_dirty = self.routes_wanted
                self._next_routes_ns = now_ns
        elif self.pending is not None:
            self.pending = None
            self.plan_needed = True

    def fail(self, error: str, now_ns: int) -> None:
        """A fault ends the mission: every UGV holds, exit 1."""
        self._log(ERROR, f"mission stopped: {error}")
        self.finish("error", now_ns, 1, error)

    def finish(self, reason: str, now_ns: int, exit_code: int, error: str = "") -> None:
        """Hold every UGV and end the mission with ``exit_code``."""
        if self.phase == FINISHED:
            return
        self.phase = FINISHED
        self.hold_all(now_ns)
        if self.recording_error and exit_code == 0:
            exit_code = 1
        refused = self.refused_by_all()
        given_up = {v: c for v, c in sorted(self.given_up.items()) if v not in refused}
        rows_given_up = dict(sorted(
            (b, c) for b, c in (self.box_blocking.given_up.items() if self.box_blocking
                                else ()) if b not in self.rows_done))
        if (given_up or rows_given_up or refused) and exit_code == 0:
            exit_code = 1
        self.result = {
            "reason": reason, "covered_fraction": self.covered_fraction(),
            "distance_m": round(sum(self.distance_m), 2), "steps": self.step_no,
            "min_obstacle_distance_m": _metres(self.min_obstacle_distance_m),
            "min_obstacle_distance_first_sight_m": _metres(self.min_obstacle_distance_any_m),
            "blocked_nodes": {str(v): c for v, c in given_up.items()},
            "refused_nodes": {str(v): c for v, c in refused.items()},
            "refusals": self.refusals(),
            **self.rows_summary(),
        }
        if self.rows_mode:
            self.result["blocked_rows"] = {str(b): c for b, c in rows_given_up.items()}
        if error:
            self.result["error"] = error
        if given_up:
            self._log(ERROR, "nodes left blocked: " + ", ".join(
                f"{v} ({c})" for v, c in given_up.items()))
        if refused:
            self._log(ERROR, "nodes not covered, every UGV refused the move there: " + ", ".join(
                f"{v} ({c})" for v, c in refused.items()))
        if rows_given_up:
            self._log(ERROR, "rows left blocked (not covered): " + ", ".join(
                f"box {b} ({c})" for b, c in rows_given_up.items()))
        rows = (f" ({len(self.rows_done)} of {self.rows_total} rows)" if self.rows_mode
                else "")
        self._log(INFO, f"mission {reason}: {100 * self.covered_fraction():.0f}% covered{rows}, "
                        f"{sum(self.distance_m):.0f} m driven, {self.step_no} steps")
        self._out.append(Finish(reason, exit_code, self.result, error))

    def hold_all(self, now_ns: int) -> list[SendWaypoint]:
        """Tell every present UGV to hold (also returned, for the runner's crash path)."""
        acts: list[SendWaypoint] = []
        for s in self.slots:
            if s.present:
                node = s.node if s.node is not None else 0
                s.holding = True
                acts.append(SendWaypoint(s.name, self.waypoint(s, node, now_ns, True)))
        self._out += acts
        return acts

    # =====================================================================================
    # Phases

    def start_running(self, now_ns: int) -> None:
        """Leave the survey phase: planning starts with the next input."""
        if self.phase == SURVEYING:
            self.phase = RUNNING
            self.plan_needed = True

    # -- queries (no state change) ---------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """``progress`` of the status, plus the phase and the recording's health."""
        out = self.summary()
        out["phase"] = self.phase
        if self.recording_error:
            out["recording_error"] = self.recording_error
        if self.given_up:
            out["blocked_given_up"] = sorted(self.given_up)
        refused = self.refused_by_all()
        if refused:
            out["refused_not_covered"] = sorted(refused)
        if self.box_blocking is not None and self.box_blocking.given_up:
            out["rows_given_up"] = sorted(self.box_blocking.given_up)
        return out

    # -- compatibility for tests that drive the world model directly -----------------------

    def on_track(self, tr: ObstacleTrack) -> bool:
        self._out = []
        had = self.plan_needed
        self.plan_needed = False
        self._track(tr, tr.t_ns)
        changed = self.plan_needed
        self.plan_needed = had or changed
        return changed

    def on_uav_heard(self, t_ns: int) -> None:
        self.uav_heard_ns = max(self.uav_heard_ns, t_ns)

    def on_link(self, up: bool, t_ns: int) -> None:
        self.set_link(up, t_ns)

    def on_joined(self, name: str) -> bool:
        self._out = []
        self._joined(name, 0)
        return name in self.by_name

    def on_state(self, name: str, st: UgvState, t_ns: int) -> bool:
        self._out = []
        s = self.by_name.get(name)
        if s is None:
            return False
        self.position_of(s, st)
        s.present = True
        return self._arrived(s, st, t_ns)


def _routes_available() -> bool:
    try:
        import planner.routes  # type: ignore[import-not-found]  # noqa: F401
    except ImportError:
        return False
    return True


def step_solver_for(f: Field, p: Params) -> Callable[[PlanJob], PlanOutcome]:
    """A synchronous solver (replay, tests): ``solver(job) -> PlanOutcome``."""
    from .planning import Solver

    return Solver(f, p).solve
