import pytest
import torch

from i2d_policy.unet1d import ResidualBlock, UNet1D, UNet1DConfig

from .conftest import tiny_unet_config


@pytest.mark.parametrize('mults,padded', [((1,), 9), ((1, 2), 10), ((1, 2, 4), 12), ((1, 2, 4, 8), 16)])
def test_shapes_and_padding(mults, padded):
    cfg = tiny_unet_config(dim_mults=mults, blocks_per_level=2, mid_blocks=2)
    assert cfg.padded_horizon == padded
    net = UNet1D(cfg)
    x = torch.randn(3, 9, 11)
    eps = net(x, torch.tensor([0, 10, 99]), torch.randn(3, 32))
    assert eps.shape == (3, 9, 11)
    n_levels = len(mults)
    assert len(net.res_blocks) == 2 * n_levels + 2 + 2 * (n_levels - 1)


def test_default_is_diffuser_like():
    cfg = UNet1DConfig()
    assert (cfg.dim_mults, cfg.blocks_per_level, cfg.mid_blocks) == ((1, 2), 1, 1)  # the latency choice
    net = UNet1D(cfg)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv1d) and m.kernel_size == (5,)]
    assert convs and all(m.padding == (2,) for m in convs)
    assert all(isinstance(b.block1.norm, torch.nn.GroupNorm) and b.block1.conv.kernel_size == (5,)
               for b in net.res_blocks)
    # Conv1dBlock's direct-op forward is Conv1d -> GroupNorm -> Mish
    blk = net.res_blocks[0].block1
    x = torch.randn(2, blk.conv.in_channels, 9)
    assert torch.allclose(blk(x), torch.nn.functional.mish(blk.norm(blk.conv(x))), atol=1e-6)
    assert net(torch.randn(1, 9, 11), torch.tensor([5]), torch.randn(1, 32)).shape == (1, 9, 11)


def test_film_split_equals_forward():
    net = UNet1D(tiny_unet_config())
    x, t, c = torch.randn(4, 9, 11), torch.randint(0, 100, (4,)), torch.randn(4, 32)
    film = net.film(t, c)
    assert film.shape == (4, sum(net.film_sizes))
    assert torch.allclose(net.forward_with_film(x, film), net(x, t, c))


def test_conditioning_and_step_change_the_output():
    net = UNet1D(tiny_unet_config())
    # FiLM output layers start random, so both inputs matter from the start
    x = torch.randn(2, 9, 11)
    t = torch.tensor([3, 3])
    c = torch.randn(2, 32)
    base = net(x, t, c)
    assert not torch.allclose(base, net(x, t, c + 1.0))
    assert not torch.allclose(base, net(x, torch.tensor([60, 60]), c))
    # per-sample: changing sample 1's state leaves sample 0 alone
    c2 = c.clone()
    c2[1] += 1.0
    assert torch.allclose(base[0], net(x, t, c2)[0], atol=1e-6)


def test_all_parameters_get_gradients():
    net = UNet1D(tiny_unet_config(dim_mults=(1, 2, 4)))
    net(torch.randn(2, 9, 11), torch.tensor([1, 50]), torch.randn(2, 32)).pow(2).sum().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing


def test_film_is_scale_and_shift():
    block = ResidualBlock(4, 4, 6, 5, 2)
    x = torch.randn(1, 4, 8)
    one, zero = torch.ones(1, 4, 1), torch.zeros(1, 4, 1)
    h = block.block1(x)
    assert torch.allclose(block(x, one, zero), block.block2(h) + x)
    assert torch.allclose(block(x, 2 * one, zero + 0.5), block.block2(2 * h + 0.5) + x)
