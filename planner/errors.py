"""The planner's error tree.

::

    PlannerError
     +-- InputError          a user-supplied file or value is wrong (exit code 2)
     |    +-- FieldError     a field file (GeoJSON) is wrong
     |    +-- ScenarioError  a scenario file (TOML) is wrong
     +-- PlanningError       the planner was misused (a bug in the caller)

Every ``InputError`` renders as one line that names the file, the location in it
(feature index or key) and the problem.
"""

from __future__ import annotations

import re

__all__ = ["PlannerError", "InputError", "one_line", "FieldError", "ScenarioError", "PlanningError"]


class PlannerError(Exception):
    """Root of all planner errors."""


class InputError(PlannerError):
    """A user-supplied input is invalid.

    Parameters
    ----------
    source : str
        The file (or "<built-in>", "--grid") the input came from.
    where : str
        Location in the input: ``"feature 3"``, ``"key obstacles[0].speed_mps"``.
    problem : str
        What is wrong, in words a field operator understands.
    """

    def __init__(self, source: str, where: str, problem: str) -> None:
        self.source = source
        self.where = where
        self.problem = problem
        loc = f"{source}: {where}: " if where else f"{source}: "
        super().__init__(one_line(loc + problem))


_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def one_line(text: str) -> str:
    """``text`` with every control character escaped (``\\n``, ``\\x1f``), so that a key or
    value taken from a hostile file cannot break the message over several lines."""
    return _CONTROL.sub(lambda m: repr(m.group())[1:-1], text)


class FieldError(InputError):
    """A field file is not a usable field."""


class ScenarioError(InputError):
    """A scenario file has unknown keys or impossible values."""


class PlanningError(PlannerError):
    """The planner was called with inconsistent arguments (a programming error)."""
