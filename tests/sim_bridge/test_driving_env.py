"""The driving environment: kinematics, frames, episode ends, reward, determinism, traffic."""
import dataclasses
import math

import numpy as np
import pytest
from highway_env.road.road import Road

from i2d_sim_bridge.camera import CameraConfig
from i2d_sim_bridge.driving_env import DrivingEnv, EnvConfig, steering_for_yaw_rate
from i2d_sim_bridge.road import RoadGeometry, build_network, node_name, wrap_angle
from i2d_sim_bridge.sample_frames import ScriptedDriver
from i2d_sim_bridge.scenarios import KMH, PAPER_SCENARIOS, SCENARIOS, get_scenario

V = 7 / 3.6


@pytest.fixture(scope='module')
def env():
    e = DrivingEnv(scenario='test_straight')
    yield e
    e.close()


def run(env, n, speed=V, yaw_rate=0.0, delta_y=0.0):
    out = []
    for _ in range(n):
        out.append(env.step(speed, yaw_rate, delta_y))
        if out[-1][1].terminated or out[-1][1].truncated:
            break
    return out


def test_reset_frame_and_status(env):
    frame, st = env.reset('test_straight', seed=3)
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    assert st.step == 0 and st.plan_due and not (st.terminated or st.truncated)
    assert st.reward == st.reward_progress == st.reward_collision == 0.0
    assert st.reward_lateral == st.reward_alive == st.episode_return == 0.0
    assert st.end_reason == '' and st.infractions == 0 and st.route_completion == 0.0
    assert st.lane_count == 2 and st.lane_width == 4.0 and st.scenario == 'test_straight'
    assert st.speed == V and env.ego.speed == V
    assert env.time == 0.0 and env.ego.yaw == 0.0 and env.ego.yaw_rate == 0.0
    assert env.traffic_in_base_link().shape == (0, 5)
    assert abs(st.lane_offset) < 1e-12 and abs(st.heading_error) < 1e-12


def test_tick_is_50ms_and_speed_stays_exactly_constant(env):
    env.reset('test_straight', seed=1)
    x0 = env.ego.x
    for k in range(1, 101):
        _, st = env.step(V, 0.0)
        assert st.speed == V and env.ego.speed == V        # bit-exact
        assert st.step == k
    assert env.time == pytest.approx(5.0)
    assert env.ego.x - x0 == pytest.approx(100 * V * 0.05, rel=1e-12)
    assert st.distance_driven == pytest.approx(100 * V * 0.05, rel=1e-12)
    assert st.reward_progress == pytest.approx(V * 0.05) and st.reward_alive == 1.0
    assert st.reward == pytest.approx(V * 0.05 + 1.0)


def test_speed_command_is_tracked(env):
    env.reset('test_straight', seed=1)
    run(env, 40, speed=1.0)
    assert env.ego.speed == pytest.approx(1.0, abs=1e-4)      # k_v dt = 0.25: 0.75^40
    _, st = env.step(-5.0, 0.0)                               # no reverse: clipped to 0
    assert st.speed < 1.0 and st.speed >= 0.0


def test_yaw_rate_sign_and_value(env):
    env.reset('test_straight', seed=1)
    y0 = env.ego.y
    run(env, 20, yaw_rate=0.2)
    e = env.ego
    assert e.yaw == pytest.approx(0.2 * 20 * 0.05, rel=1e-9)   # exact bicycle inversion
    assert e.yaw_rate == pytest.approx(0.2, rel=1e-9)
    assert e.y > y0 and e.steering > 0                          # left = ROS +y
    _, st = env.step(V, 0.2)
    assert st.heading_error > 0 and st.lane_offset != 0.0
    env.reset('test_straight', seed=1)
    run(env, 20, yaw_rate=-0.2)
    assert env.ego.yaw < 0 and env.ego.y < y0 and env.ego.steering < 0


def test_steering_inversion_and_limits():
    L, vmax = 5.0, math.pi / 4
    for w in (-0.3, -0.05, 0.0, 0.1, 0.3):
        d = steering_for_yaw_rate(w, V, L, vmax)
        beta = math.atan(0.5 * math.tan(d))
        assert V * math.sin(beta) / (L / 2) == pytest.approx(w, abs=1e-12)
    assert steering_for_yaw_rate(10.0, V, L, vmax) == pytest.approx(vmax)
    assert steering_for_yaw_rate(-10.0, V, L, vmax) == pytest.approx(-vmax)
    assert steering_for_yaw_rate(0.3, 0.0, L, vmax) == 0.0


