"""Benchmarks that print figures: the batch engine's and the swarm's speed and memory (``engine``),
one companion's CPU share and latency (``daemon``), the I/O floor without the FCM (``io_floor``),
and a fuzzer that counts a live companion's crashes, hangs and non-finite FCM input (``fuzz``).

May import: ``batch``, ``swarm``, ``emulator``, ``records``, ``progress``, ``allocator`` and
``fcs_companion``.
"""

__all__: list[str] = []
