"""The latent world model (latent_world_model.py) and its frame autoencoder (frame_autoencoder.py)."""
from __future__ import annotations

import pytest
import torch

from i2d_policy.actions import DEFAULT_ACTION_SPACE
from i2d_world_model import config as C
from i2d_world_model.checkpoint import CheckpointError, load_any, model_for_config, stored_kind
from i2d_world_model.dataset import BagClipDataset
from i2d_world_model.frame_autoencoder import (FrameAutoencoder, load_autoencoder, reconstruction_psnr,
                                               save_autoencoder, train_autoencoder)
from i2d_world_model.imagination_env import ImaginationEnv
from i2d_world_model.imagination_policy_env import ImaginationEnvConfig, ImaginationPolicyEnv
from i2d_world_model.latent_world_model import LatentClips, LatentWorldModel
from i2d_world_model.world_model import DiffDreamer

from .conftest import make_batch, randomize_
from .synthetic_bag import write_bag

pytestmark = pytest.mark.usefixtures('one_thread')   # (conftest.py)


def tiny(seed: int = 0, future_frames: str = 'rollout') -> LatentWorldModel:
    torch.manual_seed(seed)
    cfg = C.tiny_latent().replace(future_frames=future_frames)
    return randomize_(LatentWorldModel(cfg), seed=seed, scale=0.1).eval()


MODES = pytest.mark.parametrize('future_frames', ['rollout', 'direct'])


def frames_of(b: int, t: int, size: int = 16, seed: int = 0) -> torch.Tensor:
    """Smooth synthetic frames (horizontal stripes at a per-clip phase), (b, t, 3, size, size) uint8."""
    g = torch.Generator().manual_seed(seed)
    phase = torch.rand(b, 1, 1, 1, 1, generator=g) * 6.28
    rows = torch.arange(size).view(1, 1, 1, size, 1).float()
    steps = torch.arange(t).view(1, t, 1, 1, 1).float()
    colour = torch.tensor([1.0, 0.6, 0.3]).view(1, 1, 3, 1, 1)
    x = 127.5 + 100 * torch.sin(rows * 0.7 + phase + steps * 0.3) * colour
    return x.expand(b, t, 3, size, size).round().to(torch.uint8).contiguous()


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    return write_bag(tmp_path_factory.mktemp('latent_bag') / 'syn', [(200, 'collision'), (160, 'time_limit')],
                     size=(16, 16))


@pytest.fixture(scope='module')
def contexts(bag):
    cfg = C.tiny_latent()
    return BagClipDataset(bag, past_frames=cfg.past_frames, horizon=cfg.horizon, size=(16, 16), pad_start=True,
                          trajectory='plan')


def test_presets_and_older_configs():
    cfg = C.latent()
    assert cfg.space == 'latent' and cfg.latent_shape == (8, 16, 16) and cfg.edm.n_sampling_steps == 1
    assert C.WorldModelConfig.from_dict(cfg.to_dict()) == cfg and cfg.future_frames == 'direct'
    with pytest.raises(C.ConfigError, match='future_frames'):
        cfg.replace(future_frames='sideways')
    old = C.default().to_dict()
    del old['latent']                          # a checkpoint written before the latent model existed
    assert C.WorldModelConfig.from_dict(old) == C.default()
    with pytest.raises(C.ConfigError, match='space'):
        C.default().replace(space='voxel')
    with pytest.raises(ValueError, match="space 'latent'"):
        LatentWorldModel(C.default())
    with pytest.raises(ValueError, match='external'):
        LatentWorldModel(C.tiny_latent(), state_encoder=lambda f: torch.zeros(len(f), 8))


def test_autoencoder_round_trip_shapes_and_normalisation():
    cfg = C.tiny_latent().latent
    ae = randomize_(FrameAutoencoder(cfg), scale=0.1).eval()
    x = frames_of(6, 4).flatten(0, 1)                      # (24, 3, 16, 16)
    ae.fit_normalisation(x)
    z = ae.encode(x)
    assert z.shape == (24, cfg.channels, 4, 4) and z.dtype == torch.float32
    per_channel = z.transpose(0, 1).flatten(1)
    assert per_channel.mean(1).abs().max() < 1e-3                    # standardised ...
    assert (per_channel.std(1) - cfg.latent_std).abs().max() < 1e-3  # ... to latent_std
    y = ae.frames(z)
    assert y.shape == x.shape and y.dtype == torch.uint8
    assert torch.allclose(ae.decode(z), ae.decode(ae.encode(x.float() / 127.5 - 1)))   # uint8 or float input


