"""The fleet's planning state and the result of one planning step (plain frozen types)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order

from planner.errors import PlanningError

if TYPE_CHECKING:
    from planner.field import Field

__all__ = ["FleetState", "Decision", "StepResult", "Reason", "out_of_reach", "unreachable",
           "reachable"]


class Reason:
    """Why a UGV got the move it got (strings, for logs and the recording)."""

    DESCENT = "descent"     # the move lowers H (Algorithm 1)
    GOAL = "goal"           # greedy rule: following the turn-aware path to its goal
    ROUTE = "route"         # complete mode: driving to the next node of its route
    EVADE = "evade"         # standing on an obstacle's predicted path: moving off it
    YIELD = "yield"         # making way: for a UGV in an obstacle's path, or (route done)
                            # for a UGV blocked on its route (planner.safety.make_way)
    HOLD = "hold"           # no move lowers H (paper mode) / nothing left to do / route done
    BLOCKED = "blocked"     # a move was wanted but none is safe
    IDLE = "idle"           # not planned this step (in transit, or inactive)


@dataclass(frozen=True)
class FleetState:
    """What the planner needs to know about the UGVs.

    Attributes
    ----------
    positions : tuple of int
        The node each UGV is at (for a UGV in transit: the node it is heading for).
    visited : ndarray of bool (V,)
        Nodes visited so far (start nodes count as visited).
    active : tuple of bool
        UGVs present in the fleet; inactive ones own no cell and block no node.
    goals : tuple of (int or None)
        Complete mode: the goal each UGV has committed to.
    crossing : tuple of (tuple[int, int] or None)
        Edges UGVs are driving on now (from, to); no one is sent head-on along them.
    rows_done : frozenset of int
        Row coverage: the boxes one of whose long sides has been driven end to end.
    refused : tuple of frozenset of int
        Per UGV, the nodes it refused to drive to (a move it cannot make: docs/planner.md,
        "Refused nodes"): it is never sent onto one of them, no path of its goes through
        one, and no route of the plan gives it one. Empty (the default): none.
    given_up : frozenset of int
        Nodes the mission gave up after they were blocked too long (``gateway.
        blocked_timeout_s``; ``give_up_steps`` of :func:`planner.simulate.simulate`): route
        following no longer waits beside one for a moving machine to pass
        (:func:`planner.routes.staging`), it drives on to the rest of its route and tries
        the node again later, as for a node a parked machine blocks. Empty (the default).
    """

    positions: tuple[int, ...]
    visited: np.ndarray
    active: tuple[bool, ...] = ()
    goals: tuple[int | None, ...] = ()
    crossing: tuple[tuple[int, int] | None, ...] = ()
    rows_done: frozenset[int] = frozenset()
    refused: tuple[frozenset[int], ...] = ()
    given_up: frozenset[int] = frozenset()

    def __post_init__(self) -> None:
        n = len(self.positions)
        if not self.refused:
            object.__setattr__(self, "refused", (frozenset(),) * n)
        elif len(self.refused) != n:
            raise PlanningError("positions and refused differ in length")
        if not self.active:
            object.__setattr__(self, "active", (True,) * n)
        if not self.goals:
            object.__setattr__(self, "goals", (None,) * n)
        if not self.crossing:
            object.__setattr__(self, "crossing", (None,) * n)
        if not (len(self.active) == len(self.goals) == len(self.crossing) == n):
            raise PlanningError("positions, active, goals and crossing differ in length")

    @classmethod
    def start(cls, positions: tuple[int, ...] | list[int], n_nodes: int) -> FleetState:
        """A fleet at its start nodes (which count as visited)."""
        pos = tuple(int(p) for p in positions)
        if len(set(pos)) != len(pos):
            raise PlanningError(f"two UGVs start on one node: {pos}")
        visited = np.zeros(n_nodes, dtype=bool)
        visited[list(pos)] = True
        return cls(pos, visited)

    def after(self, result: StepResult) -> FleetState:
        """The state after the moves of ``result`` are done (all UGVs arrived)."""
        pos = tuple(m if m is not None else p for p, m in zip(self.positions, result.moves,
                                                              strict=True))
        visited = self.visited.copy()
        for m in result.moves:
            if m is not None:
                visited[m] = True
        goals = tuple(None if g is not None and visited[g] else g for g in result.goals)
        return replace(self, positions=pos, visited=visited, goals=goals,
                       crossing=(None,) * len(pos),
                       rows_done=self.rows_done | frozenset(result.swaths))


def reachable(f: Field, start: int, refused: frozenset[int]) -> np.ndarray:
    """The nodes a UGV at ``start`` can drive to without entering a node it refused."""
    keep = ~np.isin(f.dst, np.fromiter(refused, dtype=np.int64, count=len(refused)))
    m = sp.csr_matrix((np.ones(int(keep.sum())), (f.src[keep], f.dst[keep])),
                      shape=(f.n_nodes, f.n_nodes))
    return np.asarray(breadth_first_order(m, int(start), directed=True,
                                          return_predecessors=False))


def unreachable(f: Field, starts: Sequence[int], refused: Sequence[frozenset[int]]
                ) -> frozenset[int]:
    """The nodes none of the UGVs at ``starts`` will be sent to: each refused it, or can
    get there only through a node it refused (docs/planner.md, "Refused nodes"). Empty when
    one of them refused nothing (it reaches every node, as far as refusals go)."""
    if not starts or not all(refused):
        return frozenset()
    out = np.ones(f.n_nodes, dtype=bool)
    for s, r in zip(starts, refused, strict=True):
        gone = np.ones(f.n_nodes, dtype=bool)
        gone[reachable(f, s, r)] = False
        out &= gone
        if not out.any():
            return frozenset()
    return frozenset(int(v) for v in np.flatnonzero(out))


def out_of_reach(f: Field, state: FleetState) -> frozenset[int]:
    """:func:`unreachable` for the active UGVs of ``state``: no route is for these nodes."""
    act = [k for k in range(len(state.positions)) if state.active[k]]
    return unreachable(f, [state.positions[k] for k in act], [state.refused[k] for k in act])


@dataclass(frozen=True)
class Decision:
    """One UGV's decision in a step."""

    ugv: int
    move: int | None
    reason: str
    score: float = float("nan")


