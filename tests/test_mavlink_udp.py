"""The mock UAV process and the MAVLink adapter over real UDP on loopback.

The adapter (transport + decoder) runs in this process's asyncio loop, bound to port 0 on
127.0.0.1; the mock UAV is a separate ``fieldgw mock uav`` process sending to that port.
"""

from __future__ import annotations

import asyncio
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from adapters.events import Hotspot, LinkHealth, ObstacleTrack, TerrainPatch, UavState
from adapters.mavlink_codec import MavlinkDecoder, RawFrame, field_bounds_of
from adapters.mavlink_signing import key_from_passphrase
from adapters.mavlink_transport import MavlinkTransport, open_mavlink
from adapters.tracks import TrackTable
from planner.field import grid_field
from planner.scenario import ResolvedScenario, builtin_scenarios, load_scenario, resolve
from tests.procs import start, stop

GRID = "4x4"
FIELD = grid_field(4, 4)
SCALE = 8.0                       # scenario seconds per wall second
MAX_SPEED = 15.0 * SCALE          # velocities arrive in wall-clock m/s: scenario m/s x SCALE

CUSTOM = """
name = "custom"
step_s = 1.0
[[obstacles]]
id = 201
speed_mps = 2.0
points_frac = [[0.0, 0.0], [1.0, 1.0]]
end = "bounce"
emitter_type = 19
[[mud]]
polygon_m = [[-10.0, -3.0], [-6.0, -3.0], [-6.0, 1.0], [-10.0, 1.0]]
severity = 4.0
detect_step = 4
[[hotspots]]
center_frac = [0.25, 0.75]
radius_m = 4.0
weight = 2.0
[[hotspots]]
center_m = [8.0, -2.0]
radius_m = 2.5
weight = 0.5
"""


def mock_cmd(port: int, *extra: str, duration: float = 2.5, scenario: str = "none") -> list[str]:
    return [sys.executable, "-m", "gateway", "mock", "uav", "--mavlink",
            f"udpout:127.0.0.1:{port}", "--grid", GRID, "--scenario", scenario,
            "--duration", str(duration), "--time-scale", str(SCALE), *extra]


async def run_link(cmd: Callable[[int], list[str]], until_s: float, decoder: MavlinkDecoder,
                   on_tick: Callable[[int], None] | None = None) -> list[tuple[float, Any]]:
    """Bind the adapter, start the mock, collect (wall time since start, event) for until_s."""
    got: list[tuple[float, Any]] = []
    t0 = [time.monotonic()]

    def on_events(events: list[Any]) -> None:
        now = time.monotonic() - t0[0]
        got.extend((now, e) for e in events)

    tr = await open_mavlink("udpin:127.0.0.1:0", decoder, on_events)
    try:
        addr = tr.local_address
        assert addr is not None
        proc = await asyncio.to_thread(start, cmd(addr[1]), "READY uav", 30.0)
        t0[0] = time.monotonic()
        try:
            while time.monotonic() - t0[0] < until_s:
                await asyncio.sleep(0.05)
                if on_tick is not None:
                    on_tick(time.time_ns())
        finally:
            stop(proc)
    finally:
        await tr.close()
    return got


def route_samples(rs: ResolvedScenario, t_max_s: float) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    ts = np.arange(0.0, t_max_s, 0.002)
    out = {}
    for r in rs.routes:
        st = [r.state_at(float(t)) for t in ts]
        p = np.array([(o.x_m, o.y_m) if o else (np.nan, np.nan) for o in st])
        # the mock reports wall-clock velocities: scenario time runs SCALE times faster
        v = np.array([(o.vx_mps * SCALE, o.vy_mps * SCALE) if o else (np.nan, np.nan)
                      for o in st])
        out[r.track_id] = (p, v)
    return out


