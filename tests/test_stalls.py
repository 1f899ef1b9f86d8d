"""Stalls next to machinery: regression tests built from recorded demo incidents.

Pure planner tests on fake time (no sockets, no clock): the fast planner, the oracle and the
gateway's in-transit check (:func:`planner.safety.turn_back`) in a small closed loop.

Incident 1 (demo --scenario regular, speedup 8): ugv3 stood at node 43, next to the lane
the machine patrols (y = -0.5 m, 24 m/s, one lap in 3.6 s), with route node 35 on the lane.
Each time the machine had passed, the step sent it 43 -> 35 with 0.07-0.38 s to spare
under the edge rule; one planning period later (the UGV still turning) the way on was
"blocked" and the gateway sent it back ("ugv3 sent back to node 43: machinery ahead on its
way"), every lap, 11 times in that run (10 of the 14 moves admitted with less than 0.4 s to
spare were sent back, none of those with more).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

import planner.fast as fast_mod
from planner.fast import FastPlanner
from planner.field import Field, grid_field
from planner.fleet import FleetState
from planner.model import Params
from planner.routes import RoutePlan, staging
from planner.safety import transit_margins, turn_back
from planner.weights import EdgeWeights, Obstacle, edge_weights

# the demo's effective parameters at --speedup 8 (recorded mission.toml)
DEMO = Params(v0_mps=8.0, safety_horizon_s=0.9, ugv_speed_mps=8.0)
LANE_Y, X0, X1, SPEED = -0.5, -21.5, 21.5, 24.0
TURN_BACK_S = 0.25                       # 180 degrees at 720 deg/s (the gateway's)


def _routes(f: Field, routes: list[list[int]], starts: list[int]) -> RoutePlan:
    n = len(routes)
    return RoutePlan(tuple(tuple(r) for r in routes), "nodes", tuple(starts),
                     (True,) * n, (0.0,) * n)


def test_recorded_send_back_of_ugv3_now_drives_on() -> None:
    """The first send-back of the recorded run, from its recorded inputs: step 58 sent ugv3
    43 -> 35 (the edge rule admitted it with 0.07 s to spare); 0.28 s later it was 0.6 m
    along (state (-0.5, -1.9)), the machine seen at x = 12.94 heading east, and the gateway
    sent it back. Driving on reaches 35 and leaves it 0.5 s before the machine is back."""
    f = grid_field(4, 4)
    p = DEMO
    w0 = edge_weights(f, [Obstacle(101, 6.207133264897038, -0.49970538860972774,
                                   23.999999955353903, -0.0014639032491499627)], [], p)
    e = f.edge_index(43, 35)
    assert not w0.blocked[e] and not w0.danger[35]         # step 58: admitted
    w = edge_weights(f, [Obstacle(101, 12.938503345403296, -0.5, 24.0, 0.0)], [], p)
    assert w.blocked[e]                    # the standing rule says no, 0.28 s later ...
    on, back = transit_margins(f, w, 43, 35, 0.6, p, TURN_BACK_S)
    assert back > on                       # ... and back is better, so the old rule turned
    # the time the UGV under way needs: the rest of the edge, a planning period and a half
    # turn at 35, its way off 35 (T/2 is that period and half turn)
    need = ((2.0 - 0.6) + f.exit_m[35]) / p.ugv_speed_mps + 0.5 * p.safety_horizon_s
    assert w.arrival_s is not None and float(w.arrival_s[35]) - need > 0.4
    assert not turn_back(f, w, 43, 35, 0.6, p, TURN_BACK_S)


def _old_turn_back(f: Field, w: EdgeWeights, u: int, v: int, done_m: float, p: Params,
                   turn_back_s: float = 0.0) -> bool:
    """The rule before: back whenever the standing rule says the way on is unsafe and
    turning back leaves more time."""
    e = f.edge_index(u, v)
    if not ((e >= 0 and w.blocked[e]) or w.danger[v]):
        return False
    on, back = transit_margins(f, w, u, v, done_m, p, turn_back_s)
    return back > on


def _machine(t_s: float) -> Obstacle:
    """The demo's regular machine: a lap of the lane, turning round at its ends."""
    lap = 2 * (X1 - X0)
    s = (t_s * SPEED) % lap
    if s < X1 - X0:
        return Obstacle(101, X0 + s, LANE_Y, SPEED, 0.0)
    return Obstacle(101, X1 - (s - (X1 - X0)), LANE_Y, -SPEED, 0.0)


