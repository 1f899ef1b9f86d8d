"""``fieldgw plot``: paths are what the UGVs reported, each starting where that UGV first
reported; a UGV that had not joined is never drawn at its placeholder node."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from recording_rig import FIELD_ID, T0, UGVS, nodes_xy, record_mission  # noqa: E402

from adapters.mcap_read import open_recording  # noqa: E402
from adapters.mcap_record import Recorder  # noqa: E402
from adapters.topics import TOPIC_PLANNER_STEP, state_key  # noqa: E402
from gateway.cli.plot import plot_recording, reported_tracks  # noqa: E402
from gateway.recordings.contents import field_of  # noqa: E402
from gateway.recordings.resume import load_steps  # noqa: E402


def test_paths_come_from_the_reported_states(tmp_path: Path) -> None:
    m = record_mission(tmp_path, join_step=3)
    with open_recording(m.path, verify=True) as rec:
        f = field_of(rec)
        got = reported_tracks(rec, f, T0, load_steps(rec))
    assert got.source == "states" and got.rejected == 0 and set(got.tracks) == set(UGVS)
    for ugv in UGVS:
        t, xy = got.tracks[ugv]
        want = nodes_xy(f, m.states[ugv])
        np.testing.assert_allclose(xy, want, atol=0.05)        # via lat/lon and back
        assert np.all(np.diff(t) > 0)
    # ugv3 joined late: its path starts where it first reported, not at the placeholder the
    # steps carried for it before it joined
    start = got.tracks["ugv3"][1][0]
    assert np.hypot(*(start - f.xy_m[m.states["ugv3"][0]])) < 0.05
    assert np.hypot(*(start - f.xy_m[m.placeholders["ugv3"]])) > 1.0
    assert any(s["inputs"]["positions"][2] == m.placeholders["ugv3"] for s in m.steps)


def test_bad_states_are_counted_not_drawn(tmp_path: Path) -> None:
    m = record_mission(tmp_path)
    # append hostile states to a copy: garbage, NaN, a far-away point
    rec = Recorder.open(tmp_path / "copy", {"field_id": FIELD_ID}, [
        ("field.geojson", "application/geo+json", json.dumps(m.field.to_geojson()).encode())],
        start_t_ns=T0)
    key = state_key(FIELD_ID, "ugv1")
    with open_recording(m.path) as src:
        for topic, t, data in src.messages():
            if topic == TOPIC_PLANNER_STEP:
                rec.write_encoded(topic, data, t)
            elif topic.startswith("/zenoh/in/"):
                rec.write_zenoh("in", topic[len("/zenoh/in/"):], data, t)
    for i, payload in enumerate([b"garbage", b"[" * 50_000 + b"]" * 50_000,
                                 b'{"t_ns": 1, "lat": NaN, "lon": 8, "heading_deg": 0,'
                                 b' "speed_mps": 0, "node": 1, "status": "idle"}',
                                 json.dumps({"t_ns": 1, "lat": 10.0, "lon": 10.0,
                                             "heading_deg": 0, "speed_mps": 0, "node": None,
                                             "status": "idle"}).encode()]):
        rec.write_zenoh("in", key, payload, T0 + 10**10 + i)
    rec.close()
    with open_recording(rec.path, verify=True) as r:
        f = field_of(r)
        got = reported_tracks(r, f, T0, load_steps(r))
    assert got.rejected == 3 and got.off_field == 1
    assert len(got.tracks["ugv1"][1]) == len(m.states["ugv1"])
    pngs = plot_recording(rec.path, tmp_path / "out")
    assert all(p.stat().st_size > 10_000 for p in pngs)


def test_without_states_paths_come_from_active_steps_only(tmp_path: Path) -> None:
    m = record_mission(tmp_path, join_step=4)
    rec = Recorder.open(tmp_path / "nostates", {"field_id": FIELD_ID, "ugvs": ",".join(UGVS)},
                        [("field.geojson", "application/geo+json",
                          json.dumps(m.field.to_geojson()).encode())], start_t_ns=T0)
    with open_recording(m.path) as src:
        for _topic, t, data in src.messages([TOPIC_PLANNER_STEP]):
            rec.write_encoded(TOPIC_PLANNER_STEP, data, t)
    rec.close()
    with open_recording(rec.path, verify=True) as r:
        f = field_of(r)
        got = reported_tracks(r, f, T0, load_steps(r), UGVS)
    assert got.source == "steps"
    xy3 = got.tracks["ugv3"][1]
    assert len(xy3) == len(m.steps) - 4                   # only the steps after it joined
    assert not np.any(np.all(np.isclose(xy3, f.xy_m[m.placeholders["ugv3"]]), axis=1))


def test_plot_cli_writes_both_figures(tmp_path: Path) -> None:
    from gateway.cli import main

    m = record_mission(tmp_path)
    assert main(["plot", str(m.path), "-o", str(tmp_path / "fig")]) == 0
    names = sorted(p.name for p in (tmp_path / "fig").glob("*.png"))
    assert names == [f"{m.path.stem}.png", f"{m.path.stem}_time.png"]
