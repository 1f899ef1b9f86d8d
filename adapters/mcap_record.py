"""Record one gateway run to one MCAP file.

One :class:`Recorder` writes one file, ``fieldgw-YYYYmmdd-HHMMSS.mcap`` (UTC start time; ``-1``,
``-2``... appended when the name is taken), opened with exclusive create so an existing file is
never overwritten or truncated. Chunks are zstd-compressed with CRCs. The open chunk is finalized
and handed to the OS at least every ``flush_interval_s`` (0.5 s by default), so a run killed with
SIGKILL stays readable up to its last half second; the file is fsynced every ``fsync_interval_s``
(off the event loop when :meth:`Recorder.start_autoflush` runs on one) and at :meth:`close`.

Channels (docs/mcap.md):

- ``/mavlink/in``: message encoding ``mavlink``, no schema; one raw MAVLink frame per message.
- ``/uav/state``, ``/obstacles``, ``/terrain``, ``/rows``, ``/hotspots`` (present from the start,
  see :data:`EVENT_TOPICS`), ``/planner/step`` and any other event topic: ``json`` with the JSON
  schema of the msgspec type (``msgspec.json.schema``), named ``fieldgw.<Type>``.
- ``/zenoh/in/<key>``, ``/zenoh/out/<key>``: ``json``, no schema; the payload exactly as sent;
  channel metadata ``zenoh_key`` and ``direction``.
- ``/viz/field``, ``/viz/obstacles``: ``json``, schema ``foxglove.GeoJSON`` (jsonschema).
- ``/viz/ugv/<ugv>``: ``json``, schema ``foxglove.LocationFix`` (jsonschema).
- ROS 2 topics of the robots the gateway hosts (``/ugv1/goal_pose``, ``/ugv1/odom``...,
  :meth:`Recorder.write_ros2`): ``cdr``, schema ``pkg/msg/Type`` (``ros2msg``), as
  rosbag2 writes them (:func:`adapters.ros2_record.ros2_channel`).

Metadata ``mission`` holds the caller's mission dict plus versions; ``resumed_from`` (see
:meth:`Recorder.link_previous`) names the recording a resumed run continues.

Threading: a Recorder is single-threaded. The gateway calls it from its asyncio loop thread only;
:meth:`Recorder.start_autoflush` schedules the periodic flush on that same loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno as _errno
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import IO, Any

import msgspec
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from adapters import events
from adapters.errors import EncodeError, RecordingError, RecordWriteError
from adapters.topics import (
    METADATA_MISSION,
    METADATA_RESUMED_FROM,
    TOPIC_HOTSPOTS,
    TOPIC_MAVLINK,
    TOPIC_OBSTACLES,
    TOPIC_ROWS,
    TOPIC_TERRAIN,
    TOPIC_UAV_STATE,
    TOPIC_VIZ_FIELD,
    TOPIC_VIZ_OBSTACLES,
    VIZ_UGV_PREFIX,
    is_gateway_topic,
    viz_ugv_topic,
    zenoh_topic,
)

__all__ = [
    "Recorder",
    "recording_name",
    "geojson_message",
    "location_fix_message",
    "GEOJSON_SCHEMA",
    "LOCATION_FIX_SCHEMA",
    "TOPIC_MAVLINK",
    "TOPIC_VIZ_FIELD",
    "TOPIC_VIZ_OBSTACLES",
    "VIZ_UGV_PREFIX",
    "EVENT_TOPICS",
]

log = logging.getLogger(__name__)

EVENT_TOPICS: dict[str, Any] = {
    TOPIC_UAV_STATE: events.UavState | events.LinkHealth,
    TOPIC_OBSTACLES: events.ObstacleTrack | events.ObstacleLost,
    TOPIC_TERRAIN: events.TerrainPatch,
    TOPIC_ROWS: events.RowBox,
    TOPIC_HOTSPOTS: events.Hotspot,
}
"""The decoded-event topics and the msgspec type (or union) each channel's schema describes."""

# The official Foxglove JSON schemas (foxglove/foxglove-sdk, schemas/jsonschema/*.json, MIT),
# trimmed of their optional lineage/metadata/colour fields.
GEOJSON_SCHEMA: dict[str, Any] = {
    "title": "foxglove.GeoJSON",
    "description": "GeoJSON data for annotating maps",
    "type": "object",
    "properties": {
        "geojson": {"type": "string", "description": "GeoJSON data encoded as a UTF-8 string"},
    },
    "required": ["geojson"],
}

