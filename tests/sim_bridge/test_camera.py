"""Pinhole projection, near-plane clipping and what the renderer draws where."""
import math

import numpy as np
import pytest

from i2d_sim_bridge.camera import (CameraConfig, CameraRenderer, PinholeCamera, RenderConfig,
                                   clip_near, row_resample)
from i2d_sim_bridge.road import RoadGeometry
from i2d_sim_bridge.scenarios import Appearance, Segment

# Flat, fog-free light so that colours can be compared exactly.
PLAIN = Appearance(hill_height_deg=0.0, vehicle_colors=((255, 0, 255),))
CAR = (255, 0, 255)


def straight_road(lanes=3):
    return RoadGeometry((Segment(200.0),), lanes=lanes, lane_width=4.0)


def renderer(road=None, **cam):
    camera = PinholeCamera(CameraConfig(**cam))
    return CameraRenderer(camera, PLAIN, road if road is not None else straight_road())


def car_mask(img, empty):
    """Pixels changed by drawing the cars."""
    return np.any(img != empty, axis=-1)


def magenta(img):
    """Pixels of the (shaded) magenta test car."""
    i = img.astype(int)
    return (i[..., 0] - i[..., 1] > 60) & (i[..., 2] - i[..., 1] > 60)


def test_intrinsics_defaults():
    cam = PinholeCamera(CameraConfig())
    assert cam.K.shape == (3, 3) and cam.D.shape == (5,) and not cam.D.any()
    assert cam.distortion_model == 'plumb_bob'
    assert cam.fx == pytest.approx(32.0 / math.tan(math.radians(45.0)))
    assert cam.fx == cam.fy
    assert (cam.cx, cam.cy) == (31.5, 31.5)
    assert np.allclose(cam.P[:, :3], cam.K) and not cam.P[:, 3].any()
    assert 0 < cam.horizon_row < cam.cy    # horizon above the centre: road fills the lower half
    other = PinholeCamera(CameraConfig(width=128, height=96, fx=70.0, cy=40.0))
    assert other.fx == 70.0 and other.fy == 70.0 and other.cx == 63.5 and other.cy == 40.0


def test_projection_axes():
    cam = PinholeCamera(CameraConfig(pitch_deg=0.0))
    pts = np.array([[11.0, 0.0, 1.5],    # straight ahead at camera height
                    [11.0, 2.0, 1.5],    # to the left
                    [11.0, 0.0, 3.5],    # above
                    [-5.0, 0.0, 1.5]])   # behind
    uv, depth = cam.project(pts)
    assert uv[0] == pytest.approx([cam.cx, cam.cy])
    assert depth[0] == pytest.approx(10.0)
    assert uv[1, 0] < cam.cx and uv[1, 1] == pytest.approx(cam.cy)
    assert uv[2, 1] < cam.cy and uv[2, 0] == pytest.approx(cam.cx)
    assert depth[3] < 0 and np.isnan(uv[3]).all()
    # Consistent with K: u = fx x / z + cx in the optical frame.
    assert uv[1, 0] == pytest.approx(cam.fx * -2.0 / 10.0 + cam.cx)


def test_pitch_moves_the_horizon():
    cam = PinholeCamera(CameraConfig(pitch_deg=6.0))
    far = np.array([[1e6, 0.0, 1.5]])
    uv, _ = cam.project(far)
    assert uv[0, 1] == pytest.approx(cam.horizon_row, abs=1e-3)
    assert cam.horizon_row == pytest.approx(cam.cy - cam.fy * math.tan(math.radians(6.0)))
    # A ground point straight ahead is below the horizon, on the centre column.
    uv, _ = cam.project(np.array([[10.0, 0.0, 0.0]]))
    assert uv[0, 0] == pytest.approx(cam.cx) and uv[0, 1] > cam.horizon_row


def test_row_resample_puts_vertices_on_rows():
    quad = np.array([[-300.0, 100.3], [10.2, 20.7], [12.0, 20.7], [-290.0, 100.3]])
    out = row_resample(quad, 64)
    # Edge 0 runs up from row 100.3 to 20.7: a vertex on each row 64..21 (in order), on the edge.
    first = out[1:1 + 44]
    assert (out[0] == quad[0]).all() and (out[45] == quad[1]).all()
    assert (first[:, 1] == np.arange(64, 20, -1)).all()
    a, b = quad[0], quad[1]
    x_on_edge = a[0] + (first[:, 1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0])
    assert np.allclose(first[:, 0], x_on_edge)
    assert len(out) == 4 + 2 * 44                      # the horizontal edges get nothing
    assert (row_resample(quad[:, :] * [1, 0] + [0, 5.5], 64) == quad * [1, 0] + [0, 5.5]).all()


def test_clip_near():
    quad = np.array([[-1.0, 0.0, -2.0], [1.0, 0.0, -2.0], [1.0, 0.0, 8.0], [-1.0, 0.0, 8.0]])
    out = clip_near(quad, 0.5)
    assert len(out) == 4
    assert out[:, 2].min() == pytest.approx(0.5)
    assert (out[:, 2] >= 0.5 - 1e-12).all()
    assert len(clip_near(quad - [0, 0, 20.0], 0.5)) == 0     # wholly behind
    assert clip_near(quad + [0, 0, 20.0], 0.5) is not None
    tri = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 5.0], [-1.0, 0.0, 5.0]])
    assert len(clip_near(tri, 1.0)) == 4                     # one corner cut off -> quadrilateral


