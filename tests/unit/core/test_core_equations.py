"""Each equation of the FCM (docs/algorithm.md, Eq. 2-17) against hand-worked numbers.

Expected values are worked out by hand in the comments and written as literals
or as plain arithmetic on those literals, never by calling the implementation.
Terms are isolated by zeroing the other weights of Eq. 13; with one weight w
left the command is ``Amax * w * hat(F) / w = Amax * hat(F)``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fcs_companion.core import FcsParams, GuidePath, compute_accelerations, plant_step
from fcs_companion.errors import ParameterError

NAN2 = (math.nan, math.nan)


def only(term: str, **extra: object) -> FcsParams:
    """Parameters that keep a single term of Eq. 13 (a_i = 1, no escape)."""
    weights = {"w_separation": 0.0, "w_guidance": 0.0, "w_alignment": 0.0, "w_cohesion": 0.0}
    weights[f"w_{term}"] = 1.0
    kw: dict[str, object] = {"linear_separation": False, "escape": False, **weights}
    kw.update(extra)
    return FcsParams(**kw)  # type: ignore[arg-type]


def run(pos, vel, formation, params, amax=8.0, vmax=10.0, target=None, rows=None):
    pos = np.asarray(pos, dtype=float)
    n = len(pos)
    tgt = np.full((n, 2), np.nan) if target is None else np.asarray(target, dtype=float)
    return compute_accelerations(pos, np.asarray(vel, dtype=float), np.asarray(formation),
                                 np.broadcast_to(np.asarray(vmax, float), (n,)).copy(),
                                 np.broadcast_to(np.asarray(amax, float), (n,)).copy(),
                                 tgt, params, rows)


# --------------------------------------------------------------------------- Eq. 4-5 separation


def test_separation_is_mean_of_offsets_over_distance_squared() -> None:
    pos = [(0, 0),      # vehicle i
           (10, 0),     # d = 10: (P_i - P_j)/d^2 = (-10, 0)/100 = (-0.1, 0)
           (0, 20),     # d = 20, other formation: (0, -20)/400 = (0, -0.05)
           (60, 0),     # d = 60 > Rs: not in S_i
           (0, 0)]      # d = 0: excluded (no direction)
    form = [0, 0, 1, 0, 0]
    acc, esc = run(pos, np.zeros((5, 2)), form, only("separation"), amax=8.0, rows=[0])
    # mean = (-0.05, -0.025) -> direction (-2, -1)/sqrt(5); a plain (P_i-P_j)/d would
    # give (-1, -1)/sqrt(2) and including the 60 m vehicle would give (-0.1167, -0.05).
    np.testing.assert_allclose(acc[0], 8.0 * np.array([-2.0, -1.0]) / math.sqrt(5.0), atol=1e-12)
    assert not esc[0]


def test_separation_includes_exactly_rs_and_is_zero_without_neighbours() -> None:
    # One vehicle at exactly d = Rs = 50 north of i: in S_i, push (-50, 0)/2500 -> (-1, 0).
    acc, _ = run([(0, 0), (50, 0)], np.zeros((2, 2)), [0, 1], only("separation"), amax=7.0)
    np.testing.assert_allclose(acc, [[-7.0, 0.0], [7.0, 0.0]], atol=1e-12)
    # 50.5 m apart: outside Rs, S_i empty, zero term (no NaN).
    acc, _ = run([(0, 0), (50.5, 0)], np.zeros((2, 2)), [0, 1], only("separation"))
    assert np.array_equal(acc, np.zeros((2, 2)))


# --------------------------------------------------------------------------- Eq. 8 guidance


def test_guidance_points_at_the_trigger_point() -> None:
    # Fg = (6, 8) - (3, 4) = (3, 4), |Fg| = 5 -> hat = (0.6, 0.8); Amax 9 -> (5.4, 7.2).
    # Vehicle 1 sits on its target (Fg = 0) and vehicle 2 has none (NaN): zero terms.
    acc, _ = run([(3, 4), (500, 500), (-500, 500)], np.zeros((3, 2)), [0, 0, 0], only("guidance"),
                 amax=9.0, target=[(6, 8), (500, 500), NAN2])
    np.testing.assert_allclose(acc, [[5.4, 7.2], [0.0, 0.0], [0.0, 0.0]], atol=1e-12)


# --------------------------------------------------------------------------- Eq. 9-10 alignment


def test_alignment_ring_same_formation_only() -> None:
    pos = [(0, 0),      # i, V_i = (1, 0)
           (60, 0),     # ring, same formation, V = (3, 2)
           (0, -70),    # ring, same formation, V = (1, 4)
           (0, 75),     # exactly Ra: in the ring, V = (2, 0)
           (-50, 0),    # exactly Rs: not in the ring (Rs < d), V = (30, -40)
           (40, 0),     # inside Rs: not in the ring, V = (100, 100)
           (0, 65),     # ring distance but other formation, V = (-50, 7)
           (80, 0)]     # beyond Ra, V = (9, -9)
    vel = [(1, 0), (3, 2), (1, 4), (2, 0), (30, -40), (100, 100), (-50, 7), (9, -9)]
    form = [0, 0, 0, 0, 0, 0, 1, 0]
    acc, _ = run(pos, vel, form, only("alignment"), amax=10.0, rows=[0])
    # mean V over L_i = ((3+1+2)/3, (2+4+0)/3) = (2, 2); minus V_i = (1, 2) -> (1, 2)/sqrt(5).
    np.testing.assert_allclose(acc[0], 10.0 * np.array([1.0, 2.0]) / math.sqrt(5.0), atol=1e-12)


def test_alignment_empty_ring_gives_zero_not_minus_own_velocity() -> None:
    # Only a vehicle inside Rs and one of another formation in the ring: L_i is empty,
    # so Fa = 0 (not -V_i = (-5, -5)).
    acc, _ = run([(0, 0), (40, 0), (0, 60)], [(5, 5), (1, 1), (2, 2)], [0, 0, 1], only("alignment"),
                 rows=[0])
    assert np.array_equal(acc, np.zeros((1, 2)))


# --------------------------------------------------------------------------- Eq. 11-12 cohesion


def test_cohesion_mean_offset_minus_own_velocity() -> None:
    pos = [(0, 0),      # i, V_i = (0, 1)
           (10, 0),     # same formation, d = 10
           (0, 30),     # same formation, d = 30
           (90, 0),     # same formation, exactly Rc: included
           (0, -20),    # other formation: excluded
           (95, 0),     # same formation beyond Rc: excluded
           (0, 0)]      # same formation, d = 0: excluded
    vel = [(0, 1)] + [(0, 0)] * 6
    form = [0, 0, 0, 0, 1, 0, 0]
    acc, _ = run(pos, vel, form, only("cohesion"), amax=8.0, rows=[0])
    # mean(P_j - P_i) = ((10+0+90)/3, (0+30+0)/3) = (100/3, 10); minus V_i -> (100/3, 9).
    # (Counting the coincident vehicle would give (25, 7.5) - (0, 1) = (25, 6.5).)
    f = np.array([100.0 / 3.0, 9.0])
    np.testing.assert_allclose(acc[0], 8.0 * f / math.hypot(100.0 / 3.0, 9.0), atol=1e-12)


def test_cohesion_empty_set_gives_zero() -> None:
    # Alone in its formation (the other vehicle is of formation 1): Fc = 0, not -V_i.
    acc, _ = run([(0, 0), (5, 0)], [(5, 5), (0, 0)], [0, 1], only("cohesion"), rows=[0])
    assert np.array_equal(acc, np.zeros((1, 2)))


# --------------------------------------------------------------------------- Eq. 14 linear separation


def test_linear_separation_factor() -> None:
    # i at the origin, one vehicle of another formation 20 m north: hat(Fs) = (-1, 0),
    # a = 1 - 20/50 = 0.6; guidance to (0, 100): hat(Fg) = (0, 1).
    # A = Amax * (1*0.6*(-1, 0) + 1*(0, 1)) / 2 = 8 * (-0.3, 0.5) = (-2.4, 4).
    params = FcsParams(w_alignment=0.0, w_cohesion=0.0, w_separation=1.0, w_guidance=1.0, escape=False)
    kw = {"amax": 8.0, "rows": [0], "target": [(0, 100), NAN2]}
    acc, _ = run([(0, 0), (20, 0)], np.zeros((2, 2)), [0, 1], params, **kw)
    np.testing.assert_allclose(acc[0], [-2.4, 4.0], atol=1e-12)
    # Ablation: a = 1 -> 8 * (-0.5, 0.5).
    acc, _ = run([(0, 0), (20, 0)], np.zeros((2, 2)), [0, 1],
                 FcsParams(w_alignment=0.0, w_cohesion=0.0, w_separation=1.0, linear_separation=False,
                           escape=False), **kw)
    np.testing.assert_allclose(acc[0], [-4.0, 4.0], atol=1e-12)


def test_linear_separation_factor_uses_nearest_vehicle_of_any_formation() -> None:
    # A coincident vehicle (d = 0, other formation) gives min d = 0 -> a = 1, while the
    # separation direction still comes from the 20 m vehicle only: 8 * (-0.5, 0.5).
    params = FcsParams(w_alignment=0.0, w_cohesion=0.0, w_separation=1.0, escape=False)
    acc, _ = run([(0, 0), (20, 0), (0, 0)], np.zeros((3, 2)), [0, 1, 2], params, amax=8.0, rows=[0],
                 target=[(0, 100), NAN2, NAN2])
    np.testing.assert_allclose(acc[0], [-4.0, 4.0], atol=1e-12)
    # Nearest at 40 m (a = 0.2) of another formation, a same-formation one at 45 m:
    # hat(Fs): terms (-40,0)/1600 = (-0.025, 0) and (0,-45)/2025 = (0, -0.0222..);
    # mean direction (-0.025, -1/45) / |.|; A = 8*(0.2*hat(Fs) + (0, 1))/2.
    acc, _ = run([(0, 0), (40, 0), (0, 45)], np.zeros((3, 2)), [0, 1, 0], params, amax=8.0, rows=[0],
                 target=[(0, -100), NAN2, NAN2])
    fs = np.array([-0.025, -1.0 / 45.0])
    expected = 8.0 * (0.2 * fs / np.hypot(*fs) + np.array([0.0, -1.0])) / 2.0
    np.testing.assert_allclose(acc[0], expected, atol=1e-12)


# --------------------------------------------------------------------------- Eq. 13 combination


def test_combination_weights_normalisation_and_own_amax() -> None:
    # Default Table 1 weights: ws 1.2, wg 1.0, wa 0.1, wc 0.1, sum 2.4.
    pos = [(0, 0),      # vehicle 0: formation 0, V = 0, Amax 8, target (0, 100)
           (25, 0),     # vehicle 1: formation 1, V = 0, Amax 10, target (25, -100)
           (0, -60)]    # vehicle 2: formation 0, V = (3, 0), Amax 7, no target
    vel = [(0, 0), (0, 0), (3, 0)]
    acc, esc = run(pos, vel, [0, 1, 0], FcsParams(), amax=np.array([8.0, 10.0, 7.0]),
                   target=[(0, 100), (25, -100), NAN2])
    # Vehicle 0: hat(Fs) = (-1, 0) from vehicle 1 (vehicle 2 at 60 m > Rs), a = 1 - 25/50 = 0.5;
    # hat(Fg) = (0, 1); alignment ring holds vehicle 2 (60 m): Fa = (3, 0) - 0 -> (1, 0);
    # cohesion set holds vehicle 2: Fc = (0, -60) - 0 -> (0, -1).
    # A0 = 8 * (1.2*0.5*(-1, 0) + (0, 1) + 0.1*(1, 0) + 0.1*(0, -1)) / 2.4
    #    = 8 * (-0.5, 0.9) / 2.4 = (-5/3, 3).
    np.testing.assert_allclose(acc[0], [-5.0 / 3.0, 3.0], atol=1e-12)
    # Vehicle 1: hat(Fs) = (1, 0) (vehicle 2 is 65 m away), a = 0.5; hat(Fg) = (0, -1);
    # no same-formation neighbours: Fa = Fc = 0.
    # A1 = 10 * (0.6*(1, 0) + (0, -1)) / 2.4 = (2.5, -25/6).
    np.testing.assert_allclose(acc[1], [2.5, -25.0 / 6.0], atol=1e-12)
    # Vehicle 2: S_i empty (nearest 60 m, a = 0), no target; vehicle 0 at 60 m is in its
    # alignment ring: Fa = (0, 0) - (3, 0) -> (-1, 0); cohesion Fc = (0, 60) - (3, 0) -> (-3, 60)/|.|.
    # A2 = 7 * (0.1*(-1, 0) + 0.1*(-3, 60)/sqrt(3609)) / 2.4
    fc = np.array([-3.0, 60.0]) / math.sqrt(3609.0)
    np.testing.assert_allclose(acc[2], 7.0 * (0.1 * np.array([-1.0, 0.0]) + 0.1 * fc) / 2.4, atol=1e-12)
    assert not esc.any()


# --------------------------------------------------------------------------- Eq. 15-17 escape


ONE_TICK = FcsParams(escape_horizon_s=0.1, escape_right_preference=0.0)
"""The paper's literal reading of Eq. 16-17: one tick ahead (horizon = dt), pure maximin."""


