"""Finite-difference linearisations of Γ about the current window, for the MPC controllers."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hapticpose.control.rollout import RolloutModel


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
        the (B, 6w) × (6w, 3) form is much slower.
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

