"""A mission rig for fault tests: gateway + mock UAV + N mock UGVs as processes on loopback.

::

    with FaultRig(tmp_path, scenario="none", speedup=8) as rig:
        rig.start_gateway()
        rig.start_ugvs({"ugv1": ["--die-after", "6"]})
        rig.start_uav()
        result = rig.result(timeout=90)       # the gateway's RESULT line, decoded
        rec = Rec(rig.recordings()[-1])       # what the recording says

Everything runs on 127.0.0.1 on ports the OS gave (bind port 0); every process is stopped
(its process group) when the ``with`` block ends, whatever happened. The mission config is
the demo's (``gateway/cli/demo.py``: 4x4-box field, UGVs from nodes 0, 24, 56, an
accelerated clock) with keys the test may override.

``python -m tests.fault_rig flood ...`` is a traffic generator (MAVLink garbage and malformed
Zenoh payloads at a set rate) run as its own process, so the test process stays responsive.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import random
import re
import socket
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tests.procs import Proc, free_port, free_tcp_port, start, stop, wait_for

__all__ = ["FaultRig", "Rec", "CMD", "rss_kb", "toml_value"]

CMD = [sys.executable, "-m", "gateway"]
ROOT = Path(__file__).resolve().parent.parent
STARTS = (0, 24, 56)
#: OR-tools budget of each route plan in the fault missions: the 4x4 field's plans are as
#: good at 0.5 s as at the default 2 s, and a mission's route plans were a third of its CPU.
ROUTE_BUDGET_S = 0.5


def toml_value(v: Any) -> str:
    """A TOML literal for a str, bool, number or list of them."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(v)


def rss_kb(pid: int) -> int:
    """Resident memory of a process (VmRSS from /proc/<pid>/status), in kB."""
    text = Path(f"/proc/{pid}/status").read_text(encoding="ascii")
    m = re.search(r"^VmRSS:\s+(\d+) kB", text, re.M)
    if m is None:
        raise RuntimeError(f"no VmRSS for pid {pid}")
    return int(m.group(1))


