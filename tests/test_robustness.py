"""`exo eval --robustness`: domain shifts of a stride table and the phase / trajectory re-runs under them."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import exo_cmd

from exo.robustness import robustness
from shared.config import load_config
from shared.gaitdata import joint_curves, load_tables, person_groups, write_table
from shared.gaitdata.shift import DomainShift, sample_persons, standard_shifts
from shared.gaitdata.synth import synthesize

MODELS = Path(__file__).resolve().parents[1] / "models"


def _table(tmp_path: Path, df: pd.DataFrame) -> pd.DataFrame:
    """`df` as `exo eval` sees it: written as a standard table and read back (subject keys added)."""
    path = tmp_path / f"t{len(list(tmp_path.glob('*.parquet')))}.parquet"
    write_table(df, path)
    return load_tables([path])


def test_shift_maps_each_joint_by_gain_and_offset_and_keeps_absent_joints_absent():
    df = synthesize(n_subjects=2, speeds=(1.0,), cycles_per_speed=2, joints=("hip_flexion", "knee_flexion"))
    shift = DomainShift("x", {"knee_flexion": 10.0}, gain=1.1)
    out = shift.apply(df)
    np.testing.assert_allclose(joint_curves(out, "knee_flexion"), 1.1 * joint_curves(df, "knee_flexion") + 10.0)
    np.testing.assert_allclose(joint_curves(out, "hip_flexion"), 1.1 * joint_curves(df, "hip_flexion"))
    assert np.isnan(joint_curves(out, "hip_abduction")).all()
    assert DomainShift("none").apply(df) is df
    np.testing.assert_array_equal(joint_curves(df, "knee_flexion"), joint_curves(synthesize(
        n_subjects=2, speeds=(1.0,), cycles_per_speed=2, joints=("hip_flexion", "knee_flexion")), "knee_flexion"))
    names = [s.name for s in standard_shifts()]
    assert len(names) == len(set(names)) == 22 and names[0] == "none"
    assert {"knee_flexion-10deg", "all+5deg", "gain0.9", "noise1deg", "period+10pct", "period-10pct"} <= set(names)


def test_sample_persons_takes_the_richest_persons_and_spreads_their_cycles_over_speed(tmp_path: Path):
    rich = _table(tmp_path, synthesize(n_subjects=2, speeds=(0.5, 1.0, 1.5), cycles_per_speed=2))
    knee = synthesize(n_subjects=3, speeds=(1.0,), cycles_per_speed=2, seed=1, joints=("knee_flexion",))
    knee["subject_id"] = "K" + knee["subject_id"].astype(str)
    df = pd.concat([_table(tmp_path, knee), rich], ignore_index=True)
    sub = sample_persons(df, persons=2, cycles_per_person=3)
    assert set(person_groups(sub)) == set(person_groups(rich))  # all joints first
    assert len(sub) == 6 and sorted(sub["speed_m_s"].round(1).unique()) == [0.5, 1.0, 1.5]


@pytest.mark.skipif(not (MODELS / "phase.pt").is_file(), reason="shipped models absent")
def test_robustness_reruns_phase_and_trajectory_under_each_shift(tmp_path: Path):
    cfg = load_config(environ={})
    df = _table(tmp_path, synthesize(n_subjects=2, speeds=(1.0,), cycles_per_speed=2))
    shifts = [DomainShift("none"), DomainShift("knee+10", {"knee_flexion": 10.0}),
              DomainShift("noise", noise_deg=1.0), DomainShift("period", period_scale=1.1)]
    out = robustness(df, MODELS, cfg, ("phase", "trajectory"), 1, 2, tmp_path / "plots", shifts)
    assert out["cycles"] == 2 and len(out["persons"]) == 1
    none, knee = out["shifts"]["none"], out["shifts"]["knee+10"]
    assert set(none["phase"]) == {"knee_flexion", "hip_flexion+hip_abduction+knee_flexion"}
    assert set(none["trajectory"]) == {"hip_flexion", "hip_abduction", "knee_flexion"}
    assert knee["phase"]["knee_flexion"]["rmse_pct"] != none["phase"]["knee_flexion"]["rmse_pct"]
    assert knee["trajectory"]["hip_flexion"] == none["trajectory"]["hip_flexion"]  # only the knee moved
    assert out["shifts"]["noise"]["phase"]["knee_flexion"]["rmse_pct"] != none["phase"]["knee_flexion"]["rmse_pct"]
    for shift in out["shifts"].values():
        for joint in shift["trajectory"].values():
            assert joint["unsafe"] == 0 and 0 <= joint["fallbacks_share"] <= 1
            assert joint["first_cycle"]["unsafe"] == 0 and 0 <= joint["first_cycle"]["fallbacks_share"] <= 1
            assert np.isfinite(joint["rel_rmse_mean_within_limits"])
    worst = out["summary"]["offsets_10deg"]["phase_knee_flexion_delta_pp"]
    assert worst["shift"] == "knee+10" and worst["value"] == pytest.approx(
        knee["phase"]["knee_flexion"]["rmse_pct"] - none["phase"]["knee_flexion"]["rmse_pct"])
    assert [Path(p).name for p in out["plots"]] == ["robustness.png"] and Path(out["plots"][0]).stat().st_size > 0


@pytest.mark.skipif(not (MODELS / "phase.pt").is_file(), reason="shipped models absent")
def test_eval_cli_writes_the_robustness_section_and_its_plot(tmp_path: Path):
    import json

    from conftest import run_exo

    table = tmp_path / "small.parquet"
    write_table(synthesize(n_subjects=2, speeds=(1.0,), cycles_per_speed=1), table)
    done = run_exo("eval", "--data", str(table), "--json", str(tmp_path / "e.json"), "--plots", str(tmp_path / "p"),
                   "--only", "phase", "--robustness", "--robustness-persons", "1", "--robustness-cycles", "1",
                   timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    rob = json.loads((tmp_path / "e.json").read_text())["robustness"]
    assert rob["cycles"] == 1 and len(rob["shifts"]) == 22 and "trajectory" not in rob["shifts"]["none"]
    assert (tmp_path / "p" / "robustness" / "robustness.png").stat().st_size > 0


def test_eval_refuses_an_empty_robustness_slice(tmp_path: Path):
    done = subprocess.run(exo_cmd("eval", "--data", str(tmp_path / "none.parquet"), "--json", str(tmp_path / "o.json"),
                                  "--robustness", "--robustness-persons", "0"), capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2 and "--robustness-persons" in done.stderr and not (tmp_path / "o.json").exists()


def test_cross_pipeline_trains_on_one_pipeline_and_scores_the_shared_persons_on_both(tmp_path: Path):
    """Issue 16: the persons in both Rehazenter tables, their knee from two pipelines (here synthetic:
    the second pipeline reads the knee 4 deg more flexed)."""
    from exo.cross_pipeline import OTHER_PIPELINE, TRAIN_PIPELINE, cross_pipeline

    train = synthesize(n_subjects=4, speeds=(0.8, 1.2), cycles_per_speed=2, seed=1).assign(dataset=TRAIN_PIPELINE)
    other = train[train["subject_id"].isin(sorted(set(train["subject_id"]))[:2])].assign(dataset=OTHER_PIPELINE)
    other["knee_flexion_deg"] = [np.asarray(c) + 4.0 for c in other["knee_flexion_deg"]]
    df = _table(tmp_path, pd.concat([train, other], ignore_index=True))
    out = cross_pipeline(df, load_config(environ={}), ("phase", "trajectory"))
    assert out["persons"] == sorted(set(other["subject_id"])) and out["train_persons"] == 2
    assert out["pipeline_difference"]["offset_deg_median"] == pytest.approx(4.0, abs=1e-6)
    phase, trajectory = out["phase_knee_only"], out["trajectory_knee"]
    assert phase["same_pipeline"]["cycles"] == phase["other_pipeline"]["cycles"] == 8
    # The phase model is offset-invariant (issue 16): a pipeline that differs by a constant knee offset
    # scores the same. (Asserting a difference here contradicted the design it tests: issue 38.)
    assert phase["other_pipeline"]["rmse_pct"] == pytest.approx(phase["same_pipeline"]["rmse_pct"], rel=1e-6)
    assert trajectory["same_pipeline"]["n"] > 0 and trajectory["other_pipeline"]["unsafe"] == 0
    assert "skipped" in cross_pipeline(df[df["dataset"] == TRAIN_PIPELINE], load_config(environ={}), ("phase",))
