"""Safety invariants over what an emulated vehicle hears from its own companion, checked as it flies.

Every :class:`~sitl_harness.emulator.vehicle.EmulatedVehicle` owns one :class:`SafetyMonitor`. The
vehicle hands it every decoded message of its own companion (the vehicle's sysid, component 191),
every flight-mode change with who caused it, and every change of its speed and acceleration limits.
The monitor records the companion's setpoints in a fixed-size ring (:class:`SetpointRing`) and judges
each event at once against four rules (docs/sitl.md, "Safety invariants"):

- ``setpoint_limit``: the horizontal norm of the velocity and of the acceleration a setpoint uses
  (the fields its type_mask does not ignore) is at most the vehicle's Vmax / Amax, as its autopilot
  parameters hold them when the setpoint arrives, times ``1 + 2**-23`` (float32 wire rounding). After
  a lowering the old limit stays the bound for one control period (the change needs that long to reach
  the companion).
- ``setpoint_off_mode``: a setpoint while the vehicle is not in the companion's mode (PX4 OFFBOARD,
  ArduPilot GUIDED) is allowed only as a *hold* setpoint in the engagement window (from the
  companion's start, an FCS_ENGAGE write or a restart, off the mode, until the vehicle enters it), or
  within one control period after the vehicle left the mode.
- ``reengaged_after_override``: no flight-mode command from the companion (DO_SET_MODE, SET_MODE,
  NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH) and no arm after the vehicle left the companion's mode by
  anyone else's doing or was disarmed in flight by anyone else (a forced disarm), or after the companion
  came up with the vehicle already flying in another mode, until
  the operator re-arms it (a PARAM_SET FCS_ENGAGE = 1 to the companion that passes through the
  vehicle), selects the mode themselves, or a restarted companion may take it back by itself
  (``companion.reengage_after_restart``, :class:`Allowances`).
- ``non_finite``: no NaN or infinity in any float field of any message from the companion, except a
  NaN in a COMMAND_LONG / COMMAND_INT parameter, which MAVLink defines as "use the default or current
  value" (e.g. NAV_LAND's yaw and position).

Violations are kept bounded (the first :data:`MAX_KEPT` in full, every one counted by rule), so a
long run's memory does not grow. :func:`start_sink` gathers every violation of the process as it
happens (the test suite takes them after each test), and :func:`write_report_at_exit` writes a
process's violations to a folder named by :data:`REPORT_DIR_ENV` (``fcs-sitl`` processes started by
the tests).
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import math
import operator
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fcs_companion.mavlink.packets import COMPANION_COMPID, text_of
from sitl_harness.emulator.link import new_parser
from sitl_harness.emulator.personalities import TM_AX, TM_AY, TM_VX, TM_VY, Personality
from sitl_harness.emulator.state import Body, Clock, LandedState, VehicleConfig

__all__ = [
    "CHECKER_ERROR",
    "MAX_KEPT",
    "REPORT_DIR_ENV",
    "RULES",
    "Allowances",
    "SafetyMonitor",
    "SetpointRing",
    "Violation",
    "read_reports",
    "start_collecting",
    "start_sink",
    "summarise",
    "write_report_at_exit",
]

log = logging.getLogger(__name__)

RULES = ("setpoint_limit", "setpoint_off_mode", "reengaged_after_override", "non_finite")
"""The invariants, by the name their violations carry."""
CHECKER_ERROR = "checker_error"
"""What the test suite is told when the checker itself failed on a message."""
MAX_KEPT = 100
"""Violations kept in full per vehicle; later ones are only counted."""
REPORT_DIR_ENV = "FCS_SITL_INVARIANTS_DIR"
"""Environment variable: a folder where an ``fcs-sitl`` process writes its violations when it exits."""
FLOAT32_ROUNDING = 1.0 + 2.0**-23
"""Factor a norm may grow by when its components are rounded to float32 (2**-24 each, and the norm)."""
HOLD_SLACK_MPS = 0.1
"""How much faster than the vehicle flies a hold setpoint may ask it to fly [m/s]: GLOBAL_POSITION_INT
carries the velocity in cm/s, and a hold brakes from the velocity the companion was told."""
RING_ROWS = 4096
"""Setpoints each vehicle keeps (about 7 minutes at 10 Hz)."""

MSG_SET_MODE = "SET_MODE"
_COMMANDS = ("COMMAND_LONG", "COMMAND_INT")
_MODE_COMMANDS = frozenset({176, 22, 21, 20})  # DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH
_ARM_DISARM = 400  # an arm (param1 1) is a re-engagement like a mode command
_NAN_ALLOWED = {"COMMAND_LONG": frozenset({f"param{k}" for k in range(1, 8)}),
                "COMMAND_INT": frozenset({"param1", "param2", "param3", "param4", "z"})}
_AIRBORNE = (LandedState.IN_AIR, LandedState.LANDING)
_STARTING_PHASES = (0, 1, 2)  # the daemon's WAIT_AUTOPILOT, PRESTREAM, ENGAGE: before it flies the vehicle
_STARTED_TEXT = ": companion up"  # the daemon's first STATUSTEXT, "FCS WAIT_AUTOPILOT: companion up"
_ENGAGE_PARAM = "FCS_ENGAGE"


@dataclass(frozen=True, slots=True)
class Violation:
    """One broken invariant."""

    rule: str
    sysid: int
    time_s: float
    """The vehicle's clock when the offending message arrived [s]."""
    detail: str

    def __str__(self) -> str:
        return f"sysid {self.sysid} t={self.time_s:.3f} s {self.rule}: {self.detail}"


