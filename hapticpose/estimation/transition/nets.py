"""`DeltaNet`: a network on a short raw history that sees row differences explicitly.

Row-to-row changes of the features are tiny next to their spread (a step moves q by about 3e-4
against a std of 0.08), so a network fed standardised raw rows must learn fine differences of
large numbers. `DeltaNet` computes the differences itself and standardises them on their own
scale, alongside the current row and the action. Used by the transition model (feature change)
and the haptic-odometry motion prior (pose change).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from hapticpose.estimation.learned.layers import mlp
from hapticpose.estimation.learned.standardize import Standardizer
from hapticpose.estimation.observation.net_eval import numpy_buffers
from hapticpose.estimation.observation.nets import run_sequential


class DeltaNet(nn.Module):
    """Raw history (B, rows, 6) + action (B, 2) → (B, out_dim).

    Args:
        rows: history rows (oldest first); ``rows - 1`` differences are formed.
        columns: feature columns used.
        stats: ``{"diff_mean", "diff_scale", "cur_mean", "cur_scale", "act_mean", "act_scale"}``
            arrays (per selected column / per action component).
        hidden: MLP widths.
        out_dim: output width.
        dropout: dropout probability.
    """

    def __init__(self, rows: int, columns: Sequence[int], stats: dict[str, np.ndarray],
                 hidden: Sequence[int], out_dim: int, dropout: float = 0.0):
        super().__init__()
        self.rows = int(rows)
        self.out_dim = int(out_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.dropout = float(dropout)
        self.register_buffer("columns", torch.as_tensor(list(columns), dtype=torch.long))
        for key in ("diff_mean", "diff_scale", "cur_mean", "cur_scale", "act_mean", "act_scale"):
            self.register_buffer(key, torch.as_tensor(np.asarray(stats[key]),
                                                      dtype=torch.float32))
        d = len(columns)
        self.body = mlp(d * (self.rows - 1) + d + 2, self.hidden, out_dim, dropout)

    @staticmethod
    def fit_stats(history: np.ndarray, action: np.ndarray, columns: Sequence[int]
                  ) -> dict[str, np.ndarray]:
        """Standardisation statistics from training (N, rows, 6) histories and (N, 2) actions."""
        h = history[:, :, list(columns)]
        diff = Standardizer.fit((h[:, 1:] - h[:, :-1]).reshape(-1, h.shape[-1]))
        cur = Standardizer.fit(h[:, -1])
        act = Standardizer.fit(action)
        return {"diff_mean": diff.mean, "diff_scale": diff.scale, "cur_mean": cur.mean,
                "cur_scale": cur.scale, "act_mean": act.mean, "act_scale": act.scale}

    def forward(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, rows, 6), (B, 2) → (B, out_dim)."""
        h = history.index_select(-1, self.columns)
        diff = ((h[:, 1:] - h[:, :-1]) - self.diff_mean) / self.diff_scale
        cur = (h[:, -1] - self.cur_mean) / self.cur_scale
        act = (action - self.act_mean) / self.act_scale
        return run_sequential(self.body, torch.cat([diff.reshape(h.shape[0], -1), cur, act],
                                                   dim=-1))

    def numpy_forward(self, history: np.ndarray, action: np.ndarray) -> np.ndarray:
        """`forward` of float64 (B, rows, 6), (B, 2) arrays in eval mode → (B, out_dim) float64.

        No grad. The differences and standardisation run in numpy float32 — the same IEEE
        float32 operations as `forward` on ``to_tensor`` inputs, so the same numbers — since at
        batch 1 a dozen small torch dispatches were most of the motion prior's time per filter
        step (~13 of its ~20 torch calls).
        """
        if self.training:
            with torch.no_grad():
                return self(torch.from_numpy(np.array(history, dtype=np.float32)),
                            torch.from_numpy(np.array(action, dtype=np.float32))).double().numpy()
        columns, diff_mean, diff_scale, cur_mean, cur_scale, act_mean, act_scale = \
            numpy_buffers(self, ("columns", "diff_mean", "diff_scale", "cur_mean", "cur_scale",
                                 "act_mean", "act_scale"))
        h = np.asarray(history)[:, :, columns].astype(np.float32)
        diff = ((h[:, 1:] - h[:, :-1]) - diff_mean) / diff_scale
        cur = (h[:, -1] - cur_mean) / cur_scale
        act = (np.asarray(action).astype(np.float32) - act_mean) / act_scale
        x = np.concatenate([diff.reshape(h.shape[0], -1), cur, act], axis=-1)
        with torch.no_grad():
            return run_sequential(self.body, torch.from_numpy(x)).double().numpy()


