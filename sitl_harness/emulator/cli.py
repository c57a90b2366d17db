"""``fcs-sitl vehicles``: emulated PX4 / ArduPilot vehicles on loopback, until Ctrl-C.

:func:`register` adds the subcommand to the ``fcs-sitl`` parser; :func:`run_vehicles` builds a
:class:`~sitl_harness.emulator.host.VehicleHost` from the parsed arguments and runs it on the wall clock.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType
from typing import Any

from fcs_companion.cli_args import fraction, int_in, nonneg_float, positive_float, seed
from fcs_companion.errors import ParameterError
from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator.host import PORT_SCHEMES, VehicleHost
from sitl_harness.emulator.invariants import Allowances, write_report_at_exit
from sitl_harness.emulator.response import RESPONSES
from sitl_harness.emulator.state import SpawnState, VehicleConfig

__all__ = ["register", "run_vehicles"]



def _parse_home(text: str) -> LocalFrame:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
        return LocalFrame(lat, lon, alt)
    except (ValueError, ParameterError) as exc:
        raise argparse.ArgumentTypeError(f"--home wants LAT,LON,ALT in degrees and metres: {exc}") from None


def register(subparsers: Any) -> None:
    """Add ``fcs-sitl vehicles`` to the ``fcs-sitl`` parser."""
    p = subparsers.add_parser("vehicles", help="run emulated PX4 / ArduPilot vehicles on loopback UDP",
                              description="Run N emulated autopilots (MAVLink 2 over UDP on 127.0.0.1), "
                              "like PX4's multi-vehicle SITL, until Ctrl-C.")
    p.add_argument("--count", type=int_in(1, 250), default=1, help="number of vehicles (sysids 1..N)")
    p.add_argument("--personality", choices=("px4", "ardupilot"), default="px4", help="firmware to emulate")
    p.add_argument("--home", type=_parse_home, default=LocalFrame(47.397742, 8.545594, 488.0),
                   metavar="LAT,LON,ALT",
                   help="frame origin, vehicle 1's home [deg, deg, m AMSL] (default: 47.397742,8.545594,488, "
                        "PX4 SITL's home)")
    p.add_argument("--rate-hz", type=positive_float, default=10.0, help="control/telemetry rate [Hz]")
    p.add_argument("--ports", choices=sorted(PORT_SCHEMES), default="px4",
                   help="port convention: px4 = vehicle k sends to UDP 14540+k and 14550; ardupilot = "
                        "vehicle k serves serial0 on TCP 5760+10k and sends to UDP 14550+10k "
                        "(default: px4, for either personality)")
    p.add_argument("--base-port", type=int_in(0, 65535), default=None,
                   help="vehicle k sends to UDP BASE_PORT+k, the offboard API port (0: none; "
                        "default: 14540 with --ports px4, none with --ports ardupilot)")
    p.add_argument("--gcs-port", type=int_in(0, 65535), default=None,
                   help="ground station UDP port of vehicle 0 (0: none; default 14550)")
    p.add_argument("--serial0-port", type=int_in(0, 65535), default=None,
                   help="vehicle k serves serial0 on TCP SERIAL0_PORT+10k (0: none; "
                        "default: 5760 with --ports ardupilot, none with --ports px4)")
    p.add_argument("--response", choices=RESPONSES, default="plant",
                   help="how setpoints are followed: plant = the paper's Eq. 2-3 exactly; autopilot = "
                        "the firmware's velocity loop as measured on PX4 SIH / ArduCopter SITL "
                        "(default: plant)")
    p.add_argument("--disturbance", type=fraction, default=0.0, help="velocity disturbance, fraction of Vmax")
    p.add_argument("--gps-noise", type=nonneg_float, default=0.0, help="reported position noise std [m]")
    p.add_argument("--seed", type=seed, default=0, help="random seed")
    p.add_argument("--spacing", type=nonneg_float, default=3.0,
                   help="vehicles spawn this far apart eastwards [m]")
    p.add_argument("--vmax", type=positive_float, default=10.0, help="horizontal speed limit [m/s]")
    p.add_argument("--amax", type=positive_float, default=5.0, help="horizontal acceleration limit [m/s^2]")
    p.add_argument("--takeoff-alt", type=positive_float, default=5.0,
                   help="takeoff altitude when a takeoff command gives none [m]")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="stop after this many seconds (default: run until Ctrl-C)")
    p.add_argument("--reengage-after-restart", action="store_true",
                   help="the companions' mission allows a restarted companion to take its flying vehicle "
                        "back by itself (companion.reengage_after_restart): the safety checker allows it")
    p.set_defaults(func=run_vehicles)


def _address(addr: tuple[str, int] | None) -> str:
    return f"{addr[0]}:{addr[1]}" if addr else "-"


def run_vehicles(args: argparse.Namespace) -> int:
    """``fcs-sitl vehicles``: build the host from parsed arguments and run it until stopped."""
    write_report_at_exit()
    try:
        config = VehicleConfig(vmax_mps=args.vmax, amax_mps2=args.amax, takeoff_alt_m=args.takeoff_alt,
                               rate_hz=args.rate_hz, disturbance=args.disturbance,
                               gps_pos_noise_m=args.gps_noise, response=args.response)
        spawns = [SpawnState(pos_ne_m=(0.0, k * args.spacing)) for k in range(args.count)]
        scheme = PORT_SCHEMES[args.ports]

        def port(given: int | None, default: int | None) -> int | None:
            return (given or None) if given is not None else default

        host = VehicleHost.create(args.count, args.personality, frame=args.home, config=config,
                                  spawns=spawns, seed=args.seed, base_port=port(args.base_port, scheme.api),
                                  gcs_port=port(args.gcs_port, scheme.gcs), gcs_port_step=scheme.gcs_step,
                                  serial0_port=port(args.serial0_port, scheme.serial0))
    except (ParameterError, OSError) as exc:
        print(f"fcs-sitl vehicles: {exc}", file=sys.stderr)
        return 2
    allow = Allowances(reengage_after_restart=args.reengage_after_restart)
    for veh in host.vehicles:
        veh.safety.allow = allow
    stop = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with host:
            for ep in host.endpoints:
                serial0 = f" serial0=tcp:{_address(ep.serial0)}" if ep.serial0 else ""
                print(f"vehicle sysid={ep.sysid} personality={args.personality} api={_address(ep.api)} "
                      f"gcs={_address(ep.gcs)}{serial0} local={_address(ep.bound)}", flush=True)
            host.run(stop, duration_s=args.duration)
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    print("vehicles stopped", flush=True)
    return 0

