"""Pure cost functions of the goal-reaching controllers, and thin classes that hold their weights.

Positions are in mm, covariances in mm². Shapes: ``position`` (m, H, 2) predicted object positions,
``sigma`` (m, H, 3) critic σ (mm, mm, rad), ``cov`` (m, H, 2, 2) predicted position covariance;
every cost returns (m,) — one value per action sequence, summed over the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

#: χ²(2 dof) 95% quantile: the 95% region of a 2-D Gaussian is d^T Σ^-1 d ≤ this.
CHI2_2DOF_95 = 5.991464547107979


def _check(position: torch.Tensor, goal: torch.Tensor) -> None:
    if position.ndim != 3 or position.shape[2] != 2:
        raise ValueError(f"position must have shape (m, H, 2), got {tuple(position.shape)}")
    if goal.shape != (2,):
        raise ValueError(f"goal must have shape (2,), got {tuple(goal.shape)}")


def critic_cost(sigma: torch.Tensor) -> torch.Tensor:
    """C(x): the critic's expected squared position error σ_x² + σ_y² (mm²), (m, H, 3) → (m, H).

    The paper's critic predicts the observation error; we use its square so that both MPC-Critic
    terms are in mm² and w1/w2 = 0.8/0.2 weigh like quantities.
    """
    return sigma[..., 0] ** 2 + sigma[..., 1] ** 2


def shooting_cost(position: torch.Tensor, sigma: torch.Tensor, goal: torch.Tensor,
                  w1: float, w2: float) -> torch.Tensor:
    """The paper's MPC(-Critic) cost J = Σ_τ [w1 ‖p_τ − p_g‖² + w2 C(x_τ)], (m,).

    Args:
        position: (m, H, 2) predicted positions (Γ, corrected by the belief).
        sigma: (m, H, 3) critic σ at the predicted states (ignored when ``w2 == 0``).
        goal: (2,) goal in mm.
        w1: weight of the squared goal distance (1 for MPC, 0.8 for MPC-Critic).
        w2: weight of the critic term (0 for MPC, 0.2 for MPC-Critic).
    """
    _check(position, goal)
    dist2 = ((position - goal) ** 2).sum(-1)
    cost = w1 * dist2
    if w2 != 0.0:
        cost = cost + w2 * critic_cost(sigma)
    return cost.sum(-1)


def fused_position_entries(p: torch.Tensor, q: torch.Tensor, s: torch.Tensor,
                           var_x: torch.Tensor, var_y: torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entries ``(c00, c01, c11)`` of (P⁻¹ + R⁻¹)⁻¹ = P − P(P+R)⁻¹P, P = [[p, q], [q, s]].

    All arguments have one shape (any); R = diag(var_x, var_y). Written out entry by entry
    (cheaper than batched 2 × 2 matmuls over the m × H predictions).
    """
    a = p + var_x
    d = s + var_y
    inv_det = 1.0 / torch.clamp(a * d - q * q, min=1e-12)
    # M = (P + R)⁻¹ P, then P − P M (symmetric).
    m00 = (d * p - q * q) * inv_det
    m01 = (d * q - q * s) * inv_det
    m10 = (a * q - q * p) * inv_det
    m11 = (a * s - q * q) * inv_det
    return p - (p * m00 + q * m10), q - (p * m01 + q * m11), s - (q * m01 + s * m11)


def fused_position_cov(prior: torch.Tensor, measurement_var: torch.Tensor) -> torch.Tensor:
    """Posterior position covariance after fusing a measurement: (P⁻¹ + R⁻¹)⁻¹ = P − P(P+R)⁻¹P.

    Args:
        prior: (..., 2, 2) predicted covariance P (belief plus transition uncertainty),
            symmetric (only its upper triangle is read).
        measurement_var: (..., 2) diagonal of the critic's R (σ_x², σ_y²).

    Returns:
        (..., 2, 2) covariance (`fused_position_entries` stacked).
    """
    c00, c01, c11 = fused_position_entries(prior[..., 0, 0], prior[..., 0, 1], prior[..., 1, 1],
                                           measurement_var[..., 0], measurement_var[..., 1])
    return torch.stack([torch.stack([c00, c01], -1), torch.stack([c01, c11], -1)], -2)


