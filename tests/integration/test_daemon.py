"""The real ``fcs-companion`` process against a fake autopilot (pymavlink over loopback UDP),
and against the harness's emulated vehicle.

Each test uses its own ports (34000+) on 127.0.0.1 only.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import contextlib
import itertools
import math
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.packets import encode_global_position

pytestmark = [pytest.mark.integration]

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
LOOPBACK = "127.0.0.1"
PX4_POSCTL, PX4_OFFBOARD, APM_LOITER, APM_GUIDED = 3 << 16, 6 << 16, 5, 4
PX4_AUTO_LOITER = (4 << 16) | (3 << 24)
ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND

MISSION = """
version: 1
name: itest
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
guide_paths:
  - {name: north, points_ne_m: [[0, 0], [600, 0]]}
formations:
  - {name: alpha, altitude_m: 20, guide_path: north, end_action: hold,
     vehicles: {sysids: [1, 2, 3], vmax_mps: 8, amax_mps2: 5}}
"""


@pytest.fixture
def mission_file(tmp_path: Path) -> Path:
    p = tmp_path / "mission.yaml"
    p.write_text(MISSION)
    return p


def _companion(mission: Path, ap_port: int, swarm_port: int, *extra: str,
               autopilot: str = "udpin", env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    """A companion, its swarm link unsigned (these tests inject bare frames) unless ``extra`` gives a key."""
    signing = [] if "--signing-key" in extra else ["--unsigned"]
    cmd = [sys.executable, "-m", "fcs_companion.mavlink.cli", "--mission", str(mission), "--sysid", "1",
           "--autopilot", f"{autopilot}:{LOOPBACK}:{ap_port}", "--swarm", f"udpout:{LOOPBACK}:{swarm_port}",
           "--log-format", "json", *signing, *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=None if env is None else {**os.environ, **env})


@contextlib.contextmanager
def _cleanup(proc: subprocess.Popen[str], *links: Any) -> Any:
    """Whatever a test asserts, the companion is killed and every socket closed."""
    try:
        yield
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for link in links:
            link.close()


def _stop(proc: subprocess.Popen[str], timeout: float = 10.0) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"companion did not stop on SIGTERM:\n{err[-3000:]}") from None
    return proc.returncode, err


@dataclass
class Received:
    t: float
    msg: Any


@dataclass
class FakeAutopilot:
    """A minimal autopilot: HEARTBEAT, EXTENDED_SYS_STATE, GLOBAL_POSITION_INT, COMMAND_ACK; accepts
    DO_SET_MODE if told to.

    It starts on the ground (disarmed, ON_GROUND, at the origin's altitude) and takes off ``takeoff_s``
    after the companion's first message: armed, in the air at the formation's 20 m, as an operator
    flies it up once the companion is running. ``airborne=True``: armed and in the air from the start
    (the companion restarts in flight); ``landed_state=False``: no EXTENDED_SYS_STATE."""

    companion_port: int
    autopilot: int = mavlink.MAV_AUTOPILOT_PX4
    custom_mode: int = PX4_POSCTL
    accept_mode: bool = True
    send_heartbeat: bool = True
    send_position: bool = True
    airborne: bool = False
    takeoff_s: float = 2.5
    landed_state: bool = True
    pos_ne_m: tuple[float, float] = (0.0, 0.0)
    rate_hz: float = 10.0
    received: list[Received] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.settimeout(0.02)
        self.mav = mavlink.MAVLink(None, 1, 1)
        self.parser = mavlink.MAVLink(None, 255, 0)
        self.parser.robust_parsing = True
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._t0 = time.monotonic()
        self._companion_seen: float | None = None

    def start(self) -> FakeAutopilot:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.sock.close()

    def send(self, msg: Any) -> None:
        self.send_raw(msg.pack(self.mav))

    def send_raw(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendto(data, (LOOPBACK, self.companion_port))

    def _run(self) -> None:
        next_tick = time.monotonic()
        k = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_tick:
                next_tick += 1.0 / self.rate_hz
                tb = round((now - self._t0) * 1000)
                seen = self._companion_seen
                self.airborne = self.airborne or (seen is not None and now - seen >= self.takeoff_s)
                if self.send_heartbeat and k % 2 == 0:
                    base = 1 | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.airborne else 0)
                    self.send(mavlink.MAVLink_heartbeat_message(2, self.autopilot, base, self.custom_mode,
                                                                4, 3))
                    if self.landed_state:
                        landed = mavlink.MAV_LANDED_STATE_IN_AIR if self.airborne else ON_GROUND
                        self.send(mavlink.MAVLink_extended_sys_state_message(0, landed))
                if self.send_position:
                    alt = 20.0 if self.airborne else 0.0
                    self.send(encode_global_position(FRAME, tb, self.pos_ne_m, alt, (0.0, 0.0)))
                k += 1
            try:
                data = self.sock.recv(65535)
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                continue
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    continue
                with self.lock:
                    self.received.append(Received(time.monotonic(), m))
                    if self._companion_seen is None:
                        self._companion_seen = time.monotonic()
                if m.get_type() == "COMMAND_LONG":
                    ok = True
                    if m.command == mavlink.MAV_CMD_DO_SET_MODE:
                        ok = self.accept_mode
                        if ok:
                            p2 = int(m.param2)
                            self.custom_mode = p2 << 16 if self.autopilot == 12 else p2
                    self.send(mavlink.MAVLink_command_ack_message(
                        m.command, mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED))

    def of_type(self, mtype: str, since: float = 0.0) -> list[Received]:
        with self.lock:
            return [r for r in self.received if r.msg.get_type() == mtype and r.t >= since]

    def wait_for(self, pred: Any, timeout: float, what: str) -> Received:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for r in self.received:
                    if pred(r.msg):
                        return r
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}")

    def wait_count(self, mtype: str, n: int, since: float, timeout: float) -> list[Received]:
        """The messages of ``mtype`` received after ``since``, once there are at least ``n``."""
        deadline = time.monotonic() + timeout
        while len(got := self.of_type(mtype, since=since)) < n:
            if time.monotonic() > deadline:
                raise AssertionError(f"{len(got)} {mtype} in {timeout} s, wanted {n}")
            time.sleep(0.02)
        return got

    def statustexts(self) -> list[str]:
        return [r.msg.text for r in self.of_type("STATUSTEXT")]


class SwarmSink:
    """The network emulator's side of the companion's ``udpout`` swarm link."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, port))
        self.sock.settimeout(0.05)
        self.parser = mavlink.MAVLink(None, 255, 0)
        self.parser.robust_parsing = True
        self.peer_addr: tuple[str, int] | None = None

    def read(self, duration: float) -> list[Any]:
        out: list[Any] = []
        deadline = time.monotonic() + duration
        while time.monotonic() < deadline:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, BlockingIOError):
                continue
            self.peer_addr = addr
            out.extend(m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")
        return out

    def send_raw(self, data: bytes) -> None:
        if self.peer_addr is not None:
            self.sock.sendto(data, self.peer_addr)

    def close(self) -> None:
        self.sock.close()


def _engaged(ap: FakeAutopilot, timeout: float = 10.0) -> None:
    ap.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "NAVIGATE" in m.text, timeout, "NAVIGATE")


