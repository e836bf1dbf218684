"""The termination head: episode ends in the bags, the loss term, learning, old checkpoints, evaluation."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from i2d_world_model import config as C
from i2d_world_model import dataset as D
from i2d_world_model.checkpoint import CheckpointError
from i2d_world_model.termination_head import (balanced_pos_weight, calibrated_probability, classification_counts,
                                               head_threshold, termination_loss)
from i2d_world_model.world_model import DiffDreamer

from .synthetic_bag import write_bag

P, H = 5, 9
EPISODES = [(200, 'collision'), (160, 'time_limit'), (125, 'collision')]
"""(final tick, end): 20 policy steps + a collision 10 ticks later; 16 steps then the time limit;
12 full steps + a collision 5 ticks into the 13th (too short for a clip without a padded start)."""


pytestmark = pytest.mark.usefixtures('one_thread')   # (conftest.py)


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    return write_bag(tmp_path_factory.mktemp('term_bag') / 'syn', EPISODES, size=(16, 16))


def test_episode_ends_are_rows_with_their_flags_and_shortened_rewards(bag):
    s = D.decode_bag(bag)
    ends = np.nonzero(~s.plan_due)[0]
    assert s.tick[ends].tolist() == [200, 160, 125]            # the final ticks, never plan_due
    assert s.terminated[ends].tolist() == [True, False, True] and s.truncated[ends].tolist() == [False, True, False]
    assert s.has_frame[ends].all() and not s.has_plan[ends].any()
    last = ends - 1                                              # the step during which each episode ended
    assert s.ends_episode[last].all() and s.ends_episode.sum() == 3
    np.testing.assert_allclose(s.rewards[last], [9 - 10, 10, 4 - 10])   # ticks after the last plan_due, collision -10
    assert not s.reward_complete[last].any()


def test_clips_with_episode_ends_and_padded_starts(bag):
    plain = D.BagClipDataset(bag, cache_dir=None)
    # without the new options nothing changes: an episode of n plan_due steps gives n - P - H clips
    assert len(plain) == (20 - P - H) + (16 - P - H) + 0
    assert all(plain.clip(i)['terminations'].sum() == 0 for i in range(len(plain)))
    ends = D.BagClipDataset(bag, cache_dir=None, episode_ends=True)
    assert len(ends) == len(plain) + 2                          # the third episode is too short
    full = D.BagClipDataset(bag, cache_dir=None, episode_ends=True, pad_start=True)
    assert len(full) == (21 - H) + (17 - H) + (14 - H)
    positives = [full.clip(i) for i in range(len(full)) if full.clip(i)['terminations'].any()]
    assert [c['episode'] for c in positives] == [1, 3]          # the truncated episode is no termination
    for c in positives:
        assert c['terminations'].tolist() == [0.0] * (H - 1) + [1.0]
        assert c['rewards'][-1] < 0                              # the collision penalty, at last in a clip
    first = full.clip(0)                                         # t = 0: the past repeats frame 0
    assert (first['stamps'][:P + 1] == first['stamps'][0]).all()
    assert all(np.array_equal(f, first['frames'][0]) for f in first['frames'][:P + 1])
    item = full[0]
    assert item['terminations'].shape == (H,) and item['terminations'].dtype == torch.float32


def test_padded_ends_hold_the_crashes_sooner_than_h_steps_ahead_as_absorbing_ends(bag):
    full = D.BagClipDataset(bag, cache_dir=None, episode_ends=True, pad_start=True)
    padded = D.BagClipDataset(bag, cache_dir=None, episode_ends=True, pad_start=True, pad_end=True)
    # every step of a terminated episode starts a clip (20 and 13 steps); the truncated one is as before
    by_episode = {e: sum(1 for b, t in padded.index if padded.steps[b].episode[t] == e) for e in (1, 2, 3)}
    assert by_episode == {1: 20, 2: 17 - H, 3: 13}
    assert set(full.index) <= set(padded.index)
    for i in range(len(full)):      # the clips both have are the same clips
        a, b = full.clip(i), padded.clip(padded.index.index(full.index[i]))
        assert np.array_equal(a['stamps'], b['stamps']) and np.array_equal(a['terminations'], b['terminations'])
        np.testing.assert_allclose(a['rewards'], b['rewards'])
    # positives: from the terminal step on, in every clip that reaches it: 1 + ... + H per episode
    assert full.terminal_steps() == 2 and padded.terminal_steps() == 2 * H * (H + 1) // 2
    s = padded.steps[0]
    for i, (_, t) in enumerate(padded.index):
        c = padded.clip(i)
        e = int(padded._last[0][t])
        n_real = min(H, e - t)
        if c['episode'] == 2 or e - t > H:     # truncated, or its end beyond the clip: no positive
            assert not c['terminations'].any()
        else:                                  # terminated in future step e - t, and after it
            assert c['terminations'].tolist() == [0.0] * (n_real - 1) + [1.0] * (H - n_real + 1)
        if t + H > e:               # padded: the final tick's frame repeats, no reward after the end
            assert c['episode'] in (1, 3) and s.terminated[e]
            assert (c['stamps'][-(t + H - e) - 1:] == s.stamp[e]).all()
            assert all(np.array_equal(f, c['frames'][-1]) for f in c['frames'][-(t + H - e) - 1:])
            assert (c['rewards'][n_real:] == 0).all() and c['rewards'][n_real - 1] < 0   # the collision's step
            assert c['terminations'][n_real - 1] == 1.0
    last = padded.clip(max(i for i, (_, t) in enumerate(padded.index) if padded.steps[0].episode[t] == 3))
    assert last['terminations'].tolist() == [1.0] * H and last['rewards'][0] < 0


def test_loss_has_the_termination_term_and_head_loss_matches_it(tiny_cfg, batch_factory, randomize):
    model = randomize(DiffDreamer(tiny_cfg), scale=0.1)
    batch = batch_factory(tiny_cfg, b=3)
    batch['terminations'] = torch.zeros(3, tiny_cfg.horizon)
    batch['terminations'][0, -1] = 1.0
    _, logs = model.loss(batch)
    _, head_logs = model.head_loss(batch)
    assert logs['termination'] > 0 and logs['reward'] > 0
    assert head_logs['termination'] == pytest.approx(logs['termination'], rel=1e-5)   # same features, no noise
    assert head_logs['reward'] == pytest.approx(logs['reward'], rel=1e-5)
    assert head_logs['diffusion'] == 0.0
    loss, _ = model.head_loss(batch)
    loss.backward()
    assert all(p.grad is None for p in model.denoiser.parameters())   # heads only
    assert all(p.grad is not None for p in model.termination_head.parameters())
    bad = dict(batch, terminations=torch.full((3, tiny_cfg.horizon), 0.5))
    with pytest.raises(ValueError, match='0 or 1'):
        model.loss(bad)
    out = model.imagine(batch['frames'][:, :tiny_cfg.context_frames], batch['trajectory'], seed=0)
    assert out['terminations'].shape == (3, tiny_cfg.horizon)
    assert ((out['terminations'] >= 0) & (out['terminations'] <= 1)).all()


def test_weighting_and_counts_by_hand():
    assert balanced_pos_weight(2, 10) == 4.0 and balanced_pos_weight(0, 10) == 1.0
    logits, target = torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 0.0]])
    ln2 = float(np.log(2.0))
    assert float(termination_loss(logits, target, 3.0)) == pytest.approx((3 * ln2 + ln2) / 2)
    c = classification_counts(torch.tensor([0.9, 0.2, 0.7, 0.1]), torch.tensor([1.0, 1.0, 0.0, 0.0]))
    assert (c['tp'], c['fn'], c['fp'], c['tn']) == (1, 1, 1, 1)
    assert c['precision'] == 0.5 and c['recall'] == 0.5 and c['balanced_accuracy'] == 0.5
    # pos_weight w multiplies the odds: a head output of 0.5 under w = 9 is a probability of 0.1
    assert float(calibrated_probability(torch.tensor(0.5), 9.0)) == pytest.approx(0.1)
    assert head_threshold(0.1, 9.0) == pytest.approx(0.5)
    assert float(calibrated_probability(torch.tensor(head_threshold(0.3, 40.0)), 40.0)) == pytest.approx(0.3)


def test_the_head_learns_to_terminate_where_the_frame_turns_bright():
    """Synthetic: a future step terminates iff its frame is bright (grey ~220 against ~60): the
    fallback encoder and the head learn it in 200 steps of 8 clips (100 were enough for
    balanced accuracy 1.0 over three seeds); the classes are 100+ grey levels apart, a
    margin no float kernel difference crosses."""
    torch.manual_seed(0)
    cfg = C.tiny()
    model = DiffDreamer(cfg)
    g = torch.Generator().manual_seed(1)

    def batch(b):
        frames = torch.randint(30, 90, (b, cfg.clip_frames, *cfg.frame_shape), generator=g).to(torch.uint8)
        term = (torch.rand(b, cfg.horizon, generator=g) < 0.15).float()
        bright = torch.randint(190, 250, frames[:, cfg.context_frames:].shape, generator=g).to(torch.uint8)
        frames[:, cfg.context_frames:] = torch.where(term.bool()[..., None, None, None], bright,
                                                     frames[:, cfg.context_frames:])
        traj = torch.zeros(b, cfg.horizon, 2)
        traj[..., 0] = torch.arange(1, cfg.horizon + 1)
        return {'frames': frames, 'trajectory': traj, 'terminations': term}

    model.config = cfg.replace(loss=C.LossConfig(termination_pos_weight=balanced_pos_weight(15, 100)))
    opt = torch.optim.Adam([p for m in (model.reward_head, model.termination_head) for p in m.parameters()], lr=3e-3)
    for _ in range(200):
        loss, _ = model.head_loss(batch(8))
        opt.zero_grad()
        loss.backward()
        opt.step()
    test = batch(64)
    with torch.no_grad():
        _, logits = model.heads(test['frames'], test['trajectory'])
    res = classification_counts(torch.sigmoid(logits), test['terminations'])
    assert res['balanced_accuracy'] > 0.95 and res['precision'] > 0.9, res


def _old_checkpoint(tmp_path, cfg) -> tuple[DiffDreamer, object]:
    """A checkpoint as the code before the termination head wrote it (no config key, no weights)."""
    model = DiffDreamer(cfg.replace(termination_head=False))
    path = tmp_path / 'old.pt'
    model.save(path)
    payload = torch.load(path, weights_only=True)
    del payload['config']['termination_head']
    for key in ('lambda_termination', 'termination_pos_weight'):
        del payload['config']['loss'][key]
    torch.save(payload, path)
    return model, path


def test_a_checkpoint_from_before_the_head_loads_without_it(tmp_path, tiny_cfg, batch_factory):
    old, path = _old_checkpoint(tmp_path, tiny_cfg)
    loaded = DiffDreamer.load(path)
    assert loaded.termination_head is None and not loaded.config.termination_head
    batch = batch_factory(tiny_cfg, b=1)
    out = loaded.imagine(batch['frames'][:, :tiny_cfg.context_frames], batch['trajectory'], seed=0)
    assert 'terminations' not in out
    with pytest.raises(CheckpointError, match='termination_head'):
        DiffDreamer(tiny_cfg).load_weights(path)
    fresh = DiffDreamer(tiny_cfg)
    head = {k: v.clone() for k, v in fresh.termination_head.state_dict().items()}
    fresh.load_weights(path, add_termination=True)
    assert fresh.parts_added_on_load == ['termination head']
    assert all(torch.equal(v, fresh.termination_head.state_dict()[k]) for k, v in head.items())
    assert torch.equal(fresh.denoiser.net.stem.weight, old.denoiser.net.stem.weight)
    # the first version of the head also read the step's action: refused, or replaced on request
    first = tmp_path / 'first.pt'
    DiffDreamer(tiny_cfg).save(first)
    payload = torch.load(first, weights_only=True)
    w = payload['state_dict']['termination_head.mlp.0.weight']
    payload['state_dict']['termination_head.mlp.0.weight'] = torch.cat([w, w[:, :2]], dim=1)
    torch.save(payload, first)
    with pytest.raises(CheckpointError, match='first version of the termination head'):
        DiffDreamer.load(first)
    again = DiffDreamer(tiny_cfg)
    again.load_weights(first, add_termination=True)
    assert again.parts_added_on_load == ['termination head']


def test_evaluate_termination_counts_every_held_out_step(bag, tmp_path, capsys):
    from i2d_world_model.evaluate_fidelity import evaluate_termination, main

    model = DiffDreamer(C.tiny())
    with torch.no_grad():
        model.termination_head.output_bias.fill_(30.0)   # says "terminates" everywhere
        model.termination_head.mlp[-1].weight.zero_()
    res = evaluate_termination(model, str(bag), trajectory='plan')
    assert res['steps'] == (21 - H) + (17 - H) + (14 - H) and res['terminated_episodes'] == 2
    assert (res['tp'], res['fn'], res['tn']) == (2, 0, 0) and res['recall'] == 1.0
    assert res['false_terminations_per_100_steps'] == 100.0 and len(res['false_alarms']) == res['fp']
    path = tmp_path / 'wm.pt'
    model.save(path)
    assert main(['--checkpoint', str(path), '--bags', str(bag), '--trajectory', 'plan', '--termination-only',
                 '--out', str(tmp_path / 'out')]) == 0
    assert 'recall 1.000' in capsys.readouterr().out
    assert json.loads((tmp_path / 'out' / 'termination_diffdreamer.json').read_text())['tp'] == 2


def test_train_world_model_heads_only_adds_a_head_to_an_old_model(bag, tmp_path, caplog):
    from i2d_world_model import train_world_model as T

    _, old = _old_checkpoint(tmp_path, C.tiny())
    out = tmp_path / 'run'
    args = ['--bags', str(bag.parent), '--preset', 'tiny', '--out', str(out), '--steps', '3', '--batch-size', '4',
            '--trajectory', 'plan', '--eval-every', '100', '--heads-only', '--init-from', str(old), '--threads', '1']
    assert T.main(args) == 0
    data = json.loads((out / 'data.json').read_text())
    assert data['train_terminal_steps'] + data['val_terminal_steps'] == 2
    new = DiffDreamer.load(out / 'model.pt')
    before = DiffDreamer.load(old)
    assert new.termination_head is not None and new.checkpoint_extra['trajectory'] == 'plan'
    assert all(torch.equal(a, b) for a, b in zip(before.denoiser.state_dict().values(),
                                                 new.denoiser.state_dict().values()))   # denoiser untouched
    assert not torch.equal(before.reward_head.mlp[0].weight, new.reward_head.mlp[0].weight)
    header = (out / 'log.csv').read_text().splitlines()[0].split(',')
    assert 'termination' in header and 'val_termination' in header
