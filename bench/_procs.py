"""Process helpers for the gateway benches: a field, a mission config, the gateway and mock
UGVs as real processes on 127.0.0.1 (free ports), their memory, the status query.

Reuses ``tests/procs.py`` (start a process in its own group, wait for its ready line, stop
the whole group) by path insertion; every process started here is stopped by
:meth:`Fleet.stop` (call it in a ``finally``), and, whatever happens, when the bench exits or
is stopped with SIGTERM / SIGHUP (``tests/procs.py`` registers every process it starts).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
for _p in (str(ROOT), str(ROOT / "tests")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from procs import Proc, free_port, free_tcp_port, start, stop  # noqa: E402

__all__ = ["PY", "ROOT", "Fleet", "Proc", "free_port", "free_tcp_port", "grid_field_file",
           "mission_toml", "spread_starts", "vmrss_kb", "query_status", "start", "stop",
           "StatusProbe"]

PY = [sys.executable, "-m", "gateway"]


def work_dir(out: str, prefix: str) -> tuple[Path, tempfile.TemporaryDirectory[str] | None]:
    """The bench's work folder: ``out`` if given (kept), else a temporary one (returned too,
    for the caller to clean up)."""
    if out:
        work = Path(out)
        work.mkdir(parents=True, exist_ok=True)
        return work, None
    tmp = tempfile.TemporaryDirectory(prefix=prefix)
    return Path(tmp.name), tmp


def grid_field_file(out_dir: Path, rows: int, cols: int) -> Path:
    """Write a ``rows`` x ``cols``-box field with ``fieldgw field grid``; returns its path."""
    path = out_dir / f"field-{rows}x{cols}.geojson"
    subprocess.run(PY + ["field", "grid", "--rows", str(rows), "--cols", str(cols), "-o",
                         str(path), "--force"], check=True, cwd=ROOT, timeout=60)
    return path


def spread_starts(rows: int, cols: int, n: int = 10) -> list[int]:
    """``n`` start nodes spread over a grid field of ``rows`` x ``cols`` boxes (corner lattice
    of 2*rows x 2*cols nodes, numbered row by row from the top left), far from each other."""
    nr, nc = 2 * rows, 2 * cols
    per_row = (n + 1) // 2
    out: list[int] = []
    for i in range(n):
        r = nr // 4 if i < per_row else (3 * nr) // 4
        j = i % per_row
        c = int((j + 0.5) * nc / per_row)
        out.append(r * nc + c)
    return out


def mission_toml(path: Path, field: Path, field_id: str, ugvs: list[str], starts: list[int],
                 mav_port: int, z_port: int, record_dir: Path, speed_mps: float,
                 scenario: str = "", gateway_extra: dict[str, float] | None = None,
                 mode: str = "complete") -> Path:
    """Write a mission config for a loopback run; returns its path."""
    g = {"ugv_speed_mps": speed_mps, "max_ugv_speed_mps": max(5.0, 2 * speed_mps),
         "max_duration_s": 0.0}
    g.update(gateway_extra or {})
    gl = "\n".join(f"{k} = {v}" for k, v in g.items())
    path.write_text(f"""[mission]
field_id = "{field_id}"
field = "{field.resolve()}"
ugvs = {json.dumps(ugvs)}
starts = {json.dumps(starts)}
mode = "{mode}"

[gateway]
{gl}

[mavlink]
url = "udpin:127.0.0.1:{mav_port}"
uav_sysid = 1

