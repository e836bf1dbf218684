"""The state encoder of Imagine-2-Drive (section III-A, "Approximate POMDP with MDP").

A single camera frame does not make the driving problem Markov, so the state is built from the
current frame and the ``P`` past ones (ViNT's recipe, which the paper follows)::

    o_{t-P..t}  --EfficientNet-B0 per frame-->  zeta(o_i) in R^1280  --linear-->  tokens in R^d_model
    tokens + positional encoding  --decoder-only transformer (causal, n_L=4, n_H=4, d_FF=2048)-->
    flatten the P+1 output tokens  --MLP-->  s_t in R^32

Frames come in as ``(B, T, 3, H, W)`` (oldest first), uint8 in [0, 255] or float in [0, 1]; the
encoder normalises pixels itself. The backbone part is exposed on its own
(:meth:`StateEncoder.encode_frames`) so a streaming caller runs it once per *new* frame and keeps
the tokens of the context: :class:`FrameContext` does exactly that for the policy node.

The paper uses a pretrained encoder; nothing can be downloaded here (NOTES.md section 5), so the
weights come from :mod:`i2d_policy.encoder_pretraining`, or the encoder is trained end to end by
PPO with the small convolutional backbone (``backbone_type='conv'``, :mod:`i2d_policy.conv_backbone`)
in place of the EfficientNet (docs/dpa_training.md: which learns faster, measured).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from .conv_backbone import ConvBackbone, ConvBackboneConfig
from .efficientnet import EfficientNet, EfficientNetConfig

#: Per-channel pixel statistics used for normalisation (the usual ImageNet values; any fixed
#: affine map works since nothing is pretrained, these keep activations near unit scale).
PIXEL_MEAN = (0.485, 0.456, 0.406)
PIXEL_STD = (0.229, 0.224, 0.225)

#: Names accepted by :meth:`StateEncoder.parts` (and by ``encoder_pretraining.freeze``).
ENCODER_PARTS = ('backbone', 'backbone+transformer', 'all')
BACKBONE_TYPES = ('efficientnet', 'conv')
#: Smallest frame side each backbone takes: the EfficientNet downsamples by 32; the padded
#: Nature-DQN convolutions still leave a 2 x 2 map at 16 x 16 (the tiny world model's frames).
MIN_IMAGE_SIZE = {'efficientnet': 32, 'conv': 16}


@dataclass
class StateEncoderConfig:
    """Architecture of the state encoder (defaults: the paper's values, NOTES.md frame size)."""

    image_size: tuple[int, int] = (64, 64)
    """(height, width) of the camera frames; checked on input (at least 32 for the EfficientNet, 16 for
    the 'conv' backbone: MIN_IMAGE_SIZE)."""
    context_length: int = 5
    """P, the number of past frames; the encoder sees P + 1 frames (past and current)."""
    d_model: int = 512
    """Width of the frame tokens and of the transformer."""
    n_layers: int = 4
    """Number of transformer blocks (n_L)."""
    n_heads: int = 4
    """Attention heads per block (n_H)."""
    d_ff: int = 2048
    """Hidden width of each block's feed-forward layer (d_FF)."""
    state_dim: int = 32
    """Size of the state embedding s_t."""
    mlp_hidden: tuple[int, ...] = (256, 128, 64)
    """Hidden widths of the MLP from the flattened tokens to s_t (ViNT-like funnel)."""
    dropout: float = 0.1
    """Dropout inside the transformer (attention and feed-forward) and after the positional encoding."""
    positional_encoding: str = 'learned'
    """'learned' (one vector per context slot) or 'sinusoidal' (fixed)."""
    causal: bool = True
    """Causal self-attention mask (decoder-only transformer): token i attends to frames <= i."""
    backbone: EfficientNetConfig = field(default_factory=EfficientNetConfig)
    """The per-frame EfficientNet (width/depth multipliers 1.0 = B0)."""
    backbone_type: str = 'efficientnet'
    """Per-frame network: 'efficientnet' (the paper's; configured by ``backbone``) or 'conv' (the small
    Nature-DQN convolutions of :mod:`i2d_policy.conv_backbone`, cheap to train end to end by PPO)."""
    conv: ConvBackboneConfig = field(default_factory=ConvBackboneConfig)
    """The 'conv' backbone's widths (ignored for 'efficientnet')."""

    @property
    def n_frames(self) -> int:
        """P + 1: frames per state."""
        return self.context_length + 1

    def __post_init__(self) -> None:
        if isinstance(self.backbone, dict):
            self.backbone = EfficientNetConfig(**self.backbone)
        if isinstance(self.conv, dict):
            self.conv = ConvBackboneConfig(**self.conv)
        if self.backbone_type not in BACKBONE_TYPES:
            raise ValueError(f'backbone_type must be one of {BACKBONE_TYPES}, got {self.backbone_type!r}')
        self.image_size = tuple(int(v) for v in self.image_size)  # type: ignore[assignment]
        self.mlp_hidden = tuple(int(v) for v in self.mlp_hidden)
        least = MIN_IMAGE_SIZE[self.backbone_type]
        if len(self.image_size) != 2 or min(self.image_size) < least:
            raise ValueError(f'image_size must be (height, width) >= {least} for the {self.backbone_type!r} '
                             f'backbone, got {self.image_size}')
        if self.context_length < 0:
            raise ValueError(f'context_length must be >= 0, got {self.context_length}')
        if self.d_model % self.n_heads:
            raise ValueError(f'd_model {self.d_model} is not divisible by n_heads {self.n_heads}')
        if self.positional_encoding not in ('learned', 'sinusoidal'):
            raise ValueError("positional_encoding must be 'learned' or 'sinusoidal', "
                             f'got {self.positional_encoding!r}')


def sinusoidal_table(n_positions: int, dim: int) -> torch.Tensor:
    """(n_positions, dim) fixed sine/cosine positional encodings (Vaswani et al.)."""
    pos = torch.arange(n_positions, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(n_positions, dim)
    table[:, 0::2] = torch.sin(pos * freq)
    table[:, 1::2] = torch.cos(pos * freq[: dim // 2])
    return table


class StateEncoder(nn.Module):
    """Frames of the past P steps and now -> state s_t (see the module docstring)."""

    def __init__(self, cfg: StateEncoderConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or StateEncoderConfig()
        n = cfg.n_frames
        self.register_buffer('pixel_mean', torch.tensor(PIXEL_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer('pixel_std', torch.tensor(PIXEL_STD).view(1, 3, 1, 1), persistent=False)

        if cfg.backbone_type == 'conv':
            self.backbone: nn.Module = ConvBackbone(cfg.conv, cfg.image_size)
        else:
            self.backbone = EfficientNet(cfg.backbone)
        self.to_token = nn.Linear(self.backbone.out_dim, cfg.d_model)
        if cfg.positional_encoding == 'learned':
            self.pos_emb = nn.Parameter(torch.zeros(1, n, cfg.d_model))
            nn.init.normal_(self.pos_emb, std=0.02)
        else:
            self.register_buffer('pos_emb', sinusoidal_table(n, cfg.d_model)[None], persistent=False)
        self.pos_drop = nn.Dropout(cfg.dropout)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.d_ff, cfg.dropout,
                                           activation='gelu', batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.final_norm = nn.LayerNorm(cfg.d_model)
        mask = torch.triu(torch.full((n, n), float('-inf')), diagonal=1) if cfg.causal else None
        self.register_buffer('attn_mask', mask, persistent=False)

        dims = (n * cfg.d_model, *cfg.mlp_hidden)
        layers: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(d_in, d_out), nn.ReLU(inplace=True)]
        layers.append(nn.Linear(dims[-1], cfg.state_dim))
        self.head = nn.Sequential(*layers)
        self.frozen: str = 'none'
        """Which part is frozen (set by ``encoder_pretraining.freeze``); kept in eval mode by train()."""

    # ------------------------------------------------------------------ parts
    def parts(self, name: str) -> list[nn.Module]:
        """Modules that make up a named part: 'backbone', 'backbone+transformer', 'all' or 'none'."""
        backbone = [self.backbone, self.to_token]
        transformer = [self.transformer, self.final_norm]
        if name == 'none':
            return []
        if name == 'backbone':
            return backbone
        if name == 'backbone+transformer':
            return backbone + transformer
        if name == 'all':
            return [self]
        raise ValueError(f"unknown encoder part {name!r}: expected one of {('none',) + ENCODER_PARTS}")

    def train(self, mode: bool = True) -> 'StateEncoder':
        """Set train/eval mode, keeping frozen parts in eval mode (BatchNorm statistics, dropout)."""
        super().train(mode)
        for module in self.parts(self.frozen):
            nn.Module.train(module, False)
        return self

    # ------------------------------------------------------------------- API
    def normalise(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) uint8 [0, 255] or float [0, 1] -> normalised float32."""
        if frames.dtype == torch.uint8:
            x = frames.to(self.pixel_mean.dtype).div_(255.0)
        else:
            x = frames.to(self.pixel_mean.dtype)
        return (x - self.pixel_mean) / self.pixel_std

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Per-frame backbone: frames (B, T, 3, H, W) -> tokens (B, T, d_model) (no positional encoding)."""
        if frames.ndim != 5 or frames.shape[2] != 3:
            raise ValueError(f'frames must be (B, T, 3, H, W), got {tuple(frames.shape)}')
        if tuple(frames.shape[-2:]) != self.cfg.image_size:
            raise ValueError(f'frames are {tuple(frames.shape[-2:])}, the encoder expects '
                             f'image_size {self.cfg.image_size}')
        b, t = frames.shape[:2]
        x = self.normalise(frames.reshape(b * t, *frames.shape[2:]))  # (B*T, 3, H, W)
        feats = self.backbone(x)  # (B*T, C)
        return self.to_token(feats).view(b, t, -1)  # (B, T, d_model)

    def forward_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """Transformer + MLP: tokens (B, P+1, d_model) oldest first -> s (B, state_dim)."""
        n = self.cfg.n_frames
        if tokens.ndim != 3 or tokens.shape[1] != n:
            raise ValueError(f'tokens must be (B, {n}, d_model), got {tuple(tokens.shape)}')
        x = self.pos_drop(tokens + self.pos_emb)  # (B, P+1, d)
        x = self.transformer(x, mask=self.attn_mask, is_causal=self.attn_mask is not None)
        x = self.final_norm(x)  # (B, P+1, d)
        return self.head(x.flatten(1))  # (B, state_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames (B, P+1, 3, H, W), oldest first -> s (B, state_dim)."""
        return self.forward_tokens(self.encode_frames(frames))


def frame_to_chw(frame: Any) -> torch.Tensor:
    """One frame or a batch of frames -> torch (N, 3, H, W), dtype kept (uint8 stays uint8).

    Accepts (H, W, 3) / (N, H, W, 3) camera layout (numpy or torch) and (3, H, W) / (N, 3, H, W)
    channel-first layout. Camera images are at least 16 pixels each side, so the layout is never
    ambiguous.
    """
    x = torch.from_numpy(np.ascontiguousarray(frame)) if isinstance(frame, np.ndarray) else frame
    if not isinstance(x, torch.Tensor):
        raise TypeError(f'frame must be a numpy array or torch tensor, got {type(frame).__name__}')
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4:
        raise ValueError(f'frame must be (H, W, 3), (3, H, W) or batched, got {tuple(x.shape)}')
    if x.shape[1] != 3 and x.shape[-1] == 3:
        x = x.permute(0, 3, 1, 2)
    if x.shape[1] != 3:
        raise ValueError(f'frame must have 3 channels, got shape {tuple(x.shape)}')
    return x.contiguous()


class FrameContext:
    """Rolling cache of frame tokens for a stream of frames (one backbone pass per new frame).

    ``push(frame)`` encodes the new frame once and drops the oldest token; ``state()`` runs only
    the transformer and MLP on the cached P+1 tokens. The first push of an episode fills every slot
    with the first frame's token, which equals encoding the first frame repeated P+1 times.
    Handles ``N`` parallel streams at once (``push`` of (N, ...) frames); ``state()`` is (N, 32).
    Everything runs under ``torch.inference_mode``; put the encoder in eval mode for a
    deterministic state.
    """

    def __init__(self, encoder: StateEncoder) -> None:
        self.encoder = encoder
        self.tokens: deque[torch.Tensor] = deque(maxlen=encoder.cfg.n_frames)

    def reset(self) -> None:
        """Forget the context (start of a new episode)."""
        self.tokens.clear()

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def ready(self) -> bool:
        """True once at least one frame has been pushed."""
        return bool(self.tokens)

    def push(self, frame: Any) -> None:
        """Add the newest frame: (H, W, 3) / (3, H, W), or (N, ...) for N streams; uint8 or float."""
        param = next(self.encoder.parameters())
        x = frame_to_chw(frame).to(param.device)  # (N, 3, H, W)
        with torch.inference_mode():
            token = self.encoder.encode_frames(x[:, None])[:, 0]  # (N, d_model)
        if self.tokens and self.tokens[-1].shape[0] != token.shape[0]:
            raise ValueError(f'pushed {token.shape[0]} streams into a context of '
                             f'{self.tokens[-1].shape[0]}: reset() first')
        if not self.tokens:
            self.tokens.extend([token] * self.tokens.maxlen)  # pad with the first frame
        else:
            self.tokens.append(token)

    def context_tokens(self) -> torch.Tensor:
        """The cached tokens (N, P+1, d_model), oldest first."""
        if not self.tokens:
            raise RuntimeError('FrameContext is empty: push a frame first')
        return torch.stack(tuple(self.tokens), dim=1)

    def state(self) -> torch.Tensor:
        """s_t (N, state_dim) from the cached context."""
        with torch.inference_mode():
            return self.encoder.forward_tokens(self.context_tokens())
