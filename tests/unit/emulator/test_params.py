"""The parameter set and the parameter protocol: through a whole vehicle's byte seam, then on
:class:`~sitl_harness.emulator.params.Parameters` itself with message objects and its outbox."""

from __future__ import annotations

import logging
import math
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.errors import ParameterError
from sitl_harness.emulator import VehicleConfig, personality_by_name
from sitl_harness.emulator.link import Outbox, VehicleLog
from sitl_harness.emulator.params import Parameters, param_name
from sitl_harness.emulator.personalities import Px4

REAL32, INT32 = mavlink2.MAV_PARAM_TYPE_REAL32, mavlink2.MAV_PARAM_TYPE_INT32


def test_parameter_protocol_over_the_wire(bench: Any) -> None:
    b = bench("px4")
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


def _served(personality: str, sysid: int = 3,
            config: VehicleConfig | None = None) -> tuple[Parameters, Outbox]:
    """Parameters of vehicle ``sysid`` and the outbox they answer into."""
    log = VehicleLog(logging.getLogger("test.emulator"), sysid)
    outbox = Outbox(sysid, log)
    return Parameters(sysid, personality_by_name(personality), config or VehicleConfig(), outbox, log), outbox


def _parameters(personality: str, sysid: int = 3, config: VehicleConfig | None = None) -> Parameters:
    return _served(personality, sysid, config)[0]


def _answers(outbox: Outbox, decoded: Any) -> list[tuple[str, float, int, int, int]]:
    """The PARAM_VALUE answers queued since the last call."""
    return [(m.param_id, m.param_value, m.param_type, m.param_count, m.param_index)
            for m in decoded(outbox.drain())]


def test_the_configuration_is_stored_in_the_firmwares_parameters() -> None:
    px4 = _parameters("px4", config=VehicleConfig(vmax_mps=7.0, amax_mps2=3.0, takeoff_alt_m=12.0))
    assert (px4.values["MPC_XY_VEL_MAX"], px4.values["MPC_ACC_HOR_MAX"], px4.values["MIS_TAKEOFF_ALT"],
            px4.values["MAV_SYS_ID"]) == (7.0, 3.0, 12.0, 3.0)
    ap = _parameters("ardupilot", config=VehicleConfig(vmax_mps=7.0, amax_mps2=3.0, takeoff_alt_m=12.0))
    assert (ap.values["WP_SPD"], ap.values["WP_ACC"], ap.values["PILOT_TKO_ALT_M"],
            ap.values["MAV_SYSID"]) == (7.0, 3.0, 10.0, 3.0)  # PILOT_TKO_ALT_M tops at 10 m
    with pytest.raises(ParameterError, match="MPC_ACC_HOR_MAX"):
        _parameters("px4", config=VehicleConfig(amax_mps2=31.0))


def test_what_a_parameter_accepts() -> None:
    p = _parameters("px4")
    assert p.accepts("COM_OF_LOSS_T", 0.0) and p.accepts("COM_OF_LOSS_T", 60.0)
    assert not p.accepts("COM_OF_LOSS_T", 60.5) and not p.accepts("COM_OF_LOSS_T", math.nan)
    assert p.accepts("SYS_HITL", 2.0) and not p.accepts("SYS_HITL", 1.5)  # integer
    assert not p.accepts("MAV_SYS_ID", 3.0)  # read-only
    assert not p.accepts("NO_SUCH", 1.0)


def test_request_list_and_read_answer_in_the_firmwares_encoding(decoded: Any, wire: Any) -> None:
    p, outbox = _served("px4")
    p.on_request_list(wire(mavlink2.MAVLink_param_request_list_message(3, 1)))
    answers = _answers(outbox, decoded)
    assert [a[0] for a in answers] == [s.name for s in Px4.param_specs]
    n = len(Px4.param_specs)
    assert {(a[3], a[4]) for a in answers} == {(n, k) for k in range(n)}
    hitl = next(a for a in answers if a[0] == "SYS_HITL")
    assert hitl[2] == INT32 and hitl[1] == Px4().encode_param(Px4.param_specs[6], 0)  # bytewise
    p.on_request_read(wire(mavlink2.MAVLink_param_request_read_message(3, 1, b"", 2)))
    p.on_request_read(wire(mavlink2.MAVLink_param_request_read_message(3, 1, b"", n)))  # past the end
    p.on_request_read(wire(mavlink2.MAVLink_param_request_read_message(3, 1, b"MIS_TAKEOFF_ALT", -1)))
    assert [(a[0], a[2], a[4]) for a in _answers(outbox, decoded)] == [("MPC_XY_VEL_MAX", REAL32, 2),
                                                                  ("MIS_TAKEOFF_ALT", REAL32, 5)]


def test_param_set_takes_or_echoes_and_ignores_unknown_names(decoded: Any, wire: Any) -> None:
    p, outbox = _served("ardupilot")
    p.on_set(wire(mavlink2.MAVLink_param_set_message(3, 1, b"GUID_TIMEOUT", 1.5, REAL32)))
    p.on_set(wire(mavlink2.MAVLink_param_set_message(3, 1, b"GUID_TIMEOUT", 9.0, REAL32)))  # > 5
    p.on_set(wire(mavlink2.MAVLink_param_set_message(3, 1, b"FRAME_CLASS", 2.4, INT32)))  # C cast: rounds
    p.on_set(wire(mavlink2.MAVLink_param_set_message(3, 1, b"NO_SUCH", 1.0, REAL32)))
    assert [(a[0], a[1]) for a in _answers(outbox, decoded)] == [("GUID_TIMEOUT", 1.5), ("GUID_TIMEOUT", 1.5),
                                                            ("FRAME_CLASS", 2.0)]
    assert p.values["GUID_TIMEOUT"] == 1.5 and p.values["FRAME_CLASS"] == 2.0


def test_set_limits_checks_the_encoded_values() -> None:
    p = _parameters("ardupilot")
    values = p.values
    p.set_limits(7.5, 3.0)
    assert (values["WP_SPD"], values["WP_ACC"]) == (7.5, 3.0) and p.values is values
    with pytest.raises(ParameterError, match="WP_SPD"):
        p.set_limits(25.0, 3.0)  # > 20 m/s
    assert values["WP_SPD"] == 7.5


def test_param_names_lose_their_padding() -> None:
    assert param_name(b"COM_OF_LOSS_T\x00\x00\x00") == "COM_OF_LOSS_T"
    assert param_name("MPC_XY_VEL_MAX") == "MPC_XY_VEL_MAX"
    assert param_name(b"\xffBAD") == "\ufffdBAD"