@dataclass(frozen=True)
class StepResult:
    """The outcome of one planning step.

    Attributes
    ----------
    moves : tuple of (int or None)
        The next node of each UGV (None: stay / not planned).
    decisions : tuple of Decision
    goals : tuple of (int or None)
        Goals after the step (complete mode).
    H : float
        Coverage cost at the start of the step (Eq. 7), positions before the moves.
    H_after : float
        Coverage cost with every move done.
    owner : ndarray of int (V,)
        The Voronoi-like partition after the moves (-1: no active UGV reaches the node).
    blocked : dict of int to str
        Nodes (work still to do) that no safe path reaches this step, and why:
        ``"machinery"`` (a machine is on or next to the node, or will be within the
        look-ahead) or ``"no safe path"`` (every way there is closed). Row coverage: ends
        of swaths, kept while their box is not done (visited or not).
    needs_routes : bool
        Mode ``complete``: a new route plan is wanted (none yet, a UGV left or joined, work
        that no route covers, or a UGV far from its plan); the old plan or the greedy
        rule serves until it is ready.
    swaths : tuple of int
        Boxes whose long side one of this step's moves drives (row coverage).
    """

    moves: tuple[int | None, ...]
    decisions: tuple[Decision, ...]
    goals: tuple[int | None, ...]
    H: float
    H_after: float
    owner: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, dtype=np.int64))
    blocked: dict[int, str] = field(default_factory=dict)
    needs_routes: bool = False
    swaths: tuple[int, ...] = ()

    def same_decisions(self, other: StepResult, rel: float = 1e-7) -> bool:
        """True if both steps move the same UGVs to the same nodes for the same reasons."""
        return (self.moves == other.moves and self.goals == other.goals
                and [d.reason for d in self.decisions] == [d.reason for d in other.decisions]
                and bool(np.isclose(self.H, other.H, rtol=rel, atol=1e-9))
                and np.array_equal(self.owner, other.owner))
