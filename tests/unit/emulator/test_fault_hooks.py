"""What the harness's faults do to an emulated vehicle: a GPS loss stops its position messages,
a cut link drops everything in and out."""

from __future__ import annotations

import os
import socket

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator import EmulatedVehicle, ManualClock, SpawnState, VehicleHost, personality_by_name

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
DT = 0.1


def _types(packets: list[bytes]) -> list[str]:
    parser = mavlink2.MAVLink(None)
    return [m.get_type() for p in packets for m in parser.parse_buffer(p) or []]


def test_a_gps_loss_stops_the_position_messages_and_marks_the_gps_unhealthy() -> None:
    clock = ManualClock()
    veh = EmulatedVehicle(1, personality_by_name("px4"), FRAME, clock=clock,
                          spawn=SpawnState(alt_m=20.0, airborne=True, vel_ne_mps=(3.0, 0.0)))
    veh.set_position_valid(False)
    sent: list[str] = []
    for _ in range(15):
        clock.advance(DT)
        veh.step(DT)
        sent += _types(veh.drain_outbox())
    assert "GLOBAL_POSITION_INT" not in sent and "LOCAL_POSITION_NED" not in sent
    assert "HEARTBEAT" in sent  # the rest of the telemetry goes on
    assert not veh.telemetry.sys_status().onboard_control_sensors_health & 0x20
    veh.set_position_valid(True)
    clock.advance(DT)
    veh.step(DT)
    assert "GLOBAL_POSITION_INT" in _types(veh.drain_outbox())
    assert veh.telemetry.sys_status().onboard_control_sensors_health & 0x20


def test_a_cut_link_drops_what_comes_in_and_what_goes_out() -> None:
    clock = ManualClock()
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(0.2)
    port = listener.getsockname()[1]
    spawn = SpawnState(alt_m=10.0, airborne=True, vel_ne_mps=(2.0, 0.0))
    try:
        with VehicleHost.create(1, "px4", frame=FRAME, spawns=[spawn], clock=clock, base_port=port,
                                gcs_port=None) as host:
            host.block_link(0, True)
            gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
            arm = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                         0.0, 21196.0, 0, 0, 0, 0, 0)  # force disarm
            listener.sendto(bytes(arm.pack(gcs)), host.endpoints[0].bound)
            clock.advance(DT)
            host.pump()
            host.step(DT)
            assert host.vehicles[0].armed  # the command never arrived
            try:
                listener.recv(65535)
                raise AssertionError("a cut link sent something")
            except TimeoutError:
                pass
            assert host.blocked_datagrams(0) >= 2  # the command in, the telemetry out
            assert host.states()[0].pos_ne_m[0] > 0.0  # the vehicle flies on
            host.block_link(0, False)
            clock.advance(DT)
            host.step(DT)
            assert _types([listener.recv(65535)])  # telemetry flows again
    finally:
        listener.close()
