"""The key-point network: pilot, speed and the joint's current (phase, angle) -> 12 key points.

One `KeypointRegressor` per joint type (both legs share it). A scikit-learn estimator (hyperparameters
stored in `__init__`, `fit`/`predict`, `get_params`) so `GridSearchCV`/`GroupKFold` run on it directly.

Valid by construction (the baseline's worst failures were key points swapping order):
- phases: 11 logits -> softmax -> positive increments of at least `MIN_GAP`, summed -> phases rise
  strictly from exactly 0 to exactly 1;
- angles: 11 outputs, the 12th angle is the first one (the cycle closes).

Both are residuals on a speed prior learnt in `fit`: the speed-kernel mean of the training key points
(phase logits and angles on a speed grid, interpolated). The output layer starts near zero, so an
untrained or strongly regularised network predicts the population's key points for the speed; the
network only has to learn how pilot and anchor move them (on 13-43 subjects that matters).

Angles are predicted absolutely (anchor-relative targets were tried: worse out of fold on the hips);
continuity with the anchor is then enforced by `anchor_gain` in the generator (docs/trajectory.md).

Training uses torch; inference runs the same forward pass in numpy from the exported weights (a few
tens of µs per call on one core, no torch thread pool on the control path).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_array, check_is_fitted

from services.trajectory.net import (
    FEATURES,
    MIN_GAP,
    N_KEYPOINTS,
    NEGATIVE_SLOPE,
    SPEED,
    KeypointNet,
    encode_inputs,
    phase_logits,
    speed_prior,
)


def fit_speed_prior(speed: np.ndarray, keypoints: np.ndarray, n_grid: int = 25, bandwidth: float = 0.1,
                    min_neighbours: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Speed grid, prior phase logits (g, 11) and prior angles (g, 11): kernel means of the key points."""
    grid = np.linspace(speed.min(), speed.max(), n_grid) if np.ptp(speed) > 0 else speed[:1].copy()
    k = min(min_neighbours, len(speed))
    logits, angles = [], []
    for v in grid:
        dist = np.abs(speed - v)
        bw = max(bandwidth, float(np.partition(dist, k - 1)[k - 1]))
        w = np.exp(-0.5 * (dist / bw) ** 2)
        mean = np.tensordot(w / w.sum(), keypoints, axes=1)
        logits.append(phase_logits(mean[None, :, 0])[0])
        angles.append(mean[:-1, 1])
    return grid, np.stack(logits), np.stack(angles)


