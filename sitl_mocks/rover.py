"""A mock MAVLink rover (ArduPilot Rover's subset the UGV bridge uses), as a real process.

``python -m sitl_mocks.rover --mavlink udpout:127.0.0.1:PORT [--start LAT,LON]`` sends
HEARTBEAT at 1 Hz and GLOBAL_POSITION_INT at 10 Hz to the URL (MAVLink 2, sysid 1), and
accepts from whoever talks back:

- ``SET_MODE`` and ``COMMAND_LONG`` ``MAV_CMD_DO_SET_MODE`` (custom modes 15 GUIDED, 4 HOLD,
  0 MANUAL, 1 ACRO), acknowledged with ``COMMAND_ACK``; GUIDED is refused
  (``MAV_RESULT_FAILED``, with a ``STATUSTEXT``) until its EKF uses GPS, as ArduPilot does;
- ``MAV_CMD_COMPONENT_ARM_DISARM``: refused (``MAV_RESULT_FAILED`` and ``STATUSTEXT``
  ``Arm: ...``) until its sensors are up, then armed (the HEARTBEAT's
  ``MAV_MODE_FLAG_SAFETY_ARMED``);
- ``MISSION_ITEM_INT`` with ``current=2`` (a guided target), acknowledged with
  ``MISSION_ACK`` (accepted in GUIDED, else ``MAV_MISSION_DENIED``);
- ``COMMAND_INT`` ``MAV_CMD_DO_REPOSITION``, acknowledged with ``COMMAND_ACK``;
- ``MAV_CMD_DO_CHANGE_SPEED`` (sets its speed), ``MAV_CMD_SET_MESSAGE_INTERVAL`` (accepted,
  rates unchanged) and ``PARAM_REQUEST_READ`` of ``WP_RADIUS`` (3 m) and of the turning
  parameters (``TURN_RADIUS``, ``WP_PIVOT_ANGLE``, ``SERVOn_FUNCTION``; ``--steering``).

It boots like ArduPilot, only faster: ``GPS_RAW_INT`` (no fix, then a 3D fix at 40 % of
``--boot-s``), ``EKF_STATUS_REPORT`` (constant-position mode, then using GPS at ``--boot-s``)
and ``SYS_STATUS`` (GPS, AHRS and pre-arm bits) at 2 Hz; it starts in MANUAL, disarmed. It
drives (straight toward its target at ``--speed-mps``) only in GUIDED and armed.
``--ignore-first N`` drops the first N mode, arm and target commands unanswered (to test the
bridge's retries); ``--refuse-arm N`` refuses the first N ARMs after boot (``MAV_RESULT_FAILED``
and ``STATUSTEXT`` ``PreArm: Hardware safety switch``). Prints ``READY rover``,
``PEER <sysid> <compid> type=<MAV_TYPE>`` the first time it hears a component's HEARTBEAT
(the bridge's, for instance), and ``MODE <custom mode> armed=<0|1>`` at each change of mode
or arming. An operator takes it like this: SIGUSR1 switches it to MANUAL, SIGUSR2 back to
GUIDED (as a ground station or an RC mode switch would).

``--autopilot px4`` speaks PX4's dialect instead: HEARTBEAT autopilot ``MAV_AUTOPILOT_PX4``
and custom modes as main mode << 16 | sub mode << 24; ``DO_SET_MODE`` takes the main mode in
param2 and the sub mode in param3 (AUTO.LOITER = Hold, MANUAL); a guided ``MISSION_ITEM_INT``
is answered ``MAV_MISSION_UNSUPPORTED``, as PX4 does; ``DO_REPOSITION`` drives it to the
point (in AUTO.LOITER). With ``--offboard`` it also takes OFFBOARD (main mode 6) and, in it,
drives straight toward the point of each ``SET_POSITION_TARGET_GLOBAL_INT`` (as PX4's rover
steers at its position setpoint), and stops at one that gives a velocity only (position
ignored: the bridge's zero velocity); without, OFFBOARD is denied.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import argparse  # noqa: E402
import math  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from pymavlink import mavutil  # noqa: E402

from planner.geo import LocalFrame  # noqa: E402

__all__ = ["MockRover", "main", "GUIDED", "HOLD", "MANUAL"]

GUIDED, HOLD, MANUAL, ACRO = 15, 4, 0, 1
OFFBOARD = 106                   # the mock's own number for PX4's OFFBOARD (``--offboard``)
_MODES = {GUIDED, HOLD, MANUAL, ACRO}
# EKF_STATUS_REPORT flags: booting (constant-position mode) and using GPS (as ArduPilot SITL)
_EKF_BOOTING, _EKF_GPS = 0xA7, 0x33F
# SYS_STATUS sensors: GPS, AHRS, pre-arm check
_SYS_GPS, _SYS_AHRS, _SYS_PREARM = 0x20, 0x200000, 0x10000000
#: PX4 custom modes: main mode in bits 16-23, sub mode in bits 24-31.
PX4_MANUAL, PX4_AUTO, PX4_AUTO_LOITER, PX4_OFFBOARD = 1, 4, 3, 6


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4's ``custom_mode`` for a main and sub mode."""
    return (main << 16) | (sub << 24)


