"""Training an ensemble as one batched module is training each member on its own."""

import numpy as np
import pytest
import torch

from hapticpose.estimation.learned.fitting import FitConfig, fit_network, to_tensor
from hapticpose.estimation.observation.nets import NetConfig, WindowEnsemble


def _data(seed: int = 0):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(300, 5, 6))
    y = np.tanh(w[:, -1, :2] + 0.3 * w[:, 0, 2:4])
    return (to_tensor(w[:240]), to_tensor(y[:240])), (to_tensor(w[240:]), to_tensor(y[240:]))


def _loss(net, batch):  # noqa: ANN001, ANN202
    return ((net(batch[0]) - batch[1]) ** 2).sum(-1).mean(-1)


def test_summed_member_losses_train_each_member_as_alone():
    """Each member of a 3-member ensemble ends where it ends trained alone from its own start
    (same batches): per-member gradients, per-member AdamW state, per-member early stopping."""
    train, val = _data()
    cfg = NetConfig(kind="lstm", hidden=(16,), lstm_hidden=8, dropout=0.0)
    fit = FitConfig(epochs=5, batch_size=64, patience=2)
    args = (cfg, 3, range(6), 5, np.zeros(6), np.ones(6), 2)
    ens = WindowEnsemble(*args, generator=torch.Generator().manual_seed(0))
    start = {k: v.clone() for k, v in ens.state_dict().items()}
    hist = fit_network(ens, _loss, train, val, fit, seed=1, progress=False)
    params = dict(ens.named_parameters())
    for e in range(3):
        one = WindowEnsemble(cfg, 1, *args[2:])
        one.load_state_dict({k: v[e:e + 1] if k in params else v for k, v in start.items()})
        alone = fit_network(one, _loss, train, val, fit, seed=1, progress=False)
        assert alone["best_epoch"] == [hist["best_epoch"][e]]
        for k, v in one.state_dict().items():
            want = ens.state_dict()[k][e:e + 1] if k in params else ens.state_dict()[k]
            torch.testing.assert_close(v, want, rtol=1e-4, atol=1e-5)
    assert len(hist["best_epoch"]) == 3 and hist["epochs"] <= 5


def test_each_member_gets_the_init_of_the_layers_it_replaces():
    """Member e from seed s: exactly nn.LSTM then nn.Linear layers built after manual_seed(s)."""
    from hapticpose.estimation.learned.batched import init_members

    cfg = NetConfig(kind="lstm", hidden=(16,), lstm_hidden=8, dropout=0.1)
    net = WindowEnsemble(cfg, 2, range(6), 5, np.zeros(6), np.ones(6), 3)
    init_members(net, [7, 7001])
    after = torch.rand(3)                      # the global stream continues after member 1
    for e, seed in enumerate((7, 7001)):
        torch.manual_seed(seed)
        lstm = torch.nn.LSTM(6, 8, batch_first=True)
        lins = [torch.nn.Linear(8, 16), torch.nn.Linear(16, 3)]
        if e == 1:
            assert torch.equal(torch.rand(3), after)
        for got, want in zip(net.lstm.member_weights(e), lstm.parameters(), strict=True):
            assert torch.equal(got, want)
        for layer, lin in zip(net.head.layers, lins, strict=True):
            assert torch.equal(layer.weight[e], lin.weight.T)
            assert torch.equal(layer.bias[e, 0], lin.bias)
    with pytest.raises(ValueError, match="seeds"):
        init_members(net, [1])
