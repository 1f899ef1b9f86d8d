"""Row coverage (``mission.coverage = "rows"``) through the gateway's mission core.

On fake time (tests/core_rig.py, route plans answered in process by the route worker's own
function) and end to end (``fieldgw demo --coverage rows`` + ``replay --check``).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from adapters.mcap_read import open_recording
from gateway.core.actions import Finish, RequestRoutes, SendWaypoint
from gateway.core.events import Resumed, RoutesDone
from gateway.core.state import Settings
from gateway.runtime.planner_worker import solve_routes
from planner.field import Field, load_field
from planner.swaths import long_sides
from tests.core_rig import CoreRig, note_sent

ROOT = Path(__file__).resolve().parent.parent


def _settings(coverage: str) -> Settings:
    return Settings(obstacle_ttl_s=0.6, uav_timeout_s=2.0, replan_period_s=0.2,
                    turn_back_s=0.25, coverage=coverage, route_budget_s=0.2)


class RoutedRig(CoreRig):
    """CoreRig whose route requests are answered at once by the worker's solve_routes."""

    def _handle(self, ev: Any) -> list[Any]:
        acts = super()._handle(ev)
        out = list(acts)
        for a in acts:
            if isinstance(a, RequestRoutes):
                routes, err = solve_routes(self.f, self.solver.p, a.job)
                out += self._handle(RoutesDone(a.job.job, routes, err))
        return out


def _boxes_driven(rig: CoreRig, trail: dict[str, list[int]]) -> set[int]:
    return _driven(rig.f, trail)


def _driven(f: Field, trail: dict[str, list[int]]) -> set[int]:
    """Boxes one of whose long sides some UGV drove from one end to the other, from the
    nodes each UGV reached in order (independent of the core's bookkeeping)."""
    sides = long_sides(f)
    pairs: dict[tuple[int, int], int] = {}
    for b, two in enumerate(sides):
        for a, c in two:
            pairs[(int(a), int(c))] = b
            pairs[(int(c), int(a))] = b
    done = set()
    for nodes in trail.values():
        for u, v in zip(nodes, nodes[1:], strict=False):
            if (u, v) in pairs:
                done.add(pairs[(u, v)])
    return done


def _drive(rig: CoreRig, max_steps: int = 3000) -> tuple[Finish, list[tuple[set[int], bool]]]:
    """Drive every UGV to the node it is sent to until the core finishes; per arrival the
    boxes driven so far (by the trail) and whether the core finished on it."""
    trail = {name: [node] for name, node in zip(rig.m.by_name, rig.starts, strict=True)}
    pending: dict[str, int] = {}
    for a in rig.log:
        if isinstance(a, SendWaypoint) and not a.wp.hold:
            pending[a.ugv] = a.wp.node
    seen: list[tuple[set[int], bool]] = []
    for _ in range(max_steps):
        if not pending:
            acts = rig.tick() + rig.heartbeat()
        else:
            ugv, node = next(iter(pending.items()))
            del pending[ugv]
            acts = rig.arrive(ugv, node)
            if node != trail[ugv][-1]:
                trail[ugv].append(node)
            seen.append((_boxes_driven(rig, trail), rig.finish(acts) is not None))
        fin = rig.finish(acts)
        if fin is not None:
            return fin, seen
        note_sent(pending, acts)
    raise AssertionError("the mission did not finish")


def test_rows_mode_finishes_when_every_box_has_a_long_side_driven_and_not_before() -> None:
    rig = RoutedRig(settings=_settings("rows"))
    rig.join_all()
    fin, seen = _drive(rig)
    n_boxes = len(rig.f.boxes)
    assert fin.reason == "covered" and fin.exit_code == 0
    assert fin.result["rows_covered"] == fin.result["rows_total"] == n_boxes
    assert fin.result["covered_fraction"] == 1.0
    assert rig.m.rows_done == set(range(n_boxes))
    # the core finished on the arrival that completed the last box, never before
    first_full = next(i for i, (done, _f) in enumerate(seen) if len(done) == n_boxes)
    assert [i for i, (_d, f) in enumerate(seen) if f] == [first_full]
    assert all(not f for done, f in seen if len(done) < n_boxes)
    # the steps fed the planner the rows done; the routes were row routes
    steps = [a.payload for a in rig.log if getattr(a, "topic", "") == "/planner/step"]
    assert any(s["inputs"].get("rows_done") for s in steps)
    routes = [a.payload for a in rig.log if getattr(a, "topic", "") == "/planner/routes"]
    assert routes and all(json.loads(r["routes"])["coverage"] == "rows" for r in routes
                          if r["routes"])
    st = rig.m.status()
    assert st["rows_covered"] == n_boxes and st["rows_total"] == n_boxes


