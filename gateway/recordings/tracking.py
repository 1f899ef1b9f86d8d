"""How the UGVs really drove: their own reported positions in a recording against the field.

A bridge's UGV state carries the autopilot's own position (``GLOBAL_POSITION_INT``), and the
gateway records every state it receives (``/zenoh/in/<prefix>/ugv/<ugv>/state``) and every
machinery track (``/obstacles``). From those and the field file this module measures, as the
issue #15 figures ask (docs/rover-bridge.md, "The demo on SITL"):

- each node's nearest approach by any UGV's own position (a node "reached within 1 m");
- metres driven over the plants: the UGVs' paths inside the row boxes, deeper than
  ``inset_m`` (the lattice lines along the rows are the boxes' own long sides, so a UGV that
  drives them exactly is on the edge, not over the plants), and metres driven: both while
  moving (the reported ground speed above ``moving_mps`` at either end of a step) and from a
  UGV's first state after its bring-up (``connecting``, ``starting``). A rover standing still
  is not driving: its autopilot's position estimate wanders about it (PX4's SIH rover, held,
  0.1 m about for a minute, its reported speed lingering at 0.1-0.3 m/s, 0.02 m a state:
  metres of "path"; before bring-up it reported itself 0.34 m into a row box for 9 s);
- cross-track error while moving: the distance to the nearest lattice line (a line of nodes
  of equal x or equal y in the field's frame: meaningful on fields whose rows run east, as
  the demo's and the grid fields do);
- the nearest a UGV came to the machinery: its position against the track's position at the
  same time, between two reports less than 2 s apart (unknown otherwise): along the lanes
  from the earlier report by its velocity, as the gateway predicts it
  (:func:`planner.weights.predict_obstacle`, turning round at the end of a row), when that
  prediction meets the later report within 0.5 m; else linear between them. Linear alone cut
  the corner where the demo's tractor turns round between two reports (0.2 s at speed
  factor 5, 3 m of lane): a PX4 rover crossing the lane's end as the tractor turned there
  read 1.04 m off, the gateway's own figure 0.02 m.

It reads the recording through :func:`adapters.mcap_read.open_recording`; records that do not
decode (another version, garbage) are skipped and counted, never fatal. Used by
``bench/sitl_mission.py`` and ``tests/test_sitl_demo.py``.
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adapters.mcap_read import open_recording
from planner.field import Field
from planner.model import Obstacle, Params
from planner.weights import predict_obstacle

__all__ = ["Tracking", "tracking", "INSET_M", "MOVING_MPS"]

#: a position this deep inside a row box is over the plants
INSET_M = 0.1
#: moving: the UGV's own reported ground speed above this (m/s)
MOVING_MPS = 0.3
#: a UGV's statuses while its bridge brings the autopilot up (not yet driving)
_BRINGUP = frozenset({"connecting", "starting"})
#: a gap of more than this between two track reports: the machine's position is unknown
_TRACK_GAP_NS = 2_000_000_000
#: the lane prediction from one report is used between it and the next when it meets the
#: next this close (m); else linear between them
_PREDICT_AGREES_M = 0.5


@dataclass(frozen=True)
class Tracking:
    """The figures of one recording (see the module doc)."""

    n_nodes: int
    nearest_m: np.ndarray                 # (V,) nearest approach to each node, inf if none
    over_m: float                         # metres driven over the plants, all UGVs
    over_by: dict[str, float]             # the same per UGV
    driven_m: float                       # metres driven, all UGVs
    xte_m: np.ndarray                     # cross-track errors of the states while moving
    min_machine_m: float                  # nearest UGV-to-machinery distance (inf: none)
    states: dict[str, int]                # states with a position, per UGV
    skipped: int = 0                      # records that did not decode
    modes: dict[str, list[tuple[int, str]]] = field(default_factory=dict)  # (t_ns, status)

    def reached(self, within_m: float = 1.0) -> int:
        """Nodes some UGV's own position came within ``within_m`` of."""
        return int((self.nearest_m <= within_m).sum())

    def xte_p95_m(self) -> float:
        return float(np.percentile(self.xte_m, 95)) if len(self.xte_m) else math.nan


def _interp(ts: list[int], xs: list[tuple[float, float, float, float]], t: int,
            f: Field | None = None, p: Params | None = None) -> tuple[float, float] | None:
    """The machine's position at ``t`` between its reports (None outside them): along the
    lanes from the earlier one (``f`` given) when that meets the later one, else linear."""
    i = bisect.bisect_left(ts, t)
    if i == 0 or i >= len(ts):
        return None
    t0, t1 = ts[i - 1], ts[i]
    if t1 - t0 > _TRACK_GAP_NS:
        return None
    (x0, y0, vx, vy), (x1, y1, _vx, _vy) = xs[i - 1], xs[i]
    if f is not None and p is not None and (vx or vy):
        o = Obstacle(0, x0, y0, vx, vy)
        end = predict_obstacle(f, o, (t1 - t0) / 1e9, p)
        if math.hypot(end.x_m - x1, end.y_m - y1) <= _PREDICT_AGREES_M:
            q = predict_obstacle(f, o, (t - t0) / 1e9, p)
            return q.x_m, q.y_m
    a = (t - t0) / max(1, t1 - t0)
    return x0 + a * (x1 - x0), y0 + a * (y1 - y0)


