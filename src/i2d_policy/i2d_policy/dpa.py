"""The diffusion policy actor (DPA): state encoder + temporal U-Net + DDIM sampler + value head.

One small interface (Diffusion Policy's habit)::

    actor = DiffusionPolicyActor(DPAConfig())
    out = actor.predict_action(frames=frames)          # frames (B, P+1, 3, H, W) uint8, oldest first
    out['bins']                                         # (B, H) int64 dY bin per plan step
    actor.predict_action(state=s, seed=0, eta=1.0, return_chain=True)   # an RL rollout step

and the checkpoint logic in one place (:meth:`DiffusionPolicyActor.save` / :meth:`load` /
:meth:`from_checkpoint`): a ``torch.save`` of plain containers (the config as a dict, the
state dict, optional extras), read back with ``weights_only=True``; the stored config is compared
with the actor's and any difference is reported by name.
"""
from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .actions import DEFAULT_ACTION_SPACE, ActionSpace
from .ddim import DDIMSampler, DiffusionConfig, SampleOutput, TracedEpsNet, trace_eps_net
from .state_encoder import StateEncoder, StateEncoderConfig
from .unet1d import UNet1D, UNet1DConfig

from i2d_common.atomic import atomic_torch_save

CHECKPOINT_FORMAT = 'i2d_dpa'
CHECKPOINT_VERSION = 1


@dataclass
class DPAConfig:
    """Everything that defines a DPA (and its checkpoints)."""

    encoder: StateEncoderConfig = field(default_factory=StateEncoderConfig)
    """State encoder (EfficientNet-B0 + transformer + MLP -> s_t)."""
    unet: UNet1DConfig = field(default_factory=UNet1DConfig)
    """Noise-prediction U-Net; its horizon / n_bins / cond_dim must match the action space and s_t."""
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    """Noise schedule and DDIM sampler (K steps, eta, std floor, clips)."""
    action_space: ActionSpace = DEFAULT_ACTION_SPACE
    """The discretised lateral action space (H steps, n_bins bins)."""
    value_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the value head V(s_t)."""

    def __post_init__(self) -> None:
        self.value_hidden = tuple(int(v) for v in self.value_hidden)
        u, a = self.unet, self.action_space
        if (u.horizon, u.n_bins) != (a.horizon, a.n_bins):
            raise ValueError(f'unet (horizon={u.horizon}, n_bins={u.n_bins}) does not match the action '
                             f'space (horizon={a.horizon}, n_bins={a.n_bins})')
        if u.cond_dim != self.encoder.state_dim:
            raise ValueError(f'unet.cond_dim={u.cond_dim} must equal encoder.state_dim={self.encoder.state_dim}')

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (what checkpoints store)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> 'DPAConfig':
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError."""
        return config_from_dict(cls, d)


# ------------------------------------------------------------------ config <-> dict
def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A (nested) config dataclass -> nested dict of plain values (tuples kept)."""
    return dataclasses.asdict(cfg)


def config_from_dict(cls: type, d: dict[str, Any], where: str = '') -> Any:
    """Build dataclass ``cls`` from a nested dict; nested dataclass fields recurse."""
    if not isinstance(d, dict):
        raise ValueError(f'config{where or ""} must be a dict, got {type(d).__name__}')
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f'unknown config keys in {cls.__name__}{where}: {unknown}')
    kwargs = {}
    for name, value in d.items():
        kind = hints.get(name)
        if dataclasses.is_dataclass(kind) and isinstance(value, dict):
            value = config_from_dict(kind, value, f'{where}.{name}')
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def _flatten(d: Any, prefix: str = '') -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f'{prefix}.{k}' if prefix else str(k)))
        return out
    return {prefix: tuple(d) if isinstance(d, list) else d}


def config_diff(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Human-readable differences 'key: checkpoint X, this actor Y' between two config dicts."""
    a, b = _flatten(stored), _flatten(current)
    missing = object()
    diffs = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key, missing), b.get(key, missing)
        if va != vb:
            fa = '<absent>' if va is missing else repr(va)
            fb = '<absent>' if vb is missing else repr(vb)
            diffs.append(f'{key}: checkpoint {fa}, this actor {fb}')
    return diffs


# ----------------------------------------------------------------------- the actor
class ValueHead(nn.Module):
    """V(s): MLP on the state embedding, (B, state_dim) -> (B,)."""

    def __init__(self, state_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        dims = (state_dim, *hidden)
        layers: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(d_in, d_out), nn.Mish()]
        layers.append(nn.Linear(dims[-1], 1))
        self.net = nn.Sequential(*layers)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net(s).squeeze(-1)


def onehot_to_x(onehot: torch.Tensor) -> torch.Tensor:
    """(..., H, n_bins) one-hot in {0, 1} -> the diffusion variable in [-1, 1]."""
    return 2.0 * onehot - 1.0


