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

Optional supervised term (``train_dpa``'s ``encoder.state_labels`` weight): a linear head on
``s_t`` regresses the simulator's ground truth of the context's last frame
(``policy_env.driving_state_labels``: lane offset, heading error, room ahead in the ego's and the
adjacent lanes, which adjacent lanes exist), added to the InfoNCE loss. Why: InfoNCE alone left
the room to the car ahead weakly readable from s_t (linear R^2 0.24-0.45, docs/dpa_training.md),
and that is what a lane change has to be timed on. The labels are PRIVILEGED: they shape the
representation during pretraining only; the policy still sees frames alone. :func:`linear_probe_r2`
measures what s_t carries.

Freezing: :func:`freeze` stops gradients into the backbone (``'backbone'``: EfficientNet and its
token projection), the backbone and the transformer (``'backbone+transformer'``), or the whole
encoder (``'all'``), and keeps the frozen part in eval mode even when the encoder is switched to
train mode (BatchNorm statistics and dropout stay fixed); :func:`unfreeze` undoes it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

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

    def loss(self, encoder: StateEncoder, frames: torch.Tensor,
             return_state: bool = False) -> tuple[torch.Tensor, dict[str, float]]:
        """frames (B, P+2, 3, H, W): P+1 context frames then the next one -> (loss, logs)
        (and s_t (B, state_dim) third with ``return_state``)."""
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
        return (loss, logs, s) if return_state else (loss, logs)


class StateLabelHead(nn.Module):
    """Linear s_t -> driving-state labels, trained by MSE beside InfoNCE (module docstring)."""

    def __init__(self, state_dim: int, n_labels: int) -> None:
        super().__init__()
        self.linear = nn.Linear(state_dim, n_labels)

    def loss(self, state: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        if labels.shape != (state.shape[0], self.linear.out_features):
            raise ValueError(f'labels must be ({state.shape[0]}, {self.linear.out_features}), '
                             f'got {tuple(labels.shape)}')
        return F.mse_loss(self.linear(state), labels.to(state.dtype))

    @torch.no_grad()
    def fit_(self, states: torch.Tensor, labels: torch.Tensor, ridge: float = 1e-3,
             reduce: Callable[[torch.Tensor], torch.Tensor] | None = None) -> float:
        """Set the head to the ridge least-squares fit of ``labels`` on ``states`` (and a bias);
        returns the MSE after the fit. ``reduce`` sums the normal equations over data-parallel ranks
        (every rank then sets the same weights). For a trained encoder whose head was not kept: a
        random head's large MSE would otherwise drive the encoder's first updates."""
        if states.ndim != 2 or labels.shape != (states.shape[0], self.linear.out_features):
            raise ValueError(f'states (N, {self.linear.in_features}) and labels (N, {self.linear.out_features}) '
                             f'expected, got {tuple(states.shape)} and {tuple(labels.shape)}')
        x = torch.cat([states.double(), torch.ones(len(states), 1, dtype=torch.float64, device=states.device)], 1)
        y = labels.double()
        xtx, xty = x.T @ x, x.T @ y
        if reduce is not None:
            xtx, xty = reduce(xtx), reduce(xty)
        w = torch.linalg.solve(xtx + ridge * torch.eye(len(xtx), dtype=torch.float64, device=x.device), xty)
        self.linear.weight.copy_(w[:-1].T.to(self.linear.weight.dtype))
        self.linear.bias.copy_(w[-1].to(self.linear.bias.dtype))
        return float(self.loss(states.to(self.linear.weight.dtype), labels))


def linear_probe_r2(states: torch.Tensor, labels: torch.Tensor, train_fraction: float = 0.75,
                    ridge: float = 1e-3) -> torch.Tensor:
    """Per label, R^2 on held-out rows of a ridge regression labels ~ [states, 1].

    The first ``train_fraction`` of the rows fit, the rest are scored (pass them shuffled);
    a constant label scores 0. Returns (n_labels,) float64."""
    x = torch.cat([states.double(), torch.ones(len(states), 1, dtype=torch.float64)], dim=1)
    y = labels.double()
    n = int(round(train_fraction * len(x)))
    if n < 2 or len(x) - n < 2:
        raise ValueError(f'need at least 4 rows for a probe, got {len(x)}')
    a = x[:n].t() @ x[:n] + ridge * torch.eye(x.shape[1], dtype=torch.float64)
    w = torch.linalg.solve(a, x[:n].t() @ y[:n])
    resid = ((x[n:] @ w - y[n:]) ** 2).sum(dim=0)
    total = ((y[n:] - y[n:].mean(dim=0)) ** 2).sum(dim=0)
    return torch.where(total > 1e-12, 1.0 - resid / total.clamp_min(1e-12), torch.zeros_like(total))


def pretrain_step(encoder: StateEncoder, batch: torch.Tensor | dict, optimizer: torch.optim.Optimizer,
                  head: TemporalContrastiveHead, label_head: StateLabelHead | None = None,
                  label_weight: float = 0.0) -> dict[str, float]:
    """One optimisation step of the temporal InfoNCE objective.

    ``batch``: frames (B, P+2, 3, H, W) uint8 or float (P+1 context frames, then the next frame),
    or a dict with key ``'frames'`` (and ``'labels'`` (B, n) for ``label_head``). ``optimizer`` must
    hold the encoder's trainable parameters *and* the heads'. With ``label_head`` and
    ``label_weight`` > 0 the loss adds ``label_weight`` x the label MSE (logged as label_mse).
    Returns the logs: loss, top1 (how often the true next frame wins), mean positive / negative
    cosine, state_std (per-dimension spread of s_t: near 0 means collapse), grad_norm.
    """
    frames = batch['frames'] if isinstance(batch, dict) else batch
    encoder.train()
    head.train()
    use_labels = label_head is not None and label_weight > 0
    if use_labels and (not isinstance(batch, dict) or 'labels' not in batch):
        raise ValueError("a label_head needs batch['labels'] (B, n_labels)")
    loss, logs, state = head.loss(encoder, frames, return_state=True)
    if use_labels:
        label_loss = label_head.loss(state, batch['labels'])
        loss = loss + label_weight * label_loss
        logs['label_mse'] = float(label_loss.detach())
        logs['loss'] = float(loss.detach())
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