@pytest.mark.timeout(60)
def test_px4_sequence_rate_and_foreign_mode_change(mission_file: Path) -> None:
    ap = FakeAutopilot(34001).start()
    swarm = SwarmSink(34002)
    proc = _companion(mission_file, 34001, 34002)
    with _cleanup(proc, ap, swarm):
        hb = ap.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191, 15,
                         "companion HB")
        assert (hb.msg.type, hb.msg.autopilot, hb.msg.get_srcSystem()) == (18, 8, 1)
        ap.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 511 and m.param1 == 33
                    and m.param2 == 100_000, 10, "SET_MESSAGE_INTERVAL")
        req = ap.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 176, 10, "DO_SET_MODE")
        assert (req.msg.param1, req.msg.param2) == (1, 6)
        assert (req.msg.target_system, req.msg.target_component) == (1, 1)
        sps = ap.of_type("SET_POSITION_TARGET_LOCAL_NED")
        first = sps[0].t
        before = [r for r in sps if r.t < req.t]
        assert req.t - first > 1.0 and len(before) >= 10  # streamed > 1 s before the mode request
        _engaged(ap)
        t0 = time.monotonic()
        time.sleep(2.0)
        window = ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=t0)
        rate = len(window) / 2.0
        assert 8.0 <= rate <= 12.0, rate
        assert all(r.msg.type_mask == 0x0D23 and r.msg.coordinate_frame == 1 and r.msg.z == -20.0
                   and r.msg.target_system == 1 and r.msg.target_component == 1 for r in window)
        assert window[-1].msg.afx > 0.5  # pulled north along the guide path
        gaps = [b.t - a.t for a, b in itertools.pairwise(window)]
        assert max(gaps) < 0.5  # never below 2 Hz
        relays = [m for m in swarm.read(0.5) if m.get_type() == "GLOBAL_POSITION_INT"]
        assert relays and all(m.get_srcSystem() == 1 and m.get_srcComponent() == 1 for m in relays)
        texts = ap.statustexts()
        for phase in ("PRESTREAM", "ENGAGE", "NAVIGATE"):  # WAIT went out before udpin had a peer
            assert any(phase in t for t in texts), (phase, texts)
        # a ground station switches the vehicle to POSCTL: the companion stops at once, for good
        ap.custom_mode = PX4_POSCTL
        ap.accept_mode = False
        t_switch = time.monotonic()
        ap.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "OVERRIDDEN" in m.text, 3, "OVERRIDDEN")
        time.sleep(3.0)
        late = ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=t_switch + 0.6)
        assert late == [], f"{len(late)} setpoints after the override"
        assert [r for r in ap.of_type("COMMAND_LONG", since=t_switch) if r.msg.command == 176] == []
        code, err = _stop(proc)
        assert code == 0 and "Traceback" not in err
        assert '"sysid": 1' in err  # every JSON record carries the vehicle's sysid


