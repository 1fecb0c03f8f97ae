"""Per-model inference latency on one core: phase per sample (and the thesis GPR baseline beside it),
period per prediction, trajectory per 6-joint update. Inputs come from a synthetic stride table, so
the benchmark runs wherever the shipped models are, with or without ../shared/data.

    taskset -c 0 .venv/bin/python bench/bench_models.py [--json out.json]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.env import print_and_save
from shared.config import Config, load_config
from shared.gaitdata.synth import synthesize


def _stats_us(samples_us: np.ndarray | list[float]) -> dict[str, float]:
    arr = np.asarray(samples_us, dtype=float)
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99)), "n": int(arr.size)}


def bench_phase(cfg: Config, model_dir: Path) -> tuple[dict[str, float], dict[str, float]]:
    """(ours per sample, the baseline GPR per sample), µs, both on the same hip+knee cycles."""
    from services.phase.evaluate import rows_with, stream_rows
    from services.phase.net import load_model_set
    from services.phase.playback import cycle_splines

    models, _ = load_model_set(model_dir / cfg.models.phase)
    df = synthesize(n_subjects=2, speeds=(0.4, 0.8, 1.2), cycles_per_speed=2, seed=1)
    joints = models.joint_sets[0]
    rows = rows_with(df, joints)
    results = stream_rows(models, cfg, df, joints, rows, desc="phase bench")
    ours = np.concatenate([r["latency_ns"] for r in results]) / 1e3
    baseline = models.baseline("+".join(joints))
    base_us: list[float] = []
    if baseline is not None:
        sub = df.iloc[rows].reset_index(drop=True)
        for r, spl in zip(results, cycle_splines(sub, joints), strict=True):
            x = np.hstack([spl.angle(r["truth"]), spl.slope(r["truth"])])
            for i in range(0, len(x), max(1, len(x) // 40)):
                t0 = time.perf_counter_ns()
                baseline.predict(x[i:i + 1])
                base_us.append((time.perf_counter_ns() - t0) / 1e3)
    return _stats_us(ours), (_stats_us(base_us) if base_us else {"p50": float("nan"), "p99": float("nan")})


def bench_period(cfg: Config, model_dir: Path, repeats: int = 500) -> dict[str, float]:
    from services.period.gp import load_period_model

    model, _settings, _ = load_period_model(model_dir / cfg.models.period)
    rng = np.random.default_rng(0)
    lat = []
    for _ in range(repeats):
        speed = float(rng.uniform(0.2, 1.8))
        t0 = time.perf_counter_ns()
        model.predict_one(30.0, "F", 1.70, 62.0, speed)
        lat.append((time.perf_counter_ns() - t0) / 1e3)
    return _stats_us(lat)


def bench_trajectory6(model_dir: Path) -> dict[str, float]:
    from bench.bench_trajectory import bench_trajectory

    update = bench_trajectory(model_dir)["update_6_joints"]
    return {"p50": update["p50_us"], "p99": update["p99_us"]}


def bench_models(model_dir: Path | None = None) -> dict[str, Any]:
    """The `inference` and `baseline` sections of `exo bench --json`."""
    cfg = load_config(environ={})
    model_dir = model_dir or cfg.resolve(cfg.models.dir)
    phase, baseline = bench_phase(cfg, model_dir)
    return {
        "inference": {"phase_us": phase, "period_us": bench_period(cfg, model_dir),
                      "trajectory6_us": bench_trajectory6(model_dir)},
        "baseline": {"gpr_phase_us": baseline},
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=Path, default=None)
    parser.add_argument("--json")
    args = parser.parse_args()
    print_and_save(bench_models(args.models), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
