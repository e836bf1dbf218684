"""Imagination behind the DPA trainer's `PolicyEnv` protocol (Algorithm 1 step 3; DIAMOND's habit).

    env = ImaginationPolicyEnv(model, 'data/bags', n_envs=8, action_space=actor.action_space,
                               image_size=actor.config.encoder.image_size,
                               context_length=actor.config.encoder.context_length)
    obs = env.reset(seed)                                        # (N, P+1, 3, h, w) uint8
    obs, reward, terminated, truncated, info = env.step(bins)    # bins (N, H) int

The protocol is `i2d_policy.policy_env.PolicyEnv`, the one `SimPolicyEnv` implements and
`train_dpa.collect_rollout` talks to; this module implements it over a world model, so the trainer
cannot tell imagination from the simulator:

- Starts: each imagined episode starts from the P+1 frames of a recorded context: the first P+1
  frames of a clip of `dataset.BagClipDataset` (bags recorded by the stack), drawn uniformly with
  a torch.Generator; when one ends, its sub-env starts the next from a newly drawn context
  (automatic reset, SB3 convention: `obs[i]` is then the next episode's first observation and the
  last one is `info['final_obs'][i]`).
- Step: the policy's (N, H) dY bins become the plan it stands for, `action_space.bins_to_waypoints`
  ((N, H, 2) waypoints, x = dX * 1..H, y = cumsum(dY)): exactly the `plan` the planners publish and
  `BagClipDataset(trajectory='plan')` conditions a clip on. The world model imagines H frames
  along it (`ImaginationEnv`, stride 1, as the paper trains the DPA) and the first one slides into
  the window of the P+1 most recent frames. Reward: the reward head's prediction for that step.
- Ends: `terminated` where the termination head (termination_head.py) gives the step a probability
  >= `termination_threshold` (or, with `termination='sample'`, with the head's calibrated
  probability, drawn from a third seeded generator) (the recorded episodes terminate on collision or off-road: no
  bootstrap). The threshold applies to the head's sigmoid as trained: with a BCE pos_weight w
  (config.loss.termination_pos_weight) that is the probability under classes reweighted by w, not
  the calibrated one (`termination_head.calibrated_probability`); a caller who wants a calibrated
  threshold converts it (`termination_head.head_threshold`; at 0.5 calibrated it ended almost no
  held-out episode, docs/world_model_training.md). `truncated` after `episode_length` steps (T;
  bootstrap from `final_obs`). A world model without the head (a checkpoint written before it
  existed) ends episodes at T only, and the env says so in a log line at construction.
- Observations: the last `context_length` + 1 frames of the world model's window (the policy may
  use a shorter context than the world model, never a longer one); frames must be the policy's
  size (`image_size`): a ValueError names both sizes, nothing is resized.
- Metrics: `info['episode'][i]` is an `i2d_sim_bridge.metrics.EpisodeResult` with what imagination
  knows: `episode_return` (sum of the predicted rewards of the imagined steps), `steps` (ticks:
  policy steps x `ticks_per_policy_step`), `end_reason` 'predicted_termination' or 'time_limit',
  `infractions` 1 for a predicted termination (a recorded termination is a collision or an off-road
  event) else 0. Not measurable in imagination and set to NaN, so that no average can mistake them
  for measurements: `route_completion`, `distance_driven` (hence `success` is False and
  `summarize` gives NaN RC and infractions/km). `scenario` is 'imagined:<bag of the context>',
  `seed` is 2 x the context's clip index: even, the training split's parity, so
  `policy_env.check_training_episodes` accepts it (imagination is for training; evaluate in the
  simulator). `info['ticks']` counts ticks_per_policy_step per step, `info['route_completion']`
  is NaN, `info['end_reason']` as above ('' while running), `info['termination_prob']` the head's
  probability of each step (NaN without a head).
- Determinism: `reset(seed)` seeds two torch.Generators, one for the contexts (CPU) and one for the
  sampler noise (the model's device), from (seed, rank); the same bins then give the same
  observations, rewards and ends. `get_state` / `set_state` snapshot the whole state as tensors
  and ints (the window, counters, the generators' states; torch.load(weights_only=True) safe),
  and a restored env continues exactly.

Dependency direction: the module does not import i2d_policy; the action space is passed in (any
object with `horizon` and `bins_to_waypoints`, i.e. `i2d_policy.actions.ActionSpace`). The DPA's
privileged driving-state labels (`SimPolicyEnv.driving_state`) do not exist in imagination, so the
env has no `driving_state` (`train_dpa.train` refuses `ppo.aux_label_coef > 0` with it).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from i2d_sim_bridge.metrics import EpisodeResult

from .dataset import BagClipDataset
from .imagination_env import ImaginationEnv, ImaginingModel
from .termination_head import calibrated_probability

log = logging.getLogger(__name__)

__all__ = ['ImaginationEnvConfig', 'ImaginationPolicyEnv', 'PREDICTED_TERMINATION', 'TIME_LIMIT']

PREDICTED_TERMINATION = 'predicted_termination'
"""EpisodeResult.end_reason of an imagined episode the termination head ended."""
TIME_LIMIT = 'time_limit'
"""EpisodeResult.end_reason of an imagined episode cut at episode_length (the simulator's word)."""


class PlanDiscretisation(Protocol):
    """What the env needs of the policy's action space (i2d_policy.actions.ActionSpace)."""

    horizon: int

    def bins_to_waypoints(self, bins: Any) -> np.ndarray: ...


@dataclass
class ImaginationEnvConfig:
    """The imagination side of the policy environment."""

    episode_length: int = 50
    """T: policy steps after which an imagined episode is truncated (bootstrapped from final_obs).
    Imagined frames drift from what a simulator would show as the episode goes on; DIAMOND trains
    its agent on 15-step imagined rollouts."""
    termination_threshold: float = 0.5
    """termination 'threshold': a step terminates its episode where the termination head's
    probability is >= this."""
    termination: str = 'threshold'
    """'threshold' (above) or 'sample': a step terminates with the head's calibrated probability
    (``termination_head.calibrated_probability``, odds / w), drawn from the env's own generator, so
    that imagined episodes end as often as the head predicts (an expected count, not a decision on
    a threshold that a head rarely clears when terminations are rare; DreamerV3 weights imagined
    steps by its continue probability instead); 'sample_head': drawn with the head's output as
    trained, the probability under classes balanced by w (w times the calibrated odds: more
    imagined ends, a pessimistic imagination; measured in docs/results.md, where the calibrated
    probability ended imagined episodes 3-6x less often than the recorded ones ended)."""
    ticks_per_policy_step: int = 10
    """Simulator ticks one policy step stands for (EnvConfig.ticks_per_policy_step): what
    info['ticks'] and EpisodeResult.steps count."""
    sampler_steps: int | None = None
    """Denoising steps per imagine (None: the world model's config.edm.n_sampling_steps)."""

    def __post_init__(self) -> None:
        if self.episode_length < 1:
            raise ValueError(f'episode_length must be >= 1, got {self.episode_length}')
        if not 0.0 < self.termination_threshold <= 1.0:
            raise ValueError(f'termination_threshold must lie in (0, 1], got {self.termination_threshold}')
        if self.termination not in TERMINATION_MODES:
            raise ValueError(f"termination must be one of {TERMINATION_MODES}, got {self.termination!r}")
        if self.ticks_per_policy_step < 1:
            raise ValueError(f'ticks_per_policy_step must be >= 1, got {self.ticks_per_policy_step}')
        if self.sampler_steps is not None and self.sampler_steps < 1:
            raise ValueError(f'sampler_steps must be >= 1 or None, got {self.sampler_steps}')


TERMINATION_MODES = ('threshold', 'sample', 'sample_head')
"""How an imagined step's end is decided from the termination head (ImaginationEnvConfig.termination)."""


def _derived_seed(seed: int, rank: int, stream: int) -> int:
    """A 63-bit seed from (seed, rank, stream) (numpy SeedSequence hashing: unrelated streams)."""
    words = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(rank), int(stream)]).generate_state(2)
    return (int(words[0]) << 31 | int(words[1]) >> 1) & 0x7FFFFFFFFFFFFFFF


