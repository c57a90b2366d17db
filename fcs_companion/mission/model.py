"""The mission file model: one validated pydantic model per section.

A mission says where the swarm flies (origin, guide paths), who flies
(formations and their vehicles), what changes in flight (events: the task
controller's updates, splits and merges) and, for the harness, how a run is
simulated. ``docs/mission-format.md`` documents every field; the JSON Schema in
``mission_files/mission.schema.json`` is generated from these classes.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    ValidationInfo,
    ValidatorFunctionWrapHandler,
    WrapValidator,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from fcs_companion.core import FcsParams
from fcs_companion.errors import ParameterError
from fcs_companion.mission import limits

__all__ = [
    "MODEL_ONLY_RULE",
    "SCHEMA_DIALECT",
    "SCHEMA_ID",
    "CompanionSection",
    "EndAction",
    "EventSelect",
    "EventSet",
    "FcsSection",
    "FieldProblem",
    "Formation",
    "GuidePathSpec",
    "Limit",
    "Mission",
    "MissionEvent",
    "Origin",
    "ParamsPatch",
    "SimSection",
    "Spawn",
    "TriggerCondition",
    "VehicleOverride",
    "Vehicles",
    "sysid_ranges",
]


def _integral(value: Any) -> Any:
    """An integral float is an integer, as JSON Schema counts it (``4.0``); a bool never is."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


def _version_not_bool(value: Any) -> Any:
    """``true`` is no version number, though Python counts it as 1."""
    if isinstance(value, bool):
        raise PydanticCustomError("literal_error", "Input should be 1")
    return value


def _within(*, le: float, ge: float | None = None, gt: float | None = None) -> Any:
    """A finite number within the bounds."""
    return Field(ge=ge, gt=gt, le=le, allow_inf_nan=False)


# Numbers are strict, as the JSON Schema says: no strings ("10"), no booleans. Every one is bounded
# (fcs_companion/mission/limits.py), so no file can ask for an absurd size. Integers also take an
# integral float such as 4.0, which JSON Schema counts as an integer.
_INTEGRAL = BeforeValidator(_integral)
Lat = Annotated[float, Strict(), _within(ge=-90, le=90)]
Lon = Annotated[float, Strict(), _within(ge=-180, le=180)]
Coord = Annotated[float, Strict(), _within(ge=-limits.MAX_OFFSET_M, le=limits.MAX_OFFSET_M)]
Altitude = Annotated[float, Strict(), _within(ge=limits.MIN_ALT_M, le=limits.MAX_ALT_M)]
Seconds = Annotated[float, Strict(), _within(ge=0, le=limits.MAX_DURATION_S)]
Period = Annotated[float, Strict(), _within(gt=0, le=limits.MAX_DURATION_S)]
Rate = Annotated[float, Strict(), _within(ge=2, le=50)]
FcmRadius = Annotated[float, Strict(), _within(gt=0, le=limits.MAX_FCM_RADIUS_M)]
Horizon = Annotated[float, Strict(), _within(gt=0, le=limits.MAX_ESCAPE_HORIZON_S)]
Weight = Annotated[float, Strict(), _within(ge=0, le=limits.MAX_WEIGHT)]
Fraction = Annotated[float, Strict(), _within(ge=0, le=1)]
Speed = Annotated[float, Strict(), _within(gt=0, le=limits.MAX_SPEED_MPS)]
Accel = Annotated[float, Strict(), _within(gt=0, le=limits.MAX_ACCEL_MPS2)]
InitialSpeed = Annotated[float, Strict(), _within(ge=0, le=limits.MAX_SPEED_MPS)]
VehicleRadius = Annotated[float, Strict(), _within(gt=0, le=limits.MAX_VEHICLE_RADIUS_M)]
SpawnSize = Annotated[float, Strict(), _within(ge=0, le=limits.MAX_SPAWN_RADIUS_M)]
Spacing = Annotated[float, Strict(),
                    _within(ge=limits.MIN_TRIGGER_SPACING_M, le=limits.MAX_TRIGGER_SPACING_M)]