@pytest.mark.timeout(60)
def test_ardupilot_mask_stale_position_hold_and_heartbeat_loss(mission_file: Path) -> None:
    ap = FakeAutopilot(34011, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode=APM_LOITER).start()
    swarm = SwarmSink(34012)
    proc = _companion(mission_file, 34011, 34012)
    with _cleanup(proc, ap, swarm):
        req = ap.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 176, 15, "DO_SET_MODE")
        assert (req.msg.param1, req.msg.param2) == (1, 4)
        _engaged(ap)
        time.sleep(0.5)
        assert all(r.msg.type_mask == 0x0C07 for r in ap.of_type("SET_POSITION_TARGET_LOCAL_NED"))
        # own position goes stale: hold setpoints keep streaming (brake and hover)
        ap.send_position = False
        t_stale = time.monotonic()
        ap.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "stale" in m.text, 4, "stale STATUSTEXT")
        # at least 5 of them, well after the stale report (the 10 Hz stream gives them in 0.5 s; the
        # deadline only allows for a loaded machine)
        held = ap.wait_count("SET_POSITION_TARGET_LOCAL_NED", 5, since=t_stale + 1.5, timeout=4.0)
        assert all(abs(r.msg.afx) < 1e-3 and abs(r.msg.vx) < 1e-3 for r in held[-3:])
        ap.send_position = True
        ap.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "back" in m.text, 4, "position back")
        # the autopilot's heartbeat stops: stop commanding
        ap.send_heartbeat = False
        ap.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "LOST" in m.text, 6, "LOST")
        t_lost = time.monotonic()
        time.sleep(1.5)
        assert ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=t_lost + 0.3) == []
        code, err = _stop(proc)
        assert code == 0, err[-2000:]


@pytest.mark.timeout(60)
def test_param_refusal_garbage_and_sigterm(mission_file: Path) -> None:
    ap = FakeAutopilot(34021).start()
    swarm = SwarmSink(34022)
    proc = _companion(mission_file, 34021, 34022)
    with _cleanup(proc, ap, swarm):
        ap.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191, 15, "companion HB")
        gcs = mavlink.MAVLink(None, 255, 190)
        ap.send_raw(mavlink.MAVLink_param_set_message(1, 191, b"FCS_RS", -5.0, 9).pack(gcs))
        pv = ap.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "FCS_RS", 5, "PARAM_VALUE")
        assert pv.msg.param_value == 50.0 and pv.msg.param_count == 15
        ap.send_raw(mavlink.MAVLink_param_set_message(1, 191, b"FCS_VMAX", 7.5, 9).pack(gcs))
        ap.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "FCS_VMAX"
                    and m.param_value == 7.5, 5, "FCS_VMAX accepted")
        # garbage on both links: random bytes, truncated packets, a wrong sysid, absurd fields
        swarm.read(0.5)  # learn the companion's swarm address
        junk = [os.urandom(n) for n in (1, 7, 60, 300, 1000)]
        peer = mavlink.MAVLink(None, 2, 1)
        good = encode_global_position(FRAME, 5, (1.0, 1.0), 20.0, (0.0, 0.0)).pack(peer)
        absurd = mavlink.MAVLink_global_position_int_message(9, 2**31 - 1, -(2**31), 0, 0, 32767, -32768,
                                                             0, 0)
        junk += [good[:10], good[:-1], b"\xfd" * 50, absurd.pack(mavlink.MAVLink(None, 2, 1)),
                 absurd.pack(mavlink.MAVLink(None, 99, 1)), absurd.pack(mavlink.MAVLink(None, 1, 1))]
        for _ in range(20):
            for j in junk:
                ap.send_raw(j)
                swarm.send_raw(j)
        time.sleep(1.0)
        assert proc.poll() is None
        t = time.monotonic()
        ap.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191
                    and time.monotonic() > t, 3, "heartbeat after garbage")
        code, err = _stop(proc)
        assert code == 0 and "Traceback" not in err, err[-3000:]
        assert "stopped (SIGTERM)" in err


