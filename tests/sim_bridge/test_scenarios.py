"""The scenario registry."""
import dataclasses

import pytest

from i2d_sim_bridge.scenarios import (KMH, PAPER_SCENARIOS, RUN_OUT, SCENARIOS, TEST_SCENARIOS,
                                      Scenario, Segment, get_scenario, scenario_names)


def test_names_unique_and_sets():
    names = scenario_names()
    assert len(names) == len(set(names)) == len(SCENARIOS)
    assert len(PAPER_SCENARIOS) == 10
    assert {'test_straight', 'test_traffic', 'test_curve'} <= set(TEST_SCENARIOS)
    assert not set(PAPER_SCENARIOS) & set(TEST_SCENARIOS)
    assert scenario_names(include_test=False) == list(PAPER_SCENARIOS)
    assert all(SCENARIOS[n].name == n for n in names)


def test_unknown_name_lists_known_ones():
    with pytest.raises(KeyError) as err:
        get_scenario('no_such_road')
    msg = str(err.value)
    assert 'no_such_road' in msg
    for name in scenario_names():
        assert name in msg


def test_paper_scenarios_match_the_paper_setup():
    appearances = set()
    curved = 0
    for name in PAPER_SCENARIOS:
        sc = get_scenario(name)
        assert sc.lanes >= 2
        assert 150.0 <= sc.route_length <= 500.0
        assert 0 <= sc.vehicles <= 20
        lo, hi = sc.traffic_speed
        assert 1 * KMH - 1e-9 <= lo <= hi <= 5 * KMH + 1e-9
        assert sc.ego_speed == pytest.approx(7 / 3.6)
        route_time = sc.route_length / sc.ego_speed
        assert 1.4 * route_time <= sc.time_limit <= 1.6 * route_time
        # The road covers the furthest start plus the route, then the run-out.
        assert sum(s.length for s in sc.segments) >= sc.spawn_range[1] + sc.route_length - 1e-6
        assert sc.road_length == pytest.approx(sum(s.length for s in sc.segments) + RUN_OUT)
        appearances.add(sc.appearance)
        curved += sc.curved
        assert not sc.test and sc.description and sc.purpose
    assert len(appearances) == 10          # each has its own lighting/colours
    assert curved >= 5
    assert max(get_scenario(n).vehicles for n in PAPER_SCENARIOS) == 20
    assert max(get_scenario(n).route_length for n in PAPER_SCENARIOS) == 500.0


def test_test_scenarios_are_short():
    st, tr, cu = (get_scenario(n) for n in ('test_straight', 'test_traffic', 'test_curve'))
    assert st.lanes == 2 and st.vehicles == 0 and st.route_length <= 25
    assert 2 <= tr.lanes <= 3 and tr.vehicles >= 1 and tr.lead_gap and tr.route_length <= 35
    assert cu.curved and cu.route_length <= 60
    assert all(get_scenario(n).test for n in TEST_SCENARIOS)


def test_segment_geometry():
    s = Segment(50.0, 90.0)
    assert s.radius == pytest.approx(50.0 / (3.141592653589793 / 2))
    assert s.curvature > 0
    assert Segment(10.0).radius == float('inf') and Segment(10.0).curvature == 0.0


def test_validation():
    base = get_scenario('test_straight')
    with pytest.raises(ValueError, match='segments'):
        dataclasses.replace(base, route_length=100.0)           # road too short for the route
    with pytest.raises(ValueError, match='too tight'):
        dataclasses.replace(base, segments=(Segment(5.0, 90.0), Segment(30.0)))
    with pytest.raises(ValueError, match='lead_gap'):
        Scenario(name='x', description='', lanes=2, route_length=10.0,
                 segments=(Segment(40.0),), vehicles=0, traffic_speed=(0.0, 0.0), lead_gap=5.0)
    auto = dataclasses.replace(base, time_limit=None)
    assert auto.time_limit == pytest.approx(16.0)              # ceil(1.5 * 20 / 1.944)


@pytest.mark.parametrize('name', PAPER_SCENARIOS)
def test_traffic_never_walls_off_the_road_when_the_ego_gets_there(name):
    """plan_traffic's rule, checked from its outputs: with every car at its constant speed and
    the ego at its own, the times the ego is alongside cars (centres within 10 m, widened by 2 s)
    never cover every lane at once, on 25 starts per scenario (docs/oracle.md, placement)."""
    import numpy as np

    from i2d_sim_bridge.road import RoadGeometry, plan_traffic

    sc = get_scenario(name)
    geom = RoadGeometry.from_scenario(sc)
    if geom.lanes < 2:
        pytest.skip('one lane')
    for seed in range(25):
        rng = np.random.default_rng(seed)
        ego_s = float(rng.uniform(*sc.spawn_range))
        ego_lane = int(sc.ego_lane if sc.ego_lane is not None else rng.integers(sc.lanes))
        specs = plan_traffic(sc, geom, ego_s, ego_lane, rng)
        assert len(specs) == sc.vehicles, (name, seed, len(specs))

        def alongside(t):
            rel = max(sc.ego_speed - t.speed, 0.05)
            return (t.s - ego_s - 10.0) / rel - 2.0, (t.s - ego_s + 10.0) / rel + 2.0

        spans = [(alongside(t), t.lane) for t in specs]
        for (a0, a1), _ in spans:
            for probe in (a0, 0.5 * (a0 + a1), a1):
                busy = {lane for (b0, b1), lane in spans if b0 <= probe <= b1}
                assert len(busy) < geom.lanes, (name, seed, probe, busy)
