"""The fast spline basis (spline.py) against the reference KeypointSpline, the anchor conditioning,
and the fallback's continuity repair that always succeeds (no flat hold)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers.trajectory_fixture import synthetic_curve

from services.trajectory import spline
from services.trajectory.anchor import condition, condition_on_mean, fit_covariance
from services.trajectory.keypoints import KeypointSpline, extract_keypoints
from services.trajectory.safety import GRID, SafetyFilter, _Cycle, connect_and_compress, is_safe, target
from shared.config import load_config

CFG = load_config(environ={})
LIMITS = {j: CFG.limits(j) for j in ("knee_flexion", "hip_flexion", "hip_abduction")}


def random_keypoints(rng: np.random.Generator, joint: str = "knee_flexion") -> np.ndarray:
    curve = synthetic_curve(joint, rng.uniform(0.2, 2.0), rng.normal(0, 10)) * rng.uniform(0.3, 2.5)
    kp = extract_keypoints(np.radians(curve), joint)  # type: ignore[arg-type]
    kp[:-1, 1] += rng.normal(0, 0.05, 11)  # extrema patterns the data never had
    kp[-1, 1] = kp[0, 1]
    return kp


def test_basis_and_curve_ops_match_the_reference_spline():
    rng = np.random.default_rng(0)
    kps = np.stack([random_keypoints(rng, j) for j in ("knee_flexion", "hip_flexion", "hip_abduction")
                    for _ in range(10)])
    t = np.linspace(0.0, 1.0, 137)
    ref = np.stack([KeypointSpline(k)(t) for k in kps])
    dref = np.stack([KeypointSpline(k).derivative(t) for k in kps])
    np.testing.assert_allclose(spline.evaluate(kps, t), ref, atol=1e-12)
    np.testing.assert_allclose(spline.evaluate(kps, t, nu=1), dref, atol=1e-9)
    for k in kps[:5]:
        ops = spline.CurveOps(k[:, 0], GRID)
        pos, dpos = ops.profile(k[:, 1])
        s = KeypointSpline(k)
        np.testing.assert_allclose(pos, s(GRID), atol=1e-12)
        np.testing.assert_allclose(dpos, s.derivative(GRID), atol=1e-9)
        assert ops.row(0.437, k[:, 1]) @ k[:, 1] == pytest.approx(float(s(0.437)), abs=1e-12)


def test_conditioning_passes_through_the_anchor_and_without_covariance_is_a_shift():
    rng = np.random.default_rng(1)
    kps = np.stack([random_keypoints(rng) for _ in range(20)])
    truth = kps + np.concatenate([np.zeros((20, 12, 1)), rng.normal(0, 0.05, (20, 12, 1))], axis=2)
    cov = fit_covariance(kps, truth)
    phase = rng.uniform(0, 1, 20)
    before = np.array([float(KeypointSpline(k)(p)) for k, p in zip(kps, phase, strict=True)])
    angle = before + rng.normal(0, 0.03, 20)  # the person is off the prediction by a few degrees
    out = condition(kps, phase, angle, cov)
    np.testing.assert_array_equal(out[:, :, 0], kps[:, :, 0])
    assert np.array_equal(out[:, 0, 1], out[:, -1, 1])
    got = np.array([float(KeypointSpline(k)(p)) for k, p in zip(out, phase, strict=True)])
    assert np.median(np.abs(got - angle)) < 1e-9  # exact unless the correction changed an extremum
    shifted = condition(kps, phase, angle, np.ones((11, 11)), gain=0.5)
    np.testing.assert_allclose(shifted[:, :, 1] - kps[:, :, 1], np.repeat(0.5 * (angle - before)[:, None], 12, 1),
                               atol=1e-12)


def test_one_cycle_conditioning_is_the_batched_one():
    """The control path's one-row operations (anchor._condition_one, _condition_one_on_mean) give what
    the batched ones give each row, with a shared and a per-row covariance."""
    rng = np.random.default_rng(5)
    kps = np.stack([random_keypoints(rng, j) for j in ("knee_flexion", "hip_flexion", "hip_abduction")
                    for _ in range(4)])
    truth = kps + np.concatenate([np.zeros((12, 12, 1)), rng.normal(0, 0.05, (12, 12, 1))], axis=2)
    cov = fit_covariance(kps, truth)
    phase, angle = rng.uniform(0, 1, 12), kps[:, 0, 1] + rng.normal(0, 0.1, 12)
    observed = np.einsum("nk,nk->n", spline.mean_rows(kps[:, :, 0], kps[:, :, 1]), kps[:, :, 1]) + 0.05
    on_mean, post = condition_on_mean(kps, observed, cov, 1e-4, 1e-3)
    batched = condition(on_mean, phase, angle, post, gain=0.7, noise=0.1)
    for i in range(len(kps)):
        one, one_post = condition_on_mean(kps[i:i + 1], observed[i:i + 1], cov, 1e-4, 1e-3)
        np.testing.assert_allclose(one, on_mean[i:i + 1], atol=1e-12)
        np.testing.assert_allclose(one_post, post[i:i + 1], atol=1e-15)
        np.testing.assert_allclose(condition(one, phase[i:i + 1], angle[i:i + 1], one_post, gain=0.7, noise=0.1),
                                   batched[i:i + 1], atol=1e-12)
        np.testing.assert_allclose(condition(kps[i:i + 1], phase[i:i + 1], angle[i:i + 1], cov),
                                   condition(kps, phase, angle, cov)[i:i + 1], atol=1e-12)


def test_mean_rows_give_the_exact_cycle_mean_batched_and_alone():
    rng = np.random.default_rng(3)
    kps = np.stack([random_keypoints(rng, j) for j in ("knee_flexion", "hip_flexion", "hip_abduction")
                    for _ in range(5)])
    fine = np.linspace(0.0, 1.0, 100_001)[:-1]
    ref = np.array([KeypointSpline(k)(fine).mean() for k in kps])
    rows = spline.mean_rows(kps[:, :, 0], kps[:, :, 1])
    np.testing.assert_allclose(np.einsum("nk,nk->n", rows, kps[:, :, 1]), ref, atol=1e-9)
    np.testing.assert_allclose(spline.mean_rows(kps[0, :, 0], kps[0, :, 1])[0], rows[0], atol=1e-12)


def test_conditioning_on_a_cycle_mean_moves_the_mean_and_narrows_the_prior_there():
    """Noise-free, the conditioned cycle's mean is the observed one; the posterior has (almost) no
    variance left along the mean; a row without an observation (NaN) is unchanged, its prior too; a
    wider offset prior takes more of a noisy observation."""
    rng = np.random.default_rng(4)
    kps = np.stack([random_keypoints(rng) for _ in range(6)])
    truth = kps + np.concatenate([np.zeros((6, 12, 1)), rng.normal(0, 0.05, (6, 12, 1))], axis=2)
    cov = fit_covariance(kps, truth)
    observed = np.einsum("nk,nk->n", spline.mean_rows(kps[:, :, 0], kps[:, :, 1]), kps[:, :, 1]) + np.radians(8.0)
    observed[2] = np.nan
    out, post = condition_on_mean(kps, observed, cov, noise_var=0.0)
    means = np.einsum("nk,nk->n", spline.mean_rows(out[:, :, 0], out[:, :, 1]), out[:, :, 1])
    done = np.isfinite(observed)
    np.testing.assert_allclose(means[done], observed[done], atol=np.radians(0.3))  # exact unless an extremum moved
    np.testing.assert_array_equal(out[2], kps[2])
    np.testing.assert_array_equal(post[2], cov)
    m = spline.mean_rows(kps[0, :, 0], kps[0, :, 1])[0]
    m_free = np.concatenate([[m[0] + m[-1]], m[1:-1]])
    assert m_free @ post[0] @ m_free < 1e-6 * (m_free @ cov @ m_free)
    noisy = np.radians(3.0) ** 2
    narrow, _ = condition_on_mean(kps[:1], observed[:1], cov, noisy)
    wide, _ = condition_on_mean(kps[:1], observed[:1], cov, noisy, offset_var=np.radians(5.0) ** 2)
    assert 0 < np.mean(narrow[0, :, 1] - kps[0, :, 1]) < np.mean(wide[0, :, 1] - kps[0, :, 1]) < np.radians(8.0)


@pytest.mark.parametrize("joint", ["knee_flexion", "hip_flexion", "hip_abduction"])
def test_fallback_is_always_continuous_within_limits_and_never_holds(joint):
    """Any well-formed population curve, any period, any current position (also beyond the limits):
    the fallback ends safe and on the target, without the flat hold."""
    rng = np.random.default_rng(2)
    f = SafetyFilter(LIMITS)
    lim = LIMITS[joint]
    for i in range(150):
        pop = random_keypoints(rng, joint)
        if i % 3 == 0:
            pop[:, 1] += rng.choice([-1, 1]) * math.radians(rng.uniform(10, 80))  # far outside the limits
        period = float(rng.uniform(0.25, 4.0))
        angle = float(rng.uniform(lim.position_min - 0.3, lim.position_max + 0.3))
        anchor = (float(rng.uniform(0, 1)), angle)
        res = f.filter(joint, np.full((12, 2), np.nan), period, anchor, pop)  # the network failed
        assert res.fallback and is_safe(res.keypoints, period, lim, anchor), (i, res.reasons)
        assert float(KeypointSpline(res.keypoints)(anchor[0])) == pytest.approx(target(lim, angle), abs=math.radians(2))
    assert f.counters["hold"] == 0 and f.counters["fallback"] == 150


def test_connect_and_compress_alone_is_exact_at_the_target():
    rng = np.random.default_rng(3)
    lim = LIMITS["knee_flexion"]
    for _ in range(50):
        kp = random_keypoints(rng)
        kp[:, 1] *= 3.0  # three times the human range: far beyond position and velocity limits
        anchor = (float(rng.uniform(0, 1)), float(rng.choice([lim.position_min, lim.position_max])))
        out = connect_and_compress(_Cycle(kp, 0.4, lim, anchor, None))
        assert out is not None and is_safe(out, 0.4, lim, anchor)
        assert float(KeypointSpline(out)(anchor[0])) == pytest.approx(target(lim, anchor[1]), abs=1e-9)


def test_periodic_spline_equals_keypoint_spline_everywhere():
    rng = np.random.default_rng(4)
    t = np.linspace(-0.5, 1.5, 301)  # outside [0, 1] wraps
    for _ in range(20):
        kp = random_keypoints(rng, str(rng.choice(["knee_flexion", "hip_flexion", "hip_abduction"])))
        fast, ref = spline.PeriodicSpline(kp), KeypointSpline(kp)
        np.testing.assert_allclose(fast(t), ref(t), atol=1e-12)
        np.testing.assert_allclose(fast.derivative(t), ref.derivative(t), atol=1e-9)
        assert float(fast(0.3)) == pytest.approx(float(ref(0.3)), abs=1e-12)
        for phase in [*t[::7], *kp[:, 0], 1.0, 0.0, -1e-12, 2.25]:  # the scalar path, knots included
            angle, slope = fast.at(float(phase))
            assert isinstance(angle, float) and isinstance(slope, float)
            assert angle == pytest.approx(float(fast(phase)), abs=1e-12)
            assert slope == pytest.approx(float(fast.derivative(phase)), abs=1e-9)
    with pytest.raises(ValueError):
        spline.PeriodicSpline(np.full((12, 2), np.nan))


def test_phase_set_cache_is_bounded_read_only_and_exact_after_eviction():
    rng = np.random.default_rng(3)
    spline.clear_cache()
    kps = [random_keypoints(rng) for _ in range(spline.CACHE_SIZE + 5)]
    first = kps[0]
    ref = KeypointSpline(first)(GRID)
    ops = spline.CurveOps(first[:, 0], GRID)
    assert spline.CurveOps(first[:, 0].copy(), GRID).S is ops.S  # same phases: one solve
    with pytest.raises(ValueError):
        ops.S[0, 0] = 1.0  # shared arrays cannot be corrupted by one user
    for kp in kps[1:]:
        spline.CurveOps(kp[:, 0], GRID)
    assert len(spline._operators) == spline.CACHE_SIZE
    again = spline.CurveOps(first[:, 0], GRID)  # evicted, solved again
    assert again.S is not ops.S
    np.testing.assert_allclose(again.profile(first[:, 1])[0], ref, atol=1e-12)
    np.testing.assert_allclose(spline.PeriodicSpline(first)(GRID), ref, atol=1e-12)