LOCATION_FIX_SCHEMA: dict[str, Any] = {
    "title": "foxglove.LocationFix",
    "description": "A navigation satellite fix for any Global Navigation Satellite System",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of the message",
        },
        "frame_id": {"type": "string", "description": "Frame for the sensor."},
        "latitude": {"type": "number", "description": "Latitude in degrees"},
        "longitude": {"type": "number", "description": "Longitude in degrees"},
        "altitude": {"type": "number", "description": "Altitude in meters"},
        "position_covariance": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 9,
            "maxItems": 9,
            "description": "Position covariance (m^2), ENU, row-major.",
        },
        "position_covariance_type": {
            "title": "foxglove.PositionCovarianceType",
            "oneOf": [
                {"title": "UNKNOWN", "const": 0},
                {"title": "APPROXIMATED", "const": 1},
                {"title": "DIAGONAL_KNOWN", "const": 2},
                {"title": "KNOWN", "const": 3},
            ],
        },
        "heading": {
            "type": "number",
            "description": "Heading (yaw angle), in radians, measured clockwise from north",
        },
    },
    "required": ["timestamp", "frame_id", "latitude", "longitude", "altitude",
                 "position_covariance", "position_covariance_type"],
}

_ANY_OBJECT_SCHEMA: dict[str, Any] = {"type": "object"}
_ZERO_COV = (0.0,) * 9
_NAME_FMT = "fieldgw-%Y%m%d-%H%M%S"
_MAX_SUFFIX = 10_000

_json = msgspec.json.Encoder()


