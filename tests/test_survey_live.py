"""The live survey end to end without the gateway process: the mock UAV's survey (its pure
schedule, and the real process over UDP) decoded by the gateway's decoder and collected by
the survey phase, on fake time."""

import socket
import time

import numpy as np
import pytest

from adapters.events import RowBox, SurveyStatus
from adapters.mavlink_codec import MavlinkDecoder
from gateway.core.survey import SurveyPhase, build_field
from planner.field import grid_field
from planner.geo import LocalFrame
from planner.scenario import load_scenario, resolve
from planner.survey import MergeParams, carry_nodes
from sitl_mocks.uav import MockUav, MockUavConfig, survey_schedule
from tests.procs import start, stop


def _truth(rows=4, cols=4):
    return grid_field(rows, cols, 10, 2, 1, origin=(45.0, 7.0))


def _events(truth, cfg):
    """(t_ns, event) of the mock's survey as the gateway's decoder yields them."""
    uav = MockUav(truth, resolve(load_scenario("none"), truth), cfg)
    dec = MavlinkDecoder(LocalFrame(0.0, 0.0), uav_sysid=cfg.sysid)   # frame unused: no field
    out = []
    for it in survey_schedule(truth, cfg):
        t_ns = int(it.wall_s * 1e9)
        out += [(t_ns, e) for e in dec.receive_datagram(uav._survey_frame(it), t_ns)
                if isinstance(e, RowBox | SurveyStatus)]
    return out


def _in_frame(truth, f):
    """The truth's nodes in f's frame (the phase anchors its own)."""
    lat, lon = truth.frame.to_geodetic(truth.xy_m[:, 0], truth.xy_m[:, 1])
    x, y = f.frame.to_enu(lat, lon)
    return np.c_[x, y]


def _same_graph(truth, f, tol_m, same_numbers=False):
    """The same graph: nodes within tol_m of the truth's and the same edges between them
    (jittered corners may be numbered in another order: the numbering goes by position)."""
    assert f.n_nodes == truth.n_nodes and f.n_edges == truth.n_edges
    mapping, lost = carry_nodes(_in_frame(truth, f), f.xy_m, range(truth.n_nodes), tol_m)
    assert not lost and len(set(mapping.values())) == truth.n_nodes
    e_truth = {(mapping[int(a)], mapping[int(b)]) for a, b in zip(truth.src, truth.dst,
                                                                  strict=True)}
    assert e_truth == {(int(a), int(b)) for a, b in zip(f.src, f.dst, strict=True)}
    if same_numbers:
        assert all(k == v for k, v in mapping.items())


def test_perfect_survey_gives_the_fields_graph():
    truth = _truth()
    cfg = MockUavConfig(survey=True, survey_jitter_m=0.0, survey_miss=0.0, survey_dup=0.5,
                        survey_false=0.5, seed=4)
    ph = SurveyPhase(MergeParams(), rows_wait_s=30)
    started = None
    for t_ns, ev in _events(truth, cfg):
        (ph.on_row if isinstance(ev, RowBox) else ph.on_status)(ev, t_ns)
        started = started or ph.poll(t_ns)
    assert started is not None and started.reason == "done" and started.version == 1
    _same_graph(truth, started.field, 0.02, same_numbers=True)
    assert ph.merger.counts["low_confidence"] > 0 and ph.merger.counts["merged"] > 0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_noisy_survey_with_a_second_pass(seed):
    truth = _truth()
    cfg = MockUavConfig(survey=True, survey_jitter_m=0.1, survey_miss=0.25, survey_dup=0.4,
                        survey_false=0.3, seed=seed)
    sched = survey_schedule(truth, cfg)
    missed = {it.true_row for it in sched if it.kind == "row" and it.survey_id == 2}
    assert missed, "the seeds are chosen so that pass 1 misses rows"
    ph = SurveyPhase(MergeParams(), rows_wait_s=30)
    first = None
    visited_xy = None
    final = None
    for t_ns, ev in _events(truth, cfg):
        if isinstance(ev, RowBox):
            ph.on_row(ev, t_ns)
        else:
            ph.on_status(ev, t_ns)
        if first is None:
            first = ph.poll(t_ns)
            if first is not None:
                assert not ph.rebuild_due()
                f1 = first.field
                assert f1.n_nodes <= 4 * (16 - len(missed))
                visited = np.arange(0, f1.n_nodes, 3)
                visited_xy = f1.xy_m[visited]
        elif ph.rebuild_due():
            final = build_field(*ph.snapshot(), "more rows")
    assert first is not None and first.reason == "done"
    assert final is not None and final.version >= 2
    _same_graph(truth, final.field, 0.5)          # sigma 0.1 m per coordinate, some seen once
    mapping, lost = carry_nodes(visited_xy, final.field.xy_m, range(len(visited_xy)), 1.0)
    assert not lost                                  # every visited node is still there
    assert np.abs(final.field.xy_m[list(mapping.values())] - visited_xy).max() < 0.3