def test_autoencoder_training_lowers_the_reconstruction_error(tmp_path):
    cfg = C.tiny_latent().latent
    frames = frames_of(16, 4, seed=1).flatten(0, 1)
    torch.manual_seed(0)
    before = reconstruction_psnr(FrameAutoencoder(cfg).eval(), frames)
    ae, rows = train_autoencoder(frames, cfg, minutes=0, steps=150, batch=16, lr=3e-3, noise_std=0.0,
                                 log=lambda s: None)
    after = reconstruction_psnr(ae, frames)
    assert rows[-1]['step'] == 150 and rows[-1]['loss'] < 0.5 * rows[0]['loss']
    assert after > before + 5.0, (before, after)
    save_autoencoder(tmp_path / 'ae.pt', ae, {'steps': 150})
    again = load_autoencoder(tmp_path / 'ae.pt')
    assert torch.equal(again.encode(frames[:4]), ae.encode(frames[:4]))
    with pytest.raises(ValueError, match='not a frame-autoencoder'):
        torch.save({'format': 'x'}, tmp_path / 'bad.pt')
        load_autoencoder(tmp_path / 'bad.pt')


@MODES
def test_imagine_shapes_determinism_and_partial_horizon(future_frames):
    model = tiny(future_frames=future_frames)
    cfg = model.config
    batch = make_batch(cfg, b=3)
    ctx = batch['frames'][:, :cfg.context_frames]
    out = model.imagine(ctx, batch['trajectory'], seed=5, return_clip=True)
    assert out['frames'].shape == (3, cfg.horizon, *cfg.frame_shape) and out['frames'].dtype == torch.uint8
    assert out['rewards'].shape == out['terminations'].shape == (3, cfg.horizon)
    assert out['latents'].shape == (3, cfg.horizon, *cfg.latent_shape)
    assert torch.equal(out['clip'][:, :cfg.context_frames], ctx)
    assert ((out['terminations'] >= 0) & (out['terminations'] <= 1)).all()
    same = model.imagine(ctx, batch['trajectory'], seed=5)
    assert all(torch.equal(out[k], same[k]) for k in ('frames', 'rewards', 'latents'))
    other = model.imagine(ctx, batch['trajectory'], seed=6)
    assert not torch.equal(out['latents'], other['latents'])
    first = model.imagine(ctx, batch['trajectory'], seed=5, n_frames=1,
                          context_latents=model.encode_frames(ctx))
    assert first['frames'].shape == (3, 1, *cfg.frame_shape) and first['rewards'].shape == (3, 1)
    assert torch.allclose(first['latents'][:, 0], out['latents'][:, 0], atol=1e-5)
    assert torch.allclose(first['rewards'][:, 0], out['rewards'][:, 0], atol=1e-5)
    with pytest.raises(ValueError, match='n_frames'):
        model.imagine(ctx, batch['trajectory'], n_frames=cfg.horizon + 1)
    with pytest.raises(ValueError, match='context_latents'):
        model.imagine(ctx, batch['trajectory'], context_latents=torch.zeros(3, 2, *cfg.latent_shape))


@MODES
def test_the_trajectory_reaches_the_imagined_frame(future_frames):
    model = tiny(future_frames=future_frames)
    cfg = model.config
    batch = make_batch(cfg, b=2)
    ctx = batch['frames'][:, :cfg.context_frames]
    left, right = batch['trajectory'].clone(), batch['trajectory'].clone()
    left[..., 1] = torch.linspace(0.2, 1.8, cfg.horizon)
    right[..., 1] = -left[..., 1]
    a = model.imagine(ctx, left, seed=0)['latents']
    b = model.imagine(ctx, right, seed=0)['latents']
    assert (a - b).abs().mean() > 1e-5    # float noise is ~1e-7; these differ by ~1e-4 at this init


