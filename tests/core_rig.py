"""Drive the mission core with events and fake time: no sockets, no processes.

::

    rig = CoreRig()                       # the demo's 4x4 field, 3 UGVs, an in-process solver
    rig.join_all()                        # tokens + first states at their start nodes
    acts = rig.feed(rig.adsb(104, x, y, vx, vy))
    rig.waypoints(acts)                   # [(ugv, Waypoint), ...]

Plan requests are answered by default at once (``auto_plan``), through the same
:func:`gateway.core.planning.solve` the worker process runs; with ``auto_plan=False`` they
wait in :attr:`CoreRig.jobs` until :meth:`answer`.
"""

from __future__ import annotations

from typing import Any

from adapters.mavlink_codec import MavlinkEncoder
from adapters.zenoh_payloads import UgvState, Waypoint
from gateway.core.actions import Finish, Log, Record, RequestPlan, SendWaypoint
from gateway.core.events import Joined, Left, MavlinkIn, PlanDone, StateIn, Tick
from gateway.core.mission import Mission
from gateway.core.planning import PlanJob, Solver
from gateway.core.state import Settings
from planner.field import DEFAULT_ORIGIN, Field, grid_field
from planner.model import Params

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
S = 1_000_000_000

P_DEMO = Params(v0_mps=8.0, safety_horizon_s=0.9, ugv_speed_mps=8.0)


def note_sent(pending: dict[str, int], acts: Any) -> None:
    """Keep ``pending`` (UGV -> node it was sent to and has not reached) up to date with the
    waypoints among ``acts``: a hold cancels the UGV's pending move."""
    for a in acts:
        if isinstance(a, SendWaypoint):
            if a.wp.hold:
                pending.pop(a.ugv, None)
            else:
                pending[a.ugv] = a.wp.node


