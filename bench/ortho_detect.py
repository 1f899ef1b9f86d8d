"""Synthetic orthomosaics with known plant rows, and the figures of ``fieldgw field detect``.

Writes a georeferenced RGBA GeoTIFF (UTM 33N, EPSG:32633, 2 cm/px by default) of plant rows
at an angle, with gaps along the rows, missing plants, weeds between the rows, soil texture,
plant shadows and a cloud shadow, and the true row boxes next to it (``*.truth.geojson``).
Then runs ``fieldgw field detect`` on it in a child process (as a user would) and prints box
precision and recall at IoU 0.5, corner errors, the time and the child's peak memory (RSS).

    python bench/ortho_detect.py                     # 10,000 x 10,000 px (200 x 200 m)
    python bench/ortho_detect.py --size 2000 --angle 30 --keep out/
    fieldgw field detect out/ortho.tif -o field.geojson --plot detect.png

The tests (tests/test_ortho_*.py) build their images with :func:`make_scene` and
:func:`write_scene` too.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from planner.row_detect import MatchResult, match_boxes  # noqa: E402

KEY = 1e6          # plant sort key: row * KEY + u (+ KEY / 10)


@dataclass(frozen=True)
class Scene:
    """A synthetic field in image metres (X right, Y down, origin at the image's top-left).

    Rows run along ``angle_deg`` (from +X towards +Y); ``truth`` holds the true row boxes as
    (4, 2) corner arrays in image metres.
    """

    size_px: int
    pixel_m: float
    angle_deg: float
    spacing_m: float
    v0_m: float
    n_rows: int
    plant_key: np.ndarray     # sorted
    plant_row: np.ndarray
    plant_u: np.ndarray
    plant_v: np.ndarray
    plant_r: np.ndarray
    plant_tone: np.ndarray
    weeds: np.ndarray         # (N, 3): X, Y, r
    cloud: tuple[float, float, float, float]   # X, Y, rx, ry of the cloud shadow
    shadow_uv: tuple[float, float]
    border_m: float
    truth: tuple[np.ndarray, ...]
    seed: int


def make_scene(size_px: int = 2000, pixel_m: float = 0.02, angle_deg: float = 30.0,
               seed: int = 1, spacing_m: float = 0.75, seg_m: tuple[float, float] = (4.0, 12.0),
               gap_m: tuple[float, float] = (0.8, 1.6), p_missing: float = 0.06,
               weeds_per_m2: float = 1.5, weed_r_m: tuple[float, float] = (0.02, 0.06),
               margin_m: float = 1.0) -> Scene:
    """Rows, plants, weeds and the true boxes of a synthetic field (see :class:`Scene`)."""
    rng = np.random.default_rng(seed)
    W = size_px * pixel_m
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    r0, r_lo, r_hi, jv = 0.11, 0.08, 0.12, 0.02
    half_w = r_hi + jv
    corners = np.array([[0, 0], [W, 0], [0, W], [W, W]])
    vs = -corners[:, 0] * s + corners[:, 1] * c
    v_start = vs.min() + rng.uniform(0, spacing_m)
    n_rows = int((vs.max() - v_start) / spacing_m) + 1
    m = margin_m + half_w
    keys, rows_, us, vv, rr, tone = [], [], [], [], [], []
    truth = []
    segs = []
    for k in range(n_rows):
        vk = v_start + k * spacing_m
        lo, hi = -math.inf, math.inf
        for d, base, lim in ((c, -vk * s, W), (s, vk * c, W)):
            # X = u c - vk s  in [m, W - m];  Y = u s + vk c  in [m, W - m]
            if abs(d) < 1e-12:
                if not (m <= base <= lim - m):
                    lo, hi = 1.0, 0.0
                continue
            t1, t2 = (m - base) / d, (lim - m - base) / d
            lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
        if hi - lo < seg_m[0]:
            continue
        u = lo + rng.uniform(0, 2.0)
        while u < hi:
            L = rng.uniform(*seg_m)
            e = min(u + L, hi)
            if e - u >= max(2.0, seg_m[0] * 0.5):
                n = max(2, round((e - u - 2 * r0) / 0.15) + 1)
                pu = np.linspace(u + r0, e - r0, n)
                pu[1:-1] += rng.uniform(-0.03, 0.03, n - 2)
                pv = vk + rng.uniform(-jv, jv, n)
                pr = rng.uniform(r_lo, r_hi, n)
                pr[0] = pr[-1] = r0
                pv[0] = pv[-1] = vk
                keep = rng.random(n) >= p_missing
                keep[0] = keep[-1] = True
                # at most 2 missing plants in a row: soil gaps inside a box stay under 0.35 m,
                # the gaps between boxes are gap_m (0.8 m and more); --gap 0.5 m separates
                run = 0
                for i in range(n):
                    run = 0 if keep[i] else run + 1
                    if run > 2:
                        keep[i], run = True, 0
                pu, pv, pr = pu[keep], pv[keep], pr[keep]
                keys.append(k * KEY + pu + KEY / 10)
                rows_.append(np.full(len(pu), k))
                us.append(pu)
                vv.append(pv)
                rr.append(pr)
                tone.append(rng.uniform(0.8, 1.2, len(pu)))
                box_uv = np.array([[u, vk - half_w], [e, vk - half_w], [e, vk + half_w],
                                   [u, vk + half_w]])
                segs.append((k, u, e))
                truth.append(np.stack([box_uv[:, 0] * c - box_uv[:, 1] * s,
                                       box_uv[:, 0] * s + box_uv[:, 1] * c], axis=1))
            u = e + rng.uniform(*gap_m)
    key = np.concatenate(keys)
    o = np.argsort(key)
    n_weeds = int(weeds_per_m2 * W * W)
    weeds = np.stack([rng.uniform(0, W, n_weeds), rng.uniform(0, W, n_weeds),
                      rng.uniform(*weed_r_m, n_weeds)], axis=1)
    # weeds grow between the rows and in the gaps, not over the plants nor in line with a row
    # closer to its end than the detector's default --gap (0.5 m): such a weed is a plant
    seg = np.array(segs)
    wu = weeds[:, 0] * c + weeds[:, 1] * s
    wv = -weeds[:, 0] * s + weeds[:, 1] * c
    wk = np.rint((wv - v_start) / spacing_m)
    near_row = np.abs(wv - (v_start + wk * spacing_m)) < half_w + weeds[:, 2] + 0.02
    skey = seg[:, 0] * KEY + seg[:, 1]
    j = np.clip(np.searchsorted(skey, wk * KEY + wu) - 1, 0, len(seg) - 1)
    in_seg = np.zeros(len(weeds), dtype=bool)
    for jj in (j, np.clip(j + 1, 0, len(seg) - 1)):
        in_seg |= ((seg[jj, 0] == wk) & (wu > seg[jj, 1] - weeds[:, 2] - 0.55)
                   & (wu < seg[jj, 2] + weeds[:, 2] + 0.55))
    weeds = weeds[~(near_row & in_seg)]
    cloud = (rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * W, 0.25 * W, 0.15 * W)
    shadow_xy = np.array([0.05, 0.04])
    shadow_uv = (float(shadow_xy @ [c, s]), float(shadow_xy @ [-s, c]))
    return Scene(size_px, pixel_m, angle_deg, spacing_m, v_start, n_rows, key[o],
                 np.concatenate(rows_)[o], np.concatenate(us)[o], np.concatenate(vv)[o],
                 np.concatenate(rr)[o], np.concatenate(tone)[o], weeds, cloud, shadow_uv,
                 0.25, tuple(truth), seed)


def _in_plant(sc: Scene, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Index of the plant covering each point, or -1."""
    k = np.rint((v - sc.v0_m) / sc.spacing_m)
    pk = k * KEY + u + KEY / 10
    idx = np.searchsorted(sc.plant_key, pk)
    hit = np.full(u.shape, -1, dtype=np.int64)
    n = len(sc.plant_key)
    for off in (-2, -1, 0, 1):
        j = np.clip(idx + off, 0, n - 1)
        ok = (sc.plant_row[j] == k) & ((u - sc.plant_u[j]) ** 2 + (v - sc.plant_v[j]) ** 2
                                       < sc.plant_r[j] ** 2)
        hit = np.where(ok & (hit < 0), j, hit)
    return hit


def render_window(sc: Scene, c0: int, r0: int, w: int, h: int) -> np.ndarray:
    """RGBA uint8, shape (4, h, w), of a window of the scene."""
    p = sc.pixel_m
    rng = np.random.default_rng([sc.seed, c0, r0])
    X = ((np.arange(w) + c0 + 0.5) * p)[None, :].repeat(h, 0)
    Y = ((np.arange(h) + r0 + 0.5) * p)[:, None].repeat(w, 1)
    a = math.radians(sc.angle_deg)
    c, s = math.cos(a), math.sin(a)
    u = X * c + Y * s
    v = -X * s + Y * c
    tex = (0.07 * np.sin(2 * np.pi * (0.31 * X + 0.12 * Y) + 1.0)
           + 0.05 * np.sin(2 * np.pi * (-0.9 * X + 0.6 * Y) + 2.0)
           + 0.04 * np.sin(2 * np.pi * (2.3 * X + 1.9 * Y)))
    bright = 1.0 + tex + rng.normal(0, 0.05, (h, w))
    img = np.empty((3, h, w), dtype=np.float32)
    for ch, base in enumerate((128.0, 102.0, 78.0)):
        img[ch] = base * bright + rng.normal(0, 4, (h, w))
    shadow = _in_plant(sc, u - sc.shadow_uv[0], v - sc.shadow_uv[1]) >= 0
    img[:, shadow] *= 0.62
    plant = _in_plant(sc, u, v)
    veg = plant >= 0
    if veg.any():
        t = sc.plant_tone[plant[veg]]
        nv = int(veg.sum())
        lum = rng.normal(0, 0.08, nv)
        for ch, base in enumerate((62.0, 128.0, 42.0)):
            img[ch, veg] = base * t * (1 + lum) + rng.normal(0, 6, nv)
        spec = rng.random(nv) < 0.04
        idx = np.nonzero(veg)
        img[:, idx[0][spec], idx[1][spec]] += 45
    wx, wy, wr = sc.weeds[:, 0], sc.weeds[:, 1], sc.weeds[:, 2]
    x0, x1 = c0 * p, (c0 + w) * p
    y0, y1 = r0 * p, (r0 + h) * p
    sel = np.nonzero((wx + wr > x0) & (wx - wr < x1) & (wy + wr > y0) & (wy - wr < y1))[0]
    for i in sel:
        ca, cb = max(0, int((wx[i] - wr[i]) / p) - c0), min(w, int((wx[i] + wr[i]) / p) + 1 - c0)
        ra, rb = max(0, int((wy[i] - wr[i]) / p) - r0), min(h, int((wy[i] + wr[i]) / p) + 1 - r0)
        if ca >= cb or ra >= rb:
            continue
        d2 = (X[ra:rb, ca:cb] - wx[i]) ** 2 + (Y[ra:rb, ca:cb] - wy[i]) ** 2
        m = d2 < wr[i] ** 2
        for ch, base in enumerate((80.0, 138.0, 55.0)):
            sub = img[ch, ra:rb, ca:cb]
            sub[m] = base * (0.9 + 0.2 * rng.random()) + rng.normal(0, 6, int(m.sum()))
    cx, cy, rx, ry = sc.cloud
    dc = ((X - cx) / rx) ** 2 + ((Y - cy) / ry) ** 2
    img *= (1 - 0.5 * np.clip(1.5 - dc, 0, 1))[None]
    out = np.empty((4, h, w), dtype=np.uint8)
    out[:3] = np.clip(img, 0, 255).astype(np.uint8)
    W = sc.size_px * p
    inside = (np.minimum(X, W - X) > sc.border_m) & (np.minimum(Y, W - Y) > sc.border_m)
    out[3] = np.where(inside, 255, 0)
    out[:3, ~inside] = 0
    return out


def scene_transform(sc: Scene, origin_en: tuple[float, float] = (500_000.0, 5_300_000.0)
                    ) -> tuple[float, ...]:
    """GDAL geotransform-like affine (a, b, c, d, e, f) of the scene: north-up, UTM metres."""
    return (sc.pixel_m, 0.0, origin_en[0], 0.0, -sc.pixel_m, origin_en[1])


def write_scene(path: str | Path, sc: Scene, crs: str = "EPSG:32633",
                origin_en: tuple[float, float] = (500_000.0, 5_300_000.0),
                block_px: int = 1024, compress: str | None = "deflate") -> None:
    """Write the scene as a tiled RGBA GeoTIFF (window by window; memory stays small)."""
    import rasterio
    from affine import Affine
    from rasterio.enums import ColorInterp

    a, b, c, d, e, f = scene_transform(sc, origin_en)
    prof = {"driver": "GTiff", "width": sc.size_px, "height": sc.size_px, "count": 4,
            "dtype": "uint8", "crs": crs, "transform": Affine(a, b, c, d, e, f),
            "tiled": True, "blockxsize": 512, "blockysize": 512, "photometric": "RGB",
            "BIGTIFF": "IF_SAFER"}
    if compress:
        prof["compress"] = compress
    with rasterio.open(path, "w", **prof) as dst:
        dst.colorinterp = [ColorInterp.red, ColorInterp.green, ColorInterp.blue,
                           ColorInterp.alpha]
        for r in range(0, sc.size_px, block_px):
            for cc in range(0, sc.size_px, block_px):
                w = min(block_px, sc.size_px - cc)
                h = min(block_px, sc.size_px - r)
                dst.write(render_window(sc, cc, r, w, h),
                          window=rasterio.windows.Window(cc, r, w, h))


def truth_crs(sc: Scene, origin_en: tuple[float, float] = (500_000.0, 5_300_000.0)
              ) -> list[np.ndarray]:
    """The true boxes in the CRS (easting, northing)."""
    a, b, c, d, e, f = scene_transform(sc, origin_en)
    out = []
    for t in sc.truth:
        x, y = t[:, 0] / sc.pixel_m, t[:, 1] / sc.pixel_m
        out.append(np.stack([a * x + b * y + c, d * x + e * y + f], axis=1))
    return out


def truth_geojson(sc: Scene, crs: str = "EPSG:32633",
                  origin_en: tuple[float, float] = (500_000.0, 5_300_000.0)) -> dict:
    """The true boxes as a field file (WGS84)."""
    from rasterio.warp import transform

    from planner.row_detect import rows_geojson

    rings = []
    for t in truth_crs(sc, origin_en):
        lon, lat = transform(crs, "EPSG:4326", list(t[:, 0]), list(t[:, 1]))
        rings.append(np.stack([lon, lat], axis=1))
    return rows_geojson(rings, {"source": "synthetic truth"})


def evaluate(field_path: str | Path, sc: Scene, crs: str = "EPSG:32633",
             origin_en: tuple[float, float] = (500_000.0, 5_300_000.0)) -> MatchResult:
    """Match the row boxes of a detected field file against the scene's true boxes (in the
    CRS: WGS84 corners are transformed back with rasterio)."""
    from rasterio.warp import transform

    doc = json.loads(Path(field_path).read_text(encoding="utf-8"))
    det = []
    for ft in doc["features"]:
        if ft["properties"].get("kind") != "row":
            continue
        ring = np.array(ft["geometry"]["coordinates"][0][:-1], dtype=float)
        e, n = transform("EPSG:4326", crs, list(ring[:, 0]), list(ring[:, 1]))
        det.append(np.stack([e, n], axis=1))
    return match_boxes(det, truth_crs(sc, origin_en), 0.5)


def _run_detect(tif: Path, out: Path, extra: list[str]) -> tuple[float, float, float, int, str]:
    cmd = [sys.executable, "-m", "gateway", "field", "detect", str(tif), "-o", str(out),
           "--force", *extra]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    _pid, status, ru = os.wait4(proc.pid, 0)
    dt = time.perf_counter() - t0
    err = proc.stderr.read() if proc.stderr else ""
    proc.returncode = os.waitstatus_to_exitcode(status)
    rss_mb = ru.ru_maxrss / 1024       # Linux: kilobytes
    return dt, ru.ru_utime + ru.ru_stime, rss_mb, proc.returncode, err


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=10_000, help="image side in pixels (10000)")
    ap.add_argument("--pixel-cm", type=float, default=2.0, help="ground pixel size (2 cm)")
    ap.add_argument("--angle", type=float, default=30.0, help="row direction, degrees (30)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--weeds", type=float, default=1.5, help="weeds per m^2 (1.5)")
    ap.add_argument("--keep", metavar="DIR", help="keep the image and outputs in DIR")
    ap.add_argument("--plot", action="store_true", help="also write detect.png")
    ap.add_argument("--reuse", action="store_true",
                    help="keep DIR/ortho.tif if it exists (same --size/--angle/--seed)")
    ap.add_argument("--check", action="store_true",
                    help="let the command also build the mission graph (slow: seconds per "
                         "thousand boxes)")
    a = ap.parse_args(argv)
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="ortho_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    tif = work / "ortho.tif"
    t0 = time.perf_counter()
    sc = make_scene(a.size, a.pixel_cm / 100, a.angle, a.seed, weeds_per_m2=a.weeds)
    if not (a.reuse and tif.exists()):
        write_scene(tif, sc)
    (work / "ortho.truth.geojson").write_text(json.dumps(truth_geojson(sc)) + "\n")
    gen_s = time.perf_counter() - t0
    side_m = a.size * a.pixel_cm / 100
    print(f"image: {tif} {a.size}x{a.size} px ({side_m:.0f} x {side_m:.0f} m at "
          f"{a.pixel_cm:g} cm/px, rows at {a.angle:g} deg), {len(sc.truth)} true boxes, "
          f"{len(sc.weeds)} weeds; written in {gen_s:.1f} s ({tif.stat().st_size / 1e6:.0f} MB)")
    out = work / "field.geojson"
    extra = ["--plot", str(work / "detect.png")] if a.plot else []
    if not a.check:
        extra.append("--no-check")
    dt, cpu, rss, rc, err = _run_detect(tif, out, extra)
    if rc != 0:
        print(f"fieldgw field detect failed (exit {rc}):\n{err}", file=sys.stderr)
        return 1
    res = evaluate(out, sc)
    print(err.strip().splitlines()[-1] if err.strip() else "")
    n_px = a.size * a.size
    print(f"detect: {dt:.1f} s wall, {cpu:.1f} s CPU, peak RSS {rss:.0f} MB (limit 2048 MB: ratio "
          f"{rss / 2048:.2f}); {n_px / dt / 1e6:.1f} Mpx/s")
    print(f"quality: {res.n_detected} boxes detected, {res.n_true} true; precision "
          f"{res.precision:.3f}, recall {res.recall:.3f} at IoU 0.5 (target 0.95); corner "
          f"error mean {res.mean_corner_err_m * 100:.1f} cm, max "
          f"{res.max_corner_err_m * 100:.1f} cm (target 20 cm)")
    ok = res.precision >= 0.95 and res.recall >= 0.95 and res.max_corner_err_m <= 0.2
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
