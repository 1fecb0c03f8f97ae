"""Inference of the phase sub-models, numpy only: what the phase service runs.

`PhaseNet` evaluates the exported weights of a fitted `model.PhaseRegressor` one sample at a time;
`PhaseModelSet` holds one per joint set; `load_model_set` reads `models/phase.pt`. Features and the
circular error are defined here, once, for training and inference alike. Nothing here imports torch
or scikit-learn: start-up (and restart after a crash) stays short.
"""

from __future__ import annotations

import math
import pickle
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from shared.artifact import ModelLoadError, load_artifact, read_header
from shared.keys import JointName

KIND = "phase"
# 2: baseline GPRs stored pickled inside the payload (loading needs no scikit-learn);
# 3: sub-models may be centred (`PhaseNet.centre`); version-2 files still load (raw angles).
VERSION = 3
READS_VERSIONS = (2, 3)
MAX_PHASE_OFFSET = 0.5  # a fraction of a cycle: beyond half a cycle an offset is the other sign
KNEE_ONLY: tuple[JointName, ...] = ("knee_flexion",)
HIP_KNEE: tuple[JointName, ...] = ("hip_flexion", "hip_abduction", "knee_flexion")
JOINT_SETS: tuple[tuple[JointName, ...], ...] = (HIP_KNEE, KNEE_ONLY)  # richest first
EMA_TAUS: tuple[float, ...] = (0.08, 0.2)  # history features: EMA time constants in cycles

__all__ = ["EMA_TAUS", "HIP_KNEE", "JOINT_SETS", "KIND", "KNEE_ONLY", "READS_VERSIONS", "VERSION", "ModelLoadError",
           "PhaseModelSet", "PhaseNet", "centre_level", "circular_error", "features", "load_model_set", "n_features"]


def n_features(n_joints: int, n_taus: int) -> int:
    return n_joints * (2 + n_taus) + 1


def features(angle_deg: np.ndarray, velocity_per_cycle: np.ndarray, ema_deg: np.ndarray,
             period_s: np.ndarray) -> np.ndarray:
    """(n, joints·(2 + taus) + 1): angles, velocities × period (deg per cycle), EMAs (tau-major), log period."""
    return np.hstack([np.atleast_2d(angle_deg), np.atleast_2d(velocity_per_cycle), np.atleast_2d(ema_deg),
                      np.log(np.reshape(period_s, (-1, 1)))])


def circular_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Signed error in cycles, wrapped to [-0.5, 0.5): 0.99 vs 0.01 is -0.02, not 0.98."""
    return np.mod(np.asarray(estimate) - np.asarray(truth) + 0.5, 1.0) - 0.5


def centre_level(centre: np.ndarray, period_s: float) -> np.ndarray:
    """The population's cycle-mean angle per joint (deg) at `period_s`: centre (joints, 2) = a + b·log T."""
    return centre[:, 0] + centre[:, 1] * math.log(period_s)


class PhaseNet:
    """Exported weights of one sub-model, evaluated one sample at a time (the control path).

    `centre` (joints, 2), where set: the sub-model was trained on centred angles, i.e. each joint's
    angle and EMAs minus that cycle's own mean angle plus the population's mean at the cycle's period
    (`centre_level`). A constant offset of a joint (another zero, another marker model) then does
    not reach the network once the estimator knows the joint's running cycle mean."""

    def __init__(self, joints: tuple[JointName, ...], weights: list[np.ndarray], biases: list[np.ndarray],
                 ema_taus: tuple[float, ...] = EMA_TAUS, centre: np.ndarray | None = None) -> None:
        self.joints = joints
        self.ema_taus = tuple(ema_taus)
        self.centre = None if centre is None else np.asarray(centre, dtype=np.float64).reshape(len(joints), 2)
        # (a, b) per joint as floats: the per-sample level a + b·log T without numpy call overhead
        self.centre_ab = None if self.centre is None else tuple((float(a), float(b)) for a, b in self.centre)
        self.weights = [np.ascontiguousarray(w, dtype=np.float64) for w in weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float64) for b in biases]
        if self.weights[0].shape[1] != n_features(len(joints), len(ema_taus)) or self.weights[-1].shape[0] != 2:
            raise ModelLoadError(f"phase sub-model {'+'.join(joints)}: weight shapes do not match its inputs")

    def vector(self, x: np.ndarray) -> tuple[float, float]:
        h = x
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            h = np.tanh(w @ h + b)
        out = self.weights[-1] @ h + self.biases[-1]
        return float(out[0]), float(out[1])


