"""Torch networks shared by the learned models (MLP over a flattened window, LSTM over a window).

Every network takes RAW windows ``(B, w, 6)`` of ``[q1, q2, L1, L2, F1, F2]``: the column
selection and the input standardisation live in buffers of the network, so the torch path used by
MPC rollouts and the numpy path used by the estimators are the same computation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn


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


def _mlp(in_dim: int, hidden: Sequence[int], out_dim: int, dropout: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), nn.ReLU()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        in_dim = h
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


def _window_forward(net: nn.Module, window: torch.Tensor, extra: torch.Tensor | None
                    ) -> torch.Tensor:
    """The forward pass shared by `WindowNet` and its fused ensemble (same buffers and parts).

    Standardise the selected columns, encode the window (flattened for an MLP, the last LSTM
    output otherwise), append the standardised extra input, apply the head.
    """
    x = (window.index_select(-1, net.columns) - net.in_mean) / net.in_scale
    if net.lstm is None:
        h = x.reshape(x.shape[0], -1)
    else:
        out, _ = net.lstm(x)
        h = out[:, -1]
    if net.extra_dim:
        if extra is None:
            raise ValueError("this network needs its extra input (e.g. the glance)")
        h = torch.cat([h, (extra - net.extra_mean) / net.extra_scale], dim=-1)
    return net.body(h)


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
            self.body = _mlp(d * self.window + self.extra_dim, config.hidden, out_dim,
                             config.dropout)
            self.lstm = None
        elif config.kind == "lstm":
            self.lstm = nn.LSTM(d, config.lstm_hidden, num_layers=config.lstm_layers,
                                batch_first=True,
                                dropout=config.dropout if config.lstm_layers > 1 else 0.0)
            self.body = _mlp(config.lstm_hidden + self.extra_dim, config.hidden, out_dim,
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

    def bf16_kernel(self) -> BF16WindowKernel | None:
        """The members as a `BF16WindowKernel` (large-batch bf16 path), built once per eval."""
        if self.training:
            return None
        for k in self._fused:
            if isinstance(k, BF16WindowKernel):
                return k
        kernel = BF16WindowKernel.try_build(self)
        if kernel is not None:
            self._fused.append(kernel)
        return kernel

    def forward(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, w, 6) [+ (B, e)] → (B, out_dim), the members' mean."""
        if (not self.training and len(self.members) > 1
                and window.shape[0] <= self.fused_max_batch):
            fused = [k for k in self._fused if not isinstance(k, BF16WindowKernel)]
            if not fused:
                fused = [FusedWindowEnsemble.try_build(list(self.members))]
                self._fused.append(fused[0])
            if fused[0] is not None:
                return fused[0](window, extra)
        return torch.stack([m(window, extra) for m in self.members]).mean(0)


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


