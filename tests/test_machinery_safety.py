"""Obstacle prediction along the lanes: machinery turns round at the end of a row.

A track is reported at 5 Hz; between reports the gateway predicts where the machine is. A
straight-line prediction carried a machine near the end of a row off the field, where it
snapped to no edge and blocked nothing: the demo's "sudden" mission then sent a UGV down the
machine's lane just as the machine turned round (0.2 m apart, CI run of 2026-12-13).
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.events import ObstacleTrack
from adapters.zenoh_payloads import UgvState
from gateway.core.mission import Mission
from gateway.core.planning import PlanJob, Solver
from planner.fast import FastPlanner
from planner.field import Field, grid_field, grid_geojson, parse_field
from planner.fleet import FleetState, Reason
from planner.model import Obstacle, Params
from planner.oracle import oracle_step
from planner.safety import refuge_forbidden, transit_margins, turn_back
from planner.weights import edge_weights, predict_obstacle, snap_edge

F = grid_field(4, 4, 10, 2, 1)           # the demo's field: x from -21.5 to 21.5
P = Params()
LANE_Y = 2.5                             # the lane of row 2 (the "sudden" machine 104)
X_END = float(F.xy_m[:, 0].max())


def test_straight_along_the_lane_when_no_row_end_is_reached():
    o = Obstacle(1, -15.0, LANE_Y, 8.0, 0.0)
    q = predict_obstacle(F, o, 0.5, P)
    assert (q.x_m, q.y_m) == (-11.0, LANE_Y)
    assert (q.vx_mps, q.vy_mps) == (8.0, 0.0)


def test_turns_round_at_the_end_of_the_row():
    o = Obstacle(104, 19.79, LANE_Y, 24.0, 0.0)
    dt = 0.17                                    # 4.08 m: 1.71 m to the end, 2.37 m back
    q = predict_obstacle(F, o, dt, P)
    assert math.isclose(q.x_m, X_END - (24.0 * dt - (X_END - 19.79)), abs_tol=1e-9)
    assert math.isclose(q.y_m, LANE_Y, abs_tol=1e-9)
    assert q.vx_mps < 0 and math.isclose(q.speed_mps, 24.0)
    assert snap_edge(F, q, P) >= 0
    # the straight line leaves the field and blocks nothing: the fault this guards against
    straight = Obstacle(104, 19.79 + 24.0 * dt, LANE_Y, 24.0, 0.0)
    assert snap_edge(F, straight, P) < 0


def test_comes_back_past_where_it_was_seen():
    o = Obstacle(7, 20.5, LANE_Y, 10.0, 0.0)     # 1 m to the end, then 14 m back
    q = predict_obstacle(F, o, 1.5, P)
    assert math.isclose(q.x_m, X_END - 14.0, abs_tol=1e-9) and q.vx_mps == -10.0


def test_off_the_lanes_and_slow_obstacles_move_in_a_straight_line():
    off = Obstacle(1, 0.0, 40.0, 3.0, 4.0)       # far outside the field
    q = predict_obstacle(F, off, 2.0, P)
    assert (q.x_m, q.y_m, q.vx_mps, q.vy_mps) == (6.0, 48.0, 3.0, 4.0)
    still = Obstacle(2, 0.0, LANE_Y, 0.01, 0.0)
    assert predict_obstacle(F, still, 10.0, P).x_m == 0.1
    assert predict_obstacle(F, still, 0.0, P) is still


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-21.5, 21.5), lane=st.sampled_from([-5.5, -0.5, 0.5, 2.5, 3.5, 5.5]),
       speed=st.floats(0.5, 30.0), east=st.booleans(), dt=st.floats(0.0, 3.0))
def test_a_machine_on_a_lane_stays_on_it(x, lane, speed, east, dt):
    o = Obstacle(1, x, lane, speed if east else -speed, 0.0)
    q = predict_obstacle(F, o, dt, P)
    assert math.isclose(q.y_m, lane, abs_tol=1e-6)            # same lane
    assert -21.5 - 1e-6 <= q.x_m <= 21.5 + 1e-6               # never off the end
    assert math.isclose(q.speed_mps, speed, rel_tol=1e-9)     # same speed
    assert math.hypot(q.x_m - x, q.y_m - lane) <= speed * dt + 1e-6
    # the distance driven is the time elapsed: fold the lane at its ends
    L = 43.0
    u = ((x + 21.5) + (1 if east else -1) * speed * dt) % (2 * L)
    want = (u if u <= L else 2 * L - u) - 21.5
    assert math.isclose(q.x_m, want, abs_tol=1e-6)


def _mission() -> Mission:
    p = Params(v0_mps=8.0, safety_horizon_s=0.9, ugv_speed_mps=8.0)   # the demo's, 8x clock
    m = Mission(F, ["ugv1", "ugv2", "ugv3"], p, [0, 24, 56], obstacle_ttl_s=0.6)
    for name, node in (("ugv1", 8), ("ugv2", 13), ("ugv3", 19)):
        x, y = map(float, F.xy_m[node])
        m.on_joined(name)
        m.on_state(name, UgvState(1, 0.0, 0.0, 0.0, 0.0, node, "idle", x, y), 1)
    return m


def test_the_sudden_incident_is_not_repeated():
    """The recorded step: ugv3 on node 19 of the machine's lane, the machine 1.7 m from the
    east end heading east, its report 0.17 s old. It turns round and comes back down the lane,
    so ugv3 must not be sent west along it (it was, and was caught up)."""
    m = _mission()
    t0 = 10**18
    m.on_track(ObstacleTrack(t0, 104, "adsb", 0.0, 0.0, 19.79, 2.4977, 24.0, 0.0))
    now = t0 + 170_000_000
    (o,) = m.obstacles(now)
    assert o.x_m < X_END and o.vx_mps < 0
    free, held = m.ready()
    out = Solver(F, m.p).solve(PlanJob(1, m.inputs(now, free), tuple(held)))
    w = m.current_weights(now)
    assert out.weights_key == w.key
    lane_edge = F.edge_index(19, 18)
    assert w.blocked[lane_edge] and w.danger[19]
    move = out.decisions[2][1]
    assert move != 18
    if move is not None:
        assert not w.blocked[F.edge_index(19, move)] and not w.danger[move]


def test_a_ghost_is_the_machine_as_last_seen():
    m = _mission()
    t0 = 10**18
    m.on_track(ObstacleTrack(t0, 104, "adsb", 0.0, 0.0, 21.0, LANE_Y, 24.0, 0.0))
    m.on_link(False, t0)
    assert m.ghosts[104] == Obstacle(104, 21.0, LANE_Y, 24.0, 0.0)


# -- a UGV between two nodes when machinery comes: drive on or turn back ------------------

PT = Params(v0_mps=8.0, safety_horizon_s=0.9, ugv_speed_mps=8.0)
TURN_BACK_S = 0.25                       # 180 degrees at 720 deg/s


def test_drives_on_to_the_row_end_when_the_machine_comes_from_behind():
    """The demo's second close pass: ugv1 6.2 m along 17 -> 16 (west, to the row end), the
    machine seen at x=16.4 heading west. Turning back meets it on the lane; driving on
    reaches the row end 1.1 s before it."""
    w = edge_weights(F, [Obstacle(104, 16.4, LANE_Y, -24.0, 0.0)], [], PT)
    assert w.arrival_s is not None and w.blocked[F.edge_index(17, 16)]
    on, back = transit_margins(F, w, 17, 16, 6.2, PT, TURN_BACK_S)
    assert on > 0 > back
    assert not turn_back(F, w, 17, 16, 6.2, PT, TURN_BACK_S)


def test_turns_back_when_the_machine_comes_head_on():
    """2 m along 18 -> 19 (east), the machine at x=21 heading west: it reaches 19 first, so
    back to 18 (the machine is there 0.4 s later) is the better of two bad choices."""
    w = edge_weights(F, [Obstacle(104, 21.0, LANE_Y, -24.0, 0.0)], [], PT)
    on, back = transit_margins(F, w, 18, 19, 2.0, PT, TURN_BACK_S)
    assert back > on
    assert turn_back(F, w, 18, 19, 2.0, PT, TURN_BACK_S)


def test_nothing_coming_means_no_turning_back():
    w = edge_weights(F, [], [], PT)
    assert not turn_back(F, w, 17, 16, 3.0, PT, TURN_BACK_S)
    assert np.isinf(w.arrival_s).all()


def test_without_timing_the_old_rule_holds():
    p = Params()
    w = edge_weights(F, [Obstacle(104, 16.4, LANE_Y, -24.0, 0.0)], [], p)
    assert w.arrival_s is None and w.blocked.any()
    for e in range(F.n_edges):
        u, v = int(F.src[e]), int(F.dst[e])
        want = bool((w.blocked[e] or w.danger[v]) and not w.danger[u])
        assert turn_back(F, w, u, v, 0.5, p) == want


def test_mission_sends_back_only_who_gains_by_it():
    m = Mission(F, ["ugv1", "ugv2", "ugv3"], PT, [0, 24, 56], obstacle_ttl_s=0.6,
                turn_back_s=TURN_BACK_S)
    for name, node in (("ugv1", 17), ("ugv2", 18), ("ugv3", 56)):
        x, y = map(float, F.xy_m[node])
        m.on_joined(name)
        m.on_state(name, UgvState(1, 0.0, 0.0, 0.0, 0.0, node, "idle", x, y), 1)
    m.slots[0].target, m.slots[1].target = 16, 19          # both driving west / east
    m.on_state("ugv1", UgvState(2, 0.0, 0.0, 270.0, 8.0, None, "driving", -17.7, LANE_Y), 2)
    m.on_state("ugv2", UgvState(2, 0.0, 0.0, 90.0, 8.0, None, "driving", -9.5, LANE_Y), 2)
    t0 = 10**18
    m.on_track(ObstacleTrack(t0, 104, "adsb", 0.0, 0.0, 16.4, LANE_Y, -24.0, 0.0))
    w = m.current_weights(t0)
    assert w.blocked[F.edge_index(17, 16)] and w.blocked[F.edge_index(18, 19)]
    # ugv1 is 6.2 m on its way to the row end: on. ugv2 is 1 m out of 18 heading straight
    # for the machine: back.
    job = PlanJob(1, m.inputs(t0, []), (), tuple(m.in_transit()), m.cfg.turn_back_s)
    assert Solver(F, PT).solve(job).send_back == (1,)


def test_a_ugv_in_danger_may_take_the_node_another_is_leaving():
    """The demo's third close pass: ugv2 on node 20 of the machine's lane, its one safe
    escape node 12, which ugv1 had just left (driving 12 -> 13). It held ("blocked") and
    the machine drove past 0.4 m away. Oracle and fast planner now both evade to 12."""
    obstacles = [Obstacle(103, -7.98, -0.5, 24.0, 0.0), Obstacle(104, 8.0, LANE_Y, -24.0, 0.0)]
    w = edge_weights(F, obstacles, [], PT)
    assert w.danger[20] and not w.danger[12] and not w.blocked[F.edge_index(20, 12)]
    visited = np.zeros(F.n_nodes, dtype=bool)
    visited[[13, 20, 43, 12, 42]] = True
    state = FleetState((13, 20, 43), visited, (True, True, True), (None, None, None),
                       ((12, 13), None, (42, 43)))
    phi = np.ones(F.n_nodes)
    for res in (oracle_step(F, w, phi, state, PT, plan=[1]),
                FastPlanner(F, PT).step(w, phi, state, plan=[1])):
        d = res.decisions[1]
        assert (d.move, d.reason) == (12, Reason.EVADE)
    # not in danger, the node being left stays reserved
    calm = edge_weights(F, [], [], PT)
    for res in (oracle_step(F, calm, phi, state, PT, plan=[1]),
                FastPlanner(F, PT).step(calm, phi, state, plan=[1])):
        assert res.decisions[1].move != 12


def test_clearance_counts_a_machine_once_seen_for_the_reaction_time():
    m = _mission()                                   # ugv3 on node 19, (-0.5, 2.5)
    s = m.by_name["ugv3"]
    t0 = 10**18
    m.on_track(ObstacleTrack(t0, 104, "adsb", 0.0, 0.0, -1.0, LANE_Y, 0.0, 0.0))
    m.note_clearance(s, t0)                          # first seen 0.5 m away: too late
    assert math.isclose(m.min_obstacle_distance_any_m, 0.5)
    assert math.isinf(m.min_obstacle_distance_m)
    later = t0 + int(0.9e9)                          # seen for safety_horizon_s
    m.on_track(ObstacleTrack(later, 104, "adsb", 0.0, 0.0, -1.5, LANE_Y, 0.0, 0.0))
    m.note_clearance(s, later)
    assert math.isclose(m.min_obstacle_distance_m, 1.0)
    assert math.isclose(m.min_obstacle_distance_any_m, 0.5)


def test_the_far_side_of_a_one_metre_gap_is_clear_on_a_geodetic_field():
    """The demo's field goes through WGS84 (GeoJSON): its corners are off by ~3e-5 m. With a
    strict "closer than 1 m" every node across a 1 m gap from a machine's lane was in
    danger, which cut the field in two while both machines ran: a mission stalled at 98 %."""
    geo = parse_field(grid_geojson(4, 4, 10, 2, 1))
    gap = np.abs(np.diff(np.unique(np.round(geo.xy_m[:, 1], 3))))
    assert np.any(np.abs(gap - 1.0) > 1e-6)                  # not exactly 1 m: float error
    for o in (Obstacle(103, 0.0, -0.5, 24.0, 0.0), Obstacle(104, 5.0, LANE_Y, -3.0, 0.0)):
        exact = edge_weights(F, [o], [], P).danger
        assert np.array_equal(edge_weights(geo, [o], [], P).danger, exact)
        # the nodes 1 m across the gap from the lane are not in danger
        across = np.isclose(F.xy_m[:, 1], o.y_m + 1.0) | np.isclose(F.xy_m[:, 1], o.y_m - 1.0)
        assert across.any() and not exact[across & (np.abs(F.xy_m[:, 0] - o.x_m) > 12)].any()


# -- a silent UAV: its machinery must not vanish ------------------------------------------


def test_tracks_of_a_silent_uav_are_kept_until_the_link_is_lost():
    m = _mission()                                   # obstacle_ttl_s = 0.6
    t0 = 10**18
    m.on_uav_heard(t0)
    m.on_track(ObstacleTrack(t0, 101, "adsb", 0.0, 0.0, -16.2, -0.5, 24.0, 0.0))
    # the UAV goes silent: 1.5 s later the track is past its TTL but kept (predicted on)
    assert m.expire_tracks(t0 + 1_500_000_000) == []
    (o,) = m.obstacles(t0 + 1_500_000_000)
    assert o.y_m == -0.5 and -21.5 <= o.x_m <= 21.5
    # the UAV talks again without the track: the machine left its view, the track expires
    m.on_uav_heard(t0 + 1_600_000_000)
    assert [e.track_id for e in m.expire_tracks(t0 + 1_600_000_000)] == [101]
    assert 101 not in m.first_seen_ns


def test_a_ghost_is_the_machine_as_last_seen_and_blocks_its_way():
    m = _mission()
    t0 = 10**18
    m.on_uav_heard(t0)
    m.on_track(ObstacleTrack(t0, 101, "adsb", 0.0, 0.0, -16.2, -0.5, 24.0, 0.0))
    m.on_link(False, t0 + 2_100_000_000)
    m.expire_tracks(t0 + 2_200_000_000)              # link down: the live track expires
    obs = m.obstacles(t0 + 2_200_000_000)
    # where it was seen, then standing obstacles along the way it could have gone since
    assert (obs[0].x_m, obs[0].y_m, obs[0].speed_mps) == (-16.2, -0.5, 0.0)
    assert all(o.speed_mps == 0 and o.y_m == -0.5 for o in obs)
    w = m.current_weights(t0 + 2_200_000_000)
    lane = np.isclose(F.xy_m[:, 1], -0.5)
    # 24 m/s for 2.2 s + 0.9 s: the whole 43 m lane, and nothing off it
    assert w.danger[lane].all() and not w.danger[~lane].any()
    ends = F.xy_m[F.src], F.xy_m[F.dst]
    on_lane = np.isclose(ends[0][:, 1], -0.5) & np.isclose(ends[1][:, 1], -0.5)
    assert w.blocked[on_lane].all()
    # soon after the loss only the stretch it could have reached is closed
    m.on_link(True, t0 + 2_300_000_000)
    m.on_link(False, t0 + 100_000_000)
    w0 = m.current_weights(t0 + 100_000_000)
    assert w0.danger[lane].sum() < lane.sum()


def test_a_held_ugv_in_a_ghosts_way_is_planned_and_evades():
    m = _mission()                                   # ugv1 on 8, ugv2 on 13, ugv3 on 19
    m.hold_radius_m = 100.0
    t0 = 10**18
    m.on_uav_heard(t0)
    m.on_track(ObstacleTrack(t0, 104, "adsb", 0.0, 0.0, -16.0, LANE_Y, 24.0, 0.0))
    m.on_link(False, t0 + 2_100_000_000)
    m.expire_tracks(t0 + 2_200_000_000)
    now = t0 + 2_200_000_000
    w = m.current_weights(now)
    assert w.danger[19] and not w.danger[8] and not w.danger[13]
    free, held = m.ready()
    assert free == [] and held == [0, 1, 2]          # all within 15 m of the ghost: held
    out = Solver(F, m.p).solve(PlanJob(1, m.inputs(now, free), tuple(held)))
    assert out.plan == (2,)                   # but ugv3 stands in its way
    k, move, reason = out.decisions[2]
    assert reason == Reason.EVADE and move is not None and not w.danger[move]



def test_no_ugv_is_sent_where_it_would_have_no_way_out():
    """The demo's headon close pass (CI, 2026-12-13): ugv1 on node 3 of the machine's lane
    (y = 5.5), the machine heading for the row end and bound to come back. Node 4 was timed
    safe, but its one refuge, node 12, was ugv3's target: on 4, ugv1 could only hold, and
    the machine passed 0.6 m away. Now neither planner sends it to 4."""
    w = edge_weights(F, [Obstacle(102, 10.72, 5.5, 24.0, 0.0)], [], PT)
    assert w.arrival_s is not None
    assert np.isfinite(w.arrival_s[4]) and not w.danger[4] and not w.blocked[F.edge_index(3, 4)]
    visited = np.zeros(F.n_nodes, dtype=bool)
    visited[[3, 11, 12, 13, 48, 49, 56]] = True
    state = FleetState((3, 49, 12), visited, (True, True, True), (None, None, None),
                       (None, (48, 49), (13, 12)))
    phi = np.ones(F.n_nodes)
    assert 4 in refuge_forbidden(F, w, state.positions, state.active, 0)
    for res in (oracle_step(F, w, phi, state, PT, plan=[0]),
                FastPlanner(F, PT).step(w, phi, state, plan=[0])):
        assert res.decisions[0].move != 4
    # with 12 free, 4 has its way out and may be taken
    free = FleetState((3, 49, 13), visited, (True, True, True), (None, (48, 49), None),
                      (None, (48, 49), None))
    assert 4 not in refuge_forbidden(F, w, free.positions, free.active, 0)


def test_no_ugv_takes_the_last_way_out_of_another():
    """ugv1 on lane node 4 (machine coming), its one free refuge node 12; ugv3 on 13 must
    not take 12."""
    w = edge_weights(F, [Obstacle(102, -5.0, 5.5, -24.0, 0.0)], [], PT)  # back via the end
    assert w.arrival_s is not None and np.isfinite(w.arrival_s[4]) and not w.danger[4]
    forbid = refuge_forbidden(F, w, (4, 49, 13), (True, True, True), 2)
    assert 12 in forbid
    # ugv1 in danger itself is not held back by the rule
    assert refuge_forbidden(F, edge_weights(F, [Obstacle(102, 2.0, 5.5, -24.0, 0.0)], [], PT),
                            (4, 49, 13), (True, True, True), 0) == set()


def _surveyed_like(seed: int = 5) -> Field:
    """The 3x3 grid of 10x2 m boxes with its corners jittered by a few centimetres, as a
    survey's merged detections place them; node 14 (across the row gap from junction 8)
    lies 4 cm east of it."""
    import dataclasses

    f = grid_field(3, 3, 10, 2, 1)
    xy = f.xy_m + np.random.default_rng(seed).normal(0, 0.03, f.xy_m.shape)
    xy[14] = xy[8] + (0.04, -1.0)
    vec = xy[f.dst] - xy[f.src]
    return dataclasses.replace(f, xy_m=xy, length_m=np.hypot(vec[:, 0], vec[:, 1]))


def test_a_tractor_near_a_junction_of_a_surveyed_field_marks_its_lane_ahead():
    """Issue #18 item 1. A tractor drives east along the lane 7 -> 8 -> 9 (the south side of
    the top row of boxes) and is 2 cm short of junction 8, 6 cm off the lane toward the row
    gap. The gap's cross edge 8 - 14 is nearer to it (2 cm) than its own lane (6 cm), and
    its far end lies a little east: taken as the tractor's edge, the look-ahead ran along
    the lane across the gap (14 -> 15 -> ...) and lane 8 -> 9 ahead of it stayed open to the
    UGV on junction 9. The edges within 45 degrees of its motion come first now."""
    f = _surveyed_like()
    from planner.weights import snap_edges

    u = (f.xy_m[9] - f.xy_m[7]) / np.hypot(*(f.xy_m[9] - f.xy_m[7]))
    normal = np.array([u[1], -u[0]])                     # toward the gap (south)
    x, y = f.xy_m[8] - 0.02 * u + 0.06 * normal
    tractor = Obstacle(1, float(x), float(y), float(3 * u[0]), float(3 * u[1]))

    def dist(a: int, b: int) -> float:
        pa, pb, q = f.xy_m[a], f.xy_m[b], np.array([x, y])
        t = np.clip((q - pa) @ (pb - pa) / ((pb - pa) @ (pb - pa)), 0, 1)
        return float(np.hypot(*(pa + t * (pb - pa) - q)))

    # the situation: the cross edge is the nearest, and it points along the motion
    assert dist(8, 14) < dist(7, 8) < dist(8, 2)
    assert (f.xy_m[14] - f.xy_m[8]) @ u > 0
    lane_in, lane_ahead = f.edge_index(7, 8), f.edge_index(8, 9)
    assert snap_edge(f, tractor, P) == lane_in
    parked = Obstacle(2, float(f.xy_m[30, 0]), float(f.xy_m[30, 1]))   # the batched path
    assert list(snap_edges(f, [tractor, parked], P))[0] == lane_in
    for obs in ([tractor], [tractor, parked]):
        w = edge_weights(f, obs, [], PT)
        assert w.blocked[lane_ahead] and w.blocked[f.edge_index(9, 8)]
        assert w.danger[9]
        assert not w.blocked[f.edge_index(14, 15)]       # the lane across the gap is not it
    # the UGV on junction 9 is not sent down the lane toward the tractor
    w = edge_weights(f, [tractor], [], PT)
    visited = np.zeros(f.n_nodes, dtype=bool)
    visited[[9, 35]] = True
    state = FleetState((9, 35), visited, (True, True), (None, None), (None, None))
    phi = np.ones(f.n_nodes)
    for res in (oracle_step(f, w, phi, state, PT, plan=[0]),
                FastPlanner(f, PT).step(w, phi, state, plan=[0])):
        assert res.decisions[0].move != 8


def test_a_standing_machine_and_one_crossing_the_rows_take_the_nearest_edge():
    """Only an edge within 45 degrees of the motion is preferred: a machine crossing the
    rows (northward) next to junction 8 keeps the cross edge; a standing one the nearest."""
    f = _surveyed_like()
    x, y = f.xy_m[8] + (-0.02, -0.06)
    assert snap_edge(f, Obstacle(1, float(x), float(y)), P) in (
        f.edge_index(8, 14), f.edge_index(14, 8))
    assert snap_edge(f, Obstacle(1, float(x), float(y), 0.0, 3.0), P) == f.edge_index(14, 8)
