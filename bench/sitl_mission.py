"""The demo mission on real ArduRover firmware, at SITL speedup 1 (issue #15's figures).

    python bench/sitl_mission.py [--sitl DIR] [--speedup 1] [--runs plain,freeze,manual,mock]
                                 [--out DIR] [--json OUT.json]

Each run is ``fieldgw demo --sitl DIR`` (three ArduRover 4.6.2 SITL rovers, each behind its
``fieldgw ugv-bridge``, the mock UAV with the tractor, the gateway; docs/rover-bridge.md "The
demo on SITL") to its end. The figures come from the rovers' own telemetry, not from the
gateway: their positions as the bridges report them (the autopilot's GLOBAL_POSITION_INT,
recorded by the gateway; :func:`gateway.recordings.tracking.tracking`), and their modes from
the autopilots' own HEARTBEATs, read by this bench as a ground station on each rover's free
SERIAL1 port.

Runs:

- ``plain``: the mission. Nodes reached within 1 m by a rover's own position, metres driven
  over the plant rows, cross-track error p95 while moving, nearest rover-to-tractor, mission
  time (UAV up to the end).
- ``freeze``: the gateway stopped (SIGSTOP) for 6 s once 30 % is covered: each rover's first
  HOLD on its own HEARTBEAT after the freeze (target 2.5 s), and the mission completes.
- ``manual``: once 30 % is covered this bench, as a ground station on ugv2's SERIAL1, switches
  ugv2 to MANUAL: ugv2's mode to the end (it must stay MANUAL), and the mission completes with
  the other two.
- ``mock``: the same demo on the mock UGVs (``fieldgw demo --speedup 1``), for the mission
  time beside the real rovers'.

Targets (issue #15): 64/64 nodes within 1 m, cross-track p95 <= 0.5 m, <= 0.5 m over the
plants, never closer than 1 m to the tractor; HOLD within 2.5 s of a frozen gateway. About
4 minutes a run at speedup 1 (bring-up 10 s of it). Needs ../shared/ardupilot-sitl/ or
``$FIELDGW_SITL_DIR``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gateway.recordings.tracking import tracking  # noqa: E402
from planner.field import parse_field  # noqa: E402

HOLD, MANUAL = 4, 0
FREEZE_S = 6.0
AT_COVERED = 30


class Gcs(threading.Thread):
    """A listening ground station on one rover's SERIAL1: the autopilot's HEARTBEATs
    (monotonic time, custom mode, armed)."""

    def __init__(self, ugv: str, port: int) -> None:
        super().__init__(daemon=True, name=f"gcs-{ugv}")
        self.ugv, self.port = ugv, port
        self.hb: list[tuple[float, int, bool]] = []
        self.stop = threading.Event()
        self.mav: Any = None

    def run(self) -> None:
        from pymavlink import mavutil

        for _ in range(50):
            try:
                self.mav = mavutil.mavlink_connection(f"tcp:127.0.0.1:{self.port}",
                                                      source_system=254, source_component=190)
                break
            except OSError:
                time.sleep(0.2)
        if self.mav is None:
            return
        while not self.stop.is_set():
            m = self.mav.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if m is None or m.get_srcComponent() != 1 or m.type == 6:   # 6: a GCS
                continue
            self.hb.append((time.monotonic(), int(m.custom_mode),
                            bool(m.base_mode & 128)))

    def set_mode(self, mode: int) -> None:
        from pymavlink.dialects.v20 import common as mv

        for _ in range(3):
            self.mav.mav.set_mode_send(1, mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
            time.sleep(0.2)


def _gateway_pid(out: Path) -> int | None:
    want = str(out / "mission.toml")
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        with contextlib.suppress(OSError):
            argv = (d / "cmdline").read_bytes().split(b"\0")
            if b"run" in argv and want.encode() in argv:
                return int(d.name)
    return None


def run_once(kind: str, sitl: Path, speedup: float, out: Path) -> dict[str, Any]:
    """One demo run of ``kind`` (see the module doc) and its figures."""
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "gateway", "demo", "--out", str(out)]
    if kind == "mock":
        cmd += ["--speedup", f"{speedup:g}"]
    else:
        cmd += ["--sitl", str(sitl), "--sitl-speedup", f"{speedup:g}"]
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, start_new_session=True)
    assert p.stdout is not None
    lines: list[str] = []
    gcs: dict[str, Gcs] = {}
    fig: dict[str, Any] = {"run": kind, "speedup": speedup}
    acted = False
    t_uav = None
    try:
        for line in p.stdout:
            lines.append(line.rstrip())
            print(f"  {kind}: {line.rstrip()}", flush=True)
            m = re.search(r"(ugv\d): ArduRover SITL .* SERIAL1 tcp:127\.0\.0\.1:(\d+)", line)
            if m:
                gcs[m.group(1)] = Gcs(m.group(1), int(m.group(2)))
            if "SITL rovers ready" in line:   # connected once up (pymavlink retries loudly)
                for g in gcs.values():
                    g.start()
            if "mock UAV flying" in line and t_uav is None:
                t_uav = time.monotonic()
            c = re.search(r"covered (\d+)%", line)
            if c and not acted and int(c.group(1)) >= AT_COVERED and kind in ("freeze", "manual"):
                acted = True
                if kind == "freeze":
                    pid = _gateway_pid(out)
                    assert pid is not None, "gateway process not found"
                    t_freeze = time.monotonic()
                    os.kill(pid, signal.SIGSTOP)
                    time.sleep(FREEZE_S)          # the freeze itself (issue #15: 6 s)
                    os.kill(pid, signal.SIGCONT)
                    fig["t_freeze"] = t_freeze
                else:
                    t_manual = time.monotonic()
                    gcs["ugv2"].set_mode(MANUAL)
                    fig["t_manual"] = t_manual
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout=30)
        for g in gcs.values():
            g.stop.set()
            if g.is_alive():
                g.join(timeout=2)
    t_end = time.monotonic()
    fig["exit_code"] = p.returncode
    fig["last_line"] = lines[-1] if lines else ""
    fig["mission_s"] = round(t_end - t_uav, 1) if t_uav else None
    fig["wall_s"] = round(t_end - t0, 1)
    rec = next((m.group(1) for ln in lines if (m := re.search(r"recording: (\S+)", ln))), None)
    if rec:
        f = parse_field(json.loads((out / "field.geojson").read_text()), "field.geojson")
        t = tracking(Path(rec), f)
        fig.update(nodes=t.n_nodes, reached_1m=t.reached(1.0),
                   worst_node_m=round(float(t.nearest_m.max()), 2),
                   over_plants_m=round(t.over_m, 2), driven_m=round(t.driven_m, 1),
                   xte_p95_m=round(t.xte_p95_m(), 3),
                   xte_max_m=round(float(t.xte_m.max()), 3) if len(t.xte_m) else None,
                   min_tractor_m=round(t.min_machine_m, 2))
    if "t_freeze" in fig:
        tf = fig.pop("t_freeze")
        fig["hold_after_freeze_s"] = {
            u: (round(min(t for t, mode, _a in g.hb if t > tf and mode == HOLD) - tf, 2)
                if any(t > tf and mode == HOLD for t, mode, _a in g.hb) else None)
            for u, g in sorted(gcs.items())}
    if "t_manual" in fig:
        tm = fig.pop("t_manual")
        after = [mode for t, mode, _a in gcs["ugv2"].hb if t > tm + 1.0]
        fig["ugv2_modes_after_manual"] = sorted(set(after))
        fig["ugv2_stayed_manual"] = bool(after) and all(m == MANUAL for m in after)
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sitl", default=os.environ.get("FIELDGW_SITL_DIR",
                                                     str(ROOT.parent / "shared" / "ardupilot-sitl")))
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--runs", default="plain,freeze,manual,mock")
    ap.add_argument("--out", default="/tmp/fieldgw-sitl-bench")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    # killed (SIGTERM, SIGHUP): through run_once's finally, which stops the demo (its own
    # session: without this it ran on, with its SITL rovers, after the benchmark was gone)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda n, _f: sys.exit(128 + n))
    sitl = Path(a.sitl)
    if (sitl / "ardupilot-sitl").is_dir():
        sitl = sitl / "ardupilot-sitl"
    if not (sitl / "ardurover").is_file():
        sys.exit(f"no ArduRover SITL in {sitl} (give --sitl DIR or set FIELDGW_SITL_DIR)")
    results = []
    for kind in a.runs.split(","):
        results.append(run_once(kind, sitl, a.speedup, Path(a.out) / kind))
    print("\nFIGURES (rovers' own telemetry; targets: 64/64 within 1 m, over plants <= 0.5 m, "
          "cross-track p95 <= 0.5 m, tractor >= 1 m, HOLD <= 2.5 s)")
    mock = next((r for r in results if r["run"] == "mock"), None)
    for r in results:
        extra = ""
        if mock and r is not mock and r.get("mission_s") and mock.get("mission_s"):
            extra = f" ({r['mission_s'] / mock['mission_s']:.2f}x the mock UGVs' time)"
        print(f"{r['run']:>7}: exit {r['exit_code']}, mission {r.get('mission_s')} s{extra}; "
              f"{r.get('reached_1m')}/{r.get('nodes')} within 1 m (worst {r.get('worst_node_m')} m)"
              f", over plants {r.get('over_plants_m')} m of {r.get('driven_m')} m, cross-track "
              f"p95 {r.get('xte_p95_m')} m, tractor >= {r.get('min_tractor_m')} m")
        if "hold_after_freeze_s" in r:
            print(f"         HOLD after the gateway froze (s): {r['hold_after_freeze_s']}")
        if "ugv2_stayed_manual" in r:
            print(f"         ugv2 after the ground station's MANUAL: modes "
                  f"{r['ugv2_modes_after_manual']}, stayed MANUAL: {r['ugv2_stayed_manual']}")
        print(f"         {r['last_line']}")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
