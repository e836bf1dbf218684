"""World-model training clips from recorded rosbags (paper III-B, "Training of DiffDreamer"), ROS-free.

    ds = BagClipDataset('data/bags', past_frames=5, horizon=9, size=(64, 64))
    item = ds[i]   # {'frames': (P+1+H, 3, h, w) uint8, 'trajectory': (H, 2) float32,
                   #  'rewards': (H,) float32, 'terminations': (H,) float32 0/1}
                   #  -> DiffDreamer.loss after default collation

Alignment (NOTES.md section 5, at the policy-step spacing):
- A policy step starts on a `plan_due` tick of `sim/status` (every `ticks_per_policy_step` ticks).
  Its frame is the `camera/image_raw` message with the tick's stamp, its action the `plan`
  (nav_msgs/Path, H poses in base_link) with the same stamp, as (H, 2) waypoints (x, y) in metres.
- Its reward is the sum of the per-tick `StepStatus.reward` of the ticks *after* the plan_due tick
  up to and including the next plan_due tick: StepStatus.reward is the reward of the transition that
  led to its tick, so the ticks s+1 .. s+T (T = ticks_per_policy_step) hold the rewards earned while
  the action of tick s was driven. A policy step cut short by the episode's end sums the ticks it has.
- Episode ends: the bridge never marks an episode's final tick plan_due, but publishes its frame
  (before the final status). That tick gets a row of its own (`plan_due` False, no plan), flagged
  `terminated` (collision, off-road) or `truncated` (route end, time limit) from its StepStatus, and
  the last policy step before it (`ends_episode`) has the reward of its shortened window, ticks
  s+1 .. the final tick: the same step SimPolicyEnv makes when an episode ends inside a policy step.
- Its pose is the `odom` message with the tick's stamp (map -> base_link: x, y, yaw).
- A clip at policy step t holds the frames of steps t-P .. t+H, its trajectory and the rewards of
  steps t .. t+H-1 (reward k led to future frame k). The trajectory (`trajectory=`) is either
  'plan': the plan of step t, what the policy asked for, or
  'driven': the poses of steps t+1 .. t+H in step t's base_link as (H, 2) waypoints, where the ego
  actually went while the frames were recorded (it replans every step and the follower lags, so
  beyond a step or two the plan of step t is not what the future frames show). Every one of those
  steps lies in one episode (same `StepStatus.episode`, steps increasing from the episode's step
  0) and has its frame; step t has its plan (and steps t .. t+H their poses, for 'driven') and
  its reward window is complete. With `episode_ends=True` the last step of a clip may also be the
  episode's shortened final step, so that frame t+H is the final tick's: the only clips in which
  an episode ends (the termination head's positives), with the collision penalty in their last reward.
- Terminations: `terminations[k]` = 1 where the row of future frame k is a terminated episode's
  final tick, i.e. the episode terminated during future step k (only ever k = H, see above).
- Episode starts (`pad_start=True`): clips may also start at steps t < P of an episode that was
  recorded from its start (tick 0); the missing past frames repeat the episode's first frame, as
  SimPolicyEnv's windows do at an episode's start. Without it an episode needs P+1+H steps to give
  a clip at all, and the quickest collisions (test_traffic: 11-13 steps) never appear.
- Crashes sooner than H steps ahead (`pad_end=True`): clips may also run past the final tick of an
  episode that *terminated* (collision, off-road) at step e < t+H. Their future rows after e repeat
  the final tick's frame (the trajectory stays the plan of step t; a 'driven' path stays at the
  final pose), their rewards after e are 0 and their terminations are 1 from step e on: the end is
  absorbing, as imagination treats it (an imagined episode stops at its first end). Without it no
  clip holds a crash in the first H steps after a step t, and a learning policy's quick exits from
  the road (half of a random DPA's episodes end within 10 steps) never reach the termination head.
  Truncated episodes (time limit, route end) are never padded: nothing ended there.

Loading: each bag is decoded once into `<cache_dir>/<bag name>-<key>.npz` (plan_due frames uint8 at
the recorded size, plans, poses, rewards, episode ids, ticks, stamps); the key hashes the bag's file sizes
and mtimes, so a re-recorded bag is decoded again and an unchanged one never. A bag that cannot be
read (corrupt, truncated, no metadata) is reported with `logging.warning` naming it and skipped;
the other bags are used.
"""
from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from i2d_common.geometry import quaternion_to_yaw
from i2d_control.path_tracking import transform_path

