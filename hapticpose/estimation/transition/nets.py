"""Delta networks: on a short raw history, seeing the row differences explicitly.

Row-to-row changes of the features are tiny next to their spread (a step moves q by about 3e-4
against a std of 0.08), so a network fed standardised raw rows must learn fine differences of
large numbers. These networks form the differences themselves and standardise them on their
own scale, alongside the current row and the action (`DeltaInput`). The ensembles are natively
batched (`DeltaEnsemble`, `LSTMDeltaEnsemble`: outputs (E, B, out)). Used by the transition
model (feature change) and the haptic-odometry motion prior (pose change).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from hapticpose.estimation.learned.batched import BatchedLSTM, BatchedMLP
from hapticpose.estimation.learned.standardize import Standardizer

#: The standardisation statistics of a delta network's input, by name.
STATS = ("diff_mean", "diff_scale", "cur_mean", "cur_scale", "act_mean", "act_scale")


def fit_stats(history: np.ndarray, action: np.ndarray, columns: Sequence[int]
              ) -> dict[str, np.ndarray]:
    """Standardisation statistics from training (N, rows, 6) histories and (N, 2) actions."""
    h = history[:, :, list(columns)]
    diff = Standardizer.fit((h[:, 1:] - h[:, :-1]).reshape(-1, h.shape[-1]))
    cur = Standardizer.fit(h[:, -1])
    act = Standardizer.fit(action)
    return {"diff_mean": diff.mean, "diff_scale": diff.scale, "cur_mean": cur.mean,
            "cur_scale": cur.scale, "act_mean": act.mean, "act_scale": act.scale}


class DeltaInput(nn.Module):
    """The input layer of a delta network: column selection, row differences, standardisation.

    Affine in the raw history and action; written as differences first (not one matrix), so the
    tiny row-to-row changes are not lost to cancellation in float32.

    Args:
        columns: feature columns used.
        stats: the `fit_stats` dictionary.
    """

    def __init__(self, columns: Sequence[int], stats: dict[str, np.ndarray]):
        super().__init__()
        self.register_buffer("columns", torch.as_tensor(list(columns), dtype=torch.long))
        for key in STATS:
            self.register_buffer(key, torch.as_tensor(np.asarray(stats[key]),
                                                      dtype=torch.float32))

    def stats(self) -> dict[str, np.ndarray]:
        """The statistics as numpy arrays."""
        return {k: getattr(self, k).detach().numpy().copy() for k in STATS}

    def parts(self, history: torch.Tensor, action: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, rows, 6), (B, 2) → standardised (diff (B, k, d), cur (B, rows, d), act (B, 2)).

        Also the selected raw rows (B, rows, d); ``cur`` uses the current-row statistics.
        """
        h = history.index_select(-1, self.columns)
        diff = ((h[:, 1:] - h[:, :-1]) - self.diff_mean) / self.diff_scale
        cur = (h - self.cur_mean) / self.cur_scale
        act = (action - self.act_mean) / self.act_scale
        return diff, cur, act, h

    def forward(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, rows, 6), (B, 2) → (B, k·d + d + 2): [Δh standardised, h_t, a]."""
        h = history.index_select(-1, self.columns)
        diff = ((h[:, 1:] - h[:, :-1]) - self.diff_mean) / self.diff_scale
        cur = (h[:, -1] - self.cur_mean) / self.cur_scale
        act = (action - self.act_mean) / self.act_scale
        return torch.cat([diff.reshape(h.shape[0], -1), cur, act], dim=-1)


class DeltaEnsemble(nn.Module):
    """E MLPs on a raw history (B, rows, 6) + action (B, 2) → (E, B, out_dim).

    Args:
        members: E.
        rows: history rows (oldest first); ``rows - 1`` differences are formed.
        columns: feature columns used.
        stats: the `fit_stats` dictionary.
        hidden: MLP widths.
        out_dim: output width.
        dropout: dropout probability.
        generator: seeds the members' initialisation.
    """

    def __init__(self, members: int, rows: int, columns: Sequence[int],
                 stats: dict[str, np.ndarray], hidden: Sequence[int], out_dim: int,
                 dropout: float = 0.0, generator: torch.Generator | None = None):
        super().__init__()
        self.members, self.rows, self.out_dim = int(members), int(rows), int(out_dim)
        self.input = DeltaInput(columns, stats)
        d = len(columns)
        self.head = BatchedMLP(self.members, d * (self.rows - 1) + d + 2, hidden, out_dim,
                               dropout, generator)

    def forward(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, rows, 6), (B, 2) → (E, B, out_dim)."""
        return self.head(self.input(history, action))


class LSTMDeltaEnsemble(nn.Module):
    """E LSTMs over the k row differences of a raw history, then an MLP head with the action.

    Each of the ``rows - 1`` LSTM steps sees ``[standardised x_i − x_{i-1}, standardised x_i]``
    (2d values, oldest first); the last hidden state is joined with the standardised action and
    goes through the head.

    Args:
        members: E.
        rows: history rows k + 1 (≥ 2).
        columns, stats, hidden, out_dim, dropout, generator: as `DeltaEnsemble`.
        lstm_hidden: LSTM state size.
    """

    def __init__(self, members: int, rows: int, columns: Sequence[int],
                 stats: dict[str, np.ndarray], hidden: Sequence[int], out_dim: int,
                 dropout: float = 0.0, lstm_hidden: int = 64,
                 generator: torch.Generator | None = None):
        super().__init__()
        if rows < 2:
            raise ValueError(f"an LSTM transition needs ≥ 2 history rows, got {rows}")
        self.members, self.rows, self.out_dim = int(members), int(rows), int(out_dim)
        self.input = DeltaInput(columns, stats)
        d = len(columns)
        self.lstm = BatchedLSTM(self.members, 2 * d, int(lstm_hidden), generator=generator)
        self.head = BatchedMLP(self.members, int(lstm_hidden) + 2, hidden, out_dim, dropout,
                               generator)

    def steps(self, history: torch.Tensor, action: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """The LSTM's (B, k, 2d) input sequence and the standardised action (B, 2)."""
        diff, cur, act, _ = self.input.parts(history, action)
        return torch.cat([diff, cur[:, 1:]], dim=-1), act

    def forward(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, rows, 6), (B, 2) → (E, B, out_dim)."""
        seq, act = self.steps(history, action)
        h = self.lstm(seq)
        return self.head(torch.cat([h, act.expand(self.members, *act.shape)], dim=-1))


def mean_var_loss(out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE on the mean half of ``out`` plus Gaussian NLL of the log-variance half, per member.

    ``out`` (E, B, 2k), ``target`` (B, k) → (E,) member losses. The mean is detached inside the
    NLL term, so the variance head cannot trade accuracy of the mean for a larger variance (the
    mean is trained by the MSE alone).
    """
    k = target.shape[-1]
    mean, log_var = out[..., :k], out[..., k:]
    mse = ((mean - target) ** 2).sum(-1)
    nll = 0.5 * (log_var + (target - mean.detach()) ** 2 * torch.exp(-log_var)).sum(-1)
    return (mse + nll).mean(-1)
