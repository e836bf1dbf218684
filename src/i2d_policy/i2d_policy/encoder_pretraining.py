"""Self-supervised pretraining of the state encoder on recorded frame sequences, and freezing.

The paper uses a pretrained (ViNT) encoder; no weights can be downloaded here, so the encoder is
pretrained on the project's own recordings, which have frames but no labels.

Objective: temporal InfoNCE (contrastive predictive coding, one step ahead). For a clip
``o_{t-P..t+1}`` the encoder gives the state ``s_t`` of the context ``o_{t-P..t}``; a small
predictor maps ``s_t`` to a guess ``q_t`` of the next frame's embedding ``z_{t+1} =
g(zeta(o_{t+1}))`` (the same backbone token, through a projection ``g``). With a batch of B
clips, ``q_i`` must pick its own ``z_{i+1}`` among the B next-frame embeddings (cross-entropy over
cosine similarities / temperature); the loss is symmetrised.

Why this one rather than regressing the next frame's tokens:

- a regression target produced by the same network collapses (constant tokens predict
  themselves perfectly) unless one adds stop-gradients, an EMA target network and variance
  regularisers; the negatives of InfoNCE rule the constant solution out by construction;
- it trains exactly what the policy consumes, ``s_t``: a 32-d code that must carry what
  distinguishes this context's future from other contexts' futures (road layout, lateral offset,
  vehicles ahead, motion, which needs the past frames), with no decoder to train and no pixels to
  reproduce (pixel detail is what a 32-d state should drop);
- it costs one backbone pass per frame plus a B x B similarity matrix.

Caveat: clips from the same moment of the same episode are near-duplicates and act as false
negatives; a batch should draw clips from different episodes or far-apart times (the data
loader's job), and the temperature should not be too small.

Freezing: :func:`freeze` stops gradients into the backbone (``'backbone'``: EfficientNet and its
token projection), the backbone and the transformer (``'backbone+transformer'``), or the whole
encoder (``'all'``), and keeps the frozen part in eval mode even when the encoder is switched to
train mode (BatchNorm statistics and dropout stay fixed); :func:`unfreeze` undoes it.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
import torch.nn.functional as F

from .state_encoder import ENCODER_PARTS, StateEncoder


@dataclass
class ContrastivePretrainConfig:
    """Settings of the temporal InfoNCE objective."""

    embed_dim: int = 32
    """Size of the space where predictions and next-frame embeddings are compared."""
    temperature: float = 0.1
    """Softmax temperature of the cosine-similarity logits."""
    predictor_hidden: int = 128
    """Hidden width of the predictor s_t -> q_t and of the projection token -> z."""
    symmetric: bool = True
    """Average the prediction->target and target->prediction cross-entropies."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip of each step; <= 0 disables."""


class TemporalContrastiveHead(nn.Module):
    """The two small heads of the objective: predictor (s_t -> q) and projection (token -> z)."""

    def __init__(self, state_dim: int, d_model: int, cfg: ContrastivePretrainConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ContrastivePretrainConfig()
        self.predictor = nn.Sequential(nn.Linear(state_dim, cfg.predictor_hidden), nn.GELU(),
                                       nn.Linear(cfg.predictor_hidden, cfg.embed_dim))
        self.projection = nn.Sequential(nn.Linear(d_model, cfg.predictor_hidden), nn.GELU(),
                                        nn.Linear(cfg.predictor_hidden, cfg.embed_dim))

    @classmethod
    def for_encoder(cls, encoder: StateEncoder, cfg: ContrastivePretrainConfig | None = None) -> 'TemporalContrastiveHead':
        """A head sized for ``encoder``."""
        return cls(encoder.cfg.state_dim, encoder.cfg.d_model, cfg)

    def loss(self, encoder: StateEncoder, frames: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        """frames (B, P+2, 3, H, W): P+1 context frames then the next one -> (loss, logs)."""
        n_ctx = encoder.cfg.n_frames
        if frames.ndim != 5 or frames.shape[1] != n_ctx + 1:
            raise ValueError(f'frames must be (B, {n_ctx + 1}, 3, H, W) (context + next frame), '
                             f'got {tuple(frames.shape)}')
        b = frames.shape[0]
        if b < 2:
            raise ValueError('InfoNCE needs at least 2 clips per batch (the others are the negatives)')
        tokens = encoder.encode_frames(frames)  # (B, P+2, d): one backbone pass per frame
        s = encoder.forward_tokens(tokens[:, :n_ctx])  # (B, state_dim)
        q = F.normalize(self.predictor(s), dim=-1)  # (B, E)
        z = F.normalize(self.projection(tokens[:, n_ctx]), dim=-1)  # (B, E)
        logits = q @ z.t() / self.cfg.temperature  # (B, B): row i, its positive on the diagonal
        target = torch.arange(b, device=logits.device)
        loss = F.cross_entropy(logits, target)
        if self.cfg.symmetric:
            loss = 0.5 * (loss + F.cross_entropy(logits.t(), target))
        with torch.no_grad():
            acc = (logits.argmax(dim=1) == target).float().mean()
            pos = logits.diagonal().mean() * self.cfg.temperature
            neg = (logits.sum() - logits.diagonal().sum()) / max(1, b * b - b) * self.cfg.temperature
        logs = {'loss': float(loss.detach()), 'top1': float(acc), 'pos_cos': float(pos),
                'neg_cos': float(neg), 'state_std': float(s.detach().std(dim=0).mean())}
        return loss, logs


def pretrain_step(encoder: StateEncoder, batch: torch.Tensor | dict, optimizer: torch.optim.Optimizer,
                  head: TemporalContrastiveHead) -> dict[str, float]:
    """One optimisation step of the temporal InfoNCE objective.

    ``batch``: frames (B, P+2, 3, H, W) uint8 or float (P+1 context frames, then the next frame),
    or a dict with key ``'frames'``. ``optimizer`` must hold the encoder's trainable parameters
    *and* the head's. Returns the logs: loss, top1 (how often the true next frame wins), mean
    positive / negative cosine, state_std (per-dimension spread of s_t: near 0 means collapse),
    grad_norm.
    """
    frames = batch['frames'] if isinstance(batch, dict) else batch
    encoder.train()
    head.train()
    loss, logs = head.loss(encoder, frames)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for group in optimizer.param_groups for p in group['params'] if p.grad is not None]
    if head.cfg.max_grad_norm > 0 and params:
        logs['grad_norm'] = float(nn.utils.clip_grad_norm_(params, head.cfg.max_grad_norm))
    optimizer.step()
    return logs


def freeze(encoder: StateEncoder, part: str = 'backbone') -> StateEncoder:
    """Freeze ``part`` of the encoder: 'backbone', 'backbone+transformer' or 'all'.

    The frozen parameters stop requiring gradients and the frozen modules stay in eval mode
    (``encoder.train()`` respects it). Returns the encoder.
    """
    if part not in ENCODER_PARTS:
        raise ValueError(f'part must be one of {ENCODER_PARTS}, got {part!r}')
    unfreeze(encoder)
    for module in encoder.parts(part):
        module.requires_grad_(False)
    encoder.frozen = part
    encoder.train(encoder.training)
    return encoder


def unfreeze(encoder: StateEncoder) -> StateEncoder:
    """Make every parameter of the encoder trainable again and let train() reach every module."""
    encoder.requires_grad_(True)
    encoder.frozen = 'none'
    encoder.train(encoder.training)
    return encoder


def trainable_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The parameters that still require gradients (what an optimizer should get after freeze)."""
    return [p for p in module.parameters() if p.requires_grad]