log = logging.getLogger(__name__)

CACHE_VERSION = 3
IMAGE_TOPIC = 'camera/image_raw'
STATUS_TOPIC = 'sim/status'
PLAN_TOPIC = 'plan'
ODOM_TOPIC = 'odom'
TRAJECTORY_SOURCES = ('plan', 'driven')

__all__ = ['BagClipDataset', 'BagSteps', 'bag_cache_key', 'clip_rows', 'decode_bag', 'driven_waypoints',
           'episode_segments', 'find_bags', 'load_bag_steps', 'resize_frames', 'valid_clip_starts']


@dataclass
class BagSteps:
    """The policy steps of one bag, in tick order (N = plan_due ticks found, plus every episode's final
    tick, which is never plan_due)."""

    name: str
    """The bag's folder name."""
    frames: np.ndarray
    """(N, h, w, 3) uint8 camera frames of the plan_due ticks (zeros where `has_frame` is False)."""
    has_frame: np.ndarray
    """(N,) bool: a camera frame with the tick's stamp was recorded."""
    plans: np.ndarray
    """(N, H, 2) float32 plan waypoints (x, y) in base_link (zeros where `has_plan` is False)."""
    has_plan: np.ndarray
    """(N,) bool: a plan with the tick's stamp was recorded."""
    poses: np.ndarray
    """(N, 3) float64 ego pose (x, y, yaw) in the odom message's frame (zeros where `has_pose` is False)."""
    has_pose: np.ndarray
    """(N,) bool: an odom message with the tick's stamp was recorded (bags without `odom`: all False)."""
    rewards: np.ndarray
    """(N,) float32 reward of the policy step: sum of StepStatus.reward over ticks (s, next plan_due],
    or (s, the episode's final tick] where the episode ended first."""
    reward_complete: np.ndarray
    """(N,) bool: every tick of the reward window was recorded (the next plan_due tick was reached)."""
    ends_episode: np.ndarray
    """(N,) bool: the reward window ended at its episode's final tick (terminated or truncated):
    the policy step during which the episode ended."""
    plan_due: np.ndarray
    """(N,) bool: the row is a plan_due tick (False: an episode's final tick)."""
    terminated: np.ndarray
    """(N,) bool: the row is the final tick of an episode that terminated (StepStatus.terminated)."""
    truncated: np.ndarray
    """(N,) bool: the row is the final tick of an episode that was truncated (StepStatus.truncated)."""
    episode: np.ndarray
    """(N,) int64 StepStatus.episode."""
    tick: np.ndarray
    """(N,) int64 StepStatus.step (tick index inside the episode)."""
    stamp: np.ndarray
    """(N,) int64 header stamp in ns."""

    def __len__(self) -> int:
        return len(self.stamp)


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _image_array(msg) -> np.ndarray:
    """(h, w, 3) uint8 from a rosbags-deserialized sensor_msgs/Image (rgb8/bgr8), cv_bridge style."""
    h, w = int(msg.height), int(msg.width)
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    step = int(msg.step) or len(data) // max(h, 1)
    if msg.encoding not in ('rgb8', 'bgr8'):
        raise ValueError(f'unsupported image encoding {msg.encoding!r}')
    img = data[:h * step].reshape(h, step)[:, :w * 3].reshape(h, w, 3)
    if msg.encoding == 'bgr8':
        img = img[:, :, ::-1]
    return np.ascontiguousarray(img)


def find_bags(root: str | os.PathLike) -> list[Path]:
    """Bag folders (those with a metadata.yaml) at or below `root`, sorted; `.partial` ones excluded."""
    root = Path(root)
    if (root / 'metadata.yaml').exists():
        return [root]
    return sorted(p.parent for p in root.rglob('metadata.yaml') if not p.parent.name.endswith('.partial'))


def bag_cache_key(bag: str | os.PathLike) -> str:
    """Hash of the names, sizes and mtimes of the bag's files (a changed bag gets a new key)."""
    h = hashlib.sha1(f'v{CACHE_VERSION}'.encode())
    for f in sorted(Path(bag).iterdir()):
        if f.is_file():
            st = f.stat()
            h.update(f'{f.name}:{st.st_size}:{st.st_mtime_ns};'.encode())
    return h.hexdigest()[:16]


