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

``train_i2d`` (Algorithm 1, tiny preset) is killed with the drive it runs and that drive's nodes
(the whole process tree at once, :func:`kill_tree`) once inside each stage of its iteration and
resumed each time; the run is then the uninterrupted one's, bit for bit (docs/algorithm1.md,
"Stopping and resuming"), and no process it started is left.
"""
from __future__ import annotations

import contextlib
import csv
import json
import os
import random
import signal
import subprocess
import sys
import threading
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
              delay: float = 0.0, poll: float = 0.002, tree: bool = False) -> None:
    """SIGKILL ``proc`` ``delay`` s after ``ready()`` first holds; fail if it ended on its own first.
    ``tree``: kill it with every process below it at once (:func:`kill_tree`), as a crash of the machine would."""
    deadline = time.monotonic() + timeout
    while not ready():
        if proc.poll() is not None or time.monotonic() > deadline:
            kill_tree(proc.pid) if tree else proc.kill()
            proc.wait()
            pytest.fail(f'the trainer ended or stalled before its kill (rc {proc.returncode}):\n{log.read_text()}')
        time.sleep(poll)
    time.sleep(delay)
    if tree:
        kill_tree(proc.pid)
    else:
        proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, f'it ended on its own before the kill:\n{log.read_text()}'


def processes() -> dict[int, tuple[int, str, str]]:
    """pid -> (parent pid, start time, state) of every process on the machine (/proc/<pid>/stat)."""
    table = {}
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            fields = stat.read_text().rsplit(')', 1)[1].split()
        except (OSError, IndexError):
            continue   # it exited meanwhile
        table[int(stat.parent.name)] = (int(fields[1]), fields[19], fields[0])
    return table


def descendants(root: int, table: dict[int, tuple[int, str, str]] | None = None) -> dict[int, str]:
    """pid -> start time of ``root`` and every process below it (whatever session or group each runs in)."""
    table = processes() if table is None else table
    found, todo = {}, [root]
    while todo:
        pid = todo.pop()
        if pid in table and pid not in found:
            found[pid] = table[pid][1]
            todo += [p for p, (ppid, _, _) in table.items() if ppid == pid]
    return found


def alive(pids: dict[int, str]) -> dict[int, str]:
    """Those of ``pids`` (pid -> start time) still running: not exited, not a zombie, the pid not reused."""
    table = processes()
    return {p: t for p, t in pids.items() if p in table and table[p][1] == t and table[p][2] != 'Z'}


def kill_tree(root: int) -> dict[int, str]:
    """SIGKILL ``root`` and every process below it as one event: each is stopped (SIGSTOP) until the
    tree stops changing (nothing stopped forks, nothing is re-parented away), then all are killed.
    -> the processes killed (pid -> start time)."""
    stopped: dict[int, str] = {}
    while True:
        new = {p: t for p, t in descendants(root).items() if p not in stopped}
        if not new:
            break
        for p in new:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGSTOP)
        stopped.update(new)
    for p in stopped:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while alive(stopped) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(stopped), f'processes outlived SIGKILL: {alive(stopped)}'
    return stopped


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


# ------------------------------------------------------------------ train_i2d (Algorithm 1, exact)
I2D_ARGS = ['--evaluate.every', '1', '--evaluate.episodes', '1', '--evaluate.envs', '1']
"""The tiny preset with its evaluation stage on (one episode), so that every stage runs."""


def run_to_end(proc: subprocess.Popen, log: Path, timeout: float = 400.0) -> dict[int, str]:
    """Wait for ``proc`` to exit 0, watching the processes below it (drive, its nodes) -> all it started."""
    seen: dict[int, str] = {}
    deadline = time.monotonic() + timeout
    while proc.poll() is None:
        if time.monotonic() > deadline:
            kill_tree(proc.pid)
            pytest.fail(f'train_i2d did not finish in {timeout:.0f} s:\n{log.read_text()}')
        seen.update(descendants(proc.pid))
        time.sleep(0.2)
    assert proc.returncode == 0, log.read_text()
    seen.pop(proc.pid, None)
    return seen


def intact(run: Path) -> dict:
    """After a kill: state.json parses and every checkpoint in the run folder loads (none half-written)."""
    state = json.loads((run / 'state.json').read_text())
    assert state['format'] == 'i2d_train_i2d_state'
    json.loads((run / 'config.json').read_text())
    for path in run.rglob('*.pt'):
        if not path.name.startswith('.'):   # (the temporary files of writes the kill cut short)
            load(path)
    return state


def flat(obj, prefix: str = '') -> dict:
    """A checkpoint's leaves by their path (nested dicts, lists and tuples)."""
    if isinstance(obj, dict):
        return {k: v for key, val in obj.items() for k, v in flat(val, f'{prefix}/{key}').items()}
    if isinstance(obj, (list, tuple)):
        return {k: v for i, val in enumerate(obj) for k, v in flat(val, f'{prefix}/{i}').items()}
    return {prefix: obj}


