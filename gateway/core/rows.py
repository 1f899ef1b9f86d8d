"""Coverage "rows": which boxes are blocked, for how long, and which are given up.

The planner reports, at every step, the nodes no safe path reaches with their cause
(``StepResult.blocked``; in rows coverage the corners of boxes not done). A box not done is
*blocked* at a step while one of its corners is in that report: the route's swath of it (one
long side, the ends the route takes) cannot be reached; the re-plan that a blocked item asks
for takes the other long side or gives the box to another UGV when one can reach it. A box
is *given up* once it has been blocked for ``gateway.blocked_timeout_s`` in all, counted over
every spell (a machine that comes and goes cannot keep it open), the same rule as for nodes
in node coverage (docs/planner.md, "Blocked nodes"). A given-up box stays work: a UGV that
reaches it later still drives it. The mission ends "covered except blocked rows" (exit 1,
the boxes and their causes in the ``RESULT``'s ``blocked_rows``) once every box left is given
up.

Pure bookkeeping: no clock (times are passed in), no I/O.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping

import numpy as np

from planner.field import Field

__all__ = ["BoxBlocking"]


class BoxBlocking:
    """Blocked spells and give-ups of the boxes of one field (see module docstring).

    Parameters
    ----------
    f : Field
        The field whose boxes (``f.boxes``, by index) are counted.
    """

    def __init__(self, f: Field) -> None:
        from planner.swaths import long_sides

        sides = long_sides(f)
        self.corners: list[frozenset[int]] = [frozenset(int(v) for v in np.ravel(s))
                                              for s in sides]
        self._boxes_of: dict[int, list[int]] = {}
        for b, cs in enumerate(self.corners):
            for v in cs:
                self._boxes_of.setdefault(v, []).append(b)
        self.since_ns: dict[int, int] = {}       # box -> start of its current blocked spell
        self.total_ns: dict[int, int] = {}       # box -> earlier spells, summed
        self.cause: dict[int, str] = {}          # box -> the cause last reported
        self.given_up: dict[int, str] = {}       # box -> cause, blocked past the timeout

    def note(self, blocked: Mapping[int, str], rows_done: Collection[int],
             now_ns: int) -> list[str]:
        """A step's blocked report: spells start and end. Returns lines for the log
        (``box 3 blocked: machinery``, ``box 3 reachable again``)."""
        now: dict[int, str] = {}
        for v, c in blocked.items():
            for b in self._boxes_of.get(int(v), ()):
                if b in rows_done:
                    continue
                # "machinery" wins: the operator should know a machine is the reason
                if now.get(b) != "machinery":
                    now[b] = c
        out = []
        for b, c in sorted(now.items()):
            self.cause[b] = c
            if b not in self.since_ns:
                self.since_ns[b] = now_ns
                out.append(f"box {b} blocked: {c}")
        for b in [b for b in self.since_ns if b not in now]:
            self.total_ns[b] = self.total_ns.get(b, 0) + now_ns - self.since_ns.pop(b)
            if b not in rows_done:
                out.append(f"box {b} reachable again")
        return out

    def blocked_ns(self, b: int, now_ns: int) -> int:
        """How long box ``b`` has been blocked in all, up to ``now_ns``."""
        t = self.total_ns.get(b, 0)
        if b in self.since_ns:
            t += now_ns - self.since_ns[b]
        return t

    def give_up(self, left: Collection[int], now_ns: int, timeout_ns: int) -> list[int]:
        """The boxes of ``left`` (not done) blocked for ``timeout_ns`` in all and not given up
        before: given up now (with their cause), in order."""
        new = []
        for b in sorted(left):
            if b not in self.given_up and (b in self.since_ns or b in self.total_ns) and \
                    self.blocked_ns(b, now_ns) >= timeout_ns:
                self.given_up[b] = self.cause.get(b, "blocked")
                new.append(b)
        return new
