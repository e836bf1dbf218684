"""``foxglove_view``: the running graph, live in the Foxglove app (foxglove-sdk's WebSocket server).

Serves on ``ws://127.0.0.1:<port>`` (parameter ``port``, 8765 as Foxglove's own bridge; 0 = any
free port, logged) the channels of :mod:`.foxglove_view`: the camera frame with the plan in effect
drawn on it, a top-down scene (road, lane lines, traffic boxes, the ego, the plan, the path
driven), odometry and ``map -> base_link``, the step status with the reward terms, the plan and the
command as plottable JSON, and, when the ``diffdreamer`` node serves ``world_model/imagine``, the
imagined futures of the current plan as an image strip. ``drive --view`` starts it beside the
graph; open the connection in the Foxglove app and import ``docs/foxglove/i2d_layout.json``.

It must not slow the graph it watches:

- It waits on nothing: the bridge does not count it (it is no lockstep reader), and it reads
  best-effort with a depth of 1 or 10, so a slow view drops messages instead of holding back a
  publisher.
- It reads a topic only while a Foxglove client watches a channel that needs it: with the app
  closed it reads nothing; ``camera/image_raw`` and ``camera/camera_info`` only while
  ``/camera/plan`` or ``/world_model/imagined`` is subscribed, ``sim/traffic`` while ``/scene`` is
  (the bridge builds no message nobody reads, so it renders no frame for a closed view). The path
  driven is therefore the one since the scene was first watched in this episode.
- Pictures are rate-limited (``image_rate``, ``scene_rate``: at most so many per second of wall
  time); the imagined futures are asked for at most every ``imagine_period`` s, one request at a
  time, and only while ``/world_model/imagined`` is subscribed and the service is up.

A malformed message (an image whose buffer does not match its size, an unknown scenario, a plan
with NaN, ...) is reported (a throttled warning per topic and the count ``bad_messages``) and
dropped; the node stays up.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np
from foxglove.websocket import ServerListener
from geometry_msgs.msg import PoseArray, TwistStamped
from nav_msgs.msg import Odometry, Path as PathMsg
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image

from i2d_common.geometry import quaternion_to_yaw
from i2d_common.image import image_to_numpy, numpy_to_image
from i2d_common.node_main import spin_node
from i2d_common.params import ParamSpec, declare, validate_update
from i2d_common.stamps import stamp_to_ns
from i2d_common.throttle import Throttle
from i2d_interfaces.msg import StepStatus

from . import foxglove_view as fv
from . import imagined

HOST = '127.0.0.1'
"""The server listens on loopback only (README: DDS stays on loopback; so does the view)."""
IMAGINE_SERVICE = 'world_model/imagine'

PARAMS = (
    ParamSpec('port', 'TCP port of the WebSocket server on 127.0.0.1 (0 = any free port, logged)', (0, 65535), True),
    ParamSpec('image_rate', 'at most this many camera pictures per second of wall time (Hz)', (0.1, 100.0)),
    ParamSpec('scene_rate', 'at most this many top-down scene updates per second of wall time (Hz)', (0.1, 100.0)),
    ParamSpec('overlay_height', 'height of the camera picture (px): the frame enlarged by a whole factor',
              (16, 2048)),
    ParamSpec('imagine_period', 'ask world_model/imagine for the current plan at most every this many s '
                                '(0 = never); only while /world_model/imagined is watched', (0.0, 3600.0)),
    ParamSpec('imagine_context_frames', "P + 1: policy-step frames of a request (the world model's)", (1, 64), True),
    ParamSpec('imagine_width', "frame width of the world model (px); frames are resized to it", (8, 1024), True),
    ParamSpec('imagine_height', "frame height of the world model (px)", (8, 1024), True),
    ParamSpec('imagine_seed', 'seed of the imagine requests', (0, 2**31 - 1)),
)
DEFAULTS = {'port': 8765, 'image_rate': 10.0, 'scene_rate': 10.0, 'overlay_height': 256, 'imagine_period': 2.0,
            'imagine_context_frames': 6, 'imagine_width': 64, 'imagine_height': 64, 'imagine_seed': 0}

SMALL_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST, depth=10,
                       durability=DurabilityPolicy.VOLATILE)
FRAME_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST, depth=1,
                       durability=DurabilityPolicy.VOLATILE)
WATCH_PERIOD = 0.25
"""s between checks of what the clients watch (subscriptions follow it, imagine requests start)."""
IMAGINE_TIMEOUT = 30.0
"""s an imagine request may take before the view stops waiting for it."""
KEEP_POSES = 256
"""odom poses kept by stamp (the plan and the traffic are drawn from the pose of their own tick)."""


class BadMessage(ValueError):
    """A message the view cannot show."""


def _finite(*values: float) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def path_waypoints(msg: PathMsg) -> np.ndarray:
    """(H, 2) x, y of a plan's poses (BadMessage if empty or not finite)."""
    wp = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses], dtype=np.float64).reshape(-1, 2)
    if len(wp) == 0:
        raise BadMessage('plan has no poses')
    if not np.all(np.isfinite(wp)):
        raise BadMessage('plan has non-finite waypoints')
    return wp


