"""Gateway latency: a detection datagram leaving the UAV to the changed waypoint arriving at
a Zenoh subscriber, on ~1k- and ~5k-node fields with 10 mock UGVs; and ``replay --check``
speed against the recording's real duration.

The bench is its own UAV (MAVLink 2 over UDP through :class:`MavlinkEncoder`: HEARTBEAT at
1 Hz, ADSB_VEHICLE detections), so it knows when each detection datagram leaves. To make a
detection *change* a waypoint at a known moment it keeps every UGV trapped: stationary
obstacles sit on every neighbour of the node a UGV holds (so the gateway holds it). A probe
moves one of those obstacles off the field (one ADSB_VEHICLE datagram): the UGV's only free
neighbour opens and its next waypoint must change from "hold" to a move. The time from that
datagram's ``sendto`` to the move waypoint arriving at the bench's own Zenoh subscriber is
the "changed" latency; the time to the next waypoint of any UGV is the "any" figure. When a
UGV is sent to a node, obstacles are placed around that node (and on the node it left)
before it arrives, so it is trapped again there.

From the recording: the gateway-internal part (datagram received -> waypoint published, log
times of ``/mavlink/in`` and ``/zenoh/out/...``) and the planner decision times.

    python bench/gateway_latency.py                   # 16x16 and 25x50 boxes, ~2.5 min
    python bench/gateway_latency.py --probe-s 120     # more samples
"""

from __future__ import annotations

import argparse
import contextlib
import json
import queue
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _conditions import CpuMeter, conditions, format_conditions, format_cpu  # noqa: E402
from _procs import (  # noqa: E402
    ROOT,
    Fleet,
    StatusProbe,
    free_port,
    free_tcp_port,
    grid_field_file,
    mission_toml,
    spread_starts,
    work_dir,
)

from adapters.mavlink_codec import MavlinkEncoder  # noqa: E402
from adapters.zenoh_session import open_session  # noqa: E402
from planner.field import Field, load_field  # noqa: E402
from planner.model import Obstacle, Params  # noqa: E402
from planner.weights import edge_weights  # noqa: E402

TARGET_P99_1K_S = 0.030          # issue #11: 1k nodes <= 30 ms (was 43 ms)
TARGET_P99_5K_S = 0.060          # 5k nodes <= 60 ms (was 144 ms)
TARGET_P99_S = {"16x16": TARGET_P99_1K_S, "25x50": TARGET_P99_5K_S}
TARGET_STATUS_S = 0.050          # the status queryable answers within 50 ms throughout
BASELINE_P99_S = {"16x16": 0.043, "25x50": 0.144}
TARGET_REPLAY_X = 100.0
FIELD_ID = "bench"


@dataclass
class Ugv:
    name: str
    node: int
    status: str = "init"            # init | held | released | moving
    traps: list[int] = field(default_factory=list)
    release: tuple[int, int, int] | None = None     # (track id, node opened, t_send_ns)
    held_since_ns: int = 0


