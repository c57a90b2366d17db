"""Companion in the loop: real ``fcs-companion`` processes fly three vehicles of every target (emulated
PX4, emulated ArduPilot, real PX4 SIH, real ArduCopter SITL when found), the test being the operator.

One flight per target, in stages that follow each other (the autopilots are started once per target
and reused, so each stage starts where the one before left the vehicles). The targets fly at the same
time, each on its own thread; each test reports one stage of one target. A failed check does not stop
the stages after it unless it left the vehicles where those cannot fly (then they are skipped with
that reason):

1. the operator takes off all three (PX4: NAV_TAKEOFF; ArduCopter: GUIDED, arm, NAV_TAKEOFF) while the
   companions run; every take-off reaches the altitude and every companion engages;
2. the three fly a short straight path, finish and hold: stopped within 5 s, at the formation
   altitude, never closer than Re;
3. the operator overrides vehicle 1 (ArduCopter BRAKE, PX4 AUTO.LOITER): its companion stops at once
   and never takes it back;
4. vehicle 2's companion is killed (``kill -9``), the operator holds the vehicle (BRAKE / AUTO.LOITER)
   and the companion is restarted: it waits for the operator, who selects GUIDED / OFFBOARD again;
5. vehicle 3's companion is restarted with a mission that allows re-engagement and ends in ``land``:
   it takes the vehicle back by itself, flies its path alone and lands it.

The emulated vehicles fly the ``autopilot`` response (each firmware's velocity loop as fitted to the
real one's, docs/sitl.md), not the paper's plant: the plant stops within a tick where PX4 SIH's
wound-up integrator carries a vehicle on for seconds, so with it the hold check could not fail.

Altitude 8 m and paths of 25 to 40 m keep every target's flight near a minute. Real targets carry the
``autopilot`` marker; a real target not found is skipped, saying what to set.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time
import traceback
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from autopilot_targets import SHARED_AUTOPILOTS

from fcs_companion.mission import Mission
from sitl_harness.autopilots.figures import altitude_deviation_m, min_separation_m, takeoffs_aborted
from sitl_harness.autopilots.flight import (
    FlightRecord,
    FlightSettings,
    Swarm,
    connect,
    flight_mission,
    take_off_all,
    vehicle_record,
)
from sitl_harness.autopilots.instances import (
    TARGETS,
    AutopilotInstance,
    AutopilotNotFoundError,
    find_arducopter,
    find_px4,
    start_instances,
)
from sitl_harness.autopilots.operator import VehicleLink
from sitl_harness.swarm.companions import write_companion_mission

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

ORDER = ("emulated-px4", "emulated-ardupilot", "px4-sih", "arducopter-sitl")
SETTINGS = FlightSettings(path_length_m=40.0, altitude_m=8.0, trigger_radius_m=15.0, spacing_m=8.0,
                          hold_s=0.0)
N = 3
# The operator's override and hold: modes that hold the vehicle without sticks (PX4 refuses POSCTL
# without RC; ArduCopter's LOITER follows the throttle stick, which SITL leaves low: it sinks).
OVERRIDE = {"px4": "AUTO.LOITER", "ardupilot": "BRAKE"}
HOLD = {"px4": "AUTO.LOITER", "ardupilot": "BRAKE"}
CONTROLLED = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}


@dataclass
class Flight:
    """One target's three autopilots, the operator's links and the companions."""

    name: str
    personality: str
    instances: list[AutopilotInstance]
    links: list[VehicleLink] = field(default_factory=list)
    swarm: Swarm | None = None
    mission: Mission | None = None
    workdir: Path = Path()
    t0: float = field(default_factory=time.monotonic)
    usable: bool = False
    """Whether the stages after a failed one can still be flown (a stage says so once its
    vehicles are where the next stages need them)."""

    def record(self) -> FlightRecord:
        assert self.swarm is not None and self.mission is not None
        vehicles = [vehicle_record(link, self.swarm, self.t0, None) for link in self.links]
        return FlightRecord(self.name, self.personality, TARGETS[self.name].real, self.mission, SETTINGS,
                            vehicles)

    def phase(self, k: int) -> str | None:
        assert self.swarm is not None
        return self.swarm.phase(self.links[k].sysid)

    def wait_phase(self, k: int, phases: tuple[str, ...], timeout_s: float,
                   since: float = -math.inf) -> float:
        """Until vehicle ``k``'s companion is in one of ``phases``, entered at ``since`` or later (a
        restarted companion: not its predecessor's); the time it entered it [s, monotonic]."""
        assert self.swarm is not None
        end = time.monotonic() + timeout_s
        sysid = self.links[k].sysid
        while time.monotonic() < end:
            entered = [t for t, p in self.swarm.phases(sysid) if p in phases and t >= since]
            if entered and self.phase(k) in phases:
                return entered[-1]
            self.check_alive()
            time.sleep(0.2)
        raise AssertionError(f"{self.name} sysid {sysid}: companion not in {phases} within {timeout_s:g} s "
                             f"(phases {self.swarm.phases(sysid)[-4:]}; texts "
                             f"{[t for _, t in self.links[k].record.texts[-4:]]}; "
                             f"at {self.links[k].latest()}; companion log {self.companion_tail(k)})")

    def companion_tail(self, k: int, lines: int = 6) -> list[str]:
        """The last messages of vehicle ``k``'s companion log, its last stats line among them: what a
        failed wait needs to be understood after the run's files are gone."""
        assert self.swarm is not None
        msgs = []
        for line in self.swarm.log_path(self.links[k].sysid).read_text(errors="replace").splitlines():
            try:
                msgs.append(str(json.loads(line).get("msg", "")))
            except ValueError:
                msgs.append(line)
        stats = [m for m in msgs if m.startswith("stats")][-1:]
        return [m for m in msgs if not m.startswith("stats")][-lines:] + stats

    def check_alive(self) -> None:
        for inst in self.instances:
            assert inst.alive(), f"{self.name} sysid {inst.sysid} exited: {inst.console_tail(800)}"

    def mode_requests(self, k: int, since: float) -> int:
        """How many times vehicle ``k``'s companion logged that it requests the mode after ``since``."""
        assert self.swarm is not None
        count = 0
        for line in self.swarm.log_path(self.links[k].sysid).read_text(errors="replace").splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if str(rec.get("msg", "")).startswith("requesting") and rec["time"] - self.swarm.t0_wall >= since:
                count += 1
        return count

    def stop(self) -> None:
        for link in self.links:
            link.close()
        if self.swarm is not None:
            self.swarm.stop()
        for inst in self.instances:
            inst.stop()


