"""The task controller over the parameter protocol: list / read / set, refusals echo the old
value, and the daemon's reactions (FCS_PATH resets the trigger state, FCS_FORM is announced,
FCS_ENGAGE re-arms after an override)."""

from __future__ import annotations

import math

import pytest

from fcs_companion.core import FcsParams
from fcs_companion.mavlink.daemon import Daemon, DaemonConfig, ManualClock, Phase
from fcs_companion.mavlink.link import Channel, mavlink, memory_pair
from fcs_companion.mavlink.packets import encode_global_position
from fcs_companion.mavlink.params import BOUNDS, PARAM_NAMES, TaskController, TaskState
from fcs_companion.mission import parse_mission, resolve

MISSION = """
version: 1
name: tc
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
guide_paths:
  - {name: north, points_ne_m: [[0, 0], [400, 0]]}
  - {name: east, points_ne_m: [[0, 0], [0, 400]]}
formations:
  - {name: alpha, altitude_m: 20, guide_path: north, vehicles: {sysids: [1, 2], vmax_mps: 8, amax_mps2: 5}}
  - {name: beta, altitude_m: 35, guide_path: east, vehicles: {sysids: [3], vmax_mps: 8, amax_mps2: 5}}
"""


def _tc(changes=None):
    state = TaskState(params=FcsParams(), vmax_mps=8.0, amax_mps2=5.0, formation=0, guide_path=0, engage=True)
    cb = None if changes is None else (lambda old, new, ch: changes.append((old, new, ch)))
    return TaskController(7, state, n_formations=2, n_paths=3, on_change=cb)


def _msg(kind, *args):
    return getattr(mavlink, f"MAVLink_{kind}_message")(*args)


def _set(name, value, sysid=7, comp=191):
    return _msg("param_set", sysid, comp, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)


def test_names_and_list():
    assert len(PARAM_NAMES) == 15 and all(len(n) <= 16 for n in PARAM_NAMES)
    out = _tc().handle(_msg("param_request_list", 7, 191))
    assert [m.param_id for m in out] == list(PARAM_NAMES)
    assert [m.param_index for m in out] == list(range(15)) and {m.param_count for m in out} == {15}
    assert out[0].param_value == 50.0 and out[0].param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert _tc().handle(_msg("param_request_list", 7, 0))  # "all components" is answered too


def test_read_by_name_and_index():
    tc = _tc()
    (m,) = tc.handle(_msg("param_request_read", 7, 191, b"FCS_VMAX", -1))
    assert m.param_value == 8.0 and m.param_index == PARAM_NAMES.index("FCS_VMAX")
    (m,) = tc.handle(_msg("param_request_read", 7, 191, b"", 13))
    assert m.param_id == "FCS_PATH"
    assert tc.handle(_msg("param_request_read", 7, 191, b"NOPE", -1)) == []
    assert tc.handle(_msg("param_request_read", 7, 191, b"", 99)) == []


def test_not_for_us_is_ignored():
    tc = _tc()
    assert tc.handle(_msg("param_request_list", 8, 191)) == []
    assert tc.handle(_msg("param_request_list", 7, 1)) == []
    assert tc.handle(_set("FCS_VMAX", 9.0, sysid=8)) == []
    assert tc.state.vmax_mps == 8.0


def test_set_accepts_and_echoes_new_value():
    changes: list = []
    tc = _tc(changes)
    (m,) = tc.handle(_set("FCS_RS", 40.0))
    assert m.param_value == 40.0 and tc.state.params.separation_radius_m == 40.0
    (m,) = tc.handle(_set("FCS_WA", 0.25))
    assert tc.state.params.w_alignment == 0.25
    tc.handle(_set("FCS_FORM", 1.0))
    tc.handle(_set("FCS_ENGAGE", 0.0))
    assert tc.state.formation == 1 and tc.state.engage is False
    assert [c[2][0][0] for c in changes] == ["FCS_RS", "FCS_WA", "FCS_FORM", "FCS_ENGAGE"]
    assert tc.accepted == 4