class FaultRig:
    """Files, ports and processes of one mission (see the module docstring).

    Parameters
    ----------
    root : Path
        Folder for the field, the config, the key file and the recordings (``runs/``).
    scenario : str
        Scenario of the mock UAV (built-in name or TOML file).
    speedup : float
        Clock acceleration, as ``fieldgw demo --speedup``.
    ugvs : sequence of str
        UGV ids; they start on :data:`STARTS`.
    gateway, mavlink : mapping, optional
        Extra ``[gateway]`` / ``[mavlink]`` keys of the mission config.
    max_duration_s : float
        The gateway gives up (RESULT reason ``timeout``, exit 1) after this long.
    planner : mapping, optional
        Extra ``[planner]`` keys; ``route_budget_s`` is :data:`ROUTE_BUDGET_S` unless given.
    """

    def __init__(self, root: Path, scenario: str = "none", speedup: float = 8.0,
                 ugvs: Sequence[str] = ("ugv1", "ugv2", "ugv3"),
                 gateway: Mapping[str, Any] | None = None,
                 mavlink: Mapping[str, Any] | None = None,
                 max_duration_s: float = 100.0,
                 planner: Mapping[str, Any] | None = None) -> None:
        from planner.field import DEFAULT_ORIGIN, grid_field

        self.root = root
        self.scenario = scenario
        self.speedup = speedup
        self.ugvs = tuple(ugvs)
        self.field = grid_field(4, 4, 10, 2, 1, DEFAULT_ORIGIN)
        self.field_path = root / "field.geojson"
        self.field_path.write_text(json.dumps(self.field.to_geojson()), encoding="utf-8")
        self.mav_port = free_port(socket.SOCK_DGRAM)
        self.z_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.speed_mps = speedup
        self.turn_dps = 90.0 * speedup
        g = {"ugv_speed_mps": self.speed_mps, "max_ugv_speed_mps": 5.0 * speedup,
             "ugv_turn_rate_dps": self.turn_dps,
             "max_duration_s": max_duration_s, "obstacle_ttl_s": max(3.0 / speedup, 0.6),
             "max_obstacle_speed_mps": 15.0 * speedup, "replan_period_s": 0.2,
             "status_period_s": 0.5, **(gateway or {})}
        mv = {"url": f"udpin:127.0.0.1:{self.mav_port}", "uav_sysid": 1, **(mavlink or {})}
        lines = ["[mission]", 'field_id = "demo"', 'field = "field.geojson"',
                 f"ugvs = {toml_value(list(self.ugvs))}",
                 f"starts = {toml_value(list(STARTS[:len(self.ugvs)]))}", 'mode = "complete"',
                 "", "[planner]", f"v0_mps = {speedup!r}"]
        pl = {"route_budget_s": ROUTE_BUDGET_S, **(planner or {})}
        lines += [f"{k} = {toml_value(v)}" for k, v in pl.items()]
        lines += ["", "[gateway]"]
        lines += [f"{k} = {toml_value(v)}" for k, v in g.items()]
        lines += ["", "[mavlink]"] + [f"{k} = {toml_value(v)}" for k, v in mv.items()]
        lines += ["", "[zenoh]", 'mode = "peer"', f"listen = {toml_value([self.z_ep])}", "",
                  "[record]", 'dir = "runs"', ""]
        self.config_path = root / "mission.toml"
        self.config_path.write_text("\n".join(lines), encoding="utf-8")
        self.procs: list[Proc] = []
        self.gateway: Proc | None = None
        self.ugv_procs: dict[str, Proc] = {}
        self.uavs: list[Proc] = []
        self._status_session: Any = None

    # -- processes ------------------------------------------------------------------------

    def _start(self, cmd: list[str], ready: str = "READY", timeout: float = 30.0,
               env: Mapping[str, str] | None = None) -> Proc:
        p = start(cmd, ready, timeout, env=None if env is None else {**os.environ, **env})
        self.procs.append(p)
        return p

    def start_gateway(self, resume: Path | None = None, env: Mapping[str, str] | None = None,
                      prefix: Sequence[str] = ()) -> Proc:
        """Start ``fieldgw run --config mission.toml [--resume FILE]``; waits for READY.

        ``env``: extra environment variables; ``prefix``: the command that runs ``fieldgw``
        instead of ``python -m gateway`` (it gets ``run --config ...`` as arguments)."""
        cmd = [*(prefix or CMD), "run", "--config", str(self.config_path)]
        if resume is not None:
            cmd += ["--resume", str(resume)]
        self.gateway = self._start(cmd, r"^READY gateway", 60.0, env)
        return self.gateway

    def ugv_cmd(self, name: str, start_node: int | None = None,
                flags: Sequence[str] = ()) -> list[str]:
        node = STARTS[self.ugvs.index(name)] if start_node is None else start_node
        return CMD + ["mock", "ugv", "--id", name, "--field-id", "demo", "--field",
                      str(self.field_path), "--start-node", str(node), "--speed-mps",
                      str(self.speed_mps), "--turn-rate-dps", str(self.turn_dps),
                      "--zenoh-connect", self.z_ep, *flags]

    def start_ugv(self, name: str, start_node: int | None = None,
                  flags: Sequence[str] = ()) -> Proc:
        """Start one mock UGV (default: on its configured start node); waits for READY."""
        p = self._start(self.ugv_cmd(name, start_node, flags))
        self.ugv_procs[name] = p
        return p

    def start_ugvs(self, flags: Mapping[str, Sequence[str]] | None = None) -> None:
        """Start every UGV in parallel (``flags`` per UGV id); waits for all READY lines."""
        flags = flags or {}
        with concurrent.futures.ThreadPoolExecutor(len(self.ugvs)) as ex:
            futs = {u: ex.submit(start, self.ugv_cmd(u, None, flags.get(u, ())), "READY", 30.0)
                    for u in self.ugvs}
            errors = []
            for u, f in futs.items():
                try:
                    p = f.result()
                except RuntimeError as e:
                    errors.append(e)
                    continue
                self.procs.append(p)
                self.ugv_procs[u] = p
            if errors:
                raise errors[0]

    def start_uav(self, flags: Sequence[str] = (), scenario: str | None = None) -> Proc:
        """Start a mock UAV sending to the gateway's port (several may run at once)."""
        p = self._start(CMD + ["mock", "uav", "--mavlink", f"udpout:127.0.0.1:{self.mav_port}",
                               "--field", str(self.field_path), "--scenario",
                               scenario or self.scenario, "--time-scale", str(self.speedup),
                               *flags])
        self.uavs.append(p)
        return p

    def result(self, timeout: float, gw: Proc | None = None) -> dict[str, Any]:
        """The gateway's RESULT line (decoded) once it exits; raises AssertionError if none."""
        gw = gw or self.gateway
        assert gw is not None
        line = gw.wait_line(r"^RESULT ", timeout)
        if line is None:
            raise AssertionError(f"no RESULT line within {timeout} s; gateway stderr tail:\n"
                                 f"{gw.stderr_text()[-3000:]}")
        gw.popen.wait(timeout=20)
        out: dict[str, Any] = json.loads(line.split(" ", 1)[1])
        out["exit_code"] = gw.popen.returncode
        return out

    def status(self, timeout: float = 3.0) -> dict[str, Any]:
        """The gateway's answer on ``fieldgw/demo/status`` (a peer session of the test's)."""
        from adapters.zenoh_session import open_session

        if self._status_session is None:
            self._status_session = open_session({"mode": "peer", "connect": [self.z_ep]})
        deadline = time.monotonic() + timeout
        while True:
            for reply in self._status_session.get("fieldgw/demo/status", timeout=1.0):
                if reply.ok is not None:
                    doc: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
                    return doc
            if time.monotonic() > deadline:
                raise AssertionError("the status queryable did not answer")
            time.sleep(0.1)

    def wait_progress(self, fraction: float, timeout: float) -> dict[str, Any]:
        """Poll the status until ``covered_fraction`` >= ``fraction``; the last status."""
        last: dict[str, Any] = {}

        def reached() -> bool:
            nonlocal last
            last = self.status()
            return float(last["progress"]["covered_fraction"]) >= fraction

        assert wait_for(reached, timeout, 0.2), f"progress stuck: {last.get('progress')}"
        return last

    def recordings(self) -> list[Path]:
        """The gateway's MCAP files, oldest first."""
        return sorted((self.root / "runs").glob("*.mcap"))

    def close(self) -> None:
        """Stop every process (reverse start order) and the test's own zenoh session."""
        for p in reversed(self.procs):
            stop(p)
        self.procs.clear()
        if self._status_session is not None:
            self._status_session.close()
            self._status_session = None

    def __enter__(self) -> FaultRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Msg:
    topic: str
    t_ns: int
    data: bytes

    def json(self) -> Any:
        return json.loads(self.data)


