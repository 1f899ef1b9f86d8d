"""The Foxglove live view: a real WebSocket client on 127.0.0.1 sees the channels and the data."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time
from collections.abc import Iterator
from typing import Any

import pytest

from adapters.errors import TransportError
from gateway.runtime.foxglove_live import LiveView

FIELD = {"type": "FeatureCollection", "features": []}


class WsClient:
    """Just enough RFC 6455 for the Foxglove WebSocket protocol."""

    def __init__(self, port: int, timeout_s: float = 5.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n".encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self._fill()
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

    def _fill(self) -> None:
        data = self.sock.recv(65536)
        if not data:
            raise ConnectionError("closed")
        self.buf += data

    def _take(self, n: int) -> bytes:
        while len(self.buf) < n:
            self._fill()
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """One (opcode, payload) frame from the server (unmasked, unfragmented)."""
        b0, b1 = self._take(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._take(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._take(8))[0]
        return b0 & 0x0F, self._take(n)

    def send_json(self, obj: Any) -> None:
        payload = json.dumps(obj).encode()
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126
                                else bytes([0x80 | 126]) + struct.pack(">H", n))
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def frames(self, deadline_s: float) -> Iterator[tuple[int, bytes]]:
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            try:
                yield self.recv()
            except TimeoutError:
                return

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def view() -> Iterator[LiveView]:
    v = LiveView.start(host="127.0.0.1", port=0)
    try:
        yield v
    finally:
        v.stop()


@pytest.mark.timeout(60)
def test_client_sees_channels_and_data(view: LiveView) -> None:
    assert view.port > 0
    view.log_field(FIELD, 1)
    view.log_ugv("ugv1", 47.0, 8.0, 400.0, 2)
    client = WsClient(view.port, timeout_s=0.5)
    try:
        channels: dict[str, dict[str, Any]] = {}
        for op, data in client.frames(10.0):
            if op == 1:
                msg = json.loads(data)
                if msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
            if {"/viz/field", "/viz/obstacles", "/viz/ugv/ugv1"} <= set(channels):
                break
        assert channels["/viz/field"]["schemaName"] == "foxglove.GeoJSON"
        assert channels["/viz/obstacles"]["schemaName"] == "foxglove.GeoJSON"
        assert channels["/viz/ugv/ugv1"]["schemaName"] == "foxglove.LocationFix"
        assert {c["encoding"] for c in channels.values()} == {"json"}
        assert all(c["schemaEncoding"] == "jsonschema" for c in channels.values())
        assert json.loads(channels["/viz/ugv/ugv1"]["schema"])["title"] == "foxglove.LocationFix"

        client.send_json({"op": "subscribe", "subscriptions": [
            {"id": 7, "channelId": channels["/viz/ugv/ugv1"]["id"]}]})
        fix = None
        deadline = time.monotonic() + 10.0
        while fix is None and time.monotonic() < deadline:
            view.log_ugv("ugv1", 47.5, 8.25, 401.0, 3_000_000_123, heading_deg=0.0)
            for op, data in client.frames(0.3):
                if op == 2 and data[0] == 1:
                    sub_id, log_time = struct.unpack_from("<IQ", data, 1)
                    assert sub_id == 7 and log_time == 3_000_000_123
                    fix = json.loads(data[13:])
                    break
        assert fix is not None, "no message data within 10 s"
        assert (fix["latitude"], fix["longitude"], fix["altitude"]) == (47.5, 8.25, 401.0)
        assert fix["timestamp"] == {"sec": 3, "nsec": 123}

        view.log_ugv("ugv2", 47.0, 8.0, 0.0, 4)     # a UGV joining: advertised live
        seen = False
        for op, data in client.frames(10.0):
            if op == 1 and json.loads(data)["op"] == "advertise":
                seen = any(c["topic"] == "/viz/ugv/ugv2" for c in json.loads(data)["channels"])
                if seen:
                    break
        assert seen
        assert view.topics() == ["/viz/field", "/viz/obstacles", "/viz/ugv/ugv1", "/viz/ugv/ugv2"]
    finally:
        client.close()


def test_port_in_use_is_a_transport_error(view: LiveView) -> None:
    with pytest.raises(TransportError, match=str(view.port)):
        LiveView.start(port=view.port)


def test_stop_closes_the_port() -> None:
    v = LiveView.start(port=0)
    port = v.port
    v.stop()
    v.stop()                                       # idempotent
    v.log_ugv("ugv1", 0, 0, 0, 1)                  # ignored after stop
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        except OSError:
            return
        time.sleep(0.05)
    pytest.fail("server still accepting after stop()")


def _advertised(client: WsClient, topics: set[str], deadline_s: float) -> dict[str, int]:
    ids: dict[str, int] = {}
    for op, data in client.frames(deadline_s):
        if op == 1:
            msg = json.loads(data)
            if msg["op"] == "advertise":
                ids.update({c["topic"]: c["id"] for c in msg["channels"]})
        if topics <= set(ids):
            break
    return ids


def _data_on(client: WsClient, sub_id: int, deadline_s: float) -> tuple[int, bytes] | None:
    for op, data in client.frames(deadline_s):
        if op == 2 and data[0] == 1:
            got_sub, log_time = struct.unpack_from("<IQ", data, 1)
            if got_sub == sub_id:
                return log_time, data[13:]
    return None


@pytest.mark.timeout(60)
def test_a_client_connecting_late_gets_the_field(view: LiveView) -> None:
    """/viz/field is logged once at start-up; a client that connects (and subscribes) later
    still gets it, as does a second one, without the gateway logging it again."""
    field = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"kind": "row"},
         "geometry": {"type": "Polygon", "coordinates": [[[8.0, 47.0], [8.001, 47.0],
                                                          [8.001, 47.0001], [8.0, 47.0]]]}}]}
    view.log_field(field, 1_111)                 # start-up, nobody connected
    view.log_obstacles({"type": "FeatureCollection", "features": []}, 2_222)
    time.sleep(0.3)                              # well after start-up
    for n, sub_id in enumerate((11, 12), start=1):
        client = WsClient(view.port, timeout_s=0.3)
        try:
            ids = _advertised(client, {"/viz/field", "/viz/obstacles"}, 10.0)
            client.send_json({"op": "subscribe", "subscriptions": [
                {"id": sub_id, "channelId": ids["/viz/field"]},
                {"id": sub_id + 100, "channelId": ids["/viz/obstacles"]}]})
            got = _data_on(client, sub_id, 10.0)
            assert got is not None, f"client {n}: no /viz/field within 10 s"
            log_time, payload = got
            assert log_time == 1_111
            assert json.loads(json.loads(payload)["geojson"]) == field
        finally:
            client.close()
    assert view.resent >= 2


@pytest.mark.timeout(60)
def test_no_field_yet_means_nothing_to_resend(view: LiveView) -> None:
    client = WsClient(view.port, timeout_s=0.3)
    try:
        ids = _advertised(client, {"/viz/field"}, 10.0)
        client.send_json({"op": "subscribe", "subscriptions": [
            {"id": 5, "channelId": ids["/viz/field"]}]})
        assert _data_on(client, 5, 1.0) is None
        view.log_field(FIELD, 9)                 # the field arrives: sent to the subscriber
        got = _data_on(client, 5, 10.0)
        assert got is not None and got[0] == 9
    finally:
        client.close()
