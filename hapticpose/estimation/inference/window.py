"""The gradient-free forms of a `WindowEnsemble`, derived from its batched weights once.

* batch ≤ `FUSED_MAX_BATCH`: the members as one network — one LSTM of E·H state with
  block-diagonal recurrent weights (the training module's own assembly) and block-diagonal head
  layers with the member average folded into the last one: at batch 1 the per-op overhead of E
  members, not their arithmetic, is the cost;
* larger batches: the members one after another (E times less arithmetic than the fused form),
  each as a plain ``torch.lstm`` / ``F.linear`` chain on contiguous per-member weights;
* `numpy` up to `FUSED_MAX_BATCH` rows: the members in numpy float32 (`small`: a filter step
  runs Γ and the critic at batch 1, where torch's per-op dispatch is the cost);
* `run`: chunks over large (N, w, 6) arrays, float32 or bfloat16 autocast.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from hapticpose.estimation.inference.cpu import lstm as cpu_lstm
from hapticpose.estimation.inference.small import SmallHead, SmallLSTM

#: Largest batch evaluated by the fused (block-diagonal) form and the numpy `small` forms.
FUSED_MAX_BATCH = 16
#: Rows per bf16 chunk in `WindowInference.run` (chunks that fit the cache run faster).
BF16_CHUNK = 2048

#: Zero LSTM states by (shape, dtype, device, inference mode), for gradient-free calls.
_ZERO_STATES: dict[tuple, torch.Tensor] = {}


def lstm_last(x: torch.Tensor, weights: list[torch.Tensor], layers: int, hidden: int
              ) -> torch.Tensor:
    """Last output (B, hidden) of a batch-first LSTM with flat ``weights`` from a zero state."""
    shape = (layers, x.shape[0], hidden)
    key = (shape, x.dtype, x.device, torch.is_inference_mode_enabled())
    h0 = _ZERO_STATES.get(key)
    if h0 is None:
        h0 = _ZERO_STATES.setdefault(key, x.new_zeros(shape))
    return cpu_lstm(x, (h0, h0), weights, layers)[0].select(1, -1)


def run_head(layers: list[tuple[torch.Tensor, torch.Tensor]], h: torch.Tensor) -> torch.Tensor:
    """Linear (``(out, in)`` weight, bias) → ReLU … → Linear."""
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        h = F.linear(h, w, b)
        if i < last:
            h = torch.relu(h)
    return h


def member_forms(net) -> tuple[list, list]:  # noqa: ANN001
    """Each member's LSTM flat weights (or ``None``) and head layers ``[(weight (out, in), b)]``.

    Contiguous copies of the batched parameters' member slices: the same values, laid out as
    `torch.lstm` and ``F.linear`` read them fastest.
    """
    lstm = getattr(net, "lstm", None)
    with torch.no_grad():
        lstms = [None if lstm is None else [w.contiguous() for w in lstm.member_weights(i)]
                 for i in range(net.members)]
        heads = [[(layer.weight[i].T.contiguous(), layer.bias[i, 0].clone())
                  for layer in net.head.layers] for i in range(net.members)]
    return lstms, heads


def _fused_head(net, hidden_per: int) -> list[tuple[torch.Tensor, torch.Tensor]]:  # noqa: ANN001
    """The head of all members as block-diagonal layers, the member mean in the last one.

    The first layer reads ``[E member encodings of hidden_per, shared input]``; a window MLP
    has no member encodings (``hidden_per`` 0): all of its first layer's input is shared.
    """
    e = net.members
    out_layers: list[list[torch.Tensor]] = []
    for j, layer in enumerate(net.head.layers):
        weights = layer.weight.detach().transpose(1, 2)          # (E, out, in)
        out = layer.out_dim
        in_per = hidden_per if j == 0 else layer.in_dim
        w = torch.zeros(e * out, e * in_per + (layer.in_dim - in_per))
        for i in range(e):
            w[i * out:(i + 1) * out, i * in_per:(i + 1) * in_per] = weights[i][:, :in_per]
            w[i * out:(i + 1) * out, e * in_per:] = weights[i][:, in_per:]
        out_layers.append([w, layer.bias.detach().reshape(-1).clone()])
    w, b = out_layers[-1]
    out = w.shape[0] // e
    avg = torch.cat([torch.eye(out) / e] * e, dim=1)
    out_layers[-1] = [avg @ w, avg @ b]
    return [(w.contiguous(), b.contiguous()) for w, b in out_layers]


class WindowInference:
    """A `WindowEnsemble`'s mean output without gradients: (B, w, 6) [+ (B, e)] → (B, out).

    Args:
        net: the trained `WindowEnsemble` (its weights are copied; re-derive after changing it,
            which `hapticpose.estimation.inference.to_inference` does).
    """

    def __init__(self, net):  # noqa: ANN001
        self.members = int(net.members)
        self.window, self.out_dim, self.extra_dim = int(net.window), int(net.out_dim), \
            int(net.extra_dim)
        with torch.no_grad():
            self.columns = net.input.columns.clone()
            self.in_mean, self.in_scale = net.input.mean.clone(), net.input.scale.clone()
            self.extra_mean, self.extra_scale = net.extra.mean.clone(), net.extra.scale.clone()
            self.np_columns = self.columns.numpy()
            self.np_in = (self.in_mean.numpy(), self.in_scale.numpy())
            self.np_extra = (self.extra_mean.numpy(), self.extra_scale.numpy())
            lstm = net.lstm
            self.layers = 0 if lstm is None else lstm.layers
            self.hidden = 0 if lstm is None else lstm.hidden
            self.member_lstm, self.member_head = member_forms(net)
            if self.members == 1:
                self.fused_lstm, self.fused_head = self.member_lstm[0], self.member_head[0]
            else:
                self.fused_lstm = None if lstm is None else \
                    [w.detach().contiguous() for w in lstm.fused_weights()]
                self.fused_head = _fused_head(net, self.hidden)
            self.small_lstm = None if lstm is None else SmallLSTM(lstm)
            self.small_head = SmallHead(net.head.layers)

    # --- torch ------------------------------------------------------------------------------
    def _encode(self, x: torch.Tensor, weights: list[torch.Tensor] | None, hidden: int
                ) -> torch.Tensor:
        if weights is None:
            return x.reshape(x.shape[0], -1)
        return lstm_last(x, weights, self.layers, hidden)

    def _one(self, x: torch.Tensor, e: torch.Tensor | None, weights: list | None,
             head: list, hidden: int) -> torch.Tensor:
        h = self._encode(x, weights, hidden)
        if e is not None:
            h = torch.cat([h, e], dim=-1)
        return run_head(head, h)

    def standardized(self, x: torch.Tensor, e: torch.Tensor | None) -> torch.Tensor:
        """The mean output of standardised inputs (B, w, d) [+ (B, e)] → (B, out)."""
        if self.members == 1 or x.shape[0] <= FUSED_MAX_BATCH:
            return self._one(x, e, self.fused_lstm, self.fused_head, self.hidden * self.members)
        return torch.stack([self._one(x, e, w, h, self.hidden) for w, h in
                            zip(self.member_lstm, self.member_head, strict=True)]).mean(0)

    def __call__(self, window: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, w, 6) raw window [+ (B, e) raw extra] → (B, out), the members' mean, no grad."""
        with torch.no_grad():
            x = (window.index_select(-1, self.columns) - self.in_mean) / self.in_scale
            return self.standardized(x, self._extra(extra))

    def _extra(self, extra: torch.Tensor | None) -> torch.Tensor | None:
        if not self.extra_dim:
            return None
        if extra is None:
            raise ValueError("this network needs its extra input (e.g. the glance)")
        return (extra - self.extra_mean) / self.extra_scale

    # --- numpy ------------------------------------------------------------------------------
    def numpy(self, window: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
        """(B, w, 6) float arrays [+ (B, e)] → (B, out) float64, the members' mean.

        Up to `FUSED_MAX_BATCH` rows in numpy float32 (`small`), beyond that through torch.
        """
        if window.shape[0] <= FUSED_MAX_BATCH:
            return self._small_members(*self._np_inputs(window, extra)).mean(axis=0) \
                .astype(np.float64)
        if self.members > 1:
            from hapticpose.estimation.learned.fitting import to_tensor

            return self(to_tensor(window), to_tensor(extra)).double().numpy()
        x, e = self._np_standardized(window, extra)
        with torch.no_grad():
            # numpy's float32 → float64 cast: exact, one torch dispatch fewer than .double()
            return self.standardized(x, e).numpy().astype(np.float64)

    def _np_inputs(self, window: np.ndarray, extra: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray | None]:
        """Raw (B, w, 6) windows [+ (B, e)] standardised in numpy float32 (torch's operations)."""
        mean, scale = self.np_in
        x = (np.asarray(window)[..., self.np_columns].astype(np.float32) - mean) / scale
        if not self.extra_dim:
            return x, None
        if extra is None:
            raise ValueError("this network needs its extra input (e.g. the glance)")
        return x, (np.asarray(extra).astype(np.float32) - self.np_extra[0]) / self.np_extra[1]

    def _np_standardized(self, window: np.ndarray, extra: np.ndarray | None
                         ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """`_np_inputs` as tensors."""
        x, e = self._np_inputs(window, extra)
        return torch.from_numpy(x), None if e is None else torch.from_numpy(e)

    def _small_members(self, x: np.ndarray, e: np.ndarray | None) -> np.ndarray:
        """Standardised (B, w, d) [+ (B, e)] float32 → (E, B, out) float32, in numpy."""
        if self.small_lstm is None:
            h = x.reshape(x.shape[0], -1)
            if e is not None:
                h = np.concatenate([h, e], axis=-1)
        else:
            h = self.small_lstm(x)
            if e is not None:
                h = np.concatenate([h, np.broadcast_to(e, (self.members, *e.shape))], axis=-1)
        return self.small_head(h)

    def member_outputs(self, window: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
        """(B, w, 6) float arrays [+ (B, e)] → (E, B, out) float64: every member's output.

        Up to `FUSED_MAX_BATCH` rows in numpy float32 (`small`), as the mean's path, beyond
        that the members one after another through torch.
        """
        if window.shape[0] <= FUSED_MAX_BATCH:
            return self._small_members(*self._np_inputs(window, extra)).astype(np.float64)
        x, e = self._np_standardized(window, extra)
        with torch.no_grad():
            return torch.stack([self._one(x, e, w, h, self.hidden) for w, h in
                                zip(self.member_lstm, self.member_head, strict=True)]
                               ).numpy().astype(np.float64)

    def run(self, window: np.ndarray, extra: np.ndarray | None = None, chunk: int = 16384,
            precision: str = "float32") -> np.ndarray:
        """Evaluate (N, w, 6) windows in chunks → (N, out) float64.

        ``precision="bfloat16"`` is the throughput path: bf16 autocast in chunks of `BF16_CHUNK`
        rows, at a small distance from the float32 poses (``benchmarks/models.py`` prints both).
        """
        if precision not in ("float32", "bfloat16"):
            raise ValueError(f"precision must be float32 or bfloat16, got {precision!r}")
        from hapticpose.estimation.learned.fitting import to_tensor

        bf16 = precision == "bfloat16"
        if not bf16 and 0 < window.shape[0] <= chunk:  # one chunk, e.g. a filter's batch 1
            return self.numpy(np.asarray(window), extra)
        if bf16:
            chunk = min(chunk, BF16_CHUNK)
        out = []
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            for i in range(0, window.shape[0], chunk):
                e = None if extra is None else to_tensor(extra[i:i + chunk])
                out.append(self(to_tensor(window[i:i + chunk]), e).double().numpy())
        if not out:
            return np.zeros((0, self.out_dim))
        return np.concatenate(out, axis=0)
