"""Tests of the action discretisation (i2d_policy.actions): bins, dY, one-hot, waypoints, Path."""
import math

import numpy as np
import pytest

from i2d_policy.actions import (DEFAULT_ACTION_SPACE, ActionSpace, path_to_waypoints,
                                waypoints_to_path)
from i2d_common.geometry import quaternion_to_yaw

A = DEFAULT_ACTION_SPACE


def test_defaults_match_the_paper():
    assert (A.horizon, A.n_bins, A.dx, A.dy_low, A.dy_high) == (9, 11, 1.0, -0.5, 0.5)
    assert A.bin_width == pytest.approx(1.0 / 11)
    expected = -0.5 + (np.arange(11) + 0.5) / 11
    np.testing.assert_allclose(A.bin_centres, expected, atol=1e-15)
    assert A.bin_centres[5] == 0.0
    assert A.zero_bin == 5
    assert A.max_abs_dy == pytest.approx(5 / 11)
    assert np.all(np.diff(A.bin_centres) > 0)


def test_sign_convention_bin_10_is_left():
    wp = A.bins_to_waypoints(np.full(9, 10))
    assert A.bins_to_dy(np.array([10]))[0] == pytest.approx(0.4545, abs=1e-4)
    assert np.all(wp[:, 1] > 0)  # y is LEFT in base_link
    assert np.all(A.bins_to_waypoints(np.zeros(9, dtype=int))[:, 1] < 0)


def test_bins_dy_round_trip_and_nearest():
    bins = np.arange(11)
    np.testing.assert_array_equal(A.dy_to_bins(A.bins_to_dy(bins)), bins)
    # nearest bin of values off the centres, and clipping outside (low, high)
    dy = np.array([0.04, -0.04, 0.05, 0.499, -0.499, 0.7, -3.0, 0.5, -0.5])
    np.testing.assert_array_equal(A.dy_to_bins(dy), [5, 5, 6, 10, 0, 10, 0, 10, 0])
    # batched shapes are kept
    rng = np.random.default_rng(0)
    b = rng.integers(0, 11, size=(4, 3, 9))
    assert A.bins_to_dy(b).shape == (4, 3, 9)
    np.testing.assert_array_equal(A.dy_to_bins(A.bins_to_dy(b)), b)
    assert A.dy_to_bins(A.bins_to_dy(b) + rng.uniform(-0.04, 0.04, b.shape)).tolist() == b.tolist()


@pytest.mark.parametrize('bad', [[11], [-1], [0, 12], [1.5]])
def test_out_of_range_or_non_integer_bins_raise(bad):
    with pytest.raises(ValueError):
        A.bins_to_dy(np.array(bad))
    with pytest.raises(ValueError):
        A.bins_to_onehot(np.array(bad))


def test_nan_dy_raises():
    with pytest.raises(ValueError):
        A.dy_to_bins(np.array([0.0, np.nan]))


def test_onehot_round_trip_and_soft_inputs():
    rng = np.random.default_rng(1)
    b = rng.integers(0, 11, size=(5, 9))
    oh = A.bins_to_onehot(b)
    assert oh.shape == (5, 9, 11) and oh.dtype == np.float32
    assert np.all(oh.sum(-1) == 1.0)
    np.testing.assert_array_equal(A.onehot_to_bins(oh), b)
    noisy = oh + rng.normal(0, 0.2, oh.shape).astype(np.float32)  # a denoised sample
    np.testing.assert_array_equal(A.onehot_to_bins(noisy), b)
    with pytest.raises(ValueError):
        A.onehot_to_bins(np.zeros((9, 10)))
    with pytest.raises(ValueError):
        A.onehot_to_bins(np.full((9, 11), np.nan))


def test_torch_inputs_return_torch():
    torch = pytest.importorskip('torch')
    b = torch.randint(0, 11, (3, 9))
    oh = A.bins_to_onehot(b)
    assert isinstance(oh, torch.Tensor) and oh.dtype == torch.float32 and oh.shape == (3, 9, 11)
    back = A.onehot_to_bins(oh + 0.1 * torch.randn_like(oh))
    assert isinstance(back, torch.Tensor)
    assert torch.equal(back, b)
    dy = A.bins_to_dy(b)
    assert isinstance(dy, torch.Tensor)
    np.testing.assert_allclose(dy.numpy(), A.bins_to_dy(b.numpy()), atol=1e-6)
    assert torch.equal(A.dy_to_bins(dy), b)
    with pytest.raises(ValueError):
        A.bins_to_onehot(torch.tensor([11]))
    np.testing.assert_allclose(A.bins_to_waypoints(b), A.bins_to_waypoints(b.numpy()))


