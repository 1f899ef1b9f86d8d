"""Thin asyncio transports for MAVLink links, by the URL forms pymavlink takes.

======================  =======================================================================
``udpin:HOST:PORT``     listen for datagrams (``udp:`` is the same); :meth:`send` answers the
                        last peer heard
``udpout:HOST:PORT``    send datagrams to HOST:PORT, receive the answers
``tcp:HOST:PORT``       connect to a TCP server (a byte stream)
``tcpin:HOST:PORT``     accept one TCP client at a time
``serial:DEV:BAUD``     a serial port (also ``/dev/ttyUSB0:57600``, ``COM3:57600``), by pyserial
======================  =======================================================================

A transport only moves bytes: it calls ``on_data(data, t_ns)`` with each datagram (UDP) or each
chunk of the stream (TCP, serial), stamped with the receive clock. :func:`open_mavlink` wires it
to a :class:`~adapters.mavlink_codec.MavlinkDecoder`, choosing ``receive_datagram`` or
``receive_stream`` by the transport's :attr:`MavlinkTransport.kind`.

Errors: every failure to open a link is a :class:`~adapters.errors.TransportError` with one line
that names the URL (and the port, when it is in use).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from adapters.errors import TransportError

__all__ = ["MavlinkTransport", "LinkUrl", "parse_url", "open_mavlink", "heartbeat_loop"]

log = logging.getLogger(__name__)

_RCVBUF_BYTES = 8 * 1024 * 1024
_SERIAL_DEFAULT_BAUD = 57600


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL."""

    scheme: str      # udpin, udpout, tcp, tcpin, serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def kind(self) -> str:
        return "datagram" if self.scheme in ("udpin", "udpout") else "stream"


def parse_url(url: str) -> LinkUrl:
    """Parse a MAVLink link URL (see the module docstring).

    Raises
    ------
    TransportError
        If the URL has no known form.
    """
    u = url.strip()
    scheme, sep, rest = u.partition(":")
    if scheme in ("udp", "udpin", "udpout", "tcp", "tcpin"):
        host, _, port_s = rest.rpartition(":")
        if not sep or not host or not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
            raise TransportError(f"{url}: expected {scheme}:HOST:PORT")
        return LinkUrl("udpin" if scheme == "udp" else scheme, host.strip("[]"), int(port_s))
    if scheme == "serial":
        dev, _, baud_s = rest.rpartition(":")
        if not dev:
            dev, baud_s = rest, ""
        return _serial(url, dev, baud_s)
    if u.startswith("/dev/") or u.upper().startswith("COM"):
        dev, colon, baud_s = u.rpartition(":")
        if not colon:
            dev, baud_s = u, ""
        return _serial(url, dev, baud_s)
    raise TransportError(f"{url}: unknown link URL (use udpin:HOST:PORT, udpout:HOST:PORT, "
                         "tcp:HOST:PORT, tcpin:HOST:PORT or serial:DEVICE:BAUD)")


def _serial(url: str, dev: str, baud_s: str) -> LinkUrl:
    if baud_s and not baud_s.isdigit():
        raise TransportError(f"{url}: baud rate {baud_s!r} is not a number")
    return LinkUrl("serial", device=dev, baud=int(baud_s) if baud_s else _SERIAL_DEFAULT_BAUD)


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, owner: MavlinkTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        o = self.owner
        o.peer = addr
        o.datagrams += 1
        o.on_data(data, o.clock())

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable etc.
        self.owner.errors += 1
        log.debug("%s: %s", self.owner.url, exc)


class _Stream(asyncio.Protocol):
    def __init__(self, owner: MavlinkTransport) -> None:
        self.owner = owner
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        o = self.owner
        if o.scheme == "tcpin" and o._stream is not None:
            log.warning("%s: a second TCP client was refused (one at a time)", o.url)
            transport.close()
            return
        self.transport = transport
        o._stream = transport
        o.peer = transport.get_extra_info("peername")

    def data_received(self, data: bytes) -> None:
        if self.transport is None:
            return
        o = self.owner
        o.on_data(data, o.clock())

    def connection_lost(self, exc: Exception | None) -> None:
        if self.transport is not None and self.owner._stream is self.transport:
            self.owner._stream = None
            log.info("%s: connection closed", self.owner.url)


