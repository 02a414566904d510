"""`inference.cpu.lstm`: torch's LSTM, in float32 under bf16 autocast where oneDNN has none."""

from __future__ import annotations

import pytest
import torch

from hapticpose.estimation.inference import cpu


def _weights(seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn((32, 6), generator=g) * 0.3, torch.randn((32, 8), generator=g) * 0.3,
            torch.randn(32, generator=g) * 0.1, torch.randn(32, generator=g) * 0.1]


@pytest.mark.parametrize("supported", [True, False])
def test_bf16_autocast_lstm_is_the_float32_one_to_bf16_rounding(monkeypatch, supported):
    if supported and not cpu.autocast_bf16_lstm_supported():
        pytest.skip("this CPU's oneDNN has no bf16 LSTM")
    monkeypatch.setattr(cpu, "autocast_bf16_lstm_supported", lambda: supported)
    x = torch.randn((5, 4, 6), generator=torch.Generator().manual_seed(1))
    h0 = torch.zeros((1, 5, 8))
    w = _weights(2)
    ref = torch.lstm(x, (h0, h0), w, True, 1, 0.0, False, False, True)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = cpu.lstm(x, (h0, h0), w, 1)
    for a, b in zip(out, ref, strict=True):
        assert a.dtype == torch.bfloat16           # what autocast returns either way
        torch.testing.assert_close(a.float(), b, atol=3e-2, rtol=0)
    # outside autocast it is torch.lstm itself
    plain = cpu.lstm(x, (h0, h0), w, 1)
    for a, b in zip(plain, ref, strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
