"""``drive --video``: an MP4 per episode of the camera frames at each policy step with the plan
made there drawn on them (:func:`i2d_sim_bridge.plan_overlay.draw_plan`, the drawing of
``evaluate --video`` and the live view), at 4 policy steps per second.

:class:`EpisodeVideo` rides on ``drive``'s own node: it subscribes ``camera/image_raw``, ``plan``
and ``sim/status`` and keeps the policy-step frames and plans of the episode being driven
(:class:`~i2d_bringup.imagined.StepFrames`, matched by stamp); :meth:`EpisodeVideo.write` writes
them with OpenCV's VideoWriter (``mp4v``), or as a GIF (PIL) where that cannot open.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import imagined

FPS = 4.0
HEIGHT = 256
"""About this many pixels high: the frames are enlarged by a whole factor."""
KEEP = 100_000
"""Policy steps kept per episode at most (a 500 m route is ~500)."""


class EpisodeVideo:
    def __init__(self, node, qos):
        from nav_msgs.msg import Path as PathMsg
        from sensor_msgs.msg import Image

        from i2d_common.stamps import stamp_to_ns
        from i2d_interfaces.msg import StepStatus

        self.steps = imagined.StepFrames(KEEP)
        self.episode = None
        node.create_subscription(Image, 'camera/image_raw',
                                 lambda m: self.steps.on_frame(stamp_to_ns(m.header.stamp), m), qos)
        node.create_subscription(PathMsg, 'plan', lambda m: self.steps.on_plan(stamp_to_ns(m.header.stamp), m), qos)
        node.create_subscription(StepStatus, 'sim/status', self._on_status, qos)
        self._ns = stamp_to_ns

    def _on_status(self, msg) -> None:
        if msg.episode != self.episode:
            self.steps.reset()
            self.episode = msg.episode
        self.steps.on_status(self._ns(msg.header.stamp), msg.step, msg.plan_due, msg.terminated or msg.truncated)

    def frames(self) -> list[np.ndarray]:
        """The episode's pictures so far: each policy step's frame with its plan (the final tick's
        frame alone)."""
        from i2d_common.image import image_to_numpy
        from i2d_sim_bridge.plan_overlay import camera_for, draw_plan, overlay_scale

        out, cam = [], None
        for k, step in enumerate(self.steps.steps()):
            frame = image_to_numpy(step.frame, 'rgb8')
            h, w = frame.shape[:2]
            cam = cam or camera_for(h, w)
            wp = None
            if step.plan is not None and step.plan.poses:
                wp = np.array([[p.pose.position.x, p.pose.position.y] for p in step.plan.poses])
            label = f'step {k}' + (' (end)' if step.final else '')
            out.append(np.asarray(draw_plan(frame, wp, cam, overlay_scale(h, HEIGHT), label)))
        return out

    def write(self, path: Path) -> Path | None:
        """Write the episode's video to ``path`` (.mp4; .gif where OpenCV cannot write MP4); returns
        the file written, or None without frames."""
        frames = self.frames()
        if not frames:
            return None
        path = Path(path)
        import cv2

        h, w = frames[0].shape[:2]
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'mp4v'), FPS, (w, h))
        if writer.isOpened():
            try:
                for f in frames:
                    writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
            finally:
                writer.release()
            return path
        from PIL import Image

        gif = path.with_suffix('.gif')
        images = [Image.fromarray(f).convert('P', palette=Image.ADAPTIVE) for f in frames]
        images[0].save(gif, format='GIF', save_all=True, append_images=images[1:], duration=int(1000 / FPS), loop=0)
        return gif
