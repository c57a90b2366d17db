"""QGroundControl plan files (``.plan``) from a mission: what ``fcs-mission export-plan`` writes.

The format is QGroundControl's "Plan File Format" (its developer guide): a JSON object with
``fileType: "Plan"``, a ``mission`` of ``SimpleItem`` mission items, an empty ``geoFence`` and
``rallyPoints``. Every plan starts with a takeoff to the altitude it flies, at the planned home
position (the mission origin), then one waypoint per vertex of its guide paths, in order.

Two ways to cut a mission into plans:

- :func:`formation_plans`: one plan per formation, flying its route: the guide path it starts on,
  then every path that events move its vehicles onto, in the order of the events, each once;
- :func:`export_plan`: one plan for one guide path.
"""

from __future__ import annotations

from typing import Any

from fcs_companion.errors import MissionError
from fcs_companion.geodesy import LocalFrame
from fcs_companion.mission.limits import MAX_ALT_M, MIN_ALT_M
from fcs_companion.mission.model import Formation, Mission
from fcs_companion.mission.resolve import build_path

__all__ = ["FIRMWARE_TYPES", "export_plan", "formation_plans", "routes"]

FIRMWARE_TYPES = {"px4": 12, "ardupilot": 3}
"""MAV_AUTOPILOT of a plan file's ``firmwareType``: PX4 12, ArduPilot (ArduPilotMega) 3."""

# MAVLink and QGroundControl numbers in a plan (mavlink.io common.xml; QGC's plan file format).
_MAV_CMD_NAV_WAYPOINT = 16
_MAV_CMD_NAV_TAKEOFF = 22
_MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
_MAV_TYPE_QUADROTOR = 2
_QGC_ALTITUDE_MODE_RELATIVE = 1  # QGroundControlQmlGlobal::AltitudeModeRelative
_DEG_DECIMALS = 7
"""Coordinates are written to 1e-7 deg (about 1 cm), as MAVLink's int32 degE7 carries them."""
_DEFAULT_SPEED_MPS = 8.5
"""Cruise and hover speed of a plan no formation flies: the middle of the default Vmax range."""


def routes(mission: Mission) -> dict[str, list[str]]:
    """Each formation's guide paths in the order it may fly them: the path it starts on, then
    the paths events move its vehicles onto (to the formation an event sets, else the one it
    selects, else every formation), each once."""
    out = {f.name: [f.guide_path] for f in mission.formations}
    for e in mission.events:
        path = e.set.guide_path
        if path is None:
            continue
        into = e.set.formation or e.select.formation
        for name in [into] if into is not None else list(out):
            if path not in out[name]:
                out[name].append(path)
    return out


def _flown_by(mission: Mission, path: str) -> Formation | None:
    """A formation that flies ``path``: one that starts on it, else one whose route holds it."""
    for f in mission.formations:
        if f.guide_path == path:
            return f
    for name, route in routes(mission).items():
        if path in route:
            return mission.formations[mission.formation_index(name)]
    return None


def _vertices_latlon(mission: Mission, path: str, frame: LocalFrame) -> list[tuple[float, float]]:
    """The path's vertices in degrees: lat/lon ones as given, north/east ones through the frame."""
    spec = mission.guide_paths[mission.path_index(path)]
    if spec.points_latlon_deg is not None:
        return [(float(lat), float(lon)) for lat, lon in spec.points_latlon_deg]
    ne = build_path(spec, frame).waypoints_ne_m
    geo = frame.to_geodetic([(n, e, 0.0) for n, e in ne])  # at the origin's height, as build_path reads
    return [(float(g[0]), float(g[1])) for g in geo]