def _pkg_version(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def recording_name(start_t_ns: int, suffix: int = 0) -> str:
    """File name of a recording started at ``start_t_ns`` (UTC wall clock, ns since the epoch).

    >>> recording_name(0), recording_name(0, 2)
    ('fieldgw-19700101-000000.mcap', 'fieldgw-19700101-000000-2.mcap')
    """
    stem = time.strftime(_NAME_FMT, time.gmtime(start_t_ns // 1_000_000_000))
    return f"{stem}-{suffix}.mcap" if suffix else f"{stem}.mcap"


def geojson_message(geojson: Mapping[str, Any] | str) -> bytes:
    """Encode a ``foxglove.GeoJSON`` JSON message (the GeoJSON travels as a string field)."""
    text = geojson if isinstance(geojson, str) else _json.encode(geojson).decode()
    return _json.encode({"geojson": text})


def location_fix_message(frame_id: str, lat_deg: float, lon_deg: float, alt_m: float,
                         t_ns: int, heading_deg: float | None = None) -> bytes:
    """Encode a ``foxglove.LocationFix`` JSON message (covariance unknown)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    msg: dict[str, Any] = {
        "timestamp": {"sec": max(sec, 0), "nsec": nsec},
        "frame_id": frame_id,
        "latitude": float(lat_deg),
        "longitude": float(lon_deg),
        "altitude": float(alt_m),
        "position_covariance": _ZERO_COV,
        "position_covariance_type": 0,
    }
    if heading_deg is not None:
        msg["heading"] = math.radians(heading_deg)
    return _json.encode(msg)


def _metadata_value(key: str, value: object) -> str:
    if isinstance(value, str):
        return value
    try:
        return _json.encode(value).decode()
    except (TypeError, msgspec.EncodeError) as e:
        raise EncodeError(f"metadata {key!r}: cannot encode {type(value).__name__}") from e


def _type_name(tp: Any) -> str:
    args = getattr(tp, "__args__", None)
    if args:
        return "|".join(a.__name__ for a in args)
    return str(tp.__name__)


class _CheckedFile:
    """The recording's file, unbuffered: every ``write`` reaches the OS completely or raises
    (a short write, as a nearly full disk gives, is retried; ENOSPC and every other error
    propagates at once), and ``tell`` counts the bytes the OS accepted. The mcap Writer
    already buffers in memory and writes whole records."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._pos = 0
        self.closed = False

    def write(self, data: bytes | bytearray | memoryview) -> int:
        mv = memoryview(data).cast("B")
        total = len(mv)
        while mv:
            n = os.write(self._fd, mv)
            if n <= 0:
                raise OSError(_errno.ENOSPC, os.strerror(_errno.ENOSPC))
            self._pos += n
            mv = mv[n:]
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fileno(self) -> int:
        return self._fd

    def truncate(self, size: int) -> None:
        os.ftruncate(self._fd, size)
        self._pos = min(self._pos, size)
        os.lseek(self._fd, self._pos, os.SEEK_SET)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            os.close(self._fd)


def _create_exclusive(folder: Path, start_t_ns: int) -> tuple[Path, IO[bytes]]:
    for suffix in range(_MAX_SUFFIX):
        path = folder / recording_name(start_t_ns, suffix)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0),
                         0o644)
        except FileExistsError:
            continue
        except OSError as e:
            raise RecordingError(f"{path}: cannot create recording: {e.strerror}") from e
        return path, _CheckedFile(fd)  # type: ignore[return-value]
    raise RecordingError(f"{folder}: {_MAX_SUFFIX} recordings already named for this second")


class Recorder:
    """Writes one run to one MCAP file. Open with :meth:`Recorder.open`.

    Single-threaded: call every method from one thread (the gateway's asyncio loop thread).

    Write failures (disk full): the first failed write, flush or fsync, on whichever path
    finds it (a ``write_*`` call, :meth:`flush`, the autoflush timer, the periodic fsync,
    :meth:`close`), makes the recorder *failed*: :attr:`failed` holds the
    :class:`~adapters.errors.RecordWriteError`, ``on_error`` (if set) is called once with it
    on the loop thread, and the file is cut back to the end of the last complete flush so that
    everything flushed before stays readable (no footer: readers report it as cut there). The
    call that found the failure raises the error too; when the timer or the fsync found it
    (no caller) and no ``on_error`` is set, the next ``write_*`` call raises it instead. Every
    later write is dropped and counted in :attr:`dropped`, as are writes after :meth:`close`.
    """

    def __init__(self, path: Path, stream: IO[bytes], writer: Writer, *,
                 flush_interval_s: float, fsync_interval_s: float | None) -> None:
        self.path = path
        self._stream = stream
        self._writer = writer
        self._flush_interval_s = flush_interval_s
        self._fsync_interval_s = fsync_interval_s
        self._next_flush = time.monotonic() + flush_interval_s
        self._last_fsync = time.monotonic()
        self._open = True
        self._failed = False
        self._error: RecordWriteError | None = None
        self._good_bytes = 0                    # file size at the last complete flush
        self._unreported = False                # failed on a path without caller or on_error
        self.on_error: Callable[[RecordWriteError], None] | None = None
        """Called once, on the loop thread, with the first write failure."""
        self.dropped = 0
        """Messages dropped because the recorder was closed or had failed."""
        self._topics: list[str] = [""]          # by channel id (ids start at 1)
        self._counts: list[int] = [0]           # by channel id
        self._schemas: dict[tuple[str, str], int] = {}
        self._event_channels: dict[tuple[str, type], int] = {}
        self._topic_channels: dict[str, int] = {}
        self._declared: dict[str, Any] = dict(EVENT_TOPICS)
        self._zenoh: dict[tuple[str, str], int] = {}
        self._viz_ugv: dict[str, int] = {}
        self._ros2: dict[tuple[str, str, str], int] = {}
        self._ros2_schemas: dict[str, int] = {}
        self._timer: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._mavlink = self._channel(TOPIC_MAVLINK, "mavlink", 0,
                                      {"content": "one MAVLink v1/v2 frame per message, as received"})
        self._viz_field = self._channel(TOPIC_VIZ_FIELD, "json",
                                        self._schema("foxglove.GeoJSON", GEOJSON_SCHEMA))
        self._viz_obstacles = self._channel(TOPIC_VIZ_OBSTACLES, "json",
                                            self._schema("foxglove.GeoJSON", GEOJSON_SCHEMA))
        for topic, tp in EVENT_TOPICS.items():   # present from the start, even if never written
            cid = self._event_channel(topic, tp)
            for member in getattr(tp, "__args__", (tp,)):
                self._event_channels[(topic, member)] = cid

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, dir: str | os.PathLike[str], metadata: Mapping[str, object],
             attachments: Iterable[tuple[str, str, bytes]] = (), start_t_ns: int | None = None,
             *, flush_interval_s: float = 0.5, fsync_interval_s: float | None = 5.0,
             chunk_size: int = 512 * 1024) -> Recorder:
        """Create a new recording in ``dir`` (created if missing) and write its header.

        Parameters
        ----------
        dir : path
            The recording folder.
        metadata : mapping of str to str
            The ``mission`` metadata: by convention ``config`` (the effective config, TOML or
            JSON text), ``field`` (the field GeoJSON text), ``field_id``, ``ugvs`` (JSON list),
            ``mode``. Non-string values are JSON-encoded. Versions of fieldgw, mcap, msgspec and
            Python and ``start_t_ns`` are added unless given.
        attachments : iterable of (name, media_type, bytes)
            Files stored whole (the field file, the config).
        start_t_ns : int, optional
            Start time (UTC ns since the epoch) that names the file; now by default.
        flush_interval_s : float
            Longest time a message waits in an open chunk (see :meth:`maybe_flush`).
        fsync_interval_s : float or None
            How often :meth:`start_autoflush` fsyncs the file (None: only at close).
        chunk_size : int
            Uncompressed bytes after which a chunk is finalized regardless of time.

        Raises
        ------
        RecordingError
            The folder or the file cannot be created.
        EncodeError
            A metadata value cannot be encoded.
        """
        if not flush_interval_s > 0:
            raise EncodeError("flush_interval_s must be > 0")
        t0 = time.time_ns() if start_t_ns is None else int(start_t_ns)
        meta = {str(k): _metadata_value(str(k), v) for k, v in metadata.items()}
        folder = Path(dir)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise RecordingError(f"{folder}: cannot create recording folder: {e.strerror}") from e
        path, stream = _create_exclusive(folder, t0)
        try:
            writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                            enable_crcs=True)
            writer.start(profile="", library=f"fieldgw {_pkg_version('fieldgw')}; "
                                             f"{LIBRARY_IDENTIFIER}")
            meta.setdefault("start_t_ns", str(t0))
            meta.setdefault("fieldgw_version", _pkg_version("fieldgw"))
            meta.setdefault("mcap_version", _pkg_version("mcap"))
            meta.setdefault("msgspec_version", _pkg_version("msgspec"))
            meta.setdefault("python_version", sys.version.split()[0])
            writer.add_metadata(METADATA_MISSION, meta)
            for name, media_type, data in attachments:
                writer.add_attachment(create_time=t0, log_time=t0, name=name,
                                      media_type=media_type, data=bytes(data))
            rec = cls(path, stream, writer, flush_interval_s=flush_interval_s,
                      fsync_interval_s=fsync_interval_s)
            rec.flush()
        except OSError as e:
            stream.close()
            raise RecordingError(f"{path}: cannot write recording: {e.strerror}") from e
        except BaseException:
            stream.close()
            raise
        return rec

    # ------------------------------------------------------------------ channels
    def _schema(self, name: str, schema: Mapping[str, Any]) -> int:
        data = _json.encode(schema)
        key = (name, data.decode())
        sid = self._schemas.get(key)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding="jsonschema", data=data)
            self._schemas[key] = sid
        return sid

    def _channel(self, topic: str, encoding: str, schema_id: int,
                 metadata: dict[str, str] | None = None) -> int:
        cid = self._writer.register_channel(topic=topic, message_encoding=encoding,
                                            schema_id=schema_id, metadata=metadata or {})
        assert cid == len(self._topics)
        self._topics.append(topic)
        self._counts.append(0)
        return cid

    def declare_topic(self, topic: str, type_: Any) -> None:
        """Declare the msgspec type (or union) a JSON event topic carries, before its first write.

        Events of a type outside the declaration still get recorded, on a second channel of the
        same topic with their own schema.
        """
        if topic in self._topic_channels:
            raise EncodeError(f"{topic}: declared after its first write")
        self._declared[topic] = type_

    def _event_channel(self, topic: str, tp: type) -> int:
        if tp is dict:
            cid = self._topic_channels.get(topic)
            if cid is None:
                cid = self._channel(topic, "json", self._schema("fieldgw.json", _ANY_OBJECT_SCHEMA))
        else:
            declared = self._declared.get(topic)
            members = getattr(declared, "__args__", (declared,))
            schema_type = declared if tp in members or tp is declared else tp
            name = f"fieldgw.{_type_name(schema_type)}"
            try:
                schema = msgspec.json.schema(schema_type)
            except TypeError as e:
                raise EncodeError(f"{topic}: no JSON schema for {name}: {e}") from e
            cid = self._channel(topic, "json", self._schema(name, schema))
        self._topic_channels.setdefault(topic, cid)
        self._event_channels[(topic, tp)] = cid
        return cid

    # ------------------------------------------------------------------ writing
    def _add(self, cid: int, t_ns: int, data: bytes, publish_ns: int | None = None) -> None:
        if not self._open or self._failed:
            if self._unreported and self._error is not None:
                self._unreported = False        # found by the timer: tell the next caller
                self.dropped += 1
                raise self._error
            if self.dropped == 0:
                log.warning("%s: recording %s; dropping further messages (counted)", self.path,
                            "failed" if self._failed else "closed")
            self.dropped += 1
            return
        seq = self._counts[cid]
        try:
            self._writer.add_message(cid, t_ns, data, t_ns if publish_ns is None else publish_ns,
                                     seq)
        except OSError as e:
            raise self._fail(e) from e
        self._counts[cid] = seq + 1
        if time.monotonic() >= self._next_flush:
            self.flush()

    def _fail(self, e: OSError, what: str = "write") -> RecordWriteError:
        """Record the first failure (cut the file back, tell ``on_error``); return the error
        for the caller to raise."""
        if self._error is not None:
            return self._error
        self._failed = True
        reason = e.strerror or str(e)
        err = RecordWriteError(f"{self.path}: {what} failed, recording stopped: {reason} "
                               f"(readable up to byte {self._good_bytes})", e.errno)
        err.__cause__ = e
        self._error = err
        with contextlib.suppress(OSError, ValueError, AttributeError):
            self._stream.truncate(self._good_bytes)   # a half-written record would follow
        log.error("%s", err)
        if self.on_error is not None:
            try:
                self.on_error(err)
            except Exception:  # noqa: BLE001 - a broken callback must not hide the failure
                log.exception("%s: on_error callback failed", self.path)
        return err

    @property
    def failed(self) -> RecordWriteError | None:
        """The first write failure (disk full...), or None while writing works."""
        return self._error

    def write_mavlink(self, frame: bytes, t_ns: int) -> None:
        """Record one received MAVLink frame (raw bytes) on ``/mavlink/in``; ``t_ns`` = receive time.

        The hot path: one dict-free append to the open chunk (about 4 us).
        """
        self._add(self._mavlink, t_ns, frame)

    def write_event(self, topic: str, event: msgspec.Struct | Mapping[str, Any], t_ns: int) -> None:
        """Record a decoded event as JSON on ``topic`` (``/uav/state``, ``/planner/step``, ...).

        A msgspec Struct's channel carries the JSON schema of its type (or of the union declared
        for the topic, see :data:`EVENT_TOPICS` and :meth:`declare_topic`); a dict goes to the
        topic's channel, or to one with a generic object schema.
        """
        tp = type(event) if isinstance(event, msgspec.Struct) else dict
        cid = self._event_channels.get((topic, tp))
        if cid is None:
            cid = self._event_channel(topic, tp)
        try:
            data = _json.encode(event)
        except (TypeError, msgspec.EncodeError) as e:
            raise EncodeError(f"{topic}: cannot encode {type(event).__name__}: {e}") from e
        self._add(cid, t_ns, data)

    def write_encoded(self, topic: str, data: bytes, t_ns: int) -> None:
        """Record an already-encoded JSON payload, byte for byte, on ``topic``'s generic
        channel (the one a dict goes to); for copying recordings and for tests."""
        cid = self._event_channels.get((topic, dict))
        if cid is None:
            cid = self._event_channel(topic, dict)
        self._add(cid, t_ns, bytes(data))

    def write_zenoh(self, direction: str, key: str, payload: bytes, t_ns: int) -> None:
        """Record a Zenoh sample received (``"in"``) or sent (``"out"``), payload exactly as sent,
        on ``/zenoh/<direction>/<key>``."""
        cid = self._zenoh.get((direction, key))
        if cid is None:
            if direction not in ("in", "out"):
                raise EncodeError(f"zenoh direction must be 'in' or 'out', not {direction!r}")
            cid = self._channel(zenoh_topic(direction, key), "json", 0,
                                {"zenoh_key": key, "direction": direction})
            self._zenoh[(direction, key)] = cid
        self._add(cid, t_ns, payload if isinstance(payload, bytes) else bytes(payload))

    def write_ros2(self, direction: str, topic: str, typename: str, key: str, payload: bytes,
                   log_time_ns: int, publish_time_ns: int) -> None:
        """Record one ROS 2 sample sent (``"out"``) or received (``"in"``) on ``topic`` (the
        ROS name, ``/ugv1/odom``), CDR payload byte for byte, as rosbag2 does: schema
        ``typename`` in ``ros2msg``, message encoding ``cdr``, ``publish_time`` the
        publisher's source timestamp. Channel metadata ``zenoh_key``, ``direction``,
        ``type_hash``.

        Raises
        ------
        EncodeError
            ``topic`` lies among the gateway's own channels (``/planner/...``, ``/zenoh/...``),
            or ``direction`` is not ``in``/``out``.
        """
        ck = (topic, direction, typename)
        cid = self._ros2.get(ck)
        if cid is None:
            if is_gateway_topic(topic):
                raise EncodeError(f"ROS 2 topic {topic}: the gateway's own channels start "
                                  f"with /{topic.strip('/').split('/')[0]}")
            # rosbags is imported only by a gateway that hosts ROS 2 robots
            from adapters.ros2_record import ros2_channel

            ch = ros2_channel(topic, typename, direction, key)
            sid = self._ros2_schemas.get(typename)
            if sid is None:
                sid = self._writer.register_schema(name=ch.schema_name,
                                                   encoding=ch.schema_encoding,
                                                   data=ch.schema_data)
                self._ros2_schemas[typename] = sid
            cid = self._channel(topic, ch.message_encoding, sid, ch.metadata)
            self._ros2[ck] = cid
        self._add(cid, log_time_ns, payload if isinstance(payload, bytes) else bytes(payload),
                  publish_time_ns)

    def write_viz_field(self, geojson: Mapping[str, Any] | str, t_ns: int) -> None:
        """Record the field (rows, mud, paths...) as a ``foxglove.GeoJSON`` on ``/viz/field``."""
        self._add(self._viz_field, t_ns, geojson_message(geojson))

    def write_viz_obstacles(self, geojson: Mapping[str, Any] | str, t_ns: int) -> None:
        """Record the obstacles as a ``foxglove.GeoJSON`` on ``/viz/obstacles``."""
        self._add(self._viz_obstacles, t_ns, geojson_message(geojson))

    def write_viz_ugv(self, ugv: str, lat: float, lon: float, alt: float, t_ns: int,
                      heading_deg: float | None = None) -> None:
        """Record a UGV position as a ``foxglove.LocationFix`` on ``/viz/ugv/<ugv>``."""
        cid = self._viz_ugv.get(ugv)
        if cid is None:
            cid = self._channel(viz_ugv_topic(ugv), "json",
                                self._schema("foxglove.LocationFix", LOCATION_FIX_SCHEMA))
            self._viz_ugv[ugv] = cid
        self._add(cid, t_ns, location_fix_message(ugv, lat, lon, alt, t_ns, heading_deg))

    def add_metadata(self, name: str, data: Mapping[str, object]) -> None:
        """Write one more metadata record (non-string values JSON-encoded)."""
        if self._error is not None:
            raise self._error
        if not self._open:
            raise RecordingError(f"{self.path}: recording is closed")
        try:
            self._writer.add_metadata(name, {str(k): _metadata_value(str(k), v)
                                             for k, v in data.items()})
        except OSError as e:
            raise self._fail(e) from e

    def add_attachment(self, name: str, media_type: str, data: bytes,
                       t_ns: int | None = None) -> None:
        """Store one more file whole (e.g. a ``field.geojson`` the survey rebuilt; readers
        take the last attachment of a name)."""
        if self._error is not None:
            raise self._error
        if not self._open:
            raise RecordingError(f"{self.path}: recording is closed")
        t = time.time_ns() if t_ns is None else int(t_ns)
        try:
            self._writer.add_attachment(create_time=t, log_time=t, name=name,
                                        media_type=media_type, data=bytes(data))
        except OSError as e:
            raise self._fail(e) from e

    def link_previous(self, path: str | os.PathLike[str],
                      last_log_time_ns: int | None = None) -> None:
        """Record (metadata ``resumed_from``) that this run resumes the recording at ``path``."""
        p = Path(path)
        data: dict[str, object] = {"path": str(p.resolve()), "file_name": p.name}
        with contextlib.suppress(OSError):
            data["size_bytes"] = str(p.stat().st_size)
        if last_log_time_ns is not None:
            data["last_log_time_ns"] = str(int(last_log_time_ns))
        self.add_metadata(METADATA_RESUMED_FROM, data)

    # ------------------------------------------------------------------ flushing
    def maybe_flush(self) -> None:
        """Flush if ``flush_interval_s`` has passed since the last flush (cheap otherwise)."""
        if self._open and not self._failed and time.monotonic() >= self._next_flush:
            self.flush()

    def flush(self) -> None:
        """Finalize the open chunk and hand everything written so far to the OS."""
        if not self._open or self._failed:
            return
        self._next_flush = time.monotonic() + self._flush_interval_s
        try:
            self._writer.flush()
        except OSError as e:
            raise self._fail(e, "flush") from e
        self._good_bytes = self._stream.tell()

    def sync(self) -> None:
        """Flush, then fsync the file (blocks until the disk has it)."""
        self.flush()
        if self._open and not self._failed:
            try:
                os.fsync(self._stream.fileno())
            except OSError as e:
                raise self._fail(e, "fsync") from e
            self._last_fsync = time.monotonic()

    def start_autoflush(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Flush every ``flush_interval_s`` on ``loop`` (the running loop by default), and fsync
        every ``fsync_interval_s`` in the loop's default executor, until :meth:`close`."""
        self._loop = loop or asyncio.get_running_loop()
        if self._timer is None:
            self._timer = self._loop.call_later(self._flush_interval_s, self._tick)

    def _tick(self) -> None:
        self._timer = None
        if not self._open:
            return
        try:
            self.flush()
        except RecordingError:
            # reported by _fail (log, on_error); without on_error the next write raises it
            self._unreported = self.on_error is None
            return
        now = time.monotonic()
        if (self._fsync_interval_s is not None and self._loop is not None
                and now - self._last_fsync >= self._fsync_interval_s):
            self._last_fsync = now
            fut = self._loop.run_in_executor(None, _fsync_checked, self._stream.fileno())
            fut.add_done_callback(self._fsync_done)
        if self._loop is not None and not self._failed:
            self._timer = self._loop.call_later(self._flush_interval_s, self._tick)

    def _fsync_done(self, fut: asyncio.Future[OSError | None]) -> None:
        # On the loop thread; an fsync can be the first to see a full disk (delayed writes).
        e = None if fut.cancelled() else fut.result()
        if e is not None and self._open and not self._failed:
            self._fail(e, "fsync")
            self._unreported = self.on_error is None

    # ------------------------------------------------------------------ closing
    def close(self) -> None:
        """Write the summary (indexes, statistics) and close the file. Idempotent."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if not self._open:
            return
        try:
            if not self._failed:
                self._writer.finish()
                self._stream.flush()
                os.fsync(self._stream.fileno())
        except OSError as e:
            raise self._fail(e, "finishing the recording") from e
        finally:
            self._open = False
            with contextlib.suppress(OSError):
                self._stream.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return not self._open

    def counts(self) -> dict[str, int]:
        """Messages written per topic (channels of one topic summed), including empty channels."""
        out: dict[str, int] = {}
        for topic, n in zip(self._topics[1:], self._counts[1:], strict=True):
            out[topic] = out.get(topic, 0) + n
        return out


def _fsync_checked(fd: int) -> OSError | None:
    # Runs in an executor thread; the file may have been closed meanwhile (EBADF: not a
    # write failure).
    try:
        os.fsync(fd)
    except OSError as e:
        return None if e.errno == _errno.EBADF else e
    return None
