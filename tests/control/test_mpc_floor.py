"""The arithmetic floor `benchmarks/mpc.py --floor` prints: its FLOP count must see every layer."""

from __future__ import annotations

import importlib.util
import pathlib

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode


def _bench_mpc():
    spec = importlib.util.spec_from_file_location(
        "bench_mpc", pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "mpc.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _count(module: torch.nn.Module, x: torch.Tensor, mapping: dict) -> int:
    counter = FlopCounterMode(display=False, custom_mapping=mapping)
    with torch.no_grad(), counter:
        module(x)
    return int(counter.get_total_flops())


@pytest.mark.filterwarnings("ignore:TF32 acceleration")
@pytest.mark.parametrize("onednn", [True, False])
@pytest.mark.parametrize("batch_first", [True, False])
def test_an_lstm_is_counted_as_its_gate_products(batch_first: bool, onednn: bool) -> None:
    """2·T·B·4H·(I + H) for a CPU LSTM, whichever kernel torch picks (oneDNN or composite)."""
    bench = _bench_mpc()
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(6, 16, batch_first=batch_first)
    x = torch.randn((7, 5, 6))                            # (B, T, I) or (T, B, I)
    mapping = {torch.ops.aten.mkldnn_rnn_layer: bench._lstm_layer_flops}
    with torch.backends.mkldnn.flags(enabled=onednn):
        assert _count(lstm, x, mapping) == 2 * 7 * 5 * 4 * 16 * (6 + 16)


def test_the_matmul_peak_is_a_positive_rate() -> None:
    """The peak the floor divides by is measured, finite and positive."""
    peak = _bench_mpc()._matmul_peak_gflops(repeats=1)
    assert 0.0 < peak < float("inf")
