"""The live view (foxglove_view) through a real Foxglove WebSocket client.

A minimal publisher plays the graph's topics (16 x 16 frames, a 20 Hz tick) into the view node on
this test's ROS domain; a ``websockets`` client speaking the Foxglove WebSocket protocol (``foxglove.sdk.v1``, ex ``foxglove.websocket.v1``) connects to the
view's server on 127.0.0.1, reads ``serverInfo`` and ``advertise``, subscribes to every channel and
decodes the binary ``messageData`` frames it gets (protobuf channels with the schema the server
advertised, JSON channels as JSON). Malformed messages in between are counted and dropped.
"""
from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import math
import struct
import subprocess
import threading
import time

import numpy as np
import pytest

SUBPROTOCOLS = ('foxglove.sdk.v1', 'foxglove.websocket.v1')
"""The Foxglove protocol's names: foxglove-sdk 0.30's server speaks it as ``foxglove.sdk.v1`` (the
Foxglove app offers both; ``foxglove.websocket.v1`` is the name foxglove_bridge answers to)."""
SCENARIO = 'test_straight'
SIZE = 16


class FakeGraph:
    """Publishes one tick of the graph's topics per timer call (10 ticks per policy step), every
    fourth tick also a malformed image and a plan with NaN."""

    def __init__(self, ctx):
        from geometry_msgs.msg import Pose, PoseArray, PoseStamped, TwistStamped
        from nav_msgs.msg import Odometry, Path
        from rclpy.node import Node
        from sensor_msgs.msg import CameraInfo, Image
        from i2d_interfaces.msg import StepStatus

        self.types = dict(Pose=Pose, PoseArray=PoseArray, PoseStamped=PoseStamped, TwistStamped=TwistStamped,
                          Odometry=Odometry, Path=Path, CameraInfo=CameraInfo, Image=Image, StepStatus=StepStatus)
        self.node = Node('fake_graph', context=ctx)
        n = self.node
        self.pubs = {t: n.create_publisher(k, t, 10) for t, k in [
            ('sim/status', StepStatus), ('odom', Odometry), ('plan', Path), ('cmd', TwistStamped),
            ('camera/image_raw', Image), ('camera/camera_info', CameraInfo), ('sim/traffic', PoseArray)]}
        self.tick = 0
        n.create_timer(0.05, self._tick)

    def _tick(self):
        from i2d_common.stamps import ns_to_stamp
        from i2d_common.image import numpy_to_image
        from std_msgs.msg import Header

        T = self.types
        k = self.tick
        self.tick += 1
        stamp = ns_to_stamp(k * 50_000_000)
        x = 0.1 * k
        odom = T['Odometry']()
        odom.header = Header(stamp=stamp, frame_id='map')
        odom.child_frame_id = 'base_link'
        odom.pose.pose.position.x, odom.pose.pose.orientation.w = x, 1.0
        odom.twist.twist.linear.x = 2.0
        self.pubs['odom'].publish(odom)
        if k % 10 == 0:
            traffic = T['PoseArray']()
            traffic.header = Header(stamp=stamp, frame_id='base_link')
            car = T['Pose']()
            car.position.x, car.position.y, car.orientation.w = 12.0, 3.5, 1.0
            traffic.poses = [car]
            self.pubs['sim/traffic'].publish(traffic)
        st = T['StepStatus'](scenario=SCENARIO, episode=1, step=k, plan_due=k % 10 == 0, reward=1.0,
                             reward_progress=0.1, reward_alive=1.0, route_completion=min(1.0, k / 1000))
        st.header = Header(stamp=stamp)
        self.pubs['sim/status'].publish(st)
        if k % 10 == 0:
            path = T['Path']()
            path.header = Header(stamp=stamp, frame_id='base_link')
            for i in range(1, 10):
                ps = T['PoseStamped']()
                ps.pose.position.x, ps.pose.position.y, ps.pose.orientation.w = float(i), 0.1 * i, 1.0
                path.poses.append(ps)
            self.pubs['plan'].publish(path)
        cmd = T['TwistStamped']()
        cmd.header = Header(stamp=stamp)
        cmd.twist.linear.x = 2.0
        self.pubs['cmd'].publish(cmd)
        frame = np.zeros((SIZE, SIZE, 3), np.uint8)
        frame[SIZE // 2:] = (90, 90, 90)
        self.pubs['camera/image_raw'].publish(numpy_to_image(frame, 'rgb8', Header(stamp=stamp, frame_id='camera')))
        info = T['CameraInfo'](width=SIZE, height=SIZE)
        info.header = Header(stamp=stamp, frame_id='camera')
        info.k = [8.0, 0.0, 7.5, 0.0, 8.0, 7.5, 0.0, 0.0, 1.0]
        self.pubs['camera/camera_info'].publish(info)
        if k % 4 == 3:   # malformed: a buffer shorter than its size says, a plan with NaN
            bad = T['Image'](height=SIZE, width=SIZE, encoding='rgb8', step=3 * SIZE, data=bytes(10))
            bad.header = Header(stamp=stamp, frame_id='camera')
            self.pubs['camera/image_raw'].publish(bad)
            nan = T['Path']()
            nan.header = Header(stamp=stamp, frame_id='base_link')
            ps = T['PoseStamped']()
            ps.pose.position.x = math.nan
            nan.poses = [ps]
            self.pubs['plan'].publish(nan)


@contextlib.contextmanager
def running_view(ctx, *extra_nodes, **params):
    """The view node (port 0, fast rates, 32 px pictures, ``params``) and the fake graph, spun in a
    thread with ``extra_nodes``; yields the view node."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from i2d_bringup.foxglove_view_node import FoxgloveViewNode

    values = dict(port=0, image_rate=100.0, scene_rate=100.0, overlay_height=32, **params)
    node = FoxgloveViewNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    graph = FakeGraph(ctx)
    nodes = [node, graph.node, *extra_nodes]
    ex = SingleThreadedExecutor(context=ctx)
    for n in nodes:
        ex.add_node(n)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.02)
    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        yield node
    finally:
        stop.set()
        thread.join(5)
        for n in nodes:
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()


@pytest.fixture
def view(ros_context):
    with running_view(ros_context) as node:
        yield node


def protobuf_class(channel: dict):
    """The message class of a protobuf channel, from the FileDescriptorSet it advertised."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel['schema']))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel['schemaName']))


async def watch(port: int, seconds: float, need: set[str], only: set[str] | None = None,
                probe=None, done=None) -> tuple[dict, list, dict[str, list]]:
    """Connect, read serverInfo and advertise, subscribe to every channel (or those in ``only``),
    collect messages per topic until each topic of ``need`` has sent one and ``done(got, channels)``
    holds (or ``seconds`` pass); then call ``probe()``, still connected."""
    from websockets.asyncio.client import connect

    async with connect(f'ws://127.0.0.1:{port}', subprotocols=list(SUBPROTOCOLS), max_size=None,
                       close_timeout=1.0) as ws:   # the server may leave the closing handshake unanswered
        assert ws.subprotocol in SUBPROTOCOLS
        info = json.loads(await asyncio.wait_for(ws.recv(), 5))
        assert info['op'] == 'serverInfo', info
        channels = []
        while not channels:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
            if msg['op'] == 'advertise':
                channels = msg['channels']
        by_sub = {i + 1: ch for i, ch in enumerate(c for c in channels if only is None or c['topic'] in only)}
        await ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': sid, 'channelId': ch['id']} for sid, ch in by_sub.items()]}))
        got: dict[str, list] = {}
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if need <= set(got) and (done is None or done(got, channels)):
                break
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.05, deadline - time.monotonic()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, str):
                continue
            assert frame[0] == 0x01, f'opcode {frame[0]}'   # messageData
            sid, log_time = struct.unpack_from('<IQ', frame, 1)
            assert sid in by_sub and log_time > 0
            got.setdefault(by_sub[sid]['topic'], []).append(frame[13:])
        if probe is not None:
            probe()
        return info, channels, got


