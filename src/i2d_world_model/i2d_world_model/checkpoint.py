"""World-model checkpoints: one file, written atomically, read with torch.load(weights_only=True).

Payload (a plain dict, nothing but tensors and Python primitives):
    format         'i2d_world_model'
    format_version 1
    kind           'diffdreamer' | 'autoregressive'
    config         WorldModelConfig.to_dict()
    external_state_encoder  bool: the reward head was trained on a state encoder given from outside
    state_dict     the model's tensors
    extra          caller's dict of primitives (training step, metrics, ...)

Compatibility: a checkpoint loads into a model when every config field that shapes or interprets
the weights is equal; the fields in RUNTIME_KEYS (sampler settings, training-only settings) may
differ, and the model keeps its own. `load_state(..., add_guide=True)` also loads a model trained
without the plan-warp guide into one with it (fine-tuning): the stem's new input channels start at
zero, so the widened model first computes exactly what the stored one did.
`load_state(..., add_termination=True)` loads a checkpoint written before the termination head
existed into a model with one (the head keeps its fresh init; train it, e.g. with
`train_world_model --init-from OLD.pt --heads-only`). Loaded on its own (`DiffDreamer.load`), such
a checkpoint gives a model without the head (config.termination_head is False for it).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .config import ConfigError, WorldModelConfig

from i2d_common.atomic import atomic_torch_save

FORMAT = 'i2d_world_model'
FORMAT_VERSION = 1

RUNTIME_KEYS = frozenset({
    'edm.P_mean', 'edm.P_std', 'edm.sigma_min', 'edm.sigma_max', 'edm.rho', 'edm.n_sampling_steps',
    'edm.sampler', 'edm.guidance_scale', 'loss.lambda_dynamics', 'loss.lambda_structure',
    'loss.lambda_reward', 'loss.context_dropout', 'loss.lambda_termination', 'loss.termination_pos_weight',
    'trajectory.dropout', 'unet.dropout', 'future_frames',
})
"""Config fields that do not affect the weights' meaning; they may differ between checkpoint and model
(future_frames: what a latent model is trained and asked for, so a 'rollout' model may start a 'direct' one)."""


class CheckpointError(RuntimeError):
    """The file is not a usable world-model checkpoint, or does not fit the model."""


def _flatten(d: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


def config_differences(a: dict[str, Any], b: dict[str, Any], ignore=RUNTIME_KEYS) -> list[str]:
    """'key: a vs b' for every flattened key that differs (keys in `ignore` skipped)."""
    fa, fb = _flatten(a), _flatten(b)
    diffs = []
    for k in sorted(set(fa) | set(fb)):
        if k in ignore:
            continue
        va, vb = fa.get(k, '<absent>'), fb.get(k, '<absent>')
        if va != vb:
            diffs.append(f'{k}: {va!r} vs {vb!r}')
    return diffs


def save_checkpoint(path: str | os.PathLike, model: nn.Module, kind: str, config: WorldModelConfig,
                    external_state_encoder: bool, extra: dict[str, Any] | None = None) -> Path:
    """Write the checkpoint to a temporary file in the same folder, fsync, then os.replace onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        'format': FORMAT,
        'format_version': FORMAT_VERSION,
        'kind': kind,
        'config': config.to_dict(),
        'external_state_encoder': bool(external_state_encoder),
        'state_dict': {k: v.detach().cpu() for k, v in model.state_dict().items()},
        'extra': dict(extra or {}),
    }
    atomic_torch_save(payload, path)
    return path