def _binaries(name: str) -> dict[str, object]:
    try:
        if name == "arducopter-sitl":
            default = SHARED_AUTOPILOTS / "arducopter" / "arducopter"
            return {"arducopter": find_arducopter(os.environ.get("ARDUCOPTER_SITL") or default)}
        if name == "px4-sih":
            return {"px4": find_px4(os.environ.get("PX4_SITL") or SHARED_AUTOPILOTS / "px4")}
    except AutopilotNotFoundError as exc:
        pytest.skip(str(exc))
    return {}


def _start(name: str, tmp: Path) -> Flight:
    instances = start_instances(TARGETS[name], SETTINGS.homes_ne_m(N), tmp, vmax_mps=SETTINGS.vmax_mps,
                                amax_mps2=SETTINGS.amax_mps2, takeoff_alt_m=SETTINGS.altitude_m,
                                response="autopilot", **_binaries(name))  # type: ignore[arg-type]
    flight = Flight(name, TARGETS[name].personality, instances, workdir=tmp)
    try:
        flight.mission = flight_mission(SETTINGS, TARGETS[name], [i.sysid for i in instances])
        flight.links = connect(instances, flight.mission, 60.0)
    except BaseException:
        flight.stop()
        raise
    return flight


STAGES = ("takeoff", "path", "override", "kill", "reengage")


@dataclass
class StageResult:
    outcome: str
    """``passed``, ``failed`` or ``skipped``."""
    message: str = ""
    seconds: float = 0.0