def _gaps_by_hand(p_i, v_i, amax, vmax, dt, others, steps=1, k=72, right=0.0):
    """Closest predicted gap over ``steps`` ticks for each of k headings, Eq. 16-17 written out.

    ``others``: (position, velocity) of each other vehicle, predicted at constant velocity.
    ``right``: the right-hand preference [m] added for a heading straight right of ``v_i``.
    """
    out = []
    speed = math.hypot(*v_i)
    rn, re_ = (-v_i[1] / speed, v_i[0] / speed) if speed > 0 else (0.0, 0.0)  # 90 deg clockwise
    for n in range(k):
        theta = 2.0 * math.pi * n / k
        (px, py), (vx, vy), closest = p_i, v_i, math.inf
        for step in range(1, steps + 1):
            vx, vy = vx + amax * math.cos(theta) * dt, vy + amax * math.sin(theta) * dt
            s = math.hypot(vx, vy)
            if s > vmax:
                vx, vy = vx * vmax / s, vy * vmax / s
            px, py = px + vx * dt, py + vy * dt
            t = step * dt
            closest = min(closest, *(math.hypot(px - (o[0] + ov[0] * t), py - (o[1] + ov[1] * t))
                                     for o, ov in others))
        out.append(closest + right * (rn * math.cos(theta) + re_ * math.sin(theta)))
    return np.array(out)