class Uav:
    """The bench's MAVLink sender: heartbeats and stationary obstacle tracks, refreshed."""

    def __init__(self, f: Field, port: int) -> None:
        self.f = f
        self.enc = MavlinkEncoder(1, 1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.target = ("127.0.0.1", port)
        self.lock = threading.Lock()
        self.active: dict[int, tuple[float, float]] = {}
        self.sent = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)

    def send_track(self, tid: int, x: float, y: float) -> tuple[int, bytes]:
        """One ADSB_VEHICLE datagram now; returns (t_send_ns, datagram)."""
        lat, lon = self.f.frame.to_geodetic(x, y)
        with self.lock:
            data = self.enc.adsb_vehicle(tid, float(lat), float(lon), self.f.frame.alt0_m,
                                         0.0, 0.0, 19, f"B{tid % 10000}")
            t = time.time_ns()
            self.sock.sendto(data, self.target)
            self.sent += 1
        return t, data

    def heartbeat(self) -> None:
        with self.lock:
            self.sock.sendto(self.enc.heartbeat(), self.target)
            self.sent += 1

    def place(self, tid: int, x: float, y: float) -> None:
        with self.lock:
            self.active[tid] = (x, y)
        self.send_track(tid, x, y)

    def remove(self, tid: int, park: tuple[float, float]) -> tuple[int, bytes]:
        """Move track ``tid`` off the field (where it weighs nothing) and stop refreshing it."""
        with self.lock:
            self.active.pop(tid, None)
        return self.send_track(tid, *park)

    def obstacles(self) -> list[Obstacle]:
        with self.lock:
            return [Obstacle(t, x, y, 0.0, 0.0) for t, (x, y) in self.active.items()]

    def _loop(self) -> None:
        nxt_hb = nxt_trk = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= nxt_hb:
                self.heartbeat()
                nxt_hb = now + 1.0
            if now >= nxt_trk:
                with self.lock:
                    items = list(self.active.items())
                for tid, (x, y) in items:
                    with self.lock:
                        if tid not in self.active:
                            continue
                    self.send_track(tid, x, y)
                nxt_trk = now + 1.0
            self._stop.wait(0.05)

    def start(self) -> None:
        self.heartbeat()
        self._t.start()

    def close(self) -> None:
        self._stop.set()
        if self._t.is_alive():
            self._t.join(2)
        self.sock.close()


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def run_field(rows: int, cols: int, n_ugvs: int, n_trapped: int, probe_s: float,
              interval_s: float, speed_mps: float, work: Path, mode: str = "complete",
              warmup_s: float = 5.0) -> dict[str, Any]:
    """One field size: start everything, probe for ``warmup_s`` + ``probe_s`` s (the samples
    of the first ``warmup_s`` s are kept apart, out of the percentiles), stop, read the
    recording. The CPU of the bench's processes and of the machine is measured over the
    probing."""
    fpath = grid_field_file(work, rows, cols)
    f = load_field(fpath)
    nbrs: list[list[int]] = [[] for _ in range(f.n_nodes)]
    for s, d in zip(f.src.tolist(), f.dst.tolist(), strict=True):
        nbrs[s].append(d)
    hi = f.xy_m.max(axis=0)
    park = (float(hi[0]) + 15.0, float(hi[1]) + 15.0)
    params = Params()
    names = [f"ugv{i + 1}" for i in range(n_ugvs)]
    starts = spread_starts(rows, cols, n_ugvs)
    mav_port, z_port = free_port(socket.SOCK_DGRAM), free_tcp_port()
    cfg = mission_toml(work / f"mission-{rows}x{cols}.toml", fpath, FIELD_ID, names, starts,
                       mav_port, z_port, work / "runs", speed_mps, mode=mode)
    fleet = Fleet(cfg)
    timings = work / f"timings-{rows}x{cols}.jsonl"
    timings.unlink(missing_ok=True)
    uav = Uav(f, mav_port)
    session = None
    ugvs = {n: Ugv(n, s) for n, s in zip(names[:n_trapped], starts, strict=False)}
    probe: StatusProbe | None = None
    meter: CpuMeter | None = None
    cpu: dict[str, Any] = {}
    cond = conditions()
    warm_end_ns = 0
    node_of = dict(zip(names, starts, strict=True))      # every UGV's last waypoint node
    next_tid = [100_000]
    inbox: queue.Queue[tuple[int, str, dict[str, Any]]] = queue.Queue()
    changed: list[dict[str, Any]] = []
    any_lat: list[tuple[int, float]] = []
    pending_any: list[int] = []
    timeouts = 0
    other_target = 0
    started = False       # the mission's first move seen (it holds the fleet until it starts)
    stray_moves = 0
    t_start = time.monotonic()

    def trap(u: Ugv, at: int, also: int | None) -> None:
        for tid in u.traps:                  # the old cage goes off the field at once
            if tid in uav.active:
                uav.remove(tid, park)
        u.traps = []
        for x in nbrs[at] + ([also] if also is not None and also != at else []):
            tid = next_tid[0]
            next_tid[0] += 1
            uav.place(tid, float(f.xy_m[x][0]), float(f.xy_m[x][1]))
            u.traps.append(tid)

    def on_wp(sample: Any) -> None:
        t = time.time_ns()
        key = str(sample.key_expr)
        with contextlib.suppress(ValueError, IndexError):
            inbox.put((t, key.split("/")[3], json.loads(sample.payload.to_bytes())))

    try:
        fleet.start_gateway(env={"FIELDGW_TIMINGS": str(timings)})
        uav.start()
        for u in ugvs.values():                # trapped before they join
            trap(u, u.node, None)
        session = open_session({"mode": "peer", "connect": [f"tcp/127.0.0.1:{z_port}"],
                                "listen": []})
        sub = session.declare_subscriber(f"fieldgw/{FIELD_ID}/ugv/*/waypoint", on_wp)
        fleet.start_ugvs(fpath, FIELD_ID, names, starts, z_port, speed_mps)
        probe = StatusProbe(session, FIELD_ID).start()
        t_up = time.monotonic() - t_start
        meter = CpuMeter().start()
        warm_end_ns = time.time_ns() + int(warmup_s * 1e9)
        probe_end = time.monotonic() + warmup_s + probe_s
        next_probe = time.monotonic() + 1.0
        rr = 0
        while time.monotonic() < probe_end:
            try:
                t, name, wp = inbox.get(timeout=0.01)
            except queue.Empty:
                t = 0
            if t:
                started = started or not wp.get("hold")
                got = ugvs.get(name)
                node_of[name] = int(wp["node"])
                for ts in pending_any:
                    if t > ts:
                        any_lat.append((ts, (t - ts) / 1e9))
                pending_any = [ts for ts in pending_any if t <= ts]
                if got is not None:
                    u = got
                    node = int(wp["node"])
                    if wp.get("hold"):
                        if u.status != "released":
                            u.status, u.node, u.held_since_ns = "held", node, t
                    else:
                        if u.status == "released" and u.release is not None:
                            tid, w, ts = u.release
                            changed.append({"ugv": name, "seq": int(wp["seq"]), "t_send": ts,
                                            "t_recv": t, "tid": tid, "node": node,
                                            "lat_s": (t - ts) / 1e9})
                            other_target += node != w
                            u.release = None
                        else:
                            stray_moves += 1
                        prev = u.node
                        u.status, u.node = "moving", node
                        trap(u, node, prev)
            now = time.monotonic()
            for u in ugvs.values():           # a release that changed nothing
                if u.status == "released" and u.release is not None and \
                        time.time_ns() - u.release[2] > 3e9:
                    timeouts += 1
                    u.status, u.release = "held", None
                    u.held_since_ns = time.time_ns()
            if now < next_probe or not started:
                continue
            next_probe = now + interval_s
            obs = uav.obstacles()
            busy = set(node_of.values())
            for k in range(len(ugvs)):
                u = ugvs[names[(rr + k) % len(ugvs)]]
                if u.status != "held" or time.time_ns() - u.held_since_ns < 0.3e9:
                    continue
                cand = [(tid, x) for tid, x in zip(u.traps, nbrs[u.node], strict=False)
                        if x not in busy]
                pick = None
                for tid, x in cand:
                    ew = edge_weights(f, [o for o in obs if o.track_id != tid], (
                        np.zeros(f.n_edges)), params)
                    e = f.edge_index(u.node, x)
                    if not ew.danger[x] and e >= 0 and not ew.blocked[e]:
                        pick = (tid, x)
                        break
                if pick is None:
                    continue
                ts, _ = uav.remove(pick[0], park)
                u.status, u.release = "released", (pick[0], pick[1], ts)
                pending_any.append(ts)
                rr = (rr + k + 1) % len(ugvs)
                break
        del sub
        cpu = meter.stop()
        probe.stop()
        code, result = fleet.stop_gateway()
    finally:
        if meter is not None and not cpu:
            cpu = meter.stop()
        if session is not None:
            session.close()
        uav.close()
        fleet.stop()
    rec = result.get("recording")
    warm = [c for c in changed if c["t_send"] < warm_end_ns]
    changed = [c for c in changed if c["t_send"] >= warm_end_ns]
    cond["load1_before"], cond["load1_after"] = cpu.get("load_before"), cpu.get("load_after")
    out: dict[str, Any] = {"field": f"{rows}x{cols}", "nodes": f.n_nodes, "ugvs": n_ugvs,
                           "trapped": n_trapped, "conditions": cond, "cpu": cpu,
                           "warmup": [c["lat_s"] for c in warm], "warmup_s": warmup_s,
                           "changed": [c["lat_s"] for c in changed],
                           "any": [v for ts, v in any_lat if ts >= warm_end_ns],
                           "timeouts": timeouts, "other_target": other_target,
                           "stray_moves": stray_moves, "gateway_exit": code,
                           "recording": rec, "startup_s": t_up, "datagrams_sent": uav.sent,
                           "status": probe.times_s if probe else [],
                           "status_missed": probe.missed if probe else 0}
    if rec:
        out.update(recording_figures(Path(rec), changed, timings))
    return out


