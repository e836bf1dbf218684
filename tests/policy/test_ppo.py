import copy

import pytest
import torch
import torch.nn.functional as F

from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.ppo import (PPOConfig, RolloutBatch, clip_ratios, compute_advantages, make_optimizers,
                            ppo_update)

from .conftest import tiny_dpa_config


# ------------------------------------------------------------------ advantages

def test_td0_returns_hand_computed():
    r = torch.tensor([1.0, 2.0, 3.0, 4.0])
    v = torch.tensor([0.5, 0.5, 0.5, 0.5])
    nv = torch.tensor([9.0, 9.0, 9.0, 10.0])  # V'(s_{t+1}); used only where bootstrapping
    done = torch.tensor([0.0, 1.0, 0.0, 0.0])
    g = 0.9
    adv, ret = compute_advantages(r, v, nv, done, gamma=g, mode='td0')
    # episode 1 ends (terminal) at t=1; episode 2 is cut by the rollout end after t=3
    expected = torch.tensor([1 + g * 2, 2.0, 3 + g * (4 + g * 10), 4 + g * 10])
    assert torch.allclose(ret, expected) and torch.allclose(adv, expected - v)


def test_truncation_bootstraps_and_restarts():
    r = torch.tensor([1.0, 1.0, 1.0])
    v = torch.zeros(3)
    nv = torch.tensor([0.0, 5.0, 7.0])
    trunc = torch.tensor([0.0, 1.0, 0.0])
    _, ret = compute_advantages(r, v, nv, torch.zeros(3), trunc, gamma=0.5, mode='td0')
    assert torch.allclose(ret, torch.tensor([1 + 0.5 * (1 + 0.5 * 5), 1 + 0.5 * 5, 1 + 0.5 * 7]))


def test_gae_limits():
    torch.manual_seed(0)
    r, v = torch.randn(6, 2), torch.randn(6, 2)
    nv = torch.cat([v[1:], torch.randn(1, 2)])  # consistent next values
    done = torch.zeros(6, 2)
    done[2, 0] = 1.0
    td_adv, _ = compute_advantages(r, v, nv, done, gamma=0.9, mode='td0')
    gae1, ret1 = compute_advantages(r, v, nv, done, gamma=0.9, mode='gae', gae_lambda=1.0)
    assert torch.allclose(gae1, td_adv, atol=1e-5)  # GAE(1) = return-to-go minus V
    gae0, _ = compute_advantages(r, v, nv, done, gamma=0.9, mode='gae', gae_lambda=0.0)
    assert torch.allclose(gae0, r + 0.9 * (1 - done) * nv - v, atol=1e-6)  # GAE(0) = TD residual
    assert torch.allclose(ret1, gae1 + v)


def test_clip_schedule():
    cfg = PPOConfig(clip_schedule='exponential', clip_ratio=1e-2, clip_ratio_base=1e-3)
    c = clip_ratios(cfg, 10)
    assert c[0] == pytest.approx(1e-3) and c[-1] == pytest.approx(1e-2)
    assert torch.all(c[1:] > c[:-1])
    assert torch.all(clip_ratios(PPOConfig(clip_ratio=0.2), 4) == 0.2)
    with pytest.raises(ValueError):
        PPOConfig(advantage='mc')


# ------------------------------------------------------------------- update

def collect(actor, states, k_ft, generator, reward_fn=None):
    out = actor.predict_action(state=states, generator=generator, eta=1.0, return_chain=True)
    chains, log_probs = out['chain'][:, -(k_ft + 1):], out['log_probs'][:, -k_ft:]
    r = reward_fn(out['x0']) if reward_fn else torch.randn(states.shape[0])
    e = states.shape[0]
    return out, RolloutBatch(states=states[None], chains=chains[None], log_probs=log_probs[None],
                             rewards=r[None], dones=torch.ones(1, e), next_values=torch.zeros(1, e), eta=1.0)


