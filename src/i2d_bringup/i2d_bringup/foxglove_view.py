"""The live view's ROS-free core: what the ``foxglove_view`` node sends the Foxglove app.

Plain values in (numpy arrays, dicts, the scenario's :class:`~i2d_sim_bridge.topdown.RoadLines`),
foxglove-sdk messages out, so the node (``foxglove_view_node``) only converts ROS messages and
gates on rates and subscribers. The channels (topic, schema):

========================== ======================= ===========================================================
``/camera/plan``           foxglove.RawImage       the camera frame, enlarged, with the plan in effect drawn on it
                                                   (:func:`i2d_sim_bridge.plan_overlay.draw_plan`)
``/scene``                 foxglove.SceneUpdate    top-down, frame ``map``: road surface, edges and lane lines
                                                   (entity ``road``, sent once per scenario and to each new
                                                   subscriber), the ego and traffic boxes, the plan, the path
                                                   driven this episode
``/tf``                    foxglove.FrameTransform ``map`` -> ``base_link`` from odom (the 3D panel follows it)
``/odom``                  foxglove.Odometry       the ego's pose and twist
``/sim/status``            JSON (with a schema)    every StepStatus field, reward terms included; ``stamp`` in s
``/plan``                  JSON                    the plan's waypoints and its dY per step
``/cmd``                   JSON                    the follower's speed and yaw rate
``/world_model/imagined``  foxglove.RawImage       the imagined futures of the current plan as a strip: the
                                                   current frame, then the H imagined frames
``/world_model/rewards``   JSON                    the world model's predicted rewards of that strip
========================== ======================= ===========================================================

Every message's own timestamp is the simulation stamp of the tick it shows, so the 3D panel
pairs the scene with the transform of the same tick.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

CAMERA = '/camera/plan'
SCENE = '/scene'
TF = '/tf'
ODOM = '/odom'
STATUS = '/sim/status'
PLAN = '/plan'
CMD = '/cmd'
IMAGINED = '/world_model/imagined'
IMAGINED_REWARDS = '/world_model/rewards'
TOPICS = (CAMERA, SCENE, TF, ODOM, STATUS, PLAN, CMD, IMAGINED, IMAGINED_REWARDS)
"""Every channel the view advertises."""

EGO_SIZE = (5.0, 2.0)
"""(length, width) of the ego and of the traffic boxes (m): highway-env's Vehicle, which every car
of the simulator is; ``sim/traffic`` carries poses only."""
CAR_HEIGHT = 1.5

_ROAD = (0.55, 0.55, 0.55, 1.0)
_EDGE = (0.12, 0.12, 0.12, 1.0)
_LANE = (1.0, 1.0, 1.0, 1.0)
_EGO = (0.12, 0.47, 0.71, 0.9)
_TRAFFIC = (0.84, 0.15, 0.16, 0.8)
_PLAN = (1.0, 0.16, 0.78, 1.0)
_PATH = (0.17, 0.63, 0.17, 1.0)


def timestamp(ns: int):
    from foxglove.messages import Timestamp

    ns = max(0, int(ns))
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _color(rgba):
    from foxglove.messages import Color

    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _points(xy: np.ndarray, z: float = 0.0) -> list:
    from foxglove.messages import Point3

    return [Point3(x=float(x), y=float(y), z=z) for x, y in np.asarray(xy, dtype=np.float64).reshape(-1, 2)]


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0):
    from foxglove.messages import Pose, Quaternion, Vector3

    return Pose(position=Vector3(x=float(x), y=float(y), z=float(z)),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def raw_image(frame: np.ndarray, stamp_ns: int, frame_id: str = 'camera'):
    """(h, w, 3) uint8 -> foxglove.RawImage (rgb8)."""
    from foxglove.messages import RawImage

    img = np.ascontiguousarray(np.asarray(frame, dtype=np.uint8))
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f'expected an (h, w, 3) frame, got {img.shape}')
    h, w = img.shape[:2]
    return RawImage(timestamp=timestamp(stamp_ns), frame_id=frame_id, width=w, height=h, encoding='rgb8',
                    step=3 * w, data=img.tobytes())


def road_entity(road: Any, stamp_ns: int = 0, frame_id: str = 'map'):
    """The scenario's road (a :class:`~i2d_sim_bridge.topdown.RoadLines`) as one SceneEntity ``road``:
    each lane's surface as triangles, the edges as lines, the lane lines dashed (every other 2 m
    sample segment)."""
    from foxglove.messages import LinePrimitive, LinePrimitiveLineType, SceneEntity, TriangleListPrimitive

    tris = []
    for poly in road.surfaces:
        p = np.asarray(poly, dtype=np.float64)
        k = len(p) // 2
        left, right = p[:k], p[k:][::-1]
        for i in range(k - 1):
            tris += [left[i], right[i], left[i + 1], left[i + 1], right[i], right[i + 1]]
    triangles = [TriangleListPrimitive(points=_points(np.array(tris), -0.02), color=_color(_ROAD))] if tris else []
    lines = [LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.25, points=_points(line),
                           color=_color(_EDGE)) for line in road.continuous]
    for line in road.striped:
        p = np.asarray(line, dtype=np.float64)
        seg = [q for i in range(0, len(p) - 1, 2) for q in (p[i], p[i + 1])]
        if seg:
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.15,
                                       points=_points(np.array(seg)), color=_color(_LANE)))
    return SceneEntity(timestamp=timestamp(stamp_ns), frame_id=frame_id, id='road', triangles=triangles, lines=lines)


def road_update(road: Any, stamp_ns: int = 0):
    from foxglove.messages import SceneUpdate

    return SceneUpdate(entities=[road_entity(road, stamp_ns)])


def _box(x: float, y: float, yaw: float, rgba, size=EGO_SIZE):
    from foxglove.messages import CubePrimitive, Vector3

    return CubePrimitive(pose=_pose(x, y, CAR_HEIGHT / 2, yaw), size=Vector3(x=size[0], y=size[1], z=CAR_HEIGHT),
                         color=_color(rgba))


def traffic_update(stamp_ns: int, ego: Sequence[float] | None, traffic: np.ndarray | None = None,
                   plan: np.ndarray | None = None, path: np.ndarray | None = None, frame_id: str = 'map'):
    """The moving part of the scene, in ``map``: entities ``ego`` (box), ``traffic`` (one box per
    car, (N, 3) x, y, yaw), ``plan`` ((H, 2) waypoints from the ego's position, a line with a
    sphere-less point list) and ``path`` ((K, 2) driven this episode). Those given None are left
    as they were."""
    from foxglove.messages import LinePrimitive, LinePrimitiveLineType, SceneEntity, SceneUpdate

    ts = timestamp(stamp_ns)
    ents = []
    if ego is not None:
        ents.append(SceneEntity(timestamp=ts, frame_id=frame_id, id='ego',
                                cubes=[_box(ego[0], ego[1], ego[2], _EGO)]))
    if traffic is not None:
        t = np.asarray(traffic, dtype=np.float64).reshape(-1, 3)
        ents.append(SceneEntity(timestamp=ts, frame_id=frame_id, id='traffic',
                                cubes=[_box(x, y, yaw, _TRAFFIC) for x, y, yaw in t]))
    if plan is not None:
        p = np.asarray(plan, dtype=np.float64).reshape(-1, 2)
        ents.append(SceneEntity(timestamp=ts, frame_id=frame_id, id='plan', lines=[
            LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.3, points=_points(p, 0.05),
                          color=_color(_PLAN))] if len(p) > 1 else []))
    if path is not None:
        p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        ents.append(SceneEntity(timestamp=ts, frame_id=frame_id, id='path', lines=[
            LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.2, points=_points(p, 0.03),
                          color=_color(_PATH))] if len(p) > 1 else []))
    return SceneUpdate(entities=ents)


def frame_transform(stamp_ns: int, x: float, y: float, yaw: float, parent: str = 'map', child: str = 'base_link'):
    from foxglove.messages import FrameTransform, Quaternion, Vector3

    return FrameTransform(timestamp=timestamp(stamp_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=float(x), y=float(y), z=0.0),
                          rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def odometry(stamp_ns: int, x: float, y: float, yaw: float, v: Sequence[float], w: Sequence[float],
             parent: str = 'map', child: str = 'base_link'):
    from foxglove.messages import Odometry, Vector3

    return Odometry(timestamp=timestamp(stamp_ns), frame_id=parent, body_frame_id=child, pose=_pose(x, y, 0.0, yaw),
                    linear_velocity=Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2])),
                    angular_velocity=Vector3(x=float(w[0]), y=float(w[1]), z=float(w[2])))


def to_map(points: np.ndarray, pose: Sequence[float]) -> np.ndarray:
    """(N, 2) base_link points at ``pose`` (x, y, yaw in map) -> (N, 2) map points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.stack([pose[0] + c * p[:, 0] - s * p[:, 1], pose[1] + s * p[:, 0] + c * p[:, 1]], axis=1)


