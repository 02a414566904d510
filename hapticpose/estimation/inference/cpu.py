"""What the CPU computes natively, the one place the fast paths choose their dtype by.

bfloat16 pays only where the CPU has native bf16 matmuls (AVX512-BF16 or AMX): elsewhere bf16
autocast converts every operand and the networks ran slower than in float32, so ``"auto"``
falls back to float32 there. ``HAPTICPOSE_NO_NATIVE_BF16=1`` forces that fallback (tests).
"""

from __future__ import annotations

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
