"""Numpy float32 forms of the batched members for the filters' small batches (batch 1 per step).

At a filter step's batch of one window, torch's per-op dispatch, not the arithmetic, is the cost
of Γ, the critic and the motion prior. These forms run the same members on numpy float32
arrays: each batched layer as one ``np.matmul`` over its (E, in, out) weights (a member's own
block, not the block-diagonal product with its zeros), and the LSTM's gates through one tanh per
step (σ(x) = (1 + tanh(x / 2)) / 2, the halving folded into the gate rows of the weights). They
agree with the training forward to float32 rounding (``tests/estimation/test_inference.py``).

Shapes: members E, batch B, time T; member outputs are (E, B, out).
"""

from __future__ import annotations

import numpy as np
import torch

#: torch's LSTM gate order is (i, f, g, o); here the three sigmoid gates come first: (i, f, o, g).
_GATE_ORDER = (0, 1, 3, 2)


def _numpy32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to(torch.float32).numpy())


class SmallLSTM:
    """A `BatchedLSTM`'s members from a zero state: (B, T, d) shared → (E, B, H) last outputs.

    Args:
        lstm: the trained `hapticpose.estimation.learned.batched.BatchedLSTM` (weights copied).
    """

    def __init__(self, lstm):  # noqa: ANN001
        self.members, self.hidden, self.layers = int(lstm.members), int(lstm.hidden), \
            int(lstm.layers)
        h = self.hidden
        order = np.concatenate([np.arange(g * h, (g + 1) * h) for g in _GATE_ORDER])
        halve = np.ones(4 * h, dtype=np.float32)
        halve[:3 * h] = 0.5  # the sigmoid gates' tanh(x / 2)
        self.weights = []
        with torch.no_grad():
            for layer in range(self.layers):
                w_ih, w_hh, b_ih, b_hh = (_numpy32(getattr(lstm, f"{k}_l{layer}")) for k in
                                          ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))
                # (E, 4H, n) rows → (E, n, 4H) columns, gate-reordered and halved
                self.weights.append((
                    np.ascontiguousarray((w_ih[:, order] * halve[:, None]).transpose(0, 2, 1)),
                    np.ascontiguousarray((w_hh[:, order] * halve[:, None]).transpose(0, 2, 1)),
                    np.ascontiguousarray(((b_ih + b_hh)[:, order] * halve)[:, None, :])))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(B, T, d) float32 → (E, B, H) float32: every member's output at the last step."""
        b, steps = x.shape[0], x.shape[1]
        e, h = self.members, self.hidden
        seq = x.reshape(1, b * steps, x.shape[2])  # layer 0's input is shared by the members
        out = None
        for layer, (w_ih, w_hh, bias) in enumerate(self.weights):
            proj = np.matmul(seq, w_ih).reshape(e, b, steps, 4 * h)
            proj += bias[:, :, None, :]
            last = layer == self.layers - 1
            outs = None if last else np.empty((e, b, steps, h), dtype=np.float32)
            out = c = None
            for t in range(steps):
                if out is None:
                    gates = proj[:, :, t].copy()
                else:
                    gates = np.matmul(out, w_hh)
                    gates += proj[:, :, t]
                np.tanh(gates, out=gates)
                sig = gates[..., :3 * h]
                sig *= 0.5
                sig += 0.5
                cand = gates[..., 3 * h:]
                if c is None:
                    c = sig[..., :h] * cand
                else:
                    c = sig[..., h:2 * h] * c
                    c += sig[..., :h] * cand
                out = np.tanh(c)
                out *= sig[..., 2 * h:3 * h]
                if outs is not None:
                    outs[:, :, t] = out
            if outs is not None:
                seq = outs.reshape(e, b * steps, h)
        return out


class SmallHead:
    """A `BatchedMLP`'s members: (B, in) shared or (E, B, in) → (E, B, out), ReLU between.

    Args:
        layers: the trained MLP's `BatchedLinear` layers (weights (E, in, out), bias (E, 1, out)).
    """

    def __init__(self, layers):  # noqa: ANN001
        with torch.no_grad():
            self.layers = [(_numpy32(layer.weight), _numpy32(layer.bias)) for layer in layers]

    def __call__(self, h: np.ndarray) -> np.ndarray:
        """(B, in) or (E, B, in) float32 → (E, B, out) float32."""
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            h = np.matmul(h, w)
            h += b
            if i < last:
                np.maximum(h, 0.0, out=h)
        return h
