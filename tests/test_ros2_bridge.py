"""``fieldgw ros2-bridge`` end to end, in processes on loopback: the gateway (``fieldgw run``,
tests/fault_rig.py), a Zenoh router standing in for ``rmw_zenohd``, fake Nav2 robots
(sitl_mocks/nav2_robot.py) and the bridge; missions on the demo's 64-node field at the demo's
speed-up, mixed fleets, lost robots and hostile input from the robot side."""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

from adapters.ros2_wire import (
    NAVSATFIX,
    ODOMETRY,
    POSE_STAMPED,
    EntityKind,
    Fix,
    Goal,
    Odom,
    encode_attachment,
    encode_fix,
    encode_goal,
    encode_odom,
    parse_entity,
    ros_type,
    topic_key,
)
from adapters.zenoh_session import open_session
from planner.geo import LocalFrame
from tests.fault_rig import CMD, STARTS, FaultRig, Rec
from tests.procs import Proc, free_tcp_port, wait_for

SPEEDUP = 16.0     # twice the demo's --speedup 8: the two missions take about 15 s each
MISSION_S = 60.0


def _map_origin(rig: FaultRig) -> tuple[float, float, float]:
    """A map origin 40 m west, 25 m north and 12.5 m above the field's own origin: the robots'
    map frame is not the gateway's field frame."""
    lat, lon = rig.field.frame.to_geodetic(-40.0, 25.0)
    return float(lat), float(lon), 12.5


class Ros2Rig:
    """A router, fake Nav2 robots and the ROS 2 bridge next to a :class:`FaultRig`."""

    def __init__(self, rig: FaultRig, robots: Sequence[str], tmp: Path) -> None:
        self.rig = rig
        self.robots = list(robots)
        self.ros_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.origin = _map_origin(rig)
        self.frame = LocalFrame(*self.origin)
        self.record_dir = tmp / "ros2"
        self.router = rig._start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen",
                                  self.ros_ep], "READY", 20)
        self.robot_procs: dict[str, Proc] = {}
        self.bridge: Proc | None = None
        # opened early: a liveliness query just after opening may not see the graph yet
        self._session: Any = open_session({"mode": "peer", "connect": [self.ros_ep]})

    def start_robot(self, ugv: str, flags: Sequence[str] = ()) -> Proc:
        node = STARTS[self.rig.ugvs.index(ugv)]
        lat, lon = self.rig.field.frame.to_geodetic(*self.rig.field.xy_m[node])
        p = self.rig._start([sys.executable, "-m", "sitl_mocks.nav2_robot", "--ns", f"/{ugv}",
                             "--connect", self.ros_ep, "--map-origin",
                             ",".join(repr(v) for v in self.origin),
                             "--start", f"{float(lat)!r},{float(lon)!r}",
                             "--speed-mps", str(self.rig.speed_mps),
                             "--turn-rate-dps", str(self.rig.turn_dps), *flags], "READY", 30)
        self.robot_procs[ugv] = p
        return p

    def start_bridge(self, flags: Sequence[str] = (), field_id: str = "demo") -> Proc:
        cmd = CMD + ["ros2-bridge", "--field-id", field_id, "--map-origin",
                     ",".join(repr(v) for v in self.origin), "--ros-connect", self.ros_ep,
                     "--zenoh-connect", self.rig.z_ep, "--record-dir", str(self.record_dir)]
        for u in self.robots:
            cmd += ["--robot", u]
        self.bridge = self.rig._start(cmd + list(flags), "READY ros2-bridge", 30)
        return self.bridge

    def session(self) -> Any:
        return self._session

    def graph(self) -> list[str]:
        """Every liveliness token of the robots' network (``@ros2_lv/**``)."""
        keys: list[str] = []

        def query() -> bool:
            keys[:] = [str(r.ok.key_expr) for r in
                       self._session.liveliness().get("@ros2_lv/**", timeout=2.0)
                       if r.ok is not None]
            return bool(keys)
        wait_for(query, 3.0, 0.1)
        return keys

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None


def _bridge_entities(keys: list[str]) -> dict[EntityKind, list[Any]]:
    out: dict[EntityKind, list[Any]] = {}
    for k in keys:
        e = parse_entity(k)
        if e.node == "fieldgw_ros2_bridge":
            out.setdefault(e.kind, []).append(e)
    return out


