"""One ROS 2 robot as a fieldgw UGV, sans I/O: waypoints to Nav2 goals, odometry and fixes
to UGV states, arrival and loss judged on the robot's odometry (docs/ros2.md).

:class:`RobotTranslator` takes every input with the time it came (``now_ns``) and returns what
to send; the bridge process (``gateway/ros2``) owns the sockets, the clock and the threads.

Frames (REP 103/105): the ``map`` frame is ENU metres at the map origin (latitude, longitude,
altitude: a :class:`~planner.geo.LocalFrame`). Goals go out in ``map``. Odometry whose
``header.frame_id`` is the map frame (a GNSS-fused ``odometry/global``) is used as it is;
odometry in the robot's ``odom`` frame is placed in ``map`` by ``map <- odom``: a rotation
``odom_yaw_rad`` (0: the odom frame's axes point east and north, as with an absolute heading)
and a translation learnt from the first fix received while the odometry is fresh (the fix's
ENU position minus the rotated odometry position). The anchor is learnt again each time the
robot joins.

Arrival: the robot has reached its waypoint when its odometry position (in ``map``) is within
``arrive_m`` of the goal; it is then ``idle`` on the waypoint's node. It is lost (the UGV
leaves the mission) when its odometry is older than ``odom_timeout_s``, or when the bridge
says its node tokens are gone (:meth:`RobotTranslator.set_present`).

``hold`` (a hold waypoint, or the gateway gone) sends a goal where the robot stands, facing
where it faces: Nav2 ends the navigation there and the robot stops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from adapters.ros2_wire import Fix, Goal, Odom
from adapters.zenoh_payloads import UgvState, Waypoint
from planner.geo import LocalFrame

__all__ = ["RobotOptions", "RobotTranslator"]


@dataclass(frozen=True)
class RobotOptions:
    """How one robot is read.

    Attributes
    ----------
    map_frame : str
        The goals' frame and the frame odometry may come in directly (Nav2: ``map``).
    odom_yaw_rad : float
        Yaw of the robot's odom frame in the map frame (ENU radians).
    arrive_m : float
        Arrival radius.
    odom_timeout_s : float
        Odometry older than this: the robot is lost.
    max_speed_mps : float
        Speeds reported above this are cut to it (the gateway refuses > 100 m/s).
    """

    map_frame: str = "map"
    odom_yaw_rad: float = 0.0
    arrive_m: float = 0.5
    odom_timeout_s: float = 1.0
    max_speed_mps: float = 100.0


class RobotTranslator:
    """The state of one robot; every method takes the receive time ``now_ns``.

    Parameters
    ----------
    ugv : str
        The robot's UGV id.
    origin : LocalFrame
        The map frame's origin.
    opts : RobotOptions

    Examples
    --------
    >>> from adapters.ros2_wire import Odom
    >>> t = RobotTranslator("ugv1", LocalFrame(45.0, 7.0))
    >>> t.on_odom(Odom("map", "base_link", 0, 0, 0, 0, 0, 0, 0, 1), now_ns=1)
    >>> t.set_present(True, now_ns=1)
    >>> t.present(now_ns=2), t.state(now_ns=2).status
    (True, 'idle')
    """

    def __init__(self, ugv: str, origin: LocalFrame, opts: RobotOptions = RobotOptions()) -> None:
        self.ugv = ugv
        self.origin = origin
        self.opts = opts
        self._nodes_alive = False
        self._odom: Odom | None = None
        self._odom_rx_ns = 0
        self._anchor: tuple[float, float] | None = None
        self._target: Waypoint | None = None
        self._target_xy: tuple[float, float] | None = None
        self.node: int | None = None
        self.holding = False
        self.last_fix: Fix | None = None

    # -- inputs --------------------------------------------------------------------------------

    def set_present(self, alive: bool, now_ns: int) -> None:
        """The robot's node tokens (some node in its namespace) appeared or all dropped."""
        if alive and not self._nodes_alive:
            self._anchor = None          # learnt again on each join
        self._nodes_alive = alive

    def on_odom(self, odom: Odom, now_ns: int) -> None:
        """An odometry sample (already decoded and validated)."""
        self._odom, self._odom_rx_ns = odom, now_ns

    def on_fix(self, fix: Fix, now_ns: int) -> None:
        """A fix: anchors odom-frame odometry if not yet anchored."""
        self.last_fix = fix
        if fix.status < 0 or self._anchor is not None or not self._odom_fresh(now_ns):
            return
        assert self._odom is not None
        if self._odom.frame_id == self.opts.map_frame:
            return
        fx, fy = self.origin.to_enu(fix.lat_deg, fix.lon_deg)
        ox, oy = self._rotate(self._odom.x_m, self._odom.y_m)
        self._anchor = (float(fx) - ox, float(fy) - oy)

    def on_waypoint(self, wp: Waypoint, now_ns: int) -> Goal | None:
        """The goal to publish for a waypoint (None: the robot's position is not known yet,
        or the waypoint is where it already stands)."""
        pose = self.map_pose(now_ns)
        if wp.hold:
            return self.hold(now_ns)
        x, y = self.origin.to_enu(wp.lat, wp.lon)
        tx, ty = float(x), float(y)
        self.holding = False
        self._target, self._target_xy = wp, (tx, ty)
        self.node = None
        if pose is None:
            yaw = 0.0
        else:
            px, py, yaw = pose
            if math.hypot(tx - px, ty - py) <= self.opts.arrive_m:
                self._arrived()
            else:
                yaw = math.atan2(ty - py, tx - px)      # face along the edge
        return Goal(self.opts.map_frame, tx, ty, yaw, now_ns)

    def hold(self, now_ns: int) -> Goal | None:
        """Stop where the robot stands: a goal at its pose (None if its pose is unknown)."""
        self.holding = True
        self._target = self._target_xy = None
        pose = self.map_pose(now_ns)
        if pose is None:
            return None
        return Goal(self.opts.map_frame, pose[0], pose[1], pose[2], now_ns)

    # -- outputs -------------------------------------------------------------------------------

    def _odom_fresh(self, now_ns: int) -> bool:
        return (self._odom is not None
                and now_ns - self._odom_rx_ns <= self.opts.odom_timeout_s * 1e9)

    def present(self, now_ns: int) -> bool:
        """True while the node tokens are there, odometry is fresh and placed in the map."""
        return self._nodes_alive and self._odom_fresh(now_ns) and self.map_pose(now_ns) is not None

    def why_absent(self, now_ns: int) -> str:
        """Why :meth:`present` is False (for the log)."""
        if not self._nodes_alive:
            return "no ROS node of its namespace in the graph (no node token)"
        if not self._odom_fresh(now_ns):
            return (f"no odometry for {self.opts.odom_timeout_s:g} s" if self._odom is not None
                    else "no odometry yet")
        return "odometry in the odom frame, no fix yet to place it in the map"

    def _rotate(self, x: float, y: float) -> tuple[float, float]:
        c, s = math.cos(self.opts.odom_yaw_rad), math.sin(self.opts.odom_yaw_rad)
        return c * x - s * y, s * x + c * y

    def map_pose(self, now_ns: int) -> tuple[float, float, float] | None:
        """The robot's (x, y, yaw) in the map frame from its last odometry, or None."""
        o = self._odom
        if o is None:
            return None
        if o.frame_id == self.opts.map_frame:
            return o.x_m, o.y_m, o.yaw_rad
        if self._anchor is None:
            return None
        x, y = self._rotate(o.x_m, o.y_m)
        return x + self._anchor[0], y + self._anchor[1], o.yaw_rad + self.opts.odom_yaw_rad

    def _arrived(self) -> None:
        assert self._target is not None
        self.node = self._target.node
        self._target = self._target_xy = None

    def state(self, now_ns: int) -> UgvState | None:
        """The UGV state to publish now (None while not :meth:`present`); judges arrival."""
        if not self.present(now_ns):
            return None
        pose = self.map_pose(now_ns)
        assert pose is not None and self._odom is not None
        x, y, yaw = pose
        if self._target_xy is not None and math.hypot(self._target_xy[0] - x,
                                                      self._target_xy[1] - y) <= self.opts.arrive_m:
            self._arrived()
        lat, lon = self.origin.to_geodetic(x, y)
        speed = min(math.hypot(self._odom.vx_mps, self._odom.vy_mps), self.opts.max_speed_mps)
        status = ("holding" if self.holding else
                  "driving" if self._target is not None else "idle")
        heading = (90.0 - math.degrees(yaw)) % 360.0
        return UgvState(t_ns=now_ns, lat=float(lat), lon=float(lon),
                        heading_deg=round(heading, 6), speed_mps=round(speed, 6),
                        node=self.node, status=status, ugv=self.ugv)

    def forget_target(self) -> None:
        """The robot left: its goal is void (the gateway sends a new one when it is back)."""
        self._target = self._target_xy = None
