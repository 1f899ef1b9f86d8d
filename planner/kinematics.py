"""Which turns a vehicle can make inside the lanes, and which nodes it can therefore reach.

A UGV that cannot turn on the spot (an Ackermann rover: a minimum turning radius R) turns by
θ at a node on an arc that leaves the old line by R(1 - cos θ) and overshoots the new one by
R sin θ (R for θ over 90°). Both must stay inside the lane, ``lane_half_width_m`` each side
of the lattice line (the plants are beyond): a 90° turn needs R <= the half-width, a U-turn
2R. :func:`turn_room_m` is that room; the rover bridge refuses a waypoint whose turn needs
more (docs/rover-bridge.md, "Vehicle kinematics"), and :func:`reachable` tells the gateway up
front which nodes such a UGV can reach at all from where it stands and how it faces, so that
none it cannot reach is planned for it (docs/zenoh.md, "Refused moves").

Pure: numbers and the field graph in, a mask out.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from planner.field import Field

__all__ = ["turn_deg", "turn_room_m", "turn_fits", "reachable"]


def turn_deg(heading_in_deg: float, heading_out_deg: float) -> float:
    """The turn from one heading to another, 0-180° either way (degrees clockwise from north).

    >>> turn_deg(350.0, 20.0), turn_deg(0.0, 270.0)
    (30.0, 90.0)
    """
    return abs((heading_out_deg - heading_in_deg + 180.0) % 360.0 - 180.0)


def turn_room_m(turn_radius_m: float, turn_deg: float) -> float:
    """The room beside the lattice line a turn by ``turn_deg`` needs (m).

    >>> turn_room_m(0.0, 90.0)
    0.0
    >>> round(turn_room_m(0.5, 90.0), 3)
    0.5
    >>> round(turn_room_m(0.5, 180.0), 3)
    1.0
    """
    if turn_radius_m <= 0:
        return 0.0
    t = math.radians(min(abs(turn_deg), 180.0))
    if abs(turn_deg) > 90.0:
        return turn_radius_m * max(1.0 - math.cos(t), 1.0)
    return turn_radius_m * max(1.0 - math.cos(t), math.sin(t))


def turn_fits(turn_radius_m: float, lane_half_width_m: float, heading_in_deg: float,
              heading_out_deg: float) -> bool:
    """Can a vehicle of minimum turning radius ``turn_radius_m`` (0: on the spot) turn from
    ``heading_in_deg`` to ``heading_out_deg`` (degrees, either convention) inside the lane?"""
    return turn_room_m(turn_radius_m, turn_deg(heading_in_deg, heading_out_deg)) \
        <= lane_half_width_m + 1e-9


def reachable(f: Field, start: int, heading_deg: float | None, turn_radius_m: float,
              lane_half_width_m: float) -> np.ndarray:
    """The nodes a vehicle standing on ``start`` can reach, one lattice edge after another,
    making only the turns that fit in the lane (:func:`turn_fits`).

    Parameters
    ----------
    f : Field
        The field graph (edges both ways along the lattice).
    start : int
        The node the vehicle stands on.
    heading_deg : float or None
        Where it faces: degrees clockwise from north (the UGV state's ``heading_deg``); None
        when unknown (any first leg then counts as possible).
    turn_radius_m : float
        Its minimum turning radius; 0 (it turns on the spot) reaches every connected node.
    lane_half_width_m : float
        Room each side of a lattice line.

    Returns
    -------
    numpy.ndarray
        ``(V,)`` bool, True at the nodes it can reach (``start`` included).
    """
    V = f.n_nodes
    out = np.zeros(V, dtype=bool)
    if not 0 <= start < V:
        return out
    out[start] = True
    ptr, dst, xy = f.out_ptr, f.dst, f.xy_m
    if turn_radius_m <= 0:
        seen = {start}
        todo = deque([start])
        while todo:
            u = todo.popleft()
            for e in range(ptr[u], ptr[u + 1]):
                w = int(dst[e])
                if w not in seen:
                    seen.add(w)
                    todo.append(w)
        out[list(seen)] = True
        return out
    # states: (node, edge it arrived by); the first leg from the start's own heading
    bearing = np.degrees(np.arctan2(xy[dst, 0] - xy[f.src, 0], xy[dst, 1] - xy[f.src, 1]))
    visited_edges: set[int] = set()
    todo_e: deque[int] = deque()
    for e in range(ptr[start], ptr[start + 1]):
        if heading_deg is None or turn_fits(turn_radius_m, lane_half_width_m, heading_deg,
                                            float(bearing[e])):
            visited_edges.add(e)
            todo_e.append(e)
    while todo_e:
        e = todo_e.popleft()
        w = int(dst[e])
        out[w] = True
        for e2 in range(ptr[w], ptr[w + 1]):
            if e2 not in visited_edges and turn_fits(turn_radius_m, lane_half_width_m,
                                                     float(bearing[e]), float(bearing[e2])):
                visited_edges.add(e2)
                todo_e.append(e2)
    return out