def _covered(result: dict[str, Any]) -> None:
    assert result["reason"] == "covered" and result["exit_code"] == 0, result
    assert float(result["covered_fraction"]) == 1.0, result


@pytest.mark.soak      # the default suite: the bridge in test_mixed_fleet_and_a_lost_ros2_robot,
@pytest.mark.timeout(150)   # three Nav2 robots covering the field in tests/test_ros2_hosted.py
def test_three_nav2_robots_cover_the_field_and_the_bridge_is_in_their_graph(tmp_path) -> None:
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        r2 = Ros2Rig(rig, rig.ugvs, tmp_path)
        try:
            rig.start_gateway()
            for u in rig.ugvs:
                r2.start_robot(u)
            br = r2.start_bridge()
            rig.start_uav()
            # the ROS graph as a robot sees it: one node, its publishers and subscriptions
            ents: dict[EntityKind, list[Any]] = {}

            def all_declared() -> bool:
                nonlocal ents
                ents = _bridge_entities(r2.graph())
                return len(ents.get(EntityKind.SUBSCRIPTION, [])) == 6
            assert wait_for(all_declared, 10, 0.2), ents
            result = rig.result(MISSION_S + 20)
            log = br.stderr_text()
        finally:
            r2.close()
        robots_out = {u: p.history for u, p in r2.robot_procs.items()}
    _covered(result)
    nodes = ents[EntityKind.NODE]
    assert len(nodes) == 1 and nodes[0].namespace == "/" and nodes[0].domain_id == 0
    pubs = {e.topic: e for e in ents[EntityKind.PUBLISHER]}
    subs = {e.topic: e for e in ents[EntityKind.SUBSCRIPTION]}
    assert set(pubs) == {f"/{u}/goal_pose" for u in rig.ugvs}
    assert set(subs) == {f"/{u}/{t}" for u in rig.ugvs for t in ("odom", "fix")}
    for e in pubs.values():
        assert (e.typename, e.type_hash) == (ros_type(POSE_STAMPED).dds_name,
                                             ros_type(POSE_STAMPED).hash)
        assert e.qos.reliability == 1 and e.qos.depth == 10         # RELIABLE, KEEP_LAST 10
    assert subs["/ugv1/odom"].typename == ros_type(ODOMETRY).dds_name
    assert subs["/ugv1/fix"].type_hash == ros_type(NAVSATFIX).hash
    assert subs["/ugv1/fix"].qos.reliability == 2                    # sensor data: best effort
    # the robots took the goals on their exact keys, rejected nothing
    for u, lines in robots_out.items():
        assert sum(ln.startswith("GOAL ") for ln in lines) >= 5, (u, lines[-5:])
        assert not [ln for ln in lines if ln.startswith("REJECT")], (u, lines)
    assert "rejected sample" not in log and "ROS graph: robot" not in log, log[-1500:]
    # the gateway saw them as UGVs like any other
    rec = Rec(rig.recordings()[-1])
    for u in rig.ugvs:
        assert len(rec.arrivals(u)) >= 5
    # the bridge's own recording: ros2msg schemas, cdr messages
    _check_ros2_recording(r2.record_dir, rig.ugvs)