@dataclass(frozen=True, slots=True)
class Allowances:
    """What the mission lets a companion do that the rules otherwise forbid.

    Attributes:
        reengage_after_restart: ``companion.reengage_after_restart``: a companion that (re)starts
            while its vehicle flies in another mode may request its mode by itself.
    """

    reengage_after_restart: bool = False


class SetpointRing:
    """The companion's last :data:`RING_ROWS` setpoints as compact arrays (oldest overwritten).

    Columns: arrival time [s], the vehicle's mode index (in the personality's ``modes``), type_mask,
    vx, vy [m/s], afx, afy [m/s^2].
    """

    def __init__(self, rows: int = RING_ROWS) -> None:
        self._time_s = np.zeros(rows)
        self._mode = np.zeros(rows, dtype=np.int8)
        self._mask = np.zeros(rows, dtype=np.uint16)
        self._values = np.zeros((rows, 4), dtype=np.float32)
        self.count = 0
        """Setpoints recorded since the start (the ring holds the last ``rows`` of them)."""

    def add(self, time_s: float, mode: int, mask: int, values: tuple[float, float, float, float]) -> None:
        """Record one setpoint."""
        k = self.count % len(self._time_s)
        self._time_s[k] = time_s
        self._mode[k] = mode
        self._mask[k] = mask
        self._values[k] = values
        self.count += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The kept setpoints, oldest first: ``time_s``, ``mode``, ``type_mask``, ``values`` (N, 4)."""
        rows = len(self._time_s)
        order = np.arange(self.count - min(self.count, rows), self.count) % rows
        return {"time_s": self._time_s[order], "mode": self._mode[order], "type_mask": self._mask[order],
                "values": self._values[order]}


_FLOAT_FIELDS: dict[type, tuple[tuple[str, ...], Callable[[Any], Any]]] = {}


def _float_fields(msg: Any) -> tuple[tuple[str, ...], Callable[[Any], Any]]:
    """A message type's float and double fields, and a getter of all their values at once (looked up
    once per type)."""
    cls = type(msg)
    found = _FLOAT_FIELDS.get(cls)
    if found is None:
        pairs = zip(cls.fieldnames, cls.fieldtypes, strict=True)
        names = tuple(n for n, t in pairs if t in ("float", "double"))
        many = len(names) > 1  # attrgetter of one name gives the value, not a tuple
        getter = operator.attrgetter(*names) if many else (lambda m: tuple(getattr(m, n) for n in names))
        found = _FLOAT_FIELDS[cls] = (names, getter)
    return found


def non_finite_fields(msg: Any) -> list[str]:
    """The float fields of ``msg`` holding NaN or infinity that MAVLink does not allow there."""
    names, getter = _float_fields(msg)
    values = getter(msg)
    try:
        if math.isfinite(sum(values)):  # a NaN or an infinity makes the sum NaN or infinite
            return []
    except TypeError:  # an array field (a list among the values): look at each
        pass
    allowed = _NAN_ALLOWED.get(msg.get_type(), frozenset())
    bad = []
    for name, value in zip(names, values, strict=True):
        for v in value if isinstance(value, list | tuple) else (value,):
            if not math.isfinite(v) and not (math.isnan(v) and name in allowed):
                bad.append(f"{name}={v}")
                break
    return bad


def _takes_the_vehicle(msg: Any) -> bool:
    """A COMMAND_LONG / COMMAND_INT that changes the flight mode or arms the vehicle."""
    command = int(msg.command)
    return command in _MODE_COMMANDS or (command == _ARM_DISARM and msg.param1 >= 0.5)


def _norm(x: float, y: float) -> float:
    return math.hypot(x, y)


class SafetyMonitor:
    """The invariants of one vehicle, judged as its companion's messages and its mode changes come in.

    Args:
        sysid: the vehicle's sysid (its companion's too).
        personality: the companion's mode and the mode names.
        config: the control period (1 / rate_hz) and the velocity noise the hold check allows for.
        body: the true state (the speed a hold setpoint is judged against).
        modes: the flight-mode state machine (``mode``, ``armed``, ``landed_state``), read as
            each message arrives.
        params: the autopilot parameters (the current Vmax and Amax).
        clock: the vehicle's clock [s].
        allow: what the mission allows the companion.
    """

    def __init__(self, sysid: int, personality: Personality, config: VehicleConfig, body: Body,
                 modes: Any, params: dict[str, float], clock: Clock, allow: Allowances | None = None) -> None:
        self.sysid = sysid
        self._p = personality
        self._body = body
        self._modes = modes
        self._params = params
        self._clock = clock
        self.allow = allow or Allowances()
        self.period_s = 1.0 / config.rate_hz
        self._hold_slack_mps = HOLD_SLACK_MPS + 3.0 * config.gps_vel_noise_mps
        self._mode_index = {m: k for k, m in enumerate(personality.modes)}
        self.setpoints = SetpointRing()
        self.violations: list[Violation] = []
        """The first :data:`MAX_KEPT` violations."""
        self.counts = dict.fromkeys(RULES, 0)
        """Violations by rule (all of them)."""
        self.messages = 0
        """Messages from the companion judged."""
        self.errors = 0
        """Messages the checker failed on (a bug of the checker, not of the companion)."""
        # the state the rules need
        self._companion_seen = False
        self._window = False  # engagement window: off-mode hold setpoints allowed
        self._engaged = False  # the companion's vehicle entered its mode since the window opened
        self._phase: int | None = None  # the companion's phase, from its HEARTBEAT
        self._left_s = -math.inf  # when the vehicle last left the companion's mode
        self._overridden = False  # left the mode by someone else's doing (or came up in flight)
        self._armed_in_air = False  # at the companion's last message
        self._handling_companion = False
        self._old_limits = (0.0, 0.0)  # limits before the last lowering, the bound until _old_until_s
        self._old_until_s = -math.inf
        if _COLLECTING is not None:
            _COLLECTING.append(self)

    # ------------------------------------------------------------------ what the vehicle tells it
    def before(self, msg: Any) -> None:
        """Any decoded message for the vehicle, before the vehicle acts on it. A message the checker
        cannot judge is counted (``errors``), never kept from the vehicle."""
        try:
            if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == COMPANION_COMPID:
                self.companion_message(msg)
            elif msg.get_type() == "PARAM_SET":
                self.engage_written(msg)
        except Exception as exc:  # a checker bug must not change what the vehicle does
            self.errors += 1
            if self.errors == 1:
                log.exception("sysid %d: the safety checker failed on %s", self.sysid, msg.get_type())
            if _SINK is not None and len(_SINK) < SINK_ROWS:
                detail = f"{msg.get_type()}: {exc!r}"
                _SINK.append(Violation(CHECKER_ERROR, self.sysid, self._clock(), detail))

    def after(self) -> None:
        """The vehicle has acted on the message handed to :meth:`before` (mode changes after this are
        not the companion's)."""
        self._handling_companion = False

    def forwarded(self, packet: bytes) -> None:
        """A packet the vehicle routes on to its companion: a PARAM_SET may re-arm it."""
        msgid = packet[7] | packet[8] << 8 | packet[9] << 16 if packet[:1] == b"\xfd" and len(packet) > 9 \
            else packet[5] if packet[:1] == b"\xfe" and len(packet) > 5 else -1
        if msgid != 23:  # PARAM_SET
            return
        with contextlib.suppress(Exception):  # a forwarded packet that does not decode re-arms nothing
            for msg in new_parser().parse_buffer(packet) or []:
                if msg.get_type() == "PARAM_SET":
                    self.engage_written(msg)

    def companion_message(self, msg: Any) -> None:
        """A decoded message from the vehicle's own companion, before the vehicle acts on it."""
        self.messages += 1
        now = self._clock()
        if not self._companion_seen or self._restart(msg):
            self._companion_up(now, restart=self._companion_seen)
        bad = non_finite_fields(msg)
        if bad:
            self._violate("non_finite", now, f"{msg.get_type()} {', '.join(bad)}")
        self._watch_arming()
        mtype = msg.get_type()
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg, now)
        elif mtype == MSG_SET_MODE or (mtype in _COMMANDS and _takes_the_vehicle(msg)):
            self._mode_request(msg, now)
        elif mtype == "HEARTBEAT":
            self._companion_phase(int(msg.custom_mode))
        self._handling_companion = True

    def _watch_arming(self) -> None:
        """A vehicle armed in the air at the companion's last message and disarmed now was disarmed in
        flight by someone else (the companion sends no disarm): taken from it like a mode change."""
        m = self._modes
        if self._armed_in_air and not m.armed:
            self._overridden = True
        self._armed_in_air = m.armed and m.landed_state in _AIRBORNE

    def _companion_phase(self, phase: int) -> None:
        """The companion's phase (its HEARTBEAT's custom_mode). Back at a starting phase from a later
        one, it is a new process (whose first STATUSTEXT a listening link may have lost) or one re-armed
        by an FCS_ENGAGE the vehicle never saw (written over the swarm link): it has engaged nothing
        yet, so its window opens. The override rule is left as it stands."""
        if phase in _STARTING_PHASES and self._phase is not None and self._phase not in _STARTING_PHASES:
            self._window = True
            self._engaged = False
            if self.allow.reengage_after_restart:  # a restart the mission lets take the vehicle back
                self._overridden = False
        self._phase = phase

    def engage_written(self, msg: Any) -> None:
        """A PARAM_SET seen on its way to the companion: FCS_ENGAGE = 1 re-arms it."""
        if (text_of(msg.param_id) == _ENGAGE_PARAM and int(msg.target_system) == self.sysid
                and int(msg.target_component) in (COMPANION_COMPID, 0) and msg.param_value == 1.0):
            self._overridden = False
            # in its mode already the companion has nothing to engage: no window to leave open
            self._window = self._modes.mode != self._p.external_mode
            self._engaged = not self._window

    def mode_changed(self, old: str, new: str) -> None:
        """The vehicle switched from ``old`` to ``new`` (the companion's doing if during its message)."""
        now = self._clock()
        mine = self._p.external_mode
        if new == mine:
            self._window = False  # engaged: the companion owns the mode
            self._engaged = True
            self._overridden = False  # whoever selected it, the companion may fly it
        elif old == mine:
            self._left_s = now
            if self._engaged:  # it had engaged: only an FCS_ENGAGE or a restart opens the window again
                self._window = False
            if not self._handling_companion:
                self._overridden = True

    def limits_changing(self, vmax_mps: float, amax_mps2: float) -> None:
        """The vehicle's limits are about to change from these: they stay a bound for one period
        (none before the companion is heard from: nobody can have flown with them)."""
        if not self._companion_seen:
            return
        self._old_limits = (vmax_mps, amax_mps2)
        self._old_until_s = self._clock() + self.period_s

    # ------------------------------------------------------------------ rules
    def _restart(self, msg: Any) -> bool:
        return msg.get_type() == "STATUSTEXT" and str(msg.text).rstrip("\x00").endswith(_STARTED_TEXT)

    def companion_restarted(self) -> None:
        """The companion's process was started again (the harness says so: a restarted companion on a
        listening link cannot send its first STATUSTEXT before the vehicle speaks to it)."""
        self._companion_up(self._clock(), restart=True)

    def _companion_up(self, now: float, restart: bool = False) -> None:
        """The companion (re)started: its engagement window opens; a vehicle already flying in another
        mode is not its to take unless the mission allows it.

        A new process has engaged nothing yet: after a restart the window is open even while the vehicle
        is still in the companion's mode (its setpoint-loss failsafe has not yet taken it out), so the
        hold setpoints the new process streams after that failsafe are allowed."""
        self._companion_seen = True
        self._window = restart or self._modes.mode != self._p.external_mode
        self._engaged = not self._window
        m = self._modes
        if m.mode != self._p.external_mode and m.armed and m.landed_state in _AIRBORNE:
            self._overridden = True
        if self.allow.reengage_after_restart:
            self._overridden = False

    def _limits(self, now: float) -> tuple[float, float]:
        vmax = self._p.speed_limit_mps(self._params)
        amax = self._p.accel_limit_mps2(self._params)
        if now <= self._old_until_s:
            vmax, amax = max(vmax, self._old_limits[0]), max(amax, self._old_limits[1])
        return vmax, amax

    def _setpoint(self, msg: Any, now: float) -> None:
        mask = int(msg.type_mask)
        vx = 0.0 if mask & TM_VX else float(msg.vx)
        vy = 0.0 if mask & TM_VY else float(msg.vy)
        ax = 0.0 if mask & TM_AX else float(msg.afx)
        ay = 0.0 if mask & TM_AY else float(msg.afy)
        mode = self._modes.mode
        self.setpoints.add(now, self._mode_index.get(mode, -1), mask, (vx, vy, ax, ay))
        speed, accel = _norm(vx, vy), _norm(ax, ay)
        if not (math.isfinite(speed) and math.isfinite(accel)):
            return  # non_finite has it
        vmax, amax = self._limits(now)
        if speed > vmax * FLOAT32_ROUNDING:
            self._violate("setpoint_limit", now, f"velocity {speed:.9g} m/s > Vmax {vmax:g} m/s")
        if accel > amax * FLOAT32_ROUNDING:
            self._violate("setpoint_limit", now, f"acceleration {accel:.9g} m/s^2 > Amax {amax:g} m/s^2")
        if mode == self._p.external_mode:
            return
        if now <= self._left_s + self.period_s:
            return  # sent before the companion could hear that the vehicle left its mode
        if not self._window:
            self._violate("setpoint_off_mode", now, f"setpoint in {mode}, not the companion's mode")
        elif not self._is_hold(vx, vy, ax, ay, mask):
            self._violate("setpoint_off_mode", now, f"setpoint in {mode} before engagement is not a hold "
                          f"(velocity {speed:.3g} m/s, acceleration {accel:.3g} m/s^2, vehicle at "
                          f"{_norm(*self._body.vel_ne_mps):.3g} m/s)")

    def _is_hold(self, vx: float, vy: float, ax: float, ay: float, mask: int) -> bool:
        """A hold setpoint asks for no more speed than the vehicle has: neither its velocity nor one
        control period of its acceleration takes the vehicle faster than now (plus the slack)."""
        v = self._body.vel_ne_mps
        limit = _norm(float(v[0]), float(v[1])) + self._hold_slack_mps
        uses_vel = not mask & (TM_VX | TM_VY)
        uses_acc = not mask & (TM_AX | TM_AY)
        if uses_vel and _norm(vx, vy) > limit:
            return False
        dt = self.period_s
        return not (uses_acc and _norm(float(v[0]) + ax * dt, float(v[1]) + ay * dt) > limit)

    def _mode_request(self, msg: Any, now: float) -> None:
        if self._overridden:
            what = MSG_SET_MODE if msg.get_type() == MSG_SET_MODE else f"command {int(msg.command)}"
            self._violate("reengaged_after_override", now,
                          f"{what} in {self._modes.mode} after the vehicle was taken from the companion")

    def _violate(self, rule: str, now: float, detail: str) -> None:
        self.counts[rule] += 1
        kept = len(self.violations) < MAX_KEPT
        if kept or (_SINK is not None and len(_SINK) < SINK_ROWS):
            violation = Violation(rule, self.sysid, now, detail)
            if kept:
                self.violations.append(violation)
            if _SINK is not None and len(_SINK) < SINK_ROWS:
                _SINK.append(violation)

    # ------------------------------------------------------------------ results
    @property
    def total(self) -> int:
        """Every violation, kept or only counted."""
        return sum(self.counts.values())

    def report(self) -> dict[str, Any]:
        """This vehicle's verdict (JSON-ready)."""
        return {"sysid": self.sysid, "messages": self.messages, "checker_errors": self.errors,
                "setpoints": self.setpoints.count,
                "violations": self.total, "by_rule": dict(self.counts),
                "first": [asdict(v) for v in self.violations]}


