"""Reference answers for the estimator tests: a synthetic linear-Gaussian pose + bias system with
an exact Kalman filter and RTS smoother (plain numpy, written independently of the estimators)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SIGMA_BIAS = np.array([4.0, 4.0, 0.08])  # mm, mm, rad
MOTION_SIGMA = np.array([0.05, 0.05, 0.001])
STEP_SIGMA = np.array([0.3, 0.3, 0.005])


@dataclass
class Synthetic:
    """One synthetic episode: truth s, measurements z/R, motion prior delta/Q, time."""

    s: np.ndarray
    z: np.ndarray
    R: np.ndarray
    delta: np.ndarray
    Q: np.ndarray
    time: np.ndarray
    phi: float
    fraction: float
    constant_fraction: float = 0.0


def make_synthetic(T: int, rng: np.random.Generator, *, fraction: float = 0.9, tau_s: float = 10.0,
                   dt: float = 0.11, theta0: float = 0.0, constant_fraction: float = 0.0
                   ) -> Synthetic:
    """Pose random walk, AR(1) bias with marginal variance ρ R, a constant bias ρ_c R, white
    noise (1 − ρ − ρ_c) R."""
    steps = rng.normal(0.0, STEP_SIGMA, (T - 1, 3))
    s = np.vstack([np.array([0.0, 0.0, theta0]), theta0 * 0 + np.cumsum(steps, 0) +
                   np.array([0.0, 0.0, theta0])])
    delta = steps + rng.normal(0.0, MOTION_SIGMA, (T - 1, 3))
    Q = np.tile(np.diag(MOTION_SIGMA ** 2), (T - 1, 1, 1))
    phi = float(np.exp(-dt / tau_s))
    total_var = SIGMA_BIAS ** 2 / max(fraction, 1e-9) if fraction > 0 else SIGMA_BIAS ** 2
    bias_sd = np.sqrt(fraction * total_var)
    b = np.zeros((T, 3))
    b[0] = rng.normal(0.0, bias_sd)
    for t in range(1, T):
        b[t] = phi * b[t - 1] + rng.normal(0.0, bias_sd * np.sqrt(1 - phi ** 2))
    white_sd = np.sqrt((1 - fraction - constant_fraction) * total_var)
    kappa = rng.normal(0.0, np.sqrt(constant_fraction * total_var))
    z = s + b + kappa + rng.normal(0.0, white_sd, (T, 3))
    R = np.tile(np.diag(total_var), (T, 1, 1))
    return Synthetic(s=s, z=z, R=R, delta=delta, Q=Q, time=np.arange(T) * dt, phi=phi,
                     fraction=fraction, constant_fraction=constant_fraction)


def kalman_rts(syn: Synthetic, glance: np.ndarray | None = None,
               glance_cov: np.ndarray | None = None,
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact KF and RTS smoother on the state [s, b] (6,) (bias dropped when fraction = 0).

    Returns:
        ``(filter_mean (T,3), filter_cov (T,3,3), smooth_mean (T,3), smooth_cov (T,3,3))`` of s.
    """
    T = syn.z.shape[0]
    rho, phi, rc = syn.fraction, syn.phi, syn.constant_fraction
    nb = 3 if rho > 0 else 0
    nc = 3 if rc > 0 else 0
    n = 3 + nb + nc
    F = np.eye(n)
    if nb:
        F[3:6, 3:6] *= phi
    H = np.hstack([np.eye(3)] * (n // 3))
    x = np.zeros(n)
    P = np.zeros((n, n))
    if glance is None:
        P[:3, :3] = 1e8 * np.eye(3)
    else:
        x[:3] = glance
        P[:3, :3] = glance_cov
    if nb:
        P[3:6, 3:6] = rho * syn.R[0]
    if nc:
        P[6:9, 6:9] = rc * syn.R[0]
    xs_f, Ps_f, xs_p, Ps_p = [], [], [], []
    for t in range(T):
        if t > 0:
            x = F @ x
            x[:3] += syn.delta[t - 1]
            Qf = np.zeros((n, n))
            Qf[:3, :3] = syn.Q[t - 1]
            if nb:
                Qf[3:6, 3:6] = (1 - phi ** 2) * rho * syn.R[t]
            P = F @ P @ F.T + Qf
        xs_p.append(x.copy())
        Ps_p.append(P.copy())
        Rw = (1 - rho - rc) * syn.R[t]
        S = H @ P @ H.T + Rw
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (syn.z[t] - H @ x)
        P = (np.eye(n) - K @ H) @ P
        xs_f.append(x.copy())
        Ps_f.append(P.copy())
    xs_s = [xs_f[-1]]
    Ps_s = [Ps_f[-1]]
    for t in range(T - 2, -1, -1):
        G = Ps_f[t] @ F.T @ np.linalg.inv(Ps_p[t + 1])
        xs_s.insert(0, xs_f[t] + G @ (xs_s[0] - xs_p[t + 1]))
        Ps_s.insert(0, Ps_f[t] + G @ (Ps_s[0] - Ps_p[t + 1]) @ G.T)
    xf = np.array(xs_f)[:, :3]
    Pf = np.array(Ps_f)[:, :3, :3]
    xsm = np.array(xs_s)[:, :3]
    Psm = np.array(Ps_s)[:, :3, :3]
    return xf, Pf, xsm, Psm
