"""The MAVLink swarm: emulated vehicles, the radio emulator and one real ``fcs-companion`` process
per vehicle, flown in lock-step or in real time and scored like the batch engine. ``run`` flies a
run (``SwarmRun``, ``run_swarm``), ``companions`` starts and supervises the companion processes,
``referee`` judges each tick (tasks, escapes, metrics), ``faults`` parses, carries out and observes
``--fault``, ``cli`` is ``fcs-sitl swarm``, ``campaign`` (with ``campaign_page``) is
``fcs-sitl campaign``, the fault campaign and its page.

May import: ``emulator``, ``radio``, ``batch``, ``metrics``, ``records``, ``progress`` and
``fcs_companion``.
"""

__all__: list[str] = []
