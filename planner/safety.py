"""Who must make way: the planning order when a UGV stands in an obstacle's path.

A UGV on a danger node moves off it when it can (EVADE). If every escape (a neighbour
reached by an unblocked edge, not itself in danger) is held by another UGV, those UGVs
make way first (YIELD): they are planned before everyone else in the step and move to their
best safe neighbour even if H does not fall, so the escape is free when the UGV in danger
is planned.
"""

from __future__ import annotations

from collections.abc import Sequence

from planner.field import Field
from planner.weights import EdgeWeights

__all__ = ["yielders", "plan_order"]


def yielders(f: Field, w: EdgeWeights, positions: Sequence[int], active: Sequence[bool],
             plan: Sequence[int]) -> list[int]:
    """UGVs (in index order) that hold the only escape nodes of a planned UGV in danger."""
    todo = set(plan)
    holder = {int(positions[k]): k for k in range(len(positions)) if active[k]}
    out: set[int] = set()
    for k in sorted(todo):
        if not active[k]:
            continue
        here = int(positions[k])
        if not w.danger[here]:
            continue
        lo, hi = int(f.out_ptr[here]), int(f.out_ptr[here + 1])
        escapes = [int(f.dst[e]) for e in range(lo, hi)
                   if not w.blocked[e] and not w.danger[int(f.dst[e])]]
        if any(u not in holder for u in escapes):
            continue
        for u in escapes:
            j = holder[u]
            if j in todo and j != k:
                out.add(j)
    return sorted(out)


def plan_order(f: Field, w: EdgeWeights, positions: Sequence[int], active: Sequence[bool],
               plan: Sequence[int]) -> tuple[list[int], set[int]]:
    """The order in which UGVs are planned this step, and the set that must yield.

    Index order (Algorithm 1), except that UGVs that must make way come first.
    """
    y = yielders(f, w, positions, active, plan)
    rest = [k for k in range(len(positions)) if k not in y]
    return y + rest, set(y)
