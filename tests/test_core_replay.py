"""Whole-gateway replay on fake time: a mission's recorded inputs through a fresh core give
byte-identical outputs, and a changed output is named with its field."""

from __future__ import annotations

import json
from typing import Any

import msgspec
from core_rig import MS, CoreRig

from adapters.topics import TOPIC_PLANNER_STEP
from adapters.zenoh_payloads import encode_waypoint
from gateway.core.actions import Record, SendWaypoint
from gateway.core.events import EventRecord, MavlinkIn, Tick, decode_record, encode_record
from gateway.core.mission import Mission
from gateway.core.planning import RouteJob, StepInputs
from gateway.core.replay import Recorded, check_route_plan, merge_inputs, replay

LANE_Y = 2.5


def _mission() -> CoreRig:
    rig = CoreRig()
    rig.join_all()
    rig.heartbeat()
    rig.feed(rig.adsb(104, -16.0, LANE_Y, 8.0, 0.0), 10 * MS)
    rig.tick()
    rig.feed(rig.adsb(104, -12.0, LANE_Y, 8.0, 0.0), 500 * MS)
    rig.run_to_end()
    return rig


def _as_recorded(rig: CoreRig) -> tuple[list[tuple[int, bytes]], list[EventRecord],
                                        dict[str, list[Recorded]], list[Recorded]]:
    """What the runner would have written: datagrams, event records, waypoints, steps."""
    datagrams = [(t, ev.data) for _s, t, ev in rig.recorded if isinstance(ev, MavlinkIn)]
    events = [decode_record(encode_record(s, t, ev)) for s, t, ev in rig.recorded
              if not isinstance(ev, MavlinkIn)]
    wps: dict[str, list[Recorded]] = {u: [] for u in rig.m.by_name}
    steps: list[Recorded] = []
    for a in rig.log:
        if isinstance(a, SendWaypoint):
            q = wps[a.ugv]
            q.append(Recorded("wp", len(q), a.wp.t_ns, encode_waypoint(a.wp)))
        elif isinstance(a, Record) and a.topic == TOPIC_PLANNER_STEP:
            steps.append(Recorded(a.topic, len(steps), a.t_ns, msgspec.json.encode(a.payload)))
    return datagrams, events, wps, steps


def _fresh(rig: CoreRig) -> Mission:
    return Mission(rig.f, list(rig.m.by_name), rig.m.p, rig.starts, rig.settings)


def test_a_mission_replays_byte_identical() -> None:
    rig = _mission()
    dg, ev, wps, steps = _as_recorded(rig)
    assert dg and ev and steps
    rep = replay(_fresh(rig), rig.solver, merge_inputs(dg, ev), wps, steps, {}, "demo")
    assert rep.divergence is None and rep.unmatched == []
    assert rep.waypoints == sum(len(v) for v in wps.values())
    assert rep.steps == len(steps) and rep.finished == "covered"
    assert rep.inputs == len(rig.recorded) and rep.datagrams == len(dg)


def test_a_changed_waypoint_is_named_with_its_field() -> None:
    rig = _mission()
    dg, ev, wps, steps = _as_recorded(rig)
    r = wps["ugv2"][3]
    doc = msgspec.json.decode(r.data)
    doc["node"] += 1
    wps["ugv2"][3] = Recorded(r.topic, r.index, r.t_ns, msgspec.json.encode(doc))
    rep = replay(_fresh(rig), rig.solver, merge_inputs(dg, ev), wps, steps, {}, "demo")
    assert rep.divergence is not None
    text = rep.divergence.describe()
    assert "ugv/ugv2/waypoint record 3" in text and "differs in node" in text


def test_a_changed_step_input_is_named_with_its_path() -> None:
    rig = _mission()
    dg, ev, wps, steps = _as_recorded(rig)
    r = steps[5]
    doc = msgspec.json.decode(r.data)
    doc["inputs"]["visited"][1] += 1
    steps[5] = Recorded(r.topic, r.index, r.t_ns, msgspec.json.encode(doc))
    rep = replay(_fresh(rig), rig.solver, merge_inputs(dg, ev), wps, steps, {}, "demo")
    assert rep.divergence is not None
    assert rep.divergence.message.startswith("/planner/step record 5")
    assert rep.divergence.field == "inputs.visited[1]"


