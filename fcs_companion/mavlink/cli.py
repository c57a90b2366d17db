"""``fcs-companion``: the companion daemon's command line: parse, set up logging, run.

Usage::

    fcs-companion --mission FILE --sysid S --autopilot CONN --swarm CONN
                  (--signing-key FILE | --unsigned) [--gcs-sysid S[,S...]]
                  [--log-format plain|json] [--seed S] [--lockstep]

Exit codes: 0 clean stop (SIGTERM/SIGINT), 1 unusable mission or link, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import logging
import signal
import socket
import sys
import time
from collections.abc import Sequence
from typing import Any

from fcs_companion import __version__
from fcs_companion.cli_args import OneLineParser, add_verbose, add_version, int_in, positive_float, seed
from fcs_companion.errors import FcsError, LinkError, MissionError
from fcs_companion.mavlink.autopilots import ARDUPILOT_LAYOUTS
from fcs_companion.mavlink.connection import connection_arg

__all__ = ["build_parser", "main", "run", "setup_logging"]

_PROG = "fcs-companion"


def build_parser() -> argparse.ArgumentParser:
    """The ``fcs-companion`` argument parser."""
    p = OneLineParser(prog=_PROG, description="MAVLink companion daemon running the formation control module "
                                              "for one vehicle of a swarm (docs/mavlink.md).",
               epilog="CONN is a connection string as pymavlink, MAVProxy or MAVSDK take it: "
                      "udpin:0.0.0.0:14540 or udp://:14540 (listen), udpout:HOST:PORT (send), "
                      "tcpin:0.0.0.0:5760 (TCP server), tcp:HOST:5760 or tcpout://HOST:5760 (TCP client), "
                      "/dev/ttyUSB0,921600 or serial:///dev/ttyAMA0:921600 (serial), "
                      "udpbcast:ADDR:PORT (swarm broadcast), mcast:[GROUP:]PORT (multicast). "
                      "docs/mavlink.md lists every form.")
    add_version(p, _PROG)
    p.add_argument("--mission", required=True, metavar="FILE", help="mission YAML file")
    p.add_argument("--sysid", required=True, type=int_in(1, 250), metavar="S",
                   help="the vehicle's MAVLink system id (1..250, as in the mission)")
    p.add_argument("--autopilot", required=True, type=connection_arg, metavar="CONN",
                   help="link to the autopilot, e.g. serial:/dev/ttyAMA0:921600 or udpin:0.0.0.0:14540")
    p.add_argument("--swarm", required=True, type=connection_arg, metavar="CONN",
                   help="link to the other vehicles, e.g. mcast:239.255.145.50:14550 or "
                        "udpbcast:192.168.1.255:14560")
    signing = p.add_mutually_exclusive_group(required=True)
    signing.add_argument("--signing-key", metavar="FILE",
                         help="32-byte MAVLink 2 signing key (raw or 64 hex digits, a file of mode 0600): "
                              "the swarm link signs everything and rejects unsigned, wrongly signed and "
                              "replayed traffic")
    signing.add_argument("--unsigned", action="store_true",
                         help="run the swarm link unsigned: anyone who can send on it can feed false peers "
                              "(warned at every start)")
    p.add_argument("--gcs-sysid", type=_gcs_sysids, default=(255,), metavar="S[,S...]",
                   help="ground-station sysids whose parameter messages the task controller obeys "
                        "(default 255, QGroundControl's and MAVProxy's)")
    p.add_argument("--log-format", choices=("plain", "json"), default="plain", help="log record format")
    p.add_argument("--seed", type=seed, default=None, metavar="S",
                   help="seed for the per-vehicle draws (default: the mission's sim.seed)")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time from SYSTEM_TIME on the autopilot link (SITL harness)")
    p.add_argument("--no-engage", action="store_true",
                   help="never request OFFBOARD/GUIDED; wait for the operator to switch (FCS_ENGAGE=0)")
    p.add_argument("--ardupilot-setpoint", choices=ARDUPILOT_LAYOUTS, default=ARDUPILOT_LAYOUTS[0],
                   help="ArduPilot setpoint layout: velocity+accel 0x0C07 with the companion's altitude "
                        "loop (default) or accel-only 0x0C3F")
    p.add_argument("--position-timeout", type=positive_float, default=1.0, metavar="S",
                   help="own/peer positions older than this are stale [s]")
    p.add_argument("--heartbeat-timeout", type=positive_float, default=3.0, metavar="S",
                   help="autopilot heartbeat older than this: stop commanding [s]")
    p.add_argument("--prestream", type=positive_float, default=1.5, metavar="S",
                   help="setpoints streamed this long before the mode is requested [s]")
    add_verbose(p)
    return p


def _gcs_sysids(text: str) -> tuple[int, ...]:
    """``--gcs-sysid``: comma-separated sysids 1..255, at least one."""
    parts = [t.strip() for t in text.split(",") if t.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of sysids")
    return tuple(sorted({int_in(1, 255)(t) for t in parts}))


class _SysidFilter(logging.Filter):
    def __init__(self, sysid: int) -> None:
        super().__init__()
        self.sysid = sysid

    def filter(self, record: logging.LogRecord) -> bool:
        record.sysid = self.sysid
        return True


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": round(record.created, 3),
            "level": record.levelname,
            "sysid": getattr(record, "sysid", None),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


def setup_logging(sysid: int, fmt: str = "plain", verbose: bool = False) -> None:
    """Root logging to stderr, the vehicle's sysid in every record."""
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(_SysidFilter(sysid))
    if fmt == "json":
        handler.setFormatter(_JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s S%(sysid)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose else logging.INFO)


