"""The privileged oracle planner: simulator copies, the traffic forecast, the lane model, and
that it wins the episodes it must win without disturbing the real environment."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from i2d_policy.actions import DEFAULT_ACTION_SPACE
from i2d_policy.evaluate_policy import keep_plan, run_episodes
from i2d_policy.oracle_planner import (OracleConfig, TrafficForecast, clone_env, lane_change_profile,
                                       lane_survival, oracle_plans, simulate_plan)
from i2d_policy.policy_env import SimEnvConfig, SimPolicyEnv

EPISODES = 3
SEED = 7


def _env_cfg(scenario: str) -> SimEnvConfig:
    return SimEnvConfig.with_camera(16, 16, scenarios=(scenario,))


def _vehicles(env) -> list[tuple]:
    return [(tuple(v.position), float(v.heading), float(v.speed), bool(v.crashed))
            for v in env.highway_env.road.vehicles]


def _play(n: int = EPISODES):
    """The oracle on n evaluation starts of test_traffic (sub-env i plays the same start whatever
    n is); per step the sub-envs' ego poses (before planning) and the bins chosen."""
    plan, reset = oracle_plans(n, episodes_per_env=1)
    log: list[tuple[list, np.ndarray]] = []

    def recording(obs, env):
        poses = [_vehicles(s.env)[0] for s in env._subs]
        bins = plan(obs, env)
        log.append((poses, bins.copy()))
        return bins
    res = run_episodes(recording, _env_cfg('test_traffic'), n, SEED, n, on_reset=reset)
    return res, log


@pytest.fixture(scope='module')
def played():
    return _play()


def test_clone_steps_exactly_like_the_real_env_and_leaves_it_alone():
    env = SimPolicyEnv(1, config=_env_cfg('day_straight'), context_length=0, split='eval')
    env.reset(1)
    keep = np.full((1, DEFAULT_ACTION_SPACE.horizon), DEFAULT_ACTION_SPACE.zero_bin)
    for _ in range(3):
        env.step(keep)
    sub = env._subs[0]
    before = _vehicles(sub.env)
    copy_env, follower = clone_env(sub.env), copy.deepcopy(sub.follower)
    plans = [np.array([7, 7, 7, 6, 6, 5, 5, 5, 5]), np.array([8] * 9)]
    predicted = [simulate_plan(copy_env, follower, p, env.action_space, env.ticks_per_step, env.dt)[0]
                 for p in plans]
    assert _vehicles(sub.env) == before, 'simulating on the copy moved the real env'
    steps = [env.step(p[None]) for p in plans]
    assert not any(bool(st[2][0] or st[3][0]) for st in steps)   # the episode goes on
    rewards = [float(st[1][0]) for st in steps]
    np.testing.assert_allclose(rewards, predicted, rtol=1e-6)   # (float32 out of the env)
    assert _vehicles(copy_env) == _vehicles(sub.env)             # bit-identical states
    env.close()


def test_forecast_is_the_real_traffic_ahead_of_the_ego():
    env = SimPolicyEnv(1, config=_env_cfg('test_traffic'), context_length=0, split='eval')
    env.reset(SEED)
    sub = env._subs[0]
    fc = TrafficForecast(sub.env, 5)
    S, _ = fc.arrays(0, 40)
    geom = sub.env.road_geometry
    keep = np.full((1, 9), DEFAULT_ACTION_SPACE.zero_bin)
    for k in range(1, 9):   # the car stays ahead of the ego (it hits it at ~11 steps)
        env.step(keep)
        car = sub.env.highway_env.road.vehicles[1]
        s_real = float(geom.locate(car.position[0], -car.position[1])[0])
        assert S[2 * k, 0] == s_real
    env.close()


