"""What the simulated joints do: replay a real gait cycle, or follow setpoints like an actuator."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np
import pandas as pd

from shared import keys
from shared.config import Config, JointLimits
from shared.gaitdata.table import N_SAMPLES, joint_curves, joint_present, load_tables, standard_table_paths
from shared.keys import JointName, Leg

SELF_SELECTED_CONDITION = "C4"  # schreiber2019's self-selected speed condition
RIGHT_LEG_PHASE_OFFSET = 0.5  # right heel strike half a cycle after the left one
ACTUATOR_TAU_S = 0.03  # first-order lag of the simulated drives


@dataclass
class GaitCycle:
    """One gait cycle of one subject, both legs, the three joints, degrees on 101 samples."""

    subject_key: str
    speed_m_s: float
    stride_time_s: float
    curves_deg: dict[tuple[Leg, JointName], np.ndarray]
    profile: dict[str, object] | None  # PilotProfile fields, None where the table lacks them
    synthetic: bool = False


def _complete_rows(df: pd.DataFrame) -> pd.DataFrame:
    mask = ~df["is_group_mean"].to_numpy()
    for joint in keys.JOINTS:
        mask &= joint_present(df, joint)
    return df[mask]


def load_replay_table(cfg: Config) -> tuple[pd.DataFrame, bool]:
    """The standard tables of `cfg.data_dir`, or synthetic cycles where no real data exists."""
    paths = standard_table_paths(cfg.data_dir)
    if paths:
        df = _complete_rows(load_tables(paths))
        if len(df):
            return df, False
    try:
        from shared.gaitdata.synth import synthesize  # type: ignore[import-not-found]
    except ImportError as exc:
        raise RuntimeError(f"no gait table with all three joints in {cfg.data_dir} and no synthesizer") from exc
    df = synthesize(n_subjects=1, seed=cfg.sim.seed)
    if "is_group_mean" not in df.columns:
        df["is_group_mean"] = False
    if "subject_key" not in df.columns:
        df["subject_key"] = df["dataset"].astype(str) + "/" + df["subject_id"].astype(str)
    return _complete_rows(df), True


def select_cycle(df: pd.DataFrame, subject: str = "", speed_m_s: float = 0.0, synthetic: bool = False) -> GaitCycle:
    """The subject's trial at the speed nearest `speed_m_s` (0: self-selected, else the median)."""
    if subject:
        rows = df[(df["subject_id"].astype(str) == subject) | (df["subject_key"] == subject)]
        if rows.empty:
            raise ValueError(f"subject {subject!r} has no cycle with all three joints")
    else:
        rows = df[df["subject_key"] == sorted(df["subject_key"].unique())[0]]
    trial = rows["trial_id"] if "trial_id" in rows.columns else rows.index.astype(str)
    rows = rows.assign(_trial=trial.to_numpy())
    trial_speed = rows.groupby("_trial")["speed_m_s"].mean()
    if speed_m_s > 0:
        chosen = (trial_speed - speed_m_s).abs().idxmin()
    elif "condition" in rows.columns and (rows["condition"] == SELF_SELECTED_CONDITION).any():
        chosen = rows.loc[rows["condition"] == SELF_SELECTED_CONDITION, "_trial"].iloc[0]
    else:
        chosen = (trial_speed - trial_speed.median()).abs().idxmin()
    cycle_rows = rows[rows["_trial"] == chosen]
    by_leg = {"left": cycle_rows[cycle_rows["leg"] == "L"], "right": cycle_rows[cycle_rows["leg"] == "R"]}
    fallback = cycle_rows.iloc[:1]
    curves: dict[tuple[Leg, JointName], np.ndarray] = {}
    for leg in keys.LEGS:
        leg_rows = by_leg[leg] if len(by_leg[leg]) else fallback  # the other leg's cycle, shifted by the offset
        for joint in keys.JOINTS:
            curves[(leg, joint)] = joint_curves(leg_rows.iloc[:1], joint)[0]
    stride = float(np.nanmean(cycle_rows["stride_time_s"].to_numpy(dtype=float)))
    if not math.isfinite(stride) or stride <= 0:
        raise ValueError(f"trial {chosen!r} of {rows['subject_key'].iloc[0]} has no stride time")
    first = cycle_rows.iloc[0]
    profile = {"age_years": float(first["age_years"]), "sex": str(first["sex"]),
               "height_m": float(first["height_m"]), "mass_kg": float(first["mass_kg"])}
    if not all(math.isfinite(v) for k, v in profile.items() if k != "sex") or profile["sex"] not in ("F", "M"):
        profile = None
    return GaitCycle(str(first["subject_key"]), float(cycle_rows["speed_m_s"].mean()), stride, curves, profile,
                     synthetic)


