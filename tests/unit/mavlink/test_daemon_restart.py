"""A companion that comes up with its vehicle already flying (a restart in flight) does not take it
back by itself: in-process daemon on in-memory links with a manual clock."""

from __future__ import annotations

import pytest
from test_autopilots import APM, APM_GUIDED, MISSION, PX4, PX4_OFFBOARD, PX4_POSCTL, Rig

from fcs_companion.mavlink.daemon import Phase
from fcs_companion.mavlink.link import Channel, mavlink
from fcs_companion.mavlink.restart import StartInFlight

ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | 1
REENGAGE = MISSION + "companion: {reengage_after_restart: true}\n"


@pytest.mark.parametrize(("armed", "landed", "at_altitude", "flying"), [
    (False, mavlink.MAV_LANDED_STATE_IN_AIR, True, False),  # disarmed is on the ground, whatever it says
    (True, mavlink.MAV_LANDED_STATE_IN_AIR, False, True),  # the autopilot's word over the altitude
    (True, mavlink.MAV_LANDED_STATE_LANDING, True, True),
    (True, mavlink.MAV_LANDED_STATE_ON_GROUND, True, False),
    (True, mavlink.MAV_LANDED_STATE_TAKEOFF, False, False),  # an operator's take-off: a normal start
    (True, mavlink.MAV_LANDED_STATE_UNDEFINED, True, True),  # no landed state: armed and at altitude
    (True, None, True, True),
    (True, None, False, False),
])
def test_in_the_air_from_armed_flag_landed_state_or_altitude(armed, landed, at_altitude, flying):
    sif = StartInFlight(reengage=False)
    sif.on_heartbeat(ARMED if armed else 1)
    if landed is not None:
        sif.on_extended_sys_state(landed)
    assert sif.airborne(at_altitude) is flying
    assert sif.judge(at_altitude) is flying and sif.holds_back is flying


def test_judged_once_and_released_by_the_operator_or_the_mission():
    sif = StartInFlight(reengage=False)
    sif.on_heartbeat(ARMED)
    assert sif.judge(at_altitude=True) and sif.holds_back
    sif.on_heartbeat(1)  # landed and disarmed later: the judgement of the start stands
    assert sif.judge(at_altitude=False) and sif.holds_back
    sif.release()
    assert not sif.holds_back
    allowed = StartInFlight(reengage=True)
    allowed.on_heartbeat(ARMED)
    assert allowed.judge(at_altitude=True) and not allowed.holds_back


@pytest.mark.parametrize(("autopilot", "landed_state"), [(APM, True), (PX4, False)])
def test_started_in_flight_streams_and_waits_for_the_operator(autopilot, landed_state):
    """Armed, in the air, in LOITER / POSCTL when the companion comes up: hold setpoints, no mode
    request, a STATUSTEXT that says it waits; the operator's switch starts navigation; an override
    after that is final, as ever. PX4 here sends no EXTENDED_SYS_STATE (armed at altitude)."""
    rig = Rig(autopilot, airborne=True, landed_state=landed_state)
    try:
        msgs = rig.step(n=80)
        assert rig.daemon.phase == Phase.ENGAGE
        assert rig.mode_requests(msgs) == []
        assert len(rig.setpoints(msgs)) > 60  # the stream the operator's switch needs
        mode = "GUIDED" if autopilot == APM else "OFFBOARD"
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert f"FCS ENGAGE: in air at start, waiting for {mode}" in texts, texts
        rig.custom = rig.controlled
        nav = rig.setpoints(rig.step(n=10))
        assert rig.daemon.phase == Phase.NAVIGATE and nav[-1].afx > 1.0  # resumes along the path
        rig.custom = APM_GUIDED + 1 if autopilot == APM else PX4_POSCTL
        later = rig.step(n=60)
        assert rig.daemon.phase == Phase.OVERRIDDEN
        assert rig.mode_requests(later) == [] and rig.setpoints(later[3:]) == []
    finally:
        rig.close()


def test_started_in_flight_reengages_when_the_mission_allows_it():
    rig = Rig(PX4, airborne=True, mission=REENGAGE)
    try:
        msgs = rig.step(n=25)
        reqs = rig.mode_requests(msgs)
        assert reqs and (reqs[0].param1, reqs[0].param2) == (1, 6)
        assert "FCS ENGAGE: in air at start, requesting OFFBOARD" in rig.daemon.statustexts
        rig.custom = PX4_OFFBOARD
        rig.step(n=2)
        assert rig.daemon.phase == Phase.NAVIGATE
    finally:
        rig.close()