def test_escape_head_on_fires_and_picks_the_widest_heading() -> None:
    # Two vehicles 3 m apart closing at 5 m/s each. Vehicle 1's constant-velocity
    # prediction: (3, 0) + (-5, 0)*0.1 = (2.5, 0). Vehicle 0 flies (5, 0) +- Amax*dt
    # = +-0.8 m/s, so its next position is within 0.08 m of (0.5, 0): the gap is about
    # 2 m < Re = 3, the escape fires.
    pos = [(0.0, 0.0), (3.0, 0.0)]
    vel = [(5.0, 0.0), (-5.0, 0.0)]
    acc, esc = run(pos, vel, [0, 1], ONE_TICK, amax=8.0, vmax=10.0, target=[(100, 0), (-100, 0)])
    assert esc.tolist() == [True, True]
    # Candidates: P'(theta) = (0.5 + 0.08 cos theta, 0.08 sin theta) (5.8 m/s < Vmax, no
    # saturation); the gap to (2.5, 0) is largest for cos theta = -1, theta = 180 deg,
    # heading index 36: A = 8 * (cos pi, sin pi) = (-8, 0).
    gaps = _gaps_by_hand(pos[0], vel[0], 8.0, 10.0, 0.1, [((3.0, 0.0), (-5.0, 0.0))])
    assert int(np.argmax(gaps)) == 36
    np.testing.assert_allclose(acc[0], [-8.0, 0.0], atol=1e-12)
    # Mirror image for vehicle 1: theta = 0, A = (8, 0).
    np.testing.assert_allclose(acc[1], [8.0, 0.0], atol=1e-12)
    assert math.hypot(*acc[0]) == pytest.approx(8.0, abs=1e-12)