def test_rows_progress_counts_rows_not_nodes() -> None:
    """A UGV touring corners over short sides visits nodes but covers no row."""
    rig = CoreRig(settings=_settings("rows"), ugvs=("ugv1",), starts=(0,), auto_plan=False)
    m = rig.m
    rig.join_all()
    sides = long_sides(rig.f)
    a, c = (int(x) for x in sides[0][0])
    # drive a short side of box 0 (its two long sides' first ends), then a long side
    short = int(sides[0][1][1]) if rig.f.edge_index(a, int(sides[0][1][1])) >= 0 \
        else int(sides[0][1][0])
    assert rig.f.edge_index(a, short) >= 0
    m.drove(a, short)
    assert m.rows_done == set() and m.covered_fraction() == 0.0
    m.drove(c, a)                                  # either direction counts
    assert m.rows_done == {0}
    assert m.covered_fraction() == pytest.approx(1 / len(rig.f.boxes))
    assert not m.done()


def test_node_mode_is_unchanged_by_rows_support() -> None:
    rig = RoutedRig(settings=_settings("nodes"))
    rig.join_all()
    fin, _seen = _drive(rig)
    assert fin.reason == "covered" and fin.exit_code == 0
    assert "rows_covered" not in fin.result and "rows_total" not in fin.result
    assert fin.result["covered_fraction"] == 1.0
    assert bool(rig.m.visited[rig.m.todo].all())
    assert rig.m.rows_done == set()
    steps = [a.payload for a in rig.log if getattr(a, "topic", "") == "/planner/step"]
    assert steps and all("rows_done" not in s["inputs"] for s in steps)
    assert "rows_total" not in rig.m.status()


def _box_mid_sides(f: Field, b: int) -> list[tuple[float, float]]:
    """The middles of the two long sides of box ``b``."""
    return [tuple(float(c) for c in (f.xy_m[int(a)] + f.xy_m[int(z)]) / 2)
            for a, z in long_sides(f)[b]]


def test_a_blocked_box_is_given_up_and_the_mission_ends_naming_it() -> None:
    """Issue #18 item 2. Two machines parked on both long sides of box 5: no UGV can drive
    it. Blocked for blocked_timeout_s in all, it is given up like a node in node coverage;
    every other box is driven, and the mission ends "covered except blocked rows" (exit 1)
    naming the box and the cause, instead of running to max_duration_s."""
    s = Settings(obstacle_ttl_s=0.6, uav_timeout_s=2.0, replan_period_s=0.2, turn_back_s=0.25,
                 coverage="rows", route_budget_s=0.2, blocked_timeout_s=3.0)
    rig = RoutedRig(settings=s)
    (x1, y1), (x2, y2) = _box_mid_sides(rig.f, 5)
    rig.join_all()
    rig.heartbeat()
    fin = rig.run_to_end(each_tick=lambda: [rig.adsb(301, x1, y1), rig.adsb(302, x2, y2)])
    assert fin.reason == "covered except blocked rows" and fin.exit_code == 1, fin
    assert fin.result["blocked_rows"] == {"5": "machinery"}, fin.result
    assert fin.result["blocked_nodes"] == {}
    assert rig.m.rows_done == set(range(len(rig.f.boxes))) - {5}
    assert fin.result["rows_covered"] == len(rig.f.boxes) - 1
    logs = rig.logs(rig.log)
    assert any(t.startswith("box 5 blocked: machinery") for t in logs)
    assert any(t.startswith("box 5 given up: blocked for 3 s (machinery)") for t in logs)
    assert any("rows left blocked (not covered): box 5 (machinery)" in t for t in logs)
    assert rig.m.status()["rows_given_up"] == [5]


def test_a_box_blocked_on_and_off_is_given_up_on_its_total_blocked_time() -> None:
    from gateway.core.rows import BoxBlocking

    f = RoutedRig(settings=_settings("rows")).f
    bb = BoxBlocking(f)
    a, c = (int(v) for v in long_sides(f)[2][0])
    assert bb.note({a: "no safe path"}, set(), 0) == ["box 2 blocked: no safe path"]
    assert bb.note({}, set(), 2 * 10**9) == ["box 2 reachable again"]
    assert bb.give_up([2], 10 * 10**9, 3 * 10**9) == []           # 2 s so far
    bb.note({c: "machinery", a: "no safe path"}, set(), 20 * 10**9)
    assert bb.give_up([2], 21 * 10**9, 3 * 10**9) == [2]          # 2 s + 1 s
    assert bb.given_up == {2: "machinery"}
    # a box done is not blocked, whatever its corners
    assert bb.note({a: "machinery"}, {2}, 22 * 10**9) == []


