"""A mock survey UAV: a real process speaking MAVLink 2 over UDP, driven by a scenario.

It flies a lawnmower survey over the field at a set altitude and reports, through the same
:class:`~adapters.mavlink_codec.MavlinkEncoder` the tests use:

- HEARTBEAT at 1 Hz and GLOBAL_POSITION_INT at 10 Hz (wall time);
- every detected obstacle of the scenario as ADSB_VEHICLE at 5 Hz (ICAO address = track id,
  the scenario's emitter type), from its detection time on;
- each mud patch (FIELD_TERRAIN_PATCH) and hotspot (FIELD_HOTSPOT) three times, a second
  apart, from its detection time on; every row box (FIELD_ROW_BOX) at start if asked.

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

__all__ = ["MockUavConfig", "MockUav", "survey_path"]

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
