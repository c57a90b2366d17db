"""Autopilot strategies (masks, mode requests, detection) and the daemon's firmware-driven behaviour,
run in-process on in-memory links with a manual clock (fast and deterministic)."""

from __future__ import annotations

import math

import pytest

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.autopilots import (
    ARDUPILOT_MASK_ACCEL,
    ARDUPILOT_MASK_VELOCITY,
    ARDUPILOT_MASK_VELOCITY_ACCEL,
    PX4_MASK_VELOCITY_ACCEL_Z,
    ArduPilotGuided,
    Px4Offboard,
    detect,
)
from fcs_companion.mavlink.daemon import Daemon, DaemonConfig, ManualClock, Phase, SimClock
from fcs_companion.mavlink.link import Channel, mavlink, memory_pair
from fcs_companion.mavlink.packets import encode_global_position
from fcs_companion.mission import parse_mission, resolve

PX4, APM = mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
PX4_POSCTL, PX4_OFFBOARD, APM_LOITER, APM_GUIDED = 3 << 16, 6 << 16, 5, 4

MISSION = """
version: 1
name: unit
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
guide_paths:
  - {name: north, points_ne_m: [[0, 0], [400, 0]]}
  - {name: east, points_ne_m: [[0, 0], [0, 400]]}
  - {name: short, points_ne_m: [[0, 0], [60, 0]]}
formations:
  - {name: alpha, altitude_m: 20, guide_path: north, end_action: hold,
     vehicles: {sysids: [1, 2], vmax_mps: 8, amax_mps2: 5}}
  - {name: beta, altitude_m: 25, guide_path: short, end_action: land,
     vehicles: {sysids: [3, 4], vmax_mps: 8, amax_mps2: 5}}
"""

# ------------------------------------------------------------------ strategies