def test_quiet_survey_starts_after_rows_wait_s():
    truth = _truth(2, 2)
    cfg = MockUavConfig(survey=True, survey_miss=0.0, seed=1)
    ph = SurveyPhase(MergeParams(), rows_wait_s=5.0)
    last = 0
    for t_ns, ev in _events(truth, cfg):
        if isinstance(ev, RowBox):                 # the UAV's status messages are lost
            ph.on_row(ev, t_ns)
            last = t_ns
            assert ph.poll(t_ns) is None
    assert ph.poll(last + int(4.9e9)) is None and not ph.started
    sf = ph.poll(last + int(5.0e9))
    assert sf is not None and sf.reason == "quiet" and sf.field.n_nodes == 16


def test_no_rows_means_no_start():
    ph = SurveyPhase(rows_wait_s=1.0)
    ph.on_status(SurveyStatus(1, 0, 0, True, 0), 0)
    assert ph.poll(10**12) is None and not ph.started


def test_rows_refine_a_field_file():
    base = _truth(2, 2)
    cfg = MockUavConfig(survey=True, survey_jitter_m=0.05, survey_miss=0.0, seed=5)
    ph = SurveyPhase(rows_wait_s=30.0, base=base)
    sf = None
    for t_ns, ev in _events(base, cfg):
        (ph.on_row if isinstance(ev, RowBox) else ph.on_status)(ev, t_ns)
        sf = sf or ph.poll(t_ns)
    assert sf is not None and sf.field.frame == base.frame
    assert sf.field.n_nodes == base.n_nodes and np.array_equal(sf.field.src, base.src)
    assert '"fieldgw"' in sf.geojson and '"survey"' in sf.geojson


def test_mock_uav_process_surveys_over_udp(fieldgw_cmd):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    port = rx.getsockname()[1]
    p = start(fieldgw_cmd + ["mock", "uav", "--mavlink", f"udpout:127.0.0.1:{port}",
                             "--grid", "3x3", "--survey", "--survey-jitter-m", "0.05",
                             "--survey-miss", "0", "--survey-false", "0.3", "--seed", "2",
                             "--duration", "20"], "READY uav", timeout=30)
    try:
        dec = MavlinkDecoder(LocalFrame(0.0, 0.0), uav_sysid=1)
        ph = SurveyPhase(rows_wait_s=30.0)
        sf = None
        end = time.monotonic() + 20
        while sf is None and time.monotonic() < end:
            try:
                data = rx.recv(4096)
            except TimeoutError:
                continue
            t_ns = time.monotonic_ns()
            for ev in dec.receive_datagram(data, t_ns):
                if isinstance(ev, RowBox):
                    ph.on_row(ev, t_ns)
                elif isinstance(ev, SurveyStatus):
                    ph.on_status(ev, t_ns)
            sf = ph.poll(time.monotonic_ns())
        assert sf is not None and sf.reason == "done"
        truth = grid_field(3, 3)
        _same_graph(truth, sf.field, 0.3)           # sigma 0.05 m per coordinate
        assert ph.status()["surveys"]["1"]["done"]
    finally:
        stop(p)
        rx.close()


