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

``--sitl [DIR]`` runs the same mission on real firmware: three ArduRover SITL instances
(``DIR`` or ``$FIELDGW_SITL_DIR``: the folder holding ``ardurover`` and ``rover.parm``, or the
one holding ``ardupilot-sitl/``), each in its own working directory under ``OUT/sitl``, on free
instance numbers, homed on its UGV's start node, each driven by a ``fieldgw ugv-bridge``; the
demo's clock is SITL's ``--sitl-speedup`` (docs/rover-bridge.md, "The demo on SITL").
``--sitl-autopilot px4`` (or a list, one per UGV: ``ardupilot,ardupilot,px4``) puts PX4 SIH
Ackermann rovers (airframe 10045; ``px4-sitl-rover/`` in ``DIR``) in their place, each on a
free PX4 instance number 0..9, its bridge reading its turning radius from the autopilot.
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
    p.add_argument("--speedup", type=float, default=None,
                   help="clock acceleration: UGVs drive and machinery moves this much faster "
                        "(default 6; with --sitl: --sitl-speedup)")
    p.add_argument("--timeout", type=float, default=None,
                   help="give up after this many s (default 110; with --sitl 60 + 600 / K)")
    p.add_argument("--sitl", nargs="?", const="", default=None, metavar="DIR",
                   help="the UGVs are ArduRover SITL rovers (real firmware), each driven by "
                        "fieldgw ugv-bridge: DIR holds ardurover and rover.parm (default "
                        "$FIELDGW_SITL_DIR)")
    p.add_argument("--sitl-speedup", type=float, default=1.0, metavar="K",
                   help="with --sitl: SITL's --speedup, and the demo's clock (1)")
    p.add_argument("--sitl-autopilot", default="ardupilot", metavar="AP[,AP,AP]",
                   help="with --sitl: ardupilot (ArduRover SITL) or px4 (the PX4 SIH "
                        "Ackermann rover, airframe 10045; DIR then holds px4-sitl-rover/), or "
                        f"one per UGV, comma-separated ({len(_STARTS)}): a mixed fleet")
    p.add_argument("--sitl-model", choices=("rover-skid", "rover"), default="rover-skid",
                   help="with --sitl: ArduRover's SITL model (rover-skid: skid steering, turns "
                        "on the spot at the corners; rover: car-like)")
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
    def __init__(self, name: str, cmd: list[str], log_path: Path,
                 cwd: Path | None = None, env: dict[str, str] | None = None,
                 tee: bool = False) -> None:
        self.name = name
        self.log = log_path.open("w", encoding="utf-8")
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.log, text=True,
                                  start_new_session=True, bufsize=1, cwd=cwd, env=env)
        self.lines: queue.Queue[str] = queue.Queue()
        self.tee = tee
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line)
            if self.tee:           # a child that logs on stdout (px4): into its log too
                with contextlib.suppress(ValueError):
                    self.log.write(line)

    def wait_line(self, prefix: str, timeout: float, anywhere: bool = False) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.p.poll() is not None:
                    raise RuntimeError(f"{self.name} exited with code {self.p.returncode} "
                                       f"(log: {self.log.name})") from None
                continue
            if line.startswith(prefix) or (anywhere and prefix in line):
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


# -- --sitl: ArduRover SITL rovers, each with its bridge ------------------------------------

#: ArduRover SITL parameters the demo sets (a file after ArduPilot's own defaults); the bridge
#: judges arrival itself (--arrive-m), WP_RADIUS only matters for where ArduRover stops (the
#: start of the next leg, and where a rover waits beside the tractor's lane: 0.05, from 0.1).
#: Measured on the demo (tests/test_sitl_demo.py, docs/rover-bridge.md "The demo on SITL"):
#: with the defaults (PSC_POS_P 0.2, WP_ACCEL 0 = ATC_ACCEL_MAX 1, WP_JERK 0, pivots at 60
#: deg/s) a leg started 0.13 m off its node drove 0.1 m inside the plant row for metres
#: (5-22 m over the plants a mission), and a 1 m link across a gap took 5.5 s (0.37 m/s at
#: best): the gateway, timing it at 1 m/s, sent a rover into the tractor's lane that was
#: still there when the tractor came (0.28 m). PSC_POS_P 1 holds the lattice line; WP_ACCEL
#: 1 m/s^2 (the gateway's ugv_accel_mps2), WP_JERK 8 m/s^3, ATC_ACCEL_MAX 2 and WP_PIVOT_RATE
#: 90 deg/s make short links as quick as the gateway's timing (ugv_accel_mps2,
#: _SITL_TURN_RATE_DPS) assumes, and a planned stop one the rover follows (its 2 m/s^2 above
#: the plan's 1): at speedup 1 it stops p95 0.10 m, at most 0.11 m, off its node (WP_ACCEL 2:
#: p95 0.14-0.20, at most 0.29 m, overshooting toward the tractor's lane). A planner
#: clearance of 1.15 m (that stop error on top of the 1 m) stalled the mission at 47 %: the
#: lane's nodes are reached only across the gap from nodes it then puts in danger
_SITL_PARAMS = {"WP_RADIUS": 0.05, "PSC_POS_P": 1.0, "WP_ACCEL": 1.0, "WP_JERK": 8.0,
                "ATC_ACCEL_MAX": 2.0, "WP_PIVOT_RATE": 90.0}
