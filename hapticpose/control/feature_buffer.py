"""`FeatureBuffer`: the running episode's last L feature rows, the controllers' state."""

from __future__ import annotations

import numpy as np
import torch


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
