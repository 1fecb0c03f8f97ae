"""The standard stride table: validation, writing, summary, and the synthetic gait generator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from services.trajectory.keypoints import extract_batch
from shared.gaitdata import (
    JOINT_COLUMN,
    N_SAMPLES,
    TableValidationError,
    joint_curves,
    joint_present,
    load_tables,
    summarize_table,
    validate_table,
    write_table,
)
from shared.gaitdata.synth import mean_curve, synthesize
from shared.keys import JOINTS
from tests.conftest import BOVI, MOISSENET, SCHREIBER, needs_data


@pytest.fixture(scope="module")
def synth() -> pd.DataFrame:
    return synthesize()


def test_synthetic_table_is_standard_valid_and_labelled(synth: pd.DataFrame) -> None:
    assert len(synth) == 8 * 3 * 5
    assert (synth["dataset"] == "synthetic").all()
    assert synth["subject_id"].nunique() == 8
    report = validate_table(synth)
    assert report.ok, str(report)
    for joint in JOINTS:
        assert joint_present(synth, joint).all()


def test_synthetic_is_deterministic_by_seed() -> None:
    a, b, c = synthesize(n_subjects=2, seed=3), synthesize(n_subjects=2, seed=3), synthesize(n_subjects=2, seed=4)
    for joint in JOINTS:
        np.testing.assert_array_equal(joint_curves(a, joint), joint_curves(b, joint))
        assert not np.allclose(joint_curves(a, joint), joint_curves(c, joint))
    pd.testing.assert_series_equal(a["stride_time_s"], b["stride_time_s"])


def test_synthetic_shape_depends_on_speed_and_stride_time_falls() -> None:
    df = synthesize(n_subjects=10, speeds=(0.3, 1.5), cycles_per_speed=4, seed=1)
    slow = df["speed_m_s"] < 1
    knee = joint_curves(df, "knee_flexion")
    # faster walking: more knee flexion in loading response and swing, shorter strides in time
    assert knee[~slow].max(axis=1).mean() > knee[slow].max(axis=1).mean() + 3
    assert df.loc[~slow, "stride_time_s"].mean() < 0.7 * df.loc[slow, "stride_time_s"].mean()
    assert np.ptp(mean_curve("hip_flexion", 1.5)) > np.ptp(mean_curve("hip_flexion", 0.3))


def test_synthetic_has_subject_effects_and_stride_noise() -> None:
    df = synthesize(n_subjects=6, speeds=(1.0,), cycles_per_speed=6, seed=2)
    hip = joint_curves(df, "hip_flexion").mean(axis=1)  # mean angle per cycle
    by_subject = pd.Series(hip).groupby(df["subject_id"].to_numpy())
    within, between = by_subject.std().mean(), by_subject.mean().std()
    assert within > 0.01  # strides differ
    assert between > 3 * within  # subjects differ more than their strides


def test_synthetic_closes_the_cycle_and_keypoints_extract(synth: pd.DataFrame) -> None:
    for joint in JOINTS:
        curves = joint_curves(synth, joint)
        np.testing.assert_allclose(curves[:, 0], curves[:, -1], atol=1e-9)
        _, kept = extract_batch(curves, joint)
        assert kept.mean() >= 0.9, joint


def test_synthetic_joint_selection_and_bad_arguments() -> None:
    df = synthesize(n_subjects=1, cycles_per_speed=1, joints=("knee_flexion",))
    assert joint_present(df, "knee_flexion").all() and not joint_present(df, "hip_flexion").any()
    assert validate_table(df).ok
    with pytest.raises(ValueError):
        synthesize(speeds=(0.0,))
    with pytest.raises(ValueError):
        synthesize(joints=("ankle",))


def broken(df: pd.DataFrame, row: int, column: str, value: object) -> pd.DataFrame:
    out = df.copy()
    out[column] = out[column].astype(object)
    out.at[out.index[row], column] = value
    return out


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        ("knee_flexion_deg", np.zeros(100), "100 samples, expected 101"),
        ("hip_flexion_deg", np.r_[np.zeros(50), np.nan, np.zeros(50)], "non-finite values inside a present curve"),
        ("hip_abduction_deg", np.r_[np.zeros(100), np.inf], "non-finite"),
        ("knee_flexion_deg", np.full(N_SAMPLES, 170.0), "outside the physiological range"),
        ("hip_flexion_deg", np.full(N_SAMPLES, 0.6), None),  # radians-sized but in range: accepted
        ("height_m", 175.0, "implausible value 175"),
        ("mass_kg", -3.0, "implausible"),
        ("age_years", 300.0, "implausible"),
        ("speed_m_s", 12.0, "implausible"),
        ("speed_m_s", np.nan, "missing"),
        ("sex", "X", "not one of"),
        ("leg", "left", "not one of"),
        ("stride_time_s", "fast", "not a number"),
        ("subject_id", "", "empty"),
    ],
)
def test_validation_names_the_bad_row_and_column(synth: pd.DataFrame, column: str, value: object,
                                                 message: str | None) -> None:
    report = validate_table(broken(synth, 7, column, value))
    if message is None:
        assert report.ok
        return
    assert not report.ok
    assert report.bad_rows == [7]
    (issue,) = report.issues
    assert issue.row == 7 and issue.column == column and message in issue.message
    assert f"row 7, column {column}" in str(report)
    with pytest.raises(TableValidationError) as err:
        validate_table(broken(synth, 7, column, value), strict=True)
    assert err.value.report.bad_rows == [7]


def test_absent_curves_and_unknown_anthropometrics_are_fine(synth: pd.DataFrame) -> None:
    df = broken(synth, 3, "hip_flexion_deg", None)
    df = broken(df, 4, "hip_abduction_deg", np.full(N_SAMPLES, np.nan))
    df = broken(df, 5, "height_m", np.nan)
    df = broken(df, 5, "stride_time_s", np.nan)
    assert validate_table(df).ok


def test_missing_column_is_a_table_level_issue(synth: pd.DataFrame) -> None:
    report = validate_table(synth.drop(columns=["speed_m_s"]))
    assert [(i.row, i.column) for i in report.issues] == [(None, "speed_m_s")]


def test_write_table_round_trip_and_refuses_bad_tables(synth: pd.DataFrame, tmp_path: Path) -> None:
    df = broken(synth, 2, "hip_abduction_deg", None)
    path = write_table(df, tmp_path / "out" / "synthetic.parquet")
    back = load_tables([path])
    assert len(back) == len(df) and back["subject_key"].str.startswith("synthetic/").all()
    for joint in JOINTS:
        np.testing.assert_array_equal(joint_curves(back, joint), joint_curves(df, joint))
    assert not joint_present(back, "hip_abduction")[2]
    bad = broken(synth, 1, "knee_flexion_deg", np.zeros(5))
    with pytest.raises(TableValidationError, match="row 1, column knee_flexion_deg"):
        write_table(bad, tmp_path / "bad.parquet")
    assert not (tmp_path / "bad.parquet").exists()


def test_summary(synth: pd.DataFrame) -> None:
    info = summarize_table(synth)
    assert info["cycles"] == 120 and info["subjects"] == 8 and info["synthetic"]
    assert info["joints_present"] == {j: 120 for j in JOINT_COLUMN}
    assert sum(info["speed_classes_m_s"].values()) == 120


@needs_data(SCHREIBER, MOISSENET, BOVI)
def test_real_tables_pass_validation() -> None:
    df = load_tables([SCHREIBER, MOISSENET, BOVI])
    report = validate_table(df)
    assert report.ok, str(report)


def test_cli_synth_then_info(tmp_path: Path) -> None:
    from tests.conftest import run_exo

    out = tmp_path / "synthetic.parquet"
    done = run_exo("data", "synth", "-o", str(out), "--seed", "5", "--subjects", "3", "--speeds", "0.5", "1.0")
    assert done.returncode == 0, done.stdout + done.stderr
    df = load_tables([out])
    assert len(df) == 3 * 2 * 5 and (df["dataset"] == "synthetic").all()
    np.testing.assert_array_equal(joint_curves(df, "knee_flexion"),
                                  joint_curves(synthesize(3, (0.5, 1.0), 5, seed=5), "knee_flexion"))
    info = run_exo("data", "info", str(out))
    assert info.returncode == 0 and "[SYNTHETIC]" in info.stdout and "subjects 3" in info.stdout
    assert "knee_flexion 30" in info.stdout and "no problems" in info.stdout
    bad = run_exo("data", "synth", "-o", str(tmp_path / "x.parquet"), "--speeds", "9")
    assert bad.returncode == 2 and not (tmp_path / "x.parquet").exists()
