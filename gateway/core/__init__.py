"""The mission core: every decision the gateway takes, without I/O.

- :mod:`gateway.core.events`: what the core is told (datagrams, UGV states, ticks, results);
- :mod:`gateway.core.actions`: what it asks for (waypoints, records, logs, plan requests);
- :mod:`gateway.core.state`: what it knows;
- :mod:`gateway.core.planning`: the planner's job, its answer and the function that solves it;
- :mod:`gateway.core.mission`: ``Mission.handle(event, now_ns) -> [Action]``, the decisions.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from planner.model import Params

from .state import Settings

__all__ = ["settings_from", "params_from"]


def _get(section: Any, key: str, default: Any) -> Any:
    try:
        v = section[key]
    except (KeyError, TypeError, AttributeError):
        v = getattr(section, key, default)
    return default if v is None else v


def params_from(cfg: Any) -> Params:
    """The planner parameters with the safety horizon the UGVs need.

    A UGV sent onto a node must be able to reach it, wait for its next plan and leave it
    again before the machinery gets there. The planner times each edge at the UGV's speed;
    the fixed part is two half turns at its turn rate and two planning periods.
    ``gateway.safety_horizon_s`` > 0 overrides the fixed part.
    """
    g = cfg.gateway
    v = max(float(_get(g, "ugv_speed_mps", 1.0)), 1e-3)
    h = float(_get(g, "safety_horizon_s", 0.0))
    if h <= 0:
        turn = 180.0 / max(float(_get(g, "ugv_turn_rate_dps", 90.0)), 1e-3)
        h = 2 * turn + 2 * float(_get(g, "replan_period_s", 0.5))
    return replace(cfg.params, safety_horizon_s=h, ugv_speed_mps=v)


def settings_from(cfg: Any, signing_key: bytes | None = None) -> Settings:
    """The core's :class:`~gateway.core.state.Settings` from a mission config."""
    g, m = cfg.gateway, cfg.mavlink
    url = str(_get(m, "url", "udpin:"))
    rec = getattr(cfg, "record", None)
    return Settings(
        obstacle_ttl_s=float(_get(g, "obstacle_ttl_s", 3.0)),
        hold_radius_m=float(_get(g, "hold_radius_m", 15.0)),
        uav_timeout_s=float(_get(m, "uav_timeout_s", 5.0)),
        turn_back_s=180.0 / max(float(_get(g, "ugv_turn_rate_dps", 90.0)), 1e-3),
        replan_period_s=float(_get(g, "replan_period_s", 0.5)),
        status_period_s=float(_get(g, "status_period_s", 1.0)),
        max_duration_s=float(_get(g, "max_duration_s", 0.0)),
        blocked_timeout_s=float(_get(g, "blocked_timeout_s", 300.0)),
        uav_sysid=int(_get(m, "uav_sysid", 1)),
        signing_key=signing_key,
        field_margin_m=float(_get(g, "outside_margin_m", 50.0)),
        max_obstacle_speed_mps=float(_get(g, "max_obstacle_speed_mps", 15.0)),
        mavlink_stream=not url.startswith(("udp", "udpin", "udpout")),
        max_tracks=int(_get(g, "max_tracks", 64)),
        mode=str(getattr(cfg, "mode", cfg.params.mode)),
        route_budget_s=float(_get(getattr(cfg, "planner", {}), "route_budget_s", 2.0)),
        coverage=str(getattr(cfg, "coverage", "nodes")),
        record_on_error=str(_get(rec, "on_error", "hold")) if rec is not None else "hold",
        ugv_join_timeout_s=float(_get(g, "ugv_join_timeout_s", 10.0)),
        # the gateway holds for its first route plan, its budget + 2 s at most (measured:
        # docs/mission-core.md, "The start")
        first_routes_wait_s=float(_get(getattr(cfg, "planner", {}), "route_budget_s", 2.0))
        + 2.0,
    )