def test_escape_tie_goes_to_smallest_theta() -> None:
    # Vehicle 0 hovers between two hovering vehicles 2 m north and south of it
    # (formations 1 and 2, no target): separation cancels, A = 0, the predicted gap is
    # 2 m < 3 -> escape. Candidates P'(theta) = 0.08 (cos, sin) [north, east]; the nearer
    # of (+-2, 0) is farthest for cos theta = 0: theta = 90 deg (index 18) and 270 deg
    # (index 54) tie exactly; the smaller theta wins: A = 8 (cos 90, sin 90) = (0, 8).
    pos = [(0.0, 0.0), (2.0, 0.0), (-2.0, 0.0)]
    acc, esc = run(pos, np.zeros((3, 2)), [0, 1, 2], ONE_TICK, amax=8.0, vmax=10.0, rows=[0])
    assert esc[0]
    gaps = _gaps_by_hand(pos[0], (0.0, 0.0), 8.0, 10.0, 0.1, [((2.0, 0.0), (0.0, 0.0)),
                                                              ((-2.0, 0.0), (0.0, 0.0))])
    assert np.flatnonzero(gaps == gaps.max()).tolist() == [18, 54]
    np.testing.assert_allclose(acc[0], [0.0, 8.0], atol=1e-12)


def test_escape_horizon_sees_a_head_on_approach_one_tick_misses() -> None:
    # Guidance only (ws = 0: nothing else slows them). 12 m apart, closing at 5 + 5 m/s and
    # accelerating at Amax 8 towards targets behind each other: one tick ahead each has
    # flown 0.58 m, the gap is 10.84 m >= Re, no escape. Within 1 s (10 ticks) each flies
    # 0.58 + 0.66 + ... + 1.0 m > 6 m, so the straight-on commands meet: both escape.
    pos = [(0.0, 0.0), (12.0, 0.0)]
    vel = [(5.0, 0.0), (-5.0, 0.0)]
    tgt = [(100.0, 0.0), (-88.0, 0.0)]
    _, esc = run(pos, vel, [0, 1], only("guidance", escape=True, escape_horizon_s=0.1),
                 amax=8.0, vmax=10.0, target=tgt)
    assert not esc.any()
    acc, esc = run(pos, vel, [0, 1], only("guidance", escape=True), amax=8.0, vmax=10.0, target=tgt)
    assert esc.tolist() == [True, True]
    # The chosen heading is the first maximum of the closest gap over the 10 ticks plus the
    # right-hand preference (0.1 Re = 0.3 m for a heading due east, right of northbound),
    # computed by hand: every candidate rolled out through Eq. 2-3, the other at constant V.
    other = [((12.0, 0.0), (-5.0, 0.0))]
    gaps = _gaps_by_hand(pos[0], vel[0], 8.0, 10.0, 0.1, other, steps=10)
    scores = _gaps_by_hand(pos[0], vel[0], 8.0, 10.0, 0.1, other, steps=10, right=0.3)
    best = int(np.argmax(scores))
    assert gaps[best] > 3.0  # the escape can open the gap within the horizon
    assert math.sin(2.0 * math.pi * best / 72) > 0.0  # it passes on its right (east)
    theta = 2.0 * math.pi * best / 72
    np.testing.assert_allclose(acc[0], [8.0 * math.cos(theta), 8.0 * math.sin(theta)], atol=1e-12)


