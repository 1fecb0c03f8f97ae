"""PeriodCore driven directly, the `exo service period` process, and the `exo pilot` CLI, on a real router."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import exo_cmd, run_exo, set_args, wait_for

from services.period.core import PeriodCore
from services.period.gp import ARTIFACT_KIND, ARTIFACT_VERSION
from services.period.model import PeriodRegressor
from shared import keys
from shared.artifact import ModelLoadError, save_artifact
from shared.config import load_config
from shared.messages import GaitPeriod, GaitPhase, PilotProfile, WalkCommand
from shared.node import Node
from shared.pilot_state import read_profile, write_profile
from shared.service import run_core

SEC = 1_000_000_000


def tiny_period_artifact(models_dir: Path) -> Path:
    """A real PeriodRegressor fitted on a synthetic cadence law (seconds, not minutes, to train)."""
    rng = np.random.default_rng(0)
    X, y = [], []
    for s in range(8):
        age, sex, height = rng.uniform(20, 60), float(s % 2), rng.uniform(1.6, 1.9)
        for speed in np.linspace(0.3, 1.6, 5):
            X.append([age, sex, height, 50 + 45 * (s % 4) / 3, speed])
            y.append(1.05 * speed**-0.45 * np.exp(rng.normal(0, 0.03)))
    model = PeriodRegressor(kernel="dot_product").fit(np.array(X), np.array(y))
    return save_artifact(models_dir / "period.joblib", ARTIFACT_KIND, ARTIFACT_VERSION,
                         {"gp": model.gp_.to_dict(), "adapt": {"obs_std_log": 0.03}}, {"training_groups": []})


@pytest.fixture
def period_overrides(overrides, tmp_path):
    tiny_period_artifact(tmp_path / "models")
    return {**overrides, "models.dir": str(tmp_path / "models")}


@pytest.fixture
def period_cfg(period_overrides):
    return load_config(overrides=period_overrides, environ={})


def phase(leg: str, cycle: int, last_cycle_s: float | None, t_ns: int) -> GaitPhase:
    return GaitPhase(stamp_ns=t_ns, source="phase", seq=cycle, leg=leg, phase=0.01, uncertainty=0.01, valid=True,
                     cycle=cycle, last_cycle_s=last_cycle_s)


def test_core_prior_adaptation_reset_and_stale_cycles(period_cfg):
    core = PeriodCore(period_cfg)
    assert core.tick_hz == period_cfg.rates.period_publish_hz and core.profile["sex"] == period_cfg.pilot.sex
    [(key, first)] = core.tick(0)
    assert key == keys.GAIT_PERIOD and first["speed_m_s"] == period_cfg.pilot.speed_m_s
    GaitPeriod(stamp_ns=0, source="t", seq=0, **first)  # schema-valid
    profile = PilotProfile(stamp_ns=1, source="pilot", seq=0, age_years=30, sex="F", height_m=1.7, mass_kg=62)
    [(_, out)] = core.handle(keys.PILOT_PROFILE, profile, 1 * SEC)
    assert core.handle(keys.PILOT_PROFILE, profile, 2 * SEC) == []  # unchanged: nothing new to say
    [(_, out)] = core.handle(keys.PILOT_COMMAND, WalkCommand(stamp_ns=3 * SEC, source="pilot", seq=0,
                                                             mode="walk", speed_m_s=1.0), 3 * SEC)
    prior = out["prior_s"]
    assert out["period_s"] == prior and out["adapted_cycles"] == 0 and not out["extrapolated"]
    pilot_s = prior * 1.08  # this pilot walks 8 % slower than the prior says
    t = 3 * SEC
    assert core.handle(keys.gait_phase("left"), phase("left", 4, 0.9, t), t) == []  # first report: unknown cycle
    outputs = []
    for cycle in range(5, 11):
        t += int(pilot_s * SEC)
        outputs += core.handle(keys.gait_phase("left"), phase("left", cycle, pilot_s, t), t)
    assert len(outputs) == 6 and abs(outputs[-1][1]["period_s"] / pilot_s - 1) < 0.02  # prior: 7.4 % off
    assert core.handle(keys.gait_phase("left"), phase("left", 12, 4.5, t + SEC), t + SEC) == []
    assert core.health()["counters"]["outliers"] == 1
    old = GaitPhase(stamp_ns=t, source="phase", seq=0, leg="right", phase=0.1, uncertainty=0.01, valid=True, cycle=3)
    core.handle(keys.gait_phase("right"), old, t)
    assert core.handle(keys.gait_phase("right"), phase("right", 4, pilot_s, t), t + 2 * SEC) == []
    assert core.health()["counters"]["stale"] == 1
    # speed change: back to the new prior; a cycle that began before the change is not fused
    t_change = t + SEC
    [(_, reset)] = core.handle(keys.PILOT_COMMAND, WalkCommand(stamp_ns=t_change, source="pilot", seq=1,
                                                               mode="walk", speed_m_s=0.5), t_change)
    assert reset["period_s"] == reset["prior_s"] > prior and reset["adapted_cycles"] == 0
    t_end = t_change + int(0.5 * SEC)
    assert core.handle(keys.gait_phase("left"), phase("left", 13, 1.5, t_end), t_end) == []
    [(_, slow)] = core.tick(t_end)
    assert slow["adapted_cycles"] == 0


def test_core_extrapolates_loudly_and_reads_persisted_profile(period_cfg):
    write_profile(period_cfg, {"age_years": 41, "sex": "F", "height_m": 1.62, "mass_kg": 58})
    core = PeriodCore(period_cfg)
    assert core.profile == {"age_years": 41.0, "sex": "F", "height_m": 1.62, "mass_kg": 58.0}
    [(_, out)] = core.handle(keys.PILOT_COMMAND, WalkCommand(stamp_ns=1, source="p", seq=0, mode="walk",
                                                             speed_m_s=0.05), 1)
    assert out["extrapolated"] and period_cfg.period.min_s <= out["period_s"] <= period_cfg.period.max_s
    assert core.health()["state"] == "degraded"
    Path(period_cfg.pilot.state_file).write_text("[profile]\nage_years = 'old'\n")
    assert PeriodCore(period_cfg).profile["age_years"] == period_cfg.pilot.age_years  # corrupt: config default


def test_missing_or_corrupt_artifact_refuses_to_start(cfg, tmp_path, capsys):
    bad = load_config(overrides={"models.dir": str(tmp_path / "none")}, environ={})
    with pytest.raises(ModelLoadError, match="missing"):
        PeriodCore(bad)
    assert run_core(PeriodCore, bad, duration_s=0.1) == 2
    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "period.joblib").write_bytes(b"garbage")
    assert run_core(PeriodCore, bad, duration_s=0.1) == 2




def test_period_service_process_and_pilot_cli(router, period_cfg, period_overrides):
    child = subprocess.Popen(exo_cmd(*set_args(period_overrides), "service", "period", "--duration", "40"),
                             stderr=subprocess.PIPE, text=True)
    try:
        with Node("tester", period_cfg) as node:
            periods: list[GaitPeriod] = []
            commands: list[WalkCommand] = []
            profiles: list[PilotProfile] = []
            lock = threading.Lock()
            node.subscribe(keys.GAIT_PERIOD, lambda m, k: (lock.acquire(), periods.append(m), lock.release()))
            node.subscribe(keys.PILOT_COMMAND, lambda m, k: commands.append(m))
            node.subscribe(keys.PILOT_PROFILE, lambda m, k: profiles.append(m))
            assert wait_for(lambda: periods), "no steady GaitPeriod from the service"
            # the CLI is the pilot: one profile, one command, each delivered once
            result = run_exo(*set_args(period_overrides), "pilot", "profile", "--age", "30", "--sex", "F",
                             "--height", "1.70", "--mass", "62", timeout=60)
            assert result.returncode == 0, result.stderr
            result = run_exo(*set_args(period_overrides), "pilot", "command", "--mode", "walk", "--speed", "0.9",
                             timeout=60)
            assert result.returncode == 0, result.stderr
            assert wait_for(lambda: any(p.speed_m_s == 0.9 for p in periods))
            assert len(commands) == 1 and commands[0].mode == "walk" and commands[0].speed_m_s == 0.9
            assert commands[0].source == "pilot"
            assert len(profiles) == 1 and profiles[0].height_m == 1.7 and profiles[0].sex == "F"
            assert read_profile(period_cfg)[0]["mass_kg"] == 62.0
            expected = PeriodCore(period_cfg).model.predict_one(30, "F", 1.7, 62, 0.9)[0]
            with lock:
                latest = [p for p in periods if p.speed_m_s == 0.9][-1]
            assert abs(latest.prior_s - expected) < 1e-9 and latest.source == "period"
            bad = run_exo(*set_args(period_overrides), "pilot", "command", "--mode", "walk", "--speed", "7",
                          timeout=60)
            assert bad.returncode == 2 and "invalid input" in bad.stderr
            time.sleep(0.3)
            assert len(commands) == 1, "an invalid command must not be published"
            assert child.poll() is None
    finally:
        child.terminate()
        _, err = child.communicate(timeout=15)
    assert child.returncode == 0, err[-2000:]
