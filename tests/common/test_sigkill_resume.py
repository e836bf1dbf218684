"""Trainers killed with SIGKILL resume from their last checkpoint to an uninterrupted run's result.

Each trainer runs as a process on its tiny preset with a checkpoint every iteration / step and is
killed twice (seeded): once at a random moment after its checkpoint records some progress, and
once, resumed, while it writes a checkpoint (its fsync slowed down for that file so that the kill
lands between the temporary file and the rename of ``i2d_common.atomic``). After every kill the
checkpoint that exists loads with ``torch.load(weights_only=True)`` and a resume continues it; the
last resume runs in this process to the same total as an uninterrupted run, and then:

- ``train_dpa`` and ``train_world_model`` (exact today): the same parameters, the same log rows
  (timing columns aside) and the same TensorBoard scalars as the uninterrupted run;
- ``sb3_baselines train`` (not exact: RNG states are not restored, module docstring): the same
  online steps, each log budget and each evaluation once, in the CSVs, the episode list and
  TensorBoard;
- no temporary file is left in the run folder.
"""
from __future__ import annotations

import csv
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest
import torch

from tb_check import read_tb

SHIM = r"""
import os, runpy, sys, time
slow_name, delay = sys.argv[1], float(sys.argv[2])
if slow_name:   # slow the fsync of the temporary files of one target, so a kill can land mid-write
    _fsync = os.fsync
    def fsync(fd):
        if os.path.basename(os.readlink(f'/proc/self/fd/{fd}')).startswith(f'.{slow_name}.'):
            time.sleep(delay)
        _fsync(fd)
    os.fsync = fsync
module = sys.argv[3]
sys.argv = [module] + sys.argv[4:]
runpy.run_module(module, run_name='__main__', alter_sys=True)
"""
"""Runs ``python -m MODULE ARGS`` after patching os.fsync for the temporary files of one name."""


def launch(module: str, args: list[str], log: Path, slow_name: str = '', delay: float = 0.0) -> subprocess.Popen:
    out = open(log, 'a')
    try:
        return subprocess.Popen([sys.executable, '-c', SHIM, slow_name, str(delay), module, *args],
                                stdout=out, stderr=subprocess.STDOUT, env=dict(os.environ, OMP_NUM_THREADS='1'))
    finally:
        out.close()


def temps(folder: Path, name: str) -> list[Path]:
    """The temporary files of atomic writes of ``name`` in ``folder``."""
    return sorted(folder.glob(f'.{name}.*.tmp'))


def kill_when(proc: subprocess.Popen, ready: Callable[[], bool], log: Path, timeout: float = 120.0,
              delay: float = 0.0, poll: float = 0.002) -> None:
    """SIGKILL ``proc`` ``delay`` s after ``ready()`` first holds; fail if it ended on its own first."""
    deadline = time.monotonic() + timeout
    while not ready():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            pytest.fail(f'the trainer ended or stalled before its kill (rc {proc.returncode}):\n{log.read_text()}')
        time.sleep(poll)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, f'it ended on its own before the kill:\n{log.read_text()}'


def load(path: Path) -> dict:
    """A checkpoint as the resume reads it: plain data only (a half-written file fails here)."""
    return torch.load(path, map_location='cpu', weights_only=True)


def progress(path: Path, key: Callable[[dict], int]) -> Callable[[], int]:
    """-1 while ``path`` does not exist, else ``key`` of the checkpoint (a rename replaces it whole)."""
    def read() -> int:
        return key(load(path)) if path.exists() else -1
    return read


def csv_rows(path: Path, drop: tuple[str, ...] = ()) -> list[dict[str, str]]:
    with open(path, newline='') as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def tb_scalars(folder: Path, drop: tuple[str, ...] = (), keep: Callable[[str], bool] = lambda tag: True):
    return {tag: values for tag, values in read_tb(folder).scalars.items() if tag not in drop and keep(tag)}


