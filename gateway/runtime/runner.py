"""The gateway process: a thin loop around the mission core.

It turns I/O into :mod:`gateway.core.events` (MAVLink datagrams, UGV states and presence,
timer ticks, the planner worker's answers, signals) and carries out the core's
:mod:`gateway.core.actions` (waypoints and plans over Zenoh, MCAP records, log lines, jobs
for the planner process). It decides nothing: every decision is in
:class:`gateway.core.mission.Mission`.

Every input is recorded before the core sees it: datagrams on ``/mavlink/in``, everything
else on ``/gateway/events`` (with its place in the input order and its time), so that
``fieldgw replay --check`` can feed the same inputs through the same core.

ROS 2 robots of ``[ros2]`` (:mod:`gateway.ros2.hosted`) are UGVs on the gateway's own Zenoh
session like any other; their ROS 2 traffic is written to the same recording as ROS 2
channels (``/ugv1/goal_pose``... in ``cdr``), off the core's inputs.

Supervision: the loops run in one :class:`asyncio.TaskGroup`. A planner process that dies
is restarted (the core decides: :meth:`gateway.core.mission.Mission._worker_died`; its third
death within a minute stops the mission as a crash does). A crash anywhere else (a loop
raising, a callback raising) ends them all and runs one clean-up:
the traceback is logged, every UGV is told to hold, the recording is closed with the error
in its ``result`` metadata, and the process exits 1.

Hidden fault hooks for the supervision tests (``FIELDGW_FAULT``): ``tick-raise`` (the timer
loop raises after its 20th tick), ``handle-raise`` (a callback raises on the 50th datagram),
``planner-exit`` / ``planner-exit-once`` (every / the first step worker process exits, see
:mod:`gateway.runtime.planner_worker`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from typing import Any

import msgspec

from adapters.errors import AdapterError, RecordingError
from adapters.mavlink_transport import MavlinkTransport
from adapters.mcap_record import Recorder
from adapters.topics import TOPIC_GATEWAY_EVENTS, TOPIC_PLANNER_STEP
from adapters.zenoh_payloads import UgvJoined, UgvLeft, UgvState
from gateway.config import MissionConfig, render_config
from gateway.core import settings_from
from gateway.core.actions import (
    Action,
    Finish,
    Log,
    PublishPlan,
    Record,
    RecordVizObstacles,
    RecordVizUgv,
    RequestPlan,
    RequestRoutes,
    RestartWorker,
    SendWaypoint,
)
from gateway.core.events import (
    Joined,
    Left,
    MavlinkIn,
    PlanDone,
    RecordingFailed,
    Resumed,
    RoutesDone,
    StateIn,
    Stop,
    Tick,
    WorkerDied,
    record_of,
)
from gateway.core.mission import Mission
from planner.field import Field

__all__ = ["Gateway", "run_gateway", "install_stop_signals"]

log = logging.getLogger("fieldgw.gateway")

MAV_TYPE_ONBOARD_CONTROLLER = 18
_WORKER_START_S = 120.0


class _Crash(Exception):
    """A fault reported from a callback or a thread, raised inside the task group."""


class Gateway:
    """One mission run (see module docstring)."""

    def __init__(self, cfg: MissionConfig, field: Field, field_text: str,
                 resume: dict[str, Any] | None = None) -> None:
        self.cfg = cfg
        self.f = field
        self.field_text = field_text
        self.params = cfg.params        # the safety horizon derived by load_config
        self.resume = resume
        self.rec: Recorder | None = None
        self.link: Any = None
        self.session: Any = None
        self.ros2: Any = None           # gateway.ros2.hosted.HostedRos2 with [ros2] robots
        self.mav: MavlinkTransport | None = None
        self.worker: Any = None
        self.route_worker: Any = None
        self.core: Mission | None = None
        self.counters: dict[str, int] = {"datagrams": 0, "zenoh_in": 0, "zenoh_out": 0,
                                         "steps": 0, "waypoints": 0, "send_errors": 0}
        self.result: dict[str, Any] = {}
        self.exit_code = 0
        self.console: Any = None
        self.live: Any = None
        self.foxglove_port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0
        self._seq = 0
        self._stop = asyncio.Event()
        self._crash: asyncio.Future[None] | None = None
        self._fault = os.environ.get("FIELDGW_FAULT", "")
        self._recording_failed = False
        self._route_jobs: dict[int, Any] = {}

    # =====================================================================================
    # I/O -> events

    def feed(self, ev: Any, now_ns: int | None = None) -> None:
        """Record one input, hand it to the core, carry out what it returns.

        Called on the loop thread only. An exception here is a crash (see module docstring).
        """
        core = self.core
        if core is None or self.rec is None or self._stop.is_set():
            return
        t = time.time_ns() if now_ns is None else now_ns
        try:
            if isinstance(ev, MavlinkIn):
                self.counters["datagrams"] += 1
                if self._fault == "handle-raise" and self.counters["datagrams"] == 50:
                    raise RuntimeError("injected fault: handle-raise")
                self._write(lambda r: r.write_mavlink(ev.data, t))
            else:
                self._write(lambda r: r.write_event(TOPIC_GATEWAY_EVENTS,
                                                    record_of(self._seq, t, ev), t))
            self._seq += 1
            self.execute(core.handle(ev, t), t)
        except Exception as e:  # noqa: BLE001 - supervision: one clean-up path
            self._fail(e)

    def _fail(self, e: BaseException) -> None:
        if self._crash is not None and not self._crash.done():
            self._crash.set_exception(_Crash("".join(traceback.format_exception(e))))

    def _on_datagram(self, data: bytes, t_ns: int) -> None:
        self.feed(MavlinkIn(bytes(data)), t_ns)

    def _on_ugv_event(self, ev: Any) -> None:
        if isinstance(ev, UgvState):
            self.feed(StateIn(ev))
        elif isinstance(ev, UgvJoined):
            self.feed(Joined(ev.ugv))
        elif isinstance(ev, UgvLeft):
            self.feed(Left(ev.ugv))

    def _tap_any_thread(self, direction: str, key: str, payload: bytes, t_ns: int) -> None:
        """The UGV link calls this on zenoh's threads too: hop onto the loop."""
        if self._loop is not None and threading.get_ident() != self._loop_thread:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._tap, direction, key, bytes(payload), t_ns)
        else:
            self._tap(direction, key, payload, t_ns)

    def _tap(self, direction: str, key: str, payload: bytes, t_ns: int) -> None:
        self.counters["zenoh_in" if direction == "in" else "zenoh_out"] += 1
        self._write(lambda r: r.write_zenoh(direction, key, payload, t_ns))

    def _tap_ros2(self, direction: str, topic: str, typename: str, key: str, payload: bytes,
                  log_time_ns: int, publish_time_ns: int) -> None:
        """The hosted ROS 2 bridge's samples (zenoh's threads, the bridge's): into the
        recording, on the loop."""
        args = (direction, topic, typename, key, bytes(payload), log_time_ns, publish_time_ns)
        if self._loop is not None and threading.get_ident() != self._loop_thread:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._write_ros2, *args)
        else:
            self._write_ros2(*args)

    def _write_ros2(self, direction: str, topic: str, typename: str, key: str, payload: bytes,
                    log_time_ns: int, publish_time_ns: int) -> None:
        self._write(lambda r: r.write_ros2(direction, topic, typename, key, payload,
                                           log_time_ns, publish_time_ns))

    def _from_thread(self, fn: Any, *args: Any) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):        # the loop is closed: shutting down
                self._loop.call_soon_threadsafe(fn, *args)

    def _plan_done(self, job_no: int, out: Any, wall_s: float) -> None:
        if isinstance(out, str):
            self.feed(WorkerDied("planner worker", f"job {job_no} raised:\n{out}"))
            return
        self.feed(PlanDone(job_no, float(out.decision_time_s), out))

    def _routes_done(self, job_no: int, out: Any, wall_s: float) -> None:
        if isinstance(out, str):
            self.feed(RoutesDone(job_no, None, out.strip().splitlines()[-1]))
            return
        routes, err = out
        self.feed(RoutesDone(job_no, routes, err))

    def _worker_died(self, what: str, detail: str) -> None:
        self.feed(WorkerDied(what, detail))

    # =====================================================================================
    # actions -> I/O

    def execute(self, actions: Iterable[Action], now_ns: int) -> None:
        """Carry out the core's actions, in order, except that the waypoints go out first:
        a step's record (its inputs hold every visited node) and log line are written
        after its waypoints are on their way (each channel keeps its own order)."""
        acts = list(actions)
        if any(isinstance(a, SendWaypoint) for a in acts):
            acts = ([a for a in acts if isinstance(a, SendWaypoint)]
                    + [a for a in acts if not isinstance(a, SendWaypoint)])
        for a in acts:
            if isinstance(a, SendWaypoint):
                self.counters["waypoints"] += 1
                try:
                    self.link.publish_waypoint(a.ugv, a.wp)
                except AdapterError as e:
                    self.counters["send_errors"] += 1
                    log.warning("waypoint to %s not sent: %s", a.ugv, e)
            elif isinstance(a, Record):
                if a.topic == TOPIC_PLANNER_STEP:
                    self.counters["steps"] += 1
                self._write(lambda r, a=a: r.write_event(a.topic, a.payload, a.t_ns))
            elif isinstance(a, Log):
                log.log(a.level, "%s", a.text)
            elif isinstance(a, RequestPlan):
                self.worker.submit(a.job.job, a.job)
            elif isinstance(a, RecordVizUgv):
                self._write(lambda r, a=a: r.write_viz_ugv(a.ugv, a.lat, a.lon, 0.0, a.t_ns,
                                                           a.heading_deg))
                if self.live is not None:
                    with contextlib.suppress(Exception):
                        self.live.log_ugv(a.ugv, a.lat, a.lon, 0.0, a.t_ns, a.heading_deg)
            elif isinstance(a, RecordVizObstacles):
                self._write(lambda r, a=a: r.write_viz_obstacles(a.geojson, a.t_ns))
                if self.live is not None:
                    with contextlib.suppress(Exception):
                        self.live.log_obstacles(a.geojson, a.t_ns)
            elif isinstance(a, PublishPlan):
                with contextlib.suppress(Exception):
                    self.link.publish_plan(a.plan)
            elif isinstance(a, RequestRoutes):
                if self.route_worker is None:
                    self._start_route_worker()
                self.route_worker.submit(a.job.job, a.job)
            elif isinstance(a, RestartWorker):
                self._restart_worker(a.what)
            elif isinstance(a, Finish):
                self.result = {**a.result, "reason": a.reason}
                self.exit_code = a.exit_code
                self._stop.set()
            else:  # pragma: no cover - a new action type without its I/O
                raise TypeError(f"no I/O for {type(a).__name__}")

    def _write(self, fn: Any) -> None:
        """One recorder call; its first failure becomes a :class:`RecordingFailed` input."""
        if self.rec is None or self._recording_failed:
            return
        try:
            fn(self.rec)
        except RecordingError as e:
            self._recording_failed = True
            log.error("%s", e)
            self._from_thread(self.feed, RecordingFailed(str(e)))

    # =====================================================================================
    # the loops

    async def _tick_loop(self) -> None:
        period = self.cfg.gateway.replan_period_s
        n = 0
        while not self._stop.is_set():
            await asyncio.sleep(period)
            n += 1
            if self._fault == "tick-raise" and n == 20:
                raise RuntimeError("injected fault: tick-raise")
            self.feed(Tick())
            self._write(lambda r: r.maybe_flush())    # a failed flush is noticed here

    async def _status_loop(self) -> None:
        period = self.cfg.gateway.status_period_s
        while not self._stop.is_set():
            await asyncio.sleep(period)
            if self.console is not None:
                self.console.update(self.status())

    async def _heartbeat_loop(self) -> None:
        """The gateway's own HEARTBEAT on the UAV link (MAV_TYPE_ONBOARD_CONTROLLER)."""
        enc = _heartbeat_encoder(self.cfg)
        hz = self.cfg.mavlink.heartbeat_hz
        while not self._stop.is_set():
            if self.mav is not None:
                with contextlib.suppress(OSError, AdapterError):
                    self.mav.send(enc())
            await asyncio.sleep(1.0 / hz)

    async def _until_stopped(self) -> None:
        assert self._crash is not None
        stop: asyncio.Future[Any] = asyncio.ensure_future(self._stop.wait())
        crash: asyncio.Future[Any] = self._crash
        try:
            await asyncio.wait([stop, crash], return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
        if self._crash.done():
            self._crash.result()        # raises the crash inside the task group
        raise _Stopped

    # =====================================================================================
    # status (a query: no state change)

    def status(self) -> dict[str, Any]:
        m = self.core
        assert m is not None
        return {"t_ns": time.time_ns(),
                "links": {"uav": "up" if m.link_up else "lost",
                          "ugvs": {s.name: s.present for s in m.slots}},
                "counters": {**self.counters, **self._link_counters(),
                             "planner_jobs_replaced": getattr(self.worker, "cancelled", 0)},
                "progress": m.status()}

    def _link_counters(self) -> dict[str, int]:
        """``mavlink_accepted``, ``mavlink_rejected_<reason>``, the track table's counters
        and the UGV link's as ``zenoh_<name>``."""
        out: dict[str, int] = {}
        m = self.core
        if m is not None:
            for k, v in m.decoder.counters().items():
                out["mavlink_accepted" if k == "accepted" else f"mavlink_rejected_{k}"] = v
            counters = getattr(m.tracks, "counters", None)
            if callable(counters):
                for k, v in counters().items():
                    if k != "tracks":
                        out[f"tracks_{k}"] = int(v)
        for k, v in (getattr(self.link, "counters", {}) or {}).items():
            out[f"zenoh_{k}"] = v
        if self.ros2 is not None:
            with contextlib.suppress(RuntimeError):       # counted on zenoh's threads
                for k, v in self.ros2.counters.items():
                    out[f"ros2_{k}"] = v
        return out

    # =====================================================================================
    # lifecycle

    def _start_views(self) -> None:
        """The live console (on a terminal) and the Foxglove WebSocket view (--foxglove)."""
        from gateway.runtime.console import ConsoleView

        self.console = ConsoleView()
        self.console.start()
        if self.console.running:
            root = logging.getLogger()
            for h in list(root.handlers):
                root.removeHandler(h)
            root.addHandler(self.console.log_handler())
        if self.foxglove_port is not None:
            from gateway.runtime.foxglove_live import LiveView

            self.live = LiveView.start("127.0.0.1", self.foxglove_port)
            self.live.log_field(self.f.to_geojson(), time.time_ns())
            log.info("Foxglove live view on ws://127.0.0.1:%d (open it with Foxglove's "
                     "'Open connection', Foxglove WebSocket)", self.live.port)

    def _start_worker(self) -> None:
        from gateway.runtime.planner_worker import PlannerWorker

        restarted = self.counters.get("worker_restarts", 0) > 0
        self.worker = PlannerWorker(
            self.f, self.params,
            lambda j, out, dt: self._from_thread(self._plan_done, j, out, dt),
            lambda why: self._from_thread(self._worker_died, "planner worker", why),
            fault="" if restarted and self._fault.endswith("-once") else self._fault)

    def _restart_worker(self, what: str) -> None:
        """A new process for the one that died (the core asks for its job again)."""
        self.counters["worker_restarts"] = self.counters.get("worker_restarts", 0) + 1
        old = self.route_worker if what == "route worker" else self.worker
        if old is not None:
            old._closing = True               # its reader reports no second death
            threading.Thread(target=old.close, args=(1.0,), daemon=True).start()
        if what == "route worker":
            self.route_worker = None          # started again with the next route job
        else:
            self._start_worker()

    def _start_route_worker(self) -> None:
        from gateway.runtime.planner_worker import PlannerWorker

        self.route_worker = PlannerWorker(
            self.f, self.params,
            lambda j, out, dt: self._from_thread(self._routes_done, j, out, dt),
            lambda why: self._from_thread(self._worker_died, "route worker", why),
            kind="routes")

    def _install_signals(self) -> None:
        """SIGINT / SIGTERM stop the mission (see :func:`install_stop_signals`)."""
        assert self._loop is not None
        install_stop_signals(self._loop, lambda name: self.feed(
            Stop(f"stopped by operator ({name})")))

    async def _setup(self) -> None:
        """Everything up to READY; a failure here propagates (the CLI maps it)."""
        from adapters.ugv_link import UgvLink
        from adapters.zenoh_session import open_session

        cfg = self.cfg
        loop = asyncio.get_running_loop()
        key = None
        if cfg.mavlink.signing_key_file:
            from adapters.mavlink_signing import load_signing_key

            key = load_signing_key(str(cfg.path(cfg.mavlink.signing_key_file)))
        self.core = Mission(self.f, cfg.ugvs, self.params, cfg.starts, settings_from(cfg, key))
        self._start_worker()       # builds its planner while the links open
        # the sockets first: a port in use leaves no recording behind (datagrams that come
        # before the recording is open are dropped, see feed)
        # (a survey, gateway.runtime.survey_stage, opened them before the field existed)
        if self.mav is None:
            self.mav = await MavlinkTransport(cfg.mavlink.url, self._on_datagram).open()
        if self.session is None:
            self.session = open_session(_zenoh_table(cfg), cfg.base_dir)
        if cfg.ros2.robots and self.ros2 is None:
            from gateway.ros2.hosted import HostedRos2

            # its session and ROS entities now (a socket that fails leaves no recording);
            # samples before the recording opens are dropped, as datagrams are
            self.ros2 = HostedRos2(cfg, self.session, _RosTap(self))
        self._warn_exposure()
        rendered = render_config(cfg)
        meta = {"field_id": cfg.field_id, "ugvs": ",".join(cfg.ugvs), "mode": self.params.mode,
                "config": rendered, "field": cfg.field,
                "origin": f"{self.f.frame.lat0_deg},{self.f.frame.lon0_deg}",
                "versions": _versions(), "replay": "whole-gateway",
                "graph_hash": _graph_hash(self.f)}      # run --resume refuses another field
        self.rec = Recorder.open(cfg.record_dir, meta, [
            ("field.geojson", "application/geo+json", self.field_text.encode()),
            ("mission.toml", "application/toml", rendered.encode())])
        # flush and fsync on a timer; a failure it finds is raised by the next write, which
        # _write turns into RecordingFailed
        self.rec.start_autoflush(loop)
        self.rec.declare_topic(TOPIC_PLANNER_STEP, dict)
        if self.resume:
            self.rec.link_previous(self.resume["path"], self.resume.get("last_t_ns"))
            self.feed(Resumed(str(self.resume["path"]),
                              tuple(int(v) for v in self.resume["visited"]),
                              {str(k): int(v) for k, v in self.resume["positions"].items()},
                              tuple(int(b) for b in self.resume.get("rows_done", ()))))
        self.rec.write_viz_field(self.f.to_geojson(), time.time_ns())
        log.info("recording to %s", self.rec.path)
        if self.link is None:           # (or the survey stage's)
            self.link = UgvLink(self.session, cfg.field_id, list(cfg.ugvs), loop,
                                self._on_ugv_event, tap=self._tap_any_thread,
                                max_ugv_speed_mps=cfg.gateway.max_ugv_speed_mps)
        self.link.serve_status(self.status)
        if self.ros2 is not None:
            self.ros2.start()           # the robots join as UGVs on the gateway's session
        ok = await asyncio.to_thread(self.worker.wait_ready, _WORKER_START_S)
        if not ok or not self.worker.alive:
            raise RuntimeError("the planner worker did not start")
        log.info("gateway up: MAVLink %s, Zenoh %s %s, field %s (%d nodes), UGVs %s",
                 cfg.mavlink.url, cfg.zenoh.mode, cfg.zenoh.listen,
                 self.f.name, self.f.n_nodes, ", ".join(cfg.ugvs))
        print(f"READY gateway {json.dumps({'mavlink': self.mav.local_address})}", flush=True)

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        self._loop, self._loop_thread = loop, threading.get_ident()
        self._crash = loop.create_future()
        try:
            await self._setup()
        except BaseException:
            await self._close()
            raise
        error = ""
        try:
            self._start_views()
            self._install_signals()
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._tick_loop())
                tg.create_task(self._status_loop())
                tg.create_task(self._heartbeat_loop())
                tg.create_task(self._until_stopped())
        except* _Stopped:
            pass
        except* Exception as eg:
            error = "\n".join(str(e) if isinstance(e, _Crash)
                              else "".join(traceback.format_exception(e))
                              for e in eg.exceptions)
        if error:
            self._crashed(error)
        elif self.result:
            await asyncio.sleep(0.2)   # let the hold waypoints go out
        await self._close()
        print("RESULT " + json.dumps(self.result), flush=True)
        return self.exit_code

    def _crashed(self, error: str) -> None:
        """The one clean-up of a crash: log, every UGV holds, the error goes in the result."""
        text = error.strip()
        log.error("gateway failed, every UGV told to hold:\n%s", text)
        last = text.splitlines()[-1] if text else "error"
        self.exit_code = 1
        self._stop.set()
        core = self.core
        if core is not None and self.link is not None:
            try:
                acts = core.hold_all(time.time_ns())
            except Exception:  # noqa: BLE001 - the core itself may be what failed
                acts = []
            for a in acts:
                with contextlib.suppress(Exception):
                    self.link.publish_waypoint(a.ugv, a.wp)
        base = dict(core.result) if core is not None and core.result else {}
        if core is not None and not base:
            with contextlib.suppress(Exception):
                base = {"covered_fraction": core.covered_fraction(),
                        "distance_m": round(sum(core.distance_m), 2), "steps": core.step_no}
        self.result = {**base, "reason": "error", "error": last, "traceback": text[-4000:]}

    async def _close(self) -> None:
        if self.console is not None:
            with contextlib.suppress(Exception):
                self.console.stop()
        if self.live is not None:
            with contextlib.suppress(Exception):
                self.live.stop()
        if self.ros2 is not None:       # first: its UGV tokens drop, its last goals recorded
            with contextlib.suppress(Exception):
                await asyncio.to_thread(self.ros2.close)
        if self.link is not None:
            with contextlib.suppress(Exception):
                self.link.close()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
        if self.mav is not None:
            with contextlib.suppress(Exception):
                await self.mav.close()
        for w in (self.worker, self.route_worker):
            if w is not None:
                with contextlib.suppress(Exception):
                    await asyncio.to_thread(w.close)
        await asyncio.sleep(0.05)      # samples handed over from zenoh's threads
        if self.result:
            # counted after the links closed, so they match what was recorded
            self.result["counters"] = {**self.counters, **self._link_counters()}
        if self.rec is not None:
            try:
                if self.result and not self._recording_failed:
                    self.rec.add_metadata("result", {k: json.dumps(v)
                                                     for k, v in self.result.items()})
                self.rec.close()
            except RecordingError as e:
                log.error("%s", e)
                self.exit_code = 1
            if self.result:
                self.result.setdefault("recording", str(self.rec.path))
        if self.result and self.rec is not None:
            self.result["recording"] = str(self.rec.path)

    def _warn_exposure(self) -> None:
        try:
            from adapters.zenoh_session import exposure_warning
        except ImportError:
            return
        with contextlib.suppress(Exception):
            text = exposure_warning(_zenoh_table(self.cfg))
            if text:
                log.warning("%s", text)