def test_waypoints_round_trip_and_shape():
    rng = np.random.default_rng(2)
    b = rng.integers(0, 11, size=(2, 9))
    wp = A.bins_to_waypoints(b)
    assert wp.shape == (2, 9, 2)
    np.testing.assert_allclose(wp[0, :, 0], np.arange(1, 10))
    np.testing.assert_allclose(wp[..., 1], np.cumsum(A.bins_to_dy(b), axis=-1))
    np.testing.assert_array_equal(A.waypoints_to_bins(wp), b)
    np.testing.assert_allclose(A.waypoints_to_dy(wp), A.bins_to_dy(b), atol=1e-12)


def test_waypoints_to_dy_rejects_bad_input():
    wp = A.bins_to_waypoints(np.full(9, 5))
    with pytest.raises(ValueError, match='x must be'):
        A.waypoints_to_dy(wp * np.array([1.1, 1.0]))
    with pytest.raises(ValueError, match='shape'):
        A.waypoints_to_dy(wp[:8])
    with pytest.raises(ValueError, match='shape'):
        A.waypoints_to_dy(wp[:, :1])
    bad = wp.copy()
    bad[3, 1] = np.inf
    with pytest.raises(ValueError):
        A.waypoints_to_dy(bad)
    with pytest.raises(ValueError):
        A.dy_to_waypoints(np.zeros(8))


def test_custom_space():
    s = ActionSpace(horizon=4, n_bins=5, dx=2.0, dy_low=-1.0, dy_high=1.0)
    np.testing.assert_allclose(s.bin_centres, [-0.8, -0.4, 0.0, 0.4, 0.8])
    np.testing.assert_allclose(s.bins_to_waypoints([4, 4, 2, 0])[:, 0], [2, 4, 6, 8])
    with pytest.raises(ValueError):
        ActionSpace(dy_low=0.5, dy_high=-0.5)
    with pytest.raises(ValueError):
        ActionSpace(horizon=0)


# -------------------------------------------------------------------- Path
def _header(frame='base_link'):
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header
    return Header(stamp=Time(sec=12, nanosec=345), frame_id=frame)


def test_path_round_trip_and_orientation():
    pytest.importorskip('nav_msgs.msg')
    b = np.array([10, 10, 5, 5, 0, 0, 5, 3, 7])
    wp = A.bins_to_waypoints(b)
    path = waypoints_to_path(wp, _header())
    assert path.header.frame_id == 'base_link'
    assert (path.header.stamp.sec, path.header.stamp.nanosec) == (12, 345)
    assert len(path.poses) == 9
    assert all(p.header.frame_id == 'base_link' and p.header.stamp.sec == 12 for p in path.poses)
    back = path_to_waypoints(path, expected_frame='base_link')
    np.testing.assert_allclose(back, wp)
    np.testing.assert_array_equal(A.waypoints_to_bins(back), b)
    # orientation = yaw of the segment towards each pose (from the car for the first one)
    prev = np.zeros(2)
    for p, w in zip(path.poses, wp):
        q = p.pose.orientation
        yaw = quaternion_to_yaw(q)
        assert yaw == pytest.approx(math.atan2(w[1] - prev[1], w[0] - prev[0]))
        prev = w
    q = path.poses[0].pose.orientation
    assert quaternion_to_yaw(q) > 0  # first step goes left


def test_path_to_waypoints_errors():
    pytest.importorskip('nav_msgs.msg')
    from nav_msgs.msg import Path
    with pytest.raises(ValueError, match='empty'):
        path_to_waypoints(Path(header=_header()))
    long = waypoints_to_path(np.stack([np.arange(1, 61), np.zeros(60)], 1).astype(float), _header())
    with pytest.raises(ValueError, match='60 poses'):
        path_to_waypoints(long, max_poses=50)
    assert path_to_waypoints(long, max_poses=60).shape == (60, 2)
    ok = waypoints_to_path(A.bins_to_waypoints(np.full(9, 5)), _header())
    ok.poses[4].pose.position.y = float('nan')
    with pytest.raises(ValueError, match='pose 4'):
        path_to_waypoints(ok)
    with pytest.raises(ValueError, match="'map'"):
        path_to_waypoints(waypoints_to_path(np.ones((2, 2)), _header('map')),
                          expected_frame='base_link')
    with pytest.raises(ValueError):
        waypoints_to_path(np.array([[1.0, np.nan]]), _header())
    with pytest.raises(ValueError):
        waypoints_to_path(np.zeros((3, 3)), _header())


def test_module_imports_without_ros():
    import subprocess
    import sys
    code = ('import sys; sys.modules["nav_msgs"] = None; sys.modules["geometry_msgs"] = None; '
            'sys.modules["rclpy"] = None; import i2d_policy.actions as a; '
            'print(a.DEFAULT_ACTION_SPACE.horizon)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '9'
