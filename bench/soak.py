"""Soak: the demo-like mission on a 20k-node field (50x100 boxes) with 10 mock UGVs and a mock
UAV reporting 5 machinery tracks at 5 Hz, for ``--minutes`` of wall time.

Reports planner steps and decision time p50/p99 (from the recording), the gateway's resident
memory (VmRSS) after warm-up and at the end, frames and samples dropped (the status query's
counters; MAVLink datagrams the UAV sent against ``/mavlink/in`` in the recording; UGV states
and waypoints seen by the bench's own Zenoh subscriber against the recording), and the MCAP
size. The mission does not finish in that time: the gateway is stopped with SIGINT (UGVs
held, recording closed, exit 0) and the recording is read afterwards.

    python bench/soak.py                  # 2 minutes
    python bench/soak.py --minutes 10     # the issue's soak
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _procs import (  # noqa: E402
    PY,
    Fleet,
    StatusProbe,
    free_port,
    free_tcp_port,
    grid_field_file,
    mission_toml,
    query_status,
    spread_starts,
    vmrss_kb,
    work_dir,
)

from adapters.zenoh_session import open_session  # noqa: E402

FIELD_ID = "soak"
TARGET_GROWTH = 0.10
TARGET_P99_S = 0.120            # issue #11: 20k-node decision p99 <= 120 ms (was 171 ms)
BASELINE_P99_S = 0.171
TARGET_STATUS_S = 0.050


def scenario_toml(path: Path, rows: int, n: int = 5, speed_mps: float = 3.0) -> Path:
    """``n`` machines on different node rows, driving east/west and bouncing."""
    node_rows = 2 * rows
    lines = ['name = "soak"', 'description = "soak: machinery on several rows"',
             "step_s = 1.0", ""]
    for i in range(n):
        row = int((i + 0.5) * node_rows / n)
        lines += ["[[obstacles]]", f"id = {201 + i}", f"speed_mps = {speed_mps}",
                  f"row = {row}", f'direction = "{"east" if i % 2 == 0 else "west"}"',
                  'end = "bounce"', "detect_step = 0", ""]
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


class Watch:
    """The bench's own Zenoh subscriber: counts UGV states and waypoints."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.states = 0
        self.waypoints = 0

    def on_state(self, _s: Any) -> None:
        with self.lock:
            self.states += 1

    def on_wp(self, _s: Any) -> None:
        with self.lock:
            self.waypoints += 1


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--minutes", type=float, default=2.0, help="wall time of the mission")
    ap.add_argument("--grid", default="50x100", help="RxC boxes (default 50x100: 20k nodes)")
    ap.add_argument("--ugvs", type=int, default=10)
    ap.add_argument("--speed-mps", type=float, default=20.0, help="mock UGV speed")
    ap.add_argument("--warmup-s", type=float, default=0.0,
                    help="memory baseline after this long (default: 15%% of the run, >= 10 s)")
    ap.add_argument("--mode", default="complete", choices=["complete", "greedy", "paper"],
                    help="planner mode (greedy: the rule the 171 ms baseline was measured with)")
    ap.add_argument("--out", default="", help="keep the work folder here (default: temp)")
    a = ap.parse_args(argv)
    rows, cols = (int(v) for v in a.grid.lower().split("x"))
    run_s = a.minutes * 60.0
    warm_s = a.warmup_s or max(10.0, 0.15 * run_s)
    work, tmp = work_dir(a.out, "fieldgw-soak-")
    fpath = grid_field_file(work, rows, cols)
    scen = scenario_toml(work / "soak.toml", rows)
    names = [f"ugv{i + 1}" for i in range(a.ugvs)]
    starts = spread_starts(rows, cols, a.ugvs)
    mav_port, z_port = free_port(socket.SOCK_DGRAM), free_tcp_port()
    cfg = mission_toml(work / "mission.toml", fpath, FIELD_ID, names, starts, mav_port, z_port,
                       work / "runs", a.speed_mps, scenario="soak",
                       gateway_extra={"replan_period_s": 0.5}, mode=a.mode)
    fleet = Fleet(cfg)
    watch = Watch()
    session = None
    rss: list[tuple[float, int]] = []
    status: dict[str, Any] | None = None
    probe: StatusProbe | None = None
    uav_sent = uav_dropped = -1
    t0 = time.monotonic()

    def say(msg: str) -> None:
        print(f"[{time.monotonic() - t0:6.1f} s] {msg}", flush=True)

    try:
        say(f"field {rows}x{cols} boxes; starting the gateway")
        gw = fleet.start_gateway(timeout=120)
        session = open_session({"mode": "peer", "connect": [f"tcp/127.0.0.1:{z_port}"],
                                "listen": []})
        # waypoints come straight from the gateway; UGV states are not routed to us (peers
        # connected only to the gateway), so those are counted from the status and recording
        subs = [session.declare_subscriber(f"fieldgw/{FIELD_ID}/ugv/*/waypoint", watch.on_wp)]
        fleet.start_ugvs(fpath, FIELD_ID, names, starts, z_port, a.speed_mps, timeout=120)
        probe = StatusProbe(session, FIELD_ID).start()
        say(f"{a.ugvs} mock UGVs up; starting the mock UAV (5 tracks at 5 Hz)")
        uav = fleet.start_other(PY + ["mock", "uav", "--mavlink",
                                      f"udpout:127.0.0.1:{mav_port}", "--field", str(fpath),
                                      "--scenario", str(scen)])
        t_run = time.monotonic()
        next_log = t_run + 30
        while time.monotonic() - t_run < run_s:
            if gw.poll() is not None:
                raise RuntimeError(f"gateway exited early with {gw.poll()}: "
                                   f"{gw.stderr_text()[-1500:]}")
            el = time.monotonic() - t_run
            kb = vmrss_kb(gw.pid)
            if kb is not None:
                rss.append((el, kb))
            if time.monotonic() >= next_log:
                say(f"running: gateway RSS {(kb or 0) / 1024:.0f} MiB")
                next_log += 30
            time.sleep(min(2.0, max(0.0, run_s - el)))
        # the UAV first (SIGINT: it reports what it sent), then the status, then the gateway
        uav.popen.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            uav.popen.wait(timeout=10)
        time.sleep(0.5)
        m = re.search(r"sent (\d+) frames, dropped (\d+)", uav.stderr_text())
        if m:
            uav_sent, uav_dropped = int(m.group(1)), int(m.group(2))
        probe.stop()
        status = query_status(session, FIELD_ID)
        rss_end = vmrss_kb(gw.pid)
        with watch.lock:
            seen_wps = watch.waypoints
        del subs
        say("stopping the gateway (SIGINT)")
        code, result = fleet.stop_gateway(sig_timeout_s=60)
    finally:
        if session is not None:
            session.close()
        fleet.stop()
    rec = result.get("recording")
    if not rec:
        print(f"no recording (gateway exit {code}); RESULT {result}")
        return 1
    from adapters.mcap_read import open_recording

    dec: list[float] = []
    n_mav = n_state = n_wp = 0
    with open_recording(rec) as r:
        counts = r.counts()
        for _topic, _t, data in r.messages(["/planner/step"]):
            dec.append(float(json.loads(data)["decision_time_s"]))
    for topic, n in counts.items():
        if topic == "/mavlink/in":
            n_mav = n
        elif topic.startswith("/zenoh/in/") and topic.endswith("/state"):
            n_state += n
        elif topic.startswith("/zenoh/out/") and topic.endswith("/waypoint"):
            n_wp += n
    size = Path(rec).stat().st_size
    base = next((kb for el, kb in rss if el >= warm_s), rss[0][1] if rss else None)
    end_kb = rss_end if rss_end is not None else (rss[-1][1] if rss else None)
    growth = (end_kb - base) / base if base and end_kb else float("nan")
    ctr = (status or {}).get("counters", {})
    ok_names = ("accepted", "rx_", "tx_", "status_queries")
    rejected = {k: v for k, v in ctr.items() if "rejected" in k and v and not any(
        k.split("rejected_", 1)[1].startswith(o) for o in ok_names)}
    prog = (status or {}).get("progress", {})
    print()
    print(f"soak: mode {a.mode}, {rows}x{cols} boxes, {a.ugvs} UGVs at {a.speed_mps} m/s, 5 tracks at 5 Hz, "
          f"{run_s / 60:.1f} min wall; gateway exit {code} ({result.get('reason')})")
    print(f"{'what':<40} {'measured':>16} {'target':>14}")
    print(f"{'planner steps':<40} {len(dec):>16}")
    print(f"{'decision time p50':<40} {pct(dec, 50) * 1e3:>13.1f} ms")
    ok = pct(dec, 99) <= TARGET_P99_S
    print(f"{'decision time p99':<40} {pct(dec, 99) * 1e3:>13.1f} ms {'<= 120 ms':>14} "
          f"{'MET' if ok else 'NOT MET'} (was {BASELINE_P99_S * 1e3:.0f} ms: now "
          f"{pct(dec, 99) / BASELINE_P99_S:.2f}x)")
    st = [v * 1e3 for v in (probe.times_s if probe else [])]
    missed = probe.missed if probe else 0
    st_ok = bool(st) and max(st) <= TARGET_STATUS_S * 1e3 and not missed
    print(f"{'status answer p99 / max':<40} {pct(st, 99):>6.1f} / {max(st, default=0):.1f} ms "
          f"{'<= 50 ms':>14} {'MET' if st_ok else 'NOT MET'} ({len(st)} answers, {missed} "
          "unanswered)")
    print(f"{'decision time max':<40} {max(dec, default=float('nan')) * 1e3:>13.1f} ms")
    print(f"{f'gateway RSS after warm-up ({warm_s:.0f} s)':<40} "
          f"{(base or 0) / 1024:>12.1f} MiB")
    print(f"{'gateway RSS at end':<40} {(end_kb or 0) / 1024:>12.1f} MiB")
    print(f"{'RSS growth':<40} {growth * 100:>14.1f} % {'< 10 %':>14} "
          f"{'MET' if growth < TARGET_GROWTH else 'NOT MET'}")
    drop_mav = uav_sent - n_mav if uav_sent >= 0 else None
    print(f"{'MAVLink datagrams sent by the UAV':<40} {uav_sent:>16}")
    print(f"{'  /mavlink/in recorded':<40} {n_mav:>16}")
    print(f"{'  status counter datagrams':<40} {ctr.get('datagrams', '?'):>16}")
    print(f"{'  dropped (sent - recorded)':<40} {drop_mav if drop_mav is not None else '?':>16} "
          f"{'0':>14} {'MET' if drop_mav == 0 else 'NOT MET'}")
    print(f"{'  UAV mock local drops (socket errors)':<40} {uav_dropped:>16}")
    print(f"{'UGV states: status counter rx_state':<40} "
          f"{ctr.get('zenoh_rx_state', ctr.get('zenoh_rejected_rx_state', '?')):>16}")
    print(f"{'  /zenoh/in/.../state recorded':<40} {n_state:>16}")
    print(f"{'plan jobs replaced by newer (cancelled)':<40} "
          f"{ctr.get('planner_jobs_replaced', '?'):>16}")
    print(f"{'waypoints: gateway counter':<40} {ctr.get('waypoints', '?'):>16}")
    print(f"{'  /zenoh/out/.../waypoint recorded':<40} {n_wp:>16}")
    print(f"{'  bench subscriber saw (before stop)':<40} {seen_wps:>16}")
    print(f"{'rejected/garbage (status, non-zero)':<40} {json.dumps(rejected):>16}")
    print(f"{'MCAP size':<40} {size / 1e6:>13.1f} MB  ({size / run_s / 1e3:.0f} kB/s)")
    print(f"{'covered at stop':<40} {100 * float(prog.get('covered_fraction', 0)):>14.1f} %")
    print(f"recording: {rec}")
    if rss:
        step = max(1, len(rss) // 8)
        print("RSS over time: " + ", ".join(f"{el:.0f}s {kb / 1024:.0f}MiB"
                                            for el, kb in rss[::step]))
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
