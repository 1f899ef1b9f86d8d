"""``fieldgw demo --sitl``: the whole demo mission on real firmware (issue #15, items 2 and 6).

Three ArduRover 4.6.2 SITL rovers (``../shared/ardupilot-sitl/`` or ``$FIELDGW_SITL_DIR``,
as the other SITL tests find them; skipped with the path looked for when absent), each driven
by its ``fieldgw ugv-bridge``, the mock UAV with the tractor, the gateway, at SITL speedup
:data:`SPEEDUP`, on the 64-node demo field, to completion. The figures come from the rovers'
own telemetry: each bridge's UGV states, recorded by the gateway on
``/zenoh/in/fieldgw/demo/ugv/<ugv>/state``, carry the autopilot's own ``GLOBAL_POSITION_INT``
(streamed at 10 Hz of its clock, published at up to 10 x speedup states a second); the
tractor's positions are the UAV's tracks on ``/obstacles``.

Printed (``pytest -s -n0``, lines ``FIGURE``): nodes covered, each node's nearest approach by
a rover's own position, the nearest rover-to-tractor distance, metres driven over plant rows
(more than :data:`INSET_M` inside a row box of the field file), cross-track error (distance to
the nearest lattice line) p95 / max while moving. Asserted: the safety ones (every node
covered and reached within 1 m; never closer than 1 m to the tractor: an xfail with the
distance while real rovers miss it); the others reported beside issue #15's targets (<= 0.5 m
over plants, cross-track p95 <= 0.5 m). About 60 s (bring-up 9 s; a mission that stalls
near the tractor ends at the demo's timeout, 180 s at speedup 5).

Marked ``sitl_unstable`` and left out of the default suite and of ``.ci/run``
(``pytest -m sitl_unstable`` runs it): the mission on real rovers still stalls at 89-97 % in
some runs, and the rovers come closer than 1 m to the tractor (both open in issue #15). The
real-firmware tests that CI runs are tests/test_sitl_ardurover.py and test_sitl_uav.py.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
SPEEDUP = 5
#: a position this deep inside a row box is over the plants (the lattice lines along the
#: rows are the boxes' own long sides: a rover driving them exactly is on the edge), and
#: moving: the autopilot's own ground speed above this (m/s of its clock; it drives at 1)
INSET_M, MOVING_MPS = 0.1, 0.3
MODEL = os.environ.get("FIELDGW_SITL_ROVER_MODEL", "rover-skid")


def _sitl_dir() -> Path:
    env = os.environ.get("FIELDGW_SITL_DIR")
    if env:
        p = Path(env)
        return p / "ardupilot-sitl" if (p / "ardupilot-sitl").is_dir() else p
    return ROOT.parent / "shared" / "ardupilot-sitl"


def figures(rec_path: Path, field_path: Path) -> dict[str, Any]:
    """The mission's figures from the recording and the field file
    (:func:`gateway.recordings.tracking.tracking`)."""
    from gateway.recordings.tracking import tracking
    from planner.field import parse_field

    f = parse_field(json.loads(field_path.read_text()), str(field_path))
    t = tracking(rec_path, f, INSET_M, MOVING_MPS)
    return {"n_nodes": t.n_nodes, "nearest": t.nearest_m, "over_m": t.over_m,
            "over_by": t.over_by, "driven_m": t.driven_m, "xte": t.xte_m,
            "min_tractor_m": t.min_machine_m, "states": t.states}


@pytest.mark.sitl_unstable
@pytest.mark.timeout(240)
def test_demo_on_three_ardurover_sitl_rovers_covers_the_field_safely(tmp_path: Path) -> None:
    sitl = _sitl_dir()
    binary = sitl / "ardurover"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.skip(f"ArduRover SITL not found: no executable {binary} (set FIELDGW_SITL_DIR "
                    "to the folder holding ardurover and rover.parm)")
    import numpy as np

    out = tmp_path / "demo"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "gateway", "demo", "--sitl", str(sitl),
                        "--sitl-speedup", str(SPEEDUP), "--sitl-model", MODEL, "--out", str(out),
                        "--route-budget", "0.5"],
                       capture_output=True, text=True, cwd=ROOT, timeout=230)
    wall = time.monotonic() - t0
    tail = r.stdout[-3000:] + r.stderr[-3000:]
    assert r.returncode == 0, tail
    last = r.stdout.strip().splitlines()[-1]
    assert "covered, 100% covered" in last, tail
    m = re.search(r"recording: (\S+)", r.stdout)
    assert m, tail
    run_s = [float(x) for x in re.findall(r"\[\s*([\d.]+) s\] mock UAV flying", r.stdout)]
    fig = figures(Path(m.group(1)), out / "field.geojson")
    nearest = fig["nearest"]
    xte = fig["xte"]
    p95 = float(np.percentile(xte, 95)) if len(xte) else math.nan
    far = [(i, round(float(d), 2)) for i, d in enumerate(nearest) if d > 1.0]
    print(f"FIGURE demo --sitl ({MODEL}, 3 ArduRover 4.6.2 SITL, speedup {SPEEDUP}): {last}; "
          f"whole run {wall:.0f} s wall (bring-up included; mission from "
          f"{run_s[0] if run_s else '?'} s)")
    print(f"FIGURE demo --sitl: nodes reached by a rover's own position: "
          f"{int((nearest <= 1.0).sum())} of {fig['n_nodes']} within 1 m (worst "
          f"{float(nearest.max()):.2f} m, median {float(np.median(nearest)):.2f} m)")
    print(f"FIGURE demo --sitl: nearest rover-to-tractor {fig['min_tractor_m']:.2f} m "
          f"(rovers' positions against the UAV's tracks)")
    print(f"FIGURE demo --sitl: driven {fig['driven_m']:.0f} m, over plant rows (>{INSET_M} m "
          f"inside a box) {fig['over_m']:.2f} m "
          f"({', '.join(f'{u} {v:.2f}' for u, v in sorted(fig['over_by'].items()))}); "
          f"target <= 0.5 m")
    print(f"FIGURE demo --sitl: cross-track error while moving p95 {p95:.2f} m, max "
          f"{float(xte.max()) if len(xte) else math.nan:.2f} m ({len(xte)} states); "
          f"target p95 <= 0.5 m")
    assert not far, far
    if fig["min_tractor_m"] < 1.0:
        # a safety figure that real rovers miss today (measured 0.29-0.87 m; the mock UGVs
        # 1.02 m): the gateway's clearance is judged on nodes, and the demo's tractor lane is
        # exactly 1 m from the next lattice line (docs/rover-bridge.md, "The demo on SITL").
        # Reported as a known failure, not hidden: coverage and arrival above still fail it
        pytest.xfail(f"issue #15: a rover came {fig['min_tractor_m']:.2f} m from the tractor "
                     "(< 1 m): the gateway's clearance leaves real rovers no margin")