#: the bridges' arrival radius: below half the shortest link (1 m across the gaps between
#: boxes), else a rover standing on a node is "at" its neighbour across the gap too, and the
#: gateway plans it from where it is not (measured with 1 m: a rover sent into the tractor's
#: lane, 0.13 m from it)
_SITL_ARRIVE_M = 0.25
#: ArduRover's stop past its GUIDED target with the parameters above (measured at speedup 1,
#: 91 stops: 0.073 m on average, 0.00-0.11 m along the leg): each leg's target goes that far
#: short of its node (the bridge's --stop-overshoot-m)
_SITL_OVERSHOOT_M = 0.07
#: the rovers' ground speed on their own clock (the paper's v0, 1 m/s; K m/s of wall time)
_SITL_SPEED_MPS = 1.0
#: the rovers' turn rate on the spot on their own clock, for the gateway's safety horizon
#: (below the WP_PIVOT_RATE of 90 set above: a pivot starts and stops; the mock UGVs' 90
#: gave the planner too short a horizon to clear the tractor's lane)
_SITL_TURN_RATE_DPS = 60.0
#: the rovers' acceleration on their own clock, for the gateway's safety horizon (half the
#: WP_ACCEL set above: a start and a stop on a short link take longer than a = 2 implies)
_SITL_ACCEL_MPS2 = 1.0


def sitl_dir(arg: str) -> Path:
    """The folder holding ``ardurover`` and ``rover.parm``: ``--sitl DIR``, else
    ``$FIELDGW_SITL_DIR`` (either may be the folder above, holding ``ardupilot-sitl/``).
    InputError (exit 2) when there is none or it has no executable ``ardurover``."""
    raw = arg or os.environ.get("FIELDGW_SITL_DIR", "")
    if not raw:
        raise InputError("--sitl", "", "give the SITL folder (--sitl DIR) or set "
                                       "FIELDGW_SITL_DIR")
    d = Path(raw).expanduser()
    if (d / "ardupilot-sitl").is_dir():
        d = d / "ardupilot-sitl"
    b = d / "ardurover"
    if not (b.is_file() and os.access(b, os.X_OK)) or not (d / "rover.parm").is_file():
        raise InputError("--sitl", str(d), "no executable ardurover and rover.parm there")
    return d.resolve()


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def sitl_instances(count: int, first: int | None = None) -> list[int]:
    """``count`` ArduPilot SITL instance numbers N whose ports (TCP 5760/5762/5763 + 10N, UDP
    5501 + 10N and 9005 + 10N) are free now, from a random start (parallel runs rarely meet)."""
    import random

    start = random.randrange(10, 60) if first is None else first
    found: list[int] = []
    for n in [*range(start, 60), *range(1, start)]:
        tcp = [5760 + 10 * n, 5762 + 10 * n, 5763 + 10 * n]
        udp = [5501 + 10 * n, 9005 + 10 * n]
        if all(_port_free(p, socket.SOCK_STREAM) for p in tcp) and \
                all(_port_free(p, socket.SOCK_DGRAM) for p in udp):
            found.append(n)
            if len(found) == count:
                return found
    raise InputError("--sitl", "", "no free ArduPilot SITL instance numbers "
                                   "(ports 5760 + 10N)")


#: PX4 SIH Ackermann rover (../shared/px4-sitl-rover/README.md)
_PX4_AIRFRAME = "10045"
_AUTOPILOTS = ("ardupilot", "px4")


