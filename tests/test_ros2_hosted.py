"""ROS 2 robots driven from inside the gateway (``[ros2]``, docs/ros2.md): their ROS 2
traffic in the mission's own MCAP as ros2msg/cdr channels, read back by rosbags, by the mcap
library, by ``fieldgw inspect`` and ``fieldgw replay --check``; and the ``[ros2]`` section
checked at the boundary.

The end-to-end test runs real processes on loopback (free ports, stopped in ``finally``): a
Zenoh router for ``rmw_zenohd``, three fake Nav2 robots (sitl_mocks/nav2_robot.py), the
gateway (``fieldgw run`` with ``[ros2]``) and the mock UAV.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest

from adapters.ros2_wire import NAVSATFIX, ODOMETRY, POSE_STAMPED, EntityKind, parse_entity
from gateway.config import load_config, parse_config, render_config
from planner.errors import InputError
from tests.fault_rig import CMD, FaultRig, toml_value
from tests.procs import wait_for
from tests.test_ros2_bridge import SPEEDUP, Ros2Rig

MISSION_S = 60.0
DOMAIN = 5          # not 0: the gateway takes it from $ROS_DOMAIN_ID, the robots from a flag
SEPARATOR = "=" * 80


def _typestore_of(schema_name: str, schema_data: bytes) -> Any:
    """A rosbags type store holding only what the recorded schema defines."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.EMPTY)
    ts.register(get_types_from_msg(schema_data.decode(), schema_name))
    return ts


def _ros2_section(r2: Ros2Rig, robots: list[str]) -> str:
    return "\n".join(["", "[ros2]", f"robots = {toml_value(robots)}",
                      f"map_origin = {toml_value(list(r2.origin))}",
                      f"connect = {toml_value([r2.ros_ep])}", ""])


@pytest.mark.timeout(150)
def test_the_gateway_drives_nav2_robots_and_records_their_traffic_as_ros2(tmp_path) -> None:
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        r2 = Ros2Rig(rig, rig.ugvs, tmp_path)
        try:
            with rig.config_path.open("a", encoding="utf-8") as fh:
                fh.write(_ros2_section(r2, list(rig.ugvs)))
            for u in rig.ugvs:
                r2.start_robot(u, ["--domain-id", str(DOMAIN)])
            gw = rig.start_gateway(env={"ROS_DOMAIN_ID": str(DOMAIN)})
            rig.start_uav()
            ents: dict[EntityKind, list[Any]] = {}

            def declared() -> bool:
                ents.clear()
                for k in r2.graph():
                    e = parse_entity(k)
                    if e.node == "fieldgw_gateway":
                        ents.setdefault(e.kind, []).append(e)
                return len(ents.get(EntityKind.SUBSCRIPTION, [])) == 6
            assert wait_for(declared, 10, 0.2), ents
            result = rig.result(MISSION_S + 20)
            glog = gw.stderr_text()
        finally:
            r2.close()
        goals_seen = {u: [ln.split() for ln in p.history if ln.startswith("GOAL ")]
                      for u, p in r2.robot_procs.items()}
        rejects = [ln for p in r2.robot_procs.values() for ln in p.history
                   if ln.startswith("REJECT")]
    assert result["reason"] == "covered" and result["exit_code"] == 0, (result, glog[-3000:])
    assert not rejects, rejects
    assert "rejected sample" not in glog, glog[-2000:]
    # one ROS node in the robots' graph (domain 5, from $ROS_DOMAIN_ID), 3 publishers
    assert [(e.domain_id, e.namespace) for e in ents[EntityKind.NODE]] == [(DOMAIN, "/")]
    assert {e.topic for e in ents[EntityKind.PUBLISHER]} == {f"/{u}/goal_pose" for u in rig.ugvs}
    assert result["counters"]["ros2_joined"] == 3 and result["counters"]["ros2_tx_goal"] > 15
    path = Path(result["recording"])
    assert rig.recordings() == [path]      # one file: the mission's
    _check_mission_recording(path, list(rig.ugvs), goals_seen)
    _check_readers(path, tmp_path, goals_seen)
    # run --resume reads it as any mission's recording
    from gateway.recordings.resume import resume_state

    state = resume_state(path, list(rig.ugvs), rig.field)
    assert len(state["visited"]) == rig.field.n_nodes and set(state["positions"]) == set(rig.ugvs)


