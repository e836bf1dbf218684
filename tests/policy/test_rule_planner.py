"""Tests of the privileged rule-based planner (i2d_policy.rule_planner)."""
import math

import numpy as np
import pytest

from i2d_policy.actions import DEFAULT_ACTION_SPACE as A
from i2d_policy.rule_planner import RulePlanner, RulePlannerConfig

W = 3.5      # lane width
L, WID = 4.8, 2.0


def car(x, y, yaw=0.0):
    return [x, y, yaw, L, WID]


def traffic(*rows):
    return np.array(rows, dtype=float).reshape(-1, 5)


def dy(bins):
    return A.bins_to_dy(bins)


def test_free_road_centred_goes_straight():
    p = RulePlanner()
    np.testing.assert_array_equal(p.plan(1, 3, W, 0.0, 0.0, None), np.full(9, 5))
    np.testing.assert_array_equal(p.plan(1, 3, W, 0.0, 0.0, np.zeros((0, 5))), np.full(9, 5))
    # cars in the other lanes, even close, do not matter while the own lane is clear
    others = traffic(car(5.0, W), car(8.0, -W), car(-3.0, W))
    np.testing.assert_array_equal(p.plan(1, 3, W, 0.0, 0.0, others), np.full(9, 5))
    assert p.target_lane is None
    out = p.plan(1, 3, W, 0.0, 0.0, None)
    assert out.dtype == np.int64 and out.shape == (A.horizon,)


@pytest.mark.parametrize('offset', [0.3, 0.5, 1.2])
def test_offset_left_gives_bins_to_the_right(offset):
    bins = RulePlanner().plan(1, 3, W, offset, 0.0, None)
    assert np.all(bins <= 5) and bins[0] < 5
    assert abs(dy(bins).sum() + offset) <= A.bin_width  # back to the centre, within a bin
    mirrored = RulePlanner().plan(1, 3, W, -offset, 0.0, None)
    np.testing.assert_array_equal(mirrored, 10 - bins)  # offset right: bins to the left


def test_heading_error_is_corrected():
    bins = RulePlanner().plan(1, 3, W, 0.0, 0.1, None)  # car turned left of the lane
    assert np.all(bins <= 5) and np.any(bins < 5)


def test_slow_car_ahead_changes_to_a_free_adjacent_lane():
    p = RulePlanner()
    bins = p.plan(1, 3, W, 0.0, 0.0, traffic(car(12.0, 0.0)))
    assert p.target_lane == 0  # both free: prefer the left lane
    assert np.all(bins >= 5) and bins[0] == 10
    wp = A.bins_to_waypoints(bins)
    assert np.all(np.diff(wp[:, 1]) >= 0)
    assert 0.9 * W < wp[-1, 1] <= W + A.bin_width / 2  # most of the way to the left lane's centre
    assert np.all(np.abs(dy(bins)) <= A.max_abs_dy)
    # left lane taken: go right
    p = RulePlanner()
    bins = p.plan(1, 3, W, 0.0, 0.0, traffic(car(12.0, 0.0), car(20.0, W)))
    assert p.target_lane == 2 and np.all(bins <= 5) and bins[0] == 0
    # prefer_left=False picks the right lane of two free ones
    p = RulePlanner(RulePlannerConfig(prefer_left=False))
    p.plan(1, 3, W, 0.0, 0.0, traffic(car(12.0, 0.0)))
    assert p.target_lane == 2


def test_more_room_ahead_wins_over_side_preference():
    p = RulePlanner()
    p.plan(1, 3, W, 0.0, 0.0, traffic(car(12.0, 0.0), car(24.0, W)))  # left free but shorter
    assert p.target_lane == 2


def test_far_car_does_not_trigger():
    p = RulePlanner()
    gap = RulePlannerConfig().trigger_gap
    far = gap + L + 0.5  # centre-to-centre distance beyond the bumper gap
    np.testing.assert_array_equal(p.plan(1, 3, W, 0.0, 0.0, traffic(car(far, 0.0))), np.full(9, 5))
    assert p.target_lane is None


def test_both_adjacent_lanes_blocked_keeps_lane():
    p = RulePlanner()
    cars = traffic(car(10.0, 0.0), car(1.0, W), car(-2.0, -W))  # alongside left, just behind right
    np.testing.assert_array_equal(p.plan(1, 3, W, 0.0, 0.0, cars), np.full(9, 5))
    assert p.target_lane is None
    assert 'no free adjacent lane' in p.last_reason


