"""The video U-Net: shapes, temporal mixing, per-frame trajectory conditioning."""

import dataclasses

import pytest
import torch

from i2d_world_model.config import VideoUNetConfig
from i2d_world_model.video_unet import TemporalAttention, TemporalConv, VideoUNet

N_CTX, HZ, D = 3, 4, 6


def make(randomize, **kw):
    cfg = dataclasses.replace(VideoUNetConfig(channels=(8, 16), cond_dim=16, norm_groups=4, temporal_heads=2), **kw)
    return randomize(VideoUNet(cfg, n_frames=N_CTX + HZ, horizon=HZ, traj_dim=D)).eval()


def inputs(b=2, size=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, N_CTX + HZ, 3, size, size, generator=g)
    c_noise = torch.randn(b, N_CTX + HZ, generator=g)
    is_ctx = torch.zeros(b, N_CTX + HZ, dtype=torch.bool)
    is_ctx[:, :N_CTX] = True
    return x, c_noise, is_ctx, x[:, N_CTX - 1], torch.randn(b, HZ, D, generator=g)


@pytest.mark.parametrize('kw', [dict(), dict(temporal_kind='conv'), dict(patch_size=1),
                                dict(channels=(8, 16, 16), blocks_per_level=2, temporal_from_level=0)])
def test_output_shape(randomize, kw):
    net = make(randomize, **kw)
    x, cn, ctx, cur, emb = inputs()
    assert net(x, cn, ctx, cur, emb).shape == x.shape


@pytest.mark.parametrize('layer', [TemporalAttention(8, 5, 2, 4), TemporalConv(8, 3, 4)])
def test_temporal_layers_keep_shape_and_mix_frames_of_one_clip_only(randomize, layer):
    randomize(layer)
    x = torch.randn(2 * 5, 8, 3, 3)
    y = layer(x, 5)
    assert y.shape == x.shape
    x2 = x.clone()
    x2.view(2, 5, 8, 3, 3)[0, 1, :, 0, 0] += 1.0  # one frame, one position, sample 0
    diff = (layer(x2, 5) - y).view(2, 5, 8, 3, 3).abs().sum(2)  # (2, 5, 3, 3)
    assert diff[0, 0, 0, 0].item() > 0 and diff[0, 2, 0, 0].item() > 0  # reaches the neighbouring frames
    assert diff[1].max().item() == 0  # never another clip of the batch


def test_frames_interact_and_each_waypoint_steers_the_frames(randomize):
    net = make(randomize)
    x, cn, ctx, cur, emb = inputs()
    y = net(x, cn, ctx, cur, emb)
    x2 = x.clone()
    x2[:, N_CTX + 1] += 1.0  # change one future frame
    y2 = net(x2, cn, ctx, cur, emb)
    assert (y2 - y)[:, N_CTX + 3].abs().max() > 1e-4  # reaches another frame (temporal layers)
    emb2 = emb.clone()
    emb2[:, 2] += 1.0  # change waypoint 2
    y3 = net(x, cn, ctx, cur, emb2)
    assert (y3 - y)[:, N_CTX + 2].abs().max() > 1e-4


def test_context_flag_replaces_the_noise_embedding(randomize):
    net = make(randomize)
    x, cn, ctx, cur, emb = inputs()
    cn2 = cn.clone()
    cn2[:, :N_CTX] = 123.0  # ignored where is_context
    torch.testing.assert_close(net(x, cn, ctx, cur, emb), net(x, cn2, ctx, cur, emb))


def test_zero_initialised_output_at_construction():
    net = VideoUNet(VideoUNetConfig(channels=(8, 16), cond_dim=16, norm_groups=4, temporal_heads=2),
                    n_frames=N_CTX + HZ, horizon=HZ, traj_dim=D)
    x, cn, ctx, cur, emb = inputs()
    assert net(x, cn, ctx, cur, emb).abs().max().item() == 0.0  # so D = c_skip * x at start
