"""``fcs-sitl bench-daemon``: one companion's CPU share and latency, printed as figures.

One real ``fcs-companion`` process runs on the wall clock against two fakes
over loopback UDP:

- the **fake autopilot** (this process): PX4 HEARTBEAT at 1 Hz (switching its
  ``custom_mode`` to OFFBOARD when the companion asks with DO_SET_MODE, and
  acknowledging every COMMAND_LONG) and the own GLOBAL_POSITION_INT at
  10 Hz, flying straight north along the guide path at a constant speed
  (open loop: the setpoints are received and timed, not flown);
- the **fake swarm** (a child process, so its sending does not share this
  process's interpreter with the timing): P peers' GLOBAL_POSITION_INT at
  10 Hz each, spread evenly over the period, on a sunflower pattern within
  100 m of the vehicle that moves with it (plus a small circular wobble, so
  the plausibility filter sees real motion), and each peer's ``FCS_FORM`` at
  1 Hz. With ``--junk HZ`` it also sends that many junk datagrams a second
  (random bytes, broken and truncated frames, 2 B to 1 KB) between them.
  With ``--signed`` the peers sign their frames with a key made for the run
  and the companion demands signing, as it does in flight (the junk is never
  signed); without it both run unsigned, the companion's fast path.

Figures over the measurement window (after NAVIGATE and a warm-up):

- **CPU** - the companion's run time from ``/proc/PID/task/*/schedstat`` over the
  window's wall time [% of one core];
- **setpoint rate** - SET_POSITION_TARGET_LOCAL_NED per second;
- **memory** - the companion's resident memory at the window's start and end;
- **arrival -> setpoint** - from sending an own GLOBAL_POSITION_INT to
  receiving the next setpoint (a fresh own position triggers the daemon's
  tick at once), in three parts: as this process sees it; to the setpoint's
  kernel receive timestamp (``SO_TIMESTAMPNS``), which leaves out this
  process's own wake-up delay; and the daemon's own figure from its final
  log line, from the wake-up that read the position to the setpoint sent
  (over its whole run), which leaves out its wake-up delay too. The gap
  between the last two is the operating system waking the daemon, the
  machine's floor that ``--calibrate`` measures with an idle ``select()``;
- **tick lateness** (wall clock) - how late after its scheduled time each
  tick's setpoint left, read from its ``time_boot_ms`` stamp (ticks are due at
  ``k x dt`` of the daemon's clock and the stamp is taken after the FCM ran),
  so it is the processing latency at 1 ms resolution;
- with ``--lockstep`` also the same cases with the daemon in lock-step,
  driven by a SYSTEM_TIME right after each own position: there the tick *is*
  triggered by the arrival, and arrival -> setpoint is the true processing
  latency (drain the swarm link, FCM row, encode, send, loopback);
- with ``--floor`` also the same cases with :mod:`sitl_harness.bench.io_floor` in
  the companion's place: the same links, codec and traffic with no peer table
  and no FCM, so this machine's charge for the traffic alone is measured in
  the same run as the companion.

MAVLink sysids stop at 250 in the mission format, so a case with P + 1 > 250
vehicles runs with ``closed_swarm: false`` and the peers above 250 join the
formation through their ``FCS_FORM``.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import itertools
import math
import os
import random
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml

from fcs_companion.cli_args import add_json, nonneg_float, positive_float, positive_int_list, report_stream
from fcs_companion.geodesy import LocalFrame, encode_gpi
from fcs_companion.mavlink.link import mavlink
from fcs_companion.mavlink.packets import COMPANION_COMPID, FORMATION_NAME, encode_global_position
from fcs_companion.mavlink.signing import load_signing_key, signing_timestamp
from fcs_companion.mission.model import Mission
from sitl_harness.swarm.companions import write_swarm_key

__all__ = ["bench_mission", "cpu_seconds", "percentile_ms", "register", "run_case", "run_cases"]

LOOPBACK = "127.0.0.1"
ORIGIN = (47.397742, 8.545594, 488.0)
ALTITUDE_M = 20.0
SPEED_MPS = 3.0
"""Ground speed of the vehicle and its peers, north [m/s]."""
SPREAD_M = 100.0
"""Peers lie within this distance of the vehicle [m]."""
WOBBLE_M = 2.0
WOBBLE_PERIOD_S = 20.0
PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16
_NAVIGATE = 3  # the companion's phase number in its HEARTBEAT custom_mode (docs/mavlink.md)
_MAX_SYSID = 250
_WRAP_MS = 3
_BASE_MODE = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def bench_mission(peers: int, rate_hz: float = 10.0, length_m: float = 3000.0) -> dict[str, Any]:
    """The mission of one case: one formation of the vehicle (sysid 1) and its peers, a straight path north.

    Sysids 1..P+1, at most 250 (the format's limit); above that the swarm is
    open and the remaining peers announce their formation with FCS_FORM.
    """
    n = min(peers + 1, _MAX_SYSID)
    doc: dict[str, Any] = {
        "version": 1,
        "name": f"bench-daemon-{peers}",
        "description": "fcs-sitl bench-daemon: one companion and its fake swarm",
        "origin": {"lat_deg": ORIGIN[0], "lon_deg": ORIGIN[1], "alt_m": ORIGIN[2]},
        "rate_hz": rate_hz,
        "closed_swarm": peers + 1 <= _MAX_SYSID,
        "guide_paths": [{"name": "north", "points_ne_m": [[0.0, 0.0], [length_m, 0.0]],
                         "trigger_spacing_m": 10.0}],
        "formations": [{"name": "alpha", "altitude_m": ALTITUDE_M, "guide_path": "north",
                        "end_action": "hold",
                        "vehicles": {"count": n, "vmax_mps": 8.0, "amax_mps2": 5.0},
                        "spawn": {"center_ne_m": [0.0, 0.0], "radius_m": SPREAD_M}}],
        "sim": {"duration_s": 3600.0, "warmup_s": 0.0, "seed": 1},
        # The fake autopilot is a vehicle already flying at the formation altitude, which a
        # companion takes only when the mission allows it to engage a vehicle in the air.
        "companion": {"reengage_after_restart": True},
    }
    Mission.model_validate(doc)  # a bad mission here is a bug in this module: fail loudly
    return doc


def own_position(t_s: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """The vehicle's (pos_ne_m, vel_ne_mps) ``t_s`` seconds after the case started."""
    return (SPEED_MPS * t_s, 0.0), (SPEED_MPS, 0.0)


def peer_offsets(peers: int) -> np.ndarray:
    """(P, 2) offsets from the vehicle [m]: a sunflower disc from 10 m to ``SPREAD_M``."""
    i = np.arange(peers, dtype=np.float64)
    r = 10.0 + (SPREAD_M - 10.0) * np.sqrt((i + 0.5) / max(peers, 1))
    theta = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)


