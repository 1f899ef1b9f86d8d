"""MCAP recording and reading: real files, a real SIGKILLed writer process, damaged copies."""

from __future__ import annotations

import asyncio
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from adapters import events
from adapters.errors import RecordingError
from adapters.mcap_read import decode_json, open_recording
from adapters.mcap_record import EVENT_TOPICS, Recorder, recording_name
from gateway.cli import main as cli_main

# its module fixtures are costly: every test of the file on one xdist worker
pytestmark = pytest.mark.xdist_group("mcap_record")

T0 = 1_750_000_000_000_000_000
FIELD = {"type": "FeatureCollection", "features": [
    {"type": "Feature", "properties": {"kind": "row"},
     "geometry": {"type": "Polygon", "coordinates": [[[8.0, 47.0], [8.001, 47.0],
                                                      [8.001, 47.0001], [8.0, 47.0]]]}}]}
CONFIG = '[mission]\nfield_id = "demo"\nugvs = ["ugv1", "ugv2", "ugv3"]\nmode = "complete"\n'


def _events(t: int) -> list[tuple[str, msgspec.Struct]]:
    return [
        ("/uav/state", events.UavState(t, 1, 47.0, 8.0, 30.0, 1, 2, 30, 0.5, 0, 0, 90.0)),
        ("/uav/state", events.LinkHealth(t, False, "timeout")),
        ("/obstacles", events.ObstacleTrack(t, 7, "adsb", 47.0, 8.0, 3, 4, 1.0, 0.0, 18)),
        ("/obstacles", events.ObstacleLost(t, 7)),
        ("/terrain", events.TerrainPatch(t, 2, 1.5, 47.0, 8.0, 5, 6, 2.0, ((0, 0), (1, 0), (1, 1)))),
        ("/rows", events.RowBox(t, 3, ((47.0, 8.0),) * 4, ((0.0, 0.0),) * 4, 0.9)),
        ("/hotspots", events.Hotspot(t, 4, 47.0, 8.0, 1, 2, 3.0, 0.5)),
    ]


def _record(folder: Path, n_frames: int = 300, chunk_size: int = 512 * 1024,
            start_t_ns: int = T0) -> tuple[Path, list[tuple[str, int, bytes]]]:
    """A recording with every channel kind; returns it and every message in write order."""
    rec = Recorder.open(folder, {"config": CONFIG, "field": json.dumps(FIELD)},
                        [("field.geojson", "application/geo+json", json.dumps(FIELD).encode()),
                         ("mission.toml", "application/toml", CONFIG.encode())],
                        start_t_ns=start_t_ns, chunk_size=chunk_size)
    expected: list[tuple[str, int, bytes]] = []
    t = T0
    enc = msgspec.json.encode
    for i in range(n_frames):
        t += 1000
        frame = b"\xfd\x09\x00\x00" + i.to_bytes(4, "little") + bytes(13)
        rec.write_mavlink(frame, t)
        expected.append(("/mavlink/in", t, frame))
        if i % 25 == 0:
            for topic, ev in _events(t):
                t += 1
                rec.write_event(topic, ev, t)
                expected.append((topic, t, enc(ev)))
            t += 1
            step = {"step": i, "H": 1.5, "moves": {"ugv1": 3}, "mode": "complete"}
            rec.write_event("/planner/step", step, t)
            expected.append(("/planner/step", t, enc(step)))
            for direction, key, payload in (
                    ("in", "fieldgw/demo/ugv/ugv1/state", b'{"t_ns": 1, "node": 3}'),
                    ("out", "fieldgw/demo/ugv/ugv1/waypoint", b'{"seq": 1,  "node": 4 }')):
                t += 1
                rec.write_zenoh(direction, key, payload, t)
                expected.append((f"/zenoh/{direction}/{key}", t, payload))
            t += 1
            rec.write_viz_field(FIELD, t)
            expected.append(("/viz/field", t, enc({"geojson": enc(FIELD).decode()})))
            t += 1
            rec.write_viz_obstacles({"type": "FeatureCollection", "features": []}, t)
            expected.append(("/viz/obstacles", t, b""))
            t += 1
            rec.write_viz_ugv("ugv1", 47.0, 8.0, 400.0, t, heading_deg=90.0)
            expected.append(("/viz/ugv/ugv1", t, b""))
    rec.link_previous(folder / "previous.mcap", last_log_time_ns=T0 - 5)
    counts = rec.counts()
    rec.close()
    assert counts["/mavlink/in"] == n_frames
    return rec.path, expected


