"""The boundary check of every learned model's inputs."""

from __future__ import annotations

import numpy as np

from hapticpose.errors import HapticposeError


class ModelInputError(HapticposeError, ValueError):
    """An array handed to a learned model has the wrong shape or is not finite."""


def check_array(name: str, value: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    """Return ``value`` as float64 after checking its shape (``None`` = any) and finiteness.

    Raises:
        ModelInputError: wrong number of dimensions, wrong size, or a non-finite value.
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != len(shape) or any(s is not None and s != a
                                     for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ModelInputError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ModelInputError(f"{name} has a non-finite value")
    return arr
