"""Sensor glitches to inject into an episode, for checking an estimator's robustness.

The three faults the hand's hardware produces (`GLITCHES`, one table): a garbage servo read
(q1 = 10 rad in one row), a load burst (both loads at 30000 for three rows) and an FSR ADC glitch
(F1 = 65535 in one row). `benchmarks/glitches.py` and the regression tests use them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hapticpose.data.episode import Episode


@dataclass(frozen=True)
class Glitch:
    """A fault: ``columns`` of ``rows`` consecutive rows set to ``value``.

    Attributes:
        columns: feature columns (``[q1, q2, L1, L2, F1, F2]`` order).
        value: the value the sensor reports.
        rows: how many consecutive rows.
    """

    columns: tuple[int, ...]
    value: float
    rows: int = 1


#: The hardware's faults by name.
GLITCHES: dict[str, Glitch] = {
    "q1=10": Glitch(columns=(0,), value=10.0),
    "loads=30000x3": Glitch(columns=(2, 3), value=30000.0, rows=3),
    "F1=65535": Glitch(columns=(4,), value=65535.0),
}


def inject(episode: Episode, name: str, at: int) -> tuple[Episode, int]:
    """``episode`` with the glitch ``name`` starting at row ``at``.

    Returns:
        ``(glitched copy, end)``: ``end`` is the row after the glitch's last.

    Raises:
        KeyError: an unknown glitch name.
        ValueError: the glitch does not fit in the episode.
    """
    glitch = GLITCHES[name]
    end = at + glitch.rows
    if at < 0 or end > len(episode):
        raise ValueError(f"glitch {name!r} at row {at} does not fit in {len(episode)} rows")
    f = np.array(episode.features, dtype=np.float64)
    f[at:end, list(glitch.columns)] = glitch.value
    return Episode(name=f"{episode.name}+{name}", object=episode.object, time=episode.time,
                   features=f, action=episode.action, pose=episode.pose), end
