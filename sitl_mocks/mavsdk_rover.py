"""A test rover on MAVSDK's server plugins: a second, independent MAVLink stack for the bridge.

``python -m sitl_mocks.mavsdk_rover --mavlink udpout://127.0.0.1:PORT [--start LAT,LON]``

:mod:`sitl_mocks.rover` and the bridge both speak MAVLink through pymavlink, so a mistake
pymavlink makes on both ends (framing, target ids, field order, extension fields) would pass
unnoticed. This rover is built on MAVSDK (C++, libmav) as a vehicle: MAVSDK's autopilot
server component sends its HEARTBEAT (``MAV_AUTOPILOT_GENERIC``), TelemetryServer publishes
``GLOBAL_POSITION_INT`` at 10 Hz, and MavlinkDirectServer takes the commands the bridge sends:

- ``COMMAND_LONG`` / ``COMMAND_INT`` ``MAV_CMD_DO_SET_MODE``: custom mode 15 GUIDED, 4 HOLD,
  0 MANUAL (ArduPilot Rover's numbers: a generic autopilot gets the ArduPilot dialogue),
  acknowledged with ``COMMAND_ACK``;
- ``COMMAND_LONG`` ``MAV_CMD_COMPONENT_ARM_DISARM``: armed or disarmed (acknowledged; MAVSDK's
  own HEARTBEAT does not show it, so the bridge takes the accepted ARM for it);
- ``COMMAND_INT`` ``MAV_CMD_DO_REPOSITION``: drive there (acknowledged);
- ``MISSION_ITEM_INT`` with ``current=2`` in GUIDED: drive there (``MISSION_ACK``).

It prints ``READY mavsdk-rover`` once MAVSDK runs, and ``PEER <sysid> <compid,...>`` each
time MAVSDK discovers another system by its HEARTBEAT (that is how a MAVSDK vehicle or
ground station sees the bridge). MAVSDK URLs: ``udpout://HOST:PORT``, ``udpin://HOST:PORT``,
``tcpout://...``, ``serial:///dev/ttyUSB0:57600``.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from planner.geo import LocalFrame

__all__ = ["MavsdkRover", "main"]

GUIDED, HOLD, MANUAL = 15, 4, 0
_MODES = {GUIDED, HOLD, MANUAL}
_CMD_DO_SET_MODE, _CMD_DO_REPOSITION, _CMD_ARM_DISARM = 176, 192, 400
_RESULT_ACCEPTED, _RESULT_DENIED = 0, 2
_MISSION_ACCEPTED, _MISSION_DENIED = 0, 1


class MavsdkRover:
    """The rover: MAVSDK as an autopilot, a point that drives straight to its target."""

    def __init__(self, url: str, lat: float, lon: float, speed_mps: float) -> None:
        from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
        from mavsdk.plugins.mavlink_direct_server.mavlink_direct_server import (
            MavlinkDirectServer,
        )
        from mavsdk.plugins.telemetry_server.telemetry_server import TelemetryServer

        self.sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
        res = self.sdk.add_any_connection(url)
        if res != ConnectionResult.SUCCESS:
            raise RuntimeError(f"{url}: MAVSDK cannot connect ({ConnectionResult(res).name})")
        comp = self.sdk.server_component()
        self.telemetry = TelemetryServer(comp)
        self.direct = MavlinkDirectServer(comp)
        self.frame = LocalFrame(lat, lon)
        self.x_m = self.y_m = 0.0
        self.yaw_rad = math.pi / 2
        self.v_mps = 0.0
        self.speed_mps = speed_mps
        self.mode = MANUAL
        self.armed = False
        self.target: tuple[float, float] | None = None
        self.stop = threading.Event()
        self._lock = threading.Lock()        # MAVSDK calls back on its own threads
        self.peers: dict[int, tuple[int, ...]] = {}
        self.commands = 0
        self.direct.subscribe_command(_CMD_DO_SET_MODE, self._on_command)
        self.direct.subscribe_command(_CMD_DO_REPOSITION, self._on_command)
        self.direct.subscribe_command(_CMD_ARM_DISARM, self._on_command)
        self.direct.subscribe_message("MISSION_ITEM_INT", self._on_mission_item)

    # -- commands (MAVSDK's threads) --------------------------------------------------------

    def _reply(self, name: str, to: Any, fields: dict[str, Any]) -> None:
        from mavsdk.plugins.mavlink_direct_server.mavlink_direct_server import MavlinkMessage

        fields = {"target_system": to.system_id, "target_component": to.component_id,
                  **fields}
        self.direct.send_message(MavlinkMessage(name, 0, 0, to.system_id, to.component_id,
                                                json.dumps(fields)))

    def _on_command(self, msg: Any, _ud: Any) -> None:
        f = json.loads(msg.fields_json)
        cmd = int(f["command"])
        ok = False
        with self._lock:
            self.commands += 1
            if cmd == _CMD_DO_SET_MODE:
                mode = int(f.get("param2") or 0)
                ok = mode in _MODES
                if ok:
                    self._set_mode(mode)
            elif cmd == _CMD_ARM_DISARM:
                self.armed = bool(f.get("param1"))
                if not self.armed:
                    self.target = None
                ok = True
            elif cmd == _CMD_DO_REPOSITION:
                lat, lon = f.get("x"), f.get("y")
                if msg.message_name == "COMMAND_INT" and isinstance(lat, int | float) \
                        and isinstance(lon, int | float):
                    self._set_mode(GUIDED)
                    self._goto(lat / 1e7, lon / 1e7)
                    ok = True
        self._reply("COMMAND_ACK", msg, {"command": cmd, "result": _RESULT_ACCEPTED if ok
                                         else _RESULT_DENIED, "progress": 255,
                                         "result_param2": 0})

    def _on_mission_item(self, msg: Any, _ud: Any) -> None:
        f = json.loads(msg.fields_json)
        with self._lock:
            self.commands += 1
            ok = int(f.get("current", 0)) == 2 and self.mode == GUIDED
            if ok:
                self._goto(f["x"] / 1e7, f["y"] / 1e7)
        self._reply("MISSION_ACK", msg, {"type": _MISSION_ACCEPTED if ok else _MISSION_DENIED,
                                         "mission_type": int(f.get("mission_type", 0)),
                                         "opaque_id": 0})

    def _set_mode(self, mode: int) -> None:
        self.mode = mode
        if mode != GUIDED:
            self.target = None

    def _goto(self, lat: float, lon: float) -> None:
        x, y = self.frame.to_enu(lat, lon)
        self.target = (float(x), float(y))

    # -- the vehicle --------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Drive toward the target (GUIDED only)."""
        with self._lock:
            self.v_mps = 0.0
            if self.mode != GUIDED or self.target is None or not self.armed:
                return
            dx, dy = self.target[0] - self.x_m, self.target[1] - self.y_m
            d = math.hypot(dx, dy)
            run = self.speed_mps * dt_s
            if d <= run:
                self.x_m, self.y_m = self.target
                self.target = None
                return
            self.yaw_rad = math.atan2(dy, dx)
            self.x_m += dx / d * run
            self.y_m += dy / d * run
            self.v_mps = self.speed_mps

    def publish(self) -> None:
        from mavsdk.plugins.telemetry_server.telemetry_server import (
            Heading,
            Position,
            VelocityNed,
        )

        with self._lock:
            lat, lon = self.frame.to_geodetic(self.x_m, self.y_m)
            vn = self.v_mps * math.sin(self.yaw_rad)
            ve = self.v_mps * math.cos(self.yaw_rad)
            hdg = (90.0 - math.degrees(self.yaw_rad)) % 360.0
        self.telemetry.publish_position(Position(float(lat), float(lon), 0.0, 0.0),
                                        VelocityNed(vn, ve, 0.0), Heading(hdg))

    def _note_peers(self) -> None:
        for s in self.sdk.get_systems():
            sid, comps = s.get_system_id(), tuple(s.component_ids())
            if self.peers.get(sid) != comps and comps:
                self.peers[sid] = comps
                print(f"PEER {sid} {','.join(map(str, comps))}", flush=True)

    def run(self) -> None:
        """10 Hz loop until :attr:`stop` is set."""
        last = time.monotonic()
        while not self.stop.is_set():
            now = time.monotonic()
            self.step(now - last)
            last = now
            self.publish()
            self._note_peers()
            self.stop.wait(0.1)

    def close(self) -> None:
        self.sdk.destroy()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl_mocks.mavsdk_rover", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mavlink", required=True, help="MAVSDK URL, e.g. udpout://127.0.0.1:14551")
    p.add_argument("--start", default="38.5382,-121.7617", metavar="LAT,LON")
    p.add_argument("--speed-mps", type=float, default=2.0)
    a = p.parse_args(argv)
    lat, lon = (float(v) for v in a.start.split(","))
    try:
        rover = MavsdkRover(a.mavlink, lat, lon, a.speed_mps)
    except ImportError as e:
        print(f"mavsdk-rover: needs MAVSDK's native binding, mavsdk>=4.1 (pip install "
              f"'mavsdk>=4.1,<5'): {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        print(f"mavsdk-rover: {e}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: rover.stop.set())
    signal.signal(signal.SIGINT, lambda *_: rover.stop.set())
    print("READY mavsdk-rover", flush=True)
    try:
        rover.run()
    finally:
        rover.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
