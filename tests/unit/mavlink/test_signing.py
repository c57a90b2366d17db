"""MAVLink 2 signing: a forged frame never touches a genuine stream, key files are guarded.

The senders are plain pymavlink encoders (what any MAVLink 2 peer sends); the
receiver is a :class:`Channel` with the swarm's key, fed over an in-memory pair.
"""

from __future__ import annotations

import logging

import pytest

from fcs_companion.errors import LinkError
from fcs_companion.mavlink.link import Channel, load_signing_key, mavlink, memory_pair
from fcs_companion.mavlink.signing import SignatureCheck, signing_timestamp

KEY = bytes(range(1, 33))
WRONG = bytes(range(101, 133))
NOW_S = 1_800_000_000.0  # the receiver's wall clock (2027)
YEAR_S = 365 * 86400.0


def _sender(sysid: int, key: bytes, at_s: float, compid: int = 1, link_id: int = 1) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, sysid, compid)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = signing_timestamp(at_s)
    return mav


def _gpi(mav: mavlink.MAVLink, t_ms: int) -> bytes:
    return bytes(mavlink.MAVLink_global_position_int_message(t_ms, 473977420, 85455940, 508000, 20000,
                                                            100, 0, 0, 0).pack(mav))


class _Receiver:
    def __init__(self, clock: list[float] | None = None, **check: int) -> None:
        self.clock = clock if clock is not None else [NOW_S]
        self.tx, rx = memory_pair()
        self.ch = Channel(rx, 250, 1, signing_key=KEY, wall_time=lambda: self.clock[0])
        if check:
            assert self.ch._signature is not None
            self.ch._signature.max_streams = check["max_streams"]

    def accepted(self, frames: list[bytes]) -> list[int]:
        """time_boot_ms of the positions accepted out of ``frames``, in order."""
        for f in frames:
            self.tx.write(f)
        batch, _ = self.ch.receive_batch()
        return batch.fields[:, 0].tolist()

    def close(self) -> None:
        self.tx.close()
        self.ch.close()


@pytest.fixture
def rx():
    r = _Receiver()
    yield r
    r.close()


def test_a_forged_far_future_frame_does_not_lock_a_genuine_peer_out(rx):
    genuine = _sender(7, KEY, NOW_S)
    forger = _sender(7, WRONG, NOW_S + 10 * YEAR_S)  # same (link, sysid, compid), 10 years ahead
    assert rx.accepted([_gpi(genuine, 100)]) == [100]
    assert rx.accepted([_gpi(forger, 200)]) == []
    assert rx.accepted([_gpi(genuine, k) for k in (300, 400, 500)]) == [300, 400, 500]
    s = rx.ch.stats
    assert s.bad_signature == 1 and s.old_timestamp == 0 and s.future_timestamp == 0


def test_hundreds_of_forged_streams_blind_nobody(rx):
    forged = [_gpi(_sender(sysid, WRONG, NOW_S + 10 * YEAR_S, compid, link), 1)
              for sysid in range(1, 251) for compid, link in ((1, 1), (191, 1))]
    assert rx.accepted(forged) == []
    assert rx.ch.stats.bad_signature == 500
    assert rx.ch._signature is not None and rx.ch._signature.streams == {}  # nothing was stored
    genuine = [_gpi(_sender(sysid, KEY, NOW_S), 1000 + sysid) for sysid in range(1, 251)]
    assert rx.accepted(genuine) == [1000 + sysid for sysid in range(1, 251)]


def test_a_genuine_peer_far_ahead_of_our_clock_is_refused_and_moves_nothing(rx):
    ahead = _sender(7, KEY, NOW_S + YEAR_S)  # right key, clock a year fast
    assert rx.accepted([_gpi(ahead, 1)]) == []
    assert rx.ch.stats.future_timestamp == 1
    assert rx.accepted([_gpi(_sender(7, KEY, NOW_S), 2)]) == [2]  # the stream was not moved
    # ... and our own outgoing timestamps still follow our clock
    out = rx.ch.pack(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
    stamp = int.from_bytes(out[-12:-6], "little")
    assert abs(stamp - signing_timestamp(NOW_S)) < 100


def test_a_genuine_peer_a_few_seconds_ahead_is_accepted(rx):
    assert rx.accepted([_gpi(_sender(7, KEY, NOW_S + 5.0), 1)]) == [1]


def test_replays_and_stale_new_streams_are_refused(rx):
    genuine = _sender(7, KEY, NOW_S)
    first = _gpi(genuine, 1)
    assert rx.accepted([first, _gpi(genuine, 2)]) == [1, 2]
    assert rx.accepted([first]) == []  # a recorded frame sent again
    old = _sender(8, KEY, NOW_S - 120.0)  # a new stream two minutes behind
    assert rx.accepted([_gpi(old, 1)]) == []
    assert rx.ch.stats.old_timestamp == 2


def test_the_stream_table_is_bounded_and_forgets_silent_streams_first():
    clock = [NOW_S]
    r = _Receiver(clock, max_streams=4)
    try:
        assert r.accepted([_gpi(_sender(s, KEY, NOW_S), 1) for s in range(1, 6)]) == [1, 1, 1, 1]
        assert r.ch.stats.streams_full == 1
        clock[0] = NOW_S + 61.0  # the first four have been silent for longer than the window
        assert r.accepted([_gpi(_sender(9, KEY, clock[0]), 2)]) == [2]
        assert r.ch._signature is not None and len(r.ch._signature.streams) == 1
    finally:
        r.close()


def test_refusals_are_logged_at_most_once_per_reason_and_period(rx, caplog):
    forger = _sender(7, WRONG, NOW_S)
    with caplog.at_level(logging.WARNING, logger="fcs_companion.mavlink.signing"):
        rx.accepted([_gpi(forger, k) for k in range(500)])
    lines = [r for r in caplog.records if r.name == "fcs_companion.mavlink.signing"]
    assert len(lines) == 1 and "bad_signature" in lines[0].getMessage()
    assert rx.ch.stats.bad_signature == 500


def test_the_check_refuses_before_it_looks_at_the_stream():
    check = SignatureCheck(KEY, "test", now=lambda: NOW_S)
    frame = bytearray(_gpi(_sender(7, KEY, NOW_S), 1))
    frame[-7] ^= 0x01  # the timestamp's top byte: the signature no longer matches
    assert check.check(bytes(frame)) == "bad_signature" and check.streams == {}


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_key_files_others_can_read_are_refused(tmp_path, mode):
    f = tmp_path / "swarm.key"
    f.write_bytes(KEY)
    f.chmod(mode)
    with pytest.raises(LinkError, match="chmod 600"):
        load_signing_key(f)
    f.chmod(0o600)
    assert load_signing_key(f) == KEY


@pytest.mark.parametrize("content", [bytes(32), b"00" * 32 + b"\n"])
def test_all_zero_keys_are_refused(tmp_path, content):
    f = tmp_path / "zero.key"
    f.write_bytes(content)
    f.chmod(0o600)
    with pytest.raises(LinkError, match="all zeros"):
        load_signing_key(f)
