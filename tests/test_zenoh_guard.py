"""Pure parts of the Zenoh link's defences: the state jump guard (fake time, property tests)
and the exposure warning of the default profile."""

from __future__ import annotations

import math
import random

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.ugv_link import JumpGuard, _ground_m
from adapters.zenoh_payloads import UgvState
from adapters.zenoh_session import endpoint_host, exposure_warning

LAT0, LON0 = 38.5, -121.7
M_LAT = 1 / 111_320.0                       # degrees of latitude per metre
S = 1_000_000_000


def state(t_s: float, north_m: float = 0.0, east_m: float = 0.0, **kw: object) -> UgvState:
    lon = LON0 + east_m * M_LAT / math.cos(math.radians(LAT0))
    return UgvState(t_ns=int(t_s * S), lat=LAT0 + north_m * M_LAT, lon=lon, heading_deg=0.0,
                    speed_mps=0.0, node=None, status="driving", **kw)  # type: ignore[arg-type]


def test_ground_distance() -> None:
    assert _ground_m(LAT0, LON0, LAT0 + 100 * M_LAT, LON0) == pytest.approx(100, rel=1e-6)
    assert _ground_m(0.0, 179.9999, 0.0, -179.9999) == pytest.approx(22.3, abs=0.1)


def test_a_real_ugv_at_full_speed_passes_and_a_teleport_is_rejected() -> None:
    g = JumpGuard(max_speed_mps=5.0, slack_m=1.0)
    for i in range(50):                     # 4.9 m/s at 10 Hz
        assert g.check("u", state(1 + i / 10, north_m=0.49 * i), rx_ns=S + i * S // 10) is None
    t = 1 + 50 / 10
    assert g.check("u", state(t, north_m=60.0), rx_ns=int(t * S)) == "jump"
    assert g.check("u", state(t - 1, north_m=24.0), rx_ns=int(t * S)) == "stale"
    # the real one goes on from where it was: still accepted
    assert g.check("u", state(t + 0.1, north_m=0.49 * 51), rx_ns=int((t + 0.1) * S)) is None


def test_future_stamps_buy_at_most_the_credit() -> None:
    g = JumpGuard(max_speed_mps=5.0, slack_m=1.0, stamp_credit_s=1.0)
    assert g.check("u", state(1.0), rx_ns=S) is None
    # an impostor stamps 100 s ahead: only 1 s of credit -> 5 m + 1 m slack
    assert g.check("u", state(101.0, north_m=7.0), rx_ns=S + 1) == "jump"
    assert g.check("u", state(101.0, north_m=5.5), rx_ns=S + 1) is None


def test_xy_is_checked_too() -> None:
    g = JumpGuard(max_speed_mps=5.0, slack_m=1.0)
    assert g.check("u", state(1.0, x_m=0.0, y_m=0.0), rx_ns=S) is None
    # lat/lon unchanged, x_m/y_m 50 m away: the core would use x_m/y_m
    assert g.check("u", state(1.1, x_m=50.0, y_m=0.0), rx_ns=S + S // 10) == "jump"


def test_a_ugv_carried_elsewhere_is_followed_again_and_forget_resets() -> None:
    g = JumpGuard(max_speed_mps=1.0, slack_m=0.5, switch_streak=5, switch_silence_s=1.0)
    assert g.check("u", state(1.0), rx_ns=S) is None
    # carried 100 m away by hand: its states are consistent with each other, the old track
    # is silent; after 5 of them and 1 s it is followed again
    verdicts = [g.check("u", state(2.0 + i / 10, north_m=100), rx_ns=int((2.0 + i / 10) * S))
                for i in range(6)]
    assert verdicts[:4] == ["jump"] * 4 and verdicts[4] is None, verdicts
    assert verdicts[5] is None and g.switches == 1
    assert g.check("u", state(2.7, north_m=0), rx_ns=int(2.7 * S)) == "jump"
    g.forget("u")
    assert g.check("u", state(2.8, north_m=0), rx_ns=int(2.8 * S)) is None
    assert g.check("v", state(2.8, north_m=500), rx_ns=int(2.8 * S)) is None   # per UGV


def test_an_impostor_that_came_first_loses_the_key_to_the_real_ugv() -> None:
    """The first state on a key is taken as it comes, even a forged one; the real UGV's
    consistent states win the key back about a second later, and the forged ones (random,
    never consistent with each other) are rejected from then on."""
    switched: list[str] = []
    g = JumpGuard(max_speed_mps=5.0, slack_m=1.0, on_switch=switched.append)
    rng = random.Random(1)
    t = 1.0
    assert g.check("u", state(t, north_m=200.0), rx_ns=int(t * S)) is None   # forged, first
    real_ok, t_won = [], None
    for i in range(60):
        t += 0.05
        far = (rng.uniform(50, 500), rng.uniform(50, 500))
        forged_verdict = g.check("u", state(t, *far), rx_ns=int(t * S))
        t += 0.05
        v = g.check("u", state(t, north_m=0.2 * i), rx_ns=int(t * S))
        real_ok.append(v is None)
        if v is None and t_won is None:
            t_won = t - 1.0
        if t_won is not None and i > 0 and real_ok[-2]:
            assert forged_verdict == "jump"
    assert t_won is not None and t_won < 1.5, t_won
    assert all(real_ok[real_ok.index(True):])
    assert switched == ["u"]


def test_bad_speed_refused() -> None:
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            JumpGuard(max_speed_mps=bad)


@settings(max_examples=200, deadline=None)
@given(speeds=st.lists(st.floats(0.0, 4.99), min_size=2, max_size=60),
       headings=st.lists(st.floats(0.0, 2 * math.pi), min_size=60, max_size=60),
       gaps=st.lists(st.floats(0.01, 0.5), min_size=60, max_size=60),
       impostor=st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
                         min_size=60, max_size=60))
def test_real_track_always_accepted_impostor_far_always_rejected(
        speeds: list[float], headings: list[float], gaps: list[float],
        impostor: list[tuple[float, float]]) -> None:
    """A UGV driving below the limit and reporting at least every 0.5 s is never rejected,
    whatever its speed profile; an impostor interleaving states more than 25 m from it is
    always rejected, even one that stands still (a believable track of its own)."""
    g = JumpGuard(max_speed_mps=5.0, slack_m=1.0)
    t, n, e = 1.0, 0.0, 0.0
    assert g.check("u", state(t), rx_ns=int(t * S)) is None
    for i, v in enumerate(speeds):
        dt = gaps[i]
        n += v * dt * math.cos(headings[i])
        e += v * dt * math.sin(headings[i])
        # the impostor slips in just before, stamped now
        fn, fe = impostor[i]
        if math.hypot(fn - n, fe - e) > 25.0 + 5.0 * dt:
            assert g.check("u", state(t + dt * 0.9, fn, fe), rx_ns=int((t + dt * 0.9) * S)) \
                == "jump"
        t += dt
        assert g.check("u", state(t, n, e), rx_ns=int(t * S)) is None, (i, v, dt)


def test_ground_truth_of_the_state_helper() -> None:
    a, b = state(0, 0, 0), state(0, 30.0, 40.0)
    assert _ground_m(a.lat, a.lon, b.lat, b.lon) == pytest.approx(50.0, rel=1e-4)
    assert msgspec.structs.replace(a, status="moving").status == "moving"


# -- exposure warning ------------------------------------------------------------------------

@pytest.mark.parametrize("settings_", [
    {},
    {"mode": "peer", "listen": ["tcp/127.0.0.1:7447"]},
    {"mode": "client", "connect": ["tcp/127.0.0.1:7447"]},
    {"listen": ["tcp/[::1]:7447", "tcp/127.0.0.2:7000", "tcp/localhost:7447"]},
    {"listen": ["unixsock-stream//tmp/z.sock"]},
    {"mode": "client", "connect": ["tls/192.168.1.10:7447"],
     "tls": {"root_ca_certificate": "ca.pem"}, "usrpwd": {"user": "gw", "password": "p"}},
    {"mode": "router", "listen": ["tls/0.0.0.0:7447"],
     "tls": {"listen_certificate": "r.pem"}, "usrpwd": {"dictionary_file": "creds.txt"}},
])
def test_no_warning_on_loopback_or_with_tls_and_auth(settings_: dict) -> None:
    assert exposure_warning(settings_) is None


@pytest.mark.parametrize(("settings_", "names"), [
    ({"listen": ["tcp/0.0.0.0:7447"]}, ["tcp/0.0.0.0:7447", "TLS and authentication"]),
    ({"listen": ["tcp/[::]:7447"]}, ["tcp/[::]:7447"]),
    ({"listen": ["tcp/192.168.1.10:7447"]}, ["192.168.1.10"]),
    ({"connect": ["tcp/field-laptop.local:7447"]}, ["field-laptop.local"]),
    ({"listen": ["tcp/127.0.0.1:7447"], "multicast_scouting": True}, ["multicast scouting"]),
    ({"listen": ["tls/0.0.0.0:7447"], "tls": {"listen_certificate": "r.pem"}},
     ["without authentication"]),
    ({"listen": ["tcp/0.0.0.0:7447"], "tls": {"listen_certificate": "r.pem"},
      "usrpwd": {"dictionary_file": "c.txt"}}, ["without TLS"]),
    ({"connect": ["tls/10.0.0.2:7447"], "usrpwd": {"user": "gw"}},
     ["without TLS and authentication"]),
])
def test_warning_when_exposed(settings_: dict, names: list[str]) -> None:
    w = exposure_warning(settings_)
    assert w is not None
    for n in names:
        assert n in w, w
    # says what is at stake and how to enable the protection
    for must in ("waypoint", "[zenoh.tls]", "[zenoh.usrpwd]", "[zenoh.access_control]",
                 "docs/zenoh-field-setup.md", "--secure"):
        assert must in w, must


def test_endpoint_host() -> None:
    assert endpoint_host("tcp/127.0.0.1:7447") == "127.0.0.1"
    assert endpoint_host("quic/[fe80::1%eth0]:7447") == "fe80::1%eth0"
    assert endpoint_host("tcp/host:1#iface=eth0") == "host"
    assert endpoint_host("unixsock-stream//tmp/a") is None
    assert exposure_warning({"listen": ["quic/[fe80::1%eth0]:7447"]}) is not None
