"""A peer that falls silent stays an obstacle: dead-reckoned then held, an uncertainty disc that grows
from its Vmax/Amax, the worst-case point of it, separation and escape only, dropped after the hold;
and a peer heard twice (its companion's relay and its autopilot's own message) counts once."""

from __future__ import annotations

import numpy as np
import pytest
from test_autopilots import MISSION, PX4, Rig, _engage

from fcs_companion.core import FcsParams, compute_accelerations
from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.link import Channel, mavlink, memory_pair
from fcs_companion.mavlink.packets import encode_global_position
from fcs_companion.mavlink.peers import PeerTable, SilentPeerModel, obstacle_formation
from fcs_companion.mavlink.signing import signing_timestamp

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
OWN = 1
VMAX, AMAX = 6.0, 4.0
KEY = bytes(range(1, 33))


def _table(model: SilentPeerModel | None = None) -> PeerTable:
    limits = np.full((256, 2), np.nan)
    limits[2] = (VMAX, AMAX)
    return PeerTable(FRAME, OWN, {1: 0, 2: 0, 3: 0}, closed=True, n_formations=1, max_speed_mps=20.0,
                     move_on=False, silent=model or SilentPeerModel(hold_s=10.0), limits=limits)


def _gpi(sysid: int, tb_ms: int, pos=(0.0, 0.0), vel=(0.0, 0.0)):
    msg = encode_global_position(FRAME, tb_ms, pos, 20.0, vel)
    return mavlink.MAVLink(None, 99, 99).parse_buffer(msg.pack(mavlink.MAVLink(None, sysid, 1)))[0]


def test_the_uncertainty_radius_grows_from_amax_up_to_the_braking_bound():
    model = SilentPeerModel(dead_reckoning_s=1.0)
    age = np.array([0.0, 1.0, 2.0, 60.0])
    r = model.radius_m(age, np.full(4, VMAX), np.full(4, AMAX))
    cap = 0.5 * AMAX * 1.0**2 + VMAX**2 / (2 * AMAX)  # flies on for 1 s, then brakes from Vmax
    assert r.tolist() == pytest.approx([0.0, 2.0, min(8.0, cap), cap])
    assert np.all(np.diff(r) >= 0)


def test_a_silent_peer_is_dead_reckoned_then_held_at_the_worst_case_point():
    t = _table(SilentPeerModel(hold_s=10.0, dead_reckoning_s=2.0))
    assert t.on_global_position(_gpi(2, 1000, (0.0, 0.0), (2.0, 0.0)), now_s=0.0)
    assert len(t.obstacles(0.9, (30.0, 0.0))) == 0  # fresh: a peer, not an obstacle
    assert len(t.fresh(0.9)) == 1
    own = np.array([30.0, 0.0])
    model = t.silent
    assert model is not None
    # moved on by 2 m/s for the 2 s of dead reckoning, then held
    for now, centre_n, moving in ((1.5, 3.0, True), (5.0, 4.0, False)):
        obs = t.obstacles(now, own)
        assert len(t.fresh(now)) == 0 and obs.sysid.tolist() == [2]
        r = float(model.radius_m(np.array([now]), np.array([VMAX]), np.array([AMAX]))[0])
        assert r > 0
        # the obstacle is the disc's point nearest to us, straight between
        assert obs.pos_ne_m[0] == pytest.approx([centre_n + r, 0.0], abs=0.02)
        assert obs.vel_ne_mps[0].tolist() == ([2.0, 0.0] if moving else [0.0, 0.0])
        assert obs.formation.tolist() == obstacle_formation(np.array([2])).tolist()
    assert len(t.obstacles(10.01, own)) == 0  # past the hold: nothing


def test_inside_the_disc_the_obstacle_is_next_to_us_on_the_far_side_from_its_centre():
    t = _table()
    t.on_global_position(_gpi(2, 1000, (0.0, 0.0)), now_s=0.0)
    obs = t.obstacles(3.0, (0.0, 3.0))  # 3 m east of where it hovers, its disc is 6.5 m wide
    assert obs.pos_ne_m[0] == pytest.approx([0.0, 3.0 - t.silent.min_gap_m], abs=0.02)


def test_watch_announces_silence_once_drops_after_the_hold_and_counts():
    t = _table(SilentPeerModel(hold_s=4.0))
    t.on_global_position(_gpi(2, 1000), 0.0)
    t.on_global_position(_gpi(3, 1000), 0.0)
    assert t.watch(0.5) == ([], [])
    assert t.watch(1.2) == ([2, 3], [])
    assert t.watch(1.3) == ([], [])
    assert t.on_global_position(_gpi(3, 4500), 3.5)  # 3 is back: a peer again, no longer silent
    assert t.counters()["silent"] == 1 and t.counters()["silenced"] == 2
    assert t.watch(4.1) == ([], [2])
    assert 2 not in t.entries and t.counters()["silent"] == 0 and t.dropped == 1
    assert t.watch(4.7) == ([3], [])  # 1.2 s after its last report, silent again
    assert t.counters()["silenced"] == 3


