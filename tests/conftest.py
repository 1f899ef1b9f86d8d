"""Shared fixtures and the suite's run modes. Process helpers for the loopback tests live in
tests/procs.py.

Run modes (docs/testing.md):

- ``python -m pytest -q`` — the default suite: every test except those marked ``soak``, in
  parallel (pytest-xdist), hypothesis derandomised (the same examples on every machine, no
  example database): green here means green everywhere.
- ``python -m pytest -q -m soak`` — the long soaks: the same behaviours at full size (fifty
  random fields, the whole hostile flood, the long random rewrites), run by ``.ci/run``.
- ``python -m pytest -q --hypothesis-profile=random`` — hypothesis with fresh random seeds
  and more examples (``.ci/run`` runs it on the property tests; a failure prints the seed).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from hypothesis import settings

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("MPLBACKEND", "Agg")

# Derandomised by default: a seed taken from each test's source, no example database, so a
# clean clone runs exactly the examples every other machine runs. The "random" profile draws
# new examples on each run; a failure it finds is kept as an @example.
settings.register_profile("fieldgw", derandomize=True, database=None, print_blob=True)
settings.register_profile("random", derandomize=False, database=None, print_blob=True)
settings.load_profile("fieldgw")


@pytest.fixture
def fieldgw_cmd() -> list[str]:
    """The command that runs the CLI in a subprocess (the installed entry point's module)."""
    return [sys.executable, "-m", "gateway"]
