"""The DPA training command: logs, checkpoints, exact resume, data-parallel ranks, the PPO hook."""
import csv
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.ppo import PPOConfig, RolloutBatch, make_optimizers, ppo_update
from i2d_policy.train_dpa import (CKPT_NAME, CSV_FIELDS, CSV_NAME, PNG_NAME, TIMING_FIELDS, TrainConfig, evaluate,
                                  main, parameter_digest, resolve_config, train)
from tb_check import read_tb

from .conftest import tiny_dpa_config

REPO = Path(__file__).resolve().parents[2]


def tiny_args(out_dir, *extra):
    return ['--preset', 'tiny', '--run.out_dir', str(out_dir), *map(str, extra)]


def rows(out_dir):
    with open(Path(out_dir) / CSV_NAME, newline='') as f:
        return [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in csv.DictReader(f)]


def digest(out_dir):
    return parameter_digest(DiffusionPolicyActor.from_checkpoint(Path(out_dir) / CKPT_NAME))


def test_command_line_overrides_the_preset(capsys):
    cfg, print_only = resolve_config(['--preset', 'demo', '--run.seed', '3', '--ppo.ft_steps', '4',
                                      '--env.scenarios', 'test_straight', 'test_traffic',
                                      '--encoder.pretrain', 'false', '--env.sim.camera.fx', 'none'])
    assert not print_only and cfg.run.seed == 3 and cfg.ppo.ft_steps == 4 and cfg.n_ft_steps == 4
    assert cfg.env.scenarios == ('test_straight', 'test_traffic') and cfg.encoder.pretrain is False
    assert cfg.actor.diffusion.n_steps == 10 and cfg.actor.encoder.image_size == (32, 32)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    default, _ = resolve_config([])
    assert default.actor.encoder.d_model == 512 and default.actor.diffusion.n_steps == 50  # the paper's sizes
    with pytest.raises(SystemExit):
        resolve_config(['--preset', 'demo', '--ppo.ft_steps', '11'])  # K' > K
    capsys.readouterr()
    main(['--preset', 'tiny', '--print-config'])
    assert json.loads(capsys.readouterr().out)['run']['n_envs'] == 2


def test_two_iterations_write_csv_png_and_a_loadable_checkpoint(tmp_path):
    out = tmp_path / 'run'
    main(tiny_args(out, '--run.eval_episodes', 2, '--encoder.pretrain', 'true'))
    log = rows(out)
    assert [int(r['iteration']) for r in log] == [1, 2] and int(log[-1]['env_steps']) == 16
    assert float(log[-1]['step_reward_mean']) > 0 and log[-1]['approx_kl'] != ''
    assert (out / PNG_NAME).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    payload = torch.load(out / CKPT_NAME, weights_only=True)   # plain data only
    extra = payload['extra']
    assert extra['iteration'] == 2 and set(extra['optimizers']) == {'policy', 'value'}
    assert isinstance(extra['ranks'][0]['rng']['rollout'], torch.Tensor)
    ev = json.loads((out / 'eval.json').read_text())
    assert ev['before_episodes'] == ev['after_episodes'] == 2
    assert sorted(p.name for p in out.iterdir() if p.name.startswith('.')) == []  # no temp files left


def test_resume_continues_exactly(tmp_path):
    """... and TensorBoard (on by default) changes nothing: the split run writes no events."""
    straight, split = tmp_path / 'straight', tmp_path / 'split'
    main(tiny_args(straight, '--run.iterations', 4, '--run.tensorboard_images_every', 3))
    main(tiny_args(split, '--run.iterations', 2, '--run.tensorboard', 'false'))
    main(['--run.out_dir', str(split), '--run.resume', 'auto', '--run.iterations', '4'])
    assert rows(split) == rows(straight)
    assert digest(split) == digest(straight)
    payload = torch.load(split / CKPT_NAME, weights_only=True)
    assert payload['extra']['iteration'] == 4
    assert not (split / 'tb').exists()
    tb = read_tb(straight / 'tb')
    numeric = [k for k in CSV_FIELDS if k != 'iteration' and k != 'aux_label_mse']   # (NaN without the aux loss)
    assert set(numeric) <= set(tb.scalars)
    log = rows(straight)
    assert [s for s, _ in tb.scalars['env_steps']] == [int(r['env_steps']) for r in log]
    assert [v for _, v in tb.scalars['value_loss']] == pytest.approx([float(r['value_loss']) for r in log])
    # the rollout's frames with their plans: the first iteration, every 3rd and the last
    assert [s for s, _, _ in tb.images['rollout/frames_and_plans']] == [8, 24, 32]
    _, width, height = tb.images['rollout/frames_and_plans'][0]
    assert width > 4 * height > 0   # TB_FRAMES frames side by side


