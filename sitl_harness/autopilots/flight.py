"""One companion-in-the-loop flight: ``n`` autopilots of one target, a real ``fcs-companion`` process
per vehicle on the wall clock, the swarm radio emulator between the companions, and the operator
who takes every vehicle off by hand while the companions run.

The companions are started with the vehicles on the ground. The operator arms and takes off each
vehicle (in parallel); from then on only the companions fly: they engage, follow the guide path,
finish and hold. The flight ends ``hold_s`` after the last vehicle finished (or at a time-out), and
everything is stopped in a ``finally``. What the operator's links received and what the companions
logged make the :class:`FlightRecord`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import re
import selectors
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fcs_companion.mission import Mission
from sitl_harness.autopilots.instances import (
    AutopilotInstance,
    Target,
    die_with_parent,
    start_instances,
    wait_listening,
)
from sitl_harness.autopilots.operator import OperatorError, Sample, VehicleLink
from sitl_harness.radio import NetemConfig, SwarmNetwork
from sitl_harness.swarm.companions import write_companion_mission, write_swarm_key

__all__ = ["FlightRecord", "FlightSettings", "Swarm", "Track", "VehicleRecord", "flight_mission", "fly"]

log = logging.getLogger(__name__)

PHASE_NAMES = ("WAIT_AUTOPILOT", "PRESTREAM", "ENGAGE", "NAVIGATE", "FINISHED", "LOST", "OVERRIDDEN")
TERMINAL = ("FINISHED", "LOST", "OVERRIDDEN")


@dataclass(frozen=True, slots=True)
class FlightSettings:
    """The mission every flight flies and how long it may take."""

    path_length_m: float = 300.0
    """Straight guide path north from the origin [m]."""
    altitude_m: float = 20.0
    """Formation altitude, also the operator's take-off altitude [m above the origin]."""
    vmax_mps: float = 6.0
    amax_mps2: float = 3.0
    spacing_m: float = 8.0
    """The vehicles' homes, this far apart east-west, centred on the path's start [m]."""
    rate_hz: float = 10.0
    trigger_radius_m: float = 15.0
    """Rtp: a vehicle finishes this close to the path's end [m] (wide enough for three abreast, the
    first to finish holding near the end)."""
    separation_radius_m: float = 50.0
    """Rs (the mission format's default unless a caller narrows it)."""
    escape_horizon_s: float = 2.0
    """H: at least Vmax / Amax (here 6 / 3), so that the vehicles are inside the escape system's
    envelope for crowds (docs/algorithm.md: each must reach its Vmax within the horizon) [s]."""
    end_action: str = "hold"
    hold_s: float = 10.0
    """How long the flight goes on after the last vehicle finished [s]."""
    seed: int = 1

    def homes_ne_m(self, n: int) -> list[tuple[float, float]]:
        return [(0.0, (k - (n - 1) / 2) * self.spacing_m) for k in range(n)]

    def flight_timeout_s(self) -> float:
        """Take-off to finish: the path at a third of Vmax, plus a minute."""
        return self.path_length_m / (self.vmax_mps / 3) + 60.0


def flight_mission(settings: FlightSettings, target: Target, sysids: list[int]) -> Mission:
    """The mission: one formation on a straight path north, its origin the target's home."""
    home = target.home
    data = {
        "version": 1, "name": f"straight-{settings.path_length_m:g}m-{len(sysids)}",
        "description": "Companion-in-the-loop flight against one autopilot per vehicle.",
        "origin": {"lat_deg": home.lat_deg, "lon_deg": home.lon_deg, "alt_m": home.alt_m},
        "rate_hz": settings.rate_hz,
        "guide_paths": [{"name": "straight", "points_ne_m": [[0, 0], [settings.path_length_m, 0]]}],
        "formations": [{
            "name": "alpha", "altitude_m": settings.altitude_m, "guide_path": "straight",
            "end_action": settings.end_action,
            "vehicles": {"sysids": sysids, "vmax_mps": settings.vmax_mps, "amax_mps2": settings.amax_mps2},
            "spawn": {"center_ne_m": [0, 0], "radius_m": settings.spacing_m * len(sysids),
                      "speed_mps": [0, 0]},
        }],
        "fcs": {"trigger_radius_m": settings.trigger_radius_m,
                "separation_radius_m": settings.separation_radius_m,
                "escape_horizon_s": settings.escape_horizon_s},
        "companion": {"peer_time_base": target.peer_time_base},
        "sim": {"duration_s": settings.flight_timeout_s(), "warmup_s": 0, "seed": settings.seed},
    }
    return Mission.model_validate(data)


