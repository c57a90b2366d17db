"""When the companion may start navigating (armed, in the air, take-off complete) and how a finished
vehicle holds (brake, hold the point, keep clear of peers): in-process daemon, in-memory links."""

from __future__ import annotations

import itertools
import math

import pytest
from test_autopilots import APM, APM_GUIDED, PX4, Rig

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.autopilots import ArduPilotGuided, Px4Offboard
from fcs_companion.mavlink.daemon import HOLD_DEADBAND_M, HOLD_PULL_MPS, TRACK_DEADBAND_M, Phase
from fcs_companion.mavlink.link import Channel, mavlink
from fcs_companion.mavlink.packets import COMPANION_COMPID, companion_heartbeat, encode_global_position

ON_GROUND, IN_AIR, TAKEOFF = (mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR,
                              mavlink.MAV_LANDED_STATE_TAKEOFF)
DT = 0.1
AMAX = 5.0  # the unit mission's


def _interval_requests(msgs, msg_id):
    return [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == 511 and m.param1 == msg_id]


def test_guided_on_the_ground_sends_nothing_until_the_take_off_is_complete():
    """The operator selects GUIDED on the ground, arms and takes off: any setpoint would end
    ArduCopter's take-off, so none goes out until EXTENDED_SYS_STATE says IN_AIR; each wait is said."""
    rig = Rig(APM, takeoff_ms=10**9)
    rig.custom = APM_GUIDED
    rig.alt = 0.0
    try:
        msgs = rig.step(n=30)
        assert _interval_requests(msgs, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)  # asked for by itself
        assert rig.daemon.phase == Phase.ENGAGE and "FCS ENGAGE: waiting for arming" in rig.daemon.statustexts
        rig.airborne, rig.landed = True, ON_GROUND  # armed on the ground
        msgs += rig.step(n=10)
        assert "FCS ENGAGE: waiting for take-off" in rig.daemon.statustexts
        rig.landed, rig.alt = TAKEOFF, 19.5  # climbing, already near the formation altitude
        msgs += rig.step(n=10)
        assert "FCS ENGAGE: waiting for take-off to complete" in rig.daemon.statustexts
        assert rig.setpoints(msgs) == [] and rig.mode_requests(msgs) == []
        assert rig.daemon.phase == Phase.ENGAGE
        rig.landed = IN_AIR
        nav = rig.setpoints(rig.step(n=3))
        assert rig.daemon.phase == Phase.NAVIGATE and len(nav) >= 2
    finally:
        rig.close()


def test_px4_is_asked_for_offboard_only_after_its_take_off():
    """PX4 takes off in AUTO.TAKEOFF (landed_state TAKEOFF), where setpoints change nothing: the
    stream runs, but OFFBOARD is requested only once it reports IN_AIR."""
    rig = Rig(PX4, airborne=True)
    rig.landed = TAKEOFF
    try:
        msgs = rig.step(n=30)
        assert rig.mode_requests(msgs) == [] and len(rig.setpoints(msgs)) > 10
        rig.landed = IN_AIR
        assert rig.mode_requests(rig.step(n=12))
    finally:
        rig.close()


@pytest.mark.parametrize(("alt_m", "vz_mps", "taken"), [
    (18.8, -1.0, False),  # PX4 says IN_AIR 1.2 m short of its take-off altitude and climbs on
    (19.75, -1.0, True),  # within the band: the companion climbs the rest
    (18.5, 0.0, True),  # settled low: taken from where it stays
    (21.0, 0.5, False),  # still sinking towards it
])
def test_an_airborne_vehicle_is_taken_once_its_climb_has_settled(alt_m: float, vz_mps: float,
                                                               taken: bool):
    """Engaging waits while an airborne vehicle still climbs or sinks to the formation altitude (20 m),
    unless it is within 0.3 m: taken mid-climb, PX4 SIH finished the climb while it accelerated
    along the path and flew 1.2 m low for seconds. Waiting is said."""
    rig = Rig(PX4, airborne=True)
    rig.landed, rig.alt, rig.vz = TAKEOFF, 15.0, -1.5  # the companion comes up during the take-off
    try:
        rig.step(n=30)
        rig.landed, rig.alt, rig.vz = IN_AIR, alt_m, vz_mps
        msgs = rig.step(n=20)
        assert bool(rig.mode_requests(msgs)) == taken
        assert ("FCS ENGAGE: waiting for climb to end" in rig.daemon.statustexts) == (not taken)
        if not taken:
            rig.vz = 0.0
            assert rig.mode_requests(rig.step(n=5))  # settled: taken
    finally:
        rig.close()


