"""The survey UAV on real autopilot firmware (issue #15, item 5).

ArduCopter 4.6.2 SITL and the PX4 v1.16 SIH quadcopter (``../shared/ardupilot-sitl/``,
``../shared/px4-sitl/``, or ``$FIELDGW_SITL_DIR``) each fly a takeoff while the gateway
listens to the autopilot's own telemetry (ArduCopter: SERIAL1 as a UDP client of the
gateway's port; PX4: its onboard/API link, UDP 14540+N). The truth is the autopilot's own
GLOBAL_POSITION_INT as a ground station on another link gets it; the gateway's recorded
``/uav/state`` must follow it, and the link must stay up while the autopilot's message ids that
the gateway does not know (PX4's EVENT and friends, ArduPilot's ardupilotmega messages) are
counted as ``unknown_msgid``. Then one mission on PX4: three mock UGVs, the real PX4 as the
UAV, and the companion (``fieldgw mock uav --companion``: same system id, component 191)
sending the machinery straight to the gateway, as docs/mavlink.md ("MAVLink routing and real
UAVs") says it must.

The decoder tests at the top run everywhere, on frames captured from both firmwares
(``tests/sitl_captures/``); the SITL tests skip, naming the path looked for, when a binary is
absent.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import random
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from adapters.events import LinkHealth, ObstacleTrack, UavState
from adapters.mavlink_codec import MavlinkDecoder, MavlinkEncoder, RawFrame
from gateway.cli.demo import px4_bindir
from planner.field import DEFAULT_ORIGIN, grid_field
from planner.geo import LocalFrame
from tests.procs import Proc, start, stop, wait_for
from tests.sitl import port_free, px4_ports, sitl_dir

os.environ.setdefault("MAVLINK20", "1")

#: one worker runs the firmware tests, in file order, on one PX4 instance (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("sitl_uav")

ROOT = Path(__file__).resolve().parent.parent
CAPTURES = Path(__file__).resolve().parent / "sitl_captures"
PX4_UNKNOWN = {8, 380, 410, 411, 436}     # LINK_NODE_STATUS .. CURRENT_MODE
AP_UNKNOWN = {152, 163, 164, 178, 193, 11030}   # MEMINFO, AHRS, SIMSTATE, AHRS2, EKF, ESC
HOME = (DEFAULT_ORIGIN[0] + 0.00005, DEFAULT_ORIGIN[1] + 0.00010, 10.0)   # on the demo field
TAKEOFF_M = 10.0
PX4_SPEED = 2
AP_SPEEDUP = 5


def _figure(name: str, value: object) -> None:
    print(f"FIGURE {name}: {value}")


def _capture(name: str) -> list[bytes]:
    lines = (CAPTURES / name).read_text(encoding="ascii").splitlines()
    return [bytes.fromhex(ln) for ln in lines if ln and not ln.startswith("#")]


def _msgid(frame: bytes) -> int:
    return frame[7] | (frame[8] << 8) | (frame[9] << 16)


# -- the decoder on captured frames (no firmware needed) ---------------------------------------


@pytest.mark.parametrize(("name", "sysid", "unknown"), [
    ("px4-1.16-sih-onboard.hex", 8, PX4_UNKNOWN),
    ("arducopter-4.6.2-serial1.hex", 1, AP_UNKNOWN)])
def test_captured_autopilot_traffic_unknown_ids_counted_link_up(name: str, sysid: int,
                                                                 unknown: set[int]) -> None:
    """Every frame a real autopilot sent is accepted or, for a message id in no dialect the
    gateway knows, counted under its id and skipped; nothing else is rejected, the link comes
    up, the position decodes, and a detection right behind an unknown frame (in the same
    datagram, or next in a byte stream) still decodes."""
    dgs = _capture(name)
    ids = {_msgid(d) for d in dgs}
    assert unknown <= ids
    hot = MavlinkEncoder(sysid, 191).hotspot(5, HOME[0], HOME[1], 2.0, 1.0)
    for mode in ("datagram", "one datagram", "stream"):
        dec = MavlinkDecoder(LocalFrame(HOME[0], HOME[1]), uav_sysid=sysid)
        if mode == "datagram":
            evs = [e for d in dgs for e in dec.receive_datagram(d, 1)]
        elif mode == "one datagram":
            evs = dec.receive_datagram(b"".join(d + hot for d in dgs), 1)
        else:
            blob = b"".join(d + hot for d in dgs)
            evs = [e for k in range(0, len(blob), 37) for e in dec.receive_stream(blob[k:k + 37], 1)]
        c = dec.counters()
        assert set(dec.unknown_ids) == unknown, (mode, dec.unknown_ids)
        assert c["unknown_msgid"] == len(unknown), (mode, c)
        assert {k: v for k, v in c.items() if v and k not in ("accepted", "unknown_msgid")} == {}
        n_hot = 0 if mode == "datagram" else len(dgs)
        assert c["accepted"] == len(dgs) - len(unknown) + n_hot, (mode, c)
        assert dec.link.up and any(isinstance(e, LinkHealth) and e.up for e in evs)
        assert any(isinstance(e, UavState) for e in evs)
        assert sum(type(e).__name__ == "Hotspot" for e in evs) == n_hot, mode


def test_position_from_the_autopilot_detections_from_the_companion() -> None:
    """Same system id: GLOBAL_POSITION_INT only from the autopilot (component 1), the
    companion's is ``wrong_compid``; detections from any component; a companion's HEARTBEAT
    keeps an up link up but does not bring it up; ``autopilot_compid=0`` takes any."""
    frame = LocalFrame(HOME[0], HOME[1])
    ap, comp = MavlinkEncoder(1, 1), MavlinkEncoder(1, 191)
    dec = MavlinkDecoder(frame, uav_sysid=1)
    hb_comp = comp.heartbeat(18, 8, 0, 0, 4)
    assert [type(e).__name__ for e in dec.receive_datagram(hb_comp, 1)] == ["RawFrame"]
    assert not dec.link.up
    pos = comp.global_position_int(HOME[0], HOME[1], 30, 20)
    assert [type(e).__name__ for e in dec.receive_datagram(pos, 2)] == ["RawFrame"]
    assert dec.counters()["wrong_compid"] == 1
    assert [type(e).__name__ for e in dec.receive_datagram(ap.heartbeat(), 3)] == \
        ["RawFrame", "LinkHealth"]
    ev = dec.receive_datagram(ap.global_position_int(HOME[0], HOME[1], 30, 20), 4)
    assert isinstance(ev[-1], UavState)
    trk = dec.receive_datagram(comp.adsb_vehicle(77, HOME[0], HOME[1], 0, 1.0, 0.0), 5)
    assert isinstance(trk[-1], ObstacleTrack) and trk[-1].track_id == 77
    assert isinstance(trk[0], RawFrame) and trk[0].compid == 191
    # the companion's heartbeats keep the link up while the autopilot's are lost
    t = 5
    for _ in range(12):
        t += 1_000_000_000
        dec.receive_datagram(hb_comp, t)
        assert dec.tick(t) == []
    assert dec.tick(t + 6_000_000_000)[0].up is False
    any_comp = MavlinkDecoder(frame, uav_sysid=1, autopilot_compid=0)
    assert isinstance(any_comp.receive_datagram(pos, 1)[-1], UavState)


def test_unknown_ids_logged_once_each_and_bounded(caplog: pytest.LogCaptureFixture) -> None:
    """A real autopilot sends unknown ids all the time: one INFO line per new id, no
    warnings; a sender of random ids grows the per-id table to 64 at most."""
    ev = _capture("px4-1.16-sih-onboard.hex")
    event = next(d for d in ev if _msgid(d) == 410)
    dec = MavlinkDecoder(LocalFrame(HOME[0], HOME[1]), uav_sysid=8)
    with caplog.at_level(logging.INFO, logger="adapters.mavlink_codec"):
        for k in range(500):
            dec.receive_datagram(event, k)
    lines = [r for r in caplog.records if "410" in r.getMessage()]
    assert len(lines) == 1 and lines[0].levelno == logging.INFO
    assert dec.unknown_ids[410] == 500 and dec.counters()["unknown_msgid"] == 500
    for i in range(200):
        b = bytearray(event)
        b[7:10] = (60000 + i).to_bytes(3, "little")
        dec.receive_datagram(bytes(b), 1)
    assert len(dec.unknown_ids) <= 65 and dec.unknown_ids[-1] == 200 - 63


def test_companion_sends_detections_not_the_uav_state() -> None:
    """The companion's frames: its own HEARTBEAT (onboard controller, component 191), the
    scenario's machinery and mud; never a GLOBAL_POSITION_INT nor an autopilot HEARTBEAT."""
    from planner.scenario import load_scenario, resolve
    from sitl_mocks.companion import Companion
    from sitl_mocks.uav import MockUavConfig

    f = grid_field(4, 4, 10, 2, 1, DEFAULT_ORIGIN)
    c = Companion(f, resolve(load_scenario("regular"), f),
                  MockUavConfig(sysid=3, compid=191, time_scale=8.0))
    frames = [fr for k in range(300) for fr in c.frames_due(k * 0.01)]
    dec = MavlinkDecoder(f.frame, uav_sysid=3, max_obstacle_speed_mps=15.0 * 8)
    evs = [e for fr in frames for e in dec.receive_datagram(fr, 1)]
    raw = [e for e in evs if isinstance(e, RawFrame)]
    assert {(r.sysid, r.compid) for r in raw} == {(3, 191)}
    assert 33 not in {r.msgid for r in raw}
    hb = [r for r in raw if r.msgid == 0]
    assert len(hb) == 3 and all(r.data[10 + 4] == 18 and r.data[10 + 5] == 8 for r in hb)
    assert any(isinstance(e, ObstacleTrack) for e in evs)
    assert not dec.link.up                    # a companion alone is not the autopilot