class Rec:
    """What a recording says, read once with :func:`adapters.mcap_read.open_recording`."""

    def __init__(self, path: Path) -> None:
        from adapters.mcap_read import open_recording

        self.path = path
        with open_recording(path) as r:
            self.msgs = [Msg(t, ts, bytes(d)) for t, ts, d in r.messages()]
            self.metadata = r.metadata()
            self.end = r.end_state.describe()

    def topic(self, topic: str) -> list[Msg]:
        return [m for m in self.msgs if m.topic == topic]

    def steps(self) -> list[tuple[int, dict[str, Any]]]:
        return [(m.t_ns, m.json()) for m in self.topic("/planner/step")]

    def alive(self, ugv: str) -> list[tuple[int, bool]]:
        """Liveliness changes of a UGV as the gateway saw them: (receive time, alive)."""
        return [(m.t_ns, bool(m.json()["alive"]))
                for m in self.topic(f"/zenoh/in/fieldgw/demo/ugv/{ugv}/alive")]

    def waypoints(self, ugv: str) -> list[tuple[int, dict[str, Any]]]:
        return [(m.t_ns, m.json()) for m in self.topic(f"/zenoh/out/fieldgw/demo/ugv/{ugv}/waypoint")]

    def states(self, ugv: str) -> list[tuple[int, dict[str, Any]]]:
        out = []
        for m in self.topic(f"/zenoh/in/fieldgw/demo/ugv/{ugv}/state"):
            try:
                out.append((m.t_ns, m.json()))
            except ValueError:
                continue
        return out

    def arrivals(self, ugv: str) -> list[tuple[int, int]]:
        """(time, node) each time the UGV's reported node changes to a new node."""
        out: list[tuple[int, int]] = []
        last = None
        for t, st in self.states(ugv):
            n = st.get("node")
            if isinstance(n, int) and n != last:
                out.append((t, n))
                last = n
        return out

    def last_t_ns(self) -> int:
        return max(m.t_ns for m in self.msgs)


# -- flood: a traffic generator process ---------------------------------------------------

_BAD_STATES = [b"", b"not json", b"{", b"[]", b"null", b'{"t_ns": "x"}',
               b'{"t_ns": 1, "lat": "north"}', b'{"t_ns":1,"lat":1e999,"lon":0}',
               b'{"t_ns":1,"lat":52.0,"lon":5.0,"heading_deg":0,"speed_mps":0,"node":-4,'
               b'"status":"idle"}',
               b'{"t_ns":1,"lat":52.0,"lon":5.0,"heading_deg":0,"speed_mps":0,"node":3,'
               b'"status":"dancing"}', b"\xff\xfe\x00garbage", b"{}" * 400]


def _mavlink_garbage(rng: random.Random) -> bytes:
    kind = rng.randrange(4)
    n = rng.randrange(8, 120)
    body = bytes(rng.getrandbits(8) for _ in range(n))
    if kind == 0:
        return body                                     # noise
    if kind == 1:
        return b"\xfd" + bytes([n - 12 if n > 12 else 0]) + body[2:]   # bad CRC frame
    if kind == 2:
        return b"\xfd\xff" + body[:5]                   # truncated
    return b"\xfe" + body                               # MAVLink 1-looking noise


