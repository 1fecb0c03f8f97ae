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

N_KEYPOINTS = 12  # the key-point scheme of services/trajectory/keypoints.py
MIN_GAP = 1e-3  # smallest phase increment between key points (keypoints.MIN_PHASE_GAP)
NEGATIVE_SLOPE = 0.01  # LeakyReLU, as the baseline
# Input columns, in this order. sex: 1 = M, 0 = F. anchor = the joint's current (phase, angle in rad).
FEATURES = ("age_years", "sex_male", "height_m", "mass_kg", "speed_m_s", "anchor_phase", "anchor_angle_rad")
ANCHOR_PHASE = FEATURES.index("anchor_phase")
SPEED = FEATURES.index("speed_m_s")
SPEED_CACHE_SIZE = 64  # speeds whose prior-only key points a KeypointNet keeps
_NON_PHASE = [i for i in range(len(FEATURES)) if i != ANCHOR_PHASE]


def encode_inputs(X: np.ndarray, x_mean: np.ndarray, x_scale: np.ndarray) -> np.ndarray:
    """Standardise the inputs; the anchor phase is periodic, so it enters as sin/cos instead."""
    z = np.empty((len(X), len(FEATURES) + 1))
    z[:, :-2] = ((X - x_mean) / x_scale)[:, _NON_PHASE]
    angle = 2 * np.pi * X[:, ANCHOR_PHASE]
    z[:, -2], z[:, -1] = np.sin(angle), np.cos(angle)
    return z


def phase_logits(phases: np.ndarray) -> np.ndarray:
    """Inverse of the phase decoding: (n, 12) phases -> (n, 11) logits (up to a constant)."""
    inc = (np.diff(phases, axis=1) - MIN_GAP) / (1 - (N_KEYPOINTS - 1) * MIN_GAP)
    return np.log(np.maximum(inc, 1e-6))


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


def speed_prior(grid: np.ndarray, logits: np.ndarray, angles: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Prior outputs (n, 22) at `speed`, linear on the grid, clamped outside it."""
    table = np.hstack([logits, angles])
    if len(grid) == 1:
        return np.repeat(table, len(speed), axis=0)
    v = np.clip(speed, grid[0], grid[-1])
    i = np.clip(np.searchsorted(grid, v) - 1, 0, len(grid) - 2)
    t = ((v - grid[i]) / (grid[i + 1] - grid[i]))[:, None]
    return (1 - t) * table[i] + t * table[i + 1]


def decode_outputs(out: np.ndarray, prior: np.ndarray, angle_scale: np.ndarray) -> np.ndarray:
    """Network outputs (n, 22) + speed prior (n, 22) -> key points (n, 12, 2) (twin of the torch decode)."""
    logits = out[:, : N_KEYPOINTS - 1] + prior[:, : N_KEYPOINTS - 1]
    angles = out[:, N_KEYPOINTS - 1:] * angle_scale + prior[:, N_KEYPOINTS - 1:]
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    inc = MIN_GAP + (1 - (N_KEYPOINTS - 1) * MIN_GAP) * e / e.sum(axis=1, keepdims=True)
    phase = np.zeros((len(out), N_KEYPOINTS))
    phase[:, 1:-1] = np.cumsum(inc, axis=1)[:, :-1]
    phase[:, -1] = 1.0
    angle = np.empty((len(out), N_KEYPOINTS))
    angle[:, :-1] = angles
    angle[:, -1] = angle[:, 0]
    return np.stack([phase, angle], axis=2)


def forward_numpy(weights: list[tuple[np.ndarray, np.ndarray]], h: np.ndarray) -> np.ndarray:
    for i, (W, b) in enumerate(weights):
        h = h @ W + b
        if i < len(weights) - 1:
            h = np.where(h > 0, h, NEGATIVE_SLOPE * h)
    return h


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


class KeypointNet:
    """Inference-only twin of a fitted `KeypointRegressor`: numpy weights and scalers, picklable."""

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], x_mean: np.ndarray, x_scale: np.ndarray,
                 angle_scale: np.ndarray, prior_speed: np.ndarray, prior_logits: np.ndarray,
                 prior_angles: np.ndarray) -> None:
        self.weights = [(np.asarray(W, dtype=float), np.asarray(b, dtype=float)) for W, b in weights]
        self.x_mean = np.asarray(x_mean, dtype=float)
        self.x_scale = np.asarray(x_scale, dtype=float)
        self.angle_scale = np.asarray(angle_scale, dtype=float)
        self.prior_speed = np.asarray(prior_speed, dtype=float)
        self.prior_logits = np.asarray(prior_logits, dtype=float)
        self.prior_angles = np.asarray(prior_angles, dtype=float)
        if self.weights[0][0].shape[0] != len(FEATURES) + 1 or self.weights[-1][0].shape[1] != 2 * (N_KEYPOINTS - 1):
            raise ValueError("network weights do not match the key-point model's input/output layout")
        # A zero output layer (the `epochs: 0` candidate: the speed prior alone) outputs 0 for any input.
        self.prior_only = not any(np.any(a) for a in self.weights[-1])
        # The control path regenerates one row at a time, at every new cycle, mostly at an unchanged
        # speed: the speed prior (and, prior-only, the whole key-point set) is kept per speed.
        self._by_speed: dict[float, tuple[np.ndarray, np.ndarray | None]] = {}

    def predict(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if len(X) != 1:
            out = forward_numpy(self.weights, encode_inputs(X, self.x_mean, self.x_scale))
            return decode_outputs(out, self._prior(X), self.angle_scale)
        speed = float(X[0, SPEED])
        hit = self._by_speed.get(speed)
        if hit is None:
            if len(self._by_speed) >= SPEED_CACHE_SIZE:
                self._by_speed.clear()
            prior = self._prior(X)
            zero = np.zeros((1, 2 * (N_KEYPOINTS - 1)))
            hit = self._by_speed[speed] = (prior, decode_outputs(zero, prior, self.angle_scale)
                                           if self.prior_only else None)
        prior, prior_keypoints = hit
        if prior_keypoints is not None:
            return prior_keypoints.copy()
        out = forward_numpy(self.weights, encode_inputs(X, self.x_mean, self.x_scale))
        return decode_outputs(out, prior, self.angle_scale)

    def clear_cache(self) -> None:
        self._by_speed.clear()

    def _prior(self, X: np.ndarray) -> np.ndarray:
        return speed_prior(self.prior_speed, self.prior_logits, self.prior_angles, X[:, SPEED])

    def to_dict(self) -> dict[str, Any]:
        """Plain arrays (the artifact payload); `KeypointNet(**d)` rebuilds it."""
        return {"weights": list(self.weights), "x_mean": self.x_mean, "x_scale": self.x_scale,
                "angle_scale": self.angle_scale, "prior_speed": self.prior_speed, "prior_logits": self.prior_logits,
                "prior_angles": self.prior_angles}


def make_inputs(age_years: float, sex: str, height_m: float, mass_kg: float, speed_m_s: float,
                anchor_phase: float, anchor_angle_rad: float) -> np.ndarray:
    """One input row in `FEATURES` order."""
    return np.array([[age_years, 1.0 if sex == "M" else 0.0, height_m, mass_kg, speed_m_s,
                      anchor_phase, anchor_angle_rad]])