def _item(command: int, jump_id: int, lat: float, lon: float, alt_m: float) -> dict[str, Any]:
    """One SimpleItem, altitude above home, keys as QGroundControl writes them."""
    return {"AMSLAltAboveTerrain": None, "Altitude": alt_m, "AltitudeMode": _QGC_ALTITUDE_MODE_RELATIVE,
            "autoContinue": True, "command": command, "doJumpId": jump_id,
            "frame": _MAV_FRAME_GLOBAL_RELATIVE_ALT,
            # takeoff: no pitch (multirotor); waypoint: no hold, autopilot acceptance and pass
            # radius. Yaw unchanged (null = NaN).
            "params": [0, 0, 0, None, round(lat, _DEG_DECIMALS), round(lon, _DEG_DECIMALS), alt_m],
            "type": "SimpleItem"}


def _plan(mission: Mission, paths: list[str], alt_m: float, speed_mps: float,
          firmware: str) -> dict[str, Any]:
    """A plan: takeoff to ``alt_m`` at home, then every vertex of ``paths`` at ``alt_m``."""
    o = mission.origin
    frame = LocalFrame(o.lat_deg, o.lon_deg, o.alt_m)
    items = [_item(_MAV_CMD_NAV_TAKEOFF, 1, o.lat_deg, o.lon_deg, alt_m)]
    for path in paths:
        for lat, lon in _vertices_latlon(mission, path, frame):
            items.append(_item(_MAV_CMD_NAV_WAYPOINT, len(items) + 1, lat, lon, alt_m))
    home = [round(o.lat_deg, _DEG_DECIMALS), round(o.lon_deg, _DEG_DECIMALS), o.alt_m]
    return {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "QGroundControl",
        "mission": {"cruiseSpeed": speed_mps, "firmwareType": FIRMWARE_TYPES[firmware],
                    "globalPlanAltitudeMode": _QGC_ALTITUDE_MODE_RELATIVE, "hoverSpeed": speed_mps,
                    "items": items, "plannedHomePosition": home, "vehicleType": _MAV_TYPE_QUADROTOR,
                    "version": 2},
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def _speed(formation: Formation | None) -> float:
    """The middle of the formation's Vmax range."""
    if formation is None:
        return _DEFAULT_SPEED_MPS
    vmax = formation.vehicles.vmax_mps
    return float(sum(vmax) / 2 if isinstance(vmax, tuple) else vmax)


def _check_firmware(firmware: str) -> None:
    if firmware not in FIRMWARE_TYPES:
        raise MissionError([f"unknown firmware {firmware!r}; use one of {', '.join(FIRMWARE_TYPES)}"])


def formation_plans(mission: Mission, *, firmware: str = "px4") -> dict[str, dict[str, Any]]:
    """One plan per formation, by name: its route (:func:`routes`) at its altitude.

    Raises:
        MissionError: unknown firmware.
    """
    _check_firmware(firmware)
    by_name = {f.name: f for f in mission.formations}
    return {name: _plan(mission, route, by_name[name].altitude_m, _speed(by_name[name]), firmware)
            for name, route in routes(mission).items()}


def export_plan(mission: Mission, path: str, *, firmware: str = "px4", alt_m: float | None = None,
                source: str = "") -> dict[str, Any]:
    """One guide path as a plan, at ``alt_m`` above home or the altitude of a formation flying it.

    Raises:
        MissionError: unknown path or firmware, or no altitude to give the waypoints.
    """
    where = f"{source}: " if source else ""
    names = [p.name for p in mission.guide_paths]
    if path not in names:
        raise MissionError([f"{where}unknown guide path {path!r}; known: {', '.join(names)}"])
    _check_firmware(firmware)
    user = _flown_by(mission, path)
    if alt_m is not None and not MIN_ALT_M <= alt_m <= MAX_ALT_M:  # NaN too
        raise MissionError([f"--alt {alt_m:g}: the altitude above home is a number in [{MIN_ALT_M:g}, "
                            f"{MAX_ALT_M:g}] m"])
    if alt_m is None:
        if user is None:
            raise MissionError([f"{where}no formation flies guide path {path!r}; "
                                f"give the altitude with --alt"])
        alt_m = user.altitude_m
    return _plan(mission, [path], alt_m, _speed(user), firmware)
