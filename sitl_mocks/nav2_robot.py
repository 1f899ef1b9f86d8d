"""A fake Nav2 robot: a Zenoh peer that behaves on the wire as a ROS 2 robot on rmw_zenoh.

``python -m sitl_mocks.nav2_robot --ns /ugv1 --connect tcp/127.0.0.1:7447 --map-origin
LAT,LON,ALT --start LAT,LON`` declares, as rmw_zenoh would (docs/ros2.md):

- the liveliness tokens of one node ``<ns>/bt_navigator`` with its subscription on
  ``<ns>/goal_pose`` (geometry_msgs/PoseStamped) and its publishers of ``<ns>/odom``
  (nav_msgs/Odometry, reliable) and ``<ns>/fix`` (sensor_msgs/NavSatFix, sensor data QoS);
- a subscriber on the exact data key of its goal topic, plus one on ``*/<goal topic>/*/*``
  that sees what a real robot never would (another domain, type or type hash) and rejects it
  out loud; a goal without the 33-byte attachment, with a bad one, with a sequence number
  not above the publisher's last, with garbage CDR, non-finite numbers or another frame than
  ``map`` is rejected too. Each rejection prints ``REJECT <reason> <detail>``;
- odometry at ``--rate-hz`` in the ``odom`` frame (origin: where it started, axes east and
  north; ``--odom-frame map`` publishes it in the map frame), and a NavSatFix of its position.

Each goal accepted prints ``GOAL <seq> <source t_ns> <receive t_ns> <x> <y>``; it then drives
there (a unicycle: turn in place, then the straight line, as ``sitl_mocks.ugv``) and stops,
facing the goal's orientation. Prints ``READY nav2 <ns>`` once declared. ``--stop-odom-after
S`` stops the odometry (the node stays in the graph), for loss tests.

Independent of the bridge's code except for the sans-I/O wire helpers (:mod:`adapters.ros2_wire`,
checked against rmw_zenoh's published examples in tests/test_ros2_wire.py).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from adapters.errors import DecodeError
from adapters.ros2_wire import (
    NAVSATFIX,
    ODOMETRY,
    POSE_STAMPED,
    SENSOR_QOS,
    Entity,
    EntityKind,
    Fix,
    Odom,
    Qos,
    check_namespace,
    decode_attachment,
    decode_goal,
    encode_attachment,
    encode_fix,
    encode_odom,
    parse_topic_key,
    qualify,
    topic_key,
)
from planner.geo import LocalFrame
from sitl_mocks.ugv import Unicycle

_OUT = threading.Lock()


def _say(line: str) -> None:
    """One stdout line, whole: the zenoh callbacks print from several threads, and two
    ``print`` calls interleaved ("REJECT a ...REJECT b ...", then two newlines: a test waiting
    for the second line never saw it)."""
    with _OUT:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()

__all__ = ["main", "FakeNav2Robot"]


def _triple(text: str, n_min: int) -> tuple[float, ...]:
    vals = tuple(float(v) for v in text.split(","))
    if not n_min <= len(vals) <= 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected {n_min} to 3 numbers")
    return vals


class FakeNav2Robot:
    """The robot (see the module docstring)."""

    def __init__(self, session: zenoh.Session, ns: str, domain_id: int, origin: LocalFrame,
                 start_xy: tuple[float, float], speed_mps: float, turn_rate_dps: float,
                 rate_hz: float = 10.0, odom_frame: str = "odom",
                 stop_odom_after_s: float | None = None) -> None:
        self.s = session
        self.ns = check_namespace(ns)
        self.domain = domain_id
        self.origin = origin
        self.start = start_xy
        self.model = Unicycle(start_xy[0], start_xy[1], speed_mps=speed_mps,
                              turn_rate_dps=turn_rate_dps)
        self.rate_hz = rate_hz
        self.odom_frame = odom_frame
        self.stop_odom_after_s = stop_odom_after_s
        self.goal_yaw: float | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._last_seq: dict[bytes, int] = {}
        zid = str(session.info.zid())
        node = "bt_navigator"
        self.goal_topic = qualify(self.ns, "goal_pose")
        self.odom_topic = qualify(self.ns, "odom")
        self.fix_topic = qualify(self.ns, "fix")

        def ent(eid: int, kind: EntityKind, topic: str | None = None, typename: str | None = None,
                qos: Qos | None = None) -> Entity:
            return Entity(domain_id, zid, 0, eid, kind, self.ns, node, topic=topic,
                          typename=typename, qos=qos)

        self.entities = [ent(0, EntityKind.NODE),
                         ent(1, EntityKind.SUBSCRIPTION, self.goal_topic, POSE_STAMPED, Qos()),
                         ent(2, EntityKind.PUBLISHER, self.odom_topic, ODOMETRY, Qos()),
                         ent(3, EntityKind.PUBLISHER, self.fix_topic, NAVSATFIX, SENSOR_QOS)]
        self._gids = {e.entity_id: e.gid for e in self.entities}
        self._seq = {2: 0, 3: 0}
        self.goal_key = topic_key(domain_id, self.goal_topic, POSE_STAMPED)
        self._odom_pub = session.declare_publisher(topic_key(domain_id, self.odom_topic,
                                                             ODOMETRY))
        self._fix_pub = session.declare_publisher(topic_key(domain_id, self.fix_topic,
                                                            NAVSATFIX))
        self._sub = session.declare_subscriber(self.goal_key, self._on_goal)
        self._watch = session.declare_subscriber(
            f"*/{self.goal_topic.strip('/')}/*/*", self._on_any_goal)
        self._tokens = [session.liveliness().declare_token(e.key()) for e in self.entities]

    @staticmethod
    def _reject(reason: str, detail: str) -> None:
        _say(f"REJECT {reason} {detail}")

    def _on_any_goal(self, sample: zenoh.Sample) -> None:
        """What rmw_zenoh's exact-key subscriber never receives: say why."""
        key = str(sample.key_expr)
        if key == self.goal_key:
            return
        try:
            d, _t, dds, _h = parse_topic_key(key)
        except DecodeError as e:
            self._reject(e.reason, key)
            return
        _d, _t, want_dds, _wh = parse_topic_key(self.goal_key)
        reason = ("other_domain" if d != self.domain else
                  "wrong_type" if dds != want_dds else "wrong_hash")
        self._reject(reason, key)

    def _on_goal(self, sample: zenoh.Sample) -> None:
        rx_ns = time.time_ns()
        att_z = sample.attachment
        try:
            att = decode_attachment(None if att_z is None else att_z.to_bytes())
            goal = decode_goal(sample.payload.to_bytes())
        except DecodeError as e:
            self._reject(e.reason, str(e))
            return
        if self._last_seq.get(att.gid, 0) >= att.seq:
            self._reject("old_seq", f"seq {att.seq} not above {self._last_seq[att.gid]}")
            return
        self._last_seq[att.gid] = att.seq
        if goal.frame_id != "map":
            self._reject("wrong_frame", f"goal in frame {goal.frame_id!r}, not 'map'")
            return
        with self._lock:
            here = (self.model.x_m, self.model.y_m)
            self.model.target = None if math.hypot(goal.x_m - here[0], goal.y_m - here[1]) < 1e-3 \
                else (goal.x_m, goal.y_m)
            self.goal_yaw = goal.yaw_rad
        _say(f"GOAL {att.seq} {att.t_ns} {rx_ns} {goal.x_m:.3f} {goal.y_m:.3f}")

    def _put(self, pub: zenoh.Publisher, eid: int, payload: bytes, t_ns: int) -> None:
        self._seq[eid] += 1
        pub.put(payload, attachment=encode_attachment(self._seq[eid], t_ns, self._gids[eid]))

    def run(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = last = time.monotonic()
        nxt = t0
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                arrived = self.model.step(min(now - last, 1.0))
                if arrived and self.goal_yaw is not None:
                    self.model.yaw_rad = self.goal_yaw      # Nav2 ends facing the goal
                x, y, yaw, v = self.model.x_m, self.model.y_m, self.model.yaw_rad, self.model.v_mps
            last = now
            if self.stop_odom_after_s is None or now - t0 < self.stop_odom_after_s:
                t_ns = time.time_ns()
                ox, oy = (x, y) if self.odom_frame == "map" else (x - self.start[0],
                                                                   y - self.start[1])
                vx = v   # in base_link: forward
                self._put(self._odom_pub, 2, encode_odom(Odom(self.odom_frame, "base_link", ox,
                                                              oy, 0.0, yaw, vx, 0.0, 0.0,
                                                              t_ns)), t_ns)
                lat, lon = self.origin.to_geodetic(x, y)
                self._put(self._fix_pub, 3, encode_fix(Fix("gps", float(lat), float(lon),
                                                           self.origin.alt0_m, 0, t_ns)), t_ns)
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:
                nxt, delay = time.monotonic(), 0.0
            self._stop.wait(max(0.0, delay))

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        objs: list[Any] = [*self._tokens, self._sub, self._watch, self._odom_pub, self._fix_pub]
        for o in objs:
            with contextlib.suppress(zenoh.ZError):
                o.undeclare()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl_mocks.nav2_robot",
                                description="A fake Nav2 robot on rmw_zenoh's wire format.")
    p.add_argument("--ns", required=True, help="robot namespace, e.g. /ugv1")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="the Zenoh router (rmw_zenohd stand-in)")
    p.add_argument("--domain-id", type=int, default=0)
    p.add_argument("--map-origin", required=True, type=lambda t: _triple(t, 2),
                   help="LAT,LON[,ALT] of the map frame")
    p.add_argument("--start", required=True, type=lambda t: _triple(t, 2), help="LAT,LON")
    p.add_argument("--speed-mps", type=float, default=1.0)
    p.add_argument("--turn-rate-dps", type=float, default=90.0)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--odom-frame", default="odom", help="odom (default) or map")
    p.add_argument("--stop-odom-after", type=float, default=None, metavar="S")
    args = p.parse_args(argv)
    origin = LocalFrame(*args.map_origin)
    sx, sy = origin.to_enu(args.start[0], args.start[1])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", f"{args.connect!r}".replace("'", '"'))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')   # rmw_zenoh: localhost:0
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    robot = FakeNav2Robot(session, args.ns, args.domain_id, origin, (float(sx), float(sy)),
                          args.speed_mps, args.turn_rate_dps, args.rate_hz, args.odom_frame,
                          args.stop_odom_after)
    signal.signal(signal.SIGTERM, lambda *_: robot.stop())
    signal.signal(signal.SIGINT, lambda *_: robot.stop())
    _say(f"READY nav2 {robot.ns}")
    try:
        robot.run()
    finally:
        robot.close()
        session.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
