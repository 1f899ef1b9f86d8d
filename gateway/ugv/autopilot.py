"""What the rover bridge knows of an autopilot, sans I/O: its health for bring-up, its modes,
and whether someone else took it over (docs/rover-bridge.md).

:class:`Health` is fed every MAVLink message (pymavlink objects, or anything with the same
attributes) and answers :meth:`Health.sensors_ready`: a 3D GPS fix (``GPS_RAW_INT``) and an
EKF that uses it (``EKF_STATUS_REPORT``; without it, ``SYS_STATUS``'s GPS and AHRS health
bits), plus the pre-arm bit of ``SYS_STATUS`` when the autopilot reports one. It keeps the
autopilot's last ``STATUSTEXT`` lines, so a refusal can be shown with the autopilot's own
words (``PreArm: ...``, ``Arm: ...``), and it notices a reboot (``time_boot_ms`` going back).

:func:`takeover_reason` decides, from one HEARTBEAT, whether a person (or the autopilot's own
failsafe) has taken the rover from the bridge: ArduPilot in any mode but GUIDED (or HOLD when
the bridge itself holds it), PX4 in a manual main mode, or a rover disarmed that the bridge had
armed.

Examples
--------
>>> h = Health()
>>> h.sensors_ready()
(False, 'no GPS, EKF or SYS_STATUS report from the autopilot yet')
>>> mode_name(False, 15), mode_name(True, (4 << 16) | (3 << 24))
('GUIDED', 'AUTO.LOITER')
>>> takeover_reason(False, 0, armed=True, bridge_holds=False)
'mode changed to MANUAL (not by the bridge)'
>>> takeover_reason(False, 4, armed=True, bridge_holds=True) is None
True
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

from planner.kinematics import turn_deg, turn_room_m

__all__ = ["Health", "mode_name", "takeover_reason", "turn_refusal", "ardurover_turn_radius",
           "SKID_FUNCTIONS", "ARDUROVER_MODES", "GUIDED", "HOLD",
           "MANUAL", "EKF_NEEDED", "EKF_BAD"]

GUIDED, HOLD, MANUAL = 15, 4, 0
#: ArduPilot Rover's custom modes (``Rover/mode.h``).
ARDUROVER_MODES = {0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER",
                   6: "FOLLOW", 7: "SIMPLE", 8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL",
                   12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING"}
_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
             7: "STABILIZED", 8: "RATTITUDE"}
_PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
#: PX4 main modes in which a person drives (the bridge lets go).
_PX4_PERSON = {1, 2, 3, 5, 7, 8}

# EKF_STATUS_REPORT flags (MAVLink ESTIMATOR_STATUS_FLAGS)
_EKF_ATTITUDE, _EKF_VEL_HORIZ, _EKF_POS_HORIZ_ABS = 1, 2, 16
_EKF_CONST_POS_MODE, _EKF_UNINITIALIZED, _EKF_GPS_GLITCH = 128, 1024, 32768
#: Flags an EKF must report before the rover may be armed: attitude, horizontal velocity
#: and an absolute horizontal position (it uses GPS).
EKF_NEEDED = _EKF_ATTITUDE | _EKF_VEL_HORIZ | _EKF_POS_HORIZ_ABS
#: Flags that say it does not (yet): constant-position mode, uninitialised, GPS glitching.
EKF_BAD = _EKF_CONST_POS_MODE | _EKF_UNINITIALIZED | _EKF_GPS_GLITCH

# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR)
_SENSOR_GPS, _SENSOR_AHRS, _SENSOR_PREARM = 0x20, 0x200000, 0x10000000

_STATUSTEXT_KEPT = 8
#: A STATUSTEXT at least this severe (lower is worse: 4 WARNING, 3 ERROR, 2 CRITICAL) or
#: starting with one of these words is a reason worth showing.
_REASON_SEVERITY = 4
_REASON_PREFIXES = ("PreArm", "Arm", "Failsafe", "EKF", "GPS", "Mode", "Disarm")


def mode_name(px4: bool, custom_mode: int) -> str:
    """The mode's name as a ground station shows it (``GUIDED``, ``AUTO.LOITER``, ``mode 42``)."""
    if not px4:
        return ARDUROVER_MODES.get(custom_mode, f"mode {custom_mode}")
    main, sub = custom_mode >> 16 & 0xFF, custom_mode >> 24 & 0xFF
    name = _PX4_MAIN.get(main, f"main mode {main}")
    if main == 4:
        name += "." + _PX4_AUTO_SUB.get(sub, str(sub))
    return name