def test_sky_above_ground_below():
    r = renderer()
    img = r.render(10.0, 0.0, 0.0)
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
    sky_top = np.asarray(PLAIN.sky_zenith)
    assert np.abs(img[0, 32].astype(int) - sky_top).max() <= 12
    assert (img[63, 32] == PLAIN.road).all()                  # asphalt right ahead
    assert (img[63, 0] == PLAIN.ground).all() or (img[63, 0] == PLAIN.shoulder).all() \
        or (img[63, 0] == PLAIN.road).all()
    # With the ego in the middle lane of 3 the road is symmetric about the centre columns.
    row = img[50]
    assert (row[:32] == row[32:][::-1]).all()


def test_car_straight_ahead_is_in_the_centre_column():
    r = renderer()
    empty = r.render(0.0, 0.0, 0.0)
    car = np.array([[15.0, 0.0, 0.0, 5.0, 2.0]])
    img = r.render(0.0, 0.0, 0.0, car, np.array([CAR]))
    cols = np.nonzero(car_mask(img, empty).any(axis=0))[0]
    assert len(cols) >= 3
    assert 0.5 * (cols.min() + cols.max()) == pytest.approx(r.camera.cx, abs=0.51)
    assert cols.min() <= 31 and cols.max() >= 32
    # The car's (shaded) colour itself is drawn, and only where the car is.
    assert magenta(img).sum() >= 6
    assert not (magenta(img) & ~car_mask(img, empty)).any()


def test_car_in_left_lane_appears_in_the_left_half():
    r = renderer()
    empty = r.render(0.0, 0.0, 0.0)
    img = r.render(0.0, 0.0, 0.0, np.array([[15.0, 4.0, 0.0, 5.0, 2.0]]), np.array([CAR]))
    cols = np.nonzero(car_mask(img, empty).any(axis=0))[0]
    assert len(cols) and cols.max() < 32
    img = r.render(0.0, 0.0, 0.0, np.array([[15.0, -4.0, 0.0, 5.0, 2.0]]), np.array([CAR]))
    cols = np.nonzero(car_mask(img, empty).any(axis=0))[0]
    assert len(cols) and cols.min() >= 32


def test_near_plane_clipping_keeps_boxes_sane():
    r = renderer()
    empty = r.render(0.0, 0.0, 0.0)
    # Wholly behind the camera: nothing drawn.
    img = r.render(0.0, 0.0, 0.0, np.array([[-8.0, 0.0, 0.0, 5.0, 2.0]]), np.array([CAR]))
    assert (img == empty).all()
    # Beside the ego, half of it behind the camera plane: only the left edge of the image.
    for x in (1.5, 2.5, 3.0):                  # camera at x = 1: the rear is behind it
        img = r.render(0.0, 0.0, 0.0, np.array([[x, 3.5, 0.0, 5.0, 2.0]]), np.array([CAR]))
        mask = car_mask(img, empty)
        assert mask.any(), x
        assert not mask[:, 32:].any(), x           # no smear across the image
    # Straddling the camera on the right side, rotated: right half only.
    img = r.render(0.0, 0.0, 0.0, np.array([[1.0, -3.0, 0.3, 6.0, 2.0]]), np.array([CAR]))
    mask = car_mask(img, empty)
    assert mask.any() and not mask[:, :32].any()
    # Right on top of the camera (a crash): the frame stays a valid image.
    img = r.render(0.0, 0.0, 0.0, np.array([[2.0, 0.0, 0.0, 5.0, 2.0]]), np.array([CAR]))
    assert img.shape == (64, 64, 3)


def test_dashes_move_with_the_car():
    r = renderer()
    a = r.render(10.0, 0.0, 0.0)
    b = r.render(11.5, 0.0, 0.0)
    lower = slice(int(r.camera.horizon_row) + 2, 64)
    assert (a[lower] != b[lower]).any()
    period = r.cfg.dash_length + r.cfg.dash_gap
    c = r.render(10.0 + period, 0.0, 0.0)                 # one dash period on: the same view
    assert np.abs(a[lower].astype(int) - c[lower].astype(int)).max() <= 2


def test_curved_road_bends_in_the_image():
    left = RoadGeometry((Segment(20.0), Segment(60.0, 60.0)), lanes=2, lane_width=4.0)
    r = renderer(left)
    img = r.render(18.0, 0.0, 0.0)
    road_px = np.all(img == PLAIN.road, axis=-1)
    hz = int(math.ceil(r.camera.horizon_row))
    far = road_px[hz + 1:hz + 4].nonzero()[1]
    assert far.mean() < r.camera.cx - 2              # the far road lies left of centre


def test_lighting_changes_colours_not_geometry():
    dark = Appearance(hill_height_deg=0.0, brightness=0.3, fog_density=0.02, headlights=1.0,
                      tail_lights=1.0)
    cam = PinholeCamera(CameraConfig())
    a = CameraRenderer(cam, PLAIN, straight_road()).render(0.0, 0.0, 0.0)
    b = CameraRenderer(cam, dark, straight_road()).render(0.0, 0.0, 0.0)
    assert b[40:].mean() < a[40:].mean()
    cfg = RenderConfig(anti_alias=False)
    c = CameraRenderer(cam, PLAIN, straight_road(), cfg).render(0.0, 0.0, 0.0)
    assert c.shape == a.shape


def test_larger_images_and_intrinsics_overrides():
    r = renderer(width=128, height=96, fov_deg=100.0)
    img = r.render(5.0, 0.0, 0.0, np.array([[20.0, 0.0, 0.0, 5.0, 2.0]]), np.array([CAR]))
    assert img.shape == (96, 128, 3)
    cols = np.nonzero(magenta(img).any(axis=0))[0]
    assert 0.5 * (cols.min() + cols.max()) == pytest.approx(63.5, abs=0.51)
