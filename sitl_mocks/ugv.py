"""A mock UGV: a real Zenoh participant with a unicycle model that drives to its waypoints.

It declares its liveliness token ``fieldgw/<field>/ugv/<ugv>/alive``, subscribes to its
waypoint key and publishes its state at 10 Hz (:class:`adapters.ugv_link.UgvEndpoint`). Each
waypoint (the next node, one edge away) is driven to along the straight line: the UGV first
turns in place at ``turn_rate_dps`` until it faces the target, then drives at ``speed_mps``.
On arrival it reports ``node`` = the waypoint's node and status ``idle``; ``hold=true`` stops
it (status ``holding``), on a stand-off point beside its node if the hold names one.

It watches the gateway's liveliness token ``fieldgw/<field>/gateway/alive``: when it drops
(the gateway closed its link, or froze or lost the network for longer than its lease), the
UGV stops *at once*, where it is, even between nodes, and reports ``holding``. It does not
finish its edge: the gateway alone watches the machinery and the UGVs' refuges, and an edge
that was safe when sent may not be by the time the UGV reaches its end. It drives again only
on the next waypoint it receives (a returning gateway sends one, or sends the last one
again). See docs/zenoh.md. Positions are driven in the field's ENU frame when a field is known
(so ``x_m``/``y_m`` are reported in the gateway's frame), else in a frame at the start point;
targets are taken from the waypoint's lat/lon.

Fault switches (:class:`Faults`): freeze (the whole process stops itself with SIGSTOP, the
socket stays open, nothing is sent, not even zenoh keep-alives: the gateway notices after the
lease), die (SIGKILL itself: no goodbye), slow (drive ``slow_factor`` times slower), noise
(Gaussian noise of ``position_noise_m`` on the reported position).
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import signal
import threading
import time
from dataclasses import dataclass

import numpy as np

from adapters.ugv_link import UgvEndpoint
from adapters.zenoh_payloads import UgvState, Waypoint
from planner.field import Field
from planner.geo import LocalFrame

__all__ = ["Unicycle", "Faults", "MockUgv"]

_ARRIVE_M = 1e-3
#: a hold whose point is at most this far from where the UGV stands on its node is a
#: stand-off, driven to (docs/zenoh.md "Waypoint"); farther, it holds where it is
_STANDOFF_MAX_M = 0.5
_FACING_RAD = math.radians(1.0)


def _wrap(a: float) -> float:
    """An angle in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


@dataclass
class Unicycle:
    """A unicycle that turns in place toward its target, then drives the straight line to it.

    Attributes
    ----------
    x_m, y_m : float
        Position, ENU metres.
    yaw_rad : float
        Heading as an ENU angle (0 east, counter-clockwise).
    speed_mps, turn_rate_dps : float
        Cruise speed and turn rate.
    target : tuple of float or None
        Where it drives to.

    Examples
    --------
    >>> u = Unicycle(0.0, 0.0, speed_mps=1.0, turn_rate_dps=90.0)
    >>> u.target = (1.0, 0.0)
    >>> for _ in range(20):
    ...     _ = u.step(0.1)
    >>> round(u.x_m, 6), u.target is None
    (1.0, True)
    """

    x_m: float
    y_m: float
    yaw_rad: float = math.pi / 2
    speed_mps: float = 1.0
    turn_rate_dps: float = 90.0
    target: tuple[float, float] | None = None
    v_mps: float = 0.0

    @property
    def heading_deg(self) -> float:
        """Compass heading: degrees clockwise from north, in [0, 360)."""
        return (90.0 - math.degrees(self.yaw_rad)) % 360.0

    def step(self, dt_s: float) -> bool:
        """Advance ``dt_s`` seconds; True if the target was reached in this step."""
        self.v_mps = 0.0
        if self.target is None:
            return False
        tx, ty = self.target
        dx, dy = tx - self.x_m, ty - self.y_m
        dist = math.hypot(dx, dy)
        if dist <= _ARRIVE_M:
            self.x_m, self.y_m, self.target = tx, ty, None
            return True
        err = _wrap(math.atan2(dy, dx) - self.yaw_rad)
        max_turn = math.radians(self.turn_rate_dps) * dt_s
        if abs(err) > _FACING_RAD:
            turn = max(-max_turn, min(max_turn, err))
            self.yaw_rad = _wrap(self.yaw_rad + turn)
            if abs(err - turn) > _FACING_RAD:
                return False   # still turning in place
            t_used = abs(turn) / math.radians(self.turn_rate_dps) if self.turn_rate_dps else 0.0
            dt_s = max(0.0, dt_s - t_used)
        run = self.speed_mps * dt_s
        if run >= dist - _ARRIVE_M:
            self.x_m, self.y_m, self.target = tx, ty, None
            self.v_mps = dist / dt_s if dt_s > 0 else 0.0
            return True
        # along the line to the target, not along the heading: the path stays on the edge
        self.x_m += dx / dist * run
        self.y_m += dy / dist * run
        self.v_mps = self.speed_mps
        return False


@dataclass(frozen=True)
class Faults:
    """Fault switches of the mock (all off by default).

    Attributes
    ----------
    freeze_after_s : float or None
        SIGSTOP the own process after this many seconds (an external SIGCONT resumes it).
    die_after_s : float or None
        SIGKILL the own process after this many seconds.
    slow_factor : float
        Drive this many times slower (>= 1).
    position_noise_m : float
        Standard deviation of Gaussian noise on the reported x and y.
    """

    freeze_after_s: float | None = None
    die_after_s: float | None = None
    slow_factor: float = 1.0
    position_noise_m: float = 0.0