def check_track(ev: ObstacleTrack, samples: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
    p, v = samples[ev.track_id]
    dp = np.hypot(p[:, 0] - ev.x_m, p[:, 1] - ev.y_m)
    dv = np.hypot(v[:, 0] - ev.vx_mps, v[:, 1] - ev.vy_mps)
    ok = (dp < 0.1) & (dv < 0.05)
    assert ok.any(), (f"track {ev.track_id} at ({ev.x_m:.3f}, {ev.y_m:.3f}) v=({ev.vx_mps:.3f},"
                      f" {ev.vy_mps:.3f}) is on no point of its route (closest "
                      f"{np.nanmin(dp):.3f} m)")


def check_patches(events: list[TerrainPatch], rs: ResolvedScenario) -> None:
    assert {e.patch_id for e in events} == {m.patch_id for m in rs.mud}
    for e in events:
        m = next(m for m in rs.mud if m.patch_id == e.patch_id)
        assert e.severity == pytest.approx(m.severity)
        cx = sum(p[0] for p in m.polygon_m) / len(m.polygon_m)
        cy = sum(p[1] for p in m.polygon_m) / len(m.polygon_m)
        assert math.hypot(e.x_m - cx, e.y_m - cy) < 0.1
        assert len(e.vertices_m) == len(m.polygon_m)
        for (ax, ay), (bx, by) in zip(e.vertices_m, m.polygon_m, strict=True):
            assert math.hypot(ax - bx, ay - by) < 0.1


def scenario_run(name: str, scenario_arg: str) -> None:
    rs = resolve(load_scenario(scenario_arg), FIELD)
    dec = MavlinkDecoder(FIELD.frame, 1, field_bounds=field_bounds_of(FIELD.xy_m),
                         max_obstacle_speed_mps=MAX_SPEED)
    got = asyncio.run(run_link(lambda port: mock_cmd(port, scenario=scenario_arg), 2.8, dec))
    evs = [e for _, e in got]
    c = dec.counters()
    assert sum(v for k, v in c.items() if k != "accepted") == 0, c
    assert any(isinstance(e, LinkHealth) and e.up for e in evs)
    states = [e for e in evs if isinstance(e, UavState)]
    assert len(states) >= 15                               # 10 Hz for 2.5 s
    lo, hi = FIELD.xy_m.min(axis=0) - 0.1, FIELD.xy_m.max(axis=0) + 0.1
    assert all(lo[0] <= s.x_m <= hi[0] and lo[1] <= s.y_m <= hi[1] and
               abs(s.z_m - 30) < 0.01 for s in states)
    # every domain event comes right after its raw frame
    assert all(isinstance(evs[i - 1], RawFrame) for i, e in enumerate(evs)
               if not isinstance(e, RawFrame))
    tracks = [e for e in evs if isinstance(e, ObstacleTrack)]
    samples = route_samples(rs, 2.8 * SCALE + 2)
    assert {t.track_id for t in tracks} == {r.track_id for r in rs.routes}, name
    for r in rs.routes:
        mine = [(w, e) for w, e in got if isinstance(e, ObstacleTrack) and e.track_id == r.track_id]
        assert all(e.emitter_type == r.emitter_type for _, e in mine)
        wall_detect = r.detect_s / SCALE
        assert mine[0][0] >= wall_detect - 0.3, (name, r.track_id, mine[0][0])
        # 5 Hz from detection to the end
        assert len(mine) >= 5 * (2.5 - wall_detect) - 3, (name, r.track_id, len(mine))
    for t in tracks:
        check_track(t, samples)
    check_patches([e for e in evs if isinstance(e, TerrainPatch)], rs)
    hots = [e for e in evs if isinstance(e, Hotspot)]
    assert {h.hotspot_id for h in hots} == set(range(1, len(rs.hotspots) + 1))
    for h in hots:
        want = rs.hotspots[h.hotspot_id - 1]
        assert math.hypot(h.x_m - want.polygon_m[0][0], h.y_m - want.polygon_m[0][1]) < 0.1
        assert (h.radius_m, h.weight) == pytest.approx((want.radius_m, want.weight))


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", builtin_scenarios())
def test_builtin_scenario_over_udp(name: str) -> None:
    scenario_run(name, name)


@pytest.mark.timeout(60)
def test_custom_scenario_with_hotspots_polygon_mud_and_point_obstacles(tmp_path: Path) -> None:
    p = tmp_path / "custom.toml"
    p.write_text(CUSTOM)
    scenario_run("custom", str(p))


@pytest.mark.timeout(60)
def test_track_expires_after_ttl() -> None:
    dec = MavlinkDecoder(FIELD.frame, 1, max_obstacle_speed_mps=MAX_SPEED)
    table = TrackTable(ttl_s=1.0)
    lost: list[tuple[int, int]] = []
    last_seen: dict[int, int] = {}

    def tick(now_ns: int) -> None:
        for e in table.expire(now_ns):
            lost.append((e.track_id, now_ns))

    def cmd(port: int) -> list[str]:
        return mock_cmd(port, scenario="regular", duration=1.5)

    def on_events(events: list[Any]) -> None:
        for e in events:
            if isinstance(e, ObstacleTrack):
                table.update(e)
                last_seen[e.track_id] = e.t_ns

    async def main() -> None:
        tr = await open_mavlink("udpin:127.0.0.1:0", dec, on_events)
        try:
            addr = tr.local_address
            assert addr is not None
            proc = await asyncio.to_thread(start, cmd(addr[1]), "READY uav", 30.0)
            try:
                t0 = time.monotonic()
                while time.monotonic() - t0 < 3.5:
                    await asyncio.sleep(0.02)
                    tick(time.time_ns())
            finally:
                stop(proc)
        finally:
            await tr.close()

    asyncio.run(main())
    assert 101 in last_seen, "no track arrived"
    assert len(lost) == 1 and lost[0][0] == 101
    waited = (lost[0][1] - last_seen[101]) / 1e9
    assert 1.0 < waited < 1.3, waited
    assert table.current() == []


@pytest.mark.timeout(60)
def test_link_loss_detected_and_recovered() -> None:
    dec = MavlinkDecoder(FIELD.frame, 1, uav_timeout_s=1.5, max_obstacle_speed_mps=MAX_SPEED)
    link: list[tuple[int, LinkHealth]] = []

    def tick(now_ns: int) -> None:
        for e in dec.tick(now_ns):
            link.append((now_ns, e))

    def cmd(port: int) -> list[str]:
        return mock_cmd(port, "--pause-at", "1.0", "--pause-for", "3.0", duration=6.0)

    got = asyncio.run(run_link(cmd, 5.5, dec, tick))
    ups = [e.t_ns for _, e in got if isinstance(e, LinkHealth) and e.up]
    downs = [e.t_ns for _, e in link if not e.up]
    assert len(ups) == 2 and len(downs) == 1, (ups, downs)
    # heartbeats at 0 and (maybe) 1.0 s, pause 1.0..4.0 s: lost 1.5 s after the last one,
    # back with the first heartbeat after the pause (at 4 s)
    lost_after_s = (downs[0] - ups[0]) / 1e9
    back_after_s = (ups[1] - ups[0]) / 1e9
    assert 1.5 <= lost_after_s <= 2.8, lost_after_s
    assert 3.9 <= back_after_s <= 4.8, back_after_s
    assert ups[0] < downs[0] < ups[1]


@pytest.mark.timeout(60)
def test_signing_and_fault_switches_over_udp(tmp_path: Path) -> None:
    keyfile = tmp_path / "key"
    keyfile.write_text("field secret\n")
    key = key_from_passphrase("field secret")

    def counts(*extra: str, signed: bool = True) -> dict[str, int]:
        dec = MavlinkDecoder(FIELD.frame, 1, signing_key=key if signed else None,
                             max_obstacle_speed_mps=MAX_SPEED)
        asyncio.run(run_link(lambda p: mock_cmd(p, "--signing-key-file", str(keyfile), *extra,
                                                scenario="regular", duration=1.2), 1.4, dec))
        return dec.counters()

    ok = counts()
    assert ok["accepted"] > 15 and sum(ok.values()) == ok["accepted"], ok
    unsigned = counts("--unsigned")
    assert unsigned["accepted"] == 0 and unsigned["unsigned"] > 15, unsigned
    wrong = counts("--wrong-sysid", "9")
    assert wrong["accepted"] == 0 and wrong["wrong_sysid"] > 15, wrong
    corrupt = counts("--corrupt-share", "0.5", "--seed", "3")
    bad = corrupt["bad_crc"] + corrupt["garbage"] + corrupt["truncated"] + corrupt["bad_signature"]
    assert bad > 5 and corrupt["accepted"] > 5, corrupt


def test_port_in_use_is_one_clear_line() -> None:
    from adapters.errors import TransportError

    async def main() -> None:
        a = await MavlinkTransport("udpin:127.0.0.1:0", lambda d, t: None).open()
        try:
            port = a.local_address[1]  # type: ignore[index]
            with pytest.raises(TransportError) as ei:
                await MavlinkTransport(f"udpin:127.0.0.1:{port}", lambda d, t: None).open()
            assert f"port {port} is already in use" in str(ei.value)
        finally:
            await a.close()

    asyncio.run(main())


def test_serial_without_pyserial_or_device_is_a_clear_error() -> None:
    from adapters.errors import TransportError

    async def main() -> None:
        with pytest.raises(TransportError) as ei:
            await MavlinkTransport("serial:/dev/does-not-exist:57600", lambda d, t: None).open()
        assert "/dev/does-not-exist" in str(ei.value)

    asyncio.run(main())


def test_tcp_stream_link_round_trip() -> None:
    """tcpin and tcp URLs: a stream, frames split anywhere, decoded by receive_stream."""
    from adapters.mavlink_codec import MavlinkEncoder

    async def main() -> list[Any]:
        dec = MavlinkDecoder(FIELD.frame, 1, max_obstacle_speed_mps=MAX_SPEED)
        got: list[Any] = []
        server = await open_mavlink("tcpin:127.0.0.1:0", dec, got.extend)
        try:
            port = server.local_address[1]  # type: ignore[index]
            client = await MavlinkTransport(f"tcp:127.0.0.1:{port}", lambda d, t: None).open()
            enc = MavlinkEncoder(1)
            data = b"".join(enc.hotspot(i, FIELD.frame.lat0_deg, FIELD.frame.lon0_deg, 1, 1)
                            for i in range(1, 51))
            for i in range(0, len(data), 13):
                client.send(data[i:i + 13])
            deadline = time.monotonic() + 5
            while sum(isinstance(e, Hotspot) for e in got) < 50 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            await client.close()
        finally:
            await server.close()
        return got

    got = asyncio.run(main())
    assert [e.hotspot_id for e in got if isinstance(e, Hotspot)] == list(range(1, 51))


@pytest.mark.skipif(sys.platform == "win32", reason="needs a pseudo-terminal")
def test_serial_link_round_trip_over_a_pseudo_terminal() -> None:
    """serial:DEV:BAUD through pyserial on a real tty (the slave end of a pty): frames
    written at the master end in odd-sized pieces are decoded as a stream, and what the
    gateway sends comes out at the master end."""
    import os
    import pty
    import tty

    from adapters.mavlink_codec import MavlinkEncoder

    master, slave = pty.openpty()
    tty.setraw(slave)
    dev = os.ttyname(slave)

    async def main() -> tuple[list[Any], bytes]:
        dec = MavlinkDecoder(FIELD.frame, 1, max_obstacle_speed_mps=MAX_SPEED)
        got: list[Any] = []
        link = await open_mavlink(f"serial:{dev}:57600", dec, got.extend)
        try:
            assert link.kind == "stream"
            enc = MavlinkEncoder(1)
            data = b"".join(enc.hotspot(i, FIELD.frame.lat0_deg, FIELD.frame.lon0_deg, 1, 1)
                            for i in range(1, 31))
            for i in range(0, len(data), 17):
                os.write(master, data[i:i + 17])
                await asyncio.sleep(0)
            deadline = time.monotonic() + 5
            while sum(isinstance(e, Hotspot) for e in got) < 30 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            assert link.send(b"\xfd hello")
            await asyncio.sleep(0.05)
            back = os.read(master, 64)
        finally:
            await link.close()
        return got, back

    try:
        got, back = asyncio.run(main())
    finally:
        os.close(master)
        os.close(slave)
    assert [e.hotspot_id for e in got if isinstance(e, Hotspot)] == list(range(1, 31))
    assert back == b"\xfd hello"