def kill_twice(module: str, first_args: list[str], resume_args: list[str], run_dir: Path, ckpt_name: str,
               done: Callable[[dict], int], first_at: int, seed: int) -> tuple[int, int]:
    """Start the trainer, kill it at a random moment after its checkpoint records ``first_at``, resume
    it and kill it inside its 1st or 2nd checkpoint write (seeded) -> the progress each kill left."""
    rng = random.Random(seed)
    log, ckpt = run_dir.parent / f'{run_dir.name}.log', run_dir / ckpt_name
    at = progress(ckpt, done)
    kill_when(launch(module, first_args, log), lambda: at() >= first_at, log, delay=rng.uniform(0.0, 0.3), poll=0.02)
    first = done(load(ckpt))
    assert first >= first_at

    nth, seen = rng.randint(1, 2), set()

    def nth_write_started() -> bool:
        seen.update(temps(run_dir, ckpt_name))
        return len(seen) >= nth
    kill_when(launch(module, resume_args, log, slow_name=ckpt_name, delay=0.25), nth_write_started, log, poll=0.001)
    assert temps(run_dir, ckpt_name), 'the kill landed outside the checkpoint write'
    second = done(load(ckpt))   # the file in place is the last complete one, never the temporary one
    assert second >= first
    return first, second


# ------------------------------------------------------------------------------ train_dpa (exact)
def test_train_dpa_killed_twice_resumes_to_the_uninterrupted_run(tmp_path):
    from i2d_policy.dpa import DiffusionPolicyActor
    from i2d_policy.train_dpa import CKPT_NAME, CSV_NAME, TIMING_FIELDS, main, parameter_digest

    total = 6
    straight, killed = tmp_path / 'straight', tmp_path / 'killed'
    common = ['--run.iterations', str(total), '--run.checkpoint_every', '1', '--run.threads', '1',
              '--run.plot_every', str(total)]
    main(['--preset', 'tiny', '--run.out_dir', str(straight), *common])
    resume = ['--run.out_dir', str(killed), '--run.resume', 'auto', *common]
    first, second = kill_twice('i2d_policy.train_dpa', ['--preset', 'tiny', '--run.out_dir', str(killed), *common],
                               resume, killed, CKPT_NAME, lambda c: int(c['extra']['iteration']), 2, seed=12)
    assert second < total
    main(resume)

    assert load(killed / CKPT_NAME)['extra']['iteration'] == total
    digest = lambda run: parameter_digest(DiffusionPolicyActor.from_checkpoint(run / CKPT_NAME))   # noqa: E731
    assert digest(killed) == digest(straight)
    assert csv_rows(killed / CSV_NAME, TIMING_FIELDS) == csv_rows(straight / CSV_NAME, TIMING_FIELDS)
    # the events a killed run logged after its checkpoint are dropped (TensorBoard's SessionLog.START)
    assert tb_scalars(killed / 'tb', TIMING_FIELDS) == tb_scalars(straight / 'tb', TIMING_FIELDS)
    assert not list(killed.glob('.*.tmp'))
    print(f'train_dpa killed after iterations {first} and {second} of {total}')


# ------------------------------------------------------------------------- train_world_model (exact)
@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    from world_model.synthetic_bag import write_bag

    folder = tmp_path_factory.mktemp('sigkill_bags') / 'bags'
    write_bag(folder / 'syn', [(200, 'collision'), (160, 'time_limit'), (125, 'collision')], size=(16, 16))
    return folder


