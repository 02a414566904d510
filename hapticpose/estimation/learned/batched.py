"""Natively batched ensemble layers: E members in one module, weights (E, in, out).

An ensemble is trained as one module whose every parameter has the member axis first (the
model-based-RL ensemble layout): one batched matmul instead of E small ones, one optimiser, each
member its own initialisation from a passed `torch.Generator`. Inputs are either shared by all
members, (B, in), or per member, (E, B, in); outputs are always (E, B, out).

* `AffineInput` — the standardisation ``(x[..., columns] − mean) / scale`` as a layer with
  buffers (shared by the members: they are fitted on the same rows);
* `BatchedLinear` / `BatchedMLP` — Linear → ReLU (→ Dropout) … → Linear per member;
* `BatchedLSTM` — E LSTMs over one shared (B, T, d) input, run as a single LSTM of E·H state
  whose recurrent (and deeper input) weights are block-diagonal, assembled from the (E, 4H, ·)
  parameters on every call, so gradients reach only each member's own blocks;
* `init_members` — each member's initialisation from its own seed, exactly torch's default
  initialisation of the `nn.Linear` / `nn.LSTM` it replaces.

The inference forms (`hapticpose.estimation.inference`) are derived from these modules.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hapticpose.estimation.inference.cpu import lstm as cpu_lstm


def _uniform(shape: tuple[int, ...], bound: float, generator: torch.Generator | None
             ) -> torch.Tensor:
    """U(−bound, bound) of ``shape`` (torch's default Linear / LSTM initialisation)."""
    return (torch.rand(shape, generator=generator) * 2.0 - 1.0) * bound


class AffineInput(nn.Module):
    """``(x[..., columns] − mean) / scale``: column selection and standardisation as a layer.

    Args:
        mean, scale: (d,) statistics of the selected columns (float32 buffers).
        columns: indices into the last axis of the raw input, or ``None`` (all, in order).
    """

    def __init__(self, mean: np.ndarray, scale: np.ndarray, columns: Sequence[int] | None = None):
        super().__init__()
        f32 = torch.float32
        self.register_buffer("mean", torch.as_tensor(np.asarray(mean), dtype=f32))
        self.register_buffer("scale", torch.as_tensor(np.asarray(scale), dtype=f32))
        self.selects = columns is not None
        if self.selects:
            self.register_buffer("columns", torch.as_tensor(list(columns), dtype=torch.long))

    @property
    def dim(self) -> int:
        """Width of the standardised output."""
        return int(self.mean.shape[0])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., raw) → (..., d)."""
        if self.selects:
            x = x.index_select(-1, self.columns)
        return (x - self.mean) / self.scale


class BatchedLinear(nn.Module):
    """E linear maps: weight (E, in, out), bias (E, 1, out).

    Args:
        members: E.
        in_dim, out_dim: widths.
        generator: seeds the members' initialisation (torch's default U(±1/√in) per member).
    """

    def __init__(self, members: int, in_dim: int, out_dim: int,
                 generator: torch.Generator | None = None):
        super().__init__()
        self.members, self.in_dim, self.out_dim = int(members), int(in_dim), int(out_dim)
        bound = 1.0 / np.sqrt(self.in_dim) if self.in_dim else 0.0
        self.weight = nn.Parameter(_uniform((self.members, self.in_dim, self.out_dim), bound,
                                            generator))
        self.bias = nn.Parameter(_uniform((self.members, 1, self.out_dim), bound, generator))

    def init_member(self, member: int, generator: torch.Generator) -> None:
        """Member ``member``'s weights as `nn.Linear` draws them (kaiming-uniform, then bias)."""
        weight = torch.empty(self.out_dim, self.in_dim)
        nn.init.kaiming_uniform_(weight, a=math.sqrt(5), generator=generator)
        bound = 1 / math.sqrt(self.in_dim) if self.in_dim > 0 else 0
        with torch.no_grad():
            self.weight[member].copy_(weight.T)
            self.bias[member].uniform_(-bound, bound, generator=generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in) shared or (E, B, in) per member → (E, B, out)."""
        if x.ndim == 2:
            return torch.matmul(x, self.weight) + self.bias
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedMLP(nn.Module):
    """Linear → ReLU (→ Dropout) per hidden width, then a Linear output layer, per member.

    Args:
        members: E.
        in_dim: input width.
        hidden: hidden widths.
        out_dim: output width.
        dropout: dropout probability after every hidden ReLU (training only).
        generator: seeds the initialisation.
    """

    def __init__(self, members: int, in_dim: int, hidden: Sequence[int], out_dim: int,
                 dropout: float = 0.0, generator: torch.Generator | None = None):
        super().__init__()
        widths = [int(in_dim), *(int(h) for h in hidden), int(out_dim)]
        self.layers = nn.ModuleList(BatchedLinear(members, a, b, generator)
                                    for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.dropout = float(dropout)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """(B, in) shared or (E, B, in) → (E, B, out)."""
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < last:
                h = torch.relu(h)
                if self.dropout > 0 and self.training:
                    h = F.dropout(h, self.dropout, True)
        return h


def block_rows(weight: torch.Tensor, hidden: int) -> torch.Tensor:
    """(E, 4H, n) member gate rows → (4·E·H, n): gate-major, then member (one LSTM's layout)."""
    e, _, n = weight.shape
    return weight.reshape(e, 4, hidden, n).transpose(0, 1).reshape(4 * e * hidden, n)


def block_diagonal_rows(weight: torch.Tensor, hidden: int) -> torch.Tensor:
    """(E, 4H, n) per-member weights → (4·E·H, E·n), member e's block in columns e·n…(e+1)·n."""
    e, _, n = weight.shape
    eye = torch.eye(e, dtype=weight.dtype, device=weight.device)
    return torch.einsum("egij,ef->geifj", weight.reshape(e, 4, hidden, n), eye).reshape(
        4 * e * hidden, e * n)


class BatchedLSTM(nn.Module):
    """E LSTMs (torch gate order i, f, g, o) over a shared (B, T, d) input → (E, B, H).

    Parameters per layer l: ``weight_ih_l{l}`` (E, 4H, d or H), ``weight_hh_l{l}`` (E, 4H, H),
    ``bias_ih_l{l}``, ``bias_hh_l{l}`` (E, 4H); each member is exactly an `nn.LSTM`'s weights.

    Args:
        members: E.
        input_size: d.
        hidden: H per member.
        layers: stacked layers.
        dropout: between stacked layers (training only).
        generator: seeds the initialisation (torch's U(±1/√H)).
    """

    def __init__(self, members: int, input_size: int, hidden: int, layers: int = 1,
                 dropout: float = 0.0, generator: torch.Generator | None = None):
        super().__init__()
        self.members, self.input_size = int(members), int(input_size)
        self.hidden, self.layers, self.dropout = int(hidden), int(layers), float(dropout)
        bound = 1.0 / np.sqrt(self.hidden)
        e, h4 = self.members, 4 * self.hidden
        for layer in range(self.layers):
            d = self.input_size if layer == 0 else self.hidden
            for name, shape in ((f"weight_ih_l{layer}", (e, h4, d)),
                                (f"weight_hh_l{layer}", (e, h4, self.hidden)),
                                (f"bias_ih_l{layer}", (e, h4)), (f"bias_hh_l{layer}", (e, h4))):
                setattr(self, name, nn.Parameter(_uniform(shape, bound, generator)))

    def init_member(self, member: int, generator: torch.Generator) -> None:
        """Member ``member``'s weights as `nn.LSTM` draws them (U(±1/√H), parameter order)."""
        bound = 1.0 / math.sqrt(self.hidden)
        with torch.no_grad():
            for w in self.member_weights(member):
                w.uniform_(-bound, bound, generator=generator)

    def member_weights(self, member: int) -> list[torch.Tensor]:
        """Member ``member``'s flat weight list, as `torch.lstm` takes it (views)."""
        out = []
        for layer in range(self.layers):
            out += [getattr(self, f"{k}_l{layer}")[member]
                    for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]
        return out

    def fused_weights(self) -> list[torch.Tensor]:
        """The flat weights of one LSTM with E·H state that runs every member at once."""
        out = []
        h = self.hidden
        for layer in range(self.layers):
            w_ih = getattr(self, f"weight_ih_l{layer}")
            out.append(block_rows(w_ih, h) if layer == 0 else block_diagonal_rows(w_ih, h))
            out.append(block_diagonal_rows(getattr(self, f"weight_hh_l{layer}"), h))
            for k in ("bias_ih", "bias_hh"):
                out.append(block_rows(getattr(self, f"{k}_l{layer}")[..., None], h)[:, 0])
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, d) → (E, B, H): every member's last output, from a zero state."""
        b, eh = x.shape[0], self.members * self.hidden
        h0 = x.new_zeros((self.layers, b, eh))
        out = cpu_lstm(x, (h0, h0), self.fused_weights(), self.layers, self.dropout,
                       self.training)[0]
        return out[:, -1].reshape(b, self.members, self.hidden).transpose(0, 1)


def init_members(module: nn.Module, seeds: Sequence[int]) -> None:
    """Initialise member e of every batched layer of ``module`` from its own seed ``seeds[e]``.

    Member e gets exactly the weights torch's default initialisation gives the `nn.Linear` /
    `nn.LSTM` layers it replaces, drawn in the module's layer order after
    ``torch.manual_seed(seeds[e])``. torch's global generator is left after the last member's
    draws (as after building the layers under that seed), so the dropout masks of training never
    reuse the random numbers of the initialisation.

    Raises:
        ValueError: not one seed per member.
    """
    layers = [m for m in module.modules() if isinstance(m, BatchedLinear | BatchedLSTM)]
    members = {m.members for m in layers}
    if members != {len(seeds)}:
        raise ValueError(f"{len(seeds)} seeds for an ensemble of {sorted(members)} members")
    gen = None
    for e, seed in enumerate(seeds):
        gen = torch.Generator().manual_seed(int(seed))
        for layer in layers:
            layer.init_member(e, gen)
    if gen is not None:
        torch.set_rng_state(gen.get_state())
