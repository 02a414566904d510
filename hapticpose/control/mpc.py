"""Random-shooting MPC over the learned models: MPC without critic (w1 = 1) and MPC-Critic.

Each control step samples m action sequences of horizon H uniformly within the action bounds,
propagates them with the feature-space transition model (`rollout`), evaluates Γ (and the critic)
on every predicted state and executes the first action of the cheapest sequence (the paper's
MPC-Critic). Γ's output is shifted by the belief: predicted position = Γ(x̂_τ) + (μ_t − Γ(x_t)),
so the controller is driven by the online estimator (whose mean carries what the filter learned
about Γ's slowly varying bias), not by Γ alone.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np
import torch

from hapticpose.control.base import Controller
from hapticpose.control.costs import ShootingCost, support_penalty
from hapticpose.control.feature_buffer import FeatureBuffer
from hapticpose.control.linearize import GammaLinearization, linearize_observe
from hapticpose.control.rollout import RolloutModel, RolloutResult, rollout


@dataclass(frozen=True)
class Proposal:
    """One step's candidate sequences, rolled out (what `prepare` does before the belief).

    Attributes:
        buffer: (L, 6) the feature history they start from.
        actions: (m, H, 2) the sequences.
        linear_gamma: Γ's linearisation about the current window (``None`` for exact Γ).
        result: their `RolloutResult`.
    """

    buffer: torch.Tensor
    actions: torch.Tensor
    linear_gamma: GammaLinearization | None
    result: RolloutResult


@dataclass(frozen=True)
class SamplingConfig:
    """What every sampling MPC is set with (`MPCConfig`, `MPCCovConfig` add their own).

    Attributes:
        samples: m, action sequences per step.
        horizon: H, steps per sequence.
        gamma_mode: ``exact`` runs Γ's network on all m × H predicted windows; ``linear`` uses its
            first-order expansion about the current window (`linearize.linearize_observe`),
            re-taken every control step — far cheaper for an LSTM Γ; ``stream`` uses the model
            set's stateful Γ (`observation.stream`), carried along the reach row by row and
            continued over the H predicted rows (one LSTM cell step each). The critic is exact
            every way.
        seed: seed of the action sampler.
    """

    samples: int = 1000
    horizon: int = 10
    gamma_mode: str = "exact"
    seed: int = 0

    #: the fewest samples the controller works with
    min_samples = 1

    def __post_init__(self) -> None:
        if self.samples < self.min_samples or self.horizon < 1:
            raise ValueError(f"{type(self).__name__}: samples must be ≥ {self.min_samples} and "
                             f"horizon ≥ 1")
        check_gamma_mode(self.gamma_mode)


@dataclass(frozen=True)
class MPCConfig(SamplingConfig):
    """Random-shooting MPC settings (and those of `SamplingConfig`).

    Attributes:
        w1: weight of the squared goal distance.
        w2: weight of the critic's expected squared error.
        goal_epsilon_mm: the reach ends when the believed position is this close to the goal.
        correct_bias: shift Γ predictions by (belief mean − Γ now); False gives the paper's raw Γ.
    """

    w1: float = 1.0
    w2: float = 0.0
    goal_epsilon_mm: float = 2.0
    correct_bias: bool = True


GAMMA_MODES = ("exact", "linear", "stream")


def check_gamma_mode(mode: str) -> None:
    """Raise on an unknown Γ mode (see `SamplingConfig.gamma_mode`)."""
    if mode not in GAMMA_MODES:
        raise ValueError(f"gamma_mode must be one of {GAMMA_MODES}, got {mode!r}")


#: The paper's two random-shooting variants.
MPC_PLAIN = MPCConfig(w1=1.0, w2=0.0)
MPC_CRITIC = MPCConfig(w1=0.8, w2=0.2)


class ModelPredictiveController(Controller):
    """Shared machinery of the MPC controllers: feature buffer, goal, belief shift, bounds.

    Args:
        model: the learned models as a `RolloutModel`.
        action_low: (2,) lower action bound (the hand's).
        action_high: (2,) upper action bound.
        seed: seed of the torch generator (same seed, same calls → same actions).
    """

    def __init__(self, model: RolloutModel, action_low: np.ndarray, action_high: np.ndarray,
                 seed: int = 0):
        self.model = model
        self.low = torch.as_tensor(np.asarray(action_low, dtype=np.float32))
        self.high = torch.as_tensor(np.asarray(action_high, dtype=np.float32))
        if self.low.shape != (2,) or self.high.shape != (2,) or bool((self.low > self.high).any()):
            raise ValueError("action bounds must be (2,) with low ≤ high")
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.buffer = FeatureBuffer(model.buffer_length)
        self.goal = torch.zeros(2)
        self.goal_mm = np.zeros(2)
        self.glance: torch.Tensor | None = None
        #: Optional (low (6,), high (6,), weight mm²): penalise leaving the data's feature band.
        self.feature_band: tuple[torch.Tensor, torch.Tensor, float] | None = None
        #: (H, 2) predicted positions of the last chosen sequence (for plots and tests).
        self.last_plan: np.ndarray | None = None
        self.last_cost: float = float("nan")
        self._prepared: tuple[np.ndarray, Proposal] | None = None
        self._gate = model.row_gate()
        self._last_good: np.ndarray | None = None
        #: Rows of the running reach the gate replaced by the last accepted one.
        self.gated_rows = 0

    def reset(self, goal_mm: np.ndarray, glance: np.ndarray | None = None) -> None:
        """See `Controller.reset`."""
        goal = np.asarray(goal_mm, dtype=np.float64)
        if goal.shape != (2,):
            raise ValueError(f"goal_mm must have shape (2,), got {goal.shape}")
        self.goal_mm = goal
        self.goal = torch.as_tensor(goal, dtype=torch.float32)
        self.glance = None if glance is None else torch.as_tensor(
            np.asarray(glance, dtype=np.float32).reshape(3))
        self.buffer.reset()
        self.last_plan = None
        self._prepared = None
        self._gate.reset()
        self._last_good = None
        self.gated_rows = 0

    def set_feature_band(self, low: np.ndarray, high: np.ndarray, weight_mm2: float) -> None:
        """Add `support_penalty` to the cost (keep predicted loads where the data held it)."""
        self.feature_band = (torch.as_tensor(np.asarray(low, np.float32)),
                             torch.as_tensor(np.asarray(high, np.float32)), float(weight_mm2))

    def band_cost(self, features: torch.Tensor) -> torch.Tensor | float:
        """`support_penalty` of predicted (m, H, 6) features, or 0 without a band."""
        if self.feature_band is None:
            return 0.0
        return support_penalty(features, *self.feature_band)

    def push(self, features: np.ndarray) -> None:
        """Append the newest (6,) feature row.

        The first row of a reach also starts the episode in the models (a start-relative Γ
        takes its inputs relative to it). A row the estimators' gate rejects (non-finite, far
        outside the training envelope, a glitch) is not fed to the models: the last accepted
        row stands in for it (`gating.sanitized`'s rule), so one bad sample cannot reach the
        rollouts or the stream Γ's state; ``gated_rows`` counts them.
        """
        features = np.asarray(features, dtype=np.float64)
        if features.shape != (6,):
            raise ValueError(f"features must have shape (6,), got {features.shape}")
        if self._gate.step(features, None, None).row_bad:
            self.gated_rows += 1
            features = self._last_good if self._last_good is not None else \
                np.where(np.isfinite(features), features, 0.0)
        else:
            self._last_good = features.copy()
        if self.buffer.empty:
            self.model.begin_episode(features)
        if self.gamma_mode == "stream":
            self.model.advance_stream(
                features, None if self.glance is None else self.glance.numpy().astype(np.float64))
        self.buffer.push(features)

    @property
    def gamma_mode(self) -> str:
        """The controller's `SamplingConfig.gamma_mode`."""
        return self.cfg.gamma_mode

    @abc.abstractmethod
    def propose(self, buffer: torch.Tensor) -> Proposal:
        """Sample candidate sequences and roll them out: the step's belief-free work."""

    def prepare(self, features: np.ndarray) -> None:
        """See `Controller.prepare`: push the row and roll out now; `act` then only scores."""
        f = np.array(features, dtype=np.float64)
        self.push(f)                           # checks the (6,) shape
        self._prepared = (f, self.propose(self.buffer.tensor()))

    def take_proposal(self, features: np.ndarray) -> Proposal:
        """The proposal `prepare` made for ``features``, else push them and propose now."""
        prepared, self._prepared = self._prepared, None
        if prepared is not None and np.array_equal(prepared[0], features):
            return prepared[1]
        if prepared is not None:
            raise ValueError("act() got other features than the last prepare()")
        self.push(features)
        return self.propose(self.buffer.tensor())

    def uniform_actions(self, n: int, horizon: int) -> torch.Tensor:
        """(n, H, 2) actions uniform within the bounds."""
        u = torch.rand((n, horizon, 2), generator=self.generator)
        return self.low + u * (self.high - self.low)

    def linearize(self, buffer: torch.Tensor, mode: str) -> GammaLinearization | None:
        """Γ's expansion about the current window when ``mode == "linear"``, else ``None``."""
        return linearize_observe(self.model, buffer, self.glance) if mode == "linear" else None

    def position_shift(self, buffer: torch.Tensor, mean: np.ndarray, correct: bool,
                       linear_gamma: GammaLinearization | None = None) -> torch.Tensor:
        """(2,) added to Γ's predicted positions so that Γ(now) + shift = the belief mean."""
        if not correct:
            return torch.zeros(2)
        if linear_gamma is not None:
            return torch.as_tensor(np.asarray(mean[:2], dtype=np.float32)) - \
                linear_gamma.pose[:2]
        if self.gamma_mode == "stream":
            now = torch.as_tensor(np.asarray(self.model.stream_pose()[:2], dtype=np.float32))
            return torch.as_tensor(np.asarray(mean[:2], dtype=np.float32)) - now
        with torch.inference_mode():
            g = None if self.glance is None else self.glance.reshape(1, 3)
            now = self.model.observe(buffer[-self.model.window:].unsqueeze(0), g)[0, :2]
        return torch.as_tensor(np.asarray(mean[:2], dtype=np.float32)) - now

    def keep_best(self, position: torch.Tensor, costs: torch.Tensor) -> torch.Tensor:
        """Note the cheapest sequence's (H, 2) positions and cost (for plots); returns ``costs``."""
        best = int(torch.argmin(costs))
        self.last_plan = position[best].numpy().astype(np.float64)
        self.last_cost = float(costs[best])
        return costs

    @staticmethod
    def check_belief(features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> None:
        """Shape checks at the boundary."""
        if np.shape(features) != (6,) or np.shape(mean) != (3,) or np.shape(cov) != (3, 3):
            raise ValueError("act expects features (6,), mean (3,), cov (3, 3); got "
                             f"{np.shape(features)}, {np.shape(mean)}, {np.shape(cov)}")


class RandomShootingMPC(ModelPredictiveController):
    """The paper's MPC (``MPC_PLAIN``) and MPC-Critic (``MPC_CRITIC``).

    ``cfg`` is an `MPCConfig` (weights, m, H, ε); the other arguments are those of
    `ModelPredictiveController`.
    """

    def __init__(self, model: RolloutModel, cfg: MPCConfig, action_low: np.ndarray,
                 action_high: np.ndarray):
        super().__init__(model, action_low, action_high, seed=cfg.seed)
        self.cfg = cfg
        self.cost = ShootingCost(cfg.w1, cfg.w2)

    def propose(self, buffer: torch.Tensor) -> Proposal:
        """Uniform sequences, rolled out (Γ / critic on every predicted state)."""
        actions = self.uniform_actions(self.cfg.samples, self.cfg.horizon)
        lin = self.linearize(buffer, self.cfg.gamma_mode)
        res = rollout(self.model, buffer, actions, self.glance, with_critic=self.cost.uses_critic,
                      linear_gamma=lin, stream_gamma=self.gamma_mode == "stream")
        return Proposal(buffer, actions, lin, res)

    def plan(self, proposal: Proposal, mean: np.ndarray) -> torch.Tensor:
        """Score a proposal against the belief mean; returns the (m,) costs."""
        res = proposal.result
        shift = self.position_shift(proposal.buffer, mean, self.cfg.correct_bias,
                                    proposal.linear_gamma)
        position = res.pose[..., :2] + shift
        costs = self.cost(position, res.sigma, self.goal) + self.band_cost(res.features)
        return self.keep_best(position, costs)

    def act(self, features: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """See `Controller.act`."""
        self.check_belief(features, mean, cov)
        proposal = self.take_proposal(features)
        costs = self.plan(proposal, mean)
        return proposal.actions[int(torch.argmin(costs)), 0].numpy().astype(np.float64)

    def done(self, mean: np.ndarray, cov: np.ndarray) -> bool:
        """See `Controller.done`."""
        return bool(np.hypot(*(np.asarray(mean)[:2] - self.goal_mm)) < self.cfg.goal_epsilon_mm)
