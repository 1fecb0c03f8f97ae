"""A phase model re-referenced to a site's gait events (issue 37 item 3, docs/phase.md "the phase
convention"): the published phase moves by `phase_offset`, the loop does not; `exo eval --fit-offset`
fits it on a table with its own events and scores other cycles with it."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from services.phase.core import PhaseCore
from services.phase.net import ModelLoadError, PhaseModelSet, load_model_set
from shared import keys
from shared.config import Config
from tests.conftest import SCHREIBER, needs_data, run_exo
from tests.test_phase_core import cycle_messages

OFFSET = 0.13


@needs_data(SCHREIBER)
def test_the_offset_moves_the_published_phase_and_says_so(cfg: Config) -> None:
    own, moved = PhaseCore(cfg), PhaseCore(cfg)
    moved.models.phase_offset = OFFSET  # the estimators share the model set
    msgs, _ = cycle_messages("left", ("knee_flexion",), reps=3)
    pairs = []
    for t_ns, msg, _truth in msgs:
        [(_, a)], [(_, b)] = own.handle("k", msg, t_ns), moved.handle("k", msg, t_ns)
        pairs.append((a, b))
    assert [a["valid"] for a, _ in pairs] == [b["valid"] for _, b in pairs] and any(a["valid"] for a, _ in pairs)
    shift = np.array([(b["phase"] - a["phase"]) % 1.0 for a, b in pairs])
    assert np.allclose(shift, OFFSET, atol=1e-9)
    assert {a["phase_offset"] for a, _ in pairs} == {0.0} and {b["phase_offset"] for _, b in pairs} == {OFFSET}
    silent = moved.tick(msgs[-1][0] + 10**9)
    assert silent and all(f["phase_offset"] == OFFSET for k, f in silent if k == keys.gait_phase("left"))


def test_an_offset_beyond_half_a_cycle_or_not_finite_is_refused(cfg: Config) -> None:
    models, _ = load_model_set(cfg.model_path("phase"))
    for bad in (0.6, -0.51, float("nan")):
        with pytest.raises(ModelLoadError, match="phase_offset"):
            PhaseModelSet(models.nets, phase_offset=bad)


def _moved_table(path, rows: pd.DataFrame, later_pct: int) -> None:
    """The cycles as a site would cut them whose event comes `later_pct` % after the tables' heel
    strike: sample k of the site's cycle is sample k + later_pct of ours (101 samples, 100 = 0)."""
    out = rows.copy()
    for col in ("hip_flexion_deg", "hip_abduction_deg", "knee_flexion_deg"):
        out[col] = [np.append(np.roll(np.asarray(v)[:100], -later_pct), np.roll(np.asarray(v)[:100], -later_pct)[0])
                    for v in out[col]]
    out.to_parquet(path)


@needs_data(SCHREIBER)
def test_fit_offset_on_a_sites_events_and_score_other_cycles_with_it(tmp_path) -> None:
    df = pd.read_parquet(SCHREIBER)
    persons = sorted(df["subject_id"].unique())
    fit_rows = df[df["subject_id"].isin(persons[:4])].head(12)
    score_rows = df[df["subject_id"].isin(persons[6:])].head(12)
    fit_table, score_table = tmp_path / "site_fit.parquet", tmp_path / "site_score.parquet"
    _moved_table(fit_table, fit_rows, 3)
    _moved_table(score_table, score_rows, 3)
    model = tmp_path / "site" / "phase.pt"

    refused = run_exo("eval", "--fit-offset", str(score_table), "--fit-offset-out", str(model),
                      "--data", str(score_table), "--only", "phase", "--json", str(tmp_path / "x.json"), timeout=120)
    assert refused.returncode == 2 and "never fitted on data used to score it" in refused.stderr, refused.stderr
    assert not model.exists()

    before = run_exo("eval", "--data", str(score_table), "--only", "phase", "--json", str(tmp_path / "before.json"),
                     timeout=600)
    assert before.returncode == 0, before.stderr[-2000:]
    done = run_exo("eval", "--fit-offset", str(fit_table), "--fit-offset-out", str(model), "--data", str(score_table),
                   "--only", "phase", "--json", str(tmp_path / "after.json"), timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    lead, after = json.loads(before.stdout)["phase"], json.loads(done.stdout)
    fit = after["phase_offset_fit"]
    # Our 0 % comes 3 % before the site's: the models lead the site's events by ~3 %; the fit undoes it.
    assert 2.0 < lead["bias_pct"] < 4.5, lead["bias_pct"]
    assert fit["joint_set"] == "hip_flexion+hip_abduction+knee_flexion" and fit["cycles"] == 12
    assert -0.045 < fit["phase_offset"] < -0.02, fit
    # What is left is the two groups of people's own difference (measured: +3.5 % -> +0.8 %).
    assert abs(after["phase"]["bias_pct"]) < min(1.2, lead["bias_pct"] / 3), after["phase"]["bias_pct"]
    assert after["phase"]["model"] == str(model)
    assert after["phase"]["rmse_pct"] < lead["rmse_pct"]
    reloaded, header = load_model_set(model)
    assert reloaded.phase_offset == fit["phase_offset"] and header["meta"]["phase_offset_fit"]["tables"] == [
        str(fit_table)]
