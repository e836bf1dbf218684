"""Top-down pictures of an episode: the road, the traffic at a few instants, the ego's path.

ROS-free (numpy + matplotlib, Agg). Three pieces:

- :class:`RoadLines`: the road as drawable polylines in the ROS ``map`` frame (x along the road
  start, y left), read from a highway-env ``RoadNetwork`` (``lane.position(s, lat)``,
  ``lane.width_at(s)``, ``lane.line_types``): one surface polygon per lane, its continuous edge
  lines and its striped lane lines. :meth:`RoadLines.from_scenario` builds the same network
  without a simulator (what the ``drive`` command, which only sees ROS messages, needs).
- :class:`EpisodeTrace`: a recorder fed with a :class:`~i2d_sim_bridge.driving_env.DrivingEnv`
  (``trace.record(env)`` after each tick or policy step, ``trace.finish(status)`` at the end): the
  ego's pose per record, the traffic (x, y, yaw, length, width) per record, the end reason.
  ``drive``, which sees only messages, fills one from ``odom`` and ``sim/traffic``
  (``i2d_bringup.episode_topdown``), so both draw the same picture.
- :func:`draw_topdown`: the picture. Road surface and lines; the traffic boxes at a few instants
  (coloured by time with the same colour map as the ego's path, fainter the earlier they are,
  the ego's own box outlined at each of those instants so one can see who was where at the same
  time); the ego's path coloured by time; the start and the end point, the end marked by its
  reason (collision, off road, route complete, time limit). A long path (routes of 200-500 m on
  a road 8-16 m wide) is cut into panels of about ``panel_length`` m of driving, stacked top to
  bottom, each at equal aspect.

highway-env's world has y to the right (``hy = -y``); everything here is in the map frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

__all__ = ['RoadLines', 'TrafficSnapshot', 'EpisodeTrace', 'draw_topdown', 'draw_paths', 'box_corners',
           'END_STYLES']

END_STYLES: dict[str, tuple[str, str, str]] = {
    'collision': ('X', '#d62728', 'collision'),
    'off_road': ('X', '#ff7f0e', 'off road'),
    'route_complete': ('*', '#2ca02c', 'route complete'),
    'time_limit': ('s', '#7f7f7f', 'time limit'),
    'stopped': ('P', '#1f77b4', 'stopped (signal)'),
    'stalled': ('P', '#9467bd', 'stalled (a node stopped answering)'),
    'node_died': ('P', '#8c564b', 'a node died'),
    '': ('o', '#000000', 'not ended'),
}
"""end reason -> (marker, colour, label) of the end point: the simulator's reasons, then the ones
``drive`` gives an episode it cut short."""

_CONTINUOUS = (2, 3)   # highway_env LineType.CONTINUOUS, CONTINUOUS_LINE
_STRIPED = 1           # LineType.STRIPED


@dataclass
class RoadLines:
    """The road in the map frame, ready to draw: lane surfaces and their side lines."""

    surfaces: list[np.ndarray] = field(default_factory=list)
    """One (K, 2) polygon per lane piece (left side forward, right side back)."""
    continuous: list[np.ndarray] = field(default_factory=list)
    """(K, 2) polylines of the continuous lines (the road's edges)."""
    striped: list[np.ndarray] = field(default_factory=list)
    """(K, 2) polylines of the striped lines between lanes."""

    @classmethod
    def from_network(cls, network: Any, step: float = 2.0) -> 'RoadLines':
        """Sample every lane of a highway-env ``RoadNetwork`` every ``step`` m of its length."""
        out = cls()
        for tos in network.graph.values():
            for lanes in tos.values():
                for lane in lanes:
                    length = float(lane.length)
                    n = max(2, int(math.ceil(length / step)) + 1)
                    s = np.linspace(0.0, length, n)
                    w = np.array([float(lane.width_at(si)) for si in s])
                    sides = []
                    for side in (0, 1):
                        pts = np.array([lane.position(si, (side - 0.5) * wi) for si, wi in zip(s, w)],
                                       dtype=np.float64)
                        pts[:, 1] *= -1.0          # highway-env y (right) -> map y (left)
                        sides.append(pts)
                        kind = int(lane.line_types[side]) if side < len(lane.line_types) else 0
                        if kind in _CONTINUOUS:
                            out.continuous.append(pts)
                        elif kind == _STRIPED:
                            out.striped.append(pts)
                    out.surfaces.append(np.concatenate([sides[0], sides[1][::-1]]))
        return out

    @classmethod
    def from_scenario(cls, scenario: Any, step: float = 2.0) -> 'RoadLines':
        """The road of a scenario (name or :class:`~i2d_sim_bridge.scenarios.Scenario`), built
        with the simulator's own :func:`~i2d_sim_bridge.road.build_network` but no simulator."""
        from .road import RoadGeometry, build_network
        from .scenarios import get_scenario

        sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
        return cls.from_network(build_network(RoadGeometry.from_scenario(sc)), step=step)

    @classmethod
    def from_env(cls, env: Any, step: float = 2.0) -> 'RoadLines':
        """The road of a :class:`~i2d_sim_bridge.driving_env.DrivingEnv`'s current episode."""
        return cls.from_network(env.highway_env.road.network, step=step)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 5) x, y, yaw, length, width -> (N, 4, 2) corners (front left, rear left, rear right, front right)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    hl, hw = 0.5 * b[:, 3], 0.5 * b[:, 4]
    local = np.stack([np.stack([hl, hw], -1), np.stack([-hl, hw], -1),
                      np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)], 1)   # (N, 4, 2)
    x = b[:, None, 0] + c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
    y = b[:, None, 1] + s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
    return np.stack([x, y], -1)


