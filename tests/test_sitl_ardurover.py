"""``fieldgw ugv-bridge`` on the real ArduRover SITL firmware (issue #15, items 1-4).

One ArduRover 4.6.2 SITL instance (``../shared/ardupilot-sitl/`` or ``$FIELDGW_SITL_DIR``), at
``--speedup`` :data:`SPEEDUP`, in its own working directory, with a free instance number, is
shared by the tests of this module (in file order), with one Zenoh router, one bridge, and
the gateway's side played by this process (its waypoints and the UGV's states and token, on
plain Zenoh) plus a small process that holds the gateway's liveliness token (so that the
gateway can be frozen with SIGSTOP). The truth is read from the autopilot itself: a second
MAVLink connection (SERIAL1, TCP 5762+10N) as a ground station (system 255) watches its
HEARTBEAT, GPS_RAW_INT, EKF_STATUS_REPORT, GLOBAL_POSITION_INT and VFR_HUD, and switches its
mode as an operator would.

Skipped, with the path looked for, when the binary is absent.
"""

from __future__ import annotations

import math
import os
import random
import re
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.sitl import SITL_HINT, port_free, sitl_dir

os.environ.setdefault("MAVLINK20", "1")

#: one worker runs them all, in file order, on the one SITL instance (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("ardurover_sitl")

ROOT = Path(__file__).resolve().parent.parent
FIELD_ID = "sitl"
UGV = "ugv1"
SPEEDUP = 5
HOME = (52.0, 5.0)
SPEED_MPS = 2.0          # DO_CHANGE_SPEED (the defaults would drive at up to 5 m/s)
#: ``rover`` (car-like, ArduPilot's SITL default) or ``rover-skid`` (skid steering, turns on
#: the spot): FIELDGW_SITL_ROVER_MODEL=rover-skid runs the same tests on the other model
MODEL = os.environ.get("FIELDGW_SITL_ROVER_MODEL", "rover")
GUIDED, HOLD, MANUAL = 15, 4, 0


def _sitl_dir() -> Path:
    return sitl_dir("ardupilot-sitl")


def free_instance() -> int:
    """An instance number N whose ports (TCP 5760/5762/5763 + 10N, UDP 5501 + 10N and
    9005 + 10N) are free now; tried from a random start so parallel runs rarely meet."""
    first = random.randrange(10, 60)
    for n in [*range(first, 60), *range(1, first)]:
        tcp = [5760 + 10 * n, 5762 + 10 * n, 5763 + 10 * n]
        udp = [5501 + 10 * n, 9005 + 10 * n]
        if all(port_free(p, socket.SOCK_STREAM) for p in tcp) and \
                all(port_free(p, socket.SOCK_DGRAM) for p in udp):
            return n
    raise RuntimeError("no free ArduPilot SITL instance number (ports 5760+10N)")


# -- the autopilot's own telemetry, as a ground station sees it --------------------------------


