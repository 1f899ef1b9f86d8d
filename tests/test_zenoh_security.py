"""Security of the Zenoh field setup (the secure profile shipped in gateway/data/secure, which
examples/secure points to; docs/zenoh-field-setup.md), on loopback.

A router process with the shipped settings (mutual TLS + user/password + access control) and
certificates written by ``make-certs.sh``; clients opened here. Every refusal is asserted by
what happens (the session does not open, the sample does not arrive), not by a log line.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from adapters.errors import TransportError
from adapters.zenoh_payloads import (
    alive_key,
    alive_wildcard,
    gateway_alive_key,
    state_key,
    waypoint_key,
)
from adapters.zenoh_session import open_session, settings_from_flags
from tests.procs import free_tcp_port, start, stop, wait_for

# its module fixtures are costly: every test of the file on one xdist worker
pytestmark = pytest.mark.xdist_group("zenoh_security")

SECURE = Path(__file__).resolve().parent.parent / "gateway" / "data" / "secure"
F = "demo"   # the field id the shipped ACL is written for


class Secure:
    def __init__(self, root: Path, ep: str) -> None:
        self.root = root
        self.ep = ep
        self.sessions: list[zenoh.Session] = []

    def settings(self, who: str, **change: Any) -> dict[str, Any]:
        s = settings_from_flags(connect=[self.ep], config_file=str(self.root / f"{who}.json5"))
        s["mode"] = "client"
        for k, v in change.items():
            if isinstance(v, dict):
                s[k] = {**s.get(k, {}), **v}
                s[k] = {kk: vv for kk, vv in s[k].items() if vv is not None}
            else:
                s[k] = v
        return s

    def open(self, who: str, **change: Any) -> zenoh.Session:
        s = open_session(self.settings(who, **change))
        self.sessions.append(s)
        return s


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Secure]:
    root = tmp_path_factory.mktemp("secure")
    for f in SECURE.iterdir():
        if f.is_file():
            shutil.copy(f, root / f.name)
    subprocess.run(["sh", str(root / "make-certs.sh"), str(root / "certs"), "gateway", "ugv1",
                    "ugv2"], check=True, capture_output=True, timeout=60)
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    router = start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen", ep,
                    "--config", str(root / "zenoh-router.json5")], "READY", 20)
    sec = Secure(root, ep)
    try:
        yield sec
    finally:
        for s in sec.sessions:
            s.close()
        stop(router)


def _certs(sec: Secure, name: str) -> dict[str, str]:
    c = sec.root / "certs"
    return {"connect_certificate": str(c / f"{name}.pem"),
            "connect_private_key": str(c / f"{name}-key.pem")}


def test_valid_credentials_open(secure: Secure) -> None:
    s = secure.open("gateway")
    assert len(s.info.routers_zid()) == 1


def test_tls_refuses_client_without_the_ca(secure: Secure) -> None:
    with pytest.raises(TransportError, match="cannot connect"):
        secure.open("ugv1", tls={"root_ca_certificate": None})


def test_tls_refuses_client_trusting_another_ca(secure: Secure) -> None:
    with pytest.raises(TransportError):
        secure.open("ugv1", tls={"root_ca_certificate": str(secure.root / "certs/rogue-ca.pem")})


def test_mtls_refuses_certificate_from_another_ca(secure: Secure) -> None:
    with pytest.raises(TransportError):
        secure.open("ugv1", tls=_certs(secure, "rogue"))


def test_mtls_refuses_client_without_certificate(secure: Secure) -> None:
    with pytest.raises(TransportError):
        secure.open("ugv1", tls={"connect_certificate": None, "connect_private_key": None,
                                 "enable_mtls": None})


def test_usrpwd_refuses_wrong_password_and_unknown_user(secure: Secure) -> None:
    with pytest.raises(TransportError):
        secure.open("ugv1", usrpwd={"password": "not-the-password"})
    with pytest.raises(TransportError):
        secure.open("ugv1", usrpwd={"user": "intruder"})
    # the same certificates with the right password do open
    assert secure.open("ugv1").info.routers_zid()


class Inbox:
    def __init__(self) -> None:
        self.got: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> set[bytes]:
        with self.lock:
            return {p for _, p in self.got}


def _until(marker: bytes, box: Inbox, send: Any, timeout: float = 8.0) -> None:
    """Repeat ``send()`` until ``marker`` arrived in ``box`` (a positive control)."""
    deadline = time.monotonic() + timeout
    while marker not in box.payloads():
        assert time.monotonic() < deadline, f"control sample {marker!r} never arrived"
        send()
        time.sleep(0.1)
    time.sleep(0.3)   # anything sent before the control had time to arrive too


def test_acl_ugv_publishes_only_its_own_state_and_no_waypoint(secure: Secure) -> None:
    gw = secure.open("gateway")
    u1 = secure.open("ugv1")
    u2 = secure.open("ugv2")
    at_gw, at_u2 = Inbox(), Inbox()
    keep = [gw.declare_subscriber(state_key(F, u), at_gw) for u in ("ugv1", "ugv2")]
    keep += [gw.declare_subscriber(waypoint_key(F, u), at_gw) for u in ("ugv1", "ugv2")]
    keep.append(u2.declare_subscriber(waypoint_key(F, "ugv2"), at_u2))

    def attempt() -> None:
        u1.put(state_key(F, "ugv2"), b"spoofed ugv2 state")
        u1.put(waypoint_key(F, "ugv2"), b"ugv1 sends ugv2 a waypoint")
        u1.put(waypoint_key(F, "ugv1"), b"ugv1 sends itself a waypoint")
        u1.put(state_key(F, "ugv1"), b"ugv1 own state")

    _until(b"ugv1 own state", at_gw, attempt)
    assert b"spoofed ugv2 state" not in at_gw.payloads()
    assert b"ugv1 sends itself a waypoint" not in at_gw.payloads()
    assert b"ugv1 sends ugv2 a waypoint" not in at_gw.payloads()
    assert b"ugv1 sends ugv2 a waypoint" not in at_u2.payloads()
    del keep


def test_acl_gateway_publishes_waypoints_and_ugv_receives_only_its_own(secure: Secure) -> None:
    gw = secure.open("gateway")
    u1 = secure.open("ugv1")
    u2 = secure.open("ugv2")
    at_u1, at_u2 = Inbox(), Inbox()
    keep = [u1.declare_subscriber(waypoint_key(F, "ugv1"), at_u1),
            u2.declare_subscriber(waypoint_key(F, "ugv1"), at_u2),   # someone else's: denied
            u2.declare_subscriber(waypoint_key(F, "ugv2"), at_u2)]
    _until(b"wp ugv2", at_u2, lambda: gw.put(waypoint_key(F, "ugv2"), b"wp ugv2"))
    _until(b"wp ugv1", at_u1, lambda: gw.put(waypoint_key(F, "ugv1"), b"wp ugv1"))
    _until(b"wp ugv2 again", at_u2, lambda: gw.put(waypoint_key(F, "ugv2"), b"wp ugv2 again"))
    assert b"wp ugv1" not in at_u2.payloads()
    del keep


def test_acl_wildcard_subscriber_wider_than_allowed_is_denied(secure: Secure) -> None:
    """The issue's fact: ``ugv/*/waypoint`` is wider than ugv1's allowed key, so it gets nothing."""
    gw = secure.open("gateway")
    u1 = secure.open("ugv1")
    wild, exact = Inbox(), Inbox()
    w = u1.declare_subscriber(f"fieldgw/{F}/ugv/*/waypoint", wild)
    u2 = secure.open("ugv2")
    e = u2.declare_subscriber(waypoint_key(F, "ugv2"), exact)
    _until(b"to ugv2", exact, lambda: gw.put(waypoint_key(F, "ugv2"), b"to ugv2"))
    for _ in range(5):
        gw.put(waypoint_key(F, "ugv1"), b"to ugv1")
        time.sleep(0.05)
    time.sleep(0.3)
    assert wild.payloads() == set()
    del w, e


def test_acl_liveliness_own_token_only(secure: Secure) -> None:
    gw = secure.open("gateway")
    u1 = secure.open("ugv1")
    seen: list[str] = []
    sub = gw.liveliness().declare_subscriber(alive_wildcard(F), lambda s: seen.append(
        str(s.key_expr)), history=True)
    fake = u1.liveliness().declare_token(alive_key(F, "ugv2"))
    own = u1.liveliness().declare_token(alive_key(F, "ugv1"))
    assert wait_for(lambda: alive_key(F, "ugv1") in seen, 5), seen
    time.sleep(0.3)
    assert alive_key(F, "ugv2") not in seen
    own.undeclare()
    fake.undeclare()
    del sub


def test_acl_ugvs_see_the_gateway_token_come_and_go(secure: Secure) -> None:
    """Under access control each UGV may watch ``fieldgw/demo/gateway/alive`` (it must, to hold
    when the gateway goes), and only the gateway may declare it."""
    from adapters.ugv_link import UgvEndpoint

    u1 = secure.open("ugv1")
    seen: list[bool] = []
    ep = UgvEndpoint(u1, F, "ugv1", lambda wp: None, on_gateway=seen.append)
    fake = secure.open("ugv2").liveliness().declare_token(gateway_alive_key(F))
    time.sleep(0.5)
    assert seen == []                              # a UGV cannot pose as the gateway
    gw = secure.open("gateway")
    token = gw.liveliness().declare_token(gateway_alive_key(F))
    assert wait_for(lambda: seen == [True], 5), seen
    token.undeclare()
    assert wait_for(lambda: seen == [True, False], 5), seen
    late = secure.open("ugv2")                     # history: a UGV that starts later sees it
    token = gw.liveliness().declare_token(gateway_alive_key(F))
    assert wait_for(lambda: seen == [True, False, True], 5), seen
    seen2: list[bool] = []
    ep2 = UgvEndpoint(late, F, "ugv2", lambda wp: None, on_gateway=seen2.append)
    assert wait_for(lambda: seen2 == [True], 5), seen2
    ep.close()
    ep2.close()
    token.undeclare()
    fake.undeclare()


def test_monitor_user_lists_fields_and_may_do_nothing_else(secure: Secure) -> None:
    """``fieldgw status --zenoh-config monitor.json5`` through the secure router: the monitor
    user gets the status answers; a UGV's user gets none; the monitor cannot send waypoints."""
    import json

    from adapters.ugv_link import UgvEndpoint
    from adapters.zenoh_payloads import status_key

    gw = secure.open("gateway")
    q = gw.declare_queryable(status_key(F), lambda query: query.reply(
        status_key(F), json.dumps({"t_ns": 1, "progress": {"covered_fraction": 0.25}})))
    cmd = [sys.executable, "-m", "gateway", "status", "--connect", secure.ep, "--json",
           "--timeout", "2", "--zenoh-config"]
    ok = subprocess.run(cmd + [str(secure.root / "monitor.json5")], capture_output=True,
                        text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["demo"]["progress"] == {"covered_fraction": 0.25}
    denied = subprocess.run(cmd + [str(secure.root / "ugv1.json5")], capture_output=True,
                            text=True, timeout=60)
    assert denied.returncode == 1 and json.loads(denied.stdout) == {}, denied
    # the monitor's waypoint never reaches the UGV
    got: list[Any] = []
    u1 = secure.open("ugv1")
    ep = UgvEndpoint(u1, F, "ugv1", got.append)
    mon = secure.open("monitor")
    box = Inbox()
    keep = u1.declare_subscriber(waypoint_key(F, "ugv1"), box)
    _until(b"from gw", box, lambda: gw.put(waypoint_key(F, "ugv1"), b"from gw"))
    for _ in range(5):
        mon.put(waypoint_key(F, "ugv1"), b"from monitor")
        time.sleep(0.05)
    time.sleep(0.3)
    assert b"from monitor" not in box.payloads()
    ep.close()
    q.undeclare()
    del keep
