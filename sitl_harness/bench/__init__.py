"""Benchmarks that print figures: the batch engine's and the swarm's speed and memory (``engine``),
one companion's CPU share and latency (``daemon``), and the I/O floor without the FCM
(``io_floor``).

May import: ``batch``, ``swarm``, ``records``, ``allocator`` and ``fcs_companion``.
"""

__all__: list[str] = []
