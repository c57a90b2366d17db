"""The conformance battery's targets: how each emulated personality and each real autopilot
is found, started, reached and stopped (the fixtures that hand them to the tests are in conftest.py)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from autopilot_link import Link

from sitl_harness.autopilots.instances import (
    InstanceError,
    arducopter_defaults,
    kill_group,
    popen,
    port_free,
    px4_bin_dir,
    wait_listening,
)
from sitl_harness.swarm.companions import free_port_range

PROJECT_ROOT = Path(__file__).resolve().parents[2]
SHARED_AUTOPILOTS = PROJECT_ROOT.parent / "shared" / "autopilots"
ARDUCOPTER_HOME = "-35.363261,149.165230,584,353"
PX4_TAKEOFF_ALT_M = 2.5  # PX4's MIS_TAKEOFF_ALT default; the emulated PX4 is given the same
TARGET_IDS = ("emulated-px4", "emulated-ardupilot", "px4-sih", "arducopter-sitl")
REAL_IDS = ("px4-sih", "arducopter-sitl")


@dataclass
class Target:
    """One autopilot under test and how to talk to it.

    Attributes:
        name: the target's id (``emulated-px4``, ``px4-sih``, ...).
        personality: ``px4`` or ``ardupilot`` (which autopilot it is or emulates).
        real: a real autopilot binary, not the emulator.
        address: the ground station's pymavlink connection string.
        sysid: the system id the autopilot was configured with.
        ready_timeout_s: how long after start-up arming may still be refused (EKF, pre-arm checks).
        workdir: the instance's working directory (real ones), with its console output in ``console.log``.
    """

    name: str
    personality: str
    real: bool
    address: str
    sysid: int
    ready_timeout_s: float
    proc: subprocess.Popen[bytes]
    workdir: Path | None = None
    _link: Link | None = field(default=None, repr=False)

    @property
    def link(self) -> Link:
        """The ground station's link (opened on first use, kept for the module)."""
        if self._link is None:
            self.check_alive()
            self._link = Link(self.address, heartbeat_timeout_s=30.0)
        self._link.drain()
        return self._link

    def release_link(self) -> None:
        """Close the link (another client, MAVSDK, takes the port), reopened by the next ``link``."""
        if self._link is not None:
            self._link.close()
            self._link = None

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise AssertionError(f"{self.name} exited with {self.proc.returncode}: {self.console_tail()}")

    def console_tail(self) -> str:
        if self.workdir is None:
            return ""
        log = self.workdir / "console.log"
        return log.read_text(errors="replace")[-2000:] if log.exists() else ""

    def stop(self) -> None:
        self.release_link()
        _kill_group(self.proc)


# ---------------------------------------------------------------------- processes and ports
_popen, _kill_group, _free = popen, kill_group, port_free


def _free_tcp_port() -> int:
    for _ in range(100):
        port = free_port_range(1)
        if _free(port, socket.SOCK_STREAM):
            return port
    raise RuntimeError("no free TCP port on 127.0.0.1")


