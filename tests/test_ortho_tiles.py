"""Tiling and sample formats of the orthomosaic reader: the boxes do not depend on the tile
size (rows crossing tile borders are joined exactly), a 16-bit RGBA file gives the boxes of
its 8-bit original, and a JPEG-compressed YCbCr GeoTIFF without alpha (OpenDroneMap's
compressed output) keeps the quality figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio

from adapters.orthomosaic import detect_rows, open_orthomosaic
from bench.ortho_detect import evaluate, make_scene, write_scene

# its module fixtures are costly: every test of the file on one xdist worker
pytestmark = pytest.mark.xdist_group("ortho_tiles")

SCENE = {"size_px": 720, "pixel_m": 0.02, "angle_deg": 71.0, "seed": 21, "weeds_per_m2": 3.0}


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("tiles") / "small.tif"
    write_scene(p, make_scene(**SCENE))   # type: ignore[arg-type]
    return p


def _boxes(path: Path, tile_px: int) -> np.ndarray:
    with open_orthomosaic(path) as o:
        d = detect_rows(o, tile_px=tile_px)
    return np.array(d.corners_px)


def test_boxes_do_not_depend_on_the_tiling(small):
    ref = _boxes(small, 720)
    assert len(ref) > 15
    for tile in (256, 333, 500):
        got = _boxes(small, tile)
        assert got.shape == ref.shape, tile
        assert np.allclose(got, ref, atol=1e-9), tile


def test_sixteen_bit_rgba_gives_the_same_boxes(small, tmp_path):
    with rasterio.open(small) as src:
        prof = src.profile
        data = src.read()
        ci = src.colorinterp
    p16 = tmp_path / "small16.tif"
    prof.update(dtype="uint16")
    with rasterio.open(p16, "w", **prof) as dst:
        dst.colorinterp = ci
        dst.write(data.astype(np.uint16) * 257)
    assert np.allclose(_boxes(p16, 2048), _boxes(small, 2048), atol=1e-9)


def test_jpeg_ycbcr_without_alpha(small, tmp_path):
    from gateway.cli import main

    with rasterio.open(small) as src:
        prof = src.profile
        data = src.read([1, 2, 3])
    pj = tmp_path / "jpeg.tif"
    prof.update(count=3, compress="jpeg", photometric="ycbcr", jpeg_quality=70)
    with rasterio.open(pj, "w", **prof) as dst:
        dst.write(data)
    out = tmp_path / "f.geojson"
    assert main(["-q", "field", "detect", str(pj), "-o", str(out), "--no-check"]) == 0
    res = evaluate(out, make_scene(**SCENE))   # type: ignore[arg-type]
    assert res.precision >= 0.95 and res.recall >= 0.95, (res.precision, res.recall)
    assert res.max_corner_err_m <= 0.2