def test_without_a_model_a_stale_peer_is_no_obstacle_and_never_announced():
    t = PeerTable(FRAME, OWN, {2: 0}, closed=True, n_formations=1, max_speed_mps=20.0)
    t.on_global_position(_gpi(2, 1000), 0.0)
    assert len(t.obstacles(2.0, (5.0, 0.0))) == 0 and t.watch(2.0) == ([], [])
    assert t.watch(10.5) == ([], [2])


def test_an_obstacle_takes_part_in_separation_only_not_alignment_or_cohesion():
    """No FCM change: a formation nobody shares leaves alignment and cohesion out."""
    own_pos, own_vel = np.array([[0.0, 0.0]]), np.array([[3.0, 0.0]])
    other_pos, other_vel = np.array([[0.0, 20.0]]), np.array([[0.0, 3.0]])
    align_only = FcsParams(w_separation=0.0, w_guidance=0.0, w_alignment=1.0, w_cohesion=1.0, escape=False)

    def accel(formation: int, params: FcsParams) -> np.ndarray:
        a, _ = compute_accelerations(np.vstack([own_pos, other_pos]), np.vstack([own_vel, other_vel]),
                                     [0, formation], [VMAX, VMAX], [AMAX, AMAX], np.full((2, 2), np.nan),
                                     params, rows=[0])
        return a[0]

    obstacle = int(obstacle_formation(np.array([2]))[0])
    alone, _ = compute_accelerations(own_pos, own_vel, [0], [VMAX], [AMAX], np.full((1, 2), np.nan),
                                     align_only, rows=[0])
    assert np.any(accel(0, align_only) != alone[0])  # a formation mate pulls
    assert np.array_equal(accel(obstacle, align_only), alone[0])  # the obstacle does not
    sep_only = FcsParams(w_separation=1.0, w_guidance=0.0, w_alignment=0.0, w_cohesion=0.0, escape=False)
    assert accel(obstacle, sep_only)[1] < 0  # but it repels: away from it, to the west


def test_the_relay_and_the_autopilots_own_message_count_once_under_signing():
    """Both copies of one report, signed by the companion (link id 1) and by the autopilot (link id 2),
    pass the signature check; the table takes one, counts the other as a copy, rejects nothing."""
    now_s = 1_800_000_000.0
    tx, rx = memory_pair()
    ch = Channel(rx, 250, 1, signing_key=KEY, wall_time=lambda: now_s)
    senders = []
    for link_id in (1, 2):
        mav = mavlink.MAVLink(None, 2, 1)
        mav.signing.secret_key, mav.signing.sign_outgoing = KEY, True
        mav.signing.link_id, mav.signing.timestamp = link_id, signing_timestamp(now_s)
        senders.append(mav)
    t = _table()
    try:
        for k in range(5):
            report = encode_global_position(FRAME, 1000 + 100 * k, (k * 0.5, 0.0), 20.0, (5.0, 0.0))
            for mav in senders:
                tx.write(bytes(report.pack(mav)))
            batch, _ = ch.receive_batch()
            assert len(batch) == 2
            t.offer(batch, now_s=0.1 * k)
        assert t.accepted == 5 and t.copies == 5 and sum(t.rejected.values()) == 0
        assert ch.stats.bad_signature == 0 and ch.stats.old_timestamp == 0
        assert list(t.fresh(0.4).sysid) == [2]
    finally:
        tx.close()
        ch.close()


HOLD = MISSION + "companion: {silent_peer_hold_s: 3}\n"


def test_the_daemon_keeps_escaping_a_silent_peer_says_so_and_drops_it_after_the_hold():
    rig = Rig(PX4, airborne=True, mission=HOLD, lockstep=True)
    try:
        _engage(rig)
        peer = Channel(rig.sw_b, 2, 1)
        for k in range(10):  # hovering 2 m ahead on our path
            peer.send(encode_global_position(rig.frame, 500 + 100 * k, (2.0, 0.0), 20.0, (0.0, 0.0)))
            rig.step()
        before = rig.daemon.counters["escapes"]
        msgs = rig.step(n=18)  # silent from 1 s after its last report on
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert "FCS peer 2 silent: obstacle 3 s" in texts
        assert rig.daemon.stats()["silent"] == 1 and rig.daemon.stats()["silenced"] == 1
        assert rig.daemon.counters["escapes"] - before >= 17  # still in the way: the escape still fires
        msgs = rig.step(n=22)
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert "FCS peer 2 dropped: silent 3 s" in texts
        assert rig.daemon.stats()["silent"] == 0 and 2 not in rig.daemon.peers.entries
    finally:
        rig.close()