def test_resume_in_rows_mode_carries_the_rows_driven_over() -> None:
    """Issue #18 item 2: --resume in rows mode (it was refused). The boxes the earlier run
    drove count as done: the progress says so, no route takes them again, and the mission
    ends covered once the others are driven."""
    rig = RoutedRig(settings=_settings("rows"))
    n = len(rig.f.boxes)
    before = tuple(range(0, n, 2))
    acts = rig.feed(Resumed("old.mcap", (0, 24, 56), {"ugv1": 0, "ugv2": 24, "ugv3": 56},
                            before + (n + 3,)))
    assert rig.finish(acts) is None
    assert rig.m.rows_done == set(before)                  # a box the field lacks: dropped
    assert any(f"{len(before)} of {n} rows already driven" in t for t in rig.logs(acts))
    assert rig.m.status()["rows_covered"] == len(before)
    rig.join_all()
    fin, _seen = _drive(rig)
    assert fin.reason == "covered" and fin.exit_code == 0, fin
    sbox = {}
    for b, two in enumerate(long_sides(rig.f)):
        for a, c in two:
            sbox[(int(a), int(c))] = sbox[(int(c), int(a))] = b
    for r in [a.payload for a in rig.log if getattr(a, "topic", "") == "/planner/routes"]:
        if r["routes"]:
            for route in json.loads(r["routes"])["routes"]:
                swaths = {sbox.get((route[i], route[i + 1])) for i in range(0, len(route), 2)}
                assert not swaths & set(before), swaths & set(before)


@pytest.mark.soak     # the default suite: a rows mission through the gateway, killed and
@pytest.mark.timeout(300)   # resumed to the end (test_gateway_sigkill_then_resume_in_rows_mode...)
def test_demo_rows_covers_every_row_and_replays_byte_identical(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = subprocess.run(
        [sys.executable, "-m", "gateway", "demo", "--scenario", "none", "--coverage", "rows",
         "--out", str(out), "--speedup", "8", "--timeout", "150"],
        cwd=ROOT, capture_output=True, text=True, timeout=280)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    # the demo's last line: "demo none: covered, 100% covered (16 of 16 rows), 233.0 m driven"
    m = re.search(r"demo none: (\w+), (\d+)% covered \((\d+) of (\d+) rows\), ([\d.]+) m driven",
                  r.stdout)
    assert m, r.stdout[-2000:]
    assert m.group(1) == "covered" and m.group(2) == "100"
    assert m.group(3) == m.group(4) == "16"
    log = (out / "logs" / "gateway.log").read_text(errors="replace")
    assert "of 16 rows covered" in log                   # progress counts rows
    recs = sorted((out / "runs").glob("*.mcap"))
    assert len(recs) == 1
    # every row driven, from the UGVs' own reports in the recording (not the core's count)
    f = load_field(out / "field.geojson")
    trail: dict[str, list[int]] = {}
    for topic, _t, data in open_recording(recs[0]).messages():
        if topic.startswith("/zenoh/in/") and topic.endswith("/state"):
            st = json.loads(bytes(data))
            nodes = trail.setdefault(st["ugv"], [])
            if st["node"] is not None and (not nodes or nodes[-1] != st["node"]):
                nodes.append(int(st["node"]))
    assert _driven(f, trail) == set(range(len(f.boxes))) and len(f.boxes) == 16
    chk = subprocess.run([sys.executable, "-m", "gateway", "replay", str(recs[-1]),
                          "--check"], cwd=ROOT, capture_output=True, text=True, timeout=200)
    assert chk.returncode == 0, chk.stdout[-2000:] + chk.stderr[-2000:]



@pytest.mark.timeout(240)
def test_gateway_sigkill_then_resume_in_rows_mode_carries_the_rows_over(tmp_path: Path) -> None:
    """Issue #18 item 2 end to end: fieldgw run in rows mode killed with SIGKILL part way,
    then --resume: the second run starts with the rows the first drove as done, never sets
    out to drive them again, and ends covered."""
    import signal

    from tests.fault_rig import FaultRig, Rec

    with FaultRig(tmp_path, speedup=8.0, max_duration_s=90.0) as rig:
        text = rig.config_path.read_text(encoding="utf-8")
        rig.config_path.write_text(text.replace('mode = "complete"',
                                                'mode = "complete"\ncoverage = "rows"', 1),
                                   encoding="utf-8")
        gw1 = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav()
        rig.wait_progress(0.3, 60)
        gw1.signal(signal.SIGKILL)
        gw1.popen.wait(timeout=10)
        old = rig.recordings()[-1]
        rec1 = Rec(old)
        gw2 = rig.start_gateway(resume=old)
        result = rig.result(110, gw2)
    assert result["reason"] == "covered" and result["exit_code"] == 0, result
    assert result["rows_covered"] == result["rows_total"] == len(rig.field.boxes), result
    trail1 = {u: [n for _t, n in rec1.arrivals(u)] for u in rig.ugvs}
    run1 = _driven(rig.field, trail1)
    assert run1, trail1
    new = [p for p in rig.recordings() if p != old]
    assert len(new) == 1
    steps2 = Rec(new[0]).steps()
    assert steps2
    first = set(steps2[0][1]["inputs"].get("rows_done", []))
    assert run1 <= first, run1 - first
    # no route of run 2 takes a swath of a box run 1 drove
    pairs = {}
    for b, two in enumerate(long_sides(rig.field)):
        for a, c in two:
            pairs[(int(a), int(c))] = pairs[(int(c), int(a))] = b
    for m in Rec(new[0]).topic("/planner/routes"):
        r = m.json()
        if r["routes"]:
            for route in json.loads(r["routes"])["routes"]:
                took = {pairs.get((route[i], route[i + 1])) for i in range(0, len(route), 2)}
                assert not took & run1, took & run1