def _wait_tcp(port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    """Wait until something listens on TCP ``port`` without connecting (an AssertionError if not)."""
    try:
        wait_listening(port, proc, timeout_s)
    except InstanceError as exc:
        raise AssertionError(str(exc)) from exc


# ---------------------------------------------------------------------- emulated targets
def emulated(personality: str) -> Target:
    if personality == "px4":
        port = free_port_range(1)
        ports = ["--base-port", str(port), "--gcs-port", "0", "--takeoff-alt", str(PX4_TAKEOFF_ALT_M)]
        address = f"udpin:127.0.0.1:{port}"
    else:
        port = _free_tcp_port()
        ports = ["--ports", "ardupilot", "--serial0-port", str(port), "--base-port", "0", "--gcs-port", "0",
                 "--home=" + ",".join(ARDUCOPTER_HOME.split(",")[:3])]
        address = f"tcp:127.0.0.1:{port}"
    # The battery holds the emulator to the real autopilots, so it flies the autopilot response.
    proc = _popen([sys.executable, "-m", "sitl_harness.cli", "vehicles", "--count", "1",
                   "--personality", personality, "--seed", "1", "--response", "autopilot", *ports], cwd=None)
    if personality == "ardupilot":
        _wait_tcp(port, proc, 30.0)
    return Target(f"emulated-{personality}", personality, False, address, 1, 10.0, proc)


# ---------------------------------------------------------------------- real PX4 SIH
def _px4_build() -> tuple[Path, Path] | None:
    """(px4 binary, etc folder) from $PX4_SITL or ../shared/autopilots/px4."""
    env = os.environ.get("PX4_SITL")
    root = Path(env) if env else SHARED_AUTOPILOTS / "px4"
    binary = root if root.is_file() else root / "bin" / "px4"
    etc = binary.parent.parent / "etc"
    if binary.is_file() and os.access(binary, os.X_OK) and (etc / "init.d-posix" / "rcS").is_file():
        return binary, etc
    return None


def real_px4(tmp: Path) -> Target:
    build = _px4_build()
    if build is None:
        pytest.skip("real PX4 SIH not found: set PX4_SITL to a px4_sitl_default build folder "
                    f"(bin/px4, etc/) or provide {SHARED_AUTOPILOTS / 'px4'}")
    binary, etc = build
    bindir = px4_bin_dir(binary, tmp / "px4-bin")
    instance = next((i for i in range(5, 30) if _free(14540 + i, socket.SOCK_DGRAM)
                     and _free(14580 + i, socket.SOCK_DGRAM) and _free(18570 + i, socket.SOCK_DGRAM)), None)
    if instance is None:
        pytest.fail("no free PX4 instance: UDP 14545..14569 are all taken")
    workdir = tmp / f"px4-{instance}"
    workdir.mkdir()
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim",
               PATH=f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}")
    proc = _popen([str(bindir / "px4"), "-i", str(instance), "-d", str(etc)], cwd=workdir, env=env)
    return Target("px4-sih", "px4", True, f"udpin:127.0.0.1:{14540 + instance}", instance + 1, 60.0, proc,
                  workdir)


# ---------------------------------------------------------------------- real ArduCopter SITL
def _arducopter_build() -> Path | None:
    env = os.environ.get("ARDUCOPTER_SITL")
    binary = Path(env) if env else SHARED_AUTOPILOTS / "arducopter" / "arducopter"
    if binary.is_dir():
        binary = binary / "arducopter"
    return binary if binary.is_file() and os.access(binary, os.X_OK) else None


ARDUCOPTER_SYSID = 7


def _start_arducopter(tmp: Path) -> Target:
    binary = _arducopter_build()
    if binary is None:
        pytest.skip("real ArduCopter SITL not found: set ARDUCOPTER_SITL to an arducopter binary "
                    "(./waf configure --board sitl; ./waf copter) or provide "
                    f"{SHARED_AUTOPILOTS / 'arducopter'}")
    instance = next((i for i in range(5, 30)
                     if all(_free(5760 + 10 * i + k, socket.SOCK_STREAM) for k in (0, 2, 3))), None)
    if instance is None:
        pytest.fail("no free ArduCopter instance: TCP 5810..6050 are all taken")
    workdir = tmp / f"arducopter-{instance}"
    defaults = arducopter_defaults(binary, workdir, ARDUCOPTER_SYSID)
    proc = _popen([str(binary), "--model", "+", "--speedup", "1", "--defaults", ",".join(defaults),
                   "--home", ARDUCOPTER_HOME, "-I", str(instance), "-w"], cwd=workdir)
    port = 5760 + 10 * instance
    target = Target("arducopter-sitl", "ardupilot", True, f"tcp:127.0.0.1:{port}", ARDUCOPTER_SYSID, 150.0,
                    proc, workdir)
    try:
        _wait_tcp(port, proc, 30.0)
    except AssertionError:
        target.stop()
        raise
    return target


def real_arducopter(tmp: Path) -> Target:
    """A started instance whose serial0 link is up; one retry, because an instance now and then
    exits silently right after its first client connects."""
    for attempt in range(2):
        target = _start_arducopter(tmp / f"try{attempt}")
        try:
            _ = target.link
            time.sleep(1.0)
            target.check_alive()
            return target
        except AssertionError:
            target.stop()
            if attempt == 1:
                raise
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------- fixtures
