"""A live Foxglove view: foxglove-sdk's WebSocket server with the recording's visual channels.

Open Foxglove (app or https://app.foxglove.dev), "Open connection", "Foxglove WebSocket",
``ws://127.0.0.1:8765``; add a Map panel: it shows ``/viz/field`` and ``/viz/obstacles``
(``foxglove.GeoJSON``) and one marker per ``/viz/ugv/<ugv>`` (``foxglove.LocationFix``).

The channels carry the same JSON messages and schemas as the MCAP recording
(:mod:`adapters.mcap_record`, docs/mcap.md), so a layout made on a recording works live and
vice versa. ``/viz/field`` and ``/viz/obstacles`` change rarely, so the last message of each is
sent again whenever a client subscribes to it: a Foxglove client that connects after start-up
sees the field at once.

Call the ``log_*`` methods from the gateway's loop thread; the re-send on subscribe runs on the
SDK's server thread (it only reads the last message and logs it; ``Channel.log`` is
thread-safe).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Mapping
from typing import Any

import foxglove
import msgspec
from foxglove.websocket import ServerListener

from adapters.errors import TransportError
from adapters.mcap_record import (
    GEOJSON_SCHEMA,
    LOCATION_FIX_SCHEMA,
    geojson_message,
    location_fix_message,
)
from adapters.topics import TOPIC_VIZ_FIELD, TOPIC_VIZ_OBSTACLES, viz_ugv_topic

__all__ = ["LiveView"]

log = logging.getLogger(__name__)

_GEOJSON = foxglove.Schema(name="foxglove.GeoJSON", encoding="jsonschema",
                           data=msgspec.json.encode(GEOJSON_SCHEMA))
_LOCATION_FIX = foxglove.Schema(name="foxglove.LocationFix", encoding="jsonschema",
                                data=msgspec.json.encode(LOCATION_FIX_SCHEMA))


class _Resend(ServerListener):
    """foxglove-sdk ``ServerListener``: a subscription to a channel whose last message is kept
    sends that message again, so the new subscriber gets it now."""

    def __init__(self) -> None:
        self.view: LiveView | None = None
        self.resent = 0

    def on_subscribe(self, client: Any, channel: Any) -> None:  # noqa: D102 - see the class
        view = self.view
        if view is None:
            return
        try:
            if view._resend(str(channel.topic)):
                self.resent += 1
        except Exception:  # noqa: BLE001 - never let a callback break the SDK's server
            log.exception("foxglove live view: re-send on subscribe failed")


class LiveView:
    """The live view. Start with :meth:`LiveView.start`, end with :meth:`stop`."""

    def __init__(self, server: Any, context: foxglove.Context,
                 listener: _Resend | None = None) -> None:
        self._server = server
        self._context = context
        self._listener = listener
        self._lock = threading.Lock()
        self._last: dict[str, tuple[bytes, int]] = {}     # topic -> (message, log time)
        self._field = foxglove.Channel(TOPIC_VIZ_FIELD, schema=_GEOJSON,
                                       message_encoding="json", context=context)
        self._obstacles = foxglove.Channel(TOPIC_VIZ_OBSTACLES, schema=_GEOJSON,
                                           message_encoding="json", context=context)
        self._ugvs: dict[str, foxglove.Channel] = {}
        self._running = True
        if listener is not None:
            listener.view = self

    @classmethod
    def start(cls, host: str = "127.0.0.1", port: int = 8765, name: str = "fieldgw") -> LiveView:
        """Start the WebSocket server (``port=0``: a free port, see :attr:`port`).

        Raises
        ------
        TransportError
            The server cannot listen there (port in use, bad address).
        """
        context = foxglove.Context()
        listener = _Resend()
        try:
            server = foxglove.start_server(name=name, host=host, port=port, context=context,
                                           server_listener=listener)
        except Exception as e:  # the SDK raises a bare RuntimeError / OSError
            raise TransportError(f"foxglove live view: cannot listen on {host}:{port}: {e}") from e
        return cls(server, context, listener)

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self._server.port)

    def log_field(self, geojson: Mapping[str, Any] | str, t_ns: int) -> None:
        """Show the field as ``foxglove.GeoJSON`` on ``/viz/field`` (kept: sent again to
        every client that subscribes later)."""
        self._log_kept(TOPIC_VIZ_FIELD, self._field, geojson_message(geojson), t_ns)

    def log_obstacles(self, geojson: Mapping[str, Any] | str, t_ns: int) -> None:
        """Show the obstacles as ``foxglove.GeoJSON`` on ``/viz/obstacles`` (kept, as the
        field)."""
        self._log_kept(TOPIC_VIZ_OBSTACLES, self._obstacles, geojson_message(geojson), t_ns)

    def _log_kept(self, topic: str, ch: foxglove.Channel, msg: bytes, t_ns: int) -> None:
        if not self._running:
            return
        with self._lock:
            self._last[topic] = (msg, int(t_ns))
        ch.log(msg, log_time=t_ns)

    def _resend(self, topic: str) -> bool:
        """Log the kept message of ``topic`` again (server thread); True if there was one."""
        with self._lock:
            kept = self._last.get(topic) if self._running else None
        if kept is None:
            return False
        ch = self._field if topic == TOPIC_VIZ_FIELD else self._obstacles
        ch.log(kept[0], log_time=kept[1])
        return True

    @property
    def resent(self) -> int:
        """How many times a kept message was sent again to a new subscriber."""
        return self._listener.resent if self._listener is not None else 0

    def log_ugv(self, ugv: str, lat: float, lon: float, alt: float, t_ns: int,
                heading_deg: float | None = None) -> None:
        """Show a UGV as ``foxglove.LocationFix`` on ``/viz/ugv/<ugv>``."""
        if not self._running:
            return
        ch = self._ugvs.get(ugv)
        if ch is None:
            ch = foxglove.Channel(viz_ugv_topic(ugv), schema=_LOCATION_FIX,
                                  message_encoding="json", context=self._context)
            self._ugvs[ugv] = ch
        ch.log(location_fix_message(ugv, lat, lon, alt, t_ns, heading_deg), log_time=t_ns)

    def topics(self) -> list[str]:
        """The advertised topics."""
        return [TOPIC_VIZ_FIELD, TOPIC_VIZ_OBSTACLES, *(viz_ugv_topic(u) for u in self._ugvs)]

    def stop(self) -> None:
        """Close the channels and stop the server. Idempotent."""
        if not self._running:
            return
        with self._lock:
            self._running = False
        for ch in (self._field, self._obstacles, *self._ugvs.values()):
            with contextlib.suppress(Exception):
                ch.close()
        self._server.stop()
