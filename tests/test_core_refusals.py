"""Refused moves in the mission core, on fake time (docs/zenoh.md "Refused moves"): a UGV
that refuses a waypoint (``refused_node``, say a turn too tight for it) is not sent there
again; the node goes to another UGV, or, when every UGV refused it, the mission ends
"covered except refused nodes" (exit 1) and names it with the reasons."""

from __future__ import annotations

from typing import Any

from core_rig import MS, CoreRig, S, note_sent

from adapters.zenoh_payloads import UgvState
from gateway.core.actions import Finish, SendWaypoint
from gateway.core.events import Joined, Left, StateIn

WHY = "a 90° turn needs 1.50 m beside the lattice line (minimum turning radius 1.50 m), " \
      "the lane leaves 0.50 m"


def _rig() -> CoreRig:
    rig = CoreRig(ugvs=("ugv1", "ugv2"), starts=(0, 63))
    rig.join_all()
    rig.heartbeat()
    return rig


def _refuses(rig: CoreRig, ugv: str, node: int) -> StateIn:
    """The state a UGV behind ``fieldgw ugv-bridge`` sends after refusing ``node``: idle
    where it stands, the reason in the documented form (decode_state fills refused_node)."""
    s = rig.m.by_name[ugv]
    assert s.node is not None
    x, y = (float(c) for c in rig.f.xy_m[s.node])
    lat, lon = rig.f.frame.to_geodetic(x, y)
    return StateIn(UgvState(rig.now, float(lat), float(lon), 0.0, 0.0, s.node, "idle", x, y,
                            ugv, f"waypoint to node {node} refused: {WHY}", node))


def _drive(rig: CoreRig, refuse: dict[str, set[int]], max_steps: int = 4000
           ) -> tuple[Finish, list[tuple[str, int]]]:
    """Like CoreRig.run_to_end, but a UGV sent to a node in ``refuse[ugv]`` refuses it.
    Returns the end and every (ugv, node) refused."""
    pending: dict[str, int] = {}
    refused: list[tuple[str, int]] = []
    note_sent(pending, rig.log)
    for _ in range(max_steps):
        fin = rig.finish(rig.log)
        if fin is not None:
            return fin, refused
        if not pending:
            acts = rig.tick() + rig.heartbeat()
        else:
            ugv, node = next(iter(pending.items()))
            del pending[ugv]
            if node in refuse.get(ugv, set()):
                refused.append((ugv, node))
                acts = rig.feed(_refuses(rig, ugv, node), 100 * MS)
            else:
                acts = rig.arrive(ugv, node)
        note_sent(pending, acts)
    raise AssertionError("the mission did not finish")


def _first_move(rig: CoreRig, ugv: str) -> int:
    return next(a.wp.node for a in rig.log if isinstance(a, SendWaypoint) and a.ugv == ugv
                and not a.wp.hold)


def _sent(acts: list[Any], ugv: str) -> list[int]:
    return [a.wp.node for a in acts if isinstance(a, SendWaypoint) and a.ugv == ugv
            and not a.wp.hold]


def test_a_refused_node_goes_to_the_other_ugv_and_the_mission_completes() -> None:
    rig = _rig()
    n = _first_move(rig, "ugv1")
    acts = rig.feed(_refuses(rig, "ugv1", n), 100 * MS)
    logs = rig.logs(acts)
    assert any(f"ugv1 refused to drive from node 0 to node {n}: {WHY}; node {n} goes to "
               "another UGV (ugv2)" in t for t in logs), logs
    s = rig.m.by_name["ugv1"]
    assert set(s.refused) == {n} and s.target != n     # planned at once, elsewhere
    assert n not in _sent(acts, "ugv1")
    # counted in the status, and the next planner step carries it (recorded on /planner/step)
    prog = rig.m.status()
    assert prog["refusals"] == 1 and prog["ugvs"]["ugv1"]["refused"] == {str(n): WHY}
    assert prog["refused_by_all"] == {}
    start = len(rig.log)
    fin, refused = _drive(rig, {"ugv1": {n}})
    assert refused == []                      # never sent there again
    assert n not in _sent(rig.log[start:], "ugv1")
    assert fin.reason == "covered" and fin.exit_code == 0, fin
    assert rig.m.visited[n] and fin.result["refusals"] == 1
    assert fin.result["refused_nodes"] == {}
    steps = [a.payload for a in rig.log[start:] if getattr(a, "topic", "") == "/planner/step"]
    assert steps and steps[0]["inputs"]["refused"] == [[n], []]


def test_a_node_every_ugv_refuses_is_named_not_covered_and_the_mission_exits_1() -> None:
    rig = _rig()
    n = _first_move(rig, "ugv1")
    rig.feed(_refuses(rig, "ugv1", n), 100 * MS)
    fin, refused = _drive(rig, {"ugv1": {n}, "ugv2": {n}})
    assert refused == [("ugv2", n)]           # ugv2 tried it once, ugv1 never again
    assert fin.reason == "covered except refused nodes" and fin.exit_code == 1, fin
    why = fin.result["refused_nodes"][str(n)]
    assert f"ugv1 refused it: {WHY}" in why and f"ugv2 refused it: {WHY}" in why
    assert fin.result["blocked_nodes"] == {} and fin.result["refusals"] == 2
    assert not rig.m.visited[n] and rig.m.covered_fraction() < 1.0
    assert any(f"every UGV refused node {n}: it is not covered" in t for t in rig.logs(rig.log))
    assert any(t.startswith("nodes not covered, every UGV refused the move there: "
                            f"{n} (ugv1 refused it") for t in rig.logs(rig.log))
    # every other node was covered
    left = [v for v in rig.m.left_to_visit()]
    assert left == [n]


def test_an_old_reason_does_not_count_and_a_ugv_that_rejoins_may_try_again() -> None:
    rig = _rig()
    n = _first_move(rig, "ugv1")
    # a refusal of a node it was not sent to (an old reason still in its state): ignored
    other = next(v for v in range(rig.f.n_nodes) if v not in (n, 0))
    acts = rig.feed(_refuses(rig, "ugv1", other), 100 * MS)
    assert not rig.m.by_name["ugv1"].refused and not any("refused" in t for t in rig.logs(acts))
    rig.feed(_refuses(rig, "ugv1", n), 100 * MS)
    assert set(rig.m.by_name["ugv1"].refused) == {n}
    # a person drove it elsewhere and it came back (token dropped and returned): lifted
    rig.feed(Left("ugv1"), 1 * S)
    acts = rig.feed(Joined("ugv1"), 1 * S)
    assert any("may be sent to it again" in t for t in rig.logs(acts))
    assert not rig.m.by_name["ugv1"].refused and "refusals" not in rig.m.status()


def test_a_node_only_a_boxed_in_ugv_did_not_refuse_is_not_covered_either() -> None:
    """ugv1 on corner node 0 refuses both its neighbours (1 and 8): it can go nowhere. ugv2
    covers the rest but refuses node 27: nobody will cover 27, and the mission says so."""
    rig = _rig()
    fin, refused = _drive(rig, {"ugv1": {1, 8}, "ugv2": {27}})
    assert sorted(refused) == [("ugv1", 1), ("ugv1", 8), ("ugv2", 27)]
    assert fin.reason == "covered except refused nodes" and fin.exit_code == 1, fin
    why = fin.result["refused_nodes"]["27"]
    assert "ugv1 cannot get there without a node it refused (1, 8)" in why
    assert f"ugv2 refused it: {WHY}" in why
    assert rig.m.left_to_visit() == [27]
