"""The command protocol: one COMMAND_ACK per command, to its sender, and what goes out before and after.

The first tests go through a whole vehicle's byte seam; the rest call
:class:`~sitl_harness.emulator.commands.Commands` with parameter tuples and message objects, on the
real mode state machine and telemetry, and read the outbox.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sitl_harness.emulator import SpawnState

ACCEPTED, DENIED, UNSUPPORTED = (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_DENIED,
                                 mavlink2.MAV_RESULT_UNSUPPORTED)
NAN = math.nan

# ----------------------------------------------------------------------------- through the vehicle


def test_every_command_is_acked(bench: Any) -> None:
    b = bench("px4")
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


def test_mission_request_list_gets_an_empty_mission(bench: Any) -> None:
    b = bench("px4")
    msgs = b.send(b.gcs.mission_request_list_encode(1, 1, 0))
    assert msgs[-1].get_type() == "MISSION_COUNT" and msgs[-1].count == 0


# ----------------------------------------------------------------------------- Commands itself


def _run(f: Any, command: int, *params: float) -> tuple[int, list[Any]]:
    p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
    result = f.commands.execute(command, p, 245, 190)
    return result, f.decoded(f.outbox.drain())


def _flight(flight: Any, decoded: Any, *args: Any, **kwargs: Any) -> Any:
    f = flight(*args, **kwargs)
    f.decoded = decoded
    return f


def test_each_command_gets_one_ack_to_its_sender(flight: Any, decoded: Any) -> None:
    f = _flight(flight, decoded, "px4")
    result, msgs = _run(f, 31000)
    assert result == UNSUPPORTED and [m.get_type() for m in msgs] == ["COMMAND_ACK"]
    ack = msgs[0]
    assert (ack.command, ack.result) == (31000, UNSUPPORTED)
    assert (ack.target_system, ack.target_component) == (245, 190)
    assert f.stats.commands == 1


def test_arm_says_and_announces_before_its_ack(flight: Any, decoded: Any) -> None:
    f = _flight(flight, decoded, "px4")
    result, msgs = _run(f, 400, 1)
    assert result == ACCEPTED and f.modes.armed
    assert [m.get_type() for m in msgs] == ["STATUSTEXT", "HEARTBEAT", "COMMAND_ACK"]
    assert msgs[1].base_mode & 128


def test_arm_disarm_parameters(flight: Any, decoded: Any) -> None:
    f = _flight(flight, decoded, "px4", spawn=SpawnState(alt_m=10.0, airborne=True))
    assert _run(f, 400, 0)[0] == DENIED  # disarm in the air
    assert _run(f, 400, 0, 21195)[0] == DENIED  # not the magic number
    assert _run(f, 400, 0, NAN)[0] == DENIED
    assert _run(f, 400, NAN, 21196)[0] == ACCEPTED  # NaN param1 is "disarm"; forced
    assert not f.modes.armed and f.body.on_ground


def test_requested_messages_go_out_after_the_ack(flight: Any, decoded: Any) -> None:
    f = _flight(flight, decoded, "ardupilot")
    for command, params, answer in ((512, (242,), "HOME_POSITION"), (512, (148,), "AUTOPILOT_VERSION"),
                                    (520, (), "AUTOPILOT_VERSION"), (510, (33,), "MESSAGE_INTERVAL")):
        result, msgs = _run(f, command, *params)
        assert result == ACCEPTED and [m.get_type() for m in msgs] == ["COMMAND_ACK", answer]
    assert msgs[1].message_id == 33 and msgs[1].interval_us == -1  # ArduCopter: off until asked
    assert _run(f, 511, 33, 0)[0] == ACCEPTED  # 0: the default rate
    assert _run(f, 510, 33)[1][1].interval_us == 100_000
    for command, params in ((512, (397,)), (512, (NAN,)), (510, (148,)), (510, (NAN,))):
        result, msgs = _run(f, command, *params)
        assert result == UNSUPPORTED and [m.get_type() for m in msgs] == ["COMMAND_ACK"]


def test_set_message_interval_results(flight: Any, decoded: Any) -> None:
    f = _flight(flight, decoded, "px4")
    assert _run(f, 511, 33, 250_000)[0] == ACCEPTED and f.telemetry.interval_us(33) == 250_000
    assert _run(f, 511, NAN, 250_000)[0] == DENIED  # no message id at all
    assert _run(f, 511, 33, NAN)[0] == UNSUPPORTED
    assert _run(f, 511, 148, 100_000)[0] == UNSUPPORTED  # not a stream
    assert f.telemetry.interval_us(33) == 250_000


def test_do_set_mode_and_flight_commands(flight: Any, decoded: Any) -> None:
    f = _flight(flight, decoded, "px4")
    assert _run(f, 176, 1, 4, 3)[0] == ACCEPTED and f.modes.mode == "AUTO.LOITER"
    assert _run(f, 176, 0, 4, 3)[0] == DENIED  # custom-mode flag missing
    # OFFBOARD without a recent setpoint: refused for now, as PX4 SIH answers it
    assert _run(f, 176, 1, 6)[0] == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert _run(f, 22, 0, 0, 0, 0, 0, 0, NAN)[0] == DENIED  # disarmed
    assert _run(f, 20)[0] == DENIED  # RTL on the ground
    assert _run(f, 21)[0] == ACCEPTED and f.modes.mode == "AUTO.LAND"
    _run(f, 176, 1, 4, 3)
    _run(f, 400, 1)
    result, msgs = _run(f, 22, 0, 0, 0, 0, 0, 0, NAN)
    assert result == ACCEPTED and f.modes.mode == "AUTO.TAKEOFF"
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "STATUSTEXT", "COMMAND_ACK"]


def test_command_int_takes_x_y_z_as_params_5_to_7(flight: Any, decoded: Any, wire: Any) -> None:
    f = _flight(flight, decoded, "ardupilot")
    f.modes.enter("GUIDED")
    f.modes.arm(force=False)
    f.outbox.drain()
    f.commands.on_command_int(wire(mavlink2.MAVLink_command_int_message(1, 1, 0, 22, 0, 0, 0, 0, 0, 0, 0, 0,
                                                                        7.0)))
    assert f.modes.takeoff_target_m == 7.0
    assert decoded(f.outbox.drain())[-1].result == ACCEPTED


def test_set_mode_message_is_acked_by_copter_only(flight: Any, decoded: Any, wire: Any) -> None:
    for personality, custom, mode, acked in (("ardupilot", 5, "LOITER", True),
                                             ("px4", (3 << 24) | (4 << 16), "AUTO.LOITER", False)):
        f = _flight(flight, decoded, personality)
        f.commands.on_set_mode(wire(mavlink2.MAVLink_set_mode_message(1, 1, custom)))
        assert f.modes.mode == mode
        acks = [m for m in decoded(f.outbox.drain()) if m.get_type() == "COMMAND_ACK"]
        assert [(a.command, a.result) for a in acks] == ([(11, ACCEPTED)] if acked else [])
    f = _flight(flight, decoded, "ardupilot")
    f.commands.on_set_mode(wire(mavlink2.MAVLink_set_mode_message(1, 0, 5)))  # custom flag missing
    f.commands.on_set_mode(wire(mavlink2.MAVLink_set_mode_message(1, 1, 99)))  # no such mode
    acks = [m for m in decoded(f.outbox.drain()) if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(11, DENIED), (11, DENIED)]
    assert f.modes.mode == "STABILIZE"