def test_plan_due_every_ten_ticks(env):
    env.reset('test_straight', seed=2)
    due = [st.step for _, st in run(env, 35) if st.plan_due]
    assert due == [10, 20, 30]


def test_route_end_truncates_and_step_after_end_raises(env):
    _, st0 = env.reset('test_straight', seed=4)
    out = run(env, 400, delta_y=0.1)
    st = out[-1][1]
    assert st.truncated and not st.terminated and st.end_reason == 'route_complete'
    assert st.route_completion == 1.0 and st.infractions == 0
    assert st.step == pytest.approx(20.0 / (V * 0.05), abs=1.0)
    assert not st.plan_due
    total = sum(s.reward for _, s in out)
    assert st.episode_return == pytest.approx(total)
    assert all(s.reward_lateral == pytest.approx(-0.1) for _, s in out)
    with pytest.raises(RuntimeError, match='reset'):
        env.step(V, 0.0)
    _, st = env.reset(seed=4)                                    # and a reset recovers
    assert st.step == 0 and not env.ended


def test_time_limit_truncates(env):
    short = dataclasses.replace(get_scenario('test_straight'), time_limit=1.0)
    env.reset(short, seed=0)
    out = run(env, 100, speed=0.5)
    st = out[-1][1]
    assert st.step == 20 and st.truncated and st.end_reason == 'time_limit'
    env.reset('test_straight', seed=0)


def test_collision_terminates_with_the_cost(env):
    env.reset('test_traffic', seed=0)
    lead = env.traffic_in_base_link()
    assert lead.shape == (1, 5)
    assert lead[0, 0] == pytest.approx(14.0, abs=1e-6) and abs(lead[0, 1]) < 1e-6
    assert lead[0, 3] == 5.0 and lead[0, 4] == 2.0 and abs(lead[0, 2]) < 1e-9
    out = run(env, 400)
    st = out[-1][1]
    assert st.terminated and not st.truncated and st.collision and st.end_reason == 'collision'
    assert st.reward_collision == -10.0 and st.infractions >= 1
    assert st.reward == pytest.approx(st.reward_progress - 10.0 + st.reward_lateral + 1.0)
    assert all(s.reward_collision == 0.0 for _, s in out[:-1])
    assert 50 < st.step < 200                                   # 9 m gap closed at ~1.67 m/s
    with pytest.raises(RuntimeError):
        env.step(V, 0.0)


def test_lane_change_passes_the_slow_car(env):
    frame, st = env.reset('test_traffic', seed=0)
    driver = ScriptedDriver()
    lanes = {st.lane_index}
    while not (st.terminated or st.truncated):
        frame, st = env.step(*driver.command(env, st))
        lanes.add(st.lane_index)
    assert st.end_reason == 'route_complete' and st.infractions == 0
    assert len(lanes) >= 2                                       # changing lanes is no infraction


def test_off_road_by_body_corners(env):
    _, st = env.reset('test_straight', seed=0)
    geom = env.road_geometry
    out = run(env, 400, yaw_rate=0.3)
    st = out[-1][1]
    assert st.terminated and st.off_road and not st.collision and st.end_reason == 'off_road'
    assert st.reward_collision == -10.0 and st.infractions == 1
    # The body's corner left the road while its centre is still on it.
    _, lat = geom.locate(env.ego.x, env.ego.y)
    assert abs(float(lat)) < geom.half_width
    assert not any(s.off_road for _, s in out[:-1])


def test_lane_index_zero_is_leftmost(env):
    seen = {}
    for seed in range(8):
        _, st = env.reset('test_straight', seed=seed)
        seen[st.lane_index] = env.ego.y
    assert set(seen) == {0, 1}
    assert seen[0] == pytest.approx(2.0) and seen[1] == pytest.approx(-2.0)


def test_determinism_same_seed_same_everything():
    a, b = DrivingEnv(scenario='day_straight'), DrivingEnv(scenario='test_curve')
    fa, sa = a.reset(seed=11)
    fb, sb = b.reset('day_straight', seed=11)
    assert np.array_equal(fa, fb) and sa == sb
    for k in range(80):
        cmd = (V + 0.2 * math.sin(k / 7), 0.15 * math.sin(k / 5), 0.05 * (k % 3))
        fa, sa = a.step(*cmd)
        fb, sb = b.step(*cmd)
        assert np.array_equal(fa, fb) and sa == sb and a.ego == b.ego
        assert np.array_equal(a.traffic_in_base_link(), b.traffic_in_base_link())
    _, sc = b.reset(seed=12)
    assert b.ego != a.ego or not np.array_equal(a.traffic_in_map(), b.traffic_in_map())


