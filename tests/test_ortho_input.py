"""Bad orthomosaics get one clear line on stderr and exit code 2 (bad input, not a failure):
not a GeoTIFF, no georeference, a single band, no vegetation; and bad options."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.errors import NotGeoreferencedWarning
from rasterio.transform import from_origin

from gateway.cli import main

ROOT = Path(__file__).resolve().parent.parent
T = from_origin(500_000, 5_300_000, 0.02, 0.02)


def _soil(h: int = 400, w: int = 400) -> np.ndarray:
    rng = np.random.default_rng(0)
    base = np.array([128, 100, 76], dtype=np.int16).reshape(3, 1, 1)
    return np.clip(base + rng.integers(-10, 10, (3, h, w)), 0, 255).astype(np.uint8)


def _write(p: Path, data: np.ndarray, **kw: object) -> Path:
    prof = {"driver": "GTiff", "width": data.shape[2], "height": data.shape[1],
            "count": data.shape[0], "dtype": "uint8"}
    prof.update(kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(p, "w", **prof) as d:
            d.write(data)
    return p


def _run(tmp_path: Path, tif: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gateway", "field", "detect", str(tif), "-o",
                           str(tmp_path / "out.geojson"), *extra], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def _one_line(cp: subprocess.CompletedProcess[str]) -> str:
    assert cp.returncode == 2, cp.stderr
    lines = cp.stderr.strip().splitlines()
    assert len(lines) == 1, cp.stderr
    assert lines[0].startswith("fieldgw: error: ")
    return lines[0]


def test_not_a_geotiff_text(tmp_path):
    p = tmp_path / "notes.tif"
    p.write_text("this is not an image\n")
    line = _one_line(_run(tmp_path, p))
    assert "notes.tif" in line and "not a GeoTIFF" in line
    assert not (tmp_path / "out.geojson").exists()


def test_not_a_geotiff_png(tmp_path):
    p = _write(tmp_path / "photo.png", _soil(), driver="PNG")
    line = _one_line(_run(tmp_path, p))
    assert "not a GeoTIFF (it is a PNG raster)" in line


def test_no_georeference(tmp_path):
    p = _write(tmp_path / "plain.tif", _soil())
    line = _one_line(_run(tmp_path, p))
    assert "no georeference" in line


def test_single_band(tmp_path):
    p = _write(tmp_path / "dsm.tif", _soil()[:1], crs="EPSG:32633", transform=T)
    line = _one_line(_run(tmp_path, p))
    assert "has 1 band" in line and "RGB" in line


def test_no_vegetation(tmp_path):
    p = _write(tmp_path / "bare.tif", _soil(), crs="EPSG:32633", transform=T)
    line = _one_line(_run(tmp_path, p))
    assert "no vegetation found" in line


def test_green_but_no_rows(tmp_path, capsys):
    """Green speckle with no row shape: 'no plant rows found', exit 2."""
    img = _soil()
    rng = np.random.default_rng(1)
    for _ in range(60):
        r, c = rng.integers(5, 395, 2)
        img[:, r - 3:r + 3, c - 3:c + 3] = np.array([60, 130, 40], dtype=np.uint8)[:, None,
                                                                                   None]
    p = _write(tmp_path / "weeds.tif", img, crs="EPSG:32633", transform=T)
    assert main(["field", "detect", str(p), "-o", str(tmp_path / "o.geojson")]) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines()
           if not ln.startswith("detect: tile")]          # progress lines on a pipe
    assert len(err) == 1 and "no plant rows found" in err[0]


def test_geographic_crs_with_non_square_ground_pixels(tmp_path, capsys):
    p = _write(tmp_path / "ll.tif", _soil(), crs="EPSG:4326",
               transform=from_origin(8.0, 47.0, 2e-7, 2e-7))
    assert main(["field", "detect", str(p), "-o", str(tmp_path / "o.geojson")]) == 2
    err = capsys.readouterr().err
    assert "not square on the ground" in err and "gdalwarp" in err


@pytest.mark.parametrize("args,msg", [
    (["--row-width", "1,0.5"], "row width"),
    (["--row-width", "wide"], "--row-width"),
    (["--gap", "-1"], "gap"),
    (["--tile", "10"], "--tile"),
])
def test_bad_options(tmp_path, capsys, args, msg):
    p = _write(tmp_path / "bare.tif", _soil(64, 64), crs="EPSG:32633", transform=T)
    assert main(["field", "detect", str(p), "-o", str(tmp_path / "o.geojson"), *args]) == 2
    assert msg in capsys.readouterr().err


def test_missing_file_and_existing_output(tmp_path, capsys):
    assert main(["field", "detect", str(tmp_path / "none.tif"), "-o",
                 str(tmp_path / "o.geojson")]) == 2
    assert "no such file" in capsys.readouterr().err
    out = tmp_path / "o.geojson"
    out.write_text("{}")
    p = _write(tmp_path / "bare.tif", _soil(64, 64), crs="EPSG:32633", transform=T)
    assert main(["field", "detect", str(p), "-o", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