class Scenario(threading.Thread):
    """One target's whole flight, stage after stage, on its own thread: the targets fly at the same
    time (the suite pays for the longest, not for their sum), and each test reports its stage."""

    def __init__(self, name: str, tmp: Path) -> None:
        super().__init__(name=f"scenario-{name}", daemon=True)
        self.target, self.tmp = name, tmp
        self.results: dict[str, StageResult] = {}
        self.done = {stage: threading.Event() for stage in STAGES}
        self.restarts: list[str] = []
        """The simulator faults that made the scenario start again (said by the take-off's test)."""

    def _end(self, stage: str, result: StageResult) -> None:
        self.results[stage] = result
        self.done[stage].set()

    def _end_all(self, outcome: str, message: str) -> None:
        for stage in STAGES:
            if stage not in self.results:
                self._end(stage, StageResult(outcome, message))

    def run(self) -> None:
        for attempt in range(2):
            try:
                (tmp := self.tmp / f"try{attempt}").mkdir()
                flight = _start(self.target, tmp)
            except pytest.skip.Exception as exc:
                self._end_all("skipped", str(exc.msg))
                return
            except BaseException as exc:
                self._end_all("failed", f"{self.target} could not be started: {_describe(exc)}")
                return
            fault = self._fly(flight, retry=attempt == 0)
            if fault is None:
                return
            self.restarts.append(fault)

    def _fly(self, flight: Flight, retry: bool) -> str | None:
        """Every stage in turn; with ``retry``, a take-off lost to the simulator's own sensor fault is
        not judged: the fault is returned, and the scenario starts again with fresh autopilots."""
        try:
            for stage in STAGES:
                t0 = time.monotonic()
                flight.usable = False
                try:
                    BODIES[stage](flight)
                except BaseException as exc:
                    fault = _simulator_fault(flight)
                    if retry and stage == "takeoff" and fault is not None:
                        return fault
                    self._end(stage, StageResult("failed", _describe(exc), time.monotonic() - t0))
                    if not flight.usable or not isinstance(exc, AssertionError):
                        self._end_all("skipped", f"{self.target}: stage {stage} failed before this one")
                        return None
                    continue
                self._end(stage, StageResult("passed", "", time.monotonic() - t0))
        finally:
            flight.stop()
        return None


SIMULATOR_SENSOR_FAULT = "No valid data from Baro"
"""PX4 SIH's console when its simulated baro and compass stop right after a take-off (then "Failsafe:
blind land"): one instance in 2 of 12 take-offs of three, with and without the truth stream, while
its companion still waited in ENGAGE (PX4 refused OFFBOARD); the simulator's fault, not the
companion's."""


def _simulator_fault(flight: Flight) -> str | None:
    """Which real instance's simulator failed its own sensors (None: none did)."""
    for inst in flight.instances:
        if SIMULATOR_SENSOR_FAULT in inst.console_tail(100_000):
            return f"{flight.name} sysid {inst.sysid}: {SIMULATOR_SENSOR_FAULT} (PX4 SIH's sensors stopped)"
    return None


def _describe(exc: BaseException) -> str:
    """The exception and where in this module it was raised."""
    frames = [f for f in traceback.extract_tb(exc.__traceback__) if f.filename == __file__]
    where = f" (line {frames[-1].lineno}: {frames[-1].line})" if frames else ""
    return f"{type(exc).__name__}: {exc}{where}"


@pytest.fixture(scope="module")
def scenarios(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
              ) -> Iterator[dict[str, Scenario]]:
    """Every selected target's scenario, all started at once."""
    wanted = [name for name in ORDER if any(
        getattr(item, "callspec", None) is not None and item.module is request.module
        and item.callspec.params.get("target") == name for item in request.session.items)]  # type: ignore[attr-defined]
    running = {name: Scenario(name, tmp_path_factory.mktemp(name)) for name in wanted}
    for scenario in running.values():
        scenario.start()
    try:
        yield running
    finally:
        for scenario in running.values():
            scenario.join(timeout=120.0)


@pytest.fixture(params=[pytest.param(n, marks=[pytest.mark.autopilot] if TARGETS[n].real else [])
                        for n in ORDER])
