"""ROS 2 on the wire of rmw_zenoh, sans I/O: type hashes, key expressions, liveliness tokens,
QoS strings, entity GIDs, the per-sample attachment and CDR (docs/ros2.md).

A ROS 2 node on rmw_zenoh is a Zenoh peer. What it puts on Zenoh, as read from rmw_zenoh's
own source (ros2/rmw_zenoh, ``rmw_zenoh_cpp/src/detail/``, cited with commits in docs/ros2.md):

- **data key** ``<domain_id>/<topic without its leading and trailing slash>/<DDS type
  name>/<RIHS01 type hash>`` (``TopicInfo`` in liveliness_utils.cpp), e.g.
  ``0/ugv1/goal_pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_10f3...``;
- **payload** CDR little-endian with its 4-byte encapsulation header (``00 01 00 00``);
- **attachment** of every sample (attachment_helpers.cpp, zenoh-cpp ``ext::Serializer``):
  sequence number int64 LE, source timestamp int64 LE (ns since the epoch), then the
  publisher GID as a serialized ``std::array<uint8_t, 16>``: its length as one LEB128 byte
  (``0x10``) and the 16 bytes. 33 bytes in all. A subscription drops a sample without one;
- **liveliness tokens** ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/
  <namespace>/<node name>[/<topic>/<type>/<hash>/<qos>]`` with ``/`` in names replaced by
  ``%`` (``Entity`` in liveliness_utils.cpp), kinds ``NN`` node, ``MP`` publisher, ``MS``
  subscription; the QoS as ``qos_to_keyexpr`` writes it (only what differs from rmw_zenoh's
  defaults);
- **GID** of an entity: XXH3-128 of its liveliness key expression, low 64 bits then high 64
  bits, each little-endian.

Type hashes are computed from the message definitions by the rosidl algorithm (REP 2016:
sha256 over the canonical JSON type description), here by rosbags' typestore
(``Typestore.hash_rihs01``); CDR is rosbags' too. Decoders raise
:class:`~adapters.errors.DecodeError` with a counter ``reason``.

Examples
--------
>>> topic_key(0, "/ugv1/goal_pose", POSE_STAMPED).rsplit("/", 1)[0]
'0/ugv1/goal_pose/geometry_msgs::msg::dds_::PoseStamped_'
>>> dds_type_name("nav_msgs/msg/Odometry")
'nav_msgs::msg::dds_::Odometry_'
>>> qos_to_keyexpr(Qos(depth=10))
'::,10:,:,:,,'
>>> a = decode_attachment(encode_attachment(3, 10**18, bytes(16)))
>>> a.seq, a.t_ns, len(encode_attachment(3, 10**18, bytes(16)))
(3, 1000000000000000000, 33)
"""

from __future__ import annotations

import enum
import functools
import math
import re
import struct
from dataclasses import dataclass
from typing import Any

import xxhash
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from adapters.errors import DecodeError, EncodeError

__all__ = [
    "TYPESTORE", "POSE_STAMPED", "ODOMETRY", "NAVSATFIX", "RosType", "ros_type",
    "dds_type_name", "type_hash", "message_definition", "check_domain", "check_namespace",
    "qualify", "mangle", "demangle", "topic_key", "topic_wildcard", "parse_topic_key",
    "Qos", "DEFAULT_QOS", "SENSOR_QOS", "qos_to_keyexpr", "keyexpr_to_qos", "EntityKind",
    "Entity", "parse_entity", "ADMIN_SPACE", "graph_wildcard", "entity_gid", "Attachment",
    "encode_attachment", "decode_attachment", "ATTACHMENT_SIZE", "encode_cdr", "decode_cdr",
    "Goal", "Odom", "Fix", "encode_goal", "decode_goal", "encode_odom", "decode_odom",
    "encode_fix", "decode_fix", "yaw_to_quaternion", "quaternion_to_yaw", "MAX_SAMPLE_BYTES",
]

#: The message definitions: Jazzy's. Those of the types used here are the same in Kilted and
#: Rolling (their hashes are equal; tests/test_ros2_wire.py checks).
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
#: Larger samples are rejected unread (an Odometry is 720 bytes, a NavSatFix about 130).
MAX_SAMPLE_BYTES = 64 * 1024
ADMIN_SPACE = "@ros2_lv"
ATTACHMENT_SIZE = 33
_GID_SIZE = 16
_MAX_DOMAIN = 232          # the largest ROS_DOMAIN_ID ROS 2 documents


