"""Deterministic episode-wise and plan-wise splits into train / critic / validation / test."""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from hapticpose.data.episode import Episode

ROLES = ("train", "critic", "validation", "test")
#: The validation role carries Γ's early stopping and every calibration (critic scale, motion
#: prior factors, the estimators' fusion parameters), so it gets the larger of the two held-out
#: shares (the README's A/B of the split).
DEFAULT_FRACTIONS = {"train": 0.55, "critic": 0.10, "validation": 0.15, "test": 0.20}


@dataclass(frozen=True)
class SplitConfig:
    """How to split episodes.

    Attributes:
        by: ``episode`` (each unique episode is a unit) or ``plan`` (all runs of an action plan go
            to one role; harder, since runs of one plan are near-duplicates).
        seed: any integer; the same seed and content give the same split on any machine.
        fractions: share of units per role; must sum to 1.
    """

    by: str = "episode"
    seed: int = 0
    fractions: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_FRACTIONS))

    def __post_init__(self) -> None:
        if self.by not in ("episode", "plan"):
            raise ValueError(f"split 'by' must be 'episode' or 'plan', got {self.by!r}")
        unknown = set(self.fractions) - set(ROLES)
        if unknown:
            raise ValueError(f"unknown split roles {sorted(unknown)}; valid: {ROLES}")
        odd = {k: v for k, v in self.fractions.items()
               if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)}
        if odd:
            raise ValueError(f"split fractions must be finite numbers, got {odd}")
        total = sum(self.fractions.values())
        if abs(total - 1.0) > 1e-9 or any(v < 0 for v in self.fractions.values()):
            raise ValueError(f"split fractions must be non-negative and sum to 1, got {total}")


def _unit_key(ep: Episode, by: str) -> str:
    if by == "plan":
        return f"{ep.object}/{ep.plan or ep.content_hash}"
    return ep.content_hash


def _rank(key: str, seed: int) -> str:
    return hashlib.sha256(f"{seed}:{key}".encode()).hexdigest()


def split_episodes(episodes: Sequence[Episode], config: SplitConfig | None = None,
                   ) -> dict[str, list[Episode]]:
    """Assign each episode to one role, deterministically by content hash and seed.

    Units (episodes or plans) are ordered by sha256(seed, unit key) and cut by the fractions,
    per object, so each object is spread over all roles. Episodes keep their input order inside
    each role.

    Returns:
        ``{role: [episodes]}`` for every role in `ROLES`.
    """
    cfg = config or SplitConfig()
    by_object: dict[str, list[str]] = {}
    for ep in episodes:
        key = _unit_key(ep, cfg.by)
        units = by_object.setdefault(ep.object, [])
        if key not in units:
            units.append(key)
    role_of: dict[tuple[str, str], str] = {}
    roles = [r for r in ROLES if cfg.fractions.get(r, 0) > 0]
    for obj, units in by_object.items():
        ordered = sorted(units, key=lambda k: _rank(k, cfg.seed))
        n = len(ordered)
        bounds, acc = [], 0.0
        for r in roles:
            acc += cfg.fractions[r]
            bounds.append(round(acc * n))
        start = 0
        for r, stop in zip(roles, bounds, strict=True):
            # Every role with a positive share gets at least one unit when there are enough.
            stop = max(stop, start + 1) if n >= len(roles) else stop
            for k in ordered[start:stop]:
                role_of[(obj, k)] = r
            start = stop
        for k in ordered[start:]:
            role_of[(obj, k)] = roles[-1]
    out: dict[str, list[Episode]] = {r: [] for r in ROLES}
    for ep in episodes:
        out[role_of[(ep.object, _unit_key(ep, cfg.by))]].append(ep)
    return out