def decode_bag(bag: str | os.PathLike) -> BagSteps:
    """Read one bag and align frames, plans and statuses of its plan_due ticks by stamp."""
    from rosbags.highlevel import AnyReader

    bag = Path(bag)
    statuses: list[tuple[int, int, int, bool, float, bool, bool]] = []  # (stamp, episode, tick, plan_due,
    #                                                                 reward, terminated, truncated)
    images: dict[int, np.ndarray] = {}
    plans: dict[int, np.ndarray] = {}
    poses: dict[int, tuple[float, float, float]] = {}
    wanted = (IMAGE_TOPIC, STATUS_TOPIC, PLAN_TOPIC, ODOM_TOPIC)
    with AnyReader([bag]) as reader:  # message definitions come from the bag
        conns = [c for c in reader.connections if c.topic.lstrip('/') in wanted]
        topics = {c.topic.lstrip('/') for c in conns}
        missing = {IMAGE_TOPIC, STATUS_TOPIC, PLAN_TOPIC} - topics  # odom is optional
        if missing:
            raise ValueError(f'topics missing: {sorted(missing)}')
        for conn, _t, raw in reader.messages(connections=conns):
            topic = conn.topic.lstrip('/')
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = _stamp_ns(msg.header)
            if topic == STATUS_TOPIC:
                statuses.append((stamp, int(msg.episode), int(msg.step), bool(msg.plan_due), float(msg.reward),
                                 bool(msg.terminated), bool(msg.truncated)))
            elif topic == IMAGE_TOPIC:
                images[stamp] = _image_array(msg)
            elif topic == ODOM_TOPIC:
                p = msg.pose.pose
                poses[stamp] = (float(p.position.x), float(p.position.y), quaternion_to_yaw(p.orientation))
            else:
                plans[stamp] = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses],
                                        dtype=np.float32)
    statuses.sort(key=lambda s: s[0])  # tick order; clock continues across episodes
    frame_shape = next(iter(images.values())).shape if images else (0, 0, 3)
    horizon = max((len(p) for p in plans.values()), default=0)
    rows = []
    for i, (stamp, ep, tick, due, _r, term, trunc) in enumerate(statuses):
        if not (due or term or trunc):
            continue
        # reward window: ticks after this one, same episode, up to and including the next plan_due
        # (or the episode's final tick)
        total, complete, ends = 0.0, False, False
        for stamp2, ep2, tick2, due2, r2, term2, trunc2 in statuses[i + 1:]:
            if ep2 != ep or tick2 <= tick:
                break  # episode boundary (final tick not recorded): the window is cut short
            total += r2
            ends = term2 or trunc2
            if due2:
                complete = True
            if due2 or ends:
                break
        rows.append((stamp, ep, tick, total, complete, ends, due, term, trunc))
    n = len(rows)
    out = BagSteps(
        name=bag.name,
        frames=np.zeros((n, *frame_shape), np.uint8), has_frame=np.zeros(n, bool),
        plans=np.zeros((n, horizon, 2), np.float32), has_plan=np.zeros(n, bool),
        poses=np.zeros((n, 3), np.float64), has_pose=np.zeros(n, bool),
        rewards=np.array([r[3] for r in rows], np.float32), reward_complete=np.array([r[4] for r in rows], bool),
        ends_episode=np.array([r[5] for r in rows], bool), plan_due=np.array([r[6] for r in rows], bool),
        terminated=np.array([r[7] for r in rows], bool), truncated=np.array([r[8] for r in rows], bool),
        episode=np.array([r[1] for r in rows], np.int64), tick=np.array([r[2] for r in rows], np.int64),
        stamp=np.array([r[0] for r in rows], np.int64))
    for k, (stamp, *_rest) in enumerate(rows):
        img = images.get(stamp)
        if img is not None and img.shape == frame_shape:
            out.frames[k], out.has_frame[k] = img, True
        plan = plans.get(stamp)
        if plan is not None and len(plan) == horizon:
            out.plans[k], out.has_plan[k] = plan, True
        pose = poses.get(stamp)
        if pose is not None:
            out.poses[k], out.has_pose[k] = pose, True
    return out