def takeover_reason(px4: bool, custom_mode: int, armed: bool, bridge_holds: bool,
                    was_armed: bool = True, px4_expected: int | None = None) -> str | None:
    """Why the rover is no longer the bridge's to drive, or None if it still is.

    Parameters
    ----------
    px4 : bool
        PX4 (main/sub mode encoding) rather than ArduPilot Rover.
    custom_mode : int
        The HEARTBEAT's ``custom_mode``.
    armed : bool
        The HEARTBEAT's ``MAV_MODE_FLAG_SAFETY_ARMED``.
    bridge_holds : bool
        The bridge itself put the rover in HOLD (AUTO.LOITER): that mode is then its own.
    was_armed : bool
        The HEARTBEAT showed the rover armed since the bridge armed it (an autopilot that never
        reports arming cannot be seen disarmed).
    px4_expected : int, optional
        PX4: the ``custom_mode`` the bridge itself set last (OFFBOARD while it drives,
        AUTO.LOITER when it holds). Any other main or sub mode is someone else's, an
        AUTO.LOITER or AUTO.RTL of a failsafe too. Without it, only a manual main mode is.
    """
    if was_armed and not armed:
        return "disarmed (not by the bridge)"
    if px4:
        main = custom_mode >> 16 & 0xFF
        if px4_expected is not None and (custom_mode ^ px4_expected) & 0xFFFF0000:
            return f"mode changed to {mode_name(True, custom_mode)} (not by the bridge)"
        if main in _PX4_PERSON:
            return f"mode changed to {mode_name(True, custom_mode)} (not by the bridge)"
        return None
    if custom_mode == GUIDED or (custom_mode == HOLD and bridge_holds):
        return None
    return f"mode changed to {mode_name(False, custom_mode)} (not by the bridge)"


