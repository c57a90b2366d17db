"""The SITL harness: emulated vehicles behind real MAVLink, the batch engine, metrics."""

__all__: list[str] = []
