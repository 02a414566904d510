"""The window networks evaluated without gradients: a numpy batch-1 path and chunked batches.

The batch-1 path (an online filter's step) standardises in numpy float32, the same IEEE operations
as torch's, so the same numbers with fewer torch dispatches; large batches run the module in
chunks, optionally under bfloat16 autocast.
"""

from __future__ import annotations

import weakref

import numpy as np
import torch
from torch import nn

from hapticpose.estimation.learned.fitting import to_tensor
from hapticpose.estimation.observation.nets import (
    EnsembleNet,
    FusedWindowEnsemble,
    WindowNet,
    _standardized_forward,
)


def _numpy_window_forward(net: nn.Module, window: np.ndarray, extra: np.ndarray | None
                          ) -> np.ndarray:
    """``net(to_tensor(window), to_tensor(extra)).double().numpy()`` for eval window networks.

    The standardisation runs in numpy float32: the same IEEE float32 subtract and divide as
    torch's, so the same numbers, but numpy calls instead of torch dispatches (cheaper at batch
    1, where a filter step runs Γ and the critic). Other networks, and training mode, run the
    module.
    """
    target = net._fused_for(window.shape[0]) if isinstance(net, EnsembleNet) else net
    if not isinstance(target, WindowNet | FusedWindowEnsemble) or target.training:
        return net(to_tensor(window), to_tensor(extra)).double().numpy()
    columns, in_mean, in_scale, extra_mean, extra_scale = numpy_buffers(
        target, ("columns", "in_mean", "in_scale", "extra_mean", "extra_scale"))
    x = (window[..., columns].astype(np.float32) - in_mean) / in_scale
    e = None
    if target.extra_dim:
        if extra is None:
            raise ValueError("this network needs its extra input (e.g. the glance)")
        e = torch.from_numpy((np.asarray(extra).astype(np.float32) - extra_mean) / extra_scale)
    # numpy's float32 → float64 cast: exact either way, one torch dispatch fewer than .double()
    return _standardized_forward(target, torch.from_numpy(x), e).numpy().astype(np.float64)


def numpy_buffers(module: nn.Module, names: tuple[str, ...]) -> tuple[np.ndarray, ...]:
    """Views of ``module``'s (CPU) buffers ``names`` as numpy arrays, kept while they are unchanged.

    Reading buffers through ``Tensor.numpy()`` and ``nn.Module.__getattr__`` every filter step
    is measurable. The views share the buffers' memory, so in-place updates
    (``load_state_dict``) show in them; a replaced buffer (``.to()``, assignment) is a new
    tensor and re-makes them. Kept outside the module, so copies and pickles never carry them.
    """
    buffers = module._buffers
    tensors = tuple(buffers[n] for n in names)
    cached = _NUMPY_VIEWS.get(module)
    if cached is None or cached[0] != names or any(
            a is not b for a, b in zip(cached[1], tensors, strict=True)):
        cached = (names, tensors, tuple(t.detach().numpy() for t in tensors))
        _NUMPY_VIEWS[module] = cached
    return cached[2]


_NUMPY_VIEWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


#: Rows per bf16 chunk in `run_batched` (chunks that fit the cache run faster).
BF16_CHUNK = 2048


def run_batched(net: nn.Module, window: np.ndarray, extra: np.ndarray | None = None,
                chunk: int = 16384, precision: str = "float32") -> np.ndarray:
    """Evaluate ``net`` without gradients over (N, w, 6) windows in chunks → (N, out) float64.

    ``precision="bfloat16"`` is the throughput path: bf16 autocast (AMX matmuls, oneDNN's bf16
    LSTM) in chunks of `BF16_CHUNK` rows, at a small distance from the float32 poses
    (``benchmarks/models.py`` prints the rate and the distance of both).
    """
    if precision not in ("float32", "bfloat16"):
        raise ValueError(f"precision must be float32 or bfloat16, got {precision!r}")
    bf16 = precision == "bfloat16"
    if not bf16 and 0 < window.shape[0] <= chunk:  # one chunk, e.g. an online filter's batch 1
        with torch.no_grad():
            return _numpy_window_forward(net, np.asarray(window), extra)
    if bf16:
        chunk = min(chunk, BF16_CHUNK)
    out = []
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for i in range(0, window.shape[0], chunk):
            e = None if extra is None else to_tensor(extra[i:i + chunk])
            out.append(net(to_tensor(window[i:i + chunk]), e).double().numpy())
    if not out:
        return np.zeros((0, net.out_dim))
    return np.concatenate(out, axis=0)