class BF16WindowKernel:
    """E `WindowNet` members as one wide bfloat16 network for large batches (throughput path).

    The same structure as `FusedWindowEnsemble` — the members' LSTMs side by side with
    block-diagonal recurrent weights, block-diagonal head layers, the member average folded into
    the last layer — but written out step by step on `DenseLayer` (bf16 matmuls on AMX, ReLU
    fused, activations kept in bf16) instead of an ``nn.LSTM``: oneDNN's LSTM ran at ~90k
    windows/s for the 3 members of the default Γ, this at ~140k on 2 cores. The gates are laid
    out gate-major ``[i | f | o | g]`` over all members, so one sigmoid covers three gates of every
    member. Inputs are standardised in float32 before the cast; the output is float32. bf16
    rounding moves Γ by ~0.03 mm RMS (`tests/models` bounds it); the float32 `EnsembleNet` stays
    the default for estimation. Rows are processed in chunks of ``chunk`` (the gate activations
    of a chunk stay in cache).

    Args:
        members: `WindowNet` members with identical inputs (1-layer LSTM or MLP, Linear/ReLU/
            Dropout heads).
        chunk: rows per pass.
        dtype: working dtype; ``torch.float32`` gives the members' float32 numbers (tests, and
            batch-1 use, where it is ~0.18 ms against 0.31 for the fused ``nn.LSTM``).
    """

    def __init__(self, members: Sequence[WindowNet], chunk: int = 2048,
                 dtype: torch.dtype = torch.bfloat16):
        from hapticpose.estimation.dense import DenseLayer, block_diagonal

        bf = self.dtype = dtype
        first = members[0]
        e = len(members)
        self.chunk = int(chunk)
        self.window = first.window
        self.out_dim = first.out_dim
        self.extra_dim = first.extra_dim
        for key in ("columns", "in_mean", "in_scale", "extra_mean", "extra_scale"):
            setattr(self, key, getattr(first, key).detach().clone())
        self.lstm_hidden = 0
        per = 0
        if first.lstm is not None:
            h = first.lstm.hidden_size
            self.lstm_hidden = h
            gates = (0, 1, 3, 2)                  # torch's i, f, g, o → i, f, o, g

            def gate_major(mats: list[torch.Tensor]) -> list[torch.Tensor]:
                return [m[k * h:(k + 1) * h] for k in gates for m in mats]

            w_ih = torch.cat([w.T for w in gate_major(
                [m.lstm.weight_ih_l0.detach().float() for m in members])], 1)
            bias = torch.cat(gate_major([(m.lstm.bias_ih_l0 + m.lstm.bias_hh_l0).detach().float()
                                         for m in members]))
            w_hh = torch.zeros((e * h, 4 * e * h))
            for g_index, k in enumerate(gates):
                for i, m in enumerate(members):
                    col = g_index * e * h + i * h
                    w_hh[i * h:(i + 1) * h, col:col + h] = \
                        m.lstm.weight_hh_l0.detach().float()[k * h:(k + 1) * h].T
            self.input_gates = DenseLayer(w_ih, bias, False, bf)
            # [x_t | h] @ [W_ih; W_hh]: concatenating the (B, d + E·H) input is cheaper than
            # adding two (B, 4·E·H) gate products.
            self.gates = DenseLayer(torch.cat([w_ih, w_hh], 0), bias, False, bf)
            self.hidden_dim = e * h
            per = h
        lins = [[layer for layer in m.body if isinstance(layer, nn.Linear)] for m in members]
        self.head: list = []
        for j in range(len(lins[0])):
            group = [g[j] for g in lins]
            ws = [lin.weight.detach().float().T for lin in group]           # (in, out) each
            bs = [lin.bias.detach().float() for lin in group]
            if j == 0 and per:                    # [h of every member | shared extra]
                w = torch.cat([block_diagonal([x[:per] for x in ws]),
                               torch.cat([x[per:] for x in ws], 1)], 0)
            elif j == 0:                          # flattened window (+ extra), shared by all
                w = torch.cat(ws, 1)
            else:
                w = block_diagonal(ws)
            b = torch.cat(bs)
            if j == len(lins[0]) - 1:             # fold the member average
                out = group[0].out_features
                avg = torch.cat([torch.eye(out) / e] * e, 0)               # (E·out, out)
                w, b = w @ avg, b @ avg
                self.head.append(DenseLayer(w, b, False, bf))
            else:
                self.head.append(DenseLayer(w, b, True, bf))

    @classmethod
    def try_build(cls, net: nn.Module) -> BF16WindowKernel | None:
        """The kernel of an `EnsembleNet` / `WindowNet` in eval mode, or ``None`` if unsupported."""
        members = list(getattr(net, "members", [net]))
        if not members or any(not isinstance(m, WindowNet) or m.training for m in members):
            return None
        if FusedWindowEnsemble.try_build(members) is None:     # same structural conditions
            return None
        try:
            return cls(members)
        except (TypeError, ValueError, RuntimeError):
            return None

    def __call__(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, w, 6) raw windows [+ (B, e) raw extra] → (B, out_dim) float32, the members' mean."""
        if window.ndim != 3 or window.shape[1:] != (self.window, 6):
            raise ValueError(f"window must have shape (B, {self.window}, 6), got "
                             f"{tuple(window.shape)}")
        if self.extra_dim and (extra is None or tuple(extra.shape) != (window.shape[0],
                                                                        self.extra_dim)):
            raise ValueError(f"this network needs its extra input (B, {self.extra_dim})")
        with torch.no_grad():
            outs = [self._forward(window[i:i + self.chunk],
                                  None if extra is None else extra[i:i + self.chunk])
                    for i in range(0, window.shape[0], self.chunk)]
        if not outs:
            return torch.zeros((0, self.out_dim))
        return outs[0] if len(outs) == 1 else torch.cat(outs)

    def _forward(self, window: torch.Tensor, extra: torch.Tensor | None) -> torch.Tensor:
        bf = self.dtype
        z = (window.float().index_select(-1, self.columns) - self.in_mean) / self.in_scale
        if self.lstm_hidden:
            z = z.to(bf)
            eh = self.hidden_dim
            h = c = None
            for t in range(z.shape[1]):
                gates = (self.input_gates(z[:, t].contiguous()) if h is None
                         else self.gates(torch.cat([z[:, t], h], dim=-1)))
                sig = torch.sigmoid(gates[:, :3 * eh])
                cand = torch.tanh(gates[:, 3 * eh:])
                i, f, o = sig[:, :eh], sig[:, eh:2 * eh], sig[:, 2 * eh:]
                c = i * cand if c is None else f * c + i * cand
                h = o * torch.tanh(c)
            x = h
        else:
            x = z.reshape(z.shape[0], -1).to(bf)
        if self.extra_dim:
            ex = ((extra.float() - self.extra_mean) / self.extra_scale).to(bf)
            x = torch.cat([x, ex], dim=-1)
        for layer in self.head:
            x = layer(x)
        return x.float()


