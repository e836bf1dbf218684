"""The yardstick: every planner on the same evaluation starts, the paper's Table I (``docs/evaluation.md``).

    evaluate --planner dpa --planner dpa:runs/dpa/x/checkpoint.pt:eta=1 --planner keep --planner rule \\
        --scenarios paper --seeds 1 2 3 --episodes 4 --out runs/eval/NAME [--pictures 1] [--video]

Each planner drives each scenario x each evaluation seed x ``--episodes`` episodes in the
simulator core (:class:`~i2d_policy.policy_env.SimPolicyEnv`: the stack's PID follower over 10
ticks per policy step, ``--envs`` parallel sub-envs), on the evaluation split (odd episode seeds:
no trainer ever drives these starts). The starts of a (scenario, seed) cell are a function of the
seed, ``--episodes`` and ``--envs`` only, so every planner sees the same ones.

Planner specs (``--planner``, repeatable; ``[...]`` optional; ``name=LABEL`` renames any row):

- ``dpa[:PATH][:eta=E][:noise=S]``: a DPA checkpoint (default the shipped ``models/dpa_default.pt``),
  DDIM eta E (default: the checkpoint's recommendation, ``export_actor --eta``, else 0), its
  sampler noise seeded by the evaluation seed and scaled by
  S (default 1; ``eta=1:noise=0`` is the greedy policy: the mode of every step of the chain PPO
  trains, from x = 0); ``samples=N``: N plans per state and the per-waypoint majority bin (the
  empirical mode of the policy, ``DiffusionPolicyActor.predict_mode``); the camera
  runs at the checkpoint's frame size.
- ``sb3:PATH``: a stable-baselines3 model through :func:`i2d_policy.sb3_baselines.sb3_plan`.
- ``keep``: ΔY = 0 at every step (keep the heading; no lane change).
- ``rule``: the privileged rule-based planner (reads the simulator's ground truth).
- ``oracle[:key=value...]``: the privileged oracle (:func:`i2d_policy.oracle_planner.oracle_plans`,
  the options are passed to it).

Outputs in ``--out``: ``table.md`` / ``table.csv`` (rows = planners, pooled over scenarios and
seeds, with the spread over seeds), ``per_scenario.md`` / ``.csv``, ``episodes.json`` (every
episode, rewritten after each cell), ``<planner>.png`` (RC and return per scenario) and
``comparison.png``; with ``--pictures K`` ``pictures/<planner>/<scenario>_s<seed>_e<k>.png``
top-down pictures of the first K episodes per (planner, scenario), made by re-playing the recorded
plans (the simulator is deterministic; a replay that does not reproduce the episode's metrics is
reported); with ``--video`` an animated GIF of the same episodes' camera frames with the plans.
"""
from __future__ import annotations

import argparse
import dataclasses
import csv
import io
import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from i2d_common.atomic import atomic_write
from i2d_common.graceful_stop import entry_point, run_child
from i2d_sim_bridge.metrics import EpisodeResult, summarize
from i2d_sim_bridge.scenarios import PAPER_SCENARIOS, get_scenario

from .actions import DEFAULT_ACTION_SPACE, ActionSpace
from .evaluate_policy import PlanFn, dpa_plan, keep_plan, rule_plans, run_episodes
from .policy_env import SimEnvConfig, episode_schedule

__all__ = ['PlannerSpec', 'Planner', 'parse_planner', 'build_planner', 'CellEpisode', 'run_cell', 'replay_episode',
           'pooled_rows', 'per_scenario_rows', 'evaluate', 'main', 'default_checkpoint']

PRIVILEGED_SIZE = (32, 32)
"""(h, w) camera of the planners that do not look at frames (rule, oracle, keep): rendering does
not change the simulation, so their results do not depend on it."""

KINDS = ('dpa', 'sb3', 'keep', 'rule', 'oracle')


# ----------------------------------------------------------------------------------- planners
@dataclass
class PlannerSpec:
    """A parsed ``--planner`` argument."""

    kind: str
    path: str | None = None
    options: dict[str, Any] = field(default_factory=dict)
    text: str = ''


def _value(text: str) -> Any:
    low = text.lower()
    if low in ('true', 'false'):
        return low == 'true'
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def parse_planner(text: str) -> PlannerSpec:
    """``KIND[:PATH][:key=value...]`` -> PlannerSpec (ValueError with the accepted forms)."""
    kind, _, rest = text.partition(':')
    kind = kind.strip().lower()
    if kind not in KINDS:
        raise ValueError(f'unknown planner {text!r}: use dpa[:PATH][:eta=E], sb3:PATH, keep, rule or '
                         'oracle[:key=value...] (any of them also takes :name=LABEL)')
    path, options = None, {}
    for part in (rest.split(':') if rest else []):
        if not part:
            continue
        if '=' in part and re.fullmatch(r'[A-Za-z_][A-Za-z0-9_]*=.*', part):
            k, v = part.split('=', 1)
            options[k] = _value(v)
        elif path is None:
            path = part
        else:
            raise ValueError(f'planner {text!r}: more than one path ({path!r}, {part!r})')
    if kind == 'sb3' and path is None:
        raise ValueError(f'planner {text!r}: sb3 needs a model path (sb3:PATH)')
    if kind in ('keep', 'rule') and (path is not None or set(options) - {'name'}):
        raise ValueError(f'planner {text!r}: {kind} takes no path and no options but name=')
    if kind == 'dpa' and set(options) - {'eta', 'noise', 'samples', 'name'}:
        raise ValueError(f'planner {text!r}: dpa takes eta=, noise=, samples= and name= only')
    if kind == 'sb3' and set(options) - {'name'}:
        raise ValueError(f'planner {text!r}: sb3 takes name= only')
    if kind == 'oracle' and path is not None:
        raise ValueError(f'planner {text!r}: oracle takes key=value options, not a path')
    return PlannerSpec(kind, path, options, text)


