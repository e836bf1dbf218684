"""train_i2d: Algorithm 1 through the real graph (tiny preset), stopped and resumed at every stage;
a second iteration continuing both models; bad input refused with a clear message."""
from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from i2d_bringup import train_i2d as T
from i2d_bringup.drive import DEFAULT_TICKS_PER_POLICY_STEP, policy_steps
from tb_check import read_tb


class Stop:
    """What GracefulStop looks like to the trainers: ``requested`` turns true to stop."""

    def __init__(self) -> None:
        self.requested = False
        self.name = 'SIGINT'


def tiny_config(out: Path, **evaluate) -> T.I2DConfig:
    cfg = T.tiny()
    cfg.run.out_dir = str(out)
    if evaluate:
        for k, v in evaluate.items():
            setattr(cfg.evaluate, k, v)
    return cfg


def csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline='') as f:
        return list(csv.DictReader(f))


def bag_plan_count(bag: Path) -> int:
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        plans = [c for c in reader.connections if c.topic.lstrip('/') == 'plan']
        return sum(1 for _ in reader.messages(connections=plans))


@pytest.fixture(scope='module', autouse=True)
def _no_world_model_loss_plots():
    """train_world_model draws loss_curves.png at the end of every session (tested with it; 20-45 s
    of matplotlib per session on a loaded 2-core machine): not drawn here."""
    from i2d_world_model import train_world_model

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train_world_model, 'plot_log', lambda *a, **k: None)
        yield


@pytest.fixture(scope='module')
def finished_run(tmp_path_factory):
    """One tiny Algorithm-1 iteration, stopped after or inside each stage and resumed each time:
    after the collection (through the ROS graph), inside the world model's warm start (after step 1
    of 3), inside the PPO stage (after iteration 1 of 2) and by a crash at the start of the evaluation."""
    out = tmp_path_factory.mktemp('i2d') / 'run'
    cfg = lambda: tiny_config(out, every=1, episodes=1, envs=1)   # noqa: E731 (a fresh config per session)
    results, stop = [], Stop()
    with pytest.MonkeyPatch.context() as mp:
        collect = T.collect_experience

        def collect_then_stop(run, it, stop_request):
            rec = collect(run, it, stop_request)
            stop.requested = True      # the next stage is not started
            return rec
        mp.setattr(T, 'collect_experience', collect_then_stop)
        results.append(T.train_i2d(cfg(), stop))

        stop = Stop()
        mp.setattr(T, 'collect_experience', collect)   # must not run again: it is recorded
        trainer = T._run_world_model_trainer

        def world_model_stopped_after_one_step(args, stop_request):
            if args.resume is False:   # the first session of the warm start: stop after its first step
                stop.requested = True
            return trainer(args, stop_request)
        mp.setattr(T, '_run_world_model_trainer', world_model_stopped_after_one_step)
        results.append(T.train_i2d(cfg(), stop, resume=True))

        stop = Stop()
        make_env = T.make_imagination_env
        sessions = []

        def env_then_stop(*a, **k):
            sessions.append(1)
            if len(sessions) == 1:     # the first policy session stops after its first PPO iteration
                stop.requested = True
            return make_env(*a, **k)
        mp.setattr(T, 'make_imagination_env', env_then_stop)
        results.append(T.train_i2d(cfg(), stop, resume=True))

        stop = Stop()
        evaluate = T.evaluate_policy
        crashes = []

        def crash_once(run, it, stop_request):
            if not crashes:
                crashes.append(1)
                raise RuntimeError('simulated crash at the start of the evaluation')
            return evaluate(run, it, stop_request)
        mp.setattr(T, 'evaluate_policy', crash_once)
        with pytest.raises(RuntimeError, match='simulated crash'):
            T.train_i2d(cfg(), stop, resume=True)
        results.append(T.train_i2d(cfg(), stop, resume=True))
    return out, results


