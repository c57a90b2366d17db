"""Autopilot instances for companion-in-the-loop flights: the real ArduCopter SITL and PX4 SIH
binaries, or the harness's emulated PX4 / ArduPilot, one vehicle each, on loopback ports.

Every instance gives two MAVLink addresses: the companion's (PX4's offboard API link, ArduCopter's
serial1) and the operator's (PX4's ground-station link, ArduCopter's serial0, which it waits on at
boot for its first client). Real instances run in their own working directory with their console in
``console.log``, in their own process group, and die with this process.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from fcs_companion.errors import FcsError
from fcs_companion.geodesy import LocalFrame

__all__ = [
    "ARDUCOPTER_HOME",
    "PX4_HOME",
    "TARGETS",
    "AutopilotInstance",
    "AutopilotNotFoundError",
    "InstanceError",
    "Target",
    "die_with_parent",
    "find_arducopter",
    "find_px4",
    "kill_group",
    "popen",
    "port_free",
    "px4_bin_dir",
    "start_instances",
    "wait_listening",
]

ARDUCOPTER_HOME = LocalFrame(-35.363261, 149.165230, 584.0)
"""ArduPilot's SITL home (CMAC, Canberra) [deg, deg, m AMSL]."""
PX4_HOME = LocalFrame(47.397742, 8.545594, 488.0)
"""PX4's SITL home (Zurich) [deg, deg, m AMSL]."""
LOOPBACK = "127.0.0.1"


class InstanceError(FcsError, RuntimeError):
    """An autopilot instance could not be started or died."""


class AutopilotNotFoundError(InstanceError):
    """A real autopilot binary is not where the options or the environment say."""


@dataclass(frozen=True, slots=True)
class Target:
    """One kind of autopilot a flight can be flown against.

    Attributes:
        name: ``arducopter-sitl``, ``px4-sih``, ``emulated-ardupilot`` or ``emulated-px4``.
        personality: ``ardupilot`` or ``px4`` (which autopilot it is or emulates).
        real: the real binary, not the emulator.
        home: where its vehicles' homes are (the mission's origin).
        ready_timeout_s: how long after start arming may still be refused (EKF, pre-arm checks).
        peer_time_base: the mission's ``companion.peer_time_base`` for its vehicles: ``receipt`` for
            ArduCopter, whose SITL instances each start their own UTC (up to a second apart), the
            emulated personality alike so that the two fly the same companion; ``utc`` for PX4 SIH,
            whose UTC is the host's.
    """

    name: str
    personality: str
    real: bool
    home: LocalFrame
    ready_timeout_s: float
    peer_time_base: str


TARGETS = {t.name: t for t in (
    Target("arducopter-sitl", "ardupilot", True, ARDUCOPTER_HOME, 150.0, "receipt"),
    Target("px4-sih", "px4", True, PX4_HOME, 90.0, "utc"),
    Target("emulated-ardupilot", "ardupilot", False, ARDUCOPTER_HOME, 20.0, "receipt"),
    Target("emulated-px4", "px4", False, PX4_HOME, 20.0, "utc"),
)}
"""Every target by name; the emulated personality of each real one has its home."""


@dataclass
class AutopilotInstance:
    """One running autopilot (one vehicle).

    Attributes:
        target: what it is.
        sysid: its MAVLink system id.
        companion_address: the companion's ``--autopilot`` connection.
        operator_address: the ground station's pymavlink connection string.
        home_ne_m: its home about the target's home [m; north, east].
        workdir: its working directory (real ones), console output in ``console.log``.
    """

    target: Target
    sysid: int
    companion_address: str
    operator_address: str
    home_ne_m: tuple[float, float]
    proc: subprocess.Popen[bytes]
    workdir: Path | None = None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def console_tail(self, chars: int = 2000) -> str:
        """The end of the instance's console output ('' for the emulator)."""
        log = self.workdir / "console.log" if self.workdir is not None else None
        return log.read_text(errors="replace")[-chars:] if log is not None and log.exists() else ""

    def stop(self) -> None:
        kill_group(self.proc)


