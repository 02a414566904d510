"""Every derived inference form against the training module's forward (`estimation.inference`)."""

import numpy as np
import pytest
import torch

from hapticpose.estimation.inference import forget, native_bf16, resolve_dtype, to_inference
from hapticpose.estimation.inference.cpu import FORCE_FALLBACK_ENV
from hapticpose.estimation.inference.small import SmallHead, SmallLSTM
from hapticpose.estimation.inference.window import FUSED_MAX_BATCH
from hapticpose.estimation.learned.batched import BatchedLinear, BatchedLSTM, BatchedMLP
from hapticpose.estimation.observation.nets import NetConfig, WindowEnsemble
from hapticpose.estimation.transition.nets import DeltaEnsemble, LSTMDeltaEnsemble, fit_stats

RTOL = 2e-6          # float32: the derived forms sum in another order than the batched matmul


def _window(kind, members, extra=0, seed=0):
    cfg = NetConfig(kind=kind, hidden=(32, 16), lstm_hidden=12, dropout=0.1)
    rng = np.random.default_rng(seed)
    return WindowEnsemble(cfg, members, [0, 1, 4, 5], 5, rng.normal(size=4),
                          rng.uniform(0.5, 2, 4), 4,
                          rng.normal(size=extra) if extra else None,
                          rng.uniform(0.5, 2, extra) if extra else None,
                          torch.Generator().manual_seed(seed)).eval()


def _inputs(n, extra=0, seed=1):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(n, 5, 6))
    return w, (rng.normal(size=(n, extra)) if extra else None)


def _close(a, b, rtol=RTOL):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * np.abs(b).max())


def test_batched_layers_are_their_members():
    """Member e of a batched layer is exactly torch's own Linear / LSTM with member e's weights."""
    gen = torch.Generator().manual_seed(0)
    lin = BatchedLinear(3, 7, 5, gen)
    x = torch.randn(11, 7)
    for e in range(3):
        ref = torch.nn.functional.linear(x, lin.weight[e].T, lin.bias[e, 0])
        _close(lin(x)[e].detach(), ref.detach())
        _close(lin(x.expand(3, 11, 7))[e].detach(), ref.detach())
    lstm = BatchedLSTM(3, 4, 6, layers=2, generator=gen)
    seq = torch.randn(9, 5, 4)
    out = lstm(seq).detach()
    for e in range(3):
        ref = torch.nn.LSTM(4, 6, num_layers=2, batch_first=True)
        with torch.no_grad():
            for name, w in zip([n for n, _ in ref.named_parameters()], lstm.member_weights(e),
                               strict=True):
                getattr(ref, name).copy_(w)
            _close(out[e], ref(seq)[0][:, -1])
    # the block-diagonal assembly routes gradients to each member's own blocks only
    lstm(seq)[1].sum().backward()
    assert lstm.weight_hh_l0.grad[[0, 2]].abs().max() == 0
    assert lstm.weight_hh_l0.grad[1].abs().max() > 0