def test_one_iteration_through_the_graph_stopped_and_resumed_at_every_stage(finished_run):
    out, results = finished_run
    assert [r['finished'] for r in results] == [False, False, False, True]
    assert 'before world_model' in results[0]['stopped']
    assert 'world model at step 1 of 3' in results[1]['stopped']
    assert 'PPO at iteration 1 of 2' in results[2]['stopped']
    state = json.loads((out / T.STATE_NAME).read_text())
    assert state['finished'] and state['iteration'] == 2 and len(state['history']) == 1
    h = state['history'][0]
    assert set(T.STAGES) <= set(h)

    # (1) the online steps counted are the plans the graph recorded, and they fill the quota
    (call,) = h['collect']['calls']
    bag = out / call['bag']
    assert (bag / 'metadata.yaml').is_file()
    assert call['online_steps'] == h['collect']['online_steps'] == state['online_steps'] == bag_plan_count(bag)
    assert state['online_steps'] >= T.tiny().budget.rollout_online
    metrics = json.loads((out / 'collect' / bag.name / 'metrics.json').read_text())
    assert metrics['policy_steps'] == state['online_steps']
    assert all(e['seed'] % 2 == 0 for e in metrics['episodes'])        # training starts only

    # (2) the warm start: 3 steps, each trained once (stopped after step 1, resumed to 3)
    wm_steps = [int(r['step']) for r in csv_rows(out / 'world_model' / 'log.csv')]
    assert wm_steps == [1, 2, 3] and h['world_model']['steps'] == 3
    assert torch.load(out / 'world_model' / 'train_state.pt', weights_only=True)['step'] == 3
    assert (out / 'world_models' / 'wm_i0001.pt').is_file()

    # (3) 2 PPO iterations in imagination (stopped after 1, resumed), a new DPA snapshot
    assert [int(r['iteration']) for r in csv_rows(out / 'dpa' / 'train_log.csv')] == [1, 2]
    from i2d_policy.dpa import DiffusionPolicyActor
    from i2d_policy.train_dpa import parameter_digest

    ckpt = torch.load(out / 'dpa' / 'checkpoint.pt', weights_only=True)
    assert ckpt['extra']['iteration'] == 2 and ckpt['extra']['env_steps'] == 8
    first, trained = (DiffusionPolicyActor.from_checkpoint(out / 'policies' / f'dpa_i000{i}.pt') for i in (0, 1))
    assert parameter_digest(first) != parameter_digest(trained) and state['policy'] == 'policies/dpa_i0001.pt'

    # (4) the evaluation (redone after the crash) and the curve
    rows = csv_rows(out / T.CURVE_CSV)
    assert len(rows) == 1 and int(rows[0]['online_steps']) == state['online_steps'] and rows[0]['success_rate'] != ''
    assert int(rows[0]['ppo_iterations']) == 2 and int(rows[0]['world_model_steps']) == 3
    assert (out / T.CURVE_PNG).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    eval_eps = json.loads((out / 'eval' / 'i0001' / 'episodes.json').read_text())['episodes']
    assert eval_eps and all(e['episode_seed'] % 2 == 1 for e in eval_eps)   # evaluation starts only

    # one progress line per finished stage, each with a rate and an ETA
    lines = (out / T.PROGRESS_NAME).read_text().splitlines()
    for title in T.STAGE_TITLES.values():
        mine = [ln for ln in lines if title in ln]
        assert len(mine) == 1 and 'ETA' in mine[0], (title, lines)
    assert sum('stopped on request' in ln for ln in lines) == 3
    left = subprocess.run(['pgrep', '-f', str(out)], capture_output=True, text=True).stdout.split()
    assert not left, f'processes left running: {left}'
    assert not list(out.rglob('.*.tmp')), 'temporary files left behind'

    # TensorBoard (on by default): every stage's record against the online steps, the trainers' own events
    tb = read_tb(out / 'tb')
    for tag in ('collect/online_steps', 'collect/route_completion', 'world_model/loss', 'policy/imagined_return',
                'policy/ppo_iterations', 'evaluate/route_completion', 'evaluate/seconds'):
        assert [s for s, _ in tb.scalars[tag]] == [state['online_steps']], tag
    assert tb.scalars['evaluate/route_completion'][0][1] == pytest.approx(float(rows[0]['route_completion']))
    wm = read_tb(out / 'world_model' / 'tb')   # the warm start's two sessions (stopped at step 1, resumed to 3)
    assert [s for s, _ in wm.scalars['loss']] == [1, 2, 3] and wm.images['samples/context_truth_imagined']
    dpa = read_tb(out / 'dpa' / 'tb')          # imagined frames with the plans sampled on them
    assert [s for s, _ in dpa.scalars['env_steps']] == [4, 8] and dpa.images['rollout/frames_and_plans']


