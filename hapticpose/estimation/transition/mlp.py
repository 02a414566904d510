"""Transition model in feature space, delta form, as a batched ensemble of MLPs (`DeltaEnsemble`).

x_{t+1} = x_t + f(x_{t-k..t}, a_t). Each member predicts a mean and a log-variance of the
standardised change; the ensemble's variance is the mean member variance plus the spread of the
member means (aleatoric + epistemic).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from hapticpose.data.episode import Episode
from hapticpose.estimation.base import TransitionModel
from hapticpose.estimation.learned import fitting
from hapticpose.estimation.learned.arrays import ModelInputError, check_array
from hapticpose.estimation.learned.batched import init_members
from hapticpose.estimation.learned.components import SavedComponent, module_arrays, module_state
from hapticpose.estimation.learned.fitting import FitConfig, to_tensor
from hapticpose.estimation.learned.standardize import Standardizer
from hapticpose.estimation.observation.windows import make_windows
from hapticpose.estimation.transition.nets import STATS, DeltaEnsemble, fit_stats, mean_var_loss

#: Rows trimmed from the end of ``drop`` episodes: the object is falling there.
DROP_TRIM_ROWS = 3


def transition_samples(episodes: Sequence[Episode], history: int
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(hist (N, k+1, 6), action (N, 2), delta (N, 6)) of every usable step, drops trimmed."""
    hs, acts, deltas = [], [], []
    for ep in episodes:
        n = len(ep) - (DROP_TRIM_ROWS if ep.end_reason == "drop" else 0)
        if n < 2:
            continue
        f = ep.features[:n]
        hs.append(make_windows(f, history + 1)[:-1])
        acts.append(ep.action[:n - 1])
        deltas.append(np.diff(f, axis=0))
    if not hs:
        raise ModelInputError("no transitions to train on (episodes too short)")
    return np.concatenate(hs), np.concatenate(acts), np.concatenate(deltas)


@dataclass
class TransitionConfig:
    """Ensemble settings.

    Attributes:
        members: networks in the ensemble.
        hidden: MLP widths (the whole network for the MLP, the head for the LSTM).
        dropout: dropout probability in the MLP layers.
        lstm_hidden: LSTM state size (LSTM backend only).
    """

    members: int = 3
    hidden: tuple[int, ...] = (128, 128)
    dropout: float = 0.0
    lstm_hidden: int = 64


def _transition_loss(net: torch.nn.Module, batch: tuple) -> torch.Tensor:
    """Gaussian NLL of the standardised feature change (history, action, delta)."""
    h, a, d = batch
    return mean_var_loss(net(h, a), d)