# ---------------------------------------------------------------------- processes and ports
def die_with_parent() -> None:  # in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def popen(argv: list[str], cwd: Path | None, env: dict[str, str] | None = None,
          log: Path | None = None) -> subprocess.Popen[bytes]:
    """A process in its own process group (PX4 runs shell scripts under it), output to ``log`` (or
    ``cwd/console.log``, or discarded), killed if this process dies."""
    log = log if log is not None else (cwd / "console.log" if cwd is not None else None)
    out = log.open("wb") if log is not None else subprocess.DEVNULL
    try:
        return subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=die_with_parent)
    finally:
        if log is not None:
            out.close()  # type: ignore[union-attr]


def kill_group(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> None:
    """``sig`` to the process group, SIGKILL after 5 s; always reaped."""
    for s, grace_s in ((sig, 5.0), (signal.SIGKILL, 10.0)):
        if proc.poll() is not None:
            break
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, s)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=grace_s)
    with contextlib.suppress(ProcessLookupError):  # what the group left behind (PX4's shell)
        os.killpg(proc.pid, signal.SIGKILL)


def port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((LOOPBACK, port))
        except OSError:
            return False
    return True


def wait_listening(port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    """Wait until something listens on TCP ``port``, without connecting (ArduCopter's serial0 takes
    its first client as the one to serve)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise InstanceError(f"process exited with {proc.returncode} before listening on TCP {port}")
        if not port_free(port, socket.SOCK_STREAM):
            return
        time.sleep(0.1)
    raise InstanceError(f"nothing listens on TCP {port} after {timeout_s:g} s")


def _home_of(home: LocalFrame, ne_m: tuple[float, float]) -> tuple[float, float, float]:
    lat, lon, alt = (float(x) for x in home.to_geodetic([ne_m[0], ne_m[1], 0.0]))
    return lat, lon, alt


# ---------------------------------------------------------------------- finding the binaries
def find_arducopter(path: str | Path | None = None) -> Path:
    """The ``arducopter`` binary: ``path``, else ``$ARDUCOPTER_SITL`` (the binary or its folder)."""
    given = path or os.environ.get("ARDUCOPTER_SITL")
    if not given:
        raise AutopilotNotFoundError("ArduCopter SITL: give --arducopter PATH or set ARDUCOPTER_SITL to an "
                                "arducopter binary (./waf configure --board sitl; ./waf copter)")
    binary = Path(given)
    binary = binary / "arducopter" if binary.is_dir() else binary
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise AutopilotNotFoundError(f"ArduCopter SITL: {binary} is not an executable file")
    return binary


def find_px4(path: str | Path | None = None) -> tuple[Path, Path]:
    """(``px4`` binary, ``etc`` folder) of a px4_sitl_default build: ``path``, else ``$PX4_SITL`` (the
    build folder holding ``bin/px4`` and ``etc/``, or the binary with ``etc`` beside its ``bin``)."""
    given = path or os.environ.get("PX4_SITL")
    if not given:
        raise AutopilotNotFoundError("PX4 SIH: give --px4 PATH or set PX4_SITL to a px4_sitl_default build "
                                "folder (bin/px4, etc/)")
    root = Path(given)
    binary = root if root.is_file() else root / "bin" / "px4"
    etc = binary.parent.parent / "etc"
    if not (binary.is_file() and os.access(binary, os.X_OK) and (etc / "init.d-posix" / "rcS").is_file()):
        raise AutopilotNotFoundError(f"PX4 SIH: no executable bin/px4 with etc/init.d-posix/rcS at {root}")
    return binary, etc


# ---------------------------------------------------------------------- real ArduCopter SITL
def _arducopter_instances(n: int) -> list[int]:
    free = [i for i in range(5, 60)
            if all(port_free(5760 + 10 * i + k, socket.SOCK_STREAM) for k in (0, 2, 3))]
    if len(free) < n:
        raise InstanceError(f"{n} ArduCopter instances wanted, {len(free)} have free TCP ports 5810..6353")
    return free[:n]


def arducopter_defaults(binary: Path, workdir: Path, sysid: int) -> list[str]:
    """Write an instance's parameter files into ``workdir``; the ``--defaults`` list naming them."""
    workdir.mkdir(parents=True, exist_ok=True)
    defaults = ["extra.parm"]
    parm = binary.parent / "copter.parm"
    if parm.is_file():
        shutil.copy2(parm, workdir / "copter.parm")
        defaults.insert(0, "copter.parm")
    # ArduCopter 4.7+ names the system id MAV_SYSID (SYSID_THISMAV is ignored).
    (workdir / "extra.parm").write_text(f"MAV_SYSID {sysid}\n")
    return defaults


def start_arducopter(binary: Path, workdir: Path, instance: int, sysid: int,
                     home_ne_m: tuple[float, float]) -> AutopilotInstance:
    """Boot one ArduCopter SITL instance at 1x; the operator is to connect to serial0 first (the
    instance waits for it), the companion to serial1."""
    defaults = arducopter_defaults(binary, workdir, sysid)
    lat, lon, alt = _home_of(ARDUCOPTER_HOME, home_ne_m)
    proc = popen([str(binary), "--model", "+", "--speedup", "1", "--defaults", ",".join(defaults),
                  "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},0", "-I", str(instance), "-w"], cwd=workdir)
    base = 5760 + 10 * instance
    inst = AutopilotInstance(TARGETS["arducopter-sitl"], sysid, f"tcp:{LOOPBACK}:{base + 2}",
                             f"tcp:{LOOPBACK}:{base}", home_ne_m, proc, workdir)
    try:
        wait_listening(base, proc, 30.0)
    except InstanceError:
        inst.stop()
        raise
    return inst


# ---------------------------------------------------------------------- real PX4 SIH
def px4_bin_dir(binary: Path, into: Path) -> Path:
    """A writable stand-in for PX4's bin folder with its ``px4-<command>`` links (the start-up scripts
    call the commands through them; a read-only or copied build may have lost them).

    ``px4`` there is a symbolic link to the binary, not a copy: a copy is a file open for writing, and
    a child that another thread forks meanwhile inherits that descriptor until it execs, so starting
    the copy fails with "Text file busy" (seen with three scenarios starting their autopilots at once).
    """
    if (into / "px4-alias.sh").exists():
        return into  # made for an earlier instance, whose shell may be reading it now: never rewrite it
    into.mkdir(parents=True, exist_ok=True)
    if not (into / "px4").exists():
        (into / "px4").symlink_to(binary.resolve())
    alias = binary.parent / "px4-alias.sh"
    if alias.is_file():
        for line in alias.read_text().splitlines():
            if line.startswith("alias ") and "='px4-" in line:
                link = into / line.split("='", 1)[1].split()[0]
                if not link.exists():
                    link.symlink_to("px4")
        # The alias file last: its presence says the folder is complete.
        shutil.copy2(alias, into / "px4-alias.sh.part")
        (into / "px4-alias.sh.part").rename(into / "px4-alias.sh")
    return into


def _px4_server_running(instance: int) -> bool:
    """Whether a PX4 of this instance number serves its command socket: its start-up scripts' commands
    (``px4-param --instance I``) would reach that one."""
    path = f"/tmp/px4-sock-{instance}"
    if not os.path.exists(path):
        return False
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        try:
            s.connect(path)
        except OSError:
            return False  # a dead instance's socket file: PX4 replaces it
    return True


def _px4_instances(n: int) -> list[int]:
    # Above instance 9 PX4 sends every offboard link to 14549: keep to 1..9.
    free = [i for i in range(1, 10) if port_free(14540 + i, socket.SOCK_DGRAM)
            and port_free(14580 + i, socket.SOCK_DGRAM) and port_free(18570 + i, socket.SOCK_DGRAM)
            and not _px4_server_running(i)]
    if len(free) < n:
        raise InstanceError(f"{n} PX4 instances wanted, {len(free)} have free UDP ports (instances 1..9)")
    return free[:n]


def start_px4(binary: Path, etc: Path, workdir: Path, instance: int,
              home_ne_m: tuple[float, float]) -> AutopilotInstance:
    """Boot one PX4 SIH instance (sysid instance + 1) at 1x, its home set through PX4_HOME_*."""
    # Absolute: PX4 runs in its working folder, where a relative path given by the caller is not.
    workdir, etc = workdir.resolve(), etc.resolve()
    bindir = px4_bin_dir(binary, workdir.parent / "px4-bin")
    workdir.mkdir(parents=True, exist_ok=True)
    lat, lon, alt = _home_of(PX4_HOME, home_ne_m)
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim",
               PX4_HOME_LAT=f"{lat:.7f}", PX4_HOME_LON=f"{lon:.7f}", PX4_HOME_ALT=f"{alt:.2f}",
               PATH=f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}")
    proc = popen([str(bindir / "px4"), "-i", str(instance), "-d", str(etc)], cwd=workdir, env=env)
    return AutopilotInstance(TARGETS["px4-sih"], instance + 1, f"udpin:{LOOPBACK}:{14540 + instance}",
                             f"udpout:{LOOPBACK}:{18570 + instance}", home_ne_m, proc, workdir)


