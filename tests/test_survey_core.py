"""Rows after the start: the mission core swaps in a rebuilt survey field (fake time).

The mission starts on a first pass that missed the middle row of boxes; a second pass adds
it; the core carries visited nodes and the UGVs over by position, tells the UGVs the new node
ids, and the mission completes on the full graph. Replay feeds the same inputs through a new
core and gets the same outputs (the recorded FieldRebuilt carries the exact graph).
"""

import numpy as np

from adapters.mavlink_codec import MavlinkEncoder
from adapters.zenoh_payloads import UgvState, encode_waypoint
from gateway.core.actions import FieldChanged, Record, RequestPlan, SendWaypoint
from gateway.core.events import FieldRebuilt, Joined, MavlinkIn, PlanDone, StateIn, Tick
from gateway.core.mission import Mission
from gateway.core.planning import Solver
from gateway.core.replay import Recorded, replay
from gateway.core.state import Settings
from gateway.core.survey import build_field
from planner.field import grid_field
from planner.model import Params
from planner.survey import RowMerger

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
P = Params(v0_mps=8.0, safety_horizon_s=0.9, ugv_speed_mps=8.0)
SET = Settings(obstacle_ttl_s=0.6, uav_timeout_s=2.0, replan_period_s=0.2, turn_back_s=0.25)


def _fields():
    truth = grid_field(3, 3, 10, 2, 1)
    m = RowMerger()
    for b in truth.boxes:
        if b.row_id not in (3, 4, 5):
            m.add_box(b.row_id, b.corners_m, 0.9)
    first = build_field(m, truth.frame, None, 1, "done")
    for b in truth.boxes[3:6]:
        m.add_box(b.row_id, b.corners_m, 0.9)
    second = build_field(m, truth.frame, None, 2, "more rows")
    return truth, first, second


class _World:
    """UGVs that arrive where they are sent at once; the core's plans solved in process."""

    def __init__(self, f, ugvs=("ugv1", "ugv2")):
        self.m = Mission(f, ugvs, P, (), SET)
        self.solver = Solver(f, P)
        self.now = T0
        self.inputs = []            # (now_ns, event) as fed
        self.waypoints = {u: [] for u in ugvs}
        self.steps = []
        self.pos = {}
        self.node_id = {}           # the node id each UGV reports (the last waypoint's)

    def feed(self, ev):
        self.inputs.append((self.now, ev))
        acts = self.m.handle(ev, self.now)
        for a in acts:
            if isinstance(a, SendWaypoint):
                self.waypoints[a.ugv].append(encode_waypoint(a.wp))
                self.pos[a.ugv] = (a.wp.lat, a.wp.lon)
                self.node_id[a.ugv] = a.wp.node
            elif isinstance(a, Record) and a.topic == "/planner/step":
                import msgspec

                self.steps.append(msgspec.json.encode(a.payload))
            elif isinstance(a, FieldChanged):
                self.solver = Solver(a.field, P)
        for a in acts:
            if isinstance(a, RequestPlan):
                self.now += MS
                self.feed(PlanDone(a.job.job, 0.001, self.solver.solve(a.job)))
        return acts

    def state(self, u, node=None):
        lat, lon = self.pos[u]
        self.now += 5 * MS
        return self.feed(StateIn(UgvState(t_ns=self.now, lat=lat, lon=lon, heading_deg=0.0,
                                          speed_mps=0.0, node=node, status="idle", ugv=u)))


