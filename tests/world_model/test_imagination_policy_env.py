"""ImaginationPolicyEnv against the PolicyEnv protocol SimPolicyEnv follows, and the DPA trainer's rollout over it."""
from __future__ import annotations

import logging
import math

import pytest
import torch

from i2d_policy.actions import DEFAULT_ACTION_SPACE, ActionSpace
from i2d_world_model import config as C
from i2d_world_model.dataset import BagClipDataset
from i2d_world_model.imagination_policy_env import (PREDICTED_TERMINATION, TIME_LIMIT, ImaginationEnvConfig,
                                                    ImaginationPolicyEnv)
from i2d_world_model.world_model import DiffDreamer

from .conftest import randomize_
from .synthetic_bag import write_bag

SIM_INFO_KEYS = {'final_obs', 'episode', 'ticks', 'route_completion', 'end_reason'}
"""What SimPolicyEnv.step's info holds (its docstring; compared with a real one in the rollout test)."""


pytestmark = pytest.mark.usefixtures('one_thread')   # (conftest.py)


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    """Two recorded episodes at 32 x 32: a collision after 20 steps, the time limit after 16."""
    return write_bag(tmp_path_factory.mktemp('imagination_bag') / 'syn', [(200, 'collision'), (160, 'time_limit')],
                     size=(32, 32))


@pytest.fixture(scope='module')
def contexts(bag):
    """The contexts at the tiny preset's 16 x 16 (box-filtered)."""
    cfg = C.tiny()
    return BagClipDataset(bag, past_frames=cfg.past_frames, horizon=cfg.horizon, size=(16, 16), pad_start=True)


def tiny_model(termination_head: bool = True, logit: float | None = None, size: int = 16) -> DiffDreamer:
    """A random-init tiny DiffDreamer; `logit` fixes its termination head's output (weights 0, bias)."""
    torch.manual_seed(0)
    cfg = C.tiny().replace(termination_head=termination_head, image_height=size, image_width=size)
    model = randomize_(DiffDreamer(cfg), scale=0.1).eval()
    if logit is not None:
        with torch.no_grad():
            model.termination_head.mlp[-1].weight.zero_()
            model.termination_head.output_bias.fill_(logit)
    return model


def make_env(model, contexts, n_envs=3, length=4, **kw) -> ImaginationPolicyEnv:
    return ImaginationPolicyEnv(model, contexts, n_envs, DEFAULT_ACTION_SPACE,
                                ImaginationEnvConfig(episode_length=length), **kw)


def all_contexts(ds: BagClipDataset, n: int) -> list[torch.Tensor]:
    return [torch.from_numpy(ds.clip(i)['frames'][:n].transpose(0, 3, 1, 2).copy()) for i in range(len(ds))]


def bins(seed: int, n: int = 3) -> torch.Tensor:
    return torch.randint(0, 11, (n, 9), generator=torch.Generator().manual_seed(seed))


def test_shapes_dtypes_and_info_follow_the_protocol(contexts):
    env = make_env(tiny_model(), contexts)
    assert env.n_envs == 3 and env.obs_shape == (6, 3, 16, 16) and env.action_space is DEFAULT_ACTION_SPACE
    obs = env.reset(0)
    assert obs.shape == (3, 6, 3, 16, 16) and obs.dtype == torch.uint8 and obs.device.type == 'cpu'
    known = all_contexts(contexts, 6)
    assert all(any(torch.equal(o, c) for c in known) for o in obs)        # recorded contexts
    nxt, reward, term, trunc, info = env.step(bins(0).numpy())            # numpy bins work too
    assert nxt.shape == obs.shape and nxt.dtype == torch.uint8
    assert reward.shape == (3,) and reward.dtype == torch.float32 and torch.isfinite(reward).all()
    assert term.dtype == torch.bool and trunc.dtype == torch.bool and term.shape == trunc.shape == (3,)
    assert SIM_INFO_KEYS <= set(info)
    assert info['final_obs'].shape == obs.shape and info['final_obs'].dtype == torch.uint8
    assert info['ticks'].dtype == torch.int64 and info['ticks'].tolist() == [10, 10, 10]
    assert len(info['episode']) == 3 and len(info['end_reason']) == 3
    assert info['termination_prob'].shape == (3,)
    for i in range(3):
        if not (term[i] or trunc[i]):
            assert torch.equal(nxt[i, :-1], obs[i, 1:])                   # the window slid by one frame
            assert info['episode'][i] is None and info['end_reason'][i] == ''


