"""Restarting a mission from its recording (``fieldgw run --resume``): what counts as covered."""

from __future__ import annotations


def test_resume_does_not_count_a_node_a_ugv_was_only_driving_to(tmp_path) -> None:
    """A step counts a UGV's target as visited (so that no one else heads there). A gateway
    killed while ugv1 drove to node 44 must not resume with 44 covered: CI run of
    2026-12-13 ended "100 % covered" with node 44 never reached."""
    from adapters.mcap_record import Recorder
    from gateway.recordings.resume import resume_state

    rec = Recorder.open(tmp_path, {"mission": {"field_id": "demo"}}, start_t_ns=10**18)
    state = b'{"t_ns": 1, "lat": 0, "lon": 0, "heading_deg": 0, "speed_mps": 0, "node": 36,' \
            b' "status": "idle"}'
    rec.write_zenoh("in", "fieldgw/demo/ugv/ugv1/state", state, 10**18 + 1)
    step = {"step": 1, "inputs": {"obstacles": [], "mud": [], "positions": [44, 24, 56],
                                  "active": [True, True, True], "visited": [0, 24, 36, 44, 56],
                                  "goals": [None, None, None],
                                  "crossing": [[36, 44], None, None], "plan": [1]}}
    rec.write_event("/planner/step", step, 10**18 + 2)
    rec.close()
    got = resume_state(rec.path, ["ugv1", "ugv2", "ugv3"])
    assert 44 not in got["visited"]
    assert {0, 24, 36, 56} <= set(got["visited"])
    assert got["positions"]["ugv1"] == 36
