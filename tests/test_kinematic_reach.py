"""A UGV that reports its minimum turning radius (``UgvState.turn_radius_m``): the gateway
works out up front which nodes it can reach making only turns that fit in the lanes
(:func:`planner.kinematics.reachable`), never plans the others for it, and, when no UGV can
reach a node, ends the mission ``covered except refused nodes`` with the reason, instead of
sending each move and waiting for its refusal (docs/zenoh.md, "Refused moves")."""

from __future__ import annotations

import numpy as np
from core_rig import MS, CoreRig, note_sent
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.zenoh_payloads import UgvState
from gateway.core.actions import Finish, SendWaypoint
from gateway.core.events import Joined, StateIn
from planner.field import grid_field
from planner.kinematics import reachable, turn_fits, turn_room_m

PX4_RADIUS_M = 0.556           # the PX4 SIH Ackermann rover: RA_WHEEL_BASE / tan(RA_MAX_STR_ANG)


def _with_radius(rig: CoreRig, ugv: str, node: int, heading_deg: float,
                 radius_m: float | None) -> StateIn:
    x, y = (float(c) for c in rig.f.xy_m[node])
    lat, lon = rig.f.frame.to_geodetic(x, y)
    return StateIn(UgvState(t_ns=rig.now, lat=float(lat), lon=float(lon),
                            heading_deg=heading_deg, speed_mps=0.0, node=node, status="idle",
                            x_m=x, y_m=y, ugv=ugv, turn_radius_m=radius_m))


def _run(rig: CoreRig, max_steps: int = 4000) -> tuple[Finish, list[tuple[str, int]]]:
    pending: dict[str, int] = {}
    sent: list[tuple[str, int]] = []
    note_sent(pending, rig.log)
    for _ in range(max_steps):
        fin = rig.finish(rig.log)
        if fin is not None:
            return fin, sent
        if not pending:
            acts = rig.tick() + rig.heartbeat()
        else:
            ugv, node = next(iter(pending.items()))
            del pending[ugv]
            sent.append((ugv, node))
            acts = rig.arrive(ugv, node)
        note_sent(pending, acts)
    raise AssertionError("the mission did not finish")


def _column(rig: CoreRig, node: int) -> set[int]:
    x = rig.f.xy_m[node][0]
    return {int(v) for v in np.flatnonzero(np.abs(rig.f.xy_m[:, 0] - x) < 1e-6)}


def test_reach_of_a_car_on_the_lattice_is_the_line_ahead() -> None:
    f = grid_field(4, 4)                     # the demo's 64-node lattice, 1 m gaps
    col = {int(v) for v in np.flatnonzero(np.abs(f.xy_m[:, 0] - f.xy_m[0, 0]) < 1e-6)}
    south = reachable(f, 0, 180.0, PX4_RADIUS_M, 0.5)
    assert set(np.flatnonzero(south)) == col          # node 0 is the top-left corner
    assert set(np.flatnonzero(reachable(f, 0, 90.0, PX4_RADIUS_M, 0.5))) == \
        {int(v) for v in np.flatnonzero(np.abs(f.xy_m[:, 1] - f.xy_m[0, 1]) < 1e-6)}
    assert reachable(f, 0, 180.0, 0.0, 0.5).all()     # on the spot: everything
    assert reachable(f, 0, 180.0, 0.45, 0.5).all()    # tight enough for 90° in the lane
    assert not turn_fits(PX4_RADIUS_M, 0.5, 0.0, 180.0) and turn_fits(0.2, 0.5, 0.0, 180.0)
    assert abs(turn_room_m(PX4_RADIUS_M, 90.0) - PX4_RADIUS_M) < 1e-9


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 63), st.sampled_from([0.0, 90.0, 180.0, 270.0]),
       st.floats(0.0, 2.0))
def test_reach_is_closed_under_the_moves_that_fit(start: int, heading: float,
                                                  radius: float) -> None:
    """The start is always reached, a larger radius never reaches more, and one that fits a
    90° turn in the lane reaches every node of the connected lattice."""
    f = grid_field(4, 4)
    r = reachable(f, start, heading, radius, 0.5)
    assert r[start]
    assert (reachable(f, start, heading, radius + 0.5, 0.5) <= r).all()
    if radius <= 0.5:
        assert r.all()


def test_a_car_like_ugv_is_planned_only_along_its_line_and_the_other_covers_the_rest() -> None:
    rig = CoreRig(ugvs=("ugv1", "ugv2"), starts=(0, 63))
    rig.feed(Joined("ugv1"))
    acts = rig.feed(_with_radius(rig, "ugv1", 0, 180.0, PX4_RADIUS_M))
    logs = rig.logs(acts)
    assert any("ugv1 turns no tighter than 0.56 m: it can reach 8 of 64 nodes from node 0"
               in t and "never sent back" in t for t in logs), logs
    assert rig.m.by_name["ugv1"].no_turn_back
    rig.feed(Joined("ugv2"))
    rig.feed(rig.state("ugv2", 63))
    rig.heartbeat()
    fin, sent = _run(rig)
    assert fin.exit_code == 0, fin
    col = _column(rig, 0)
    mine = [v for u, v in sent if u == "ugv1"]
    assert mine and set(mine) <= col, mine        # never off its line
    hold = [a.wp.node for a in rig.log if isinstance(a, SendWaypoint) and a.ugv == "ugv1"]
    assert set(hold) <= col, hold


def test_nodes_no_ugv_can_reach_end_the_mission_covered_except_with_the_reason() -> None:
    rig = CoreRig(ugvs=("ugv1", "ugv2"), starts=(0, 63))
    for name, node, hdg in (("ugv1", 0, 180.0), ("ugv2", 63, 0.0)):
        rig.feed(Joined(name))
        rig.feed(_with_radius(rig, name, node, hdg, PX4_RADIUS_M), 10 * MS)
    rig.heartbeat()
    fin, sent = _run(rig)
    assert fin.exit_code == 1, fin
    assert fin.result.get("refused_nodes"), fin.result
    n_out = len(fin.result["refused_nodes"])
    reach = _column(rig, 0) | _column(rig, 63)
    assert n_out == rig.f.n_nodes - len(reach), (n_out, len(reach))
    why = next(iter(fin.result["refused_nodes"].values()))
    assert "out of its reach" in why and "minimum turning radius 0.56 m" in why, why
    assert {v for _u, v in sent} <= reach


def test_a_ugv_that_turns_on_the_spot_says_so_and_nothing_changes() -> None:
    rig = CoreRig(ugvs=("ugv1", "ugv2"), starts=(0, 63))
    rig.feed(Joined("ugv1"))
    rig.feed(_with_radius(rig, "ugv1", 0, 180.0, 0.0))
    s = rig.m.by_name["ugv1"]
    assert s.reach_known and not s.refused and not s.no_turn_back