def test_a_stop_request_ends_after_the_iteration_with_a_checkpoint_and_resume_is_exact(tmp_path):
    class Requested:  # what GracefulStop looks like once Ctrl-C / SIGTERM arrived
        requested = True

    straight, stopped = tmp_path / 'straight', tmp_path / 'stopped'
    main(tiny_args(straight, '--run.iterations', 3, '--run.checkpoint_every', 0))
    cfg, _ = resolve_config(tiny_args(stopped, '--run.iterations', 3, '--run.checkpoint_every', 0,
                                      '--run.eval_episodes', 2))
    summary = train(cfg, Requested())
    assert summary['stopped_at'] == 1
    assert 'before_return_mean' in summary['eval'] and 'after_return_mean' not in summary['eval']
    assert torch.load(stopped / CKPT_NAME, weights_only=True)['extra']['iteration'] == 1
    main(['--run.out_dir', str(stopped), '--run.resume', 'auto'])
    assert rows(stopped) == rows(straight) and digest(stopped) == digest(straight)


def test_ctrl_c_stops_the_process_after_its_iteration_with_one_line_130_and_a_checkpoint_that_resumes(tmp_path):
    """The command as a process: SIGINT while it trains -> the iteration finishes, the checkpoint is
    written, one line names the signal, exit 130, no traceback; the checkpoint loads and resumes."""
    import signal
    import sys
    import time

    out = tmp_path / 'sigint'
    from signal_helpers import start_until, stop_with
    proc, lines = start_until([sys.executable, '-m', 'i2d_policy.train_dpa',
                               *tiny_args(out, '--run.iterations', 1000, '--run.checkpoint_every', 0,
                                          '--run.eval_episodes', 0, '--run.threads', 1)],
                              lambda line: line.startswith('it '))
    t0 = time.monotonic()
    text, _ = stop_with(proc, lines, signal.SIGINT)
    assert proc.returncode == 130, text
    assert 'Traceback' not in text, text
    stops = [ln for ln in text.splitlines() if 'stopped on' in ln]
    assert len(stops) == 1 and stops[0].startswith('train_dpa: stopped on SIGINT after iteration '), text
    done = torch.load(out / CKPT_NAME, weights_only=True)['extra']['iteration']
    assert stops[0].startswith(f'train_dpa: stopped on SIGINT after iteration {done}:')
    assert len(rows(out)) == done
    print(f'train_dpa stopped {time.monotonic() - t0:.1f} s after SIGINT, at iteration {done}')
    main(['--run.out_dir', str(out), '--run.resume', 'auto', '--run.iterations', str(done + 1)])
    assert torch.load(out / CKPT_NAME, weights_only=True)['extra']['iteration'] == done + 1
    assert [int(r['iteration']) for r in rows(out)] == list(range(1, done + 2))


def test_resume_refuses_a_corrupt_or_foreign_checkpoint(tmp_path, capsys):
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(b'not a checkpoint at all')
    with pytest.raises(SystemExit, match='cannot resume: .*not a readable DPA checkpoint'):
        main(tiny_args(tmp_path / 'r', '--run.resume', bad))
    with pytest.raises(SystemExit, match='cannot resume: .*no checkpoint'):
        main(tiny_args(tmp_path / 'r', '--run.resume', tmp_path / 'missing.pt'))
    plain = DiffusionPolicyActor(TrainConfig.tiny().actor).save(tmp_path / 'weights_only.pt')
    with pytest.raises(SystemExit, match='without training state'):
        main(tiny_args(tmp_path / 'r', '--run.resume', plain))
    out = tmp_path / 'run'
    main(tiny_args(out, '--run.iterations', 1))
    with pytest.raises(SystemExit, match='ppo.lr_policy'):
        main(tiny_args(out, '--run.resume', 'auto', '--ppo.lr_policy', '0.1'))


def test_evaluate_is_deterministic_and_counts_episodes():
    cfg = TrainConfig.tiny()
    cfg.env.scenarios = ('test_straight',)
    actor = DiffusionPolicyActor(cfg.actor)
    a = evaluate(actor, cfg.env, episodes=3, seed=4, n_envs=2)
    b = evaluate(actor, cfg.env, episodes=3, seed=4, n_envs=2)
    assert len(a) == 3 and a == b
    assert all(r.scenario == 'test_straight' for r in a)