@pytest.mark.parametrize("autopilot", [PX4, APM])
def test_started_in_flight_in_the_controlled_mode_waits_for_the_operator(autopilot):
    """Still in OFFBOARD (PX4's offboard-loss failsafe had not fired yet) or GUIDED (ArduPilot stays in
    GUIDED when its companion dies): a restart holds the vehicle there and does not navigate, so a
    crash-looping daemon cannot fly it on each time; the operator's word is selecting the mode again
    or writing FCS_ENGAGE."""
    mode = "GUIDED" if autopilot == APM else "OFFBOARD"
    for word in ("reselect", "FCS_ENGAGE"):
        rig = Rig(autopilot, airborne=True)
        rig.custom = rig.controlled
        gcs = Channel(rig.ap_b, 255, 190)
        try:
            msgs = rig.step(n=40)
            assert rig.daemon.phase == Phase.ENGAGE and rig.mode_requests(msgs) == []
            assert f"FCS ENGAGE: in air at start: re-select {mode}" in rig.daemon.statustexts
            holds = rig.setpoints(msgs)
            assert len(holds) > 20 and all(abs(sp.afx) < 1e-6 and abs(sp.afy) < 1e-6 for sp in holds)
            if word == "reselect":
                rig.custom = APM_GUIDED + 1 if autopilot == APM else PX4_POSCTL
                rig.step(n=3)
                assert rig.daemon.phase == Phase.ENGAGE  # not navigating: nothing to override
                rig.custom = rig.controlled
            else:
                gcs.send(mavlink.MAVLink_param_set_message(1, 191, b"FCS_ENGAGE", 1.0, 9))
            nav = rig.setpoints(rig.step(n=10))
            assert rig.daemon.phase == Phase.NAVIGATE and nav[-1].afx > 1.0  # resumes along the path
        finally:
            rig.close()


def test_started_in_flight_in_the_controlled_mode_navigates_when_the_mission_allows_it():
    rig = Rig(APM, airborne=True, mission=REENGAGE)
    rig.custom = rig.controlled
    try:
        msgs = rig.step(n=25)
        assert rig.daemon.phase == Phase.NAVIGATE and rig.mode_requests(msgs) == []
    finally:
        rig.close()


def test_fcs_engage_from_the_operator_lets_it_request_the_mode():
    rig = Rig(APM, airborne=True)
    gcs = Channel(rig.ap_b, 255, 190)
    try:
        assert rig.mode_requests(rig.step(n=40)) == []
        gcs.send(mavlink.MAVLink_param_set_message(1, 191, b"FCS_ENGAGE", 1.0, 9))
        reqs = rig.mode_requests(rig.step(n=15))
        assert reqs and reqs[0].param2 == 4
    finally:
        rig.close()


def test_a_ground_start_requests_the_mode_once_at_altitude():
    """The normal start: on the ground when the companion comes up, the take-off brings it to the
    formation altitude and the companion requests the mode as it always did."""
    rig = Rig(APM, takeoff_ms=4000)
    try:
        before = rig.step(n=38)
        assert rig.daemon.phase == Phase.ENGAGE and rig.mode_requests(before) == []
        assert "FCS ENGAGE: waiting for GUIDED" in rig.daemon.statustexts
        assert rig.mode_requests(rig.step(n=5))
    finally:
        rig.close()


@pytest.mark.parametrize("autopilot", [PX4, APM])
def test_a_vehicle_disarmed_in_flight_is_let_go(autopilot):
    """A forced disarm keeps the mode (PX4 and ArduPilot alike) but stops the motors: the companion
    stops commanding at once, says so, and neither re-arms the vehicle nor asks for the mode again,
    not even when the operator writes FCS_ENGAGE (it then waits for them to arm)."""
    rig = Rig(autopilot, airborne=True)
    gcs = Channel(rig.ap_b, 255, 190)
    try:
        rig.step(n=25)  # in the air in POSCTL / LOITER at start: it waits ...
        rig.custom = rig.controlled  # ... for the operator's switch
        rig.step(n=5)
        assert rig.daemon.phase == Phase.NAVIGATE
        rig.airborne, rig.takeoff_ms = False, 10**9  # disarmed, dropped to the ground
        after = rig.step(n=30)
        assert rig.daemon.phase == Phase.OVERRIDDEN
        assert "FCS OVERRIDDEN: vehicle disarmed: not commanding it" in rig.daemon.statustexts
        setpoints = [m for m in after if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        assert len(setpoints) <= 1  # at most the one of the tick the heartbeat came in
        assert _arm_or_mode(after) == []
        gcs.send(mavlink.MAVLink_param_set_message(1, 191, b"FCS_ENGAGE", 1.0, 9))
        later = rig.step(n=40)
        assert _arm_or_mode(later) == []
        assert rig.daemon.phase == Phase.ENGAGE and "FCS ENGAGE: waiting for arming" in rig.daemon.statustexts
    finally:
        rig.close()


def _arm_or_mode(msgs):
    """The commands among ``msgs`` that would arm the vehicle or change its mode."""
    return [m for m in msgs if m.get_type() in ("COMMAND_LONG", "SET_MODE")
            and getattr(m, "command", None) != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
