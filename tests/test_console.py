"""The operator's console: what it shows, and that a broken terminal never stops a mission."""

from __future__ import annotations

import io
import os
import re
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.console import Console

from gateway.runtime.console import ConsoleView, one_line, rejections, render


def status(**over: Any) -> dict[str, Any]:
    """A ``Gateway.status()`` dict as the runner builds it (``progress`` = Mission.summary())."""
    s: dict[str, Any] = {
        "t_ns": 1_700_000_000_000_000_000,
        "links": {"uav": "up", "ugvs": {"ugv1": True, "ugv2": True, "rover-3": False}},
        "counters": {"datagrams": 1200, "zenoh_in": 310, "zenoh_out": 95, "steps": 17,
                     "waypoints": 51, "mavlink_rejected_accepted": 1190,
                     "mavlink_rejected_bad_crc": 4, "mavlink_rejected_wrong_sysid": 0,
                     "zenoh_rejected_rx_state": 300, "zenoh_rejected_rej_bad_json": 2},
        "progress": {
            "step": 17, "H": 473.4412, "covered_fraction": 0.390625, "visited": 25,
            "to_visit": 64,
            "ugvs": {"ugv1": {"present": True, "node": 12, "target": 13, "reason": "descent",
                              "distance_m": 40.25},
                     "ugv2": {"present": True, "node": 31, "target": 31, "reason": "hold",
                              "distance_m": 12.0},
                     "rover-3": {"present": False, "node": 56, "target": None,
                                 "reason": "absent", "distance_m": 0.0}},
            "obstacles": 2, "uav_link_up": True, "held_by_link": []}}
    s.update(over)
    return s


def text_of(renderable: Any, width: int = 120) -> str:
    c = Console(record=True, width=width, file=io.StringIO(), color_system=None)
    c.print(renderable)
    return c.export_text()


def row_of(text: str, name: str) -> list[str]:
    line = next(ln for ln in text.splitlines() if ln.split("│")[0].strip() == name)
    return [c.strip() for c in line.split("│")]


def test_render_shows_ugvs_nodes_targets_coverage_and_link() -> None:
    text = text_of(render(status()))
    assert "covered 39% (25/64 nodes)" in text
    assert "UAV link up" in text
    assert "H 473.44" in text and "step 17" in text
    assert "obstacles 2" in text
    assert row_of(text, "ugv1") == ["ugv1", "yes", "12", "13", "descent", "40.2"]
    assert row_of(text, "ugv2")[:4] == ["ugv2", "yes", "31", "31"]
    assert row_of(text, "rover-3")[:5] == ["rover-3", "no", "56", "-", "absent"]
    assert "mavlink bad_crc 4" in text and "zenoh bad_json 2" in text
    assert "cell" not in text            # no cell sizes in this status: no column


def test_render_lost_link_held_ugvs_and_cells() -> None:
    s = status()
    s["links"]["uav"] = "lost"
    s["progress"]["uav_link_up"] = False
    s["progress"]["held_by_link"] = ["ugv1"]
    s["progress"]["cells"] = {"ugv1": 20, "ugv2": 30, "rover-3": 0}
    text = text_of(render(s))
    assert "UAV link lost" in text
    assert "held (UAV link lost): ugv1" in text
    assert "cell nodes" in text
    assert row_of(text, "ugv2")[-1] == "30"
    assert row_of(text, "rover-3")[-1] == "0"


def test_render_falls_back_on_progress_link_and_links_ugvs() -> None:
    s = {"progress": {"uav_link_up": False, "covered_fraction": 1.0},
         "links": {"ugvs": {"solo": True}}}
    text = text_of(render(s))
    assert "UAV link lost" in text and "covered 100%" in text
    assert row_of(text, "solo")[:2] == ["solo", "yes"]


def test_one_line() -> None:
    line = one_line(status())
    assert line == ("step 17 | H 473.44 | covered 39% | UAV up | obstacles 2 | "
                    "ugv1 @12->13 ugv2 @31 !rover-3 @56 | rejected 6")
    assert "\n" not in line
    assert one_line({}) == "step - | H - | covered - | UAV - | obstacles -"


def test_rejections_skip_accepted_and_receive_counts() -> None:
    assert rejections(status()["counters"]) == {"mavlink bad_crc": 4, "zenoh bad_json": 2}
    assert rejections({"mavlink_rejected_x": "3", "zenoh_rejected_rej_y": float("nan")}) == {}


