"""The rollout's dense forms, derived from the batched weights.

The critic with its input map folded in, and the MLP transition ensemble as one wide network
(both on `DenseLayer`, in float32 or bfloat16).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class FoldedWindowMLP:
    """A one-member window MLP (`WindowEnsemble`, kind ``mlp``) with its input map folded in.

    The column selection and standardisation ``(W[:, cols] − mean) / scale`` are linear: raw
    (B, w, 6) windows are flattened, centred by the training means in float32 (unused columns by
    0), cast to ``dtype`` and hit a first layer whose weights carry the 1 / scale (unused columns
    get zero rows); every layer is a `DenseLayer`. A network with an extra input (the glance of
    feature sets 8/9) gets it as one row for all windows (a rollout's windows share the reach's
    glance): its share of the first layer is a bias, computed once per glance. Centring before
    the cast keeps bf16's quantisation to ~0.2 % of the deviation, not of the raw value (a load
    of 300 units would otherwise round by ±1). Faster on a rollout's m × H windows than the
    module under bf16 autocast; `tests/control` checks it against the critic's ``torch_sigma``.
    """

    def __init__(self, net: Any, dtype: torch.dtype = torch.float32):
        if getattr(net, "lstm", 1) is not None or getattr(net, "members", 0) != 1:
            raise TypeError("not a one-member window MLP")
        lins = [(layer.weight[0].detach().float(), layer.bias[0, 0].detach().float())
                for layer in net.head.layers]                                # (in, out), (out,)
        w, cols = int(net.window), net.input.columns.long()
        mean = net.input.mean.float().repeat(w)
        scale = net.input.scale.float().repeat(w)
        first = lins[0][0]                                            # (w·d, H0)
        rows = (torch.arange(w)[:, None] * 6 + cols[None]).reshape(-1)
        folded = torch.zeros((w * 6, first.shape[1]))
        # the first layer's input is [window (w·d), standardised extra (e) if any]
        folded[rows] = first[:w * len(cols)] / scale[:, None]
        self.centre = torch.zeros(w * 6)
        self.centre[rows] = mean
        self.window = w
        from hapticpose.estimation.inference.dense import DenseLayer

        n = len(lins)
        self.extra_dim = int(getattr(net, "extra_dim", 0))
        if self.extra_dim:
            self.extra_weight = first[w * len(cols):]                                 # (e, H0)
            self.extra_mean = net.extra.mean.float()
            self.extra_scale = net.extra.scale.float()
        self.bias0 = lins[0][1]
        self._glance_bias: tuple[torch.Tensor, torch.Tensor] | None = None
        self.layers = [DenseLayer(folded, self.bias0, n > 1, dtype)]
        # later layers: ReLU fused into oneDNN's bf16 linear (cheaper than addmm + relu_)
        self.layers += [DenseLayer(wt, b, i < n - 2, dtype) for i, (wt, b) in enumerate(lins[1:])]
        self.dtype = dtype
        self.sigma_scale: torch.Tensor | None = None
        self.sigma_floor: torch.Tensor | None = None

    @classmethod
    def try_build_critic(cls, critic: Any, dtype: torch.dtype = torch.float32
                         ) -> FoldedWindowMLP | None:
        """For an `NLLCritic` whose net is such an MLP (else ``None``)."""
        net = getattr(critic, "net", None)
        if net is None or getattr(net, "lstm", 1) is not None or net.training:
            return None
        try:
            from hapticpose.estimation.critic.nll import SIGMA_FLOOR

            out = cls(net, dtype)
            out.sigma_scale = torch.as_tensor(
                np.asarray(critic.err_scale) * np.asarray(critic.calibration), dtype=torch.float32)
            out.sigma_floor = torch.as_tensor(SIGMA_FLOOR, dtype=torch.float32)
            return out
        except (AttributeError, TypeError, ValueError, IndexError):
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


class DenseDeltaEnsemble:
    """The MLP transition ensemble evaluated as one wide network over its members.

    `MLPTransition.torch_predict` runs E member chains (about 20 small ops each); at
    B = 1000 the op overhead and the memory traffic, not the arithmetic, dominate a rollout. Here
    the members' first layers sit side by side (one (in, E·H) product on the shared input), the
    later layers are block-diagonal, so activations stay one (B, E·H) array in ``dtype`` from the
    first layer to the last, and every Linear + ReLU is one `DenseLayer` call (oneDNN's fused op on
    prepacked bf16 weights). Block-diagonal layers do E times the arithmetic of the members'
    own, which AMX absorbs (cheaper than per-member batched matmuls with their transposes and
    casts). Where the matmuls are the cost — float32, or bf16 without native bf16 matmuls — the
    members run as batched matmuls instead (``layout="members"``: one ``baddbmm`` per layer over
    (E, B, H) activations, 1/E of the block-diagonal multiply-adds). For the mean alone, the
    member average is folded into the last layer. The combination is `MLPTransition.torch_predict`'s
    (mean of member means; mean member variance plus the members' spread); built only when the
    ensemble is a `DeltaEnsemble` with 6 means and 6 log-variances; `tests/control` checks it
    against ``torch_predict``.

    The input map (history differences, column selection, standardisation) is one float32
    affine map (`_input_map`) before the cast to ``dtype``.
    """

    _STATS = ("diff_mean", "diff_scale", "cur_mean", "cur_scale", "act_mean", "act_scale")

    #: Member layouts: block-diagonal wide layers, or batched per-member matmuls.
    LAYOUTS = ("block", "members")

    def __init__(self, transition: Any, dtype: torch.dtype = torch.float32,
                 layout: str | None = None):
        """Build the dense form of an MLP transition ensemble.

        Args:
            transition: an `MLPTransition`.
            dtype: working dtype.
            layout: one of `LAYOUTS` (``None``: ``block`` where the dense layers run oneDNN's
                fused bf16 op, else ``members``).
        """
        from hapticpose.estimation.inference.dense import DenseLayer, block_diagonal

        net = transition.net
        if type(net).__name__ != "DeltaEnsemble" or len(net.head.layers) < 2:
            raise TypeError("an MLP delta ensemble with at least one hidden layer is needed")
        self.columns = net.input.columns
        self.stats = {k: getattr(net.input, k).float() for k in self._STATS}
        self.delta_scale = torch.as_tensor(np.asarray(transition.delta_scale), dtype=torch.float32)
        self.dtype = dtype
        self.n_members = int(net.members)
        # member i's layer j as ((in, out) weight, (out,) bias): slices of the batched weights
        lins = [[(layer.weight[i].detach().float(), layer.bias[i, 0].detach().float())
                 for layer in net.head.layers] for i in range(self.n_members)]
        depth = len(lins[0])
        w = lambda lin: lin[0]                             # noqa: E731  (in, out)
        b = lambda lin: lin[1]                             # noqa: E731
        last = [g[-1] for g in lins]
        if int(last[0][0].shape[1]) != 12:
            raise TypeError("the members must output 6 means and 6 log-variances")
        if layout is not None and layout not in self.LAYOUTS:
            raise ValueError(f"layout must be one of {self.LAYOUTS}, got {layout!r}")
        self._input_maps: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}
        # the members' first layers side by side; whether it runs fused picks the layout
        self.layers = [DenseLayer(torch.cat([w(g[0]) for g in lins], 1),
                                  torch.cat([b(g[0]) for g in lins]), True, dtype)]
        self.layout = layout or ("block" if self.layers[0].fused else "members")
        if self.layout == "members":
            # hidden layer j as ((E, in, out) weights, (E, 1, out) biases) in ``dtype``
            self._member_layers = [
                (torch.stack([w(g[j]) for g in lins]).to(dtype).contiguous(),
                 torch.stack([b(g[j]) for g in lins])[:, None, :].to(dtype).contiguous())
                for j in range(depth - 1)]
            # the 12-wide output layer as the transposed product (`dense.NARROW_OUT`):
            # (E, 12, H) weights, (E, 12, 1) biases
            self._last_t = (torch.stack([w(lin).T for lin in last]).to(dtype).contiguous(),
                            torch.stack([b(lin) for lin in last])[:, :, None].to(dtype)
                            .contiguous())
            return
        for j in range(1, depth - 1):
            self.layers.append(DenseLayer(block_diagonal([w(g[j]) for g in lins]),
                                          torch.cat([b(g[j]) for g in lins]), True, dtype))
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

    def _input_map(self, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(offset, A_h, A_a)``: the standardised input is ``offset + h·A_h + a·A_a``.

        The network reads ``[(Δh of k diffs), h_t, a]`` standardised, with h the selected columns
        of the (k+1, 6) history. Differences, column selection and standardisation are all
        linear, so they fold into one float32 (6(k+1), n_in) matrix on the flattened history
        (unused columns get zero rows): 2 ``addmm`` instead of ~8 ops (select, subtract,
        concatenate, standardise).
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
    def try_build(cls, transition: Any, dtype: torch.dtype = torch.float32,
                  layout: str | None = None) -> DenseDeltaEnsemble | None:
        """The fused ensemble, or ``None`` when ``transition`` is not an MLP ensemble like that."""
        if layout is not None and layout not in cls.LAYOUTS:
            raise ValueError(f"layout must be one of {cls.LAYOUTS}, got {layout!r}")
        net = getattr(transition, "net", None)
        if net is None or not hasattr(transition, "delta_scale") or net.training:
            return None
        try:
            return cls(transition, dtype, layout)
        except (AttributeError, TypeError, ValueError):
            return None

    def __call__(self, history: torch.Tensor, action: torch.Tensor, with_var: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, k+1, 6), (B, 2) → (mean (B, 6), var (B, 6) or ``None``) float32.

        The member spread is written out as E[m²] − E[m]² over the member means (``Tensor.var``
        over the short member dimension is slow); in float32 on outputs of order one this loses
        ~1e-7 of the variance.
        """
        with torch.no_grad():
            b = history.shape[0]
            offset, a_h, a_a = self._input_map(history.shape[1] - 1)
            x = torch.addmm(offset, history.float().reshape(b, -1), a_h)
            x = torch.addmm(x, action.float(), a_a).to(self.dtype)
            if self.layout == "members":
                return self._members(x, with_var)
            for layer in self.layers:
                x = layer(x)
            if not with_var:
                return self.out_mean(x).float() * self.delta_scale, None
            out = self.out_both(x).float()
            e6 = 6 * self.n_members
            means = out[:, :e6]
            # exp over the whole contiguous output: faster than on the strided log-variance half
            member_var = torch.exp(out)[:, e6:]
            mean = means @ self._average_s
            second = torch.addcmul(member_var, means, means) @ self._average_s2
            return mean, torch.addcmul(second, mean, mean, value=-1.0)

    def _members(self, x: torch.Tensor, with_var: bool
                 ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The members as batched matmuls on the standardised (B, n_in) input (``dtype``)."""
        h = x.expand(self.n_members, *x.shape)                   # (E, B, n_in), no copy
        for weight, bias in self._member_layers:
            h = torch.baddbmm(bias, h, weight).relu_()
        weight_t, bias_t = self._last_t
        # the member combination in the product's (E, 12, B) layout: means and variances of
        # a member are rows, so the reductions over E run along contiguous memory
        out = torch.baddbmm(bias_t, weight_t, h.transpose(1, 2)).float()
        means = out[:, :6]                                       # (E, 6, B)
        mean = means.mean(0).T * self.delta_scale                # (B, 6), a transposed view
        if not with_var:
            return mean, None
        second = torch.addcmul(torch.exp(out[:, 6:]), means, means).mean(0).T \
            * self.delta_scale ** 2
        return mean, torch.addcmul(second, mean, mean, value=-1.0)
