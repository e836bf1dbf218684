"""The gym-like imagination env: rolling window, stride, rewards, seeding."""

import types

import pytest
import torch

from i2d_world_model.imagination_env import ImaginationEnv
from i2d_world_model.world_model import DiffDreamer


class CountingModel:
    """Imagined frame i of call k is filled with 10 * k + i + 1; reward i = (i + 1) * (k + 1)."""

    def __init__(self, n_context=3, horizon=4):
        self.config = types.SimpleNamespace(context_frames=n_context, horizon=horizon)
        self.calls = []

    def imagine(self, context, trajectory, seed=None, n_steps=None):
        k = len(self.calls)
        self.calls.append((context.clone(), torch.as_tensor(trajectory).clone()))
        n, hz = context.shape[0], self.config.horizon
        vals = 10 * k + torch.arange(1, hz + 1, dtype=torch.uint8)
        frames = vals.view(1, hz, 1, 1, 1).expand(n, hz, 3, 2, 2).clone()
        rewards = (torch.arange(1, hz + 1, dtype=torch.float32) * (k + 1)).expand(n, hz).clone()
        return {'frames': frames, 'rewards': rewards}


def values(window):
    return window[:, :, 0, 0, 0].tolist()


def test_window_rolls_by_one_step():
    model = CountingModel()
    env = ImaginationEnv(model, episode_length=2)
    ctx = torch.zeros(2, 3, 3, 2, 2, dtype=torch.uint8)
    ctx[:, 1] = 100
    ctx[:, 2] = 200
    obs = env.reset(ctx)
    assert values(obs) == [[0, 100, 200]] * 2
    obs, r, info = env.step(torch.zeros(2, 4, 2))
    assert values(obs) == [[100, 200, 1]] * 2
    assert r.tolist() == [1.0, 1.0] and info['t'] == 1 and not info['truncated']
    assert info['frames'].shape == (2, 4, 3, 2, 2) and info['rewards'].shape == (2, 4)
    obs, r, info = env.step(torch.zeros(2, 4, 2))
    assert values(obs) == [[200, 1, 11]] * 2
    assert r.tolist() == [2.0, 2.0] and info['truncated']
    assert values(model.calls[1][0]) == [[100, 200, 1]] * 2  # the model saw the rolled window
    obs[:] = 0  # the returned window is a copy
    assert values(env.window) == [[200, 1, 11]] * 2


def test_stride_advances_several_steps_and_sums_their_rewards():
    env = ImaginationEnv(CountingModel(), stride=2)
    env.reset(torch.zeros(1, 3, 3, 2, 2, dtype=torch.uint8))
    obs, r, _ = env.step(torch.zeros(1, 4, 2))
    assert values(obs) == [[0, 1, 2]]
    assert r.tolist() == [3.0]
    obs, r, info = env.step(torch.zeros(1, 4, 2))
    assert values(obs) == [[2, 11, 12]] and r.tolist() == [6.0] and info['t'] == 4


def test_errors():
    with pytest.raises(ValueError, match='stride'):
        ImaginationEnv(CountingModel(), stride=5)
    env = ImaginationEnv(CountingModel())
    with pytest.raises(RuntimeError, match='reset'):
        env.step(torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match='context_frames'):
        env.reset(torch.zeros(1, 2, 3, 2, 2, dtype=torch.uint8))


def test_with_a_real_model_is_seeded(tiny_cfg, batch_factory, randomize):
    model = randomize(DiffDreamer(tiny_cfg), scale=0.1)
    batch = batch_factory(tiny_cfg, b=2)
    ctx = batch['frames'][:, :tiny_cfg.context_frames]

    def rollout(seed):
        env = ImaginationEnv(model, seed=seed)
        obs = env.reset(ctx)
        out = []
        for _ in range(2):
            obs, r, info = env.step(batch['trajectory'])
            assert torch.equal(obs[:, -1], info['frames'][:, 0])
            assert r.shape == (2,)
            out.append((obs, r))
        return out
    a, b, c = rollout(0), rollout(0), rollout(1)
    assert all(torch.equal(x[0], y[0]) and torch.equal(x[1], y[1]) for x, y in zip(a, b))
    assert not torch.equal(a[1][0], c[1][0])
    assert torch.equal(a[1][0][:, :-2], ctx[:, 2:])  # two steps: the window moved by two frames
