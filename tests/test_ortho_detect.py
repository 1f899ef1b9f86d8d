"""``fieldgw field detect`` on synthetic orthomosaics with known rows (bench/ortho_detect.py
builds them): rows at an angle, gaps along the rows, weeds between them, soil texture, plant
and cloud shadow, UTM 33N. Box precision and recall at IoU 0.5 >= 0.95 and every corner of a
matched box within 0.2 m at 2 cm/px; the same boxes whatever the tiling; the WGS84 output
maps back onto the CRS and the pixels; the file is an RFC 7946 field that load_field reads.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.ortho_detect import Scene, evaluate, make_scene, write_scene
from gateway.cli import main
from planner.field import load_field
from planner.row_detect import (
    DetectOptions,
    estimate_row_angle,
    excess_green,
    match_boxes,
    otsu_threshold,
)

# its module fixtures are costly: every test of the file on one xdist worker
pytestmark = pytest.mark.xdist_group("ortho_detect")

SIZE = 1600          # 32 x 32 m at 2 cm/px: about 120 boxes per image

SCENES = {
    # name: make_scene keyword arguments
    "angle": {"angle_deg": 33.0, "seed": 11},
    "gaps": {"angle_deg": 8.0, "seed": 12, "seg_m": (2.0, 6.0), "gap_m": (0.8, 1.4),
             "p_missing": 0.15},
    "weeds": {"angle_deg": 160.0, "seed": 13, "weeds_per_m2": 6.0,
              "weed_r_m": (0.02, 0.08)},
    # the coarse end of the defaults' range: 5 cm/px (rows 5-6 px wide), 35 x 35 m
    "coarse": {"angle_deg": 117.0, "seed": 14, "pixel_m": 0.05, "size_px": 700},
}


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Scene]]:
    d = tmp_path_factory.mktemp("ortho")
    out: dict[str, tuple[Path, Scene]] = {}
    for name, kw in SCENES.items():
        args = {"size_px": SIZE, "pixel_m": 0.02, **kw}
        sc = make_scene(**args)   # type: ignore[arg-type]
        p = d / f"{name}.tif"
        write_scene(p, sc)
        out[name] = (p, sc)
    return out


def _detect(tif: Path, out: Path, *extra: str) -> int:
    return main(["-q", "field", "detect", str(tif), "-o", str(out), "--force", *extra])


@pytest.fixture(scope="module")
def detected(images, tmp_path_factory) -> dict[str, Path]:
    """Each image through ``fieldgw field detect`` once (default options; a plot for one)."""
    d = tmp_path_factory.mktemp("detected")
    out: dict[str, Path] = {}
    for name, (tif, _sc) in images.items():
        out[name] = d / f"{name}.geojson"
        extra = ["--plot", str(d / f"{name}.png")] if name == "angle" else []
        assert _detect(tif, out[name], *extra) == 0
    return out


@pytest.mark.parametrize("name", list(SCENES))
def test_quality_on_synthetic_orthomosaics(images, detected, name):
    _tif, sc = images[name]
    res = evaluate(detected[name], sc)   # WGS84 corners back to UTM with rasterio; metres
    assert res.n_true > 80 if sc.pixel_m == 0.02 else res.n_true > 50
    assert res.precision >= 0.95, (res.precision, res.n_detected, res.n_true)
    assert res.recall >= 0.95, (res.recall, res.n_detected, res.n_true)
    assert res.max_corner_err_m <= (0.2 if sc.pixel_m <= 0.02 else 0.25), res.max_corner_err_m
    assert res.mean_corner_err_m <= 0.08, res.mean_corner_err_m
    doc = json.loads(detected[name].read_text())
    assert doc["fieldgw"]["row_angle_deg"] == pytest.approx(sc.angle_deg, abs=0.05)


def test_output_is_an_rfc7946_field_that_load_field_reads(detected):
    out = detected["angle"]
    doc = json.loads(out.read_text())
    assert doc["type"] == "FeatureCollection"
    assert "properties" not in doc          # RFC 7946: no top-level properties member
    for ft in doc["features"]:
        assert ft["properties"]["kind"] == "row"
        ring = np.array(ft["geometry"]["coordinates"][0])
        assert ring.shape == (5, 2) and np.array_equal(ring[0], ring[-1])
        x, y = ring[:-1, 0], ring[:-1, 1]
        assert np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) > 0     # CCW
        assert np.all(np.abs(x) <= 180) and np.all(np.abs(y) <= 90)
    f = load_field(out)
    assert len(f.boxes) == len(doc["features"])
    assert f.n_nodes == 4 * len(f.boxes)
    # boxes are about 0.24 m wide (the canopy of 0.28 m boxes) and metres long
    widths = [min(np.hypot(*np.subtract(b.corners_m[1], b.corners_m[0])),
                  np.hypot(*np.subtract(b.corners_m[2], b.corners_m[1]))) for b in f.boxes]
    assert 0.18 < float(np.median(widths)) < 0.30
    assert out.with_suffix(".png").stat().st_size > 10_000


def test_same_boxes_whatever_the_tiling(images, detected, tmp_path, capsys):
    """Rows crossing tile borders are joined exactly: 16 tiles of 400 px give the boxes of
    one 1600-px tile. On a pipe the progress is a plain line."""
    tif, _sc = images["angle"]
    many = tmp_path / "many.geojson"
    assert main(["field", "detect", str(tif), "-o", str(many), "--tile", "400"]) == 0
    err = capsys.readouterr().err
    assert "detect: tile 16/16 (100%)" in err and "row boxes" in err
    a = json.loads(detected["angle"].read_text())["features"]
    b = json.loads(many.read_text())["features"]
    assert len(a) == len(b)
    ca = np.array([f["geometry"]["coordinates"][0] for f in a])
    cb = np.array([f["geometry"]["coordinates"][0] for f in b])
    assert np.allclose(ca, cb, atol=1e-9)


def test_gap_option_splits_rows(images, tmp_path):
    """With --gap longer than the scene's gaps, boxes of one row join up: fewer boxes."""
    tif, sc = images["gaps"]
    out = tmp_path / "long.geojson"
    assert _detect(tif, out, "--gap", "1.6") == 0
    n_joined = len(json.loads(out.read_text())["features"])
    assert n_joined < 0.6 * len(sc.truth)


