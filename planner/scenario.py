"""Scenarios: moving machinery, mud and hotspots, described relative to any field.

A scenario is a TOML file (the built-in ones live in ``planner/scenarios/``). The same file
drives ``fieldgw simulate`` (time advances ``step_s`` per planner step) and the mock UAV
(real time). Positions are given relative to the field, so one file works on any field:

.. code-block:: toml

    name = "regular"
    step_s = 1.0                      # simulated seconds per planner step
    [[obstacles]]
    id = 101                          # track id (ICAO address on the wire)
    speed_mps = 3.0
    row = 4                           # drive along node row 4 (0 = top; -1 = bottom) ...
    direction = "east"                # ... from its west end
    # column = 2 / direction = "south" drives along a node column instead,
    # points_m = [[x, y], ...] (field metres) or points_frac = [[fx, fy], ...] (0..1 of the
    # field's extent) give any route
    start_frac = 0.0                  # where on the route it starts (0..1 of its length)
    end = "bounce"                    # bounce | stop | loop | leave
    detect_step = 0                   # first step (simulate) at which the UAV sees it
    [[mud]]
    center_frac = [0.3, 0.6]
    radius_m = 3.0
    severity = 2.0
    [[hotspots]]
    center_frac = [0.5, 0.5]
    radius_m = 5.0
    weight = 1.0
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from planner.errors import ScenarioError
from planner.field import Field
from planner.model import Interest, MudPatch, Obstacle

__all__ = ["Scenario", "ObstacleSpec", "MudSpec", "HotspotSpec", "ObstacleRoute",
           "ResolvedScenario", "load_scenario", "parse_scenario", "builtin_scenarios",
           "resolve"]

_ENDS = ("bounce", "stop", "loop", "leave")
_DIRS = {"east": (1, 0), "west": (-1, 0), "north": (0, 1), "south": (0, -1)}


@dataclass(frozen=True)
class ObstacleSpec:
    track_id: int
    speed_mps: float
    row: int | None = None
    column: int | None = None
    direction: str = "east"
    points_m: tuple[tuple[float, float], ...] = ()
    points_frac: tuple[tuple[float, float], ...] = ()
    start_frac: float = 0.0
    end: str = "bounce"
    detect_step: int = 0
    emitter_type: int = 18


@dataclass(frozen=True)
class MudSpec:
    severity: float
    radius_m: float = 0.0
    center_frac: tuple[float, float] | None = None
    center_m: tuple[float, float] | None = None
    polygon_m: tuple[tuple[float, float], ...] = ()
    detect_step: int = 0


@dataclass(frozen=True)
class HotspotSpec:
    weight: float
    radius_m: float
    center_frac: tuple[float, float] | None = None
    center_m: tuple[float, float] | None = None


@dataclass(frozen=True)
class Scenario:
    """A scenario as written in its file (field-independent)."""

    name: str
    description: str = ""
    step_s: float = 1.0
    obstacles: tuple[ObstacleSpec, ...] = ()
    mud: tuple[MudSpec, ...] = ()
    hotspots: tuple[HotspotSpec, ...] = ()
    source: str = "<built-in>"


@dataclass(frozen=True)
class ObstacleRoute:
    """One obstacle's route on a concrete field: a polyline driven at constant speed."""

    track_id: int
    points_m: np.ndarray          # (K, 2)
    speed_mps: float
    start_frac: float
    end: str
    detect_s: float
    emitter_type: int = 18

    @property
    def length_m(self) -> float:
        return float(np.sum(np.hypot(*np.diff(self.points_m, axis=0).T)))

    def state_at(self, t_s: float) -> Obstacle | None:
        """Position and velocity at time ``t_s``; None once it has left (``end="leave"``)."""
        L = self.length_m
        if L <= 0 or self.speed_mps <= 0:
            p = self.points_m[0]
            return Obstacle(self.track_id, float(p[0]), float(p[1]), 0.0, 0.0)
        s = self.start_frac * L + self.speed_mps * max(t_s, 0.0)
        sign = 1.0
        if self.end == "bounce":
            s = s % (2 * L)
            if s > L:
                s, sign = 2 * L - s, -1.0
        elif self.end == "loop":
            s = s % L
        elif s >= L:
            if self.end == "leave":
                return None
            s, sign = L, 0.0
        seg = np.hypot(*np.diff(self.points_m, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        if sign < 0 and s == cum[i] and i > 0:
            i -= 1          # moving backwards: at a vertex, take the segment behind it
        a, b = self.points_m[i], self.points_m[i + 1]
        u = (b - a) / seg[i] if seg[i] > 0 else np.zeros(2)
        p = a + u * (s - cum[i])
        v = u * self.speed_mps * sign
        return Obstacle(self.track_id, float(p[0]), float(p[1]), float(v[0]), float(v[1]))

    def detected_state(self, t_s: float) -> Obstacle | None:
        """As :meth:`state_at`, but None before the UAV detects it."""
        return self.state_at(t_s) if t_s + 1e-9 >= self.detect_s else None


@dataclass(frozen=True)
class ResolvedScenario:
    """A scenario placed on a concrete field."""

    scenario: Scenario
    routes: tuple[ObstacleRoute, ...]
    mud: tuple[MudPatch, ...]
    mud_detect_s: tuple[float, ...]
    hotspots: tuple[Interest, ...]

    def obstacles_at(self, t_s: float) -> list[Obstacle]:
        """The obstacles the UAV reports at time ``t_s``."""
        out = []
        for r in self.routes:
            o = r.detected_state(t_s)
            if o is not None:
                out.append(o)
        return out

    def true_obstacles_at(self, t_s: float) -> list[Obstacle]:
        """Where the obstacles really are at ``t_s`` (detected or not)."""
        return [o for r in self.routes if (o := r.state_at(t_s)) is not None]

    def mud_at(self, t_s: float) -> list[MudPatch]:
        return [m for m, d in zip(self.mud, self.mud_detect_s, strict=True) if t_s + 1e-9 >= d]


# --------------------------------------------------------------------------------------------


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with the planner."""
    files = resources.files("planner") / "scenarios"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a scenario TOML file.

    Raises
    ------
    ScenarioError
        One line naming the file, the key and the problem.
    """
    s = str(name_or_path)
    if s in builtin_scenarios():
        res = resources.files("planner") / "scenarios" / f"{s}.toml"
        return parse_scenario(res.read_text(encoding="utf-8"), f"<built-in {s}>")
    p = Path(s)
    if not p.exists():
        raise ScenarioError(s, "", "no such scenario file, and not a built-in scenario "
                            f"({', '.join(builtin_scenarios())})")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(s, "", f"cannot read: {e}") from None
    return parse_scenario(text, s)


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


class _Table:
    def __init__(self, d: dict[str, Any], where: str, src: str) -> None:
        self.d, self.where, self.src = d, where, src
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"key {self.where}{k}"

    def get(self, k: str, default: Any = None) -> Any:
        self.used.add(k)
        return self.d.get(k, default)

    def number(self, k: str, default: float | None = None, lo: float = -math.inf,
               hi: float = math.inf, strict_lo: bool = False) -> float:
        v = self.get(k, default)
        if v is None:
            raise ScenarioError(self.src, self.key(k), "is required")
        if not _num(v):
            raise ScenarioError(self.src, self.key(k), f"must be a finite number, not {v!r}")
        if v < lo or v > hi or (strict_lo and v <= lo):
            rng = f"{'>' if strict_lo else '>='} {lo}" + (f" and <= {hi}" if hi < math.inf else "")
            raise ScenarioError(self.src, self.key(k), f"must be {rng}, not {v!r}")
        return float(v)

    def integer(self, k: str, default: int | None = None, lo: int | None = None) -> int | None:
        v = self.get(k, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioError(self.src, self.key(k), f"must be a whole number, not {v!r}")
        if lo is not None and v < lo:
            raise ScenarioError(self.src, self.key(k), f"must be >= {lo}, not {v!r}")
        return v

    def pair(self, k: str) -> tuple[float, float] | None:
        v = self.get(k)
        if v is None:
            return None
        if not (isinstance(v, list) and len(v) == 2 and all(map(_num, v))):
            raise ScenarioError(self.src, self.key(k), f"must be [x, y] numbers, not {v!r}")
        return (float(v[0]), float(v[1]))

    def points(self, k: str) -> tuple[tuple[float, float], ...]:
        v = self.get(k)
        if v is None:
            return ()
        if not isinstance(v, list) or len(v) < 2 or not all(
                isinstance(p, list) and len(p) == 2 and all(map(_num, p)) for p in v):
            raise ScenarioError(self.src, self.key(k), "must be a list of at least two [x, y] "
                                "number pairs")
        return tuple((float(p[0]), float(p[1])) for p in v)

    def done(self) -> None:
        extra = sorted(set(self.d) - self.used)
        if extra:
            raise ScenarioError(self.src, self.key(extra[0]), "unknown key (known: "
                                f"{', '.join(sorted(self.used))})")


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    """Parse and validate scenario TOML text (see the module docstring for the format)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, "", f"not valid TOML: {e}") from None
    top = _Table(doc, "", source)
    name = top.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise ScenarioError(source, "key name", "must be a string")
    desc = top.get("description", "")
    if not isinstance(desc, str):
        raise ScenarioError(source, "key description", "must be a string")
    step_s = top.number("step_s", 1.0, lo=0.0, hi=3600, strict_lo=True)
    obstacles = []
    for i, t in enumerate(_tables(top, "obstacles", source)):
        o = _Table(t, f"obstacles[{i}].", source)
        row, col = o.integer("row"), o.integer("column")
        pts_m, pts_f = o.points("points_m"), o.points("points_frac")
        given = sum(x is not None and x != () for x in (row, col, pts_m or None, pts_f or None))
        if given != 1:
            raise ScenarioError(source, f"key obstacles[{i}]", "give exactly one route: row, "
                                "column, points_m or points_frac")
        direction = o.get("direction", "east" if row is not None else "south")
        if direction not in _DIRS:
            raise ScenarioError(source, o.key("direction"), f"must be one of "
                                f"{', '.join(_DIRS)}, not {direction!r}")
        if row is not None and direction not in ("east", "west"):
            raise ScenarioError(source, o.key("direction"), "a row route goes east or west")
        if col is not None and direction not in ("north", "south"):
            raise ScenarioError(source, o.key("direction"), "a column route goes north or south")
        end = o.get("end", "bounce")
        if end not in _ENDS:
            raise ScenarioError(source, o.key("end"), f"must be one of {', '.join(_ENDS)}, "
                                f"not {end!r}")
        emitter = o.integer("emitter_type", 18)
        if emitter not in (18, 19):
            raise ScenarioError(source, o.key("emitter_type"), "must be 18 (surface vehicle) or "
                                "19 (point obstacle)")
        tid = o.integer("id", 100 + i, lo=1)
        obstacles.append(ObstacleSpec(
            track_id=int(tid or 100 + i),
            speed_mps=o.number("speed_mps", 3.0, lo=0.0, hi=15.0),
            row=row, column=col, direction=str(direction), points_m=pts_m, points_frac=pts_f,
            start_frac=o.number("start_frac", 0.0, lo=0.0, hi=1.0), end=str(end),
            detect_step=int(o.integer("detect_step", 0, lo=0) or 0), emitter_type=int(emitter or 18)))
        o.done()
    if len({o.track_id for o in obstacles}) != len(obstacles):
        raise ScenarioError(source, "key obstacles", "two obstacles share one id")
    mud = []
    for i, t in enumerate(_tables(top, "mud", source)):
        m = _Table(t, f"mud[{i}].", source)
        sev = m.number("severity", None, lo=0.0, hi=50.0)
        cf, cm, poly = m.pair("center_frac"), m.pair("center_m"), m.points("polygon_m")
        if sum(x is not None and x != () for x in (cf, cm, poly or None)) != 1:
            raise ScenarioError(source, f"key mud[{i}]", "give exactly one of center_frac, "
                                "center_m or polygon_m")
        if poly and len(poly) < 3:
            raise ScenarioError(source, m.key("polygon_m"), "a polygon needs at least 3 vertices")
        radius = m.number("radius_m", 0.0 if poly else None, lo=0.0, hi=10_000,
                          strict_lo=not poly)
        mud.append(MudSpec(sev, radius, cf, cm, poly,
                           int(m.integer("detect_step", 0, lo=0) or 0)))
        m.done()
    hot = []
    for i, t in enumerate(_tables(top, "hotspots", source)):
        h = _Table(t, f"hotspots[{i}].", source)
        cf, cm = h.pair("center_frac"), h.pair("center_m")
        if (cf is None) == (cm is None):
            raise ScenarioError(source, f"key hotspots[{i}]", "give exactly one of center_frac "
                                "or center_m")
        hot.append(HotspotSpec(h.number("weight", 1.0, lo=0.0, strict_lo=True),
                               h.number("radius_m", None, lo=0.0, hi=10_000, strict_lo=True),
                               cf, cm))
        h.done()
    top.done()
    return Scenario(name, desc, step_s, tuple(obstacles), tuple(mud), tuple(hot), source)


def _tables(top: _Table, k: str, source: str) -> list[dict[str, Any]]:
    v = top.get(k, [])
    if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
        raise ScenarioError(source, f"key {k}", "must be an array of tables ([[" + k + "]])")
    return v


# --------------------------------------------------------------------------------------------


def _node_rows(f: Field) -> list[np.ndarray]:
    """Nodes grouped into rows (in id order, ids are row by row from the top)."""
    ys = f.xy_m[:, 1]
    rows: list[list[int]] = [[0]]
    for v in range(1, f.n_nodes):
        if abs(ys[v] - ys[rows[-1][0]]) > 0.3:
            rows.append([])
        rows[-1].append(v)
    return [np.array(r) for r in rows]


def _node_columns(f: Field) -> list[np.ndarray]:
    xs = f.xy_m[:, 0]
    order = np.argsort(xs, kind="stable")
    cols: list[list[int]] = [[int(order[0])]]
    for v in order[1:]:
        if abs(xs[v] - xs[cols[-1][0]]) > 0.3:
            cols.append([])
        cols[-1].append(int(v))
    return [np.array(sorted(c, key=lambda n: -f.xy_m[n, 1])) for c in cols]


def resolve(sc: Scenario, f: Field) -> ResolvedScenario:
    """Place a scenario on a field.

    Raises
    ------
    ScenarioError
        If a row or column index does not exist on this field.
    """
    lo = f.xy_m.min(axis=0)
    hi = f.xy_m.max(axis=0)
    ext = hi - lo

    def frac(p: tuple[float, float]) -> tuple[float, float]:
        return (float(lo[0] + p[0] * ext[0]), float(lo[1] + p[1] * ext[1]))

    routes = []
    for i, o in enumerate(sc.obstacles):
        if o.row is not None:
            rows = _node_rows(f)
            if not -len(rows) <= o.row < len(rows):
                raise ScenarioError(sc.source, f"key obstacles[{i}].row", f"this field has node "
                                    f"rows 0..{len(rows) - 1}, not {o.row}")
            r = rows[o.row]
            pts = f.xy_m[r[np.argsort(f.xy_m[r, 0])]]
            pts = np.array([pts[0], pts[-1]]) if _collinear(pts) else pts
            if o.direction == "west":
                pts = pts[::-1]
        elif o.column is not None:
            cols = _node_columns(f)
            if not -len(cols) <= o.column < len(cols):
                raise ScenarioError(sc.source, f"key obstacles[{i}].column", f"this field has node"
                                    f" columns 0..{len(cols) - 1}, not {o.column}")
            c = cols[o.column]
            pts = f.xy_m[c]
            pts = np.array([pts[0], pts[-1]]) if _collinear(pts) else pts
            if o.direction == "north":
                pts = pts[::-1]
        elif o.points_m:
            pts = np.array(o.points_m, dtype=float)
        else:
            pts = np.array([frac(p) for p in o.points_frac], dtype=float)
        routes.append(ObstacleRoute(o.track_id, np.asarray(pts, dtype=float), o.speed_mps,
                                    o.start_frac, o.end, o.detect_step * sc.step_s,
                                    o.emitter_type))
    mud = []
    mud_t = []
    for i, m in enumerate(sc.mud):
        if m.polygon_m:
            poly = m.polygon_m
        else:
            cen = m.center_m if m.center_m is not None else frac(m.center_frac or (0.5, 0.5))
            poly = tuple((cen[0] + m.radius_m * math.cos(a), cen[1] + m.radius_m * math.sin(a))
                         for a in np.linspace(0, 2 * math.pi, 8, endpoint=False))
        mud.append(MudPatch(i + 1, tuple(poly), m.severity))
        mud_t.append(m.detect_step * sc.step_s)
    hots = []
    for h in sc.hotspots:
        hc = h.center_m if h.center_m is not None else frac(h.center_frac or (0.5, 0.5))
        hots.append(Interest((hc,), h.weight, h.radius_m))
    return ResolvedScenario(sc, tuple(routes), tuple(mud), tuple(mud_t), tuple(hots))


def _collinear(pts: np.ndarray) -> bool:
    if len(pts) <= 2:
        return True
    d = pts[-1] - pts[0]
    n = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-12)
    return bool(np.all(np.abs((pts - pts[0]) @ n) < 1e-6))
