"""drive --imagine: imagined.png through the diffdreamer node (the frames and plans kept, the point
chosen, the picture), and one short drive of the whole graph that writes it."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from i2d_bringup import imagined
from i2d_common.dds import free_domain_id, ros_environment


def test_step_frames_match_by_stamp_in_any_order():
    k = imagined.StepFrames(keep=4, recent=8)
    k.on_status(0, 0, plan_due=True, final=False)   # status first (the usual order)
    k.on_frame(0, 'f0')
    k.on_frame(5, 'f5')                              # a tick that is no policy step
    k.on_status(5, 5, plan_due=False, final=False)
    k.on_frame(10, 'f10')                            # frame before its status (executor order)
    k.on_plan(10, 'p10')
    k.on_status(10, 10, plan_due=True, final=False)
    k.on_plan(0, 'p0')
    k.on_frame(13, 'f13')                            # the final tick: frame, then the final status
    k.on_status(13, 13, plan_due=False, final=True)
    steps = k.steps()
    assert [(s.tick, s.frame, s.plan, s.final) for s in steps] == [
        (0, 'f0', 'p0', False), (10, 'f10', 'p10', False), (13, 'f13', None, True)]
    assert k.has_final()
    for t in range(20, 80, 10):                      # only the last `keep` steps are kept
        k.on_status(t, t, True, False)
        k.on_frame(t, f'f{t}')
    assert [s.tick for s in k.steps()] == [40, 50, 60, 70] and not k.has_final()
    k.reset()                                        # a new episode
    assert k.steps() == []
    k.on_frame(100, 'f100')                          # its first frame before its first status
    k.reset()
    k.on_status(100, 0, True, False)
    assert [s.frame for s in k.steps()] == ['f100']


def test_the_point_is_H_steps_before_the_end():
    p = imagined.choose_point(n_steps=21, past_frames=5, horizon=9)   # 20 policy steps + the final tick
    assert p.t == 11 and p.context == [6, 7, 8, 9, 10, 11] and p.future == list(range(12, 21))
    short = imagined.choose_point(n_steps=12, past_frames=5, horizon=9)
    assert short.t == 2 and short.context == [0, 0, 0, 0, 1, 2] and short.future == list(range(3, 12))
    tiny = imagined.choose_point(n_steps=4, past_frames=5, horizon=9)
    assert tiny.t == 0 and tiny.context == [0] * 6 and tiny.future == [1, 2, 3]
    with pytest.raises(ValueError, match='no policy step'):
        imagined.choose_point(0, 5, 9)


def test_plans_left_straight_right_and_the_planner_s():
    wp = np.stack([np.arange(1, 10), np.r_[0.1, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2]], 1)
    rows = imagined.plan_rows(9, wp, 'DPA')
    assert len(rows) == 4 and [r.planner for r in rows] == [False, False, False, True]
    left, straight, right, planner = (r.waypoints for r in rows)
    assert np.allclose(left[:, 0], np.arange(1, 10)) and np.allclose(np.diff(left[:, 1], prepend=0), imagined.TURN_DY)
    assert np.allclose(straight[:, 1], 0) and np.allclose(right[:, 1], -left[:, 1])   # y is + left
    assert np.array_equal(planner, wp) and "DPA's plan" in rows[3].label
    assert len(imagined.plan_rows(9, None, 'DPA')) == 3


def test_picture_and_summary(tmp_path):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(15)]
    rows = imagined.plan_rows(9, None, 'DPA')
    for r in rows[:2]:
        r.frames, r.rewards = np.stack(frames[6:]), [1.0] * 9
    rows[2].error = 'the model imagines 64x64'
    imagined.draw(tmp_path / 'i.png', frames[:6], frames[6:14], rows, 'a title', 9, ends_episode=True)
    import cv2
    img = cv2.imread(str(tmp_path / 'i.png'))
    assert img is not None and img.shape[1] > 15 * 64 * 2
    out = imagined.write_summary(tmp_path / 'i.json', {'tick': 3}, rows, frames[6:14])
    assert json.loads((tmp_path / 'i.json').read_text()) == out
    assert out['rows'][0]['mae_vs_recorded'] == [0.0] * 8      # the same frames: no error, 8 recorded
    assert out['rows'][2]['error'] == 'the model imagines 64x64'


def test_drive_imagine_writes_the_picture_through_the_graph(tmp_path):
    """A short drive (test_straight, 20 m, the rule planner) with --imagine: diffdreamer runs as a
    process of the graph with no parameters (the shipped world model) and answers the four requests."""
    run = tmp_path / 'run'
    cmd = [sys.executable, '-m', 'i2d_bringup.drive', '--scenario', 'test_straight', '--episodes', '1',
           '--seed', '3', '--planner', 'rule', '--quiet', '--no-plot', '--imagine', '--run-dir', str(run),
           '--domain-id', str(free_domain_id())]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, env=ros_environment(), capture_output=True, text=True, timeout=400)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert 'uncleanly' not in out and 'not written' not in out, out
    assert (run / 'imagined.png').stat().st_size > 10_000
    summary = json.loads((run / 'imagined.json').read_text())
    ep = json.loads((run / 'metrics.json').read_text())['episodes'][0]
    # t is H = 9 policy steps before the final tick; the context its P + 1 = 6 policy steps
    assert summary['future_ticks'][-1] == ep['steps'] and len(summary['future_ticks']) == 9
    assert np.all(np.diff(summary['context_ticks']) == 10) and summary['context_ticks'][-1] == summary['tick']
    assert [r['label'].split(':')[0] for r in summary['rows'][:3]] == ['left', 'straight', 'right']
    assert "rule planner's plan" in summary['rows'][3]['label']
    for r in summary['rows']:
        assert 'error' not in r, r
        assert len(r['rewards']) == 9 and len(r['mae_vs_recorded']) == 9
    log = (run / 'logs' / 'diffdreamer.log').read_text()
    assert 'the shipped world model' in log and 'diffdreamer_default.pt' in log, log
    print(f'drive --imagine: {time.monotonic() - t0:.1f} s')


def test_drive_options_start_diffdreamer_on_the_shipped_model(tmp_path):
    from i2d_bringup.drive import expected_subscriptions, parse_args, required_subscribers, stack_specs

    args = parse_args(['--planner', 'rule', '--imagine'])
    spec = next(s for s in stack_specs(args) if s.name == 'diffdreamer')
    assert spec.package == 'i2d_world_model' and dict(spec.parameters) == {}   # the node's default: shipped
    assert args.camera_size == [64, 64]                      # no DPA: the camera takes the world model's size
    pairs = expected_subscriptions(args)
    assert ('camera/image_raw', 'drive') in pairs and ('plan', 'drive') in pairs
    assert 'camera/image_raw:1' in required_subscribers(args)   # drive's own: the bridge waits for it
    plain = parse_args(['--planner', 'rule'])
    assert all(s.name != 'diffdreamer' for s in stack_specs(plain))
    assert ('camera/image_raw', 'drive') not in expected_subscriptions(plain)

    good = tmp_path / 'wm.pt'
    from i2d_world_model import config as C
    from i2d_world_model.world_model import DiffDreamer
    DiffDreamer(C.tiny()).save(good)
    own = parse_args(['--planner', 'rule', '--imagine', '--world-model', str(good)])
    spec = next(s for s in stack_specs(own) if s.name == 'diffdreamer')
    assert spec.parameters == {'checkpoint': str(good.resolve())} and own.camera_size == [16, 16]
    bad = tmp_path / 'bad.pt'
    bad.write_bytes(good.read_bytes()[:1000])
    with pytest.raises(SystemExit):
        parse_args(['--planner', 'rule', '--imagine', '--world-model', str(bad)])
    with pytest.raises(SystemExit):
        parse_args(['--planner', 'rule', '--world-model', str(good)])    # --world-model needs --imagine
