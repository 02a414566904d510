"""The rollout fast paths against the models' own torch code: dense ensemble, linearised Γ."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hapticpose.control.rollout import DenseDeltaEnsemble, linearize_observe
from hapticpose.estimation.transition.mlp import MLPTransition
from tests.control.toy import LinearToyModel


def _ensemble(seed: int = 0) -> tuple[MLPTransition, torch.Tensor, torch.Tensor]:
    """An untrained 3-member MLP ensemble with data-like standardisation, and inputs."""
    rng = np.random.default_rng(seed)
    scale = np.array([0.1, 0.1, 50.0, 50.0, 30.0, 30.0])
    offset = np.array([0.25, 0.25, -90.0, 90.0, 70.0, 50.0])
    hist = (rng.standard_normal((512, 3, 6)) * scale + offset).astype(np.float32)
    hist[:, 1:] = hist[:, :1] + np.cumsum(rng.standard_normal((512, 2, 6)) * 0.05 * scale, 1)
    act = rng.uniform(-0.015, 0.02, (512, 2)).astype(np.float32)
    stats = {"diff_mean": np.full(6, 0.01), "diff_scale": 0.05 * scale,
             "cur_mean": offset, "cur_scale": scale,
             "act_mean": np.array([0.002, 0.003]), "act_scale": np.array([0.01, 0.01])}
    tr = MLPTransition(history=2)
    tr.delta_scale = 0.05 * scale
    tr.net = tr._new_net(stats, torch.Generator().manual_seed(seed)).eval()
    with torch.no_grad():
        tr.net.head.layers[-1].weight.mul_(0.3)  # keep the log-variances moderate
    return tr, torch.as_tensor(hist), torch.as_tensor(act)


@pytest.mark.parametrize("layout", DenseDeltaEnsemble.LAYOUTS)
def test_dense_ensemble_matches_torch_predict(layout):
    tr, hist, act = _ensemble()
    ref_mean, ref_var = tr.torch_predict(hist, act)
    fused = DenseDeltaEnsemble.try_build(tr, torch.float32, layout)
    assert fused is not None and fused.layout == layout
    mean, var = fused(hist, act)
    torch.testing.assert_close(mean, ref_mean, rtol=1e-4, atol=1e-5 * float(ref_mean.abs().max()))
    torch.testing.assert_close(var, ref_var, rtol=1e-4, atol=1e-5 * float(ref_var.abs().max()))
    mean_only, none = fused(hist, act, with_var=False)
    assert none is None
    torch.testing.assert_close(mean_only, ref_mean, rtol=1e-4,
                               atol=1e-5 * float(ref_mean.abs().max()))
    # bf16 hidden layers: within a percent of the output scale.
    m16, v16 = DenseDeltaEnsemble(tr, torch.bfloat16, layout)(hist, act)
    assert float((m16 - ref_mean).abs().max()) < 0.02 * float(ref_mean.abs().max())
    assert float(((v16 - ref_var) / ref_var).abs().median()) < 0.05


@pytest.mark.parametrize("layout", DenseDeltaEnsemble.LAYOUTS)
def test_dense_ensemble_folds_a_column_subset(layout):
    """Members reading only some feature columns: the folded input map ignores the others."""
    from hapticpose.estimation.transition.nets import DeltaEnsemble

    tr, hist, act = _ensemble(seed=2)
    cols = [0, 2, 3, 5]
    stats = {k: v[:len(cols)] if k.startswith(("diff", "cur")) else v
             for k, v in tr.net.input.stats().items()}
    tr.net = DeltaEnsemble(3, 3, cols, stats, (32, 32), 12,
                           generator=torch.Generator().manual_seed(2)).eval()
    with torch.no_grad():
        tr.net.head.layers[-1].weight.mul_(0.3)  # keep the log-variances moderate
    ref_mean, ref_var = tr.torch_predict(hist, act)
    fused = DenseDeltaEnsemble.try_build(tr, torch.float32, layout)
    mean, var = fused(hist, act)
    torch.testing.assert_close(mean, ref_mean, rtol=1e-4, atol=1e-5 * float(ref_mean.abs().max()))
    torch.testing.assert_close(var, ref_var, rtol=1e-4, atol=1e-5 * float(ref_var.abs().max()))
    moved = hist.clone()
    moved[..., [1, 4]] += 100.0
    torch.testing.assert_close(fused(moved, act)[0], mean)


def test_dense_ensemble_refuses_other_structures():
    tr, _, _ = _ensemble()
    tr.net.train()
    assert DenseDeltaEnsemble.try_build(tr) is None
    assert DenseDeltaEnsemble.try_build(object()) is None
    with pytest.raises(ValueError, match="layout"):
        DenseDeltaEnsemble.try_build(tr, torch.float32, "diagonal")


def test_dense_ensemble_layout_follows_the_fused_bf16_op():
    tr, _, _ = _ensemble()
    fused = DenseDeltaEnsemble(tr, torch.float32)
    assert fused.layout == "members"   # float32: the block-diagonal form does E× the work
    assert fused.layers[0].fused is False


class _QuadraticGamma(LinearToyModel):
    """Γ_x = 100·(newest q1) + 50·(q1 two rows back)²: a known Jacobian that uses older rows."""

    def observe(self, window, glance=None):
        out = super().observe(window, glance)
        out[:, 0] = out[:, 0] + 50.0 * window[:, -3, 0] ** 2
        return out


def test_linearisation_has_the_known_jacobian():
    model = _QuadraticGamma()
    buf = torch.zeros((model.buffer_length, 6))
    buf[:, 0] = torch.tensor([0.2, 0.3, 0.4])
    lin = linearize_observe(model, buf)
    expected = torch.zeros((3, 3, 6))
    expected[0, -1, 0] = expected[1, -1, 1] = 100.0
    expected[0, -3, 0] = 100.0 * 0.2                       # d(50 q²)/dq at q = 0.2
    torch.testing.assert_close(lin.jacobian, expected, atol=1e-2, rtol=1e-3)
    torch.testing.assert_close(lin.pose, model.observe(buf[None])[0])
    # The expansion is exact to first order: error ∝ step² (50·δ² for a δ change of q1 at -3).
    moved = buf.clone()
    moved[0, 0] += 0.01
    err = float((lin(moved[None]) - model.observe(moved[None]))[0, 0].abs())
    assert abs(err - 50.0 * 0.01 ** 2) < 1e-3


def test_folded_critic_matches_torch_sigma():
    from hapticpose.control.rollout import FoldedWindowMLP
    from hapticpose.estimation.critic.nll import NLLCritic
    from hapticpose.estimation.observation.nets import NetConfig, WindowEnsemble

    rng = np.random.default_rng(1)
    cols = [0, 1, 2, 3]                          # a feature set without the FlX columns
    scale = np.array([0.1, 0.1, 50.0, 50.0])
    offset = np.array([0.25, 0.25, -90.0, 90.0])
    net = WindowEnsemble(NetConfig(kind="mlp", hidden=(32, 32)), 1, cols, 5, offset, scale, 3,
                         generator=torch.Generator().manual_seed(1)).eval()
    critic = NLLCritic.__new__(NLLCritic)
    critic.net = net
    critic.err_scale = np.array([3.0, 2.0, 0.05])
    critic.calibration = np.array([1.1, 0.9, 1.0])
    windows = torch.as_tensor(rng.standard_normal((256, 5, 6)) * 30.0, dtype=torch.float32)
    windows[..., :2] = windows[..., :2] / 300.0 + 0.25
    ref = critic.torch_sigma(windows)
    folded = FoldedWindowMLP.try_build_critic(critic, torch.float32)
    assert folded is not None
    torch.testing.assert_close(folded.sigma(windows), ref, rtol=1e-4, atol=1e-5)
    # FlX columns (4, 5) are unused: changing them changes nothing.
    moved = windows.clone()
    moved[..., 4:] += 100.0
    torch.testing.assert_close(folded.sigma(moved), ref, rtol=1e-4, atol=1e-5)
    b16 = FoldedWindowMLP.try_build_critic(critic, torch.bfloat16).sigma(windows)
    assert float(((b16 - ref) / ref).abs().max()) < 0.05
    critic.net = WindowEnsemble(NetConfig(kind="lstm", hidden=(8,), lstm_hidden=8), 1, cols, 5,
                                offset, scale, 3).eval()  # an LSTM critic is not folded
    assert FoldedWindowMLP.try_build_critic(critic) is None


def test_folded_critic_takes_the_glance_as_a_bias():
    """A glance critic (feature sets 8/9): one glance row for all windows, as in a rollout."""
    from hapticpose.control.rollout import FoldedWindowMLP
    from hapticpose.estimation.critic.nll import NLLCritic
    from hapticpose.estimation.observation.nets import NetConfig, WindowEnsemble

    rng = np.random.default_rng(2)
    scale = np.array([0.1, 0.1, 50.0, 50.0, 30.0, 30.0])
    offset = np.array([0.25, 0.25, -90.0, 90.0, 70.0, 50.0])
    net = WindowEnsemble(NetConfig(kind="mlp", hidden=(32, 32)), 1, range(6), 5, offset, scale,
                         3, np.array([0.0, 120.0, 0.5, 0.5]), np.array([20.0, 20.0, 0.5, 0.5]),
                         torch.Generator().manual_seed(2)).eval()
    critic = NLLCritic.__new__(NLLCritic)
    critic.net = net
    critic.err_scale = np.array([3.0, 2.0, 0.05])
    critic.calibration = np.array([1.0, 1.0, 1.0])
    windows = torch.as_tensor(rng.standard_normal((128, 5, 6)) * scale + offset,
                              dtype=torch.float32)
    folded = FoldedWindowMLP.try_build_critic(critic, torch.float32)
    for glance in (torch.tensor([3.0, 125.0, 0.2]), torch.tensor([-8.0, 110.0, -1.0])):
        ref = critic.torch_sigma(windows, glance.expand(128, 3))
        torch.testing.assert_close(folded.sigma(windows, glance), ref, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(folded.sigma(windows, torch.tensor([3.0, 125.0, 0.2])), ref)
    with pytest.raises(ValueError, match="glance"):
        folded.sigma(windows)


@pytest.mark.parametrize("relu", [True, False])
def test_dense_layer_narrow_outputs_take_the_transposed_product(relu: bool):
    """A layer of at most NARROW_OUT outputs computes (wᵀ xᵀ)ᵀ: the same numbers, a view."""
    from hapticpose.estimation.inference.dense import NARROW_OUT, DenseLayer

    gen = torch.Generator().manual_seed(5)
    x = torch.randn((500, 64), generator=gen)
    for out_dim in (3, NARROW_OUT, NARROW_OUT + 1):
        w, b = torch.randn((64, out_dim), generator=gen), torch.randn(out_dim, generator=gen)
        ref = x @ w + b
        ref = torch.relu(ref) if relu else ref
        layer = DenseLayer(w, b, relu, torch.float32, fused=False)
        out = layer(x)
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
        assert out.shape == (500, out_dim)
        assert out.is_contiguous() == (out_dim > NARROW_OUT)
        other = torch.randn(out_dim, generator=gen)           # a bias passed per call
        expected = x @ w + other
        torch.testing.assert_close(layer(x, other), torch.relu(expected) if relu else expected,
                                   rtol=1e-5, atol=1e-5)


def test_dense_layer_fused_path_matches_addmm():
    from hapticpose.estimation.inference.dense import DenseLayer

    gen = torch.Generator().manual_seed(3)
    w, b = torch.randn((40, 24), generator=gen), torch.randn(24, generator=gen)
    x = torch.randn((300, 40), generator=gen)
    ref = torch.relu(x @ w + b)
    for dtype in (torch.float32, torch.bfloat16):
        for fused in (True, False):
            layer = DenseLayer(w, b, True, dtype, fused=fused)
            out = layer(x.to(dtype)).float()
            tol = 1e-5 if dtype == torch.float32 else 0.03 * float(ref.abs().max())
            assert float((out - ref).abs().max()) < tol, (dtype, fused, layer.fused)
    plain = DenseLayer(w, b, False, torch.bfloat16)
    fused_out = plain(x.to(torch.bfloat16))
    unfused_out = DenseLayer(w, b, False, torch.bfloat16, fused=False)(x.to(torch.bfloat16))
    # the oneDNN op and addmm accumulate in float32: at most an output rounding apart
    assert float((fused_out.float() - unfused_out.float()).abs().max()) < 0.02 * float(
        unfused_out.float().abs().max())
    with pytest.raises(ValueError, match="expects"):
        plain(x)                                  # float32 input to a bf16 layer
    with pytest.raises(ValueError, match="weight"):
        DenseLayer(w, b[:3], True)


def test_rollout_model_passes_the_episode_start_to_a_start_relative_gamma():
    """MPC rollouts of a --relative-angles set: float32, bf16 and the controller's first push."""
    from hapticpose.control.mpc import MPCConfig, RandomShootingMPC
    from hapticpose.control.rollout import ModelSetRolloutModel
    from hapticpose.estimation.observation.windows import ModelInputError, make_windows
    from hapticpose.estimation.training import TrainConfig, train
    from tests.models.test_start_relative import synthetic_episodes

    eps = synthetic_episodes(n=24, rows=30, seed=8)
    models, _ = train(TrainConfig(features=7, observation="lstm", epochs=2, members=3,
                                  relative_angles=True, progress=False), episodes=eps)
    ep = eps[2]
    windows = torch.as_tensor(make_windows(ep.features, 5), dtype=torch.float32)
    start = torch.tensor(ep.features[:1], dtype=torch.float32).expand(len(windows), 6)
    ref = models.torch_observe(windows, start=start)
    for bf16 in (False, True):
        model = ModelSetRolloutModel(models, bf16=bf16)
        with pytest.raises(ModelInputError, match="begin_episode"):
            model.observe(windows)
        model.begin_episode(ep.features[0])
        big = torch.cat([windows] * 3)                      # > fused_max_batch
        out = model.observe(big)[:len(windows)]
        tol = 1e-4 if not bf16 else 0.5                     # mm; bf16 rounding
        assert float((out[:, :2] - ref[:, :2]).abs().max()) < tol
    ctrl = RandomShootingMPC(ModelSetRolloutModel(models), MPCConfig(samples=16, horizon=3),
                             np.array([-0.015, -0.015]), np.array([0.02, 0.02]))
    ctrl.reset(ep.pose[0, :2] + 5.0)
    ctrl.act(ep.features[0], ep.pose[0], np.eye(3))
    np.testing.assert_array_equal(ctrl.model._start.numpy(), ep.features[0].astype(np.float32))
