"""Evaluate planners in the simulator core on identical episode starts: the paper's metrics per planner.

    python -m i2d_policy.evaluate_policy --checkpoint src/i2d_policy/models/dpa_default.pt \\
        --scenarios day_straight test_traffic --episodes 16 --etas 0 1 --references keep rule \\
        --out runs/eval/ship

Planners (each plays the same ``--episodes`` starts, fixed by ``--seed``, one plan per policy step
through :class:`~i2d_policy.policy_env.SimPolicyEnv`, i.e. the stack's PID follower over 10 ticks):

- ``dpa eta=E``: the checkpoint's actor on camera frames, DDIM with eta E (0 = deterministic),
  the sampler's noise seeded by ``--seed``;
- ``keep``: always ΔY = 0 (the ego's current heading, no lane change): what a policy that learned
  only to stay on a straight road would score;
- ``rule``: the privileged rule-based planner (:mod:`i2d_policy.rule_planner`, reads the
  simulator's lane state and traffic, not pixels): a ceiling for this action space, not a
  learned baseline.

Prints one row per planner (SR %, RC %, infractions/km, return mean ± std, as
:func:`i2d_sim_bridge.metrics.summarize`), and with ``--out`` writes ``eval.json`` (the rows and
every episode) and ``eval.png`` (RC and return per planner).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from i2d_common.atomic import atomic_write
from i2d_common.graceful_stop import entry_point
from i2d_sim_bridge.metrics import EpisodeResult, summarize

from .actions import DEFAULT_ACTION_SPACE, ActionSpace
from .dpa import DiffusionPolicyActor
from .policy_env import SimEnvConfig, SimPolicyEnv
from .rule_planner import RulePlanner

PlanFn = Callable[[torch.Tensor, SimPolicyEnv], np.ndarray]
"""(obs (N, P+1, 3, h, w) uint8, the env) -> bins (N, H) for every sub-env."""


def run_episodes(plan: PlanFn, env_cfg: SimEnvConfig, episodes: int, seed: int = 12345, n_envs: int = 8,
                 context_length: int = 0, action_space: ActionSpace = DEFAULT_ACTION_SPACE,
                 on_reset: Callable[[int], None] | None = None, split: str = 'eval',
                 progress: Callable[[str], None] | None = None, progress_every: float = 30.0) -> list[EpisodeResult]:
    """Play ``episodes`` episodes with ``plan`` -> their results, in sub-env order.

    The starts come from the evaluation seed space (``split='eval'``, odd episode seeds) unless
    told otherwise: no trainer ever drives them (:data:`i2d_policy.policy_env.SPLITS`).

    The starts are fixed by ``seed``: sub-env i plays episodes 0, 1, ... of its schedule until the
    episodes are shared out (i gets ``episodes // n_envs``, the first ``episodes % n_envs`` one
    more), so short and long episodes count alike and two planners see the same starts.
    ``on_reset(i)`` is called when sub-env i starts a new episode (planner state to forget).
    ``progress``: gets a line (episodes done, policy steps/s, ETA) every ``progress_every`` wall
    seconds while they run (a short call prints nothing).
    """
    n_envs = max(1, min(n_envs, episodes))
    quota = [episodes // n_envs + (1 if i < episodes % n_envs else 0) for i in range(n_envs)]
    results: list[list[EpisodeResult]] = [[] for _ in range(n_envs)]
    env = SimPolicyEnv(n_envs, config=env_cfg, context_length=context_length, action_space=action_space, rank=0,
                       split=split)
    try:
        obs = env.reset(seed)
        if on_reset is not None:
            for i in range(n_envs):
                on_reset(i)
        t0 = last = time.monotonic()
        steps = 0
        while any(len(r) < q for r, q in zip(results, quota)):
            obs, _, _, _, info = env.step(plan(obs, env))
            steps += n_envs
            for i, ep in enumerate(info['episode']):
                if ep is not None:
                    if len(results[i]) < quota[i]:
                        results[i].append(ep)
                    if on_reset is not None:
                        on_reset(i)
            now = time.monotonic()
            if progress is not None and now - last >= progress_every:
                last, done = now, sum(len(r) for r in results)
                eta = f'{(now - t0) / done * (episodes - done) / 60:.1f} min' if done else '?'
                progress(f'{done}/{episodes} episodes, {steps / (now - t0):.1f} policy steps/s, '
                         f'{(now - t0) / 60:.1f} min so far, ETA {eta}')
    finally:
        env.close()
    return [ep for r in results for ep in r]


def dpa_plan(actor: DiffusionPolicyActor, eta: float, seed: int, noise: float = 1.0, samples: int = 1) -> PlanFn:
    """The actor as a PlanFn (its sampler's noise from one generator seeded by ``seed``, scaled by
    ``noise``: 0 with eta 1 is the greedy policy, the mode of every step of the trained chain).
    ``samples`` > 1: draw that many plans per state and drive the per-waypoint majority bin
    (:meth:`DiffusionPolicyActor.predict_mode`), the empirical mode of the policy."""
    gen = torch.Generator(device=actor.device).manual_seed(int(seed))

    def plan(obs: torch.Tensor, env: SimPolicyEnv) -> np.ndarray:
        with torch.no_grad():
            if samples > 1:
                return actor.predict_mode(obs.to(actor.device), samples, generator=gen, eta=eta,
                                          noise_scale=noise)['bins'].cpu().numpy()
            return actor.predict_action(frames=obs.to(actor.device), generator=gen, eta=eta,
                                        noise_scale=noise)['bins'].cpu().numpy()
    return plan


def keep_plan(action_space: ActionSpace = DEFAULT_ACTION_SPACE) -> PlanFn:
    """ΔY = 0 at every step."""
    centre = action_space.zero_bin

    def plan(obs: torch.Tensor, env: SimPolicyEnv) -> np.ndarray:
        return np.full((obs.shape[0], action_space.horizon), centre, np.int64)
    return plan


def rule_plans(n_envs: int) -> tuple[PlanFn, Callable[[int], None]]:
    """The privileged rule-based planner per sub-env (reads the simulator's state), and its reset."""
    planners = [RulePlanner() for _ in range(n_envs)]

    def plan(obs: torch.Tensor, env: SimPolicyEnv) -> np.ndarray:
        return np.stack([p.plan(st.lane_index, st.lane_count, st.lane_width, st.lane_offset, st.heading_error, tr)
                         for p, (st, tr) in zip(planners, env.ground_truth())]).astype(np.int64)
    return plan, lambda i: planners[i].reset()


def evaluate_planners(actor: DiffusionPolicyActor | None, env_cfg: SimEnvConfig, episodes: int, seed: int,
                      n_envs: int, etas: list[float], references: list[str], log=print) -> dict:
    """{'rows': {name: summary}, 'episodes': {name: [EpisodeResult dicts]}} for every planner asked."""
    planners: list[tuple[str, PlanFn, Callable[[int], None] | None, int]] = []
    if actor is not None:
        actor.eval()
        p = actor.cfg.encoder.context_length
        planners += [(f'dpa eta={eta:g}', dpa_plan(actor, eta, seed), None, p) for eta in etas]
    n = max(1, min(n_envs, episodes))
    for ref in references:
        if ref == 'keep':
            planners.append(('keep', keep_plan(), None, 0))
        elif ref == 'rule':
            plan, reset = rule_plans(n)
            planners.append(('rule (privileged)', plan, reset, 0))
        else:
            raise ValueError(f"unknown reference {ref!r} (known: 'keep', 'rule')")
    rows, eps = {}, {}
    for name, plan, reset, p in planners:
        res = run_episodes(plan, env_cfg, episodes, seed, n, context_length=p, on_reset=reset)
        rows[name] = summarize(res)
        eps[name] = [r.as_dict() for r in res]
        s = rows[name]
        log(f'{name:<20} SR {s["success_rate"]:5.1f}%  RC {s["route_completion"]:5.1f}%  '
            f'infractions/km {s["infractions_per_km"]:6.1f}  return {s["return_mean"]:7.1f} ± {s["return_std"]:.1f}'
            f'  ({s["episodes"]} episodes)')
    return {'rows': rows, 'episodes': eps}


def plot(result: dict, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = list(result['rows'])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    for ax, key, label in ((axes[0], 'route_completion', 'route completion per episode (%)'),
                           (axes[1], 'episode_return', 'return per episode')):
        data = [[100 * e[key] if key == 'route_completion' else e[key] for e in result['episodes'][n]]
                for n in names]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(names) + 1), names, fontsize=7)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=90, format='png'))
    plt.close(fig)


