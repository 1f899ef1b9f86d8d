"""The live survey's pure part: FIELD_SURVEY_STATUS and merging noisy row detections."""

import json
import math
import os

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Polygon

from adapters.events import RowBox, SurveyStatus
from adapters.mavlink_codec import MavlinkDecoder, MavlinkEncoder
from planner.errors import FieldError, InputError
from planner.field import grid_field, grid_geojson, load_field
from planner.survey import MergeParams, RowMerger, carry_nodes


def _file_field(tmp_path, rows=3, cols=4):
    p = tmp_path / "f.geojson"
    p.write_text(json.dumps(grid_geojson(rows, cols, 10, 2, 1, origin=(45.0, 7.0))))
    return load_field(p)


def _over_the_wire(f, boxes, enc=None):
    """Row boxes sent as FIELD_ROW_BOX and decoded back, as the gateway gets them."""
    enc = enc or MavlinkEncoder(sysid=1)
    dec = MavlinkDecoder(f.frame, uav_sysid=1)
    out = []
    for rid, corners_m, conf in boxes:
        deg = [tuple(float(v) for v in f.frame.to_geodetic(x, y)) for x, y in corners_m]
        out += [e for e in dec.receive_datagram(enc.row_box(rid, deg, conf), 1)
                if isinstance(e, RowBox)]
    return out


def _assert_valid_graph(f):
    polys = [Polygon(b.corners_m) for b in f.boxes]
    assert f.n_nodes == 4 * len(f.boxes)
    for i, a in enumerate(polys):
        assert a.is_valid and a.area > 0
        for b in polys[i + 1:]:
            assert a.intersection(b).area <= 1e-6
    assert np.all(f.src[f.reverse_edge] == f.dst) and np.all(f.dst[f.reverse_edge] == f.src)
    assert np.all(f.length_m > 1e-6)
    tree = shapely.STRtree(polys)
    for e in range(f.n_edges):
        seg = LineString([f.xy_m[f.src[e]], f.xy_m[f.dst[e]]])
        assert not any(seg.relate_pattern(polys[int(j)], "T********") for j in tree.query(seg))


# ----------------------------------------------------------------------- FIELD_SURVEY_STATUS

def test_survey_status_round_trip():
    enc = MavlinkEncoder(sysid=7)
    dec = MavlinkDecoder(grid_field(1, 1).frame, uav_sysid=7)
    evs = dec.receive_datagram(enc.survey_status(4, 0, 123_456, True), 99)
    assert evs[-1] == SurveyStatus(4, 0, 123_456, True, 99)
    frame = enc.pack(enc.dialect.MAVLink_field_survey_status_message(4, 10, 3, 2))
    assert not [e for e in dec.receive_datagram(frame, 100) if isinstance(e, SurveyStatus)]
    assert dec.rejected["out_of_range"] == 1
    assert enc.dialect.MAVLINK_MSG_ID_FIELD_SURVEY_STATUS == 52503


# ----------------------------------------------------------------------- merging

def test_perfect_detections_give_the_field_files_graph(tmp_path):
    f = _file_field(tmp_path)
    m = RowMerger()
    for ev in _over_the_wire(f, [(b.row_id, b.corners_m, 0.9) for b in f.boxes]):
        assert m.add(ev) == "new"
    g = m.field(f.frame)
    assert g.n_nodes == f.n_nodes and g.n_edges == f.n_edges
    assert np.array_equal(g.src, f.src) and np.array_equal(g.dst, f.dst)
    assert np.allclose(g.xy_m, f.xy_m, atol=0.02)           # degE7 on the wire: ~1 cm
    assert np.allclose(g.length_m, f.length_m, atol=0.03)


def test_duplicates_and_jitter_give_the_same_nodes(tmp_path):
    f = _file_field(tmp_path)
    rng = np.random.default_rng(1)
    dets = []
    for rep in range(4):
        for b in f.boxes:
            c = np.array(b.corners_m) + rng.normal(0, 0.1, (4, 2))
            c = np.roll(c, rng.integers(4), axis=0)           # any corner first
            if rng.random() < 0.5:
                c = c[::-1]                                   # either winding
            # pass 2 and 3 number the rows afresh: merged by IoU, not by id
            rid = b.row_id if rep % 2 == 0 else 1000 * rep + b.row_id
            dets.append((rid, c, float(rng.uniform(0.5, 1.0))))
    m = RowMerger()
    for ev in _over_the_wire(f, dets):
        m.add(ev)
    assert m.counts["new"] == len(f.boxes) and m.counts["merged"] == 3 * len(f.boxes)
    g = m.field(f.frame)
    assert g.n_nodes == f.n_nodes and np.array_equal(g.src, f.src)
    assert np.abs(g.xy_m - f.xy_m).max() < 0.2          # mean of 4 jittered corners


