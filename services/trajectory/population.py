"""Speed-matched population mean: the fallback trajectory and the evaluation baseline.

For a speed v, the mean of the training cycles weighted by a Gaussian kernel in speed, with the
bandwidth widened where data are sparse so that at least `min_neighbours` cycles carry weight.
Precomputed on a speed grid (stored in the artifact), linearly interpolated in between, clamped to
the speed range of the data outside it. Two forms: the mean curve (101 samples, the baseline) and
the key points of that mean curve (what the fallback trajectory is made of).
"""

from __future__ import annotations

import numpy as np

from services.trajectory.keypoints import KeypointError, extract_keypoints


class PopulationMean:
    def __init__(self, bandwidth_m_s: float = 0.1, min_neighbours: int = 20, grid_step_m_s: float = 0.05) -> None:
        self.bandwidth_m_s = bandwidth_m_s
        self.min_neighbours = min_neighbours
        self.grid_step_m_s = grid_step_m_s

    def fit(self, speed: np.ndarray, curves: np.ndarray, keypoints: np.ndarray, joint: str) -> PopulationMean:
        """speed (n,), curves (n, 101) and their key points (n, 12, 2), angles in rad."""
        self.__dict__.pop("_means", None)  # `mean_angle`'s, of the previous fit
        speed = np.asarray(speed, dtype=float)
        if len(speed) == 0 or not np.isfinite(speed).all():
            raise ValueError("population mean needs at least one cycle with a finite speed")
        lo, hi = float(speed.min()), float(speed.max())
        self.speed_grid_ = np.arange(lo, hi + self.grid_step_m_s / 2, self.grid_step_m_s) if hi > lo else np.array([lo])
        k = min(self.min_neighbours, len(speed))
        curves_out, kp_out = [], []
        for v in self.speed_grid_:
            dist = np.abs(speed - v)
            bw = max(self.bandwidth_m_s, float(np.partition(dist, k - 1)[k - 1]))
            w = np.exp(-0.5 * (dist / bw) ** 2)
            w /= w.sum()
            mean_curve = w @ curves
            mean_kp = np.tensordot(w, keypoints, axes=1)  # a convex mix of valid key points stays valid
            try:
                kp = extract_keypoints(mean_curve, joint)  # type: ignore[arg-type]
            except KeypointError:
                kp = mean_kp
            curves_out.append(mean_curve)
            kp_out.append(kp)
        self.curves_ = np.stack(curves_out)
        self.keypoints_ = np.stack(kp_out)
        return self

    def _weights(self, speed: float) -> tuple[int, int, float]:
        g = self.speed_grid_
        v = min(max(float(speed), float(g[0])), float(g[-1]))  # plain floats: the control path
        if len(g) == 1:
            return 0, 0, 0.0
        i = min(max(int(g.searchsorted(v)) - 1, 0), len(g) - 2)
        return i, i + 1, float((v - g[i]) / (g[i + 1] - g[i]))

    def curve(self, speed: float) -> np.ndarray:
        i, j, t = self._weights(speed)
        return (1 - t) * self.curves_[i] + t * self.curves_[j]

    def mean_angle(self, speed: np.ndarray | float) -> np.ndarray:
        """The mean curve's mean angle over the cycle at each speed (what a pilot's offset is measured
        against: `generator.anchor_keypoints`)."""
        means = self.__dict__.get("_means")
        if means is None:  # per speed of the grid, once
            means = self._means = self.curves_[:, :-1].mean(axis=1)
        g = self.speed_grid_
        return np.interp(np.asarray(speed, dtype=float), g, means) if len(g) > 1 else np.full(np.shape(speed), means[0])

    def keypoints(self, speed: float) -> np.ndarray:
        i, j, t = self._weights(speed)
        return (1 - t) * self.keypoints_[i] + t * self.keypoints_[j]
