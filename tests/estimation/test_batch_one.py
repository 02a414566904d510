"""The batch-1 paths of the learned models give the same numbers as the modules they shortcut."""

import numpy as np
import torch

from hapticpose.estimation.observation.nets import (
    EnsembleNet,
    NetConfig,
    WindowNet,
    lstm_last_output,
    run_batched,
    run_sequential,
)


def _lstm_net(seed, extra=0):
    torch.manual_seed(seed)
    return WindowNet(NetConfig(kind="lstm", hidden=(32,), lstm_hidden=16, dropout=0.1),
                     [0, 1, 4, 5], 5, np.zeros(4), np.ones(4), 4,
                     np.zeros(extra) if extra else None, np.ones(extra) if extra else None).eval()


def test_functional_lstm_and_head_equal_the_modules_bit_for_bit():
    net = _lstm_net(0)
    x = torch.randn(7, 5, 4)
    h = torch.randn(7, 16)
    with torch.no_grad():
        torch.testing.assert_close(lstm_last_output(net.lstm, x), net.lstm(x)[0][:, -1],
                                   rtol=0, atol=0)
        torch.testing.assert_close(run_sequential(net.body, h), net.body(h), rtol=0, atol=0)
    net.train()  # dropout active: the module itself runs
    torch.manual_seed(1)
    a = run_sequential(net.body, h)
    torch.manual_seed(1)
    torch.testing.assert_close(a, net.body(h), rtol=0, atol=0)


def test_run_batched_single_chunk_equals_the_chunked_loop():
    ens = EnsembleNet([_lstm_net(s, extra=4) for s in range(3)]).eval()
    rng = np.random.default_rng(0)
    windows, extra = rng.normal(size=(40, 5, 6)), rng.normal(size=(40, 4))
    single = np.concatenate([run_batched(ens, windows[i:i + 8], extra[i:i + 8])
                             for i in range(0, 40, 8)])
    np.testing.assert_array_equal(single, run_batched(ens, windows, extra, chunk=8))
    with torch.no_grad():  # batch 1 (the fused network) against the members' mean
        ref = torch.stack([m(torch.tensor(windows[:1], dtype=torch.float32),
                             torch.tensor(extra[:1], dtype=torch.float32))
                           for m in ens.members]).mean(0).double().numpy()
    np.testing.assert_allclose(run_batched(ens, windows[:1], extra[:1]), ref, rtol=1e-5,
                               atol=1e-6)


def _torch_eval(net, *arrays):
    with torch.no_grad():
        return net(*[None if a is None else torch.tensor(a, dtype=torch.float32)
                     for a in arrays]).double().numpy()


def test_numpy_standardisation_gives_the_torch_numbers_bit_for_bit():
    rng = np.random.default_rng(1)
    windows, extra = 10 * rng.normal(size=(3, 5, 6)), rng.normal(size=(3, 4))
    torch.manual_seed(2)
    for net in (_lstm_net(0, extra=4),
                WindowNet(NetConfig(kind="mlp", hidden=(16, 16)), [1, 2, 3], 5,
                          rng.normal(size=3), rng.random(3) + 0.5, 3).eval()):
        e = extra if net.extra_dim else None
        np.testing.assert_array_equal(run_batched(net, windows, e), _torch_eval(net, windows, e))
    ens = EnsembleNet([_lstm_net(s, extra=4) for s in range(3)]).eval()
    np.testing.assert_array_equal(run_batched(ens, windows[:1], extra[:1]),
                                  _torch_eval(ens, windows[:1], extra[:1]))


def test_delta_net_numpy_forward_equals_forward():
    from hapticpose.estimation.transition.nets import DeltaNet

    rng = np.random.default_rng(3)
    history, action = rng.normal(size=(4, 4, 6)), rng.normal(size=(4, 2))
    stats = DeltaNet.fit_stats(rng.normal(size=(50, 4, 6)), rng.normal(size=(50, 2)), [0, 1, 4])
    torch.manual_seed(4)
    net = DeltaNet(4, [0, 1, 4], stats, (32, 32), 6).eval()
    np.testing.assert_array_equal(net.numpy_forward(history, action),
                                  _torch_eval(net, history, action))


def test_cached_zero_state_does_not_leak_into_gradient_or_inference_calls():
    net = _lstm_net(5)
    x = torch.randn(2, 5, 4)
    with torch.inference_mode():
        a = lstm_last_output(net.lstm, x)
    with torch.no_grad():
        b = lstm_last_output(net.lstm, x)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    net.train()
    out = lstm_last_output(net.lstm, x.requires_grad_())  # grad mode: a fresh state, backward
    out.sum().backward()
    assert x.grad is not None and net.lstm.weight_hh_l0.grad is not None


def test_numpy_buffer_views_follow_in_place_updates_replacements_and_copies():
    import copy

    from hapticpose.estimation.observation.nets import numpy_buffers

    net = _lstm_net(6)
    (mean,) = numpy_buffers(net, ("in_mean",))
    with torch.no_grad():
        net.in_mean.add_(1.0)  # in place (as load_state_dict does): the view shows it
    np.testing.assert_array_equal(numpy_buffers(net, ("in_mean",))[0], np.ones(4))
    assert np.shares_memory(mean, net.in_mean.numpy())
    net.in_mean = torch.full((4,), 2.0)  # a new tensor: new views
    np.testing.assert_array_equal(numpy_buffers(net, ("in_mean",))[0], np.full(4, 2.0))
    twin = copy.deepcopy(net)
    with torch.no_grad():
        twin.in_mean.fill_(3.0)
    np.testing.assert_array_equal(numpy_buffers(twin, ("in_mean",))[0], np.full(4, 3.0))
    np.testing.assert_array_equal(numpy_buffers(net, ("in_mean",))[0], np.full(4, 2.0))
