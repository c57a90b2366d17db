"""The escape system's guarantees, as properties over whole encounters.

Vehicles fly the full FCM (Eq. 4-17) through the plant (Eq. 2-3), each guided
at a target far beyond the meeting point, so without the escape system they
would pass through each other. The envelopes are the ones docs/algorithm.md
states: for a horizon of S = H / dt ticks,

- two vehicles: Amax >= Vmax / 2H each, and side_i + side_j >= 1.25 * (R_i + R_j),
  where side = dt * sum(min(k * Amax * dt, Vmax) for k = 1..S) is how far a
  vehicle starting from rest can move sideways within the horizon, starting
  farther apart than Re + H * (Vmax_i + Vmax_j), at any crossing angle and
  closing speed up to Vmax_i + Vmax_j;
- n <= 12 alike vehicles converging on one point: the same with Amax >= Vmax / H (a fixed sample
  here, the random search in tests/bench/escape_crowds.py).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from fcs_companion.core import CROWD_AUTHORITY, PAIR_AUTHORITY, FcsParams, compute_accelerations, plant_step

P = FcsParams()
H = P.escape_horizon_s
RADIUS_M = 1.0  # every vehicle's disc: contact below 2 m
CONTACT_M = 2.0 * RADIUS_M


def _fly(pos, vel, vmax, amax, target, seconds, params=P) -> tuple[float, float]:
    """(closest approach of any two vehicles [m], largest commanded |A| / Amax) over the flight."""
    pos, vel = np.array(pos, float), np.array(vel, float)
    vmax, amax, target = np.asarray(vmax, float), np.asarray(amax, float), np.asarray(target, float)
    n = len(pos)
    closest, worst_a = math.inf, 0.0
    for _ in range(int(seconds / params.dt_s)):
        acc, _ = compute_accelerations(pos, vel, np.arange(n), vmax, amax, target, params)
        worst_a = max(worst_a, float((np.hypot(acc[:, 0], acc[:, 1]) / amax).max()))
        pos, vel = plant_step(pos, vel, acc, vmax, params.dt_s)
        assert (np.hypot(vel[:, 0], vel[:, 1]) <= vmax * (1 + 1e-12)).all()
        gap = pos[:, None, :] - pos[None, :, :]
        d = np.hypot(gap[..., 0], gap[..., 1])
        d[np.arange(n), np.arange(n)] = np.inf
        closest = min(closest, float(d.min()))
    return closest, worst_a


def _pair(angle_deg, speeds, vmax, amax, extra_m, params=P) -> tuple[float, float]:
    """Two vehicles on a collision course: both reach the origin at the same moment."""
    phi = math.radians(angle_deg)
    heading = np.array([[1.0, 0.0], [math.cos(phi), math.sin(phi)]])
    vel = heading * np.asarray(speeds)[:, None]
    closing = float(np.hypot(*(vel[0] - vel[1])))
    start_m = params.escape_radius_m + H * sum(vmax) + extra_m
    tau = start_m / closing
    return _fly(-vel * tau, vel, vmax, amax, heading * 5000.0, tau + 5.0, params)


def _side(vmax: float, amax: float) -> float:
    """How far a vehicle starting from rest moves sideways in the horizon's S plant ticks [m]."""
    dt = P.dt_s
    return dt * sum(min(k * amax * dt, vmax) for k in range(1, P.escape_steps + 1))


def _side_margin(vmax: tuple[float, float], amax: tuple[float, float]) -> float:
    """How far the two can move apart sideways in the horizon, in contact distances."""
    return sum(_side(v, a) for v, a in zip(vmax, amax, strict=True)) / CONTACT_M


def _in_envelope(vmax: tuple[float, float], amax: tuple[float, float],
                      authority: float = PAIR_AUTHORITY) -> bool:
    """Inside the envelope: Amax H >= ``authority`` Vmax for each vehicle, and the side margin."""
    return (all(a * H >= authority * v for v, a in zip(vmax, amax, strict=True))
            and _side_margin(vmax, amax) >= 1.25)