def test_view_draws_on_its_console_and_leaves_the_last_status() -> None:
    out = io.StringIO()
    con = Console(file=out, force_terminal=True, width=120, color_system=None)
    view = ConsoleView(enabled=True, console=con, refresh_per_second=float("inf"))
    view.start()
    assert view.running
    view.update(status())
    s = status()
    s["progress"]["covered_fraction"] = 0.75
    view.update(s)
    view.stop()
    view.stop()                          # twice is fine
    assert not view.running
    drawn = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.getvalue())
    assert "covered 39%" in drawn and "covered 75%" in drawn and "rover-3" in drawn
    assert view.errors == 0


def test_view_throttles_redraws() -> None:
    out = io.StringIO()
    con = Console(file=out, force_terminal=True, width=120, color_system=None)
    view = ConsoleView(enabled=True, console=con, refresh_per_second=0.5)
    view.start()
    for i in range(50):
        s = status()
        s["progress"]["step"] = 1000 + i
        view.update(s)
    mid = out.getvalue()
    view.stop()                          # the last status is drawn at stop
    assert "step 1001" not in mid
    assert "step 1049" in out.getvalue()


def test_view_disabled_when_stderr_is_not_a_terminal() -> None:
    view = ConsoleView()                 # pytest captures stderr: not a TTY
    assert not view.enabled
    view.start()
    view.update(status())
    view.stop()
    assert not view.running


class _BrokenFile(io.StringIO):
    def __init__(self, fail_after: int) -> None:
        super().__init__()
        self.left = fail_after

    def write(self, s: str) -> int:
        self.left -= 1
        if self.left < 0:
            raise BrokenPipeError("terminal gone")
        return super().write(s)

    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("fail_after", [0, 1, 3])
def test_broken_terminal_never_raises(fail_after: int, caplog: pytest.LogCaptureFixture) -> None:
    fd1 = os.fstat(1)
    con = Console(file=_BrokenFile(fail_after), force_terminal=True, width=100)
    view = ConsoleView(enabled=True, console=con, refresh_per_second=float("inf"))
    view.start()
    for _ in range(5):
        view.update(status())
    view.stop()
    assert view.errors >= 1 and not view.enabled and not view.running
    # rich's own broken-pipe answer points fd 1 at /dev/null (and exits): not here
    assert (os.fstat(1).st_ino, os.fstat(1).st_dev) == (fd1.st_ino, fd1.st_dev)
    assert "console view off" in caplog.text


def test_log_handler_prints_through_the_console() -> None:
    import logging

    out = io.StringIO()
    con = Console(file=out, width=120, color_system=None)
    view = ConsoleView(enabled=True, console=con)
    h = view.log_handler()
    lg = logging.getLogger("fieldgw.test_console")
    lg.addHandler(h)
    lg.propagate = False
    try:
        lg.warning("machinery %d seen", 7)
    finally:
        lg.removeHandler(h)
    assert "machinery 7 seen" in out.getvalue()


_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                     lambda kids: st.lists(kids, max_size=4)
                     | st.dictionaries(st.text(max_size=8), kids, max_size=4), max_leaves=20)
_keys = st.sampled_from(["t_ns", "links", "counters", "progress", "ugvs", "uav", "step", "H",
                         "covered_fraction", "node", "target", "present", "cells"])


@settings(max_examples=150, deadline=None)
@given(st.dictionaries(_keys, _json | st.dictionaries(_keys, _json, max_size=5), max_size=5))
def test_render_and_one_line_accept_any_status(s: dict[str, Any]) -> None:
    text_of(render(s), width=80)
    line = one_line(s)
    assert isinstance(line, str) and "\n" not in line.replace("\n", "")


def test_render_shows_refused_moves_and_nodes_no_ugv_will_cover() -> None:
    s = status()
    s["progress"]["ugvs"]["ugv1"]["refused"] = {"1": "a 90° turn needs 1.50 m", "8": "..."}
    s["progress"]["refusals"] = 2
    s["progress"]["refused_by_all"] = {"27": "ugv1 cannot get there ...; ugv2 refused it"}
    text = text_of(render(s))
    assert "refused moves: ugv1 to node 1, 8" in text
    assert "not covered (refused): 27" in text
    assert "refused" not in text_of(render(status()))