def strip(frames: Sequence[np.ndarray], scale: int = 2, gap: int = 2, first_gap: int = 6) -> np.ndarray:
    """Frames side by side (the first, the current frame, set ``first_gap`` px apart from the
    imagined ones), each enlarged ``scale`` times -> one (h, W, 3) uint8 picture."""
    tiles = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not tiles:
        raise ValueError('strip: no frames')
    h = tiles[0].shape[0]
    parts = []
    for i, t in enumerate(tiles):
        if t.shape[0] != h:
            raise ValueError(f'strip: frames of different heights ({t.shape[0]} and {h})')
        if i:
            parts.append(np.full((h, first_gap if i == 1 else gap, 3), 255, np.uint8))
        parts.append(t)
    out = np.concatenate(parts, axis=1)
    return out.repeat(scale, 0).repeat(scale, 1) if scale > 1 else out


# --------------------------------------------------------------------------------- JSON channels
_JSON_TYPES = {'string': 'string', 'boolean': 'boolean', 'float': 'number', 'double': 'number',
               'int8': 'integer', 'uint8': 'integer', 'int16': 'integer', 'uint16': 'integer',
               'int32': 'integer', 'uint32': 'integer', 'int64': 'integer', 'uint64': 'integer',
               'octet': 'integer'}