Sysid = Annotated[int, Strict(), Field(ge=1, le=250), _INTEGRAL]
Count = Annotated[int, Strict(), Field(ge=0, le=limits.MAX_VEHICLES), _INTEGRAL]
SilentHold = Annotated[float, Strict(), _within(ge=0, le=limits.MAX_SILENT_HOLD_S)]
DeadReckoning = Annotated[float, Strict(), _within(ge=0, le=limits.MAX_DEAD_RECKONING_S)]
Headings = Annotated[int, Strict(), Field(ge=4, le=3600), _INTEGRAL]
TriggerIndex = Annotated[int, Strict(), Field(ge=0, le=limits.MAX_TRIGGER_POINTS - 1), _INTEGRAL]
Seed = Annotated[int, Strict(), Field(ge=0, le=limits.MAX_SEED), _INTEGRAL]
Flag = Annotated[bool, Strict()]
Text = Annotated[str, Strict()]
Name = Annotated[str, Strict(), Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]
PointNE = Annotated[tuple[Coord, Coord], Field(description="[north_m, east_m] about the origin")]
PointLatLon = tuple[Lat, Lon]
Sysids = Annotated[list[Sysid], Field(min_length=1, max_length=250, json_schema_extra={"uniqueItems": True})]
Version = Annotated[Literal[1], BeforeValidator(_version_not_bool)]
# minItems only in the schema: the model says "a guide path needs at least 2 points" itself.
_VERTICES = Field(max_length=limits.MAX_PATH_VERTICES, json_schema_extra={"minItems": 2})
VerticesNE = Annotated[list[PointNE], _VERTICES]
VerticesLatLon = Annotated[list[PointLatLon], _VERTICES]

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
"""The JSON Schema dialect of ``mission_files/mission.schema.json``."""
SCHEMA_ID = "urn:fcs-companion:mission-file:1"
"""The schema's ``$id``: mission file format version 1."""

MODEL_ONLY_RULE = "mission_rule"
"""Error type of the per-section rules that the JSON Schema cannot express (docs/mission-format.md)."""


def _rule(message: str) -> PydanticCustomError:
    """A rule that looks at several values of one section (a range's order, one-of choices):
    the model checks it, the JSON Schema cannot say it (see :data:`MODEL_ONLY_RULE`)."""
    return PydanticCustomError(MODEL_ONLY_RULE, "{rule}", {"rule": message})


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _ordered(out: tuple[float, float]) -> None:
    if out[0] > out[1]:
        raise _rule(f"range [{out[0]:g}, {out[1]:g}] has low > high; write [low, high] with low <= high")