class ReplayMotion:
    """Joints follow the cycle periodically; the curve's end-to-start mismatch is spread linearly over
    the cycle so that the replay has no jump at heel strike."""

    def __init__(self, cycle: GaitCycle) -> None:
        self.cycle = cycle
        self.period_s = cycle.stride_time_s
        grid = np.linspace(0.0, 1.0, N_SAMPLES)
        self._pos: dict[tuple[Leg, JointName], list[float]] = {}
        self._vel: dict[tuple[Leg, JointName], list[float]] = {}
        for lj, deg in cycle.curves_deg.items():
            rad = np.radians(deg - (deg[-1] - deg[0]) * grid)
            unique = rad[:-1]  # the last sample equals the first now
            slope = (np.roll(unique, -1) - np.roll(unique, 1)) / (2.0 / (N_SAMPLES - 1))  # rad per cycle
            self._pos[lj] = rad.tolist()
            self._vel[lj] = [*(slope / self.period_s).tolist(), float(slope[0] / self.period_s)]

    def phase(self, leg: Leg, t_s: float) -> float:
        offset = RIGHT_LEG_PHASE_OFFSET if leg == "right" else 0.0
        return (t_s / self.period_s + offset) % 1.0

    def sample(self, leg: Leg, joint: JointName, t_s: float) -> tuple[float, float]:
        x = self.phase(leg, t_s) * (N_SAMPLES - 1)
        i = min(int(x), N_SAMPLES - 2)
        frac = x - i
        pos, vel = self._pos[(leg, joint)], self._vel[(leg, joint)]
        return pos[i] + frac * (pos[i + 1] - pos[i]), vel[i] + frac * (vel[i + 1] - vel[i])


class TrackMotion:
    """One joint's drive, servoing its own encoder to the commanded position: a first-order lag of
    `tau_s` (bandwidth 1 / (2π tau)), saturated at the joint's velocity and acceleration limits,
    stopped by the joint's range. The encoder reads the joint plus a zero offset (the drive's zero is
    not the anatomical one), with white noise and quantisation; positions in and out are encoder ones."""

    def __init__(self, limits: JointLimits, tau_s: float = ACTUATOR_TAU_S, zero_offset_rad: float = 0.0,
                 noise_rad: float = 0.0, resolution_rad: float = 0.0, rng: random.Random | None = None,
                 rest_rad: float = 0.0) -> None:
        self.joint_rad = min(max(rest_rad, limits.position_min), limits.position_max)  # standing upright
        self.offset_rad, self.noise_rad, self.resolution_rad = zero_offset_rad, noise_rad, resolution_rad
        self.velocity_rad_s = 0.0
        self.target_rad = self.position_rad
        self.limits, self.tau_s = limits, tau_s
        self.rng = rng or random.Random(0)

    @property
    def position_rad(self) -> float:
        """Where the drive's encoder is, without noise (what a stop freezes)."""
        return self.joint_rad + self.offset_rad

    def read(self) -> float:
        """One encoder reading."""
        value = self.position_rad + (self.rng.gauss(0.0, self.noise_rad) if self.noise_rad > 0 else 0.0)
        return round(value / self.resolution_rad) * self.resolution_rad if self.resolution_rad > 0 else value

    def step(self, dt_s: float) -> None:
        if dt_s <= 0:
            return
        lim = self.limits
        alpha = 1.0 - math.exp(-dt_s / self.tau_s)
        wanted = (self.target_rad - self.position_rad) * alpha / dt_s
        wanted = min(max(wanted, -lim.velocity_max), lim.velocity_max)
        dv = lim.acceleration_max * dt_s
        velocity = min(max(wanted, self.velocity_rad_s - dv), self.velocity_rad_s + dv)
        moved = min(max(self.joint_rad + velocity * dt_s, lim.position_min), lim.position_max)
        self.velocity_rad_s = (moved - self.joint_rad) / dt_s
        self.joint_rad = moved

    def freeze(self) -> None:
        """A stop: the drive holds where it is."""
        self.target_rad, self.velocity_rad_s = self.position_rad, 0.0
