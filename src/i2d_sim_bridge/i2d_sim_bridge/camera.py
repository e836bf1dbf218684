"""A front-facing pinhole camera on the ego and a low-fidelity renderer for it.

Frames: ``base_link`` is the ego frame (x forward, y left, z up, origin at the vehicle centre on the
ground). The camera sits at ``(mount_x, mount_y, mount_z)`` in base_link, looks forward, pitched
down by ``pitch_deg``, with no roll. Its optical frame follows the ROS/OpenCV convention (x right,
y down, z forward); pixel (u, v) = (fx * x / z + cx, fy * y / z + cy), integer coordinates at pixel
centres. No distortion (``plumb_bob``, D = five zeros). The principal point defaults to the image
centre ((W - 1) / 2, (H - 1) / 2), so a point straight ahead of the camera lands on ``cx``.

:class:`CameraRenderer` draws, per frame: a sky gradient and a distant hill silhouette that turns
with the ego's yaw; the grass, gravel shoulders, asphalt and continuous edge lines as one polygon
strip each; the dashed lane lines as world-fixed quads (they move through the image as the car
drives); then the lighting (brightness, the ego's headlight cone, distance fog) of the ground per
pixel; then the traffic as shaded two-box cars (body and cabin) from far to near, with tail lights
when the scenario asks for them. Every polygon is clipped against the near plane in camera
coordinates before projection (:func:`clip_near`), its long edges get a vertex on every pixel row
(:func:`row_resample`, cv2 rounds vertex rows) and it is filled with ``cv2.fillPoly``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .road import RoadGeometry
from .scenarios import Appearance

RGB = tuple[int, int, int]


@dataclass
class CameraConfig:
    width: int = 64
    """Image width [px]."""
    height: int = 64
    """Image height [px]."""
    fov_deg: float = 90.0
    """Horizontal field of view [deg] (sets fx unless ``fx`` is given)."""
    mount_x: float = 1.0
    """Camera position in base_link [m]: ahead of the vehicle centre..."""
    mount_y: float = 0.0
    """...to the left..."""
    mount_z: float = 1.5
    """...and above the ground."""
    pitch_deg: float = 6.0
    """Downward pitch [deg]; the horizon sits fy * tan(pitch) px above the image centre."""
    near: float = 0.3
    """Near clipping plane [m] (optical z)."""
    fx: float | None = None
    """Focal lengths and principal point [px]; None = from fov_deg, square pixels, image centre."""
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None


class PinholeCamera:
    """Intrinsics and the base_link -> optical transform of :class:`CameraConfig`."""

    distortion_model = 'plumb_bob'

    def __init__(self, cfg: CameraConfig | None = None):
        self.cfg = cfg = cfg or CameraConfig()
        if cfg.width < 1 or cfg.height < 1 or not 0.0 < cfg.fov_deg < 180.0:
            raise ValueError('camera needs a positive size and 0 < fov_deg < 180')
        half_fov = math.radians(cfg.fov_deg) / 2
        fx = cfg.fx if cfg.fx is not None else 0.5 * cfg.width / math.tan(half_fov)
        fy = cfg.fy if cfg.fy is not None else fx
        cx = cfg.cx if cfg.cx is not None else 0.5 * (cfg.width - 1)
        cy = cfg.cy if cfg.cy is not None else 0.5 * (cfg.height - 1)
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.D = np.zeros(5)
        self.P = np.hstack([self.K, np.zeros((3, 1))])
        p = math.radians(cfg.pitch_deg)
        z_opt = np.array([math.cos(p), 0.0, -math.sin(p)])     # forward, pitched down
        x_opt = np.array([0.0, -1.0, 0.0])                      # image right = base_link -y
        y_opt = np.cross(z_opt, x_opt)                          # image down
        self.R_base_optical = np.stack([x_opt, y_opt, z_opt], axis=1)
        """Columns: the optical axes in base_link (rotation optical -> base_link)."""
        self.t_base_optical = np.array([cfg.mount_x, cfg.mount_y, cfg.mount_z], dtype=float)
        """The camera centre in base_link [m]."""

    @property
    def T_base_optical(self) -> np.ndarray:
        """4x4 pose of the optical frame in base_link (maps optical points to base_link)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R_base_optical, self.t_base_optical
        return T

    @property
    def horizon_row(self) -> float:
        """Image row of the horizon (rays parallel to the ground) [px]."""
        return self.cy - self.fy * math.tan(math.radians(self.cfg.pitch_deg))

    def to_optical(self, pts_base_link: np.ndarray) -> np.ndarray:
        """(N, 3) base_link points -> (N, 3) optical-frame points."""
        pts = np.asarray(pts_base_link, dtype=np.float64).reshape(-1, 3)
        return (pts - self.t_base_optical) @ self.R_base_optical

    def project_optical(self, pts_optical: np.ndarray) -> np.ndarray:
        """(N, 3) optical points with z > 0 -> (N, 2) pixel coordinates."""
        p = np.asarray(pts_optical, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def project(self, pts_base_link: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and optical depth (N,) of base_link points.

        Points at or behind the camera plane (depth <= 0) get NaN pixel coordinates.
        """
        p = self.to_optical(pts_base_link)
        depth = p[:, 2].copy()
        uv = np.full((len(p), 2), np.nan)
        front = depth > 0
        if np.any(front):
            uv[front] = self.project_optical(p[front])
        return uv, depth

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) unit ray directions in base_link through every pixel centre."""
        u = np.arange(self.cfg.width, dtype=np.float64)
        v = np.arange(self.cfg.height, dtype=np.float64)
        uu, vv = np.meshgrid((u - self.cx) / self.fx, (v - self.cy) / self.fy)
        d = np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ self.R_base_optical.T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


@dataclass
class RenderConfig:
    """What the renderer draws and how (sizes in metres)."""

    marking_width: float = 0.25
    """Width of lane and edge lines (a little wider than real ones so they survive 64 px)."""
    dash_length: float = 3.0
    dash_gap: float = 6.0
    edge_inset: float = 0.2
    """Distance of the continuous edge lines' centre from the road edge."""
    shoulder_width: float = 1.2
    draw_distance: float = 160.0
    """Road and cars further than this along the road / from the camera are not drawn."""
    body_height: float = 0.8
    cabin_height: float = 0.65
    cabin_length: float = 0.55
    """Cabin length as a fraction of the car's length."""
    cabin_inset: float = 0.12
    """Cabin side inset from the body sides [m]."""
    glass: RGB = (35, 45, 60)
    """Window colour, mixed into the cabin's vertical faces."""
    shade_top: float = 1.0
    shade_end: float = 0.8
    """Front and rear faces."""
    shade_side: float = 0.62
    anti_alias: bool = True
    """Anti-aliased polygon edges (cv2.LINE_AA); False = cv2.LINE_8."""
    subpixel_bits: int = 4
    """Fixed-point fraction bits passed to cv2.fillPoly."""
    hill_seed: int = 7
    hill_distance: float = 400.0
    """Distance [m] used to fog the hill silhouette."""
    sky_gradient_deg: float = 35.0
    """Elevation at which the sky reaches its zenith colour."""


# A box's corners in the car's frame: bottom rear-right, rear-left, front-left, front-right, then
# the same on top. The faces a camera above the ground can see: top, rear, front, left, right.
_BOX_FACES = ((4, 5, 6, 7), (0, 1, 5, 4), (3, 2, 6, 7), (1, 2, 6, 5), (0, 3, 7, 4))
# Polygons of a car: body faces, cabin faces (corners + 8), two tail lamps (corners 16-23).
_CAR_FACES = np.array(_BOX_FACES + tuple(tuple(i + 8 for i in f) for f in _BOX_FACES)
                      + ((16, 17, 18, 19), (20, 21, 22, 23)))


_LAMP_OFF = (120, 20, 20)
_LAMP_ON = (255, 40, 30)


def clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Clip a polygon (K, 3) in optical coordinates to z >= near (Sutherland-Hodgman, one plane).

    Works for non-convex polygons too (the clipped part gets edges along the plane, which project
    off-screen for anything the camera looks down on). Returns (M, 3), M = 0 if nothing is left.
    """
    z = poly[:, 2]
    inside = z >= near
    if inside.all():
        return poly
    if not inside.any():
        return poly[:0]
    nxt = np.concatenate([poly[1:], poly[:1]])
    z_next = nxt[:, 2]
    crossing = inside != np.concatenate([inside[1:], inside[:1]])
    t = np.where(crossing, (near - z) / np.where(crossing, z_next - z, 1.0), 0.0)
    cut = poly + t[:, None] * (nxt - poly)
    cut[:, 2] = np.where(crossing, near, cut[:, 2])
    both = np.stack([poly, cut], axis=1).reshape(-1, 3)
    keep = np.stack([inside, crossing], axis=1).reshape(-1)
    return both[keep]


def row_resample(uv: np.ndarray, height: int):
    """Insert a vertex wherever a polygon edge crosses an integer pixel row inside the image.

    cv2.fillPoly keeps x sub-pixel but rounds every vertex's y to a whole row, which shifts a long,
    shallow edge sideways by up to |dx/dy| / 2 px (several pixels for a road edge near the image's
    bottom corners) depending on where its vertices happen to lie. With a vertex on every row the
    edge is exact where the rows are sampled. Rows -1..height are resampled; the rest is off-screen.

    :param uv: one polygon (K, 2), or M polygons of K vertices (M, K, 2)
    :return: the resampled polygon (K', 2), or a list of M of them
    """
    single = uv.ndim == 2
    polys = uv[None] if single else uv
    m, k = polys.shape[:2]
    a = polys.reshape(-1, 2)
    b = np.concatenate([polys[:, 1:], polys[:, :1]], axis=1).reshape(-1, 2)
    ya, yb = a[:, 1], b[:, 1]
    lo = np.maximum(np.floor(np.minimum(ya, yb)) + 1.0, -1.0)
    hi = np.minimum(np.ceil(np.maximum(ya, yb)) - 1.0, float(height))
    n = np.maximum(hi - lo + 1.0, 0.0).astype(np.int64)          # rows inserted per edge
    total = int(n.sum())
    if total == 0:
        return polys[0] if single else list(polys)
    e = np.repeat(np.arange(m * k), n)
    first = np.cumsum(n) - n
    j = np.arange(total) - np.repeat(first, n)
    rows = np.where((yb > ya)[e], lo[e] + j, hi[e] - j)         # in order from a to b
    t = (rows - ya[e]) / (yb[e] - ya[e])
    inserted = np.stack([a[e, 0] + t * (b[e, 0] - a[e, 0]), rows], axis=1)
    out = np.empty((m * k + total, 2))
    at = np.arange(m * k) + first                                # where vertex i goes
    keep = np.ones(len(out), dtype=bool)
    keep[at] = False
    out[at] = a
    out[keep] = inserted
    if single:
        return out
    ends = at.reshape(m, k)[1:, 0]                               # polygon i + 1 starts here
    return np.split(out, ends)


def _mix(a, b, t: float) -> np.ndarray:
    return np.asarray(a, dtype=np.float64) * (1.0 - t) + np.asarray(b, dtype=np.float64) * t


class CameraRenderer:
    """Renders rgb8 (H, W, 3) frames of a :class:`RoadGeometry` and its traffic from the ego."""

    def __init__(self, camera: PinholeCamera, appearance: Appearance | None = None,
                 road: RoadGeometry | None = None, cfg: RenderConfig | None = None):
        self.camera = camera
        self.cfg = cfg or RenderConfig()
        self._line = cv2.LINE_AA if self.cfg.anti_alias else cv2.LINE_8
        self._scale = float(1 << self.cfg.subpixel_bits)
        self._rays = camera.pixel_rays()
        self.appearance: Appearance = appearance or Appearance()
        self.road: RoadGeometry | None = None
        self._prepare_appearance()
        if road is not None:
            self.set_road(road)

    # -- per-scenario preparation ---------------------------------------------------------------
    def set_appearance(self, appearance: Appearance) -> None:
        self.appearance = appearance
        self._prepare_appearance()

    def _prepare_appearance(self) -> None:
        ap, cam, cfg = self.appearance, self.camera, self.cfg
        rays = self._rays
        elev = np.degrees(np.arcsin(np.clip(rays[..., 2], -1.0, 1.0)))
        self._elev = elev
        ground = rays[..., 2] < -1e-9
        self._ground_mask = ground
        t = np.clip(elev / cfg.sky_gradient_deg, 0.0, 1.0)[..., None] ** 0.8
        sky = np.asarray(ap.sky_horizon, dtype=np.float64) * (1 - t) + np.asarray(ap.sky_zenith) * t
        bg = np.where(ground[..., None], np.asarray(ap.ground, dtype=np.float64), sky)
        self._background = np.clip(np.rint(bg), 0, 255).astype(np.uint8)
        rows = np.nonzero(ground.any(axis=1))[0]
        self._ground_row = int(rows[0]) if len(rows) else cam.cfg.height
        sky_rows = np.nonzero(~ground.all(axis=1))[0]
        self._sky_rows = slice(0, int(sky_rows[-1]) + 1 if len(sky_rows) else 0)
        # Ground lighting per pixel: out = img * M + A (rows from _ground_row down).
        g = slice(self._ground_row, cam.cfg.height)
        r = rays[g]
        with np.errstate(divide='ignore', invalid='ignore'):
            t_hit = np.where(r[..., 2] < -1e-9, -cam.t_base_optical[2] / r[..., 2], np.inf)
        gx = cam.t_base_optical[0] + t_hit * r[..., 0]
        gy = cam.t_base_optical[1] + t_hit * r[..., 1]
        gain = self._gain(gx, gy)
        fog = self._fog_fraction(t_hit)
        hit = np.isfinite(t_hit)
        mul = np.where(hit, gain * (1.0 - fog), 1.0)
        add = np.where(hit[..., None], fog[..., None] * np.asarray(ap.fog, dtype=np.float64), 0.0)
        self._light_identity = bool(np.allclose(mul, 1.0) and np.allclose(add, 0.0))
        self._light_mul = mul[..., None].astype(np.float32)
        self._light_add = add.astype(np.float32)
        # Hills: elevation profile over world azimuth, seeded.
        rng = np.random.default_rng(cfg.hill_seed)
        self._hill_phase = rng.uniform(0, 2 * np.pi, size=3)
        fog_h = 1.0 - math.exp(-ap.fog_density * cfg.hill_distance)
        self._hill_color = np.clip(np.rint(_mix(ap.hills, ap.fog, fog_h)), 0, 255).astype(np.uint8)
        self._deg_per_row = math.degrees(1.0 / cam.fy)
        mid = cam.cfg.height // 2
        # Azimuth of every column (base_link, + = left) along the horizon row.
        self._col_az = np.arctan2(rays[mid, :, 1], rays[mid, :, 0])

    def _gain(self, xb, yb) -> np.ndarray:
        """Light gain of a lit surface at base_link ground position (xb, yb)."""
        ap = self.appearance
        xb = np.asarray(xb, dtype=np.float64)
        gain = np.full(np.shape(xb), ap.brightness)
        if ap.headlights > 0.0:
            ahead = np.clip(xb - 1.5, 0.0, None)   # from just behind the front bumper
            with np.errstate(invalid='ignore', over='ignore'):
                cone = np.exp(-np.square(np.asarray(yb) / (0.35 * ahead + 1.0)))
                fall = np.exp(-ahead / 20.0) * (xb > 1.5)
            gain = gain + ap.headlights * np.nan_to_num(cone * fall)
        return gain

    def _fog_fraction(self, dist) -> np.ndarray:
        d = np.asarray(dist, dtype=np.float64)
        if self.appearance.fog_density <= 0.0:
            return np.zeros(np.shape(d))
        return 1.0 - np.exp(-self.appearance.fog_density * np.where(np.isfinite(d), d, 1e9))

    def set_road(self, road: RoadGeometry) -> None:
        """Precompute the road's world geometry: strip edges and dash quads (map frame)."""
        self.road = road
        cfg = self.cfg
        # Straights need only their end points (extra collinear vertices only add rounding noise);
        # arcs are approximated by 2 m chords.
        s = road.sample_s(math.inf, 2.0)
        self._strip_s = s
        hw, mw = road.half_width, cfg.marking_width
        e_out = hw - cfg.edge_inset + 0.5 * mw

        def edge(lat):
            x, y, _ = road.pose(s, np.full(s.shape, lat))
            return np.stack([x, y], axis=1)

        # (inner lat, outer lat) pairs of each strip; the polygon is inner forward, outer back.
        self._strips = {
            'shoulder_l': (edge(hw), edge(hw + cfg.shoulder_width)),
            'shoulder_r': (edge(-hw), edge(-hw - cfg.shoulder_width)),
            'road': (edge(hw), edge(-hw)),
            'edge_l': (edge(e_out), edge(e_out - mw)),
            'edge_r': (edge(-e_out), edge(-e_out + mw)),
        }
        period = cfg.dash_length + cfg.dash_gap
        starts = np.arange(0.0, road.length - cfg.dash_length, period)
        quads, s0 = [], []
        for j in range(1, road.lanes):
            lat = hw - j * road.lane_width
            a = np.repeat(starts, 4)
            ds = np.tile([0.0, cfg.dash_length, cfg.dash_length, 0.0], len(starts))
            dl = np.tile([0.5 * mw, 0.5 * mw, -0.5 * mw, -0.5 * mw], len(starts))
            x, y, _ = road.pose(a + ds, lat + dl)
            quads.append(np.stack([x, y], axis=1).reshape(-1, 4, 2))
            s0.append(starts)
        self._dashes = np.concatenate(quads) if quads else np.zeros((0, 4, 2))
        self._dash_s = np.concatenate(s0) if s0 else np.zeros(0)

    # -- per-frame helpers ------------------------------------------------------------------------
    def _world_to_optical(self, ego, xy: np.ndarray, z) -> np.ndarray:
        """Map-frame points (..., 2) at heights z -> optical coordinates (..., 3)."""
        ex, ey, eyaw = ego
        c, s = math.cos(eyaw), math.sin(eyaw)
        dx, dy = xy[..., 0] - ex, xy[..., 1] - ey
        base = np.stack([c * dx + s * dy, -s * dx + c * dy,
                         np.broadcast_to(np.asarray(z, dtype=np.float64), dx.shape)], axis=-1)
        return (base - self.camera.t_base_optical) @ self.camera.R_base_optical

    def _project(self, pts_opt: np.ndarray) -> np.ndarray:
        """Optical points (..., 3) with z >= near -> float pixel coordinates (..., 2)."""
        cam = self.camera
        z = pts_opt[..., 2]
        return np.stack([cam.fx * pts_opt[..., 0] / z + cam.cx,
                         cam.fy * pts_opt[..., 1] / z + cam.cy], axis=-1)

    def _fixed(self, uv: np.ndarray) -> np.ndarray:
        """Float pixel coordinates -> cv2 fixed-point int32 (far off-screen ones clamped)."""
        lim = 2.0e5   # px; keeps OpenCV's internal fixed-point arithmetic in range
        return np.ascontiguousarray(np.rint(np.clip(uv, -lim, lim) * self._scale), dtype=np.int32)

    def _pixels(self, uv: np.ndarray) -> np.ndarray:
        """Fixed-point polygon for cv2, long edges resampled on pixel rows (see row_resample)."""
        if uv[:, 1].max() - uv[:, 1].min() > 2.0:
            uv = row_resample(uv, self.camera.cfg.height)
        return self._fixed(uv)

    def _polygon(self, poly_opt: np.ndarray) -> np.ndarray | None:
        """Near-clip, project and convert one optical polygon; None if nothing is in front."""
        p = clip_near(poly_opt, self.camera.cfg.near)
        if len(p) < 3:
            return None
        return self._pixels(self._project(p))

    def _fill(self, img, polys_opt, color) -> None:
        """Clip optical polygons to the near plane, project and fill them in one colour."""
        out = [q for q in (self._polygon(p) for p in polys_opt) if q is not None]
        if out:
            cv2.fillPoly(img, out, _cv_color(color), self._line, self.cfg.subpixel_bits)

    def _draw_hills(self, img, yaw: float) -> None:
        ap = self.appearance
        if ap.hill_height_deg <= 0.0 or self._sky_rows.stop == 0:
            return
        az = yaw + self._col_az
        p = self._hill_phase
        h = ap.hill_height_deg * (0.55 + 0.25 * np.sin(3 * az + p[0]) + 0.13 * np.sin(7 * az + p[1])
                                  + 0.07 * np.sin(13 * az + p[2]))
        rows = self._sky_rows
        # Coverage of each sky pixel by the silhouette, anti-aliased over one pixel's elevation.
        cover = np.clip((h[None, :] - self._elev[rows]) / self._deg_per_row + 0.5, 0.0, 1.0)
        cover[self._ground_mask[rows]] = 0.0
        if cover.any():
            sky = img[rows].astype(np.float32)
            c = cover[..., None].astype(np.float32)
            hill = self._hill_color.astype(np.float32)
            img[rows] = (sky + c * (hill - sky) + 0.5).astype(np.uint8)

    def _draw_ground(self, img, ego, s_ego: float) -> None:
        cfg = self.cfg
        s = self._strip_s
        i0 = max(int(np.searchsorted(s, s_ego - 10.0)) - 1, 0)
        i1 = min(int(np.searchsorted(s, s_ego + cfg.draw_distance)) + 1, len(s))
        if i1 - i0 >= 2:
            ap = self.appearance
            colors = {'shoulder_l': ap.shoulder, 'shoulder_r': ap.shoulder, 'road': ap.road,
                      'edge_l': ap.edge_marking, 'edge_r': ap.edge_marking}
            for name, (inner, outer) in self._strips.items():
                poly = np.concatenate([inner[i0:i1], outer[i0:i1][::-1]])
                self._fill(img, [self._world_to_optical(ego, poly, 0.0)], colors[name])
        sel = (self._dash_s > s_ego - 10.0) & (self._dash_s < s_ego + cfg.draw_distance)
        if np.any(sel):
            quads = self._world_to_optical(ego, self._dashes[sel], 0.0)  # (M, 4, 3)
            near = self.camera.cfg.near
            z = quads[..., 2]
            front = (z >= near).all(axis=1)
            uv = self._project(quads[front])
            tall = (uv[..., 1].max(axis=1) - uv[..., 1].min(axis=1)) > 2.0
            polys = list(self._fixed(uv[~tall]))
            if tall.any():
                polys += [self._fixed(q) for q in row_resample(uv[tall], self.camera.cfg.height)]
            for q in quads[~front & (z >= near).any(axis=1)]:
                p = self._polygon(q)
                if p is not None:
                    polys.append(p)
            if polys:
                cv2.fillPoly(img, polys, _cv_color(self.appearance.marking), self._line,
                             cfg.subpixel_bits)

    def _apply_ground_light(self, img) -> None:
        if self._light_identity:
            return
        g = img[self._ground_row:]
        lit = g.astype(np.float32) * self._light_mul + self._light_add
        np.clip(lit, 0.0, 255.0, out=lit)
        g[...] = (lit + 0.5).astype(np.uint8)

    def _car_geometry(self, length: np.ndarray, width: np.ndarray):
        """Car-frame corners (N, 24, 3) of body (0-7), cabin (8-15) and tail lamps (16-23)."""
        cfg = self.cfg
        n = len(length)
        hl, hw = 0.5 * length, 0.5 * width
        chl, chw, ccx = 0.5 * cfg.cabin_length * length, hw - cfg.cabin_inset, -0.08 * length
        z0, z1, z2 = 0.0, cfg.body_height, cfg.body_height + cfg.cabin_height
        pts = np.empty((n, 24, 3))
        for k, (cx, ax, ay, lo, hi) in enumerate(((0.0, hl, hw, z0, z1), (ccx, chl, chw, z1, z2))):
            sx = np.stack([cx - ax, cx - ax, cx + ax, cx + ax], axis=1)
            sy = np.stack([-ay, ay, ay, -ay], axis=1)
            for j, z in enumerate((lo, hi)):
                sl = slice(8 * k + 4 * j, 8 * k + 4 * j + 4)
                pts[:, sl, 0], pts[:, sl, 1], pts[:, sl, 2] = sx, sy, z
        rear = -hl - 0.01
        for j, (ya, yb) in enumerate(((hw - 0.45, hw - 0.1), (-hw + 0.1, -hw + 0.45))):
            sl = slice(16 + 4 * j, 20 + 4 * j)
            pts[:, sl, 0] = rear[:, None]
            pts[:, sl, 1] = np.stack([ya, yb, yb, ya], axis=1)
            pts[:, sl, 2] = (0.45, 0.45, 0.68, 0.68)
        return pts, (hl, hw, chl, chw, ccx, z1, z2)

    def _draw_vehicles(self, img, ego, vehicles: np.ndarray, colors: np.ndarray) -> None:
        cfg, cam, ap = self.cfg, self.camera, self.appearance
        ex, ey, eyaw = ego
        c, s = math.cos(eyaw), math.sin(eyaw)
        mx, my, mz = cam.t_base_optical
        cam_w = np.array([ex + c * mx - s * my, ey + s * mx + c * my])
        rel = vehicles[:, :2] - cam_w
        dist = np.hypot(rel[:, 0], rel[:, 1])
        fwd = c * rel[:, 0] + s * rel[:, 1]
        keep = (dist < cfg.draw_distance) & (fwd > -0.5 * vehicles[:, 3] - vehicles[:, 4])
        order = np.nonzero(keep)[0]
        if len(order) == 0:
            return
        order = order[np.argsort(-dist[order], kind='stable')]   # painter: far to near
        V, dist, fwd, rel = vehicles[order], dist[order], fwd[order], rel[order]
        cols = np.asarray(colors, dtype=np.float64).reshape(-1, 3)[order]
        x, y, yaw, length, width = V.T
        cv, sv = np.cos(yaw), np.sin(yaw)
        # The camera in every car's frame: exact back-face culling of the boxes.
        ccx = cv * -rel[:, 0] + sv * -rel[:, 1]
        ccy = -sv * -rel[:, 0] + cv * -rel[:, 1]
        loc, (hl, hw, chl, chw, cbx, z1, z2) = self._car_geometry(length, width)
        wx = x[:, None] + cv[:, None] * loc[..., 0] - sv[:, None] * loc[..., 1]
        wy = y[:, None] + sv[:, None] * loc[..., 0] + cv[:, None] * loc[..., 1]
        opt = self._world_to_optical(ego, np.stack([wx, wy], axis=-1), loc[..., 2])
        near = cam.cfg.near
        front = opt[..., 2] >= near
        uv = self._project(np.where(front[..., None], opt, np.array([0.0, 0.0, 1.0])))
        vis = np.stack([
            np.full(len(V), mz > z1), ccx < -hl, ccx > hl, ccy > hw, ccy < -hw,        # body
            np.full(len(V), mz > z2), ccx < cbx - chl, ccx > cbx + chl, ccy > chw, ccy < -chw,
            ccx < -hl, ccx < -hl], axis=1)                                            # lamps
        # Colours (N, 12, 3): shade x light gain at the car x fog by distance.
        xb, yb = fwd + mx, -s * rel[:, 0] + c * rel[:, 1] + my
        gain = self._gain(xb, yb)[:, None, None]
        fog = self._fog_fraction(dist)[:, None, None]
        glass = _mix(cols, cfg.glass, 0.75)
        e, sd = cfg.shade_end, cfg.shade_side
        base = np.stack([cols, cols * e, cols * e, cols * sd, cols * sd,
                         cols, glass * e, glass * e, glass * sd, glass * sd], axis=1)
        lit = base * gain
        if ap.tail_lights > 0:   # lit lamps are emissive: only the fog dims them
            lamp = np.broadcast_to(_mix(_LAMP_OFF, _LAMP_ON, min(ap.tail_lights, 1.0)),
                                   (len(V), 2, 3))
        else:                    # unlit lamps: dark red glass, lit like the body
            lamp = np.asarray(_LAMP_OFF, dtype=np.float64) * e * gain[:, :, 0:1].repeat(2, 1)
        lit = np.concatenate([lit, lamp], axis=1)
        lit = lit * (1.0 - fog) + np.asarray(ap.fog, dtype=np.float64) * fog
        lit = np.clip(lit, 0, 255).tolist()
        # Per face: wholly in front of the near plane? taller than 2 rows (resample)?
        face_uv = uv[:, _CAR_FACES]                                     # (N, 12, 4, 2)
        simple = front[:, _CAR_FACES].all(axis=-1)
        simple &= (face_uv[..., 1].max(axis=-1) - face_uv[..., 1].min(axis=-1)) <= 2.0
        fixed = self._fixed(face_uv)
        bits, line = cfg.subpixel_bits, self._line
        for n, f in zip(*np.nonzero(vis)):   # row-major: car by car, far to near
            if simple[n, f]:
                poly = fixed[n, f]
            else:
                poly = self._polygon(opt[n, _CAR_FACES[f]])
                if poly is None:
                    continue
            cv2.fillPoly(img, [poly], lit[n][f], line, bits)

    # -- public -----------------------------------------------------------------------------------
    def render(self, ego_x: float, ego_y: float, ego_yaw: float,
               vehicles: np.ndarray | None = None, colors: np.ndarray | None = None,
               s_ego: float | None = None) -> np.ndarray:
        """One rgb8 frame (H, W, 3) uint8 from the ego pose (map frame).

        :param vehicles: (N, 5) other vehicles in the map frame: x, y, yaw, length, width
        :param colors: (N, 3) their body colours (RGB); default: the appearance palette in turn
        :param s_ego: the ego's arc length on the road if known (saves a lookup)
        """
        ego = (float(ego_x), float(ego_y), float(ego_yaw))
        img = self._background.copy()
        self._draw_hills(img, ego[2])
        if self.road is not None:
            if s_ego is None:
                s_ego = float(self.road.locate(ego[0], ego[1])[0])
            self._draw_ground(img, ego, s_ego)
        self._apply_ground_light(img)
        if vehicles is not None and len(vehicles):
            vehicles = np.asarray(vehicles, dtype=np.float64).reshape(-1, 5)
            if colors is None:
                pal = self.appearance.vehicle_colors
                colors = np.array([pal[i % len(pal)] for i in range(len(vehicles))])
            self._draw_vehicles(img, ego, vehicles, np.asarray(colors))
        return img


def _cv_color(color) -> tuple[float, float, float]:
    """A colour as cv2 wants it: a float tuple in the image's channel order (RGB here)."""
    c = np.asarray(color, dtype=np.float64)
    return float(c[0]), float(c[1]), float(c[2])
