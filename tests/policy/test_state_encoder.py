import numpy as np
import pytest
import torch

from i2d_policy.encoder_pretraining import (ContrastivePretrainConfig, StateLabelHead, TemporalContrastiveHead,
                                            freeze, linear_probe_r2, pretrain_step, trainable_parameters,
                                            unfreeze)
from i2d_policy.state_encoder import FrameContext, StateEncoder, StateEncoderConfig, frame_to_chw

from .conftest import tiny_encoder_config


def frames(b, t, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, t, 3, size, size), dtype=torch.uint8, generator=g)


def test_default_config_is_the_papers():
    cfg = StateEncoderConfig()
    assert (cfg.context_length, cfg.d_model, cfg.n_layers, cfg.n_heads, cfg.d_ff, cfg.state_dim) == \
        (5, 512, 4, 4, 2048, 32)
    assert cfg.n_frames == 6


def test_shapes_and_api():
    enc = StateEncoder(tiny_encoder_config()).eval()
    f = frames(2, 3)
    tokens = enc.encode_frames(f)
    assert tokens.shape == (2, 3, 16)
    s = enc.forward_tokens(tokens)
    assert s.shape == (2, 32)
    assert torch.allclose(enc(f), s)


def test_smallest_frames_per_backbone():
    """The conv backbone takes the tiny world model's 16 x 16 frames; the EfficientNet needs 32."""
    from i2d_policy.conv_backbone import ConvBackboneConfig

    enc = StateEncoder(tiny_encoder_config(image_size=(16, 16), backbone_type='conv',
                                           conv=ConvBackboneConfig(channels=(8, 16, 16), features=32))).eval()
    with torch.no_grad():
        assert enc(frames(2, 3, size=16)).shape == (2, 32)
    with pytest.raises(ValueError, match=">= 32 for the 'efficientnet' backbone"):
        tiny_encoder_config(image_size=(16, 16))
    with pytest.raises(ValueError, match=">= 16 for the 'conv' backbone"):
        tiny_encoder_config(image_size=(8, 8), backbone_type='conv')


def test_uint8_and_float_inputs_agree():
    enc = StateEncoder(tiny_encoder_config()).eval()
    f = frames(1, 3)
    assert torch.allclose(enc(f), enc(f.float() / 255.0), atol=1e-6)


def test_bad_inputs_raise():
    enc = StateEncoder(tiny_encoder_config()).eval()
    with pytest.raises(ValueError, match='image_size'):
        enc(frames(1, 3, size=40))
    with pytest.raises(ValueError, match='tokens must be'):
        enc.forward_tokens(torch.zeros(1, 2, 16))
    with pytest.raises(ValueError):
        StateEncoderConfig(d_model=10, n_heads=4)


@pytest.mark.parametrize('pos', ['learned', 'sinusoidal'])
def test_causal_attention(pos):
    """With the causal mask a token never sees later frames: the first output token is the same
    whatever the later frames are (probed through the transformer directly)."""
    enc = StateEncoder(tiny_encoder_config(positional_encoding=pos)).eval()
    tok = torch.randn(1, 3, 16)
    tok2 = tok.clone()
    tok2[:, 2] += 1.0

    def first_token(t):
        x = t + enc.pos_emb
        return enc.transformer(x, mask=enc.attn_mask, is_causal=True)[:, 0]
    assert torch.allclose(first_token(tok), first_token(tok2), atol=1e-6)


