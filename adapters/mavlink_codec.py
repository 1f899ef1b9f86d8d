"""Sans-I/O MAVLink codec: datagrams or stream bytes in, domain events out; events out as frames.

Decoding (:class:`MavlinkDecoder`)
    The message table is pymavlink's, generated from the field dialect (CRC extras, ``struct``
    unpackers, field order) and the CRC is pymavlink's (fastcrc's MCRF4XX). The framing loop
    is our own (a regex finds start markers, then length, CRC, system id, signature): it
    unpacks only the messages the gateway uses, straight from the payload (no pymavlink
    message object per frame), and CRC-checks every other known message without decoding it.
    pymavlink's ``MAVLink.parse_char`` was the first design and was dropped for two measured
    reasons: on a bad CRC or bad incompat flags it skips the whole claimed length, so in a
    byte stream one stray 0xFD byte can swallow up to 280 bytes of good frames after it, and
    it needs its private state poked to reset at a datagram boundary.

    ``receive_datagram`` treats a datagram as a boundary: nothing carries over, so garbage or
    a truncated frame in one datagram never costs a frame of the next; inside a datagram, the
    bytes after a false start are rescanned. ``receive_stream`` (serial, TCP) keeps an
    incomplete frame for the next call and resynchronises after a bad frame at the byte
    after its start marker. A frame of an unknown message id (no CRC check possible) is
    believed only if another start marker or the end of the data follows it.

    Both return a list of events: a :class:`RawFrame` for every frame that is intact and
    authentic (CRC, system id, signature), followed by its domain event (``UavState``,
    ``ObstacleTrack``, ``TerrainPatch``, ``RowBox``, ``Hotspot``, ``LinkHealth``) if the
    values pass validation. Everything else is a counted rejection (:attr:`MavlinkDecoder.rejected`)
    with a rate-limited log line. Nothing raised by wire data escapes.

Encoding (:class:`MavlinkEncoder`)
    SI values and degrees in, complete MAVLink 2 frames out (signed when given a key); used by
    the mock UAV, the tests and the benchmark.

Who is heard: frames of the UAV's system id only (``uav_sysid``), from any of its components
(the autopilot, a companion computer, a camera). The UAV's own state (GLOBAL_POSITION_INT) is
taken from its autopilot component only (``autopilot_compid``, 1): another component's is
``wrong_compid`` (a companion or a camera that sends one would make the UAV jump between two
positions). Detections (ADSB_VEHICLE, CAMERA_TRACKING_GEO_STATUS, the field dialect) come from
any component. A HEARTBEAT of the autopilot brings the link up; one of another component keeps
an up link up, as any other authentic frame does, but does not bring it up.

Message ids in no known dialect (PX4 v1.16 sends LINK_NODE_STATUS 8, TIME_ESTIMATE_TO_TARGET
380, EVENT 410, CURRENT_EVENT_SEQUENCE 411, CURRENT_MODE 436; ArduPilot its ardupilotmega
messages) are counted (``unknown_msgid``, and by id in :attr:`MavlinkDecoder.unknown_ids`) and
skipped; each new id is logged once, at INFO, since a real autopilot sends them all the time.

Rejection reasons: ``garbage`` (bytes that are no frame), ``truncated`` (a datagram ends inside
a frame), ``bad_crc``, ``unknown_msgid``, ``wrong_sysid``, ``wrong_compid``, ``unsigned``,
``bad_signature``,
``replay``, ``nan`` (a NaN or infinite value), ``out_of_range``, ``too_fast``,
``outside_field``, ``not_obstacle`` (ADSB traffic of another emitter type), ``not_tracking``
(camera not in active tracking), ``bad_radius`` (a disc of radius 0 or less),
``too_large`` (a disc larger than the field's extent), ``bad_weight`` (a hotspot weight not in
(0, :data:`MAX_HOTSPOT_WEIGHT`]), ``too_many_ids`` (a new patch or hotspot id beyond
``max_patches`` / ``max_hotspots``). docs/mavlink.md lists them for integrators.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import msgspec

from adapters.errors import EncodeError
from adapters.events import (
    Hotspot,
    LinkHealth,
    ObstacleTrack,
    RowBox,
    SurveyStatus,
    TerrainPatch,
    UavState,
)
from adapters.mavlink_dialect import (
    MSG_FIELD_HOTSPOT,
    MSG_FIELD_ROW_BOX,
    MSG_FIELD_TERRAIN_PATCH,
    load_dialect,
)
from adapters.mavlink_signing import SignatureVerifier, enable_outgoing_signing
from adapters.tracks import LinkMonitor
from planner.geo import LocalFrame

__all__ = ["MavlinkDecoder", "MavlinkEncoder", "RawFrame", "FastEnu", "REASONS",
           "field_bounds_of", "MSG_HEARTBEAT", "MSG_GLOBAL_POSITION_INT", "MSG_ADSB_VEHICLE",
           "MSG_CAMERA_TRACKING_GEO_STATUS", "MSG_FIELD_TERRAIN_PATCH", "MSG_FIELD_ROW_BOX",
           "MSG_FIELD_HOTSPOT", "MSG_FIELD_SURVEY_STATUS", "ADSB_EMITTER_SERVICE_SURFACE",
           "ADSB_EMITTER_POINT_OBSTACLE",
           "MAX_HOTSPOT_WEIGHT", "DEFAULT_MAX_IDS", "field_extent_m", "encode_heartbeat", "HeartbeatEncoder",
           "MAV_TYPE_GCS", "MAV_TYPE_ONBOARD_CONTROLLER", "MAV_AUTOPILOT_INVALID", "AUTOPILOT_COMPID",
           "GATEWAY_SYSID", "GATEWAY_COMPID"]

log = logging.getLogger(__name__)

MSG_HEARTBEAT = 0
MSG_GLOBAL_POSITION_INT = 33
MSG_ADSB_VEHICLE = 246
MSG_CAMERA_TRACKING_GEO_STATUS = 276
MSG_FIELD_SURVEY_STATUS = 52503      # adapters/dialect/field.xml (survey owner)

ADSB_EMITTER_SERVICE_SURFACE = 18
ADSB_EMITTER_POINT_OBSTACLE = 19
_ADSB_FLAGS_VALID_COORDS = 1
_ADSB_FLAGS_VALID_HEADING = 4
_ADSB_FLAGS_VALID_VELOCITY = 8
_ADSB_ALTITUDE_TYPE_GEOMETRIC = 1
_CAMERA_TRACKING_STATUS_ACTIVE = 1

REASONS = ("garbage", "truncated", "bad_crc", "unknown_msgid", "wrong_sysid", "wrong_compid",
           "unsigned",
           "bad_signature", "replay", "nan", "out_of_range", "too_fast", "outside_field",
           "not_obstacle", "not_tracking", "bad_radius", "too_large", "bad_weight",
           "too_many_ids")

_MAX_DEGE7_LAT = 900_000_000
_MAX_DEGE7_LON = 1_800_000_000
_MAX_SEVERITY = 50.0
_MAX_RADIUS_M = 10_000.0          # discs with no field bounds to measure them by
#: The largest hotspot weight accepted (field interest weights are O(1); a weight of 1e30
#: drowns every other node's phi in rounding, so the planner sees only that hotspot).
MAX_HOTSPOT_WEIGHT = 1000.0
#: Distinct terrain-patch ids and hotspot ids accepted per mission (each), by default.
DEFAULT_MAX_IDS = 64
_MAX_UAV_SPEED_MPS = 100.0
_LOG_INTERVAL_S = 5.0
#: MAV_COMP_ID_AUTOPILOT1: the component ArduPilot and PX4 send their own telemetry from.
AUTOPILOT_COMPID = 1
#: Distinct unknown message ids counted one by one (and logged once each); the rest are
#: counted under -1 (a sender of random ids must not grow the table).
_MAX_UNKNOWN_IDS = 64


def _crc16_slow(data: Any, initial: int | None = None) -> int:
    """CRC-16/MCRF4XX (the X.25 CRC of MAVLink), when fastcrc is missing."""
    acc = 0xFFFF if initial is None else initial
    for b in data:
        tmp = b ^ (acc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        acc = (acc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
    return acc


_crc16: Callable[..., int]
try:
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # pragma: no cover - fastcrc is a pymavlink dependency
    _crc16 = _crc16_slow


class RawFrame(msgspec.Struct, frozen=True, tag=True):
    """One intact, authentic MAVLink frame as received (for the ``/mavlink/in`` recording)."""

    t_ns: int
    msgid: int
    sysid: int
    compid: int
    data: bytes


# --------------------------------------------------------------------------------------------
# geodesy


class FastEnu:
    """WGS84 lat/lon to the ENU metres of a :class:`LocalFrame`, with no numpy per call.

    The same formulas as pymap3d's ``geodetic2enu`` (geodetic to ECEF, then rotated about the
    origin), about 5x faster for scalars; agrees with :meth:`LocalFrame.to_enu` to well under a
    millimetre. Points are taken at the frame's origin height unless given one.
    """

    _A = 6378137.0
    _F = 1 / 298.257223563
    _E2 = _F * (2 - _F)

    def __init__(self, frame: LocalFrame) -> None:
        self.frame = frame
        lat0, lon0 = math.radians(frame.lat0_deg), math.radians(frame.lon0_deg)
        self._slat0, self._clat0 = math.sin(lat0), math.cos(lat0)
        self._slon0, self._clon0 = math.sin(lon0), math.cos(lon0)
        self._h0 = frame.alt0_m
        self._x0, self._y0, self._z0 = self._ecef(frame.lat0_deg, frame.lon0_deg, frame.alt0_m)

    def _ecef(self, lat_deg: float, lon_deg: float, h_m: float) -> tuple[float, float, float]:
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        slat, clat = math.sin(lat), math.cos(lat)
        n = self._A / math.sqrt(1 - self._E2 * slat * slat)
        return ((n + h_m) * clat * math.cos(lon), (n + h_m) * clat * math.sin(lon),
                (n * (1 - self._E2) + h_m) * slat)

    def enu(self, lat_deg: float, lon_deg: float, h_m: float | None = None
            ) -> tuple[float, float, float]:
        """East, north, up metres of a point (height defaults to the origin's)."""
        x, y, z = self._ecef(lat_deg, lon_deg, self._h0 if h_m is None else h_m)
        dx, dy, dz = x - self._x0, y - self._y0, z - self._z0
        t = self._clon0 * dx + self._slon0 * dy
        e = -self._slon0 * dx + self._clon0 * dy
        n = -self._slat0 * t + self._clat0 * dz
        u = self._clat0 * t + self._slat0 * dz
        return e, n, u

    def xy(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """East and north metres of a point at the origin's height."""
        e, n, _u = self.enu(lat_deg, lon_deg)
        return e, n


def field_bounds_of(xy_m: Any) -> tuple[float, float, float, float]:
    """``(xmin, ymin, xmax, ymax)`` of an (N, 2) array of field points (e.g. ``Field.xy_m``)."""
    xs = [float(p[0]) for p in xy_m]
    ys = [float(p[1]) for p in xy_m]
    return (min(xs), min(ys), max(xs), max(ys))


def field_extent_m(bounds: tuple[float, float, float, float] | None, margin_m: float) -> float:
    """The largest disc radius that means anything for a field: the diagonal of its extent
    grown by the margin on every side (a disc centred anywhere the decoder accepts, with this
    radius, already covers every node). 10 km with no bounds."""
    if bounds is None:
        return _MAX_RADIUS_M
    return math.hypot(bounds[2] - bounds[0] + 2 * margin_m, bounds[3] - bounds[1] + 2 * margin_m)


# --------------------------------------------------------------------------------------------
# decoding


class _Reject(Exception):
    """Internal: a frame's values are rejected (never leaves this module)."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail


class _RateLimitedLog:
    """One log line per reason and interval; the lines in between are counted, not lost."""

    def __init__(self, clock: Callable[[], int], interval_s: float = _LOG_INTERVAL_S) -> None:
        self._clock = clock
        self._interval_ns = int(interval_s * 1e9)
        self._last: dict[str, int] = {}
        self._suppressed: Counter[str] = Counter()

    def __call__(self, reason: str, detail: str) -> None:
        now = self._clock()
        last = self._last.get(reason)
        if last is not None and now - last < self._interval_ns:
            self._suppressed[reason] += 1
            return
        self._last[reason] = now
        more = self._suppressed.pop(reason, 0)
        log.warning("MAVLink frame rejected (%s): %s%s", reason, detail,
                    f" (+{more} more since the last line)" if more else "")


_MAGIC = re.compile(b"[\xfd\xfe]")   # MAVLink 2 and MAVLink 1 start markers


class MavlinkDecoder:
    """Sans-I/O decoder of the UAV's MAVLink traffic (see the module docstring).

    Parameters
    ----------
    frame : LocalFrame
        The field's ENU frame; every position is converted into it.
    uav_sysid : int
        The only system id accepted; frames of others are counted as ``wrong_sysid``.
    autopilot_compid : int
        The UAV's autopilot component (1, MAV_COMP_ID_AUTOPILOT1, as ArduPilot and PX4 use):
        its GLOBAL_POSITION_INT is the UAV's state and its HEARTBEAT brings the link up.
        Another component's GLOBAL_POSITION_INT is ``wrong_compid``. 0: any component.
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key. When set, unsigned frames are rejected (``unsigned``),
        as are wrongly signed (``bad_signature``) and replayed ones (``replay``).
    field_bounds : (xmin, ymin, xmax, ymax), optional
        The field's extent in ENU metres (:func:`field_bounds_of`). Detections further than
        ``field_margin_m`` outside it are rejected (``outside_field``); the UAV itself further
        than ``uav_range_m``. None (rows coming from the UAV) disables the check.
    field_margin_m, uav_range_m : float
        See ``field_bounds``.
    max_obstacle_speed_mps : float
        Faster obstacle reports are rejected (``too_fast``).
    uav_timeout_s : float
        Link lost after this long without a HEARTBEAT or any other frame of the UAV (see
        :meth:`tick`).
    clock : callable, optional
        Monotonic ns clock for the rate-limited log lines (default ``time.monotonic_ns``).
    emit_raw : bool
        Emit a :class:`RawFrame` for every accepted frame (the gateway records them).
    max_patches, max_hotspots : int
        Distinct ``FIELD_TERRAIN_PATCH`` / ``FIELD_HOTSPOT`` ids accepted (64 each); a new id
        beyond is rejected (``too_many_ids``), repeats of a held id are not.

    Examples
    --------
    >>> from planner.geo import LocalFrame
    >>> enc = MavlinkEncoder(sysid=1)
    >>> dec = MavlinkDecoder(LocalFrame(38.5, -121.7), uav_sysid=1)
    >>> [type(e).__name__ for e in dec.receive_datagram(enc.heartbeat(), 0)]
    ['RawFrame', 'LinkHealth']
    >>> dec.receive_datagram(b"\\xfd\\x09garbage", 1)
    []
    >>> dec.rejected["garbage"]
    1
    """

    def __init__(self, frame: LocalFrame, uav_sysid: int = 1, signing_key: bytes | None = None,
                 field_bounds: tuple[float, float, float, float] | None = None,
                 field_margin_m: float = 50.0, uav_range_m: float = 5000.0,
                 max_obstacle_speed_mps: float = 15.0, uav_timeout_s: float = 5.0,
                 clock: Callable[[], int] | None = None, emit_raw: bool = True,
                 max_patches: int = DEFAULT_MAX_IDS, max_hotspots: int = DEFAULT_MAX_IDS,
                 autopilot_compid: int = AUTOPILOT_COMPID) -> None:
        self._dialect = load_dialect()
        self.autopilot_compid = int(autopilot_compid)
        self.frame = frame
        self._enu = FastEnu(frame)
        self.uav_sysid = int(uav_sysid)
        self._verifier = SignatureVerifier(signing_key) if signing_key is not None else None
        self._bounds = field_bounds
        self._margin_m = float(field_margin_m)
        #: The largest disc radius accepted (:func:`field_extent_m`); larger is ``too_large``.
        self.max_radius_m = field_extent_m(field_bounds, self._margin_m)
        self._uav_range_m = float(uav_range_m)
        self._max_speed = float(max_obstacle_speed_mps)
        self.link = LinkMonitor(uav_timeout_s)
        # the detector: a component other than the autopilot that sends detections (a
        # companion computer); its silence counts as the link's (see tick)
        self._heard_by_comp: dict[int, int] = {}
        self._detectors: set[int] = set()
        self._detector_down: int | None = None
        self._up_emitted = False          # the link state the events last said
        self._emit_raw = emit_raw
        self._max_patches, self._max_hotspots = int(max_patches), int(max_hotspots)
        self._patch_ids: set[int] = set()
        self._hotspot_ids: set[int] = set()
        self._log = _RateLimitedLog(clock or time.monotonic_ns)
        #: Rejections by reason.
        self.rejected: Counter[str] = Counter()
        #: Frames accepted (intact, from the UAV, authentic), by message id.
        self.accepted: Counter[int] = Counter()
        #: Frames of message ids in no known dialect, by id (at most 64 ids; the rest under -1).
        self.unknown_ids: Counter[int] = Counter()
        self._out: list[Any] = []
        self._t_ns = 0
        handlers: dict[int, Callable[[tuple[Any, ...], int, int], Any]] = {
            MSG_HEARTBEAT: self._heartbeat,
            MSG_GLOBAL_POSITION_INT: self._global_position_int,
            MSG_ADSB_VEHICLE: self._adsb_vehicle,
            MSG_CAMERA_TRACKING_GEO_STATUS: self._camera_tracking,
            MSG_FIELD_TERRAIN_PATCH: self._terrain_patch,
            MSG_FIELD_ROW_BOX: self._row_box,
            MSG_FIELD_HOTSPOT: self._hotspot,
            MSG_FIELD_SURVEY_STATUS: self._survey_status,
        }
        # msgid -> (crc extra byte, unpack, payload size, handler or None)
        self._specs: dict[int, tuple[bytes, Any, int, Any]] = {}
        self._idx: dict[int, dict[str, int]] = {}
        for msgid, cls in self._dialect.mavlink_map.items():
            h = handlers.get(msgid)
            self._specs[msgid] = (bytes((cls.crc_extra,)), cls.unpacker.unpack,
                                  cls.unpacker.size, h)
            if h is not None:
                self._idx[msgid] = _flat_index(cls)
        i = self._idx
        g = i[MSG_GLOBAL_POSITION_INT]
        self._gpi = tuple(g[k] for k in ("lat", "lon", "alt", "vx", "vy", "vz", "hdg"))
        a = i[MSG_ADSB_VEHICLE]
        self._adsb = tuple(a[k] for k in ("ICAO_address", "lat", "lon", "heading",
                                          "hor_velocity", "flags", "emitter_type"))
        c = i[MSG_CAMERA_TRACKING_GEO_STATUS]
        self._cam = tuple(c[k] for k in ("tracking_status", "lat", "lon", "vel_n", "vel_e",
                                         "camera_device_id"))
        self._pending = b""          # stream bytes of an incomplete frame
        self._in_garbage = False

    # ---------------------------------------------------------------- public API

    def receive_datagram(self, data: bytes | bytearray | memoryview, t_ns: int) -> list[Any]:
        """Decode one UDP datagram (a boundary: nothing carries over to the next).

        Parameters
        ----------
        data : bytes
            The datagram.
        t_ns : int
            Its receive time (ns); the events carry it.

        Returns
        -------
        list
            ``RawFrame`` and domain events, in wire order.
        """
        out: list[Any] = []
        self._out = out
        self._t_ns = t_ns
        self._in_garbage = False
        buf = bytes(data)
        end = len(buf)
        try:
            pos = self._scan(buf, 0, end)
            truncated = pos < end
            while pos < end:          # ended inside a frame: skip its start byte, rescan
                self._in_garbage = True
                pos = self._scan(buf, pos + 1, end)
            if truncated:
                self._reject("truncated", f"datagram of {end} bytes ends inside a frame")
        except Exception as e:  # pragma: no cover - wire data must never raise
            self._reject("garbage", f"decoder error {type(e).__name__}: {e}")
        return out

    def receive_stream(self, data: bytes | bytearray | memoryview, t_ns: int) -> list[Any]:
        """Decode bytes of a byte stream (serial, TCP); a partial frame waits for more bytes.

        After a bad frame the scan resumes at the byte after its start marker, so the loss is
        at most the frames overlapping the corrupted bytes (measured in the fuzz tests).
        """
        out: list[Any] = []
        self._out = out
        self._t_ns = t_ns
        buf = self._pending + bytes(data) if self._pending else bytes(data)
        try:
            pos = self._scan(buf, 0, len(buf))
            self._pending = buf[pos:]
        except Exception as e:  # pragma: no cover - wire data must never raise
            self._reject("garbage", f"decoder error {type(e).__name__}: {e}")
            self._pending = b""
        return out

    def tick(self, now_ns: int) -> list[LinkHealth]:
        """Call periodically (e.g. every 0.5 s): the link-lost event once the UAV falls
        silent, or once its detector does.

        The detector is a component other than the autopilot that has sent detections
        (machinery, mud, hotspots, rows: a companion computer on the UAV's system id). If it
        falls silent for ``uav_timeout_s`` while the autopilot still talks, nothing reports
        the machinery any more: the link counts as lost (``the detector (component 191)
        silent``) until the detector is heard again, so that the gateway keeps the machines
        as ghosts instead of letting their tracks expire (docs/mavlink.md)."""
        ev = self.link.check(now_ns)
        out = [e for e in [self._combined(now_ns, ev.reason if ev else "")] if e is not None]
        if self._detector_down is None and self.link.up:
            for c in sorted(self._detectors):
                if now_ns - self._heard_by_comp.get(c, now_ns) > self.link.timeout_ns:
                    self._detector_down = c
                    e = self._combined(now_ns, f"the detector (component {c}) silent for "
                                               f"{self.link.timeout_ns / 1e9:g} s")
                    if e is not None:
                        out.append(e)
                    break
        return out

    def detections_heard_ns(self) -> int | None:
        """When the detector was last heard (the newest of the components that sent
        detections), or None while every detection came from the autopilot itself."""
        if not self._detectors:
            return None
        return max(self._heard_by_comp.get(c, 0) for c in self._detectors)

    def _combined(self, t_ns: int, reason: str) -> LinkHealth | None:
        """The link event for the state now (autopilot up and detector not silent), if it
        differs from the last one given."""
        up = self.link.up and self._detector_down is None
        if up == self._up_emitted:
            return None
        self._up_emitted = up
        return LinkHealth(t_ns, up, reason or ("heartbeat" if up else "silent"))

    def counters(self) -> dict[str, int]:
        """A snapshot: ``accepted`` frames and every rejection reason (zeros included)."""
        d = {"accepted": sum(self.accepted.values())}
        for r in REASONS:
            d[r] = self.rejected.get(r, 0)
        return d

    # ---------------------------------------------------------------- framing

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        self._log(reason, detail)

    def _unknown(self, msgid: int, sysid: int, compid: int) -> None:
        """Count a frame of an unknown message id; log each new id once (INFO), not as a
        warning: ArduPilot and PX4 send such messages all the time."""
        self.rejected["unknown_msgid"] += 1
        ids = self.unknown_ids
        if msgid in ids:
            ids[msgid] += 1
        elif len(ids) < _MAX_UNKNOWN_IDS:
            ids[msgid] = 1
            log.info("MAVLink message id %d (from %d/%d) is in no known dialect: counted as "
                     "unknown_msgid and skipped (no CRC check possible)", msgid, sysid, compid)
        else:
            ids[-1] += 1

    def _garbage(self, detail: str) -> None:
        """Count a run of skipped bytes once."""
        if not self._in_garbage:
            self._in_garbage = True
            self._reject("garbage", detail)

    def _scan(self, buf: bytes, pos: int, end: int) -> int:
        """Decode the frames of ``buf[pos:end]``; returns where an incomplete frame starts
        (``end`` if none)."""
        find = _MAGIC.search
        while pos < end:
            c = buf[pos]
            if c != 0xFD and c != 0xFE:
                m = find(buf, pos, end)
                nxt = m.start() if m is not None else end
                self._garbage(f"{nxt - pos} bytes that start no frame")
                pos = nxt
                continue
            if end - pos < 3:
                return pos
            plen = buf[pos + 1]
            if c == 0xFD:
                flags = buf[pos + 2]
                if flags & 0xFE:
                    self._garbage(f"unknown incompat flags 0x{flags:02x}")
                    pos += 1
                    continue
                n = 12 + plen + (13 if flags else 0)
            else:
                n = 8 + plen
            if end - pos < n:
                return pos
            if self._frame(buf, pos, n, end):
                self._in_garbage = False
                pos += n
            else:
                self._in_garbage = True
                pos += 1
        return pos

    def _frame(self, buf: bytes, pos: int, n: int, end: int) -> bool:
        """Check, unpack and emit one frame candidate of ``n`` bytes at ``pos``.

        Returns False if it is no frame after all (the scan resumes at ``pos + 1``).
        """
        if buf[pos] == 0xFD:
            siglen = 13 if buf[pos + 2] else 0
            sysid, compid = buf[pos + 5], buf[pos + 6]
            msgid = buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
            hl = 10
        else:
            siglen, sysid, compid, msgid, hl = 0, buf[pos + 3], buf[pos + 4], buf[pos + 5], 6
        spec = self._specs.get(msgid)
        if spec is None:
            # No CRC extra, no CRC check: believe the frame boundary only if another frame
            # (or the end of the data) follows; else it is a false start in garbage.
            nxt = pos + n
            if nxt < end and buf[nxt] != 0xFD and buf[nxt] != 0xFE:
                return False
            self._unknown(msgid, sysid, compid)
            return True
        extra, unpack, size, handler = spec
        pend = pos + hl + buf[pos + 1]
        if _crc16(buf[pos + 1:pend] + extra) != (buf[pend] | (buf[pend + 1] << 8)):
            self._reject("bad_crc", f"message id {msgid}, {n} bytes")
            return False
        if sysid != self.uav_sysid:
            self._reject("wrong_sysid", f"system id {sysid} (expected {self.uav_sysid}), "
                         f"message id {msgid}")
            return True
        frame = buf[pos:pos + n] if n != end or pos else buf
        if self._verifier is not None:
            if not siglen:
                self._reject("unsigned", f"unsigned message id {msgid} while signing is on")
                return True
            why = self._verifier.check(frame, sysid, compid)
            if why is not None:
                self._reject(why, f"message id {msgid} from {sysid}/{compid}")
                return True
        self.accepted[msgid] += 1
        if msgid != MSG_HEARTBEAT or not self._from_autopilot(compid):
            self.link.heard(self._t_ns)
        self._heard_by_comp[compid] = self._t_ns
        if self._detector_down == compid:               # the detector is back
            self._detector_down = None
            back = self._combined(self._t_ns, f"the detector (component {compid}) heard again")
            if back is not None:
                self._out.append(back)
        if self._emit_raw:
            self._out.append(RawFrame(self._t_ns, msgid, sysid, compid, frame))
        if handler is not None:
            plen = pend - pos - hl
            if plen < size:
                payload = buf[pos + hl:pend] + bytes(size - plen)   # MAVLink 2 trims zeros
            else:
                payload = buf[pos + hl:pos + hl + size]
            try:
                ev = handler(unpack(payload), sysid, compid)
            except _Reject as r:
                self._reject(r.reason, r.detail)
                return True
            if ev is not None:
                if isinstance(ev, LinkHealth):
                    ev = self._combined(ev.t_ns, ev.reason)
                    if ev is None:
                        return True
                elif (not isinstance(ev, UavState) and not self._from_autopilot(compid)
                      and len(self._detectors) < 8):
                    self._detectors.add(compid)
                self._out.append(ev)
        return True

    # ---------------------------------------------------------------- messages

    def _latlon(self, lat_e7: int, lon_e7: int, what: str) -> tuple[float, float]:
        if not (-_MAX_DEGE7_LAT <= lat_e7 <= _MAX_DEGE7_LAT
                and -_MAX_DEGE7_LON <= lon_e7 <= _MAX_DEGE7_LON):
            raise _Reject("out_of_range", f"{what}: lat/lon {lat_e7}/{lon_e7} degE7")
        return lat_e7 * 1e-7, lon_e7 * 1e-7

    def _outside(self, x: float, y: float, margin: float) -> bool:
        bb = self._bounds
        if bb is None:
            return False
        return (x < bb[0] - margin or y < bb[1] - margin or x > bb[2] + margin
                or y > bb[3] + margin)

    def _from_autopilot(self, compid: int) -> bool:
        return self.autopilot_compid == 0 or compid == self.autopilot_compid

    def _heartbeat(self, t: tuple[Any, ...], sysid: int, compid: int) -> LinkHealth | None:
        if not self._from_autopilot(compid):
            return None            # a companion's or camera's: heard, but not the autopilot
        return self.link.heartbeat(self._t_ns)

    def _global_position_int(self, t: tuple[Any, ...], sysid: int, compid: int) -> UavState:
        if not self._from_autopilot(compid):
            raise _Reject("wrong_compid", f"GLOBAL_POSITION_INT from component {compid} of the "
                          f"UAV (its state is taken from the autopilot, component "
                          f"{self.autopilot_compid})")
        il, io, ia, ivx, ivy, ivz, ih = self._gpi
        lat, lon = self._latlon(t[il], t[io], "GLOBAL_POSITION_INT")
        alt_m = t[ia] * 1e-3
        x, y, z = self._enu.enu(lat, lon)
        if self._outside(x, y, self._uav_range_m):
            raise _Reject("outside_field", f"UAV at ({x:.0f}, {y:.0f}) m, further than "
                          f"{self._uav_range_m:g} m from the field")
        vn, ve, vd = t[ivx] * 0.01, t[ivy] * 0.01, t[ivz] * 0.01
        if vn * vn + ve * ve + vd * vd > _MAX_UAV_SPEED_MPS ** 2:
            raise _Reject("out_of_range", f"UAV speed {math.sqrt(vn*vn + ve*ve):.0f} m/s")
        hdg = t[ih]
        if hdg == 0xFFFF:
            heading = (math.degrees(math.atan2(ve, vn)) % 360.0) if vn or ve else 0.0
        elif hdg > 35999:
            raise _Reject("out_of_range", f"GLOBAL_POSITION_INT hdg {hdg} cdeg")
        else:
            heading = hdg * 0.01
        return UavState(self._t_ns, sysid, lat, lon, alt_m, x, y,
                        alt_m - self.frame.alt0_m, ve, vn, -vd, heading)

    def _obstacle_velocity(self, speed: float, what: str) -> None:
        if speed > self._max_speed:
            raise _Reject("too_fast", f"{what} at {speed:.1f} m/s (max "
                          f"{self._max_speed:g} m/s)")

    def _adsb_vehicle(self, t: tuple[Any, ...], sysid: int, compid: int) -> ObstacleTrack:
        ii, il, io, ih, iv, ifl, ie = self._adsb
        emitter = t[ie]
        icao = t[ii]
        if emitter not in (ADSB_EMITTER_SERVICE_SURFACE, ADSB_EMITTER_POINT_OBSTACLE):
            raise _Reject("not_obstacle", f"ADSB_VEHICLE {icao} of emitter type {emitter}")
        flags = t[ifl]
        if flags and not flags & _ADSB_FLAGS_VALID_COORDS:
            raise _Reject("out_of_range", f"ADSB_VEHICLE {icao} without valid coordinates")
        lat, lon = self._latlon(t[il], t[io], f"ADSB_VEHICLE {icao}")
        x, y = self._enu.xy(lat, lon)
        if self._outside(x, y, self._margin_m):
            raise _Reject("outside_field", f"ADSB_VEHICLE {icao} at ({x:.0f}, {y:.0f}) m")
        hdg = t[ih]
        if hdg > 35999:
            raise _Reject("out_of_range", f"ADSB_VEHICLE {icao} heading {hdg} cdeg")
        need = _ADSB_FLAGS_VALID_HEADING | _ADSB_FLAGS_VALID_VELOCITY
        if flags and (flags & need) != need:
            vx = vy = 0.0
        else:
            speed = t[iv] * 0.01
            self._obstacle_velocity(speed, f"ADSB_VEHICLE {icao}")
            h = math.radians(hdg * 0.01)
            vx, vy = speed * math.sin(h), speed * math.cos(h)
        return ObstacleTrack(self._t_ns, icao, "adsb", lat, lon, x, y, vx, vy, emitter)

    def _camera_tracking(self, t: tuple[Any, ...], sysid: int, compid: int) -> ObstacleTrack:
        ist, il, io, ivn, ive, icam = self._cam
        track_id = t[icam] or compid
        if t[ist] != _CAMERA_TRACKING_STATUS_ACTIVE:
            raise _Reject("not_tracking", f"camera {track_id} tracking status {t[ist]}")
        lat, lon = self._latlon(t[il], t[io], f"CAMERA_TRACKING_GEO_STATUS {track_id}")
        vn, ve = t[ivn], t[ive]
        if math.isinf(vn) or math.isinf(ve):
            raise _Reject("nan", f"camera {track_id} velocity {vn}/{ve}")
        if math.isnan(vn) or math.isnan(ve):   # "NaN if unknown" (MAVLink): a standing target
            vn = ve = 0.0
        self._obstacle_velocity(math.hypot(vn, ve), f"camera track {track_id}")
        x, y = self._enu.xy(lat, lon)
        if self._outside(x, y, self._margin_m):
            raise _Reject("outside_field", f"camera track {track_id} at ({x:.0f}, {y:.0f}) m")
        return ObstacleTrack(self._t_ns, track_id, "camera", lat, lon, x, y, float(ve),
                             float(vn), 0)

    def _radius(self, radius: float, what: str, polygon: bool = False) -> float:
        """A disc radius: 0 only with a polygon, never more than the field's extent."""
        if radius < 0 or (radius == 0 and not polygon):
            raise _Reject("bad_radius", f"{what}: radius {radius} m")
        if radius > self.max_radius_m:
            raise _Reject("too_large", f"{what}: radius {radius:g} m, larger than the field's "
                          f"extent ({self.max_radius_m:.0f} m)")
        return float(radius)

    @staticmethod
    def _new_id(ids: set[int], i: int, cap: int, what: str) -> None:
        """Hold a patch or hotspot id; a new one beyond the cap is rejected (``too_many_ids``):
        the gateway keeps every id it was given for the mission, and the cost of phi and of
        the mud penalty grows with their number."""
        if i in ids:
            return
        if len(ids) >= cap:
            raise _Reject("too_many_ids", f"{what}: already {cap} distinct ids")
        ids.add(i)

    def _terrain_patch(self, t: tuple[Any, ...], sysid: int, compid: int) -> TerrainPatch:
        ix = self._idx[MSG_FIELD_TERRAIN_PATCH]
        pid = t[ix["patch_id"]]
        radius, severity = t[ix["radius"]], t[ix["severity"]]
        what = f"FIELD_TERRAIN_PATCH {pid}"
        if not (math.isfinite(radius) and math.isfinite(severity)):
            raise _Reject("nan", f"{what}: radius {radius}, severity {severity}")
        nv = t[ix["vertex_count"]]
        if not 0 <= severity <= _MAX_SEVERITY or nv > 8 or 0 < nv < 3:
            raise _Reject("out_of_range", f"{what}: severity {severity}, {nv} vertices")
        radius = self._radius(radius, what, polygon=nv > 0)
        lat, lon = self._latlon(t[ix["lat"]], t[ix["lon"]], what)
        x, y = self._enu.xy(lat, lon)
        if self._outside(x, y, self._margin_m + radius):
            raise _Reject("outside_field", f"{what} at ({x:.0f}, {y:.0f}) m")
        la0, lo0 = ix["vertex_lat"], ix["vertex_lon"]
        verts = tuple(self._enu.xy(*self._latlon(t[la0 + k], t[lo0 + k], what))
                      for k in range(nv))
        if any(self._outside(vx, vy, self._margin_m) for vx, vy in verts):
            raise _Reject("outside_field", f"{what}: a vertex is more than "
                          f"{self._margin_m:g} m off the field")
        self._new_id(self._patch_ids, pid, self._max_patches, what)
        return TerrainPatch(self._t_ns, pid, float(severity), lat, lon, x, y, radius, verts)

    def _row_box(self, t: tuple[Any, ...], sysid: int, compid: int) -> RowBox:
        ix = self._idx[MSG_FIELD_ROW_BOX]
        rid = t[ix["row_id"]]
        conf = t[ix["confidence"]]
        what = f"FIELD_ROW_BOX {rid}"
        if not math.isfinite(conf):
            raise _Reject("nan", f"{what}: confidence {conf}")
        if not 0 <= conf <= 1:
            raise _Reject("out_of_range", f"{what}: confidence {conf}")
        la0, lo0 = ix["corner_lat"], ix["corner_lon"]
        deg = tuple(self._latlon(t[la0 + k], t[lo0 + k], what) for k in range(4))
        m = tuple(self._enu.xy(a, b) for a, b in deg)
        if any(self._outside(x, y, self._margin_m) for x, y in m):
            raise _Reject("outside_field", f"{what} at ({m[0][0]:.0f}, {m[0][1]:.0f}) m")
        return RowBox(self._t_ns, rid, deg, m, float(conf))

    def _hotspot(self, t: tuple[Any, ...], sysid: int, compid: int) -> Hotspot:
        ix = self._idx[MSG_FIELD_HOTSPOT]
        hid = t[ix["hotspot_id"]]
        radius, weight = t[ix["radius"]], t[ix["weight"]]
        what = f"FIELD_HOTSPOT {hid}"
        if not (math.isfinite(radius) and math.isfinite(weight)):
            raise _Reject("nan", f"{what}: radius {radius}, weight {weight}")
        if not 0 < weight <= MAX_HOTSPOT_WEIGHT:
            raise _Reject("bad_weight", f"{what}: weight {weight:g} (accepted: above 0, up "
                          f"to {MAX_HOTSPOT_WEIGHT:g})")
        radius = self._radius(radius, what)
        lat, lon = self._latlon(t[ix["lat"]], t[ix["lon"]], what)
        x, y = self._enu.xy(lat, lon)
        if self._outside(x, y, self._margin_m + radius):
            raise _Reject("outside_field", f"{what} at ({x:.0f}, {y:.0f}) m")
        self._new_id(self._hotspot_ids, hid, self._max_hotspots, what)
        return Hotspot(self._t_ns, hid, lat, lon, x, y, radius, float(weight))

    def _survey_status(self, t: tuple[Any, ...], sysid: int, compid: int) -> SurveyStatus:
        ix = self._idx[MSG_FIELD_SURVEY_STATUS]
        done = t[ix["done"]]
        total, sent = t[ix["rows_total"]], t[ix["rows_sent"]]
        if done > 1:
            raise _Reject("out_of_range", f"FIELD_SURVEY_STATUS {t[ix['survey_id']]}: done {done}")
        return SurveyStatus(t[ix["survey_id"]], total, sent, bool(done), self._t_ns)


def _flat_index(cls: Any) -> dict[str, int]:
    """Index of each field in the flat tuple the message's unpacker returns (wire order;
    an array field's index is that of its first element)."""
    out: dict[str, int] = {}
    pos = 0
    for name, length in zip(cls.ordered_fieldnames, _wire_lengths(cls), strict=True):
        out[name] = pos
        pos += length
    return out


def _wire_lengths(cls: Any) -> list[int]:
    # cls.lengths is in wire order; char arrays unpack as one bytes item
    lengths = []
    for name, length in zip(cls.ordered_fieldnames, cls.lengths, strict=True):
        ftype = cls.fieldtypes[cls.fieldnames.index(name)]
        lengths.append(1 if ftype == "char" else length)
    return lengths


# --------------------------------------------------------------------------------------------
# encoding


def _dege7(v: float, lim: int, what: str) -> int:
    if not math.isfinite(v):
        raise EncodeError(f"{what} is not finite: {v!r}")
    r = round(v * 1e7)
    if not -lim <= r <= lim:
        raise EncodeError(f"{what} out of range: {v!r}")
    return r


def _finite(v: float, what: str) -> float:
    if not math.isfinite(v):
        raise EncodeError(f"{what} is not finite: {v!r}")
    return float(v)


class MavlinkEncoder:
    """MAVLink 2 frames of the messages the gateway reads (for the mocks, tests, benchmarks).

    Parameters
    ----------
    sysid, compid : int
        Source system and component id.
    signing_key : bytes, optional
        Sign every frame with this 32-byte key (pymavlink's signing).
    link_id : int
        Link id of the signature block.

    Raises
    ------
    EncodeError
        From the message methods, for values that cannot be sent (NaN, out of range, too many
        vertices). :meth:`pack` sends any pymavlink message as is (for fault injection).
    """

    def __init__(self, sysid: int = 1, compid: int = 1, signing_key: bytes | None = None,
                 link_id: int = 0) -> None:
        self.dialect = load_dialect()
        self.mav = self.dialect.MAVLink(None, sysid, compid)
        if signing_key is not None:
            enable_outgoing_signing(self.mav, signing_key, link_id)

    def pack(self, msg: Any) -> bytes:
        """One frame of a pymavlink message object (advances the sequence number)."""
        data = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return data

    def heartbeat(self, mav_type: int = 2, autopilot: int = 0, base_mode: int = 0,
                  custom_mode: int = 0, system_status: int = 4) -> bytes:
        """HEARTBEAT (default: a generic quadrotor, MAV_STATE_ACTIVE)."""
        return self.pack(self.mav.heartbeat_encode(mav_type, autopilot, base_mode, custom_mode,
                                                   system_status))

    def global_position_int(self, lat_deg: float, lon_deg: float, alt_m: float,
                            relative_alt_m: float, vx_mps: float = 0.0, vy_mps: float = 0.0,
                            vz_mps: float = 0.0, heading_deg: float | None = None,
                            time_boot_ms: int = 0) -> bytes:
        """GLOBAL_POSITION_INT from ENU velocities (sent as NED cm/s)."""
        def cms(v: float, what: str) -> int:
            r = round(_finite(v, what) * 100)
            if not -32768 <= r <= 32767:
                raise EncodeError(f"{what} out of range: {v!r} m/s")
            return r
        hdg = 0xFFFF if heading_deg is None else round(_finite(heading_deg, "heading")
                                                       % 360.0 * 100) % 36000
        return self.pack(self.mav.global_position_int_encode(
            int(time_boot_ms) & 0xFFFFFFFF, _dege7(lat_deg, _MAX_DEGE7_LAT, "lat"),
            _dege7(lon_deg, _MAX_DEGE7_LON, "lon"), round(_finite(alt_m, "alt") * 1000),
            round(_finite(relative_alt_m, "relative_alt") * 1000),
            cms(vy_mps, "vy"), cms(vx_mps, "vx"), cms(-vz_mps, "vz"), hdg))

    def adsb_vehicle(self, icao_address: int, lat_deg: float, lon_deg: float, alt_m: float,
                     vx_mps: float, vy_mps: float, emitter_type: int = ADSB_EMITTER_SERVICE_SURFACE,
                     callsign: str = "", tslc_s: int = 0) -> bytes:
        """ADSB_VEHICLE of a ground obstacle; the ENU velocity becomes heading + hor_velocity."""
        speed = math.hypot(_finite(vx_mps, "vx"), _finite(vy_mps, "vy"))
        hv = round(speed * 100)
        if hv > 0xFFFF:
            raise EncodeError(f"speed {speed} m/s does not fit ADSB hor_velocity")
        heading = round(math.degrees(math.atan2(vx_mps, vy_mps)) % 360.0 * 100) % 36000
        flags = (_ADSB_FLAGS_VALID_COORDS | _ADSB_FLAGS_VALID_HEADING
                 | _ADSB_FLAGS_VALID_VELOCITY)
        return self.pack(self.mav.adsb_vehicle_encode(
            int(icao_address) & 0xFFFFFFFF, _dege7(lat_deg, _MAX_DEGE7_LAT, "lat"),
            _dege7(lon_deg, _MAX_DEGE7_LON, "lon"), _ADSB_ALTITUDE_TYPE_GEOMETRIC,
            round(_finite(alt_m, "alt") * 1000), heading, hv, 0,
            callsign.encode("ascii", "replace")[:8], int(emitter_type), int(tslc_s) & 0xFF,
            flags, 0))

    def camera_tracking_geo_status(self, camera_id: int, lat_deg: float, lon_deg: float,
                                   alt_m: float, vx_mps: float, vy_mps: float,
                                   vz_mps: float = 0.0, tracking_status: int = 1) -> bytes:
        """CAMERA_TRACKING_GEO_STATUS of one tracked target (camera id 1..6)."""
        nan = float("nan")
        return self.pack(self.mav.camera_tracking_geo_status_encode(
            int(tracking_status), _dege7(lat_deg, _MAX_DEGE7_LAT, "lat"),
            _dege7(lon_deg, _MAX_DEGE7_LON, "lon"), _finite(alt_m, "alt"), nan, nan,
            _finite(vy_mps, "vy"), _finite(vx_mps, "vx"), -_finite(vz_mps, "vz"), nan, nan,
            nan, nan, int(camera_id)))

    def terrain_patch(self, patch_id: int, lat_deg: float, lon_deg: float, radius_m: float,
                      severity: float, vertices_deg: Sequence[tuple[float, float]] = ()) -> bytes:
        """FIELD_TERRAIN_PATCH: a disc and/or a polygon of up to 8 (lat, lon) vertices."""
        if len(vertices_deg) > 8 or 0 < len(vertices_deg) < 3:
            raise EncodeError(f"a terrain patch has 0 or 3..8 vertices, not {len(vertices_deg)}")
        vl = [_dege7(v[0], _MAX_DEGE7_LAT, "vertex lat") for v in vertices_deg]
        vo = [_dege7(v[1], _MAX_DEGE7_LON, "vertex lon") for v in vertices_deg]
        pad = [0] * (8 - len(vl))
        return self.pack(self.dialect.MAVLink_field_terrain_patch_message(
            int(patch_id), _dege7(lat_deg, _MAX_DEGE7_LAT, "lat"),
            _dege7(lon_deg, _MAX_DEGE7_LON, "lon"), _finite(radius_m, "radius"),
            _finite(severity, "severity"), len(vl), vl + pad, vo + pad))

    def row_box(self, row_id: int, corners_deg: Sequence[tuple[float, float]],
                confidence: float = 1.0) -> bytes:
        """FIELD_ROW_BOX of 4 (lat, lon) corners."""
        if len(corners_deg) != 4:
            raise EncodeError(f"a row box has 4 corners, not {len(corners_deg)}")
        return self.pack(self.dialect.MAVLink_field_row_box_message(
            int(row_id), [_dege7(c[0], _MAX_DEGE7_LAT, "corner lat") for c in corners_deg],
            [_dege7(c[1], _MAX_DEGE7_LON, "corner lon") for c in corners_deg],
            _finite(confidence, "confidence")))

    def survey_status(self, survey_id: int, rows_total: int, rows_sent: int,
                      done: bool) -> bytes:
        """FIELD_SURVEY_STATUS (``rows_total`` 0: unknown)."""
        for v, what in ((survey_id, "survey_id"), (rows_total, "rows_total"),
                        (rows_sent, "rows_sent")):
            if not 0 <= int(v) <= 0xFFFFFFFF:
                raise EncodeError(f"{what} out of range: {v!r}")
        return self.pack(self.dialect.MAVLink_field_survey_status_message(
            int(survey_id), int(rows_total), int(rows_sent), 1 if done else 0))

    def hotspot(self, hotspot_id: int, lat_deg: float, lon_deg: float, radius_m: float,
                weight: float) -> bytes:
        """FIELD_HOTSPOT."""
        return self.pack(self.dialect.MAVLink_field_hotspot_message(
            int(hotspot_id), _dege7(lat_deg, _MAX_DEGE7_LAT, "lat"),
            _dege7(lon_deg, _MAX_DEGE7_LON, "lon"), _finite(radius_m, "radius"),
            _finite(weight, "weight")))


# --------------------------------------------------------------------------------------------
# the gateway's own HEARTBEAT

MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
#: The gateway's own identity by default (``[mavlink] sysid`` / ``compid``):
#: MAV_COMP_ID_ONBOARD_COMPUTER.
GATEWAY_SYSID, GATEWAY_COMPID = 250, 191


def _check_id(v: int, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 255:
        raise EncodeError(f"{what} must be an integer 1..255, not {v!r}")
    return v


def encode_heartbeat(sysid: int = GATEWAY_SYSID, compid: int = GATEWAY_COMPID,
                     mav_type: int = MAV_TYPE_ONBOARD_CONTROLLER, seq: int = 0,
                     system_status: int = MAV_STATE_ACTIVE, autopilot: int = MAV_AUTOPILOT_INVALID,
                     base_mode: int = 0, custom_mode: int = 0) -> bytes:
    """One MAVLink 2 HEARTBEAT frame of a component that is no autopilot (pure).

    Parameters
    ----------
    sysid, compid : int
        The sender's system and component id (1..255).
    mav_type : int
        ``MAV_TYPE_ONBOARD_CONTROLLER`` (18) by default; ``MAV_TYPE_GCS`` (6) for a ground
        station.
    seq : int
        The frame's sequence number (0..255); :class:`HeartbeatEncoder` advances it.
    system_status, autopilot, base_mode, custom_mode : int
        HEARTBEAT fields (``MAV_STATE_ACTIVE``, ``MAV_AUTOPILOT_INVALID``: not a vehicle).

    Raises
    ------
    EncodeError
        An id outside 1..255.

    Examples
    --------
    >>> from planner.geo import LocalFrame
    >>> frame = encode_heartbeat(250, 191)
    >>> frame[0], frame[5], frame[6]                 # MAVLink 2, sysid, compid
    (253, 250, 191)
    >>> dec = MavlinkDecoder(LocalFrame(38.5, -121.7), uav_sysid=250)
    >>> [type(e).__name__ for e in dec.receive_datagram(frame, 0)]
    ['RawFrame', 'LinkHealth']
    """
    mav = load_dialect().MAVLink(None, _check_id(sysid, "sysid"), _check_id(compid, "compid"))
    mav.seq = int(seq) & 0xFF
    return bytes(mav.heartbeat_encode(mav_type, autopilot, base_mode, custom_mode,
                                      system_status).pack(mav))


class HeartbeatEncoder:
    """Successive HEARTBEAT frames of one component (sequence numbers advance; signed with
    ``signing_key`` when given). Call it for the next frame.

    Examples
    --------
    >>> hb = HeartbeatEncoder(250, 191)
    >>> [hb()[4] for _ in range(3)]                    # the sequence byte
    [0, 1, 2]
    """

    def __init__(self, sysid: int = GATEWAY_SYSID, compid: int = GATEWAY_COMPID,
                 mav_type: int = MAV_TYPE_ONBOARD_CONTROLLER,
                 signing_key: bytes | None = None) -> None:
        self.enc = MavlinkEncoder(_check_id(sysid, "sysid"), _check_id(compid, "compid"),
                                  signing_key)
        self.mav_type = mav_type
        self.sent = 0

    def __call__(self) -> bytes:
        self.sent += 1
        return self.enc.heartbeat(self.mav_type, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