# --------------------------------------------------------------------------------------------
# the georeference


@pytest.mark.parametrize("crs,origin,pixel_m", [
    ("EPSG:32633", (500_000.0, 5_300_000.0), 0.02),       # UTM 33N
    ("EPSG:32733", (320_000.0, 6_200_000.0), 0.03),       # UTM 33S, off the central meridian
    ("EPSG:2056", (2_600_000.0, 1_200_000.0), 0.02),      # Swiss LV95
    ("EPSG:3857", (1_000_000.0, 6_000_000.0), 0.03),      # Web Mercator (DroneDeploy)
])
def test_crs_round_trip(tmp_path, crs, origin, pixel_m):
    _round_trip(tmp_path, crs, origin, pixel_m, rotate_deg=0.0)


def test_crs_round_trip_rotated_geotransform(tmp_path):
    """A geotransform that is not north-up (rotation terms) maps the same way."""
    _round_trip(tmp_path, "EPSG:32633", (500_000.0, 5_300_000.0), 0.02, rotate_deg=25.0)


def _round_trip(tmp_path, crs, origin, pixel_m, rotate_deg):
    import rasterio
    from affine import Affine
    from rasterio.transform import from_origin

    from adapters.orthomosaic import open_orthomosaic

    p = tmp_path / "o.tif"
    t = from_origin(*origin, pixel_m, pixel_m)
    if rotate_deg:
        t = Affine.translation(*origin) * Affine.rotation(rotate_deg) * Affine.scale(
            pixel_m, -pixel_m)
    with rasterio.open(p, "w", driver="GTiff", width=64, height=48, count=3, dtype="uint8",
                       crs=crs, transform=t) as d:
        d.write(np.zeros((3, 48, 64), dtype=np.uint8))
    with open_orthomosaic(p) as o:
        x = np.array([0.0, 64.0, 12.25, 63.5])
        y = np.array([0.0, 48.0, 7.75, 0.5])
        e, n = o.pixel_to_crs(x, y)
        assert e[0] == pytest.approx(origin[0]) and n[0] == pytest.approx(origin[1])
        assert math.hypot(e[1] - e[0], n[1] - n[0]) == pytest.approx(
            math.hypot(64, 48) * pixel_m)
        lon, lat = o.crs_to_lonlat(e, n)
        e2, n2 = o.lonlat_to_crs(lon, lat)
        x2, y2 = o.crs_to_pixel(e2, n2)
        # back within 3 mm on the ground (PROJ's CH1903+ datum shift is not exactly
        # invertible: about 1 mm), exactly (1e-6 px) for the others
        tol_px = 3e-3 / pixel_m if crs == "EPSG:2056" else 1e-6
        assert np.allclose(x2, x, atol=tol_px) and np.allclose(y2, y, atol=tol_px)
        # the ground pixel size (metres on the ellipsoid) from the georeference
        scale = math.cos(math.radians(float(lat[0]))) if crs == "EPSG:3857" else 1.0
        expect = pixel_m * scale
        assert o.pixel_m == pytest.approx(expect, rel=2e-3)


