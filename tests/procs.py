"""Process helpers for loopback tests: free ports, start a process and wait for its ready line,
stop it (its whole process group), never leaving orphans."""

from __future__ import annotations

import os
import queue
import selectors
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Sequence

__all__ = ["free_port", "start", "stop", "Proc"]


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 the OS says is free now (bind port 0)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Proc:
    """A started process: ``popen``, the ready ``line``, and its stdout lines so far."""

    def __init__(self, popen: subprocess.Popen[str], line: str) -> None:
        self.popen = popen
        self.line = line
        self.lines: queue.Queue[str] = queue.Queue()
        self._stderr: list[str] = []

    @property
    def pid(self) -> int:
        return self.popen.pid

    def stderr_text(self) -> str:
        return "".join(self._stderr)


def _pump(stream: object, sink: queue.Queue[str] | list[str]) -> None:
    for line in stream:  # type: ignore[attr-defined]
        if isinstance(sink, list):
            sink.append(line)
        else:
            sink.put(line)


def start(cmd: Sequence[str], ready_pattern: str = "READY", timeout: float = 20.0,
          env: dict[str, str] | None = None) -> Proc:
    """Start ``cmd`` in its own process group and wait for a stdout line containing
    ``ready_pattern``. Raises RuntimeError (after stopping it) on timeout or early exit."""
    p = subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, env=env, bufsize=1)
    assert p.stdout is not None and p.stderr is not None
    err: list[str] = []
    threading.Thread(target=_pump, args=(p.stderr, err), daemon=True).start()
    deadline = time.monotonic() + timeout
    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    seen: list[str] = []
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RuntimeError(f"{cmd[0]}: no {ready_pattern!r} line within {timeout} s; "
                                   f"stdout {seen!r}, stderr {''.join(err)[-2000:]!r}")
            if not sel.select(timeout=min(left, 0.2)):
                if p.poll() is not None:
                    raise RuntimeError(f"{cmd!r} exited with {p.returncode} before ready; "
                                       f"stderr {''.join(err)[-2000:]!r}")
                continue
            line = p.stdout.readline()
            if not line:
                p.wait(timeout=5)
                raise RuntimeError(f"{cmd!r} exited with {p.returncode} before ready; "
                                   f"stderr {''.join(err)[-2000:]!r}")
            seen.append(line)
            if ready_pattern in line:
                break
    except BaseException:
        sel.close()
        stop_popen(p)
        raise
    sel.close()
    proc = Proc(p, line.strip())
    proc._stderr = err
    threading.Thread(target=_pump, args=(p.stdout, proc.lines), daemon=True).start()
    return proc


def stop_popen(p: subprocess.Popen[str], timeout: float = 5.0) -> int | None:
    """SIGTERM the process group, then SIGKILL it if it does not exit in ``timeout``."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=timeout)
    else:
        try:  # children of an exited leader
            os.killpg(p.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    return p.returncode


def stop(proc: Proc | subprocess.Popen[str], timeout: float = 5.0) -> int | None:
    """Stop a process started by :func:`start` (or any Popen in its own session)."""
    return stop_popen(proc.popen if isinstance(proc, Proc) else proc, timeout)
