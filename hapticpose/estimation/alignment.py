"""Unlabelled session alignment: shift a new session's FlX readings to the base's grasp baseline.

The FlX readings are recorded relative to each episode's start, yet their first rows differ by
recording session (the pads' preload at grasp time). A session's offset is the difference
between the mean first row of the base's episodes and the mean first row of the new session's
episodes — features only, no pose. The actuator angles need no such step when Γ takes them
relative to the episode's start (``start_relative``).

A model set's reference is its training episodes' mean first row, which `train` stores in the
envelope (``start_mean``); `session_offset_of` is the offset that aligns a session's episodes
to it, which ``hapticpose estimate / evaluate --align-session`` apply. It is for new sessions
of the object a set was trained on: across objects the pads' preload is part of the new
object's signal, and aligning it away hurts.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.errors import HapticposeError

#: Feature columns aligned: the FlX readings F1, F2.
ALIGN_COLUMNS = (4, 5)


class AlignmentError(HapticposeError):
    """No episodes to take a session's baseline from."""


def first_row_mean(episodes: Sequence[Episode]) -> np.ndarray:
    """(6,) mean of the episodes' first feature rows.

    Empty episodes and non-finite first rows are skipped.

    Raises:
        AlignmentError: no episode with a finite first row.
    """
    rows = [ep.features[0] for ep in episodes
            if len(ep.features) and np.isfinite(ep.features[0]).all()]
    if not rows:
        raise AlignmentError("session alignment needs at least one episode with a finite "
                             "first feature row")
    return np.mean(rows, axis=0)


def session_offset(reference: np.ndarray, episodes: Sequence[Episode],
                   columns: Sequence[int] = ALIGN_COLUMNS) -> np.ndarray:
    """(6,) offset added to a session's features: reference − session first-row mean.

    Args:
        reference: (6,) the base's mean first row (`first_row_mean` of its episodes).
        episodes: the new session's episodes (unlabelled is enough).
        columns: feature columns aligned; the others get 0.
    """
    reference = np.asarray(reference, dtype=np.float64)
    if reference.shape != (6,):
        raise AlignmentError(f"reference must have shape (6,), got {reference.shape}")
    offset = np.zeros(6)
    cols = list(columns)
    offset[cols] = (reference - first_row_mean(episodes))[cols]
    return offset


def align_episodes(episodes: Sequence[Episode], offset: np.ndarray) -> list[Episode]:
    """The episodes with ``offset`` (6,) added to every feature row (content hash kept)."""
    offset = np.asarray(offset, dtype=np.float64)
    return [dataclasses.replace(ep, features=ep.features + offset) for ep in episodes]


def models_reference(models: object, where: str = "the model set") -> np.ndarray:
    """(6,) the set's alignment reference: its envelope's ``start_mean``.

    Raises:
        AlignmentError: the set has no envelope, or one written before the reference was
            recorded (``models upgrade --envelope-data`` adds it).
    """
    from hapticpose.estimation.envelope import envelope_of

    env = envelope_of(models)
    if env is None or env.start_mean is None:
        raise AlignmentError(f"{where}: no session-alignment reference (its envelope lacks "
                             f"start_mean); add one with `hapticpose models upgrade DIR --out "
                             f"DIR2 --envelope-data PATH`")
    return env.start_mean


def session_offset_of(models: object, episodes: Sequence[Episode],
                      where: str = "the model set") -> np.ndarray:
    """(6,) offset that aligns ``episodes``, taken as one session, to ``models``' reference.

    Features only, no pose needed; `align_episodes` applies it.

    Raises:
        AlignmentError: no reference in the set, or no episode with a finite first row.
    """
    return session_offset(models_reference(models, where), episodes)


__all__ = ["ALIGN_COLUMNS", "AlignmentError", "align_episodes", "first_row_mean",
           "models_reference", "session_offset", "session_offset_of"]