def test_corners_are_averaged_by_confidence_and_position():
    m = RowMerger()
    a = [(0, 0), (10, 0), (10, 2), (0, 2)]
    b = [(10.4, 2.0), (0.4, 2.0), (0.4, 0.0), (10.4, 0.0)]     # clockwise, shifted 0.4 m east
    m.add_box(1, a, 1.0)
    assert m.add_box(2, b, 0.6) == "merged"                   # IoU 0.92 with another id
    f = m.field(grid_field(1, 1).frame)
    xs = sorted({round(float(x), 6) for x in f.xy_m[:, 0]})
    assert xs == [0.15, 10.15]                                # 0.4 * 0.6 / 1.6 = 0.15
    assert sorted({round(float(y), 6) for y in f.xy_m[:, 1]}) == [0.0, 2.0]


def test_low_confidence_and_invalid_boxes_are_counted_and_ignored():
    m = RowMerger(MergeParams(min_confidence=0.5))
    sq = [(0, 0), (10, 0), (10, 2), (0, 2)]
    assert m.add_box(1, sq, 0.49) == "low_confidence"
    assert m.add_box(1, [(0, 0), (10, 2), (10, 0), (0, 2)], 0.9) == "invalid"   # bow tie
    assert m.add_box(1, [(0, 0), (0, 0), (0, 0), (0, 0)], 0.9) == "invalid"
    assert m.add_box(1, [(0, 0), (5000, 0), (5000, 2), (0, 2)], 0.9) == "invalid"
    assert m.add_box(1, [(0, 0), (math.nan, 0), (1, 2), (0, 2)], 0.9) == "invalid"
    assert m.add_box(1, sq[:3], 0.9) == "invalid"
    assert m.add_box(1, sq, 0.5) == "new"
    assert m.counts == {"low_confidence": 1, "invalid": 5, "new": 1}
    with pytest.raises(FieldError, match="no row box"):
        RowMerger().field(grid_field(1, 1).frame)
    with pytest.raises(InputError):
        MergeParams(merge_iou=1.5)


def test_same_id_elsewhere_is_merged_by_position():
    m = RowMerger()
    m.add_box(5, [(0, 0), (10, 0), (10, 2), (0, 2)], 0.9)
    assert m.add_box(5, [(0, 3), (10, 3), (10, 5), (0, 5)], 0.9) == "new"   # a reused id
    assert m.counts["id_reused"] == 1 and m.n_rows == 2
    assert m.add_box(5, [(0, 0.5), (10, 0.5), (10, 2.5), (0, 2.5)], 0.9) == "merged"


def test_overlapping_rows_are_resolved_into_a_valid_graph():
    g = grid_field(2, 3, 10, 2, 1)
    m = RowMerger()
    for b in g.boxes:
        m.add_box(b.row_id, b.corners_m, 0.9)
    # a false box across two rows, above the threshold, not matching either (IoU < 0.5)
    xs = g.xy_m[:, 0]
    m.add_box(99, [(xs.min() + 2, -1.5), (xs.min() + 8, -1.5), (xs.min() + 8, 1.5),
                   (xs.min() + 2, 1.5)], 0.7)
    # a partial detection of a row: half of it (IoU 0.5, not above): clipped or dropped
    b0 = np.array(g.boxes[1].corners_m)
    half = b0.copy()
    half[:, 0] = np.minimum(half[:, 0], b0[:, 0].min() + 5)
    m.add_box(98, half, 0.6)
    # a confident false box far away: no edge reaches it
    m.add_box(97, [(500, 500), (510, 500), (510, 502), (500, 502)], 0.95)
    f = m.field(g.frame)
    _assert_valid_graph(f)
    bc = m.build_counts
    assert bc["clipped"] + bc["dropped_overlap"] == 2 and bc["isolated"] == 1
    assert len(f.boxes) == 6 and np.array_equal(f.src, g.src)


def test_a_heavier_row_wins_over_an_earlier_lighter_one():
    m = RowMerger()
    false = [(0, 0), (10, 0), (10, 2), (0, 2)]
    real = [(0, 1.2), (10, 1.2), (10, 3.2), (0, 3.2)]            # IoU 0.25 with the false one
    m.add_box(1, false, 0.6)
    for _ in range(3):
        m.add_box(2, real, 0.9)
    boxes = m.resolved_boxes()
    assert any(np.allclose(sorted(b.corners_m), sorted(real)) for b in boxes)
    assert m.build_counts["dropped_overlap"] + m.build_counts["clipped"] == 1