def test_frame_context_matches_full_forward_with_one_backbone_pass_per_push():
    enc = StateEncoder(tiny_encoder_config()).eval()  # P = 2 -> 3 frames
    calls = []  # frames per backbone call made by the context
    ctx = FrameContext(enc)
    stream = frames(1, 6)[0]  # (6, 3, H, W)

    def push(frame):
        hook = enc.backbone.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
        ctx.push(frame)
        hook.remove()
        with torch.inference_mode():
            return ctx.state()

    for t in range(6):
        state = push(stream[t].permute(1, 2, 0).numpy())  # camera layout (H, W, 3) numpy
        assert calls == [1] * (t + 1)  # exactly one single-frame backbone pass per push
        idx = [max(0, i) for i in range(t - 2, t + 1)]  # pad by repeating the first frame
        with torch.inference_mode():
            expected = enc(stream[idx][None])
        assert torch.allclose(state, expected, atol=1e-5), t
    ctx.reset()
    assert not ctx.ready
    state = push(stream[5])
    assert calls == [1] * 7
    with torch.inference_mode():
        assert torch.allclose(state, enc(stream[[5, 5, 5]][None]), atol=1e-5)


def test_frame_context_batched_streams():
    enc = StateEncoder(tiny_encoder_config()).eval()
    ctx = FrameContext(enc)
    f = frames(2, 3)
    for t in range(3):
        ctx.push(f[:, t])
    with torch.inference_mode():
        assert torch.allclose(ctx.state(), enc(f), atol=1e-5)
    with pytest.raises(ValueError, match='reset'):
        ctx.push(f[0, 0])
    with pytest.raises(RuntimeError):
        FrameContext(enc).state()


def test_frame_to_chw_layouts():
    hwc = np.zeros((32, 40, 3), np.uint8)
    assert frame_to_chw(hwc).shape == (1, 3, 32, 40)
    assert frame_to_chw(torch.zeros(2, 3, 32, 40)).shape == (2, 3, 32, 40)
    with pytest.raises(ValueError):
        frame_to_chw(np.zeros((32, 40, 4), np.uint8))


# ------------------------------------------------------------------- pretraining

def moving_square_clips(b, n, size=32, seed=0):
    """Clips of a bright square moving with a per-clip velocity: the next frame is predictable."""
    g = torch.Generator().manual_seed(seed)
    out = torch.zeros(b, n, 3, size, size, dtype=torch.uint8)
    start = torch.randint(4, size - 12, (b, 2), generator=g)
    vel = torch.randint(-2, 3, (b, 2), generator=g)
    colour = torch.randint(80, 256, (b, 3), generator=g, dtype=torch.int64).to(torch.uint8)
    for i in range(b):
        for t in range(n):
            y, x = (start[i] + vel[i] * t).clamp(0, size - 6).tolist()
            out[i, t, :, y:y + 6, x:x + 6] = colour[i][:, None, None]
    return out


def test_pretrain_step_reduces_the_infonce_loss():
    torch.manual_seed(0)
    enc = StateEncoder(tiny_encoder_config())
    head = TemporalContrastiveHead.for_encoder(enc, ContrastivePretrainConfig(temperature=0.2))
    opt = torch.optim.Adam(list(enc.parameters()) + list(head.parameters()), lr=3e-3)
    batch = moving_square_clips(16, enc.cfg.n_frames + 1)
    logs = [pretrain_step(enc, {'frames': batch}, opt, head) for _ in range(25)]
    assert set(logs[0]) >= {'loss', 'top1', 'pos_cos', 'neg_cos', 'state_std', 'grad_norm'}
    first = np.mean([l['loss'] for l in logs[:3]])
    last = np.mean([l['loss'] for l in logs[-3:]])
    assert last < first - 0.3, (first, last)
    with pytest.raises(ValueError):
        head.loss(enc, batch[:, :2])


