import contextlib
import dataclasses
import json
import math
import resource
import subprocess
import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from planner.errors import FieldError
from planner.field import grid_field, grid_geojson, load_field, parse_field
from planner.model import Box


def test_grid_is_the_corner_lattice():
    f = grid_field(4, 4)
    assert f.n_nodes == 64
    assert f.n_edges == 2 * 2 * 8 * 7          # 4-neighbour lattice, both ways
    # node 0 top-left, numbered row by row
    assert f.xy_m[0, 0] == f.xy_m[:, 0].min() and f.xy_m[0, 1] == f.xy_m[:, 1].max()
    assert np.all(np.diff(f.xy_m[:8, 0]) > 0) and np.all(f.xy_m[:8, 1] == f.xy_m[0, 1])
    assert list(f.neighbours(0)) == [1, 8]
    assert list(f.neighbours(9)) == [1, 8, 10, 17]
    lengths = sorted(set(np.round(f.length_m, 6)))
    assert lengths == [1.0, 2.0, 10.0]
    # every edge has its reverse
    assert np.all(f.src[f.reverse_edge] == f.dst) and np.all(f.dst[f.reverse_edge] == f.src)


def test_no_edge_crosses_a_box():
    from shapely.geometry import LineString, Polygon

    f = grid_field(3, 3, 10, 2, 1)
    polys = [Polygon(b.corners_m) for b in f.boxes]
    for e in range(f.n_edges):
        seg = LineString([f.xy_m[f.src[e]], f.xy_m[f.dst[e]]])
        assert not any(seg.relate_pattern(p, "T********") for p in polys)


def test_geojson_round_trip_keeps_the_graph(tmp_path):
    doc = grid_geojson(3, 4, 10, 2, 1, origin=(45.0, 7.0))
    p = tmp_path / "f.geojson"
    p.write_text(json.dumps(doc))
    f = load_field(p)
    g = grid_field(3, 4, 10, 2, 1, origin=(45.0, 7.0))
    assert f.n_nodes == g.n_nodes and f.n_edges == g.n_edges
    assert np.array_equal(f.src, g.src) and np.array_equal(f.dst, g.dst)
    assert np.allclose(f.xy_m, g.xy_m, atol=0.01)
    assert np.allclose(f.length_m, g.length_m, atol=0.01)


def _rotated(rows, cols, deg):
    g = grid_field(rows, cols)
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    boxes = []
    for b in g.boxes:
        boxes.append(Box(b.row_id, tuple((x * c - y * s, x * s + y * c) for x, y in b.corners_m)))
    return g, boxes


def test_rotated_boxes_give_the_same_graph_shape():
    from planner.field import build_graph

    g, boxes = _rotated(3, 3, 25.0)
    xy, src, dst, length, _ = build_graph(boxes, max_link_m=1.6)
    assert len(xy) == g.n_nodes and len(src) == g.n_edges
    assert sorted(np.round(length, 6)) == sorted(np.round(g.length_m, 6))


def test_irregular_layout_is_connected_and_feasible():
    from planner.field import _make_field
    from planner.geo import LocalFrame

    rng = np.random.default_rng(3)
    boxes = []
    y = 0.0
    for _r in range(4):
        x = rng.uniform(0, 2)
        for _c in range(3):
            L = rng.uniform(6, 12)
            boxes.append(Box(len(boxes), ((x, y), (x + L, y), (x + L, y - 2), (x, y - 2))))
            x += L + rng.uniform(0.8, 1.5)
        y -= 2 + rng.uniform(0.8, 1.5)
    f = _make_field(boxes, LocalFrame(45, 7), "irregular", "test", max_link_m=4.0)
    assert f.n_nodes == 48
    assert np.all(f.length_m > 0)


def _doc(features):
    return {"type": "FeatureCollection", "features": features}


def _row(coords, **props):
    return {"type": "Feature", "properties": {"kind": "row", **props},
            "geometry": {"type": "Polygon", "coordinates": [coords]}}