def cpu_seconds(pid: int) -> float:
    """CPU time of a process so far [s], all its threads.

    The scheduler's nanosecond run times (``/proc/PID/task/*/schedstat``) come first, since
    a quiet process uses less than a jiffy (10 ms) in a short window and utime + stime
    would read zero; ``/proc/PID/stat`` is the fallback where schedstat is missing.
    """
    try:
        return sum(int(p.read_text().split()[0]) for p in Path(f"/proc/{pid}/task").glob("*/schedstat")) / 1e9
    except (OSError, ValueError, IndexError):
        text = Path(f"/proc/{pid}/stat").read_text()
        fields = text[text.rfind(")") + 2:].split()  # the command name may contain spaces
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    """Resident memory of a process [MB], from ``/proc/PID/statm``."""
    return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def machine_cpu() -> tuple[float, float, float]:
    """(busy, steal, total) jiffies of all CPUs so far, from ``/proc/stat``."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    steal = v[7] if len(v) > 7 else 0
    total = sum(v[:8])
    return float(total - idle - steal), float(steal), float(total)


def wake_overshoot(duration_s: float, sleep_s: float = 0.01) -> dict[str, float]:
    """How late an idle ``select()`` timeout wakes this process [ms]: the platform's own latency floor."""
    over: list[float] = []
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        t = time.monotonic()
        select.select([], [], [], sleep_s)
        over.append(time.monotonic() - t - sleep_s)
    return delay_summary(over)


def delay_summary(delays_s: list[float]) -> dict[str, float]:
    """Count, p50, p99 and max [ms] of delays, and the share above 5 ms [%] (NaN without any)."""
    if not delays_s:
        return {"samples": 0, **dict.fromkeys(("p50_ms", "p99_ms", "max_ms", "over_5ms_pct"), math.nan)}
    return {"samples": len(delays_s), "p50_ms": percentile_ms(delays_s, 50),
            "p99_ms": percentile_ms(delays_s, 99), "max_ms": max(delays_s) * 1000.0,
            "over_5ms_pct": 100.0 * sum(d > 0.005 for d in delays_s) / len(delays_s)}


