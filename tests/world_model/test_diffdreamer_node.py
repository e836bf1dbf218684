"""diffdreamer in-process: world_model/imagine answers good requests, rejects malformed ones clearly."""
from __future__ import annotations

import math

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from i2d_common.image import image_to_numpy, numpy_to_image
from i2d_interfaces.srv import ImagineFutures
from i2d_world_model import config as C

CFG = C.tiny()
H, W = CFG.image_height, CFG.image_width


def _params(**kw):
    return [Parameter(k, value=v) for k, v in kw.items()]


@pytest.fixture
def rig(ros_context):
    from i2d_world_model.diffdreamer_node import SERVICE, DiffDreamerNode

    node = DiffDreamerNode(context=ros_context, parameter_overrides=_params(
        allow_random_init=True, preset='tiny', device='cpu', warmup=1))
    peer = Node('imagine_client', context=ros_context)
    client = peer.create_client(ImagineFutures, SERVICE)
    ex = MultiThreadedExecutor(num_threads=2, context=ros_context)
    ex.add_node(node)
    ex.add_node(peer)
    assert client.wait_for_service(timeout_sec=20)
    yield ex, client
    ex.shutdown()
    node.destroy_node()
    peer.destroy_node()


def _context(n=CFG.context_frames, seed=0, size=(H, W)):
    rng = np.random.default_rng(seed)
    return [numpy_to_image(rng.integers(0, 256, (*size, 3), dtype=np.uint8), 'rgb8') for _ in range(n)]


def _path(n=CFG.horizon, dy=0.1, frame='base_link'):
    p = Path()
    p.header.frame_id = frame
    for i in range(n):
        ps = PoseStamped()
        ps.header.frame_id = frame
        ps.pose.position.x = float(i + 1)
        ps.pose.position.y = dy * (i + 1)
        ps.pose.orientation.w = 1.0
        p.poses.append(ps)
    return p


def _request(context=None, path=None, seed=3):
    req = ImagineFutures.Request()
    req.context = _context() if context is None else context
    req.trajectory = _path() if path is None else path
    req.seed = seed
    return req


def _call(rig, req, timeout=30.0):
    ex, client = rig
    fut = client.call_async(req)
    rclpy.spin_until_future_complete(_peer(ex), fut, executor=ex, timeout_sec=timeout)
    assert fut.done(), 'no response'
    return fut.result()


def _peer(ex):
    return [n for n in ex.get_nodes() if n.get_name() == 'imagine_client'][0]


def _frames(resp):
    return np.stack([image_to_numpy(m, 'rgb8', (H, W)) for m in resp.frames])


def test_good_request_and_seeding(rig):
    r1 = _call(rig, _request(seed=3))
    assert r1.success, r1.message
    assert len(r1.frames) == CFG.horizon and len(r1.rewards) == CFG.horizon
    assert all(m.encoding == 'rgb8' and (m.height, m.width) == (H, W) for m in r1.frames)
    assert all(math.isfinite(r) for r in r1.rewards)
    r2 = _call(rig, _request(seed=3))
    assert np.array_equal(_frames(r1), _frames(r2))
    assert list(r1.rewards) == list(r2.rewards)
    r3 = _call(rig, _request(seed=4))
    assert not np.array_equal(_frames(r1), _frames(r3))


def _truncated():
    ctx = _context()
    ctx[2].data = bytes(ctx[2].data)[:-5]
    return ctx


def _mixed_enc():
    ctx = _context()
    ctx[1] = numpy_to_image(np.zeros((H, W), np.uint8), 'mono8')
    return ctx


def _nan_path():
    p = _path()
    p.poses[4].pose.position.y = float('nan')
    return p


MALFORMED = {
    'too few frames': (lambda: _request(context=_context(n=CFG.context_frames - 1)), 'frames'),
    'too many frames': (lambda: _request(context=_context(n=CFG.context_frames + 2)), 'frames'),
    'mixed sizes': (lambda: _request(context=_context()[:-1] + _context(n=1, size=(H * 2, W))), 'mixed sizes'),
    'mixed encodings': (lambda: _request(context=_mixed_enc()), 'mixed encodings'),
    'bgr-free wrong encoding': (lambda: _request(context=[numpy_to_image(np.zeros((H, W), np.uint8), 'mono8')]
                                                 * CFG.context_frames), 'rgb8'),
    'wrong size': (lambda: _request(context=_context(size=(H * 2, W * 2))), f'imagines {W}x{H}'),
    'truncated data': (lambda: _request(context=_truncated()), 'bytes'),
    'short trajectory': (lambda: _request(path=_path(n=CFG.horizon - 2)), 'poses'),
    'empty trajectory': (lambda: _request(path=_path(n=0)), 'empty'),
    'NaN in trajectory': (lambda: _request(path=_nan_path()), 'NaN'),
    'wrong frame_id': (lambda: _request(path=_path(frame='map')), 'frame_id'),
}