def test_a_second_iteration_continues_both_models(finished_run, tmp_path, monkeypatch):
    """A resumed run with a larger budget: iteration 2 trains the world model N_world more steps
    from its state and the DPA N_policy more PPO iterations from its checkpoint (the imagination env
    starting fresh episodes: the checkpoint's env state is iteration 1's). Collection is stood in for
    by a copy of iteration 1's bag (the graph is tested above)."""
    src, _ = finished_run
    out = tmp_path / 'run'
    shutil.copytree(src, out)

    def copy_bag(run, it, stop_request):
        (call,) = run.state['history'][0]['collect']['calls']
        bag = run.bags / f'{run.iteration_name(it)}_test_straight'
        shutil.copytree(run.path(call['bag']), bag)
        return {**run.state['history'][0]['collect'], 'calls': [{**call, 'bag': run.rel(bag)}]}
    monkeypatch.setattr(T, 'collect_experience', copy_bag)
    resets = []
    monkeypatch.setattr(T.IterationEnv, 'reset', lambda self, seed=None: resets.append(seed) or self.env.reset(seed))
    online = json.loads((out / T.STATE_NAME).read_text())['online_steps']
    events = sorted(out.rglob('events.out.tfevents.*'))
    cfg, resume, _ = T.resolve_config(['--run.out_dir', str(out), '--resume', '--budget.total_online', str(2 * online),
                                       '--evaluate.every', '0', '--run.tensorboard', 'false'])
    assert resume and cfg.budget.total_online == 2 * online
    result = T.train_i2d(cfg, Stop(), resume=True)
    assert result['finished'] and result['iteration'] == 2 and result['online_steps'] == 2 * online
    state = json.loads((out / T.STATE_NAME).read_text())
    h2 = state['history'][1]
    assert h2['world_model']['steps'] == 4 and h2['world_model']['trained_steps'] == 1
    assert h2['policy']['ppo_iterations'] == 4 and h2['evaluate']['skipped']
    assert [int(r['iteration']) for r in csv_rows(out / 'dpa' / 'train_log.csv')] == [1, 2, 3, 4]
    assert resets == [T.tiny().run.seed * 1_000_003 + 2]   # iteration 1's env state was not restored
    assert len(csv_rows(out / T.CURVE_CSV)) == 2
    assert sorted(out.rglob('events.out.tfevents.*')) == events   # run.tensorboard false: no stage wrote any


# ----------------------------------------------------------------------------- bad input
def write_tiny_world_model(path: Path, size: int) -> Path:
    from i2d_world_model import config as C
    from i2d_world_model.world_model import DiffDreamer

    DiffDreamer(C.tiny().replace(image_height=size, image_width=size)).save(path)
    return path


def test_a_world_model_with_another_frame_size_is_refused(tmp_path, capsys):
    wm = write_tiny_world_model(tmp_path / 'wm32.pt', 32)
    with pytest.raises(SystemExit):
        T.resolve_config(['--preset', 'tiny', '--run.out_dir', str(tmp_path / 'run'),
                          '--world_model.init_from', str(wm)])
    err = capsys.readouterr().err
    assert 'imagines 32x32 frames, the DPA takes 16x16' in err
    with pytest.raises(SystemExit):   # the presets' sizes must agree, too
        T.resolve_config(['--preset', 'tiny', '--world_model.preset', 'default'])
    assert "frames are 64x64 (world_model.preset 'default'), the DPA's 16x16" in capsys.readouterr().err
    fits = write_tiny_world_model(tmp_path / 'wm16.pt', 16)
    cfg, _, _ = T.resolve_config(['--preset', 'tiny', '--world_model.init_from', str(fits)])
    assert cfg.world_model.init_from == str(fits)


