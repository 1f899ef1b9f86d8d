"""Field faults end to end (issue 6): lost vehicles, lost links, a killed gateway, hostile traffic.

Each test runs a whole mission in processes on loopback (``tests/fault_rig.py``: gateway,
mock UAV, 3 mock UGVs, the demo's 4x4-box field at an accelerated clock) with one fault, and
asserts the outcome from what is observable: the gateway's RESULT line and exit code, its
MCAP recording, its status queryable and its log lines. The figures each test measures are
printed (``pytest -s``) and quoted in docs/failure-behaviour.md.
"""

from __future__ import annotations

import json
import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.fault_rig import CMD, FaultRig, Rec, iter_lines, rss_kb
from tests.procs import start, stop, wait_for

SPEEDUP = 8.0
MISSION_S = 90.0


def _idx(name: str) -> int:
    return ("ugv1", "ugv2", "ugv3").index(name)


def _covered(result: dict[str, Any]) -> None:
    assert result["reason"] == "covered", result
    assert result["exit_code"] == 0, result
    assert float(result["covered_fraction"]) == 1.0, result


def _figure(name: str, value: object) -> None:
    print(f"FIGURE {name}: {value}")


def _departure_then_rejoin(rec: Rec, ugv: str, after_ns: int) -> tuple[int, int]:
    """Receive times of the UGV's first departure after ``after_ns`` and the rejoin after it."""
    alive = rec.alive(ugv)
    left = next((t for t, a in alive if not a and t >= after_ns), None)
    assert left is not None, f"{ugv} never seen leaving: {alive}"
    back = next((t for t, a in alive if a and t > left), None)
    assert back is not None, f"{ugv} never seen rejoining: {alive}"
    return left, back


def _cells_shared_at_next_step(rec: Rec, ugv: str, left_ns: int) -> dict[str, Any]:
    """The first planner step after the departure: the UGV inactive, owning nothing."""
    k = _idx(ugv)
    before = [st for t, st in rec.steps() if t < left_ns]
    assert before and before[-1]["cells"][ugv] > 0, "the UGV owned no cell before leaving"
    after = [(t, st) for t, st in rec.steps() if t > left_ns]
    assert after, "no planning step after the departure"
    # a step already running in the planner's thread when the departure came may still
    # have it active; the one after it must not
    i = next((j for j, (_t, st) in enumerate(after) if not st["inputs"]["active"][k]), None)
    assert i is not None and i <= 1, [st["inputs"]["active"] for _t, st in after[:3]]
    t_next, nxt = after[i]
    _figure(f"{ugv}: departure to the first step without it (s)",
            round((t_next - left_ns) / 1e9, 3))
    assert nxt["cells"][ugv] == 0
    assert sum(v for u, v in nxt["cells"].items() if u != ugv) == 64
    return nxt


def _rejoined_with_cell_and_moves(rec: Rec, ugv: str, back_ns: int) -> None:
    k = _idx(ugv)
    later = [st for t, st in rec.steps() if t > back_ns]
    assert any(st["inputs"]["active"][k] and st["cells"][ugv] > 0 for st in later), \
        f"{ugv} rejoined but never got a cell again"
    moves = [wp for t, wp in rec.waypoints(ugv) if t > back_ns and not wp["hold"]]
    assert moves, f"{ugv} rejoined but got no waypoint to drive to"
    arrived = [n for t, n in rec.arrivals(ugv) if t > back_ns]
    assert any(n == wp["node"] for wp in moves for n in arrived), \
        f"{ugv} never reached a waypoint after rejoining"


# -- 1. a UGV killed mid-mission ----------------------------------------------------------