_FIELDS = ('frames', 'has_frame', 'plans', 'has_plan', 'poses', 'has_pose', 'rewards', 'reward_complete',
           'ends_episode', 'plan_due', 'terminated', 'truncated', 'episode', 'tick', 'stamp')


def load_bag_steps(bag: str | os.PathLike, cache_dir: str | os.PathLike | None) -> tuple[BagSteps, bool]:
    """(steps, from_cache): the cached decode of `bag` if its key matches, else decode and cache it."""
    bag = Path(bag)
    if cache_dir is None:
        return decode_bag(bag), False
    cache_dir = Path(cache_dir)
    path = cache_dir / f'{bag.name}-{bag_cache_key(bag)}.npz'
    if path.exists():
        try:
            with np.load(path) as z:
                return BagSteps(name=bag.name, **{k: z[k] for k in _FIELDS}), True
        except Exception as exc:  # a damaged cache file: decode again
            log.warning('world-model cache %s unreadable (%s); decoding %s again', path, exc, bag)
    steps = decode_bag(bag)
    cache_dir.mkdir(parents=True, exist_ok=True)
    for old in cache_dir.glob(f'{bag.name}-*.npz'):  # stale entries of this bag
        old.unlink(missing_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix='.npz.tmp')
    with os.fdopen(fd, 'wb') as f:
        np.savez(f, **{k: getattr(steps, k) for k in _FIELDS})
    os.replace(tmp, path)
    return steps, False


