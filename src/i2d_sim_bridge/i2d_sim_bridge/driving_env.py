"""The driving environment: highway-env kinematics, slow traffic, a front camera, the paper reward.

One :meth:`DrivingEnv.step` is one simulator tick of ``dt`` = 0.05 s (20 Hz). The ego takes a
command (speed [m/s], yaw rate [rad/s], ROS sign: + = left) that is converted exactly for
highway-env's kinematic bicycle: acceleration = clip(k_v (speed_cmd - v), +-a_max) and the steering
angle whose slip angle beta = arctan(tan(delta) / 2) gives yaw rate = v sin(beta) / (L / 2). The
action dict goes straight to the ego's ``act()`` (highway-env's ``ContinuousAction`` is configured
with the same ranges, but its [-1, 1] mapping would round a zero acceleration off), so a speed
command equal to the current speed keeps the speed bit-exactly constant.

Frames: everything returned is in the ROS ``map`` frame (x along the road start, y left, yaw
counter-clockwise) or ``base_link`` (x forward, y left); highway-env's world is converted with
x = hx, y = -hy, yaw = -heading. Lateral quantities are + = left; lane 0 is the leftmost lane.

Episode: the ego starts at a seeded arc length and lane and must progress ``route_length`` m along
the road's centre line. It TERMINATES on a collision (``vehicle.crashed``) or when a corner of the
ego's body leaves the outer edges of the outermost lanes (changing lanes is fine); it TRUNCATES at
the route's end or the time limit. Same scenario, seed and commands give bit-identical frames and
states.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv

from .camera import CameraConfig, CameraRenderer, PinholeCamera, RenderConfig
from .reward import ZERO_TERMS, RewardConfig, RewardTerms, reward_terms
from .road import (ChainRoad, EgoVehicle, RoadGeometry, build_network, plan_traffic,
                   spawn_traffic, to_highway, wrap_angle)
from .scenarios import DEFAULT_SCENARIO, Scenario, get_scenario


@dataclass
class EnvConfig:
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    dt: float = 0.05
    """Tick length [s]; highway-env runs with simulation_frequency = policy_frequency = 1 / dt."""
    ticks_per_policy_step: int = 10
    """A plan is due every this many ticks (NOTES.md section 5: ~1 m of travel at 7 km/h)."""
    a_max: float = 3.0
    """Acceleration limit of the speed loop [m/s^2]."""
    k_v: float = 5.0
    """Speed loop gain [1/s]: acceleration = clip(k_v * (speed_cmd - speed), +-a_max)."""
    max_steering: float = math.pi / 4
    """Steering angle limit [rad] (highway-env's ContinuousAction default)."""
    max_speed: float = 10.0
    """Speed commands are clipped to [0, max_speed] [m/s]."""
    topdown_size: tuple[int, int] = (640, 240)
    """(width, height) of :meth:`DrivingEnv.render_topdown` [px]."""
    topdown_scaling: float = 5.0
    """Pixels per metre of the top-down view."""


@dataclass
class EgoState:
    """The ego in the ``map`` frame."""

    x: float
    y: float
    yaw: float
    speed: float
    """[m/s]"""
    yaw_rate: float
    """Yaw rate of the last tick [rad/s], + = left (0 at reset)."""
    steering: float
    """Front wheel angle in effect [rad], + = left."""


@dataclass
class TickStatus:
    scenario: str
    step: int
    """Ticks since reset."""
    plan_due: bool
    """step % ticks_per_policy_step == 0 and the episode has not ended."""
    reward: float
    """Reward of the transition that led here (0 at reset)."""
    reward_progress: float
    reward_collision: float
    reward_lateral: float
    reward_alive: float
    episode_return: float
    collision: bool
    off_road: bool
    infractions: int
    """Collisions plus off-road events this episode."""
    route_completion: float
    """Progress along the road's centre line / route_length, in [0, 1]."""
    distance_driven: float
    """Path length driven [m]."""
    lane_offset: float
    """Lateral offset from the current lane's centre [m], + = left."""
    heading_error: float
    """Ego yaw minus road yaw [rad], + = pointing left of the road."""
    lane_index: int
    """Current lane, 0 = leftmost."""
    lane_count: int
    lane_width: float
    speed: float
    terminated: bool
    truncated: bool
    end_reason: str
    """'', 'collision', 'off_road', 'route_complete' or 'time_limit'."""


def steering_for_yaw_rate(yaw_rate: float, speed: float, length: float,
                          max_steering: float) -> float:
    """Steering angle [rad] (+ = left) that turns highway-env's kinematic bicycle at ``yaw_rate``.

    highway-env: beta = arctan(tan(delta) / 2), yaw rate = v sin(beta) / (length / 2). Clipped to
    +-max_steering; 0 when the car stands still.
    """
    if abs(speed) < 1e-9:
        return 0.0
    sin_max = math.sin(math.atan(0.5 * math.tan(max_steering)))
    sin_beta = min(max(yaw_rate * 0.5 * length / speed, -sin_max), sin_max)
    delta = math.atan(2.0 * math.tan(math.asin(sin_beta)))
    return min(max(delta, -max_steering), max_steering)


class _HighwayScene(AbstractEnv):
    """highway-env's AbstractEnv holding the road and vehicles; ``_reset`` calls ``builder``.

    DrivingEnv never calls its ``step`` (it steps the road itself); it is kept for highway-env's
    viewer (``render``) and configuration. The observation is an empty AttributesObservation,
    which costs nothing.
    """

    def __init__(self, config: dict, builder):
        self._builder = builder
        super().__init__(config, render_mode='rgb_array')

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({'observation': {'type': 'AttributesObservation', 'attributes': []},
                    'neighbour_vehicles_connected_lanes': True})
        return cfg

    def _reset(self) -> None:
        self._builder(self)

    def _reward(self, action) -> float:
        return 0.0

    def _is_terminated(self) -> bool:
        return False

    def _is_truncated(self) -> bool:
        return False


class DrivingEnv:
    """A gymnasium-style driving environment (reset/step) with the paper's reward and metrics."""

    def __init__(self, config: EnvConfig | None = None,
                 scenario: str | Scenario = DEFAULT_SCENARIO):
        self.config = cfg = config or EnvConfig()
        hz = 1.0 / cfg.dt
        if abs(hz - round(hz)) > 1e-9 or cfg.dt <= 0:
            raise ValueError(f'dt must be 1/N s for an integer N, got {cfg.dt}')
        if abs(cfg.reward.dt - cfg.dt) > 1e-12:
            raise ValueError(f'reward.dt ({cfg.reward.dt}) must equal dt ({cfg.dt})')
        if cfg.ticks_per_policy_step < 1:
            raise ValueError('ticks_per_policy_step must be >= 1')
        self._hz = int(round(hz))
        self.camera = PinholeCamera(cfg.camera)
        self._scenario = self._resolve(scenario)
        self._geom = RoadGeometry.from_scenario(self._scenario)
        self.renderer = CameraRenderer(self.camera, self._scenario.appearance, self._geom,
                                       cfg.render)
        self._scene: _HighwayScene | None = None
        self._ended = True
        self.reset(self._scenario, seed=0)

    # -- properties -------------------------------------------------------------------------------
    @property
    def scenario(self) -> Scenario:
        return self._scenario

    @property
    def road_geometry(self) -> RoadGeometry:
        return self._geom

    @property
    def time(self) -> float:
        """Simulation time since reset [s]."""
        return self._step * self.config.dt

    @property
    def step_count(self) -> int:
        return self._step

    @property
    def ended(self) -> bool:
        return self._ended

    @property
    def ego(self) -> EgoState:
        v = self._scene.vehicle
        return EgoState(x=float(v.position[0]), y=float(-v.position[1]),
                        yaw=float(wrap_angle(-v.heading)), speed=float(v.speed),
                        yaw_rate=self._yaw_rate, steering=float(-v.action['steering']))

    @property
    def highway_env(self) -> AbstractEnv:
        """The underlying highway-env environment (road, vehicles, viewer)."""
        return self._scene

    # -- episode ----------------------------------------------------------------------------------
    @staticmethod
    def _resolve(scenario: str | Scenario) -> Scenario:
        return scenario if isinstance(scenario, Scenario) else get_scenario(scenario)

    def reset(self, scenario: str | Scenario | None = None,
              seed: int = 0) -> tuple[np.ndarray, TickStatus]:
        """Start an episode (on another scenario if given); returns the first frame and status."""
        if scenario is not None:
            new = self._resolve(scenario)
            if new != self._scenario:
                self._scenario = new
                self._geom = RoadGeometry.from_scenario(new)
                self.renderer.set_appearance(new.appearance)
                self.renderer.set_road(self._geom)
        sc, geom = self._scenario, self._geom
        rng = np.random.default_rng(seed)
        self._s_start = float(rng.uniform(*sc.spawn_range))
        self._ego_lane = int(sc.ego_lane if sc.ego_lane is not None else rng.integers(sc.lanes))
        self._traffic_plan = plan_traffic(sc, geom, self._s_start, self._ego_lane, rng)
        if self._scene is None:   # (its constructor builds an unseeded scene once)
            self._scene = _HighwayScene(self._highway_config(), self._build_scene)
        self._scene.reset(seed=int(seed))
        self._step = 0
        self._ended = False
        self._return = 0.0
        self._distance = 0.0
        self._infractions = 0
        self._yaw_rate = 0.0
        status = self._evaluate(ZERO_TERMS, delta_y=0.0, first=True)
        return self._render(), status

    def _highway_config(self) -> dict:
        cfg = self.config
        return {
            'action': {'type': 'ContinuousAction', 'longitudinal': True, 'lateral': True,
                       'acceleration_range': (-cfg.a_max, cfg.a_max),
                       'steering_range': (-cfg.max_steering, cfg.max_steering)},
            'simulation_frequency': self._hz, 'policy_frequency': self._hz,
            'screen_width': cfg.topdown_size[0], 'screen_height': cfg.topdown_size[1],
            'scaling': cfg.topdown_scaling, 'centering_position': [0.3, 0.5],
            'offscreen_rendering': True,
        }

    def _build_scene(self, scene: _HighwayScene) -> None:
        """highway-env ``_reset``: road network, ego and traffic of the reset in progress."""
        geom = self._geom
        scene.road = ChainRoad(geom, build_network(geom), np_random=scene.np_random)
        x, y, yaw = geom.pose(self._s_start, geom.lane_center(self._ego_lane))
        ego = EgoVehicle(scene.road, to_highway(float(x), float(y)),
                                              heading=float(-yaw), speed=self._scenario.ego_speed)
        ego.color = (60, 200, 60)
        scene.road.vehicles.append(ego)
        scene.vehicle = ego
        spawn_traffic(scene.road, geom, self._traffic_plan)

    def step(self, speed_cmd: float, yaw_rate_cmd: float, delta_y: float = 0.0,
             render: bool = True) -> tuple[np.ndarray | None, TickStatus]:
        """Advance one tick under the command; returns the new frame and the tick's status.

        :param speed_cmd: speed command [m/s] (clipped to [0, max_speed])
        :param yaw_rate_cmd: yaw rate command [rad/s], + = left
        :param delta_y: dY of the action in effect (the first step of the current plan) [m], for
            the reward's lateral term
        :param render: False skips the camera and returns None as the frame
        """
        if self._ended:
            raise RuntimeError('the episode has ended: call reset()')
        if not all(math.isfinite(float(v)) for v in (speed_cmd, yaw_rate_cmd, delta_y)):
            raise ValueError('speed_cmd, yaw_rate_cmd and delta_y must be finite')
        cfg, scene = self.config, self._scene
        ego = scene.vehicle
        speed = ego.speed
        target = min(max(float(speed_cmd), 0.0), cfg.max_speed)
        accel = min(max(cfg.k_v * (target - speed), -cfg.a_max), cfg.a_max)
        steer = steering_for_yaw_rate(float(yaw_rate_cmd), speed, ego.LENGTH, cfg.max_steering)
        # highway-env's heading turns towards its +y, i.e. to the right: flip the steering sign.
        ego.act({'acceleration': accel, 'steering': -steer})
        heading0, pos0 = ego.heading, ego.position.copy()
        scene.road.act()
        scene.road.step(cfg.dt)
        scene.steps += 1
        scene.time += cfg.dt
        self._step += 1
        self._yaw_rate = float(-(ego.heading - heading0) / cfg.dt) + 0.0
        self._distance += float(np.hypot(*(ego.position - pos0)))
        self._drop_finished_traffic()
        status = self._evaluate(None, delta_y=float(delta_y))
        return (self._render() if render else None), status

    def _drop_finished_traffic(self) -> None:
        """Remove traffic past the road's end (highway-env has no lane to hand them on to)."""
        road, ego = self._scene.road, self._scene.vehicle
        if len(road.vehicles) <= 1:
            return
        others = [v for v in road.vehicles if v is not ego]
        pos = np.array([v.position for v in others])
        s, _ = self._geom.locate(pos[:, 0], -pos[:, 1])
        gone = s > self._geom.length - 2.5
        if np.any(gone):
            road.vehicles = [ego] + [v for v, g in zip(others, gone) if not g]

    def _evaluate(self, terms: RewardTerms | None, delta_y: float,
                  first: bool = False) -> TickStatus:
        cfg, sc, geom = self.config, self._scenario, self._geom
        ego = self._scene.vehicle
        x, y, yaw = float(ego.position[0]), float(-ego.position[1]), float(wrap_angle(-ego.heading))
        s, lat = (float(v) for v in geom.locate(x, y))
        self._s_ego = s
        road_yaw = float(geom.heading_at(s))
        lane = int(geom.lane_of(lat))
        corners = ego.polygon()[:4]
        off_road = not bool(np.all(geom.on_road(corners[:, 0], -corners[:, 1])))
        collision = bool(ego.crashed)
        if first:
            off_road = collision = False   # a reset state is never an infraction
        if terms is None:
            collided = collision or (off_road and cfg.reward.off_road_is_collision)
            terms = reward_terms(ego.speed, yaw, road_yaw, collided, delta_y, cfg.reward)
        self._return += terms.total
        self._infractions += int(collision) + int(off_road)
        completion = min(max((s - self._s_start) / sc.route_length, 0.0), 1.0)
        terminated = collision or off_road
        out_of_time = self._step * cfg.dt >= sc.time_limit - 1e-9
        truncated = not terminated and (completion >= 1.0 or out_of_time)
        if collision:
            reason = 'collision'
        elif off_road:
            reason = 'off_road'
        elif truncated:
            reason = 'route_complete' if completion >= 1.0 else 'time_limit'
        else:
            reason = ''
        self._ended = terminated or truncated
        return TickStatus(
            scenario=sc.name, step=self._step,
            plan_due=(self._step % cfg.ticks_per_policy_step == 0) and not self._ended,
            reward=terms.total, reward_progress=terms.progress, reward_collision=terms.collision,
            reward_lateral=terms.lateral, reward_alive=terms.alive, episode_return=self._return,
            collision=collision, off_road=off_road, infractions=self._infractions,
            route_completion=completion, distance_driven=self._distance,
            lane_offset=lat - float(geom.lane_center(lane)),
            heading_error=float(wrap_angle(yaw - road_yaw)), lane_index=lane,
            lane_count=sc.lanes, lane_width=sc.lane_width, speed=float(ego.speed),
            terminated=terminated, truncated=truncated, end_reason=reason)

    # -- views ------------------------------------------------------------------------------------
    def _traffic_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 5) map-frame x, y, yaw, length, width and (N, 3) colours of the other vehicles."""
        ego = self._scene.vehicle
        others = [v for v in self._scene.road.vehicles if v is not ego]
        if not others:
            return np.zeros((0, 5)), np.zeros((0, 3))
        arr = np.array([(v.position[0], -v.position[1], -v.heading, v.LENGTH, v.WIDTH)
                        for v in others], dtype=np.float64)
        arr[:, 2] = wrap_angle(arr[:, 2])
        colors = np.array([getattr(v, 'color', None) or (150, 150, 150) for v in others],
                          dtype=np.float64)
        return arr, colors

    def traffic_in_map(self) -> np.ndarray:
        """(N, 5): x, y, yaw, length, width of the other vehicles in the map frame."""
        return self._traffic_arrays()[0]

    def traffic_in_base_link(self) -> np.ndarray:
        """(N, 5): x, y, yaw, length, width of the other vehicles in base_link."""
        arr = self.traffic_in_map()
        e = self.ego
        c, s = math.cos(e.yaw), math.sin(e.yaw)
        dx, dy = arr[:, 0] - e.x, arr[:, 1] - e.y
        out = arr.copy()
        out[:, 0], out[:, 1] = c * dx + s * dy, -s * dx + c * dy
        out[:, 2] = wrap_angle(arr[:, 2] - e.yaw)
        return out

    def _render(self) -> np.ndarray:
        e = self.ego
        vehicles, colors = self._traffic_arrays()
        return self.renderer.render(e.x, e.y, e.yaw, vehicles, colors, s_ego=self._s_ego)

    def render(self) -> np.ndarray:
        """The current camera frame (H, W, 3) uint8 rgb."""
        return self._render()

    def render_topdown(self) -> np.ndarray:
        """highway-env's own top-down rgb_array view, centred on the ego (for pictures)."""
        return self._scene.render()

    def close(self) -> None:
        if self._scene is not None:
            self._scene.close()
