"""The planner in its own process, so that planning never holds the I/O loop's GIL.

:class:`PlannerWorker` starts one process (forked by a ``forkserver`` that imported the
planner once, :func:`_context`: nothing of the gateway's threads or sockets is inherited) that builds its :class:`gateway.core.planning.Solver` (the
field's :class:`planner.fast.FastPlanner` and mud cache) once, then answers
:class:`~gateway.core.planning.PlanJob` snapshots with
:class:`~gateway.core.planning.PlanOutcome` over a pipe, one at a time. A reader thread in
the gateway hands each answer to the event loop (``on_done``) and reports the process's
death (``on_died``: EOF on the pipe, with its exit code).

The same class runs route jobs (``kind="routes"``): ``planner.routes.plan_routes``, slow
and time-budgeted, in a second process so that a step never waits for a route plan.

A job sent while another is still in flight replaces it (the core only does so when a
detection changed the weights, ``docs/mission-core.md``): :meth:`PlannerWorker.submit`
interrupts the old job in the process (SIGUSR1; the job's number in shared memory, so a
late signal can never interrupt the next job), which drops the planner's caches and goes on
to the new job at once; the old job's answer never comes. Route plans go to the process
once per route job: the jobs after carry only its number (``routes_job``) and the process
puts its copy back (so the planner also keeps its route mask between steps).

Hidden diagnostic hook for the benches: ``FIELDGW_TIMINGS=<file>`` appends one JSON line per
answered step job to that file (the gateway's clock, ns): ``t_submit_ns`` (the core's job
handed to :meth:`PlannerWorker.submit`), ``t_sent_ns`` (pickled and written to the pipe),
``t_worker_ns`` (the process has it), ``t_done_ns`` (solved), ``t_read_ns`` (the answer read
by the reader thread), and the solve's ``compute_s``, ``weights_s`` and ``cpu_s`` (its thread
time: below ``compute_s`` when the process waited for a core), ``submit_cpu_s`` (the
pickling and write, on the loop), ``bytes`` (the job as sent).

Hidden fault hook for the supervision tests: ``FIELDGW_FAULT=planner-exit`` makes every
step worker exit (code 3) on its 12th job (so the restarted ones die too, and the mission
stops); ``planner-exit-once`` only the first one (the restart is seen to work).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler
from typing import Any

from planner.field import Field
from planner.model import Params

__all__ = ["PlannerWorker", "solve_routes"]

log = logging.getLogger("fieldgw.planner_worker")

_READY = "ready"
_CANCELLED = "cancelled"


#: what the fork server imports once for every worker it forks (the planner, OR-tools)
_PRELOAD = ["gateway.runtime.planner_worker", "gateway.core.planning", "planner.fast",
            "planner.routes", "planner.weights", "ortools.constraint_solver.pywrapcp"]
_ctx: Any = None


def _context() -> Any:
    """The multiprocessing context of the workers: ``forkserver`` where there is one (a clean
    process, started once, that imports the planner and forks each worker from that: a
    worker is up in tens of ms where a ``spawn`` one took 1-1.3 s of a core to import it all,
    at every start and restart), else ``spawn``. Neither inherits the gateway's threads or
    sockets."""
    global _ctx
    if _ctx is None:
        if "forkserver" in mp.get_all_start_methods():
            ctx: Any = mp.get_context("forkserver")
            ctx.set_forkserver_preload(_PRELOAD)
        else:  # pragma: no cover - no fork server (Windows, macOS without it)
            ctx = mp.get_context("spawn")
        _ctx = ctx
    return _ctx


def _pickle(obj: Any) -> bytes:
    """What ``Connection.send`` writes (so ``recv`` on the other side reads it alike)."""
    return bytes(ForkingPickler.dumps(obj))


class _Cancelled(BaseException):
    """Raised in the worker by SIGUSR1 while the job it names runs (BaseException, so that
    no ``except Exception`` in the planner can swallow it)."""


def previous_plan(f: Field, job: Any, n_ugvs: int) -> Any:
    """The job's plan being followed (``RouteJob.previous``), or None when there is none
    or it does not fit this field and fleet (a field grown by the survey, say)."""
    from planner.errors import PlanningError
    from planner.routes import RoutePlan, check_plan  # type: ignore[import-not-found]

    text = getattr(job, "previous", "")
    if not text:
        return None
    try:
        plan = RoutePlan.from_json(text)
        check_plan(plan, f, n_ugvs)
    except PlanningError:
        return None
    return plan


def solve_routes(f: Field, p: Params, job: Any) -> tuple[Any, str]:
    """One route job: ``(RoutePlan.to_json(), "")``, or ``(None, why)``."""
    try:
        from gateway.core.planning import _state  # noqa: PLC0415
        from planner.routes import plan_routes  # type: ignore[import-not-found]
        from planner.weights import MudCache, edge_weights

        inp = job.inputs
        cache = MudCache(f, p)
        w = edge_weights(f, inp.obstacles, cache.penalty(list(f.mud) + list(inp.mud)), p)
        from gateway.core.planning import phi_for

        phi = phi_for(f, inp.hotspots)
        state = _state(f, inp)
        owner = job.owner if job.owner else None
        plan = plan_routes(f, w if phi is None else w, state, owner, p, job.budget_s,
                           coverage=job.coverage,
                           previous=previous_plan(f, job, len(state.positions)))
        return plan.to_json(), ""
    except Exception as e:  # noqa: BLE001 - a failed route plan: the greedy rule serves
        return None, f"{type(e).__name__}: {e}"


def _main(conn: Connection, f: Field, p: Params, kind: str, cancel: Any = None,
          fault: str = "") -> None:
    """The worker process: build once, then answer jobs until the pipe closes."""
    solver: Any = None
    running = [0]                     # the job being solved, 0: none
    routes: tuple[int, Any] = (0, None)

    def on_cancel(_sig: int, _frame: Any) -> None:
        if cancel is not None and running[0] and cancel.value == running[0]:
            raise _Cancelled

    if cancel is not None:
        signal.signal(signal.SIGUSR1, on_cancel)
    if kind == "routes":
        # the route solver runs for its whole budget: below the step worker and the I/O loop
        with contextlib.suppress(OSError):
            os.nice(10)
    if kind == "steps":
        from gateway.core.planning import Solver

        solver = Solver(f, p)
    conn.send(_READY)
    n = 0
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        t_got = time.time_ns()
        job_no, job = msg
        n += 1
        if kind == "steps" and fault in ("planner-exit", "planner-exit-once") and n >= 12:
            os._exit(3)
        if kind == "steps" and job.routes_job:
            if job.routes is None and routes[0] == job.routes_job:
                job = dataclasses.replace(job, routes=routes[1])
            elif job.routes is not None:
                routes = (job.routes_job, job.routes)
        if cancel is not None and job_no <= cancel.value:     # replaced before it started
            conn.send((job_no, None, _CANCELLED))
            continue
        try:
            running[0] = job_no
            if kind == "steps":
                out: Any = solver.solve(job)
            else:
                out = solve_routes(f, p, job)
            running[0] = 0
        except _Cancelled:
            running[0] = 0
            solver.forget()
            conn.send((job_no, None, _CANCELLED))
            continue
        except Exception:  # noqa: BLE001 - reported to the gateway, which stops safely
            running[0] = 0
            conn.send((job_no, False, traceback.format_exc()))
            continue
        conn.send((job_no, True, out, (t_got, time.time_ns())))


class PlannerWorker:
    """One planner process and the thread that reads its answers (see module docstring).

    Parameters
    ----------
    f, p : Field, Params
        The field and the planner parameters (sent to the process once).
    on_done : callable
        ``on_done(job_no, result, wall_s)`` on the reader thread for each answer:
        ``result`` the outcome, or an exception text (str) when the job raised.
    on_died : callable
        ``on_died(detail)`` on the reader thread when the process is gone.
    kind : str
        ``"steps"`` (planner steps) or ``"routes"``.
    fault : str
        The supervision tests' fault hook (module docstring); "" in a mission.
    """

    def __init__(self, f: Field, p: Params, on_done: Callable[[int, Any, float], None],
                 on_died: Callable[[str], None], kind: str = "steps", fault: str = "") -> None:
        self.kind = kind
        ctx = _context()
        self._conn, child = ctx.Pipe()
        # the job to interrupt (steps only: a route plan is never replaced)
        self._cancel: Any = ctx.Value("q", 0, lock=False) if kind == "steps" else None
        self._routes_sent = 0          # the route job whose plan the process holds
        self.cancelled = 0
        self.proc = ctx.Process(target=_main, args=(child, f, p, kind, self._cancel, fault),
                                name=f"fieldgw-{kind}", daemon=True)
        self._on_done = on_done
        self._on_died = on_died
        self._closing = False
        self._sent: dict[int, float] = {}
        self._lock = threading.Lock()
        self._timings_path = os.environ.get("FIELDGW_TIMINGS", "") if kind == "steps" else ""
        self._timing: dict[int, dict[str, Any]] = {}
        self.proc.start()
        child.close()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._read, name=f"fieldgw-{kind}-reader",
                                        daemon=True)
        self._thread.start()

    def wait_ready(self, timeout_s: float) -> bool:
        """Block until the process has built its planner (or died); True if ready."""
        return self._ready.wait(timeout_s)

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def submit(self, job_no: int, job: Any) -> None:
        """Send one job (the answer comes through ``on_done``). A step job sent while an
        older one is in flight replaces it: the old one is interrupted (module docstring)."""
        t_submit = time.time_ns()
        c_submit = time.thread_time()
        with self._lock:
            older = [n for n in self._sent if n < job_no]
            self._sent[job_no] = time.perf_counter()
        if self._cancel is not None and older:
            self._cancel.value = max(older)
            # not before the process is ready: until it has set its handler, SIGUSR1 would
            # kill it (a job not started yet is skipped by its number instead)
            with contextlib.suppress(OSError):
                if self.proc.pid is not None and self._ready.is_set():
                    os.kill(self.proc.pid, signal.SIGUSR1)
        routes_job = int(getattr(job, "routes_job", 0))
        if self.kind == "steps" and routes_job and job.routes is not None:
            if routes_job == self._routes_sent:
                job = dataclasses.replace(job, routes=None)   # the process has it
            else:
                self._routes_sent = routes_job
        try:
            if self._timings_path:
                data = _pickle((job_no, job))
                self._conn.send_bytes(data)
                with self._lock:
                    self._timing[job_no] = {
                        "job": job_no, "t_submit_ns": t_submit, "t_sent_ns": time.time_ns(),
                        "submit_cpu_s": time.thread_time() - c_submit, "bytes": len(data)}
            else:
                self._conn.send((job_no, job))
        except (OSError, ValueError) as e:
            if not self._closing:
                self._on_died(f"cannot send a job: {e}")

    def _read(self) -> None:
        try:
            msg = self._conn.recv()
            if msg == _READY:
                self._ready.set()
            while True:
                job_no, ok, out, *worker_t = self._conn.recv()
                t_read = time.time_ns()
                with self._lock:
                    t0 = self._sent.pop(job_no, time.perf_counter())
                    timing = self._timing.pop(job_no, None)
                if ok is None:                  # interrupted: a newer job replaced it
                    self.cancelled += 1
                    continue
                if timing is not None and ok and worker_t:
                    self._write_timing(timing, worker_t[0], t_read, out)
                self._on_done(job_no, out if ok else str(out), time.perf_counter() - t0)
        except (EOFError, OSError):
            pass
        self._ready.set()
        if self._closing:
            return
        self.proc.join(timeout=2.0)
        code = self.proc.exitcode
        self._on_died(f"exit code {code}" if code is not None else "pipe closed")

    def _write_timing(self, timing: dict[str, Any], worker_t: tuple[int, int], t_read: int,
                      out: Any) -> None:
        timing.update(t_worker_ns=worker_t[0], t_done_ns=worker_t[1], t_read_ns=t_read,
                      compute_s=float(getattr(out, "decision_time_s", 0.0)),
                      weights_s=float(getattr(out, "weights_time_s", 0.0)),
                      cpu_s=float(getattr(out, "cpu_time_s", 0.0)))
        with contextlib.suppress(OSError), open(self._timings_path, "a") as fh:
            fh.write(json.dumps(timing) + "\n")

    def close(self, timeout_s: float = 3.0) -> None:
        """Stop the process (asks it, then terminates it) and join the reader."""
        self._closing = True
        with contextlib.suppress(OSError, ValueError):
            self._conn.send(None)
        self.proc.join(timeout_s)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout_s)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout_s)
        self._conn.close()
        self._thread.join(timeout_s)
