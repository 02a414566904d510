"""Unlabelled session alignment of the FlX readings (`hapticpose.estimation.alignment`)."""

from __future__ import annotations

import numpy as np
import pytest

from hapticpose.estimation.alignment import (
    AlignmentError,
    align_episodes,
    first_row_mean,
    session_offset,
)
from tests.models.synth import synthetic_episodes


def test_a_session_offset_of_the_pads_is_undone_from_features_alone():
    eps = synthetic_episodes(n=8, rows=20, seed=4)
    shift = np.array([0.01, -0.01, 5.0, -5.0, 30.0, -20.0])
    session = align_episodes(eps, shift)            # the same grasps read with an offset
    offset = session_offset(first_row_mean(eps), session)
    # only F1, F2 are aligned; their offset is undone exactly (the same first rows)
    np.testing.assert_allclose(offset, [0, 0, 0, 0, -30.0, 20.0], atol=1e-9)
    back = align_episodes(session, offset)
    np.testing.assert_allclose(back[3].features[:, 4:], eps[3].features[:, 4:], atol=1e-9)
    assert back[3].content_hash == session[3].content_hash


def test_alignment_needs_a_finite_first_row():
    with pytest.raises(AlignmentError):
        first_row_mean([])
    with pytest.raises(AlignmentError):
        session_offset(np.zeros(5), synthetic_episodes(n=1, rows=5))