@dataclass(frozen=True)
class Track:
    """Positions and velocities of one vehicle over time, times in seconds since the flight started."""

    t_s: np.ndarray
    pos_ne_m: np.ndarray
    alt_m: np.ndarray
    vel_ne_mps: np.ndarray

    @classmethod
    def of(cls, samples: list[Sample], t0: float) -> Track:
        return cls(t_s=np.array([s.t_s - t0 for s in samples]),
                   pos_ne_m=np.array([s.pos_ne_m for s in samples]).reshape(-1, 2),
                   alt_m=np.array([s.alt_m for s in samples]),
                   vel_ne_mps=np.array([s.vel_ne_mps for s in samples]).reshape(-1, 2))


@dataclass
class VehicleRecord:
    """What one vehicle did, times in seconds since the flight started: the track as its autopilot
    estimated it (GLOBAL_POSITION_INT), and the simulator's true one beside it where it sends one."""

    sysid: int
    home_ne_m: tuple[float, float]
    t_s: np.ndarray
    pos_ne_m: np.ndarray
    alt_m: np.ndarray
    vel_ne_mps: np.ndarray
    phases: list[tuple[float, str]]
    """(time, phase entered) as the companion logged them."""
    modes: list[tuple[float, int, bool]]
    texts: list[tuple[float, str]]
    takeoff_s: float | None
    """When the operator's NAV_TAKEOFF was accepted (None: never)."""
    cross_track_m: float | None = None
    """The companion's own figure, logged as it finished: its largest offset across V_ref from the
    track V_ref commanded, while navigating (None: it never finished)."""
    truth: Track | None = None
    """The simulator's true track (None: it sent none)."""

    def true_track(self) -> VehicleRecord | None:
        """This record with the true track in place of the estimated one (None without one)."""
        if self.truth is None or len(self.truth.t_s) < 2:
            return None
        tr = self.truth
        return dataclasses.replace(self, t_s=tr.t_s, pos_ne_m=tr.pos_ne_m, alt_m=tr.alt_m,
                                   vel_ne_mps=tr.vel_ne_mps, truth=None)

    def phase_time(self, name: str) -> float | None:
        return next((t for t, p in self.phases if p == name), None)


@dataclass
class FlightRecord:
    """One flight: its target, mission, vehicles and what went wrong."""

    target: str
    personality: str
    real: bool
    mission: Mission
    settings: FlightSettings
    vehicles: list[VehicleRecord]
    errors: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    autopilot_version: str | None = None
    """What the autopilot says it is (AUTOPILOT_VERSION), the first vehicle's."""


# ---------------------------------------------------------------------- the swarm's processes
class Swarm:
    """The radio emulator (pumped on a thread, wall clock) and one companion process per vehicle.

    Args:
        mission_file: what the companions load.
        instances: their autopilots, in sysid order.
        folder: logs (``companion_SSS.log``, JSON records) and the swarm key.
        seed: the companions' ``--seed``.
    """

    def __init__(self, mission_file: Path, instances: list[AutopilotInstance], folder: Path, seed: int,
                 extra_args: tuple[str, ...] = ()) -> None:
        self.mission_file, self.instances, self.folder, self.seed = mission_file, instances, folder, seed
        self.extra_args = extra_args
        folder.mkdir(parents=True, exist_ok=True)
        self.key = write_swarm_key(folder / "swarm.key")
        self.t0_wall = time.time() - time.monotonic()  # log record time -> monotonic
        self.net = SwarmNetwork(len(instances), NetemConfig(), np.random.default_rng(seed), time.monotonic)
        self.procs: dict[int, subprocess.Popen[bytes]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="swarm-radio", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        sel = selectors.DefaultSelector()
        for s in self.net.sockets():
            sel.register(s, selectors.EVENT_READ)
        with sel:
            while not self._stop.is_set():
                sel.select(0.01)
                self.net.pump()
                self.net.deliver_due()

    def log_path(self, sysid: int) -> Path:
        return self.folder / f"companion_{sysid:03d}.log"

    def start(self, k: int) -> subprocess.Popen[bytes]:
        """(Re)start the companion of the ``k``-th vehicle; its log is appended to."""
        inst = self.instances[k]
        cmd = [sys.executable, "-m", "fcs_companion.mavlink.cli", "--mission", str(self.mission_file),
               "--sysid", str(inst.sysid), "--autopilot", inst.companion_address,
               "--swarm", f"udpout:127.0.0.1:{self.net.ports[k]}", "--seed", str(self.seed),
               "--signing-key", str(self.key), "--log-format", "json", *self.extra_args]
        log_file = self.log_path(inst.sysid)
        with log_file.open("ab") as out:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, preexec_fn=die_with_parent)
        self.procs[inst.sysid] = proc
        return proc

    def start_all(self) -> None:
        for k in range(len(self.instances)):
            self.start(k)

    def _log_records(self, sysid: int) -> list[tuple[float, str]]:
        """(wall time, message) of every JSON record in the companion's log, every start of it."""
        out: list[tuple[float, str]] = []
        path = self.log_path(sysid)
        if not path.exists():
            return out
        for line in path.read_text(errors="replace").splitlines():
            with contextlib.suppress(ValueError, KeyError, TypeError):
                rec = json.loads(line)
                out.append((float(rec["time"]), str(rec["msg"])))
        return out

    def phases(self, sysid: int) -> list[tuple[float, str]]:
        """(monotonic time, phase entered) from the companion's log, every start of it."""
        return [(t - self.t0_wall, msg.split(" -> ", 1)[1].split(":", 1)[0])
                for t, msg in self._log_records(sysid) if msg.startswith("phase ") and " -> " in msg]

    def phase(self, sysid: int) -> str | None:
        p = self.phases(sysid)
        return p[-1][1] if p else None

    def finish_counters(self, sysid: int) -> dict[str, int] | None:
        """The counters the companion logged as it first finished its path (None: it never did)."""
        msg = next((m for _, m in self._log_records(sysid) if m.startswith("finished: ")), None)
        return None if msg is None else {k: int(v) for k, v in re.findall(r"(\w+)=(-?\d+)", msg)}

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.net.close()


