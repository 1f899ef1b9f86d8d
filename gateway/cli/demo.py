"""``fieldgw demo``: the whole mission on loopback, against mock vehicles.

Writes a built-in 4x4-box field and a mission config, starts the gateway, one mock UAV and
three mock UGVs as separate processes (real MAVLink over UDP, real Zenoh on 127.0.0.1,
free ports), runs the mission to full coverage at an accelerated clock, stops them all and
prints where the recording and the plots are.

``--secure`` runs the same mission through a Zenoh router process with the secure profile of
``examples/secure`` (mutual TLS, user/password, access control): the example files are
copied into ``OUT/secure``, a test PKI is written into ``OUT/secure/certs`` with its
``make-certs.sh`` (needs openssl), and the gateway and the UGVs connect to the router as
clients with their own certificates and credentials.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.resources
import json
import math
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from planner.errors import InputError
from planner.field import DEFAULT_ORIGIN, grid_field
from planner.scenario import builtin_scenarios, load_scenario

_STARTS = [0, 24, 56]
# The secure profile ships inside the package (gateway/data/secure; examples/secure points
# there), so an installed wheel has it too.
_SECURE_EXAMPLE = Path(str(importlib.resources.files("gateway") / "data" / "secure"))
_UGVS = [f"ugv{i + 1}" for i in range(len(_STARTS))]


def add_parser(sub: Any) -> None:
    p = sub.add_parser("demo", help="the whole mission on loopback against mock vehicles",
                       description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--scenario", default="regular",
                   help=f"built-in ({', '.join(builtin_scenarios())}) or a TOML file")
    p.add_argument("--out", default="demo-out", metavar="DIR",
                   help="folder for the field, config, recordings and plots (default demo-out)")
    p.add_argument("--speedup", type=float, default=6.0,
                   help="clock acceleration: UGVs drive and machinery moves this much faster "
                        "(default 6)")
    p.add_argument("--timeout", type=float, default=110.0, help="give up after this many s")
    p.add_argument("--route-budget", type=float, default=None, metavar="S",
                   help="OR-tools time for each route plan (planner.route_budget_s; "
                        "default: the config default, 2 s)")
    p.add_argument("--secure", action="store_true",
                   help="through a Zenoh router with TLS + user/password + access control "
                        "(examples/secure; certificates generated into OUT/secure/certs)")
    p.add_argument("--survey", action="store_true",
                   help="no field file: the gateway builds the field from the mock UAV's live "
                        "survey (noisy FIELD_ROW_BOX detections, FIELD_SURVEY_STATUS), "
                        "docs/field-file.md")
    p.add_argument("--survey-miss", type=float, default=0.0, metavar="FRAC",
                   help="with --survey: share of rows the UAV misses on its first pass; they "
                        "come on a second pass during the mission and extend the graph (0)")
    p.add_argument("--coverage", choices=("nodes", "rows"), default="nodes",
                   help="mission.coverage: visit every node (default) or drive one long side "
                        "of every row box")
    p.set_defaults(func=run)


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Child:
    def __init__(self, name: str, cmd: list[str], log_path: Path) -> None:
        self.name = name
        self.log = log_path.open("w", encoding="utf-8")
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.log, text=True,
                                  start_new_session=True, bufsize=1)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line)

    def wait_line(self, prefix: str, timeout: float) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.p.poll() is not None:
                    raise RuntimeError(f"{self.name} exited with code {self.p.returncode} "
                                       f"(log: {self.log.name})") from None
                continue
            if line.startswith(prefix):
                return line.strip()
        raise RuntimeError(f"{self.name} did not say {prefix!r} within {timeout:.0f} s "
                           f"(log: {self.log.name})")

    def stop(self) -> None:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGTERM)
                self.p.wait(timeout=5)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(timeout=5)
        self.log.close()


class _MissionView:
    """The mission as it runs: the gateway's live console (UGVs, covered share, machinery,
    H) on a terminal, a plain progress line on a pipe (at most every 5 s, and whenever the
    covered share moves on by 10 %).

    The status comes from the gateway's ``fieldgw/demo/status`` queryable over Zenoh; with
    ``--secure`` (the demo holds no credentials) from the ``progress:`` lines of its log.
    """

    _PIPE_EVERY_S = 5.0

    def __init__(self, z_ep: str | None, log_path: Path, t0: float) -> None:
        from gateway.runtime.console import ConsoleView

        self.t0 = t0
        self.log_path = log_path
        self.tty = sys.stdout.isatty() or sys.stderr.isatty()
        self.console = ConsoleView(enabled=sys.stderr.isatty())
        self.console.start()
        self.session: Any = None
        if z_ep is not None:
            with contextlib.suppress(Exception):
                from adapters.zenoh_session import open_session

                self.session = open_session({"mode": "peer", "connect": [z_ep], "listen": []})
        self._last_print = -1e9
        self._last_cov = -1.0
        self._log_pos = 0

    def _status(self) -> dict[str, Any] | None:
        if self.session is None:
            return None
        try:
            for reply in self.session.get("fieldgw/demo/status", timeout=0.5):
                ok = getattr(reply, "ok", None)
                if ok is not None:
                    doc = json.loads(ok.payload.to_bytes())
                    return doc if isinstance(doc, dict) else None
        except Exception:  # noqa: BLE001 - the view is for a person: never stop the demo
            return None
        return None

    def _from_log(self) -> dict[str, Any] | None:
        """The last ``progress: NN% of M nodes covered, step S`` line of the gateway log."""
        import re

        try:
            with self.log_path.open("r", encoding="utf-8", errors="replace") as fh:
                fh.seek(self._log_pos)
                text = fh.read()
                self._log_pos = fh.tell()
        except OSError:
            return None
        found = re.findall(r"progress: (\d+)% of (\d+) (?:nodes|rows) covered, step (\d+)", text)
        if not found:
            return None
        pct, n, step = found[-1]
        return {"progress": {"covered_fraction": int(pct) / 100, "to_visit": int(n),
                             "step": int(step)}}

    def tick(self) -> None:
        st = self._status() or self._from_log()
        if st is None:
            return
        if self.console.running:
            self.console.update(st)
            return
        from gateway.runtime.console import one_line

        now = time.monotonic()
        cov = float(st.get("progress", {}).get("covered_fraction") or 0.0)
        if now - self._last_print >= self._PIPE_EVERY_S or cov >= self._last_cov + 0.1:
            self._last_print, self._last_cov = now, cov
            bar = "#" * int(20 * cov)
            print(f"[{now - self.t0:5.1f} s] [{bar:<20}] {one_line(st)}", flush=True)

    def wait_result(self, gw: _Child, timeout: float) -> str:
        """The gateway's RESULT line, showing the mission meanwhile."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise RuntimeError(f"gateway did not say 'RESULT' within {timeout:.0f} s "
                                   f"(log: {gw.log.name})")
            try:
                return gw.wait_line("RESULT", min(1.0, left))
            except RuntimeError:
                if gw.p.poll() is not None:
                    raise
            self.tick()

    def close(self) -> None:
        self.console.stop()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return json.dumps(v)