def message_json_schema(fields: Mapping[str, str], title: str) -> dict[str, Any]:
    """A JSON schema for a flat ROS message's ``get_fields_and_field_types()``: each scalar field
    under its name, the header replaced by ``stamp`` (s of simulation time)."""
    props: dict[str, Any] = {'stamp': {'type': 'number', 'description': 'simulation time of the message (s)'}}
    for name, kind in fields.items():
        if kind in _JSON_TYPES:
            props[name] = {'type': _JSON_TYPES[kind]}
    return {'title': title, 'type': 'object', 'properties': props}


def message_dict(msg: Any, fields: Mapping[str, str], stamp_ns: int) -> dict[str, Any]:
    """The scalar fields of a flat ROS message (non-finite floats as None: JSON has no NaN)."""
    out: dict[str, Any] = {'stamp': stamp_ns * 1e-9}
    for name, kind in fields.items():
        if kind not in _JSON_TYPES:
            continue
        v = getattr(msg, name)
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[name] = v
    return out


PLAN_SCHEMA = {'title': 'plan', 'type': 'object', 'properties': {
    'stamp': {'type': 'number'}, 'x': {'type': 'array', 'items': {'type': 'number'}},
    'y': {'type': 'array', 'items': {'type': 'number'}}, 'dy': {'type': 'array', 'items': {'type': 'number'}},
    'dy0': {'type': 'number', 'description': 'the first dY: the action in effect (m)'}}}
CMD_SCHEMA = {'title': 'cmd', 'type': 'object', 'properties': {
    'stamp': {'type': 'number'}, 'speed': {'type': 'number', 'description': 'linear.x (m/s)'},
    'yaw_rate': {'type': 'number', 'description': 'angular.z (rad/s)'}}}
REWARDS_SCHEMA = {'title': 'imagined rewards', 'type': 'object', 'properties': {
    'stamp': {'type': 'number'}, 'rewards': {'type': 'array', 'items': {'type': 'number'}},
    'sum': {'type': 'number'}, 'seconds': {'type': 'number', 'description': 'wall time of the request'}}}


def plan_dict(waypoints: np.ndarray, stamp_ns: int) -> dict[str, Any]:
    wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    dy = np.diff(wp[:, 1], prepend=0.0)
    return {'stamp': stamp_ns * 1e-9, 'x': [round(float(v), 4) for v in wp[:, 0]],
            'y': [round(float(v), 4) for v in wp[:, 1]], 'dy': [round(float(v), 4) for v in dy],
            'dy0': float(dy[0]) if len(dy) else 0.0}


@dataclass
class DrivenPath:
    """The ego's path of the current episode, one point every ``spacing`` m at most ``limit`` points
    (the oldest half thinned out when full), for the scene's ``path`` entity."""

    spacing: float = 0.5
    limit: int = 2000

    def __post_init__(self):
        self._pts: list[tuple[float, float]] = []

    def reset(self) -> None:
        self._pts = []

    def add(self, x: float, y: float) -> None:
        if self._pts and math.hypot(x - self._pts[-1][0], y - self._pts[-1][1]) < self.spacing:
            return
        self._pts.append((float(x), float(y)))
        if len(self._pts) > self.limit:
            half = len(self._pts) // 2
            self._pts = self._pts[:half:2] + self._pts[half:]

    def points(self, now: tuple[float, float] | None = None) -> np.ndarray:
        pts = self._pts + ([now] if now is not None else [])
        return np.asarray(pts, dtype=np.float64).reshape(-1, 2)
