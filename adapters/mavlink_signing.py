"""MAVLink 2 message signing: the key file, signing outgoing frames, verifying incoming ones.

Key file
    One line. A line of exactly 64 hexadecimal characters is the 32-byte key itself; any other
    line is a passphrase whose SHA-256 is the key, as MAVProxy's ``signing setup PASSPHRASE``
    derives it (so a MAVProxy or Mission Planner set up with the same passphrase interoperates).

Outgoing
    pymavlink's own signing (``mav.signing.secret_key``, ``sign_outgoing``, ``link_id``,
    ``timestamp``), the timestamp started at the current time in 10 microsecond units since
    2015-01-01 as the MAVLink spec asks.

Incoming
    :class:`SignatureVerifier` checks the 6-byte SHA-256 signature first and only then the
    timestamp, so a forged frame cannot move a stream's timestamp forward (pymavlink's own
    ``check_signature`` records the timestamp before it compares the signature, and only says
    "invalid signature" for both cases; the gateway needs the two counted apart).
"""

from __future__ import annotations

import hashlib
import re
import time
from pathlib import Path
from typing import Any

from adapters.errors import TransportError

__all__ = ["SigningKeyError", "load_signing_key", "key_from_passphrase", "signing_timestamp_now",
           "enable_outgoing_signing", "SignatureVerifier", "SIGNATURE_BLOCK_LEN"]

SIGNATURE_BLOCK_LEN = 13          # link id (1) + timestamp (6) + signature (6)
_EPOCH_2015_S = 1420070400        # 2015-01-01T00:00:00Z
_NEW_STREAM_SLACK = 60 * 100_000  # a new stream may start up to 60 s behind the newest timestamp
_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")


class SigningKeyError(TransportError):
    """The signing key file cannot be used (one line naming the file and the problem)."""


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy derives from a passphrase (its SHA-256)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_signing_key(path: str | Path) -> bytes:
    """Read a signing key file.

    Parameters
    ----------
    path : str or Path
        A file holding one line: 64 hex characters (the key) or a passphrase.

    Returns
    -------
    bytes
        The 32-byte secret key.

    Raises
    ------
    SigningKeyError
        If the file cannot be read, is empty, or holds more than one line.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SigningKeyError(f"{p}: signing key file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SigningKeyError(f"{p}: cannot read signing key file: "
                              f"{getattr(e, 'strerror', None) or e}") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise SigningKeyError(f"{p}: signing key file is empty (put a passphrase or 64 hex "
                              "characters on one line)")
    if len(lines) > 1:
        raise SigningKeyError(f"{p}: signing key file must hold one line, it has {len(lines)}")
    line = lines[0]
    if _HEX_KEY.fullmatch(line):
        return bytes.fromhex(line)
    return key_from_passphrase(line)


def signing_timestamp_now(now_s: float | None = None) -> int:
    """The MAVLink signing timestamp of now: 10 microsecond units since 2015-01-01 UTC."""
    t = time.time() if now_s is None else now_s
    return max(int((t - _EPOCH_2015_S) * 100_000), 0)


def enable_outgoing_signing(mav: Any, key: bytes, link_id: int = 0) -> None:
    """Make a pymavlink ``MAVLink`` object sign every frame it packs.

    Parameters
    ----------
    mav : pymavlink MAVLink
        The protocol object of an encoder.
    key : bytes
        The 32-byte secret key.
    link_id : int
        The link id written into each signature block (0..255).
    """
    if len(key) != 32:
        raise ValueError("a MAVLink signing key has 32 bytes")
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id & 0xFF
    mav.signing.timestamp = signing_timestamp_now()


class SignatureVerifier:
    """Verify signed MAVLink 2 frames and reject replays.

    A stream is (link id, system id, component id); its timestamps must strictly increase.
    A stream not seen before is accepted if its timestamp is at most 60 s behind the newest
    timestamp accepted on any stream (the rule of the MAVLink signing spec).

    Parameters
    ----------
    key : bytes
        The 32-byte secret key.
    """

    __slots__ = ("_key", "_streams", "_newest")

    def __init__(self, key: bytes) -> None:
        if len(key) != 32:
            raise ValueError("a MAVLink signing key has 32 bytes")
        self._key = key
        self._streams: dict[tuple[int, int, int], int] = {}
        self._newest = 0

    def check(self, frame: bytes | bytearray, sysid: int, compid: int) -> str | None:
        """Check one complete signed frame (CRC already verified).

        Returns
        -------
        str or None
            None if the frame is authentic and new, else the rejection reason:
            ``"bad_signature"`` or ``"replay"``.
        """
        n = len(frame)
        if n < SIGNATURE_BLOCK_LEN + 12:
            return "bad_signature"
        sig = hashlib.sha256(self._key + frame[:n - 6]).digest()[:6]
        if sig != frame[n - 6:]:
            return "bad_signature"
        link_id = frame[n - 13]
        ts = int.from_bytes(frame[n - 12:n - 6], "little")
        key = (link_id, sysid, compid)
        last = self._streams.get(key)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + _NEW_STREAM_SLACK < self._newest:
            return "replay"
        self._streams[key] = ts
        if ts > self._newest:
            self._newest = ts
        return None
