"""Torch networks shared by the learned models (MLP over a flattened window, LSTM over a window).

Every network takes RAW windows ``(B, w, 6)`` of ``[q1, q2, L1, L2, F1, F2]``: the column
selection and the input standardisation live in buffers of the network, so the torch path used by
MPC rollouts and the numpy path used by the estimators are the same computation. Evaluating them
without gradients is `net_eval`; training them is `fitting` (both re-exported here).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hapticpose.estimation.learned.layers import mlp as mlp_layers
from hapticpose.estimation.lazy import lazy_exports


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



def _window_forward(net: nn.Module, window: torch.Tensor, extra: torch.Tensor | None
                    ) -> torch.Tensor:
    """The forward pass shared by `WindowNet` and its fused ensemble (same buffers and parts).

    Standardise the selected columns, encode the window (flattened for an MLP, the last LSTM
    output otherwise), append the standardised extra input, apply the head.
    """
    x = (window.index_select(-1, net.columns) - net.in_mean) / net.in_scale
    if net.extra_dim:
        if extra is None:
            raise ValueError("this network needs its extra input (e.g. the glance)")
        extra = (extra - net.extra_mean) / net.extra_scale
    return _standardized_forward(net, x, extra)


def _standardized_forward(net: nn.Module, x: torch.Tensor, extra: torch.Tensor | None
                          ) -> torch.Tensor:
    """`_window_forward` after the standardisation: (B, w, d) [+ (B, e)] → (B, out_dim)."""
    h = x.reshape(x.shape[0], -1) if net.lstm is None else lstm_last_output(net.lstm, x)
    if net.extra_dim:
        h = torch.cat([h, extra], dim=-1)
    return run_sequential(net.body, h)



def lstm_last_output(lstm: nn.LSTM, x: torch.Tensor) -> torch.Tensor:
    """``lstm(x)[0][:, -1]`` for a batch-first (B, T, d) input and a zero initial state: (B, H).

    The same `torch.lstm` kernel call that `nn.LSTM.forward` makes, without its per-call
    argument handling (a visible share of a batch-1 step). Its re-check of the flat weight list
    is skipped too: `nn.LSTM` keeps that list in sync when a weight is assigned, and the check is
    only for parametrised weights, which these networks do not use. Without gradients the zero
    initial state is cached (`torch.lstm` does not write it). Anything but a plain
    unidirectional, batch-first LSTM uses the module.
    """
    if lstm.bidirectional or lstm.proj_size or not lstm.batch_first or x.ndim != 3:
        return lstm(x)[0][:, -1]
    shape = (lstm.num_layers, x.shape[0], lstm.hidden_size)
    if torch.is_grad_enabled():
        h0 = x.new_zeros(shape)
    else:
        key = (shape, x.dtype, x.device, torch.is_inference_mode_enabled())
        h0 = _ZERO_STATES.get(key)
        if h0 is None:
            h0 = _ZERO_STATES.setdefault(key, x.new_zeros(shape))
    out = torch.lstm(x, (h0, h0), lstm._flat_weights, lstm.bias, lstm.num_layers,
                     float(lstm.dropout), lstm.training, False, True)[0]
    return out.select(1, -1)


#: Zero LSTM states by (shape, dtype, device, inference mode), for gradient-free calls.
_ZERO_STATES: dict[tuple, torch.Tensor] = {}


def run_sequential(body: nn.Sequential, h: torch.Tensor) -> torch.Tensor:
    """``body(h)`` for an eval-mode head of Linear / ReLU / Dropout layers, as plain functions.

    The same kernels as the modules (so the same numbers), without `nn.Module.__call__` per
    layer: at batch 1 that dispatch costs about as much as a small layer's matmul. A training
    head (dropout active) or any other layer type runs as the module.
    """
    if body.training:
        return body(h)
    for layer in body:
        kind = type(layer)
        if kind is nn.Linear:  # _parameters: the same tensors, without Module.__getattr__
            p = layer._parameters
            h = F.linear(h, p["weight"], p["bias"])
        elif kind is nn.ReLU:
            h = torch.relu(h)
        elif kind is not nn.Dropout:
            h = layer(h)
    return h



class WindowNet(nn.Module):
    """Raw window (B, w, 6) [+ extra (B, e)] → (B, out_dim), standardisation inside.

    Args:
        config: architecture.
        columns: feature columns used (indices into the 6 raw features).
        window: w, rows per window.
        in_mean, in_scale: (len(columns),) standardisation of the selected columns.
        out_dim: output width.
        extra_mean, extra_scale: (e,) standardisation of the extra input (e.g. the glance), or
            empty arrays for none.
    """

    def __init__(self, config: NetConfig, columns: Sequence[int], window: int,
                 in_mean: np.ndarray, in_scale: np.ndarray, out_dim: int,
                 extra_mean: np.ndarray | None = None, extra_scale: np.ndarray | None = None):
        super().__init__()
        self.config = config
        self.window = int(window)
        self.out_dim = int(out_dim)
        d = len(columns)
        extra_mean = np.zeros(0) if extra_mean is None else np.asarray(extra_mean)
        extra_scale = np.ones(0) if extra_scale is None else np.asarray(extra_scale)
        self.extra_dim = int(extra_mean.shape[0])
        f32 = torch.float32
        self.register_buffer("columns", torch.as_tensor(list(columns), dtype=torch.long))
        self.register_buffer("in_mean", torch.as_tensor(in_mean, dtype=f32))
        self.register_buffer("in_scale", torch.as_tensor(in_scale, dtype=f32))
        self.register_buffer("extra_mean", torch.as_tensor(extra_mean, dtype=f32))
        self.register_buffer("extra_scale", torch.as_tensor(extra_scale, dtype=f32))
        if config.kind == "mlp":
            self.body = mlp_layers(d * self.window + self.extra_dim, config.hidden, out_dim,
                             config.dropout)
            self.lstm = None
        elif config.kind == "lstm":
            self.lstm = nn.LSTM(d, config.lstm_hidden, num_layers=config.lstm_layers,
                                batch_first=True,
                                dropout=config.dropout if config.lstm_layers > 1 else 0.0)
            self.body = mlp_layers(config.lstm_hidden + self.extra_dim, config.hidden, out_dim,
                             config.dropout)
        else:
            raise ValueError(f"unknown network kind {config.kind!r} (mlp or lstm)")

    def forward(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, w, 6) raw window [+ (B, e) raw extra] → (B, out_dim)."""
        return _window_forward(self, window, extra)


