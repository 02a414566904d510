"""Per-step graph inputs from an episode's arrays, shared by the batch and fixed-lag smoothers."""

from __future__ import annotations

import numpy as np

from hapticpose.estimation.fusion import EpisodeArrays, FusionConfig, unwrap_near
from hapticpose.factors.error_process import ar1_link_covariances
from hapticpose.factors.noise import symmetric_pd
from hapticpose.factors.pose_factors import StepInputs


def step_inputs(arrays: EpisodeArrays, cfg: FusionConfig) -> list[StepInputs]:
    """One `StepInputs` per row of ``arrays`` (bias split, chain covariances, motion prior)."""
    T = len(arrays)
    const = cfg.bias.enabled and cfg.bias.has_constant
    if cfg.bias.enabled:
        Bc, B, W = cfg.bias.split(arrays.R)
        phi = bias_phis(arrays, cfg)
        link = ar1_link_covariances(B, phi)
        ok = np.isfinite(arrays.z).all(axis=1)
        first = int(np.argmax(ok)) if ok.any() else 0
    else:
        Bc, B, W, phi, link, first = None, None, arrays.R, None, None, 0
    # Condition every covariance of the episode in one batched call, not per factor.
    W, Q = symmetric_pd(W), symmetric_pd(arrays.Q)
    B0 = symmetric_pd(B[0]) if B is not None else None
    if link is not None:
        link = symmetric_pd(link)
    Bc0 = symmetric_pd(Bc[first]) if const else None
    out = []
    for t in range(T):
        out.append(StepInputs(
            z=arrays.z[t], white_cov=W[t],
            bias_prior_cov=B0 if t == 0 else None,
            delta=arrays.delta[t - 1] if t > 0 else None,
            motion_cov=Q[t - 1] if t > 0 else None,
            bias_phi=phi[t - 1] if phi is not None and t > 0 else np.ones(3),
            bias_link_cov=link[t - 1] if link is not None and t > 0 else None,
            constant_prior_cov=Bc0 if t == 0 else None,
            with_constant=const, conditioned=True))
    return out


def bias_phis(arrays: EpisodeArrays, cfg: FusionConfig) -> np.ndarray:
    """(T-1, 3) per-axis AR(1) coefficients of each interval (gaps lower them)."""
    return np.asarray(cfg.bias.phi(arrays.gaps * arrays.dt_s), dtype=np.float64)


def initial_poses(arrays: EpisodeArrays, glance: np.ndarray | None) -> np.ndarray:
    """(T, 3) linearisation point: measurements, gaps bridged by the motion prior."""
    T = len(arrays)
    init = np.zeros((T, 3))
    ok = np.isfinite(arrays.z).all(axis=1)
    prev = glance if glance is not None else (arrays.z[np.argmax(ok)] if ok.any() else np.zeros(3))
    for t in range(T):
        if ok[t]:
            init[t] = arrays.z[t]
        else:
            init[t] = prev + (arrays.delta[t - 1] if t > 0 else 0.0)
        prev = init[t]
    return init


def glance_on_branch(glance: np.ndarray, arrays: EpisodeArrays) -> np.ndarray:
    """The glance with θ on the unwrapped branch of the first available measurement."""
    glance = np.array(glance, dtype=np.float64)
    ok = np.isfinite(arrays.z).all(axis=1)
    if ok.any():
        glance[2] = unwrap_near(glance[2], arrays.z[np.argmax(ok), 2])
    return glance