class _Loop:
    """One UGV and one machine on fake time: the planner every ``period_s`` (the UGV
    planned when it stands on a node), the gateway's in-transit check for a UGV on an
    edge, and a UGV that starts driving ``turn_s`` after its waypoint (a 90 degree turn at
    the demo's 720 deg/s) plus one state period."""

    def __init__(self, f: Field, p: Params, start: int, route: list[int],
                 period_s: float = 0.2, turn_s: float = 0.125, state_s: float = 0.1,
                 back_rule: Callable[..., bool] = turn_back, phase_s: float = 0.0) -> None:
        self.back_rule, self.phase_s = back_rule, phase_s
        self.f, self.p = f, p
        self.fp = FastPlanner(f, p)
        self.node: int = start
        self.target: int | None = None
        self.visited = np.zeros(f.n_nodes, dtype=bool)
        self.visited[start] = True
        # the rest of the field is done: only the route's nodes are left
        self.visited[:] = True
        self.visited[route] = False
        self.routes = _routes(f, [route], [start])
        self.period_s, self.delay_s = period_s, turn_s + state_s
        self.done_m, self.wait_s = 0.0, 0.0
        self.sent_back = 0
        self.metres = 0.0
        self.min_dist = math.inf

    def xy(self) -> np.ndarray:
        a = self.f.xy_m[self.node]
        if self.target is None:
            return a
        b = self.f.xy_m[self.target]
        L = float(np.hypot(*(b - a)))
        return a + (b - a) * min(self.done_m / L, 1.0)

    def run(self, until_s: float, dt_s: float = 0.01) -> None:
        f, p = self.f, self.p
        t, next_plan = 0.0, self.phase_s
        self.reached_s = math.inf
        while t < until_s:
            o = _machine(t)
            self.min_dist = min(self.min_dist,
                                float(np.hypot(*(self.xy() - np.array([o.x_m, o.y_m])))))
            if t >= next_plan - 1e-9:
                next_plan += self.period_s
                w = edge_weights(f, [o], [], p)
                if self.target is None:
                    st = FleetState((self.node,), self.visited.copy(), (True,))
                    r = self.fp.step(w, f.phi(), st, routes=self.routes)
                    if r.moves[0] is not None:
                        self.target, self.done_m, self.wait_s = r.moves[0], 0.0, self.delay_s
                elif self.back_rule(f, w, self.node, self.target, self.done_m, p, TURN_BACK_S):
                    # back the way it came: it is now heading for the node it left
                    e = f.edge_index(self.node, self.target)
                    self.node, self.target = self.target, self.node
                    self.done_m = float(f.length_m[e]) - self.done_m
                    self.sent_back += 1
            if self.target is not None:
                if self.wait_s > 0:
                    self.wait_s -= dt_s
                else:
                    self.done_m += p.ugv_speed_mps * dt_s
                    e = f.edge_index(self.node, self.target)
                    if self.done_m >= float(f.length_m[e]):
                        self.metres += float(f.length_m[e])
                        self.node, self.target = self.target, None
                        self.visited[self.node] = True
                        if self.visited.all():
                            self.reached_s = min(self.reached_s, t)
            t += dt_s
        self.t_end = t


PHASES = [0.0, 0.04, 0.08, 0.12, 0.16]     # where the planning periods fall in the lap


