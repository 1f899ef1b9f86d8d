"""Read a recording, complete, truncated or corrupt, without ever modifying it.

:func:`open_recording` opens the file read-only and picks one of two paths:

- **Summary intact** (footer, summary CRC and indexes good): the ``mcap`` library's seeking
  reader gives channels, counts, time span, metadata and attachments, and reads the messages
  (``iter_messages`` in log-time order, chunk CRCs checked).
- **Otherwise** (a killed run has no summary; a cut or damaged file has a bad one): a streaming
  scan from the start reads record after record, checks every chunk's CRC, and stops at the first
  record that is cut short or corrupt. The library cannot say where a cut file's intact part
  ends, so this scan is our own (it uses the library's record parsers).

Either way :attr:`Recording.end_state` says whether the file is complete or where its intact part
ends (byte offset, last good log time, error text), and :meth:`Recording.messages` yields the
messages of the intact part in log-time order. With ``verify=False`` the summary path trusts the
chunks until :meth:`Recording.messages` or :meth:`Recording.verify` reads them; a chunk found
corrupt then ends the intact part there.
"""

from __future__ import annotations

import heapq
import io
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import msgspec
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Metadata,
    Schema,
    Statistics,
)

from adapters.errors import DecodeError, RecordingError

__all__ = ["open_recording", "Recording", "ChannelInfo", "AttachmentInfo", "EndState",
           "decode_json"]

_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4          # opcode, length, summary_start, offset_start, crc
_KNOWN_OPCODES = frozenset(int(o) for o in Opcode)
_REC_HDR = struct.Struct("<BQ")
_MSG_HDR = struct.Struct("<HIQQ")         # channel_id, sequence, log_time, publish_time
_MAX_RECORD = 1 << 32


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a recording."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str           # "" when the channel has no schema
    schema_encoding: str
    schema_data: bytes
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class AttachmentInfo:
    """One attachment (a file stored whole)."""

    name: str
    media_type: str
    log_time_ns: int
    data: bytes


@dataclass(frozen=True)
class EndState:
    """Where the readable part of a recording ends.

    Attributes
    ----------
    complete : bool
        The file ends with a valid footer and summary, and no corrupt record was found.
    intact_bytes : int
        Byte offset where the intact part ends (the file size when complete): the first byte of
        the record that is cut short or corrupt.
    file_bytes : int
        The file's size.
    last_log_time_ns : int or None
        The last log time among the readable messages (None if there are none).
    error : str
        What stopped the reading ("" when complete).
    summary_used : bool
        The summary section was used (the seeking path).
    """

    complete: bool
    intact_bytes: int
    file_bytes: int
    last_log_time_ns: int | None
    error: str = ""
    summary_used: bool = False

    def describe(self) -> str:
        """One line: ``complete`` or where the intact part ends and why."""
        if self.complete:
            return f"complete ({self.file_bytes} bytes)"
        last = "none" if self.last_log_time_ns is None else str(self.last_log_time_ns)
        return (f"incomplete: intact up to byte {self.intact_bytes} of {self.file_bytes}, "
                f"last good log time {last} ns: {self.error}")


@dataclass(frozen=True)
class _ChunkRef:
    offset: int            # of the chunk record (opcode byte)
    length: int            # of the whole record
    start_ns: int
    end_ns: int


class _Corrupt(Exception):
    """A record is cut short or corrupt at ``offset``."""

    def __init__(self, offset: int, text: str) -> None:
        super().__init__(text)
        self.offset = offset
        self.text = text


def decode_json(data: bytes | memoryview, type: Any = Any) -> Any:
    """Decode one JSON message (optionally into a msgspec ``type``).

    Raises
    ------
    DecodeError
        ``bad_json`` when the bytes are not valid JSON (or not of ``type``), or nest deeper
        than the decoder's depth limit (``nested too deeply``).
    """
    try:
        return msgspec.json.decode(data, type=type)
    except (msgspec.DecodeError, msgspec.ValidationError) as e:
        raise DecodeError("bad_json", str(e)) from e
    except RecursionError:
        raise DecodeError("bad_json", "nested too deeply") from None