def _echo_main() -> int:
    """Echo every datagram back to its sender until an empty one arrives; prints the bound port first."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((LOOPBACK, 0))
    print(sock.getsockname()[1], flush=True)
    while True:
        data, addr = sock.recvfrom(64)
        if not data:
            return 0
        sock.sendto(data, addr)


def echo_round_trip(duration_s: float, period_s: float = 0.1) -> dict[str, float]:
    """Round trip of one datagram to a process that only echoes it, every ``period_s`` [ms].

    The floor under arrival -> setpoint: the same two wake-ups (the receiver's
    and this process's) with no work in between.
    """
    child = subprocess.Popen([sys.executable, "-m", "sitl_harness.bench.daemon", "--echo-child"],
                             stdout=subprocess.PIPE, text=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        port = _read_port(child, 20.0)
        sock.bind((LOOPBACK, 0))
        sock.settimeout(1.0)
        rtt: list[float] = []
        end = time.monotonic() + duration_s
        next_s = time.monotonic()
        while time.monotonic() < end:
            time.sleep(max(0.0, next_s - time.monotonic()))
            t = time.monotonic()
            sock.sendto(b"x", (LOOPBACK, port))
            with contextlib.suppress(TimeoutError):
                sock.recv(64)
                rtt.append(time.monotonic() - t)
            next_s += period_s
        sock.sendto(b"", (LOOPBACK, port))
        with contextlib.suppress(subprocess.TimeoutExpired):  # it ends on the empty datagram
            child.wait(timeout=2.0)
    finally:
        sock.close()
        _stop(child)
    return delay_summary(rtt)


def tick_lateness(stamps_ms: list[int], dt_ms: int) -> tuple[list[float], int]:
    """Each setpoint's delay after its scheduled tick [s] from its ``time_boot_ms``, and the grid resets.

    Give every setpoint since the stream started. The daemon schedules ticks at
    ``k x dt`` of its clock; a tick that starts more than a period late
    restarts the grid from its own start (no burst), seen here as a gap of
    more than 1.5 periods between stamps. The first grid's phase is 0; a later
    grid's phase is the one that makes its median lateness smallest, plus the
    first grid's least lateness (the tick's minimum work), so its figures are
    estimates; a stamp up to 3 ms before a grid's phase counts as on time.
    """
    if not stamps_ms:
        return [], 0
    segments: list[list[int]] = [[stamps_ms[0]]]
    for a, b in itertools.pairwise(stamps_ms):
        if b - a > 1.5 * dt_ms:
            segments.append([])
        segments[-1].append(b)

    def median_late(seg: list[int], phase: int) -> float:
        return float(np.median([(tb - phase) % dt_ms for tb in seg]))

    first_ok = median_late(segments[0], 0) < dt_ms / 4  # the stream began on the daemon's first grid
    floor_ms = min(tb % dt_ms for tb in segments[0]) if first_ok else 0
    out: list[float] = []
    for n, seg in enumerate(segments):
        if n == 0 and first_ok:
            phase, extra = 0, 0
        else:
            phase = min({tb % dt_ms for tb in seg}, key=lambda p, seg=seg: median_late(seg, p))  # type: ignore[misc]
            extra = floor_ms
        # a stamp just below the phase is an on-time tick (rounding, phase estimate), not one a period late
        out.extend(max(0, (tb - phase + _WRAP_MS) % dt_ms - _WRAP_MS + extra) / 1000.0 for tb in seg)
    return out, len(segments) - 1


def percentile_ms(values_s: list[float], q: float) -> float:
    """The q-th percentile of durations in seconds, in ms (NaN if there are none)."""
    return float(np.percentile(np.asarray(values_s), q) * 1000.0) if values_s else math.nan


# --------------------------------------------------------------------------- in-process costs


def inprocess_costs(peers: int, ticks: int = 100, rate_hz: float = 10.0,
                    sleep_s: float = 0.0) -> dict[str, float]:
    """The daemon's own work per peer message and per control tick, timed in this process.

    The real :class:`~fcs_companion.mavlink.daemon.Daemon` on in-memory links
    and a manual clock: per tick period the P peer positions (+ FCS_FORM for a
    tenth of them) and the own position are written, ``service()`` is timed
    once with the peers (parse + peer table) and once after the own position,
    which triggers the tick (own decode, relay, FCM row, encode, send). No OS
    scheduling is in these figures. With ``sleep_s = 0`` the caches are warm;
    with a sleep before each ``service()``, as the real daemon sleeps between
    wake-ups, they are as cold as the machine leaves them (on a virtual machine
    the same work can cost several times more).
    """
    from fcs_companion.mavlink.daemon import Daemon, DaemonConfig, ManualClock, Phase
    from fcs_companion.mavlink.link import Channel, memory_pair
    from fcs_companion.mavlink.packets import AUTOPILOT_COMPID
    from fcs_companion.mission import resolve

    resolved = resolve(Mission.model_validate(bench_mission(peers, rate_hz)))
    dt = 1.0 / rate_hz
    ap_d, ap_f = memory_pair()
    sw_d, sw_f = memory_pair()
    clock = ManualClock(0.0)
    daemon = Daemon(resolved, DaemonConfig(sysid=1, prestream_s=0.05), Channel(ap_d, 1, COMPANION_COMPID),
                    Channel(sw_d, 1, AUTOPILOT_COMPID), clock)
    frame = resolved.frame
    own_enc = mavlink.MAVLink(None, 1, 1)
    pos_enc = [mavlink.MAVLink(None, s, 1) for s in range(2, peers + 2)]
    form_enc = [mavlink.MAVLink(None, s, COMPANION_COMPID) for s in range(2, peers + 2)]
    offsets = peer_offsets(peers)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, _BASE_MODE,
                                           PX4_OFFBOARD, mavlink.MAV_STATE_ACTIVE, 3)
    drain_s: list[float] = []
    tick_s: list[float] = []
    try:
        daemon.start()
        for k in range(ticks + 20):
            t = (k + 1) * dt
            clock.set(t - 0.5 * dt)
            (n0, e0), vel = own_position(t)
            tb = 1000 + round(t * 1000.0)
            for i, (dn, de) in enumerate(offsets):
                gpi = encode_global_position(frame, tb, (n0 + dn, e0 + de), ALTITUDE_M, vel)
                sw_f.write(gpi.pack(pos_enc[i]))
                if i % 10 == k % 10:
                    sw_f.write(mavlink.MAVLink_named_value_int_message(
                        tb, FORMATION_NAME.encode("ascii"), 0).pack(form_enc[i]))
            if k % round(rate_hz) == 0:
                ap_f.write(hb.pack(own_enc))
            if sleep_s:
                time.sleep(sleep_s)
            c0 = time.thread_time()
            daemon.service()
            c1 = time.thread_time()
            # The own position arrives last and triggers the tick at once, as on the wall clock.
            ap_f.write(encode_global_position(frame, tb, (n0, e0), ALTITUDE_M, vel).pack(own_enc))
            clock.set(t)
            if sleep_s:
                time.sleep(sleep_s)
            c2 = time.thread_time()
            daemon.service()
            c3 = time.thread_time()
            ap_f.read()
            sw_f.read()
            if k >= 20 and daemon.phase == Phase.NAVIGATE:  # after start-up and a warm cache
                drain_s.append(c1 - c0)
                tick_s.append(c3 - c2)
    finally:
        for link in (ap_d, ap_f, sw_d, sw_f):
            link.close()
    per_msg = float(np.median(drain_s)) / (peers * 1.1) if drain_s else math.nan
    return {"peer_message_us": per_msg * 1e6, "tick_p50_ms": percentile_ms(tick_s, 50),
            "tick_p99_ms": percentile_ms(tick_s, 99),
            "tick_max_ms": max(tick_s) * 1000.0 if tick_s else math.nan,
            "predicted_cpu_pct": 100.0 * (rate_hz * peers * 1.1 * per_msg
                                          + rate_hz * float(np.median(tick_s) if tick_s else math.nan)),
            "ticks": float(len(tick_s))}


# --------------------------------------------------------------------------- the fake swarm (child process)


def junk_datagrams(count: int = 512, seed: int = 7) -> list[bytes]:
    """A pool of junk for the swarm link: random bytes, bytes behind a MAVLink start byte, and genuine
    position reports with a wrong checksum or cut short; 2 bytes to 1 KB."""
    rng = random.Random(seed)
    enc = mavlink.MAVLink(None, 77, 1)
    frame = LocalFrame(*ORIGIN)
    pool = []
    for i in range(count):
        kind = i % 4
        if kind == 0:
            pool.append(rng.randbytes(rng.randint(2, 1024)))
        elif kind == 1:
            pool.append(rng.choice((b"\xfd", b"\xfe")) + rng.randbytes(rng.randint(1, 280)))
        else:
            good = bytearray(encode_global_position(frame, i, (rng.uniform(-50, 50), 0.0), ALTITUDE_M,
                                                    (0.0, 0.0)).pack(enc))
            if kind == 2:
                good[-1] ^= 0xFF
                pool.append(bytes(good))
            else:
                pool.append(bytes(good[: rng.randint(1, len(good) - 1)]))
    return pool


def _sign_with(encoders: list[Any], key: bytes) -> None:
    """Sign every frame the encoders pack with ``key``, each encoder its own stream (as each peer
    would), timestamps from now."""
    stamp = signing_timestamp(time.time())
    for enc in encoders:
        enc.signing.secret_key = key
        enc.signing.link_id = 0
        enc.signing.timestamp = stamp
        enc.signing.sign_outgoing = True


def _swarm_main(peers: int, t0: float, until: float, rate_hz: float, junk_hz: float = 0.0,
                key_file: str | None = None) -> int:
    """Stream P peers (and ``junk_hz`` junk datagrams a second) to the companion until ``until``
    (monotonic); prints the bound port first. With ``key_file`` the peers' frames are signed (the
    junk never is: an attacker has no key)."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # the parent's stop: still say what was sent
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((LOOPBACK, 0))
    sock.setblocking(False)
    print(sock.getsockname()[1], flush=True)
    frame = LocalFrame(*ORIGIN)
    dt = 1.0 / rate_hz
    sysids = list(range(2, peers + 2))
    pos_enc = [mavlink.MAVLink(None, s, 1) for s in sysids]
    form_enc = [mavlink.MAVLink(None, s, COMPANION_COMPID) for s in sysids]
    if key_file is not None:
        _sign_with(pos_enc + form_enc, load_signing_key(key_file))
    offsets = peer_offsets(peers)
    phase = np.linspace(0.0, 2.0 * math.pi, peers, endpoint=False)
    omega = 2.0 * math.pi / WOBBLE_PERIOD_S
    companion: tuple[str, int] | None = None
    while companion is None and time.monotonic() < until:  # the companion speaks first (HEARTBEAT)
        r, _, _ = select.select([sock], [], [], 0.2)
        if r:
            with contextlib.suppress(OSError):
                _, companion = sock.recvfrom(65535)
    slot = 0
    t_slot = time.monotonic()
    junk = junk_datagrams() if junk_hz > 0 else []
    junk_sent = 0
    t_junk0 = t_slot

    def send_junk_due(to: tuple[str, int]) -> None:  # between the peers' reports, at the rate on average
        nonlocal junk_sent
        due = int((time.monotonic() - t_junk0) * junk_hz)
        while junk_sent < due:
            with contextlib.suppress(OSError):
                sock.sendto(junk[junk_sent % len(junk)], to)
            junk_sent += 1

    try:
        while companion is not None and time.monotonic() < until:
            t = t_slot - t0
            (n0, e0), _ = own_position(t)
            ang = omega * t + phase
            pos = np.stack([n0 + offsets[:, 0] + WOBBLE_M * np.cos(ang),
                            e0 + offsets[:, 1] + WOBBLE_M * np.sin(ang), np.full(peers, -ALTITUDE_M)], axis=1)
            vel = np.stack([SPEED_MPS - WOBBLE_M * omega * np.sin(ang), WOBBLE_M * omega * np.cos(ang),
                            np.zeros(peers)], axis=1)
            f = encode_gpi(frame, pos, vel)
            tb = 1000 + round(t * 1000.0)
            for i in range(peers):
                due = t_slot + i * dt / peers
                if junk:
                    send_junk_due(companion)
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                msgs = [mavlink.MAVLink_global_position_int_message(
                    tb, int(f.lat[i]), int(f.lon[i]), int(f.alt[i]), int(f.relative_alt[i]), int(f.vx[i]),
                    int(f.vy[i]), int(f.vz[i]), 65535).pack(pos_enc[i])]
                if i % 10 == slot % 10:
                    msgs.append(mavlink.MAVLink_named_value_int_message(
                        tb, FORMATION_NAME.encode("ascii"), 0).pack(form_enc[i]))
                for data in msgs:
                    with contextlib.suppress(OSError):
                        sock.sendto(data, companion)
            with contextlib.suppress(OSError):  # the companion's relays and heartbeats: read and drop
                for _ in range(10000):
                    sock.recv(65535)
            slot += 1
            t_slot += dt
            now = time.monotonic()
            if t_slot < now:  # fell behind a whole period: skip, do not burst
                t_slot = now
            while junk and time.monotonic() < t_slot:
                send_junk_due(companion)
                time.sleep(min(0.0005, max(0.0, t_slot - time.monotonic())))
            wait = t_slot - time.monotonic()
            if wait > 0:
                time.sleep(wait)
    finally:  # the junk actually sent, for the report (the child's stdout, after its port)
        print(f"sent {junk_sent} {time.monotonic() - t_junk0:.3f}", flush=True)
    sock.close()
    return 0