# ---------------------------------------------------------------------- emulated
def _free_udp_block(n: int, step: int) -> int:
    from sitl_harness.swarm.companions import free_port_range

    for _ in range(100):
        base = free_port_range(1)
        if all(port_free(base + step * k, kind) for k in range(n)
               for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM)):
            return base
    raise InstanceError(f"no {n} free ports {step} apart on 127.0.0.1")


def start_emulated(target: Target, homes_ne_m: list[tuple[float, float]], vmax_mps: float,
                   amax_mps2: float, takeoff_alt_m: float, log: Path | None,
                   response: str = "plant") -> list[AutopilotInstance]:
    """One ``fcs-sitl vehicles`` process with a vehicle per home (sysids 1..n, spaced east along the
    first home's parallel: the homes must be ``(0, e0 + k * spacing)``), flying ``response``
    (docs/sitl.md, "Setpoint response")."""
    n = len(homes_ne_m)
    spacing_m = homes_ne_m[1][1] - homes_ne_m[0][1] if n > 1 else 3.0
    lat, lon, alt = _home_of(target.home, homes_ne_m[0])
    gcs = _free_udp_block(n, 10)
    ports = ["--ports", "ardupilot", "--gcs-port", str(gcs)]
    if target.personality == "px4":
        api = _free_udp_block(n, 1)
        ports += ["--base-port", str(api), "--serial0-port", "0"]
        companion = [f"udpin:{LOOPBACK}:{api + k}" for k in range(n)]
    else:
        serial0 = _free_udp_block(n, 10)
        ports += ["--base-port", "0", "--serial0-port", str(serial0)]
        companion = [f"tcp:{LOOPBACK}:{serial0 + 10 * k}" for k in range(n)]
    proc = popen([sys.executable, "-m", "sitl_harness.cli", "vehicles", "--count", str(n),
                  "--personality", target.personality, f"--home={lat:.7f},{lon:.7f},{alt:.2f}",
                  "--spacing", f"{spacing_m:g}", "--vmax", f"{vmax_mps:g}", "--amax", f"{amax_mps2:g}",
                  "--takeoff-alt", f"{takeoff_alt_m:g}", "--seed", "1", "--response", response, *ports,
                  # one stage restarts companions whose mission lets them take the vehicle back
                  "--reengage-after-restart"], cwd=None, log=log)
    insts = [AutopilotInstance(target, k + 1, companion[k], f"udpin:{LOOPBACK}:{gcs + 10 * k}", homes_ne_m[k],
                               proc, None) for k in range(n)]
    if target.personality == "ardupilot":
        for k in range(n):
            wait_listening(int(companion[k].rsplit(":", 1)[1]), proc, 30.0)
    return insts


