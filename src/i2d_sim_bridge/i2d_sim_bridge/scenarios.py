"""The scenario registry: road geometry, traffic and lighting of every driving scenario.

Pure data (no numpy, no highway-env), so anything may import it cheaply. The paper (section IV-A)
evaluates on ten CARLA Town04 routes of up to 500 m with several lanes, up to 20 traffic vehicles
at 1-5 km/h, an ego at a constant 7 km/h started at a random place along the route, and different
weather and lighting per scenario. ``PAPER_SCENARIOS`` are ten such scenarios on highway-env roads
built by :mod:`i2d_sim_bridge.road`; ``TEST_SCENARIOS`` are short ones for unit tests and smoke
runs.

Conventions: ROS ``map`` frame, x along the road start, y left; a positive turn is to the left
(counter-clockwise); lane 0 is the leftmost lane. ``docs/scenarios.md`` tabulates the registry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

RGB = tuple[int, int, int]

KMH = 1.0 / 3.6
"""One km/h in m/s."""

EGO_SPEED = 7.0 / 3.6
"""The paper's constant ego speed (7 km/h = 1.944 m/s)."""

RUN_OUT = 100.0
"""Straight road appended after the last segment [m]. highway-env IDM cars that pass the end of
their lane become invisible to their followers and pile up; the run-out keeps that far beyond the
route's end (NOTES.md section 4)."""


@dataclass(frozen=True)
class Segment:
    """One piece of the road's centre line: a straight (``turn_deg == 0``) or a circular arc."""

    length: float
    """Length along the road's centre line [m]."""
    turn_deg: float = 0.0
    """Heading change over the piece [deg]; + = left (counter-clockwise), - = right."""

    @property
    def curvature(self) -> float:
        """Signed curvature of the centre line [1/m]; + = turning left."""
        return math.radians(self.turn_deg) / self.length

    @property
    def radius(self) -> float:
        """Centre-line radius [m] (``inf`` for a straight)."""
        return math.inf if self.turn_deg == 0 else abs(self.length / math.radians(self.turn_deg))


@dataclass(frozen=True)
class Appearance:
    """How a scenario looks to the front camera (all colours RGB 0-255).

    Lit surfaces (ground, road, markings, cars) are scaled by ``brightness`` plus the ego's own
    headlight cone, then blended into ``fog`` by distance; the sky, the distant hills and tail
    lights are not scaled (they are light sources or far away).
    """

    label: str = 'clear day'
    """Short human name of the conditions (for the docs)."""
    sky_zenith: RGB = (70, 125, 205)
    """Sky colour straight up (the top rows of the image blend towards it)."""
    sky_horizon: RGB = (180, 205, 230)
    """Sky colour at the horizon."""
    hills: RGB = (90, 115, 95)
    """Colour of the distant hill/tree-line silhouette that turns with the ego's yaw."""
    hill_height_deg: float = 5.0
    """Largest elevation of the silhouette above the horizon [deg] (0 = no hills)."""
    ground: RGB = (85, 125, 60)
    """Terrain beside the road (grass, sand, snow...)."""
    shoulder: RGB = (125, 118, 100)
    """The strip of gravel just outside the road edge."""
    road: RGB = (90, 90, 95)
    """Asphalt."""
    marking: RGB = (235, 235, 230)
    """Dashed lines between lanes."""
    edge_marking: RGB = (235, 235, 230)
    """Continuous lines at the road's two edges."""
    vehicle_colors: tuple[RGB, ...] = ((200, 40, 40), (40, 80, 190), (225, 225, 225),
                                       (40, 40, 45), (210, 180, 40), (60, 150, 80),
                                       (150, 150, 160))
    """Palette the traffic's body colours are drawn from (seeded)."""
    brightness: float = 1.0
    """Gain on every lit surface (1 = full daylight, ~0.2 = night)."""
    fog_density: float = 0.0
    """Fog extinction [1/m]: a surface at distance d shows 1 - exp(-fog_density * d) fog."""
    fog: RGB = (200, 200, 205)
    """Fog colour."""
    headlights: float = 0.0
    """Extra gain inside the ego's headlight cone (ground and cars within ~40 m ahead)."""
    tail_lights: float = 0.0
    """Intensity of the traffic's red tail lights (0 = off, 1 = full)."""


DAY = Appearance()
NOON = Appearance(label='bright noon, dark asphalt', sky_zenith=(45, 110, 215),
                  sky_horizon=(160, 200, 240), road=(55, 55, 60), ground=(95, 140, 55),
                  brightness=1.1)