@pytest.mark.parametrize('lane,count,side_y', [(0, 3, -W), (2, 3, W), (0, 1, None)])
def test_never_leaves_the_road(lane, count, side_y):
    p = RulePlanner()
    rows = [car(10.0, 0.0)]
    if side_y is not None:
        rows.append(car(2.0, side_y))  # the only adjacent lane is blocked
    bins = p.plan(lane, count, W, 0.0, 0.0, traffic(*rows))
    np.testing.assert_array_equal(bins, np.full(9, 5))
    assert p.target_lane is None


def test_edge_lanes_change_inwards_only():
    p = RulePlanner()
    p.plan(0, 3, W, 0.0, 0.0, traffic(car(10.0, 0.0)))
    assert p.target_lane == 1
    p = RulePlanner()
    p.plan(2, 3, W, 0.0, 0.0, traffic(car(10.0, 0.0)))
    assert p.target_lane == 1


def test_fuzz_stays_within_the_road_lanes():
    rng = np.random.default_rng(3)
    p = RulePlanner()
    for _ in range(400):
        count = int(rng.integers(1, 5))
        lane = int(rng.integers(0, count))
        off = float(rng.uniform(-1.5, 1.5))
        he = float(rng.uniform(-0.2, 0.2))
        n = int(rng.integers(0, 8))
        tr = np.column_stack([rng.uniform(-20, 40, n), rng.uniform(-3 * W, 3 * W, n),
                              rng.uniform(-0.2, 0.2, n), np.full(n, L), np.full(n, WID)])
        if rng.random() < 0.3:
            p.reset()
        bins = p.plan(lane, count, W, off, he, tr)
        assert bins.shape == (9,) and bins.min() >= 0 and bins.max() <= 10
        assert p.target_lane is None or 0 <= p.target_lane < count
        # the waypoints' lateral position, in the lane frame, between the outer lane centres
        wp = A.bins_to_waypoints(bins)
        n_lat = wp[:, 0] * math.sin(he) + wp[:, 1] * math.cos(he) + off  # from own centre, + left
        assert np.all(n_lat <= lane * W + max(off, 0) + A.bin_width)
        assert np.all(n_lat >= -(count - 1 - lane) * W + min(off, 0) - A.bin_width)


def test_commits_to_the_target_lane_until_reached():
    p = RulePlanner()
    p.plan(1, 3, W, 0.0, 0.0, traffic(car(12.0, 0.0)))
    assert p.target_lane == 0
    # half way, the slow car has gone from view: still heading for lane 0
    bins = p.plan(1, 3, W, 1.4, 0.0, None)
    assert p.target_lane == 0 and bins[0] > 5
    # crossed into lane 0 (offset now from lane 0's centre, right of it): keep steering left
    bins = p.plan(0, 3, W, -1.0, 0.0, None)
    assert p.target_lane == 0 and bins[0] > 5
    # reached: released, and then simply keeps lane 0 (no preferred lane to return to)
    p.plan(0, 3, W, -0.2, 0.0, None)
    assert p.target_lane is None
    bins = p.plan(0, 3, W, 0.0, 0.0, None)
    np.testing.assert_array_equal(bins, np.full(9, 5))


def test_small_gap_in_target_lane_does_not_flip_flop_but_a_car_alongside_aborts():
    p = RulePlanner()
    p.plan(1, 3, W, 0.0, 0.0, traffic(car(12.0, 0.0)))
    assert p.target_lane == 0
    # a car in lane 0 ahead within free_gap_ahead but beyond abort_gap_ahead: keep going
    p.plan(1, 3, W, 0.5, 0.0, traffic(car(12.0, 0.0), car(11.0, W)))
    assert p.target_lane == 0
    # a car appears alongside in lane 0 before the ego has left lane 1: abort, back to centre
    bins = p.plan(1, 3, W, 0.8, 0.0, traffic(car(12.0, 0.0), car(0.5, W - 0.8)))
    assert p.target_lane != 0
    assert 'aborted' in p.last_reason
    assert bins[0] <= 5


def test_vehicle_in_own_lane_found_with_a_heading_error():
    # Ego turned 0.12 rad left of the lane: a car 15 m ahead along the lane is at
    # y = -15 sin(0.12) = -1.8 m in base_link, yet in the ego's lane.
    he = 0.12
    s = 15.0
    x, y = s * math.cos(he), -s * math.sin(he)
    p = RulePlanner()
    p.plan(1, 3, W, 0.0, he, traffic(car(x, y, -he)))
    assert p.target_lane in (0, 2)
    # ... and a car 15 m ahead in the left lane is not in the ego's lane
    x2, y2 = x + W * math.sin(he), y + W * math.cos(he)
    p = RulePlanner()
    p.plan(1, 3, W, 0.0, he, traffic(car(x2, y2, -he)))
    assert p.target_lane is None


