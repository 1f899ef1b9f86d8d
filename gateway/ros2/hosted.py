"""The ROS 2 robots of ``[ros2]``, driven from inside the gateway process (docs/ros2.md).

The same :class:`~gateway.ros2.bridge.Ros2Bridge` that ``fieldgw ros2-bridge`` runs, with two
differences:

- its fieldgw side is the gateway's own Zenoh session. Zenoh hands a session's puts and
  liveliness tokens to that session's own subscribers, so each robot still reaches the
  mission core through the one vehicle seam (its UGV token, its waypoints, its states on the
  keys of docs/zenoh.md): the core does not know that a UGV is a ROS 2 robot, and
  ``replay --check`` replays the same inputs as for any UGV;
- its ROS 2 traffic (goals out, accepted odometry and fixes in) goes into the mission's own
  recording (:meth:`adapters.mcap_record.Recorder.write_ros2`) through the ``record`` sink the
  runner gives, not into a file of its own.

Its ROS side is a second Zenoh session to the robots' router (``[ros2] connect``), opened as
rmw_zenoh opens its sessions (peer, listening on loopback), so that the gateway is one ROS 2
node in the robots' graph (``[ros2] node_name``). The bridge's loop (robots' presence and UGV
states at ``rate_hz``) runs on a thread of its own; zenoh calls its handlers on zenoh's.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
from typing import Any

from adapters.ros2_nav import RobotOptions
from adapters.ros2_wire import check_namespace
from adapters.zenoh_session import exposure_warning, open_session
from gateway.config import MissionConfig, Ros2Section
from gateway.ros2.bridge import RecordSink, Ros2Bridge, Ros2BridgeOptions

__all__ = ["HostedRos2", "bridge_options", "ros_session_settings"]

log = logging.getLogger("fieldgw.ros2")


def bridge_options(cfg: MissionConfig) -> Ros2BridgeOptions:
    """The bridge's options from the (checked) ``[ros2]`` section and the mission's field id.

    >>> from gateway.config import parse_config
    >>> from pathlib import Path
    >>> cfg = parse_config({"ros2": {"robots": ["ugv1", "ugv2=/husky"], "domain_id": 3,
    ...                              "map_origin": [38.5, -121.7]}}, "m.toml", Path("."))
    >>> o = bridge_options(cfg)
    >>> o.robots, o.origin, o.domain_id, o.node_name
    ((('ugv1', '/ugv1'), ('ugv2', '/husky')), (38.5, -121.7, 0.0), 3, 'fieldgw_gateway')
    """
    r: Ros2Section = cfg.ros2
    robots = []
    for spec in r.robots:
        ugv, _, ns = spec.partition("=")
        robots.append((ugv, check_namespace(ns or f"/{ugv}")))
    lat, lon, alt = (*r.map_origin, 0.0)[:3]
    domain = r.domain_id if isinstance(r.domain_id, int) else 0   # resolved by load_config
    return Ros2BridgeOptions(
        cfg.field_id, tuple(robots), (lat, lon, alt), domain, r.node_name, r.node_namespace,
        r.goal_topic, r.odom_topic, r.fix_topic,
        RobotOptions(r.map_frame, math.radians(r.odom_yaw_deg), r.arrive_m, r.odom_timeout_s),
        r.rate_hz, None)


def ros_session_settings(r: Ros2Section) -> dict[str, Any]:
    """The ROS side's Zenoh table (as ``[zenoh]``): peer listening on ``listen``, or client.

    >>> from gateway.config import Ros2Section
    >>> ros_session_settings(Ros2Section())
    {'mode': 'peer', 'connect': ['tcp/localhost:7447'], 'listen': ['tcp/127.0.0.1:0']}
    """
    return {"mode": r.mode, "connect": list(r.connect),
            "listen": list(r.listen) if r.mode == "peer" else []}


class HostedRos2:
    """The ``[ros2]`` robots of one gateway run: start with :meth:`start`, end with
    :meth:`close` (before the gateway's own session closes).

    Parameters
    ----------
    cfg : MissionConfig
        With ``cfg.ros2.robots`` not empty.
    fieldgw : zenoh.Session
        The gateway's own session (its UGV link's).
    record : RecordSink
        Where the ROS 2 traffic goes (the mission's recording; called on zenoh's threads and
        the bridge's).
    """

    def __init__(self, cfg: MissionConfig, fieldgw: Any, record: RecordSink) -> None:
        self.opts = bridge_options(cfg)
        settings = ros_session_settings(cfg.ros2)
        self._connect = settings["connect"]
        warning = exposure_warning(settings)
        if warning:
            log.warning("[ros2]: %s", warning)
        self.ros = open_session(settings, cfg.base_dir, source=f"{cfg.source} [ros2]")
        try:
            self.bridge = Ros2Bridge(fieldgw, self.ros, self.opts, record=record)
        except BaseException:
            self.ros.close()
            raise
        self._thread: threading.Thread | None = None

    @property
    def counters(self) -> dict[str, int]:
        """The bridge's counters (``rx_*``, ``tx_goal``, ``joined``, ``lost``, ``rej_*``...)."""
        return dict(self.bridge.counters)

    def start(self) -> None:
        """Run the bridge's loop on its own thread."""
        self._thread = threading.Thread(target=self.bridge.run, name="fieldgw-ros2",
                                        daemon=True)
        self._thread.start()
        log.info("ROS 2 robots %s on %s (domain %d), node %s",
                 ", ".join(f"{u}={n}" for u, n in self.opts.robots),
                 ", ".join(self._connect),
                 self.opts.domain_id, self.opts.node_name)

    def close(self) -> None:
        """Drop the robots' UGV tokens and the ROS entities, close the ROS session."""
        self.bridge.stop()
        if self._thread is not None:
            self._thread.join(5.0)
        else:
            self.bridge.close()
        with contextlib.suppress(Exception):
            self.ros.close()