def test_truncation_at_T_with_final_obs_and_automatic_reset(contexts, caplog):
    from i2d_policy.policy_env import check_training_episodes
    from i2d_sim_bridge.metrics import summarize

    with caplog.at_level(logging.WARNING, logger='i2d_world_model.imagination_policy_env'):
        env = make_env(tiny_model(termination_head=False), contexts, length=3)
    assert any('without a termination head' in r.getMessage() for r in caplog.records)
    obs = env.reset(1)
    rewards = []
    for k in range(3):
        prev = obs
        obs, reward, term, trunc, info = env.step(bins(k))
        rewards.append(reward)
        assert not term.any() and torch.isnan(info['termination_prob']).all()
        assert trunc.all() == (k == 2) and trunc.any() == (k == 2)
    # the final window is the one the episode reached; obs is the next episode's first, a recorded context
    assert torch.equal(info['final_obs'][:, :-1], prev[:, 1:])
    assert not torch.equal(info['final_obs'][:, -1], prev[:, -1])
    known = all_contexts(contexts, 6)
    assert all(any(torch.equal(o, c) for c in known) for o in obs)
    total = torch.stack(rewards).sum(0)
    for i, ep in enumerate(info['episode']):
        assert ep.steps == 30 and ep.end_reason == TIME_LIMIT == info['end_reason'][i] and ep.infractions == 0
        assert math.isnan(ep.route_completion) and math.isnan(ep.distance_driven) and not ep.success
        assert ep.seed % 2 == 0 and ep.scenario == 'imagined:syn'
        assert ep.episode_return == pytest.approx(float(total[i]), rel=1e-5)
    check_training_episodes(info['episode'])                              # the trainer accepts them
    summary = summarize(info['episode'])
    assert summary['episodes'] == 3 and math.isnan(summary['route_completion'])
    obs2, *_ = env.step(bins(9))                                          # the new episodes go on
    assert torch.equal(obs2[:, :-1], obs[:, 1:])


def test_the_termination_head_ends_episodes_as_terminated(contexts):
    env = make_env(tiny_model(logit=30.0), contexts, length=5)           # probability 1 everywhere
    obs = env.reset(2)
    nxt, _, term, trunc, info = env.step(bins(0))
    assert term.all() and not trunc.any()
    assert torch.equal(info['final_obs'][:, :-1], obs[:, 1:])
    for ep in info['episode']:
        assert ep.end_reason == PREDICTED_TERMINATION and ep.infractions == 1 and ep.steps == 10
    assert (info['termination_prob'] > 0.99).all()
    env = make_env(tiny_model(logit=-30.0), contexts, length=2)          # probability 0: the time limit only
    env.reset(2)
    flags = [env.step(bins(k))[2:4] for k in range(2)]
    assert not any(t.any() for t, _ in flags) and not flags[0][1].any() and flags[1][1].all()