@entry_point('evaluate_policy')
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--checkpoint', type=Path, default=None, help='a DPA checkpoint (omit: references only)')
    ap.add_argument('--scenarios', nargs='+', default=['test_traffic'])
    ap.add_argument('--episodes', type=int, default=16)
    ap.add_argument('--seed', type=int, default=12345, help='fixes the starts and the sampler noise')
    ap.add_argument('--envs', type=int, default=8, help='parallel sub-envs')
    ap.add_argument('--etas', type=float, nargs='+', default=[0.0, 1.0], help='DDIM eta of the DPA rows')
    ap.add_argument('--references', nargs='*', default=['keep', 'rule'], choices=['keep', 'rule'])
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--out', type=Path, default=None, help='folder for eval.json and eval.png')
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    actor = None
    if args.checkpoint is not None:
        try:
            actor = DiffusionPolicyActor.from_checkpoint(args.checkpoint)
        except (FileNotFoundError, ValueError) as exc:
            print(f'evaluate_policy: {exc}', file=sys.stderr)
            return 1
        h, w = actor.cfg.encoder.image_size
    else:
        h = w = 32
    env_cfg = SimEnvConfig.with_camera(h, w, scenarios=tuple(args.scenarios))
    result = evaluate_planners(actor, env_cfg, args.episodes, args.seed, args.envs, args.etas, args.references)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        meta = {'checkpoint': str(args.checkpoint) if args.checkpoint else None, 'scenarios': args.scenarios,
                'episodes': args.episodes, 'seed': args.seed}
        text = json.dumps({**meta, **result}, indent=1)
        atomic_write(args.out / 'eval.json', lambda f: f.write(text.encode()))
        plot(result, args.out / 'eval.png', f'{", ".join(args.scenarios)}: {args.episodes} episodes, seed {args.seed}')
        print(f'evaluate_policy: wrote {args.out / "eval.json"} and eval.png')
    return 0


if __name__ == '__main__':
    sys.exit(main())