def test_a_lost_input_shows_as_a_divergence_or_leftover() -> None:
    rig = _mission()
    dg, ev, wps, steps = _as_recorded(rig)
    del dg[1]                                  # the first ADSB detection
    rep = replay(_fresh(rig), rig.solver, merge_inputs(dg, ev), wps, steps, {}, "demo")
    assert rep.divergence is not None or rep.unmatched


def test_merge_puts_datagrams_in_the_places_no_record_holds() -> None:
    dg = [(10, b"a"), (11, b"b"), (12, b"c")]
    ev = [decode_record(encode_record(1, 5, Tick())), decode_record(encode_record(3, 6, Tick()))]
    order = [(t, getattr(e, "data", "tick")) for t, e in merge_inputs(dg, ev)]
    assert order == [(10, b"a"), (5, "tick"), (11, b"b"), (6, "tick"), (12, b"c")]


def test_a_hostile_event_record_is_one_line_exit_2(tmp_path, capsys) -> None:
    """A /gateway/events payload that is not an event record: exit 2, one line naming the
    channel, the record and the problem (no traceback)."""
    import json as _json

    from adapters.mcap_record import Recorder
    from adapters.topics import TOPIC_GATEWAY_EVENTS
    from gateway.cli import main
    from gateway.config import load_config, render_config
    from planner.field import grid_field

    f = grid_field(2, 2)
    cfg = render_config(load_config(None))
    rec = Recorder.open(tmp_path, {"field_id": "demo", "ugvs": "ugv1,ugv2,ugv3",
                                   "mode": "complete"},
                        [("field.geojson", "application/geo+json",
                          _json.dumps(f.to_geojson()).encode()),
                         ("mission.toml", "application/toml", cfg.encode())])
    good = decode_record(encode_record(0, 5, Tick()))
    rec.write_event(TOPIC_GATEWAY_EVENTS, good, 5)
    rec.write_event(TOPIC_GATEWAY_EVENTS, {"seq": "x", "event": [1, 2, 3]}, 6)
    rec.close()
    capsys.readouterr()
    rc = main(["replay", str(rec.path), "--check"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(err) == 1 and TOPIC_GATEWAY_EVENTS in err[0] and "record 1" in err[0], err


def _tampered(steps: list[Recorded], k: int, edit: Any) -> list[Recorded]:
    r = steps[k]
    doc = msgspec.json.decode(r.data)
    edit(doc)
    return [*steps[:k], Recorded(r.topic, r.index, r.t_ns, msgspec.json.encode(doc)),
            *steps[k + 1:]]


def test_a_tampered_recorded_decision_fails_the_check() -> None:
    """The check re-solves every plan job: a recorded decision (a move, a reason) that the
    planner does not make again is a divergence, never taken on trust."""
    rig = _mission()
    dg, ev, wps, steps = _as_recorded(rig)
    k = next(i for i, r in enumerate(steps)
             if any(m is not None for m in msgspec.json.decode(r.data)["moves"]))
    doc = msgspec.json.decode(steps[k].data)
    u = next(i for i, m in enumerate(doc["moves"]) if m is not None)

    def move_elsewhere(d: dict[str, Any]) -> None:
        d["moves"][u] = (d["moves"][u] + 1) % rig.f.n_nodes

    def other_reason(d: dict[str, Any]) -> None:
        d["reasons"][u] = "hold"

    for edit, name in ((move_elsewhere, f"moves[{u}]"), (other_reason, f"reasons[{u}]")):
        rep = replay(_fresh(rig), rig.solver, merge_inputs(dg, ev), wps,
                     _tampered(steps, k, edit), {}, "demo")
        assert rep.divergence is not None, name
        assert rep.divergence.message.startswith(f"/planner/step record {k}")
        assert rep.divergence.field == name, rep.divergence.describe()
    rep = replay(_fresh(rig), rig.solver, merge_inputs(dg, ev), wps, steps, {}, "demo")
    assert rep.divergence is None and rep.plans_solved >= rep.steps > 0


# ------------------------------------------------------------------------------------------
# Route plans: taken from the recording (OR-tools is not reproducible), checked, not re-solved


def _route_job(rig: CoreRig) -> tuple[RouteJob, str]:
    """A real route plan for the rig's field, from three UGVs at their starts."""
    from gateway.core.planning import _state
    from planner.routes import plan_routes

    n = 3
    inp = StepInputs((), (), (), tuple(rig.starts), (True, True, False), tuple(rig.starts[:2]),
                     (None,) * n, (None,) * n, (0, 1))
    job = RouteJob(7, inp, (), 0.0)
    plan = plan_routes(rig.f, rig.solver.weights(inp), _state(rig.f, inp), None, rig.m.p, 0.0,
                       solution_limit=1)
    return job, plan.to_json()


def _edit_plan(text: str, edit: Any) -> str:
    doc = json.loads(text)
    edit(doc)
    return json.dumps(doc)


def test_a_recorded_route_plan_is_checked_not_trusted() -> None:
    rig = CoreRig()
    job, good = _route_job(rig)
    assert check_route_plan(good, job, rig.solver) == ""
    doc = json.loads(good)
    assert doc["routes"][0] and doc["routes"][1] and not doc["routes"][2]

    def cheaper(d: dict[str, Any]) -> None:
        d["cost_m"][0] = round(d["cost_m"][0] * 0.5, 4)

    def moved(d: dict[str, Any]) -> None:
        d["starts"][1] = (d["starts"][1] + 1) % rig.f.n_nodes

    def off_field(d: dict[str, Any]) -> None:
        d["routes"][0][0] = rig.f.n_nodes + 5

    def inactive(d: dict[str, Any]) -> None:
        d["routes"][2] = [d["routes"][0][-1]]
        d["active"][2] = False

    def one_short(d: dict[str, Any]) -> None:
        d["routes"].pop()
        d["starts"].pop()
        d["active"].pop()
        d["cost_m"].pop()

    for edit, says in ((cheaper, "less than"), (moved, "planned from nodes"),
                       (off_field, "beyond the field"), (inactive, "not active"),
                       (one_short, "2 routes for 3 UGVs")):
        why = check_route_plan(_edit_plan(good, edit), job, rig.solver)
        assert says in why, (edit.__name__, why)
    assert "not JSON" in check_route_plan("{[", job, rig.solver)


def test_a_tampered_route_plan_stops_the_replay() -> None:
    """Fed through replay: the core asks for routes, the recorded (tampered) answer comes
    back and is refused before the core follows it."""
    from gateway.core.events import RoutesDone

    rig = CoreRig()
    job, good = _route_job(rig)

    class AskRoutes:
        """A core that asks for one route plan and records nothing else."""

        def handle(self, ev: Any, now_ns: int) -> list[Any]:
            from gateway.core.actions import RequestRoutes

            return [RequestRoutes(job)] if isinstance(ev, Tick) else []

    bad = _edit_plan(good, lambda d: d["cost_m"].__setitem__(1, 0.5))
    inputs = [(1, Tick()), (2, RoutesDone(job.job))]
    for plan, ok in ((good, True), (bad, False)):
        rep = replay(AskRoutes(), rig.solver, iter(inputs), {}, [],  # type: ignore[arg-type]
                     {job.job: (plan, "")}, "demo")
        assert (rep.divergence is None) == ok, rep.divergence
        assert rep.routes_checked == (1 if ok else 0)
    assert rep.divergence is not None
    assert rep.divergence.message == "/planner/routes route plan of job 7"
    assert "route 1 costs 0.5000 m as recorded, less than" in rep.divergence.describe()


def test_a_route_record_that_is_no_plan_is_one_line_exit_2(tmp_path, capsys) -> None:
    """A /planner/routes record whose plan does not parse is a hostile record (exit 2, one
    line naming the channel and the record), not a check that failed."""
    from adapters.mcap_record import Recorder
    from adapters.topics import TOPIC_GATEWAY_EVENTS, TOPIC_PLANNER_ROUTES
    from gateway.cli import main
    from gateway.config import load_config, render_config
    from planner.field import grid_field

    f = grid_field(2, 2)
    cfg = render_config(load_config(None))
    rec = Recorder.open(tmp_path, {"field_id": "demo", "ugvs": "ugv1,ugv2,ugv3",
                                   "mode": "complete"},
                        [("field.geojson", "application/geo+json",
                          json.dumps(f.to_geojson()).encode()),
                         ("mission.toml", "application/toml", cfg.encode())])
    rec.write_event(TOPIC_GATEWAY_EVENTS, decode_record(encode_record(0, 5, Tick())), 5)
    rec.write_event(TOPIC_PLANNER_ROUTES, {"job": 1, "routes": '{"routes": 7}', "error": ""}, 6)
    rec.close()
    capsys.readouterr()
    rc = main(["replay", str(rec.path), "--check"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(err) == 1 and TOPIC_PLANNER_ROUTES in err[0] and "record 0" in err[0], err
    assert "routes" in err[0], err
