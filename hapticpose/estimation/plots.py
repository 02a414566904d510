"""Plots of any `Trajectory` against the true pose: path with 95% ellipses, error/σ over time."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hapticpose.data.episode import Episode, wrap_angle
from hapticpose.data.outputs import save_figure
from hapticpose.estimation.trajectory import Trajectory

#: √χ²(0.95, 2 dof): the 95% ellipse of a 2-D Gaussian is this many σ along its axes.
_ELLIPSE_95 = float(np.sqrt(5.991464547107979))


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)[-120:]


def plot_trajectories(directory: Path, episodes: Sequence[Episode],
                      trajectories: Sequence[Trajectory], label: str, every: int = 25,
                      max_episodes: int = 6) -> list[Path]:
    """Write one PNG per episode (up to ``max_episodes``) into ``directory``.

    Each figure: left, true vs estimated x–y path with the estimate's 95% position ellipse
    every ``every`` steps; right, the per-axis error and ±2σ band over time.

    Returns:
        The written files.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for i, (ep, tr) in enumerate(zip(episodes, trajectories, strict=False)):
        if i >= max_episodes:
            break
        fig = plt.figure(figsize=(12, 6))
        ax = fig.add_subplot(1, 2, 1)
        ax.plot(ep.pose[:, 0], ep.pose[:, 1], "k-", lw=1.5, label="true")
        ax.plot(tr.mean[:, 0], tr.mean[:, 1], "-", color="tab:blue", lw=1, label=label)
        for t in range(0, len(ep), max(every, 1)):
            vals, vecs = np.linalg.eigh(tr.cov[t, :2, :2])
            vals = np.maximum(vals, 0.0)
            angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
            ax.add_patch(Ellipse(tr.mean[t, :2], 2 * _ELLIPSE_95 * np.sqrt(vals[1]),
                                 2 * _ELLIPSE_95 * np.sqrt(vals[0]), angle=angle, fill=False,
                                 color="tab:blue", alpha=0.5, lw=0.8))
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(loc="best")
        ax.set_title(f"{ep.name}\n{label}: path and 95% ellipses every {every} steps",
                     fontsize=8)
        err = tr.mean - ep.pose
        err[:, 2] = np.degrees(wrap_angle(err[:, 2]))
        sig = np.sqrt(np.maximum(np.einsum("tii->ti", tr.cov), 0.0))
        sig[:, 2] = np.degrees(sig[:, 2])
        for k, name in enumerate(("x [mm]", "y [mm]", "θ [deg]")):
            a = fig.add_subplot(3, 2, 2 * k + 2)
            a.fill_between(ep.time, -2 * sig[:, k], 2 * sig[:, k], color="tab:blue", alpha=0.2,
                           label="±2σ")
            a.plot(ep.time, err[:, k], color="tab:red", lw=0.8, label="error")
            a.axhline(0.0, color="k", lw=0.5)
            a.set_ylabel(name)
            if k == 0:
                a.legend(loc="upper right", fontsize=7)
            if k == 2:
                a.set_xlabel("time [s]")
        fig.tight_layout()
        path = directory / f"{i:02d}_{_safe(ep.name)}.png"
        save_figure(fig, path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written
