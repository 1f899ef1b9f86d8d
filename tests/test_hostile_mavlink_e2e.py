"""The hostile MAVLink flood of issue #12 against the whole gateway, with its targets.

The demo mission (``tests/fault_rig.py``: gateway, mock UAV with a machine on row 4, three
mock UGVs) runs; once 10 % is covered a second sender with the UAV's system id and signing
off sends the flood of ``tests/hostile_mavlink.py`` (10,000 ICAO addresses cycled for 10 s at
5,000 frames/s, then absurd radii and weights and positions far off the field at 1,000/s).
The targets:

- a planning step under the flood takes at most twice the normal (the median step before it);
- the status queryable answers within 100 ms throughout;
- the mission completes, or, stopped by SIGINT during the flood, ends with a RESULT line and
  a complete recording that an independent MCAP reader reads to the end.

The figures are printed (``pytest -s``): FIGURE lines.

The whole flood (a mission under 10 s of 5,000 frames/s and the bad and far phases) is a
soak, ``pytest -m soak``: its step-time and status targets are measured with nothing else
on the cores. The default suite keeps the SIGINT-during-the-flood test; the track table's
rules under the same flood are unit tests in tests/test_hostile_mavlink.py.
"""

from __future__ import annotations

import json
import signal
import statistics
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tests.fault_rig import FaultRig, Rec
from tests.hostile_mavlink import flood_cmd
from tests.procs import Proc, start

# Slow enough that the mission outlasts the whole flood (route plans finish the demo field in
# about 20 s at 8x, before the bad and far phases would reach it).
SPEEDUP = 4.0
MISSION_S = 150.0
FLOOD_HZ = 5000.0
ADSB_S = 10.0
MACHINE = 101          # the 'regular' scenario's machine, seen from the start
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("flood")]


def _figure(name: str, value: object) -> None:
    print(f"FIGURE {name}: {value}")


class StatusProbe:
    """Asks the gateway's status every 0.25 s on a thread; round trips in ms."""

    def __init__(self, rig: FaultRig, gw: Proc) -> None:
        self.rig, self.gw = rig, gw
        self.ms: list[tuple[float, float]] = []         # (monotonic time, round trip ms)
        self.failures = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set() and self.gw.poll() is None:
            t0 = time.perf_counter()
            try:
                self.rig.status(timeout=2.0)
                self.ms.append((time.monotonic(), (time.perf_counter() - t0) * 1e3))
            except AssertionError:
                if self.gw.poll() is None and not self._stop.is_set():
                    self.failures += 1
            self._stop.wait(0.25)

    def __enter__(self) -> StatusProbe:
        self._th.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._th.join(5)

    def between(self, t0: float, t1: float) -> list[float]:
        return [ms for t, ms in self.ms if t0 <= t <= t1]


def _flood(rig: FaultRig, phases: tuple[str, ...] = ("adsb",), rate_hz: float = FLOOD_HZ
           ) -> tuple[Proc, int, float]:
    """Start (phases of) the flood; (process, wall ns and monotonic s at its start)."""
    p = start(flood_cmd(rig.mav_port, rig.field_path, phases, rate_hz=rate_hz, adsb_s=ADSB_S),
              "READY flood", 30)
    rig.procs.append(p)
    return p, time.time_ns(), time.monotonic()


def _sent(p: Proc) -> dict[str, Any]:
    line = p.wait_line(r"^SENT ", ADSB_S + 60)
    assert line is not None, p.stderr_text()[-2000:]
    out: dict[str, Any] = json.loads(line.split(" ", 1)[1])
    return out


def _whole_flood(rig: FaultRig) -> tuple[dict[str, int], int, float]:
    """The ADSB phase at 5,000 frames/s, then the bad and far phases at 1,000/s (so that the
    kernel does not drop them while the gateway works off the ADSB backlog on a loaded box);
    the frames sent per phase and the start (wall ns, monotonic s)."""
    fl, t0_ns, t0 = _flood(rig)
    sent = _sent(fl)
    fl2, _, _ = _flood(rig, ("bad", "far"), 1000.0)
    sent2 = _sent(fl2)
    return {k: int(v) + int(sent2.get(k, 0)) for k, v in sent.items() if k != "seconds"}, \
        t0_ns, t0


def _step_times(rec: Rec, t0_ns: int, t1_ns: int) -> tuple[list[float], list[float], int]:
    steps = rec.steps()
    before = [s["decision_time_s"] for t, s in steps if t < t0_ns]
    during = [s["decision_time_s"] for t, s in steps if t0_ns <= t <= t1_ns]
    n_obs = max((len(s["inputs"]["obstacles"]) for _t, s in steps), default=0)
    return before, during, n_obs


def _machine_share(rec: Rec, t0_ns: int, t1_ns: int, track_id: int = MACHINE) -> float:
    """Share of the planning steps under the flood that still saw the real machine."""
    during = [s for t, s in rec.steps() if t0_ns <= t <= t1_ns]
    seen = sum(any(int(o[0]) == track_id for o in s["inputs"]["obstacles"]) for s in during)
    return seen / len(during) if during else 0.0