def _paced(rate_hz: float, seconds: float, count: int | None, send: Callable[[int], None]
           ) -> float:
    """Call ``send(i)`` for i = 0, 1, ... at ``rate_hz`` for ``seconds`` (or, with ``count``,
    until ``count`` calls, however long it takes); returns the seconds it took."""
    t0 = time.monotonic()
    batch = max(1, int(rate_hz / 200))
    i = 0
    while True:
        el = time.monotonic() - t0
        if (i >= count) if count is not None else (el >= seconds):
            break
        due = int(el * rate_hz) if count is None else min(count, int(el * rate_hz))
        while i < due:
            for _ in range(min(batch, due - i)):
                send(i)
                i += 1
        time.sleep(0.002)
    return time.monotonic() - t0


def flood(mav_port: int, z_ep: str, ugv: str, rate_hz: float, seconds: float,
          congestion: str = "drop", zenoh_count: int | None = None,
          linger_s: float = 0.0) -> dict[str, Any]:
    """Send MAVLink garbage datagrams and malformed Zenoh state samples, each at ``rate_hz``
    (two threads), for ``seconds``.

    ``congestion`` is the Zenoh publisher's congestion control. ``"drop"`` (zenoh's default
    for data): when this session's transmission queue is full a sample is discarded inside
    ``put``, which does not say so. ``"block"``: ``put`` waits for room, so every sample is
    handed to the link, and a receiver that reads slower than ``rate_hz`` slows the sender
    down (``put_wait_s``: how long the puts waited in all). ``zenoh_count``: send exactly
    this many Zenoh samples (at most ``rate_hz``), however long it takes, instead of for
    ``seconds``. ``linger_s``: keep the session open this long after the ``SENT`` line, so
    what is still on its way (this session's queue, both TCP buffers, the receiver's
    subscriber queue) reaches the receiver: closing at once resets the connection, and the
    receiver loses whatever it has not read yet.
    """
    import zenoh

    from adapters.zenoh_session import open_session

    cc = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}
    rng = random.Random(7)
    garbage = [_mavlink_garbage(rng) for _ in range(512)]
    sess = open_session({"mode": "peer", "connect": [z_ep]})
    pub = sess.declare_publisher(f"fieldgw/demo/ugv/{ugv}/state",
                                 congestion_control=cc[congestion])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent: dict[str, Any] = {"mavlink": 0, "zenoh": 0, "mavlink_errors": 0, "zenoh_errors": 0}
    put_wait_s = 0.0

    def mav(i: int) -> None:
        try:
            sock.sendto(garbage[i % len(garbage)], ("127.0.0.1", mav_port))
            sent["mavlink"] += 1
        except OSError:
            sent["mavlink_errors"] += 1

    def put(i: int) -> None:
        nonlocal put_wait_s
        t = time.monotonic()
        try:
            pub.put(_BAD_STATES[i % len(_BAD_STATES)])
            sent["zenoh"] += 1
        except zenoh.ZError:
            sent["zenoh_errors"] += 1
        put_wait_s += time.monotonic() - t

    print("READY flood", flush=True)
    try:
        with concurrent.futures.ThreadPoolExecutor(2) as ex:
            fm = ex.submit(_paced, rate_hz, seconds, None, mav)
            fz = ex.submit(_paced, rate_hz, seconds, zenoh_count, put)
            sent["seconds"] = round(fm.result(), 2)
            sent["zenoh_seconds"] = round(fz.result(), 2)
        sent["put_wait_s"] = round(put_wait_s, 2)
        sent["congestion"] = congestion
        print("SENT " + json.dumps(sent), flush=True)
        time.sleep(linger_s)      # --linger-s: the session stays open till the gateway read all
    finally:
        sock.close()
        pub.undeclare()
        sess.close()
    return sent


def _main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.fault_rig")
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("flood", help="MAVLink garbage + malformed Zenoh samples")
    f.add_argument("--mavlink-port", type=int, required=True)
    f.add_argument("--zenoh", required=True, metavar="EP")
    f.add_argument("--ugv", default="ugv1", help="whose state key gets the bad samples")
    f.add_argument("--rate-hz", type=float, default=10_000.0)
    f.add_argument("--seconds", type=float, default=5.0)
    f.add_argument("--congestion", choices=("drop", "block"), default="drop",
                   help="the Zenoh publisher's congestion control (see flood())")
    f.add_argument("--zenoh-count", type=int, default=None,
                   help="send exactly this many Zenoh samples, however long it takes")
    f.add_argument("--linger-s", type=float, default=0.0,
                   help="keep the session open this long after the SENT line")
    a = p.parse_args(argv)
    flood(a.mavlink_port, a.zenoh, a.ugv, a.rate_hz, a.seconds, a.congestion, a.zenoh_count,
          a.linger_s)
    return 0


def iter_lines(text: str, pattern: str) -> Iterator[str]:
    rx = re.compile(pattern)
    return (ln for ln in text.splitlines() if rx.search(ln))


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(_main())