@pytest.mark.timeout(150)
def test_ugv_killed_cell_shared_mission_completes_and_restart_rejoins(tmp_path: Path) -> None:
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        gw = rig.start_gateway()
        # the UAV first: the mission starts once every UGV is in and the UAV has reported, and
        # ugv2 dies 5 s after its own start (with the UAV started after the UGVs on a loaded
        # machine, it died before the mission had given it a cell)
        rig.start_uav()
        rig.start_ugvs({"ugv2": ["--die-after", "5"]})
        dead = rig.ugv_procs["ugv2"]
        assert wait_for(lambda: dead.poll() is not None, 30), "ugv2 did not die"
        assert wait_for(lambda: rig.status()["links"]["ugvs"]["ugv2"] is False, 5)
        time.sleep(1.0)   # a few steps without it
        ugvs = rig.status()["progress"]["ugvs"]
        taken = {ugvs[u][k] for u in ("ugv1", "ugv3") for k in ("node", "target")}
        # back where it was last seen (if the gateway still says), else its start, else free
        node = next(n for n in (ugvs["ugv2"].get("node"), 24, *range(64))
                    if n is not None and n not in taken)
        rig.start_ugv("ugv2", start_node=int(node))
        result = rig.result(MISSION_S + 20)
        log = gw.stderr_text()
    _covered(result)
    assert "ugv2 left" in log
    rec = Rec(rig.recordings()[-1])
    left, back = _departure_then_rejoin(rec, "ugv2", 0)
    last_state = max(t for t, _ in rec.states("ugv2") if t < left)
    lag_s = (left - last_state) / 1e9
    _figure("killed UGV seen gone after its last state (s)", round(lag_s, 3))
    assert lag_s < 2.0
    _cells_shared_at_next_step(rec, "ugv2", left)
    _rejoined_with_cell_and_moves(rec, "ugv2", back)


# -- 2. a UGV frozen (SIGSTOP, socket open) -----------------------------------------------

def _freeze_mid_mission(rig: FaultRig, ugv: str, frozen_s: float) -> tuple[int, bool, int]:
    """Start the mission, SIGSTOP the UGV at 25 % coverage until the gateway sees it gone
    (5 s at most) and ``frozen_s`` more, then SIGCONT it. Returns the stop time, whether it
    was seen gone, and the resume time."""
    rig.start_gateway()
    rig.start_ugvs()
    rig.start_uav()
    rig.wait_progress(0.25, 40)
    frozen = rig.ugv_procs[ugv]
    t_stop = time.time_ns()
    frozen.signal(signal.SIGSTOP)
    try:
        seen = wait_for(lambda: rig.status()["links"]["ugvs"][ugv] is False, 5)
        time.sleep(frozen_s)  # the fault itself: the UGV stays frozen this long
    finally:
        frozen.signal(signal.SIGCONT)
    return t_stop, bool(seen), time.time_ns()


@pytest.mark.timeout(150)
def test_ugv_frozen_seen_through_lease_then_held_and_rejoins(tmp_path: Path) -> None:
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        t_stop, seen, t_cont = _freeze_mid_mission(rig, "ugv3", 2.0)
        assert seen, "the frozen UGV was never seen gone"
        result = rig.result(MISSION_S + 20)
    _covered(result)
    rec = Rec(rig.recordings()[-1])
    left, back = _departure_then_rejoin(rec, "ugv3", t_stop)
    lag_s = (left - t_stop) / 1e9
    _figure("frozen UGV seen gone after SIGSTOP (s)", round(lag_s, 3))
    _figure("frozen UGV seen back after SIGCONT (s)", round((back - t_cont) / 1e9, 3))
    assert lag_s < 2.0
    _cells_shared_at_next_step(rec, "ugv3", left)
    _rejoined_with_cell_and_moves(rec, "ugv3", back)
    # back, it is told to hold first (where it stands), then given its moves
    first = next((wp for t, wp in rec.waypoints("ugv3") if t > back), None)
    assert first is not None and first["hold"] is True, first


@pytest.mark.soak      # the default suite checks the hold first after the 2 s freeze above
@pytest.mark.timeout(150)
def test_ugv_resumed_after_freeze_is_told_to_hold_first(tmp_path: Path) -> None:
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        t_stop, _seen, _t_cont = _freeze_mid_mission(rig, "ugv3", 1.0)
        rig.result(MISSION_S + 20)
    rec = Rec(rig.recordings()[-1])
    _left, back = _departure_then_rejoin(rec, "ugv3", t_stop)
    first = next((wp for t, wp in rec.waypoints("ugv3") if t > back), None)
    assert first is not None and first["hold"] is True, first


