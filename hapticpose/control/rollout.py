"""Batched torch rollouts of the learned models: m action sequences × H steps per control step.

The MPC controllers see the learned models only through `RolloutModel` (a small ABC), so they can
be tested on toy systems with known optima and run on a `ModelSet` through `ModelSetRolloutModel`.

Shapes:
    buffer: (L, 6) the last L feature rows, oldest first, L = max(window, history + 1).
    actions: (m, H, 2) candidate action sequences (already within the bounds).
    features: (m, H, 6) predicted x_{t+1..t+H}.
    pose: (m, H, 3) Γ on the window ending at each predicted row ``[x_mm, y_mm, theta_rad]``.
    sigma: (m, H, 3) critic σ per axis (mm, mm, rad) at each predicted row.
    feature_var: (m, H, 6) accumulated transition variance of each predicted row (zeros when the
        transition model gives no uncertainty).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


class RolloutModel(abc.ABC):
    """What a rollout needs: a feature-space transition model, Γ and the critic, batched in torch.

    Attributes:
        window: observation window w (rows Γ and the critic read, oldest first).
        history: transition history k (the transition model reads k + 1 rows).
    """

    window: int
    history: int

    @abc.abstractmethod
    def transition(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Mean feature change: (B, k+1, 6), (B, 2) → (B, 6) x_{t+1} - x_t."""

    def transition_var(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """(B, 6) variance of the feature change, or ``None`` when the model has none."""
        return None

    def transition_with_var(self, history: torch.Tensor, action: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mean and variance together (override when one model pass gives both)."""
        return self.transition(history, action), self.transition_var(history, action)

    @abc.abstractmethod
    def observe(self, window: torch.Tensor, glance: torch.Tensor | None = None) -> torch.Tensor:
        """Γ: (B, w, 6) (and (B, 3) glance for glance feature sets) → (B, 3) pose."""

    @abc.abstractmethod
    def critic_sigma(self, window: torch.Tensor, glance: torch.Tensor | None = None
                     ) -> torch.Tensor:
        """The critic: (B, w, 6) → (B, 3) per-axis σ of Γ's error (mm, mm, rad)."""

    def observe_float32(self, window: torch.Tensor, glance: torch.Tensor | None = None
                        ) -> torch.Tensor:
        """Γ in full float32 (for finite differences); defaults to `observe`."""
        return self.observe(window, glance)

    def begin_episode(self, first_row: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Called by the controllers with the episode's first (6,) feature row.

        Models whose Γ takes inputs relative to it (``--relative-angles``) keep it; the default
        ignores it.
        """

    @property
    def buffer_length(self) -> int:
        """Rows of feature history a rollout starts from: max(w, k + 1)."""
        return max(int(self.window), int(self.history) + 1)


class ModelSetRolloutModel(RolloutModel):
    """`RolloutModel` over a trained `hapticpose.estimation.models.ModelSet` (its torch functions).

    With ``bf16=True`` the networks run under bfloat16 autocast (AMX/AVX-512-BF16 matmuls are
    about 4× faster than float32 here), while the state stays float32: the rollout accumulates
    feature deltas in float32, and Γ's output is decoded to millimetres in float32 (a bfloat16
    pose would be quantised to 1 mm at y ≈ 130 mm). `tests/control` checks bf16 against float32.

    Args:
        models: a loaded ModelSet (duck-typed: ``window``, ``history``, ``torch_transition``,
            ``torch_observe``, ``torch_critic_sigma`` and optionally ``torch_transition_std``).
        bf16: run the networks in bfloat16 autocast.
        fast_layers: evaluate an MLP transition ensemble as `FusedDeltaEnsemble` and an MLP
            critic as `FoldedWindowMLP` when their structure allows (False: always the models'
            own torch code, e.g. to benchmark a controller on the models as they ship).
    """

    def __init__(self, models: Any, bf16: bool = False, fast_layers: bool = True):
        self.models = models
        self.window = int(models.window)
        self.history = int(models.history)
        self.uses_glance = bool(getattr(models.feature_set, "glance", False))
        self._has_std = callable(getattr(models, "torch_transition_std", None))
        self.bf16 = bool(bf16)
        dtype = torch.bfloat16 if self.bf16 else torch.float32
        self.fused = FusedDeltaEnsemble.try_build(
            getattr(models, "transition", None), dtype) if fast_layers else None
        self.fused_critic = FoldedWindowMLP.try_build_critic(
            getattr(models, "critic", None), dtype) if fast_layers else None
        obs = getattr(models, "observation", None)
        # Neural Γ (net + pose coder) can be decoded in float32 after a bf16 network pass.
        self._net_observe = obs is not None and hasattr(obs, "net") and hasattr(obs, "coder")
        self.needs_start = bool(getattr(obs, "needs_start", False))
        self._start: torch.Tensor | None = None

    def begin_episode(self, first_row: np.ndarray) -> None:
        """See `RolloutModel.begin_episode` (kept when Γ is start-relative)."""
        row = np.asarray(first_row, dtype=np.float32)
        if row.shape != (6,):
            raise ValueError(f"first_row must have shape (6,), got {row.shape}")
        self._start = torch.as_tensor(row)

    def _start_rows(self, n: int) -> dict[str, torch.Tensor]:
        """``{"start": (n, 6)}`` for a start-relative Γ, else ``{}``."""
        if not self.needs_start:
            return {}
        if self._start is None:
            from hapticpose.estimation.observation.windows import ModelInputError

            raise ModelInputError("this Γ takes the actuator angles relative to the episode's "
                                  "first row: call begin_episode(first_row) before observing")
        return {"start": self._start.expand(n, 6)}

    def _autocast(self):  # noqa: ANN202
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16)

    def transition(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """See `RolloutModel.transition`."""
        if self.fused is not None:
            return self.fused(history, action, with_var=False)[0]
        with self._autocast():
            return self.models.torch_transition(history, action).float()

    def transition_var(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor | None:
        """See `RolloutModel.transition_var`."""
        if not self._has_std:
            return None
        with self._autocast():
            std = self.models.torch_transition_std(history, action)
        return None if std is None else std.float() ** 2

    def transition_with_var(self, history: torch.Tensor, action: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """See `RolloutModel.transition_with_var`."""
        # ModelSet's torch_transition and torch_transition_std each run the whole ensemble;
        # its transition model's torch_predict returns both from one pass.
        if self.fused is not None:
            return self.fused(history, action)
        inner = getattr(getattr(self.models, "transition", None), "torch_predict", None)
        if callable(inner):
            with self._autocast():
                mean, var = inner(history, action)
            return mean.float(), var.float()
        return super().transition_with_var(history, action)

    def observe(self, window: torch.Tensor, glance: torch.Tensor | None = None) -> torch.Tensor:
        """See `RolloutModel.observe`."""
        if self.bf16 and self._net_observe:
            return self._observe_bf16(window, glance if self.uses_glance else None)
        with self._autocast():
            g = glance if self.uses_glance else None
            return self.models.torch_observe(window, g, **self._start_rows(len(window))).float()

    def observe_float32(self, window: torch.Tensor, glance: torch.Tensor | None = None
                        ) -> torch.Tensor:
        """See `RolloutModel.observe_float32` (no autocast)."""
        with torch.no_grad():
            g = glance if self.uses_glance else None
            return self.models.torch_observe(window, g, **self._start_rows(len(window))).float()

    def _observe_bf16(self, window: torch.Tensor, glance: torch.Tensor | None) -> torch.Tensor:
        """Γ's network in bf16, its decoding in float32 (`NeuralObservationModel.torch_predict`)."""
        return self.models.observation.torch_predict(
            window.float(), None if glance is None else glance.float(), bf16=True,
            **self._start_rows(len(window)))

    def critic_sigma(self, window: torch.Tensor, glance: torch.Tensor | None = None
                     ) -> torch.Tensor:
        """See `RolloutModel.critic_sigma`."""
        if self.fused_critic is not None and not self.uses_glance:
            return self.fused_critic.sigma(window)
        if self.fused_critic is not None and glance is not None and len(glance) and \
                (glance.stride(0) == 0 or bool((glance == glance[:1]).all())):
            # a rollout's windows share the reach's glance (an expanded row)
            return self.fused_critic.sigma(window, glance[0])
        with self._autocast():
            if self.uses_glance:
                return self.models.torch_critic_sigma(window, glance).float()
            return self.models.torch_critic_sigma(window).float()


class FoldedWindowMLP:
    """A window MLP (`WindowNet`, kind ``mlp``) with its input map folded in.

    The column selection and standardisation ``(W[:, cols] − mean) / scale`` are linear: raw
    (B, w, 6) windows are flattened, centred by the training means in float32 (unused columns by
    0), cast to ``dtype`` and hit a first layer whose weights carry the 1 / scale (unused columns
    get zero rows); every layer is a `DenseLayer`. A network with an extra input (the glance of
    feature sets 8/9) gets it as one row for all windows (a rollout's windows share the reach's
    glance): its share of the first layer is a bias, computed once per glance. Centring before
    the cast keeps bf16's quantisation to ~0.2 % of the deviation, not of the raw value (a load
    of 300 units would otherwise round by ±1). For the critic on m × H = 10,000 windows this
    took 1.2 ms against 1.7 for a float32 first layer and 2.6 for the module under bf16
    autocast. `tests/control` checks it against the critic's ``torch_sigma``.
    """

    def __init__(self, net: Any, dtype: torch.dtype = torch.float32):
        lins = [m for m in net.body if isinstance(m, torch.nn.Linear)]
        kinds = {type(m) for m in net.body}
        if not lins or not kinds <= {torch.nn.Linear, torch.nn.ReLU, torch.nn.Dropout}:
            raise TypeError("not a Linear/ReLU/Dropout MLP")
        w, cols = int(net.window), net.columns.long()
        mean = net.in_mean.float().repeat(w)
        scale = net.in_scale.float().repeat(w)
        first = lins[0].weight.detach().float().T                     # (w·d, H0)
        rows = (torch.arange(w)[:, None] * 6 + cols[None]).reshape(-1)
        folded = torch.zeros((w * 6, first.shape[1]))
        # the first layer's input is [window (w·d), standardised extra (e) if any]
        folded[rows] = first[:w * len(cols)] / scale[:, None]
        self.centre = torch.zeros(w * 6)
        self.centre[rows] = mean
        self.window = w
        from hapticpose.control.dense import DenseLayer

        n = len(lins)
        self.extra_dim = int(getattr(net, "extra_dim", 0))
        if self.extra_dim:
            self.extra_weight = first[w * len(cols):]                                 # (e, H0)
            self.extra_mean = net.extra_mean.float()
            self.extra_scale = net.extra_scale.float()
        self.bias0 = lins[0].bias.detach().float()
        self._glance_bias: tuple[torch.Tensor, torch.Tensor] | None = None
        self.layers = [DenseLayer(folded, self.bias0, n > 1, dtype)]
        # later layers: ReLU fused into oneDNN's bf16 linear (12 % less than addmm + relu_)
        self.layers += [DenseLayer(m.weight.detach().float().T, m.bias.detach().float(),
                                   i < n - 2, dtype) for i, m in enumerate(lins[1:])]
        self.dtype = dtype
        self.sigma_scale: torch.Tensor | None = None
        self.sigma_floor: torch.Tensor | None = None

    @classmethod
    def try_build_critic(cls, critic: Any, dtype: torch.dtype = torch.float32
                         ) -> FoldedWindowMLP | None:
        """For an `NLLCritic` whose net is such an MLP (else ``None``)."""
        net = getattr(critic, "net", None)
        if net is None or getattr(net, "lstm", 1) is not None:
            return None
        if net.training:
            return None
        try:
            from hapticpose.estimation.critic.nll import SIGMA_FLOOR

            out = cls(net, dtype)
            out.sigma_scale = torch.as_tensor(
                np.asarray(critic.err_scale) * np.asarray(critic.calibration), dtype=torch.float32)
            out.sigma_floor = torch.as_tensor(SIGMA_FLOOR, dtype=torch.float32)
            return out
        except (AttributeError, TypeError, ValueError):
            return None

    def _first_bias(self, glance: torch.Tensor | None) -> torch.Tensor | None:
        """The first layer's bias with the glance's share, (H0,) in ``dtype`` (cached)."""
        if not self.extra_dim:
            return None
        if glance is None or glance.shape != (3,):
            raise ValueError("this network needs one (3,) glance for all windows")
        if self._glance_bias is None or not torch.equal(self._glance_bias[0], glance):
            from hapticpose.estimation.observation.neural import torch_encode_glance

            extra = (torch_encode_glance(glance.float().reshape(1, 3))[0] - self.extra_mean) \
                / self.extra_scale
            self._glance_bias = (glance.clone(),
                                 (self.bias0 + extra @ self.extra_weight).to(self.dtype))
        return self._glance_bias[1]

    def __call__(self, windows: torch.Tensor, glance: torch.Tensor | None = None
                 ) -> torch.Tensor:
        """(B, w, 6) raw windows [+ the (3,) glance] → (B, out) float32 network output."""
        with torch.no_grad():
            x = (windows.float().reshape(windows.shape[0], -1) - self.centre).to(self.dtype)
            x = self.layers[0](x, self._first_bias(glance))
            for layer in self.layers[1:]:
                x = layer(x)
            return x.float()

    def sigma(self, windows: torch.Tensor, glance: torch.Tensor | None = None) -> torch.Tensor:
        """The critic's σ: max(exp(out)·scale, floor), (B, 3) (as `NLLCritic.torch_sigma`)."""
        if self.sigma_scale is None or self.sigma_floor is None:
            raise TypeError("built without the critic's scales (use try_build_critic)")
        return torch.maximum(torch.exp(self(windows, glance)) * self.sigma_scale,
                             self.sigma_floor)


class FusedDeltaEnsemble:
    """The MLP transition ensemble evaluated as one wide network over its members.

    `MLPTransition.torch_predict` loops over E member networks (about 20 small ops each); at
    B = 1000 the op overhead and the memory traffic, not the arithmetic, dominate a rollout. Here
    the members' first layers sit side by side (one (in, E·H) product on the shared input), the
    later layers are block-diagonal, so activations stay one (B, E·H) array in ``dtype`` from the
    first layer to the last, and every Linear + ReLU is one `DenseLayer` call (oneDNN's fused op on
    prepacked bf16 weights). Block-diagonal layers do E times the arithmetic of the members'
    own, which AMX absorbs (at B = 1000, E = 3, H = 128: 0.55 ms per call against 1.1 ms for the
    per-member batched matmuls with their transposes and casts). For the mean alone, the member
    average is folded into the last layer. The combination is `MLPTransition.torch_predict`'s
    (mean of member means; mean member variance plus the members' spread); built only when the
    members have that structure (Linear/ReLU/Dropout bodies, identical standardisation);
    `tests/control` checks it against ``torch_predict``.

    The input map (history differences, column selection, standardisation) is one float32
    affine map (`_input_map`) before the cast to ``dtype``.
    """

    _STATS = ("diff_mean", "diff_scale", "cur_mean", "cur_scale", "act_mean", "act_scale")

    def __init__(self, transition: Any, dtype: torch.dtype = torch.float32):
        from hapticpose.control.dense import DenseLayer, block_diagonal

        members = list(transition.members)
        first = members[0]
        self.columns = first.columns
        self.stats = {k: getattr(first, k).float() for k in self._STATS}
        self.delta_scale = torch.as_tensor(np.asarray(transition.delta_scale), dtype=torch.float32)
        self.dtype = dtype
        self.n_members = len(members)
        lins = [[m for m in net.body if isinstance(m, torch.nn.Linear)] for net in members]
        for net in members:
            kinds = [type(m) for m in net.body if not isinstance(m, torch.nn.Dropout)]
            want = [torch.nn.Linear, torch.nn.ReLU] * (len(kinds) // 2) + [torch.nn.Linear]
            if kinds != want or len(kinds) < 3:
                raise TypeError("the bodies must be Linear, ReLU, ..., Linear")
        depth = len(lins[0])
        if any(len(group) != depth for group in lins):
            raise TypeError("members differ in depth")
        w = lambda lin: lin.weight.detach().float().T      # noqa: E731  (in, out)
        b = lambda lin: lin.bias.detach().float()          # noqa: E731
        self.layers = [DenseLayer(torch.cat([w(g[0]) for g in lins], 1),
                                  torch.cat([b(g[0]) for g in lins]), True, dtype)]
        for j in range(1, depth - 1):
            self.layers.append(DenseLayer(block_diagonal([w(g[j]) for g in lins]),
                                          torch.cat([b(g[j]) for g in lins]), True, dtype))
        last = [g[-1] for g in lins]
        if int(last[0].out_features) != 12:
            raise TypeError("the members must output 6 means and 6 log-variances")
        e = self.n_members
        # One (B, E·6 + E·6) output layer: the member means, then the log-variances.
        self.out_both = DenseLayer(
            torch.cat([block_diagonal([w(lin)[:, :6] for lin in last]),
                       block_diagonal([w(lin)[:, 6:] for lin in last])], 1),
            torch.cat([b(lin)[:6] for lin in last] + [b(lin)[6:] for lin in last]), False, dtype)
        self.out_mean = DenseLayer(torch.cat([w(lin)[:, :6] / e for lin in last], 0),
                                   torch.stack([b(lin)[:6] for lin in last]).mean(0), False,
                                   dtype)
        # (E·6, 6) member averages with the output scale folded in: the delta-unit mean is
        # means @ average·s, the second moment (exp(logvar) + means²) @ average·s².
        average = torch.cat([torch.eye(6) / e] * e, 0)
        self._average_s = (average * self.delta_scale).contiguous()
        self._average_s2 = (average * self.delta_scale ** 2).contiguous()
        self._input_maps: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def _input_map(self, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(offset, A_h, A_a)``: the standardised input is ``offset + h·A_h + a·A_a``.

        The network reads ``[(Δh of k diffs), h_t, a]`` standardised, with h the selected columns
        of the (k+1, 6) history. Differences, column selection and standardisation are all
        linear, so they fold into one float32 (6(k+1), n_in) matrix on the flattened history
        (unused columns get zero rows): 2 ``addmm`` instead of the ~8 ops (select, subtract,
        concatenate, standardise) that took ~0.1 ms a call at B = 1000.
        """
        if k not in self._input_maps:
            st, cols = self.stats, self.columns.long()
            d = len(cols)
            mean = torch.cat([torch.broadcast_to(st["diff_mean"], (k, d)).reshape(-1),
                              st["cur_mean"].reshape(-1), st["act_mean"].reshape(-1)])
            scale = torch.cat([torch.broadcast_to(st["diff_scale"], (k, d)).reshape(-1),
                               st["cur_scale"].reshape(-1), st["act_scale"].reshape(-1)])
            raw = torch.zeros(((k + 1) * 6, k * d + d))     # flattened history → [Δh, h_t]
            for j in range(k):
                for c_out, c in enumerate(cols.tolist()):
                    raw[(j + 1) * 6 + c, j * d + c_out] += 1.0
                    raw[j * 6 + c, j * d + c_out] -= 1.0
            for c_out, c in enumerate(cols.tolist()):
                raw[k * 6 + c, k * d + c_out] = 1.0
            n_h = k * d + d
            a_h = torch.zeros(((k + 1) * 6, n_h + 2))
            a_h[:, :n_h] = raw / scale[:n_h]
            a_a = torch.zeros((2, n_h + 2))
            a_a[0, n_h], a_a[1, n_h + 1] = 1.0 / scale[n_h], 1.0 / scale[n_h + 1]
            self._input_maps[k] = (-mean / scale, a_h.contiguous(), a_a)
        return self._input_maps[k]

    @classmethod
    def try_build(cls, transition: Any, dtype: torch.dtype = torch.float32
                  ) -> FusedDeltaEnsemble | None:
        """The fused ensemble, or ``None`` when ``transition`` is not an MLP ensemble like that."""
        members = getattr(transition, "members", None)
        if not members or not hasattr(transition, "delta_scale"):
            return None
        try:
            first = members[0]
            for m in members[1:]:
                for k in cls._STATS + ("columns",):
                    if not torch.equal(getattr(m, k), getattr(first, k)):
                        return None
            if any(m.training for m in members):
                return None
            return cls(transition, dtype)
        except (AttributeError, TypeError, ValueError):
            return None

    def __call__(self, history: torch.Tensor, action: torch.Tensor, with_var: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, k+1, 6), (B, 2) → (mean (B, 6), var (B, 6) or ``None``) float32.

        The member spread is written out as E[m²] − E[m]² over the member means (``Tensor.var``
        over the short member dimension took 1.9 ms at B = 1000, more than the layers together);
        in float32 on outputs of order one this loses ~1e-7 of the variance.
        """
        with torch.no_grad():
            b = history.shape[0]
            offset, a_h, a_a = self._input_map(history.shape[1] - 1)
            x = torch.addmm(offset, history.float().reshape(b, -1), a_h)
            x = torch.addmm(x, action.float(), a_a).to(self.dtype)
            for layer in self.layers:
                x = layer(x)
            if not with_var:
                return self.out_mean(x).float() * self.delta_scale, None
            out = self.out_both(x).float()
            e6 = 6 * self.n_members
            means = out[:, :e6]
            # exp over the whole contiguous output: on the strided log-variance half it was
            # 4× slower (56 vs 14 µs at B = 1000) than on twice the numbers contiguous.
            member_var = torch.exp(out)[:, e6:]
            mean = means @ self._average_s
            second = torch.addcmul(member_var, means, means) @ self._average_s2
            return mean, torch.addcmul(second, mean, mean, value=-1.0)


@dataclass(frozen=True)
class GammaLinearization:
    """First-order Taylor expansion of Γ about the current window.

    Γ(W) ≈ pose + Σ_{r,c} jacobian[:, r, c] (W − base)[r, c].

    Attributes:
        pose: (3,) Γ(base) ``[x_mm, y_mm, θ_rad]``.
        jacobian: (3, w, 6) ∂Γ/∂W (per unit of each raw feature).
        base: (w, 6) the window it was taken at (the newest w buffer rows).
    """

    pose: torch.Tensor
    jacobian: torch.Tensor
    base: torch.Tensor

    def __call__(self, windows: torch.Tensor) -> torch.Tensor:
        """(B, w, 6) windows → (B, 3) linearised Γ (one (3, 6w) × (6w, B) ``addmm``).

        ``pose + (W − base)·J = (pose − base·J) + W·J``: no (B, w, 6) difference is formed. The
        product is taken as Jᵀ Wᵀ (and returned as its transposed view): with 3 output columns
        the (B, 6w) × (6w, 3) form ran at 0.4× the speed (280 vs 114 µs at B = 10,000).
        """
        jac = self.jacobian.reshape(3, -1)                                     # (3, 6w)
        offset = self.pose - jac @ self.base.reshape(-1)
        return torch.addmm(offset[:, None], jac, windows.reshape(windows.shape[0], -1).T).T

    @property
    def newest_row(self) -> torch.Tensor:
        """(3, 6) ∂Γ/∂(newest row): maps a feature variance of the newest row to pose."""
        return self.jacobian[:, -1]


def linearize_observe(model: RolloutModel, buffer: torch.Tensor,
                      glance: torch.Tensor | None = None, rel_step: float = 1e-3
                      ) -> GammaLinearization:
    """Γ and its Jacobian w.r.t. every entry of the current window, by central differences.

    One float32 Γ call on 1 + 2·6w windows (61 for w = 5). Steps are relative to each entry's
    magnitude (columns differ in scale by orders of magnitude: angles vs load units).

    Args:
        model: the models.
        buffer: (L, 6) feature history; the newest ``model.window`` rows are the window.
        glance: (3,) glance for glance feature sets.
        rel_step: step as a fraction of max(|entry|, 1).
    """
    w = model.window
    with torch.inference_mode():
        base = buffer[-w:].float()
        n = w * 6
        step = (rel_step * torch.clamp(base.abs(), min=1.0)).reshape(n)
        batch = base.reshape(1, n).repeat(1 + 2 * n, 1)
        idx = torch.arange(n)
        batch[1 + idx, idx] += step
        batch[1 + n + idx, idx] -= step
        g = None if glance is None else glance.reshape(1, 3).expand(1 + 2 * n, 3)
        out = model.observe_float32(batch.reshape(-1, w, 6), g)
        jac = ((out[1:1 + n] - out[1 + n:]) / (2 * step[:, None])).T.reshape(3, w, 6)
        return GammaLinearization(pose=out[0], jacobian=jac.contiguous(), base=base)


@dataclass(frozen=True)
class RolloutResult:
    """Predictions of one batched rollout (shapes in the module docstring)."""

    features: torch.Tensor
    pose: torch.Tensor
    sigma: torch.Tensor
    feature_var: torch.Tensor


def rollout(model: RolloutModel, buffer: torch.Tensor, actions: torch.Tensor,
            glance: torch.Tensor | None = None, *, with_critic: bool = True,
            with_var: bool = False, gamma: GammaLinearization | None = None) -> RolloutResult:
    """Propagate m action sequences H steps with the transition model; Γ and critic on every state.

    The transition model is called H times on batches of m (it is autoregressive); Γ and the critic
    are then called once each on all m × H predicted windows. With ``gamma`` (a
    `linearize_observe` of the current window) Γ on the predicted windows is its first-order
    expansion, one matmul instead of m × H network passes (an LSTM Γ on 10,000 windows costs
    ~100 ms of CPU; the expansion ~1 ms); the critic is still evaluated exactly.

    Args:
        model: the models.
        buffer: (L, 6) current feature history, L = ``model.buffer_length``, oldest first.
        actions: (m, H, 2) action sequences.
        glance: (3,) the initial glance for glance feature sets, else ``None``.
        with_critic: skip the critic (sigma is zeros) when the cost does not use it.
        with_var: accumulate the transition variance (else feature_var is zeros).
        gamma: linearised Γ to use instead of the network (``None``: the network).

    Returns:
        The `RolloutResult`.
    """
    length = model.buffer_length
    if buffer.ndim != 2 or buffer.shape != (length, 6):
        raise ValueError(f"buffer must have shape ({length}, 6), got {tuple(buffer.shape)}")
    if actions.ndim != 3 or actions.shape[2] != 2:
        raise ValueError(f"actions must have shape (m, H, 2), got {tuple(actions.shape)}")
    m, horizon, _ = actions.shape
    k1, w = model.history + 1, model.window
    with torch.inference_mode():
        traj = torch.empty((m, length + horizon, 6), dtype=buffer.dtype)
        traj[:, :length] = buffer
        var = torch.zeros((m, horizon, 6), dtype=buffer.dtype)
        for tau in range(horizon):
            end = length + tau
            hist = traj[:, end - k1:end]
            a = actions[:, tau]
            if with_var:
                delta, v = model.transition_with_var(hist, a)
            else:
                delta, v = model.transition(hist, a), None
            torch.add(traj[:, end - 1], delta, out=traj[:, end])
            if v is not None and tau:
                torch.add(var[:, tau - 1], v, out=var[:, tau])
            elif v is not None:
                var[:, 0] = v
        # (m, L+H-w+1, 6, w) sliding windows; the last H end at the predicted rows.
        windows = traj.unfold(1, w, 1)[:, -horizon:].permute(0, 1, 3, 2).reshape(m * horizon, w, 6)
        g = None if glance is None else glance.reshape(1, 3).expand(m * horizon, 3)
        if gamma is None:
            pose = _chunked(model.observe, windows, g).reshape(m, horizon, 3)
        else:
            pose = gamma(windows.float()).reshape(m, horizon, 3)
        if with_critic:
            # the critic is an MLP: one call on all m × H windows (chunks only added op
            # overhead: 2.5 vs 3.7 ms at 10,000 windows)
            sigma = model.critic_sigma(windows, g).reshape(m, horizon, 3)
        else:
            sigma = torch.zeros((m, horizon, 3), dtype=buffer.dtype)
    return RolloutResult(features=traj[:, length:], pose=pose, sigma=sigma, feature_var=var)


#: Windows per network call in `rollout`: an LSTM Γ on 10,000 windows in one call took 166 ms of
#: CPU, in chunks of 2,000 95 ms (the critic MLP 2.4 → 2.0 ms).
ROLLOUT_CHUNK = 2048


def _chunked(fn, windows: torch.Tensor, glance: torch.Tensor | None) -> torch.Tensor:
    """``fn(windows, glance)`` over row chunks of `ROLLOUT_CHUNK`, concatenated."""
    n = windows.shape[0]
    if n <= ROLLOUT_CHUNK:
        return fn(windows, glance)
    return torch.cat([fn(windows[i:i + ROLLOUT_CHUNK],
                         None if glance is None else glance[i:i + ROLLOUT_CHUNK])
                      for i in range(0, n, ROLLOUT_CHUNK)])


def observe_jacobian(model: RolloutModel, buffer: torch.Tensor,
                     glance: torch.Tensor | None = None, rel_step: float = 1e-3) -> torch.Tensor:
    """(3, 6) finite-difference Jacobian of Γ w.r.t. the newest feature row, at ``buffer``.

    Maps the transition model's feature variance to pose variance (one batched Γ call of 7).
    The step is relative to each feature's magnitude because the columns differ in scale by
    orders of magnitude (normalised angles vs. load units).
    """
    w = model.window
    with torch.inference_mode():
        base = buffer[-w:]
        step = rel_step * torch.clamp(base[-1].abs(), min=1.0)
        batch = base.unsqueeze(0).repeat(7, 1, 1)
        idx = torch.arange(6)
        batch[idx + 1, -1, idx] += step
        g = None if glance is None else glance.reshape(1, 3).expand(7, 3)
        out = model.observe(batch, g)
        return ((out[1:] - out[0]) / step.unsqueeze(1)).T


class FeatureBuffer:
    """The last L feature rows of the running episode, padded at the start by repeating row 0."""

    def __init__(self, length: int):
        self.length = int(length)
        self._rows: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the episode."""
        self._rows = None

    def push(self, features: np.ndarray) -> None:
        """Append one (6,) row."""
        f = np.asarray(features, dtype=np.float64)
        if f.shape != (6,):
            raise ValueError(f"features must have shape (6,), got {f.shape}")
        if self._rows is None:
            self._rows = np.repeat(f[None], self.length, axis=0)
        else:
            self._rows = np.concatenate([self._rows[1:], f[None]], axis=0)

    @property
    def empty(self) -> bool:
        """No row pushed since the last reset."""
        return self._rows is None

    def array(self) -> np.ndarray:
        """(L, 6) oldest first."""
        if self._rows is None:
            raise RuntimeError("FeatureBuffer is empty: push a row first")
        return self._rows.copy()

    def tensor(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(L, 6) as a torch tensor."""
        return torch.as_tensor(self.array(), dtype=dtype)