def test_members_get_their_own_initialisation_from_the_generator():
    a, b = _window("lstm", 3, seed=4), _window("lstm", 3, seed=4)
    for (ka, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(va, vb), ka
    w = a.head.layers[0].weight
    assert not torch.equal(w[0], w[1])


@pytest.mark.parametrize("kind", ["mlp", "lstm"])
@pytest.mark.parametrize("members", [1, 3])
@pytest.mark.parametrize("extra", [0, 4])
def test_window_forms_equal_the_training_forward(kind, members, extra):
    net = _window(kind, members, extra)
    fast = to_inference(net)
    for n in (1, FUSED_MAX_BATCH, 40):       # fused, fused at its limit, member loop
        w, e = _inputs(n, extra)
        with torch.no_grad():
            ref = net.mean(torch.as_tensor(w, dtype=torch.float32),
                           None if e is None else torch.as_tensor(e, dtype=torch.float32))
        _close(fast(torch.as_tensor(w, dtype=torch.float32),
                    None if e is None else torch.as_tensor(e, dtype=torch.float32)), ref)
        _close(fast.numpy(w, e), ref)                  # numpy-fronted
        _close(fast.run(w, e, chunk=7), ref)           # chunked
        b16 = fast.run(w, e, chunk=7, precision="bfloat16")
        assert np.abs(b16 - ref.numpy()).max() < 0.05 * np.abs(ref.numpy()).max()
    with pytest.raises(ValueError, match="precision"):
        fast.run(w, e, precision="float16")
    if extra:
        with pytest.raises(ValueError, match="extra"):
            fast.numpy(w)


def test_batch_one_numpy_path_agrees_with_the_torch_path_and_its_members():
    net = _window("lstm", 3, extra=4)
    fast = to_inference(net)
    w, e = _inputs(1, 4)
    with torch.no_grad():
        ref = fast(torch.as_tensor(w, dtype=torch.float32), torch.as_tensor(e, dtype=torch.float32))
    _close(fast.numpy(w, e), ref)
    members = fast.member_outputs(w, e)
    assert members.shape == (3, 1, 4)
    _close(members.mean(axis=0), fast.numpy(w, e))
    with torch.no_grad():
        each = net(torch.as_tensor(w, dtype=torch.float32), torch.as_tensor(e, dtype=torch.float32))
    _close(members, each)
    batch = fast.run(*_inputs(30, 4, seed=2))
    rows = _inputs(30, 4, seed=2)
    single = np.concatenate([fast.run(rows[0][i:i + 1], rows[1][i:i + 1]) for i in range(3)])
    _close(single, batch[:3])


@pytest.mark.parametrize("layers", [1, 2])
def test_numpy_small_forms_are_the_batched_layers(layers):
    """`SmallLSTM` / `SmallHead` against `BatchedLSTM` / `BatchedMLP`, at batch 1 and 5."""
    gen = torch.Generator().manual_seed(3)
    lstm = BatchedLSTM(3, 4, 6, layers=layers, generator=gen)
    head = BatchedMLP(3, 6, (8,), 2, generator=gen)
    for b in (1, 5):
        seq = torch.randn(b, 7, 4, generator=gen)
        with torch.no_grad():
            h = lstm(seq)
            _close(SmallLSTM(lstm)(seq.numpy()), h)
            _close(SmallHead(head.layers)(h.numpy()), head(h))
            _close(SmallHead(head.layers)(h[0].numpy()), head(h[0]))     # shared input


def test_the_form_is_rederived_when_the_weights_change():
    net = _window("mlp", 3)
    fast = to_inference(net)
    assert to_inference(net) is fast
    w, _ = _inputs(2)
    before = fast.numpy(w)
    with torch.no_grad():
        net.head.layers[-1].bias.add_(1.0)             # in place: a new form
    again = to_inference(net)
    assert again is not fast
    _close(again.numpy(w), before + 1.0)
    forget(net)
    assert to_inference(net) is not again
    with pytest.raises(TypeError, match="eval"):
        to_inference(net.train())


@pytest.mark.parametrize("kind", [DeltaEnsemble, LSTMDeltaEnsemble])
def test_delta_forms_equal_the_training_forward(kind):
    rng = np.random.default_rng(0)
    hist, act = rng.normal(size=(60, 3, 6)), rng.normal(size=(60, 2))
    hist[:, 1:] = hist[:, :1] + np.cumsum(rng.normal(size=(60, 2, 6)) * 0.01, 1)
    stats = fit_stats(hist, act, [0, 2, 3, 5])
    net = kind(3, 3, [0, 2, 3, 5], stats, (16, 16), 12,
               generator=torch.Generator().manual_seed(1)).eval()
    with torch.no_grad():
        ref = net(torch.as_tensor(hist, dtype=torch.float32),
                  torch.as_tensor(act, dtype=torch.float32))
    fast = to_inference(net)
    _close(fast(torch.as_tensor(hist, dtype=torch.float32),
                torch.as_tensor(act, dtype=torch.float32)), ref)
    _close(fast.numpy(hist, act), ref)
    _close(fast.numpy(hist[:1], act[:1]), ref[:, :1])


def test_bf16_only_where_native_and_the_fallback_can_be_forced(monkeypatch):
    from hapticpose.estimation.inference.dense import DenseLayer

    w, b, x = torch.randn(8, 4), torch.randn(4), torch.randn(5, 8).to(torch.bfloat16)
    monkeypatch.setenv(FORCE_FALLBACK_ENV, "1")
    assert not native_bf16()
    assert resolve_dtype("auto") == torch.float32 and resolve_dtype(None) == torch.float32
    assert resolve_dtype(torch.bfloat16) == torch.bfloat16     # asked for explicitly: kept
    fallback = DenseLayer(w, b, True, torch.bfloat16)
    assert not fallback.fused                                  # addmm + relu, not oneDNN's op
    ref = torch.relu(torch.addmm(b.to(torch.bfloat16), x, w.to(torch.bfloat16)))
    assert torch.equal(fallback(x), ref)
    monkeypatch.delenv(FORCE_FALLBACK_ENV)
    native = DenseLayer(w, b, True, torch.bfloat16)
    assert native.fused == (native_bf16() and native.fused)
    assert float((native(x).float() - ref.float()).abs().max()) < 0.02 * float(
        ref.float().abs().max())
    with pytest.raises(ValueError, match="dtype"):
        resolve_dtype(torch.float16)