@dataclass
class Health:
    """The autopilot's health as its messages report it (see module docstring).

    Attributes
    ----------
    gps_fix : int or None
        ``GPS_RAW_INT.fix_type`` (3: 3D fix), None until one came.
    satellites : int
    ekf_flags : int or None
        ``EKF_STATUS_REPORT.flags``, None until one came. (PX4 sends no EKF_STATUS_REPORT;
        its ``ESTIMATOR_STATUS.flags`` stayed 0x3ff, constant-position mode included, also
        once armed and driving on the SIH rover: not used. PX4's own pre-arm checks, which
        cover its estimator, are.)
    sys_status : tuple of int or None
        ``SYS_STATUS`` (present, enabled, health) sensor bits, None until one came.
    texts : deque of (float, int, str)
        The last ``STATUSTEXT`` lines: (receive time s, severity, text).
    rebooted : bool
        Set when ``time_boot_ms`` went back by more than a second (cleared by the caller).
    px4 : bool
        Set by the caller for a PX4 autopilot: its ``SYS_STATUS`` never lists the pre-arm
        bit as present but sets it in ``health`` once its checks pass (measured on PX4 main,
        SIH rover: present 0x200402f, health 0x320883f, then 0x1320c83f 4.8 s after boot).
    """

    gps_fix: int | None = None
    satellites: int = 0
    ekf_flags: int | None = None
    sys_status: tuple[int, int, int] | None = None
    texts: deque[tuple[float, int, str]] = field(
        default_factory=lambda: deque(maxlen=_STATUSTEXT_KEPT))
    rebooted: bool = False
    px4: bool = False
    _boot_ms: int = -1

    def reset(self) -> None:
        """Forget everything (a new connection, a rebooted autopilot)."""
        self.gps_fix = self.ekf_flags = self.sys_status = None
        self.satellites = 0
        self.texts.clear()
        self.rebooted = False
        self._boot_ms = -1

    @property
    def heard(self) -> bool:
        """Any of GPS_RAW_INT, EKF_STATUS_REPORT, SYS_STATUS came."""
        return not (self.gps_fix is None and self.ekf_flags is None and self.sys_status is None)

    def update(self, msg: Any, now_s: float) -> str | None:
        """Take one message; returns a STATUSTEXT line worth logging, else None."""
        t = msg.get_type()
        if t == "GPS_RAW_INT":
            self.gps_fix, self.satellites = int(msg.fix_type), int(msg.satellites_visible)
        elif t == "EKF_STATUS_REPORT":
            self.ekf_flags = int(msg.flags)
        elif t == "SYS_STATUS":
            self.sys_status = (int(msg.onboard_control_sensors_present),
                               int(msg.onboard_control_sensors_enabled),
                               int(msg.onboard_control_sensors_health))
        elif t == "STATUSTEXT":
            text = str(msg.text).strip("\x00 ").strip()
            if text:
                sev = int(msg.severity)
                self.texts.append((now_s, sev, text))
                if sev <= _REASON_SEVERITY or text.startswith(_REASON_PREFIXES):
                    return text
        if t in ("GLOBAL_POSITION_INT", "SYSTEM_TIME", "ATTITUDE"):
            boot = int(msg.time_boot_ms)
            if self._boot_ms >= 0 and boot + 1000 < self._boot_ms:
                self.rebooted = True
            self._boot_ms = boot
        return None

    def last_text(self, since_s: float, prefixes: tuple[str, ...] = _REASON_PREFIXES) -> str:
        """The newest STATUSTEXT received at or after ``since_s`` that is a warning or worse
        or starts with one of ``prefixes``; "" if none."""
        for t, sev, text in reversed(self.texts):
            if t < since_s:
                break
            if sev <= _REASON_SEVERITY or text.startswith(prefixes):
                return text
        return ""

    def sensors_ready(self, has_position: bool = False) -> tuple[bool, str]:
        """(ready, why not): positive evidence of a 3D GPS fix (``GPS_RAW_INT`` fix_type >= 3,
        or without it ``SYS_STATUS``'s GPS health bit) and of an EKF that uses it
        (``EKF_STATUS_REPORT`` flags, or without it ``SYS_STATUS``'s AHRS health bit, or without either a valid ``GLOBAL_POSITION_INT``:
        ``has_position``); and the pre-arm bit of ``SYS_STATUS`` when the autopilot reports
        one (PX4: always, in ``health`` only)."""
        if not self.heard:
            return False, "no GPS, EKF or SYS_STATUS report from the autopilot yet"
        present = enabled = health = 0
        if self.sys_status is not None:
            present, enabled, health = self.sys_status
        if self.gps_fix is not None:
            if self.gps_fix < 3:
                return False, (f"waiting for a 3D GPS fix (GPS_RAW_INT fix_type {self.gps_fix}"
                               f", {self.satellites} satellites)")
        elif present & _SENSOR_GPS:
            if not health & _SENSOR_GPS:
                return False, "waiting for a GPS fix (SYS_STATUS: GPS not healthy)"
        else:
            return False, "no GPS report (GPS_RAW_INT, SYS_STATUS) from the autopilot yet"
        if self.ekf_flags is not None:
            f = self.ekf_flags
            if (f & EKF_NEEDED) != EKF_NEEDED or f & EKF_BAD:
                missing = [n for bit, n in ((_EKF_ATTITUDE, "attitude"),
                                            (_EKF_VEL_HORIZ, "horizontal velocity"),
                                            (_EKF_POS_HORIZ_ABS, "absolute position"))
                           if not f & bit]
                bad = [n for bit, n in ((_EKF_CONST_POS_MODE, "constant-position mode"),
                                        (_EKF_UNINITIALIZED, "uninitialised"),
                                        (_EKF_GPS_GLITCH, "GPS glitching")) if f & bit]
                what = ", ".join([f"no {m}" for m in missing] + bad)
                return False, f"waiting for the EKF to use GPS (flags 0x{f:x}: {what})"
        elif present & _SENSOR_AHRS:
            if not (enabled & _SENSOR_AHRS and health & _SENSOR_AHRS):
                return False, "waiting for the EKF (SYS_STATUS: AHRS not healthy)"
        elif not has_position:
            return False, "waiting for a position (GLOBAL_POSITION_INT) from the autopilot"
        if (present & _SENSOR_PREARM or self.px4 and self.sys_status is not None) and \
                not health & _SENSOR_PREARM:
            why = self.last_text(0.0, ("PreArm",))
            return False, "pre-arm checks failing" + (f": {why}" if why else "")
        return True, ""