@pytest.mark.parametrize('k_ft,advantage,value_target', [(5, 'td0', 'rollout'), (2, 'gae', 'current')])
def test_first_minibatch_ratio_is_one(k_ft, advantage, value_target):
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=5))
    g = torch.Generator().manual_seed(0)
    states = torch.randn(8, 32)
    _, batch = collect(actor, states, k_ft, g)
    batch.next_states = torch.randn(1, 8, 32)
    cfg = PPOConfig(n_epochs=2, minibatch_size=8, clip_ratio=0.01, advantage=advantage,
                    value_target=value_target, ft_steps=k_ft, lr_policy=1e-3)
    logs = ppo_update(actor, actor.sampler, batch, cfg, make_optimizers(actor, cfg), generator=g)
    assert logs['first_ratio_max_dev'] < 1e-5
    assert logs['first_clipfrac'] == 0.0
    assert abs(logs['first_approx_kl']) < 1e-7
    assert logs['n_minibatches'] == 2 * (8 * k_ft) // 8
    for key in ('pg_loss', 'value_loss', 'approx_kl', 'clipfrac', 'ratio_mean', 'explained_variance'):
        assert key in logs
    with pytest.raises(ValueError, match='ft_steps'):
        ppo_update(actor, actor.sampler, batch, PPOConfig(ft_steps=3), make_optimizers(actor, cfg))


def test_multi_step_rollout_shapes_and_single_env():
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=3))
    g = torch.Generator().manual_seed(0)
    t_len = 4
    outs = [actor.predict_action(state=torch.randn(1, 32), generator=g, eta=1.0, return_chain=True)
            for _ in range(t_len)]
    batch = RolloutBatch(states=torch.cat([o['state'] for o in outs]),  # (T, 32): one environment
                         chains=torch.cat([o['chain'] for o in outs]),
                         log_probs=torch.cat([o['log_probs'] for o in outs]),
                         rewards=torch.randn(t_len), dones=torch.tensor([0., 0., 1., 0.]),
                         next_values=torch.cat([o['value'] for o in outs[1:]] + [torch.zeros(1)]), eta=1.0)
    assert batch.states.shape == (t_len, 1, 32) and batch.n_ft_steps == 3
    cfg = PPOConfig(n_epochs=1, minibatch_size=4)
    untouched = copy.deepcopy(actor)
    logs = ppo_update(actor, actor.sampler, batch, cfg, make_optimizers(actor, cfg))
    assert logs['first_ratio_max_dev'] < 1e-5
    actor = untouched  # the update above moved the policy away from the stored log-probs
    # the same rollout stacked from the per-step outputs, keeping the last 2 denoising steps
    stacked = RolloutBatch.from_predictions(outs, batch.rewards, batch.dones, batch.next_values,
                                            n_ft_steps=2, eta=1.0)
    assert stacked.chains.shape == (t_len, 1, 3, 9, 11) and stacked.log_probs.shape == (t_len, 1, 2)
    assert torch.equal(stacked.chains[:, 0], batch.chains[:, 0, 1:])
    logs = ppo_update(actor, actor.sampler, stacked, cfg, make_optimizers(actor, cfg))
    assert logs['first_ratio_max_dev'] < 1e-5
    with pytest.raises(ValueError, match='leading shape'):
        RolloutBatch(states=torch.zeros(3, 2, 32), chains=torch.zeros(3, 2, 4, 9, 11),
                     log_probs=torch.zeros(3, 2, 3), rewards=torch.zeros(3, 3),
                     dones=torch.zeros(3, 3), next_values=torch.zeros(3, 3))


def test_train_encoder_from_frames_keeps_ratio_one():
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=3)).eval()  # deterministic encoder
    frames = torch.randint(0, 256, (4, 3, 3, 32, 32), dtype=torch.uint8)
    out = actor.predict_action(frames=frames, seed=0, eta=1.0, return_chain=True)
    batch = RolloutBatch(states=out['state'][None], chains=out['chain'][None], log_probs=out['log_probs'][None],
                         rewards=torch.randn(1, 4), dones=torch.ones(1, 4), next_values=torch.zeros(1, 4),
                         frames=frames[None], eta=1.0)
    cfg = PPOConfig(n_epochs=1, minibatch_size=12, train_encoder=True)
    before = actor.encoder.head[0].weight.clone()
    logs = ppo_update(actor, actor.sampler, batch, cfg, make_optimizers(actor, cfg))
    assert logs['first_ratio_max_dev'] < 1e-4
    assert not torch.equal(before, actor.encoder.head[0].weight)