def _used(mask: int) -> set[str]:
    names = ["x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "force", "yaw", "yaw_rate"]
    return {n for k, n in enumerate(names) if not mask & (1 << k) and n != "force"}


def test_masks():
    assert PX4_MASK_VELOCITY_ACCEL_Z == 0x0D23
    assert _used(PX4_MASK_VELOCITY_ACCEL_Z) == {"z", "vx", "vy", "afx", "afy"}
    assert ARDUPILOT_MASK_ACCEL == 0x0C3F and _used(ARDUPILOT_MASK_ACCEL) == {"afx", "afy", "afz"}
    assert ARDUPILOT_MASK_VELOCITY_ACCEL == 0x0C07
    assert _used(ARDUPILOT_MASK_VELOCITY_ACCEL) == {"vx", "vy", "vz", "afx", "afy", "afz"}
    assert ARDUPILOT_MASK_VELOCITY == 0x0DC7 and _used(ARDUPILOT_MASK_VELOCITY) == {"vx", "vy", "vz"}


def test_detection():
    assert isinstance(detect(12), Px4Offboard)
    ap = detect(3, "velocity-accel")
    assert isinstance(ap, ArduPilotGuided) and ap.layout == "velocity-accel"
    assert detect(8) is None and detect(0) is None
    with pytest.raises(ValueError):
        ArduPilotGuided("bogus")  # type: ignore[arg-type]


def test_mode_recognition_and_requests():
    px4, apm = Px4Offboard(), ArduPilotGuided()
    assert px4.is_controlled_mode(1 | 128, PX4_OFFBOARD)
    assert px4.is_controlled_mode(1, PX4_OFFBOARD | (3 << 24))  # any sub mode
    assert not px4.is_controlled_mode(1, PX4_POSCTL) and not px4.is_controlled_mode(0, PX4_OFFBOARD)
    assert px4.controlled_custom_mode() == PX4_OFFBOARD
    r = px4.mode_request(7)
    assert (r.command, r.param1, r.param2, r.target_system, r.target_component) == (176, 1, 6, 7, 1)
    assert apm.is_controlled_mode(1 | 128, APM_GUIDED) and not apm.is_controlled_mode(1, APM_LOITER)
    r = apm.mode_request(7)
    assert (r.command, r.param1, r.param2) == (176, 1, 4)
    assert px4.setpoint_timeout_s == 1.0 and apm.setpoint_timeout_s == 3.0


def test_end_action_commands():
    px4, apm = Px4Offboard(), ArduPilotGuided()
    assert px4.end_action_command("hold", 1) is None and apm.end_action_command("hold", 1) is None
    land = px4.end_action_command("land", 2)
    assert land.command == mavlink.MAV_CMD_NAV_LAND and math.isnan(land.param5)
    assert apm.end_action_command("land", 2).param5 == 0
    assert px4.end_action_command("rtl", 2).command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
    m = px4.end_action_command("mission", 2)
    assert (m.command, m.param2, m.param3) == (176, 4, 4)
    assert (apm.end_action_command("mission", 2).param2) == 3


def test_setpoint_layouts():
    kw = dict(alt_target_m=30.0, alt_m=28.0, vel_next_ne_mps=(1.5, -0.5), accel_ne_mps2=(2.0, 1.0))
    p = Px4Offboard().setpoint(**kw)
    assert (p.type_mask, p.z, p.vx, p.vy, p.afx, p.afy) == (0x0D23, -30.0, 1.5, -0.5, 2.0, 1.0)
    a = ArduPilotGuided("accel").setpoint(**kw)
    assert (a.type_mask, a.afx, a.afy, a.afz) == (0x0C3F, 2.0, 1.0, 0.0)
    v = ArduPilotGuided().setpoint(**kw)  # the default
    assert v.type_mask == 0x0C07 and (v.vx, v.vy) == (1.5, -0.5)
    assert v.vz == pytest.approx(-1.9)  # 2 m low: climb (NED negative) for the 1.9 m beyond the dead band
    assert ArduPilotGuided("velocity-accel").setpoint(**{**kw, "alt_m": 30.5}).vz == pytest.approx(0.4)
    assert ArduPilotGuided("velocity-accel").setpoint(**{**kw, "alt_m": 29.95}).vz == 0.0  # within 0.1 m
    assert ArduPilotGuided().setpoint(**{**kw, "alt_m": 20.0}).vz == pytest.approx(-2.0)  # limited to 2 m/s


# ------------------------------------------------------------------ the daemon, in-process


class Rig:
    """A daemon between a fake autopilot and a fake swarm, all in memory, time by hand.

    The vehicle starts on the ground (disarmed, EXTENDED_SYS_STATE ON_GROUND) and takes off at
    ``takeoff_ms`` of its boot time: armed, in the air at 20 m, as an operator flies it up after the
    companion came up. ``airborne=True``: armed and in the air from the start (a restart in flight);
    ``landed_state=False``: no EXTENDED_SYS_STATE at all."""

    def __init__(self, autopilot=PX4, sysid=1, lockstep=False, engage=True, airborne=False, landed_state=True,
                 takeoff_ms=2000, mission=MISSION, **cfg):
        self.resolved = resolve(parse_mission(mission))
        self.frame: LocalFrame = self.resolved.frame
        self.clock = SimClock() if lockstep else ManualClock(100.0)
        ap_a, self.ap_b = memory_pair()
        sw_a, self.sw_b = memory_pair()
        self.sysid = sysid
        config = DaemonConfig(sysid=sysid, lockstep=lockstep, engage=engage, **cfg)
        self.daemon = Daemon(self.resolved, config,
                             Channel(ap_a, sysid, 191), Channel(sw_a, sysid, 1), self.clock, ManualClock())
        self.ap = Channel(self.ap_b, sysid, 1)
        self.net = Channel(self.sw_b, 250, 1)
        self.autopilot = autopilot
        self.airborne = airborne
        self.landed_state = landed_state
        self.takeoff_ms = takeoff_ms
        self.custom = PX4_POSCTL if autopilot == PX4 else APM_LOITER
        self.landed: int | None = None
        """An EXTENDED_SYS_STATE landed_state to send instead of the one of ``airborne``."""
        self.pos, self.vel, self.alt = (0.0, 0.0), (0.0, 0.0), 20.0
        self.vz = 0.0
        """Vertical velocity reported [m/s, NED: climbing is negative]."""
        self.tb = 0
        self.ap_rx: list = []
        self.sw_rx: list = []
        self.daemon.start()

    def close(self):
        for ch in (self.daemon.autopilot, self.daemon.swarm, self.ap, self.net):
            ch.close()

    @property
    def controlled(self):
        return PX4_OFFBOARD if self.autopilot == PX4 else APM_GUIDED

    def heartbeat(self):
        base = 1 | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.airborne else 0)
        self.ap.send(mavlink.MAVLink_heartbeat_message(2, self.autopilot, base, self.custom, 4, 3))
        if self.landed_state:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR if self.airborne else mavlink.MAV_LANDED_STATE_ON_GROUND
            landed = landed if self.landed is None else self.landed
            self.ap.send(mavlink.MAVLink_extended_sys_state_message(0, landed))

    def position(self):
        alt = self.alt if self.airborne else 0.0
        self.ap.send(encode_global_position(self.frame, self.tb, self.pos, alt, self.vel, self.vz))

    def step(self, dt=0.1, hb=True, gpi=True, n=1):
        """Advance time, send telemetry, let the daemon run; returns what it sent to the autopilot."""
        out = []
        for _ in range(n):
            self.tb += round(dt * 1000)
            self.airborne = self.airborne or self.tb >= self.takeoff_ms
            if hb:
                self.heartbeat()
            if gpi:
                self.position()
            if isinstance(self.clock, SimClock):
                self.ap.send(mavlink.MAVLink_system_time_message(0, self.tb))
            else:
                self.clock.advance(dt)
            self.daemon.service()
            got = self.ap.receive()
            self.sw_rx.extend(self.net.receive())
            out.extend(got)
        self.ap_rx.extend(out)
        return out

    def setpoints(self, msgs):
        return [m for m in msgs if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]

    def mode_requests(self, msgs):
        return [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == 176]


