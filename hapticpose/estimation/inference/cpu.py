"""What the CPU computes natively, the one place the fast paths choose their dtype by.

bfloat16 pays only where the CPU has native bf16 matmuls (AVX512-BF16 or AMX): elsewhere bf16
autocast converts every operand and the networks ran slower than in float32, so ``"auto"``
falls back to float32 there. ``HAPTICPOSE_NO_NATIVE_BF16=1`` forces that fallback (tests).
"""

from __future__ import annotations

import functools
import os

import torch

#: Environment variable that makes `native_bf16` report False (forces the float32 fallback).
FORCE_FALLBACK_ENV = "HAPTICPOSE_NO_NATIVE_BF16"


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 matmuls natively (and the fallback is not forced)."""
    if os.environ.get(FORCE_FALLBACK_ENV, "") not in ("", "0"):
        return False
    cpu = getattr(torch, "cpu", None)
    checks = (getattr(cpu, "_is_avx512_bf16_supported", None),
              getattr(cpu, "_is_amx_tile_supported", None))
    try:
        return any(bool(f()) for f in checks if callable(f))
    except RuntimeError:
        return False


def resolve_dtype(dtype: torch.dtype | str | None) -> torch.dtype:
    """``"auto"`` / ``None`` → bf16 where native, else float32; a torch dtype is kept as asked."""
    if dtype is None or dtype == "auto":
        return torch.bfloat16 if native_bf16() else torch.float32
    if dtype in (torch.float32, torch.bfloat16):
        return dtype
    raise ValueError(f"inference dtype must be 'auto', torch.float32 or torch.bfloat16, "
                     f"got {dtype!r}")


@functools.cache
def autocast_bf16_lstm_supported() -> bool:
    """Whether `torch.lstm` runs under CPU bfloat16 autocast here.

    Autocast sends the LSTM to oneDNN's bf16 RNN, which some CPUs (AVX2 without AVX-512) do not
    have: it then fails with "could not create a primitive descriptor". A one-cell probe tells.
    """
    x = torch.zeros((1, 1, 1))
    weights = [torch.zeros((4, 1)), torch.zeros((4, 1)), torch.zeros(4), torch.zeros(4)]
    try:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            torch.lstm(x, (x, x), weights, True, 1, 0.0, False, False, True)
    except RuntimeError:
        return False
    return True


def lstm(x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor], weights: list[torch.Tensor],
         layers: int, dropout: float = 0.0, train: bool = False
         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batch-first `torch.lstm` (flat ``weights``): ``(out (B, T, h), h_n, c_n)``.

    Under bfloat16 autocast on a CPU whose oneDNN has no bf16 LSTM
    (`autocast_bf16_lstm_supported`), the LSTM runs in float32 and its outputs are cast to
    bfloat16, as autocast would have returned them; everywhere else this is `torch.lstm`.
    """
    if torch.is_autocast_enabled("cpu") and \
            torch.get_autocast_dtype("cpu") == torch.bfloat16 and \
            not autocast_bf16_lstm_supported():
        with torch.autocast("cpu", enabled=False):
            out = torch.lstm(x.float(), tuple(s.float() for s in state),
                             [w.float() for w in weights], True, layers, dropout, train,
                             False, True)
        return tuple(t.to(torch.bfloat16) for t in out)  # type: ignore[return-value]
    return torch.lstm(x, state, weights, True, layers, dropout, train, False, True)