def _speed(sp) -> float:
    return float(np.hypot(sp.vx, sp.vy))


@pytest.mark.parametrize("peer_east_m,holds", [(20.0, True), (150.0, False)])
def test_a_silent_neighbour_holds_navigation_until_it_is_heard_again(peer_east_m, holds):
    """A neighbour (within the FCM's neighbourhood) that falls silent may be a vehicle cut off by the
    radio, which sees us fall silent too and holds: so we brake and hold as well, and fly on once it is
    heard again. A silent peer beyond the neighbourhood holds nothing."""
    rig = Rig(PX4, airborne=True, mission=MISSION + "companion: {silent_peer_hold_s: 10}\n", lockstep=True)
    try:
        _engage(rig)
        rig.vel = (6.0, 0.0)
        peer = Channel(rig.sw_b, 2, 1)

        def report(k):
            peer.send(encode_global_position(rig.frame, 500 + 100 * k, (rig.pos[0], peer_east_m), 20.0,
                                             (6.0, 0.0)))

        def fly(n):  # the vehicle flies each velocity setpoint exactly
            msgs = []
            for _ in range(n):
                got = rig.step()
                msgs += got
                sp = rig.setpoints(got)[-1]
                rig.vel = (sp.vx, sp.vy)
                rig.pos = (rig.pos[0] + 0.1 * sp.vx, rig.pos[1] + 0.1 * sp.vy)
            return msgs

        for k in range(10):
            report(k)
            fly(1)
        flying = _speed(rig.setpoints(fly(2))[-1])
        assert flying > 5.0
        msgs = fly(40)  # silent for 4 s (of the 10 s it is held): falls silent at 1 s
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        held = _speed(rig.setpoints(msgs)[-1])
        assert ("FCS contact lost: peer 2 silent, holding" in texts) == holds
        if holds:
            assert held < 0.5 and rig.daemon.counters["contact_holds"] == 1  # braked to a hover
            speeds = [_speed(sp) for sp in rig.setpoints(msgs)]
            assert max(np.diff(speeds)) <= 1e-5  # braking only (float32 fields), never towards anything
        else:
            assert held > 5.0 and rig.daemon.counters["contact_holds"] == 0
        msgs = []
        for k in range(60, 65):  # heard again
            report(k)
            msgs += fly(1)
        msgs += fly(10)
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert ("FCS contact: no silent neighbour, navigating" in texts) == holds
        assert _speed(rig.setpoints(msgs)[-1]) > 1.0  # flying its path again
    finally:
        rig.close()


def test_the_companion_relays_its_autopilots_utc_once_a_second_with_a_position():
    """SYSTEM_TIME goes out once a second in the datagram of the next position relay (one signing
    stream, (S, 1): two datagrams could swap places on a jittery radio); HEARTBEAT and FCS_FORM share
    theirs, (S, 191)."""
    rig = Rig(PX4, airborne=True, mission=HOLD, lockstep=True)
    try:
        utc0 = 1_800_000_000 * 10**6
        datagrams = []
        for _ in range(25):
            rig.tb += 100
            rig.heartbeat()
            rig.position()
            rig.ap.send(mavlink.MAVLink_system_time_message(utc0 + rig.tb * 1000, rig.tb))
            rig.daemon.service()
            rig.ap.receive()
            datagrams += rig.sw_b.read()
        decoded = [[m.get_type() for m in mavlink.MAVLink(None, 99, 99).parse_buffer(d) or []]
                   for d in datagrams]
        with_time = [types for types in decoded if "SYSTEM_TIME" in types]
        assert with_time == [["GLOBAL_POSITION_INT", "SYSTEM_TIME"]] * 3  # at 0.2, 1.2 and 2.2 s of 2.5 s
        with_form = [types for types in decoded if "NAMED_VALUE_INT" in types]
        assert len(with_form) >= 2 and all(types == ["HEARTBEAT", "NAMED_VALUE_INT"] for types in with_form)
        assert rig.daemon.counters["time_relays"] == 3
        times = [m for d in datagrams for m in mavlink.MAVLink(None, 99, 99).parse_buffer(d) or []
                 if m.get_type() == "SYSTEM_TIME"]
        assert all(m.time_unix_usec - m.time_boot_ms * 1000 == utc0 for m in times)
        assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in times)
    finally:
        rig.close()
