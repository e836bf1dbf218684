"""Render sample camera frames of every scenario into the docs.

    python -m i2d_sim_bridge.sample_frames --out docs/img/scenarios

For each scenario: ``<name>.png``, a contact sheet of front-camera frames (default 64x64, shown
2x with nearest-neighbour upscaling) taken every ``--every`` ticks while a scripted lane-keeping
driver overtakes slow cars, and ``<name>_topdown.png``, highway-env's own top-down view at the
middle frame. Deterministic: same arguments, same pictures.
"""
from __future__ import annotations

import argparse
import math
import os
import time

import cv2
import numpy as np

from i2d_common.graceful_stop import entry_point

from .camera import CameraConfig
from .driving_env import DrivingEnv, EnvConfig, TickStatus
from .scenarios import KMH, Scenario, get_scenario, scenario_names


class ScriptedDriver:
    """A lane-keeping driver that changes lanes to pass a slow car ahead (for pictures and tests).

    Yaw rate = road curvature x speed + k_heading (desired heading error - heading error), with the
    desired heading error atan(k_lat x lateral error) towards the target lane's centre. When every
    reachable lane is blocked it slows down behind the car ahead instead of hitting it.
    """

    def __init__(self, k_lat: float = 0.4, k_heading: float = 1.5, look_ahead: float = 16.0):
        self.k_lat, self.k_heading, self.look_ahead = k_lat, k_heading, look_ahead
        self.target_lane: int | None = None

    def _blocked(self, traffic: np.ndarray, lateral: float) -> bool:
        """A car up to look_ahead ahead (or alongside) with its centre within 3 m of ``lateral``."""
        if len(traffic) == 0:
            return False
        ahead = (traffic[:, 0] > -6.0) & (traffic[:, 0] < self.look_ahead)
        return bool(np.any(ahead & (np.abs(traffic[:, 1] - lateral) < 3.0)))

    def command(self, env: DrivingEnv, status: TickStatus) -> tuple[float, float]:
        """(speed, yaw rate) for the next tick."""
        geom, sc = env.road_geometry, env.scenario
        if self.target_lane is None:
            self.target_lane = status.lane_index
        traffic = env.traffic_in_base_link()
        # Lateral offsets (base_link, + = left) of the lane centres relative to the ego.
        lat_ego = float(geom.lane_center(status.lane_index)) + status.lane_offset
        here = float(geom.lane_center(self.target_lane)) - lat_ego
        if self._blocked(traffic, here):
            for cand in (self.target_lane - 1, self.target_lane + 1):
                if 0 <= cand < sc.lanes:
                    off = float(geom.lane_center(cand)) - lat_ego
                    if not self._blocked(traffic, off):
                        self.target_lane = cand
                        break
        err = float(geom.lane_center(self.target_lane)) - lat_ego
        speed = sc.ego_speed
        same = (np.abs(traffic[:, 1] - err) < 3.0) & (traffic[:, 0] > 0) if len(traffic) else []
        if np.any(same):   # keep a gap of >= 7 m (centre to centre) to the car ahead
            gap = float(np.min(traffic[same, 0]))
            speed *= min(max((gap - 7.0) / 5.0, 0.0), 1.0)
        s, _ = geom.locate(env.ego.x, env.ego.y)
        kappa = geom.pieces[int(geom.piece_index(s))].kappa
        desired = math.atan(self.k_lat * err)
        yaw_rate = kappa * status.speed + self.k_heading * (desired - status.heading_error)
        return speed, yaw_rate


