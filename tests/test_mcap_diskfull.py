"""Disk full under the Recorder: the first failed write or flush is noticed and reported (the
failing call raises RecordWriteError, ``on_error`` is called once, ``failed`` holds it), later
writes are dropped and counted, and what was flushed before stays readable, by the mcap
library's own reader as well as ours.

The real case runs on a 200 kB tmpfs (root only; skipped otherwise); the same checks run on a
file whose writes fail with ENOSPC after a byte budget."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader

from adapters.errors import RecordingError, RecordWriteError
from adapters.mcap_read import open_recording
from adapters.mcap_record import Recorder
from adapters.topics import TOPIC_MAVLINK

T0 = 1_760_000_000_000_000_000
FRAME_BYTES = 200


@contextlib.contextmanager
def _tmpfs(folder: Path, size: str = "200k") -> Iterator[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def _library_messages(path: Path) -> int:
    """Messages the mcap library's streaming reader gets before the cut (no footer)."""
    n = 0
    with open(path, "rb") as f:
        try:
            reader = NonSeekingReader(f, validate_crcs=True)
            for _s, _c, _m in reader.iter_messages(log_time_order=False):
                n += 1
        except EndOfFile:           # no footer: the library stops at the cut end
            pass
    return n


def _fill(rec: Recorder, errors: list[RecordWriteError]) -> tuple[int, int]:
    """Write incompressible frames, flushing every 10, until a write fails.
    Returns (messages flushed before the failure, messages written in all)."""
    flushed = written = 0
    rec.on_error = errors.append
    for i in range(100_000):
        frame = os.urandom(FRAME_BYTES)
        try:
            rec.write_mavlink(frame, T0 + i)
            written += 1
            if written % 10 == 0:
                rec.flush()
                flushed = written
        except RecordWriteError:
            break
    return flushed, written


def _check_after_failure(rec: Recorder, errors: list[RecordWriteError], flushed: int) -> None:
    err = rec.failed
    assert err is not None and errors == [err]                 # reported once
    assert err.errno == errno.ENOSPC and "No space left" in str(err)
    assert str(rec.path) in str(err) and "\n" not in str(err)
    # later writes: dropped and counted, no exception, no second report
    before = rec.dropped
    for i in range(5):
        rec.write_mavlink(b"x" * 10, T0 + 10**9 + i)
    rec.flush()
    rec.maybe_flush()
    assert rec.dropped == before + 5 and errors == [err]
    rec.close()                           # already failed: closes quietly
    assert errors == [err]
    size = rec.path.stat().st_size
    assert f"readable up to byte {size})" in str(err)
    with open_recording(rec.path) as r:
        end = r.end_state
        assert not end.complete and end.intact_bytes == size
        assert r.counts().get(TOPIC_MAVLINK, 0) == flushed
        assert sum(1 for _ in r.messages([TOPIC_MAVLINK])) == flushed
    assert _library_messages(rec.path) == flushed