def test_bandit_policy_moves_towards_the_best_trajectory():
    """A one-step bandit: reward = minus the squared distance of the plan to a target one-hot.

    The best plan is known; a few dozen PPO iterations must raise the mean reward clearly."""
    torch.manual_seed(0)
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=5))
    pattern = torch.tensor([5, 6, 7, 8, 9, 10, 10, 10, 10])
    target = 2 * F.one_hot(pattern, 11).float() - 1

    def reward(x0):
        return -((x0 - target) ** 2).mean(dim=(1, 2))

    cfg = PPOConfig(lr_policy=1e-2, lr_value=1e-2, n_epochs=3, minibatch_size=80, clip_ratio=0.2)
    opts = make_optimizers(actor, cfg)
    g = torch.Generator().manual_seed(0)
    states = torch.randn(1, 32).expand(32, 32).contiguous()
    rewards, hits = [], []
    for _ in range(30):
        out, batch = collect(actor, states, 5, g, reward)
        rewards.append(float(batch.rewards.mean()))
        hits.append(float((out['bins'] == pattern).float().mean()))
        ppo_update(actor, actor.sampler, batch, cfg, opts, generator=g)
    initial, final = sum(rewards[:2]) / 2, sum(rewards[-3:]) / 3
    # measured: about -1.39 -> -0.5 (the bins hit the pattern ~5% -> ~25% of the time)
    assert final > initial + 0.5, rewards
    assert sum(hits[-3:]) / 3 > sum(hits[:2]) / 2 + 0.1, hits


def test_env_step_minibatches_see_every_denoising_step_once_per_epoch_and_train_the_encoder():
    """minibatch_by='env_step': whole env steps (all K' pairs), the encoder once per env step; the
    first minibatch still has ratio 1, the encoder moves, and the minibatch count is env steps / M."""
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=3)).eval()
    frames = torch.randint(0, 256, (6, 3, 3, 32, 32), dtype=torch.uint8)
    out = actor.predict_action(frames=frames, seed=0, eta=1.0, return_chain=True)
    batch = RolloutBatch(states=out['state'][None], chains=out['chain'][None], log_probs=out['log_probs'][None],
                         rewards=torch.randn(1, 6), dones=torch.ones(1, 6), next_values=torch.zeros(1, 6),
                         frames=frames[None], eta=1.0)
    calls = []
    hook = actor.encoder.register_forward_hook(lambda m, i, o: calls.append(o.shape[0]))
    cfg = PPOConfig(n_epochs=2, minibatch_size=6, train_encoder=True, minibatch_by='env_step')  # 2 env steps x 3
    before = actor.encoder.backbone.parameters().__next__().clone()
    logs = ppo_update(actor, actor.sampler, batch, cfg, make_optimizers(actor, cfg))
    hook.remove()
    assert logs['first_ratio_max_dev'] < 1e-4 and logs['n_minibatches'] == 2 * 3
    # 6 minibatch passes of 2 env steps each (not 2 x 3 pairs), then one pass for the explained variance
    assert calls[:6] == [2] * 6 and sum(calls[6:]) == 6
    assert not torch.equal(before, next(actor.encoder.backbone.parameters()))
    with pytest.raises(ValueError, match='minibatch_by'):
        PPOConfig(minibatch_by='episode')


def test_conv_backbone_encoder_shapes_and_sizes():
    from i2d_policy.conv_backbone import ConvBackbone, ConvBackboneConfig
    from i2d_policy.state_encoder import StateEncoder

    from .conftest import tiny_encoder_config
    for size in ((32, 32), (64, 64), (48, 64)):
        net = ConvBackbone(ConvBackboneConfig(channels=(8, 16, 16), features=24), size)
        assert net(torch.zeros(3, 3, *size)).shape == (3, 24) and net.out_dim == 24
    enc = StateEncoder(tiny_encoder_config(backbone_type='conv', conv=ConvBackboneConfig((8, 16, 16), 24)))
    s = enc(torch.randint(0, 256, (2, 3, 3, 32, 32), dtype=torch.uint8))
    assert s.shape == (2, 32) and torch.isfinite(s).all()
    with pytest.raises(ValueError, match='backbone_type'):
        tiny_encoder_config(backbone_type='resnet')
    with pytest.raises(ValueError):
        ConvBackboneConfig(channels=(8, 16))


