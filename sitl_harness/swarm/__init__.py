"""The MAVLink swarm: emulated vehicles, the radio emulator and one real ``fcs-companion`` process
per vehicle, flown in lock-step or in real time and scored like the batch engine.

May import: ``emulator``, ``radio``, ``batch``, ``metrics``, ``records``, ``progress`` and
``fcs_companion``.
"""

__all__: list[str] = []
