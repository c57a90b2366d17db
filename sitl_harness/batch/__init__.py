"""The batch engine: a whole mission flown in-process with the core FCM, all vehicles at once.

``engine`` flies it, ``observation`` says what each vehicle sees of the others (exact or as
GLOBAL_POSITION_INT carries it), ``events`` fires mission events and parameter updates (shared with
the swarm referee), ``results`` holds what a run produced and its metric table, ``plots`` draws it,
``cli`` is ``fcs-sitl batch``.

May import: ``fcs_companion.core``, ``fcs_companion.mission``, ``fcs_companion.geodesy`` and the
harness's ``metrics``, ``records`` and ``progress``; never MAVLink code.
"""

__all__: list[str] = []