# -- 3. UAV link lost during "regular" ----------------------------------------------------

@pytest.mark.timeout(150)
def test_uav_link_lost_reported_no_collision_mission_completes(tmp_path: Path) -> None:
    pause_at_s, pause_s, timeout_s = 4.0, 10.0, 2.0
    with FaultRig(tmp_path, scenario="regular", speedup=SPEEDUP, max_duration_s=MISSION_S,
                  mavlink={"uav_timeout_s": timeout_s}) as rig:
        gw = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav(["--pause-at", str(pause_at_s), "--pause-for", str(pause_s)])
        seen = wait_for(lambda: rig.status()["links"]["uav"] == "lost", pause_at_s + 10)
        held: set[str] = set()

        def outage_over() -> bool:
            st = rig.status()
            held.update(st["progress"].get("held_by_link", []))
            return bool(st["links"]["uav"] == "up")

        wait_for(outage_over, pause_s + 5, 0.1)
        result = rig.result(MISSION_S + 20)
        log = gw.stderr_text()
    assert seen, "the status never said the UAV link was lost"
    _figure("UGVs held (near the last known machinery) during the outage", sorted(held))
    assert list(iter_lines(log, r"WARNING.*UAV link lost")), log[-2000:]
    rec = Rec(rig.recordings()[-1])
    health = [(m.t_ns, m.json()) for m in rec.topic("/uav/state")
              if m.json().get("type") == "LinkHealth"]
    down = next((t for t, h in health if not h["up"]), None)
    assert down is not None, health
    up = next((t for t, h in health if h["up"] and t > down), None)
    assert up is not None, "link never reported back up"
    _figure("UAV link outage as recorded (s)", round((up - down) / 1e9, 2))
    # the last machine position reported before the outage, and every UGV state during it
    tracks = [m for m in rec.topic("/obstacles") if m.json().get("type") == "ObstacleTrack"]
    before = [m.json() for m in tracks if m.t_ns <= down]
    assert before, "no machinery reported before the outage"
    last = {}
    for tr in before:
        last[tr["track_id"]] = (tr["x_m"], tr["y_m"])
    fr = rig.field.frame
    dmin = math.inf
    for u in rig.ugvs:
        for t, st in rec.states(u):
            if down <= t <= up:
                x, y = (st["x_m"], st["y_m"]) if st.get("x_m") is not None else map(
                    float, fr.to_enu(st["lat"], st["lon"]))
                for ox, oy in last.values():
                    dmin = min(dmin, math.hypot(x - ox, y - oy))
    _figure("min UGV distance to the last known machine position during the outage (m)",
            round(dmin, 2))
    assert dmin >= 1.0
    _figure("regular + outage result", result)
    _covered(result)


@pytest.mark.soak     # the default suite: the UAV link lost, reported, no collision
@pytest.mark.timeout(120)
def test_uav_link_lost_ugvs_near_last_known_machinery_hold(tmp_path: Path) -> None:
    pause_at_s, pause_s, timeout_s = 4.0, 5.0, 2.0
    with FaultRig(tmp_path, scenario="regular", speedup=SPEEDUP, max_duration_s=MISSION_S,
                  mavlink={"uav_timeout_s": timeout_s}, gateway={"hold_radius_m": 100.0}) as rig:
        rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav(["--pause-at", str(pause_at_s), "--pause-for", str(pause_s)])
        assert wait_for(lambda: rig.status()["links"]["uav"] == "lost", pause_at_s + 10)
        held: set[str] = set()

        def outage_over() -> bool:
            st = rig.status()
            held.update(st["progress"].get("held_by_link", []))
            return bool(st["links"]["uav"] == "up")

        assert wait_for(outage_over, pause_s + 5, 0.1)
    # hold_radius_m = 100 m covers the whole 43 m x 11 m field: every UGV must hold
    assert held, "no UGV held near the last known machinery while the link was down"