class FoxgloveViewNode(Node):
    def __init__(self, **kw: Any):
        super().__init__('foxglove_view', **kw)
        p = {spec.name: declare(self, spec, DEFAULTS[spec.name]) for spec in PARAMS}
        self.image_rate, self.scene_rate = float(p['image_rate']), float(p['scene_rate'])
        self.overlay_height = int(p['overlay_height'])
        self.imagine_period, self.imagine_seed = float(p['imagine_period']), int(p['imagine_seed'])
        self.imagine_size = (int(p['imagine_height']), int(p['imagine_width']))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.bad_messages = 0
        """Messages dropped as malformed, all topics."""
        self.sent: dict[str, int] = {t: 0 for t in fv.TOPICS}
        """Messages sent per channel (to subscribed clients)."""
        self._warn: dict[str, Throttle] = {}

        import foxglove
        from foxglove.channels import FrameTransformChannel, OdometryChannel, RawImageChannel, SceneUpdateChannel

        self.fox = foxglove.Context()
        ch = {}
        ch[fv.CAMERA] = RawImageChannel(fv.CAMERA, context=self.fox)
        ch[fv.SCENE] = SceneUpdateChannel(fv.SCENE, context=self.fox)
        ch[fv.TF] = FrameTransformChannel(fv.TF, context=self.fox)
        ch[fv.ODOM] = OdometryChannel(fv.ODOM, context=self.fox)
        self._status_fields = StepStatus.get_fields_and_field_types()
        ch[fv.STATUS] = foxglove.Channel(fv.STATUS, schema=fv.message_json_schema(self._status_fields, 'StepStatus'),
                                         context=self.fox)
        ch[fv.PLAN] = foxglove.Channel(fv.PLAN, schema=fv.PLAN_SCHEMA, context=self.fox)
        ch[fv.CMD] = foxglove.Channel(fv.CMD, schema=fv.CMD_SCHEMA, context=self.fox)
        ch[fv.IMAGINED] = RawImageChannel(fv.IMAGINED, context=self.fox)
        ch[fv.IMAGINED_REWARDS] = foxglove.Channel(fv.IMAGINED_REWARDS, schema=fv.REWARDS_SCHEMA, context=self.fox)
        self.channels = ch
        self._road_wanted = True      # set by a new /scene subscriber (server thread): send the road again
        self.server = foxglove.start_server(name='imagine-to-drive', host=HOST, port=int(p['port']),
                                            context=self.fox, server_listener=_Listener(self))
        self.port = int(self.server.port)

        # state of the graph, from its messages
        self.scenario = ''
        self.road = None
        self.episode = -1
        self.poses: dict[int, tuple[float, float, float]] = {}
        self.pose: tuple[int, float, float, float] | None = None     # (stamp, x, y, yaw) latest
        self.plan: tuple[int, np.ndarray] | None = None              # (stamp, base_link waypoints)
        self.traffic: tuple[int, np.ndarray] | None = None           # (stamp, map x, y, yaw)
        self.path = fv.DrivenPath()
        self.camera_k: tuple[float, ...] | None = None
        self._cam_cache: tuple[tuple, Any] | None = None
        self._next_image = self._next_scene = 0.0

        # Every topic is read only while a client watches a channel that needs it (_watch):
        # topic -> (type, callback, qos, the channels that need it). With no client the view reads nothing.
        C, S, I = fv.CAMERA, fv.SCENE, fv.IMAGINED
        self._lazy = {
            'sim/status': (StepStatus, self._guard('sim/status', self._on_status), SMALL_QOS, (fv.STATUS, S, C, I)),
            'odom': (Odometry, self._guard('odom', self._on_odom), SMALL_QOS, (S, fv.TF, fv.ODOM, C)),
            'plan': (PathMsg, self._guard('plan', self._on_plan), SMALL_QOS, (fv.PLAN, S, C, I)),
            'cmd': (TwistStamped, self._guard('cmd', self._on_cmd), SMALL_QOS, (fv.CMD,)),
            'camera/image_raw': (Image, self._guard('camera/image_raw', self._on_image), FRAME_QOS, (C, I)),
            'camera/camera_info': (CameraInfo, self._guard('camera/camera_info', self._on_info), FRAME_QOS, (C,)),
            'sim/traffic': (PoseArray, self._guard('sim/traffic', self._on_traffic), SMALL_QOS, (S,)),
        }
        self._lazy_subs: dict[str, Any] = {}

        # imagined futures
        self.steps = imagined.StepFrames(int(p['imagine_context_frames']))
        self.imagine_client = None      # made once /world_model/imagined is first watched
        self._imagine_in_flight: tuple[float, Any] | None = None   # (wall start, future)
        self._next_imagine = 0.0
        self._imagined_stamp = -1
        self.create_timer(WATCH_PERIOD, self._guard('watch', self._watch))
        self.get_logger().info(f'foxglove_view ready: ws://{HOST}:{self.port} (Foxglove app: open connection, '
                               f'Foxglove WebSocket; layout docs/foxglove/i2d_layout.json)')

    # ------------------------------------------------------------------------------ plumbing
    def _on_set_parameters(self, params):
        from rcl_interfaces.msg import SetParametersResult

        reason = validate_update(params, PARAMS)
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
        for q in params:
            if q.name in ('image_rate', 'scene_rate', 'imagine_period'):
                setattr(self, q.name, float(q.value))
            elif q.name == 'overlay_height':
                self.overlay_height = int(q.value)
            elif q.name == 'imagine_seed':
                self.imagine_seed = int(q.value)
        return SetParametersResult(successful=True)

    def _guard(self, topic: str, fn: Callable[[Any], None]) -> Callable[..., None]:
        """A callback that reports a malformed message (or any error it causes) and drops it."""
        gate = self._warn.setdefault(topic, Throttle(5.0))

        def cb(*args):
            try:
                fn(*args)
            except Exception as exc:   # a bad message must never stop the view
                self.bad_messages += 1
                if gate():
                    more = f' ({gate.suppressed} more)' if gate.suppressed else ''
                    self.get_logger().warning(f'dropped a message on {topic}: {type(exc).__name__}: {exc}{more}')
        return cb

    def watched(self, topic: str) -> bool:
        return self.channels[topic].has_sinks()

    def _log(self, topic: str, msg: Any) -> None:
        self.channels[topic].log(msg)
        self.sent[topic] += 1

    def _watch(self) -> None:
        """Follow what the clients watch: read the heavy topics only while needed; start an
        imagine request when one is due."""
        for topic, (kind, cb, qos, needs) in self._lazy.items():
            want = any(self.watched(c) for c in needs)
            sub = self._lazy_subs.get(topic)
            if want and sub is None:
                self._lazy_subs[topic] = self.create_subscription(kind, topic, cb, qos)
            elif not want and sub is not None:
                self.destroy_subscription(sub)
                del self._lazy_subs[topic]
        if self._road_wanted and self.scenario and self.watched(fv.SCENE):
            self._road_wanted = False
            if self.road is None:   # highway-env's road network of the scenario: ~1 s the first time
                from i2d_sim_bridge.topdown import RoadLines
                try:
                    self.road = RoadLines.from_scenario(self.scenario)
                except KeyError:
                    raise BadMessage(f'unknown scenario {self.scenario!r} in sim/status: no road in the scene') from None
            self._log(fv.SCENE, fv.road_update(self.road, self.pose[0] if self.pose else 0))
        self._maybe_imagine()

    # ------------------------------------------------------------------------------ topics
    def _on_status(self, msg: StepStatus) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        if msg.scenario != self.scenario:   # its road is built when /scene is watched (_watch)
            self.scenario = msg.scenario
            self.road = None
            self._road_wanted = True
        if msg.episode != self.episode:   # a new episode: its own path, plan, traffic and frames
            self.episode = msg.episode
            self.path.reset()
            self.steps.reset()
            self.plan = self.traffic = None
        self.steps.on_status(stamp, msg.step, msg.plan_due, msg.terminated or msg.truncated)
        if self.watched(fv.STATUS):
            self._log(fv.STATUS, fv.message_dict(msg, self._status_fields, stamp))

    def _on_odom(self, msg: Odometry) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        if not _finite(p.x, p.y, q.x, q.y, q.z, q.w):
            raise BadMessage('odom pose is not finite')
        yaw = quaternion_to_yaw(q)
        self.poses[stamp] = (p.x, p.y, yaw)
        while len(self.poses) > KEEP_POSES:
            del self.poses[min(self.poses)]
        self.pose = (stamp, p.x, p.y, yaw)
        self.path.add(p.x, p.y)
        if self.watched(fv.TF):
            self._log(fv.TF, fv.frame_transform(stamp, p.x, p.y, yaw))
        if self.watched(fv.ODOM):
            t = msg.twist.twist
            self._log(fv.ODOM, fv.odometry(stamp, p.x, p.y, yaw, (t.linear.x, t.linear.y, t.linear.z),
                                           (t.angular.x, t.angular.y, t.angular.z)))
        now = time.monotonic()
        if self.watched(fv.SCENE) and now >= self._next_scene:
            self._next_scene = now + 1.0 / self.scene_rate
            plan_map = None
            if self.plan is not None:
                plan_map = fv.to_map(np.vstack([[0.0, 0.0], self.plan[1]]),
                                     self.poses.get(self.plan[0], (p.x, p.y, yaw)))
            traffic = self.traffic[1] if self.traffic is not None else np.zeros((0, 3))
            self._log(fv.SCENE, fv.traffic_update(stamp, (p.x, p.y, yaw), traffic, plan_map,
                                                  self.path.points((p.x, p.y))))

    def _on_plan(self, msg: PathMsg) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        wp = path_waypoints(msg)
        self.plan = (stamp, wp)
        self.steps.on_plan(stamp, msg)
        if self.watched(fv.PLAN):
            self._log(fv.PLAN, fv.plan_dict(wp, stamp))

    def _on_cmd(self, msg: TwistStamped) -> None:
        if self.watched(fv.CMD):
            self._log(fv.CMD, {'stamp': stamp_to_ns(msg.header.stamp) * 1e-9,
                               'speed': _json_float(msg.twist.linear.x), 'yaw_rate': _json_float(msg.twist.angular.z)})

    def _on_traffic(self, msg: PoseArray) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        pose = self.poses.get(stamp) or (self.pose[1:] if self.pose else None)
        if pose is None:
            return
        rel = np.array([[q.position.x, q.position.y, quaternion_to_yaw(q.orientation)] for q in msg.poses],
                       dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(rel)):
            raise BadMessage('traffic poses are not finite')
        xy = fv.to_map(rel[:, :2], pose)
        self.traffic = (stamp, np.c_[xy, rel[:, 2] + pose[2]])

    def _on_info(self, msg: CameraInfo) -> None:
        k = tuple(float(v) for v in msg.k)
        if len(k) != 9 or not _finite(*k):
            raise BadMessage('camera_info K is not 9 finite numbers')
        self.camera_k = k

    def _on_image(self, msg: Image) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        need_imagine = self.imagine_period > 0 and self.watched(fv.IMAGINED)
        now = time.monotonic()
        need_picture = self.watched(fv.CAMERA) and now >= self._next_image
        if not (need_imagine or need_picture):
            return
        frame = image_to_numpy(msg, 'rgb8')      # ImageFormatError names what is wrong
        if need_imagine:
            self.steps.on_frame(stamp, (msg.header, frame))
        if need_picture:
            self._next_image = now + 1.0 / self.image_rate
            self._log(fv.CAMERA, fv.raw_image(self._overlay(frame, stamp), stamp))

    def _overlay(self, frame: np.ndarray, stamp: int) -> np.ndarray:
        """The frame with the plan in effect, carried from its own tick's base_link to this frame's."""
        from i2d_sim_bridge.plan_overlay import camera_for, draw_plan, overlay_scale

        h, w = frame.shape[:2]
        key = (h, w, self.camera_k)
        if self._cam_cache is None or self._cam_cache[0] != key:
            self._cam_cache = (key, camera_for(h, w, self.camera_k))
        wp = None
        if self.plan is not None and self.plan[0] <= stamp:
            wp = self.plan[1]
            at_plan, at_frame = self.poses.get(self.plan[0]), self.poses.get(stamp)
            if at_plan is not None and at_frame is not None and at_plan != at_frame:
                wp = _to_base_link(fv.to_map(wp, at_plan), at_frame)
        label = f'ep {self.episode} t {stamp * 1e-9:.2f} s'
        return np.asarray(draw_plan(frame, wp, self._cam_cache[1], overlay_scale(h, self.overlay_height), label))

    # ------------------------------------------------------------------------------ imagination
    def _maybe_imagine(self) -> None:
        if self.imagine_period <= 0 or not self.watched(fv.IMAGINED):
            return
        now = time.monotonic()
        if self.imagine_client is None:
            from i2d_interfaces.srv import ImagineFutures
            self._imagine_type = ImagineFutures
            self.imagine_client = self.create_client(ImagineFutures, IMAGINE_SERVICE)
        if self._imagine_in_flight is not None:
            t0, fut = self._imagine_in_flight
            if now - t0 < IMAGINE_TIMEOUT:
                return
            self.imagine_client.remove_pending_request(fut)   # the world model went away: ask again later
            self._imagine_in_flight = None
            raise BadMessage(f'{IMAGINE_SERVICE} did not answer within {IMAGINE_TIMEOUT:.0f} s')
        if now < self._next_imagine or not self.imagine_client.service_is_ready():
            return
        steps = [s for s in self.steps.steps() if s.frame is not None]
        if len(steps) < self.steps.keep or steps[-1].plan is None or steps[-1].stamp == self._imagined_stamp:
            return
        cur = steps[-1]
        ctx = [numpy_to_image(imagined.resize(f, self.imagine_size), 'rgb8', hdr) for hdr, f in (s.frame for s in steps)]
        req = self._imagine_type.Request(context=ctx, trajectory=cur.plan, seed=self.imagine_seed)
        self._imagined_stamp = cur.stamp
        fut = self.imagine_client.call_async(req)
        self._imagine_in_flight = (now, fut)
        fut.add_done_callback(self._guard(IMAGINE_SERVICE, lambda f: self._on_imagined(f, cur, now)))

    def _on_imagined(self, fut, cur, t0: float) -> None:
        if self._imagine_in_flight is None or self._imagine_in_flight[1] is not fut:
            return   # given up on (IMAGINE_TIMEOUT)
        self._imagine_in_flight = None
        self._next_imagine = time.monotonic() + self.imagine_period
        resp = fut.result()
        if not resp.success:
            raise BadMessage(f'the world model refused: {resp.message}')
        frames = [image_to_numpy(m, 'rgb8') for m in resp.frames]
        current = imagined.resize(cur.frame[1], self.imagine_size)
        self._log(fv.IMAGINED, fv.raw_image(fv.strip([current] + frames), cur.stamp, 'imagined'))
        rewards = [float(r) for r in resp.rewards]
        self._log(fv.IMAGINED_REWARDS, {'stamp': cur.stamp * 1e-9, 'rewards': rewards, 'sum': float(sum(rewards)),
                                        'seconds': round(time.monotonic() - t0, 3)})

    def destroy_node(self) -> None:
        try:
            self.server.stop()
        finally:
            super().destroy_node()


class _Listener(ServerListener):
    """foxglove-sdk's server callbacks (its server thread): a new /scene subscriber gets the road;
    the others are the protocol's defaults (nothing)."""

    def __init__(self, node: FoxgloveViewNode):
        self.node = node

    def on_subscribe(self, client, channel) -> None:  # noqa: ARG002
        if channel.topic == fv.SCENE:
            self.node._road_wanted = True


def _json_float(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _to_base_link(points_map: np.ndarray, pose) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = np.asarray(points_map, dtype=np.float64) - np.array([pose[0], pose[1]])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def main(args=None) -> int:
    return spin_node(FoxgloveViewNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
