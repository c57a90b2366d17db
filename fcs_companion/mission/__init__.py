"""Mission files: the YAML format, its loader and the resolution into run-time numbers."""

from fcs_companion.mission.loader import load_mission, parse_mission
from fcs_companion.mission.model import Mission
from fcs_companion.mission.resolve import ResolvedMission, VehicleSpec, resolve, with_count

__all__ = ["Mission", "ResolvedMission", "VehicleSpec", "load_mission", "parse_mission", "resolve",
           "with_count"]