_FLOODER = """
import os, random, socket, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink
host, port, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
rnd = random.Random(5)
frames = []
for sysid in range(2, 250):
    mav = mavlink.MAVLink(None, sysid, 191)
    frames.append(bytes(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(mav)))
    frames.append(bytes(mavlink.MAVLink_named_value_int_message(1, b"FCS_FORM", 0).pack(mav)))
grams = []
for _ in range(32):  # 10-65 KB of valid frames each (cheap to forge, costly to decode)
    size, out = rnd.randint(10_000, 65_000), bytearray()
    while len(out) + 40 < size:
        out += rnd.choice(frames)
    grams.append(bytes(out))
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
end, k, t = time.monotonic() + seconds, 0, time.monotonic()
while time.monotonic() < end:
    for _ in range(10):  # 1,000 datagrams a second
        try:
            sock.sendto(grams[k % 32], (host, port))
        except OSError:
            pass
        k += 1
    t += 0.01
    time.sleep(max(0.0, t - time.monotonic()))
print(k)
"""


@pytest.mark.timeout(90)
def test_a_swarm_flood_does_not_starve_the_control_loop(mission_file: Path) -> None:
    """1,000 datagrams a second of 10-65 KB of valid frames on the swarm link, from another
    process: setpoints keep flowing at the control rate and the companion stays in NAVIGATE."""
    ap = FakeAutopilot(34061).start()
    swarm = SwarmSink(34062)
    proc = _companion(mission_file, 34061, 34062)
    with _cleanup(proc, ap, swarm):
        _engaged(ap, 15)
        swarm.read(0.5)  # learn the companion's swarm address
        assert swarm.peer_addr is not None
        flood = subprocess.Popen([sys.executable, "-c", _FLOODER, swarm.peer_addr[0], str(swarm.peer_addr[1]),
                                  "5"], stdout=subprocess.PIPE, text=True)
        try:
            time.sleep(1.0)
            t0 = time.monotonic()
            time.sleep(3.0)
            window = ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=t0)
            sent = int(flood.communicate(timeout=30)[0])
        finally:
            if flood.poll() is None:
                flood.kill()
                flood.communicate()
        assert sent > 3000  # the flood really ran
        gaps = [b.t - a.t for a, b in itertools.pairwise(window)]
        assert len(window) >= 24 and max(gaps) < 0.5, (len(window), max(gaps, default=None))
        texts = ap.statustexts()
        assert not any("OVERRIDDEN" in t or "LOST" in t for t in texts), texts
        code, err = _stop(proc)
        assert code == 0 and "Traceback" not in err, err[-3000:]
        final = [ln for ln in err.splitlines() if '"final:' in ln or "final: " in ln]
        assert final and "swarm_read_cut=" in final[-1], err[-2000:]


