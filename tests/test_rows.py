"""Row coverage: every box has one long side driven end to end; turned fields with gaps and
long thin boxes from ``fieldgw field grid``; the lawnmower baseline for rows."""

import json
import math
import subprocess

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from planner.errors import FieldError
from planner.field import grid_field, load_field
from planner.model import Params
from planner.scenario import load_scenario, resolve
from planner.simulate import default_starts, lawnmower, simulate
from planner.swaths import row_angle


def _long_sides_driven(f, positions):
    """Boxes with a long side driven, from the box corners and the moves alone."""
    driven = set()
    for a, b in zip(positions, positions[1:], strict=False):
        for u, v in zip(a, b, strict=True):
            if u != v:
                driven.add(frozenset((u, v)))
    done = 0
    for box in f.boxes:
        c = np.array(box.corners_m)
        ids = [int(np.argmin(np.hypot(*(f.xy_m - p).T))) for p in c]
        sides = [(ids[i], ids[(i + 1) % 4], float(np.hypot(*(c[(i + 1) % 4] - c[i]))))
                 for i in range(4)]
        longest = max(s[2] for s in sides)
        if any(frozenset((a, b)) in driven for a, b, L in sides if longest - 1e-9 <= L):
            done += 1
    return done


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(1, 4), st.integers(1, 4), st.sampled_from([0.0, 25.0, -60.0]),
       st.sampled_from([0.0, 0.2]), st.integers(1, 4),
       st.sampled_from([(10.0, 2.0, 1.0), (30.0, 1.5, 0.75)]))
# idle UGVs on 0 and 8 held the end of UGV 1's swath 1 -> 0: stalled at 0.75 before they
# made way (tests/test_make_way.py)
@example(rows=1, cols=4, angle=0.0, missing=0.0, n=4, box=(10.0, 2.0, 1.0))
def test_rows_mode_drives_every_row(rows, cols, angle, missing, n, box):
    try:
        f = grid_field(rows, cols, *box, angle_deg=angle, missing=missing, seed=rows + cols)
    except FieldError:
        f = grid_field(rows, cols, *box, angle_deg=angle)
    n = min(n, len(f.boxes))      # more UGVs than boxes: they can hold both ends of a swath
    sc = resolve(load_scenario("none"), f)
    r = simulate(f, sc, Params(), default_starts(f, n), coverage="rows", max_steps=2000,
                 route_solution_limit=8)
    assert r.reason == "covered" and r.covered_fraction == 1.0
    assert _long_sides_driven(f, r.positions) == len(f.boxes)
    lm = lawnmower(f, sc, default_starts(f, n), coverage="rows")
    assert lm.reason == "covered"
    assert _long_sides_driven(f, lm.positions) == len(f.boxes)


def test_rows_mode_matches_the_lawnmower_on_a_grid():
    f = grid_field(4, 4)
    sc = resolve(load_scenario("none"), f)
    starts = default_starts(f, 3)
    rows = simulate(f, sc, Params(), starts, coverage="rows", route_solution_limit=30)
    lm = lawnmower(f, sc, starts, coverage="rows")
    assert rows.covered_fraction == 1.0 and rows.rows_covered == 16
    assert rows.distance_m["total"] <= 1.05 * lm.distance_m["total"]


def test_turned_grid_with_gaps():
    f = grid_field(6, 5, 30, 1.5, 0.75, angle_deg=25, missing=0.2, seed=4)
    assert len(f.boxes) == 24
    assert math.degrees(row_angle(f)) == pytest.approx(25, abs=1e-6)
    again = grid_field(6, 5, 30, 1.5, 0.75, angle_deg=25, missing=0.2, seed=4)
    assert np.array_equal(f.xy_m, again.xy_m)
    other = grid_field(6, 5, 30, 1.5, 0.75, angle_deg=25, missing=0.2, seed=5)
    assert not np.array_equal(f.xy_m, other.xy_m)
    # a long thin box's long side is one edge; its short sides and gaps link the rows
    assert np.isclose(f.length_m.max(), 30.0) and np.isclose(f.length_m.min(), 0.75)


@pytest.mark.parametrize("bad", [["--angle", "nan"], ["--missing", "1"], ["--missing", "-0.1"]])
def test_field_grid_rejects_bad_options(fieldgw_cmd, tmp_path, bad):
    out = tmp_path / "f.json"
    r = subprocess.run([*fieldgw_cmd, "field", "grid", "--rows", "3", "--cols", "3", *bad,
                        "-o", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_field_grid_writes_a_turned_thin_field_with_gaps(fieldgw_cmd, tmp_path):
    out = tmp_path / "f.json"
    r = subprocess.run([*fieldgw_cmd, "field", "grid", "--rows", "6", "--cols", "5", "--box",
                        "30x1.5", "--gap", "0.75", "--angle", "25", "--missing", "0.2",
                        "--seed", "4", "-o", str(out)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert sum(ft["properties"]["kind"] == "row" for ft in doc["features"]) == 24
    f = load_field(out)
    assert len(f.boxes) == 24
    assert math.degrees(row_angle(f)) == pytest.approx(25, abs=0.01)


def test_simulate_cli_rows(fieldgw_cmd, tmp_path):
    out = tmp_path / "r.json"
    r = subprocess.run([*fieldgw_cmd, "simulate", "--grid", "3x3", "--scenario", "none",
                        "--coverage", "rows", "--route-budget", "0.2", "--json", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["coverage"] == "rows" and res["rows_covered"] == 9
    assert res["covered_fraction"] == 1.0 and "of rows covered" in r.stdout