class EnsembleNet(nn.Module):
    """The mean output of several `WindowNet` members (same inputs, different seeds).

    Averaging (x̃, ỹ, cos θ, sin θ) outputs gives the mean position and the circular mean of θ.
    In eval mode, batches of at most ``fused_max_batch`` rows go through `FusedWindowEnsemble`
    (the same numbers from one wide network): at batch 1 the per-op overhead of E separate
    members, not their arithmetic, is the cost. Larger batches loop over the members, which
    does E times less arithmetic than the block-diagonal fused form.
    """

    fused_max_batch = 16

    def __init__(self, members: Sequence[WindowNet]):
        super().__init__()
        self.members = nn.ModuleList(members)
        self.out_dim = members[0].out_dim
        self._fused: list = []          # a plain list, so the fused copy is not in state_dict

    def train(self, mode: bool = True) -> EnsembleNet:
        """Switch mode; any fused copy is dropped (the weights may change)."""
        self._fused.clear()
        return super().train(mode)

    def load_state_dict(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN201, D102
        self._fused.clear()
        return super().load_state_dict(*args, **kwargs)

    def forward(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, w, 6) [+ (B, e)] → (B, out_dim), the members' mean."""
        fused = self._fused_for(window.shape[0])
        if fused is not None:
            return fused(window, extra)
        return torch.stack([m(window, extra) for m in self.members]).mean(0)

    def _fused_for(self, batch: int) -> FusedWindowEnsemble | None:
        """The fused network that evaluates a batch of ``batch`` rows, or ``None`` (members)."""
        if self.training or len(self.members) < 2 or batch > self.fused_max_batch:
            return None
        if not self._fused:
            self._fused.append(FusedWindowEnsemble.try_build(list(self.members)))
        return self._fused[0]


class FusedWindowEnsemble(nn.Module):
    """E `WindowNet` members evaluated as one network with block-diagonal weights.

    The LSTM members become one LSTM with E·H state (each gate's rows stacked member by member,
    recurrent weights block-diagonal); every head layer becomes block-diagonal (the shared extra
    input, e.g. the glance, feeds all blocks); the member average is folded into the last
    layer. Exactly the members' mean up to float rounding; built only for eval.
    """

    def __init__(self, members: Sequence[WindowNet]):
        super().__init__()
        first = members[0]
        e = len(members)
        for key in ("columns", "in_mean", "in_scale", "extra_mean", "extra_scale"):
            self.register_buffer(key, getattr(first, key).clone())
        self.extra_dim = first.extra_dim
        self.lstm = None
        if first.lstm is not None:
            h = first.lstm.hidden_size
            d = first.lstm.input_size
            lstm = nn.LSTM(d, e * h, num_layers=1, batch_first=True)
            with torch.no_grad():
                for name in ("weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"):
                    getattr(lstm, name).zero_()
                for i, m in enumerate(members):
                    for g in range(4):
                        rows = slice(g * e * h + i * h, g * e * h + (i + 1) * h)
                        src = slice(g * h, (g + 1) * h)
                        lstm.weight_ih_l0[rows] = m.lstm.weight_ih_l0[src]
                        lstm.weight_hh_l0[rows, i * h:(i + 1) * h] = m.lstm.weight_hh_l0[src]
                        lstm.bias_ih_l0[rows] = m.lstm.bias_ih_l0[src]
                        lstm.bias_hh_l0[rows] = m.lstm.bias_hh_l0[src]
            self.lstm = lstm
            per, shared = h, self.extra_dim
        else:
            per, shared = 0, first.body[0].in_features
        bodies = [[layer for layer in m.body if not isinstance(layer, nn.Dropout)]
                  for m in members]
        layers: list[nn.Module] = []
        for j, group in enumerate(zip(*bodies, strict=True)):
            if isinstance(group[0], nn.ReLU):
                layers.append(nn.ReLU())
                continue
            out = group[0].out_features
            in_per = per if j == 0 else group[0].in_features
            in_shared = shared if j == 0 else 0
            w = torch.zeros(e * out, e * in_per + in_shared)
            b = torch.cat([g.bias.detach() for g in group])
            for i, g in enumerate(group):
                wi = g.weight.detach()
                w[i * out:(i + 1) * out, i * in_per:(i + 1) * in_per] = wi[:, :in_per]
                w[i * out:(i + 1) * out, e * in_per:] = wi[:, in_per:]
            layers.append([w, b])
        # fold the member average into the last linear layer
        w, b = layers[-1]
        out = w.shape[0] // e
        avg = torch.cat([torch.eye(out) / e] * e, dim=1)
        layers[-1] = [avg @ w, avg @ b]
        mods = []
        for layer in layers:
            if isinstance(layer, list):
                lin = nn.Linear(layer[0].shape[1], layer[0].shape[0])
                with torch.no_grad():
                    lin.weight.copy_(layer[0])
                    lin.bias.copy_(layer[1])
                mods.append(lin)
            else:
                mods.append(layer)
        self.body = nn.Sequential(*mods)
        self.eval()

    @classmethod
    def try_build(cls, members: Sequence[WindowNet]) -> FusedWindowEnsemble | None:
        """The fused network, or ``None`` when the members do not share inputs/structure."""
        first = members[0]
        try:
            for m in members[1:]:
                for key in ("columns", "in_mean", "in_scale", "extra_mean", "extra_scale"):
                    if not torch.equal(getattr(m, key), getattr(first, key)):
                        return None
            if first.lstm is not None and first.lstm.num_layers != 1:
                return None
            if any(not isinstance(layer, nn.Linear | nn.ReLU | nn.Dropout)
                   for m in members for layer in m.body):
                return None
            return cls(members)
        except (AttributeError, TypeError, ValueError, RuntimeError):
            return None

    def forward(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, w, 6) raw window [+ (B, e) raw extra] → (B, out_dim), the members' mean."""
        return _window_forward(self, window, extra)



# names that moved to the sibling modules, still importable from here
__getattr__, _ = lazy_exports(__name__, {
    "hapticpose.estimation.observation.net_eval": ("BF16_CHUNK", "numpy_buffers", "run_batched",
                                                   "to_tensor"),
    "hapticpose.estimation.learned.fitting": ("FitConfig", "fit_network", "seed_torch"),
})
