"""The hostile MAVLink flood of issue #12, as a reusable sender (a function and a process).

A sender with the UAV's system id and signing off sends, one phase after another:

``adsb``
    ``ADSB_VEHICLE`` (emitter 18, a service surface vehicle) with ``n_icao`` distinct ICAO
    addresses, each at a random point of the field and a random slow velocity; the addresses
    are cycled for ``adsb_s`` seconds so that every one is refreshed (stays alive) while it
    lasts.
``bad``
    ``FIELD_TERRAIN_PATCH`` and ``FIELD_HOTSPOT`` of radius 0, 1e9, -5, NaN and Inf, a hotspot
    of weight 1e30, and discs of radius 9 km (within the old 10 km limit, far beyond any
    field), ``n_bad_ids`` distinct ids of each, on the field.
``far``
    Positions far off the field: ``ADSB_VEHICLE`` and ``CAMERA_TRACKING_GEO_STATUS`` 1 km,
    100 km and half a world away (``n_icao`` distinct ids), and the UAV's own
    ``GLOBAL_POSITION_INT`` 100 km away.

::

    frames = flood_phases(field, sysid=1)          # {"adsb": [...], "bad": [...], "far": [...]}
    sent = send_flood(port, field, rate_hz=5000)   # blocking; returns counts per phase
    proc = start(flood_cmd(port, field_path), "READY flood")   # as its own process

    python -m tests.hostile_mavlink --port 14550 --field field.geojson [--phases adsb,bad,far]

The process prints ``READY flood``, then ``PHASE <name> <t_s>`` as each phase starts (seconds
since READY) and ``SENT {json}`` at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import socket
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from adapters.mavlink_codec import ADSB_EMITTER_SERVICE_SURFACE, MavlinkEncoder
from planner.field import Field

__all__ = ["flood_phases", "adsb_frames", "bad_frames", "far_frames", "many_frames", "send_flood",
           "flood_cmd", "BAD_RADII", "BAD_WEIGHTS", "PHASES"]

PHASES = ("adsb", "bad", "far")
#: The radii of the issue, and a disc within the old 10 km limit but far beyond any field.
BAD_RADII = (0.0, 1e9, -5.0, math.nan, math.inf, 9000.0)
#: Hotspot weights (with a valid radius).
BAD_WEIGHTS = (1e30, 0.0, -1.0, math.nan, math.inf)


def _points(field: Field, n: int, rng: random.Random) -> list[tuple[float, float]]:
    xs, ys = field.xy_m[:, 0], field.xy_m[:, 1]
    x0, x1, y0, y1 = float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())
    out = []
    for _ in range(n):
        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
        lat, lon = field.frame.to_geodetic(x, y)
        out.append((float(lat), float(lon)))
    return out


def adsb_frames(field: Field, sysid: int = 1, n_icao: int = 10_000, seed: int = 12,
                first_icao: int = 0x100000) -> list[bytes]:
    """One ADSB_VEHICLE each of ``n_icao`` distinct addresses, on the field, 0..2 m/s."""
    rng = random.Random(seed)
    enc = MavlinkEncoder(sysid, 1)
    alt = field.frame.alt0_m
    out = []
    for k, (lat, lon) in enumerate(_points(field, n_icao, rng)):
        a = rng.uniform(0, 2 * math.pi)
        v = rng.uniform(0.0, 2.0)
        out.append(enc.adsb_vehicle(first_icao + k, lat, lon, alt, v * math.sin(a),
                                    v * math.cos(a), ADSB_EMITTER_SERVICE_SURFACE))
    return out


def bad_frames(field: Field, sysid: int = 1, n_bad_ids: int = 50, seed: int = 13,
               first_id: int = 70_000) -> list[bytes]:
    """Terrain patches and hotspots of every radius in :data:`BAD_RADII` and hotspots of every
    weight in :data:`BAD_WEIGHTS`, ``n_bad_ids`` distinct ids of each, centred on the field.
    Sent as raw dialect messages (the encoder refuses NaN and Inf)."""
    rng = random.Random(seed)
    enc = MavlinkEncoder(sysid, 1)
    d = enc.dialect
    pts = _points(field, n_bad_ids, rng)
    out = []
    pid = first_id
    for r in BAD_RADII:
        for lat, lon in pts:
            la, lo = round(lat * 1e7), round(lon * 1e7)
            out.append(enc.pack(d.MAVLink_field_terrain_patch_message(
                pid, la, lo, r, 3.0, 0, [0] * 8, [0] * 8)))
            out.append(enc.pack(d.MAVLink_field_hotspot_message(pid, la, lo, r, 5.0)))
            pid += 1
    for w in BAD_WEIGHTS:
        for lat, lon in pts:
            la, lo = round(lat * 1e7), round(lon * 1e7)
            out.append(enc.pack(d.MAVLink_field_hotspot_message(pid, la, lo, 3.0, w)))
            pid += 1
    return out


def far_frames(field: Field, sysid: int = 1, n_icao: int = 10_000, seed: int = 14,
               first_icao: int = 0x200000) -> list[bytes]:
    """ADSB_VEHICLE and camera tracks 1 km, 100 km and ~half a world off the field, and the
    UAV's own position 100 km away."""
    rng = random.Random(seed)
    enc = MavlinkEncoder(sysid, 1)
    lat0, lon0 = field.frame.lat0_deg, field.frame.lon0_deg
    alt = field.frame.alt0_m
    offsets_deg = (0.01, 1.0, 80.0)             # ~1 km, ~100 km, far away
    out = []
    for k in range(n_icao):
        off = offsets_deg[k % len(offsets_deg)]
        lat = max(-89.0, min(89.0, lat0 + rng.choice((-1, 1)) * off * rng.uniform(0.9, 1.0)))
        lon = ((lon0 + rng.choice((-1, 1)) * off + 180.0) % 360.0) - 180.0
        out.append(enc.adsb_vehicle(first_icao + k, lat, lon, alt, 0.5, 0.0,
                                    ADSB_EMITTER_SERVICE_SURFACE))
        if k % 10 == 0:
            out.append(enc.camera_tracking_geo_status(1 + (k // 10) % 6, lat, lon, alt, 0.5, 0.0))
            out.append(enc.global_position_int(lat0 + 1.0, lon0, alt + 30.0, 30.0))
    return out


def many_frames(field: Field, sysid: int = 1, n_ids: int = 10_000, seed: int = 15,
                first_id: int = 200_000) -> list[bytes]:
    """Valid terrain patches and hotspots (radius 3 m, severity 3, weight 5) on the field,
    ``n_ids`` distinct ids of each: not part of the issue's flood, the same attack on the
    id tables."""
    rng = random.Random(seed)
    enc = MavlinkEncoder(sysid, 1)
    out = []
    for k, (lat, lon) in enumerate(_points(field, n_ids, rng)):
        out.append(enc.terrain_patch(first_id + k, lat, lon, 3.0, 3.0))
        out.append(enc.hotspot(first_id + k, lat, lon, 3.0, 5.0))
    return out


def flood_phases(field: Field, sysid: int = 1, n_icao: int = 10_000, n_bad_ids: int = 50
                 ) -> dict[str, list[bytes]]:
    """The frames of every phase (see the module docstring), by phase name (``many`` is
    extra: valid patches and hotspots of 10,000 distinct ids, not sent by default)."""
    return {"adsb": adsb_frames(field, sysid, n_icao), "bad": bad_frames(field, sysid, n_bad_ids),
            "far": far_frames(field, sysid, n_icao), "many": many_frames(field, sysid)}


def _send_paced(sock: socket.socket, target: tuple[str, int], frames: Sequence[bytes],
                rate_hz: float, seconds: float | None, counts: dict[str, int], name: str) -> None:
    """Send ``frames`` in order at ``rate_hz``, cycling them for ``seconds`` (None: once)."""
    t0 = time.monotonic()
    i = 0
    total = len(frames) if seconds is None else None
    while True:
        el = time.monotonic() - t0
        if total is not None and i >= total:
            return
        if seconds is not None and el >= seconds:
            return
        due = int(el * rate_hz) + 1
        if total is not None:
            due = min(due, total)
        while i < due:
            try:
                sock.sendto(frames[i % len(frames)], target)
                counts[name] += 1
            except OSError:
                counts["errors"] += 1
            i += 1
        time.sleep(0.002)


def send_flood(port: int, field: Field, sysid: int = 1, rate_hz: float = 5000.0,
               phases: Iterable[str] = PHASES, adsb_s: float = 10.0, n_icao: int = 10_000,
               n_bad_ids: int = 50, host: str = "127.0.0.1",
               on_phase: Any = None) -> dict[str, int]:
    """Send the flood to ``host:port`` (blocking); the number of frames sent per phase.

    ``adsb`` cycles its addresses for ``adsb_s`` seconds; ``bad`` and ``far`` are sent once.
    ``on_phase(name)`` is called as each phase starts.
    """
    frames = flood_phases(field, sysid, n_icao, n_bad_ids)
    counts = {p: 0 for p in frames} | {"errors": 0}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for ph in phases:
            if ph not in frames:
                raise ValueError(f"unknown phase {ph!r} (one of {', '.join(frames)})")
            if on_phase is not None:
                on_phase(ph)
            _send_paced(sock, (host, port), frames[ph], rate_hz,
                        adsb_s if ph == "adsb" else None, counts, ph)
    finally:
        sock.close()
    return counts


def flood_cmd(port: int, field_path: Path | str, phases: Iterable[str] = PHASES,
              rate_hz: float = 5000.0, adsb_s: float = 10.0, sysid: int = 1,
              n_icao: int = 10_000) -> list[str]:
    """The command line of the flood process (``python -m tests.hostile_mavlink ...``), e.g.
    for :func:`tests.procs.start` with the ready line ``READY flood``."""
    return [sys.executable, "-m", "tests.hostile_mavlink", "--port", str(port), "--field",
            str(field_path), "--sysid", str(sysid), "--rate-hz", str(rate_hz), "--phases",
            ",".join(phases), "--adsb-s", str(adsb_s), "--n-icao", str(n_icao)]


def _main(argv: Sequence[str] | None = None) -> int:
    from planner.field import load_field

    p = argparse.ArgumentParser(prog="python -m tests.hostile_mavlink",
                                description="the hostile MAVLink flood of issue #12")
    p.add_argument("--port", type=int, required=True, help="the gateway's UDP port (127.0.0.1)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--field", required=True, type=Path)
    p.add_argument("--sysid", type=int, default=1, help="the UAV's system id")
    p.add_argument("--rate-hz", type=float, default=5000.0)
    p.add_argument("--phases", default=",".join(PHASES))
    p.add_argument("--adsb-s", type=float, default=10.0)
    p.add_argument("--n-icao", type=int, default=10_000)
    p.add_argument("--n-bad-ids", type=int, default=50)
    a = p.parse_args(argv)
    field = load_field(a.field)
    t0 = time.monotonic()
    print("READY flood", flush=True)
    sent = send_flood(a.port, field, a.sysid, a.rate_hz, a.phases.split(","), a.adsb_s,
                      a.n_icao, a.n_bad_ids, a.host,
                      on_phase=lambda ph: print(f"PHASE {ph} {time.monotonic() - t0:.3f}",
                                                flush=True))
    print("SENT " + json.dumps({**sent, "seconds": round(time.monotonic() - t0, 2)}), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(_main())
