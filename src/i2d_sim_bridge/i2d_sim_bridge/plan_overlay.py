"""A plan drawn on the camera frame it was made from: the one drawing that ``evaluate --video``
(``i2d_policy.evaluate.plan_video``), ``drive --video`` and the live view (``foxglove_view``) share.

ROS-free (numpy + PIL). The plan's waypoints are in ``base_link`` at the frame's instant (the
``plan`` topic's convention, INTERFACES.md); they are projected on the ground (z = 0) with the
:class:`~i2d_sim_bridge.camera.PinholeCamera` that drew the frame, from the ego's origin to the
last waypoint, as a magenta line with a yellow circle on each waypoint. The frame is enlarged by
an integer ``scale`` (nearest neighbour: the simulator's frames are 64 x 64 or so) first.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .camera import CameraConfig, PinholeCamera

__all__ = ['camera_for', 'draw_plan', 'overlay_scale']

PLAN_COLOR = (255, 40, 200)
WAYPOINT_COLOR = (255, 255, 0)


def camera_for(height: int, width: int, k: Any = None) -> PinholeCamera:
    """The bridge's camera for a frame of ``height`` x ``width``: the default mount and pitch, and
    the intrinsics ``k`` (3 x 3 or the 9 row-major values of a CameraInfo's K) where given."""
    cfg = CameraConfig(width=int(width), height=int(height))
    if k is not None:
        kk = np.asarray(k, dtype=np.float64).reshape(3, 3)
        if np.all(np.isfinite(kk)) and kk[0, 0] > 0 and kk[1, 1] > 0:
            cfg = CameraConfig(width=int(width), height=int(height), fx=float(kk[0, 0]), fy=float(kk[1, 1]),
                               cx=float(kk[0, 2]), cy=float(kk[1, 2]))
    return PinholeCamera(cfg)


def overlay_scale(height: int, target: int = 256) -> int:
    """The integer enlargement that brings a frame of ``height`` rows to about ``target``."""
    return max(1, int(round(target / max(1, int(height)))))


def draw_plan(frame: np.ndarray, waypoints: np.ndarray | None, camera: PinholeCamera | None = None,
              scale: int = 1, label: str = ''):
    """The frame (h, w, 3) uint8 enlarged ``scale`` times with the plan drawn on it, as a PIL RGB
    image (``np.asarray`` of it is (h * scale, w * scale, 3) uint8).

    ``waypoints``: (H, 2) x, y in base_link (m), or None for the frame alone; non-finite ones and
    those behind the camera are left out. ``camera``: the camera of the frame (default: the
    bridge's default camera at the frame's size). ``label``: text in the top-left corner."""
    from PIL import Image, ImageDraw

    img_np = np.asarray(frame, dtype=np.uint8)
    h, w = img_np.shape[:2]
    scale = max(1, int(scale))
    img = Image.fromarray(img_np).convert('RGB')
    if scale > 1:
        img = img.resize((w * scale, h * scale), Image.NEAREST)
    draw = None
    if waypoints is not None:
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        cam = camera or PinholeCamera(CameraConfig(width=int(w), height=int(h)))
        pts = np.concatenate([np.zeros((1, 3)), np.c_[wp, np.zeros(len(wp))]])
        with np.errstate(invalid='ignore'):
            uv, depth = cam.project(pts)
        ok = (depth > 0.05) & np.all(np.isfinite(uv), axis=1)
        xy = [((u + 0.5) * scale, (v + 0.5) * scale) for (u, v), good in zip(uv, ok) if good]
        draw = ImageDraw.Draw(img)
        if len(xy) > 1:
            draw.line(xy, fill=PLAN_COLOR, width=max(2, scale // 3))
        r = max(2, scale // 3)
        for x, y in xy[1:]:
            draw.ellipse((x - r, y - r, x + r, y + r), outline=WAYPOINT_COLOR, width=1)
    if label:
        draw = draw or ImageDraw.Draw(img)
        draw.text((3, 2), label, fill=(255, 255, 255))
    return img