# --------------------------------------------------------------------------------------------
# Types


@dataclass(frozen=True)
class RosType:
    """A ROS 2 message type as rmw_zenoh names it.

    Attributes
    ----------
    name : str
        ``pkg/msg/Type``.
    dds_name : str
        ``pkg::msg::dds_::Type_`` (the key's and the token's type chunk).
    hash : str
        ``RIHS01_<64 hex>``.
    """

    name: str
    dds_name: str
    hash: str


def dds_type_name(name: str) -> str:
    """``pkg/msg/Type`` -> ``pkg::msg::dds_::Type_`` (rosidl_typesupport_fastrtps's name)."""
    parts = name.split("/")
    if len(parts) != 3 or not all(parts):
        raise EncodeError(f"{name!r} is not a pkg/msg/Type name")
    pkg, kind, typ = parts
    return f"{pkg}::{kind}::dds_::{typ}_"


def type_hash(name: str) -> str:
    """The RIHS01 hash of a message type, computed from its definition (rosbags, REP 2016)."""
    return str(TYPESTORE.hash_rihs01(name))


@functools.cache
def ros_type(name: str) -> RosType:
    """The :class:`RosType` of ``pkg/msg/Type`` (computed once)."""
    return RosType(name, dds_type_name(name), type_hash(name))


@functools.cache
def message_definition(name: str) -> str:
    """The ``ros2msg`` text of a type with its dependencies (an MCAP schema's data)."""
    return str(TYPESTORE.generate_msgdef(name, ros_version=2)[0])


# --------------------------------------------------------------------------------------------
# Names and keys

_NAME_RE = re.compile(r"^/?([A-Za-z_][A-Za-z0-9_]*)(/[A-Za-z_][A-Za-z0-9_]*)*/?$")


def check_domain(domain_id: int) -> int:
    """A ROS_DOMAIN_ID (0..232), else EncodeError."""
    if not isinstance(domain_id, int) or not 0 <= domain_id <= _MAX_DOMAIN:
        raise EncodeError(f"ROS domain id must be 0..{_MAX_DOMAIN}, not {domain_id!r}")
    return domain_id


def check_namespace(ns: str) -> str:
    """A ROS namespace or topic name, made absolute (``ugv1`` -> ``/ugv1``; ``/`` stays).

    Only ROS name characters (letters, digits, ``_``, tokens not starting with a digit), so a
    name can never widen a key (no ``*``, ``$``, ``%``).
    """
    if ns in ("", "/"):
        return "/"
    if not _NAME_RE.match(ns):
        raise EncodeError(f"{ns!r} is not a valid ROS name (tokens of letters, digits and _, "
                          "not starting with a digit, separated by /)")
    return "/" + ns.strip("/")


def qualify(namespace: str, topic: str) -> str:
    """The fully qualified topic: a relative ``topic`` joined to ``namespace``.

    >>> qualify("/ugv1", "goal_pose"), qualify("/ugv1", "/fix"), qualify("/", "odom")
    ('/ugv1/goal_pose', '/fix', '/odom')
    """
    ns = check_namespace(namespace)
    if topic.startswith("/"):
        return check_namespace(topic)
    t = check_namespace(topic)
    return t if ns == "/" else ns + t


def mangle(name: str) -> str:
    """``/`` -> ``%`` (liveliness_utils.cpp ``mangle_name``)."""
    return name.replace("/", "%")


def demangle(name: str) -> str:
    """``%`` -> ``/``."""
    return name.replace("%", "/")


def topic_key(domain_id: int, topic: str, typename: str) -> str:
    """The data key of a topic: ``<domain>/<topic>/<DDS type>/<RIHS01 hash>``."""
    t = ros_type(typename)
    return f"{check_domain(domain_id)}/{check_namespace(topic).strip('/')}/{t.dds_name}/{t.hash}"


def topic_wildcard(topic: str) -> str:
    """``*/<topic>/*/*``: the topic in every domain with every type and hash (to tell a wrong
    domain or type from silence)."""
    return f"*/{check_namespace(topic).strip('/')}/*/*"


