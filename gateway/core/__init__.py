"""The mission core: every decision the gateway takes, without I/O.

- :mod:`gateway.core.events`: what the core is told (datagrams, UGV states, ticks, results);
- :mod:`gateway.core.actions`: what it asks for (waypoints, records, logs, plan requests);
- :mod:`gateway.core.state`: what it knows;
- :mod:`gateway.core.planning`: the planner's job, its answer and the function that solves it;
- :mod:`gateway.core.mission`: ``Mission.handle(event, now_ns) -> [Action]``, the decisions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .state import Settings

if TYPE_CHECKING:
    from gateway.config import MissionConfig

__all__ = ["settings_from"]


def settings_from(cfg: MissionConfig, signing_key: bytes | None = None) -> Settings:
    """The core's :class:`~gateway.core.state.Settings` from a mission config.

    Every value is read from the typed sections (:mod:`gateway.config.schema` holds the
    defaults, and only it). The planner parameters, safety horizon included, are
    ``cfg.params`` (derived once, by :func:`gateway.config.load_config`).
    """
    g, m = cfg.gateway, cfg.mavlink
    return Settings(
        obstacle_ttl_s=g.obstacle_ttl_s,
        hold_radius_m=g.hold_radius_m,
        uav_timeout_s=m.uav_timeout_s,
        # a half turn, and for a UGV that brakes and speeds up again, v / a more
        turn_back_s=180.0 / g.ugv_turn_rate_dps + (
            g.ugv_speed_mps / g.ugv_accel_mps2 if g.ugv_accel_mps2 > 0 else 0.0),
        replan_period_s=g.replan_period_s,
        status_period_s=g.status_period_s,
        max_duration_s=g.max_duration_s,
        blocked_timeout_s=g.blocked_timeout_s,
        uav_sysid=m.uav_sysid,
        signing_key=signing_key,
        field_margin_m=g.outside_margin_m,
        max_obstacle_speed_mps=g.max_obstacle_speed_mps,
        mavlink_stream=m.stream,
        max_tracks=g.max_tracks,
        mode=cfg.params.mode,
        route_budget_s=cfg.planner.route_budget_s,
        coverage=cfg.mission.coverage,
        record_on_error=cfg.record.on_error,
        ugv_join_timeout_s=g.ugv_join_timeout_s,
        # the gateway holds for its first route plan, its budget + 2 s at most (measured:
        # docs/mission-core.md, "The start")
        first_routes_wait_s=cfg.planner.route_budget_s + 2.0,
        hold_standoff_m=g.hold_standoff_m,
    )
