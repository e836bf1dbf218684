"""Tests of the PID path follower core (i2d_control.path_tracking)."""
import dataclasses
import math

import numpy as np
import pytest

from i2d_control.path_tracking import (FollowerConfig, PathFollower, plan_start, relative_pose,
                                       simulate_unicycle, tracking_errors, transform_path,
                                       validate_path, wrap_angle)

DT = 0.05
V = 7.0 / 3.6


# ---------------------------------------------------------------- geometry
def test_relative_pose_hand_case():
    x, y, yaw = relative_pose((1.0, 2.0, math.pi / 2), (1.0, 5.0, math.pi))
    assert (x, y, yaw) == pytest.approx((3.0, 0.0, math.pi / 2))
    x, y, yaw = relative_pose((0.0, 0.0, 0.0), (2.0, -1.0, -0.3))
    assert (x, y, yaw) == pytest.approx((2.0, -1.0, -0.3))
    assert relative_pose((0, 0, 3.0), (0, 0, -3.0))[2] == pytest.approx(wrap_angle(-6.0))


def test_transform_path_plan_at_a_read_from_b():
    # A faces north at (10, 5): its point (2, 1) (2 m ahead, 1 m left) is (9, 7) in map.
    # B faces west at (9, 4): (9, 7) is 3 m to B's right, straight abeam.
    pose_a, pose_b = (10.0, 5.0, math.pi / 2), (9.0, 4.0, math.pi)
    out = transform_path(np.array([[2.0, 1.0], [0.0, 0.0]]), pose_a, pose_b)
    np.testing.assert_allclose(out, [[0.0, -3.0], [-1.0, -1.0]], atol=1e-12)
    np.testing.assert_allclose(plan_start(pose_a, pose_b), [-1.0, -1.0], atol=1e-12)
    # same pose: identity; and back again
    pts = np.random.default_rng(0).normal(size=(7, 2))
    np.testing.assert_allclose(transform_path(pts, pose_a, pose_a), pts, atol=1e-12)
    np.testing.assert_allclose(transform_path(transform_path(pts, pose_a, pose_b), pose_b, pose_a),
                               pts, atol=1e-12)


# ---------------------------------------------------------- tracking errors
def test_tracking_error_signs():
    xs = np.arange(1.0, 10.0)
    ct, he = tracking_errors(np.stack([xs, np.full(9, 1.0)], 1), 2.0)
    assert ct == pytest.approx(1.0) and he == pytest.approx(0.0)   # path to the LEFT: +
    ct, he = tracking_errors(np.stack([xs, np.full(9, -0.5)], 1), 2.0)
    assert ct == pytest.approx(-0.5) and he == pytest.approx(0.0)  # to the right: -
    ct, he = tracking_errors(np.stack([xs, 0.3 * xs], 1), 2.0, start=(0.0, 0.0))
    assert ct == pytest.approx(0.0, abs=1e-12)
    assert he == pytest.approx(math.atan(0.3))                     # turns left: +
    ct, he = tracking_errors(np.stack([xs, -0.3 * xs], 1), 2.0, start=(0.0, 0.0))
    assert he == pytest.approx(-math.atan(0.3))


def test_tracking_errors_heading_is_taken_at_the_lookahead():
    # straight for 4 m, then 45 deg left
    path = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 1.0], [6.0, 2.0]])
    assert tracking_errors(path, 1.0, start=(0, 0))[1] == pytest.approx(0.0)
    assert tracking_errors(path, 6.0, start=(0, 0))[1] == pytest.approx(math.pi / 4)


def test_start_of_an_older_plan():
    # Planned along y = 0 at the origin; the car then drove 1.2 m on and 0.3 m to the left.
    plan = np.stack([np.arange(1.0, 10.0), np.zeros(9)], 1)
    pose_then, pose_now = (0.0, 0.0, 0.0), (1.2, 0.3, 0.0)
    path_now = transform_path(plan, pose_then, pose_now)
    start = plan_start(pose_then, pose_now)
    np.testing.assert_allclose(start, [-1.2, -0.3])
    assert tracking_errors(path_now, 2.0, start=start)[0] == pytest.approx(-0.3)
    # Without the start the first segment is extended backwards: the same on a straight plan.
    assert tracking_errors(path_now, 2.0)[0] == pytest.approx(-0.3)


