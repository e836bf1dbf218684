"""BagClipDataset on a bag recorded by the real stack: alignment, episode boundaries, bad bags, cache."""
from __future__ import annotations

import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from i2d_common.dds import free_domain_id, ros_environment
from i2d_world_model import config as C
from i2d_world_model import dataset as D

P, H = 5, 9


def record_bag(tmp: Path, name: str = 'bag1', episodes: int = 2) -> Path:
    """Drive test_straight for `episodes` episodes with --record; returns the bag folder."""
    bag = tmp / 'bags' / name
    cmd = [sys.executable, '-m', 'i2d_bringup.drive', '--scenario', 'test_straight', '--episodes', str(episodes),
           '--seed', '0', '--planner', 'rule', '--quiet', '--no-plot', '--run-dir', str(tmp / f'run_{name}'),
           '--domain-id', str(free_domain_id()), '--record', str(bag)]
    proc = subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return bag


def read_raw(bag: Path):
    """Independent read of the bag: statuses in order, images and plans by stamp."""
    from rosbags.highlevel import AnyReader

    statuses, images, plans = [], {}, {}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages():
            topic = conn.topic.lstrip('/')
            if topic not in ('sim/status', 'camera/image_raw', 'plan'):
                continue
            m = reader.deserialize(raw, conn.msgtype)
            st = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            if topic == 'sim/status':
                statuses.append((st, m.episode, m.step, m.plan_due, m.reward))
            elif topic == 'camera/image_raw':
                images[st] = np.frombuffer(bytes(m.data), np.uint8).reshape(m.height, m.width, 3)
            else:
                plans[st] = np.array([[p.pose.position.x, p.pose.position.y] for p in m.poses], np.float32)
    statuses.sort()
    return statuses, images, plans


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('wm_dataset')
    return record_bag(tmp, episodes=2)


def test_clips_align_frames_plans_rewards_by_stamp(recorded, tmp_path):
    ds = D.BagClipDataset(recorded.parent, past_frames=P, horizon=H, cache_dir=tmp_path / 'cache')
    statuses, images, plans = read_raw(recorded)
    due = [s for s in statuses if s[3]]
    assert len(ds) > 0
    episodes_with_clips = set()
    for i in range(len(ds)):
        c = ds.clip(i)
        stamps = [int(s) for s in c['stamps']]
        # the clip's frames are consecutive plan_due ticks of one episode, in order
        k = [d[0] for d in due].index(stamps[0])
        window = due[k:k + P + 1 + H]
        assert stamps == [d[0] for d in window]
        assert len({d[1] for d in window}) == 1, 'clip crosses an episode boundary'
        assert [d[2] for d in window] == list(range(window[0][2], window[0][2] + 10 * (P + H + 1), 10))
        episodes_with_clips.add(window[0][1])
        for f, st in zip(c['frames'], stamps):
            np.testing.assert_array_equal(f, images[st])
        t_stamp = stamps[P]
        np.testing.assert_allclose(c['trajectory'], plans[t_stamp])
        # reward of policy step j: the ticks after its plan_due tick up to and including the next one
        for j in range(H):
            s0, s1 = stamps[P + j], stamps[P + j + 1]
            expect = sum(s[4] for s in statuses if s0 < s[0] <= s1)
            assert c['rewards'][j] == pytest.approx(expect, rel=1e-5)
    assert episodes_with_clips == {1, 2}
    # every clip that fits inside an episode is there: with n plan_due ticks in an episode, t runs
    # over P .. n-1-H (the last tick's reward window is cut by the episode's end and is never used)
    per_ep = {}
    for d in due:
        per_ep[d[1]] = per_ep.get(d[1], 0) + 1
    assert len(ds) == sum(n - P - H for n in per_ep.values())


def read_odom(bag: Path) -> dict[int, tuple[float, float, float]]:
    """Independent read of the bag's odom: stamp -> (x, y, yaw)."""
    from rosbags.highlevel import AnyReader

    out = {}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages(connections=[c for c in reader.connections if c.topic == '/odom']):
            m = reader.deserialize(raw, conn.msgtype)
            q = m.pose.pose.orientation
            out[m.header.stamp.sec * 10**9 + m.header.stamp.nanosec] = (
                m.pose.pose.position.x, m.pose.pose.position.y, 2 * np.arctan2(q.z, q.w))
    return out


