"""topdown: road lines from the highway-env network, the episode recorder, the pictures."""
from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from i2d_sim_bridge.driving_env import DrivingEnv, EnvConfig
from i2d_sim_bridge.road import RoadGeometry
from i2d_sim_bridge.scenarios import get_scenario
from i2d_sim_bridge.topdown import (EpisodeTrace, RoadLines, TrafficSnapshot, box_corners, draw_paths,
                                    draw_topdown)


def _png(path):
    with Image.open(path) as im:
        im.load()
        return im.size, np.asarray(im.convert('RGB'))


def test_box_corners_of_a_rotated_box():
    c = box_corners(np.array([1.0, 2.0, math.pi / 2, 4.0, 2.0]))[0]
    # heading +y: the front is at y = 2 + 2, the left side at x = 1 - 1
    np.testing.assert_allclose(c, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)


@pytest.mark.parametrize('name', ['test_curve', 'desert_winding'])
def test_road_lines_sit_on_the_road_geometry(name):
    sc = get_scenario(name)
    geom = RoadGeometry.from_scenario(sc)
    road = RoadLines.from_scenario(sc)
    assert len(road.surfaces) == sc.lanes * len(geom.pieces)
    edges = np.concatenate(road.continuous)
    _, lat = geom.locate(edges[:, 0], edges[:, 1])
    np.testing.assert_allclose(np.abs(lat), geom.half_width, atol=1e-6)   # the two outer edges
    stripes = np.concatenate(road.striped)
    _, lat = geom.locate(stripes[:, 0], stripes[:, 1])
    inner = [geom.half_width - k * geom.lane_width for k in range(1, sc.lanes)]
    assert np.min(np.abs(lat[:, None] - np.array(inner)[None]), axis=1).max() < 1e-6
    assert len(road.continuous) == 2 * len(geom.pieces) and len(road.striped) == (sc.lanes - 1) * len(geom.pieces)


def test_synthetic_episode_picture_has_panels_for_a_long_path(tmp_path):
    sc = get_scenario('desert_winding')
    geom = RoadGeometry.from_scenario(sc)
    s = np.linspace(10.0, 310.0, 301)
    x, y, yaw = geom.pose(s, geom.lane_center(1))
    path = np.stack([x, y, yaw], axis=1)
    t = np.arange(len(s)) * 0.5
    snaps = []
    for k in range(0, len(s), 20):   # two cars 15 m ahead of the ego in the lanes beside it
        cx, cy, cyaw = geom.pose(np.array([s[k] + 15.0] * 2), geom.lane_center(np.array([0, 2])))
        snaps.append(TrafficSnapshot(float(t[k]), np.stack([cx, cy, cyaw, [5.0] * 2, [2.0] * 2], 1),
                                     np.array([x[k], y[k], yaw[k], 5.0, 2.0])))
    out = tmp_path / 'synthetic.png'
    fig = draw_topdown(RoadLines.from_scenario(sc), path, t, snaps, 'collision', title='synthetic', out=out,
                       panel_length=80.0)
    panels = [ax for ax in fig.axes if ax.get_aspect() == 1.0]
    assert len(panels) == 4   # 300 m of driving in ~80 m panels
    # every panel's view contains its part of the path
    for ax in panels:
        x0, x1 = ax.get_xlim()
        assert x1 - x0 >= 40.0
    (w, h), pixels = _png(out)
    assert w > 500 and h > 4 * 150
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 50   # something was drawn
    with pytest.raises(ValueError):
        draw_topdown(RoadLines.from_scenario(sc), np.zeros((0, 2)))


def test_real_episode_trace_keeping_the_lane_hits_the_slow_car(tmp_path):
    env = DrivingEnv(EnvConfig(), 'test_traffic')
    try:
        _, status = env.reset('test_traffic', seed=3)
        trace = EpisodeTrace.start(env, planner='straight', seed=3)
        ticks = 0
        while not env.ended:
            _, status = env.step(env.ego.speed, 0.0, render=False)
            ticks += 1
            trace.record(env, traffic=ticks % 10 == 0 or env.ended)
        trace.finish(status)
    finally:
        env.close()
    assert trace.end_reason == 'collision' and status.end_reason == 'collision'
    assert len(trace.t) == ticks + 1 and trace.path.shape == (ticks + 1, 3)
    assert len(trace.snapshots) == math.ceil(ticks / 10) + 1 - (ticks % 10 == 0)
    assert trace.snapshots[0].traffic.shape == (1, 5)
    # the car it hit is just ahead of the ego's final pose, in its lane
    last = trace.snapshots[-1]
    dx = last.traffic[0, 0] - last.ego[0]
    assert 0.0 < dx < 6.0 and abs(last.traffic[0, 1] - last.ego[1]) < 1.0
    out = tmp_path / 'real.png'
    trace.draw(out)
    (w, h), _ = _png(out)
    assert w > 500 and h > 200
    assert 'collision' in trace.default_title() and 'test_traffic' in trace.default_title()


def test_draw_paths_for_drive(tmp_path):
    from i2d_bringup.drive import plot_trajectories
    from i2d_sim_bridge.metrics import EpisodeResult

    geom = RoadGeometry.from_scenario(get_scenario('day_straight'))
    pts = [list(zip(*geom.pose(np.linspace(5, 5 + L, 50), geom.lane_center(k))[:2])) for k, L in ((0, 40), (2, 190))]
    results = [EpisodeResult('day_straight', 0, 800, 0.2, 40.0, 1, 80.0, 'collision')]   # the 2nd did not end
    out = tmp_path / 'trajectories.png'
    plot_trajectories(out, 'day_straight', [('seed 0', pts[0]), ('seed 1', pts[1])], results)
    (w, h), _ = _png(out)
    assert w > 500 and h > 200
    fig = draw_paths(RoadLines.from_scenario('day_straight'), [('a', np.array(pts[1]), 'route_complete')])
    assert 'not to scale' in fig.axes[0].get_ylabel()   # 200 m x 12 m: stretched across