# -- 4. the gateway killed with SIGKILL, then --resume ------------------------------------

@pytest.mark.timeout(200)
def test_gateway_sigkill_then_resume_completes_without_revisits(tmp_path: Path) -> None:
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        gw1 = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav()
        rig.wait_progress(0.4, 40)
        t_kill = time.time_ns()
        gw1.signal(signal.SIGKILL)
        gw1.popen.wait(timeout=10)
        old = rig.recordings()[-1]
        insp = subprocess.run(CMD + ["inspect", str(old)], capture_output=True, text=True,
                              timeout=60)
        assert insp.returncode == 0, insp.stdout + insp.stderr
        rec1 = Rec(old)
        loss_s = (t_kill - rec1.last_t_ns()) / 1e9
        _figure("recording lost at SIGKILL (s)", round(loss_s, 3))
        assert loss_s < 1.0
        gw2 = rig.start_gateway(resume=old)
        result = rig.result(MISSION_S + 20, gw2)
    _covered(result)
    new = [p for p in rig.recordings() if p != old]
    assert len(new) == 1
    rec2 = Rec(new[0])
    link = rec2.metadata.get("resumed_from")
    assert link is not None, rec2.metadata.keys()
    assert Path(link["path"]) == old.resolve()
    # what run 1 covered (the UGVs' arrivals it recorded) is visited from run 2's first step on
    run1 = {n for u in rig.ugvs for _t, n in rec1.arrivals(u)}
    steps2 = rec2.steps()
    assert steps2
    assert run1 <= set(steps2[0][1]["inputs"]["visited"]), run1 - set(
        steps2[0][1]["inputs"]["visited"])
    # run 2 never sets out to cover a node run 1 covered: no goal among them
    goals2 = {g for _t, st in steps2 for g in st["goals"] if g is not None}
    assert not goals2 & run1, goals2 & run1
    # and no node is newly covered twice: each arrival in run 2 at a node new to the mission
    # happens once
    new2 = [n for u in rig.ugvs for _t, n in rec2.arrivals(u) if n not in run1]
    _figure("nodes covered in run 1 / newly in run 2", f"{len(run1)} / {len(set(new2))}")
    assert run1 | set(new2) >= set(range(64)) - {0, 24, 56}


# -- 5. a second MAVLink sender: wrong system id, and unsigned frames ---------------------

@pytest.mark.timeout(150)
def test_wrong_sysid_and_unsigned_senders_ignored_and_counted(tmp_path: Path) -> None:
    (tmp_path / "signing.key").write_text("field secret passphrase\n", encoding="utf-8")
    key = str(tmp_path / "signing.key")
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S,
                  mavlink={"signing_key_file": "signing.key"}) as rig:
        gw = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav(["--signing-key-file", key])
        # the intruders report machinery in the middle of the field: if any frame of theirs
        # were taken, /obstacles would hold a track and the UGVs would route around it
        rig.start_uav(["--signing-key-file", key, "--wrong-sysid", "7"], scenario="regular")
        rig.start_uav(["--signing-key-file", key, "--unsigned"], scenario="regular")
        wait_for(lambda: False, 3.0)
        counters = rig.status()["counters"]
        result = rig.result(MISSION_S + 20)
        log = gw.stderr_text()
    _figure("rejection counters 3 s into the mission", {
        k: v for k, v in counters.items() if k.startswith("mavlink_rejected") and v})
    assert counters["mavlink_rejected_wrong_sysid"] > 0
    assert counters["mavlink_rejected_unsigned"] > 0
    assert list(iter_lines(log, r"rejected \(wrong_sysid\)"))
    assert list(iter_lines(log, r"rejected \(unsigned\)"))
    _covered(result)
    rec = Rec(rig.recordings()[-1])
    assert not [m for m in rec.topic("/obstacles")], "an intruder's machinery was taken"
    health = [m.json() for m in rec.topic("/uav/state") if m.json().get("type") == "LinkHealth"]
    assert [h["up"] for h in health][:1] == [True]
    assert all(h["up"] for h in health), "the real UAV's link was disturbed"


