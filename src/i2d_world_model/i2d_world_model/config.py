"""Typed configuration of the DiffDreamer world model, one dataclass per component.

Every dataclass validates itself on construction and converts to and from a plain dict (the form a
checkpoint stores): `to_dict()` gives only ints, floats, strings, bools and lists;
`from_dict()` rejects unknown and missing keys with a message that names them, except the keys a
class lists in `ADDED_LATER` (fields added after checkpoints were written: absent = the default,
or the value in `ABSENT_AS` where the older checkpoints had something else than today's default).

Presets:
- `tiny()`: 16x16 frames, about 43 k parameters, for the unit tests (seconds); the paper's
  conditioning only (no plan-warp guide).
- `default()`: 64x64 pixel space, sized for this project's 2-core CPU (module docstring of
  `world_model.py` has the measured numbers), with the plan-warp guide (plan_warp.py; without it
  the trajectory was ignored at this training budget, docs/world_model_training.md).
- `large()`: a wider full-resolution network for a GPU, with the plan-warp guide.
- `latent()`: the latent world model (latent_world_model.py): 64 x 64 frames as 8 x 16 x 16
  latents, one future frame per denoiser call, 1 sampler step: imagination faster than the
  simulator on this CPU (issue 11); `tiny_latent()` its unit-test size.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any

from i2d_sim_bridge.camera import CameraConfig

_CAMERA = CameraConfig()
"""The bridge's default camera: the plan warp's defaults are its mount and optics."""


class ConfigError(ValueError):
    """A configuration value, or a stored configuration dict, is invalid."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


