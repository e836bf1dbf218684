"""Benchmark: lockstep throughput of the ROS graph against the bare ROS-free environment.

Both sides do the same work per tick at the default camera size: step the simulator, render the
camera, run the PID follower, and plan with the rule-based planner on every policy step. The bare
side calls the cores in one loop; the ROS side runs sim_bridge, rule_planner and pid_follower as
separate processes in lockstep. One run measures both, so the ratio is taken under the same load.
The bridge sends only topics somebody reads: in this graph not the camera (the rule planner does
not look at it); ``--camera`` adds, per round, the same graph with a camera subscriber, so every
frame and its camera_info are converted and sent as in the DPA graph.

    python -m i2d_bringup.bench_bridge [--scenario day_straight] [--seconds 20] [--write FILE]

Goal (issue 2): the ROS graph costs at most half of the bare throughput (ratio >= 0.5) and runs at
least 3x faster than real time (>= 60 ticks/s at dt = 0.05 s).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import statistics
import time
from pathlib import Path

from i2d_common.dds import apply_to_process, free_domain_id, ros_environment
from i2d_common.graceful_stop import entry_point


def bare_throughput(scenario: str, seconds: float, seed: int = 0, planner: str = 'rule') -> tuple[float, int]:
    """Ticks/s of env.step + render + follower (+ the rule planner on policy steps) in one loop."""
    from i2d_control.path_tracking import FollowerConfig, PathFollower, transform_path
    from i2d_policy.actions import DEFAULT_ACTION_SPACE
    from i2d_policy.rule_planner import RulePlanner
    from i2d_sim_bridge.driving_env import DrivingEnv

    env = DrivingEnv(scenario=scenario)
    follower = PathFollower(FollowerConfig())
    planner = RulePlanner()
    _, status = env.reset(seed=seed)
    plan = None
    ticks = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ego = env.ego
        pose = (ego.x, ego.y, ego.yaw)
        if planner == 'none':  # the follower alone: no plan, it holds the lane
            v, w = follower.hold_lane(status.lane_offset, status.heading_error, ego.speed, env.config.dt)
            _, status = env.step(v, w, delta_y=0.0)
            ticks += 1
            if status.terminated or status.truncated:
                seed += 1
                _, status = env.reset(seed=seed)
                follower.reset()
            continue
        if status.plan_due:
            bins = planner.plan(status.lane_index, status.lane_count, status.lane_width,
                                status.lane_offset, status.heading_error, env.traffic_in_base_link())
            plan = (DEFAULT_ACTION_SPACE.bins_to_waypoints(bins), pose)
        path_now = transform_path(plan[0], plan[1], pose)
        v, w = follower.follow_path(path_now, ego.speed, env.config.dt)
        _, status = env.step(v, w, delta_y=float(plan[0][0, 1]))
        ticks += 1
        if status.terminated or status.truncated:
            seed += 1
            _, status = env.reset(seed=seed)
            follower.reset()
            planner.reset()
    return ticks / (time.perf_counter() - t0), ticks


def ros_throughput(scenario: str, seconds: float, seed: int = 0, camera: bool = False,
                   planner: str = 'rule') -> tuple[float, int, int]:
    """Ticks/s of the lockstep ROS graph (separate processes), measured on sim/status.

    ``camera``: the benchmark also subscribes to ``camera/image_raw`` and ``camera/camera_info``,
    so the bridge converts and sends every frame (the bridge skips topics nobody reads; the DPA
    graph reads the camera, the rule-planner graph does not). ``planner='none'``: sim_bridge and
    pid_follower only (the bridge waits for cmd alone, the follower holds the lane)."""
    import tempfile

    import rclpy
    from i2d_interfaces.msg import StepStatus

    from .drive_client import DriveClient
    from .processes import NodeSpec, Stack

    domain = free_domain_id()
    apply_to_process(domain)
    if planner == 'none':
        specs = [NodeSpec('i2d_sim_bridge', 'sim_bridge', parameters={'scenario': scenario, 'auto_reset': True,
                                                                        'wait_for_plan': False}),
                 NodeSpec('i2d_control', 'pid_follower', parameters={'lockstep': False})]
    else:
        specs = [NodeSpec('i2d_sim_bridge', 'sim_bridge', parameters={'scenario': scenario, 'auto_reset': True}),
                 NodeSpec('i2d_policy', 'rule_planner'),
                 NodeSpec('i2d_control', 'pid_follower')]
    stack = Stack(specs, ros_environment(domain), Path(tempfile.mkdtemp(prefix='i2d-bench-')))
    stack.start()
    rclpy.init()
    client = DriveClient(stack)
    statuses = []
    client.create_subscription(StepStatus, 'sim/status',
                               lambda m: statuses.append((m.episode, m.lockstep_timeouts)), 100)
    pairs = [('cmd', 'sim_bridge'), ('odom', 'pid_follower'), ('sim/status', 'pid_follower')]
    if planner != 'none':
        pairs += [('plan', 'sim_bridge'), ('plan', 'pid_follower'), ('sim/status', 'rule_planner'),
                  ('sim/traffic', 'rule_planner')]
    frames = []
    if camera:
        from sensor_msgs.msg import CameraInfo, Image

        client.create_subscription(Image, 'camera/image_raw', lambda m: frames.append(m.header.stamp), 100)
        client.create_subscription(CameraInfo, 'camera/camera_info', lambda m: None, 100)
        pairs += [('camera/image_raw', 'drive'), ('camera/camera_info', 'drive')]
    try:
        client.wait_connected(pairs, 30.0)
        client.reset(scenario, seed)
        while len(statuses) < 20:  # warm up
            client._spin(0.01)
        n0 = len(statuses)
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            client._spin(0.01)
        elapsed = time.perf_counter() - t0
        ticks = len(statuses) - n0
        if camera and not frames:
            raise RuntimeError('camera subscriber received no frames')
        per_episode: dict[int, int] = {}
        for episode, count in statuses:
            per_episode[episode] = max(count, per_episode.get(episode, 0))
        timeouts = sum(per_episode.values())
    finally:
        client.destroy_node()
        rclpy.try_shutdown()
        stack.stop()
    return ticks / elapsed, ticks, timeouts


@entry_point('bench_bridge')
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--scenario', default='day_straight')
    p.add_argument('--seconds', type=float, default=10.0, help='measuring time per side and round')
    p.add_argument('--rounds', type=int, default=3, help='alternating bare/ROS rounds')
    p.add_argument('--write', type=Path, default=None,
                   help="append the result as a row of the results table that ends this file "
                        "(docs/benchmarks/bridge.md)")
    p.add_argument('--planner', choices=('rule', 'none'), default='rule',
                   help="'rule': the rule planner in both loops; 'none': the follower alone (holds the lane)")
    p.add_argument('--camera', action='store_true',
                   help='also measure the graph with a camera subscriber (every frame sent) in each round')
    args = p.parse_args(argv)
    ratios, ros_rates, bare_rates, cam_ratios = [], [], [], []
    for r in range(args.rounds):
        bare, bare_ticks = bare_throughput(args.scenario, args.seconds, seed=r, planner=args.planner)
        ros, ros_ticks, timeouts = ros_throughput(args.scenario, args.seconds, seed=r, planner=args.planner)
        ratios.append(ros / bare)
        ros_rates.append(ros)
        bare_rates.append(bare)
        line = (f'round {r + 1}: bare {bare:6.1f} ticks/s, ROS {ros:6.1f} ticks/s '
                f'(lockstep timeouts {timeouts}), ratio {ros / bare:.2f}')
        if args.camera:
            cam, _, cam_timeouts = ros_throughput(args.scenario, args.seconds, seed=r, camera=True,
                                                  planner=args.planner)
            cam_ratios.append(cam / bare)
            line += f'; with a camera reader {cam:6.1f} ticks/s (timeouts {cam_timeouts}), ratio {cam / bare:.2f}'
        print(line + f', load {open("/proc/loadavg").read().split()[0]}', flush=True)
    if cam_ratios:
        print(f'median ratio with a camera reader: {statistics.median(cam_ratios):5.2f}')
    ratio = statistics.median(ratios)
    ros = statistics.median(ros_rates)
    bare = statistics.median(bare_rates)
    rtf = ros * 0.05
    print(f'median ratio ROS/bare : {ratio:5.2f}   (goal >= 0.50)')
    print(f'median real-time factor: {rtf:5.2f}x  (goal >= 3x; ROS {ros:.1f} ticks/s, bare {bare:.1f})')
    if args.write:
        line = (f'| {_dt.date.today()} | {platform.machine()}, {os.cpu_count()} cores, load '
                f'{open("/proc/loadavg").read().split()[0]} | {args.scenario} | {bare:.1f} | {ros:.1f} | '
                f'{ratio:.2f} ({", ".join(f"{x:.2f}" for x in ratios)}) | {rtf:.2f}x | '
                f'`python -m i2d_bringup.bench_bridge --seconds {args.seconds:g} --rounds {args.rounds}'
                f'{" --planner none" if args.planner == "none" else ""}{" --camera" if args.camera else ""}` |'
                + (f' {statistics.median(cam_ratios):.2f} ({", ".join(f"{x:.2f}" for x in cam_ratios)}) |'
                   if cam_ratios else ' |') + '\n')
        with open(args.write, 'a') as f:
            f.write(line)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
