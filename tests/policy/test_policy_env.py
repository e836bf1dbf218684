"""SimPolicyEnv: the batched policy-step environment the DPA trainer talks to."""
import numpy as np
import pytest
import torch

from i2d_control.path_tracking import PathFollower
from i2d_policy.actions import DEFAULT_ACTION_SPACE as A
from i2d_policy.policy_env import SimEnvConfig, SimPolicyEnv, episode_schedule
from i2d_sim_bridge.driving_env import DrivingEnv
from i2d_sim_bridge.metrics import EpisodeResult

P = 2


def make_env(n=2, scenarios=('test_straight',), rank=0):
    return SimPolicyEnv(n, config=SimEnvConfig.with_camera(32, 32, scenarios=scenarios), context_length=P,
                        rank=rank)


def plans(n, bin_):
    return torch.full((n, A.horizon), bin_, dtype=torch.int64)


def test_shapes_and_padding():
    env = make_env(2)
    obs = env.reset(seed=3)
    assert obs.shape == (2, P + 1, 3, 32, 32) and obs.dtype == torch.uint8
    assert env.obs_shape == (P + 1, 3, 32, 32)
    assert all(torch.equal(obs[:, 0], obs[:, k]) for k in range(P + 1))  # the first frame, repeated
    obs1, reward, term, trunc, info = env.step(plans(2, A.zero_bin))
    assert obs1.shape == obs.shape and reward.shape == (2,) and reward.dtype == torch.float32
    assert term.dtype == torch.bool and trunc.dtype == torch.bool and not (term | trunc).any()
    assert torch.equal(obs1[:, :P], obs[:, 1:])     # the window slides by one policy step
    assert not torch.equal(obs1[:, -1], obs[:, -1])  # a new frame, 1 m further
    assert info['ticks'].tolist() == [10, 10] and info['episode'] == [None, None]
    with pytest.raises(ValueError, match='bins must be'):
        env.step(torch.zeros(2, 5, dtype=torch.int64))
    with pytest.raises(ValueError, match='out of range'):
        env.step(plans(2, 11))


def test_policy_step_reward_is_the_sum_of_tick_rewards():
    """One policy step = the follower on the plan for 10 ticks, reward = sum, dY = plan's first."""
    env = make_env(1)
    env.reset(seed=5)
    bins = np.array([7, 8, 6, 5, 5, 5, 5, 5, 5])
    obs, reward, _, _, _ = env.step(bins[None])

    k, ep_seed = episode_schedule(5, 0, 0, 0, 1)
    sim = DrivingEnv(env.config.sim, 'test_straight')
    sim.reset('test_straight', seed=ep_seed)
    follower = PathFollower(env.config.follower)
    dy = A.bins_to_dy(bins)
    e = sim.ego
    at_plan = (e.x, e.y, e.yaw)
    ticks = []
    for _ in range(10):
        e = sim.ego
        v, w = follower.follow_plan(A.dy_to_waypoints(dy), at_plan, (e.x, e.y, e.yaw), e.speed, 0.05)
        _, status = sim.step(v, w, float(dy[0]), render=False)
        ticks.append(status.reward)
    assert status.reward_lateral == pytest.approx(-abs(dy[0]))
    assert float(reward[0]) == pytest.approx(sum(ticks), rel=1e-6)
    assert np.array_equal(obs[0, -1].permute(1, 2, 0).numpy(), sim.render())


def test_auto_reset_on_termination_and_truncation():
    env = make_env(2)
    obs = env.reset(seed=1)
    # sub-env 0 steers hard left until it leaves the road; sub-env 1 drives straight to the route's end
    ended = {0: None, 1: None}
    for _ in range(40):
        bins = torch.stack([plans(1, 10)[0], plans(1, A.zero_bin)[0]])
        prev = obs
        obs, reward, term, trunc, info = env.step(bins)
        for i in (0, 1):
            if (term[i] or trunc[i]) and ended[i] is None:
                ended[i] = (bool(term[i]), bool(trunc[i]), info['episode'][i], float(reward[i]))
                assert torch.equal(info['final_obs'][i, :P], prev[i, 1:])   # the episode's last window
                assert all(torch.equal(obs[i, 0], obs[i, k]) for k in range(P + 1))  # a new, padded one
                assert not torch.equal(obs[i, -1], info['final_obs'][i, -1])
            elif not (term[i] or trunc[i]):
                assert not info['final_obs'][i].any()
        if all(v is not None for v in ended.values()):
            break
    term0, trunc0, ep0, r0 = ended[0]
    assert term0 and not trunc0 and isinstance(ep0, EpisodeResult) and ep0.end_reason == 'off_road'
    assert r0 < 0 and ep0.infractions == 1  # the collision cost of leaving the road
    term1, trunc1, ep1, _ = ended[1]
    assert trunc1 and not term1 and ep1.end_reason == 'route_complete' and ep1.success
    assert ep1.seed == episode_schedule(1, 0, 1, 0, 1)[1]


