"""Train DiffDreamer on recorded bags (paper III-B, "Training of DiffDreamer").

    python -m i2d_world_model.train_world_model --bags data/bags --preset default --out runs/wm/default
    python -m i2d_world_model.train_world_model --bags data/bags --out runs/wm/default --resume
    torchrun --nproc_per_node 2 -m i2d_world_model.train_world_model --bags data/bags --preset tiny --out ...

Data: `dataset.BagClipDataset` (policy-step clips, per-bag .npz cache), with the clips that end
with an episode's last step (`--episode-ends`) and those that start at an episode's first steps
(`--pad-start`): the termination head's positives. Held-out split by episode
(`--val-episodes`: the last N (bag, episode) pairs in sorted order) or by bag (`--val-bags`).
`--heads-only` trains the reward and termination heads alone (no denoiser call), e.g.
`--init-from OLD.pt --heads-only` to give a model trained before the termination head existed one.

Writes into --out (rank 0 only):
    log.csv             one row per --log-every steps: step, epoch, time, lr, clips/s and every loss term
                        (--resume drops the rows after the checkpoint's step, e.g. a SIGKILLed run's, and
                        TensorBoard the events after it: the resumed run writes them again, exactly)
    tb/                 TensorBoard events (unless --no-tensorboard): every log.csv column, the sample
                        clips' fidelity (fidelity/psnr_db, fidelity/ssim) and the sample picture
                        (samples/context_truth_imagined) at each --eval-every
    samples/step_XXXXXX.png  context | ground truth | imagined, one held-out clip per row
    train_state.pt      resume state: model, optimizer, step, epoch, RNG states, args (atomic write)
    model.pt            DiffDreamer.save checkpoint for the node / evaluation (atomic write)
    loss_curves.png     every loss term over the steps (train_world_model.plot_log), redrawn from the
                        whole log.csv at each --eval-every and at the end
    ranks.json          sha1 of the final parameters on every rank (equal under DDP)
    args.json, data.json

Distributed: under torchrun (WORLD_SIZE > 1) the model is wrapped in DistributedDataParallel (gloo on
CPU, nccl on CUDA), each rank reads its shard of a per-epoch permutation (`EpochSampler`, restartable mid-epoch), rank 0 writes.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import os
import random
import sys
import time
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Sampler

from . import config as C
from .dataset import TRAJECTORY_SOURCES, BagClipDataset
from .autoregressive import AutoregressiveWorldModel
from .latent_world_model import LatentClips, LatentWorldModel
from .termination_head import balanced_pos_weight
from .world_model import DiffDreamer, WorldModelBase

MODELS = {'diffdreamer': DiffDreamer, 'autoregressive': AutoregressiveWorldModel, 'latent': LatentWorldModel}

from i2d_common.atomic import atomic_torch_save, atomic_write, remove_stale_temps
from i2d_common.graceful_stop import GracefulStop, entry_point
from i2d_common.tensorboard_events import add_image, add_scalars, open_writer, purge_from


@dataclass
class Args:
    bags: str = 'data/bags'
    """Folder of bag folders (searched recursively) recorded with record_dataset / drive --record."""
    out: str = 'runs/wm/run'
    """Output folder: log.csv, samples/, train_state.pt, model.pt."""
    preset: str = 'tiny'
    """World-model preset: tiny | default | large | latent | tiny_latent (config.py; the latent ones
    for --model latent)."""
    model: str = 'diffdreamer'
    """diffdreamer (the paper's joint H-frame model) | autoregressive (the one-step baseline of the
    fidelity study, autoregressive.py): same config, same data, same loss terms | latent (one latent
    frame per call, latent_world_model.py; needs --autoencoder for a fresh run)."""
    future_frames: str = 'preset'
    """--model latent: 'rollout' / 'direct' (config.future_frames: frames k > 1 from the imagined ones
    before them, or from the context and the pose at k, trained on offsets 1..H); 'preset' = the preset's."""
    autoencoder: str = ''
    """--model latent: the frame autoencoder (frame_autoencoder.py's autoencoder.pt) whose frozen
    weights the model takes (its config must match the preset's config.latent): needed by a fresh
    run; with --init-from, it replaces the initialising checkpoint's (the warm start of a model
    whose autoencoder was fine-tuned on more looks, docs/results.md)."""
    cache_dir: str = ''
    """Per-bag .npz cache folder ('' = <bags>/.wm_cache)."""
    batch_size: int = 8
    """Clips per optimizer step per process."""
    lr: float = 3e-4
    """AdamW learning rate after warm-up."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    warmup_steps: int = 100
    """Linear learning-rate warm-up steps."""
    grad_clip: float = 1.0
    """Global gradient-norm clip (0 = off)."""
    steps: int = 100_000
    """Stop after this many optimizer steps (in total, counting resumed ones)."""
    max_minutes: float = 0.0
    """Also stop after this many wall minutes of this invocation (0 = no limit)."""
    val_episodes: int = 1
    """Hold out the last N (bag, episode) pairs (sorted) for validation and samples."""
    val_bags: str = ''
    """Comma-separated bag names to hold out instead of episodes (overrides --val-episodes)."""
    val_batches: int = 4
    """Batches of the held-out set per validation."""
    stride: int = 1
    """Policy steps between consecutive clip starts."""
    log_every: int = 10
    """Steps between progress lines and log.csv rows."""
    eval_every: int = 200
    """Steps between validation losses and sample pictures."""
    ckpt_every: int = 200
    """Steps between checkpoints (one is always written at the end)."""
    samples: int = 2
    """Held-out clips drawn in each sample picture."""
    workers: int = 0
    """DataLoader worker processes (clips are indexed from memory; 0 is usually fastest here)."""
    seed: int = 0
    """Seed of the model init, the data order and the noise."""
    device: str = 'auto'
    """'auto' (cuda if available), 'cpu' or 'cuda'."""
    threads: int = 0
    """torch CPU threads per process (0 = leave torch's default)."""
    reward_bias_init: bool = True
    """Fresh runs: start the reward head's output bias at the mean training reward (a policy step
    earns ~11, so from a zero bias the reward term would dominate the loss for thousands of steps)."""
    resume: bool = False
    """Continue from <out>/train_state.pt (model, optimizer, step, RNG)."""
    traj_dropout: float = -1.0
    """Probability of training a clip without its trajectory (what classifier-free guidance,
    edm.guidance_scale > 1, needs); < 0 = the preset's trajectory.dropout."""
    context_dropout: float = -1.0
    """Probability of training a clip with a still past (its context frames all replaced by the
    current one, loss.context_dropout); < 0 = the preset's."""
    init_from: str = ''
    """Fresh runs: start from the weights of this model.pt (same --model and --preset; e.g. to
    fine-tune on new data), with a new optimizer at step 0 ('' = a random init; --resume wins).
    A model without the plan-warp guide may start a --plan-warp run (its new input weights at zero)."""
    plan_warp: str = 'preset'
    """'on' / 'off': give the denoiser the current frame warped to the trajectory's camera poses as
    extra input channels of the future frames (config.plan_warp, plan_warp.py); 'preset' = the
    preset's (default and large: on, tiny: off)."""
    trajectory: str = 'driven'
    """What a clip is conditioned on: 'plan' (the plan of its step t) or 'driven' (the ego's recorded
    path over the horizon, from odom; dataset.py)."""
    episode_ends: bool = True
    """Also train on the clips whose last step is an episode's last (shortened) step: the only clips
    in which an episode ends (the termination head's positives, the collision penalty's rewards)."""
    pad_start: bool = True
    """Also train on the clips that start at an episode's first P steps, the past padded with its
    first frame as SimPolicyEnv pads its windows (the quickest collisions need it)."""
    pad_end: bool = False
    """Also train on the clips whose future runs past a terminated episode's final tick, padded with
    it as an absorbing end (dataset.py): the crashes sooner than H steps after a step, most of a
    learning policy's (half of a random DPA's episodes end within 10 steps)."""
    termination_pos_weight: float = -1.0
    """BCE weight of the terminal steps (loss.termination_pos_weight); <= 0 = the square root of the
    training set's ratio of other steps to terminal ones (on held-out drives it found as many
    terminations as the full ratio, which weighs both classes the same, and raised no false alarm
    against the ratio's 10-16: docs/world_model_training.md)."""
    heads_only: bool = False
    """Train only the reward and termination heads (and the fallback state encoder they share) on the
    recorded frames; the denoiser is neither called nor changed."""
    tensorboard: bool = True
    """Write TensorBoard events to <out>/tb: the log.csv columns, the sample clips' PSNR / SSIM and the
    sample picture (--no-tensorboard: none; ``tensorboard --logdir runs/`` shows them)."""


def parse_args(argv=None) -> Args:
    """argparse over the Args fields; each field's docstring is its help."""
    import ast
    import inspect

    docs: dict[str, str] = {}
    tree = ast.parse(inspect.getsource(Args))
    body = tree.body[0].body
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = b.value.value
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    hints = typing.get_type_hints(Args)
    for f in dataclasses.fields(Args):
        flag = '--' + f.name.replace('_', '-')
        if hints[f.name] is bool:
            p.add_argument(flag, action='store_true' if not f.default else argparse.BooleanOptionalAction,
                           default=f.default, help=docs.get(f.name))
        else:
            p.add_argument(flag, type=hints[f.name], default=f.default, help=docs.get(f.name))
    ns = p.parse_args(argv)
    args = Args(**vars(ns))
    if args.preset not in C.PRESETS:
        p.error(f'--preset must be one of {", ".join(C.PRESETS)}, got {args.preset!r}')
    if args.future_frames not in ('preset', 'rollout', 'direct'):
        p.error(f'--future-frames must be preset, rollout or direct, got {args.future_frames!r}')
    if (args.model == 'latent') != (C.PRESETS[args.preset]().space == 'latent'):
        p.error(f'--model {args.model} does not fit --preset {args.preset} (--model latent takes a latent preset)')
    if args.model not in MODELS:
        p.error(f'--model must be one of {", ".join(MODELS)}, got {args.model!r}')
    if args.plan_warp not in ('preset', 'on', 'off'):
        p.error(f'--plan-warp must be preset, on or off, got {args.plan_warp!r}')
    if args.trajectory not in TRAJECTORY_SOURCES:
        p.error(f'--trajectory must be one of {", ".join(TRAJECTORY_SOURCES)}, got {args.trajectory!r}')
    return args


class LossModule(nn.Module):
    """forward(batch) = model.loss(batch) (heads_only: model.head_loss(batch)), so that
    DistributedDataParallel's hooks see the call."""

    def __init__(self, model: WorldModelBase, heads_only: bool = False):
        super().__init__()
        self.model = model
        self.heads_only = heads_only

    def forward(self, batch):
        return self.model.head_loss(batch) if self.heads_only else self.model.loss(batch)


def plot_log(csv_path: str | os.PathLike, png_path: str | os.PathLike) -> None:
    """Loss curves from log.csv: one panel per loss term, training (and held-out where logged)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    terms = ['loss', 'diffusion', 'dynamics', 'structure', 'reward', 'termination']
    fig, axes = plt.subplots(1, len(terms), figsize=(4 * len(terms), 3.2))
    for ax, term in zip(axes, terms):
        positive = False
        for prefix, style in (('', '-'), ('val_', 'o-')):
            pts = [(int(r['step']), float(r[prefix + term])) for r in rows if r.get(prefix + term)]
            if pts:
                ax.plot(*zip(*pts), style, ms=3, label='held-out' if prefix else 'train')
                positive = positive or any(v > 0 for _, v in pts)
        ax.set_title(term if positive else f'{term} (always 0)')
        ax.set_xlabel('step')
        if positive:  # the autoregressive baseline's dynamics term is 0 throughout (one future frame)
            ax.set_yscale('log')
        ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(png_path, lambda f: fig.savefig(f, dpi=90, format='png'))
    plt.close(fig)


class EpochSampler(Sampler[int]):
    """Shuffled clip indices, a fresh permutation per epoch from (seed, epoch), sharded over ranks.

    Restartable: `set_epoch(e, skip_batches=k)` resumes epoch e after its first k batches, so a run
    resumed from train_state.pt sees exactly the clips the uninterrupted run would have seen. Each
    rank takes every world-th index of the permutation (truncated to a multiple of world), then
    whole batches only (drop_last) unless a rank holds less than one batch.
    """

    def __init__(self, n: int, batch_size: int, world: int = 1, rank: int = 0, seed: int = 0):
        self.n, self.batch_size, self.world, self.rank, self.seed = n, batch_size, world, rank, seed
        self.per_rank = n // world if n >= world else n
        self.drop_last = self.per_rank >= batch_size
        self.epoch, self.skip = 0, 0

    def set_epoch(self, epoch: int, skip_batches: int = 0) -> None:
        self.epoch, self.skip = int(epoch), int(skip_batches)

    def _mine(self) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        perm = torch.randperm(self.n, generator=g)
        if self.n >= self.world:
            perm = perm[:self.per_rank * self.world][self.rank::self.world]
        if self.drop_last:
            perm = perm[:(len(perm) // self.batch_size) * self.batch_size]
        return perm[self.skip * self.batch_size:].tolist()

    def __iter__(self):
        return iter(self._mine())

    def __len__(self) -> int:
        return len(self._mine())


def parameter_digest(model: nn.Module) -> str:
    """sha1 of every parameter's bytes in state_dict order (equal on all DDP ranks after a step)."""
    import hashlib

    h = hashlib.sha1()
    for name, p in model.state_dict().items():
        h.update(name.encode())
        h.update(p.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def rng_state() -> dict:
    """Every RNG the loop draws from, as plain containers and tensors (torch.load(weights_only=True) reads it)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    st = {'python': random.getstate(),
          'numpy': {'name': name, 'keys': torch.from_numpy(keys.astype(np.int64)), 'pos': int(pos),
                    'has_gauss': int(has_gauss), 'cached': float(cached)},
          'torch': torch.get_rng_state()}
    if torch.cuda.is_available():
        st['cuda'] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: dict) -> None:
    version, internal, gauss = st['python']
    random.setstate((version, tuple(internal), gauss))
    n = st['numpy']
    np.random.set_state((n['name'], n['keys'].numpy().astype(np.uint32), n['pos'], n['has_gauss'], n['cached']))
    torch.set_rng_state(st['torch'])
    if 'cuda' in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st['cuda'])


def split_dataset(args: Args, cfg: C.WorldModelConfig, cache_dir) -> tuple[BagClipDataset, BagClipDataset, dict]:
    """(train, held-out, description): held out by bag (--val-bags) or by the last N episodes."""
    common = dict(past_frames=cfg.past_frames, horizon=cfg.horizon, size=(cfg.frame_shape[1], cfg.frame_shape[2]),
                  cache_dir=cache_dir, stride=args.stride, trajectory=args.trajectory,
                  episode_ends=args.episode_ends, pad_start=args.pad_start, pad_end=args.pad_end)
    full = BagClipDataset(args.bags, **common)
    keys = full.episode_keys()
    if not keys:
        hint = ('; with --trajectory driven every clip needs the odom topic in its bag, --trajectory plan does not'
                if args.trajectory == 'driven' else '')
        raise SystemExit(f'train_world_model: no clips in {args.bags} (skipped bags: {full.skipped}){hint}')
    if args.val_bags:
        names = set(args.val_bags.split(','))
        val_keys = {k for k in keys if k[0] in names}
    else:
        val_keys = set(keys[-args.val_episodes:]) if 0 < args.val_episodes < len(keys) else set()
    train_keys = set(keys) - val_keys
    if not val_keys:  # one episode only: validate on the training data, and say so
        val_keys = set(keys)
    train = BagClipDataset(args.bags, episodes=train_keys, **common)
    val = BagClipDataset(args.bags, episodes=val_keys, **common)
    info = {'bags': len(full.steps), 'skipped_bags': full.skipped, 'episodes': len(keys), 'clips': len(full),
            'train_clips': len(train), 'val_clips': len(val),
            'train_terminal_steps': terminal_steps(train), 'val_terminal_steps': terminal_steps(val),
            'val_episodes': [list(k) for k in sorted(val_keys)],
            'val_is_train': not (set(keys) - val_keys) or val_keys == set(keys)}
    return train, val, info


def terminal_steps(ds: BagClipDataset) -> int:
    """(clip, future step) pairs of the dataset whose episode terminated in that step."""
    return ds.terminal_steps()


def sample_picture(model: WorldModelBase, val: BagClipDataset, n: int, path: Path,
                   seed: int = 0) -> tuple[np.ndarray, dict[str, float]]:
    """PNG: per held-out clip one row: the P+1 context frames | H ground-truth frames | H imagined
    -> (the picture (H, W, 3) uint8, the imagined frames' fidelity to the recorded ones: mean
    ``psnr_db`` and ``ssim`` over the clips and steps, evaluate_fidelity's measures)."""
    from PIL import Image

    from .evaluate_fidelity import _per_step as per_step_fidelity

    cfg = model.config
    idx = np.linspace(0, len(val) - 1, num=min(n, len(val))).round().astype(int)
    items = [val[int(i)] for i in idx]
    frames = torch.stack([it['frames'] for it in items])  # (n, F, 3, h, w)
    traj = torch.stack([it['trajectory'] for it in items])
    ctx = frames[:, :cfg.context_frames]
    out = model.imagine(ctx.to(model.device), traj.to(model.device), seed=seed)
    imag = out['frames'].cpu()  # (n, H, 3, h, w)
    _, _, h, w = frames.shape[1:]
    gap = max(2, w // 8)
    scale = max(1, 64 // h)

    def strip(x):  # (k, 3, h, w) -> (h, k*(w+1), 3)
        tiles = [np.pad(f.permute(1, 2, 0).numpy(), ((0, 0), (0, 1), (0, 0)), constant_values=255) for f in x]
        return np.concatenate(tiles, axis=1)

    rows = []
    for k in range(len(items)):
        parts = [strip(ctx[k]), np.full((h, gap, 3), 255, np.uint8), strip(frames[k, cfg.context_frames:]),
                 np.full((h, gap, 3), 255, np.uint8), strip(imag[k])]
        rows.append(np.concatenate(parts, axis=1))
        rows.append(np.full((2, rows[-1].shape[1], 3), 255, np.uint8))
    img = np.concatenate(rows, axis=0)
    img = img.repeat(scale, 0).repeat(scale, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix('.tmp.png')
    Image.fromarray(img).save(tmp)
    os.replace(tmp, path)
    pred = imag.permute(0, 1, 3, 4, 2).numpy()                              # (n, H, h, w, 3)
    real = frames[:, cfg.context_frames:].permute(0, 1, 3, 4, 2).numpy()
    per_step = per_step_fidelity(pred, real)                                # (n, H) each
    fidelity = {'psnr_db': float(np.mean(np.minimum(per_step['psnr'], 100.0))),   # (identical frames: inf)
                'ssim': float(np.mean(per_step['ssim']))}
    return img, fidelity


@torch.no_grad()
def validate(model: WorldModelBase, loader: DataLoader, batches: int, seed: int,
             heads_only: bool = False) -> dict[str, float]:
    """Mean loss terms over the first `batches` held-out batches, with fixed noise (comparable over
    time); heads_only: the heads' terms only (model.head_loss)."""
    sums: dict[str, float] = {}
    n = 0
    was = model.training
    model.eval()
    with torch.random.fork_rng(devices=[model.device] if model.device.type == 'cuda' else []):
        torch.manual_seed(seed)
        for i, batch in enumerate(loader):
            if i >= batches:
                break
            _, logs = model.head_loss(batch) if heads_only else model.loss(batch)
            for k, v in logs.items():
                sums[k] = sums.get(k, 0.0) + v
            n += 1
    model.train(was)
    return {k: v / max(n, 1) for k, v in sums.items()}


def _plot_log_or_say(csv_path: Path, png_path: Path, say) -> None:
    try:
        plot_log(csv_path, png_path)
    except Exception as exc:  # matplotlib missing or an empty log: the CSV is the record
        say(f'no loss_curves.png ({type(exc).__name__}: {exc})')


def _override(cfg, flag: str, section: str, **values):
    """cfg with ``section``'s fields set to ``values`` (floats), validated by the config itself."""
    try:
        part = dataclasses.replace(getattr(cfg, section), **{k: float(v) for k, v in values.items()})
        return dataclasses.replace(cfg, **{section: part})
    except C.ConfigError as exc:
        raise SystemExit(f'train_world_model: {flag}: {exc}') from exc


@entry_point('train_world_model')
def main(argv=None) -> int:
    """Train; Ctrl-C or SIGTERM stops at the end of the current step with a checkpoint (resume with
    --resume) and exit code 130 / 143; a second signal stops at once."""
    args = parse_args(argv)
    with GracefulStop() as stop_request:
        return _train(args, stop_request)


def _take_autoencoder(model, path: str, cfg, say) -> None:
    """The latent model takes the frozen weights of the frame autoencoder at ``path``."""
    from .frame_autoencoder import load_autoencoder
    ae = load_autoencoder(path)
    if ae.cfg != cfg.latent:
        raise SystemExit(f'train_world_model: --autoencoder {path} has config {ae.cfg}, the preset {cfg.latent}')
    model.autoencoder.load_state_dict(ae.state_dict())
    say(f'frame autoencoder from {path} (frozen)')


def _train(args: Args, stop_request) -> int:
    world = int(os.environ.get('WORLD_SIZE', '1'))
    rank = int(os.environ.get('RANK', '0'))
    local_rank = int(os.environ.get('LOCAL_RANK', '0'))
    if args.device == 'auto':
        dev_type = 'cuda' if torch.cuda.is_available() else 'cpu'
    else:
        dev_type = args.device
    if world > 1:
        dist.init_process_group('nccl' if dev_type == 'cuda' else 'gloo')
    device = torch.device(f'cuda:{local_rank}' if dev_type == 'cuda' else 'cpu')
    if dev_type == 'cuda':
        torch.cuda.set_device(device)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    is_main = rank == 0
    out = Path(args.out)
    if is_main:
        out.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out)   # what a killed run's writes left (SIGKILL)
    tb = (open_writer(out, args.tensorboard, '--no-tensorboard', who='train_world_model', fresh=not args.resume)
          if is_main else None)

    def say(msg: str) -> None:
        if is_main:
            print(f'train_world_model: {msg}', flush=True)

    cfg = getattr(C, args.preset)()
    if args.traj_dropout >= 0:
        cfg = _override(cfg, '--traj-dropout', 'trajectory', dropout=args.traj_dropout)
    if args.context_dropout >= 0:
        if args.context_dropout > 0 and args.model != 'diffdreamer':
            raise SystemExit('train_world_model: --context-dropout is implemented for --model diffdreamer only')
        cfg = _override(cfg, '--context-dropout', 'loss', context_dropout=args.context_dropout)
    if args.plan_warp != 'preset':
        cfg = cfg.replace(plan_warp=args.plan_warp == 'on')
    if args.future_frames != 'preset':
        cfg = cfg.replace(future_frames=args.future_frames)
    cache_dir = args.cache_dir or 'auto'
    if world > 1 and not is_main:
        dist.barrier()  # rank 0 fills the cache first
    train, val, info = split_dataset(args, cfg, cache_dir)
    if world > 1 and is_main:
        dist.barrier()
    say(f"data: {info['bags']} bags ({len(info['skipped_bags'])} skipped), {info['episodes']} episodes, "
        f"{info['train_clips']} train / {info['val_clips']} held-out clips"
        + (' (held-out = train: only one episode)' if info['val_is_train'] else ''))
    if len(train) == 0:
        raise SystemExit('train_world_model: no training clips')
    n_terminal, n_pairs = info['train_terminal_steps'], len(train) * cfg.horizon
    if cfg.termination_head:
        if not n_terminal:
            say('WARNING: no episode terminates in the training clips: the termination head sees no positives '
                '(record episodes that end in collisions, keep --episode-ends and --pad-start on)')
        weight = args.termination_pos_weight if args.termination_pos_weight > 0 else \
            math.sqrt(balanced_pos_weight(n_terminal, n_pairs))
        cfg = _override(cfg, '--termination-pos-weight', 'loss', termination_pos_weight=weight)
        say(f'termination head: {n_terminal} terminal of {n_pairs} training steps, pos_weight {weight:.1f}')

    torch.manual_seed(args.seed)  # same init on every rank (DDP also broadcasts rank 0's)
    model = MODELS[args.model](cfg).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    if args.heads_only:
        head_params = {id(p) for m in (model.reward_head, model.termination_head) if m is not None
                       for p in m.parameters()}
        for p in model.parameters():
            p.requires_grad_(id(p) in head_params)
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trainable, lr=args.lr, weight_decay=args.weight_decay)
    fresh_termination_head = True
    step, epoch, epoch_pos = 0, 0, 0
    state_path, model_path = out / 'train_state.pt', out / 'model.pt'
    if args.resume:
        if not state_path.exists():
            raise SystemExit(f'train_world_model: --resume but {state_path} does not exist')
        st = torch.load(state_path, map_location=device, weights_only=True)
        saved = st.get('args', {})
        for key in ('model', 'preset', 'heads_only'):
            if saved.get(key, getattr(Args, key)) != getattr(args, key):
                raise SystemExit(f'train_world_model: {state_path} was trained with --{key} {saved.get(key)!r}, '
                                 f'not {getattr(args, key)!r}')
        first = st['model'].get('termination_head.mlp.0.weight')
        if model.termination_head is not None and (
                not any(k.startswith('termination_head.') for k in st['model'])
                or (first is not None and first.shape[1] == cfg.reward.state_dim + 2)):
            raise SystemExit(f'train_world_model: {state_path} was written before the termination head existed '
                             "(or with its first version, which also read the step's action); continue from its "
                             f'weights with --init-from {model_path} (a new optimizer, the head starting fresh) '
                             'instead of --resume')
        try:
            model.load_state_dict(st['model'])
        except RuntimeError as exc:  # e.g. the preset's plan_warp changed since, or --plan-warp differs
            raise SystemExit(f'train_world_model: {state_path} does not fit this model (was it trained with '
                             f'another --plan-warp?): {str(exc).splitlines()[0]}') from exc
        opt.load_state_dict(st['optimizer'])
        step, epoch, epoch_pos = int(st['step']), int(st['epoch']), int(st.get('epoch_pos', 0))
        set_rng_state(st['rng'][rank] if isinstance(st['rng'], list) and rank < len(st['rng']) else st['rng'][0])
        say(f'resumed from {state_path} at step {step}')
        purge_from(tb, step + 1)   # TensorBoard drops what a killed run logged after the checkpoint
    elif args.init_from:
        from .checkpoint import CheckpointError
        try:
            model.load_weights(args.init_from, map_location=device, add_guide=True, add_termination=True)
        except (CheckpointError, OSError) as exc:
            raise SystemExit(f'train_world_model: --init-from: {exc}') from exc
        added = model.parts_added_on_load
        fresh_termination_head = 'termination head' in added
        say(f'weights initialised from {args.init_from}' + (f' (new: {", ".join(added)})' if added else ''))
        if args.model == 'latent' and args.autoencoder:
            _take_autoencoder(model, args.autoencoder, cfg, say)
        torch.manual_seed(args.seed + 1000 * rank)
    else:
        if args.model == 'latent':
            if not args.autoencoder:
                raise SystemExit('train_world_model: --model latent needs --autoencoder (frame_autoencoder.py) '
                                 'for a fresh run')
            _take_autoencoder(model, args.autoencoder, cfg, say)
        if args.reward_bias_init:
            r_mean = float(np.mean([train.steps[b].rewards[t:t + cfg.horizon] for b, t in train.index]))
            last = [m for m in model.reward_head.mlp.modules() if isinstance(m, nn.Linear)][-1]
            with torch.no_grad():
                last.bias.fill_(r_mean)
            say(f'reward head bias initialised to the mean training reward {r_mean:.3f}')
        torch.manual_seed(args.seed + 1000 * rank)  # different noise per rank
    if not args.resume and fresh_termination_head and model.termination_head is not None and 0 < n_terminal < n_pairs:
        # the logit a constant prediction would settle at under the weighted loss: log(w p / (1 - p))
        p_term = n_terminal / n_pairs
        with torch.no_grad():
            model.termination_head.output_bias.fill_(math.log(cfg.loss.termination_pos_weight * p_term / (1 - p_term)))
    net: nn.Module = LossModule(model, heads_only=args.heads_only)
    if world > 1:
        net = nn.parallel.DistributedDataParallel(net, device_ids=[local_rank] if dev_type == 'cuda' else None)

    if isinstance(model, LatentWorldModel):   # every recorded frame encoded once (the autoencoder is frozen)
        t_enc = time.monotonic()
        train, val = LatentClips(train, model), LatentClips(val, model)
        say(f'latents of the recorded frames encoded in {time.monotonic() - t_enc:.1f} s')
    sampler = EpochSampler(len(train), args.batch_size, world, rank, args.seed)
    sampler.set_epoch(epoch, skip_batches=epoch_pos)
    loader = DataLoader(train, batch_size=args.batch_size, sampler=sampler, drop_last=sampler.drop_last,
                        num_workers=args.workers, generator=torch.Generator().manual_seed(args.seed + rank),
                        persistent_workers=False)
    val_loader = DataLoader(val, batch_size=args.batch_size, shuffle=False)

    if is_main:
        (out / 'args.json').write_text(json.dumps(dataclasses.asdict(args), indent=1))
        (out / 'data.json').write_text(json.dumps(info, indent=1))
    say(f'preset {args.preset}: {n_params / 1e6:.2f} M parameters'
        + (f' ({sum(p.numel() for p in trainable) / 1e6:.3f} M trained: --heads-only)' if args.heads_only else '')
        + f', device {device}, world size {world}, batch {args.batch_size} x {world}')

    csv_path = out / 'log.csv'
    csv_file = writer = None
    fields = ['step', 'epoch', 'time_s', 'lr', 'clips_per_s', 'data_s', 'step_s', 'loss', 'diffusion', 'dynamics',
              'structure', 'reward', 'termination', 'sigma', 'grad_norm', 'val_loss', 'val_diffusion', 'val_dynamics',
              'val_structure', 'val_reward', 'val_termination']
    if is_main:
        new = not (args.resume and csv_path.exists())
        if not new:   # a killed run's rows after its checkpoint go (this run writes them again), whole rows only
            with open(csv_path, newline='') as f:
                kept = [r for r in csv.DictReader(f) if None not in r.values() and r['step'].isdigit()
                        and int(r['step']) <= step]
            text = io.StringIO()
            keep = csv.DictWriter(text, fieldnames=fields, extrasaction='ignore')
            keep.writeheader()
            keep.writerows(kept)
            atomic_write(csv_path, lambda f: f.write(text.getvalue().encode()))
        csv_file = open(csv_path, 'w' if new else 'a', newline='')
        writer = csv.DictWriter(csv_file, fieldnames=fields, extrasaction='ignore')
        if new:
            writer.writeheader()

    def save_state() -> None:
        rngs = [None] * world
        if world > 1:
            dist.all_gather_object(rngs, rng_state())
        else:
            rngs = [rng_state()]
        if is_main:
            atomic_torch_save({'model': model.state_dict(), 'optimizer': opt.state_dict(), 'step': step,
                               'epoch': epoch, 'epoch_pos': epoch_pos, 'rng': rngs, 'args': dataclasses.asdict(args),
                               'config': cfg.to_dict()}, state_path)
            model.save(model_path, extra={'step': step, 'preset': args.preset, 'trajectory': args.trajectory})

    t_start = time.monotonic()
    start_step = step
    window_clips, window_t0, window_data = 0, time.monotonic(), 0.0
    stop = False
    model.train()
    while not stop:
        t_data = time.monotonic()
        for batch in loader:
            data_s = time.monotonic() - t_data
            t_step = time.monotonic()
            lr = args.lr * min(1.0, (step + 1) / max(1, args.warmup_steps))
            for g in opt.param_groups:
                g['lr'] = lr
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            loss, logs = net(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = nn.utils.clip_grad_norm_(trainable, args.grad_clip if args.grad_clip > 0 else float('inf'))
            opt.step()
            step += 1
            epoch_pos += 1
            step_s = time.monotonic() - t_step
            window_clips += batch['frames'].shape[0] * world
            window_data += data_s
            elapsed = time.monotonic() - t_start
            done = (step >= args.steps or (args.max_minutes > 0 and elapsed >= args.max_minutes * 60)
                    or stop_request.requested)
            if world > 1:  # every rank stops together (the wall-clock test may differ by rank)
                flag = torch.tensor([float(done)], device=device)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                done = bool(flag.item())
            row = None
            if step % args.log_every == 0 or done or step == start_step + 1:
                dt = time.monotonic() - window_t0
                cps = window_clips / max(dt, 1e-9)
                rate = (step - start_step) / max(elapsed, 1e-9)
                left = [args.steps - step]
                if args.max_minutes > 0:
                    left.append((args.max_minutes * 60 - elapsed) * rate)
                eta = max(0.0, min(left)) / max(rate, 1e-9)
                row = {'step': step, 'epoch': epoch, 'time_s': round(elapsed, 2), 'lr': lr, 'clips_per_s': round(cps, 2),
                       'data_s': round(data_s, 4), 'step_s': round(step_s, 4), 'grad_norm': float(gn), **logs}
                say(f"step {step} loss {logs['loss']:.4f} (diff {logs['diffusion']:.4f} dyn {logs['dynamics']:.4f} "
                    f"struct {logs['structure']:.4f} rew {logs['reward']:.3f} term {logs['termination']:.3f}) {cps:.1f} clips/s "
                    f"(data {window_data / max(dt, 1e-9) * 100:.0f}%) ETA {eta / 60:.1f} min")
                window_clips, window_t0, window_data = 0, time.monotonic(), 0.0
            if is_main and (step % args.eval_every == 0 or done):
                v = validate(model, val_loader, args.val_batches, args.seed, heads_only=args.heads_only)
                row = row or {'step': step, 'epoch': epoch, 'time_s': round(elapsed, 2), 'lr': lr}
                row.update({f'val_{k}': x for k, x in v.items() if f'val_{k}' in fields})
                picture, fidelity = sample_picture(model, val, args.samples, out / 'samples' / f'step_{step:06d}.png',
                                                   seed=args.seed)
                add_scalars(tb, fidelity, step, prefix='fidelity/')
                add_image(tb, 'samples/context_truth_imagined', picture, step)
                say(f"step {step} held-out loss {v.get('loss', float('nan')):.4f}; sample samples/step_{step:06d}.png "
                    f"(PSNR {fidelity['psnr_db']:.1f} dB, SSIM {fidelity['ssim']:.3f})")
            if is_main and row is not None:
                writer.writerow(row)
                csv_file.flush()
                add_scalars(tb, row, step, skip=('step', 'epoch'))
                if 'val_loss' in row and not done:   # the curves so far (the last ones at the end)
                    _plot_log_or_say(csv_path, out / 'loss_curves.png', say)
            if step % args.ckpt_every == 0 or done:
                save_state()
            if done:
                stop = True
                break
            t_data = time.monotonic()
        else:
            epoch, epoch_pos = epoch + 1, 0
            sampler.set_epoch(epoch)
    if stop_request.requested:
        say(f'stopped on {stop_request.name} at step {step}; continue with --resume')
    say(f'done at step {step} ({(time.monotonic() - t_start) / 60:.1f} min); checkpoint {model_path}')
    digest = parameter_digest(model)
    digests = [None] * world
    if world > 1:
        dist.all_gather_object(digests, digest)
    else:
        digests = [digest]
    if is_main:
        (out / 'ranks.json').write_text(json.dumps({'step': step, 'parameter_sha1': digests}, indent=1))
        if world > 1:
            say('parameters identical on all ranks' if len(set(digests)) == 1 else
                f'WARNING: parameters differ between ranks: {digests}')
    if is_main:
        csv_file.close()
        _plot_log_or_say(csv_path, out / 'loss_curves.png', say)
        if tb is not None:
            tb.close()
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return 0


if __name__ == '__main__':
    sys.exit(main())