def parse_topic_key(key: str) -> tuple[int, str, str, str]:
    """Split a data key into ``(domain, /topic, dds type, hash)``; DecodeError ``bad_key``."""
    parts = str(key).split("/")
    if len(parts) < 4 or not parts[0].isdigit():
        raise DecodeError("bad_key", f"{key!r} is not <domain>/<topic>/<type>/<hash>")
    return int(parts[0]), "/" + "/".join(parts[1:-2]), parts[-2], parts[-1]


# --------------------------------------------------------------------------------------------
# QoS (rmw enum values; rmw_zenoh's defaults from qos.cpp)

_INF_S, _INF_NS = 9223372036, 854775807     # RMW_DURATION_INFINITE


@dataclass(frozen=True)
class Qos:
    """A QoS profile in rmw's numbers (reliability 1 reliable / 2 best effort; durability
    1 transient local / 2 volatile; history 1 keep last / 2 keep all; liveliness 1 automatic;
    durations as (sec, nsec), infinite by default)."""

    reliability: int = 1
    durability: int = 2
    history: int = 1
    depth: int = 10
    deadline: tuple[int, int] = (_INF_S, _INF_NS)
    lifespan: tuple[int, int] = (_INF_S, _INF_NS)
    liveliness: int = 1
    lease: tuple[int, int] = (_INF_S, _INF_NS)


_RMW_ZENOH_DEFAULT = Qos(depth=42)
DEFAULT_QOS = Qos()
"""rclcpp's default (``QoS(10)``: reliable, volatile, keep last 10): goal_pose, odom."""
SENSOR_QOS = Qos(reliability=2, depth=5)
"""rclcpp's ``SensorDataQoS`` (best effort, keep last 5): fix."""


def qos_to_keyexpr(q: Qos) -> str:
    """The QoS chunk of a token, as ``qos_to_keyexpr`` (liveliness_utils.cpp) writes it."""
    d = _RMW_ZENOH_DEFAULT

    def f(v: int, dv: int) -> str:
        return "" if v == dv else str(v)

    return (f"{f(q.reliability, d.reliability)}:{f(q.durability, d.durability)}:"
            f"{f(q.history, d.history)},{f(q.depth, d.depth)}:"
            f"{f(q.deadline[0], d.deadline[0])},{f(q.deadline[1], d.deadline[1])}:"
            f"{f(q.lifespan[0], d.lifespan[0])},{f(q.lifespan[1], d.lifespan[1])}:"
            f"{f(q.liveliness, d.liveliness)},{f(q.lease[0], d.lease[0])},"
            f"{f(q.lease[1], d.lease[1])}")


def keyexpr_to_qos(text: str) -> Qos:
    """The inverse of :func:`qos_to_keyexpr`; DecodeError ``bad_token``."""
    d = _RMW_ZENOH_DEFAULT
    parts = text.split(":")
    try:
        hist, dl, ls, lv = (p.split(",") for p in parts[2:6])
        if len(parts) != 6 or len(hist) != 2 or len(dl) != 2 or len(ls) != 2 or len(lv) != 3:
            raise ValueError

        def n(s: str, dv: int) -> int:
            return dv if s == "" else int(s)

        return Qos(n(parts[0], d.reliability), n(parts[1], d.durability), n(hist[0], d.history),
                   n(hist[1], d.depth), (n(dl[0], d.deadline[0]), n(dl[1], d.deadline[1])),
                   (n(ls[0], d.lifespan[0]), n(ls[1], d.lifespan[1])), n(lv[0], d.liveliness),
                   (n(lv[1], d.lease[0]), n(lv[2], d.lease[1])))
    except ValueError:
        raise DecodeError("bad_token", f"{text!r} is not an rmw_zenoh QoS string") from None


# --------------------------------------------------------------------------------------------
# Liveliness tokens (the ROS graph)


class EntityKind(enum.Enum):
    """The ``<kind>`` chunk of a token."""

    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


