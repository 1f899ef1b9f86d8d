"""``run --resume`` with a recording of another field is refused with one line; the recordings
resume opens are closed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from recording_rig import UGVS, record_mission  # noqa: E402

from adapters.errors import BadRecordError  # noqa: E402
from gateway.recordings.contents import graph_hash  # noqa: E402
from gateway.recordings.resume import planner_steps, resume_state  # noqa: E402
from planner.field import grid_field  # noqa: E402

CMD = [sys.executable, "-m", "gateway"]


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_graph_hash_tells_fields_apart() -> None:
    a, b = grid_field(3, 3), grid_field(4, 4)
    assert graph_hash(a) == graph_hash(grid_field(3, 3))
    assert graph_hash(a) != graph_hash(b)
    assert graph_hash(a) != graph_hash(grid_field(3, 3, box_l_m=11.0))   # same topology, moved


@pytest.mark.parametrize("with_hash", [True, False], ids=["hash", "older-recording"])
def test_resume_with_another_fields_recording_is_refused(tmp_path: Path,
                                                         with_hash: bool) -> None:
    m = record_mission(tmp_path, rows=4, cols=4, with_hash=with_hash)
    before = _open_fds()
    with pytest.raises(BadRecordError) as e:
        resume_state(m.path, UGVS, grid_field(3, 3))
    text = str(e.value)
    assert "\n" not in text and str(m.path) in text and "another field" in text
    assert "64 nodes" in text and "36 nodes" in text
    assert _open_fds() == before                      # the recording was closed


def test_resume_with_the_same_field_works_and_closes(tmp_path: Path) -> None:
    m = record_mission(tmp_path, rows=3, cols=3)
    before = _open_fds()
    got = resume_state(m.path, UGVS, grid_field(3, 3))
    assert _open_fds() == before
    every = {n for nodes in m.states.values() for n in nodes}
    assert every <= set(got["visited"])
    assert got["positions"] == {u: nodes[-1] for u, nodes in m.states.items()}
    steps, rec = planner_steps(m.path)
    rec.close()
    assert len(steps) == len(m.steps) and _open_fds() == before


def test_run_resume_refuses_another_field_with_one_line(tmp_path: Path) -> None:
    m = record_mission(tmp_path / "rec", rows=4, cols=4)
    (tmp_path / "f.geojson").write_text(json.dumps(grid_field(3, 3).to_geojson()))
    cfg = tmp_path / "m.toml"
    cfg.write_text('[mission]\nfield = "f.geojson"\nfield_id = "t"\n'
                   f'[record]\ndir = "{tmp_path / "runs"}"\n')
    r = subprocess.run(CMD + ["run", "--config", str(cfg), "--resume", str(m.path)],
                       capture_output=True, text=True, timeout=60)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and "another field" in lines[0] and str(m.path) in lines[0], lines
    assert "Traceback" not in r.stderr
    assert not list((tmp_path / "runs").glob("*.mcap"))


def test_a_node_on_a_rounding_boundary_is_still_the_same_field() -> None:
    """Positions are hashed rounded to 1 cm; a field written to GeoJSON and read back moves
    its nodes by ~0.05 mm, which flips the rounding of a node sitting on a half centimetre.
    The recorded field then decides (nodes within 5 cm), so resume still accepts it."""
    from dataclasses import replace

    import numpy as np

    from gateway.recordings.contents import same_graph

    g = grid_field(3, 3)
    f = replace(g, xy_m=np.asarray(g.xy_m) + 0.005)      # corners on half centimetres
    moved = replace(f, xy_m=np.asarray(f.xy_m) + 6e-5)
    assert graph_hash(moved) != graph_hash(f)
    assert graph_hash(moved).split(":")[:2] == graph_hash(f).split(":")[:2]   # same topology
    assert same_graph(graph_hash(moved), moved, f)
    assert not same_graph(graph_hash(moved), None, f)    # no recorded field: refuse
    other = grid_field(3, 3, box_l_m=11.0)
    assert not same_graph(graph_hash(other), other, f)
    assert not same_graph(graph_hash(grid_field(4, 4)), grid_field(4, 4), f)


def test_resume_accepts_its_field_read_back_from_geojson(tmp_path: Path) -> None:
    """A surveyed mission resumes on the field of its own attachment (GeoJSON round trip)."""
    from adapters.mcap_read import open_recording
    from gateway.recordings.contents import field_of

    m = record_mission(tmp_path)
    with open_recording(m.path) as rec:
        back = field_of(rec)
    got = resume_state(m.path, UGVS, back)
    assert got["visited"]
