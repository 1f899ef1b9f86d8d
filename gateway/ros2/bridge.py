"""The ROS 2 bridge: ROS 2 robots (Nav2 on rmw_zenoh) as fieldgw UGVs (docs/ros2.md).

Two Zenoh sessions. On the fieldgw side each robot is a UGV like any other
(:class:`~adapters.ugv_link.UgvEndpoint`: its liveliness token, its waypoints, its state), so
the mission core sees a ROS 2 robot, a mock UGV and an ArduPilot rover behind
``fieldgw ugv-bridge`` alike. On the ROS side the bridge is one ROS 2 node
(:class:`RosNode`, default ``/fieldgw_ros2_bridge``) that speaks rmw_zenoh's wire format
(:mod:`adapters.ros2_wire`): per robot namespace it publishes ``<ns>/goal_pose``
(geometry_msgs/PoseStamped) and subscribes to ``<ns>/odom`` (nav_msgs/Odometry) and
``<ns>/fix`` (sensor_msgs/NavSatFix), and declares the node's, the publishers' and the
subscriptions' liveliness tokens, so ``ros2 node list`` and ``ros2 topic info -v`` on the
robots show it.

Translation (waypoint to goal, odometry to state, arrival, loss) is
:class:`adapters.ros2_nav.RobotTranslator`. A robot is present while a ROS node of its
namespace is in the graph (its ``NN`` token, in the bridge's domain) and its odometry is
fresh; when either goes, the UGV's token is dropped (the gateway shares its cell), and it is
declared again when both are back.

Every sample received is checked as rmw_zenoh would, and more: the subscriber listens on
``*/<topic>/*/*`` so that a sample of another domain, type or type hash is not just silence
but a counted rejection with a log line (``other_domain``, ``wrong_type``, ``wrong_hash``), as
are ``no_attachment``, ``bad_attachment``, ``bad_cdr``, ``nan``, ``out_of_range`` and
``too_large``; nothing else changes. Tokens of the robots' namespaces in another domain, and
publishers of their topics with another type hash, are logged once each.

The ROS 2 traffic (goals out, accepted odometry and fixes in) goes to a :class:`RecordSink`:
in the gateway that hosts the robots itself (:mod:`gateway.ros2.hosted`), the mission's own
recording; in the standalone ``fieldgw ros2-bridge``, the bridge's own MCAP file
(:class:`adapters.ros2_record.Ros2Recorder`) when a recording folder is given. The gateway
records the fieldgw side (waypoints, states, tokens) as for every UGV.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import zenoh

from adapters.errors import DecodeError, RecordingError, TransportError
from adapters.ros2_nav import RobotOptions, RobotTranslator
from adapters.ros2_record import Ros2Recorder
from adapters.ros2_wire import (
    DEFAULT_QOS,
    NAVSATFIX,
    ODOMETRY,
    POSE_STAMPED,
    SENSOR_QOS,
    Attachment,
    Entity,
    EntityKind,
    Goal,
    Qos,
    check_domain,
    check_namespace,
    decode_attachment,
    decode_fix,
    decode_odom,
    encode_attachment,
    encode_goal,
    parse_entity,
    parse_topic_key,
    qualify,
    ros_type,
    topic_key,
    topic_wildcard,
)
from adapters.ugv_link import RateLimitedLog, UgvEndpoint
from adapters.zenoh_payloads import Waypoint, check_id
from planner.geo import LocalFrame

__all__ = ["RosNode", "RosPublisher", "Ros2BridgeOptions", "Ros2Bridge", "RecordSink"]

log = logging.getLogger(__name__)

Decoder = Callable[[bytes], Any]
OnMessage = Callable[[Any, Attachment, bytes, str, int], None]
"""``on_message(msg, attachment, payload, key, rx_ns)``."""


class RecordSink(Protocol):
    """Where the bridge's ROS 2 traffic is recorded (called on zenoh's threads)."""

    def write(self, direction: str, topic: str, typename: str, key: str, payload: bytes,
              log_time_ns: int, publish_time_ns: int) -> None:
        """Record one sample; may raise :class:`~adapters.errors.RecordingError`."""


class RosPublisher:
    """A publisher as rmw_zenoh's: its key, its token, an attachment on every sample."""

    def __init__(self, node: RosNode, entity: Entity) -> None:
        self.entity = entity
        assert entity.topic is not None and entity.typename is not None
        self.key = topic_key(entity.domain_id, entity.topic, entity.typename)
        self._gid = entity.gid
        self._seq = 0
        self._lock = threading.Lock()
        qos = entity.qos or DEFAULT_QOS
        self._pub = node.session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP,
            reliability=(zenoh.Reliability.RELIABLE if qos.reliability == 1
                         else zenoh.Reliability.BEST_EFFORT))
        self._token = node.session.liveliness().declare_token(entity.key())

    def put(self, payload: bytes, t_ns: int | None = None) -> Attachment:
        """Publish one CDR payload; returns the attachment sent."""
        with self._lock:
            self._seq += 1
            att = Attachment(self._seq, time.time_ns() if t_ns is None else t_ns, self._gid)
            self._pub.put(payload, attachment=encode_attachment(att.seq, att.t_ns, att.gid))
        return att

    def close(self) -> None:
        for o in (self._token, self._pub):
            with contextlib.suppress(zenoh.ZError):
                o.undeclare()


