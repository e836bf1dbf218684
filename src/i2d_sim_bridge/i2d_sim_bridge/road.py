"""Road geometry of a scenario, its highway-env RoadNetwork, and the slow traffic on it.

:class:`RoadGeometry` is the road's centre line in the ROS ``map`` frame (x along the road start,
y left, yaw counter-clockwise), made of straight and circular pieces, with vectorised conversions
between map points and road coordinates ``(s, lat)``: arc length along the centre line and lateral
offset from it (+ = left). The camera renderer, the route progress and the off-road test use it.

:func:`build_network` turns the same geometry into highway-env lanes (``StraightLane`` and
``CircularLane``; lane id 0 = leftmost lane), so both agree to floating-point precision.
highway-env's world has y pointing to the right of +x: ``hx = x, hy = -y, heading = -yaw``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from .scenarios import RUN_OUT, Scenario, Segment


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def to_highway(x, y):
    """ROS map (x, y) -> highway-env world position."""
    return np.array([x, -y], dtype=np.float64)


@dataclass(frozen=True)
class _Piece:
    s0: float       # arc length at the piece start [m]
    length: float   # [m]
    x0: float       # start pose of the centre line (map frame)
    y0: float
    yaw0: float
    kappa: float    # signed curvature [1/m], + = left


class RoadGeometry:
    """A multi-lane road: centre line pieces, lane layout, and map <-> road coordinates."""

    def __init__(self, segments: tuple[Segment, ...], lanes: int, lane_width: float,
                 run_out: float = RUN_OUT):
        self.lanes = int(lanes)
        self.lane_width = float(lane_width)
        self.half_width = 0.5 * self.lanes * self.lane_width
        pieces: list[_Piece] = []
        s, x, y, yaw = 0.0, 0.0, 0.0, 0.0
        for seg in tuple(segments) + ((Segment(run_out),) if run_out > 0 else ()):
            piece = _Piece(s, float(seg.length), x, y, yaw, seg.curvature)
            pieces.append(piece)
            x, y, yaw = (float(v) for v in self._piece_pose(piece, seg.length, 0.0))
            s += seg.length
        self.pieces = tuple(pieces)
        self.length = s
        self._arr = {k: np.array([getattr(p, k) for p in pieces]) for k in
                     ('s0', 'length', 'x0', 'y0', 'yaw0', 'kappa')}

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> RoadGeometry:
        return cls(scenario.segments, scenario.lanes, scenario.lane_width)

    # -- lanes ------------------------------------------------------------------------------------
    def lane_center(self, lane) -> np.ndarray | float:
        """Lateral offset of a lane's centre from the road centre line (+ = left); lane 0 = left."""
        return ((self.lanes - 1) / 2.0 - np.asarray(lane)) * self.lane_width

    def lane_of(self, lat) -> np.ndarray:
        """Index of the lane containing lateral offset ``lat`` (clipped to the road's lanes)."""
        idx = np.floor((self.half_width - np.asarray(lat)) / self.lane_width).astype(int)
        return np.clip(idx, 0, self.lanes - 1)

    # -- map <-> road coordinates ------------------------------------------------------------------
    @staticmethod
    def _piece_pose(p: _Piece, ds, lat):
        ds = np.asarray(ds, dtype=np.float64)
        lat = np.asarray(lat, dtype=np.float64)
        if p.kappa == 0.0:
            c, sn = math.cos(p.yaw0), math.sin(p.yaw0)
            yaw = np.full_like(ds + lat, p.yaw0)
            return p.x0 + ds * c - lat * sn, p.y0 + ds * sn + lat * c, yaw
        r = 1.0 / p.kappa
        cx, cy = p.x0 - r * math.sin(p.yaw0), p.y0 + r * math.cos(p.yaw0)
        yaw = p.yaw0 + p.kappa * ds
        return cx + (r - lat) * np.sin(yaw), cy - (r - lat) * np.cos(yaw), yaw + 0.0 * lat

    def piece_index(self, s) -> np.ndarray:
        """Index of the piece containing arc length ``s`` (clamped to the first/last piece)."""
        idx = np.searchsorted(self._arr['s0'], np.asarray(s), side='right') - 1
        return np.clip(idx, 0, len(self.pieces) - 1)

    def pose(self, s, lat=0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Map (x, y, yaw) of road coordinates (s, lat); vectorised, extrapolates past the ends."""
        s, lat = np.broadcast_arrays(np.asarray(s, dtype=np.float64),
                                     np.asarray(lat, dtype=np.float64))
        x, y, yaw = np.empty(s.shape), np.empty(s.shape), np.empty(s.shape)
        idx = self.piece_index(s)
        for k in np.unique(idx):
            m = idx == k
            p = self.pieces[k]
            x[m], y[m], yaw[m] = self._piece_pose(p, s[m] - p.s0, lat[m])
        return x, y, yaw

    def heading_at(self, s) -> np.ndarray:
        """Yaw of the road's centre line at arc length ``s`` (map frame)."""
        s = np.asarray(s, dtype=np.float64)
        a = self._arr
        k = self.piece_index(s)
        return a['yaw0'][k] + a['kappa'][k] * (s - a['s0'][k])

    def locate(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Road coordinates (s, lat) of map points; vectorised.

        Each point is projected on every piece; the piece whose span contains the projection and
        that is laterally closest wins. Points before the start or after the end extrapolate the
        first/last piece (s < 0 or s > length).
        """
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64),
                                   np.asarray(y, dtype=np.float64))
        a = self._arr
        px, py = x.reshape(1, -1), y.reshape(1, -1)
        x0, y0, yaw0, kap = (a[k][:, None] for k in ('x0', 'y0', 'yaw0', 'kappa'))
        straight = kap == 0.0
        c, sn = np.cos(yaw0), np.sin(yaw0)
        dx, dy = px - x0, py - y0
        ds_lin = dx * c + dy * sn
        lat_lin = -dx * sn + dy * c
        safe_k = np.where(straight, 1.0, kap)
        r = 1.0 / safe_k
        cx, cy = x0 - r * sn, y0 + r * c
        qx, qy = px - cx, py - cy
        dist = np.hypot(qx, qy)
        sign = np.sign(safe_k)
        # The radial unit vector from the centre is -sign * left normal of the centre line.
        yaw = np.arctan2(sign * qx, -sign * qy)
        ds_arc = wrap_angle(yaw - yaw0) / safe_k
        lat_arc = r - sign * dist
        ds = np.where(straight, ds_lin, ds_arc)
        lat = np.where(straight, lat_lin, lat_arc)
        length = a['length'][:, None]
        inside = (ds >= -1e-9) & (ds <= length + 1e-9)
        cost = np.where(inside, np.abs(lat), np.inf)
        best = np.argmin(cost, axis=0)
        cols = np.arange(px.shape[1])
        s = a['s0'][best] + ds[best, cols]
        lat_best = lat[best, cols]
        # Outside every piece: before the start or past the end.
        none = ~np.isfinite(cost[best, cols])
        if np.any(none):
            before = ds[0] < 0
            first = none & before
            last = none & ~before
            s = np.where(first, ds[0], s)
            lat_best = np.where(first, lat[0], lat_best)
            s = np.where(last, a['s0'][-1] + ds[-1], s)
            lat_best = np.where(last, lat[-1], lat_best)
        return s.reshape(x.shape), lat_best.reshape(x.shape)

    def on_road(self, x, y) -> np.ndarray:
        """Whether map points lie within the outer edges of the outermost lanes."""
        s, lat = self.locate(x, y)
        return (np.abs(lat) <= self.half_width) & (s >= 0.0) & (s <= self.length)

    def sample_s(self, step_straight: float = 10.0, step_arc: float = 2.0) -> np.ndarray:
        """Arc lengths that cut the road into pieces short enough to draw as flat quads."""
        out = []
        for p in self.pieces:
            step = step_straight if p.kappa == 0.0 else step_arc
            n = max(1, int(math.ceil(p.length / step))) if math.isfinite(step) else 1
            out.append(p.s0 + np.linspace(0.0, p.length, n + 1)[:-1])
        out.append(np.array([self.length]))
        return np.concatenate(out)


# -- highway-env ---------------------------------------------------------------------------------
def node_name(k: int) -> str:
    return f'n{k}'


def build_network(geom: RoadGeometry, speed_limit: float = 10.0) -> RoadNetwork:
    """highway-env lanes for every piece of ``geom``: lane id i is lane i (0 = leftmost).

    Piece k joins nodes ``n{k}`` -> ``n{k+1}``; the lane lines are continuous at the road's two
    edges and striped between lanes, so highway-env's top-down view matches the camera.
    """
    net = RoadNetwork()
    n = geom.lanes
    for k, p in enumerate(geom.pieces):
        for i in range(n):
            off = float(geom.lane_center(i))
            # CONTINUOUS_LINE is drawn as one straight chord: arcs need the sampled CONTINUOUS.
            edge = LineType.CONTINUOUS_LINE if p.kappa == 0.0 else LineType.CONTINUOUS
            lines = [edge if i == 0 else LineType.STRIPED, edge if i == n - 1 else LineType.NONE]
            if p.kappa == 0.0:
                x0, y0, _ = geom._piece_pose(p, 0.0, off)
                x1, y1, _ = geom._piece_pose(p, p.length, off)
                lane = StraightLane(to_highway(x0, y0), to_highway(x1, y1),
                                    width=geom.lane_width, line_types=lines,
                                    speed_limit=speed_limit)
            else:
                r = 1.0 / p.kappa
                cx, cy = p.x0 - r * math.sin(p.yaw0), p.y0 + r * math.cos(p.yaw0)
                phi_ros = math.atan2(p.y0 - cy, p.x0 - cx)   # same for every lane of the piece
                turn = p.kappa * p.length
                lane = CircularLane(to_highway(cx, cy), abs(r - off), -phi_ros,
                                    -phi_ros - turn, clockwise=p.kappa < 0,
                                    width=geom.lane_width, line_types=lines,
                                    speed_limit=speed_limit)
            net.add_lane(node_name(k), node_name(k + 1), lane)
    return net


def lane_index_at(geom: RoadGeometry, s: float, lane: int) -> tuple[str, str, int]:
    """highway-env lane index of lane ``lane`` at arc length ``s``."""
    k = int(geom.piece_index(s))
    return node_name(k), node_name(k + 1), int(lane)


class ChainRoad(Road):
    """A highway-env Road on a :class:`RoadGeometry` chain, with the per-tick lane bookkeeping
    vectorised (highway-env's own is quadratic in vehicles x lanes and cost ~12 ms per tick with
    20 cars on an 8-piece road).

    Same dynamics as ``Road``: every vehicle acts, then steps, then collisions are handled in the
    same pair order. What differs:

    - lane indices (``vehicle.lane_index``) are assigned once per tick for all vehicles from the
      geometry (piece by arc length, lane by lateral offset) instead of per vehicle over all lanes;
    - :meth:`neighbour_vehicles` finds the leader/follower by arc length along the whole road (a
      car counts as on a lane within lane_width / 2 + 1 m of its centre, highway-env's margin),
      so a leader on the next piece is seen too;
    - pairs that cannot touch this tick are skipped before highway-env's collision test (the same
      bound as its own spherical pre-check, so outcomes are identical).
    """

    LANE_MARGIN = 1.0

    def __init__(self, geom: RoadGeometry, network: RoadNetwork, np_random=None):
        super().__init__(network=network, np_random=np_random, record_history=False)
        self.geom = geom
        self._defer_lanes = False
        self._table = None

    # -- vectorised bookkeeping -------------------------------------------------------------------
    def _road_coords(self, vehicles) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array([v.position for v in vehicles], dtype=np.float64).reshape(-1, 2)
        return self.geom.locate(pos[:, 0], -pos[:, 1])

    def update_lanes(self) -> None:
        """Set ``lane_index`` and ``lane`` of every vehicle from its position."""
        if not self.vehicles:
            return
        s, lat = self._road_coords(self.vehicles)
        pieces = self.geom.piece_index(s)
        lanes = self.geom.lane_of(lat)
        for v, k, i in zip(self.vehicles, pieces, lanes):
            v.lane_index = (node_name(int(k)), node_name(int(k) + 1), int(i))
            v.lane = self.network.get_lane(v.lane_index)

    def _neighbour_table(self):
        """(index of each vehicle, arc lengths, (N, lanes) lane membership) of all vehicles."""
        s, lat = self._road_coords(self.vehicles)
        centres = self.geom.lane_center(np.arange(self.geom.lanes))
        on = np.abs(lat[:, None] - centres[None, :]) <= 0.5 * self.geom.lane_width + \
            self.LANE_MARGIN
        return {id(v): k for k, v in enumerate(self.vehicles)}, s, on

    # -- Road interface ---------------------------------------------------------------------------
    def act(self) -> None:
        self._table = self._neighbour_table()   # positions do not change while vehicles act
        try:
            super().act()
        finally:
            self._table = None

    def neighbour_vehicles(self, vehicle, lane_index: LaneIndex = None):
        lane_index = lane_index or vehicle.lane_index
        if not lane_index or not self.vehicles:
            return None, None
        index, s, on = self._table or self._neighbour_table()
        k = index.get(id(vehicle))
        s_self = s[k] if k is not None else float(self._road_coords([vehicle])[0][0])
        cand = on[:, int(lane_index[2])].copy()
        if k is not None:
            cand[k] = False
        ahead = cand & (s >= s_self)
        behind = cand & (s < s_self)
        front = self.vehicles[int(np.argmin(np.where(ahead, s, np.inf)))] if ahead.any() else None
        rear = self.vehicles[int(np.argmax(np.where(behind, s, -np.inf)))] if behind.any() else None
        return front, rear

    def step(self, dt: float) -> None:
        self._defer_lanes = True
        try:
            for vehicle in self.vehicles:
                vehicle.step(dt)
        finally:
            self._defer_lanes = False
        self.update_lanes()
        n = len(self.vehicles)
        if n > 1:
            pos = np.array([v.position for v in self.vehicles])
            diag = np.array([v.diagonal for v in self.vehicles])
            speed = np.abs(np.array([v.speed for v in self.vehicles]))
            d = np.hypot(*(pos[:, None, :] - pos[None, :, :]).transpose(2, 0, 1))
            bound = 0.5 * (diag[:, None] + diag[None, :]) + speed[:, None] * dt + 1e-6
            ii, jj = np.nonzero(np.triu(d <= bound, k=1))
            for i, j in zip(ii, jj):   # row-major: the same pair order as Road.step
                self.vehicles[i].handle_collisions(self.vehicles[j], dt)
        for vehicle in self.vehicles:
            for other in self.objects:
                vehicle.handle_collisions(other, dt)


class _ChainLanes:
    """Mixin: while a :class:`ChainRoad` steps, leave the lane update to it (one pass for all)."""

    def on_state_update(self) -> None:
        if getattr(self.road, '_defer_lanes', False):
            return
        super().on_state_update()


class EgoVehicle(_ChainLanes, Vehicle):
    """highway-env's kinematic ``Vehicle`` (what ContinuousAction drives) on a ChainRoad."""


class TrafficVehicle(_ChainLanes, IDMVehicle):
    """highway-env's ``IDMVehicle`` on a ChainRoad."""


@dataclass(frozen=True)
class TrafficSpec:
    """Where one traffic vehicle starts (road coordinates) and how fast it drives."""

    s: float
    lane: int
    speed: float
    color: tuple[int, int, int]


def plan_traffic(scenario: Scenario, geom: RoadGeometry, ego_s: float, ego_lane: int,
                 rng: np.random.Generator, length: float = 5.0,
                 max_tries: int = 400, pass_margin: float = 2.0) -> list[TrafficSpec]:
    """Seeded, non-overlapping start places and speeds of the scenario's traffic.

    All vehicles start ahead of the ego within ``scenario.traffic_zone``; two cars in one lane are
    at least ``length + 6`` m apart (centre to centre), and the road is never walled off when the
    ego gets there: with every car at its constant speed and the ego at ``scenario.ego_speed``
    from ``ego_s``, the time the ego is alongside a car (centres within ``length + 5`` m), widened
    by ``pass_margin`` s on both sides for a lane change, overlaps those of cars in at most
    ``lanes - 2`` other lanes, so one lane is always free then. (A window checked at spawn time
    is not enough: the cars drive at different speeds and drift into a wall across all lanes
    before the slow-closing ego arrives.) ``lead_gap`` puts the first car in the ego's lane at
    that distance. Fewer cars than asked are returned only if the zone is full.
    """
    specs: list[TrafficSpec] = []
    palette = scenario.appearance.vehicle_colors
    spacing, window = length + 6.0, length + 5.0
    s_max = geom.length - RUN_OUT * 0.5

    def passing(s: float, speed: float) -> tuple[float, float]:
        """When the ego is alongside a car that starts at ``s`` with ``speed`` [s since reset]."""
        rel = max(scenario.ego_speed - speed, 0.05)
        return (s - ego_s - window) / rel - pass_margin, (s - ego_s + window) / rel + pass_margin

    def fits(s: float, lane: int, speed: float) -> bool:
        if s > s_max or s - ego_s < length + 4.0:
            return False
        if any(t.lane == lane and abs(t.s - s) < spacing for t in specs):
            return False
        if geom.lanes > 1:
            a0, a1 = passing(s, speed)
            busy = {lane}
            for t in specs:
                b0, b1 = passing(t.s, t.speed)
                if b0 < a1 and a0 < b1:
                    busy.add(t.lane)
            if len(busy) >= geom.lanes:
                return False
        return True

    def add(s: float, lane: int, speed: float) -> None:
        color = tuple(int(c) for c in palette[int(rng.integers(len(palette)))])
        specs.append(TrafficSpec(float(s), int(lane), speed, color))

    if scenario.lead_gap is not None and scenario.vehicles > 0:
        add(ego_s + scenario.lead_gap, ego_lane, float(rng.uniform(*scenario.traffic_speed)))
    lo, hi = scenario.traffic_zone
    tries = 0
    while len(specs) < scenario.vehicles and tries < max_tries:
        tries += 1
        s = ego_s + float(rng.uniform(lo, hi))
        lane = int(rng.integers(geom.lanes))
        speed = float(rng.uniform(*scenario.traffic_speed))
        if fits(s, lane, speed):
            add(s, lane, speed)
    return specs


def spawn_traffic(road: Road, geom: RoadGeometry, specs: list[TrafficSpec]) -> list[IDMVehicle]:
    """Create slow IDM vehicles that keep their lane and their target speed (no MOBIL)."""
    out = []
    for t in specs:
        index = lane_index_at(geom, t.s, t.lane)
        lane = road.network.get_lane(index)
        x, y, _ = geom.pose(t.s, geom.lane_center(t.lane))
        s_lane = lane.local_coordinates(to_highway(float(x), float(y)))[0]
        v = TrafficVehicle.make_on_lane(road, index, longitudinal=s_lane, speed=t.speed)
        v.target_speed = t.speed
        v.enable_lane_change = False
        v.color = t.color
        road.vehicles.append(v)
        out.append(v)
    return out