class ImaginationPolicyEnv:
    """``N`` imagined episodes behind the ``PolicyEnv`` protocol (module docstring).

    Args:
        model: the world model (DiffDreamer or the autoregressive baseline; anything with `config`
            and `imagine`), used in eval mode without gradients.
        contexts: where episodes start: a `BagClipDataset` built at the model's P, H and frame size,
            or bag folder(s) to build one from (`trajectory='plan'`; only its contexts are used).
        n_envs: N parallel imagined episodes.
        action_space: the policy's (i2d_policy.actions.ActionSpace); its horizon must be the model's H.
        config: episode length, termination threshold, ticks per step, sampler steps.
        context_length: the policy's P (its observations hold P+1 frames); at most the model's P
            (None: the model's).
        image_size: the policy's (height, width); must equal the model's frame size (None: not checked).
        rank: offsets the generators' seeds (data-parallel ranks imagine different episodes).
    """

    def __init__(self, model: ImaginingModel, contexts: BagClipDataset | str | os.PathLike | Sequence,
                 n_envs: int, action_space: PlanDiscretisation, config: ImaginationEnvConfig | None = None,
                 context_length: int | None = None, image_size: tuple[int, int] | None = None,
                 rank: int = 0) -> None:
        cfg = model.config
        self.config = config or ImaginationEnvConfig()
        if n_envs < 1:
            raise ValueError(f'n_envs must be >= 1, got {n_envs}')
        if int(action_space.horizon) != cfg.horizon:
            raise ValueError(f'the action space plans H = {action_space.horizon} steps, the world model '
                             f'imagines H = {cfg.horizon}')
        h, w = cfg.image_height, cfg.image_width
        if image_size is not None and tuple(int(v) for v in image_size) != (h, w):
            raise ValueError(f"the policy's frames are {tuple(image_size)} (height, width), the world model's "
                             f'{(h, w)}: train the policy at the world model\'s frame size (frames are not resized)')
        p_model = cfg.past_frames
        self.context_length = p_model if context_length is None else int(context_length)
        if not 0 <= self.context_length <= p_model:
            raise ValueError(f'context_length must lie in [0, P = {p_model}] (the world model keeps P + 1 '
                             f'frames), got {self.context_length}')
        self.model = model
        self.n_envs = int(n_envs)
        self.action_space = action_space
        self.rank = int(rank)
        self.obs_shape = (self.context_length + 1, 3, h, w)
        self.contexts = self._context_dataset(contexts, cfg)
        self.has_termination_head = getattr(model, 'termination_head', None) is not None
        if not self.has_termination_head:
            log.warning('world model without a termination head (a checkpoint written before it existed): '
                        'imagined episodes end only at episode_length = %d (truncated)', self.config.episode_length)
        trained_on = (getattr(model, 'checkpoint_extra', None) or {}).get('trajectory')
        if trained_on not in (None, 'plan'):
            log.info("the world model was trained on trajectory '%s'; imagination conditions it on the "
                     "policy's plan (the only trajectory there is before the step is driven)", trained_on)
        self._imagination = ImaginationEnv(model, stride=1, n_steps=self.config.sampler_steps)
        self._seed = 0
        self._context_gen = torch.Generator()
        self._end_gen = torch.Generator()   # termination 'sample': its draws
        self._t = [0] * self.n_envs
        self._return = [0.0] * self.n_envs
        self._context = [0] * self.n_envs
        self._episode = [0] * self.n_envs
        self.total_ticks = 0
        """Ticks counted since construction (ticks_per_policy_step per imagined step)."""

    # ------------------------------------------------------------------ contexts
    @staticmethod
    def _context_dataset(contexts, cfg) -> BagClipDataset:
        if isinstance(contexts, BagClipDataset):
            ds = contexts
        else:
            ds = BagClipDataset(contexts, past_frames=cfg.past_frames, horizon=cfg.horizon,
                                size=(cfg.image_height, cfg.image_width), trajectory='plan')
        if ds.past_frames != cfg.past_frames:
            raise ValueError(f'the context dataset has P = {ds.past_frames}, the world model P = {cfg.past_frames}')
        if len(ds) == 0:
            raise ValueError(f'no recorded contexts to start imagined episodes from (skipped bags: {ds.skipped})')
        shape = ds.clip(0)['frames'].shape[1:3]
        if tuple(shape) != (cfg.image_height, cfg.image_width):
            size = (cfg.image_height, cfg.image_width)
            raise ValueError(f"the context frames are {tuple(shape)}, the world model's {size}: build the "
                             'dataset with size=(height, width) of the model')
        return ds

    def _context_frames(self, index: int) -> torch.Tensor:
        """(P+1, 3, h, w) uint8: the context of clip `index`."""
        frames = self.contexts.clip(index)['frames'][:self.model.config.context_frames]  # (P+1, h, w, 3)
        return torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 3, 1, 2)))

    def _draw_context(self) -> int:
        return int(torch.randint(len(self.contexts), (1,), generator=self._context_gen))

    def _view(self, window: torch.Tensor) -> torch.Tensor:
        """The policy's observation of a (..., P_model+1, 3, h, w) window: its last context_length+1 frames."""
        return window[..., -(self.context_length + 1):, :, :, :].cpu().contiguous()

    # ---------------------------------------------------------------------- reset
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start every sub-env's first imagined episode from a drawn context -> obs (N, P+1, 3, h, w) uint8."""
        if seed is not None:
            self._seed = int(seed)
        self._context_gen = torch.Generator().manual_seed(_derived_seed(self._seed, self.rank, 0))
        self._end_gen = torch.Generator().manual_seed(_derived_seed(self._seed, self.rank, 2))
        self._context = [self._draw_context() for _ in range(self.n_envs)]
        window = torch.stack([self._context_frames(k) for k in self._context])
        self._imagination.reset(window, seed=_derived_seed(self._seed, self.rank, 1))
        self._t = [0] * self.n_envs
        self._return = [0.0] * self.n_envs
        self._episode = [0] * self.n_envs
        return self._view(self._imagination.window)

    # ----------------------------------------------------------------------- step
    def _check_bins(self, bins: Any) -> np.ndarray:
        if isinstance(bins, torch.Tensor):
            bins = bins.detach().cpu().numpy()
        arr = np.asarray(bins)
        if arr.shape != (self.n_envs, self.model.config.horizon):
            raise ValueError(f'bins must be ({self.n_envs}, {self.model.config.horizon}), got {arr.shape}')
        return arr

    def _result(self, i: int, terminated: bool) -> EpisodeResult:
        ticks = self._t[i] * self.config.ticks_per_policy_step
        bag, _t = self.contexts.index[self._context[i]]
        return EpisodeResult(scenario=f'imagined:{self.contexts.steps[bag].name}',
                             seed=2 * self._context[i], steps=ticks, route_completion=math.nan,
                             distance_driven=math.nan, infractions=int(terminated),
                             episode_return=float(self._return[i]),
                             end_reason=PREDICTED_TERMINATION if terminated else TIME_LIMIT)

    def step(self, bins: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """One imagined policy step of every sub-env under its (H,) plan; see the module docstring.

        info: ``final_obs`` (N, P+1, 3, h, w) uint8 (the last observation of the episodes that
        ended, zeros elsewhere), ``episode`` (N EpisodeResults or None), ``ticks`` (N,) int64,
        ``route_completion`` (N,) float32 NaN, ``end_reason`` (N strings), ``termination_prob``
        (N,) float32.
        """
        if self._imagination.window is None:
            raise RuntimeError('call reset() before step()')
        bins = self._check_bins(bins)
        waypoints = self.action_space.bins_to_waypoints(bins)   # ValueError on non-integer / out-of-range bins
        traj = torch.as_tensor(np.asarray(waypoints, dtype=np.float32))   # (N, H, 2): the plan
        window, reward, inner = self._imagination.step(traj)
        n = self.n_envs
        reward = reward.float().cpu()
        probs = inner.get('terminations') if self.has_termination_head else None
        prob = probs[:, 0].float().cpu() if probs is not None else torch.full((n,), math.nan)
        if probs is None:
            terminated = torch.zeros(n, dtype=torch.bool)
        elif self.config.termination in ('sample', 'sample_head'):
            p_end = calibrated_probability(prob, self.model.config.loss.termination_pos_weight).float() \
                if self.config.termination == 'sample' else prob
            terminated = torch.rand(n, generator=self._end_gen) < p_end
        else:
            terminated = prob >= self.config.termination_threshold
        final_obs = torch.zeros((n, *self.obs_shape), dtype=torch.uint8)
        truncated = torch.zeros(n, dtype=torch.bool)
        episodes: list[EpisodeResult | None] = [None] * n
        reasons = [''] * n
        for i in range(n):
            self._t[i] += 1
            self._return[i] += float(reward[i])
            truncated[i] = not bool(terminated[i]) and self._t[i] >= self.config.episode_length
            if terminated[i] or truncated[i]:
                final_obs[i] = self._view(window[i])
                episodes[i] = self._result(i, bool(terminated[i]))
                reasons[i] = episodes[i].end_reason
                self._start_episode(i)
        self.total_ticks += n * self.config.ticks_per_policy_step
        info = {'final_obs': final_obs, 'episode': episodes,
                'ticks': torch.full((n,), self.config.ticks_per_policy_step, dtype=torch.int64),
                'route_completion': torch.full((n,), math.nan, dtype=torch.float32),
                'end_reason': reasons, 'termination_prob': prob}
        return self._view(self._imagination.window), reward, terminated, truncated, info

    def _start_episode(self, i: int) -> None:
        """Automatic reset of sub-env i: a newly drawn context in its row of the window."""
        self._context[i] = self._draw_context()
        self._imagination.restart(i, self._context_frames(self._context[i]))
        self._t[i], self._return[i] = 0, 0.0
        self._episode[i] += 1

    # -------------------------------------------------------------- snapshots
    def get_state(self) -> dict[str, Any]:
        """The whole state as tensors and ints (torch.load(weights_only=True) safe): the world
        model's window, the per-sub-env counters, the generators' states."""
        if self._imagination.window is None:
            raise RuntimeError('call reset() before get_state()')
        return {'kind': 'imagination', 'seed': self._seed, 'rank': self.rank, 'n_envs': self.n_envs,
                'n_contexts': len(self.contexts), 'window': self._imagination.window.detach().cpu().clone(),
                't': list(self._t), 'returns': list(self._return), 'contexts': list(self._context),
                'episodes': list(self._episode), 'context_rng': self._context_gen.get_state(),
                'noise_rng': self._imagination.generator.get_state(), 'end_rng': self._end_gen.get_state(),
                **({'latents': self._imagination.latents.detach().cpu().clone()}
                   if self._imagination.latents is not None else {})}

    def set_state(self, state: dict[str, Any]) -> torch.Tensor:
        """Restore :meth:`get_state` -> the current obs. ValueError if the state is another env's."""
        if state.get('kind') != 'imagination':
            raise ValueError(f"not an imagination env state (kind {state.get('kind')!r})")
        if int(state['n_envs']) != self.n_envs or int(state['rank']) != self.rank:
            raise ValueError(f"env state is for n_envs={state['n_envs']}, rank={state['rank']}; this env "
                             f'has n_envs={self.n_envs}, rank={self.rank}')
        if int(state['n_contexts']) != len(self.contexts):
            raise ValueError(f"env state was made with {state['n_contexts']} recorded contexts, this env has "
                             f'{len(self.contexts)}: the same bags are needed to continue exactly')
        window = torch.as_tensor(state['window'])
        want = (self.n_envs, self.model.config.context_frames, *self.obs_shape[1:])
        if tuple(window.shape) != want or window.dtype != torch.uint8:
            raise ValueError(f'env state window is {tuple(window.shape)} {window.dtype}, expected {want} uint8')
        self._seed = int(state['seed'])
        self._imagination.reset(window, seed=0)   # places the window; the generator is restored below
        if self._imagination.latents is not None and state.get('latents') is not None:
            lat = torch.as_tensor(state['latents'])
            if tuple(lat.shape) != tuple(self._imagination.latents.shape):
                raise ValueError(f'env state latents are {tuple(lat.shape)}, expected {tuple(self._imagination.latents.shape)}')
            self._imagination.latents = lat.to(self._imagination.latents.device).clone()
        self._imagination.generator.set_state(state['noise_rng'])
        self._context_gen = torch.Generator()
        self._context_gen.set_state(state['context_rng'])
        self._end_gen = torch.Generator()
        if 'end_rng' in state:   # absent in states written before termination 'sample' existed
            self._end_gen.set_state(state['end_rng'])
        self._t = [int(v) for v in state['t']]
        self._return = [float(v) for v in state['returns']]
        self._context = [int(v) for v in state['contexts']]
        self._episode = [int(v) for v in state['episodes']]
        return self._view(self._imagination.window)

    def close(self) -> None:
        """Nothing to release (the model belongs to the caller); for the protocol's users."""

    def __enter__(self) -> 'ImaginationPolicyEnv':
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
