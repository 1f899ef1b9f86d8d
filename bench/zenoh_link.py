"""Zenoh UGV link: waypoint round trip (gateway publish -> UGV state echo) and samples/s.

Runs an echo UGV as a separate process (a :class:`adapters.ugv_link.UgvEndpoint` that answers
each waypoint with a state whose ``node`` is the waypoint's ``seq``), and the gateway side
(:class:`adapters.ugv_link.UgvLink`) here, first peer-to-peer (the baseline), then through a
router process with both as clients. Prints p50 / p99 round trip and pipelined samples/s side
by side, with the router / peer ratio. Then the cost per state of the gateway's checks, in
this process: decoding (``decode_state``) against the jump guard (:class:`JumpGuard`) on an
accepted state and on a rejected one (an impostor's), so their ratio to the decode.

    python bench/zenoh_link.py [--round-trips 1000] [--burst 5000] [--guard-only]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from adapters.ugv_link import JumpGuard, UgvEndpoint, UgvLink  # noqa: E402
from adapters.zenoh_payloads import UgvState, Waypoint, decode_state, state_key  # noqa: E402
from adapters.zenoh_session import open_session  # noqa: E402
from tests.procs import free_tcp_port, start, stop  # noqa: E402

FIELD = "bench"
UGV = "ugv1"


def echo_main(settings: dict[str, Any]) -> None:
    """The echo UGV process."""
    session = open_session(settings)
    ep: UgvEndpoint

    def on_wp(wp: Waypoint) -> None:
        ep.publish_state(UgvState(t_ns=time.time_ns(), lat=wp.lat, lon=wp.lon, heading_deg=0.0,
                                  speed_mps=0.0, node=wp.seq, status="idle"))

    ep = UgvEndpoint(session, FIELD, UGV, on_wp)
    print("READY echo", flush=True)
    try:
        threading.Event().wait()   # until the parent stops us (SIGTERM)
    finally:
        ep.close()
        session.close()


class Gateway:
    def __init__(self, settings: dict[str, Any]) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.session = open_session(settings)
        self.got: dict[int, int] = {}
        self.cond = threading.Condition()
        self.link = UgvLink(self.session, FIELD, [UGV], self.loop, self._on)

    def _on(self, ev: Any) -> None:
        if isinstance(ev, UgvState) and ev.node is not None:
            with self.cond:
                self.got[ev.node] = time.perf_counter_ns()
                self.cond.notify_all()

    def wait(self, seq: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while seq not in self.got:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
        return True

    def send(self, seq: int) -> int:
        t = time.perf_counter_ns()
        self.link.publish_waypoint(UGV, Waypoint(seq=seq, t_ns=time.time_ns(), node=1,
                                                 lat=38.5, lon=-121.7, x_m=0.0, y_m=0.0))
        return t

    def close(self) -> None:
        self.link.close()
        self.session.close()
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


def measure(gw_settings: dict[str, Any], ugv_settings: dict[str, Any], n_rt: int,
            n_burst: int) -> dict[str, float]:
    import json

    echo = start([sys.executable, __file__, "--echo", json.dumps(ugv_settings)], "READY", 30)
    gw = Gateway(gw_settings)
    try:
        seq = 0
        # warm up until the echo answers
        deadline = time.monotonic() + 15
        while True:
            seq += 1
            gw.send(seq)
            if gw.wait(seq, 0.2):
                break
            if time.monotonic() > deadline:
                raise RuntimeError("echo UGV never answered")
        rtts: list[float] = []
        for _ in range(n_rt):
            seq += 1
            t0 = gw.send(seq)
            if not gw.wait(seq, 2.0):
                continue
            rtts.append((gw.got[seq] - t0) / 1e6)
        lost_rt = n_rt - len(rtts)
        first = seq + 1
        t0 = time.perf_counter_ns()
        for _ in range(n_burst):
            seq += 1
            gw.send(seq)
        # until the last echo, or 1 s without a new one (samples may be dropped under a burst:
        # zenoh's default congestion control for puts is DROP)
        n_seen = -1
        while not gw.wait(seq, 1.0):
            now_seen = sum(1 for s in range(first, seq + 1) if s in gw.got)
            if now_seen == n_seen:
                break
            n_seen = now_seen
        arrived = [gw.got[s] for s in range(first, seq + 1) if s in gw.got]
        echoed = len(arrived)
        t1 = max(arrived) if arrived else time.perf_counter_ns()
        q = statistics.quantiles(rtts, n=100)
        return {"p50_ms": statistics.median(rtts), "p99_ms": q[98], "lost_rt": lost_rt,
                "samples_per_s": 2 * echoed / ((t1 - t0) / 1e9), "echoed": echoed,
                "burst": n_burst}
    finally:
        gw.close()
        stop(echo)


def guard_cost(n: int = 100_000) -> dict[str, float]:
    """Microseconds per state: decode, guard (accepted), guard (rejected, 4 candidates)."""
    import timeit

    import msgspec

    key, now = state_key(FIELD, UGV), time.time_ns()
    raw = (b'{"t_ns":%d,"lat":38.5,"lon":-121.7,"heading_deg":10,"speed_mps":0.5,"node":null,'
           b'"status":"driving","x_m":1.0,"y_m":2.0}' % now)
    st = decode_state(key, raw, now)
    real = [msgspec.structs.replace(st, t_ns=now + i + 1) for i in range(n)]
    forged = [msgspec.structs.replace(st, t_ns=now + i + 1, lat=39.0 + (i % 7) * 0.01)
              for i in range(n)]

    def per_call(fn: Any) -> float:
        it = iter(range(n))
        return timeit.timeit(lambda: fn(next(it)), number=n) / n * 1e6

    base = per_call(lambda i: (real[i], now + i + 1))
    g_ok, g_bad = JumpGuard(), JumpGuard()
    g_bad.check(UGV, st, now)
    return {"decode_us": timeit.timeit(lambda: decode_state(key, raw, now), number=n) / n * 1e6,
            "guard_accepted_us": per_call(lambda i: g_ok.check(UGV, real[i], now + i + 1)) - base,
            "guard_rejected_us": per_call(lambda i: g_bad.check(UGV, forged[i], now + i + 1))
            - base}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--round-trips", type=int, default=1000)
    ap.add_argument("--burst", type=int, default=5000, help="pipelined waypoints for samples/s")
    ap.add_argument("--guard-only", action="store_true",
                    help="only the per-state cost of decode and jump guard")
    ap.add_argument("--echo", metavar="JSON", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        import json

        echo_main(json.loads(a.echo))
        return 0
    g = guard_cost()
    print("per UGV state, this process:")
    for k in ("decode_us", "guard_accepted_us", "guard_rejected_us"):
        print(f"  {k:<20}{g[k]:>8.2f} us  ({g[k] / g['decode_us']:.2f} x decode)")
    if a.guard_only:
        return 0
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    peer = measure({"mode": "peer", "listen": [ep]},
                   {"mode": "peer", "connect": [ep], "lease_ms": 1000}, a.round_trips, a.burst)
    rep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen", rep], "READY",
                   20)
    try:
        via = measure({"mode": "client", "connect": [rep]},
                      {"mode": "client", "connect": [rep], "lease_ms": 1000}, a.round_trips,
                      a.burst)
    finally:
        stop(router)
    print(f"zenoh UGV link: {a.round_trips} sequential round trips, {a.burst} pipelined "
          "waypoints (samples/s counts waypoints out + states back)")
    print(f"{'metric':<22}{'peer (baseline)':>18}{'via router':>14}{'ratio':>9}")
    for k, fmt in (("p50_ms", "{:.3f}"), ("p99_ms", "{:.3f}"), ("samples_per_s", "{:.0f}")):
        ratio = via[k] / peer[k] if peer[k] else float("nan")
        print(f"{k:<22}{fmt.format(peer[k]):>18}{fmt.format(via[k]):>14}{ratio:>9.2f}")
    for k in ("lost_rt", "echoed"):
        print(f"{k:<22}{peer[k]:>18.0f}{via[k]:>14.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
