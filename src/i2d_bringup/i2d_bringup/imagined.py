"""``imagined.png`` of ``drive --imagine``: the world model's futures at the end of a drive, beside
what really happened. The ROS-free part: which frames and plans to keep, which point to show, the
plans to imagine, the picture. ``drive_client.DriveClient`` feeds :class:`StepFrames` from the
graph and asks the ``diffdreamer`` node (``world_model/imagine``) for the futures.

The point shown: policy step t, H policy steps before the end of the last episode driven (the last
row is the episode's final tick, which has a frame but no plan, as in the world model's training
clips with ``episode_ends``, ``i2d_world_model.dataset``); its context is the P + 1 frames of steps
t-P .. t (an episode shorter than that repeats its first frame, as ``pad_start`` does). The world
model imagines steps t+1 .. t+H for four plans: constant dY to the left, straight, constant dY to
the right, and the plan the planner published at step t; every request uses the same seed, so the
rows differ by their plan only. Row 0 holds the frames that were recorded.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

TURN_DY = 0.3636
"""|dY| per policy step (m) of the constant left and right plans: the second-largest bin of the
paper's 11 (centres +-0.0909 .. +-0.4545 m), 3.3 m over H = 9 m, about one lane change."""


@dataclass
class PolicyStep:
    """One row: a plan_due tick (or the episode's final tick) with its camera frame."""
    stamp: int
    """Stamp (ns of simulation time) shared by the tick's status, frame and plan."""
    tick: int
    """StepStatus.step: the tick's index in its episode."""
    frame: Any
    """The camera frame, as the caller gave it (a sensor_msgs/Image from the graph)."""
    plan: Any = None
    """The planner's plan of this step (nav_msgs/Path), None on the final tick or where none arrived."""
    final: bool = False
    """The episode's final tick (terminated or truncated)."""


class StepFrames:
    """The last ``keep`` policy steps of the episode being driven, matched by stamp.

    Statuses, frames and plans arrive on separate topics in any order (on an episode's final tick
    the frame comes before the status); frames wait in a small buffer of the ``recent`` latest until
    their status says whether they are a policy step's."""

    def __init__(self, keep: int, recent: int = 64):
        self.keep = int(keep)
        self.recent = int(recent)
        self._frames: dict[int, Any] = {}               # stamp -> frame, not yet matched
        self._plans: dict[int, Any] = {}                # stamp -> plan
        self.reset()

    def reset(self) -> None:
        """A new episode (its first status arrived): forget the steps kept. Frames and plans not
        yet matched stay: their stamps are unique, and the new episode's first frame may have come
        before its status."""
        self._due: dict[int, tuple[int, bool]] = {}     # stamp -> (tick, final), statuses not yet matched
        self._steps: dict[int, PolicyStep] = {}

    def on_status(self, stamp: int, tick: int, plan_due: bool, final: bool) -> None:
        if not (plan_due or final):
            return
        if stamp in self._frames:
            self._add(PolicyStep(stamp, int(tick), self._frames.pop(stamp), final=bool(final)))
        else:
            self._due[stamp] = (int(tick), bool(final))
            _trim(self._due, self.recent)

    def on_frame(self, stamp: int, frame: Any) -> None:
        if stamp in self._due:
            tick, final = self._due.pop(stamp)
            self._add(PolicyStep(stamp, tick, frame, final=final))
        else:
            self._frames[stamp] = frame
            _trim(self._frames, self.recent)

    def on_plan(self, stamp: int, plan: Any) -> None:
        self._plans[stamp] = plan
        _trim(self._plans, self.keep + self.recent)

    def _add(self, step: PolicyStep) -> None:
        self._steps[step.stamp] = step
        while len(self._steps) > self.keep:
            del self._steps[min(self._steps)]

    def has_final(self) -> bool:
        """The episode's final tick (its frame and status) is kept."""
        return any(s.final for s in self._steps.values())

    def steps(self) -> list[PolicyStep]:
        """The kept policy steps in stamp order, each with its plan where one arrived."""
        out = [self._steps[s] for s in sorted(self._steps)]
        for s in out:
            if s.plan is None and not s.final:
                s.plan = self._plans.get(s.stamp)
        return out


def _trim(d: dict, n: int) -> None:
    while len(d) > n:
        del d[min(d)]


@dataclass
class Point:
    """The policy step shown and the rows around it (indices into the kept steps)."""
    t: int
    """Index of step t (the current frame of the context)."""
    context: list[int]
    """P + 1 indices, oldest first (repeated first index where the episode is too short)."""
    future: list[int]
    """Indices of the recorded steps t+1 .. t+H (fewer where the episode ended sooner)."""


def choose_point(n_steps: int, past_frames: int, horizon: int) -> Point:
    """Step t = H steps before the last one (the episode's final tick), or the first step when the
    episode is shorter; ValueError without any step."""
    if n_steps < 1:
        raise ValueError('no policy step with a camera frame was received')
    t = max(0, n_steps - 1 - horizon)
    context = [max(0, i) for i in range(t - past_frames, t + 1)]
    future = list(range(t + 1, min(t + horizon, n_steps - 1) + 1))
    return Point(t, context, future)


def constant_plan(dy: float, horizon: int, dx: float = 1.0) -> np.ndarray:
    """(H, 2) waypoints in base_link of a plan holding one dY: x = dx*(1..H), y = dy*(1..H)."""
    k = np.arange(1, horizon + 1, dtype=np.float64)
    return np.stack([dx * k, dy * k], axis=1)


