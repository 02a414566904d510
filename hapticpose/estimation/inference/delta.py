"""The gradient-free forms of a delta ensemble (`DeltaEnsemble` / `LSTMDeltaEnsemble`).

Derived once from the batched weights: each member as a plain ``F.linear`` (and ``torch.lstm``)
chain on contiguous weights, the input standardised once for all members; `numpy` standardises
in numpy float32 (the same IEEE operations as the torch input layer) and, up to
`FUSED_MAX_BATCH` rows (the motion prior's batch 1), runs the members in numpy too (`small`).
The rollout's dense form is `dense_forms.DenseDeltaEnsemble`.
"""

from __future__ import annotations

import numpy as np
import torch

from hapticpose.estimation.inference.small import SmallHead, SmallLSTM
from hapticpose.estimation.inference.window import (
    FUSED_MAX_BATCH,
    lstm_last,
    member_forms,
    run_head,
)


class DeltaInference:
    """Member outputs (E, B, out) of raw histories (B, rows, 6) and actions (B, 2), no grad.

    Args:
        net: the trained `DeltaEnsemble` or `LSTMDeltaEnsemble` (weights copied).
    """

    def __init__(self, net):  # noqa: ANN001
        from hapticpose.estimation.transition.nets import STATS

        self.members, self.rows, self.out_dim = int(net.members), int(net.rows), int(net.out_dim)
        lstm = getattr(net, "lstm", None)
        with torch.no_grad():
            self.columns = net.input.columns.clone()
            self.stats = {k: getattr(net.input, k).detach().clone() for k in STATS}
            self.np_columns = self.columns.numpy()
            self.np_stats = {k: v.numpy() for k, v in self.stats.items()}
            self.hidden = 0 if lstm is None else lstm.hidden
        self.member_lstm, self.member_head = member_forms(net)
        self.small_lstm = None if lstm is None else SmallLSTM(lstm)
        self.small_head = SmallHead(net.head.layers)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        if self.members == 1:
            return run_head(self.member_head[0], x)[None]
        return torch.stack([run_head(h, x) for h in self.member_head])

    def __call__(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B, rows, 6), (B, 2) float32 → (E, B, out)."""
        with torch.no_grad():
            st = self.stats
            h = history.index_select(-1, self.columns)
            diff = ((h[:, 1:] - h[:, :-1]) - st["diff_mean"]) / st["diff_scale"]
            act = (action - st["act_mean"]) / st["act_scale"]
            if self.member_lstm[0] is None:
                cur = (h[:, -1] - st["cur_mean"]) / st["cur_scale"]
                return self._heads(torch.cat([diff.reshape(h.shape[0], -1), cur, act], -1))
            cur = (h[:, 1:] - st["cur_mean"]) / st["cur_scale"]
            seq = torch.cat([diff, cur], dim=-1)
            return torch.stack([
                run_head(head, torch.cat([lstm_last(seq, w, 1, self.hidden), act], dim=-1))
                for w, head in zip(self.member_lstm, self.member_head, strict=True)])

    def numpy(self, history: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Float (B, rows, 6), (B, 2) arrays → (E, B, out) float64.

        Up to `FUSED_MAX_BATCH` rows in numpy float32 (`small`), beyond that the heads (and
        the LSTMs) through torch.
        """
        small = history.shape[0] <= FUSED_MAX_BATCH
        if self.member_lstm[0] is not None and not small:
            from hapticpose.estimation.learned.fitting import to_tensor

            return self(to_tensor(history), to_tensor(action)).double().numpy()
        st = self.np_stats
        h = np.asarray(history)[:, :, self.np_columns].astype(np.float32)
        diff = ((h[:, 1:] - h[:, :-1]) - st["diff_mean"]) / st["diff_scale"]
        act = (np.asarray(action).astype(np.float32) - st["act_mean"]) / st["act_scale"]
        if self.small_lstm is not None:
            seq = np.concatenate([diff, (h[:, 1:] - st["cur_mean"]) / st["cur_scale"]], axis=-1)
            x = np.concatenate([self.small_lstm(seq),
                                np.broadcast_to(act, (self.members, *act.shape))], axis=-1)
            return self.small_head(x).astype(np.float64)
        cur = (h[:, -1] - st["cur_mean"]) / st["cur_scale"]
        x = np.concatenate([diff.reshape(h.shape[0], -1), cur, act], axis=-1)
        if small:
            return self.small_head(x).astype(np.float64)
        with torch.no_grad():
            return self._heads(torch.from_numpy(x)).double().numpy()