def turn_refusal(turn_radius_m: float, lane_half_width_m: float, heading_in_deg: float,
                 heading_out_deg: float) -> str | None:
    """Why a vehicle that cannot turn on the spot must not make this turn, or None.

    The bridge drives one node at a time: the rover stands at the node, facing along the leg
    it came by (``heading_in_deg``), and must set off along ``heading_out_deg``. A vehicle
    with a minimum turning radius R (``turn_radius_m``; 0: it turns on the spot) turns by θ
    on an arc that leaves the old line by R(1 - cos θ) and overshoots the new one by R sin θ
    (R for θ over 90°). Either must stay within the lane, ``lane_half_width_m`` each side of
    the lattice line (the plants are beyond): a 90° turn needs R <= the half-width, a
    U-turn 2R (its sideways excursion).

    >>> turn_refusal(0.0, 0.5, 0.0, 90.0) is None
    True
    >>> turn_refusal(0.4, 0.5, 0.0, 90.0) is None
    True
    >>> turn_refusal(1.5, 0.5, 0.0, 90.0)
    'a 90° turn needs 1.50 m beside the lattice line (minimum turning radius 1.50 m), the lane leaves 0.50 m'
    >>> turn_refusal(1.5, 0.5, 0.0, 10.0) is None      # 0.39 m: fits
    True
    """
    if turn_radius_m <= 0:
        return None
    theta = turn_deg(heading_in_deg, heading_out_deg)
    need = turn_room_m(turn_radius_m, theta)
    if need <= lane_half_width_m + 1e-9:
        return None
    return (f"a {theta:.0f}° turn needs {need:.2f} m beside the lattice line (minimum turning "
            f"radius {turn_radius_m:.2f} m), the lane leaves {lane_half_width_m:.2f} m")


#: ArduRover's output functions of a skid-steer rover's two sides (ThrottleLeft, ThrottleRight)
SKID_FUNCTIONS = (73, 74)


def ardurover_turn_radius(params: dict[str, float]) -> float:
    """An ArduRover's minimum turning radius (m) from its parameters.

    A skid-steer rover (an output ``SERVOn_FUNCTION`` on ThrottleLeft 73 or ThrottleRight 74)
    that pivots (``WP_PIVOT_ANGLE`` > 0: turns of more than that angle are made on the spot)
    turns on the spot: 0. Any other turns on ``TURN_RADIUS`` (ArduRover's own figure for
    its path planning; a car-like rover's default is 0.9 m).

    Parameters
    ----------
    params : dict of str to float
        ``TURN_RADIUS``, ``WP_PIVOT_ANGLE`` and ``SERVO1_FUNCTION`` .. ``SERVO4_FUNCTION``.

    Examples
    --------
    >>> ardurover_turn_radius({"TURN_RADIUS": 0.9, "WP_PIVOT_ANGLE": 60, "SERVO1_FUNCTION": 73,
    ...                        "SERVO2_FUNCTION": 0, "SERVO3_FUNCTION": 74, "SERVO4_FUNCTION": 0})
    0.0
    >>> ardurover_turn_radius({"TURN_RADIUS": 0.9, "WP_PIVOT_ANGLE": 60, "SERVO1_FUNCTION": 26,
    ...                        "SERVO2_FUNCTION": 0, "SERVO3_FUNCTION": 70, "SERVO4_FUNCTION": 0})
    0.9
    """
    skid = any(int(v) in SKID_FUNCTIONS for k, v in params.items() if k.startswith("SERVO"))
    if skid and params.get("WP_PIVOT_ANGLE", 0.0) > 0:
        return 0.0
    return max(0.0, float(params.get("TURN_RADIUS", 0.0)))
