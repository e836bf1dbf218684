"""SB3 PPO / DQN baselines over SimPolicyEnv (i2d_policy.sb3_baselines): tiny sizes, < 60 s in all."""
import csv
import json

import numpy as np
import pytest
import torch
from gymnasium import spaces

from i2d_policy import sb3_baselines as sb
from i2d_policy.actions import DEFAULT_ACTION_SPACE as A
from i2d_policy.evaluate_policy import run_episodes
from i2d_policy.policy_env import SimEnvConfig, SimPolicyEnv
from tb_check import read_tb

SIZE = (32, 32)
P = 3
PPO_HP = dict(n_steps=16, batch_size=16, n_epochs=1)
DQN_HP = dict(learning_starts=16, buffer_size=256, train_freq=2, target_update_interval=32)


def tiny_config(**kw):
    base = dict(algo='ppo', action_space='discrete', scenarios=('test_traffic',), image_size=SIZE, context_length=P,
                n_envs=2, seed=0, steps=64, eval_every=32, eval_episodes=2, eval_seeds=(1,), eval_envs=2,
                log_every=32, checkpoint_minutes=60.0, device='cpu', hyperparams=dict(PPO_HP))
    base.update(kw)
    return sb.BaselineConfig(**base)


def quiet(_msg):
    pass


# ------------------------------------------------------------------------------ spaces and shapes
def test_spaces_and_shapes():
    env = sb.SimVecEnv(2, ('test_straight',), SIZE, P, 'discrete', reward_scale=0.5)
    assert env.observation_space == spaces.Box(0, 255, (3 * (P + 1), *SIZE), np.uint8)
    assert env.action_space == spaces.Discrete(11)
    env.seed(3)
    obs = env.reset()
    assert obs.shape == (2, 12, 32, 32) and obs.dtype == np.uint8
    assert all(np.array_equal(obs[:, :3], obs[:, 3 * k:3 * k + 3]) for k in range(P + 1))  # padded first frame
    obs1, rew, done, infos = env.step(np.array([5, 5]))
    assert obs1.shape == obs.shape and rew.shape == (2,) and rew.dtype == np.float32
    assert done.dtype == bool and len(infos) == 2 and not done.any()
    assert np.array_equal(obs1[:, :9], obs[:, 3:])  # the window slides by one frame (3 channels)
    env.close()
    md = sb.SimVecEnv(1, ('test_straight',), SIZE, 1, 'multidiscrete')
    assert md.action_space == spaces.MultiDiscrete([11] * 9)
    assert md.observation_space.shape == (6, 32, 32)
    md.close()
    with pytest.raises(ValueError, match='channel-last'):
        sb.make_spaces('discrete', (16, 16), 7)          # 24 channels > 16 pixels
    with pytest.raises(ValueError, match='NatureCNN needs'):
        sb.resolve_cnn('nature', SIZE)
    assert sb.resolve_cnn('auto', SIZE) == 'small' and sb.resolve_cnn('auto', (64, 64)) == 'nature'


def test_frames_to_obs_is_the_channel_stack_oldest_first():
    frames = torch.randint(0, 256, (2, 4, 3, 8, 8), dtype=torch.uint8)
    obs = sb.frames_to_obs(frames)
    assert obs.shape == (2, 12, 8, 8)
    for k in range(4):
        assert np.array_equal(obs[:, 3 * k:3 * k + 3], frames[:, k].numpy())


def test_constant_slope_mapping():
    bins = sb.actions_to_bins(np.array([0, 5, 10]), 'discrete', 3)
    assert bins.shape == (3, A.horizon) and bins.dtype == np.int64
    assert (bins == np.array([[0], [5], [10]])).all()
    wp = A.dy_to_waypoints(A.bins_to_dy(bins[2]))      # a straight line of slope dY / dX
    assert np.allclose(wp[:, 1] / wp[:, 0], A.bin_centres[10])
    plan = np.arange(18).reshape(2, 9) % 11
    assert np.array_equal(sb.actions_to_bins(plan, 'multidiscrete', 2), plan)
    with pytest.raises(ValueError, match='out of range'):
        sb.actions_to_bins(np.array([11, 0]), 'discrete', 2)
    with pytest.raises(ValueError, match='multidiscrete actions must be'):
        sb.actions_to_bins(np.zeros((2, 5), int), 'multidiscrete', 2)