@dataclass
class TrafficSnapshot:
    """The traffic and the ego at one instant."""

    t: float
    """Simulation time since the episode's reset [s]."""
    traffic: np.ndarray
    """(M, 5) x, y, yaw, length, width of the other cars, map frame."""
    ego: np.ndarray
    """(5,) the ego's x, y, yaw, length, width."""


class EpisodeTrace:
    """Records one episode of a DrivingEnv for :func:`draw_topdown`.

    Usage::

        frame, status = env.reset(scenario, seed=s)
        trace = EpisodeTrace.start(env, planner='rule', seed=s)   # records the reset state
        ... env.step(...) ...; trace.record(env)                  # after each tick or policy step
        trace.finish(status)                                      # the last status
        trace.draw('episode.png')

    ``record(env, traffic=False)`` keeps only the ego's pose (e.g. on the ticks between policy
    steps); the picture picks a few of the recorded traffic instants.
    """

    def __init__(self, road: RoadLines, scenario: str = '', ego_size: tuple[float, float] = (5.0, 2.0),
                 **meta: Any) -> None:
        self.road = road
        self.scenario = scenario
        self.ego_size = (float(ego_size[0]), float(ego_size[1]))
        self.meta: dict[str, Any] = dict(meta)
        self.t: list[float] = []
        self.pose: list[tuple[float, float, float]] = []
        self.snapshots: list[TrafficSnapshot] = []
        self.end_reason = ''
        self.route_completion = float('nan')
        self.episode_return = float('nan')
        self.infractions = 0

    @classmethod
    def start(cls, env: Any, road: RoadLines | None = None, **meta: Any) -> 'EpisodeTrace':
        """A trace of ``env``'s episode that was just reset (records its first state)."""
        v = env.highway_env.vehicle
        trace = cls(road if road is not None else RoadLines.from_env(env), env.scenario.name,
                    (float(v.LENGTH), float(v.WIDTH)), **meta)
        trace.record(env)
        return trace

    def record(self, env: Any, traffic: bool = True) -> None:
        """Append the env's current ego pose (and, with ``traffic``, a snapshot of the traffic)."""
        e = env.ego
        t = float(env.time)
        self.t.append(t)
        self.pose.append((float(e.x), float(e.y), float(e.yaw)))
        if traffic:
            ego = np.array([e.x, e.y, e.yaw, *self.ego_size], dtype=np.float64)
            self.snapshots.append(TrafficSnapshot(t, np.array(env.traffic_in_map(), dtype=np.float64).reshape(-1, 5),
                                                  ego))

    def finish(self, status: Any) -> None:
        """Take the end reason and metrics from the episode's last status (TickStatus / StepStatus)."""
        self.end_reason = str(getattr(status, 'end_reason', ''))
        self.route_completion = float(getattr(status, 'route_completion', float('nan')))
        self.episode_return = float(getattr(status, 'episode_return', float('nan')))
        self.infractions = int(getattr(status, 'infractions', 0))

    @property
    def path(self) -> np.ndarray:
        """(T, 3) the ego's x, y, yaw per record."""
        return np.asarray(self.pose, dtype=np.float64).reshape(-1, 3)

    def draw(self, path: str | Path | None = None, title: str | None = None, **kw: Any) -> Any:
        """:func:`draw_topdown` of this trace; writes a PNG at ``path`` (atomically) if given."""
        if title is None:
            title = self.default_title()
        return draw_topdown(self.road, self.path, np.asarray(self.t), self.snapshots, self.end_reason,
                            title=title, ego_size=self.ego_size, out=path, **kw)

    def default_title(self) -> str:
        bits = [self.scenario] + [f'{k} {v}' for k, v in self.meta.items()]
        line2 = f'end: {END_STYLES.get(self.end_reason, ("", "", self.end_reason))[2]}'
        if math.isfinite(self.route_completion):
            line2 += f', RC {100 * self.route_completion:.1f} %'
        if math.isfinite(self.episode_return):
            line2 += f', return {self.episode_return:.1f}'
        return ', '.join(b for b in bits if b) + '\n' + line2