class DiffusionPolicyActor(nn.Module):
    """The DPA: ``encoder`` (frames -> s_t), ``unet`` (eps network), ``value`` (V(s_t)), ``sampler``."""

    def __init__(self, cfg: DPAConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or DPAConfig()
        self.encoder = StateEncoder(cfg.encoder)
        self.unet = UNet1D(cfg.unet)
        self.value = ValueHead(cfg.encoder.state_dim, cfg.value_hidden)
        self.sampler = DDIMSampler(cfg.diffusion)
        self.action_space = cfg.action_space

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def _sync_sampler(self) -> None:
        if self.sampler.device != self.device:
            self.sampler.to(self.device)

    def trace_unet(self, batch_size: int = 1) -> TracedEpsNet:
        """A traced + frozen copy of the U-Net's per-step part for fast sampling (re-trace after updates)."""
        return trace_eps_net(self.unet, batch_size)

    def predict_action(self, frames: torch.Tensor | None = None, state: torch.Tensor | None = None,
                       seed: int | None = None, generator: torch.Generator | None = None,
                       eta: float = 0.0, return_chain: bool = False,
                       eps_net: Any = None, noise_scale: float = 1.0) -> dict[str, torch.Tensor]:
        """Plan from frames or from a state (exactly one of them); call ``eval()`` first for a
        deterministic state (BatchNorm statistics, dropout).

        Args:
            frames: (B, P+1, 3, H, W) uint8 [0, 255] or float [0, 1], oldest first.
            state: (B, state_dim) s_t (e.g. from a :class:`~i2d_policy.state_encoder.FrameContext`).
            seed / generator: make the initial noise (and eta > 0 noise) reproducible.
            eta: 0 = deterministic DDIM (evaluation, the default); 1 = the fine-tuning policy.
            return_chain: also return the denoising chain and its per-step Gaussians.
            eps_net: a faster stand-in for ``self.unet`` (e.g. :meth:`trace_unet`).
            noise_scale: scales the initial and per-step noise; 0 with eta = 1 = the mode of the
                trained chain at every step (the greedy policy, :meth:`DDIMSampler.sample`).

        Returns a dict of tensors (no gradients):
            bins (B, H) int64, onehot (B, H, n_bins) float32, dy (B, H) float32 metres,
            x0 (B, H, n_bins) the sampled plan in [-1, 1], state (B, state_dim), value (B,);
            with return_chain also chain (B, K+1, H, n_bins), means (B, K, H, n_bins), stds (K,),
            log_probs (B, K).
        """
        if (frames is None) == (state is None):
            raise ValueError('pass exactly one of frames or state')
        self._sync_sampler()
        with torch.inference_mode():
            if frames is not None:
                state = self.encoder(frames.to(self.device))
            state = state.to(self.device, torch.float32)
            if state.ndim != 2 or state.shape[1] != self.cfg.encoder.state_dim:
                raise ValueError(f'state must be (B, {self.cfg.encoder.state_dim}), got {tuple(state.shape)}')
            a = self.action_space
            out: SampleOutput = self.sampler.sample(eps_net or self.unet, state, generator=generator,
                                                    seed=seed, eta=eta, return_chain=return_chain,
                                                    horizon=a.horizon, n_bins=a.n_bins, noise_scale=noise_scale)
            bins = a.onehot_to_bins(out.x0)
            result = {'bins': bins, 'onehot': a.bins_to_onehot(bins), 'dy': a.bins_to_dy(bins),
                      'x0': out.x0, 'state': state, 'value': self.value(state)}
            if return_chain:
                result.update(chain=out.chain, means=out.means, stds=out.stds, log_probs=out.log_probs)
        return result

    def predict_mode(self, frames: torch.Tensor, samples: int, generator: torch.Generator | None = None,
                     seed: int | None = None, eta: float = 1.0, noise_scale: float = 1.0) -> dict[str, torch.Tensor]:
        """A deterministic plan from the policy's own distribution: ``samples`` plans per state
        (the encoder runs once), then per waypoint the bin drawn most often (ties: the lower bin).
        What argmax is for a categorical policy; a single DDIM draw at eta 0 follows another chain
        than the one PPO trains. Returns bins / onehot / dy (B, H...), ``agreement`` (B, H): the
        share of samples that drew the chosen bin, state and value."""
        if samples < 1:
            raise ValueError(f'samples must be >= 1, got {samples}')
        self._sync_sampler()
        with torch.inference_mode():
            state = self.encoder(frames.to(self.device))
        out = self.predict_action(state=state.repeat_interleave(samples, 0), generator=generator, seed=seed,
                                  eta=eta, noise_scale=noise_scale)
        a = self.action_space
        drawn = out['bins'].view(state.shape[0], samples, a.horizon)              # (B, N, H)
        counts = torch.nn.functional.one_hot(drawn, a.n_bins).sum(dim=1)           # (B, H, n_bins)
        bins = counts.argmax(dim=-1)
        agreement = counts.max(dim=-1).values.float() / samples
        return {'bins': bins, 'onehot': a.bins_to_onehot(bins), 'dy': a.bins_to_dy(bins), 'agreement': agreement,
                'state': state, 'value': out['value'].view(state.shape[0], samples)[:, 0]}

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: str | os.PathLike, extra: dict[str, Any] | None = None) -> Path:
        """Write a checkpoint atomically (temp file in the same folder, then os.replace).

        ``extra``: plain data to keep beside the weights (iteration counters, optimizer state
        dicts...): tensors, numbers, strings, lists, tuples and dicts only.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {'format': CHECKPOINT_FORMAT, 'version': CHECKPOINT_VERSION,
                   'config': self.cfg.to_dict(), 'state_dict': self.state_dict(), 'extra': extra or {}}
        atomic_torch_save(payload, path)
        return path

    @staticmethod
    def read_checkpoint(path: str | os.PathLike, map_location: Any = 'cpu') -> dict[str, Any]:
        """Read and validate a checkpoint file; ValueError with the reason if it is not a DPA one."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f'no checkpoint at {path}')
        try:
            payload = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as exc:  # corrupt, truncated, not a torch file, unsafe pickle
            raise ValueError(f'{path} is not a readable DPA checkpoint '
                             f'({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ""})') from exc
        if not isinstance(payload, dict) or payload.get('format') != CHECKPOINT_FORMAT:
            raise ValueError(f'{path} is not a DPA checkpoint (no "{CHECKPOINT_FORMAT}" format tag)')
        if payload.get('version') != CHECKPOINT_VERSION:
            raise ValueError(f'{path} has checkpoint version {payload.get("version")!r}, '
                             f'this code reads version {CHECKPOINT_VERSION}')
        for key in ('config', 'state_dict'):
            if not isinstance(payload.get(key), dict):
                raise ValueError(f'{path} is missing its "{key}"')
        return payload

    @classmethod
    def checkpoint_image_size(cls, path: str | os.PathLike) -> tuple[int, int]:
        """(height, width) of the frames a checkpoint's actor takes; ValueError if unreadable."""
        cfg = cls.read_checkpoint(path)['config']
        try:
            h, w = cfg['encoder']['image_size']
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f'{path}: no encoder.image_size in its config') from exc
        return int(h), int(w)

    @classmethod
    def checkpoint_eta(cls, path: str | os.PathLike) -> float | None:
        """The DDIM eta a checkpoint recommends for driving (``extra['deploy']['eta']``, written by
        ``export_actor --eta``: the read-out measured best for that actor), or None if it names none.
        ValueError if the file is unreadable or the value is not in [0, 1]."""
        extra = cls.read_checkpoint(path).get('extra') or {}
        deploy = extra.get('deploy') if isinstance(extra, dict) else None
        if not isinstance(deploy, dict) or 'eta' not in deploy:
            return None
        try:
            eta = float(deploy['eta'])
        except (TypeError, ValueError) as exc:
            raise ValueError(f'{path}: extra.deploy.eta is not a number ({deploy["eta"]!r})') from exc
        if not 0.0 <= eta <= 1.0:
            raise ValueError(f'{path}: extra.deploy.eta must be in [0, 1], got {eta}')
        return eta

    def load(self, path: str | os.PathLike) -> dict[str, Any]:
        """Load weights saved by :meth:`save` into this actor; returns the checkpoint's ``extra``.

        Raises ValueError if the file is not a readable DPA checkpoint, or if its config differs
        from this actor's (the message names every differing field).
        """
        payload = self.read_checkpoint(path, map_location=self.device)
        stored = payload['config']
        try:   # fields added since the checkpoint was written take their defaults
            stored = DPAConfig.from_dict(stored).to_dict()
        except (TypeError, ValueError):
            pass   # compared as stored: the diff names what does not fit
        diffs = config_diff(stored, self.cfg.to_dict())
        if diffs:
            raise ValueError(f'checkpoint {path} does not match this actor\'s config: ' + '; '.join(diffs))
        try:
            self.load_state_dict(payload['state_dict'], strict=True)
        except RuntimeError as exc:
            raise ValueError(f'checkpoint {path} has weights that do not fit this actor: {exc}') from exc
        return payload.get('extra', {})

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, map_location: Any = 'cpu') -> 'DiffusionPolicyActor':
        """Build an actor from the config stored in the checkpoint and load its weights."""
        payload = cls.read_checkpoint(path, map_location=map_location)
        try:
            cfg = DPAConfig.from_dict(payload['config'])
        except (TypeError, ValueError) as exc:
            raise ValueError(f'checkpoint {path} has an unusable config: {exc}') from exc
        actor = cls(cfg).to(map_location)
        actor.load(path)
        return actor
