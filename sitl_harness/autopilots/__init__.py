"""Companion-in-the-loop flights against real autopilot SITL binaries (ArduCopter SITL, PX4 SIH) and
the emulated personalities: ``fcs-sitl autopilots``.

May import: ``emulator`` (by process only), ``swarm`` (the swarm key, the mission as companions load
it), ``radio``, ``batch`` (the reference run), ``records``, ``progress`` and ``fcs_companion``.

Modules by job:

- :mod:`~sitl_harness.autopilots.instances` - finding, starting and stopping one autopilot per vehicle;
- :mod:`~sitl_harness.autopilots.operator` - the operator's ground-station link: recording, take-off;
- :mod:`~sitl_harness.autopilots.flight` - one flight: autopilots, radio, companions, operator;
- :mod:`~sitl_harness.autopilots.figures` - the figures of a flight against their targets;
- :mod:`~sitl_harness.autopilots.report` - results.json, the plots and the Markdown page;
- :mod:`~sitl_harness.autopilots.cli` - ``fcs-sitl autopilots``.
"""

__all__: list[str] = []
