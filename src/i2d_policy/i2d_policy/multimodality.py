"""The DPA's multi-modality, as the paper's figure shows it: many plans from one context.

    python -m i2d_policy.multimodality --checkpoint C (or --random-init) --scenario test_traffic \\
        --seed S --samples N --out docs/img/dpa/multimodality.png

1. Drive the scenario (seed S) with a scripted path, the lane centre held by the PID follower
   (``PathFollower.hold_lane``) at the ego's speed, pushing the camera frame of every ``plan_due``
   tick into the DPA's frame context (frames one policy step apart, as the node does), until a
   car is at most ``--gap`` m ahead in the ego's lane (centre to centre) and the context holds
   P + 1 real frames. With a slow car ahead, going left and going right are both good answers.
2. From that one fixed state, sample N plans with different seeds (``plan_seed(S, i)``) and
   ``--eta`` > 0 (stochastic DDIM: the policy's own distribution).
3. Carry each plan from base_link into the map frame and draw it top-down over the road (lane
   lines, the ego, the other cars), with the P + 1 context frames below.
4. Count the modes. THE RULE: the final lateral offset of a plan is the lateral road coordinate
   of its last waypoint minus the centre of the ego's lane (+ = left); it is 'left' if above
   ``keep_fraction`` x lane width, 'right' if below minus that, else 'keep' (default 0.25: 1 m on
   a 4 m lane, where a 2 m wide car's side reaches the lane line). The number of modes is the
   number of non-empty classes. A finer count is also printed: 1-D gap clusters of the sorted
   offsets, split wherever two neighbours are more than ``--cluster-gap`` m apart.

An untrained (random-init) actor makes the picture meaningless; its title says so.
"""
from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from i2d_common.graceful_stop import entry_point

from .dpa_policy_node import DPAPlanner, DPAPlannerConfig, plan_seed

MODES = ('left', 'keep', 'right')
MODE_COLOURS = {'left': 'tab:blue', 'keep': 'dimgray', 'right': 'tab:red'}


# ------------------------------------------------------------------------------ mode counting
@dataclass
class ModeCount:
    """Result of :func:`classify_modes`."""

    labels: list[str]
    """Per plan: 'left', 'keep' or 'right'."""
    counts: dict[str, int]
    """Plans per class, every class present (0 if empty)."""
    threshold: float
    """|offset| above this (m) is a lane-change mode."""

    @property
    def n_modes(self) -> int:
        """Number of non-empty classes."""
        return sum(1 for v in self.counts.values() if v > 0)

    def summary(self) -> str:
        return (f'{self.n_modes} mode(s): ' + ', '.join(f'{m} {self.counts[m]}' for m in MODES)
                + f' (|final offset| > {self.threshold:.2f} m = lane change)')


def classify_modes(final_offsets, lane_width: float, keep_fraction: float = 0.25) -> ModeCount:
    """Final lateral offsets (m, + = left, from the ego lane's centre) -> left / keep / right.

    See the module docstring for the rule. Raises ValueError on NaN or a bad lane width/fraction.
    """
    off = np.asarray(final_offsets, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(off)):
        raise ValueError('final offsets must be finite')
    if not (lane_width > 0 and 0 < keep_fraction < 1):
        raise ValueError(f'need lane_width > 0 and 0 < keep_fraction < 1, got {lane_width}, {keep_fraction}')
    thr = keep_fraction * lane_width
    labels = ['left' if v > thr else 'right' if v < -thr else 'keep' for v in off]
    return ModeCount(labels=labels, counts={m: labels.count(m) for m in MODES}, threshold=thr)


def gap_clusters(values, min_gap: float) -> list[tuple[float, float, int]]:
    """1-D clusters of ``values``: sorted, split where neighbours differ by more than ``min_gap``.

    Returns ``[(low, high, count), ...]`` from the most negative (right) to the most positive.
    """
    v = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
    if v.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(v) > min_gap) + 1
    return [(float(c[0]), float(c[-1]), int(c.size)) for c in np.split(v, cuts)]