def test_train_world_model_killed_twice_resumes_to_the_uninterrupted_run(bags, tmp_path):
    from i2d_world_model import train_world_model as T

    total = 10
    straight, killed = tmp_path / 'straight', tmp_path / 'killed'

    def args(out: Path) -> list[str]:
        return ['--bags', str(bags), '--preset', 'tiny', '--out', str(out), '--steps', str(total),
                '--batch-size', '2', '--log-every', '1', '--eval-every', '5', '--ckpt-every', '1', '--val-batches', '1',
                '--device', 'cpu', '--threads', '1', '--trajectory', 'plan']
    assert T.main(args(straight)) == 0
    first, second = kill_twice('i2d_world_model.train_world_model', args(killed), args(killed) + ['--resume'],
                               killed, 'train_state.pt', lambda c: int(c['step']), 3, seed=7)
    assert second < total
    assert load(killed / 'model.pt')   # the node's checkpoint, written after train_state.pt: whole too
    assert T.main(args(killed) + ['--resume']) == 0

    a, b = load(straight / 'train_state.pt'), load(killed / 'train_state.pt')
    assert a['step'] == b['step'] == total and a['model'].keys() == b['model'].keys()
    for k in a['model']:
        assert torch.equal(a['model'][k], b['model'][k]), k
    digests = lambda run: json.loads((run / 'ranks.json').read_text())['parameter_sha1']   # noqa: E731
    assert digests(killed) == digests(straight)
    timing = ('time_s', 'clips_per_s', 'data_s', 'step_s')
    assert csv_rows(killed / 'log.csv', timing) == csv_rows(straight / 'log.csv', timing)
    assert tb_scalars(killed / 'tb', timing) == tb_scalars(straight / 'tb', timing)
    assert not list(killed.glob('.*.tmp'))
    print(f'train_world_model killed after steps {first} and {second} of {total}')


# ------------------------------------------------------------------------- sb3_baselines (not exact)
def test_sb3_train_killed_twice_resumes_with_each_budget_logged_once(tmp_path):
    from i2d_policy import sb3_baselines as sb

    total = 64
    straight, killed = tmp_path / 'straight', tmp_path / 'killed'

    def args(out: Path) -> list[str]:
        return ['train', '--out', str(out), '--algo', 'ppo', '--action-space', 'discrete', '--scenarios',
                'test_traffic', '--envs', '2', '--image-size', '32', '32', '--context-length', '3',
                '--eval-every', '32', '--eval-episodes', '1', '--eval-seeds', '1', '--eval-envs', '1',
                '--log-every', '8', '--device', 'cpu', '--threads', '1', '--n-steps', '16', '--batch-size', '16',
                '--n-epochs', '1', '--steps', str(total), '--checkpoint-minutes', '1e-6']   # a checkpoint every step
    assert sb.main(args(straight)) == 0
    # the first kill inside the second rollout (its checkpoints record that rollout's start, 32)
    first, second = kill_twice('i2d_policy.sb3_baselines', args(killed), args(killed) + ['--resume'], killed,
                               'checkpoint.pt', lambda c: int(c['num_timesteps']), 32, seed=3)
    assert second < total
    assert sb.main(args(killed) + ['--resume']) == 0

    assert load(killed / 'checkpoint.pt')['num_timesteps'] == total
    steps = lambda rows: [int(r['online_steps']) for r in rows]   # noqa: E731
    log = steps(csv_rows(killed / 'train_log.csv'))
    assert log == steps(csv_rows(straight / 'train_log.csv')) == list(range(8, total + 1, 8))
    curve = lambda run: [(r['online_steps'], r['scenario']) for r in csv_rows(run / 'curve.csv')]   # noqa: E731
    assert curve(killed) == curve(straight) == [('0', 'test_traffic'), ('32', 'test_traffic'), ('64', 'test_traffic')]
    episodes = lambda run: [json.loads(line)['online_steps']   # noqa: E731
                            for line in (run / 'eval_episodes.jsonl').read_text().splitlines()]
    assert episodes(killed) == episodes(straight)
    # the rows' own columns (those of episodes that ended differ: not exact) and the evaluations
    ours = lambda tag: tag in ('progress/episodes', 'progress/steps_per_s') or tag.startswith('eval/')  # noqa: E731
    steps_of = lambda run: {t: [s for s, _ in v] for t, v in tb_scalars(run / 'tb', keep=ours).items()}   # noqa: E731
    assert steps_of(killed) == steps_of(straight)
    assert not list(killed.glob('.*.tmp'))
    print(f'sb3 train killed at checkpoints of {first} and {second} online steps of {total}')