def test_straddling_vehicle_blocks_both_lanes():
    p = RulePlanner()
    # the blocker ahead, and one straddling the lane 0 / lane 1 boundary close ahead
    p.plan(1, 3, W, 0.0, 0.0, traffic(car(12.0, 0.0), car(6.0, W / 2)))
    assert p.target_lane == 2


def test_traffic_speed_filters_faster_vehicles():
    p = RulePlanner()
    p.plan(1, 3, W, 0.0, 0.0, traffic(car(10.0, 0.0)), traffic_speed=[3.0])
    assert p.target_lane is None
    p.plan(1, 3, W, 0.0, 0.0, traffic(car(10.0, 0.0)), traffic_speed=[1.0])
    assert p.target_lane == 0


def test_nan_vehicle_and_ego_in_traffic_are_ignored():
    p = RulePlanner()
    tr = traffic(car(np.nan, 0.0), car(0.0, 0.0))
    np.testing.assert_array_equal(p.plan(1, 3, W, 0.0, 0.0, tr), np.full(9, 5))


def test_reset_and_bad_inputs():
    p = RulePlanner()
    p.plan(1, 3, W, 0.0, 0.0, traffic(car(12.0, 0.0)))
    p.reset()
    assert p.target_lane is None
    with pytest.raises(ValueError):
        p.plan(3, 3, W, 0.0, 0.0, None)
    with pytest.raises(ValueError):
        p.plan(0, 0, W, 0.0, 0.0, None)
    with pytest.raises(ValueError):
        p.plan(1, 3, W, math.nan, 0.0, None)
    with pytest.raises(ValueError):
        p.plan(1, 3, 0.0, 0.0, 0.0, None)
    with pytest.raises(ValueError):
        p.plan(1, 3, W, 0.0, 0.0, np.zeros((2, 4)))
    bins = p.plan(1, 3, W, 0.0, 2.0, None)  # turned across the road: a plan back, no error
    assert np.all(bins <= 5) and bins[0] == 0
    with pytest.raises(ValueError):
        RulePlanner(RulePlannerConfig(lateral_gain=0.0))
    with pytest.raises(ValueError):
        RulePlanner(RulePlannerConfig(abort_gap_ahead=20.0))


# ------------------------------------------------------------ closed loop
def _closed_loop(lane0, count, cars, duration=40.0, dt=0.05, plan_every=10):
    """Planner + PID follower on a straight road along map x (lane i's centre at y = -i W).

    ``cars``: (x0, lane, speed) moving along x. Returns ego (x, y) and the cars' x per tick.
    """
    from i2d_control.path_tracking import PathFollower, relative_pose

    planner, follower = RulePlanner(), PathFollower()
    v = follower.cfg.target_speed
    pose = [0.0, -lane0 * W, 0.0]
    plan = plan_pose = None
    ego, others = [], []
    for k in range(int(duration / dt)):
        t = k * dt
        cx = np.array([c[0] + c[2] * t for c in cars])
        cy = np.array([-c[1] * W for c in cars])
        if k % plan_every == 0:
            lane = int(np.clip(round(-pose[1] / W), 0, count - 1))
            rel = [relative_pose(pose, (x, y, 0.0)) for x, y in zip(cx, cy)]
            tr = np.array([[r[0], r[1], r[2], L, WID] for r in rel]).reshape(-1, 5)
            bins = planner.plan(lane, count, W, pose[1] + lane * W, pose[2], tr)
            plan, plan_pose = A.bins_to_waypoints(bins), tuple(pose)
        _, w = follower.follow_plan(plan, plan_pose, tuple(pose), v, dt)
        pose[0] += v * math.cos(pose[2]) * dt
        pose[1] += v * math.sin(pose[2]) * dt
        pose[2] += w * dt
        ego.append((pose[0], pose[1]))
        others.append(np.stack([cx, cy], 1))
    return np.array(ego), np.array(others)