def default_checkpoint() -> Path:
    """The shipped DPA checkpoint: the installed share folder, else the source tree's ``models/``."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory('i2d_policy')) / 'models' / 'dpa_default.pt')
    except Exception:   # no ament index (plain source checkout): fall back to the source tree
        pass
    candidates.append(Path(__file__).resolve().parents[1] / 'models' / 'dpa_default.pt')
    for c in candidates:
        if c.is_file():
            return c
    return candidates[-1]


@dataclass
class Planner:
    """A planner ready to run: how to make its PlanFn for one (scenario, seed) cell, and what it needs."""

    label: str
    kind: str
    image_size: tuple[int, int]
    """(h, w) of the camera frames it takes."""
    context_length: int
    """P: observations hold P+1 frames."""
    make: Callable[[int, int, list[int]], tuple[PlanFn, Callable[[int], None] | None]]
    """(n_envs, eval seed, episodes per sub-env) -> (plan_fn, on_reset or None): fresh state for every cell."""
    privileged: bool = False
    action_space: ActionSpace = DEFAULT_ACTION_SPACE
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def slug(self) -> str:
        return re.sub(r'[^A-Za-z0-9.-]+', '_', self.label).strip('_') or self.kind


def _import_optional(module: str, name: str, kind: str) -> Any:
    import importlib
    try:
        mod = importlib.import_module(f'i2d_policy.{module}')
    except ImportError as exc:
        raise ValueError(f'planner {kind} needs i2d_policy.{module} ({name}), which does not import here: '
                         f'{exc}') from exc
    if not hasattr(mod, name):
        raise ValueError(f'planner {kind}: i2d_policy.{module} has no {name}()')
    return getattr(mod, name)


def build_planner(spec: PlannerSpec, device: str = 'cpu') -> Planner:
    """Load what the spec names (checkpoint, model) -> a Planner; ValueError with the reason."""
    name = spec.options.get('name')
    if spec.kind == 'keep':
        return Planner(str(name or 'keep'), 'keep', PRIVILEGED_SIZE, 0, lambda n, seed, quota: (keep_plan(), None))
    if spec.kind == 'rule':
        return Planner(str(name or 'rule (privileged)'), 'rule', PRIVILEGED_SIZE, 0,
                       lambda n, seed, quota: rule_plans(n), privileged=True)
    if spec.kind == 'oracle':
        oracle_plans = _import_optional('oracle_planner', 'oracle_plans', 'oracle')
        kw = {k: v for k, v in spec.options.items() if k != 'name'}
        extra = ''.join(f' {k}={v}' for k, v in kw.items())
        try:
            oracle_plans(1, **kw)   # bad options fail here, not in the middle of the run
        except TypeError as exc:
            raise ValueError(f'planner {spec.text!r}: {exc}') from exc

        def make_oracle(n: int, seed: int, quota: list[int]):
            try:   # the quota lets the oracle drive the discarded extra episodes cheaply
                return tuple(oracle_plans(n, episodes_per_env=quota, **kw))
            except TypeError:
                return tuple(oracle_plans(n, **kw))
        return Planner(str(name or f'oracle (privileged){extra}'), 'oracle', PRIVILEGED_SIZE, 0, make_oracle,
                       privileged=True, info={'options': kw})
    if spec.kind == 'sb3':
        sb3_plan = _import_optional('sb3_baselines', 'sb3_plan', 'sb3')
        path = Path(spec.path)
        if not path.exists():
            raise ValueError(f'planner {spec.text!r}: no model at {path}')
        try:
            plan, p, size = sb3_plan(str(path))
        except (FileNotFoundError, ValueError) as exc:
            raise ValueError(f'planner {spec.text!r}: {exc}') from exc
        stem = path.parent.name if path.is_file() and path.stem == 'checkpoint' else path.stem
        return Planner(str(name or f'sb3 {stem}'), 'sb3', (int(size[0]), int(size[1])), int(p),
                       lambda n, seed, quota: (plan, None), info={'path': str(path)})
    # dpa
    from .dpa import DiffusionPolicyActor

    path = Path(spec.path) if spec.path else default_checkpoint()
    noise = float(spec.options.get('noise', 1.0))
    samples = int(spec.options.get('samples', 1))
    try:
        actor = DiffusionPolicyActor.from_checkpoint(path, map_location=device)
        recommended = DiffusionPolicyActor.checkpoint_eta(path)
    except (FileNotFoundError, ValueError) as exc:
        raise ValueError(f'planner {spec.text!r}: {exc}') from exc
    eta = float(spec.options['eta']) if 'eta' in spec.options else (recommended or 0.0)
    actor.eval()
    enc = actor.cfg.encoder
    stem = 'shipped' if spec.path is None else (path.parent.name if path.stem == 'checkpoint' else path.stem)
    label = (f'dpa {stem} eta={eta:g}' + ('' if noise == 1.0 else f' noise={noise:g}')
             + ('' if samples == 1 else f' mode of {samples}'))
    return Planner(str(name or label), 'dpa', (int(enc.image_size[0]), int(enc.image_size[1])),
                   int(enc.context_length), lambda n, seed, quota: (dpa_plan(actor, eta, seed, noise, samples), None),
                   action_space=actor.action_space, info={'path': str(path), 'eta': eta, 'noise': noise,
                                                          'samples': samples})


def unique_labels(planners: list[Planner]) -> None:
    seen: dict[str, int] = {}
    for p in planners:
        base = p.label
        if base in seen:
            seen[base] += 1
            p.label = f'{base} #{seen[base]}'
        else:
            seen[base] = 1


# ------------------------------------------------------------------------------------ episodes
@dataclass
class CellEpisode:
    """One evaluation episode: where it comes from, its metrics and the plans that drove it."""

    planner: str
    scenario: str
    eval_seed: int
    sub_env: int
    index: int
    """Episode index in its sub-env's schedule."""
    result: EpisodeResult
    plans: list[list[int]]
    """The (H,) bins of every policy step of the episode."""

    def as_dict(self) -> dict[str, Any]:
        return {'planner': self.planner, 'scenario': self.scenario, 'eval_seed': self.eval_seed,
                'episode_seed': self.result.seed, 'sub_env': self.sub_env, 'episode_index': self.index,
                'end_reason': self.result.end_reason, 'policy_steps': len(self.plans),
                'metrics': self.result.as_dict()}