DUSK = Appearance(label='dusk, orange sky', sky_zenith=(60, 60, 120), sky_horizon=(240, 150, 80),
                  hills=(60, 45, 55), ground=(80, 95, 55), road=(85, 80, 85),
                  brightness=0.7, headlights=0.4, tail_lights=0.6)
NIGHT = Appearance(label='night, dark sky, headlights', sky_zenith=(5, 7, 18),
                   sky_horizon=(20, 25, 45), hills=(10, 12, 20), ground=(60, 80, 50),
                   road=(80, 80, 88), shoulder=(100, 95, 85), brightness=0.18,
                   headlights=1.1, tail_lights=1.0)
NIGHT_WET = Appearance(label='night, wet road, yellow edge lines', sky_zenith=(10, 10, 25),
                       sky_horizon=(35, 30, 50), hills=(15, 15, 25), ground=(45, 60, 45),
                       road=(45, 45, 55), edge_marking=(240, 200, 60), brightness=0.25,
                       headlights=1.0, tail_lights=1.0, fog_density=0.01, fog=(25, 25, 35))
FOG = Appearance(label='overcast, thick fog', sky_zenith=(175, 178, 185),
                 sky_horizon=(200, 202, 206), hills=(185, 188, 192), ground=(90, 110, 75),
                 road=(95, 95, 100), brightness=0.85, fog_density=0.035, fog=(200, 202, 206))
OVERCAST = Appearance(label='overcast, flat light', sky_zenith=(130, 135, 145),
                      sky_horizon=(170, 172, 178), hills=(95, 105, 100), ground=(75, 105, 65),
                      road=(100, 100, 105), brightness=0.8, fog_density=0.006,
                      fog=(170, 172, 178))
DESERT = Appearance(label='desert, red road, haze', sky_zenith=(90, 150, 215),
                    sky_horizon=(225, 215, 190), hills=(175, 130, 95), ground=(205, 175, 120),
                    shoulder=(180, 150, 110), road=(140, 85, 70), marking=(245, 240, 225),
                    edge_marking=(245, 240, 225), brightness=1.05, fog_density=0.004,
                    fog=(225, 215, 190))
SNOW = Appearance(label='snow, white ground, grey sky', sky_zenith=(150, 160, 175),
                  sky_horizon=(205, 210, 218), hills=(225, 228, 235), ground=(230, 232, 238),
                  shoulder=(190, 190, 195), road=(120, 122, 128), marking=(250, 250, 250),
                  edge_marking=(250, 250, 250), brightness=0.95, fog_density=0.008,
                  fog=(215, 218, 225))
TWILIGHT = Appearance(label='twilight, purple sky', sky_zenith=(40, 30, 80),
                      sky_horizon=(170, 100, 140), hills=(40, 30, 50), ground=(60, 75, 60),
                      road=(75, 72, 85), brightness=0.45, headlights=0.6, tail_lights=0.8)


def course(*pieces: Segment, total: float) -> tuple[Segment, ...]:
    """The given pieces followed by a straight that makes the road at least ``total`` m long."""
    rest = total - sum(p.length for p in pieces)
    return tuple(pieces) + ((Segment(rest),) if rest > 1e-9 else ())


