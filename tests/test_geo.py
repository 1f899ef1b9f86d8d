"""The field's frame across the 180th meridian and near the poles (issue #12).

The same pair of 10 x 2 m boxes, put on the globe at different places, must measure the
same in the field's ENU frame, and a GeoJSON round trip must keep the boxes where they were
with longitudes in [-180, 180].
"""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.field import grid_field, load_field, parse_field
from planner.geo import LocalFrame, mean_origin, wrap_lon

# (lat, lon) anchors: ordinary, astride 180 from either side, near both poles, on a pole
PLACES = [(38.5, -121.76), (10.0, 170.0), (-17.0, 180.0), (-17.0, -180.0),
          (65.0, 179.99995), (89.999, 0.0), (89.9999, 180.0), (-89.9995, 45.0)]


def _pair_doc(lat0: float, lon0: float) -> dict:
    """Two 10x2 m boxes 1 m apart, centred at (lat0, lon0), as GeoJSON with no origin."""
    g = grid_field(1, 2, 10, 2, 1, origin=(lat0, lon0))
    doc = g.to_geojson()
    del doc["fieldgw"]          # the loader must find the centre itself
    return doc


def _drive_m(f) -> float:
    return float(f.length_m.sum()) / 2


def test_plain_mean_bug_is_gone():
    # the issue: 17.1 m astride 180 against 48.0 m at lon 170 (box sides; plus 2 x 1 m links)
    ref = parse_field(_pair_doc(10.0, 170.0), "ref")
    assert _drive_m(ref) == pytest.approx(50.0, abs=1e-3)
    f = parse_field(_pair_doc(10.0, 180.0), "astride")
    assert abs(f.frame.lon0_deg) == pytest.approx(180.0, abs=1e-6)
    assert _drive_m(f) == pytest.approx(_drive_m(ref), abs=1e-3)


@pytest.mark.parametrize("lat0,lon0", PLACES)
def test_distances_are_the_same_everywhere(lat0, lon0):
    ref = parse_field(_pair_doc(38.5, -121.76), "ref")
    f = parse_field(_pair_doc(lat0, lon0), "here")
    assert f.n_nodes == ref.n_nodes and np.array_equal(f.src, ref.src)
    assert np.allclose(np.sort(f.length_m), np.sort(ref.length_m), atol=1e-3)
    # the frame's origin is the field's centre: nodes symmetric about it to the millimetre
    assert np.allclose(f.xy_m.mean(axis=0), 0.0, atol=1e-3)


@pytest.mark.parametrize("lat0,lon0", PLACES)
def test_round_trip_keeps_the_boxes_in_place(lat0, lon0, tmp_path):
    g = grid_field(2, 3, 10, 2, 1, origin=(lat0, lon0))
    doc = g.to_geojson()
    lons = [c[0] for ft in doc["features"] for c in ft["geometry"]["coordinates"][0]]
    assert all(-180.0 <= x <= 180.0 for x in lons)
    p = tmp_path / "f.geojson"
    p.write_text(json.dumps(doc))
    f = load_field(p)
    assert np.array_equal(f.src, g.src) and np.array_equal(f.dst, g.dst)
    assert np.allclose(f.xy_m, g.xy_m, atol=1e-3)
    # same place on the globe: every node's lat/lon agrees (in metres, through g's frame)
    lat, lon = f.frame.to_geodetic(f.xy_m[:, 0], f.xy_m[:, 1])
    x, y = g.frame.to_enu(lat, lon)
    assert np.allclose(np.c_[x, y], g.xy_m, atol=1e-3)
    # and without the origin member, the centre found is within a millimetre of the true one
    del doc["fieldgw"]
    h = parse_field(doc, "no-origin")
    assert np.allclose(np.sort(h.length_m), np.sort(g.length_m), atol=1e-3)
    hx, hy = g.frame.to_enu(h.frame.lat0_deg, h.frame.lon0_deg)
    assert float(np.hypot(hx, hy)) < 1e-3


def test_straddling_box_is_not_put_at_lon_0():
    doc = _pair_doc(0.0, 180.0)
    f = parse_field(doc, "astride")
    out = f.to_geojson()
    for ft in out["features"]:
        for lon, _lat in ft["geometry"]["coordinates"][0]:
            assert abs(abs(lon) - 180.0) < 1e-3


def test_mean_origin_of_ordinary_points_is_the_mean():
    lat = np.array([45.0, 45.001, 45.002])
    lon = np.array([7.0, 7.001, 7.002])
    la, lo = mean_origin(lat, lon)
    assert la == pytest.approx(45.001, abs=1e-6) and lo == pytest.approx(7.001, abs=1e-6)


def test_mean_origin_on_the_pole():
    la, _lo = mean_origin([89.9999] * 4, [0.0, 90.0, 180.0, -90.0])
    assert la == 90.0
    with pytest.raises(ValueError):
        mean_origin([], [])


@given(st.floats(-180, 180), st.floats(-1000, 1000), st.floats(-1000, 1000))
@settings(max_examples=200, deadline=None)
def test_enu_round_trip_keeps_longitudes_in_range(lon0, x, y):
    f = LocalFrame(12.0, lon0)
    lat, lon = f.to_geodetic(x, y)
    lon = wrap_lon(lon)
    assert -180.0 <= float(lon) <= 180.0
    bx, by = f.to_enu(lat, lon)
    assert abs(float(bx) - x) < 1e-3 and abs(float(by) - y) < 1e-3


def test_wrap_lon():
    assert list(wrap_lon(np.array([181.0, -181.0, 180.0, -180.0, 540.0, 0.0]))) == [
        -179.0, 179.0, 180.0, -180.0, 180.0, 0.0]
