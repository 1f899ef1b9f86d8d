"""A mock survey UAV: a real process speaking MAVLink 2 over UDP, driven by a scenario.

It flies a lawnmower survey over the field at a set altitude and reports, through the same
:class:`~adapters.mavlink_codec.MavlinkEncoder` the tests use:

- HEARTBEAT at 1 Hz and GLOBAL_POSITION_INT at 10 Hz (wall time);
- every detected obstacle of the scenario as ADSB_VEHICLE at 5 Hz (ICAO address = track id,
  the scenario's emitter type), from its detection time on;
- each mud patch (FIELD_TERRAIN_PATCH) and hotspot (FIELD_HOTSPOT) three times, a second
  apart, from its detection time on; every row box (FIELD_ROW_BOX) at start if asked;
- with ``survey`` on, a row survey as a detector reports it (:func:`survey_schedule`):
  every row as FIELD_ROW_BOX in lawnmower order with corner jitter, duplicates from
  overlapping passes (under the same or a new row id), low-confidence false boxes, and a
  share of rows missed on the first pass; FIELD_SURVEY_STATUS once a second and, three times,
  ``done`` at the end of the pass. The missed rows are found on a second pass (survey id 2)
  that starts ``survey_repass_s`` after the first ends, with its own ``done``; with
  ``survey_repass_s = 0`` they are never reported. Seeded: the same seed, the same survey.

Scenario time runs ``time_scale`` times faster than wall time; rates and fault windows are in
wall seconds. Fault switches: drop or corrupt a share of frames, pause the link, send from a
wrong system id, send unsigned frames although a key is given.
"""

from __future__ import annotations

import math
import random
import socket
import sys
import time
from dataclasses import dataclass
from typing import TextIO

import numpy as np

from adapters.mavlink_codec import MavlinkEncoder
from planner.field import Field
from planner.scenario import ResolvedScenario

__all__ = ["MockUavConfig", "MockUav", "survey_path", "survey_schedule", "SurveyItem"]

_HEARTBEAT_S = 1.0
_POSITION_S = 0.1
_TRACK_S = 0.2
_REPEAT_S = 1.0
_REPEATS = 3
_TICK_S = 0.005


@dataclass(frozen=True)
class MockUavConfig:
    """Settings of the mock UAV (the ``fieldgw mock uav`` flags)."""

    host: str = "127.0.0.1"
    port: int = 14550
    sysid: int = 1
    compid: int = 1
    signing_key: bytes | None = None
    altitude_m: float = 30.0
    rows_at_start: bool = False
    time_scale: float = 1.0
    duration_s: float | None = None
    drop_share: float = 0.0
    corrupt_share: float = 0.0
    pause_at_s: float | None = None
    pause_for_s: float = 0.0
    wrong_sysid: int | None = None
    unsigned: bool = False
    survey_speed_mps: float = 5.0
    swath_m: float = 10.0
    seed: int = 0
    survey: bool = False
    survey_jitter_m: float = 0.1
    survey_miss: float = 0.1
    survey_dup: float = 0.3
    survey_false: float = 0.1
    survey_rows_per_s: float = 20.0
    survey_start_s: float = 1.0
    survey_repass_s: float = 5.0


@dataclass(frozen=True)
class SurveyItem:
    """One report of the mock's survey: a row box or a status, at a wall time."""

    wall_s: float
    kind: str                                   # "row" or "status"
    row_id: int = 0
    corners_m: tuple[tuple[float, float], ...] = ()
    confidence: float = 0.0
    true_row: int | None = None                 # the field's row it shows (None: a false box)
    survey_id: int = 1
    rows_total: int = 0
    rows_sent: int = 0
    done: bool = False


_STATUS_S = 1.0
_DONE_REPEATS = 3
_DONE_GAP_S = 0.3
_DUP_ID_OFFSET = 100_000
_FALSE_ID_OFFSET = 200_000


def _lawnmower_order(f: Field) -> list[int]:
    """Box indices as a UAV flying east-west passes meets them (top first)."""
    c = np.array([np.mean(b.corners_m, axis=0) for b in f.boxes])
    rows: list[list[int]] = []
    for i in np.argsort(-c[:, 1], kind="stable"):
        if rows and abs(c[rows[-1][0], 1] - c[i, 1]) < 0.5:
            rows[-1].append(int(i))
        else:
            rows.append([int(i)])
    out: list[int] = []
    for k, r in enumerate(rows):
        r.sort(key=lambda i: c[i, 0], reverse=bool(k % 2))
        out += r
    return out


