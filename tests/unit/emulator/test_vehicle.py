"""Fast in-process tests of the emulated autopilot: personalities, state machine, wire handling.

Vehicles run on a :class:`ManualClock`; MAVLink goes through the vehicle's
byte seam (``handle_datagram`` / ``drain_outbox``); the host tests use real
loopback sockets (UDP, and TCP for ArduPilot's serial0) through :class:`VehicleHost`.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import math
import select
import socket
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.core.plant import plant_step, saturate
from fcs_companion.errors import ParameterError
from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator.personalities import (
    ArduPilotCopter,
    Behaviour,
    HorizontalSetpoint,
    Px4,
    VerticalSetpoint,
    personality_by_name,
)
from sitl_harness.emulator import (
    PORT_SCHEMES,
    EmulatedVehicle,
    LandedState,
    ManualClock,
    SpawnState,
    VehicleConfig,
    VehicleHost,
)

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
DT = 0.1
ACCEPTED, DENIED, UNSUPPORTED = 0, 2, 3


class Bench:
    """One vehicle on a manual clock with a ground station's encoder and decoder."""

    def __init__(self, personality: str = "px4", *, spawn: SpawnState | None = None,
                 config: VehicleConfig | None = None, seed: int = 1) -> None:
        self.clock = ManualClock(100.0)
        self.v = EmulatedVehicle(1, personality_by_name(personality), FRAME, config=config, spawn=spawn,
                                 rng=np.random.default_rng(seed), clock=self.clock)
        self.gcs = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
        self.received: list[Any] = []

    def send(self, msg: Any) -> list[Any]:
        self.v.handle_datagram(bytes(msg.pack(self.gcs)))
        return self.out()

    def out(self) -> list[Any]:
        parser = mavlink2.MAVLink(None)
        msgs: list[Any] = []
        for packet in self.v.drain_outbox():
            msgs.extend(parser.parse_buffer(packet) or [])
        self.received.extend(msgs)
        return msgs

    def command(self, command: int, *params: float) -> int:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        acks = [m for m in self.send(self.gcs.command_long_encode(1, 1, command, 0, *p))
                if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        assert acks[0].target_system == 245 and acks[0].target_component == 190
        return int(acks[0].result)

    def setpoint(self, type_mask: int, pos: tuple[float, float, float] = (0, 0, 0),
                 vel: tuple[float, float, float] = (0, 0, 0), acc: tuple[float, float, float] = (0, 0, 0),
                 frame: int = 1) -> None:
        self.send(self.gcs.set_position_target_local_ned_encode(0, 1, 1, frame, type_mask, *pos, *vel, *acc,
                                                                0.0, 0.0))

    def tick(self, n: int = 1, each: Any = None) -> list[Any]:
        msgs: list[Any] = []
        for _ in range(n):
            if each is not None:
                each()
            self.clock.advance(DT)
            self.v.step(DT)
            msgs.extend(self.out())
        return msgs

    def fly(self, alt_param7: float = math.nan) -> None:
        if self.v.personality.name == "ardupilot":
            assert self.command(176, 1, 4) == ACCEPTED
        assert self.command(400, 1) == ACCEPTED
        assert self.command(22, 0, 0, 0, 0, 0, 0, alt_param7) == ACCEPTED
        self.tick(100)
        assert self.v.landed_state is LandedState.IN_AIR
        assert self.v.alt_m == pytest.approx(5.0, abs=0.2)


# ----------------------------------------------------------------------------- personalities


def test_px4_custom_mode_encoding_round_trips() -> None:
    px4 = Px4()
    assert px4.custom_mode("OFFBOARD") == 6 << 16
    assert px4.custom_mode("AUTO.LOITER") == (3 << 24) | (4 << 16)
    assert px4.custom_mode("AUTO.TAKEOFF") == (2 << 24) | (4 << 16)
    assert px4.custom_mode("AUTO.LAND") == (6 << 24) | (4 << 16)
    assert px4.custom_mode("AUTO.RTL") == (5 << 24) | (4 << 16)
    assert px4.custom_mode("POSCTL") == 3 << 16
    for mode in px4.modes:
        assert px4.mode_from_custom(px4.custom_mode(mode)) == mode
    assert px4.mode_from_do_set_mode(129, 6, 0) == "OFFBOARD"
    assert px4.mode_from_do_set_mode(1, 4, 3) == "AUTO.LOITER"
    assert px4.mode_from_do_set_mode(0, 6, 0) is None  # custom-mode flag missing
    assert px4.mode_from_do_set_mode(1, 9, 0) is None
    assert px4.mode_from_do_set_mode(1, math.nan, 0) is None


def test_ardupilot_mode_numbers() -> None:
    ap = ArduPilotCopter()
    assert {m: ap.custom_mode(m) for m in ("STABILIZE", "GUIDED", "LOITER", "RTL", "LAND", "BRAKE")} == {
        "STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
    assert ap.mode_from_do_set_mode(1, 4, 0) == "GUIDED"
    assert ap.mode_from_custom(17) == "BRAKE"
    assert ap.mode_from_custom(99) is None
    assert ap.behaviour("GUIDED") is Behaviour.EXTERNAL
    assert ap.takeoff_mode("STABILIZE") is None and ap.takeoff_mode("GUIDED") == "GUIDED"


@pytest.mark.parametrize(("mask", "px4_ok", "ap_ok"), [
    (0x0C3F, True, True),  # accel only
    (0x0DC7, True, True),  # velocity only
    (0x09C7, True, True),  # velocity only, yaw used (MAVSDK)
    (0x0C07, True, True),  # velocity + accel feed-forward
    (0x0DF8, True, True),  # position only
    (0x0D3B, True, False),  # accel xy + z position held
    (0x0E3F, False, False),  # force bit
    (0x0DFF, False, False),  # nothing horizontal
])
def test_type_mask_acceptance(mask: int, px4_ok: bool, ap_ok: bool) -> None:
    for personality, ok in ((Px4(), px4_ok), (ArduPilotCopter(), ap_ok)):
        cmd = personality.parse_setpoint(mask, 1, (0, 0, -5), (1, 0, 0), (0, 1, 0))
        assert (cmd is not None) == ok, (personality.name, hex(mask))


def test_setpoint_decoding_and_acceleration() -> None:
    px4 = Px4()
    accel = px4.parse_setpoint(0x0C3F, 1, (0, 0, 0), (0, 0, 0), (3.0, 4.0, 0.0))
    assert accel is not None and accel.horizontal is HorizontalSetpoint.ACCELERATION
    assert accel.vertical is VerticalSetpoint.ACCELERATION
    # Saturated to Amax, direction kept.
    a = accel.horizontal_accel(np.zeros(2), np.zeros(2), 2.5, 10.0, DT)
    np.testing.assert_allclose(a, [1.5, 2.0])
    vel = px4.parse_setpoint(0x0DC7, 1, (0, 0, 0), (1.0, -0.5, 0.0), (0, 0, 0))
    assert vel is not None and vel.horizontal is HorizontalSetpoint.VELOCITY
    # A feasible velocity is reached within one tick.
    a = vel.horizontal_accel(np.zeros(2), np.array([0.8, -0.5]), 5.0, 10.0, DT)
    np.testing.assert_allclose(np.array([0.8, -0.5]) + a * DT, [1.0, -0.5])
    held = px4.parse_setpoint(0x0D3B, 1, (0, 0, -7.0), (0, 0, 0), (1.0, 0.0, 0.0))
    assert held is not None and held.vertical is VerticalSetpoint.POSITION and held.z_m == -7.0
    assert px4.parse_setpoint(0x0C3F, 8, (0, 0, 0), (0, 0, 0), (1, 0, 0)) is None  # body frame
    assert px4.parse_setpoint(0x0C3F, 1, (0, 0, 0), (0, 0, 0), (math.nan, 0, 0)) is None
    # Ignored fields may hold anything, NaN included (MAVSDK sends NaN there).
    assert px4.parse_setpoint(0x0C3F, 1, (math.nan,) * 3, (math.nan,) * 3, (1, 0, 0)) is not None


def test_param_encodings() -> None:
    px4, ap = Px4(), ArduPilotCopter()
    spec = next(p for p in px4.param_specs if p.name == "SYS_HITL")
    wire = px4.encode_param(spec, 1)
    assert wire != 1.0 and px4.decode_param(spec, wire) == 1  # bytewise
    spec = next(p for p in ap.param_specs if p.name == "FRAME_CLASS")
    assert ap.encode_param(spec, 1) == 1.0  # C cast
    assert px4.speed_limit_mps(px4.limit_params(7.0, 3.0) | px4.default_params()) == 12.0
    assert ap.speed_limit_mps(ap.default_params() | ap.limit_params(7.0, 3.0)) == 7.0
    assert ap.takeoff_params(5.0) == {"PILOT_TKOFF_ALT": 500.0}
    with pytest.raises(ValueError, match="unknown personality"):
        personality_by_name("inav")


# ----------------------------------------------------------------------------- state machine


def test_telemetry_at_start_and_identity() -> None:
    b = Bench("px4")
    msgs = b.tick()
    types = [m.get_type() for m in msgs]
    for t in ("HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE",
              "HOME_POSITION"):
        assert t in types
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.base_mode) == (2, 12, 1)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    st = next(m for m in msgs if m.get_type() == "SYS_STATUS")
    for bit in (0x01, 0x02, 0x04, 0x20, 0x10000000):
        assert st.onboard_control_sensors_present & st.onboard_control_sensors_enabled & \
            st.onboard_control_sensors_health & bit
    gpi = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
    assert (gpi.lat, gpi.lon, gpi.alt, gpi.relative_alt) == (473977420, 85455940, 488000, 0)
    assert next(m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE").landed_state == 1
    assert all(m.get_header().mlen is not None for m in msgs)
    assert b.v.drain_outbox() == []


def test_every_command_is_acked() -> None:
    b = Bench("px4")
    assert b.command(31000) == UNSUPPORTED  # unknown command
    assert b.command(22) == DENIED  # takeoff while disarmed
    assert b.command(512, 148) == ACCEPTED
    av = next(m for m in b.received if m.get_type() == "AUTOPILOT_VERSION")
    for cap in (0x02, 0x04, 0x08, 0x80, 0x2000):
        assert av.capabilities & cap
    assert b.command(512, 242) == ACCEPTED
    assert b.received[-1].get_type() == "HOME_POSITION"
    assert b.command(520) == ACCEPTED and b.received[-1].get_type() == "AUTOPILOT_VERSION"
    assert b.command(512, 397) == UNSUPPORTED  # COMPONENT_METADATA
    assert b.command(176, 1, 42) == DENIED  # no such mode
    # COMMAND_INT is answered too.
    acks = [m for m in b.send(b.gcs.command_int_encode(1, 1, 0, 400, 0, 0, 1, 0, 0, 0, 0, 0, 0))
            if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(400, ACCEPTED)]
    assert b.v.armed


def test_px4_arm_takeoff_land_auto_disarm() -> None:
    b = Bench("px4")
    assert b.command(400, 1) == ACCEPTED
    # The new armed state goes out at once (before the ACK), not at the next 1 Hz heartbeat.
    assert [m.base_mode & 128 for m in b.received if m.get_type() == "HEARTBEAT"] == [128]
    assert b.command(22, 0, 0, 0, 0, 0, 0, 488.0 + 8.0) == ACCEPTED  # PX4 param7 is AMSL
    assert b.v.mode == "AUTO.TAKEOFF"
    b.tick(5)
    assert b.v.landed_state is LandedState.TAKEOFF
    assert b.v.vz_up_mps <= 3.0 + 1e-9
    b.tick(120)
    assert b.v.mode == "AUTO.LOITER" and b.v.alt_m == pytest.approx(8.0, abs=0.2)
    assert b.command(400, 0) == DENIED  # disarm in flight
    assert b.command(22) == DENIED  # already flying
    assert b.command(21) == ACCEPTED
    assert b.v.mode == "AUTO.LAND"
    b.tick(3)
    assert b.v.landed_state is LandedState.LANDING
    b.tick(100)
    assert b.v.landed_state is LandedState.ON_GROUND
    assert not b.v.armed  # COM_DISARM_LAND = 2 s


def test_force_disarm_in_flight() -> None:
    b = Bench("px4", spawn=SpawnState(pos_ne_m=(10.0, 0.0), alt_m=20.0, airborne=True))
    assert b.v.armed and b.v.mode == "AUTO.LOITER" and b.v.landed_state is LandedState.IN_AIR
    assert b.command(400, 0, 21196) == ACCEPTED
    assert not b.v.armed and b.v.landed_state is LandedState.ON_GROUND


def test_ardupilot_guided_takeoff_needs_guided() -> None:
    b = Bench("ardupilot")
    assert b.v.mode == "STABILIZE"
    assert b.command(400, 1) == ACCEPTED
    assert b.command(22, 0, 0, 0, 0, 0, 0, 5.0) == DENIED  # not GUIDED
    b.send(b.gcs.set_mode_encode(1, 1, 4))
    assert b.v.mode == "GUIDED"
    assert b.received[-1].get_type() == "COMMAND_ACK" and b.received[-1].command == 11
    assert b.command(22, 0, 0, 0, 0, 0, 0, 5.0) == ACCEPTED  # Copter param7 is relative
    b.tick(100)
    assert b.v.mode == "GUIDED" and b.v.alt_m == pytest.approx(5.0, abs=0.2)


def test_px4_offboard_prestream_and_loss() -> None:
    b = Bench("px4")
    b.fly()

    def stream() -> None:
        b.setpoint(0x0DC7, vel=(1.0, 0.0, 0.0))

    assert b.command(176, 1, 6) == DENIED  # no stream
    b.tick(5, stream)
    assert b.command(176, 1, 6) == DENIED  # 0.4 s of stream
    b.tick(7, stream)
    assert b.command(176, 1, 6) == ACCEPTED  # > 1 s
    b.tick(20, stream)
    assert b.v.mode == "OFFBOARD"
    np.testing.assert_allclose(b.v.vel_ne_mps, [1.0, 0.0])
    b.tick(8)  # 0.9 s since the last setpoint: still OFFBOARD
    assert b.v.mode == "OFFBOARD"
    b.tick(2)  # 1.1 s > COM_OF_LOSS_T
    assert b.v.mode == "AUTO.LOITER"
    assert any(m.get_type() == "STATUSTEXT" and "Setpoint loss" in m.text for m in b.received)
    b.tick(20)
    np.testing.assert_allclose(b.v.vel_ne_mps, [0.0, 0.0], atol=1e-9)


def test_ardupilot_guid_timeout_brakes_but_stays_guided() -> None:
    b = Bench("ardupilot")
    b.fly()
    b.tick(10, lambda: b.setpoint(0x0C3F, acc=(0.0, 1.0, 0.0)))
    assert b.v.vel_ne_mps[1] == pytest.approx(1.0, abs=1e-9)
    b.tick(29)  # the last target is flown until GUID_TIMEOUT = 3 s has passed ...
    assert b.v.vel_ne_mps[1] == pytest.approx(3.9, abs=1e-9)
    b.tick(1)  # ... then the vehicle brakes at Amax (WPNAV_ACCEL)
    assert b.v.vel_ne_mps[1] == pytest.approx(3.9 - 0.5, abs=1e-9)
    b.tick(20)
    np.testing.assert_allclose(b.v.vel_ne_mps, [0.0, 0.0], atol=1e-9)
    assert b.v.mode == "GUIDED"
    assert b.v.alt_m == pytest.approx(5.0, abs=0.2)  # Copter holds altitude with accel targets
    # Outside GUIDED, Copter ignores targets.
    assert b.command(176, 1, 5) == ACCEPTED
    before = b.v.stats.rejected_setpoints
    b.setpoint(0x0C3F, acc=(1.0, 0.0, 0.0))
    assert b.v.stats.rejected_setpoints == before + 1


def test_horizontal_motion_is_the_plant_model() -> None:
    """The emulator moves by plant_step exactly: no second physics (Eq. 2-3)."""
    cfg = VehicleConfig(vmax_mps=4.0, amax_mps2=2.0)
    b = Bench("px4", config=cfg, spawn=SpawnState(pos_ne_m=(3.0, -2.0), airborne=True, alt_m=10.0,
                                                  mode="OFFBOARD"))
    rng = np.random.default_rng(7)
    accels = rng.uniform(-2.0, 2.0, (40, 2))
    pos, vel = np.array([[3.0, -2.0]]), np.zeros((1, 2))
    for a in accels:
        b.setpoint(0x0C3F, acc=(float(a[0]), float(a[1]), 0.0))
        b.tick()
        # The wire carries float32 and the autopilot limits the command to Amax first.
        a32 = saturate(np.asarray(a, dtype=np.float32).astype(np.float64), 2.0)
        pos, vel = plant_step(pos, vel, a32[None, :], 4.0, DT)
        np.testing.assert_array_equal(b.v.pos_ne_m, pos[0])
        np.testing.assert_array_equal(b.v.vel_ne_mps, vel[0])
    assert b.v.mode == "OFFBOARD"


def test_disturbance_is_bounded_and_seeded() -> None:
    cfg = VehicleConfig(vmax_mps=8.0, amax_mps2=20.0, disturbance=0.1)

    def run(seed: int) -> np.ndarray:
        b = Bench("px4", config=cfg, seed=seed, spawn=SpawnState(airborne=True, alt_m=10.0, mode="OFFBOARD"))
        vels = []
        for _ in range(30):
            b.setpoint(0x0DC7, vel=(0.0, 0.0, 0.0))
            b.tick()
            vels.append(b.v.vel_ne_mps.copy())
        return np.array(vels)

    a, again, other = run(5), run(5), run(6)
    np.testing.assert_array_equal(a, again)
    assert not np.array_equal(a, other)
    # Zero velocity commanded: the flown velocity is the disturbance alone, within ±10 % of Vmax.
    assert np.all(np.abs(a) <= 0.8 + 1e-12) and np.abs(a).max() > 0.3


def test_gps_noise_on_reported_state_only() -> None:
    cfg = VehicleConfig(gps_pos_noise_m=1.0)
    b = Bench("px4", config=cfg, spawn=SpawnState(airborne=True, alt_m=10.0))
    msgs = b.tick(20)
    lpn = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    xs = np.array([m.x for m in lpn])
    assert xs.std() > 0.3
    np.testing.assert_array_equal(b.v.pos_ne_m, [0.0, 0.0])  # truth untouched


def test_set_message_interval_and_params() -> None:
    b = Bench("px4")
    assert b.command(511, 33, 200_000) == ACCEPTED  # GPI at 5 Hz
    assert b.command(511, 32, -1) == ACCEPTED  # LOCAL_POSITION_NED off
    assert b.command(511, 9999, 100_000) == UNSUPPORTED
    msgs = b.tick(20)
    assert sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs) == 10
    assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
    assert b.command(510, 33) == ACCEPTED
    assert b.received[-1].get_type() == "MESSAGE_INTERVAL" and b.received[-1].interval_us == 200_000

    msgs = b.send(b.gcs.param_request_list_encode(1, 1))
    names = [m.param_id for m in msgs if m.get_type() == "PARAM_VALUE"]
    assert {"COM_OF_LOSS_T", "MPC_XY_VEL_MAX", "MIS_TAKEOFF_ALT"} <= set(names)
    assert len(names) == msgs[0].param_count
    msgs = b.send(b.gcs.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 6.5, 9))
    assert msgs[-1].param_value == pytest.approx(6.5) and b.v.vmax_mps == pytest.approx(6.5)
    msgs = b.send(b.gcs.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 500.0, 9))  # out of range: old echoed
    assert msgs[-1].param_value == pytest.approx(6.5)
    msgs = b.send(b.gcs.param_set_encode(1, 1, b"MAV_SYS_ID", Px4().encode_param(
        next(p for p in Px4.param_specs if p.name == "MAV_SYS_ID"), 7), 6))
    assert b.v.params["MAV_SYS_ID"] == 1  # read-only
    msgs = b.send(b.gcs.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
    assert [(m.param_id, m.param_value) for m in msgs] == [("COM_OF_LOSS_T", 1.0)]
    assert b.send(b.gcs.param_request_read_encode(1, 1, b"NO_SUCH", -1)) == []
    msgs = b.send(b.gcs.mission_request_list_encode(1, 1, 0))
    assert msgs[-1].get_type() == "MISSION_COUNT" and msgs[-1].count == 0


def test_malformed_bytes_are_counted_and_dropped() -> None:
    b = Bench("px4")
    good = bytes(b.gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(b.gcs))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    garbage = bytes(range(256)) * 3
    for data in (b"", b"\x00", garbage, bytes(bad_crc), good[:-5], b"\xfd\xff" + b"\x00" * 40,
                 b"\xfe\x05\x00\x00\x00\xff\xff"):
        b.v.handle_datagram(data)
    assert b.v.stats.bad_packets >= 5
    assert not b.v.armed and b.out() == []
    # Still alive: the good packet after the garbage, in the same datagram too.
    b.v.handle_datagram(b"\x01\x02\x03" + good)
    assert b.v.armed
    # Messages for someone else are ignored.
    b.send(b.gcs.command_long_encode(9, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
    assert b.v.armed and b.v.stats.foreign == 1


def test_config_and_spawn_validation() -> None:
    with pytest.raises(ParameterError):
        VehicleConfig(vmax_mps=-1.0)
    with pytest.raises(ParameterError):
        VehicleConfig(disturbance=math.nan)
    with pytest.raises(ParameterError):
        EmulatedVehicle(1, Px4(), FRAME, spawn=SpawnState(mode="GUIDED"))
    with pytest.raises(ParameterError):
        EmulatedVehicle(0, Px4(), FRAME)
    with pytest.raises(ParameterError):
        EmulatedVehicle(1, Px4(), FRAME, config=VehicleConfig(vmax_mps=99.0))  # MPC_XY_VEL_MAX <= 30
    v = EmulatedVehicle(1, ArduPilotCopter(), FRAME)
    v.set_limits(7.5, 3.0)
    assert (v.vmax_mps, v.amax_mps2, v.params["WPNAV_SPEED"]) == (7.5, 3.0, 750.0)
    with pytest.raises(ParameterError):
        v.set_limits(math.inf, 3.0)


def test_host_over_loopback_sockets() -> None:
    clock = ManualClock()
    base = 25740
    listeners = []
    try:
        for k in range(2):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", base + k))
            s.settimeout(2.0)
            listeners.append(s)
        spawns = [SpawnState(pos_ne_m=(0.0, 3.0 * k)) for k in range(2)]
        with VehicleHost.create(2, "ardupilot", frame=FRAME, spawns=spawns, clock=clock, base_port=base,
                                gcs_port=None) as host:
            assert [e.sysid for e in host.endpoints] == [1, 2]
            assert [e.api for e in host.endpoints] == [("127.0.0.1", base), ("127.0.0.1", base + 1)]
            clock.advance(DT)
            host.step(DT)
            parser = mavlink2.MAVLink(None)
            for k, s in enumerate(listeners):
                data, addr = s.recvfrom(65535)
                msg = (parser.parse_buffer(data) or [])[0]
                assert msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == k + 1
                assert addr == host.endpoints[k].bound
            # Reply to vehicle 2's source address, as a udpin client does.
            gcs = mavlink2.MAVLink(None, 245, 190)
            listeners[1].sendto(bytes(gcs.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs)),
                                host.endpoints[1].bound)
            listeners[1].sendto(b"garbage", host.endpoints[1].bound)
            readable, _, _ = select.select([host.sockets()[1]], [], [], 2.0)
            assert readable
            assert host.pump() == 2
            assert host.vehicles[1].armed and not host.vehicles[0].armed
            assert host.vehicles[1].stats.bad_packets == 1
            acks = []
            while True:
                data, _ = listeners[1].recvfrom(65535)
                acks += [m for m in parser.parse_buffer(data) or [] if m.get_type() == "COMMAND_ACK"]
                if acks:
                    break
            assert acks[0].result == ACCEPTED
            states = host.states()
            assert states[1].armed and states[1].pos_ne_m.tolist() == [0.0, 3.0]
    finally:
        for s in listeners:
            s.close()


def test_cli_registers_vehicles_subcommand() -> None:
    from sitl_harness.cli import build_parser

    args = build_parser().parse_args(["vehicles", "--count", "3", "--personality", "ardupilot",
                                      "--home", "47.0,8.0,400", "--disturbance", "0.05"])
    assert args.count == 3 and args.home == LocalFrame(47.0, 8.0, 400.0) and callable(args.func)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["vehicles", "--home", "nonsense"])


def test_host_runs_on_the_wall_clock_and_stops() -> None:
    """run() and run_async() tick at rate_hz without busy waiting and end when told to."""
    import asyncio
    import threading
    import time

    base = 25750
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
        listener.bind(("127.0.0.1", base))
        listener.settimeout(0.0)
        with VehicleHost.create(1, "px4", frame=FRAME, base_port=base, gcs_port=None,
                                config=VehicleConfig(rate_hz=20.0)) as host:
            t0 = time.process_time()
            start = time.monotonic()
            host.run(threading.Event(), duration_s=0.5)
            assert 0.45 < time.monotonic() - start < 1.5
            assert time.process_time() - t0 < 0.4  # asleep most of the time

            async def _async_run() -> None:
                stop = asyncio.Event()
                asyncio.get_running_loop().call_later(0.3, stop.set)
                await asyncio.wait_for(host.run_async(stop), 5.0)

            asyncio.run(_async_run())
        parser = mavlink2.MAVLink(None)
        gpi = 0
        while True:
            try:
                data = listener.recv(65535)
            except BlockingIOError:
                break
            gpi += sum(m.get_type() == "GLOBAL_POSITION_INT" for m in parser.parse_buffer(data) or [])
        assert 10 <= gpi <= 20  # 20 Hz for 0.5 s + 0.3 s, give or take a tick


# -- ArduPilot's serial0 on TCP ---------------------------------------------------------------------

def _read_until(sock: socket.socket, parser: Any, mtype: str, timeout: float = 3.0,
                pump: Any = None) -> Any:
    """Read the TCP stream (pumping the host in between, if given) until a ``mtype`` arrives."""
    import time

    deadline = time.monotonic() + timeout
    sock.settimeout(0.05)
    while time.monotonic() < deadline:
        if pump is not None:
            pump()
        try:
            data = sock.recv(65535)
        except TimeoutError:
            continue
        assert data, "the vehicle closed the connection"
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == mtype:
                return m
    raise AssertionError(f"no {mtype} within {timeout} s")


def test_port_schemes_are_the_autopilots_sitl_conventions() -> None:
    px4, apm = PORT_SCHEMES["px4"], PORT_SCHEMES["ardupilot"]
    assert (px4.api, px4.gcs, px4.gcs_step, px4.serial0) == (14540, 14550, 0, None)
    assert (apm.api, apm.gcs, apm.gcs_step, apm.serial0) == (None, 14550, 10, 5760)


def test_serial0_serves_a_tcp_stream_in_lock_step() -> None:
    """Vehicle k listens on TCP SERIAL0+10k, sends its stream to every client, parses a packet split
    across reads, and sends UDP to GCS+10k; a client that leaves is forgotten."""
    clock = ManualClock()
    serial0, gcs_port = 25860, 25650
    gcs = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    clients: list[socket.socket] = []
    try:
        for k, g in enumerate(gcs):
            g.bind(("127.0.0.1", gcs_port + 10 * k))
            g.settimeout(2.0)
        with VehicleHost.create(2, "ardupilot", frame=FRAME, clock=clock, base_port=None, gcs_port=gcs_port,
                                gcs_port_step=10, serial0_port=serial0) as host:
            assert [e.serial0 for e in host.endpoints] == [("127.0.0.1", serial0),
                                                           ("127.0.0.1", serial0 + 10)]
            assert [e.api for e in host.endpoints] == [None, None]
            assert [e.gcs for e in host.endpoints] == [("127.0.0.1", gcs_port), ("127.0.0.1", gcs_port + 10)]

            def tick() -> None:
                host.pump()
                clock.advance(DT)
                host.step(DT)

            clients = [socket.create_connection(("127.0.0.1", serial0 + 10 * k), timeout=2) for k in range(2)]
            parsers = [mavlink2.MAVLink(None) for _ in clients]
            for k, c in enumerate(clients):
                hb = _read_until(c, parsers[k], "HEARTBEAT", pump=tick)
                assert hb.get_srcSystem() == k + 1 and hb.autopilot == 3  # MAV_AUTOPILOT_ARDUPILOTMEGA
            for k, g in enumerate(gcs):  # the UDP output goes on beside the TCP stream
                msg = (mavlink2.MAVLink(None).parse_buffer(g.recv(65535)) or [])[0]
                assert msg.get_srcSystem() == k + 1
            gcs_mav = mavlink2.MAVLink(None, 245, 190)
            arm = bytes(gcs_mav.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs_mav))
            clients[1].sendall(b"\x00garbage" + arm[:7])
            tick()
            assert not host.vehicles[1].armed  # half a packet: waiting for the rest
            clients[1].sendall(arm[7:])
            ack = _read_until(clients[1], parsers[1], "COMMAND_ACK", pump=tick)
            assert ack.command == 400 and ack.result == ACCEPTED
            assert host.vehicles[1].armed and not host.vehicles[0].armed
            clients[1].close()
            for _ in range(3):
                tick()
            again = socket.create_connection(("127.0.0.1", serial0 + 10), timeout=2)
            clients.append(again)
            assert _read_until(again, mavlink2.MAVLink(None), "HEARTBEAT", pump=tick).get_srcSystem() == 2
    finally:
        for sock in gcs + clients:
            sock.close()


