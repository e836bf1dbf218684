"""train_world_model on a recorded bag: outputs, --resume, and a 2-process torchrun (gloo) run."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from i2d_world_model import train_world_model as T
from i2d_world_model.autoregressive import AutoregressiveWorldModel
from i2d_world_model.world_model import DiffDreamer

from tb_check import read_tb

from .test_dataset import record_bag


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('wm_train')
    record_bag(tmp, episodes=2)
    return tmp / 'bags'


def common(bags: Path, out: Path, steps: int) -> list[str]:
    return ['--bags', str(bags), '--preset', 'tiny', '--out', str(out), '--steps', str(steps), '--batch-size', '2',
            '--log-every', '1', '--eval-every', '3', '--ckpt-every', '3', '--val-batches', '1', '--device', 'cpu']


def rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_three_steps_write_csv_sample_checkpoint_and_resume(bags, tmp_path, capsys):
    out = tmp_path / 'run'
    assert T.main(common(bags, out, 3)) == 0
    log = rows(out / 'log.csv')
    assert [int(r['step']) for r in log] == [1, 2, 3]
    for col in ('loss', 'diffusion', 'dynamics', 'structure', 'reward', 'clips_per_s'):
        assert all(r[col] != '' for r in log), col
    assert log[-1]['val_loss'] != ''
    assert (out / 'samples' / 'step_000003.png').stat().st_size > 0
    state = torch.load(out / 'train_state.pt', weights_only=True)
    assert state['step'] == 3 and 'optimizer' in state and 'rng' in state
    model = DiffDreamer.load(out / 'model.pt')
    assert model.checkpoint_extra['step'] == 3
    text = capsys.readouterr().out
    assert 'clips/s' in text and 'ETA' in text
    assert not list(out.glob('*.tmp'))

    assert T.main(common(bags, out, 5) + ['--resume']) == 0
    log = rows(out / 'log.csv')
    assert [int(r['step']) for r in log] == [1, 2, 3, 4, 5]
    assert torch.load(out / 'train_state.pt', weights_only=True)['step'] == 5
    assert 'resumed from' in capsys.readouterr().out


def test_resume_is_exact(bags, tmp_path):
    """2 + 3 resumed steps (the cut falls mid-epoch: 3 batches per epoch) end with the same parameters
    as 5 steps in one go: data order, noise and optimizer state are all restored. TensorBoard (on
    by default; off in the resumed run) changes nothing."""
    one, two = tmp_path / 'one', tmp_path / 'two'
    assert T.main(common(bags, one, 5) + ['--eval-every', '4']) == 0
    assert T.main(common(bags, two, 2) + ['--eval-every', '4', '--no-tensorboard']) == 0
    assert T.main(common(bags, two, 5) + ['--eval-every', '4', '--resume', '--no-tensorboard']) == 0
    a = torch.load(one / 'train_state.pt', weights_only=True)['model']
    b = torch.load(two / 'train_state.pt', weights_only=True)['model']
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert not (two / 'tb').exists()
    tb = read_tb(one / 'tb')
    for tag in ('loss', 'diffusion', 'dynamics', 'structure', 'reward', 'termination', 'lr', 'clips_per_s',
                'grad_norm', 'val_loss', 'val_diffusion', 'fidelity/psnr_db', 'fidelity/ssim'):
        assert tag in tb.scalars, tag
    assert [s for s, _ in tb.scalars['loss']] == [1, 2, 3, 4, 5]
    assert [float(r['loss']) for r in rows(one / 'log.csv')] == pytest.approx([v for _, v in tb.scalars['loss']])
    assert [s for s, _ in tb.scalars['fidelity/psnr_db']] == [4, 5]   # each --eval-every and the end
    assert [s for s, _, _ in tb.images['samples/context_truth_imagined']] == [4, 5]
    assert (one / 'loss_curves.png').stat().st_size > 0


def test_autoregressive_baseline_trains_with_the_same_command(bags, tmp_path, capsys):
    out = tmp_path / 'ar'
    assert T.main(common(bags, out, 2) + ['--model', 'autoregressive']) == 0
    model = AutoregressiveWorldModel.load(out / 'model.pt')
    assert model.checkpoint_extra['step'] == 2
    assert (out / 'samples' / 'step_000002.png').stat().st_size > 0 or list((out / 'samples').glob('*.png'))
    with pytest.raises(SystemExit, match='autoregressive'):   # resuming it as the other model is refused
        T.main(common(bags, out, 3) + ['--resume'])


def test_resume_without_state_fails(bags, tmp_path):
    with pytest.raises(SystemExit):
        T.main(common(bags, tmp_path / 'none', 1) + ['--resume'])


def test_torchrun_two_processes_keep_identical_parameters(bags, tmp_path):
    out = tmp_path / 'ddp'
    cmd = [sys.executable, '-m', 'torch.distributed.run', '--standalone', '--nproc_per_node', '2',
           '-m', 'i2d_world_model.train_world_model', *common(bags, out, 3), '--threads', '1']
    env = dict(os.environ, OMP_NUM_THREADS='1')
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ranks = json.loads((out / 'ranks.json').read_text())
    assert ranks['step'] == 3 and len(ranks['parameter_sha1']) == 2
    assert len(set(ranks['parameter_sha1'])) == 1
    assert 'world size 2' in proc.stdout
    assert [int(r['step']) for r in rows(out / 'log.csv')] == [1, 2, 3]  # rank 0 alone writes


def test_init_from_starts_from_the_given_weights(bags, tmp_path, capsys):
    first, second = tmp_path / 'first', tmp_path / 'second'
    assert T.main(common(bags, first, 2) + ['--eval-every', '100']) == 0
    # lr 0: the weights stay the ones loaded, so the new run's model equals the first one's
    assert T.main(common(bags, second, 1) + ['--eval-every', '100', '--lr', '0',
                                             '--init-from', str(first / 'model.pt')]) == 0
    assert 'weights initialised from' in capsys.readouterr().out
    a = DiffDreamer.load(first / 'model.pt').state_dict()
    b = DiffDreamer.load(second / 'model.pt').state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert torch.load(second / 'train_state.pt', weights_only=True)['step'] == 1
    # the other model's checkpoint, or a file that is no checkpoint, is refused with the reason
    with pytest.raises(SystemExit, match='init-from'):
        T.main(common(bags, tmp_path / 'ar', 1) + ['--model', 'autoregressive',
                                                   '--init-from', str(first / 'model.pt')])
    junk = tmp_path / 'junk.pt'
    junk.write_bytes(b'not a checkpoint')
    with pytest.raises(SystemExit, match='init-from'):
        T.main(common(bags, tmp_path / 'j', 1) + ['--init-from', str(junk)])


def test_traj_dropout_is_set_and_saved(bags, tmp_path):
    out = tmp_path / 'drop'
    assert T.main(common(bags, out, 1) + ['--eval-every', '100', '--traj-dropout', '0.2']) == 0
    model = DiffDreamer.load(out / 'model.pt')
    assert model.config.trajectory.dropout == 0.2 and model.traj_embed.dropout == 0.2
    with pytest.raises(SystemExit, match='traj-dropout'):
        T.main(common(bags, tmp_path / 'bad', 1) + ['--traj-dropout', '1.5'])


def test_sigterm_stops_with_a_checkpoint_and_resume_continues(bags, tmp_path):
    import signal
    import time

    out = tmp_path / 'sig'
    cmd = [sys.executable, '-m', 'i2d_world_model.train_world_model', *common(bags, out, 100000),
           '--eval-every', '100000', '--ckpt-every', '100000', '--threads', '1']
    from signal_helpers import start_until, stop_with
    proc, lines = start_until(cmd, lambda line: line.startswith('train_world_model: step 2 '), timeout=120)
    text, _ = stop_with(proc, lines, signal.SIGTERM)
    assert proc.returncode == 143, text
    assert 'Traceback' not in text, text
    assert [ln for ln in text.splitlines() if 'stopped on' in ln] == [
        f'train_world_model: stopped on SIGTERM at step {torch.load(out / "train_state.pt", weights_only=True)["step"]}; '
        'continue with --resume'], text
    step = torch.load(out / 'train_state.pt', weights_only=True)['step']
    assert step >= 2  # the step it was in, not the last periodic checkpoint (none was due)
    assert DiffDreamer.load(out / 'model.pt').checkpoint_extra['step'] == step
    assert T.main(common(bags, out, step + 1) + ['--eval-every', '100000', '--resume']) == 0
    assert torch.load(out / 'train_state.pt', weights_only=True)['step'] == step + 1


def test_context_dropout_is_diffdreamer_only(bags, tmp_path):
    with pytest.raises(SystemExit, match='diffdreamer only'):
        T.main(common(bags, tmp_path / 'ar', 1) + ['--model', 'autoregressive', '--context-dropout', '0.5'])
    with pytest.raises(SystemExit, match='context-dropout'):
        T.main(common(bags, tmp_path / 'bad', 1) + ['--context-dropout', '1.0'])
