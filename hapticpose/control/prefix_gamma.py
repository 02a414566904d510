"""Exact LSTM Γ on a rollout's m × H predicted windows, sharing the rows all samples know.

An LSTM Γ reads each w-row window from a zero state. In a rollout from an (L, 6) buffer, the
window ending at predicted row τ < w − 1 starts with w − 1 − τ rows of the buffer, the same in
all m samples: their LSTM state is computed once (batch 1) and the m samples continue from it
over their own τ + 1 predicted rows. The windows with only predicted rows run as one batch.
Every window still gets exactly the function the plain window re-run computes (the same
kernel, the same zero initial state, the same head): `tests/control` checks that
`prefix_shared_poses` equals Γ on the unfolded windows. With w = 5, H = 10 this is 40 instead
of 50 LSTM cell steps per sample, and the members run one after another (as Γ's inference form
does for large batches: E times less arithmetic than the block-diagonal fused form), each on its
weights as `hapticpose.estimation.inference` derives them from the batched ensemble.

Shapes: ``traj`` (m, L + H, 6) buffer rows then predicted rows (raw features); the result is
(m, H, 3) ``[x_mm, y_mm, θ_rad]``, Γ on the window ending at each predicted row.
"""

from __future__ import annotations

import numpy as np
import torch

from hapticpose.estimation.inference.cpu import lstm as cpu_lstm
from hapticpose.estimation.inference.window import run_head
from hapticpose.estimation.observation.neural import torch_encode_glance


