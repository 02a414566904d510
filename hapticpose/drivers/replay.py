"""`ReplayHand`: plays a logged episode through the `Hand` interface."""

from __future__ import annotations

import numpy as np

from hapticpose.data.episode import Episode
from hapticpose.drivers.base import EpisodeEnded, Hand, HapticSample


class ReplayHand(Hand):
    """Replays an episode row by row; actions given to `apply` are ignored (the log's are used).

    `apply` past the last row raises `EpisodeEnded` with the log's end reason; a log that ended
    ``ok`` ends as ``drop`` (`EpisodeEnded` only knows ``drop`` / ``load``: the hand has nothing
    more to give), while `end_reason` after `release` stays ``ok``.

    Args:
        episode: the logged episode.
    """

    def __init__(self, episode: Episode):
        self.episode = episode
        self._t = 0
        self._ended: str | None = None

    def _sample(self) -> HapticSample:
        ep = self.episode
        return HapticSample.from_features(ep.time[self._t], ep.features[self._t])

    def grasp(self) -> HapticSample:  # noqa: D102
        self._t = 0
        self._ended = None
        return self._sample()

    def read(self) -> HapticSample:  # noqa: D102
        return self._sample()

    def apply(self, action: np.ndarray) -> HapticSample:  # noqa: D102
        self.clip_action(action)
        if self._ended or self._t + 1 >= len(self.episode):
            self._ended = self.episode.end_reason if self.episode.end_reason != "ok" else "drop"
            raise EpisodeEnded(self._ended)
        self._t += 1
        return self._sample()

    def logged_action(self) -> np.ndarray:
        """(2,) the action the log applied at the current row."""
        return self.episode.action[self._t].copy()

    def release(self) -> None:  # noqa: D102
        self._ended = self._ended or "ok"

    def true_pose(self) -> np.ndarray | None:  # noqa: D102
        return None if self.episode.pose is None else self.episode.pose[self._t].copy()

    @property
    def end_reason(self) -> str | None:  # noqa: D102
        return self._ended

    @property
    def step_index(self) -> int:
        """Row of the episode the hand is at."""
        return self._t