class _Stopped(Exception):
    """The mission ended normally: leaves the task group."""


class _RosTap:
    """The hosted ROS 2 bridge's :class:`~gateway.ros2.bridge.RecordSink`: the mission's
    recording, through :meth:`Gateway._tap_ros2`."""

    def __init__(self, gw: Gateway) -> None:
        self._gw = gw

    def write(self, direction: str, topic: str, typename: str, key: str, payload: bytes,
              log_time_ns: int, publish_time_ns: int) -> None:
        self._gw._tap_ros2(direction, topic, typename, key, payload, log_time_ns,
                           publish_time_ns)


def install_stop_signals(loop: asyncio.AbstractEventLoop, on_signal: Any) -> None:
    """Call ``on_signal(name)`` on ``loop`` for SIGINT and SIGTERM (main thread only).

    Not ``loop.add_signal_handler``: asyncio delivers a signal through one byte the C-level
    handler writes to the loop's self-pipe, the same socket every ``call_soon_threadsafe``
    writes a wake-up byte to. Zenoh's threads call it for every sample; while the loop is
    busy the socket fills (each one-byte write costs a whole socket buffer slot), the
    signal's byte is dropped (``BlockingIOError`` on the wake-up fd) and the signal is lost.
    A plain Python handler is run by the interpreter between bytecodes whatever the pipe
    holds; it hands the signal to the loop with ``call_soon_threadsafe`` (a failed wake-up
    write there only delays it to the loop's next turn).
    """
    def handler(signum: int, _frame: Any) -> None:
        name = signal.Signals(signum).name
        with contextlib.suppress(RuntimeError):          # the loop is closed: shutting down
            loop.call_soon_threadsafe(on_signal, name)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    with contextlib.suppress(ValueError, OSError):
        signal.set_wakeup_fd(-1)