@pytest.mark.timeout(60)
def test_lockstep_over_udp(mission_file: Path) -> None:
    """The harness's lock-step protocol: GPI(t) -> relay -> SYSTEM_TIME(t) -> setpoint(t)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((LOOPBACK, 0))
    sock.settimeout(0.05)
    swarm = SwarmSink(34032)
    proc = _companion(mission_file, 34031, 34032, "--lockstep")
    mav, parser = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None, 255, 0)
    parser.robust_parsing = True

    def send(msg: Any) -> None:
        sock.sendto(msg.pack(mav), (LOOPBACK, 34031))

    def recv(duration: float) -> list[Any]:
        out: list[Any] = []
        deadline = time.monotonic() + duration
        while time.monotonic() < deadline:
            try:
                data = sock.recv(65535)
            except (TimeoutError, BlockingIOError):
                continue
            out.extend(m for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")
        return out

    with _cleanup(proc, sock, swarm):
        # announce ourselves until the companion's wall-clock heartbeat shows it is up
        deadline = time.monotonic() + 15
        up = False
        while not up and time.monotonic() < deadline:
            send(mavlink.MAVLink_heartbeat_message(2, 12, 129, PX4_POSCTL, 4, 3))
            up = any(m.get_type() == "HEARTBEAT" for m in recv(0.3))
        assert up
        setpoints = []
        for tick in range(1, 31):
            tb = tick * 100
            send(mavlink.MAVLink_heartbeat_message(2, 12, 129, PX4_POSCTL, 4, 3))
            send(encode_global_position(FRAME, tb, (0.0, 0.0), 20.0, (0.0, 0.0)))
            relays = [m for m in swarm.read(0.3) if m.get_type() == "GLOBAL_POSITION_INT"]
            assert relays and relays[-1].time_boot_ms == tb  # relayed on receipt, before SYSTEM_TIME
            send(mavlink.MAVLink_system_time_message(0, tb))
            got = [m for m in recv(0.3) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
            setpoints.extend(got)
            if tick > 1:  # the first tick only moves WAIT -> PRESTREAM
                assert got and got[-1].time_boot_ms == tb
        assert len(setpoints) >= 25
        code, err = _stop(proc)
        assert code == 0, err[-2000:]


@pytest.mark.timeout(60)
def test_cli_errors_are_one_line(mission_file: Path, tmp_path: Path) -> None:
    base = [sys.executable, "-m", "fcs_companion.mavlink.cli"]
    ok = ["--autopilot", "udpin:127.0.0.1:34041", "--swarm", "udpout:127.0.0.1:34042", "--unsigned"]
    links = ok[:4]
    open_key = tmp_path / "open.key"
    open_key.write_bytes(os.urandom(32))
    open_key.chmod(0o644)
    bad_mission = tmp_path / "bad.yaml"
    bad_mission.write_text("version: 1\nname: x\norigin: {lat_deg: 100, lon_deg: 0}\n")
    cases = [
        (["--mission", str(mission_file), "--sysid", "0", *ok], 2),
        (["--mission", str(mission_file), *ok], 2),
        # a malformed connection string is a usage error; a well-formed one that cannot open is not
        (["--mission", str(mission_file), "--sysid", "1", "--autopilot", "udpin:x", "--swarm", "y",
          "--unsigned"], 2),
        (["--mission", str(mission_file), "--sysid", "1", "--autopilot", "udpin:192.0.2.1:34041",
          "--swarm", "udpout:127.0.0.1:34042", "--unsigned"], 1),
        (["--mission", str(mission_file), "--sysid", "9", *ok], 1),
        (["--mission", str(bad_mission), "--sysid", "1", *ok], 1),
        (["--mission", str(tmp_path / "missing.yaml"), "--sysid", "1", *ok], 1),
        (["--mission", str(mission_file), "--sysid", "1", "--signing-key", str(tmp_path / "no"), *links], 1),
        (["--mission", str(mission_file), "--sysid", "1", *links], 2),  # signed by default: key or --unsigned
        (["--mission", str(mission_file), "--sysid", "1", "--signing-key", str(open_key), *links], 1),
        (["--mission", str(mission_file), "--sysid", "1", "--gcs-sysid", "0", *ok], 2),
    ]
    for args, code in cases:
        r = subprocess.run(base + args, capture_output=True, text=True, timeout=30)
        assert r.returncode == code, (args, r.returncode, r.stderr)
        assert "Traceback" not in r.stderr, r.stderr
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("fcs-companion")]
        assert lines, r.stderr
        if "udpin:x" in args:
            assert "argument --autopilot: udpin:x:" in r.stderr and "accepted forms are" in r.stderr


@pytest.mark.timeout(60)
def test_signed_swarm_takes_only_genuine_peers(mission_file: Path, tmp_path: Path) -> None:
    """Signed by default: a fake peer with a mission sysid (unsigned, or signed with another key)
    never reaches the peer table; a genuine peer does. Unsigned only with --unsigned, warned."""
    key = os.urandom(32)
    key_file = tmp_path / "swarm.key"
    key_file.write_bytes(key)
    key_file.chmod(0o600)
    ap = FakeAutopilot(34071).start()
    swarm = SwarmSink(34072)
    proc = _companion(mission_file, 34071, 34072, "--signing-key", str(key_file))
    with _cleanup(proc, ap, swarm):
        _engaged(ap, 15)
        relays = [m for m in swarm.read(0.5) if m.get_type() == "GLOBAL_POSITION_INT"]
        assert relays and all(m.get_msgbuf()[2] & 0x01 for m in relays)  # what it sends is signed

        def peer(sysid: int, with_key: bytes | None) -> mavlink.MAVLink:
            mav = mavlink.MAVLink(None, sysid, 1)
            if with_key is not None:
                mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = with_key, True, 1
                mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
            return mav

        fakes = [peer(2, None), peer(3, os.urandom(32))]
        genuine = peer(3, key)
        for k in range(10):
            ahead = encode_global_position(FRAME, 1000 + k, (5.0, 0.0), 20.0, (0.0, 0.0))
            for mav in fakes:  # 5 m ahead of the vehicle: they would push it away
                swarm.send_raw(ahead.pack(mav))
            near = encode_global_position(FRAME, 1000 + k, (50.0, 30.0), 20.0, (0.0, 0.0))
            swarm.send_raw(near.pack(genuine))
            time.sleep(0.05)
        time.sleep(0.3)
        code, err = _stop(proc)
        assert code == 0, err[-2000:]
        final = [ln for ln in err.splitlines() if "final: " in ln][-1]
        assert "swarm_unsigned_rejected=10" in final and "swarm_bad_signature=10" in final, final
        assert " accepted=10" in final, final
        assert "UNSIGNED" not in err
    ap = FakeAutopilot(34073).start()
    proc = _companion(mission_file, 34073, 34074)
    with _cleanup(proc, ap):
        ap.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191, 30, "companion HB")
        code, err = _stop(proc)
        assert code == 0 and "is UNSIGNED (--unsigned)" in err, err[-2000:]


PHASE_ENGAGE = 2  # fcs_companion.mavlink.daemon.Phase, the companion HEARTBEAT's custom_mode


@pytest.mark.timeout(90)
@pytest.mark.parametrize(("personality", "engaged", "autopilot", "airborne"), [
    # PX4 SITL, the companion on the offboard API port: the vehicle on the ground, the operator arms
    # and takes off, the companion requests OFFBOARD at the formation altitude
    ("px4", "OFFBOARD", "udpin", False),
    # ArduPilot SITL, the companion on serial0 over TCP: the vehicle already flying in LOITER (a
    # restart in flight), the companion waits until the operator switches to GUIDED
    ("ardupilot", "GUIDED", "tcp", True),
])
def test_flies_the_emulated_vehicle(mission_file: Path, personality: str, engaged: str,
                                    autopilot: str, airborne: bool) -> None:
    """The companion against the harness's emulated PX4 or ArduPilot (sitl_harness.emulator), on the
    wall clock, over each autopilot's own SITL link; the test is the operator's ground station."""
    vehicle = pytest.importorskip("sitl_harness.emulator")
    ports = {"base_port": 34051, "gcs_port": None} if autopilot == "udpin" else {
        "base_port": None, "gcs_port": None, "serial0_port": 34051}
    config = vehicle.VehicleConfig(vmax_mps=8.0, amax_mps2=5.0, takeoff_alt_m=20.0)
    host = vehicle.VehicleHost.create(
        1, personality, frame=FRAME, config=config,
        spawns=[vehicle.SpawnState(airborne=airborne, alt_m=20.0 if airborne else 0.0)], **ports)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind((LOOPBACK, 0))
    gcs_mav = mavlink.MAVLink(None, 255, 190)

    def command(cmd: int, *params: float) -> None:
        msg = mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *params, *[math.nan] * (7 - len(params)))
        gcs.sendto(msg.pack(gcs_mav), host.endpoints[0].bound)

    def wait(done: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            assert time.monotonic() < deadline, f"timed out waiting for {what}: {host.states()[0]}"
            time.sleep(0.1)

    stop = threading.Event()
    thread = threading.Thread(target=host.run, args=(stop,), daemon=True)
    swarm = SwarmSink(34052)
    proc = _companion(mission_file, 34051, 34052, autopilot=autopilot)
    thread.start()
    try:
        veh = host.vehicles[0]
        wait(lambda: veh.companion_phase == PHASE_ENGAGE, 30, "the companion in ENGAGE")
        if airborne:
            time.sleep(3.0)
            assert host.states()[0].mode == "LOITER"  # the companion did not take it
            command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4)  # the operator: GUIDED
        else:
            command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0)
            command(mavlink.MAV_CMD_NAV_TAKEOFF)  # to MIS_TAKEOFF_ALT, 20 m
        wait(lambda: host.states()[0].mode == engaged and host.states()[0].pos_ne_m[0] > 10.0, 40,
             f"{engaged} and 10 m north")
        state = host.states()[0]
        assert abs(state.alt_m - 20.0) < 2.0, state
        code, err = _stop(proc)
        assert code == 0, err[-2000:]
        assert ("not requesting GUIDED; waiting for the operator" in err) == airborne, err[-3000:]
    finally:
        stop.set()
        thread.join(timeout=5)
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        host.close()
        swarm.close()
        gcs.close()


@pytest.mark.timeout(90)
def test_the_largest_path_a_mission_may_hold_navigates_and_stops_on_sigterm(tmp_path: Path) -> None:
    """A path at the trigger-point limit (5000 points): the first navigation tick ends well within
    the heartbeat timeout (no failsafe), the next ones follow at the control rate, and SIGTERM
    stops the companion."""
    mission = tmp_path / "largest.yaml"
    mission.write_text(MISSION.replace("points_ne_m: [[0, 0], [600, 0]]",
                                       "points_ne_m: [[0, 0], [4999, 0]], trigger_spacing_m: 1"))
    ap = FakeAutopilot(34061).start()
    swarm = SwarmSink(34062)
    proc = _companion(mission, 34061, 34062)
    with _cleanup(proc, ap, swarm):
        _engaged(ap, timeout=30)
        t0 = time.monotonic()
        time.sleep(2.0)
        assert len(ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=t0)) >= 10  # ticks go on
        t = time.monotonic()
        code, err = _stop(proc)
        assert code == 0 and "Traceback" not in err and "stopped (SIGTERM)" in err, err[-3000:]
        assert time.monotonic() - t < 5
        assert "LOST" not in err and "trigger 50/5000" in err, err[-3000:]


def _mode_requests(ap: FakeAutopilot, since: float = 0.0) -> list[Received]:
    return [r for r in ap.of_type("COMMAND_LONG", since=since) if r.msg.command == 176]  # DO_SET_MODE


@pytest.mark.timeout(60)
def test_started_in_flight_waits_for_the_operator_then_navigates(mission_file: Path) -> None:
    """The companion comes up with the vehicle armed, in the air (EXTENDED_SYS_STATE IN_AIR) and in
    LOITER: for seconds no mode request, only hold setpoints and a STATUSTEXT that says it waits; the
    operator's switch to GUIDED starts the navigation."""
    ap = FakeAutopilot(34091, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode=APM_LOITER,
                       airborne=True).start()
    swarm = SwarmSink(34092)
    proc = _companion(mission_file, 34091, 34092)
    with _cleanup(proc, ap, swarm):
        waiting = ap.wait_for(lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("FCS ENGAGE"), 20,
                              "ENGAGE")
        assert waiting.msg.text == "FCS ENGAGE: in air at start, waiting for GUIDED"
        time.sleep(4.0)
        assert _mode_requests(ap) == []
        held = ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=waiting.t)
        assert len(held) >= 30 and all(abs(r.msg.afx) < 1e-3 for r in held)  # streaming, holding
        t_switch = time.monotonic()
        ap.custom_mode = APM_GUIDED  # the operator switches
        _engaged(ap, 5)
        time.sleep(1.0)
        nav = ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=t_switch + 0.5)
        assert nav and nav[-1].msg.afx > 0.5  # pulled north along the guide path
        assert _mode_requests(ap) == []
        code, err = _stop(proc)
        assert code == 0, err[-2000:]
        assert "not requesting GUIDED; waiting for the operator to select it" in err, err[-3000:]


