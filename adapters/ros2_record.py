"""Record the ROS 2 traffic of the ROS 2 bridge to MCAP, as ``ros2 bag`` would (docs/ros2.md).

:func:`ros2_channel` describes one ROS 2 channel (schema and channel fields); the mission's
own recorder (:meth:`adapters.mcap_record.Recorder.write_ros2`, the ROS 2 robots the gateway
hosts itself) and :class:`Ros2Recorder` (the standalone ``fieldgw ros2-bridge``) both use it,
so the two files carry the same channels.

:class:`Ros2Recorder` writes one file ``ros2-bridge-YYYYmmdd-HHMMSS.mcap`` (UTC; ``-1``,
``-2``... when taken), profile ``ros2``, one channel per ROS topic and direction: the topic name as ROS names it
(``/ugv1/odom``), message encoding ``cdr``, schema encoding ``ros2msg`` named
``pkg/msg/Type`` with the full definition (rosbags' ``generate_msgdef``), so Foxglove,
``ros2 bag`` (rosbag2_storage_mcap) and rosbags read it. Each message is the sample's payload
byte for byte; ``log_time`` is the receive (or send) time, ``publish_time`` the publisher's
source timestamp from the rmw_zenoh attachment. Channel metadata: ``zenoh_key``,
``direction`` (``in``/``out``), ``type_hash``. Only samples that decoded are recorded: a
sample rejected by the bridge is counted and logged, not written under a schema it breaks.

Chunks are zstd-compressed; the open chunk goes to the OS at least every ``flush_interval_s``
so a killed bridge leaves a readable file up to then. Thread-safe (one lock): zenoh calls it
from its threads.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from adapters.errors import EncodeError, RecordingError
from adapters.ros2_wire import message_definition, ros_type

__all__ = ["Ros2Recorder", "Ros2Channel", "ros2_channel", "ROS2_SCHEMA_ENCODING",
           "CDR_ENCODING"]

ROS2_SCHEMA_ENCODING = "ros2msg"
CDR_ENCODING = "cdr"


@dataclass(frozen=True)
class Ros2Channel:
    """What an MCAP channel of one ROS 2 topic holds, as rosbag2_storage_mcap writes it.

    Attributes
    ----------
    topic : str
        The ROS topic, fully qualified (``/ugv1/odom``).
    schema_name : str
        ``pkg/msg/Type``.
    schema_data : bytes
        The ``ros2msg`` text with its dependencies (``===...`` / ``MSG: pkg/Type`` blocks).
    metadata : dict of str to str
        ``zenoh_key``, ``direction`` (``in``/``out``), ``type_hash`` (RIHS01).
    """

    topic: str
    schema_name: str
    schema_data: bytes
    metadata: dict[str, str]
    schema_encoding: str = ROS2_SCHEMA_ENCODING
    message_encoding: str = CDR_ENCODING


def ros2_channel(topic: str, typename: str, direction: str, key: str) -> Ros2Channel:
    """The channel of ROS topic ``topic`` carrying ``typename`` in ``direction``, seen on
    Zenoh key ``key``.

    >>> c = ros2_channel("/ugv1/odom", "nav_msgs/msg/Odometry", "in", "0/ugv1/odom/x/y")
    >>> c.schema_name, c.schema_encoding, c.message_encoding, c.metadata["direction"]
    ('nav_msgs/msg/Odometry', 'ros2msg', 'cdr', 'in')
    """
    if direction not in ("in", "out"):
        raise EncodeError(f"ROS 2 direction must be 'in' or 'out', not {direction!r}")
    return Ros2Channel(topic, typename, message_definition(typename).encode(),
                       {"zenoh_key": key, "direction": direction,
                        "type_hash": ros_type(typename).hash})


def _create(folder: Path, t_ns: int) -> tuple[Path, IO[bytes]]:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(t_ns / 1e9))
    for i in range(1000):
        path = folder / (f"ros2-bridge-{stamp}" + (f"-{i}" if i else "") + ".mcap")
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            continue
        except OSError as e:
            raise RecordingError(f"{path}: cannot create recording: {e.strerror}") from e
        return path, os.fdopen(fd, "wb")
    raise RecordingError(f"{folder}: cannot create recording: too many files named {stamp}")


class Ros2Recorder:
    """One MCAP file of ROS 2 messages. Open with :meth:`open`; :meth:`close` at the end.

    Attributes
    ----------
    path : Path
    counts : dict of str to int
        Messages written per topic.
    """

    def __init__(self, path: Path, stream: IO[bytes], writer: Writer,
                 flush_interval_s: float) -> None:
        self.path = path
        self._stream = stream
        self._writer = writer
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._flush_s = flush_interval_s
        self._next_flush = time.monotonic() + flush_interval_s
        self._open = True
        self.counts: dict[str, int] = {}

    @classmethod
    def open(cls, folder: str | os.PathLike[str], metadata: dict[str, str],
             flush_interval_s: float = 0.5) -> Ros2Recorder:
        """Create the file in ``folder`` (made if missing), with ``metadata`` as the
        ``ros2_bridge`` metadata record."""
        d = Path(folder)
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise RecordingError(f"{d}: cannot create recording folder: {e.strerror}") from e
        path, stream = _create(d, time.time_ns())
        try:
            w = Writer(stream, compression=CompressionType.ZSTD, enable_crcs=True)
            w.start(profile="ros2", library="fieldgw ros2-bridge")
            w.add_metadata("ros2_bridge", {str(k): str(v) for k, v in metadata.items()})
            w.flush()
        except OSError as e:
            stream.close()
            raise RecordingError(f"{path}: cannot write recording: {e.strerror}") from e
        return cls(path, stream, w, flush_interval_s)

    def _channel(self, topic: str, typename: str, direction: str, key: str) -> int:
        ck = (topic, direction)
        cid = self._channels.get(ck)
        if cid is None:
            ch = ros2_channel(topic, typename, direction, key)
            sid = self._schemas.get(typename)
            if sid is None:
                sid = self._writer.register_schema(
                    name=ch.schema_name, encoding=ch.schema_encoding, data=ch.schema_data)
                self._schemas[typename] = sid
            cid = self._writer.register_channel(
                topic=topic, message_encoding=ch.message_encoding, schema_id=sid,
                metadata=ch.metadata)
            self._channels[ck] = cid
        return cid

    def write(self, direction: str, topic: str, typename: str, key: str, payload: bytes,
              log_time_ns: int, publish_time_ns: int) -> None:
        """Record one sample (dropped after :meth:`close`)."""
        with self._lock:
            if not self._open:
                return
            cid = self._channel(topic, typename, direction, key)
            try:
                self._writer.add_message(cid, log_time_ns, payload, publish_time_ns)
                self.counts[topic] = self.counts.get(topic, 0) + 1
                if time.monotonic() >= self._next_flush:
                    self._next_flush = time.monotonic() + self._flush_s
                    self._writer.flush()
            except OSError as e:
                self._open = False
                raise RecordingError(f"{self.path}: write failed: {e.strerror}") from e

    def close(self) -> None:
        """Write the summary and close the file. Idempotent."""
        with self._lock:
            if not self._open:
                return
            self._open = False
            try:
                self._writer.finish()
                self._stream.flush()
                os.fsync(self._stream.fileno())
            except OSError as e:
                raise RecordingError(f"{self.path}: cannot finish: {e.strerror}") from e
            finally:
                self._stream.close()


def export_ros2(channels: list[Any], messages: Any, path: str | os.PathLike[str],
                source: str) -> dict[str, int]:
    """Write the ROS 2 channels of a recording to a new MCAP file of their own, profile
    ``ros2``, as ``ros2 bag`` (rosbag2_storage_mcap) and rosbags read it
    (``fieldgw inspect FILE --ros2-out OUT``, docs/ros2.md "Recording").

    Parameters
    ----------
    channels : list of ChannelInfo
        The recording's channels (:meth:`adapters.mcap_read.Recording.channels`); those in
        ``cdr`` with a ``ros2msg`` schema are copied, schema, name and metadata as they are.
    messages : callable
        ``messages(topics)`` -> iterator of ``(topic, log_time_ns, data)`` in log-time order
        (:meth:`adapters.mcap_read.Recording.messages`). Each message is copied byte for byte,
        its ``log_time`` as both log and publish time.
    path : path
        The new file: it must not exist (nothing recorded is ever overwritten).
    source : str
        The recording's name, for the file's metadata.

    Returns
    -------
    dict of str to int
        Messages written per topic (empty: no ROS 2 channel; no file is then written).

    Raises
    ------
    RecordingError
        ``path`` exists or cannot be written.
    """
    ros = [c for c in channels if c.message_encoding == "cdr" and c.schema_encoding == "ros2msg"]
    if not ros:
        return {}
    out = Path(path)
    try:
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        raise RecordingError(f"{out}: exists; give a new file (nothing is overwritten)") from None
    except OSError as e:
        raise RecordingError(f"{out}: cannot create: {e.strerror}") from e
    counts: dict[str, int] = {}
    with os.fdopen(fd, "wb") as stream:
        try:
            w = Writer(stream, compression=CompressionType.ZSTD, enable_crcs=True)
            w.start(profile="ros2", library="fieldgw inspect --ros2-out")
            w.add_metadata("fieldgw_export", {"source": source})
            schemas: dict[tuple[str, bytes], int] = {}
            by_topic: dict[str, int] = {}
            for c in ros:
                sk = (c.schema_name, c.schema_data)
                if sk not in schemas:
                    schemas[sk] = w.register_schema(name=c.schema_name, encoding="ros2msg",
                                                    data=c.schema_data)
                if c.topic not in by_topic:      # one channel per topic (both directions
                    by_topic[c.topic] = w.register_channel(  # of a topic are one in ROS)
                        topic=c.topic, message_encoding="cdr", schema_id=schemas[sk],
                        metadata=dict(c.metadata))
            for topic, t_ns, data in messages(list(by_topic)):
                w.add_message(channel_id=by_topic[topic], log_time=t_ns, publish_time=t_ns,
                              data=bytes(data))
                counts[topic] = counts.get(topic, 0) + 1
            w.finish()
        except OSError as e:
            raise RecordingError(f"{out}: cannot write: {e.strerror}") from e
    return counts
