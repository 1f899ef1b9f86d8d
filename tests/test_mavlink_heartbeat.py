"""The gateway's and the rover bridge's own HEARTBEAT (issue #12, "MAVLink citizenship").

The frame (pure), the 1 Hz loop on real UDP sockets (udpin answers the last peer heard,
udpout sends to its target), and the other ends that must list the sender as a system:
MAVSDK (its System discovery sees a component by its heartbeat) and, when installed,
MAVProxy (``Detected vehicle 250:191``, ``vehicle 250``). The bridge's heartbeat toward its
rover is checked in tests/test_rover_bridge.py.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from adapters.errors import EncodeError
from adapters.events import LinkHealth
from adapters.mavlink_codec import (
    MAV_AUTOPILOT_INVALID,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    HeartbeatEncoder,
    MavlinkDecoder,
    RawFrame,
    encode_heartbeat,
)
from adapters.mavlink_dialect import load_dialect
from adapters.mavlink_transport import MavlinkTransport, heartbeat_loop
from planner.geo import LocalFrame
from tests.procs import free_port

FRAME = LocalFrame(38.5382, -121.7617)


def parse(frame: bytes) -> Any:
    d = load_dialect()
    mav = d.MAVLink(None)
    msgs = mav.parse_buffer(frame)
    assert msgs and len(msgs) == 1, msgs
    return msgs[0]


# -- the frame ------------------------------------------------------------------------------

def test_heartbeat_frame_is_an_onboard_controller_of_the_given_identity() -> None:
    m = parse(encode_heartbeat(250, 191))
    assert m.get_type() == "HEARTBEAT"
    assert (m.get_srcSystem(), m.get_srcComponent()) == (250, 191)
    assert m.type == MAV_TYPE_ONBOARD_CONTROLLER and m.autopilot == MAV_AUTOPILOT_INVALID
    assert m.system_status == 4 and m.mavlink_version == 3
    g = parse(encode_heartbeat(7, 190, MAV_TYPE_GCS, seq=300))
    assert (g.get_srcSystem(), g.get_srcComponent(), g.type, g.get_seq()) == (7, 190, 6, 44)


@pytest.mark.parametrize(("sysid", "compid"), [(0, 191), (256, 191), (250, 0), (250, -1),
                                               (True, 191)])
def test_heartbeat_ids_outside_1_255_are_refused(sysid: Any, compid: Any) -> None:
    with pytest.raises(EncodeError):
        encode_heartbeat(sysid, compid)
    with pytest.raises(EncodeError):
        HeartbeatEncoder(sysid, compid)


def test_heartbeat_encoder_advances_the_sequence_and_signs() -> None:
    key = bytes(range(32))
    hb = HeartbeatEncoder(250, 191, signing_key=key)
    frames = [hb() for _ in range(3)]
    assert [f[4] for f in frames] == [0, 1, 2] and hb.sent == 3
    dec = MavlinkDecoder(FRAME, uav_sysid=250, signing_key=key, autopilot_compid=191)
    evs = [e for f in frames for e in dec.receive_datagram(f, 1)]
    assert sum(isinstance(e, RawFrame) for e in evs) == 3
    assert dec.counters()["unsigned"] == 0 and dec.counters()["bad_signature"] == 0
    assert any(isinstance(e, LinkHealth) and e.up for e in evs)


# -- the loop on real sockets ---------------------------------------------------------------

def _collect(sock: socket.socket, seconds: float) -> list[bytes]:
    sock.settimeout(0.2)
    out = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            out.append(sock.recv(512))
        except TimeoutError:
            continue
    return out


def test_udpout_sends_heartbeats_to_its_target_at_the_rate() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind(("127.0.0.1", 0))
        port = peer.getsockname()[1]

        async def main() -> MavlinkTransport:
            t = await MavlinkTransport(f"udpout:127.0.0.1:{port}", lambda d, ts: None).open()
            task = asyncio.create_task(heartbeat_loop(t, HeartbeatEncoder(250, 191), 10.0))
            got = await asyncio.to_thread(_collect, peer, 1.5)
            task.cancel()
            await t.close()
            assert 8 <= len(got) <= 17, len(got)            # 10 Hz for 1.5 s, on a busy box
            assert {parse(f).get_type() for f in got} == {"HEARTBEAT"}
            return t

        t = asyncio.run(main())
        assert t.sent >= 8 and t.unsent == 0


def test_udpin_answers_the_last_peer_it_heard_and_none_before() -> None:
    port = free_port()
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    try:
        async def main() -> MavlinkTransport:
            t = await MavlinkTransport(f"udpin:127.0.0.1:{port}", lambda d, ts: None).open()
            task = asyncio.create_task(heartbeat_loop(t, HeartbeatEncoder(250, 191), 10.0))
            await asyncio.sleep(0.35)              # nobody spoke yet: nothing sent
            assert t.sent == 0 and t.unsent >= 2
            a.sendto(encode_heartbeat(1, 1, 2), ("127.0.0.1", port))
            got_a = await asyncio.to_thread(_collect, a, 0.6)
            b.sendto(encode_heartbeat(2, 1, 2), ("127.0.0.1", port))
            await asyncio.sleep(0.15)
            got_b = await asyncio.to_thread(_collect, b, 0.6)
            late_a = await asyncio.to_thread(_collect, a, 0.2)
            task.cancel()
            await t.close()
            assert len(got_a) >= 3 and len(got_b) >= 3, (len(got_a), len(got_b))
            assert len(late_a) <= 2                 # a is no longer the peer
            return t

        asyncio.run(main())
    finally:
        a.close()
        b.close()


def test_heartbeat_loop_refuses_a_bad_rate() -> None:
    async def main() -> None:
        t = MavlinkTransport("udpout:127.0.0.1:9", lambda d, ts: None)
        for hz in (0.0, -1.0, float("nan"), float("inf")):
            with pytest.raises(ValueError):
                await heartbeat_loop(t, HeartbeatEncoder(), hz)

    asyncio.run(main())


def test_a_closed_link_counts_and_never_raises() -> None:
    t = MavlinkTransport("udpout:127.0.0.1:9", lambda d, ts: None)
    assert t.send(b"x") is False and t.unsent == 1


# -- the other end: MAVSDK, MAVProxy --------------------------------------------------------

@pytest.mark.timeout(60)
def test_mavsdk_sees_the_heartbeat_sender_as_a_system() -> None:
    """MAVSDK as a ground station: the heartbeat loop's component is discovered as system
    250, component 191 (a companion computer), and is connected."""
    mavsdk = pytest.importorskip("mavsdk", minversion="4.1")
    ComponentType, Configuration = mavsdk.ComponentType, mavsdk.Configuration
    ConnectionResult, Mavsdk = mavsdk.ConnectionResult, mavsdk.Mavsdk

    port = free_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert sdk.add_any_connection(f"udpin://127.0.0.1:{port}") == ConnectionResult.SUCCESS

        async def main() -> list[tuple[int, list[int], bool]]:
            t = await MavlinkTransport(f"udpout:127.0.0.1:{port}", lambda d, ts: None).open()
            task = asyncio.create_task(heartbeat_loop(t, HeartbeatEncoder(250, 191), 2.0))
            try:
                for _ in range(100):
                    await asyncio.sleep(0.1)
                    seen = [(s.get_system_id(), list(s.component_ids()), s.is_connected())
                            for s in sdk.get_systems()]
                    if seen and seen[0][1]:
                        return seen
                return []
            finally:
                task.cancel()
                await t.close()

        seen = asyncio.run(main())
        assert seen == [(250, [191], True)], seen
    finally:
        sdk.destroy()


def _mavproxy() -> str | None:
    cand = Path(sys.executable).parent / "mavproxy.py"
    return str(cand) if cand.exists() else shutil.which("mavproxy.py")


@pytest.mark.timeout(90)
@pytest.mark.skipif(_mavproxy() is None, reason="MAVProxy is not installed (pip install MAVProxy)")
def test_mavproxy_lists_the_heartbeat_sender_as_a_vehicle(tmp_path: Path) -> None:
    """MAVProxy on ``--master=udpin``: ``Detected vehicle 250:191``, the link is OK, and
    ``vehicle 250`` selects it; ``status HEARTBEAT`` shows an onboard controller."""
    port = free_port()
    script = ("import asyncio, sys\n"
              "from adapters.mavlink_transport import MavlinkTransport, heartbeat_loop\n"
              "from adapters.mavlink_codec import HeartbeatEncoder\n"
              "async def main():\n"
              f"    t = await MavlinkTransport('udpout:127.0.0.1:{port}', lambda d, s: None).open()\n"
              "    await asyncio.wait_for(heartbeat_loop(t, HeartbeatEncoder(250, 191), 2.0), 20)\n"
              "try:\n    asyncio.run(main())\nexcept asyncio.TimeoutError:\n    pass\n")
    exe = _mavproxy()
    assert exe is not None
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    sender = subprocess.Popen([sys.executable, "-c", script], env=env, start_new_session=True)
    mp = None
    try:
        mp = subprocess.Popen([exe, f"--master=udpin:127.0.0.1:{port}",
                               f"--state-basedir={tmp_path}"], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              cwd=tmp_path, start_new_session=True)
        assert mp.stdin is not None
        for cmd, wait_s in (("", 6.0), ("link", 1.0), ("vehicle 250", 1.0),
                            ("status HEARTBEAT", 1.0), ("exit", 1.5)):
            time.sleep(wait_s)  # MAVProxy answers each command on its own clock
            mp.stdin.write(cmd + "\n")
            mp.stdin.flush()
        out, _ = mp.communicate(timeout=30)
    finally:
        for p in (mp, sender):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, 15)
                p.wait(10)
    assert "Detected vehicle 250:191" in out, out[-2000:]
    assert "link 1 OK" in out, out[-2000:]
    assert "Set vehicle 250" in out, out[-2000:]
    assert "type : 18" in out and "autopilot : 8" in out, out[-2000:]


@pytest.mark.timeout(90)
def test_the_running_gateway_is_a_system_mavsdk_discovers(tmp_path: Path) -> None:
    """``fieldgw run`` on ``udpin``: a MAVSDK ground station sending to it (its own GCS
    heartbeat, counted as ``wrong_sysid``) is answered with the gateway's HEARTBEAT and lists
    it as system 250 with component 191."""
    mavsdk = pytest.importorskip("mavsdk", minversion="4.1")
    from tests.fault_rig import FaultRig

    with FaultRig(tmp_path, ugvs=("ugv1",)) as rig:
        rig.start_gateway()
        sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(
            mavsdk.ComponentType.GROUND_STATION))
        try:
            assert sdk.add_any_connection(f"udpout://127.0.0.1:{rig.mav_port}") \
                == mavsdk.ConnectionResult.SUCCESS
            seen: list[tuple[int, list[int]]] = []
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and not (seen and seen[0][1]):
                time.sleep(0.2)
                seen = [(s.get_system_id(), list(s.component_ids())) for s in sdk.get_systems()]
            assert seen == [(250, [191])], seen
        finally:
            sdk.destroy()
        counters = rig.status()["counters"]
    assert counters.get("mavlink_rejected_wrong_sysid", 0) >= 1, counters