# --------------------------------------------------------------------------- one case


def _read_port(proc: subprocess.Popen[str], timeout_s: float) -> int:
    assert proc.stdout is not None
    r, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline() if r else ""
    if not line.strip().isdigit():
        raise RuntimeError(f"fake swarm did not start (exit {proc.poll()})")
    return int(line)


def _junk_sent(swarm_output: str) -> tuple[int, float]:
    """What the fake swarm says it sent as it stopped: (junk datagrams, over seconds); (0, 0.0) if it
    said nothing (killed)."""
    for line in swarm_output.splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == "sent":
            return int(words[1]), float(words[2])
    return 0, 0.0


def _stop(proc: subprocess.Popen[Any] | None, timeout_s: float = 5.0) -> str:
    """SIGTERM (then SIGKILL after ``timeout_s``); returns what was left on its piped stdout."""
    if proc is None:
        return ""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout_s)
    if proc.stdout is None:
        return ""
    rest = proc.stdout.read()
    proc.stdout.close()
    return rest if isinstance(rest, str) else rest.decode(errors="replace")


_STATS_RE = re.compile(r"(\w+)=(\d+)")
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; Python names it from 3.12 on only
_SCM_TIMESTAMPNS = _SO_TIMESTAMPNS
_TIMESPEC = struct.Struct("@qq")


