"""The paper's reward terms against hand-computed values."""
import math

import pytest

from i2d_sim_bridge.reward import RewardConfig, RewardTerms, reward_terms


def test_aligned_no_collision():
    t = reward_terms(speed=2.0, heading=0.3, lane_heading=0.3, collided=False, delta_y=0.0)
    assert t.progress == pytest.approx(2.0 * 0.05)
    assert t.collision == 0.0 and t.lateral == 0.0 and t.alive == 1.0
    assert t.total == pytest.approx(0.1 + 1.0)


def test_hand_computed_mixed_terms():
    # 7 km/h at 60 deg to the road, collided, dY = -0.3 m:
    # 1.9444 * cos(60 deg) * 0.05 - 10 - 0.3 + 1
    v = 7 / 3.6
    t = reward_terms(v, heading=math.radians(10), lane_heading=math.radians(-50), collided=True,
                     delta_y=-0.3)
    assert t.progress == pytest.approx(v * 0.5 * 0.05)
    assert t.collision == -10.0
    assert t.lateral == pytest.approx(-0.3)
    assert t.alive == 1.0
    assert t.total == pytest.approx(0.0486111 - 10.0 - 0.3 + 1.0, abs=1e-6)


def test_driving_backwards_along_the_road_is_negative_progress():
    t = reward_terms(1.0, heading=math.pi, lane_heading=0.0, collided=False, delta_y=0.5)
    assert t.progress == pytest.approx(-0.05)
    assert t.lateral == pytest.approx(-0.5)


def test_config_weights():
    cfg = RewardConfig(dt=0.1, collision_cost=-4.0, xi1=2.0, xi2=3.0, c=0.5)
    t = reward_terms(3.0, 0.0, 0.0, True, 0.2, cfg)
    assert t.progress == pytest.approx(0.3)
    assert t.collision == pytest.approx(-8.0)      # |collision_cost| as in the paper
    assert t.lateral == pytest.approx(-0.6)
    assert t.alive == 0.5
    assert isinstance(t, RewardTerms)
    assert t.total == pytest.approx(0.3 - 8.0 - 0.6 + 0.5)