def test_closed_loop_overtakes_a_slow_car_and_settles_in_the_new_lane():
    ego, others = _closed_loop(1, 3, [(20.0, 1, 1.0)], duration=40.0)
    car_xy = others[:, 0]
    dx, dy_ = ego[:, 0] - car_xy[:, 0], ego[:, 1] - car_xy[:, 1]
    overlap = (np.abs(dx) < L) & (np.abs(dy_) < WID + 0.2)
    assert not np.any(overlap)                        # never touches the slow car
    assert ego[-1, 0] > car_xy[-1, 0] + 10.0          # passed it
    assert abs(ego[-1, 1] - 0.0) < 0.15               # settled in lane 0 (left), not back
    half = WID / 2
    assert np.all(ego[:, 1] < W / 2 - half + 0.05)    # never off the road's left edge
    assert np.all(ego[:, 1] > -2.5 * W + half)


def test_closed_loop_boxed_in_keeps_lane():
    # a slow car ahead in lane 1 and slow cars alongside in lanes 0 and 2 at the same speed
    ego, _ = _closed_loop(1, 3, [(12.0, 1, 1.9), (0.5, 0, 1.9), (0.5, 2, 1.9)], duration=5.0)
    assert np.all(np.abs(ego[:, 1] + W) < 0.05)


def test_exploration_excursions_hold_one_nonzero_bin_and_are_reproducible():
    cfg = RulePlannerConfig(explore_prob=0.3, explore_min_steps=2, explore_max_steps=4, explore_seed=7)
    runs = []
    for _ in range(2):
        p = RulePlanner(cfg)
        runs.append([p.plan(1, 3, W, 0.0, 0.0, None) for _ in range(200)])
    for a, b in zip(*runs):  # same seed, same plans
        np.testing.assert_array_equal(a, b)
    plans = runs[0]
    excursion = [not np.array_equal(b, np.full(9, A.zero_bin)) for b in plans]
    assert 0.2 < np.mean(excursion) < 0.9  # centred on a free road the rules alone go straight
    # each excursion: one non-zero bin over all H steps, held for 2..4 consecutive plans
    i, lengths, bins_seen = 0, [], set()
    while i < len(plans):
        if not excursion[i]:
            i += 1
            continue
        b = plans[i][0]
        assert b != A.zero_bin and np.all(plans[i] == b)
        j = i
        while j < len(plans) and excursion[j] and plans[j][0] == b:
            j += 1
        if j < len(plans):  # the last one may be cut short by the end of the run
            lengths.append(j - i)
        bins_seen.add(int(b))
        i = j
    # back-to-back excursions with the same bin merge here, hence <= 2 * max
    assert min(lengths) >= 2 and max(lengths) <= 8 and len(bins_seen) >= 5
    # off by default; a reset ends the excursion in progress
    assert all(np.array_equal(RulePlanner().plan(1, 3, W, 0.0, 0.0, None), np.full(9, A.zero_bin))
               for _ in range(50))
    p = RulePlanner(RulePlannerConfig(explore_prob=1.0, explore_min_steps=9, explore_max_steps=9))
    p.plan(1, 3, W, 0.0, 0.0, None)
    assert p.excursion_left == 8 and p.last_reason.startswith('exploring')
    p.reset()
    assert p.excursion_left == 0


def test_exploration_stays_on_the_road():
    cfg = RulePlannerConfig(explore_prob=1.0, explore_min_steps=3, explore_max_steps=9, explore_margin=2.0)
    # one 3.5 m lane: 1.75 m to either edge is less than the margin, never an excursion
    p = RulePlanner(cfg)
    assert all(np.array_equal(p.plan(0, 1, W, 0.0, 0.0, None), np.full(9, A.zero_bin)) for _ in range(30))
    # leftmost of three lanes, 0.5 m left of its centre: 1.25 - 2 < 0 on the left, so only right
    # lines, each ending >= 2 m from the right edge (9.25 m away) after its plans of ~1 m each
    p = RulePlanner(cfg)
    for _ in range(100):
        bins = p.plan(0, 3, W, 0.5, 0.0, None)
        c = A.bin_centres[bins[0]]
        assert c < 0
        n = p.excursion_left + 1  # plans of this excursion from here on, this one included
        assert n * abs(c) <= 2.5 * W + 0.5 - 2.0 + 1e-9


@pytest.mark.parametrize('kw', [dict(explore_prob=1.5), dict(explore_prob=-0.1),
                                dict(explore_min_steps=0), dict(explore_min_steps=5, explore_max_steps=4),
                                dict(explore_seed=1.5)])
def test_bad_exploration_settings_are_refused(kw):
    with pytest.raises(ValueError, match='explore'):
        RulePlanner(RulePlannerConfig(**kw))
