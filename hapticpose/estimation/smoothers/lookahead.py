"""The batch smoother with a bounded look-ahead: row t estimated from the rows up to t + L.

Where the fusion model is right, more future can only help, and the whole episode (the GTSAM
batch smoother) is best. Where it is wrong at long range — the odometry's error and Γ's slowly
varying error are more persistent than the graph assumes — rows far ahead pull an estimate away
from the truth, and a smoother that looks ahead a bounded horizon beats both the filter and the
whole-episode smoother (``benchmarks/smoother_horizon.py`` measures it). The calibration fits the
horizon on the set's validation role (`FusionConfig.lookahead_s`).

The marginals are the exact linear-Gaussian ones of the fusion model, per axis (the critic's and
the motion prior's covariances are diagonal, so the axes decouple), computed by the calibration's
Kalman / fixed-lag recursions (`hapticpose.estimation.calibration_surrogate.kalman_rows`) on the
episode's prepared arrays. The robust kernel of the graph is not applied here: the gate
(`hapticpose.estimation.gating`) has already turned glitches into missing rows.
"""

from __future__ import annotations

import warnings

import numpy as np

from hapticpose.data.episode import wrap_angle
from hapticpose.estimation.calibration_surrogate import StackedArrays, axis_rows, kalman_rows
from hapticpose.estimation.fusion import EpisodeArrays, FusionConfig

_TINY_SHARE = 1e-6


def lookahead_steps(arrays: EpisodeArrays, lookahead_s: float) -> int:
    """The look-ahead in rows of this episode's nominal step."""
    return max(0, int(round(float(lookahead_s) / float(arrays.dt_s))))


def is_axis_separable(arrays: EpisodeArrays) -> bool:
    """Whether every critic and motion covariance is diagonal (the axes decouple exactly)."""
    def diagonal(cov: np.ndarray) -> bool:
        off = cov.copy()
        idx = np.arange(3)
        off[..., idx, idx] = 0.0
        return bool(np.all(off == 0.0))

    return diagonal(arrays.R) and diagonal(arrays.Q)


def episode_rows(arrays: EpisodeArrays, fusion: FusionConfig, glance: np.ndarray | None,
                 glance_cov: np.ndarray | None = None) -> StackedArrays:
    """One episode's prepared (scaled) arrays as the three per-axis rows of `kalman_rows`.

    Args:
        arrays: the episode's prepared arrays (T rows, θ of ``z`` unwrapped).
        fusion: the fusion config (its glance σ).
        glance: (3,) prior on row 0, θ on the branch of the measurements, or None.
        glance_cov: (3, 3) its covariance (None: the fusion's glance σ²; only the diagonal is
            read).
    """
    T = len(arrays)
    rows, first = axis_rows(arrays)
    has_glance = glance is not None
    return StackedArrays(
        **rows, truth=np.zeros((3, T)),
        valid=np.ones((3, T), dtype=bool), axis=np.arange(3),
        glance=np.full(3, has_glance), glance_value=(np.asarray(glance, dtype=np.float64)
                                                     if has_glance else np.zeros(3)),
        glance_var=np.diag(fusion.prior_cov(glance_cov)).copy(),
        first=np.full(3, first), episode=np.zeros(3, dtype=np.int64))


def lookahead_smooth(arrays: EpisodeArrays, fusion: FusionConfig, glance: np.ndarray | None,
                     glance_cov: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray] | None:
    """Smooth with the look-ahead of ``fusion`` (`FusionConfig.lookahead_s`).

    Args:
        arrays: the episode's prepared arrays.
        fusion: the smoother's fusion config (``lookahead_s`` set).
        glance: (3,) prior on row 0 with θ on the measurements' branch, or None.
        glance_cov: (3, 3) its covariance (None: the fusion's glance σ²).

    Returns:
        ``(mean (T, 3) θ wrapped, cov (T, 3, 3) diagonal)``, or None when a covariance is not
        diagonal (the caller then smooths the whole episode in the graph, with a warning).
    """
    if fusion.lookahead_s is None:
        raise ValueError("lookahead_smooth needs fusion.lookahead_s")
    if not is_axis_separable(arrays):
        warnings.warn("look-ahead smoothing needs diagonal critic and motion covariances: "
                      "smoothing the whole episode instead", UserWarning, stacklevel=3)
        return None
    rho = np.broadcast_to(np.asarray(fusion.bias.fraction, dtype=np.float64), (3,))
    rho_c = np.broadcast_to(np.asarray(fusion.bias.constant_fraction, dtype=np.float64), (3,))
    tau = np.broadcast_to(np.asarray(fusion.bias.tau_s, dtype=np.float64), (3,))
    # the arrays are already scaled: unit measurement and motion factors
    # a share of 0 would leave a state of zero variance (a singular RTS gain): a tiny one
    params = np.stack([np.ones(3), np.ones(3), np.maximum(rho, _TINY_SHARE),
                       np.maximum(rho_c, _TINY_SHARE), tau], axis=1)
    rows = episode_rows(arrays, fusion, glance, glance_cov)
    mean, var, _, _ = kalman_rows(rows, params[None], smooth=True,
                                  lookahead=lookahead_steps(arrays, fusion.lookahead_s))
    out = mean[0].T.copy()                                         # (T, 3)
    out[:, 2] = wrap_angle(out[:, 2])
    cov = np.zeros((len(arrays), 3, 3))
    idx = np.arange(3)
    cov[:, idx, idx] = var[0].T
    return out, cov