def mean_var_loss(out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE on the mean half of ``out`` plus Gaussian NLL of the log-variance half.

    The mean is detached inside the NLL term, so the variance head cannot trade accuracy of the
    mean for a larger variance (the mean is trained by the MSE alone).
    """
    k = target.shape[-1]
    mean, log_var = out[:, :k], out[:, k:]
    mse = ((mean - target) ** 2).sum(-1)
    nll = 0.5 * (log_var + (target - mean.detach()) ** 2 * torch.exp(-log_var)).sum(-1)
    return (mse + nll).mean()


class LSTMDeltaNet(nn.Module):
    """LSTM over the k row differences of a raw history, then an MLP head with the action.

    Each of the ``rows - 1`` LSTM steps sees ``[standardised x_i − x_{i-1}, standardised x_i]``
    (12 values, oldest first); the last hidden state is joined with the standardised action and
    goes through the head. Its standardisation buffers carry an ``s_`` prefix, so nothing mistakes
    it for a `DeltaNet` (whose fused evaluation in ``control/rollout.py`` relies on that layout).

    Args:
        rows: history rows k + 1 (≥ 2).
        columns: feature columns used.
        stats: the `DeltaNet.fit_stats` dictionary.
        hidden: head widths.
        out_dim: output width.
        dropout: dropout probability in the head.
        lstm_hidden: LSTM state size.
    """

    STATS = ("diff_mean", "diff_scale", "cur_mean", "cur_scale", "act_mean", "act_scale")

    def __init__(self, rows: int, columns: Sequence[int], stats: dict[str, np.ndarray],
                 hidden: Sequence[int], out_dim: int, dropout: float = 0.0,
                 lstm_hidden: int = 64):
        super().__init__()
        if rows < 2:
            raise ValueError(f"an LSTM transition needs ≥ 2 history rows, got {rows}")
        self.rows = int(rows)
        self.out_dim = int(out_dim)
        self.register_buffer("s_columns", torch.as_tensor(list(columns), dtype=torch.long))
        for key in self.STATS:
            self.register_buffer("s_" + key, torch.as_tensor(np.asarray(stats[key]),
                                                             dtype=torch.float32))
        d = len(columns)
        self.lstm = nn.LSTM(2 * d, int(lstm_hidden), batch_first=True)
        self.body = mlp(int(lstm_hidden) + 2, tuple(int(h) for h in hidden), out_dim, dropout)

    @classmethod
    def stats_from_state(cls, state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        """The ``stats`` dictionary stored in a state dict."""
        return {k: state["s_" + k].numpy() for k in cls.STATS}

    def forward(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, rows, 6), (B, 2) → (B, out_dim)."""
        h = history.index_select(-1, self.s_columns)
        diff = ((h[:, 1:] - h[:, :-1]) - self.s_diff_mean) / self.s_diff_scale
        cur = (h[:, 1:] - self.s_cur_mean) / self.s_cur_scale
        out, _ = self.lstm(torch.cat([diff, cur], dim=-1))
        act = (action - self.s_act_mean) / self.s_act_scale
        return run_sequential(self.body, torch.cat([out[:, -1], act], dim=-1))