def test_bench_writes_an_image_a_user_can_try(tmp_path):
    """bench/ortho_detect.py at a small size: image, truth, detection and its figures."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    cp = subprocess.run([sys.executable, "bench/ortho_detect.py", "--size", "600", "--keep",
                         str(tmp_path)], cwd=root, capture_output=True, text=True, timeout=300)
    assert cp.returncode == 0, cp.stdout + cp.stderr
    assert "precision 1.000, recall 1.000" in cp.stdout and "PASS" in cp.stdout
    assert (tmp_path / "ortho.tif").exists() and (tmp_path / "ortho.truth.geojson").exists()
    assert load_field(tmp_path / "ortho.truth.geojson").n_nodes > 0


# --------------------------------------------------------------------------------------------
# the pure parts


def test_excess_green_ignores_brightness():
    leaf = np.array([60, 130, 40], dtype=np.float32).reshape(3, 1, 1)
    assert excess_green(leaf)[0, 0] == pytest.approx(excess_green(leaf * 0.4)[0, 0])
    soil = np.array([128, 100, 76], dtype=np.uint8).reshape(3, 1, 1)
    assert excess_green(soil)[0, 0] < 0.05 < excess_green(leaf)[0, 0]
    assert excess_green(np.zeros((3, 1, 1)), dark=1)[0, 0] == -1


def test_otsu_splits_two_modes():
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.normal(0.0, 0.03, 9000), rng.normal(0.5, 0.05, 1000)])
    h, _ = np.histogram(v, bins=600, range=(-1, 2))
    t = otsu_threshold(h)
    assert 0.06 < t < 0.4     # between the modes (soil 0 +- 0.03, leaves 0.5 +- 0.05)


@settings(max_examples=20, deadline=None)
@given(st.floats(0, 179.9), st.floats(20, 60), st.integers(0, 2**16))
def test_row_angle_from_stripes(angle_deg, spacing_px, seed):
    rng = np.random.default_rng(seed)
    a = math.radians(angle_deg)
    d, nrm = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    u = rng.uniform(-400, 400, 40_000)
    k = rng.integers(-8, 9, 40_000)
    w = rng.uniform(-6, 6, 40_000)
    pts = np.outer(u, d) + np.outer(k * spacing_px + w, nrm) + 500
    got = math.degrees(estimate_row_angle([pts]))
    err = abs((got - angle_deg + 90) % 180 - 90)
    assert err < 0.1


def test_match_boxes_counts_misses_and_false_boxes():
    sq = np.array([[0, 0], [4, 0], [4, 1], [0, 1]], dtype=float)
    r = match_boxes([sq, sq + [10, 0]], [sq + [0.1, 0], sq + [0, 5]])
    assert (r.precision, r.recall) == (0.5, 0.5)
    assert r.max_corner_err_m == pytest.approx(0.1)


def test_options_are_checked():
    from planner.errors import InputError

    with pytest.raises(InputError, match="row width"):
        DetectOptions(row_width_min_m=2.0, row_width_max_m=1.0).check()
    with pytest.raises(InputError, match="gap"):
        DetectOptions(gap_m=0.0).check()