@pytest.mark.timeout(150)
def test_a_hosted_robot_beside_a_mock_ugv_is_lost_like_any_ugv(tmp_path) -> None:
    """ugv1 a Nav2 robot the gateway drives, ugv2 a mock Zenoh UGV: the robot is killed at
    30 % (its node token drops), the gateway sees ugv1 leave and ugv2 covers the rest."""
    import signal
    import time

    from tests.fault_rig import Rec

    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S,
                  ugvs=("ugv1", "ugv2")) as rig:
        r2 = Ros2Rig(rig, ["ugv1"], tmp_path)
        try:
            with rig.config_path.open("a", encoding="utf-8") as fh:
                fh.write(_ros2_section(r2, ["ugv1"]).replace("[ros2]", "[ros2]\ndomain_id = 0"))
            r2.start_robot("ugv1")
            gw = rig.start_gateway()
            rig.start_ugv("ugv2")
            rig.start_uav()
            rig.wait_progress(0.3, 40)
            t_kill = time.time_ns()
            r2.robot_procs["ugv1"].signal(signal.SIGKILL)
            result = rig.result(MISSION_S + 20)
            glog = gw.stderr_text()
        finally:
            r2.close()
    assert result["reason"] == "covered" and result["exit_code"] == 0, (result, glog[-3000:])
    assert "robot /ugv1 (UGV ugv1) lost: no ROS node of its namespace" in glog, glog[-2000:]
    assert result["counters"]["ros2_lost"] == 1
    rec = Rec(Path(result["recording"]))
    left = [t for t, alive in rec.alive("ugv1") if not alive and t > t_kill]
    assert left and (left[0] - t_kill) / 1e9 < 2.0
    assert len(rec.arrivals("ugv2")) >= 5
    odom = rec.topic("/ugv1/odom")
    assert odom and max(m.t_ns for m in odom) < left[0]       # nothing after it went


def _check_mission_recording(path: Path, ugvs: list[str],
                             goals_seen: dict[str, list[list[str]]]) -> None:
    from adapters.mcap_read import open_recording

    with open_recording(path) as rec:
        assert rec.end_state.complete
        chans = {c.topic: c for c in rec.channels()}
        msgs = list(rec.messages())
        cfg_text = rec.metadata()["mission"]["config"]
    assert f"domain_id = {DOMAIN}" in cfg_text          # the domain used, in the recording
    # the fieldgw side of the same robots, as for every UGV
    assert "/zenoh/out/fieldgw/demo/ugv/ugv1/waypoint" in chans
    assert "/zenoh/in/fieldgw/demo/ugv/ugv1/state" in chans
    for u in ugvs:
        for topic, typ, direction in ((f"/{u}/goal_pose", POSE_STAMPED, "out"),
                                      (f"/{u}/odom", ODOMETRY, "in"),
                                      (f"/{u}/fix", NAVSATFIX, "in")):
            c = chans[topic]
            assert (c.message_encoding, c.schema_encoding, c.schema_name) == \
                ("cdr", "ros2msg", typ), c
            assert c.metadata["direction"] == direction
            assert c.metadata["type_hash"].startswith("RIHS01_")
            assert c.metadata["zenoh_key"].startswith(f"{DOMAIN}/{u}/")
            text = c.schema_data.decode()
            assert f"\n{SEPARATOR}\nMSG: std_msgs/Header\n" in text, text[:300]
    # every CDR message decodes with rosbags, with the type the file's own schema defines
    stores: dict[str, Any] = {}
    decoded: dict[str, list[Any]] = {}
    for topic, _t, data in msgs:
        c = chans[topic]
        if c.message_encoding != "cdr":
            continue
        ts = stores.get(c.schema_name)
        if ts is None:
            ts = stores[c.schema_name] = _typestore_of(c.schema_name, c.schema_data)
        decoded.setdefault(topic, []).append(ts.deserialize_cdr(bytes(data), c.schema_name))
    for u in ugvs:
        goals = decoded[f"/{u}/goal_pose"]
        assert all(g.header.frame_id == "map" for g in goals)
        # each goal the robot took is in the file (its place; its source time: below)
        stamps = {g.header.stamp.sec * 10**9 + g.header.stamp.nanosec for g in goals}
        took = goals_seen[u]
        assert len(took) >= 5 and len(goals) >= len(took)
        for _tag, _seq, _t_src, _rx, x, y in took:
            match = [g for g in goals if abs(g.pose.position.x - float(x)) < 1e-3
                     and abs(g.pose.position.y - float(y)) < 1e-3]
            assert match, (u, x, y)
        assert len(stamps) == len(goals)
        odom = decoded[f"/{u}/odom"]
        assert len(odom) > 20 and {o.header.frame_id for o in odom} == {"odom"}
        assert {o.child_frame_id for o in odom} == {"base_link"}
        fixes = decoded[f"/{u}/fix"]
        assert len(fixes) > 20 and all(-90 < f.latitude < 90 for f in fixes)