def survey_schedule(f: Field, cfg: MockUavConfig) -> list[SurveyItem]:
    """The mock's whole survey, in wall-time order (pure: seeded by ``cfg.seed``).

    Pass 1 reports every row not missed (share ``survey_miss``), each with probability
    ``survey_dup`` once more (half of those under a new row id, as a detector that numbers
    each image afresh) and with probability ``survey_false`` a false box of confidence
    0.05..0.45 near it. Pass 2 (``survey_repass_s`` > 0) reports the missed rows.
    """
    rng = random.Random(cfg.seed * 7919 + 1)
    dt = 1.0 / cfg.survey_rows_per_s
    items: list[SurveyItem] = []

    def jitter(corners: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        j = cfg.survey_jitter_m
        pts = [(x + rng.gauss(0.0, j), y + rng.gauss(0.0, j)) for x, y in corners]
        k = rng.randrange(4)                       # detectors start the ring anywhere
        return tuple(pts[k:] + pts[:k])

    def false_box(near: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        cx, cy = np.mean(near, axis=0)
        cx += rng.uniform(-6.0, 6.0)
        cy += rng.uniform(-2.0, 2.0)
        L, W, a = rng.uniform(1.0, 8.0), rng.uniform(0.5, 2.5), rng.uniform(0.0, math.pi)
        u = (math.cos(a) * L / 2, math.sin(a) * L / 2)
        v = (-math.sin(a) * W / 2, math.cos(a) * W / 2)
        return ((cx + u[0] + v[0], cy + u[1] + v[1]), (cx - u[0] + v[0], cy - u[1] + v[1]),
                (cx - u[0] - v[0], cy - u[1] - v[1]), (cx + u[0] - v[0], cy + u[1] - v[1]))

    def run_pass(survey_id: int, boxes: list[int], t: float, first: bool) -> float:
        sent = 0
        next_status = t
        total = 0 if first else len(boxes)
        for i in boxes:
            b = f.boxes[i]
            reports = [(b.row_id, b.corners_m, i)]
            if first and rng.random() < cfg.survey_dup:
                rid = b.row_id if rng.random() < 0.5 else _DUP_ID_OFFSET + b.row_id
                reports.append((rid, b.corners_m, i))
            for rid, corners, true_row in reports:
                items.append(SurveyItem(t, "row", rid, jitter(corners),
                                        round(rng.uniform(0.6, 1.0), 3), true_row, survey_id))
                sent += 1
                t += dt
            if first and rng.random() < cfg.survey_false:
                items.append(SurveyItem(t, "row", _FALSE_ID_OFFSET + len(items),
                                        false_box(b.corners_m), round(rng.uniform(0.05, 0.45), 3),
                                        None, survey_id))
                sent += 1
                t += dt
            if t >= next_status:
                items.append(SurveyItem(t, "status", survey_id=survey_id, rows_total=total,
                                        rows_sent=sent))
                next_status = t + _STATUS_S
        for k in range(_DONE_REPEATS):
            items.append(SurveyItem(t + k * _DONE_GAP_S, "status", survey_id=survey_id,
                                    rows_total=total, rows_sent=sent, done=True))
        return t + _DONE_REPEATS * _DONE_GAP_S

    order = _lawnmower_order(f)
    missed = [i for i in order if rng.random() < cfg.survey_miss]
    seen = [i for i in order if i not in set(missed)]
    end = run_pass(1, seen, cfg.survey_start_s, True)
    if missed and cfg.survey_repass_s > 0:
        run_pass(2, missed, end + cfg.survey_repass_s, False)
    items.sort(key=lambda it: it.wall_s)
    return items


def survey_path(f: Field, swath_m: float = 10.0) -> np.ndarray:
    """A lawnmower path over the field's bounding box: east-west passes ``swath_m`` apart."""
    lo = f.xy_m.min(axis=0)
    hi = f.xy_m.max(axis=0)
    n = max(int(math.ceil((hi[1] - lo[1]) / swath_m)), 1)
    ys = np.linspace(hi[1], lo[1], n + 1)
    pts = []
    for i, y in enumerate(ys):
        a, b = (lo[0], hi[0]) if i % 2 == 0 else (hi[0], lo[0])
        pts += [(a, y), (b, y)]
    return np.array(pts, dtype=float)


class MockUav:
    """The mock's state and schedule; :meth:`frames_due` is pure, :meth:`run` does the I/O.

    Parameters
    ----------
    field : Field
        The field it surveys (its frame converts ENU to lat/lon).
    scenario : ResolvedScenario
        What it sees.
    cfg : MockUavConfig
        Rates, faults and the link.
    """

    def __init__(self, field: Field, scenario: ResolvedScenario, cfg: MockUavConfig) -> None:
        self.field = field
        self.scenario = scenario
        self.cfg = cfg
        key = None if cfg.unsigned else cfg.signing_key
        sysid = cfg.sysid if cfg.wrong_sysid is None else cfg.wrong_sysid
        self.enc = MavlinkEncoder(sysid, cfg.compid, key)
        self.rng = random.Random(cfg.seed)
        self.path = survey_path(field, cfg.swath_m)
        seg = np.hypot(*np.diff(self.path, axis=0).T)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._next = {"hb": 0.0, "pos": 0.0, "trk": 0.0}
        self._sent_mud = [0] * len(scenario.mud)
        self._next_mud = [0.0] * len(scenario.mud)
        self._sent_hot = [0] * len(scenario.hotspots)
        self._next_hot = [0.0] * len(scenario.hotspots)
        self._rows_rounds = 0
        self._next_rows = 0.0
        self.survey = survey_schedule(field, cfg) if cfg.survey else []
        self._survey_next = 0
        self.sent = 0
        self.dropped = 0

    # -------------------------------------------------------------- geometry

    def _geo(self, x: float, y: float) -> tuple[float, float]:
        lat, lon = self.field.frame.to_geodetic(x, y)
        return float(lat), float(lon)

    def uav_state(self, t_s: float) -> tuple[float, float, float, float]:
        """x, y, vx, vy of the UAV on its survey (back and forth along the path)."""
        L = float(self._cum[-1])
        if L <= 0:
            p = self.path[0]
            return float(p[0]), float(p[1]), 0.0, 0.0
        s = (self.cfg.survey_speed_mps * t_s) % (2 * L)
        sign = 1.0
        if s > L:
            s, sign = 2 * L - s, -1.0
        i = min(int(np.searchsorted(self._cum, s, side="right")) - 1, len(self.path) - 2)
        a, b = self.path[i], self.path[i + 1]
        d = b - a
        n = float(np.hypot(*d)) or 1.0
        p = a + d / n * (s - self._cum[i])
        v = d / n * self.cfg.survey_speed_mps * sign
        return float(p[0]), float(p[1]), float(v[0]), float(v[1])

    # -------------------------------------------------------------- schedule

    def frames_due(self, wall_s: float) -> list[bytes]:
        """The frames to send at ``wall_s`` seconds after start (advances the schedule)."""
        c = self.cfg
        t_s = wall_s * c.time_scale
        out: list[bytes] = []
        nx = self._next
        if wall_s >= nx["hb"]:
            out.append(self.enc.heartbeat())
            nx["hb"] += _HEARTBEAT_S
        if c.rows_at_start and self._rows_rounds < _REPEATS and wall_s >= self._next_rows:
            for b in self.field.boxes:
                out.append(self.enc.row_box(b.row_id, [self._geo(x, y) for x, y in b.corners_m],
                                            1.0))
            self._rows_rounds += 1
            self._next_rows += _REPEAT_S
        while self._survey_next < len(self.survey) and \
                self.survey[self._survey_next].wall_s <= wall_s:
            out.append(self._survey_frame(self.survey[self._survey_next]))
            self._survey_next += 1
        if wall_s >= nx["pos"]:
            x, y, vx, vy = self.uav_state(t_s)
            vx, vy = vx * c.time_scale, vy * c.time_scale
            lat, lon = self._geo(x, y)
            heading = math.degrees(math.atan2(vx, vy)) % 360.0
            out.append(self.enc.global_position_int(
                lat, lon, self.field.frame.alt0_m + c.altitude_m, c.altitude_m, vx, vy, 0.0,
                heading, int(wall_s * 1000)))
            nx["pos"] += _POSITION_S
        if wall_s >= nx["trk"]:
            for r in self.scenario.routes:
                o = r.detected_state(t_s)
                if o is None:
                    continue
                lat, lon = self._geo(o.x_m, o.y_m)
                # velocities in wall-clock m/s: scenario time runs time_scale times faster
                out.append(self.enc.adsb_vehicle(r.track_id, lat, lon, self.field.frame.alt0_m,
                                                 o.vx_mps * c.time_scale,
                                                 o.vy_mps * c.time_scale, r.emitter_type,
                                                 f"M{r.track_id}"))
            nx["trk"] += _TRACK_S
        for i, (m, d) in enumerate(zip(self.scenario.mud, self.scenario.mud_detect_s,
                                       strict=True)):
            if t_s + 1e-9 >= d and self._sent_mud[i] < _REPEATS and wall_s >= self._next_mud[i]:
                out.append(self._patch_frame(m.patch_id, m.polygon_m, m.severity))
                self._sent_mud[i] += 1
                self._next_mud[i] = wall_s + _REPEAT_S
        for i, h in enumerate(self.scenario.hotspots):
            if self._sent_hot[i] < _REPEATS and wall_s >= self._next_hot[i]:
                cx, cy = h.polygon_m[0]
                lat, lon = self._geo(cx, cy)
                out.append(self.enc.hotspot(i + 1, lat, lon, h.radius_m, h.weight))
                self._sent_hot[i] += 1
                self._next_hot[i] = wall_s + _REPEAT_S
        return out

    def _survey_frame(self, it: SurveyItem) -> bytes:
        if it.kind == "status":
            return self.enc.survey_status(it.survey_id, it.rows_total, it.rows_sent, it.done)
        return self.enc.row_box(it.row_id, [self._geo(x, y) for x, y in it.corners_m],
                                it.confidence)

    def _patch_frame(self, pid: int, poly: tuple[tuple[float, float], ...],
                     severity: float) -> bytes:
        xs = [p[0] for p in poly]
        ys = [p[1] for p in poly]
        cx, cy = sum(xs) / len(xs), sum(ys) / len(ys)
        radius = max(math.hypot(x - cx, y - cy) for x, y in poly)
        verts = [self._geo(x, y) for x, y in poly] if 3 <= len(poly) <= 8 else []
        lat, lon = self._geo(cx, cy)
        return self.enc.terrain_patch(pid, lat, lon, radius, severity, verts)

    # -------------------------------------------------------------- faults and I/O

    def _paused(self, wall_s: float) -> bool:
        c = self.cfg
        return c.pause_at_s is not None and c.pause_at_s <= wall_s < c.pause_at_s + c.pause_for_s

    def _mangle(self, frame: bytes) -> bytes | None:
        c = self.cfg
        if c.drop_share and self.rng.random() < c.drop_share:
            return None
        if c.corrupt_share and self.rng.random() < c.corrupt_share:
            b = bytearray(frame)
            i = self.rng.randrange(1, len(b))
            b[i] ^= self.rng.randrange(1, 256)
            return bytes(b)
        return frame

    def run(self, out: TextIO = sys.stdout) -> int:
        """Send until the duration ends (or forever); returns the exit code."""
        c = self.cfg
        sock = socket.socket(socket.AF_INET6 if ":" in c.host else socket.AF_INET,
                             socket.SOCK_DGRAM)
        target = (c.host, c.port)
        sysid = c.sysid if c.wrong_sysid is None else c.wrong_sysid
        print(f"READY uav sysid={sysid} target={c.host}:{c.port}", file=out, flush=True)
        t0 = time.monotonic()
        try:
            while True:
                wall = time.monotonic() - t0
                if c.duration_s is not None and wall >= c.duration_s:
                    break
                frames = self.frames_due(wall)
                if not self._paused(wall):
                    for fr in frames:
                        m = self._mangle(fr)
                        if m is None:
                            self.dropped += 1
                            continue
                        try:
                            sock.sendto(m, target)
                            self.sent += 1
                        except OSError:      # nobody listening yet (ICMP), buffer full
                            self.dropped += 1
                time.sleep(_TICK_S)
        except KeyboardInterrupt:
            pass
        finally:
            sock.close()
        print(f"uav: sent {self.sent} frames, dropped {self.dropped}", file=sys.stderr)
        return 0
