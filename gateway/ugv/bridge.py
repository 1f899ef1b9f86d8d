"""The MAVLink rover bridge: a UGV on Zenoh whose body is an ArduPilot (or PX4) rover.

The whole behaviour, for users, is in docs/rover-bridge.md; in short, per phase (the UGV's
``status`` on Zenoh in brackets):

1. **connecting** (``starting``): no HEARTBEAT of an autopilot yet (ground stations and
   companions are never taken for the rover). On a TCP link that closes, the bridge
   reconnects every second.
2. **bring-up** (``starting``, then ``unavailable`` after ``ready_timeout_s``): it asks for
   the streams it needs (``SET_MESSAGE_INTERVAL``), reads ``WP_RADIUS`` and waits until the
   autopilot reports a 3D GPS fix and an EKF that uses it (:class:`~gateway.ugv.autopilot.Health`).
   No ARM goes out before that (an ARM that reaches ArduPilot SITL with its first HEARTBEAT
   crashes it). Then GUIDED (ArduPilot), ``DO_CHANGE_SPEED`` if a speed is set, ARM; each
   refusal (``COMMAND_ACK`` result, the autopilot's ``STATUSTEXT``) is logged with its reason,
   carried in the state's ``reason`` and retried with a backoff that doubles up to
   ``backoff_max_s``. Only when the HEARTBEAT shows the rover armed (and in GUIDED) is the
   UGV's liveliness token declared: the gateway sees it join.
3. **ready** (``idle`` / ``driving`` / ``holding``): waypoints drive it (ArduPilot: guided
   ``MISSION_ITEM_INT`` or ``DO_REPOSITION``; PX4: OFFBOARD with position setpoints streamed
   at 10 Hz, ``DO_REPOSITION`` where OFFBOARD is denied); the node is reported
   when the rover's own ``GLOBAL_POSITION_INT`` is within ``arrive_m`` of it. ``hold=true``,
   and the gateway's liveliness token dropping, put it in HOLD (PX4: AUTO.LOITER) at once.
4. **manual** (``manual``): someone else changed the mode (MANUAL, ACRO, HOLD the bridge did
   not set, RTL of a failsafe, ...) or disarmed it. The bridge stops commanding it, drops the
   token (the gateway shares its cells among the others) and never switches it back. It
   rejoins when the operator returns it to GUIDED, armed (ArduPilot), or on :meth:`rejoin`
   (``kill -USR1`` to ``fieldgw ugv-bridge``), which repeats the bring-up.

A rover whose HEARTBEAT stops for ``heartbeat_timeout_s``, or that rebooted
(``time_boot_ms`` went back), leaves (token dropped) and goes through bring-up again.

The bridge is a MAVLink component of its own: it sends a HEARTBEAT (``MAV_TYPE_ONBOARD_CONTROLLER``,
``MAV_AUTOPILOT_INVALID``; system 250, component 192 by default) at ``heartbeat_hz``, so MAVProxy,
mavlink-router and MAVSDK list and route to it and the rover's GCS-loss failsafe sees a peer
(docs/mavlink.md, docs/rover-bridge.md).
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import contextlib  # noqa: E402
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
from planner.kinematics import turn_deg  # noqa: E402

from .autopilot import (  # noqa: E402
    GUIDED,
    HOLD,
    Health,
    ardurover_turn_radius,
    mode_name,
    takeover_reason,
    turn_refusal,
)

__all__ = ["BridgeOptions", "RoverBridge", "GUIDED", "HOLD", "PX4_HOLD", "CONNECTING",
           "STARTING", "READY", "MANUAL"]

log = logging.getLogger(__name__)
PX4_HOLD = (4, 3)                       # PX4 main mode AUTO, sub mode LOITER
PX4_OFFBOARD = (6, 0)
#: SET_POSITION_TARGET_GLOBAL_INT to PX4 in OFFBOARD, per second (PX4 leaves OFFBOARD after
#: COM_OF_LOSS_T, 1 s, without one)
_SETPOINT_HZ = 10.0
#: type_mask: position only (velocity, acceleration, yaw and yaw rate ignored)
_POSITION_ONLY = 0x0DF8
#: type_mask: velocity only (a zero velocity: stop where it is)
_VELOCITY_ONLY = 0x0DC7
CONNECTING, STARTING, READY, MANUAL = "connecting", "starting", "ready", "manual"
_ARMED = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
#: Streams asked for at bring-up (message id -> Hz of the autopilot's clock).
_STREAMS = {33: 10.0, 24: 2.0, 193: 2.0, 1: 2.0}   # GLOBAL_POSITION_INT, GPS_RAW_INT, EKF, SYS
#: An autopilot that sent no GPS, EKF or SYS_STATUS report by this many HEARTBEATs is taken
#: as ready on its position alone (a minimal autopilot; ArduPilot and PX4 send all three).
_NO_HEALTH_HEARTBEATS = 3
#: The loop reads the link at least every 0.2 s: a longer gap means the bridge stood still.
_STALL_S = 1.0
#: PX4 Ackermann rover parameters whose ratio is the turning radius (``turn_radius_auto``)
_ACKERMANN = ("RA_WHEEL_BASE", "RA_MAX_STR_ANG")
#: ArduRover's (``turn_radius_auto``): a skid-steer rover (an output on ThrottleLeft 73 or
#: ThrottleRight 74) that pivots (WP_PIVOT_ANGLE > 0) turns on the spot; any other turns on
#: TURN_RADIUS
_ARDUROVER = ("TURN_RADIUS", "WP_PIVOT_ANGLE", *(f"SERVO{i}_FUNCTION" for i in range(1, 5)))
#: ``turn_radius_auto``: a PX4 rover that has answered neither in this long is no Ackermann one
_RA_WAIT_S = 5.0
_RESULTS = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
            4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}


@dataclass(frozen=True)
class BridgeOptions:
    """Settings of :class:`RoverBridge` (the CLI flags of ``fieldgw ugv-bridge``)."""

    ugv: str
    field_id: str
    mavlink_url: str
    target_sysid: int = 0            # 0: the first vehicle heard
    use_reposition: bool = False
    ack_timeout_s: float = 0.5
    retries: int = 5
    heartbeat_timeout_s: float = 3.0
    arrive_m: float = 1.0            # the node is reached within this of the rover's position
    source_system: int = 250
    source_component: int = 192      # MAV_COMP_ID_ONBOARD_COMPUTER2 (the gateway is 191)
    heartbeat_hz: float = 1.0        # our own HEARTBEAT toward the rover (0: none)
    ready_timeout_s: float = 120.0   # not ready by then: reported unavailable (still tried)
    speed_mps: float = 0.0           # DO_CHANGE_SPEED per target (0: the autopilot's own)
    backoff_s: float = 1.0           # first wait after a refusal; doubles per refusal
    backoff_max_s: float = 8.0
    state_hz: float = 10.0           # UGV states published per second (at most)
    request_streams: bool = True     # SET_MESSAGE_INTERVAL for the streams bring-up needs
    turn_radius_m: float = 0.0       # the vehicle's minimum turning radius (0: on the spot)
    #: PX4: read the turning radius from the autopilot at bring-up (Ackermann: RA_WHEEL_BASE
    #: / tan(RA_MAX_STR_ANG)) instead of ``turn_radius_m``; ready only once it is known
    turn_radius_auto: bool = False
    lane_half_width_m: float = 0.5   # room each side of a lattice line (plants beyond)
    #: a waypoint that turns by more than ``corner_deg`` from the leg being driven goes to the
    #: autopilot only once the rover has stopped (slower than ``corner_stop_mps``) within
    #: ``arrive_m`` of the leg's end: the node is reported at ``arrive_m``, but the turn is
    #: made on the node, and the next leg starts there, on the lattice line (0: at once)
    corner_stop_mps: float = 0.1
    #: a hold on a node the rover stands off by more than this (within ``arrive_m``) while
    #: driving nowhere (the start node) drives it onto the node (``_settle_onto``)
    settle_m: float = 0.05
    #: a leg that starts more than ``settle_m`` off its lattice line goes first to a point
    #: this far along the line (then on to its node without a stop): the rover joins the
    #: line there, not at the far node (0: straight to the node)
    lead_in_m: float = 0.5
    corner_deg: float = 20.0
    #: PX4 in OFFBOARD: the setpoint streamed is a point this far ahead of the rover along
    #: the leg's lattice line (the node once that is nearer), not the node: PX4 steers
    #: straight at its setpoint, so a leg started 0.1-0.15 m off the line drove at a slant
    #: and crossed it, into the row (0: the node)
    carrot_m: float = 1.0
    #: a rover that has stopped (slower than ``corner_stop_mps`` for
    #: :data:`STOPPED_SHORT_STATES` positions) within this of its node, but not within
    #: ``arrive_m``, has arrived there: it comes no nearer (PX4's Ackermann rover stopped 0.27
    #: m short of a node of the tractor's lane and crawled there 3 s, the gateway taking it
    #: for under way, until the tractor came; 0: only ``arrive_m``)
    stop_arrive_m: float = 0.4
    #: ArduPilot: the GUIDED target of a leg (0.5 m or longer) goes this far short of its
    #: node, along the way from the rover to it: the autopilot stops that much past its
    #: target (ArduRover 4.6.2 SITL with the demo's parameters: 0.073 m on average, 0.00-0.11
    #: m, over 91 stops), and a rover driving toward the tractor's lane stopped past its node
    #: toward it (0.9 m off the tractor passing while it pivoted there); 0: the node itself
    stop_overshoot_m: float = 0.0


#: consecutive stopped positions (GLOBAL_POSITION_INT, 10 a second of the autopilot's clock)
#: within ``stop_arrive_m`` of its node that make a rover arrived there
STOPPED_SHORT_STATES = 5


class RoverBridge:
    """Runs the bridge until :meth:`stop` (call :meth:`run` on its own thread or the main one).

    Parameters
    ----------
    session : zenoh.Session
        An open session (with a short ``lease_ms``).
    opts : BridgeOptions
    on_ready : callable, optional
        Called once, the first time the rover is ready (armed, GUIDED) and the UGV's token
        declared.
    on_status : callable, optional
        ``on_status(status, reason)`` at each change of the UGV's status or reason
        (``starting``, ``unavailable``, ``manual``, ``idle``, ...).
    """

    def __init__(self, session: zenoh.Session, opts: BridgeOptions,
                 on_ready: Callable[[], None] | None = None,
                 on_status: Callable[[str, str], None] | None = None) -> None:
        self.session = session
        self.opts = opts
        self.on_ready = on_ready
        self.on_status = on_status
        self.counters: Counter[str] = Counter()
        self._wps: queue.Queue[Waypoint] = queue.Queue()
        self._stop = threading.Event()
        self._rejoin = threading.Event()
        self._endpoint: UgvEndpoint | None = None
        self._sysid = opts.target_sysid
        self._last_hb = 0.0
        self._last_recv = 0.0
        self._next_own_hb = 0.0
        self._link_dead = False
        self._next_connect = 0.0
        self.mav: Any = None
        self._open_link(raise_errors=True)
        self.mode: int | None = None
        self.armed = False
        self._was_armed = False          # the HEARTBEAT showed it armed since we armed it
        self._arm_acked = False          # an ARM was accepted (autopilots that never say)
        self._arm_t = 0.0
        self.px4 = False
        self.px4_offboard: bool | None = None   # PX4 took OFFBOARD (None: not tried yet)
        self._px4_mode: int | None = None       # PX4: the custom_mode the bridge last set
        self._sp: tuple[int, int] | None = None  # PX4 OFFBOARD: the setpoint streamed
        #: PX4 OFFBOARD: the leg's line (its setpoint, start x, y, end x, y) for ``carrot_m``
        self._line: tuple[tuple[int, int], float, float, float, float] | None = None
        #: the last leg driven (a hold does not forget it), or the first hold: the start node
        self._from: Waypoint | None = None
        self._next_sp = 0.0
        self._stop_sp = False                  # PX4 OFFBOARD: streaming a zero velocity
        #: (a car-like rover held on a setpoint it has overshot: ``_passed``)
        self.autopilot = -1
        self.health = Health()
        self.phase = CONNECTING
        self.reason = f"no HEARTBEAT from an autopilot on {opts.mavlink_url} yet"
        self.unavailable = False
        self._phase_t = time.monotonic()
        self._bringup_t = time.monotonic()
        self._next_try = 0.0
        self._refusals = 0
        self._hb_count = 0
        self._commanding = False         # our own command in flight: HEARTBEATs not judged
        self._given = False              # a person gave it back (SIGUSR1): take it as it is
        self._retry: tuple[Waypoint, float] | None = None   # a waypoint refused for now
        self._corner: tuple[Waypoint, float] | None = None  # waiting for the leg's end
        #: a lead-in being driven: (its point, the waypoint after it)
        self._lead: tuple[Waypoint, Waypoint] | None = None
        self._lead_t, self._lead_moved = 0.0, False
        self._standoff = False       # holding on a stand-off point beside its node
        #: a stand-off hold waiting for the rover to stop on its node (and since when)
        self._standoff_wait: tuple[Waypoint, float] | None = None
        self._leg: Waypoint | None = None    # the last waypoint driven (reported or not)
        self._takeover: str | None = None
        self.target: Waypoint | None = None
        self.node: int | None = None
        self.holding = False
        self._frame: LocalFrame | None = None
        self._pos: Any = None
        self._stopped_n = 0                  # consecutive stopped positions short of the node
        self._next_state = 0.0
        self._published: tuple[str, str] | None = None
        self._gateway_lost = threading.Event()
        self.wp_radius_m: float | None = None
        #: the minimum turning radius the bridge judges turns with (``turn_radius_m``, or read
        #: from a PX4 Ackermann rover with ``turn_radius_auto``; None: not read yet)
        self.turn_radius_m: float | None = None if opts.turn_radius_auto else opts.turn_radius_m
        self._ra: dict[str, float] = {}
        self.ready_s: float | None = None    # bring-up time of the last bring-up

    # -- control from other threads -----------------------------------------------------------

    def _on_gateway(self, alive: bool) -> None:
        """The gateway's token (zenoh thread): a drop asks the main loop to hold the rover."""
        if not alive:
            self._gateway_lost.set()

    def stop(self) -> None:
        self._stop.set()

    def rejoin(self) -> None:
        """A person says the rover is the bridge's again (``kill -USR1``): from ``manual`` or
        ``unavailable``, bring-up is repeated (GUIDED, arm) and the UGV rejoins."""
        self._rejoin.set()

    # -- the MAVLink link --------------------------------------------------------------------

    def _open_link(self, raise_errors: bool = False) -> bool:
        url = self.opts.mavlink_url
        try:
            self.mav = mavutil.mavlink_connection(url, source_system=self.opts.source_system,
                                                  source_component=self.opts.source_component,
                                                  retries=0)
        except (OSError, ConnectionError) as e:
            if raise_errors and not url.startswith("tcp:"):
                raise TransportError(f"mavlink: cannot open {url}: {e}") from None
            self.counters["connect_failed"] += 1
            self.mav = None
            return False
        # pymavlink would print and loop on a closed TCP link: we reconnect ourselves
        if isinstance(self.mav, mavutil.mavtcp):
            self.mav.handle_eof = self.mav.handle_disconnect = self._on_link_closed
        self._link_dead = False
        return True

    def _on_link_closed(self) -> None:
        if not self._link_dead:
            log.warning("mavlink: %s closed by the autopilot", self.opts.mavlink_url)
            self.counters["link_closed"] += 1
        self._link_dead = True

    def _reconnect(self, now: float) -> None:
        """A closed TCP link: close it and try again once a second."""
        if now < self._next_connect:
            return
        self._next_connect = now + 1.0
        if self.mav is not None:
            with contextlib.suppress(OSError):
                self.mav.close()
            self.mav = None
        if self._open_link():
            log.info("mavlink: %s connected again", self.opts.mavlink_url)
            self.counters["reconnected"] += 1

    def _send_heartbeat(self) -> None:
        """Our HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) at ``heartbeat_hz``: routers and MAVSDK
        see the bridge, and an autopilot's GCS-loss failsafe knows someone is there. Sent
        from :meth:`_recv`, so also while a command waits for its answer."""
        hz = self.opts.heartbeat_hz
        now = time.monotonic()
        if hz <= 0 or now < self._next_own_hb or self.mav is None or self._link_dead:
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

    def _send_setpoint(self) -> None:
        """PX4 in OFFBOARD: the current target as SET_POSITION_TARGET_GLOBAL_INT at
        :data:`_SETPOINT_HZ`, also while a command waits for its answer and after arrival
        (PX4 would leave OFFBOARD after ``COM_OF_LOSS_T`` without one: its offboard-loss
        failsafe, which the bridge then reports as a takeover)."""
        now = time.monotonic()
        if (self._sp is None and not self._stop_sp) or now < self._next_sp or self.mav is None \
                or self._link_dead:
            return
        self._next_sp = max(self._next_sp + 1.0 / _SETPOINT_HZ, now)
        mv = mavutil.mavlink
        if self._sp is not None and self.holding and self._passed(self._sp):
            # a car-like rover held on a point it has overshot: it stops where it is. Kept on
            # the point, PX4's Ackermann rover drove a loop back to it 12 s later, through
            # the row and to 0.47 m from the tractor passing its node
            self._sp, self._stop_sp = None, True
            self.counters["hold_passed_setpoint"] += 1
        if self._sp is None:                 # held past its setpoint: stop, and stay stopped
            self._send("setpoint", lambda: self.mav.mav.set_position_target_global_int_send(
                0, self._sysid, self.mav.target_component, mv.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                _VELOCITY_ONLY, 0, 0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0))
            return
        lat_i, lon_i = self._carrot() or self._sp
        self._send("setpoint", lambda: self.mav.mav.set_position_target_global_int_send(
            0, self._sysid, self.mav.target_component, mv.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            _POSITION_ONLY, lat_i, lon_i, 0.0, 0, 0, 0, 0, 0, 0, 0, 0))

    def _passed(self, sp: tuple[int, int]) -> bool:
        """A car-like rover (a turning radius) has the setpoint ``sp`` behind it: more than
        90° off the way it faces and more than ``settle_m`` away."""
        msg = self._pos
        if (self.turn_radius_m or 0.0) <= 0 or msg is None or self._frame is None \
                or msg.hdg == 65535:
            return False
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        tx, ty = self._xy(sp[0] / 1e7, sp[1] / 1e7)
        if math.hypot(tx - x, ty - y) <= self.opts.settle_m:
            return False
        return turn_deg(msg.hdg / 100.0, math.degrees(math.atan2(tx - x, ty - y))) > 90.0

    def _carrot(self) -> tuple[int, int] | None:
        """The setpoint ``carrot_m`` ahead of the rover's projection on its leg's lattice
        line, or None (the node itself: no line, the node nearer, the rover more than
        ``lane_half_width_m`` off the line)."""
        line, msg = self._line, self._pos
        if line is None or line[0] != self._sp or msg is None or self._frame is None \
                or self.opts.carrot_m <= 0:
            return None
        _sp, ax, ay, bx, by = line
        L = math.hypot(bx - ax, by - ay)
        if L < 1e-3:
            return None
        ux, uy = (bx - ax) / L, (by - ay) / L
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        along = (x - ax) * ux + (y - ay) * uy
        if along < 0.0 or abs((x - ax) * uy - (y - ay) * ux) > self.opts.lane_half_width_m:
            return None
        t = along + self.opts.carrot_m
        if t >= L:
            return None
        lat, lon = self._frame.to_geodetic(ax + ux * t, ay + uy * t)
        self.counters["carrot_setpoints"] += 1
        return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7))

    def _leg_line(self, wp: Waypoint) -> tuple[tuple[int, int], float, float, float,
                                               float] | None:
        """PX4 in OFFBOARD: the lattice line of the leg to ``wp`` for :meth:`_carrot`, from
        the node of the last leg driven (held there or not) when the rover is within
        ``lane_half_width_m`` of it; else None (the setpoint is the node)."""
        prev, msg = self._from, self._pos
        if not self.px4 or self._sp is None or prev is None or msg is None \
                or self._frame is None or self.opts.carrot_m <= 0:
            return None
        ax, ay = self._xy(prev.lat, prev.lon)
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        if math.hypot(x - ax, y - ay) > self.opts.lane_half_width_m:
            return None
        return (self._sp, ax, ay, *self._xy(wp.lat, wp.lon))

    def _recv(self, timeout_s: float) -> Any:
        if self.mav is None or self._link_dead:
            time.sleep(min(timeout_s, 0.05))
            return None
        self._check_stall()
        self._last_recv = time.monotonic()
        self._send_heartbeat()
        self._send_setpoint()
        try:
            msg = self.mav.recv_match(blocking=True, timeout=min(timeout_s, 0.2))
        except OSError as e:
            log.warning("mavlink: %s: %s", self.opts.mavlink_url, e)
            self._on_link_closed()
            return None
        if msg is None or msg.get_type() == "BAD_DATA":
            return None
        if self._sysid and msg.get_srcSystem() != self._sysid:
            self.counters["rej_wrong_sysid"] += 1
            return None
        self._dispatch(msg)
        return msg

    def _check_stall(self) -> None:
        """The bridge itself stood still (SIGSTOP, a swapped-out machine) since it last read
        the link: what the rover said meanwhile is in the socket. Read it all, so that a
        takeover or a failsafe meanwhile is known before the bridge acts on anything (the
        gateway's token may have dropped meanwhile, too)."""
        now = time.monotonic()
        if not self._last_recv or now - self._last_recv <= _STALL_S or self.phase == CONNECTING:
            return
        log.warning("the bridge stalled for %.1f s: reading what the rover said meanwhile",
                    now - self._last_recv)
        self.counters["bridge_stalled"] += 1
        self._last_recv = now
        self._drain()
        self._last_hb = max(self._last_hb, time.monotonic() - 1.0)

    def _drain(self, max_msgs: int = 20000) -> None:
        """Read every message waiting in the link (after a stall: the rover's mode now, a
        takeover meanwhile, is known before the bridge acts on anything)."""
        if self.mav is None or self._link_dead:
            return
        for _ in range(max_msgs):
            try:
                msg = self.mav.recv_match(blocking=False)
            except OSError:
                self._on_link_closed()
                return
            if msg is None:
                return
            if msg.get_type() != "BAD_DATA" and not (
                    self._sysid and msg.get_srcSystem() != self._sysid):
                self._dispatch(msg)

    def _send(self, what: str, fn: Callable[[], None]) -> None:
        try:
            fn()
            self.counters[f"tx_{what}"] += 1
        except OSError as e:
            self.counters[f"tx_{what}_failed"] += 1
            log.debug("%s not sent: %s", what, e)

    def _dispatch(self, msg: Any) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            self._on_heartbeat(msg)
            return
        if self.phase == CONNECTING:
            return
        text = self.health.update(msg, time.monotonic())
        if text is not None:
            log.info("autopilot says: %s", text)
            self.counters["rx_statustext"] += 1
        if t == "GLOBAL_POSITION_INT":
            self.counters["rx_position"] += 1
            self._position(msg)
        elif t == "PARAM_VALUE":
            name = str(msg.param_id).strip("\x00")
            if name == "RO_SPEED_LIM":
                log.info("rover RO_SPEED_LIM %.2f m/s", msg.param_value)
            if name in self._kinematics() and self.opts.turn_radius_auto \
                    and self.turn_radius_m is None:
                self._ra[name] = float(msg.param_value)
                if len(self._ra) == len(_ACKERMANN) and self.px4:
                    wb, ang = self._ra["RA_WHEEL_BASE"], self._ra["RA_MAX_STR_ANG"]
                    self.turn_radius_m = wb / math.tan(ang) if 0 < ang < math.pi / 2 else 0.0
                    log.info("PX4 Ackermann rover: RA_WHEEL_BASE %.3f m, RA_MAX_STR_ANG %.4f "
                             "rad: minimum turning radius %.3f m", wb, ang, self.turn_radius_m)
                elif len(self._ra) == len(_ARDUROVER) and not self.px4:
                    self.turn_radius_m = ardurover_turn_radius(self._ra)
                    log.info("ArduRover: TURN_RADIUS %.2f m, WP_PIVOT_ANGLE %g, outputs %s: "
                             "minimum turning radius %.2f m", self._ra["TURN_RADIUS"],
                             self._ra["WP_PIVOT_ANGLE"],
                             [int(self._ra[f"SERVO{i}_FUNCTION"]) for i in range(1, 5)],
                             self.turn_radius_m)
            if name == "WP_RADIUS":
                self.wp_radius_m = float(msg.param_value)
                log.info("rover WP_RADIUS %.2f m; the bridge reports a node reached within "
                         "%.2f m of the rover's own position (--arrive-m)", self.wp_radius_m,
                         self.opts.arrive_m)

    def _on_heartbeat(self, msg: Any) -> None:
        mv = mavutil.mavlink
        if (msg.type in (mv.MAV_TYPE_GCS, mv.MAV_TYPE_ONBOARD_CONTROLLER)
                or msg.autopilot == mv.MAV_AUTOPILOT_INVALID):
            return                 # a ground station or a companion (another bridge)
        if not self._sysid:
            self._sysid = msg.get_srcSystem()
        self.mav.target_system = self._sysid
        self.mav.target_component = msg.get_srcComponent()
        self._last_hb = time.monotonic()
        self._hb_count += 1
        self.autopilot = int(msg.autopilot)
        # ArduPilot's and PX4's HEARTBEAT tell their mode; another autopilot's custom_mode
        # means what it likes: there the mode is the one the bridge last set
        if self._known() or self.mode is None:
            self.mode = int(msg.custom_mode)
        self.armed = bool(msg.base_mode & _ARMED)
        if self.armed and self._arm_acked:
            self._was_armed = True
        px4 = msg.autopilot == mv.MAV_AUTOPILOT_PX4
        if px4 != self.px4:
            self.px4 = self.health.px4 = px4
            log.info("rover sysid %d is PX4: waypoints as DO_REPOSITION, hold as AUTO.LOITER",
                     msg.get_srcSystem())
        self.counters["rx_heartbeat"] += 1
        if self.phase == CONNECTING:
            log.info("rover sysid %d heard (%s, %s, %s): bring-up", self._sysid,
                     "PX4" if px4 else "ArduPilot" if msg.autopilot == 3 else
                     f"autopilot {msg.autopilot}", mode_name(px4, self.mode),
                     "armed" if self.armed else "disarmed")
            self._start_bringup()
        elif self.phase == READY and not self._commanding and self._takeover is None \
                and self._known():
            self._takeover = takeover_reason(self.px4, self.mode, self.armed, self.holding,
                                             self._was_armed, self._px4_mode)

    def _known(self) -> bool:
        """ArduPilot or PX4: an autopilot whose HEARTBEAT reports its mode and arming."""
        return self.autopilot in (mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                  mavutil.mavlink.MAV_AUTOPILOT_PX4)

    # -- phases ------------------------------------------------------------------------------

    def _set_phase(self, phase: str, reason: str) -> None:
        if phase != self.phase:
            log.info("UGV %s: %s -> %s%s", self.opts.ugv, self.phase, phase,
                     f" ({reason})" if reason else "")
            self.phase = phase
            self._phase_t = time.monotonic()
        self.reason = reason
        alive = phase == READY
        self._next_state = 0.0             # publish the change at once
        if self._endpoint is not None and self._endpoint.alive != alive:
            if not alive:                  # the reason first, then the token goes
                self._publish_state(time.monotonic())
            try:
                self._endpoint.set_alive(alive)
            except TransportError as e:
                log.warning("%s", e)
            self._next_state = 0.0

    def _start_bringup(self, given: bool = False) -> None:
        """Bring-up from the start; ``given``: a person gave the rover back (SIGUSR1), so
        it is taken from whatever mode it is in."""
        self._given = given
        self.health.reset()
        self._bringup_t = time.monotonic()
        self._next_try = 0.0
        self._refusals = 0
        self._hb_count = 1
        self._arm_acked = self._was_armed = False
        self.unavailable = False
        self.target, self.node, self.holding = None, None, False
        self._sp = self._px4_mode = None
        self._stop_sp = False
        self._takeover = None
        with self._wps.mutex:
            self._wps.queue.clear()
        self._set_phase(STARTING, "waiting for the autopilot's GPS and EKF")
        mv = mavutil.mavlink
        if self.opts.request_streams and self._known():
            for msg_id, hz in _STREAMS.items():
                def ask(m: int = msg_id, h: float = hz) -> None:
                    self.mav.mav.command_long_send(self._sysid, self.mav.target_component,
                                                   mv.MAV_CMD_SET_MESSAGE_INTERVAL, 0, m,
                                                   1e6 / h, 0, 0, 0, 0, 0)
                self._send("message_interval", ask)
            if not self.px4:
                self._send("param_read", lambda: self.mav.mav.param_request_read_send(
                    self._sysid, self.mav.target_component, b"WP_RADIUS", -1))
            if self.opts.turn_radius_auto:
                self._ask_turn_radius()
            if self.px4 and self.opts.speed_mps > 0:
                # PX4's OFFBOARD position setpoints carry no speed: the rover drives at its
                # speed limit, RO_SPEED_LIM (3 m/s in the SIH rover), which is set instead
                log.info("PX4 rover: RO_SPEED_LIM set to %.2f m/s (--speed-mps)",
                         self.opts.speed_mps)
                self._send("param_set", lambda: self.mav.mav.param_set_send(
                    self._sysid, self.mav.target_component, b"RO_SPEED_LIM",
                    self.opts.speed_mps, mv.MAV_PARAM_TYPE_REAL32))

    def _kinematics(self) -> tuple[str, ...]:
        return _ACKERMANN if self.px4 else _ARDUROVER

    def _ask_turn_radius(self) -> None:
        for name in self._kinematics():
            if name not in self._ra:
                def ask(n: str = name) -> None:
                    self.mav.mav.param_request_read_send(
                        self._sysid, self.mav.target_component, n.encode(), -1)
                self._send("param_read", ask)

    def _turn_radius_step(self, now: float) -> bool:
        """``turn_radius_auto``: is the turning radius known (ready may follow)? A PX4 rover
        asked for ``RA_WHEEL_BASE`` / ``RA_MAX_STR_ANG`` again every second; one that has
        neither after :data:`_RA_WAIT_S` is no Ackermann rover (PX4's differential and mecanum
        rovers turn on the spot): 0. ArduPilot: asked for :data:`_ARDUROVER`
        (:func:`ardurover_turn_radius`); one that answers none of them in that time: the
        ``turn_radius_m`` given (0 with ``auto``), with a warning."""
        if self.turn_radius_m is not None:
            return True
        if not self.px4 and now - self._bringup_t > _RA_WAIT_S and not self._ra:
            self.turn_radius_m = 0.0
            log.warning("UGV %s: no TURN_RADIUS / WP_PIVOT_ANGLE / SERVOn_FUNCTION from the "
                        "autopilot in %.0f s: turning radius 0 (give --turn-radius-m)",
                        self.opts.ugv, _RA_WAIT_S)
            return True
        if not self.px4:
            why = "waiting for TURN_RADIUS, WP_PIVOT_ANGLE and the outputs (the turning radius)"
            if why != self.reason:
                self._set_phase(STARTING, why)
            self._ask_turn_radius()
            self._next_try = now + 1.0
            return False
        if now - self._bringup_t > _RA_WAIT_S and not self._ra:
            self.turn_radius_m = 0.0
            log.warning("UGV %s: no RA_WHEEL_BASE / RA_MAX_STR_ANG from the PX4 rover in %.0f "
                        "s: not Ackermann, turning radius 0", self.opts.ugv, _RA_WAIT_S)
            return True
        why = "waiting for RA_WHEEL_BASE and RA_MAX_STR_ANG (the turning radius)"
        if why != self.reason:
            self._set_phase(STARTING, why)
        self._ask_turn_radius()
        self._next_try = now + 1.0
        return False

    def _leave(self, why: str) -> None:
        """The rover is gone (heartbeat lost, link closed) or rebooted."""
        log.warning("UGV %s: %s: dropping the UGV's token", self.opts.ugv, why)
        self.target, self.holding, self._sp, self._px4_mode = None, False, None, None
        self._retry = self._corner = self._leg = self._lead = None
        self._standoff, self._standoff_wait, self._stop_sp = False, None, False
        self._bringup_t = time.monotonic()      # the ready timeout counts again
        self.unavailable = False
        self._set_phase(CONNECTING, why)

    def _refused(self, what: str, result: int | None, since: float) -> None:
        """Log a refusal with the autopilot's reason and schedule the retry."""
        # the autopilot's STATUSTEXT comes just after its COMMAND_ACK: wait for it a moment
        deadline = time.monotonic() + 0.3
        while time.monotonic() < deadline and not self.health.last_text(since):
            self._recv(deadline - time.monotonic())
        text = self.health.last_text(since)
        delay = min(self.opts.backoff_s * 2 ** self._refusals, self.opts.backoff_max_s)
        self._refusals += 1
        self._next_try = time.monotonic() + delay
        res = "no answer" if result is None else _RESULTS.get(result, f"result {result}")
        why = f"{what} refused ({res})" + (f": {text}" if text else "")
        log.warning("rover %s; retry in %.1f s", why, delay)
        self.counters[f"refused_{what.split()[0].lower()}"] += 1
        self._set_phase(STARTING, why)

    def _check_timeout(self, now: float) -> None:
        if not self.unavailable and now - self._bringup_t > self.opts.ready_timeout_s:
            self.unavailable = True
            log.error("UGV %s unavailable: not ready after %.0f s (%s); still trying",
                      self.opts.ugv, self.opts.ready_timeout_s, self.reason)
            self.counters["unavailable"] += 1
            self._next_state = 0.0

    def _bringup_step(self, now: float) -> None:
        """One step of bring-up: sensors, GUIDED, speed, ARM; READY when the HEARTBEAT says so."""
        self._check_timeout(now)
        if now < self._next_try:
            return
        ok, why = self.health.sensors_ready(self._pos is not None)
        if not ok and not self.health.heard and self._hb_count >= _NO_HEALTH_HEARTBEATS \
                and self._pos is not None:
            ok = True            # an autopilot that reports no health at all: its position
        if not ok:
            if why != self.reason:
                log.info("UGV %s starting: %s", self.opts.ugv, why)
                self._set_phase(STARTING, why)
            return
        if not self._turn_radius_step(now):
            return
        t0 = time.monotonic()
        mode = self.mode or 0
        persons = takeover_reason(self.px4, mode, armed=True, bridge_holds=True,
                                  was_armed=False)
        # found armed in a mode the bridge did not set (ArduPilot: anything but GUIDED, the
        # HOLD of a failsafe or a person too; PX4: a manual mode): not the bridge's to take
        if self.armed and not self._arm_acked and self._known() and not self._given and \
                (persons is not None if self.px4 else mode != GUIDED):
            self._enter_manual(f"found armed in {mode_name(self.px4, mode)}: a person or a "
                               "failsafe put it there")
            return
        if self.px4 and persons is not None:       # PX4: out of a person's mode, into Hold
            ok, res = self._set_mode(*PX4_HOLD)
            if not ok:
                self._refused("AUTO.LOITER", res, t0)
                return
        elif not self.px4 and mode != GUIDED:
            ok, res = self._set_mode(GUIDED)
            if not ok:
                self._refused("GUIDED", res, t0)
                return
        if not self.armed and not self._arm_acked:
            ok, res = self._arm()
            if not ok:
                self._refused("ARM", res, t0)
                return
            self._arm_acked = True
            self._arm_t = time.monotonic()
            self._next_try = time.monotonic() + 0.1
            self._set_phase(STARTING, "armed: waiting for the HEARTBEAT to show it")
            return
        if not self.armed and self._known():
            if now - self._arm_t > 3.0:       # accepted but not armed: try again
                self._arm_acked = False
                self._refused("ARM (accepted, HEARTBEAT still disarmed)", None, t0)
            return
        self._was_armed = self.armed
        self._ready(now)

    def _ready(self, now: float) -> None:
        self.ready_s = now - self._bringup_t
        self.holding, self.target, self.node = False, None, None
        self._sp, self._retry, self._corner, self._leg = None, None, None, None
        self._standoff, self._standoff_wait, self._stop_sp = False, None, False
        self._lead = None
        self._px4_mode = self.mode if self.px4 and self._known() else None
        self._takeover = None
        with self._wps.mutex:               # waypoints sent before it was ready are void
            self._wps.queue.clear()
        self._set_phase(READY, "")
        log.info("UGV %s ready (%s, %s) %.1f s after its first HEARTBEAT: token declared",
                 self.opts.ugv, mode_name(self.px4, self.mode or 0),
                 "armed" if self.armed else "arm accepted", self.ready_s)
        self.counters["ready"] += 1
        if self.on_ready is not None:
            self.on_ready()
            self.on_ready = None

    def _enter_manual(self, why: str) -> None:
        text = self.health.last_text(time.monotonic() - 3.0)
        if text and text not in why:
            why += f"; autopilot: {text}"
        log.warning("UGV %s taken over: %s. The bridge stops commanding it and leaves the "
                    "mission; it rejoins when the rover is back in GUIDED and armed (or on "
                    "SIGUSR1)", self.opts.ugv, why)
        self.counters["taken_over"] += 1
        self.target, self.holding, self._sp, self._px4_mode = None, False, None, None
        self._retry = self._corner = self._leg = self._lead = None
        self._standoff, self._standoff_wait, self._stop_sp = False, None, False
        with self._wps.mutex:
            self._wps.queue.clear()
        self._set_phase(MANUAL, why)

    def _manual_step(self) -> None:
        if self._rejoin.is_set():
            self._rejoin.clear()
            log.info("UGV %s: rejoin asked: bring-up again", self.opts.ugv)
            self._start_bringup(given=True)
            return
        if not self.px4 and self.mode == GUIDED and self.armed:
            log.info("UGV %s: the operator returned the rover to GUIDED, armed: rejoining",
                     self.opts.ugv)
            self._was_armed = self._arm_acked = True
            self._ready(time.monotonic())
            self.ready_s = None
            return
        why = self.reason
        if not self.px4 and self.mode == GUIDED and not self.armed and "GUIDED" not in why:
            self._set_phase(MANUAL, why.split(";")[0] + "; in GUIDED but disarmed: arm it "
                                                       "to rejoin")
        with self._wps.mutex:
            dropped = len(self._wps.queue)
            self._wps.queue.clear()
        self.counters["waypoints_dropped_manual"] += dropped

    # -- position and state ------------------------------------------------------------------

    def _position(self, msg: Any) -> None:
        lat, lon = msg.lat / 1e7, msg.lon / 1e7
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (msg.lat == 0 and msg.lon == 0):
            self.counters["rej_bad_position"] += 1
            return
        self._pos = msg
        if self._frame is None:
            self._frame = LocalFrame(lat, lon)
        if self.target is not None:
            tx, ty = self._frame.to_enu(self.target.lat, self.target.lon)
            x, y = self._frame.to_enu(lat, lon)
            d = math.hypot(float(tx) - float(x), float(ty) - float(y))
            if d <= self.opts.arrive_m:
                self.node, self.target = self.target.node, None
                self._next_state = 0.0
                self._stopped_n = 0
            elif d <= self.opts.stop_arrive_m and not self._moving(msg):
                self._stopped_n += 1
                if self._stopped_n >= STOPPED_SHORT_STATES:
                    log.info("UGV %s: stopped %.2f m short of node %d: arrived there",
                             self.opts.ugv, d, self.target.node)
                    self.counters["arrived_stopped_short"] += 1
                    self.node, self.target = self.target.node, None
                    self._next_state = 0.0
                    self._stopped_n = 0
            else:
                self._stopped_n = 0

    def status(self) -> str:
        if self.phase == READY:
            return ("holding" if self.holding else
                    "driving" if self.target is not None else "idle")
        if self.phase == MANUAL:
            return "manual"
        return "unavailable" if self.unavailable else "starting"

    def _publish_state(self, now: float) -> None:
        if self._endpoint is None or now < self._next_state:
            return
        status, reason = self.status(), self.reason
        if self._published != (status, reason):
            self._published = (status, reason)
            if self.on_status is not None:
                self.on_status(status, reason)
        if self.phase == CONNECTING and self._last_hb == 0.0 and self._pos is None:
            self._next_state = now + 1.0          # no rover yet: a state a second
        else:
            self._next_state = now + 1.0 / self.opts.state_hz
        msg = self._pos
        if msg is None or self.phase == CONNECTING:
            lat = lon = hdg = speed = 0.0         # no fix (yet): not used by the gateway
            if msg is not None:
                lat, lon = msg.lat / 1e7, msg.lon / 1e7
        else:
            lat, lon = msg.lat / 1e7, msg.lon / 1e7
            hdg = msg.hdg / 100.0 if msg.hdg != 65535 else 0.0
            speed = math.hypot(msg.vx, msg.vy) / 100.0
        st = UgvState(t_ns=time.time_ns(), lat=lat, lon=lon, heading_deg=hdg % 360.0,
                      speed_mps=speed, node=self.node if self.phase == READY else None,
                      status=status, ugv=self.opts.ugv, reason=reason,
                      turn_radius_m=self.turn_radius_m)
        try:
            self._endpoint.publish_state(st)
        except TransportError as e:
            log.debug("state not published: %s", e)

    # -- commands ------------------------------------------------------------------------------

    def _until_ack(self, send: Callable[[], None], is_ack: Callable[[Any], int | None],
                   what: str) -> tuple[bool, int | None]:
        """Send, wait for the answer, retry; (accepted, the autopilot's result or None)."""
        self._commanding = True
        try:
            for attempt in range(self.opts.retries):
                if self.mav is None or self._link_dead:
                    break
                self._send(what, send)
                deadline = time.monotonic() + self.opts.ack_timeout_s
                while (left := deadline - time.monotonic()) > 0:
                    msg = self._recv(left)
                    if msg is None:
                        continue
                    result = is_ack(msg)
                    if result is None:
                        continue
                    if result == 0:
                        return True, 0
                    if result == mavutil.mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + self.opts.ack_timeout_s
                        continue
                    log.warning("rover refused %s (%s)", what, _RESULTS.get(result, result))
                    self.counters[f"refused_{what}"] += 1
                    return False, result
                if attempt + 1 < self.opts.retries:
                    self.counters[f"retry_{what}"] += 1
            log.warning("rover did not answer %s after %d tries", what, self.opts.retries)
            self.counters[f"timeout_{what}"] += 1
            return False, None
        finally:
            self._commanding = False

    def _command_long(self, what: str, cmd: int, *params: float) -> tuple[bool, int | None]:
        p = (list(params) + [0.0] * 7)[:7]

        def send() -> None:
            self.mav.mav.command_long_send(self._sysid, self.mav.target_component, cmd, 0, *p)

        def ack(m: Any) -> int | None:
            if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                return int(m.result)
            return None
        return self._until_ack(send, ack, what)

    def _set_mode(self, mode: int, sub_mode: int = 0) -> tuple[bool, int | None]:
        """``DO_SET_MODE``: ArduPilot's custom mode, or PX4's main mode and sub mode."""
        mv = mavutil.mavlink
        ok, res = self._command_long("set_mode", mv.MAV_CMD_DO_SET_MODE,
                                     mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, sub_mode)
        if ok:
            self.mode = (mode << 16 | sub_mode << 24) if self.px4 else mode
            if self.px4 and self.phase == READY:
                self._px4_mode = self.mode
        return ok, res

    def _arm(self) -> tuple[bool, int | None]:
        return self._command_long("arm", mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def _change_speed(self) -> None:
        """``DO_CHANGE_SPEED`` (ground speed) after each new target: ArduPilot Rover starts a
        guided leg at its default speed (WP_SPEED, else CRUISE_SPEED)."""
        if self.opts.speed_mps <= 0 or self.px4:     # PX4: RO_SPEED_LIM, or DO_REPOSITION's
            return
        ok, res = self._command_long("change_speed", mavutil.mavlink.MAV_CMD_DO_CHANGE_SPEED,
                                     1, self.opts.speed_mps, -1)
        if not ok:
            log.warning("rover did not take DO_CHANGE_SPEED %.2f m/s (%s): it drives at its "
                        "own speed", self.opts.speed_mps,
                        "no answer" if res is None else _RESULTS.get(res, res))

    def _offboard(self, lat_i: int, lon_i: int) -> bool | None:
        """PX4: drive to the target in OFFBOARD (the setpoint streamed first, then
        ``DO_SET_MODE`` OFFBOARD when not in it yet). True: driving; False: this autopilot
        has no OFFBOARD for the bridge (denied or unsupported: DO_REPOSITION from now on);
        None: refused for now (the waypoint is not driven)."""
        self._sp, self._stop_sp = (lat_i, lon_i), False
        if self._px4_mode == self.mode and self.mode == (PX4_OFFBOARD[0] << 16):
            return True
        self._next_sp = 0.0
        deadline = time.monotonic() + 3.0 / _SETPOINT_HZ    # PX4 wants a setpoint first
        while time.monotonic() < deadline:
            self._recv(deadline - time.monotonic())
        ok, res = self._set_mode(*PX4_OFFBOARD)
        if ok:
            if self.px4_offboard is None:
                log.info("PX4 rover in OFFBOARD: position setpoints at %.0f Hz; hold is "
                         "AUTO.LOITER", _SETPOINT_HZ)
            self.px4_offboard = True
            return True
        self._sp = None
        if res in (mavutil.mavlink.MAV_RESULT_DENIED, mavutil.mavlink.MAV_RESULT_UNSUPPORTED) \
                and not self.px4_offboard:
            log.warning("PX4 rover refused OFFBOARD (%s): waypoints as DO_REPOSITION in "
                        "AUTO.LOITER from now on (a hold then may not stop a reposition "
                        "under way on real PX4: docs/rover-bridge.md)", _RESULTS.get(int(res or 0)))
            self.px4_offboard = False
            return False
        return None

    def _aim(self, wp: Waypoint) -> tuple[int, int]:
        """Where the autopilot is sent for ``wp`` (1e7 degrees): the node, or, for ArduPilot
        with ``stop_overshoot_m`` and a leg of 0.5 m or more, that far short of it along the
        way from the rover (counted ``aim_short``)."""
        lat_i, lon_i = int(round(wp.lat * 1e7)), int(round(wp.lon * 1e7))
        back = self.opts.stop_overshoot_m
        msg = self._pos
        if self.px4 or back <= 0 or msg is None or self._frame is None:
            return lat_i, lon_i
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        tx, ty = self._xy(wp.lat, wp.lon)
        L = math.hypot(tx - x, ty - y)
        if L < 0.5:
            return lat_i, lon_i
        ax, ay = tx - (tx - x) / L * back, ty - (ty - y) / L * back
        lat, lon = self._frame.to_geodetic(ax, ay)
        self.counters["aim_short"] += 1
        return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7))

    def _goto(self, wp: Waypoint) -> bool:
        mv = mavutil.mavlink
        lat_i, lon_i = int(round(wp.lat * 1e7)), int(round(wp.lon * 1e7))
        if self.px4 and self.px4_offboard is not False and not self.opts.use_reposition:
            took = self._offboard(lat_i, lon_i)
            if took is not None:
                return took or self._goto(wp)
            return False
        lat_i, lon_i = self._aim(wp)
        if self.opts.use_reposition or self.px4:
            def send() -> None:
                self.mav.mav.command_int_send(self._sysid, self.mav.target_component,
                                              mv.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                              mv.MAV_CMD_DO_REPOSITION, 0, 0,
                                              self.opts.speed_mps or -1,
                                              mv.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0,
                                              math.nan, lat_i, lon_i, 0)

            def ack(m: Any) -> int | None:
                if m.get_type() == "COMMAND_ACK" and m.command == mv.MAV_CMD_DO_REPOSITION:
                    return int(m.result)
                return None
            return self._until_ack(send, ack, "reposition")[0]

        def send_item() -> None:
            self.mav.mav.mission_item_int_send(self._sysid, self.mav.target_component, 0,
                                               mv.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                               mv.MAV_CMD_NAV_WAYPOINT, 2, 1, 0, 0, 0, 0,
                                               lat_i, lon_i, 0, mv.MAV_MISSION_TYPE_MISSION)

        def ack_item(m: Any) -> int | None:
            if m.get_type() == "MISSION_ACK":
                return 0 if m.type == mv.MAV_MISSION_ACCEPTED else 2
            return None
        return self._until_ack(send_item, ack_item, "mission_item")[0]

    def _hold(self) -> None:
        """Stop where it is: HOLD (PX4: AUTO.LOITER)."""
        self._stop_sp = False
        ok, _ = self._set_mode(*PX4_HOLD) if self.px4 else self._set_mode(HOLD)
        if ok:
            self.holding, self.target, self._sp = True, None, None
            self._corner = self._leg = self._lead = None
            self._standoff, self._standoff_wait = False, None

    def _turn_refused(self, wp: Waypoint) -> str | None:
        """The move to ``wp`` needs a turn this vehicle cannot make inside the lane
        (:func:`~gateway.ugv.autopilot.turn_refusal`, from the rover's own heading and
        position), or None."""
        msg, radius = self._pos, self.turn_radius_m or 0.0
        if radius <= 0 or msg is None or self._frame is None or \
                msg.hdg == 65535:
            return None
        x, y = (float(v) for v in self._frame.to_enu(msg.lat / 1e7, msg.lon / 1e7))
        tx, ty = (float(v) for v in self._frame.to_enu(wp.lat, wp.lon))
        if math.hypot(tx - x, ty - y) <= self.opts.arrive_m:
            return None
        bearing = math.degrees(math.atan2(tx - x, ty - y)) % 360.0
        return turn_refusal(radius, self.opts.lane_half_width_m,
                            msg.hdg / 100.0, bearing)

    def _xy(self, lat: float, lon: float) -> tuple[float, float]:
        assert self._frame is not None
        x, y = self._frame.to_enu(lat, lon)
        return float(x), float(y)

    def _at_corner(self, wp: Waypoint) -> bool:
        """May ``wp`` go to the autopilot now? Not while the rover, on its way to the end of
        the leg it drives (``_leg``, maybe already reported there at ``arrive_m``), would turn
        toward ``wp`` by more than ``corner_deg``: yes once it has stopped (below
        ``corner_stop_mps``) within ``arrive_m`` of the leg's end. Straight on, or a reversal
        (back along the leg, as when the gateway sends it away from machinery), at once.

        Measured on ArduRover SITL (the demo; docs/rover-bridge.md): a turn sent 0.25 m before
        the node, the rover still at 0.6-0.7 m/s, is no turn on the node. ArduRover's GUIDED
        target moves from where it is on the way to the old one (input shaping: it overshoots
        the node, then heads for the new one), or, once the old one is reached, from the
        rover's own stopping point; the leg then started 0.1-0.14 m off the lattice line, on
        the plants' side at a box's corner, and drove there for metres (0.9-5.1 m over the
        plants a mission). Stopped on the node, the leg starts from the node."""
        leg, msg = self._leg, self._pos
        if self.opts.corner_stop_mps <= 0 or leg is None or msg is None or self._frame is None:
            return True
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        ex, ey = self._xy(leg.lat, leg.lon)
        tx, ty = self._xy(wp.lat, wp.lon)
        left = math.hypot(ex - x, ey - y)
        if math.hypot(tx - ex, ty - ey) < 1e-3 or left < 1e-3:
            return True
        if (left <= max(self.opts.arrive_m, self.opts.stop_arrive_m) or self.holding) \
                and not self._moving(msg):
            # stopped at the node, or held where it stopped: it comes no nearer. PX4's rover
            # passes within 0.1 m of its setpoint, then settles about 0.3 m off it: reported
            # at the node (arrive_m 0.25) and held, its next turn waited for ever (the PX4
            # mixed-fleet demo: on the tractor's lane, 0.04 m from the tractor)
            return True
        if left <= self.opts.arrive_m and msg.hdg != 65535:
            # at the node already: the way it faces, not the way to the node (a rover 0.13 m
            # beside it, straight on to the next, read as a 65° turn: PX4's Ackermann rover,
            # held to its node as the setpoint meanwhile, backed 0.5 m into the row to reach it)
            came = msg.hdg / 100.0
        else:
            came = math.degrees(math.atan2(ex - x, ey - y))
        turn = turn_deg(came, math.degrees(math.atan2(tx - ex, ty - ey)))
        return turn <= self.opts.corner_deg or turn >= 180.0 - self.opts.corner_deg

    def _settle(self, wp: Waypoint) -> bool:
        """Hold ``wp`` by letting the rover finish its approach to the node it was sent to
        (already reported there, within ``arrive_m``): True if so.

        A rover reported at a node from up to ``arrive_m`` away and put in HOLD there stops
        where it is, short of the node the gateway plans it on; measured on ArduRover SITL
        (the demo, ``--arrive-m 0.25``): held 0.12-0.16 m short, toward the tractor's lane
        beside the node, and the next leg started that far off the lattice line drove 0.1 m
        inside the plant row for metres. Its GUIDED target (PX4: the OFFBOARD setpoint) is
        already the node, so it stops on it: it drives at most the last ``arrive_m`` of the
        leg the gateway already counts as driven. Not when the rover is farther than that
        from the node, or the node is not the one it was driving to: then HOLD, where it is.
        """
        leg, msg = self._leg, self._pos
        if leg is None and msg is not None and self._frame is not None:
            return self._settle_onto(wp, msg)
        if leg is None or msg is None or self._frame is None or leg.node != wp.node:
            return False
        if self.px4 and self._sp is None:
            return False
        if not self.px4 and self.mode != GUIDED:
            return False
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        ex, ey = self._xy(leg.lat, leg.lon)
        if math.hypot(ex - x, ey - y) > self.opts.arrive_m:
            return False
        hx, hy = self._xy(wp.lat, wp.lon)
        off = math.hypot(hx - ex, hy - ey)
        aside = self.opts.settle_m < off <= self.opts.arrive_m
        # on the rover's own line (short of the node or straight on past it): no turn, so a
        # car-like rover stands off too
        line = _on_its_line(x, y, ex, ey, hx, hy) if aside else None
        standoff = aside and (line is not None or (self.turn_radius_m or 0.0) <= 0)
        if standoff and line is not None and (self._moving(msg) or line == "past"):
            # still coming to the node along the line the stand-off is on: it stops there,
            # short of the node or straight on past it. Stopping on the node and going back
            # took a stop, a 180° pivot and the 0.15 m (ArduRover SITL: over 3 s; it stopped
            # 0.1 m past the node toward the tractor's lane and was still pivoting when the
            # tractor passed, 0.90 m off); a car-like rover got no stand-off at all (PX4's
            # settled 0.21 m short of its node, toward the lane: 0.79 m from the tractor)
            if not self._goto(wp):
                return False
            self._standoff = True
            self.counters["hold_standoff"] += 1
            log.info("UGV %s: holds %.2f m %s node %d, away from the machinery",
                     self.opts.ugv, off, "past" if line == "past" else "short of", wp.node)
        elif standoff and self._moving(msg):
            # still coming to the node from elsewhere: it stops there first (its GUIDED
            # target), then goes to the stand-off (_standoff_step). Sent at once, while it
            # drove on at 0.5 m/s, ArduRover SITL kept to its line and never went to it
            self._standoff_wait = (wp, time.monotonic())
            self.counters["hold_on_node"] += 1
        elif standoff or (self._standoff and (self.turn_radius_m or 0.0) <= 0):
            # a stand-off beside the node (docs/zenoh.md "Waypoint": the gateway holds a
            # rover back from machinery passing beside its node), or back onto the node
            # from one; a car-like rover stays where it is (it cannot drive 0.15 m aside,
            # nor back onto its node from a stand-off on its line)
            if not self._goto(wp if standoff else leg):
                return False
            self._standoff = standoff
            self.counters["hold_standoff" if standoff else "hold_on_node"] += 1
            if standoff:
                log.info("UGV %s: holds %.2f m off node %d, away from the machinery",
                         self.opts.ugv, off, wp.node)
        else:
            self.counters["hold_on_node"] += 1
        self.holding, self.target = True, None
        return True

    def _moving(self, msg: Any) -> bool:
        """The rover's GLOBAL_POSITION_INT says it moves (``corner_stop_mps`` or faster;
        vx, vy in cm/s)."""
        return math.hypot(msg.vx, msg.vy) >= 100.0 * self.opts.corner_stop_mps

    def _standoff_step(self) -> None:
        """A stand-off hold that came while the rover was still driving onto its node: once
        it has stopped (slower than ``corner_stop_mps``; 10 s at most), to the stand-off."""
        assert self._standoff_wait is not None
        wp, t0 = self._standoff_wait
        msg = self._pos
        if msg is not None and self._moving(msg) and time.monotonic() - t0 < 10.0:
            return
        self._standoff_wait = None
        if self._goto(wp):
            self._standoff = True
            self.counters["hold_standoff"] += 1
            log.info("UGV %s: holds off node %d, away from the machinery (once stopped)",
                     self.opts.ugv, wp.node)

    def _settle_onto(self, wp: Waypoint, msg: Any) -> bool:
        """A hold on a node while the rover drives nowhere (the mission's first waypoint: the
        start node) and stands off it, but within ``arrive_m``: drive it onto the node
        (``settle_m`` or less from it is on it already), so that the first leg starts there.
        Measured on ArduRover SITL (the demo): the rovers stood 0.1-0.18 m from their start
        nodes (where the EKF put them), and a first leg started there along a box's side drove
        0.1-0.14 m inside the plant row for 2 m. True if it was sent there."""
        assert self._frame is not None
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        ex, ey = self._xy(wp.lat, wp.lon)
        off = math.hypot(ex - x, ey - y)
        if off <= self.opts.settle_m or off > self.opts.arrive_m or self.target is not None:
            return False
        if (self.turn_radius_m or 0.0) > 0:
            return False                  # a car cannot drive 0.1 m sideways onto it
        if not self.px4 and self.mode != GUIDED:
            return False
        if not self._goto(wp):
            return False
        self.holding, self.target, self.node, self._leg = True, None, wp.node, wp
        self.counters["settle_onto_node"] += 1
        log.info("UGV %s: %.2f m off its node %d: driven onto it", self.opts.ugv, off, wp.node)
        return True

    def _lead_in(self, wp: Waypoint) -> Waypoint | None:
        """The lead-in point of the leg to ``wp``, or None (straight to it).

        A leg starts at the node the rover was last sent to (``_leg``: it has just stopped
        there, or was settled on it); ArduRover drives a GUIDED target straight from where it
        is. Stopped 0.1-0.15 m off the node (measured on ArduRover SITL in the demo: the
        stop after WP_RADIUS overshoots, pivots leave it aside), it would drive the whole leg
        at a slant, on the plants' side of a box's edge for metres. Sent first to a point
        ``lead_in_m`` along the line (half the leg if shorter), it is on the line from there;
        the node follows before the rover stops at that point (:meth:`_lead_step`)."""
        leg, msg = self._leg, self._pos
        if self.opts.lead_in_m <= 0 or leg is None or msg is None or self._frame is None:
            return None
        if self.px4 or (self.turn_radius_m or 0.0) > 0:
            # ArduRover that turns on the spot only: PX4's rover stops within its own
            # acceptance radius of the lead-in point and hunted there (measured on the SIH
            # Ackermann rover: it backed 0.3 m into the plant row), and a car-like rover
            # cannot steer onto the line in 0.5 m
            return None
        ax, ay = self._xy(leg.lat, leg.lon)
        bx, by = self._xy(wp.lat, wp.lon)
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        L = math.hypot(bx - ax, by - ay)
        if L < 1e-3 or math.hypot(x - ax, y - ay) > self.opts.arrive_m:
            return None
        ux, uy = (bx - ax) / L, (by - ay) / L
        if abs((x - ax) * uy - (y - ay) * ux) <= self.opts.settle_m:
            return None                   # on the line already
        d = min(self.opts.lead_in_m, L / 2)
        lx, ly = ax + ux * d, ay + uy * d
        lat, lon = self._frame.to_geodetic(lx, ly)
        return Waypoint(seq=wp.seq, t_ns=wp.t_ns, node=wp.node, lat=float(lat), lon=float(lon),
                        x_m=lx, y_m=ly, hold=False)

    def _lead_step(self) -> None:
        """Driving a lead-in: once the rover is within a third of ``lead_in_m`` of its point
        (0.1 m at least) or past it along the leg, the leg's own node goes."""
        if self._lead is None:
            return
        lead, wp = self._lead
        msg = self._pos
        if msg is None or self._frame is None or self.target is not wp:
            self._lead = None
            return
        lx, ly = self._xy(lead.lat, lead.lon)
        bx, by = self._xy(wp.lat, wp.lon)
        x, y = self._xy(msg.lat / 1e7, msg.lon / 1e7)
        L = math.hypot(bx - lx, by - ly)
        past = L > 1e-6 and ((x - lx) * (bx - lx) + (y - ly) * (by - ly)) / L > 0
        speed = math.hypot(msg.vx, msg.vy) / 100.0
        if speed > 3 * max(self.opts.corner_stop_mps, 0.05):
            self._lead_moved = True
        # stopped short of the point after driving toward it (not while it pivots toward it
        # first, speed 0: measured on ArduRover SITL, 1.6 s), or 10 s gone: on to the node
        stopped = self._lead_moved and speed < max(self.opts.corner_stop_mps, 0.05)
        if not past and math.hypot(lx - x, ly - y) > max(self.opts.lead_in_m / 3, 0.1) \
                and not stopped and time.monotonic() - self._lead_t < 10.0:
            return
        if self._goto(wp):
            self._lead = None

    def _apply(self, wp: Waypoint) -> None:
        self._standoff_wait = None           # whatever comes next supersedes it
        if wp.hold:
            if self._from is None:
                self._from = wp              # before any leg: the start node (its line's end)
            self._corner = None
            if not self._settle(wp):
                self._hold()
            return
        if not self._at_corner(wp):
            if self._corner is None or (self._corner[0].seq, self._corner[0].node) != (
                    wp.seq, wp.node):
                self._corner = (wp, time.monotonic())
                self.counters["corner_waits"] += 1
            else:
                # the same waypoint again (the gateway re-sends one a standing UGV has not
                # reached, every few seconds): the wait goes on, it does not start again
                self._corner = (wp, self._corner[1])
            if time.monotonic() - self._corner[1] < 10.0:
                return                     # sent from _ready_step once at the corner
            log.warning("UGV %s: not at the corner 10 s after the next waypoint came: "
                        "driving it", self.opts.ugv)
        self._corner = None
        refused = self._turn_refused(wp)
        if refused is not None:
            why = f"waypoint to node {wp.node} refused: {refused}"
            if why != self.reason:
                log.warning("UGV %s: %s; not driven (the rover stays where it is)",
                            self.opts.ugv, why)
            self.counters["refused_turn"] += 1
            self._set_phase(READY, why)
            return
        if self.reason.startswith("waypoint to node"):
            self._set_phase(READY, "")
        if not self.px4 and self.mode != GUIDED and not self.opts.use_reposition:
            # only out of the bridge's own HOLD: any other mode is a person's (manual)
            if not self.holding or self.mode != HOLD:
                return
            ok, _ = self._set_mode(GUIDED)
            if not ok:
                return
        lead = self._lead_in(wp)
        if not self._goto(lead or wp):
            # refused for now or unanswered (PX4 at times refuses the OFFBOARD switch just
            # after a hold): tried again in 0.5 s unless a newer waypoint comes
            self._retry = (wp, time.monotonic() + 0.5)
            self.counters["waypoint_retry"] += 1
            return
        self._retry = None
        self.counters["waypoints_driven"] += 1
        self._line = self._leg_line(wp)
        self._from = wp
        self.holding, self.target, self.node, self._leg = False, wp, None, wp
        self._standoff = False
        self._lead = (lead, wp) if lead is not None else None
        self._lead_t, self._lead_moved = time.monotonic(), False
        if lead is not None:
            self.counters["lead_in"] += 1
        if self.opts.use_reposition and not self.px4:
            self.mode = GUIDED           # DO_REPOSITION switched it to GUIDED itself
        self._change_speed()

    def _ready_step(self) -> None:
        if self._rejoin.is_set():
            self._rejoin.clear()             # already in
        self._check_stall()
        if self._gateway_lost.is_set() or not self._wps.empty():
            self._drain()                    # the rover's latest word first (a takeover?)
        if self._takeover is not None:
            self._enter_manual(self._takeover)
            return
        if self._gateway_lost.is_set():
            self._gateway_lost.clear()
            with self._wps.mutex:     # waypoints sent before it went are void
                self._wps.queue.clear()
            self._retry = self._corner = None
            log.warning("gateway gone: holding the rover until the next waypoint")
            self.counters["gateway_lost_hold"] += 1
            self._hold()
            return
        try:
            wp = self._wps.get_nowait()
        except queue.Empty:
            if self._corner is not None:
                self._apply(self._corner[0])   # at the corner yet?
                return
            if self._lead is not None:
                self._lead_step()
                return
            if self._standoff_wait is not None:
                self._standoff_step()
                return
            if self._retry is None or time.monotonic() < self._retry[1]:
                return
            wp = self._retry[0]
        self._retry = self._corner = None
        while not self._wps.empty():   # only the newest waypoint matters
            wp = self._wps.get_nowait()
        self._apply(wp)

    # -- main loop -----------------------------------------------------------------------------

    def _on_waypoint(self, wp: Waypoint) -> None:
        if self.phase != READY:
            self.counters["waypoints_dropped_not_ready"] += 1
            return
        self._wps.put(wp)

    def run(self) -> None:
        """Process MAVLink and waypoints until :meth:`stop`."""
        if self.session is not None:
            self._endpoint = UgvEndpoint(self.session, self.opts.field_id, self.opts.ugv,
                                         self._on_waypoint, on_gateway=self._on_gateway,
                                         alive=False)
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if self.mav is None or self._link_dead:
                    if self.phase != CONNECTING:
                        self._leave("the link to the autopilot closed; reconnecting")
                    self._reconnect(now)
                self._recv(0.05)
                now = time.monotonic()
                if self.phase == CONNECTING:
                    self._check_timeout(now)
                if self.phase != CONNECTING and now - self._last_hb > self.opts.heartbeat_timeout_s:
                    self.counters["heartbeat_lost"] += 1
                    self._leave(f"no HEARTBEAT from the rover for "
                                f"{self.opts.heartbeat_timeout_s:g} s")
                elif self.phase != CONNECTING and self.health.rebooted:
                    self.health.rebooted = False
                    self.counters["autopilot_rebooted"] += 1
                    log.warning("UGV %s: the autopilot rebooted: bring-up again", self.opts.ugv)
                    self._start_bringup()
                elif self.phase == STARTING:
                    if self._rejoin.is_set():
                        self._rejoin.clear()
                        self._next_try = 0.0
                        self._given = True
                    self._bringup_step(now)
                elif self.phase == READY:
                    self._ready_step()
                elif self.phase == MANUAL:
                    self._manual_step()
                if self.phase != READY:
                    self._gateway_lost.clear()
                self._publish_state(time.monotonic())
        finally:
            if self._endpoint is not None:
                self._endpoint.close()
            if self.mav is not None:
                self.mav.close()


#: A stand-off is on the rover's line when the line from the node to it is within this angle
#: of the rover's line to the node (the lattice edge it drives in on, give or take its
#: cross-track error).
_ON_LINE_DEG = 20.0


def _on_its_line(x: float, y: float, ex: float, ey: float, hx: float, hy: float) -> str | None:
    """Where the stand-off (hx, hy) of node (ex, ey) lies for a rover at (x, y) on its way
    onto the node (local metres): ``"past"`` the node straight on, ``"short"`` of it (between
    the rover and the node), or None (off to the side, behind the rover, or the rover too
    near its node to tell its line: 5 cm)."""
    dx, dy = ex - x, ey - y
    sx, sy = hx - ex, hy - ey
    b, h = math.hypot(dx, dy), math.hypot(sx, sy)
    if b < 0.05 or h <= 1e-6:
        return None
    c = (dx * sx + dy * sy) / (b * h)
    lim = math.cos(math.radians(_ON_LINE_DEG))
    if c >= lim:
        return "past"
    if c <= -lim and h < b:
        return "short"
    return None