@dataclass(frozen=True)
class Scenario:
    """One driving scenario: a multi-lane road, slow traffic, lighting, and the ego's route.

    The road is ``segments`` plus a straight run-out of ``RUN_OUT`` m. The ego starts at a seeded
    random arc length in ``spawn_range`` (on a seeded random lane unless ``ego_lane`` is set) and
    must progress ``route_length`` m along the road's centre line.

    ``time_limit`` and ``traffic_zone`` are filled in from the route when left None; note that
    ``dataclasses.replace(sc, route_length=...)`` keeps the old filled-in values unless they are
    passed as None again.
    """

    name: str
    description: str
    """What the scenario looks like."""
    lanes: int
    route_length: float
    """Progress along the road's centre line the ego must make [m]."""
    segments: tuple[Segment, ...]
    """The road's centre line from its start, which is the ``map`` origin heading along +x."""
    vehicles: int
    """Number of traffic vehicles (all ahead of the ego at reset)."""
    traffic_speed: tuple[float, float]
    """Range the traffic's constant target speeds are drawn from (seeded) [m/s]."""
    ego_speed: float = EGO_SPEED
    """Initial (and commanded) ego speed [m/s]."""
    time_limit: float | None = None
    """Episode time limit [s]; None = 1.5 x the route time at ``ego_speed``, rounded up."""
    appearance: Appearance = field(default_factory=Appearance)
    lane_width: float = 4.0
    """[m]"""
    spawn_range: tuple[float, float] = (5.0, 25.0)
    """Arc lengths the ego may start at [m]."""
    traffic_zone: tuple[float, float] | None = None
    """Where traffic is placed, in m of centre line ahead of the ego's start; None = from 12 m to
    80 % of the route (slow traffic placed further ahead is never reached before the route ends)."""
    lead_gap: float | None = None
    """If set, the first traffic vehicle is placed this far (centre to centre) ahead of the ego in
    the ego's lane."""
    ego_lane: int | None = None
    """Fixed start lane (0 = leftmost); None = seeded random."""
    purpose: str = ''
    """What the scenario exercises (for the docs)."""
    test: bool = False
    """A short scenario for tests, not one of the paper-style ten."""

    def __post_init__(self) -> None:
        if self.time_limit is None:
            object.__setattr__(self, 'time_limit',
                               float(math.ceil(1.5 * self.route_length / self.ego_speed)))
        if self.traffic_zone is None:
            object.__setattr__(self, 'traffic_zone', (12.0, 0.8 * self.route_length))
        problems = []
        if self.lanes < 1:
            problems.append('lanes must be >= 1')
        if self.route_length <= 0 or self.ego_speed <= 0 or self.time_limit <= 0:
            problems.append('route_length, ego_speed and time_limit must be > 0')
        if not self.segments or any(s.length <= 0 for s in self.segments):
            problems.append('segments must be non-empty with positive lengths')
        if any(abs(s.turn_deg) >= 180.0 for s in self.segments):
            problems.append('an arc must turn less than 180 deg')
        for s in self.segments:
            if s.turn_deg and s.radius <= self.lanes * self.lane_width:
                problems.append(f'arc radius {s.radius:.1f} m is too tight for the road width')
        road = sum(s.length for s in self.segments)
        if road + 1e-6 < self.spawn_range[1] + self.route_length:
            problems.append(f'segments ({road:.1f} m) must cover spawn_range[1] + route_length')
        if not 0 <= self.spawn_range[0] <= self.spawn_range[1]:
            problems.append('spawn_range must be 0 <= lo <= hi')
        if self.vehicles < 0 or not 0 <= self.traffic_speed[0] <= self.traffic_speed[1]:
            problems.append('vehicles must be >= 0 and traffic_speed 0 <= lo <= hi')
        if self.lead_gap is not None and self.vehicles < 1:
            problems.append('lead_gap needs at least one vehicle')
        if self.ego_lane is not None and not 0 <= self.ego_lane < self.lanes:
            problems.append('ego_lane must be a lane of the road')
        if problems:
            raise ValueError(f'scenario {self.name!r}: ' + '; '.join(problems))

    @property
    def road_length(self) -> float:
        """Total road length including the run-out [m]."""
        return sum(s.length for s in self.segments) + RUN_OUT

    @property
    def curved(self) -> bool:
        return any(s.turn_deg for s in self.segments)


def _paper(name: str, *, lanes: int, route: float, pieces: tuple[Segment, ...] = (),
           **kw) -> Scenario:
    spawn = kw.pop('spawn_range', (5.0, 25.0))
    return Scenario(name=name, lanes=lanes, route_length=route,
                    segments=course(*pieces, total=spawn[1] + route), spawn_range=spawn, **kw)


