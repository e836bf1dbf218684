"""Each loss term against values computed by hand on tiny tensors."""

import math

import pytest
import torch

from i2d_world_model.config import LossConfig
from i2d_world_model.edm import loss_weight
from i2d_world_model.losses import (diffusion_loss, dynamics_delta, dynamics_loss, dynamics_weight, high_pass,
                                    high_pass_mask, reward_loss, structure_loss, world_model_loss)


def frames(*fs):
    """(1, T, 1, 2, 2) clip from 2x2 nested lists."""
    return torch.tensor(fs, dtype=torch.float32).view(1, len(fs), 1, 2, 2)


def test_diffusion_loss_by_hand():
    pred = frames([[1, 2], [0, 0]], [[0, 0], [0, 3]])
    target = torch.zeros_like(pred)
    w = torch.tensor([2.0])
    assert diffusion_loss(pred, target, w).item() == pytest.approx(2.0 * (1 + 4 + 9) / 8)


def test_dynamics_delta_by_hand():
    pred = frames([[0, 0], [0, 1]], [[1, 2], [0, 0]])
    target = torch.zeros_like(pred)
    # Delta_1 = (x1 - x0) - (x^1 - x^0) = -[[1, 2], [0, -1]]; Delta^2 = [[1, 4], [0, 1]], ||.||_2 = sqrt(18)
    d = dynamics_delta(pred, target)
    assert torch.equal(d[0, 0], torch.zeros(1, 2, 2))  # first future frame gets 0
    torch.testing.assert_close(d[0, 1, 0], torch.tensor([[1.0, 4.0], [0.0, 1.0]]) / math.sqrt(18))
    torch.testing.assert_close(dynamics_weight(pred, target), 1 + d)


def test_dynamics_delta_is_normalised_per_sample_and_channel_over_time_and_space():
    torch.manual_seed(0)
    pred = torch.randn(2, 4, 3, 5, 6)
    target = torch.randn(2, 4, 3, 5, 6)
    d = dynamics_delta(pred, target)
    norms = d[:, 1:].pow(2).sum(dim=(1, 3, 4)).sqrt()  # (B, C)
    torch.testing.assert_close(norms, torch.ones(2, 3))
    # scaling one channel of one sample leaves its normalised weight unchanged
    pred2, target2 = pred.clone(), target.clone()
    pred2[1, :, 2] *= 3
    target2[1, :, 2] *= 3
    torch.testing.assert_close(dynamics_delta(pred2, target2), d)


def test_dynamics_loss_by_hand_and_equals_vista_weighting_with_diffusion():
    pred = frames([[0, 0], [0, 1]], [[1, 2], [0, 0]])
    target = torch.zeros_like(pred)
    w = torch.tensor([3.0])
    # e^2 on frame 1 = [[1, 4], [0, 0]], Delta_n^2 there = [[1, 4], [0, 1]] / sqrt(18); frame 0 weight 0
    want = 3.0 * (1 * 1 + 4 * 4) / math.sqrt(18) / 8
    assert dynamics_loss(pred, target, w).item() == pytest.approx(want)
    vista = (w.view(-1, 1, 1, 1, 1) * (pred - target) ** 2 * dynamics_weight(pred, target)).mean()
    torch.testing.assert_close(diffusion_loss(pred, target, w) + dynamics_loss(pred, target, w), vista)


def test_dynamics_weight_is_detached():
    pred = frames([[0, 0], [0, 1]], [[1, 2], [0, 0]]).requires_grad_()
    target = torch.zeros_like(pred)
    dynamics_loss(pred, target, torch.ones(1)).backward()
    d = dynamics_delta(pred.detach(), target)
    torch.testing.assert_close(pred.grad, 2 * pred.detach() * d / pred.numel())  # no gradient through Delta


def test_dynamics_is_zero_with_one_future_frame():
    pred = torch.randn(2, 1, 3, 4, 4)
    assert dynamics_loss(pred, torch.zeros_like(pred), torch.ones(2)).item() == 0.0