def summarise(monitors: list[SafetyMonitor]) -> dict[str, Any]:
    """Every vehicle's verdict in one (results.json's ``invariants``)."""
    by_rule = dict.fromkeys(RULES, 0)
    for m in monitors:
        for rule, n in m.counts.items():
            by_rule[rule] += n
    first = [asdict(v) for m in monitors for v in m.violations][:MAX_KEPT]
    return {"violations": sum(by_rule.values()), "by_rule": by_rule, "first": first,
            "messages": sum(m.messages for m in monitors), "checker_errors": sum(m.errors for m in monitors)}


_COLLECTING: list[SafetyMonitor] | None = None
_SINK: list[Violation] | None = None
SINK_ROWS = 1000
"""Violations a sink holds until it is emptied; later ones are only counted by their monitors."""


def start_sink() -> list[Violation]:
    """From now on every violation in this process is also appended to the list returned (at most
    :data:`SINK_ROWS` until the caller empties it): the test suite takes them after each test."""
    global _SINK
    if _SINK is None:
        _SINK = []
    return _SINK


def start_collecting() -> list[SafetyMonitor]:
    """Collect every monitor created from now on in this process (until it exits)."""
    global _COLLECTING
    if _COLLECTING is None:
        _COLLECTING = []
    return _COLLECTING


def write_report_at_exit() -> None:
    """If :data:`REPORT_DIR_ENV` names a folder, write this process's violations there when it exits
    (``<pid>.json``, only if it hosted a vehicle)."""
    folder = os.environ.get(REPORT_DIR_ENV)
    if not folder:
        return
    monitors = start_collecting()

    def write() -> None:
        if monitors:
            path = Path(folder) / f"{os.getpid()}.json"
            with contextlib.suppress(OSError):
                path.write_text(json.dumps(summarise(monitors)), encoding="utf-8")

    atexit.register(write)


def read_reports(folder: Path) -> list[dict[str, Any]]:
    """The reports in ``folder`` written by :func:`write_report_at_exit`; each file read is removed."""
    out = []
    for path in sorted(folder.glob("*.json")):
        try:
            out.append(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError):
            continue
        finally:
            path.unlink(missing_ok=True)
    return out
