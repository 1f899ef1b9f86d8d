"""Supervision end to end: a crash anywhere does the same four things.

Each fault is injected into a real gateway process (hidden hook ``FIELDGW_FAULT``, see
gateway/runtime/runner.py) during a mission with mock UGVs and a mock UAV on loopback:

1. the traceback is logged;
2. every UGV is told to hold (its last waypoint in the recording is a hold);
3. the recording is closed, readable, with the error in its ``result`` metadata;
4. the process exits 1.

A recording that cannot be written (the file size limit standing in for a full disk) is a
fault of the same kind: noticed at the first failed write, logged, the UGVs hold, what was
written stays readable, exit 1.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.fault_rig import FaultRig, Rec
from tests.procs import wait_for

_FAULTS = {
    "tick-raise": "injected fault: tick-raise",
    "handle-raise": "injected fault: handle-raise",
    "planner-exit": "planner worker died",
}


def _last_waypoints(rec: Rec, ugvs: tuple[str, ...]) -> dict[str, dict[str, object]]:
    out = {}
    for u in ugvs:
        wps = rec.waypoints(u)
        assert wps, f"{u} got no waypoint"
        out[u] = wps[-1][1]
    return out


@pytest.mark.timeout(180)
# the default suite crashes the core's handler; the clock tick's raise and the planner
# worker's exit (its restart: test_a_dead_planner_worker_is_restarted...) with the soaks
@pytest.mark.parametrize("fault", [pytest.param(f, marks=pytest.mark.soak) if f != "handle-raise"
                                   else f for f in sorted(_FAULTS)])
def test_a_crash_holds_every_ugv_closes_the_recording_and_exits_1(tmp_path: Path,
                                                                  fault: str) -> None:
    with FaultRig(tmp_path, scenario="regular", max_duration_s=120) as rig:
        gw = rig.start_gateway(env={"FIELDGW_FAULT": fault})
        rig.start_ugvs()
        rig.start_uav()
        res = rig.result(timeout=120)
        err = gw.stderr_text()
    assert res["exit_code"] == 1, err[-3000:]
    assert res["reason"] == "error" and _FAULTS[fault] in json.dumps(res), res
    assert "Traceback" in err or "died" in err, err[-3000:]
    assert "every UGV told to hold" in err or "mission stopped" in err
    rec = Rec(rig.recordings()[-1])
    assert "complete" in rec.end, rec.end
    result = {k: json.loads(v) for k, v in rec.metadata["result"].items()}
    assert result["reason"] == "error" and _FAULTS[fault] in json.dumps(result)
    for u, wp in _last_waypoints(rec, rig.ugvs).items():
        assert wp["hold"] is True, (u, wp)


@pytest.mark.timeout(180)
def test_a_recording_that_cannot_be_written_holds_the_ugvs_and_exits_1(tmp_path: Path) -> None:
    """RLIMIT_FSIZE: a write past 120 kB fails with EFBIG, as a full disk fails with ENOSPC
    (Python ignores SIGXFSZ, so the write returns an error instead of killing the process)."""
    limit = 120_000
    wrap = [sys.executable, "-c",
            "import resource, runpy, sys; "
            f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); "
            "sys.argv = ['fieldgw'] + sys.argv[1:]; "
            "runpy.run_module('gateway', run_name='__main__', alter_sys=True)"]
    with FaultRig(tmp_path, scenario="regular", max_duration_s=120) as rig:
        gw = rig.start_gateway(prefix=wrap)
        rig.start_ugvs()
        rig.start_uav()
        res = rig.result(timeout=120)
        err = gw.stderr_text()
    assert res["exit_code"] == 1, err[-3000:]
    assert res["reason"] == "recording failed", res
    assert "recording failed" in err and "hold" in err
    path = rig.recordings()[-1]
    assert path.stat().st_size <= limit
    rec = Rec(path)                      # what was written reads (it ends early)
    assert rec.msgs
    # the UGVs were told to hold (sent after the recording stopped: counted, not recorded)
    assert res["counters"]["waypoints"] > sum(len(rec.waypoints(u)) for u in rig.ugvs)


def test_runtime_failures_exit_1_bad_input_exits_2(monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """The CLI maps errors by whose fault they are, not by package."""
    from adapters import errors
    from gateway import cli

    cases: list[tuple[Exception, int]] = [
        (errors.EncodeError("bad waypoint"), 1),
        (errors.RecordingError("runs/x.mcap: cannot create recording: Permission denied"), 1),
        (errors.TransportError("udpin:127.0.0.1:9: address in use"), 2),
        (errors.DecodeError("garbage", "not a recording"), 2),
        (errors.RecordingError("x.mcap: not an MCAP file"), 2),
    ]
    write_error = getattr(errors, "RecordWriteError", None)
    if write_error is not None:
        cases.append((write_error("x.mcap: write failed: No space left on device"), 1))
    for exc, code in cases:
        def boom(_args: object, exc: Exception = exc) -> int:
            raise exc

        monkeypatch.setattr("gateway.cli.run.run", boom)    # read when the parser is built
        assert cli.main(["run"]) == code, exc
        lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(lines) == 1 and str(exc) in lines[0]


@pytest.mark.timeout(60)
def test_a_bench_stopped_with_sigterm_leaves_no_process_behind(tmp_path: Path) -> None:
    """Issue #12: a bench killed with SIGTERM left its gateway and mock UGVs running, each in
    its own process group. Whatever imports tests/procs.py (the benches do, through
    bench/_procs.py) now stops what it started on SIGTERM."""
    import os
    import signal
    import subprocess
    import time

    script = tmp_path / "bench_like.py"
    script.write_text(
        "import sys, time\n"
        f"sys.path.insert(0, {str(Path(__file__).resolve().parents[1] / 'bench')!r})\n"
        "import _procs\n"
        "child = _procs.start([sys.executable, '-c', "
        "'import time; print(\"READY\", flush=True); time.sleep(300)'], 'READY')\n"
        "print('CHILD', child.pid, flush=True)\n"
        "time.sleep(300)\n", encoding="utf-8")
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        assert p.stdout is not None
        line = p.stdout.readline()
        assert line.startswith("CHILD"), line
        child = int(line.split()[1])
        os.kill(child, 0)                                  # it runs
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=20)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            time.sleep(0.1)
        else:
            os.killpg(child, signal.SIGKILL)
            raise AssertionError("the bench's child survived its SIGTERM")
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)


_SIGNAL_FLOOD = """
import asyncio, signal, sys, threading, time
from gateway.runtime.runner import install_stop_signals

