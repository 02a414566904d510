"""Covariance-aware MPC (MPC-cov): MPPI on the expected cost ‖μ − p_g‖² + tr Σ_p.

Per control step: perturb a warm-started nominal sequence with Gaussian noise (plus a share of
uniform samples for exploration, the nominal itself and the zero action "hold"), clip to the
bounds, roll out all m × H with the transition model, and score each sequence by the expected
squared distance of the TRUE position from the goal:

    E‖p_τ − p_g‖² = ‖μ_τ − p_g‖² + tr Σ_τ,
    μ_τ = Γ(x̂_τ) + (μ_t − Γ(x_t))                      (belief-shifted Γ prediction)
    P_τ = Σ_t,pos + J Σ_{j≤τ} diag(var_j) Jᵀ            (belief + transition uncertainty through Γ)
    Σ_τ = (P_τ⁻¹ + R_τ⁻¹)⁻¹,  R_τ = diag(critic σ_x², σ_y²) at x̂_τ

(J: Γ's Jacobian w.r.t. the newest feature row at the current state). The nominal is updated with
MPPI weights softmax(−(S − min S)/λ), λ relative to the cost spread.

The reach stops when the estimator's 95% position region lies inside the goal tolerance, or —
when the belief cannot shrink that far — once the mean is near the goal and the expected squared
error of the true position, e_t = ‖μ_t − p_g‖² + tr Σ_t,pos, has stopped improving
(`tuning.expected_error_stalled`): pushing on then only adds the risk of a drop or an overload.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hapticpose.control.costs import ExpectedPositionCost
from hapticpose.control.linearize import observe_jacobian
from hapticpose.control.mpc import ModelPredictiveController, Proposal, SamplingConfig
from hapticpose.control.rollout import RolloutModel, rollout
from hapticpose.control.tuning import StopRule, expected_sq_error_mm2, rule_fires


@dataclass(frozen=True)
class MPCCovConfig(SamplingConfig):
    """MPC-cov (MPPI) settings (and those of `SamplingConfig`).

    Attributes:
        noise_fraction: std of the MPPI perturbation as a fraction of the action range.
        explore_fraction: share of the m samples drawn uniformly within the bounds.
        temperature: λ as a fraction of (median − min) of the step's costs.
        tolerance_mm: goal radius the 95% region must fit in (the 4 mm success criterion).
        region_margin_mm: the region must fit in ``tolerance_mm − region_margin_mm`` (a margin
            for the estimator's own miscalibration; 0 = exactly the criterion). The default 1 mm
            was chosen on goals other than those of the reported figures.
        use_critic: fuse the critic's R_τ into Σ_τ.
        use_transition_var: add the transition model's variance (through Γ's Jacobian).
        stop_mean_mm: the reach also ends once the mean is this close AND the expected squared
            error e_t has not improved by ``min_improvement_mm2`` for ``patience`` steps (an
            estimator that can never be sure enough would otherwise keep pushing the object
            until the step budget or an overload ends the reach).
        patience: steps, see ``stop_mean_mm``.
        min_improvement_mm2: see ``stop_mean_mm``.
    """

    noise_fraction: float = 0.3
    explore_fraction: float = 0.1
    # temperature and stop constants: `benchmarks/tune_mpc_cov.py --combine`'s one choice for
    # sets 7 and 9 on seeds 101-104, stream Γ (README)
    temperature: float = 0.3
    tolerance_mm: float = 4.0
    region_margin_mm: float = 1.0
    use_critic: bool = True
    use_transition_var: bool = True
    stop_mean_mm: float = 1.0
    patience: int = 8
    min_improvement_mm2: float = 0.25

    min_samples = 3

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.explore_fraction <= 1.0:
            raise ValueError("MPCCovConfig: explore_fraction must be in [0, 1]")
        if not self.temperature > 0.0:
            raise ValueError("MPCCovConfig: temperature must be > 0")
        if self.patience < 1 or self.min_improvement_mm2 < 0.0 or self.stop_mean_mm < 0.0:
            raise ValueError("MPCCovConfig: patience must be ≥ 1, min_improvement_mm2 and "
                             "stop_mean_mm ≥ 0")

    @property
    def stop_rule(self) -> StopRule:
        """The stop constants as a `tuning.StopRule` (what `done` applies)."""
        return StopRule(tolerance_mm=self.tolerance_mm, region_margin_mm=self.region_margin_mm,
                        stop_mean_mm=self.stop_mean_mm, patience=self.patience,
                        min_improvement_mm2=self.min_improvement_mm2)


class CovarianceAwareMPC(ModelPredictiveController):
    """MPC-cov: MPPI on the expected cost, stopping on the 95% region or a stalled expected error.

    ``cfg`` is an `MPCCovConfig`; the other arguments are those of `ModelPredictiveController`.
    """

    def __init__(self, model: RolloutModel, cfg: MPCCovConfig, action_low: np.ndarray,
                 action_high: np.ndarray):
        super().__init__(model, action_low, action_high, seed=cfg.seed)
        self.cfg = cfg
        self.cost = ExpectedPositionCost(use_critic=cfg.use_critic)
        self.nominal = torch.zeros((cfg.horizon, 2))
        self._expected_history: list[float] = []
        self._rule = cfg.stop_rule

    def reset(self, goal_mm: np.ndarray, glance: np.ndarray | None = None) -> None:
        """See `Controller.reset`."""
        super().reset(goal_mm, glance)
        self.nominal = torch.clamp(torch.zeros((self.cfg.horizon, 2)), self.low, self.high)
        self._expected_history = []

    def sample(self) -> torch.Tensor:
        """(m, H, 2) candidates: nominal, hold, uniform exploration, perturbed nominal; clipped."""
        m, h = self.cfg.samples, self.cfg.horizon
        span = self.high - self.low
        noise = torch.randn((m, h, 2), generator=self.generator) * (self.cfg.noise_fraction * span)
        actions = self.nominal.unsqueeze(0) + noise
        n_uniform = int(round(self.cfg.explore_fraction * m))
        if n_uniform:
            actions[2:2 + n_uniform] = self.uniform_actions(min(n_uniform, m - 2), h)
        actions[0] = self.nominal
        actions[1] = 0.0
        return torch.maximum(torch.minimum(actions, self.high), self.low)

    def propose(self, buffer: torch.Tensor) -> Proposal:
        """`sample`, rolled out with the transition variance."""
        return self.roll_out(buffer, self.sample())

    def roll_out(self, buffer: torch.Tensor, actions: torch.Tensor) -> Proposal:
        """Given (m, H, 2) sequences rolled out from the (L, 6) ``buffer``."""
        lin = self.linearize(buffer, self.cfg.gamma_mode)
        res = rollout(self.model, buffer, actions, self.glance, with_critic=self.cfg.use_critic,
                      with_var=self.cfg.use_transition_var, linear_gamma=lin,
                      stream_gamma=self.gamma_mode == "stream")
        return Proposal(buffer, actions, lin, res)

    def score(self, proposal: Proposal, mean: np.ndarray, cov: np.ndarray) -> torch.Tensor:
        """(m,) expected cost of each sequence of ``proposal`` under the belief."""
        buffer, actions, lin, res = (proposal.buffer, proposal.actions, proposal.linear_gamma,
                                     proposal.result)
        position = res.pose[..., :2] + self.position_shift(buffer, mean, True, lin)
        m, h = actions.shape[:2]
        belief = torch.as_tensor(np.asarray([cov[0, 0], cov[0, 1], cov[1, 1]], np.float32))
        # the prior's entries [P00, P01, P11] as (3, m, H) planes (see `from_entries`)
        prior = belief[:, None, None].expand(3, m, h)
        # variances accumulate over τ, so the last step is > 0 wherever any is (a tenth of the
        # numbers to scan)
        if self.cfg.use_transition_var and bool((res.feature_var[:, -1] > 0).any()):
            jac = (observe_jacobian(self.model, buffer, self.glance) if lin is None
                   else lin.newest_row)[:2]                                    # (2, 6)
            # J diag(v) Jᵀ for every (m, H) as one (3, 6) × (6, m·H) product, row (i, k) holding
            # J_i ∘ J_k (cheaper than the einsum form).
            outer = torch.stack([jac[0] * jac[0], jac[0] * jac[1], jac[1] * jac[1]])  # (3, 6)
            prior = torch.addmm(belief[:, None], outer, res.feature_var.reshape(m * h, 6).T
                                ).reshape(3, m, h)
        costs = self.cost.from_entries(position, prior, res.sigma, self.goal) + \
            self.band_cost(res.features)
        return self.keep_best(position, costs)

    def act(self, features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """See `Controller.act`."""
        self.check_belief(features, mean, cov)
        proposal = self.take_proposal(features)
        actions = proposal.actions
        costs = self.score(proposal, mean, cov)
        spread = torch.clamp(torch.median(costs) - costs.min(), min=1e-6)
        weights = torch.softmax(-(costs - costs.min()) / (self.cfg.temperature * spread), dim=0)
        # A convex combination of in-bounds sequences stays in bounds.
        self.nominal = (weights[:, None, None] * actions).sum(0)
        action = self.nominal[0].clone()
        self.nominal = torch.cat([self.nominal[1:], self.nominal[-1:]], 0)
        return action.numpy().astype(np.float64)

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        """See `Controller.done` (`tuning.rule_fires` with ``cfg.stop_rule``)."""
        self._expected_history.append(expected_sq_error_mm2(mean, cov, self.goal_mm))
        return rule_fires(self._rule, self._expected_history, mean, cov, self.goal_mm)
