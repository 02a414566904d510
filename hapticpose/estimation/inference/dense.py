"""Dense layers for the rollout hot path: oneDNN's fused linear + ReLU on prepacked bf16 weights.

A rollout calls the transition ensemble H times on m = 1,000 rows. At that size, with bfloat16
on AMX, the matmuls are cheap and what costs is the memory traffic around them (a separate ReLU
pass, dtype conversions, transposes for batched member matmuls). `DenseLayer` keeps activations
in the working dtype from the first layer to the last and, for bf16, runs
``torch.ops.mkldnn._linear_pointwise`` (the op torch's own inductor emits for CPU linear + ReLU)
on a weight reordered once into oneDNN's blocked layout, where the CPU has native bf16 matmuls.
Elsewhere, or where that op is missing (another torch build), it falls back to ``addmm`` +
``relu_`` (the same numbers up to the output rounding).

Shapes: ``x (B, in) → (B, out)``; weights are given as ``(in, out)``. An output of at most
`NARROW_OUT` columns is returned as a transposed view (not contiguous).
"""

from __future__ import annotations

import torch

#: Widest output a float32 product is computed transposed for: BLAS kernels tile the output
#: columns in register-wide blocks, so a product with a few output columns leaves most lanes
#: idle, while its transpose, ``(wᵀ xᵀ)ᵀ``, tiles the batch (a critic's 3 outputs over 10,000
#: rows: 4× faster on an AVX2 core).
NARROW_OUT = 16


def _fused_op():  # noqa: ANN202
    """The oneDNN linear + pointwise op, or ``None`` when this torch build lacks it."""
    if not torch.backends.mkldnn.is_available():
        return None
    ops = getattr(torch.ops, "mkldnn", None)
    try:
        return ops._linear_pointwise, ops._reorder_linear_weight
    except (AttributeError, RuntimeError):
        return None


class DenseLayer:
    """``act(x @ w + b)`` in one dtype, ReLU fused for bf16 when the oneDNN op is available.

    Args:
        weight: (in, out) float weights.
        bias: (out,) float bias.
        relu: apply ReLU after the affine map.
        dtype: working dtype (``torch.bfloat16`` or ``torch.float32``); inputs must already be in
            it (``__call__`` does not convert, so the caller decides where conversions happen).
        fused: use the oneDNN op when available; ``None`` (default): only where the CPU has
            native bf16 matmuls (`cpu.native_bf16`); False: always ``addmm``.
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, relu: bool,
                 dtype: torch.dtype = torch.bfloat16, fused: bool | None = None):
        if weight.ndim != 2 or bias.shape != (weight.shape[1],):
            raise ValueError(f"weight (in, out) and bias (out,) expected, got "
                             f"{tuple(weight.shape)} and {tuple(bias.shape)}")
        self.in_dim, self.out_dim = int(weight.shape[0]), int(weight.shape[1])
        self.relu = bool(relu)
        self.dtype = dtype
        self.weight = weight.detach().to(dtype).contiguous()             # (in, out)
        self.bias = bias.detach().to(dtype).contiguous()
        self._op = None
        # (out, in) weight and (out, 1) bias of the transposed product, for narrow outputs
        self._narrow = (self.weight.T.contiguous(), self.bias[:, None].contiguous()) \
            if self.out_dim <= NARROW_OUT else None
        if fused is None:
            from hapticpose.estimation.inference.cpu import native_bf16

            fused = native_bf16()
        op = _fused_op() if fused and dtype == torch.bfloat16 else None
        if op is not None:
            linear, reorder = op
            try:
                # oneDNN wants (out, in); the batch-size hint only picks the blocking.
                packed = reorder(self.weight.T.contiguous(), 1000)
                probe = torch.zeros((2, self.in_dim), dtype=dtype)
                linear(probe, packed, self.bias, "relu" if self.relu else "none", [], "")
                self._op, self._packed = linear, packed
            except (RuntimeError, TypeError):
                self._op = None

    @property
    def fused(self) -> bool:
        """Whether the oneDNN path is in use."""
        return self._op is not None

    def __call__(self, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """(B, in) in ``dtype`` → (B, out) in ``dtype``; ``bias`` (out,) replaces the layer's."""
        if x.dtype != self.dtype or x.ndim != 2 or x.shape[1] != self.in_dim:
            raise ValueError(f"DenseLayer expects (B, {self.in_dim}) {self.dtype}, got "
                             f"{tuple(x.shape)} {x.dtype}")
        if bias is None:
            bias = self.bias
        elif bias.shape != (self.out_dim,) or bias.dtype != self.dtype:
            raise ValueError(f"bias must be ({self.out_dim},) {self.dtype}, got "
                             f"{tuple(bias.shape)} {bias.dtype}")
        if self._op is not None:
            return self._op(x, self._packed, bias, "relu" if self.relu else "none", [], "")
        if self._narrow is not None:
            weight_t, bias_col = self._narrow
            if bias is not self.bias:
                bias_col = bias[:, None]
            y = torch.addmm(bias_col, weight_t, x.T).T       # (B, out), a transposed view
        else:
            y = torch.addmm(bias, x, self.weight)
        return y.relu_() if self.relu else y


def block_diagonal(blocks: list[torch.Tensor]) -> torch.Tensor:
    """(E blocks of (in_i, out_i)) → (Σ in_i, Σ out_i) with the blocks on the diagonal."""
    return torch.block_diag(*[b.detach().float() for b in blocks])