def _zenoh_table(cfg: MissionConfig) -> dict[str, Any]:
    """The ``[zenoh]`` table as plain values (unset keys left out), as zenoh_session reads it."""
    out: dict[str, Any] = msgspec.to_builtins(cfg.zenoh)
    return out


def _heartbeat_encoder(cfg: MissionConfig) -> Callable[[], bytes]:
    """``() -> bytes``: the next HEARTBEAT frame with the gateway's identity."""
    from adapters.mavlink_codec import encode_heartbeat

    sysid, compid = cfg.mavlink.sysid, cfg.mavlink.compid
    return lambda: encode_heartbeat(sysid, compid, MAV_TYPE_ONBOARD_CONTROLLER)


def _versions() -> str:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for p in ("fieldgw", "pymavlink", "eclipse-zenoh", "mcap", "numpy", "scipy"):
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            out[p] = "?"
    return json.dumps(out)


def run_gateway(cfg: MissionConfig, field: Field, field_text: str,
                resume: dict[str, Any] | None = None, foxglove_port: int | None = None) -> int:
    """Run a mission to its end; returns the exit code."""
    gw = Gateway(cfg, field, field_text, resume)
    gw.foxglove_port = foxglove_port
    return asyncio.run(gw.run())


def _graph_hash(f: Field) -> str:
    from gateway.recordings.contents import graph_hash

    return graph_hash(f)
