"""DiffDreamer: shapes, exact context, seeding, validation, a few optimisation steps."""

import dataclasses

import numpy as np
import pytest
import torch

from i2d_world_model import config as C
from i2d_world_model.world_model import DiffDreamer, frames_to_float, frames_to_uint8


def test_uint8_float_round_trip_is_exact():
    u = torch.arange(256, dtype=torch.uint8)
    assert torch.equal(frames_to_uint8(frames_to_float(u)), u)


def test_loss_shapes_and_logs(tiny_cfg, batch_factory):
    model = DiffDreamer(tiny_cfg)
    loss, logs = model.loss(batch_factory(tiny_cfg))
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert set(logs) == {'loss', 'diffusion', 'dynamics', 'structure', 'reward', 'termination', 'sigma'}
    assert logs['termination'] == 0.0  # no termination targets in the batch
    loss.backward()
    assert all(p.grad is not None for p in model.denoiser.parameters())
    _, logs = model.loss({k: v for k, v in batch_factory(tiny_cfg).items() if k != 'rewards'})
    assert logs['reward'] == 0.0


def test_imagine_shapes_and_context_comes_back_exactly(tiny_cfg, batch_factory, randomize):
    model = randomize(DiffDreamer(tiny_cfg), scale=0.1)
    batch = batch_factory(tiny_cfg, b=3)
    ctx = batch['frames'][:, :tiny_cfg.context_frames]
    out = model.imagine(ctx, batch['trajectory'], seed=0, return_clip=True)
    assert out['frames'].shape == (3, tiny_cfg.horizon, *tiny_cfg.frame_shape)
    assert out['frames'].dtype == torch.uint8
    assert out['rewards'].shape == (3, tiny_cfg.horizon) and out['rewards'].dtype == torch.float32
    assert torch.equal(out['clip'][:, :tiny_cfg.context_frames], ctx)
    assert torch.equal(out['clip'][:, tiny_cfg.context_frames:], out['frames'])


@pytest.mark.parametrize('edm', [C.EDMConfig(sampler='heun'), C.EDMConfig(guidance_scale=2.0)])
def test_imagine_with_heun_and_guidance(tiny_cfg, batch_factory, randomize, edm):
    model = randomize(DiffDreamer(dataclasses.replace(tiny_cfg, edm=edm)), scale=0.1)
    batch = batch_factory(tiny_cfg, b=2)
    ctx = batch['frames'][:, :tiny_cfg.context_frames]
    out = model.imagine(ctx, batch['trajectory'], seed=0, return_clip=True)
    assert torch.equal(out['clip'][:, :tiny_cfg.context_frames], ctx)


def test_imagine_is_seeded(tiny_cfg, batch_factory, randomize):
    model = randomize(DiffDreamer(tiny_cfg), scale=0.1)
    batch = batch_factory(tiny_cfg, b=2)
    ctx, traj = batch['frames'][:, :tiny_cfg.context_frames], batch['trajectory']
    a = model.imagine(ctx, traj, seed=7)
    b = model.imagine(ctx, traj, seed=7)
    c = model.imagine(ctx, traj, seed=8)
    g = torch.Generator().manual_seed(7)
    d = model.imagine(ctx, traj, seed=g)
    assert torch.equal(a['frames'], b['frames']) and torch.equal(a['rewards'], b['rewards'])
    assert torch.equal(a['frames'], d['frames'])
    assert not torch.equal(a['frames'], c['frames'])


def test_imagine_follows_the_trajectory_and_restores_train_mode(tiny_cfg, batch_factory, randomize):
    model = randomize(DiffDreamer(tiny_cfg), scale=0.1).train()
    batch = batch_factory(tiny_cfg, b=1)
    ctx, traj = batch['frames'][:, :tiny_cfg.context_frames], batch['trajectory']
    other = traj.clone()
    other[..., 1] = -other[..., 1] + 2.0
    a = model.imagine(ctx, traj, seed=0)
    b = model.imagine(ctx, other, seed=0)
    assert not torch.equal(a['frames'], b['frames'])
    assert model.training


