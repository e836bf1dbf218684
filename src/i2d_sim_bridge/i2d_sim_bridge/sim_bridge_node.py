"""The ``sim_bridge`` node: the ROS face of :class:`~i2d_sim_bridge.driving_env.DrivingEnv`.

Publishes per 20 Hz tick, all with the tick's simulation stamp: ``camera/image_raw`` (rgb8),
``camera/camera_info``, ``odom`` (map -> base_link), ``sim/status`` (StepStatus) and ``clock``;
on policy steps (``plan_due`` ticks) also ``sim/traffic`` (ground-truth poses of the other
vehicles in base_link, for the privileged rule-based planner, which plans only then). A topic
without subscribers is skipped (its message is not even built) except ``sim/status``; a node that
must see an episode from its first tick is named in ``required_subscribers``. Within a tick the
camera goes out after ``sim/status`` (it is rendered while the follower computes its answer), except
on an episode's final tick, where ``sim/status`` is last (``_publish_tick``). Subscribes ``cmd``
(TwistStamped: speed, yaw rate) and ``plan`` (its first dY is the action in effect, the reward's
|dY| term). Serves ``sim/reset``.

Modes (INTERFACES.md):
- ``lockstep``: after publishing tick t the bridge waits until the ``cmd`` stamped t has arrived
  and, on ticks where a plan is due (``StepStatus.plan_due``), the ``plan`` stamped t too; only
  then it steps. A missing answer is replaced by the latest one after ``lockstep_timeout`` seconds
  of wall time, counted in ``StepStatus.lockstep_timeouts`` and logged.
- ``realtime``: a 20 Hz wall-time timer steps with the latest command, like a car that does not wait.

After an episode ends (terminated or truncated) the bridge publishes that final tick and waits for
``sim/reset`` (or resets itself with the next seed when ``auto_reset`` is set).
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseArray, TwistStamped
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, HistoryPolicy, DurabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from i2d_common.geometry import set_yaw
from i2d_common.image import numpy_to_image
from i2d_common.node_main import spin_node
from i2d_common.params import ParamSpec, declare
from i2d_common.stamps import ns_to_stamp, stamp_to_ns
from i2d_common.throttle import Throttle
from i2d_interfaces.msg import StepStatus
from i2d_interfaces.srv import ResetEpisode

from .camera import CameraConfig
from .driving_env import DrivingEnv, EnvConfig, TickStatus
from .scenarios import get_scenario

MODES = ('lockstep', 'realtime')

#: How often (wall s) lockstep checks whether the answer to a tick is overdue.
TIMEOUT_CHECK_PERIOD = 0.05

#: Reliable, keep-last QoS of every topic of the tick (INTERFACES.md: explicit depths).
TICK_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      depth=10, durability=DurabilityPolicy.VOLATILE)

PARAMS = (
    ParamSpec('scenario', 'scenario name from the registry (docs/scenarios.md)'),
    ParamSpec('seed', 'seed of the first episode (traffic placement and ego start)', (0, 2**31 - 1)),
    ParamSpec('mode', "'lockstep' (wait for the answer to each tick) or 'realtime' (20 Hz wall time)"),
    ParamSpec('lockstep_timeout', 'lockstep: wall seconds to wait for cmd/plan of a tick', (0.01, 60.0)),
    ParamSpec('autostart', 'start the first episode at start-up instead of waiting for sim/reset'),
    ParamSpec('auto_reset', 'start the next episode (seed + 1) by itself when one ends'),
    ParamSpec('wait_for_plan', 'lockstep: on plan_due ticks also wait for the plan stamped with the tick'),
    ParamSpec('ticks_per_policy_step', 'simulation ticks per policy step (a plan is due every N ticks)', (1, 1000), True),
    ParamSpec('camera_width', 'camera image width (px)', (16, 1024), True),
    ParamSpec('camera_height', 'camera image height (px)', (16, 1024), True),
    ParamSpec('camera_fov_deg', 'camera horizontal field of view (deg)', (20.0, 170.0), True),
    ParamSpec('required_subscribers', "'topic:count' entries: sim/reset is refused until each of "
              "these published topics has that many matched subscriptions (entry scripts set it)"),
)
NOT_READY = 'not all subscribers matched yet'


class SimBridgeNode(Node):
    def __init__(self, **kwargs):
        super().__init__('sim_bridge', **kwargs)
        default_cam = CameraConfig()
        default_env = EnvConfig()
        defaults = {'scenario': 'test_straight', 'seed': 0, 'mode': 'lockstep',
                    'lockstep_timeout': 2.0, 'autostart': False, 'auto_reset': False,
                    'wait_for_plan': True,
                    'ticks_per_policy_step': default_env.ticks_per_policy_step,
                    'camera_width': default_cam.width, 'camera_height': default_cam.height,
                    'camera_fov_deg': float(default_cam.fov_deg),
                    'required_subscribers': ['']}
        p = {spec.name: declare(self, spec, defaults[spec.name]) for spec in PARAMS}
        # Parameters read on every tick, kept as attributes (updated in _on_set_parameters).
        self.lockstep_timeout = float(p['lockstep_timeout'])
        self.wait_for_plan = bool(p['wait_for_plan'])
        self.auto_reset = bool(p['auto_reset'])
        self.required = _parse_required(p['required_subscribers'])
        self.add_on_set_parameters_callback(self._on_set_parameters)

        mode = p['mode']
        if mode not in MODES:
            raise ValueError(f"parameter mode must be one of {MODES}, got {mode!r}")
        scenario = p['scenario']
        get_scenario(scenario)  # unknown name: a clear KeyError at start-up
        cam = dataclasses.replace(default_cam, width=p['camera_width'], height=p['camera_height'],
                                  fov_deg=p['camera_fov_deg'])
        cfg = dataclasses.replace(default_env, camera=cam,
                                  ticks_per_policy_step=p['ticks_per_policy_step'])
        self.env = DrivingEnv(cfg, scenario=scenario)
        self.mode = mode
        self._camera_info = _camera_info(self.env)

        self.pub_image = self.create_publisher(Image, 'camera/image_raw', TICK_QOS)
        self.pub_info = self.create_publisher(CameraInfo, 'camera/camera_info', TICK_QOS)
        self.pub_odom = self.create_publisher(Odometry, 'odom', TICK_QOS)
        self.pub_status = self.create_publisher(StepStatus, 'sim/status', TICK_QOS)
        self.pub_traffic = self.create_publisher(PoseArray, 'sim/traffic', TICK_QOS)
        self.pub_clock = self.create_publisher(Clock, 'clock', TICK_QOS)
        self.create_subscription(TwistStamped, 'cmd', self._on_cmd, TICK_QOS)
        self.create_subscription(Path, 'plan', self._on_plan, TICK_QOS)
        self.create_service(ResetEpisode, 'sim/reset', self._on_reset)

        # Episode state.
        self.episode = 0
        self.seed = int(p['seed'])
        self.sim_ns = 0                 # simulation time of the last published tick
        self.ended = True               # no episode running until the first reset
        self.timeouts = 0
        self.cmd = (0.0, 0.0)           # latest (speed, yaw rate)
        self.delta_y = 0.0              # first dY of the latest valid plan
        # Lockstep bookkeeping for the tick being answered.
        self._awaiting: int | None = None
        self._warn_bad_cmd = Throttle(2.0)
        self._need_plan = False
        self._have_cmd = False
        self._have_plan = False
        self._published_wall = 0.0
        self._last_step = 0

        dt = self.env.config.dt
        if mode == 'realtime':
            self.create_timer(dt, self._realtime_tick)
        else:
            self.create_timer(TIMEOUT_CHECK_PERIOD, self._check_timeout)
        if p['autostart']:
            self._start_episode(scenario, self.seed)
        self.get_logger().info(
            f'sim_bridge ready: mode={mode} scenario={scenario} camera={cam.width}x{cam.height}')

    # ---------------------------------------------------------------- episode control
    def _start_episode(self, scenario: str | None, seed: int) -> None:
        frame, status = self.env.reset(scenario=scenario, seed=seed)
        self.episode += 1
        self.seed = seed
        self.timeouts = 0
        self.cmd = (self.env.scenario.ego_speed, 0.0)
        self.delta_y = 0.0
        self.ended = False
        self.sim_ns += int(round(self.env.config.dt * 1e9))
        self._publish_tick(frame, status)

    def _unmatched(self) -> list[str]:
        pubs = {'camera/image_raw': self.pub_image, 'camera/camera_info': self.pub_info,
                'odom': self.pub_odom, 'sim/status': self.pub_status,
                'sim/traffic': self.pub_traffic, 'clock': self.pub_clock}
        return [f'{topic} {pubs[topic].get_subscription_count()}/{count}'
                for topic, count in self.required.items()
                if pubs[topic].get_subscription_count() < count]

    def _on_reset(self, request, response):
        unmatched = self._unmatched()
        if unmatched:
            response.success = False
            response.message = f'{NOT_READY}: {", ".join(unmatched)}'
            return response
        name = request.scenario or None
        if name is not None:
            try:
                get_scenario(name)
            except KeyError as exc:
                response.success = False
                response.message = str(exc.args[0]) if exc.args else str(exc)
                self.get_logger().warning(f'sim/reset refused: {response.message}')
                return response
        try:
            self._start_episode(name, int(request.seed))
        except Exception as exc:  # keep serving: report what went wrong
            response.success = False
            response.message = f'reset failed: {exc}'
            self.get_logger().error(response.message)
            return response
        response.success = True
        response.episode = self.episode
        response.message = f'episode {self.episode}: {self.env.scenario.name} seed {self.seed}'
        return response

    # ---------------------------------------------------------------- inputs
    def _on_cmd(self, msg: TwistStamped) -> None:
        speed, yaw_rate = float(msg.twist.linear.x), float(msg.twist.angular.z)
        if not (math.isfinite(speed) and math.isfinite(yaw_rate)):
            if self._warn_bad_cmd():  # (rclpy's own throttle costs ~0.2 ms per call)
                self.get_logger().warning('cmd with NaN/inf ignored')
            return
        self.cmd = (speed, yaw_rate)
        if self._awaiting is not None and stamp_to_ns(msg.header.stamp) == self._awaiting:
            self._have_cmd = True
            self._maybe_advance()

    def _on_plan(self, msg: Path) -> None:
        if not msg.poses:
            return
        y0 = float(msg.poses[0].pose.position.y)
        if math.isfinite(y0):
            self.delta_y = y0
        if self._awaiting is not None and stamp_to_ns(msg.header.stamp) == self._awaiting:
            self._have_plan = True
            self._maybe_advance()

    # ---------------------------------------------------------------- stepping
    def _maybe_advance(self) -> None:
        if self._have_cmd and (self._have_plan or not self._need_plan):
            self._advance()

    def _check_timeout(self) -> None:
        if self._awaiting is None:
            return
        if time.monotonic() - self._published_wall > self.lockstep_timeout:
            self.timeouts += 1
            missing = [n for n, ok in (('cmd', self._have_cmd),
                                       ('plan', self._have_plan or not self._need_plan)) if not ok]
            self.get_logger().warning(
                f'lockstep: no {"/".join(missing)} for tick {self.env_step} in time, '
                f'stepping with the latest ({self.timeouts} this episode)',
                throttle_duration_sec=2.0)
            self._advance()

    def _realtime_tick(self) -> None:
        if not self.ended:
            self._advance()

    def _advance(self) -> None:
        self._awaiting = None
        _, status = self.env.step(self.cmd[0], self.cmd[1], delta_y=self.delta_y, render=False)
        self.sim_ns += int(round(self.env.config.dt * 1e9))
        self._publish_tick(None, status)  # the frame is rendered there, after sim/status

    @property
    def env_step(self) -> int:
        return self._last_step

    def _publish_tick(self, frame: np.ndarray | None, status: TickStatus) -> None:
        """Publish tick ``status`` (``frame``: its camera frame, or None to render it here).

        Order: odom, sim/traffic, clock, then sim/status, then the camera: the follower (which
        answers odom + status) computes its cmd on the other core while this process renders and
        sends the frame (~1.2 ms of the ~3 ms tick, docs/benchmarks/bridge.md). Readers that need
        the frame pair it with the status by stamp. On the final tick of an episode the camera
        goes first and sim/status last: whoever stops on the final status (``drive``) has every
        message of the episode already published.
        """
        stamp = ns_to_stamp(self.sim_ns)
        self._last_step = status.step
        ended = status.terminated or status.truncated
        self.ended = ended
        if not ended and self.mode == 'lockstep':
            self._awaiting = self.sim_ns
            self._need_plan = status.plan_due and self.wait_for_plan
            self._have_cmd = self._have_plan = False
            self._published_wall = time.monotonic()
        # A message nobody subscribes to is not built (each publish costs ~0.2-0.3 ms in rclpy,
        # docs/benchmarks/bridge.md); with the rule planner and no recorder nothing reads the camera.
        # The frame is rendered either way (the simulator's tick is the same whoever listens).
        if _read(self.pub_odom):
            self.pub_odom.publish(_odometry(self.env, stamp))
        if status.plan_due and _read(self.pub_traffic):  # its readers plan only on policy steps
            self.pub_traffic.publish(_traffic(self.env, stamp))
        if _read(self.pub_clock):
            self.pub_clock.publish(Clock(clock=stamp))
        if ended:
            self._publish_camera(frame, stamp)
        self.pub_status.publish(_status_msg(status, stamp, self.episode, self.timeouts))
        if not ended:
            self._publish_camera(frame, stamp)
        if ended:
            self.get_logger().info(
                f'episode {self.episode} ended ({status.end_reason}) at step {status.step}: '
                f'route {100 * status.route_completion:.1f}%, return {status.episode_return:.2f}, '
                f'infractions {status.infractions}')
            if self.auto_reset:
                self._start_episode(None, self.seed + 1)

    def _publish_camera(self, frame: np.ndarray | None, stamp: Time) -> None:
        """Render the tick's frame if not given, and send it with its camera_info."""
        if frame is None:
            frame = self.env.render()
        header = Header(stamp=stamp, frame_id='camera')
        if _read(self.pub_image):
            self.pub_image.publish(numpy_to_image(frame, 'rgb8', header))
        if _read(self.pub_info):
            info = self._camera_info
            info.header = header
            self.pub_info.publish(info)

    def _on_set_parameters(self, params) -> SetParametersResult:
        for p in params:
            if p.name == 'mode' and p.value != self.mode:
                return SetParametersResult(successful=False, reason='mode is fixed at start-up')
        for p in params:
            if p.name == 'lockstep_timeout':
                self.lockstep_timeout = float(p.value)
            elif p.name == 'wait_for_plan':
                self.wait_for_plan = bool(p.value)
            elif p.name == 'auto_reset':
                self.auto_reset = bool(p.value)
        return SetParametersResult(successful=True)


