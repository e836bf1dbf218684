"""The in-process ROS side of ``drive``: waits for the graph, resets episodes, follows sim/status;
with ``keep_steps`` (``drive --imagine``) also keeps the last episode's policy-step frames and plans
and asks the ``diffdreamer`` node for the futures of ``imagined.png`` (:func:`imagine_end_of_episode`);
with ``topdown`` (drive without ``--no-plot``) also subscribes ``sim/traffic`` and keeps each
episode's path and traffic for its top-down picture (:class:`~i2d_bringup.episode_topdown.TopdownRecorder`)."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import rclpy
from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry, Path as PathMsg
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from i2d_common.geometry import quaternion_to_yaw
from i2d_common.image import image_to_numpy, numpy_to_image
from i2d_common.stamps import stamp_to_ns
from i2d_interfaces.msg import StepStatus
from i2d_interfaces.srv import ImagineFutures, ResetEpisode
from i2d_sim_bridge.metrics import EpisodeResult
from i2d_sim_bridge.sim_bridge_node import NOT_READY

from i2d_policy.actions import waypoints_to_path

from . import imagined
from .episode_topdown import TopdownRecorder
from .processes import Stack
from .stall import LockstepWatch, describe

IMAGINE_SERVICE = 'world_model/imagine'
"""The diffdreamer node's service (i2d_world_model.diffdreamer_node.SERVICE, not imported: torch)."""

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

    def __init__(self, stack: Stack | None = None, keep_steps: int = 0, topdown: bool = False):
        """``keep_steps`` > 0: also subscribe camera/image_raw and plan and keep that many of the
        last policy steps of the episode being driven (:class:`imagined.StepFrames`), and be a
        client of the world model's imagine service. ``topdown``: also subscribe sim/traffic and
        record each episode for its top-down picture (:attr:`topdown`, :meth:`finish_topdown`)."""
        super().__init__('drive')
        self.stack = stack
        self.reset_client = self.create_client(ResetEpisode, 'sim/reset')
        self.create_subscription(StepStatus, 'sim/status', self._on_status, QOS)
        self.create_subscription(Odometry, 'odom', self._on_odom, QOS)
        self.episode = 0
        self.last_status: StepStatus | None = None
        self.trajectories: list[tuple[str, list[tuple[float, float]]]] = []
        self.steps: imagined.StepFrames | None = None
        self.imagine_client = None
        self._steps_episode: int | None = None
        self.topdown: TopdownRecorder | None = None
        if topdown:
            self.topdown = TopdownRecorder()
            self.create_subscription(PoseArray, 'sim/traffic', self._on_traffic, QOS)
        if keep_steps > 0:
            self.steps = imagined.StepFrames(keep_steps)
            self.create_subscription(Image, 'camera/image_raw',
                                     lambda m: self.steps.on_frame(stamp_to_ns(m.header.stamp), m), QOS)
            self.create_subscription(PathMsg, 'plan',
                                     lambda m: self.steps.on_plan(stamp_to_ns(m.header.stamp), m), QOS)
            self.imagine_client = self.create_client(ImagineFutures, IMAGINE_SERVICE)

    def _on_status(self, msg: StepStatus) -> None:
        if msg.episode == self.episode:
            self.last_status = msg
            if self.watch is not None:
                self.watch.on_status(stamp_to_ns(msg.header.stamp), msg.step, msg.plan_due,
                                     msg.terminated or msg.truncated, time.monotonic())
        if self.steps is not None:
            # by the status's own episode id: the new episode's first statuses may arrive before
            # sim/reset's answer says its id
            if msg.episode != self._steps_episode:
                self.steps.reset()
                self._steps_episode = msg.episode
            self.steps.on_status(stamp_to_ns(msg.header.stamp), msg.step, msg.plan_due,
                                 msg.terminated or msg.truncated)

    def _on_odom(self, msg: Odometry) -> None:
        if self.trajectories:
            p = msg.pose.pose.position
            self.trajectories[-1][1].append((p.x, p.y))
            if self.topdown is not None:
                self.topdown.on_odom(stamp_to_ns(msg.header.stamp), p.x, p.y,
                                     quaternion_to_yaw(msg.pose.pose.orientation))

    def _on_traffic(self, msg: PoseArray) -> None:
        rel = np.array([[q.position.x, q.position.y, quaternion_to_yaw(q.orientation)] for q in msg.poses],
                       dtype=np.float64).reshape(-1, 3)
        self.topdown.on_traffic(stamp_to_ns(msg.header.stamp), rel)

    def finish_topdown(self, result: EpisodeResult, road, wait: float = 1.0):
        """The episode just driven (or cut short) as an EpisodeTrace on ``road`` (RoadLines) for
        its top-down picture, ended as ``result`` says; None without ``topdown`` or any pose.
        Waits up to ``wait`` s for the odom of the last status's tick (still in flight when the
        status came first; 0 once the node is destroyed)."""
        if self.topdown is None:
            return None
        if wait > 0 and self.last_status is not None:
            want = stamp_to_ns(self.last_status.header.stamp)
            deadline = time.monotonic() + wait
            while (self.topdown.last_stamp is None or self.topdown.last_stamp < want) and time.monotonic() < deadline:
                rclpy.spin_once(self, timeout_sec=0.05)
        return self.topdown.finish(result, road)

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

    def wait_connected(self, pairs, timeout: float, publications=(), stale_gids=frozenset(),
                       settle: float = 0.5) -> None:
        """Wait until every (topic, node) subscription of ``pairs`` and publisher of ``publications``
        exists and sim/reset is served. Endpoints whose GID is in ``stale_gids`` do not count: a node
        killed outright leaves its endpoints in the graph until its DDS lease runs out, so after a
        restart only the new process's endpoints show it rejoined (:meth:`endpoint_gids`)."""
        deadline = time.monotonic() + timeout
        missing = list(pairs) + list(publications)

        def present(infos, node):
            return any(i.node_name == node and tuple(i.endpoint_gid) not in stale_gids for i in infos)

        while time.monotonic() < deadline:
            self._spin(0.05)
            missing = [(t, n) for t, n in pairs
                       if not present(self.get_subscriptions_info_by_topic(self._resolve(t)), n)]
            missing += [(t, n) for t, n in publications
                        if not present(self.get_publishers_info_by_topic(self._resolve(t)), n)]
            if not missing and self.reset_client.service_is_ready() and (
                    self.imagine_client is None or self.imagine_client.service_is_ready()):
                # Endpoints are in the graph; give the last matches one announcement period.
                end = time.monotonic() + settle
                while time.monotonic() < end:
                    self._spin(0.05)
                return
        imagine = ('' if self.imagine_client is None else
                   f', {IMAGINE_SERVICE} ready: {self.imagine_client.service_is_ready()}')
        raise GraphTimeout(f'graph not connected after {timeout:.0f} s; missing endpoints (topic, node) '
                           f'{missing}, sim/reset ready: {self.reset_client.service_is_ready()}{imagine}')

    def endpoint_gids(self, node: str, topics) -> frozenset:
        """GIDs of ``node``'s publishers and subscriptions on ``topics`` as the graph shows them now."""
        gids = set()
        for t in topics:
            name = self._resolve(t)
            for i in self.get_subscriptions_info_by_topic(name) + self.get_publishers_info_by_topic(name):
                if i.node_name == node:
                    gids.add(tuple(i.endpoint_gid))
        return frozenset(gids)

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
        if self.topdown is not None:
            self.topdown.start(scenario, episode=len(self.trajectories), seed=int(seed))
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

    def imagine(self, context: list, trajectory: PathMsg, seed: int, timeout: float) -> ImagineFutures.Response:
        """One world_model/imagine call (context: P + 1 sensor_msgs/Image, oldest first)."""
        deadline = time.monotonic() + timeout
        while not self.imagine_client.service_is_ready():
            if time.monotonic() > deadline:
                raise TimeoutError(f'{IMAGINE_SERVICE} is not served')
            self._spin(0.05)
        req = ImagineFutures.Request(context=list(context), trajectory=trajectory, seed=int(seed))
        fut = self.imagine_client.call_async(req)
        while not fut.done():
            if time.monotonic() > deadline:
                raise TimeoutError(f'{IMAGINE_SERVICE} did not answer within {timeout:.0f} s')
            self._spin(0.05)
        return fut.result()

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


