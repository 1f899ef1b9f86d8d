"""The rmw_zenoh wire format (adapters/ros2_wire.py) against what rmw_zenoh and ROS 2 publish,
the robot translator on fake time (adapters/ros2_nav.py) and the ROS 2 recording."""

from __future__ import annotations

import contextlib
import math

import pytest
import zenoh.ext as ze
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from adapters.errors import DecodeError, EncodeError
from adapters.ros2_nav import RobotOptions, RobotTranslator
from adapters.ros2_wire import (
    NAVSATFIX,
    ODOMETRY,
    POSE_STAMPED,
    SENSOR_QOS,
    Entity,
    EntityKind,
    Fix,
    Goal,
    Odom,
    Qos,
    decode_attachment,
    decode_fix,
    decode_goal,
    decode_odom,
    encode_attachment,
    encode_fix,
    encode_goal,
    encode_odom,
    entity_gid,
    keyexpr_to_qos,
    parse_entity,
    parse_topic_key,
    qos_to_keyexpr,
    qualify,
    ros_type,
    topic_key,
    type_hash,
)
from adapters.zenoh_payloads import Waypoint
from planner.geo import LocalFrame

# Published RIHS01 values. std_msgs/String: rmw_zenoh's docs/design.md (its key examples);
# the others as `ros2 topic info -v` prints them on Jazzy and as other rmw_zenoh clients
# (zenoh-plugin-ros2dds users, ros-z, rclrs message crates) carry them.
PUBLISHED = {
    "std_msgs/msg/String":
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    POSE_STAMPED: "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    ODOMETRY: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    NAVSATFIX: "RIHS01_62223ab3fe210a15976021da7afddc9e200dc9ec75231c1b6a557fc598a65404",
    "geometry_msgs/msg/Twist":
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
}
STRING_HASH = PUBLISHED["std_msgs/msg/String"]


@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_type_hashes_are_computed_and_match_the_published_values(name: str) -> None:
    assert type_hash(name) == PUBLISHED[name]
    # the same definitions in Jazzy, Kilted and the newest store rosbags knows
    for store in (Stores.ROS2_JAZZY, Stores.ROS2_KILTED, Stores.LATEST):
        assert get_typestore(store).hash_rihs01(name) == PUBLISHED[name]


def test_data_keys_as_rmw_zenoh_design_examples() -> None:
    """docs/design.md of rmw_zenoh, "Topic and Service name mapping"."""
    assert topic_key(0, "/chatter", "std_msgs/msg/String") == \
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert topic_key(0, "/robot1/chatter", "std_msgs/msg/String") == \
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert topic_key(7, qualify("/ugv1", "goal_pose"), POSE_STAMPED) == \
        f"7/ugv1/goal_pose/geometry_msgs::msg::dds_::PoseStamped_/{PUBLISHED[POSE_STAMPED]}"
    assert parse_topic_key(topic_key(3, "/a/b/odom", ODOMETRY)) == \
        (3, "/a/b/odom", "nav_msgs::msg::dds_::Odometry_", PUBLISHED[ODOMETRY])
    for bad in ("chatter", "x/a/T/H", "0/T"):
        with pytest.raises(DecodeError):
            parse_topic_key(bad)
    for bad_name in ("/a*", "/$x", "/1abc", "/a%b", "a//b"):
        with pytest.raises(EncodeError):
            topic_key(0, bad_name, ODOMETRY)
    with pytest.raises(EncodeError):
        topic_key(233, "/odom", ODOMETRY)


# The liveliness examples of rmw_zenoh's docs/design.md ("Graph Cache").
DESIGN_TOKENS = [
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener",
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,",
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,",
]


@pytest.mark.parametrize("key", DESIGN_TOKENS)
def test_liveliness_tokens_parse_and_rebuild_exactly(key: str) -> None:
    e = parse_entity(key)
    assert e.key() == key
    assert e.domain_id == 2 and e.namespace == "/" and e.enclave == "/"


def test_tokens_we_declare_match_the_design_examples() -> None:
    sub = Entity(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, EntityKind.SUBSCRIPTION, "/",
                 "listener", topic="/chatter", typename="std_msgs/msg/String", qos=Qos(depth=10))
    assert sub.key() == DESIGN_TOKENS[1]
    node = Entity(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 0, EntityKind.NODE, "/", "listener")
    assert node.key() == DESIGN_TOKENS[0]
    ns = Entity(0, "z", 0, 3, EntityKind.PUBLISHER, "/ugv1", "bt", topic="/ugv1/odom",
                typename=ODOMETRY, qos=Qos())
    assert "/MP/%/%ugv1/bt/%ugv1%odom/nav_msgs::msg::dds_::Odometry_/" in ns.key()
    assert parse_entity(ns.key()).namespace == "/ugv1"
    with pytest.raises(DecodeError):
        parse_entity("@ros2_lv/0/z/0/1/MP/%/%/n")       # a publisher without its topic