def _navigate_at(rig: Rig, vel: tuple[float, float], ticks: int = 10) -> None:
    rig.step(n=25)
    rig.custom = rig.controlled
    rig.vel = vel
    rig.step(n=ticks)
    assert rig.daemon.phase == Phase.NAVIGATE


def _finish_by_trigger_radius(rig: Rig) -> None:
    gcs = Channel(rig.ap_b, 255, 190)
    gcs.send(mavlink.MAVLink_param_set_message(1, 191, b"FCS_RTP", 500.0, 9))


def test_finished_means_the_end_actions_setpoints_whatever_ends_the_path():
    """FCS_RTP = 500 (its maximum) consumes every trigger point of the 400 m path at once: FINISHED,
    and the hold's reference brakes to a standstill at Amax even while the vehicle reports 5.9 m/s;
    a vehicle that has not moved meanwhile is pulled on towards the point where the reference
    stopped (5.9^2 / (2 Amax) north)."""
    rig = Rig(PX4)
    try:
        _navigate_at(rig, (5.9, 0.0))
        _finish_by_trigger_radius(rig)
        sps = rig.setpoints(rig.step(n=20))
        assert rig.daemon.phase == Phase.FINISHED
        assert all(s.afx <= 1e-6 and abs(s.afy) < 1e-6 for s in sps)  # the feed-forward only brakes
        stop = math.ceil(8.0 / (AMAX * DT)) + 1  # from at most Vmax
        assert all(abs(s.afx) < 1e-6 for s in sps[stop:])
        ahead = rig.daemon._hold_ref_ne_m[0] - rig.pos[0]
        assert ahead == pytest.approx(5.9**2 / (2 * AMAX), abs=0.35)
        pull = min(Px4Offboard.hold_pull_per_s * ahead, HOLD_PULL_MPS)  # never at rest: no dead band
        assert all(s.vx == pytest.approx(pull, abs=1e-4) and abs(s.vy) < 1e-6 for s in sps[stop:])
    finally:
        rig.close()


def test_a_finished_vehicle_holds_the_point_where_it_stopped(caplog: pytest.LogCaptureFixture):
    caplog.set_level("INFO", logger="fcs_companion.mavlink.daemon")
    rig = Rig(PX4)
    try:
        _navigate_at(rig, (0.0, 0.0), ticks=2)
        _finish_by_trigger_radius(rig)
        rig.step(n=10)
        assert rig.daemon.phase == Phase.FINISHED
        rig.pos = (rig.pos[0] + 3.0, rig.pos[1])  # blown 3 m north of where it stopped
        back = rig.setpoints(rig.step(n=10))[-1]
        pull = min(Px4Offboard.hold_pull_per_s * (3.0 - HOLD_DEADBAND_M), HOLD_PULL_MPS)
        assert back.vx == pytest.approx(-pull, abs=0.01)
        assert abs(back.vy) < 1e-6
        assert "holding at (0.0, 0.0) m" in caplog.text.replace("-0.0", "0.0")
    finally:
        rig.close()