def _limit_of(high: float) -> WrapValidator:
    """One clear error for a limit in (0, high] instead of one per member of the union."""

    def check(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
        try:
            out = handler(value)
        except ValidationError:
            raise ValueError(f"expected a number > 0 or a [low, high] pair of numbers > 0, each at most "
                             f"{high:g} (got {_short(value)})") from None
        if isinstance(out, tuple):
            _ordered(out)
        return out

    return WrapValidator(check)


def _range_of(high: float) -> WrapValidator:
    """One clear error for a [low, high] range within [0, high]."""

    def check(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
        try:
            out = handler(value)
        except ValidationError:
            raise ValueError(f"expected a [low, high] pair of numbers >= 0, each at most {high:g} "
                             f"(got {_short(value)})") from None
        _ordered(out)
        return out

    return WrapValidator(check)


Limit = float | tuple[float, float]
"""A limit: a fixed number, or a [low, high] range drawn uniformly per vehicle."""
SpeedLimit = Annotated[Speed | tuple[Speed, Speed], _limit_of(limits.MAX_SPEED_MPS)]
AccelLimit = Annotated[Accel | tuple[Accel, Accel], _limit_of(limits.MAX_ACCEL_MPS2)]
SpeedRange = Annotated[tuple[InitialSpeed, InitialSpeed], _range_of(limits.MAX_SPEED_MPS)]
FieldProblem = tuple[tuple[int | str, ...], str]
"""A problem at a field: its location (as pydantic writes it) and what is wrong."""


def _check_points(points: list[tuple[float, float]] | None) -> list[tuple[float, float]] | None:
    if points is None:
        return None
    if len(points) < 2:  # the schema's minItems
        raise ValueError(f"a guide path needs at least 2 points (got {len(points)})")
    if all(p == points[0] for p in points):
        raise _rule("the path has zero length: give at least 2 distinct points")
    return points


def _repeated(ids: list[int]) -> list[int]:
    """The ids that occur more than once, ascending."""
    seen: set[int] = set()
    dup: set[int] = set()
    for s in ids:
        (dup if s in seen else seen).add(s)
    return sorted(dup)


def _id_ranges(ids: list[int]) -> str:
    """``[1, 2, 3, 7]`` as ``1-3, 7``."""
    if not ids:
        return "none"
    out: list[str] = []
    start = prev = ids[0]
    for s in [*ids[1:], None]:
        if s is not None and s == prev + 1:
            prev = s
            continue
        out.append(str(start) if start == prev else f"{start}-{prev}")
        if s is not None:
            start = prev = s
    return ", ".join(out)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=False)


class Origin(_Model):
    """The mission origin: every north/east coordinate is metres about it."""

    lat_deg: Lat = Field(description="Latitude [deg, WGS-84]")
    lon_deg: Lon = Field(description="Longitude [deg, WGS-84]")
    alt_m: Altitude = Field(
        0.0, description="Altitude of the origin [m AMSL]; formation altitudes are above it")


class GuidePathSpec(_Model):
    """A guide path: a polyline in north/east metres or in lat/lon, cut into trigger points."""

    name: Name = Field(description="Unique name, referred to by formations and events")
    points_ne_m: VerticesNE | None = Field(
        None,
        description="Vertices [[north_m, east_m], ...] about the origin (give this or points_latlon_deg)")
    points_latlon_deg: VerticesLatLon | None = Field(
        None, description="Vertices [[lat_deg, lon_deg], ...] (give this or points_ne_m)")
    trigger_spacing_m: Spacing = Field(10.0, description="Spacing of trigger points along the path [m]")
    loop: Flag = Field(False, description="Closed track: flown lap after lap, restarting at the first point")

    _points = field_validator("points_ne_m", "points_latlon_deg")(_check_points)

    @model_validator(mode="after")
    def _one_kind_of_points(self) -> Self:
        given = [p for p in (self.points_ne_m, self.points_latlon_deg) if p is not None]
        if len(given) != 1:
            raise _rule(f"give exactly one of points_ne_m or points_latlon_deg (got "
                             f"{'both' if given else 'neither'})")
        return self


class VehicleOverride(_Model):
    """Limits of one vehicle that differ from its formation's."""

    sysid: Sysid = Field(description="MAVLink system id of the vehicle")
    vmax_mps: Speed | None = Field(None, description="Maximum speed [m/s]")
    amax_mps2: Accel | None = Field(None, description="Maximum acceleration [m/s^2]")
    radius_m: VehicleRadius | None = Field(None, description="Vehicle disc radius [m]")


class Vehicles(_Model):
    """The vehicles of a formation: explicit sysids or a count, and their limits."""

    count: Count | None = Field(
        None,
        description="Number of vehicles (sysids assigned in file order); 0: a formation that starts "
                    "empty and is filled in flight by events (the destination of a split)")
    sysids: Sysids | None = Field(None, description="Explicit MAVLink system ids, each once")
    vmax_mps: SpeedLimit = Field(
        (7.0, 10.0), description="Max speed [m/s]: a number, or [low, high] drawn per vehicle")
    amax_mps2: AccelLimit = Field(
        (7.0, 10.0), description="Max acceleration [m/s^2]: a number or [low, high]")
    radius_m: VehicleRadius = Field(1.0, description="Vehicle disc radius R_i [m]")
    overrides: list[VehicleOverride] = Field(default_factory=list, max_length=limits.MAX_VEHICLES,
                                             description="Per-vehicle limits, one entry per sysid")

    @field_validator("sysids")
    @classmethod
    def _unique(cls, v: list[int] | None) -> list[int] | None:
        dup = _repeated(v or [])
        if dup:  # the schema's uniqueItems
            raise ValueError(f"sysid(s) {', '.join(map(str, dup))} listed more than once; "
                             f"each sysid once per formation")
        return v

    @field_validator("overrides")
    @classmethod
    def _one_override_each(cls, v: list[VehicleOverride]) -> list[VehicleOverride]:
        dup = _repeated([o.sysid for o in v])
        if dup:
            raise _rule(f"sysid(s) {', '.join(map(str, dup))} overridden more than once; "
                        f"one override per vehicle")
        return v

    @model_validator(mode="after")
    def _count_or_sysids(self) -> Self:
        if (self.count is None) == (self.sysids is None):
            raise _rule(f"give exactly one of count or sysids (got "
                        f"{'neither' if self.count is None else 'both'})")
        return self

    @property
    def size(self) -> int:
        """Number of vehicles in the formation."""
        return self.count if self.sysids is None else len(self.sysids)  # type: ignore[return-value]


class Spawn(_Model):
    """Where and how a formation's vehicles start (random, seeded per vehicle)."""

    center_ne_m: PointNE = Field((0.0, 0.0), description="Centre of the spawn disc [north_m, east_m]")
    radius_m: SpawnSize = Field(40.0, description="Radius of the spawn disc [m]; positions uniform in it")
    min_spacing_m: SpawnSize = Field(
        3.0, description="Smallest distance between spawned vehicles [m] (redrawn until met)")
    speed_mps: SpeedRange = Field(
        (0.0, 3.0), description="Initial speed range [m/s]; heading uniform")
    start_s: Seconds = Field(0.0, description="Time the first vehicle appears [s]")
    join_interval_s: Seconds = Field(
        0.0, description="Later vehicles appear this many seconds apart (0: all at start_s)")


EndAction = Literal["hold", "land", "rtl", "mission"]


class Formation(_Model):
    """A formation: vehicles that align and cohere with one another and share a guide path."""

    name: Name = Field(description="Unique name, referred to by events")
    altitude_m: Altitude = Field(30.0, description="Altitude the companion holds [m above the origin]")
    guide_path: Name = Field(description="Name of the guide path the formation follows")
    end_action: EndAction = Field("hold", description="What a vehicle does after its last trigger point")
    vehicles: Vehicles = Field(description="The formation's vehicles and their limits")
    spawn: Spawn = Field(default_factory=Spawn, description="Start area and initial velocities (harness)")


class FcsSection(_Model):
    """FCM parameters (Table 1 defaults); dt is 1 / rate_hz."""

    separation_radius_m: FcmRadius = Field(50.0, description="Rs: separation radius [m] (Eq. 5, 14)")
    alignment_radius_m: FcmRadius = Field(
        75.0, description="Ra: outer edge of the alignment ring Rs < d <= Ra [m] (Eq. 10); >= Rs")
    cohesion_radius_m: FcmRadius = Field(90.0, description="Rc: cohesion radius [m] (Eq. 12)")
    trigger_radius_m: FcmRadius = Field(50.0, description="Rtp: trigger point radius [m] (Eq. 6-7)")
    escape_radius_m: FcmRadius = Field(3.0, description="Re: escape system fires below this gap [m] (Eq. 15)")
    w_separation: Weight = Field(1.2, description="ws: separation weight (Eq. 13)")
    w_guidance: Weight = Field(1.0, description="wg: guidance weight (Eq. 13)")
    w_alignment: Weight = Field(0.1, description="wa: alignment weight (Eq. 13)")
    w_cohesion: Weight = Field(0.1, description="wc: cohesion weight (Eq. 13); the four sum to > 0")
    escape_horizon_s: Horizon = Field(
        1.0, description="H: how far ahead the escape system predicts [s], whole control periods "
                         "(1 to 100 of them); one period (1 / rate_hz) is the one-tick reading")
    escape_right_preference: Fraction = Field(
        0.1, description="Preference of the escape search for headings right of the own velocity, in units "
                         "of Re (capped by how far a heading moves the vehicle by its closest approach); it "
                         "makes vehicles meeting head-on pass on opposite sides. 0: pure maximin")
    escape_headings: Headings = Field(72, description="K: candidate headings of the escape search")
    linear_separation: Flag = Field(True, description="false: ablation without linear separation (a_i = 1)")
    escape: Flag = Field(True, description="false: ablation without the escape system")
    local_interaction: Flag = Field(True, description="false: ablation without alignment and cohesion")

    def to_params(self, rate_hz: float) -> FcsParams:
        """The core's parameter object (raises ParameterError on inconsistent values)."""
        return FcsParams(dt_s=1.0 / rate_hz, **self.model_dump())


class ParamsPatch(_Model):
    """A partial FCM parameter change (only the named fields change)."""

    separation_radius_m: FcmRadius | None = Field(None, description="New value [m]; see fcs")
    alignment_radius_m: FcmRadius | None = Field(None, description="New value [m]; see fcs")
    cohesion_radius_m: FcmRadius | None = Field(None, description="New value [m]; see fcs")
    trigger_radius_m: FcmRadius | None = Field(None, description="New value [m]; see fcs")
    escape_radius_m: FcmRadius | None = Field(None, description="New value [m]; see fcs")
    escape_horizon_s: Horizon | None = Field(None, description="New value [s]; see fcs")
    w_separation: Weight | None = Field(None, description="New weight; see fcs")
    w_guidance: Weight | None = Field(None, description="New weight; see fcs")
    w_alignment: Weight | None = Field(None, description="New weight; see fcs")
    w_cohesion: Weight | None = Field(None, description="New weight; see fcs")


class EventSelect(_Model):
    """Which vehicles an event applies to (all conditions must hold)."""

    formation: Name | None = Field(None, description="Vehicles currently in this formation")
    sysids: Sysids | None = Field(None, description="Only these vehicles, each once")
    probability: Fraction = Field(
        1.0, description="Each selected vehicle takes part with this probability (seeded)")

    @field_validator("sysids")
    @classmethod
    def _unique(cls, v: list[int] | None) -> list[int] | None:
        dup = _repeated(v or [])
        if dup:  # the schema's uniqueItems
            raise ValueError(f"sysid(s) {', '.join(map(str, dup))} listed more than once; "
                             f"each sysid once per event")
        return v


class TriggerCondition(_Model):
    """Fires for a vehicle when it has triggered a given point of a guide path."""

    guide_path: Name = Field(description="The guide path the vehicle must be following")
    trigger_index: TriggerIndex = Field(description="0-based index of the trigger point")


class EventSet(_Model):
    """What an event changes for each vehicle it applies to (the task controller's update)."""

    formation: Name | None = Field(None, description="New formation")
    guide_path: Name | None = Field(None, description="New guide path (trigger state restarts)")
    vmax_mps: SpeedLimit | None = Field(None, description="New max speed: number or [low, high] redrawn")
    amax_mps2: AccelLimit | None = Field(
        None, description="New max acceleration: number or [low, high] redrawn")
    params: ParamsPatch | None = Field(None, description="FCM parameter changes")

    @model_validator(mode="after")
    def _not_empty(self) -> Self:
        if all(v is None for v in (self.formation, self.guide_path, self.vmax_mps, self.amax_mps2,
                                   self.params)):
            raise _rule("an event must set at least one of formation, guide_path, vmax_mps, "
                        "amax_mps2, params")
        return self


class MissionEvent(_Model):
    """A timed (``at_s``) or trigger-driven (``when``) change of vehicles' data."""

    name: Text | None = Field(None, max_length=64, description="Label for logs")
    at_s: Seconds | None = Field(None, description="Mission time the event fires [s]")
    when: TriggerCondition | None = Field(None, description="Fires per vehicle at a trigger point")
    select: EventSelect = Field(default_factory=EventSelect, description="Which vehicles it applies to")
    set: EventSet = Field(description="What changes")

    @model_validator(mode="after")
    def _timed_or_triggered(self) -> Self:
        if (self.at_s is None) == (self.when is None):
            raise _rule(f"give exactly one of at_s or when (got "
                        f"{'neither' if self.at_s is None else 'both'})")
        return self


class CompanionSection(_Model):
    """What the companion daemon may do on its own in real flight."""

    reengage_after_restart: Flag = Field(
        False, description="A companion that starts with its vehicle already in the air requests "
                           "OFFBOARD/GUIDED itself; false: it waits for the operator to switch")
    silent_peer_hold_s: SilentHold = Field(
        30.0, description="A peer that falls silent stays an obstacle until this long after its last "
                          "report, then it is forgotten [s]")
    silent_peer_dead_reckoning_s: DeadReckoning = Field(
        1.0, description="A silent peer is moved on by its last velocity for at most this long, then "
                         "held (the autopilot's setpoint-loss timeout: PX4 COM_OF_LOSS_T, ArduCopter "
                         "GUID_TIMEOUT) [s]")
    peer_time_base: Literal["utc", "receipt"] = Field(
        "utc", description="How old a peer's report is: utc, on the UTC its autopilot's relayed "
                           "SYSTEM_TIME gives (radio latency included; needs autopilots on GPS time); "
                           "receipt, since it was received (autopilots that disagree on UTC, such as "
                           "separate ArduCopter SITL instances)")


class SimSection(_Model):
    """How the harness simulates the mission (ignored by a daemon in real flight)."""

    duration_s: Period = Field(300.0, description="Simulated time [s]")
    warmup_s: Seconds = Field(20.0, description="Start-up transient left out of the metrics [s]")
    seed: Seed = Field(1, description="Seed of every random draw of a run")
    disturbance: Fraction = Field(
        0.0, description="Velocity noise each tick, max as a fraction of Vmax (Exp. 5)")
    param_update_period_s: Period | None = Field(
        None, description="Redraw every vehicle's Vmax/Amax in its range at this period (Exp. 5 PU)")
    window: Literal["until_first_finish", "all"] = Field(
        "until_first_finish", description="Metric window end: first vehicle finished, or the whole run")
    stop_when_finished: Flag = Field(True, description="End the run once every vehicle has finished")


class Mission(_Model):
    """A whole mission file."""

    model_config = ConfigDict(json_schema_extra={"$schema": SCHEMA_DIALECT, "$id": SCHEMA_ID})

    version: Version = Field(1, description="Format version")
    name: Name = Field(description="Mission name")
    description: Text = Field("", max_length=4000, description="Free text")
    origin: Origin = Field(description="Mission origin")
    rate_hz: Rate = Field(10.0, description="Control rate [Hz]")
    closed_swarm: Flag = Field(True, description="Peers whose sysid is not in the mission are rejected")
    fcs: FcsSection = Field(default_factory=FcsSection, description="FCM parameters (Table 1 defaults)")
    guide_paths: list[GuidePathSpec] = Field(min_length=1, max_length=limits.MAX_GUIDE_PATHS,
                                             description="Guide paths")
    formations: list[Formation] = Field(min_length=1, max_length=limits.MAX_FORMATIONS,
                                        description="Formations")
    events: list[MissionEvent] = Field(default_factory=list, max_length=limits.MAX_EVENTS,
                                       description="In-flight changes")
    companion: CompanionSection = Field(default_factory=CompanionSection,
                                        description="Companion daemon behaviour in real flight")
    sim: SimSection = Field(default_factory=SimSection, description="Harness settings")

    @model_validator(mode="after")
    def _cross_references(self, info: ValidationInfo) -> Self:
        # The loader defers these checks and reports each at its own field and line.
        if isinstance(info.context, dict) and info.context.get("defer_references"):
            return self
        problems = self.reference_problems()
        if problems:
            raise ValueError("; ".join(f"{'.'.join(map(str, loc))}: {msg}" for loc, msg in problems))
        return self

    def reference_problems(self) -> list[FieldProblem]:
        """Problems between sections: names, sysids, references and FCM parameter consistency."""
        problems: list[FieldProblem] = []
        paths = [p.name for p in self.guide_paths]
        forms = [f.name for f in self.formations]
        for section, kind, names in (("guide_paths", "guide path", paths),
                                     ("formations", "formation", forms)):
            for k, n in enumerate(names):
                if n in names[:k]:
                    problems.append(((section, k, "name"), f"duplicate {kind} name {n!r} (also "
                                     f"{section}.{names.index(n)}); names must be unique"))
        for fi, f in enumerate(self.formations):
            if f.guide_path not in paths:
                problems.append((("formations", fi, "guide_path"), f"unknown guide path {f.guide_path!r}; "
                                 f"known: {', '.join(paths)}"))
        total = sum(f.vehicles.size for f in self.formations)
        if total > limits.MAX_VEHICLES:  # before any sysid is assigned
            problems.append((("formations",), f"the formations hold {total} vehicles; a mission holds at "
                             f"most {limits.MAX_VEHICLES}"))
            return problems
        seen: dict[int, str] = {}
        for fi, (f, ids) in enumerate(zip(self.formations, self.sysids_by_formation(), strict=True)):
            members = set(ids)
            for k, s in enumerate(ids):
                if s in seen:
                    loc: tuple[int | str, ...] = (("formations", fi, "vehicles", "sysids", k)
                                                  if f.vehicles.sysids is not None
                                                  else ("formations", fi, "vehicles", "count"))
                    problems.append((loc, f"sysid {s} is already in formation {seen[s]!r}; "
                                     f"a sysid belongs to one formation only"))
                seen.setdefault(s, f.name)
            for k, o in enumerate(f.vehicles.overrides):
                if o.sysid not in members:
                    problems.append((("formations", fi, "vehicles", "overrides", k, "sysid"),
                                     f"sysid {o.sysid} is not a vehicle of formation {f.name!r} "
                                     f"(its sysids: {_id_ranges(ids)})"))
        for k, e in enumerate(self.events):
            refs: list[tuple[tuple[int | str, ...], str, str | None, list[str]]] = [
                (("select", "formation"), "formation", e.select.formation, forms),
                (("set", "formation"), "formation", e.set.formation, forms),
                (("set", "guide_path"), "guide path", e.set.guide_path, paths)]
            if e.when is not None:
                refs.append((("when", "guide_path"), "guide path", e.when.guide_path, paths))
            for where, kind, ref, known in refs:
                if ref is not None and ref not in known:
                    problems.append((("events", k, *where),
                                     f"unknown {kind} {ref!r}; known: {', '.join(known)}"))
            for j, s in enumerate(e.select.sysids or []):
                if s not in seen:
                    problems.append((("events", k, "select", "sysids", j),
                                     f"sysid {s} is in no formation "
                                     f"(mission sysids: {_id_ranges(sorted(seen))})"))
        if not seen:
            problems.append((("formations",), "the mission has no vehicles: give at least one formation "
                             "count >= 1 or sysids"))
        try:
            self.fcs.to_params(self.rate_hz)
        except ParameterError as exc:
            name = exc.name if exc.name in FcsSection.model_fields else None
            problems.append((("fcs", name) if name else ("fcs",), str(exc)))
        return problems

    def sysids_by_formation(self) -> list[list[int]]:
        """Each formation's sysids; counted formations take the next free ids in file order."""
        explicit = {s for f in self.formations for s in (f.vehicles.sysids or [])}
        nxt = 1
        out: list[list[int]] = []
        for f in self.formations:
            if f.vehicles.sysids is not None:
                out.append(list(f.vehicles.sysids))
                continue
            ids: list[int] = []
            while len(ids) < (f.vehicles.count or 0):
                if nxt not in explicit:
                    ids.append(nxt)
                nxt += 1
            out.append(ids)
        return out

    def path_index(self, name: str) -> int:
        """Index of a guide path by name (the task controller's FCS_PATH value)."""
        return [p.name for p in self.guide_paths].index(name)

    def formation_index(self, name: str) -> int:
        """Index of a formation by name (the task controller's FCS_FORM value)."""
        return [f.name for f in self.formations].index(name)


def sysid_ranges(sysids: Any, sep: str = ", ") -> str:
    """Sysids as runs for messages: ``1-3, 7`` for (1, 2, 3, 7) (``1-3,7`` with ``sep=","``)."""
    ids = sorted(set(sysids))
    parts: list[str] = []
    i = 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        parts.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    return sep.join(parts)
