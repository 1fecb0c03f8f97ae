"""Kalman adaptation of the period prior to the pilot's observed cycles."""

from __future__ import annotations

import itertools
import math

import numpy as np

from services.period.adapt import AdaptSettings, PeriodAdapter

SETTINGS = AdaptSettings(process_std_log=0.01, obs_std_log=0.03)


def test_converges_to_pilot_8_percent_slower_within_5_strides():
    true_s = 1.08
    errors = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        adapter = PeriodAdapter.from_prior(1.0, 0.06, SETTINGS)
        for _ in range(5):
            assert adapter.observe(true_s * math.exp(rng.normal(0, SETTINGS.obs_std_log)))
        errors.append(abs(adapter.period_s - true_s) / true_s)
        assert adapter.adapted == 5
    assert np.mean(errors) < 0.02 and max(errors) < 0.05, errors  # the prior alone is 7.4 % off
    noiseless = PeriodAdapter.from_prior(1.0, 0.06, SETTINGS)
    stds = [noiseless.std_s]
    for _ in range(5):
        noiseless.observe(true_s)
        stds.append(noiseless.std_s)
    assert abs(noiseless.period_s - true_s) / true_s < 0.01
    assert all(b < a for a, b in itertools.pairwise(stds)), "uncertainty must shrink"


def test_reset_to_new_prior_on_speed_change():
    adapter = PeriodAdapter.from_prior(1.0, 0.06, SETTINGS)
    for _ in range(6):
        adapter.observe(1.1)
    assert adapter.period_s > 1.07
    adapter.reset(1.6, 0.08)
    assert adapter.period_s == 1.6 and adapter.adapted == 0 and adapter.prior_s == 1.6
    assert math.isclose(adapter.log_std, 0.08)


def test_outliers_rejected_and_counted_then_relock_on_consistent_evidence():
    adapter = PeriodAdapter.from_prior(1.0, 0.05, SETTINGS)
    for bad in (2.5, float("nan"), 12.0, 0.1):
        assert not adapter.observe(bad)
    assert adapter.outliers == 4 and adapter.period_s == 1.0 and adapter.adapted == 0
    assert adapter.observe(1.02) and adapter.adapted == 1
    # the prior was badly wrong (e.g. a very slow pilot): consistent strides far away take over
    for value in (1.6, 1.62, 1.58):
        assert not adapter.observe(value)
    assert adapter.relocks == 1 and abs(adapter.period_s - 1.6) < 0.02
    assert adapter.observe(1.61)


def test_adapted_errors_flag_targets_that_repeat_an_observed_measurement():
    import pandas as pd

    from services.period.evaluate import adapted_errors
    from services.period.model import PeriodPrediction

    # one condition: the 4th cycle repeats the 3rd's value (one trial cadence stored twice), the 5th is new
    times = np.array([1.00, 1.02, 1.05, 1.05, 1.10])
    rows = pd.DataFrame({"stride_time_s": times, "speed_condition": ["s1"] * 5})
    n = len(times)
    prior = PeriodPrediction(period_s=np.full(n, 1.0), std_s=np.full(n, 0.05), lower_s=np.full(n, 0.9),
                             upper_s=np.full(n, 1.1), log_std=np.full(n, 0.05), extrapolated=np.zeros(n, bool))
    errors, distinct = adapted_errors(rows, prior, AdaptSettings())
    assert len(errors) == 2 and distinct.tolist() == [False, True]
    assert np.all(errors > 0) and np.all(errors < 0.1)