def test_lane_survival_model():
    prof = lane_change_profile(4.0)
    assert 0.5 < prof.enter < prof.clear < 6.0
    cfg = OracleConfig()
    K, step, v = 200, 0.25, 2.0
    s_car = 30.0
    # one parked car ahead in lane 1 of 3: staying dies when the ego reaches it, changing survives
    S = np.full((K + 1, 1), s_car)
    L = np.ones((K + 1, 1), np.int64)
    best, opts = lane_survival(S, L, 3, 0.0, 0, v, step, 1e9, cfg, 4.0, 6.0, 0.0, prof)
    assert best == pytest.approx(K * step)
    assert opts[1] == pytest.approx(K * step)       # stay, then change later
    assert opts[0] == opts[2] == pytest.approx(K * step)
    # a wall: parked cars in all three lanes at the same place -> nothing passes it
    S3 = np.full((K + 1, 3), s_car)
    L3 = np.tile(np.arange(3), (K + 1, 1))
    best, opts = lane_survival(S3, L3, 3, 0.0, 0, v, step, 1e9, cfg, 4.0, 6.0, 0.0, prof)
    wall = (s_car - cfg.clearance) / v
    assert best == pytest.approx(wall, abs=step)
    # ... unless the route ends before it
    best, _ = lane_survival(S3, L3, 3, 0.0, 0, v, step, s_car - 10.0, cfg, 4.0, 6.0, 0.0, prof)
    assert best == pytest.approx(K * step)


def test_oracle_wins_every_start_where_keeping_the_lane_does_not(played):
    res, _ = played
    assert len(res) == EPISODES
    assert all(r.success and r.end_reason == 'route_complete' for r in res), [r.end_reason for r in res]
    keep = run_episodes(keep_plan(), _env_cfg('test_traffic'), EPISODES, SEED, EPISODES)
    assert [r.seed for r in keep] == [r.seed for r in res]      # the same starts
    assert not any(r.success for r in keep)


def test_oracle_is_deterministic(played):
    """The same starts give the same episodes (two of the three again, in a fresh planner)."""
    res, log = played
    res2, log2 = _play(2)
    assert [r.as_dict() for r in res[:2]] == [r.as_dict() for r in res2]
    steps = min(len(log), len(log2))
    assert steps >= min(r.steps for r in res2) // 10
    assert all(p[:2] == q and np.array_equal(b[:2], c) for (p, b), (q, c) in zip(log[:steps], log2[:steps]))


def test_episode_is_the_replay_of_its_plans(played):
    """The search never disturbs the real env: replaying the chosen plans on a fresh env gives
    the same trajectory, step for step."""
    res, log = played
    env = SimPolicyEnv(EPISODES, config=_env_cfg('test_traffic'), context_length=0, split='eval')
    env.reset(SEED)
    ended = [None] * EPISODES
    for poses, bins in log:
        assert [_vehicles(s.env)[0] for s in env._subs] == poses
        _, _, term, trunc, info = env.step(bins)
        for i, ep in enumerate(info['episode']):
            if ep is not None and ended[i] is None:
                ended[i] = ep
    assert [e.as_dict() for e in ended] == [r.as_dict() for r in res]
    env.close()


def test_config_is_checked():
    with pytest.raises(ValueError):
        OracleConfig(lookahead=0)
    with pytest.raises(ValueError):
        OracleConfig(delays=(7,))
    with pytest.raises(TypeError):
        oracle_plans(1, OracleConfig(), lookahead=3)


def test_cli_table_and_analysis(capsys, tmp_path):
    from i2d_policy.oracle_planner import main

    assert main(['--scenarios', 'test_traffic', '--episodes', '1', '--planners', 'oracle', 'keep',
                 '--out', str(tmp_path / 'r.json')]) == 0
    out = capsys.readouterr().out
    assert '| test_traffic | oracle | 1 | 100.0 | 100.0 |' in out
    assert '| test_traffic | keep | 1 | 0.0 |' in out
    assert (tmp_path / 'r.json').exists()
    assert main(['--analyse', '--scenarios', 'test_traffic', '--episodes', '1']) == 0
    assert '| test_traffic | 1 | 1 | 0 | 0 |' in capsys.readouterr().out
