"""A small synthetic standard stride table and a quickly trained trajectory artifact, for tests that
must not depend on ../shared/data or on the shipped model (real code paths, tiny sizes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline

from shared.config import Config

# (phase, angle deg) anchors of a plausible curve per joint; the extrema sit in the expected windows
SHAPES = {
    "knee_flexion": [(0.0, 5.0), (0.12, 18.0), (0.4, 3.0), (0.72, 62.0), (1.0, 5.0)],
    "hip_flexion": [(0.0, 28.0), (0.5, -8.0), (0.85, 32.0), (1.0, 28.0)],
    "hip_abduction": [(0.0, 0.0), (0.15, -6.0), (0.65, 5.0), (1.0, 0.0)],
}
PHASE = np.linspace(0.0, 1.0, 101)


def synthetic_curve(joint: str, speed: float, offset_deg: float = 0.0) -> np.ndarray:
    x, y = (np.array(v) for v in zip(*SHAPES[joint], strict=True))
    y = (y - y.mean()) * (0.7 + 0.3 * speed) + y.mean() + offset_deg
    return CubicSpline(x, y, bc_type="periodic")(PHASE)


def synthetic_table(n_subjects: int = 6, cycles_per_subject: int = 6, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_subjects):
        height = 1.6 + 0.05 * s
        offset = rng.normal(0, 2)
        for k in range(cycles_per_subject):
            speed = 0.4 + 0.2 * k
            row = {"dataset": "synthetic", "subject_id": f"S{s:02d}", "age_years": 25.0 + 3 * s,
                   "sex": "MF"[s % 2], "height_m": height, "mass_kg": 60.0 + 4 * s, "speed_m_s": speed,
                   "incline_deg": 0.0, "leg": "L", "stride_index": k, "stride_time_s": 1.6 - 0.3 * speed}
            for joint in SHAPES:
                row[f"{joint}_deg"] = synthetic_curve(joint, speed, offset) + rng.normal(0, 0.2, 101)
            rows.append(row)
    return pd.DataFrame(rows)


def write_table(path: Path, **kw) -> Path:
    synthetic_table(**kw).to_parquet(path)
    return path


def build_artifact(model_dir: Path, cfg: Config, epochs: int = 5) -> Path:
    """Train a tiny model on the synthetic table and save it as `model_dir/<models.trajectory>`."""
    from services.trajectory.data import cycles
    from services.trajectory.generator import pack_joint, save_model
    from services.trajectory.train import fit_joint
    from shared.gaitdata import load_tables

    table = write_table(model_dir / "synthetic.parquet")
    df = load_tables([table])
    packed = {}
    for joint in SHAPES:
        jm, _, linear = fit_joint(cycles(df, joint), {"epochs": epochs, "hidden": (16, 16)}, seed=0)  # type: ignore[arg-type]
        packed[joint] = pack_joint(jm.net, jm.population, linear, 1.0, history_noise=jm.history_noise,
                                   domain_offset_var=jm.domain_offset_var)
    return save_model(model_dir / cfg.models.trajectory, packed, {"leave_subjects_out": {}, "subjects": []})