@pytest.mark.parametrize("east_bias_mps", [0.0, 0.4])
def test_a_vehicle_that_lags_the_brake_is_held_where_it_comes_to_rest(east_bias_mps: float,
                                                                      caplog: pytest.LogCaptureFixture):
    """PX4's wound-up velocity integrator: the vehicle brakes at 1.5 m/s^2 against the reference's 5 and
    comes to rest past the reference's stopping point. It is held there (not flown back), with the
    pull that stopped it kept and fading as the autopilot's integrator unwinds (P over I gain). So it
    is when the velocity estimate reads 0.4 m/s across the brake while the vehicle stands still (PX4
    SIH's estimate at rest): it has stopped advancing, and that is rest too."""
    caplog.set_level("INFO", logger="fcs_companion.mavlink.daemon")
    rig = Rig(PX4)
    try:
        _navigate_at(rig, (3.0, 0.0), ticks=2)
        _finish_by_trigger_radius(rig)
        speed, sps = 3.0, []
        for _ in range(40):
            speed = max(0.0, speed - 1.5 * DT)
            rig.vel = (speed, east_bias_mps)
            rig.pos = (rig.pos[0] + speed * DT, rig.pos[1])
            sps += rig.setpoints(rig.step())
        assert rig.daemon.phase == Phase.FINISHED
        rest = rig.pos
        assert rig.daemon._hold_ref_ne_m == pytest.approx(rest, abs=0.05)  # held where it stopped
        assert rest[0] > 3.0**2 / (2 * AMAX) + 1.5 * HOLD_DEADBAND_M  # past the reference's stop
        tail = [s.vx for s in sps[-10:]]
        assert all(v < -0.05 for v in tail)  # still pulling back against the integrator
        fade = math.exp(-DT / Px4Offboard.hold_unwind_s)
        assert [b / a for a, b in itertools.pairwise(tail)] == pytest.approx([fade] * 9, abs=0.02)
        assert "holding at" in caplog.text
    finally:
        rig.close()


def test_guided_holds_its_own_point_without_the_companions_pull():
    """ArduCopter GUIDED closes position under velocity targets itself: a held vehicle blown 3 m off
    gets zero velocity, not a second position loop that would ring against the autopilot's."""
    assert ArduPilotGuided.hold_pull_per_s == 0.0
    rig = Rig(APM, airborne=True)
    try:
        _navigate_at(rig, (0.0, 0.0), ticks=2)
        _finish_by_trigger_radius(rig)
        rig.step(n=10)
        assert rig.daemon.phase == Phase.FINISHED
        rig.pos = (rig.pos[0] + 3.0, rig.pos[1])
        back = rig.setpoints(rig.step(n=10))[-1]
        assert back.vx == 0.0 and back.vy == 0.0 and back.afx == 0.0
    finally:
        rig.close()


@pytest.mark.parametrize(("peer_phase", "east_m", "pushed"), [
    (None, 4.5, True), (Phase.OVERRIDDEN, 4.5, True), (Phase.NAVIGATE, 4.5, False),
    (Phase.FINISHED, 4.5, False), (Phase.NAVIGATE, 2.5, True), (Phase.FINISHED, 2.5, True)])
def test_a_peer_beside_a_holding_vehicle_pushes_it_aside(peer_phase, east_m, pushed):
    """The hold keeps the FCM's separation (within two escape radii): a peer that no companion flies
    4.5 m east pushes the held vehicle west. A peer that a companion flies (navigating, or holding
    too) keeps its distance itself, and pushes the holder at rest only from within Re (3 m). The
    holder stays an obstacle itself (its positions are relayed)."""
    rig = Rig(PX4)
    peer = Channel(rig.sw_b, 2, 1)
    companion = Channel(rig.sw_b, 2, COMPANION_COMPID)
    frame: LocalFrame = rig.frame
    try:
        _navigate_at(rig, (0.0, 0.0), ticks=2)
        _finish_by_trigger_radius(rig)
        rig.step(n=10)
        assert rig.daemon._hold_bias_mps is not None  # at rest
        relays = len(rig.sw_rx)
        sps = []
        for k in range(5):
            if peer_phase is not None:
                companion.send(companion_heartbeat(peer_phase))
            peer.send(encode_global_position(frame, 10_000 + 100 * k, (0.0, east_m), 20.0, (0.0, 0.0)))
            sps += rig.setpoints(rig.step())
        assert rig.daemon.phase == Phase.FINISHED
        if pushed:
            assert all(s.vy < 0.0 and s.afy < 0.0 for s in sps[1:])
        else:
            assert all(abs(s.vy) < 1e-6 and abs(s.afy) < 1e-6 for s in sps[1:])
        gpi = [m for m in rig.sw_rx[relays:] if m.get_type() == "GLOBAL_POSITION_INT"]
        assert len(gpi) >= 5
    finally:
        rig.close()


