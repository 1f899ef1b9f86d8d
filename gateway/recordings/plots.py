"""Paper-style figures: paths and cells on the field, H per step, positions over time.

:func:`plot_mission` and :func:`plot_time` draw planned paths (node indices per step, as
``simulate`` produces them); :func:`plot_tracks` and :func:`plot_tracks_time` draw what the
UGVs reported (metres and times, as a recording holds them; see ``fieldgw plot``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon  # noqa: E402

from planner.field import Field  # noqa: E402

__all__ = ["plot_mission", "plot_time", "plot_tracks", "plot_tracks_time", "Track"]

_COLORS = plt.get_cmap("tab10").colors  # type: ignore[attr-defined]


def _field_axes(ax: Any, f: Field) -> None:
    for b in f.boxes:
        ax.add_patch(MplPolygon(np.array(b.corners_m), closed=True, facecolor="#cfe8c4",
                                edgecolor="#6a9f58", lw=0.8))
    for m in f.mud:
        ax.add_patch(MplPolygon(np.array(m.polygon_m), closed=True, facecolor="#8b5a2b",
                                alpha=0.35, edgecolor="none"))
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")


def plot_mission(f: Field, positions: Sequence[Sequence[int]], H: Sequence[float],
                 cells: Sequence[int], out: str | Path, title: str = "",
                 mud: Sequence[Any] = (), obstacles: Sequence[Sequence[Sequence[float]]] = ()
                 ) -> Path:
    """Field with each UGV's path and (first) cell, and H per step, side by side."""
    fig, (ax, axh) = plt.subplots(1, 2, figsize=(13, 5.2),
                                  gridspec_kw={"width_ratios": [2.2, 1]})
    f2 = f.with_mud(list(f.mud) + list(mud)) if mud else f
    _field_axes(ax, f2)
    P = np.array(positions)
    cells_a = np.array(cells) if len(cells) else np.full(f.n_nodes, -1)
    for k in range(P.shape[1] if P.size else 0):
        col = _COLORS[k % 10]
        mine = cells_a == k
        ax.scatter(f.xy_m[mine, 0], f.xy_m[mine, 1], s=18, color=col, alpha=0.35, lw=0)
        xy = f.xy_m[P[:, k]]
        ax.plot(xy[:, 0], xy[:, 1], "-", color=col, lw=2, label=f"UGV {k + 1}")
        ax.plot(*xy[0], "o", color=col, ms=8, mec="k")
        ax.plot(*xy[-1], "s", color=col, ms=7, mec="k")
    for track in _tracks(obstacles).values():
        t = np.array(track)
        ax.plot(t[:, 0], t[:, 1], ":", color="red", lw=1.5)
    if obstacles:
        ax.plot([], [], ":", color="red", label="machinery")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "UGV paths and cells")
    axh.plot(np.arange(len(H)), H, "-", color="k")
    axh.set_xlabel("step")
    axh.set_ylabel("coverage cost H")
    axh.set_title("H per step")
    axh.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _tracks(obstacles: Sequence[Sequence[Sequence[float]]]) -> dict[int, list[tuple[float, float, int]]]:
    tracks: dict[int, list[tuple[float, float, int]]] = {}
    for step, obs in enumerate(obstacles):
        for tid, x, y in obs:
            tracks.setdefault(int(tid), []).append((float(x), float(y), step))
    return tracks


def plot_time(f: Field, positions: Sequence[Sequence[int]],
              obstacles: Sequence[Sequence[Sequence[float]]], out: str | Path,
              title: str = "") -> Path:
    """UGV and obstacle positions over time (x, y, step), as the paper's 3-D figures."""
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(111, projection="3d")
    P = np.array(positions)
    steps = np.arange(P.shape[0])
    for k in range(P.shape[1] if P.size else 0):
        xy = f.xy_m[P[:, k]]
        ax.plot(xy[:, 0], xy[:, 1], steps, "-", color=_COLORS[k % 10], lw=2, label=f"UGV {k + 1}")
    for tid, track in _tracks(obstacles).items():
        t = np.array(track)
        ax.plot(t[:, 0], t[:, 1], t[:, 2], "--", color="red", lw=1.5, label=f"machine {tid}")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("step")
    ax.set_title(title or "UGVs and obstacles over time")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


Track = tuple[np.ndarray, np.ndarray]
"""One UGV's reported path: times (s, shape (n,)) and ENU positions (m, shape (n, 2))."""


def _time_tracks(obstacles: Sequence[tuple[float, Sequence[Sequence[float]]]]
                 ) -> dict[int, list[tuple[float, float, float]]]:
    tracks: dict[int, list[tuple[float, float, float]]] = {}
    for t_s, obs in obstacles:
        for tid, x, y in obs:
            tracks.setdefault(int(tid), []).append((float(x), float(y), float(t_s)))
    return tracks


def plot_tracks(f: Field, tracks: Mapping[str, Track], H: Sequence[float], out: str | Path,
                title: str = "",
                obstacles: Sequence[tuple[float, Sequence[Sequence[float]]]] = ()) -> Path:
    """Field with each UGV's reported path (start: circle at its first report; end: square),
    machinery tracks, and H per step, side by side.

    Parameters
    ----------
    f : Field
    tracks : mapping of UGV id to (times s, positions m)
        Only UGVs that reported: one that never joined is not drawn.
    H : sequence of float
        Coverage cost per planner step.
    out : path
    title : str
    obstacles : sequence of (time s, [(track id, x m, y m), ...])
    """
    fig, (ax, axh) = plt.subplots(1, 2, figsize=(13, 5.2),
                                  gridspec_kw={"width_ratios": [2.2, 1]})
    _field_axes(ax, f)
    for k, (ugv, (_t, xy)) in enumerate(sorted(tracks.items())):
        if len(xy) == 0:
            continue
        col = _COLORS[k % 10]
        ax.plot(xy[:, 0], xy[:, 1], "-", color=col, lw=2, label=ugv)
        ax.plot(*xy[0], "o", color=col, ms=8, mec="k")
        ax.plot(*xy[-1], "s", color=col, ms=7, mec="k")
    machines = _time_tracks(obstacles)
    for track in machines.values():
        t = np.array(track)
        ax.plot(t[:, 0], t[:, 1], ":", color="red", lw=1.5)
    if machines:
        ax.plot([], [], ":", color="red", label="machinery")
    if tracks or machines:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "UGV paths (as reported)")
    axh.plot(np.arange(len(H)), H, "-", color="k")
    axh.set_xlabel("step")
    axh.set_ylabel("coverage cost H")
    axh.set_title("H per step")
    axh.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_tracks_time(f: Field, tracks: Mapping[str, Track],
                     obstacles: Sequence[tuple[float, Sequence[Sequence[float]]]],
                     out: str | Path, title: str = "") -> Path:
    """UGV (as reported) and obstacle positions over time (x, y, seconds), 3-D."""
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(111, projection="3d")
    for k, (ugv, (t, xy)) in enumerate(sorted(tracks.items())):
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], t, "-", color=_COLORS[k % 10], lw=2, label=ugv)
    machines = _time_tracks(obstacles)
    for tid, track in machines.items():
        a = np.array(track)
        ax.plot(a[:, 0], a[:, 1], a[:, 2], "--", color="red", lw=1.5, label=f"machine {tid}")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("time (s)")
    ax.set_title(title or "UGVs and obstacles over time")
    if tracks or machines:
        ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
