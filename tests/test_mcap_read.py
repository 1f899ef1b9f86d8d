"""The reader on the mcap library: a CRC-checked recording's messages come from
``SeekingReader.iter_messages``; the same messages, in the same order, as our own scan of a
copy without its summary; size fields the library would trust are checked first."""

from __future__ import annotations

import io
import os
import struct
from pathlib import Path

import pytest
from mcap.reader import SeekingReader, make_reader

from adapters.mcap_read import open_recording
from adapters.mcap_record import Recorder
from adapters.topics import TOPIC_MAVLINK, TOPIC_PLANNER_STEP

T0 = 1_760_000_000_000_000_000


def _recording(folder: Path, n: int = 3000) -> Path:
    rec = Recorder.open(folder, {"field_id": "t"}, start_t_ns=T0, chunk_size=16 * 1024)
    for i in range(n):
        rec.write_mavlink(os.urandom(40), T0 + i * 1000)
        if i % 97 == 0:
            rec.write_event(TOPIC_PLANNER_STEP, {"step": i}, T0 + i * 1000)
        if i % 500 == 0:
            rec.flush()                   # chunks that overlap in time with nothing else
    rec.close()
    return rec.path


def test_messages_come_from_the_mcap_library(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    path = _recording(tmp_path)
    calls = []
    real = SeekingReader.iter_messages

    def spy(self: SeekingReader, *a: object, **k: object):  # type: ignore[no-untyped-def]
        calls.append(k.get("topics"))
        return real(self, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(SeekingReader, "iter_messages", spy)
    with open_recording(path, verify=True) as rec:
        assert rec.end_state.complete and rec.end_state.summary_used
        got = list(rec.messages())
        steps = list(rec.messages([TOPIC_PLANNER_STEP]))
    assert len(calls) == 2 and calls[1] == [TOPIC_PLANNER_STEP]
    with open(path, "rb") as f:
        lib = [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]
    assert got == lib and len(got) == 3000 + len(steps)
    # the same order from our own scan of a copy without summary (cut before DataEnd)
    blob = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    last = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(blob[: last.chunk_start_offset + last.chunk_length])
    with open_recording(cut) as rec:
        assert not rec.end_state.complete and not rec.end_state.summary_used
        ours = list(rec.messages())
    assert ours == got[: len(ours)] and len(ours) >= len(got) - 200


def test_unverified_files_are_read_by_our_decoder(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    path = _recording(tmp_path, 500)
    monkeypatch.setattr(SeekingReader, "iter_messages",
                        lambda *a, **k: pytest.fail("library used on unchecked chunks"))
    with open_recording(path, verify=False) as rec:
        assert sum(1 for t, _, _ in rec.messages() if t == TOPIC_MAVLINK) == 500


def test_a_flipped_chunk_length_is_corrupt_not_a_huge_allocation(tmp_path: Path) -> None:
    """The chunk's ``records`` length (its last u64 before the data) with a high byte set:
    the library's reader would try to read that many bytes from the file. Found by the
    flipped-byte property test of tests/test_mcap_record.py."""
    path = _recording(tmp_path, 800)
    blob = bytearray(path.read_bytes())
    with io.BytesIO(bytes(blob)) as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    ci = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    at = ci.chunk_start_offset + 9 + 28
    (clen,) = struct.unpack_from("<I", blob, at)
    at += 4 + clen                                    # the data length field
    blob[at + 5] ^= 0x40                              # 2^46 more bytes
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(blob))
    with open_recording(bad, verify=True) as rec:
        end = rec.end_state
        assert not end.complete and end.intact_bytes == ci.chunk_start_offset
        assert "length fields disagree" in end.error
        n = sum(1 for _ in rec.messages())
    assert 0 < n < 800


def test_a_later_attachment_of_the_same_name_wins(tmp_path: Path) -> None:
    """Recorder.add_attachment mid-run (a field the live survey rebuilt): readers take the
    last ``field.geojson``."""
    import json

    from gateway.recordings.contents import field_of
    from planner.field import grid_field

    a, b = grid_field(2, 2), grid_field(3, 3)
    rec = Recorder.open(tmp_path, {"field_id": "t"},
                        [("field.geojson", "application/geo+json",
                          json.dumps(a.to_geojson()).encode())], start_t_ns=T0)
    rec.write_mavlink(b"x", T0 + 1)
    rec.add_attachment("field.geojson", "application/geo+json",
                       json.dumps(b.to_geojson()).encode(), T0 + 2)
    rec.close()
    with pytest.raises(Exception, match="closed"):
        rec.add_attachment("x", "text/plain", b"")
    for verify in (True, False):
        with open_recording(rec.path, verify=verify) as r:
            assert [x.name for x in r.attachments()] == ["field.geojson"] * 2
            assert field_of(r).n_nodes == b.n_nodes