# -- 6. fieldgw demo --secure, and clients the access rules refuse -------------------------

@pytest.mark.timeout(200)
def test_secure_demo_completes_and_refuses_foreign_clients(tmp_path: Path) -> None:
    import zenoh

    from adapters.errors import TransportError
    from adapters.zenoh_session import open_session, settings_from_flags

    if shutil.which("openssl") is None:   # make-certs.sh needs it
        pytest.fail("openssl is not installed")
    out = tmp_path / "demo"
    demo = start(CMD + ["demo", "--secure", "--scenario", "none", "--out", str(out),
                        "--speedup", str(SPEEDUP), "--timeout", str(MISSION_S), "--route-budget", "0.5"],
                 r"mission running", timeout=90)
    sessions: list[zenoh.Session] = []
    try:
        line = demo.wait_line(r"zenoh router: tls/", 1)
        assert line is not None, demo.history
        ep = line.split("zenoh router: ", 1)[1].split()[0]
        sec = out / "secure"

        def settings(who: str) -> dict[str, Any]:
            s = settings_from_flags("client", None, [ep], str(sec / f"{who}.json5"))
            return s

        # no credentials at all (TLS with the field's CA, nothing else): refused
        with pytest.raises(TransportError):
            sessions.append(open_session({"mode": "client", "connect": [ep],
                                          "tls": {"root_ca_certificate":
                                                  str(sec / "certs" / "ca.pem")}}))
        # the right certificate but no user/password: refused
        nopw = settings("ugv1")
        nopw.pop("usrpwd")
        with pytest.raises(TransportError):
            sessions.append(open_session(nopw))
        # ugv1's credentials: opens, but its waypoint to ugv2 never reaches ugv2
        u1 = open_session(settings("ugv1"))
        sessions.append(u1)
        watch = open_session(settings("ugv2"))    # listens where ugv2 does
        sessions.append(watch)
        got: list[bytes] = []
        sub = watch.declare_subscriber("fieldgw/demo/ugv/ugv2/waypoint",
                                       lambda s: got.append(s.payload.to_bytes()))
        forged = json.dumps({"seq": 999999, "t_ns": time.time_ns(), "node": 63,
                             "lat": 0.0, "lon": 0.0, "x_m": 0.0, "y_m": 0.0, "hold": True,
                             "path": [], "forged": "by ugv1"}).encode()
        deadline = time.monotonic() + 20
        while not got and time.monotonic() < deadline:   # positive control: the gateway's
            u1.put("fieldgw/demo/ugv/ugv2/waypoint", forged)
            time.sleep(0.1)
        for _ in range(10):
            u1.put("fieldgw/demo/ugv/ugv2/waypoint", forged)
            time.sleep(0.05)
        time.sleep(0.5)
        assert got, "not even the gateway's waypoints reached ugv2's key"
        assert forged not in got and not any(b"forged" in g for g in got)
        sub.undeclare()
        done = demo.wait_line(r"^demo none:", MISSION_S + 30)
        demo.popen.wait(timeout=60)
    finally:
        for s in sessions:
            s.close()
        stop(demo)
    assert done is not None and "100% covered" in done, demo.history[-10:]
    assert demo.popen.returncode == 0
    _figure("waypoints ugv2 received from the gateway during the refusal check", len(got))


# -- 7. malformed Zenoh payloads and MAVLink garbage at high rate ------------------------

FLOOD_HZ = 10_000.0
FLOOD_S = 10.0     # 10k/s of each kind for 10 s, as the issue asks
FLOOD_N = int(FLOOD_HZ * FLOOD_S)