# ---------------------------------------------------------------------- all of one flight
def start_instances(target: Target, homes_ne_m: list[tuple[float, float]], workdir: Path, *,
                    arducopter: Path | None = None, px4: tuple[Path, Path] | None = None,
                    vmax_mps: float = 6.0, amax_mps2: float = 3.0, takeoff_alt_m: float = 20.0,
                    response: str = "plant") -> list[AutopilotInstance]:
    """One autopilot per home, of ``target``'s kind, all booting at once (an emulated one flying
    ``response``)."""
    if not target.real:
        return start_emulated(target, homes_ne_m, vmax_mps, amax_mps2, takeoff_alt_m,
                              workdir / "vehicles.log", response)
    started: list[AutopilotInstance] = []
    try:
        if target.personality == "ardupilot":
            assert arducopter is not None
            for k, i in enumerate(_arducopter_instances(len(homes_ne_m))):
                started.append(start_arducopter(arducopter, workdir / f"arducopter-{i}", i, k + 1,
                                                homes_ne_m[k]))
        else:
            assert px4 is not None
            for k, i in enumerate(_px4_instances(len(homes_ne_m))):
                started.append(start_px4(px4[0], px4[1], workdir / f"px4-{i}", i, homes_ne_m[k]))
    except BaseException:
        for inst in started:
            inst.stop()
        raise
    return started
