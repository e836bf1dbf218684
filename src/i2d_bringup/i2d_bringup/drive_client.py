"""The in-process ROS side of ``drive``: waits for the graph, resets episodes, follows sim/status."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import rclpy
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from i2d_common.stamps import stamp_to_ns
from i2d_interfaces.msg import StepStatus
from i2d_interfaces.srv import ResetEpisode
from i2d_sim_bridge.metrics import EpisodeResult
from i2d_sim_bridge.sim_bridge_node import NOT_READY

from .processes import Stack
from .stall import LockstepWatch, describe

QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                 depth=50, durability=DurabilityPolicy.VOLATILE)


class GraphTimeout(RuntimeError):
    pass


class LockstepStall(RuntimeError):
    """A node stopped answering (:mod:`.stall`): the message says which, and what it waits for."""


class DriveClient(Node):
    watch: LockstepWatch | None = None
    """What the bridge waits for (:meth:`watch_stalls`), or None."""
    current: tuple[int, float] | None = None
    """(seed, wall start) of the episode being driven, for :meth:`partial_result`."""

    def __init__(self, stack: Stack | None = None):
        super().__init__('drive')
        self.stack = stack
        self.reset_client = self.create_client(ResetEpisode, 'sim/reset')
        self.create_subscription(StepStatus, 'sim/status', self._on_status, QOS)
        self.create_subscription(Odometry, 'odom', self._on_odom, QOS)
        self.episode = 0
        self.last_status: StepStatus | None = None
        self.trajectories: list[tuple[str, list[tuple[float, float]]]] = []

    def _on_status(self, msg: StepStatus) -> None:
        if msg.episode == self.episode:
            self.last_status = msg
            if self.watch is not None:
                self.watch.on_status(stamp_to_ns(msg.header.stamp), msg.step, msg.plan_due,
                                     msg.terminated or msg.truncated, time.monotonic())

    def _on_odom(self, msg: Odometry) -> None:
        if self.trajectories:
            p = msg.pose.pose.position
            self.trajectories[-1][1].append((p.x, p.y))

    def watch_stalls(self, timeout: float, lockstep: bool) -> None:
        """Report a node that stops answering for ``timeout`` s (:class:`LockstepStall` from
        :meth:`run_episode`): in lockstep the cmd and plan of every tick the bridge waits for, in
        any mode sim/status itself. 0 = never."""
        if timeout <= 0:
            return
        from geometry_msgs.msg import TwistStamped
        from nav_msgs.msg import Path as PlanMsg

        self.watch = LockstepWatch(timeout, lockstep)
        if lockstep:
            self.create_subscription(TwistStamped, 'cmd',
                                     lambda m: self.watch.on_answer('cmd', stamp_to_ns(m.header.stamp)), QOS)
            self.create_subscription(PlanMsg, 'plan',
                                     lambda m: self.watch.on_answer('plan', stamp_to_ns(m.header.stamp)), QOS)

    def _check_stall(self, now: float) -> None:
        stall = self.watch.stall(now) if self.watch is not None else None
        if stall is None:
            return
        pubs = sorted({i.node_name for i in self.get_publishers_info_by_topic(self._resolve(stall.topic))})
        raise LockstepStall(describe(stall, pubs, self.stack.pids() if self.stack is not None else {}))

    def partial_result(self, end_reason: str) -> EpisodeResult | None:
        """The episode being driven as far as it got (its last status), ended by ``end_reason``."""
        s = self.last_status
        if s is None or self.current is None:
            return None
        r = EpisodeResult.from_status(s, self.current[0], wall_time=time.monotonic() - self.current[1])
        return dataclasses.replace(r, end_reason=end_reason)

    def _spin(self, seconds: float) -> None:
        rclpy.spin_once(self, timeout_sec=seconds)
        if self.stack is not None:
            self.stack.check()

    def wait_connected(self, pairs, timeout: float) -> None:
        """Wait until every (topic, node) subscription exists and sim/reset is served."""
        deadline = time.monotonic() + timeout
        missing = list(pairs)
        while time.monotonic() < deadline:
            self._spin(0.05)
            missing = [(t, n) for t, n in pairs if n not in {
                i.node_name for i in self.get_subscriptions_info_by_topic(self._resolve(t))}]
            if not missing and self.reset_client.service_is_ready():
                # Endpoints are in the graph; give the last matches one announcement period.
                settle = time.monotonic() + 0.5
                while time.monotonic() < settle:
                    self._spin(0.05)
                return
        raise GraphTimeout(f'graph not connected after {timeout:.0f} s; missing subscriptions '
                           f'{missing}, sim/reset ready: {self.reset_client.service_is_ready()}')

    def _resolve(self, topic: str) -> str:
        return self.resolve_topic_name(topic)

    def reset(self, scenario: str, seed: int, timeout: float = 30.0) -> int:
        req = ResetEpisode.Request(scenario=scenario, seed=int(seed))
        fut = self.reset_client.call_async(req)
        deadline = time.monotonic() + timeout
        while not fut.done():
            if time.monotonic() > deadline:
                raise TimeoutError('sim/reset did not answer')
            self._spin(0.05)
        res = fut.result()
        if not res.success and res.message.startswith(NOT_READY) and time.monotonic() < deadline:
            return self.reset(scenario, seed, timeout=deadline - time.monotonic())
        if not res.success:
            raise RuntimeError(f'sim/reset refused: {res.message}')
        return int(res.episode)

    def run_episode(self, scenario: str, seed: int, timeout: float, progress: bool = True) -> EpisodeResult:
        self.last_status = None
        self.trajectories.append((f'{scenario} seed {seed}', []))
        t0 = time.monotonic()
        self.current = (int(seed), t0)
        self.episode = self.reset(scenario, seed)
        if self.watch is not None:
            self.watch.start(time.monotonic())
        deadline = t0 + timeout
        next_report = t0 + 5.0
        while True:
            self._spin(0.05)
            s = self.last_status
            now = time.monotonic()
            if s is not None and (s.terminated or s.truncated):
                self.current = None
                if self.watch is not None:
                    self.watch.stop()
                return EpisodeResult.from_status(s, seed, wall_time=now - t0)
            self._check_stall(now)
            if now > deadline:
                raise TimeoutError(f'episode did not end within {timeout:.0f} s')
            if progress and s is not None and now >= next_report:
                next_report = now + 5.0
                rate = s.step / (now - t0)
                limit = max(s.route_completion, 1e-6)
                eta = (now - t0) * (1 - limit) / limit
                print(f'  step {s.step}: route {100 * s.route_completion:.1f}% '
                      f'return {s.episode_return:.1f} ({rate:.0f} ticks/s, ETA {eta:.0f} s)', flush=True)

    def plot_trajectories(self, path: Path) -> None:
        import matplotlib
        matplotlib.use('Agg')
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        for label, pts in self.trajectories:
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, ys, label=label)
        ax.set_xlabel('x (m, map)')
        ax.set_ylabel('y (m, map, + left)')
        ax.set_title('ego trajectories (odom)')
        ax.legend(fontsize=7)
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