def test_a_foxglove_client_lists_subscribes_and_receives_the_graph(view):
    from i2d_bringup import foxglove_view as fv

    need = {fv.CAMERA, fv.SCENE, fv.TF, fv.ODOM, fv.STATUS, fv.PLAN, fv.CMD}
    seen: dict[str, object] = {'ids': set(), 'n': 0}

    def scene_complete(got, channels):   # every entity, the plan's included (a plan every 0.5 s)
        scenes = got.get(fv.SCENE, [])
        if 'cls' not in seen:
            seen['cls'] = protobuf_class(next(c for c in channels if c['topic'] == fv.SCENE))
        for p in scenes[seen['n']:]:
            seen['ids'] |= {e.id for e in seen['cls'].FromString(p).entities}
        seen['n'] = len(scenes)
        return {'road', 'ego', 'traffic', 'plan', 'path'} <= seen['ids']

    info, channels, got = asyncio.run(watch(view.port, 30.0, need, done=scene_complete))
    assert info['name'] == 'imagine-to-drive'
    by_topic = {c['topic']: c for c in channels}
    assert set(fv.TOPICS) <= set(by_topic)
    assert by_topic[fv.CAMERA]['schemaName'] == 'foxglove.RawImage'
    assert by_topic[fv.SCENE]['schemaName'] == 'foxglove.SceneUpdate'
    assert by_topic[fv.ODOM]['schemaName'] == 'foxglove.Odometry'
    assert by_topic[fv.STATUS]['encoding'] == 'json'
    assert 'reward_progress' in json.loads(by_topic[fv.STATUS]['schema'])['properties']
    assert need <= set(got), f'no message on {sorted(need - set(got))}'

    image = protobuf_class(by_topic[fv.CAMERA])
    for payload in got[fv.CAMERA]:
        img = image.FromString(payload)
        assert img.encoding == 'rgb8' and img.width == img.height == 2 * SIZE   # overlay_height 32
        assert img.step == 3 * img.width and len(img.data) == img.step * img.height
    scene = protobuf_class(by_topic[fv.SCENE])
    ids = {e.id for p in got[fv.SCENE] for e in scene.FromString(p).entities}
    assert {'road', 'ego', 'traffic', 'plan', 'path'} <= ids, ids
    road = next(e for p in got[fv.SCENE] for e in scene.FromString(p).entities if e.id == 'road')
    assert road.frame_id == 'map' and road.lines and road.triangles
    odom = protobuf_class(by_topic[fv.ODOM]).FromString(got[fv.ODOM][-1])
    assert odom.frame_id == 'map' and odom.body_frame_id == 'base_link' and odom.linear_velocity.x == 2.0
    status = json.loads(got[fv.STATUS][-1])
    assert status['scenario'] == SCENARIO and status['reward_alive'] == 1.0 and status['stamp'] >= 0
    plan = json.loads(got[fv.PLAN][-1])
    assert len(plan['dy']) == 9 and plan['dy0'] == pytest.approx(0.1)

    # the malformed messages were reported and dropped; the view went on serving
    assert view.bad_messages > 0
    assert view.sent[fv.CAMERA] >= len(got[fv.CAMERA])


