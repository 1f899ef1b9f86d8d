"""The operator's live one-screen summary of a running mission (rich, on stderr).

The gateway hands :meth:`ConsoleView.update` the dict of ``Gateway.status()``::

    {"t_ns": int,
     "links": {"uav": "up" | "lost", "ugvs": {name: present}},
     "counters": {"datagrams": .., "steps": .., "mavlink_rejected_<reason>": ..,
                  "zenoh_rejected_rej_<reason>": .., ...},
     "progress": Mission.summary()}   # step, H, covered_fraction, visited, to_visit, ugvs,
                                      # obstacles, uav_link_up, held_by_link

:func:`render` turns it into one rich renderable (a table of UGVs under a header of link,
coverage and counters), :func:`one_line` into one line for the logs. Both accept partial or
malformed dicts (missing keys show as ``-``): the screen is for a person, never a reason to
stop a mission, so :class:`ConsoleView` swallows every error of a broken terminal and turns
itself off after the first one.

Examples
--------
>>> one_line({"progress": {"step": 3, "H": 12.5, "covered_fraction": 0.25, "obstacles": 1,
...                        "ugvs": {"ugv1": {"present": True, "node": 4, "target": 5}}},
...           "links": {"uav": "up"}})
'step 3 | H 12.50 | covered 25% | UAV up | obstacles 1 | ugv1 @4->5'
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import time
from collections.abc import Mapping
from typing import Any

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.table import Table
from rich.text import Text

__all__ = ["ConsoleView", "render", "one_line", "rejections", "TerminalGone"]

log = logging.getLogger("fieldgw.console")

_DASH = "-"


class TerminalGone(OSError):
    """The terminal went away (broken pipe) while the view was drawing."""


def _terminal_gone() -> None:
    raise TerminalGone("broken pipe")


def _safe(console: Console) -> Console:
    """Make a broken pipe an exception the view catches. Rich's default answer to one
    (``Console.on_broken_pipe``) points file descriptor 1 at /dev/null and raises SystemExit:
    it would end the mission and silence its stdout."""
    console.on_broken_pipe = _terminal_gone  # type: ignore[method-assign]
    return console


def _map(d: Any, key: str) -> Mapping[str, Any]:
    v = d.get(key) if isinstance(d, Mapping) else None
    return v if isinstance(v, Mapping) else {}


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _node(v: Any) -> str:
    return _DASH if v is None or isinstance(v, bool) else str(v)


def _pct(v: Any) -> str:
    f = _num(v)
    return _DASH if f is None else f"{100 * f:.0f}%"


def _uav_link(status: Mapping[str, Any]) -> str:
    link = _map(status, "links").get("uav")
    if isinstance(link, str) and link:
        return link
    up = _map(status, "progress").get("uav_link_up")
    return _DASH if not isinstance(up, bool) else ("up" if up else "lost")


def _cell(name: str, ugv: Mapping[str, Any], progress: Mapping[str, Any]) -> Any:
    """The UGV's cell size in nodes, when the status carries it (``cell``, ``cell_size`` or
    ``cells`` per UGV, or a ``cells`` dict in the progress)."""
    for k in ("cell_size", "cell", "cells"):
        if k in ugv and _num(ugv[k]) is not None:
            return ugv[k]
    cells = _map(progress, "cells")
    return cells.get(name)


def rejections(counters: Mapping[str, Any]) -> dict[str, int]:
    """The non-zero rejection counters of a status, by short name.

    ``mavlink_rejected_<reason>`` becomes ``mavlink <reason>`` (its ``accepted`` count is not a
    rejection) and ``zenoh_rejected_rej_<reason>`` becomes ``zenoh <reason>`` (the other
    ``zenoh_rejected_*`` keys are the link's receive counts).
    """
    out: dict[str, int] = {}
    if not isinstance(counters, Mapping):
        return out
    for k, v in counters.items():
        n = _num(v)
        if not isinstance(k, str) or n is None or n <= 0:
            continue
        if k.startswith("mavlink_rejected_"):
            reason = k[len("mavlink_rejected_"):]
            if reason != "accepted":
                out[f"mavlink {reason}"] = int(n)
        elif k.startswith("zenoh_rejected_rej_"):
            out[f"zenoh {k[len('zenoh_rejected_rej_'):]}"] = int(n)
    return out


def render(status: Mapping[str, Any]) -> RenderableType:
    """One screen of a ``Gateway.status()`` dict: header lines and a table of UGVs.

    Parameters
    ----------
    status : mapping
        ``t_ns``, ``links``, ``counters``, ``progress`` (see the module docstring); missing or
        malformed parts show as ``-``.

    Returns
    -------
    rich renderable
    """
    status = status if isinstance(status, Mapping) else {}
    prog = _map(status, "progress")
    counters = _map(status, "counters")
    link = _uav_link(status)
    h = _num(prog.get("H"))
    head = Text()
    head.append("fieldgw ", style="bold")
    head.append(f"step {_node(prog.get('step'))}  ")
    head.append(f"H {_DASH if h is None else f'{h:.2f}'}  ")
    vis, todo = prog.get("visited"), prog.get("to_visit")
    cov = _pct(prog.get("covered_fraction"))
    head.append(f"covered {cov}" + (f" ({vis}/{todo} nodes)" if _num(vis) is not None
                                   and _num(todo) is not None else "") + "  ")
    head.append("UAV link ")
    head.append(link, style="green" if link == "up" else "bold red")
    head.append(f"  obstacles {_node(prog.get('obstacles'))}")
    held = prog.get("held_by_link")
    lines: list[RenderableType] = [head]
    if isinstance(held, list) and held:
        lines.append(Text(f"held (UAV link lost): {', '.join(map(str, held))}", style="yellow"))
    blocked = prog.get("blocked")
    if isinstance(blocked, Mapping) and blocked:
        shown = list(blocked.items())[:8]
        more = f" (+{len(blocked) - len(shown)} more)" if len(blocked) > len(shown) else ""
        lines.append(Text("blocked nodes: " + ", ".join(f"{k} ({v})" for k, v in shown)
                          + more, style="yellow"))
    ugv_map = prog.get("ugvs")
    refused = {str(u): sorted(d["refused"], key=str) for u, d in ugv_map.items()
               if isinstance(d, Mapping) and isinstance(d.get("refused"), Mapping)
               and d["refused"]} if isinstance(ugv_map, Mapping) else {}
    if refused:
        lines.append(Text("refused moves: " + "; ".join(
            f"{u} to node {', '.join(map(str, ns[:8]))}" for u, ns in refused.items()),
            style="yellow"))
    nobody = prog.get("refused_by_all")
    if isinstance(nobody, Mapping) and nobody:
        lines.append(Text("not covered (refused): " + ", ".join(map(str, list(nobody)[:8])),
                          style="bold yellow"))
    err = prog.get("recording_error")
    if isinstance(err, str) and err:
        lines.append(Text(f"RECORDING FAILED: {err}", style="bold red"))
    cnt = Text()
    for k in ("datagrams", "zenoh_in", "zenoh_out", "steps", "waypoints"):
        if k in counters:
            cnt.append(f"{k} {_node(counters[k])}  ")
    rej = rejections(counters)
    cnt.append("rejected ")
    if rej:
        cnt.append(", ".join(f"{k} {v}" for k, v in sorted(rej.items())), style="yellow")
    else:
        cnt.append("0")
    lines.append(cnt)

    ugvs = _map(prog, "ugvs")
    present_of = _map(_map(status, "links"), "ugvs")
    names = list(ugvs) + [n for n in present_of if n not in ugvs]
    cells = {name: _cell(str(name), _map(ugvs, name), prog) for name in names}
    show_cells = any(c is not None for c in cells.values())
    table = Table(expand=False, show_edge=False, pad_edge=False)
    for col, just in (("UGV", "left"), ("present", "left"), ("node", "right"),
                      ("target", "right"), ("reason", "left"), ("distance m", "right"),
                      ("cell nodes", "right")):
        if col != "cell nodes" or show_cells:
            table.add_column(col, justify=just)  # type: ignore[arg-type]
    for name in names:
        u = _map(ugvs, name)
        pres = u.get("present", present_of.get(name))
        dist = _num(u.get("distance_m"))
        row: list[RenderableType] = [
            str(name),
            Text("yes", style="green") if pres is True else
            Text("no", style="bold red") if pres is False else Text(_DASH),
            _node(u.get("node")), _node(u.get("target")),
            _DASH if u.get("reason") in (None, "") else str(u.get("reason")),
            _DASH if dist is None else f"{dist:.1f}"]
        if show_cells:
            row.append(_node(cells[name]))
        table.add_row(*row)
    lines.append(table)
    return Group(*lines)


def one_line(status: Mapping[str, Any]) -> str:
    """The status on one line, for the logs: step, H, covered share, UAV link, obstacles,
    each UGV's node and target (``!`` marks one not present), and the rejections if any."""
    status = status if isinstance(status, Mapping) else {}
    prog = _map(status, "progress")
    h = _num(prog.get("H"))
    parts = [f"step {_node(prog.get('step'))}", f"H {_DASH if h is None else f'{h:.2f}'}",
             f"covered {_pct(prog.get('covered_fraction'))}", f"UAV {_uav_link(status)}",
             f"obstacles {_node(prog.get('obstacles'))}"]
    ugvs = _map(prog, "ugvs")
    if ugvs:
        us = []
        for name, u in ugvs.items():
            u = u if isinstance(u, Mapping) else {}
            mark = "!" if u.get("present") is False else ""
            tgt = u.get("target")
            us.append(f"{mark}{name} @{_node(u.get('node'))}"
                      + (f"->{tgt}" if tgt is not None and tgt != u.get("node") else ""))
        parts.append(" ".join(us))
    rej = sum(rejections(_map(status, "counters")).values())
    if rej:
        parts.append(f"rejected {rej}")
    return " | ".join(parts)


class ConsoleView:
    """The live summary on stderr, redrawn at a low rate; never raises.

    Parameters
    ----------
    enabled : bool or None
        None: only when stderr is a terminal (so logs piped to a file stay plain).
    refresh_per_second : float
        At most this many redraws per second; an :meth:`update` sooner than that is shown at
        the next one (or at :meth:`stop`).
    console : rich.console.Console, optional
        Where to draw (default: a console on stderr). Tests pass a recording console. Its
        broken-pipe handling is replaced by an exception the view catches (rich's own exits
        the process).

    Notes
    -----
    Rich's ``Live`` keeps the screen at the bottom of the terminal; log lines printed through
    the same console (:meth:`log_handler`) scroll above it. Redraws happen in the caller's
    thread, in :meth:`update` (no refresh thread), so every terminal error is caught here: it
    disables the view with one log line and the mission goes on.
    """

    def __init__(self, enabled: bool | None = None, *, refresh_per_second: float = 2.0,
                 console: Console | None = None) -> None:
        if enabled is None:
            try:
                enabled = sys.stderr.isatty()
            except (AttributeError, ValueError, OSError):
                enabled = False
        self.enabled = bool(enabled)
        self._refresh = max(0.1, float(refresh_per_second))
        self._console = None if console is None else _safe(console)
        self._live: Live | None = None
        self._status: Mapping[str, Any] = {}
        self._last_draw = -math.inf
        self.errors = 0
        """Errors swallowed (the view turns itself off at the first)."""

    @property
    def running(self) -> bool:
        """The live display is on screen."""
        return self._live is not None

    def _fail(self, what: str, e: BaseException) -> None:
        self.errors += 1
        if self.errors == 1:
            log.warning("console view off: %s failed: %s", what, e)
        self.enabled = False
        live, self._live = self._live, None
        if live is not None:
            with contextlib.suppress(Exception):  # the terminal is already broken
                live.stop()

    def start(self) -> None:
        """Put the summary on screen (no-op when disabled or already started)."""
        if not self.enabled or self._live is not None:
            return
        try:
            console = self._console or _safe(Console(stderr=True))
            self._console = console
            self._live = Live(render(self._status), console=console, auto_refresh=False,
                              refresh_per_second=self._refresh, transient=False,
                              redirect_stdout=False, redirect_stderr=False)
            self._live.start(refresh=True)
            self._last_draw = time.monotonic()
        except Exception as e:  # noqa: BLE001 - a broken terminal must not stop the mission
            self._fail("start", e)

    def update(self, status: Mapping[str, Any]) -> None:
        """Show a new status (the dict of ``Gateway.status()``)."""
        self._status = status
        if self._live is None:
            return
        now = time.monotonic()
        if now - self._last_draw < 1.0 / self._refresh:
            return
        try:
            self._live.update(render(status), refresh=True)
            self._last_draw = now
        except Exception as e:  # noqa: BLE001
            self._fail("update", e)

    def stop(self) -> None:
        """Leave the last summary on screen and stop redrawing (safe to call twice)."""
        live, self._live = self._live, None
        if live is None:
            return
        try:
            live.update(render(self._status), refresh=True)
            live.stop()
        except Exception as e:  # noqa: BLE001
            self._fail("stop", e)

    @property
    def console(self) -> Console | None:
        """The rich console drawn on (None before :meth:`start` unless one was given)."""
        return self._console

    def log_handler(self, level: int = logging.INFO) -> logging.Handler:
        """A logging handler that prints through the view's console, so log lines scroll above
        the summary instead of tearing it (add it in place of a plain stderr handler)."""
        from rich.logging import RichHandler

        if self._console is None:
            self._console = _safe(Console(stderr=True))
        h = RichHandler(level=level, console=self._console, show_path=False,
                        rich_tracebacks=False, log_time_format="%H:%M:%S")
        h.setFormatter(logging.Formatter("%(name)s: %(message)s"))   # RichHandler shows level
        return h

    def __enter__(self) -> ConsoleView:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