def test_sampled_terminations_end_episodes_at_the_calibrated_rate_and_resume_exactly(contexts, tmp_path):
    """termination 'sample': a step ends its episode with the head's calibrated probability
    (odds / w), drawn from a seeded generator that get_state / set_state carry."""
    from i2d_world_model.termination_head import calibrated_probability

    model = tiny_model(logit=0.0)                     # head output 0.5 everywhere
    w = model.config.loss.termination_pos_weight
    p = float(calibrated_probability(torch.tensor(0.5), w))   # 1 / (1 + w)
    n, steps = 64, 40
    cfg = ImaginationEnvConfig(episode_length=1000, termination='sample')
    env = ImaginationPolicyEnv(model, contexts, n, DEFAULT_ACTION_SPACE, cfg)
    env.reset(3)
    ends = sum(int(env.step(bins(k, n))[2].sum()) for k in range(steps))
    expected, sd = n * steps * p, (n * steps * p * (1 - p)) ** 0.5
    assert abs(ends - expected) < 5 * sd, (ends, expected)   # binomial: 5 standard deviations
    threshold = ImaginationPolicyEnv(model, contexts, n, DEFAULT_ACTION_SPACE,
                                     ImaginationEnvConfig(episode_length=1000))   # 0.5 >= 0.5: every step
    threshold.reset(3)
    assert threshold.step(bins(0, n))[2].all()
    # the draws are part of the state: a restored env continues exactly (calibrated p = 1/2 here)
    model = tiny_model(logit=math.log(w))
    a = ImaginationPolicyEnv(model, contexts, 3, DEFAULT_ACTION_SPACE, cfg)
    a.reset(5)
    _rollout(a, range(2))
    torch.save(a.get_state(), tmp_path / 'state.pt')
    b = ImaginationPolicyEnv(model, contexts, 3, DEFAULT_ACTION_SPACE, cfg)
    b.set_state(torch.load(tmp_path / 'state.pt', weights_only=True))
    rest_a, rest_b = _rollout(a, range(2, 8)), _rollout(b, range(2, 8))
    assert _same(rest_a, rest_b) and 0 < sum(int(r[2].sum()) for r in rest_a) < 18
    head = ImaginationPolicyEnv(tiny_model(logit=0.0), contexts, n, DEFAULT_ACTION_SPACE,
                                ImaginationEnvConfig(episode_length=1000, termination='sample_head'))
    head.reset(3)
    ends = sum(int(head.step(bins(k, n))[2].sum()) for k in range(4))   # the head's own 0.5
    assert abs(ends - 0.5 * n * 4) < 5 * (0.25 * n * 4) ** 0.5, ends
    with pytest.raises(ValueError, match='termination must be one of'):
        ImaginationEnvConfig(termination='always')


def _rollout(env, seeds):
    out = []
    for s in seeds:
        obs, reward, term, trunc, info = env.step(bins(s))
        out.append((obs, reward, term, trunc, info['final_obs'], [e and e.as_dict() for e in info['episode']]))
    return out


def _same(a, b) -> bool:
    return all(torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y
               for sa, sb in zip(a, b) for x, y in zip(sa, sb))


def test_same_seed_same_episodes_and_get_state_set_state_resumes_exactly(contexts, tmp_path):
    model = tiny_model(logit=-0.3)      # p = 0.43: no termination; length 2: resets (context draws) every other step
    a, b, c = (make_env(model, contexts, length=2) for _ in range(3))
    a.reset(7), b.reset(7), c.reset(8)
    run_a = _rollout(a, range(5))
    assert _same(run_a, _rollout(b, range(5)))
    assert not _same(run_a, _rollout(c, range(5)))
    # resume: snapshot after 3 steps, through torch.save / torch.load(weights_only=True)
    d = make_env(model, contexts, length=2)
    d.reset(7)
    _rollout(d, range(3))
    torch.save(d.get_state(), tmp_path / 'state.pt')
    e = make_env(model, contexts, length=2)
    obs = e.set_state(torch.load(tmp_path / 'state.pt', weights_only=True))
    assert torch.equal(obs, run_a[2][0])
    rest_d, rest_e = _rollout(d, range(3, 5)), _rollout(e, range(3, 5))
    assert _same(rest_d, rest_e) and _same(rest_e, run_a[3:])          # as if never interrupted
    with pytest.raises(ValueError, match='n_envs=3'):
        make_env(model, contexts, n_envs=2).set_state(d.get_state())