def _engage(rig):
    msgs = rig.step(n=25)
    assert rig.daemon.phase == Phase.ENGAGE
    rig.custom = rig.controlled
    msgs += rig.step(n=2)
    assert rig.daemon.phase == Phase.NAVIGATE
    return msgs


@pytest.mark.parametrize("autopilot,mask,param2", [(PX4, 0x0D23, 6), (APM, 0x0C07, 4)])
def test_daemon_prestreams_then_requests_mode_then_navigates(autopilot, mask, param2):
    rig = Rig(autopilot)
    try:
        msgs = rig.step(n=25)
        first_sp = next(i for i, m in enumerate(msgs) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
        first_req = next(i for i, m in enumerate(msgs) if m.get_type() == "COMMAND_LONG" and m.command == 176)
        sps_before = [m for m in msgs[:first_req] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        assert first_sp < first_req and len(sps_before) >= 11  # > 1 s at 10 Hz before the request
        req = msgs[first_req]
        assert (req.param1, req.param2, req.target_system, req.target_component) == (1, param2, 1, 1)
        assert all(s.type_mask == mask and s.coordinate_frame == 1 and s.z == -20.0 for s in sps_before)
        assert all(abs(s.vx) < 1e-6 and abs(s.afx) < 1e-6 for s in sps_before)  # hover hold
        assert any(m.get_type() == "COMMAND_LONG" and m.command == 511 and m.param1 == 33
                   and m.param2 == 100_000 for m in msgs)
        rig.custom = rig.controlled
        nav = rig.setpoints(rig.step(n=10))
        assert rig.daemon.phase == Phase.NAVIGATE and len(nav) == 10
        assert all(s.type_mask == mask for s in nav)
        assert nav[-1].afx > 1.0 and nav[-1].vx > 0  # guidance pulls north along the path
        texts = [m.text for m in rig.ap_rx if m.get_type() == "STATUSTEXT"]
        for phase in ("PRESTREAM", "ENGAGE", "NAVIGATE"):
            assert any(phase in t for t in texts)
    finally:
        rig.close()


def _fly(rig, vel, n=1):
    """n ticks with the vehicle reporting ``vel`` and moving by it (a vehicle that does not move is
    re-synchronised at once); the setpoints sent."""
    out = []
    for _ in range(n):
        rig.vel = vel
        rig.pos = (rig.pos[0] + vel[0] * 0.1, rig.pos[1] + vel[1] * 0.1)
        out += rig.setpoints(rig.step())
    return out


def test_velocity_is_the_reference_velocity_stepped_by_the_plant_model():
    """V_ref(t+1) = sat(V_ref(t) + A dt, Vmax): from the measured velocity when navigation starts, then
    from the last setpoint whatever the measured velocity says, until the two diverge by more than
    2 m/s for 2 s (20 ticks) in a row; then from the measured velocity again."""
    dt = 0.1
    rig = Rig(PX4)
    try:
        rig.step(n=25)
        rig.custom = rig.controlled
        first = _fly(rig, (2.0, 0.0))[-1]
        assert rig.daemon.phase == Phase.NAVIGATE
        assert first.vx == pytest.approx(2.0 + first.afx * dt, abs=1e-4)  # engaging: from the measured
        prev = first
        for sp in _fly(rig, (first.vx - 0.1, 0.0), n=3):  # the vehicle lags a little: no matter
            assert sp.vx == pytest.approx(min(prev.vx + sp.afx * dt, 8.0), abs=1e-4)
            prev = sp
        held = _fly(rig, (-0.5, 0.0), n=20)  # it does not follow at all: 20 divergent ticks, re-synced
        assert held[18].vx > 2.5 and held[19].vx == pytest.approx(-0.5 + held[19].afx * dt, abs=1e-4)
        assert rig.daemon.stats()["vref_resyncs"] == 1
    finally:
        rig.close()


def test_own_position_triggers_the_tick_even_just_after_a_timer_tick():
    """A position that comes just after a fallback timer tick still gets its setpoint at once, so the
    timer cannot stay ahead of the positions and set the latency; a burst of positions after an
    arrival-triggered tick does not burst setpoints, and its position is used half a period later."""
    rig = Rig(PX4)
    try:
        _engage(rig)
        assert len(rig.setpoints(rig.step(dt=0.15, hb=False, gpi=False))) == 1  # the fallback timer
        for _ in range(5):
            assert len(rig.setpoints(rig.step(dt=0.02, hb=False))) == 1  # the position, at once
            assert rig.setpoints(rig.step(dt=0.08, hb=False, gpi=False)) == []  # no timer tick now
        assert len(rig.setpoints(rig.step(dt=0.1, hb=False))) == 1
        assert rig.setpoints(rig.step(dt=0.01, hb=False)) == []  # 10 ms after the last one: a burst
        # ... whose position waits half a period after the last tick, not for the fallback timer
        assert rig.daemon.service() == pytest.approx(0.04)
        assert rig.setpoints(rig.step(dt=0.03, hb=False, gpi=False)) == []
        assert len(rig.setpoints(rig.step(dt=0.01, hb=False, gpi=False))) == 1
        assert rig.setpoints(rig.step(dt=0.05, hb=False, gpi=False)) == []
        assert rig.daemon.stats()["latency_p50_us"] >= 0
    finally:
        rig.close()


def test_wall_clock_tick_runs_before_the_swarm_is_read():
    """On the wall clock the peers are read after the tick's setpoint is sent (off the latency
    path), in the same wake-up; the next tick uses them."""
    rig = Rig(PX4)
    try:
        _engage(rig)
        seen: list[int] = []
        send = rig.daemon._send_setpoint
        rig.daemon._send_setpoint = lambda sp: (seen.append(len(rig.daemon.peers.entries)), send(sp))
        peer = Channel(rig.sw_b, 2, 1)
        peer.send(encode_global_position(rig.frame, 500, (5.0, 0.0), 20.0, (0.0, 0.0)))
        assert len(rig.setpoints(rig.step(hb=False))) == 1
        assert seen == [0] and 2 in rig.daemon.peers.entries  # read after the setpoint left
        rig.step(hb=False)
        assert seen == [0, 1]
    finally:
        rig.close()


def test_foreign_mode_change_stops_at_once_and_never_reengages():
    rig = Rig(PX4)
    try:
        _engage(rig)
        rig.custom = PX4_POSCTL  # the pilot takes over
        rig.heartbeat()
        rig.daemon.service()  # the heartbeat alone, no tick yet
        assert rig.daemon.phase == Phase.OVERRIDDEN
        later = rig.step(n=60)
        assert rig.setpoints(later) == [] and rig.mode_requests(later) == []
        assert rig.daemon.phase == Phase.OVERRIDDEN
    finally:
        rig.close()


def test_no_engage_waits_for_the_operator():
    rig = Rig(APM, engage=False)
    try:
        msgs = rig.step(n=40)
        assert rig.daemon.phase == Phase.ENGAGE and rig.mode_requests(msgs) == []
        assert len(rig.setpoints(msgs)) > 30  # still streaming, so the switch can be accepted
        rig.custom = APM_GUIDED
        rig.step(n=2)
        assert rig.daemon.phase == Phase.NAVIGATE
    finally:
        rig.close()


def _escape_counts(msgs):
    return [m.value for m in msgs if m.get_type() == "NAMED_VALUE_INT" and m.name == "FCS_ESC"]


def test_escapes_are_reported_to_the_autopilot_count_before_setpoint_statustext_rate_limited():
    rig = Rig(PX4)
    try:
        quiet = _engage(rig)
        counts = _escape_counts(quiet)
        assert len(counts) >= 2 and set(counts) == {0}  # 1 Hz while nothing happens: a measured 0
        peer = Channel(rig.sw_b, 2, 1)
        msgs = []
        for k in range(60):  # a peer 0.3 m away for 6 s: too close under any escape horizon
            peer.send(encode_global_position(rig.frame, 1000 + 100 * k, (0.3, 0.0), 20.0, (0.0, 0.0)))
            msgs += rig.step(hb=k % 10 == 0)
        escapes = rig.daemon.counters["escapes"]
        assert escapes >= 50
        # Every escape tick reports the new count at once, before that tick's setpoint.
        for n in range(1, escapes + 1):
            i = next(i for i, m in enumerate(msgs) if m.get_type() == "NAMED_VALUE_INT" and m.value == n)
            after = [m.get_type() for m in msgs[i + 1:] if m.get_type() != "STATUSTEXT"]
            assert after[0] == "SET_POSITION_TARGET_LOCAL_NED"
        assert _escape_counts(msgs)[-1] == escapes
        # A ground station is told in words too, at most every 5 s: at the first escape and 5 s (one
        # escape a tick, 50 escapes) later.
        texts = [m for m in msgs if m.get_type() == "STATUSTEXT" and "escape" in m.text]
        numbers = [int(t.text.removeprefix("FCS escape: ").removesuffix(" since start")) for t in texts]
        assert len(numbers) == 2 and numbers[0] == 1 and 50 <= numbers[1] - numbers[0] <= 51
        assert all(t.severity == mavlink.MAV_SEVERITY_WARNING for t in texts)
        # The swarm link carries the words, not the count: peers have no use for it.
        assert _escape_counts(rig.sw_rx) == []
        assert any(m.get_type() == "STATUSTEXT" and "escape" in m.text for m in rig.sw_rx)
    finally:
        rig.close()


def test_heartbeat_loss_stops_commanding_and_return_never_reengages():
    rig = Rig(PX4)
    try:
        _engage(rig)
        silent = rig.step(n=35, hb=False)
        assert rig.daemon.phase == Phase.LOST
        lost_at = next(i for i, m in enumerate(silent) if m.get_type() == "STATUSTEXT" and "LOST" in m.text)
        assert rig.setpoints(silent[lost_at:]) == []
        rig.custom = PX4_POSCTL  # PX4 fell back while the link was down
        back = rig.step(n=40)
        assert rig.daemon.phase == Phase.ENGAGE and rig.mode_requests(back) == []
        rig.custom = PX4_OFFBOARD  # only the operator puts it back
        rig.step(n=2)
        assert rig.daemon.phase == Phase.NAVIGATE
    finally:
        rig.close()


def test_stale_own_position_brakes_to_hover():
    rig = Rig(PX4)
    try:
        _engage(rig)
        rig.vel = (5.0, 0.0)
        rig.step(n=3)
        stale = rig.setpoints(rig.step(n=30, gpi=False))
        assert rig.daemon.phase == Phase.NAVIGATE
        assert stale[-1].vx == pytest.approx(0.0, abs=1e-6) and stale[-1].afx == pytest.approx(0.0, abs=1e-6)
        assert any(s.afx < -1.0 for s in stale)  # it braked
        assert any("stale" in t for t in rig.daemon.statustexts)
    finally:
        rig.close()


def test_end_action_land_hands_off_without_override():
    rig = Rig(PX4, sysid=3)
    try:
        rig.pos = (20.0, 0.0)  # every trigger point of the 60 m path is within Rtp
        msgs = rig.step(n=25)
        rig.custom = rig.controlled
        msgs += rig.step(n=2)
        assert rig.daemon.phase == Phase.FINISHED
        assert any("NAVIGATE" in t for t in rig.daemon.statustexts)
        lands = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == mavlink.MAV_CMD_NAV_LAND]
        assert len(lands) == 1
        rig.custom = (4 << 16) | (6 << 24)  # AUTO.LAND
        after = rig.step(n=20)
        assert rig.daemon.phase == Phase.FINISHED and rig.setpoints(after[2:]) == []
    finally:
        rig.close()


def test_lockstep_tick_on_system_time_with_relay_first():
    rig = Rig(PX4, lockstep=True)
    try:
        msgs = rig.step(n=25)
        assert rig.daemon.phase == Phase.ENGAGE
        sps = rig.setpoints(msgs)
        assert sps and all(s.time_boot_ms % 100 == 0 for s in sps)
        assert sps[-1].time_boot_ms == rig.tb  # the tick's setpoint carries SYSTEM_TIME's time
        relays = [m for m in rig.sw_rx if m.get_type() == "GLOBAL_POSITION_INT"]
        assert relays and relays[-1].time_boot_ms == rig.tb and relays[-1].get_srcComponent() == 1
        rig.custom = PX4_OFFBOARD
        rig.step(n=2)
        # a peer 4 m east, relayed by the network just before this tick's SYSTEM_TIME
        rig.tb += 100
        rig.heartbeat()
        rig.position()
        peer = encode_global_position(rig.frame, rig.tb, (0.0, 4.0), 20.0, (0.0, 0.0))
        Channel(rig.sw_b, 2, 1).send(peer)
        rig.ap.send(mavlink.MAVLink_system_time_message(0, rig.tb))
        rig.daemon.service()
        sp = rig.setpoints(rig.ap.receive())[-1]
        assert sp.time_boot_ms == rig.tb and sp.afy < -1.0  # separation pushes it west
        # without a new SYSTEM_TIME nothing is ticked
        rig.position()
        rig.daemon.service()
        assert rig.setpoints(rig.ap.receive()) == []
        # time going back is ignored
        rig.ap.send(mavlink.MAVLink_system_time_message(0, rig.tb - 500))
        rig.daemon.service()
        assert rig.setpoints(rig.ap.receive()) == [] and rig.daemon.counters["lockstep_time_backwards"] == 1
    finally:
        rig.close()


def test_unsupported_autopilot_never_commanded():
    rig = Rig(autopilot=mavlink.MAV_AUTOPILOT_GENERIC)
    try:
        msgs = rig.step(n=30)
        assert rig.daemon.phase == Phase.WAIT_AUTOPILOT and rig.setpoints(msgs) == []
        assert rig.daemon.counters["unknown_autopilot"] > 0
    finally:
        rig.close()