@pytest.mark.parametrize('flags, message', [
    (['--dpa.ppo.aux_label_coef', '1'], 'aux_label_coef must be 0'),
    (['--dpa.encoder.calibrate_bn', 'true'], 'outside the online budget'),
    (['--dpa.run.iterations', '5'], 'set by train_i2d'),
    (['--collect.scenarios', 'no_such_road'], 'no_such_road'),
])
def test_settings_that_do_not_fit_algorithm_1_are_refused(flags, message, capsys):
    with pytest.raises(SystemExit):
        T.resolve_config(['--preset', 'tiny', *flags])
    assert message in capsys.readouterr().err


def test_corrupt_state_missing_bag_and_mismatched_resume_give_clear_errors(finished_run, tmp_path, capsys):
    src, _ = finished_run
    with pytest.raises(SystemExit):
        T.main(['--run.out_dir', str(tmp_path / 'nothing'), '--resume'])
    assert 'holds no run' in capsys.readouterr().err

    out = tmp_path / 'run'
    shutil.copytree(src, out, ignore=shutil.ignore_patterns('world_model*', 'dpa', 'eval', 'collect', 'logs'))
    assert T.main(['--preset', 'tiny', '--run.out_dir', str(out)]) == 1   # a new run over an existing one
    err = capsys.readouterr().err
    assert 'holds a run' in err and '--resume' in err
    with pytest.raises(SystemExit):   # a resumed run keeps its settings
        T.main(['--run.out_dir', str(out), '--resume', '--world_model.lr', '0.1'])
    assert 'world_model.lr' in capsys.readouterr().err

    state = (out / T.STATE_NAME).read_text()
    (out / T.STATE_NAME).write_text(state[:len(state) // 2])
    assert T.main(['--run.out_dir', str(out), '--resume']) == 1
    assert f'{out / T.STATE_NAME} is corrupt' in capsys.readouterr().err
    (out / T.STATE_NAME).write_text(json.dumps({'format': 'something else'}))
    assert T.main(['--run.out_dir', str(out), '--resume']) == 1
    assert 'not a train_i2d state file' in capsys.readouterr().err

    (out / T.STATE_NAME).write_text(state)
    shutil.rmtree(out / 'bags' / 'i0001_test_straight')
    assert T.main(['--run.out_dir', str(out), '--resume']) == 1
    assert 'i0001_test_straight' in capsys.readouterr().err


# ----------------------------------------------------------------------------- pieces
def test_policy_steps_are_counted_as_the_bridge_plans():
    from i2d_sim_bridge.driving_env import EnvConfig

    assert DEFAULT_TICKS_PER_POLICY_STEP == EnvConfig().ticks_per_policy_step
    # plans on ticks 0, 10, 20 ... before the final tick
    assert [policy_steps(t, 10) for t in (1, 9, 10, 11, 20, 21)] == [1, 1, 1, 2, 2, 3]


def test_a_stop_request_reaches_drive_as_one_sigint(tmp_path):
    marker = tmp_path / 'got'
    child = (f"import signal, sys, time\n"
             f"def h(s, f):\n    open({str(marker)!r}, 'a').write('SIGINT\\n'); sys.exit(130)\n"
             f"signal.signal(signal.SIGINT, h)\nprint('ready', flush=True)\ntime.sleep(60)\n")
    log = tmp_path / 'drive.log'

    class StopWhenReady:
        name = 'SIGTERM'

        @property
        def requested(self) -> bool:
            return log.exists() and 'ready' in log.read_text()

    code = T._run_drive([sys.executable, '-c', child], log, StopWhenReady())
    assert code == 130 and marker.read_text() == 'SIGINT\n'


def test_ctrl_c_while_collecting_stops_drive_and_the_run_with_one_line_and_130(tmp_path):
    """`train_i2d` as a process, SIGINT while drive collects through the graph: drive stops its nodes
    (none left), the run stops with one line and exit 130, no traceback; its state loads and resumes."""
    import signal
    import time

    out = tmp_path / 'run'
    proc = subprocess.Popen([sys.executable, '-m', 'i2d_bringup.train_i2d', '--preset', 'tiny', '--run.out_dir', str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            logs = list((out / 'collect').glob('*/drive.log')) if (out / 'collect').is_dir() else []
            if any('graph connected' in p.read_text(errors='replace') for p in logs):
                break
            time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()[0]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, text
    assert 'Traceback' not in text, text
    stops = [ln for ln in text.splitlines() if 'stopped on' in ln]
    assert len(stops) == 1 and stops[0].startswith('[train_i2d] stopped on request (SIGINT) in iteration 1'), text
    left = subprocess.run(['pgrep', '-f', str(out)], capture_output=True, text=True).stdout.split()
    assert not left, f'processes left running: {left}'
    drive_log = next((out / 'collect').glob('*/drive.log')).read_text()
    assert 'drive: stopped on SIGINT' in drive_log, drive_log
    print(f'train_i2d stopped {time.monotonic() - t0:.1f} s after SIGINT')
    stop = Stop()
    stop.requested = True   # resume, and stop again at once: the state loads, the collection is still to do
    result = T.train_i2d(tiny_config(out), stop, resume=True)
    assert result['finished'] is False and result['iteration'] == 1 and result['stopped'] == 'before collect'


def test_iteration_env_restores_its_own_iteration_only():
    class Env:
        n_envs, obs_shape, action_space = 2, (2, 3, 16, 16), None

        def __init__(self):
            self.calls = []

        def get_state(self):
            return {'window': 1}

        def set_state(self, s):
            self.calls.append(('set', s))
            return 'restored'

        def reset(self, seed=None):
            self.calls.append(('reset', seed))
            return 'fresh'

    inner = Env()
    env = T.IterationEnv(inner, iteration=3, seed=77)
    state = env.get_state()
    assert state == {'i2d_iteration': 3, 'env': {'window': 1}}
    assert env.set_state(state) == 'restored'
    assert T.IterationEnv(inner, iteration=4, seed=78).set_state(state) == 'fresh'
    assert inner.calls == [('set', {'window': 1}), ('reset', 78)]


def test_the_termination_threshold_is_a_probability_of_terminating():
    assert T.head_threshold(0.5, 1.0) == pytest.approx(0.5)
    assert T.head_threshold(0.5, 161.0) == pytest.approx(161 / 162)   # a balanced head says 0.5 at the base rate
    assert T.head_threshold(0.2, 4.0) == pytest.approx(0.5)
    assert T.head_threshold(1.0, 9.0) == 1.0


def test_presets_and_flags():
    paper = T.paper()
    b = paper.budget
    assert (b.total_online, b.rollout_online, b.world_ws, b.world, b.policy, b.policy_after_online) == \
        (1_000_000, 5000, 10_000, 2, 5, 10_000)                             # Algorithm 1's values
    assert paper.dpa.actor.encoder.context_length == 5 and paper.dpa.actor.diffusion.n_steps == 50
    for make in T.PRESETS.values():
        cfg = make()
        cfg.check()
        assert T.I2DConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    cfg, resume, _ = T.resolve_config(['--preset', 'tiny', '--budget.world', '7', '--dpa.ppo.lr_policy', '3e-4',
                                       '--imagination.episode_length', '9'])
    assert not resume and cfg.budget.world == 7 and cfg.dpa.ppo.lr_policy == 3e-4
    assert cfg.imagination.episode_length == 9 and cfg.world_model.preset == 'tiny'