STAGES = ("to_gw", "queued", "core", "send", "to_worker", "solve", "solve_cpu", "weights",
          "back", "hop", "publish")
STAGE_HELP = ("to_gw: sendto -> /mavlink/in (UDP, the loop waking up); queued: -> the core asked "
              "for the job (behind a job in flight); core: -> job handed to the worker "
              "(decode, tracks, snapshot); send: pickling + pipe write; to_worker: -> the "
              "worker has it (pipe, an interrupted job's unwinding, a core to run on); "
              "solve: weights + step, wall (solve_cpu: its CPU time, weights: its weights "
              "part); back: answer -> reader thread; hop: reader thread -> the loop handles "
              "it; publish: -> waypoint published")


def _timings(path: Path | None) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    if path is None or not path.exists():
        return out
    for line in path.read_text().splitlines():
        with contextlib.suppress(ValueError, KeyError):
            d = json.loads(line)
            out[int(d["job"])] = d
    return out


def recording_figures(path: Path, changed: list[dict[str, Any]],
                      timings_path: Path | None = None) -> dict[str, Any]:
    """Gateway-internal latency, decision times and where the time goes, from the recording
    and the planner worker's timings (``FIELDGW_TIMINGS``, planner_worker.py)."""
    from adapters.mcap_read import open_recording

    want = {(c["ugv"], c["seq"]): c for c in changed}
    tim = _timings(timings_path)
    inside: list[float] = []
    to_gw: list[float] = []
    decision: list[float] = []
    decision_cpu: list[float] = [d["cpu_s"] for d in tim.values() if "cpu_s" in d]
    parts: dict[str, list[float]] = {k: [] for k in STAGES}
    last_step: dict[str, Any] | None = None
    last_done: tuple[int, int] | None = None       # (job, now_ns) of the last PlanDone
    with open_recording(path) as r:
        span = r.time_span()
        mav_in = [t for topic, t, _ in r.messages(["/mavlink/in"])]
        mav_in_arr = np.asarray(mav_in, dtype=np.int64)
        for topic, t, data in r.messages():
            if topic == "/gateway/events":
                with contextlib.suppress(ValueError, KeyError, TypeError):
                    ev = json.loads(data)
                    if ev["event"].get("type") == "PlanDone":
                        last_done = (int(ev["event"]["job"]), int(ev["now_ns"]))
            elif topic == "/planner/step":
                last_step = json.loads(data)
                last_step["_log_ns"] = t
                decision.append(float(last_step["decision_time_s"]))
            elif topic.startswith("/zenoh/out/") and topic.endswith("/waypoint"):
                ugv = topic.split("/")[-2]
                wp = json.loads(data)
                c = want.get((ugv, int(wp["seq"])))
                if c is None:
                    continue
                # the release datagram: the first /mavlink/in at or after its send time
                i = int(np.searchsorted(mav_in_arr, c["t_send"]))
                if i >= len(mav_in_arr):
                    continue
                t_in = int(mav_in_arr[i])
                to_gw.append((t_in - c["t_send"]) / 1e9)
                inside.append((t - t_in) / 1e9)
                parts["to_gw"].append((t_in - c["t_send"]) / 1e9)
                st = last_step
                tm = tim.get(last_done[0]) if last_done is not None else None
                if st is None or tm is None or last_done is None:
                    continue
                t_req = max(int(st.get("t_request_ns", t_in)), t_in)
                parts["queued"].append((t_req - t_in) / 1e9)
                parts["core"].append(max(0, tm["t_submit_ns"] - t_req) / 1e9)
                parts["send"].append((tm["t_sent_ns"] - tm["t_submit_ns"]) / 1e9)
                parts["to_worker"].append((tm["t_worker_ns"] - tm["t_sent_ns"]) / 1e9)
                parts["solve"].append((tm["t_done_ns"] - tm["t_worker_ns"]) / 1e9)
                parts["solve_cpu"].append(float(tm["cpu_s"]))
                parts["weights"].append(float(tm["weights_s"]))
                parts["back"].append((tm["t_read_ns"] - tm["t_done_ns"]) / 1e9)
                parts["hop"].append((last_done[1] - tm["t_read_ns"]) / 1e9)
                parts["publish"].append((t - last_done[1]) / 1e9)
    return {"span_s": (span[1] - span[0]) / 1e9 if span else float("nan"),
            "inside": inside, "to_gateway": to_gw, "decision": decision,
            "decision_cpu": decision_cpu, "parts": parts,
            "job_bytes": [d["bytes"] for d in tim.values() if "bytes" in d]}