@dataclass(frozen=True)
class Entity:
    """A node, publisher or subscription of the ROS graph: one liveliness token.

    Attributes
    ----------
    domain_id : int
    zid : str
        The Zenoh session id (``str(session.info.zid())``).
    node_id, entity_id : int
        Ids within the session (a node's entity id is its node id).
    kind : EntityKind
    namespace, node : str
        The node's namespace (``/`` when none) and name.
    enclave : str
        The SROS enclave (``/`` when none).
    topic : str or None
        The fully qualified topic of a publisher or subscription.
    typename : str or None
        ``pkg/msg/Type`` (for tokens we declare) or the DDS name (tokens parsed).
    type_hash : str or None
    qos : Qos or None
    """

    domain_id: int
    zid: str
    node_id: int
    entity_id: int
    kind: EntityKind
    namespace: str
    node: str
    enclave: str = "/"
    topic: str | None = None
    typename: str | None = None
    type_hash: str | None = None
    qos: Qos | None = None

    @property
    def dds_type(self) -> str | None:
        """The type chunk of the token (a ``pkg/msg/Type`` given is turned into its DDS name)."""
        if self.typename is None:
            return None
        return dds_type_name(self.typename) if "/" in self.typename else self.typename

    def key(self) -> str:
        """The liveliness key expression (Entity's constructor in liveliness_utils.cpp)."""
        parts = [ADMIN_SPACE, str(check_domain(self.domain_id)), self.zid, str(self.node_id),
                 str(self.entity_id), self.kind.value, mangle(self.enclave),
                 mangle(self.namespace), mangle(self.node)]
        if self.kind is not EntityKind.NODE:
            if self.topic is None or self.dds_type is None or self.qos is None:
                raise EncodeError(f"a {self.kind.name.lower()} token needs topic, type and qos")
            th = self.type_hash or ros_type(str(self.typename)).hash
            parts += [mangle(self.topic), str(self.dds_type), th, qos_to_keyexpr(self.qos)]
        return "/".join(parts)

    @property
    def gid(self) -> bytes:
        """The entity's 16-byte GID (:func:`entity_gid` of its key)."""
        return entity_gid(self.key())


def graph_wildcard(domain_id: int | None = None) -> str:
    """``@ros2_lv/<domain>/**`` (rmw_zenoh's graph subscription), or every domain's."""
    return f"{ADMIN_SPACE}/{'*' if domain_id is None else check_domain(domain_id)}/**"


def parse_entity(key: str) -> Entity:
    """A token's key expression as an :class:`Entity`; DecodeError ``bad_token``."""
    parts = str(key).split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or any(p == "" for p in parts):
        raise DecodeError("bad_token", f"{key!r} is not an rmw_zenoh liveliness token")
    try:
        kind = EntityKind(parts[5])
        domain, nid, eid = int(parts[1]), int(parts[3]), int(parts[4])
    except ValueError:
        raise DecodeError("bad_token", f"{key!r}: bad domain, ids or kind") from None
    e = Entity(domain, parts[2], nid, eid, kind, demangle(parts[7]), demangle(parts[8]),
               demangle(parts[6]))
    if kind is EntityKind.NODE:
        return e
    if len(parts) != 13:
        raise DecodeError("bad_token", f"{key!r}: a {kind.name.lower()} token has 13 chunks")
    return Entity(domain, e.zid, nid, eid, kind, e.namespace, e.node, e.enclave,
                  demangle(parts[9]), parts[10], parts[11], keyexpr_to_qos(parts[12]))


def entity_gid(liveliness_key: str) -> bytes:
    """XXH3-128 of the token's key: low 64 bits then high 64 bits, little-endian (as
    liveliness_utils.cpp copies ``simplified_XXH3_128bits``' halves into the GID)."""
    return int(xxhash.xxh3_128_intdigest(liveliness_key.encode())).to_bytes(16, "little")


# --------------------------------------------------------------------------------------------
# Attachment

_ATT = struct.Struct("<qqB16s")


@dataclass(frozen=True)
class Attachment:
    """The per-sample attachment: publisher's sequence number (from 1), source time, GID."""

    seq: int
    t_ns: int
    gid: bytes


def encode_attachment(seq: int, t_ns: int, gid: bytes) -> bytes:
    """The 33 attachment bytes (``AttachmentData::serialize_to_zbytes``)."""
    if len(gid) != _GID_SIZE:
        raise EncodeError(f"a GID has {_GID_SIZE} bytes, not {len(gid)}")
    return _ATT.pack(seq, t_ns, _GID_SIZE, gid)


def decode_attachment(data: bytes | None) -> Attachment:
    """Parse an attachment; DecodeError ``no_attachment`` or ``bad_attachment``."""
    if data is None or len(data) == 0:
        raise DecodeError("no_attachment", "the sample has no attachment (rmw_zenoh drops it)")
    if len(data) != ATTACHMENT_SIZE:
        raise DecodeError("bad_attachment", f"{len(data)} bytes, not {ATTACHMENT_SIZE}")
    seq, t_ns, n, gid = _ATT.unpack(bytes(data))
    if n != _GID_SIZE:
        raise DecodeError("bad_attachment", f"GID length {n}, not {_GID_SIZE}")
    return Attachment(seq, t_ns, gid)


