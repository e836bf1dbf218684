"""DDIM sampling of the DPA's plan, and the denoising MDP's Gaussian policy (apart from the network).

Indexing. The sampler runs ``K`` denoising steps. Step ``i = 0 .. K-1`` maps the chain entry
``x^(i)`` to ``x^(i+1)``: ``i = 0`` starts from pure noise (the paper's ``tau^K``), ``i = K-1``
produces the plan ``x^(K) = tau^0``. The paper's denoising index is ``k = K - i``. A chain is
``(B, K+1, H, n_bins)`` with ``chain[:, 0]`` the initial noise and ``chain[:, K]`` the plan.

The diffusion variable is the plan's one-hot mapped to [-1, 1] (``2 * onehot - 1``); the policy
reads it back by argmax per step, which the affine map does not change.

Each step is a Gaussian policy of the denoising MDP (section III-C; DPPO's construction, NOTES.md
section 6)::

    eps       = eps_theta(x, t_i, s)                          (t_i: the training timestep of step i)
    x0_hat    = clip((x - sqrt(1 - a_i) eps) / sqrt(a_i), +-x0_clip)
    eps       = (x - sqrt(a_i) x0_hat) / sqrt(1 - a_i)        (re-derived from the clipped x0_hat)
    sigma_i   = eta * sqrt((1 - a_prev) / (1 - a_i) * (1 - a_i / a_prev))
    mean      = sqrt(a_prev) x0_hat + sqrt(1 - a_prev - sigma_i^2) eps
    std       = max(sigma_i, min_std)                          (the floor applies to sampling AND likelihood)
    x_next    = mean + std * clip(z, +-noise_clip),  z ~ N(0, I)

with ``a_i`` the cumulative alpha of ``t_i`` and ``a_prev`` that of the next step (1 after the
last). ``eta = 0`` is plain deterministic DDIM (no noise at all: evaluation); ``eta > 0`` samples the
policy (``eta = 1`` while fine-tuning). The per-step log-probability is the Gaussian log-density
per action dimension, clamped to [logprob_min, logprob_max], then averaged over the H x n_bins
dimensions (a sum over ~100 dimensions makes PPO ratios overflow).

Latency: :meth:`DDIMSampler.sample` precomputes every per-step scalar as a Python float, draws all
the noise in one call, computes the FiLM conditioning of all K steps in one network call (when the
network offers ``film`` / ``forward_with_film``, as :class:`~i2d_policy.unet1d.UNet1D` does), and
runs under ``torch.inference_mode``. :func:`trace_eps_net` swaps the per-step network for a
``torch.jit.trace`` + ``freeze`` graph.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import nn

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass
class DiffusionConfig:
    """Noise schedule, DDIM sampler and denoising-policy settings."""

    n_steps: int = 50
    """K, the number of DDIM denoising steps (the paper: 50)."""
    n_train_timesteps: int = 1000
    """Length of the underlying diffusion schedule; the K steps are spread evenly over it."""
    beta_schedule: str = 'cosine'
    """'cosine' (Nichol & Dhariwal) or 'linear' (Ho et al.)."""
    eta: float = 1.0
    """DDIM eta of the policy while fine-tuning (1 = DDPM-like noise); evaluation passes eta = 0."""
    min_std: float = 0.1
    """Floor of the per-step std, for sampling (eta > 0) and for the likelihood (DPPO)."""
    noise_clip: float = 3.0
    """Sampling noise z is clipped to +-noise_clip."""
    x0_clip: float = 1.0
    """The predicted clean plan x0_hat is clipped to +-x0_clip (the one-hot lives in [-1, 1])."""
    final_clip: float = 1.0
    """The sampled plan (last chain entry) is clipped to +-final_clip; <= 0 disables."""
    eps_clip: float = 0.0
    """If > 0, the re-derived eps is clipped to +-eps_clip (DPPO's optional stabiliser)."""
    logprob_min: float = -5.0
    """Lower clamp of the per-dimension log-probability."""
    logprob_max: float = 2.0
    """Upper clamp of the per-dimension log-probability."""
    logprob_waypoints: int = 0
    """Average the log-probability over the first this many waypoints of the plan only (0 = all H):
    the ones the follower executes before the next plan replaces it, so the PPO ratio (and its clip)
    is that of the driven part of the plan and the never-executed waypoints add no noise to it."""

    def __post_init__(self) -> None:
        if not 1 <= self.n_steps <= self.n_train_timesteps:
            raise ValueError(f'need 1 <= n_steps <= n_train_timesteps, got {self.n_steps}, '
                             f'{self.n_train_timesteps}')
        if self.beta_schedule not in ('cosine', 'linear'):
            raise ValueError(f"beta_schedule must be 'cosine' or 'linear', got {self.beta_schedule!r}")
        if self.min_std <= 0:
            raise ValueError(f'min_std must be > 0 (it makes the likelihood finite), got {self.min_std}')
        if self.eta < 0:
            raise ValueError(f'eta must be >= 0, got {self.eta}')
        if self.logprob_waypoints < 0:
            raise ValueError(f'logprob_waypoints must be >= 0 (0 = all), got {self.logprob_waypoints}')


def alphas_cumprod(cfg: DiffusionConfig) -> torch.Tensor:
    """(n_train_timesteps,) float64 cumulative product of alphas of the schedule."""
    n = cfg.n_train_timesteps
    if cfg.beta_schedule == 'cosine':
        s = 0.008
        steps = torch.arange(n + 1, dtype=torch.float64) / n
        f = torch.cos((steps + s) / (1 + s) * math.pi / 2) ** 2
        betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    else:
        betas = torch.linspace(1e-4, 2e-2, n, dtype=torch.float64)
    return torch.cumprod(1.0 - betas, dim=0)


class EpsModel(Protocol):
    """What the sampler needs from a network: eps prediction; FiLM split optional (fast path)."""

    def __call__(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor: ...


@dataclass
class SampleOutput:
    """Result of :meth:`DDIMSampler.sample` (chain fields only with ``return_chain=True``)."""

    x0: torch.Tensor
    """(B, H, n_bins) the sampled plan in [-1, 1] (argmax per step gives the bins)."""
    chain: torch.Tensor | None = None
    """(B, K+1, H, n_bins) every chain entry, from the initial noise to the plan."""
    means: torch.Tensor | None = None
    """(B, K, H, n_bins) the Gaussian mean of each step."""
    stds: torch.Tensor | None = None
    """(K,) the likelihood std of each step (floored), the same for every sample and dimension."""
    log_probs: torch.Tensor | None = None
    """(B, K) the log-probability of each sampled step (mean over dims, clamped)."""

    def last(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The chain and log-probs of the last ``n`` steps: ((B, n+1, H, n_bins), (B, n))."""
        if self.chain is None or self.log_probs is None:
            raise ValueError('sample(..., return_chain=True) is needed for the chain')
        return self.chain[:, -(n + 1):], self.log_probs[:, -n:]


class _Coefs:
    """Per-step scalars for one eta, as (K,) float32 tensors and as Python floats."""

    def __init__(self, ab: torch.Tensor, ab_prev: torch.Tensor, eta: float, min_std: float,
                 device: torch.device) -> None:
        sigma = eta * ((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)).clamp(min=0).sqrt()
        values = {
            'sqrt_ab': ab.sqrt(),
            'sqrt_1m_ab': (1 - ab).sqrt(),
            'sqrt_ab_prev': ab_prev.sqrt(),
            'dir_coef': (1 - ab_prev - sigma ** 2).clamp(min=0).sqrt(),
            'sigma': sigma,
            'std': sigma.clamp(min=min_std),
        }
        self.tensors = {k: v.to(device=device, dtype=torch.float32) for k, v in values.items()}
        values['inv_sqrt_ab'] = 1.0 / values['sqrt_ab']
        values['inv_sqrt_1m_ab'] = 1.0 / values['sqrt_1m_ab']
        self.floats = {k: [float(x) for x in v] for k, v in values.items()}


class DDIMSampler:
    """DDIM sampler and per-step Gaussian policy of the denoising MDP (see the module docstring)."""

    def __init__(self, cfg: DiffusionConfig | None = None, device: torch.device | str = 'cpu') -> None:
        self.cfg = cfg = cfg or DiffusionConfig()
        self.device = torch.device(device)
        k, n = cfg.n_steps, cfg.n_train_timesteps
        ab_all = alphas_cumprod(cfg)
        ddim_t = torch.arange(k, dtype=torch.long) * (n // k)  # ascending training timesteps
        t = ddim_t.flip(0)  # (K,) step i = 0 is the noisiest
        ab = ab_all[t]
        ab_prev = torch.cat([ab_all[t[1:]], torch.ones(1, dtype=torch.float64)])
        self._ab, self._ab_prev = ab, ab_prev
        self.timesteps = t.to(self.device)
        """(K,) training timestep fed to the network at each step i."""
        self._coefs: dict[float, _Coefs] = {}

    @property
    def n_steps(self) -> int:
        """K."""
        return self.cfg.n_steps

    def to(self, device: torch.device | str) -> 'DDIMSampler':
        """Move the coefficient tensors to ``device``."""
        self.device = torch.device(device)
        self.timesteps = self.timesteps.to(self.device)
        self._coefs.clear()
        return self

    def coefs(self, eta: float | None = None) -> _Coefs:
        """The per-step coefficients for ``eta`` (default cfg.eta), cached."""
        eta = self.cfg.eta if eta is None else float(eta)
        if eta not in self._coefs:
            self._coefs[eta] = _Coefs(self._ab, self._ab_prev, eta, self.cfg.min_std, self.device)
        return self._coefs[eta]

    # ------------------------------------------------------------ one step
    def _mean(self, x: torch.Tensor, eps: torch.Tensor, sqrt_ab: Any, sqrt_1m_ab: Any,
              sqrt_ab_prev: Any, dir_coef: Any) -> torch.Tensor:
        """DDIM mean from x and eps; coefficients are floats or tensors broadcastable to x."""
        cfg = self.cfg
        x0 = (x - sqrt_1m_ab * eps) / sqrt_ab
        x0 = x0.clamp(-cfg.x0_clip, cfg.x0_clip)
        eps = (x - sqrt_ab * x0) / sqrt_1m_ab
        if cfg.eps_clip > 0:
            eps = eps.clamp(-cfg.eps_clip, cfg.eps_clip)
        return sqrt_ab_prev * x0 + dir_coef * eps

    def _mean_fast(self, x: torch.Tensor, eps: torch.Tensor, f: dict[str, list[float]], i: int) -> torch.Tensor:
        """:meth:`_mean` with Python-float coefficients and in-place ops (inference only)."""
        cfg = self.cfg
        x0 = torch.add(x, eps, alpha=-f['sqrt_1m_ab'][i]).mul_(f['inv_sqrt_ab'][i])
        x0.clamp_(-cfg.x0_clip, cfg.x0_clip)
        eps = torch.add(x, x0, alpha=-f['sqrt_ab'][i]).mul_(f['inv_sqrt_1m_ab'][i])
        if cfg.eps_clip > 0:
            eps.clamp_(-cfg.eps_clip, cfg.eps_clip)
        return torch.add(x0.mul_(f['sqrt_ab_prev'][i]), eps, alpha=f['dir_coef'][i])

    def _gather(self, step: int | torch.Tensor, n: int, eta: float | None) -> tuple[torch.Tensor, dict]:
        """Timesteps (N,) and coefficients shaped (N, 1, 1) for int or (N,) step indices."""
        c = self.coefs(eta).tensors
        idx = torch.as_tensor(step, dtype=torch.long, device=self.device)
        if idx.ndim == 0:
            idx = idx.expand(n)
        if idx.shape != (n,):
            raise ValueError(f'step must be an int or a ({n},) tensor, got shape {tuple(idx.shape)}')
        if int(idx.min()) < 0 or int(idx.max()) >= self.n_steps:
            raise ValueError(f'step indices must be in [0, {self.n_steps - 1}]')
        return self.timesteps[idx], {k: v[idx].view(n, 1, 1) for k, v in c.items()}

    def step_distribution(self, model: EpsModel, x_k: torch.Tensor, step: int | torch.Tensor,
                          cond: torch.Tensor, eta: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The Gaussian policy of denoising step ``step`` (int or (N,) indices i, 0 = noisiest).

        x_k (N, H, n_bins) the current chain entry, cond (N, cond_dim) the state ->
        (mean (N, H, n_bins), std (N, 1, 1)) with std floored at ``min_std``. Differentiable.
        """
        t, c = self._gather(step, x_k.shape[0], eta)
        eps = model(x_k, t, cond)
        mean = self._mean(x_k, eps, c['sqrt_ab'], c['sqrt_1m_ab'], c['sqrt_ab_prev'], c['dir_coef'])
        return mean, c['std']

    def gaussian_log_prob(self, x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor | float) -> torch.Tensor:
        """Per-dimension N(mean, std^2) log-density of x, clamped, then averaged (over the first
        ``logprob_waypoints`` waypoints when set): (N, H, n) -> (N,)."""
        std = torch.as_tensor(std, dtype=x.dtype, device=x.device)
        w = self.cfg.logprob_waypoints
        if w > 0:
            x, mean = x[:, :w], mean[:, :w]
        lp = -0.5 * ((x - mean) / std) ** 2 - std.log() - LOG_SQRT_2PI
        lp = lp.clamp(self.cfg.logprob_min, self.cfg.logprob_max)
        return lp.flatten(1).mean(dim=1)

    def log_prob(self, model: EpsModel, x_k: torch.Tensor, x_next: torch.Tensor,
                 step: int | torch.Tensor, cond: torch.Tensor, eta: float | None = None) -> torch.Tensor:
        """log pi(x_next | x_k, s) of denoising step ``step``: (N, H, n_bins) x 2 -> (N,). Differentiable."""
        mean, std = self.step_distribution(model, x_k, step, cond, eta)
        return self.gaussian_log_prob(x_next, mean, std)

    # ------------------------------------------------------------- sampling
    def _generator(self, generator: torch.Generator | None, seed: int | None) -> torch.Generator | None:
        if generator is not None:
            return generator
        if seed is not None:
            return torch.Generator(device=self.device).manual_seed(int(seed))
        return None

    def sample(self, model: EpsModel | nn.Module, cond: torch.Tensor,
               generator: torch.Generator | None = None, seed: int | None = None,
               eta: float | None = None, return_chain: bool = False,
               x_init: torch.Tensor | None = None, horizon: int | None = None,
               n_bins: int | None = None, noise_scale: float = 1.0) -> SampleOutput:
        """Run the K denoising steps for a batch of states.

        cond (B, cond_dim) -> :class:`SampleOutput` with x0 (B, H, n_bins); with ``return_chain``
        also chain (B, K+1, H, n_bins), means (B, K, H, n_bins), stds (K,), log_probs (B, K).
        ``seed`` or ``generator`` makes the draw reproducible; ``eta`` defaults to cfg.eta and
        ``eta = 0`` is deterministic. ``x_init`` (B, H, n_bins) replaces the initial noise.
        ``noise_scale`` multiplies the initial noise and every step's noise: 0 follows the MODE of
        each step's Gaussian of the eta chain from x = 0 (the deterministic policy of the chain PPO
        trained, as a categorical policy's argmax; ``eta = 0`` is a different chain, plain DDIM).
        H and n_bins come from ``x_init``, else ``horizon`` / ``n_bins``, else ``model.cfg``.
        No gradients (inference mode): PPO recomputes log-probs with :meth:`log_prob`.
        """
        if x_init is not None:
            horizon, n_bins = x_init.shape[1:]
        elif horizon is None or n_bins is None:
            model_cfg = getattr(model, 'cfg', None)
            if model_cfg is None:
                raise ValueError('pass horizon and n_bins (the model has no cfg to take them from)')
            horizon, n_bins = horizon or model_cfg.horizon, n_bins or model_cfg.n_bins
        cfg = self.cfg
        eta = cfg.eta if eta is None else float(eta)
        stochastic = eta > 0
        k = cfg.n_steps
        b = cond.shape[0]
        shape = (b, horizon, n_bins)
        gen = self._generator(generator, seed)
        c = self.coefs(eta)
        f = c.floats
        with torch.inference_mode():
            x = x_init.to(self.device, torch.float32).clone() if x_init is not None else \
                torch.randn(shape, generator=gen, device=self.device)
            if noise_scale != 1.0 and x_init is None:
                x = x * float(noise_scale)
            noise = None
            if stochastic:
                noise = torch.randn((k,) + shape, generator=gen, device=self.device)
                noise.clamp_(-cfg.noise_clip, cfg.noise_clip)
                if noise_scale != 1.0:
                    noise = noise * float(noise_scale)
                noise = noise.unbind(0)
            fast = hasattr(model, 'film') and hasattr(model, 'forward_with_film')
            if fast:  # FiLM of every step in one call: (K*B, F) -> K tensors (B, F)
                t_all = self.timesteps.repeat_interleave(b)  # (K*B,)
                films = model.film(t_all, cond.repeat(k, 1)).view(k, b, -1).unbind(0)
                net = model.forward_with_film
            chain = [x] if return_chain else None
            means, log_probs = [], []
            last_clip = cfg.final_clip > 0
            for i in range(k):
                if fast:
                    eps = net(x, films[i])
                else:
                    eps = model(x, self.timesteps[i].expand(b), cond)
                if return_chain:
                    tc = {n: v[i] for n, v in c.tensors.items()}
                    mean = self._mean(x, eps, tc['sqrt_ab'], tc['sqrt_1m_ab'], tc['sqrt_ab_prev'], tc['dir_coef'])
                else:
                    mean = self._mean_fast(x, eps, f, i)
                x = mean.add(noise[i], alpha=f['std'][i]) if stochastic else mean
                if last_clip and i == k - 1:
                    x = x.clamp(-cfg.final_clip, cfg.final_clip)
                if return_chain:
                    chain.append(x)
                    means.append(mean)
                    log_probs.append(self.gaussian_log_prob(x, mean, c.tensors['std'][i]))
        if not return_chain:
            return SampleOutput(x0=x)
        return SampleOutput(x0=x, chain=torch.stack(chain, dim=1), means=torch.stack(means, dim=1),
                            stds=c.tensors['std'].clone(), log_probs=torch.stack(log_probs, dim=1))


class TracedEpsNet:
    """A network's FiLM part kept eager and its per-step part as a traced, frozen TorchScript graph.

    Offers the ``film`` / ``forward_with_film`` / ``__call__`` interface the sampler uses.
    """

    def __init__(self, model: nn.Module, batch_size: int = 1) -> None:
        self.cfg = cfg = model.cfg
        self.model = model
        was_training = model.training
        model.eval()
        x = torch.zeros(batch_size, cfg.horizon, cfg.n_bins)
        t = torch.zeros(batch_size, dtype=torch.long)
        cond = torch.zeros(batch_size, cfg.cond_dim)
        with torch.no_grad(), warnings.catch_warnings():
            # torch.jit is deprecated in favour of torch.compile, which was slower here (NOTES.md
            # section 7, and 45 s to compile); GroupNorm's batch-size check warns while tracing.
            warnings.simplefilter('ignore', DeprecationWarning)
            warnings.simplefilter('ignore', torch.jit.TracerWarning)
            film = model.film(t, cond)
            traced = torch.jit.trace_module(model, {'forward_with_film': (x, film)}, check_trace=False)
            self._net = torch.jit.freeze(traced, preserved_attrs=['forward_with_film'])
        model.train(was_training)

    def film(self, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.model.film(t, cond)

    def forward_with_film(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        return self._net.forward_with_film(x, film)

    def __call__(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.forward_with_film(x, self.film(t, cond))


def trace_eps_net(model: nn.Module, batch_size: int = 1) -> TracedEpsNet:
    """Trace + freeze the per-step part of a U-Net for inference (weights are baked in: re-trace
    after every parameter update)."""
    return TracedEpsNet(model, batch_size)
