"""Where the tests find the SITL autopilot builds (ArduPilot, PX4).

``$FIELDGW_SITL_DIR`` is the folder that holds ``ardupilot-sitl/``, ``px4-sitl/`` and
``px4-sitl-rover/`` (or one of those folders itself); without it, ``../shared/`` beside the
repository. A test that needs a build it does not find skips and names the path it looked at.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["sitl_dir", "SITL_HINT"]

ROOT = Path(__file__).resolve().parent.parent
SITL_HINT = "set FIELDGW_SITL_DIR to the folder holding ardupilot-sitl/, px4-sitl/, px4-sitl-rover/"


def sitl_dir(sub: str) -> Path:
    """The folder of one SITL build (``sub``: ``ardupilot-sitl``, ``px4-sitl``, ...)."""
    env = os.environ.get("FIELDGW_SITL_DIR")
    base = Path(env) if env else ROOT.parent / "shared"
    return base / sub if (base / sub).is_dir() or not env else base