def test_heavy_topics_are_read_only_while_watched(view):
    from i2d_bringup import foxglove_view as fv

    time.sleep(0.6)   # a few watch periods with no client
    assert view._lazy_subs == {} and view.sent[fv.CAMERA] == 0
    lazy_while_plotting = []

    def plotting():   # a client on the small channels only, for a few watch periods
        time.sleep(0.6)
        lazy_while_plotting.append(sorted(view._lazy_subs))
    asyncio.run(watch(view.port, 10.0, {fv.STATUS, fv.ODOM}, only={fv.STATUS, fv.ODOM}, probe=plotting))
    assert lazy_while_plotting == [['odom', 'sim/status']] and view.sent[fv.CAMERA] == 0
    lazy_while_watching = []
    asyncio.run(watch(view.port, 10.0, {fv.CAMERA}, only={fv.CAMERA},
                      probe=lambda: lazy_while_watching.append(sorted(view._lazy_subs))))
    assert lazy_while_watching == [['camera/camera_info', 'camera/image_raw', 'odom', 'plan', 'sim/status']]
    assert view.sent[fv.CAMERA] > 0
    deadline = time.monotonic() + 3.0   # the client left: the camera is no longer read
    while view._lazy_subs and time.monotonic() < deadline:
        time.sleep(0.05)
    assert view._lazy_subs == {}


def test_the_shipped_layout_is_generated_and_names_served_channels():
    import re
    from pathlib import Path

    from i2d_bringup import foxglove_view as fv
    from i2d_bringup.foxglove_layout import LAYOUT_FILE, layout_json

    repo = Path(__file__).resolve().parents[2]
    text = (repo / LAYOUT_FILE).read_text()
    assert text == layout_json(), 'regenerate: python -m i2d_bringup.foxglove_layout --write docs/foxglove/i2d_layout.json'
    named = set(re.findall(r'"(/[a-z_/]+)', text))
    assert named and named <= set(fv.TOPICS), named - set(fv.TOPICS)


def test_drive_video_writes_the_policy_steps_with_their_plans(ros_context, tmp_path):
    """``drive --video``'s recorder on the same fake graph: one picture per policy step, enlarged,
    written as an MP4 that OpenCV reads back."""
    import cv2
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from i2d_bringup.drive_client import QOS
    from i2d_bringup.episode_video import HEIGHT, EpisodeVideo
    from ros_helpers import spin_until

    node = Node('drive', context=ros_context)
    video = EpisodeVideo(node, QOS)
    graph = FakeGraph(ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(graph.node)
    try:
        assert spin_until(ex, lambda: len(video.steps.steps()) >= 3, timeout=20.0)
        out = video.write(tmp_path / 'episode-1.mp4')
    finally:
        ex.shutdown()
        node.destroy_node()
        graph.node.destroy_node()
    assert out is not None and out.exists()
    cap = cv2.VideoCapture(str(out))
    ok, frame = cap.read()
    assert ok and frame.shape == (HEIGHT, HEIGHT, 3)
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) >= 3