def _same(got: list[tuple[str, int, bytes]], expected: list[tuple[str, int, bytes]]) -> bool:
    """Equal, ignoring the payload of the viz entries recorded with b'' above."""
    if len(got) != len(expected):
        return False
    return all(g[0] == e[0] and g[1] == e[1] and (not e[2] or g[2] == e[2])
               for g, e in zip(got, expected, strict=True))


# ---------------------------------------------------------------- a tiny JSON Schema checker
def _check(schema: Any, value: Any, root: dict[str, Any]) -> None:
    """The subset of JSON Schema msgspec and the Foxglove schemas use; AssertionError if not."""
    if schema is True:
        return
    assert schema is not False, f"{value!r} not allowed"
    if "$ref" in schema:
        name = schema["$ref"].removeprefix("#/$defs/")
        _check(root["$defs"][name], value, root)
    if "anyOf" in schema or "oneOf" in schema:
        errors = []
        for sub in schema.get("anyOf", schema.get("oneOf")):
            try:
                _check(sub, value, root)
                break
            except AssertionError as e:
                errors.append(str(e))
        else:
            raise AssertionError(f"{value!r} matches no alternative: {errors}")
    if "const" in schema:
        assert value == schema["const"]
    if "enum" in schema:
        assert value in schema["enum"], f"{value!r} not in {schema['enum']}"
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        kinds = {"object": dict, "array": list, "string": str, "boolean": bool,
                 "null": type(None)}
        ok = any((t == "integer" and isinstance(value, int) and not isinstance(value, bool))
                 or (t == "number" and isinstance(value, int | float)
                     and not isinstance(value, bool))
                 or (t in kinds and isinstance(value, kinds[t])) for t in types)
        assert ok, f"{value!r} is not {types}"
    if isinstance(value, dict):
        for key in schema.get("required", []):
            assert key in value, f"missing {key!r}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                _check(sub, value[key], root)
    if isinstance(value, list):
        assert len(value) >= schema.get("minItems", 0)
        assert len(value) <= schema.get("maxItems", len(value))
        prefix = schema.get("prefixItems", [])
        for sub, item in zip(prefix, value, strict=False):
            _check(sub, item, root)
        if "items" in schema:
            for item in value[len(prefix):]:
                _check(schema["items"], item, root)
    if isinstance(value, int | float) and not isinstance(value, bool):
        assert value >= schema.get("minimum", value)
        assert value <= schema.get("maximum", value)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[str, int, bytes]]]:
    return _record(tmp_path_factory.mktemp("rec"))


@pytest.fixture(scope="module")
def chunky(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, list[tuple[str, int, bytes]]]:
    """A recording with many small chunks (for damage tests), as bytes."""
    path, expected = _record(tmp_path_factory.mktemp("chunky"), n_frames=400, chunk_size=2048)
    return path.read_bytes(), expected


# ---------------------------------------------------------------- round trip
def test_round_trip_every_channel_kind(recorded: tuple[Path, list]) -> None:
    path, expected = recorded
    assert path.name == recording_name(T0)
    with open_recording(path, verify=True) as rec:
        assert rec.end_state.complete and rec.end_state.summary_used
        assert rec.end_state.intact_bytes == path.stat().st_size
        got = list(rec.messages())
        assert _same(got, expected)
        counts = rec.counts()
        for topic in {e[0] for e in expected}:
            assert counts[topic] == sum(1 for e in expected if e[0] == topic), topic
        for topic in EVENT_TOPICS:              # declared channels exist even when empty
            assert topic in counts
        assert rec.time_span() == (expected[0][1], expected[-1][1])
        assert rec.end_state.last_log_time_ns == expected[-1][1]
        meta = rec.metadata()
        assert meta["mission"]["config"] == CONFIG
        assert meta["mission"]["start_t_ns"] == str(T0)
        assert {"fieldgw_version", "mcap_version", "python_version"} <= set(meta["mission"])
        assert meta["resumed_from"]["file_name"] == "previous.mcap"
        assert meta["resumed_from"]["last_log_time_ns"] == str(T0 - 5)
        att = {a.name: a for a in rec.attachments()}
        assert att["field.geojson"].data == json.dumps(FIELD).encode()
        assert att["mission.toml"].media_type == "application/toml"
        only = list(rec.messages(["/obstacles", "/zenoh/out/fieldgw/demo/ugv/ugv1/waypoint"]))
        assert _same(only, [e for e in expected if e[0] in (
            "/obstacles", "/zenoh/out/fieldgw/demo/ugv/ugv1/waypoint")])


