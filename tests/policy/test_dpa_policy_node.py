"""dpa_policy: the core (DPAPlanner) and the node in-process, on a tiny actor checkpoint."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from nav_msgs.msg import Path
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from i2d_common.dds import ros_environment
from i2d_common.image import numpy_to_image
from i2d_common.stamps import ns_to_stamp, stamp_to_ns
from i2d_interfaces.msg import StepStatus
from i2d_policy.actions import DEFAULT_ACTION_SPACE, ActionSpace
from i2d_policy.dpa import DiffusionPolicyActor
from i2d_policy.dpa_policy_node import (QOS, DPAPlanner, DPAPlannerConfig, DPAPolicyNode, PeriodicReplanner,
                                        PlannerSetupError, build_actor, plan_seed)
from ros_helpers import spin_until

from .conftest import tiny_dpa_config, tiny_unet_config

SIZE = 32  # the tiny actor's frames (32x32); it has P = 2, K = 5


@pytest.fixture(scope='module')
def tiny_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    return str(DiffusionPolicyActor(tiny_dpa_config(n_steps=5)).save(
        tmp_path_factory.mktemp('dpa') / 'tiny.pt'))


def frame(seed: int, size: int = SIZE) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)


# ------------------------------------------------------------------------------ core
@pytest.mark.parametrize('eta', [0.0, 1.0])
def test_every_fast_path_plans_what_predict_action_samples(tiny_checkpoint, eta):
    actor = DiffusionPolicyActor.from_checkpoint(tiny_checkpoint).eval()
    frames = [frame(i) for i in range(4)]
    # The reference: the whole context re-encoded by predict_action (the first frame repeated
    # to fill the context, as FrameContext does).
    ref = []
    for t in range(4):
        ctx = [frames[0]] * max(0, 2 - t) + frames[max(0, t - 2):t + 1]
        clip = torch.from_numpy(np.stack(ctx)).permute(0, 3, 1, 2)[None]
        ref.append(actor.predict_action(frames=clip, seed=plan_seed(5, 1, t), eta=eta)['bins'][0].numpy())
    for fast_path in ('eager', 'traced_unet', 'traced', 'unrolled', 'onnx'):
        planner = DPAPlanner(DPAPlannerConfig(fast_path=fast_path, eta=eta, warmup=1), actor=actor)
        assert planner.fast_path == fast_path, planner.fallback_reason  # onnxruntime is pinned: on every test machine
        got = [planner.plan(f, plan_seed(5, 1, t)).bins for t, f in enumerate(frames)]
        assert np.array_equal(np.stack(got), np.stack(ref)), fast_path
        assert set(planner.timings) == {'push', 'state', 'sample'}
    plan = planner.plan(frames[0], 0)
    assert plan.waypoints.shape == (9, 2) and np.allclose(plan.waypoints[:, 0], np.arange(1, 10))


def test_encoder_threads_apply_to_the_encoder_only_and_plan_the_same(tiny_checkpoint):
    actor = DiffusionPolicyActor.from_checkpoint(tiny_checkpoint).eval()
    torch.set_num_threads(1)
    one = DPAPlanner(DPAPlannerConfig(fast_path='traced', threads=1, encoder_threads=1, warmup=0), actor=actor)
    two = DPAPlanner(DPAPlannerConfig(fast_path='traced', threads=1, encoder_threads=2, warmup=0), actor=actor)
    assert two.encoder_threads == min(2, os.cpu_count())
    seen = []
    real_set = torch.set_num_threads
    try:  # record what the planner asks for around the encoder
        torch.set_num_threads = lambda n: (seen.append(n), real_set(n))[1]
        for t in range(3):
            a, b = one.plan(frame(t), seed=t), two.plan(frame(t), seed=t)
            assert np.array_equal(a.bins, b.bins)
            assert torch.allclose(one.state(), two.state(), atol=1e-4)
    finally:
        torch.set_num_threads = real_set
    assert torch.get_num_threads() == 1  # the sampler's count is restored after the encoder
    if two.encoder_threads > 1:
        assert seen[:4] == [2, 1, 2, 1]  # push, then state: each switched there and back
    with pytest.raises(PlannerSetupError, match='encoder_threads'):
        DPAPlannerConfig(encoder_threads=-2)


def test_auto_encoder_threads_choose_at_start_and_fall_back_when_slow(tiny_checkpoint):
    actor = DiffusionPolicyActor.from_checkpoint(tiny_checkpoint).eval()
    logs = []
    auto = DPAPlanner(DPAPlannerConfig(fast_path='traced', threads=1, encoder_threads=-1, warmup=1),
                      actor=actor, log=logs.append)
    assert auto.encoder_threads in (1, 2)
    if (os.cpu_count() or 1) >= 2:
        assert auto.encoder_choice.startswith(f'encoder threads: {auto.encoder_threads}')
        assert 'encoder threads' in auto.describe()
    # the guard: pretend two threads were chosen at 1 ms, then a pass takes 10 ms
    auto.encoder_threads, auto._encoder_reference_ms = 2, 1.0
    auto._guard_encoder(2.5)
    assert auto.encoder_threads == 2 and not logs
    auto._guard_encoder(10.0)
    assert auto.encoder_threads == 1 and auto._encoder_reference_ms is None
    assert logs and 'busy' in logs[-1]
    auto._guard_encoder(100.0)  # for good: no second message
    assert len(logs) == 1


def test_random_init_and_denoising_step_override():
    with pytest.raises(PlannerSetupError, match='no checkpoint given .* allow_random_init'):
        build_actor(DPAPlannerConfig())
    actor, source = build_actor(DPAPlannerConfig(allow_random_init=True, denoising_steps=10))
    assert 'RANDOM INIT' in source and 'overridden: 50 -> 10' in source
    assert actor.sampler.n_steps == 10 and actor.cfg.encoder.image_size == (64, 64)
    assert actor.cfg.encoder.context_length == 5 and not actor.training
    again, _ = build_actor(DPAPlannerConfig(allow_random_init=True))
    assert torch.equal(again.unet.final[1].weight, actor.unet.final[1].weight)  # seeded weights
    with pytest.raises(PlannerSetupError, match='exceeds'):
        build_actor(DPAPlannerConfig(allow_random_init=True, denoising_steps=2000))
    with pytest.raises(PlannerSetupError, match='fast_path'):
        DPAPlannerConfig(fast_path='warp')
    with pytest.raises(PlannerSetupError, match='CUDA is not available|not a torch device'):
        build_actor(DPAPlannerConfig(allow_random_init=True, device='cuda' if not torch.cuda.is_available() else 'tpu'))


def test_incompatible_checkpoints_fail_naming_what_differs(tmp_path, tiny_checkpoint):
    with pytest.raises(PlannerSetupError, match='does not exist'):
        build_actor(DPAPlannerConfig(checkpoint=str(tmp_path / 'missing.pt')))
    short = ActionSpace(horizon=8)
    path = DiffusionPolicyActor(tiny_dpa_config(unet=tiny_unet_config(horizon=8), action_space=short)).save(
        tmp_path / 'h8.pt')
    with pytest.raises(PlannerSetupError, match=r'incompatible with this stack: action_space\.horizon: '
                                                r'checkpoint 8, the stack 9'):
        build_actor(DPAPlannerConfig(checkpoint=str(path)))
    with pytest.raises(PlannerSetupError, match=r'encoder\.context_length: checkpoint 2, parameter context_length 5'):
        build_actor(DPAPlannerConfig(checkpoint=tiny_checkpoint, context_length=5))
    with pytest.raises(PlannerSetupError, match=r'encoder\.image_size: checkpoint 32x32, camera 64x64'):
        build_actor(DPAPlannerConfig(checkpoint=tiny_checkpoint, image_size=(64, 64)))
    payload = torch.load(tiny_checkpoint, weights_only=True)
    payload['state_dict'].pop('unet.final.1.bias')
    torch.save(payload, tmp_path / 'holed.pt')
    with pytest.raises(PlannerSetupError, match='weights that do not fit'):
        build_actor(DPAPlannerConfig(checkpoint=str(tmp_path / 'holed.pt')))
    (tmp_path / 'garbage.pt').write_bytes(b'not a checkpoint')
    with pytest.raises(PlannerSetupError, match='not a readable DPA checkpoint'):
        build_actor(DPAPlannerConfig(checkpoint=str(tmp_path / 'garbage.pt')))
    # Matching explicit values are fine.
    actor, _ = build_actor(DPAPlannerConfig(checkpoint=tiny_checkpoint, context_length=2, image_size=(32, 32),
                                            denoising_steps=5))
    assert actor.sampler.n_steps == 5


def test_plan_seed_and_period_schedule():
    seeds = {plan_seed(0, 1, step) for step in range(100)} | {plan_seed(1, 1, 0), plan_seed(0, 2, 0)}
    assert len(seeds) == 102 and all(0 <= s < 2 ** 63 for s in seeds)
    assert plan_seed(3, 1, 7) == plan_seed(3, 1, 7)
    r = PeriodicReplanner(0.5)
    ms = 1_000_000
    assert r.check(50 * ms) == (True, False)
    r.planned(50 * ms)
    assert r.check(500 * ms) == (False, False)
    assert r.check(550 * ms - 10) == (True, False)  # within the 1 ms tolerance
    r.planned(550 * ms)
    assert r.check(400 * ms) == (True, True)  # stamps went backwards: reset
    r.planned(400 * ms)
    assert r.check(400 * ms + 2001 * ms) == (True, True)  # a gap of > 4 periods: reset


# ------------------------------------------------------------------------------ node
@pytest.fixture
def make_rig(ros_context, tiny_checkpoint):
    made = []

    def make(**params):
        params = {'checkpoint': tiny_checkpoint, **params}
        node = DPAPolicyNode(context=ros_context,
                             parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        peer = Node('fake_bridge', context=ros_context)
        pubs = (peer.create_publisher(Image, 'camera/image_raw', QOS),
                peer.create_publisher(StepStatus, 'sim/status', QOS))
        plans: list[Path] = []
        peer.create_subscription(Path, 'plan', plans.append, QOS)
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(node)
        ex.add_node(peer)
        status_subs = 1 if node.replan_mode == 'status' else 0
        assert spin_until(ex, lambda: pubs[0].get_subscription_count() > 0
                          and pubs[1].get_subscription_count() == status_subs
                          and peer.count_publishers('plan') > 0, 20)
        made.append((ex, node, peer))
        return ex, node, pubs, plans

    yield make
    for ex, node, peer in made:
        ex.shutdown()
        node.destroy_node()
        peer.destroy_node()


def _image(step: int, data: np.ndarray | None = None, encoding: str = 'rgb8', stamp_ns: int | None = None):
    msg = numpy_to_image(frame(step) if data is None else data, encoding)
    msg.header.stamp = ns_to_stamp((step + 1) * 50_000_000 if stamp_ns is None else stamp_ns)
    msg.header.frame_id = 'camera'
    return msg


def _tick(pubs, step: int, image: Image | None = None, plan_due: bool | None = None, episode: int = 1):
    image = image or _image(step)
    status = StepStatus()
    status.header.stamp = image.header.stamp
    status.episode, status.step = episode, step
    status.plan_due = step % 10 == 0 if plan_due is None else plan_due
    pubs[0].publish(image)
    pubs[1].publish(status)
    return image.header.stamp


def _check_plan(plan: Path, stamp) -> None:
    assert stamp_to_ns(plan.header.stamp) == stamp_to_ns(stamp)
    assert plan.header.frame_id == 'base_link' and len(plan.poses) == 9
    xy = np.array([(p.pose.position.x, p.pose.position.y) for p in plan.poses])
    assert np.all(np.isfinite(xy))
    assert xy[:, 0] == pytest.approx(np.arange(1.0, 10.0))
    dy = DEFAULT_ACTION_SPACE.waypoints_to_dy(xy)
    assert np.all(np.abs(dy) <= DEFAULT_ACTION_SPACE.max_abs_dy + 1e-9)
    assert all(p.header.stamp == plan.header.stamp for p in plan.poses)


def test_plans_on_plan_due_frames_with_the_frame_stamp(make_rig):
    ex, node, pubs, plans = make_rig()
    due_stamps = []
    for step in range(12):
        stamp = _tick(pubs, step)
        if step % 10 == 0:
            due_stamps.append(stamp)
        assert spin_until(ex, lambda: node.frames == step + 1, 10)
    assert spin_until(ex, lambda: len(plans) == 2, 5)
    ex.spin_once(timeout_sec=0.1)
    assert len(plans) == 2 and node.plans == 2
    for plan, stamp in zip(plans, due_stamps):
        _check_plan(plan, stamp)
    assert len(node.planner.context) == 3  # P + 1 slots, filled from the plan_due frames
    assert set(node.last_timings) >= {'decode', 'push', 'state', 'sample', 'convert', 'total'}


def test_bad_frames_are_skipped_and_planning_goes_on(make_rig):
    ex, node, pubs, plans = make_rig()
    good = frame(0)
    truncated = _image(2)
    truncated.data = bytes(truncated.data)[:-7]
    bad = [_image(0, np.ascontiguousarray(good[:, :, 0]), 'mono8'),   # wrong encoding
           _image(1, frame(1, size=48)),                              # wrong size
           truncated,                                                 # truncated data
           _image(3)]
    bad[3].encoding = '16UC1'                                         # unsupported encoding
    for step, img in enumerate(bad):
        _tick(pubs, step, img, plan_due=True)
        assert spin_until(ex, lambda: node.frames == step + 1, 10)
    assert node.skipped_frames == 4 and not plans
    stamp = _tick(pubs, 4, plan_due=True)
    assert spin_until(ex, lambda: len(plans) == 1, 10)
    _check_plan(plans[0], stamp)
    # bgr8 is a valid colour frame: converted, planned on.
    stamp = _tick(pubs, 5, _image(5, encoding='bgr8'), plan_due=True)
    assert spin_until(ex, lambda: len(plans) == 2, 10)
    _check_plan(plans[1], stamp)


def test_same_ticks_give_the_same_plans_and_episode_start_resets(make_rig):
    ex, node, pubs, plans = make_rig(seed=7)
    for step in (0, 1, 2):
        _tick(pubs, step, plan_due=True)
    assert spin_until(ex, lambda: len(plans) == 3, 10)
    first = [[p.pose.position.y for p in plan.poses] for plan in plans]
    # A new episode (step 0 again, later stamps): the same frames must give the same plans.
    for step in (0, 1, 2):
        _tick(pubs, step, _image(step, stamp_ns=(step + 100) * 50_000_000), plan_due=True, episode=1)
    assert spin_until(ex, lambda: len(plans) == 6, 10)
    again = [[p.pose.position.y for p in plan.poses] for plan in plans[3:]]
    assert again == first


def test_period_mode_plans_every_period_of_frame_stamps(make_rig):
    ex, node, pubs, plans = make_rig(replan_mode='period', replan_period=0.5)
    stamps = []
    for k in range(24):  # 20 Hz frames from 0.05 s to 1.2 s, no sim/status
        img = _image(k)
        stamps.append(img.header.stamp)
        pubs[0].publish(img)
        assert spin_until(ex, lambda: node.frames == k + 1, 10)
    assert spin_until(ex, lambda: len(plans) == 3, 5)
    for plan, k in zip(plans, (0, 10, 20)):
        _check_plan(plan, stamps[k])


def test_parameters_are_validated(make_rig):
    ex, node, pubs, plans = make_rig()
    ok = node.set_parameters([Parameter('seed', value=11)])[0]
    assert ok.successful and node.seed == 11
    assert not node.set_parameters([Parameter('seed', value=-3)])[0].successful
    assert not node.set_parameters([Parameter('eta', value=0.5)])[0].successful  # read-only


def test_start_fails_with_a_clear_error(ros_context, tmp_path):
    with pytest.raises(PlannerSetupError, match='no checkpoint given'):
        DPAPolicyNode(context=ros_context)
    with pytest.raises(PlannerSetupError, match='does not exist'):
        DPAPolicyNode(context=ros_context, parameter_overrides=[
            Parameter('checkpoint', value=str(tmp_path / 'nope.pt'))])
    with pytest.raises(PlannerSetupError, match='replan_mode'):
        DPAPolicyNode(context=ros_context, parameter_overrides=[
            Parameter('replan_mode', value='sometimes'), Parameter('allow_random_init', value=True)])


def test_executable_exits_nonzero_naming_the_missing_checkpoint(tmp_path):
    missing = tmp_path / 'nope.pt'
    proc = subprocess.run([sys.executable, '-m', 'i2d_policy.dpa_policy_node', '--ros-args',
                           '-p', f'checkpoint:={missing}'], env=ros_environment(), capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 1
    assert 'fatal' in proc.stderr and f"checkpoint '{missing}' does not exist" in proc.stderr


def test_drive_starts_dpa_policy_with_planner_dpa(tmp_path):
    from i2d_bringup.drive import expected_subscriptions, parse_args, stack_specs

    args = parse_args(['--planner', 'dpa', '--random-init', '--camera-size', '96', '64', '--eta', '0.5',
                       '--seed', '7'])
    spec = next(s for s in stack_specs(args) if s.name == 'dpa_policy')
    assert spec.parameters['allow_random_init'] is True and spec.parameters['replan_mode'] == 'status'
    assert spec.parameters['eta'] == 0.5 and spec.parameters['seed'] == 7
    assert (spec.parameters['image_width'], spec.parameters['image_height']) == (96, 64)
    pairs = expected_subscriptions(args)
    assert ('camera/image_raw', 'dpa_policy') in pairs and ('sim/status', 'dpa_policy') in pairs
    assert not any(n == 'rule_planner' for _, n in pairs)
    assert all(s.name != 'rule_planner' for s in stack_specs(args))

    ckpt = tmp_path / 'c.pt'
    ckpt.write_bytes(b'x')
    spec = next(s for s in stack_specs(parse_args(['--planner', 'dpa', '--checkpoint', str(ckpt),
                                                   '--camera-size', '64', '64']))
                if s.name == 'dpa_policy')
    assert spec.parameters['checkpoint'] == str(ckpt.resolve()) and 'allow_random_init' not in spec.parameters
    with pytest.raises(SystemExit):  # without --camera-size the size is read from the (garbage) checkpoint
        parse_args(['--checkpoint', str(ckpt)])
    default = parse_args(['--planner', 'rule'])
    assert ('sim/traffic', 'rule_planner') in expected_subscriptions(default)
    for bad in (['--planner', 'dpa', '--random-init', '--checkpoint', str(ckpt)],
                ['--planner', 'rule', '--random-init'], ['--planner', 'dpa', '--checkpoint', str(tmp_path / 'none.pt')],
                ['--planner', 'rule', '--eta', '1'], ['--random-init', '--eta', '2']):
        with pytest.raises(SystemExit):
            parse_args(bad)


def test_drive_defaults_to_the_shipped_dpa_checkpoint_at_its_frame_size(tmp_path):
    from i2d_bringup.drive import checkpoint_image_size, parse_args, shipped_checkpoint, stack_specs
    from i2d_policy.dpa import DiffusionPolicyActor

    shipped = shipped_checkpoint()
    assert shipped.is_file(), f'{shipped} is not installed (setup.py data_files)'
    args = parse_args([])
    assert args.planner == 'dpa' and args.checkpoint == shipped
    actor = DiffusionPolicyActor.from_checkpoint(shipped)  # weights_only load, config matches
    h, w = actor.cfg.encoder.image_size
    assert tuple(args.camera_size) == (w, h) == checkpoint_image_size(shipped)
    specs = {s.name: s for s in stack_specs(args)}
    assert (specs['sim_bridge'].parameters['camera_width'], specs['sim_bridge'].parameters['camera_height']) == (w, h)
    assert specs['dpa_policy'].parameters['checkpoint'] == str(shipped.resolve())