def test_carry_state_onto_a_rebuilt_field():
    from gateway.core.survey import carry_state
    from planner.survey import RowMerger

    truth = _truth(3, 3)
    m = RowMerger()
    for b in truth.boxes:
        if b.row_id not in (3, 4, 5):
            m.add_box(b.row_id, b.corners_m, 0.9)
    old = m.field(truth.frame)
    for b in truth.boxes[3:6]:
        m.add_box(b.row_id, b.corners_m, 0.9)
    new = m.field(truth.frame)
    visited = np.zeros(old.n_nodes, dtype=bool)
    visited[[0, 7, 12, 23]] = True
    far = RowMerger()
    far.add_box(0, truth.boxes[8].corners_m, 0.9)
    cs = carry_state(old, new, visited, {"a": 12, "b": None, "c": 23})
    assert cs.visited.sum() == 4 and not cs.lost_visited and not cs.relocated
    for v in (0, 7, 12, 23):
        assert cs.visited[new.nearest_node(*old.xy_m[v])]
    assert np.allclose(new.xy_m[cs.nodes["a"]], old.xy_m[12]) and cs.nodes["b"] is None
    # a field that lost the UGV's row: it is relocated to the nearest node
    small = far.field(truth.frame)
    cs2 = carry_state(old, small, visited, {"a": 0})
    assert cs2.relocated == ["a"] and cs2.nodes["a"] == small.nearest_node(*old.xy_m[0])
    assert len(cs2.lost_visited) >= 3


def test_surveyed_field_is_anchored_at_its_centre():
    truth = _truth(3, 3)            # a grid is centred on its origin
    cfg = MockUavConfig(survey=True, survey_jitter_m=0.0, survey_miss=0.0, seed=2)
    ph = SurveyPhase(rows_wait_s=30)
    sf = None
    for t_ns, ev in _events(truth, cfg):
        (ph.on_row if isinstance(ev, RowBox) else ph.on_status)(ev, t_ns)
        sf = sf or ph.poll(t_ns)
    assert sf is not None
    x, y = sf.field.frame.to_enu(truth.frame.lat0_deg, truth.frame.lon0_deg)
    assert float(np.hypot(x, y)) < 0.02
    assert np.abs(np.sort(sf.field.xy_m, axis=0) - np.sort(truth.xy_m, axis=0)).max() < 0.02


def test_rows_far_from_the_field_are_ignored():
    truth = _truth(2, 2)
    cfg = MockUavConfig(survey=True, survey_miss=0.0, survey_false=0.0, seed=3)
    ph = SurveyPhase(rows_wait_s=30)
    evs = _events(truth, cfg)
    far = RowBox(0, 999, tuple((lat + 0.5, lon) for lat, lon in evs[0][1].corners_deg),
                 evs[0][1].corners_m, 1.0)
    for t_ns, ev in evs:
        if isinstance(ev, RowBox):
            ph.on_row(ev, t_ns)
            assert ph.on_row(far, t_ns) == "too_far"        # 55 km north
    assert ph.status()["too_far"] > 0 and ph.merger.n_rows == 4


def test_rows_seen_again_do_not_hold_the_start_off():
    truth = _truth(2, 2)
    ph = SurveyPhase(rows_wait_s=5.0)
    rows = [ev for _t, ev in _events(truth, MockUavConfig(survey=True, survey_miss=0.0,
                                                           survey_false=0.0, seed=1))
            if isinstance(ev, RowBox)]
    for ev in rows:
        ph.on_row(ev, 0)
    t = 0
    while t + int(0.5e9) < int(5e9):       # the UAV hovers and re-reports its rows, no "done"
        t += int(0.5e9)
        assert ph.on_row(rows[t // int(0.5e9) % len(rows)], t) == "merged"
        assert ph.poll(t) is None
    sf = ph.poll(int(5e9))
    assert sf is not None and sf.reason == "quiet"