# ---------------------------------------------------------------------- connecting
def connect(instances: list[AutopilotInstance], mission: Mission,
            connect_timeout_s: float) -> list[VehicleLink]:
    """The operator's links; for ArduCopter the first client of serial0, after which serial1 (the
    companion's) is up."""
    from fcs_companion.geodesy import LocalFrame

    o = mission.origin
    frame = LocalFrame(o.lat_deg, o.lon_deg, o.alt_m)
    links: list[VehicleLink] = []
    try:
        for inst in instances:
            links.append(VehicleLink(inst, frame, connect_timeout_s))
            if inst.target.real and inst.target.personality == "ardupilot":
                wait_listening(int(inst.companion_address.rsplit(":", 1)[1]), inst.proc, 30.0)
    except BaseException:
        for link in links:
            link.close()
        raise
    return links


def _take_off(link: VehicleLink, alt_m: float, ready_timeout_s: float, done: dict[int, float],
              errors: list[str], truth: bool) -> None:
    try:
        link.prepare(10.0, truth)
        if link.instance.target.personality == "px4":
            link.set_param("MIS_TAKEOFF_ALT", alt_m)
        link.arm_when_ready(ready_timeout_s)
        link.take_off(alt_m)
        done[link.sysid] = time.monotonic()
    except (OperatorError, OSError) as exc:
        errors.append(f"take-off of sysid {link.sysid}: {exc}")


def take_off_all(links: list[VehicleLink], alt_m: float, ready_timeout_s: float,
                 errors: list[str], truth: bool = False) -> dict[int, float]:
    """Every vehicle armed and sent NAV_TAKEOFF, in parallel; sysid -> time the command was accepted.
    With ``truth``, the simulator's true state is recorded too (:meth:`VehicleLink.prepare`)."""
    done: dict[int, float] = {}
    threads = [threading.Thread(target=_take_off, args=(link, alt_m, ready_timeout_s, done, errors, truth))
               for link in links]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return done


