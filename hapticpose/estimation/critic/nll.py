"""A critic that predicts per-axis σ of Γ's error with a Gaussian NLL head, then is calibrated.

Trained on the *critic* split role (episodes Γ never saw, so its residuals are honest
out-of-sample errors), on the residual e = s − Γ(x) per axis (θ wrapped). The predicted σ are then
multiplied per axis by a calibration factor fitted on the *validation* role so that each axis'
normalised squared error averages 1 (hence NEES ≈ 3 for the diagonal R_t).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.data.features import FeatureSet
from hapticpose.estimation.base import Critic
from hapticpose.estimation.learned import fitting
from hapticpose.estimation.learned.arrays import ModelInputError, check_array
from hapticpose.estimation.learned.batched import init_members
from hapticpose.estimation.learned.components import (
    SavedComponent,
    module_arrays,
    module_state,
    set_float_arrays,
)
from hapticpose.estimation.learned.fitting import FitConfig, to_tensor
from hapticpose.estimation.learned.standardize import Standardizer
from hapticpose.estimation.observation.base import WindowObservationModel
from hapticpose.estimation.observation.nets import NetConfig, WindowEnsemble
from hapticpose.estimation.observation.neural import encode_glance, torch_encode_glance
from hapticpose.estimation.observation.windows import (
    episode_glances,
    episode_poses,
    episode_windows,
    make_windows,
    start_kwargs,
)

#: σ floors per axis (mm, mm, rad): a critic must never claim better than the tracker itself.
SIGMA_FLOOR = np.array([0.3, 0.3, np.radians(0.3)])


def residuals(observation: WindowObservationModel, episodes: Sequence[Episode]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Γ's errors on ``episodes``: (windows (N, w, 6), e = s − Γ (N, 3) θ wrapped, glance)."""
    windows = episode_windows(episodes, observation.window)
    glance = episode_glances(episodes) if observation.feature_set.glance else None
    err = episode_poses(episodes) - observation.predict_windows(
        windows, glance, **start_kwargs(observation, episodes))
    err[:, 2] = wrap_angle(err[:, 2])
    return windows, err, glance