@pytest.fixture(scope="module")
def flood_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One demo mission under the whole flood, to the end; what it measured."""
    root = tmp_path_factory.mktemp("flood")
    with FaultRig(root, scenario="regular", speedup=SPEEDUP, max_duration_s=MISSION_S) as rig:
        gw = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav()
        rig.wait_progress(0.10, 40)
        with StatusProbe(rig, gw) as probe:
            sent, t0_ns, t0 = _whole_flood(rig)
            t1_ns, t1 = time.time_ns(), time.monotonic()
            result = rig.result(MISSION_S + 30)
        gw_log = gw.stderr_text().splitlines()
        rec = Rec(rig.recordings()[-1])
    before, during, n_obs = _step_times(rec, t0_ns, t1_ns)
    machine = _machine_share(rec, t0_ns, t1_ns)
    status = probe.between(t0, t1)
    last_steps = [{k: st.get(k) for k in ("step", "moves", "reasons", "blocked", "goals")}
                  | {"positions": st["inputs"].get("positions"),
                     "obstacles": [o[:3] for o in st["inputs"]["obstacles"]],
                     "unvisited": sorted(set(range(64)) - set(st["inputs"].get("visited", [])))}
                  for _t, st in rec.steps()[-3:]]
    c = {k: v for k, v in result.get("counters", {}).items()
         if (k.startswith("mavlink") or k.startswith("tracks_")) and v}
    _figure("flood sent", sent)
    _figure("counters", c)
    _figure("step before the flood: n, median ms",
            (len(before), round(statistics.median(before) * 1e3, 2) if before else None))
    _figure("step during the flood: n, median, max ms",
            (len(during), round(statistics.median(during) * 1e3, 2) if during else None,
             round(max(during) * 1e3, 2) if during else None))
    _figure("most obstacles one step saw", n_obs)
    _figure("share of the steps under the flood that saw the real machine", round(machine, 3))
    _figure("status during the flood: n, median, max ms, failures",
            (len(status), round(statistics.median(status), 1) if status else None,
             round(max(status), 1) if status else None, probe.failures))
    _figure("result", {k: result.get(k) for k in ("reason", "covered_fraction", "exit_code")})
    if result.get("reason") != "covered":
        _figure("last steps", json.dumps(last_steps))
        print("\n".join(gw_log[-40:]))
    return {"sent": sent, "counters": c, "before": before, "during": during, "n_obs": n_obs,
            "machine": machine,
            "status": status, "status_failures": probe.failures, "result": result,
            "recording": rec.end, "log_tail": gw_log[-40:], "last_steps": last_steps}


@pytest.mark.soak
@pytest.mark.timeout(300)
def test_under_the_flood_the_mission_completes_and_the_planner_sees_at_most_max_tracks(
        flood_run: dict[str, Any]) -> None:
    r = flood_run
    sent, c, result = r["sent"], r["counters"], r["result"]
    assert sent["adsb"] >= 0.8 * FLOOD_HZ * ADSB_S, sent
    assert c.get("tracks_dropped_by_cap", 0) > 0, c
    for reason in ("outside_field", "too_large", "bad_radius", "bad_weight", "nan"):
        assert c.get(f"mavlink_rejected_{reason}", 0) > 0, (reason, c)
    # the mission completes, its recording is whole
    assert result["reason"] == "covered" and result["exit_code"] == 0, (
        result, r["last_steps"], "\n".join(r["log_tail"]))
    assert r["recording"].startswith("complete"), r["recording"]
    # the planner never sees more than max_tracks obstacles (the link stays up: no ghosts)
    assert r["n_obs"] <= 64, r["n_obs"]
    # ... and the flood did not push the real machine out of the track table
    assert r["machine"] >= 0.95, r["machine"]
    # the status answers (how fast, and whether every time: the next test)
    assert len(r["status"]) >= 10, r["status"]


@pytest.mark.soak
@pytest.mark.timeout(300)
def test_under_the_flood_steps_stay_within_2x_and_status_within_100_ms(
        flood_run: dict[str, Any]) -> None:
    r = flood_run
    before, during, status = r["before"], r["during"], r["status"]
    assert before and during and status
    assert statistics.median(during) <= 2 * statistics.median(before), (
        statistics.median(during), statistics.median(before))
    assert r["status_failures"] == 0, r["status_failures"]
    assert max(status) <= 100.0, sorted(status)[-5:]


# SIGINT mid-flood ends the run with a complete recording in the default suite through
# tests/test_faults.py (a Zenoh and MAVLink garbage flood); this hostile MAVLink one with the
# soaks
@pytest.mark.soak
@pytest.mark.timeout(180)
def test_sigint_during_the_flood_ends_the_run_with_a_complete_recording(tmp_path: Path) -> None:
    with FaultRig(tmp_path, scenario="regular", speedup=SPEEDUP,
                  max_duration_s=MISSION_S) as rig:
        gw = rig.start_gateway()
        rig.start_ugvs()
        rig.start_uav()
        rig.wait_progress(0.10, 40)
        fl, _t0_ns, _t0 = _flood(rig)
        time.sleep(4.0)                                  # in the middle of the ADSB phase
        t_int = time.monotonic()
        gw.popen.send_signal(signal.SIGINT)
        result = rig.result(30)
        ended_s = time.monotonic() - t_int
        del fl
        rec = Rec(rig.recordings()[-1])
    _figure("SIGINT to exit (s)", round(ended_s, 2))
    _figure("result", {k: result.get(k) for k in ("reason", "exit_code")})
    _figure("recording", rec.end)
    assert "operator" in str(result.get("reason")), result
    assert result["exit_code"] in (0, 130), result
    assert ended_s < 15, ended_s
    assert rec.end.startswith("complete"), rec.end