class _DictMixin:
    """`to_dict()` / `from_dict()` for (nested) config dataclasses."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, _DictMixin):
                v = v.to_dict()
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    ADDED_LATER: tuple[str, ...] = ()
    """Fields that an older stored dict may lack; they take their defaults (or their ABSENT_AS value)."""
    ABSENT_AS: typing.ClassVar[dict[str, Any]] = {}
    """Values of ADDED_LATER fields absent from an older stored dict, where that is not the default
    (e.g. a head that did not exist then is absent, though new models have it by default)."""

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        if not isinstance(d, dict):
            raise ConfigError(f'{cls.__name__}: expected a dict, got {type(d).__name__}')
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        missing = sorted(names - set(d) - set(cls.ADDED_LATER))
        names &= set(d)
        if unknown or missing:
            raise ConfigError(f'{cls.__name__}: unknown keys {unknown}, missing keys {missing}')
        kwargs = {}
        for name in names:
            v = d[name]
            t = hints[name]
            if isinstance(t, type) and issubclass(t, _DictMixin):
                v = t.from_dict(v)
            elif typing.get_origin(t) is tuple and isinstance(v, (list, tuple)):
                v = tuple(v)
            kwargs[name] = v
        for name in set(cls.ADDED_LATER) - set(d):
            if name in cls.ABSENT_AS:
                kwargs[name] = cls.ABSENT_AS[name]
        return cls(**kwargs)


@dataclass(frozen=True)
class VideoUNetConfig(_DictMixin):
    """The denoiser network: a per-frame 2-D U-Net with temporal layers across the frame axis."""

    patch_size: int = 2
    """Pixels per side folded into channels before the first conv (pixel-unshuffle); 1 = none."""
    channels: tuple[int, ...] = (32, 64, 96)
    """Channels of each resolution level; each level after the first halves the resolution."""
    blocks_per_level: int = 1
    """Residual blocks per level on the way down (and as many on the way up)."""
    temporal_from_level: int = 1
    """Levels with this index or deeper (lower resolution) get temporal layers; the middle always does."""
    temporal_kind: str = 'attention'
    """'attention' (self-attention over frames at each position) or 'conv' (1-D conv over frames)."""
    temporal_heads: int = 4
    """Attention heads of the temporal self-attention."""
    temporal_kernel: int = 3
    """Kernel size of the temporal 1-D convolution (temporal_kind = 'conv')."""
    cond_dim: int = 128
    """Width of the per-frame conditioning vector (noise level + waypoint + trajectory summary)."""
    norm_groups: int = 8
    """Groups of every GroupNorm; must divide every channel count."""
    dropout: float = 0.0
    """Dropout inside the residual blocks."""

    def __post_init__(self) -> None:
        _check(self.patch_size >= 1, 'unet.patch_size must be >= 1')
        _check(len(self.channels) >= 1 and all(c > 0 for c in self.channels),
               'unet.channels must be a non-empty list of positive ints')
        _check(all(c % self.norm_groups == 0 for c in self.channels),
               f'unet.norm_groups={self.norm_groups} must divide every channel count {self.channels}')
        _check(self.blocks_per_level >= 1, 'unet.blocks_per_level must be >= 1')
        _check(0 <= self.temporal_from_level <= len(self.channels),
               'unet.temporal_from_level must lie in [0, len(channels)]')
        _check(self.temporal_kind in ('attention', 'conv'),
               "unet.temporal_kind must be 'attention' or 'conv'")
        _check(all(c % self.temporal_heads == 0 for c in self.channels),
               'unet.temporal_heads must divide every channel count')
        _check(self.temporal_kernel % 2 == 1, 'unet.temporal_kernel must be odd')
        _check(self.cond_dim > 0, 'unet.cond_dim must be > 0')
        _check(0.0 <= self.dropout < 1.0, 'unet.dropout must lie in [0, 1)')


@dataclass(frozen=True)
class EDMConfig(_DictMixin):
    """EDM preconditioning (Karras et al. 2022), training noise levels and the few-step sampler."""

    sigma_data: float = 0.5
    """Standard deviation of the data (frames scaled to [-1, 1]); sets c_skip, c_out, c_in."""
    P_mean: float = -0.4
    """Mean of ln(sigma) for training noise levels, sigma ~ logN(P_mean, P_std) (DIAMOND's value)."""
    P_std: float = 1.2
    """Standard deviation of ln(sigma) for training noise levels."""
    sigma_min: float = 2e-3
    """Smallest noise level of the sampler's schedule (the last step then goes to 0)."""
    sigma_max: float = 5.0
    """Largest noise level of the sampler's schedule; the sample starts as sigma_max * N(0, I)."""
    rho: float = 7.0
    """Exponent of the Karras sigma schedule."""
    n_sampling_steps: int = 3
    """Denoising steps per imagine call (DIAMOND: 3); each is one network call (Heun: two, but one on the last)."""
    sampler: str = 'euler'
    """'euler' (first order) or 'heun' (second order, ~2x the network calls)."""
    guidance_scale: float = 1.0
    """Classifier-free guidance on the trajectory (1 = off; needs traj dropout in training; 2x cost)."""

    def __post_init__(self) -> None:
        _check(self.sigma_data > 0, 'edm.sigma_data must be > 0')
        _check(self.P_std > 0, 'edm.P_std must be > 0')
        _check(0 < self.sigma_min < self.sigma_max, 'edm needs 0 < sigma_min < sigma_max')
        _check(self.rho > 0, 'edm.rho must be > 0')
        _check(self.n_sampling_steps >= 1, 'edm.n_sampling_steps must be >= 1')
        _check(self.sampler in ('euler', 'heun'), "edm.sampler must be 'euler' or 'heun'")
        _check(self.guidance_scale >= 0, 'edm.guidance_scale must be >= 0')


@dataclass(frozen=True)
class TrajectoryConfig(_DictMixin):
    """The NeRF-style Fourier embedding of the trajectory tau (H, 2) and its training dropout."""

    n_frequencies: int = 6
    """L: frequencies 2^k * pi for k < L; embedding width per waypoint = 2 * (1 + 2L)."""
    coord_scale: tuple[float, float] = (0.1, 0.25)
    """Multipliers applied to (x, y) in metres before the embedding (x = 1..9 m, |y| <~ 4.5 m -> ~[-1, 1])."""
    dropout: float = 0.0
    """Training only: probability of dropping a sample's whole trajectory (zeros); Vista uses 0.15."""

    def __post_init__(self) -> None:
        _check(self.n_frequencies >= 0, 'trajectory.n_frequencies must be >= 0')
        _check(len(self.coord_scale) == 2, 'trajectory.coord_scale must have two entries (x, y)')
        _check(0.0 <= self.dropout < 1.0, 'trajectory.dropout must lie in [0, 1)')

    @property
    def embed_dim(self) -> int:
        """Width D of one waypoint's embedding."""
        return 2 * (1 + 2 * self.n_frequencies)


@dataclass(frozen=True)
class RewardHeadConfig(_DictMixin):
    """r_hat = MLP(s_hat, a): the reward head and the small fallback state encoder."""

    state_dim: int = 32
    """Width of the state s from the state encoder (the policy's encoder gives 32)."""
    hidden: int = 128
    """Hidden width of the reward MLP (two hidden layers)."""
    fallback_encoder_channels: int = 16
    """Base width of the internal conv encoder used when no state encoder is given."""

    def __post_init__(self) -> None:
        _check(self.state_dim > 0 and self.hidden > 0 and self.fallback_encoder_channels > 0,
               'reward head widths must be > 0')


@dataclass(frozen=True)
class LossConfig(_DictMixin):
    """Weights of L = L_diffusion + l1 * L_dynamics + l2 * L_structure + l3 * L_r."""

    ADDED_LATER = ('context_dropout', 'lambda_termination', 'termination_pos_weight')

    lambda_dynamics: float = 1.0
    """l1. L_dynamics is the Delta-weighted extra term, so l1 = 1 reproduces Vista's a = 1 + Delta_n^2 loss."""
    lambda_structure: float = 0.1
    """l2. Weight of the high-pass structure preservation term (Vista: 0.1)."""
    lambda_reward: float = 1.0
    """l3. Weight of the reward regression term 1/2 (r_hat - r)^2."""
    lambda_termination: float = 1.0
    """Weight of the termination head's binary cross-entropy (termination_head.py; not in the paper)."""
    termination_pos_weight: float = 1.0
    """BCE weight of the terminal steps against the others (torch's pos_weight): terminal steps are
    rare (one per terminated episode); train_world_model sets it to the square root of the
    training set's ratio of other steps to terminal ones."""
    context_dropout: float = 0.0
    """Training only: probability that a clip's past context frames are all replaced by its current
    frame in the model's input, so that the ongoing motion cannot be read off the past and has to
    come from the trajectory (the targets are unchanged)."""

    def __post_init__(self) -> None:
        _check(min(self.lambda_dynamics, self.lambda_structure, self.lambda_reward, self.lambda_termination) >= 0,
               'loss weights must be >= 0')
        _check(self.termination_pos_weight > 0, 'loss.termination_pos_weight must be > 0')
        _check(0.0 <= self.context_dropout < 1.0, 'loss.context_dropout must lie in [0, 1)')


@dataclass(frozen=True)
class PlanWarpConfig(_DictMixin):
    """The plan-warp guide (plan_warp.py): the recording camera's mount and optics (the defaults of
    i2d_sim_bridge.camera.CameraConfig; fx follows from fov_deg and the model's frame width) and the
    ego's heading response to its path."""

    fov_deg: float = _CAMERA.fov_deg
    """Horizontal field of view [deg]."""
    mount_x: float = _CAMERA.mount_x
    """Camera position in base_link [m]: ahead of the vehicle centre..."""
    mount_y: float = _CAMERA.mount_y
    """...to the left..."""
    mount_z: float = _CAMERA.mount_z
    """...and above the ground."""
    pitch_deg: float = _CAMERA.pitch_deg
    """Downward pitch [deg]."""
    heading_lag_m: float = 2.5
    """Distance [m] over which the heading closes 1 - 1/e of its gap to the path's direction: the
    kinematic bicycle of highway-env turns at v sin(beta) / (L / 2), L = 5 m, so L / 2; 0 = the
    heading is the direction of the path segment."""

    def __post_init__(self) -> None:
        _check(0.0 < self.fov_deg < 180.0, 'warp.fov_deg must lie in (0, 180)')
        _check(self.mount_z > 0.0, 'warp.mount_z must be > 0 (the camera above the ground)')
        _check(-89.0 < self.pitch_deg < 89.0, 'warp.pitch_deg must lie in (-89, 89)')
        _check(self.heading_lag_m >= 0.0, 'warp.heading_lag_m must be >= 0')


@dataclass(frozen=True)
class LatentConfig(_DictMixin):
    """The frame autoencoder of `space = 'latent'` (frame_autoencoder.py): frames 3 x h x w <->
    latents channels x h/4 x w/4."""

    channels: int = 8
    """Latent channels C per h/4 x w/4 cell."""
    ae_channels: tuple[int, int] = (48, 64)
    """Conv widths of the autoencoder at h/2 and h/4."""
    latent_std: float = 0.5
    """Standard deviation of the standardised latents (= edm.sigma_data, the spread EDM's
    preconditioning assumes)."""

    def __post_init__(self) -> None:
        _check(self.channels >= 1, 'latent.channels must be >= 1')
        _check(len(self.ae_channels) == 2 and min(self.ae_channels) >= 1, 'latent.ae_channels: two positive widths')
        _check(self.latent_std > 0, 'latent.latent_std must be > 0')


@dataclass(frozen=True)
class WorldModelConfig(_DictMixin):
    """The whole world model: frame geometry, clip layout and the component configs."""

    ADDED_LATER = ('plan_warp', 'warp', 'termination_head', 'latent', 'future_frames')
    ABSENT_AS = {'termination_head': False}  # checkpoints written before the head have none

    image_height: int = 64
    """Height of the camera frames (rgb8) in pixels."""
    image_width: int = 64
    """Width of the camera frames in pixels."""
    past_frames: int = 5
    """P: past frames in the context; the context is P past frames + the current one."""
    horizon: int = 9
    """H: future frames imagined per call, one policy step apart (= trajectory waypoints = rewards)."""
    space: str = 'pixel'
    """'pixel' (diffusion on the frames themselves: DiffDreamer, the autoregressive baseline) or
    'latent' (on the frame autoencoder's latents: latent_world_model.py, `config.latent`)."""
    unet: VideoUNetConfig = field(default_factory=VideoUNetConfig)
    """The denoiser network."""
    edm: EDMConfig = field(default_factory=EDMConfig)
    """Preconditioning, training noise and sampler."""
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    """Fourier trajectory embedding."""
    reward: RewardHeadConfig = field(default_factory=RewardHeadConfig)
    """Reward head."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights."""
    plan_warp: bool = False
    """Also give every future frame the current frame warped to the trajectory's camera pose there,
    plus its validity mask, as input channels (plan_warp.py; DiffDreamer only)."""
    warp: PlanWarpConfig = field(default_factory=PlanWarpConfig)
    """Camera geometry and heading model of the plan warp (used when plan_warp is on)."""
    latent: LatentConfig = field(default_factory=LatentConfig)
    """The frame autoencoder (used when space is 'latent')."""
    future_frames: str = 'rollout'
    """Latent model only: how `imagine` makes future frame k > 1. 'rollout': from the frames imagined
    before it (one step's motion at a time, autoregressive); 'direct': from the recorded context and
    the trajectory's pose at k, like DiffDreamer's joint frames (trained on offsets k = 1..H, k = 1 a
    third of the time). Frame 1, all that stride-1 imagination uses, is the same call in both."""
    termination_head: bool = True
    """Also predict, from the reward head's features, the probability that the episode terminates
    (collision, off-road) at each future step (termination_head.py; DreamerV3's continue head, not
    in the paper). Checkpoints written before it have none (False)."""

    def __post_init__(self) -> None:
        _check(self.past_frames >= 0, 'past_frames must be >= 0')
        _check(self.horizon >= 1, 'horizon must be >= 1')
        _check(self.space in ('pixel', 'latent'), "space must be 'pixel' or 'latent'")
        _check(self.future_frames in ('rollout', 'direct'), "future_frames must be 'rollout' or 'direct'")
        div = self.unet.patch_size * 2 ** (len(self.unet.channels) - 1) * (4 if self.space == 'latent' else 1)
        _check(self.image_height % div == 0 and self.image_width % div == 0,
               f'image size {self.image_height}x{self.image_width} must be divisible by '
               f'patch_size * 2^(levels-1){" * 4 (the latent)" if self.space == "latent" else ""} = {div}')

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h/4, w/4) of one frame's latent (space 'latent')."""
        return (self.latent.channels, self.image_height // 4, self.image_width // 4)

    @property
    def context_frames(self) -> int:
        """P + 1: clean context frames (P past + the current one)."""
        return self.past_frames + 1

    @property
    def clip_frames(self) -> int:
        """P + 1 + H: frames in the denoiser's clip."""
        return self.past_frames + 1 + self.horizon

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """(3, height, width) of one frame."""
        return (3, self.image_height, self.image_width)

    def replace(self, **changes: Any) -> 'WorldModelConfig':
        """A copy with some top-level fields changed (dataclasses.replace)."""
        return dataclasses.replace(self, **changes)


def tiny() -> WorldModelConfig:
    """Unit-test preset: 16x16 frames, P = 5, H = 9, about 43 k parameters."""
    return WorldModelConfig(
        image_height=16, image_width=16,
        unet=VideoUNetConfig(patch_size=2, channels=(8, 16), blocks_per_level=1, temporal_from_level=1,
                             temporal_heads=2, cond_dim=16, norm_groups=4),
        trajectory=TrajectoryConfig(n_frequencies=2),
        reward=RewardHeadConfig(state_dim=8, hidden=16, fallback_encoder_channels=4),
    )


def default() -> WorldModelConfig:
    """CPU preset: 64x64 pixel space, 2x2 patches, channels (32, 64, 96), temporal attention at 16x16 and 8x8,
    plan-warp guide on, 2 Euler steps per imagine.

    2 steps rather than DIAMOND's 3, measured on held-out exploration drives with the plan-warp
    models (docs/world_model_training.md): +0.5 dB PSNR and +0.06 SSIM at every horizon step for
    DiffDreamer, smoother frames with less grain and texture, and 174 ms against 242-251 ms p50
    per service request (docs/benchmarks/world_model.md)."""
    return WorldModelConfig(plan_warp=True, edm=EDMConfig(n_sampling_steps=2))


def large() -> WorldModelConfig:
    """GPU preset: full resolution (no patching), wider and deeper, temporal attention below 64x64."""
    return WorldModelConfig(
        plan_warp=True,
        unet=VideoUNetConfig(patch_size=1, channels=(64, 128, 256, 256), blocks_per_level=2,
                             temporal_from_level=1, temporal_heads=8, cond_dim=256, norm_groups=32),
        reward=RewardHeadConfig(hidden=256, fallback_encoder_channels=32),
    )


def latent() -> WorldModelConfig:
    """CPU preset for imagination faster than the simulator (latent_world_model.py): 64 x 64 frames
    as 8 x 16 x 16 latents of a frame autoencoder, one future frame per denoiser call (the context
    stacked on channels, DIAMOND style; frames k > 1 of an imagine directly from the context and the
    pose at k, future_frames 'direct'), a 2-D U-Net at 16 / 8 / 4 with
    channels (32, 64, 96), the plan-warp guide warped in latent space, 1 Euler step (measured:
    docs/world_model_training.md, "Imagination cheaper than the simulator")."""
    return WorldModelConfig(
        space='latent', plan_warp=True, edm=EDMConfig(n_sampling_steps=1), future_frames='direct',
        unet=VideoUNetConfig(patch_size=1, channels=(32, 64, 96), temporal_from_level=3, temporal_kind='conv',
                             temporal_kernel=1),
    )


def tiny_latent() -> WorldModelConfig:
    """Unit-test preset of the latent model: 16x16 frames (4 x 4 x 4 latents), a few thousand parameters."""
    return WorldModelConfig(
        image_height=16, image_width=16, space='latent', plan_warp=True, edm=EDMConfig(n_sampling_steps=1),
        latent=LatentConfig(channels=4, ae_channels=(8, 8)),
        unet=VideoUNetConfig(patch_size=1, channels=(8, 16), temporal_from_level=2, temporal_kind='conv',
                             temporal_kernel=1, temporal_heads=2, cond_dim=16, norm_groups=4),
        trajectory=TrajectoryConfig(n_frequencies=2),
        reward=RewardHeadConfig(state_dim=8, hidden=16, fallback_encoder_channels=4),
    )


PRESETS = {'tiny': tiny, 'default': default, 'large': large, 'latent': latent, 'tiny_latent': tiny_latent}
"""Preset name -> function returning a fresh WorldModelConfig."""