async def main() -> None:
    loop = asyncio.get_running_loop()
    got = asyncio.Event()
    if sys.argv[1] == "asyncio":
        loop.add_signal_handler(signal.SIGINT, got.set)
    else:
        install_stop_signals(loop, lambda name: got.set())

    def flood() -> None:             # zenoh's threads: a wake-up per sample
        while True:
            loop.call_soon_threadsafe(lambda: None)

    threading.Thread(target=flood, daemon=True).start()
    print("READY", flush=True)
    deadline = time.monotonic() + 8
    while not got.is_set() and time.monotonic() < deadline:
        time.sleep(0.05)             # the loop busy (a long callback)
        await asyncio.sleep(0)
    print("GOT" if got.is_set() else "LOST", flush=True)

asyncio.run(main())
"""


@pytest.mark.timeout(60)
def test_sigint_is_never_lost_while_threads_flood_the_loop() -> None:
    """The cause of issue #12's lost SIGINT, reproduced in isolation: with
    ``loop.add_signal_handler`` the signal reaches asyncio only as a byte on the loop's
    self-pipe, which ``call_soon_threadsafe`` from other threads fills while the loop is busy
    (``BlockingIOError`` on the wake-up fd; the signal is lost). The gateway's handler
    (:func:`gateway.runtime.runner.install_stop_signals`) gets it every time."""
    import signal
    import time

    from tests.procs import start, stop

    outs = {}
    for mode in ("ours", "asyncio"):
        p = start([sys.executable, "-c", _SIGNAL_FLOOD, mode], "READY", 30)
        try:
            time.sleep(1.0)  # the loop busy meanwhile (the test's point)
            p.popen.send_signal(signal.SIGINT)
            line = p.wait_line(r"^(GOT|LOST)", 20)
            outs[mode] = (line, p.stderr_text())
        finally:
            stop(p)
    assert outs["ours"][0] == "GOT", outs["ours"]
    print(f"FIGURE asyncio's own handler under the same flood: {outs['asyncio'][0]}, "
          f"BlockingIOError on the wake-up fd: {'BlockingIOError' in outs['asyncio'][1]}")


def _procs_mentioning(text: str) -> list[int]:
    """Pids of the processes whose command line contains ``text`` (read from /proc)."""
    import os

    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if text in cmd:
            out.append(int(d))
    return out


@pytest.mark.timeout(120)
def test_demo_stopped_with_sigterm_stops_its_children(tmp_path: Path) -> None:
    """``fieldgw demo`` runs the gateway and the mock vehicles each in its own session: on
    SIGTERM it stops them all before it exits."""
    import contextlib
    import os
    import signal
    import subprocess
    import time

    out = tmp_path / "demo-sigterm"
    p = subprocess.Popen([sys.executable, "-m", "gateway", "demo", "--out", str(out),
                          "--speedup", "8", "--timeout", "100", "--route-budget", "0.5"], stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        assert p.stdout is not None
        for line in p.stdout:
            if "mission running" in line:
                break
        kids = [k for k in _procs_mentioning(str(out)) if k != p.pid]
        assert len(kids) >= 5, kids                 # gateway, 3 UGVs, UAV (and workers)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=60) != 0
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and [k for k in kids if _alive(k)]:
            time.sleep(0.2)
        left = [k for k in kids if _alive(k)]
        for k in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGKILL)
        assert not left, left
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0]
    except (OSError, IndexError):
        return False
    return state != "Z"


@pytest.mark.timeout(180)
def test_a_dead_planner_worker_is_restarted_counted_and_the_mission_completes(
        tmp_path: Path) -> None:
    """The step worker exits on its 12th job, once: it is restarted, the job it had is asked
    for again, the status and the RESULT count the restart, and the field is covered."""
    with FaultRig(tmp_path, scenario="regular", max_duration_s=120) as rig:
        gw = rig.start_gateway(env={"FIELDGW_FAULT": "planner-exit-once"})
        rig.start_ugvs()
        rig.start_uav()
        seen: dict[str, Any] = {}

        def restarted() -> bool:
            seen.update(rig.status())
            return bool(seen["progress"].get("worker_restarts"))

        assert wait_for(restarted, 60, 0.2), seen
        res = rig.result(timeout=120)
        err = gw.stderr_text()
    assert res["reason"] == "covered" and res["exit_code"] == 0, (res, err[-3000:])
    assert "planner worker died (exit code 3); restarted" in err, err[-3000:]
    assert res["counters"]["worker_restarts"] == 1, res["counters"]
    assert seen["progress"]["worker_restarts"] == {"planner worker": 1}, seen
