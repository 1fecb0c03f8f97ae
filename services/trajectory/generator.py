"""The shipped trajectory model: per joint type the key-point network, the population mean and the
linear baseline, plus the safety filter. Loading, saving and one call that yields a safe trajectory.

The artifact (`models/trajectory.pt`, `shared.artifact` format, kind "trajectory") holds only numpy
arrays and plain dicts, so it loads without torch and without pickled classes of this code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.trajectory import spline
from services.trajectory.anchor import condition, condition_on_mean
from services.trajectory.net import FEATURES, KeypointNet
from services.trajectory.population import PopulationMean
from services.trajectory.safety import CONNECT_MAX, CONTINUITY_TOL, FilterResult, SafetyFilter
from shared.artifact import ModelLoadError, load_artifact, save_artifact
from shared.config import Config, JointLimits
from shared.keys import JOINTS, JointName

KIND = "trajectory"
FORMAT_VERSION = 2  # 2: anchor conditioning (key-point residual covariance) replaces the plain anchor shift

SPEED, ANCHOR_PHASE, ANCHOR_ANGLE = (FEATURES.index(f) for f in ("speed_m_s", "anchor_phase", "anchor_angle_rad"))
OFFSET_MAX = math.radians(20.0)  # a measured offset beyond this counts as this (a stuck joint is not a convention)

__all__ = ["FORMAT_VERSION", "KIND", "ModelLoadError", "TrajectoryModel"]


@dataclass
class JointModel:
    net: KeypointNet
    population: PopulationMean
    linear_coef: np.ndarray  # (7, 24): the Moissenet-style linear baseline, key points on the inputs
    linear_intercept: np.ndarray  # (24,)
    anchor_gain: float = 1.0  # share of the anchor error removed by conditioning (chosen out of fold)
    anchor_cov: np.ndarray | None = None  # (11, 11) key-point residual covariance (anchor.py); None: shift
    anchor_noise: float = 0.0
    # variance (rad²) of one cycle's offset about the next one's (anchor.py); None: the last cycle's
    # offset is not used (an artifact from before it, or a joint trained without history pairs)
    history_noise: float | None = None
    domain_offset_var: float = 0.0  # prior variance (rad²) of a constant offset of the angle convention


def pack_joint(net: KeypointNet, population: PopulationMean, linear: Any, anchor_gain: float,
               anchor_cov: np.ndarray | None = None, anchor_noise: float = 0.0,
               history_noise: float | None = None, domain_offset_var: float = 0.0) -> dict[str, Any]:
    return {
        "anchor_gain": float(anchor_gain),
        "anchor_cov": None if anchor_cov is None else np.asarray(anchor_cov, dtype=float),
        "anchor_noise": float(anchor_noise),
        "history_noise": None if history_noise is None else float(history_noise),
        "domain_offset_var": float(domain_offset_var),
        "net": net.to_dict(),
        "population": {"speed_grid": population.speed_grid_, "curves": population.curves_,
                       "keypoints": population.keypoints_},
        "linear": {"coef": np.asarray(linear.coef_).T, "intercept": np.asarray(linear.intercept_)},
    }


def _unpack_joint(d: dict[str, Any]) -> JointModel:
    pop = PopulationMean()
    pop.speed_grid_ = np.asarray(d["population"]["speed_grid"], dtype=float)
    pop.curves_ = np.asarray(d["population"]["curves"], dtype=float)
    pop.keypoints_ = np.asarray(d["population"]["keypoints"], dtype=float)
    cov = d.get("anchor_cov")
    return JointModel(KeypointNet(**d["net"]), pop, np.asarray(d["linear"]["coef"], dtype=float),
                      np.asarray(d["linear"]["intercept"], dtype=float), float(d["anchor_gain"]),
                      None if cov is None else np.asarray(cov, dtype=float).reshape(11, 11),
                      float(d.get("anchor_noise", 0.0)),
                      None if d.get("history_noise") is None else float(d["history_noise"]),
                      float(d.get("domain_offset_var", 0.0)))


def save_model(path: Path, joints: dict[str, dict[str, Any]], meta: dict[str, Any]) -> Path:
    return save_artifact(path, KIND, FORMAT_VERSION, {"features": list(FEATURES), "joints": joints}, meta)


def history_offset(jm: JointModel, measured_mean: float, speed_m_s: float) -> float:
    """A cycle's measured mean angle against the population's at its speed: the pilot's (and the angle
    convention's) offset, which carries over to the next cycle even where the speed changes; bounded
    by OFFSET_MAX."""
    offset = float(measured_mean - jm.population.mean_angle(speed_m_s))
    return min(max(offset, -OFFSET_MAX), OFFSET_MAX)  # plain floats: the value goes into messages


def anchor_keypoints(keypoints: np.ndarray, X: np.ndarray, jm: JointModel,
                     offset: np.ndarray | float | None = None) -> np.ndarray:
    """Condition each predicted cycle on the offset its last cycle showed (`history_offset`, (n,) per
    row, NaN or None: not known) and then on its anchor (anchor.py): they carry the pilot's offset from the
    population (e.g. the per-subject hip-flexion offset, another joint zero) that no other input has.
    Without a covariance the anchor correction is a plain shift by `anchor_gain` x the anchor error."""
    cov = jm.anchor_cov if jm.anchor_cov is not None else np.ones((11, 11))
    if offset is not None and jm.history_noise is not None and jm.anchor_cov is not None:
        expected = jm.population.mean_angle(X[:, SPEED]) + offset
        keypoints, cov = condition_on_mean(keypoints, expected, cov, jm.history_noise, jm.domain_offset_var)
    phase, angle = np.mod(X[:, ANCHOR_PHASE], 1.0), X[:, ANCHOR_ANGLE]
    return connect(condition(keypoints, phase, angle, cov, jm.anchor_gain, jm.anchor_noise), phase, angle, cov)


def connect(keypoints: np.ndarray, phase: np.ndarray, angle: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Continuity, the generator's own last step: a cycle still more than CONTINUITY_TOL from the
    current position (`anchor_gain` < 1 conditions on it only in part: the knee's 0 leaves its curve's
    shape alone) is moved onto it along Σ, as far as CONNECT_MAX (beyond it the safety filter falls
    back to the population mean). Within the tolerance the service blends. Before issue 37 the safety
    filter did this step and counted it a repair: 64-90 % of knee updates were "repaired" on the
    tables it was trained on, for a curve no rule had found unsafe."""
    if len(keypoints) == 0:
        return keypoints
    rows = spline.basis(keypoints[:, :, 0], keypoints[:, :, 1], phase[:, None])[:, 0]
    residual = np.abs(angle - np.einsum("nk,nk->n", rows, keypoints[:, :, 1]))
    off = np.isfinite(residual) & (residual > CONTINUITY_TOL) & (residual <= CONNECT_MAX)
    if off.any():
        keypoints = keypoints.copy()
        keypoints[off] = condition(keypoints[off], phase[off], angle[off], cov[off] if cov.ndim == 3 else cov)
    return keypoints


