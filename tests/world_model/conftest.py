"""Shared fixtures of the world-model tests: tiny configs, random batches, non-trivial weights."""

import pytest
import torch

from i2d_world_model import config as C

torch.set_num_threads(2)


def randomize_(module: torch.nn.Module, seed: int = 0, scale: float = 0.2) -> torch.nn.Module:
    """Overwrite every parameter with small random values, so zero-initialised layers (AdaGN,
    output convs, attention projections) take part and the tests see a non-trivial network."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * scale)
    return module


def make_batch(cfg: C.WorldModelConfig, b: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (b, cfg.clip_frames, *cfg.frame_shape), generator=g, dtype=torch.uint8)
    traj = torch.zeros(b, cfg.horizon, 2)
    traj[..., 0] = torch.arange(1, cfg.horizon + 1, dtype=torch.float32)
    dy = (torch.randint(0, 11, (b, cfg.horizon), generator=g).float() - 5) * 0.1  # 11 bins over (-0.5, 0.5)
    traj[..., 1] = dy.cumsum(1)
    rewards = torch.randn(b, cfg.horizon, generator=g)
    return {'frames': frames, 'trajectory': traj, 'rewards': rewards}


@pytest.fixture
def tiny_cfg() -> C.WorldModelConfig:
    return C.tiny()


@pytest.fixture
def randomize():
    """randomize(module, seed=0, scale=0.2) -> module, see randomize_."""
    return randomize_


@pytest.fixture
def batch_factory():
    """batch_factory(cfg, b=2, seed=0) -> training batch dict, see make_batch."""
    return make_batch


@pytest.fixture
def one_thread():
    """One torch thread: these small networks run several times faster than on two busy cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