class RosNode:
    """One ROS 2 node on a Zenoh session, as rmw_zenoh makes one (docs/ros2.md).

    Parameters
    ----------
    session : zenoh.Session
    domain_id : int
    namespace, name : str
        The node's namespace (``/``) and name.
    counters : Counter, optional
        Where rejections are counted (``rej_<reason>``).
    """

    def __init__(self, session: zenoh.Session, domain_id: int, namespace: str, name: str,
                 counters: Counter[str] | None = None) -> None:
        self.session = session
        self.domain_id = check_domain(domain_id)
        self.namespace = check_namespace(namespace)
        self.name = name
        self.zid = str(session.info.zid())
        self.counters: Counter[str] = Counter() if counters is None else counters
        self._rlog = RateLimitedLog(log)
        self._next_id = 1
        self._closers: list[Any] = []
        self.entity = Entity(self.domain_id, self.zid, 0, 0, EntityKind.NODE, self.namespace,
                             name)
        self._closers.append(session.liveliness().declare_token(self.entity.key()))

    def _entity(self, kind: EntityKind, topic: str, typename: str, qos: Qos) -> Entity:
        eid, self._next_id = self._next_id, self._next_id + 1
        return Entity(self.domain_id, self.zid, 0, eid, kind, self.namespace, self.name,
                      topic=topic, typename=typename, qos=qos)

    def publisher(self, topic: str, typename: str, qos: Qos = DEFAULT_QOS) -> RosPublisher:
        """Declare a publisher on the fully qualified ``topic``."""
        p = RosPublisher(self, self._entity(EntityKind.PUBLISHER, topic, typename, qos))
        self._closers.append(p)
        return p

    def subscription(self, topic: str, typename: str, decode: Decoder, on_message: OnMessage,
                     qos: Qos = DEFAULT_QOS) -> Entity:
        """Declare a subscription: its token, and a subscriber on ``*/<topic>/*/*`` that
        passes on the samples of this domain, type and hash that carry a valid attachment and
        decode, and counts and logs the rest."""
        entity = self._entity(EntityKind.SUBSCRIPTION, topic, typename, qos)
        rtype = ros_type(typename)
        domain = self.domain_id

        def on_sample(sample: zenoh.Sample) -> None:
            rx_ns = time.time_ns()
            key = str(sample.key_expr)
            try:
                d, _t, dds, h = parse_topic_key(key)
                if d != domain:
                    raise DecodeError("other_domain", f"ROS domain {d}; the bridge is in domain "
                                      f"{domain} (ROS_DOMAIN_ID / --domain-id)")
                if dds != rtype.dds_name:
                    raise DecodeError("wrong_type", f"type {dds}, expected {rtype.dds_name}")
                if h != rtype.hash:
                    raise DecodeError("wrong_hash", f"type hash {h}, expected {rtype.hash} "
                                      f"({typename} as Jazzy, Kilted and Rolling define it)")
                if sample.kind != zenoh.SampleKind.PUT:
                    raise DecodeError("delete", "a DELETE sample")
                att_z = sample.attachment
                att = decode_attachment(None if att_z is None else att_z.to_bytes())
                payload = sample.payload.to_bytes()
                msg = decode(payload)
            except DecodeError as e:
                self.counters[f"rej_{e.reason}"] += 1
                self._rlog.reject(key, e)
                return
            self.counters[f"rx_{topic}"] += 1
            try:
                on_message(msg, att, payload, key, rx_ns)
            except Exception:    # the handler must not kill zenoh's thread
                log.exception("handler of %s failed", topic)

        sub = self.session.declare_subscriber(topic_wildcard(topic), on_sample)
        self._closers.append(sub)
        self._closers.append(self.session.liveliness().declare_token(entity.key()))
        return entity

    def close(self) -> None:
        """Undeclare everything, the node's token last."""
        for o in reversed(self._closers):
            try:
                if isinstance(o, RosPublisher):
                    o.close()
                else:
                    o.undeclare()
            except zenoh.ZError:
                pass
        self._closers.clear()