@pytest.mark.timeout(60)
def test_started_in_flight_reengages_when_the_mission_allows_it(mission_file: Path) -> None:
    """With companion.reengage_after_restart the companion takes the vehicle back by itself; here a
    PX4 in AUTO.LOITER that sends no EXTENDED_SYS_STATE (judged by armed and altitude)."""
    mission_file.write_text(MISSION + "companion: {reengage_after_restart: true}\n")
    ap = FakeAutopilot(34093, custom_mode=PX4_AUTO_LOITER, airborne=True, landed_state=False).start()
    swarm = SwarmSink(34094)
    proc = _companion(mission_file, 34093, 34094)
    with _cleanup(proc, ap, swarm):
        req = ap.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 176, 20, "DO_SET_MODE")
        assert (req.msg.param1, req.msg.param2) == (1, 6)
        _engaged(ap, 5)
        assert "FCS ENGAGE: in air at start, requesting OFFBOARD" in ap.statustexts()
        code, err = _stop(proc)
        assert code == 0, err[-2000:]


def _notifications(sock: socket.socket, until: float) -> list[tuple[float, str]]:
    out: list[tuple[float, str]] = []
    while time.monotonic() < until:
        try:
            out.append((time.monotonic(), sock.recv(4096).decode()))
        except TimeoutError:
            continue
    return out