def expected_cost(position: torch.Tensor, cov: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """MPC-cov's expected cost E‖p − p_g‖² = Σ_τ [‖μ_τ − p_g‖² + tr Σ_τ], (m,)."""
    _check(position, goal)
    if cov.shape != position.shape + (2,):
        raise ValueError(f"cov must have shape {tuple(position.shape) + (2,)}, "
                         f"got {tuple(cov.shape)}")
    return _expected_from_diagonal(position, cov[..., 0, 0], cov[..., 1, 1], goal)


def _expected_from_diagonal(position: torch.Tensor, var_x: torch.Tensor, var_y: torch.Tensor,
                            goal: torch.Tensor) -> torch.Tensor:
    """Σ_τ [‖μ_τ − p_g‖² + Σ_xx + Σ_yy], (m,), from the covariance's (m, H) diagonal."""
    return (((position - goal) ** 2).sum(-1) + var_x + var_y).sum(-1)


def support_penalty(features: torch.Tensor, low: torch.Tensor, high: torch.Tensor,
                    weight_mm2: float) -> torch.Tensor:
    """Cost of predicted features leaving the band the logged data held the object in, (m,).

    ``weight_mm2 · Σ_τ Σ_j (excess_τj / width_j)²`` where ``excess`` is how far feature j is
    outside [low_j, high_j] and ``width = high − low``: leaving the band by 10% of its width costs
    ``weight_mm2 / 100`` mm², like a goal distance. Columns with ``low = −inf, high = inf`` are
    free.

    Args:
        features: (m, H, 6) predicted features.
        low: (6,) lower edge (e.g. the 2% quantile of the loads in held rows).
        high: (6,) upper edge.
        weight_mm2: weight.
    """
    # only the bounded columns (the loads), the excess written as |f − clamp(f, low, high)|
    cols = torch.nonzero(torch.isfinite(low) | torch.isfinite(high)).flatten()
    if len(cols) == 0:
        return torch.zeros(features.shape[0], dtype=features.dtype)
    lo, hi = low[cols], high[cols]
    span = hi - lo
    inv_width = 1.0 / torch.where(torch.isfinite(span), span, torch.ones_like(span))
    f = features.index_select(-1, cols)
    # an infinite prediction is not penalised (as an unbounded column is not)
    excess = torch.nan_to_num((f - torch.clamp(f, lo, hi)).abs_(), posinf=0.0, neginf=0.0)
    return weight_mm2 * (excess.mul_(inv_width).square_()).sum((-2, -1))


def region95_radius_mm(cov_position: np.ndarray) -> float:
    """Radius (mm) of the smallest disc about the mean holding the 95% ellipse of a (2, 2) cov."""
    cov_position = np.asarray(cov_position, dtype=np.float64)
    if cov_position.shape != (2, 2):
        raise ValueError(f"cov_position must have shape (2, 2), got {cov_position.shape}")
    lam = float(np.linalg.eigvalsh(0.5 * (cov_position + cov_position.T))[-1])
    return float(np.sqrt(CHI2_2DOF_95 * max(lam, 0.0)))


def region95_inside(mean: np.ndarray, cov: np.ndarray, goal_mm: np.ndarray,
                    tolerance_mm: float) -> bool:
    """Whether the belief's 95% position region lies inside the goal disc of ``tolerance_mm``.

    Args:
        mean: (3,) pose mean; only x, y are used.
        cov: (3, 3) pose covariance.
        goal_mm: (2,) goal.
        tolerance_mm: goal radius (4 mm: the success criterion).
    """
    d = float(np.hypot(*(np.asarray(mean)[:2] - np.asarray(goal_mm))))
    return d + region95_radius_mm(np.asarray(cov)[:2, :2]) <= tolerance_mm


@dataclass(frozen=True)
class ShootingCost:
    """`shooting_cost` with weights: MPC is ``ShootingCost(1, 0)``, MPC-Critic ``(0.8, 0.2)``."""

    w1: float = 1.0
    w2: float = 0.0

    @property
    def uses_critic(self) -> bool:
        """Whether the critic must be evaluated on the predicted states."""
        return self.w2 != 0.0

    def __call__(self, position: torch.Tensor, sigma: torch.Tensor, goal: torch.Tensor
                 ) -> torch.Tensor:
        """Evaluate the cost, (m,)."""
        return shooting_cost(position, sigma, goal, self.w1, self.w2)


@dataclass(frozen=True)
class ExpectedPositionCost:
    """`expected_cost` after fusing the critic's R into the predicted covariance (MPC-cov)."""

    use_critic: bool = True

    def __call__(self, position: torch.Tensor, prior_cov: torch.Tensor, sigma: torch.Tensor,
                 goal: torch.Tensor) -> torch.Tensor:
        """Evaluate the cost, (m,)."""
        cov = fused_position_cov(prior_cov, sigma[..., :2] ** 2) if self.use_critic else prior_cov
        return expected_cost(position, cov, goal)

    def from_entries(self, position: torch.Tensor, prior_entries: torch.Tensor,
                     sigma: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The same cost from the prior's (3, m, H) entries ``[P00, P01, P11]``, (m,).

        Only the trace of the fused covariance enters the cost, and three contiguous (m, H)
        planes avoid the strided (m, H, 2, 2) reads and stacks of `__call__`. `tests/control`
        checks that both agree.
        """
        _check(position, goal)
        if prior_entries.shape != (3,) + tuple(position.shape[:2]):
            raise ValueError(f"prior_entries must have shape (3, m, H), got "
                             f"{tuple(prior_entries.shape)}")
        p, q, s = prior_entries
        if self.use_critic:
            var = sigma[..., :2] ** 2
            c00, _, c11 = fused_position_entries(p, q, s, var[..., 0], var[..., 1])
        else:
            c00, c11 = p, s
        return _expected_from_diagonal(position, c00, c11, goal)
