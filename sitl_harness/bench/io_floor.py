"""The least a companion must do, as ``fcs-sitl bench-daemon --floor`` measures it.

It answers every own GLOBAL_POSITION_INT with a fixed setpoint and relays the
position to the swarm link, reads and decodes everything the swarm sends
(:meth:`~fcs_companion.mavlink.link.Channel.receive_batch`, the daemon's own
reader), and sends its HEARTBEAT once a second: the same links, codec and
event loop as the companion daemon, with no peer table, no guide path and no
FCM. Its CPU share and latency, measured beside the daemon's in the same run,
are what this machine charges for the traffic alone.

Not a flight program: it never looks at the autopilot's mode and its setpoint
holds a fixed velocity. Run only against bench-daemon's fake autopilot.
"""

from __future__ import annotations

import argparse
import selectors
import signal
import sys
import time

from fcs_companion.mavlink.connection import connection_arg
from fcs_companion.mavlink.link import Channel, open_link
from fcs_companion.mavlink.packets import (
    AUTOPILOT_COMPID,
    COMPANION_COMPID,
    Setpoint,
    companion_heartbeat,
    relay_global_position,
    setpoint_message,
)

__all__ = ["main"]

_NAVIGATE = 3  # the phase number bench-daemon waits for in the companion's HEARTBEAT
_SETPOINT = Setpoint(type_mask=0x0D23, z=-20.0, vx=3.0)  # PX4 velocity + acceleration, z held


def main(argv: list[str] | None = None) -> int:
    """Serve until SIGTERM; returns the exit code."""
    ap = argparse.ArgumentParser(prog="python -m sitl_harness.bench.io_floor",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", required=True, type=connection_arg, help="autopilot connection string")
    ap.add_argument("--swarm", required=True, type=connection_arg, help="swarm connection string")
    ap.add_argument("--sysid", type=int, default=1)
    args = ap.parse_args(argv)
    autopilot = Channel(open_link(args.autopilot), args.sysid, COMPANION_COMPID)
    swarm = Channel(open_link(args.swarm), args.sysid, AUTOPILOT_COMPID)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    sel = selectors.DefaultSelector()
    fd = autopilot.link.fileno()
    if fd is None:
        raise SystemExit("io_floor needs a link with a file descriptor")
    sel.register(fd, selectors.EVENT_READ)
    t0 = time.monotonic()
    next_hb = t0
    try:
        while not stop["now"]:
            now = time.monotonic()
            if now >= next_hb:
                for ch in (autopilot, swarm):
                    ch.send(companion_heartbeat(_NAVIGATE))
                next_hb = now + 1.0
            for msg in autopilot.receive():
                if msg.get_type() == "GLOBAL_POSITION_INT":
                    ms = round((time.monotonic() - t0) * 1000.0)
                    autopilot.send(setpoint_message(args.sysid, ms, _SETPOINT))
                    swarm.send(relay_global_position(msg))
            swarm.receive_batch()  # read and decode, as the daemon does after its tick
            sel.select(max(0.0, next_hb - time.monotonic()))
    finally:
        sel.close()
        autopilot.close()
        swarm.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