def test_terminal_observation_and_truncation_match_sim_policy_env():
    """Side by side with a bare SimPolicyEnv on the same schedule and plans: sub-env 0 steers hard
    left (off road: terminated), sub-env 1 keeps the lane to the route's end (truncated)."""
    scale = 0.25
    env = sb.SimVecEnv(2, ('test_straight',), SIZE, P, 'discrete', reward_scale=scale)
    ref = SimPolicyEnv(2, config=SimEnvConfig.with_camera(*SIZE, scenarios=('test_straight',)), context_length=P)
    env.seed(7)
    obs = env.reset()
    robs = ref.reset(7)
    assert np.array_equal(obs, sb.frames_to_obs(robs))
    seen = {'terminated': False, 'truncated': False}
    for _ in range(40):
        obs, rew, done, infos = env.step(np.array([10, A.zero_bin]))
        robs, rrew, rterm, rtrunc, rinfo = ref.step(sb.actions_to_bins(np.array([10, A.zero_bin]), 'discrete', 2))
        assert np.array_equal(obs, sb.frames_to_obs(robs))
        assert np.allclose(rew, rrew.numpy() * scale)
        assert np.array_equal(done, (rterm | rtrunc).numpy())
        for i in range(2):
            assert infos[i]['TimeLimit.truncated'] == bool(rtrunc[i] and not rterm[i])
            if done[i]:
                ep = rinfo['episode'][i]
                assert np.array_equal(infos[i]['terminal_observation'], sb.frames_to_obs(rinfo['final_obs'])[i])
                assert infos[i]['episode']['r'] == pytest.approx(ep.episode_return)
                assert infos[i]['episode']['route_completion'] == ep.route_completion
                assert infos[i]['is_success'] == ep.success == infos[i]['episode']['success']
                assert infos[i]['episode']['l'] >= 1 and ep.seed % 2 == 0     # a training-split start
                seen['terminated' if rterm[i] else 'truncated'] = True
            else:
                assert 'terminal_observation' not in infos[i] and 'episode' not in infos[i]
        if all(seen.values()):
            break
    assert all(seen.values()), seen
    assert len(env.ended_episodes) >= 2
    env.close()
    ref.close()


def test_training_env_uses_the_train_split_and_refuses_eval_starts():
    env = sb.make_training_env(tiny_config())
    assert env.split == 'train' and env.sim.split == 'train'
    env.close()
    ev = sb.SimVecEnv(1, ('test_straight',), SIZE, 0, 'discrete', split='eval')  # allowed for evaluation...
    ev.seed(0)
    ev.reset()
    for _ in range(60):
        if ev.step(np.array([10]))[2].any():
            break
    assert ev.ended_episodes and ev.ended_episodes[0].seed % 2 == 1
    with pytest.raises(ValueError, match='evaluation starts'):   # ...but the trainer refuses its episodes
        sb.drain_training_episodes(ev)
    ev.close()


# ------------------------------------------------------------------------------ learning
@pytest.mark.parametrize('algo, hp', [('ppo', PPO_HP), ('dqn', DQN_HP)])
def test_short_learn(algo, hp):
    cfg = sb.finalize_config(tiny_config(algo=algo, hyperparams=hp))
    env = sb.make_training_env(cfg)
    model = sb.build_model(cfg, env, 'cpu')
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(64)
    assert model.num_timesteps >= 64
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters()))  # it updated
    assert all(e.seed % 2 == 0 for e in env.ended_episodes)
    env.close()


def test_dqn_refuses_multidiscrete():
    with pytest.raises(ValueError, match='DQN needs a Discrete action space'):
        tiny_config(algo='dqn', action_space='multidiscrete', hyperparams={})
    assert sb.main(['train', '--algo', 'dqn', '--action-space', 'multidiscrete', '--out', '/nonexistent/x']) == 2


def test_hyperparams_are_sb3_defaults_unless_given():
    hp = sb.resolve_hyperparams('ppo', {'n_steps': 32}, 1000)
    assert hp['n_steps'] == 32 and hp['learning_rate'] == 3e-4 and hp['n_epochs'] == 10 and hp['gamma'] == 0.99
    dqn = sb.resolve_hyperparams('dqn', {}, 100_000)
    assert dqn['buffer_size'] == 100_000 and dqn['target_update_interval'] == 10000
    with pytest.raises(ValueError, match='no settable hyperparameter'):
        sb.resolve_hyperparams('dqn', {'n_epochs': 3}, 10)


