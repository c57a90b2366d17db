"""A companion killed in flight (SIGKILL): its hovering vehicle stays an obstacle to the others.

A formation of three flies north, one vehicle south in the lane it would meet them in (emulated
PX4 vehicles, one real companion process each, the swarm radio emulator, lock-step). The lone
vehicle's companion is killed 2 s in: its vehicle flies on its last setpoint until the
setpoint-loss failsafe brakes it to a hover in the formation's way. With the obstacle off
(``silent_peer_hold_s: 0``) the others forget it a second after its last report and one of them
flies into it (0.27 m); with it they keep at least Re:

- relay only: the other companions hold the last relayed state as a silent obstacle;
- the autopilot's own GLOBAL_POSITION_INT forwarded onto the swarm link, mavlink-router style (a
  router in this process owns the vehicle's radio port and the companion talks through it; the
  autopilot signs with the swarm key on its own link id): the vehicle stays a live peer, and before
  the kill its reports arrive twice and are taken once.

The lock-step barrier here waits for the living companions only.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import socket
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from fcs_companion.mavlink.link import load_signing_key, mavlink
from fcs_companion.mavlink.signing import signing_timestamp
from fcs_companion.mission import Mission, resolve
from sitl_harness.swarm.companions import Companions, write_companion_mission
from sitl_harness.swarm.run import SwarmOptions, SwarmRun

pytestmark = [pytest.mark.integration]

FLIGHT_S = 12.5
KILL_AT_S = 2.0
LANE_E_M = -6.5  # B's lane: where it comes to a hover, A's (blind) flight passes within 0.2 m
LOOPBACK = "127.0.0.1"
GPI = 33


def _encounter(hold_s: float, lane_e_m: float = LANE_E_M) -> Mission:
    return Mission.model_validate({
        "name": "encounter",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "guide_paths": [{"name": "north", "points_ne_m": [[0, 0], [600, 0]]},
                        {"name": "south", "points_ne_m": [[100, lane_e_m], [-400, lane_e_m]]}],
        "formations": [
            {"name": "A", "altitude_m": 30, "guide_path": "north", "vehicles": {"count": 3},
             "spawn": {"radius_m": 10}},
            {"name": "B", "altitude_m": 30, "guide_path": "south", "vehicles": {"count": 1},
             "spawn": {"center_ne_m": [100, lane_e_m], "radius_m": 0.5}}],
        "companion": {"silent_peer_hold_s": hold_s},
        "sim": {"duration_s": FLIGHT_S, "warmup_s": 5, "seed": 1},
    })


class _Router:
    """mavlink-router on the victim's companion computer: it owns the vehicle's radio port, passes
    the companion's swarm traffic both ways and forwards the autopilot's GLOBAL_POSITION_INT,
    signed by the autopilot with the swarm key on link id 2."""

    def __init__(self, radio_port: int, sysid: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.setblocking(False)
        self.port = int(self.sock.getsockname()[1])
        self.radio = (LOOPBACK, radio_port)
        self.companion: tuple[str, int] | None = None
        self.sysid = sysid
        self.signer: mavlink.MAVLink | None = None
        self.parser = mavlink.MAVLink(None)
        self.forwarded = 0

    def sign_with(self, key: bytes) -> None:
        mav = mavlink.MAVLink(None, self.sysid, 1)
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.link_id, mav.signing.timestamp = 2, signing_timestamp(time.time())
        self.signer = mav

    def pump(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # the dead companion's port: ICMP errors surface here
                continue
            if addr != self.radio:
                self.companion = addr
            target = self.companion if addr == self.radio else self.radio
            if target is not None:
                self._send(data, target)

    def _send(self, data: bytes, to: tuple[str, int]) -> None:
        with contextlib.suppress(OSError):  # the companion is dead: its port refuses
            self.sock.sendto(data, to)

    def autopilot_packet(self, packet: bytes) -> None:
        """One packet the autopilot sent; its positions go onto the swarm link."""
        if self.signer is None or len(packet) < 10 or packet[0] != 0xFD or \
                int.from_bytes(packet[7:10], "little") != GPI:
            return
        for msg in self.parser.parse_buffer(packet) or []:
            self._send(bytes(msg.pack(self.signer)), self.radio)
            self.forwarded += 1


def _routed_companions(router: _Router, victim: int) -> type[Companions]:
    class Routed(Companions):
        def start(self, mission_file: Path, seed: int, autopilot_base_port: int,
                  swarm_ports: Sequence[int]) -> None:
            ports = list(swarm_ports)
            ports[victim] = router.port
            super().start(mission_file, seed, autopilot_base_port, ports)
            router.sign_with(load_signing_key(self._out / "swarm.key"))
    return Routed


def _companion_pid(out: Path, sysid: int) -> int:
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"fcs_companion.mavlink.cli" in cmd and str(out).encode() in b" ".join(cmd) \
                and cmd[cmd.index(b"--sysid") + 1] == str(sysid).encode():
            return int(proc.name)
    raise AssertionError(f"no companion process for sysid {sysid}")


def _wait(run: SwarmRun, done: Callable[[], bool], timeout_s: float, router: _Router | None) -> None:
    """Serve datagrams until ``done`` (a lock-step barrier that does not wait for the dead)."""
    end = time.monotonic() + timeout_s
    while True:
        run.host.pump()
        run.net.pump()
        if router is not None:
            router.pump()
        run.net.deliver_due()
        if done() or time.monotonic() > end:
            return
        run._sel.select(timeout=0.01)


def _fly(run: SwarmRun, victim: int, router: _Router | None) -> tuple[float, float]:
    """Fly with the victim's companion killed at KILL_AT_S; the closest any other vehicle came to the
    victim's vehicle from then on [m], and the wall time of the kill [s since 1970]."""
    run.start_up()
    alive = set(range(len(run.vehicles)))
    closest = np.inf
    killed_s = np.inf
    pid = _companion_pid(run.out, int(run.sysid[victim]))
    for tick in range(1, round(FLIGHT_S / run.dt) + 1):
        run._advance(move=True)
        if tick * run.dt >= KILL_AT_S and victim in alive:
            os.kill(pid, signal.SIGKILL)
            killed_s = time.time()
            alive.discard(victim)
        pos = np.array([s.pos_ne_m for s in run.host.states()])
        if victim not in alive:
            gap = np.hypot(*(np.delete(pos, victim, axis=0) - pos[victim]).T)
            closest = min(closest, float(gap.min()))
        _barrier(run, alive, router)
    return closest, killed_s


