"""Restart a mission from its recording: visited nodes and last known positions."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from adapters.errors import RecordingError
from adapters.mcap_read import open_recording
from adapters.topics import TOPIC_PLANNER_STEP, ZENOH_IN_PREFIX
from planner.errors import InputError

__all__ = ["resume_state", "planner_steps"]


def planner_steps(path: Path) -> tuple[list[tuple[int, dict[str, Any]]], Any]:
    """The recorded ``/planner/step`` messages (log time, decoded JSON) and the recording."""
    try:
        rec = open_recording(path)
    except RecordingError as e:
        raise InputError(str(path), "", str(e)) from None
    out = []
    for _topic, t_ns, data in rec.messages([TOPIC_PLANNER_STEP]):
        try:
            out.append((t_ns, json.loads(data)))
        except ValueError:
            continue
    return out, rec


def resume_state(path: Path, ugvs: list[str]) -> dict[str, Any]:
    """Visited nodes and last known positions.

    Visited: every node a UGV reported reaching, and every node a step saw visited except
    the nodes UGVs were then driving to (a step counts a UGV's target as visited so that no
    one else heads there; a UGV killed or sent back on its way never reached it). The steps
    carry what an earlier run of a resumed mission covered.
    """
    steps, rec = planner_steps(path)
    visited: set[int] = set()
    positions: dict[str, int] = {}
    last_t = None
    for t_ns, st in steps:
        inp = st["inputs"]
        heading_for = {int(c[1]) for c in inp.get("crossing", []) if c}
        visited.update(int(v) for v in inp["visited"] if int(v) not in heading_for)
        for k, (pos, act) in enumerate(zip(inp["positions"], inp["active"], strict=False)):
            if act and k < len(ugvs):
                positions[ugvs[k]] = pos
        last_t = t_ns
    topics = [c.topic for c in rec.channels() if c.topic.startswith(ZENOH_IN_PREFIX)
              and c.topic.endswith("/state")]
    for topic, _t, data in rec.messages(topics) if topics else []:
        try:
            node = json.loads(data).get("node")
        except (ValueError, AttributeError):
            continue
        if isinstance(node, int):
            visited.add(node)
            ugv = str(topic).split("/")[-2]
            if ugv in ugvs:
                positions[ugv] = node
    return {"path": str(path), "visited": sorted(visited), "positions": positions,
            "last_t_ns": last_t, "end": rec.end_state.describe()}