def test_ppo_all_reduce_hook_sees_the_gradients():
    """ppo_update applies all_reduce to the gradients before stepping: zeroing them freezes the policy."""
    actor = DiffusionPolicyActor(tiny_dpa_config(n_steps=3)).eval()
    states = torch.randn(6, 32)
    out = actor.predict_action(state=states, seed=0, eta=1.0, return_chain=True)
    batch = RolloutBatch.from_predictions([out], torch.randn(1, 6), torch.zeros(1, 6), torch.zeros(1, 6), eta=1.0)
    cfg = PPOConfig(n_epochs=2, minibatch_size=6, lr_policy=1e-2, lr_value=1e-2, target_kl=10.0)
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    calls = []

    def zero(t):
        calls.append(t.numel())
        return t.zero_()

    ppo_update(actor, actor.sampler, batch, cfg, make_optimizers(actor, cfg), all_reduce=zero)
    assert calls and all(torch.equal(before[k], v) for k, v in actor.state_dict().items())
    ppo_update(actor, actor.sampler, batch, cfg, make_optimizers(actor, cfg), all_reduce=lambda t: t)
    assert not all(torch.equal(before[k], v) for k, v in actor.state_dict().items())


@pytest.mark.skipif(shutil.which('torchrun') is None, reason='torchrun is not on PATH')
def test_torchrun_two_ranks_keep_identical_parameters(tmp_path):
    out = tmp_path / 'ddp'
    env = dict(os.environ)
    src = [str(p) for p in sorted((REPO / 'src').iterdir()) if (p / 'setup.py').exists()]
    env['PYTHONPATH'] = os.pathsep.join(src + [env.get('PYTHONPATH', '')])
    env['OMP_NUM_THREADS'] = '1'
    cmd = ['torchrun', '--standalone', '--nproc_per_node', '2', '-m', 'i2d_policy.train_dpa',
           *tiny_args(out, '--run.device', 'cpu')]
    proc = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ranks = json.loads((out / 'ranks.json').read_text())
    assert ranks['world_size'] == 2 and len(ranks['digests']) == 2 and ranks['identical']
    log = rows(out)
    assert len(log) == 2 and int(log[-1]['env_steps']) == 2 * 2 * 2 * 4   # iterations x ranks x envs x steps
    assert len(torch.load(out / CKPT_NAME, weights_only=True)['extra']['ranks']) == 2
    assert digest(out) == ranks['digests'][0]


def test_e2e_preset_trains_the_conv_encoder_and_keeps_actors_at_budgets(tmp_path):
    """The end-to-end preset (conv backbone trained by PPO, env-step minibatches), shrunk: the
    encoder's weights move, and an actor is kept at every budget crossed."""
    out = tmp_path / 'e2e'
    cfg, _ = resolve_config(['--preset', 'e2e', '--run.out_dir', str(out), '--run.iterations', '2',
                             '--run.rollout_steps', '4', '--run.n_envs', '2', '--run.actor_every_steps', '8',
                             '--actor.encoder.image_size', '32', '32', '--env.sim.camera.width', '32',
                             '--env.sim.camera.height', '32', '--env.scenarios', 'test_traffic',
                             '--ppo.n_epochs', '1', '--actor.diffusion.n_steps', '3',
                             '--actor.encoder.conv.channels', '8', '16', '16', '--actor.encoder.conv.features', '32'])
    assert cfg.actor.encoder.backbone_type == 'conv' and cfg.encoder.freeze == 'none' and cfg.ppo.train_encoder
    torch.manual_seed(cfg.run.seed)
    start = DiffusionPolicyActor(cfg.actor).encoder.backbone.convs[0].weight.clone()
    train(cfg)
    actor = DiffusionPolicyActor.from_checkpoint(out / CKPT_NAME)
    assert not torch.equal(start, actor.encoder.backbone.convs[0].weight)
    kept = sorted(p.name for p in (out / 'actors').iterdir())
    assert kept == ['actor_0000008.pt', 'actor_0000016.pt']
    assert DiffusionPolicyActor.from_checkpoint(out / 'actors' / kept[0]).cfg == actor.cfg