@pytest.mark.parametrize("name,value", [
    ("FCS_RS", -1.0), ("FCS_RS", 80.0),  # Ra (75) must stay >= Rs
    ("FCS_RA", 10.0), ("FCS_RE", 0.0), ("FCS_WS", -0.5), ("FCS_RC", math.nan), ("FCS_RTP", math.inf),
    ("FCS_VMAX", 0.0), ("FCS_AMAX", 1000.0), ("FCS_FORM", 2.0), ("FCS_FORM", 0.5), ("FCS_PATH", -1.0),
    ("FCS_PATH", 3.0), ("FCS_ENGAGE", 2.0),
    ("FCS_EH", 0.0), ("FCS_EH", 0.05), ("FCS_EH", 10.5),  # 1 to 100 control periods of 0.1 s
])
def test_bad_value_refused_with_old_value_echoed(name, value):
    changes: list = []
    tc = _tc(changes)
    old = tc.value(name)
    (m,) = tc.handle(_set(name, value))
    assert m.param_id == name and m.param_value == pytest.approx(old)
    assert tc.value(name) == old and changes == [] and tc.refused == 1


def test_escape_horizon_is_set_in_flight():
    changes: list = []
    tc = _tc(changes)
    assert tc.value("FCS_EH") == 1.0
    (m,) = tc.handle(_set("FCS_EH", 2.0))
    assert m.param_id == "FCS_EH" and m.param_value == 2.0
    assert tc.state.params.escape_horizon_s == 2.0 and tc.state.params.escape_steps == 20
    (m,) = tc.handle(_set("FCS_EH", 0.1))  # the one-tick reading
    assert tc.state.params.escape_steps == 1 and [c[2][0][0] for c in changes] == ["FCS_EH", "FCS_EH"]


def test_all_weights_zero_refused():
    tc = _tc()
    for name in ("FCS_WS", "FCS_WG", "FCS_WA"):
        assert tc.set(name, 0.0)
    assert not tc.set("FCS_WC", 0.0)  # the Eq. 13 normalisation would be 0
    assert tc.state.params.w_cohesion == pytest.approx(0.1)


def test_unknown_name_gets_no_answer():
    assert _tc().handle(_set("FCS_BOGUS", 1.0)) == []


# ------------------------------------------------------------------ the daemon's reactions


class _Rig:
    def __init__(self):
        self.resolved = resolve(parse_mission(MISSION))
        self.clock = ManualClock(0.0)
        ap_a, ap_b = memory_pair()
        sw_a, sw_b = memory_pair()
        self.daemon = Daemon(self.resolved, DaemonConfig(sysid=1), Channel(ap_a, 1, 191), Channel(sw_a, 1, 1),
                             self.clock)
        self.ap = Channel(ap_b, 1, 1)
        self.gcs = Channel(ap_b, 255, 190)
        self.net = Channel(sw_b, 250, 1)
        self.net_gcs = Channel(sw_b, 255, 190)  # a ground station on the swarm link
        self.custom = 3 << 16
        self.pos = (0.0, 0.0)
        self.tb = 0
        self.daemon.start()

    def step(self, n=1):
        out = []
        for _ in range(n):
            self.tb += 100
            self.ap.send(mavlink.MAVLink_heartbeat_message(2, 12, 129, self.custom, 4, 3))
            self.ap.send(encode_global_position(self.resolved.frame, self.tb, self.pos, 20.0, (0.0, 0.0)))
            self.clock.advance(0.1)
            self.daemon.service()
            out += self.ap.receive()
        return out

    def close(self):
        for ch in (self.daemon.autopilot, self.daemon.swarm, self.ap, self.net):
            ch.close()