def test_mcap_library_reads_it(recorded: tuple[Path, list]) -> None:
    path, expected = recorded
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        got = [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages()]
        summary = reader.get_summary()
    assert _same(got, expected)
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(expected)
    assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
    with open(path, "rb") as f:                  # the streaming reader, every CRC checked
        got = [(c.topic, m.log_time, m.data)
               for _, c, m in NonSeekingReader(f, validate_crcs=True).iter_messages()]
    assert _same(got, expected)
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(c.compression == "zstd" and c.uncompressed_crc != 0 for c in chunks)


def test_json_schemas_decode_messages(recorded: tuple[Path, list]) -> None:
    path, _ = recorded
    with open_recording(path) as rec:
        channels = {c.topic: c for c in rec.channels()}
        checked: set[str] = set()
        for topic, _t, data in rec.messages():
            ch = channels[topic]
            if ch.message_encoding != "json":
                assert topic == "/mavlink/in" and ch.message_encoding == "mavlink"
                assert ch.schema_name == ""
                continue
            value = decode_json(data)
            if ch.schema_encoding:
                assert ch.schema_encoding == "jsonschema"
                schema = json.loads(ch.schema_data)
                _check(schema, value, schema)
                checked.add(topic)
            if topic in EVENT_TOPICS:            # and back into the domain types
                ev = msgspec.json.decode(data, type=EVENT_TOPICS[topic])
                assert msgspec.json.decode(msgspec.json.encode(ev)) == value
        assert {"/uav/state", "/obstacles", "/terrain", "/rows", "/hotspots", "/planner/step",
                "/viz/field", "/viz/obstacles", "/viz/ugv/ugv1"} <= checked


def test_schema_rejects_a_wrong_message(recorded: tuple[Path, list]) -> None:
    """The checker above is not vacuous."""
    path, _ = recorded
    with open_recording(path) as rec:
        ch = {c.topic: c for c in rec.channels()}["/viz/ugv/ugv1"]
    schema = json.loads(ch.schema_data)
    with pytest.raises(AssertionError):
        _check(schema, {"latitude": "north"}, schema)


