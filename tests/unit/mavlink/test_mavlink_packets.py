"""Packets (pure encode/decode) and the link seam: round trips with the wire's quantisation,
hostile bytes, signing, the in-memory pair and the seeded fault wrapper."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fcs_companion.errors import LinkError
from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.link import (
    Channel,
    FaultSpec,
    FaultyLink,
    NullLink,
    load_signing_key,
    mavlink,
    memory_pair,
    open_link,
)
from fcs_companion.mavlink.packets import (
    COMPANION_COMPID,
    PacketError,
    Setpoint,
    check_positions,
    companion_heartbeat,
    decode_escape_count,
    decode_formation,
    decode_global_position,
    encode_global_position,
    escape_count_message,
    fields_of,
    formation_message,
    position_problem,
    relay_global_position,
    set_message_interval,
    setpoint_message,
    statustext,
)

FRAME = LocalFrame(47.397742, 8.545594, 488.0)


def _wire(msg, sysid=7, compid=1):
    """Pack with a codec and parse back with another, as a receiver would see it."""
    tx = mavlink.MAVLink(None, sysid, compid)
    rx = mavlink.MAVLink(None, 250, 190)
    out = rx.parse_buffer(msg.pack(tx))
    assert out is not None and len(out) == 1
    return out[0]


# ---------------------------------------------------------------- GLOBAL_POSITION_INT


def test_global_position_round_trip_within_quantisation():
    msg = _wire(encode_global_position(FRAME, 12345, (123.456, -78.9), 31.25, (3.217, -4.444), -0.5))
    s = decode_global_position(FRAME, msg)
    assert s.sysid == 7 and s.time_boot_ms == 12345
    assert abs(s.pos_ne_m[0] - 123.456) < 0.02 and abs(s.pos_ne_m[1] + 78.9) < 0.02  # 1e-7 deg ~ 1.1 cm
    assert abs(s.alt_m - 31.25) < 0.002  # 1 mm
    assert abs(s.vel_ne_mps[0] - 3.22) < 1e-9 and abs(s.vel_ne_mps[1] + 4.44) < 1e-9  # cm/s, rounded
    assert abs(s.vz_mps + 0.5) < 1e-9


@settings(max_examples=60, deadline=None)
@given(n=st.floats(-5000, 5000), e=st.floats(-5000, 5000), alt=st.floats(0, 300),
       vn=st.floats(-30, 30), ve=st.floats(-30, 30))
def test_global_position_round_trip_property(n, e, alt, vn, ve):
    s = decode_global_position(FRAME, _wire(encode_global_position(FRAME, 1, (n, e), alt, (vn, ve))))
    assert math.hypot(s.pos_ne_m[0] - n, s.pos_ne_m[1] - e) < 0.03
    assert abs(s.alt_m - alt) < 0.01  # mm rounding plus the tangent plane's curvature over 5 km
    assert abs(s.vel_ne_mps[0] - vn) <= 0.005 + 1e-9 and abs(s.vel_ne_mps[1] - ve) <= 0.005 + 1e-9


def test_relay_is_a_field_for_field_copy():
    msg = _wire(encode_global_position(FRAME, 99, (10.0, 20.0), 30.0, (1.0, 2.0)))
    relayed = _wire(relay_global_position(msg), sysid=7, compid=1)
    for f in ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg"):
        assert getattr(relayed, f) == getattr(msg, f)


@pytest.mark.parametrize("field,value", [("lat", 900_000_001), ("lon", -1_800_000_001), ("alt", 99_000_000),
                                         ("vx", 9000)])
def test_global_position_out_of_range_rejected(field, value):
    msg = encode_global_position(FRAME, 1, (0.0, 0.0), 10.0, (0.0, 0.0))
    setattr(msg, field, value)
    with pytest.raises(PacketError) as info:
        decode_global_position(FRAME, msg, max_speed_mps=30.0)
    assert info.value.reason == "bad_field"


def test_each_field_problem_is_named_and_the_first_one_wins():
    good = fields_of(encode_global_position(FRAME, 1, (0.0, 0.0), 10.0, (0.0, 0.0)))[0]
    rows, want = [], []
    for col, value, text in [(1, 900_000_001, "lat out of range"), (2, -1_800_000_001, "lon out of range"),
                             (3, 99_000_000, "alt out of range"), (4, -(2**31), "relative_alt"),
                             (0, -1, "relative_alt/time_boot_ms"), (6, 3001, "velocity above"),
                             (1, 0, "more than 1000 km")]:
        row = good.copy()
        row[col] = value
        rows.append(row)
        want.append(text)
    both = good.copy()
    both[[1, 2]] = 0  # no fix ...
    both[5] = 9000  # ... and too fast: the no-fix problem comes first
    rows += [both, good]
    problem, approx = check_positions(FRAME, np.array(rows), max_speed_mps=30.0)
    named = [position_problem(int(c), r) for c, r in zip(problem[:7], rows[:7], strict=True)]
    assert [text.startswith(w) for text, w in zip(named, want, strict=True)] == [True] * 7
    assert position_problem(int(problem[7]), rows[7]).startswith("lat = lon = 0")
    assert problem[8] == 0 and np.all(np.abs(approx[8]) < 1.0)


@settings(max_examples=200, deadline=None)
@given(lat0=st.floats(-89.0, 89.0), lon0=st.floats(-180.0, 180.0), alt0=st.floats(-400.0, 5000.0),
       dlat=st.floats(-2.0, 2.0), dlon=st.floats(-2.0, 2.0), dalt=st.floats(-500.0, 500.0))
def test_to_ned_is_pymap3d_bit_for_bit(lat0, lon0, alt0, dlat, dlon, dalt):
    import pymap3d

    frame = LocalFrame(lat0, lon0, alt0)
    lat, lon = np.array([lat0 + dlat, lat0]), np.array([lon0 + dlon, lon0])
    alt = np.array([alt0 + dalt, alt0])
    want = np.stack(pymap3d.geodetic2ned(lat, lon, alt, lat0, lon0, alt0), axis=-1)
    assert np.array_equal(frame.to_ned(lat, lon, alt), want)


def test_global_position_no_fix_and_garbage_rejected():
    msg = encode_global_position(FRAME, 1, (0.0, 0.0), 10.0, (0.0, 0.0))
    msg.lat = msg.lon = 0
    with pytest.raises(PacketError):
        decode_global_position(FRAME, msg)
    msg.lat = "nonsense"
    with pytest.raises(PacketError):
        decode_global_position(FRAME, msg)
    with pytest.raises(PacketError):
        decode_global_position(FRAME, object())


# ---------------------------------------------------------------- setpoints and the rest


def test_setpoint_message_fields_are_float32_local_ned():
    sp = Setpoint(type_mask=0x0D23, z=-30.0, vx=1.0 / 3.0, vy=-2.5, afx=0.1, afy=1e40)
    m = _wire(setpoint_message(3, 4567, sp), sysid=3, compid=COMPANION_COMPID)
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (m.target_system, m.target_component, m.coordinate_frame) == (3, 1, mavlink.MAV_FRAME_LOCAL_NED)
    assert m.time_boot_ms == 4567 and m.type_mask == 0x0D23
    assert m.z == -30.0 and m.vx == float(np.float32(1.0 / 3.0)) and m.vy == -2.5
    assert m.afy == float(np.finfo(np.float32).max)  # clamped, not an OverflowError
    nan_sp = _wire(setpoint_message(3, 1, Setpoint(type_mask=0, yaw=math.nan)))
    assert math.isnan(nan_sp.yaw)


def test_formation_round_trip_and_other_names():
    m = _wire(formation_message(10, 2), sysid=4, compid=COMPANION_COMPID)
    assert decode_formation(m) == 2
    other = _wire(mavlink.MAVLink_named_value_int_message(1, b"BATT", 5))
    assert decode_formation(other) is None
    with pytest.raises(PacketError):
        decode_formation(_wire(mavlink.MAVLink_named_value_int_message(1, b"FCS_FORM", -1)))


def test_escape_count_round_trip_and_other_names():
    m = _wire(escape_count_message(20, 12), sysid=4, compid=COMPANION_COMPID)
    assert (m.name, m.value, m.time_boot_ms) == ("FCS_ESC", 12, 20)
    assert decode_escape_count(m) == 12 and decode_formation(m) is None
    assert decode_escape_count(_wire(formation_message(10, 2))) is None
    with pytest.raises(PacketError, match="FCS_ESC value -3 < 0"):
        decode_escape_count(_wire(mavlink.MAVLink_named_value_int_message(1, b"FCS_ESC", -3)))


def test_statustext_heartbeat_and_interval():
    t = _wire(statustext("x" * 80, mavlink.MAV_SEVERITY_WARNING))
    assert t.text == "x" * 50 and t.severity == mavlink.MAV_SEVERITY_WARNING
    hb = _wire(companion_heartbeat(3), compid=COMPANION_COMPID)
    assert (hb.type, hb.autopilot, hb.custom_mode) == (18, 8, 3)
    assert hb.get_srcComponent() == 191
    cmd = _wire(set_message_interval(5, 33, 10.0))
    assert (cmd.command, cmd.param1, cmd.param2) == (511, 33, 1e5)
    assert (cmd.target_system, cmd.target_component) == (5, 1)


# ---------------------------------------------------------------- channel, signing, links


def test_channel_source_component_and_garbage_counted():
    a, b = memory_pair()
    tx, rx = Channel(a, 9, 191), Channel(b, 1, 191)
    tx.send(companion_heartbeat(0))
    tx.send(formation_message(1, 0), src_component=1)
    a.write(b"\x00\x01garbage\xfe\xfd\x05")
    got = rx.receive()
    assert [(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in got] == [
        ("HEARTBEAT", 9, 191), ("NAMED_VALUE_INT", 9, 1)]
    assert rx.stats.bad_data >= 1
    a.close(), b.close()


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=300))
def test_random_bytes_never_raise_through_the_decoder(data):
    ch = Channel(NullLink(), 1, 191)
    for m in ch.parse(data):
        assert m.get_type() != "BAD_DATA"
    ch.parse(data + formation_message(1, 0).pack(mavlink.MAVLink(None, 2, 1)))


def test_signing_rejects_unsigned_and_wrongly_signed():
    key, other = bytes(range(32)), bytes(32)
    a, b = memory_pair()
    rx = Channel(b, 1, 1, signing_key=key)
    Channel(a, 2, 1, signing_key=key, link_id=1).send(formation_message(1, 0))
    Channel(a, 3, 1).send(formation_message(1, 0))  # unsigned
    Channel(a, 4, 1, signing_key=other).send(formation_message(1, 0))  # wrong key
    got = rx.receive()
    assert [m.get_srcSystem() for m in got] == [2]
    assert rx.stats.unsigned_rejected == 1 and rx.stats.bad_signature == 1
    a.close(), b.close()


def test_signing_key_file(tmp_path):
    raw = tmp_path / "raw.key"
    raw.write_bytes(bytes(range(32)))
    hexf = tmp_path / "hex.key"
    hexf.write_text(bytes(range(32)).hex() + "\n")
    raw.chmod(0o600), hexf.chmod(0o400)
    assert load_signing_key(raw) == load_signing_key(hexf) == bytes(range(32))
    bad = tmp_path / "bad.key"
    bad.write_bytes(b"short")
    bad.chmod(0o600)
    with pytest.raises(LinkError):
        load_signing_key(bad)
    with pytest.raises(LinkError):
        load_signing_key(tmp_path / "missing.key")


@pytest.mark.parametrize("conn", ["bogus:1", "udpin:nohostport", "udpout:127.0.0.1:notaport",
                                  "udpin:127.0.0.1:70000", "serial:/dev/fcs-does-not-exist:57600",
                                  "serial:ttyS0", ""])
def test_open_link_errors_are_link_errors(conn):
    with pytest.raises(LinkError):
        open_link(conn)


def test_udp_links_talk_over_loopback():
    server = open_link("udpin:127.0.0.1:34990")
    client = open_link("udpout:127.0.0.1:34990")
    try:
        tx, rx = Channel(client, 5, 191), Channel(server, 1, 1)
        tx.send(companion_heartbeat(1))
        import time

        deadline = time.monotonic() + 2.0
        got = []
        while not got and time.monotonic() < deadline:
            got = rx.receive()
        assert got and got[0].get_srcSystem() == 5
        Channel(server, 1, 1).send(companion_heartbeat(2))  # udpin answers whoever spoke
        deadline = time.monotonic() + 2.0
        back = []
        while not back and time.monotonic() < deadline:
            back = tx.receive()
        assert back and back[0].custom_mode == 2
    finally:
        server.close()
        client.close()


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _chunks(n):
    return [formation_message(k, 0).pack(mavlink.MAVLink(None, 2, 1)) for k in range(n)]


def test_fault_wrapper_loss_duplicate_corrupt():
    a, b = memory_pair()
    lossy = FaultyLink(a, np.random.default_rng(1), tx=FaultSpec(loss=1.0))
    for c in _chunks(5):
        lossy.write(c)
    assert b.read() == [] and lossy.tx_counters.dropped == 5
    dup = FaultyLink(a, np.random.default_rng(1), tx=FaultSpec(duplicate=1.0))
    for c in _chunks(3):
        dup.write(c)
    assert len(b.read()) == 6
    bad = FaultyLink(a, np.random.default_rng(1), tx=FaultSpec(corrupt=1.0))
    for c in _chunks(20):
        bad.write(c)
    rx = Channel(b, 1, 1)
    assert len(rx.receive()) < 20 and rx.stats.bad_data > 0
    a.close(), b.close()


def test_fault_wrapper_delay_and_reorder_are_seeded():
    def run(seed):
        clock = _Clock()
        a, b = memory_pair()
        link = FaultyLink(b, np.random.default_rng(seed), now=clock, rx=FaultSpec(delay_s=0.1, jitter_s=0.1))
        for c in _chunks(30):
            a.write(c)
        assert link.read() == [] and link.wakeup_at() is not None
        clock.t = 0.25
        got = link.read()
        assert len(got) == 30 and link.wakeup_at() is None
        order = [Channel(NullLink(), 1, 1).parse(c)[0].time_boot_ms for c in got]
        a.close(), b.close()
        return order

    first = run(3)
    assert first == run(3)
    assert first != sorted(first)  # jitter reorders