@dataclass(frozen=True)
class Ros2BridgeOptions:
    """Settings of :class:`Ros2Bridge`.

    Attributes
    ----------
    field_id : str
    robots : tuple of (ugv id, namespace)
    origin : (lat, lon, alt)
        The map frame's origin (WGS84 degrees, ellipsoidal metres).
    domain_id : int
        ROS_DOMAIN_ID.
    node_name, node_namespace : str
        The bridge's ROS node.
    goal_topic, odom_topic, fix_topic : str
        Relative to each robot's namespace (an absolute name is used as it is).
    robot : RobotOptions
    rate_hz : float
        UGV states per second.
    record_dir : str or None
        Folder of the bridge's MCAP file (None: no recording).
    """

    field_id: str
    robots: tuple[tuple[str, str], ...]
    origin: tuple[float, float, float]
    domain_id: int = 0
    node_name: str = "fieldgw_ros2_bridge"
    node_namespace: str = "/"
    goal_topic: str = "goal_pose"
    odom_topic: str = "odom"
    fix_topic: str = "fix"
    robot: RobotOptions = field(default_factory=RobotOptions)
    rate_hz: float = 10.0
    record_dir: str | None = None


class _Robot:
    def __init__(self, ugv: str, ns: str, tr: RobotTranslator) -> None:
        self.ugv, self.ns, self.tr = ugv, ns, tr
        self.goal: RosPublisher | None = None
        self.endpoint: UgvEndpoint | None = None
        self.nodes: set[str] = set()        # liveliness keys of the ROS nodes of its namespace
        self.absent_logged = ""


