import os

import pytest
import torch

from i2d_policy.actions import DEFAULT_ACTION_SPACE, ActionSpace
from i2d_policy.dpa import DPAConfig, DiffusionPolicyActor, config_diff
from i2d_policy.state_encoder import FrameContext

from .conftest import tiny_dpa_config, tiny_unet_config


def frames(b, n=3, size=32):
    return torch.randint(0, 256, (b, n, 3, size, size), dtype=torch.uint8)


def test_predict_action_from_frames_and_state():
    actor = DiffusionPolicyActor(tiny_dpa_config()).eval()
    out = actor.predict_action(frames=frames(2), seed=0)
    assert out['bins'].shape == (2, 9) and out['bins'].dtype == torch.int64
    assert out['bins'].min() >= 0 and out['bins'].max() <= 10
    assert out['onehot'].shape == (2, 9, 11) and torch.all(out['onehot'].sum(-1) == 1)
    assert torch.equal(out['onehot'].argmax(-1), out['bins'])
    assert torch.allclose(out['dy'], DEFAULT_ACTION_SPACE.bins_to_dy(out['bins']))
    assert out['x0'].shape == (2, 9, 11) and out['state'].shape == (2, 32) and out['value'].shape == (2,)
    again = actor.predict_action(state=out['state'], seed=0)
    assert torch.equal(again['bins'], out['bins'])  # eta = 0 and the same seed: the same plan
    chain = actor.predict_action(state=out['state'], seed=0, eta=1.0, return_chain=True)
    assert chain['chain'].shape == (2, 6, 9, 11) and chain['log_probs'].shape == (2, 5)
    with pytest.raises(ValueError, match='exactly one'):
        actor.predict_action()
    with pytest.raises(ValueError, match='state must be'):
        actor.predict_action(state=torch.zeros(2, 7))


def test_predict_action_with_a_frame_context_and_traced_unet():
    actor = DiffusionPolicyActor(tiny_dpa_config()).eval()
    f = frames(1)
    ctx = FrameContext(actor.encoder)
    for t in range(3):
        ctx.push(f[0, t])
    a = actor.predict_action(state=ctx.state(), seed=4)
    b = actor.predict_action(frames=f, seed=4, eps_net=actor.trace_unet(1))
    assert torch.equal(a['bins'], b['bins'])


def test_config_validation_and_dict_round_trip():
    cfg = tiny_dpa_config()
    assert DPAConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match='action space'):
        tiny_dpa_config(action_space=ActionSpace(horizon=8))
    with pytest.raises(ValueError, match='cond_dim'):
        tiny_dpa_config(unet=tiny_unet_config(cond_dim=16))
    with pytest.raises(ValueError, match='unknown config keys'):
        DPAConfig.from_dict({**cfg.to_dict(), 'bogus': 1})


def test_checkpoint_round_trip(tmp_path):
    actor = DiffusionPolicyActor(tiny_dpa_config()).eval()
    path = actor.save(tmp_path / 'ckpt' / 'dpa.pt', extra={'iteration': 12})
    assert path.is_file()
    assert os.listdir(path.parent) == ['dpa.pt']  # the temporary file is gone
    f = frames(2)
    expected = actor.predict_action(frames=f, seed=1, eta=1.0)

    other = DiffusionPolicyActor(tiny_dpa_config()).eval()
    assert not torch.equal(other.predict_action(frames=f, seed=1, eta=1.0)['x0'], expected['x0'])
    assert other.load(path) == {'iteration': 12}
    got = other.predict_action(frames=f, seed=1, eta=1.0)
    assert torch.equal(got['x0'], expected['x0']) and torch.equal(got['value'], expected['value'])

    rebuilt = DiffusionPolicyActor.from_checkpoint(path).eval()
    assert rebuilt.cfg == actor.cfg
    assert torch.equal(rebuilt.predict_action(frames=f, seed=1, eta=1.0)['x0'], expected['x0'])
    # overwriting is atomic too
    actor.save(path)
    assert os.listdir(path.parent) == ['dpa.pt']


def test_incompatible_checkpoint_names_the_difference(tmp_path):
    path = DiffusionPolicyActor(tiny_dpa_config()).save(tmp_path / 'a.pt')
    other = DiffusionPolicyActor(tiny_dpa_config(n_steps=7, unet=tiny_unet_config(dim=16)))
    with pytest.raises(ValueError) as info:
        other.load(path)
    msg = str(info.value)
    assert 'unet.dim: checkpoint 8, this actor 16' in msg
    assert 'diffusion.n_steps: checkpoint 5, this actor 7' in msg
    assert config_diff({'a': {'b': 1}}, {'a': {'b': 1}}) == []


def test_a_checkpoint_from_before_a_config_field_loads_with_the_default(tmp_path):
    """Fields added to the config later (e.g. encoder.backbone_type) are absent from older
    checkpoints: they take their defaults, and only real differences are refused."""
    actor = DiffusionPolicyActor(tiny_dpa_config())
    path = actor.save(tmp_path / 'old.pt')
    payload = torch.load(path, weights_only=True)
    del payload['config']['encoder']['backbone_type'], payload['config']['encoder']['conv']
    torch.save(payload, path)
    rebuilt = DiffusionPolicyActor.from_checkpoint(path)
    assert rebuilt.cfg == actor.cfg and rebuilt.cfg.encoder.backbone_type == 'efficientnet'
    payload['config']['encoder']['backbone_type'] = 'conv'
    torch.save(payload, path)
    with pytest.raises(ValueError, match='backbone_type'):
        actor.load(path)


@pytest.mark.parametrize('content', [b'', b'not a checkpoint at all', 'truncated', 'foreign'])
def test_corrupt_checkpoint_raises_a_clear_error(tmp_path, content):
    path = tmp_path / 'bad.pt'
    if content == 'truncated':
        DiffusionPolicyActor(tiny_dpa_config()).save(path)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif content == 'foreign':
        torch.save({'weights': torch.zeros(3)}, path)
    else:
        path.write_bytes(content)
    actor = DiffusionPolicyActor(tiny_dpa_config())
    with pytest.raises(ValueError, match='not a (readable )?DPA checkpoint'):
        actor.load(path)
    with pytest.raises(ValueError):
        DiffusionPolicyActor.from_checkpoint(path)
    with pytest.raises(FileNotFoundError):
        actor.load(tmp_path / 'missing.pt')


def test_predict_mode_is_the_per_waypoint_majority_of_the_policys_draws():
    actor = DiffusionPolicyActor(tiny_dpa_config()).eval()
    f = frames(2)
    out = actor.predict_mode(f, samples=7, seed=3, eta=1.0)
    assert out['bins'].shape == (2, 9) and out['agreement'].shape == (2, 9)
    # the same draws by hand: the state repeated 7 times, one sampler call with the same seed
    with torch.no_grad():
        state = actor.encoder(f)
    draws = actor.predict_action(state=state.repeat_interleave(7, 0), seed=3, eta=1.0)['bins'].view(2, 7, 9)
    for b in range(2):
        for h in range(9):
            values, counts = torch.unique(draws[b, :, h], return_counts=True)
            assert out['bins'][b, h] == values[counts.argmax()]   # unique sorts: ties go to the lower bin
            assert out['agreement'][b, h] == pytest.approx(float(counts.max()) / 7)
    assert torch.equal(actor.predict_mode(f, samples=7, seed=3, eta=1.0)['bins'], out['bins'])
    with pytest.raises(ValueError):
        actor.predict_mode(f, samples=0)
