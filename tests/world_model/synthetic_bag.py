"""A small rosbag2 written directly (no simulator, no ROS graph), laid out as the bridge records one.

Per tick of 0.05 s a `sim/status` (StepStatus); on plan_due ticks (every 10th, never an episode's
final tick, as the bridge marks them) a `camera/image_raw` frame and a `plan` (nav_msgs/Path of 9
poses); on an episode's final tick its frame too, then the final status with terminated /
truncated. The clock runs on across episodes. Each tick earns reward 1, a collision tick -10.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

TICK_NS = 50_000_000
TICKS_PER_STEP = 10


def frame_value(episode: int, tick: int) -> int:
    """The grey level a synthetic frame starts from (frames differ per episode and tick)."""
    return (37 * episode + 3 * (tick // TICKS_PER_STEP)) % 200 + 20


def write_bag(path: Path, episodes: Sequence[tuple[int, str]], size: tuple[int, int] = (16, 16),
              seed: int = 0, horizon: int = 9) -> Path:
    """Write a bag with one episode per (final tick, end) pair; end in {'collision', 'time_limit'}.

    Frames: (h, w) rgb8, the episode's grey level plus seeded noise, so consecutive frames differ."""
    from nav_msgs.msg import Path as PathMsg
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import Image

    from i2d_interfaces.msg import StepStatus
    from i2d_sim_bridge.bag_writer import BagWriter

    rng = np.random.default_rng(seed)
    h, w = size
    clock = 0
    with BagWriter(path, 'mcap') as bag:
        bag.add_topic('/sim/status', 'i2d_interfaces/msg/StepStatus')
        bag.add_topic('/camera/image_raw', 'sensor_msgs/msg/Image')
        bag.add_topic('/plan', 'nav_msgs/msg/Path')
        for e, (last, end) in enumerate(episodes, start=1):
            ret = 0.0
            for tick in range(last + 1):
                t_ns = clock * TICK_NS
                clock += 1
                final = tick == last
                due = tick % TICKS_PER_STEP == 0 and not final
                collision = final and end == 'collision'
                reward = 0.0 if tick == 0 else (-10.0 if collision else 1.0)
                ret += reward
                sec, nsec = divmod(t_ns, 1_000_000_000)
                if due or final:
                    base = frame_value(e, tick)
                    img = np.clip(base + rng.integers(-15, 16, (h, w, 3)), 0, 255).astype(np.uint8)
                    msg = Image(height=h, width=w, encoding='rgb8', step=3 * w, data=img.tobytes())
                    msg.header.stamp.sec, msg.header.stamp.nanosec = int(sec), int(nsec)
                    msg.header.frame_id = 'camera'
                    bag.write('/camera/image_raw', t_ns, serialize_message(msg))
                st = StepStatus(scenario='synthetic', episode=e, step=tick, plan_due=due, reward=reward,
                                episode_return=ret, collision=collision, terminated=collision,
                                truncated=final and end == 'time_limit',
                                end_reason=end if final else '')
                st.header.stamp.sec, st.header.stamp.nanosec = int(sec), int(nsec)
                bag.write('/sim/status', t_ns, serialize_message(st))
                if due:
                    plan = PathMsg()
                    plan.header = st.header
                    plan.header.frame_id = 'base_link'
                    for k in range(1, horizon + 1):
                        pose = PoseStamped()
                        pose.header = plan.header
                        pose.pose.position.x = float(k)
                        pose.pose.orientation.w = 1.0
                        plan.poses.append(pose)
                    bag.write('/plan', t_ns, serialize_message(plan))
    return path