def test_serial0_ports_must_fit() -> None:
    with pytest.raises(ParameterError, match="serial0_port"):
        VehicleHost.create(3, "ardupilot", frame=FRAME, base_port=None, gcs_port=None, serial0_port=65520)
    with pytest.raises(ParameterError, match="gcs_port"):
        VehicleHost.create(3, "ardupilot", frame=FRAME, base_port=None, gcs_port=65530, gcs_port_step=10)


@pytest.mark.parametrize("loop", ["run", "run_async"])
def test_serial0_on_the_wall_clock(loop: str) -> None:
    """run() and run_async() watch the TCP server and every client, also one that comes after
    another has left."""
    import asyncio
    import threading

    port = 25880 if loop == "run" else 25890
    gcs_mav = mavlink2.MAVLink(None, 245, 190)

    def session(command: int) -> tuple[Any, Any]:
        with socket.create_connection(("127.0.0.1", port), timeout=2) as c:
            parser = mavlink2.MAVLink(None)
            hb = _read_until(c, parser, "HEARTBEAT")
            c.sendall(bytes(gcs_mav.command_long_encode(1, 1, command, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs_mav)))
            return hb, _read_until(c, parser, "COMMAND_ACK")

    with VehicleHost.create(1, "ardupilot", frame=FRAME, base_port=None, gcs_port=None,
                            serial0_port=port) as host:
        if loop == "run":
            stop = threading.Event()
            thread = threading.Thread(target=host.run, args=(stop,), daemon=True)
            thread.start()
            try:
                results = [session(400), session(400)]
            finally:
                stop.set()
                thread.join(timeout=5)
        else:
            async def main() -> list[tuple[Any, Any]]:
                stop = asyncio.Event()
                task = asyncio.create_task(host.run_async(stop))
                try:
                    return [await asyncio.to_thread(session, 400), await asyncio.to_thread(session, 400)]
                finally:
                    stop.set()
                    await asyncio.wait_for(task, 5.0)

            results = asyncio.run(main())
    for hb, ack in results:
        assert hb.get_srcSystem() == 1 and ack.command == 400 and ack.result == ACCEPTED


def test_the_own_companions_escape_count_is_kept_and_bad_ones_counted() -> None:
    b = Bench()
    assert b.v.companion_escapes is None  # nothing heard: not measured
    own = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    other = mavlink2.MAVLink(None, srcSystem=2, srcComponent=191)

    def named(mav: Any, name: bytes, value: int) -> None:
        b.v.handle_datagram(bytes(mavlink2.MAVLink_named_value_int_message(5, name, value).pack(mav)))

    named(own, b"FCS_ESC", 4)
    named(other, b"FCS_ESC", 9)  # another vehicle's companion
    named(own, b"FCS_FORM", 2)  # another name
    assert b.v.companion_escapes == 4
    named(own, b"FCS_ESC", -1)
    assert b.v.companion_escapes == 4 and b.v.stats.rejected_telemetry == 1
