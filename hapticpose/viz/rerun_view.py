"""The Rerun live view: true and estimated paths, 95 % ellipses, particles, features over time.

``--rerun`` spawns a viewer (or connects to the one already running on the default port) and
streams to it; ``--rerun-save FILE.rrd`` writes a recording that ``rerun FILE.rrd`` opens later.
rerun-sdk is the optional extra ``viz`` (``pip install -e '.[viz]'``) and is imported only here.

Entities (positions in mm, in the hand's plane):

- ``hand/truth/path``, ``hand/estimate/path`` — the whole paths of the current episode or reach.
- ``hand/truth/position``, ``hand/estimate/position`` — the pose at the current row.
- ``hand/estimate/ellipse95`` — the 95 % region of the position (χ², 2 dof) at the current row.
- ``hand/particles`` — a subsample of the particle filter's particles, when it exposes them.
- ``hand/goal``, ``hand/goal/tolerance`` — a reach's goal and its tolerance circle.
- ``features/<q1..F2>``, ``error/position_mm``, ``error/theta_deg`` — scalars over time.

Timelines: ``time`` (seconds; episodes follow each other 1 s apart), ``episode_time`` (each
episode's own clock) and ``row``; reaches use ``step``.
"""

from __future__ import annotations

import functools
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from hapticpose.data.episode import FEATURE_NAMES, wrap_angle
from hapticpose.errors import HapticposeError

INSTALL_HINT = "pip install -e '.[viz]'"
#: χ² quantile of 95 % with 2 degrees of freedom (the position's ellipse).
CHI2_2DOF_95 = 5.991464547107979
#: Pause between consecutive episodes on the ``time`` timeline, seconds.
EPISODE_GAP_S = 1.0


class RerunUnavailableError(HapticposeError):
    """rerun-sdk is not installed, or the viewer could not be reached."""


def require_rerun() -> Any:
    """The ``rerun`` module, or a one-line error saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise RerunUnavailableError(f"the Rerun view needs rerun-sdk: {INSTALL_HINT}") from None
    return rerun


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


_F = TypeVar("_F", bound=Callable[..., Any])


def _viewer_errors(fn: _F) -> _F:
    """The SDK's failures (viewer gone, file unwritable) as one-line `RerunUnavailableError`."""
    @functools.wraps(fn)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (RuntimeError, OSError) as exc:
            raise RerunUnavailableError(f"Rerun view failed ({_first_line(exc)}); without a "
                                        f"display, use --rerun-save FILE.rrd") from None
    return wrapped  # type: ignore[return-value]


def _viewer_on_path() -> None:
    """Let ``spawn`` find the viewer installed beside this Python (a venv not on PATH)."""
    if shutil.which("rerun") is None:
        here = Path(sys.executable).parent
        if (here / "rerun").exists():
            os.environ["PATH"] = f"{here}{os.pathsep}{os.environ.get('PATH', '')}"


def ellipse_polygons(mean: np.ndarray, cov: np.ndarray, points: int = 33) -> np.ndarray:
    """95 % ellipses of 2-D Gaussians as closed polygons.

    Args:
        mean: (T, 2) centres.
        cov: (T, 2, 2) covariances.
        points: vertices per polygon (the first repeated last).

    Returns:
        (T, points, 2).
    """
    vals, vecs = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    t = np.linspace(0.0, 2.0 * np.pi, points)
    circle = np.stack([np.cos(t), np.sin(t)], 1)                       # (P, 2)
    axes = np.sqrt(CHI2_2DOF_95 * np.clip(vals, 0.0, None))            # (T, 2)
    return mean[:, None, :] + np.einsum("pk,tk,tjk->tpj", circle, axes, vecs)


