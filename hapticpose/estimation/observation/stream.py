"""`StreamObservationModel`: a stateful Γ, an LSTM that reads the episode row by row from row 0.

The window Γ (`hapticpose.estimation.observation.lstm`) reads each w-row window from a zero
state, so the pose at row t is a function of rows t − w + 1 … t only, and an MPC rollout must
re-run every window of every predicted row. The stream Γ carries its state along the episode:
the pose at row t is a function of rows 0 … t, and continuing from the state at the current row
costs one LSTM cell step per predicted row. It is a different function (it was trained as one),
not a faster form of the window Γ; `hapticpose train` fits it on the same roles (unless
``--no-stream-gamma``) and stores it in the model set beside Γ (``stream_observation/``). The
controllers use it with ``--gamma stream`` (and ``auto``, the default); the estimators keep the
window Γ.

Inputs per row: the feature set's columns, standardised, with the actuator angles taken relative
to the episode's first row as the window Γ does (``start_relative``); a glance set appends the
standardised glance [x, y, cos θ, sin θ] to every row and predicts the pose relative to it. The
output is [x̃, ỹ, cos θ, sin θ] decoded by a `PoseCoder`, as for the window Γ.

Shapes: one episode's features (T, 6) → poses (T, 3) ``[x_mm, y_mm, θ_rad]``; a rollout's
predicted rows (m, H, 6) → (m, H, 3). The state is a `StreamState` of batch 1 until a rollout
expands it to m.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hapticpose.data.episode import Episode
from hapticpose.data.features import FeatureSet
from hapticpose.estimation.base import ObservationModel
from hapticpose.estimation.learned.arrays import ModelInputError, check_array
from hapticpose.estimation.learned.components import (
    ModelFileError,
    component_feature_set,
    module_arrays,
    module_state,
    save_component,
    weights_misfit,
)
from hapticpose.estimation.learned.fitting import FitConfig
from hapticpose.estimation.learned.standardize import Standardizer
from hapticpose.estimation.observation.neural import (
    ANGLE_COLUMNS,
    encode_glance,
    torch_encode_glance,
)
from hapticpose.estimation.observation.windows import PoseCoder, pose_targets, relative_to_start

#: The component's folder in a model set.
STREAM_DIR = "stream_observation"


class StreamNet(nn.Module):
    """Standardised rows → LSTM (state carried) → head → [x̃, ỹ, cos θ, sin θ].

    The head reads the LSTM's output beside the row itself [and the glance].

    The row beside the state lets the head map the current features directly, as the window
    Γ does, and leaves the state to carry what the history adds; the glance, constant over an
    episode, enters the head only (as in the window Γ).

    Args:
        columns: feature columns read from each (6,) row.
        hidden: LSTM units.
        head: hidden units of the head.
        dropout: dropout before the head's output layer (training only).
        mean, scale: (len(columns),) input standardisation.
        extra_mean, extra_scale: (4,) glance standardisation, or None (no glance).
    """

    def __init__(self, columns: Sequence[int], hidden: int, head: int, dropout: float,
                 mean: np.ndarray, scale: np.ndarray, extra_mean: np.ndarray | None = None,
                 extra_scale: np.ndarray | None = None):
        super().__init__()
        self.columns = [int(c) for c in columns]
        self.register_buffer("input_mean", torch.as_tensor(np.asarray(mean), dtype=torch.float32))
        self.register_buffer("input_scale", torch.as_tensor(np.asarray(scale),
                                                            dtype=torch.float32))
        n_extra = 0 if extra_mean is None else 4
        self.has_extra = extra_mean is not None
        empty = np.zeros(0)
        self.register_buffer("extra_mean", torch.as_tensor(
            empty if extra_mean is None else np.asarray(extra_mean), dtype=torch.float32))
        self.register_buffer("extra_scale", torch.as_tensor(
            empty if extra_scale is None else np.asarray(extra_scale), dtype=torch.float32))
        n_in = len(self.columns)
        self.lstm = nn.LSTM(n_in, int(hidden), batch_first=True)
        self.head = nn.Sequential(nn.Linear(int(hidden) + n_in + n_extra, int(head)), nn.ReLU(),
                                  nn.Dropout(float(dropout)), nn.Linear(int(head), 4))

    def forward(self, rows: torch.Tensor, extra: torch.Tensor | None = None,
                state: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """(B, T, 6) rows [+ (B, 4) encoded glance] → ((B, T, 4) outputs, the state after row T).

        The rows are already start-relative; the pass starts from ``state`` (None: zero).
        """
        x = (rows[..., self.columns] - self.input_mean) / self.input_scale
        out, new_state = self.lstm(x, state)
        parts = [out, x]
        if self.has_extra:
            if extra is None:
                raise ModelInputError("this stream Γ needs the initial glance")
            e = (extra - self.extra_mean) / self.extra_scale
            parts.append(e[:, None, :].expand(-1, x.shape[1], -1))
        return self.head(torch.cat(parts, dim=-1)), new_state


@dataclass
class StreamState:
    """Where the stream Γ is in an episode.

    Attributes:
        hc: the LSTM's (h, c), each (1, B, hidden).
        start: (6,) the episode's first feature row (the start-relative inputs' reference).
        glance: (3,) the glance pose (glance sets), else None.
        pose: (3,) Γ's pose at the last row read (None before the first row).
        rows: rows read so far.
    """

    hc: tuple[torch.Tensor, torch.Tensor] | None
    start: torch.Tensor
    glance: torch.Tensor | None
    pose: np.ndarray | None = None
    rows: int = 0


class StreamObservationModel(ObservationModel):
    """Stateful Γ (see the module docstring): one LSTM member over whole episodes.

    Args:
        feature_set: the model set's feature set.
        hidden: LSTM units.
        head: head units.
        dropout: head dropout while training.
        fit: optimisation settings; ``batch_size`` counts episodes.
        start_relative: feature columns taken relative to the episode's first row.
    """

    backend = "stream-lstm"
    default_fit = FitConfig(epochs=80, batch_size=8, lr=3e-3, weight_decay=1e-5, patience=10)

    def __init__(self, feature_set: FeatureSet, hidden: int = 64, head: int = 128,
                 dropout: float = 0.1, fit: FitConfig | None = None,
                 start_relative: Sequence[int] = ANGLE_COLUMNS):
        self.feature_set = feature_set
        self.hidden, self.head, self.dropout = int(hidden), int(head), float(dropout)
        if self.hidden < 1 or self.head < 1 or not 0.0 <= self.dropout < 1.0:
            raise ValueError("StreamObservationModel: hidden, head ≥ 1 and dropout in [0, 1)")
        self.fit_config = fit or dataclasses.replace(self.default_fit)
        self.start_relative = tuple(int(c) for c in start_relative)
        self.start_base: np.ndarray | None = None
        self.coder: PoseCoder | None = None
        self.net: StreamNet | None = None
        self.info: dict[str, Any] = {}

    @property
    def needs_start(self) -> bool:
        """Always: the state starts at the episode's first row."""
        return True

    # --- inputs -------------------------------------------------------------------------------
    def _shifted(self, features: np.ndarray) -> np.ndarray:
        """(T, 6) rows of one episode, the start-relative columns as ``x − x_0 + base``."""
        return relative_to_start(features[None], features[:1], self.start_relative,
                                 self.start_base)[0]

    def _checked_glance(self, glance: np.ndarray | None) -> np.ndarray | None:
        """The (3,) glance of a glance set (checked; required), else None."""
        if not self.feature_set.glance:
            return None
        if glance is None:
            raise ModelInputError(f"feature set {self.feature_set.number} needs the glance")
        return check_array("glance", glance, (3,))

    def _targets(self, ep: Episode) -> np.ndarray:
        """(T, 3) what the network learns: the pose, or with a glance the pose relative to it."""
        return pose_targets(ep.pose, ep.pose[0] if self.feature_set.glance else None)

    # --- training -----------------------------------------------------------------------------
    def fit(self, episodes: Sequence[Episode], *, seed: int = 0,
            validation: Sequence[Episode] | None = None, progress: bool = False
            ) -> StreamObservationModel:
        """Train on whole labelled episodes; ``validation`` (episodes) drives early stopping.

        Raises:
            ModelInputError: no episodes, or one without a true pose.
        """
        episodes, validation = list(episodes), list(validation or [])
        if not episodes:
            raise ModelInputError("no training episodes")
        for ep in episodes + validation:
            if ep.pose is None:
                raise ModelInputError(f"episode {ep.name} has no true pose; cannot train on it")
        cols = list(self.start_relative)
        self.start_base = np.mean([ep.features[0, cols] for ep in episodes], axis=0) \
            if cols else np.zeros(0)
        rows = np.concatenate([self._shifted(ep.features) for ep in episodes])
        scaler = Standardizer.fit(rows[:, list(self.feature_set.columns)])
        target = np.concatenate([self._targets(ep) for ep in episodes])
        self.coder = PoseCoder.fit(target)
        extra = None
        if self.feature_set.glance:
            extra = Standardizer.fit(encode_glance(np.stack([ep.pose[0] for ep in episodes])),
                                     floor=0.1)
        torch.manual_seed(int(seed))
        net = StreamNet(self.feature_set.columns, self.hidden, self.head, self.dropout,
                        scaler.mean, scaler.scale, None if extra is None else extra.mean,
                        None if extra is None else extra.scale)
        train, val = self._batch(episodes), self._batch(validation) if validation else None
        self.info = _fit_sequences(net, train, val, self.coder.theta_scale, self.fit_config,
                                   seed, progress)
        self.net = net.eval()
        return self

    def _batch(self, episodes: Sequence[Episode]) -> dict[str, torch.Tensor]:
        """Padded tensors of whole episodes: rows (E, T, 6), target (E, T, 4), mask (E, T)."""
        n = max(len(ep) for ep in episodes)
        rows = np.zeros((len(episodes), n, 6))
        target = np.zeros((len(episodes), n, 4))
        mask = np.zeros((len(episodes), n))
        extra = np.zeros((len(episodes), 4))
        for i, ep in enumerate(episodes):
            t = len(ep)
            rows[i, :t] = self._shifted(ep.features)
            rows[i, t:] = rows[i, t - 1]
            target[i, :t] = self.coder.encode(self._targets(ep))
            mask[i, :t] = 1.0
            if self.feature_set.glance:
                extra[i] = encode_glance(ep.pose[:1])[0]
        f32 = torch.float32
        return {"rows": torch.as_tensor(rows, dtype=f32),
                "target": torch.as_tensor(target, dtype=f32),
                "mask": torch.as_tensor(mask, dtype=f32),
                "extra": torch.as_tensor(extra, dtype=f32) if self.feature_set.glance else None}

    # --- prediction ---------------------------------------------------------------------------
    def predict(self, features: np.ndarray, glance: np.ndarray | None = None) -> np.ndarray:
        """Poses of one episode read from its first row: (T, 6) [+ (3,) glance] → (T, 3)."""
        features = check_array("features", features, (None, 6))
        state = self.begin(features[0], glance)
        return self.advance(state, features).astype(np.float64)

    def begin(self, first_row: np.ndarray, glance: np.ndarray | None = None) -> StreamState:
        """A fresh state for an episode starting at ``first_row`` (6,) (nothing read yet)."""
        first = check_array("first_row", first_row, (6,))
        g = self._checked_glance(glance)
        return StreamState(hc=None, start=torch.tensor(np.array(first), dtype=torch.float32),
                           glance=None if g is None else torch.tensor(np.array(g),
                                                                      dtype=torch.float32))

    def _net_inputs(self, state: StreamState, rows: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, n, 6) raw rows → start-relative rows, and the encoded glance (B, 4) or None."""
        if self.start_relative:
            rows = relative_to_start(rows, state.start.expand(rows.shape[0], 6),
                                     self.start_relative, self.start_base)
        extra = None
        if state.glance is not None:
            extra = torch_encode_glance(state.glance[None]).expand(rows.shape[0], 4)
        return rows, extra

    def advance(self, state: StreamState, rows: np.ndarray) -> np.ndarray:
        """Read the next (n, 6) rows of the episode into ``state``; their poses (n, 3).

        ``state`` is updated in place (its LSTM state, pose and row count).
        """
        rows = check_array("rows", rows, (None, 6))
        if self.net is None:
            raise ModelInputError("the stream Γ is not trained")
        with torch.no_grad():
            x, extra = self._net_inputs(state,
                                        torch.tensor(np.array(rows), dtype=torch.float32)[None])
            out, state.hc = self.net(x, extra, state.hc)
            pose = self.coder.decode_torch(out[0], state.glance).numpy().astype(np.float64)
        if len(pose):
            state.pose = pose[-1].copy()
        state.rows += len(pose)
        return pose

    def rollout(self, state: StreamState, rows: torch.Tensor) -> torch.Tensor:
        """(m, H, 6) predicted rows continued from ``state`` (not changed) → (m, H, 3) poses.

        Every sample continues from the same state: one LSTM pass of H cell steps at batch m.
        """
        if rows.ndim != 3 or rows.shape[2] != 6:
            raise ModelInputError(f"rows must have shape (m, H, 6), got {tuple(rows.shape)}")
        if state.hc is None:
            raise ModelInputError("the stream Γ has read no row of this episode yet")
        m = rows.shape[0]
        with torch.no_grad():
            x, extra = self._net_inputs(state, rows.float())
            hc = tuple(s.expand(-1, m, -1).contiguous() for s in state.hc)
            out, _ = self.net(x, extra, hc)
            return self.coder.decode_torch(out, state.glance)

    # --- persistence --------------------------------------------------------------------------
    def _config(self) -> dict[str, Any]:
        return {"hidden": self.hidden, "head": self.head, "dropout": self.dropout,
                "fit": dataclasses.asdict(self.fit_config),
                "start_relative": list(self.start_relative), "info": self.info}

    def save(self, directory: Path) -> None:
        """Write ``component.json`` and ``weights.safetensors`` into ``directory``."""
        if self.net is None:
            raise ModelInputError("the stream Γ is not trained")
        arrays = module_arrays(self.net)
        arrays |= {f"coder.{k}": v for k, v in self.coder.to_arrays().items()}
        arrays["start_base"] = np.asarray(self.start_base, dtype=np.float64)
        save_component(Path(directory), "observation", self.backend, self.feature_set, 1,
                       self._config(), arrays)

    @classmethod
    def from_component(cls, manifest: dict, arrays: dict[str, np.ndarray], directory: Path
                       ) -> StreamObservationModel:
        """Build from a component checked by `parse_component` (one-line errors)."""
        fs = component_feature_set(manifest, Path(directory))
        cfg = manifest["config"]
        try:
            model = cls(fs, cfg["hidden"], cfg["head"], cfg["dropout"], FitConfig(**cfg["fit"]),
                        cfg["start_relative"])
            model.start_base = np.asarray(arrays["start_base"], np.float64)
            if model.start_base.shape != (len(model.start_relative),):
                raise ValueError(f"start_base has shape {model.start_base.shape}")
            model.coder = PoseCoder.from_arrays(arrays, "coder.")
            extra_mean = arrays.get("net.extra_mean")
            has_extra = extra_mean is not None and extra_mean.size > 0
            if has_extra != fs.glance:
                raise ValueError("glance inputs do not match the feature set")
            net = StreamNet(fs.columns, model.hidden, model.head, model.dropout,
                            arrays["net.input_mean"], arrays["net.input_scale"],
                            extra_mean if has_extra else None,
                            arrays["net.extra_scale"] if has_extra else None)
            net.load_state_dict(module_state(arrays))
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ModelFileError(f"{directory}: stream Γ weights do not fit the manifest "
                                 f"({weights_misfit(exc)})") from None
        model.net = net.eval()
        model.info = cfg.get("info", {})
        return model


def _sequence_loss(net: StreamNet, batch: dict[str, torch.Tensor], weights: torch.Tensor
                   ) -> torch.Tensor:
    """Masked, weighted squared error per valid row (a scalar)."""
    out, _ = net(batch["rows"], batch["extra"])
    err = ((out - batch["target"]) ** 2 * weights).sum(-1)
    return (err * batch["mask"]).sum() / batch["mask"].sum().clamp(min=1.0)


def _select(batch: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    """The episodes ``idx`` of a padded batch, trimmed to their longest length."""
    n = int(batch["mask"][idx].sum(1).max())
    return {k: None if v is None else (v[idx] if k == "extra" else v[idx, :n])
            for k, v in batch.items()}


def _fit_sequences(net: StreamNet, train: dict[str, torch.Tensor],
                   val: dict[str, torch.Tensor] | None, theta_scale: float, cfg: FitConfig,
                   seed: int, progress: bool) -> dict[str, Any]:
    """AdamW over shuffled batches of whole episodes, early-stopped on the validation loss."""
    weights = torch.tensor([1.0, 1.0, 0.5 / theta_scale ** 2, 0.5 / theta_scale ** 2])
    gen = torch.Generator().manual_seed(int(seed))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    n = train["rows"].shape[0]
    best, best_epoch, stale = math.inf, -1, 0
    best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    history: list[float] = []
    prog = None
    if progress:
        from rich.console import Console
        from rich.progress import Progress

        prog = Progress(console=Console(stderr=True), transient=True)
        prog.start()
        task = prog.add_task("stream Γ", total=cfg.epochs)
    try:
        for epoch in range(cfg.epochs):
            net.train()
            perm = torch.randperm(n, generator=gen)
            for i in range(0, n, cfg.batch_size):
                loss = _sequence_loss(net, _select(train, perm[i:i + cfg.batch_size]), weights)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                # whole-episode BPTT: an exploding step would undo the epoch
                nn.utils.clip_grad_norm_(net.parameters(), 1.0)
                opt.step()
            sched.step()
            net.eval()
            with torch.no_grad():
                score = float(_sequence_loss(net, val if val is not None else train, weights))
            history.append(score)
            if score < best - 1e-6:
                best, best_epoch, stale = score, epoch, 0
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            else:
                stale += 1
            if prog:
                prog.update(task, advance=1, description=f"stream Γ val {score:.4f}")
            if stale >= cfg.patience:
                break
    finally:
        if prog:
            prog.stop()
    net.load_state_dict(best_state)
    return {"epochs": len(history), "best_epoch": best_epoch,
            "best_val_loss": best if math.isfinite(best) else None}


__all__ = ["STREAM_DIR", "StreamNet", "StreamObservationModel", "StreamState"]
