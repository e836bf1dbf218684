import torch

from i2d_policy.efficientnet import (B0_STAGES, EfficientNet, EfficientNetConfig, MBConv,
                                     round_channels, round_repeats)

from .conftest import TINY_BACKBONE


def test_b0_structure():
    net = EfficientNet()
    blocks = [m for m in net.modules() if isinstance(m, MBConv)]
    assert len(blocks) == sum(r for *_, r in B0_STAGES) == 16
    assert net.out_dim == 1280
    n_params = sum(p.numel() for p in net.parameters())
    # B0 is 5.3 M parameters with its 1000-class classifier (1.28 M); the trunk is ~4.0 M.
    assert 3.9e6 < n_params < 4.1e6
    # depthwise convolutions and squeeze-excitation are there
    dw = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d) and m.groups > 1]
    assert len(dw) == 16 and all(m.groups == m.in_channels for m in dw)


def test_scaling_rules():
    assert round_channels(32, 1.0) == 32
    assert round_channels(32, 0.1) == 8  # never below the divisor
    assert round_channels(40, 1.1) == 48  # rounds to a multiple of 8
    assert round_repeats(3, 0.1) == 1 and round_repeats(4, 1.2) == 5


def test_tiny_shapes_any_size():
    net = EfficientNet(TINY_BACKBONE).eval()
    for h, w in ((32, 32), (48, 64), (64, 64)):
        out = net(torch.randn(3, 3, h, w))
        assert out.shape == (3, net.out_dim)
        assert torch.isfinite(out).all()


def test_gradients_reach_the_stem():
    net = EfficientNet(TINY_BACKBONE)
    net(torch.randn(2, 3, 32, 32)).sum().backward()
    assert net.stem[0].weight.grad is not None and net.stem[0].weight.grad.abs().sum() > 0


def test_stochastic_depth_only_in_training():
    net = EfficientNet(EfficientNetConfig(width_mult=0.1, depth_mult=0.5, drop_path_rate=0.9))
    x = torch.randn(4, 3, 32, 32)
    net.train()
    torch.manual_seed(1)
    a = net(x)
    torch.manual_seed(2)
    b = net(x)
    assert not torch.allclose(a, b)
    net.eval()
    assert torch.equal(net(x), net(x))