def _closing_speed(angle_deg: float, speeds: tuple[float, float]) -> float:
    """|V_0 - V_1| of the encounter of :func:`_pair` [m/s]."""
    phi = math.radians(angle_deg)
    return math.hypot(speeds[0] - speeds[1] * math.cos(phi), speeds[1] * math.sin(phi))


def _least_amax(vmax: float, authority: float) -> float:
    """The least Amax that puts two alike vehicles of this Vmax in the envelope of ``authority``."""
    lo, hi = 0.0, 1e4
    for _ in range(60):
        mid = (lo + hi) / 2.0
        lo, hi = (lo, mid) if _in_envelope((vmax, vmax), (mid, mid), authority) else (mid, hi)
    return hi


limits = st.tuples(st.floats(1.0, 15.0), st.floats(1.0, 15.0))
authority = st.tuples(st.floats(PAIR_AUTHORITY, 3.0), st.floats(PAIR_AUTHORITY, 3.0))  # Amax in Vmax / H


@settings(max_examples=150, deadline=None)
@given(angle=st.floats(0.0, 180.0), frac=st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0)),
       vmax=limits, authority=authority, extra=st.floats(0.0, 30.0), alike=st.booleans())
def test_two_vehicles_on_a_collision_course_never_touch(angle, frac, vmax, authority, extra, alike) -> None:
    if alike:  # the symmetric encounters in which both see the same picture
        frac, vmax, authority = (frac[0], frac[0]), (vmax[0], vmax[0]), (authority[0], authority[0])
    amax = (authority[0] * vmax[0] / H, authority[1] * vmax[1] / H)
    speeds = (frac[0] * vmax[0], frac[1] * vmax[1])
    # No collision course (same velocity), or too little room to move aside in the horizon.
    assume(_closing_speed(angle, speeds) >= 0.5 and _in_envelope(vmax, amax))
    closest, worst_a = _pair(angle, speeds, vmax, amax, extra)
    assert closest > CONTACT_M, f"closest approach {closest:.2f} m"
    assert worst_a <= 1.0 + 1e-12  # an escape never asks for more than Amax


# Pairs that touch, each outside the envelope, found by random search (tests/bench/escape_envelope.py
# --authority 0.2): a fast vehicle with little authority for its speed running up on a slow one. They
# stay here so that the envelope cannot grow to include them; when the escape system gets better and
# one of them no longer touches, this fails, and the envelope in docs/algorithm.md can be widened.
@pytest.mark.parametrize(("angle", "frac", "vmax", "amax"), [
    (8.252343715214254, (1.0, 0.0), (13.752499738443055, 2.2964997249497228),
     (2.750499947688611, 2.533179425192844)),  # Amax 0.2 Vmax / H: 1.48 m
])
def test_outside_the_envelope_a_pair_can_touch(angle, frac, vmax, amax) -> None:
    assert not _in_envelope(vmax, amax)
    closest, worst_a = _pair(angle, (frac[0] * vmax[0], frac[1] * vmax[1]), vmax, amax, 0.0)
    assert closest < CONTACT_M, f"closest approach {closest:.2f} m: the envelope can be widened"
    assert worst_a <= 1.0 + 1e-12


@pytest.mark.parametrize("angle", [90.0, 150.0, 180.0])
def test_the_right_hand_preference_ends_the_symmetric_dance(angle: float) -> None:
    # Two alike vehicles meeting head-on see mirror images of one picture. With a pure
    # maximin both pick the same heading every tick and stay on a collision course;
    # preferring the right makes them pass on opposite sides.
    args = (angle, (8.0, 8.0), (8.0, 8.0), (2.0, 2.0), 1.0)
    paper = FcsParams(escape_right_preference=0.0)
    assert _pair(*args, params=paper)[0] < CONTACT_M
    assert _pair(*args)[0] > CONTACT_M