def to_map(waypoints: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """(..., H, 2) points in base_link of the pose (x, y, yaw) -> the map frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    wp = np.asarray(waypoints, dtype=np.float64)
    return np.stack([x + c * wp[..., 0] - s * wp[..., 1], y + s * wp[..., 0] + c * wp[..., 1]], axis=-1)


# ------------------------------------------------------------------------------ the scene
@dataclass
class Scene:
    """The fixed context and what the picture needs of the simulator at that instant."""

    frames: list[np.ndarray]
    """The P + 1 context frames, oldest first."""
    ego: tuple[float, float, float]
    """(x, y, yaw) in map."""
    traffic: np.ndarray
    """(N, 5) x, y, yaw, length, width of the other cars in map."""
    ego_size: tuple[float, float]
    lead_gap: float | None
    """Centre-to-centre distance to the car ahead in the ego's lane (m), None if none."""
    lane_index: int
    step: int


def drive_to_context(planner: DPAPlanner, scenario: str, seed: int, gap: float,
                     max_policy_steps: int = 60):
    """Drive ``scenario`` holding the lane until a car is within ``gap`` m ahead; returns
    ``(env, Scene)`` with the planner's context filled (see the module docstring)."""
    from i2d_control.path_tracking import FollowerConfig, PathFollower
    from i2d_sim_bridge.camera import CameraConfig
    from i2d_sim_bridge.driving_env import DrivingEnv, EnvConfig

    h, w = planner.image_size
    env = DrivingEnv(EnvConfig(camera=CameraConfig(width=w, height=h)), scenario=scenario)
    frame, status = env.reset(seed=seed)
    follower = PathFollower(FollowerConfig(target_speed=env.scenario.ego_speed))
    planner.reset()
    frames: list[np.ndarray] = []
    need = planner.context_length + 1
    dt = env.config.dt
    lead = None
    while True:
        if status.terminated or status.truncated:
            raise RuntimeError(f'the episode ended ({status.end_reason}) before a context was taken: '
                               'try another --seed or a larger --gap')
        if status.plan_due:
            frame = env.render()
            planner.push(frame)
            frames = (frames + [frame])[-need:]
            lead = lead_gap(env.traffic_in_base_link(), status.lane_width)
            if len(frames) >= need and (lead is not None and lead <= gap
                                        or status.step >= max_policy_steps * env.config.ticks_per_policy_step):
                break
        speed, yaw_rate = follower.hold_lane(status.lane_offset, status.heading_error, status.speed, dt)
        _, status = env.step(speed, yaw_rate, render=False)
    e = env.ego
    ego_vehicle = env.highway_env.vehicle
    scene = Scene(frames=frames, ego=(e.x, e.y, e.yaw), traffic=env.traffic_in_map(),
                  ego_size=(float(ego_vehicle.LENGTH), float(ego_vehicle.WIDTH)), lead_gap=lead,
                  lane_index=int(status.lane_index), step=int(status.step))
    return env, scene


def lead_gap(traffic_base_link: np.ndarray, lane_width: float) -> float | None:
    """x of the nearest car ahead whose centre is within half a lane of the ego's line, else None."""
    t = np.asarray(traffic_base_link, dtype=np.float64).reshape(-1, 5)
    ahead = t[(t[:, 0] > 0) & (np.abs(t[:, 1]) < 0.5 * lane_width)]
    return float(ahead[:, 0].min()) if len(ahead) else None


def final_offsets(env, waypoints_map: np.ndarray, lane_index: int) -> np.ndarray:
    """Lateral road coordinate of each plan's last waypoint minus the ego lane's centre (m)."""
    geom = env.road_geometry
    end = waypoints_map[:, -1]
    _, lat = geom.locate(end[:, 0], end[:, 1])
    return np.asarray(lat, dtype=np.float64) - float(geom.lane_center(lane_index))


# ------------------------------------------------------------------------------ drawing
def _box(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]]) * (length, width)
    return np.stack([x + c * corners[:, 0] - s * corners[:, 1], y + s * corners[:, 0] + c * corners[:, 1]], 1)