def test_high_pass_mask_by_hand():
    # 2x2: shifted bins (i, j) in {0,1}^2; only (1, 1) has (2i/2-1)^2+(2j/2-1)^2 = 0 <= 0.5 -> DC removed
    assert torch.equal(high_pass_mask(2, 2), torch.tensor([[1.0, 1.0], [1.0, 0.0]]))
    # 4x4: (2i/4 - 1) in {-1, -.5, 0, .5}; bins with i, j in {1, 2, 3} are zeroed (0.25+0.25 = 0.5 included)
    m = high_pass_mask(4, 4)
    want = torch.ones(4, 4)
    want[1:, 1:] = 0
    assert torch.equal(m, want)


def test_high_pass_by_hand():
    x = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    torch.testing.assert_close(high_pass(x), x - 2.5)  # 2x2: removes the mean only
    i = torch.arange(4.0)
    checker = (-1.0) ** (i[:, None] + i[None, :])  # Nyquist in both axes: kept
    stripes = ((-1.0) ** i)[:, None].expand(4, 4)  # Nyquist in h, DC in w: (-1)^2 + 0 = 1 > 0.5, kept
    low = torch.cos(math.pi / 2 * i)[:, None].expand(4, 4)  # frequency +-1 in h: 0.25 <= 0.5, removed
    torch.testing.assert_close(high_pass(checker), checker)
    torch.testing.assert_close(high_pass(stripes), stripes)
    torch.testing.assert_close(high_pass(low), torch.zeros(4, 4), atol=1e-6, rtol=0)
    torch.testing.assert_close(high_pass(torch.full((4, 4), 7.0)), torch.zeros(4, 4), atol=1e-6, rtol=0)


def test_structure_loss_by_hand():
    pred = frames([[1, 2], [3, 4]])
    target = frames([[5, 5], [5, 5]])  # HP(constant) = 0
    w = torch.tensor([2.0])
    # HP(pred) = [[-1.5, -.5], [.5, 1.5]] -> mean square = 1.25
    assert structure_loss(pred, target, w).item() == pytest.approx(2.0 * 1.25)


def test_reward_loss_by_hand():
    assert reward_loss(torch.tensor([[1.0, 2.0]]), torch.zeros(1, 2)).item() == pytest.approx(0.5 * 5 / 2)


def test_world_model_loss_masks_context_and_combines_terms():
    torch.manual_seed(0)
    n_ctx, hz = 3, 4
    target = torch.randn(2, n_ctx + hz, 3, 4, 4)
    pred = target + 0.3 * torch.randn_like(target)
    sigma = torch.tensor([0.5, 2.0])
    r_hat, r = torch.randn(2, hz), torch.randn(2, hz)
    cfg = LossConfig(lambda_dynamics=0.7, lambda_structure=0.1, lambda_reward=2.0)
    loss, logs = world_model_loss(pred, target, sigma, n_ctx, r_hat, r, cfg, 0.5)
    # context frames do not count, however wrong they are
    wild = pred.clone()
    wild[:, :n_ctx] = 1e3
    loss2, _ = world_model_loss(wild, target, sigma, n_ctx, r_hat, r, cfg, 0.5)
    torch.testing.assert_close(loss, loss2)
    w = loss_weight(sigma, 0.5)
    fut_p, fut_t = pred[:, n_ctx:], target[:, n_ctx:]
    terms = {'diffusion': diffusion_loss(fut_p, fut_t, w), 'dynamics': dynamics_loss(fut_p, fut_t, w),
             'structure': structure_loss(fut_p, fut_t, w), 'reward': reward_loss(r_hat, r)}
    for k, v in terms.items():
        assert logs[k] == pytest.approx(v.item(), rel=1e-6)
    want = terms['diffusion'] + 0.7 * terms['dynamics'] + 0.1 * terms['structure'] + 2.0 * terms['reward']
    assert loss.item() == pytest.approx(want.item(), rel=1e-6) == pytest.approx(logs['loss'], rel=1e-6)


def test_edm_loss_weight_by_hand():
    # (s^2 + sd^2) / (s sd)^2 at s = sd = 0.5: 0.5 / 0.0625 = 8; at s = 1, sd = 0.5: 1.25 / 0.25 = 5
    torch.testing.assert_close(loss_weight(torch.tensor([0.5, 1.0]), 0.5), torch.tensor([8.0, 5.0]))