def test_a_shorter_policy_context_and_clear_errors(bag, contexts):
    model = tiny_model()
    env = make_env(model, contexts, context_length=1, image_size=(16, 16))
    obs = env.reset(0)
    assert obs.shape == (3, 2, 3, 16, 16) and env.obs_shape == (2, 3, 16, 16)
    with pytest.raises(ValueError, match=r"policy's frames are \(32, 32\).*\(16, 16\)"):
        make_env(model, contexts, image_size=(32, 32))
    with pytest.raises(ValueError, match='context_length'):
        make_env(model, contexts, context_length=6)
    with pytest.raises(ValueError, match='H = 5'):
        ImaginationPolicyEnv(model, contexts, 2, ActionSpace(horizon=5))
    with pytest.raises(ValueError, match=r'context frames are \(32, 32\)'):
        make_env(model, BagClipDataset(bag, past_frames=5, size=(32, 32)))
    with pytest.raises(RuntimeError, match='reset'):
        make_env(model, contexts).step(bins(0))
    with pytest.raises(ValueError, match=r'bins must be \(3, 9\)'):
        env.step(torch.zeros(2, 9, dtype=torch.long))
    with pytest.raises(ValueError, match='out of range'):
        env.step(torch.full((3, 9), 11))
    assert not hasattr(env, 'driving_state')     # no simulator ground truth: train_dpa refuses aux labels
    with pytest.raises(ValueError, match='episode_length'):
        ImaginationEnvConfig(episode_length=0)


def test_collect_rollout_of_the_dpa_trainer_cannot_tell_imagination_from_the_simulator(bag):
    """One `train_dpa.collect_rollout` over ImaginationPolicyEnv with the trainer's tiny actor
    (32 x 32 frames, P = 1), the statistics train() computes from its episodes, and the info keys
    of a real SimPolicyEnv step."""
    from i2d_policy.dpa import DiffusionPolicyActor
    from i2d_policy.policy_env import SimEnvConfig, SimPolicyEnv
    from i2d_policy.train_dpa import TrainConfig, collect_rollout

    cfg = TrainConfig.tiny()
    torch.manual_seed(0)
    actor = DiffusionPolicyActor(cfg.actor).eval()
    enc = cfg.actor.encoder
    model = tiny_model(logit=-30.0, size=32)
    env = ImaginationPolicyEnv(model, [bag], n_envs=2, action_space=actor.action_space,
                               config=ImaginationEnvConfig(episode_length=3), context_length=enc.context_length,
                               image_size=enc.image_size)
    obs = env.reset(cfg.run.seed)
    batch, last, episodes, ticks = collect_rollout(actor, env, obs, 4, cfg.n_ft_steps, cfg.actor.diffusion.eta,
                                                   torch.Generator().manual_seed(0))
    assert batch.rewards.shape == (4, 2) and torch.isfinite(batch.rewards).all()
    assert batch.dones.sum() == 0 and batch.truncateds[2].all() and batch.truncateds.sum() == 2
    assert torch.isfinite(batch.next_values).all() and last.shape == (2, *env.obs_shape)
    assert ticks == 4 * 2 * 10 and len(episodes) == 2 and all(e.end_reason == 'time_limit' for e in episodes)
    # the statistics train() computes per iteration
    stats = torch.tensor([len(episodes), sum(e.episode_return for e in episodes),
                          sum(e.route_completion for e in episodes), sum(e.success for e in episodes),
                          sum(e.end_reason in ('collision', 'off_road') for e in episodes), float(ticks)],
                         dtype=torch.float64)
    assert stats[0] == 2 and torch.isfinite(stats[1]) and torch.isnan(stats[2]) and stats[3] == 0
    sim = SimPolicyEnv(1, config=SimEnvConfig.with_camera(*enc.image_size, scenarios=('test_straight',)),
                       context_length=enc.context_length, action_space=actor.action_space)
    sim_obs = sim.reset(0)
    sim_step = sim.step(torch.full((1, 9), 5))
    sim.close()
    assert set(sim_step[4]) == SIM_INFO_KEYS
    assert sim_obs.dtype == obs.dtype and tuple(sim_obs.shape[1:]) == env.obs_shape == sim.obs_shape
    assert [t.dtype for t in sim_step[1:4]] == [torch.float32, torch.bool, torch.bool]