@MODES
def test_loss_decreases_on_a_tiny_synthetic_set_and_the_autoencoder_stays_frozen(future_frames):
    torch.manual_seed(0)
    model = LatentWorldModel(C.tiny_latent().replace(future_frames=future_frames))
    cfg = model.config
    frames = frames_of(8, cfg.clip_frames, seed=2)
    traj = torch.zeros(8, cfg.horizon, 2)
    traj[..., 0] = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
    batch = {'frames': frames, 'trajectory': traj, 'rewards': torch.full((8, cfg.horizon), 3.0),
             'terminations': torch.zeros(8, cfg.horizon)}
    model.autoencoder.fit_normalisation(frames.flatten(0, 1))
    ae_before = {k: v.clone() for k, v in model.autoencoder.state_dict().items()}

    def fixed_loss() -> float:   # same steps, noise levels and noise each time
        torch.manual_seed(123)
        with torch.no_grad():
            return model.loss(batch)[0].item()
    start = fixed_loss()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    model.train()
    for _ in range(60):
        loss, logs = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    end = fixed_loss()
    assert end < 0.5 * start, (start, end)
    assert logs['dynamics'] == 0.0 and logs['reward'] >= 0
    assert all(torch.equal(v, model.autoencoder.state_dict()[k]) for k, v in ae_before.items())
    assert not model.autoencoder.training
    z = model.encode_frames(frames)                 # given latents = encoded frames: the same loss
    torch.manual_seed(7)
    a = model.loss(batch)[0].item()
    torch.manual_seed(7)
    b = model.loss({**batch, 'latents': z})[0].item()
    assert abs(a - b) < 1e-5


def test_checkpoint_save_load_and_dispatch(tmp_path):
    model = tiny()
    cfg = model.config
    path = model.save(tmp_path / 'latent.pt', extra={'step': 3})
    assert stored_kind(path) == 'latent'
    loaded = load_any(path)
    assert isinstance(loaded, LatentWorldModel) and loaded.checkpoint_extra == {'step': 3}
    batch = make_batch(cfg, b=2)
    ctx = batch['frames'][:, :cfg.context_frames]
    a = model.imagine(ctx, batch['trajectory'], seed=1)
    b = loaded.imagine(ctx, batch['trajectory'], seed=1)
    assert all(torch.equal(a[k], b[k]) for k in ('frames', 'rewards', 'terminations'))
    assert torch.equal(loaded.autoencoder.scale, model.autoencoder.scale)
    with pytest.raises(CheckpointError, match="'latent' model"):
        DiffDreamer.load(path)
    direct = LatentWorldModel(cfg.replace(future_frames='direct'))   # what a rollout model may start
    direct.load_weights(path)
    assert torch.equal(direct.denoiser.net.stem.weight, model.denoiser.net.stem.weight)
    assert isinstance(model_for_config(C.tiny()), DiffDreamer)
    assert isinstance(model_for_config(C.tiny_latent()), LatentWorldModel)


