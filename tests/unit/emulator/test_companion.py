"""What the vehicle keeps of its own companion's messages: on
:class:`~sitl_harness.emulator.companion.CompanionReports`, then through a whole vehicle."""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sitl_harness.emulator.companion import COMPANION_COMPID, CompanionReports
from sitl_harness.emulator.state import VehicleStats


def test_the_phase_comes_from_the_own_companions_heartbeat_only(wire: Any) -> None:
    reports = CompanionReports(4, VehicleStats())
    assert reports.phase is None

    def heartbeat(custom_mode: int, src: tuple[int, int]) -> None:
        reports.on_heartbeat(wire(mavlink2.MAVLink_heartbeat_message(18, 8, 0, custom_mode, 4, 3), src))

    heartbeat(3, (4, COMPANION_COMPID))
    heartbeat(5, (5, COMPANION_COMPID))  # another vehicle's companion
    heartbeat(6, (4, 190))  # a ground station with our sysid
    assert reports.phase == 3


def test_escape_counts_from_fcs_esc(wire: Any) -> None:
    stats = VehicleStats()
    reports = CompanionReports(4, stats)
    own = (4, COMPANION_COMPID)
    reports.on_named_value_int(wire(mavlink2.MAVLink_named_value_int_message(1, b"FCS_ESC", 2), own))
    reports.on_named_value_int(wire(mavlink2.MAVLink_named_value_int_message(1, b"FCS_ESC", 7), (5, 191)))
    assert reports.escapes == 2
    reports.on_named_value_int(wire(mavlink2.MAVLink_named_value_int_message(1, b"FCS_ESC", -3), own))
    assert reports.escapes == 2 and stats.rejected_telemetry == 1


def test_the_own_companions_escape_count_is_kept_and_bad_ones_counted(bench: Any) -> None:
    b = bench()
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
