"""Key-point extraction and spline reconstruction (services/trajectory/keypoints.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.trajectory.keypoints import (
    DEFAULT_METHOD,
    METHODS,
    N_KEYPOINTS,
    KeypointError,
    KeypointSpline,
    extract_batch,
    extract_keypoints,
    reconstruct,
    relative_rmse,
    relative_rmse_rows,
    sanitize_keypoints,
)
from tests.conftest import MOISSENET, SCHREIBER, needs_data

X = np.linspace(0.0, 1.0, 101)
JOINTS = ("knee_flexion", "hip_flexion", "hip_abduction")


def bump(center: float, width: float) -> np.ndarray:
    return np.exp(-(((X - center) / width) ** 2))


def gait_like(joint: str) -> np.ndarray:
    """Smooth curves with the textbook extrema of each joint (degrees)."""
    if joint == "knee_flexion":
        return 4 + 12 * bump(0.15, 0.07) + 55 * bump(0.72, 0.10)
    if joint == "hip_flexion":
        return 10 + 20 * np.cos(2 * np.pi * (X - 0.92))
    return -4 * np.cos(2 * np.pi * (X - 0.15))  # adduction min early stance, abduction max in swing


def dense_extremum(curve_fn, lo: float, hi: float, kind: str) -> float:
    grid = np.linspace(lo, hi, 20001)
    values = curve_fn(grid)
    return float(grid[np.argmax(values) if kind == "max" else np.argmin(values)])


@pytest.mark.parametrize("joint", JOINTS)
def test_keypoints_are_ordered_closed_and_on_the_curve(joint: str) -> None:
    curve = gait_like(joint)
    kp = extract_keypoints(curve, joint)
    assert kp.shape == (N_KEYPOINTS, 2)
    assert kp[0, 0] == 0.0 and kp[-1, 0] == 1.0
    assert np.all(np.diff(kp[:, 0]) > 0)
    assert kp[0, 1] == kp[-1, 1] == pytest.approx(0.5 * (curve[0] + curve[-1]))
    interior = np.interp(kp[1:-1, 0], X, curve)
    assert np.abs(kp[1:-1, 1] - interior).max() < 0.05 * np.ptp(curve)


def test_knee_extrema_and_inflections_are_located_precisely() -> None:
    def knee(x):
        return 4 + 12 * np.exp(-(((x - 0.15) / 0.07) ** 2)) + 55 * np.exp(-(((x - 0.72) / 0.10) ** 2))

    kp = extract_keypoints(knee(X), "knee_flexion")
    e1, e2, e3 = kp[2, 0], kp[5, 0], kp[8, 0]
    assert e1 == pytest.approx(dense_extremum(knee, 0.0, 0.2, "max"), abs=2e-3)
    assert e2 == pytest.approx(dense_extremum(knee, 0.25, 0.6, "min"), abs=2e-3)
    assert e3 == pytest.approx(dense_extremum(knee, 0.65, 0.9, "max"), abs=2e-3)
    # u2 (rising to the swing peak) is where the speed is highest between e2 and e3
    grid = np.linspace(e2, e3, 20001)
    assert kp[7, 0] == pytest.approx(grid[np.argmax(np.gradient(knee(grid), grid))], abs=3e-3)
    # re-ordered extra points: x1 = e1/2, x2 = (e1+u1)/2, x5 = 0.2 e3 + 0.8
    assert kp[1, 0] == pytest.approx(e1 / 2)
    assert kp[3, 0] == pytest.approx((e1 + kp[4, 0]) / 2)
    assert kp[10, 0] == pytest.approx(0.2 * e3 + 0.8)


def test_hip_flexion_extra_point_stays_below_the_inflection() -> None:
    kp = extract_keypoints(gait_like("hip_flexion"), "hip_flexion")
    e1, x4, u1 = kp[4, 0], kp[5, 0], kp[6, 0]
    assert e1 < x4 < u1


def test_unit_agnostic_radians_give_the_same_phases() -> None:
    curve = gait_like("knee_flexion")
    deg, rad = extract_keypoints(curve, "knee_flexion"), extract_keypoints(np.deg2rad(curve), "knee_flexion")
    np.testing.assert_allclose(rad[:, 0], deg[:, 0], atol=1e-9)
    np.testing.assert_allclose(rad[:, 1], np.deg2rad(deg[:, 1]), rtol=1e-9)


@pytest.mark.parametrize("joint", JOINTS)
def test_missing_required_extremum_raises(joint: str) -> None:
    with pytest.raises(KeypointError, match=r"no (max|min)"):
        extract_keypoints(np.linspace(0, 30, 101), joint)  # a ramp has no extremum at all


def test_knee_without_loading_response_peak_is_rejected() -> None:
    # falls from heel strike straight into the swing peak: no max in [0, 20] %, not even a shoulder
    curve = 4 + 30 * bump(-0.05, 0.15) + 55 * bump(0.72, 0.10)
    with pytest.raises(KeypointError, match=r"no max in \[0%, 20%\]"):
        extract_keypoints(curve, "knee_flexion")


def test_shoulder_is_accepted_only_when_allowed() -> None:
    # hip flexion that never stops rising in terminal swing: its speed dips to 5 % at 88 %, a shoulder
    g = np.linspace(0.0, 1.0, 10001)
    speed = -40 * np.pi * np.sin(2 * np.pi * (g - 0.99)) * (1 - 0.95 * np.exp(-(((g - 0.88) / 0.04) ** 2)))
    fine = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * np.diff(g))])
    curve = np.interp(X, g, fine)
    assert np.all(np.diff(curve[60:99]) > 0)
    kp = extract_keypoints(curve, "hip_flexion")
    assert kp[9, 0] == pytest.approx(0.88, abs=0.01)
    with pytest.raises(KeypointError, match="no max"):
        extract_keypoints(curve, "hip_flexion", shoulders=False)


@pytest.mark.parametrize("bad", [np.full(101, np.nan), np.zeros(100), np.zeros((2, 101))])
def test_bad_input_raises(bad: np.ndarray) -> None:
    with pytest.raises(KeypointError):
        extract_keypoints(bad, "knee_flexion")


def test_extract_batch_masks_rejected_rows() -> None:
    good = gait_like("knee_flexion")
    curves = np.stack([good, np.full(101, np.nan), np.linspace(0, 10, 101), good * 1.1])
    kp, kept = extract_batch(curves, "knee_flexion")
    assert kept.tolist() == [True, False, False, True]
    assert kp.shape == (2, N_KEYPOINTS, 2)
    np.testing.assert_allclose(kp[0], extract_keypoints(good, "knee_flexion"))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("joint", JOINTS)
def test_reconstruction_is_close_and_interpolates(joint: str, method: str) -> None:
    curve = gait_like(joint)
    kp = extract_keypoints(curve, joint)
    spline = KeypointSpline(kp, method)
    np.testing.assert_allclose(spline(kp[:, 0]), kp[:, 1], atol=1e-9)
    assert relative_rmse(reconstruct(kp, method=method), curve) < 0.03


@pytest.mark.parametrize("method", ["periodic", "periodic_hermite"])
def test_periodic_splines_wrap_with_continuous_slope(method: str) -> None:
    spline = KeypointSpline(extract_keypoints(gait_like("hip_flexion"), "hip_flexion"), method)
    np.testing.assert_allclose(spline(np.array([1.25, -0.75])), spline(0.25), atol=1e-12)
    assert spline.derivative(0.0) == pytest.approx(spline.derivative(1.0), abs=1e-9)
    h = 1e-6
    p = np.array([0.1, 0.5, 0.83])
    np.testing.assert_allclose(spline.derivative(p), (spline(p + h) - spline(p - h)) / (2 * h), rtol=1e-4)


def test_default_method_is_valid_and_batch_reconstruct() -> None:
    assert DEFAULT_METHOD in METHODS
    kp = np.stack([extract_keypoints(gait_like("knee_flexion"), "knee_flexion")] * 3)
    assert reconstruct(kp, n=51).shape == (3, 51)


def test_spline_rejects_unordered_or_open_keypoints_and_sanitize_repairs_them() -> None:
    kp = extract_keypoints(gait_like("knee_flexion"), "knee_flexion")
    messy = kp.copy()
    messy[[3, 4]] = messy[[4, 3]]  # swapped order
    messy[0, 0], messy[-1, 0], messy[-1, 1] = -0.01, 1.02, kp[-1, 1] + 2.0  # outside [0, 1], open cycle
    messy[6, 0] = messy[5, 0]  # duplicate phase
    with pytest.raises(KeypointError):
        KeypointSpline(messy)
    fixed = sanitize_keypoints(messy)
    assert fixed[0, 0] == 0.0 and fixed[-1, 0] == 1.0 and np.all(np.diff(fixed[:, 0]) > 0)
    assert fixed[0, 1] == fixed[-1, 1]
    assert np.isfinite(KeypointSpline(fixed)(X)).all()
    with pytest.raises(KeypointError):
        KeypointSpline(kp, method="nope")


def test_relative_rmse() -> None:
    real = np.sin(2 * np.pi * X)  # range 2
    assert relative_rmse(real + 0.2, real) == pytest.approx(0.1)
    assert relative_rmse_rows(np.stack([real, real + 0.2]), np.stack([real, real])) == pytest.approx([0, 0.1])
    with pytest.raises(ValueError):
        relative_rmse(real, np.ones(101))


@needs_data(SCHREIBER, MOISSENET)
def test_real_data_meets_the_baseline_targets() -> None:
    from shared.gaitdata import joint_curves, joint_present, load_tables

    targets = {"knee_flexion": 0.0176, "hip_flexion": 0.0214, "hip_abduction": 0.0368}
    df = load_tables([SCHREIBER, MOISSENET])
    for joint, target in targets.items():
        curves = joint_curves(df, joint)[joint_present(df, joint)]
        kp, kept = extract_batch(curves, joint)
        err = relative_rmse_rows(reconstruct(kp), curves[kept])
        assert kept.mean() >= 0.95, joint
        assert err.mean() <= target, joint
        assert (err > 0.10).mean() <= 0.005, joint


def test_periodic_spline_matches_scipy() -> None:
    from scipy.interpolate import CubicSpline

    kp = extract_keypoints(gait_like("knee_flexion"), "knee_flexion")
    ours, ref = KeypointSpline(kp, "periodic"), CubicSpline(kp[:, 0], kp[:, 1], bc_type="periodic")
    grid = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(ours(grid), ref(grid), atol=1e-9)
    np.testing.assert_allclose(ours.derivative(grid), ref(grid, 1), atol=1e-7)


def test_cli_report_on_a_synthetic_table(tmp_path: Path) -> None:
    import json

    from shared.gaitdata import write_table
    from shared.gaitdata.synth import synthesize
    from tests.conftest import run_exo

    table = write_table(synthesize(n_subjects=3, cycles_per_speed=2), tmp_path / "synthetic.parquet")
    out = tmp_path / "kp.json"
    done = run_exo("keypoints", "report", "--data", str(table), "--json", str(out), "--plots", str(tmp_path / "p"))
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(out.read_text())
    assert result["synthetic"] is True
    for joint in JOINTS:
        m = result[joint]
        assert m["n"] + m["rejected"] == 18
        assert {"rel_rmse_mean", "rel_rmse_std", "rel_rmse_max", "share_over_10pct"} <= set(m)
        assert 0 < m["rel_rmse_mean"] < 0.1
        assert all(Path(p).stat().st_size > 1000 for p in m["plots"])
