"""A live Foxglove view: foxglove-sdk's WebSocket server with the recording's visual channels.

Open Foxglove (app or https://app.foxglove.dev), "Open connection", "Foxglove WebSocket",
``ws://127.0.0.1:8765``; add a Map panel: it shows ``/viz/field`` and ``/viz/obstacles``
(``foxglove.GeoJSON``) and one marker per ``/viz/ugv/<ugv>`` (``foxglove.LocationFix``).

The channels carry the same JSON messages and schemas as the MCAP recording
(:mod:`adapters.mcap_record`), so a layout made on a recording works live and vice versa.
Single-threaded like the recorder: call it from the gateway's loop thread.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from typing import Any

import foxglove
import msgspec

from adapters.errors import TransportError
from adapters.mcap_record import (
    GEOJSON_SCHEMA,
    LOCATION_FIX_SCHEMA,
    geojson_message,
    location_fix_message,
)
from adapters.topics import TOPIC_VIZ_FIELD, TOPIC_VIZ_OBSTACLES, viz_ugv_topic

__all__ = ["LiveView"]

_GEOJSON = foxglove.Schema(name="foxglove.GeoJSON", encoding="jsonschema",
                           data=msgspec.json.encode(GEOJSON_SCHEMA))
_LOCATION_FIX = foxglove.Schema(name="foxglove.LocationFix", encoding="jsonschema",
                                data=msgspec.json.encode(LOCATION_FIX_SCHEMA))


class LiveView:
    """The live view. Start with :meth:`LiveView.start`, end with :meth:`stop`."""

    def __init__(self, server: Any, context: foxglove.Context) -> None:
        self._server = server
        self._context = context
        self._field = foxglove.Channel(TOPIC_VIZ_FIELD, schema=_GEOJSON,
                                       message_encoding="json", context=context)
        self._obstacles = foxglove.Channel(TOPIC_VIZ_OBSTACLES, schema=_GEOJSON,
                                           message_encoding="json", context=context)
        self._ugvs: dict[str, foxglove.Channel] = {}
        self._running = True

    @classmethod
    def start(cls, host: str = "127.0.0.1", port: int = 8765, name: str = "fieldgw") -> LiveView:
        """Start the WebSocket server (``port=0``: a free port, see :attr:`port`).

        Raises
        ------
        TransportError
            The server cannot listen there (port in use, bad address).
        """
        context = foxglove.Context()
        try:
            server = foxglove.start_server(name=name, host=host, port=port, context=context)
        except Exception as e:  # the SDK raises a bare RuntimeError / OSError
            raise TransportError(f"foxglove live view: cannot listen on {host}:{port}: {e}") from e
        return cls(server, context)

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self._server.port)

    def log_field(self, geojson: Mapping[str, Any] | str, t_ns: int) -> None:
        """Show the field as ``foxglove.GeoJSON`` on ``/viz/field``."""
        if self._running:
            self._field.log(geojson_message(geojson), log_time=t_ns)

    def log_obstacles(self, geojson: Mapping[str, Any] | str, t_ns: int) -> None:
        """Show the obstacles as ``foxglove.GeoJSON`` on ``/viz/obstacles``."""
        if self._running:
            self._obstacles.log(geojson_message(geojson), log_time=t_ns)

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
        self._running = False
        for ch in (self._field, self._obstacles, *self._ugvs.values()):
            with contextlib.suppress(Exception):
                ch.close()
        self._server.stop()