def test_disk_full_on_a_real_tmpfs(tmp_path: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    with _tmpfs(tmp_path / "small") as folder:
        rec = Recorder.open(folder, {"field_id": "t"}, start_t_ns=T0)
        errors: list[RecordWriteError] = []
        flushed, written = _fill(rec, errors)
        assert 100 < flushed <= written < 2000        # 200 kB of 200-byte frames
        _check_after_failure(rec, errors, flushed)


class _Budget:
    """Make a Recorder's file fail with ENOSPC once ``budget`` more bytes were written,
    after a short write first (as a nearly full disk does)."""

    def __init__(self, rec: Recorder, budget: int) -> None:
        self.left = budget
        self.file = rec._stream
        self.real = self.file.write
        self.file.write = self.write  # type: ignore[method-assign]

    def write(self, data: Any) -> int:
        mv = memoryview(data).cast("B")
        if self.left <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if len(mv) > self.left:
            self.real(mv[: self.left])          # the part that fitted
            self.left = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.left -= len(mv)
        return self.real(mv)


@pytest.mark.parametrize("budget", [3_000, 50_000, 123_457])
def test_disk_full_on_a_failing_file(tmp_path: Path, budget: int) -> None:
    rec = Recorder.open(tmp_path, {"field_id": "t"}, start_t_ns=T0)
    _Budget(rec, budget)
    errors: list[RecordWriteError] = []
    flushed, _written = _fill(rec, errors)
    _check_after_failure(rec, errors, flushed)


def test_failure_found_by_the_autoflush_timer_is_reported(tmp_path: Path) -> None:
    async def main() -> tuple[Recorder, list[RecordWriteError], int]:
        rec = Recorder.open(tmp_path, {"field_id": "t"}, start_t_ns=T0,
                            flush_interval_s=0.02)
        got = asyncio.Event()
        errors: list[RecordWriteError] = []

        def on_error(e: RecordWriteError) -> None:
            errors.append(e)
            got.set()

        rec.on_error = on_error
        for i in range(20):
            rec.write_mavlink(os.urandom(FRAME_BYTES), T0 + i)
        rec.flush()
        _Budget(rec, 100)                  # the next chunk does not fit
        for i in range(20):
            rec.write_mavlink(os.urandom(FRAME_BYTES), T0 + 100 + i)   # no flush due yet
        rec.start_autoflush()
        await asyncio.wait_for(got.wait(), timeout=10)
        return rec, errors, 20

    rec, errors, flushed = asyncio.run(main())
    _check_after_failure(rec, errors, flushed)


def test_failure_at_close_is_reported_and_the_flushed_part_kept(tmp_path: Path) -> None:
    rec = Recorder.open(tmp_path, {"field_id": "t"}, start_t_ns=T0)
    errors: list[RecordWriteError] = []
    rec.on_error = errors.append
    for i in range(30):
        rec.write_mavlink(os.urandom(FRAME_BYTES), T0 + i)
    rec.flush()
    _Budget(rec, 10)
    with pytest.raises(RecordWriteError) as e:
        rec.close()
    assert errors == [e.value] and rec.closed and "finishing" in str(e.value)
    with open_recording(rec.path) as r:
        assert r.counts().get(TOPIC_MAVLINK, 0) == 30 and not r.end_state.complete
    assert _library_messages(rec.path) == 30


def test_record_write_error_is_a_recording_error() -> None:
    assert issubclass(RecordWriteError, RecordingError)
    assert RecordWriteError("x", errno.ENOSPC).errno == errno.ENOSPC


def test_without_on_error_the_next_write_raises_what_the_timer_found(tmp_path: Path) -> None:
    """The gateway wraps each recorder call and turns its RecordingError into a mission input;
    a failure the autoflush timer found (no caller) reaches it through the next write."""
    async def main() -> Recorder:
        rec = Recorder.open(tmp_path, {"field_id": "t"}, start_t_ns=T0,
                            flush_interval_s=0.02)
        rec.write_mavlink(os.urandom(FRAME_BYTES), T0)
        rec.flush()
        _Budget(rec, 10)
        rec.write_mavlink(os.urandom(FRAME_BYTES), T0 + 1)
        rec.start_autoflush()
        for _ in range(500):
            await asyncio.sleep(0.01)
            if rec.failed is not None:
                break
        return rec

    rec = asyncio.run(main())
    assert rec.failed is not None
    with pytest.raises(RecordWriteError) as e:
        rec.write_mavlink(b"x", T0 + 2)               # the next call is told, once
    assert e.value is rec.failed
    rec.write_mavlink(b"x", T0 + 3)                   # then dropped quietly
    with pytest.raises(RecordWriteError):
        rec.add_metadata("result", {"reason": "x"})   # metadata after a failure: the error
    assert rec.dropped == 2
    rec.close()
    with open_recording(rec.path) as r:
        assert r.counts().get(TOPIC_MAVLINK, 0) == 1