def cell_layout(episodes: int, n_envs: int) -> list[tuple[int, int]]:
    """(sub-env, episode index) of each episode of a cell, in :func:`run_episodes`' result order."""
    n = max(1, min(n_envs, episodes))
    quota = [episodes // n + (1 if i < episodes % n else 0) for i in range(n)]
    return [(i, j) for i in range(n) for j in range(quota[i])]


def cell_seeds(eval_seed: int, episodes: int, n_envs: int) -> list[int]:
    """The episode seeds of a (scenario, eval seed) cell (odd: the evaluation split)."""
    return [episode_schedule(eval_seed, 0, i, j, 1, 'eval')[1] for i, j in cell_layout(episodes, n_envs)]


def env_config(scenario: str, image_size: tuple[int, int]) -> SimEnvConfig:
    return SimEnvConfig.with_camera(int(image_size[0]), int(image_size[1]), scenarios=(scenario,))


def run_cell(planner: Planner, scenario: str, eval_seed: int, episodes: int,
             n_envs: int) -> tuple[list[CellEpisode], int]:
    """Play one (planner, scenario, seed) cell -> (its episodes, policy steps executed incl. idle sub-envs)."""
    n = max(1, min(n_envs, episodes))
    quota = [episodes // n + (1 if i < episodes % n else 0) for i in range(n)]
    plan, reset = planner.make(n, eval_seed, quota)
    current: list[list[list[int]]] = [[] for _ in range(n)]
    done: list[list[list[list[int]]]] = [[] for _ in range(n)]
    started = [False] * n
    calls = [0]

    def on_reset(i: int) -> None:
        if started[i]:
            done[i].append(current[i])
        started[i] = True
        current[i] = []
        if reset is not None:
            reset(i)

    def traced(obs: torch.Tensor, env: Any) -> np.ndarray:
        bins = np.asarray(plan(obs, env))
        calls[0] += 1
        for i in range(n):
            current[i].append([int(b) for b in bins[i]])
        return bins

    results = run_episodes(traced, env_config(scenario, planner.image_size), episodes, seed=eval_seed, n_envs=n,
                           context_length=planner.context_length, action_space=planner.action_space,
                           on_reset=on_reset, split='eval')
    layout = cell_layout(episodes, n)
    if len(results) != len(layout):
        raise RuntimeError(f'expected {len(layout)} episodes, got {len(results)}')
    out = []
    for (i, j), res in zip(layout, results):
        expected = episode_schedule(eval_seed, 0, i, j, 1, 'eval')[1]
        if res.seed != expected:
            raise RuntimeError(f'episode seed {res.seed} where the schedule says {expected}: '
                               'run_episodes changed its order')
        out.append(CellEpisode(planner.label, scenario, int(eval_seed), i, j, res, done[i][j]))
    return out, calls[0] * n


def run_cell_ros(planner: Planner, scenario: str, eval_seed: int, episodes: int,
                 n_envs: int, timeout: float = 3600.0) -> tuple[list[CellEpisode], int]:
    """The same cell through the ROS graph (``--ros``): ``drive`` starts sim_bridge, the planner
    node and pid_follower as processes in lockstep and drives the cell's episode seeds (the ones
    :func:`run_cell` plays, in the same order). Lockstep is deterministic, so for planners whose
    plans depend only on what they observe (``rule``) the episodes equal the core's; a DPA's
    sampler noise is drawn by the node from its own generator, so its episodes are the same starts
    with other noise. Plans are not recorded here (no pictures)."""
    import tempfile

    if planner.kind not in ('rule', 'dpa'):
        raise ValueError(f'--ros runs the planners the graph has nodes for (rule, dpa), not {planner.label!r}')
    if planner.kind == 'dpa' and (planner.info.get('noise', 1.0) != 1.0 or planner.info.get('samples', 1) != 1):
        raise ValueError(f'--ros: the dpa_policy node takes eta only, not noise= / samples= ({planner.label!r})')
    n = max(1, min(n_envs, episodes))
    layout = cell_layout(episodes, n)
    seeds = [episode_schedule(eval_seed, 0, i, j, 1, 'eval')[1] for i, j in layout]
    with tempfile.TemporaryDirectory(prefix='i2d-eval-ros-') as tmp:
        cmd = [sys.executable, '-m', 'i2d_bringup.drive', '--planner', planner.kind, '--scenario', scenario,
               '--episode-seeds', *map(str, seeds), '--quiet', '--no-plot', '--run-dir', tmp]
        if planner.kind == 'dpa':
            cmd += ['--checkpoint', str(planner.info['path']), '--eta', str(planner.info.get('eta', 0.0))]
        from i2d_common.dds import free_domain_id, ros_environment

        cmd += ['--domain-id', str(free_domain_id())]
        # a stop (Ctrl-C / SIGTERM) or the timeout reaches drive as one signal: it stops its nodes
        proc = run_child(cmd, capture_output=True, text=True, timeout=timeout, env=ros_environment())
        metrics = Path(tmp) / 'metrics.json'
        if proc.returncode != 0 or not metrics.is_file():
            raise RuntimeError(f'--ros: drive exited {proc.returncode} for {planner.label} {scenario} seed '
                               f'{eval_seed}:\n{(proc.stdout + proc.stderr)[-2000:]}')
        rows = json.loads(metrics.read_text())['episodes']
    names = {f.name for f in dataclasses.fields(EpisodeResult)}
    results = [EpisodeResult(**{k: v for k, v in r.items() if k in names}) for r in rows]
    if [r.seed for r in results] != seeds:
        raise RuntimeError(f'--ros: drive played episode seeds {[r.seed for r in results]}, expected {seeds}')
    out = [CellEpisode(planner.label, scenario, int(eval_seed), i, j, res, [])
           for (i, j), res in zip(layout, results)]
    return out, sum(r.steps for r in results) // 10


def replay_episode(scenario: str, episode_seed: int, plans: Sequence[Sequence[int]],
                   image_size: tuple[int, int] = (32, 32), action_space: ActionSpace = DEFAULT_ACTION_SPACE,
                   frames: bool = False, **meta: Any):
    """Re-play an episode from its start and plans, exactly as SimPolicyEnv executes a plan.

    Returns (trace, result, frames): the :class:`~i2d_sim_bridge.topdown.EpisodeTrace` (ego pose
    every tick, traffic every policy step), the EpisodeResult of the replay (equal to the
    recorded one when the simulator is deterministic) and, with ``frames``, the camera frame each
    plan was made on (the newest frame of its observation), else [].
    """
    from i2d_control.path_tracking import PathFollower
    from i2d_sim_bridge.driving_env import DrivingEnv
    from i2d_sim_bridge.topdown import EpisodeTrace

    cfg = env_config(scenario, image_size)
    env = DrivingEnv(cfg.sim, scenario)
    try:
        follower = PathFollower(cfg.follower)
        frame, status = env.reset(scenario, seed=int(episode_seed))
        follower.reset()
        trace = EpisodeTrace.start(env, **meta)
        shots = [frame] if frames else []
        dt, ticks = cfg.sim.dt, cfg.sim.ticks_per_policy_step
        for bins in plans:
            if env.ended:
                break
            dy = action_space.bins_to_dy(np.asarray(bins, dtype=np.int64))
            points = action_space.dy_to_waypoints(dy)
            e = env.ego
            pose_at_plan = (e.x, e.y, e.yaw)
            for k in range(ticks):
                e = env.ego
                speed_cmd, yaw_rate_cmd = follower.follow_plan(points, pose_at_plan, (e.x, e.y, e.yaw), e.speed, dt)
                _, status = env.step(speed_cmd, yaw_rate_cmd, float(dy[0]), render=False)
                ended = status.terminated or status.truncated
                trace.record(env, traffic=ended or k == ticks - 1)
                if ended:
                    break
            if frames and not env.ended:
                shots.append(env.render())
        trace.finish(status)
        return trace, EpisodeResult.from_status(status, seed=int(episode_seed)), shots
    finally:
        env.close()


def same_result(a: EpisodeResult, b: EpisodeResult) -> bool:
    return (a.steps == b.steps and a.end_reason == b.end_reason and a.infractions == b.infractions
            and math.isclose(a.episode_return, b.episode_return, rel_tol=0, abs_tol=1e-9)
            and math.isclose(a.route_completion, b.route_completion, rel_tol=0, abs_tol=1e-12))


# ------------------------------------------------------------------------------------- video
def plan_frames(frames: Sequence[np.ndarray], plans: Sequence[Sequence[int]], image_size: tuple[int, int],
                action_space: ActionSpace = DEFAULT_ACTION_SPACE, height: int = 256) -> list[Any]:
    """The camera frames (h, w, 3) uint8, scaled to about ``height`` pixels, each with its step's
    plan (ΔY bins) drawn on it (:func:`i2d_sim_bridge.plan_overlay.draw_plan`) -> RGB PIL images (PIL needed)."""
    from i2d_sim_bridge.plan_overlay import camera_for, draw_plan, overlay_scale

    h, w = image_size
    cam = camera_for(h, w)
    scale = overlay_scale(h, height)
    return [draw_plan(frame, action_space.bins_to_waypoints(np.asarray(plans[k], dtype=np.int64)), cam, scale,
                      label=f'step {k}') if k < len(plans) else draw_plan(frame, None, cam, scale)
            for k, frame in enumerate(frames)]


def plan_strip(frames: Sequence[np.ndarray], plans: Sequence[Sequence[int]], image_size: tuple[int, int],
               action_space: ActionSpace = DEFAULT_ACTION_SPACE, height: int = 128, gap: int = 2) -> np.ndarray:
    """:func:`plan_frames` side by side, ``gap`` white columns apart -> one (H, W, 3) uint8 picture."""
    tiles = [np.asarray(img.convert('RGB')) for img in plan_frames(frames, plans, image_size, action_space, height)]
    if not tiles:
        raise ValueError('plan_strip: no frames')
    sep = np.full((tiles[0].shape[0], gap, 3), 255, np.uint8)
    return np.concatenate([part for t in tiles for part in (t, sep)][:-1], axis=1)


def plan_video(frames: Sequence[np.ndarray], plans: Sequence[Sequence[int]], path: Path, image_size: tuple[int, int],
               action_space: ActionSpace = DEFAULT_ACTION_SPACE, height: int = 256, fps: float = 4.0) -> bool:
    """An animated GIF of the camera frames with each step's plan drawn on them (PIL; the drawing is
    :func:`i2d_sim_bridge.plan_overlay.draw_plan`, shared with ``drive --video`` and the live view);
    False if PIL is missing."""
    try:
        from PIL import Image
    except ImportError:
        return False
    from i2d_sim_bridge.plan_overlay import camera_for, draw_plan, overlay_scale

    h, w = image_size
    cam = camera_for(h, w)
    scale = overlay_scale(h, height)
    images = []
    for k, frame in enumerate(frames):
        if k < len(plans):
            wp = action_space.bins_to_waypoints(np.asarray(plans[k], dtype=np.int64))
            img = draw_plan(frame, wp, cam, scale, label=f'step {k}')
        else:
            img = draw_plan(frame, None, cam, scale)
        images.append(img.convert('P', palette=Image.ADAPTIVE))
    if not images:
        return False

    def write(f):
        images[0].save(f, format='GIF', save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    atomic_write(path, write)
    return True


# -------------------------------------------------------------------------------------- tables
def _std(values: Sequence[float]) -> float:
    v = [x for x in values if math.isfinite(x)]
    return float(np.std(v, ddof=1)) if len(v) > 1 else float('nan')


METRICS = (('success_rate', 'SR %'), ('route_completion', 'RC %'), ('infractions_per_km', 'infractions/km'),
           ('return_mean', 'return'))


def _row(results: list[EpisodeResult], by_seed: dict[int, list[EpisodeResult]]) -> dict[str, Any]:
    s = summarize(results)
    per_seed = {seed: summarize(r) for seed, r in sorted(by_seed.items())}
    row = dict(s)
    for key, _ in METRICS:
        row[f'{key}_seed_std'] = _std([p[key] for p in per_seed.values()])
    row['seeds'] = len(per_seed)
    row['per_seed'] = {str(k): {m: v[m] for m, _ in METRICS} for k, v in per_seed.items()}
    return row


def pooled_rows(episodes: list[CellEpisode], planners: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Per planner: the metrics pooled over scenarios and seeds, plus their std over the seeds."""
    rows = {}
    for name in planners:
        mine = [e for e in episodes if e.planner == name]
        if mine:
            by_seed: dict[int, list[EpisodeResult]] = {}
            for e in mine:
                by_seed.setdefault(e.eval_seed, []).append(e.result)
            rows[name] = _row([e.result for e in mine], by_seed)
    return rows


def per_scenario_rows(episodes: list[CellEpisode], planners: Sequence[str],
                      scenarios: Sequence[str]) -> dict[tuple[str, str], dict[str, Any]]:
    rows = {}
    for name in planners:
        for sc in scenarios:
            mine = [e for e in episodes if e.planner == name and e.scenario == sc]
            if mine:
                by_seed: dict[int, list[EpisodeResult]] = {}
                for e in mine:
                    by_seed.setdefault(e.eval_seed, []).append(e.result)
                rows[(name, sc)] = _row([e.result for e in mine], by_seed)
    return rows


def _fmt(x: float, nd: int = 1) -> str:
    return f'{x:.{nd}f}' if math.isfinite(x) else 'n/a'


def _cell_text(row: dict[str, Any], key: str) -> str:
    spread = row[f'{key}_seed_std']
    tail = f' ({_fmt(spread)})' if math.isfinite(spread) else ''
    if key == 'return_mean':
        return f'{_fmt(row["return_mean"])} ± {_fmt(row["return_std"])}{tail}'
    return f'{_fmt(row[key])}{tail}'


CSV_FIELDS = ('episodes', 'seeds', 'success_rate', 'success_rate_seed_std', 'route_completion',
              'route_completion_seed_std', 'infractions_per_km', 'infractions_per_km_seed_std', 'return_mean',
              'return_std', 'return_mean_seed_std', 'infractions', 'km_driven')


def _csv_text(header: list[str], rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(header)
    for r in rows:
        w.writerow([f'{v:.6g}' if isinstance(v, float) else v for v in r])
    return buf.getvalue()


def table_texts(rows: dict[str, dict[str, Any]], meta: dict[str, Any]) -> tuple[str, str]:
    """(table.md, table.csv) of :func:`pooled_rows`."""
    head = ['planner', *[lab for _, lab in METRICS], 'episodes', 'km']
    md = [f'# Driving metrics: {meta["what"]}', '',
          '| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for name, r in rows.items():
        md.append('| ' + ' | '.join([name, *[_cell_text(r, k) for k, _ in METRICS], str(r['episodes']),
                                     _fmt(r['km_driven'], 2)]) + ' |')
    md += ['', NOTE.format(**meta), '']
    csv_rows = [[name, *[r[k] for k in CSV_FIELDS]] for name, r in rows.items()]
    return '\n'.join(md), _csv_text(['planner', *CSV_FIELDS], csv_rows)


def per_scenario_texts(rows: dict[tuple[str, str], dict[str, Any]], meta: dict[str, Any]) -> tuple[str, str]:
    head = ['planner', 'scenario', *[lab for _, lab in METRICS], 'episodes', 'km']
    md = [f'# Driving metrics per scenario: {meta["what"]}', '',
          '| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    for (name, sc), r in rows.items():
        md.append('| ' + ' | '.join([name, sc, *[_cell_text(r, k) for k, _ in METRICS], str(r['episodes']),
                                     _fmt(r['km_driven'], 2)]) + ' |')
    md += ['', NOTE.format(**meta), '']
    csv_rows = [[name, sc, *[r[k] for k in CSV_FIELDS]] for (name, sc), r in rows.items()]
    return '\n'.join(md), _csv_text(['planner', 'scenario', *CSV_FIELDS], csv_rows)


NOTE = ('SR: episodes with RC >= 90 % and no infraction; RC: route completion, mean over episodes; '
        'infractions/km: collisions + off-road events per km driven, all episodes pooled; return: the sum of '
        'the per-tick paper reward, mean ± std over episodes. In brackets: the std over the {n_seeds} evaluation '
        'seeds of the per-seed value (each seed pooled over its scenarios; n/a with one seed). Episodes: '
        '{episodes} per (scenario, seed), evaluation split (odd episode seeds), eval seeds {seeds}, {envs} '
        'parallel sub-envs; scenarios: {scenarios}. "privileged" planners read the simulator\'s ground '
        'truth, not pixels.')


# ---------------------------------------------------------------------------------------- plots
def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _save(fig: Any, path: Path, dpi: int = 90) -> None:
    atomic_write(path, lambda f: fig.savefig(f, dpi=dpi, format='png'))


def plot_planner(episodes: list[CellEpisode], name: str, scenarios: Sequence[str], path: Path) -> None:
    """RC and return per scenario: bars (means) with every episode as a point, coloured by seed."""
    plt = _plt()
    mine = [e for e in episodes if e.planner == name]
    seeds = sorted({e.eval_seed for e in mine})
    cmap = plt.get_cmap('tab10')
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.9 * len(scenarios) + 2.0), 6.4), sharex=True)
    rng = np.random.default_rng(0)
    for ax, key, label in ((axes[0], 'route_completion', 'route completion (%)'),
                           (axes[1], 'episode_return', 'episodic return')):
        for k, sc in enumerate(scenarios):
            vals = [(e.eval_seed, (100 * e.result.route_completion if key == 'route_completion'
                                   else e.result.episode_return), e.result.success)
                    for e in mine if e.scenario == sc]
            if not vals:
                continue
            ax.bar(k, np.mean([v for _, v, _ in vals]), width=0.65, color='#c6dbef', edgecolor='#4a6f8a', zorder=1)
            for seed, v, ok in vals:
                ax.scatter(k + rng.uniform(-0.22, 0.22), v, s=22, color=cmap(seeds.index(seed) % 10),
                           marker='o' if ok else 'x', zorder=3, linewidths=1.2)
        ax.set_ylabel(label, fontsize=9)
        ax.grid(axis='y', alpha=0.3)
    axes[0].set_ylim(0, 105)
    axes[1].set_xticks(range(len(scenarios)), scenarios, rotation=30, ha='right', fontsize=8)
    handles = [plt.Line2D([], [], ls='none', marker='o', color=cmap(i % 10), label=f'seed {s}')
               for i, s in enumerate(seeds)]
    handles.append(plt.Line2D([], [], ls='none', marker='x', color='k', label='not a success'))
    axes[0].legend(handles=handles, fontsize=7, ncol=len(handles), loc='upper right')
    s = summarize([e.result for e in mine])
    axes[0].set_title(f'{name}: SR {s["success_rate"]:.1f} %, RC {s["route_completion"]:.1f} %, '
                      f'{s["infractions_per_km"]:.1f} infractions/km, return {s["return_mean"]:.1f}\n'
                      f'{len(mine)} episodes; bars = mean per scenario, points = episodes', fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_comparison(per_sc: dict[tuple[str, str], dict[str, Any]], pooled: dict[str, dict[str, Any]],
                    planners: Sequence[str], scenarios: Sequence[str], path: Path) -> None:
    """Grouped bars per scenario (and 'all', pooled) of RC, SR and return, one colour per planner."""
    plt = _plt()
    groups = list(scenarios) + ['all']
    cmap = plt.get_cmap('tab10')
    width = 0.8 / max(1, len(planners))
    fig, axes = plt.subplots(3, 1, figsize=(max(7.0, 1.0 * len(groups) + 2.5), 8.0), sharex=True)
    for ax, key, label in ((axes[0], 'route_completion', 'RC (%)'), (axes[1], 'success_rate', 'SR (%)'),
                           (axes[2], 'return_mean', 'return (mean)')):
        for p, name in enumerate(planners):
            xs, ys, errs = [], [], []
            for g, sc in enumerate(groups):
                r = pooled.get(name) if sc == 'all' else per_sc.get((name, sc))
                if r is None:
                    continue
                xs.append(g - 0.4 + (p + 0.5) * width)
                ys.append(r[key])
                e = r[f'{key}_seed_std']
                errs.append(e if math.isfinite(e) else 0.0)
            ax.bar(xs, ys, width=width * 0.95, color=cmap(p % 10), label=name, yerr=errs, capsize=2,
                   error_kw={'elinewidth': 0.8})
        ax.set_ylabel(label, fontsize=9)
        ax.grid(axis='y', alpha=0.3)
        ax.axvline(len(scenarios) - 0.5, color='k', lw=0.6, alpha=0.5)
    axes[0].set_ylim(0, 105)
    axes[1].set_ylim(0, 105)
    axes[0].legend(fontsize=7, ncol=min(4, len(planners)), loc='upper left')
    axes[0].set_title('every planner on the same starts (error bars: std over the evaluation seeds)', fontsize=9)
    axes[2].set_xticks(range(len(groups)), groups, rotation=30, ha='right', fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


# ----------------------------------------------------------------------------------------- main
def _duration(s: float) -> str:
    s = max(0.0, float(s))
    if s < 60:
        return f'{s:.0f}s'
    if s < 3600:
        return f'{int(s // 60)}m{int(s % 60):02d}s'
    return f'{int(s // 3600)}h{int(s % 3600 // 60):02d}m'


def resolve_scenarios(names: Sequence[str]) -> list[str]:
    """'paper' -> the ten paper scenarios; other names are checked (KeyError listing the known ones)."""
    out: list[str] = []
    for n in names:
        for sc in (PAPER_SCENARIOS if n == 'paper' else (n,)):
            get_scenario(sc)
            if sc not in out:
                out.append(sc)
    return out


_WORKER: dict[str, Planner] = {}


def _worker_init(specs: list[str], labels: list[str], device: str, threads: int) -> None:
    import signal

    # a terminal's Ctrl-C reaches the whole process group: only the parent handles it (it stops
    # the pool; a worker ends on the SIGTERM that sends, quietly)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    for spec, label in zip(specs, labels):
        p = build_planner(parse_planner(spec), device=device)
        p.label = label
        _WORKER[label] = p


def _worker_cell(label: str, scenario: str, seed: int, episodes: int, n_envs: int):
    t = time.monotonic()
    eps, steps = run_cell(_WORKER[label], scenario, seed, episodes, n_envs)
    return eps, steps, time.monotonic() - t


def evaluate(planners: list[Planner], scenarios: Sequence[str], seeds: Sequence[int], episodes: int, n_envs: int = 1,
             out: Path | None = None, pictures: int = 0, video: bool = False, log: Callable[[str], None] = print,
             meta: dict[str, Any] | None = None, jobs: int = 1, specs: Sequence[str] | None = None,
             device: str = 'cpu', threads: int = 1, ros: bool = False) -> dict[str, Any]:
    """Run every (planner, scenario, seed) cell; write the outputs to ``out`` (if given) -> the results.

    ``ros``: every cell through the ROS graph (:func:`run_cell_ros`) instead of the simulator core.

    ``jobs`` > 1 runs the cells in that many worker processes (each rebuilds the planners from
    ``specs``, the ``--planner`` texts in the order of ``planners``); every cell is a
    deterministic function of its arguments, so the results do not depend on ``jobs``.
    """
    names = [p.label for p in planners]
    cells = [(p, sc, s) for p in planners for sc in scenarios for s in seeds]
    weight = {sc: get_scenario(sc).route_length for sc in scenarios}
    total_w = sum(weight[sc] for _, sc, _ in cells) * episodes
    meta = dict(meta or {})
    meta.update(scenarios=list(scenarios), seeds=list(seeds), episodes=episodes, envs=n_envs,
                planners={p.label: {'kind': p.kind, 'image_size': list(p.image_size),
                                    'context_length': p.context_length, 'privileged': p.privileged, **p.info}
                          for p in planners})
    log(f'evaluate: {len(planners)} planner(s) x {len(scenarios)} scenario(s) x {len(seeds)} seed(s) x {episodes} '
        f'episode(s) = {len(cells) * episodes} episodes in {len(cells)} cells, {n_envs} sub-env(s) per cell, '
        f'{jobs} job(s) (at most {int(sum(1.5 * weight[sc] for _, sc, _ in cells) * episodes):,} policy steps if '
        f'every episode ran to its time limit)')
    results: dict[int, list[CellEpisode]] = {}
    t0 = time.monotonic()
    done_w = 0.0
    driven = 0.0
    videos_skipped = False
    n_pics = 0

    def finished(c: int, eps: list[CellEpisode], steps_run: int, dt: float) -> None:
        nonlocal done_w, videos_skipped, n_pics, driven
        planner, sc, seed = cells[c]
        results[c] = eps
        done_w += weight[sc] * episodes
        elapsed = time.monotonic() - t0
        driven += sum(e.result.distance_driven for e in eps)
        eta = elapsed / max(done_w, 1e-9) * (total_w - done_w)           # cells cost like the ones done
        eta_max = elapsed / max(driven, 1e-9) * (total_w - done_w)       # every remaining episode completes
        s = summarize([e.result for e in eps])
        useful = sum(len(e.plans) for e in eps)
        if out is not None:   # before the progress line: a stop right after it keeps this cell
            write_episodes(out / 'episodes.json', [e for c2 in sorted(results) for e in results[c2]], meta)
        log(f'[{len(results):>3}/{len(cells)}] {planner.label:<24} {sc:<15} seed {seed:<3} {len(eps)} ep: '
            f'SR {s["success_rate"]:5.1f}% RC {s["route_completion"]:5.1f}% return {s["return_mean"]:7.1f} | '
            f'{dt:5.1f} s, {steps_run / max(dt, 1e-9):5.1f} policy steps/s ({100 * useful / max(steps_run, 1):.0f}% '
            f'in counted episodes) | elapsed {_duration(elapsed)}, ETA {_duration(eta)} (at most '
            f'{_duration(max(eta, eta_max))})')
        if out is None:
            return
        first = list(seeds).index(seed) * episodes      # the cell's first episode's rank in its (planner, scenario)
        want = max(pictures, 1 if video else 0)
        for k, e in enumerate(eps[:max(0, want - first)]):
            meta_pic = {'planner': planner.label, 'seed': f'{seed} (episode seed {e.result.seed})'}
            trace, replay, frames = replay_episode(sc, e.result.seed, e.plans, planner.image_size,
                                                   planner.action_space, frames=video, **meta_pic)
            stem = f'{sc}_s{seed}_e{e.sub_env}-{e.index}'
            folder = out / 'pictures' / planner.slug
            if not same_result(replay, e.result):
                log(f'evaluate: WARNING the replay of {planner.label} {sc} episode seed {e.result.seed} did not '
                    f'reproduce it (replay {replay.end_reason} at {replay.steps} ticks, return '
                    f'{replay.episode_return:.3f}; run {e.result.end_reason} at {e.result.steps} ticks, '
                    f'{e.result.episode_return:.3f})')
                trace.meta['replay'] = 'DIFFERS from the run'
            if first + k < pictures:
                trace.draw(folder / f'{stem}.png')
                n_pics += 1
            if video and not plan_video(frames, e.plans, folder / f'{stem}.gif', planner.image_size,
                                        planner.action_space):
                videos_skipped = True

    if ros and (jobs > 1 or pictures or video):
        raise ValueError('--ros runs one cell at a time and records no plans: no --jobs, --pictures or --video')
    if jobs <= 1:
        for c, (planner, sc, seed) in enumerate(cells):
            t = time.monotonic()
            eps, steps_run = (run_cell_ros if ros else run_cell)(planner, sc, seed, episodes, n_envs)
            finished(c, eps, steps_run, time.monotonic() - t)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if specs is None or len(specs) != len(planners):
            raise ValueError('jobs > 1 needs the planner specs, one per planner')
        ctx = multiprocessing.get_context('spawn')
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                 initargs=(list(specs), names, device, threads)) as pool:
            futures = {pool.submit(_worker_cell, p.label, sc, seed, episodes, n_envs): c
                       for c, (p, sc, seed) in enumerate(cells)}
            try:
                for fut in as_completed(futures):
                    eps, steps_run, dt = fut.result()
                    finished(futures[fut], eps, steps_run, dt)
            except KeyboardInterrupt:   # Ctrl-C / SIGTERM: episodes.json keeps the cells finished
                workers = list((getattr(pool, '_processes', None) or {}).values())   # (shutdown forgets them)
                for proc in workers:   # the cells running: no waiting for them
                    proc.terminate()
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    all_eps = [e for c in sorted(results) for e in results[c]]
    if videos_skipped:
        log('evaluate: --video skipped: PIL (Pillow) is not installed')
    pooled = pooled_rows(all_eps, names)
    per_sc = per_scenario_rows(all_eps, names, scenarios)
    for name, r in pooled.items():
        log(f'{name:<28} SR {_cell_text(r, "success_rate"):>14}  RC {_cell_text(r, "route_completion"):>14}  '
            f'infractions/km {_cell_text(r, "infractions_per_km"):>14}  return {_cell_text(r, "return_mean")}  '
            f'({r["episodes"]} episodes)')
    if out is not None:
        tmeta = {'what': meta.get('what', ''), 'n_seeds': len(seeds), 'episodes': episodes, 'seeds': list(seeds),
                 'envs': n_envs, 'scenarios': ', '.join(scenarios)}
        md, text = table_texts(pooled, tmeta)
        atomic_write(out / 'table.md', lambda f: f.write(md.encode()))
        atomic_write(out / 'table.csv', lambda f: f.write(text.encode()))
        md, text = per_scenario_texts(per_sc, tmeta)
        atomic_write(out / 'per_scenario.md', lambda f: f.write(md.encode()))
        atomic_write(out / 'per_scenario.csv', lambda f: f.write(text.encode()))
        write_episodes(out / 'episodes.json', all_eps, meta, pooled)
        for p in planners:
            plot_planner(all_eps, p.label, scenarios, out / f'{p.slug}.png')
        plot_comparison(per_sc, pooled, names, scenarios, out / 'comparison.png')
        log(f'evaluate: wrote {out}/table.md, table.csv, per_scenario.md/.csv, episodes.json, '
            f'{", ".join(p.slug + ".png" for p in planners)}, comparison.png'
            + (f', pictures/ ({n_pics})' if pictures else ''))
    return {'rows': pooled, 'per_scenario': per_sc, 'episodes': all_eps, 'meta': meta}


def write_episodes(path: Path, eps: list[CellEpisode], meta: dict[str, Any], rows: dict | None = None) -> None:
    data = {'meta': meta, 'rows': rows or {}, 'episodes': [e.as_dict() for e in eps]}
    text = json.dumps(data, indent=1, default=str)
    atomic_write(path, lambda f: f.write(text.encode()))


@entry_point('evaluate')
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog='evaluate', description=__doc__.split('\n\n')[0],
                                 epilog='Planner specs: dpa[:PATH][:eta=E], sb3:PATH, keep, rule, '
                                        'oracle[:key=value...]; each also takes :name=LABEL. docs/evaluation.md '
                                        'has the details.')
    ap.add_argument('--planner', action='append', required=True, metavar='SPEC', help='a planner (repeatable)')
    ap.add_argument('--scenarios', nargs='+', default=['paper'], metavar='NAME',
                    help="'paper' (the ten paper scenarios) and/or scenario names")
    ap.add_argument('--seeds', type=int, nargs='+', default=[1, 2, 3], help='evaluation seeds (fix the starts)')
    ap.add_argument('--episodes', type=int, default=4, help='episodes per (planner, scenario, seed)')
    ap.add_argument('--envs', type=int, default=1,
                    help='sub-envs per cell (at most --episodes are used; part of what fixes the starts). 1 is '
                         'fastest on a CPU: the sub-envs run one after the other and finished ones keep '
                         'stepping until the slowest is done (docs/evaluation.md)')
    ap.add_argument('--jobs', type=int, default=1, help='worker processes, one cell each at a time')
    ap.add_argument('--out', type=Path, required=True, help='output folder, e.g. runs/eval/NAME')
    ap.add_argument('--pictures', type=int, default=0, metavar='K',
                    help='top-down pictures of the first K episodes per (planner, scenario)')
    ap.add_argument('--video', action='store_true',
                    help='also an animated GIF (camera frames + plans) of those episodes (at least 1)')
    ap.add_argument('--threads', type=int, default=1, help='torch threads')
    ap.add_argument('--device', default='cpu', help='torch device of the DPA (cpu, cuda)')
    ap.add_argument('--ros', action='store_true',
                    help='through the ROS graph in lockstep (drive: sim_bridge + planner node + pid_follower as '
                         'processes), the deployment form; rule and dpa planners')
    args = ap.parse_args(argv)
    if args.ros and (args.jobs > 1 or args.pictures or args.video):
        ap.error('--ros runs one cell at a time and records no plans: no --jobs, --pictures or --video')
    if args.episodes < 1 or args.envs < 1 or args.jobs < 1 or args.pictures < 0:
        ap.error('--episodes, --envs and --jobs must be >= 1, --pictures >= 0')
    torch.set_num_threads(args.threads)
    try:
        scenarios = resolve_scenarios(args.scenarios)
        planners = [build_planner(parse_planner(s), device=args.device) for s in args.planner]
    except (KeyError, ValueError) as exc:
        print(f'evaluate: {exc.args[0] if exc.args else exc}', file=sys.stderr)
        return 2
    unique_labels(planners)
    what = (f'{len(scenarios)} scenario(s) x {len(args.seeds)} seed(s) x {args.episodes} episodes per planner')
    what += ' (through the ROS graph)' if args.ros else ''
    meta = {'what': what, 'argv': list(sys.argv[1:] if argv is None else argv)}
    args.out.mkdir(parents=True, exist_ok=True)
    evaluate(planners, scenarios, args.seeds, args.episodes, args.envs, out=args.out, pictures=args.pictures,
             video=args.video, meta=meta, jobs=args.jobs, specs=args.planner, device=args.device,
             threads=args.threads, ros=args.ros)
    return 0


if __name__ == '__main__':
    sys.exit(main())