@dataclass
class MockUgv:
    """The mock vehicle: a :class:`Unicycle` driven by waypoints from a :class:`UgvEndpoint`.

    Parameters
    ----------
    ugv, field_id : str
    frame : LocalFrame
        The frame positions are driven in.
    start_xy_m : tuple of float
    start_node : int or None
    field : Field or None
        When given, ``x_m``/``y_m`` are reported and arrival nodes checked against it.
    speed_mps, turn_rate_dps : float
    rate_hz : float
        State reports per second.
    faults : Faults
    seed : int or None
        Seed of the position noise.
    """

    ugv: str
    field_id: str
    frame: LocalFrame
    start_xy_m: tuple[float, float]
    start_node: int | None = None
    field: Field | None = None
    speed_mps: float = 1.0
    turn_rate_dps: float = 90.0
    rate_hz: float = 10.0
    faults: Faults = Faults()
    seed: int | None = None
    _lock: threading.Lock = dataclasses.field(default_factory=threading.Lock, init=False, repr=False)
    _pending: list[Waypoint | None] = dataclasses.field(default_factory=list, init=False, repr=False)
    _stop: threading.Event = dataclasses.field(default_factory=threading.Event, init=False, repr=False)

    def __post_init__(self) -> None:
        speed = self.speed_mps / max(self.faults.slow_factor, 1e-9)
        self.model = Unicycle(self.start_xy_m[0], self.start_xy_m[1], speed_mps=speed,
                              turn_rate_dps=self.turn_rate_dps)
        self.node: int | None = self.start_node
        self.status = "idle"
        self.target_node: int | None = None
        self.waypoints_taken = 0
        self.gateway_holds = 0
        self._rng = random.Random(self.seed)

    def on_waypoint(self, wp: Waypoint) -> None:
        """Queue a waypoint (called on a zenoh thread)."""
        with self._lock:
            self._pending.append(wp)

    def on_gateway(self, alive: bool) -> None:
        """The gateway's token appeared or dropped (called on a zenoh thread): queue a hold
        when it dropped."""
        if not alive:
            with self._lock:
                self._pending.append(None)

    def _apply(self, wp: Waypoint | None) -> None:
        if wp is None:     # the gateway is gone: stop where we are
            self.gateway_holds += 1
            self.model.target = None
            self.target_node = None
            self.status = "holding"
            return
        self.waypoints_taken += 1
        if wp.hold:
            self.model.target = None
            self.target_node = None
            self.status = "holding"
            x, y = self.frame.to_enu(wp.lat, wp.lon)
            off = math.hypot(float(x) - self.model.x_m, float(y) - self.model.y_m)
            if self.node == wp.node and _ARRIVE_M < off <= _STANDOFF_MAX_M:
                # a stand-off beside the node it stands on (docs/zenoh.md "Waypoint"): it
                # drives there and holds, still on its node
                self.model.target = (float(x), float(y))
            return
        x, y = self.frame.to_enu(wp.lat, wp.lon)
        tx, ty = float(x), float(y)
        if math.hypot(tx - self.model.x_m, ty - self.model.y_m) <= _ARRIVE_M:
            self.model.target, self.target_node = None, None
            self.node, self.status = wp.node, "idle"
            return
        self.model.target = (tx, ty)
        self.target_node = wp.node
        self.node = None
        self.status = "driving"

    def tick(self, dt_s: float) -> None:
        """Take queued waypoints and advance the model by ``dt_s``."""
        with self._lock:
            pending, self._pending = self._pending, []
        for wp in pending:
            self._apply(wp)
        if self.model.step(dt_s) and self.status != "holding":
            self.node, self.target_node = self.target_node, None
            self.status = "idle"

    def state(self, t_ns: int) -> UgvState:
        """The state report (noisy if so configured)."""
        x, y = self.model.x_m, self.model.y_m
        sigma = self.faults.position_noise_m
        if sigma > 0:
            x += self._rng.gauss(0.0, sigma)
            y += self._rng.gauss(0.0, sigma)
        lat, lon = self.frame.to_geodetic(x, y)
        in_field = self.field is not None
        return UgvState(t_ns=t_ns, lat=float(np.asarray(lat)), lon=float(np.asarray(lon)),
                        heading_deg=round(self.model.heading_deg, 6),
                        speed_mps=round(self.model.v_mps, 6),
                        node=self.node, status=self.status,
                        x_m=round(x, 4) if in_field else None,
                        y_m=round(y, 4) if in_field else None, ugv=self.ugv)

    def stop(self) -> None:
        """Make :meth:`run` return."""
        self._stop.set()

    def run(self, endpoint: UgvEndpoint) -> None:
        """Tick and report at ``rate_hz`` until :meth:`stop`, applying the fault switches."""
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        nxt = t0
        last = t0
        while not self._stop.is_set():
            now = time.monotonic()
            f = self.faults
            if f.die_after_s is not None and now - t0 >= f.die_after_s:
                print(f"DIE {self.ugv}", flush=True)
                os.kill(os.getpid(), signal.SIGKILL)
            if f.freeze_after_s is not None and now - t0 >= f.freeze_after_s:
                print(f"FREEZE {self.ugv}", flush=True)
                os.kill(os.getpid(), signal.SIGSTOP)
                # resumed by SIGCONT: carry on as if nothing happened
                self.faults = Faults(None, f.die_after_s, f.slow_factor, f.position_noise_m)
                now = last = time.monotonic()
            self.tick(min(now - last, 1.0))
            last = now
            endpoint.publish_state(self.state(time.time_ns()))
            nxt += period
            delay = nxt - time.monotonic()
            if delay < -period:   # fell behind (stopped, loaded machine): do not burst
                nxt = time.monotonic()
                delay = 0.0
            self._stop.wait(max(0.0, delay))