def test_daemon_fcs_path_resets_trigger_state_and_form_is_announced():
    rig = _Rig()
    try:
        rig.pos = (200.0, 0.0)  # half way along the north path
        rig.step(n=25)
        rig.custom = 6 << 16
        rig.step(n=3)
        assert rig.daemon.phase == Phase.NAVIGATE and rig.daemon.trigger_index >= 20
        rig.net.receive()
        rig.gcs.send(_set("FCS_PATH", 1.0, sysid=1))  # a ground station through the autopilot link
        out = rig.step()
        assert rig.daemon.tc.state.guide_path == 1
        echoes = [m for m in out if m.get_type() == "PARAM_VALUE"]
        assert echoes and echoes[0].param_value == 1.0
        assert rig.daemon.trigger_index == 0  # reset; the east path's points are all > Rtp away
        rig.net.send(_set("FCS_PATH", 0.0, sysid=1))  # from a peer (sysid 250), not a ground station
        rig.step(n=2)
        assert rig.daemon.tc.state.guide_path == 1 and rig.daemon.tc.foreign == 1
        rig.net_gcs.send(_set("FCS_PATH", 0.0, sysid=1))
        rig.step(n=2)  # the swarm link is read after the tick: the second tick is the first on path 0
        before = rig.daemon.trigger_index
        assert before >= 20
        rig.net_gcs.send(_set("FCS_PATH", 0.0, sysid=1))  # same value again (a retry): no reset
        rig.step()
        assert rig.daemon.trigger_index >= before
        rig.net.receive()
        rig.net_gcs.send(_set("FCS_FORM", 1.0, sysid=1))
        sps = [m for m in rig.step(n=2) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        assert sps[-1].z == pytest.approx(-35.0, abs=1e-3)  # beta's altitude (PX4's trim: 0.03 mm, rounding)
        forms = [m for m in rig.net.receive() if m.get_type() == "NAMED_VALUE_INT"]
        assert forms and forms[0].name == "FCS_FORM" and forms[0].value == 1
        bad = _set("FCS_RS", -5.0, sysid=1)
        rig.net_gcs.send(bad)
        rig.step()
        replies = [m for m in rig.net.receive() if m.get_type() == "PARAM_VALUE"]
        assert replies[0].param_value == 50.0  # refused, old value echoed on the link it came from
    finally:
        rig.close()


def test_daemon_fcs_engage_rearms_after_override():
    rig = _Rig()
    try:
        rig.step(n=25)
        rig.custom = 6 << 16
        rig.step(n=3)
        rig.custom = 3 << 16
        rig.step()
        assert rig.daemon.phase == Phase.OVERRIDDEN
        assert [m for m in rig.step(n=30) if m.get_type() == "COMMAND_LONG" and m.command == 176] == []
        rig.gcs.send(_set("FCS_ENGAGE", 1.0, sysid=1))
        out = rig.step(n=25)
        assert rig.daemon.phase == Phase.ENGAGE
        assert [m for m in out if m.get_type() == "COMMAND_LONG" and m.command == 176]
    finally:
        rig.close()


# ------------------------------------------------------------------ who is obeyed, and what


def _from(sysid, msg):
    """``msg`` as received from ``sysid`` (packed and parsed, so it carries a real header)."""
    return mavlink.MAVLink(None, 1, 1).parse_buffer(msg.pack(mavlink.MAVLink(None, sysid, 190)))[0]


def test_only_listed_ground_stations_are_obeyed():
    state = TaskState(params=FcsParams(), vmax_mps=8.0, amax_mps2=5.0, formation=0, guide_path=0, engage=True)
    tc = TaskController(7, state, n_formations=2, n_paths=3, gcs_sysids=[255, 245])
    for peer in (1, 8, 250):
        assert tc.handle(_from(peer, _set("FCS_VMAX", 9.0))) == []
        assert tc.handle(_from(peer, _msg("param_request_list", 7, 191))) == []
    assert tc.state.vmax_mps == 8.0 and tc.foreign == 6
    (m,) = tc.handle(_from(245, _set("FCS_VMAX", 9.0)))
    assert m.param_value == 9.0 and tc.state.vmax_mps == 9.0


_EDGES = [(name, low, high) for name, (low, high) in BOUNDS.items()]


@pytest.mark.parametrize("name,low,high", _EDGES)
def test_every_real_parameter_has_physical_bounds(name, low, high):
    state = TaskState(params=FcsParams(separation_radius_m=0.5, alignment_radius_m=2000.0,
                                       cohesion_radius_m=90.0), vmax_mps=8.0, amax_mps2=5.0, formation=0,
                      guide_path=0, engage=True)
    tc = TaskController(7, state, n_formations=2, n_paths=3)
    assert not tc.set(name, low - max(low, 1.0) * 1e-3) and not tc.set(name, high * 1.001)
    assert tc.set(name, high) and tc.set(name, low)


def test_the_reported_absurd_values_are_refused():
    tc = _tc()
    assert not tc.set("FCS_AMAX", 1e-45) and not tc.set("FCS_RTP", 10000.0) and not tc.set("FCS_VMAX", 1e-45)
    assert tc.state.amax_mps2 == 5.0 and tc.state.params.trigger_radius_m == 50.0


def test_param_type_must_be_real32():
    tc = _tc()
    msg = _msg("param_set", 7, 191, b"FCS_VMAX", 9.0, mavlink.MAV_PARAM_TYPE_INT32)
    (m,) = tc.handle(msg)
    assert m.param_value == 8.0 and tc.state.vmax_mps == 8.0 and tc.refused == 1


def test_param_request_list_is_answered_at_most_once_a_second():
    tc = _tc()
    req = _msg("param_request_list", 7, 191)
    assert len(tc.handle(req, now_s=10.0)) == len(PARAM_NAMES)
    assert tc.handle(req, now_s=10.3) == [] and tc.handle(req, now_s=10.99) == []
    assert tc.list_limited == 2
    assert len(tc.handle(req, now_s=11.0)) == len(PARAM_NAMES)


def test_finished_brakes_as_the_vehicle_can_whatever_amax_was_tuned_to():
    """FINISHED(hold) means hold setpoints that stop the vehicle: with FCS_AMAX tuned down to its
    lowest bound (0.5 m/s^2) the hold still brakes with the vehicle's own Amax (the mission's 5)."""
    rig = _Rig()
    vel = [0.0, 0.0]

    def fly(n):
        speeds = []
        for _ in range(n):
            rig.tb += 100
            rig.ap.send(mavlink.MAVLink_heartbeat_message(2, 12, 129, rig.custom, 4, 3))
            rig.ap.send(encode_global_position(rig.resolved.frame, rig.tb, rig.pos, 20.0, tuple(vel)))
            rig.clock.advance(0.1)
            rig.daemon.service()
            for m in rig.ap.receive():
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":  # a vehicle that follows its setpoints
                    vel[:] = [m.vx, m.vy]
                    rig.pos = (rig.pos[0] + m.vx * 0.1, rig.pos[1] + m.vy * 0.1)
                    speeds.append(math.hypot(m.vx, m.vy))
        return speeds

    try:
        fly(25)
        rig.custom = 6 << 16
        assert fly(30)[-1] > 5.0 and rig.daemon.phase == Phase.NAVIGATE
        rig.gcs.send(_set("FCS_AMAX", 0.5, sysid=1))
        rig.gcs.send(_set("FCS_RTP", 500.0, sysid=1))  # every trigger point is now within Rtp
        speeds = fly(20)
        assert rig.daemon.phase == Phase.FINISHED and rig.daemon.tc.state.amax_mps2 == 0.5
        # stopped within 1.5 s (5 m/s^2 from ~6 m/s), not 12 s: below 0.3 m/s, what is left being the
        # hold's pull onto its stopping point (this vehicle flies each setpoint a tick early)
        assert speeds[15] < 0.3, speeds
    finally:
        rig.close()