@pytest.mark.parametrize(("peer_phase", "holder_speed", "gives_way"), [
    (None, 0.0, True), (Phase.OVERRIDDEN, 0.0, True), (Phase.NAVIGATE, 0.0, False),
    (Phase.FINISHED, 0.0, False), (Phase.FINISHED, 0.5, True)])
def test_a_holding_vehicle_dodges_early_only_a_peer_no_companion_flies(peer_phase, holder_speed,
                                                                        gives_way):
    """A peer 8 m north closing at 6 m/s: within the escape horizon (1 s) it would come within Re,
    but it is beyond the hold's safety distance (2 Re = 6 m). A peer whose companion navigates gives
    way itself (its escape predicts the holder as still): the holder stays. So it does for a peer
    whose companion holds, once the holder is at rest; still moving (0.5 m/s), it gives way to
    that one. One without a companion HEARTBEAT, or whose companion is overridden (a pilot flies
    it), is dodged by the escape system."""
    rig = Rig(PX4)
    peer = Channel(rig.sw_b, 2, 1)
    companion = Channel(rig.sw_b, 2, COMPANION_COMPID)
    frame: LocalFrame = rig.frame
    try:
        _navigate_at(rig, (0.0, 0.0), ticks=2)
        _finish_by_trigger_radius(rig)
        rig.vel = (holder_speed, 0.0)
        rig.step(n=10)
        assert (rig.daemon._hold_bias_mps is None) == (holder_speed > 0.0)  # at rest, or not yet
        escapes = rig.daemon.counters["escapes"]
        sps = []
        for k in range(3):
            if peer_phase is not None:
                companion.send(companion_heartbeat(peer_phase))
            north = 8.0 - 0.6 * k
            peer.send(encode_global_position(frame, 10_000 + 100 * k, (north, 0.0), 20.0, (-6.0, 0.0)))
            sps += rig.setpoints(rig.step())
        assert rig.daemon.phase == Phase.FINISHED
        moved = max(math.hypot(s.vx, s.vy) for s in sps[1:])
        if gives_way:
            assert rig.daemon.counters["escapes"] > escapes and moved > 0.2
        else:
            assert rig.daemon.counters["escapes"] == escapes and moved < 1e-6
    finally:
        rig.close()


@pytest.mark.parametrize("autopilot", [PX4, APM])
def test_px4_is_pulled_back_onto_its_track_and_guided_is_not(autopilot):
    """A vehicle that flies its setpoints' speed north but drifts 0.5 m/s east: on PX4, whose velocity
    loop does not close position, the setpoint carries a pull west beside V_ref once the drift is
    beyond the dead band, growing with it at the track's gain; ArduPilot's GUIDED closes position
    itself (the setpoint is V_ref)."""
    rig = Rig(autopilot)
    try:
        _navigate_at(rig, (0.0, 0.0), ticks=2)
        pulls = []
        for _ in range(30):
            sp = rig.setpoints(rig.step())[-1]
            vref = rig.daemon.vref.vref_ne_mps[0]
            pulls.append(sp.vy - vref[1])
            rig.vel = (sp.vx, 0.5)
            rig.pos = (rig.pos[0] + 0.1 * sp.vx, rig.pos[1] + 0.05)
        assert rig.daemon.phase == Phase.NAVIGATE
        assert rig.daemon.stats()["cross_track_max_cm"] >= 100
        if autopilot == PX4:
            inside = int(TRACK_DEADBAND_M / 0.05)  # ticks of 5 cm drift within the dead band
            assert all(abs(p) < 1e-6 for p in pulls[:inside])
            assert pulls[-1] < pulls[20] < -0.1
            # Beyond the band the pull grows by the gain times each tick's drift (until it
            # saturates or the drift it causes counts against it: here the vehicle ignores it).
            assert pulls[inside + 5] - pulls[inside + 6] == pytest.approx(
                Px4Offboard.track_pull_per_s * 0.05, rel=0.1)
        else:
            assert all(abs(p) < 1e-6 for p in pulls)
    finally:
        rig.close()


