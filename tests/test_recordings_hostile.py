"""Hostile recordings: every damaged payload gives exit 2 and one line naming the channel, the
record and the problem, from ``replay --check``, ``plot`` and ``inspect``; never a traceback.

The recordings are real: a short mission planned by the gateway's planner code and written
through the Recorder (tests/recording_rig.py), with payloads then rewritten."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).parent))
from recording_rig import record_mission  # noqa: E402

from gateway.cli import main  # noqa: E402


def _replay_argv(path: Path) -> list[str]:
    import gateway.cli.replay as rp

    src = Path(rp.__file__).read_text()
    extra = ["--planner-only"] if "--planner-only" in src else []
    return ["replay", str(path), "--check", *extra]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str], str]:
    """Run the CLI in-process: an uncaught exception (a traceback) fails the test."""
    capsys.readouterr()
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, [ln for ln in err.splitlines() if ln.strip()], out


def _one_error_line(rc: int, err: list[str], *must: str) -> None:
    assert rc == 2, (rc, err)
    errors = [ln for ln in err if ln.startswith("fieldgw: error:")]
    assert len(errors) == 1 and len(err) == 1, err
    for m in must:
        assert m in errors[0], (m, errors[0])


DEEP = b"[" * 100_000 + b"]" * 100_000
BAD_STEPS: list[tuple[bytes, str]] = [
    (b"{}", "inputs"),
    (b"[1,2,3]", "Expected `object`"),
    (b'{"inputs": ' + DEEP + b"}", "$.inputs"),
    (b'{"extra": ' + DEEP + b', "inputs": {}}', "nested too deeply"),
    (b"not json at all", "malformed"),
    (json.dumps({"step": 1, "moves": [None], "reasons": ["x"], "H": "HUGE",
                 "inputs": {"positions": [0], "active": [True], "visited": [0],
                            "goals": [None], "crossing": [None]}}).encode()
     .replace(b'"HUGE"', b"1e400"), "out of range"),
    (json.dumps({"step": 1, "moves": [None], "reasons": ["x"], "H": float("inf"),
                 "inputs": {"positions": [0], "active": [True], "visited": [0],
                            "goals": [None], "crossing": [None]}}).encode(), "malformed"),
    (json.dumps({"step": 1, "moves": [None], "reasons": ["x"], "H": 1.0,
                 "inputs": {"positions": [10**30], "active": [True], "visited": [0],
                            "goals": [None], "crossing": [None]}}).encode(), "positions"),
    (json.dumps({"step": 1, "moves": [None], "reasons": ["x"], "H": 1.0,
                 "inputs": {"positions": [0], "active": [True], "visited": [0],
                            "goals": [None], "crossing": [None],
                            "obstacles": [[1, 1e300, 0.0, 0.0, 0.0]]}}).encode(), "obstacles"),
    (json.dumps({"step": 1, "moves": [None], "reasons": ["x"], "H": 1.0,
                 "inputs": {"positions": [0, 1], "active": [True], "visited": [0],
                            "goals": [None], "crossing": [None]}}).encode(), "one per UGV"),
    (json.dumps({"step": 1, "moves": [5000], "reasons": ["x"], "H": 1.0,
                 "inputs": {"positions": [0], "active": [True], "visited": [0],
                            "goals": [None], "crossing": [None]}}).encode(), "node 5000"),
    (json.dumps({"step": 1, "H": 1.0,
                 "inputs": {"positions": [0], "active": [True], "visited": [0],
                            "goals": [None], "crossing": [None]}}).encode(), "moves"),
]


@pytest.mark.parametrize(("payload", "what"), BAD_STEPS,
                         ids=["empty", "list", "deep", "deep-unknown-key", "garbage", "huge-H", "Infinity-H", "huge-node",
                              "huge-coord", "ugv-count", "node-outside", "no-moves"])
def test_bad_step_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     payload: bytes, what: str) -> None:
    m = record_mission(tmp_path, step_override={2: payload})
    for argv in (_replay_argv(m.path), ["plot", str(m.path), "-o", str(tmp_path / "p")]):
        if argv[0] == "plot" and what == "moves":
            continue                      # plot does not need the decisions
        rc, err, _ = _run(argv, capsys)
        _one_error_line(rc, err, str(m.path), "/planner/step", "record 2", "log time", what)
        assert err[0].count(str(m.path)) == 1
    rc, _err, out = _run(["inspect", str(m.path)], capsys)
    assert rc == 0 and "/planner/step" in out


BAD_FIELDS = [
    (b"\x00\xffgarbage", "attachment field.geojson"),
    (b'{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": '
     b'{"kind": "row"}, "geometry": {"type": "Polygon", "coordinates": '
     b'[[[NaN, 47.0], [8.001, 47.0], [8.001, 47.0001], [8.0, 47.0]]]}}]}', "field.geojson"),
    (b'{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": '
     b'{"kind": "row"}, "geometry": {"type": "Polygon", "coordinates": '
     b'[[[1e999, 47.0], [8.001, 47.0], [8.001, 47.0001], [8.0, 47.0]]]}}]}', "field.geojson"),
    (b'[1, 2, 3]', "FeatureCollection"),
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b'{"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": 7}]}',
     "field.geojson"),
]


@pytest.mark.parametrize(("data", "what"), BAD_FIELDS,
                         ids=["binary", "nan", "inf", "list", "deep", "bad-geometry"])
def test_bad_field_attachment_is_one_line_exit_2(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str],
                                                 data: bytes, what: str) -> None:
    m = record_mission(tmp_path, field_bytes=data)
    for argv in (_replay_argv(m.path), ["plot", str(m.path), "-o", str(tmp_path / "p")]):
        rc, err, _ = _run(argv, capsys)
        _one_error_line(rc, err, str(m.path), "attachment field.geojson", what)


@pytest.mark.parametrize(("meta", "what"), [
    ({"origin": "north,south"}, "origin"),
    ({"origin": "nan,8"}, "origin"),
    ({"origin": "95,8"}, "origin"),
    ({"mode": "x" * 1000}, "metadata mission"),
])
def test_bad_mission_metadata_is_one_line_exit_2(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str],
                                                 meta: dict[str, str], what: str) -> None:
    m = record_mission(tmp_path, meta_override=meta)
    for argv in (_replay_argv(m.path), ["plot", str(m.path), "-o", str(tmp_path / "p")]):
        rc, err, _ = _run(argv, capsys)
        _one_error_line(rc, err, str(m.path), "metadata mission", what)


@pytest.mark.parametrize(("data", "what"), [
    (b"\xff\xfe not utf-8", "utf-8"),
    (b"[planner\nalpha = ", "attachment mission.toml"),
    (b"planner = 5\n", "tables"),
    (b"[planner]\nalpha = -1e400\n", "alpha"),
    (b"[planner]\nn_lookahead = 1000000000\n", "n_lookahead"),
], ids=["binary", "bad-toml", "not-a-table", "huge", "out-of-bounds"])
def test_bad_config_attachment_is_one_line_exit_2(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str],
                                                  data: bytes, what: str) -> None:
    m = record_mission(tmp_path, config_bytes=data)
    for argv in (_replay_argv(m.path), ["plot", str(m.path), "-o", str(tmp_path / "p")]):
        rc, err, _ = _run(argv, capsys)
        _one_error_line(rc, err, str(m.path), "attachment mission.toml", what)


def test_garbage_metadata_does_not_break_inspect(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    deep = "[" * 100_000 + "]" * 100_000
    m = record_mission(tmp_path, meta_override={"config": deep, "ugvs": deep,
                                                "start_t_ns": "9" * 10_000})
    rc, err, out = _run(["inspect", str(m.path)], capsys)
    assert rc == 0 and not err and "mission:" in out


def test_not_mcap_names_the_path_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello, not an mcap file at all")
    for argv in (_replay_argv(bad), ["plot", str(bad), "-o", str(tmp_path)],
                 ["inspect", str(bad)]):
        rc, err, _ = _run(argv, capsys)
        _one_error_line(rc, err, "not an MCAP file")
        assert err[0].count(str(bad)) == 1, err


@pytest.mark.parametrize("depth", [1_000, 30_000])
def test_a_deeply_nested_ugv_state_is_skipped_not_a_traceback(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], depth: int) -> None:
    """A recorded UGV state nested deeper than the decoder's limit (msgspec raises
    RecursionError) is a rejected sample, as it was live: replay, plot, inspect and resume
    go on without it."""
    from adapters.errors import DecodeError
    from adapters.mcap_read import decode_json
    from adapters.zenoh_payloads import decode_state
    from gateway.recordings.resume import resume_state
    from planner.field import grid_field

    deep = b'{"extra": ' + b"[" * depth + b"]" * depth + b"}"
    with pytest.raises(DecodeError, match="nested too deeply"):
        decode_state("fieldgw/t/ugv/ugv1/state", deep)
    with pytest.raises(DecodeError, match="nested too deeply"):
        decode_json(deep)
    m = record_mission(tmp_path, state_override={("ugv1", 0): deep})
    rc, err, out = _run(_replay_argv(m.path), capsys)
    assert rc == 0, (out, err)
    rc, err, out = _run(["plot", str(m.path), "-o", str(tmp_path / "p")], capsys)
    assert rc == 0 and err == [f"{m.path}: 1 UGV state samples rejected, 0 far off the field: "
                               "not drawn"], err
    rc, err, out = _run(["inspect", str(m.path)], capsys)
    assert rc == 0 and not err
    got = resume_state(m.path, ["ugv1", "ugv2", "ugv3"], grid_field(3, 3))
    assert got["positions"]["ugv1"] == m.states["ugv1"][-1]


@pytest.mark.parametrize("depth", [1_000, 100_000])
def test_a_deeply_nested_step_is_one_line_exit_2(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str],
                                                 depth: int) -> None:
    deep = b'{"step": 4, "extra": ' + b"[" * depth + b"]" * depth + b"}"
    m = record_mission(tmp_path, step_override={4: deep})
    for argv in (_replay_argv(m.path), ["replay", str(m.path), "--check"],
                 ["plot", str(m.path), "-o", str(tmp_path / "p")]):
        rc, err, _ = _run(argv, capsys)
        _one_error_line(rc, err, str(m.path), "/planner/step", "record 4", "nested too deeply")
    from adapters.errors import BadRecordError
    from gateway.recordings.resume import resume_state
    from planner.field import grid_field

    with pytest.raises(BadRecordError, match="record 4.*nested too deeply"):
        resume_state(m.path, ["ugv1", "ugv2", "ugv3"], grid_field(3, 3))


def test_good_recording_passes_all_three(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    m = record_mission(tmp_path)
    rc, err, out = _run(_replay_argv(m.path), capsys)
    assert rc == 0, (out, err)
    rc, err, out = _run(["plot", str(m.path), "-o", str(tmp_path / "p")], capsys)
    assert rc == 0 and len(list((tmp_path / "p").glob("*.png"))) == 2
    rc, err, out = _run(["inspect", str(m.path)], capsys)
    assert rc == 0 and not err


# ------------------------------------------------------------------------------------------
# Property test: rewrite the payloads of a real recording at random.

_LEAF = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.sampled_from([-1, 0, 1, 2, 35, 36, 10**9, 1e308, -1e308, 2**63, "", "0"]))
_VALUE = st.recursive(_LEAF, lambda c: st.lists(c, max_size=4)
                      | st.dictionaries(st.text(max_size=6), c, max_size=4), max_leaves=12)


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


def _replace(doc: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(doc, dict):
        return {**doc, head: _replace(doc[head], rest, value)}
    out = list(doc)
    out[head] = _replace(doc[head], rest, value)
    return out


@st.composite
def _mutation(draw: st.DrawFn, steps: list[dict[str, Any]]) -> tuple[int, bytes]:
    k = draw(st.integers(0, len(steps) - 1))
    return k, draw(_rewrite(steps[k]))


@st.composite
def _rewrite(draw: st.DrawFn, doc: Any) -> bytes:
    kind = draw(st.sampled_from(["subtree", "subtree", "subtree", "drop", "bytes", "deep"]))
    if kind == "bytes":
        return draw(st.binary(max_size=64))
    if kind == "deep":
        depth = draw(st.integers(1000, 100_000))
        key = draw(st.sampled_from([b"inputs", b"node", b"lat", b"extra"]))
        return b'{"' + key + b'": ' + b"[" * depth + b"]" * depth + b"}"
    paths = _paths(doc)
    path = draw(st.sampled_from(paths))
    if kind == "drop" and path:
        parent = path[:-1]
        node: Any = doc
        for p in parent:
            node = node[p]
        if isinstance(node, dict):
            node = {kk: vv for kk, vv in node.items() if kk != path[-1]}
        else:
            node = [vv for i, vv in enumerate(node) if i != path[-1]]
        new = _replace(doc, parent, node)
    else:
        new = _replace(doc, path, draw(_VALUE))
    return json.dumps(new, allow_nan=True).encode()   # NaN / Infinity, as a sender may


_BASE: dict[str, Any] = {}


def _base(tmp: Path) -> tuple[list[dict[str, Any]], dict[str, list[dict[str, Any]]]]:
    if "steps" not in _BASE:
        m = record_mission(tmp / "base")
        _BASE["steps"], _BASE["states"] = m.steps, m.state_docs
    return _BASE["steps"], _BASE["states"]


# derandomize: the same examples on every run (a seed from the test's source), so a pass
# means those payloads are handled, not that a lucky draw missed the deep ones. Each example
# records a mission and replays it (about 2 s): 15 in the default suite, 60 in the soak.
_REWRITES = dict(deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.function_scoped_fixture,
                                        HealthCheck.too_slow])


@settings(max_examples=15, **_REWRITES)
@given(data=st.data())
def test_random_rewrites_never_crash(tmp_path_factory: pytest.TempPathFactory,
                                     capsys: pytest.CaptureFixture[str],
                                     data: st.DataObject) -> None:
    _random_rewrite(tmp_path_factory, capsys, data)


@pytest.mark.soak
@settings(max_examples=60, **_REWRITES)
@given(data=st.data())
def test_random_rewrites_never_crash_soak(tmp_path_factory: pytest.TempPathFactory,
                                          capsys: pytest.CaptureFixture[str],
                                          data: st.DataObject) -> None:
    _random_rewrite(tmp_path_factory, capsys, data)


def _random_rewrite(tmp_path_factory: pytest.TempPathFactory,
                    capsys: pytest.CaptureFixture[str], data: st.DataObject) -> None:
    from adapters.errors import BadRecordError
    from gateway.recordings.resume import resume_state
    from planner.field import grid_field

    tmp = tmp_path_factory.mktemp("rw")
    steps, states = _base(tmp)
    if data.draw(st.booleans()):
        k, payload = data.draw(_mutation(steps))
        m = record_mission(tmp, step_override={k: payload})
        where = ["/planner/step", f"record {k}"]
    else:                                        # a UGV state sample rewritten
        ugv = data.draw(st.sampled_from(sorted(states)))
        i = data.draw(st.integers(0, len(states[ugv]) - 1))
        m = record_mission(tmp, state_override={(ugv, i): data.draw(_rewrite(states[ugv][i]))})
        where = ["never"]                        # states are input: skipped, never an error
    commands = [_replay_argv(m.path), ["inspect", str(m.path)]]
    if data.draw(st.integers(0, 3)) == 0:         # plot is slower: a quarter of the examples
        commands.append(["plot", str(m.path), "-o", str(tmp / "p")])
    for argv in commands:
        rc, err, out = _run(argv, capsys)
        assert rc in (0, 1, 2), (argv, rc, err)
        if rc == 2:
            _one_error_line(rc, err, str(m.path), *where)
        elif rc == 1:
            assert "differs" in out + "\n".join(err), (out, err)
    try:
        resume_state(m.path, ["ugv1", "ugv2", "ugv3"], grid_field(3, 3))
    except BadRecordError as e:
        assert "\n" not in str(e) and all(w in str(e) for w in where), str(e)


def _magic_only(tmp: Path) -> Path:
    p = tmp / "magic.mcap"
    p.write_bytes(b"\x89MCAP0\r\n")
    return p


def _header_only(tmp: Path) -> Path:
    from mcap.writer import Writer

    p = tmp / "header.mcap"
    with open(p, "wb") as fh:
        Writer(fh).start(profile="", library="test")    # a run killed as it started
    return p


@pytest.mark.parametrize("make", [_magic_only, _header_only], ids=["magic", "header"])
def test_an_empty_recording_is_one_line_exit_2(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str],
                                               make: Any) -> None:
    """A file of the MCAP magic alone (or magic and header): ``replay``, ``plot`` and
    ``run --resume`` give one line naming the file and exit 2; ``inspect`` describes it."""
    from planner.field import grid_field

    bad = make(tmp_path)
    (tmp_path / "field.geojson").write_text(json.dumps(grid_field(2, 2).to_geojson()))
    cfg = tmp_path / "m.toml"
    cfg.write_text('[mission]\nfield = "field.geojson"\n[record]\ndir = "runs"\n')
    for argv in (["replay", str(bad), "--check"], ["replay", str(bad), "--check",
                                                   "--planner-only"],
                 ["plot", str(bad), "-o", str(tmp_path / "p")],
                 ["run", "--config", str(cfg), "--resume", str(bad)]):
        rc, err, out = _run(argv, capsys)
        _one_error_line(rc, err, str(bad), "empty recording", "nothing to read")
        assert err[0].count(str(bad)) == 1 and not out, (err, out)
    assert not (tmp_path / "runs").exists() and not (tmp_path / "p").exists()
    rc, err, out = _run(["inspect", str(bad)], capsys)
    assert rc == 0 and not err and "INCOMPLETE" in out and "messages:   0" in out, out
    if make is _magic_only:
        assert "only the MCAP magic" in out, out
