"""PPO over the denoising MDP (Imagine-2-Drive section III-C, DPPO's recipe; tensors only).

Every environment step ``t`` runs a K-step denoising chain; each of the last ``K'`` denoising
steps is an action of the denoising MDP with the Gaussian policy of
:meth:`~i2d_policy.ddim.DDIMSampler.step_distribution`. The environment reward arrives only after
the last step, so every denoising step of env step ``t`` shares the env-step advantage ``A_t``,
discounted by ``gamma_denoise ** (K' - 1 - j)`` for fine-tuned step ``j`` (DPPO).

Advantages (:func:`compute_advantages`):

- ``'td0'`` (the paper, eq. for A): ``A_t = R_t - V(s_t)`` with ``R_t`` the discounted return-to-go
  of the rollout, bootstrapped with ``V'(s_{t+1})`` where the rollout is cut without termination;
- ``'gae'`` (option): generalised advantage estimation with ``lambda``.

The value is trained with the TD(0) loss of the paper, ``1/2 (r + gamma V'(s') - V(s))^2``, where
``V'`` is the value at collection time (``value_target='rollout'``: the batch's ``next_values``,
i.e. a target network refreshed once per iteration) or the current value head, detached
(``'current'``). ``value_target='return'`` regresses V(s_t) on the advantage estimator's return
instead (the discounted return-to-go for 'td0', the lambda-return for 'gae'), the usual PPO critic:
TD(0) moves the target one step per iteration, which is slow when the episode's return is decided
many steps later.

Who does what: the caller collects a :class:`RolloutBatch` (states, chains and log-probs from
``sampler.sample(..., return_chain=True)``, rewards, dones, next-state values) in the simulator or
in the world model; :func:`ppo_update` runs the epochs of minibatch updates over
(env step, denoising step) pairs and returns its logs.

Data-parallel training: every rank collects its own batch and calls :func:`ppo_update` with an
``all_reduce`` that averages a tensor over the ranks in place (e.g. ``dist.all_reduce`` then a
division by the world size). It is applied to each optimizer's flattened gradients before
clipping and stepping, and to the epoch's mean KL for ``target_kl``, so every rank takes the same
steps and the parameters stay identical; every rank must run the same number of minibatches (the
same batch size).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Callable

import torch
from torch import nn

from .ddim import DDIMSampler


@dataclass
class PPOConfig:
    """Settings of the DPA's PPO update."""

    lr_policy: float = 1e-4
    """Adam learning rate of the U-Net (and of the encoder when ``train_encoder``)."""
    lr_value: float = 1e-3
    """Adam learning rate of the value head."""
    lr_schedule: str = 'constant'
    """'constant', or 'linear': both learning rates fall linearly with the online env steps
    collected so far, from their value to ``lr_final_frac`` of it at ``lr_anneal_env_steps``,
    and stay there (:func:`lr_factor`; set by the trainer before each update)."""
    lr_anneal_env_steps: int = 100_000
    """Online env steps (over all ranks) at which the linear schedule reaches its final value."""
    lr_final_frac: float = 0.1
    """Final learning rate of the linear schedule, as a fraction of the initial one."""
    n_epochs: int = 5
    """Passes over the batch per update."""
    minibatch_size: int = 256
    """(env step, denoising step) pairs per gradient step."""
    minibatch_by: str = 'pair'
    """'pair': minibatches of (env step, denoising step) pairs drawn independently (DPPO); 'env_step':
    whole env steps with all their K' denoising steps (minibatch_size // K' env steps per gradient
    step), so a trained encoder runs once per env step, not once per pair."""
    clip_ratio: float = 0.01
    """PPO clip epsilon (with the exponential schedule: its value at the last denoising step)."""
    clip_schedule: str = 'constant'
    """'constant', or 'exponential' (DPPO): from clip_ratio_base at the noisiest fine-tuned step to clip_ratio at the last."""
    clip_ratio_base: float = 1e-3
    """Clip epsilon at the noisiest fine-tuned step for the exponential schedule."""
    clip_rate: float = 3.0
    """Growth rate of the exponential clip schedule."""
    gamma: float = 0.99
    """Discount of environment steps."""
    gamma_denoise: float = 0.99
    """Discount across the denoising steps of one env step: step j gets gamma_denoise ** (K' - 1 - j)."""
    advantage: str = 'td0'
    """'td0' (the paper: return-to-go minus V(s)) or 'gae'."""
    gae_lambda: float = 0.95
    """Lambda of GAE."""
    ft_steps: int = 0
    """Number K' of last denoising steps fine-tuned (0 = all K); must match the batch's chains."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip per optimizer; <= 0 disables."""
    value_coef: float = 0.5
    """Weight of the value loss in the summed loss (matters when parameters are shared)."""
    normalize_advantages: bool = True
    """Standardise the env-step advantages of the batch."""
    value_target: str = 'rollout'
    """Value target: TD(0) with V' = 'rollout' (the batch's next_values) or 'current' (value head now, detached; needs next_states), or 'return' (the advantage estimator's return)."""
    target_kl: float = 0.0
    """Stop the epochs early when an epoch's mean approx KL exceeds this; <= 0 disables."""
    train_encoder: bool = False
    """Recompute s_t from the batch's frames with gradients (the encoder must be deterministic: eval mode)."""
    aux_label_coef: float = 0.0
    """Weight of an auxiliary loss on s_t: the MSE of a linear head (``actor.label_head``) regressing
    the simulator's driving-state labels of each rollout state (``batch.labels``; privileged ground
    truth that shapes the encoder's features, never an input of the policy). Needs train_encoder;
    0 disables."""

    def __post_init__(self) -> None:
        if self.lr_schedule not in ('constant', 'linear'):
            raise ValueError(f"lr_schedule must be 'constant' or 'linear', got {self.lr_schedule!r}")
        if self.lr_anneal_env_steps < 1 or not 0.0 <= self.lr_final_frac <= 1.0:
            raise ValueError(f'lr_anneal_env_steps must be >= 1 and lr_final_frac in [0, 1], got '
                             f'{self.lr_anneal_env_steps} and {self.lr_final_frac}')
        if self.clip_schedule not in ('constant', 'exponential'):
            raise ValueError(f"clip_schedule must be 'constant' or 'exponential', got {self.clip_schedule!r}")
        if self.advantage not in ('td0', 'gae'):
            raise ValueError(f"advantage must be 'td0' or 'gae', got {self.advantage!r}")
        if self.value_target not in ('rollout', 'current', 'return'):
            raise ValueError(f"value_target must be 'rollout', 'current' or 'return', got {self.value_target!r}")
        if self.minibatch_by not in ('pair', 'env_step'):
            raise ValueError(f"minibatch_by must be 'pair' or 'env_step', got {self.minibatch_by!r}")
        if self.minibatch_size < 1 or self.n_epochs < 1:
            raise ValueError('minibatch_size and n_epochs must be >= 1')
        if self.aux_label_coef < 0:
            raise ValueError(f'aux_label_coef must be >= 0, got {self.aux_label_coef}')


