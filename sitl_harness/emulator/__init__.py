"""Emulated PX4 and ArduPilot autopilots behind real MAVLink, for companions and ground stations.

May import: ``fcs_companion`` (core plant model, geodesy, MAVLink packets) and pymavlink; never the
batch engine, the swarm, the experiments or the benchmarks.
"""

__all__: list[str] = []
