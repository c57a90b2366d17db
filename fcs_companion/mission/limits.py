"""Every size a mission file may ask for, in one place.

The loader, the model and the geometry checks all read these numbers, and
``docs/mission-format.md`` lists them ("Limits"). Each is physical for a swarm
of multirotors flown from one local tangent plane, or keeps the cost of
reading, resolving and flying a mission small: ``fcs-mission validate`` and a
companion's start and first navigation tick stay within seconds and a few
hundred MB for any file (``tests/unit/mission/test_mission_limits.py`` runs them under
a 500 MB cap).
"""

from __future__ import annotations

__all__ = [
    "MAX_ACCEL_MPS2", "MAX_ALT_M", "MAX_DEAD_RECKONING_S", "MAX_DURATION_S", "MAX_ESCAPE_HORIZON_S",
    "MAX_EVENTS", "MAX_FCM_RADIUS_M", "MAX_FILE_BYTES",
    "MAX_FORMATIONS", "MAX_GUIDE_PATHS", "MAX_MISSION_TRIGGER_POINTS", "MAX_OFFSET_M", "MAX_PATH_LENGTH_M",
    "MAX_PATH_VERTICES", "MAX_SEED", "MAX_SILENT_HOLD_S", "MAX_SPAWN_RADIUS_M", "MAX_SPEED_MPS",
    "MAX_TRIGGER_POINTS", "MAX_TRIGGER_SPACING_M", "MAX_VEHICLES", "MAX_VEHICLE_RADIUS_M", "MAX_WEIGHT",
    "MAX_YAML_ITEMS", "MAX_YAML_NODES", "MIN_ALT_M", "MIN_TRIGGER_SPACING_M",
]

# --- the file (checked while it is read, before the YAML tree is complete)
MAX_FILE_BYTES = 4 * 1024 * 1024
"""Largest mission file read [bytes] (a mission at every other limit is well under 2 MB)."""
MAX_YAML_NODES = 100_000
"""Most YAML nodes in a document, counted as they are read and again with aliases expanded."""
MAX_YAML_ITEMS = 10_000
"""Most items in one YAML list or mapping (the longest list a mission has: a path's vertices)."""

# --- counts
MAX_GUIDE_PATHS = 100
"""Guide paths per mission."""
MAX_FORMATIONS = 100
"""Formations per mission."""
MAX_EVENTS = 1_000
"""Events per mission."""
MAX_VEHICLES = 10_000
"""Vehicles per mission, all formations together (and per counted formation)."""
MAX_PATH_VERTICES = MAX_YAML_ITEMS
"""Vertices per guide path."""
MAX_TRIGGER_POINTS = 5_000
"""Trigger points per guide path, ``ceil(length / trigger_spacing_m) + 1``, computed before any is
made. A companion's first tick on a path does work quadratic in this count (about 0.4 s of one desktop
core at 5 000, 1.4 s at 10 000): well within the 3 s after which a lost heartbeat is declared."""
MAX_MISSION_TRIGGER_POINTS = 100_000
"""Trigger points of all guide paths together (the batch engine prepares every path at start)."""

# --- geometry [m]
MAX_OFFSET_M = 100_000.0
"""Largest north or east distance of any point from the origin: vertices (lat/lon ones once
converted), spawn centres. The local tangent plane is exact to well under a metre within it."""
MAX_PATH_LENGTH_M = 1_000_000.0
"""Longest guide path."""
MIN_TRIGGER_SPACING_M = 0.1
"""Smallest trigger point spacing."""
MAX_TRIGGER_SPACING_M = 100_000.0
"""Largest trigger point spacing."""
MIN_ALT_M = -1_000.0
"""Lowest origin altitude [m AMSL] and lowest formation altitude [m above the origin]."""
MAX_ALT_M = 10_000.0
"""Highest origin altitude [m AMSL] and highest formation altitude [m above the origin]."""
MAX_FCM_RADIUS_M = 10_000.0
"""Largest FCM radius (separation, alignment, cohesion, trigger, escape)."""
MAX_ESCAPE_HORIZON_S = 50.0
"""Longest escape horizon [s]: 100 control periods at the slowest rate, 2 Hz (the FCM parameters'
check asks for 1 to 100 periods at the mission's own rate)."""
MAX_VEHICLE_RADIUS_M = 50.0
"""Largest vehicle disc radius."""
MAX_SPAWN_RADIUS_M = 10_000.0
"""Largest spawn disc radius and spawn spacing."""

# --- dynamics, time, weights
MAX_SPEED_MPS = 100.0
"""Largest Vmax and initial speed [m/s]."""
MAX_ACCEL_MPS2 = 100.0
"""Largest Amax [m/s^2]."""
MAX_DURATION_S = 86_400.0
"""Longest time of any kind: sim duration and warm-up, event times, spawn times, update periods [s]."""
MAX_SILENT_HOLD_S = 600.0
"""Longest time a silent peer stays an obstacle [s]: a phantom held longer blocks airspace for good."""
MAX_DEAD_RECKONING_S = 10.0
"""Longest time a silent peer is moved on by its last velocity [s] (autopilots' setpoint-loss
timeouts are seconds)."""
MAX_WEIGHT = 1_000.0
"""Largest FCM weight (ws, wg, wa, wc)."""
MAX_SEED = 2**32 - 1
"""Largest seed."""