# ------------------------------------------------------------------------------ train, save, load, resume
def test_train_writes_curve_and_checkpoint_and_load_gives_identical_actions(tmp_path):
    out = tmp_path / 'run'
    cfg = tiny_config(action_space='multidiscrete', steps=64)
    res = sb.train(cfg, out, log=quiet)
    assert res['num_timesteps'] == 64 and not res['stopped']
    for name in ('config.json', 'checkpoint.pt', 'curve.csv', 'curve.png', 'train_log.csv', 'eval_episodes.jsonl'):
        assert (out / name).exists(), name
    rows = list(csv.DictReader(open(out / 'curve.csv')))
    assert sorted({int(r['online_steps']) for r in rows}) == [0, 32, 64]
    assert {'online_steps', 'scenario', 'success_rate', 'route_completion', 'infractions_per_km', 'return_mean',
            'return_std'} <= set(rows[0])
    assert all(int(r['episodes']) == 2 for r in rows)
    tb = read_tb(out / 'tb')   # TensorBoard, on by default: SB3's own logger, the progress rows, the evaluations
    assert {'rollout/ep_rew_mean', 'time/fps'} <= set(tb.scalars)   # SB3's (its train/ ones from the 3rd rollout on)
    assert {'progress/steps_per_s', 'progress/return_mean', 'progress/approx_kl'} <= set(tb.scalars)
    assert [s for s, _ in tb.scalars['eval/test_traffic/route_completion']] == [0, 32, 64]
    assert [v for _, v in tb.scalars['eval/test_traffic/route_completion']] == pytest.approx(
        [float(r['route_completion']) for r in rows if r['scenario'] == 'test_traffic'], abs=1e-3)
    stored = json.load(open(out / 'config.json'))
    assert stored['algo'] == 'ppo' and stored['action_space'] == 'multidiscrete' and stored['cnn'] == 'small'
    assert stored['hyperparams']['n_steps'] == 16 and stored['hyperparams']['gamma'] == 0.99

    data = torch.load(out / 'checkpoint.pt', weights_only=True)   # plain data only
    assert data['format'] == 'i2d_sb3_baseline' and data['num_timesteps'] == 64

    plan, p, size = sb.sb3_plan(out)
    assert p == P and size == SIZE
    model = res['model']
    obs = torch.randint(0, 256, (3, P + 1, 3, *SIZE), dtype=torch.uint8)
    want, _ = model.predict(sb.frames_to_obs(obs), deterministic=True)
    assert np.array_equal(plan(obs, None), want)
    # sb3_plan through the project's evaluation loop, on the eval split
    eps = run_episodes(plan, SimEnvConfig.with_camera(*size, scenarios=('test_traffic',)), 2, seed=5, n_envs=2,
                       context_length=p)
    assert len(eps) == 2 and all(e.seed % 2 == 1 for e in eps)


def test_resume_continues_num_timesteps_and_refuses_changes(tmp_path):
    out = tmp_path / 'run'
    sb.train(tiny_config(algo='dqn', hyperparams=DQN_HP, steps=48, eval_every=0, tensorboard=False), out,
             log=quiet, eval_at_start=False)
    first = torch.load(out / 'checkpoint.pt', weights_only=True)
    assert first['num_timesteps'] == 48 and not (out / 'tb').exists()
    with pytest.raises(ValueError, match='exists: continue it with --resume'):
        sb.train(tiny_config(algo='dqn', hyperparams=DQN_HP, steps=96), out, log=quiet)
    with pytest.raises(ValueError, match=r"cannot change \['algo'"):
        sb.train(tiny_config(algo='ppo', steps=96), out, resume=True, log=quiet)
    lines = []
    res = sb.train(tiny_config(algo='dqn', hyperparams={}, steps=96, eval_every=0), out, resume=True,
                   log=lines.append)
    assert res['num_timesteps'] == 96 and any('resumed' in s for s in lines)
    second = torch.load(out / 'checkpoint.pt', weights_only=True)
    assert second['num_timesteps'] == 96 and second['n_calls'] > first['n_calls']
    assert json.loads(second['config'])['hyperparams']['buffer_size'] == 256
    assert any(not torch.equal(first['policy'][k], second['policy'][k]) for k in first['policy'])
    tb = read_tb(out / 'tb')   # the resumed session's events (TensorBoard on again) continue at its steps
    assert min(s for s, _ in tb.scalars['progress/steps_per_s']) > 48 and 'rollout/exploration_rate' in tb.scalars
    # the CLI path: resume with only --out / --steps, without TensorBoard: no new event file
    assert sb.main(['train', '--out', str(out), '--resume', '--steps', '112', '--eval-every', '0',
                    '--eval-episodes', '1', '--eval-seeds', '1', '--eval-envs', '1', '--no-tensorboard']) == 0
    assert torch.load(out / 'checkpoint.pt', weights_only=True)['num_timesteps'] == 112
    assert read_tb(out / 'tb').files == tb.files