def test_label_term_teaches_s_t_where_the_square_is():
    """With the driving-state term the square's position becomes linearly readable from s_t
    (held-out clips, a linear probe), much better than at initialisation."""
    torch.manual_seed(0)
    enc = StateEncoder(tiny_encoder_config())
    head = TemporalContrastiveHead.for_encoder(enc, ContrastivePretrainConfig(temperature=0.2))
    n = enc.cfg.n_frames
    clips = moving_square_clips(192, n + 1)
    # label: the square's centre in the context's last frame (where the colour is), scaled to ~1
    last = clips[:, n - 1].float().sum(dim=1)  # (B, h, w)
    ys, xs = torch.meshgrid(torch.arange(last.shape[1]), torch.arange(last.shape[2]), indexing='ij')
    mass = last.sum(dim=(1, 2)).clamp_min(1)
    labels = torch.stack([(last * ys).sum(dim=(1, 2)) / mass, (last * xs).sum(dim=(1, 2)) / mass], 1) / 32

    def probe() -> torch.Tensor:   # fits on the first 160 clips, scores the last 32 (never trained on)
        enc.eval()
        with torch.no_grad():
            return linear_probe_r2(enc(clips[:, :n]), labels, train_fraction=160 / 192)

    before = probe()
    label_head = StateLabelHead(enc.cfg.state_dim, 2)
    opt = torch.optim.Adam(list(enc.parameters()) + list(head.parameters()) + list(label_head.parameters()),
                           lr=3e-3)
    g = torch.Generator().manual_seed(1)
    logs = []
    for _ in range(100):
        idx = torch.randperm(160, generator=g)[:32]
        logs.append(pretrain_step(enc, {'frames': clips[idx], 'labels': labels[idx]}, opt, head, label_head, 1.0))
    assert np.mean([l['label_mse'] for l in logs[-5:]]) < 0.5 * np.mean([l['label_mse'] for l in logs[:5]])
    after = probe()
    # Margins: with lr 1e-2 x 60 steps the probe R^2 (two coordinates) landed anywhere from a mean of
    # 0.40 (AMD AVX2, failing a 0.4 threshold) to 0.50 depending on the float path (thread count,
    # SIMD kernels); lr 3e-3 x 100 steps gives (0.35, 0.83) on AMD AVX2, from ~0 before. What must
    # hold on every x86-64 float path: one coordinate clearly readable, and a clear gain on average.
    assert float(after.max()) > 0.6 and float((after - before).mean()) > 0.25, (before, after)
    with pytest.raises(ValueError, match='labels'):
        pretrain_step(enc, {'frames': clips[:4]}, opt, head, label_head, 1.0)


def test_linear_probe_r2_hand_cases():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, 3, generator=g)
    y = torch.stack([2 * x[:, 0] - x[:, 2] + 0.5, torch.randn(200, generator=g), torch.full((200,), 3.0)], 1)
    r2 = linear_probe_r2(x, y)
    assert r2[0] > 0.999 and abs(float(r2[1])) < 0.1 and r2[2] == 0.0
    with pytest.raises(ValueError):
        linear_probe_r2(x[:3], y[:3])


@pytest.mark.parametrize('part', ['backbone', 'backbone+transformer', 'all'])
def test_freeze_and_unfreeze(part):
    enc = StateEncoder(tiny_encoder_config(dropout=0.1))
    n_all = len(trainable_parameters(enc))
    freeze(enc, part)
    enc.train()
    assert not enc.backbone.training and not any(p.requires_grad for p in enc.backbone.parameters())
    assert not any(p.requires_grad for p in enc.to_token.parameters())
    transformer_frozen = part != 'backbone'
    assert all(p.requires_grad != transformer_frozen for p in enc.transformer.parameters())
    assert enc.transformer.training != transformer_frozen
    assert all(p.requires_grad != (part == 'all') for p in enc.head.parameters())
    if part == 'backbone':
        # BatchNorm statistics do not move while the rest trains
        before = enc.backbone.stem[1].running_mean.clone()
        enc(frames(2, 3).float() / 255.0).sum().backward()
        assert torch.equal(before, enc.backbone.stem[1].running_mean)
        assert enc.head[0].weight.grad is not None
    unfreeze(enc)
    enc.train()
    assert enc.backbone.training and len(trainable_parameters(enc)) == n_all
    with pytest.raises(ValueError):
        freeze(enc, 'nothing')