_ALL = (
    # -- the ten paper-style scenarios ---------------------------------------------------------
    _paper('day_straight', lanes=3, route=200.0, vehicles=10, traffic_speed=(1 * KMH, 5 * KMH),
           appearance=DAY, description='Straight three-lane road on a clear day.',
           purpose='Baseline lane keeping and overtaking of slow cars.'),
    _paper('noon_curves', lanes=3, route=400.0, vehicles=14, traffic_speed=(1 * KMH, 5 * KMH),
           pieces=(Segment(60.0), Segment(90.0, 40.0), Segment(80.0), Segment(90.0, -40.0)),
           appearance=NOON, description='Left then right 40 deg bends, dark asphalt, hard sun.',
           purpose='Lane keeping through bends in both directions with traffic.'),
    _paper('dusk_sweep', lanes=3, route=300.0, vehicles=12, traffic_speed=(2 * KMH, 5 * KMH),
           pieces=(Segment(50.0), Segment(180.0, -60.0)),
           appearance=DUSK, description='A long right-hand sweep at dusk under an orange sky.',
           purpose='Sustained curvature, low light, tail lights appear.'),
    _paper('night_straight', lanes=3, route=250.0, vehicles=8, traffic_speed=(1 * KMH, 4 * KMH),
           appearance=NIGHT, description='Straight road at night: dark sky, headlight cone.',
           purpose='Perception with only the headlights and tail lights.'),
    _paper('night_wet_bend', lanes=2, route=200.0, vehicles=6, traffic_speed=(1 * KMH, 3 * KMH),
           pieces=(Segment(70.0), Segment(70.0, 45.0)),
           appearance=NIGHT_WET, description='Two lanes, wet dark road, yellow edge lines, '
                                             'a left bend at night.',
           purpose='Narrow road (little room to overtake) in the dark.'),
    _paper('fog_four_lane', lanes=4, route=300.0, vehicles=16, traffic_speed=(1 * KMH, 5 * KMH),
           pieces=(Segment(120.0), Segment(80.0, 20.0)),
           appearance=FOG, description='Four lanes in thick fog (visibility ~60 m), gentle left.',
           purpose='Cars emerge late out of the fog.'),
    _paper('overcast_dense', lanes=4, route=500.0, vehicles=20, traffic_speed=(1 * KMH, 5 * KMH),
           appearance=OVERCAST, description='Four-lane straight under a flat grey sky, the '
                                            'densest traffic (20 cars).',
           purpose='The longest route and the most traffic: repeated overtaking.'),
    _paper('desert_winding', lanes=3, route=450.0, vehicles=15, traffic_speed=(1 * KMH, 5 * KMH),
           pieces=(Segment(40.0), Segment(60.0, -30.0), Segment(60.0), Segment(90.0, 50.0),
                   Segment(60.0), Segment(60.0, -30.0)),
           appearance=DESERT, description='Winding road through the desert: red asphalt, sand, '
                                          'heat haze.',
           purpose='Alternating bends with unusual road and ground colours.'),
    _paper('snow_two_lane', lanes=2, route=150.0, vehicles=5, traffic_speed=(1 * KMH, 4 * KMH),
           pieces=(Segment(70.0), Segment(60.0, -30.0)), lane_width=3.75,
           appearance=SNOW, description='Narrow two-lane road in snow, right bend, low contrast '
                                        'between road edge and ground.',
           purpose='Low-contrast scene, the shortest route.'),
    _paper('twilight_long', lanes=3, route=500.0, vehicles=18, traffic_speed=(1 * KMH, 5 * KMH),
           pieces=(Segment(50.0), Segment(70.0, 25.0), Segment(120.0), Segment(110.0, -45.0),
                   Segment(60.0), Segment(60.0, 20.0)),
           appearance=TWILIGHT, description='Long three-lane route at twilight with three bends.',
           purpose='Long horizon with mixed geometry in fading light.'),
    # -- short scenarios for tests ---------------------------------------------------------------
    Scenario(name='test_straight', lanes=2, route_length=20.0, segments=(Segment(30.0),),
             vehicles=0, traffic_speed=(0.0, 0.0), spawn_range=(5.0, 10.0), test=True,
             description='Two-lane straight, no traffic.',
             purpose='Unit tests: kinematics, route end, off-road.'),
    Scenario(name='test_traffic', lanes=3, route_length=30.0, segments=(Segment(40.0),),
             vehicles=1, traffic_speed=(1 * KMH, 1 * KMH), spawn_range=(5.0, 10.0),
             lead_gap=14.0, test=True,
             description='Three-lane straight, one car at 1 km/h 14 m ahead in the ego\'s lane.',
             purpose='Unit tests: collision (keep the lane) or a lane change to pass.'),
    Scenario(name='test_curve', lanes=2, route_length=40.0,
             segments=(Segment(10.0), Segment(45.0, 60.0)), vehicles=0,
             traffic_speed=(0.0, 0.0), spawn_range=(5.0, 10.0), test=True,
             description='Two lanes, a 60 deg left bend of radius 43 m.',
             purpose='Unit tests: curve geometry, heading error and lane offset on arcs.'),
)

SCENARIOS: dict[str, Scenario] = {s.name: s for s in _ALL}
assert len(SCENARIOS) == len(_ALL), 'scenario names must be unique'

PAPER_SCENARIOS: tuple[str, ...] = tuple(s.name for s in _ALL if not s.test)
TEST_SCENARIOS: tuple[str, ...] = tuple(s.name for s in _ALL if s.test)
DEFAULT_SCENARIO = 'day_straight'


def get_scenario(name: str) -> Scenario:
    """The scenario called ``name``; an unknown name raises KeyError listing the known ones."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise KeyError(f'unknown scenario {name!r}; known scenarios: '
                       f'{", ".join(SCENARIOS)}') from None


def scenario_names(include_test: bool = True) -> list[str]:
    """Registered names, paper-style scenarios first."""
    return list(PAPER_SCENARIOS) + (list(TEST_SCENARIOS) if include_test else [])