def test_foxglove_channels(recorded: tuple[Path, list]) -> None:
    path, _ = recorded
    with open_recording(path) as rec:
        ch = {c.topic: c for c in rec.channels()}
        for topic, name in (("/viz/field", "foxglove.GeoJSON"),
                            ("/viz/obstacles", "foxglove.GeoJSON"),
                            ("/viz/ugv/ugv1", "foxglove.LocationFix")):
            assert (ch[topic].message_encoding, ch[topic].schema_name,
                    ch[topic].schema_encoding) == ("json", name, "jsonschema")
            assert json.loads(ch[topic].schema_data)["title"] == name
        field = next(d for t, _, d in rec.messages(["/viz/field"]))
        assert json.loads(json.loads(field)["geojson"]) == FIELD
        t, fix = next((t, json.loads(d)) for _, t, d in rec.messages(["/viz/ugv/ugv1"]))
    assert fix["timestamp"] == {"sec": t // 10**9, "nsec": t % 10**9}
    assert (fix["latitude"], fix["longitude"], fix["altitude"]) == (47.0, 8.0, 400.0)
    assert fix["frame_id"] == "ugv1" and fix["position_covariance"] == [0.0] * 9
    assert abs(fix["heading"] - 3.14159265 / 2) < 1e-6


# ---------------------------------------------------------------- never overwrite
def test_two_recorders_in_one_second_give_two_files(tmp_path: Path) -> None:
    a = Recorder.open(tmp_path, {}, start_t_ns=T0)
    b = Recorder.open(tmp_path, {}, start_t_ns=T0 + 999_000_000)
    a.write_mavlink(b"a", T0)
    b.write_mavlink(b"b", T0)
    a.close()
    b.close()
    assert a.path != b.path
    assert (a.path.name, b.path.name) == (recording_name(T0), recording_name(T0, 1))
    for path, payload in ((a.path, b"a"), (b.path, b"b")):
        with open_recording(path) as rec:
            assert rec.end_state.complete
            assert [d for _, _, d in rec.messages()] == [payload]


def test_existing_file_untouched(tmp_path: Path) -> None:
    blobs = {recording_name(T0): os.urandom(5000), recording_name(T0, 1): b""}
    for name, blob in blobs.items():
        (tmp_path / name).write_bytes(blob)
    before = {n: (tmp_path / n).stat().st_mtime_ns for n in blobs}
    with Recorder.open(tmp_path, {}, start_t_ns=T0) as rec:
        rec.write_mavlink(b"x", T0)
    assert rec.path.name == recording_name(T0, 2)
    for name, blob in blobs.items():
        assert (tmp_path / name).read_bytes() == blob
        assert (tmp_path / name).stat().st_mtime_ns == before[name]


def test_write_after_close_is_dropped_and_counted(tmp_path: Path) -> None:
    rec = Recorder.open(tmp_path, {})
    rec.write_mavlink(b"x", 1)
    rec.close()
    rec.close()                                 # idempotent
    size = rec.path.stat().st_size
    rec.write_mavlink(b"y", 2)
    rec.write_event("/planner/step", {"step": 1}, 3)
    assert rec.dropped == 2 and rec.counts()["/mavlink/in"] == 1
    assert rec.path.stat().st_size == size


def test_unwritable_folder_is_a_recording_error(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(RecordingError):
        Recorder.open(tmp_path / "file" / "runs", {})


# ---------------------------------------------------------------- flushing
def test_flush_makes_the_open_file_readable(tmp_path: Path) -> None:
    rec = Recorder.open(tmp_path, {"field_id": "x"}, flush_interval_s=0.05)
    for i in range(100):
        rec.write_mavlink(bytes([i]), T0 + i)
    rec.flush()
    snapshot = rec.path.read_bytes()            # as a SIGKILL would leave it
    time.sleep(0.06)
    rec.write_mavlink(b"late", T0 + 500)        # the time check flushes on this write
    late = rec.path.read_bytes()
    rec.close()
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(snapshot)
    with open_recording(copy) as r:
        assert not r.end_state.complete and not r.end_state.summary_used
        assert [d for _, _, d in r.messages()] == [bytes([i]) for i in range(100)]
        assert r.metadata()["mission"]["field_id"] == "x"
    copy.write_bytes(late)
    with open_recording(copy) as r:
        assert r.counts()["/mavlink/in"] == 101
        assert r.end_state.last_log_time_ns == T0 + 500


def test_autoflush_flushes_without_further_writes(tmp_path: Path) -> None:
    async def run() -> bytes:
        rec = Recorder.open(tmp_path, {}, flush_interval_s=0.1)
        rec.start_autoflush()
        for i in range(3):
            rec.write_mavlink(bytes([i]), T0 + i)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:            # wait for the flush to show on disk
            await asyncio.sleep(0.05)
            snapshot = rec.path.read_bytes()
            copy = tmp_path / "copy.mcap"
            copy.write_bytes(snapshot)
            with open_recording(copy) as r:
                if r.counts().get("/mavlink/in", 0) == 3:
                    break
        rec.close()
        return snapshot

    snapshot = asyncio.run(run())
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(snapshot)
    with open_recording(copy) as r:
        assert [d for _, _, d in r.messages()] == [b"\x00", b"\x01", b"\x02"]


_CHILD = textwrap.dedent("""
    import asyncio, sys, time
    from adapters.events import UavState
    from adapters.mcap_record import Recorder

    async def main(folder):
        rec = Recorder.open(folder, {"field_id": "killed"})
        rec.start_autoflush()
        print("READY", rec.path, flush=True)
        i = 0
        while True:
            t = time.time_ns()
            rec.write_mavlink(b"\\xfd" + i.to_bytes(4, "little") + bytes(16), t)
            if i % 10 == 0:
                rec.write_event("/uav/state", UavState(t, 1, 47, 8, 30, 0, 0, 30, 0, 0, 0, 0), t)
            print("WROTE", t, i, flush=True)
            i += 1
            await asyncio.sleep(0.004)

    asyncio.run(main(sys.argv[1]))
""")


@pytest.mark.timeout(60)
def test_sigkilled_writer_is_readable_to_its_last_second(tmp_path: Path) -> None:
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "runs")],
                            stdout=subprocess.PIPE, text=True, start_new_session=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("READY"), line
        path = Path(line.split(maxsplit=1)[1].strip())
        deadline = time.monotonic() + 2.5
        seen = []
        while time.monotonic() < deadline:
            seen.append(proc.stdout.readline())
            assert seen[-1].startswith("WROTE"), seen[-1]
        os.killpg(proc.pid, signal.SIGKILL)
        rest = seen + proc.stdout.read().splitlines()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    # the last complete line: a line cut by the kill has no newline-terminated successor
    last = [ln for ln in rest if ln.startswith("WROTE") and len(ln.split()) == 3][-1].split()
    last_t, last_i = int(last[1]), int(last[2])
    with open_recording(path) as rec:
        end = rec.end_state
        assert not end.complete and end.error
        assert end.last_log_time_ns is not None
        assert end.last_log_time_ns >= last_t - 1_000_000_000, (last_t - end.last_log_time_ns)
        frames = [d for _, _, d in rec.messages(["/mavlink/in"])]
        assert [int.from_bytes(f[1:5], "little") for f in frames] == list(range(len(frames)))
        assert len(frames) >= last_i // 2                 # ~1 s of 4-5 s lost at most
        states = [decode_json(d, events.UavState) for _, _, d in rec.messages(["/uav/state"])]
        assert len(states) == rec.counts()["/uav/state"] > 0
        assert rec.metadata()["mission"]["field_id"] == "killed"