def test_auxiliary_label_loss_run_logs_it_and_resumes_exactly(tmp_path, capsys):
    """--ppo.aux_label_coef: the rollout carries the simulator's driving-state labels, the log a
    falling label MSE, the checkpoint the head, and a resumed run equals a straight one."""
    small = ['--preset', 'e2e', '--run.rollout_steps', '4', '--run.n_envs', '2', '--run.actor_every_steps', '0',
             '--actor.encoder.image_size', '32', '32', '--env.sim.camera.width', '32',
             '--env.sim.camera.height', '32', '--env.scenarios', 'test_traffic', '--ppo.n_epochs', '1',
             '--actor.diffusion.n_steps', '3', '--actor.encoder.conv.channels', '8', '16', '16',
             '--actor.encoder.conv.features', '32', '--ppo.aux_label_coef', '1.0']
    straight, split = tmp_path / 'straight', tmp_path / 'split'
    main([*small, '--run.out_dir', str(straight), '--run.iterations', '3'])
    main([*small, '--run.out_dir', str(split), '--run.iterations', '2'])
    main([*small, '--run.out_dir', str(split), '--run.iterations', '3', '--run.resume', 'auto'])
    log = rows(straight)
    assert all(float(r['aux_label_mse']) > 0 for r in log)
    assert rows(split) == log and digest(split) == digest(straight)
    assert 'label_head' in torch.load(straight / CKPT_NAME, weights_only=True)['extra']
    with pytest.raises(SystemExit):   # a usage error: the label loss shapes an encoder that must train
        resolve_config([*small, '--run.out_dir', str(tmp_path / 'x'), '--encoder.freeze', 'all'])
    assert 'aux_label_coef' in capsys.readouterr().err


def test_init_actor_keeps_or_fits_the_auxiliary_label_head(tmp_path, capsys):
    """--run.init_actor with the label loss: a run's checkpoint.pt brings its head; an actor file
    (no head) gets one fitted to its states on the first rollout, so its first label MSE is the
    fit's, not a random head's."""
    small = ['--preset', 'e2e', '--run.rollout_steps', '4', '--run.n_envs', '2', '--run.actor_every_steps', '8',
             '--actor.encoder.image_size', '32', '32', '--env.sim.camera.width', '32',
             '--env.sim.camera.height', '32', '--env.scenarios', 'test_traffic', '--ppo.n_epochs', '1',
             '--actor.diffusion.n_steps', '3', '--actor.encoder.conv.channels', '8', '16', '16',
             '--actor.encoder.conv.features', '32', '--ppo.aux_label_coef', '1.0']
    trained = tmp_path / 'trained'
    main([*small, '--run.out_dir', str(trained), '--run.iterations', '2'])
    capsys.readouterr()
    main([*small, '--run.out_dir', str(tmp_path / 'from_run'), '--run.iterations', '1',
          '--run.init_actor', str(trained / CKPT_NAME)])
    assert '[init] auxiliary label head from' in capsys.readouterr().out
    main([*small, '--run.out_dir', str(tmp_path / 'fresh'), '--run.iterations', '1'])
    main([*small, '--run.out_dir', str(tmp_path / 'from_actor'), '--run.iterations', '1',
          '--run.init_actor', str(trained / 'actors' / 'actor_0000008.pt')])
    out = capsys.readouterr().out
    assert '[init] auxiliary label head fitted' in out, out
    fitted = float(out.split('[init] auxiliary label head fitted')[1].split('MSE')[1].split()[0])
    random_head = float(rows(tmp_path / 'fresh')[0]['aux_label_mse'])
    assert fitted < 0.5 * random_head, (fitted, random_head)


def test_label_head_fit_recovers_a_linear_map():
    from i2d_policy.encoder_pretraining import StateLabelHead
    g = torch.Generator().manual_seed(0)
    states = torch.randn(200, 6, generator=g)
    w, b = torch.randn(6, 3, generator=g), torch.randn(3, generator=g)
    head = StateLabelHead(6, 3)
    mse = head.fit_(states, states @ w + b, ridge=1e-6)
    assert mse < 1e-6 and torch.allclose(head.linear.weight, w.T, atol=1e-3)
    with pytest.raises(ValueError, match='labels'):
        head.fit_(states, torch.zeros(200, 2))


def test_train_in_a_given_env_is_the_same_loop(tmp_path):
    """train(make_env=...): PPO in any PolicyEnv (the imagination's, in Algorithm 1). Handing it
    the simulator env it would build itself gives the same run; a wrong frame size is refused."""
    from i2d_policy.policy_env import SimPolicyEnv
    own, given = tmp_path / 'own', tmp_path / 'given'
    train(resolve_config(tiny_args(own))[0])
    cfg = resolve_config(tiny_args(given))[0]
    train(cfg, make_env=lambda n, p, space, rank: SimPolicyEnv(n, config=cfg.env, context_length=p,
                                                               action_space=space, rank=rank, split='train'))
    assert rows(given) == rows(own) and digest(given) == digest(own)

    class Wrong:
        obs_shape = (3, 3, 16, 16)
    with pytest.raises(ValueError, match='observations'):
        train(resolve_config(tiny_args(tmp_path / 'wrong'))[0], make_env=lambda *a: Wrong())