# -- the firmware ------------------------------------------------------------------------------


def _sitl_path(sub: str, rel: str) -> Path:
    return sitl_dir(sub) / rel


def _ap_instance() -> int:
    first = random.randrange(10, 60)
    for n in [*range(first, 60), *range(1, first)]:
        if all(port_free(5760 + 10 * n + k, socket.SOCK_STREAM) for k in (0, 2, 3)) and \
                all(port_free(p) for p in (5501 + 10 * n, 9005 + 10 * n, 9002 + 10 * n)):
            return n
    raise RuntimeError("no free ArduPilot SITL instance number (ports 5760+10N)")


@dataclass
class Truth:
    """A pymavlink ground station on another link of the autopilot: its own
    GLOBAL_POSITION_INT, with the wall time (ns) each came, and commands."""

    mav: Any
    target: int
    pos: list[tuple[int, float, float, float]] = field(default_factory=list)  # t, lat, lon, alt
    armed: bool = False
    gps3: bool = False
    acks: list[tuple[int, int]] = field(default_factory=list)
    texts: list[str] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        while not self.done.is_set():
            try:
                m = self.mav.recv_match(blocking=True, timeout=0.1)
            except OSError:
                return
            if m is None or m.get_srcSystem() != self.target or m.get_srcComponent() != 1:
                continue
            t = m.get_type()
            if t == "GLOBAL_POSITION_INT" and (m.lat, m.lon) != (0, 0):
                self.pos.append((time.time_ns(), m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3))
            elif t == "HEARTBEAT":
                self.armed = bool(m.base_mode & 128)
            elif t == "GPS_RAW_INT":
                self.gps3 = self.gps3 or m.fix_type >= 3
            elif t == "COMMAND_ACK":
                self.acks.append((int(m.command), int(m.result)))
            elif t == "STATUSTEXT":
                self.texts.append(str(m.text))

    def command(self, cmd: int, *params: float) -> None:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.mav.mav.command_long_send(self.target, 1, cmd, 0, *p)

    def close(self) -> None:
        self.done.set()
        self.mav.close()