def run(args: argparse.Namespace) -> int:
    """Build the daemon from parsed arguments and serve until SIGTERM/SIGINT; returns the exit code."""
    from fcs_companion.mavlink.daemon import Daemon, DaemonConfig, SimClock, WallClock, serve
    from fcs_companion.mavlink.link import Channel, load_signing_key, open_link
    from fcs_companion.mavlink.packets import AUTOPILOT_COMPID, COMPANION_COMPID
    from fcs_companion.mavlink.sdnotify import SystemdNotifier
    from fcs_companion.mission import load_mission, resolve

    log = logging.getLogger("fcs_companion.mavlink.cli")
    mission = load_mission(args.mission)
    resolved = resolve(mission, args.seed)
    try:
        resolved.vehicle(args.sysid)
    except KeyError:
        raise MissionError([f"{args.mission}: sysid {args.sysid} is not a vehicle of mission "
                            f"{mission.name!r}"]) from None
    key = load_signing_key(args.signing_key) if args.signing_key else None
    config = DaemonConfig(sysid=args.sysid, lockstep=args.lockstep, engage=not args.no_engage,
                          position_timeout_s=args.position_timeout,
                          heartbeat_timeout_s=args.heartbeat_timeout,
                          prestream_s=args.prestream, ardupilot_layout=args.ardupilot_setpoint,
                          gcs_sysids=args.gcs_sysid)
    autopilot_link = open_link(args.autopilot)
    try:
        swarm_link = open_link(args.swarm)
    except LinkError:
        autopilot_link.close()
        raise
    autopilot = Channel(autopilot_link, args.sysid, COMPANION_COMPID)
    swarm = Channel(swarm_link, args.sysid, AUTOPILOT_COMPID, signing_key=key, link_id=1)
    clock = SimClock() if args.lockstep else WallClock()
    daemon = Daemon(resolved, config, autopilot, swarm, clock)

    stop: dict[str, Any] = {"flag": False, "signal": ""}
    wake_r, wake_w = socket.socketpair()
    wake_r.setblocking(False)
    wake_w.setblocking(False)

    def _on_signal(signum: int, _frame: object) -> None:
        stop["flag"] = True
        stop["signal"] = signal.Signals(signum).name
        with contextlib.suppress(OSError):
            wake_w.send(b"x")

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    log.info("%s %s: mission %s (seed %d), autopilot %s, swarm %s%s, ground stations %s", _PROG,
             __version__, mission.name, resolved.seed, args.autopilot, args.swarm, ", signed" if key else "",
             ",".join(map(str, args.gcs_sysid)))
    if key is None:
        log.warning("swarm link %s is UNSIGNED (--unsigned): anyone who can send on it can feed this "
                    "vehicle false peers; give --signing-key FILE to sign it", args.swarm)
    notifier = SystemdNotifier()
    if notifier.enabled:
        log.info("systemd notifications on; watchdog %s", f"pinged every {notifier.watchdog_interval_s:g} s "
                 "while the ticks are on time" if notifier.watchdog_interval_s else "off (no WatchdogSec)")
    t0 = time.monotonic()
    # Everything loaded so far (numpy, scipy, pydantic, the mission) lives as long as the
    # daemon: take it out of the cyclic collector so collections stay small and short.
    gc.collect()
    gc.freeze()
    try:
        serve(daemon, lambda: bool(stop["flag"]), wake_r.fileno(), notifier)
    finally:
        notifier.close()
        autopilot.close()
        swarm.close()
        wake_r.close()
        wake_w.close()
    log.info("stopped (%s) after %.1f s", stop["signal"] or "end", time.monotonic() - t0)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fcs-companion``; returns the process exit code."""
    args = build_parser().parse_args(argv)
    setup_logging(args.sysid, args.log_format, args.verbose)
    try:
        return run(args)
    except MissionError as exc:
        for line in exc.problems or [str(exc)]:
            print(f"{_PROG}: {line}", file=sys.stderr)
        return 1
    except LinkError as exc:
        print(f"{_PROG}: link {exc.connection}: {exc.reason}", file=sys.stderr)
        return 1
    except FcsError as exc:
        print(f"{_PROG}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
