"""Build real recordings for the recordings tests: a short mission planned step by step by the
gateway's own planner code, written through :class:`adapters.mcap_record.Recorder` exactly as
the runner writes it (planner steps with inputs and decisions, UGV states on their Zenoh
channels, the field and config attachments, the mission metadata)."""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

import numpy as np

from adapters.mcap_record import Recorder
from adapters.topics import TOPIC_PLANNER_STEP, state_key
from gateway.recordings.contents import graph_hash
from planner.field import Field, grid_field

T0 = 1_760_000_000_000_000_000
FIELD_ID = "t"
UGVS = ["ugv1", "ugv2", "ugv3"]
CONFIG = '[mission]\nmode = "complete"\nfield_id = "t"\nugvs = ["ugv1", "ugv2", "ugv3"]\n'
STEP_NS = 200_000_000


def _core() -> tuple[Any, Any]:
    try:
        from gateway.core.planning import StepInputs, run_step
    except ImportError:  # pragma: no cover - before the core moved
        from gateway.core.mission import StepInputs, run_step  # type: ignore[no-redef]
    return StepInputs, run_step


def _params(f: Field) -> Any:
    from gateway.config import params_from_recording

    return params_from_recording(tomllib.loads(CONFIG), "mission.toml")


@dataclass
class Mission:
    """What the rig recorded."""

    path: Path
    field: Field
    steps: list[dict[str, Any]] = dc_field(default_factory=list)
    states: dict[str, list[int]] = dc_field(default_factory=dict)   # nodes each UGV reported
    placeholders: dict[str, int] = dc_field(default_factory=dict)   # position while not joined
    state_docs: dict[str, list[dict[str, Any]]] = dc_field(default_factory=dict)


def record_mission(folder: Path, rows: int = 3, cols: int = 3, n_steps: int = 8,
                   join_step: int = 3, with_hash: bool = True,
                   step_override: dict[int, bytes] | None = None,
                   field_bytes: bytes | None = None,
                   meta_override: dict[str, str] | None = None,
                   state_override: dict[tuple[str, int], bytes] | None = None,
                   config_bytes: bytes | None = None) -> Mission:
    """A short mission on a ``rows`` x ``cols`` grid: ugv1 and ugv2 from the start, ugv3
    joining at ``join_step`` (before that it sits at a placeholder node, inactive, as the
    gateway records a UGV that has not joined). ``step_override`` replaces step payloads by
    index; ``field_bytes`` the field attachment; ``meta_override`` metadata keys;
    ``state_override`` the payload of a UGV's n-th state sample."""
    StepInputs, run_step = _core()
    from planner.fast import FastPlanner
    from planner.weights import MudCache

    f = grid_field(rows, cols)
    p = _params(f)
    planner = FastPlanner(f, p)
    cache = MudCache(f, p)
    n = f.n_nodes
    starts = [0, n - 1, n // 2]
    placeholder = 1
    positions = [starts[0], starts[1], placeholder]
    visited = {starts[0], starts[1]}
    meta = {"field_id": FIELD_ID, "ugvs": ",".join(UGVS), "mode": "complete",
            "origin": f"{f.frame.lat0_deg},{f.frame.lon0_deg}", "config": CONFIG}
    if with_hash:
        meta["graph_hash"] = graph_hash(f)
    meta.update(meta_override or {})
    field_doc = json.dumps(f.to_geojson()).encode() if field_bytes is None else field_bytes
    config_doc = CONFIG.encode() if config_bytes is None else config_bytes
    rec = Recorder.open(folder, meta, [("field.geojson", "application/geo+json", field_doc),
                                       ("mission.toml", "application/toml", config_doc)],
                        start_t_ns=T0)
    rec.declare_topic(TOPIC_PLANNER_STEP, dict)
    out = Mission(rec.path, f, placeholders={"ugv3": placeholder})

    def report(ugv: str, node: int, t_ns: int) -> None:
        lat, lon = f.frame.to_geodetic(float(f.xy_m[node, 0]), float(f.xy_m[node, 1]))
        st = {"t_ns": t_ns, "lat": float(lat), "lon": float(lon), "heading_deg": 0.0,
              "speed_mps": 0.0, "node": node, "status": "idle"}
        seen = out.states.setdefault(ugv, [])
        data = (state_override or {}).get((ugv, len(seen)), json.dumps(st).encode())
        rec.write_zenoh("in", state_key(FIELD_ID, ugv), data, t_ns)
        out.state_docs.setdefault(ugv, []).append(st)
        seen.append(node)

    t = T0
    for k in range(n_steps):
        t += STEP_NS
        if k == join_step:
            positions[2] = starts[2]
            visited.add(starts[2])
        active = [True, True, k >= join_step]
        for i, ugv in enumerate(UGVS):
            if active[i]:
                report(ugv, positions[i], t - 1000)
        inp = StepInputs((), (), (), tuple(positions), tuple(active), tuple(sorted(visited)),
                         (None,) * 3, (None,) * 3, tuple(i for i in range(3) if active[i]))
        res, _w = run_step(planner, f, p, inp, cache)
        step = {"step": k + 1, "t_ns": t, "mode": "complete", "weights_changed": True,
                "H": res.H, "H_after": res.H_after, "moves": list(res.moves),
                "reasons": [d.reason for d in res.decisions], "goals": list(res.goals),
                "decision_time_s": 0.001, "inputs": inp.to_json()}
        out.steps.append(step)
        data = (step_override or {}).get(k)
        if data is None:
            rec.write_event(TOPIC_PLANNER_STEP, step, t)
        else:
            rec.write_encoded(TOPIC_PLANNER_STEP, data, t)
        for i, m in enumerate(res.moves):
            if m is not None and active[i]:
                positions[i] = int(m)
                visited.add(int(m))
    for i, ugv in enumerate(UGVS):
        report(ugv, positions[i], t + 1000)
    rec.close()
    return out


def nodes_xy(f: Field, nodes: list[int]) -> np.ndarray:
    return f.xy_m[np.array(nodes, dtype=np.int64)]