def test_each_malformed_request_is_rejected_and_service_keeps_serving(rig):
    for name, (make, needle) in MALFORMED.items():
        resp = _call(rig, make())
        assert not resp.success, name
        assert needle in resp.message, f'{name}: {resp.message!r}'
        assert len(resp.frames) == 0 and len(resp.rewards) == 0, name
    good = _call(rig, _request())
    assert good.success, good.message
    assert len(good.frames) == CFG.horizon


def test_missing_checkpoint_fails_at_start(ros_context, tmp_path, monkeypatch):
    from i2d_world_model import diffdreamer_node
    from i2d_world_model.diffdreamer_node import DiffDreamerNode, WorldModelSetupError

    missing = str(tmp_path / 'nope.pt')
    with pytest.raises(WorldModelSetupError, match='not found'):
        DiffDreamerNode(context=ros_context, parameter_overrides=_params(checkpoint=missing, device='cpu'))
    # no checkpoint parameter: the shipped world model, which must be there
    monkeypatch.setattr(diffdreamer_node, 'shipped_checkpoint', lambda: tmp_path / 'nope.pt')
    with pytest.raises(WorldModelSetupError, match=r'the shipped world model .*nope\.pt.* is missing'):
        DiffDreamerNode(context=ros_context, parameter_overrides=_params(device='cpu'))


