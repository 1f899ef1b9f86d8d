"""Refused moves end to end, as separate processes on loopback: the gateway, the mock
ArduPilot rover behind ``fieldgw ugv-bridge --turn-radius-m 1.5`` (it refuses every 90°
turn: a 1.5 m radius needs 1.5 m beside the lattice line, the lane leaves 0.5 m) and a mock
UGV that turns on the spot. The bridge reports the radius in the rover's state; the gateway
works out up front which nodes the rover can reach (the lattice line it faces along), never
sends it anywhere else, reads any refusal from its state and never sends that node again,
and the mock UGV covers what the rover cannot reach: the mission completes (docs/zenoh.md
"Refused moves")."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from planner.field import DEFAULT_ORIGIN, grid_field
from planner.kinematics import reachable
from tests.fault_rig import FaultRig, Rec
from tests.procs import free_port

STARTS = (0, 15)


def _small_field(rig: FaultRig) -> None:
    """The rig's mission on a 2x2-box field (16 nodes) with UGVs from nodes 0 and 15, so
    one mock UGV can cover it in seconds."""
    rig.field = grid_field(2, 2, 10, 2, 1, DEFAULT_ORIGIN)
    rig.field_path.write_text(json.dumps(rig.field.to_geojson()), encoding="utf-8")
    text = rig.config_path.read_text(encoding="utf-8")
    assert "starts = [0, 24]" in text
    rig.config_path.write_text(text.replace("starts = [0, 24]", f"starts = {list(STARTS)}"),
                               encoding="utf-8")


@pytest.mark.timeout(120)
def test_a_rover_that_cannot_turn_leaves_its_nodes_to_the_mock_ugv(tmp_path: Path) -> None:
    with FaultRig(tmp_path, speedup=16.0, ugvs=("ugv1", "ugv2"), max_duration_s=60) as rig:
        _small_field(rig)
        lat, lon = (float(c) for c in rig.field.frame.to_geodetic(*rig.field.xy_m[STARTS[0]]))
        udp = free_port()
        rig.start_gateway()
        # the mock rover stands on node 0 facing east along the row; the bridge refuses every
        # turn of 90° or more
        rig._start([sys.executable, "-m", "sitl_mocks.rover", "--mavlink",
                    f"udpout:127.0.0.1:{udp}", "--start", f"{lat},{lon}", "--speed-mps", "6",
                    "--heading-deg", "90"],
                   "READY", 20)
        rig._start([sys.executable, "-m", "gateway", "ugv-bridge", "--ugv", "ugv1",
                    "--field-id", "demo", "--mavlink", f"udpin:127.0.0.1:{udp}",
                    "--zenoh-connect", rig.z_ep, "--ack-timeout-s", "0.3",
                    "--turn-radius-m", "1.5", "--arrive-m", "0.5"], "READY ugv1", 30)
        rig.start_ugv("ugv2", start_node=STARTS[1])
        rig.start_uav()
        result = rig.result(timeout=90)
        log = rig.gateway.stderr_text() if rig.gateway else ""
    assert result["reason"] == "covered" and result["exit_code"] == 0, (result, log[-3000:])
    assert result["refusals"] >= 1, result
    assert result["refused_nodes"] == {}
    assert "ugv1 turns no tighter than 1.50 m: it can reach" in log, log[-3000:]
    assert "the others go to other UGVs" in log and "never sent back" in log
    rec = Rec(rig.recordings()[-1])
    # the rover is sent only along the line it can reach from where it stood and faced
    st0 = next(st for _t, st in rec.states("ugv1")
               if st.get("status") in ("idle", "holding") and st.get("turn_radius_m"))
    reach = reachable(rig.field, STARTS[0], float(st0["heading_deg"]), 1.5, 0.5)
    assert 1 < int(reach.sum()) < rig.field.n_nodes, (st0, reach)
    sent = [wp["node"] for _t, wp in rec.waypoints("ugv1") if not wp["hold"]]
    assert sent and all(reach[v] for v in sent), (sent, np.flatnonzero(reach))
    # what the rover said, and that the gateway never sent it a refused node again
    refused: dict[int, int] = {}                 # node -> first time the gateway heard it
    for t, st in rec.states("ugv1"):
        if st.get("status") in ("idle", "holding") and str(st.get("reason", "")).startswith(
                "waypoint to node "):
            node = int(st["reason"].split()[3])
            assert "(minimum turning radius 1.50 m), the lane leaves 0.50 m" in st["reason"]
            refused.setdefault(node, t)
    for t, wp in rec.waypoints("ugv1"):
        for node, t_ref in refused.items():
            assert not (wp["node"] == node and not wp["hold"] and t > t_ref + 50_000_000), (
                f"node {node} sent to the rover again after it refused it")
    # the mock UGV covered the refused nodes
    reached = {n for _t, n in rec.arrivals("ugv2")} | {n for _t, n in rec.arrivals("ugv1")}
    assert set(refused) <= reached | set(STARTS)          # a start is covered from the start
    assert {int(v) for v in np.flatnonzero(~reach)} <= reached | {STARTS[1]}
    # the recorded refusals drive the core as they did: the whole gateway replays identically
    out = subprocess.run([sys.executable, "-m", "gateway", "replay", str(rec.path), "--check"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "identical" in out.stdout + out.stderr, out
