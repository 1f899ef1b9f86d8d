"""Shared fixtures and the suite's run modes. Process helpers for the loopback tests live in
tests/procs.py.

Run modes (docs/testing.md):

- ``python -m pytest -q`` — the default suite: every test except those marked ``soak``, in
  parallel (pytest-xdist), hypothesis derandomised (the same examples on every machine, no
  example database) and at a third of each property test's examples: green here means
  green everywhere.
- ``python -m pytest -q -m soak`` — the long soaks: the same behaviours at full size (fifty
  random fields, the whole hostile flood, the long random rewrites), run by ``.ci/run``.
- ``python -m pytest -q --hypothesis-profile=random`` — hypothesis with fresh random seeds
  and every example each test asks for (``.ci/run`` runs it on the property tests; a
  failure prints the seed).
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

#: The share of each property test's ``max_examples`` the default suite runs (the first ones
#: of its fixed sequence, at least 10); the random profile and the soaks run them all.
DEFAULT_EXAMPLES_SHARE = 0.34


#: The files whose tests take longest, longest first (worker seconds of each file's tests in
#: the default suite on the 2-core machine; an xdist_group's file runs on one worker, so it
#: goes first). xdist hands the tests out in collection order: a 50 s mission collected last
#: kept one worker busy for 40 s after the other three had finished (docs/testing.md).
_LONG_FILES = (
    "test_ortho_detect", "test_sitl_ardurover", "test_sitl_uav", "test_wheel",
    "test_faults", "test_gateway_e2e", "test_supervision", "test_zenoh_gateway_alive",
    "test_survey_e2e", "test_rows_gateway", "test_ros2_bridge", "test_ros2_hosted",
    "test_zenoh_impostor", "test_multi_field", "test_complete_random", "test_refusals_e2e",
    "test_hostile_mavlink_e2e", "test_rover_bridge", "test_golden", "test_mavlink_udp",
    "test_fast_paths", "test_tour_split", "test_ugv_link", "test_routes",
)


def _longest_first(items: list[pytest.Item]) -> None:
    """Reorder ``items`` so the long files' tests come first (stable within a file)."""
    rank = {name: i for i, name in enumerate(_LONG_FILES)}
    items.sort(key=lambda it: rank.get(it.path.stem, len(rank)))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The default suite runs a third of each property test's examples (derandomised: the
    same ones everywhere); ``--hypothesis-profile=random`` and ``-m soak`` run all of them."""
    _longest_first(items)
    if config.getoption("hypothesis_profile", None) == "random":
        return
    for item in items:
        fn = getattr(item, "obj", None)
        st = getattr(fn, "_hypothesis_internal_use_settings", None)
        if st is None or item.get_closest_marker("soak") is not None:
            continue
        n = max(10, int(st.max_examples * DEFAULT_EXAMPLES_SHARE))
        if n < st.max_examples:
            fn._hypothesis_internal_use_settings = settings(st, max_examples=n)  # type: ignore[union-attr]


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: two workers per core (at most 8). Most of the suite's time is end-to-end
    missions, whose processes wait on the network and the clock about half of the time: on a
    2-core machine four of them at once keep both cores busy where two left them half idle
    (docs/testing.md, "Duration")."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(8, 2 * (n or 1)))


@pytest.fixture
def fieldgw_cmd() -> list[str]:
    """The command that runs the CLI in a subprocess (the installed entry point's module)."""
    return [sys.executable, "-m", "gateway"]
