"""gateway.recordings.tracking: the figures of how the UGVs really drove, from a recording
written by the gateway's own recorder (states on their Zenoh channel, tracks on /obstacles)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from adapters.events import ObstacleTrack
from adapters.mcap_record import Recorder
from adapters.topics import state_key
from gateway.recordings.tracking import tracking
from planner.field import grid_field

T0 = 1_760_000_000_000_000_000
S = 1_000_000_000


def test_figures_of_a_known_drive(tmp_path: Path) -> None:
    """One 10 x 2 m box (corners (+-5, +-1)). The UGV drives the bottom edge, steps 0.5 m into
    the box and drives 5 m inside it, then back out at the far corner; a tractor stands 2 m
    below the edge. Every figure is known by hand."""
    f = grid_field(1, 1, 10, 2, 1)
    rec = Recorder.open(tmp_path, {"field_id": "t", "ugvs": "ugv1"}, start_t_ns=T0)
    path = [(-5, -1, 0.0), (0, -1, 1.0), (0, -0.5, 1.0), (5, -0.5, 1.0), (5, -1, 0.0)]
    for i in range(6):                      # the tractor, reported every second
        lat, lon = f.frame.to_geodetic(0.0, -3.0)
        rec.write_event("/obstacles", ObstacleTrack(T0 + i * S, 101, "adsb", float(lat),
                                                     float(lon), 0.0, -3.0, 0.0, 0.0), T0 + i * S)
    for i, (x, y, v) in enumerate(path):
        lat, lon = f.frame.to_geodetic(float(x), float(y))
        st = {"t_ns": T0 + i * S, "lat": float(lat), "lon": float(lon), "heading_deg": 90.0,
              "speed_mps": v, "node": None, "status": "driving" if v else "idle"}
        rec.write_zenoh("in", state_key("t", "ugv1"), json.dumps(st).encode(), T0 + i * S)
    rec.write_zenoh("in", state_key("t", "ugv1"), b"not json", T0 + 9 * S)
    rec.close()

    t = tracking(Path(rec.path), f)
    assert t.driven_m == pytest.approx(11.0, abs=1e-3)
    # 0.4 m of the step in (deeper than 0.1 m) and 4.9 m of the drive inside
    assert t.over_m == pytest.approx(5.3, abs=1e-3) and t.over_by == pytest.approx(
        {"ugv1": t.over_m})
    by_xy = {(round(float(x)), round(float(y))): float(d)
             for (x, y), d in zip(f.xy_m, t.nearest_m, strict=True)}
    assert by_xy == pytest.approx({(-5, -1): 0.0, (5, -1): 0.0, (-5, 1): 2.0, (5, 1): 1.5},
                                  abs=1e-3)
    assert t.reached(1.0) == 2
    assert sorted(t.xte_m.round(3)) == [0.0, 0.0, 0.5]   # the three moving states
    assert t.min_machine_m == pytest.approx(2.0, abs=1e-3)
    assert t.states == {"ugv1": 5} and t.skipped == 1
    assert [s for _t, s in t.modes["ugv1"]] == ["idle", "driving", "idle"]


def test_positions_before_bring_up_and_standing_are_no_driving(tmp_path: Path) -> None:
    """A rover that reports itself inside a box while its bridge still brings it up
    (``starting``: disarmed, its EKF settling; PX4's SIH rover did, 0.34 m into a row for 9 s)
    has not driven there, nor one held still whose estimate wanders 2-4 cm a state (its
    reported speed lingering at 0.1 m/s): metres driven and over the plants count from its
    first state after bring-up, and steps while it moves. Its nearest approach to the nodes
    counts every state."""
    f = grid_field(1, 1, 10, 2, 1)
    rec = Recorder.open(tmp_path, {"field_id": "t", "ugvs": "ugv1"}, start_t_ns=T0)
    path = [(-4.7, -0.7, "starting"), (-4.6, -0.7, "starting"), (-4.7, -0.6, "starting"),
            (-5, -1, "idle"), (0, -1, "driving"), (0, -0.5, "driving"),
            (0.02, -0.48, "holding"), (0.0, -0.52, "holding"), (0.03, -0.49, "holding")]
    speed = {"driving": 1.0, "holding": 0.1}
    for i, (x, y, status) in enumerate(path):
        lat, lon = f.frame.to_geodetic(float(x), float(y))
        st = {"t_ns": T0 + i * S, "lat": float(lat), "lon": float(lon), "heading_deg": 90.0,
              "speed_mps": speed.get(status, 0.0), "node": None, "status": status}
        rec.write_zenoh("in", state_key("t", "ugv1"), json.dumps(st).encode(), T0 + i * S)
    rec.close()
    t = tracking(Path(rec.path), f)
    stop = 0.02 * 2 ** 0.5                    # the step from driving into the hold counts
    assert t.driven_m == pytest.approx(5.5 + stop, abs=1e-3)   # from (-5, -1) on
    assert t.over_m == pytest.approx(0.4 + stop, abs=1e-3)     # the step in, not the jitter
    assert t.states == {"ugv1": 9}
    assert t.reached(0.5) == 1                                  # (-5, -1), by the idle state


def test_no_states_no_figures(tmp_path: Path) -> None:
    f = grid_field(1, 1)
    rec = Recorder.open(tmp_path, {"field_id": "t"}, start_t_ns=T0)
    rec.close()
    t = tracking(Path(rec.path), f)
    assert t.reached() == 0 and np.isinf(t.nearest_m).all() and t.min_machine_m == np.inf
    assert np.isnan(t.xte_p95_m()) and t.driven_m == 0.0


def test_a_machine_turning_round_between_two_reports_follows_the_lane(tmp_path: Path) -> None:
    """The demo's tractor turns round at the end of its lane (node 32, (-21.5, -0.5)) between
    two reports 0.2 s apart (15 m/s at speed factor 5: 1.5 m to the end and 1.5 m back). A
    UGV passing 0.1 m from the lane's end at that moment was 0.1 m from the tractor; linear
    between the reports put the tractor still 1.5 m short of the end (seen on the SITL
    mixed-fleet demo: 1.04 m read, the gateway's own figure 0.02 m). Between reports the
    tractor now moves along the lanes as the gateway predicts it, when that meets the next
    report; a machine that did something else (the next report elsewhere) is linear."""
    f = grid_field(4, 4)
    end_x, lane_y = -21.5, -0.5
    assert np.isclose(f.xy_m, [end_x, lane_y]).all(axis=1).any()

    def run(sub: str, x1: float, vx1: float) -> float:
        rec = Recorder.open(tmp_path / sub, {"field_id": "t", "ugvs": "ugv1"}, start_t_ns=T0)
        for t_ns, x, vx in ((T0, end_x + 1.5, -15.0), (T0 + S // 5, x1, vx1)):
            lat, lon = f.frame.to_geodetic(x, lane_y)
            rec.write_event("/obstacles", ObstacleTrack(t_ns, 101, "adsb", float(lat),
                                                         float(lon), x, lane_y, vx, 0.0), t_ns)
        lat, lon = f.frame.to_geodetic(end_x, lane_y + 0.1)
        st = {"t_ns": T0 + S // 10, "lat": float(lat), "lon": float(lon), "heading_deg": 0.0,
              "speed_mps": 1.0, "node": None, "status": "driving"}
        rec.write_zenoh("in", state_key("t", "ugv1"), json.dumps(st).encode(), T0 + S // 10)
        rec.close()
        return tracking(Path(rec.path), f).min_machine_m

    assert run("turned", end_x + 1.5, 15.0) == pytest.approx(0.1, abs=0.02)
    # reported next 1 m from where the lane says (it slowed, say): linear between the two
    assert run("other", end_x + 2.5, 0.0) == pytest.approx(np.hypot(2.0, 0.1), abs=0.02)