def test_corrupt_or_foreign_checkpoints_are_refused_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match='no such checkpoint'):
        sb.load_checkpoint(tmp_path / 'missing.pt')
    bad = tmp_path / 'corrupt.pt'
    bad.write_bytes(b'not a checkpoint at all')
    with pytest.raises(ValueError, match='not a readable SB3-baseline checkpoint'):
        sb.sb3_plan(bad)
    other = tmp_path / 'dpa.pt'
    torch.save({'actor': {}, 'iteration': 3}, other)
    with pytest.raises(ValueError, match='not an SB3-baseline checkpoint'):
        sb.sb3_plan(other)
    zipped = tmp_path / 'model.zip'
    zipped.write_bytes(b'PK')
    with pytest.raises(ValueError, match='not loaded'):
        sb.sb3_plan(zipped)
    evil = tmp_path / 'pickled.pt'     # an object that would run code when unpickled: refused, not run
    torch.save({'format': 'i2d_sb3_baseline', 'payload': _Boom()}, evil)
    with pytest.raises(ValueError, match='not a readable'):
        sb.load_checkpoint(evil)
    wrong = tmp_path / 'wrong.pt'      # the right tag, but weights of another model
    cfg = tiny_config()
    torch.save({'format': 'i2d_sb3_baseline', 'version': 1, 'config': json.dumps(cfg.to_dict()),
                'policy': {'w': torch.zeros(2)}, 'num_timesteps': 0}, wrong)
    with pytest.raises(ValueError, match='does not fit'):
        sb.sb3_plan(wrong)
    assert sb.main(['evaluate', str(bad)]) == 2


def test_sigterm_stops_the_command_with_one_line_143_and_a_checkpoint_that_resumes(tmp_path):
    """`train_sb3 train` as a process: SIGTERM while it learns -> one line, exit 143, no traceback;
    the checkpoint loads and `--resume` continues it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / 'run'
    args = ['train', '--out', str(out), '--algo', 'ppo', '--action-space', 'discrete', '--scenarios', 'test_traffic',
            '--envs', '2', '--image-size', *map(str, SIZE), '--context-length', str(P), '--eval-every', '0',
            '--no-eval-at-start', '--log-every', '8', '--device', 'cpu', '--threads', '1',
            '--n-steps', '16', '--batch-size', '16', '--n-epochs', '1']
    from signal_helpers import start_until, stop_with
    proc, lines = start_until([sys.executable, '-m', 'i2d_policy.sb3_baselines', *args, '--steps', '100000'],
                              lambda line: '/100000 steps' in line)
    text, _ = stop_with(proc, lines, signal.SIGTERM)
    assert proc.returncode == 143, text
    assert 'Traceback' not in text, text
    stops = [ln for ln in text.splitlines() if 'stopped on' in ln]
    assert len(stops) == 1 and stops[0].startswith('train_sb3: stopped on SIGTERM at '), text
    data, _ = sb.load_checkpoint(out / 'checkpoint.pt')
    done = int(data['num_timesteps'])
    assert done % 32 == 0   # PPO: the start of the rollout in progress (16 steps x 2 envs)
    assert sb.main([*args, '--steps', str(done + 32), '--resume']) == 0
    assert int(sb.load_checkpoint(out / 'checkpoint.pt')[0]['num_timesteps']) == done + 32


class _Boom:
    def __reduce__(self):
        return (print, ('unpickled!',))


def test_ppo_stop_inside_a_rollout_checkpoints_the_rollout_start(tmp_path):
    """SIGTERM in the middle of PPO's second rollout (steps 32..64): the checkpoint records step 32
    (nothing collected-but-unlearned is counted), and the resumed run finishes the budget."""
    import os
    import signal
    out = tmp_path / 'run'

    def log(msg):
        if '      40/64 steps' in msg:
            os.kill(os.getpid(), signal.SIGTERM)   # GracefulStop turns it into a stop request
    res = sb.train(tiny_config(steps=64, eval_every=0, log_every=8), out, log=log, eval_at_start=False)
    assert res['stopped'] and res['num_timesteps'] >= 40
    data = torch.load(out / 'checkpoint.pt', weights_only=True)
    assert data['num_timesteps'] == 32 and data['n_updates'] == 1   # one update (n_epochs 1) so far
    res = sb.train(tiny_config(steps=64, eval_every=0, log_every=8), out, resume=True, log=quiet)
    assert res['num_timesteps'] == 64 and not res['stopped']