def test_traffic_placement_in_paper_scenarios():
    env = DrivingEnv(scenario='day_straight')
    for name in PAPER_SCENARIOS:
        sc = get_scenario(name)
        env.reset(name, seed=5)
        tr = env.traffic_in_base_link()
        assert len(tr) == sc.vehicles <= 20, name
        assert (tr[:, 0] > 5.0).all(), name                      # ahead of the ego, clear of it
        hw = env.highway_env
        speeds = [v.speed for v in hw.road.vehicles if v is not hw.vehicle]
        assert all(1 * KMH - 1e-9 <= s <= 5 * KMH + 1e-9 for s in speeds), name
        geom = env.road_geometry
        m = env.traffic_in_map()
        s, lat = geom.locate(m[:, 0], m[:, 1])
        lanes = geom.lane_of(lat)
        for i in range(len(m)):
            for j in range(i + 1, len(m)):
                if lanes[i] == lanes[j]:
                    assert abs(s[i] - s[j]) >= 10.9, name        # no overlaps in a lane
        assert env.step(V, 0.0)[1].infractions == 0


def test_geometry_agrees_with_highway_lanes():
    for name in ('desert_winding', 'test_curve', 'dusk_sweep'):
        geom = RoadGeometry.from_scenario(get_scenario(name))
        net = build_network(geom)
        for k in range(len(geom.pieces)):
            for i in range(geom.lanes):
                lane = net.get_lane((node_name(k), node_name(k + 1), i))
                for f in (0.0, 0.5, 1.0):
                    hx, hy = lane.position(f * lane.length, 0.3)
                    s, lat = geom.locate(hx, -hy)
                    assert float(lat) == pytest.approx(float(geom.lane_center(i)) - 0.3, abs=1e-9)
                    x, y, yaw = geom.pose(s, lat)
                    assert (float(x), float(y)) == pytest.approx((hx, -hy), abs=1e-9)
                    assert float(wrap_angle(yaw + lane.heading_at(f * lane.length))) == \
                        pytest.approx(0.0, abs=1e-9)


def test_curve_lane_keeping_and_signs(env):
    _, st = env.reset('test_curve', seed=1)
    driver = ScriptedDriver()
    worst = 0.0
    while not (st.terminated or st.truncated):
        _, st = env.step(*driver.command(env, st))
        worst = max(worst, abs(st.lane_offset))
    assert st.end_reason == 'route_complete' and st.infractions == 0 and worst < 0.5
    assert env.ego.yaw > math.radians(45)                          # the bend turns left
    assert st.distance_driven == pytest.approx(st.step * V * 0.05, rel=1e-9)


def test_chain_road_matches_highway_road():
    """ChainRoad's vectorised bookkeeping gives highway-env's own lanes and collisions."""
    a = DrivingEnv(scenario='test_traffic')
    b = DrivingEnv(scenario='test_traffic')
    a.reset(seed=0)
    b.reset(seed=0)
    ra, rb = a.highway_env.road, b.highway_env.road
    for _ in range(300):
        for road in (ra, rb):
            road.vehicles[0].act({'acceleration': 0.0, 'steering': 0.0})
        ra.act()
        ra.step(0.05)
        rb.act()
        Road.step(rb, 0.05)                      # highway-env's own step and lane update
        for va, vb in zip(ra.vehicles, rb.vehicles):
            assert va.lane_index == vb.lane_index
            assert np.array_equal(va.position, vb.position) and va.crashed == vb.crashed
        if ra.vehicles[0].crashed:
            break
    assert ra.vehicles[0].crashed


def test_other_camera_sizes_and_topdown():
    cfg = EnvConfig(camera=CameraConfig(width=128, height=96, fov_deg=100.0),
                    topdown_size=(320, 120))
    e = DrivingEnv(cfg, scenario='test_traffic')
    frame, _ = e.reset(seed=0)
    assert frame.shape == (96, 128, 3)
    assert e.camera.K[0, 2] == 63.5
    top = e.render_topdown()
    assert top.shape == (120, 320, 3) and top.dtype == np.uint8 and top.std() > 0
    frame, _ = e.step(V, 0.0, render=False)
    assert frame is None
    e.close()


def test_config_validation():
    with pytest.raises(ValueError):
        DrivingEnv(EnvConfig(dt=0.03))
    with pytest.raises(KeyError):
        DrivingEnv(scenario='nope')
    assert set(SCENARIOS) >= set(PAPER_SCENARIOS)
