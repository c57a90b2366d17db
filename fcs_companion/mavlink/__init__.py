"""The MAVLink face of fcs-companion: links, packets, autopilot strategies, the companion daemon.

Layout (docs/mavlink.md describes the wire protocol):

- :mod:`~fcs_companion.mavlink.link` - the byte transport seam (pymavlink
  connection strings, an in-memory pair, a seeded fault wrapper) and the
  :class:`~fcs_companion.mavlink.link.Channel` that joins a MAVLink 2 codec
  (with optional signing) to a link.
- :mod:`~fcs_companion.mavlink.signing` - MAVLink 2 signing: key files, the
  signature check before any stream state, the bounded stream table.
- :mod:`~fcs_companion.mavlink.fastgpi` - the channel's frame splitter (every
  frame delimited and CRC-checked) with a struct-based GLOBAL_POSITION_INT decoder.
- :mod:`~fcs_companion.mavlink.packets` - pure encode/decode of every message
  the companion sends or reads.
- :mod:`~fcs_companion.mavlink.autopilots` - PX4 OFFBOARD and ArduPilot GUIDED
  differences as strategy classes.
- :mod:`~fcs_companion.mavlink.peers` - the peer table and its plausibility filter.
- :mod:`~fcs_companion.mavlink.params` - the task controller over the parameter protocol.
- :mod:`~fcs_companion.mavlink.daemon` - the companion daemon (phases, failsafes, event loop).

Importing this package forces MAVLink 2 (``MAVLINK20=1``) before pymavlink is loaded.
"""

from __future__ import annotations

import os

# pymavlink picks its dialect generation from this variable at import time;
# MAVLink 1 would lose the extension fields (docs/mavlink.md).
os.environ["MAVLINK20"] = "1"

__all__: list[str] = []
