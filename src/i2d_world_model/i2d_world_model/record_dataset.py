"""Record a world-model training set by driving the stack: one bag per (scenario, seed).

    python -m i2d_world_model.record_dataset --out data/bags \\
        --scenarios test_traffic day_straight --seeds 0 1 2 --episodes 1 [--planner dpa --random-init]

Each run calls the `drive` entry script (`python -m i2d_bringup.drive`) with `--record
<out>/<scenario>_s<seed>` on a free ROS domain; the bag holds `camera/image_raw`, `sim/status` and
`plan` among the default topics, which is what `dataset.BagClipDataset` reads. A bag that exists
already is kept and skipped (rerunning the command fills in what is missing). Planner options are
passed through to `drive`.

Ctrl-C / SIGTERM: the drive run in progress gets the signal, stops its nodes and closes its bag
(the episodes up to the stop: a complete, readable bag, kept like any other; delete it to record
that run again); `record_summary.json` marks it interrupted; one line, exit 130 / 143.

Exploration: `--planner rule --explore P` makes the rule planner leave its lane on random straight
lines (an excursion starts with probability P per plan and holds for 3-9 plans, see
`RulePlanner`): the lane-keeping rules alone plan almost no lateral motion (median |dY| over the
horizon 0.09 m in data/bags), from which a world model cannot learn what a trajectory does.
`--planner dpa --eta 1` records the DPA's stochastic policy (the paper's data come from rollouts of
the policy being trained).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from i2d_common.graceful_stop import entry_point, run_child, stop_line


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument('--out', type=Path, required=True, help='folder the bags are written into')
    p.add_argument('--scenarios', nargs='+', default=['test_traffic', 'day_straight'], help='scenario names')
    p.add_argument('--seeds', nargs='+', type=int, default=[0], help='first-episode seed of each run')
    p.add_argument('--episodes', type=int, default=1, help='episodes per (scenario, seed) run')
    p.add_argument('--planner', choices=['rule', 'dpa'], default='rule', help='passed to drive')
    p.add_argument('--checkpoint', type=Path, default=None, help='--planner dpa: passed to drive')
    p.add_argument('--random-init', action='store_true', help='--planner dpa: passed to drive')
    p.add_argument('--eta', type=float, default=None,
                   help='--planner dpa: DDIM eta passed to drive (1 = the stochastic, exploring policy)')
    p.add_argument('--explore', type=float, default=0.0,
                   help='--planner rule: probability per plan of an exploration excursion (drive --explore)')
    p.add_argument('--explore-steps', type=int, nargs=2, metavar=('MIN', 'MAX'), default=None,
                   help='--explore: plans an excursion lasts (drive --explore-steps)')
    p.add_argument('--camera-size', nargs=2, type=int, metavar=('W', 'H'), default=None, help='passed to drive')
    p.add_argument('--episode-timeout', type=float, default=1800.0, help='wall s per episode (drive)')
    return p.parse_args(argv)


def drive_command(args: argparse.Namespace, scenario: str, seed: int, bag: Path, run_dir: Path) -> list[str]:
    """The `drive` command line for one recorded run."""
    from i2d_common.dds import free_domain_id

    cmd = [sys.executable, '-m', 'i2d_bringup.drive', '--scenario', scenario, '--episodes', str(args.episodes),
           '--seed', str(seed), '--record', str(bag), '--run-dir', str(run_dir), '--quiet', '--no-plot',
           '--domain-id', str(free_domain_id()), '--episode-timeout', str(args.episode_timeout),
           '--planner', args.planner]
    if args.checkpoint is not None:
        cmd += ['--checkpoint', str(args.checkpoint)]
    if args.random_init:
        cmd.append('--random-init')
    if args.eta is not None:
        cmd += ['--eta', str(args.eta)]
    if args.explore:
        cmd += ['--explore', str(args.explore)]
        if args.explore_steps is not None:
            cmd += ['--explore-steps', *map(str, args.explore_steps)]
    if args.camera_size is not None:
        cmd += ['--camera-size', *map(str, args.camera_size)]
    return cmd


@entry_point('record_dataset')
def main(argv=None) -> int:
    from i2d_common.dds import ros_environment

    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    summary_path = args.out / 'record_summary.json'
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else []
    failures = 0
    for scenario in args.scenarios:
        for seed in args.seeds:
            name = f'{scenario}_s{seed}'
            bag, run_dir = args.out / name, args.out / '.runs' / name
            if bag.exists():
                print(f'record_dataset: {bag} exists, kept', flush=True)
                continue
            t0 = time.monotonic()
            try:
                proc = run_child(drive_command(args, scenario, seed, bag, run_dir), env=ros_environment(),
                                 capture_output=True, text=True)
            except KeyboardInterrupt:   # drive got the signal too and has stopped
                closed = (bag / 'metadata.yaml').is_file()
                summary.append({'bag': name, 'seconds': round(time.monotonic() - t0, 1), 'summary': '',
                                'interrupted': True, 'bag_closed': closed})
                summary_path.write_text(json.dumps(summary, indent=1))
                print(stop_line('record_dataset', f' while recording {name}: ' + (
                    f'{bag} holds the episodes up to the stop (delete it to record the run again)' if closed
                    else 'no bag written')), file=sys.stderr, flush=True)
                return 130   # (the entry point makes it 143 after a SIGTERM)
            dt = time.monotonic() - t0
            if proc.returncode != 0:
                failures += 1
                print(f'record_dataset: {name} FAILED (exit {proc.returncode}, {dt:.0f} s):\n'
                      f'{proc.stdout[-2000:]}{proc.stderr[-2000:]}', file=sys.stderr, flush=True)
                continue
            line = next((ln for ln in proc.stdout.splitlines() if ln.startswith('summary:')), '')
            print(f'record_dataset: {name} recorded in {dt:.0f} s; {line}', flush=True)
            summary.append({'bag': name, 'seconds': round(dt, 1), 'summary': line})
    summary_path.write_text(json.dumps(summary, indent=1))
    return 1 if failures else 0


if __name__ == '__main__':
    sys.exit(main())