def test_second_pass_extends_the_running_graph():
    truth, first, second = _fields()
    assert first.field.n_nodes == 24 and second.field.n_nodes == 36
    w = _World(first.field)
    f = first.field
    w.feed(MavlinkIn(MavlinkEncoder(sysid=1).heartbeat()))     # the UAV is up
    for u, v in (("ugv1", 0), ("ugv2", 23)):
        lat, lon = f.frame.to_geodetic(*f.xy_m[v])
        w.pos[u] = (float(lat), float(lon))
        w.feed(Joined(u))
        w.state(u)
    for _ in range(12):                     # drive a little on the first graph
        for u in ("ugv1", "ugv2"):
            if u in w.node_id:
                w.state(u, w.node_id[u])
        w.now += 200 * MS
        w.feed(Tick())
    visited_xy = f.xy_m[w.m.visited]
    assert 2 < len(visited_xy) < 24
    acts = w.feed(FieldRebuilt(second.geojson, 2))
    changed = [a for a in acts if isinstance(a, FieldChanged)]
    assert len(changed) == 1 and changed[0].field.n_nodes == 36
    assert w.m.f.n_nodes == 36 and w.m.visited.shape == (36,)
    # every node visited before is visited now, at the same place
    for xy in visited_xy:
        assert w.m.visited[w.m.f.nearest_node(*xy)]
    assert int(w.m.visited.sum()) == len(visited_xy)
    # the UGVs were told the new node ids of where they stand or drive
    told = {a.ugv for a in acts if isinstance(a, SendWaypoint)}
    assert told == {"ugv1", "ugv2"}
    # a state with a node id of the old graph (a UGV that did not take the new id yet) is
    # not believed where it is far from that node
    s = w.m.by_name["ugv1"]
    s.target = None                          # standing at its node, as after a hold
    before = s.node
    old_id = next(v for v in range(36) if np.hypot(*(w.m.f.xy_m[v] - w.m.f.xy_m[before])) > 5)
    n_visited = int(w.m.visited.sum())
    w.now += 5 * MS
    w.m.handle(StateIn(UgvState(t_ns=w.now, lat=w.pos["ugv1"][0], lon=w.pos["ugv1"][1],
                                heading_deg=0.0, speed_mps=0.0, node=old_id, status="idle",
                                ugv="ugv1")), w.now)
    assert int(w.m.visited.sum()) == n_visited and s.node == before
    # and the mission completes on the full graph
    for _ in range(400):
        if w.m.done():
            break
        for u in ("ugv1", "ugv2"):
            w.state(u, w.node_id[u])
        w.now += 200 * MS
        w.feed(Tick())
    assert w.m.done() and w.m.visited.all()

    # replay: the same inputs through a fresh core on the first field give the same outputs
    fresh = Mission(first.field, ("ugv1", "ugv2"), P, (), SET)
    rec_wp = {u: [Recorded(f"/wp/{u}", i, 0, d) for i, d in enumerate(v)]
              for u, v in w.waypoints.items()}
    rec_steps = [Recorded("/planner/step", i, 0, d) for i, d in enumerate(w.steps)]
    rep = replay(fresh, Solver(first.field, P), w.inputs, rec_wp, rec_steps, {}, "t")
    assert rep.divergence is None, rep.divergence.describe()
    assert rep.steps == len(w.steps) and not rep.unmatched


def test_mission_starts_are_honoured_on_a_surveyed_field():
    """Issue #18 item 5: ``mission.starts`` with a survey (they were dropped). A start is a
    node of the field the mission starts on, numbered as its field file would be; a UGV
    within 2.5 m of its start stands on it, even next to a nearer node; one elsewhere starts
    at its nearest node with a warning; starts beyond the surveyed field are dropped, with
    the reason."""
    import numpy as np

    from adapters.zenoh_payloads import UgvState
    from gateway.core.mission import Mission
    from gateway.core.survey import starts_on

    truth, first, _second = _fields()
    m = RowMerger()
    rng = np.random.default_rng(4)
    for b in truth.boxes:                        # jittered detections, as a UAV sends them
        m.add_box(b.row_id, [(x + rng.normal(0, 0.05), y + rng.normal(0, 0.05))
                             for x, y in b.corners_m], 0.9)
    f = build_field(m, truth.frame, None, 1, "done").field
    assert f.n_nodes == truth.n_nodes
    assert np.abs(f.xy_m - truth.xy_m).max() < 0.2     # the field file's numbering
    starts, why = starts_on((7, 30), f)
    assert starts == (7, 30) and why == ""
    dropped, why = starts_on((7, 99), f)
    assert dropped == () and "node 99" in why and "36 nodes" in why
    mission = Mission(f, ["ugv1", "ugv2"], P, starts, SET)
    # ugv1 stands between node 7 and node 8 (1 m apart), nearer 8, within 2.5 m of 7
    x, y = f.xy_m[7] * 0.4 + f.xy_m[8] * 0.6
    lat, lon = f.frame.to_geodetic(x, y)
    # ugv2 stands 0.3 m from node 0, far from its start 30
    x2, y2 = f.xy_m[0] + (0.3, 0.0)
    lat2, lon2 = f.frame.to_geodetic(x2, y2)
    from gateway.core.events import Joined, StateIn

    t = 1_000_000_000
    logs = []
    for name, la, lo, xx, yy in (("ugv1", lat, lon, x, y), ("ugv2", lat2, lon2, x2, y2)):
        mission.handle(Joined(name), t)
        acts = mission.handle(StateIn(UgvState(t, float(la), float(lo), 0.0, 0.0, None,
                                               "idle", float(xx), float(yy), name)), t)
        logs += [a.text for a in acts if hasattr(a, "text")]
    assert mission.by_name["ugv1"].node == 7
    assert mission.by_name["ugv2"].node == 0
    assert any("ugv2's first position is" in t and "start node 30" in t
               and "at node 0, the nearest" in t for t in logs), logs
    assert not any("ugv1's first position" in t for t in logs)
