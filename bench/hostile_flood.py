"""Reproduce the hostile MAVLink flood of issue #12 against a running gateway, phase by phase.

::

    .venv/bin/python -m bench.hostile_flood --phases adsb          # one phase
    .venv/bin/python -m bench.hostile_flood --phases none,adsb,bad,far,adsb+bad+far

Each entry of ``--phases`` is one mission (the demo's 4x4-box field, 3 mock UGVs, the mock
UAV with the ``regular`` scenario, as in ``tests/fault_rig.py``) with that flood
(``tests/hostile_mavlink.py``) sent once the mission is 10 % covered; ``none`` is the
baseline. Printed per mission, as one JSON line: the planning step times (median and max,
ms) before and during/after the flood, the status round trips (max, ms), the number of
obstacles the planner saw (max), the counters, whether the run ended (covered or by SIGINT)
and whether its recording reads to the end.
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from tests.fault_rig import FaultRig, Rec
from tests.procs import start


def _ms(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {"n": 0}
    return {"n": len(xs), "median_ms": round(statistics.median(xs) * 1e3, 2),
            "p95_ms": round(sorted(xs)[int(0.95 * (len(xs) - 1))] * 1e3, 2),
            "max_ms": round(max(xs) * 1e3, 2)}


def run_one(root: Path, phases: list[str], speedup: float, rate_hz: float, adsb_s: float,
            mission_s: float, sigint_after_s: float | None) -> dict[str, Any]:
    out: dict[str, Any] = {"phases": phases or ["none"]}
    with FaultRig(root, scenario="regular", speedup=speedup, max_duration_s=mission_s) as rig:
        gw = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav()
        rig.wait_progress(0.10, 40)
        t_flood = time.time_ns()
        status_ms: list[float] = []
        stop_poll = threading.Event()

        def poll() -> None:
            while not stop_poll.is_set():
                t0 = time.perf_counter()
                try:
                    rig.status(timeout=5.0)
                    status_ms.append((time.perf_counter() - t0) * 1e3)
                except AssertionError:
                    if gw.popen.poll() is not None or gw.wait_line(r"^RESULT ", 0):
                        return           # the mission ended: no status to ask for
                    status_ms.append(5000.0)
                time.sleep(0.25)

        th = threading.Thread(target=poll, daemon=True)
        th.start()
        if phases:
            fl = start([sys.executable, "-m", "tests.hostile_mavlink", "--port",
                        str(rig.mav_port), "--field", str(rig.field_path), "--rate-hz",
                        str(rate_hz), "--phases", ",".join(phases), "--adsb-s", str(adsb_s)],
                       "READY flood", 30)
            rig.procs.append(fl)
            line = fl.wait_line(r"^SENT ", 300)
            out["sent"] = json.loads(line.split(" ", 1)[1]) if line else None
        t_end_flood = time.time_ns()
        if sigint_after_s is not None:
            time.sleep(sigint_after_s)
            gw.popen.send_signal(signal.SIGINT)
        try:
            res = rig.result(mission_s + 30)
        except AssertionError as e:
            res = {"reason": f"no RESULT: {str(e)[:200]}"}
        stop_poll.set()
        th.join(6)
        out["result"] = {k: res.get(k) for k in ("reason", "covered_fraction", "steps",
                                                 "exit_code")}
        out["counters"] = {k: v for k, v in (res.get("counters") or {}).items()
                           if v and k.startswith("mavlink")}
        recs = rig.recordings()
        try:
            rec = Rec(recs[-1])
            steps = rec.steps()
            before = [s["decision_time_s"] for t, s in steps if t < t_flood]
            during = [s["decision_time_s"] for t, s in steps if t_flood <= t <= t_end_flood]
            after = [s["decision_time_s"] for t, s in steps if t > t_end_flood]
            out["step_before"] = _ms(before)
            out["step_during"] = _ms(during)
            out["step_after"] = _ms(after)
            out["max_obstacles"] = max((len(s["inputs"]["obstacles"]) for _t, s in steps),
                                       default=0)
            out["max_hotspots"] = max((len(s["inputs"].get("hotspots", [])) for _t, s in steps),
                                      default=0)
            out["max_mud"] = max((len(s["inputs"]["mud"]) for _t, s in steps), default=0)
            out["recording"] = rec.end
        except Exception as e:  # noqa: BLE001 - a broken recording is a finding
            out["recording"] = f"unreadable: {type(e).__name__}: {e}"
        out["status_ms"] = {"n": len(status_ms), "max": round(max(status_ms, default=0), 1),
                            "median": round(statistics.median(status_ms), 1)
                            if status_ms else None}
        out["link_lost_lines"] = sum("UAV link lost" in ln
                                     for ln in gw.stderr_text().splitlines())
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.hostile_flood")
    p.add_argument("--phases", default="none,adsb,bad,far",
                   help="comma-separated missions; each is 'none' or phases joined by '+'")
    p.add_argument("--speedup", type=float, default=5.0)
    p.add_argument("--rate-hz", type=float, default=5000.0)
    p.add_argument("--adsb-s", type=float, default=10.0)
    p.add_argument("--mission-s", type=float, default=150.0)
    p.add_argument("--sigint-after-s", type=float, default=None,
                   help="SIGINT the gateway this long after the flood (else let it finish)")
    a = p.parse_args(argv)
    for entry in a.phases.split(","):
        phases = [] if entry == "none" else entry.split("+")
        with tempfile.TemporaryDirectory(prefix="hostile-") as d:
            r = run_one(Path(d), phases, a.speedup, a.rate_hz, a.adsb_s, a.mission_s,
                        a.sigint_after_s)
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