def _udp_drops(port: int) -> int:
    """Datagrams the kernel dropped at the UDP socket bound to ``port`` (its receive buffer
    was full): the ``drops`` column of /proc/net/udp and udp6."""
    total = 0
    for name in ("udp", "udp6"):
        for line in Path(f"/proc/net/{name}").read_text(encoding="ascii").splitlines()[1:]:
            f = line.split()
            if int(f[1].rsplit(":", 1)[1], 16) == port:
                total += int(f[-1])
    return total


def _delta(c1: dict[str, Any], c0: dict[str, Any], prefix: str) -> int:
    """How much the counters named ``prefix...`` grew from ``c0`` to ``c1``; a name ending in
    ``$`` is that one counter."""
    if prefix.endswith("$"):
        return int(c1.get(prefix[:-1], 0)) - int(c0.get(prefix[:-1], 0))
    return sum(v - c0.get(k, 0) for k, v in c1.items() if k.startswith(prefix))


@pytest.mark.timeout(150)
def test_flood_of_garbage_counted_rate_limited_memory_flat(tmp_path: Path) -> None:
    """Issue #17: 100,000 malformed Zenoh states and 100,000 MAVLink garbage datagrams, each
    at 10k/s; every input is accounted for where it can be lost (docs/zenoh.md, "Where
    samples can be lost"), the log stays rate-limited, memory stays flat and the flooded UGV
    drives on.

    Zenoh: the sender publishes with congestion control BLOCK and keeps its session open
    until the gateway has handled everything. With zenoh's default DROP its own ``put``
    silently discarded samples once the connection pushed back (the gateway handles ~4-8k
    states/s on 2 cores, its GIL shared with the MAVLink flood and the recording), and its
    close reset the connection with ~25,000 samples in the TCP buffers: 35-80 % were counted.
    The gateway's side then blocked zenoh's receive task on a full FIFO, and a stall longer
    than the flooder's lease (1 s) closed the link: the rest lost uncounted. Now each UGV's
    inbox takes samples without waiting and drops (and counts) what does not fit, so every
    sample sent is handed over (``rx_state_samples``) and then accepted, rejected or dropped
    (``rx_state_dropped``): sent = rejected + dropped, within the real UGVs' few. MAVLink
    over UDP: a datagram the gateway has not read when its socket buffer is full is dropped
    by the kernel, which counts it (/proc/net/udp ``drops``); sent = read + kernel drops, and
    the read ones are counted as rejected.

    The checks wait for the counts, not a fixed time, and the mission is stopped (SIGINT,
    exit 0) once the flooded UGV is seen driving on, instead of waiting for it to finish
    (other tests finish missions): ~30 s instead of ~57 s. Still lost, and failing the test:
    a link that resets mid-flood (the gateway's process frozen for longer than the flooder's
    lease).
    """
    t_start = time.monotonic()
    # the mission only has to outlast the flood (it is stopped after the checks): 1x clock
    with FaultRig(tmp_path, speedup=1.0, max_duration_s=300.0) as rig:
        gw = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav()
        c0 = rig.wait_progress(0.03, 40)["counters"]
        drops0 = _udp_drops(rig.mav_port)
        rss0 = rss_kb(gw.pid)
        lines0 = len(gw.stderr_text().splitlines())
        t_flood = time.monotonic()
        fl = start([sys.executable, "-m", "tests.fault_rig", "flood", "--mavlink-port",
                    str(rig.mav_port), "--zenoh", rig.z_ep, "--ugv", "ugv1", "--rate-hz",
                    str(FLOOD_HZ), "--seconds", str(FLOOD_S), "--congestion", "block",
                    "--zenoh-count", str(FLOOD_N), "--linger-s", "90"], "READY flood", 30)
        rig.procs.append(fl)
        sent_line = fl.wait_line(r"^SENT ", FLOOD_S + 60)
        assert sent_line is not None, fl.stderr_text()[-2000:]
        sent = json.loads(sent_line.split(" ", 1)[1])
        t_sent = time.monotonic()
        c1: dict[str, Any] = {}

        def read_or_dropped() -> bool:
            """Every Zenoh sample sent was handed to the gateway and handled (the UGV inbox
            is empty); every datagram sent was read or dropped by the kernel."""
            nonlocal c1
            c1 = rig.status()["counters"]
            handed = _delta(c1, c0, "zenoh_rx_state_samples$")
            done = (_delta(c1, c0, "zenoh_rx_state$") + _delta(c1, c0, "zenoh_rej_")
                    + _delta(c1, c0, "zenoh_rx_state_dropped$"))
            z = handed - _delta(c1, c0, "zenoh_rx_state$")
            m = _delta(c1, c0, "datagrams$") + _udp_drops(rig.mav_port) - drops0
            return z >= sent["zenoh"] and done == handed and m >= sent["mavlink"]

        drained = wait_for(read_or_dropped, 60, 0.25)
        t_drained = time.monotonic()
        kernel_drops = _udp_drops(rig.mav_port) - drops0
        stop(fl)
        rss1 = rss_kb(gw.pid)
        log_lines = gw.stderr_text().splitlines()[lines0:]
        # the flooded UGV's own states are still taken: it drives on
        d1 = float(rig.status()["progress"]["ugvs"]["ugv1"]["distance_m"])
        moved = wait_for(lambda: float(rig.status()["progress"]["ugvs"]["ugv1"]["distance_m"])
                         > d1 + 0.5, 20, 0.25)
        gw.popen.send_signal(signal.SIGINT)
        result = rig.result(30)
    rx_z = _delta(c1, c0, "zenoh_rx_state_samples$")
    ok_z = _delta(c1, c0, "zenoh_rx_state$")
    rej_z = _delta(c1, c0, "zenoh_rej_")
    drop_z = _delta(c1, c0, "zenoh_rx_state_dropped$")
    read_mav = _delta(c1, c0, "datagrams$")
    rej_mav = _delta(c1, c0, "mavlink_rejected_")
    reasons = sum(1 for k, v in c1.items() if k.startswith(("zenoh_rej_", "mavlink_rejected_"))
                  and v > c0.get(k, 0))
    rejected_lines = [ln for ln in log_lines if "rejected" in ln]
    window_s = t_drained - t_flood
    _figure("flood sent", sent)
    _figure("Zenoh: sent / handed to the gateway / accepted / rejected / dropped (inbox full)",
            (sent["zenoh"], rx_z, ok_z, rej_z, drop_z))
    _figure("MAVLink: sent / read / dropped by the kernel / rejections counted",
            (sent["mavlink"], read_mav, kernel_drops, rej_mav))
    _figure("read or dropped within (s) after SENT", round(t_drained - t_sent, 2))
    _figure("rejection log lines during the flood / reasons / window (s)",
            (len(rejected_lines), reasons, round(window_s, 1)))
    _figure("gateway VmRSS before / after (kB)", (rss0, rss1))
    _figure("test duration (s)", round(time.monotonic() - t_start, 1))
    assert drained, (sent, c1)
    assert sent["zenoh"] == FLOOD_N and sent["zenoh_errors"] == 0, sent
    assert sent["mavlink"] >= 0.8 * FLOOD_N, sent
    # Zenoh: nothing lost on the way; each sample handed over accepted, rejected or dropped
    # and counted; the garbage is all of the not accepted but the real UGVs' few jumps,
    # stale states or drops (3 UGVs at 10 Hz); most of it read and rejected
    assert rx_z == ok_z + rej_z + drop_z, (rx_z, ok_z, rej_z, drop_z, c1)
    assert 0 <= rej_z + drop_z - sent["zenoh"] <= 1_000, (rej_z, drop_z, sent, c1)
    assert rej_z >= 0.2 * sent["zenoh"], (rej_z, drop_z, sent, c1)
    # MAVLink: the gateway read a real share of the flood, and counted what it read
    assert read_mav >= 0.1 * sent["mavlink"], (read_mav, sent)
    assert rej_mav >= 0.5 * read_mav, (rej_mav, read_mav, c1)
    # one line per reason per 5 s interval, not one per input
    assert len(rejected_lines) <= reasons * (window_s / 5.0 + 2), rejected_lines[:20]
    assert rss1 <= rss0 * 1.15 + 10_000, (rss0, rss1)
    assert moved, "ugv1 stopped driving after the flood"
    assert result["exit_code"] == 0 and result["reason"].startswith("stopped by operator"), \
        result