def test_linear_learning_rate_schedule_is_logged_and_resumes_exactly(tmp_path):
    """--ppo.lr_schedule linear: the rate of each update follows the steps collected before it
    (logged as lr_policy), and a run split by a resume equals a straight one."""
    small = ['--preset', 'tiny', '--ppo.lr_schedule', 'linear', '--ppo.lr_anneal_env_steps', '16',
             '--ppo.lr_final_frac', '0.25']
    straight, split = tmp_path / 'straight', tmp_path / 'split'
    main([*small, '--run.out_dir', str(straight), '--run.iterations', '3'])
    main([*small, '--run.out_dir', str(split), '--run.iterations', '2'])
    main([*small, '--run.out_dir', str(split), '--run.iterations', '3', '--run.resume', 'auto'])
    log = rows(straight)
    per_iter = int(log[0]['env_steps'])
    lr0 = TrainConfig.tiny().ppo.lr_policy
    for r in log:
        before = int(r['env_steps']) - per_iter
        want = lr0 * (1.0 - 0.75 * min(1.0, before / 16))
        assert float(r['lr_policy']) == pytest.approx(want, rel=1e-9)
    assert float(log[-1]['lr_policy']) < float(log[0]['lr_policy'])
    assert rows(split) == log and digest(split) == digest(straight)


def test_init_actor_starts_a_fresh_run_from_trained_weights_and_refuses_a_misfit(tmp_path):
    trained = tmp_path / 'trained'
    main(tiny_args(trained, '--run.iterations', 2))
    fresh = tmp_path / 'fresh'
    main(tiny_args(fresh, '--run.iterations', 1, '--ppo.lr_policy', 0, '--ppo.lr_value', 0))
    tuned = tmp_path / 'tuned'   # zero learning rates: the run's weights stay those it started from
    main(tiny_args(tuned, '--run.iterations', 1, '--ppo.lr_policy', 0, '--ppo.lr_value', 0,
                   '--run.init_actor', trained / CKPT_NAME))
    assert digest(tuned) == digest(trained) != digest(fresh)
    assert json.loads((tuned / 'config.json').read_text())['run']['init_actor'] == str(trained / CKPT_NAME)
    with pytest.raises(SystemExit, match='cannot start from run.init_actor: .*does not match'):
        main(tiny_args(tmp_path / 'misfit', '--run.init_actor', trained / CKPT_NAME, '--actor.unet.dim', 16))
    with pytest.raises(SystemExit, match='cannot start from run.init_actor'):
        main(tiny_args(tmp_path / 'missing', '--run.init_actor', tmp_path / 'nothing.pt'))


def test_weight_average_is_kept_beside_the_actors_and_resumes_exactly(tmp_path):
    """--run.ema_decay: actors/ema_<steps>.pt hold the moving average of the weights (between the
    start's and the current ones), checkpoint.pt keeps it, and a resumed run equals a straight one."""
    avg = ['--run.ema_decay', '0.5', '--run.actor_every_steps', '16']
    straight, split = tmp_path / 'straight', tmp_path / 'split'
    main(tiny_args(straight, '--run.iterations', 4, *avg))
    main(tiny_args(split, '--run.iterations', 2, *avg))
    main(['--run.out_dir', str(split), '--run.resume', 'auto', '--run.iterations', '4'])
    assert rows(split) == rows(straight)
    names = sorted(p.name for p in (straight / 'actors').iterdir())
    assert names == ['actor_0000016.pt', 'actor_0000032.pt', 'ema_0000016.pt', 'ema_0000032.pt'], names
    for run in (straight, split):
        last = DiffusionPolicyActor.from_checkpoint(run / 'actors' / 'ema_0000032.pt')
        assert parameter_digest(last) != parameter_digest(DiffusionPolicyActor.from_checkpoint(
            run / 'actors' / 'actor_0000032.pt'))   # an average, not the last iterate
    assert (parameter_digest(DiffusionPolicyActor.from_checkpoint(split / 'actors' / 'ema_0000032.pt'))
            == parameter_digest(DiffusionPolicyActor.from_checkpoint(straight / 'actors' / 'ema_0000032.pt')))
    payload = torch.load(straight / CKPT_NAME, weights_only=True)
    ema, now = payload['extra']['ema'], payload['state_dict']
    assert set(ema) == set(now)   # with d = 0.5 over 4 updates: 1/16 the start's weights, not the current ones
    assert any(v.is_floating_point() and not torch.equal(ema[k], v) for k, v in now.items())
    with pytest.raises(SystemExit):
        main(tiny_args(tmp_path / 'bad', '--run.ema_decay', '1.0'))