SQ = [[7.0, 45.0], [7.0001, 45.0], [7.0001, 44.99998], [7.0, 44.99998], [7.0, 45.0]]


@pytest.mark.parametrize("doc,where,words", [
    ([1, 2], "", "FeatureCollection"),
    (_doc([]), "features", "no 'row'"),
    (_doc([{"type": "Feature", "properties": {"kind": "tree"}, "geometry": None}]),
     "feature 0", "kind"),
    (_doc([_row([[7.0, 45.0], [7.0001, 44.99998], [7.0001, 45.0], [7.0, 44.99998],
                 [7.0, 45.0]])]), "feature 0", "self-intersecting"),
    (_doc([_row([[7.0, 45.0], [7.0, 45.0], [7.0, 45.0], [7.0, 45.0], [7.0, 45.0]])]),
     "feature 0", "degenerate"),
    (_doc([_row(SQ), _row([[float("nan"), 45.0], [7.0001, 45.0], [7.0001, 44.99998],
                           [7.0, 44.99998]])]), "feature 1 vertex 0", "finite"),
    (_doc([_row([[7.0, 95.0], [7.0001, 95.0], [7.0001, 94.99998], [7.0, 94.99998]])]),
     "feature 0 vertex 0", "out of range"),
    (_doc([_row(SQ[:3])]), "feature 0", "4 corners"),
])
def test_bad_fields_name_the_feature(doc, where, words):
    with pytest.raises(FieldError) as ei:
        parse_field(doc, "bad.geojson")
    msg = str(ei.value)
    assert msg.startswith("bad.geojson: ")
    assert where in msg and words in msg
    assert "\n" not in msg