def test_px4_z_target_is_trimmed_onto_the_measured_altitude():
    """PX4 holds z in its own local frame: a vehicle sitting level 0.9 m under the formation altitude in
    the mission's frame gets a z target that climbs at the trim's rate; none before it is ours, far
    from the altitude, or while it still climbs."""
    rig = Rig(PX4, airborne=True)
    try:
        rig.alt = 19.1  # the formation's is 20 m
        before = rig.setpoints(rig.step(n=25))  # not yet in OFFBOARD: the trim must not wind up
        assert before and all(s.z == pytest.approx(-20.0, abs=1e-4) for s in before)
        rig.custom = rig.controlled
        sps = rig.setpoints(rig.step(n=50))
        assert rig.daemon.phase == Phase.NAVIGATE
        # 5 s of a 0.9 m gap at 0.2 /s: the target is 0.9 m higher for every 5 s; the vehicle here never moves
        climbed = -sps[-1].z - 20.0
        assert climbed == pytest.approx(Px4Offboard.alt_trim_per_s * 0.9 * len(sps) * DT, rel=0.15)
        assert all(b.z <= a.z + 1e-9 for a, b in itertools.pairwise(sps))  # only ever up
        for alt, vz in ((10.0, 0.0), (19.1, -1.0)):  # far below (another mode's work), or still climbing
            rig.alt, rig.vz = alt, vz
            held = rig.setpoints(rig.step(n=20))
            assert {round(s.z, 4) for s in held[2:]} == {round(held[2].z, 4)}, (alt, vz)
    finally:
        rig.close()


def test_ardupilot_z_needs_no_trim():
    """ArduPilot's vz comes from the companion's altitude loop on the measured altitude: no trim."""
    rig = Rig(APM, airborne=True)
    try:
        rig.alt = 19.1
        _navigate_at(rig, (0.0, 0.0), ticks=40)
        sps = rig.setpoints(rig.step(n=10))
        assert all(s.z == pytest.approx(-20.0, abs=1e-4) for s in sps)
        # climb at 1 /s on what lies beyond the dead band
        assert all(s.vz == pytest.approx(-(0.9 - 0.1), abs=0.02) for s in sps)
    finally:
        rig.close()


def test_leaving_the_guide_path_s_corridor_is_said_once_per_excursion():
    """A navigating vehicle farther than Rtp from its guide path gets one STATUSTEXT (and a count)
    when it leaves the corridor, none while it stays out, and another only after coming back in."""
    rig = Rig(PX4)
    try:
        _navigate_at(rig, (0.0, 0.0), ticks=2)
        rtp = rig.daemon.tc.state.params.trigger_radius_m
        said = [t for t in rig.daemon.statustexts if t.startswith("FCS off path")]
        assert said == [] and rig.daemon.counters["corridor_exits"] == 0
        for east in (rtp + 10.0, rtp + 12.0, 0.0, rtp + 20.0):
            rig.pos = (rig.pos[0], east)
            rig.step(n=3)
        said = [t for t in rig.daemon.statustexts if t.startswith("FCS off path")]
        assert rig.daemon.phase == Phase.NAVIGATE
        assert said == [f"FCS off path: {rtp + 10:.0f} m > Rtp {rtp:.0f} m (formation)",
                        f"FCS off path: {rtp + 20:.0f} m > Rtp {rtp:.0f} m (formation)"]
        assert rig.daemon.counters["corridor_exits"] == 2
        assert rig.daemon.stats()["path_dev_max_cm"] == pytest.approx((rtp + 20.0) * 100.0, abs=5)
    finally:
        rig.close()