# ------------------------------------------------------------------------------------- drawing
def _panels(path: np.ndarray, panel_length: float, max_panels: int) -> list[slice]:
    """Index ranges of the path cut into about equal lengths of driving (overlapping by one point)."""
    if len(path) < 2:
        return [slice(0, len(path))]
    d = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    n = int(min(max(1, math.ceil(d[-1] / max(panel_length, 1e-6))), max(1, max_panels)))
    edges = np.searchsorted(d, np.linspace(0.0, d[-1], n + 1)[1:-1])
    bounds = [0, *[int(e) for e in edges], len(path) - 1]
    return [slice(a, max(b, a) + 1) for a, b in zip(bounds[:-1], bounds[1:])]


def _limits(pts: np.ndarray, margin: float, min_span: tuple[float, float]) -> tuple[float, float, float, float]:
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    for k in (0, 1):
        if hi[k] - lo[k] < min_span[k]:
            c = 0.5 * (lo[k] + hi[k])
            lo[k], hi[k] = c - 0.5 * min_span[k], c + 0.5 * min_span[k]
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _road_bounds(road: RoadLines) -> tuple[float, float, float, float] | None:
    if not road.surfaces:
        return None
    pts = np.concatenate(road.surfaces)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _clip_to(lim: tuple[float, float, float, float], bounds: tuple[float, float, float, float] | None,
             pad: float = 3.0) -> tuple[float, float, float, float]:
    """Shift/shrink the view so it does not show much beyond the road's bounding box."""
    if bounds is None:
        return lim
    out = list(lim)
    for k in (0, 2):
        lo_b, hi_b = bounds[k] - pad, bounds[k + 1] + pad
        span = out[k + 1] - out[k]
        if span >= hi_b - lo_b:
            continue   # (the view is wider than the road: keep it, centred on the path)
        if out[k] < lo_b:
            out[k], out[k + 1] = lo_b, lo_b + span
        elif out[k + 1] > hi_b:
            out[k], out[k + 1] = hi_b - span, hi_b
    return out[0], out[1], out[2], out[3]


def _pick_snapshots(snapshots: Sequence[TrafficSnapshot], times: Iterable[float]) -> list[int]:
    if not snapshots:
        return []
    ts = np.array([s.t for s in snapshots])
    picked = sorted({int(np.argmin(np.abs(ts - t))) for t in times})
    return picked


def _draw_road(ax: Any, road: RoadLines) -> None:
    from matplotlib.collections import LineCollection, PolyCollection

    ax.add_collection(PolyCollection(road.surfaces, facecolors='#d4d4d4', edgecolors='none', zorder=0))
    if road.continuous:
        ax.add_collection(LineCollection(road.continuous, colors='#303030', linewidths=1.3, zorder=1))
    if road.striped:
        ax.add_collection(LineCollection(road.striped, colors='#ffffff', linewidths=1.0, linestyles=(0, (3, 3)),
                                         zorder=1))


