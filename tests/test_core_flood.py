"""The mission core under a MAVLink flood, on fake time: a tracked machine whose reports are
lost in the flood stays in the planner's view (issue #17: 61 % of the steps under the
hostile flood saw it, a safety defect). The flood of the e2e soak is
tests/test_hostile_mavlink_e2e.py."""

from __future__ import annotations

from gateway.core.events import MavlinkIn
from tests.core_rig import MS, CoreRig


def _obstacle_ids(rig: CoreRig) -> set[int]:
    return {o.track_id for o in rig.m.obstacles(rig.now)}


def _run(flood_per_tick: int) -> tuple[CoreRig, list[bool]]:
    """The machine (track 101) reported for 1 s, then silent for 3 s (its reports lost),
    while ``flood_per_tick`` garbage datagrams arrive every 10 ms (the UAV's heartbeats keep
    the link up). Returns whether each tick of the silence saw the machine."""
    rig = CoreRig()
    rig.join_all()
    for _ in range(10):
        rig.heartbeat()
        rig.feed(rig.adsb(101, 5.0, 1.0, 1.0, 0.0), 100 * MS)
        rig.tick(0)
    seen = []
    junk = MavlinkIn(b"\xfd\x09garbage-not-a-frame")
    for i in range(300):                                  # 3 s, ttl 0.6 s
        for _ in range(flood_per_tick):
            rig.feed(junk)
        if i % 50 == 0:
            rig.heartbeat()
        rig.now += 10 * MS
        if i % 20 == 19:
            rig.tick(0)
            seen.append(101 in _obstacle_ids(rig))
    return rig, seen


def test_a_machine_whose_reports_are_lost_in_a_flood_stays_in_view() -> None:
    _rig, seen = _run(flood_per_tick=40)                  # 4,000 datagrams/s
    assert all(seen), seen


def test_without_a_flood_a_silent_machine_expires_after_its_ttl() -> None:
    _rig, seen = _run(flood_per_tick=0)
    assert seen[0] and not any(seen[4:]), seen            # 0.6 s TTL at 0.2 s ticks


def test_a_silent_detector_keeps_the_machinery_as_ghosts_while_the_autopilot_talks() -> None:
    """The machine is reported by a companion (component 191) on the UAV's system id; the
    autopilot (component 1) sends heartbeats and positions. The companion dies: its tracks
    do not expire on the autopilot's word; after ``uav_timeout_s`` the link counts as lost
    (the detector silent), the machine stays as a ghost, and the link is back with the
    companion's next frame."""
    from adapters.events import LinkHealth
    from adapters.mavlink_codec import MavlinkEncoder
    from gateway.core.actions import Record

    rig = CoreRig()
    rig.join_all()
    comp = MavlinkEncoder(sysid=1, compid=191)
    lat, lon = rig.f.frame.to_geodetic(5.0, 1.0)
    for _ in range(10):
        rig.heartbeat()
        rig.feed(MavlinkIn(comp.adsb_vehicle(101, float(lat), float(lon), 0.0, 1.0, 0.0)),
                 100 * MS)
        rig.tick(0)
    assert 101 in _obstacle_ids(rig)
    links = []
    seen = []
    for _ in range(40):                                   # 4 s: the companion is gone
        acts = rig.feed(MavlinkIn(rig.enc.heartbeat()), 100 * MS)
        acts += rig.feed(MavlinkIn(rig.enc.global_position_int(float(lat), float(lon), 20.0, 20.0)))
        acts += rig.tick(0)
        links += [a.payload for a in acts if isinstance(a, Record)
                  and isinstance(a.payload, LinkHealth)]
        seen.append(101 in _obstacle_ids(rig))
    assert all(seen), seen                                # never forgotten
    assert [lh.up for lh in links] == [False], links
    assert "detector (component 191) silent" in links[0].reason
    assert not rig.m.link_up and 101 in rig.m.ghosts
    acts = rig.feed(MavlinkIn(comp.heartbeat()), 100 * MS)
    back = [a.payload for a in acts if isinstance(a, Record) and isinstance(a.payload, LinkHealth)]
    assert [lh.up for lh in back] == [True] and rig.m.link_up


def test_a_single_component_uav_is_judged_by_its_heartbeat_as_before() -> None:
    rig = CoreRig()
    rig.join_all()
    rig.heartbeat()
    rig.feed(rig.adsb(101, 5.0, 1.0, 1.0, 0.0))
    assert rig.m.decoder.detections_heard_ns() is None
    for _ in range(10):
        rig.heartbeat(100 * MS)
        rig.tick(0)
    assert rig.m.link_up and 101 not in _obstacle_ids(rig)     # expired after its TTL