# --------------------------------------------------------------------------------------------
# CDR


def encode_cdr(msg: Any, typename: str) -> bytes:
    """CDR little-endian bytes (with the encapsulation header) of a rosbags message."""
    try:
        return bytes(TYPESTORE.serialize_cdr(msg, typename))
    except (SerdeError, struct.error, TypeError, AttributeError, ValueError) as e:
        raise EncodeError(f"cannot serialize {typename}: {e}") from None


def decode_cdr(data: bytes, typename: str) -> Any:
    """A rosbags message from CDR bytes; DecodeError ``too_large`` or ``bad_cdr``."""
    if len(data) > MAX_SAMPLE_BYTES:
        raise DecodeError("too_large", f"{len(data)} bytes > {MAX_SAMPLE_BYTES}")
    if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise DecodeError("bad_cdr", f"no CDR encapsulation header ({bytes(data[:4]).hex()})")
    try:
        return TYPESTORE.deserialize_cdr(data, typename)
    except (SerdeError, struct.error, UnicodeDecodeError, ValueError, IndexError) as e:
        raise DecodeError("bad_cdr", f"not a {typename}: {e}") from None


_T = TYPESTORE.types
_Time, _Header = _T["builtin_interfaces/msg/Time"], _T["std_msgs/msg/Header"]
_Point, _Quat, _Pose = (_T["geometry_msgs/msg/Point"], _T["geometry_msgs/msg/Quaternion"],
                        _T["geometry_msgs/msg/Pose"])
_Vec3, _Twist = _T["geometry_msgs/msg/Vector3"], _T["geometry_msgs/msg/Twist"]
_PoseCov, _TwistCov = (_T["geometry_msgs/msg/PoseWithCovariance"],
                       _T["geometry_msgs/msg/TwistWithCovariance"])
_PoseStamped, _Odometry = _T[POSE_STAMPED], _T[ODOMETRY]
_NavSatFix, _NavSatStatus = _T[NAVSATFIX], _T["sensor_msgs/msg/NavSatStatus"]