def _kernel_rx(ancdata: list[tuple[int, int, bytes]], real_to_mono: float, fallback: float) -> float:
    """A datagram's kernel receive time on the monotonic clock (``fallback`` without a timestamp)."""
    for level, kind, raw in ancdata:
        if level == socket.SOL_SOCKET and kind == _SCM_TIMESTAMPNS and len(raw) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(raw)
            return sec + nsec * 1e-9 + real_to_mono
    return fallback


def _us_to_ms(us: int | None) -> float:
    return us / 1000.0 if us is not None else math.nan


def _final_counters(log_text: str) -> dict[str, int]:
    """The counters of the daemon's last ``final:`` (or else ``stats:``) log line."""
    lines = [ln for ln in log_text.splitlines() if " final: " in ln] or [
        ln for ln in log_text.splitlines() if " stats: " in ln]
    return {k: int(v) for k, v in _STATS_RE.findall(lines[-1])} if lines else {}


def run_case(peers: int, duration_s: float = 20.0, warmup_s: float = 3.0, lockstep: bool = False,
             rate_hz: float = 10.0, startup_timeout_s: float = 30.0, floor: bool = False,
             junk_hz: float = 0.0, signed: bool = False) -> dict[str, Any]:
    """Run one companion with ``peers`` peers and measure it over ``duration_s`` after NAVIGATE + warm-up.

    ``floor``: run :mod:`sitl_harness.bench.io_floor` (the same traffic, no FCM) instead of the companion.
    ``junk_hz``: junk datagrams a second on the swarm link besides the peers (:func:`junk_datagrams`).
    ``signed``: the peers sign their frames and the companion demands signing (its default); otherwise
    both run unsigned (``--unsigned``, the fast path).


    Raises:
        RuntimeError: the companion or the fake swarm did not start, or never reached NAVIGATE.
    """
    if peers < 1:
        raise ValueError("peers must be >= 1")
    dt = 1.0 / rate_hz
    t0 = time.monotonic()
    hard_end = t0 + startup_timeout_s + warmup_s + duration_s + 5.0
    frame = LocalFrame(*ORIGIN)
    own_enc = mavlink.MAVLink(None, 1, 1)
    parser = mavlink.MAVLink(None, 255, 0)
    parser.robust_parsing = True
    workdir = tempfile.TemporaryDirectory(prefix="bench-daemon-")
    mission_path = Path(workdir.name) / "mission.yaml"
    mission_path.write_text(yaml.safe_dump(bench_mission(peers, rate_hz), sort_keys=False))
    log_path = Path(workdir.name) / "companion.log"
    key_file = write_swarm_key(Path(workdir.name) / "swarm.key") if signed else None
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind((LOOPBACK, 0))
    ap.setblocking(False)
    # Kernel receive timestamps take this process's own wake-up delay out of the round trip.
    ap.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    real_to_mono = time.monotonic() - time.time()
    swarm: subprocess.Popen[str] | None = None
    daemon: subprocess.Popen[bytes] | None = None
    log_file: IO[bytes] | None = None
    sends: list[float] = []  # own GLOBAL_POSITION_INT send times (monotonic)
    setpoints: list[tuple[float, int, float]] = []  # (receive time, time_boot_ms, kernel receive time)
    try:
        swarm = subprocess.Popen([sys.executable, "-m", "sitl_harness.bench.daemon", "--swarm-child",
                                  "--peers", str(peers), "--t0", repr(t0), "--until", repr(hard_end),
                                  "--rate", repr(rate_hz), "--junk", repr(junk_hz),
                                  *(["--key-file", str(key_file)] if key_file else [])],
                                 stdout=subprocess.PIPE, text=True)
        swarm_port = _read_port(swarm, 20.0)
        log_file = log_path.open("wb")
        links = ["--sysid", "1", "--autopilot", f"udpout:{LOOPBACK}:{ap.getsockname()[1]}",
                 "--swarm", f"udpout:{LOOPBACK}:{swarm_port}"]
        if floor:
            cmd = [sys.executable, "-m", "sitl_harness.bench.io_floor", *links]
        else:
            signing = ["--signing-key", str(key_file)] if key_file else ["--unsigned"]
            cmd = [sys.executable, "-m", "fcs_companion.mavlink.cli", "--mission", str(mission_path), *links,
                   *signing, "--prestream", "0.5", *(["--lockstep"] if lockstep else [])]
        daemon = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log_file)
        companion: tuple[str, int] | None = None
        custom_mode = PX4_POSCTL
        phase = -1
        t_nav: float | None = None
        win_start = win_end = math.inf
        cpu0 = cpu1 = rss0 = rss1 = math.nan
        w0 = w1 = math.nan
        m0 = m1 = (math.nan, math.nan, math.nan)
        next_pos = time.monotonic()
        k = 0

        def send(msg: Any) -> None:
            if companion is not None:
                with contextlib.suppress(OSError):
                    ap.sendto(msg.pack(own_enc), companion)

        def heartbeat() -> None:
            send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                   _BASE_MODE, custom_mode, mavlink.MAV_STATE_ACTIVE, 3))

        while True:
            now = time.monotonic()
            if now >= hard_end or daemon.poll() is not None:
                raise RuntimeError(f"companion {'exited' if daemon.poll() is not None else 'timed out'} "
                                   f"in phase {phase}:\n" + log_path.read_text()[-2000:])
            if t_nav is None and now - t0 > startup_timeout_s:
                raise RuntimeError(f"companion never reached NAVIGATE (phase {phase}):\n"
                                   + log_path.read_text()[-2000:])
            if now >= win_start and math.isnan(cpu0):
                cpu0, w0, m0 = cpu_seconds(daemon.pid), time.monotonic(), machine_cpu()
                rss0 = rss_mb(daemon.pid)
            if now >= win_end:
                cpu1, w1, m1 = cpu_seconds(daemon.pid), time.monotonic(), machine_cpu()
                rss1 = rss_mb(daemon.pid)
                break
            r, _, _ = select.select([ap], [], [], max(0.0, min(next_pos, win_end) - now))
            if r:
                t_rx = time.monotonic()
                for _ in range(1000):
                    try:
                        data, anc, _, addr = ap.recvmsg(65535, 64)
                    except (BlockingIOError, InterruptedError):
                        break
                    companion = addr
                    t_kernel = _kernel_rx(anc, real_to_mono, t_rx)
                    for m in parser.parse_buffer(data) or []:
                        mtype = m.get_type()
                        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
                            setpoints.append((t_rx, int(m.time_boot_ms), t_kernel))
                        elif mtype == "HEARTBEAT" and m.get_srcComponent() == COMPANION_COMPID:
                            phase = int(m.custom_mode)
                            if phase == _NAVIGATE and t_nav is None:
                                t_nav = t_rx
                                win_start = t_nav + warmup_s
                                win_end = win_start + duration_s
                        elif mtype == "COMMAND_LONG":
                            if m.command == mavlink.MAV_CMD_DO_SET_MODE:
                                custom_mode = int(m.param2) << 16
                            send(mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_ACCEPTED))
                            if m.command == mavlink.MAV_CMD_DO_SET_MODE:
                                heartbeat()  # PX4 reports the new mode at once
            now = time.monotonic()
            if now >= next_pos and companion is not None:
                t = now - t0
                ms = 1000 + round(t * 1000.0)
                if k % round(rate_hz) == 0:
                    heartbeat()
                pos, vel = own_position(t)
                t_send = time.monotonic()
                send(encode_global_position(frame, ms, pos, ALTITUDE_M, vel))
                if lockstep:
                    send(mavlink.MAVLink_system_time_message(int(time.time() * 1e6), ms))
                sends.append(t_send)
                k += 1
                next_pos += dt
                if next_pos < now:
                    next_pos = now + dt
    finally:
        _stop(daemon)
        junk_sent, junk_s = _junk_sent(_stop(swarm))
        if log_file is not None:
            log_file.close()
        ap.close()
    log_text = log_path.read_text()
    workdir.cleanup()
    counters = _final_counters(log_text)
    rx = [t for t, _, _ in setpoints]
    win_sends = [s for s in sends if w0 <= s < w1]
    latency, latency_kernel = [], []
    for s in win_sends:
        j = bisect.bisect_right(rx, s)
        if j < len(rx) and rx[j] - s < 1.0:
            latency.append(rx[j] - s)
            latency_kernel.append(max(0.0, setpoints[j][2] - s))
    dt_ms = round(dt * 1000.0)
    lateness: list[float] = []
    resets = 0
    if not lockstep and not floor:
        all_late, _ = tick_lateness([tb for _, tb, _ in setpoints], dt_ms)
        lateness = [x for (t, _, _), x in zip(setpoints, all_late, strict=True) if w0 <= t < w1]
        resets = tick_lateness([tb for t, tb, _ in setpoints if w0 <= t < w1], dt_ms)[1]
    n_sp = sum(1 for t in rx if w0 <= t < w1)
    wall = w1 - w0
    rejected = sum(v for key, v in counters.items() if key.startswith("rejected_"))
    return {
        "mode": "floor" if floor else "lockstep" if lockstep else "wall",
        "peers": peers, "junk_hz": junk_hz, "junk_sent": junk_sent,
        "junk_sent_hz": junk_sent / junk_s if junk_s > 0 else 0.0, "signed": signed, "duration_s": wall,
        "rss_start_mb": rss0, "rss_end_mb": rss1, "swarm_bad_data": counters.get("swarm_bad_data", 0),
        "cpu_s": cpu1 - cpu0,
        "cpu_pct_one_core": 100.0 * (cpu1 - cpu0) / wall,
        "setpoints": n_sp, "setpoint_rate_hz": n_sp / wall, "own_positions_sent": len(win_sends),
        "latency_samples": len(latency),
        "latency_p50_ms": percentile_ms(latency, 50), "latency_p99_ms": percentile_ms(latency, 99),
        "latency_max_ms": max(latency) * 1000.0 if latency else math.nan,
        "latency_kernel_p50_ms": percentile_ms(latency_kernel, 50),
        "latency_kernel_p99_ms": percentile_ms(latency_kernel, 99),
        "latency_kernel_max_ms": max(latency_kernel) * 1000.0 if latency_kernel else math.nan,
        # the daemon's own figure, over its whole run: the wake-up that read the position -> setpoint sent
        "daemon_latency_p50_ms": _us_to_ms(counters.get("latency_p50_us")),
        "daemon_latency_p99_ms": _us_to_ms(counters.get("latency_p99_us")),
        "daemon_latency_max_ms": _us_to_ms(counters.get("latency_max_us")),
        # the same span in the daemon's CPU time: its processing latency without pre-emption
        "daemon_latency_cpu_p50_ms": _us_to_ms(counters.get("latency_cpu_p50_us")),
        "daemon_latency_cpu_p99_ms": _us_to_ms(counters.get("latency_cpu_p99_us")),
        "daemon_latency_cpu_max_ms": _us_to_ms(counters.get("latency_cpu_max_us")),
        "tick_lateness_p50_ms": percentile_ms(lateness, 50),
        "tick_lateness_p99_ms": percentile_ms(lateness, 99),
        "tick_lateness_max_ms": max(lateness) * 1000.0 if lateness else math.nan,
        "tick_grid_resets": resets,
        "peer_table": counters.get("peers"), "peers_accepted": counters.get("accepted"),
        "peers_rejected": rejected, "tick_errors": counters.get("tick_errors", 0),
        "escapes": counters.get("escapes", 0),
        # the whole machine over the window, all CPUs (the fakes, this process, anything else running)
        "machine_busy_pct": 100.0 * (m1[0] - m0[0]) / (m1[2] - m0[2]),
        "machine_steal_pct": 100.0 * (m1[1] - m0[1]) / (m1[2] - m0[2]),
    }