class KeypointRegressor(RegressorMixin, BaseEstimator):
    """MLP from `FEATURES` (n, 7) to key points (n, 12, 2) = (phase in [0, 1], angle in rad).

    `y` may be given as (n, 12, 2) or flattened (n, 24). The loss is the MSE of the key points, each
    coordinate standardised per key point index (phase errors weighted by `phase_weight`).
    """

    def __init__(self, hidden: tuple[int, ...] = (64, 64, 64), lr: float = 1e-3, batch_size: int = 32,
                 epochs: int = 150, weight_decay: float = 0.0, dropout: float = 0.0, phase_weight: float = 1.0,
                 seed: int = 0, n_threads: int = 1, verbose: bool = False) -> None:
        self.hidden = hidden
        self.lr = lr
        self.batch_size = batch_size
        self.epochs = epochs
        self.weight_decay = weight_decay
        self.dropout = dropout
        self.phase_weight = phase_weight
        self.seed = seed
        self.n_threads = n_threads
        self.verbose = verbose

    # --- validation -----------------------------------------------------------------------------
    @staticmethod
    def _check_y(y: Any, n: int) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        if y.ndim == 2 and y.shape[1] == 2 * N_KEYPOINTS:
            y = y.reshape(-1, N_KEYPOINTS, 2)
        if y.shape != (n, N_KEYPOINTS, 2):
            raise ValueError(f"y must be ({n}, {N_KEYPOINTS}, 2) or ({n}, {2 * N_KEYPOINTS}) key points, got {y.shape}")
        if not np.isfinite(y).all():
            raise ValueError("y holds non-finite key points")
        if np.any(np.diff(y[:, :, 0], axis=1) <= 0):
            raise ValueError("y: key point phases must rise strictly within every sample")
        return y

    def _check_x(self, X: Any) -> np.ndarray:
        X = check_array(X, dtype=float, ensure_all_finite=True)
        if X.shape[1] != len(FEATURES):
            raise ValueError(f"X must have {len(FEATURES)} columns {FEATURES}, got {X.shape[1]}")
        return X

    # --- fit ------------------------------------------------------------------------------------
    def fit(self, X: Any, y: Any, eval_set: tuple[Any, Any] | None = None) -> KeypointRegressor:
        """Learn the network. `eval_set=(X_val, y_val)` also records `val_loss_curve_` per epoch."""
        import torch
        from tqdm.auto import tqdm

        X = self._check_x(X)
        y = self._check_y(y, len(X))
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        threads = torch.get_num_threads()
        torch.set_num_threads(self.n_threads)
        try:
            scaler = StandardScaler().fit(X)
            self.x_mean_ = scaler.mean_.copy()
            self.x_scale_ = np.where(scaler.scale_ > 0, scaler.scale_, 1.0)
            self.prior_speed_, self.prior_logits_, self.prior_angles_ = fit_speed_prior(X[:, SPEED], y)
            prior = self._prior(X)
            self.angle_scale_ = np.maximum((y[:, :-1, 1] - prior[:, N_KEYPOINTS - 1:]).std(axis=0), 1e-6)
            self.phase_scale_ = np.maximum(y[:, 1:-1, 0].std(axis=0), 1e-3)
            net = self._build(torch)
            opt = torch.optim.AdamW(net.parameters(), lr=self.lr, weight_decay=self.weight_decay)  # decoupled decay
            Xt = torch.as_tensor(encode_inputs(X, self.x_mean_, self.x_scale_), dtype=torch.float32)
            yt = torch.as_tensor(y, dtype=torch.float32)
            pt = torch.as_tensor(prior, dtype=torch.float32)
            val = None
            if eval_set is not None:
                Xv = self._check_x(eval_set[0])
                val = (torch.as_tensor(encode_inputs(Xv, self.x_mean_, self.x_scale_), dtype=torch.float32),
                       torch.as_tensor(self._check_y(eval_set[1], len(Xv)), dtype=torch.float32),
                       torch.as_tensor(self._prior(Xv), dtype=torch.float32))
            self.loss_curve_: list[float] = []
            self.val_loss_curve_: list[float] = []
            epochs = tqdm(range(self.epochs), desc="fit", leave=False, disable=not self.verbose)
            for _ in epochs:
                net.train()
                order = torch.as_tensor(rng.permutation(len(Xt)))
                total = 0.0
                for start in range(0, len(order), self.batch_size):
                    idx = order[start:start + self.batch_size]
                    loss = self._loss(torch, net(Xt[idx]), yt[idx], pt[idx])
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    total += float(loss.detach()) * len(idx)
                self.loss_curve_.append(total / len(Xt))
                if val is not None:
                    net.eval()
                    with torch.no_grad():
                        self.val_loss_curve_.append(float(self._loss(torch, net(val[0]), val[1], val[2])))
            self.weights_ = [(m.weight.detach().numpy().T.astype(np.float64).copy(),
                              m.bias.detach().numpy().astype(np.float64).copy())
                             for m in net if isinstance(m, torch.nn.Linear)]
            if self.epochs == 0:  # no training: the model is its speed prior exactly (a search candidate)
                self.weights_[-1] = (np.zeros_like(self.weights_[-1][0]), np.zeros_like(self.weights_[-1][1]))
        finally:
            torch.set_num_threads(threads)
        self.n_features_in_ = X.shape[1]
        return self

    def _build(self, torch):
        layers: list = []
        width = len(FEATURES) + 1  # anchor phase enters as sin and cos
        for h in self.hidden:
            lin = torch.nn.Linear(width, h)
            torch.nn.init.kaiming_normal_(lin.weight, a=NEGATIVE_SLOPE, nonlinearity="leaky_relu")  # He normal
            torch.nn.init.zeros_(lin.bias)
            layers += [lin, torch.nn.LeakyReLU(NEGATIVE_SLOPE)]
            if self.dropout > 0:
                layers.append(torch.nn.Dropout(self.dropout))
            width = h
        out = torch.nn.Linear(width, 2 * (N_KEYPOINTS - 1))
        torch.nn.init.xavier_normal_(out.weight, gain=0.1)  # start near the mean key points
        torch.nn.init.zeros_(out.bias)
        return torch.nn.Sequential(*layers, out)

    def _prior(self, X: np.ndarray) -> np.ndarray:
        return speed_prior(self.prior_speed_, self.prior_logits_, self.prior_angles_, X[:, SPEED])

    def _loss(self, torch, out, y, prior):
        """Key-point MSE in standardised units: phase per index by its spread, angles likewise."""
        logits = out[:, : N_KEYPOINTS - 1] + prior[:, : N_KEYPOINTS - 1]
        angles = out[:, N_KEYPOINTS - 1:]
        target = (y[:, :-1, 1] - prior[:, N_KEYPOINTS - 1:]) / torch.as_tensor(self.angle_scale_, dtype=torch.float32)
        inc = MIN_GAP + (1 - (N_KEYPOINTS - 1) * MIN_GAP) * torch.softmax(logits, dim=1)
        phase = torch.cumsum(inc, dim=1)[:, :-1]  # interior phases 1..10
        ps = torch.as_tensor(self.phase_scale_, dtype=torch.float32)
        phase_err = ((phase - y[:, 1:-1, 0]) / ps) ** 2
        angle_err = (angles - target) ** 2
        return self.phase_weight * phase_err.mean() + angle_err.mean()

    # --- predict --------------------------------------------------------------------------------
    def predict(self, X: Any) -> np.ndarray:
        """Key points (n, 12, 2): phases strictly increasing 0 -> 1, first angle == last angle."""
        check_is_fitted(self, "weights_")
        X = self._check_x(X)
        return self.export().predict(X)

    def score(self, X: Any, y: Any, sample_weight: Any = None) -> float:
        """Negative standardised key-point MSE (higher is better, as scikit-learn expects)."""
        pred = self.predict(X)
        y = self._check_y(y, len(pred))
        phase = ((pred[:, 1:-1, 0] - y[:, 1:-1, 0]) / self.phase_scale_) ** 2
        angle = ((pred[:, :-1, 1] - y[:, :-1, 1]) / self.angle_scale_) ** 2
        return -float(self.phase_weight * phase.mean() + angle.mean())

    def export(self) -> KeypointNet:
        """The fitted network as plain numpy arrays (what the artifact stores)."""
        check_is_fitted(self, "weights_")
        return KeypointNet(self.weights_, self.x_mean_, self.x_scale_, self.angle_scale_, self.prior_speed_,
                           self.prior_logits_, self.prior_angles_)