def test_inputs_are_validated_with_clear_messages(tiny_cfg, batch_factory):
    model = DiffDreamer(tiny_cfg)
    batch = batch_factory(tiny_cfg, b=1)
    ctx, traj = batch['frames'][:, :tiny_cfg.context_frames], batch['trajectory']
    with pytest.raises(ValueError, match=r'context must have shape \(B, 6, 3, 16, 16\)'):
        model.imagine(batch['frames'][:, :5], traj)
    with pytest.raises(ValueError, match='uint8'):
        model.imagine(ctx.float(), traj)
    with pytest.raises(ValueError, match=r'trajectory must have shape \(1, 9, 2\)'):
        model.imagine(ctx, traj[:, :8])
    bad = traj.clone()
    bad[0, 3, 1] = float('nan')
    with pytest.raises(ValueError, match='NaN'):
        model.imagine(ctx, bad)
    with pytest.raises(ValueError, match='rewards must have shape'):
        model.loss({**batch, 'rewards': torch.zeros(1, 3)})
    out = model.imagine(ctx.numpy(), np.asarray(traj), seed=0)  # numpy in is fine
    assert out['frames'].shape[1] == tiny_cfg.horizon


def test_a_few_optimisation_steps_reduce_the_loss(tiny_cfg, batch_factory):
    torch.manual_seed(0)
    model = DiffDreamer(tiny_cfg)
    batch = batch_factory(tiny_cfg, b=2)
    # learnable frames: a smooth image per clip that drifts one pixel per frame
    h, w = tiny_cfg.image_height, tiny_cfg.image_width
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w + tiny_cfg.clip_frames), indexing='ij')
    img = torch.stack([xx * 8, yy * 12, (xx + yy) * 4]).clamp(0, 255)  # (3, h, w + F)
    clip = torch.stack([img[:, :, f:f + w] for f in range(tiny_cfg.clip_frames)])  # (F, 3, h, w)
    batch['frames'] = torch.stack([clip, clip.flip(-1)]).to(torch.uint8)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def evaluate():
        torch.manual_seed(123)  # same sigmas and noise every time
        with torch.no_grad():
            return np.mean([model.loss(batch)[0].item() for _ in range(4)])
    before = evaluate()
    for _ in range(40):
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = evaluate()
    assert after < 0.8 * before, (before, after)


def test_context_dropout_shows_a_still_past_in_training_only(tiny_cfg, batch_factory):
    cfg = dataclasses.replace(tiny_cfg, loss=dataclasses.replace(tiny_cfg.loss, context_dropout=0.999))
    model = DiffDreamer(cfg)
    seen = []
    real = model.denoiser.forward
    model.denoiser.forward = lambda x, *a, **k: (seen.append(x.detach().clone()), real(x, *a, **k))[1]
    batch = batch_factory(cfg)
    n = cfg.context_frames
    current = frames_to_float(batch['frames'][:, n - 1:n])
    torch.manual_seed(0)
    model.train()
    model.loss(batch)
    assert torch.equal(seen[-1][:, :n], current.expand(-1, n, -1, -1, -1))  # every past frame = the current
    model.eval()
    model.loss(batch)
    assert torch.equal(seen[-1][:, :n], frames_to_float(batch['frames'][:, :n]))  # eval: the real past


def test_stored_config_without_a_later_field_loads_with_its_default():
    d = C.default().to_dict()
    del d['loss']['context_dropout']  # a checkpoint written before the field existed
    assert C.WorldModelConfig.from_dict(d).loss.context_dropout == 0.0
    d['loss']['nonsense'] = 1
    with pytest.raises(C.ConfigError, match='nonsense'):
        C.WorldModelConfig.from_dict(d)