def test_auxiliary_label_loss_teaches_the_encoder_what_the_labels_say():
    """ppo.aux_label_coef: a linear head on s_t regresses per-state labels beside PPO's losses.
    Labels that are a function of the frames (where a bright vertical bar stands, as a lane line
    would) become readable from s_t: the head's MSE falls well below the labels' variance; misuse
    is refused."""
    from i2d_policy.conv_backbone import ConvBackboneConfig
    from i2d_policy.encoder_pretraining import StateLabelHead

    from .conftest import tiny_encoder_config
    torch.manual_seed(0)
    enc = tiny_encoder_config(backbone_type='conv', conv=ConvBackboneConfig((8, 16, 16), 24))
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=3, encoder=enc)).eval()   # the e2e preset's kind
    frames = torch.full((16, 3, 3, 32, 32), 40, dtype=torch.uint8)
    for i in range(16):
        frames[i, :, :, :, 2 * i:2 * i + 3] = 230
    level = torch.linspace(0, 1, 16)
    labels = torch.stack([level * 2 - 1, 1 - level], dim=1)                 # (16, 2), variance ~0.36 / 0.09
    out = actor.predict_action(frames=frames, seed=0, eta=1.0, return_chain=True)
    batch = RolloutBatch(states=out['state'][None], chains=out['chain'][None], log_probs=out['log_probs'][None],
                         rewards=torch.randn(1, 16), dones=torch.ones(1, 16), next_values=torch.zeros(1, 16),
                         frames=frames[None], labels=labels[None], eta=1.0)
    cfg = PPOConfig(n_epochs=4, minibatch_size=24, train_encoder=True, minibatch_by='env_step',
                    lr_policy=3e-3, aux_label_coef=1.0)
    head = StateLabelHead(32, 2)
    actor.label_head = head
    opts = make_optimizers(actor, cfg)
    assert any(p is head.linear.weight for g in opts['policy'].param_groups for p in g['params'])
    first = last = None
    for _ in range(25):
        logs = ppo_update(actor, actor.sampler, batch, cfg, opts)
        first = logs['aux_label_mse'] if first is None else first
        last = logs['aux_label_mse']
    # the labels' mean variance is ~0.22
    assert last < 0.05 < first, (first, last)
    del actor.label_head
    with pytest.raises(ValueError, match='label_head'):
        ppo_update(actor, actor.sampler, batch, cfg, opts)
    actor.label_head = head
    with pytest.raises(ValueError, match='batch.labels'):
        ppo_update(actor, actor.sampler, RolloutBatch(**{**batch.__dict__, 'labels': None}), cfg, opts)
    with pytest.raises(ValueError, match='train_encoder'):
        ppo_update(actor, actor.sampler, batch, PPOConfig(aux_label_coef=1.0), opts)
    with pytest.raises(ValueError, match='aux_label_coef'):
        PPOConfig(aux_label_coef=-1.0)


def test_lr_factor_and_set_learning_rates():
    from i2d_policy.ppo import lr_factor, set_learning_rates
    assert lr_factor(PPOConfig(), 10**9) == 1.0
    cfg = PPOConfig(lr_schedule='linear', lr_anneal_env_steps=100, lr_final_frac=0.1, lr_policy=1e-3, lr_value=2e-3)
    assert [lr_factor(cfg, s) for s in (0, 50, 100, 1000)] == pytest.approx([1.0, 0.55, 0.1, 0.1])
    opts = {'policy': torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0),
            'value': torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1.0)}
    assert set_learning_rates(opts, cfg, 50) == pytest.approx(0.55)
    assert opts['policy'].param_groups[0]['lr'] == pytest.approx(0.55e-3)
    assert opts['value'].param_groups[0]['lr'] == pytest.approx(1.1e-3)
    with pytest.raises(ValueError, match='lr_schedule'):
        PPOConfig(lr_schedule='cosine')
    with pytest.raises(ValueError, match='lr_final_frac'):
        PPOConfig(lr_schedule='linear', lr_final_frac=1.5)