def run_scenario(name: str, cfg: EnvConfig, seed: int, frames: int, every: int):
    """Drive one scenario; returns the captured frames, the top-down view and the last status."""
    env = DrivingEnv(cfg, scenario=name)
    frame, status = env.reset(seed=seed)
    driver = ScriptedDriver()
    shots, topdown = [frame], None
    mid = (frames // 2) * every
    for tick in range(1, (frames - 1) * every + 1):
        if status.terminated or status.truncated:
            break
        capture = tick % every == 0
        frame, status = env.step(*driver.command(env, status), render=capture)
        if capture:
            shots.append(frame)
        if tick == mid:
            topdown = env.render_topdown()
    if topdown is None:
        topdown = env.render_topdown()
    env.close()
    return shots, topdown, status


def contact_sheet(frames: list[np.ndarray], scale: int, columns: int, pad: int = 2) -> np.ndarray:
    """Frames side by side (wrapping after ``columns``), each upscaled ``scale`` x, on white."""
    h, w = frames[0].shape[:2]
    big = [cv2.resize(f, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST) for f in frames]
    rows = int(math.ceil(len(big) / columns))
    H, W = h * scale, w * scale
    sheet = np.full((rows * (H + pad) + pad, columns * (W + pad) + pad, 3), 255, np.uint8)
    for k, img in enumerate(big):
        r, c = divmod(k, columns)
        y0, x0 = pad + r * (H + pad), pad + c * (W + pad)
        sheet[y0:y0 + H, x0:x0 + W] = img
    return sheet


def _curves(sc: Scenario) -> str:
    arcs = [f'{"L" if s.turn_deg > 0 else "R"}{abs(s.turn_deg):g}° (r {s.radius:.0f} m)'
            for s in sc.segments if s.turn_deg]
    return ', '.join(arcs) if arcs else 'straight'


def scenario_table(names: list[str] | None = None) -> str:
    """The registry as a markdown table (docs/scenarios.md)."""
    rows = ['| scenario | lanes | route | road | curves | traffic | lighting / colours | purpose |',
            '|---|---|---|---|---|---|---|---|']
    for name in names or scenario_names():
        sc = get_scenario(name)
        lo, hi = (v / KMH for v in sc.traffic_speed)
        traffic = 'none' if sc.vehicles == 0 else \
            f'{sc.vehicles} at {lo:.0f}-{hi:.0f} km/h' if hi - lo > 1e-6 else \
            f'{sc.vehicles} at {lo:.0f} km/h'
        if sc.lead_gap is not None:
            traffic += f', first {sc.lead_gap:g} m ahead in the ego lane'
        rows.append(f'| `{name}` | {sc.lanes} x {sc.lane_width:g} m | {sc.route_length:g} m '
                    f'(limit {sc.time_limit:g} s) | {sc.road_length:g} m | {_curves(sc)} '
                    f'| {traffic} | {sc.appearance.label} | {sc.purpose} |')
    return '\n'.join(rows)


@entry_point('sample_frames')
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--out', default='docs/img/scenarios', help='output folder')
    ap.add_argument('--scenarios', nargs='*', default=None, help='names (default: all)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--frames', type=int, default=6, help='frames per contact sheet')
    ap.add_argument('--every', type=int, default=150, help='ticks between frames')
    ap.add_argument('--size', type=int, nargs=2, default=(64, 64), metavar=('W', 'H'),
                    help='camera size [px]')
    ap.add_argument('--scale', type=int, default=2, help='upscaling of the frames in the sheet')
    ap.add_argument('--topdown-width', type=int, default=480)
    ap.add_argument('--table', action='store_true',
                    help='print the scenario table (markdown) and exit')
    args = ap.parse_args(argv)
    if args.table:
        print(scenario_table(args.scenarios))
        return 0
    os.makedirs(args.out, exist_ok=True)
    cfg = EnvConfig(camera=CameraConfig(width=args.size[0], height=args.size[1]),
                    topdown_size=(args.topdown_width, args.topdown_width // 3))
    for name in args.scenarios or scenario_names():
        t0 = time.perf_counter()
        shots, topdown, status = run_scenario(name, cfg, args.seed, args.frames, args.every)
        sheet = contact_sheet(shots, args.scale, columns=min(args.frames, len(shots)))
        png = [cv2.IMWRITE_PNG_COMPRESSION, 9]
        cv2.imwrite(os.path.join(args.out, f'{name}.png'), sheet[:, :, ::-1], png)
        cv2.imwrite(os.path.join(args.out, f'{name}_topdown.png'), topdown[:, :, ::-1], png)
        print(f'{name}: {len(shots)} frames, step {status.step}, route '
              f'{100 * status.route_completion:.0f} %, {status.end_reason or "running"} '
              f'({time.perf_counter() - t0:.1f} s)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
