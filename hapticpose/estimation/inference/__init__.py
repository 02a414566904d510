"""The one place a trained network becomes its fast, gradient-free form.

`to_inference` derives from a natively batched training module (`WindowEnsemble`,
`DeltaEnsemble`, `LSTMDeltaEnsemble`) the forms the estimators and controllers run:

* `window.WindowInference` — Γ / critic: the members in numpy float32 up to `FUSED_MAX_BATCH`
  rows (`small`: a filter's batch 1), the fused block-diagonal members for small torch
  batches, the member loop and chunked float32 / bfloat16 for large ones;
* `delta.DeltaInference` — transition / motion prior: member outputs, in numpy at small batches;
* `dense_forms` — the rollout's dense forms on `dense.DenseLayer` (oneDNN's fused bf16 linear
  on prepacked weights): `FoldedWindowMLP` (critic), `DenseDeltaEnsemble` (transition).

The derived forms hold copies of the weights; `to_inference` re-derives when any parameter or
buffer of the module changed in place (its tensors' version counters: optimiser steps,
``load_state_dict``); after replacing a module's tensors (``.to()``, assignment) call `forget`.
Which dtype pays is decided in `cpu` (bf16 only with native bf16 matmuls). Every form is checked
against the training module's forward in ``tests/estimation/test_inference.py``.
"""

from __future__ import annotations

import weakref
from typing import Any

from torch import nn

from hapticpose.estimation.inference.cpu import native_bf16, resolve_dtype
from hapticpose.estimation.inference.window import BF16_CHUNK, FUSED_MAX_BATCH

__all__ = ["BF16_CHUNK", "FUSED_MAX_BATCH", "forget", "native_bf16", "resolve_dtype",
           "run_batched", "to_inference"]

_FORMS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _fresh(entry: tuple, module: nn.Module) -> bool:
    """Whether a cached form still matches ``module`` (no tensor changed in place since)."""
    tensors, versions, _ = entry
    return all(t._version == v for t, v in zip(tensors, versions, strict=True))


def to_inference(module: nn.Module) -> Any:
    """The gradient-free form of a trained network (cached while its weights are unchanged).

    Args:
        module: a `WindowEnsemble`, `DeltaEnsemble` or `LSTMDeltaEnsemble` in eval mode.

    Raises:
        TypeError: another module, or one in training mode.
    """
    if module.training:
        raise TypeError("to_inference needs a module in eval mode")
    cached = _FORMS.get(module)
    if cached is not None and _fresh(cached, module):
        return cached[2]
    kind = type(module).__name__
    if kind == "WindowEnsemble":
        from hapticpose.estimation.inference.window import WindowInference

        form = WindowInference(module)
    elif kind in ("DeltaEnsemble", "LSTMDeltaEnsemble"):
        from hapticpose.estimation.inference.delta import DeltaInference

        form = DeltaInference(module)
    else:
        raise TypeError(f"no inference form for {kind}")
    tensors = list(module.state_dict(keep_vars=True).values())
    _FORMS[module] = (tensors, [t._version for t in tensors], form)
    return form


def forget(module: nn.Module) -> None:
    """Drop ``module``'s cached form (the next `to_inference` derives it again)."""
    _FORMS.pop(module, None)


def run_batched(net: nn.Module, window: Any, extra: Any = None, chunk: int = 16384,
                precision: str = "float32") -> Any:
    """`WindowInference.run` of ``net``'s derived form: (N, w, 6) [+ (N, e)] → (N, out) float64."""
    return to_inference(net).run(window, extra, chunk, precision)