class CoreRig:
    """A :class:`Mission` on fake time, with a solver answering its plan requests."""

    def __init__(self, f: Field | None = None, ugvs: tuple[str, ...] = ("ugv1", "ugv2", "ugv3"),
                 starts: tuple[int, ...] = (0, 24, 56), p: Params = P_DEMO,
                 settings: Settings | None = None, auto_plan: bool = True,
                 phase: str = "running") -> None:
        self.f = f or grid_field(4, 4, 10, 2, 1, DEFAULT_ORIGIN)
        self.starts = starts
        self.settings = settings or Settings(obstacle_ttl_s=0.6, uav_timeout_s=2.0,
                                             replan_period_s=0.2, turn_back_s=0.25)
        self.m = Mission(self.f, ugvs, p, starts, self.settings, phase=phase)
        self.solver = Solver(self.f, p)
        self.auto_plan = auto_plan
        self.jobs: list[PlanJob] = []
        self.now = T0
        self.enc = MavlinkEncoder(sysid=1)
        self.log: list[Any] = []
        self.recorded: list[tuple[int, int, Any]] = []     # (seq, now_ns, event) as fed

    # -- time and input ---------------------------------------------------------------------

    def feed(self, ev: Any, dt_ns: int = 0) -> list[Any]:
        """Advance the clock by ``dt_ns`` and hand ``ev`` to the core; plan requests are
        answered (at the same time) when ``auto_plan``. Returns every action."""
        self.now += dt_ns
        acts = self._handle(ev)
        out = list(acts)
        while self.auto_plan:
            reqs = [a for a in acts if isinstance(a, RequestPlan)]
            if not reqs:
                break
            acts = []
            for r in reqs:
                acts += self._solve(r.job)
            out += acts
        for a in out:
            if isinstance(a, RequestPlan) and not self.auto_plan:
                self.jobs.append(a.job)
        self.log += out
        return out

    def _handle(self, ev: Any) -> list[Any]:
        self.recorded.append((len(self.recorded), self.now, ev))
        return self.m.handle(ev, self.now)

    def _solve(self, job: PlanJob) -> list[Any]:
        res = self.solver.solve(job)
        return self._handle(PlanDone(job.job, res.decision_time_s, res))

    def answer(self, dt_ns: int = 0) -> list[Any]:
        """Answer the oldest waiting plan request."""
        self.now += dt_ns
        job = self.jobs.pop(0)
        acts = self._solve(job)
        for a in acts:
            if isinstance(a, RequestPlan):
                self.jobs.append(a.job)
        self.log += acts
        return acts

    def tick(self, dt_ns: int = 200 * MS) -> list[Any]:
        return self.feed(Tick(), dt_ns)

    # -- inputs -----------------------------------------------------------------------------

    def state(self, ugv: str, node: int | None = None, xy: tuple[float, float] | None = None,
              status: str = "idle") -> StateIn:
        if xy is None:
            assert node is not None
            xy = (float(self.f.xy_m[node][0]), float(self.f.xy_m[node][1]))
        lat, lon = self.f.frame.to_geodetic(*xy)
        return StateIn(UgvState(self.now, float(lat), float(lon), 0.0, 0.0, node, status,
                                xy[0], xy[1], ugv))

    def join_all(self, uav: bool = True) -> list[Any]:
        """Every UGV joins and reports its start; with ``uav`` the UAV is heard first (the
        mission waits for it otherwise: docs/mission-core.md, "The start")."""
        out = self.heartbeat() if uav else []
        for name, node in zip(self.m.by_name, self.starts, strict=True):
            out += self.feed(Joined(name))
            out += self.feed(self.state(name, node))
        return out

    def arrive(self, ugv: str, node: int, dt_ns: int = 100 * MS) -> list[Any]:
        self.now += dt_ns
        return self.feed(self.state(ugv, node))

    def heartbeat(self, dt_ns: int = 0) -> list[Any]:
        return self.feed(MavlinkIn(self.enc.heartbeat()), dt_ns)

    def adsb(self, icao: int, x_m: float, y_m: float, vx_mps: float = 0.0,
             vy_mps: float = 0.0) -> MavlinkIn:
        lat, lon = self.f.frame.to_geodetic(x_m, y_m)
        return MavlinkIn(self.enc.adsb_vehicle(icao, float(lat), float(lon), 0.0, vx_mps,
                                               vy_mps))

    def leave(self, ugv: str) -> list[Any]:
        return self.feed(Left(ugv))

    # -- outputs ----------------------------------------------------------------------------

    @staticmethod
    def waypoints(acts: list[Any]) -> list[tuple[str, Waypoint]]:
        return [(a.ugv, a.wp) for a in acts if isinstance(a, SendWaypoint)]

    @staticmethod
    def logs(acts: list[Any]) -> list[str]:
        return [a.text for a in acts if isinstance(a, Log)]

    @staticmethod
    def records(acts: list[Any], topic: str) -> list[Any]:
        return [a.payload for a in acts if isinstance(a, Record) and a.topic == topic]

    @staticmethod
    def finish(acts: list[Any]) -> Finish | None:
        f = [a for a in acts if isinstance(a, Finish)]
        return f[0] if f else None

    def run_to_end(self, max_steps: int = 2000, uav: bool = True,
                   each_tick: Any = None) -> Finish:
        """Drive every UGV to the node it is sent to, one arrival per UGV per step, until
        the core finishes (``uav``: a HEARTBEAT with each timer tick, so the UAV link stays
        up and unrefreshed tracks expire; ``each_tick()`` returns more inputs to feed at each round)."""
        pending: dict[str, int] = {}
        for a in self.log:
            if isinstance(a, SendWaypoint) and not a.wp.hold:
                pending[a.ugv] = a.wp.node
        for _ in range(max_steps):
            fin = self.finish(self.log)
            if fin is not None:
                return fin
            if not pending:
                acts = self.tick()
                if uav:
                    acts += self.heartbeat()
            else:
                ugv, node = next(iter(pending.items()))
                del pending[ugv]
                acts = self.arrive(ugv, node)
            for ev in (each_tick() if each_tick is not None else ()):
                acts += self.feed(ev)
            note_sent(pending, acts)
        raise AssertionError("the mission did not finish")
