"""The gateway process: MAVLink in, planner, Zenoh out, MCAP recording, in one asyncio loop.

The planner runs in a worker thread (``asyncio.to_thread``), one step at a time, so the
transports never wait on it. Every datagram in and every Zenoh sample in and out is
recorded, with the planner's steps and their inputs (``/planner/step``), so that
``fieldgw replay --check`` can re-run them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import signal
import threading
import time
from dataclasses import replace
from typing import Any

from adapters.events import (
    Hotspot,
    LinkHealth,
    ObstacleLost,
    ObstacleTrack,
    RowBox,
    TerrainPatch,
    UavState,
)
from adapters.mavlink_codec import MavlinkDecoder, RawFrame, field_bounds_of
from adapters.mavlink_transport import MavlinkTransport
from adapters.mcap_record import Recorder
from adapters.zenoh_payloads import Plan, PlanUgv, UgvJoined, UgvLeft, UgvState
from gateway.config import MissionConfig, render_config
from gateway.core.mission import Mission
from planner.field import Field
from planner.model import Params
from planner.weights import EdgeWeights

__all__ = ["Gateway", "run_gateway"]

log = logging.getLogger("fieldgw.gateway")


def _metres(d: float) -> float | None:
    return None if math.isinf(d) else round(d, 3)


def safety_params(cfg: MissionConfig, field: Field) -> Params:
    """The planner parameters with the safety horizon the UGVs need.

    A UGV sent onto a node must be able to reach it, wait for its next plan and leave it
    again before the machinery gets there. The planner times each edge at the UGV's speed;
    the fixed part is two half turns at its turn rate and two planning periods.
    ``gateway.safety_horizon_s`` > 0 overrides the fixed part.
    """
    g = cfg.gateway
    v = max(float(g["ugv_speed_mps"]), 1e-3)
    h = float(g["safety_horizon_s"])
    if h <= 0:
        turn = 180.0 / max(float(g["ugv_turn_rate_dps"]), 1e-3)
        h = 2 * turn + 2 * float(g["replan_period_s"])
    del field
    return replace(cfg.params, safety_horizon_s=h, ugv_speed_mps=v)


class Gateway:
    """One mission run (see module docstring)."""

    def __init__(self, cfg: MissionConfig, field: Field, field_text: str,
                 resume: dict[str, Any] | None = None) -> None:
        self.cfg = cfg
        self.f = field
        self.field_text = field_text
        g = cfg.gateway
        self.params = safety_params(cfg, field)
        self.mission = Mission(field, cfg.ugvs, self.params, cfg.starts,
                               obstacle_ttl_s=float(g["obstacle_ttl_s"]),
                               hold_radius_m=float(g["hold_radius_m"]),
                               uav_timeout_s=float(cfg.mavlink["uav_timeout_s"]),
                               turn_back_s=180.0 / max(float(g["ugv_turn_rate_dps"]), 1e-3))
        self.resume = resume
        self.rec: Recorder | None = None
        self.link: Any = None
        self.session: Any = None
        self.mav: MavlinkTransport | None = None
        self.decoder: MavlinkDecoder | None = None
        self._plan_needed = asyncio.Event()
        self._planning = False
        self._stop = asyncio.Event()
        self.exit_code = 0
        self.counters: dict[str, int] = {"datagrams": 0, "zenoh_in": 0, "zenoh_out": 0,
                                         "steps": 0, "waypoints": 0}
        self.started_ns = time.time_ns()
        self.result: dict[str, Any] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self.console: Any = None
        self.live: Any = None
        self.foxglove_port: int | None = None
        self._loop_thread = 0

    # -- recording helpers ----------------------------------------------------------------

    def _tap_any_thread(self, direction: str, key: str, payload: bytes, t_ns: int) -> None:
        """The UGV link calls this on zenoh's threads too: hop onto the loop."""
        if self._loop is not None and threading.get_ident() != self._loop_thread:
            self._loop.call_soon_threadsafe(self._tap, direction, key, bytes(payload), t_ns)
        else:
            self._tap(direction, key, payload, t_ns)

    def _tap(self, direction: str, key: str, payload: bytes, t_ns: int) -> None:
        self.counters["zenoh_in" if direction == "in" else "zenoh_out"] += 1
        if self.rec is not None:
            self.rec.write_zenoh(direction, key, payload, t_ns)

    # -- MAVLink side ---------------------------------------------------------------------

    def _on_datagram(self, data: bytes, t_ns: int) -> None:
        self.counters["datagrams"] += 1
        if self.rec is not None:
            self.rec.write_mavlink(bytes(data), t_ns)
        assert self.decoder is not None
        recv = (self.decoder.receive_datagram if self.mav is None or self.mav.kind == "datagram"
                else self.decoder.receive_stream)
        for ev in recv(data, t_ns):
            self._on_uav_event(ev, t_ns)

    def _on_uav_event(self, ev: Any, t_ns: int) -> None:
        m = self.mission
        rec = self.rec
        if not isinstance(ev, LinkHealth):
            m.on_uav_heard(t_ns)
        if isinstance(ev, RawFrame):
            return
        if isinstance(ev, ObstacleTrack):
            new = ev.track_id not in {t.track_id for t in m.tracks.tracks()}
            changed = m.on_track(ev)
            if rec:
                rec.write_event("/obstacles", ev, t_ns)
            if new:
                log.info("machinery %d seen at (%.1f, %.1f) m, %.1f m/s", ev.track_id, ev.x_m,
                         ev.y_m, math.hypot(ev.vx_mps, ev.vy_mps))
            if changed:      # a refresh that keeps it on the same edge waits for the period
                self._plan_needed.set()
        elif isinstance(ev, TerrainPatch):
            fresh = ev.patch_id not in m.mud
            m.on_patch(ev)
            if rec:
                rec.write_event("/terrain", ev, t_ns)
            if fresh:
                log.info("mud patch %d reported, severity %.1f", ev.patch_id, ev.severity)
                self._plan_needed.set()
        elif isinstance(ev, Hotspot):
            m.on_hotspot(ev)
            if rec:
                rec.write_event("/hotspots", ev, t_ns)
        elif isinstance(ev, RowBox):
            if rec:
                rec.write_event("/rows", ev, t_ns)
        elif isinstance(ev, UavState):
            if rec:
                rec.write_event("/uav/state", ev, t_ns)
        elif isinstance(ev, LinkHealth):
            self._on_link(ev, t_ns)

    def _on_link(self, ev: LinkHealth, t_ns: int) -> None:
        self.mission.on_link(ev.up, t_ns)
        if self.rec:
            self.rec.write_event("/uav/state", ev, t_ns)
        if ev.up:
            log.info("UAV link up")
        else:
            log.warning("UAV link lost (%s); UGVs within %.0f m of the last known machinery hold",
                        ev.reason, self.mission.hold_radius_m)
        self._plan_needed.set()

    # -- UGV side -------------------------------------------------------------------------

    def _on_ugv_event(self, ev: Any) -> None:
        m = self.mission
        t_ns = time.time_ns()
        if isinstance(ev, UgvJoined):
            s = m.by_name.get(ev.ugv)
            back = s is not None and s.left_before
            if m.on_joined(ev.ugv):
                log.info("%s %s", ev.ugv, "is back: told to hold, then rejoins" if back
                         else "joined")
                if back and s is not None and not math.isnan(s.x_m):
                    near = m.f.nearest_node(s.x_m, s.y_m)
                    self._send([(s.name, m.waypoint(s, near, t_ns, True))])
                self._plan_needed.set()
        elif isinstance(ev, UgvLeft):
            if m.on_left(ev.ugv):
                log.warning("%s left (lost); its cell is shared among the others", ev.ugv)
                self._plan_needed.set()
        elif isinstance(ev, UgvState):
            if m.on_state(ev.ugv, ev, t_ns):
                self._plan_needed.set()
            s = m.by_name.get(ev.ugv)
            if s is not None and s.relocate and s.node is not None:
                s.relocate = False
                log.info("%s is between nodes: sent to node %d first", s.name, s.node)
                self._send([(s.name, m.waypoint(s, s.node, t_ns, False))])
            if s is not None:
                m.note_clearance(s, t_ns)
            if self.rec is not None and s is not None:
                self.rec.write_viz_ugv(ev.ugv, ev.lat, ev.lon, 0.0, t_ns, ev.heading_deg)
                if self.live is not None:
                    with contextlib.suppress(Exception):
                        self.live.log_ugv(ev.ugv, ev.lat, ev.lon, 0.0, t_ns, ev.heading_deg)

    def _send(self, cmds: list[tuple[str, Any]]) -> None:
        for name, wp in cmds:
            self.counters["waypoints"] += 1
            self.link.publish_waypoint(name, wp)

    # -- planning loop --------------------------------------------------------------------

    async def _planning_loop(self) -> None:
        m = self.mission
        period = float(self.cfg.gateway["replan_period_s"])
        while not self._stop.is_set():
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._plan_needed.wait(), timeout=period)
            self._plan_needed.clear()
            now = time.time_ns()
            for lost in m.expire_tracks(now):
                self._record_lost(lost)
            if self.decoder is not None:
                for ev in self.decoder.tick(now):
                    self._on_link(ev, now)
            if m.done():
                await self._finish("covered")
                return
            w_now = None if m.link_up else m.current_weights(now)   # ghosts: who must evade
            todo = m.ready(w_now)
            if not todo:
                self._check_in_transit(now, w_now)
                continue
            snapshot = m.inputs(now, todo)        # on the loop: the thread only reads it
            inp, res, dt, changed = await asyncio.to_thread(m.solve, snapshot)
            now = time.time_ns()
            cmds = m.apply(res, now)
            if m.last_weights is not None:
                cmds += self._send_back(m.unsafe_in_transit(m.last_weights), now)
            w_inputs = inp.to_json()
            self.counters["steps"] += 1
            step = {
                "step": m.step_no, "t_ns": now, "mode": self.params.mode,
                "weights_changed": changed, "H": res.H, "H_after": res.H_after,
                "moves": list(res.moves), "reasons": [d.reason for d in res.decisions],
                "goals": list(res.goals), "decision_time_s": dt,
                "cells": {m.slots[k].name: int((res.owner == k).sum())
                          for k in range(len(m.slots))},
                "inputs": w_inputs,
            }
            if self.rec is not None:
                self.rec.write_event("/planner/step", step, now)
            moves = ", ".join(f"{m.slots[d.ugv].name}->{d.move}" if d.move is not None else
                              f"{m.slots[d.ugv].name} {d.reason}"
                              for d in res.decisions if d.reason != "idle")
            log.info("step %d: H %.1f, %s (%.1f ms), %.0f%% covered", m.step_no, res.H, moves,
                     dt * 1e3, 100 * m.covered_fraction())
            m.cells = {m.slots[k].name: int((res.owner == k).sum()) for k in range(len(m.slots))}
            self._send(cmds)
            self._publish_plan(res, now)

    def _send_back(self, ugvs: list[int], now: int) -> list[tuple[str, Any]]:
        out = []
        for k in ugvs:
            name, wp = self.mission.send_back(k, now)
            log.warning("%s sent back to node %d: machinery ahead on its way", name, wp.node)
            out.append((name, wp))
        return out

    def _check_in_transit(self, now: int, w: EdgeWeights | None = None) -> None:
        m = self.mission
        if not any(s.target is not None and s.target != s.node for s in m.slots):
            return
        if w is None:
            w = m.current_weights(now)
        self._send(self._send_back(m.unsafe_in_transit(w), now))

    def _record_lost(self, lost: ObstacleLost) -> None:
        log.info("machinery %d not seen for %.0f s: track dropped", lost.track_id,
                 self.mission.tracks.ttl_ns / 1e9)
        if self.rec:
            self.rec.write_event("/obstacles", lost, lost.t_ns)
        self._plan_needed.set()

    def _publish_plan(self, res: Any, now: int) -> None:
        m = self.mission
        ugvs = tuple(PlanUgv(s.name, s.node, int((res.owner == s.index).sum()),
                             float(m.f.xy_m[s.node][0]) if s.node is not None else None,
                             float(m.f.xy_m[s.node][1]) if s.node is not None else None,
                             s.target) for s in m.slots)
        with contextlib.suppress(Exception):
            self.link.publish_plan(Plan(m.step_no, now, float(res.H), self.params.mode, ugvs))

    def status(self) -> dict[str, Any]:
        m = self.mission
        return {"t_ns": time.time_ns(),
                "links": {"uav": "up" if m.link_up else "lost",
                          "ugvs": {s.name: s.present for s in m.slots}},
                "counters": {**self.counters, **self._link_counters()},
                "progress": m.summary()}

    def _link_counters(self) -> dict[str, int]:
        """``mavlink_accepted``, ``mavlink_rejected_<reason>`` and the UGV link's own
        counters as ``zenoh_<name>`` (``zenoh_rej_<reason>`` are its rejections)."""
        out: dict[str, int] = {}
        if self.decoder is not None:
            for k, v in self.decoder.counters().items():
                out["mavlink_accepted" if k == "accepted" else f"mavlink_rejected_{k}"] = v
        for k, v in (getattr(self.link, "counters", {}) or {}).items():
            out[f"zenoh_{k}"] = v
        return out

    async def _status_loop(self) -> None:
        period = float(self.cfg.gateway["status_period_s"])
        last = -1.0
        while not self._stop.is_set():
            await asyncio.sleep(period)
            m = self.mission
            cov = m.covered_fraction()
            if cov != last:
                last = cov
                log.info("progress: %.0f%% of %d nodes covered, step %d, %d machinery tracks, "
                         "UAV link %s", 100 * cov, int(m.todo.sum()), m.step_no, len(m.tracks),
                         "up" if m.link_up else "LOST")
            if self.rec is not None:
                self.rec.write_viz_obstacles(self._obstacles_geojson(), time.time_ns())
            if self.live is not None:
                with contextlib.suppress(Exception):
                    self.live.log_obstacles(self._obstacles_geojson(), time.time_ns())
            if self.console is not None:
                self.console.update(self.status())
            maxd = float(self.cfg.gateway["max_duration_s"])
            if maxd > 0 and (time.time_ns() - self.started_ns) / 1e9 > maxd:
                log.error("mission did not finish within max_duration_s = %.0f s", maxd)
                self.exit_code = 1
                await self._finish("timeout")

    def _obstacles_geojson(self) -> dict[str, Any]:
        feats = []
        for tr in self.mission.tracks.tracks():
            feats.append({"type": "Feature", "properties": {"track_id": tr.track_id},
                          "geometry": {"type": "Point", "coordinates": [tr.lon_deg, tr.lat_deg]}})
        return {"type": "FeatureCollection", "features": feats}

    async def _finish(self, reason: str) -> None:
        if self._stop.is_set():
            return
        m = self.mission
        now = time.time_ns()
        if self.link is not None:
            self._send(m.hold_all(now))
        self.result = {"reason": reason, "covered_fraction": m.covered_fraction(),
                       "distance_m": round(sum(m.distance_m), 2), "steps": m.step_no,
                       "min_obstacle_distance_m": _metres(m.min_obstacle_distance_m),
                       "min_obstacle_distance_first_sight_m":
                           _metres(m.min_obstacle_distance_any_m),
                       "recording": str(self.rec.path) if self.rec else None,
                       "counters": {**self.counters, **self._link_counters()}}
        log.info("mission %s: %.0f%% covered, %.0f m driven, %d steps", reason,
                 100 * m.covered_fraction(), sum(m.distance_m), m.step_no)
        self._stop.set()

    # -- lifecycle ------------------------------------------------------------------------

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

    async def run(self) -> int:
        from adapters.ugv_link import UgvLink
        from adapters.zenoh_session import open_session

        cfg = self.cfg
        loop = asyncio.get_running_loop()
        self._loop, self._loop_thread = loop, threading.get_ident()
        meta = {"field_id": cfg.field_id, "ugvs": ",".join(cfg.ugvs), "mode": self.params.mode,
                "config": render_config(replace(cfg, params=self.params)), "field": cfg.field,
                "origin": f"{self.f.frame.lat0_deg},{self.f.frame.lon0_deg}",
                "versions": _versions()}
        self.rec = Recorder.open(cfg.record_dir, meta, [
            ("field.geojson", "application/geo+json", self.field_text.encode()),
            ("mission.toml", "application/toml",
             render_config(replace(cfg, params=self.params)).encode())])
        self.rec.start_autoflush(loop)
        self.rec.declare_topic("/planner/step", dict)
        if self.resume:
            self.rec.link_previous(self.resume["path"], self.resume.get("last_t_ns"))
            self.mission.restore(self.resume["visited"], self.resume["positions"])
            log.info("resumed from %s: %d nodes already visited", self.resume["path"],
                     len(self.resume["visited"]))
        self.rec.write_viz_field(self.f.to_geojson(), time.time_ns())
        log.info("recording to %s", self.rec.path)
        key = None
        if cfg.mavlink["signing_key_file"]:
            from adapters.mavlink_signing import load_signing_key

            key = load_signing_key(str(cfg.path(cfg.mavlink["signing_key_file"])))
        g = cfg.gateway
        self.decoder = MavlinkDecoder(self.f.frame, cfg.mavlink["uav_sysid"], key,
                                      field_bounds=field_bounds_of(self.f.xy_m),
                                      field_margin_m=float(g["outside_margin_m"]),
                                      max_obstacle_speed_mps=float(g["max_obstacle_speed_mps"]),
                                      uav_timeout_s=float(cfg.mavlink["uav_timeout_s"]),
                                      emit_raw=False)
        try:
            self.mav = await MavlinkTransport(cfg.mavlink["url"], self._on_datagram).open()
            self.session = open_session(cfg.zenoh, cfg.base_dir)
            self.link = UgvLink(self.session, cfg.field_id, list(cfg.ugvs), loop,
                                self._on_ugv_event, tap=self._tap_any_thread)
            self.link.serve_status(self.status)
            log.info("gateway up: MAVLink %s, Zenoh %s %s, field %s (%d nodes), UGVs %s",
                     cfg.mavlink["url"], cfg.zenoh.get("mode"), cfg.zenoh.get("listen"),
                     self.f.name, self.f.n_nodes, ", ".join(cfg.ugvs))
            print(f"READY gateway {json.dumps({'mavlink': self.mav.local_address})}", flush=True)
            self._start_views()
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.add_signal_handler(sig, lambda: asyncio.ensure_future(
                        self._finish("stopped by operator")))
            tasks = [asyncio.create_task(self._planning_loop()),
                     asyncio.create_task(self._status_loop())]
            await self._stop.wait()
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            await asyncio.sleep(0.2)   # let the hold waypoints go out
        finally:
            if self.console is not None:
                self.console.stop()
            if self.live is not None:
                with contextlib.suppress(Exception):
                    self.live.stop()
            if self.link is not None:
                with contextlib.suppress(Exception):
                    self.link.close()
            if self.session is not None:
                with contextlib.suppress(Exception):
                    self.session.close()
            if self.mav is not None:
                await self.mav.close()
            await asyncio.sleep(0.05)      # samples handed over from zenoh's threads
            if self.result:
                # counted after the links closed, so they match what was recorded
                self.result["counters"] = {**self.counters, **self._link_counters()}
            if self.rec is not None:
                if self.result:
                    with contextlib.suppress(Exception):
                        self.rec.add_metadata("result", {k: json.dumps(v)
                                                         for k, v in self.result.items()})
                self.rec.close()
        print("RESULT " + json.dumps(self.result), flush=True)
        return self.exit_code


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


