"""Fine-tuning with the pull strength and epoch count chosen by cross-validation over folds."""

import numpy as np
import torch

from hapticpose.estimation.learned.fitting import (
    FitConfig,
    fine_tune_network,
    fine_tune_network_folds,
    fit_network,
    to_tensor,
)
from hapticpose.estimation.observation.nets import NetConfig, WindowEnsemble

CFG = NetConfig(kind="mlp", hidden=(16,), dropout=0.0)
FIT = FitConfig(epochs=8, batch_size=32, lr=3e-3, weight_decay=0.0, patience=3)
STRENGTHS = (1.0, 0.1, 0.01)


def _loss(net, batch):  # noqa: ANN001, ANN202
    return ((net(batch[0]) - batch[1]) ** 2).sum(-1).mean(-1)


def _base(members: int = 2) -> WindowEnsemble:
    """An ensemble fitted on a smooth map of 5 × 6 windows."""
    rng = np.random.default_rng(0)
    w = rng.normal(size=(600, 5, 6))
    y = np.tanh(w[:, -1, :3] + 0.3 * w[:, 0, 2:5])
    net = WindowEnsemble(CFG, members, range(6), 5, np.zeros(6), np.ones(6), 3,
                         generator=torch.Generator().manual_seed(0))
    data = (to_tensor(w), to_tensor(y))
    fit_network(net, _loss, data, data, FitConfig(epochs=30, batch_size=64), 0, progress=False)
    return net


def _episodes(net: WindowEnsemble, shift: float, noise: float, n: int, seed: int) -> list:
    """``n`` 'episodes' of 40 windows: the base's own output + ``shift`` + white noise."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        w = to_tensor(rng.normal(size=(40, 5, 6)))
        with torch.no_grad():
            y = net(w).mean(0) + shift + noise * torch.from_numpy(
                rng.normal(size=(40, 3)).astype(np.float32))
        out.append((w, y))
    return out


def _cat(parts: list) -> tuple:
    return tuple(torch.cat(t) for t in zip(*parts, strict=True))


def _loo(parts: list) -> list:
    return [(_cat(parts[:i] + parts[i + 1:]), parts[i]) for i in range(len(parts))]


def _state(net) -> dict:  # noqa: ANN001
    return {k: v.clone() for k, v in net.state_dict().items()}


def test_keep_epochs_keeps_each_member_at_its_own_epoch():
    """Member e ends with the weights it has after epoch keep_epochs[e] of the same run; −1
    keeps its start; the run is the plain loop (two runs to different epochs differ)."""
    net = _base()
    start = _state(net)
    data = _cat(_episodes(net, 0.5, 0.1, 3, seed=1))
    states = {}
    for keep in ([1, 1], [3, 3], [1, 3], [-1, 3], [-1, -1]):
        net.load_state_dict(start)
        fit_network(net, _loss, data, None, FIT, 0, progress=False, keep_epochs=np.array(keep))
        states[tuple(keep)] = _state(net)
    params = dict(net.named_parameters())
    for k in params:
        torch.testing.assert_close(states[(1, 3)][k][0], states[(1, 1)][k][0])
        torch.testing.assert_close(states[(1, 3)][k][1], states[(3, 3)][k][1])
        torch.testing.assert_close(states[(-1, 3)][k][0], start[k][0])
        torch.testing.assert_close(states[(-1, -1)][k], start[k])
    assert any(not torch.allclose(states[(1, 1)][k], states[(3, 3)][k]) for k in params)


def _offset_episodes(net: WindowEnsemble, n: int, seed: int) -> list:
    """``n`` episodes of the base's own map, each with its own constant offset: nothing that
    carries over to another episode (a one-member base, so its output is the map itself)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        w = to_tensor(rng.normal(size=(40, 5, 6)))
        with torch.no_grad():
            y = net(w)[0] + to_tensor(0.5 * rng.normal(size=3)) + 0.05 * to_tensor(
                rng.normal(size=(40, 3)))
        out.append((w, y))
    return out


def test_folds_pick_per_episode_offsets_less_often_than_one_held_out_episode():
    """Per-episode offsets, 3 episodes, 20 seeds: early stopping on one held-out episode takes
    a fine-tuned candidate more often than the folds with the one-standard-error rule, and
    ends worse on fresh episodes of the same kind on average."""
    net = _base(members=1)
    start = _state(net)
    picks = {"early": 0, "folds": 0}
    ratio: dict[str, list[float]] = {"early": [], "folds": []}
    for seed in range(20):
        eps = _offset_episodes(net, 3, 100 + seed)
        fresh = _cat(_offset_episodes(net, 6, 900 + seed))
        with torch.no_grad():
            base_loss = _loss(net, fresh).item()
        for how in ("early", "folds"):
            net.load_state_dict(start)
            if how == "early":
                rec = fine_tune_network(net, _loss, _cat(eps[1:]), eps[0], FIT, 0, STRENGTHS)
            else:
                rec = fine_tune_network_folds(net, _loss, _cat(eps[1:]), _loo(eps), FIT, 0,
                                              STRENGTHS)
                assert rec[0]["folds"] == 3
            picks[how] += rec[0]["strength"] is not None
            with torch.no_grad():
                ratio[how].append(_loss(net, fresh).item() / base_loss)
            if rec[0]["strength"] is None:       # the base kept means the base's weights
                assert all(torch.equal(v, start[k]) for k, v in net.state_dict().items())
    assert picks["folds"] < picks["early"]
    assert np.mean(ratio["folds"]) < np.mean(ratio["early"])


def test_folds_learn_a_real_shift_and_the_final_fit_beats_the_base():
    """New episodes = the base's map shifted by 0.5: every member picks a candidate, and the
    network trained on all fitted episodes beats the base on fresh shifted episodes."""
    net = _base()
    eps = _episodes(net, 0.5, 0.05, 3, seed=3)
    fresh = _cat(_episodes(net, 0.5, 0.05, 4, seed=4))
    with torch.no_grad():
        before = _loss(net, fresh)
    records = fine_tune_network_folds(net, _loss, _cat(eps[1:]), _loo(eps), FIT, 0,
                                      STRENGTHS)
    assert all(r["strength"] is not None and 1 <= r["epochs"][f"{r['strength']:g}"] <= 8
               for r in records)
    assert all(r["val_loss"] < r["val_loss_base"] for r in records)
    with torch.no_grad():
        after = _loss(net, fresh)
    assert (after < 0.5 * before).all()