def resize_frames(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """(..., h, w, 3) uint8 -> (..., H', W', 3): box filter for integer down-factors, else nearest."""
    if size is None:
        return frames
    out_h, out_w = size
    h, w = frames.shape[-3:-1]
    if (h, w) == (out_h, out_w):
        return frames
    if h % out_h == 0 and w % out_w == 0:
        fh, fw = h // out_h, w // out_w
        x = frames.reshape(*frames.shape[:-3], out_h, fh, out_w, fw, 3).astype(np.float32)
        return np.round(x.mean(axis=(-4, -2))).astype(np.uint8)
    rows = (np.arange(out_h) * h // out_h)
    cols = (np.arange(out_w) * w // out_w)
    return frames[..., rows[:, None], cols[None, :], :]


class BagClipDataset(Dataset):
    """Clips (o_{t-P..t+H}, a_t, r_{t..t+H-1}) over the bags in a folder, indexed from memory.

    Args:
        bags: a folder holding bag folders (searched recursively), one bag folder, or a list of them.
        past_frames, horizon: P and H (WorldModelConfig.past_frames / horizon).
        size: (height, width) the frames are resized to, or None to keep the recorded size.
        cache_dir: where the per-bag .npz caches live (default `<folder>/.wm_cache`); None = no cache.
        stride: policy steps between the starts of consecutive clips.
        episodes: keep only clips whose (bag name, episode) is in this set (held-out splits).
        trajectory: 'plan' (the plan of step t) or 'driven' (the ego's recorded path over the
            horizon; needs `odom` in the bags, clips without every pose are skipped).
        episode_ends: also the clips whose last step is an episode's shortened final step (their
            last frame is the final tick's; the termination head's positives; module docstring).
        pad_start: also the clips starting at an episode's first P steps, the past padded with the
            episode's first frame (module docstring).
        pad_end: also the clips whose future runs past a terminated episode's final tick, padded
            with it as an absorbing end (module docstring; implies `episode_ends`).
    """

    def __init__(self, bags: str | os.PathLike | Sequence[str | os.PathLike], past_frames: int = 5,
                 horizon: int = 9, size: tuple[int, int] | None = None,
                 cache_dir: str | os.PathLike | None = 'auto', stride: int = 1,
                 episodes: set[tuple[str, int]] | None = None, trajectory: str = 'plan',
                 episode_ends: bool = False, pad_start: bool = False, pad_end: bool = False):
        if trajectory not in TRAJECTORY_SOURCES:
            raise ValueError(f'trajectory must be one of {TRAJECTORY_SOURCES}, got {trajectory!r}')
        self.trajectory_source = trajectory
        if isinstance(bags, (str, os.PathLike)):
            root = Path(bags)
            bag_list = find_bags(root)
            if cache_dir == 'auto':
                cache_dir = (root.parent if (root / 'metadata.yaml').exists() else root) / '.wm_cache'
        else:
            bag_list = [Path(b) for b in bags]
            if cache_dir == 'auto':
                cache_dir = (bag_list[0].parent / '.wm_cache') if bag_list else None
        self.past_frames, self.horizon, self.size = past_frames, horizon, size
        self.episode_ends, self.pad_start = bool(episode_ends) or bool(pad_end), bool(pad_start)
        self.pad_end = bool(pad_end)
        self.steps: list[BagSteps] = []
        self.skipped: list[str] = []
        self.cache_hits = 0
        for bag in bag_list:
            try:
                steps, hit = load_bag_steps(bag, cache_dir)
            except Exception as exc:  # corrupt / truncated / not a bag: report it, use the rest
                log.warning('skipping bag %s: %s: %s', bag, type(exc).__name__, exc)
                self.skipped.append(str(bag))
                continue
            self.cache_hits += int(hit)
            if len(steps) and steps.plans.shape[1] != horizon:
                log.warning('skipping bag %s: its plans have %d waypoints, the world model needs H = %d',
                            bag, steps.plans.shape[1], horizon)
                self.skipped.append(str(bag))
                continue
            self.steps.append(steps)
        self._first = [episode_segments(s) for s in self.steps]  # per bag: each row's episode's first row
        self._last = [episode_last_rows(s, f) for s, f in zip(self.steps, self._first)]
        self.index: list[tuple[int, int]] = []  # (bag, policy step t)
        for b, s in enumerate(self.steps):
            for t in valid_clip_starts(s, past_frames, horizon, need_poses=trajectory == 'driven',
                                       episode_ends=self.episode_ends, pad_start=self.pad_start,
                                       pad_end=self.pad_end)[::stride]:
                if episodes is None or (s.name, int(s.episode[t])) in episodes:
                    self.index.append((b, int(t)))

    def episode_keys(self) -> list[tuple[str, int]]:
        """Sorted (bag name, episode) pairs that have at least one clip."""
        return sorted({(self.steps[b].name, int(self.steps[b].episode[t])) for b, t in self.index})

    def __len__(self) -> int:
        return len(self.index)

    def rows(self, b: int, t: int) -> np.ndarray:
        """(P+1+H,) rows of bag b behind the clip at step t, with the padded start and end."""
        rows = (clip_rows(self.steps[b], t, self.past_frames, self.horizon, self._first[b]) if self.pad_start
                else np.arange(t - self.past_frames, t + self.horizon + 1))
        return np.minimum(rows, self._last[b][t]) if self.pad_end else rows

    def terminations(self, b: int, t: int) -> np.ndarray:
        """(H,) float32 termination targets of the clip at step t of bag b (1: the episode has
        terminated by that future step; with pad_end the end is absorbing)."""
        s, H = self.steps[b], self.horizon
        if not self.pad_end:
            return s.terminated[t + 1:t + H + 1].astype(np.float32)
        e = int(self._last[b][t])
        return ((np.arange(t + 1, t + H + 1) >= e) & bool(s.terminated[e])).astype(np.float32)

    def terminal_steps(self) -> int:
        """(clip, future step) pairs whose target is 'terminated' (the termination head's positives)."""
        return int(sum(self.terminations(b, t).sum() for b, t in self.index))

    def clip(self, i: int) -> dict[str, np.ndarray]:
        """Numpy clip i with its provenance: frames (F, h, w, 3), trajectory (of the dataset's source),
        plan, driven (None without poses), rewards, terminations (H,) float32 0/1, stamps, episode, bag, t
        (the index of its step t in the bag's BagSteps)."""
        b, t = self.index[i]
        s = self.steps[b]
        H = self.horizon
        sl = self.rows(b, t)
        fut = sl[-(H + 1):]   # rows of steps t .. t+H (the final tick repeated past a padded end)
        driven = driven_waypoints(s.poses[fut]) if s.has_pose[fut].all() else None
        traj = driven if self.trajectory_source == 'driven' else s.plans[t]
        n_real = int(np.sum(np.arange(t, t + H) < self._last[b][t])) if self.pad_end else H
        rewards = np.zeros(H, np.float32)
        rewards[:n_real] = s.rewards[t:t + n_real]
        return {'frames': resize_frames(s.frames[sl], self.size), 'trajectory': traj, 'plan': s.plans[t],
                'driven': driven, 'rewards': rewards, 'terminations': self.terminations(b, t), 'stamps': s.stamp[sl],
                'episode': int(s.episode[t]), 'bag': s.name, 't': t}

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        c = self.clip(i)
        return {'frames': torch.from_numpy(np.ascontiguousarray(c['frames'].transpose(0, 3, 1, 2))),
                'trajectory': torch.from_numpy(c['trajectory'].copy()),
                'rewards': torch.from_numpy(c['rewards'].copy()),
                'terminations': torch.from_numpy(c['terminations'])}


def driven_waypoints(poses: np.ndarray) -> np.ndarray:
    """(H + 1, 3) poses (x, y, yaw) of steps t .. t+H -> (H, 2) float32 positions of t+1 .. t+H in t's base_link."""
    return transform_path(poses[1:, :2], (0.0, 0.0, 0.0), poses[0]).astype(np.float32)  # odom frame -> base_link at t


def episode_segments(s: BagSteps) -> np.ndarray:
    """(N,) int64: the row index where each row's episode starts in the bag (a new episode where the
    episode id changes or the tick does not increase)."""
    first = np.zeros(len(s), np.int64)
    for j in range(1, len(s)):
        same = s.episode[j] == s.episode[j - 1] and s.tick[j] > s.tick[j - 1]
        first[j] = first[j - 1] if same else j
    return first


def episode_last_rows(s: BagSteps, first: np.ndarray | None = None) -> np.ndarray:
    """(N,) int64: the row index where each row's episode ends in the bag (its last row)."""
    first = episode_segments(s) if first is None else first
    last = np.arange(len(s), dtype=np.int64)
    for j in range(len(s) - 2, -1, -1):
        if first[j + 1] == first[j]:
            last[j] = last[j + 1]
    return last


def clip_rows(s: BagSteps, t: int, past_frames: int, horizon: int, first: np.ndarray) -> np.ndarray:
    """(P+1+H,) row indices of the clip at t, rows before its episode's first one replaced by that
    one (the padded start; `first` from episode_segments)."""
    return np.maximum(np.arange(t - past_frames, t + horizon + 1), first[t])


def valid_clip_starts(s: BagSteps, past_frames: int, horizon: int, need_poses: bool = False,
                      episode_ends: bool = False, pad_start: bool = False, pad_end: bool = False) -> np.ndarray:
    """Policy steps t whose clip t-P .. t+H lies in one episode with every frame, plan_t and rewards
    (and, with need_poses, the poses of t .. t+H). episode_ends: the last step's reward window may
    end at the episode's final tick instead of the next plan_due one. pad_start: t may be one of an
    episode's first P steps (the past padded with its first frame), if its first row is tick 0.
    pad_end: the clip may run past the final tick e < t+H of an episode that terminated (t < e),
    the rows after e repeating e (implies episode_ends)."""
    P, H = past_frames, horizon
    n = len(s)
    first = episode_segments(s)
    last = episode_last_rows(s, first)
    episode_ends = episode_ends or pad_end
    starts = []
    for t in range(0 if pad_start else P, n if pad_end else n - H):
        rows = np.arange(t - P, t + H + 1)
        if pad_start and t - P < first[t]:
            if s.tick[first[t]] != 0:
                continue  # the episode's start was not recorded: nothing to pad with
            rows = clip_rows(s, t, P, H, first)
        e = int(last[t])
        padded = pad_end and t + H > e
        if padded:
            if not (t < e and s.terminated[e]):
                continue  # only a terminated episode's end is absorbing; t itself needs a next step
            rows = np.minimum(rows, e)
        if rows[0] < 0 or not np.all(first[rows] == first[t]):
            continue  # crosses an episode boundary (or a reset inside one episode id)
        sl = rows
        k = min(t + H, e) - 1   # the clip's last real step: its reward window may end the episode
        last_ok = s.reward_complete[k] or (episode_ends and s.ends_episode[k])
        if not (s.has_frame[sl].all() and s.has_plan[t] and s.reward_complete[t:k].all() and last_ok):
            continue
        if need_poses and not s.has_pose[rows[-(H + 1):]].all():
            continue
        starts.append(t)
    return np.array(starts, dtype=np.int64)