def read_checkpoint(path: str | os.PathLike, kind: str, map_location='cpu') -> dict[str, Any]:
    """Read and check a checkpoint file; returns the payload with 'config' as a WorldModelConfig."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'world-model checkpoint not found: {path}')
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated, not a zip/pickle, or holding non-primitive objects
        raise CheckpointError(f'{path} is not a readable checkpoint (corrupt or not written by '
                              f'torch.save): {type(e).__name__}: {e}') from e
    if not isinstance(payload, dict) or payload.get('format') != FORMAT:
        raise CheckpointError(f'{path} is not an {FORMAT} checkpoint')
    if payload.get('format_version') != FORMAT_VERSION:
        raise CheckpointError(f'{path} has format version {payload.get("format_version")!r}; '
                              f'this code reads version {FORMAT_VERSION}')
    if payload.get('kind') != kind:
        raise CheckpointError(f'{path} holds a {payload.get("kind")!r} model, not {kind!r}')
    missing = {'config', 'state_dict', 'external_state_encoder'} - set(payload)
    if missing:
        raise CheckpointError(f'{path} lacks {sorted(missing)}')
    try:
        payload['config'] = WorldModelConfig.from_dict(payload['config'])
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f'{path}: stored config is not valid for this code: {e}') from e
    return payload


def check_encoder(path, payload: dict[str, Any], has_external: bool) -> None:
    """The reward head must be loaded with the same kind of state encoder it was trained with."""
    if payload['external_state_encoder'] and not has_external:
        raise CheckpointError(f'{path}: the reward head was trained on an external state encoder; '
                              'pass the same state_encoder when loading')
    if not payload['external_state_encoder'] and has_external:
        raise CheckpointError(f'{path}: the reward head was trained with the internal fallback encoder; '
                              'load it without a state_encoder')


GUIDE_KEYS = ('plan_warp', 'warp.')
"""Config fields of the plan-warp guide (plan_warp.py), which add_guide loading may add."""
STEM_WEIGHT = 'denoiser.net.stem.weight'
TERMINATION_PREFIX = 'termination_head.'
"""state_dict keys of the termination head (termination_head.py), which add_termination loading may add."""
TERMINATION_FIRST_LAYER = TERMINATION_PREFIX + 'mlp.0.weight'


def _first_version_head(state: dict[str, Any], config: WorldModelConfig) -> bool:
    """The checkpoint's termination head is the first version, which also read the step's
    (Delta X, Delta Y) (state_dim + 2 inputs; dropped for a measured leak, termination_head.py)."""
    w = state.get(TERMINATION_FIRST_LAYER)
    return w is not None and w.dim() == 2 and w.shape[1] == config.reward.state_dim + 2


def load_state(model: nn.Module, path, payload: dict[str, Any], model_config: WorldModelConfig,
               add_guide: bool = False, add_termination: bool = False) -> list[str]:
    """Load the payload's weights into `model` after checking that the configs are compatible.

    add_guide: the checkpoint may lack the plan-warp guide that `model_config` has; its stem is
    zero-padded on the new input channels (they follow the old ones, video_unet.VideoUNet).
    add_termination: the checkpoint may lack the termination head that `model_config` has; the
    model's head keeps its weights. Returns the parts added this way ('plan-warp guide',
    'termination head'), [] when the checkpoint had everything."""
    stored = payload['config']
    state = payload['state_dict']
    widen = add_guide and model_config.plan_warp and not stored.plan_warp
    first_version = stored.termination_head and _first_version_head(state, stored)
    if first_version and not add_termination:
        raise CheckpointError(f'{path} has the first version of the termination head, which also read the '
                              "step's action (a leak, termination_head.py); give it a new one: train_world_model "
                              f'--init-from {path} --heads-only (or load_weights(..., add_termination=True))')
    if first_version:  # dropped: the model's fresh head stands in, as for a checkpoint without one
        state = {k: v for k, v in state.items() if not k.startswith(TERMINATION_PREFIX)}
    new_head = add_termination and model_config.termination_head and (first_version or not stored.termination_head)
    ignore = set(RUNTIME_KEYS)
    if widen:
        ignore |= {k for k in _flatten(model_config.to_dict()) if k.startswith(GUIDE_KEYS)}
    if new_head:
        ignore.add('termination_head')
    diffs = config_differences(stored.to_dict(), model_config.to_dict(), ignore=ignore)
    if diffs:
        raise CheckpointError(f'{path} is incompatible with this model (checkpoint vs model): ' + '; '.join(diffs))
    if widen and STEM_WEIGHT in state:
        old, new = state[STEM_WEIGHT], model.state_dict()[STEM_WEIGHT]
        if old.shape[1] < new.shape[1] and old.shape[0] == new.shape[0] and old.shape[2:] == new.shape[2:]:
            pad = old.new_zeros(old.shape[0], new.shape[1] - old.shape[1], *old.shape[2:])
            state = {**state, STEM_WEIGHT: torch.cat([old, pad], dim=1)}
    if new_head:  # the fresh head's own tensors stand in for the absent ones
        own = model.state_dict()
        state = {**state, **{k: v for k, v in own.items() if k.startswith(TERMINATION_PREFIX) and k not in state}}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f'{path}: weights do not fit the model: {e}') from e
    return [name for name, added in (('plan-warp guide', widen), ('termination head', new_head)) if added]


def stored_kind(path: str | os.PathLike) -> str:
    """The 'kind' of a world-model checkpoint ('diffdreamer', 'autoregressive', 'latent'); CheckpointError
    if the file is not one (FileNotFoundError if absent)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'world-model checkpoint not found: {path}')
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as e:
        raise CheckpointError(f'{path} is not a readable checkpoint (corrupt or not written by '
                              f'torch.save): {type(e).__name__}: {e}') from e
    if not isinstance(payload, dict) or payload.get('format') != FORMAT:
        raise CheckpointError(f'{path} is not an {FORMAT} checkpoint')
    return str(payload.get('kind'))


def model_class(kind: str):
    """The world-model class of a checkpoint kind."""
    from .autoregressive import AutoregressiveWorldModel
    from .latent_world_model import LatentWorldModel
    from .world_model import DiffDreamer
    classes = {c.kind: c for c in (DiffDreamer, AutoregressiveWorldModel, LatentWorldModel)}
    if kind not in classes:
        raise CheckpointError(f'unknown world-model kind {kind!r} (known: {sorted(classes)})')
    return classes[kind]


def load_any(path: str | os.PathLike, state_encoder=None, map_location='cpu'):
    """Load a world-model checkpoint of any kind with its own class (`model_class(stored_kind(path))`)."""
    return model_class(stored_kind(path)).load(path, state_encoder=state_encoder, map_location=map_location)


def model_for_config(config: WorldModelConfig):
    """A fresh (random-init) world model for a config: LatentWorldModel for space 'latent', else DiffDreamer."""
    return model_class('latent' if config.space == 'latent' else 'diffdreamer')(config)


def shipped_model_file(relative: str | os.PathLike) -> Path:
    """A model file shipped with the package (``models/<name>.pt``): the installed share folder's,
    else the source tree's (a plain checkout without the ament index). The path is returned even
    where no file is (the caller reports it)."""
    candidates = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            candidates.append(Path(get_package_share_directory('i2d_world_model')) / relative)
        except PackageNotFoundError:
            pass
    except ImportError:
        pass
    candidates.append(Path(__file__).resolve().parents[1] / relative)
    return next((c for c in candidates if c.is_file()), candidates[0])