def yaw_to_quaternion(yaw_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation about z."""
    return 0.0, 0.0, math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0)


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """The yaw (rotation about z, ENU: 0 east, counter-clockwise) of a quaternion."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _stamp(t_ns: int) -> Any:
    return _Time(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def _stamp_ns(h: Any) -> int:
    return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)


def _finite(what: str, *vals: float) -> None:
    if not all(math.isfinite(v) for v in vals):
        raise DecodeError("nan", f"{what} has NaN or infinite numbers: {vals}")


@dataclass(frozen=True)
class Goal:
    """A Nav2 goal (PoseStamped) in a frame: position (m) and yaw (rad, ENU)."""

    frame_id: str
    x_m: float
    y_m: float
    yaw_rad: float
    stamp_ns: int
    z_m: float = 0.0


@dataclass(frozen=True)
class Odom:
    """What the bridge uses of a nav_msgs/Odometry: pose in ``frame_id``, twist in
    ``child_frame_id``."""

    frame_id: str
    child_frame_id: str
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    vx_mps: float
    vy_mps: float
    wz_rps: float
    stamp_ns: int


@dataclass(frozen=True)
class Fix:
    """What the bridge uses of a sensor_msgs/NavSatFix (status -1: no fix)."""

    frame_id: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    status: int
    stamp_ns: int


def encode_goal(g: Goal) -> bytes:
    """A geometry_msgs/PoseStamped in CDR."""
    for v in (g.x_m, g.y_m, g.z_m, g.yaw_rad):
        if not math.isfinite(v):
            raise EncodeError(f"goal pose has a non-finite number: {g}")
    qx, qy, qz, qw = yaw_to_quaternion(g.yaw_rad)
    msg = _PoseStamped(header=_Header(stamp=_stamp(g.stamp_ns), frame_id=g.frame_id),
                       pose=_Pose(position=_Point(x=g.x_m, y=g.y_m, z=g.z_m),
                                  orientation=_Quat(x=qx, y=qy, z=qz, w=qw)))
    return encode_cdr(msg, POSE_STAMPED)


def decode_goal(data: bytes) -> Goal:
    """A PoseStamped from CDR; DecodeError ``bad_cdr``, ``nan``."""
    m = decode_cdr(data, POSE_STAMPED)
    p, q = m.pose.position, m.pose.orientation
    _finite("goal pose", p.x, p.y, p.z, q.x, q.y, q.z, q.w)
    return Goal(str(m.header.frame_id), float(p.x), float(p.y),
                quaternion_to_yaw(q.x, q.y, q.z, q.w), _stamp_ns(m.header), float(p.z))


def encode_odom(o: Odom, pose_cov: float = 0.01, twist_cov: float = 0.01) -> bytes:
    """A nav_msgs/Odometry in CDR (diagonal covariances)."""
    import numpy as np

    qx, qy, qz, qw = yaw_to_quaternion(o.yaw_rad)
    cov_p = np.zeros(36)
    cov_p[::7] = pose_cov
    cov_t = np.zeros(36)
    cov_t[::7] = twist_cov
    msg = _Odometry(header=_Header(stamp=_stamp(o.stamp_ns), frame_id=o.frame_id),
                    child_frame_id=o.child_frame_id,
                    pose=_PoseCov(pose=_Pose(position=_Point(x=o.x_m, y=o.y_m, z=o.z_m),
                                             orientation=_Quat(x=qx, y=qy, z=qz, w=qw)),
                                  covariance=cov_p),
                    twist=_TwistCov(twist=_Twist(linear=_Vec3(x=o.vx_mps, y=o.vy_mps, z=0.0),
                                                 angular=_Vec3(x=0.0, y=0.0, z=o.wz_rps)),
                                    covariance=cov_t))
    return encode_cdr(msg, ODOMETRY)


def decode_odom(data: bytes) -> Odom:
    """An Odometry from CDR; DecodeError ``bad_cdr``, ``nan``, ``out_of_range`` (a
    quaternion far from unit length)."""
    m = decode_cdr(data, ODOMETRY)
    p, q = m.pose.pose.position, m.pose.pose.orientation
    v, w = m.twist.twist.linear, m.twist.twist.angular
    _finite("odometry", p.x, p.y, p.z, q.x, q.y, q.z, q.w, v.x, v.y, w.z)
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if not 0.5 < norm < 1.5:
        raise DecodeError("out_of_range", f"odometry orientation is not a rotation (|q| = "
                                          f"{norm:.3g})")
    if max(abs(p.x), abs(p.y), abs(p.z)) > 1e7:
        raise DecodeError("out_of_range", f"odometry position {p.x}, {p.y}, {p.z} m")
    return Odom(str(m.header.frame_id), str(m.child_frame_id), float(p.x), float(p.y),
                float(p.z), quaternion_to_yaw(q.x, q.y, q.z, q.w), float(v.x), float(v.y),
                float(w.z), _stamp_ns(m.header))


def encode_fix(f: Fix) -> bytes:
    """A sensor_msgs/NavSatFix in CDR (service GPS, covariance unknown)."""
    import numpy as np

    msg = _NavSatFix(header=_Header(stamp=_stamp(f.stamp_ns), frame_id=f.frame_id),
                     status=_NavSatStatus(status=f.status, service=1),
                     latitude=f.lat_deg, longitude=f.lon_deg, altitude=f.alt_m,
                     position_covariance=np.zeros(9), position_covariance_type=0)
    return encode_cdr(msg, NAVSATFIX)


def decode_fix(data: bytes) -> Fix:
    """A NavSatFix from CDR; DecodeError ``bad_cdr``, ``nan``, ``out_of_range``."""
    m = decode_cdr(data, NAVSATFIX)
    status = int(m.status.status)
    if status >= 0:      # a fix: its numbers must be real (no fix may carry NaN, REP 145)
        _finite("fix", m.latitude, m.longitude)
        if not (-90 <= m.latitude <= 90 and -180 <= m.longitude <= 180):
            raise DecodeError("out_of_range", f"fix {m.latitude}, {m.longitude}")
    alt = float(m.altitude) if math.isfinite(m.altitude) else math.nan
    return Fix(str(m.header.frame_id), float(m.latitude), float(m.longitude), alt, status,
               _stamp_ns(m.header))
