"""Transition model in feature space (delta form) as a Gaussian process with its own variance.

x_{t+1} = x_t + f(x_{t-k..t}, a_t). Inputs are those of `DeltaEnsemble` (standardised row
differences of the history, the standardised current row and action: 6k + 8 values); outputs are
the six standardised feature changes. One RBF-ARD + white-noise kernel is shared by the six
outputs (hyperparameters by maximising the marginal likelihood on a subsample,
`fit_rbf_kernel`); the GP is then conditioned on ``support_rows`` training transitions (subset
of data) and evaluated in torch, so the MPC can roll it out batched like the networks. Because
the kernel is shared, the predictive variance is rescaled per output on validation transitions
(mean squared standardised error = 1): the GP variance, made honest per feature.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from hapticpose.data.episode import Episode
from hapticpose.estimation.base import TransitionModel
from hapticpose.estimation.learned.arrays import check_array
from hapticpose.estimation.learned.components import SavedComponent
from hapticpose.estimation.learned.standardize import Standardizer
from hapticpose.estimation.transition.mlp import transition_samples
from hapticpose.estimation.transition.nets import fit_stats

_STATS = ("diff_mean", "diff_scale", "cur_mean", "cur_scale", "act_mean", "act_scale")


@dataclass
class GPTransitionConfig:
    """Settings of the transition GP.

    Attributes:
        support_rows: training transitions the GP is conditioned on (cost per query ∝ this²
            for the variance).
        hyper_rows: subsample for the hyperparameter fit.
        max_iter: L-BFGS iterations of that fit.
        chunk: queries evaluated together.
    """

    support_rows: int = 1500
    hyper_rows: int = 600
    max_iter: int = 60
    chunk: int = 4096


def fit_rbf_kernel(x: np.ndarray, y: np.ndarray, max_iter: int = 60
                   ) -> tuple[float, np.ndarray, float]:
    """Maximise the GP marginal likelihood of an RBF-ARD + white kernel shared by all outputs.

    Torch autograd + L-BFGS over log-parameters in float64 (much faster than scikit-learn's
    multi-output gradient). Bounds as in the observation GP: signal variance
    [1e-2, 1e2], length scales [1e-2, 1e3], noise [1e-4, 1e1] (clamped).

    Args:
        x: (n, d) standardised inputs.
        y: (n, o) standardised, zero-mean targets.
        max_iter: L-BFGS iterations.

    Returns:
        ``(signal_var, length_scale (d,), noise_var)``.
    """
    xt = torch.as_tensor(x, dtype=torch.float64)
    yt = torch.as_tensor(y, dtype=torch.float64)
    n, o = yt.shape
    log_sv = torch.zeros((), dtype=torch.float64, requires_grad=True)
    log_ls = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
    log_noise = torch.tensor(np.log(0.1), dtype=torch.float64, requires_grad=True)
    bounds = ((np.log(1e-2), np.log(1e2)), (np.log(1e-2), np.log(1e3)),
              (np.log(1e-4), np.log(1e1)))
    params = (log_sv, log_ls, log_noise)
    opt = torch.optim.LBFGS(params, lr=0.5, max_iter=int(max_iter), line_search_fn="strong_wolfe")
    eye = torch.eye(n, dtype=torch.float64)

    def nll() -> torch.Tensor:
        sv, ls, noise = (p.clamp(*b).exp() for p, b in zip(params, bounds, strict=True))
        z = xt / ls
        sq = (z * z).sum(1)
        d2 = (sq[:, None] + sq[None] - 2 * z @ z.T).clamp_min(0.0)
        k = sv * torch.exp(-0.5 * d2) + (noise + 1e-8) * eye
        chol = torch.linalg.cholesky(k)
        alpha = torch.cholesky_solve(yt, chol)
        return 0.5 * (yt * alpha).sum() + o * torch.log(torch.diagonal(chol)).sum()

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = nll()
        loss.backward()
        return loss

    opt.step(closure)
    sv, ls, noise = (float(np.exp(np.clip(p.detach().numpy(), *b))) if p.ndim == 0 else
                     np.exp(np.clip(p.detach().numpy(), *b))
                     for p, b in zip(params, bounds, strict=True))
    return sv, np.atleast_1d(ls), noise


class GPTransition(SavedComponent, TransitionModel):
    """Subset-of-data GP over DeltaEnsemble-style inputs, six outputs sharing one ARD kernel."""

    role = "transition"
    backend = "gp"
    what = "GP arrays"
    load_checks_backend = True

    def __init__(self, history: int = 2, config: GPTransitionConfig | None = None):
        self.history = int(history)
        if self.history < 0:
            raise ValueError(f"history must be ≥ 0, got {history}")
        self.config = config or GPTransitionConfig()
        self.stats: dict[str, np.ndarray] = {}
        self.delta_scale = np.ones(6)
        self.y_mean = np.zeros(6)
        self.length_scale = np.ones(1)
        self.signal_var = 1.0
        self.noise_var = 0.1
        self.var_scale = np.ones(6)
        self._support = self._alpha = self._linv = None    # torch float32 after fit/load
        self.info: dict = {}

    # --- inputs -------------------------------------------------------------------------------
    def _inputs_np(self, history: np.ndarray, action: np.ndarray) -> np.ndarray:
        st = self.stats
        diff = ((history[:, 1:] - history[:, :-1]) - st["diff_mean"]) / st["diff_scale"]
        cur = (history[:, -1] - st["cur_mean"]) / st["cur_scale"]
        act = (action - st["act_mean"]) / st["act_scale"]
        return np.concatenate([diff.reshape(history.shape[0], -1), cur, act], axis=1)

    def fit(self, episodes: Sequence[Episode], *, seed: int = 0,
            validation: Sequence[Episode] | None = None, progress: bool = False
            ) -> GPTransition:
        """Fit the kernel, condition on a subsample, calibrate the variance on ``validation``."""
        hist, act, delta = transition_samples(episodes, self.history)
        self.stats = fit_stats(hist, act, range(6))
        y_std = Standardizer.fit(delta)
        self.delta_scale, self.y_mean = y_std.scale, y_std.mean
        x = self._inputs_np(hist, act)
        y = (delta - self.y_mean) / self.delta_scale
        rng = np.random.default_rng(seed)
        n = x.shape[0]
        hyper = rng.choice(n, size=min(self.config.hyper_rows, n), replace=False)
        self.signal_var, self.length_scale, self.noise_var = fit_rbf_kernel(
            x[hyper], y[hyper], self.config.max_iter)
        sup = rng.choice(n, size=min(self.config.support_rows, n), replace=False)
        # torch (its thread setting) for the factorisation: numpy's BLAS threads oversubscribe a
        # shared machine badly.
        xs = torch.as_tensor(x[sup] / self.length_scale, dtype=torch.float64)
        sq = (xs * xs).sum(1)
        kmat = self.signal_var * torch.exp(-0.5 * (sq[:, None] + sq[None] - 2 * xs @ xs.T)
                                           .clamp_min(0.0))
        kmat += self.noise_var * torch.eye(xs.shape[0], dtype=torch.float64)
        chol = torch.linalg.cholesky(kmat)
        alpha = torch.cholesky_solve(torch.as_tensor(y[sup], dtype=torch.float64), chol)
        linv = torch.linalg.solve_triangular(chol, torch.eye(xs.shape[0], dtype=torch.float64),
                                             upper=False)
        xs, alpha, linv = xs.numpy(), alpha.numpy(), linv.numpy()
        self._set_support(xs, alpha, linv)
        self.var_scale = np.ones(6)
        cal = list(validation) if validation else list(episodes)
        vh, va, vd = transition_samples(cal, self.history)
        mean, var = self.predict_delta(vh, va)
        self.var_scale = np.maximum(np.mean((mean - vd) ** 2 / var, axis=0), 1e-6)
        self.info = {"signal_var": self.signal_var, "noise_var": self.noise_var,
                     "length_scale": self.length_scale.tolist(), "train_rows": int(n),
                     "support_rows": int(sup.size), "var_scale": self.var_scale.tolist()}
        return self

    def _set_support(self, xs: np.ndarray, alpha: np.ndarray, linv: np.ndarray) -> None:
        f32 = torch.float32
        self._support = torch.as_tensor(np.ascontiguousarray(xs), dtype=f32)
        self._alpha = torch.as_tensor(np.ascontiguousarray(alpha), dtype=f32)
        self._linv = torch.as_tensor(np.ascontiguousarray(linv), dtype=f32)

    # --- prediction ---------------------------------------------------------------------------
    def torch_predict(self, history: torch.Tensor, action: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, k+1, 6), (B, 2) torch → (mean (B, 6), var (B, 6)) of x_{t+1} − x_t, no grad."""
        if self._support is None:
            raise RuntimeError("GPTransition used before fit/load")
        f32 = torch.float32
        st = {k: torch.as_tensor(v, dtype=f32) for k, v in self.stats.items()}
        ls = torch.as_tensor(self.length_scale, dtype=f32)
        scale = torch.as_tensor(self.delta_scale, dtype=f32)
        ymean = torch.as_tensor(self.y_mean, dtype=f32)
        vscale = torch.as_tensor(self.var_scale, dtype=f32)
        means, vars_ = [], []
        with torch.no_grad():
            h, a = history.to(f32), action.to(f32)
            for i in range(0, h.shape[0], self.config.chunk):
                hh, aa = h[i:i + self.config.chunk], a[i:i + self.config.chunk]
                diff = ((hh[:, 1:] - hh[:, :-1]) - st["diff_mean"]) / st["diff_scale"]
                cur = (hh[:, -1] - st["cur_mean"]) / st["cur_scale"]
                act = (aa - st["act_mean"]) / st["act_scale"]
                x = torch.cat([diff.reshape(hh.shape[0], -1), cur, act], dim=-1) / ls
                kstar = self.signal_var * torch.exp(-0.5 * torch.cdist(x, self._support) ** 2)
                means.append((kstar @ self._alpha) * scale + ymean)
                v = kstar @ self._linv.T
                latent = (self.signal_var - (v * v).sum(-1)).clamp_min(0.0) + self.noise_var
                vars_.append(latent[:, None] * vscale * scale ** 2)
        if not means:
            return history.new_zeros((0, 6)), history.new_zeros((0, 6))
        return torch.cat(means).to(history.dtype), torch.cat(vars_).to(history.dtype)

    def predict_delta(self, history: np.ndarray, action: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(N, k+1, 6), (N, 2) → (mean (N, 6), var (N, 6)) of x_{t+1} − x_t."""
        history = check_array("history", history, (None, self.history + 1, 6))
        action = check_array("action", action, (history.shape[0], 2))
        m, v = self.torch_predict(torch.tensor(history), torch.tensor(action))
        return m.numpy(), v.numpy()

    # --- persistence --------------------------------------------------------------------------
    def _component(self) -> tuple[None, int, dict, dict[str, np.ndarray]]:
        arrays = {"support_x": self._support.numpy(), "alpha": self._alpha.numpy(),
                  "linv": self._linv.numpy(), "delta_scale": self.delta_scale,
                  "y_mean": self.y_mean, "length_scale": self.length_scale,
                  "var_scale": self.var_scale}
        arrays |= {f"stats.{k}": np.asarray(self.stats[k]) for k in _STATS}
        config = {"history": self.history, "gp": asdict(self.config),
                  "signal_var": self.signal_var, "noise_var": self.noise_var, "info": self.info}
        return None, self.history + 1, config, arrays

    @classmethod
    def _from_arrays(cls, fs: None, manifest: dict, arrays: dict[str, np.ndarray]
                     ) -> GPTransition:
        cfg = manifest["config"]
        model = cls(int(cfg["history"]), GPTransitionConfig(**cfg["gp"]))
        model.signal_var = float(cfg["signal_var"])
        model.noise_var = float(cfg["noise_var"])
        model.stats = {k: np.asarray(arrays[f"stats.{k}"], np.float64) for k in _STATS}
        for k in ("delta_scale", "y_mean", "length_scale", "var_scale"):
            setattr(model, k, np.asarray(arrays[k], np.float64))
        xs, alpha, linv = arrays["support_x"], arrays["alpha"], arrays["linv"]
        d = 6 * model.history + 8
        if xs.ndim != 2 or xs.shape[1] != d or alpha.shape != (xs.shape[0], 6) or \
                linv.shape != (xs.shape[0], xs.shape[0]):
            raise ValueError(f"array shapes {xs.shape}, {alpha.shape}, {linv.shape}")
        model._set_support(xs, alpha, linv)
        return model