def test_driven_trajectory_is_the_recorded_path_in_the_current_base_link(recorded, tmp_path):
    from i2d_world_model.evaluate_fidelity import psnr
    from i2d_world_model.plan_warp import PlanWarp

    ds = D.BagClipDataset(recorded.parent, past_frames=P, horizon=H, cache_dir=tmp_path / 'cache', trajectory='driven')
    plan_ds = D.BagClipDataset(recorded.parent, past_frames=P, horizon=H, cache_dir=tmp_path / 'cache')
    assert len(ds) == len(plan_ds) > 0  # every step of the bag has its odom
    odom = read_odom(recorded)
    warp = PlanWarp(C.PlanWarpConfig(), *ds.clip(0)['frames'].shape[1:3])
    gain = []
    for i in range(0, len(ds), 7):
        c = ds.clip(i)
        x0, y0, yaw0 = odom[int(c['stamps'][P])]
        for k in range(H):
            x, y, _ = odom[int(c['stamps'][P + 1 + k])]
            # the waypoint is the later position seen from the pose at t (x forward, y left)
            fwd = np.cos(yaw0) * (x - x0) + np.sin(yaw0) * (y - y0)
            left = -np.sin(yaw0) * (x - x0) + np.cos(yaw0) * (y - y0)
            np.testing.assert_allclose(c['trajectory'][k], [fwd, left], atol=1e-4)
        np.testing.assert_array_equal(c['plan'], plan_ds.clip(i)['trajectory'])
        assert 0.5 < c['trajectory'][0, 0] < 2.0  # about a metre per policy step
        # the warp along the driven path predicts the next recorded frame better than the frame itself
        cur = torch.from_numpy(c['frames'][P]).permute(2, 0, 1)[None].float() / 127.5 - 1
        pred = warp.predict(cur, torch.from_numpy(c['trajectory'])[None])[0, 0]
        pred = ((pred + 1) * 127.5).round().byte().permute(1, 2, 0).numpy()
        gain.append(psnr(pred, c['frames'][P + 1]) - psnr(c['frames'][P], c['frames'][P + 1]))
    assert np.mean(gain) > 0, gain


def test_item_matches_world_model_batch(recorded, tmp_path):
    from i2d_world_model.world_model import DiffDreamer

    cfg = C.tiny()
    ds = D.BagClipDataset(recorded.parent, past_frames=cfg.past_frames, horizon=cfg.horizon,
                          size=cfg.frame_shape[1:], cache_dir=tmp_path / 'cache')
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch['frames'].shape == (2, cfg.clip_frames, *cfg.frame_shape) and batch['frames'].dtype == torch.uint8
    assert batch['trajectory'].shape == (2, cfg.horizon, 2) and batch['rewards'].shape == (2, cfg.horizon)
    loss, logs = DiffDreamer(cfg).loss(batch)
    assert torch.isfinite(loss) and 'reward' in logs
    with pytest.raises(ValueError, match='trajectory must be one of'):
        D.BagClipDataset(recorded.parent, trajectory='odom')


def test_corrupt_and_truncated_bags_are_skipped_with_a_warning(recorded, tmp_path, caplog):
    root = tmp_path / 'bags'
    shutil.copytree(recorded, root / 'good')
    trunc = root / 'truncated'
    shutil.copytree(recorded, trunc)
    mcap = next(trunc.glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 3])
    garbage = root / 'garbage'
    garbage.mkdir()
    (garbage / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: 9, storage_identifier: mcap}\n')
    (garbage / 'garbage_0.mcap').write_bytes(b'\x00not an mcap file' * 100)
    good_only = D.BagClipDataset(recorded, cache_dir=None)
    with caplog.at_level(logging.WARNING, logger='i2d_world_model.dataset'):
        ds = D.BagClipDataset(root, cache_dir=tmp_path / 'cache')
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any('garbage' in m for m in warned) and any('truncated' in m for m in warned), warned
    assert sorted(Path(p).name for p in ds.skipped) == ['garbage', 'truncated']
    assert [s.name for s in ds.steps] == ['good']
    assert len(ds) == len(good_only) > 0


