"""The safety filter: each rule detected, small repairs exact and documented, everything else replaced
by the population mean, and nothing unsafe ever returned (also for random garbage)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.trajectory_fixture import synthetic_curve

from services.trajectory.keypoints import KeypointSpline, extract_keypoints
from services.trajectory.safety import (
    COMPRESS_MIN,
    CONTINUITY_TOL,
    MARGIN,
    SafetyFilter,
    is_safe,
    profile,
    violations,
)
from shared.config import load_config

CFG = load_config(environ={})
KNEE = CFG.limits("knee_flexion")
HIP = CFG.limits("hip_flexion")
PERIOD = 1.2


def knee_keypoints(speed: float = 1.0, offset_deg: float = 0.0) -> np.ndarray:
    return extract_keypoints(np.radians(synthetic_curve("knee_flexion", speed, offset_deg)), "knee_flexion")


def anchor_of(kp: np.ndarray, phase: float = 0.3) -> tuple[float, float]:
    return phase, float(KeypointSpline(kp)(phase))


def make_filter() -> SafetyFilter:
    return SafetyFilter({"knee_flexion": KNEE, "hip_flexion": HIP})


def test_limits_come_from_the_config_in_radians():
    assert KNEE.position_min == pytest.approx(math.radians(CFG.joints["knee_flexion"].position_min_deg))
    assert KNEE.velocity_max == pytest.approx(math.radians(CFG.joints["knee_flexion"].velocity_max_deg_s))
    assert KNEE.acceleration_max == pytest.approx(math.radians(CFG.joints["knee_flexion"].acceleration_max_deg_s2))


def test_a_normal_cycle_is_safe():
    kp = knee_keypoints()
    assert violations(kp, PERIOD, KNEE, anchor_of(kp)) == []


def test_each_rule_is_detected():
    kp = knee_keypoints()
    anchor = anchor_of(kp)
    nan = kp.copy()
    nan[4, 1] = np.nan
    assert violations(nan, PERIOD, KNEE, anchor) == ["finite"]
    swapped = kp.copy()
    swapped[[4, 5], 0] = swapped[[5, 4], 0]
    assert violations(swapped, PERIOD, KNEE, anchor) == ["structure"]
    open_cycle = kp.copy()
    open_cycle[-1, 1] += 0.1
    assert violations(open_cycle, PERIOD, KNEE, anchor) == ["structure"]
    high = kp.copy()
    high[:, 1] += math.radians(60)
    assert "position" in violations(high, PERIOD, KNEE)
    assert "velocity" in violations(kp, 0.15, KNEE)
    assert "accel" in violations(kp, 0.4, KNEE)
    assert violations(kp, PERIOD, KNEE, (0.3, anchor[1] + 2 * CONTINUITY_TOL)) == ["continuity"]
    assert violations(kp, float("nan"), KNEE) == ["period"]


def test_small_continuity_error_is_repaired_by_a_shift():
    kp = knee_keypoints()
    phase, angle = anchor_of(kp)
    target = angle + math.radians(5)
    f = make_filter()
    res = f.filter("knee_flexion", kp, PERIOD, (phase, target), knee_keypoints(0.5))
    assert res.repaired and not res.fallback and res.reasons == ["continuity"]
    assert float(KeypointSpline(res.keypoints)(phase)) == pytest.approx(target)
    np.testing.assert_allclose(np.diff(res.keypoints[:, 1]), np.diff(kp[:, 1]))  # shape kept
    assert f.counters["repaired"] == 1 and f.counters["violation:continuity"] == 1


def test_small_position_excess_is_clamped_locally():
    kp = knee_keypoints(offset_deg=-8.0)  # the stance minimum dips below the -5° knee limit
    anchor = anchor_of(kp, 0.75)  # swing: far from the violation
    f = make_filter()
    assert "position" in violations(kp, PERIOD, KNEE, anchor)
    res = f.filter("knee_flexion", kp, PERIOD, anchor, knee_keypoints(0.5))
    assert res.repaired and not res.fallback
    assert is_safe(res.keypoints, PERIOD, KNEE, anchor)
    assert res.keypoints[:, 1].min() >= KNEE.position_min + MARGIN - 1e-12
    swing = res.keypoints[:, 0] > 0.6
    assert np.abs(res.keypoints[swing, 1] - kp[swing, 1]).max() < math.radians(3.0)


def test_a_cycle_below_the_limit_flattens_there_and_keeps_its_swing():
    """A knee cycle 10° below the models' convention (key points as the shipped model predicted one):
    its heel strike lies beyond the -5° limit, and so does the current angle. Clamped, the spline still
    overshoots between the last key points (the steep end of swing); compressing the whole curve about
    the target near the limit cost 12° of swing. The key points move further inside instead
    (CLAMP_STEPS): the swing stays."""
    kp = np.array([[0.0, -5.46], [0.07, 6.21], [0.14, 11.23], [0.2, 8.99], [0.25, 4.42], [0.39, -2.45],
                   [0.5, 4.41], [0.61, 31.05], [0.72, 53.0], [0.86, 21.73], [0.94, -4.95], [1.0, -5.46]])
    kp[:, 1] = np.radians(kp[:, 1])
    anchor = (0.0, math.radians(-6.0))
    res = make_filter().filter("knee_flexion", kp, PERIOD, anchor, knee_keypoints(0.5))
    assert res.repaired and not res.fallback and is_safe(res.keypoints, PERIOD, KNEE, anchor)
    assert np.degrees(res.keypoints[:, 1].max()) == pytest.approx(53.0, abs=1.0)
    assert np.degrees(KeypointSpline(res.keypoints)(np.linspace(0, 1, 401)).min()) >= -5.0


def test_acceleration_excess_is_compressed_about_the_current_position():
    kp = knee_keypoints(1.4)
    period = 0.5
    anchor = anchor_of(kp, 0.1)
    raw = violations(kp, period, KNEE, anchor)
    assert "accel" in raw
    prof = profile(KeypointSpline(kp), period)
    needed = KNEE.acceleration_max / np.abs(prof.acceleration).max()
    res = make_filter().filter("knee_flexion", kp, period, anchor, knee_keypoints(0.5))
    if needed >= COMPRESS_MIN:
        assert res.repaired and not res.fallback
    assert is_safe(res.keypoints, period, KNEE, anchor)


def test_garbage_and_large_errors_fall_back_to_the_population_mean():
    f = make_filter()
    pop = knee_keypoints(0.8)
    nan = np.full((12, 2), np.nan)
    res = f.filter("knee_flexion", nan, PERIOD, (0.2, 0.3), pop)
    assert res.fallback and is_safe(res.keypoints, PERIOD, KNEE, (0.2, 0.3))
    np.testing.assert_allclose(res.keypoints[:, 0], pop[:, 0])
    far = knee_keypoints()
    phase, angle = anchor_of(far)
    res = f.filter("knee_flexion", far, PERIOD, (phase, angle + math.radians(25)), pop)
    assert res.fallback and is_safe(res.keypoints, PERIOD, KNEE, (phase, angle + math.radians(25)))
    assert f.counters["fallback"] == 2


def test_joint_measured_beyond_its_limit_is_led_back_inside():
    f = make_filter()
    kp = knee_keypoints()
    anchor = (0.4, math.radians(-20))  # far below the -5° limit
    res = f.filter("knee_flexion", kp, PERIOD, anchor, knee_keypoints(0.8))
    assert is_safe(res.keypoints, PERIOD, KNEE, anchor)
    assert float(KeypointSpline(res.keypoints)(0.4)) == pytest.approx(KNEE.position_min + MARGIN, abs=CONTINUITY_TOL)


def test_nothing_unsafe_is_ever_returned_for_random_inputs():
    rng = np.random.default_rng(1)
    f = make_filter()
    pop = knee_keypoints(0.8)
    for _ in range(300):
        kp = knee_keypoints(rng.uniform(0.2, 2.0), rng.normal(0, 10))
        kind = rng.integers(4)
        if kind == 0:
            kp[:, 1] += rng.normal(0, 0.5, 12)
            kp[-1, 1] = kp[0, 1]
        elif kind == 1:
            kp = rng.normal(0, 3, (12, 2))
        elif kind == 2:
            kp[rng.integers(12), rng.integers(2)] = rng.choice([np.nan, np.inf])
        period = float(rng.uniform(0.3, 4.0))
        anchor = (float(rng.uniform(0, 1)), float(rng.uniform(-0.6, 2.2)))
        res = f.filter("knee_flexion", kp, period, anchor, pop)
        assert is_safe(res.keypoints, period, KNEE, anchor), (kind, period, anchor, res.reasons)
    assert f.counters["checked"] == 300 and f.counters["fallback"] > 0 and f.counters["repaired"] > 0
