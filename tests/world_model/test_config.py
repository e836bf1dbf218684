"""Config dataclasses: presets, dict round trip, validation messages."""

import dataclasses

import pytest

from i2d_world_model import config as C


@pytest.mark.parametrize('name', ['tiny', 'default', 'large'])
def test_presets_round_trip_through_plain_dicts(name):
    cfg = C.PRESETS[name]()
    d = cfg.to_dict()
    assert isinstance(d['unet']['channels'], list)  # plain types only (checkpoint-safe)
    assert C.WorldModelConfig.from_dict(d) == cfg


def test_fixed_facts_of_the_default():
    cfg = C.default()
    assert (cfg.image_height, cfg.image_width) == (64, 64)
    assert cfg.past_frames == 5 and cfg.context_frames == 6 and cfg.horizon == 9 and cfg.clip_frames == 15
    assert cfg.space == 'pixel'
    assert (cfg.edm.sigma_data, cfg.edm.P_mean, cfg.edm.P_std, cfg.edm.n_sampling_steps) == (0.5, -0.4, 1.2, 2)
    assert cfg.plan_warp and not C.tiny().plan_warp
    assert cfg.loss.lambda_structure == 0.1
    assert cfg.trajectory.embed_dim == 2 * (1 + 2 * cfg.trajectory.n_frequencies)


def test_every_field_has_a_docstring():
    src = open(C.__file__).read()
    for cls in (C.VideoUNetConfig, C.EDMConfig, C.TrajectoryConfig, C.RewardHeadConfig, C.LossConfig,
                C.WorldModelConfig):
        for f in dataclasses.fields(cls):
            head = src.split(f'class {cls.__name__}(')[1]
            after = head.split(f'\n    {f.name}:')[1].split('\n')[1].strip()
            assert after.startswith('"""'), f'{cls.__name__}.{f.name} has no docstring line'


def test_from_dict_names_unknown_and_missing_keys():
    d = C.tiny().to_dict()
    d['unet']['bogus'] = 1
    del d['unet']['cond_dim']
    with pytest.raises(C.ConfigError, match=r"unknown keys \['bogus'\], missing keys \['cond_dim'\]"):
        C.WorldModelConfig.from_dict(d)


@pytest.mark.parametrize('make, match', [
    (lambda: C.VideoUNetConfig(channels=(30, 64), norm_groups=8), 'norm_groups'),
    (lambda: dataclasses.replace(C.default(), image_height=60), 'divisible'),
    (lambda: dataclasses.replace(C.default(), space='voxel'), "'pixel' or 'latent'"),
    (lambda: C.EDMConfig(sampler='ddim'), 'sampler'),
    (lambda: C.EDMConfig(sigma_min=5.0, sigma_max=1.0), 'sigma_min'),
    (lambda: dataclasses.replace(C.default(), horizon=0), 'horizon'),
])
def test_invalid_values_are_rejected_with_the_field_named(make, match):
    with pytest.raises(C.ConfigError, match=match):
        make()
