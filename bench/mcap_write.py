"""MCAP write and read rates of the recorder (adapters.mcap_record / adapters.mcap_read).

Rows: raw MAVLink frames (``Recorder.write_mavlink``), JSON events (``Recorder.write_event`` of
msgspec Structs), and reading back (``Recording.messages``). Baseline, measured in the same run:
the ``mcap`` library alone (``Writer.add_message`` of pre-encoded bytes, ``make_reader``
iter_messages). Ratio = ours / baseline rate (1.0: the wrapper costs nothing).

    python bench/mcap_write.py [--frames N] [--events N] [--dir DIR]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from adapters.events import ObstacleTrack, UavState
from adapters.mcap_read import open_recording
from adapters.mcap_record import Recorder
from adapters.topics import TOPIC_MAVLINK, TOPIC_OBSTACLES, TOPIC_UAV_STATE

FRAME_BYTES = 44          # a GLOBAL_POSITION_INT frame (MAVLink 2, unsigned) is 40 bytes


def _frames(n: int) -> list[bytes]:
    return [b"\xfd\x1c\x00\x00" + (i & 0xFFFFFFFF).to_bytes(4, "little") + os.urandom(4)
            + bytes(FRAME_BYTES - 12) for i in range(n)]


def _events(n: int) -> list[msgspec.Struct]:
    out: list[msgspec.Struct] = []
    for i in range(n):
        if i % 2:
            out.append(UavState(i, 1, 47.0 + i * 1e-7, 8.0, 30.0, i * 0.01, 2.0, 30.0,
                                0.5, 0.0, 0.0, 90.0))
        else:
            out.append(ObstacleTrack(i, i % 5, "adsb", 47.0, 8.0 + i * 1e-7, 3.0, 4.0,
                                     1.0, 0.0, 18))
    return out


def _time(fn: Callable[[], int]) -> tuple[float, int]:
    t = time.perf_counter()
    n = fn()
    return time.perf_counter() - t, n


def bench_ours_mavlink(folder: Path, frames: list[bytes]) -> tuple[float, Path]:
    rec = Recorder.open(folder / "ours", {"bench": "mavlink"})

    def run() -> int:
        t = 1_000_000_000
        w = rec.write_mavlink
        for i, f in enumerate(frames):
            w(f, t + i * 50_000)
        rec.close()
        return len(frames)

    dt, _ = _time(run)
    return dt, rec.path


def bench_raw_mavlink(folder: Path, frames: list[bytes]) -> float:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "raw.mcap", "wb") as fh:
        w = Writer(fh, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        w.start()
        cid = w.register_channel(TOPIC_MAVLINK, "mavlink", 0)

        def run() -> int:
            t = 1_000_000_000
            for i, f in enumerate(frames):
                w.add_message(cid, t + i * 50_000, f, t + i * 50_000, i)
            w.finish()
            return len(frames)

        dt, _ = _time(run)
    return dt


def bench_ours_events(folder: Path, evs: list[msgspec.Struct]) -> tuple[float, int]:
    rec = Recorder.open(folder / "ours_ev", {"bench": "events"})
    topics = [TOPIC_UAV_STATE if isinstance(e, UavState) else TOPIC_OBSTACLES for e in evs]

    def run() -> int:
        for i, (topic, e) in enumerate(zip(topics, evs, strict=True)):
            rec.write_event(topic, e, 1_000_000_000 + i)
        rec.close()
        return len(evs)

    dt, _ = _time(run)
    return dt, rec.path.stat().st_size


def bench_raw_events(folder: Path, evs: list[msgspec.Struct]) -> float:
    folder.mkdir(parents=True, exist_ok=True)
    enc = msgspec.json.Encoder()
    with open(folder / "raw_ev.mcap", "wb") as fh:
        w = Writer(fh, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        w.start()
        a = w.register_channel(TOPIC_UAV_STATE, "json", 0)
        b = w.register_channel(TOPIC_OBSTACLES, "json", 0)

        def run() -> int:
            for i, e in enumerate(evs):
                w.add_message(a if isinstance(e, UavState) else b, 1_000_000_000 + i,
                              enc.encode(e), 1_000_000_000 + i, i)
            w.finish()
            return len(evs)

        dt, _ = _time(run)
    return dt


def bench_read(path: Path) -> tuple[float, float, float, float, int]:
    """Seconds to read every message: ours (summary path, chunks unchecked: our decoder),
    the mcap library, ours on a copy without its last 1000 bytes (the streaming path a killed
    run takes), ours with ``verify=True`` (every chunk CRC-checked, then the messages from the
    library's ``SeekingReader.iter_messages``: what replay, plot and resume use)."""
    def ours(p: Path, verify: bool = False) -> int:
        with open_recording(p, verify=verify) as rec:
            return sum(1 for _ in rec.messages())

    def raw() -> int:
        with open(path, "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages())

    dt_ours, n = _time(lambda: ours(path))
    dt_raw, n_raw = _time(raw)
    assert n == n_raw, (n, n_raw)
    cut = path.with_name("cut.mcap")
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) - 1000])
    dt_scan, _ = _time(lambda: ours(cut))
    dt_verified, n_verified = _time(lambda: ours(path, verify=True))
    assert n_verified == n
    return dt_ours, dt_raw, dt_scan, dt_verified, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--events", type=int, default=50_000)
    ap.add_argument("--dir", type=Path, default=None, help="where to write (default: a temp dir)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.dir or Path(tmp)
        frames = _frames(args.frames)
        evs = _events(args.events)
        dt_raw = bench_raw_mavlink(folder / "raw", frames)
        dt_ours, path = bench_ours_mavlink(folder, frames)
        mb = sum(len(f) for f in frames) / 1e6
        dt_ev_raw = bench_raw_events(folder / "raw", evs)
        dt_ev, ev_size = bench_ours_events(folder, evs)
        ev_mb = sum(len(msgspec.json.encode(e)) for e in evs) / 1e6
        dt_read, dt_read_raw, dt_scan, dt_verified, n = bench_read(path)
        size = path.stat().st_size

        rows = [
            ("write_mavlink", args.frames / dt_ours, mb / dt_ours, args.frames / dt_raw),
            ("write_event (JSON)", args.events / dt_ev, ev_mb / dt_ev, args.events / dt_ev_raw),
            ("read messages()", n / dt_read, mb / dt_read, n / dt_read_raw),
            ("read, no summary", n / dt_scan, mb / dt_scan, n / dt_read_raw),
            ("read, verified+library", n / dt_verified, mb / dt_verified, n / dt_read_raw),
        ]
        print(f"{'operation':<22}{'msgs/s':>12}{'MB/s':>9}{'baseline msgs/s':>17}{'ratio':>7}")
        for name, rate, mbs, base in rows:
            print(f"{name:<22}{rate:>12,.0f}{mbs:>9.1f}{base:>17,.0f}{rate / base:>7.2f}")
        print(f"\nwrite_mavlink: {dt_ours / args.frames * 1e6:.2f} us/frame; at 20k frames/s "
              f"that is {20_000 * dt_ours / args.frames * 100:.1f}% of one core.")
        print(f"file: {args.frames} frames of {FRAME_BYTES} B = {mb:.1f} MB raw -> "
              f"{size / 1e6:.1f} MB on disk (zstd); JSON events {ev_mb:.1f} MB -> "
              f"{ev_size / 1e6:.1f} MB")
        print("baseline: the mcap library alone (Writer.add_message of pre-encoded bytes; "
              "make_reader().iter_messages())")


if __name__ == "__main__":
    main()
