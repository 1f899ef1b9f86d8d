"""The adapters' error tree.

::

    AdapterError
     +-- DecodeError     the remote side sent something we cannot use (garbage, bad CRC,
     |                   wrong sysid, bad signature, NaN, out-of-range values, bad JSON)
     +-- EncodeError     we tried to send something invalid (a bug on our side)
     +-- TransportError  a link could not be opened or failed (port in use, no device)
     +-- RecordingError  an MCAP recording cannot be written or read
          +-- RecordWriteError    a write or flush failed (disk full): a runtime failure
          +-- BadRecordError      a message, metadata record or attachment of a recording
                                  is unusable (names the channel, record and problem)

A ``DecodeError`` carries a short machine-readable ``reason`` that the counters use.
"""

from __future__ import annotations

__all__ = ["AdapterError", "DecodeError", "EncodeError", "TransportError", "RecordingError",
           "RecordWriteError", "BadRecordError"]


class AdapterError(Exception):
    """Root of all adapter errors."""


class DecodeError(AdapterError):
    """The peer sent data we reject.

    Parameters
    ----------
    reason : str
        A short counter key, e.g. ``"bad_crc"``, ``"wrong_sysid"``, ``"nan"``.
    detail : str
        Human-readable detail for the (rate-limited) log line.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class EncodeError(AdapterError):
    """We tried to encode an invalid message."""


class TransportError(AdapterError):
    """A transport could not be opened or broke."""


class RecordingError(AdapterError):
    """An MCAP recording cannot be written or read."""


class RecordWriteError(RecordingError):
    """A write or flush of a recording failed (disk full, I/O error); ``errno`` says why.

    What was written before stays readable. The recorder drops (and counts) every later write.
    """

    def __init__(self, text: str, errno: int | None = None) -> None:
        super().__init__(text)
        self.errno = errno


class BadRecordError(RecordingError):
    """One part of a recording is unusable: a message, a metadata record or an attachment.

    Renders as one line: ``FILE: CHANNEL, record I (log time T ns): PROBLEM``.

    Parameters
    ----------
    path : str
        The recording.
    channel : str
        The topic (``/planner/step``), ``metadata mission`` or ``attachment field.geojson``.
    problem : str
        What is wrong (newlines are folded).
    index : int, optional
        The record's index on its channel (0 = first).
    log_time_ns : int, optional
        The record's log time.
    """

    def __init__(self, path: str, channel: str, problem: str, index: int | None = None,
                 log_time_ns: int | None = None) -> None:
        self.path = path
        self.channel = channel
        self.problem = " ".join(str(problem).split())
        self.index = index
        self.log_time_ns = log_time_ns
        where = channel
        if index is not None:
            where += f", record {index}"
            if log_time_ns is not None:
                where += f" (log time {log_time_ns} ns)"
        super().__init__(f"{path}: {where}: {self.problem}")