def _converge(n: int, vmax: float, frac: float, amax: float, turn: float,
              jitter: float) -> tuple[float, float]:
    """n alike vehicles on a circle converging on its centre at ``frac`` Vmax, each guided far beyond
    it: (closest approach, largest |A| / Amax)."""
    angle = turn + 2.0 * math.pi * np.arange(n) / n + jitter * np.sin(np.arange(n))
    inward = -np.stack([np.cos(angle), np.sin(angle)], axis=1)
    start_m = P.escape_radius_m + 2.0 * H * vmax + 10.0
    speed = frac * vmax
    return _fly(-inward * start_m, inward * speed, np.full(n, vmax), np.full(n, amax), inward * 5000.0,
                start_m / speed + 10.0)


def crowd_amax(vmax: float, extra_amax: float) -> float:
    """The least Amax of the crowd envelope for alike vehicles of this Vmax, plus ``extra_amax``."""
    amax = _least_amax(vmax, CROWD_AUTHORITY) + extra_amax
    assert _in_envelope((vmax, vmax), (amax, amax), CROWD_AUTHORITY)
    return amax


# Crowds that touch outside the crowd envelope, inside the pair envelope (tests/bench/escape_crowds.py
# flown at Amax >= 0.5 Vmax / H, seeds 1 and 2: 5 of 2,300): fast vehicles at about the pair envelope's
# least Amax. They stay here so that the crowd envelope cannot grow to include them unnoticed.
@pytest.mark.parametrize(("n", "vmax", "frac", "amax", "turn", "jitter"), [
    (7, 9.512432924748731, 0.8742041590907943, 4.8844148395055065, 0.45662944275692763, 0.10763517961689292),
    (7, 9.965688030147362, 0.8120083040428068, 4.9942324768600255, 5.898889075680999, 0.12701539968638398),
    (7, 8.650913257345035, 0.8882771852002658, 4.340319186785592, 4.12995701505037, 0.15710562412908993),
])
def test_outside_the_crowd_envelope_a_crowd_can_touch(n, vmax, frac, amax, turn, jitter) -> None:
    assert _in_envelope((vmax, vmax), (amax, amax)) and not _in_envelope((vmax, vmax), (amax, amax),
                                                                         CROWD_AUTHORITY)
    closest, worst_a = _converge(n, vmax, frac, amax, turn, jitter)
    assert closest < CONTACT_M, f"closest approach {closest:.2f} m: the crowd envelope can be widened"
    assert worst_a <= 1.0 + 1e-12


# A fixed sample (derandomised: the search for crowds that touch is the bench's, and a test that
# draws anew on every CI run would be one), led by the crowds that touched while the right-hand
# preference weighed as much at a contact as far from one (docs/algorithm.md): 10 vehicles at
# 1.80 m, 5 at 1.41 m, 6 at 1.48 m, and 11 at Vmax 5 m/s.
@example(n=10, vmax=1.900390625, frac=1.0, extra_amax=0.3984375, turn=2.4140625, jitter=0.1687482103762224)
@example(n=5, vmax=1.8016600454185825, frac=0.6122326057852238, extra_amax=0.534143999707473,
         turn=2.278599641616135, jitter=0.1127685342641174)
@example(n=6, vmax=2.3212549413767887, frac=0.8370278756851892, extra_amax=0.11282372267266096,
         turn=1.0589166375333616, jitter=0.2204392834946817)
@example(n=11, vmax=5.0, frac=0.75, extra_amax=0.0, turn=0.0, jitter=0.25)
@settings(max_examples=25, deadline=None, derandomize=True)
@given(n=st.integers(3, 12), vmax=st.floats(1.25 / H, 10.0), frac=st.floats(0.3, 1.0),
       extra_amax=st.floats(0.0, 5.0), turn=st.floats(0.0, 2.0 * math.pi), jitter=st.floats(0.0, 0.3))
def test_vehicles_converging_on_one_point_do_not_touch(n, vmax, frac, extra_amax, turn, jitter) -> None:
    closest, worst_a = _converge(n, vmax, frac, crowd_amax(vmax, extra_amax), turn, jitter)
    assert closest > CONTACT_M, f"closest approach {closest:.2f} m"
    assert worst_a <= 1.0 + 1e-12