def test_cache_is_reused_and_invalidated_when_the_bag_changes(recorded, tmp_path, monkeypatch):
    root = tmp_path / 'bags'
    shutil.copytree(recorded, root / 'b')
    cache = tmp_path / 'cache'
    first = D.BagClipDataset(root, cache_dir=cache)
    assert first.cache_hits == 0 and len(list(cache.glob('*.npz'))) == 1

    def no_decode(_bag):
        raise AssertionError('decoded although cached')
    monkeypatch.setattr(D, 'decode_bag', no_decode)
    second = D.BagClipDataset(root, cache_dir=cache)
    assert second.cache_hits == 1 and len(second) == len(first)
    for k in ('frames', 'trajectory', 'rewards'):
        np.testing.assert_array_equal(first.clip(3)[k], second.clip(3)[k])
    monkeypatch.undo()
    meta = root / 'b' / 'metadata.yaml'
    meta.write_text(meta.read_text() + '\n')  # size + mtime change -> new key
    third = D.BagClipDataset(root, cache_dir=cache)
    assert third.cache_hits == 0 and len(list(cache.glob('*.npz'))) == 1


def test_resize_box_filter():
    f = np.arange(4 * 4 * 3, dtype=np.uint8).reshape(1, 4, 4, 3)
    out = D.resize_frames(f, (2, 2))
    assert out.shape == (1, 2, 2, 3)
    assert out[0, 0, 0, 0] == round(f[0, :2, :2, 0].mean())


def test_record_dataset_passes_planner_options_to_drive(tmp_path):
    from i2d_world_model import record_dataset as R

    args = R.parse_args(['--out', str(tmp_path), '--planner', 'dpa', '--random-init', '--episodes', '2',
                         '--eta', '1'])
    cmd = R.drive_command(args, 'test_traffic', 3, tmp_path / 'b', tmp_path / 'r')
    assert cmd[1:3] == ['-m', 'i2d_bringup.drive']
    for flag, value in (('--scenario', 'test_traffic'), ('--seed', '3'), ('--episodes', '2'), ('--planner', 'dpa'),
                        ('--record', str(tmp_path / 'b'))):
        assert cmd[cmd.index(flag) + 1] == value
    assert '--random-init' in cmd and cmd[cmd.index('--eta') + 1] == '1.0'


def test_study_plan_warp_runs_on_a_recorded_bag(recorded, capsys):
    from i2d_world_model import study_plan_warp

    assert study_plan_warp.main(['--bags', str(recorded.parent), '--every', '3', '--max-clips', '6']) == 0
    out = capsys.readouterr().out
    for section in ('1. |plan y - driven y|', '2. |heading', '3. the warp alone', '4. the probe'):
        assert section in out
    warp = next(line for line in out.splitlines() if line.startswith('driven, lag rule'))
    copy = next(line for line in out.splitlines() if line.startswith('nothing (= copy_last)'))
    assert float(warp.split()[-9]) > float(copy.split()[-9])  # k = 1: the warp beats the still frame


def test_record_dataset_stopped_by_sigterm_closes_the_bag_and_says_so(tmp_path):
    """record_dataset as a process, SIGTERM while drive records: drive gets it too (its nodes stop, none
    left), the bag is closed and readable, record_summary.json marks the run interrupted, one line, 143."""
    import json
    import signal
    import time

    out = tmp_path / 'data'
    proc = subprocess.Popen([sys.executable, '-m', 'i2d_world_model.record_dataset', '--out', str(out), '--scenarios',
                             'day_straight', '--seeds', '0', '--episodes', '50'], env=ros_environment(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / '.runs' / 'day_straight_s0' / 'logs' / 'bag_recorder.log'
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            if log.is_file() and 'all topics found' in log.read_text(errors='replace'):
                break
            time.sleep(0.2)
        time.sleep(4.0)   # the graph connects, the first episode starts
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 143, err
    assert err.strip().splitlines() == [
        f'record_dataset: stopped on SIGTERM while recording day_straight_s0: {out / "day_straight_s0"} holds the '
        'episodes up to the stop (delete it to record the run again)'], err
    left = subprocess.run(['pgrep', '-f', str(out)], capture_output=True, text=True).stdout.split()
    assert not left, f'processes left running: {left}'
    [entry] = json.loads((out / 'record_summary.json').read_text())
    assert entry['bag'] == 'day_straight_s0' and entry['interrupted'] and entry['bag_closed']
    by_episode: dict[int, list[int]] = {}
    for _st, episode, step, _due, _r in read_raw(out / 'day_straight_s0')[0]:
        by_episode.setdefault(episode, []).append(step)
    assert by_episode and all(v == list(range(len(v))) for v in by_episode.values())   # whole ticks
    bridge_log = (log.parent / 'sim_bridge.log').read_text(errors='replace')
    assert bridge_log.strip().splitlines()[-1] == 'sim_bridge: stopped on SIGINT', bridge_log[-500:]
