"""The critic C: haptic features → the observation model's expected error, as a covariance R_t."""

from hapticpose.estimation.critic.nll import NLLCritic, calibration_scale, load_critic

__all__ = ["NLLCritic", "calibration_scale", "load_critic"]
