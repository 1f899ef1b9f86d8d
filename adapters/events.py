"""Plain domain events that cross the wire boundaries (msgspec Structs, frozen, tagged).

Positions are in the field's ENU frame (``x_m`` east, ``y_m`` north, ``z_m`` up) and also in
WGS84 where the wire had them; velocities in m/s ENU; times as int nanoseconds (``t_ns``,
the gateway's receive clock unless a name says otherwise).
"""

from __future__ import annotations

import msgspec

__all__ = ["UavState", "ObstacleTrack", "ObstacleLost", "TerrainPatch", "RowBox", "Hotspot",
           "SurveyStatus", "LinkHealth", "UavEvent"]


class UavState(msgspec.Struct, frozen=True, tag=True):
    """The UAV's own state (HEARTBEAT + GLOBAL_POSITION_INT)."""

    t_ns: int
    sysid: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    x_m: float
    y_m: float
    z_m: float
    vx_mps: float
    vy_mps: float
    vz_mps: float
    heading_deg: float


class ObstacleTrack(msgspec.Struct, frozen=True, tag=True):
    """A moving obstacle seen by the UAV (ADSB_VEHICLE or CAMERA_TRACKING_GEO_STATUS)."""

    t_ns: int
    track_id: int
    source: str              # "adsb" or "camera"
    lat_deg: float
    lon_deg: float
    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    emitter_type: int = 0


class ObstacleLost(msgspec.Struct, frozen=True, tag=True):
    """A track that was not refreshed within ``obstacle_ttl_s`` and has expired."""

    t_ns: int
    track_id: int


class TerrainPatch(msgspec.Struct, frozen=True, tag=True):
    """A muddy patch (FIELD_TERRAIN_PATCH): a disc or a polygon of up to 8 vertices."""

    t_ns: int
    patch_id: int
    severity: float
    lat_deg: float
    lon_deg: float
    x_m: float
    y_m: float
    radius_m: float
    vertices_m: tuple[tuple[float, float], ...] = ()


class RowBox(msgspec.Struct, frozen=True, tag=True):
    """A detected plant-row bounding box (FIELD_ROW_BOX): 4 corners."""

    t_ns: int
    row_id: int
    corners_deg: tuple[tuple[float, float], ...]   # (lat, lon) x 4
    corners_m: tuple[tuple[float, float], ...]     # (x, y) x 4
    confidence: float


class Hotspot(msgspec.Struct, frozen=True, tag=True):
    """A hotspot (FIELD_HOTSPOT): where phi is non-zero."""

    t_ns: int
    hotspot_id: int
    lat_deg: float
    lon_deg: float
    x_m: float
    y_m: float
    radius_m: float
    weight: float


class SurveyStatus(msgspec.Struct, frozen=True, tag=True):
    """Progress of a row survey pass (FIELD_SURVEY_STATUS).

    ``rows_total`` is 0 when the UAV does not know how many rows it will report; ``done``
    says the pass is complete (the mission may start, docs/field-file.md).
    """

    survey_id: int
    rows_total: int
    rows_sent: int
    done: bool
    t_ns: int


class LinkHealth(msgspec.Struct, frozen=True, tag=True):
    """The UAV link went up or down."""

    t_ns: int
    up: bool
    reason: str = ""


UavEvent = (UavState | ObstacleTrack | ObstacleLost | TerrainPatch | RowBox | Hotspot | SurveyStatus
            | LinkHealth)