# ---------------------------------------------------------------- damaged copies
def _prefix_len(got: list, expected: list) -> int:
    assert _same(got, expected[:len(got)]), "not a prefix of what was written"
    return len(got)


def _open_bytes(tmp: Path, blob: bytes, verify: bool = True) -> tuple[Any, list]:
    path = tmp / "damaged.mcap"
    path.write_bytes(blob)
    digest = hashlib.sha256(blob).hexdigest()
    with open_recording(path, verify=verify) as rec:
        got = list(rec.messages())
        end = rec.end_state
        counts = rec.counts()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest    # never modified
    assert sum(counts.values()) == len(got)
    return end, got


def test_truncated_copy_reads_to_the_cut(chunky: tuple[bytes, list], tmp_path: Path) -> None:
    blob, expected = chunky
    end, got = _open_bytes(tmp_path, blob[: len(blob) // 2])
    assert not end.complete and not end.summary_used
    assert 0 < len(got) < len(expected)
    _prefix_len(got, expected)
    assert end.intact_bytes <= len(blob) // 2 and end.file_bytes == len(blob) // 2
    assert end.last_log_time_ns == got[-1][1]
    assert "cut short" in end.error


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0))
def test_any_truncation_reads_a_prefix(chunky: tuple[bytes, list], tmp_path: Path,
                                       cut: float) -> None:
    blob, expected = chunky
    n = max(8, int(len(blob) * cut))
    end, got = _open_bytes(tmp_path, blob[:n])
    k = _prefix_len(got, expected)
    if n == len(blob):
        assert end.complete and k == len(expected)
    else:
        assert not end.complete and end.intact_bytes <= n and end.error
    # every chunk wholly before the cut is read
    with open(tmp_path / "damaged.mcap", "wb") as f:
        f.write(blob)
    with open(tmp_path / "damaged.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    complete_chunks = [ci for ci in summary.chunk_indexes
                       if ci.chunk_start_offset + ci.chunk_length <= n]
    if complete_chunks:
        last_end = max(ci.message_end_time for ci in complete_chunks)
        assert got and got[-1][1] >= last_end