def run_cases(peer_counts: list[int], duration_s: float, warmup_s: float,
              lockstep: bool, inprocess: bool = True, floor: bool = False,
              junk_hz: float = 0.0, signed: bool = False) -> list[dict[str, Any]]:
    """Every case in turn (wall clock, then lock-step and the I/O floor if asked), one fresh process each."""
    rows = []
    modes = ["wall"] + (["lockstep"] if lockstep else []) + (["floor"] if floor else [])
    for mode in modes:
        for p in peer_counts:
            print(f"running {mode}, {p} peers: {warmup_s:g} s warm-up + {duration_s:g} s ...",
                  file=sys.stderr, flush=True)
            row = run_case(p, duration_s, warmup_s, lockstep=mode == "lockstep", floor=mode == "floor",
                           junk_hz=junk_hz, signed=signed and mode != "floor")
            if mode == "wall" and inprocess:
                row.update({f"inproc_{k}": v for k, v in inprocess_costs(p).items()})
                row.update({f"inproc_cold_{k}": v for k, v in inprocess_costs(p, sleep_s=0.05).items()})
            rows.append(row)
    return rows


def print_table(rows: list[dict[str, Any]], file: IO[str] = sys.stdout) -> None:
    """The figures as a plain table."""
    print(f"{'mode':>8} {'peers':>5} {'CPU %':>6} {'sp Hz':>6} {'arr->sp p50':>11} {'p99':>6} {'max':>6} "
          f"{'kernel p50':>10} {'p99':>6} {'daemon p50':>10} {'p99':>5} {'max':>5} {'cpu p50':>7} {'p99':>5} "
          f"{'late p50':>8} {'p99':>5} {'max':>5} {'table':>5} {'rejected':>8} {'junk/s':>7} {'MB':>4} "
          f"{'+MB':>4} {'host %':>6}", file=file)
    for r in rows:
        late = f"{'-':>8} {'-':>5} {'-':>5}"
        if r["mode"] == "wall":
            late = (f"{r['tick_lateness_p50_ms']:>8.1f} {r['tick_lateness_p99_ms']:>5.1f} "
                    f"{r['tick_lateness_max_ms']:>5.1f}")
        print(f"{r['mode']:>8} {r['peers']:>5} {r['cpu_pct_one_core']:>6.2f} {r['setpoint_rate_hz']:>6.2f} "
              f"{r['latency_p50_ms']:>11.2f} {r['latency_p99_ms']:>6.2f} {r['latency_max_ms']:>6.2f} "
              f"{r['latency_kernel_p50_ms']:>10.2f} {r['latency_kernel_p99_ms']:>6.2f} "
              f"{r['daemon_latency_p50_ms']:>10.2f} {r['daemon_latency_p99_ms']:>5.2f} "
              f"{r['daemon_latency_max_ms']:>5.1f} {r['daemon_latency_cpu_p50_ms']:>7.2f} "
              f"{r['daemon_latency_cpu_p99_ms']:>5.2f} {late} {r['peer_table'] or 0:>5} "
              f"{r['peers_rejected']:>8} {r['junk_hz']:>7.0f} {r['rss_start_mb']:>4.0f} "
              f"{r['rss_end_mb'] - r['rss_start_mb']:>4.1f} {r['machine_busy_pct']:>6.1f}", file=file)
    inproc = [r for r in rows if "inproc_tick_p50_ms" in r]
    if inproc:
        print(f"\nin-process (no OS scheduling): {'peers':>5} {'us/peer msg':>11} {'tick p50':>8} {'p99':>5} "
              f"{'max':>5} {'predicted CPU %':>15}", file=file)
        for r in inproc:
            for label, key in (("warm", "inproc_"), ("cold", "inproc_cold_")):
                if f"{key}tick_p50_ms" in r:
                    print(f"{label:>30} {r['peers']:>5} {r[f'{key}peer_message_us']:>11.1f} "
                          f"{r[f'{key}tick_p50_ms']:>8.2f} {r[f'{key}tick_p99_ms']:>5.2f} "
                          f"{r[f'{key}tick_max_ms']:>5.2f} {r[f'{key}predicted_cpu_pct']:>15.2f}", file=file)
    print("CPU % of one core; latencies in ms. arr->sp: own GLOBAL_POSITION_INT sent -> next setpoint "
          "received (the own position triggers the tick); kernel: the same to the setpoint's kernel receive "
          "time (without this process's wake-up delay); daemon: inside the companion, from the wake-up that "
          "read the position to the setpoint sent (its whole run; wall clock only); cpu: the same span "
          "in the daemon's CPU time (no pre-emption). late: "
          "setpoint's time_boot_ms after its scheduled tick (1 ms resolution). table: peers in the "
          "companion's table at exit; junk/s: junk datagrams a second on the swarm link; MB, +MB: the "
          "companion's resident memory at the window's start and its growth over it; host %: all CPUs busy "
          "over the window.", file=file)