def replay_speed(path: Path, span_s: float) -> tuple[float, int, float]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "gateway", "replay", str(path), "--check"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    dt = time.perf_counter() - t0
    return dt, p.returncode, span_s / dt if dt > 0 else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--fields", default="16x16,25x50", help="RxC boxes, comma-separated")
    ap.add_argument("--ugvs", type=int, default=10)
    ap.add_argument("--trapped", type=int, default=3,
                    help="UGVs kept caged by obstacles and probed; the others drive freely")
    ap.add_argument("--probe-s", type=float, default=40.0, help="probing time per field")
    ap.add_argument("--warmup-s", type=float, default=5.0,
                    help="probing time per field before the measured --probe-s; its samples "
                         "are printed apart and left out of the percentiles")
    ap.add_argument("--interval-s", type=float, default=0.25, help="time between probes")
    ap.add_argument("--speed-mps", type=float, default=4.0, help="mock UGV speed")
    ap.add_argument("--mode", default="complete", choices=["complete", "greedy", "paper"],
                    help="planner mode (greedy: the rule the baselines were measured with)")
    ap.add_argument("--out", default="", help="keep the work folder here (default: temp)")
    a = ap.parse_args(argv)
    work, tmp = work_dir(a.out, "fieldgw-latency-")
    results = []
    try:
        for spec in a.fields.split(","):
            r, c = (int(v) for v in spec.lower().split("x"))
            print(f"field {r}x{c} boxes: starting gateway + {a.ugvs} mock UGVs ...", flush=True)
            res = run_field(r, c, a.ugvs, min(a.trapped, a.ugvs), a.probe_s, a.interval_s,
                            a.speed_mps, work, a.mode, a.warmup_s)
            if res.get("recording"):
                dt, code, ratio = replay_speed(Path(res["recording"]), res["span_s"])
                res.update(replay_s=dt, replay_exit=code, replay_x=ratio)
            results.append(res)
            print(f"  {len(res['changed'])} changed-waypoint samples, {res['timeouts']} "
                  f"releases with no change in 3 s, gateway exit {res['gateway_exit']}",
                  flush=True)
        print()
        print("conditions (every figure below was measured in these; the percentiles leave "
              "out the warm-up, the first --warmup-s of probing):")
        for res in results:
            cd, cpu = res["conditions"], res["cpu"]
            print(f"{res['field']:>7}: {format_conditions(cd)}; warm-up {res['warmup_s']:.0f} s "
                  f"({len(res['warmup'])} samples left out, max "
                  f"{max(res['warmup'], default=float('nan')) * 1e3:.1f} ms)")
            if cpu:
                for line in format_cpu(cpu, int(cd["cores"] or 0)):
                    print(f"         {line}")
        print()
        print(f"{'field':>7} {'nodes':>6} {'n':>4} {'changed p50':>12} {'p99':>9} "
              f"{'max':>9} {'any p50':>9} {'p99':>9} {'in-gw p50':>10} {'p99':>9} "
              f"{'decide p50':>10} {'p99':>9} {'cpu p50':>8} {'p99':>8}  load 1-min")
        for res in results:
            ms = [v * 1e3 for v in res["changed"]]
            an = [v * 1e3 for v in res["any"]]
            ins = [v * 1e3 for v in res.get("inside", [])]
            de = [v * 1e3 for v in res.get("decision", [])]
            dc = [v * 1e3 for v in res.get("decision_cpu", [])]
            cd = res["conditions"]
            print(f"{res['field']:>7} {res['nodes']:>6} {len(ms):>4} {pct(ms, 50):>9.1f} ms "
                  f"{pct(ms, 99):>6.1f} ms {max(ms, default=float('nan')):>6.1f} ms "
                  f"{pct(an, 50):>6.1f} ms {pct(an, 99):>6.1f} ms {pct(ins, 50):>7.1f} ms "
                  f"{pct(ins, 99):>6.1f} ms {pct(de, 50):>7.1f} ms {pct(de, 99):>6.1f} ms "
                  f"{pct(dc, 50):>5.1f} ms {pct(dc, 99):>5.1f} ms  "
                  f"{cd['load1_before']:.2f} -> {cd['load1_after']:.2f}")
        print("(decide: the worker's weights + step, wall; cpu: the same, CPU time)")
        print()
        print("where the changed-waypoint time goes (ms, p50 / p99 / max); " + STAGE_HELP)
        for res in results:
            cols = res.get("parts", {})
            print(f"{res['field']:>7} " + "  ".join(
                f"{k} {pct(v, 50) * 1e3:.1f}/{pct(v, 99) * 1e3:.1f}/"
                f"{max(v, default=float('nan')) * 1e3:.1f}" for k, v in cols.items()))
            jb = res.get("job_bytes", [])
            if jb:
                print(f"{'':>7} a step job as sent to the worker: {pct(jb, 50) / 1e3:.1f} kB "
                      f"median, {max(jb) / 1e3:.1f} kB max")
        print()
        for res in results:
            target = TARGET_P99_S.get(res["field"])
            p99 = pct(res["changed"], 99)
            base = BASELINE_P99_S.get(res["field"])
            cd, cpu = res["conditions"], res["cpu"]
            wall = cpu.get("wall_s") or float("nan")
            others = cpu.get("others_s", float("nan")) / wall
            was = (f", before the planner process {base * 1e3:.0f} ms: now {p99 / base:.2f}x"
                   if base else "")
            met = "" if target is None else (
                f"target <= {target * 1e3:.0f} ms: {'MET' if p99 <= target else 'NOT MET'}; ")
            print(f"changed p99 on the {res['field']} field ({res['nodes']} nodes): "
                  f"{p99 * 1e3:.1f} ms -> {met}[{cd['cores']} cores (affinity "
                  f"{cd['affinity']}), load {cd['load1_before']:.2f} -> {cd['load1_after']:.2f}, "
                  f"other processes {others:.2f} cores, commit {cd['commit']}, python "
                  f"{cd['python']}, numpy {cd['numpy']}]{was}")
        for res in results:
            st = [v * 1e3 for v in res["status"]]
            print(f"status queryable on {res['field']}: {len(st)} answers, p50 "
                  f"{pct(st, 50):.1f} ms, p99 {pct(st, 99):.1f} ms, max "
                  f"{max(st, default=float('nan')):.1f} ms, {res['status_missed']} unanswered "
                  f"-> {'MET' if st and max(st) <= TARGET_STATUS_S * 1e3 and not res['status_missed'] else 'NOT MET'}"
                  f" (target <= {TARGET_STATUS_S * 1e3:.0f} ms throughout)")
        print()
        print(f"{'field':>7} {'recording span':>15} {'replay --check':>15} {'exit':>5} "
              f"{'x real time':>12} (target >= {TARGET_REPLAY_X:.0f}x)")
        for res in results:
            if "replay_s" in res:
                print(f"{res['field']:>7} {res['span_s']:>13.1f} s {res['replay_s']:>13.2f} s "
                      f"{res['replay_exit']:>5} {res['replay_x']:>11.0f}x "
                      f"{'MET' if res['replay_x'] >= TARGET_REPLAY_X else 'NOT MET'}")
        print()
        for res in results:
            print(f"{res['field']}: startup {res['startup_s']:.1f} s, datagrams sent "
                  f"{res['datagrams_sent']}, moves to another node than the opened one "
                  f"{res['other_target']}, moves not caused by a probe {res['stray_moves']}, "
                  f"recording {res['recording']}")
    finally:
        if tmp is not None and not a.out:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