def test_latent_clips_carry_the_encoded_frames(contexts):
    model = tiny()
    clips = LatentClips(contexts, model)
    assert len(clips) == len(contexts)
    for i in (0, len(clips) // 2, len(clips) - 1):
        item = clips[i]
        want = model.encode_frames(item['frames'][None])[0]
        assert item['latents'].shape == (model.config.clip_frames, *model.config.latent_shape)
        assert torch.allclose(item['latents'], want, atol=1e-5)


@MODES
def test_imagination_env_keeps_a_latent_window(future_frames):
    model = tiny(future_frames=future_frames)
    cfg = model.config
    batch = make_batch(cfg, b=2)
    env = ImaginationEnv(model, stride=1, seed=0)
    env.reset(batch['frames'][:, :cfg.context_frames])
    assert env.latent and env.latents.shape == (2, cfg.context_frames, *cfg.latent_shape)
    window, reward, info = env.step(batch['trajectory'])
    assert window.shape == (2, cfg.context_frames, *cfg.frame_shape) and reward.shape == (2,)
    assert info['frames'].shape == (2, 1, *cfg.frame_shape)           # only the frame that is kept
    assert torch.equal(window[:, -1], info['frames'][:, 0])
    assert torch.allclose(env.latents[:, :-1], model.encode_frames(batch['frames'][:, 1:cfg.context_frames]),
                          atol=1e-5)


def test_imagination_policy_env_with_the_latent_model_follows_the_protocol(contexts):
    model = tiny()
    env = ImaginationPolicyEnv(model, contexts, 3, DEFAULT_ACTION_SPACE, ImaginationEnvConfig(episode_length=3),
                               context_length=3, image_size=(16, 16))
    obs = env.reset(0)
    assert obs.shape == (3, 4, 3, 16, 16) and obs.dtype == torch.uint8
    g = torch.Generator().manual_seed(0)
    plans = [torch.randint(0, 11, (3, 9), generator=g) for _ in range(6)]
    ends = 0
    for k in range(2):
        obs, reward, term, trunc, info = env.step(plans[k])
        assert obs.shape == (3, 4, 3, 16, 16) and reward.shape == (3,) and torch.isfinite(reward).all()
        assert term.dtype == torch.bool and trunc.dtype == torch.bool
        assert info['ticks'].tolist() == [10, 10, 10]
    state = env.get_state()
    assert state['latents'].shape == (3, 6, *model.config.latent_shape)
    torch.save(state, '/dev/null')
    first = []
    for k in range(2, 6):     # past the episode length: automatic resets re-encode the new contexts
        o, r, te, tr, inf = env.step(plans[k])
        ends += int((te | tr).sum())
        first.append((o, r, te, tr))
    assert ends >= 3
    env2 = ImaginationPolicyEnv(model, contexts, 3, DEFAULT_ACTION_SPACE, ImaginationEnvConfig(episode_length=3),
                                context_length=3, image_size=(16, 16))
    env2.reset(99)
    env2.set_state(state)
    for k in range(2, 6):
        o, r, te, tr, _ = env2.step(plans[k])
        want = first[k - 2]
        assert torch.equal(o, want[0]) and torch.equal(r, want[1])
        assert torch.equal(te, want[2]) and torch.equal(tr, want[3])
    for i in range(3):   # the latent window is the one of the frames the episode started from (or imagined)
        assert env._imagination.latents[i].shape == (6, *model.config.latent_shape)


def test_train_world_model_latent_needs_an_autoencoder_trains_and_resumes(bag, tmp_path, capsys):
    from i2d_world_model import train_world_model as T
    cfg = C.tiny_latent().latent
    ae, _ = train_autoencoder(frames_of(4, 4).flatten(0, 1), cfg, minutes=0, steps=5, batch=4, log=lambda s: None)
    save_autoencoder(tmp_path / 'ae.pt', ae)
    common = ['--bags', str(bag), '--preset', 'tiny_latent', '--model', 'latent', '--trajectory', 'plan',
              '--batch-size', '2', '--log-every', '1', '--eval-every', '3', '--ckpt-every', '3', '--val-batches', '1',
              '--device', 'cpu', '--no-tensorboard']
    with pytest.raises(SystemExit, match='needs --autoencoder'):
        T.main(common + ['--out', str(tmp_path / 'none'), '--steps', '1'])
    with pytest.raises(SystemExit):
        T.main(['--bags', str(bag), '--preset', 'tiny', '--model', 'latent', '--out', str(tmp_path / 'x')])
    out = tmp_path / 'run'
    assert T.main(common + ['--out', str(out), '--steps', '3', '--autoencoder', str(tmp_path / 'ae.pt'),
                            '--future-frames', 'direct']) == 0
    model = load_any(out / 'model.pt')
    assert isinstance(model, LatentWorldModel) and model.checkpoint_extra['step'] == 3
    assert model.config.future_frames == 'direct'      # tiny_latent's own is 'rollout'
    assert all(torch.equal(v, model.autoencoder.state_dict()[k]) for k, v in ae.state_dict().items())   # frozen
    assert T.main(common + ['--out', str(out), '--steps', '5', '--resume', '--future-frames', 'direct']) == 0
    assert load_any(out / 'model.pt').checkpoint_extra['step'] == 5
    assert 'latents of the recorded frames encoded' in capsys.readouterr().out
    # --init-from with --autoencoder: the checkpoint's weights, the other autoencoder (frozen)
    other, _ = train_autoencoder(frames_of(4, 4).flatten(0, 1), cfg, minutes=0, steps=7, batch=4, seed=1,
                                 log=lambda s: None)
    save_autoencoder(tmp_path / 'ae2.pt', other)
    warm = tmp_path / 'warm'
    assert T.main(common + ['--out', str(warm), '--steps', '1', '--init-from', str(out / 'model.pt'),
                            '--autoencoder', str(tmp_path / 'ae2.pt'), '--future-frames', 'direct']) == 0
    got = load_any(warm / 'model.pt').autoencoder.state_dict()
    assert all(torch.equal(v, got[k]) for k, v in other.state_dict().items())
    assert not all(torch.equal(v, got[k]) for k, v in ae.state_dict().items())


def test_bench_imagination_reports_both_sides_in_one_run(bag, tmp_path):
    from i2d_world_model import bench_imagination as B
    model = tiny()
    model.save(tmp_path / 'latent.pt')
    out = tmp_path / 'report.md'
    assert B.main(['--models', f'latent={tmp_path / "latent.pt"}', 'pixel=preset:tiny', '--contexts', str(bag),
                   '--batches', '1', '2', '--steps', '1', '--rounds', '2', '--scenarios', 'test_traffic',
                   '--parts', '--part-repeats', '1', '--unet-sizes', '--out', str(out)]) == 0
    text = out.read_text()
    assert '| batch (sub-envs) | simulator | latent | pixel |' in text
    rows = [r for r in text.splitlines() if r.startswith('| 1 |') or r.startswith('| 2 |')]
    assert len(rows) == 2 and all(r.count('x |') == 2 for r in rows)
    assert 'denoiser call (1 latent frame)' in text and 'denoiser call (15 frames)' in text
    assert '/proc/loadavg' in text and 'latent 8x16x16, 1 frame, context on channels (latent) | 2 |' in text


def test_direct_frames_do_not_depend_on_the_frames_before_them():
    """'direct': frame k comes from the recorded context and pose k. With the same weights, frame 1 is
    the same call in both modes (what stride-1 imagination uses) and the later frames differ (in
    'rollout' they feed each other); a path changed after step 5 leaves frames 1..5 alone."""
    direct, rollout = tiny(future_frames='direct'), tiny(future_frames='rollout')
    cfg = direct.config
    batch = make_batch(cfg, b=2)
    ctx = batch['frames'][:, :cfg.context_frames]
    a = direct.imagine(ctx, batch['trajectory'], seed=3)['latents']
    b = rollout.imagine(ctx, batch['trajectory'], seed=3)['latents']
    assert torch.allclose(a[:, 0], b[:, 0], atol=1e-5)
    assert not torch.allclose(a[:, 1:], b[:, 1:], atol=1e-4)
    later = batch['trajectory'].clone()
    later[:, 5:, 1] += 1.0                      # a different path after step 5 leaves frames 1..5 alone
    c = direct.imagine(ctx, later, seed=3)['latents']
    assert torch.allclose(a[:, :5], c[:, :5], atol=1e-6) and not torch.allclose(a[:, 5:], c[:, 5:], atol=1e-4)


def test_the_shipped_latent_model_loads_and_imagines_at_the_dpa_frame_size():
    from i2d_world_model.latent_world_model import load_shipped_latent_model, shipped_latent_checkpoint
    path = shipped_latent_checkpoint()
    assert path.is_file(), f'{path} missing: the shipped latent model must be in src/i2d_world_model/models/'
    assert path.stat().st_size < 10 * 2 ** 20
    model = load_shipped_latent_model()
    cfg = model.config
    assert cfg.space == 'latent' and cfg.frame_shape == (3, 64, 64) and cfg.termination_head
    assert cfg.to_dict() == {**C.latent().to_dict(), 'loss': cfg.loss.to_dict(), 'trajectory': cfg.trajectory.to_dict()}
    ctx = torch.full((1, cfg.context_frames, 3, 64, 64), 100, dtype=torch.uint8)
    traj = torch.zeros(1, cfg.horizon, 2)
    traj[..., 0] = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
    out = model.imagine(ctx, traj, seed=0, n_frames=2)
    assert out['frames'].shape == (1, 2, 3, 64, 64) and torch.isfinite(out['rewards']).all()


def test_stride1_plans_re_express_the_path_from_each_reached_pose():
    from i2d_world_model.evaluate_fidelity import stride1_plans
    straight = torch.zeros(2, 9, 2)
    straight[..., 0] = torch.arange(1, 10, dtype=torch.float32)
    plans = stride1_plans(straight.numpy(), 2.5)
    assert plans.shape == (2, 9, 9, 2)
    assert torch.allclose(torch.from_numpy(plans), straight[:, None].expand(2, 9, 9, 2), atol=1e-5)  # every step: 1..9 m ahead
    shifted = straight.clone()
    shifted[..., 1] = 0.5                       # a lane offset reached at step 1, then straight on
    p = stride1_plans(shifted.numpy(), 0.0)      # heading = segment direction
    assert abs(p[0, 0, 0, 1] - 0.5) < 1e-5      # step 0 sees the offset ahead
    assert abs(p[0, 2, 0, 0] - 1.0) < 1e-5 and abs(p[0, 2, 0, 1]) < 1e-5   # from step 2 on: straight ahead