def _cmd_bench_daemon(args: argparse.Namespace) -> int:
    floor: dict[str, float] | None = None
    echo: dict[str, float] | None = None
    if args.calibrate > 0:
        print(f"measuring this machine's wake-up latency and an echo round trip for {args.calibrate:g} s "
              "each ...", file=sys.stderr, flush=True)
        floor = wake_overshoot(args.calibrate)
        echo = echo_round_trip(args.calibrate)
    rows = run_cases(args.peers, args.duration, args.warmup, args.lockstep, floor=args.floor,
                     junk_hz=args.junk, signed=args.signed)
    report = report_stream(args.json)
    print_table(rows, report)
    if floor is not None:
        print(f"platform floor: an idle select(10 ms) here wakes late by p50 {floor['p50_ms']:.2f} ms, "
              f"p99 {floor['p99_ms']:.2f} ms, max {floor['max_ms']:.1f} ms ({floor['over_5ms_pct']:.1f} % of "
              f"wake-ups > 5 ms late)", file=report)
    if echo is not None:
        print(f"platform floor: a datagram echoed by a process that does nothing else returns in p50 "
              f"{echo['p50_ms']:.2f} ms, p99 {echo['p99_ms']:.2f} ms, max {echo['max_ms']:.1f} ms "
              f"({echo['over_5ms_pct']:.1f} % > 5 ms)", file=report)
    if args.json:
        from sitl_harness.records import versions, write_json

        settings = {"peers": args.peers, "junk_hz": args.junk, "signed": args.signed,
                    "duration_s": args.duration, "warmup_s": args.warmup,
                    "lockstep": args.lockstep, "floor": args.floor, "cpu_count": os.cpu_count(),
                    "versions": versions()}
        write_json(args.json, {"settings": settings, "wake_overshoot": floor, "echo_round_trip": echo,
                               "results": rows})
    return 0


