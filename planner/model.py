"""Plain, frozen value types of the planner: parameters, obstacles, mud, the field."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from planner.errors import InputError

__all__ = ["Params", "Obstacle", "MudPatch", "Interest", "Box", "PARAM_KEYS", "MODES"]

#: planner modes: route following (default), the greedy completing rule, the paper's rule
MODES = ("complete", "greedy", "paper")


@dataclass(frozen=True)
class Params:
    """Planner parameters (defaults are the paper's, Section 4).

    Attributes
    ----------
    alpha : float
        Obstacle weight scale of Eq. 1 and 2 (m).
    beta : float
        Mud weight scale of Eq. 3 (m).
    v0_mps : float
        Obstacle speed scale of Eq. 1 and 2.
    lam : float
        Turn penalty lambda of Eq. 4 (m per turn of ``turn_deg`` or more).
    d0_m : float
        Decay length of the look-ahead penalty, Eq. 2.
    n_lookahead : int
        N of Eq. 2: edges ahead of a moving obstacle that are penalised.
    turn_deg : float
        Turns of at least this angle cost ``lam``.
    obstacle_snap_m : float
        An obstacle further than this from every edge is on no edge (it weighs nothing).
    min_obstacle_speed_mps : float
        Below this speed an obstacle has no direction (no look-ahead).
    safety_horizon_s : float
        Safety: the edges an obstacle will reach within this many seconds (at its speed,
        along its predicted path) are blocked too, beyond the N look-ahead edges. 0 (the
        default, as in ``fieldgw simulate``) keeps the look-ahead alone; the gateway sets it
        from the UGVs' speed, since a UGV needs time to enter a node and leave it again.
    ugv_speed_mps : float
        Safety: the UGVs' speed, for timing the horizon per edge (0: every edge the
        obstacle reaches within ``safety_horizon_s`` is blocked).
    clearance_m : float
        Safety: nodes closer than this to an obstacle's predicted path are not entered.
    mode : str
        ``"complete"`` (default: follow the route plan, :mod:`planner.routes`; the greedy
        rule where there is none), ``"greedy"`` (the nearest-goal rule that completes
        coverage without routes) or ``"paper"`` (Algorithm 1 as written).
    tol_rel : float
        Relative tolerance of "H strictly falls" and of ties.
    """

    alpha: float = 5.0
    beta: float = 1.0
    v0_mps: float = 1.0
    lam: float = 0.1
    d0_m: float = 1.0
    n_lookahead: int = 3
    turn_deg: float = 90.0
    obstacle_snap_m: float = 2.0
    min_obstacle_speed_mps: float = 0.05
    clearance_m: float = 1.0
    safety_horizon_s: float = 0.0
    ugv_speed_mps: float = 0.0
    mode: str = "complete"
    tol_rel: float = 1e-9

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "mode":
                if v not in MODES:
                    raise InputError("planner parameters", "mode",
                                     f"must be 'complete', 'greedy' or 'paper', not {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise InputError("planner parameters", f.name, f"must be a finite number, not {v!r}")
            if v < 0:
                raise InputError("planner parameters", f.name, f"must be >= 0, not {v!r}")
        if self.v0_mps <= 0 or self.d0_m <= 0:
            raise InputError("planner parameters", "v0_mps/d0_m", "must be > 0")
        if not float(self.n_lookahead).is_integer():
            raise InputError("planner parameters", "n_lookahead", "must be a whole number")

    @classmethod
    def from_mapping(cls, values: dict[str, Any], source: str = "config") -> Params:
        """Build parameters from a TOML table; unknown keys are an :class:`InputError`."""
        aliases = {"lambda": "lam", "v0": "v0_mps", "d0": "d0_m", "N": "n_lookahead"}
        known = {f.name for f in fields(cls)}
        kw: dict[str, Any] = {}
        for k, v in values.items():
            name = aliases.get(k, k)
            if name not in known:
                raise InputError(source, f"key planner.{k}", f"unknown planner parameter "
                                 f"(known: {', '.join(sorted(known))})")
            kw[name] = v
        try:
            return cls(**kw)
        except InputError as e:
            raise InputError(source, f"key planner.{e.where}", e.problem) from None

    @property
    def completes(self) -> bool:
        """Whether the mode completes coverage (``complete`` or ``greedy``)."""
        return self.mode != "paper"

    def with_mode(self, mode: str) -> Params:
        """A copy with another planner mode."""
        return replace(self, mode=mode)


PARAM_KEYS = tuple(f.name for f in fields(Params))


@dataclass(frozen=True)
class Obstacle:
    """A moving (or standing) obstacle seen by the UAV, in the field's ENU frame."""

    track_id: int
    x_m: float
    y_m: float
    vx_mps: float = 0.0
    vy_mps: float = 0.0

    @property
    def speed_mps(self) -> float:
        return float(np.hypot(self.vx_mps, self.vy_mps))


@dataclass(frozen=True)
class MudPatch:
    """A muddy patch: a polygon (ENU metres, open ring) and its severity T of Eq. 3."""

    patch_id: int
    polygon_m: tuple[tuple[float, float], ...]
    severity: float


@dataclass(frozen=True)
class Interest:
    """Where phi is non-zero: a polygon, or a disc (``radius_m`` > 0 around one point)."""

    polygon_m: tuple[tuple[float, float], ...]
    weight: float
    radius_m: float = 0.0


@dataclass(frozen=True)
class Box:
    """A plant-row bounding box: 4 corners in ENU metres, in ring order."""

    row_id: int
    corners_m: tuple[tuple[float, float], ...] = field(default_factory=tuple)