@dataclass
class Imagined:
    """One imagined row: its plan and what the world model answered."""
    label: str
    waypoints: np.ndarray
    """(H, 2) waypoints in base_link at step t."""
    planner: bool = False
    """The planner's own plan (sent as it was published) rather than a constant one."""
    frames: np.ndarray | None = None
    """(H, h, w, 3) uint8, None where the request failed."""
    rewards: list[float] = field(default_factory=list)
    error: str = ''


def plan_rows(horizon: int, planner_waypoints: np.ndarray | None, planner_label: str) -> list[Imagined]:
    """The rows to imagine: left, straight, right and (where it is known) the planner's plan."""
    rows = [Imagined(f'left: dY +{TURN_DY:.2f} m/step', constant_plan(TURN_DY, horizon)),
            Imagined('straight: dY 0', constant_plan(0.0, horizon)),
            Imagined(f'right: dY -{TURN_DY:.2f} m/step', constant_plan(-TURN_DY, horizon))]
    if planner_waypoints is not None:
        wp = np.asarray(planner_waypoints, dtype=np.float64)
        dy = np.diff(wp[:, 1], prepend=0.0)
        rows.append(Imagined(f"{planner_label}'s plan, dY:\n" + ' '.join(f'{v:+.1f}' for v in dy), wp, planner=True))
    return rows


def resize(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(h, w, 3) uint8 to (height, width) = size (area interpolation)."""
    if frame.shape[:2] == tuple(size):
        return frame
    import cv2
    return cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)


def draw(path: Path, context: Sequence[np.ndarray], future: Sequence[np.ndarray], rows: Sequence[Imagined],
         title: str, horizon: int, ends_episode: bool = False, scale: int = 2) -> None:
    """The picture: row 0 the recorded context (P + 1 frames) and the H recorded future frames,
    then one row per imagined plan (its H frames under the recorded ones). Frames are shown at the
    world model's size, each pixel ``scale`` x ``scale``. ``ends_episode``: the last recorded frame
    is the episode's final tick (marked 'end': a policy step cut short)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    h, w = rows[0].frames.shape[1:3] if rows and rows[0].frames is not None else context[-1].shape[:2]
    n_ctx = len(context)
    gap, sep = 2, 8                       # px between tiles, extra px between context and future
    cols = n_ctx + horizon
    width = cols * (w + gap) + sep
    height = (1 + len(rows)) * (h + gap)
    canvas = np.full((height, width, 3), 255, np.uint8)
    missing = np.full((h, w, 3), 225, np.uint8)    # a recorded or imagined frame that is not there

    def x0(c: int) -> int:
        return c * (w + gap) + (sep if c >= n_ctx else 0)

    def put(r: int, c: int, img: np.ndarray | None) -> None:
        y = r * (h + gap)
        canvas[y:y + h, x0(c):x0(c) + w] = missing if img is None else resize(img, (h, w))

    for c, img in enumerate(context):
        put(0, c, img)
    for k in range(horizon):
        put(0, n_ctx + k, future[k] if k < len(future) else None)
    for r, row in enumerate(rows, start=1):   # (its context is row 0's: left white)
        for k in range(horizon):
            put(r, n_ctx + k, None if row.frames is None else row.frames[k])
    if scale > 1:
        canvas = canvas.repeat(scale, 0).repeat(scale, 1)

    dpi = 100
    fig = plt.figure(figsize=(canvas.shape[1] / dpi + 3.4, canvas.shape[0] / dpi + 0.9), dpi=dpi)
    ax = fig.add_axes([3.2 / (canvas.shape[1] / dpi + 3.4), 0.35 / (canvas.shape[0] / dpi + 0.9),
                       canvas.shape[1] / dpi / (canvas.shape[1] / dpi + 3.4),
                       canvas.shape[0] / dpi / (canvas.shape[0] / dpi + 0.9)])
    ax.imshow(canvas, interpolation='nearest')
    ax.set_xticks([(x0(c) + w / 2) * scale for c in range(cols)])
    names = [f't{c - n_ctx + 1:+d}' if c != n_ctx - 1 else 't' for c in range(cols)]
    if ends_episode and future:
        names[n_ctx + len(future) - 1] += '\n(end)'
    ax.set_xticklabels(names, fontsize=7)
    ax.set_yticks([(r * (h + gap) + h / 2) * scale for r in range(1 + len(rows))])
    labels = ['recorded (context | what happened)']
    for row in rows:
        extra = (f'\nsum of predicted rewards {sum(row.rewards):+.2f}' if row.frames is not None
                 else f'\nfailed: {row.error[:60]}')
        labels.append(row.label + extra)
    ax.set_yticklabels(labels, fontsize=7)
    ax.tick_params(length=0)
    for s in ax.spines.values():
        s.set_visible(False)
    ax.set_title(title, fontsize=8, loc='left')
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def write_summary(path: Path, info: dict[str, Any], rows: Sequence[Imagined],
                  future: Sequence[np.ndarray]) -> dict[str, Any]:
    """``imagined.json``: the point, each row's plan (dY per step), predicted rewards and mean
    absolute pixel error (0-255) of each imagined frame against the recorded one where there is one."""
    out = dict(info)
    out['rows'] = []
    for row in rows:
        dy = np.diff(np.asarray(row.waypoints)[:, 1], prepend=0.0)
        entry: dict[str, Any] = {'label': row.label, 'dy': [round(float(v), 4) for v in dy]}
        if row.frames is None:
            entry['error'] = row.error
        else:
            entry['rewards'] = [round(float(r), 4) for r in row.rewards]
            entry['mae_vs_recorded'] = [
                round(float(np.abs(row.frames[k].astype(np.float32)
                                   - resize(future[k], row.frames.shape[1:3]).astype(np.float32)).mean()), 2)
                for k in range(min(len(future), len(row.frames)))]
        out['rows'].append(entry)
    path.write_text(json.dumps(out, indent=2))
    return out