def imagine_end_of_episode(client: DriveClient, out_dir: Path, model_size: tuple[int, int], past_frames: int,
                           horizon: int, seed: int, title: str, planner_label: str = 'planner',
                           timeout: float = 60.0) -> dict:
    """``imagined.png`` + ``imagined.json`` in ``out_dir`` from the steps the client kept: the point
    H policy steps before the end of the last episode (:func:`imagined.choose_point`), four imagine
    requests through the graph (left, straight, right, the planner's plan; one seed), the picture.
    ``model_size``: (height, width) of the world model's frames (recorded frames of another size are
    resized for the request). Returns the summary written to imagined.json; ValueError if nothing
    was kept, TimeoutError if the service does not answer."""
    deadline = time.monotonic() + 2.0   # the final tick's frame may still be in flight
    while not client.steps.has_final() and time.monotonic() < deadline:
        client._spin(0.05)
    steps = client.steps.steps()
    point = imagined.choose_point(len(steps), past_frames, horizon)
    cur = steps[point.t]
    ctx_msgs = [steps[i].frame for i in point.context]
    ctx = [image_to_numpy(m, 'rgb8') for m in ctx_msgs]
    resized = ctx[-1].shape[:2] != tuple(model_size)
    if resized:
        ctx_msgs = [numpy_to_image(imagined.resize(f, model_size), 'rgb8', m.header) for f, m in zip(ctx, ctx_msgs)]
    future = [image_to_numpy(steps[i].frame, 'rgb8') for i in point.future]
    planner_wp = None
    if cur.plan is not None and len(cur.plan.poses) == horizon:
        planner_wp = np.array([[p.pose.position.x, p.pose.position.y] for p in cur.plan.poses])
    rows = imagined.plan_rows(horizon, planner_wp, planner_label)
    header = Header(stamp=cur.frame.header.stamp, frame_id='base_link')
    for row in rows:   # one request per plan, the planner's own plan sent as it was published
        traj = cur.plan if row.planner else waypoints_to_path(row.waypoints, header)
        resp = client.imagine(ctx_msgs, traj, seed, timeout)
        if resp.success:
            row.frames = np.stack([image_to_numpy(m, 'rgb8') for m in resp.frames])
            row.rewards = [float(r) for r in resp.rewards]
        else:
            row.error = resp.message
    notes = []
    if len(set(point.context)) < len(point.context):
        notes.append("context padded with the episode's first frame")
    if len(point.future) < horizon:
        notes.append(f'the episode ended {len(point.future)} steps later')
    if resized:
        notes.append(f'frames resized to {model_size[1]}x{model_size[0]}')
    full_title = (f'{title}\npolicy step t at tick {cur.tick}, {len(point.future)} steps before the end; '
                  f'same seed {seed} in every row' + ''.join(f'; {n}' for n in notes))
    ends = bool(point.future) and steps[point.future[-1]].final
    imagined.draw(out_dir / 'imagined.png', ctx, future, rows, full_title, horizon, ends_episode=ends)
    info = {'tick': cur.tick, 'stamp_ns': cur.stamp, 'seed': int(seed),
            'context_ticks': [steps[i].tick for i in point.context],
            'future_ticks': [steps[i].tick for i in point.future], 'notes': notes}
    return imagined.write_summary(out_dir / 'imagined.json', info, rows, future)