def test_escape_horizon_of_one_tick_is_the_one_tick_reading() -> None:
    # escape_horizon_s = dt predicts exactly one tick: the head-on case of the first test.
    p = FcsParams(escape_horizon_s=0.1, escape_right_preference=0.0)
    assert p.escape_steps == 1 and FcsParams().escape_steps == 10
    pos, vel = [(0.0, 0.0), (3.0, 0.0)], [(5.0, 0.0), (-5.0, 0.0)]
    acc, _ = run(pos, vel, [0, 1], p, amax=8.0, vmax=10.0, target=[(100, 0), (-100, 0)])
    np.testing.assert_allclose(acc, [[-8.0, 0.0], [8.0, 0.0]], atol=1e-12)


def test_escape_does_not_fire_when_the_predicted_gap_is_wide() -> None:
    # 10 m apart, flying parallel: predicted gap about 10 m >= Re, the FCM command stands.
    pos = [(0.0, 0.0), (0.0, 10.0)]
    vel = [(5.0, 0.0), (5.0, 0.0)]
    tgt = [(100.0, 0.0), (100.0, 10.0)]
    acc, esc = run(pos, vel, [0, 0], FcsParams(), target=tgt)
    ref, ref_esc = run(pos, vel, [0, 0], FcsParams(escape=False), target=tgt)
    assert not esc.any() and not ref_esc.any()
    assert np.array_equal(acc, ref)
    # Escape ablation: the head-on case above no longer fires.
    _, esc = run([(0.0, 0.0), (3.0, 0.0)], [(5.0, 0.0), (-5.0, 0.0)], [0, 1], FcsParams(escape=False))
    assert not esc.any()


