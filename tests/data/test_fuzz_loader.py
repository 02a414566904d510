"""Property-based fuzzing: random and mutated pickle bytes give an Episode or a DatasetError."""

from __future__ import annotations

import pickle

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hapticpose.data import DatasetError, Episode
from hapticpose.data.published import read_published_bytes
from tests.data.fakes import published_payload

_VALID = pickle.dumps(published_payload(rows=6, seed=1), protocol=2)
_PATH = "/fuzz/rollout_plans/cyl30/plan1/transition/f.pickle"


def _load(data: bytes) -> None:
    try:
        ep = read_published_bytes(data, _PATH)
    except DatasetError:
        return
    assert isinstance(ep, Episode)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_random_bytes(data):
    _load(data)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, len(_VALID) - 1), st.integers(0, 255)),
                min_size=1, max_size=8),
       st.integers(0, len(_VALID)))
@example(mutations=[(203, 1)], cut=979)   # numpy's C reconstruction failed with a SystemError
def test_mutated_valid_pickle(mutations, cut):
    data = bytearray(_VALID)
    for pos, value in mutations:
        data[pos] = value
    _load(bytes(data[:cut]) if cut < len(data) else bytes(data))