def test_qos_strings() -> None:
    assert qos_to_keyexpr(SENSOR_QOS) == "2::,5:,:,:,,"
    assert qos_to_keyexpr(Qos(depth=42)) == "::,:,:,:,,"        # rmw_zenoh's own default
    assert qos_to_keyexpr(Qos(durability=1, depth=1)) == ":1:,1:,:,:,,"
    for q in (Qos(), SENSOR_QOS, Qos(durability=1, history=2, deadline=(1, 5))):
        assert keyexpr_to_qos(qos_to_keyexpr(q)) == q
    with pytest.raises(DecodeError):
        keyexpr_to_qos("1:2")


def test_attachment_is_zenoh_cpp_serializer_layout() -> None:
    """AttachmentData serializes int64, int64, std::array<uint8_t, 16> with zenoh's
    serializer: zenoh-python's ext.z_serialize of (Int64, Int64, bytes) is the same bytes."""
    gid = bytes(range(16))
    ours = encode_attachment(42, 1_700_000_000_123_456_789, gid)
    theirs = ze.z_serialize((ze.Int64(42), ze.Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert ours == theirs and len(ours) == 33
    a = decode_attachment(ours)
    assert (a.seq, a.t_ns, a.gid) == (42, 1_700_000_000_123_456_789, gid)
    for bad, reason in ((None, "no_attachment"), (b"", "no_attachment"),
                        (ours[:-1], "bad_attachment"), (ours[:16] + b"\x0f" + gid, "bad_attachment")):
        with pytest.raises(DecodeError) as ei:
            decode_attachment(bad)
        assert ei.value.reason == reason


def test_gid_is_xxh3_128_of_the_token_low_half_first() -> None:
    import xxhash

    key = DESIGN_TOKENS[2]
    gid = entity_gid(key)
    assert len(gid) == 16 and gid == xxhash.xxh3_128_digest(key.encode())[::-1]
    assert parse_entity(key).gid == gid


def test_cdr_round_trips_and_bad_input() -> None:
    g = Goal("map", 1.5, -2.0, 0.7, 123_000_000_456)
    data = encode_goal(g)
    assert data[:4] == b"\x00\x01\x00\x00"          # CDR little-endian encapsulation
    back = decode_goal(data)
    assert back.frame_id == "map" and back.x_m == 1.5 and back.stamp_ns == g.stamp_ns
    assert math.isclose(back.yaw_rad, 0.7)
    o = Odom("odom", "base_link", 1.0, 2.0, 0.0, -1.0, 0.5, 0.0, 0.1, 5)
    assert decode_odom(encode_odom(o)) == o
    f = Fix("gps", 38.5, -121.7, 12.0, 0, 9)
    assert decode_fix(encode_fix(f)) == f
    with pytest.raises(DecodeError) as ei:
        decode_odom(encode_odom(Odom("odom", "b", math.nan, 0, 0, 0, 0, 0, 0, 1)))
    assert ei.value.reason == "nan"
    with pytest.raises(DecodeError) as ei:
        decode_odom(b"\x00\x01\x00\x00garbage")
    assert ei.value.reason == "bad_cdr"
    with pytest.raises(DecodeError) as ei:
        decode_odom(encode_goal(g))                  # another type's bytes
    assert ei.value.reason in ("bad_cdr", "out_of_range")
    with pytest.raises(EncodeError):
        encode_goal(Goal("map", math.inf, 0, 0, 0))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=900))
def test_random_bytes_decode_or_raise_decode_error(data: bytes) -> None:
    for dec in (decode_odom, decode_fix, decode_goal):
        with contextlib.suppress(DecodeError):
            dec(b"\x00\x01\x00\x00" + data)


def test_ros_type_names() -> None:
    t = ros_type(NAVSATFIX)
    assert t.dds_name == "sensor_msgs::msg::dds_::NavSatFix_" and t.hash == PUBLISHED[NAVSATFIX]


# -- the translator, on fake time ------------------------------------------------------------

ORIGIN = LocalFrame(38.5382, -121.7617, 15.0)
S = 1_000_000_000


def _wp(seq: int, node: int, x: float, y: float, hold: bool = False) -> Waypoint:
    lat, lon = ORIGIN.to_geodetic(x, y)
    return Waypoint(seq=seq, t_ns=seq, node=node, lat=float(lat), lon=float(lon), x_m=0.0,
                    y_m=0.0, hold=hold)