def _decompress(chunk: Chunk, offset: int) -> bytes:
    try:
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "":
            data = chunk.data
        elif chunk.compression == "lz4":
            import lz4.frame  # type: ignore[import-not-found]

            data = lz4.frame.decompress(chunk.data)
        else:
            raise _Corrupt(offset, f"chunk at byte {offset}: unknown compression "
                                   f"{chunk.compression!r}")
    except (zstandard.ZstdError, OverflowError) as e:
        raise _Corrupt(offset, f"chunk at byte {offset}: zstd: {e}") from e
    except ImportError as e:
        raise _Corrupt(offset, f"chunk at byte {offset}: lz4 not installed") from e
    if len(data) != chunk.uncompressed_size:
        raise _Corrupt(offset, f"chunk at byte {offset}: {len(data)} bytes uncompressed, "
                               f"header says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Corrupt(offset, f"chunk at byte {offset}: CRC mismatch")
    return data


def _chunk_records(data: bytes, offset: int) -> Iterator[tuple[int, Any]]:
    """Walk the records inside a decompressed chunk: ``(opcode, record)``; a message is
    ``(channel_id, log_time, bytes)``. Faster than building ``mcap.records.Message`` objects."""
    pos, end = 0, len(data)
    view = memoryview(data)
    while pos < end:
        if end - pos < 9:
            raise _Corrupt(offset, f"chunk at byte {offset}: record header cut at {pos}")
        op, length = _REC_HDR.unpack_from(data, pos)
        body = pos + 9
        if length > end - body:
            raise _Corrupt(offset, f"chunk at byte {offset}: record of {length} bytes overruns")
        if op == Opcode.MESSAGE:
            if length < _MSG_HDR.size:
                raise _Corrupt(offset, f"chunk at byte {offset}: short message record")
            cid, _seq, log_time, _pub = _MSG_HDR.unpack_from(data, body)
            yield op, (cid, log_time, bytes(view[body + _MSG_HDR.size: body + length]))
        elif op in (Opcode.CHANNEL, Opcode.SCHEMA):
            stream = ReadDataStream(io.BytesIO(view[body: body + length]))
            try:
                rec = Channel.read(stream) if op == Opcode.CHANNEL else Schema.read(stream)
            except (McapError, struct.error, UnicodeDecodeError) as e:
                raise _Corrupt(offset, f"chunk at byte {offset}: bad record: {e}") from e
            yield op, rec
        pos = body + length


class Recording:
    """A recording opened read-only. Build with :func:`open_recording`."""

    def __init__(self, path: Path, fh: IO[bytes], size: int) -> None:
        self.path = path
        self._fh = fh
        self._size = size
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunks: list[_ChunkRef] = []
        self._loose: list[tuple[int, int, int, bytes]] = []   # (log_time, offset, cid, data)
        self._counts: dict[int, int] = {}
        self._span: tuple[int, int] | None = None
        self._metadata: list[tuple[str, dict[str, str]]] = []
        self._attachments: list[AttachmentInfo] = []
        self._end = EndState(True, size, size, None)
        self._bad_offset: int | None = None          # first corrupt chunk found lazily
        self._verified = False
        self._reader: SeekingReader | None = None     # the mcap library's reader (summary path)
        self.warnings: list[str] = []
        """Damaged records that could be skipped (a metadata or attachment record)."""

    # ------------------------------------------------------------------ opening
    def _load_summary(self) -> bool:
        """The seeking path. False when the footer or summary is missing or damaged."""
        fh, size = self._fh, self._size
        if size < len(_MAGIC) * 2 + _FOOTER_LEN:
            return False
        fh.seek(size - len(_MAGIC))
        if fh.read(len(_MAGIC)) != _MAGIC:
            return False
        fh.seek(size - len(_MAGIC) - _FOOTER_LEN)
        raw = fh.read(_FOOTER_LEN)
        op, length = _REC_HDR.unpack_from(raw, 0)
        if op != Opcode.FOOTER or length != _FOOTER_LEN - 9:
            return False
        summary_start, _offset_start, crc = struct.unpack_from("<QQI", raw, 9)
        footer_at = size - len(_MAGIC) - _FOOTER_LEN
        if summary_start == 0 or not len(_MAGIC) < summary_start <= footer_at:
            return False
        if crc != 0:
            fh.seek(summary_start)
            region = fh.read(footer_at + _FOOTER_LEN - 4 - summary_start)
            if zlib.crc32(region) != crc:
                return False
        try:
            fh.seek(0)
            reader = SeekingReader(fh, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return False
        except (McapError, struct.error, UnicodeDecodeError, EOFError, OSError, ValueError):
            return False
        # Metadata and attachments sit in the data section, outside any CRC but their own:
        # a damaged one is skipped with a warning rather than failing the whole file.
        for mi in summary.metadata_indexes:
            self._read_indexed(mi.offset, mi.length, Opcode.METADATA, self._metadata_record)
        for ai in summary.attachment_indexes:
            self._read_indexed(ai.offset, ai.length, Opcode.ATTACHMENT, self._attachment_record)
        self._schemas = dict(summary.schemas)
        self._channels = dict(summary.channels)
        self._chunks = sorted((_ChunkRef(ci.chunk_start_offset, ci.chunk_length,
                                         ci.message_start_time, ci.message_end_time)
                               for ci in summary.chunk_indexes), key=lambda c: c.offset)
        if any(c.offset + c.length > summary_start for c in self._chunks):
            return False
        stats: Statistics = summary.statistics
        self._counts = dict(stats.channel_message_counts)
        if stats.message_count:
            self._span = (stats.message_start_time, stats.message_end_time)
        last = self._span[1] if self._span else None
        self._end = EndState(True, self._size, self._size, last, "", summary_used=True)
        self._reader = reader
        return True

    def _scan(self) -> None:
        """The streaming path: every record from the start, stop at the first bad one."""
        fh, size = self._fh, self._size
        fh.seek(len(_MAGIC))
        pos = len(_MAGIC)
        counts: dict[int, int] = {}
        lo: int | None = None
        hi: int | None = None
        error = ""
        complete = False
        in_summary = False
        data_end = pos
        while True:
            if pos == size:
                error = ("file ends without a footer (recording not closed)"
                         if pos > len(_MAGIC) else
                         "the file holds only the MCAP magic: no header, nothing recorded")
                break
            hdr = fh.read(9)
            if len(hdr) < 9:
                error = f"record header cut short at byte {pos}"
                break
            op, length = _REC_HDR.unpack(hdr)
            if op not in _KNOWN_OPCODES and op < 0x80:
                error = f"unknown opcode 0x{op:02x} at byte {pos} (corrupt)"
                break
            if length > size - pos - 9 or length > _MAX_RECORD:
                error = (f"{_opname(op)} record at byte {pos} needs {length} bytes, "
                         f"{size - pos - 9} left (cut short)")
                break
            body = fh.read(length)
            try:
                if op == Opcode.CHUNK:
                    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                    c_lo, c_hi, n = self._scan_chunk(chunk, pos, counts)
                    if n:
                        self._chunks.append(_ChunkRef(pos, 9 + length, c_lo, c_hi))
                        lo = c_lo if lo is None else min(lo, c_lo)
                        hi = c_hi if hi is None else max(hi, c_hi)
                elif op == Opcode.FOOTER:
                    if fh.read(len(_MAGIC)) != _MAGIC or pos + 9 + length + len(_MAGIC) != size:
                        error = f"footer at byte {pos} not followed by the closing magic"
                        break
                    if struct.unpack_from("<Q", body, 0)[0] == 0:      # no summary written
                        complete = True
                        pos = size
                    else:
                        error = "summary section damaged (data section intact)"
                        pos = data_end
                    break
                elif op == Opcode.DATA_END:
                    in_summary = True
                    data_end = pos + 9 + length
                elif in_summary:
                    pass                                  # summary copies: not needed here
                elif op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT,
                            Opcode.MESSAGE):
                    self._scan_loose(op, body, pos, counts)
                    if op == Opcode.MESSAGE:
                        t = self._loose[-1][0]
                        lo = t if lo is None else min(lo, t)
                        hi = t if hi is None else max(hi, t)
            except _Corrupt as e:
                if op not in (Opcode.METADATA, Opcode.ATTACHMENT):
                    error = e.text
                    break
                self.warnings.append(f"{e.text}: skipped")
            except (McapError, struct.error, UnicodeDecodeError, ValueError) as e:
                if op not in (Opcode.METADATA, Opcode.ATTACHMENT):
                    error = f"{_opname(op)} record at byte {pos}: {e}"
                    break
                # Its length held, so the records after it are still in step: skip it only.
                self.warnings.append(f"{_opname(op)} record at byte {pos} unreadable ({e}): "
                                     "skipped")
            pos += 9 + length
        self._counts = counts
        self._span = None if lo is None or hi is None else (lo, hi)
        self._end = EndState(complete, pos, size, hi, "" if complete else error,
                             summary_used=False)
        self._verified = True

    def _scan_chunk(self, chunk: Chunk, offset: int,
                    counts: dict[int, int]) -> tuple[int, int, int]:
        data = _decompress(chunk, offset)
        lo, hi, n = chunk.message_start_time, chunk.message_end_time, 0
        pending: list[tuple[int, Any]] = list(_chunk_records(data, offset))
        for op, rec in pending:                 # a corrupt chunk contributes nothing
            if op == Opcode.MESSAGE:
                cid, t, _ = rec
                if cid not in self._channels:
                    raise _Corrupt(offset, f"chunk at byte {offset}: message on unknown "
                                           f"channel {cid}")
                counts[cid] = counts.get(cid, 0) + 1
                lo = t if n == 0 else min(lo, t)
                hi = t if n == 0 else max(hi, t)
                n += 1
            elif op == Opcode.SCHEMA:
                self._schemas[rec.id] = rec
            else:
                self._channels[rec.id] = rec
        return lo, hi, n

    def _read_indexed(self, offset: int, length: int, opcode: int, parse: Any) -> None:
        self._fh.seek(offset)
        raw = self._fh.read(length)
        try:
            if len(raw) != length or length < 9 or raw[0] != opcode:
                raise ValueError("index points at no such record")
            parse(raw[9:], offset)
        except (_Corrupt, McapError, struct.error, UnicodeDecodeError, ValueError) as e:
            self.warnings.append(f"{_opname(opcode)} record at byte {offset} unreadable ({e}): "
                                 "skipped")

    def _metadata_record(self, body: bytes, offset: int) -> None:
        m = Metadata.read(ReadDataStream(io.BytesIO(body)))
        self._metadata.append((m.name, dict(m.metadata)))

    def _attachment_record(self, body: bytes, offset: int) -> None:
        a = Attachment.read(ReadDataStream(io.BytesIO(body)))
        if len(body) >= 4:
            crc = struct.unpack_from("<I", body, len(body) - 4)[0]
            if crc != 0 and zlib.crc32(body[:-4]) != crc:
                raise _Corrupt(offset, f"attachment at byte {offset}: CRC mismatch")
        self._attachments.append(AttachmentInfo(a.name, a.media_type, a.log_time, a.data))

    def _scan_loose(self, op: int, body: bytes, offset: int, counts: dict[int, int]) -> None:
        stream = ReadDataStream(io.BytesIO(body))
        if op == Opcode.SCHEMA:
            s = Schema.read(stream)
            self._schemas[s.id] = s
        elif op == Opcode.CHANNEL:
            c = Channel.read(stream)
            self._channels[c.id] = c
        elif op == Opcode.METADATA:
            self._metadata_record(body, offset)
        elif op == Opcode.ATTACHMENT:
            self._attachment_record(body, offset)
        else:
            cid, _seq, t, _pub = _MSG_HDR.unpack_from(body, 0)
            if cid not in self._channels:
                raise _Corrupt(offset, f"message at byte {offset} on unknown channel {cid}")
            counts[cid] = counts.get(cid, 0) + 1
            self._loose.append((t, offset, cid, body[_MSG_HDR.size:]))

    # ------------------------------------------------------------------ lazy corruption
    def _mark_corrupt(self, e: _Corrupt) -> None:
        if self._bad_offset is not None and self._bad_offset <= e.offset:
            return
        self._bad_offset = e.offset
        self._verified = False          # counts and span are recounted on the next query
        good = [c for c in self._chunks if c.offset < e.offset]
        last = max((c.end_ns for c in good), default=None)
        self._end = replace(self._end, complete=False, intact_bytes=e.offset,
                            last_log_time_ns=last, error=e.text)

    def _read_chunk(self, ref: _ChunkRef) -> bytes:
        self._fh.seek(ref.offset)
        raw = self._fh.read(ref.length)
        if len(raw) != ref.length or raw[0] != Opcode.CHUNK:
            raise _Corrupt(ref.offset, f"chunk at byte {ref.offset}: not a chunk record")
        try:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(memoryview(raw)[9:])))
        except (McapError, struct.error, UnicodeDecodeError, ValueError, OverflowError) as e:
            raise _Corrupt(ref.offset, f"chunk at byte {ref.offset}: {e}") from e
        # The sizes inside must describe exactly this record: the mcap library reads a chunk
        # from the file by its own length fields, and would allocate whatever they say.
        compression = chunk.compression.encode()
        at = 9 + 28 + 4 + len(compression)
        (data_len,) = struct.unpack_from("<Q", raw, at) if len(raw) >= at + 8 else (-1,)
        if data_len != len(chunk.data) or at + 8 + data_len != ref.length:
            raise _Corrupt(ref.offset, f"chunk at byte {ref.offset}: length fields disagree "
                                       f"with the record")
        return _decompress(chunk, ref.offset)

    def verify(self) -> EndState:
        """Read and CRC-check every chunk; recount from the intact part if one is corrupt."""
        if self._verified:
            return self._end
        counts: dict[int, int] = {}
        for ref in self._chunks:
            if self._bad_offset is not None and ref.offset >= self._bad_offset:
                break
            try:
                for op, rec in _chunk_records(self._read_chunk(ref), ref.offset):
                    if op == Opcode.MESSAGE:
                        counts[rec[0]] = counts.get(rec[0], 0) + 1
            except _Corrupt as e:
                self._mark_corrupt(e)
                break
        if self._bad_offset is not None:
            self._counts = counts
            good = [c for c in self._chunks if c.offset < self._bad_offset]
            self._span = ((min(c.start_ns for c in good), max(c.end_ns for c in good))
                          if good else None)
        self._verified = True
        return self._end

    # ------------------------------------------------------------------ queries
    @property
    def empty(self) -> bool:
        """Nothing was recorded: no channel, no metadata, no attachment (a file of the MCAP
        magic alone, or of the magic and a header: a run killed as it started)."""
        return not (self._channels or self._metadata or self._attachments)

    @property
    def end_state(self) -> EndState:
        """Whether the file is complete, or where its intact part ends."""
        return self._end

    def channels(self) -> list[ChannelInfo]:
        """Every channel, by id."""
        out = []
        for cid in sorted(self._channels):
            c = self._channels[cid]
            s = self._schemas.get(c.schema_id)
            out.append(ChannelInfo(c.id, c.topic, c.message_encoding,
                                   s.name if s else "", s.encoding if s else "",
                                   bytes(s.data) if s else b"", dict(c.metadata)))
        return out

    def counts(self) -> dict[str, int]:
        """Messages per topic in the intact part (channels of one topic summed)."""
        if self._bad_offset is not None and not self._verified:
            self.verify()
        out: dict[str, int] = {}
        for cid in sorted(self._channels):
            topic = self._channels[cid].topic
            out[topic] = out.get(topic, 0) + self._counts.get(cid, 0)
        return out

    def time_span(self) -> tuple[int, int] | None:
        """First and last message log time (ns) of the intact part, or None with no message."""
        if self._bad_offset is not None and not self._verified:
            self.verify()
        return self._span

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a later record of the same name wins)."""
        return {name: dict(data) for name, data in self._metadata}

    def metadata_records(self) -> list[tuple[str, dict[str, str]]]:
        """Every metadata record, in file order."""
        return [(name, dict(data)) for name, data in self._metadata]

    def attachments(self) -> list[AttachmentInfo]:
        """Every attachment, in file order."""
        return list(self._attachments)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """Yield ``(topic, log_time_ns, data)`` of the intact part in log-time order (file order
        among equal times). A corrupt chunk met on the way ends the intact part there.

        With an intact summary whose chunks were CRC-checked (``verify=True`` or after
        :meth:`verify`), the ``mcap`` library's indexed reader (``SeekingReader.iter_messages``)
        does the reading. Unchecked chunks are read by our own decoder, which bounds every size
        field by the bytes actually there (the library trusts a chunk's ``uncompressed_size``
        and would try to allocate a flipped one). Both give the same order.
        """
        wanted = None if topics is None else frozenset(topics)
        if self._reader is not None and self._verified and self._bad_offset is None:
            yield from self._library_messages(wanted)
        else:
            yield from self._own_messages(wanted)

    def _library_messages(self, wanted: frozenset[str] | None) -> Iterator[tuple[str, int, bytes]]:
        assert self._reader is not None
        n = 0
        it = self._reader.iter_messages(topics=None if wanted is None else sorted(wanted),
                                        log_time_order=True)
        while True:
            try:
                _schema, channel, message = next(it)
            except StopIteration:
                return
            except (McapError, ValueError, KeyError, EOFError, OverflowError, struct.error,
                    zstandard.ZstdError) as e:
                # A chunk is corrupt: find which (and so where the intact part ends), then go
                # on with the chunks before it, in the same order, after what was yielded.
                self._verified = False
                self.verify()
                if self._bad_offset is None:        # not a chunk we can name: end here
                    self._mark_corrupt(_Corrupt(self._size, f"unreadable message data: {e}"))
                break
            n += 1
            yield channel.topic, message.log_time, bytes(message.data)
        for k, item in enumerate(self._own_messages(wanted)):
            if k >= n:
                yield item

    def _own_messages(self, wanted: frozenset[str] | None) -> Iterator[tuple[str, int, bytes]]:
        cids = {cid for cid, c in self._channels.items() if wanted is None or c.topic in wanted}
        topic_of = {cid: c.topic for cid, c in self._channels.items()}
        # Heap of (time, file offset, index, payload): a chunk enters at its start time with
        # index -1 and is expanded when popped, so only overlapping chunks are held at once.
        heap: list[tuple[int, int, int, Any]] = []
        for ref in self._chunks:
            heap.append((ref.start_ns, ref.offset, -1, ref))
        for t, off, cid, data in self._loose:
            if cid in cids:
                heap.append((t, off, 0, (cid, data)))
        heapq.heapify(heap)
        while heap:
            t, off, idx, item = heapq.heappop(heap)
            if idx >= 0:
                cid, data = item
                yield topic_of[cid], t, data
                continue
            if self._bad_offset is not None and off >= self._bad_offset:
                continue
            try:
                records = list(_chunk_records(self._read_chunk(item), off))
            except _Corrupt as e:
                self._mark_corrupt(e)
                continue
            for i, (op, rec) in enumerate(records):
                if op == Opcode.MESSAGE and rec[0] in cids:
                    heapq.heappush(heap, (rec[1], off, i, (rec[0], rec[2])))

    def close(self) -> None:
        """Close the file handle."""
        self._fh.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _opname(op: int) -> str:
    try:
        return Opcode(op).name.lower()
    except ValueError:
        return f"opcode 0x{op:02x}"


def open_recording(path: str | os.PathLike[str], *, verify: bool = False) -> Recording:
    """Open a recording read-only, complete or not.

    Parameters
    ----------
    path : path
        The ``.mcap`` file.
    verify : bool
        Also CRC-check every chunk now when the summary is intact (the streaming path always
        does), so that :attr:`Recording.end_state`, counts and span already account for any
        corrupt chunk.

    Raises
    ------
    RecordingError
        The file does not exist, cannot be read, or is not MCAP at all (bad magic).
    """
    p = Path(path)
    try:
        fh = open(p, "rb")  # noqa: SIM115 - the Recording owns it
    except FileNotFoundError as e:
        raise RecordingError(f"{p}: no such file") from e
    except IsADirectoryError as e:
        raise RecordingError(f"{p}: is a directory, not an MCAP file") from e
    except OSError as e:
        raise RecordingError(f"{p}: cannot read: {e.strerror}") from e
    try:
        size = os.fstat(fh.fileno()).st_size
        if fh.read(len(_MAGIC)) != _MAGIC:
            raise RecordingError(f"{p}: not an MCAP file (bad magic)")
        rec = Recording(p, fh, size)
        if not rec._load_summary():
            rec = Recording(p, fh, size)
            rec._scan()
        elif verify:
            rec.verify()
    except RecordingError:
        fh.close()
        raise
    except OSError as e:
        fh.close()
        raise RecordingError(f"{p}: cannot read: {e.strerror}") from e
    return rec
