"""How a PX4 rover holds: Hold (AUTO.LOITER) against a zero velocity in OFFBOARD.

    python bench/px4_hold.py [--sitl DIR] [--speed-factor K] [--hold-s S] [--methods loiter,vel0]

For each method, a fresh PX4 SIH Ackermann rover (``../shared/px4-sitl-rover/`` or
``$FIELDGW_SITL_DIR``, airframe 10045, a free instance number 0..9) is armed, driven north
in OFFBOARD toward a point 4 m ahead at ``RO_SPEED_LIM`` 1 m/s and, 2.5 m along, held:

- ``loiter``: ``DO_SET_MODE`` AUTO.LOITER (PX4's Hold), as ``fieldgw ugv-bridge`` does when the
  gateway is gone;
- ``vel0``: a zero velocity streamed in OFFBOARD (``SET_POSITION_TARGET_GLOBAL_INT``, velocity
  only), as the bridge does for a hold the gateway sends (docs/rover-bridge.md "Driving").

Printed per method, from the autopilot's own ``GLOBAL_POSITION_INT`` over ``--hold-s`` seconds
of the rover's clock: metres driven after the hold (steps while its reported speed is above
0.3 m/s), how far it went from where it stopped, and its mode at the end. Measured (Dec 2026,
idle 2-core machine): speed factor 1, 60 s: Hold drove 44 m, up to 1.7 m about its point;
speed factor 5, 100 s: Hold 124 m (ending 115 m away), the zero velocity within 0.5 m.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pymavlink import mavutil  # noqa: E402

from gateway.cli.demo import px4_bindir, px4_ports, px4_sitl_dir  # noqa: E402
from planner.geo import LocalFrame  # noqa: E402

HOME = (52.0, 5.0)
_POSITION_ONLY, _VELOCITY_ONLY = 0x0DF8, 0x0DC7


def _free_instance() -> int:
    import socket

    for n in random.sample(range(10), 10):
        ok = True
        for port in px4_ports(n):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    ok = False
        if ok and not Path(f"/tmp/px4_lock-{n}").exists():
            return n
    raise SystemExit("px4_hold: no free PX4 instance number 0..9")


def run(method: str, px4: Path, k: float, hold_s: float) -> dict[str, float | str]:
    """One rover, driven and held by ``method``; its figures."""
    n = _free_instance()
    wd = Path(tempfile.mkdtemp(prefix=f"px4hold-{method}-"))
    env = {**os.environ, "PX4_SYS_AUTOSTART": "10045", "PX4_PARAM_SDLOG_MODE": "-1",
           "PX4_HOME_LAT": str(HOME[0]), "PX4_HOME_LON": str(HOME[1]), "PX4_HOME_ALT": "0",
           "PX4_PARAM_RO_SPEED_LIM": "1.0"}
    if k != 1:
        env["PX4_SIM_SPEED_FACTOR"] = f"{k:g}"
    bindir = px4_bindir(px4 / "bin" / "px4", wd)
    with open(wd / "px4.log", "w") as log:
        p = subprocess.Popen([str(bindir / "px4"), "-d", "-i", str(n), "-w", str(wd),
                              str(px4 / "etc")], stdout=log, stderr=subprocess.STDOUT, env=env,
                             start_new_session=True)
    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + n}", source_system=245,
                                   source_component=190)
    mv, sysid, frame = mavutil.mavlink, n + 1, LocalFrame(*HOME)
    state: dict[str, object] = {"pos": None, "hb": None}

    def pump(t_s: float) -> None:
        end = time.monotonic() + t_s
        while time.monotonic() < end:
            x = m.recv_match(blocking=True, timeout=0.02)
            if x is None or x.get_srcSystem() != sysid:
                continue
            if x.get_type() == "GLOBAL_POSITION_INT" and x.lat:
                state["pos"] = x
            elif x.get_type() == "HEARTBEAT" and x.get_srcComponent() == 1:
                state["hb"] = x

    def xy() -> tuple[float, float]:
        q = state["pos"]
        x, y = frame.to_enu(q.lat / 1e7, q.lon / 1e7)  # type: ignore[attr-defined]
        return float(x), float(y)

    def setpoint(lat_i: int = 0, lon_i: int = 0, stop: bool = False) -> None:
        m.mav.set_position_target_global_int_send(
            0, sysid, 1, mv.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            _VELOCITY_ONLY if stop else _POSITION_ONLY, lat_i, lon_i, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    try:
        t0 = time.monotonic()
        while state["pos"] is None and time.monotonic() - t0 < 60:
            m.mav.command_long_send(sysid, 1, mv.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 1e5,
                                    0, 0, 0, 0, 0)
            pump(0.5)
        for _ in range(60):
            m.mav.command_long_send(sysid, 1, mv.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                    0, 0, 0, 0, 0, 0)
            pump(0.5)
            hb = state["hb"]
            if hb is not None and hb.base_mode & 128:  # type: ignore[attr-defined]
                break
        x0, y0 = xy()
        q = state["pos"]
        target = (int(q.lat + 4.0 / 111_320 * 1e7), int(q.lon))  # type: ignore[attr-defined]
        for _ in range(5):
            setpoint(*target)
            pump(0.1)
        m.mav.command_long_send(sysid, 1, mv.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        while xy()[1] - y0 < 2.5 and time.monotonic() - t0 < 120:
            setpoint(*target)
            pump(0.1)
        if method == "loiter":
            m.mav.command_long_send(sysid, 1, mv.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0)
        trace: list[tuple[float, float, float]] = []
        end = time.monotonic() + hold_s / k
        while time.monotonic() < end:
            if method == "vel0":
                setpoint(stop=True)
            pump(0.1)
            q = state["pos"]
            trace.append((*xy(), math.hypot(q.vx, q.vy) / 100))  # type: ignore[attr-defined]
        still = next((i for i, t in enumerate(trace) if t[2] < 0.1), len(trace) - 1)
        sx, sy = trace[still][:2]
        steps = zip(trace[still:-1], trace[still + 1:], strict=True)
        driven = sum(math.dist(a[:2], b[:2]) for a, b in steps if max(a[2], b[2]) > 0.3)
        far = max(math.dist((sx, sy), t[:2]) for t in trace[still:])
        hb = state["hb"]
        cm = int(hb.custom_mode) if hb is not None else 0  # type: ignore[attr-defined]
        return {"method": method, "driven_after_stop_m": round(driven, 2),
                "farthest_from_stop_m": round(far, 2), "mode": f"{cm >> 16 & 255}/{cm >> 24 & 255}"}
    finally:
        os.killpg(p.pid, 15)
        p.wait(10)
        m.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sitl", default="", help="the SITL folder (default $FIELDGW_SITL_DIR, else ../shared)")
    ap.add_argument("--speed-factor", type=float, default=1.0)
    ap.add_argument("--hold-s", type=float, default=60.0)
    ap.add_argument("--methods", default="loiter,vel0")
    a = ap.parse_args(argv)
    px4 = px4_sitl_dir(a.sitl or os.environ.get("FIELDGW_SITL_DIR", "") or str(ROOT.parent / "shared"))
    for method in a.methods.split(","):
        r = run(method, px4, a.speed_factor, a.hold_s)
        print(f"{method}: speed factor {a.speed_factor:g}, {a.hold_s:g} s held: driven "
              f"{r['driven_after_stop_m']} m after it stopped, at most "
              f"{r['farthest_from_stop_m']} m from there, mode {r['mode']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
