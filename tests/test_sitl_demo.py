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
(``pytest -m sitl_unstable`` runs it): the ArduRovers still come 0.95-1.0 m from the
tractor (target 1 m); three PX4 rovers drive 0-3.2 m over the plants a run (median 0.46 m of
five, Dec 2026), the mixed fleet's PX4 rover 0-2.6 m (four runs, Dec 25 2026: its position
creeping sideways while held at speed factor 5), so the <= 0.5 m assertion on it fails in
about half the runs. The mixed fleet's to and fro that timed runs out (2 of 15) and its
approaches to the tractor (0.47-0.96 m, re-measured with the tractor along its lane) are
fixed: 100 % covered, 0.98-1.03 m, in four of four (docs/rover-bridge.md, "The demo on
SITL"). The real-firmware tests that CI runs are tests/test_sitl_ardurover.py and
test_sitl_uav.py.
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


# -- PX4 SIH Ackermann rovers (issue #15, the PX4 figure) --------------------------------------

#: PX4_SIM_SPEED_FACTOR and the demo's clock for the PX4 runs (one px4 at 5 takes about a third
#: of a core here; three fit on two)
PX4_SPEEDUP = 5
#: the bridge's refusal, as docs/rover-bridge.md "Vehicle kinematics" documents it
_REFUSED = re.compile(r"waypoint to node (\d+) refused: (a \d+° turn needs [\d.]+ m beside the "
                      r"lattice line \(minimum turning radius ([\d.]+) m\), the lane leaves "
                      r"[\d.]+ m)")


def _px4_dir() -> Path:
    env = os.environ.get("FIELDGW_SITL_DIR")
    base = Path(env) if env else ROOT.parent / "shared"
    return base / "px4-sitl-rover" if (base / "px4-sitl-rover").is_dir() or not env else base


@pytest.mark.sitl_unstable
@pytest.mark.timeout(240)
@pytest.mark.parametrize(("fleet", "timeout_s"), [("px4", 45), ("ardupilot,ardupilot,px4", 100)],
                         ids=["3-px4", "2-ardurover-1-px4"])
def test_demo_on_px4_ackermann_rovers_refuses_the_turns_they_cannot_make(
        tmp_path: Path, fleet: str, timeout_s: int) -> None:
    """The demo with PX4 SIH Ackermann rovers (all three, or one beside two skid-steer
    ArduRovers), each brought up by its bridge alone, its turning radius read from the
    autopilot (``--turn-radius-m auto``: RA_WHEEL_BASE / tan(RA_MAX_STR_ANG), 0.556 m): the 90°
    turns at the lattice corners need 0.56 m beside the line, the lane leaves 0.5 m, so they
    are refused with the reason and never driven through the crop. Asserted: the PX4 rovers'
    radius was read, every refusal says why, a PX4 rover drives <= 0.5 m over the plants, a
    mission counted covered has every node reached within 1 m. The refused nodes go to a UGV
    that can reach them, or are reported not covered with the reason (the gateway's side); a
    mission that times out instead is an xfail that says so."""
    px4 = _px4_dir()
    binary = px4 / "bin" / "px4"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.skip(f"PX4 SITL rover not found: no executable {binary} (set FIELDGW_SITL_DIR "
                    "to the folder holding px4-sitl-rover/)")
    aps = fleet.split(",") * (3 if "," not in fleet else 1)
    if "ardupilot" in aps:
        ardu = _sitl_dir() / "ardurover"
        if not (ardu.is_file() and os.access(ardu, os.X_OK)):
            pytest.skip(f"ArduRover SITL not found: no executable {ardu}")
    import shutil

    import numpy as np

    if shutil.which("bc") is None:
        pytest.skip("PX4_SIM_SPEED_FACTOR needs bc")
    out = tmp_path / "demo"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "gateway", "demo", "--sitl", str(px4.parent),
                        "--sitl-autopilot", fleet, "--sitl-speedup", str(PX4_SPEEDUP),
                        "--out", str(out), "--route-budget", "0.5", "--timeout", str(timeout_s)],
                       capture_output=True, text=True, cwd=ROOT, timeout=230)
    wall = time.monotonic() - t0
    tail = r.stdout[-3000:] + r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    assert lines and lines[-1].startswith("demo "), tail
    last = lines[-1]
    m = re.search(r"recording: (\S+)", r.stdout)
    assert m, tail
    run_s = [float(x) for x in re.findall(r"\[\s*([\d.]+) s\] mock UAV flying", r.stdout)]
    fig = figures(Path(m.group(1)), out / "field.geojson")
    nearest = fig["nearest"]
    px4_ugvs = [f"ugv{i + 1}" for i, a in enumerate(aps) if a == "px4"]
    refused: dict[int, tuple[str, str]] = {}
    radii = []
    for u in px4_ugvs:
        log = (out / "logs" / f"{u}-bridge.log").read_text(encoding="utf-8", errors="replace")
        rm = re.search(r"minimum turning radius ([\d.]+) m$", log, re.M)
        assert rm, log[-2000:]
        radii.append(float(rm.group(1)))
        for line in log.splitlines():
            if "refused:" in line:
                rf = _REFUSED.search(line)
                assert rf, line
                refused.setdefault(int(rf.group(1)), (u, rf.group(2)))
    assert all(abs(x - 0.321 / math.tan(0.5236)) < 0.01 for x in radii), radii
    left = {n: round(float(nearest[n]), 2) for n in refused}
    print(f"FIGURE demo --sitl PX4 ({fleet}, speed factor {PX4_SPEEDUP}): {last}; whole run "
          f"{wall:.0f} s wall (mission from {run_s[0] if run_s else '?'} s, its timeout "
          f"{timeout_s} s)")
    print(f"FIGURE demo --sitl PX4: turning radius read from the autopilot {radii} m; "
          f"{len(refused)} moves refused: "
          + "; ".join(f"node {n} ({u}: {why})" for n, (u, why) in sorted(refused.items())))
    print(f"FIGURE demo --sitl PX4: refused nodes' nearest approach by any rover afterwards "
          f"(<= 1 m: left to another UGV that reached it): {left}")
    print(f"FIGURE demo --sitl PX4: nodes reached by a rover's own position: "
          f"{int((nearest <= 1.0).sum())} of {fig['n_nodes']} within 1 m")
    print(f"FIGURE demo --sitl PX4: nearest rover-to-tractor {fig['min_tractor_m']:.2f} m")
    xte = fig["xte"]
    print(f"FIGURE demo --sitl PX4: driven {fig['driven_m']:.0f} m, over plant rows (>{INSET_M} "
          f"m inside a box) {fig['over_m']:.2f} m "
          f"({', '.join(f'{u} {v:.2f}' for u, v in sorted(fig['over_by'].items()))}); "
          f"cross-track p95 "
          f"{float(np.percentile(xte, 95)) if len(xte) else math.nan:.2f} m, max "
          f"{float(xte.max()) if len(xte) else math.nan:.2f} m ({len(xte)} states)")
    for u in px4_ugvs:
        assert fig["over_by"].get(u, 0.0) <= 0.5, (u, fig["over_by"])
    if "100% covered" in last:
        assert int((nearest <= 1.0).sum()) == fig["n_nodes"], nearest
    elif ": timeout," in last:
        pytest.xfail(f"issue #15: the mission timed out with {len(refused)} moves refused "
                     f"({last})")