def wait_until(pred: Callable[[], bool], timeout_s: float, alive: Callable[[], str | None]) -> bool:
    """Poll ``pred`` twice a second; False after ``timeout_s`` or when ``alive`` names a dead process."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        if alive() is not None:
            return False
        time.sleep(0.5)
    return pred()


def vehicle_record(link: VehicleLink, swarm: Swarm, t0: float, takeoff: float | None) -> VehicleRecord:
    est = Track.of(list(link.record.samples), t0)
    truth = list(link.record.truth)
    counters = swarm.finish_counters(link.sysid)
    return VehicleRecord(
        sysid=link.sysid, home_ne_m=link.instance.home_ne_m, t_s=est.t_s, pos_ne_m=est.pos_ne_m,
        alt_m=est.alt_m, vel_ne_mps=est.vel_ne_mps,
        phases=[(tp - t0, p) for tp, p in swarm.phases(link.sysid)],
        modes=[(tm - t0, m, a) for tm, m, a in link.record.modes],
        texts=[(tt - t0, x) for tt, x in link.record.texts],
        takeoff_s=None if takeoff is None else takeoff - t0,
        cross_track_m=None if counters is None else counters.get("cross_track_max_cm", 0) / 100.0,
        truth=Track.of(truth, t0) if truth else None)


# ---------------------------------------------------------------------- the flight
def fly(target: Target, n: int, settings: FlightSettings, workdir: Path, *,
        arducopter: Path | None = None, px4: tuple[Path, Path] | None = None,
        say: Callable[[str], None] = lambda text: None) -> FlightRecord:
    """Fly the straight mission with ``n`` vehicles of ``target``; never raises for what the
    vehicles or companions did (that is in the record's ``errors``), only for what stops the
    flight from starting (:class:`InstanceError`, :class:`OperatorError`)."""
    t0 = time.monotonic()
    workdir.mkdir(parents=True, exist_ok=True)
    say("starting autopilots")
    instances = start_instances(target, settings.homes_ne_m(n), workdir, arducopter=arducopter, px4=px4,
                                vmax_mps=settings.vmax_mps, amax_mps2=settings.amax_mps2,
                                takeoff_alt_m=settings.altitude_m)
    links: list[VehicleLink] = []
    swarm: Swarm | None = None
    errors: list[str] = []
    takeoffs: dict[int, float] = {}
    try:
        mission = flight_mission(settings, target, [i.sysid for i in instances])
        mission_file = write_companion_mission(mission, workdir)
        links = connect(instances, mission, 60.0)
        swarm = Swarm(mission_file, instances, workdir / "logs", settings.seed)
        swarm.start_all()
        say(f"{n} companion(s) up; operator taking off "
            f"(autopilots ready within {target.ready_timeout_s:g} s)")
        takeoffs = take_off_all(links, settings.altitude_m, target.ready_timeout_s, errors, truth=True)
        say(f"{len(takeoffs)}/{n} take-off(s) commanded; companions flying")
        _fly_to_the_end(swarm, instances, settings, errors, say)
    finally:
        records = ([vehicle_record(link, swarm, t0, takeoffs.get(link.sysid)) for link in links]
                   if swarm else [])
        for link in links:
            link.close()
        if swarm is not None:
            swarm.stop()
        stopped: set[int] = set()
        for inst in instances:
            if id(inst.proc) not in stopped:
                stopped.add(id(inst.proc))
                inst.stop()
    version = next((link.version for link in links if link.version), None)
    return FlightRecord(target.name, target.personality, target.real, mission, settings, records, errors,
                        time.monotonic() - t0, version)


def _fly_to_the_end(swarm: Swarm, instances: list[AutopilotInstance], settings: FlightSettings,
                    errors: list[str], say: Callable[[str], None]) -> None:
    sysids = [i.sysid for i in instances]

    def dead() -> str | None:
        for inst in instances:
            if not inst.alive():
                return f"autopilot sysid {inst.sysid} exited: {inst.console_tail(300)}"
        for s, p in swarm.procs.items():
            if p.poll() is not None:
                return f"companion sysid {s} exited with {p.returncode}"
        return None

    navigating = wait_until(lambda: all(swarm.phase(s) in ("NAVIGATE", *TERMINAL) for s in sysids),
                            120.0, dead)
    if not navigating:
        errors.append(f"not every companion navigating after 120 s: "
                      f"{ {s: swarm.phase(s) for s in sysids} } {dead() or ''}")
    say("navigating" if navigating else "not every companion navigates; waiting for the rest")
    ended = wait_until(lambda: all(swarm.phase(s) in TERMINAL for s in sysids),
                       settings.flight_timeout_s(), dead)
    if not ended:
        errors.append(f"not every companion finished: { {s: swarm.phase(s) for s in sysids} } {dead() or ''}")
    say(f"finished ({ {s: swarm.phase(s) for s in sysids} }); holding {settings.hold_s:g} s")
    time.sleep(settings.hold_s)
    if (why := dead()) is not None:
        errors.append(why)


def record_payload(rec: FlightRecord) -> dict[str, Any]:
    """The settings of a flight as results.json keeps them."""
    return {"target": rec.target, "personality": rec.personality, "real": rec.real,
            "n_vehicles": len(rec.vehicles), "sysids": [v.sysid for v in rec.vehicles],
            "wall_s": round(rec.wall_s, 1), "errors": rec.errors, "autopilot_version": rec.autopilot_version,
            "mission": rec.mission.model_dump(mode="json")}

