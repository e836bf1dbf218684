"""Reward head: actions, windows the state encoder sees, external encoder frozen and unsaved."""

import pytest
import torch

from i2d_world_model.reward_head import RewardHead, actions_from_trajectory, window_index
from i2d_world_model.world_model import DiffDreamer


def test_actions_are_per_step_increments_from_the_origin():
    traj = torch.tensor([[[1.0, 0.1], [2.0, 0.3], [3.0, 0.2]]])
    torch.testing.assert_close(actions_from_trajectory(traj),
                               torch.tensor([[[1.0, 0.1], [1.0, 0.2], [1.0, -0.1]]]))


def test_window_index_ends_at_each_future_frame():
    # P+1 = 3 context frames (clip indices 0..2, current = 2), H = 2
    assert window_index(3, 2).tolist() == [[1, 2, 3], [2, 3, 4]]


class RecordingEncoder(torch.nn.Module):
    def __init__(self, state_dim):
        super().__init__()
        self.proj = torch.nn.Linear(3, state_dim)
        self.seen = []

    def forward(self, frames):
        self.seen.append(frames.clone())
        assert frames.dtype == torch.uint8
        return self.proj(frames.float().mean(dim=(1, 3, 4)))  # (N, state_dim)


def test_external_encoder_sees_the_most_recent_windows_and_stays_frozen(tiny_cfg, batch_factory):
    enc = RecordingEncoder(tiny_cfg.reward.state_dim)
    model = DiffDreamer(tiny_cfg, state_encoder=enc)
    batch = batch_factory(tiny_cfg, b=2)
    clip = batch['frames']
    r = model.reward_head(clip, batch['trajectory'])
    assert r.shape == (2, tiny_cfg.horizon)
    (win,) = enc.seen
    n = tiny_cfg.context_frames
    assert win.shape == (2 * tiny_cfg.horizon, n, *tiny_cfg.frame_shape)
    for b in range(2):
        for i in range(tiny_cfg.horizon):
            assert torch.equal(win[b * tiny_cfg.horizon + i], clip[b, i + 1:i + 1 + n])
    # not part of the world model: not trained, not saved
    sd = model.state_dict()
    assert not any(k.startswith('reward_head.fallback') for k in sd)
    assert all(t.data_ptr() != enc.proj.weight.data_ptr() for t in sd.values())
    assert all(p is not q for p in enc.parameters() for q in model.parameters())
    r.sum().backward()
    assert enc.proj.weight.grad is None
    assert model.reward_head.mlp[0].weight.grad is not None


def test_encoder_with_wrong_width_is_reported(tiny_cfg, batch_factory):
    model = DiffDreamer(tiny_cfg, state_encoder=lambda f: torch.zeros(f.shape[0], 5))
    batch = batch_factory(tiny_cfg)
    with pytest.raises(ValueError, match='state encoder returned shape'):
        model.reward_head(batch['frames'], batch['trajectory'])


def test_fallback_shared_features_equal_encoding_each_window(tiny_cfg, batch_factory, randomize):
    head = randomize(RewardHead(tiny_cfg))
    clip = batch_factory(tiny_cfg)['frames']
    s = head.states(clip)  # each frame encoded once
    windows = clip[:, window_index(tiny_cfg.context_frames, tiny_cfg.horizon)].flatten(0, 1)
    torch.testing.assert_close(s.flatten(0, 1), head.fallback(windows))
