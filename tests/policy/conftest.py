"""Tiny configurations shared by the DPA tests (everything here runs in well under a second)."""
from __future__ import annotations

import pytest
import torch

from i2d_policy.ddim import DiffusionConfig
from i2d_policy.dpa import DPAConfig
from i2d_policy.efficientnet import EfficientNetConfig
from i2d_policy.state_encoder import StateEncoderConfig
from i2d_policy.unet1d import UNet1DConfig

TINY_BACKBONE = EfficientNetConfig(width_mult=0.1, depth_mult=0.1)


def tiny_encoder_config(**overrides) -> StateEncoderConfig:
    kw = dict(image_size=(32, 32), context_length=2, d_model=16, n_layers=1, n_heads=2, d_ff=32,
              state_dim=32, mlp_hidden=(16,), dropout=0.0, backbone=TINY_BACKBONE)
    kw.update(overrides)
    return StateEncoderConfig(**kw)


def tiny_unet_config(**overrides) -> UNet1DConfig:
    kw = dict(dim=8, dim_mults=(1, 2), blocks_per_level=1, mid_blocks=1, step_embed_dim=8)
    kw.update(overrides)
    return UNet1DConfig(**kw)


def tiny_dpa_config(n_steps: int = 5, **overrides) -> DPAConfig:
    kw = dict(encoder=tiny_encoder_config(), unet=tiny_unet_config(),
              diffusion=DiffusionConfig(n_steps=n_steps, n_train_timesteps=100), value_hidden=(32,))
    kw.update(overrides)
    return DPAConfig(**kw)


@pytest.fixture(autouse=True)
def _one_thread_and_seed():
    """Few threads (the machine is shared) and a fixed global seed for every test."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)