# --------------------------------------------------------------------------- Eq. 2-3 plant


def test_plant_without_saturation() -> None:
    # V = (3, 4) + (10, 0)*0.1 = (4, 4), |V| = 5.66 < 10; P = (1, 2) + (4, 4)*0.1 = (1.4, 2.4).
    pos, vel = plant_step([[1.0, 2.0]], [[3.0, 4.0]], [[10.0, 0.0]], 10.0, 0.1)
    np.testing.assert_allclose(vel, [[4.0, 4.0]], atol=1e-12)
    np.testing.assert_allclose(pos, [[1.4, 2.4]], atol=1e-12)


def test_plant_saturates_per_vehicle() -> None:
    # Vehicle 0: (6, 8) + (0, 10)*0.1 = (6, 9), |.| = sqrt(117) > 10 -> 10*(6, 9)/sqrt(117).
    # Vehicle 1: (0, 7) + (0, 10)*0.1 = (0, 8) > Vmax 7.5 -> (0, 7.5).
    pos, vel = plant_step([[0.0, 0.0], [0.0, 0.0]], [[6.0, 8.0], [0.0, 7.0]], [[0.0, 10.0], [0.0, 10.0]],
                          np.array([10.0, 7.5]), 0.1)
    v0 = 10.0 * np.array([6.0, 9.0]) / math.sqrt(117.0)
    np.testing.assert_allclose(vel, np.array([v0, [0.0, 7.5]]), atol=1e-12)
    np.testing.assert_allclose(pos, np.array([v0 * 0.1, [0.0, 0.75]]), atol=1e-12)