def tracking(rec_path: Path, f: Field, inset_m: float = INSET_M,
             moving_mps: float = MOVING_MPS, params: Params | None = None) -> Tracking:
    """Measure how the UGVs drove in the recording ``rec_path`` of a mission on field ``f``.

    Parameters
    ----------
    rec_path : Path
        The mission's MCAP file.
    f : Field
        The field the mission ran on (its frame converts the UGVs' latitude/longitude).
    inset_m : float
        Depth inside a row box from which a position is over the plants.
    moving_mps : float
        States faster than this count for the cross-track error, and a step between two
        states for metres driven (and over the plants) when either is.
    params : Params, optional
        The planner parameters for the machines' lane prediction between their reports
        (default ``Params()``: the snapping and speed limits are what it uses).

    Returns
    -------
    Tracking
    """
    import shapely
    from shapely.geometry import LineString, Polygon

    rec = open_recording(rec_path)
    tracks: dict[int, tuple[list[int], list[tuple[float, float, float, float]]]] = {}
    prm = params if params is not None else Params()
    paths: dict[str, list[tuple[int, float, float, float]]] = {}
    up: dict[str, int] = {}                  # per UGV: states before its bring-up ended
    modes: dict[str, list[tuple[int, str]]] = {}
    skipped = 0
    try:
        for topic, t_ns, data in rec.messages():
            if topic != "/obstacles" and not (topic.startswith("/zenoh/in/")
                                              and topic.endswith("/state")):
                continue
            try:
                d = json.loads(data)
                if topic == "/obstacles":
                    if d.get("type") == "ObstacleTrack":
                        ts, xs = tracks.setdefault(int(d["track_id"]), ([], []))
                        ts.append(t_ns)
                        xs.append((float(d["x_m"]), float(d["y_m"]),
                                   float(d.get("vx_mps") or 0.0), float(d.get("vy_mps") or 0.0)))
                    continue
                ugv = topic.split("/")[-2]
                status = str(d.get("status"))
                m = modes.setdefault(ugv, [])
                if not m or m[-1][1] != status:
                    m.append((t_ns, status))
                lat, lon = float(d.get("lat") or 0.0), float(d.get("lon") or 0.0)
                if lat == 0.0 and lon == 0.0:
                    continue                      # no fix yet
                x, y = (float(v) for v in f.frame.to_enu(lat, lon))
                pts = paths.setdefault(ugv, [])
                if ugv not in up and status not in _BRINGUP:
                    up[ugv] = len(pts)
                pts.append((t_ns, x, y, float(d.get("speed_mps") or 0.0)))
            except (ValueError, TypeError, KeyError, AttributeError):
                skipped += 1
    finally:
        rec.close()
    xs_lat = np.unique(np.round(f.xy_m[:, 0], 6))
    ys_lat = np.unique(np.round(f.xy_m[:, 1], 6))
    plants = shapely.union_all([Polygon(b.corners_m).buffer(-inset_m) for b in f.boxes])
    nearest = np.full(f.n_nodes, np.inf)
    over_m, driven_m, xte, min_machine = 0.0, 0.0, [], math.inf
    over_by: dict[str, float] = {}
    for ugv, pts in paths.items():
        p = np.array([(x, y) for _t, x, y, _v in pts])
        d2 = np.hypot(f.xy_m[:, None, 0] - p[None, :, 0], f.xy_m[:, None, 1] - p[None, :, 1])
        nearest = np.minimum(nearest, d2.min(axis=1))
        over_by[ugv] = 0.0
        k0 = up.get(ugv, len(p))
        speed = np.array([sp for _t, _x, _y, sp in pts])
        for i in range(k0, len(p) - 1):
            if max(speed[i], speed[i + 1]) <= moving_mps:
                continue                  # standing: its estimate wanders, it does not drive
            seg = LineString(p[i:i + 2])
            driven_m += seg.length
            over_by[ugv] += float(seg.intersection(plants).length)
        over_m += over_by[ugv]
        for t, x, y, v in pts:
            if v > moving_mps:
                xte.append(min(float(np.abs(xs_lat - x).min()), float(np.abs(ys_lat - y).min())))
            for ts, xy in tracks.values():
                q = _interp(ts, xy, t, f, prm)
                if q is not None:
                    min_machine = min(min_machine, math.hypot(q[0] - x, q[1] - y))
    return Tracking(n_nodes=f.n_nodes, nearest_m=nearest, over_m=over_m, over_by=over_by,
                    driven_m=driven_m, xte_m=np.array(xte), min_machine_m=min_machine,
                    states={u: len(v) for u, v in paths.items()}, skipped=skipped, modes=modes)