def register(sub: Any) -> None:
    """Add ``fcs-sitl bench-daemon``."""
    p = sub.add_parser("bench-daemon", help="one companion's CPU share and latency with 10, 100, 250 peers",
                       description="Measure one real fcs-companion's CPU share and setpoint latency on the "
                                   "wall clock, against a fake autopilot and a fake swarm of P peers.")
    p.add_argument("--peers", type=positive_int_list, default=[10, 100, 250], metavar="P,P,...",
                   help="comma-separated peer counts")
    p.add_argument("--duration", type=positive_float, default=20.0, metavar="S",
                   help="measurement window per case [s]")
    p.add_argument("--warmup", type=nonneg_float, default=3.0, metavar="S",
                   help="wait after the companion starts navigating before measuring [s]")
    p.add_argument("--lockstep", action="store_true",
                   help="also run every case in lock-step (tick triggered by the own position)")
    p.add_argument("--floor", action="store_true",
                   help="also run every case against a bare relay in place of the companion: the same "
                        "links and traffic without the FCM, what the I/O alone costs")
    p.add_argument("--junk", type=nonneg_float, default=0.0, metavar="HZ",
                   help="also send this many junk datagrams a second on the swarm link (random bytes, "
                        "broken frames; 2 B to 1 KB), e.g. 10000")
    p.add_argument("--signed", action="store_true",
                   help="the peers sign their frames and the companion demands signing, as in flight "
                        "(default: both unsigned, the fast path); the junk is never signed")
    p.add_argument("--calibrate", type=nonneg_float, default=5.0, metavar="S",
                   help="first measure this machine's idle wake-up latency for this long [s] (0: skip)")
    add_json(p, "the figures")
    p.set_defaults(func=_cmd_bench_daemon)


if __name__ == "__main__":  # the fake swarm (used by run_case) or the echo (echo_round_trip), own process
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    if sys.argv[1:] == ["--echo-child"]:
        sys.exit(_echo_main())
    ap_ = argparse.ArgumentParser()
    ap_.add_argument("--swarm-child", action="store_true", required=True)
    ap_.add_argument("--peers", type=int, required=True)
    ap_.add_argument("--t0", type=float, required=True)
    ap_.add_argument("--until", type=float, required=True)
    ap_.add_argument("--rate", type=float, default=10.0)
    ap_.add_argument("--junk", type=float, default=0.0)
    ap_.add_argument("--key-file")
    a = ap_.parse_args()
    sys.exit(_swarm_main(a.peers, a.t0, a.until, a.rate, a.junk, a.key_file))