class MLPTransition(SavedComponent, TransitionModel):
    """A `DeltaEnsemble` of MLPs over the last k+1 rows (all six features) and the action."""

    role = "transition"
    backend = "mlp"
    load_checks_backend = True

    def __init__(self, history: int = 2, config: TransitionConfig | None = None,
                 fit: FitConfig | None = None):
        self.history = int(history)
        self.config = config or TransitionConfig()
        self.fit_config = fit or FitConfig(epochs=25, batch_size=512, lr=2e-3,
                                           weight_decay=1e-5, patience=4, max_train_rows=20000)
        self.delta_scale = np.ones(6)
        self.net: torch.nn.Module | None = None
        self.info: dict = {}

    def fit(self, episodes: Sequence[Episode], *, seed: int = 0,
            validation: Sequence[Episode] | None = None, progress: bool = False
            ) -> MLPTransition:
        """Train the members (one module, each its own init) on ``episodes``.

        ``validation`` stops each member early.
        """
        hist, act, delta = transition_samples(episodes, self.history)
        self.delta_scale = Standardizer.fit(delta).scale
        stats = fit_stats(hist, act, range(6))
        train = (to_tensor(hist), to_tensor(act), to_tensor(delta / self.delta_scale))
        val = None
        if validation:
            vh, va, vd = transition_samples(validation, self.history)
            val = (to_tensor(vh), to_tensor(va), to_tensor(vd / self.delta_scale))

        self.net = self._new_net(stats)
        init_members(self.net, [seed * 1000 + m for m in range(self.config.members)])
        h = fitting.fit_network(self.net, _transition_loss, train, val, self.fit_config,
                                seed * 1000, label=f"transition ×{self.config.members}",
                                progress=progress)
        self.info = {"epochs": h["epochs"], "best_epoch": h["best_epoch"],
                     "train_rows": int(hist.shape[0])}
        return self

    def adapt(self, episodes: Sequence[Episode], validation: Sequence[Episode], *,
              strengths: Sequence[float], fit: FitConfig, seed: int,
              folds: Sequence[tuple[Sequence[Episode], Sequence[Episode]]] = ()) -> dict:
        """Fine-tune the members on ``episodes``, each pulled toward its current weights.

        Input statistics and ``delta_scale`` stay the base's; each member's pull strength is
        chosen on ``validation``. Returns one `fine_tune_network` record per member.
        ``folds`` (``(fitted, validation)`` episode pairs): choose the pull strength and the
        epoch count by cross-validation over them instead (`fine_tune_network_folds`, through
        `fine_tune_episodes`).
        """
        fitting.seed_torch(seed)
        return {"members": fitting.fine_tune_episodes(
            self.net, _transition_loss, self._tensors, episodes, validation, folds, fit, seed,
            strengths)}

    def _tensors(self, episodes: Sequence[Episode]) -> tuple[torch.Tensor, ...]:
        """(history, action, scaled delta) training tensors of ``episodes``."""
        hist, act, delta = transition_samples(episodes, self.history)
        return to_tensor(hist), to_tensor(act), to_tensor(delta / self.delta_scale)

    def _new_net(self, stats: dict[str, np.ndarray],
                 generator: torch.Generator | None = None) -> torch.nn.Module:
        """The untrained ensemble: (B, k+1, 6), (B, 2) → (E, B, 12) [mean, log-variance]."""
        return DeltaEnsemble(self.config.members, self.history + 1, range(6), stats,
                             self.config.hidden, 12, self.config.dropout, generator)

    # --- prediction ---------------------------------------------------------------------------
    def torch_predict(self, history: torch.Tensor, action: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, k+1, 6), (B, 2) torch → (mean (B, 6), var (B, 6)) of x_{t+1} − x_t, no grad."""
        from hapticpose.estimation.inference import to_inference

        with torch.no_grad():
            outs = to_inference(self.net)(history.float(), action.float())      # (E, B, 12)
            scale = torch.as_tensor(self.delta_scale, dtype=torch.float32)
            means = outs[..., :6] * scale
            var = (torch.exp(outs[..., 6:]) * scale ** 2).mean(0) + means.var(0, unbiased=False)
            mean = means.mean(0)
        return mean.to(history.dtype), var.to(history.dtype)

    def predict_delta(self, history: np.ndarray, action: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(N, k+1, 6), (N, 2) → (mean (N, 6), var (N, 6)) of x_{t+1} − x_t."""
        history = check_array("history", history, (None, self.history + 1, 6))
        action = check_array("action", action, (history.shape[0], 2))
        means, vars_ = [], []
        for i in range(0, history.shape[0], 16384):
            m, v = self.torch_predict(torch.tensor(history[i:i + 16384]),
                                      torch.tensor(action[i:i + 16384]))
            means.append(m.numpy())
            vars_.append(v.numpy())
        if not means:
            return np.zeros((0, 6)), np.zeros((0, 6))
        return np.concatenate(means), np.concatenate(vars_)

    # --- persistence --------------------------------------------------------------------------
    def _component(self) -> tuple[None, int, dict, dict[str, np.ndarray]]:
        arrays = {"delta_scale": self.delta_scale} | module_arrays(self.net)
        config = {"history": self.history, "ensemble": dataclasses.asdict(self.config),
                  "fit": dataclasses.asdict(self.fit_config), "info": self.info}
        return None, self.history + 1, config, arrays

    @classmethod
    def _from_arrays(cls, fs: None, manifest: dict, arrays: dict[str, np.ndarray]
                     ) -> MLPTransition:
        cfg = manifest["config"]
        ens = cfg["ensemble"] | {"hidden": tuple(cfg["ensemble"]["hidden"])}
        model = cls(int(cfg["history"]), TransitionConfig(**ens), FitConfig(**cfg["fit"]))
        model.delta_scale = np.asarray(arrays["delta_scale"], np.float64)
        state = module_state(arrays)
        model.net = model._new_net({k: state[f"input.{k}"].numpy() for k in STATS})
        model.net.load_state_dict(state)
        model.net.eval()
        return model