def _lstm_from(lstm: list[torch.Tensor], x: torch.Tensor,
               state: tuple[torch.Tensor, torch.Tensor]
               ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """One single-layer batch-first LSTM (flat weights ``lstm``) from ``state``: (B, h), state."""
    out, h, c = cpu_lstm(x, state, lstm, 1)
    return out.select(1, -1), (h, c)


def _zero_state(lstm: list[torch.Tensor], batch: int, like: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    z = like.new_zeros((1, batch, lstm[1].shape[1]))
    return z, z


def prefix_states(lstm: list[torch.Tensor], known: torch.Tensor, horizon: int, window: int
                  ) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
    """LSTM state after the shared buffer rows of each window τ < w − 1 (``None``: no rows).

    ``known``: (L, d) standardised inputs of the buffer rows. Window τ begins with the last
    w − 1 − τ of them, run from a zero state (batch 1).
    """
    length = known.shape[0]
    states: list[tuple[torch.Tensor, torch.Tensor] | None] = []
    for tau in range(min(window - 1, horizon)):
        n = window - 1 - tau
        _, state = _lstm_from(lstm, known[None, length - n:], _zero_state(lstm, 1, known))
        states.append(state)
    return states


def member_hidden(lstm: list[torch.Tensor], pred: torch.Tensor, states: list, window: int
                  ) -> torch.Tensor:
    """(m, H, h) last LSTM output of every predicted window, from the shared prefix states.

    Args:
        lstm: a single-layer LSTM's flat weights (one member's, `WindowInference`).
        pred: (m, H, d) standardised network inputs of the predicted rows.
        states: `prefix_states` of the buffer (one per window τ < min(w − 1, H)).
        window: w.
    """
    m, horizon = pred.shape[:2]
    out = pred.new_empty((m, horizon, lstm[1].shape[1]))
    for tau, state in enumerate(states):
        h, c = state
        start = (h.expand(1, m, -1).contiguous(), c.expand(1, m, -1).contiguous())
        out[:, tau], _ = _lstm_from(lstm, pred[:, :tau + 1], start)
    full = horizon - (window - 1)
    if full > 0:
        # windows made of predicted rows only: (m, full, w, d) → one batch from zero state
        wins = pred.unfold(1, window, 1).permute(0, 1, 3, 2)
        flat = wins.reshape(m * full, window, pred.shape[-1])
        last, _ = _lstm_from(lstm, flat, _zero_state(lstm, m * full, pred))
        out[:, window - 1:] = last.reshape(m, full, -1)
    return out


#: Predicted windows per network pass: chunks that fit the cache beat one large pass.
CHUNK_WINDOWS = 2048


def prefix_shared_poses(model, traj: torch.Tensor, length: int, horizon: int,  # noqa: ANN001
                        glance: torch.Tensor | None = None, start: torch.Tensor | None = None,
                        bf16: bool = False) -> torch.Tensor:
    """(m, H, 3) Γ of an LSTM `NeuralObservationModel` on a rollout's predicted windows.

    The same numbers as ``model.torch_predict`` on the m × H unfolded windows (see the module
    docstring), up to float rounding.

    Args:
        model: the observation model (``PrefixSharedLSTMGamma.supports(model)`` must hold).
        traj: (m, L + H, 6) raw features, the first L rows the buffer (same in every sample).
        length: L.
        horizon: H.
        glance: (3,) for glance feature sets.
        start: (6,) the episode's first row, for a start-relative Γ.
        bf16: the network pass under bfloat16 autocast (decoding in float32).
    """
    m = traj.shape[0]
    window = int(model.window)
    if traj.ndim != 3 or traj.shape[1] != length + horizon or traj.shape[2] != 6:
        raise ValueError(f"traj must have shape (m, {length + horizon}, 6), got "
                         f"{tuple(traj.shape)}")
    if length < window - 1:
        raise ValueError(f"the buffer must hold ≥ {window - 1} rows, got {length}")
    net = model._fast()
    with torch.no_grad():
        x = traj.float()
        if model.needs_start:
            if start is None:
                model._relative(x[:, :1], None)          # raises the model's own error
            x = model._relative(x, start.float().reshape(1, 6).expand(m, 6))
        extra = None
        if glance is not None:
            extra = torch_encode_glance(glance.float().reshape(1, 3))
        out = x.new_zeros((m, horizon, 4))
        rows = max(1, CHUNK_WINDOWS // horizon)          # samples per chunk
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            z = (x.index_select(-1, net.columns) - net.in_mean) / net.in_scale
            e = None
            if net.extra_dim:
                if extra is None:
                    raise ValueError("this network needs its extra input (the glance)")
                e = (extra - net.extra_mean) / net.extra_scale
            for lstm, head in zip(net.member_lstm, net.member_head, strict=True):
                states = prefix_states(lstm, z[0, :length], horizon, window)
                for i in range(0, m, rows):
                    pred = z[i:i + rows, length:]
                    n = pred.shape[0]
                    hid = member_hidden(lstm, pred, states, window).reshape(n * horizon, -1)
                    if e is not None:
                        hid = torch.cat([hid, e.to(hid.dtype).expand(n * horizon, -1)], dim=-1)
                    out[i:i + n] += run_head(head, hid).float().reshape(n, horizon, 4)
        out = (out / net.members).reshape(m * horizon, 4)
        xy = out[:, :2] * torch.as_tensor(model.coder.xy_scale, dtype=out.dtype) + \
            torch.as_tensor(model.coder.xy_mean, dtype=out.dtype)
        th = torch.atan2(out[:, 3], out[:, 2])
        pose = torch.cat([xy, th[:, None]], dim=-1)
        if glance is not None:
            pose = pose + glance.float().reshape(1, 3)
            pose[:, 2] = torch.remainder(pose[:, 2] + np.pi, 2 * np.pi) - np.pi
    return pose.reshape(m, horizon, 3)


class PrefixSharedLSTMGamma:
    """Γ's exact rollout path for an LSTM observation model (`prefix_shared_poses`).

    Args:
        model: an LSTM `NeuralObservationModel` (see `supports`).
        bf16: run the network under bfloat16 autocast.
    """

    def __init__(self, model, bf16: bool = False):  # noqa: ANN001
        if not self.supports(model):
            raise ValueError("PrefixSharedLSTMGamma needs a single-layer unidirectional LSTM Γ")
        self.model = model
        self.bf16 = bool(bf16)

    @staticmethod
    def supports(model) -> bool:  # noqa: ANN001
        """Whether ``model`` is a neural Γ whose network is a single-layer LSTM ensemble."""
        ensemble = getattr(model, "_ensemble", None)
        if not callable(ensemble) or not hasattr(model, "coder"):
            return False
        try:
            net = ensemble()
            return net.lstm is not None and net.lstm.layers == 1 and not net.training
        except (AttributeError, TypeError):
            return False

    @classmethod
    def try_build(cls, model, bf16: bool = False) -> PrefixSharedLSTMGamma | None:  # noqa: ANN001
        """The fast path for ``model``, or ``None`` when it does not apply."""
        return cls(model, bf16) if cls.supports(model) else None

    def __call__(self, traj: torch.Tensor, length: int, horizon: int,
                 glance: torch.Tensor | None = None, start: torch.Tensor | None = None
                 ) -> torch.Tensor:
        """(m, H, 3) poses, see `prefix_shared_poses`."""
        return prefix_shared_poses(self.model, traj, length, horizon, glance, start, self.bf16)