def calibration_scale(err: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Per-axis factor c with mean((e / (c σ))²) = 1: (N, 3) errors and σ → (3,)."""
    return np.sqrt(np.mean((err / sigma) ** 2, axis=0))


class NLLCritic(SavedComponent, Critic):
    """Window (+ glance) → per-axis σ of Γ's error; R_t = diag(σ²).

    Attributes:
        feature_set, window: as the observation model it criticises.
        calibration: (3,) per-axis factors applied to the network's σ (1 before calibration).
    """

    role = "critic"
    backend = "nll"

    def __init__(self, feature_set: FeatureSet, window: int = 5, net: NetConfig | None = None,
                 fit: FitConfig | None = None):
        self.feature_set = feature_set
        self.window = int(window)
        self.net_config = net or NetConfig(kind="mlp", hidden=(64, 64), dropout=0.1)
        self.fit_config = fit or FitConfig(epochs=30, batch_size=512, lr=2e-3,
                                           weight_decay=1e-4, patience=5)
        self.err_scale = np.ones(3)
        self.calibration = np.ones(3)
        self.net: WindowEnsemble | None = None        # an ensemble of one
        self.info: dict = {}

    def fit(self, observation: WindowObservationModel, episodes: Sequence[Episode], *,
            seed: int = 0, progress: bool = False) -> NLLCritic:
        """Train on Γ's residuals over ``episodes`` (the critic role)."""
        windows, err, glance = residuals(observation, episodes)
        self.err_scale = np.maximum(np.sqrt(np.mean(err ** 2, axis=0)), SIGMA_FLOOR)
        cols = list(self.feature_set.columns)
        scaler = Standardizer.fit(windows[:, -1, :][:, cols])
        # floor 0.1 (mm, or unit cos/sin), as Γ's: a critic role of a few episodes can hold the
        # glance nearly constant, and a tiny floor would blow other glances' log σ up
        extra = None if glance is None else Standardizer.fit(encode_glance(glance), floor=0.1)
        self.net = WindowEnsemble(self.net_config, 1, cols, self.window, scaler.mean,
                                  scaler.scale, 3, None if extra is None else extra.mean,
                                  None if extra is None else extra.scale)
        init_members(self.net, [seed])
        # Hold out 20% of the critic episodes (whole episodes: errors are autocorrelated) to stop.
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(episodes))
        n_val = max(1, len(episodes) // 5) if len(episodes) >= 2 else 0
        lengths = np.array([len(ep) for ep in episodes])
        starts = np.concatenate([[0], np.cumsum(lengths)])
        is_val = np.zeros(starts[-1], bool)
        for i in order[:n_val]:
            is_val[starts[i]:starts[i + 1]] = True
        target = err / self.err_scale
        tensors = [to_tensor(windows), to_tensor(target)]
        if glance is not None:
            tensors.append(to_tensor(encode_glance(glance)))
        train = tuple(t[torch.as_tensor(~is_val)] for t in tensors)
        val = tuple(t[torch.as_tensor(is_val)] for t in tensors) if is_val.any() else None

        hist = fitting.fit_network(self.net, _nll_loss, train, val, self.fit_config, seed,
                           label="critic", progress=progress)
        self.info = {"epochs": hist["epochs"], "best_epoch": hist["best_epoch"],
                     "train_rows": int(windows.shape[0])}
        return self

    def _tensors(self, observation: WindowObservationModel, episodes: Sequence[Episode]
                 ) -> tuple[torch.Tensor, ...]:
        """(windows, standardised residuals[, encoded glance]) of Γ on ``episodes``."""
        windows, err, glance = residuals(observation, episodes)
        out = [to_tensor(windows), to_tensor(err / self.err_scale)]
        if glance is not None:
            out.append(to_tensor(encode_glance(glance)))
        return tuple(out)

    def adapt(self, observation: WindowObservationModel, episodes: Sequence[Episode],
              validation: Sequence[Episode], *, strengths: Sequence[float], fit: FitConfig,
              seed: int, folds: Sequence[tuple[Sequence[Episode], Sequence[Episode]]] = ()
              ) -> dict:
        """Fine-tune on Γ's residuals over ``episodes``, pulled toward the current weights.

        The pull strength is chosen on Γ's residuals over ``validation`` (episodes Γ was not
        fine-tuned on); re-run `calibrate` afterwards. Returns the `fine_tune_network` record.
        ``folds`` (``(fitted, validation)`` episode pairs): choose the pull strength and the
        epoch count by cross-validation over them instead (`fine_tune_network_folds`, through
        `fine_tune_episodes`).
        """
        fitting.seed_torch(seed)
        return fitting.fine_tune_episodes(
            self.net, _nll_loss, lambda eps: self._tensors(observation, eps), episodes,
            validation, folds, fit, seed, strengths)[0]

    def calibrate(self, observation: WindowObservationModel, episodes: Sequence[Episode]
                  ) -> np.ndarray:
        """Fit the per-axis calibration on ``episodes`` (validation role); returns it (3,)."""
        self.calibration = np.ones(3)
        windows, err, glance = residuals(observation, episodes)
        self.calibration = calibration_scale(err, self.sigma_windows(windows, glance))
        return self.calibration

    # --- prediction ---------------------------------------------------------------------------
    def sigma_windows(self, windows: np.ndarray, glance: np.ndarray | None = None) -> np.ndarray:
        """Per-axis σ (N, 3) [mm, mm, rad] of a batch of (N, w, 6) windows (+ (N, 3) glance)."""
        windows = check_array("windows", windows, (None, self.window, 6))
        if self.feature_set.glance:
            if glance is None:
                raise ModelInputError("this critic's feature set needs the glance")
            glance = check_array("glance", glance, (windows.shape[0], 3))
        return self._sigma(windows, glance if self.feature_set.glance else None)

    def _sigma(self, windows: np.ndarray, glance: np.ndarray | None) -> np.ndarray:
        """`sigma_windows` on checked (N, w, 6) windows and (N, 3) glance (``None``: no glance)."""
        extra = None if glance is None else encode_glance(glance)
        from hapticpose.estimation.inference import to_inference

        log_sigma = to_inference(self.net).run(windows, extra)
        return np.maximum(np.exp(log_sigma) * self.err_scale * self.calibration, SIGMA_FLOOR)

    def torch_sigma(self, windows: torch.Tensor, glance: torch.Tensor | None = None
                    ) -> torch.Tensor:
        """Torch form of `sigma_windows`: (B, w, 6) [+ (B, 3)] → (B, 3), no grad."""
        with torch.no_grad():
            extra = None if glance is None else torch_encode_glance(glance.float())
            from hapticpose.estimation.inference import to_inference

            log_sigma = to_inference(self.net)(windows.float(), extra)
            scale = torch.as_tensor(self.err_scale * self.calibration, dtype=torch.float32)
            sigma = torch.maximum(torch.exp(log_sigma) * scale,
                                  torch.as_tensor(SIGMA_FLOOR, dtype=torch.float32))
        return sigma.to(windows.dtype)

    def covariance(self, features: np.ndarray, glance: np.ndarray | None = None) -> np.ndarray:
        """R_t (T, 3, 3) = diag(σ²) for one episode's (T, 6) features."""
        features = check_array("features", features, (None, 6))
        g = None
        if glance is not None and self.feature_set.glance:
            g = np.repeat(check_array("glance", glance, (3,))[None], features.shape[0], axis=0)
        sigma = self.sigma_windows(make_windows(features, self.window), g)
        return diag_cov(sigma)

    # --- persistence --------------------------------------------------------------------------
    def _component(self) -> tuple[FeatureSet, int, dict, dict[str, np.ndarray]]:
        arrays = module_arrays(self.net) | {"err_scale": self.err_scale,
                                            "calibration": self.calibration}
        config = {"net": self.net_config.to_json(), "fit": dataclasses.asdict(self.fit_config),
                  "info": self.info}
        return self.feature_set, self.window, config, arrays

    @classmethod
    def _from_arrays(cls, fs: FeatureSet, manifest: dict, arrays: dict[str, np.ndarray]
                     ) -> NLLCritic:
        critic = cls(fs, int(manifest["window"]), NetConfig.from_json(manifest["config"]["net"]),
                     FitConfig(**manifest["config"]["fit"]))
        set_float_arrays(critic, arrays, ("err_scale", "calibration"))
        em = arrays.get("net.extra.mean")
        has_extra = em is not None and em.size > 0
        critic.net = WindowEnsemble(critic.net_config, 1, fs.columns, critic.window,
                                    arrays["net.input.mean"], arrays["net.input.scale"], 3,
                                    em if has_extra else None,
                                    arrays["net.extra.scale"] if has_extra else None)
        critic.net.load_state_dict(module_state(arrays))
        critic.net.eval()
        return critic


def _nll_loss(net: torch.nn.Module, batch: tuple) -> torch.Tensor:
    """Gaussian NLL of standardised residuals under the network's per-axis log σ."""
    x, e, g = batch if len(batch) == 3 else (*batch, None)
    log_sigma = net(x, g)                                         # (E, B, 3)
    return (log_sigma + 0.5 * (e * torch.exp(-log_sigma)) ** 2).sum(-1).mean(-1)


def diag_cov(sigma: np.ndarray) -> np.ndarray:
    """(N, 3) per-axis σ → (N, 3, 3) diagonal covariances."""
    sigma = np.asarray(sigma)
    cov = np.zeros(sigma.shape + (3,))
    # the diagonal as a strided view of the flat 3 × 3 blocks: no index arrays (this runs twice
    # per filter step, where every numpy call counts)
    cov.reshape(sigma.shape[0], 9)[:, ::4] = sigma ** 2
    return cov


def load_critic(directory: Path) -> NLLCritic:
    """Load a saved critic."""
    return NLLCritic.load(directory)