def test_determinism_and_state_replay():
    rng = np.random.default_rng(0)
    seq = [torch.from_numpy(rng.integers(3, 8, (2, A.horizon))) for _ in range(12)]

    def run(env, bins_seq):
        out = []
        for b in bins_seq:
            obs, r, te, tr, _ = env.step(b)
            out.append((obs, r, te, tr))
        return out

    a, b = make_env(2, ('test_traffic', 'test_straight')), make_env(2, ('test_traffic', 'test_straight'))
    assert torch.equal(a.reset(seed=9), b.reset(seed=9))
    out_a = run(a, seq)
    for (o1, r1, t1, u1), (o2, r2, t2, u2) in zip(out_a, run(b, seq)):
        assert torch.equal(o1, o2) and torch.equal(r1, r2) and torch.equal(t1, t2) and torch.equal(u1, u2)
    assert not torch.equal(make_env(2).reset(seed=10), make_env(2).reset(seed=9))
    assert not torch.equal(make_env(2, rank=1).reset(seed=9), make_env(2).reset(seed=9))

    # a snapshot restored in a fresh env continues exactly
    state = a.get_state()
    later = run(a, seq[:6])
    c = make_env(2, ('test_traffic', 'test_straight'))
    assert torch.equal(c.set_state(state), out_a[-1][0])
    for (o1, r1, _, _), (o2, r2, _, _) in zip(later, run(c, seq[:6])):
        assert torch.equal(o1, o2) and torch.equal(r1, r2)
    with pytest.raises(ValueError, match='n_envs'):
        make_env(3).set_state(state)


def test_driving_state_labels_read_the_ground_truth():
    from i2d_policy.policy_env import DRIVING_STATE_LABELS, ROOM_SCALE, driving_state_labels

    env = SimPolicyEnv(1, config=SimEnvConfig.with_camera(32, 32, scenarios=('test_traffic',)), context_length=1)
    env.reset(0)
    sub = env._subs[0]
    st, traffic = sub.last_status, sub.env.traffic_in_base_link()
    lab = env.driving_state()[0].numpy()
    assert lab.shape == (len(DRIVING_STATE_LABELS),)
    np.testing.assert_allclose(lab, driving_state_labels(st, traffic))
    assert lab[0] == pytest.approx(st.lane_offset / st.lane_width, abs=1e-6)
    # test_traffic: one slow car ahead in the ego's lane (its rear bumper 14 m ahead at most)
    lead = traffic[np.argmin(np.abs(traffic[:, 1]))]
    room = lead[0] - 0.5 * lead[3] - 0.5 * 4.8   # bumper to bumper, the rule planner's 4.8 m ego length
    assert lab[3] * ROOM_SCALE == pytest.approx(room, abs=0.3)
    exists_left, exists_right = st.lane_index > 0, st.lane_index < st.lane_count - 1
    assert (lab[5], lab[6]) == (float(exists_left), float(exists_right))
    for j, exists in ((2, exists_left), (4, exists_right)):
        assert lab[j] == (1.0 if exists else 0.0)   # nothing ahead in the adjacent lanes
    # across the road: the centre of lane i of n is at (i + 0.5) / n
    assert lab[7] == pytest.approx((st.lane_index + 0.5 - st.lane_offset / st.lane_width) / st.lane_count, abs=1e-6)


def test_training_and_evaluation_starts_are_disjoint_seed_spaces():
    from i2d_policy.policy_env import check_training_episodes
    train = {episode_schedule(s, r, i, j, 3, 'train')[1] for s in range(3) for r in (0, 1) for i in range(4) for j in range(8)}
    evals = {episode_schedule(s, r, i, j, 3, 'eval')[1] for s in range(3) for r in (0, 1) for i in range(4) for j in range(8)}
    assert all(x % 2 == 0 for x in train) and all(x % 2 == 1 for x in evals) and not train & evals
    assert episode_schedule(5, 0, 0, 0, 1) == episode_schedule(5, 0, 0, 0, 1, 'train')
    with pytest.raises(ValueError, match='split'):
        episode_schedule(5, 0, 0, 0, 1, 'test')
    env = SimPolicyEnv(1, config=SimEnvConfig.with_camera(32, 32, scenarios=('test_traffic',)), context_length=0,
                       split='eval')
    env.reset(3)
    assert env._subs[0].episode_seed % 2 == 1
    state = env.get_state()
    env.close()
    train_env = SimPolicyEnv(1, config=SimEnvConfig.with_camera(32, 32, scenarios=('test_traffic',)), context_length=0)
    with pytest.raises(ValueError, match='split'):
        train_env.set_state(state)   # an evaluation position cannot be resumed as training
    train_env.close()

    class Ep:
        def __init__(self, seed):
            self.seed = seed
    check_training_episodes([Ep(2), Ep(10)])
    with pytest.raises(ValueError, match='evaluation starts'):
        check_training_episodes([Ep(2), Ep(7)])