def _barrier(run: SwarmRun, alive: set[int], router: _Router | None) -> None:
    """The lock-step tick's relays, SYSTEM_TIME and setpoints, of the living companions only."""
    relays = run._wait.relays
    _wait(run, lambda: relays >= alive, 5.0, router)
    stamp = run._send_system_time()
    _wait(run, lambda: all(run.host.vehicles[k].last_setpoint_boot_ms == stamp for k in alive), 5.0, router)


def _stop_living(out: Path, sysids: list[int], timeout_s: float = 30.0) -> None:
    """SIGTERM the living companions and wait for them to write their final counters line (the
    harness's own stop turns to SIGKILL after 5 s, which a loaded machine may need)."""
    pids = [_companion_pid(out, s) for s in sysids]
    for pid in pids:
        os.kill(pid, signal.SIGTERM)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and any(_running(pid) for pid in pids):
        time.sleep(0.05)


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _counters(out: Path, sysid: int) -> dict[str, int]:
    """The last counters line of a companion's JSON log."""
    lines = (out / "logs" / f"companion_{sysid:03d}.log").read_text().splitlines()
    last = [json.loads(line)["msg"] for line in lines if line.startswith("{") and "final:" in line][-1]
    return {k: int(v) for k, v in (item.split("=") for item in last.replace(",", " ").split() if "=" in item)}


def _run(tmp_path: Path, mission: Mission, forward: bool) -> tuple[float, float, Path, int, list[int]]:
    """Fly ``mission`` with a kill; (closest pass [m], wall time of the kill, output folder, the
    victim's sysid, the other vehicles' sysids)."""
    resolved = resolve(mission)
    victim = next(k for k, v in enumerate(sorted(resolved.vehicles, key=lambda v: v.sysid))
                  if v.formation == 1)
    out = tmp_path / ("forwarded" if forward else "relay")
    run = SwarmRun(resolved, write_companion_mission(mission, out), SwarmOptions(personality="px4"), out)
    router = None
    try:
        if forward:
            router = _Router(run.net.ports[victim], int(run.sysid[victim]))
            run._sel.register(router.sock, selectors.EVENT_READ)
            run.companions = _routed_companions(router, victim)(out, [int(s) for s in run.sysid])
            tlog = run.host._tap
            assert tlog is not None

            def tap(index: int, outgoing: bool, data: bytes) -> None:
                tlog(index, outgoing, data)
                if outgoing and index == victim:
                    router.autopilot_packet(data)
            run.host._tap = tap
        closest, killed_s = _fly(run, victim, router)
        _stop_living(run.out, [int(s) for k, s in enumerate(run.sysid) if k != victim])
    finally:
        run.close()
        if router is not None:
            router.sock.close()
    if router is not None:
        assert router.forwarded > 100
    others = [int(s) for k, s in enumerate(run.sysid) if k != victim]
    return closest, killed_s, out, int(run.sysid[victim]), others


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("hold_s", "forward"), [(0.0, False), (30.0, False), (30.0, True)],
                         ids=["obstacle-off", "relay-only", "autopilot-forwarded"])
def test_the_hovering_vehicle_of_a_killed_companion_is_kept_at_re(tmp_path: Path, hold_s: float,
                                                                   forward: bool) -> None:
    mission = _encounter(hold_s)
    re_m = resolve(mission).params.escape_radius_m
    closest, killed_s, out, victim, others = _run(tmp_path, mission, forward)
    if hold_s == 0.0:  # the scenario is a real test: blind, A flies into the hovering vehicle
        assert closest < re_m, f"closest pass {closest:.2f} m: the scenario no longer tests anything"
        return
    assert closest >= re_m, f"a neighbour passed the hovering vehicle at {closest:.2f} m"
    for sysid in others:
        c = _counters(out, sysid)
        # (a companion slow to start may have been silent for a while before: not counted)
        said = _said(out, sysid, victim, killed_s)
        assert c.get("swarm_bad_signature", 0) == 0 and c.get("swarm_old_timestamp", 0) == 0, c
        assert c.get("rejected_jump", 0) == 0 and c.get("rejected_time_ahead", 0) == 0, c
        if forward:  # the vehicle never fell silent; its reports came twice and were taken once
            assert said == [] and c.get("copies", 0) > 0, (said, c)
        else:  # silent from a second after the kill, held as an obstacle to the end
            assert said == ["silent"], said


def _said(out: Path, sysid: int, peer: int, since_s: float) -> list[str]:
    """What companion ``sysid`` logged from ``since_s`` (wall time) about ``peer`` falling silent or
    being dropped, in order."""
    lines = (out / "logs" / f"companion_{sysid:03d}.log").read_text().splitlines()
    records = [json.loads(line) for line in lines if line.startswith("{")]
    msgs = [r["msg"] for r in records if r["time"] >= since_s]
    words = [m.split() for m in msgs if m.startswith(f"peer {peer} ")]
    return [w[2] for w in words if w[2] in ("silent", "dropped")]