def _read(pub) -> bool:
    """Whether a publisher has a subscriber (rcl's matched count, a few microseconds)."""
    return pub.get_subscription_count() > 0


def _parse_required(entries) -> dict[str, int]:
    published = ('camera/image_raw', 'camera/camera_info', 'odom', 'sim/status', 'sim/traffic', 'clock')
    out: dict[str, int] = {}
    for entry in entries:
        if not entry:
            continue
        topic, _, count = entry.rpartition(':')
        if topic not in published or not count.isdigit():
            raise ValueError(f"required_subscribers entry {entry!r} is not 'topic:count' with "
                             f'topic one of {published}')
        out[topic] = int(count)
    return out


def _odometry(env: DrivingEnv, stamp: Time) -> Odometry:
    ego = env.ego
    msg = Odometry()
    msg.header.stamp = stamp
    msg.header.frame_id = 'map'
    msg.child_frame_id = 'base_link'
    msg.pose.pose.position.x = float(ego.x)
    msg.pose.pose.position.y = float(ego.y)
    set_yaw(msg.pose.pose.orientation, float(ego.yaw))
    msg.twist.twist.linear.x = float(ego.speed)
    msg.twist.twist.angular.z = float(ego.yaw_rate)
    return msg


def _traffic(env: DrivingEnv, stamp: Time) -> PoseArray:
    msg = PoseArray()
    msg.header.stamp = stamp
    msg.header.frame_id = 'base_link'
    for x, y, yaw, *_ in env.traffic_in_base_link():
        pose = Pose()
        pose.position.x, pose.position.y = float(x), float(y)
        set_yaw(pose.orientation, float(yaw))
        msg.poses.append(pose)
    return msg


