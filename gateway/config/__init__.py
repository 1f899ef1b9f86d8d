"""The mission config (TOML): one schema for parsing, defaults, errors and ``--print-config``.

- :mod:`gateway.config.schema`: the sections as frozen msgspec Structs, with every key's type,
  default, bounds and unit; :func:`~gateway.config.schema.key_reference` for the docs;
- :mod:`gateway.config.read`: :func:`load_config` / :func:`parse_config` (checked, one error
  line naming file, key and problem), :class:`MissionConfig`, :func:`render_config`;
- :mod:`gateway.config.checks`: hosts, ports, endpoints, serial devices and the ``[zenoh]``
  table as zenoh reads it, without opening anything;
- :mod:`gateway.config.toml_out`: the TOML text of plain values.

Every key, its default, unit and bounds, for users: ``docs/config.md``.
"""

from __future__ import annotations

from gateway.config.read import (
    MissionConfig,
    load_config,
    params_from_recording,
    parse_config,
    render_config,
)
from gateway.config.schema import (
    DEFAULTS,
    MAX_CONFIG_BYTES,
    SECTIONS,
    SUBSECTIONS,
    ConfigFile,
    GatewaySection,
    MavlinkSection,
    MissionSection,
    PlannerSection,
    RecordSection,
    Ros2Section,
    ZenohSection,
    ZenohTls,
    ZenohUsrpwd,
    key_reference,
)

__all__ = ["MissionConfig", "load_config", "parse_config", "render_config", "DEFAULTS",
           "ConfigFile", "MissionSection", "PlannerSection", "GatewaySection", "MavlinkSection",
           "ZenohSection", "ZenohTls", "ZenohUsrpwd", "RecordSection", "Ros2Section", "SECTIONS",
           "SUBSECTIONS", "params_from_recording", "MAX_CONFIG_BYTES", "key_reference"]