@dataclass
class FitConfig:
    """Optimisation settings shared by the torch models.

    Attributes:
        epochs: maximum epochs.
        batch_size: rows per step.
        lr: Adam learning rate.
        weight_decay: L2 penalty (AdamW style).
        patience: epochs without validation improvement before stopping.
        max_train_rows: subsample the training rows per epoch to at most this many (speed).
    """

    epochs: int = 40
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-5
    patience: int = 6
    max_train_rows: int = 0
    extra: dict = field(default_factory=dict)


def fit_network(net: nn.Module, loss_fn: Callable[[nn.Module, tuple], torch.Tensor],
                train: tuple[torch.Tensor, ...], val: tuple[torch.Tensor, ...] | None,
                cfg: FitConfig, seed: int, label: str = "training",
                progress: bool = True) -> dict:
    """Minibatch Adam with early stopping on the validation loss; restores the best weights.

    Args:
        net: the network (trained in place).
        loss_fn: ``loss_fn(net, batch_tensors) -> scalar``; batches are row slices of ``train``.
        train: tensors sharing their first dimension.
        val: validation tensors (same layout) or ``None`` (then the training loss decides).
        cfg: optimisation settings.
        seed: seeds the initial shuffle order (the caller seeds the weights).
        label: progress-bar label.
        progress: show a rich progress bar on stderr.

    Returns:
        ``{"epochs": n, "best_epoch": i, "train_loss": [...], "val_loss": [...]}``.
    """
    gen = torch.Generator().manual_seed(int(seed))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1))
    n = train[0].shape[0]
    best, best_state, best_epoch, stale = float("inf"), None, -1, 0
    hist = {"train_loss": [], "val_loss": []}
    prog = _progress(progress)
    task = prog.add_task(label, total=cfg.epochs) if prog else None
    try:
        for epoch in range(cfg.epochs):
            net.train()
            perm = torch.randperm(n, generator=gen)
            if cfg.max_train_rows and n > cfg.max_train_rows:
                perm = perm[:cfg.max_train_rows]
            total, count = 0.0, 0
            for i in range(0, perm.shape[0], cfg.batch_size):
                idx = perm[i:i + cfg.batch_size]
                loss = loss_fn(net, tuple(t[idx] for t in train))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * idx.shape[0]
                count += idx.shape[0]
            sched.step()
            hist["train_loss"].append(total / max(count, 1))
            net.eval()
            with torch.no_grad():
                score = (_batched_loss(net, loss_fn, val, 8192) if val is not None
                         else hist["train_loss"][-1])
            hist["val_loss"].append(score)
            if score < best - 1e-6:
                best, best_epoch, stale = score, epoch, 0
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            else:
                stale += 1
            if prog:
                prog.update(task, advance=1, description=f"{label} val {score:.4f}")
            if stale >= cfg.patience:
                break
    finally:
        if prog:
            prog.stop()
    if best_state is not None:
        net.load_state_dict(best_state)
    net.eval()
    hist.update(epochs=len(hist["train_loss"]), best_epoch=best_epoch)
    return hist


def _batched_loss(net: nn.Module, loss_fn: Callable, tensors: tuple, chunk: int) -> float:
    n = tensors[0].shape[0]
    total = 0.0
    for i in range(0, n, chunk):
        part = tuple(t[i:i + chunk] for t in tensors)
        total += float(loss_fn(net, part)) * part[0].shape[0]
    return total / max(n, 1)


def _progress(enabled: bool):  # noqa: ANN202
    if not enabled:
        return None
    from rich.console import Console
    from rich.progress import Progress

    prog = Progress(console=Console(stderr=True), transient=True)
    prog.start()
    return prog


def seed_torch(seed: int) -> None:
    """Seed torch's global generator (weight initialisation, dropout)."""
    torch.manual_seed(int(seed))


def to_tensor(x: np.ndarray | None) -> torch.Tensor | None:
    """float32 tensor of an array (``None`` stays ``None``)."""
    return None if x is None else torch.tensor(np.asarray(x), dtype=torch.float32)


def run_batched(net: nn.Module, window: np.ndarray, extra: np.ndarray | None = None,
                chunk: int = 16384, precision: str = "float32") -> np.ndarray:
    """Evaluate ``net`` without gradients over (N, w, 6) windows in chunks → (N, out) float64.

    ``precision="bfloat16"`` runs an `EnsembleNet`'s `BF16WindowKernel` (throughput path, ~0.05
    mm RMS from the float32 numbers for the default LSTM Γ); float32 otherwise or when the net
    has no such kernel.
    """
    if precision not in ("float32", "bfloat16"):
        raise ValueError(f"precision must be float32 or bfloat16, got {precision!r}")
    kernel = net.bf16_kernel() if precision == "bfloat16" and hasattr(net, "bf16_kernel") \
        else None
    fn = kernel if kernel is not None else net
    out = []
    with torch.no_grad():
        for i in range(0, window.shape[0], chunk):
            e = None if extra is None else to_tensor(extra[i:i + chunk])
            out.append(fn(to_tensor(window[i:i + chunk]), e).double().numpy())
    if not out:
        return np.zeros((0, net.out_dim))
    return np.concatenate(out, axis=0)