def test_translator_anchors_odom_on_the_first_fix_and_judges_arrival() -> None:
    tr = RobotTranslator("u", ORIGIN, RobotOptions(arrive_m=0.5, odom_timeout_s=1.0))
    tr.set_present(True, 0)
    tr.on_odom(Odom("odom", "base_link", 0, 0, 0, 0, 0, 0, 0, 1), now_ns=1 * S)
    assert not tr.present(1 * S) and "no fix" in tr.why_absent(1 * S)
    lat, lon = ORIGIN.to_geodetic(10.0, 20.0)
    tr.on_fix(Fix("gps", float(lat), float(lon), 15.0, 0, 1), now_ns=1 * S)
    st0 = tr.state(1 * S)
    assert st0 is not None and st0.status == "idle" and st0.node is None
    assert [round(float(v), 6) for v in ORIGIN.to_enu(st0.lat, st0.lon)] == [10.0, 20.0]
    goal = tr.on_waypoint(_wp(1, 5, 10.0, 30.0), now_ns=1 * S)
    assert goal is not None and goal.frame_id == "map" and (goal.x_m, goal.y_m) == \
        pytest.approx((10.0, 30.0)) and goal.yaw_rad == pytest.approx(math.pi / 2)
    tr.on_odom(Odom("odom", "base_link", 0, 5, 0, math.pi / 2, 1, 0, 0, 2), now_ns=2 * S)
    st1 = tr.state(2 * S)
    assert st1 is not None and st1.status == "driving" and st1.heading_deg == pytest.approx(0)
    tr.on_odom(Odom("odom", "base_link", 0, 9.7, 0, math.pi / 2, 0, 0, 0, 3), now_ns=3 * S)
    st2 = tr.state(3 * S)
    assert st2 is not None and st2.status == "idle" and st2.node == 5
    # odometry stops: lost after the timeout
    assert tr.present(int(3.9 * S)) and not tr.present(int(4.1 * S))
    assert "no odometry for 1 s" in tr.why_absent(int(4.1 * S))
    # hold: a goal where it stands
    tr.on_odom(Odom("odom", "base_link", 0, 9.7, 0, 0.3, 0, 0, 0, 5), now_ns=5 * S)
    h = tr.on_waypoint(_wp(2, 5, 0, 0, hold=True), now_ns=5 * S)
    assert h is not None and (h.x_m, h.y_m, h.yaw_rad) == pytest.approx((10.0, 29.7, 0.3))
    assert tr.state(5 * S).status == "holding"  # type: ignore[union-attr]


def test_translator_map_frame_odometry_needs_no_fix_and_node_tokens_rule() -> None:
    tr = RobotTranslator("u", ORIGIN, RobotOptions(odom_yaw_rad=1.0))
    tr.on_odom(Odom("map", "base_link", 3, 4, 0, 0, 0, 0, 0, 1), now_ns=S)
    assert not tr.present(S)                      # no node token yet
    tr.set_present(True, S)
    assert tr.map_pose(S) == (3, 4, 0)            # the map frame: as it is, no rotation
    tr.set_present(False, S)
    assert not tr.present(S) and "graph" in tr.why_absent(S)


def test_ros2_recording_is_read_by_mcap_and_rosbags(tmp_path) -> None:
    from mcap.reader import make_reader
    from rosbags.typesys import get_types_from_msg

    from adapters.ros2_record import Ros2Recorder

    rec = Ros2Recorder.open(tmp_path, {"field_id": "t"})
    data = encode_odom(Odom("odom", "base_link", 1, 2, 0, 0, 0, 0, 0, 7))
    rec.write("in", "/ugv1/odom", ODOMETRY, topic_key(0, "/ugv1/odom", ODOMETRY), data, 20, 10)
    rec.write("out", "/ugv1/goal_pose", POSE_STAMPED, "k", encode_goal(Goal("map", 1, 2, 0, 3)),
              30, 30)
    rec.close()
    with rec.path.open("rb") as fh:
        r = make_reader(fh)
        assert r.get_header().profile == "ros2"
        ts = get_typestore(Stores.EMPTY)
        msgs = []
        for schema, ch, m in r.iter_messages():
            assert schema is not None and schema.encoding == "ros2msg"
            assert ch.message_encoding == "cdr"
            ts.register(get_types_from_msg(schema.data.decode(), schema.name))
            msgs.append((ch.topic, ts.deserialize_cdr(m.data, schema.name), m.publish_time))
    assert [t for t, _m, _p in msgs] == ["/ugv1/odom", "/ugv1/goal_pose"]
    assert msgs[0][1].pose.pose.position.y == 2.0 and msgs[0][2] == 10
