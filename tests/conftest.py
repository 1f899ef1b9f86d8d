"""Shared fixtures. Process helpers for the loopback tests live in tests/procs.py."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def fieldgw_cmd() -> list[str]:
    """The command that runs the CLI in a subprocess (the installed entry point's module)."""
    return [sys.executable, "-m", "gateway"]