@dataclass
class RolloutBatch:
    """One rollout, per environment step ``t`` (T steps) of ``E`` parallel environments.

    Leading dims are (T, E); a single environment may pass (T, ...) and gets E = 1.
    """

    states: torch.Tensor
    """(T, E, state_dim) the states s_t the chains were conditioned on."""
    chains: torch.Tensor
    """(T, E, K'+1, H, n_bins) the last K'+1 chain entries (from x before the first fine-tuned step to the plan)."""
    log_probs: torch.Tensor
    """(T, E, K') log-probs of the fine-tuned steps at collection time."""
    rewards: torch.Tensor
    """(T, E) reward of the env step (the sum of its ticks' rewards)."""
    dones: torch.Tensor
    """(T, E) the episode terminated after this step (no bootstrap)."""
    next_values: torch.Tensor
    """(T, E) V'(s_{t+1}) at collection time (ignored where done)."""
    truncateds: torch.Tensor | None = None
    """(T, E) the episode was cut after this step without terminating (time limit): bootstrap, then restart."""
    next_states: torch.Tensor | None = None
    """(T, E, state_dim) s_{t+1}; needed by value_target='current'."""
    frames: torch.Tensor | None = None
    """(T, E, P+1, 3, H, W) the frames of s_t; needed by train_encoder."""
    labels: torch.Tensor | None = None
    """(T, E, n_labels) driving-state labels of s_t's last frame; needed by aux_label_coef > 0."""
    eta: float | None = None
    """DDIM eta the chains were sampled with (None: the sampler's cfg.eta)."""

    def __post_init__(self) -> None:
        if self.rewards.ndim == 1:  # one environment: add E = 1
            for f in fields(self):
                v = getattr(self, f.name)
                if isinstance(v, torch.Tensor):
                    setattr(self, f.name, v.unsqueeze(1))
        t, e = self.rewards.shape
        for name in ('states', 'chains', 'log_probs', 'dones', 'next_values', 'truncateds',
                     'next_states', 'frames', 'labels'):
            v = getattr(self, name)
            if v is not None and tuple(v.shape[:2]) != (t, e):
                raise ValueError(f'{name} has leading shape {tuple(v.shape[:2])}, rewards {(t, e)}')
        if self.chains.shape[2] != self.log_probs.shape[2] + 1:
            raise ValueError(f'chains hold {self.chains.shape[2]} entries for {self.log_probs.shape[2]} '
                             'log-probs: need K\'+1 entries for K\' steps')

    @classmethod
    def from_predictions(cls, predictions: list[dict[str, torch.Tensor]], rewards: torch.Tensor,
                         dones: torch.Tensor, next_values: torch.Tensor, n_ft_steps: int | None = None,
                         eta: float | None = None, **extra: torch.Tensor) -> 'RolloutBatch':
        """Stack T outputs of ``actor.predict_action(state=..., eta=..., return_chain=True)``
        (each for the E environments) into a batch, keeping the last ``n_ft_steps`` (default all)
        denoising steps. ``rewards`` / ``dones`` / ``next_values`` are (T, E); ``extra`` passes
        truncateds / next_states / frames / labels."""
        if not predictions or 'chain' not in predictions[0]:
            raise ValueError('need predict_action outputs made with return_chain=True')
        k = predictions[0]['log_probs'].shape[1]
        n = k if n_ft_steps is None else int(n_ft_steps)
        if not 1 <= n <= k:
            raise ValueError(f'n_ft_steps must be in [1, {k}], got {n}')
        return cls(states=torch.stack([p['state'] for p in predictions]),
                   chains=torch.stack([p['chain'][:, -(n + 1):] for p in predictions]),
                   log_probs=torch.stack([p['log_probs'][:, -n:] for p in predictions]),
                   rewards=rewards, dones=dones, next_values=next_values, eta=eta, **extra)

    @property
    def n_env_steps(self) -> int:
        return self.rewards.numel()

    @property
    def n_ft_steps(self) -> int:
        """K', the number of fine-tuned denoising steps."""
        return self.log_probs.shape[2]