def _check_ros2_recording(folder: Path, ugvs: Sequence[str]) -> None:
    from mcap.reader import make_reader

    files = sorted(folder.glob("ros2-bridge-*.mcap"))
    assert len(files) == 1, files
    with files[0].open("rb") as fh:
        r = make_reader(fh)
        summary = r.get_summary()
        assert summary is not None and r.get_header().profile == "ros2"
        chans = {c.topic: (c.message_encoding, summary.schemas[c.schema_id])
                 for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
    for u in ugvs:
        for topic, typ in ((f"/{u}/goal_pose", POSE_STAMPED), (f"/{u}/odom", ODOMETRY),
                           (f"/{u}/fix", NAVSATFIX)):
            enc, schema = chans[topic]
            assert enc == "cdr" and schema.encoding == "ros2msg" and schema.name == typ
    assert sum(counts.values()) > 100


@pytest.mark.timeout(150)
def test_mixed_fleet_and_a_lost_ros2_robot(tmp_path) -> None:
    """ugv1 a Nav2 robot behind the ROS 2 bridge, ugv2 a mock Zenoh UGV, ugv3 the mock
    ArduPilot rover behind ``fieldgw ugv-bridge``; the Nav2 robot is killed mid-mission (its
    node token drops) and the others finish its cell."""
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        r2 = Ros2Rig(rig, ["ugv1"], tmp_path)
        try:
            gw = rig.start_gateway()
            r2.start_robot("ugv1")
            br = r2.start_bridge()
            rig.start_ugv("ugv2")
            udp = free_tcp_port()
            lat, lon = rig.field.frame.to_geodetic(*rig.field.xy_m[STARTS[2]])
            rig._start([sys.executable, "-m", "sitl_mocks.rover", "--mavlink",
                        f"udpout:127.0.0.1:{udp}", "--start", f"{float(lat)!r},{float(lon)!r}",
                        "--speed-mps", str(rig.speed_mps)], "READY", 20)
            rig._start(CMD + ["ugv-bridge", "--ugv", "ugv3", "--field-id", "demo", "--mavlink",
                              f"udpin:127.0.0.1:{udp}", "--zenoh-connect", rig.z_ep,
                              "--arrive-m", "0.5"], "READY ugv3", 30)
            rig.start_uav()
            rig.wait_progress(0.3, 40)
            t_kill = time.time_ns()
            r2.robot_procs["ugv1"].signal(signal.SIGKILL)     # no goodbye: the router notices
            result = rig.result(MISSION_S + 20)
            log, glog = br.stderr_text(), gw.stderr_text()
        finally:
            r2.close()
    _covered(result)
    assert "robot /ugv1 (UGV ugv1) lost: no ROS node of its namespace" in log, log[-2000:]
    assert "ugv1 left" in glog
    rec = Rec(rig.recordings()[-1])
    left = [t for t, alive in rec.alive("ugv1") if not alive and t > t_kill]
    assert left and (left[0] - t_kill) / 1e9 < 2.0
    for u in ("ugv2", "ugv3"):
        assert len(rec.arrivals(u)) >= 5, u


def _inject(session: Any, key: str, payload: bytes, att: bytes | None) -> None:
    if att is None:
        session.put(key, payload)
    else:
        session.put(key, payload, attachment=att)


@pytest.mark.timeout(90)
def test_bad_input_from_the_robot_side_is_logged_and_changes_nothing(tmp_path) -> None:
    """Wrong type hash, another type, garbage CDR, NaN poses, no or a bad attachment, another
    domain: each is one clear log line and a counter; the robot's state goes on as before.
    And the robot side of the goal: wrong hash and no attachment rejected by the robot."""
    from tests.test_ugv_link import FIELD_ID, close_gateway, open_gateway

    rig = FaultRig(tmp_path, ugvs=("ugv1",))
    gw = open_gateway({"mode": "peer", "listen": [rig.z_ep]}, ["ugv1"])
    r2 = Ros2Rig(rig, ["ugv1"], tmp_path)
    try:
        robot = r2.start_robot("ugv1", ["--stop-odom-after", "1000"])
        br = r2.start_bridge(["--odom-timeout-s", "3"], FIELD_ID)
        assert wait_for(lambda: gw.last_state("ugv1") is not None, 10), br.stderr_text()
        s = r2.session()
        good = topic_key(0, "/ugv1/odom", ODOMETRY)
        att = encode_attachment(1, time.time_ns(), bytes(16))
        far = encode_odom(Odom("odom", "base_link", 500.0, 500.0, 0, 0, 0, 0, 0, 1))
        nan = encode_odom(Odom("odom", "base_link", float("nan"), 0, 0, 0, 0, 0, 0, 1))
        wrong_hash = good.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
        wrong_type = f"0/ugv1/odom/{ros_type(POSE_STAMPED).dds_name}/{ros_type(POSE_STAMPED).hash}"
        bad = [(wrong_hash, far, att, "wrong_hash"), (wrong_type, far, att, "wrong_type"),
               (good, b"\x00\x01\x00\x00garbage!", att, "bad_cdr"), (good, nan, att, "nan"),
               (good, far, None, "no_attachment"), (good, far, att[:20], "bad_attachment"),
               ("7" + good[1:], far, att, "other_domain"),
               (topic_key(0, "/ugv1/fix", NAVSATFIX),
                encode_fix(Fix("gps", 91.0, 0.0, 0.0, 0, 1)), att, "out_of_range")]
        before = gw.last_state("ugv1")
        for key, payload, a, _reason in bad:
            _inject(s, key, payload, a)
        # a node of /ugv1 in another domain
        tok = s.liveliness().declare_token(
            "@ros2_lv/7/0123456789abcdef0123456789abcdef/0/0/NN/%/%ugv1/imposter")
        # and the robot side: goals it must refuse
        goal = encode_goal(Goal("map", 0.0, 0.0, 0.0, 1))
        gkey = topic_key(0, "/ugv1/goal_pose", POSE_STAMPED)
        _inject(s, gkey.rsplit("/", 1)[0] + "/RIHS01_" + "1" * 64, goal, att)
        _inject(s, gkey, goal, None)
        _inject(s, gkey, encode_goal(Goal("odom", 0.0, 0.0, 0.0, 1)),
                encode_attachment(1, 1, b"\x01" * 16))
        time.sleep(1.5)  # nothing may happen: time for the bridge to (wrongly) act
        log = br.stderr_text()
        for _key, _payload, _a, reason in bad:
            assert f": {reason}:" in log, (reason, log[-3000:])
        assert "in ROS domain 7; the bridge is in domain 0" in log, log[-2000:]
        for reason in ("wrong_hash", "no_attachment", "wrong_frame"):
            # (up to 10 s: in a clean-clone CI run, the suite's missions on both cores, the
            # robot's line came just after a 3 s wait)
            assert robot.wait_line(rf"^REJECT {reason} ", 10), robot.history
        # nothing else changed: the robot still stands where it stood, the UGV is still there
        after = gw.last_state("ugv1")
        assert after.t_ns > before.t_ns and after.status == before.status
        assert abs(after.lat - before.lat) < 1e-7 and abs(after.lon - before.lon) < 1e-7
        assert not [e for e in gw.presence("ugv1") if e[0] == "UgvLeft"]
        assert br.popen.poll() is None
        tok.undeclare()
    finally:
        r2.close()
        rig.close()
        close_gateway(gw)


@pytest.mark.timeout(60)
def test_odometry_stopping_is_a_lost_ugv(tmp_path) -> None:
    from tests.test_ugv_link import FIELD_ID, close_gateway, open_gateway

    rig = FaultRig(tmp_path, ugvs=("ugv1",))
    gw = open_gateway({"mode": "peer", "listen": [rig.z_ep]}, ["ugv1"])
    r2 = Ros2Rig(rig, ["ugv1"], tmp_path)
    try:
        br = r2.start_bridge(field_id=FIELD_ID)
        r2.start_robot("ugv1", ["--stop-odom-after", "3"])
        assert wait_for(lambda: gw.last_state("ugv1") is not None, 10), br.stderr_text()
        assert wait_for(lambda: any(k == "UgvLeft" for k, _ in gw.presence("ugv1")), 8)
        # the bridge drops the token before it logs why, and its stderr is read by a thread
        assert wait_for(lambda: "lost: no odometry for 1 s" in br.stderr_text(), 5), br.stderr_text()
        # the node is still in the graph: it is the odometry that made it lost
        assert any(parse_entity(k).node == "bt_navigator" for k in r2.graph())
    finally:
        r2.close()
        rig.close()
        close_gateway(gw)


def test_bridge_flags_are_checked(capsys: pytest.CaptureFixture[str]) -> None:
    from gateway.cli import main

    for flags, text in ((["--robot", "ugv1", "--map-origin", "91,0"], "out of range"),
                        (["--robot", "ugv1", "--map-origin", "1,2", "--domain-id", "300"],
                         "domain"),
                        (["--robot", "u*", "--map-origin", "1,2"], "--robot"),
                        (["--robot", "ugv1=/a b", "--map-origin", "1,2"], "not a valid ROS name"),
                        (["--robot", "a", "--robot", "a", "--map-origin", "1,2"], "once")):
        code = main(["ros2-bridge", "--field-id", "demo", *flags])
        err = capsys.readouterr().err
        assert code == 2 and text in err, (flags, err)
        assert len(err.strip().splitlines()) == 1, err