def draw_topdown(road: RoadLines, path: np.ndarray, times: np.ndarray | None = None,
                 snapshots: Sequence[TrafficSnapshot] = (), end_reason: str = '', title: str = '',
                 ego_size: tuple[float, float] = (5.0, 2.0), out: str | Path | None = None,
                 panel_length: float = 80.0, max_panels: int = 6, snapshots_per_panel: int = 3,
                 width_in: float = 11.0, dpi: int = 90) -> Any:
    """Draw one episode (module docstring) -> the matplotlib Figure (closed after writing ``out``).

    Args:
        road: the road (:class:`RoadLines`).
        path: (T, 2) the ego's x, y in the map frame, in time order, or (T, 3) with its yaw
            (the final box is drawn at the last yaw; else along the last step).
        times: (T,) their times [s] (default: 0, 1, 2, ...).
        snapshots: traffic at recorded instants; ``snapshots_per_panel`` of them, evenly spaced
            in driven distance, are drawn per panel, plus the last one.
        end_reason: '', 'collision', 'off_road', 'route_complete', 'time_limit' or one of drive's
            (:data:`END_STYLES`); any other is drawn as a black dot labelled with it.
        out: write a PNG there (atomically); the figure is then closed and returned anyway.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection

    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] not in (2, 3):
        raise ValueError(f'path must be (T, 2) x, y or (T, 3) x, y, yaw; got {path.shape}')
    yaw_end = float(path[-1, 2]) if path.shape[1] == 3 and len(path) else None
    path = path[:, :2]
    if len(path) == 0:
        raise ValueError('draw_topdown needs at least one ego position')
    times = np.arange(len(path), dtype=np.float64) if times is None else np.asarray(times, dtype=np.float64)
    if times.shape != (len(path),):
        raise ValueError(f'times must be ({len(path)},), got {times.shape}')
    t_end = max(float(times[-1]), float(max((s.t for s in snapshots), default=0.0)), 1e-9)
    cmap = plt.get_cmap('viridis')
    panels = _panels(path, panel_length, max_panels)
    d = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))]) if len(path) > 1 else np.zeros(1)
    bounds = _road_bounds(road)
    limits = [_clip_to(_limits(path[sl], margin=10.0, min_span=(40.0, 18.0)), bounds) for sl in panels]
    heights = [min(6.0, max(1.8, width_in * 0.92 * (y1 - y0) / max(x1 - x0, 1e-6))) for x0, x1, y0, y1 in limits]
    fig = plt.figure(figsize=(width_in, sum(heights) + 1.3), layout='constrained')
    gs = fig.add_gridspec(len(panels) + 1, 1, height_ratios=heights + [0.12])
    axes = [fig.add_subplot(gs[k, 0]) for k in range(len(panels))]
    reason_marker, reason_color, reason_label = END_STYLES.get(end_reason, ('o', '#000000', end_reason or 'not ended'))
    for ax, sl, (x0, x1, y0, y1) in zip(axes, panels, limits):
        ax.set_facecolor('#eef3e8')
        _draw_road(ax, road)
        # traffic (and the ego's box) at a few instants of this panel, faded by time
        seg_d = d[sl]
        want = np.linspace(seg_d[0], seg_d[-1], snapshots_per_panel + 2)[1:-1] if len(seg_d) > 1 else seg_d
        want_t = np.interp(want, d, times) if len(d) > 1 else times[:1]
        picks = _pick_snapshots(snapshots, list(want_t) + ([times[-1]] if sl.stop >= len(path) else []))
        for k in picks:
            snap = snapshots[k]
            u = snap.t / t_end
            col = cmap(u)
            alpha = 0.2 + 0.65 * u
            if len(snap.traffic):
                ax.add_collection(PolyCollection(box_corners(snap.traffic), facecolors=[(*col[:3], alpha)],
                                                 edgecolors=[(0.1, 0.1, 0.1, min(1.0, alpha + 0.1))],
                                                 linewidths=0.6, zorder=3))
            ax.add_collection(PolyCollection(box_corners(snap.ego), facecolors='none',
                                             edgecolors=[(*col[:3], min(1.0, alpha + 0.15))], linewidths=1.4,
                                             linestyles='--', zorder=4))
        # the ego's path, coloured by time
        pts = path[sl]
        if len(pts) > 1:
            segs = np.stack([pts[:-1], pts[1:]], axis=1)
            lc = LineCollection(segs, cmap=cmap, norm=plt.Normalize(0.0, t_end), linewidths=2.2, zorder=5)
            lc.set_array(0.5 * (times[sl][:-1] + times[sl][1:]))
            ax.add_collection(lc)
        if sl.start == 0:
            ax.plot(*path[0], 'o', ms=7, mfc='white', mec='black', zorder=6)
            ax.annotate('start', path[0], xytext=(4, 6), textcoords='offset points', fontsize=8)
        if sl.stop >= len(path):
            end_box = np.array([*path[-1], _end_yaw(path) if yaw_end is None else yaw_end, *ego_size])
            ax.add_collection(PolyCollection(box_corners(end_box), facecolors='none', edgecolors=reason_color,
                                             linewidths=1.8, zorder=6))
            ax.plot(*path[-1], reason_marker, ms=13, color=reason_color, mec='black', mew=0.8, zorder=7)
            ax.annotate(reason_label, path[-1], xytext=(6, -14), textcoords='offset points', fontsize=9,
                        color=reason_color, fontweight='bold', zorder=7)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect('equal', adjustable='box')
        ax.tick_params(labelsize=7)
        ax.set_ylabel('y (m)', fontsize=8)
    axes[-1].set_xlabel('x (m, map frame: y to the left)', fontsize=8)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0.0, t_end))
    cax = fig.add_subplot(gs[len(panels), 0])
    cb = fig.colorbar(sm, cax=cax, orientation='horizontal')
    cb.set_label('time (s): ego path, and the traffic boxes at that instant (ego box dashed)', fontsize=8)
    cb.ax.tick_params(labelsize=7)
    if title:
        axes[0].set_title(title, fontsize=9)
    if out is not None:
        _save(fig, Path(out), dpi)
        plt.close(fig)
    return fig


def _end_yaw(path: np.ndarray) -> float:
    if len(path) < 2:
        return 0.0
    for k in range(len(path) - 1, 0, -1):
        dx, dy = path[k] - path[k - 1]
        if abs(dx) + abs(dy) > 1e-6:
            return math.atan2(dy, dx)
    return 0.0


def draw_paths(road: RoadLines, paths: Sequence[tuple[str, np.ndarray, str]], title: str = '',
               out: str | Path | None = None, width_in: float = 11.0, dpi: int = 100) -> Any:
    """Several ego paths on one road (no traffic), each ``(label, (T, 2) path, end_reason)``,
    cropped to the paths; for a run of several episodes on one scenario (``drive``). A view more
    than 6 times longer than wide is drawn stretched across (labelled "not to scale")."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    pts = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for _, p, _ in paths]
    allpts = np.concatenate([p for p in pts if len(p)]) if any(len(p) for p in pts) else np.zeros((1, 2))
    x0, x1, y0, y1 = _limits(allpts, margin=10.0, min_span=(40.0, 24.0))
    ratio = (x1 - x0) / max(y1 - y0, 1e-6)
    to_scale = ratio <= 6.0
    bounds = _road_bounds(road)
    if not to_scale and bounds is not None:   # stretched across anyway: show the road, not the grass
        y0 = min(max(y0, bounds[2] - 2.0), float(allpts[:, 1].min()) - 1.0)
        y1 = max(min(y1, bounds[3] + 2.0), float(allpts[:, 1].max()) + 1.0)
    h = min(8.0, max(2.5, width_in / ratio)) if to_scale else 3.5
    fig, ax = plt.subplots(figsize=(width_in, h + 1.0))
    ax.set_facecolor('#eef3e8')
    _draw_road(ax, road)
    colors = plt.get_cmap('tab10')
    for k, ((label, _, reason), p) in enumerate(zip(paths, pts)):
        if not len(p):
            continue
        col = colors(k % 10)
        ax.plot(p[:, 0], p[:, 1], '-', color=col, lw=1.8, label=label, zorder=5)
        ax.plot(*p[0], 'o', ms=5, mfc='white', mec=col, zorder=6)
        marker, mcol, mlabel = END_STYLES.get(reason, ('o', '#000000', reason))
        ax.plot(*p[-1], marker, ms=10, color=mcol, mec=col, mew=1.2, zorder=7)
    handles = [plt.Line2D([], [], ls='none', marker=m, color=c, mec='black', label=lab)
               for r, (m, c, lab) in END_STYLES.items() if r and any(r == q for _, _, q in paths)]
    ax.legend(handles=ax.get_legend_handles_labels()[0] + handles, fontsize=7, loc='best')
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    if to_scale:
        ax.set_aspect('equal', adjustable='box')
    ax.set_xlabel('x (m, map frame)', fontsize=8)
    ax.set_ylabel('y (m, + left)' + ('' if to_scale else ', not to scale'), fontsize=8)
    ax.tick_params(labelsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    if out is not None:
        _save(fig, Path(out), dpi)
        plt.close(fig)
    return fig


def _save(fig: Any, path: Path, dpi: int) -> None:
    from i2d_common.atomic import atomic_write

    atomic_write(path, lambda f: fig.savefig(f, dpi=dpi, format='png'))