class RerunView:
    """One Rerun recording, streamed to a viewer or saved to an ``.rrd`` file.

    Args:
        name: application id shown in the viewer (e.g. ``hapticpose estimate``).
        spawn: spawn a viewer, or connect to the running one.
        save: write the recording to this ``.rrd`` file instead.

    Raises:
        RerunUnavailableError: rerun-sdk missing, or the viewer could not be started.
    """

    def __init__(self, name: str, *, spawn: bool = False, save: str | Path | None = None):
        rr = require_rerun()
        self.rr = rr
        self.rec = rr.RecordingStream(name.replace(" ", "_"))
        try:
            if save is not None:
                self.rec.save(str(save))
            elif spawn:
                _viewer_on_path()
                self.rec.spawn(connect=True)
        except Exception as exc:  # noqa: BLE001 - the SDK raises plain RuntimeErrors
            raise RerunUnavailableError(f"cannot open the Rerun viewer "
                                        f"({_first_line(exc)})") from None
        self._offset_s = 0.0
        self._episodes = 0

    def _times(self, time_s: np.ndarray, rows: np.ndarray | None = None) -> list[Any]:
        rr = self.rr
        t = np.asarray(time_s, dtype=np.float64)
        rows = np.arange(len(t)) if rows is None else rows
        return [rr.TimeColumn("time", duration=self._offset_s + t),
                rr.TimeColumn("episode_time", duration=t),
                rr.TimeColumn("row", sequence=rows)]

    def _send(self, path: str, indexes: list[Any], columns: Any) -> None:
        self.rr.send_columns(path, indexes=indexes, columns=columns, recording=self.rec)

    def _static_at_start(self, path: str, archetype: Any) -> None:
        # Logged at the episode's first instant: the next episode's replaces it.
        self.rec.set_time("time", duration=self._offset_s)
        self.rec.log(path, archetype)

    @_viewer_errors
    def log_episode(self, label: str, time_s: np.ndarray, features: np.ndarray | None = None,
                    truth: np.ndarray | None = None, mean: np.ndarray | None = None,
                    cov: np.ndarray | None = None,
                    particles: np.ndarray | None = None) -> None:
        """Log one episode (and its estimate), all rows at once.

        Args:
            label: shown in the ``episodes`` text log (source file, estimator).
            time_s: (T,) episode time, s.
            features: (T, 6) ``[q1, q2, L1, L2, F1, F2]``, or ``None``.
            truth: (T, 3) true ``[x_mm, y_mm, θ_rad]`` (NaN rows allowed), or ``None``.
            mean: (T, 3) estimate, or ``None``.
            cov: (T, 3, 3) its covariance (with ``mean``).
            particles: (T, K, 2) particle positions in mm (a subsample), or ``None``.
        """
        rr = self.rr
        t = np.asarray(time_s, dtype=np.float64)
        n = len(t)
        idx = self._times(t)
        self._static_at_start("episodes", rr.TextLog(label))
        if features is not None:
            f = np.asarray(features, dtype=np.float64).reshape(n, 6)
            for k, name in enumerate(FEATURE_NAMES):
                self._send(f"features/{name}", idx, rr.Scalars.columns(scalars=f[:, k]))
        have_truth = truth is not None and np.isfinite(truth).all()
        if have_truth:
            tr = np.asarray(truth, dtype=np.float64)
            self._static_at_start("hand/truth/path", rr.LineStrips2D([tr[:, :2]],
                                                                     colors=[0, 0, 0]))
            self._send("hand/truth/position", idx, rr.Points2D.columns(positions=tr[:, :2]))
        if mean is not None:
            m = np.asarray(mean, dtype=np.float64)
            self._static_at_start("hand/estimate/path",
                                  rr.LineStrips2D([m[:, :2]], colors=[31, 119, 180]))
            self._send("hand/estimate/position", idx, rr.Points2D.columns(positions=m[:, :2]))
            if cov is not None:
                polys = ellipse_polygons(m[:, :2], np.asarray(cov)[:, :2, :2])
                self._send("hand/estimate/ellipse95", idx,
                           rr.LineStrips2D.columns(strips=list(polys)))
            if have_truth:
                err = np.hypot(*(m[:, :2] - tr[:, :2]).T)
                self._send("error/position_mm", idx, rr.Scalars.columns(scalars=err))
                dth = np.degrees(wrap_angle(m[:, 2] - tr[:, 2]))
                self._send("error/theta_deg", idx, rr.Scalars.columns(scalars=dth))
        if particles is not None:
            p = np.asarray(particles, dtype=np.float64)
            k = p.shape[1]
            self._send("hand/particles", idx,
                       rr.Points2D.columns(positions=p.reshape(-1, 2)).partition([k] * n))
        self._offset_s += float(t[-1]) + EPISODE_GAP_S
        self._episodes += 1

    @_viewer_errors
    def log_reach(self, label: str, goal_mm: np.ndarray, true_pose: np.ndarray,
                  mean: np.ndarray, cov: np.ndarray, tolerance_mm: float) -> None:
        """Log one closed-loop reach on the ``step`` timeline (goal, paths, ellipses).

        Args:
            label: controller and reach number.
            goal_mm: (2,) goal.
            true_pose: (T, 3) true pose per step.
            mean: (T, 3) estimate per step.
            cov: (T, 3, 3).
            tolerance_mm: success radius around the goal.
        """
        rr = self.rr
        n = len(mean)
        steps = self._episodes * 10_000 + np.arange(n)
        idx = [rr.TimeColumn("step", sequence=steps)]
        self.rec.set_time("step", sequence=int(steps[0]))
        self.rec.log("reaches", rr.TextLog(label))
        g = np.asarray(goal_mm, dtype=np.float64)
        ring = np.linspace(0, 2 * np.pi, 49)
        self.rec.log("hand/goal", rr.Points2D([g], colors=[44, 160, 44], radii=1.0))
        self.rec.log("hand/goal/tolerance", rr.LineStrips2D(
            [g + tolerance_mm * np.stack([np.cos(ring), np.sin(ring)], 1)], colors=[44, 160, 44]))
        self.rec.log("hand/truth/path", rr.LineStrips2D([true_pose[:, :2]], colors=[0, 0, 0]))
        self.rec.log("hand/estimate/path", rr.LineStrips2D([mean[:, :2]], colors=[31, 119, 180]))
        self._send("hand/truth/position", idx, rr.Points2D.columns(positions=true_pose[:, :2]))
        self._send("hand/estimate/position", idx, rr.Points2D.columns(positions=mean[:, :2]))
        self._send("hand/estimate/ellipse95", idx, rr.LineStrips2D.columns(
            strips=list(ellipse_polygons(mean[:, :2], cov[:, :2, :2]))))
        err = np.hypot(*(true_pose[:, :2] - g).T)
        self._send("error/goal_distance_mm", idx, rr.Scalars.columns(scalars=err))
        self._episodes += 1

    @_viewer_errors
    def log_sample(self, time_s: float, features: np.ndarray,
                   pose: np.ndarray | None = None) -> None:
        """Log one live sample (a recording in progress) at ``time_s`` of the current episode."""
        rr = self.rr
        self.rec.set_time("time", duration=self._offset_s + float(time_s))
        self.rec.set_time("episode_time", duration=float(time_s))
        for name, v in zip(FEATURE_NAMES, np.asarray(features, dtype=np.float64), strict=True):
            self.rec.log(f"features/{name}", rr.Scalars(float(v)))
        if pose is not None:
            self.rec.log("hand/truth/position", rr.Points2D([np.asarray(pose)[:2]]))

    def end_episode(self, duration_s: float) -> None:
        """Move the ``time`` timeline past a live episode of ``duration_s`` seconds."""
        self._offset_s += float(duration_s) + EPISODE_GAP_S
        self._episodes += 1

    @_viewer_errors
    def close(self) -> None:
        """Flush and close the recording (the .rrd file is complete after this)."""
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()

    def __enter__(self) -> RerunView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
