"""Fourier trajectory embedding: exact values, layout, scaling, training dropout."""

import math

import torch

from i2d_world_model.config import TrajectoryConfig
from i2d_world_model.fourier import TrajectoryEmbedding, fourier_embed


def test_values_and_layout_by_hand():
    p = torch.tensor([[[0.5, 0.25]]])  # (B=1, H=1, 2)
    got = fourier_embed(p, 2)[0, 0]
    r = math.sqrt(0.5)
    want = [0.5, 0.25,                  # p
            1.0, r, 0.0, 1.0,           # sin(pi p_x), sin(pi p_y), sin(2 pi p_x), sin(2 pi p_y)
            0.0, r, -1.0, 0.0]          # cos(...) in the same order
    assert got.shape == (10,)
    torch.testing.assert_close(got, torch.tensor(want), atol=1e-6, rtol=0)


def test_zero_frequencies_is_identity():
    p = torch.randn(2, 9, 2)
    assert torch.equal(fourier_embed(p, 0), p)


def test_module_scales_coordinates_and_has_the_documented_width():
    cfg = TrajectoryConfig(n_frequencies=3, coord_scale=(0.1, 0.5))
    emb = TrajectoryEmbedding(cfg).eval()
    traj = torch.tensor([[[1.0, 0.5], [2.0, -1.0]]])  # (1, 2, 2)
    out = emb(traj)
    assert out.shape == (1, 2, cfg.embed_dim) == (1, 2, 14)
    torch.testing.assert_close(out, fourier_embed(traj * torch.tensor([0.1, 0.5]), 3))


def test_dropout_zeroes_whole_samples_only_in_training():
    emb = TrajectoryEmbedding(TrajectoryConfig(n_frequencies=2, dropout=0.5))
    traj = torch.rand(400, 9, 2) + 0.5  # no coordinate is 0, so a kept row is never all zeros
    torch.manual_seed(0)
    out = emb.train()(traj)
    dropped = (out == 0).flatten(1).all(1)
    kept = (out != 0).flatten(1).any(1)
    assert torch.equal(dropped, ~kept)  # all-or-nothing per sample
    assert 0.35 < dropped.float().mean() < 0.65
    assert not (emb.eval()(traj) == 0).flatten(1).all(1).any()