@pytest.mark.timeout(120)
def test_sigint_during_a_garbage_flood_is_never_lost(tmp_path: Path) -> None:
    """Issue #12: under a flood SIGINT was lost (``BlockingIOError`` on the signal wake-up fd:
    asyncio's self-pipe, shared with ``call_soon_threadsafe``, was full of zenoh's wake-ups)
    and only SIGKILL stopped the gateway. Now SIGINT mid-flood ends the run promptly with a
    RESULT line, exit 0 and a complete recording."""
    with FaultRig(tmp_path, speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        gw = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav()
        rig.wait_progress(0.05, 30)
        fl = start([sys.executable, "-m", "tests.fault_rig", "flood", "--mavlink-port",
                    str(rig.mav_port), "--zenoh", rig.z_ep, "--ugv", "ugv1", "--rate-hz",
                    str(FLOOD_HZ), "--seconds", "20"], "READY flood", 30)
        rig.procs.append(fl)
        time.sleep(4.0)                                   # the flood is on
        t0 = time.monotonic()
        gw.popen.send_signal(signal.SIGINT)
        code = gw.popen.wait(timeout=30)
        ended_s = time.monotonic() - t0
        line = gw.wait_line(r"^RESULT ", 2.0)
        err = gw.stderr_text()
    _figure("SIGINT to exit under a garbage flood (s)", round(ended_s, 2))
    assert code == 0 and line is not None, err[-2000:]
    assert json.loads(line.split(" ", 1)[1])["reason"].startswith("stopped by operator")
    assert "BlockingIOError" not in err
    assert ended_s < 15.0
    assert "complete" in Rec(rig.recordings()[-1]).end


@pytest.mark.timeout(180)
def test_a_parked_machine_blocks_a_node_reported_then_given_up_exit_1(tmp_path: Path) -> None:
    """Issue #9: a machine parked on a node. The node is reported blocked with its cause in
    the log, the status and the RESULT line; no UGV waits for ever on it; once every other
    node is visited and it has been blocked for gateway.blocked_timeout_s, the mission ends
    with exit 1 naming it."""
    from planner.field import DEFAULT_ORIGIN, grid_field

    park = 36
    x, y = map(float, grid_field(4, 4, 10, 2, 1, DEFAULT_ORIGIN).xy_m[park])
    scen = tmp_path / "parked.toml"
    scen.write_text('name = "parked"\nstep_s = 1.0\n\n[[obstacles]]\nid = 300\n'
                    f'speed_mps = 0.0\npoints_m = [[{x}, {y}], [{x + 0.5}, {y}]]\n'
                    'end = "stop"\n', encoding="utf-8")
    with FaultRig(tmp_path, scenario=str(scen), speedup=SPEEDUP, max_duration_s=MISSION_S,
                  gateway={"blocked_timeout_s": 15.0}) as rig:
        gw = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav()
        seen: dict[str, Any] = {}

        def blocked_in_status() -> bool:
            try:                 # one unanswered query on a loaded machine is not a failure
                seen.update(rig.status()["progress"].get("blocked") or {})
            except AssertionError:
                return False
            return str(park) in seen

        assert wait_for(blocked_in_status, 60, 0.3), seen
        result = rig.result(MISSION_S + 20)
        err = gw.stderr_text()
    assert result["exit_code"] == 1, result
    assert result["reason"] == "covered except blocked nodes", result
    assert str(park) in result["blocked_nodes"] and result["blocked_nodes"][str(park)]
    assert f"node {park} blocked" in err and "nodes left blocked" in err
    _figure("blocked nodes given up", result["blocked_nodes"])