[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:{z_port}"]

[record]
dir = "{record_dir.resolve()}"
""", encoding="utf-8")
    return path


class Fleet:
    """The gateway and its mock vehicles, started in order, stopped together.

    Parameters
    ----------
    config : Path
        The mission config (see :func:`mission_toml`).
    """

    def __init__(self, config: Path) -> None:
        self.config = config
        self.gateway: Proc | None = None
        self.others: list[Proc] = []

    def start_gateway(self, timeout: float = 60.0, env: dict[str, str] | None = None) -> Proc:
        """Start the gateway; ``env``: variables added to the bench's environment."""
        import os

        self.gateway = start(PY + ["run", "--config", str(self.config)], r"^READY gateway",
                             timeout=timeout, env={**os.environ, **env} if env else None)
        return self.gateway

    def start_ugvs(self, field: Path, field_id: str, ugvs: list[str], starts: list[int],
                   z_port: int, speed_mps: float, timeout: float = 60.0) -> None:
        """Start one mock UGV per id (in parallel) and wait for all their READY lines."""
        import concurrent.futures as cf

        def one(u: str, s: int) -> Proc:
            return start(PY + ["mock", "ugv", "--id", u, "--field-id", field_id, "--field",
                               str(field), "--start-node", str(s), "--speed-mps",
                               str(speed_mps), "--zenoh-connect", f"tcp/127.0.0.1:{z_port}"],
                         r"^READY", timeout=timeout)
        with cf.ThreadPoolExecutor(len(ugvs)) as ex:
            futs = [ex.submit(one, u, s) for u, s in zip(ugvs, starts, strict=True)]
            errors = []
            for fu in futs:
                try:
                    self.others.append(fu.result())
                except RuntimeError as e:
                    errors.append(str(e))
            if errors:
                raise RuntimeError("; ".join(errors))

    def start_other(self, cmd: list[str], ready: str = r"^READY", timeout: float = 30.0
                    ) -> Proc:
        p = start(cmd, ready, timeout=timeout)
        self.others.append(p)
        return p

    def stop_gateway(self, sig_timeout_s: float = 30.0) -> tuple[int | None, dict[str, Any]]:
        """SIGINT the gateway (UGVs held, recording closed); its exit code and RESULT."""
        import signal

        gw = self.gateway
        if gw is None:
            return None, {}
        if gw.poll() is None:
            try:
                gw.popen.send_signal(signal.SIGINT)
                gw.popen.wait(timeout=sig_timeout_s)
            except subprocess.TimeoutExpired:
                stop(gw)
        line = gw.wait_line(r"^RESULT ", timeout=2.0)
        result = json.loads(line.split(" ", 1)[1]) if line else {}
        return gw.popen.returncode, result

    def stop(self) -> None:
        """Stop every process started here (process groups; SIGTERM then SIGKILL)."""
        for p in reversed(self.others):
            stop(p)
        self.others.clear()
        if self.gateway is not None:
            stop(self.gateway)


def vmrss_kb(pid: int) -> int | None:
    """Resident memory of ``pid`` in kB (``VmRSS`` of /proc/<pid>/status), None if gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def query_status(session: Any, field_id: str, timeout_s: float = 3.0) -> dict[str, Any] | None:
    """The gateway's answer on ``fieldgw/<field>/status`` (None when nobody answered)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(f"fieldgw/{field_id}/status", timeout=timeout_s):
            ok = getattr(reply, "ok", None)
            if ok is not None:
                return dict(json.loads(ok.payload.to_bytes()))
        time.sleep(0.2)
    return None


class StatusProbe:
    """Query ``fieldgw/<field>/status`` every ``period_s`` on its own thread and keep each
    answer's round-trip time (``times_s``; a query with no answer within ``timeout_s``
    counts in ``missed``)."""

    def __init__(self, session: Any, field_id: str, period_s: float = 0.5,
                 timeout_s: float = 2.0) -> None:
        self.session = session
        self.key = f"fieldgw/{field_id}/status"
        self.period_s = period_s
        self.timeout_s = timeout_s
        self.times_s: list[float] = []
        self.missed = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="status-probe", daemon=True)

    def start(self) -> StatusProbe:
        self._t.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            t0 = time.perf_counter()
            got = False
            try:
                for reply in self.session.get(self.key, timeout=self.timeout_s):
                    if getattr(reply, "ok", None) is not None:
                        got = True
                        break
            except Exception:  # noqa: BLE001 - a closed session ends the probe
                return
            if got:
                self.times_s.append(time.perf_counter() - t0)
            else:
                self.missed += 1

    def stop(self) -> None:
        self._stop.set()
        self._t.join(self.timeout_s + 1)