@pytest.mark.timeout(90)
def test_systemd_notify_ready_watchdog_and_a_stalled_loop(mission_file: Path) -> None:
    """Under NOTIFY_SOCKET and WATCHDOG_USEC (1 s) the companion sends READY=1, STATUS= with each phase
    and WATCHDOG=1 every 0.5 s. Stopped for 1.2 s (SIGSTOP: the loop stalls twelve periods), it pings
    nothing, then holds (STATUSTEXT, hold setpoints) until its ticks are on time for 2 s, and
    navigates again; SIGTERM sends STOPPING=1."""
    ap = FakeAutopilot(34095).start()
    swarm = SwarmSink(34096)
    with tempfile.TemporaryDirectory(dir="/tmp") as d:
        path = str(Path(d) / "notify")
        systemd = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        systemd.bind(path)
        systemd.settimeout(0.05)
        proc = _companion(mission_file, 34095, 34096, env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"})
        with _cleanup(proc, ap, swarm, systemd):
            _engaged(ap, 20)
            early = [text for _, text in _notifications(systemd, time.monotonic() + 0.3)]  # queued ones
            assert early[0] == "READY=1\nSTATUS=WAIT_AUTOPILOT", early
            assert [t for t in early if t.startswith("STATUS=")] == [
                "STATUS=PRESTREAM", "STATUS=ENGAGE", "STATUS=NAVIGATE"], early
            got = _notifications(systemd, time.monotonic() + 3.0)
            assert all(text == "WATCHDOG=1" for _, text in got), got
            pings = [t for t, _ in got]
            assert 5 <= len(pings) <= 7, pings
            assert max(b - a for a, b in itertools.pairwise(pings)) < 0.8
            proc.send_signal(signal.SIGSTOP)
            time.sleep(1.2)
            proc.send_signal(signal.SIGCONT)
            after = _notifications(systemd, time.monotonic() + 4.0)
            hold = ap.wait_for(lambda m: m.get_type() == "STATUSTEXT"
                               and m.text.startswith("FCS tick overrun 1."), 1, "tick overrun STATUSTEXT")
            back = ap.wait_for(lambda m: m.get_type() == "STATUSTEXT" and "on time again" in m.text, 5,
                               "ticks on time again")
            assert 1.9 <= back.t - hold.t <= 3.0, back.t - hold.t  # 20 periods on time
            held = ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=hold.t + 0.05)
            held = [r for r in held if r.t < back.t]
            assert len(held) >= 15 and all(abs(r.msg.afx) < 1e-3 for r in held)
            time.sleep(0.5)
            nav = ap.of_type("SET_POSITION_TARGET_LOCAL_NED", since=back.t + 0.2)
            assert nav and nav[-1].msg.afx > 0.5
            statuses = [text for _, text in after if text.startswith("STATUS=")]
            assert statuses == ["STATUS=NAVIGATE (tick overrun: holding)", "STATUS=NAVIGATE"], after
            assert len([t for t, text in after if text == "WATCHDOG=1"]) >= 6  # pinging again
            proc.send_signal(signal.SIGTERM)
            end = _notifications(systemd, time.monotonic() + 3.0)
            assert any(text.startswith("STOPPING=1") for _, text in end), end
            code, err = _stop(proc)
            assert code == 0 and "tick_overruns=1" in err, err[-3000:]