def test_imagined_futures_of_the_current_plan_as_a_strip(ros_context):
    """With a world model serving world_model/imagine (here a stand-in answering 3 frames), a client
    watching /world_model/imagined gets the current frame and the imagined ones side by side."""
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from i2d_bringup import foxglove_view as fv
    from i2d_interfaces.srv import ImagineFutures

    asked = []

    def imagine(req, resp):
        asked.append((len(req.context), req.context[-1].width, len(req.trajectory.poses)))
        resp.frames = [Image(height=SIZE, width=SIZE, encoding='rgb8', step=3 * SIZE, data=bytes([40 * k]) * (3 * SIZE * SIZE))
                       for k in range(3)]
        resp.rewards = [1.0, 0.5, 0.25]
        resp.success = True
        return resp

    wm = Node('diffdreamer', context=ros_context)
    wm.create_service(ImagineFutures, 'world_model/imagine', imagine)
    with running_view(ros_context, wm, imagine_period=0.1, imagine_context_frames=2, imagine_width=SIZE,
                      imagine_height=SIZE) as view:
        info, channels, got = asyncio.run(watch(view.port, 20.0, {fv.IMAGINED, fv.IMAGINED_REWARDS}))
    assert {fv.IMAGINED, fv.IMAGINED_REWARDS} <= set(got), sorted(got)
    assert asked and asked[0] == (2, SIZE, 9)
    by_topic = {c['topic']: c for c in channels}
    img = protobuf_class(by_topic[fv.IMAGINED]).FromString(got[fv.IMAGINED][-1])
    assert (img.height, img.width) == (2 * SIZE, 2 * (4 * SIZE + 6 + 2 + 2))   # the current frame + 3, scale 2
    rewards = json.loads(got[fv.IMAGINED_REWARDS][-1])
    assert rewards['rewards'] == [1.0, 0.5, 0.25] and rewards['sum'] == 1.75


def test_drive_view_starts_the_installed_node_beside_the_graph():
    from i2d_bringup.drive import parse_args, stack_specs
    from i2d_bringup.processes import executable_path

    specs = {s.name: s for s in stack_specs(parse_args(['--planner', 'rule', '--view', '--view-port', '8799']))}
    assert dict(specs['foxglove_view'].parameters) == {'port': 8799, 'imagine_period': 0.0}   # no world model
    assert executable_path('i2d_bringup', 'foxglove_view').exists()
    assert 'foxglove_view' not in {s.name for s in stack_specs(parse_args(['--planner', 'rule']))}


def test_a_client_watches_the_real_graph_driven_by_drive_view(tmp_path):
    """``drive --view`` on the real graph (bridge, rule planner, follower as processes): a Foxglove
    client gets the camera with its plan, the scene, odometry and the step status, then drive
    stops on SIGTERM with no process left."""
    import signal
    import socket

    from i2d_bringup import foxglove_view as fv
    from test_graph import start_drive

    with socket.socket() as s:   # a free port for the view
        s.bind(('127.0.0.1', 0))
        port = s.getsockname()[1]
    proc, lines = start_drive(tmp_path, '--mode', 'lockstep', '--view', '--view-port', str(port))
    try:
        need = {fv.CAMERA, fv.SCENE, fv.ODOM, fv.STATUS, fv.PLAN}
        deadline, got = time.monotonic() + 60, {}
        while time.monotonic() < deadline and not need <= set(got):
            try:   # the view's server comes up with its node, maybe after the graph connected
                _, channels, got = asyncio.run(watch(port, 30.0, need,
                                                     only={fv.CAMERA, fv.SCENE, fv.ODOM, fv.STATUS, fv.PLAN}))
            except OSError:
                time.sleep(1.0)
        assert need <= set(got), f'no message on {sorted(need - set(got))}'
        by_topic = {c['topic']: c for c in channels}
        img = protobuf_class(by_topic[fv.CAMERA]).FromString(got[fv.CAMERA][-1])
        assert img.encoding == 'rgb8' and len(img.data) == img.step * img.height > 0
        status = json.loads(got[fv.STATUS][-1])
        assert status['scenario'] == 'day_straight' and status['stamp'] >= 0
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 143, ''.join(lines) + out
    assert not subprocess.run(['pgrep', '-f', str(tmp_path)], capture_output=True, text=True).stdout.split()
