"""The MAVLink rover bridge: a UGV on Zenoh whose body is an ArduPilot (or PX4) rover.

It listens for the rover's MAVLink (pymavlink ``mavutil`` in one thread), and while the rover's
HEARTBEAT keeps coming it holds the UGV's liveliness token, publishes each
GLOBAL_POSITION_INT as the UGV's state, and drives the rover to each waypoint it receives on
``fieldgw/<field>/ugv/<ugv>/waypoint``:

1. GUIDED mode (``COMMAND_LONG MAV_CMD_DO_SET_MODE``, custom mode 15), until COMMAND_ACK;
2. the target as ``MISSION_ITEM_INT`` with ``current=2`` until MISSION_ACK (or, with
   ``use_reposition``, ``COMMAND_INT MAV_CMD_DO_REPOSITION`` until COMMAND_ACK).

Each step is retried (``retries`` times, ``ack_timeout_s`` apart) when no answer comes.
``hold=true`` sets HOLD mode (4).

The bridge is a MAVLink component of its own: it sends a HEARTBEAT (``MAV_TYPE_ONBOARD_CONTROLLER``,
``MAV_AUTOPILOT_INVALID``; system 250, component 192 by default) at ``heartbeat_hz``, so MAVProxy,
mavlink-router and MAVSDK list and route to it and the rover's GCS-loss failsafe sees a peer;
heartbeats of ground stations and other companions are not taken for the rover's
(docs/mavlink.md).

A PX4 rover (HEARTBEAT autopilot ``MAV_AUTOPILOT_PX4``) is driven the PX4 way, which has no
GUIDED mode and no guided mission item: each waypoint is a ``MAV_CMD_DO_REPOSITION`` (which
switches the mode itself), and ``hold=true`` sets AUTO.LOITER (``DO_SET_MODE`` with main
mode 4 in param2 and sub mode 3 in param3). The node reached is reported when the rover is within
``arrive_m`` of the waypoint. If the heartbeat stops for ``heartbeat_timeout_s`` the token is
dropped (the gateway sees the UGV leave), and declared again when heartbeats return.

When the gateway's liveliness token ``fieldgw/<field>/gateway/alive`` drops, the rover is put
in HOLD (PX4: AUTO.LOITER) at once, as for a ``hold=true`` waypoint; it drives again on the
next waypoint (docs/zenoh.md).
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import logging  # noqa: E402
import math  # noqa: E402
import queue  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any  # noqa: E402

import zenoh  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from adapters.errors import TransportError  # noqa: E402
from adapters.ugv_link import UgvEndpoint  # noqa: E402
from adapters.zenoh_payloads import UgvState, Waypoint  # noqa: E402
from planner.geo import LocalFrame  # noqa: E402

__all__ = ["BridgeOptions", "RoverBridge", "GUIDED", "HOLD", "PX4_HOLD"]

log = logging.getLogger(__name__)
GUIDED, HOLD = 15, 4                    # ArduPilot Rover custom modes
PX4_HOLD = (4, 3)                       # PX4 main mode AUTO, sub mode LOITER


@dataclass(frozen=True)
class BridgeOptions:
    """Settings of :class:`RoverBridge`."""

    ugv: str
    field_id: str
    mavlink_url: str
    target_sysid: int = 0            # 0: the first vehicle heard
    use_reposition: bool = False
    ack_timeout_s: float = 0.5
    retries: int = 5
    heartbeat_timeout_s: float = 3.0
    arrive_m: float = 0.5
    source_system: int = 250
    source_component: int = 192      # MAV_COMP_ID_ONBOARD_COMPUTER2 (the gateway is 191)
    heartbeat_hz: float = 1.0        # our own HEARTBEAT toward the rover (0: none)


class RoverBridge:
    """Runs the bridge until :meth:`stop` (call :meth:`run` on its own thread or the main one).

    Parameters
    ----------
    session : zenoh.Session
        An open session (with a short ``lease_ms``).
    opts : BridgeOptions
    on_ready : callable, optional
        Called once the rover was heard and the UGV endpoint declared.
    """

    def __init__(self, session: zenoh.Session, opts: BridgeOptions,
                 on_ready: Callable[[], None] | None = None) -> None:
        self.session = session
        self.opts = opts
        self.on_ready = on_ready
        try:
            self.mav = mavutil.mavlink_connection(opts.mavlink_url,
                                                  source_system=opts.source_system,
                                                  source_component=opts.source_component)
        except OSError as e:
            raise TransportError(f"mavlink: cannot open {opts.mavlink_url}: {e}") from None
        self.counters: Counter[str] = Counter()
        self._wps: queue.Queue[Waypoint] = queue.Queue()
        self._stop = threading.Event()
        self._endpoint: UgvEndpoint | None = None
        self._sysid = opts.target_sysid
        self._last_hb = 0.0
        self._next_own_hb = 0.0
        self.mode: int | None = None
        self.px4 = False
        self.target: Waypoint | None = None
        self.node: int | None = None
        self.holding = False
        self._frame: LocalFrame | None = None
        self._gateway_lost = threading.Event()

    def _on_gateway(self, alive: bool) -> None:
        """The gateway's token (zenoh thread): a drop asks the main loop to hold the rover."""
        if not alive:
            self._gateway_lost.set()

    def stop(self) -> None:
        self._stop.set()

    # -- MAVLink in ------------------------------------------------------------------------

    def _send_heartbeat(self) -> None:
        """Our HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) at ``heartbeat_hz``: routers and MAVSDK
        see the bridge, and an autopilot's GCS-loss failsafe knows someone is there. Sent
        from :meth:`_recv`, so also while a command waits for its answer."""
        hz = self.opts.heartbeat_hz
        now = time.monotonic()
        if hz <= 0 or now < self._next_own_hb:
            return
        self._next_own_hb = max(self._next_own_hb + 1.0 / hz, now)
        mv = mavutil.mavlink
        try:
            self.mav.mav.heartbeat_send(mv.MAV_TYPE_ONBOARD_CONTROLLER, mv.MAV_AUTOPILOT_INVALID,
                                        0, 0, mv.MAV_STATE_ACTIVE)
            self.counters["tx_heartbeat"] += 1
        except OSError as e:           # udpin before the rover spoke, a serial port gone
            self.counters["tx_heartbeat_failed"] += 1
            log.debug("heartbeat not sent: %s", e)

    def _recv(self, timeout_s: float) -> Any:
        self._send_heartbeat()
        msg = self.mav.recv_match(blocking=True, timeout=min(timeout_s, 0.2))
        if msg is None or msg.get_type() == "BAD_DATA":
            return None
        if self._sysid and msg.get_srcSystem() != self._sysid:
            self.counters["rej_wrong_sysid"] += 1
            return None
        self._dispatch(msg)
        return msg

    def _dispatch(self, msg: Any) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            if (msg.type in (mavutil.mavlink.MAV_TYPE_GCS,
                             mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER)
                    or msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_INVALID):
                return                 # a ground station or a companion (another bridge)
            if not self._sysid:
                self._sysid = msg.get_srcSystem()
            self.mav.target_system = self._sysid
            self.mav.target_component = msg.get_srcComponent()
            self._last_hb = time.monotonic()
            self.mode = int(msg.custom_mode)
            px4 = msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
            if px4 != self.px4:
                self.px4 = px4
                log.info("rover sysid %d is %s", msg.get_srcSystem(),
                         "PX4: waypoints as DO_REPOSITION, hold as AUTO.LOITER" if px4
                         else "ArduPilot")
            self.counters["rx_heartbeat"] += 1
            if self._endpoint is None:
                self._endpoint = UgvEndpoint(self.session, self.opts.field_id, self.opts.ugv,
                                             self._wps.put, on_gateway=self._on_gateway)
                log.info("rover sysid %d heard: UGV %s is alive", self._sysid, self.opts.ugv)
                if self.on_ready is not None:
                    self.on_ready()
                    self.on_ready = None
        elif t == "GLOBAL_POSITION_INT" and self._endpoint is not None:
            self.counters["rx_position"] += 1
            self._publish(msg)

    def _publish(self, msg: Any) -> None:
        lat, lon = msg.lat / 1e7, msg.lon / 1e7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            self.counters["rej_bad_position"] += 1
            return
        if self._frame is None:
            self._frame = LocalFrame(lat, lon)
        if self.target is not None:
            tx, ty = self._frame.to_enu(self.target.lat, self.target.lon)
            x, y = self._frame.to_enu(lat, lon)
            if math.hypot(float(tx) - float(x), float(ty) - float(y)) <= self.opts.arrive_m:
                self.node, self.target = self.target.node, None
        hdg = msg.hdg / 100.0 if msg.hdg != 65535 else 0.0
        speed = math.hypot(msg.vx, msg.vy) / 100.0
        status = ("holding" if self.holding else
                  "driving" if self.target is not None else "idle")
        st = UgvState(t_ns=time.time_ns(), lat=lat, lon=lon, heading_deg=hdg % 360.0,
                      speed_mps=speed, node=self.node, status=status, ugv=self.opts.ugv)
        assert self._endpoint is not None
        self._endpoint.publish_state(st)

    # -- commands ------------------------------------------------------------------------------

    def _until_ack(self, send: Callable[[], None], is_ack: Callable[[Any], bool | None],
                   what: str) -> bool:
        """Send, wait for the answer, retry; True if accepted."""
        for attempt in range(self.opts.retries):
            send()
            self.counters[f"tx_{what}"] += 1
            deadline = time.monotonic() + self.opts.ack_timeout_s
            while (left := deadline - time.monotonic()) > 0:
                msg = self._recv(left)
                if msg is None:
                    continue
                verdict = is_ack(msg)
                if verdict is None:
                    continue
                if verdict:
                    return True
                log.warning("rover refused %s", what)
                self.counters[f"refused_{what}"] += 1
                return False
            if attempt + 1 < self.opts.retries:
                self.counters[f"retry_{what}"] += 1
        log.warning("rover did not answer %s after %d tries", what, self.opts.retries)
        self.counters[f"timeout_{what}"] += 1
        return False

    def _set_mode(self, mode: int, sub_mode: int = 0) -> bool:
        """``DO_SET_MODE``: ArduPilot's custom mode, or PX4's main mode and sub mode."""
        mv = mavutil.mavlink

        def send() -> None:
            self.mav.mav.command_long_send(self._sysid, self.mav.target_component,
                                           mv.MAV_CMD_DO_SET_MODE, 0,
                                           mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode,
                                           sub_mode, 0, 0, 0, 0)

        def ack(m: Any) -> bool | None:
            if m.get_type() == "COMMAND_ACK" and m.command == mv.MAV_CMD_DO_SET_MODE:
                return bool(m.result == mv.MAV_RESULT_ACCEPTED)
            return None

        ok = self._until_ack(send, ack, "set_mode")
        if ok:
            self.mode = (mode << 16 | sub_mode << 24) if self.px4 else mode
        return ok

    def _goto(self, wp: Waypoint) -> bool:
        mv = mavutil.mavlink
        lat_i, lon_i = int(round(wp.lat * 1e7)), int(round(wp.lon * 1e7))
        if self.opts.use_reposition or self.px4:
            def send() -> None:
                self.mav.mav.command_int_send(self._sysid, self.mav.target_component,
                                              mv.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                              mv.MAV_CMD_DO_REPOSITION, 0, 0, -1,
                                              mv.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0,
                                              math.nan, lat_i, lon_i, 0)

            def ack(m: Any) -> bool | None:
                if m.get_type() == "COMMAND_ACK" and m.command == mv.MAV_CMD_DO_REPOSITION:
                    return bool(m.result == mv.MAV_RESULT_ACCEPTED)
                return None
            return self._until_ack(send, ack, "reposition")

        def send_item() -> None:
            self.mav.mav.mission_item_int_send(self._sysid, self.mav.target_component, 0,
                                               mv.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                               mv.MAV_CMD_NAV_WAYPOINT, 2, 1, 0, 0, 0, 0,
                                               lat_i, lon_i, 0, mv.MAV_MISSION_TYPE_MISSION)

        def ack_item(m: Any) -> bool | None:
            if m.get_type() == "MISSION_ACK":
                return bool(m.type == mv.MAV_MISSION_ACCEPTED)
            return None
        return self._until_ack(send_item, ack_item, "mission_item")

    def _apply(self, wp: Waypoint) -> None:
        if wp.hold:
            if self._set_mode(*PX4_HOLD) if self.px4 else self._set_mode(HOLD):
                self.holding, self.target = True, None
            return
        if (not self.px4 and self.mode != GUIDED and not self.opts.use_reposition
                and not self._set_mode(GUIDED)):
            return
        if self._goto(wp):
            self.counters["waypoints_driven"] += 1
            self.holding, self.target, self.node = False, wp, None

    # -- main loop -----------------------------------------------------------------------------

    def run(self) -> None:
        """Process MAVLink and waypoints until :meth:`stop`."""
        try:
            while not self._stop.is_set():
                self._recv(0.05)
                if (self._endpoint is not None
                        and time.monotonic() - self._last_hb > self.opts.heartbeat_timeout_s):
                    log.warning("rover heartbeat lost: dropping UGV %s's token", self.opts.ugv)
                    self._endpoint.close()
                    self._endpoint = None
                    self.counters["heartbeat_lost"] += 1
                if self._gateway_lost.is_set():
                    self._gateway_lost.clear()
                    with self._wps.mutex:     # waypoints sent before it went are void
                        self._wps.queue.clear()
                    log.warning("gateway gone: holding the rover until the next waypoint")
                    self.counters["gateway_lost_hold"] += 1
                    self._apply(Waypoint(seq=0, t_ns=time.time_ns(), node=self.node or 0,
                                         lat=0.0, lon=0.0, x_m=0.0, y_m=0.0, hold=True))
                try:
                    wp = self._wps.get_nowait()
                except queue.Empty:
                    continue
                while not self._wps.empty():   # only the newest waypoint matters
                    wp = self._wps.get_nowait()
                self._apply(wp)
        finally:
            if self._endpoint is not None:
                self._endpoint.close()
            self.mav.close()