def test_bad_field_file_cli_exit_2(tmp_path, fieldgw_cmd):
    p = tmp_path / "bad.geojson"
    p.write_text("{not json")
    r = subprocess.run(fieldgw_cmd + ["simulate", "--field", str(p), "--scenario", "none"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "bad.geojson" in lines[0] and "line 1" in lines[0]
    assert "Traceback" not in r.stderr


def test_interest_features_set_phi(tmp_path):
    doc = grid_geojson(2, 2, 10, 2, 1, origin=(45.0, 7.0))
    doc["features"].append({"type": "Feature",
                            "properties": {"kind": "interest", "weight": 2.0, "radius_m": 3.0},
                            "geometry": {"type": "Point", "coordinates": [7.0, 45.0]}})
    f = parse_field(doc, "f")
    phi = f.phi()
    assert set(np.unique(phi)) <= {0.0, 2.0}
    near = np.hypot(f.xy_m[:, 0], f.xy_m[:, 1]) <= 3.0
    assert np.array_equal(phi > 0, near)


def test_gaussian_phi_is_centred():
    f = grid_field(4, 4)
    phi = f.phi()
    assert phi.max() <= 1.0 and phi.min() > 0
    # symmetric field: phi symmetric under the 180-degree rotation of node ids
    assert np.allclose(phi, phi[::-1])


# --------------------------------------------------------------------------------------------
# RFC 7946 (issue #12): no top-level "properties", exterior rings counterclockwise


def _rfc7946_problems(doc):
    """What an independent validator (geojson-validator) and RFC 7946 section 7.1 object to."""
    import logging

    import geojson_validator

    logging.getLogger("geojson_validator").setLevel(logging.ERROR)
    with contextlib.suppress(Exception):
        geojson_validator.configure_logging(enabled=False)
    out = dict(geojson_validator.validate_structure(doc))
    res = geojson_validator.validate_geometries(
        doc, criteria_problematic=("holes", "self_intersection", "duplicate_nodes",
                                   "3d_coordinates", "outside_lat_lon_boundaries"))
    out.update({f"invalid {k}": v for k, v in res["invalid"].items()})
    out.update({f"problematic {k}": v for k, v in res["problematic"].items()})
    # section 7.1: members of Features are not allowed on a FeatureCollection
    for member in ("properties", "geometry", "coordinates"):
        if member in doc:
            out[f"FeatureCollection has a '{member}' member"] = [member]
    return out


def _full_field():
    from planner.model import Interest, MudPatch

    g = grid_field(3, 3, 10, 2, 1, origin=(45.0, 7.0))
    mud = [MudPatch(0, ((0, 0), (4, 0), (4, 3), (0, 3)), 2.0)]
    interests = [Interest(((-5.5, -3), (5.5, -3), (5.5, 3), (-5.5, 3)), 1.0),
                 Interest(((3.0, 1.0),), 2.0, 4.0)]
    f = g.with_mud(mud).with_interests(interests)
    return dataclasses.replace(f, boundary_m=((-20, -6), (-20, 6), (20, 6), (20, -6)))


def test_field_files_are_valid_rfc7946(tmp_path, fieldgw_cmd):
    out = tmp_path / "grid.geojson"
    r = subprocess.run(fieldgw_cmd + ["field", "grid", "--rows", "3", "--cols", "2", "-o",
                                      str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    cli_doc = json.loads(out.read_text())
    for doc in (cli_doc, _full_field().to_geojson(), grid_geojson(2, 2, origin=(-17.0, 180.0))):
        assert _rfc7946_problems(doc) == {}
        assert doc["fieldgw"]["origin"] == [pytest.approx(v) for v in doc["fieldgw"]["origin"]]
    # ... and the validator does catch what was written before
    old = json.loads(out.read_text())
    old["properties"] = old.pop("fieldgw")
    for ft in old["features"]:
        ft["geometry"]["coordinates"][0].reverse()
    probs = _rfc7946_problems(old)
    assert "FeatureCollection has a 'properties' member" in probs
    assert "invalid exterior_not_ccw" in probs


def test_full_field_round_trips_through_geojson():
    f = _full_field()
    g = parse_field(f.to_geojson(), "full")
    assert np.array_equal(g.src, f.src) and np.allclose(g.xy_m, f.xy_m, atol=1e-3)
    assert len(g.mud) == 1 and len(g.interests) == 2 and len(g.boundary_m) == 4
    assert np.array_equal(g.phi(), f.phi())


def test_old_files_with_a_properties_origin_still_load():
    doc = grid_geojson(2, 2, origin=(45.0, 7.0))
    doc["properties"] = {"origin": [45.0001, 7.0001]}
    del doc["fieldgw"]
    f = parse_field(doc, "old")
    assert (f.frame.lat0_deg, f.frame.lon0_deg) == (45.0001, 7.0001)


# --------------------------------------------------------------------------------------------
# unbounded inputs (issue #12): refused with one line before the memory goes


def _one_line_exit_2(r):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr
    return lines[0]


def test_million_feature_file_is_refused_before_parsing(tmp_path, fieldgw_cmd):
    from planner.field import MAX_FEATURES

    p = tmp_path / "million.geojson"
    feat = b'{"type":"Feature","properties":{"kind":"row"},"geometry":null}'
    n = 1_000_000
    with p.open("wb") as fh:
        fh.write(b'{"type":"FeatureCollection","features":[')
        fh.write(b",".join([feat] * n))
        fh.write(b"]}")
    assert p.stat().st_size < 128 * 1024 * 1024      # under the size limit: the count refuses
    t0 = time.monotonic()
    r = subprocess.run(fieldgw_cmd + ["field", "check", str(p)], capture_output=True,
                       text=True, timeout=120)
    elapsed = time.monotonic() - t0
    rss_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss    # the largest child's
    line = _one_line_exit_2(r)
    assert f"{n} features" in line and str(MAX_FEATURES) in line and str(p) in line
    assert elapsed < 30
    assert rss_kb < 600_000, rss_kb          # KB: well under the 3.5 GB of the issue


def test_huge_file_is_refused_by_size(tmp_path):
    from planner.field import MAX_FIELD_FILE_BYTES

    p = tmp_path / "huge.geojson"
    with p.open("wb") as fh:              # sparse: no disk used
        fh.truncate(MAX_FIELD_FILE_BYTES + 1)
    with pytest.raises(FieldError, match="MiB a field file may have"):
        load_field(p)


def test_too_many_coordinates_and_deep_nesting_are_refused(tmp_path):
    p = tmp_path / "verts.geojson"
    ring = [[7.0 + 1e-6 * i, 45.0] for i in range(20_000)]
    p.write_text(json.dumps(_doc([_row(SQ), {"type": "Feature",
                                             "properties": {"kind": "boundary"},
                                             "geometry": {"type": "Polygon",
                                                          "coordinates": [ring]}}])))
    with pytest.raises(FieldError, match="feature 1: 20000 vertices"):
        load_field(p)
    p.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(FieldError, match="JSON arrays|nested too deeply"):
        load_field(p)
    p.write_text('{"type": "FeatureCollection", "features": ' + "[" * 100_000
                 + "]" * 100_000 + "}")
    with pytest.raises(FieldError, match="nested too deeply"):
        load_field(p)


def test_huge_grid_is_refused_before_allocating(fieldgw_cmd):
    t0 = time.monotonic()
    r = subprocess.run(fieldgw_cmd + ["field", "grid", "--rows", "100000", "--cols", "100000"],
                       capture_output=True, text=True, timeout=60)
    line = _one_line_exit_2(r)
    assert "10000000000 boxes" in line and "100000" in line
    assert time.monotonic() - t0 < 30
    with pytest.raises(FieldError, match="boxes is more than"):
        grid_field(317, 317)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 300), st.floats(0.3, 8.0), st.sampled_from([0.05, 1.0, 20.0]),
       st.integers(0, 2**32 - 1))
# found by the random profile: lattice points radius_m apart rounded into cells two apart
@example(59, 7.494214835485576, 20.0, 2250126)
def test_near_points_are_the_k_d_tree_s(n, radius_m, spread, seed):
    """build_graph's neighbour search in numpy gives the points scipy's k-d tree gives, in
    the same order, on clustered, spread and lattice points (a lattice puts points exactly
    on the radius and on the grid cells' edges)."""
    from scipy.spatial import cKDTree

    from planner.field import near_points

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-30, 30, (n, 2)) * spread
    if seed % 3 == 0:
        xy = np.round(xy / radius_m) * radius_m        # points radius_m apart exactly
    want = cKDTree(xy).query_ball_point(xy, radius_m, return_sorted=True)
    got = near_points(xy, radius_m)
    assert len(got) == n
    for i in range(n):
        d = np.hypot(*(xy[got[i]] - xy[i]).T)
        extra = set(got[i].tolist()) - set(want[i])
        assert set(want[i]) <= set(got[i].tolist()), i
        assert all(d[list(got[i]).index(j)] <= radius_m * (1 + 1e-6) for j in extra), i
        assert list(got[i]) == sorted(got[i].tolist())


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 200), st.floats(0.0, 3.0), st.booleans(), st.integers(0, 2**32 - 1))
def test_n_groups_is_scipy_s_strong_components(n, edges_per_node, one_way, seed):
    """The field check's group count in numpy equals scipy's strongly connected components,
    on graphs with every edge both ways (the numpy path) and with one-way edges (scipy's)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    from planner.field import n_groups

    rng = np.random.default_rng(seed)
    m = int(n * edges_per_node)
    a, b = rng.integers(0, n, m), rng.integers(0, n, m)
    src, dst = (a, b) if one_way else (np.r_[a, b], np.r_[b, a])
    g = csr_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    want = connected_components(g, directed=True, connection="strong")[0]
    assert n_groups(n, src, dst) == want
