"""The survey before a mission whose field comes from the UAV (``mission.rows_from_uav``).

:func:`run_surveyed_gateway` opens the gateway's links (MAVLink, Zenoh: the UGVs see the
gateway from the start and are told to hold), collects the UAV's FIELD_ROW_BOX and
FIELD_SURVEY_STATUS with the pure :class:`gateway.core.survey.SurveyPhase` until the start rule
holds (``done``, or ``rows_wait_s`` without a new row), and then hands the open links to an
ordinary :class:`gateway.runtime.runner.Gateway` run on the surveyed field. That field is the
recording's ``field.geojson`` attachment (so ``inspect``, ``replay --check``, ``plot`` and
``run --resume`` use exactly that graph), is written next to the recording as
``<recording>.field.geojson``, and the survey's rows and status are recorded on ``/rows`` and
``/survey/status``. docs/field-file.md describes the rules.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import signal
import time
from pathlib import Path
from typing import Any

from adapters.events import RowBox, SurveyStatus
from adapters.mavlink_codec import MavlinkDecoder
from adapters.mavlink_transport import MavlinkTransport
from adapters.topics import TOPIC_ROWS, TOPIC_SURVEY_STATUS
from adapters.zenoh_payloads import UgvState, Waypoint
from gateway.config import MissionConfig
from gateway.core.survey import SurveyField, SurveyPhase
from gateway.runtime.runner import Gateway, _zenoh_table
from planner.field import DEFAULT_ORIGIN, Field
from planner.geo import LocalFrame
from planner.survey import MergeParams

__all__ = ["SurveyStage", "SurveyedGateway", "run_surveyed_gateway"]

log = logging.getLogger("fieldgw.survey")

_MAX_KEPT_EVENTS = 500_000          # rows/statuses kept for the recording (then counted)
_REBUILD_MIN_S = 5.0                # at most one rebuild per this long (and 3x its own time)


class SurveyStage:
    """The links open, the survey collected, the UGVs held (see the module docstring)."""

    def __init__(self, cfg: MissionConfig, base: Field | None,
                 signing_key: bytes | None = None) -> None:
        self.cfg = cfg
        m, mav = cfg.mission, cfg.mavlink
        self.phase = SurveyPhase(
            MergeParams(merge_iou=m.row_merge_iou, min_confidence=m.min_row_confidence),
            rows_wait_s=cfg.rows_wait_s, base=base, origin=cfg.origin)
        frame = base.frame if base is not None else LocalFrame(*(cfg.origin or DEFAULT_ORIGIN))
        self.decoder = MavlinkDecoder(
            frame, mav.uav_sysid, signing_key, field_bounds=None,
            field_margin_m=cfg.gateway.outside_margin_m,
            max_obstacle_speed_mps=cfg.gateway.max_obstacle_speed_mps,
            uav_timeout_s=mav.uav_timeout_s, emit_raw=False)
        self.stream = mav.stream
        self.kept: list[tuple[int, Any]] = []
        self.dropped_events = 0
        self.held: set[str] = set()
        self.mav: MavlinkTransport | None = None
        self.session: Any = None
        self.link: Any = None
        self._stop = asyncio.Event()
        # where the links deliver: the stage now, the gateway after hand_over
        self._on_datagram: Any = self._survey_datagram
        self._on_ugv: Any = self._survey_ugv
        self._on_tap: Any = None

    # ------------------------------------------------------------------ links

    async def open(self) -> None:
        from adapters.ugv_link import UgvLink
        from adapters.zenoh_session import open_session

        cfg = self.cfg
        loop = asyncio.get_running_loop()
        self.mav = await MavlinkTransport(
            cfg.mavlink.url, lambda d, t: self._on_datagram(d, t)).open()
        self.session = open_session(_zenoh_table(cfg), cfg.base_dir)
        self.link = UgvLink(self.session, cfg.field_id, list(cfg.ugvs), loop,
                            lambda ev: self._on_ugv(ev), tap=self._tap,
                            max_ugv_speed_mps=cfg.gateway.max_ugv_speed_mps)
        log.info("surveying: waiting for the UAV's rows (MAVLink %s); the mission starts on "
                 "FIELD_SURVEY_STATUS done or %.0f s without a new row", cfg.mavlink.url,
                 self.phase.rows_wait_ns / 1e9)
        print(f"READY gateway {json.dumps({'mavlink': self.mav.local_address, 'phase': 'survey'})}",
              flush=True)

    def _tap(self, direction: str, key: str, payload: bytes, t_ns: int) -> None:
        fn = self._on_tap
        if fn is not None:
            fn(direction, key, payload, t_ns)

    async def close(self) -> None:
        if self.link is not None:
            with contextlib.suppress(Exception):
                self.link.close()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
        if self.mav is not None:
            with contextlib.suppress(Exception):
                await self.mav.close()

    # ------------------------------------------------------------------ inputs

    def _keep(self, t_ns: int, ev: Any) -> None:
        if len(self.kept) < _MAX_KEPT_EVENTS:
            self.kept.append((t_ns, ev))
        else:
            self.dropped_events += 1

    def _survey_datagram(self, data: bytes, t_ns: int) -> None:
        recv = self.decoder.receive_stream if self.stream else self.decoder.receive_datagram
        for ev in recv(data, t_ns):
            if isinstance(ev, RowBox):
                self.phase.on_row(ev, t_ns)
                self._keep(t_ns, ev)
            elif isinstance(ev, SurveyStatus):
                first_done = ev.done and ev.survey_id not in self.phase.done_surveys
                self.phase.on_status(ev, t_ns)
                self._keep(t_ns, ev)
                if first_done:
                    log.info("survey %d done: %d rows sent, %d rows held", ev.survey_id,
                             ev.rows_sent, self.phase.merger.n_rows)

    def _survey_ugv(self, ev: Any) -> None:
        """A UGV state while surveying: told to hold where it is (once)."""
        if not isinstance(ev, UgvState) or ev.ugv in self.held:
            return
        self.held.add(ev.ugv)
        # no graph yet: node 0 and the UGV's own position (hold means "stay where you are");
        # seq 0, so that the mission's first waypoint (seq 1) is newer
        wp = Waypoint(0, time.time_ns(), 0, float(ev.lat), float(ev.lon), 0.0, 0.0, True, ())
        with contextlib.suppress(Exception):
            self.link.publish_waypoint(ev.ugv, wp)
        log.info("%s told to hold until the survey is done", ev.ugv)

    # ------------------------------------------------------------------ the wait

    async def wait(self) -> SurveyField | None:
        """Until the start rule holds (None: stopped by a signal first)."""
        period = self.cfg.gateway.replan_period_s
        status_period = self.cfg.gateway.status_period_s
        next_status = 0.0
        last_seen = -1
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                signal.signal(sig, lambda *_a: loop.call_soon_threadsafe(self._stop.set))
        while not self._stop.is_set():
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._stop.wait(), timeout=period)
            now = time.time_ns()
            self.decoder.tick(now)
            sf = self.phase.poll(now)
            if sf is not None:
                log.info("survey complete (%s): %d rows, %d nodes, %d edges; the mission starts",
                         sf.reason, len(sf.field.boxes), sf.field.n_nodes, sf.field.n_edges)
                return sf
            st = self.phase.status()
            if time.monotonic() >= next_status or st["rows_received"] != last_seen:
                # a line when rows came in, else one every 10 status periods
                next_status = time.monotonic() + 10 * status_period
                last_seen = st["rows_received"]
                log.info("surveying: %d row reports, %d rows held (%d low confidence)%s",
                         st["rows_received"], st["rows"], st["low_confidence"],
                         f"; {st['build_error']}" if st["build_error"] else "")
        return None

    def hand_over(self, gw: Gateway) -> None:
        """The open links now deliver to the gateway."""
        gw.mav, gw.session, gw.link = self.mav, self.session, self.link
        self._on_datagram = gw._on_datagram
        self._on_ugv = gw._on_ugv_event
        self._on_tap = gw._tap_any_thread
        self.mav = self.session = self.link = None


class SurveyedGateway(Gateway):
    """A gateway on a surveyed field: records the survey, writes the field file beside the
    recording, and keeps surveying: rows that come after the start rebuild the field in a
    thread, and the core swaps it in (:class:`gateway.core.events.FieldRebuilt`)."""

    def __init__(self, cfg: MissionConfig, sf: SurveyField, stage: SurveyStage,
                 resume: dict[str, Any] | None = None) -> None:
        from gateway.core.survey import starts_on

        starts, why = starts_on(cfg.starts, sf.field)
        if why:
            log.warning("%s", why)
        if starts != tuple(cfg.starts):
            cfg = dataclasses.replace(cfg, starts=starts)
        super().__init__(cfg, sf.field, sf.geojson, resume)
        self.survey = sf
        self.stage = stage
        self.side_path: Path | None = None
        self.rebuilds = 0

    # -- rows after the start ---------------------------------------------------------------

    def _on_datagram(self, data: bytes, t_ns: int) -> None:
        super()._on_datagram(data, t_ns)
        st = self.stage
        recv = st.decoder.receive_stream if st.stream else st.decoder.receive_datagram
        for ev in recv(data, t_ns):
            if isinstance(ev, RowBox):
                st.phase.on_row(ev, t_ns)
            elif isinstance(ev, SurveyStatus):
                st.phase.on_status(ev, t_ns)
                if self.core is not None and self.rec is not None:
                    self._write(lambda r, ev=ev: r.write_event(TOPIC_SURVEY_STATUS, ev, t_ns))

    async def _status_loop(self) -> None:
        await asyncio.gather(super()._status_loop(), self._rebuild_loop())

    async def _rebuild_loop(self) -> None:
        """Rebuild the field when rows were added (off the loop: a step never waits), start
        a planner on it, then hand it to the core."""
        from gateway.core.survey import build_field
        from gateway.recordings.contents import graph_hash
        from planner.errors import FieldError

        period = max(self.cfg.gateway.status_period_s, 0.5)     # at most twice a second
        ph = self.stage.phase
        next_ok = 0.0
        while not self._stop.is_set():
            await asyncio.sleep(period)
            if not ph.rebuild_due() or time.monotonic() < next_ok:
                continue
            snap = ph.snapshot()
            t0 = time.monotonic()
            try:
                sf = await asyncio.to_thread(build_field, *snap, "more rows")
            except FieldError as e:
                log.warning("survey rebuild v%d failed: %s", snap[3], e)
                continue
            finally:
                # a UAV that keeps sending new rows cannot keep the gateway rebuilding
                next_ok = time.monotonic() + max(_REBUILD_MIN_S, 3 * (time.monotonic() - t0))
            if graph_hash(sf.field) == graph_hash(self.f):
                continue                     # the new rows joined no graph (or merged)
            worker = await asyncio.to_thread(self._prepared_worker, sf.field)
            if worker is None or self._stop.is_set():
                continue
            self._next_worker = worker
            self._write(lambda r, sf=sf: r.add_attachment(
                "field.geojson", "application/geo+json", sf.geojson.encode()))
            self._write_side(sf.geojson)
            self.survey = sf
            self.rebuilds += 1
            log.info("survey: %d rows now, field v%d has %d nodes (was %d); swapping it in",
                     len(sf.field.boxes), sf.version, sf.field.n_nodes, self.f.n_nodes)
            from gateway.core.events import FieldRebuilt

            now = time.time_ns()
            summary = {**ph.status(), "t_ns": now, "field_file": str(self.side_path)}
            self._write(lambda r, s=summary, t=now: r.write_event(TOPIC_SURVEY_STATUS, s, t))
            self.feed(FieldRebuilt(sf.geojson, sf.version))

    def status(self) -> dict[str, Any]:
        out = super().status()
        out["survey"] = self.stage.phase.status()
        return out

    def _prepared_worker(self, f: Field) -> Any:
        """A planner process on ``f``, started and ready before the swap."""
        from gateway.runtime.planner_worker import PlannerWorker

        w = PlannerWorker(
            f, self.params,
            lambda j, out, dt: self._from_thread(self._plan_done, j, out, dt),
            lambda why: self._from_thread(self._worker_died, "planner worker", why))
        if not w.wait_ready(120.0) or not w.alive:
            with contextlib.suppress(Exception):
                w.close()
            log.error("survey: the planner on the rebuilt field did not start")
            return None
        return w

    def execute(self, actions: Any, now_ns: int) -> None:
        from gateway.core.actions import FieldChanged

        acts = list(actions)
        for i, a in enumerate(acts):
            if isinstance(a, FieldChanged):
                super().execute(acts[:i], now_ns)
                self._field_changed(a, now_ns)
                self.execute(acts[i + 1:], now_ns)
                return
        super().execute(acts, now_ns)

    def _field_changed(self, a: Any, now_ns: int) -> None:
        old, self.f = self.worker, a.field
        nxt = getattr(self, "_next_worker", None)
        self._next_worker = None
        if nxt is not None:
            self.worker = nxt
        else:                                  # (replayed or unexpected: start one now)
            self._start_worker()
        if old is not None and old is not self.worker:
            with contextlib.suppress(Exception):
                old.close(0.5)
        if self.route_worker is not None:      # restarted on the new field when asked
            with contextlib.suppress(Exception):
                self.route_worker.close(0.5)
            self.route_worker = None
        self._write(lambda r: r.write_viz_field(self.f.to_geojson(), now_ns))
        if self.live is not None:
            with contextlib.suppress(Exception):
                self.live.log_field(self.f.to_geojson(), now_ns)
        if a.lost_visited or a.relocated:
            log.warning("survey rebuild: %d visited nodes had no node within 1 m in the new "
                        "graph; relocated: %s", a.lost_visited, ", ".join(a.relocated) or "-")

    def _write_side(self, text: str) -> None:
        if self.side_path is None:
            return
        try:
            self.side_path.write_text(text + "\n", encoding="utf-8")
        except OSError as e:
            log.error("cannot write the surveyed field next to the recording (%s): %s",
                      self.side_path, e.strerror or e)

    async def _setup(self) -> None:
        await super()._setup()
        rec = self.rec
        if rec is None:
            return
        path = Path(str(rec.path))
        side = path.with_name(path.stem + ".field.geojson")
        self.side_path = side
        self._write_side(self.survey.geojson)
        log.info("surveyed field written to %s", side)
        for t_ns, ev in self.stage.kept:
            self._write(lambda r, t=t_ns, ev=ev: r.write_event(
                TOPIC_SURVEY_STATUS if isinstance(ev, SurveyStatus) else TOPIC_ROWS, ev, t))
        now = time.time_ns()
        status = {**self.stage.phase.status(), "t_ns": now, "field_file": str(side),
                  "kept_events": len(self.stage.kept),
                  "dropped_events": self.stage.dropped_events}
        self._write(lambda r: r.write_event(TOPIC_SURVEY_STATUS, status, now))


def run_surveyed_gateway(cfg: MissionConfig, base: Field | None,
                         foxglove_port: int | None = None) -> int:
    """Survey, then run the mission on the surveyed field; returns the exit code."""
    key = None
    if cfg.mavlink.signing_key_file:
        from adapters.mavlink_signing import load_signing_key

        key = load_signing_key(str(cfg.path(cfg.mavlink.signing_key_file)))

    async def main() -> int:
        stage = SurveyStage(cfg, base, key)
        try:
            await stage.open()
            sf = await stage.wait()
        except BaseException:
            await stage.close()
            raise
        if sf is None:
            await stage.close()
            log.info("stopped before the survey was done: no mission")
            print("RESULT " + json.dumps({"reason": "stopped while surveying",
                                          **stage.phase.status()}), flush=True)
            return 0
        gw = SurveyedGateway(cfg, sf, stage)
        gw.foxglove_port = foxglove_port
        stage.hand_over(gw)
        return await gw.run()

    return asyncio.run(main())