def sitl_autopilots(arg: str) -> list[str]:
    """``--sitl-autopilot``: one autopilot per UGV (one name: all of them). InputError
    (exit 2) on an unknown name or a list of the wrong length."""
    names = [a.strip().lower() for a in arg.split(",")]
    bad = [a for a in names if a not in _AUTOPILOTS]
    if bad:
        raise InputError("--sitl-autopilot", arg, f"unknown autopilot {bad[0]!r} (ardupilot, "
                                                  "px4)")
    if len(names) == 1:
        names *= len(_UGVS)
    if len(names) != len(_UGVS):
        raise InputError("--sitl-autopilot", arg, f"one autopilot, or one per UGV "
                                                  f"({len(_UGVS)}), not {len(names)}")
    return names


def px4_sitl_dir(arg: str) -> Path:
    """The folder holding ``bin/px4`` and ``etc/`` of the PX4 SIH rover build: ``--sitl DIR``,
    else ``$FIELDGW_SITL_DIR`` (either may be the folder above, holding ``px4-sitl-rover/``).
    InputError (exit 2) when there is none."""
    raw = arg or os.environ.get("FIELDGW_SITL_DIR", "")
    if not raw:
        raise InputError("--sitl", "", "give the SITL folder (--sitl DIR) or set "
                                       "FIELDGW_SITL_DIR")
    d = Path(raw).expanduser()
    if (d / "px4-sitl-rover").is_dir():
        d = d / "px4-sitl-rover"
    b = d / "bin" / "px4"
    if not (b.is_file() and os.access(b, os.X_OK)) or not (d / "etc").is_dir():
        raise InputError("--sitl", str(d), "no executable bin/px4 and etc/ there (the PX4 "
                                           "SIH rover build, px4-sitl-rover/)")
    return d.resolve()


def px4_ports(n: int) -> list[int]:
    """The UDP ports PX4 instance N binds (GCS, onboard, payload, gimbal, custom links)."""
    return [18570 + n, 14580 + n, 14540 + n, 14280 + n, 14030 + n, 13030 + n, 13280 + n,
            19450 + n, 19410 + n]


def _px4_free(taken: set[int]) -> list[int]:
    """PX4 instance numbers 0..9 (machine-wide; above 9 the onboard links collide) whose
    ports are free now, in random order (parallel runs rarely meet)."""
    import random

    return [n for n in random.sample(range(10), 10) if n not in taken
            and all(_port_free(q, socket.SOCK_DGRAM) for q in px4_ports(n))]


def px4_bindir(binary: Path, root: Path) -> Path:
    """A bin folder of ``px4`` and its ``px4-<module>`` links to it: PX4 runs its modules
    through them, and the shared folder may hold them as plain files."""
    bindir = root / "bin"
    bindir.mkdir(parents=True, exist_ok=True)
    (bindir / "px4").symlink_to(binary)
    for q in binary.parent.iterdir():
        if q.name.startswith("px4-"):
            if q.name.endswith(".sh"):
                shutil.copy(q, bindir / q.name)
            else:
                (bindir / q.name).symlink_to("px4")
    return bindir


def _start_px4(u: str, d: Path, wd: Path, lat: float, lon: float, k: float, taken: set[int],
               logs: Path, children: list[_Child]) -> int:
    """One PX4 SIH Ackermann rover in ``wd`` (made afresh), on a free instance number;
    returns it. A number another px4 holds ("already running") is skipped for the next."""
    shutil.rmtree(wd, ignore_errors=True)
    bindir = px4_bindir(d / "bin" / "px4", wd)
    env = {**os.environ, "PX4_SYS_AUTOSTART": _PX4_AIRFRAME, "PX4_PARAM_SDLOG_MODE": "-1",
           "PX4_HOME_LAT": f"{lat:.9f}", "PX4_HOME_LON": f"{lon:.9f}", "PX4_HOME_ALT": "0",
           # the offboard-loss failsafe (1 s of the rover's clock) would be 1/K s of wall time
           # at speed factor K; the bridge streams its setpoints at 10 Hz of wall time
           "PX4_PARAM_COM_OF_LOSS_T": f"{max(1.0, k):g}"}
    if k != 1:
        env["PX4_SIM_SPEED_FACTOR"] = f"{k:g}"
    last = ""
    for n in _px4_free(taken):
        run = wd / f"i{n}"
        run.mkdir()
        c = _Child(f"{u} PX4", [str(bindir / "px4"), "-d", "-i", str(n), "-w", str(run),
                                str(d / "etc")], logs / f"{u}-sitl.log", env=env, tee=True)
        children.append(c)
        try:
            c.wait_line("Startup script returned successfully", 30, anywhere=True)
        except RuntimeError as e:            # "PX4 server already running for instance N"
            last = str(e)
            c.stop()
            children.remove(c)
            continue
        taken.add(n)
        return n
    raise RuntimeError(f"no free PX4 instance number 0..9 ({last or 'their UDP ports taken'})")