def _open_truth(url: str, target: int, hello: bool) -> tuple[Truth, threading.Thread]:
    from pymavlink import mavutil

    mav = mavutil.mavlink_connection(url, source_system=255, source_component=190)
    if hello:
        mav.mav.heartbeat_send(6, 8, 0, 0, 4)
    tr = Truth(mav, target)
    th = threading.Thread(target=tr.run, daemon=True)
    th.start()
    return tr, th


def _take_off(tr: Truth, arm_ready: Callable[[], bool], takeoff: Callable[[], None],
              timeout_s: float) -> float:
    """Arm (retried once a second after ``arm_ready``) and take off; returns the time."""
    from pymavlink import mavutil

    mv = mavutil.mavlink
    deadline = time.monotonic() + timeout_s
    t0 = time.monotonic()
    while not tr.armed:
        assert time.monotonic() < deadline, ("not armed", tr.texts[-8:], tr.acks[-5:])
        if arm_ready():
            tr.command(mv.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        time.sleep(1.0)  # a few autopilot frames with the gateway listening
    takeoff()
    return time.monotonic() - t0


def _follows(rec_states: list[tuple[int, dict[str, Any]]], truth: Truth,
             what: str) -> dict[str, float]:
    """The gateway's recorded UAV states against the autopilot's own positions of the
    same moment (nearest in wall time): horizontal and vertical errors, the climb seen."""
    import bisect

    ts = [p[0] for p in truth.pos]
    frame = LocalFrame(HOME[0], HOME[1])
    dh, dv = [], []
    for t, s in rec_states:
        i = bisect.bisect_left(ts, t)
        cands = [j for j in (i - 1, i) if 0 <= j < len(ts)]
        j = min(cands, key=lambda k: abs(ts[k] - t))
        if abs(ts[j] - t) > 100_000_000:
            continue
        _t, lat, lon, alt = truth.pos[j]
        x0, y0 = frame.to_enu(lat, lon)
        x1, y1 = frame.to_enu(s["lat_deg"], s["lon_deg"])
        dh.append(math.hypot(float(x1) - float(x0), float(y1) - float(y0)))
        dv.append(abs(s["alt_m"] - alt))
    assert len(dh) > 20, (what, len(dh), len(rec_states), len(truth.pos))
    dh.sort()
    dv.sort()
    alts = [s["alt_m"] for _t, s in rec_states]
    out = {"states": len(rec_states), "compared": len(dh),
           "p95_horizontal_m": round(dh[int(0.95 * (len(dh) - 1))], 3),
           "p95_vertical_m": round(dv[int(0.95 * (len(dv) - 1))], 3),
           "climb_m": round(max(alts) - min(alts), 2)}
    _figure(f"{what}: gateway /uav/state vs the autopilot's own GLOBAL_POSITION_INT", out)
    return out


def _uav_states(rec: Any, sysid: int) -> list[tuple[int, dict[str, Any]]]:
    out = []
    for m in rec.topic("/uav/state"):
        d = m.json()
        if d.get("type") == "UavState":
            assert d["sysid"] == sysid
            out.append((m.t_ns, d))
    return out


FIELD_IDS = {52500, 52501, 52502, 52503}


class RoutingProbe:
    """A companion (the UAV's system id, component 191) talking to the autopilot, not to the
    gateway: HEARTBEAT, ADSB_VEHICLE, CAMERA_TRACKING_GEO_STATUS and one of each ``field``
    message every 0.2 s, from a thread. What the autopilot forwards to the gateway's link
    shows in the gateway's recording (docs/mavlink.md, "MAVLink routing and real UAVs")."""

    def __init__(self, sock: socket.socket, target: tuple[str, int], sysid: int) -> None:
        self.sock, self.target = sock, target
        self.enc = MavlinkEncoder(sysid, 191)
        self.rounds = 0
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        e, (lat, lon) = self.enc, HOME[:2]
        box = [(lat, lon), (lat, lon + 1e-5), (lat + 1e-5, lon + 1e-5), (lat + 1e-5, lon)]
        while not self.done.is_set():
            for fr in (e.heartbeat(18, 8, 0, 0, 4), e.adsb_vehicle(4242, lat, lon, 0, 0.5, 0.0),
                       e.camera_tracking_geo_status(1, lat, lon, 0, 0.5, 0.0),
                       e.terrain_patch(7, lat, lon, 3.0, 2.0), e.row_box(3, box),
                       e.hotspot(2, lat, lon, 3.0, 5.0), e.survey_status(1, 10, 3, False)):
                with contextlib.suppress(OSError):      # nobody there yet (ICMP)
                    self.sock.sendto(fr, self.target)
            self.rounds += 1
            self.done.wait(0.2)

    def close(self) -> int:
        self.done.set()
        self.thread.join(2)
        self.sock.close()
        return self.rounds


def _forwarded(rec: Any, sysid: int, rounds: int, what: str) -> dict[int, int]:
    """The probe's frames the gateway got through the autopilot: common ones, never the
    ``field`` dialect."""
    got: dict[int, int] = {}
    for m in rec.topic("/mavlink/in"):
        d = m.data
        if d[:1] == b"\xfd" and (d[5], d[6]) == (sysid, 191):
            got[_msgid(d)] = got.get(_msgid(d), 0) + 1
    _figure(f"{what}: the companion's frames forwarded to the gateway's link, of {rounds} "
            "of each sent", {k: got.get(k, 0) for k in (0, 246, 276, *sorted(FIELD_IDS))})
    assert rounds >= 5
    for k in (0, 246, 276):
        assert got.get(k, 0) >= rounds // 2, (what, k, got)
    assert not FIELD_IDS & set(got), (what, got)
    return got


def _stop_gateway(rig: Any) -> dict[str, Any]:
    import signal

    assert rig.gateway is not None
    rig.gateway.popen.send_signal(signal.SIGTERM)
    return dict(rig.result(30))


@dataclass
class Px4:
    proc: Proc
    instance: int
    workdir: Path

    @property
    def sysid(self) -> int:
        return self.instance + 1


@pytest.fixture(scope="module")
def px4(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Px4]:
    """One PX4 SIH quadcopter, on a free instance number (0..9), in its own folder."""
    binary = _sitl_path("px4-sitl", "bin/px4")
    etc = binary.parent.parent / "etc"
    if not (binary.is_file() and os.access(binary, os.X_OK) and etc.is_dir()):
        pytest.skip(f"PX4 SITL not found: no executable {binary} with {etc} (set "
                    "FIELDGW_SITL_DIR to the folder holding px4-sitl/)")
    root = tmp_path_factory.mktemp("px4")
    # px4 runs its modules as px4-<name> links to itself next to it: made here (a copy of
    # the shared folder may hold them as plain files)
    bindir = px4_bindir(binary, root)
    env = {**os.environ, "PX4_SYS_AUTOSTART": "10040", "PX4_PARAM_SDLOG_MODE": "-1",
           "PX4_HOME_LAT": str(HOME[0]), "PX4_HOME_LON": str(HOME[1]),
           "PX4_HOME_ALT": str(HOME[2])}
    if shutil.which("bc"):
        env["PX4_SIM_SPEED_FACTOR"] = str(PX4_SPEED)
    last = ""
    for n in random.sample(range(10), 10):
        if not all(port_free(p) for p in px4_ports(n)):
            continue
        wd = root / f"i{n}"
        wd.mkdir()
        try:
            proc = start([str(bindir / "px4"), "-d", "-i", str(n), "-w", str(wd), str(etc)],
                         r"Startup script returned successfully", 30, env=env)
        except RuntimeError as e:        # "PX4 server already running for instance N"
            last = str(e)[-300:]
            continue
        try:
            yield Px4(proc, n, wd)
        finally:
            stop(proc)
        return
    pytest.skip(f"no free PX4 instance number 0..9 ({last})")


def _px4_takeoff(px: Px4, truth: Truth) -> float:
    from pymavlink import mavutil

    mv = mavutil.mavlink
    return _take_off(truth, lambda: bool(truth.pos),
                     lambda: truth.command(mv.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan,
                                           math.nan, HOME[2] + TAKEOFF_M), 20)


@pytest.mark.timeout(60)
def test_px4_uav_state_follows_the_autopilot_link_up_unknown_ids_counted(
        px4: Px4, tmp_path: Path) -> None:
    from tests.fault_rig import FaultRig, Rec

    n = px4.instance
    with FaultRig(tmp_path, mavlink={"url": f"udpin:127.0.0.1:{14540 + n}",
                                     "uav_sysid": px4.sysid, "uav_timeout_s": 2.0},
                  max_duration_s=120) as rig:
        rig.start_gateway()
        truth, _th = _open_truth(f"udpout:127.0.0.1:{18570 + n}", px4.sysid, hello=True)
        probe = None
        try:
            t_arm = _px4_takeoff(px4, truth)
            psock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            psock.bind(("127.0.0.1", 0))
            probe = RoutingProbe(psock, ("127.0.0.1", 14280 + n), px4.sysid)   # payload link
            assert wait_for(lambda: bool(truth.pos) and truth.pos[-1][3] > HOME[2]
                            + TAKEOFF_M - 1.5, 25), (truth.pos[-1:], truth.texts[-5:])
            st = rig.status()
            rounds = probe.close()
            time.sleep(0.3)
            result = _stop_gateway(rig)
        finally:
            truth.close()
            if probe is not None:
                probe.close()
        rec = Rec(rig.recordings()[-1])
    _forwarded(rec, px4.sysid, rounds, "PX4 v1.16, payload link -> API/onboard link")
    _figure("PX4 armed after (s)", round(t_arm, 1))
    assert st["links"]["uav"] == "up", st["links"]
    health = [m.json() for m in rec.topic("/uav/state") if m.json().get("type") == "LinkHealth"]
    assert health and all(h["up"] for h in health), health       # never lost
    got = _follows(_uav_states(rec, px4.sysid), truth, "PX4 v1.16 SIH")
    assert got["p95_horizontal_m"] < 0.5 and got["p95_vertical_m"] < 0.5, got
    assert got["climb_m"] > TAKEOFF_M - 2, got
    flat = dict(_walk(result))
    _figure("PX4 run, gateway MAVLink counters", {k: v for k, v in flat.items()
                                                  if k.startswith("mavlink_") and v})
    assert flat.get("mavlink_rejected_unknown_msgid", 0) > 0, flat
    # (wrong_sysid: the autopilot forwards the ground station's frames, system 255)
    for k in ("bad_crc", "truncated", "wrong_compid"):
        assert flat.get(f"mavlink_rejected_{k}", 0) == 0, (k, flat)


def _walk(d: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(d, dict):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from _walk(v, prefix)
            else:
                yield str(k), v


@pytest.mark.timeout(90)
def test_arducopter_uav_state_follows_the_autopilot(tmp_path: Path) -> None:
    from pymavlink import mavutil

    from tests.fault_rig import FaultRig, Rec

    binary = _sitl_path("ardupilot-sitl", "arducopter")
    parm = binary.parent / "copter.parm"
    if not (binary.is_file() and os.access(binary, os.X_OK) and parm.is_file()):
        pytest.skip(f"ArduCopter SITL not found: no executable {binary} with {parm} (set "
                    "FIELDGW_SITL_DIR to the folder holding ardupilot-sitl/)")
    mv = mavutil.mavlink
    with FaultRig(tmp_path, mavlink={"uav_timeout_s": 2.0}, max_duration_s=120) as rig:
        n = _ap_instance()
        wd = tmp_path / f"arducopter{n}"
        wd.mkdir()
        # the telemetry port's streams: GLOBAL_POSITION_INT is in SRn_POSITION (0 by default)
        extra = wd / "telemetry.parm"
        extra.write_text("SR1_POSITION 10\nSR1_EXTRA1 4\nSR1_EXT_STAT 2\n", encoding="ascii")
        rig.start_gateway()
        psock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        psock.bind(("127.0.0.1", 0))
        psock.settimeout(10)
        cmd = ["stdbuf", "-oL", str(binary), "-S", "--model", "+", "--speedup", str(AP_SPEEDUP),
               "--defaults", f"{parm},{extra}", f"-I{n}", "--sysid", "1", "--home",
               f"{HOME[0]},{HOME[1]},{HOME[2]},0", "--wipe", "--serial0", "tcp:0",
               "--serial1", f"udpclient:127.0.0.1:{rig.mav_port}",
               "--serial2", f"udpclient:127.0.0.1:{psock.getsockname()[1]}"]
        sitl = subprocess.Popen(cmd, cwd=wd, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
        truth: Truth | None = None
        probe = None
        try:
            _d, ap_addr = psock.recvfrom(2048)       # SERIAL2 speaks first: its address
            probe = RoutingProbe(psock, ap_addr, 1)
            deadline = time.monotonic() + 10
            while truth is None:
                try:
                    truth, _th = _open_truth(f"tcp:127.0.0.1:{5760 + 10 * n}", 1, hello=False)
                except OSError:
                    assert time.monotonic() < deadline and sitl.poll() is None
                    time.sleep(0.2)
            tr = truth
            for msg_id, hz in ((33, 10), (24, 2)):
                tr.command(mv.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            assert wait_for(lambda: tr.gps3, 30), tr.texts[-5:]
            tr.command(mv.MAV_CMD_DO_SET_MODE, mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)  # GUIDED
            t_arm = _take_off(tr, lambda: any("EKF3 IMU0 is using GPS" in t for t in tr.texts)
                              or len(tr.pos) > 50,
                              lambda: tr.command(mv.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
                                                 TAKEOFF_M), 45)
            assert wait_for(lambda: tr.pos[-1][3] > HOME[2] + TAKEOFF_M - 1.5, 20), (
                tr.pos[-1:], tr.texts[-5:], tr.acks[-5:])
            rounds = probe.close()
            time.sleep(0.3)
            st = rig.status()
            result = _stop_gateway(rig)
        finally:
            if truth is not None:
                truth.close()
            if probe is not None:
                probe.close()
            psock.close()
            from tests.procs import stop_popen
            stop_popen(sitl)  # type: ignore[arg-type]
        rec = Rec(rig.recordings()[-1])
    _forwarded(rec, 1, rounds, "ArduCopter 4.6.2, SERIAL2 -> SERIAL1")
    _figure(f"ArduCopter (speedup {AP_SPEEDUP}) armed after (s)", round(t_arm, 1))
    assert st["links"]["uav"] == "up", st["links"]
    health = [m.json() for m in rec.topic("/uav/state") if m.json().get("type") == "LinkHealth"]
    assert health and all(h["up"] for h in health), health
    got = _follows(_uav_states(rec, 1), tr, "ArduCopter 4.6.2")
    assert got["p95_horizontal_m"] < 0.5 and got["p95_vertical_m"] < 0.5, got
    assert got["climb_m"] > TAKEOFF_M - 2, got
    flat = dict(_walk(result))
    _figure("ArduCopter run, gateway MAVLink counters", {k: v for k, v in flat.items()
                                                         if k.startswith("mavlink_") and v})
    assert flat.get("mavlink_rejected_unknown_msgid", 0) > 0, flat
    # (wrong_sysid: the autopilot forwards the ground station's frames, system 255)
    for k in ("bad_crc", "truncated", "wrong_compid"):
        assert flat.get(f"mavlink_rejected_{k}", 0) == 0, (k, flat)


@pytest.mark.timeout(120)
def test_mission_with_px4_as_the_uav_and_the_companion_s_machinery(px4: Px4,
                                                                   tmp_path: Path) -> None:
    """The demo mission (3 mock UGVs, the ``regular`` machinery) with the real PX4 as the
    UAV and the companion, same system id, component 191, sending the machinery straight to
    the gateway's port: covered, every machine report from the companion, the UAV's state
    from the autopilot, the link never lost."""
    from tests.fault_rig import CMD, FaultRig, Rec

    n, speedup = px4.instance, 8.0
    port = 14540 + n
    with FaultRig(tmp_path, scenario="regular", speedup=speedup, max_duration_s=90,
                  mavlink={"url": f"udpin:127.0.0.1:{port}", "uav_sysid": px4.sysid}) as rig:
        rig.start_gateway()
        rig.start_ugvs()
        rig._start(CMD + ["mock", "uav", "--companion", "--sysid", str(px4.sysid),
                          "--mavlink", f"udpout:127.0.0.1:{port}", "--field",
                          str(rig.field_path), "--scenario", "regular", "--time-scale",
                          str(speedup)])
        result = rig.result(110)
        rec = Rec(rig.recordings()[-1])
    _figure("PX4 + companion mission", {k: result.get(k) for k in
                                        ("reason", "covered_fraction", "steps", "distance_m")})
    assert result["reason"] == "covered" and result["exit_code"] == 0, result
    assert float(result["covered_fraction"]) == 1.0
    raw = [m.data for m in rec.topic("/mavlink/in")]
    by = {}
    for d in raw:
        if d[:1] == b"\xfd":
            by.setdefault(_msgid(d), set()).add((d[5], d[6]))
    assert by.get(246) == {(px4.sysid, 191)}, by.get(246)          # machinery: the companion
    assert by.get(33) == {(px4.sysid, 1)}, by.get(33)              # position: the autopilot
    assert (px4.sysid, 191) in by[0] and (px4.sysid, 1) in by[0]
    tracks = [m.json() for m in rec.topic("/obstacles") if m.json().get("type") == "ObstacleTrack"]
    assert tracks, "no machinery reached the planner"
    health = [m.json() for m in rec.topic("/uav/state") if m.json().get("type") == "LinkHealth"]
    assert health and all(h["up"] for h in health), health
    assert _uav_states(rec, px4.sysid)
    flat = dict(_walk(result))
    _figure("PX4 + companion mission, gateway MAVLink counters",
            {k: v for k, v in flat.items() if k.startswith("mavlink_") and v})
    assert flat.get("mavlink_rejected_unknown_msgid", 0) > 0
    assert flat.get("mavlink_rejected_wrong_compid", 0) == 0