class MockRover:
    """The rover's state and its MAVLink handling (one thread)."""

    def __init__(self, url: str, lat: float, lon: float, speed_mps: float,
                 ignore_first: int = 0, sysid: int = 1, autopilot: str = "ardupilot",
                 boot_s: float = 1.0, refuse_arm: int = 0, steering: str = "skid",
                 heading_deg: float = 0.0) -> None:
        self.px4 = autopilot == "px4"
        self.offboard = False                # PX4: OFFBOARD taken (``--offboard``)
        self._sp: tuple[int, int] | None = None   # the last OFFBOARD setpoint (lat, lon e7)
        #: what PARAM_REQUEST_READ answers (ArduRover's names; ArduPilot's SITL defaults:
        #: rover-skid.parm drives its sides on outputs 1 and 3, rover.parm steers on 1 and
        #: throttles on 3, TURN_RADIUS 0.9 m in both)
        skid = steering == "skid"
        self.params = {"WP_RADIUS": 3.0, "TURN_RADIUS": 0.9, "WP_PIVOT_ANGLE": 60.0,
                       "SERVO1_FUNCTION": 73.0 if skid else 26.0, "SERVO2_FUNCTION": 0.0,
                       "SERVO3_FUNCTION": 74.0 if skid else 70.0, "SERVO4_FUNCTION": 0.0}
        self.mav = mavutil.mavlink_connection(url, source_system=sysid, source_component=1)
        self.m = self.mav.mav
        self.frame = LocalFrame(lat, lon)
        self.x_m = self.y_m = 0.0
        self.yaw_rad = math.radians(90.0 - heading_deg)     # ENU yaw from a compass heading
        self.v_mps = 0.0
        self.speed_mps = speed_mps
        self.mode = MANUAL
        self.armed = False
        self.boot_s = boot_s
        self.refuse_arm = refuse_arm
        self.operator: int | None = None     # a mode an operator asked for (signal)
        self._shown: tuple[int, bool] | None = None
        self.target: tuple[float, float] | None = None
        #: PX4's rover passes within 0.1 m of its setpoint and settles about 0.3 m short of
        #: it (../shared/px4-sitl-rover/README.md): this far back along its way, 0.5 s after
        #: it got there (0: it stays on the target)
        self.settle_short_m = 0.0
        self.stop_short_m = 0.0
        self.overshoot_m = 0.0
        self._settle: tuple[float, float, float] | None = None     # (when, x, y)
        self.ignore_left = ignore_first
        self.stop = threading.Event()
        self.t0 = time.monotonic()
        #: (sysid, compid) -> MAV_TYPE of every component heard by its HEARTBEAT
        self.peers: dict[tuple[int, int], int] = {}

    def booted_s(self) -> float:
        return time.monotonic() - self.t0

    def gps_fix(self) -> int:
        return 3 if self.booted_s() >= 0.4 * self.boot_s else 0

    def ekf_ok(self) -> bool:
        return self.booted_s() >= self.boot_s

    def _text(self, severity: int, text: str) -> None:
        self.m.statustext_send(severity, text.encode()[:50])

    def _ignored(self) -> bool:
        if self.ignore_left > 0:
            self.ignore_left -= 1
            return True
        return False

    def handle(self, msg: object) -> None:
        """React to one received message."""
        t = msg.get_type()  # type: ignore[attr-defined]
        mv = mavutil.mavlink
        if t == "HEARTBEAT":
            peer = (msg.get_srcSystem(), msg.get_srcComponent())  # type: ignore[attr-defined]
            if peer not in self.peers:
                self.peers[peer] = int(msg.type)  # type: ignore[attr-defined]
                print(f"PEER {peer[0]} {peer[1]} type={self.peers[peer]}", flush=True)
            return
        cmd = getattr(msg, "command", None)
        if t == "COMMAND_LONG" and cmd == mv.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.m.command_ack_send(cmd, mv.MAV_RESULT_ACCEPTED)
            return
        if t == "PARAM_REQUEST_READ":
            name = str(msg.param_id).strip("\x00")  # type: ignore[attr-defined]
            value = self.params.get(name)
            if value is not None:
                self.m.param_value_send(name.encode(), value, mv.MAV_PARAM_TYPE_REAL32, 1, 0)
            return
        if (t in ("SET_MODE", "MISSION_ITEM_INT", "COMMAND_INT") or (
                t == "COMMAND_LONG" and cmd in (mv.MAV_CMD_DO_SET_MODE,
                                                mv.MAV_CMD_COMPONENT_ARM_DISARM))) \
                and self._ignored():
            return
        if t == "SET_MODE":
            cm = int(msg.custom_mode)  # type: ignore[attr-defined]
            mode = self._from_px4(cm >> 16 & 0xFF, cm >> 24 & 0xFF) if self.px4 else cm
            self.m.command_ack_send(mv.MAV_CMD_DO_SET_MODE, self._mode_request(mode))
        elif t == "COMMAND_LONG" and cmd == mv.MAV_CMD_DO_SET_MODE:
            p2, p3 = int(msg.param2), int(msg.param3)  # type: ignore[attr-defined]
            mode = self._from_px4(p2, p3) if self.px4 else p2   # PX4: main, sub mode
            self.m.command_ack_send(mv.MAV_CMD_DO_SET_MODE, self._mode_request(mode))
        elif t == "COMMAND_LONG" and cmd == mv.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 == 0:  # type: ignore[attr-defined]
                self.armed, self.target = False, None
                self._text(mv.MAV_SEVERITY_INFO, "Disarming motors")
                res = mv.MAV_RESULT_ACCEPTED
            elif self.ekf_ok() and self.refuse_arm > 0:
                self.refuse_arm -= 1
                self.m.command_ack_send(cmd, mv.MAV_RESULT_FAILED)
                self._text(mv.MAV_SEVERITY_CRITICAL, "PreArm: Hardware safety switch")
                return
            elif self.gps_fix() < 3 or not self.ekf_ok():
                res = mv.MAV_RESULT_FAILED
                self.m.command_ack_send(cmd, res)
                self._text(mv.MAV_SEVERITY_CRITICAL, "Arm: AHRS: not using configured AHRS "
                                                     "type" if self.gps_fix() >= 3 else
                           "Arm: GPS 1: Bad fix")
                return
            else:
                self.armed = True
                self._text(mv.MAV_SEVERITY_INFO, "Throttle armed")
                res = mv.MAV_RESULT_ACCEPTED
            self.m.command_ack_send(cmd, res)
        elif t == "COMMAND_LONG" and cmd == mv.MAV_CMD_DO_CHANGE_SPEED:
            if msg.param2 > 0:  # type: ignore[attr-defined]
                self.speed_mps = float(msg.param2)  # type: ignore[attr-defined]
            self.m.command_ack_send(cmd, mv.MAV_RESULT_ACCEPTED)
        elif t == "MISSION_ITEM_INT":
            src = (msg.get_srcSystem(), msg.get_srcComponent())  # type: ignore[attr-defined]
            if self.px4:    # PX4 has no guided mission item: use DO_REPOSITION
                self.m.mission_ack_send(src[0], src[1], mv.MAV_MISSION_UNSUPPORTED,
                                        mv.MAV_MISSION_TYPE_MISSION)
                return
            if msg.current == 2 and self.mode == GUIDED:  # type: ignore[attr-defined]
                self._goto(msg.x / 1e7, msg.y / 1e7)  # type: ignore[attr-defined]
                res = mv.MAV_MISSION_ACCEPTED
            else:
                res = mv.MAV_MISSION_DENIED
            self.m.mission_ack_send(src[0], src[1], res, mv.MAV_MISSION_TYPE_MISSION)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT" and self.px4 and self.offboard \
                and int(msg.type_mask) & 0x7 == 0x7:  # type: ignore[attr-defined]
            self._sp = None                   # a velocity only (the bridge's zero): stop
            if self.mode == OFFBOARD:
                self.target = None
        elif t == "SET_POSITION_TARGET_GLOBAL_INT" and self.px4 and self.offboard:
            sp = (int(msg.lat_int), int(msg.lon_int))  # type: ignore[attr-defined]
            if sp != self._sp:        # streamed at 10 Hz: a new point only when it moves
                self._sp = sp
                if self.mode == OFFBOARD:
                    self._goto(sp[0] / 1e7, sp[1] / 1e7)
        elif t == "COMMAND_INT" and msg.command == mv.MAV_CMD_DO_REPOSITION:  # type: ignore[attr-defined]
            if not self.ekf_ok():
                self.m.command_ack_send(mv.MAV_CMD_DO_REPOSITION, mv.MAV_RESULT_FAILED)
                return
            if self.mode != GUIDED:
                self._set_mode(GUIDED)
            self._goto(msg.x / 1e7, msg.y / 1e7)  # type: ignore[attr-defined]
            self.m.command_ack_send(mv.MAV_CMD_DO_REPOSITION, mv.MAV_RESULT_ACCEPTED)

    def _mode_request(self, mode: int) -> int:
        """Switch to ``mode`` if it may be; the COMMAND_ACK result."""
        mv = mavutil.mavlink
        if mode not in _MODES and not (mode == OFFBOARD and self.offboard):
            return int(mv.MAV_RESULT_DENIED)
        if mode == GUIDED and not self.ekf_ok():
            self._text(mv.MAV_SEVERITY_WARNING, "Mode change to GUIDED failed: requires "
                                                "position")
            return int(mv.MAV_RESULT_FAILED)
        self._set_mode(mode)
        return int(mv.MAV_RESULT_ACCEPTED)

    @staticmethod
    def _from_px4(main: int, sub: int) -> int:
        """PX4 main/sub mode to the mock's own: AUTO.LOITER is Hold, MANUAL is manual."""
        if main == PX4_AUTO and sub == PX4_AUTO_LOITER:
            return HOLD
        if main == PX4_MANUAL:
            return MANUAL
        if main == PX4_OFFBOARD:
            return OFFBOARD
        return -1

    def custom_mode(self) -> int:
        """The HEARTBEAT's custom_mode: ArduPilot Rover's number, or PX4's encoding (driving
        to a DO_REPOSITION target is AUTO.LOITER there too)."""
        if not self.px4:
            return self.mode
        if self.mode in (MANUAL, ACRO):
            return px4_mode(PX4_MANUAL)
        if self.mode == OFFBOARD:
            return px4_mode(PX4_OFFBOARD)
        return px4_mode(PX4_AUTO, PX4_AUTO_LOITER)

    def _set_mode(self, mode: int) -> None:
        self.mode = mode
        if mode != GUIDED:
            self.target = None
        if mode == OFFBOARD and self._sp is not None:   # PX4 wants the setpoint first
            self._goto(self._sp[0] / 1e7, self._sp[1] / 1e7)

    def _goto(self, lat: float, lon: float) -> None:
        x, y = self.frame.to_enu(lat, lon)
        self.target = (float(x), float(y))
        self._settle = None

    def step(self, dt_s: float) -> None:
        """Drive toward the target (GUIDED only)."""
        self.v_mps = 0.0
        if self._settle is not None and time.monotonic() >= self._settle[0]:
            _, self.x_m, self.y_m = self._settle
            self._settle = None
        if self.mode not in (GUIDED, OFFBOARD) or self.target is None or not self.armed:
            return
        dx, dy = self.target[0] - self.x_m, self.target[1] - self.y_m
        d = math.hypot(dx, dy)
        run = self.speed_mps * dt_s
        if d <= self.stop_short_m:          # its acceptance radius: it comes no nearer
            self.target = None
            return
        if d <= run:
            self.x_m, self.y_m = self.target
            if self.overshoot_m > 0 and d > 0:        # it stops past its target
                self.x_m += dx / d * self.overshoot_m
                self.y_m += dy / d * self.overshoot_m
            self.target = None
            if self.settle_short_m > 0:
                s = self.settle_short_m
                self._settle = (time.monotonic() + 0.5, self.x_m - s * math.cos(self.yaw_rad),
                                self.y_m - s * math.sin(self.yaw_rad))
            return
        self.yaw_rad = math.atan2(dy, dx)
        self.x_m += dx / d * run
        self.y_m += dy / d * run
        self.v_mps = self.speed_mps

    def send_position(self) -> None:
        lat, lon = self.frame.to_geodetic(self.x_m, self.y_m)
        vx = self.v_mps * math.sin(self.yaw_rad)   # north (ENU yaw: 0 east, ccw)
        vy = self.v_mps * math.cos(self.yaw_rad)   # east
        hdg = (90.0 - math.degrees(self.yaw_rad)) % 360.0
        self.m.global_position_int_send(int((time.monotonic() - self.t0) * 1000) & 0xFFFFFFFF,
                                        int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)),
                                        0, 0, int(vx * 100), int(vy * 100), 0,
                                        int(hdg * 100) % 36000)

    def send_heartbeat(self) -> None:
        mv = mavutil.mavlink
        self.m.heartbeat_send(mv.MAV_TYPE_GROUND_ROVER,
                              mv.MAV_AUTOPILOT_PX4 if self.px4 else mv.MAV_AUTOPILOT_ARDUPILOTMEGA,
                              mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                              | (mv.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0),
                              self.custom_mode(),
                              mv.MAV_STATE_ACTIVE if self.armed else mv.MAV_STATE_STANDBY)

    def send_health(self) -> None:
        """GPS_RAW_INT, EKF_STATUS_REPORT, SYS_STATUS: what the bridge's bring-up waits on."""
        fix, ekf = self.gps_fix(), self.ekf_ok()
        lat, lon = self.frame.to_geodetic(self.x_m, self.y_m)
        t_us = int(self.booted_s() * 1e6)
        self.m.gps_raw_int_send(t_us, fix, int(float(lat) * 1e7) if fix else 0,
                                int(float(lon) * 1e7) if fix else 0, 0, 65535, 65535, 0,
                                65535, 10 if fix else 0)
        self.m.ekf_status_report_send(_EKF_GPS if ekf else _EKF_BOOTING, 0, 0, 0, 0, 0)
        sensors = _SYS_GPS | _SYS_AHRS | _SYS_PREARM
        health = (_SYS_GPS if fix else 0) | (_SYS_AHRS | _SYS_PREARM if ekf else 0)
        self.m.sys_status_send(sensors, sensors, health, 0, 12000, -1, -1, 0, 0, 0, 0, 0, 0)

    def run(self) -> None:
        """10 Hz loop until :attr:`stop` is set."""
        nxt_hb = nxt_pos = nxt_health = last = time.monotonic()
        while not self.stop.is_set():
            now = time.monotonic()
            if self.operator is not None:
                self._set_mode(self.operator)
                self.operator = None
            shown = (self.mode, self.armed)
            if shown != self._shown:
                self._shown = shown
                print(f"MODE {self.mode} armed={int(self.armed)}", flush=True)
            self.step(now - last)
            last = now
            if now >= nxt_hb:
                self.send_heartbeat()
                nxt_hb += 1.0
            if now >= nxt_pos:
                if self.ekf_ok():       # like ArduPilot: no position before the EKF has one
                    self.send_position()
                nxt_pos += 0.1
            if now >= nxt_health:
                self.send_health()
                nxt_health += 0.5
            while True:
                msg = self.mav.recv_match(blocking=False)
                if msg is None:
                    break
                self.handle(msg)
            time.sleep(0.01)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl_mocks.rover", description=__doc__)
    p.add_argument("--mavlink", required=True, help="pymavlink URL, e.g. udpout:127.0.0.1:14551")
    p.add_argument("--start", default="38.5382,-121.7617", metavar="LAT,LON")
    p.add_argument("--speed-mps", type=float, default=2.0)
    p.add_argument("--ignore-first", type=int, default=0, metavar="N",
                   help="leave the first N commands unanswered")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot",
                   help="which autopilot's modes and commands to speak")
    p.add_argument("--refuse-arm", type=int, default=0, metavar="N",
                   help="refuse the first N ARMs after boot (a pre-arm check failing)")
    p.add_argument("--boot-s", type=float, default=1.0,
                   help="seconds until the EKF uses GPS (the GPS fix comes at 40 %% of it); "
                        "ArduPilot SITL needs about 42 s at speedup 1")
    p.add_argument("--steering", choices=("skid", "car"), default="skid",
                   help="the parameters it reports: a skid-steer rover that pivots (it turns "
                        "on the spot, as the mock does), or a car-like one (TURN_RADIUS 0.9 m)")
    p.add_argument("--heading-deg", type=float, default=0.0,
                   help="where it faces at the start, degrees clockwise from north (0)")
    p.add_argument("--settle-short-m", type=float, default=0.0,
                   help="after reaching a target, settle this far back along the way (PX4's "
                        "rover: about 0.3 m)")
    p.add_argument("--stop-short-m", type=float, default=0.0,
                   help="stop this far short of each target and come no nearer (PX4's "
                        "Ackermann rover stopped 0.27 m short of a node)")
    p.add_argument("--overshoot-m", type=float, default=0.0,
                   help="stop this far past each target, along the way (ArduRover SITL: "
                        "about 0.07 m)")
    p.add_argument("--offboard", action="store_true",
                   help="with --autopilot px4: take OFFBOARD and drive to its position "
                        "setpoints (else OFFBOARD is denied: DO_REPOSITION)")
    a = p.parse_args(argv)
    lat, lon = (float(v) for v in a.start.split(","))
    rover = MockRover(a.mavlink, lat, lon, a.speed_mps, a.ignore_first, a.sysid, a.autopilot,
                      a.boot_s, a.refuse_arm, a.steering, a.heading_deg)
    rover.settle_short_m = max(a.settle_short_m, 0.0)
    rover.stop_short_m = max(a.stop_short_m, 0.0)
    rover.overshoot_m = max(a.overshoot_m, 0.0)
    rover.offboard = a.offboard and rover.px4
    signal.signal(signal.SIGUSR1, lambda *_: setattr(rover, "operator", MANUAL))
    signal.signal(signal.SIGUSR2, lambda *_: setattr(rover, "operator", GUIDED))
    signal.signal(signal.SIGTERM, lambda *_: rover.stop.set())
    signal.signal(signal.SIGINT, lambda *_: rover.stop.set())
    rover.send_heartbeat()
    print("READY rover", flush=True)
    rover.run()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