def test_tracking_errors_edge_cases():
    assert tracking_errors(np.array([[2.0, 2.0]]), 2.0) == pytest.approx((0.0, math.pi / 4))
    assert tracking_errors(np.array([[1.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), 2.0) == pytest.approx((0.0, 0.0))
    with pytest.raises(ValueError):
        tracking_errors(np.zeros((0, 2)), 2.0)
    with pytest.raises(ValueError):
        tracking_errors(np.array([[1.0, np.nan]]), 2.0)
    with pytest.raises(ValueError):
        tracking_errors(np.zeros((3, 3)), 2.0)


# -------------------------------------------------------------- validation
def test_validate_path_reasons():
    cfg = FollowerConfig()
    good = np.stack([np.arange(1.0, 10.0), np.linspace(0, 2, 9)], 1)
    assert validate_path(good, cfg) is None
    assert 'empty' in validate_path(np.zeros((0, 2)), cfg)
    bad = good.copy()
    bad[2, 1] = np.nan
    assert 'NaN' in validate_path(bad, cfg)
    many = np.stack([np.linspace(0.1, 20, 51), np.zeros(51)], 1)
    assert 'max_path_poses' in validate_path(many, cfg)
    far = good.copy()
    far[-1] = (40.0, 0.0)
    assert 'max_path_extent' in validate_path(far, cfg)
    back = good.copy()
    back[4, 0] = back[3, 0]
    assert 'not strictly increasing' in validate_path(back, cfg)
    assert 'shape' in validate_path(np.zeros((4, 3)), cfg)


def test_config_check():
    assert FollowerConfig().check() is None
    assert 'lookahead' in FollowerConfig(lookahead=0.0).check()
    assert 'max_yaw_rate' in FollowerConfig(max_yaw_rate=0.0).check()
    assert 'kp_cross_track' in FollowerConfig(kp_cross_track=-0.1).check()
    assert FollowerConfig(kp_cross_track=20.0).check() is None  # unusual is not invalid
    assert 'max_path_poses' in FollowerConfig(max_path_poses=0).check()
    f = PathFollower(FollowerConfig(target_speed=5.0, max_speed=3.0))  # allowed: clipped
    assert f.follow(0.0, 0.0, 5.0, DT)[0] == 3.0
    assert 'finite' in FollowerConfig(k_heading=math.nan).check()
    with pytest.raises(ValueError):
        PathFollower(FollowerConfig(stale_after=0.0))
    f = PathFollower()
    with pytest.raises(ValueError):
        f.cfg = FollowerConfig(kp_cross_track=-1.0)


# ------------------------------------------------------------ control laws
def test_follow_signs_and_limits():
    f = PathFollower()
    cfg = f.cfg
    assert f.follow(0.5, 0.0, V, DT)[1] > 0       # path to the left: turn left
    f.reset()
    assert f.follow(0.0, -0.2, V, DT)[1] < 0      # path turns right: turn right
    f.reset()
    v, w = f.follow(50.0, 3.0, V, DT)
    assert w == cfg.max_yaw_rate
    f.reset()
    assert f.follow(-50.0, -3.0, V, DT)[1] == -cfg.max_yaw_rate
    f.reset()
    assert f.follow(0.0, 0.0, V, DT) == pytest.approx((V, 0.0))
    f.reset()
    v, _ = f.follow(0.0, 0.0, 0.0, DT)            # too slow: push above target, within max
    assert cfg.target_speed < v <= cfg.max_speed
    f.reset()
    assert f.follow(0.0, 0.0, 20.0, DT)[0] == 0.0  # far too fast: clipped at 0, never reverse
    with pytest.raises(ValueError):
        f.follow(math.nan, 0.0, V, DT)


def test_hold_lane_signs():
    f = PathFollower()
    assert f.hold_lane(0.5, 0.0, V, DT)[1] < 0   # car left of the centre: steer right
    f.reset()
    assert f.hold_lane(-0.5, 0.0, V, DT)[1] > 0
    f.reset()
    assert f.hold_lane(0.0, 0.2, V, DT)[1] < 0   # car turned left of the lane: steer right


def test_hold_lane_converges_in_the_unicycle():
    f = PathFollower()
    x, y, yaw = 0.0, 0.8, 0.1  # lane centre y = 0, heading +x
    for _ in range(int(8.0 / DT)):
        _, w = f.hold_lane(y, yaw, V, DT)
        x += V * math.cos(yaw) * DT
        y += V * math.sin(yaw) * DT
        yaw += w * DT
    assert abs(y) < 0.02 and abs(yaw) < 0.02


def test_is_stale():
    f = PathFollower(FollowerConfig(stale_after=1.5))
    assert not f.is_stale(1.5) and f.is_stale(1.51) and f.is_stale(math.nan)


def test_new_cfg_is_taken_at_once():
    f = PathFollower()
    f.cfg = dataclasses.replace(f.cfg, max_yaw_rate=0.1)
    assert f.follow(5.0, 0.0, V, DT)[1] == pytest.approx(0.1)


# ---------------------------------------------------------- unicycle sim
def _straight(y=0.0):
    xs = np.arange(-5.0, 120.0, 1.0)
    return np.stack([xs, np.full_like(xs, y)], 1)


def _step_metrics(tr, target=0.0, offset=1.0):
    t, e = tr[:, 0], tr[:, 2] - target
    overshoot = max(0.0, float(e.max())) / offset if offset > 0 else 0.0
    out5 = np.nonzero(np.abs(e) > 0.05 * offset)[0]
    settle5 = t[out5[-1] + 1] if len(out5) else 0.0
    out2 = np.nonzero(np.abs(e) > 0.02 * offset)[0]
    settle2 = t[out2[-1] + 1] if len(out2) else 0.0
    return overshoot, settle5, settle2


def test_converges_from_a_1m_offset_with_small_overshoot():
    """The tuning target: 1 m right of a straight path at 7 km/h, dt 0.05 s."""
    tr = simulate_unicycle(PathFollower(), _straight(), (0.0, -1.0, 0.0), 15.0, dt=DT)
    overshoot, settle5, settle2 = _step_metrics(tr, target=0.0, offset=1.0)
    # defaults measured: 1.6 % overshoot, inside 5 cm after 2.9 s, inside 2 cm after 3.2 s
    assert overshoot < 0.05
    assert settle5 < 4.0
    assert settle2 < 5.0
    assert np.all(np.abs(tr[:, 5]) <= FollowerConfig().max_yaw_rate + 1e-12)
    np.testing.assert_allclose(tr[:, 4], V)  # speed held at 7 km/h
    # and from the left, symmetric
    tr = simulate_unicycle(PathFollower(), _straight(), (0.0, 1.0, 0.0), 15.0, dt=DT)
    assert float(-tr[:, 2].min()) < 0.05 and abs(tr[-1, 2]) < 0.01


def test_follows_a_lane_change_without_oscillating():
    """A path whose y steps by 4 m over 9 m of x (the bins' steepest slope) then runs straight."""
    xs = np.arange(-5.0, 120.0, 1.0)
    ys = np.clip((xs - 10.0) / 9.0 * 4.0, 0.0, 4.0)
    tr = simulate_unicycle(PathFollower(), np.stack([xs, ys], 1), (0.0, 0.0, 0.0), 30.0, dt=DT)
    x, y = tr[:, 1], tr[:, 2]
    err = y - np.interp(x, xs, ys)
    assert np.abs(err).max() < 0.5          # measured 0.43 m (the corners are cut)
    assert y.max() - 4.0 < 0.05             # measured 8 mm overshoot of the new lane
    assert abs(y[-1] - 4.0) < 0.01
    after = y[x > 22.0] - 4.0               # once past the manoeuvre: no oscillation
    assert np.count_nonzero(np.diff(np.sign(after[np.abs(after) > 0.005])) != 0) <= 1
    # one left lobe then one right lobe of yaw rate (ripples below 0.1 rad/s aside)
    w = tr[:, 5]
    assert np.count_nonzero(np.diff(np.sign(w[np.abs(w) > 0.1])) != 0) == 1
    assert np.abs(w).max() < FollowerConfig().max_yaw_rate  # not even saturated


def test_integral_removes_a_yaw_rate_bias():
    tr = simulate_unicycle(PathFollower(), _straight(), (0.0, 0.0, 0.0), 40.0, dt=DT,
                           yaw_rate_bias=0.02)
    assert abs(tr[-1, 2]) < 0.005
    no_i = PathFollower(FollowerConfig(ki_cross_track=0.0))
    tr = simulate_unicycle(no_i, _straight(), (0.0, 0.0, 0.0), 40.0, dt=DT, yaw_rate_bias=0.02)
    assert abs(tr[-1, 2]) > 0.02  # P only: a steady offset of bias / kp


def test_speed_loop_reaches_target_through_a_lag():
    tr = simulate_unicycle(PathFollower(), _straight(), (0.0, 0.0, 0.0), 10.0, dt=DT,
                           speed0=0.0, speed_tau=0.5)
    v = tr[:, 4]
    assert v[-1] == pytest.approx(V, abs=0.01)
    assert v.max() < V * 1.05                              # measured 3.4 % overshoot
    assert np.all(np.abs(v[tr[:, 0] >= 4.5] - V) < 0.02 * V)  # inside 2 % after 3.8 s


def test_replanned_paths_followed_with_follow_plan():
    """A plan every 10 ticks (one policy step) towards y = 0, tracked between replans."""
    for use_start in (True, False):
        f = PathFollower()
        pose = [0.0, -1.0, 0.0]
        plan = plan_pose = None
        ys = []
        for k in range(int(12.0 / DT)):
            if k % 10 == 0:  # plan in the current base_link: aim at y = 0, 0.25 m per step
                plan_pose = tuple(pose)
                ahead = transform_path(_straight(), (0, 0, 0), plan_pose)
                ahead = ahead[ahead[:, 0] > 0.5][:9]
                ys_ = np.cumsum(np.clip(np.diff(ahead[:, 1], prepend=0.0), -0.45, 0.45))
                plan = np.stack([ahead[:, 0], ys_], 1)
            if use_start:
                _, w = f.follow_plan(plan, plan_pose, tuple(pose), V, DT)
            else:
                _, w = f.follow_path(transform_path(plan, plan_pose, tuple(pose)), V, DT)
            pose[0] += V * math.cos(pose[2]) * DT
            pose[1] += V * math.sin(pose[2]) * DT
            pose[2] += w * DT
            ys.append(pose[1])
        ys = np.array(ys)
        assert ys.max() < 0.1, use_start
        assert abs(ys[-1]) < 0.03, use_start
