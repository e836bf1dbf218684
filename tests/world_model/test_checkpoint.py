"""Checkpoints: round trip, atomic write, incompatible / corrupt / foreign files give clear errors."""

import dataclasses

import pytest
import torch

from i2d_world_model import config as C
from i2d_world_model.autoregressive import AutoregressiveWorldModel
from i2d_world_model.checkpoint import CheckpointError
from i2d_world_model.world_model import DiffDreamer


@pytest.fixture
def saved(tmp_path, tiny_cfg, randomize):
    model = randomize(DiffDreamer(tiny_cfg), scale=0.1)
    path = tmp_path / 'sub' / 'wm.pt'
    model.save(path, extra={'step': 12})
    return model, path


def test_round_trip_gives_the_same_model(saved, batch_factory, tiny_cfg):
    model, path = saved
    assert [p.name for p in path.parent.iterdir()] == ['wm.pt']  # no temporary file left behind
    loaded = DiffDreamer.load(path)
    assert loaded.config == tiny_cfg and loaded.checkpoint_extra == {'step': 12}
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b)
    batch = batch_factory(tiny_cfg, b=1)
    ctx = batch['frames'][:, :tiny_cfg.context_frames]
    assert torch.equal(model.imagine(ctx, batch['trajectory'], seed=1)['frames'],
                       loaded.imagine(ctx, batch['trajectory'], seed=1)['frames'])
    raw = torch.load(path, weights_only=True)  # plain data only
    assert isinstance(raw['config'], dict) and raw['kind'] == 'diffdreamer'


def test_overwrite_is_atomic_replace(saved):
    model, path = saved
    model.save(path, extra={'step': 13})
    assert DiffDreamer.load(path).checkpoint_extra == {'step': 13}
    assert len(list(path.parent.iterdir())) == 1


def test_incompatible_config_is_rejected_naming_the_fields(saved, tiny_cfg):
    _, path = saved
    other = dataclasses.replace(tiny_cfg, unet=dataclasses.replace(tiny_cfg.unet, channels=(8, 8)))
    with pytest.raises(CheckpointError, match=r'incompatible.*unet\.channels: \[8, 16\] vs \[8, 8\]'):
        DiffDreamer(other).load_weights(path)
    # sampler settings are not part of the weights: a model with other ones loads fine
    runtime = dataclasses.replace(tiny_cfg, edm=C.EDMConfig(n_sampling_steps=5, sampler='heun'))
    assert DiffDreamer(runtime).load_weights(path) == {'step': 12}


def test_corrupt_and_foreign_files(tmp_path, saved):
    _, path = saved
    garbage = tmp_path / 'garbage.pt'
    garbage.write_bytes(b'not a checkpoint at all')
    with pytest.raises(CheckpointError, match='not a readable checkpoint'):
        DiffDreamer.load(garbage)
    truncated = tmp_path / 'truncated.pt'
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match='not a readable checkpoint'):
        DiffDreamer.load(truncated)
    foreign = tmp_path / 'foreign.pt'
    torch.save({'weights': torch.zeros(2)}, foreign)
    with pytest.raises(CheckpointError, match='not an i2d_world_model checkpoint'):
        DiffDreamer.load(foreign)
    with pytest.raises(FileNotFoundError, match='not found'):
        DiffDreamer.load(tmp_path / 'missing.pt')
    with pytest.raises(CheckpointError, match="holds a 'diffdreamer' model, not 'autoregressive'"):
        AutoregressiveWorldModel.load(path)


def test_stored_config_that_this_code_cannot_read(tmp_path, saved):
    _, path = saved
    payload = torch.load(path, weights_only=True)
    payload['config']['unet']['new_field'] = 3
    bad = tmp_path / 'newer.pt'
    torch.save(payload, bad)
    with pytest.raises(CheckpointError, match=r"stored config is not valid.*unknown keys \['new_field'\]"):
        DiffDreamer.load(bad)


def test_state_encoder_must_match_what_the_head_was_trained_with(tmp_path, tiny_cfg, saved):
    _, path = saved
    enc = lambda f: torch.zeros(f.shape[0], tiny_cfg.reward.state_dim)  # noqa: E731
    with pytest.raises(CheckpointError, match='internal fallback encoder'):
        DiffDreamer.load(path, state_encoder=enc)
    ext = tmp_path / 'ext.pt'
    DiffDreamer(tiny_cfg, state_encoder=enc).save(ext)
    with pytest.raises(CheckpointError, match='external state encoder'):
        DiffDreamer.load(ext)
    assert DiffDreamer.load(ext, state_encoder=enc).reward_head.external_encoder is enc


def test_autoregressive_round_trip(tmp_path, tiny_cfg, randomize):
    ar = randomize(AutoregressiveWorldModel(tiny_cfg), scale=0.1)
    ar.save(tmp_path / 'ar.pt')
    loaded = AutoregressiveWorldModel.load(tmp_path / 'ar.pt')
    assert all(torch.equal(a, b) for a, b in zip(ar.state_dict().values(), loaded.state_dict().values()))
