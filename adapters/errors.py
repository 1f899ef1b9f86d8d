"""The adapters' error tree.

::

    AdapterError
     +-- DecodeError     the remote side sent something we cannot use (garbage, bad CRC,
     |                   wrong sysid, bad signature, NaN, out-of-range values, bad JSON)
     +-- EncodeError     we tried to send something invalid (a bug on our side)
     +-- TransportError  a link could not be opened or failed (port in use, no device)
     +-- RecordingError  an MCAP recording cannot be written or read

A ``DecodeError`` carries a short machine-readable ``reason`` that the counters use.
"""

from __future__ import annotations

__all__ = ["AdapterError", "DecodeError", "EncodeError", "TransportError", "RecordingError"]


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