def test_corrupt_chunk_ends_the_intact_part(chunky: tuple[bytes, list], tmp_path: Path) -> None:
    blob, expected = chunky
    with io.BytesIO(blob) as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 4
    bad = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[3]
    damaged = bytearray(blob)
    damaged[bad.chunk_start_offset + bad.chunk_length - 5] ^= 0x55     # inside the zstd data
    for verify in (True, False):
        end, got = _open_bytes(tmp_path, bytes(damaged), verify=verify)
        assert not end.complete and end.summary_used
        assert end.intact_bytes == bad.chunk_start_offset
        assert f"chunk at byte {bad.chunk_start_offset}" in end.error
        k = _prefix_len(got, expected)
        assert got[-1][1] < bad.message_start_time and k < len(expected)
    # cut the summary off too: the streaming path stops at the same chunk
    end, got = _open_bytes(tmp_path, bytes(damaged[: summary.chunk_indexes[-1].chunk_start_offset
                                                   + summary.chunk_indexes[-1].chunk_length]))
    assert not end.complete and not end.summary_used
    assert end.intact_bytes == bad.chunk_start_offset
    assert _prefix_len(got, expected) == k


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0), xor=st.integers(1, 255))
def test_any_flipped_byte_reads_a_prefix(chunky: tuple[bytes, list], tmp_path: Path,
                                         where: float, xor: int) -> None:
    blob, expected = chunky
    pos = min(len(blob) - 1, int(len(blob) * where))
    damaged = bytearray(blob)
    damaged[pos] ^= xor
    if pos < 8:
        with pytest.raises(RecordingError):
            _open_bytes(tmp_path, bytes(damaged))
        return
    end, got = _open_bytes(tmp_path, bytes(damaged))
    k = _prefix_len(got, expected)
    if end.complete:
        assert k == len(expected)
    else:
        assert end.error and end.intact_bytes <= len(blob)


def test_not_mcap_or_missing_is_a_recording_error(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"hello, this is not a recording\n" * 10)
    for path in (garbage, tmp_path / "missing.mcap", tmp_path, tmp_path / "empty.mcap"):
        if path.name == "empty.mcap":
            path.write_bytes(b"")
        with pytest.raises(RecordingError, match=str(path.name)):
            open_recording(path)


# ---------------------------------------------------------------- fieldgw inspect
def test_inspect_good(recorded: tuple[Path, list], capsys: pytest.CaptureFixture[str]) -> None:
    path, expected = recorded
    assert cli_main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "status:     complete" in out
    assert "field demo, UGVs ugv1, ugv2, ugv3, mode complete" in out
    n_mav = sum(1 for e in expected if e[0] == "/mavlink/in")
    assert any(ln.split()[:2] == ["/mavlink/in", str(n_mav)] for ln in out.splitlines())
    assert "foxglove.LocationFix" in out and "field.geojson" in out
    assert cli_main(["inspect", "--json", str(path)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["complete"] and d["messages"] == len(expected)
    assert d["mission"] == {"field_id": "demo", "ugvs": ["ugv1", "ugv2", "ugv3"],
                            "mode": "complete", "fieldgw_version": d["mission"]["fieldgw_version"],
                            "start_t_ns": T0}
    assert {c["topic"]: c["count"] for c in d["channels"]}["/obstacles"] == \
        sum(1 for e in expected if e[0] == "/obstacles")


def test_inspect_truncated(chunky: tuple[bytes, list], tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    blob, _ = chunky
    path = tmp_path / "cut.mcap"
    path.write_bytes(blob[: len(blob) * 2 // 3])
    assert cli_main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "INCOMPLETE: intact up to byte" in out and "cut short" in out
    assert cli_main(["inspect", "--json", str(path)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert not d["complete"] and 0 < d["intact_bytes"] <= len(blob) * 2 // 3
    assert d["mission"]["field_id"] == "demo"


def test_inspect_garbage_and_missing_exit_2(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(os.urandom(1000))
    for path in (garbage, tmp_path / "missing.mcap"):
        r = subprocess.run([sys.executable, "-m", "gateway", "inspect", str(path)],
                           capture_output=True, text=True, timeout=60,
                           cwd=Path(__file__).resolve().parents[1])
        assert r.returncode == 2, r
        assert r.stdout == ""
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0]
