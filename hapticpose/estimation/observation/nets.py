"""The window network of Γ and the critic (MLP over a flattened window, or LSTM over a window).

Every network takes RAW windows ``(B, w, 6)`` of ``[q1, q2, L1, L2, F1, F2]``: the column
selection and the input standardisation are its first layer (`AffineInput`), so every fast form
derived from it (`hapticpose.estimation.inference`) computes the same function. Ensembles are
natively batched (`WindowEnsemble`, weights (E, in, out)); training them is `fitting`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from hapticpose.estimation.lazy import lazy_exports
from hapticpose.estimation.learned.batched import AffineInput, BatchedLSTM, BatchedMLP


@dataclass
class NetConfig:
    """Architecture of a window network.

    Attributes:
        kind: ``mlp`` or ``lstm``.
        hidden: MLP hidden widths, or (for the LSTM) the head widths after the recurrent layers.
        lstm_hidden: LSTM state size.
        lstm_layers: stacked LSTM layers.
        dropout: dropout probability in the hidden layers.
    """

    kind: str = "mlp"
    hidden: tuple[int, ...] = (256, 256)
    lstm_hidden: int = 64
    lstm_layers: int = 1
    dropout: float = 0.1

    def to_json(self) -> dict:
        """JSON-able dict."""
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_json(cls, d: dict) -> NetConfig:
        """Inverse of `to_json`."""
        d = dict(d)
        d["hidden"] = tuple(d.get("hidden", ()))
        return cls(**d)



class WindowEnsemble(nn.Module):
    """E window networks trained as one module: raw window (B, w, 6) [+ extra (B, e)] → (E, B, out).

    The column selection and standardisation are `AffineInput` layers (``input`` for the window,
    ``extra`` for e.g. the encoded glance); the encoder is the flattened window (MLP) or a
    `BatchedLSTM`'s last output; the head is a `BatchedMLP`. Γ is the members' mean
    (averaging (x̃, ỹ, cos θ, sin θ) gives the mean position and the circular mean of θ); the
    critic is an ensemble of one. Fast forms: `hapticpose.estimation.inference.to_inference`.

    Args:
        config: architecture.
        members: E.
        columns: feature columns used (indices into the 6 raw features).
        window: w, rows per window.
        in_mean, in_scale: (len(columns),) standardisation of the selected columns.
        out_dim: output width.
        extra_mean, extra_scale: (e,) standardisation of the extra input, or ``None``.
        generator: seeds the members' initialisation.
    """

    def __init__(self, config: NetConfig, members: int, columns: Sequence[int], window: int,
                 in_mean: np.ndarray, in_scale: np.ndarray, out_dim: int,
                 extra_mean: np.ndarray | None = None, extra_scale: np.ndarray | None = None,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.config = config
        self.members = int(members)
        self.window = int(window)
        self.out_dim = int(out_dim)
        self.input = AffineInput(in_mean, in_scale, columns)
        self.extra = AffineInput(np.zeros(0) if extra_mean is None else extra_mean,
                                 np.ones(0) if extra_scale is None else extra_scale)
        self.extra_dim = self.extra.dim
        d = self.input.dim
        if config.kind == "mlp":
            self.lstm = None
            first = d * self.window + self.extra_dim
        elif config.kind == "lstm":
            self.lstm = BatchedLSTM(self.members, d, config.lstm_hidden, config.lstm_layers,
                                    config.dropout if config.lstm_layers > 1 else 0.0,
                                    generator)
            first = config.lstm_hidden + self.extra_dim
        else:
            raise ValueError(f"unknown network kind {config.kind!r} (mlp or lstm)")
        self.head = BatchedMLP(self.members, first, config.hidden, out_dim, config.dropout,
                               generator)

    def forward(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, w, 6) raw window [+ (B, e) raw extra] → (E, B, out_dim), one row per member."""
        x = self.input(window)
        if self.extra_dim and extra is None:
            raise ValueError("this network needs its extra input (e.g. the glance)")
        e = self.extra(extra) if self.extra_dim else None
        if self.lstm is None:
            h = x.reshape(x.shape[0], -1)
            if e is not None:
                h = torch.cat([h, e], dim=-1)
        else:
            h = self.lstm(x)
            if e is not None:
                h = torch.cat([h, e.expand(self.members, *e.shape)], dim=-1)
        return self.head(h)

    def mean(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, w, 6) [+ (B, e)] → (B, out_dim), the members' mean (training form)."""
        return self(window, extra).mean(0)


# names that moved to the sibling modules, still importable from here
__getattr__, _ = lazy_exports(__name__, {
    "hapticpose.estimation.inference": ("BF16_CHUNK", "run_batched"),
    "hapticpose.estimation.learned.fitting": ("FitConfig", "fit_network", "seed_torch",
                                              "to_tensor"),
})