def checked_phase_offset(value: float) -> float:
    """`value` as a phase offset (a fraction of a cycle, |x| <= MAX_PHASE_OFFSET), else ModelLoadError."""
    if not (math.isfinite(value) and abs(value) <= MAX_PHASE_OFFSET):
        raise ModelLoadError(f"phase_offset {value!r} is not a fraction of a cycle within ±{MAX_PHASE_OFFSET}")
    return float(value)


class PhaseModelSet:
    """Sub-models by joint set; `select(available)` gives the richest one the leg can feed."""

    def __init__(self, nets: Mapping[tuple[JointName, ...], PhaseNet],
                 baselines: Mapping[str, Any] | None = None, phase_offset: float = 0.0) -> None:
        if not nets:
            raise ModelLoadError("phase model holds no sub-model")
        self.nets = dict(sorted(nets.items(), key=lambda kv: -len(kv[0])))
        # Where the published 0 % lies after the training tables' heel strike, as a fraction of a
        # cycle: a site whose data define the cycle by another event (docs/phase.md, the phase
        # convention; fitted by `exo eval --fit-offset`). 0 for the models as trained.
        self.phase_offset = checked_phase_offset(phase_offset)
        # The thesis GPR per joint set, for evaluation only: stored pickled and unpickled on first use,
        # so the phase service never imports scikit-learn (it would add ~1 s to every (re)start).
        self._baselines = dict(baselines or {})
        self.combine = True  # sum the (cos, sin) of every sub-model the leg can feed (estimator.py)

    def baseline(self, name: str) -> Any | None:
        """The baseline GPR of the joint set `name` ("hip_flexion+..."), or None."""
        b = self._baselines.get(name)
        if isinstance(b, bytes):
            try:
                b = self._baselines[name] = pickle.loads(b)
            except Exception as exc:  # checksum-valid, but not loadable by this code / scikit-learn
                raise ModelLoadError(f"phase baseline GPR {name} cannot be loaded ({exc!r})"
                                     " — retrain with `exo train phase`") from exc
        return b

    @property
    def joint_sets(self) -> list[tuple[JointName, ...]]:
        return list(self.nets)

    def covering(self, available: Collection[str]) -> list[PhaseNet]:
        """Every sub-model the leg can feed, richest first (their outputs are combined); with
        `combine` off, only the richest."""
        found = [net for joints, net in self.nets.items() if all(j in available for j in joints)]
        return found if self.combine else found[:1]

    def select(self, available: Collection[str]) -> PhaseNet | None:
        for joints, net in self.nets.items():
            if all(j in available for j in joints):
                return net
        return None


def stored_version(path: str | Path) -> int:
    """The format version to read `path` as: its own where this code reads it, else the current one
    (whose check then names the mismatch)."""
    version = read_header(path).get("version")
    return version if version in READS_VERSIONS else VERSION


def load_model_set(path: str | Path) -> tuple[PhaseModelSet, dict[str, Any]]:
    """The shipped model; raises `ModelLoadError` (missing, corrupt, wrong kind/version, bad shapes)."""
    payload, header = load_artifact(path, KIND, stored_version(path))
    try:
        taus = tuple(float(x) for x in payload["ema_taus"])
        nets = {tuple(s["joints"]): PhaseNet(tuple(s["joints"]), s["weights"], s["biases"], taus, s.get("centre"))
                for s in payload["sets"].values()}
        offset = float(payload.get("phase_offset", 0.0))
        return PhaseModelSet(nets, payload.get("baselines"), offset), header
    except (KeyError, TypeError, IndexError, AttributeError, ValueError) as exc:
        raise ModelLoadError(f"{path}: phase model payload malformed ({exc}) — retrain with `exo train phase`") from exc
