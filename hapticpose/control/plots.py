"""Plots of closed-loop reaches: true path, estimated path with 95% ellipses, goal and tolerance."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hapticpose.control.costs import CHI2_2DOF_95
from hapticpose.control.runner import ReachOutcome
from hapticpose.data.outputs import save_figure


def ellipse_points(mean: np.ndarray, cov: np.ndarray, n: int = 48) -> np.ndarray:
    """(n, 2) points of the 95% ellipse of a 2-D Gaussian with (2,) mean and (2, 2) cov."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    t = np.linspace(0.0, 2.0 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)], 1)
    return mean + (circle * np.sqrt(CHI2_2DOF_95 * np.clip(vals, 0.0, None))) @ vecs.T


def plot_reach(outcome: ReachOutcome, path: Path, title: str = "", every: int = 5) -> Path:
    """Draw one reach to ``path`` (PNG); ellipses every ``every`` steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 5))
    true, est = outcome.true_pose[:, :2], outcome.mean[:, :2]
    ax.plot(true[:, 0], true[:, 1], "k-", lw=1.5, label="true path")
    ax.plot(est[:, 0], est[:, 1], "-", color="tab:blue", lw=1.0, label="estimate")
    for t in range(0, len(est), max(1, every)):
        pts = ellipse_points(est[t], outcome.cov[t, :2, :2])
        ax.plot(pts[:, 0], pts[:, 1], "-", color="tab:blue", lw=0.5, alpha=0.5)
    g = outcome.goal_mm
    ring = np.linspace(0, 2 * np.pi, 64)
    ax.plot(g[0] + outcome.tolerance_mm * np.cos(ring), g[1] + outcome.tolerance_mm * np.sin(ring),
            "g--", lw=1.0, label=f"goal ± {outcome.tolerance_mm:g} mm")
    ax.plot(*g, "g*", ms=12)
    ax.plot(*true[0], "ko", ms=5, label="start")
    ax.plot(*true[-1], "kx", ms=8, label="end")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    verdict = "success" if outcome.success else f"fail ({outcome.end})"
    ax.set_title(f"{title} — {verdict}, error {outcome.goal_error_mm:.1f} mm", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def plot_reaches(outcomes: Sequence[ReachOutcome], directory: Path, prefix: str,
                 limit: int = 8) -> list[Path]:
    """Plot the first ``limit`` reaches as ``DIR/<prefix>_<i>.png``."""
    directory = Path(directory)
    return [plot_reach(o, directory / f"{prefix}_{i:03d}.png", title=f"{prefix} #{i}")
            for i, o in enumerate(outcomes[:limit])]
