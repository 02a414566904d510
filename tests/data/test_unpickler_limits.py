"""The restricted unpickler: every numpy pickle protocol reads, nothing else resolves, and no
pickle can make numpy allocate more than the file holds."""

from __future__ import annotations

import os
import pickle
import resource
import time

import numpy as np
import pytest

from hapticpose.data import DatasetError, UnsafePickleError, read_published_file, restricted_loads
from hapticpose.data.published import read_published_bytes
from tests.data.fakes import published_payload, write_published

_ARRAYS = [np.arange(3.0), np.zeros((0, 12)), np.zeros((0,)), np.array([True, False]),
           np.asfortranarray(np.ones((2, 3))), np.arange(6, dtype="<i4").reshape(2, 3)[:, ::2],
           np.arange(4, dtype=">f4"), np.array(["drop"]), np.float64(1.5), np.int64(-3)]


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_numpy_pickles_of_every_protocol_load(protocol):
    for arr in _ARRAYS:
        data = pickle.dumps({"a": arr, "r": "ok", "s": False}, protocol=protocol)
        # numpy's own reading is the reference
        out, ref = restricted_loads(data), pickle.loads(data)
        assert out["a"].dtype == ref["a"].dtype and out["a"].shape == np.shape(arr)
        np.testing.assert_array_equal(out["a"], arr)
        assert out["r"] == "ok" and out["s"] is False


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_a_whole_episode_of_any_protocol_loads(tmp_path, protocol):
    payload = published_payload(rows=12, seed=3)
    path = write_published(tmp_path, "cyl30", 1, "s", payload)
    path.write_bytes(pickle.dumps(payload, protocol=protocol))
    ep = read_published_file(path)
    assert len(ep) == 12
    np.testing.assert_allclose(ep.pose[:, 0], payload["observation"][:, 0] * 1000)


class _Evil:
    def __init__(self, marker: str, call=os.system):
        self.marker, self.call = marker, call

    def __reduce__(self):
        return (self.call, (f"touch {self.marker}",))


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_a_malicious_payload_never_runs(tmp_path, protocol):
    marker = tmp_path / "pwned"
    for payload in ({"observation": _Evil(str(marker))},
                    [np.zeros(2), _Evil(str(marker))],
                    _Evil(str(marker), call=eval)):
        with pytest.raises(UnsafePickleError, match="not allowed"):
            restricted_loads(pickle.dumps(payload, protocol=protocol), "evil.pickle")
        assert not marker.exists()


class _Call:
    """A pickle that calls ``func(*args)`` through the given global."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


_CORE = np._core.multiarray


@pytest.mark.parametrize("payload, message", [
    # ~1.6 GB asked for by a pickle of about a hundred bytes (the case).
    (_Call(_CORE._reconstruct, np.ndarray, (200_000_000,), b"d"), "more than the file holds"),
    (_Call(np.ndarray, (200_000_000,)), "may only name the array type"),
    (_Call(bytes, 10**9), "without arguments"),
    (_Call(np.dtype, "O"), "holds Python objects"),
    (_Call(_CORE._reconstruct, np.ndarray, (0,), np.dtype("O")), "holds Python objects"),
    (_Call(np._core.numeric._frombuffer, b"\0" * 8, np.dtype("f8"), (10**9,), "C"),
     "does not match"),
    (_Call(_CORE.scalar, np.dtype("f8"), b"\0"), "needs 8 bytes"),
])
def test_allocations_beyond_the_file_are_refused_before_numpy_allocates(payload, message):
    data = pickle.dumps({"observation": payload}, protocol=2)
    assert len(data) < 200
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    with pytest.raises(DatasetError, match=message):
        restricted_loads(data, "small.pickle")
    assert time.perf_counter() - t0 < 1.0
    # ru_maxrss is in KiB on Linux: the peak grew by far less than the 1.6 GB asked for.
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000


def test_too_many_rows_is_refused(monkeypatch):
    import hapticpose.data.published as published

    monkeypatch.setattr(published, "MAX_ROWS", 10)
    data = pickle.dumps(published_payload(rows=11), protocol=2)
    with pytest.raises(DatasetError, match="11 rows, more than the limit of 10"):
        read_published_bytes(data, "/x/rollout_plans/cyl30/plan1/transition/a.pickle")


def test_too_large_a_file_is_refused_before_reading(tmp_path, monkeypatch):
    import hapticpose.data.limits as limits

    path = write_published(tmp_path, "cyl30", 1, "big", published_payload(rows=40))
    monkeypatch.setattr(limits, "MAX_FILE_BYTES", 1000)
    with pytest.raises(DatasetError, match="more than the limit") as info:
        read_published_file(path)
    assert str(path) in str(info.value)


def test_python2_numpy_scalar_reads():
    """A Python-2 pickle of a numpy scalar carries its bytes as a py2 str (latin-1 decoded)."""
    import struct

    data = (b"\x80\x02cnumpy.core.multiarray\nscalar\nq\x00cnumpy\ndtype\nq\x01U\x02f8K\x00K\x01"
            b"\x87Rq\x02(K\x03U\x01<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tbU\x08"
            + struct.pack("<d", 1.5) + b"\x86R.")
    assert restricted_loads(data) == 1.5