def prepare_secure(out: Path, ugvs: list[str]) -> Path:
    """Copy ``examples/secure`` into ``out/secure``, add a client file per UGV, make the PKI.

    Returns the folder. Raises InputError (exit 2) when the example or openssl is missing
    or the certificate script fails.
    """
    from planner.errors import InputError

    if not (_SECURE_EXAMPLE / "make-certs.sh").is_file():
        raise InputError(str(_SECURE_EXAMPLE), "", "the secure example is not installed")
    if shutil.which("openssl") is None:
        raise InputError("--secure", "", "needs openssl to write the test certificates")
    sec = out / "secure"
    sec.mkdir(parents=True, exist_ok=True)
    for f in _SECURE_EXAMPLE.iterdir():
        if f.is_file():
            shutil.copy(f, sec / f.name)
    template = (sec / "ugv1.json5").read_text(encoding="utf-8")
    creds = dict(line.split(":", 1) for line in
                 (sec / "credentials.txt").read_text(encoding="utf-8").split() if ":" in line)
    for u in ugvs:
        if not (sec / f"{u}.json5").exists():
            if u not in creds:
                raise InputError(str(sec / "credentials.txt"), u, "no password for this UGV")
            (sec / f"{u}.json5").write_text(
                template.replace("ugv1-field-secret", creds[u]).replace("ugv1", u),
                encoding="utf-8")
    r = subprocess.run(["sh", str(sec / "make-certs.sh"), str(sec / "certs"), "gateway", *ugvs],
                       capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise InputError(str(sec / "make-certs.sh"), "", f"failed: {r.stderr.strip()[-300:]}")
    return sec


def _secure_zenoh_toml(sec: Path, rel: str, endpoint: str) -> str:
    """The gateway's ``[zenoh]`` table for the secure router (paths relative to ``rel``)."""
    from adapters.zenoh_session import settings_from_flags

    gw = settings_from_flags(config_file=str(sec / "gateway.json5"))
    lines = ["[zenoh]", 'mode = "client"', f"connect = [{_toml(endpoint)}]", "listen = []", "",
             "[zenoh.tls]"]
    for k, v in gw.get("tls", {}).items():
        lines.append(f"{k} = {_toml(v if isinstance(v, bool) else f'{rel}/{v}')}")
    lines += ["", "[zenoh.usrpwd]"]
    lines += [f"{k} = {_toml(v)}" for k, v in gw.get("usrpwd", {}).items()]
    return "\n".join(lines) + "\n"


def _exit_on_signal(signum: int, _frame: Any) -> None:
    """SIGTERM / SIGHUP: leave through the ``finally`` that stops every child (each runs in
    its own session, so nothing else would)."""
    raise SystemExit(128 + signum)


def run(args: argparse.Namespace) -> int:
    sc = load_scenario(args.scenario)     # fails early (exit 2) on a bad scenario
    rb = args.route_budget
    if rb is not None and not (math.isfinite(rb) and 0 <= rb <= 3600):
        raise InputError("--route-budget", "", f"must be 0..3600 s, not {rb}")
    for sig in (signal.SIGTERM, signal.SIGHUP):
        with contextlib.suppress(ValueError, OSError):    # not the main thread
            signal.signal(sig, _exit_on_signal)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    f = grid_field(4, 4, 10, 2, 1, DEFAULT_ORIGIN)
    (out / "field.geojson").write_text(json.dumps(f.to_geojson()), encoding="utf-8")
    scen_arg = args.scenario if not Path(args.scenario).exists() else str(
        Path(args.scenario).resolve())
    mav_port = _free_port(socket.SOCK_DGRAM)
    z_port = _free_port(socket.SOCK_STREAM)
    speed = 1.0 * args.speedup
    # --survey: the field exists only in the UAV's reports (the file is the mock UAV's truth)
    field_keys = ('field = ""\nrows_from_uav = true\nrows_wait_s = 20' if args.survey
                  else f'field = "field.geojson"\nstarts = {_STARTS}')
    cfg = f"""[mission]
field_id = "demo"
{field_keys}
ugvs = ["ugv1", "ugv2", "ugv3"]
mode = "complete"
coverage = "{args.coverage}"

[planner]
v0_mps = {args.speedup}       # the paper's v0 = 1 m/s, on the accelerated clock
{"" if args.route_budget is None else f"route_budget_s = {args.route_budget!r}"}

[gateway]
ugv_speed_mps = {speed}
max_ugv_speed_mps = {5.0 * args.speedup}
ugv_turn_rate_dps = {90.0 * args.speedup}
max_duration_s = {args.timeout}
obstacle_ttl_s = {max(3.0 / args.speedup, 0.6)}
max_obstacle_speed_mps = {15.0 * args.speedup}
replan_period_s = 0.2

[mavlink]
url = "udpin:127.0.0.1:{mav_port}"
uav_sysid = 1

[record]
dir = "runs"

"""
    sec = prepare_secure(out, _UGVS) if args.secure else None
    z_ep = f"{'tls' if sec else 'tcp'}/127.0.0.1:{z_port}"
    if sec is None:
        cfg += f'[zenoh]\nmode = "peer"\nlisten = ["{z_ep}"]\n'
    else:
        cfg += _secure_zenoh_toml(sec, sec.name, z_ep)
    (out / "mission.toml").write_text(cfg, encoding="utf-8")
    py = [sys.executable, "-m", "gateway"]
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    children: list[_Child] = []
    t0 = time.monotonic()

    def say(msg: str) -> None:
        print(f"[{time.monotonic() - t0:5.1f} s] {msg}", flush=True)

    result: dict[str, Any] = {}
    try:
        if sec is not None:
            router = _Child("zenoh router", [sys.executable, "-m", "sitl_mocks.zenoh_router",
                                             "--listen", z_ep, "--config",
                                             str(sec / "zenoh-router.json5")],
                            logs / "zenoh-router.log")
            children.append(router)
            router.wait_line("READY", 30)
            say(f"zenoh router: {z_ep} (mutual TLS, user/password, access control; "
                f"certificates in {sec / 'certs'})")
        say(f"field: 4x4 boxes ({f.n_nodes} nodes), scenario {sc.name}; starting the gateway")
        gw = _Child("gateway", py + ["run", "--config", str(out / "mission.toml")],
                    logs / "gateway.log")
        children.append(gw)
        gw.wait_line("READY", 30)
        ugv_children = []
        for u, s in zip(_UGVS, _STARTS, strict=True):
            zflags = ["--zenoh-connect", z_ep]
            if sec is not None:
                zflags += ["--zenoh-mode", "client", "--zenoh-config", str(sec / f"{u}.json5")]
            # --survey: the UGVs know no field either, only where they stand
            lat, lon = (float(v) for v in f.frame.to_geodetic(*f.xy_m[s]))
            where = (["--start", f"{lat:.9f},{lon:.9f}",
                      "--origin", f"{f.frame.lat0_deg},{f.frame.lon0_deg}"] if args.survey
                     else ["--field", str(out / "field.geojson"), "--start-node", str(s)])
            c = _Child(u, py + [
                "mock", "ugv", "--id", u, "--field-id", "demo", *where,
                "--speed-mps", str(speed), "--turn-rate-dps", str(90.0 * args.speedup),
                *zflags], logs / f"{u}.log")
            children.append(c)
            ugv_children.append(c)
        for c in ugv_children:
            c.wait_line("READY", 30)
        say("3 mock UGVs up; starting the mock UAV")
        uav = _Child("uav", py + ["mock", "uav", "--mavlink", f"udpout:127.0.0.1:{mav_port}",
                                  "--field", str(out / "field.geojson"), "--scenario", scen_arg,
                                  "--time-scale", str(args.speedup),
                                  *(["--survey", "--survey-jitter-m", "0.1", "--survey-miss",
                                     str(args.survey_miss), "--survey-dup", "0.3",
                                     "--survey-false", "0.2", "--seed", "1"]
                                    if args.survey else [])],
                    logs / "uav.log")
        children.append(uav)
        uav.wait_line("READY", 30)
        say("mock UAV flying; mission running")
        view = _MissionView(z_ep if sec is None else None, logs / "gateway.log", t0)
        try:
            line = view.wait_result(gw, args.timeout)
        finally:
            view.close()
        result = json.loads(line.split(" ", 1)[1])
        gw.p.wait(timeout=20)
        code = gw.p.returncode
    except RuntimeError as e:
        print(f"fieldgw: demo failed: {e}", file=sys.stderr)
        return 1
    finally:
        for c in reversed(children):
            c.stop()
    rec = result.get("recording")
    plots: list[Path] = []
    if rec:
        from gateway.cli.plot import plot_recording

        plots = plot_recording(Path(rec), out / "plots")
    mo = result.get("min_obstacle_distance_m")
    mf = result.get("min_obstacle_distance_first_sight_m")
    say(f"recording: {rec}")
    for p in plots:
        say(f"plot: {p}")
    print(f"demo {sc.name}: {result.get('reason')}, {100 * float(result.get('covered_fraction', 0)):.0f}% "
          f"covered{_rows_text(result)}, {result.get('distance_m')} m driven, min distance to machinery "
          f"{'-' if mo is None else f'{mo:.2f} m'}"
          f"{'' if mf is None or mo is None or mf >= mo else f' ({mf:.2f} m at first sight)'}")
    return 0 if code == 0 and result.get("reason") == "covered" else 1


def _rows_text(result: dict[str, Any]) -> str:
    """`` (16 of 16 rows)`` for a row-coverage mission, else nothing."""
    if "rows_total" not in result:
        return ""
    return f" ({result.get('rows_covered')} of {result.get('rows_total')} rows)"