def test_second_pass_keeps_visited_nodes_visited(tmp_path):
    f = _file_field(tmp_path, 3, 3)
    # a missed column leaves a 12 m gap no edge spans: only the heavier side is a field
    m = RowMerger()
    for b in f.boxes:
        if b.row_id not in {1, 4, 7}:
            m.add_box(b.row_id, b.corners_m, 0.9 if b.row_id % 3 == 0 else 0.8)
    assert m.field(f.frame).n_nodes == 12 and m.build_counts["isolated"] == 3
    missed = {3, 4, 5}                         # the middle row, seen on the second pass
    m = RowMerger()
    for b in f.boxes:
        if b.row_id not in missed:
            m.add_box(b.row_id, b.corners_m, 0.9)
    first = m.field(f.frame)
    assert first.n_nodes == 24
    visited = np.zeros(first.n_nodes, dtype=bool)
    visited[[0, 5, 11, 23]] = True
    rv = m.rows_version
    for b in f.boxes:
        if b.row_id in missed:
            m.add_box(b.row_id + 100, b.corners_m, 0.8)
    assert m.rows_version == rv + 3
    second = m.field(f.frame)
    assert second.n_nodes == f.n_nodes and np.array_equal(second.src, f.src)
    mapping, lost = carry_nodes(first.xy_m, second.xy_m, np.nonzero(visited)[0])
    assert not lost and len(mapping) == 4
    for old, new in mapping.items():
        assert np.allclose(first.xy_m[old], second.xy_m[new], atol=1e-6)
    # node numbers changed (that is why positions are used)
    assert any(old != new for old, new in mapping.items())


def test_carry_nodes_loses_nodes_whose_row_went():
    old = np.array([[0.0, 0.0], [10.0, 0.0], [50.0, 50.0]])
    new = np.array([[0.05, 0.0], [10.0, 0.1]])
    mapping, lost = carry_nodes(old, new, [0, 1, 2], max_move_m=0.5)
    assert mapping == {0: 0, 1: 1} and lost == [2]


def test_seeded_field_is_refined_by_detections(tmp_path):
    f = _file_field(tmp_path, 2, 2)
    m = RowMerger()
    m.seed(f)
    shifted = [(b.row_id, np.array(b.corners_m) + (0.3, 0.0), 1.0) for b in f.boxes]
    for rid, c, conf in shifted:
        assert m.add_box(rid, c, conf) == "merged"
    g = m.field(f.frame, f.mud, f.interests)
    assert np.allclose(g.xy_m[:, 0], f.xy_m[:, 0] + 0.15, atol=1e-6)    # half way: weight 1 + 1


def test_the_row_cap_is_counted():
    m = RowMerger(MergeParams(max_rows=2))
    for i in range(4):
        m.add_box(i, [(0, 3 * i), (10, 3 * i), (10, 3 * i + 2), (0, 3 * i + 2)], 0.9)
    assert m.n_rows == 2 and m.counts["cap"] == 2


# ----------------------------------------------------------------------- property test

@st.composite
def _survey(draw):
    rows = draw(st.integers(1, 4))
    cols = draw(st.integers(1, 3))
    jitter = draw(st.floats(0.0, 0.25))
    seed = draw(st.integers(0, 2**31 - 1))
    dup = draw(st.floats(0.0, 1.0))
    n_false = draw(st.integers(0, 8))
    false_conf = draw(st.floats(0.0, 1.0))
    miss = draw(st.floats(0.0, 0.5))
    return rows, cols, jitter, seed, dup, n_false, false_conf, miss


@given(_survey())
@settings(max_examples=int(os.environ.get("SURVEY_EXAMPLES", "60")), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
def test_merged_field_is_always_a_valid_graph(case):
    rows, cols, jitter, seed, dup, n_false, false_conf, miss = case
    g = grid_field(rows, cols, 10, 2, 1)
    rng = np.random.default_rng(seed)
    lo, hi = g.xy_m.min(axis=0) - 5, g.xy_m.max(axis=0) + 5
    dets = []
    for b in g.boxes:
        if rng.random() < miss:
            continue
        for _ in range(1 + int(rng.random() < dup) + int(rng.random() < dup / 2)):
            c = np.roll(np.array(b.corners_m) + rng.normal(0, jitter, (4, 2)), rng.integers(4),
                        axis=0)
            rid = b.row_id if rng.random() < 0.5 else int(rng.integers(1000, 2000))
            dets.append((rid, c, float(rng.uniform(0.5, 1.0))))
    for _ in range(n_false):
        cx, cy = rng.uniform(lo, hi)
        L, W, a = rng.uniform(0.5, 15), rng.uniform(0.3, 4), rng.uniform(0, math.pi)
        u, v = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
        c = np.array([(cx, cy)] * 4) + np.array([u * L / 2 + v * W / 2, -u * L / 2 + v * W / 2,
                                                 -u * L / 2 - v * W / 2, u * L / 2 - v * W / 2])
        dets.append((int(rng.integers(0, 3000)), c, false_conf))
    order = rng.permutation(len(dets))
    m = RowMerger()
    for i in order:
        m.add_box(*dets[i])
    if m.n_rows == 0:
        with pytest.raises(FieldError):
            m.field(g.frame)
        return
    f = m.field(g.frame)
    _assert_valid_graph(f)
    if n_false == 0 or false_conf < 0.5:
        # only true rows (jittered within the merge threshold): one box per row seen
        seen = {tuple(np.round(np.mean(b.corners_m, axis=0)))
                for b in g.boxes}
        assert len(f.boxes) <= len(seen)
