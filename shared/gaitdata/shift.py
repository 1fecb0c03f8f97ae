"""Domain shifts of a stride table: what another lab's marker model or an exoskeleton's encoders do to
the joint angles the models were trained on (`exo eval` section `robustness`).

A shift maps each joint's angle a to gain × a + offset (degrees): a constant offset is another joint
zero or another hip-flexion reference frame; a gain is a transmission or scaling error. Angle noise
(white, per sample) and a period error (the period input × `period_scale`) are applied by the
sections themselves, where the samples are played.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from shared.gaitdata.table import JOINT_COLUMN, joint_present, person_groups
from shared.keys import JOINTS, JointName


@dataclass(frozen=True)
class DomainShift:
    name: str
    offset_deg: dict[JointName, float] = field(default_factory=dict)
    gain: float = 1.0
    noise_deg: float = 0.0
    period_scale: float = 1.0

    def angles(self, joint: JointName, deg: np.ndarray) -> np.ndarray:
        return self.gain * np.asarray(deg, dtype=float) + self.offset_deg.get(joint, 0.0)

    def apply(self, df: pd.DataFrame) -> pd.DataFrame:
        """A copy of `df` with every joint curve shifted (noise and period are not table properties)."""
        if self.gain == 1.0 and not any(self.offset_deg.values()):
            return df
        out = df.copy()
        for joint, column in JOINT_COLUMN.items():
            out[column] = [self.angles(joint, np.asarray(v, dtype=float)) for v in df[column]]
        return out


def standard_shifts(offsets_deg: Sequence[float] = (-10.0, -5.0, 5.0, 10.0), gains: Sequence[float] = (0.9, 1.1),
                    noise_deg: float = 1.0, period_scales: Sequence[float] = (0.9, 1.1)) -> list[DomainShift]:
    """`none`, then each joint's offsets, all joints' offsets, gains, angle noise and period errors."""
    shifts = [DomainShift("none")]
    for joint in JOINTS:
        shifts += [DomainShift(f"{joint}{o:+g}deg", {joint: o}) for o in offsets_deg]
    shifts += [DomainShift(f"all{o:+g}deg", dict.fromkeys(JOINTS, o)) for o in offsets_deg]
    shifts += [DomainShift(f"gain{g:g}", gain=g) for g in gains]
    if noise_deg > 0:
        shifts.append(DomainShift(f"noise{noise_deg:g}deg", noise_deg=noise_deg))
    shifts += [DomainShift(f"period{100 * (s - 1):+.0f}pct", period_scale=s) for s in period_scales]
    return shifts


def sample_persons(df: pd.DataFrame, persons: int, cycles_per_person: int) -> pd.DataFrame:
    """A small, deterministic slice for the robustness runs: the persons with the most joints first
    (so the hip + knee sub-models are scored), then by key; per person and number of joints present up
    to `cycles_per_person` cycles spread over their speeds."""
    groups = person_groups(df)
    n_joints = np.sum([joint_present(df, j) for j in JOINTS], axis=0)
    richness = pd.Series(n_joints).groupby(groups).max()
    chosen = sorted(richness.index, key=lambda g: (-richness[g], g))[:persons]
    speed = df["speed_m_s"].to_numpy(dtype=float)
    keep: list[int] = []
    for g in chosen:
        for k in range(1, len(JOINTS) + 1):
            idx = np.flatnonzero((groups == g) & (n_joints == k))
            if len(idx) == 0:
                continue
            idx = idx[np.argsort(speed[idx], kind="stable")]
            picks = np.unique(np.linspace(0, len(idx) - 1, min(cycles_per_person, len(idx))).round().astype(int))
            keep.extend(idx[picks].tolist())
    return df.iloc[np.sort(keep)].reset_index(drop=True)