@dataclass
class Observer:
    """A pymavlink ground station on SERIAL1: records what the autopilot says, with the time
    (``time.monotonic()``) each message came."""

    url: str
    mav: Any = None
    hb: list[tuple[float, int, bool]] = field(default_factory=list)     # (t, mode, armed)
    pos: list[tuple[float, float, float]] = field(default_factory=list)  # (t, lat, lon)
    speed: list[tuple[float, float]] = field(default_factory=list)      # (t, groundspeed)
    texts: list[tuple[float, str]] = field(default_factory=list)
    t_gps3: float | None = None
    t_ekf: float | None = None
    stop: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None

    def open(self, timeout_s: float = 10.0) -> None:
        from pymavlink import mavutil

        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.mav = mavutil.mavlink_connection(self.url, source_system=255,
                                                      source_component=190, retries=0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        # pymavlink would print and spin on a closed link (the autopilot killed): stop instead
        self.mav.handle_eof = self.mav.handle_disconnect = self.stop.set
        self.stop.clear()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        mv = mavutil.mavlink
        for msg_id, hz in ((33, 10), (24, 10), (193, 10), (74, 10)):   # POS, GPS, EKF, VFR_HUD
            self.mav.mav.command_long_send(1, 1, mv.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                           1e6 / hz, 0, 0, 0, 0, 0)

    def _run(self) -> None:
        from gateway.ugv.autopilot import EKF_BAD, EKF_NEEDED

        while not self.stop.is_set():
            try:
                m = self.mav.recv_match(blocking=True, timeout=0.1)
            except OSError:
                return
            if m is None or m.get_srcSystem() != 1:
                continue
            t, now = m.get_type(), time.monotonic()
            if t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.hb.append((now, int(m.custom_mode), bool(m.base_mode & 128)))
            elif t == "GLOBAL_POSITION_INT" and (m.lat, m.lon) != (0, 0):
                self.pos.append((now, m.lat / 1e7, m.lon / 1e7))
            elif t == "VFR_HUD":
                self.speed.append((now, float(m.groundspeed)))
            elif t == "GPS_RAW_INT" and m.fix_type >= 3 and self.t_gps3 is None:
                self.t_gps3 = now
            elif t == "EKF_STATUS_REPORT" and self.t_ekf is None and \
                    (m.flags & EKF_NEEDED) == EKF_NEEDED and not m.flags & EKF_BAD:
                self.t_ekf = now
            elif t == "STATUSTEXT":
                self.texts.append((now, str(m.text)))

    def close(self) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join(2)
        if self.mav is not None:
            self.mav.close()

    def mode(self) -> tuple[int, bool] | None:
        return self.hb[-1][1:] if self.hb else None

    def set_mode(self, mode: int) -> None:
        from pymavlink import mavutil

        mv = mavutil.mavlink
        self.mav.mav.command_long_send(1, 1, mv.MAV_CMD_DO_SET_MODE, 0,
                                       mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, 0, 0, 0, 0, 0)

    def set_param(self, name: str, value: float) -> None:
        from pymavlink import mavutil

        self.mav.mav.param_set_send(1, 1, name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)

    def xy(self, frame: Any) -> tuple[float, float]:
        _t, lat, lon = self.pos[-1]
        x, y = frame.to_enu(lat, lon)
        return float(x), float(y)


# -- the gateway's side ------------------------------------------------------------------------


@dataclass
class GatewaySide:
    """Waypoints out, the UGV's states and token in (plain Zenoh, no jump guard: at speedup
    the rover drives faster than any real UGV)."""

    session: Any
    states: list[tuple[float, Any]] = field(default_factory=list)
    presence: list[tuple[float, bool]] = field(default_factory=list)
    seq: int = 0
    decls: list[Any] = field(default_factory=list)
    pub: Any = None

    @classmethod
    def open(cls, router: str) -> GatewaySide:
        import zenoh

        from adapters.topics import alive_key, state_key, waypoint_key
        from adapters.zenoh_payloads import decode_state
        from adapters.zenoh_session import open_session

        g = cls(open_session({"mode": "client", "connect": [router]}))

        def on_state(sample: Any) -> None:
            g.states.append((time.monotonic(), decode_state(str(sample.key_expr),
                                                            sample.payload.to_bytes())))

        def on_alive(sample: Any) -> None:
            g.presence.append((time.monotonic(), sample.kind == zenoh.SampleKind.PUT))

        g.decls.append(g.session.declare_subscriber(state_key(FIELD_ID, UGV), on_state))
        g.decls.append(g.session.liveliness().declare_subscriber(alive_key(FIELD_ID, UGV),
                                                                 on_alive, history=True))
        g.pub = g.session.declare_publisher(waypoint_key(FIELD_ID, UGV))
        return g

    def last(self) -> Any:
        return self.states[-1][1] if self.states else None

    def since(self, t: float) -> list[Any]:
        return [s for ts, s in list(self.states) if ts >= t]

    def alive(self) -> bool | None:
        return self.presence[-1][1] if self.presence else None

    def send(self, frame: Any, node: int, x_m: float, y_m: float, hold: bool = False) -> None:
        from adapters.zenoh_payloads import Waypoint, encode_waypoint

        self.seq += 1
        lat, lon = frame.to_geodetic(x_m, y_m)
        self.pub.put(encode_waypoint(Waypoint(self.seq, time.time_ns(), node, float(lat),
                                              float(lon), x_m, y_m, hold)))

    def close(self) -> None:
        for d in self.decls + [self.pub]:
            d.undeclare()
        self.session.close()


def _token_holder(router: str) -> int:
    """``python -m tests.test_sitl_ardurover token ROUTER``: hold the gateway's liveliness
    token until killed (SIGSTOP it to freeze "the gateway")."""
    from adapters.topics import gateway_alive_key
    from adapters.zenoh_session import open_session

    s = open_session({"mode": "client", "connect": [router]})
    tok = s.liveliness().declare_token(gateway_alive_key(FIELD_ID))
    print("READY token", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    tok.undeclare()
    s.close()
    return 0


# -- the rig -----------------------------------------------------------------------------------


@dataclass
class Rig:
    sitl_cmd: list[str]
    workdir: Path
    instance: int
    frame: Any
    procs: dict[str, Any] = field(default_factory=dict)
    obs: Observer | None = None
    gw: GatewaySide | None = None
    t_sitl: float = 0.0

    def start_sitl(self) -> None:
        from tests.procs import start

        self.t_sitl = time.monotonic()
        # its "SERIALn on TCP port" lines go to stderr: the observer's connect waits for them
        self.procs["sitl"] = start(self.sitl_cmd, r"Starting SITL input", 20)
        self.obs = Observer(f"tcp:127.0.0.1:{5762 + 10 * self.instance}")
        self.obs.open()

    def stop_sitl(self) -> None:
        from tests.procs import stop

        if self.obs is not None:
            self.obs.close()
        if "sitl" in self.procs:
            stop(self.procs.pop("sitl"))

    @property
    def bridge(self) -> Any:
        return self.procs["bridge"]

    def wait_ready(self, timeout_s: float = 45.0) -> None:
        """The rover brought up (each test can run alone)."""
        assert self.bridge.wait_line(r"^READY ugv1$", timeout_s), (
            self.bridge.history, self.bridge.stderr_text()[-3000:])
        self.wait_status("idle", 5)

    def wait_status(self, status: str, timeout_s: float, since: float = 0.0) -> Any:
        from tests.procs import wait_for

        assert self.gw is not None
        ok = wait_for(lambda: any(s.status == status for s in self.gw.since(since)), timeout_s)  # type: ignore[union-attr]
        if not ok:
            print(self.bridge.stderr_text()[-6000:])       # with -s: the bridge's log
        assert ok, (status, self.gw.last())
        return next(s for s in self.gw.since(since) if s.status == status)

    def drive_to(self, node: int, x_m: float, y_m: float, timeout_s: float = 20.0) -> float:
        """Send a waypoint, wait until the bridge reports the node; returns the distance (m)
        of the autopilot's own position from the target then."""
        from tests.procs import wait_for

        assert self.gw is not None and self.obs is not None
        t0 = time.monotonic()
        self.gw.send(self.frame, node, x_m, y_m)
        assert wait_for(lambda: any(s.node == node for s in self.gw.since(t0)), timeout_s), (  # type: ignore[union-attr]
            self.gw.last(), self.obs.mode(), self.bridge.stderr_text()[-3000:])
        t_at = next(ts for ts, s in list(self.gw.states) if ts >= t0 and s.node == node)
        # the autopilot's own position as this ground station got it next after the report
        # (the bridge judged on its own stream of the same GLOBAL_POSITION_INT)
        assert wait_for(lambda: self.obs.pos[-1][0] >= t_at, 2)  # type: ignore[union-attr]
        _t, lat, lon = next(p for p in self.obs.pos if p[0] >= t_at)
        x, y = self.frame.to_enu(lat, lon)
        return math.hypot(float(x) - x_m, float(y) - y_m)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    from planner.geo import LocalFrame
    from tests.procs import free_tcp_port, start, stop

    sitl = _sitl_dir()
    binary = sitl / "ardurover"
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.skip(f"ArduRover SITL not found: no executable {binary} ({SITL_HINT})")
    n = free_instance()
    wd = tmp_path_factory.mktemp(f"ardurover{n}")
    defaults = str(sitl / "rover.parm") + (
        f",{sitl / 'rover-skid.parm'}" if MODEL == "rover-skid" else "")
    cmd = ["stdbuf", "-oL", str(binary), "-S", "--model", MODEL, "--speedup", str(SPEEDUP),
           "--defaults", defaults, f"-I{n}", "--sysid", "1",
           "--home", f"{HOME[0]},{HOME[1]},0,0", "--wipe", "--serial0", "tcp:0"]
    r = Rig(cmd, wd, n, LocalFrame(*HOME))
    cwd = os.getcwd()
    try:
        os.chdir(wd)                      # eeprom.bin and logs/ go here
        r.start_sitl()
        os.chdir(cwd)
        router = f"tcp/127.0.0.1:{free_tcp_port()}"
        r.procs["router"] = start([sys.executable, "-m", "sitl_mocks.zenoh_router",
                                   "--listen", router], "READY", 20)
        r.gw = GatewaySide.open(router)
        r.procs["token"] = start([sys.executable, "-m", "tests.test_sitl_ardurover", "token",
                                  router], "READY token", 20)
        # at speedup 5 the autopilot's clock runs 5x: the bridge's HEARTBEAT at 10 Hz is
        # 2 Hz for the rover's GCS failsafe (FS_GCS_TIMEOUT 5 s of its clock)
        r.procs["bridge"] = start(
            [sys.executable, "-m", "gateway", "ugv-bridge", "--ugv", UGV, "--field-id",
             FIELD_ID, "--mavlink", f"tcp:127.0.0.1:{5760 + 10 * n}", "--zenoh-mode", "client",
             "--zenoh-connect", router, "--heartbeat-hz", "10", "--speed-mps",
             str(SPEED_MPS), "--ready-timeout-s", "60"], r"^STATUS ", 20)
        yield r
    finally:
        os.chdir(cwd)
        for name in ("bridge", "token"):
            if name in r.procs:
                stop(r.procs.pop(name))
        if r.gw is not None:
            r.gw.close()
        r.stop_sitl()
        if "router" in r.procs:
            stop(r.procs.pop("router"))


# -- the tests ---------------------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_bring_up_waits_for_gps_and_ekf_then_guided_and_armed(rig: Rig) -> None:
    """Ready only after the autopilot's 3D fix and EKF-using-GPS; then GUIDED and armed,
    read from the autopilot's own HEARTBEAT; nothing but ``starting`` before."""
    assert rig.bridge.wait_line(r"^READY ugv1$", 45), (rig.bridge.history,
                                                         rig.bridge.stderr_text()[-3000:])
    t_ready = time.monotonic()
    obs, gw = rig.obs, rig.gw
    assert obs is not None and gw is not None
    idle = rig.wait_status("idle", 5)
    t_idle = next(ts for ts, s in gw.states if s is idle)
    assert obs.t_gps3 is not None and obs.t_ekf is not None, obs.texts[-10:]
    assert obs.t_gps3 <= obs.t_ekf < t_idle
    before = [s for ts, s in gw.states if ts < obs.t_ekf]
    assert before and all(s.status == "starting" for s in before), {s.status for s in before}
    reasons = {s.reason for s in before}
    assert any("GPS" in r or "EKF" in r for r in reasons), reasons
    # the token (the gateway sees the UGV join) only once it is ready; liveliness and the
    # states are separate Zenoh streams, so the token may be seen a little after the state
    from tests.procs import wait_for

    assert wait_for(lambda: any(alive for _t, alive in gw.presence), 5), gw.presence
    joined = [t for t, alive in gw.presence if alive]
    assert joined and joined[0] > obs.t_ekf, (joined, obs.t_ekf)
    # the autopilot's own HEARTBEAT (1 Hz of its clock: 0.2 s here) says GUIDED and armed
    assert wait_for(lambda: obs.mode() == (GUIDED, True), 2.0), obs.mode()
    t_armed = min(t for t, m, armed in obs.hb if armed)
    assert obs.t_ekf < t_armed < t_ready + 0.5, (obs.t_ekf, t_armed, t_ready)
    assert rig.procs["sitl"].poll() is None                      # no crash on an early ARM
    print(f"FIGURE ArduRover SITL bring-up (speedup {SPEEDUP}): 3D fix "
          f"{obs.t_gps3 - rig.t_sitl:.1f} s, EKF using GPS {obs.t_ekf - rig.t_sitl:.1f} s, "
          f"ready (GUIDED, armed, token) {t_ready - rig.t_sitl:.1f} s after start "
          f"({(t_ready - rig.t_sitl) * SPEEDUP:.0f} s of the autopilot's clock); "
          f"reasons shown: {sorted(reasons)}")


@pytest.mark.timeout(60)
def test_a_waypoint_is_driven_and_reached_within_1_m_at_the_set_speed(rig: Rig) -> None:
    """GUIDED target; the node is reported when the autopilot's own position is within 1 m;
    DO_CHANGE_SPEED holds it to SPEED_MPS (the defaults would reach 3.8 m/s on this leg)."""
    rig.wait_ready()
    obs = rig.obs
    assert obs is not None
    x0, y0 = obs.xy(rig.frame)
    t0 = time.monotonic()
    d = rig.drive_to(1, x0, y0 + 15.0)
    assert d <= 1.0, d
    vmax = max(v for t, v in obs.speed if t >= t0)
    assert 0.5 * SPEED_MPS < vmax < SPEED_MPS + 0.6, vmax
    time.sleep(1.0)  # the rover must stay put: watch it
    x, y = obs.xy(rig.frame)
    assert math.hypot(x - x0, y - y0 - 15.0) < 1.5, (x - x0, y - y0)   # it stopped there
    assert rig.gw is not None and rig.gw.last().status == "idle"
    print(f"FIGURE ArduRover SITL waypoint 15 m: node reported {d:.2f} m from the target "
          f"(autopilot's GLOBAL_POSITION_INT), top speed {vmax:.2f} m/s (DO_CHANGE_SPEED "
          f"{SPEED_MPS} m/s)")


@pytest.mark.timeout(60)
def test_gateway_frozen_puts_the_rover_in_hold_within_2_5_s_and_it_drives_on(rig: Rig) -> None:
    """The gateway's token holder frozen (SIGSTOP): its lease ends, the token drops, the
    bridge sets HOLD: measured on the autopilot's HEARTBEAT. After SIGCONT it stays in HOLD
    until the next waypoint, which drives it on."""
    rig.wait_ready()
    from tests.procs import wait_for

    obs, gw = rig.obs, rig.gw
    assert obs is not None and gw is not None
    x0, y0 = obs.xy(rig.frame)
    gw.send(rig.frame, 2, x0 + 40.0, y0)
    assert wait_for(lambda: obs.speed and obs.speed[-1][1] > 1.0, 10), obs.speed[-3:]
    token = rig.procs["token"]
    t_freeze = time.monotonic()
    token.signal(signal.SIGSTOP)
    try:
        assert wait_for(lambda: any(m == HOLD for t, m, _a in obs.hb if t > t_freeze), 5), (
            obs.hb[-3:], rig.bridge.stderr_text()[-2000:])
        t_hold = min(t for t, m, _a in obs.hb if t > t_freeze and m == HOLD)
    finally:
        token.signal(signal.SIGCONT)
    latency = t_hold - t_freeze
    assert latency < 2.5, latency
    x1, _ = obs.xy(rig.frame)
    assert x1 - x0 < 38.0                                    # stopped short of the target
    time.sleep(1.5)  # watch that it stays held
    assert obs.mode() == (HOLD, True), obs.mode()              # the token's return: no move
    assert rig.wait_status("holding", 1).status == "holding"
    d = rig.drive_to(2, x0 + 40.0, y0, timeout_s=30)
    assert d <= 1.0
    print(f"FIGURE ArduRover SITL: gateway frozen -> HOLD on the autopilot's HEARTBEAT "
          f"{latency:.2f} s later (lease 1 s), {x1 - x0:.1f} m into a 40 m leg; driven on "
          "after the next waypoint")


@pytest.mark.timeout(60)
def test_an_operator_taking_the_rover_in_manual_is_not_fought(rig: Rig) -> None:
    """A ground station switches the driving rover to MANUAL: the bridge reports ``manual``
    with the reason, drops the UGV's token, sends nothing (waypoints keep coming: the rover
    stays in MANUAL); the operator's GUIDED makes it rejoin and drive."""
    rig.wait_ready()
    from tests.procs import wait_for

    obs, gw = rig.obs, rig.gw
    assert obs is not None and gw is not None
    x0, y0 = obs.xy(rig.frame)
    gw.send(rig.frame, 3, x0, y0 - 30.0)
    assert wait_for(lambda: obs.speed and obs.speed[-1][1] > 1.0, 10), obs.speed[-3:]
    t_take = time.monotonic()
    obs.set_mode(MANUAL)
    st = rig.wait_status("manual", 5, t_take)
    assert "MANUAL" in st.reason, st
    assert wait_for(lambda: gw.alive() is False, 3), gw.presence[-3:]
    for k in range(6):                                        # the gateway insists
        gw.send(rig.frame, 3, x0, y0 - 30.0 - k)
        time.sleep(0.5)
    modes = {m for t, m, _a in obs.hb if t > t_take + 0.5}
    assert modes == {MANUAL}, modes
    assert gw.last().status == "manual"
    obs.set_mode(GUIDED)                                      # the operator gives it back
    t_back = time.monotonic()
    rig.wait_status("idle", 5, t_back)
    assert wait_for(lambda: gw.alive() is True, 3), gw.presence[-3:]
    x1, y1 = obs.xy(rig.frame)
    assert rig.drive_to(4, x1 + 5.0, y1) <= 1.0
    print(f"FIGURE ArduRover SITL: MANUAL by a ground station -> bridge 'manual' "
          f"({st.reason!r}), rover left in MANUAL for {t_back - t_take:.1f} s under waypoints; "
          "rejoined on the operator's GUIDED")


@pytest.mark.timeout(60)
def test_gcs_failsafe_holds_a_rover_whose_bridge_froze_and_the_bridge_does_not_undo_it(
        rig: Rig) -> None:
    """SYSID_MYGCS = 250 (the bridge) and FS_GCS_ENABLE = 1 (FS_ACTION 2: Hold): the bridge
    frozen, the autopilot holds by itself after FS_GCS_TIMEOUT; the bridge, back, sees a HOLD
    it did not set and reports manual (the autopilot's reason), and leaves it there."""
    rig.wait_ready()
    from tests.procs import wait_for

    obs, gw = rig.obs, rig.gw
    assert obs is not None and gw is not None
    for name, v in (("SYSID_MYGCS", 250), ("FS_GCS_TIMEOUT", 5), ("FS_GCS_ENABLE", 1)):
        obs.set_param(name, v)
    time.sleep(1.0)  # the rover must stay put: watch it
    x0, y0 = obs.xy(rig.frame)
    gw.send(rig.frame, 5, x0 + 30.0, y0)
    assert wait_for(lambda: obs.speed and obs.speed[-1][1] > 1.0, 10), obs.speed[-3:]
    t_freeze = time.monotonic()
    rig.bridge.signal(signal.SIGSTOP)
    try:
        assert wait_for(lambda: any(m == HOLD for t, m, _a in obs.hb if t > t_freeze), 8), (
            obs.hb[-3:], obs.texts[-5:])
        t_hold = min(t for t, m, _a in obs.hb if t > t_freeze and m == HOLD)
    finally:
        rig.bridge.signal(signal.SIGCONT)
    texts = [x for t, x in obs.texts if t > t_freeze]
    st = rig.wait_status("manual", 8, t_freeze)
    assert "HOLD" in st.reason, (st, texts)
    time.sleep(1.5)  # watch that nobody undoes the HOLD
    assert obs.mode() == (HOLD, True), obs.mode()
    texts = [x for t, x in obs.texts if t > t_freeze]
    for name, v in (("FS_GCS_ENABLE", 0), ("SYSID_MYGCS", 255)):
        obs.set_param(name, v)
    obs.set_mode(GUIDED)
    rig.wait_status("idle", 8, time.monotonic())
    print(f"FIGURE ArduRover SITL: bridge frozen -> the autopilot's GCS failsafe HOLD "
          f"{t_hold - t_freeze:.2f} s later (FS_GCS_TIMEOUT 5 s at speedup {SPEEDUP}); "
          f"bridge then 'manual' ({st.reason!r}); autopilot said {texts[:3]}")


@pytest.mark.timeout(90)
def test_the_autopilot_killed_and_restarted_the_bridge_reconnects_and_brings_it_up(
        rig: Rig) -> None:
    """SITL killed: the token drops; started again: the bridge reconnects (TCP), repeats the
    bring-up (GPS, EKF, GUIDED, ARM) and the UGV joins again."""
    rig.wait_ready()
    from tests.procs import wait_for

    gw = rig.gw
    assert gw is not None
    t_kill = time.monotonic()
    rig.procs["sitl"].signal(signal.SIGKILL)
    rig.stop_sitl()
    assert wait_for(lambda: gw.alive() is False, 5), gw.presence[-3:]
    t_left = next(t for t, alive in gw.presence if t > t_kill and not alive)
    cwd = os.getcwd()
    try:
        os.chdir(rig.workdir)
        rig.start_sitl()
    finally:
        os.chdir(cwd)
    t_start = rig.t_sitl
    assert wait_for(lambda: any(s.status == "starting" for s in gw.since(t_start)), 10)
    rig.wait_status("idle", 45, t_start)
    t_ready = next(ts for ts, s in gw.states if ts > t_start and s.status == "idle")
    assert wait_for(lambda: gw.alive() is True, 3)
    obs = rig.obs
    assert obs is not None and obs.t_ekf is not None and obs.t_ekf < t_ready
    assert wait_for(lambda: obs.mode() == (GUIDED, True), 3), obs.mode()
    x0, y0 = obs.xy(rig.frame)
    assert rig.drive_to(6, x0, y0 + 5.0) <= 1.0
    print(f"FIGURE ArduRover SITL killed: UGV left {t_left - t_kill:.2f} s later; restarted: "
          f"ready again {t_ready - t_start:.1f} s after the restart (bring-up repeated)")


if __name__ == "__main__":
    if sys.argv[1:2] == ["token"]:
        sys.exit(_token_holder(sys.argv[2]))
    sys.exit(f"usage: python -m tests.test_sitl_ardurover token ROUTER (got {sys.argv[1:]})")


@pytest.mark.timeout(90)
def test_the_gateway_shares_the_cells_of_a_rover_taken_in_manual(rig: Rig, tmp_path: Path) -> None:
    """``fieldgw run`` with the SITL rover (through a new bridge) and a mock UGV: the rover
    joins, is planned, is switched to MANUAL by a ground station; the gateway logs it as left
    (manual, with the reason), shows it in its status, plans the mock UGV alone and sends the
    rover nothing; GUIDED from the ground station brings it back into the mission."""
    import json
    import subprocess

    from planner.field import parse_field
    from planner.geo import LocalFrame
    from tests.procs import free_port, free_tcp_port, start, stop, wait_for

    rig.wait_ready()
    obs = rig.obs
    assert obs is not None
    stop(rig.procs.pop("bridge"))          # this test's own bridge, to the real gateway
    _t, lat, lon = obs.pos[-1]
    cmd = [sys.executable, "-m", "gateway"]
    field_file = tmp_path / "field.geojson"

    def grid(origin: tuple[float, float]) -> Any:
        subprocess.run(cmd + ["field", "grid", "--rows", "2", "--cols", "2", "--origin",
                              f"{origin[0]},{origin[1]}", "-o", str(field_file), "--force"],
                       check=True, capture_output=True, cwd=ROOT)
        return parse_field(json.loads(field_file.read_text()), str(field_file))

    f = grid((lat, lon))                   # then shifted so that node 0 is where the rover is
    here = LocalFrame(lat, lon)
    x0, y0 = (float(v) for v in here.to_enu(*f.frame.to_geodetic(*f.xy_m[0])))
    o = here.to_geodetic(-x0, -y0)
    f = grid((float(o[0]), float(o[1])))
    assert math.hypot(*(float(v) for v in here.to_enu(*f.frame.to_geodetic(*f.xy_m[0])))) < 0.5
    ep, mav = f"tcp/127.0.0.1:{free_tcp_port()}", free_port()
    cfg = tmp_path / "mission.toml"
    cfg.write_text(f'[mission]\nfield_id = "{FIELD_ID}"\nfield = "{field_file}"\n'
                   f'ugvs = ["{UGV}", "ugv2"]\n[gateway]\nmax_ugv_speed_mps = 60.0\n'
                   f'ugv_join_timeout_s = 6.0\n[mavlink]\nurl = "udpin:127.0.0.1:{mav}"\n'
                   f'[zenoh]\nlisten = ["{ep}"]\n[record]\ndir = "{tmp_path / "runs"}"\n')
    procs = []
    try:
        gw = start(cmd + ["run", "--config", str(cfg)], r"^READY gateway", 60)
        procs.append(gw)
        rig.procs["bridge"] = start(
            cmd + ["ugv-bridge", "--ugv", UGV, "--field-id", FIELD_ID, "--mavlink",
                   f"tcp:127.0.0.1:{5760 + 10 * rig.instance}", "--zenoh-connect", ep,
                   "--heartbeat-hz", "10", "--speed-mps", "1"], r"^READY ugv1", 30)
        procs.append(start(cmd + ["mock", "ugv", "--id", "ugv2", "--field-id", FIELD_ID,
                                  "--field", str(field_file), "--start-node",
                                  str(f.n_nodes - 1), "--zenoh-connect", ep, "--speed-mps",
                                  "5", "--turn-rate-dps", "720"], "READY", 30))

        def log_has(text: str) -> bool:
            return text in gw.stderr_text()

        # (generous: with the suite's other missions on the cores the rover's first states
        # come late; alone it is planned within 2 s)
        assert wait_for(lambda: log_has("ugv1 joined"), 30), gw.stderr_text()[-2000:]
        assert wait_for(lambda: re.search(r"step \d+: .*ugv1->", gw.stderr_text()), 45), \
            gw.stderr_text()[-4000:]
        t_take = time.monotonic()
        obs.set_mode(MANUAL)
        # the state with the reason and the token's drop come on two channels: either first
        assert wait_for(lambda: log_has("ugv1 is manual: mode changed to MANUAL (not by the "
                                        "bridge)") and log_has("ugv1 left ("), 5), \
            gw.stderr_text()[-2000:]
        n_log = len(gw.stderr_text())
        r = subprocess.run(cmd + ["status", "--connect", ep, "--json", "--timeout", "3"],
                           capture_output=True, text=True, cwd=ROOT)
        u1 = json.loads(r.stdout)[FIELD_ID]["progress"]["ugvs"][UGV]
        assert u1["present"] is False and u1["away"] == "manual", u1
        assert "MANUAL" in u1["away_reason"], u1
        # the other UGV is planned, the rover is not, and it stays in MANUAL
        assert wait_for(lambda: re.search(r"step \d+: .*ugv2->", gw.stderr_text()[n_log:]), 15)
        time.sleep(2.0)  # watch that the rover stays in MANUAL
        later = gw.stderr_text()[n_log:]
        assert not re.search(r"ugv1->", later), later
        assert {m for t, m, _a in obs.hb if t > t_take + 0.5} == {MANUAL}
        t_back = time.monotonic()
        obs.set_mode(GUIDED)                                  # given back
        assert wait_for(lambda: log_has("ugv1 reports 'idle' again (was manual)"), 8), \
            gw.stderr_text()[-2000:]
        print(f"FIGURE fieldgw run + ArduRover SITL: the rover in MANUAL for "
              f"{t_back - t_take:.1f} s; the gateway shared ugv1's cells (status away=manual, "
              f"{u1['away_reason']!r}), planned ugv2 alone meanwhile and took ugv1 back on "
              "the operator's GUIDED")
    finally:
        for p in reversed(procs):
            stop(p)