def draw(out: Path, env, scene: Scene, plans_map: np.ndarray, modes: ModeCount, title: str,
         behind: float = 8.0, ahead: float = 22.0) -> None:
    """Top-down figure (road, cars, plans coloured by mode) with the context frames below."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    geom = env.road_geometry
    s_ego, _ = geom.locate(scene.ego[0], scene.ego[1])
    s = np.linspace(float(s_ego) - behind, float(s_ego) + ahead, 120)
    n_frames = len(scene.frames)
    fig = plt.figure(figsize=(10, 6.2))
    grid = fig.add_gridspec(2, n_frames, height_ratios=(3.2, 1.0), hspace=0.25, wspace=0.05)
    ax = fig.add_subplot(grid[0, :])
    half = geom.half_width
    left = np.stack(geom.pose(s, half)[:2], 1)
    right = np.stack(geom.pose(s, -half)[:2], 1)
    ax.add_patch(Polygon(np.vstack([left, right[::-1]]), closed=True, color='0.85', zorder=0))
    for k in range(geom.lanes + 1):  # lane lines: outer edges solid, between lanes dashed
        lat = half - k * geom.lane_width
        xy = np.stack(geom.pose(s, lat)[:2], 1)
        outer = k in (0, geom.lanes)
        ax.plot(xy[:, 0], xy[:, 1], color='0.3' if outer else 'white', lw=2 if outer else 1.5,
                ls='-' if outer else (0, (4, 4)), zorder=1)
    for i, (x, y, yaw, length, width) in enumerate(scene.traffic):
        ax.add_patch(Polygon(_box(x, y, yaw, length, width), closed=True, color='forestgreen', zorder=3,
                             label='other cars' if i == 0 else None))
    ax.add_patch(Polygon(_box(*scene.ego, *scene.ego_size), closed=True, color='black', zorder=4, label='ego'))
    start = np.array(scene.ego[:2])
    for label in MODES:
        idx = [i for i, m in enumerate(modes.labels) if m == label]
        for j, i in enumerate(idx):
            xy = np.vstack([start, plans_map[i]])
            ax.plot(xy[:, 0], xy[:, 1], color=MODE_COLOURS[label], alpha=0.45, lw=1.4, zorder=5,
                    label=f'{label} ({len(idx)})' if j == 0 else None)
            ax.plot(*plans_map[i, -1], 'o', color=MODE_COLOURS[label], ms=3, zorder=6)
    ax.set_aspect('equal')
    pad = 1.5
    ax.set_xlim(min(left[:, 0].min(), right[:, 0].min()), max(left[:, 0].max(), right[:, 0].max()))
    ax.set_ylim(min(left[:, 1].min(), right[:, 1].min()) - pad, max(left[:, 1].max(), right[:, 1].max()) + pad)
    ax.set_xlabel('map x (m)')
    ax.set_ylabel('map y (m, left)')
    ax.set_title(title, fontsize=10)
    ax.legend(loc='upper left', fontsize=8, ncol=5, framealpha=0.9)
    for k, frame in enumerate(scene.frames):
        fa = fig.add_subplot(grid[1, k])
        fa.imshow(frame, interpolation='nearest')
        fa.set_xticks([])
        fa.set_yticks([])
        lag = n_frames - 1 - k
        fa.set_title('t' if lag == 0 else f't-{lag}', fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches='tight')
    plt.close(fig)


# ------------------------------------------------------------------------------ command
@entry_point('multimodality')
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument('--checkpoint', help='a DPA checkpoint (DiffusionPolicyActor.save)')
    src.add_argument('--random-init', action='store_true', help='an untrained paper-size actor')
    ap.add_argument('--scenario', default='test_traffic')
    ap.add_argument('--seed', type=int, default=0, help='scenario seed and base seed of the samples')
    ap.add_argument('--samples', type=int, default=32, help='N plans from the one context')
    ap.add_argument('--eta', type=float, default=1.0, help='DDIM eta of the samples (> 0: stochastic)')
    ap.add_argument('--gap', type=float, default=9.0,
                    help='take the context once a car is this close ahead in the ego lane (m, centre to centre)')
    ap.add_argument('--keep-fraction', type=float, default=0.25,
                    help="|final offset| <= this x lane width is 'keep'")
    ap.add_argument('--cluster-gap', type=float, default=1.0, help='m between neighbouring gap clusters')
    ap.add_argument('--denoising-steps', type=int, default=0, help="K (0 = the checkpoint's)")
    ap.add_argument('--fast-path', default='traced', help='DPAPlanner fast_path')
    ap.add_argument('--out', type=Path, default=Path('docs/img/dpa/multimodality.png'))
    args = ap.parse_args(argv)
    if args.samples < 1:
        ap.error('--samples must be >= 1')
    if args.eta <= 0:
        print('multimodality: warning: eta = 0 is deterministic DDIM; only the initial noise differs')
    os.environ.setdefault('XDG_RUNTIME_DIR', f'/tmp/i2d-runtime-{os.getuid()}')
    os.makedirs(os.environ['XDG_RUNTIME_DIR'], mode=0o700, exist_ok=True)

    planner = DPAPlanner(DPAPlannerConfig(checkpoint=args.checkpoint or '', allow_random_init=args.random_init,
                                          denoising_steps=args.denoising_steps, eta=args.eta,
                                          fast_path=args.fast_path, warmup=1))
    print(f'multimodality: {planner.describe()}')
    env, scene = drive_to_context(planner, args.scenario, args.seed, args.gap)
    gap_txt = f'car {scene.lead_gap:.1f} m ahead' if scene.lead_gap is not None else 'no car ahead in the lane'
    print(f'multimodality: context of {len(scene.frames)} frames at step {scene.step}, {gap_txt}')
    state = planner.state()
    bins = np.stack([planner.sample(state, plan_seed(args.seed, i)) for i in range(args.samples)])
    waypoints = planner.action_space.bins_to_waypoints(bins)  # (N, H, 2) base_link
    plans_map = to_map(waypoints, *scene.ego)
    offsets = final_offsets(env, plans_map, scene.lane_index)
    lane_width = env.scenario.lane_width
    modes = classify_modes(offsets, lane_width, args.keep_fraction)
    clusters = gap_clusters(offsets, args.cluster_gap)
    untrained = ' [RANDOM-INIT actor: untrained, meaningless]' if args.random_init else ''
    title = (f'DPA: {args.samples} plans from one context (eta {args.eta:g}, K={planner.n_steps}), '
             f'{args.scenario} seed {args.seed}, {gap_txt}\n'
             f'left {modes.counts["left"]}, keep {modes.counts["keep"]}, right {modes.counts["right"]}'
             f' -> {modes.n_modes} mode(s){untrained}')
    draw(args.out, env, scene, plans_map, modes, title)
    env.close()
    print(f'multimodality: {args.samples} samples: {modes.summary()}')
    print(f'multimodality: counts left={modes.counts["left"]} keep={modes.counts["keep"]} '
          f'right={modes.counts["right"]} modes={modes.n_modes}')
    print(f'multimodality: {len(clusters)} gap cluster(s) of the final offsets (> {args.cluster_gap:g} m apart): '
          + ', '.join(f'[{lo:+.2f}, {hi:+.2f}] m x{n}' for lo, hi, n in clusters))
    print(f'multimodality: wrote {args.out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