def compute_advantages(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                       dones: torch.Tensor, truncateds: torch.Tensor | None = None,
                       gamma: float = 0.99, mode: str = 'td0',
                       gae_lambda: float = 0.95) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns of a rollout, all (T, E) (or (T,)).

    ``values`` = V(s_t) now; ``next_values`` = V'(s_{t+1}) (used where the return has to be
    bootstrapped: the last step of the rollout and truncated steps, and by GAE's TD residuals).
    ``mode='td0'``: A = R - V with R the discounted return-to-go; ``'gae'``: GAE(lambda), R = A + V.
    """
    squeeze = rewards.ndim == 1
    if squeeze:
        rewards, values, next_values, dones = (x[:, None] for x in (rewards, values, next_values, dones))
        truncateds = truncateds[:, None] if truncateds is not None else None
    rewards, values, next_values = rewards.float(), values.float(), next_values.float()
    notdone = 1.0 - dones.float()
    cut = torch.zeros_like(notdone) if truncateds is None else truncateds.float()
    cut = cut.clone()
    cut[-1] = 1.0  # the rollout ends: nothing to continue from
    n_steps = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    ret = torch.zeros_like(rewards)
    if mode == 'td0':
        running = torch.zeros_like(rewards[0])
        for t in reversed(range(n_steps)):
            follow = cut[t] * next_values[t] + (1.0 - cut[t]) * running
            running = rewards[t] + gamma * notdone[t] * follow
            ret[t] = running
        adv = ret - values
    elif mode == 'gae':
        running = torch.zeros_like(rewards[0])
        for t in reversed(range(n_steps)):
            delta = rewards[t] + gamma * notdone[t] * next_values[t] - values[t]
            running = delta + gamma * gae_lambda * notdone[t] * (1.0 - cut[t]) * running
            adv[t] = running
        ret = adv + values
    else:
        raise ValueError(f"mode must be 'td0' or 'gae', got {mode!r}")
    if squeeze:
        return adv[:, 0], ret[:, 0]
    return adv, ret


def clip_ratios(cfg: PPOConfig, n_ft_steps: int) -> torch.Tensor:
    """(K',) clip epsilon of each fine-tuned step j (0 = noisiest)."""
    if cfg.clip_schedule == 'constant' or n_ft_steps == 1:
        return torch.full((n_ft_steps,), cfg.clip_ratio)
    x = torch.arange(n_ft_steps, dtype=torch.float64) / (n_ft_steps - 1)
    grow = (torch.exp(cfg.clip_rate * x) - 1) / (math.exp(cfg.clip_rate) - 1)
    return (cfg.clip_ratio_base + (cfg.clip_ratio - cfg.clip_ratio_base) * grow).float()


def lr_factor(cfg: PPOConfig, env_steps: int) -> float:
    """The learning rates' multiplier after ``env_steps`` online env steps (``cfg.lr_schedule``)."""
    if cfg.lr_schedule == 'constant':
        return 1.0
    done = min(1.0, max(0, env_steps) / cfg.lr_anneal_env_steps)
    return 1.0 - (1.0 - cfg.lr_final_frac) * done


def set_learning_rates(optimizers: dict[str, torch.optim.Optimizer], cfg: PPOConfig, env_steps: int) -> float:
    """Set the optimizers of :func:`make_optimizers` to the schedule's rates at ``env_steps``;
    returns the factor. A pure function of the step count, so a resumed run gets the same rates."""
    f = lr_factor(cfg, env_steps)
    for name, base in (('policy', cfg.lr_policy), ('value', cfg.lr_value)):
        for group in optimizers[name].param_groups:
            group['lr'] = base * f
    return f


def make_optimizers(actor: nn.Module, cfg: PPOConfig,
                    label_head: nn.Module | None = None) -> dict[str, torch.optim.Optimizer]:
    """Adam for the policy (U-Net, plus the encoder's trainable part if train_encoder, plus the
    auxiliary ``label_head`` (default ``actor.label_head``) if aux_label_coef > 0) and the value head."""
    policy = list(actor.unet.parameters())
    if cfg.train_encoder:
        policy += [p for p in actor.encoder.parameters() if p.requires_grad]
    if cfg.aux_label_coef > 0:
        policy += list((label_head if label_head is not None else _label_head(actor)).parameters())
    return {'policy': torch.optim.Adam(policy, lr=cfg.lr_policy),
            'value': torch.optim.Adam(actor.value.parameters(), lr=cfg.lr_value)}


def _label_head(actor: nn.Module) -> nn.Module:
    head = getattr(actor, 'label_head', None)
    if head is None:
        raise ValueError('aux_label_coef > 0 needs actor.label_head (a module with loss(state, labels))')
    return head


def _plain(t: torch.Tensor | None, device: torch.device, dtype: torch.dtype | None = None) -> torch.Tensor | None:
    """On ``device`` and usable by autograd (tensors made under inference_mode are cloned)."""
    if t is None:
        return None
    t = t.to(device=device, dtype=dtype) if dtype is not None else t.to(device)
    return t.clone() if t.is_inference() else t


def _explained_variance(pred: torch.Tensor, target: torch.Tensor) -> float:
    var = target.var()
    return float('nan') if var <= 0 else float(1 - (target - pred).var() / var)


def ppo_update(actor: nn.Module, sampler: DDIMSampler, batch: RolloutBatch, cfg: PPOConfig,
               optimizers: dict[str, torch.optim.Optimizer] | torch.optim.Optimizer,
               generator: torch.Generator | None = None,
               all_reduce: Callable[[torch.Tensor], object] | None = None) -> dict[str, float]:
    """Run the PPO epochs on one rollout; returns the logs (means over minibatches unless named first_*).

    ``actor`` needs ``unet`` (eps network), ``value`` (V: (N, state_dim) -> (N,)) and, for
    train_encoder, ``encoder``. ``optimizers``: from :func:`make_optimizers` (or one optimizer
    over everything). Minibatches are drawn from all (env step, fine-tuned denoising step) pairs.
    ``all_reduce``: averages a tensor in place over data-parallel ranks (module docstring); None
    for a single process.
    """
    opts = list(optimizers.values()) if isinstance(optimizers, dict) else [optimizers]
    device = next(actor.parameters()).device
    k_total, k_ft = sampler.n_steps, batch.n_ft_steps
    if cfg.ft_steps and cfg.ft_steps != k_ft:
        raise ValueError(f'cfg.ft_steps={cfg.ft_steps} but the batch holds {k_ft} denoising steps')
    if k_ft > k_total:
        raise ValueError(f'the batch holds {k_ft} denoising steps, the sampler runs only {k_total}')
    if cfg.value_target == 'current' and batch.next_states is None:
        raise ValueError("value_target='current' needs batch.next_states")
    if cfg.train_encoder and batch.frames is None:
        raise ValueError('train_encoder needs batch.frames')
    aux = cfg.aux_label_coef > 0
    if aux and not cfg.train_encoder:
        raise ValueError('aux_label_coef > 0 shapes the encoder: it needs train_encoder')
    if aux and batch.labels is None:
        raise ValueError('aux_label_coef > 0 needs batch.labels')
    label_head = _label_head(actor) if aux else None
    first_step = k_total - k_ft
    eta = batch.eta

    t_len, n_env = batch.rewards.shape
    n = t_len * n_env
    f32 = torch.float32
    states = _plain(batch.states.reshape(n, -1), device, f32)  # (N, state_dim)
    chains = _plain(batch.chains.reshape(n, k_ft + 1, *batch.chains.shape[3:]), device, f32)  # (N, K'+1, H, nb)
    old_lp = _plain(batch.log_probs.reshape(n, k_ft), device, f32)  # (N, K')
    rewards = _plain(batch.rewards, device, f32)  # (T, E)
    dones = _plain(batch.dones, device, f32)
    notdone = 1.0 - dones
    next_values = _plain(batch.next_values, device, f32)
    truncateds = _plain(batch.truncateds, device, f32)
    frames = _plain(batch.frames.reshape(n, *batch.frames.shape[2:]), device) if cfg.train_encoder else None
    next_states = None if batch.next_states is None else _plain(batch.next_states.reshape(n, -1), device, f32)
    labels = _plain(batch.labels.reshape(n, -1), device, f32) if aux else None

    with torch.no_grad():
        values = actor.value(states).view(t_len, n_env)
        adv, ret = compute_advantages(rewards, values, next_values, dones, truncateds,
                                      cfg.gamma, cfg.advantage, cfg.gae_lambda)
        adv = adv.reshape(n)
        if cfg.normalize_advantages and n > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        td_target_rollout = (rewards + cfg.gamma * notdone * next_values).reshape(n)
        discount = cfg.gamma_denoise ** torch.arange(k_ft - 1, -1, -1, device=device, dtype=torch.float32)
        clips = clip_ratios(cfg, k_ft).to(device)
    notdone_flat = notdone.reshape(n)
    rewards_flat = rewards.reshape(n)
    ret_flat = ret.reshape(n)

    n_pairs = n * k_ft
    by_env = cfg.minibatch_by == 'env_step'
    n_items = n if by_env else n_pairs
    mb = min(max(1, cfg.minibatch_size // k_ft) if by_env else cfg.minibatch_size, n_items)
    steps_j = torch.arange(k_ft, device=device)
    sums: dict[str, float] = {}
    counts = 0
    first: dict[str, float] = {}
    epochs_run = 0
    for epoch in range(cfg.n_epochs):
        perm = torch.randperm(n_items, generator=generator).to(device)
        epoch_kl, epoch_count = 0.0, 0
        for start in range(0, n_items, mb):
            idx = perm[start:start + mb]
            if by_env:   # every denoising step of each env step; s_t computed once per env step
                v_i = idx
                env_i, j = idx.repeat_interleave(k_ft), steps_j.repeat(len(idx))
                cond_v = actor.encoder(frames[v_i]) if cfg.train_encoder else states[v_i]
                cond = cond_v.repeat_interleave(k_ft, 0)
            else:
                env_i, j = idx // k_ft, idx % k_ft
                v_i = env_i
                cond = actor.encoder(frames[env_i]) if cfg.train_encoder else states[env_i]
                cond_v = cond
            x_k, x_next = chains[env_i, j], chains[env_i, j + 1]  # (M, H, nb)
            new_lp = sampler.log_prob(actor.unet, x_k, x_next, first_step + j, cond, eta)  # (M,)
            logratio = new_lp - old_lp[env_i, j]
            ratio = logratio.exp()
            a = adv[env_i] * discount[j]
            eps = clips[j]
            pg_loss = torch.max(-a * ratio, -a * torch.clamp(ratio, 1 - eps, 1 + eps)).mean()

            v = actor.value(cond_v)
            if cfg.value_target == 'current':
                with torch.no_grad():
                    target = rewards_flat[v_i] + cfg.gamma * notdone_flat[v_i] * actor.value(next_states[v_i])
            elif cfg.value_target == 'return':
                target = ret_flat[v_i]
            else:
                target = td_target_rollout[v_i]
            v_loss = 0.5 * (target - v).pow(2).mean()

            loss = pg_loss + cfg.value_coef * v_loss
            if aux:
                aux_loss = label_head.loss(cond_v, labels[v_i])
                loss = loss + cfg.aux_label_coef * aux_loss
            for opt in opts:
                opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norms = []
            for opt in opts:
                params = [p for g in opt.param_groups for p in g['params'] if p.grad is not None]
                if all_reduce is not None and params:
                    flat = torch.cat([p.grad.reshape(-1) for p in params])
                    all_reduce(flat)
                    offset = 0
                    for p in params:
                        p.grad.copy_(flat[offset:offset + p.numel()].view_as(p.grad))
                        offset += p.numel()
                if cfg.max_grad_norm > 0 and params:
                    grad_norms.append(float(nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)))
                opt.step()

            with torch.no_grad():
                approx_kl = float(((ratio - 1) - logratio).mean())
                clipfrac = float(((ratio - 1).abs() > eps).float().mean())
                stats = {'pg_loss': float(pg_loss), 'value_loss': float(v_loss), 'approx_kl': approx_kl,
                         'clipfrac': clipfrac, 'ratio_mean': float(ratio.mean()),
                         'ratio_max_dev': float((ratio - 1).abs().max()),
                         'new_logprob_mean': float(new_lp.mean()),
                         'grad_norm': max(grad_norms) if grad_norms else float('nan')}
                if aux:
                    stats['aux_label_mse'] = float(aux_loss)
            if not first:
                first = {f'first_{k}': v for k, v in stats.items()
                         if k in ('ratio_mean', 'ratio_max_dev', 'clipfrac', 'approx_kl')}
            for key, value in stats.items():
                sums[key] = sums.get(key, 0.0) + value
            counts += 1
            epoch_kl += approx_kl
            epoch_count += 1
        epochs_run = epoch + 1
        mean_kl = torch.tensor([epoch_kl / max(1, epoch_count)], dtype=torch.float64, device=device)
        if all_reduce is not None and cfg.target_kl > 0:
            all_reduce(mean_kl)  # every rank must stop after the same epoch
        if cfg.target_kl > 0 and float(mean_kl) > cfg.target_kl:
            break

    logs = {key: value / max(1, counts) for key, value in sums.items()}
    logs.update(first)
    with torch.no_grad():
        if cfg.train_encoder:   # the states the value head now sees come from the updated encoder
            values_after = torch.cat([actor.value(actor.encoder(chunk)) for chunk in frames.split(256)]).reshape(n)
        else:
            values_after = actor.value(states).reshape(n)
    logs.update({
        'n_minibatches': float(counts), 'epochs': float(epochs_run),
        'advantage_mean_raw': float((ret - values).mean()), 'return_mean': float(ret.mean()),
        'reward_mean': float(rewards.mean()), 'value_mean': float(values.mean()),
        'explained_variance': _explained_variance(
            values_after, ret_flat if cfg.value_target == 'return' else td_target_rollout),
        'clip_ratio_first': float(clips[0]), 'clip_ratio_last': float(clips[-1]),
    })
    return logs


__all__ = ['PPOConfig', 'RolloutBatch', 'compute_advantages', 'clip_ratios', 'make_optimizers',
           'ppo_update']