def test_plant_uses_explicit_dt() -> None:
    # dt = 0.5: V = (1, 0) + (2, 2)*0.5 = (2, 1); P = (0, 0) + (2, 1)*0.5 = (1, 0.5).
    pos, vel = plant_step([[0.0, 0.0]], [[1.0, 0.0]], [[2.0, 2.0]], 10.0, 0.5)
    np.testing.assert_allclose(vel, [[2.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(pos, [[1.0, 0.5]], atol=1e-12)


def test_plant_disturbance_is_added_after_saturation() -> None:
    # (9, 0) + (20, 0)*0.1 = (11, 0) -> sat (10, 0); plus disturbance (0, 3) -> (10, 3)
    # (the wind is not limited by Vmax); P = (0, 0) + (10, 3)*0.1 = (1, 0.3).
    pos, vel = plant_step([[0.0, 0.0]], [[9.0, 0.0]], [[20.0, 0.0]], 10.0, 0.1,
                          disturbance_ne_mps=[[0.0, 3.0]])
    np.testing.assert_allclose(vel, [[10.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(pos, [[1.0, 0.3]], atol=1e-12)


# --------------------------------------------------------------------------- Eq. 6-7 guide path


def test_trigger_points_evenly_spaced_including_both_ends() -> None:
    g = GuidePath([(0, 0), (100, 0)], spacing_m=10.0)
    np.testing.assert_allclose(g.trigger_points_ne_m, [(10.0 * k, 0.0) for k in range(11)], atol=1e-12)
    assert g.length_m == pytest.approx(100.0)
    # Spacing 30 on 100 m: ceil(100/30) = 4 gaps of 25 m, 5 points.
    g = GuidePath([(0, 0), (100, 0)], spacing_m=30.0)
    np.testing.assert_allclose(g.trigger_points_ne_m, [(25.0 * k, 0.0) for k in range(5)], atol=1e-12)
    # A bend: (0,0)->(30,0)->(30,40), 70 m, 7 gaps of 10 m, 8 points through the corner.
    g = GuidePath([(0, 0), (30, 0), (30, 40)], spacing_m=10.0)
    expected = [(0, 0), (10, 0), (20, 0), (30, 0), (30, 10), (30, 20), (30, 30), (30, 40)]
    np.testing.assert_allclose(g.trigger_points_ne_m, expected, atol=1e-12)
    assert g.length_m == pytest.approx(70.0)


def test_loop_trigger_points_leave_out_the_duplicate_end() -> None:
    square = [(0, 0), (100, 0), (100, 100), (0, 100)]
    expected = [(0, 0), (50, 0), (100, 0), (100, 50), (100, 100), (50, 100), (0, 100), (0, 50)]
    for wp in (square, [*square, (0, 0)]):  # closing vertex implied or repeated
        g = GuidePath(wp, spacing_m=50.0, loop=True)
        np.testing.assert_allclose(g.trigger_points_ne_m, expected, atol=1e-12)
        assert g.length_m == pytest.approx(400.0)


def test_trigger_rule_consumes_up_to_the_furthest_point_within_rtp() -> None:
    g = GuidePath([(0, 0), (100, 0)], spacing_m=10.0)  # points x = 0, 10, ..., 100
    pos = np.array([(0.0, 0.0),      # within 50 m of x = 0..50 (50 inclusive): k -> 6
                    (45.0, 0.0),     # x = 0..90 within 50 m (95 is not a point): k -> 10
                    (80.0, 30.0),    # |x - 80| <= 40: x = 40..100, furthest 10: k -> 11
                    (200.0, 0.0),    # nothing within 50 m: k stays 3
                    (20.0, 0.0)])    # k = 8: x = 80..100 are farther than 50 m, stays 8
    k, laps = g.advance(pos, np.array([0, 0, 2, 3, 8]), np.zeros(5, dtype=np.int64), 50.0)
    assert k.tolist() == [6, 10, 11, 3, 8]
    assert laps.tolist() == [0, 0, 0, 0, 0]
    assert g.finished(k).tolist() == [False, False, True, False, False]


def test_target_is_the_nearest_untriggered_point_and_nan_when_finished() -> None:
    g = GuidePath([(0, 0), (100, 0)], spacing_m=10.0)
    pos = np.array([(44.0, 3.0), (44.0, 3.0), (44.0, 3.0), (5.0, 0.0)])
    tgt = g.target(pos, np.array([0, 7, 10, 11]))
    # k = 0: nearest of all is x = 40; k = 7: nearest of x >= 70 is 70; k = 10: only
    # x = 100 is left; k = 11 = Nt: finished, no target.
    np.testing.assert_allclose(tgt[:3], [(40.0, 0.0), (70.0, 0.0), (100.0, 0.0)], atol=1e-12)
    assert np.isnan(tgt[3]).all()


def test_loop_wraps_with_a_lap_and_never_finishes() -> None:
    # Square loop of 400 m, spacing 10: 40 points, Tp_38 = (0, 20), Tp_39 = (0, 10).
    g = GuidePath([(0, 0), (100, 0), (100, 100), (0, 100)], spacing_m=10.0, loop=True)
    assert g.n_points == 40
    k, laps = g.advance(np.array([(0.0, 10.0)]), np.array([38]), np.array([2]), 50.0)
    assert (k.tolist(), laps.tolist()) == ([0], [3])
    assert not g.finished(k).any()
    assert np.isfinite(g.target(np.array([(0.0, 10.0)]), k)).all()


def test_loop_start_does_not_consume_the_closing_points() -> None:
    # At the start of a closed track the last points of the lap (Tp_35..Tp_39 on the
    # closing edge x = 0) are within Rtp of the vehicle too. Triggering them would
    # complete the lap at once, and again on every tick after the restart, with the
    # vehicle stuck on Tp_0 (a lap per tick, zero guidance). Only the points ahead of
    # it on this lap may be consumed: Tp_0..Tp_5 on the first edge.
    g = GuidePath([(0, 0), (100, 0), (100, 100), (0, 100)], spacing_m=10.0, loop=True)
    p = np.array([(0.0, 0.0)])
    k, laps = g.advance(p, np.array([0]), np.array([0]), 50.0)
    assert (k.tolist(), laps.tolist()) == ([6], [0])
    # And the target is the next point ahead, not the closing point 10 m behind.
    np.testing.assert_allclose(g.target(p, k), [(60.0, 0.0)], atol=1e-12)


def test_a_vehicle_flying_a_loop_counts_one_lap_per_circuit() -> None:
    # A 500 m square (2000 m around, 200 points). A vehicle that moves 5 m per tick
    # towards its Ptp must need about one circumference per lap: somewhat less, as
    # chasing a point about Rtp = 50 m ahead cuts each corner (under 10 % in all).
    g = GuidePath([(0, 0), (500, 0), (500, 500), (0, 500)], spacing_m=10.0, loop=True)
    p = np.array([(0.0, 0.0)])
    k, laps = np.array([0]), np.array([0])
    flown, lap_ends = 0.0, []
    while laps[0] < 2 and flown < 5000.0:
        k_old, lap_old = k, laps
        k, laps = g.advance(p, k, laps, 50.0)
        assert (laps[0], k[0]) >= (lap_old[0], k_old[0])
        if laps[0] != lap_old[0]:
            assert laps[0] == lap_old[0] + 1
            lap_ends.append(flown)
        step = g.target(p, k)[0] - p[0]
        move = step * min(1.0, 5.0 / max(float(np.hypot(*step)), 1e-12))
        p = p + move
        flown += float(np.hypot(*move))
    assert len(lap_ends) == 2
    # The first lap ends Rtp before the start (the closing points are consumed from
    # 50 m away); the second is a full circuit.
    assert 1800.0 - 50.0 <= lap_ends[0] <= 2000.0
    assert 1800.0 <= lap_ends[1] - lap_ends[0] <= 2000.0


# --------------------------------------------------------------------------- Table 1 parameters


def test_params_defaults_are_table_1() -> None:
    p = FcsParams()
    assert (p.separation_radius_m, p.alignment_radius_m, p.cohesion_radius_m) == (50.0, 75.0, 90.0)
    assert (p.trigger_radius_m, p.escape_radius_m) == (50.0, 3.0)
    assert (p.w_separation, p.w_guidance, p.w_alignment, p.w_cohesion) == (1.2, 1.0, 0.1, 0.1)
    assert p.dt_s == 0.1
    assert p.escape_headings == 72
    assert p.linear_separation and p.escape and p.local_interaction
    assert p.weight_sum == pytest.approx(2.4)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"separation_radius_m": -1.0},
        {"cohesion_radius_m": 0.0},
        {"escape_radius_m": -3.0},
        {"trigger_radius_m": math.nan},
        {"alignment_radius_m": math.inf},
        {"dt_s": math.nan},
        {"w_separation": math.nan},
        {"w_guidance": -0.1},
        {"separation_radius_m": True},
        {"w_cohesion": False},
        {"escape_headings": True},
        {"escape_headings": 72.0},
        {"escape": 1},
        {"separation_radius_m": "50"},
        {"alignment_radius_m": 40.0},  # Ra < Rs
        {"w_separation": 0.0, "w_guidance": 0.0, "w_alignment": 0.0, "w_cohesion": 0.0},
    ],
)
def test_params_refuse_bad_values(kwargs: dict[str, object]) -> None:
    with pytest.raises(ParameterError) as info:
        FcsParams(**kwargs)  # type: ignore[arg-type]
    assert info.value.name in {*kwargs, "w_guidance"}
    assert isinstance(info.value, ValueError)