@pytest.mark.parametrize("phase_s", PHASES)
def test_ugv_next_to_the_lane_reaches_its_lane_node_without_being_sent_back(phase_s: float
                                                                           ) -> None:
    """Incident 1 in a closed loop: ugv3 at 43, route node 35 on the machine's lane. It
    reaches 35 and gets off the lane again, sent back at most once, never within
    clearance of the machine, wherever the planning periods fall."""
    f = grid_field(4, 4)
    loop = _Loop(f, DEMO, 43, [35], phase_s=phase_s)
    loop.run(15.0)
    assert loop.visited[35], "node 35 never reached"
    assert loop.sent_back <= 1, f"sent back {loop.sent_back} times"
    assert loop.min_dist >= DEMO.clearance_m - 1e-6, loop.min_dist


def test_with_the_old_rule_the_loop_is_sent_back_lap_after_lap() -> None:
    """The same loop with the rule before: the UGV is sent back lap after lap (what the
    demo recorded) for some phase of the planning periods, so the test above catches a
    return of the stall."""
    f = grid_field(4, 4)
    worst = 0
    for phase_s in PHASES:
        loop = _Loop(f, DEMO, 43, [35], back_rule=_old_turn_back, phase_s=phase_s)
        loop.run(12.0)
        worst = max(worst, loop.sent_back)
    assert worst >= 2, worst


# Incident 2 (demo --scenario regular after the fix above; /tmp/st/regA-1 and the sudden
# scenario alike): ugv2 at node 20 with route [35, 37], both on the machine's lane. When 35
# was in danger the follower pushed it back and headed for 37, 1.5 s later 37 was in danger
# and 35 free, so it turned round: 20 <-> 21 (a 10 m edge) about 20 times.


@pytest.mark.parametrize("phase_s", PHASES)
def test_two_lane_targets_are_taken_in_turn_without_driving_to_and_fro(phase_s: float
                                                                       ) -> None:
    """The first route node, while a machine passes it, is waited for next to it (staging,
    :func:`planner.routes.staging`) instead of pushed back: both lane nodes are reached
    within 8 s and 20 m (the direct way is 3 + 11 m plus a step aside), never within
    clearance, never sent back."""
    f = grid_field(4, 4)
    loop = _Loop(f, DEMO, 20, [35, 37], phase_s=phase_s)
    loop.run(20.0)
    assert loop.visited[35] and loop.visited[37], "lane nodes not reached"
    assert loop.reached_s < 8.0, loop.reached_s
    assert loop.metres <= 20.0, loop.metres
    assert loop.min_dist >= DEMO.clearance_m - 1e-6, loop.min_dist
    assert loop.sent_back == 0


def test_with_push_back_only_the_ugv_drives_to_and_fro(monkeypatch: pytest.MonkeyPatch
                                                      ) -> None:
    """The same loop with the push-back only (the rule before): in 20 s it drives ~94 m
    to and fro and reaches neither lane node for most phases (what the demo recorded)."""
    monkeypatch.setattr(fast_mod, "staging", lambda *a, **k: (False, None))
    f = grid_field(4, 4)
    stuck = 0
    for phase_s in PHASES:
        loop = _Loop(f, DEMO, 20, [35, 37], phase_s=phase_s)
        loop.run(20.0)
        stuck += not bool(loop.visited[[35, 37]].all())
        assert loop.metres > 20.0
    assert stuck >= 2, stuck


def test_no_staging_next_to_a_parked_machine() -> None:
    """A parked machine (no timed path) on a route node: the node is pushed back as before,
    so no UGV waits for ever next to it; a moving one on the same node is staged for."""
    f = grid_field(4, 4)
    x, y = (float(c) for c in f.xy_m[35])
    parked = edge_weights(f, [Obstacle(7, x, y, 0.0, 0.0)], [], DEMO)
    assert parked.danger[35]
    assert staging(f, parked.arrival_s, parked.danger, 20, 35, lambda g: 28) == (False, None)
    moving = edge_weights(f, [Obstacle(7, x, y, SPEED, 0.0)], [], DEMO)
    assert moving.danger[35]
    assert staging(f, moving.arrival_s, moving.danger, 43, 35, lambda g: None) == (True, None)