class MavlinkTransport:
    """One MAVLink link: bytes in to ``on_data``, :meth:`send` out.

    Parameters
    ----------
    url : str
        See the module docstring.
    on_data : callable
        ``on_data(data: bytes, t_ns: int)``; called in the event loop for each datagram or
        stream chunk.
    clock : callable
        Receive clock in ns (default ``time.time_ns``, the recording's log time).
    """

    def __init__(self, url: str, on_data: Callable[[bytes, int], Any],
                 clock: Callable[[], int] = time.time_ns) -> None:
        self.url = url
        self.link = parse_url(url)
        self.scheme = self.link.scheme
        self.kind = self.link.kind
        self.on_data = on_data
        self.clock = clock
        self.peer: Any = None
        self.datagrams = 0
        self.errors = 0
        #: Sends done / refused for want of a peer (udpin before anyone spoke, tcpin alone).
        self.sent = 0
        self.unsent = 0
        self._dgram: asyncio.DatagramTransport | None = None
        self._stream: asyncio.Transport | None = None
        self._server: asyncio.base_events.Server | None = None
        self._serial: Any = None

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound (host, port), e.g. to learn the port of ``udpin:127.0.0.1:0``."""
        t: Any = self._dgram or self._stream
        if t is not None:
            return t.get_extra_info("sockname")[:2]  # type: ignore[no-any-return]
        if self._server is not None and self._server.sockets:
            return self._server.sockets[0].getsockname()[:2]  # type: ignore[no-any-return]
        return None

    async def open(self) -> MavlinkTransport:
        """Open the link.

        Raises
        ------
        TransportError
            Port in use, host unknown, connection refused, no such device, no pyserial.
        """
        loop = asyncio.get_running_loop()
        lk = self.link
        try:
            if lk.scheme == "udpin":
                sock = socket.socket(socket.AF_INET6 if ":" in lk.host else socket.AF_INET,
                                     socket.SOCK_DGRAM)
                try:
                    _big_rcvbuf(sock)
                    sock.bind((lk.host, lk.port))
                except BaseException:
                    sock.close()
                    raise
                self._dgram, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), sock=sock)
            elif lk.scheme == "udpout":
                self._dgram, _ = await loop.create_datagram_endpoint(
                    lambda: _Datagrams(self), remote_addr=(lk.host, lk.port))
                with contextlib.suppress(OSError):
                    _big_rcvbuf(self._dgram.get_extra_info("socket"))
                self.peer = (lk.host, lk.port)
            elif lk.scheme == "tcp":
                tr, _ = await loop.create_connection(lambda: _Stream(self), lk.host, lk.port)
                self._stream = tr
            elif lk.scheme == "tcpin":
                self._server = await loop.create_server(lambda: _Stream(self), lk.host, lk.port,
                                                        reuse_address=True)
            else:
                self._open_serial(loop)
        except OSError as e:
            raise self._error(e) from None
        log.info("MAVLink link open: %s", self.url)
        return self

    def _error(self, e: OSError) -> TransportError:
        lk = self.link
        if e.errno == errno.EADDRINUSE:
            return TransportError(f"{self.url}: port {lk.port} is already in use (another "
                                  "gateway, MAVProxy or QGroundControl?)")
        if e.errno == errno.ECONNREFUSED:
            return TransportError(f"{self.url}: connection refused by {lk.host}:{lk.port}")
        if e.errno == errno.EACCES:
            what = lk.device or f"port {lk.port}"
            return TransportError(f"{self.url}: permission denied for {what}")
        if isinstance(e, socket.gaierror):
            return TransportError(f"{self.url}: unknown host {lk.host!r}")
        return TransportError(f"{self.url}: {e.strerror or e}")

    def _open_serial(self, loop: asyncio.AbstractEventLoop) -> None:
        lk = self.link
        try:
            import serial  # type: ignore[import-untyped]
        except ImportError:
            raise TransportError(f"{self.url}: serial links need pyserial, which is not "
                                 "installed (pip install pyserial)") from None
        if not os.path.exists(lk.device) and lk.device.startswith("/"):
            raise TransportError(f"{self.url}: no such serial device {lk.device}")
        try:
            ser = serial.Serial(lk.device, lk.baud, timeout=0)
        except (serial.SerialException, OSError) as e:
            raise TransportError(f"{self.url}: cannot open {lk.device}: {e}") from None
        self._serial = ser

        def readable() -> None:
            try:
                data = ser.read(ser.in_waiting or 1)
            except (serial.SerialException, OSError) as e:
                log.error("%s: serial read failed: %s", self.url, e)
                loop.remove_reader(ser.fileno())
                return
            if data:
                self.on_data(bytes(data), self.clock())

        loop.add_reader(ser.fileno(), readable)

    def send(self, data: bytes) -> bool:
        """Send bytes: one datagram for UDP (``udpout`` to its target, ``udpin`` to the last
        peer it heard from), a write for TCP and serial.

        Returns False, sending nothing, if there is no peer yet (``udpin`` before the first
        datagram, ``tcpin`` without a client) or the link is closed. A failed write (a
        serial port gone) is counted in :attr:`errors` and logged, never raised.
        """
        try:
            if self._dgram is not None:
                if self.scheme == "udpout":
                    self._dgram.sendto(data)
                elif self.peer is None:
                    self.unsent += 1
                    return False
                else:
                    self._dgram.sendto(data, self.peer)
            elif self._stream is not None:
                self._stream.write(data)
            elif self._serial is not None:
                self._serial.write(data)
            else:
                self.unsent += 1
                return False
        except Exception as e:  # noqa: BLE001 - a send must not take the caller down
            self.errors += 1
            log.warning("%s: send failed: %s", self.url, e)
            return False
        self.sent += 1
        return True

    async def close(self) -> None:
        """Close the link (idempotent)."""
        if self._dgram is not None:
            self._dgram.close()
            self._dgram = None
        if self._stream is not None:
            self._stream.close()
            self._stream = None
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        if self._serial is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._serial.fileno())
            self._serial.close()
            self._serial = None

    async def __aenter__(self) -> MavlinkTransport:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


async def heartbeat_loop(transport: MavlinkTransport, encoder: Callable[[], bytes],
                         hz: float = 1.0) -> None:
    """Send ``encoder()`` (a HEARTBEAT frame) on ``transport`` ``hz`` times a second, until
    cancelled; the first at once.

    Parameters
    ----------
    transport : MavlinkTransport
        An open link (a ``udpin`` link answers the last peer heard; before anyone spoke the
        frame is not sent and counted in :attr:`MavlinkTransport.unsent`).
    encoder : callable
        Returns the next frame, e.g. :class:`adapters.mavlink_codec.HeartbeatEncoder`.
    hz : float
        Rate (``[mavlink] heartbeat_hz``), > 0.

    Examples
    --------
    ::

        hb = HeartbeatEncoder(cfg.mavlink.sysid, cfg.mavlink.compid)
        task = asyncio.create_task(heartbeat_loop(transport, hb, cfg.mavlink.heartbeat_hz))
        ...
        task.cancel()
    """
    if not (hz > 0 and math.isfinite(hz)):
        raise ValueError(f"heartbeat rate must be > 0 Hz, not {hz!r}")
    period = 1.0 / hz
    loop = asyncio.get_running_loop()
    next_t = loop.time()
    while True:
        try:
            transport.send(encoder())
        except Exception as e:  # noqa: BLE001 - the loop outlives one bad frame
            transport.errors += 1
            log.warning("%s: heartbeat not sent: %s", transport.url, e)
        next_t += period
        now = loop.time()
        if next_t <= now:                # late (a busy loop): no burst to catch up
            next_t = now + period
        await asyncio.sleep(next_t - now)


def _big_rcvbuf(sock: socket.socket) -> None:
    """Ask for a large receive buffer (bursts at 20k+ frames/s); the kernel may cap it."""
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)


async def open_mavlink(url: str, decoder: Any, on_events: Callable[[list[Any]], Any],
                       clock: Callable[[], int] = time.time_ns) -> MavlinkTransport:
    """Open a link and feed it into a decoder; ``on_events(events)`` gets each non-empty batch.

    Parameters
    ----------
    url : str
        Link URL.
    decoder : MavlinkDecoder
        Its ``receive_datagram`` (UDP) or ``receive_stream`` (TCP, serial) is called.
    on_events : callable
        Called in the event loop with the list of events of each datagram / chunk.
    clock : callable
        Receive clock (ns).

    Returns
    -------
    MavlinkTransport
        The open transport (close it with ``await t.close()``).
    """
    kind = parse_url(url).kind
    receive = decoder.receive_datagram if kind == "datagram" else decoder.receive_stream

    def on_data(data: bytes, t_ns: int) -> None:
        events = receive(data, t_ns)
        if events:
            on_events(events)

    return await MavlinkTransport(url, on_data, clock).open()
