"""The conditions a bench figure was measured in, printed beside it.

:func:`conditions` says what machine and code ran (cores and the bench's CPU affinity, the
1-min load average, the commit with ``+dirty`` if the work tree differs from it, python and
numpy). :class:`CpuMeter` measures, from ``/proc``, the CPU time of the bench's own process
tree (per process kind and per thread name) and of the whole machine over a run, so a figure
says how much of the machine *other* processes took meanwhile (busy CPU of the machine minus
the bench's tree): the figures are comparable only between runs with similar numbers.

Linux only (``/proc``); elsewhere the meter reports nothing.
"""

from __future__ import annotations

import os
import platform
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

__all__ = ["conditions", "load1", "CpuMeter", "format_conditions", "format_cpu"]


def load1() -> float:
    """The 1-minute load average (nan where unknown)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (head or "unknown") + ("+dirty" if dirty.strip() else "")


def conditions() -> dict[str, Any]:
    """Cores, affinity, load average now, commit, python and numpy versions."""
    import numpy as np

    try:
        aff = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        aff = os.cpu_count() or 0
    return {"cores": os.cpu_count(), "affinity": aff, "load1": load1(), "commit": _commit(),
            "python": platform.python_version(), "numpy": np.__version__}


def format_conditions(c: dict[str, Any]) -> str:
    return (f"{c['cores']} cores (affinity {c['affinity']}), commit {c['commit']}, "
            f"python {c['python']}, numpy {c['numpy']}")


def _machine_busy_s() -> float:
    """Busy CPU seconds of the whole machine since boot (all cores, /proc/stat)."""
    with open("/proc/stat") as fh:
        v = [int(x) for x in fh.readline().split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)          # idle + iowait
    return (sum(v[:8]) - idle) / _HZ


def _stat(path: str) -> tuple[int, float, int] | None:
    """(ppid, utime + stime in s, nice) of one /proc/<pid>[/task/<tid>]/stat."""
    try:
        with open(path) as fh:
            s = fh.read()
    except OSError:
        return None
    rest = s[s.rindex(")") + 2:].split()
    return int(rest[1]), (int(rest[11]) + int(rest[12])) / _HZ, int(rest[16])


def _comm(path: str) -> str:
    try:
        with open(path) as fh:
            return fh.read().strip()
    except OSError:
        return "?"


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _kind(pid: int, root: int, cmd: str, parent_kind: str) -> str:
    if pid == root:
        return "bench"
    if " run --config" in cmd:
        return "gateway"
    if "mock ugv" in cmd:
        return "mock UGVs"
    if "multiprocessing" in cmd and parent_kind == "gateway":
        return "planner workers"           # split into step / route below by thread name
    if "replay" in cmd:
        return "replay"
    return "other children"


class CpuMeter:
    """CPU seconds of the bench's process tree (by kind and by thread) and of the machine,
    sampled every ``period_s`` on its own thread between :meth:`start` and :meth:`stop`
    (a process that exits between two samples loses its last ``period_s`` at most)."""

    def __init__(self, period_s: float = 0.5) -> None:
        self.period_s = period_s
        self.root = os.getpid()
        self.ok = os.path.exists("/proc/stat")
        self._first: dict[tuple[int, int], float] = {}
        self._last: dict[tuple[int, int], float] = {}
        self._label: dict[tuple[int, int], str] = {}
        self._pid_nice: dict[int, int] = {}
        self._kinds: dict[int, str] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="cpu-meter", daemon=True)
        self.busy0 = self.busy1 = 0.0
        self.t0 = self.t1 = 0.0
        self.load_before = self.load_after = float("nan")

    def start(self) -> CpuMeter:
        self.load_before = load1()
        if self.ok:
            self.busy0 = _machine_busy_s()
            self._sample(initial=True)
        self.t0 = time.monotonic()
        self._t.start()
        return self

    def _tree(self) -> dict[int, int]:
        kids: dict[int, list[int]] = defaultdict(list)
        for d in os.listdir("/proc"):
            if d.isdigit():
                st = _stat(f"/proc/{d}/stat")
                if st is not None:
                    kids[st[0]].append(int(d))
        out, todo = {self.root: 0}, [self.root]
        while todo:
            p = todo.pop()
            for c in kids.get(p, []):
                out[c] = p
                todo.append(c)
        return out

    def _sample(self, initial: bool = False) -> None:
        for pid, ppid in self._tree().items():
            kind = self._kinds.get(pid)
            if kind is None:
                kind = self._kinds[pid] = _kind(pid, self.root, _cmdline(pid),
                                                self._kinds.get(ppid, ""))
            try:
                tids = os.listdir(f"/proc/{pid}/task")
            except OSError:
                continue
            for tid in tids:
                base = f"/proc/{pid}/task/{tid}"
                st = _stat(base + "/stat")
                if st is None:
                    continue
                key = (pid, int(tid))
                if key not in self._label:
                    self._label[key] = f"{kind}|{_comm(base + '/comm')}"
                    # a thread first seen after the start began within the run
                    self._first[key] = st[1] if initial else 0.0
                self._last[key] = st[1]
                self._pid_nice[pid] = st[2]

    def _kind_of(self, pid: int, kind: str) -> str:
        """The route worker runs at nice 10 (planner_worker.py), the step worker at its own
        priority (at most the route worker's)."""
        if kind != "planner workers":
            return kind
        return "route worker" if self._pid_nice.get(pid, 0) >= 10 else "step worker"

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            if self.ok:
                self._sample()

    def stop(self) -> dict[str, Any]:
        """Stop sampling; the figures (see :meth:`report`)."""
        self._stop.set()
        self._t.join(5)
        if self.ok:
            self._sample()
            self.busy1 = _machine_busy_s()
        self.t1 = time.monotonic()
        self.load_after = load1()
        return self.report()

    def report(self) -> dict[str, Any]:
        """``wall_s``; ``machine_busy_s`` (all cores); ``tree_s`` (the bench's processes);
        ``others_s`` (the rest: other engineers' jobs, the system); ``by_kind`` and
        ``by_thread`` (CPU seconds); ``nice`` per kind; the load averages."""
        by_kind: dict[str, float] = defaultdict(float)
        by_thread: dict[str, float] = defaultdict(float)
        nice: dict[str, int] = {}
        for key, last in self._last.items():
            d = max(0.0, last - self._first.get(key, 0.0))
            kind, name = self._label[key].split("|", 1)
            kind = self._kind_of(key[0], kind)
            nice[kind] = self._pid_nice.get(key[0], 0)
            by_kind[kind] += d
            by_thread[f"{kind}: {name}"] += d
        tree = sum(by_kind.values())
        busy = self.busy1 - self.busy0
        return {"wall_s": self.t1 - self.t0, "machine_busy_s": busy, "tree_s": tree,
                "others_s": max(0.0, busy - tree), "by_kind": dict(by_kind),
                "by_thread": dict(by_thread), "nice": nice,
                "load_before": self.load_before, "load_after": self.load_after}


def format_cpu(r: dict[str, Any], cores: int) -> list[str]:
    """Lines: the machine's CPU over the run, the bench's part, the others' part."""
    wall = r["wall_s"] or float("nan")
    lines = [f"load average (1 min) {r['load_before']:.2f} before, {r['load_after']:.2f} "
             f"after; over {wall:.0f} s the {cores} cores were busy "
             f"{r['machine_busy_s'] / wall:.2f} cores on average: the bench's own processes "
             f"{r['tree_s'] / wall:.2f}, other processes {r['others_s'] / wall:.2f}"
             + (" (other work was running)" if r["others_s"] / wall > 0.1 else
                " (no other work)")]
    kinds = sorted(r["by_kind"].items(), key=lambda kv: -kv[1])
    lines.append("  bench's own CPU (cores on average, nice): " + ", ".join(
        f"{k} {v / wall:.2f} (nice {r['nice'].get(k, 0)})" for k, v in kinds))
    top = sorted(r["by_thread"].items(), key=lambda kv: -kv[1])[:8]
    lines.append("  busiest threads (cores): " + ", ".join(
        f"{k} {v / wall:.2f}" for k, v in top))
    return lines