def _corrupt_checkpoint(tmp_path):
    """A DiffDreamer.save file cut in half (an interrupted copy)."""
    from i2d_world_model.world_model import DiffDreamer

    good = tmp_path / 'good.pt'
    DiffDreamer(C.tiny()).save(good)
    bad = tmp_path / 'corrupt.pt'
    data = good.read_bytes()
    bad.write_bytes(data[:len(data) // 2])
    return bad


def test_corrupt_checkpoint_fails_at_start_naming_the_file(ros_context, tmp_path, monkeypatch):
    from i2d_world_model import diffdreamer_node
    from i2d_world_model.diffdreamer_node import DiffDreamerNode, WorldModelSetupError

    bad = _corrupt_checkpoint(tmp_path)
    with pytest.raises(WorldModelSetupError, match=r"world-model checkpoint '.*corrupt\.pt' cannot be used: .*corrupt"):
        DiffDreamerNode(context=ros_context, parameter_overrides=_params(checkpoint=str(bad), device='cpu'))
    monkeypatch.setattr(diffdreamer_node, 'shipped_checkpoint', lambda: bad)
    with pytest.raises(WorldModelSetupError, match=r"the shipped world model '.*corrupt\.pt' cannot be used"):
        DiffDreamerNode(context=ros_context, parameter_overrides=_params(device='cpu'))
    # allow_random_init without a checkpoint does not touch the shipped file
    node = DiffDreamerNode(context=ros_context, parameter_overrides=_params(
        allow_random_init=True, preset='tiny', device='cpu', warmup=0))
    node.destroy_node()


def test_executable_exits_nonzero_naming_the_corrupt_checkpoint(tmp_path):
    import subprocess
    import sys

    from i2d_common.dds import ros_environment

    bad = _corrupt_checkpoint(tmp_path)
    proc = subprocess.run([sys.executable, '-m', 'i2d_world_model.diffdreamer_node', '--ros-args',
                           '-p', f'checkpoint:={bad}'], env=ros_environment(), capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert 'fatal' in proc.stderr and f"'{bad}' cannot be used" in proc.stderr, proc.stderr


def test_serves_the_shipped_model_with_no_parameters(ros_context):
    """No parameters at all: the shipped world model (models/diffdreamer_default.pt) answers a request
    at its own frame size."""
    from i2d_world_model.checkpoint import read_checkpoint
    from i2d_world_model.diffdreamer_node import SERVICE, DiffDreamerNode, shipped_checkpoint

    path = shipped_checkpoint()
    assert path.is_file(), f'{path} missing: the shipped world model must be in src/i2d_world_model/models/'
    mc = read_checkpoint(path, 'diffdreamer')['config']
    assert (mc.image_width, mc.image_height) == (64, 64)   # the camera size drive gives the DPA
    node = DiffDreamerNode(context=ros_context)
    peer = Node('imagine_client', context=ros_context)
    ex = MultiThreadedExecutor(num_threads=2, context=ros_context)
    try:
        assert node.server.model.config == mc
        client = peer.create_client(ImagineFutures, SERVICE)
        ex.add_node(node)
        ex.add_node(peer)
        assert client.wait_for_service(timeout_sec=20)
        size = (mc.image_height, mc.image_width)
        req = _request(context=_context(n=mc.context_frames, size=size), path=_path(n=mc.horizon))
        resp = _call((ex, client), req, timeout=120.0)
        assert resp.success, resp.message
        assert len(resp.frames) == mc.horizon and len(resp.rewards) == mc.horizon
        assert all((m.height, m.width, m.encoding) == (*size, 'rgb8') for m in resp.frames)
        assert all(math.isfinite(r) for r in resp.rewards)
    finally:
        ex.shutdown()
        node.destroy_node()
        peer.destroy_node()


def test_loads_a_checkpoint(ros_context, tmp_path):
    from i2d_world_model.diffdreamer_node import DiffDreamerNode
    from i2d_world_model.world_model import DiffDreamer

    path = tmp_path / 'wm.pt'
    DiffDreamer(C.tiny()).save(path)
    node = DiffDreamerNode(context=ros_context, parameter_overrides=_params(checkpoint=str(path), device='cpu',
                                                                           warmup=0, sampler_steps=2))
    try:
        assert node.server.model.config.image_height == H
        assert node.server.n_steps == 2
    finally:
        node.destroy_node()


def test_runtime_failure_is_answered_not_fatal(rig, monkeypatch):
    ex, _ = rig
    node = [n for n in ex.get_nodes() if n.get_name() == 'diffdreamer'][0]
    real = node.server.imagine_arrays

    def broken(*a, **k):
        raise RuntimeError('out of memory (simulated)')
    monkeypatch.setattr(node.server, 'imagine_arrays', broken)
    resp = _call(rig, _request())
    assert not resp.success and 'internal error' in resp.message and 'simulated' in resp.message
    monkeypatch.setattr(node.server, 'imagine_arrays', real)
    assert _call(rig, _request()).success


def test_precision_fp32_is_exact_and_bf16_close():
    import torch

    from i2d_world_model.diffdreamer_node import ImagineServer, ServerConfig, WorldModelSetupError
    from i2d_world_model.world_model import DiffDreamer

    torch.manual_seed(0)
    common = dict(allow_random_init=True, preset='tiny', device='cpu', warmup=0, threads=1)
    fp32 = ImagineServer(ServerConfig(precision='fp32', **common))
    bf16 = ImagineServer(ServerConfig(precision='bf16', **common))
    assert (fp32.precision, bf16.precision) == ('fp32', 'bf16')
    bf16.model.load_state_dict(fp32.model.state_dict())
    rng = np.random.default_rng(0)
    ctx = rng.integers(0, 256, (1, CFG.context_frames, 3, H, W), dtype=np.uint8)
    traj = np.stack([np.arange(1, CFG.horizon + 1), np.zeros(CFG.horizon)], 1).astype(np.float32)[None]
    f32, r32 = fp32.imagine_arrays(ctx, traj, seed=4)
    ref = DiffDreamer.imagine(fp32.model, torch.from_numpy(ctx), torch.from_numpy(traj), seed=4)
    assert np.array_equal(f32, ref['frames'][0].permute(0, 2, 3, 1).numpy())
    f16, r16 = bf16.imagine_arrays(ctx, traj, seed=4)
    assert f16.dtype == np.uint8 and r16.dtype == np.float32 and f16.shape == f32.shape
    assert np.abs(f16.astype(float) - f32.astype(float)).mean() < 8.0   # a few of 255 levels at most
    with pytest.raises(WorldModelSetupError, match='precision'):
        ImagineServer(ServerConfig(precision='half', **common))


def test_precision_auto_follows_the_cpu():
    import torch

    from i2d_common.device import cpu_supports_bf16, resolve_precision

    assert resolve_precision('auto', torch.device('cpu')) == ('bf16' if cpu_supports_bf16() else 'fp32')
    assert resolve_precision('fp32', torch.device('cpu')) == 'fp32'


def test_serves_the_shipped_latent_model_over_the_service(ros_context):
    """checkpoint:= the shipped latent model (latent_default.pt, the one Algorithm 1's cpu preset
    imagines with): a request through the service answers H frames of its size, seeded; drive
    --imagine reads its config (drive.world_model_config takes any kind)."""
    from i2d_bringup.drive import world_model_config
    from i2d_world_model.checkpoint import shipped_model_file
    from i2d_world_model.diffdreamer_node import SERVICE, DiffDreamerNode

    path = shipped_model_file('models/latent_default.pt')
    cfg = world_model_config(path)
    assert cfg.space == 'latent'
    node = DiffDreamerNode(context=ros_context, parameter_overrides=_params(checkpoint=str(path), device='cpu',
                                                                           warmup=0, threads=1))
    peer = Node('imagine_client', context=ros_context)
    client = peer.create_client(ImagineFutures, SERVICE)
    ex = MultiThreadedExecutor(num_threads=2, context=ros_context)
    ex.add_node(node)
    ex.add_node(peer)
    try:
        assert client.wait_for_service(timeout_sec=20)
        size = (cfg.image_height, cfg.image_width)
        req = _request(context=_context(n=cfg.context_frames, size=size), path=_path(n=cfg.horizon), seed=5)
        r1, r2 = _call((ex, client), req), _call((ex, client), req)
        assert r1.success, r1.message
        assert len(r1.frames) == cfg.horizon and len(r1.rewards) == cfg.horizon
        assert all((m.height, m.width) == size for m in r1.frames)
        assert all(math.isfinite(r) for r in r1.rewards)
        a = np.stack([image_to_numpy(m, 'rgb8', size) for m in r1.frames])
        b = np.stack([image_to_numpy(m, 'rgb8', size) for m in r2.frames])
        assert np.array_equal(a, b)   # the same seed, the same futures
    finally:
        ex.shutdown()
        node.destroy_node()
        peer.destroy_node()