def same_checkpoint(a: Path, b: Path, skip: Callable[[str], bool] = lambda key: False) -> None:
    x, y = ({k: v for k, v in flat(load(p)).items() if not skip(k)} for p in (a, b))
    assert x.keys() == y.keys(), (a, set(x) ^ set(y))
    for k in x:
        same = torch.equal(x[k], y[k]) if isinstance(x[k], torch.Tensor) else x[k] == y[k]
        assert same, f'{a.name}: {k} differs from the uninterrupted run'


def untimed(record):
    """A state.json record without its wall-clock fields."""
    if isinstance(record, dict):
        return {k: untimed(v) for k, v in record.items() if k not in ('seconds', 'started')}
    if isinstance(record, list):
        return [untimed(v) for v in record]
    return record


def bag_messages(bag: Path) -> dict[str, list[str]]:
    """topic -> every message of the bag, decoded (rclpy leaves CDR padding uninitialised: not the bytes),
    in order; the bag's log times (bag_recorder's receive times) left out."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list[str]] = {}
    with AnyReader([bag]) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(repr(reader.deserialize(raw, conn.msgtype)))
    return out


def test_train_i2d_killed_in_every_stage_resumes_to_the_uninterrupted_run(tmp_path):
    """train_i2d (tiny preset, evaluation on) with drive and its nodes killed at once with SIGKILL inside
    each stage of its iteration, resumed after each kill: (1) collection, during the second episode
    driven through the graph (the bag half-recorded); (2) world model, inside its checkpoint write
    (the warm start's 3 steps lost); (3) policy, inside the write of PPO iteration 2's checkpoint;
    (4) evaluation, inside the state.json write that records it. The result is the uninterrupted
    run's, bit for bit: state.json's history (timings aside), the bag's messages, every checkpoint
    (world model, optimizer and RNG states; DPA, PPO optimizers, env state), the CSV logs and the
    TensorBoard scalars (timings aside)."""
    from i2d_policy.train_dpa import TIMING_FIELDS

    module, rng = 'i2d_bringup.train_i2d', random.Random(2)
    straight, killed = tmp_path / 'straight', tmp_path / 'killed'
    started: dict[int, str] = {}
    # the uninterrupted run, meanwhile (lockstep: its collection does not depend on the load)
    log, t0, done = tmp_path / 'straight.log', time.monotonic(), {}
    proc = launch(module, ['--preset', 'tiny', '--run.out_dir', str(straight), *I2D_ARGS], log)

    def uninterrupted() -> None:
        try:
            done['pids'] = run_to_end(proc, tmp_path / 'straight.log')
        except BaseException as exc:   # (pytest.fail raises a BaseException)
            done['error'] = exc
        done['seconds'] = time.monotonic() - t0
    watcher = threading.Thread(target=uninterrupted, daemon=True)
    watcher.start()

    log, resume = tmp_path / 'killed.log', ['--run.out_dir', str(killed), '--resume']
    name = 'i0001_test_straight'
    kills = []

    def session(args, ready, slow_name: str = '', delay: float = 0.0, after: float = 0.0) -> dict:
        t = time.monotonic()
        kill_when(launch(module, args, log, slow_name=slow_name, delay=delay), ready, log, timeout=400.0,
                  delay=after, poll=0.005, tree=True)
        kills.append(time.monotonic() - t)
        left = subprocess.run(['pgrep', '-f', str(killed)], capture_output=True, text=True).stdout.split()
        assert not left, f'processes left after the kill: {left}'
        return intact(killed)

    # (1) collection: killed while drive records the second episode (the first one is in its log)
    drive_log = killed / 'collect' / name / 'drive.log'
    state = session(['--preset', 'tiny', '--run.out_dir', str(killed), *I2D_ARGS],
                    lambda: drive_log.exists() and 'episode 1/' in drive_log.read_text(), after=rng.uniform(0.0, 0.4))
    assert 'drive: metrics in' not in drive_log.read_text(), 'the kill landed after the collection'
    assert 'collect' not in state['stages'] and not state['partial'].get('collect', {}).get('calls')
    assert (killed / 'bags' / f'{name}.partial').is_dir() and not (killed / 'bags' / name).exists()

    # (2) world model: killed inside its first checkpoint write (train_state.pt at the warm start's end)
    wm = killed / 'world_model'
    state = session(resume, lambda: bool(temps(wm, 'train_state.pt')), slow_name='train_state.pt', delay=0.5)
    assert 'collect' in state['stages'] and 'world_model' not in state['stages']
    assert not (wm / 'train_state.pt').exists() and temps(wm, 'train_state.pt')
    assert not (killed / 'bags' / f'{name}.partial').exists()   # the half-recorded bag went before the redo

    # (3) policy: killed inside the write of PPO iteration 2's checkpoint; iteration 1's is whole
    dpa, seen = killed / 'dpa', set()

    def second_write() -> bool:
        seen.update(temps(dpa, 'checkpoint.pt'))
        return len(seen) >= 2
    state = session(resume, second_write, slow_name='checkpoint.pt', delay=0.5)
    assert 'world_model' in state['stages'] and 'policy' not in state['stages'] and temps(dpa, 'checkpoint.pt')
    assert load(dpa / 'checkpoint.pt')['extra']['iteration'] == 1

    # (4) evaluation: killed inside the state.json write that records it (the first after it started)
    eval_log = killed / 'logs' / 'i0001_evaluate.log'
    state = session(resume, lambda: eval_log.exists() and bool(temps(killed, 'state.json')),
                    slow_name='state.json', delay=0.5)
    assert 'policy' in state['stages'] and 'evaluate' not in state['stages'] and temps(killed, 'state.json')

    t = time.monotonic()
    started.update(run_to_end(launch(module, resume, log), log))
    kills.append(time.monotonic() - t)
    watcher.join(timeout=400)
    if 'error' in done:
        raise done['error']
    started.update(done['pids'])
    assert not alive(started), f'processes outlived their run: {alive(started)}'
    assert not list(killed.rglob('.*.tmp')), 'temporary files left behind'

    # the result: the uninterrupted run's
    a, b = (json.loads((run / 'state.json').read_text()) for run in (straight, killed))
    assert b['finished'] and untimed(b['history']) == untimed(a['history'])
    assert (b['iteration'], b['online_steps'], b['policy']) == (a['iteration'], a['online_steps'], a['policy'])
    assert sorted(p.name for p in (killed / 'bags').iterdir()) == ['.wm_cache', name]   # B: one bag, whole
    assert bag_messages(killed / 'bags' / name) == bag_messages(straight / 'bags' / name)
    for rel, skip in (('world_model/train_state.pt', lambda k: k in ('/args/bags', '/args/out')),
                      ('world_model/model.pt', lambda k: False), ('world_models/wm_i0001.pt', lambda k: False),
                      ('dpa/checkpoint.pt', lambda k: k == '/extra/train_config/run/out_dir'),
                      ('policies/dpa_i0000.pt', lambda k: False), ('policies/dpa_i0001.pt', lambda k: False)):
        same_checkpoint(straight / rel, killed / rel, skip)
    wm_timing = ('time_s', 'clips_per_s', 'data_s', 'step_s')
    for rel, timing in (('world_model/log.csv', wm_timing), ('dpa/train_log.csv', TIMING_FIELDS),
                        ('curve.csv', ('wall_time_s',))):
        assert csv_rows(killed / rel, timing) == csv_rows(straight / rel, timing), rel
    timed = lambda tag: not tag.endswith('seconds')   # noqa: E731
    for tb, drop in (('tb', ()), ('world_model/tb', wm_timing), ('dpa/tb', TIMING_FIELDS)):
        assert tb_scalars(killed / tb, drop, timed) == tb_scalars(straight / tb, drop, timed), tb
    lines = (killed / 'progress.log').read_text().splitlines()
    for title in ('(1) collect', '(2) world model', '(3) policy', '(4) evaluate'):
        assert sum(title in ln for ln in lines) == 1, (title, lines)
    print(f'train_i2d: sessions killed in each stage and the last one {", ".join(f"{s:.0f}" for s in kills)} s; '
          f'the uninterrupted run beside them {done["seconds"]:.0f} s')


def test_train_i2d_resume_rewrites_the_records_a_killed_session_lost_or_logged_twice(tmp_path):
    """A session killed between recording a stage in state.json and flushing its TensorBoard scalars
    loses them (a window too short to hit with a kill): the resume writes the records at the latest
    online step again, after a purge there, so tb/ holds every recorded stage once."""
    from i2d_bringup import train_i2d as T
    from i2d_common.tensorboard_events import add_scalars, open_writer

    cfg = T.tiny()
    cfg.run.out_dir = str(tmp_path / 'run')
    run = T.Run(cfg, resume=False, log=lambda line: None)
    first = {'collect': {'online_steps': 34}, 'world_model': {'steps': 3}, 'policy': {'ppo_iterations': 2},
             'evaluate': {'skipped': True}}
    run.state.update(iteration=2, online_steps=64, history=[{'iteration': 1, **first}],
                     stages={'collect': {'online_steps': 30}, 'world_model': {'steps': 4}})
    run.save()
    tb = open_writer(run.dir)   # the killed session: iteration 2's world model recorded but never logged,
    for stage, rec in first.items():   # and a collect record logged twice (an earlier session's, then its own)
        add_scalars(tb, rec, 34, prefix=f'{stage}/')
    add_scalars(tb, {'online_steps': 30}, 64, prefix='collect/')
    add_scalars(tb, {'online_steps': 30}, 64, prefix='collect/')
    tb.close()

    resumed = T.Run(cfg, resume=True, log=lambda line: None)
    resumed.tb = open_writer(resumed.dir)
    T.replay_records(resumed)
    resumed.tb.close()
    scalars = read_tb(resumed.dir / 'tb').scalars
    assert scalars['collect/online_steps'] == [(34, 34.0), (64, 30.0)]
    assert scalars['world_model/steps'] == [(34, 3.0), (64, 4.0)]
    assert scalars['policy/ppo_iterations'] == [(34, 2.0)]


def test_train_i2d_stops_a_drive_an_earlier_session_left_running(tmp_path, monkeypatch):
    """train_i2d killed alone (SIGKILL to its pid, as the OOM killer does) leaves its drive running.
    The resumed collection stops it (one SIGINT: drive stops its nodes and closes its bag), then
    removes what the call left (its bag, .partial bag, logs) and drives the call again. A pid file
    whose pid now belongs to another process stops nothing. (A stand-in for drive: a process in its
    own session that exits 130 on SIGINT; the new call's drive stood in for by its outputs.)"""
    from i2d_bringup import train_i2d as T

    cfg = T.tiny()
    cfg.run.out_dir = str(tmp_path / 'run')
    run = T.Run(cfg, resume=False, log=lambda line: None)
    name = 'i0001_test_straight'
    bag, call_dir = run.bags / name, run.dir / 'collect' / name
    for folder in (bag, run.bags / f'{name}.partial', call_dir):
        folder.mkdir(parents=True)
    (bag / 'metadata.yaml').write_text('the leftover drive closed its bag\n')
    marker = tmp_path / 'got'
    child = (f"import signal, sys, time\n"
             f"def h(s, f):\n    open({str(marker)!r}, 'a').write('SIGINT\\n'); sys.exit(130)\n"
             f"signal.signal(signal.SIGINT, h)\nprint('ready', flush=True)\ntime.sleep(60)\n")
    drive = subprocess.Popen([sys.executable, '-c', child], stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert drive.stdout.readline() == 'ready\n'
        pid_file = call_dir / T.DRIVE_PID_NAME
        pid_file.write_text(json.dumps({'pid': drive.pid, 'start': 'not its start time'}))
        assert T._stop_leftover_drive(pid_file) is None and drive.poll() is None   # a reused pid: left alone
        pid_file.write_text(json.dumps({'pid': drive.pid, 'start': T._process_start(drive.pid)}))
        calls = []

        def redo(cmd, log_path, stop_request, pid_file=None):
            assert drive.poll() == 130 and marker.read_text() == 'SIGINT\n', 'the leftover drive still runs'
            assert not bag.exists() and not (run.bags / f'{name}.partial').exists(), 'its bag is still there'
            calls.append(cmd)
            call_dir.mkdir(parents=True)
            (call_dir / 'metrics.json').write_text(json.dumps({'episodes': [
                {'steps': 301, 'episode_return': 1.0, 'route_completion': 0.5, 'success': False}]}))
            bag.mkdir()
            (bag / 'metadata.yaml').write_text('the new bag\n')
            return 0
        monkeypatch.setattr(T, '_run_drive', redo)
        rec = T.collect_experience(run, 1, None)
        assert len(calls) == 1 and rec['online_steps'] == 31 and rec['calls'][0]['bag'] == f'bags/{name}'
        assert T._stop_leftover_drive(pid_file) is None   # gone
    finally:
        if drive.poll() is None:
            drive.kill()
            drive.wait()
