"""The one-step autoregressive baseline: same interface, one frame at a time."""

import torch

from i2d_world_model.autoregressive import AutoregressiveWorldModel
from i2d_world_model.world_model import DiffDreamer


def test_similar_size_and_same_interface(tiny_cfg, batch_factory, randomize):
    ar = randomize(AutoregressiveWorldModel(tiny_cfg), scale=0.1)
    dd = DiffDreamer(tiny_cfg)
    n_ar = sum(p.numel() for p in ar.parameters())
    n_dd = sum(p.numel() for p in dd.parameters())
    assert abs(n_ar - n_dd) / n_dd < 0.1
    batch = batch_factory(tiny_cfg, b=2)
    loss, logs = ar.loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and logs['dynamics'] == 0.0  # one future frame: no frame-to-frame term
    ctx = batch['frames'][:, :tiny_cfg.context_frames]
    out = ar.imagine(ctx, batch['trajectory'], seed=3, return_clip=True)
    assert out['frames'].shape == (2, tiny_cfg.horizon, *tiny_cfg.frame_shape)
    assert out['rewards'].shape == (2, tiny_cfg.horizon)
    assert torch.equal(out['clip'][:, :tiny_cfg.context_frames], ctx)
    again = ar.imagine(ctx, batch['trajectory'], seed=3)
    assert torch.equal(out['frames'], again['frames'])
    assert not torch.equal(out['frames'], ar.imagine(ctx, batch['trajectory'], seed=4)['frames'])


def test_rollout_feeds_each_imagined_frame_into_the_next_context(tiny_cfg, batch_factory, randomize):
    ar = randomize(AutoregressiveWorldModel(tiny_cfg), scale=0.1)
    batch = batch_factory(tiny_cfg, b=1)
    ctx = batch['frames'][:, :tiny_cfg.context_frames]
    seen = []
    orig = ar.denoiser.forward

    def spy(x, sigma, current, emb):
        seen.append(x[:, :tiny_cfg.context_frames].clone())
        return orig(x, sigma, current, emb)
    ar.denoiser.forward = spy
    out = ar.imagine(ctx, batch['trajectory'], seed=0, n_steps=1, return_clip=True)
    assert len(seen) == tiny_cfg.horizon
    n = tiny_cfg.context_frames
    for i, c in enumerate(seen):  # step i's context = the clip's frames i .. i+P, in [-1, 1]
        assert torch.equal(c, out['clip'][:, i:i + n].float() / 127.5 - 1)