def _check_readers(path: Path, tmp: Path, goals_seen: dict[str, list[list[str]]]) -> None:
    from mcap.reader import make_reader

    from adapters.mcap_read import open_recording

    # the mcap library: every message of every channel; a goal's publish_time is the source
    # time of its rmw_zenoh attachment, the one the robot printed
    sent: dict[str, set[int]] = {}
    with path.open("rb") as fh:
        n_cdr = 0
        for schema, channel, message in make_reader(fh).iter_messages():
            if channel.message_encoding == "cdr":
                assert schema is not None and schema.encoding == "ros2msg"
                assert 0 <= message.log_time - message.publish_time < 5 * 10**9
                n_cdr += 1
                if channel.topic.endswith("/goal_pose"):
                    sent.setdefault(channel.topic, set()).add(message.publish_time)
    assert n_cdr > 100
    for u, took in goals_seen.items():
        assert {int(g[2]) for g in took} <= sent[f"/{u}/goal_pose"], u
    # fieldgw inspect lists them
    r = subprocess.run([*CMD, "inspect", "--json", str(path)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    chans = {c["topic"]: c for c in json.loads(r.stdout)["channels"]}
    assert chans["/ugv2/odom"]["message_encoding"] == "cdr"
    assert chans["/ugv2/odom"]["schema"] == ODOMETRY and chans["/ugv2/odom"]["count"] > 20
    # replay --check: the whole gateway again on the same inputs, every output compared
    r = subprocess.run([*CMD, "replay", str(path), "--check"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    # a cut copy (no summary): the scan reads up to the cut, ROS 2 channels included
    cut = tmp / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    with open_recording(cut) as rec:
        assert not rec.end_state.complete
        topics = {t for t, _t, _d in rec.messages()}
    assert "/ugv1/odom" in topics and "/planner/step" in topics
    r = subprocess.run([*CMD, "inspect", str(cut)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "INCOMPLETE" in r.stdout and "/ugv1/odom" in r.stdout, r


# -- the mission recorder's ROS 2 channels, alone ---------------------------------------------

def test_the_recorder_writes_ros2_channels_next_to_its_own(tmp_path) -> None:
    from adapters.errors import EncodeError
    from adapters.mcap_read import open_recording
    from adapters.mcap_record import Recorder
    from adapters.ros2_wire import Goal, Odom, decode_goal, encode_goal, encode_odom

    goal = encode_goal(Goal("map", 3.0, -4.0, 0.5, 1_700_000_000_123_456_789))
    odom = encode_odom(Odom("odom", "base_link", 1.0, 2.0, 0.0, 0.1, 0.5, 0.0, 0.0, 17))
    with Recorder.open(tmp_path, {"field_id": "demo"}) as rec:
        rec.write_event("/planner/step", {"step": 1}, 100)
        rec.write_ros2("out", "/ugv1/goal_pose", POSE_STAMPED, "0/ugv1/goal_pose/x/y", goal,
                       200, 150)
        rec.write_ros2("in", "/ugv1/odom", ODOMETRY, "0/ugv1/odom/x/y", odom, 300, 290)
        rec.write_ros2("in", "/ugv1/odom", ODOMETRY, "0/ugv1/odom/x/y", odom, 310, 300)
        for bad in ("/planner/goal_pose", "/zenoh/in/x", "/viz/ugv/u"):
            with pytest.raises(EncodeError, match="the gateway's own channels"):
                rec.write_ros2("out", bad, POSE_STAMPED, "k", goal, 1, 1)
        path = rec.path
        assert rec.counts()["/ugv1/odom"] == 2
    with open_recording(path) as r:
        chans = {c.topic: c for c in r.channels()}
        got = [(t, ts, bytes(d)) for t, ts, d in r.messages()]
    assert got[1:] == [("/ugv1/goal_pose", 200, goal), ("/ugv1/odom", 300, odom),
                       ("/ugv1/odom", 310, odom)]
    c = chans["/ugv1/goal_pose"]
    ts = _typestore_of(c.schema_name, c.schema_data)
    msg = ts.deserialize_cdr(goal, POSE_STAMPED)
    assert (msg.header.frame_id, msg.pose.position.x) == ("map", 3.0)
    assert decode_goal(goal).x_m == 3.0
    with path.open("rb") as fh:
        from mcap.reader import make_reader

        pub = {(ch.topic, m.log_time): m.publish_time
               for _s, ch, m in make_reader(fh).iter_messages()}
    assert pub[("/ugv1/goal_pose", 200)] == 150 and pub[("/planner/step", 100)] == 100


# -- [ros2] at the boundary -------------------------------------------------------------------

_OK = {"robots": ["ugv1", "ugv2=/husky_a"], "map_origin": [38.5, -121.7, 12.0],
       "domain_id": 0}

BAD_ROS2: list[tuple[dict[str, Any], str, str]] = [
    ({"robots": ["ugv1"]}, "ros2.map_origin", "required with ros2.robots"),
    ({"map_origin": [91.0, 0.0]}, "ros2.map_origin", "must be [lat, lon]"),
    ({"map_origin": [1.0]}, "ros2.map_origin", "must be [lat, lon]"),
    ({"map_origin": [1.0, 2.0, float("inf")]}, "ros2.map_origin", "must be [lat, lon]"),
    ({**_OK, "robots": ["ugv9"]}, "ros2.robots[0]", "not one of mission.ugvs"),
    ({**_OK, "robots": ["u*"]}, "ros2.robots[0]", "UGV id"),
    ({**_OK, "robots": ["ugv1=/a b"]}, "ros2.robots[0]", "not a valid ROS name"),
    ({**_OK, "robots": ["ugv1", "ugv1=/x"]}, "ros2.robots[1]", "each UGV and namespace once"),
    ({**_OK, "robots": ["ugv1", "ugv2=/ugv1"]}, "ros2.robots[1]", "each UGV and namespace once"),
    ({**_OK, "fix_topic": "/fix"}, "ros2.robots[1]", "two robots on one topic /fix"),
    ({**_OK, "robots": ["ugv1=/planner"]}, "ros2.robots[0]", "the recording's own channels"),
    ({**_OK, "odom_topic": "/zenoh/odom"}, "ros2.robots[0]", "the recording's own channels"),
    ({**_OK, "domain_id": 233}, "ros2.domain_id", "<= 232"),
    ({**_OK, "domain_id": -1}, "ros2.domain_id", ">= 0"),
    ({**_OK, "node_name": "2fast"}, "ros2.node_name", "not a ROS node name"),
    ({**_OK, "node_namespace": "a//b c"}, "ros2.node_namespace", "not a valid ROS name"),
    ({**_OK, "goal_topic": "goal-pose"}, "ros2.goal_topic", "not a valid ROS name"),
    ({**_OK, "map_frame": "my map"}, "ros2.map_frame", "not a frame id"),
    ({**_OK, "arrive_m": 0}, "ros2.arrive_m", "> 0"),
    ({**_OK, "rate_hz": 1000}, "ros2.rate_hz", "<= 100"),
    ({**_OK, "odom_timeout_s": -1.0}, "ros2.odom_timeout_s", "> 0"),
    ({**_OK, "mode": "router"}, "ros2.mode", "one of 'peer', 'client'"),
    ({**_OK, "connect": []}, "ros2.connect", "a list of 1 to 64"),
    ({**_OK, "connect": ["tcp/localhost:0"]}, "ros2.connect[0]", "port must be 1..65535"),
    ({**_OK, "listen": ["http/127.0.0.1:0"]}, "ros2.listen[0]", "not a zenoh endpoint"),
    ({**_OK, "robot": ["ugv1"]}, "ros2.robot", "unknown key"),
]


@pytest.mark.parametrize(("ros2", "key", "text"), BAD_ROS2, ids=[b[1] + ":" + b[2][:20]
                                                                 for b in BAD_ROS2])
def test_a_bad_ros2_value_is_one_error_naming_the_key(tmp_path, ros2, key, text) -> None:
    with pytest.raises(InputError) as ei:
        parse_config({"ros2": ros2}, "m.toml", tmp_path)
    msg = str(ei.value)
    assert ei.value.where == f"key {key}", msg
    assert text in msg and "\n" not in msg and msg.startswith("m.toml: "), msg


def test_a_misplaced_ros2_key_names_its_section(tmp_path) -> None:
    with pytest.raises(InputError, match=r"belongs in \[ros2\]"):
        parse_config({"mission": {"robots": ["ugv1"]}}, "m.toml", tmp_path)


def test_the_domain_comes_from_ros_domain_id_when_unset(tmp_path, monkeypatch) -> None:
    doc = {"ros2": {"robots": ["ugv1"], "map_origin": [38.5, -121.7]}}
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    assert parse_config(doc, "m.toml", tmp_path).ros2.domain_id == 0
    monkeypatch.setenv("ROS_DOMAIN_ID", "42")
    cfg = parse_config(doc, "m.toml", tmp_path)
    assert cfg.ros2.domain_id == 42
    assert "domain_id = 42" in render_config(cfg)           # the recording says which
    doc["ros2"]["domain_id"] = 7
    assert parse_config(doc, "m.toml", tmp_path).ros2.domain_id == 7   # the key wins
    del doc["ros2"]["domain_id"]
    monkeypatch.setenv("ROS_DOMAIN_ID", "lots")
    with pytest.raises(InputError, match=r"key ros2.domain_id: unset, and \$ROS_DOMAIN_ID is "
                                         r"'lots'"):
        parse_config(doc, "m.toml", tmp_path)
    # without robots nothing reads it
    assert parse_config({}, "m.toml", tmp_path).ros2.robots == []


def test_a_ros2_config_round_trips_and_gives_the_bridge_its_options(tmp_path) -> None:
    import tomllib

    from gateway.ros2.hosted import bridge_options, ros_session_settings

    doc = {"mission": {"ugvs": ["ugv1", "ugv2", "r3"]},
           "ros2": {**_OK, "robots": ["ugv1", "r3=/farm/husky"], "odom_yaw_deg": 90.0,
                    "arrive_m": 0.3, "mode": "client", "connect": ["tcp/10.0.0.2:7447"]}}
    cfg = parse_config(doc, "m.toml", tmp_path)
    again = parse_config(tomllib.loads(render_config(cfg)), "printed", tmp_path)
    assert again.ros2 == cfg.ros2
    o = bridge_options(cfg)
    assert o.robots == (("ugv1", "/ugv1"), ("r3", "/farm/husky"))
    assert o.origin == (38.5, -121.7, 12.0) and o.record_dir is None
    assert o.robot.arrive_m == 0.3 and o.robot.odom_yaw_rad == pytest.approx(1.5707963)
    assert ros_session_settings(cfg.ros2) == {"mode": "client", "connect": ["tcp/10.0.0.2:7447"],
                                              "listen": []}


def test_run_with_a_bad_ros2_section_exits_2_with_one_line(tmp_path) -> None:
    p = tmp_path / "m.toml"
    p.write_text('[ros2]\nrobots = ["ugv1"]\nmap_origin = [38.5, -121.7]\ndomain_id = 300\n')
    r = subprocess.run([*CMD, "run", "--config", str(p)], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)})
    assert r.returncode == 2, r
    assert r.stderr.strip() == (f"fieldgw: error: {p}: key ros2.domain_id: must be a whole "
                                "number >= 0 and <= 232, not 300"), r.stderr
    assert not (tmp_path / "runs").exists()


def test_the_schema_defaults_drive_no_robots() -> None:
    cfg = load_config(None)
    assert cfg.ros2.robots == [] and cfg.ros2.connect == ["tcp/localhost:7447"]
    assert cfg.ros2.node_name == "fieldgw_gateway" and cfg.ros2.mode == "peer"


def test_inspect_cuts_the_ros2_channels_into_a_file_rosbags_reads(tmp_path) -> None:
    """``fieldgw inspect RUN.mcap --ros2-out OUT.mcap``: the mission's ROS 2 channels alone, in
    a new file of profile ros2, which rosbags' rosbag2 reader (refusing the mission's own
    file) opens and decodes; an existing OUT is refused (exit 2, one line), never written."""
    import subprocess
    import sys
    from pathlib import Path

    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from adapters.mcap_record import Recorder
    from adapters.ros2_wire import Goal, Odom, encode_goal, encode_odom

    goal = encode_goal(Goal("map", 3.0, -4.0, 0.5, 1_700_000_000_123_456_789))
    odom = encode_odom(Odom("odom", "base_link", 1.0, 2.0, 0.0, 0.1, 0.5, 0.0, 0.0, 17))
    with Recorder.open(tmp_path / "runs", {"field_id": "demo"}) as rec:
        rec.write_event("/planner/step", {"step": 1}, 100)
        rec.write_ros2("out", "/ugv1/goal_pose", POSE_STAMPED, "0/ugv1/goal_pose/x/y", goal,
                       200, 150)
        for i in range(3):
            rec.write_ros2("in", "/ugv1/odom", ODOMETRY, "0/ugv1/odom/x/y", odom, 300 + i, 290)
        path = rec.path
    out = tmp_path / "ros2.mcap"
    cmd = [sys.executable, "-m", "gateway", "inspect", str(path), "--ros2-out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "ROS 2 channels written to" in r.stdout and "/ugv1/odom 3" in r.stdout
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(Path(out)) as bag:
        got = [(c.topic, t, store.deserialize_cdr(d, c.msgtype))
               for c, t, d in bag.messages()]
    assert [(t, ts) for t, ts, _m in got] == [("/ugv1/goal_pose", 200)] + [
        ("/ugv1/odom", 300 + i) for i in range(3)]
    assert got[0][2].pose.position.x == 3.0 and got[1][2].child_frame_id == "base_link"
    with pytest.raises(Exception, match="ros2"), Reader(Path(path)) as bag:  # the mission's
        list(bag.messages())                                           # own file: refused
    before = out.read_bytes()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "exists" in r.stderr, r.stderr
    assert out.read_bytes() == before
