"""Process helpers for loopback tests: free ports, start a process and wait for its ready line,
stop it (its whole process group), never leaving orphans.

::

    port = free_tcp_port()
    proc = start([sys.executable, "-m", "sitl_mocks.zenoh_router", "--listen",
                  f"tcp/127.0.0.1:{port}"], "READY")
    try:
        proc.wait_line(r"^FREEZE", timeout=5)    # any stdout line, from the start
        proc.signal(signal.SIGSTOP)             # signal the whole group
    finally:
        stop(proc)

Each process gets its own process group (``start_new_session``), so :func:`stop` ends it and
its children with one signal to that group and nothing else. Stdout and stderr are read by
threads (the child never blocks on a full pipe).

Every process started here is also registered: at interpreter exit, and when this process is
told to stop (SIGTERM, SIGHUP), every registered process still running is stopped, so a test
run or bench killed from outside leaves nothing behind (:func:`install_stop_handlers`, done
on import from the main thread).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import queue
import re
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Sequence

__all__ = ["free_port", "free_tcp_port", "start", "stop", "stop_popen", "wait_for", "Proc",
           "stop_all", "install_stop_handlers"]

_STARTED: list[subprocess.Popen[str]] = []
_LOCK = threading.Lock()


def _register(p: subprocess.Popen[str]) -> None:
    with _LOCK:
        _STARTED[:] = [q for q in _STARTED if q.poll() is None]
        _STARTED.append(p)


def stop_all(timeout: float = 3.0) -> None:
    """Stop every process started by :func:`start` (or registered) that still runs."""
    with _LOCK:
        procs = list(reversed(_STARTED))
        _STARTED.clear()
    for p in procs:
        with contextlib.suppress(Exception):
            stop_popen(p, timeout)


def _on_signal(signum: int, _frame: object) -> None:
    stop_all()
    # then as the signal's default would: exit, with the conventional code
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def install_stop_handlers() -> None:
    """Stop every started process at exit and on SIGTERM / SIGHUP (main thread only; a
    handler someone else installed is kept)."""
    atexit.register(stop_all)
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGTERM, signal.SIGHUP):
        with contextlib.suppress(ValueError, OSError):
            if signal.getsignal(sig) in (signal.SIG_DFL, None):
                signal.signal(sig, _on_signal)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 the OS says is free now (bind port 0); UDP unless ``kind`` says."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    """A free TCP port on 127.0.0.1 (for zenoh endpoints)."""
    return free_port(socket.SOCK_STREAM)


def wait_for(cond: Callable[[], object], timeout: float, interval: float = 0.02) -> bool:
    """Poll ``cond()`` until it is truthy or ``timeout`` seconds pass; True if it became so."""
    deadline = time.monotonic() + timeout
    while True:
        if cond():
            return True
        if time.monotonic() >= deadline:
            return bool(cond())
        time.sleep(interval)


class Proc:
    """A started process.

    Attributes
    ----------
    popen : subprocess.Popen
    line : str
        The ready line.
    lines : queue.Queue of str
        Stdout lines after the ready line, as they come.
    history : list of str
        Every stdout line, ready line included (see :meth:`wait_line`).
    """

    def __init__(self, popen: subprocess.Popen[str], line: str) -> None:
        self.popen = popen
        self.line = line
        self.lines: queue.Queue[str] = queue.Queue()
        self.history: list[str] = []
        self._stderr: list[str] = []
        self._cond = threading.Condition()

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the process group (e.g. SIGSTOP / SIGCONT / SIGKILL)."""
        os.killpg(self.popen.pid, sig)

    def stderr_text(self) -> str:
        return "".join(self._stderr)

    def wait_line(self, pattern: str, timeout: float, start_at: int = 0) -> str | None:
        """The first stdout line (from ``history[start_at]`` on) matching the regular
        expression ``pattern``, waiting up to ``timeout`` s; None if none came."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        i = start_at
        with self._cond:
            while True:
                while i < len(self.history):
                    if rx.search(self.history[i]):
                        return self.history[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or self.popen.poll() is not None:
                    return None
                self._cond.wait(min(left, 0.1))

    def _add(self, line: str, queued: bool) -> None:
        with self._cond:
            self.history.append(line.rstrip("\n"))
            self._cond.notify_all()
        if queued:
            self.lines.put(line)


def _pump(stream: object, sink: list[str]) -> None:
    for line in stream:  # type: ignore[attr-defined]
        sink.append(line)


def start(cmd: Sequence[str], ready_pattern: str = "READY", timeout: float = 20.0,
          env: dict[str, str] | None = None) -> Proc:
    """Start ``cmd`` in its own process group and wait for a stdout line in which the regular
    expression ``ready_pattern`` is found (a plain word matches as a substring).

    ``env`` replaces the environment when given (None: inherit). Raises RuntimeError (after
    stopping the process) on timeout or early exit, quoting its stderr.
    """
    p = subprocess.Popen(list(cmd), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, env=env, bufsize=1, stdin=subprocess.DEVNULL)
    _register(p)
    assert p.stdout is not None and p.stderr is not None
    proc = Proc(p, "")
    threading.Thread(target=_pump, args=(p.stderr, proc._stderr), daemon=True).start()
    rx = re.compile(ready_pattern)
    ready = threading.Event()

    def pump_out() -> None:
        assert p.stdout is not None
        for line in p.stdout:
            was_ready = ready.is_set()
            proc._add(line, queued=was_ready)
            if not was_ready and rx.search(line):
                proc.line = line.strip()
                ready.set()
        with proc._cond:
            proc._cond.notify_all()

    threading.Thread(target=pump_out, daemon=True).start()
    deadline = time.monotonic() + timeout
    while not ready.wait(0.05):
        if p.poll() is not None or time.monotonic() >= deadline:
            time.sleep(0.1)   # let the pumps catch the last lines
            why = (f"exited with {p.returncode}" if p.poll() is not None
                   else f"printed no {ready_pattern!r} line within {timeout} s")
            stop_popen(p)
            raise RuntimeError(f"{' '.join(cmd)}: {why}; stdout {proc.history[-10:]!r}, "
                               f"stderr {proc.stderr_text()[-2000:]!r}")
    return proc


def stop_popen(p: subprocess.Popen[str], timeout: float = 5.0) -> int | None:
    """SIGCONT + SIGTERM the process group (a stopped process cannot quit otherwise), then
    SIGKILL it if it does not exit in ``timeout``."""
    if p.poll() is None:
        for sig in (signal.SIGCONT, signal.SIGTERM):
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                break
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=timeout)
    else:
        with contextlib.suppress(ProcessLookupError, PermissionError):  # an exited leader's children
            os.killpg(p.pid, signal.SIGKILL)
    return p.returncode


def stop(proc: Proc | subprocess.Popen[str], timeout: float = 5.0) -> int | None:
    """Stop a process started by :func:`start` (or any Popen in its own session)."""
    return stop_popen(proc.popen if isinstance(proc, Proc) else proc, timeout)


install_stop_handlers()