def _camera_info(env: DrivingEnv) -> CameraInfo:
    cam = env.camera
    K = np.asarray(cam.K, dtype=float)
    info = CameraInfo()
    info.width, info.height = int(cam.cfg.width), int(cam.cfg.height)
    info.distortion_model = 'plumb_bob'
    info.d = [0.0] * 5
    info.k = [float(v) for v in K.reshape(-1)]
    info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    info.p = [K[0, 0], K[0, 1], K[0, 2], 0.0, K[1, 0], K[1, 1], K[1, 2], 0.0, 0.0, 0.0, 1.0, 0.0]
    info.p = [float(v) for v in info.p]
    return info


def _status_msg(s: TickStatus, stamp: Time, episode: int, timeouts: int) -> StepStatus:
    msg = StepStatus()
    msg.header.stamp = stamp
    msg.header.frame_id = 'base_link'
    msg.scenario = s.scenario
    msg.episode = episode
    msg.step = int(s.step)
    msg.plan_due = bool(s.plan_due)
    for name in ('reward', 'reward_progress', 'reward_collision', 'reward_lateral', 'reward_alive',
                 'route_completion', 'distance_driven', 'lane_offset', 'heading_error',
                 'lane_width', 'speed'):
        setattr(msg, name, float(getattr(s, name)))
    msg.episode_return = float(s.episode_return)
    msg.collision, msg.off_road = bool(s.collision), bool(s.off_road)
    msg.infractions = int(s.infractions)
    msg.lane_index, msg.lane_count = int(s.lane_index), int(s.lane_count)
    msg.terminated, msg.truncated = bool(s.terminated), bool(s.truncated)
    msg.end_reason = s.end_reason
    msg.lockstep_timeouts = int(timeouts)
    return msg


def main(args=None) -> int:
    return spin_node(SimBridgeNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
