"""MAVLink ingest: frames/s decoded from memory and over UDP loopback, with the loss.

    python bench/mavlink_ingest.py [--seconds 2] [--rates 5000,20000,40000] [--garbage-seconds 6]

1. Memory: ``MavlinkDecoder.receive_datagram`` on GLOBAL_POSITION_INT / ADSB_VEHICLE frames
   against pymavlink's ``MAVLink.parse_buffer`` (with a fresh parser state per datagram).
2. UDP loopback: a sender process offers one frame per datagram at each rate; the adapter's own
   asyncio transport + decoder receive them, and every event is handed on to a consumer (a
   ``TrackTable`` update / a list). Baseline: pymavlink's ``mavutil.mavlink_connection('udpin:')``
   with its ``recv_match`` loop on the same stream.
3. Garbage: a 10 Hz position stream with 50 random garbage datagrams a second; the share of
   positions each receiver gets.

Target: >= 20,000 frames/s over UDP with no loss while the events are handed on.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from adapters.events import ObstacleTrack, UavState  # noqa: E402
from adapters.mavlink_codec import MavlinkDecoder, MavlinkEncoder  # noqa: E402
from adapters.mavlink_dialect import load_dialect  # noqa: E402
from adapters.mavlink_transport import open_mavlink  # noqa: E402
from adapters.tracks import TrackTable  # noqa: E402
from planner.field import grid_field  # noqa: E402

FIELD = grid_field(4, 4)
FRAME = FIELD.frame


def frames(n: int, kind: str = "mix") -> list[bytes]:
    enc = MavlinkEncoder(1)
    rng = random.Random(1)
    out = []
    for i in range(n):
        lat, lon = FRAME.to_geodetic(rng.uniform(-20, 20), rng.uniform(-5, 5))
        if kind == "gpi" or (kind == "mix" and i % 2 == 0):
            out.append(enc.global_position_int(float(lat), float(lon), 30, 30, 1, 2, 0, 90, i))
        else:
            out.append(enc.adsb_vehicle(100 + i % 7, float(lat), float(lon), 0, 2, 1, 18))
    return out


# ------------------------------------------------------------------------------------ memory


def bench_memory(n: int = 200_000) -> None:
    fr = frames(1000)
    dec = MavlinkDecoder(FRAME, 1)
    t = time.perf_counter()
    for i in range(n):
        dec.receive_datagram(fr[i % 1000], i)
    ours = n / (time.perf_counter() - t)
    dec_noraw = MavlinkDecoder(FRAME, 1, emit_raw=False)
    t = time.perf_counter()
    for i in range(n):
        dec_noraw.receive_datagram(fr[i % 1000], i)
    ours_noraw = n / (time.perf_counter() - t)
    mav = load_dialect().MAVLink(None)
    mav.robust_parsing = True
    t = time.perf_counter()
    for i in range(n):
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = 8
        mav.parse_buffer(fr[i % 1000])
    base = n / (time.perf_counter() - t)
    print("\n1. decode from memory (GLOBAL_POSITION_INT + ADSB_VEHICLE, one frame per datagram)")
    print(f"   {'decoder':<46}{'frames/s':>12}{'ratio':>8}")
    print(f"   {'pymavlink MAVLink.parse_buffer (baseline)':<46}{base:>12,.0f}{1.0:>8.2f}")
    print(f"   {'MavlinkDecoder -> events + RawFrame':<46}{ours:>12,.0f}{ours / base:>8.2f}")
    print(f"   {'MavlinkDecoder -> events only':<46}{ours_noraw:>12,.0f}{ours_noraw / base:>8.2f}")


# ------------------------------------------------------------------------------------ sender


def sender_main(port: int, rate: float, count: int, garbage_rate: float, seed: int) -> None:
    """Offer ``count`` frames at ``rate``/s (plus garbage datagrams at ``garbage_rate``/s)."""
    fr = frames(2000, "gpi")
    rng = random.Random(seed)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
    dst = ("127.0.0.1", port)
    time.sleep(0.3)
    t0 = time.perf_counter()
    sent = 0
    next_garbage = 0.0
    while sent < count:
        now = time.perf_counter() - t0
        due = min(int(now * rate) + 1, count)
        while sent < due:
            try:
                s.sendto(fr[sent % len(fr)], dst)
            except OSError:
                time.sleep(0.0001)
                continue
            sent += 1
        if garbage_rate:
            while next_garbage <= now:
                s.sendto(rng.randbytes(rng.randint(1, 280)), dst)
                next_garbage += 1.0 / garbage_rate
        if rate < 2000:
            time.sleep(min(0.2 / rate, 0.01))
    print(f"{sent} {time.perf_counter() - t0:.3f}", flush=True)


def start_sender(port: int, rate: float, count: int, garbage_rate: float = 0.0
                 ) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, __file__, "--role", "send", "--port", str(port),
                             "--rate", str(rate), "--count", str(count),
                             "--garbage-rate", str(garbage_rate)],
                            stdout=subprocess.PIPE, text=True, start_new_session=True)


def finish(p: subprocess.Popen[str]) -> float:
    out, _ = p.communicate(timeout=120)
    return float(out.split()[1])


# ------------------------------------------------------------------------------------ receivers


async def _ours(rate: float, count: int, garbage_rate: float = 0.0) -> tuple[int, float]:
    dec = MavlinkDecoder(FRAME, 1)
    table = TrackTable()
    handed: list[object] = []
    got = [0]

    def on_events(events: list[object]) -> None:
        for e in events:
            if isinstance(e, UavState):
                got[0] += 1
                handed.append(e)
            elif isinstance(e, ObstacleTrack):
                table.update(e)
        if len(handed) > 10_000:
            handed.clear()

    tr = await open_mavlink("udpin:127.0.0.1:0", dec, on_events)
    port = tr.local_address[1]  # type: ignore[index]
    p = start_sender(port, rate, count, garbage_rate)
    try:
        while p.poll() is None:
            await asyncio.sleep(0.05)
        last, quiet = got[0], time.monotonic()
        while time.monotonic() - quiet < 0.3:
            await asyncio.sleep(0.05)
            if got[0] != last:
                last, quiet = got[0], time.monotonic()
        dt = finish(p)
    finally:
        if p.poll() is None:
            p.kill()
        await tr.close()
    return got[0], dt


def ours(rate: float, count: int, garbage_rate: float = 0.0) -> tuple[int, float]:
    return asyncio.run(_ours(rate, count, garbage_rate))


def mavutil_baseline(rate: float, count: int, garbage_rate: float = 0.0) -> tuple[int, float]:
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    p = start_sender(port, rate, count, garbage_rate)
    got = 0
    try:
        idle_since = None
        while True:
            m = conn.recv_match(blocking=True, timeout=0.3)
            if m is None:
                if p.poll() is not None:
                    if idle_since is None:
                        idle_since = time.monotonic()
                    elif time.monotonic() - idle_since > 0.3:
                        break
                continue
            idle_since = None
            if m.get_type() == "GLOBAL_POSITION_INT":
                got += 1
        dt = finish(p)
    finally:
        if p.poll() is None:
            p.kill()
        conn.close()
    return got, dt


def bench_udp(rates: list[int], seconds: float, flood_count: int = 100_000) -> None:
    print(f"\n2. UDP loopback, one GLOBAL_POSITION_INT per datagram, {seconds:g} s per rate "
          "(events handed on)")
    print(f"   {'offered/s':>10}  {'receiver':<28}{'received':>10}{'loss':>9}{'frames/s':>11}"
          f"{'vs mavutil':>12}")
    print("   (frames/s = received / sending time; offered 1,000,000 = unpaced sender, 100,000 "
          "frames: the ceiling)")
    for r in rates:
        n = int(r * seconds) if r < 1_000_000 else flood_count
        b_got, b_dt = mavutil_baseline(r, n)
        o_got, o_dt = ours(r, n)
        for name, got, dt in (("pymavlink mavutil (baseline)", b_got, b_dt),
                              ("fieldgw adapter", o_got, o_dt)):
            ratio = got / b_got if b_got else float("inf")
            print(f"   {r:>10,}  {name:<28}{got:>10,}{(n - got) / n:>9.2%}{got / dt:>11,.0f}"
                  f"{ratio:>12.2f}")


def bench_garbage(seconds: float) -> None:
    n = int(10 * seconds)
    print(f"\n3. 10 Hz position stream + 50 garbage datagrams/s for {seconds:g} s ({n} positions)")
    b_got, _ = mavutil_baseline(10, n, 50)
    o_got, _ = ours(10, n, 50)
    print(f"   {'pymavlink mavutil (baseline)':<30}{b_got:>6}/{n} = {b_got / n:.0%}")
    print(f"   {'fieldgw adapter':<30}{o_got:>6}/{n} = {o_got / n:.0%}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="per offered rate (2)")
    ap.add_argument("--rates", default="5000,20000,40000")
    ap.add_argument("--garbage-seconds", type=float, default=6.0)
    ap.add_argument("--memory-frames", type=int, default=200_000)
    ap.add_argument("--no-flood", action="store_true",
                    help="skip the unpaced run that shows the ceiling")
    ap.add_argument("--role", default="bench", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--garbage-rate", type=float, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == "send":
        sender_main(a.port, a.rate, a.count, a.garbage_rate, 5)
        return
    print(f"mavlink_ingest: python {sys.version.split()[0]}, {os.cpu_count()} cpus, "
          f"rmem_max {Path('/proc/sys/net/core/rmem_max').read_text().strip()} B")
    bench_memory(a.memory_frames)
    logging.getLogger("adapters.mavlink_codec").setLevel(logging.ERROR)
    rates = [int(x) for x in a.rates.split(",")]
    bench_udp(rates + ([] if a.no_flood else [1_000_000]), a.seconds, flood_count=100_000)
    bench_garbage(a.garbage_seconds)


if __name__ == "__main__":
    main()