class Ros2Bridge:
    """Runs the bridge until :meth:`stop` (:meth:`run` on any thread).

    Parameters
    ----------
    fieldgw : zenoh.Session
        The session to the gateway (short lease).
    ros : zenoh.Session
        The session to the robots' Zenoh router (``rmw_zenohd``); may be the same session.
    opts : Ros2BridgeOptions
    on_ready : callable, optional
        Called once every ROS entity is declared.
    record : RecordSink, optional
        Where the ROS 2 traffic goes (the hosting gateway's recording); without it, the
        bridge's own file in ``opts.record_dir``, or nowhere.
    """

    def __init__(self, fieldgw: zenoh.Session, ros: zenoh.Session, opts: Ros2BridgeOptions,
                 on_ready: Callable[[], None] | None = None,
                 record: RecordSink | None = None) -> None:
        self.fg = fieldgw
        self.opts = opts
        self.on_ready = on_ready
        check_id(opts.field_id, "field id")
        self.counters: Counter[str] = Counter()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._frame = LocalFrame(*opts.origin)
        self._warned: set[str] = set()
        self.recorder: Ros2Recorder | None = None        # the bridge's own file
        self.sink: RecordSink | None = record
        if record is None and opts.record_dir is not None:
            self.recorder = self.sink = Ros2Recorder.open(opts.record_dir, {
                "field_id": opts.field_id, "domain_id": str(opts.domain_id),
                "origin": ",".join(repr(v) for v in opts.origin),
                "robots": ",".join(f"{u}={n}" for u, n in opts.robots),
                "node": qualify(opts.node_namespace, opts.node_name)})
        self.node = RosNode(ros, opts.domain_id, opts.node_namespace, opts.node_name,
                            self.counters)
        self.robots: dict[str, _Robot] = {}
        try:
            for ugv, ns in opts.robots:
                check_id(ugv, "UGV id")
                r = _Robot(ugv, check_namespace(ns), RobotTranslator(ugv, self._frame,
                                                                     opts.robot))
                self.robots[ugv] = r
                self._declare(r)
            self._graph = ros.liveliness().declare_subscriber("@ros2_lv/**", self._on_token,
                                                              history=True)
        except zenoh.ZError as e:
            self.node.close()
            raise TransportError(f"zenoh: cannot declare the ROS 2 entities: {e}") from None

    # -- ROS side ----------------------------------------------------------------------------

    def _topic(self, r: _Robot, name: str) -> str:
        return qualify(r.ns, name)

    def _declare(self, r: _Robot) -> None:
        goal_topic = self._topic(r, self.opts.goal_topic)
        r.goal = self.node.publisher(goal_topic, POSE_STAMPED, DEFAULT_QOS)
        odom_topic = self._topic(r, self.opts.odom_topic)
        fix_topic = self._topic(r, self.opts.fix_topic)

        def on_odom(msg: Any, att: Attachment, payload: bytes, key: str, rx_ns: int) -> None:
            with self._lock:
                r.tr.on_odom(msg, rx_ns)
            self._record("in", odom_topic, ODOMETRY, key, payload, rx_ns, att.t_ns)

        def on_fix(msg: Any, att: Attachment, payload: bytes, key: str, rx_ns: int) -> None:
            with self._lock:
                r.tr.on_fix(msg, rx_ns)
            self._record("in", fix_topic, NAVSATFIX, key, payload, rx_ns, att.t_ns)

        self.node.subscription(odom_topic, ODOMETRY, decode_odom, on_odom, DEFAULT_QOS)
        self.node.subscription(fix_topic, NAVSATFIX, decode_fix, on_fix, SENSOR_QOS)

    def _record(self, direction: str, topic: str, typename: str, key: str, payload: bytes,
                log_ns: int, pub_ns: int) -> None:
        sink = self.sink
        if sink is None:
            return
        try:
            sink.write(direction, topic, typename, key, payload, log_ns, pub_ns)
        except RecordingError as e:
            log.error("ROS 2 recording stopped: %s", e)
            self.sink = None

    def _warn_once(self, what: str, text: str, *args: object) -> None:
        if what not in self._warned:
            self._warned.add(what)
            log.warning(text, *args)

    def _robot_of(self, ns: str) -> _Robot | None:
        for r in self.robots.values():
            if ns == r.ns or ns.startswith(r.ns + "/"):
                return r
        return None

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            e = parse_entity(key)
        except DecodeError as err:
            self.counters["rej_bad_token"] += 1
            self._warn_once(f"token:{key}", "ROS graph: %s", err)
            return
        if e.zid == self.node.zid:
            return
        r = self._robot_of(e.namespace)
        if r is None:
            return
        if e.domain_id != self.opts.domain_id:
            self.counters["graph_other_domain"] += 1
            self._warn_once(f"domain:{e.domain_id}:{r.ns}",
                            "ROS graph: robot %s (UGV %s) has node %s in ROS domain %d; the "
                            "bridge is in domain %d (ROS_DOMAIN_ID / --domain-id): ignored",
                            r.ns, r.ugv, e.node, e.domain_id, self.opts.domain_id)
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        if e.kind is EntityKind.PUBLISHER and alive and e.topic is not None:
            for topic, typename in ((self._topic(r, self.opts.odom_topic), ODOMETRY),
                                    (self._topic(r, self.opts.fix_topic), NAVSATFIX)):
                want = ros_type(typename)
                if e.topic == topic and (e.type_hash != want.hash or e.typename != want.dds_name):
                    self.counters["graph_wrong_type"] += 1
                    self._warn_once(f"type:{key}", "ROS graph: %s publishes %s as %s %s; the "
                                    "bridge expects %s %s: its samples will be rejected",
                                    e.node, topic, e.typename, e.type_hash, want.dds_name,
                                    want.hash)
        if e.kind is not EntityKind.NODE:
            return
        with self._lock:
            if alive:
                r.nodes.add(key)
            else:
                r.nodes.discard(key)
            r.tr.set_present(bool(r.nodes), time.time_ns())
        self.counters["graph_node_up" if alive else "graph_node_down"] += 1
        log.info("ROS graph: node %s%s%s %s", e.namespace.rstrip("/"), "/", e.node,
                 "appeared" if alive else "left")

    def publish_goal(self, r: _Robot, goal: Goal) -> None:
        """Send a goal to a robot (and record it)."""
        assert r.goal is not None
        payload = encode_goal(goal)
        att = r.goal.put(payload)
        self.counters["tx_goal"] += 1
        self._record("out", self._topic(r, self.opts.goal_topic), POSE_STAMPED, r.goal.key,
                     payload, att.t_ns, att.t_ns)

    # -- fieldgw side --------------------------------------------------------------------------

    def _on_waypoint(self, r: _Robot, wp: Waypoint) -> None:
        with self._lock:
            goal = r.tr.on_waypoint(wp, time.time_ns())
            if goal is not None:
                self.publish_goal(r, goal)

    def _on_gateway(self, r: _Robot, alive: bool) -> None:
        if alive:
            return
        with self._lock:
            goal = r.tr.hold(time.time_ns())
            if goal is not None:
                self.publish_goal(r, goal)
        self.counters["gateway_lost_hold"] += 1
        log.warning("gateway gone: robot %s holds where it is until the next waypoint", r.ns)

    def _join(self, r: _Robot) -> None:
        r.endpoint = UgvEndpoint(self.fg, self.opts.field_id, r.ugv,
                                 lambda wp: self._on_waypoint(r, wp),
                                 on_gateway=lambda alive: self._on_gateway(r, alive))
        r.absent_logged = ""
        self.counters["joined"] += 1
        log.info("robot %s is UGV %s: joined", r.ns, r.ugv)

    def _leave(self, r: _Robot, why: str) -> None:
        assert r.endpoint is not None
        r.endpoint.close()
        r.endpoint = None
        r.tr.forget_target()
        self.counters["lost"] += 1
        log.warning("robot %s (UGV %s) lost: %s; its UGV token dropped", r.ns, r.ugv, why)

    def step(self, now_ns: int) -> None:
        """Presence and state of every robot (the main loop's tick)."""
        for r in self.robots.values():
            with self._lock:
                present = r.tr.present(now_ns)
                if present and r.endpoint is None:
                    self._join(r)
                elif not present:
                    why = r.tr.why_absent(now_ns)
                    if r.endpoint is not None:
                        self._leave(r, why)
                    elif why != r.absent_logged:
                        r.absent_logged = why
                        log.info("robot %s (UGV %s) not there yet: %s", r.ns, r.ugv, why)
                    continue
                st = r.tr.state(now_ns)
                ep = r.endpoint
            if st is not None and ep is not None:
                try:
                    ep.publish_state(st)
                except TransportError as e:
                    log.warning("state of %s not sent: %s", r.ugv, e)

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> None:
        """Tick at ``rate_hz`` until :meth:`stop`; undeclares everything at the end."""
        if self.on_ready is not None:
            self.on_ready()
        period = 1.0 / self.opts.rate_hz
        nxt = time.monotonic()
        try:
            while not self._stop.is_set():
                self.step(time.time_ns())
                nxt += period
                delay = nxt - time.monotonic()
                if delay < -period:
                    nxt, delay = time.monotonic(), 0.0
                self._stop.wait(max(0.0, delay))
        finally:
            self.close()

    def close(self) -> None:
        """Drop every UGV token and ROS entity; finish the recording."""
        with self._lock:
            for r in self.robots.values():
                if r.endpoint is not None:
                    r.endpoint.close()
                    r.endpoint = None
        with contextlib.suppress(zenoh.ZError, AttributeError):
            self._graph.undeclare()
        self.node.close()
        if self.recorder is not None:
            self.recorder.close()
            log.info("ROS 2 traffic recorded to %s: %s", self.recorder.path,
                     dict(self.recorder.counts))
        rej = {k: v for k, v in self.counters.items() if k.startswith("rej_")}
        log.info("ROS 2 bridge counters: %s; rejected: %s", dict(self.counters), rej or "none")