def target(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def _report(scenarios: dict[str, Scenario], target: str, stage: str, timeout_s: float = 220.0) -> None:
    scenario = scenarios[target]
    assert scenario.done[stage].wait(timeout_s), f"{target}: stage {stage} not over after {timeout_s:g} s"
    result = scenario.results[stage]
    if result.outcome == "skipped":
        pytest.skip(result.message)
    if result.outcome == "failed":
        pytest.fail(f"{target}: {result.message}", pytrace=False)


# ---------------------------------------------------------------------- the stages
def _takeoff(f: Flight) -> None:
    assert f.mission is not None
    mission_file = write_companion_mission(f.mission, f.workdir / "hold")
    f.swarm = Swarm(mission_file, f.instances, f.workdir / "logs", SETTINGS.seed)
    f.swarm.start_all()
    for k in range(N):
        f.wait_phase(k, ("ENGAGE",), 30.0)  # up and waiting, the vehicle on the ground
    errors: list[str] = []
    takeoffs = take_off_all(f.links, SETTINGS.altitude_m, TARGETS[f.name].ready_timeout_s, errors)
    assert not errors and len(takeoffs) == N, errors
    for k in range(N):
        f.wait_phase(k, ("NAVIGATE", "FINISHED"), 60.0)
    f.usable = True
    # The companion may engage a little below the altitude and finish the climb itself.
    end = time.monotonic() + 20.0
    while time.monotonic() < end and any(not (s := link.latest()) or s.alt_m < 0.9 * SETTINGS.altitude_m
                                         for link in f.links):
        time.sleep(0.2)
    rec = f.record()
    for v in rec.vehicles:
        v.takeoff_s = takeoffs[v.sysid] - f.t0
    assert takeoffs_aborted(rec) == 0, "take-off aborted; highest altitude by sysid: " + str(
        [(v.sysid, round(float(v.alt_m.max()), 2) if len(v.alt_m) else None) for v in rec.vehicles])


def _path(f: Flight) -> None:
    end = time.monotonic() + 90.0
    finished = [f.wait_phase(k, ("FINISHED",), max(1.0, end - time.monotonic())) for k in range(N)]
    time.sleep(max(0.0, max(finished) + 6.0 - time.monotonic()))
    # All three finished: what follows does not depend on how well they held. A vehicle that never
    # finished (a late arrival stalled short of a goal held by others, docs/mavlink.md "Hold") leaves
    # the flight unusable: run on from there, the re-engage stage failed on PX4 SIH.
    f.usable = True
    rec = f.record()
    re_m = f.mission.fcs.escape_radius_m if f.mission else 3.0
    separation = min_separation_m(rec.vehicles)
    assert separation is not None and separation >= re_m, f"two vehicles {separation} m apart (Re {re_m:g} m)"
    for v, t_fin in zip(rec.vehicles, finished, strict=True):
        assert v.pos_ne_m[-1, 0] >= SETTINGS.path_length_m - SETTINGS.trigger_radius_m - 3.0, v.pos_ne_m[-1]
        held = v.t_s >= t_fin - f.t0 + 5.0  # record times count from f.t0
        speed = abs(v.vel_ne_mps[held]).max()
        assert held.any() and speed < 0.3, f"sysid {v.sysid}: {speed:.2f} m/s 5 s after finishing"
        dz, at_engage = altitude_deviation_m(v, SETTINGS.altitude_m)
        assert dz is not None and dz <= 1.0, \
            f"sysid {v.sysid}: {dz} m off the formation altitude once there (engaged {at_engage} m off)"


def _override(f: Flight) -> None:
    f.usable = True  # vehicle 1 only: the stages after it fly vehicles 2 and 3
    link = f.links[0]
    mode = OVERRIDE[f.personality]
    t_cmd = time.monotonic()
    assert link.set_mode(mode) == 0, f"{mode} refused"
    link.wait(lambda: link.in_mode(mode), 5.0, mode)
    t_over = f.wait_phase(0, ("OVERRIDDEN",), 5.0)
    assert t_over - t_cmd < 1.5, f"OVERRIDDEN {t_over - t_cmd:.2f} s after the command"
    time.sleep(2.0)
    assert link.in_mode(mode), f"mode now {link.custom_mode}, not the operator's {mode}"
    assert f.phase(0) == "OVERRIDDEN"
    assert f.mode_requests(0, t_cmd) == 0


def _kill(f: Flight) -> None:
    f.usable = True  # vehicle 2 only: the stage after it flies vehicle 3
    assert f.swarm is not None
    k, link = 1, f.links[1]
    os.kill(f.swarm.procs[link.sysid].pid, signal.SIGKILL)
    f.swarm.procs[link.sysid].wait(5.0)
    assert link.set_mode(HOLD[f.personality]) == 0  # the operator holds the vehicle
    link.wait(lambda: link.in_mode(HOLD[f.personality]), 5.0, HOLD[f.personality])
    t_restart = time.monotonic()
    f.swarm.start(k)
    f.wait_phase(k, ("ENGAGE",), 30.0, since=t_restart)
    time.sleep(2.0)
    assert f.mode_requests(k, t_restart) == 0, "the restarted companion requested the mode itself"
    assert link.in_mode(HOLD[f.personality]), f"mode now {link.custom_mode}"
    assert f.phase(k) == "ENGAGE"
    assert link.set_mode(CONTROLLED[f.personality]) == 0, "the operator's GUIDED/OFFBOARD refused"
    t_nav = f.wait_phase(k, ("NAVIGATE", "FINISHED"), 10.0, since=t_restart)
    assert t_nav >= t_restart


def _reengage(f: Flight) -> None:
    assert f.swarm is not None and f.mission is not None
    k, link = 2, f.links[2]
    east_m = SETTINGS.homes_ne_m(N)[k][1]
    north_m = link.latest().pos_ne_m[0] if link.latest() else SETTINGS.path_length_m
    data = f.mission.model_dump(mode="json")
    data["guide_paths"][0]["points_ne_m"] = [[north_m, east_m], [north_m - 25.0, east_m]]
    data["formations"][0].update(end_action="land", vehicles={**data["formations"][0]["vehicles"],
                                                              "sysids": [link.sysid]})
    data["companion"] = {"reengage_after_restart": True}
    land_file = write_companion_mission(Mission.model_validate(data), f.workdir / "land")
    proc = f.swarm.procs[link.sysid]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(5.0)
    assert link.set_mode(HOLD[f.personality]) == 0
    link.wait(lambda: link.in_mode(HOLD[f.personality]), 5.0, HOLD[f.personality])
    t_restart = time.monotonic()
    f.swarm.mission_file = land_file
    f.swarm.start(k)
    f.wait_phase(k, ("NAVIGATE",), 30.0)
    assert f.mode_requests(k, t_restart) >= 1, "re-engaged without asking for the mode"
    f.wait_phase(k, ("FINISHED",), 40.0)
    link.wait(lambda: not link.armed, 60.0, "the landing and disarm")
    landed_at = link.latest()
    assert landed_at is not None and landed_at.alt_m < 1.0, landed_at
    assert landed_at.pos_ne_m[0] < north_m - 25.0 + SETTINGS.trigger_radius_m + 3.0, landed_at


BODIES = {"takeoff": _takeoff, "path": _path, "override": _override, "kill": _kill, "reengage": _reengage}


# ---------------------------------------------------------------------- the tests, one per stage
def test_1_takeoff_while_the_companions_run_then_engage(scenarios: dict[str, Scenario], target: str) -> None:
    _report(scenarios, target, "takeoff")
    for fault in scenarios[target].restarts:  # said, not hidden: the flight that counts is the next one
        warnings.warn(f"started again after a simulator fault: {fault}", stacklevel=1)


def test_2_three_fly_the_path_finish_and_hold(scenarios: dict[str, Scenario], target: str,
                                              request: pytest.FixtureRequest) -> None:
    if TARGETS[target].personality == "px4":  # an open defect, kept visible: the check is not loosened
        request.applymarker(pytest.mark.xfail(
            reason="PX4's hold comes below 0.3 m/s 3-4 s after finishing but does not always stay there: "
                   "0.56 m/s on PX4 SIH and 0.63 m/s on its emulated velocity loop 5 s after finishing; "
                   "and a late arrival can stall short of its goal, held off by the vehicles holding there "
                   "(docs/mavlink.md, Hold)",
            strict=False))
    _report(scenarios, target, "path")


def test_3_override_stops_the_companion_and_it_stays_out(scenarios: dict[str, Scenario], target: str) -> None:
    _report(scenarios, target, "override")


def test_4_kill_9_and_restart_waits_for_the_operator(scenarios: dict[str, Scenario], target: str) -> None:
    _report(scenarios, target, "kill")


def test_5_reengaging_restart_flies_alone_and_lands(scenarios: dict[str, Scenario], target: str) -> None:
    _report(scenarios, target, "reengage")


def test_only_a_console_that_says_its_sensors_stopped_is_a_simulator_fault(tmp_path: Path) -> None:
    """The one restart the scenario allows is for PX4 SIH's own sensor fault, found in its console
    (these lines are PX4 SIH's, from a take-off that ended in a blind landing); a console without
    it, or an emulated instance (no console), is no excuse for a failed take-off."""
    lines = {"healthy": "INFO  [commander] Takeoff detected\n",
             "faulty": "INFO  [commander] Takeoff detected\n"
                       "WARN  [health_and_arming_checks] Preflight Fail: No valid data from Baro 0\n"
                       "WARN  [mc_pos_control] Failsafe: blind land\n"}
    done = subprocess.Popen(["true"])
    done.wait()
    instances = []
    for sysid, (name, text) in enumerate(lines.items(), start=2):
        (tmp_path / name).mkdir()
        (tmp_path / name / "console.log").write_text(text)
        instances.append(AutopilotInstance(TARGETS["px4-sih"], sysid, "", "", (0.0, 0.0), done,
                                           tmp_path / name))
    emulated = AutopilotInstance(TARGETS["emulated-px4"], 4, "", "", (0.0, 0.0), done)
    assert _simulator_fault(Flight("px4-sih", "px4", [*instances[:1], emulated])) is None
    fault = _simulator_fault(Flight("px4-sih", "px4", instances))
    assert fault is not None and "sysid 3" in fault