class TrajectoryModel:
    """Loaded artifact + safety filter. `joints` lists the joint types the artifact covers."""

    def __init__(self, joints: dict[str, JointModel], limits: dict[str, JointLimits], meta: dict[str, Any]) -> None:
        self.joints = joints
        self.meta = meta
        self.safety = SafetyFilter(limits)

    @classmethod
    def load(cls, path: Path, cfg: Config) -> TrajectoryModel:
        payload, header = load_artifact(path, KIND, FORMAT_VERSION)
        try:
            if list(payload["features"]) != list(FEATURES):
                raise ModelLoadError(f"{path}: model inputs {payload['features']} differ from {list(FEATURES)}"
                                     " — retrain with `exo train trajectory`")
            joints = {j: _unpack_joint(payload["joints"][j]) for j in JOINTS if j in payload["joints"]}
        except ModelLoadError:
            raise
        except Exception as exc:  # wrong layout inside a valid file: incompatible, not a crash later
            raise ModelLoadError(f"{path}: trajectory model payload is incompatible ({exc!r})"
                                 " — retrain with `exo train trajectory`") from exc
        if not joints:
            raise ModelLoadError(f"{path}: the trajectory model covers no joint")
        limits = {j: cfg.limits(j) for j in JOINTS}
        return cls(joints, limits, header.get("meta", {}))

    def predict_raw(self, joint: JointName, X: np.ndarray, offset: np.ndarray | float | None = None) -> np.ndarray:
        """Network key points (n, 12, 2), conditioned on the last cycle's offset and the anchor, before
        the safety filter. Where the offset is known the network sees the anchor less it: an angle in
        its own convention (another joint zero moved its anchor input out of what it was trained on)."""
        X = np.atleast_2d(X)
        jm = self.joints[joint]
        if offset is None or jm.history_noise is None:
            return anchor_keypoints(jm.net.predict(X), X, jm)
        offset = np.asarray(offset, dtype=float).reshape(-1)
        if len(offset) != len(X):
            offset = np.broadcast_to(offset, len(X))
        net_X = X.copy()
        net_X[:, ANCHOR_ANGLE] -= np.where(np.isnan(offset), 0.0, offset)
        return anchor_keypoints(jm.net.predict(net_X), X, jm, offset)

    def predict_linear(self, joint: JointName, X: np.ndarray) -> np.ndarray:
        m = self.joints[joint]
        return (np.atleast_2d(X) @ m.linear_coef + m.linear_intercept).reshape(-1, 12, 2)

    def fallback(self, joint: JointName, speed_m_s: float) -> np.ndarray:
        return self.joints[joint].population.keypoints(speed_m_s)

    def fallback_anchored(self, joint: JointName, speed_m_s: float, anchor: tuple[float, float],
                          offset: float | None = None) -> np.ndarray:
        """The population mean for the speed, conditioned like the network's output."""
        x = np.zeros((1, len(FEATURES)))
        x[0, SPEED], (x[0, ANCHOR_PHASE], x[0, ANCHOR_ANGLE]) = speed_m_s, anchor
        return anchor_keypoints(self.fallback(joint, speed_m_s)[None], x, self.joints[joint], offset)[0]

    def make_safe(self, joint: JointName, keypoints: np.ndarray, speed_m_s: float, period_s: float,
                  anchor: tuple[float, float], offset: float | None = None) -> FilterResult:
        jm = self.joints[joint]
        return self.safety.filter(joint, keypoints, period_s, anchor,
                                  lambda: self.fallback_anchored(joint, speed_m_s, anchor, offset),
                                  cov=jm.anchor_cov)

    def generate(self, joint: JointName, X: np.ndarray, period_s: float,
                 offset: float | None = None) -> FilterResult:
        """A safe trajectory for one input row (`FEATURES` order; its anchor is the continuity target);
        `offset`: the joint's `history_offset` over its last cycle, where known."""
        x = np.atleast_2d(X)
        anchor = (float(x[0, ANCHOR_PHASE]), float(x[0, ANCHOR_ANGLE]))
        return self.make_safe(joint, self.predict_raw(joint, x, offset)[0], float(x[0, SPEED]), period_s, anchor,
                              offset)
