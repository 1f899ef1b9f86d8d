"""Where the tests find the SITL autopilot builds (ArduPilot, PX4).

``$FIELDGW_SITL_DIR`` is the folder that holds ``ardupilot-sitl/``, ``px4-sitl/`` and
``px4-sitl-rover/`` (or one of those folders itself); without it, ``../shared/`` beside the
repository. A test that needs a build it does not find skips and names the path it looked at.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

__all__ = ["sitl_dir", "SITL_HINT", "port_free", "px4_ports"]

ROOT = Path(__file__).resolve().parent.parent
SITL_HINT = "set FIELDGW_SITL_DIR to the folder holding ardupilot-sitl/, px4-sitl/, px4-sitl-rover/"


def sitl_dir(sub: str) -> Path:
    """The folder of one SITL build (``sub``: ``ardupilot-sitl``, ``px4-sitl``, ...)."""
    env = os.environ.get("FIELDGW_SITL_DIR")
    base = Path(env) if env else ROOT.parent / "shared"
    return base / sub if (base / sub).is_dir() or not env else base


def port_free(port: int, kind: int = socket.SOCK_DGRAM) -> bool:
    """Whether ``port`` on 127.0.0.1 can be bound now (a SITL instance's ports are fixed by
    its instance number: the tests pick a number whose ports are all free)."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def px4_ports(n: int) -> list[int]:
    """The UDP ports PX4 instance N binds (GCS, onboard, payload, gimbal, custom links)."""
    return [18570 + n, 14580 + n, 14540 + n, 14280 + n, 14030 + n, 13030 + n, 13280 + n,
            19450 + n, 19410 + n]