def _start_heading(f: Any, node: int) -> float:
    """Compass heading (deg) from a start node toward its nearest neighbour along the
    lattice (the rover stands facing along a lane, not across the rows)."""
    x0, y0 = (float(v) for v in f.xy_m[node])
    best, hdg = math.inf, 0.0
    for x, y in f.xy_m:
        dx, dy = float(x) - x0, float(y) - y0
        d = math.hypot(dx, dy)
        if 1e-6 < d < best and min(abs(dx), abs(dy)) < 1e-6:
            best, hdg = d, math.degrees(math.atan2(dx, dy)) % 360.0
    return hdg


def _start_sitl_rovers(args: argparse.Namespace, f: Any, out: Path, logs: Path, z_ep: str,
                       k: float, children: list[_Child], say: Any) -> list[_Child]:
    """One SITL rover per UGV (ArduRover or the PX4 SIH Ackermann rover, by
    ``--sitl-autopilot``), homed on its start node, and its bridge; returns the bridges (the
    caller waits for their READY)."""
    aps = sitl_autopilots(args.sitl_autopilot)
    model = args.sitl_model
    d = sitl_dir(args.sitl) if "ardupilot" in aps else None
    defaults = [] if d is None else [str(d / "rover.parm")]
    if d is not None and model == "rover-skid":
        if not (d / "rover-skid.parm").is_file():
            raise InputError("--sitl", str(d), "no rover-skid.parm for --sitl-model rover-skid")
        defaults.append(str(d / "rover-skid.parm"))
    px4_d = px4_sitl_dir(args.sitl) if "px4" in aps else None
    ardu = iter(sitl_instances(aps.count("ardupilot")) if d is not None else [])
    px4_taken: set[int] = set()
    bridges = []
    for u, s, ap in zip(_UGVS, _STARTS, aps, strict=True):
        wd = out / "sitl" / u
        wd.mkdir(parents=True, exist_ok=True)
        lat, lon = (float(v) for v in f.frame.to_geodetic(*f.xy_m[s]))
        hdg = _start_heading(f, s)
        if px4_d is not None and ap == "px4":
            n = _start_px4(u, px4_d, wd, lat, lon, k, px4_taken, logs, children)
            # SIH has no initial-heading parameter (SIH_LOC_LAT0/LON0/H0 only): the rover
            # starts facing north, along the lattice line through the start nodes
            say(f"{u}: PX4 SIH Ackermann rover (airframe {_PX4_AIRFRAME}) instance {n} in {wd}, "
                f"home on node {s} ({lat:.7f}, {lon:.7f}, facing north); MAVLink onboard "
                f"udp 127.0.0.1:{14540 + n} (bridge), GCS udp 127.0.0.1:{18570 + n} (free for "
                "a ground station)")
            link = [f"udpin:127.0.0.1:{14540 + n}", "--turn-radius-m", "auto"]
        else:
            assert d is not None
            n = next(ardu)
            parm = wd / "fieldgw.parm"
            parm.write_text("".join(f"{name} {v}\n" for name, v in _SITL_PARAMS.items()),
                            encoding="utf-8")
            # eeprom.bin and logs/ go to its working directory; --serial0 tcp:0: boot without
            # waiting for a client (the bridge connects when it is up and reconnects until then)
            c = _Child(f"{u} SITL", [str(d / "ardurover"), "-S", "--model", model, "--speedup",
                                     f"{k:g}", "--defaults", ",".join([*defaults, str(parm)]),
                                     f"-I{n}", "--sysid", "1",
                                     "--home", f"{lat:.9f},{lon:.9f},0,{hdg:.0f}",
                                     "--wipe", "--serial0", "tcp:0"],
                       logs / f"{u}-sitl.log", cwd=wd)
            children.append(c)
            say(f"{u}: ArduRover SITL ({model}) instance {n} in {wd}, home on node {s} "
                f"({lat:.7f}, {lon:.7f}, heading {hdg:.0f}); MAVLink SERIAL0 tcp:127.0.0.1:"
                f"{5760 + 10 * n} (bridge), SERIAL1 tcp:127.0.0.1:{5762 + 10 * n} (free for a "
                "ground station)")
            # the turning radius read from the autopilot: 0 for rover-skid (it pivots),
            # TURN_RADIUS (0.9 m) for the car-like rover, whose 90-degree turns are refused
            link = [f"tcp:127.0.0.1:{5760 + 10 * n}", "--turn-radius-m", "auto",
                    "--stop-overshoot-m", f"{_SITL_OVERSHOOT_M:g}"]
        b = _Child(f"{u} bridge", [sys.executable, "-m", "gateway", "ugv-bridge", "--ugv", u,
                                   "--field-id", "demo", "--mavlink", *link,
                                   "--zenoh-connect", z_ep,
                                   "--speed-mps", f"{_SITL_SPEED_MPS:g}",
                                   "--arrive-m", f"{_SITL_ARRIVE_M:g}",
                                   # the rover's clock runs K times faster: its GCS failsafe
                                   # sees K times fewer heartbeats; states as often per metre
                                   "--heartbeat-hz", f"{min(50.0, max(1.0, 2 * k)):g}",
                                   "--state-hz", f"{min(50.0, 10 * k):g}",
                                   "--ready-timeout-s", f"{30 + 120 / k:g}"],
                   logs / f"{u}-bridge.log")
        children.append(b)
        bridges.append(b)
    return bridges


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
    if args.sitl is not None:
        k = args.sitl_speedup
        if not (math.isfinite(k) and 0 < k <= 50):
            raise InputError("--sitl-speedup", "", f"must be > 0 and <= 50, not {k}")
        if args.speedup is not None and args.speedup != k:
            raise InputError("--speedup", "", f"with --sitl the demo's clock is SITL's: give "
                                              f"--sitl-speedup {args.speedup:g} instead")
        if args.survey:
            raise InputError("--sitl", "", "not with --survey (the rovers start on the "
                                           "field file's start nodes)")
        if args.secure:
            raise InputError("--sitl", "", "not with --secure yet")
        aps = sitl_autopilots(args.sitl_autopilot)  # fails early (exit 2): a bad list,
        if "ardupilot" in aps:                      # no firmware
            sitl_dir(args.sitl)
        if "px4" in aps:
            px4_sitl_dir(args.sitl)
            if k != 1 and shutil.which("bc") is None:
                raise InputError("--sitl-speedup", "", "PX4_SIM_SPEED_FACTOR needs bc "
                                                       "(apt install bc), or give 1")
        args.speedup = k
        if args.timeout is None:
            args.timeout = 60.0 + 600.0 / k
    if args.speedup is None:
        args.speedup = 6.0
    if args.timeout is None:
        args.timeout = 110.0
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
ugv_turn_rate_dps = {(90.0 if args.sitl is None else _SITL_TURN_RATE_DPS) * args.speedup}
max_duration_s = {args.timeout}
{"" if args.sitl is None else f"ugv_join_timeout_s = {min(600.0, 20 + 120 / args.speedup):g}"}
obstacle_ttl_s = {max(3.0 / args.speedup, 0.6)}
max_obstacle_speed_mps = {15.0 * args.speedup}
replan_period_s = 0.2
{"" if args.sitl is None else f"ugv_accel_mps2 = {_SITL_ACCEL_MPS2 * args.speedup ** 2:g}"}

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
        if args.sitl is not None:
            ugv_children = _start_sitl_rovers(args, f, out, logs, z_ep, args.speedup,
                                              children, say)
        for u, s in zip(_UGVS, _STARTS, strict=True):
            if args.sitl is not None:
                break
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
            # SITL: GPS fix and EKF first (about 45 s of the rover's clock), then GUIDED, ARM
            c.wait_line("READY", 30 if args.sitl is None else 60 + 120 / args.speedup)
        say("3 mock UGVs up; starting the mock UAV" if args.sitl is None else
            f"3 SITL rovers ready ({args.sitl_autopilot}: armed, GUIDED / PX4 Hold; speedup "
            f"{args.speedup:g}); starting the mock UAV")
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
            # (the gateway ends the mission itself after max_duration_s = --timeout, counted
            # from its own start of the mission, which real rovers' first plan delays: measured
            # up to 20 s after the UAV flew; the RESULT comes then)
            line = view.wait_result(gw, args.timeout + (0 if args.sitl is None else 60))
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
