"""A mock companion computer on a real UAV: the scenario's detections, none of the UAV's state.

On a real survey UAV the autopilot (ArduPilot, PX4; component 1) reports where the UAV is, and
a companion computer beside it (component 191, MAV_COMP_ID_ONBOARD_COMPUTER, by default; a
camera would be 100) runs the detector and reports what it sees, under the same system id.
This process is that companion: it sends what :class:`~sitl_mocks.uav.MockUav` would send for
the same scenario and config (ADSB_VEHICLE of the machinery, FIELD_TERRAIN_PATCH,
FIELD_HOTSPOT, FIELD_ROW_BOX, FIELD_SURVEY_STATUS, with the same schedule and fault switches)
**except** the UAV's own GLOBAL_POSITION_INT and the autopilot's HEARTBEAT: its HEARTBEAT is
a companion's (``MAV_TYPE_ONBOARD_CONTROLLER``, ``MAV_AUTOPILOT_INVALID``), at 1 Hz.

It sends **straight to the gateway** (``--mavlink udpout:GATEWAY:PORT``), not through the
autopilot: neither ArduCopter 4.6.2 nor PX4 v1.16 forwards the field dialect between its
links (measured: docs/mavlink.md, "MAVLink routing and real UAVs"); they do forward
ADSB_VEHICLE, CAMERA_TRACKING_GEO_STATUS and HEARTBEAT.

Run it as ``fieldgw mock uav --companion --sysid N --mavlink udpout:HOST:PORT ...`` (the
``mock uav`` flags).
"""

from __future__ import annotations

from adapters.mavlink_codec import (
    MAV_AUTOPILOT_INVALID,
    MAV_TYPE_ONBOARD_CONTROLLER,
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
)
from planner.field import Field
from planner.scenario import ResolvedScenario
from sitl_mocks.uav import MockUav, MockUavConfig

__all__ = ["Companion", "COMPANION_COMPID"]

#: MAV_COMP_ID_ONBOARD_COMPUTER
COMPANION_COMPID = 191
_MAV_STATE_ACTIVE = 4
_HEARTBEAT_S = 1.0
_DROPPED = (MSG_HEARTBEAT, MSG_GLOBAL_POSITION_INT)


def _msgid(frame: bytes) -> int:
    if frame[0] == 0xFD:
        return frame[7] | (frame[8] << 8) | (frame[9] << 16)
    return frame[5]


class Companion(MockUav):
    """The mock UAV's detections without the UAV's own state (see the module docstring).

    ``cfg.compid`` is the companion's component id (give :data:`COMPANION_COMPID`, 191, or a
    camera's 100); ``cfg.sysid`` the UAV's system id (the autopilot's: 1 for ArduPilot's
    default, N+1 for PX4 instance N).
    """

    def __init__(self, field: Field, scenario: ResolvedScenario, cfg: MockUavConfig) -> None:
        super().__init__(field, scenario, cfg)
        self._next_hb = 0.0

    def frames_due(self, wall_s: float) -> list[bytes]:
        """The detections due at ``wall_s`` (the mock UAV's schedule) and the companion's own
        HEARTBEAT; never a GLOBAL_POSITION_INT."""
        out = [f for f in super().frames_due(wall_s) if _msgid(f) not in _DROPPED]
        if wall_s >= self._next_hb:
            out.insert(0, self.enc.heartbeat(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
                                             0, 0, _MAV_STATE_ACTIVE))
            self._next_hb += _HEARTBEAT_S
        return out
